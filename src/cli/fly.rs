//! `metafly fly`: the companion runtime. Loads a policy file, connects to a
//! vehicle, arms, requests OFFBOARD and streams HIL_ACTUATOR_CONTROLS per
//! fresh state, with a status line per second, a clean Ctrl-C and a .tlog.
//!
//! Arguments are turned once into a validated `io::fly::FlyConfig` (policy loaded,
//! target checked, .tlog created) before any socket is opened, so a bad
//! argument or a corrupt policy file never sends a byte.
//!
//! Output: human lines on stderr; with `--json` one JSON summary on stdout
//! at exit. Exit codes: 0 done (episodes flown or `--duration` over),
//! 1 no vehicle heard / vehicle silent / link failure, 2 bad arguments or
//! policy, 130 interrupted (after the clean stop).

use std::path::PathBuf;
use std::process::ExitCode;
use std::str::FromStr;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;

use metafly::companion::CompanionConfig;
use metafly::control::guarded::{file_guard_model, guard_model};
use metafly::io::fly::{Flown, FlyConfig};
use metafly::io::url::DEFAULT_COMPANION;
use metafly::io::Connection;
use metafly::mav::tlog::TlogWriter;
use metafly::policy::PolicyFile;
use metafly::sim::params::TaskParams;

use super::link_opts::{self, SigningArgs};

/// A target `X,Z` (m) (z down: `4,-5` is 5 m up).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TargetArg(pub [f32; 2]);

impl FromStr for TargetArg {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let parts: Vec<&str> = s.split(',').collect();
        let [x, z] = parts[..] else {
            return Err(format!(
                "expected X,Z in metres (z down, e.g. 4,-5), got {s:?}"
            ));
        };
        let num = |v: &str| {
            v.trim()
                .parse::<f32>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| format!("{v:?} is not a finite number"))
        };
        Ok(TargetArg([num(x)?, num(z)?]))
    }
}

#[derive(Args, Debug)]
pub struct FlyArgs {
    /// Where the vehicle is: udpin:HOST:PORT, udpout:HOST:PORT, tcpin:HOST:PORT,
    /// tcpout:HOST:PORT or serial:PATH[:BAUD].
    #[arg(long, default_value = DEFAULT_COMPANION)]
    pub connect: Connection,
    /// Policy file to fly.
    #[arg(long)]
    pub policy: PathBuf,
    /// Fly the policy's recoveries with AUTO's planner on this vehicle model:
    /// a shipped scenario name or a .toml file of one vehicle (not randomized).
    #[arg(long, conflicts_with = "no_guard")]
    pub guard: Option<String>,
    /// Fly the network alone, without the guard model the policy file carries.
    #[arg(long)]
    pub no_guard: bool,
    /// Fly to this target X,Z (m) (z down) instead of the vehicle's.
    #[arg(long, allow_hyphen_values = true)]
    pub target: Option<TargetArg>,
    /// Episodes to fly, re-arming between them (for simulators).
    #[arg(long, default_value_t = 1)]
    pub episodes: u32,
    /// Stop cleanly (disarm) after this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Record every frame both ways into this .tlog.
    #[arg(long)]
    pub tlog: Option<PathBuf>,
    /// Mark setpoints LOCKSTEP (for vehicles stepping on each setpoint).
    #[arg(long)]
    pub lockstep: bool,
    /// Give up when no vehicle is heard for this many seconds (at start or later).
    #[arg(long, default_value_t = 10.0)]
    pub timeout: f64,
    /// The vehicle's system id (0: the first system heard).
    #[arg(long, default_value_t = 1)]
    pub sysid: u8,
    /// A state older than this is stale: setpoints stop (ms).
    #[arg(long, default_value_t = 100)]
    pub stale_ms: u64,
    /// Print one JSON summary on stdout at exit.
    #[arg(long)]
    pub json: bool,
    /// No status lines (events and errors are still printed).
    #[arg(long, short)]
    pub quiet: bool,
    /// Also print every refused frame.
    #[arg(long, short)]
    pub verbose: bool,
    #[command(flatten)]
    pub signing: SigningArgs,
    #[command(flatten)]
    pub realtime: super::common::RealtimeArgs,
}

/// `--guard`: a fixed scenario (name or file) in the flight box `box_size`
/// \[px\], as its name and the model's parameters.
pub fn guard_arg(g: &str, box_size: [f64; 2]) -> Result<(String, TaskParams)> {
    let sc = super::bench::scenario_arg(g).context("--guard")?;
    let model = guard_model(&sc, box_size).context("--guard")?;
    Ok((sc.name, model))
}

/// The guard a flight of `file` flies with, from `--guard` (a scenario),
/// else the file's own model unless `--no-guard`: its name and model,
/// checked against the flight box `box_size` \[px\]. One rule for `fly`
/// and `eval`.
pub fn guard_for(
    guard: Option<&str>,
    no_guard: bool,
    file: &PolicyFile,
    box_size: [f64; 2],
) -> Result<Option<(String, TaskParams)>> {
    Ok(match guard {
        Some(g) => Some(guard_arg(g, box_size)?),
        None if no_guard => None,
        None => file_guard_model(file, box_size)
            .context("--policy")?
            .map(|m| ("policy file".to_string(), m)),
    })
}

/// A positive, finite number of seconds.
pub fn seconds(name: &str, s: f64) -> Result<Duration> {
    anyhow::ensure!(
        s.is_finite() && s > 0.0 && s < 1e9,
        "{name} must be a positive number of seconds, got {s}"
    );
    Ok(Duration::from_secs_f64(s))
}

/// Validates the arguments; loads the policy and creates the .tlog.
fn config(a: FlyArgs) -> Result<FlyConfig> {
    let policy = PolicyFile::load(&a.policy).context("--policy")?;
    anyhow::ensure!(a.episodes >= 1, "--episodes must be at least 1");
    anyhow::ensure!(
        (1..=10_000).contains(&a.stale_ms),
        "--stale-ms must be in 1..=10000"
    );
    let companion = CompanionConfig {
        vehicle_sysid: (a.sysid != 0).then_some(a.sysid),
        target: a.target.map(|t| t.0),
        episodes: a.episodes,
        lockstep: a.lockstep,
        stale_after: Duration::from_millis(a.stale_ms),
        step_events: true,
        ..CompanionConfig::default()
    };
    companion.validate().context("--target")?;
    let guard = guard_for(
        a.guard.as_deref(),
        a.no_guard,
        &policy,
        companion.box_size_px,
    )?;
    let duration = a.duration.map(|d| seconds("--duration", d)).transpose()?;
    let timeout = seconds("--timeout", a.timeout)?;
    let signing = a.signing.to_config()?;
    let tlog = match a.tlog {
        Some(p) => {
            let w = TlogWriter::create(&p).context("--tlog")?;
            Some((p, w))
        }
        None => None,
    };
    Ok(FlyConfig {
        connect: a.connect,
        policy_path: a.policy,
        policy,
        guard,
        companion,
        duration,
        tlog,
        timeout,
        quiet: a.quiet,
        verbose: a.verbose,
        signing,
    })
}

/// The current-thread runtime every I/O command runs on: one thread is
/// plenty for 60 Hz and keeps latency and CPU low.
pub fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")
}

pub fn run(a: FlyArgs) -> Result<ExitCode> {
    let (realtime, json) = (a.realtime, a.json);
    let cfg = config(a)?;
    // The current-thread runtime runs the control loop on this thread.
    realtime.apply();
    runtime()?.block_on(fly(cfg, json))
}

async fn fly(cfg: FlyConfig, json: bool) -> Result<ExitCode> {
    let mut say = |l: String| eprintln!("{l}");
    match metafly::io::fly::fly(cfg, &mut say, link_opts::warn_unpersisted).await? {
        Flown::LinkLost(e) => {
            eprintln!("error: {e}");
            Ok(ExitCode::from(1))
        }
        Flown::Done {
            summary,
            interrupted,
        } => {
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            }
            Ok(if interrupted {
                ExitCode::from(130)
            } else {
                ExitCode::SUCCESS
            })
        }
    }
}
