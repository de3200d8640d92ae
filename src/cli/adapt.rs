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
//! The sequence is the library's `learn::adapt::Session`, flown over the
//! link by `io::adapt::Online` or, with `--offline`, by
//! `learn::adapt::drive_offline`; what is printed and the `--json` summary
//! are built by `learn::adapt::report`. This file turns the flags into
//! their configuration and prints.
//!
//! Exit codes: 0 done; 1 link lost (the input policy is kept, nothing is
//! written, what was collected is reported); 2 bad arguments, refused
//! inputs or a diverged adaptation; 130 interrupted (nothing written).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use metafly::companion::{CompanionConfig, OnShutdown, Pilot, SafetyEnvelope};
use metafly::io::adapt::{Online, OnlineConfig, Report, Stopped};
use metafly::io::url::DEFAULT_COMPANION;
use metafly::io::Connection;
use metafly::learn::adapt::report::{self, Row, Summary, RATE_HZ};
use metafly::learn::adapt::{
    check_demos_for_history, drive_offline, AdaptConfig, Choice, Finished, Session, SessionConfig,
    Trainable,
};
use metafly::learn::demos::Demos;
use metafly::mav::tlog::TlogWriter;
use metafly::mav::LinkStats;
use metafly::policy::PolicyFile;

use super::fly::{runtime, seconds};
use super::link_opts;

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

fn session(a: &AdaptArgs, s: &Setup) -> Result<Session> {
    let cfg = SessionConfig {
        steps_per_inner: s.steps_per_inner,
        eval_flights: a.eval_flights,
        seed: a.seed,
        identify: !a.no_guard,
    };
    Ok(Session::new(&s.policy, &s.demos, s.cfg.clone(), cfg)?)
}

/// Prints the table of a finished session and writes the kept file; `on`
/// says where it was evaluated.
fn conclude(s: &Setup, f: &Finished, on: &str) -> Result<(Vec<Row>, Choice)> {
    let Some((rows, kept)) = report::evaluation(f) else {
        anyhow::bail!("the adaptation session ended without its evaluation");
    };
    if let Some(line) = report::guard_report(f).0 {
        eprintln!("{line}");
    }
    for line in report::table(&rows, f) {
        eprintln!("{line}");
    }
    let out = &s.out;
    super::common::save_policy(f.kept_policy(&s.policy), out)
        .with_context(|| format!("--out {}", out.display()))?;
    let which = if kept == Choice::Adapted {
        "adapted"
    } else {
        "original"
    };
    eprintln!("kept the {which} policy{on}: {}", out.display());
    Ok((rows, kept))
}

/// The `--json` summary of a finished session.
fn print_json(
    a: &AdaptArgs,
    s: &Setup,
    f: &Finished,
    mode: &str,
    (rows, kept): &(Vec<Row>, Choice),
    trips: u64,
    link: Option<LinkStats>,
) -> Result<()> {
    let (policy, demos) = (a.policy.display(), a.demos.display());
    let out = s.out.display().to_string();
    let n = s.demos.pairs.len();
    let sum = Summary::new(
        mode,
        policy.to_string(),
        demos.to_string(),
        n,
        out,
        f,
        (rows, *kept),
        trips,
        link,
    );
    println!("{}", serde_json::to_string(&sum)?);
    Ok(())
}

fn offline(a: &AdaptArgs, s: Setup) -> Result<ExitCode> {
    let name = a.scenario.as_deref().unwrap_or("default");
    let scenario = super::bench::scenario_arg(name).context("--scenario")?;
    let b = bar(a.steps, a.quiet);
    let mut session = session(a, &s)?;
    drive_offline(&mut session, &scenario, a.eval_seed, |r, _| {
        say(&b, report::step_line(r));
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
        print_json(a, &s, &f, "offline", &concluded, 0, None)?;
    }
    Ok(ExitCode::SUCCESS)
}

async fn online(a: &AdaptArgs, s: Setup) -> Result<ExitCode> {
    let timeout = seconds("--timeout", a.timeout)?;
    let envelope = (!a.no_envelope).then(|| SafetyEnvelope {
        margin_m: a.envelope_margin,
        tilt_limit_rad: a.tilt_limit_deg.to_radians(),
        ..SafetyEnvelope::default()
    });
    let companion = CompanionConfig {
        vehicle_sysid: (a.sysid != 0).then_some(a.sysid),
        episodes: u32::MAX,
        lockstep: a.lockstep,
        step_events: true,
        pilot: Pilot::Policy,
        on_shutdown: OnShutdown::HandBack,
        envelope,
        ..CompanionConfig::default()
    };
    companion.validate().context("safety envelope")?;
    let tlog = a
        .tlog
        .as_ref()
        .map(|p| TlogWriter::create(p).context("--tlog"));
    let tlog = tlog.transpose()?;
    let mut session = session(a, &s)?;
    let cfg = OnlineConfig {
        connect: a.connect.clone(),
        companion,
        signing: a.signing.to_config()?,
        tlog,
        timeout,
        quiet: a.quiet,
        history: s.policy.history(),
    };
    let opened = |local: Option<std::net::SocketAddr>| {
        let bound = local.map_or(String::new(), |l| format!(" (local {l})"));
        eprintln!(
            "metafly adapt: {}{bound}, policy {}, {} demo pairs, {} inner steps of {:.1} s flight",
            a.connect,
            a.policy.display(),
            s.demos.pairs.len(),
            a.steps,
            s.steps_per_inner as f64 / RATE_HZ
        );
    };
    let mut on = Online::open(cfg, &mut session, opened, link_opts::warn_unpersisted).await?;
    let b = bar(a.steps, a.quiet);
    let mut report = |r: Report<'_>| match r {
        Report::Line(l) => eprintln!("{l}"),
        Report::Flying => b.set_message("flying"),
        Report::Computing => b.set_message("computing"),
        Report::Stepped(r) => {
            say(&b, report::step_line(r));
            b.inc(1);
        }
        Report::Evaluating => {
            b.finish_and_clear();
            eprintln!(
                "evaluating: {} whole episodes each for the original and the adapted policy",
                a.eval_flights
            );
        }
    };
    if let Some(e) = on.adapt(&mut session, &mut report).await? {
        b.finish_and_clear();
        let what = format!(
            "{} of {} inner steps done, {} pairs ({:.1} s of flight) collected",
            e.steps_done,
            a.steps,
            e.pairs,
            e.pairs as f64 / RATE_HZ
        );
        return Ok(match e.why {
            Stopped::LinkLost(e) => {
                eprintln!("error: {e}; adaptation stopped: {what}; the input policy is kept, nothing written");
                ExitCode::from(1)
            }
            Stopped::Interrupted => {
                eprintln!("interrupted: {what}; the input policy is untouched, nothing written");
                ExitCode::from(130)
            }
        });
    }
    let f = session.finish();
    let concluded = conclude(&s, &f, "")?;
    on.release(&mut report).await;
    if a.json {
        let (trips, link) = (on.envelope_trips(), Some(on.link_stats()));
        print_json(a, &s, &f, "mavlink", &concluded, trips, link)?;
    }
    on.finish()?;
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
