//! `metafly sitl`: the bundled simulator as a MAVLink vehicle. The sans-IO
//! `Vehicle` on the io driver (`io::sitl`), sending to a companion and a ground
//! station (by default `udpout:127.0.0.1:14540` and `udpout:127.0.0.1:14550`),
//! real time at 60 Hz or `--lockstep`, any scenario, episodes back to back.
//!
//! Output: one JSON line per finished episode on stdout (and nothing else);
//! events on stderr. Exit codes: 0 after `--episodes N` or `--duration`,
//! 2 bad arguments, 130 interrupted.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::Args;

use metafly::io::sitl::{episode_json, sitl, SitlConfig, SitlNote, DEFAULT_SITL_CONNECT};
use metafly::io::Connection;
use metafly::mav::tlog::TlogWriter;
use metafly::sim::scenario::Scenario;
use metafly::vehicle::{TargetSource, TaskSource, VehicleConfig};

use super::bench::scenario_arg;
use super::fly::{runtime, seconds, TargetArg};
use super::link_opts::{self, SigningArgs};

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

/// Validates the arguments; creates the .tlog.
fn config(a: SitlArgs) -> Result<SitlConfig> {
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

pub fn run(a: SitlArgs) -> Result<ExitCode> {
    let realtime = a.realtime;
    let cfg = config(a)?;
    // The current-thread runtime runs the control loop on this thread.
    realtime.apply();
    let mut say = |n: SitlNote<'_>| match n {
        SitlNote::Line(l) => eprintln!("{l}"),
        SitlNote::Episode(r, wall) => println!("{}", episode_json(r, wall)),
    };
    let warn = link_opts::warn_unpersisted;
    let interrupted = runtime()?.block_on(sitl(cfg, &mut say, warn))?;
    Ok(if interrupted {
        ExitCode::from(130)
    } else {
        ExitCode::SUCCESS
    })
}
