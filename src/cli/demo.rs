//! `metafly demo`: the one-command demonstration. Starts the bundled SITL
//! in-process over loopback UDP (real sockets, real MAVLink; the vehicle
//! and the companion are two tasks of one runtime), flies the shipped
//! policy for a few episodes, prints a line per episode and a summary
//! table, and writes a .tlog and a PNG picture of the flights (paths,
//! pitch and motor commands; drawn by the library's
//! `experiments::plot::flight_plot`). `--fast` runs both sides in lockstep.
//! The loopback wiring is `io::loopback::demo`; this file prints.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;

use metafly::companion::{Companion, CompanionConfig};
use metafly::experiments::plot::flight_plot;
use metafly::io::loopback::{demo, DemoNote};
use metafly::mav::proto::ARRIVAL_RADIUS_M;
use metafly::mav::tlog::TlogWriter;

use super::bench::scenario_arg;
use super::fly::runtime;
use super::sitl::vehicle_config;
use super::soak::{DurationArg, SoakPlan};

#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Lockstep: as fast as the two sides answer each other.
    #[arg(long)]
    pub fast: bool,
    /// Episodes to fly.
    #[arg(long, default_value_t = 3)]
    pub episodes: u32,
    /// Policy file (default: policies/meta.json, else policies/expert.json).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Scenario: a shipped name or a path to a .toml file.
    #[arg(long, default_value = "default")]
    pub scenario: String,
    /// Seed of the first episode.
    #[arg(long, default_value_t = metafly::learn::seeds::EVALUATION_SEED)]
    pub seed: u64,
    /// Directory for demo.tlog and demo.png (soak.csv with --soak).
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Soak: fly in real time episode after episode for this long (90, 90s,
    /// 15m, 1h) and report setpoint jitter, missed control ticks and RSS per window.
    #[arg(long)]
    pub soak: Option<DurationArg>,
    /// Soak report window.
    #[arg(long, default_value = "60s")]
    pub soak_window: DurationArg,
    /// Soak under load: start N busy-loop processes (`sh -c 'while :; do :; done'`)
    /// for the soak's duration, stopped at its end.
    #[arg(long, default_value_t = 0, requires = "soak")]
    pub hog: u32,
    /// Soak: SCHED_FIFO and locked memory for the vehicle and companion threads.
    #[command(flatten)]
    pub realtime: super::common::RealtimeArgs,
}

pub fn run(a: DemoArgs) -> Result<ExitCode> {
    if let Some(d) = a.soak {
        return soak(a, d.0);
    }
    anyhow::ensure!(
        (1..=1000).contains(&a.episodes),
        "--episodes must be in 1..=1000"
    );
    let (policy_path, policy) = super::sim::policy_or_default(a.policy.as_deref())?;
    let scenario = scenario_arg(&a.scenario).context("--scenario")?;
    let scenario_name = scenario.name.clone();
    let vcfg = vehicle_config(scenario, 1, a.fast, a.seed, None)?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let tlog_path = a.out.join("demo.tlog");
    let png_path = a.out.join("demo.png");
    let tlog = TlogWriter::create(&tlog_path)?;
    println!(
        "metafly demo: policy {}, scenario {scenario_name}, {} episodes, {}",
        policy_path,
        a.episodes,
        if a.fast {
            "lockstep (--fast)"
        } else {
            "real time 60 Hz"
        }
    );

    let ccfg = CompanionConfig {
        lockstep: a.fast,
        episodes: a.episodes,
        step_events: true,
        ..CompanionConfig::default()
    };
    let companion = Companion::new(
        ccfg,
        metafly::control::guarded::flier(&policy, metafly::control::guarded::GuardChoice::FromFile),
    )?;
    let started = Instant::now();
    // Both sides are tasks of this thread's current-thread runtime.
    a.realtime.apply();
    let mut note = |n: DemoNote<'_>| {
        match n {
        DemoNote::Connected(port) => println!(
            "vehicle udpout:127.0.0.1:{port} -> companion udpin:127.0.0.1:{port}, tlog {}",
            tlog_path.display()
        ),
        DemoNote::Episode(r, wall) => println!(
            "episode {:>2}  seed {:>5}  return {:>8.1}  {:<10}  final distance {:>6.3} m  {:>4.1} s",
            r.episode + 1,
            r.seed,
            r.ret,
            r.end.as_str(),
            r.final_distance_m,
            wall
        ),
        DemoNote::Failsafe(episode) => {
            println!("episode {:>2}: OFFBOARD lost, vehicle in AUTO", episode + 1)
        }
        DemoNote::LinkLost => println!("companion: link lost"),
    }
    };
    let run = runtime()?.block_on(demo(companion, vcfg, tlog, &mut note))?;
    let (reports, records) = (&run.reports, run.tlog_records);

    println!();
    println!(
        "{:>3} {:>6} {:>9} {:<11} {:>8} {:>6} {:>7}",
        "ep", "seed", "return", "end", "final m", "steps", "wall s"
    );
    for (r, wall) in reports {
        println!(
            "{:>3} {:>6} {:>9.1} {:<11} {:>8.3} {:>6} {:>7.1}",
            r.episode + 1,
            r.seed,
            r.ret,
            r.end.as_str(),
            r.final_distance_m,
            r.steps,
            wall
        );
    }
    let n = reports.len().max(1) as f64;
    let arrived = run.arrived();
    println!(
        "mean return {:.1}, arrived {arrived}/{} (time limit within {ARRIVAL_RADIUS_M} m), mean final distance {:.3} m, {:.1} s",
        reports.iter().map(|(r, _)| r.ret).sum::<f64>() / n,
        reports.len(),
        reports.iter().map(|(r, _)| r.final_distance_m).sum::<f64>() / n,
        started.elapsed().as_secs_f64()
    );
    println!("tlog {} ({records} records)", tlog_path.display());
    match flight_plot(&png_path, &run.tracks, [8.0, 8.0]) {
        Ok(()) => println!(
            "plot {} (paths in the 8 x 8 m box: dot = start, cross = target, ring = end; pitch and motor commands against time)",
            png_path.display()
        ),
        Err(e) if cfg!(not(feature = "plots")) => println!("plot: {e:#}"),
        Err(e) => return Err(e.into()),
    }
    Ok(if reports.len() == a.episodes as usize {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn soak(a: DemoArgs, duration: std::time::Duration) -> Result<ExitCode> {
    anyhow::ensure!(!a.fast, "--soak flies in real time: leave out --fast");
    let (policy_path, policy) = super::sim::policy_or_default(a.policy.as_deref())?;
    let scenario = scenario_arg(&a.scenario).context("--scenario")?;
    let name = scenario.name.clone();
    super::soak::run(SoakPlan {
        policy_path,
        policy,
        scenario: name,
        vehicle: vehicle_config(scenario, 1, false, a.seed, None)?,
        duration,
        window: a.soak_window.0.min(duration),
        out: a.out,
        hog: a.hog,
        realtime: a.realtime,
    })
}
