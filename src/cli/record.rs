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

use metafly::companion::record::{RecordedEpisode, Recorder};
use metafly::companion::{Companion, CompanionConfig, Event, OnShutdown, Pilot};
use metafly::io::url::DEFAULT_COMPANION;
use metafly::io::{Connection, IoError, Link, Note};
use metafly::learn::demos::{DemoHeader, DemoPair, DemoWriter};
use metafly::mav::proto::AckResult;
use metafly::mav::tlog::TlogWriter;
use metafly::policy::Policy;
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
        link_opts::LinkSigning::describe(signing.as_ref())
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
