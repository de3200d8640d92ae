//! `metafly train ...`: the learners behind one set of conventions
//! (scenario, step budget, seed, output policy file, progress bar, CSV curve).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Subcommand, ValueEnum};

use metafly::learn::eval::evaluate;
use metafly::learn::ppo::{Ppo, PpoConfig};
use metafly::policy::PolicyFile;
use metafly::sim::vec_env::VecEnv;

use super::bench::scenario_arg;
use super::common::{default_curve_path, provenance, steps_bar, Csv};

#[derive(Subcommand, Debug)]
pub enum TrainCommand {
    /// PPO on the scenario's env reward.
    Ppo(PpoArgs),
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Schedule {
    /// Stable-Baselines3's defaults (2048-step rollouts, minibatch 64, 10 epochs).
    Sb3,
    /// This crate's fastest measured schedule (used for the shipped expert).
    Fast,
}

#[derive(Args, Debug)]
pub struct PpoArgs {
    /// Scenario: a shipped name or a path to a .toml file.
    #[arg(long, default_value = "sitl/scenarios/default.toml")]
    pub scenario: String,
    /// Env steps to train for.
    #[arg(long)]
    pub steps: u64,
    /// Training seed (network init, sampling, episode seeds far from evaluation seeds).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output policy file.
    #[arg(long)]
    pub out: PathBuf,
    /// Hyper-parameter schedule.
    #[arg(long, value_enum, default_value = "fast")]
    pub schedule: Schedule,
    /// TOML file of PPO hyper-parameters overriding the schedule's (keys of `PpoConfig`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Continue from this policy file (its networks and normaliser).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Learning-curve CSV (default: beside --out, .curve.csv).
    #[arg(long)]
    pub curve: Option<PathBuf>,
    /// Episodes of the final deterministic evaluation stored in the file's provenance (seeds 1000..).
    #[arg(long, default_value_t = 200)]
    pub eval_episodes: usize,
    /// Env threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
}

/// First episode seed of training runs: far above any evaluation seed, so
/// training never sees the episodes it is judged on.
pub fn training_seed_base(seed: u64) -> u64 {
    (1u64 << 40) + (seed << 24)
}

/// `base` with the keys present in the TOML `text` replaced; unknown keys are refused.
pub fn overlay_config(base: &PpoConfig, text: &str) -> Result<PpoConfig> {
    let mut table = toml::Table::try_from(base).context("serialising the base schedule")?;
    let over: toml::Table = toml::from_str(text)?;
    for (k, v) in over {
        anyhow::ensure!(table.contains_key(&k), "unknown PPO key `{k}`");
        table.insert(k, v);
    }
    Ok(toml::Value::Table(table).try_into()?)
}

pub fn run(cmd: TrainCommand) -> Result<ExitCode> {
    match cmd {
        TrainCommand::Ppo(a) => ppo(a),
    }
}

fn ppo(a: PpoArgs) -> Result<ExitCode> {
    anyhow::ensure!(a.steps > 0, "--steps must be positive");
    anyhow::ensure!(a.threads > 0, "--threads must be positive");
    let scenario = scenario_arg(&a.scenario).context("loading the scenario")?;
    let mut cfg = match a.schedule {
        Schedule::Sb3 => PpoConfig::sb3(),
        Schedule::Fast => PpoConfig::fast(),
    };
    if let Some(path) = &a.config {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        cfg = overlay_config(&cfg, &text)
            .with_context(|| format!("{}: invalid PPO configuration", path.display()))?;
    }
    cfg.threads = a.threads;
    cfg.validate().map_err(anyhow::Error::msg)?;
    let mut ppo = match &a.init {
        None => Ppo::new(cfg.clone(), a.seed, a.steps),
        Some(p) => {
            let f = PolicyFile::load(p)?;
            anyhow::ensure!(
                f.model().critic.is_some(),
                "{}: has no critic to continue PPO with",
                p.display()
            );
            Ppo::from_parts(
                cfg.clone(),
                f.model().clone(),
                f.params().to_vec(),
                f.normaliser().clone(),
                a.seed,
                a.steps,
            )
        }
    };
    let curve_path = a
        .curve
        .clone()
        .unwrap_or_else(|| default_curve_path(&a.out));
    let mut curve = Csv::create(
        &curve_path,
        "env_steps,episodes,mean_return,mean_length,failure_rate,wall_time_s",
    )?;
    let mut venv = VecEnv::new(
        scenario.clone(),
        cfg.n_envs,
        training_seed_base(a.seed),
        cfg.threads,
    );
    let bar = steps_bar(a.steps);
    let t0 = Instant::now();
    while ppo.env_steps < a.steps {
        let s = ppo.iterate(&mut venv);
        curve.row(&[
            s.env_steps.to_string(),
            s.episodes.to_string(),
            format!("{:.3}", s.mean_return),
            format!("{:.2}", s.mean_length),
            format!("{:.4}", s.failure_rate),
            format!("{:.3}", t0.elapsed().as_secs_f64()),
        ])?;
        bar.set_position(s.env_steps.min(a.steps));
        if s.iter_episodes > 0 {
            bar.set_message(format!(
                "return {:.0} fail {:.0}%",
                s.mean_return,
                100.0 * s.failure_rate
            ));
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    bar.finish_and_clear();
    drop(venv);
    let params = ppo.params.clone();
    let file = PolicyFile::new(
        ppo.model.clone(),
        params,
        ppo.normaliser.clone(),
        provenance(a.seed, ppo.env_steps, wall, None),
    )?;
    let eval = (a.eval_episodes > 0).then(|| {
        let mut p = file.policy();
        evaluate(
            &mut p,
            |s| scenario.episode_params(s),
            1000,
            a.eval_episodes,
        )
        .0
    });
    let mut file = file;
    file.provenance = provenance(a.seed, ppo.env_steps, wall, eval.as_ref());
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    file.save_atomic(&a.out)?;
    eprintln!(
        "trained {} env steps in {:.1} s ({:.0} steps/s); wrote {} and {}",
        ppo.env_steps,
        wall,
        ppo.env_steps as f64 / wall,
        a.out.display(),
        curve_path.display()
    );
    if let Some(e) = eval {
        eprintln!(
            "deterministic eval on seeds 1000..{}: mean return {:.1}, median {:.1}, failures {:.1}%, arrival {:.1}%",
            999 + e.episodes,
            e.mean_return,
            e.median_return,
            100.0 * e.failure_rate,
            100.0 * e.arrival_rate
        );
    }
    Ok(ExitCode::SUCCESS)
}
