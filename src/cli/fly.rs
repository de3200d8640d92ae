//! `metafly fly`: the companion runtime. Loads a policy file, connects to a
//! vehicle, arms, requests OFFBOARD and streams HIL_ACTUATOR_CONTROLS per
//! fresh state, with a status line per second, a clean Ctrl-C and a .tlog.
//!
//! Arguments are turned once into a validated [`FlyConfig`] (policy loaded,
//! target checked, .tlog created) before any socket is opened, so a bad
//! argument or a corrupt policy file never sends a byte.
//!
//! Output: human lines on stderr; with `--json` one JSON summary on stdout
//! at exit. Exit codes: 0 done (episodes flown or `--duration` over),
//! 1 no vehicle heard / vehicle silent / link failure, 2 bad arguments or
//! policy, 130 interrupted (after the clean stop).

use std::cell::Cell;
use std::path::PathBuf;
use std::process::ExitCode;
use std::rc::Rc;
use std::str::FromStr;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::Args;

use metafly::companion::{Companion, CompanionConfig, DoneReason, Event, Request, Step};
use metafly::control::guarded::{file_guard_model, flier, guard_model, GuardChoice};
use metafly::io::url::DEFAULT_COMPANION;
use metafly::io::usage::{Usage, UsageSummary};
use metafly::io::{Connection, IoError, Link, Note};
use metafly::mav::proto::{AckResult, Mode};
use metafly::mav::tlog::TlogWriter;
use metafly::mav::LinkStats;
use metafly::policy::PolicyFile;
use metafly::sim::params::TaskParams;

use super::link_opts::{self, LinkSigning, SigningArgs};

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

/// Everything `fly` needs, validated.
pub struct FlyConfig {
    pub connect: Connection,
    pub policy_path: PathBuf,
    pub policy: PolicyFile,
    /// The guard's model: its name and parameters (`--guard`, else the
    /// file's unless `--no-guard`).
    pub guard: Option<(String, TaskParams)>,
    pub companion: CompanionConfig,
    pub duration: Option<Duration>,
    pub tlog: Option<(PathBuf, TlogWriter<std::fs::File>)>,
    pub timeout: Duration,
    pub json: bool,
    pub quiet: bool,
    pub verbose: bool,
    pub signing: Option<LinkSigning>,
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

impl FlyConfig {
    /// Validates the arguments; loads the policy and creates the .tlog.
    pub fn from_args(a: FlyArgs) -> Result<FlyConfig> {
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
            json: a.json,
            quiet: a.quiet,
            verbose: a.verbose,
            signing,
        })
    }
}

/// The current-thread runtime every I/O command runs on: one thread is
/// plenty for 60 Hz and keeps latency and CPU low.
pub fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")
}

/// Why a command stopped before it was done.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stop {
    /// Ctrl-C or SIGTERM.
    Signal,
    /// `--duration` elapsed.
    Duration,
}

/// Resolves on Ctrl-C, SIGTERM or after `duration`, recording which.
pub async fn stop_signal(duration: Option<Duration>, why: Rc<Cell<Option<Stop>>>) {
    let timer = async {
        match duration {
            Some(d) => tokio::time::sleep(d).await,
            None => std::future::pending().await,
        }
    };
    tokio::select! {
        _ = interrupted() => why.set(Some(Stop::Signal)),
        _ = timer => why.set(Some(Stop::Duration)),
    }
}

pub use metafly::io::shutdown::interrupted;

/// One episode as the companion saw it.
#[derive(Clone, Debug, serde::Serialize)]
struct EpisodeSeen {
    episode: u32,
    states: u64,
    final_distance_m: Option<f64>,
    final_m: Option<[f64; 2]>,
    target_m: Option<[f32; 2]>,
}

/// The JSON summary at exit.
#[derive(serde::Serialize)]
struct Summary<'a> {
    connect: String,
    policy: String,
    /// The `--guard` model's scenario name.
    guard: Option<&'a str>,
    done: &'a str,
    episodes_flown: u32,
    episodes: &'a [EpisodeSeen],
    companion: metafly::companion::CompanionStats,
    link: LinkStats,
    frames_sent: u64,
    tlog_records: u64,
    usage: Option<UsageSummary>,
}

fn mode_text(armed: bool, mode: Option<Mode>, custom: u32) -> String {
    let m = mode.map_or(format!("mode {custom}"), |m| {
        format!("{m:?}").to_uppercase()
    });
    format!("{m}{}", if armed { " ARMED" } else { " disarmed" })
}

fn distance(s: &Step) -> f64 {
    (s.state.x - f64::from(s.target[0])).hypot(s.state.z - f64::from(s.target[1]))
}

pub fn run(a: FlyArgs) -> Result<ExitCode> {
    let realtime = a.realtime;
    let cfg = FlyConfig::from_args(a)?;
    // The current-thread runtime runs the control loop on this thread.
    realtime.apply();
    runtime()?.block_on(fly(cfg))
}

async fn fly(cfg: FlyConfig) -> Result<ExitCode> {
    let FlyConfig {
        connect,
        policy_path,
        policy,
        guard,
        companion: ccfg,
        duration,
        tlog,
        timeout,
        json,
        quiet,
        verbose,
        signing,
    } = cfg;
    let episodes = ccfg.episodes;
    let own_sysid = ccfg.vehicle_sysid.unwrap_or(1);
    let flown = flier(
        &policy,
        guard
            .as_ref()
            .map_or(GuardChoice::Off, |(_, m)| GuardChoice::Model(m)),
    );
    let companion = Companion::new(ccfg, flown).context("companion")?;
    let link = Link::open(&connect).await?;
    let bound = link
        .local_addr()
        .map_or(String::new(), |a| format!(" (local {a})"));
    eprintln!(
        "metafly fly: {connect}{bound}, policy {}{}, {episodes} episode{}{}",
        policy_path.display(),
        guard.as_ref().map_or(String::new(), |(name, _)| format!(
            " guarded on model {name}"
        )),
        if episodes == 1 { "" } else { "s" },
        LinkSigning::describe(signing.as_ref())
    );
    let (tlog_path, tlog) = match tlog {
        Some((p, w)) => (Some(p), Some(w)),
        None => (None, None),
    };
    let (mut driver, keeper) =
        link_opts::companion_driver(companion, own_sysid, signing.as_ref(), link, tlog, timeout)?;
    let why = Rc::new(Cell::new(None));
    let start_usage = Usage::now();
    let mut seen: Vec<EpisodeSeen> = Vec::new();
    let mut last_step: Option<Step> = None;
    let mut ep_states = 0u64;
    let result = {
        let on = |n: Note<'_, Event>, link: &LinkStats| match n {
            Note::Event(e) => match e {
                Event::Status(s) => {
                    if !quiet {
                        eprintln!("{}", s.line(Some(link)));
                    }
                }
                Event::Step(s) => {
                    ep_states += 1;
                    last_step = Some(*s);
                }
                Event::Servo { .. } => {}
                Event::VehicleFound { sysid, compid } => {
                    eprintln!("vehicle {sysid}:{compid} heard")
                }
                Event::FirstState { time_boot_ms } => {
                    eprintln!("first state (vehicle time {time_boot_ms} ms)")
                }
                Event::VehicleMode {
                    armed,
                    mode,
                    custom_mode,
                } => eprintln!("vehicle: {}", mode_text(armed, mode, custom_mode)),
                Event::Requested(r) => {
                    if verbose {
                        eprintln!("requested {r:?}")
                    } else if r == Request::Disarm {
                        eprintln!("requested disarm")
                    }
                }
                Event::CommandAck { command, result } => {
                    if result != AckResult::Accepted {
                        eprintln!("vehicle refused command {command}: {result:?}")
                    }
                }
                Event::TargetChanged { x, z } => {
                    eprintln!("target x {x:.2} m, h {:.2} m", -z)
                }
                Event::EpisodeStarted(n) => {
                    ep_states = 0;
                    last_step = None;
                    eprintln!("episode {n} started");
                }
                Event::EpisodeEnded(n) => {
                    let e = EpisodeSeen {
                        episode: n,
                        states: ep_states,
                        final_distance_m: last_step.as_ref().map(distance),
                        final_m: last_step.as_ref().map(|s| [s.state.x, s.state.z]),
                        target_m: last_step.as_ref().map(|s| s.target),
                    };
                    match (e.final_m, e.final_distance_m) {
                        (Some([x, z]), Some(d)) => eprintln!(
                            "episode {n} ended: {} states, last x {x:.2} m h {:.2} m, {d:.3} m from the target",
                            e.states, -z
                        ),
                        _ => eprintln!("episode {n} ended (no state answered)"),
                    }
                    seen.push(e);
                }
                Event::LinkLost => eprintln!("link lost: no fresh state, setpoints stopped"),
                Event::LinkRestored => eprintln!("link restored"),
                Event::VehicleText { severity, text } => {
                    eprintln!("vehicle says [{severity}]: {text}")
                }
                Event::HandedBack(why) => eprintln!("control handed back to AUTO: {why:?}"),
                Event::ControlResumed => eprintln!("control taken again"),
                Event::Done(_) => {}
            },
            Note::Decode { error, .. } => {
                if verbose {
                    eprintln!("refused: {error}")
                }
            }
            Note::Link { what, .. } => eprintln!("link: {what}"),
            Note::Encode(e) => eprintln!("not sent: {e}"),
        };
        link_opts::with_keeper(keeper, driver.run(stop_signal(duration, why.clone()), on)).await?
    };
    let usage = match (start_usage, Usage::now()) {
        (Some(a), Some(b)) => Some(b.since(&a)),
        _ => None,
    };
    let done = driver.endpoint().done();
    let link = driver.link_stats();
    if let Some(p) = &tlog_path {
        eprintln!("tlog {}", p.display());
    }
    let report = match result {
        Ok(r) => r,
        Err(e @ (IoError::NoPeer { .. } | IoError::PeerSilent { .. })) => {
            eprintln!("error: {e}");
            return Ok(ExitCode::from(1));
        }
        Err(e) => return Err(e.into()),
    };
    let c = *driver.endpoint().stats();
    let done_text = match (done, why.get()) {
        (Some(DoneReason::Episodes(_)), _) => "episodes",
        (_, Some(Stop::Duration)) => "duration",
        (_, Some(Stop::Signal)) => "interrupted",
        _ => "stopped",
    };
    let confirmed = match done {
        Some(DoneReason::Shutdown { confirmed }) => confirmed,
        _ => true,
    };
    eprintln!(
        "done ({done_text}): {} of {episodes} episodes, {} states, {} setpoints, rx {} drop {} err {} refused {} unauth {}{}",
        seen.len(),
        c.states,
        c.setpoints,
        link.frames,
        link.dropped,
        link.errors(),
        link.refused + c.refused(),
        link.auth_refused(),
        if confirmed { "" } else { "; disarm NOT confirmed by the vehicle" }
    );
    if let Some(u) = &usage {
        eprintln!(
            "cpu {:.2}% of one core over {:.1} s, rss {:.1} MB (peak {:.1} MB)",
            u.cpu_percent,
            u.wall_s,
            u.rss_kib as f64 / 1024.0,
            u.peak_rss_kib as f64 / 1024.0
        );
    }
    if json {
        let s = Summary {
            connect: connect.to_string(),
            policy: policy_path.display().to_string(),
            guard: guard.as_ref().map(|(name, _)| name.as_str()),
            done: done_text,
            episodes_flown: seen.len() as u32,
            episodes: &seen,
            companion: c,
            link,
            frames_sent: report.frames_sent,
            tlog_records: report.tlog_records,
            usage,
        };
        println!("{}", serde_json::to_string(&s)?);
    }
    Ok(match why.get() {
        Some(Stop::Signal) if done_text == "interrupted" => ExitCode::from(130),
        _ => ExitCode::SUCCESS,
    })
}
