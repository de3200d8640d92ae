//! `metafly experiment recoverable`: labels every episode of a scenario
//! survivable or not (`metafly::experiments::recoverable`) and caches the
//! labels as `recoverable_<scenario>.csv` in the output directory.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use metafly::experiments::recoverable::{
    label_episodes, labels_path, Certify, EvalLabels, LabelRun, LabelSet, SearchConfig,
};
use metafly::learn::eval::EpisodeOutcome;
use metafly::policy::{Policy, PolicyFile};

use super::bench::scenario_arg;
use super::common::CODE_REVISION;

/// The search budget flags (defaults: [`SearchConfig::default`]).
#[derive(Args, Debug, Clone)]
pub struct BudgetArgs {
    /// Search: independent CEM restarts per episode.
    #[arg(long, default_value_t = SearchConfig::default().restarts)]
    pub restarts: usize,
    /// Search: CEM iterations per restart.
    #[arg(long, default_value_t = SearchConfig::default().iterations)]
    pub iterations: usize,
    /// Search: candidate action sequences per iteration.
    #[arg(long, default_value_t = SearchConfig::default().samples)]
    pub samples: usize,
    /// Search: elite candidates refitted per iteration.
    #[arg(long, default_value_t = SearchConfig::default().elites)]
    pub elites: usize,
    /// Search: steps each searched action is held.
    #[arg(long, default_value_t = SearchConfig::default().hold)]
    pub hold: usize,
    /// Search: steps of the searched plan (a multiple of --hold).
    #[arg(long, default_value_t = SearchConfig::default().horizon)]
    pub horizon: usize,
    /// Search: steps the cascade flies on after the plan in each score.
    #[arg(long, default_value_t = SearchConfig::default().lookahead)]
    pub lookahead: usize,
    /// Search: seed of the search's random streams.
    #[arg(long, default_value_t = SearchConfig::default().seed)]
    pub search_seed: u64,
}

impl BudgetArgs {
    fn config(&self) -> SearchConfig {
        SearchConfig {
            restarts: self.restarts,
            iterations: self.iterations,
            samples: self.samples,
            elites: self.elites,
            hold: self.hold,
            horizon: self.horizon,
            lookahead: self.lookahead,
            seed: self.search_seed,
            ..SearchConfig::default()
        }
    }
}

/// What `experiment recoverable` needs from the experiment flags.
pub struct RecoverableArgs<'a> {
    pub scenario: &'a str,
    pub episodes: usize,
    pub seed: u64,
    pub certify: &'a [PathBuf],
    pub search_only: bool,
    pub budget: &'a BudgetArgs,
    pub out_dir: &'a Path,
}

pub fn run(a: RecoverableArgs<'_>) -> Result<ExitCode> {
    anyhow::ensure!(a.episodes > 0, "--episodes must be positive");
    let cfg = a.budget.config();
    cfg.validate()?;
    let scenario = scenario_arg(a.scenario).context("loading the scenario")?;
    let files: Vec<(String, PolicyFile)> = a
        .certify
        .iter()
        .map(|p| {
            PolicyFile::load(p)
                .with_context(|| format!("loading certificate policy {}", p.display()))
                .map(|f| (p.display().to_string(), f))
        })
        .collect::<Result<_>>()?;
    let make = || -> Vec<(String, Box<dyn Policy>)> {
        files
            .iter()
            .map(|(n, f)| {
                (
                    n.clone(),
                    metafly::control::guarded::flier(
                        f,
                        metafly::control::guarded::GuardChoice::FromFile,
                    ),
                )
            })
            .collect()
    };
    let seeds: Vec<u64> = (0..a.episodes as u64).map(|i| a.seed + i).collect();
    let last = a.seed + a.episodes as u64 - 1;
    eprintln!(
        "recoverable: scenario {} seeds {}..={} on {} threads",
        scenario.name,
        a.seed,
        last,
        rayon::current_num_threads()
    );
    eprintln!("search budget per episode: {}", cfg.describe());
    let bar = ProgressBar::new(a.episodes as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} episodes {msg}",
        )
        .expect("valid template"),
    );
    let t0 = Instant::now();
    let total = AtomicU64::new(0);
    let certify = if a.search_only {
        anyhow::ensure!(
            a.certify.is_empty(),
            "--search-only takes no --certify policies"
        );
        eprintln!("--search-only: no certificates, the search alone decides");
        Certify::SearchOnly
    } else {
        Certify::All
    };
    let labels = label_episodes(&scenario, &seeds, &cfg, &make, certify, &|l| {
        let n = total.fetch_add(l.steps, Ordering::Relaxed) + l.steps;
        bar.set_message(format!("{:.1} M sim steps", n as f64 * 1e-6));
        if !l.survivable {
            bar.println(format!(
                "  seed {}: no survival found (longest {} steps, {:.1} M steps searched)",
                l.seed,
                l.best.steps,
                l.steps as f64 * 1e-6
            ));
        }
        bar.inc(1);
    });
    bar.finish_and_clear();
    let names: Vec<String> = files.iter().map(|(n, _)| n.clone()).collect();
    let run = LabelRun {
        seeds: (a.seed, last),
        search: &cfg,
        certificates: (!a.search_only).then_some(&names[..]),
        code_revision: CODE_REVISION,
        command: &std::env::args().collect::<Vec<_>>(),
        wall_s: t0.elapsed().as_secs_f64(),
        threads: rayon::current_num_threads(),
    };
    let set = LabelSet::new(&scenario.name, run.notes(&labels), labels);
    let path = labels_path(a.out_dir, &scenario.name);
    set.write(&path)?;
    for line in run.report(&set) {
        println!("{line}");
    }
    println!("wrote {}", path.display());
    Ok(ExitCode::SUCCESS)
}

/// Reads the labels for `metafly eval` (`--labels`, else the scenario's
/// default file under docs/results when it exists), prints the library's
/// notes on stderr.
pub fn excess_for_eval(
    labels: Option<&Path>,
    scenario: &str,
    outcomes: &[EpisodeOutcome],
) -> Result<EvalLabels> {
    let l = EvalLabels::for_outcomes(labels, Path::new("docs/results"), scenario, outcomes)?;
    for n in &l.notes {
        if n.starts_with("LABEL BUG") {
            eprintln!("{n}");
        } else {
            eprintln!("note: {n}");
        }
    }
    Ok(l)
}

/// Prints the excess lines of `metafly eval`'s table.
pub fn print_excess(e: &EvalLabels) {
    match (&e.file, &e.excess) {
        (Some(f), Some(x)) => {
            match x.excess_failure_rate {
                Some(r) => println!("{:<22} {:>9.1}%", "excess failure rate", 100.0 * r),
                None => println!("{:<22} {:>10}", "excess failure rate", "n/a"),
            }
            println!(
                "{:<22} {} of {} labelled ({} survivable), labels {}",
                "excess failures",
                x.excess_failures,
                x.labelled_episodes,
                x.survivable_episodes,
                f.display()
            );
            println!("{:<22} {:?}", "unsurvivable seeds", x.unsurvivable_seeds);
            if !x.label_bugs.is_empty() {
                println!(
                    "{:<22} {:?} (labelled unsurvivable, survived)",
                    "LABEL BUGS", x.label_bugs
                );
            }
        }
        _ => println!("{:<22} {:>10}", "excess failure rate", "no labels"),
    }
}
