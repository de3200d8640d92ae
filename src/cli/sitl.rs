//! `metafly sitl`: the bundled simulator as a MAVLink vehicle. The sans-IO
//! [`Vehicle`] on the io driver, sending to a companion and a ground
//! station (by default `udpout:127.0.0.1:14540` and `udpout:127.0.0.1:14550`),
//! real time at 60 Hz or `--lockstep`, any scenario, episodes back to back.
//!
//! Output: one JSON line per finished episode on stdout (and nothing else);
//! events on stderr. Exit codes: 0 after `--episodes N` or `--duration`,
//! 2 bad arguments, 130 interrupted.

use std::cell::Cell;
use std::path::PathBuf;
use std::process::ExitCode;
use std::rc::Rc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Args;

use metafly::io::{Connection, Driver, DriverOptions, Link, Note};
use metafly::mav::tlog::TlogWriter;
use metafly::mav::LinkStats;
use metafly::sim::scenario::Scenario;
use metafly::vehicle::{
    EpisodeReport, TargetSource, TaskSource, Vehicle, VehicleConfig, VehicleEvent,
};

use super::bench::scenario_arg;
use super::fly::{runtime, seconds, stop_signal, Stop, TargetArg};
use super::link_opts::{self, LinkSigning, SigningArgs};

/// Where the SITL sends by default: a companion and a ground station.
pub const DEFAULT_SITL_CONNECT: [&str; 2] = ["udpout:127.0.0.1:14540", "udpout:127.0.0.1:14550"];

#[derive(Args, Debug)]
pub struct SitlArgs {
    /// Links to open (repeat for several; default: a companion at
    /// udpout:127.0.0.1:14540 and a ground station at udpout:127.0.0.1:14550).
    #[arg(long)]
    pub connect: Vec<Connection>,
    /// One physics step per matching HIL_ACTUATOR_CONTROLS in OFFBOARD.
    #[arg(long)]
    pub lockstep: bool,
    /// Scenario: a shipped name (default, heavy, ...) or a path to a .toml file.
    #[arg(long, default_value = "default")]
    pub scenario: String,
    /// Seed of the first episode; episode k uses seed + k.
    #[arg(long, default_value_t = metafly::learn::seeds::EVALUATION_SEED)]
    pub seed: u64,
    /// Exit after this many finished episodes (0: never).
    #[arg(long, default_value_t = 0)]
    pub episodes: u64,
    /// Fixed target X,Z (m) (z down) for every episode instead of the scenario's.
    #[arg(long, allow_hyphen_values = true)]
    pub target: Option<TargetArg>,
    /// Record every frame both ways into this .tlog.
    #[arg(long)]
    pub tlog: Option<PathBuf>,
    /// MAVLink system id of the vehicle.
    #[arg(long, default_value_t = 1)]
    pub sysid: u8,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Also print every refused frame on stderr.
    #[arg(long, short)]
    pub verbose: bool,
    #[command(flatten)]
    pub signing: SigningArgs,
    #[command(flatten)]
    pub realtime: super::common::RealtimeArgs,
}

/// `sitl`'s validated configuration.
pub struct SitlConfig {
    pub connect: Vec<Connection>,
    pub vehicle: VehicleConfig,
    pub scenario: String,
    pub episodes: u64,
    pub tlog: Option<(PathBuf, TlogWriter<std::fs::File>)>,
    pub duration: Option<Duration>,
    pub verbose: bool,
    pub signing: Option<LinkSigning>,
}

/// The vehicle configuration for a scenario.
pub fn vehicle_config(
    scenario: Scenario,
    sysid: u8,
    lockstep: bool,
    seed: u64,
    target: Option<[f32; 2]>,
) -> Result<VehicleConfig> {
    let box_m = scenario
        .params
        .mdp
        .box_size
        .map(|v| v / metafly::frames::PX_PER_M);
    let target = match target {
        Some([x, z]) => {
            let (x, z) = (f64::from(x), f64::from(z));
            anyhow::ensure!(
                x > 0.0 && x < box_m[0] && -z > 0.0 && -z < box_m[1],
                "--target {x},{z} is not inside the flight box (0 < x < {} m, 0 < -z < {} m)",
                box_m[0],
                box_m[1]
            );
            TargetSource::Fixed { x, z }
        }
        None => TargetSource::Episode,
    };
    anyhow::ensure!(sysid != 0, "--sysid 0 is the broadcast id");
    let tasks = if scenario.is_randomized() {
        TaskSource::PerEpisode(Arc::new(move |s| scenario.episode_params(s)))
    } else {
        TaskSource::Fixed(scenario.episode_params(seed))
    };
    Ok(VehicleConfig {
        sysid,
        compid: 1,
        lockstep,
        first_seed: seed,
        tasks,
        target,
    })
}

impl SitlConfig {
    pub fn from_args(a: SitlArgs) -> Result<SitlConfig> {
        let scenario = scenario_arg(&a.scenario).context("--scenario")?;
        let name = scenario.name.clone();
        let vehicle = vehicle_config(scenario, a.sysid, a.lockstep, a.seed, a.target.map(|t| t.0))?;
        let connect = if a.connect.is_empty() {
            DEFAULT_SITL_CONNECT
                .iter()
                .map(|s| s.parse().expect("valid default"))
                .collect()
        } else {
            a.connect
        };
        let duration = a.duration.map(|d| seconds("--duration", d)).transpose()?;
        let signing = a.signing.to_config()?;
        let tlog = match a.tlog {
            Some(p) => {
                let w = TlogWriter::create(&p).context("--tlog")?;
                Some((p, w))
            }
            None => None,
        };
        Ok(SitlConfig {
            connect,
            vehicle,
            scenario: name,
            episodes: a.episodes,
            tlog,
            duration,
            verbose: a.verbose,
            signing,
        })
    }
}

/// The JSON line of a finished episode.
pub fn episode_json(r: &EpisodeReport, wall_s: Option<f64>) -> serde_json::Value {
    serde_json::json!({
        "episode": r.episode,
        "seed": r.seed,
        "return": r.ret,
        "reason": r.end.as_str(),
        "final_distance_m": r.final_distance_m,
        "steps": r.steps,
        "auto_steps": r.auto_steps,
        "offboard_steps": r.offboard_steps,
        "wall_s": wall_s,
    })
}

pub fn run(a: SitlArgs) -> Result<ExitCode> {
    let realtime = a.realtime;
    let cfg = SitlConfig::from_args(a)?;
    // The current-thread runtime runs the control loop on this thread.
    realtime.apply();
    runtime()?.block_on(sitl(cfg))
}

async fn sitl(cfg: SitlConfig) -> Result<ExitCode> {
    let mut links = Vec::new();
    for c in &cfg.connect {
        links.push(Link::open(c).await?);
    }
    let names: Vec<String> = links
        .iter()
        .map(|l| match l.local_addr() {
            Some(a) => format!("{} (local {a})", l.connection()),
            None => l.connection().to_string(),
        })
        .collect();
    eprintln!(
        "metafly sitl: vehicle {}:1, scenario {}, {}, first seed {}, on {}{}",
        cfg.vehicle.sysid,
        cfg.scenario,
        if cfg.vehicle.lockstep {
            "lockstep"
        } else {
            "real time 60 Hz"
        },
        cfg.vehicle.first_seed,
        names.join(", "),
        LinkSigning::describe(cfg.signing.as_ref())
    );
    let (tlog_path, tlog) = match cfg.tlog {
        Some((p, w)) => (Some(p), Some(w)),
        None => (None, None),
    };
    let sysid = cfg.vehicle.sysid;
    let mut driver = Driver::new(
        Vehicle::new(cfg.vehicle, Instant::now()),
        link_opts::signer_for(sysid, 1, cfg.signing.as_ref()),
        links,
        tlog,
        DriverOptions::default(),
    );
    let keeper = link_opts::enable(&mut driver, cfg.signing.as_ref())?;
    let why = Rc::new(Cell::new(None));
    let enough = Rc::new(tokio::sync::Notify::new());
    let shutdown = {
        let (why, enough) = (why.clone(), enough.clone());
        async move {
            tokio::select! {
                _ = stop_signal(cfg.duration, why) => {}
                _ = enough.notified() => {}
            }
        }
    };
    let mut finished = 0u64;
    let mut started_at: Option<Instant> = None;
    let verbose = cfg.verbose;
    let episodes = cfg.episodes;
    let run = driver.run(shutdown, |n, _: &LinkStats| match n {
            Note::Event(VehicleEvent::EpisodeStarted { episode, seed }) => {
                started_at = Some(Instant::now());
                eprintln!("episode {episode} started (seed {seed})");
            }
            Note::Event(VehicleEvent::EpisodeEnded(r)) => {
                let wall = started_at.take().map(|t| t.elapsed().as_secs_f64());
                eprintln!(
                    "episode {} ended: {}, return {:.1}, final distance {:.3} m, {} OFFBOARD / {} AUTO steps",
                    r.episode,
                    r.end.as_str(),
                    r.ret,
                    r.final_distance_m,
                    r.offboard_steps,
                    r.auto_steps
                );
                println!("{}", episode_json(&r, wall));
                finished += 1;
                if episodes > 0 && finished >= episodes {
                    enough.notify_one();
                }
            }
            Note::Event(VehicleEvent::OffboardFailsafe { episode }) => {
                eprintln!("episode {episode}: no controls for 0.5 s, OFFBOARD -> AUTO")
            }
            Note::Event(VehicleEvent::MissedControl {
                episode,
                time_boot_ms,
            }) => {
                if verbose {
                    eprintln!("episode {episode}: no control for the state of {time_boot_ms} ms")
                }
            }
            Note::Link { link, what } => eprintln!("link {link}: {what}"),
            Note::Decode { error, .. } => {
                if verbose {
                    eprintln!("refused: {error}")
                }
            }
            Note::Encode(e) => eprintln!("not sent: {e}"),
        });
    let report = link_opts::with_keeper(keeper, run).await??;
    let s = driver.endpoint().stats();
    eprintln!(
        "done: {finished} episodes, {} states sent, {} controls ({} refused, {} stale), {} missed control ticks, {} failsafes, rx {} err {} unauth {}",
        s.states_sent,
        s.controls_received,
        s.controls_refused,
        s.controls_stale,
        s.missed_controls,
        s.failsafes,
        report.link.frames,
        report.link.errors(),
        report.link.auth_refused()
    );
    if let Some(p) = tlog_path {
        eprintln!("tlog {} ({} records)", p.display(), report.tlog_records);
    }
    Ok(match why.get() {
        Some(Stop::Signal) => ExitCode::from(130),
        _ => ExitCode::SUCCESS,
    })
}
