//! `metafly sim ...`: headless episodes and reference verification.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Subcommand;

use metafly::sim::reference;

#[derive(Subcommand, Debug)]
pub enum SimCommand {
    /// Fly headless episodes of the bundled simulator with a policy file and print a summary.
    Run {
        /// Policy file (default: the best shipped policy: policies/meta.json, else policies/expert.json).
        #[arg(long)]
        policy: Option<PathBuf>,
        /// Scenario: a shipped name or a path to a .toml file.
        #[arg(long, default_value = "default")]
        scenario: String,
        /// Seed of the first episode.
        #[arg(long, default_value_t = 1000)]
        seed: u64,
        /// Number of episodes.
        #[arg(long, default_value_t = 5)]
        episodes: usize,
    },
    /// Replay a reference file and compare every recorded value; exit 0 only when all episodes are within bounds.
    Verify {
        /// A `trajectories.jsonl` or `expert_demos.jsonl` file (plain or gzipped).
        #[arg(long)]
        reference: PathBuf,
    },
}

pub fn run(cmd: SimCommand) -> Result<ExitCode> {
    match cmd {
        SimCommand::Verify { reference } => verify(&reference),
        SimCommand::Run {
            policy,
            scenario,
            seed,
            episodes,
        } => sim_run(policy, &scenario, seed, episodes),
    }
}

/// The best shipped policy: the meta-policy once it exists, else the expert.
pub fn default_policy() -> Result<PathBuf> {
    ["policies/meta.json", "policies/expert.json"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
        .context("no shipped policy found (policies/meta.json or policies/expert.json); pass --policy FILE")
}

fn sim_run(
    policy: Option<PathBuf>,
    scenario: &str,
    seed: u64,
    episodes: usize,
) -> Result<ExitCode> {
    anyhow::ensure!(episodes > 0, "--episodes must be positive");
    let path = match policy {
        Some(p) => p,
        None => default_policy()?,
    };
    let file = metafly::policy::PolicyFile::load(&path)?;
    let scenario = super::bench::scenario_arg(scenario).context("loading the scenario")?;
    let mut policy = file.policy();
    println!("policy {} on scenario {}", path.display(), scenario.name);
    println!(
        "{:>6} {:>9} {:>7} {:>11} {:>10}",
        "seed", "return", "steps", "end", "final m"
    );
    let (summary, outcomes) =
        metafly::learn::eval::evaluate(&mut policy, |s| scenario.episode_params(s), seed, episodes);
    for o in &outcomes {
        let end = o.failure.map_or("time_limit".to_string(), |f| {
            format!("{f:?}").to_lowercase()
        });
        println!(
            "{:>6} {:>9.1} {:>7} {:>11} {:>10.3}",
            o.seed, o.ret, o.length, end, o.final_distance_m
        );
    }
    println!(
        "mean return {:.1}, failures {:.0}%, arrivals {:.0}%, mean final distance {:.3} m",
        summary.mean_return,
        100.0 * summary.failure_rate,
        100.0 * summary.arrival_rate,
        summary.mean_final_distance_m
    );
    Ok(ExitCode::SUCCESS)
}

fn verify(path: &std::path::Path) -> Result<ExitCode> {
    let episodes = reference::read_file(path).context("reading the reference file")?;
    let report = reference::verify(&episodes);
    println!("{}", report.render());
    Ok(if report.passed() == episodes.len() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
