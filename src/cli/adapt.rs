//! `metafly adapt`: on-site few-shot adaptation over MAVLink (or offline in
//! the in-process SITL core).
//!
//! Per inner step k of K: the companion flies the adapter's [`Sampler`] in
//! OFFBOARD until `--flight-seconds-per-step` of flight under its control
//! are in (60 states a second, wall clock or lockstep alike), hands control
//! back to AUTO and, while the vehicle holds on its own controller, runs
//! `Adapter::inner_step` on a worker thread (the link stays served, so the
//! watchdog and Ctrl-C keep working). Then the original and the adapted
//! policy, both deterministic, fly `--eval-flights` whole episodes each,
//! alternately, and the better is kept (`learn::adapt::choose`) and written
//! atomically to `--out` (never the input file).
//!
//! Collection ([`Collector`]): a transition (state k, action, state k+1)
//! counts only when the SERVO_OUTPUT_RAW of state k+1 shows the thrust we
//! sent for state k, so throw and fall steps, AUTO after a hand-back or a
//! fallback, and answers lost on the link are left out. A segment is a run
//! of such consecutive transitions; it ends `Terminal` when its last state
//! is a failure (the vehicle ends the episode there), `Truncated` on
//! anything else (time limit, the safety envelope's hand-back, the budget,
//! a stale link).
//!
//! Returns are the env's reward recomputed from the observations
//! (`sim::obs::shaped_reward`, −10 for a failure): for reporting only, the
//! learner never sees them. A hand-back by the safety envelope during an
//! evaluation flight counts as that flight's failure (−10, flight over).
//!
//! Exit codes: 0 done; 1 link lost (the input policy is kept, nothing is
//! written, what was collected is reported); 2 bad arguments, refused
//! inputs or a diverged adaptation; 130 interrupted (nothing written).

use std::cell::{Cell, RefCell};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use metafly::companion::pairs::{Pairer, Transition};
use metafly::companion::{
    Companion, CompanionConfig, Event, HandBack, OnShutdown, Pilot, SafetyEnvelope,
};
use metafly::io::url::DEFAULT_COMPANION;
use metafly::io::{Connection, Driver, IoError, Link, Note};
use metafly::learn::adapt::{
    adapt_offline, check_demos_for_history, choose, AdaptConfig, Adapter, Choice, InnerStepReport,
    Segment, SegmentEnd, Trainable,
};
use metafly::learn::demos::Demos;
use metafly::learn::eval::{EpisodeOutcome, EvalSummary};
use metafly::mav::proto::{AckResult, Mode};
use metafly::mav::tlog::TlogWriter;
use metafly::mav::LinkStats;
use metafly::policy::{History, HistorySpec, PolicyFile};
use metafly::sim::obs::{failure, Failure, FAILURE_REWARD};

use super::fly::{runtime, seconds};
use super::link_opts;
use super::record::step_reward;

/// States per second of flight (the contract's 60 Hz).
const RATE_HZ: f64 = 60.0;

#[derive(Args, Debug)]
pub struct AdaptArgs {
    /// Where the vehicle is (as for `fly`).
    #[arg(long, default_value = DEFAULT_COMPANION)]
    pub connect: Connection,
    /// The policy to adapt (never overwritten).
    #[arg(long)]
    pub policy: PathBuf,
    /// Demonstrations of the task (metafly-demos/1, e.g. from `metafly record`).
    #[arg(long)]
    pub demos: PathBuf,
    /// Inner steps K.
    #[arg(long, default_value_t = 5)]
    pub steps: u32,
    /// What adapts: all, last-layer, output-bias, in-out-biases, biases or
    /// auto (in-out-biases for a memoryless policy, biases with a history).
    #[arg(long, value_parser = parse_trainable)]
    pub trainable: Option<Trainable>,
    /// Where the kept policy goes (default: beside the input, `.adapted.json`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Flight under the policy's control per inner step [s] (60 states a second).
    #[arg(long, default_value_t = 10.0)]
    pub flight_seconds_per_step: f64,
    /// Whole episodes flown by each of the original and the adapted policy to choose between them.
    #[arg(long, default_value_t = 3)]
    pub eval_flights: usize,
    /// Seed of the sampler noise and the learner.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Mark setpoints LOCKSTEP (for vehicles stepping on each setpoint).
    #[arg(long)]
    pub lockstep: bool,
    /// Safety envelope: hand back to AUTO this close to a wall, the floor or the ceiling [m].
    #[arg(long, default_value_t = 0.3)]
    pub envelope_margin: f64,
    /// Safety envelope: hand back to AUTO past this pitch [deg].
    #[arg(long, default_value_t = 75.0)]
    pub tilt_limit_deg: f64,
    /// Fly without the safety envelope (simulators only).
    #[arg(long)]
    pub no_envelope: bool,
    /// Give up when no vehicle is heard for this many seconds (at start or later).
    #[arg(long, default_value_t = 10.0)]
    pub timeout: f64,
    #[command(flatten)]
    pub signing: link_opts::SigningArgs,
    /// The vehicle's system id (0: the first system heard).
    #[arg(long, default_value_t = 1)]
    pub sysid: u8,
    /// Record every frame both ways into this .tlog.
    #[arg(long)]
    pub tlog: Option<PathBuf>,
    /// No link: adapt in the in-process SITL core on `--scenario`.
    #[arg(long)]
    pub offline: bool,
    /// Scenario of `--offline` (a shipped name or a .toml path).
    #[arg(long, requires = "offline")]
    pub scenario: Option<String>,
    /// First episode seed of the offline evaluation.
    #[arg(long, default_value_t = 1000)]
    pub eval_seed: u64,
    /// Print one JSON summary on stdout at exit.
    #[arg(long)]
    pub json: bool,
    /// No status lines.
    #[arg(long, short)]
    pub quiet: bool,
}

fn parse_trainable(s: &str) -> Result<Trainable, String> {
    serde_json::from_value(serde_json::Value::String(s.into())).map_err(|_| {
        format!("{s:?}: expected all, last-layer, output-bias, in-out-biases, biases or auto")
    })
}

/// The output path: `--out`, or the input's name with `.adapted.json`.
fn out_path(a: &AdaptArgs) -> PathBuf {
    a.out.clone().unwrap_or_else(|| {
        let stem = a
            .policy
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "policy".into());
        a.policy.with_file_name(format!("{stem}.adapted.json"))
    })
}

/// The absolute path `p` names (its directory resolved when the file does not exist yet).
fn resolved(p: &Path) -> Option<PathBuf> {
    if let Ok(c) = p.canonicalize() {
        return Some(c);
    }
    let dir = p
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    Some(dir.canonicalize().ok()?.join(p.file_name()?))
}

/// True when `a` and `b` name the same file.
fn same_file(a: &Path, b: &Path) -> bool {
    a == b || matches!((resolved(a), resolved(b)), (Some(x), Some(y)) if x == y)
}

/// Everything `adapt` needs, validated before any byte is sent.
struct Setup {
    policy: PolicyFile,
    demos: Demos,
    out: PathBuf,
    cfg: AdaptConfig,
    steps_per_inner: usize,
}

fn setup(a: &AdaptArgs) -> Result<Setup> {
    let out = out_path(a);
    anyhow::ensure!(
        !same_file(&out, &a.policy),
        "--out {} is the input policy: adapt never overwrites its input",
        out.display()
    );
    anyhow::ensure!(a.steps >= 1, "--steps must be at least 1");
    anyhow::ensure!(a.eval_flights >= 1, "--eval-flights must be at least 1");
    let fs = seconds("--flight-seconds-per-step", a.flight_seconds_per_step)?;
    let steps_per_inner = (fs.as_secs_f64() * RATE_HZ).round().max(1.0) as usize;
    let policy = PolicyFile::load(&a.policy).context("--policy")?;
    let demos = metafly::learn::demos::read(&a.demos).context("--demos")?;
    check_demos_for_history(policy.history(), &demos.pairs).with_context(|| {
        format!(
            "--demos {} cannot serve --policy {} (its history.len is {})",
            a.demos.display(),
            a.policy.display(),
            policy.history().len
        )
    })?;
    let mut cfg = AdaptConfig {
        steps: a.steps,
        ..AdaptConfig::default()
    };
    if let Some(t) = a.trainable {
        cfg.trainable = t;
    }
    cfg.validate()?;
    Ok(Setup {
        policy,
        demos,
        out,
        cfg,
        steps_per_inner,
    })
}

// ---------------------------------------------------------------------------
// Pure bookkeeping of the flights (no I/O).

/// Builds the rollout's segments from the companion's events.
///
/// For a policy with a history it also rebuilds, exactly, the network
/// input the sampler used at every state it acted on: a mirror [`History`]
/// takes every answered [`Step`](metafly::companion::Step) in event order
/// (the observation and the action the sampler returned), and is reset
/// wherever the Step says the companion reset the policy's history
/// (`history_reset`). The mirror sees every answered state, also those
/// whose transition is left out of the rollout, since they are in the
/// policy's past all the same. A truncated segment's bootstrap input is the
/// mirror's view of its last state had the history gone on.
#[derive(Debug, Default)]
pub struct Collector {
    pairer: Pairer,
    open: Option<(Segment, Transition, Vec<f64>)>,
    /// The sampler's history as the companion drove it.
    mirror: Option<History>,
    /// The last states seen: time stamp, the input the policy used (if it
    /// acted), the input had its history gone on.
    recent: VecDeque<(u32, Option<Vec<f64>>, Vec<f64>)>,
    /// Finished segments.
    pub segments: Vec<Segment>,
    /// Transitions collected (flight steps under the policy's control).
    pub steps: usize,
    /// Stop accepting transitions at this many.
    pub budget: usize,
    /// Transitions not driven by our setpoints (throw, fall, AUTO, lost answers).
    pub skipped: u64,
}

impl Collector {
    /// A collector of at most `budget` transitions for a memoryless policy.
    pub fn new(budget: usize) -> Self {
        Collector {
            budget,
            ..Collector::default()
        }
    }

    /// A collector for a sampler over the history layout `spec`, created
    /// when that sampler starts flying (both histories start empty).
    pub fn with_history(budget: usize, spec: HistorySpec) -> Self {
        Collector {
            mirror: (!spec.is_none()).then(|| History::new(spec)),
            ..Collector::new(budget)
        }
    }

    /// True once the budget is spent.
    pub fn full(&self) -> bool {
        self.steps >= self.budget
    }

    /// Handles one event.
    pub fn on_event(&mut self, e: &Event) {
        match e {
            Event::VehicleMode { .. }
            | Event::EpisodeStarted(_)
            | Event::EpisodeEnded(_)
            | Event::LinkLost => {
                self.close();
                self.pairer.reset();
            }
            e => {
                if let Event::Step(s) = e {
                    self.mirror_step(s);
                }
                if let Some(tr) = self.pairer.on_event(e) {
                    self.on_transition(tr);
                }
            }
        }
    }

    /// Advances the mirror history by one state, as the sampler did.
    fn mirror_step(&mut self, s: &metafly::companion::Step) {
        let Some(h) = &mut self.mirror else {
            return;
        };
        let d = h.spec().input_dim();
        let mut gone_on = vec![0.0; d];
        h.features(&s.obs, &mut gone_on);
        let used = s.action.map(|a| {
            if s.history_reset {
                h.reset();
            }
            let mut x = vec![0.0; d];
            h.features(&s.obs, &mut x);
            h.push(&s.obs, a.map(|v| v.clamp(-1.0, 1.0)));
            x
        });
        if self.recent.len() == 3 {
            self.recent.pop_front();
        }
        self.recent.push_back((s.time_boot_ms, used, gone_on));
    }

    /// The mirror's inputs of the state stamped `t`: (used, gone on).
    fn inputs_of(&self, t: u32) -> Option<(&Option<Vec<f64>>, &Vec<f64>)> {
        self.recent
            .iter()
            .rev()
            .find(|r| r.0 == t)
            .map(|r| (&r.1, &r.2))
    }

    fn on_transition(&mut self, tr: Transition) {
        let Some(action) = tr.from.action.filter(|_| tr.followed_setpoint()) else {
            self.skipped += 1;
            self.close();
            return;
        };
        if self.full() {
            return;
        }
        // With a history: the input the sampler used at `from` and the one
        // it would use at `to`; without both the pair cannot be trained on.
        let inputs = match &self.mirror {
            None => Some((Vec::new(), Vec::new())),
            Some(_) => match (
                self.inputs_of(tr.from.time_boot_ms),
                self.inputs_of(tr.to.time_boot_ms),
            ) {
                (Some((Some(used), _)), Some((_, gone_on))) => {
                    Some((used.clone(), gone_on.clone()))
                }
                _ => None,
            },
        };
        let Some((input, next_input)) = inputs else {
            self.skipped += 1;
            self.close();
            return;
        };
        let continues = self
            .open
            .as_ref()
            .is_some_and(|(_, last, _)| last.to.time_boot_ms == tr.from.time_boot_ms);
        if !continues {
            self.close();
        }
        let (seg, last, last_input) = self
            .open
            .get_or_insert_with(|| (Segment::new(SegmentEnd::Terminal), tr.clone(), Vec::new()));
        seg.obs.push(tr.from.obs);
        seg.actions.push(action);
        seg.inputs.extend_from_slice(&input);
        *last = tr;
        *last_input = next_input;
        self.steps += 1;
    }

    /// Ends the open segment: terminal on a failure state, else truncated.
    pub fn close(&mut self) {
        if let Some((mut seg, last, last_input)) = self.open.take() {
            seg.end = if failure(&last.to.obs).is_some() {
                SegmentEnd::Terminal
            } else {
                SegmentEnd::Truncated {
                    last_obs: last.to.obs,
                    last_input,
                }
            };
            self.segments.push(seg);
        }
    }

    /// Closes and hands over the segments.
    pub fn take(&mut self) -> Vec<Segment> {
        self.close();
        self.pairer.reset();
        std::mem::take(&mut self.segments)
    }
}

/// Scores whole episodes flown by a deterministic policy.
#[derive(Debug, Default)]
pub struct Scorer {
    pairer: Pairer,
    flight: Option<Flight>,
    /// Episodes flown to their end.
    pub outcomes: Vec<EpisodeOutcome>,
    /// Flight steps scored.
    pub steps: u64,
}

#[derive(Debug)]
struct Flight {
    ret: f64,
    length: u32,
    started: bool,
    over: Option<Failure>,
    last: Option<Transition>,
}

impl Scorer {
    /// Handles one event; an episode counts only if it started while the
    /// scorer was listening.
    pub fn on_event(&mut self, e: &Event) {
        match e {
            Event::EpisodeStarted(_) => {
                self.pairer.reset();
                self.flight = Some(Flight {
                    ret: 0.0,
                    length: 0,
                    started: false,
                    over: None,
                    last: None,
                });
            }
            Event::EpisodeEnded(_) => {
                self.pairer.reset();
                if let Some(f) = self.flight.take() {
                    self.finish(f);
                }
            }
            Event::HandedBack(HandBack::Envelope(trip)) => {
                use metafly::companion::EnvelopeTrip as T;
                let why = match trip {
                    T::Tilt(_) => Failure::Tilt,
                    T::Floor(_) => Failure::Ground,
                    T::Wall(_) | T::Ceiling(_) => Failure::OutOfBox,
                };
                self.abort(why);
            }
            // A fallback to AUTO mid-flight: the policy lost control. No
            // `Failure` names it; `NonFinite` ("never flown on") is closest.
            Event::VehicleMode {
                armed: true, mode, ..
            } if *mode != Some(Mode::Offboard)
                && self.flight.as_ref().is_some_and(|f| f.started) =>
            {
                self.abort(Failure::NonFinite);
            }
            e => {
                if let Some(tr) = self.pairer.on_event(e) {
                    self.on_transition(tr);
                }
            }
        }
    }

    fn abort(&mut self, why: Failure) {
        if let Some(f) = &mut self.flight {
            if f.over.is_none() {
                f.over = Some(why);
                f.ret += FAILURE_REWARD;
                f.length += 1;
            }
        }
    }

    fn on_transition(&mut self, tr: Transition) {
        let Some(f) = &mut self.flight else {
            return;
        };
        if f.over.is_some() {
            return;
        }
        // The flight starts with the first step our setpoint drove; a later
        // step driven by an older answer (late on the link) still counts.
        if !f.started && !tr.followed_setpoint() {
            return;
        }
        f.started = true;
        f.ret += step_reward(&tr.to.obs);
        f.length += 1;
        self.steps += 1;
        f.last = Some(tr);
    }

    fn finish(&mut self, f: Flight) {
        // Started means at least one scored step.
        let Some(t) = &f.last else {
            return;
        };
        let dist = (t.to.state.x - f64::from(t.to.target[0]))
            .hypot(t.to.state.z - f64::from(t.to.target[1]));
        self.outcomes.push(EpisodeOutcome {
            seed: self.outcomes.len() as u64,
            ret: f.ret,
            length: f.length,
            failure: f.over.or(failure(&t.to.obs)),
            final_distance_m: dist,
        });
    }
}

// ---------------------------------------------------------------------------
// The report.

#[derive(Clone, Debug, serde::Serialize)]
struct Row {
    policy: &'static str,
    mean_return: f64,
    arrival_rate: f64,
    failure_rate: f64,
    flights: usize,
    flight_s: f64,
}

impl Row {
    fn new(policy: &'static str, e: &EvalSummary, flight_steps: u64) -> Row {
        Row {
            policy,
            mean_return: e.mean_return,
            arrival_rate: e.arrival_rate,
            failure_rate: e.failure_rate,
            flights: e.episodes,
            flight_s: flight_steps as f64 / RATE_HZ,
        }
    }
}

#[derive(serde::Serialize)]
struct Summary<'a> {
    mode: &'a str,
    policy: String,
    demos: String,
    demo_pairs: usize,
    out: Option<String>,
    kept: Option<Choice>,
    inner_steps: &'a [InnerStepReport],
    adaptation_flight_s: f64,
    adaptation_pairs: u64,
    segments: usize,
    compute_s: f64,
    evaluation: &'a [Row],
    stopped: &'a str,
    envelope_trips: u64,
    link: Option<LinkStats>,
}

fn print_table(rows: &[Row], flight_s: f64, pairs: u64, compute_s: f64, steps: usize) {
    eprintln!(
        "{:<10} {:>10} {:>9} {:>9} {:>8} {:>10}",
        "policy", "return", "arrival", "failures", "flights", "flight s"
    );
    for r in rows {
        eprintln!(
            "{:<10} {:>10.1} {:>8.0}% {:>8.0}% {:>8} {:>10.1}",
            r.policy,
            r.mean_return,
            100.0 * r.arrival_rate,
            100.0 * r.failure_rate,
            r.flights,
            r.flight_s
        );
    }
    eprintln!(
        "adaptation: {steps} inner steps, {flight_s:.1} s of flight ({pairs} pairs), compute {compute_s:.2} s"
    );
}

fn bar(k: u32, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(u64::from(k));
    b.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} step {pos}/{len} {msg}",
        )
        .expect("valid template"),
    );
    b
}

/// A line above the bar (plain stderr when the bar is hidden).
fn say(b: &ProgressBar, line: String) {
    if b.is_hidden() {
        eprintln!("{line}");
    } else {
        b.println(line);
    }
}

fn step_line(r: &InnerStepReport) -> String {
    format!(
        "step {}: {} pairs in {} segments ({} terminal), D loss {:.3}, GAIL reward {:.3}, KL {:.4}, BC {:.4}{}, {:.2} s",
        r.step,
        r.samples,
        r.segments,
        r.terminal_segments,
        r.disc_loss,
        r.mean_gail_reward,
        r.approx_kl,
        r.bc_loss,
        if r.rolled_back {
            format!(
                ", ROLLED BACK ({})",
                r.rollback_reason.as_deref().unwrap_or("?")
            )
        } else {
            String::new()
        },
        r.compute_s
    )
}

fn save(file: &PolicyFile, out: &Path) -> Result<()> {
    super::common::save_policy(file, out).with_context(|| format!("--out {}", out.display()))
}

pub fn run(a: AdaptArgs) -> Result<ExitCode> {
    let s = setup(&a)?;
    if a.offline {
        offline(&a, s)
    } else {
        runtime()?.block_on(online(&a, s))
    }
}

// ---------------------------------------------------------------------------
// Offline: the in-process SITL core.

fn offline(a: &AdaptArgs, s: Setup) -> Result<ExitCode> {
    let name = a.scenario.as_deref().unwrap_or("default");
    let scenario = super::bench::scenario_arg(name).context("--scenario")?;
    let t0 = Instant::now();
    let b = bar(a.steps, a.quiet);
    let (adapted, reports) = adapt_offline(
        &s.policy,
        &s.demos,
        &scenario,
        &s.cfg,
        s.steps_per_inner,
        a.seed,
        |r| {
            say(&b, step_line(r));
            b.inc(1);
        },
    )?;
    b.finish_and_clear();
    let compute_s = t0.elapsed().as_secs_f64();
    let params = |seed| scenario.episode_params(seed);
    let (before, _) =
        metafly::learn::eval::evaluate(&mut s.policy.policy(), params, a.eval_seed, a.eval_flights);
    let (after, _) =
        metafly::learn::eval::evaluate(&mut adapted.policy(), params, a.eval_seed, a.eval_flights);
    let kept = choose(&before, &after);
    let steps_flown = |e: &EvalSummary| (e.mean_length * e.episodes as f64).round() as u64;
    let rows = vec![
        Row::new("original", &before, steps_flown(&before)),
        Row::new("adapted", &after, steps_flown(&after)),
    ];
    let pairs: u64 = reports.iter().map(|r| r.samples as u64).sum();
    print_table(
        &rows,
        pairs as f64 / RATE_HZ,
        pairs,
        compute_s,
        reports.len(),
    );
    let file = match kept {
        Choice::Adapted => &adapted,
        Choice::Original => &s.policy,
    };
    save(file, &s.out)?;
    eprintln!(
        "kept the {} policy on {} ({} episodes from seed {}): {}",
        if kept == Choice::Adapted {
            "adapted"
        } else {
            "original"
        },
        scenario.name,
        a.eval_flights,
        a.eval_seed,
        s.out.display()
    );
    if a.json {
        let sum = Summary {
            mode: "offline",
            policy: a.policy.display().to_string(),
            demos: a.demos.display().to_string(),
            demo_pairs: s.demos.pairs.len(),
            out: Some(s.out.display().to_string()),
            kept: Some(kept),
            inner_steps: &reports,
            adaptation_flight_s: pairs as f64 / RATE_HZ,
            adaptation_pairs: pairs,
            segments: reports.iter().map(|r| r.segments).sum(),
            compute_s,
            evaluation: &rows,
            stopped: "done",
            envelope_trips: 0,
            link: None,
        };
        println!("{}", serde_json::to_string(&sum)?);
    }
    Ok(ExitCode::SUCCESS)
}

// ---------------------------------------------------------------------------
// Online: over MAVLink.

/// SIGINT / SIGTERM seen at any time of the run (one listener for the
/// whole process, so a signal between two driver runs is not lost).
#[derive(Default)]
struct Signals {
    fired: AtomicBool,
    notify: tokio::sync::Notify,
}

impl Signals {
    fn start() -> Arc<Signals> {
        let s = Arc::new(Signals::default());
        let s2 = s.clone();
        tokio::spawn(async move {
            super::fly::interrupted().await;
            s2.fired.store(true, Ordering::SeqCst);
            s2.notify.notify_waiters();
        });
        s
    }

    fn fired(&self) -> bool {
        self.fired.load(Ordering::SeqCst)
    }

    async fn wait(&self) {
        let n = self.notify.notified();
        if self.fired() {
            return;
        }
        n.await;
    }
}

struct Online {
    driver: Driver<Companion>,
    /// The signing timestamp file's keeper, with `--sign-timestamp-file`.
    keeper: Option<link_opts::TimestampKeeper>,
    signals: Arc<Signals>,
    quiet: bool,
    trips: u64,
}

/// How a driver run ended.
enum Ended {
    /// The phase's goal was met.
    Done,
    Interrupted,
    LinkLost(IoError),
}

impl Online {
    /// Runs the driver until `goal` resolves or `handle` (which sees every
    /// event) returns true — then the companion hands back and stops — or
    /// a signal, or a link failure.
    async fn run(
        &mut self,
        goal: impl std::future::Future<Output = ()>,
        mut handle: impl FnMut(&Event) -> bool,
    ) -> Result<Ended> {
        let reached = tokio::sync::Notify::new();
        let reached_flag = Cell::new(false);
        let quiet = self.quiet;
        let trips = Cell::new(0u64);
        let on = |n: Note<'_, Event>, link: &LinkStats| {
            let Note::Event(e) = n else {
                if let Note::Link { what, .. } = n {
                    eprintln!("link: {what}");
                }
                return;
            };
            match &e {
                Event::Status(s) if !quiet => eprintln!("{}", s.line(Some(link))),
                Event::VehicleFound { sysid, compid } => {
                    eprintln!("vehicle {sysid}:{compid} heard")
                }
                Event::CommandAck { command, result } if *result != AckResult::Accepted => {
                    eprintln!("vehicle refused command {command}: {result:?}")
                }
                Event::HandedBack(HandBack::Envelope(t)) => {
                    trips.set(trips.get() + 1);
                    eprintln!("safety envelope: {t}: control handed back to AUTO")
                }
                Event::ControlResumed => eprintln!("safety envelope: control taken again"),
                Event::LinkLost => eprintln!("link lost: no fresh state"),
                Event::LinkRestored => eprintln!("link restored"),
                _ => {}
            }
            if handle(&e) && !reached_flag.get() {
                reached_flag.set(true);
                reached.notify_one();
            }
        };
        let signals = self.signals.clone();
        let stop = async {
            tokio::select! {
                _ = signals.wait() => {}
                _ = goal => {}
                _ = reached.notified() => {}
            }
        };
        let r = match self.keeper.as_mut() {
            // The timestamp reservation is renewed while frames are signed.
            Some(k) => tokio::select! {
                r = self.driver.run(stop, on) => r,
                _ = k.keep() => unreachable!("keep never returns"),
            },
            None => self.driver.run(stop, on).await,
        };
        self.trips += trips.get();
        match r {
            Err(e @ (IoError::NoPeer { .. } | IoError::PeerSilent { .. })) => {
                Ok(Ended::LinkLost(e))
            }
            Err(e) => Err(e.into()),
            Ok(_) if self.signals.fired() => Ok(Ended::Interrupted),
            Ok(_) => Ok(Ended::Done),
        }
    }

    fn restart(&mut self, pilot: Pilot) {
        self.driver.endpoint_mut().restart(Instant::now(), pilot);
    }

    /// Lets the vehicle finish its episode on its own controller.
    async fn wait_disarmed(&mut self) -> Result<Ended> {
        self.restart(Pilot::Vehicle { arm: false });
        if self.driver.endpoint().status().armed != Some(true) {
            return Ok(Ended::Done);
        }
        self.run(std::future::pending(), |e| {
            matches!(e, Event::VehicleMode { armed: false, .. })
        })
        .await
    }
}

async fn online(a: &AdaptArgs, s: Setup) -> Result<ExitCode> {
    let Setup {
        policy,
        demos,
        out,
        cfg,
        steps_per_inner,
    } = s;
    let timeout = seconds("--timeout", a.timeout)?;
    let envelope = if a.no_envelope {
        None
    } else {
        Some(SafetyEnvelope {
            margin_m: a.envelope_margin,
            tilt_limit_rad: a.tilt_limit_deg.to_radians(),
            ..SafetyEnvelope::default()
        })
    };
    let ccfg = CompanionConfig {
        vehicle_sysid: (a.sysid != 0).then_some(a.sysid),
        episodes: u32::MAX,
        lockstep: a.lockstep,
        step_events: true,
        pilot: Pilot::Policy,
        on_shutdown: OnShutdown::HandBack,
        envelope,
        ..CompanionConfig::default()
    };
    ccfg.validate().context("safety envelope")?;
    let tlog = a
        .tlog
        .as_ref()
        .map(|p| TlogWriter::create(p).context("--tlog"))
        .transpose()?;
    let t_setup = Instant::now();
    let mut adapter = Adapter::new(&policy, &demos, cfg.clone(), a.seed)?;
    let mut compute_s = t_setup.elapsed().as_secs_f64();
    let own_sysid = ccfg.vehicle_sysid.unwrap_or(1);
    let signing = a.signing.to_config()?;
    let companion = Companion::new(ccfg, Box::new(adapter.sampler(a.seed))).context("companion")?;
    let link = Link::open(&a.connect).await?;
    let bound = link
        .local_addr()
        .map_or(String::new(), |l| format!(" (local {l})"));
    eprintln!(
        "metafly adapt: {}{bound}, policy {}, {} demo pairs, {} inner steps of {:.1} s flight",
        a.connect,
        a.policy.display(),
        demos.pairs.len(),
        a.steps,
        steps_per_inner as f64 / RATE_HZ
    );
    let (driver, keeper) =
        link_opts::companion_driver(companion, own_sysid, signing.as_ref(), link, tlog, timeout)?;
    let mut on = Online {
        driver,
        keeper,
        signals: Signals::start(),
        quiet: a.quiet,
        trips: 0,
    };
    let b = bar(a.steps, a.quiet);
    let mut reports: Vec<InnerStepReport> = Vec::new();
    let mut pairs_flown = 0u64;
    let mut segments = 0usize;

    // What to say and do when the run stops early.
    let stop_early = |why: Ended, reports: &[InnerStepReport], pairs: u64| -> ExitCode {
        let what = format!(
            "{} of {} inner steps done, {pairs} pairs ({:.1} s of flight) collected",
            reports.len(),
            a.steps,
            pairs as f64 / RATE_HZ
        );
        match why {
            Ended::LinkLost(e) => {
                eprintln!("error: {e}; adaptation stopped: {what}; the input policy is kept, nothing written");
                ExitCode::from(1)
            }
            _ => {
                eprintln!("interrupted: {what}; the input policy is untouched, nothing written");
                ExitCode::from(130)
            }
        }
    };

    for k in 0..a.steps {
        // Fly the sampler until the budget is in.
        if k > 0 {
            let sampler = adapter.sampler(a.seed ^ (u64::from(k) << 32));
            on.driver.endpoint_mut().set_policy(Box::new(sampler));
            on.restart(Pilot::Policy);
        }
        b.set_message("flying");
        let mut c = Collector::with_history(steps_per_inner, policy.history());
        let ended = on
            .run(std::future::pending(), |e| {
                c.on_event(e);
                c.full()
            })
            .await?;
        let segs = c.take();
        if !matches!(ended, Ended::Done) {
            let n = pairs_flown + c.steps as u64;
            b.finish_and_clear();
            return Ok(stop_early(ended, &reports, n));
        }
        pairs_flown += c.steps as u64;
        segments += segs.len();
        // Learn while the vehicle holds in AUTO.
        b.set_message("computing");
        let (tx, rx) = tokio::sync::oneshot::channel();
        let mut ad = adapter;
        std::thread::spawn(move || {
            let r = ad.inner_step(&segs);
            let _ = tx.send((ad, r));
        });
        on.restart(Pilot::Vehicle { arm: false });
        let result = RefCell::new(None);
        let goal = async {
            if let Ok(v) = rx.await {
                *result.borrow_mut() = Some(v);
            }
        };
        let ended = on.run(goal, |_| false).await?;
        if !matches!(ended, Ended::Done) {
            b.finish_and_clear();
            return Ok(stop_early(ended, &reports, pairs_flown));
        }
        let Some((ad, r)) = result.into_inner() else {
            anyhow::bail!("the adaptation thread ended without a result");
        };
        adapter = ad;
        let r = r?;
        compute_s += r.compute_s;
        say(&b, step_line(&r));
        b.inc(1);
        reports.push(r);
    }
    b.finish_and_clear();

    // Evaluate both, deterministic, on whole episodes flown alternately.
    let adapted = adapter.policy();
    let mut scores = [Scorer::default(), Scorer::default()];
    let files = [&policy, &adapted];
    eprintln!(
        "evaluating: {} whole episodes each for the original and the adapted policy",
        a.eval_flights
    );
    for flight in 0..2 * a.eval_flights {
        let which = flight % 2;
        // The vehicle finishes its episode on its own controller before a
        // new one starts under ours.
        match on.wait_disarmed().await? {
            Ended::Done => {}
            other => return Ok(stop_early(other, &reports, pairs_flown)),
        }
        on.driver
            .endpoint_mut()
            .set_policy(Box::new(files[which].policy()));
        on.restart(Pilot::Policy);
        let sc = &mut scores[which];
        let before = sc.outcomes.len();
        let ended = on
            .run(std::future::pending(), |e| {
                sc.on_event(e);
                sc.outcomes.len() > before
            })
            .await?;
        if !matches!(ended, Ended::Done) {
            return Ok(stop_early(ended, &reports, pairs_flown));
        }
    }
    let [s_orig, s_adapt] = &scores;
    let before = EvalSummary::from_outcomes(&s_orig.outcomes);
    let after = EvalSummary::from_outcomes(&s_adapt.outcomes);
    let kept = choose(&before, &after);
    let rows = vec![
        Row::new("original", &before, s_orig.steps),
        Row::new("adapted", &after, s_adapt.steps),
    ];
    if on.signals.fired() {
        return Ok(stop_early(Ended::Interrupted, &reports, pairs_flown));
    }
    print_table(
        &rows,
        pairs_flown as f64 / RATE_HZ,
        pairs_flown,
        compute_s,
        reports.len(),
    );
    let file = match kept {
        Choice::Adapted => &adapted,
        Choice::Original => &policy,
    };
    save(file, &out)?;
    eprintln!(
        "kept the {} policy: {}",
        if kept == Choice::Adapted {
            "adapted"
        } else {
            "original"
        },
        out.display()
    );
    // Leave the vehicle to its own controller.
    on.restart(Pilot::Vehicle { arm: false });
    let _ = on.run(async {}, |_| false).await;
    if a.json {
        let sum = Summary {
            mode: "mavlink",
            policy: a.policy.display().to_string(),
            demos: a.demos.display().to_string(),
            demo_pairs: demos.pairs.len(),
            out: Some(out.display().to_string()),
            kept: Some(kept),
            inner_steps: &reports,
            adaptation_flight_s: pairs_flown as f64 / RATE_HZ,
            adaptation_pairs: pairs_flown,
            segments,
            compute_s,
            evaluation: &rows,
            stopped: "done",
            envelope_trips: on.trips,
            link: Some(on.driver.link_stats()),
        };
        println!("{}", serde_json::to_string(&sum)?);
    }
    if let Some(k) = on.keeper.take() {
        k.finish()?;
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use metafly::companion::Step;
    use metafly::frames::NedState;
    use metafly::learn::eval::ARRIVAL_RADIUS_M;
    use metafly::sim::Obs;

    fn step(t: u32, obs0: f64, thrust: Option<[f32; 2]>) -> Event {
        let mut obs: Obs = [0.0; 8];
        obs[0] = obs0;
        Event::Step(Box::new(Step {
            time_boot_ms: t,
            state: NedState {
                x: 4.0,
                z: -4.0,
                ..NedState::default()
            },
            target: [4.0, -4.0],
            obs,
            action: thrust.map(|u| u.map(|v| 2.0 * v - 1.0)),
            thrust_setpoint: thrust,
            history_reset: false,
        }))
    }

    fn servo(t: u32, raw: [u16; 2]) -> Event {
        Event::Servo {
            time_usec: t * 1000,
            servo_raw: raw,
        }
    }

    /// States 0..n, each answered with 0.5/0.5; servo `raw(k)` on state k.
    fn flight(n: u32, raw: impl Fn(u32) -> [u16; 2]) -> Vec<Event> {
        let mut v = Vec::new();
        for k in 0..n {
            v.push(step(17 * k, k as f64, Some([0.5, 0.5])));
            v.push(servo(17 * k, raw(k)));
        }
        v
    }

    #[test]
    fn segments_hold_only_steps_driven_by_our_setpoints() {
        let mut c = Collector::new(100);
        // Two fall steps (motors off), then ours.
        for e in flight(6, |k| if k <= 2 { [1000, 1000] } else { [1500, 1500] }) {
            c.on_event(&e);
        }
        c.on_event(&Event::EpisodeEnded(1));
        let segs = c.take();
        assert_eq!(segs.len(), 1);
        // Transitions 2→3, 3→4, 4→5.
        assert_eq!(
            segs[0].obs.iter().map(|o| o[0]).collect::<Vec<_>>(),
            vec![2.0, 3.0, 4.0]
        );
        assert_eq!(segs[0].actions, vec![[0.0, 0.0]; 3]);
        let mut last = [0.0; 8];
        last[0] = 5.0;
        assert_eq!(
            segs[0].end,
            SegmentEnd::Truncated {
                last_obs: last,
                last_input: vec![]
            }
        );
        assert_eq!(c.skipped, 2);
    }

    #[test]
    fn a_foreign_step_splits_and_a_failure_ends_terminal() {
        let mut c = Collector::new(100);
        // Step 3→4 was flown by someone else (AUTO after a hand-back).
        for e in flight(8, |k| if k == 4 { [1400, 1400] } else { [1500, 1500] }) {
            c.on_event(&e);
        }
        // A failure state ends the episode.
        let mut fail = [0.0; 8];
        fail[7] = -1.0;
        c.on_event(&Event::Step(Box::new(Step {
            time_boot_ms: 17 * 8,
            state: NedState::default(),
            target: [4.0, -4.0],
            obs: fail,
            action: Some([0.0, 0.0]),
            thrust_setpoint: Some([0.5, 0.5]),
            history_reset: false,
        })));
        c.on_event(&servo(17 * 8, [1500, 1500]));
        c.on_event(&Event::VehicleMode {
            armed: false,
            mode: Some(Mode::Idle),
            custom_mode: 0,
        });
        let segs = c.take();
        assert_eq!(segs.len(), 2, "{segs:?}");
        assert_eq!(segs[0].obs.len(), 3);
        assert!(matches!(segs[0].end, SegmentEnd::Truncated { .. }));
        assert_eq!(segs[1].obs.len(), 4);
        assert_eq!(segs[1].end, SegmentEnd::Terminal);
        assert_eq!(c.steps, 7);
    }

    /// Every state a sampler acted on and the input it computed there.
    type InputLog = std::sync::Arc<std::sync::Mutex<Vec<(Obs, Vec<f64>)>>>;

    /// The adapter's sampler, logging the input it computed at every state.
    struct Logged {
        sampler: metafly::learn::adapt::Sampler,
        log: InputLog,
    }
    impl metafly::policy::Policy for Logged {
        fn act(&mut self, obs: &Obs) -> metafly::sim::Action {
            let a = self.sampler.act(obs);
            let input = self.sampler.last_input().to_vec();
            self.log.lock().unwrap().push((*obs, input));
            a
        }
        fn reset(&mut self) {
            self.sampler.reset();
        }
    }

    /// A random policy over a 3-step history whose means stay near hover.
    fn history_policy() -> PolicyFile {
        use metafly::nn::{Activation, ActorCritic};
        use rand::SeedableRng;
        let spec = HistorySpec::new(3);
        let model = ActorCritic::mlp_64x64(spec.input_dim(), 2, Activation::Tanh);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let mut params = model.init::<f32, _>(-0.5, &mut rng);
        let parts = model.split_mut(&mut params);
        let out = model.actor.layer_mut(parts.actor, 2);
        out.w.iter_mut().for_each(|w| *w *= 0.05);
        let norm = metafly::policy::Normaliser::identity_dim(spec.input_dim());
        PolicyFile::with_history(model, params, norm, spec, Default::default()).unwrap()
    }

    #[test]
    fn over_the_link_segments_carry_exactly_the_inputs_the_sampler_used() {
        use metafly::companion::{Companion, CompanionConfig, Pilot};
        use metafly::mav::proto::{Envelope, COMPANION_COMPID};
        use metafly::vehicle::{Vehicle, VehicleConfig};
        use std::time::Duration;
        let policy = history_policy();
        let demos = metafly::experiments::adapt::auto_demos(
            &metafly::sim::scenario::Scenario::shipped("default").unwrap(),
            1 << 42,
            1,
        );
        let cfg = AdaptConfig {
            bc_steps: 5,
            disc_pretrain_steps: 5,
            ..AdaptConfig::default()
        };
        let mut ad = Adapter::new(&policy, &demos, cfg, 1).unwrap();
        let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let pilot = Logged {
            sampler: ad.sampler(2),
            log: log.clone(),
        };
        // The SITL vehicle and the companion, sans-IO on virtual time, the
        // messages handed over directly. Ten steps into a segment the link
        // drops the vehicle's messages for one state (a 33 ms gap: the
        // companion keeps the history, the pairer drops the transition),
        // ten steps into the next one for three (67 ms: the history is
        // reset).
        let t0 = std::time::Instant::now();
        let mut now = t0;
        let mut v = Vehicle::new(
            VehicleConfig {
                first_seed: 31,
                ..VehicleConfig::default()
            },
            t0,
        );
        let ccfg = CompanionConfig {
            step_events: true,
            pilot: Pilot::Policy,
            episodes: u32::MAX,
            ..CompanionConfig::default()
        };
        let mut c = Companion::new(ccfg, Box::new(pilot)).unwrap();
        c.handle_timeout(t0);
        let mut collector = Collector::with_history(600, policy.history());
        let mut acted = Vec::new();
        let mut drop_until: Option<std::time::Instant> = None;
        let mut drops = 0;
        while !collector.full() && now < t0 + Duration::from_secs(30) {
            loop {
                let mut moved = false;
                while let Some(m) = v.poll_transmit() {
                    moved = true;
                    if drop_until.is_none_or(|u| now > u) {
                        let msg = Envelope {
                            sysid: 1,
                            compid: 1,
                            msg: m,
                        };
                        c.handle_message(now, msg);
                    }
                }
                while let Some(m) = c.poll_transmit() {
                    moved = true;
                    let msg = Envelope {
                        sysid: 1,
                        compid: COMPANION_COMPID,
                        msg: m,
                    };
                    v.handle_message(now, msg);
                }
                while let Some(e) = c.poll_event() {
                    moved = true;
                    if let Event::Step(s) = &e {
                        if s.action.is_some() {
                            acted.push((**s).clone());
                        }
                    }
                    collector.on_event(&e);
                }
                if !moved {
                    break;
                }
            }
            let open = collector.open.as_ref().map_or(0, |o| o.0.obs.len());
            // (A segment cut by a lost state stays open until the next
            // transition: wait well past the last loss.)
            let quiet = drop_until.is_none_or(|u| now > u + Duration::from_millis(200));
            if drops < 2 && open == 10 && quiet {
                let lost = if drops == 0 { 20 } else { 55 };
                drop_until = Some(now + Duration::from_millis(lost));
                drops += 1;
            }
            let next = [v.poll_timeout(), c.poll_timeout()]
                .into_iter()
                .flatten()
                .min()
                .expect("the vehicle always has a timer");
            now = now.max(next);
            if v.poll_timeout().is_some_and(|t| t <= now) {
                v.handle_timeout(now);
            }
            if c.poll_timeout().is_some_and(|t| t <= now) {
                c.handle_timeout(now);
            }
        }
        assert!(collector.full(), "the budget was flown");
        assert_eq!(drops, 2, "both losses happened mid-segment");
        let segs = collector.take();
        // Every answered state, its Step and the sampler's own input.
        let log = log.lock().unwrap();
        assert_eq!(log.len(), acted.len());
        let d = policy.history().input_dim();
        let mut from = 0;
        let mut resumed_with_a_past = 0;
        for seg in &segs {
            assert_eq!(seg.inputs.len(), seg.obs.len() * d);
            // Segments are in flight order: find each one's run of states.
            let k = (from..acted.len())
                .find(|&k| acted[k..].iter().zip(&seg.obs).all(|(s, o)| s.obs == *o))
                .expect("each segment is a run of answered states");
            for (i, row) in seg.inputs.chunks_exact(d).enumerate() {
                assert_eq!(log[k + i].0, seg.obs[i]);
                assert_eq!(row, &log[k + i].1[..], "state {} of a segment", i);
            }
            if !acted[k].history_reset
                && seg.inputs[8..18] != [0., 0., 0., 0., 0., 0., 0., 0., -1., -1.]
            {
                resumed_with_a_past += 1;
            }
            from = k + seg.obs.len();
        }
        assert!(segs.len() >= 3, "{} segments", segs.len());
        assert!(
            resumed_with_a_past >= 1,
            "the one-state gap starts a segment inside a continuing history"
        );
        assert!(acted.iter().filter(|s| s.history_reset).count() >= 3);
        // The learner accepts them: its checks find every row consistent.
        let r = ad.inner_step(&segs).unwrap();
        assert_eq!(r.samples, 600);
    }

    #[test]
    fn the_budget_caps_the_collection() {
        let mut c = Collector::new(3);
        for e in flight(10, |_| [1500, 1500]) {
            c.on_event(&e);
        }
        assert!(c.full());
        let segs = c.take();
        assert_eq!(segs.iter().map(|s| s.obs.len()).sum::<usize>(), 3);
    }

    #[test]
    fn scores_count_whole_episodes_and_envelope_trips_fail() {
        let mut s = Scorer::default();
        // Not started while listening: ignored.
        for e in flight(4, |_| [1500, 1500]) {
            s.on_event(&e);
        }
        s.on_event(&Event::EpisodeEnded(1));
        assert!(s.outcomes.is_empty());
        s.on_event(&Event::EpisodeStarted(2));
        for e in flight(5, |_| [1500, 1500]) {
            s.on_event(&e);
        }
        s.on_event(&Event::EpisodeEnded(2));
        assert_eq!(s.outcomes.len(), 1);
        let o = s.outcomes[0];
        assert_eq!(o.length, 4);
        assert!(o.failure.is_none());
        assert!(o.final_distance_m < ARRIVAL_RADIUS_M);
        // obs[4] = obs[5] = 0: on target, 20 per step.
        assert!((o.ret - 80.0).abs() < 1e-9, "{}", o.ret);
        s.on_event(&Event::EpisodeStarted(3));
        for e in flight(3, |_| [1500, 1500]) {
            s.on_event(&e);
        }
        s.on_event(&Event::HandedBack(HandBack::Envelope(
            metafly::companion::EnvelopeTrip::Floor(0.2),
        )));
        for e in flight(3, |_| [1500, 1500]) {
            s.on_event(&e);
        }
        s.on_event(&Event::EpisodeEnded(3));
        let o = s.outcomes[1];
        assert_eq!(o.failure, Some(Failure::Ground));
        assert!((o.ret - (40.0 + FAILURE_REWARD)).abs() < 1e-9, "{}", o.ret);
    }

    #[test]
    fn the_output_never_names_the_input() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("meta.json");
        std::fs::write(&p, b"{}").unwrap();
        assert!(same_file(&p, &dir.path().join("./meta.json")));
        assert!(!same_file(&p, &dir.path().join("meta.adapted.json")));
        let args = |out: Option<PathBuf>| AdaptArgs {
            connect: DEFAULT_COMPANION.parse().unwrap(),
            policy: p.clone(),
            demos: dir.path().join("d.jsonl"),
            steps: 1,
            trainable: None,
            out,
            flight_seconds_per_step: 1.0,
            eval_flights: 1,
            seed: 0,
            lockstep: false,
            envelope_margin: 0.3,
            tilt_limit_deg: 75.0,
            no_envelope: false,
            timeout: 1.0,
            sysid: 1,
            tlog: None,
            offline: false,
            scenario: None,
            eval_seed: 1000,
            signing: link_opts::SigningArgs::default(),
            json: false,
            quiet: true,
        };
        assert_eq!(out_path(&args(None)), dir.path().join("meta.adapted.json"));
        let err = setup(&args(Some(p.clone()))).err().unwrap().to_string();
        assert!(err.contains("never overwrites"), "{err}");
    }
}
