//! `metafly sim ...`: headless episodes and reference verification.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Subcommand;

use metafly::policy::PolicyFile;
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
        #[arg(long, default_value_t = metafly::learn::seeds::EVALUATION_SEED)]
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

/// The shipped policies compiled in, as (path, JSON), best first: the
/// fallback when the working directory has no `policies/` (another
/// directory, or a binary installed with `cargo install --path .`).
const SHIPPED_POLICIES: [(&str, &str); 2] = [
    (
        "policies/meta.json",
        include_str!("../../policies/meta.json"),
    ),
    (
        "policies/expert.json",
        include_str!("../../policies/expert.json"),
    ),
];

/// The best shipped policy, the meta-policy, else the expert, with the
/// name it is reported by: from `policies/` of the working directory where
/// that exists (so a remade policy is picked up), else the copy compiled
/// into this binary.
pub fn default_policy() -> Result<(String, PolicyFile)> {
    for (path, _) in SHIPPED_POLICIES {
        if Path::new(path).exists() {
            return Ok((path.to_string(), PolicyFile::load(path)?));
        }
    }
    let (path, json) = SHIPPED_POLICIES[0];
    let file = PolicyFile::from_json(json.as_bytes())
        .with_context(|| format!("the built-in copy of {path}"))?;
    Ok((format!("{path} (built in)"), file))
}

/// The best shipped policy file in `policies/` of the working directory.
pub fn shipped_policy_file() -> Result<PathBuf> {
    SHIPPED_POLICIES
        .iter()
        .map(|(p, _)| PathBuf::from(p))
        .find(|p| p.exists())
        .context("no shipped policy found (policies/meta.json or policies/expert.json); pass --policy FILE")
}

/// `--policy FILE` if given, else [`default_policy`].
pub fn policy_or_default(policy: Option<&Path>) -> Result<(String, PolicyFile)> {
    match policy {
        Some(p) => Ok((
            p.display().to_string(),
            PolicyFile::load(p).context("--policy")?,
        )),
        None => default_policy(),
    }
}

fn sim_run(
    policy: Option<PathBuf>,
    scenario: &str,
    seed: u64,
    episodes: usize,
) -> Result<ExitCode> {
    anyhow::ensure!(episodes > 0, "--episodes must be positive");
    let (name, file) = policy_or_default(policy.as_deref())?;
    let scenario = super::bench::scenario_arg(scenario).context("loading the scenario")?;
    let mut policy =
        metafly::control::guarded::flier(&file, metafly::control::guarded::GuardChoice::FromFile);
    println!("policy {name} on scenario {}", scenario.name);
    println!(
        "{:>6} {:>9} {:>7} {:>11} {:>10}",
        "seed", "return", "steps", "end", "final m"
    );
    let (summary, outcomes) = metafly::learn::eval::evaluate(
        &mut *policy,
        |s| scenario.episode_params(s),
        seed,
        episodes,
    );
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
