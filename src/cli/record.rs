//! `metafly record`: demonstrations from the vehicle's own controller.
//!
//! The companion asks the vehicle to arm and fly AUTO ([`Pilot::Vehicle`]),
//! never sends a setpoint, and builds the observation of every state with
//! the one builder (`sim::obs::observe`, as in training). Each state's
//! observation is paired with the SERVO_OUTPUT_RAW of the state after it,
//! which holds the thrust commanded during that step (docs/mavlink.md
//! §3.2): PWM → u → a via `frames`. Pairs are kept only while the vehicle
//! is armed in AUTO, from the first step of an episode whose motors are not
//! off (the throw and fall steps and IDLE report 1000/1000 µs), and only
//! between consecutive states (a lost state drops its pair). An episode
//! ends when the vehicle disarms; its last pair gets `done: true`.
//!
//! The file (`metafly-demos/1`) is streamed to a temporary file beside
//! `--out` and renamed into place at the end, so no half-written file ever
//! carries the final name. AUTO runs on the vehicle's wall clock (60 Hz,
//! also in lockstep), so recording S seconds takes S seconds.
//!
//! Stop: after `--seconds` (default 60) or `--pairs`, or Ctrl-C (then the
//! pairs so far are written and the exit code is 130). The vehicle is left
//! flying in AUTO: nothing is disarmed. A link lost mid-recording (the
//! vehicle silent for `--timeout`) writes nothing and exits 1. Exit 2: bad
//! arguments.

use std::cell::{Cell, RefCell};
use std::path::PathBuf;
use std::process::ExitCode;
use std::rc::Rc;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;

use metafly::companion::pairs::{Pairer, Transition};
use metafly::companion::{Companion, CompanionConfig, Event, OnShutdown, Pilot};
use metafly::io::url::DEFAULT_COMPANION;
use metafly::io::{Connection, IoError, Link, Note};
use metafly::learn::demos::{DemoHeader, DemoPair, DemoWriter};
use metafly::mav::proto::{AckResult, Mode};
use metafly::mav::tlog::TlogWriter;
use metafly::policy::Policy;
use metafly::sim::obs::{failure, shaped_reward, FAILURE_REWARD};
use metafly::sim::{Action, Obs};

use super::fly::{runtime, seconds, stop_signal, Stop};
use super::link_opts;

#[derive(Args, Debug)]
pub struct RecordArgs {
    /// Where the vehicle is (as for `fly`).
    #[arg(long, default_value = DEFAULT_COMPANION)]
    pub connect: Connection,
    /// The demo file to write (metafly-demos/1, JSON Lines).
    #[arg(long)]
    pub out: PathBuf,
    /// Record for this many seconds of wall clock (default 60).
    #[arg(long, conflicts_with = "pairs")]
    pub seconds: Option<f64>,
    /// Record until this many pairs are in.
    #[arg(long)]
    pub pairs: Option<usize>,
    /// Record every frame both ways into this .tlog.
    #[arg(long)]
    pub tlog: Option<PathBuf>,
    #[command(flatten)]
    pub signing: link_opts::SigningArgs,
    /// Give up when no vehicle is heard for this many seconds (at start or later).
    #[arg(long, default_value_t = 10.0)]
    pub timeout: f64,
    /// The vehicle's system id (0: the first system heard).
    #[arg(long, default_value_t = 1)]
    pub sysid: u8,
    /// Print one JSON summary on stdout at exit.
    #[arg(long)]
    pub json: bool,
    /// No status lines.
    #[arg(long, short)]
    pub quiet: bool,
}

/// Hover; the companion never consults it while the vehicle flies itself,
/// but it needs a policy to exist.
struct NotFlown;

impl Policy for NotFlown {
    fn act(&mut self, _: &Obs) -> Action {
        [0.0, 0.0]
    }
}

/// The reward the env gives for arriving in `obs` (failure: −10), for reports.
pub fn step_reward(obs: &Obs) -> f64 {
    if failure(obs).is_some() {
        FAILURE_REWARD
    } else {
        shaped_reward(obs)
    }
}

/// One recorded episode, for the summary.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct RecordedEpisode {
    /// Index in the file.
    pub episode: u32,
    /// Pairs recorded.
    pub pairs: u32,
    /// Env return over the recorded steps (reporting only).
    pub r#return: f64,
    /// The vehicle disarmed (failure or time limit) before recording stopped.
    pub ended: bool,
    /// The last state was a failure (crash or out of the box).
    pub failed: bool,
}

/// Turns the companion's events into demonstration pairs (pure: no I/O).
#[derive(Debug, Default)]
pub struct Recorder {
    pairer: Pairer,
    auto_armed: bool,
    in_flight: bool,
    current: RecordedEpisode,
    pending: Option<DemoPair>,
    /// Finished episodes.
    pub episodes: Vec<RecordedEpisode>,
    /// Transitions seen outside AUTO flight or across a lost state.
    pub skipped: u64,
}

impl Recorder {
    /// Handles one event; returns the pairs that are final now.
    pub fn on_event(&mut self, e: &Event) -> Vec<DemoPair> {
        let mut out = Vec::new();
        match e {
            Event::VehicleMode { armed, mode, .. } => {
                let auto = *armed && *mode == Some(Mode::Auto);
                if auto != self.auto_armed {
                    self.pairer.reset();
                }
                self.auto_armed = auto;
            }
            Event::EpisodeStarted(_) => self.new_episode(&mut out, false),
            Event::EpisodeEnded(_) => self.new_episode(&mut out, true),
            e => {
                if let Some(tr) = self.pairer.on_event(e) {
                    self.on_transition(&tr, &mut out)
                }
            }
        }
        out
    }

    fn on_transition(&mut self, tr: &Transition, out: &mut Vec<DemoPair>) {
        if !self.auto_armed {
            self.skipped += 1;
            return;
        }
        if !self.in_flight {
            if tr.motors_off() {
                // The throw and fall steps: not the controller's doing.
                self.skipped += 1;
                return;
            }
            self.in_flight = true;
        }
        let pair = DemoPair {
            episode: self.current.episode,
            t: self.current.pairs,
            obs: tr.from.obs,
            a: tr.applied_action(),
            done: false,
        };
        self.current.pairs += 1;
        self.current.r#return += step_reward(&tr.to.obs);
        self.current.failed = failure(&tr.to.obs).is_some();
        out.extend(self.pending.replace(pair));
    }

    /// Pairs recorded so far, the pending one included.
    pub fn pairs(&self) -> usize {
        self.episodes
            .iter()
            .map(|e| e.pairs as usize)
            .sum::<usize>()
            + self.current.pairs as usize
    }

    fn new_episode(&mut self, out: &mut Vec<DemoPair>, ended: bool) {
        if let Some(mut p) = self.pending.take() {
            p.done = ended;
            out.push(p);
        }
        if self.current.pairs > 0 {
            let next = self.current.episode + 1;
            let mut done = std::mem::take(&mut self.current);
            done.ended = ended;
            self.episodes.push(done);
            self.current.episode = next;
        }
        self.current.failed = false;
        self.current.r#return = 0.0;
        self.in_flight = false;
        self.pairer.reset();
    }

    /// Ends the recording: the last pair (of an episode cut short, so
    /// `done: false`) and the summary of that episode.
    pub fn finish(&mut self) -> Vec<DemoPair> {
        let out: Vec<DemoPair> = self.pending.take().into_iter().collect();
        if self.current.pairs > 0 {
            self.episodes.push(std::mem::take(&mut self.current));
        }
        out
    }
}

#[derive(serde::Serialize)]
struct Summary<'a> {
    out: String,
    pairs: usize,
    episodes: &'a [RecordedEpisode],
    stopped: &'a str,
    skipped_transitions: u64,
    companion: metafly::companion::CompanionStats,
    link: metafly::mav::LinkStats,
}

pub fn run(a: RecordArgs) -> Result<ExitCode> {
    let duration = match (a.seconds, a.pairs) {
        (_, Some(0)) => anyhow::bail!("--pairs must be at least 1"),
        (_, Some(_)) => None,
        (s, None) => Some(seconds("--seconds", s.unwrap_or(60.0))?),
    };
    let timeout = seconds("--timeout", a.timeout)?;
    let ccfg = CompanionConfig {
        vehicle_sysid: (a.sysid != 0).then_some(a.sysid),
        episodes: u32::MAX,
        step_events: true,
        pilot: Pilot::Vehicle { arm: true },
        on_shutdown: OnShutdown::HandBack,
        ..CompanionConfig::default()
    };
    let tlog = a
        .tlog
        .as_ref()
        .map(|p| TlogWriter::create(p).context("--tlog"))
        .transpose()?;
    super::common::ensure_parent(&a.out)?;
    let header = DemoHeader::new(
        format!("the vehicle's AUTO controller at {}", a.connect),
        std::env::args().collect::<Vec<_>>().join(" "),
    );
    let writer = DemoWriter::create(&a.out, &header).with_context(|| "--out")?;
    let tmp = metafly::learn::demos::temp_path(&a.out);
    let result = runtime()?.block_on(record(&a, ccfg, duration, timeout, tlog, writer));
    if result.as_ref().map_or(true, |c| *c == ExitCode::from(1)) {
        // Nothing half-written stays behind.
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

async fn record(
    a: &RecordArgs,
    ccfg: CompanionConfig,
    duration: Option<Duration>,
    timeout: Duration,
    tlog: Option<TlogWriter<std::fs::File>>,
    writer: DemoWriter,
) -> Result<ExitCode> {
    let own_sysid = ccfg.vehicle_sysid.unwrap_or(1);
    let signing = a.signing.to_config()?;
    let companion = Companion::new(ccfg, Box::new(NotFlown)).context("companion")?;
    let link = Link::open(&a.connect).await?;
    let bound = link
        .local_addr()
        .map_or(String::new(), |l| format!(" (local {l})"));
    let until = match (duration, a.pairs) {
        (Some(d), _) => format!("{:.1} s", d.as_secs_f64()),
        (None, n) => format!("{} pairs", n.unwrap_or(0)),
    };
    eprintln!(
        "metafly record: {}{bound}, AUTO flies, recording {until} into {}{}",
        a.connect,
        a.out.display(),
        super::fly::signing_text(signing.as_ref())
    );
    let (mut driver, keeper) =
        link_opts::companion_driver(companion, own_sysid, signing.as_ref(), link, tlog, timeout)?;
    let why = Rc::new(Cell::new(None));
    let enough = Rc::new(tokio::sync::Notify::new());
    let writer = RefCell::new(Some(writer));
    let write_error: RefCell<Option<anyhow::Error>> = RefCell::new(None);
    let mut rec = Recorder::default();
    let want = a.pairs;
    let quiet = a.quiet;
    let push = |pairs: Vec<DemoPair>| {
        let mut w = writer.borrow_mut();
        for p in &pairs {
            if let Some(wr) = w.as_mut() {
                if want.is_some_and(|n| wr.len() >= n) {
                    break;
                }
                if let Err(e) = wr.push(p) {
                    write_error.borrow_mut().get_or_insert(e.into());
                }
            }
        }
    };
    let result = {
        let on = |n: Note<'_, Event>, link: &metafly::mav::LinkStats| {
            let Note::Event(e) = n else {
                if let Note::Link { what, .. } = n {
                    eprintln!("link: {what}");
                }
                return;
            };
            match &e {
                Event::Status(s) if !quiet => {
                    eprintln!("{}  pairs {}", s.line(Some(link)), rec.pairs())
                }
                Event::VehicleFound { sysid, compid } => {
                    eprintln!("vehicle {sysid}:{compid} heard")
                }
                Event::VehicleMode { armed, mode, .. } => eprintln!(
                    "vehicle: {}{}",
                    mode.map_or("?".into(), |m| format!("{m:?}").to_uppercase()),
                    if *armed { " ARMED" } else { " disarmed" }
                ),
                Event::CommandAck { command, result } if *result != AckResult::Accepted => {
                    eprintln!("vehicle refused command {command}: {result:?}")
                }
                Event::EpisodeEnded(n) => eprintln!("episode {n} ended"),
                Event::LinkLost => eprintln!("link lost: no fresh state"),
                Event::LinkRestored => eprintln!("link restored"),
                _ => {}
            }
            let done_before = rec.episodes.len();
            push(rec.on_event(&e));
            if rec.episodes.len() > done_before {
                if let Some(ep) = rec.episodes.last() {
                    eprintln!(
                        "recorded episode {}: {} pairs, return {:.1}{}",
                        ep.episode,
                        ep.pairs,
                        ep.r#return,
                        if ep.failed { " (failed)" } else { "" }
                    );
                }
            }
            if want.is_some_and(|n| rec.pairs() >= n) {
                enough.notify_one();
            }
        };
        let stop = async {
            tokio::select! {
                _ = stop_signal(duration, why.clone()) => {}
                _ = enough.notified() => why.set(Some(Stop::Duration)),
            }
        };
        link_opts::with_keeper(keeper, driver.run(stop, on)).await?
    };
    let tail = rec.finish();
    push(tail);
    let c = *driver.endpoint().stats();
    let link = driver.link_stats();
    if let Err(e @ (IoError::NoPeer { .. } | IoError::PeerSilent { .. })) = &result {
        eprintln!(
            "error: {e}; {} pairs were recorded and are NOT written",
            rec.pairs()
        );
        return Ok(ExitCode::from(1));
    }
    result?;
    if let Some(e) = write_error.into_inner() {
        return Err(e.context(format!("writing {}", a.out.display())));
    }
    let w = writer.into_inner().expect("the writer is only taken here");
    let pairs = w.len();
    anyhow::ensure!(
        !w.is_empty(),
        "no demonstration pairs were recorded (did the vehicle fly AUTO?); nothing written"
    );
    let path = w.finish()?;
    let stopped = match why.get() {
        Some(Stop::Signal) => "interrupted",
        _ => "done",
    };
    eprintln!(
        "{stopped}: {pairs} pairs in {} episodes written to {} (skipped {} transitions outside AUTO flight)",
        rec.episodes.len(),
        path.display(),
        rec.skipped
    );
    if a.json {
        let s = Summary {
            out: path.display().to_string(),
            pairs,
            episodes: &rec.episodes,
            stopped,
            skipped_transitions: rec.skipped,
            companion: c,
            link,
        };
        println!("{}", serde_json::to_string(&s)?);
    }
    Ok(if stopped == "interrupted" {
        ExitCode::from(130)
    } else {
        ExitCode::SUCCESS
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use metafly::companion::Step;
    use metafly::frames::NedState;

    fn step(t: u32, x: f64) -> Event {
        let mut obs = [0.0; 8];
        obs[4] = x;
        Event::Step(Box::new(Step {
            time_boot_ms: t,
            state: NedState::default(),
            target: [4.0, -4.0],
            obs,
            action: None,
            thrust_setpoint: None,
            history_reset: false,
        }))
    }

    fn servo(t: u32, raw: [u16; 2]) -> Event {
        Event::Servo {
            time_usec: t * 1000,
            servo_raw: raw,
        }
    }

    fn feed(r: &mut Recorder, evs: Vec<Event>) -> Vec<DemoPair> {
        evs.iter().flat_map(|e| r.on_event(e)).collect()
    }

    fn auto(armed: bool) -> Event {
        Event::VehicleMode {
            armed,
            mode: Some(if armed { Mode::Auto } else { Mode::Idle }),
            custom_mode: if armed { 2 } else { 0 },
        }
    }

    #[test]
    fn pairs_skip_the_fall_and_end_with_done() {
        let mut r = Recorder::default();
        let mut evs = vec![auto(true), Event::EpisodeStarted(1)];
        // Throw and two fall steps with the motors off, then AUTO flies.
        let servos = [
            [1000, 1000],
            [1000, 1000],
            [1000, 1000],
            [1600, 1400],
            [1550, 1450],
        ];
        for (k, s) in servos.iter().enumerate() {
            let t = 17 * k as u32;
            evs.push(step(t, k as f64 / 10.0));
            evs.push(servo(t, *s));
        }
        evs.push(auto(false));
        evs.push(Event::EpisodeEnded(1));
        let pairs = feed(&mut r, evs);
        assert_eq!(pairs.len(), 2, "{pairs:?}");
        // The servo of state 3 holds the command given at state 2.
        assert_eq!(pairs[0].obs[4], 0.2);
        assert!((pairs[0].a[0] - 0.2).abs() < 1e-6 && (pairs[0].a[1] + 0.2).abs() < 1e-6);
        assert_eq!(pairs[1].obs[4], 0.3);
        assert_eq!((pairs[0].t, pairs[1].t), (0, 1));
        assert!(!pairs[0].done && pairs[1].done);
        assert_eq!(r.episodes.len(), 1);
        assert!(r.episodes[0].ended);
        assert_eq!(r.finish(), vec![]);
    }

    #[test]
    fn nothing_is_recorded_outside_auto_and_a_cut_episode_ends_not_done() {
        let mut r = Recorder::default();
        let mut evs = vec![Event::VehicleMode {
            armed: true,
            mode: Some(Mode::Offboard),
            custom_mode: 1,
        }];
        for k in 0..4u32 {
            evs.push(step(17 * k, 0.0));
            evs.push(servo(17 * k, [1500, 1500]));
        }
        assert!(feed(&mut r, evs).is_empty());
        assert_eq!(r.skipped, 3);
        let mut evs = vec![auto(true)];
        for k in 4..8u32 {
            evs.push(step(17 * k, 0.0));
            evs.push(servo(17 * k, [1500, 1500]));
        }
        let mut pairs = feed(&mut r, evs);
        pairs.extend(r.finish());
        assert_eq!(pairs.len(), 3);
        assert!(pairs.iter().all(|p| !p.done && p.a == [0.0, 0.0]));
        assert_eq!(r.pairs(), 3);
        assert!(!r.episodes[0].ended);
    }

    #[test]
    fn episodes_are_numbered_in_the_file() {
        let mut r = Recorder::default();
        let mut all = Vec::new();
        for ep in 0..2u32 {
            let mut evs = vec![auto(true), Event::EpisodeStarted(ep + 1)];
            for k in 0..3u32 {
                let t = 1000 * ep + 17 * k;
                evs.push(step(t, 0.0));
                evs.push(servo(t, [1500, 1500]));
            }
            evs.push(auto(false));
            evs.push(Event::EpisodeEnded(ep + 1));
            all.extend(feed(&mut r, evs));
        }
        let eps: Vec<u32> = all.iter().map(|p| p.episode).collect();
        assert_eq!(eps, vec![0, 0, 1, 1]);
        assert_eq!(r.episodes.len(), 2);
        assert!(r.episodes.iter().all(|e| e.r#return > 0.0));
    }
}
