//! `metafly experiment <name>`: regenerates one of the paper's figures or
//! tables (CSV + PNG in `--out`), prints its results, and in `--quick` mode
//! exits non-zero when a check that learning happened fails.
//! `metafly experiment replot` redraws every figure in `--out` from the CSV
//! files there, with no training (the experiments draw through the same
//! code).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Result;
use clap::Args;

use metafly::experiments::figures::{self, Options, NAMES};

#[derive(Args, Debug)]
pub struct ExperimentArgs {
    /// fig4 (CartPole), fig9 (with fig10), fig11, fig12, table3, fig13, fig14, adapt, generalise, identify, adapt-guard, hold, recoverable, all (the paper's), or replot (every figure in --out redrawn from its CSV files, no training).
    pub name: String,
    /// Tiny budgets (all experiments together in under two minutes); assert learning.
    #[arg(long)]
    pub quick: bool,
    /// Seeds per configuration (default: per experiment, e.g. 5 for fig11).
    #[arg(long)]
    pub seeds: Option<usize>,
    /// Output directory (default docs/results, or target/experiments-quick with --quick).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The expert policy file for demonstrations (trained with PPO if missing).
    #[arg(long, default_value = "policies/expert.json")]
    pub expert: PathBuf,
    /// Fig. 9's well-trained policy, the meta-policy of `experiment adapt` (default for both: policies/meta-default.json, the memoryless paper reproduction those docs report) and the flying policy of `identify` and `adapt-guard` (default: policies/meta.json); `hold` measures this one (default: meta.json, student-h8.json and expert.json); `generalise` trains its own.
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Env threads per run.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// recoverable: scenario, a shipped name or a path to a .toml file.
    #[arg(long, default_value = "default")]
    pub scenario: String,
    /// recoverable: episodes to label.
    #[arg(long, default_value_t = 200)]
    pub episodes: usize,
    /// recoverable, adapt-guard and hold: seed of the first (evaluation) episode; episode i uses seed + i (as `metafly eval --seed`).
    #[arg(long, default_value_t = metafly::learn::seeds::EVALUATION_SEED)]
    pub seed: u64,
    /// recoverable: a policy file whose survivals also prove an episode survivable (repeatable).
    #[arg(long)]
    pub certify: Vec<PathBuf>,
    /// recoverable: no certificates (AUTO, policies); the search alone labels (calibration).
    #[arg(long)]
    pub search_only: bool,
    #[command(flatten)]
    pub budget: super::recoverable::BudgetArgs,
    /// generalise: the meta-policy's recipe, trained for each seed.
    #[arg(long, default_value = "policies/recipes/meta.toml")]
    pub recipe: PathBuf,
}

pub fn run(a: ExperimentArgs) -> Result<ExitCode> {
    anyhow::ensure!(a.threads > 0, "--threads must be positive");
    anyhow::ensure!(a.seeds != Some(0), "--seeds must be at least 1");
    let names: Vec<&str> = if a.name == "all" {
        NAMES.to_vec()
    } else {
        vec![a.name.as_str()]
    };
    let out = a.out.clone().unwrap_or_else(|| {
        PathBuf::from(if a.quick {
            "target/experiments-quick"
        } else {
            "docs/results"
        })
    });
    let o = Options {
        quick: a.quick,
        seeds: a.seeds,
        out_dir: out.clone(),
        expert: a.expert.clone(),
        // `hold` measures its own list of shipped policies unless told one.
        policy: if a.name == "hold" {
            a.policy.clone()
        } else {
            Some(a.policy.clone().unwrap_or_else(|| {
                PathBuf::from(if a.name == "identify" || a.name == "adapt-guard" {
                    "policies/meta.json"
                } else {
                    "policies/meta-default.json"
                })
            }))
        },
        threads: a.threads,
    };
    if a.name == "replot" {
        let r = metafly::experiments::replot::replot(&out)?;
        for f in &r.drawn {
            println!("wrote {}", f.display());
        }
        for (png, csv) in &r.skipped {
            println!("skipped {png}: no {}", csv.display());
        }
        return Ok(ExitCode::SUCCESS);
    }
    if a.name == "recoverable" {
        return super::recoverable::run(super::recoverable::RecoverableArgs {
            scenario: &a.scenario,
            episodes: a.episodes,
            seed: a.seed,
            certify: &a.certify,
            search_only: a.search_only,
            budget: &a.budget,
            out_dir: &out,
        });
    }
    let mut failed = false;
    for name in names {
        let t0 = Instant::now();
        let mut log = |l: &str| eprintln!("[{:7.1} s] {l}", t0.elapsed().as_secs_f64());
        let report = if name == "adapt" {
            metafly::experiments::adapt::run(&o, &mut log)?
        } else if name == "identify" {
            metafly::experiments::identify::run(&o, &mut log)?
        } else if name == "adapt-guard" {
            metafly::experiments::adapt_guard::run(&o, a.seed, &mut log)?
        } else if name == "hold" {
            metafly::experiments::hold::run(&o, a.seed, &mut log)?
        } else if name == "generalise" {
            metafly::experiments::generalise::run(&o, &a.recipe, &mut log)?
        } else {
            figures::run(name, &o, &mut log)?
        };
        println!(
            "## {} ({:.1} s{})",
            report.name,
            t0.elapsed().as_secs_f64(),
            if a.quick { ", quick" } else { "" }
        );
        for l in &report.lines {
            println!("{l}");
        }
        for f in &report.files {
            println!("wrote {}", f.display());
        }
        for c in &report.checks {
            println!("[{}] {}", if c.passed { "ok" } else { "FAILED" }, c.what);
        }
        failed |= !report.passed();
    }
    Ok(if failed && a.quick {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}
