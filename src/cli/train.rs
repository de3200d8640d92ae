//! `metafly train ...`: the learners behind one set of conventions
//! (scenario, step budget, seed, output policy file, progress bar, CSV curve).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Subcommand, ValueEnum};

use metafly::learn::ppo::PpoConfig;
use metafly::learn::run::{
    self as driver, CurvePoint, EvalSpec, FinalEval, Learner, Outcome, Progress, RunError, RunSpec,
    SelectWhen, Selection, Start, Stats,
};
use metafly::learn::seeds;
use metafly::policy::{HistorySpec, PolicyFile};
use metafly::sim::scenario::Scenario;

use super::bench::scenario_arg;
use super::common::{
    default_curve_path, print_final_eval, provenance, save_policy, steps_bar, Csv,
};

#[derive(Subcommand, Debug)]
pub enum TrainCommand {
    /// PPO on the scenario's env reward.
    Ppo(Box<PpoArgs>),
    /// GAIL on demonstrations (the env reward is only reported).
    Gail(Box<GailArgs>),
    /// Reptile with PPO inner loops over the scenario's tasks (Algorithm 1, batched).
    Reptile(Box<ReptileArgs>),
    /// Reptile + GAIL over demonstrated tasks (Algorithm 2).
    ReptileGail(Box<ReptileGailArgs>),
    /// Distil a model-based teacher into an MLP: behaviour cloning, then DAgger.
    Distill(Box<DistillArgs>),
    /// The shipped meta-policy from its recipe: DAgger distillation of AUTO into a history-aware student, then Reptile + GAIL over the task distribution.
    Meta(Box<MetaRecipeArgs>),
}

#[derive(Args, Debug)]
pub struct MetaRecipeArgs {
    /// The recipe file (TOML; src/experiments/meta_recipe.rs).
    #[arg(long, default_value = "policies/recipes/meta.toml")]
    pub recipe: PathBuf,
    /// Training seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output policy file (the meta-policy).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the distilled student of stage 1 here.
    #[arg(long)]
    pub student_out: Option<PathBuf>,
    /// Final deterministic evaluation episodes (seeds 1000..) on the default scenario, into the provenance.
    #[arg(long, default_value_t = 200)]
    pub eval_episodes: usize,
    /// Threads (env stepping, labelling and evaluation).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Schedule {
    /// Stable-Baselines3's defaults (2048-step rollouts, minibatch 64, 10 epochs).
    Sb3,
    /// This crate's fast schedule (the base of the shipped expert's, see policies/README.md).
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
    /// More training scenarios (a curriculum): iterations cycle through
    /// `--scenario` and these in order, each with its own envs and episode
    /// seeds. Repeat one to give it more weight.
    #[arg(long)]
    pub mix: Vec<String>,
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
    #[arg(long, default_value_t = seeds::VALIDATION_SEED)]
    pub select_seed: u64,
    /// Validation episodes per checkpoint.
    #[arg(long, default_value_t = 400)]
    pub select_episodes: usize,
    /// Only consider checkpoints after this many env steps.
    #[arg(long, default_value_t = 0)]
    pub select_after: u64,
}

/// `base` with the keys present in the TOML `text` replaced; unknown keys
/// are refused (by `PpoConfig`'s `deny_unknown_fields`: optional keys that
/// are unset in the base are absent from its table, yet valid).
pub fn overlay_config(base: &PpoConfig, text: &str) -> Result<PpoConfig> {
    overlay(base, text)
}

/// `file` with this process's command line and code revision and the
/// run's wall time in its provenance (the library takes no clock and no
/// argv).
fn stamp(mut file: PolicyFile, wall: f64) -> PolicyFile {
    let p = provenance(file.provenance.seed, file.provenance.env_steps, wall, None);
    file.provenance.command_line = p.command_line;
    file.provenance.code_revision = p.code_revision;
    file.provenance.wall_time_s = wall;
    file
}

/// The selection line on stderr, if a checkpoint was chosen.
fn say_selected(outcome: &Outcome, select: Option<&Selection>) {
    if let (Some(c), Some(s)) = (&outcome.trained.selected, select) {
        eprintln!(
            "selected the checkpoint at {} env steps: {} failures in {} validation episodes from seed {}, mean return {:.1}",
            c.env_steps,
            (c.validation.failure_rate * c.validation.episodes as f64).round(),
            c.validation.episodes,
            s.first_seed,
            c.validation.mean_return
        );
    }
}

/// Runs `spec` with a progress bar, `row` writing the curve (it says
/// whether the bar gets a message), then stamps and writes the file.
/// Returns the outcome and the wall time of training.
fn drive(
    spec: &RunSpec,
    out: &std::path::Path,
    row: &mut dyn FnMut(&Progress, f64) -> Result<Option<String>>,
) -> Result<(Outcome, f64)> {
    spec.validate()?;
    let bar = steps_bar(spec.steps);
    let t0 = Instant::now();
    let mut io_err = None;
    let mut wall = 0.0;
    let outcome = driver::run(spec, &mut |p| {
        let t = t0.elapsed().as_secs_f64();
        match row(p, t) {
            Ok(Some(m)) => bar.set_message(m),
            Ok(None) => {}
            Err(e) => {
                io_err.get_or_insert(e);
            }
        }
        bar.set_position(p.point.env_steps.min(spec.steps));
        if p.last {
            wall = t0.elapsed().as_secs_f64();
        }
    });
    if let Some(e) = io_err {
        return Err(e);
    }
    let mut outcome = outcome?;
    bar.finish_and_clear();
    say_selected(&outcome, spec.select.as_ref());
    outcome.file = stamp(outcome.file, wall);
    save_policy(&outcome.file, out)?;
    Ok((outcome, wall))
}

pub fn run(cmd: TrainCommand) -> Result<ExitCode> {
    match cmd {
        TrainCommand::Ppo(a) => ppo(*a),
        TrainCommand::Gail(a) => gail(*a),
        TrainCommand::Reptile(a) => reptile(*a),
        TrainCommand::ReptileGail(a) => reptile_gail(*a),
        TrainCommand::Distill(a) => distill(*a),
        TrainCommand::Meta(a) => meta(*a),
    }
}

fn meta(a: MetaRecipeArgs) -> Result<ExitCode> {
    use metafly::experiments::meta_recipe::{train_meta, MetaRecipe};
    anyhow::ensure!(a.threads > 0, "--threads must be positive");
    let recipe = MetaRecipe::load(&a.recipe)?;
    // Labelling runs on the rayon pool; size it to --threads (the first
    // call wins, which is this one in a `train meta` process).
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads)
        .build_global();
    let t0 = Instant::now();
    let t = train_meta(&recipe, a.seed, a.threads, &mut |l| {
        eprintln!("[{:7.1} s] {l}", t0.elapsed().as_secs_f64())
    })?;
    let wall = t0.elapsed().as_secs_f64();
    let files = t.files(a.seed, a.eval_episodes, a.threads)?;
    if let Some(p) = &a.student_out {
        save_policy(&stamp(files.student, wall), p)?;
        eprintln!("wrote the stage-1 student {}", p.display());
    }
    save_policy(&stamp(files.meta, wall), &a.out)?;
    eprintln!(
        "meta: {} distillation + {} Reptile + GAIL and PPO fine-tuning env steps ({} demonstrated pairs, AUTO mean {:.0}) in {wall:.1} s; wrote {}",
        t.student.env_steps,
        t.meta.env_steps,
        t.pool.0,
        t.pool.1,
        a.out.display()
    );
    if let Some(e) = &files.evaluation {
        print_final_eval("default", e);
    }
    Ok(ExitCode::SUCCESS)
}

/// The training scenario and the `--mix` curriculum.
fn scenarios(main: &str, mix: &[String]) -> Result<(Scenario, Vec<Scenario>)> {
    let scenario = scenario_arg(main).context("loading the scenario")?;
    let mix = mix
        .iter()
        .map(|m| scenario_arg(m).with_context(|| format!("loading the --mix scenario {m}")))
        .collect::<Result<_>>()?;
    Ok((scenario, mix))
}

fn eval_scenario_of(arg: &Option<String>, train: &Scenario) -> Result<Scenario> {
    match arg {
        Some(s) => scenario_arg(s).context("loading the evaluation scenario"),
        None => Ok(train.clone()),
    }
}

fn ppo(a: PpoArgs) -> Result<ExitCode> {
    anyhow::ensure!(a.steps > 0, "--steps must be positive");
    anyhow::ensure!(a.threads > 0, "--threads must be positive");
    let (scenario, mix) = scenarios(&a.scenario, &a.mix)?;
    let eval_scenario = eval_scenario_of(&a.eval_scenario, &scenario)?;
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
    // The file's layout wins over the schedule's default of 0; a
    // configuration that asks for another length is a mistake.
    cfg.set_history_spec(history_of_init(&a.init, cfg.history_spec())?);
    let spec = RunSpec {
        init: load_init(&a.init, "PPO")?,
        learner: Learner::Ppo { cfg, scenario, mix },
        seed: a.seed,
        steps: a.steps,
        threads: a.threads,
        curve_eval: None,
        select: (a.select_every > 0).then(|| Selection {
            scenario: eval_scenario.clone(),
            first_seed: a.select_seed,
            episodes: a.select_episodes,
            when: SelectWhen::Spaced {
                every: a.select_every,
                after: a.select_after,
            },
        }),
        final_eval: FinalEval {
            scenario: eval_scenario.clone(),
            episodes: a.eval_episodes,
        },
    };
    let curve_path = a
        .curve
        .clone()
        .unwrap_or_else(|| default_curve_path(&a.out));
    let mut curve = Csv::create(&curve_path, driver::PPO_CURVE_HEADER)?;
    let (outcome, wall) = drive(&spec, &a.out, &mut |p, t| {
        let Stats::Ppo(s) = p.stats else {
            return Ok(None);
        };
        curve.row(driver::ppo_curve_row(s, t, p.validation))?;
        Ok((s.iter_episodes > 0).then(|| {
            format!(
                "return {:.0} fail {:.0}%",
                s.mean_return,
                100.0 * s.failure_rate
            )
        }))
    })?;
    let steps = outcome.trained.env_steps;
    eprintln!(
        "trained {steps} env steps in {wall:.1} s ({:.0} steps/s); wrote {} and {}",
        steps as f64 / wall,
        a.out.display(),
        curve_path.display()
    );
    if let Some(e) = &outcome.evaluation {
        print_final_eval(&eval_scenario.name, e);
    }
    Ok(ExitCode::SUCCESS)
}

// ---------------------------------------------------------------------------
// Distillation.

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Teacher {
    /// The AUTO controller (cascade + recovery planner on the true dynamics).
    Auto,
}

#[derive(Args, Debug)]
pub struct DistillArgs {
    /// Scenario the teacher and student fly: a shipped name or a .toml path.
    #[arg(long, default_value = "sitl/scenarios/default.toml")]
    pub scenario: String,
    /// The teacher whose actions label every visited observation.
    #[arg(long, value_enum, default_value = "auto")]
    pub teacher: Teacher,
    /// Start from this policy file (its networks and normaliser; it needs a critic).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Env steps to collect (whole rounds; at least one).
    #[arg(long, default_value_t = 1_000_000)]
    pub steps: u64,
    /// Training seed (network init, β-mixing, episode seeds far from evaluation seeds).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output policy file.
    #[arg(long)]
    pub out: PathBuf,
    /// TOML file of distillation hyper-parameters (keys of `DistillConfig`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Learning-curve CSV (default: beside --out, .curve.csv).
    #[arg(long)]
    pub curve: Option<PathBuf>,
    /// Scenario of checkpoint selection and of the final evaluation (default: the training scenario).
    #[arg(long)]
    pub eval_scenario: Option<String>,
    /// Checkpoint selection every this many rounds (0 = off: keep the last):
    /// the deterministic student on validation seeds, the best (fewest
    /// failures, then highest mean return) is written.
    #[arg(long, default_value_t = 4)]
    pub select_every: usize,
    /// First validation seed of checkpoint selection (keep it apart from 1000..).
    #[arg(long, default_value_t = seeds::VALIDATION_SEED)]
    pub select_seed: u64,
    /// Validation episodes per checkpoint.
    #[arg(long, default_value_t = 400)]
    pub select_episodes: usize,
    /// Only consider checkpoints after this many rounds.
    #[arg(long, default_value_t = 0)]
    pub select_after: usize,
    /// Episodes of the final deterministic evaluation stored in the file's provenance (seeds 1000..).
    #[arg(long, default_value_t = 200)]
    pub eval_episodes: usize,
    /// Threads (env stepping, labelling, evaluation).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// More training scenarios (a curriculum): every round collects from
    /// `--scenario` and from each of these, with its own envs, episode seeds
    /// and teachers on its true dynamics.
    #[arg(long)]
    pub mix: Vec<String>,
}

fn distill(a: DistillArgs) -> Result<ExitCode> {
    use metafly::learn::distill::DistillConfig;
    anyhow::ensure!(a.steps > 0, "--steps must be positive");
    anyhow::ensure!(a.threads > 0, "--threads must be positive");
    let Teacher::Auto = a.teacher;
    let (scenario, mix) = scenarios(&a.scenario, &a.mix)?;
    let eval_scenario = eval_scenario_of(&a.eval_scenario, &scenario)?;
    let cfg: DistillConfig = read_overlay(DistillConfig::default(), &a.config)?;
    cfg.validate()?;
    // Labelling runs on the rayon pool; size it to --threads (the first
    // call wins, which is this one in a `train distill` process).
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads)
        .build_global();
    let init = match &a.init {
        None => None,
        Some(p) => Some(Start::of_file(&PolicyFile::load(p)?)),
    };
    let spec = RunSpec {
        learner: Learner::Distill { cfg, scenario, mix },
        init,
        seed: a.seed,
        steps: a.steps,
        threads: a.threads,
        curve_eval: None,
        select: (a.select_every > 0).then(|| Selection {
            scenario: eval_scenario.clone(),
            first_seed: a.select_seed,
            episodes: a.select_episodes,
            when: SelectWhen::Iterations {
                every: a.select_every,
                after: a.select_after,
            },
        }),
        final_eval: FinalEval {
            scenario: eval_scenario.clone(),
            episodes: a.eval_episodes,
        },
    };
    let curve_path = a
        .curve
        .clone()
        .unwrap_or_else(|| default_curve_path(&a.out));
    let mut curve = Csv::create(&curve_path, driver::DISTILL_CURVE_HEADER)?;
    let (outcome, wall) = drive(&spec, &a.out, &mut |p, t| {
        let Stats::Distill(s) = p.stats else {
            return Ok(None);
        };
        curve.row(driver::distill_curve_row(s, t, p.validation))?;
        let [val_mean, val_fail] = driver::validation_fields(p.validation);
        Ok(Some(format!(
            "round {} β {:.2} fail {:.1}% | val {val_mean} fail {val_fail}",
            s.round,
            s.beta,
            100.0 * s.failure_rate,
        )))
    })
    .map_err(|e| match (e.downcast_ref::<RunError>(), &a.init) {
        (Some(RunError::DistillInit(d)), Some(p)) => {
            anyhow::Error::msg(d.clone()).context(format!("{}: cannot distil into it", p.display()))
        }
        _ => e,
    })?;
    let t = &outcome.trained;
    eprintln!(
        "distilled {} env steps ({} labelled samples, {} rounds) in {:.1} s ({:.0} steps/s); wrote {} and {}",
        t.env_steps,
        t.labelled,
        t.iterations,
        wall,
        t.env_steps as f64 / wall,
        a.out.display(),
        curve_path.display()
    );
    if let Some(e) = &outcome.evaluation {
        print_final_eval(&eval_scenario.name, e);
    }
    Ok(ExitCode::SUCCESS)
}

// ---------------------------------------------------------------------------
// GAIL, Reptile and Reptile + GAIL.

/// Options every imitation / meta-learning command shares.
#[derive(Args, Debug)]
pub struct RunArgs {
    /// Scenario: a shipped name or a path to a .toml file (the task
    /// distribution for the meta-learners).
    #[arg(long, default_value = "sitl/scenarios/default.toml")]
    pub scenario: String,
    /// Env steps to train for (whole iterations; at least one).
    #[arg(long)]
    pub steps: u64,
    /// Training seed (networks, sampling, tasks, episode seeds far from evaluation seeds).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output policy file.
    #[arg(long)]
    pub out: PathBuf,
    /// TOML file of hyper-parameters overriding the defaults (unknown keys are refused).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Continue from this policy file (its networks and normaliser; the discriminator restarts).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Learning-curve CSV (default: beside --out, .curve.csv).
    #[arg(long)]
    pub curve: Option<PathBuf>,
    /// Episodes of the curve's periodic deterministic evaluation (seeds 5000..; 0 = none).
    #[arg(long, default_value_t = 20)]
    pub curve_eval_episodes: usize,
    /// Env steps between the curve's evaluations.
    #[arg(long, default_value_t = 500_000)]
    pub curve_eval_every: u64,
    /// Episodes of the final deterministic evaluation stored in the file's provenance (seeds 1000..).
    #[arg(long, default_value_t = 200)]
    pub eval_episodes: usize,
    /// Env threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Checkpoint selection: every this many env steps (0 = off) evaluate the
    /// deterministic policy (θ for the meta-learners) on validation seeds and
    /// write the best checkpoint (fewest failures, then highest mean return)
    /// instead of the last one.
    #[arg(long, default_value_t = 0)]
    pub select_every: u64,
    /// First validation seed of checkpoint selection (keep it apart from the
    /// evaluation seeds 1000..).
    #[arg(long, default_value_t = seeds::VALIDATION_SEED)]
    pub select_seed: u64,
    /// Validation episodes per checkpoint.
    #[arg(long, default_value_t = 400)]
    pub select_episodes: usize,
}

/// Where GAIL's demonstrations come from.
#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Demonstration file (metafly-demos/1 or a reference file).
    #[arg(long, conflicts_with = "expert")]
    pub demos: Option<PathBuf>,
    /// Or: fly this expert to record the demonstrations: a policy file, or
    /// `auto` for the model-based AUTO controller on each episode's true dynamics.
    #[arg(long)]
    pub expert: Option<super::demos::ExpertArg>,
    /// Episodes the expert flies per task (2 ≈ 1000 pairs, Table 2).
    #[arg(long, default_value_t = 2)]
    pub demo_episodes: usize,
    /// Keep only the first N pairs of each task's demonstrations.
    #[arg(long)]
    pub demo_pairs: Option<usize>,
    /// Std of Gaussian noise added to the expert's flown actions (low-quality demos).
    #[arg(long, default_value_t = 0.0)]
    pub demo_noise: f64,
}

#[derive(Args, Debug)]
pub struct GailArgs {
    #[command(flatten)]
    pub run: RunArgs,
    #[command(flatten)]
    pub demo: DemoArgs,
}

/// Overrides of the Reptile keys most often changed (the rest: --config).
#[derive(Args, Debug)]
pub struct MetaArgs {
    /// Tasks per meta-iteration (N).
    #[arg(long)]
    pub tasks: Option<usize>,
    /// Inner iterations per task (K).
    #[arg(long)]
    pub inner: Option<usize>,
    /// Meta step β.
    #[arg(long)]
    pub meta_step: Option<f64>,
    /// How Φ is formed: mean (batched Reptile) or chain (Algorithm 2).
    #[arg(long, value_enum)]
    pub mode: Option<ModeArg>,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum ModeArg {
    Mean,
    Chain,
}

#[derive(Args, Debug)]
pub struct ReptileArgs {
    #[command(flatten)]
    pub run: RunArgs,
    #[command(flatten)]
    pub meta: MetaArgs,
}

#[derive(Args, Debug)]
pub struct ReptileGailArgs {
    #[command(flatten)]
    pub run: RunArgs,
    #[command(flatten)]
    pub meta: MetaArgs,
    #[command(flatten)]
    pub demo: DemoArgs,
    /// Tasks in the expert set (with --expert), each demonstrated --demo-episodes times.
    #[arg(long, default_value_t = 50)]
    pub demo_tasks: usize,
}

/// `base` with the keys of the TOML `text` replaced, tables merged key by
/// key; unknown keys are refused with their path.
pub fn overlay<T: serde::Serialize + serde::de::DeserializeOwned>(
    base: &T,
    text: &str,
) -> Result<T> {
    metafly::learn::overlay::overlay(base, text).map_err(anyhow::Error::msg)
}

fn read_overlay<T: serde::Serialize + serde::de::DeserializeOwned>(
    base: T,
    path: &Option<PathBuf>,
) -> Result<T> {
    match path {
        None => Ok(base),
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            overlay(&base, &text).with_context(|| format!("{}: invalid configuration", p.display()))
        }
    }
}

/// The `--init` file's networks; `what` continues them (a critic is needed).
fn load_init(path: &Option<PathBuf>, what: &str) -> Result<Option<Start>> {
    let Some(p) = path else { return Ok(None) };
    let f = PolicyFile::load(p)?;
    anyhow::ensure!(
        f.model().critic.is_some(),
        "{}: has no critic to continue {what} with",
        p.display()
    );
    Ok(Some(Start::of_file(&f)))
}

/// The history layout a learner trains with: the `--init` file's, which a
/// configuration may repeat but not contradict; else the configuration's
/// own (`asked`).
fn history_of_init(init: &Option<PathBuf>, asked: HistorySpec) -> Result<HistorySpec> {
    let Some(p) = init else {
        return Ok(asked);
    };
    let h = PolicyFile::load(p)?.history();
    anyhow::ensure!(
        (asked.len == 0 || asked.len == h.len)
            && (!asked.mean || h.mean)
            && (!asked.zoom || h.zoom),
        "{}: reads a history of {} steps in layout {} but the configuration asks for {} steps{}",
        p.display(),
        h.len,
        h.layout(),
        asked.len,
        if asked.zoom {
            " with the mean action and the magnified errors"
        } else if asked.mean {
            " with the mean action"
        } else {
            ""
        }
    );
    Ok(h)
}

fn load_demos(path: &std::path::Path, keep: Option<usize>) -> Result<metafly::learn::demos::Demos> {
    let mut d = metafly::learn::demos::read(path)?;
    if let Some(n) = keep {
        d.truncate(n);
    }
    Ok(d)
}

fn apply_meta_args(cfg: &mut metafly::learn::reptile::ReptileConfig, m: &MetaArgs) {
    use metafly::learn::reptile::ReptileMode;
    if let Some(n) = m.tasks {
        cfg.tasks = n;
    }
    if let Some(k) = m.inner {
        cfg.inner_iters = k;
    }
    if let Some(b) = m.meta_step {
        cfg.meta_step = b;
    }
    if let Some(mode) = m.mode {
        cfg.mode = match mode {
            ModeArg::Mean => ReptileMode::Mean,
            ModeArg::Chain => ReptileMode::Chain,
        };
    }
}

fn gail(a: GailArgs) -> Result<ExitCode> {
    use metafly::learn::gail::{ExpertData, GailConfig};
    use metafly::learn::meta::fly_demos_by;
    let scenario = scenario_arg(&a.run.scenario).context("loading the scenario")?;
    let mut cfg = read_overlay(
        driver::GailRunConfig {
            ppo: PpoConfig::fast(),
            gail: GailConfig::default(),
        },
        &a.run.config,
    )?;
    cfg.gail.validate()?;
    cfg.ppo
        .set_history_spec(history_of_init(&a.run.init, cfg.ppo.history_spec())?);
    let history = cfg.ppo.history_spec();
    let max_steps = scenario.params.mdp.max_steps;
    let expert = match (&a.demo.demos, &a.demo.expert) {
        (Some(p), _) => {
            let d = load_demos(p, a.demo.demo_pairs)?;
            ExpertData::with_history(&d.pairs, max_steps, history)
                .with_context(|| format!("{}: unusable demonstrations", p.display()))?
        }
        (None, Some(p)) => {
            let mut pol = p.load()?;
            let first = seeds::demo_base(a.run.seed);
            let (mut pairs, out) = fly_demos_by(
                &mut pol.demonstrator(),
                &scenario,
                first,
                a.demo.demo_episodes,
                a.demo.demo_noise,
                first,
            );
            if let Some(n) = a.demo.demo_pairs {
                pairs.truncate(n);
            }
            eprintln!(
                "expert {} flew {} episodes ({} pairs, mean return {:.0})",
                p,
                out.len(),
                pairs.len(),
                out.iter().map(|o| o.ret).sum::<f64>() / out.len().max(1) as f64
            );
            ExpertData::with_history(&pairs, max_steps, history)?
        }
        (None, None) => anyhow::bail!("give --demos FILE or --expert POLICY"),
    };
    let learner = Learner::Gail {
        ppo: cfg.ppo,
        gail: cfg.gail,
        scenario: scenario.clone(),
        expert,
    };
    run_learner(&a.run, learner, scenario)
}

fn reptile(a: ReptileArgs) -> Result<ExitCode> {
    use metafly::learn::meta::TaskDistribution;
    use metafly::learn::reptile::ReptileConfig;
    let scenario = scenario_arg(&a.run.scenario).context("loading the scenario")?;
    let mut cfg = read_overlay(ReptileConfig::reptile(), &a.run.config)?;
    apply_meta_args(&mut cfg, &a.meta);
    cfg.ppo
        .set_history_spec(history_of_init(&a.run.init, cfg.ppo.history_spec())?);
    cfg.validate()?;
    let dist = TaskDistribution::new(scenario.clone(), cfg.zone_fraction);
    run_learner(&a.run, Learner::Reptile { cfg, dist }, scenario)
}

fn reptile_gail(a: ReptileGailArgs) -> Result<ExitCode> {
    use metafly::learn::meta::{ExpertPool, TaskDistribution};
    use metafly::learn::reptile::ReptileConfig;
    let scenario = scenario_arg(&a.run.scenario).context("loading the scenario")?;
    let mut cfg = read_overlay(ReptileConfig::reptile_gail(), &a.run.config)?;
    apply_meta_args(&mut cfg, &a.meta);
    cfg.ppo
        .set_history_spec(history_of_init(&a.run.init, cfg.ppo.history_spec())?);
    cfg.validate()?;
    let history = cfg.ppo.history_spec();
    let pool = match (&a.demo.demos, &a.demo.expert) {
        (Some(p), _) => {
            let d = load_demos(p, a.demo.demo_pairs)?;
            ExpertPool::from_demos(&scenario, &d, history)
                .with_context(|| format!("{}: unusable demonstrations", p.display()))?
        }
        (None, Some(p)) => {
            anyhow::ensure!(a.demo_tasks > 0, "--demo-tasks must be positive");
            let mut pol = p.load()?;
            let dist = TaskDistribution::new(scenario.clone(), cfg.zone_fraction);
            let mut pool = ExpertPool::collect(
                &mut pol.demonstrator(),
                &dist,
                a.demo_tasks,
                a.demo.demo_episodes,
                a.demo.demo_noise,
                a.run.seed,
                history,
            )?;
            if let Some(n) = a.demo.demo_pairs {
                for t in &mut pool.tasks {
                    t.data.obs.truncate(n);
                    t.data.actions.truncate(n);
                    t.data.inputs.truncate(n * history.input_dim());
                }
            }
            eprintln!(
                "expert {} demonstrated {} tasks: {} episodes, {} pairs, mean return {:.0}",
                p,
                pool.tasks.len(),
                pool.trajectories(),
                pool.pairs(),
                pool.mean_return()
            );
            pool
        }
        (None, None) => anyhow::bail!("give --demos FILE or --expert POLICY"),
    };
    run_learner(&a.run, Learner::ReptileGail { cfg, pool }, scenario)
}

/// The driver behind gail, reptile and reptile-gail: curve, progress bar,
/// policy file with provenance and a final deterministic evaluation.
fn run_learner(a: &RunArgs, learner: Learner, scenario: Scenario) -> Result<ExitCode> {
    let spec = RunSpec {
        init: load_init(&a.init, "training")?,
        seed: a.seed,
        steps: a.steps,
        threads: a.threads,
        curve_eval: (a.curve_eval_episodes > 0).then(|| EvalSpec {
            scenario: scenario.clone(),
            first_seed: seeds::CURVE_EVAL_SEED,
            episodes: a.curve_eval_episodes,
            every_steps: a.curve_eval_every.max(1),
        }),
        select: (a.select_every > 0).then(|| Selection {
            scenario: scenario.clone(),
            first_seed: a.select_seed,
            episodes: a.select_episodes,
            when: SelectWhen::Multiples(a.select_every),
        }),
        final_eval: FinalEval {
            scenario: scenario.clone(),
            episodes: a.eval_episodes,
        },
        learner,
    };
    let curve_path = a
        .curve
        .clone()
        .unwrap_or_else(|| default_curve_path(&a.out));
    let mut curve = Csv::create(
        &curve_path,
        &format!("{},wall_time_s", CurvePoint::CSV_HEADER),
    )?;
    let mut last_eval = f64::NAN;
    let (outcome, wall) = drive(&spec, &a.out, &mut |p, t| {
        let mut row = p.point.csv_row();
        row.push(format!("{t:.3}"));
        curve.row(&row)?;
        if p.point.eval_return.is_finite() {
            last_eval = p.point.eval_return;
        }
        Ok(Some(format!(
            "train {:.0} fail {:.0}% | eval {:.0}",
            p.point.train_return,
            100.0 * p.point.train_failure,
            last_eval
        )))
    })?;
    let t = &outcome.trained;
    eprintln!(
        "{}: trained {} env steps ({} episodes) in {:.1} s ({:.0} steps/s); wrote {} and {}",
        spec.learner.name(),
        t.env_steps,
        t.episodes,
        wall,
        t.env_steps as f64 / wall,
        a.out.display(),
        curve_path.display()
    );
    if let Some(e) = &outcome.evaluation {
        print_final_eval(&scenario.name, e);
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlay_sets_optional_keys_and_refuses_unknown_ones() {
        let base = PpoConfig::fast();
        let c = overlay_config(&base, "log_std_final = -2.0\ngamma = 0.995\n").unwrap();
        assert_eq!(c.log_std_final, Some(-2.0));
        assert_eq!(c.gamma, 0.995);
        assert_eq!(c.n_envs, base.n_envs);
        let e = overlay_config(&base, "gama = 0.9\n").unwrap_err();
        assert!(format!("{e:#}").contains("gama"), "{e:#}");
    }
}
