//! `metafly eval`: deterministic evaluation of a policy file on a scenario.

use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Args;

use metafly::control::guarded::{flier, GuardChoice};
use metafly::learn::demos::Demonstrator;
use metafly::learn::eval::evaluate_demonstrator;
use metafly::policy::PolicyFile;

use super::bench::scenario_arg;
use super::demos::ExpertArg;

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Policy file to evaluate, `auto` for the model-based AUTO controller
    /// on each episode's true dynamics (the second expert), or
    /// `auto-nominal` for AUTO planning with the nominal dynamics.
    #[arg(long)]
    pub policy: ExpertArg,
    /// Scenario: a shipped name or a path to a .toml file.
    #[arg(long, default_value = "sitl/scenarios/default.toml")]
    pub scenario: String,
    /// Number of episodes.
    #[arg(long, default_value_t = 200)]
    pub episodes: usize,
    /// Seed of the first episode; episode i uses seed + i (Python's random.seed on the default scenario).
    #[arg(long, default_value_t = metafly::learn::seeds::EVALUATION_SEED)]
    pub seed: u64,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Recoverability labels CSV (`metafly experiment recoverable`) for the
    /// excess failure rate; default docs/results/recoverable_<scenario>.csv
    /// when it exists.
    #[arg(long)]
    pub labels: Option<std::path::PathBuf>,
    /// Guard the policy file: AUTO's planner on this vehicle model (a
    /// shipped scenario name or a .toml file of one vehicle) flies its
    /// recoveries, as `metafly fly --guard` does.
    #[arg(long, conflicts_with = "no_guard")]
    pub guard: Option<String>,
    /// Fly the network alone, without the guard model the policy file carries.
    #[arg(long)]
    pub no_guard: bool,
}

pub fn run(a: EvalArgs) -> Result<ExitCode> {
    anyhow::ensure!(a.episodes > 0, "--episodes must be positive");
    let scenario = scenario_arg(&a.scenario).context("loading the scenario")?;
    let box_size = scenario.params.mdp.box_size;
    // A policy file flies as `fly` flies it: guarded by `--guard`, else by
    // the file's own model unless `--no-guard`.
    let (mut flown, mut expert, guard);
    let mut demonstrator = match &a.policy {
        ExpertArg::File(p) => {
            let file = PolicyFile::load(p)?;
            guard = super::fly::guard_for(a.guard.as_deref(), a.no_guard, &file, box_size)?;
            let choice = guard
                .as_ref()
                .map_or(GuardChoice::Off, |(_, m)| GuardChoice::Model(m));
            flown = flier(&file, choice);
            Demonstrator::Policy(&mut *flown)
        }
        other => {
            anyhow::ensure!(
                a.guard.is_none(),
                "--guard guards a policy file, not {other}"
            );
            guard = None;
            expert = other.load()?;
            expert.demonstrator()
        }
    };
    let (s, outcomes) = evaluate_demonstrator(&mut demonstrator, &scenario, a.seed, a.episodes);
    let failed: Vec<u64> = outcomes
        .iter()
        .filter(|o| o.failure.is_some())
        .map(|o| o.seed)
        .collect();
    let excess =
        super::recoverable::excess_for_eval(a.labels.as_deref(), &scenario.name, &outcomes)?;
    if a.json {
        let mut v = serde_json::to_value(&s)?;
        v["failed_seeds"] = failed.clone().into();
        excess.add_json(&mut v);
        v["policy"] = a.policy.to_string().into();
        v["guard"] = guard.as_ref().map(|(name, _)| name.clone()).into();
        v["scenario"] = scenario.name.clone().into();
        println!("{v}");
    } else {
        println!(
            "policy {}{} on scenario {} (seeds {}..{})",
            a.policy,
            guard.as_ref().map_or(String::new(), |(name, _)| format!(
                " guarded on model {name}"
            )),
            scenario.name,
            a.seed,
            a.seed + a.episodes as u64 - 1
        );
        println!("{:<22} {:>10}", "episodes", s.episodes);
        println!("{:<22} {:>10.1}", "mean return", s.mean_return);
        println!("{:<22} {:>10.1}", "median return", s.median_return);
        println!("{:<22} {:>9.1}%", "failure rate", 100.0 * s.failure_rate);
        println!("{:<22} {:>10.1}", "mean length", s.mean_length);
        println!("{:<22} {:>9.1}%", "arrival rate", 100.0 * s.arrival_rate);
        println!(
            "{:<22} {:>10.3}",
            "mean final distance m", s.mean_final_distance_m
        );
        println!("{:<22} {:?}", "failed seeds", failed);
        super::recoverable::print_excess(&excess);
    }
    Ok(ExitCode::SUCCESS)
}
