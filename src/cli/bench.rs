//! `metafly bench ...`: throughput measurements that print their figures.

use std::path::Path;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Subcommand;

use metafly::bench::link as bench_link;
use metafly::bench::ppo::{self as bench_ppo, PpoBenchConfig};
use metafly::bench::sim::{self as bench_sim, SimBenchConfig};
use metafly::sim::scenario::Scenario;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Simulator throughput: raw physics, seeding, one env and EnvLanes<L> on
    /// one core, batched VecEnv.
    Sim {
        /// Scenario: a shipped name (default, heavy, ...) or a path to a .toml file.
        #[arg(long, default_value = "default")]
        scenario: String,
        /// Seconds per timed round (each figure is the best of --rounds).
        #[arg(long, default_value_t = 0.5)]
        round_s: f64,
        /// Timed rounds per figure.
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// Lane widths of the EnvLanes figures (each 1, 2, 4, 8 or 16).
        #[arg(long, value_delimiter = ',', default_value = "1,4,8,16")]
        lanes: Vec<usize>,
        /// Batch sizes of the VecEnv figures.
        #[arg(long, value_delimiter = ',', default_value = "16,64,256")]
        envs: Vec<usize>,
        /// Thread counts of the VecEnv figures (0 = all cores).
        #[arg(long, value_delimiter = ',', default_value = "1,2")]
        threads: Vec<usize>,
        /// Print the report as JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Runtime latency (state received -> setpoint sent) beside a pymavlink companion, and `metafly fly` CPU/RSS at 60 Hz.
    Link {
        /// Latency samples per companion.
        #[arg(long, default_value_t = 10_000)]
        samples: usize,
        /// Policy file the Rust companion flies (default: the best shipped policy).
        #[arg(long)]
        policy: Option<std::path::PathBuf>,
        /// Python with pymavlink for sitl/py_companion.py and sitl/pymavlink_sim.py.
        #[arg(long, default_value = ".venv/bin/python")]
        python: std::path::PathBuf,
        /// Measure the Rust runtime only.
        #[arg(long)]
        no_python: bool,
        /// Seconds of the `metafly fly` CPU/RSS run at 60 Hz (0 skips it).
        #[arg(long, default_value_t = 20.0)]
        fly_seconds: f64,
        /// Print the report as JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// PPO training throughput including the updates: SB3's schedule and the fast one.
    Ppo {
        /// Timed seconds per schedule.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Env threads (2 = both cores).
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Scenario: a shipped name or a path to a .toml file.
        #[arg(long, default_value = "default")]
        scenario: String,
        /// Print the report as JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Network kernels: single-observation inference latency, batched GFLOP/s, a PPO minibatch.
    Nn,
    /// Compute per control step of a policy guarded by AUTO's recovery planner, beside the policy alone and AUTO.
    Guard {
        /// Policy file the guard wraps.
        #[arg(long, default_value = "policies/meta.json")]
        policy: std::path::PathBuf,
        /// Scenario: a shipped name or a path to a .toml file.
        #[arg(long, default_value = "heavy")]
        scenario: String,
        /// Episodes per controller.
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// First episode seed.
        #[arg(long, default_value_t = 5000)]
        seed: u64,
        /// Print the report as JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// On-site adaptation compute for K inner steps (issue 6 budget: 10 s for K = 5).
    Adapt {
        /// Policy file to adapt.
        #[arg(long, default_value = "policies/meta.json")]
        policy: std::path::PathBuf,
        /// Scenario: a shipped name or a path to a .toml file.
        #[arg(long, default_value = "heavy")]
        scenario: String,
        /// Repeats.
        #[arg(long, default_value_t = 5)]
        repeats: usize,
    },
}

/// A shipped scenario name, or a file path (anything with a `/` or `.toml`).
pub fn scenario_arg(s: &str) -> Result<Scenario> {
    if s.contains('/') || s.ends_with(".toml") {
        // The error already names the file.
        Ok(Scenario::load(Path::new(s))?)
    } else {
        Ok(Scenario::shipped(s)?)
    }
}

/// A bench's report: pretty JSON with `--json`, else its text.
fn print_report<R: serde::Serialize + std::fmt::Display>(
    report: &R,
    json: bool,
) -> Result<ExitCode> {
    if json {
        println!("{}", serde_json::to_string_pretty(report)?);
    } else {
        print!("{report}");
    }
    Ok(ExitCode::SUCCESS)
}

pub fn run(cmd: BenchCommand) -> Result<ExitCode> {
    match cmd {
        BenchCommand::Link {
            samples,
            policy,
            python,
            no_python,
            fly_seconds,
            json,
        } => {
            anyhow::ensure!(
                (1..=10_000_000).contains(&samples),
                "--samples must be in 1..=10000000"
            );
            anyhow::ensure!(
                fly_seconds.is_finite() && (0.0..=3600.0).contains(&fly_seconds),
                "--fly-seconds must be in [0, 3600]"
            );
            // The `fly` cost run needs the file itself (and the repository's
            // sitl/ for Python), so no built-in fallback here.
            let policy = match policy {
                Some(p) => p,
                None => super::sim::shipped_policy_file()?,
            };
            let file = metafly::policy::PolicyFile::load(&policy).context("--policy")?;
            let python = if no_python {
                None
            } else {
                anyhow::ensure!(
                    python.exists(),
                    "{} not found: create the venv (python3 -m venv .venv && .venv/bin/pip install -r sitl/requirements.txt), pass --python, or --no-python",
                    python.display()
                );
                Some((python, std::path::PathBuf::from("sitl")))
            };
            let cfg = bench_link::LinkBenchConfig {
                samples,
                policy: Box::new(move || {
                    metafly::control::guarded::flier(
                        &file,
                        metafly::control::guarded::GuardChoice::FromFile,
                    )
                }),
                python,
                fly: Some((std::env::current_exe()?, policy)),
                fly_seconds,
            };
            let report = bench_link::run(&cfg)?;
            print_report(&report, json)
        }
        BenchCommand::Sim {
            scenario,
            round_s,
            rounds,
            lanes,
            envs,
            threads,
            json,
        } => {
            anyhow::ensure!(
                round_s.is_finite() && round_s > 0.0 && round_s <= 60.0,
                "--round-s must be in (0, 60], got {round_s}"
            );
            anyhow::ensure!((1..=100).contains(&rounds), "--rounds must be in 1..=100");
            anyhow::ensure!(
                lanes.iter().all(|l| bench_sim::LANE_WIDTHS.contains(l)),
                "--lanes values must be among {:?}, got {lanes:?}",
                bench_sim::LANE_WIDTHS
            );
            anyhow::ensure!(
                envs.iter().all(|&n| (1..=100_000).contains(&n)),
                "--envs values must be in 1..=100000"
            );
            anyhow::ensure!(
                threads.iter().all(|&t| t <= 256),
                "--threads values must be at most 256"
            );
            let cfg = SimBenchConfig {
                scenario: scenario_arg(&scenario)?,
                round_s,
                rounds,
                lane_widths: lanes,
                batch_sizes: envs,
                thread_counts: threads,
            };
            let report = bench_sim::run(&cfg);
            print_report(&report, json)
        }
        BenchCommand::Ppo {
            seconds,
            threads,
            scenario,
            json,
        } => {
            anyhow::ensure!(
                seconds.is_finite() && (0.0..=600.0).contains(&seconds),
                "--seconds must be in [0, 600], got {seconds}"
            );
            anyhow::ensure!((1..=256).contains(&threads), "--threads must be in 1..=256");
            let cfg = PpoBenchConfig {
                seconds,
                threads,
                scenario: scenario_arg(&scenario)?,
                ..PpoBenchConfig::default()
            };
            let report = bench_ppo::run(&cfg);
            print_report(&report, json)
        }
        BenchCommand::Adapt {
            policy,
            scenario,
            repeats,
        } => {
            let p = metafly::policy::PolicyFile::load(&policy)?;
            let cfg = metafly::learn::adapt::AdaptConfig::default();
            print!(
                "{}",
                metafly::bench::adapt::run(&p, &scenario_arg(&scenario)?, &cfg, repeats)?
            );
            Ok(ExitCode::SUCCESS)
        }
        BenchCommand::Guard {
            policy,
            scenario,
            episodes,
            seed,
            json,
        } => {
            anyhow::ensure!(
                (1..=10_000).contains(&episodes),
                "--episodes must be in 1..=10000, got {episodes}"
            );
            let p = metafly::policy::PolicyFile::load(&policy).context("--policy")?;
            let sc = scenario_arg(&scenario)?;
            let report =
                metafly::bench::guard::run(&p, &policy.display().to_string(), &sc, seed, episodes);
            print_report(&report, json)
        }
        BenchCommand::Nn => {
            print!("{}", metafly::bench::nn::run());
            Ok(ExitCode::SUCCESS)
        }
    }
}
