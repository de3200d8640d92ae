//! `metafly train ...`: the learners behind one set of conventions
//! (scenario, step budget, seed, output policy file, progress bar, CSV curve).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Subcommand, ValueEnum};

use metafly::learn::eval::{evaluate, EpisodeOutcome, EvalSummary};
use metafly::learn::ppo::{Ppo, PpoConfig};
use metafly::policy::PolicyFile;
use metafly::sim::scenario::Scenario;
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
    /// Scenario of checkpoint selection and of the final evaluation (default:
    /// the training scenario), e.g. to train on a curriculum and judge on
    /// the default task.
    #[arg(long)]
    pub eval_scenario: Option<String>,
    /// Checkpoint selection: every this many env steps (0 = off) evaluate the
    /// deterministic policy on validation seeds and keep the best checkpoint
    /// (fewest failures, then highest mean return) as the output instead of
    /// the last one.
    #[arg(long, default_value_t = 0)]
    pub select_every: u64,
    /// First validation seed of checkpoint selection (keep it apart from
    /// the evaluation seeds 1000..).
    #[arg(long, default_value_t = 5000)]
    pub select_seed: u64,
    /// Validation episodes per checkpoint.
    #[arg(long, default_value_t = 400)]
    pub select_episodes: usize,
    /// Only consider checkpoints after this many env steps.
    #[arg(long, default_value_t = 0)]
    pub select_after: u64,
}

/// First episode seed of training runs: far above any evaluation seed, so
/// training never sees the episodes it is judged on.
pub fn training_seed_base(seed: u64) -> u64 {
    (1u64 << 40) + (seed << 24)
}

/// `base` with the keys present in the TOML `text` replaced; unknown keys
/// are refused (by `PpoConfig`'s `deny_unknown_fields`: optional keys that
/// are unset in the base are absent from its table, yet valid).
pub fn overlay_config(base: &PpoConfig, text: &str) -> Result<PpoConfig> {
    let mut table = toml::Table::try_from(base).context("serialising the base schedule")?;
    let over: toml::Table = toml::from_str(text)?;
    for (k, v) in over {
        table.insert(k, v);
    }
    Ok(toml::Value::Table(table).try_into()?)
}

/// [`evaluate`] split over `threads` scoped threads (episode seeds and
/// results are those of the sequential call).
pub fn evaluate_parallel(
    file: &PolicyFile,
    scenario: &Scenario,
    seed: u64,
    episodes: usize,
    threads: usize,
) -> EvalSummary {
    let threads = threads.clamp(1, episodes.max(1));
    let chunk = episodes.div_ceil(threads);
    let outcomes: Vec<EpisodeOutcome> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|k| {
                let start = k * chunk;
                let n = chunk.min(episodes.saturating_sub(start));
                let mut p = file.policy();
                s.spawn(move || {
                    evaluate(
                        &mut p,
                        |x| scenario.episode_params(x),
                        seed + start as u64,
                        n,
                    )
                    .1
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().expect("evaluation thread"))
            .collect()
    });
    EvalSummary::from_outcomes(&outcomes)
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
    let eval_scenario = match &a.eval_scenario {
        Some(s) => scenario_arg(s).context("loading the evaluation scenario")?,
        None => scenario.clone(),
    };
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
        "env_steps,episodes,mean_return,mean_length,failure_rate,wall_time_s,\
         std0,std1,approx_kl,clip_fraction,value_loss,grad_norm,learning_rate,\
         val_mean_return,val_failure_rate",
    )?;
    let mut venv = VecEnv::new(
        scenario.clone(),
        cfg.n_envs,
        training_seed_base(a.seed),
        cfg.threads,
    );
    let bar = steps_bar(a.steps);
    let t0 = Instant::now();
    let snapshot = |ppo: &Ppo, wall: f64| {
        PolicyFile::new(
            ppo.model.clone(),
            ppo.params.clone(),
            ppo.normaliser.clone(),
            provenance(a.seed, ppo.env_steps, wall, None),
        )
    };
    // (failures, mean return, file) of the best validated checkpoint.
    let mut best: Option<(usize, f64, PolicyFile)> = None;
    let mut next_select = a.select_every.max(a.select_after);
    while ppo.env_steps < a.steps {
        let s = ppo.iterate(&mut venv);
        let last = ppo.env_steps >= a.steps;
        let mut val = (String::new(), String::new());
        if a.select_every > 0 && (ppo.env_steps >= next_select || last) {
            next_select = ppo.env_steps + a.select_every;
            let file = snapshot(&ppo, t0.elapsed().as_secs_f64())?;
            let v = evaluate_parallel(
                &file,
                &eval_scenario,
                a.select_seed,
                a.select_episodes,
                cfg.threads,
            );
            let fails = (v.failure_rate * v.episodes as f64).round() as usize;
            val = (
                format!("{:.3}", v.mean_return),
                format!("{:.4}", v.failure_rate),
            );
            let better = best
                .as_ref()
                .is_none_or(|(f, m, _)| fails < *f || (fails == *f && v.mean_return > *m));
            if better {
                best = Some((fails, v.mean_return, file));
            }
        }
        curve.row(&[
            s.env_steps.to_string(),
            s.episodes.to_string(),
            format!("{:.3}", s.mean_return),
            format!("{:.2}", s.mean_length),
            format!("{:.4}", s.failure_rate),
            format!("{:.3}", t0.elapsed().as_secs_f64()),
            format!("{:.4}", s.std[0]),
            format!("{:.4}", s.std[1]),
            format!("{:.5}", s.approx_kl),
            format!("{:.4}", s.clip_fraction),
            format!("{:.4}", s.value_loss),
            format!("{:.4}", s.grad_norm),
            format!("{:.3e}", s.learning_rate),
            val.0,
            val.1,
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
    let file = match best {
        Some((fails, mean, file)) => {
            eprintln!(
                "selected the checkpoint at {} env steps: {fails} failures in {} validation episodes from seed {}, mean return {mean:.1}",
                file.provenance.env_steps, a.select_episodes, a.select_seed
            );
            file
        }
        None => snapshot(&ppo, wall)?,
    };
    let steps_at = file.provenance.env_steps;
    let eval = (a.eval_episodes > 0)
        .then(|| evaluate_parallel(&file, &eval_scenario, 1000, a.eval_episodes, cfg.threads));
    let mut file = file;
    // Steps and wall time are the run's (what it cost to find this policy).
    file.provenance = provenance(a.seed, ppo.env_steps, wall, eval.as_ref());
    if steps_at != ppo.env_steps {
        if let Some(e) = file.provenance.evaluation.as_mut() {
            e.insert("selected_at_env_steps".into(), steps_at.into());
        }
    }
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
            "deterministic eval on {} seeds 1000..{}: mean return {:.1}, median {:.1}, failures {:.1}%, arrival {:.1}%",
            eval_scenario.name,
            999 + e.episodes,
            e.mean_return,
            e.median_return,
            100.0 * e.failure_rate,
            100.0 * e.arrival_rate
        );
    }
    Ok(ExitCode::SUCCESS)
}
