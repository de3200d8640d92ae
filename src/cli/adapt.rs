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
//! The sequence is the library's `learn::adapt::Session`; this file only
//! carries out its orders over the link (collection by
//! `learn::adapt::Collector`, scoring by `companion::score::Scorer`) or, with
//! `--offline`, hands it to `learn::adapt::drive_offline`, and prints.
//!
//! Exit codes: 0 done; 1 link lost (the input policy is kept, nothing is
//! written, what was collected is reported); 2 bad arguments, refused
//! inputs or a diverged adaptation; 130 interrupted (nothing written).

use std::cell::{Cell, RefCell};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use metafly::companion::score::Scorer;
use metafly::companion::{
    Companion, CompanionConfig, Event, HandBack, OnShutdown, Pilot, SafetyEnvelope,
};
use metafly::io::url::DEFAULT_COMPANION;
use metafly::io::{Connection, Driver, IoError, Link, Note, Shutdown};
use metafly::learn::adapt::{
    check_demos_for_history, drive_offline, AdaptConfig, Choice, Collector, Finished,
    InnerStepReport, Order, Segment, Session, SessionConfig, Trainable,
};
use metafly::learn::demos::Demos;
use metafly::learn::eval::{EpisodeOutcome, EvalSummary};
use metafly::mav::proto::AckResult;
use metafly::mav::tlog::TlogWriter;
use metafly::mav::LinkStats;
use metafly::policy::{HistorySpec, PolicyFile};

use super::fly::{runtime, seconds};
use super::link_opts;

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
    /// Adapt the network only: do not identify the vehicle from the flight
    /// and guard the adapted policy with the estimate.
    #[arg(long)]
    pub no_guard: bool,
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
    #[arg(long, default_value_t = metafly::learn::seeds::EVALUATION_SEED)]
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
    /// The vehicle model identified from the flight (the adapted file's
    /// guard), why there is none, or null without identification.
    guard: serde_json::Value,
}

/// The identification of a finished session: a status line and its JSON.
fn guard_report(f: &Finished) -> (Option<String>, serde_json::Value) {
    match &f.identified {
        None => (None, serde_json::Value::Null),
        Some(Ok(id)) => {
            let d = &id.dynamics;
            let line = format!(
                "vehicle identified from {} steps of the flight: thrust/mass rear {:.3} front {:.3} (nominal 1), wind/mass ({:.1}, {:.1}), motor lag {:.1} ms, residual {:.5}; the adapted file is guarded with it",
                id.samples,
                d.motor_gain[0] / d.mass_scale,
                d.motor_gain[1] / d.mass_scale,
                d.wind[0] / d.mass_scale,
                d.wind[1] / d.mass_scale,
                1e3 * d.motor_lag_s,
                id.residual
            );
            let v = serde_json::json!({
                "dynamics": d,
                "samples": id.samples,
                "residual": id.residual,
            });
            (Some(line), v)
        }
        Some(Err(e)) => (
            Some(format!("no new guard: {e}")),
            serde_json::json!({ "refused": e.to_string() }),
        ),
    }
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
        let rt = runtime()?;
        let r = rt.block_on(online(&a, s));
        // An inner step still computing after an interrupt is abandoned,
        // not waited for.
        rt.shutdown_background();
        r
    }
}

fn session_config(a: &AdaptArgs, s: &Setup) -> SessionConfig {
    SessionConfig {
        steps_per_inner: s.steps_per_inner,
        eval_flights: a.eval_flights,
        seed: a.seed,
        identify: !a.no_guard,
    }
}

/// The table and the kept file of a finished session; `on` says where it
/// was evaluated.
fn conclude(s: &Setup, f: &Finished, on: &str) -> Result<(Vec<Row>, Choice)> {
    let (Some(before), Some(after), Some(kept)) = (&f.original_eval, &f.adapted_eval, f.kept)
    else {
        anyhow::bail!("the adaptation session ended without its evaluation");
    };
    if let Some(line) = guard_report(f).0 {
        eprintln!("{line}");
    }
    let rows = vec![
        Row::new("original", before, f.eval_steps[0]),
        Row::new("adapted", after, f.eval_steps[1]),
    ];
    print_table(
        &rows,
        f.pairs as f64 / RATE_HZ,
        f.pairs,
        f.compute_s,
        f.reports.len(),
    );
    save(f.kept_policy(&s.policy), &s.out)?;
    eprintln!(
        "kept the {} policy{on}: {}",
        if kept == Choice::Adapted {
            "adapted"
        } else {
            "original"
        },
        s.out.display()
    );
    Ok((rows, kept))
}

/// The `--json` summary of a finished session.
fn print_json(
    a: &AdaptArgs,
    s: &Setup,
    f: &Finished,
    mode: &str,
    (rows, kept): (Vec<Row>, Choice),
    envelope_trips: u64,
    link: Option<LinkStats>,
) -> Result<()> {
    let sum = Summary {
        mode,
        policy: a.policy.display().to_string(),
        demos: a.demos.display().to_string(),
        demo_pairs: s.demos.pairs.len(),
        out: Some(s.out.display().to_string()),
        kept: Some(kept),
        inner_steps: &f.reports,
        adaptation_flight_s: f.pairs as f64 / RATE_HZ,
        adaptation_pairs: f.pairs,
        segments: f.segments,
        compute_s: f.compute_s,
        evaluation: &rows,
        stopped: "done",
        envelope_trips,
        link,
        guard: guard_report(f).1,
    };
    println!("{}", serde_json::to_string(&sum)?);
    Ok(())
}

// ---------------------------------------------------------------------------
// Offline: the in-process SITL core.

fn offline(a: &AdaptArgs, s: Setup) -> Result<ExitCode> {
    let name = a.scenario.as_deref().unwrap_or("default");
    let scenario = super::bench::scenario_arg(name).context("--scenario")?;
    let b = bar(a.steps, a.quiet);
    let mut session = Session::new(&s.policy, &s.demos, s.cfg.clone(), session_config(a, &s))?;
    drive_offline(&mut session, &scenario, a.eval_seed, |r, _| {
        say(&b, step_line(r));
        b.inc(1);
    })?;
    b.finish_and_clear();
    let f = session.finish();
    let on = format!(
        " on {} ({} episodes from seed {})",
        scenario.name, a.eval_flights, a.eval_seed
    );
    let concluded = conclude(&s, &f, &on)?;
    if a.json {
        print_json(a, &s, &f, "offline", concluded, 0, None)?;
    }
    Ok(ExitCode::SUCCESS)
}

// ---------------------------------------------------------------------------
// Online: over MAVLink.

struct Online {
    driver: Driver<Companion>,
    /// The signing timestamp file's keeper, with `--sign-timestamp-file`.
    keeper: Option<link_opts::TimestampKeeper>,
    shutdown: Shutdown,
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
        let shutdown = self.shutdown.clone();
        let stop = async {
            tokio::select! {
                _ = shutdown.wait() => {}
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
            Ok(_) if self.shutdown.fired() => Ok(Ended::Interrupted),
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

    /// Flies the installed sampler until `budget` transitions are in:
    /// the segments, or how the run ended early and what it had collected.
    async fn collect(
        &mut self,
        budget: usize,
        history: HistorySpec,
    ) -> Result<Result<Vec<Segment>, (Ended, u64)>> {
        let mut c = Collector::with_history(budget, history);
        let ended = self
            .run(std::future::pending(), |e| {
                c.on_event(e);
                c.full()
            })
            .await?;
        Ok(match ended {
            Ended::Done => Ok(c.take()),
            other => Err((other, c.steps as u64)),
        })
    }
}

async fn online(a: &AdaptArgs, s: Setup) -> Result<ExitCode> {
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
    let mut session = Session::new(&s.policy, &s.demos, s.cfg.clone(), session_config(a, &s))?;
    // The companion starts out flying the first inner step's sampler.
    let Some(Order::Collect {
        sampler, budget, ..
    }) = session.poll()
    else {
        anyhow::bail!("an adaptation session starts with a flight");
    };
    let history = s.policy.history();
    let own_sysid = ccfg.vehicle_sysid.unwrap_or(1);
    let signing = a.signing.to_config()?;
    let companion = Companion::new(ccfg, sampler).context("companion")?;
    let link = Link::open(&a.connect).await?;
    let bound = link
        .local_addr()
        .map_or(String::new(), |l| format!(" (local {l})"));
    eprintln!(
        "metafly adapt: {}{bound}, policy {}, {} demo pairs, {} inner steps of {:.1} s flight",
        a.connect,
        a.policy.display(),
        s.demos.pairs.len(),
        a.steps,
        s.steps_per_inner as f64 / RATE_HZ
    );
    let (driver, keeper) =
        link_opts::companion_driver(companion, own_sysid, signing.as_ref(), link, tlog, timeout)?;
    let mut on = Online {
        driver,
        keeper,
        shutdown: Shutdown::on_signals(),
        quiet: a.quiet,
        trips: 0,
    };
    let b = bar(a.steps, a.quiet);

    // What to say and do when the run stops early.
    let stop_early = |why: Ended, steps_done: usize, pairs: u64| -> ExitCode {
        b.finish_and_clear();
        let what = format!(
            "{steps_done} of {} inner steps done, {pairs} pairs ({:.1} s of flight) collected",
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

    // Fly, learn while the vehicle holds on its own controller, fly
    // again; then evaluate. The first sampler is already the companion's.
    let mut flight_budget = Some(budget);
    loop {
        if let Some(budget) = flight_budget.take() {
            b.set_message("flying");
            match on.collect(budget, history).await? {
                Ok(segments) => session.collected(segments),
                Err((why, n)) => {
                    let pairs = session.pairs() + n;
                    return Ok(stop_early(why, session.reports().len(), pairs));
                }
            }
            continue;
        }
        let Some(order) = session.poll() else {
            anyhow::bail!("the adaptation session waits for an answer it was not given");
        };
        match order {
            Order::Collect {
                sampler, budget, ..
            } => {
                on.driver.endpoint_mut().set_policy(sampler);
                on.restart(Pilot::Policy);
                flight_budget = Some(budget);
            }
            Order::Compute(work) => {
                b.set_message("computing");
                let job = tokio::task::spawn_blocking(move || work.run());
                on.restart(Pilot::Vehicle { arm: false });
                let result = RefCell::new(None);
                let goal = async {
                    if let Ok(c) = job.await {
                        *result.borrow_mut() = Some(c);
                    }
                };
                let ended = on.run(goal, |_| false).await?;
                if !matches!(ended, Ended::Done) {
                    return Ok(stop_early(ended, session.reports().len(), session.pairs()));
                }
                let Some(c) = result.into_inner() else {
                    anyhow::bail!("the adaptation thread ended without a result");
                };
                let r = session.computed(c)?;
                say(&b, step_line(r));
                b.inc(1);
            }
            Order::Evaluate { flight, policy, .. } => {
                if flight == 0 {
                    b.finish_and_clear();
                    eprintln!(
                        "evaluating: {} whole episodes each for the original and the adapted policy",
                        a.eval_flights
                    );
                }
                // The vehicle finishes its episode on its own controller
                // before a new one starts under ours.
                match on.wait_disarmed().await? {
                    Ended::Done => {}
                    other => {
                        return Ok(stop_early(other, session.reports().len(), session.pairs()))
                    }
                }
                on.driver.endpoint_mut().set_policy(policy);
                on.restart(Pilot::Policy);
                let mut sc = Scorer::default();
                let ended = on
                    .run(std::future::pending(), |e| {
                        sc.on_event(e);
                        !sc.outcomes.is_empty()
                    })
                    .await?;
                if !matches!(ended, Ended::Done) {
                    return Ok(stop_early(ended, session.reports().len(), session.pairs()));
                }
                let o = EpisodeOutcome {
                    seed: (flight / 2) as u64,
                    ..sc.outcomes[0]
                };
                session.evaluated(o, sc.steps);
            }
            Order::Done => break,
        }
    }
    if on.shutdown.fired() {
        return Ok(stop_early(
            Ended::Interrupted,
            session.reports().len(),
            session.pairs(),
        ));
    }
    let f = session.finish();
    let concluded = conclude(&s, &f, "")?;
    // Leave the vehicle to its own controller.
    on.restart(Pilot::Vehicle { arm: false });
    let _ = on.run(async {}, |_| false).await;
    if a.json {
        let link = Some(on.driver.link_stats());
        print_json(a, &s, &f, "mavlink", concluded, on.trips, link)?;
    }
    if let Some(k) = on.keeper.take() {
        k.finish()?;
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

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
            no_guard: false,
            lockstep: false,
            envelope_margin: 0.3,
            tilt_limit_deg: 75.0,
            no_envelope: false,
            timeout: 1.0,
            sysid: 1,
            tlog: None,
            offline: false,
            scenario: None,
            eval_seed: metafly::learn::seeds::EVALUATION_SEED,
            signing: link_opts::SigningArgs::default(),
            json: false,
            quiet: true,
        };
        assert_eq!(out_path(&args(None)), dir.path().join("meta.adapted.json"));
        let err = setup(&args(Some(p.clone()))).err().unwrap().to_string();
        assert!(err.contains("never overwrites"), "{err}");
    }
}
