//! `metafly bench ...`: throughput measurements that print their figures.

use std::path::Path;
use std::process::ExitCode;

use anyhow::Result;
use clap::Subcommand;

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

pub fn run(cmd: BenchCommand) -> Result<ExitCode> {
    match cmd {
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
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{report}");
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}
