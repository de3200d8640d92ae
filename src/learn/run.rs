//! The one training driver behind every `metafly train …` learner and the
//! experiments: a run of PPO, GAIL, Reptile, Reptile + GAIL or DAgger
//! distillation, with its learning curve, checkpoint selection on a
//! validation block, parallel evaluation and the final evaluation that goes
//! into the policy file's provenance.
//!
//! A run iterates its learner until the env-step budget is spent and hands
//! one [`Progress`] per iteration (a PPO/GAIL rollout+update, a
//! meta-iteration or a distillation round) to a callback. Its
//! [`CurvePoint`] has the mean env return of the training episodes that
//! finished in it (exploration noise, the inner loops' adapted policies for
//! the meta-learners) and, every `eval.every_steps` env steps, a
//! deterministic evaluation of the *current* policy (θ before any
//! adaptation for the meta-learners) on a fixed set of episodes, which is
//! what makes the learners comparable.
//!
//! Seeds come from [`crate::learn::seeds`]: training episodes from
//! [`seeds::training_stream_base`], the final evaluation from
//! [`seeds::EVALUATION_SEED`], and user-given validation blocks are checked
//! against the evaluation block by [`RunSpec::validate`].
//!
//! Wall time is not measured here (the library takes no clock); callers
//! that print it time the callback ([`Progress::last`] marks the end of
//! training, before the final evaluation) and stamp it into the file.

use serde::Serialize;

use crate::learn::distill::{DistillConfig, DistillError, Distiller, RoundStats};
use crate::learn::eval::{evaluate, EpisodeOutcome, EvalSummary};
use crate::learn::gail::{Discriminator, ExpertData, Gail, GailConfig, GailError, GailIterStats};
use crate::learn::meta::{ExpertPool, TaskDistribution};
use crate::learn::ppo::{IterStats, Ppo, PpoConfig};
use crate::learn::reptile::{Inner, MetaIterStats, MetaLearner, ReptileConfig, ReptileError};
use crate::learn::seeds;
use crate::nn::ActorCritic;
use crate::policy::file::{PolicyFileError, Provenance};
use crate::policy::history::HistorySpec;
use crate::policy::normaliser::Normaliser;
use crate::policy::{MlpPolicy, PolicyFile};
use crate::sim::scenario::Scenario;
use crate::sim::vec_env::{EpisodeEnd, EpisodeStats, VecEnv};

/// What to train.
#[derive(Clone, Debug)]
pub enum Learner {
    /// PPO on the env reward of `scenario` (and of a curriculum).
    Ppo {
        /// Hyper-parameters.
        cfg: PpoConfig,
        /// Training scenario.
        scenario: Scenario,
        /// More training scenarios: iterations cycle through `scenario`
        /// and these in order, each with its own envs and episode seeds.
        mix: Vec<Scenario>,
    },
    /// GAIL on `expert` in `scenario` (the env reward is only reported).
    Gail {
        /// The generator's PPO (its reward scale is replaced by GAIL's).
        ppo: PpoConfig,
        /// Discriminator and reward.
        gail: GailConfig,
        /// Training scenario.
        scenario: Scenario,
        /// Demonstrations.
        expert: ExpertData,
    },
    /// Reptile with PPO inner loops over tasks of `dist`.
    Reptile {
        /// Hyper-parameters.
        cfg: ReptileConfig,
        /// Task distribution.
        dist: TaskDistribution,
    },
    /// Reptile + GAIL over the tasks of `pool`.
    ReptileGail {
        /// Hyper-parameters.
        cfg: ReptileConfig,
        /// The expert set.
        pool: ExpertPool,
    },
    /// Behaviour cloning + DAgger of the AUTO controller into an MLP.
    Distill {
        /// Hyper-parameters.
        cfg: DistillConfig,
        /// Training scenario.
        scenario: Scenario,
        /// More scenarios every round also collects from, each with its own
        /// envs, episode seeds and teachers on its true dynamics.
        mix: Vec<Scenario>,
    },
}

impl Learner {
    /// Short name for files and tables.
    pub fn name(&self) -> &'static str {
        match self {
            Learner::Ppo { .. } => "ppo",
            Learner::Gail { .. } => "gail",
            Learner::Reptile { .. } => "reptile",
            Learner::ReptileGail { .. } => "reptile-gail",
            Learner::Distill { .. } => "distill",
        }
    }

    fn model(&self) -> ActorCritic {
        match self {
            Learner::Ppo { cfg, .. } => cfg.model(),
            Learner::Gail { ppo, .. } => ppo.model(),
            Learner::Reptile { cfg, .. } | Learner::ReptileGail { cfg, .. } => cfg.ppo.model(),
            Learner::Distill { cfg, .. } => cfg.model(),
        }
    }
}

/// The history layout a model's inputs follow (the actor's input count
/// fixes it, [`HistorySpec::of_input_dim`]).
pub fn model_history(model: &ActorCritic) -> HistorySpec {
    HistorySpec::of_input_dim(model.actor.inputs()).expect("a model over a history layout")
}

/// A starting policy (`--init`).
#[derive(Clone, Debug)]
pub struct Start {
    /// Architecture (must match the learner's, except for PPO and the
    /// distillation, which continue the networks they are given).
    pub model: ActorCritic,
    /// Parameters `[actor | log_std | critic]`.
    pub params: Vec<f32>,
    /// Its frozen normaliser.
    pub normaliser: Normaliser,
}

impl Start {
    /// The networks and normaliser of a policy file.
    pub fn of_file(f: &PolicyFile) -> Start {
        Start {
            model: f.model().clone(),
            params: f.params().to_vec(),
            normaliser: f.normaliser().clone(),
        }
    }
}

/// The periodic deterministic evaluation of the current policy.
#[derive(Clone, Debug)]
pub struct EvalSpec {
    /// Scenario of the evaluation episodes.
    pub scenario: Scenario,
    /// First seed.
    pub first_seed: u64,
    /// Episodes.
    pub episodes: usize,
    /// Evaluate whenever the run crosses a multiple of this many env steps
    /// (and at the start and the end).
    pub every_steps: u64,
}

/// When a run scores a checkpoint. The three schedules are those the
/// trainers have always used (kept, since changing one would change which
/// checkpoint a recipe writes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SelectWhen {
    /// Whenever the run crosses a multiple of this many env steps, and at
    /// the end (`train gail|reptile|reptile-gail`).
    Multiples(u64),
    /// At least `every` env steps after the previous checkpoint, the first
    /// at `max(every, after)` steps, and at the end (`train ppo`).
    Spaced {
        /// Env steps between checkpoints.
        every: u64,
        /// No checkpoint before this many env steps (except the last).
        after: u64,
    },
    /// Every `every`-th iteration after the `after`-th, and the last one
    /// if it is after the `after`-th (`train distill`, in rounds).
    Iterations {
        /// Iterations between checkpoints.
        every: usize,
        /// Only iterations after this one.
        after: usize,
    },
}

/// Checkpoint selection: each scored checkpoint is evaluated
/// deterministically on the validation episodes, and the best (fewest
/// failures, then highest mean return) is kept.
#[derive(Clone, Debug)]
pub struct Selection {
    /// Scenario of the validation episodes.
    pub scenario: Scenario,
    /// First validation seed (apart from [`seeds::EVALUATION`]).
    pub first_seed: u64,
    /// Validation episodes per checkpoint.
    pub episodes: usize,
    /// When checkpoints are scored.
    pub when: SelectWhen,
}

/// The deterministic evaluation on the reporting seeds
/// [`seeds::EVALUATION_SEED`].. stored in the written file's provenance.
#[derive(Clone, Debug)]
pub struct FinalEval {
    /// Scenario of the evaluation episodes.
    pub scenario: Scenario,
    /// Episodes (0 = none).
    pub episodes: usize,
}

/// A validated description of one training run.
#[derive(Clone, Debug)]
pub struct RunSpec {
    /// What to train.
    pub learner: Learner,
    /// Where to start (fresh networks seeded by `seed` if none).
    pub init: Option<Start>,
    /// Training seed.
    pub seed: u64,
    /// Env steps (whole iterations, at least one).
    pub steps: u64,
    /// Threads (env stepping, evaluation).
    pub threads: usize,
    /// The curve's periodic evaluation.
    pub curve_eval: Option<EvalSpec>,
    /// Checkpoint selection (none: the last parameters are the result).
    pub select: Option<Selection>,
    /// The final evaluation.
    pub final_eval: FinalEval,
}

impl RunSpec {
    /// Checks the budget, the threads and that the validation block keeps
    /// off the evaluation seeds.
    pub fn validate(&self) -> Result<(), RunError> {
        let bad = |s: &str| Err(RunError::Spec(s.into()));
        if self.steps == 0 {
            return bad("--steps must be positive");
        }
        if self.threads == 0 {
            return bad("--threads must be positive");
        }
        if let Some(s) = &self.select {
            if s.episodes == 0 {
                return bad("--select-episodes must be positive with --select-every");
            }
            seeds::check_apart_from_evaluation("--select-seed", s.first_seed, s.episodes)
                .map_err(|e| RunError::Spec(e.to_string()))?;
        }
        Ok(())
    }
}

/// One iteration's figures.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct CurvePoint {
    /// Iterations (PPO/GAIL), meta-iterations or rounds done.
    pub iteration: usize,
    /// Env steps so far.
    pub env_steps: u64,
    /// Training episodes started so far: finished ones plus those still
    /// running (every `VecEnv` of `n_envs` envs has `n_envs` running; the
    /// meta-learners' inner loops leave `n_envs` unfinished per task, which
    /// were flown all the same).
    pub episodes: u64,
    /// Mean env return of the training episodes finished in this iteration (NaN if none).
    pub train_return: f64,
    /// Their failure fraction.
    pub train_failure: f64,
    /// Deterministic evaluation of the current policy (NaN when not evaluated here).
    pub eval_return: f64,
    /// Its failure fraction.
    pub eval_failure: f64,
    /// Mean `D` on policy pairs (GAIL learners; NaN otherwise).
    pub d_policy: f64,
    /// Mean `D` on expert pairs (GAIL learners; NaN otherwise).
    pub d_expert: f64,
    /// Mean unscaled GAIL reward per step (NaN otherwise).
    pub gail_reward: f64,
}

impl CurvePoint {
    /// The CSV header matching [`CurvePoint::csv_row`].
    pub const CSV_HEADER: &'static str = "iteration,env_steps,episodes,train_return,train_failure,eval_return,eval_failure,d_policy,d_expert,gail_reward";

    /// The point as CSV fields.
    pub fn csv_row(&self) -> Vec<String> {
        vec![
            self.iteration.to_string(),
            self.env_steps.to_string(),
            self.episodes.to_string(),
            format!("{:.3}", self.train_return),
            format!("{:.4}", self.train_failure),
            format!("{:.3}", self.eval_return),
            format!("{:.4}", self.eval_failure),
            format!("{:.4}", self.d_policy),
            format!("{:.4}", self.d_expert),
            format!("{:.4}", self.gail_reward),
        ]
    }
}

/// The learner's own figures of an iteration, for trainers whose curves
/// have more columns than [`CurvePoint`].
#[derive(Clone, Copy, Debug)]
pub enum Stats<'a> {
    /// The point before the first iteration.
    Start,
    /// A PPO iteration.
    Ppo(&'a IterStats),
    /// A GAIL iteration.
    Gail(&'a GailIterStats),
    /// A meta-iteration.
    Meta(&'a MetaIterStats),
    /// A distillation round.
    Distill(&'a RoundStats),
}

/// What the callback hears once per iteration (and once at the start).
#[derive(Clone, Copy, Debug)]
pub struct Progress<'a> {
    /// The curve's point.
    pub point: &'a CurvePoint,
    /// The learner's figures.
    pub stats: Stats<'a>,
    /// The checkpoint's validation figures, when one was scored here.
    pub validation: Option<&'a EvalSummary>,
    /// The last iteration of training (the final evaluation follows).
    pub last: bool,
}

/// The columns of `train ppo`'s curve ([`ppo_curve_row`]).
pub const PPO_CURVE_HEADER: &str =
    "env_steps,episodes,mean_return,mean_length,failure_rate,wall_time_s,\
     std0,std1,approx_kl,clip_fraction,value_loss,grad_norm,learning_rate,\
     val_mean_return,val_failure_rate";

/// The columns of `train distill`'s curve ([`distill_curve_row`]).
pub const DISTILL_CURVE_HEADER: &str =
    "env_steps,episodes,mean_return,mean_length,failure_rate,wall_time_s,\
     round,beta,dataset,recovery_fraction,disagreement,bc_loss,value_loss,learning_rate,\
     val_mean_return,val_failure_rate";

/// A checkpoint's validation figures as curve fields (empty when none
/// was scored at this point).
pub fn validation_fields(v: Option<&EvalSummary>) -> [String; 2] {
    v.map_or([String::new(), String::new()], |v| {
        [
            format!("{:.3}", v.mean_return),
            format!("{:.4}", v.failure_rate),
        ]
    })
}

/// A PPO iteration as a row of [`PPO_CURVE_HEADER`], `wall` seconds in.
pub fn ppo_curve_row(s: &IterStats, wall: f64, v: Option<&EvalSummary>) -> Vec<String> {
    let [val_mean, val_fail] = validation_fields(v);
    vec![
        s.env_steps.to_string(),
        s.episodes.to_string(),
        format!("{:.3}", s.mean_return),
        format!("{:.2}", s.mean_length),
        format!("{:.4}", s.failure_rate),
        format!("{wall:.3}"),
        format!("{:.4}", s.std[0]),
        format!("{:.4}", s.std[1]),
        format!("{:.5}", s.approx_kl),
        format!("{:.4}", s.clip_fraction),
        format!("{:.4}", s.value_loss),
        format!("{:.4}", s.grad_norm),
        format!("{:.3e}", s.learning_rate),
        val_mean,
        val_fail,
    ]
}

/// A distillation round as a row of [`DISTILL_CURVE_HEADER`], `wall`
/// seconds in.
pub fn distill_curve_row(s: &RoundStats, wall: f64, v: Option<&EvalSummary>) -> Vec<String> {
    let [val_mean, val_fail] = validation_fields(v);
    vec![
        s.env_steps.to_string(),
        s.episodes.to_string(),
        format!("{:.3}", s.mean_return),
        format!("{:.2}", s.mean_length),
        format!("{:.4}", s.failure_rate),
        format!("{wall:.3}"),
        s.round.to_string(),
        format!("{:.4}", s.beta),
        s.dataset.to_string(),
        format!("{:.4}", s.recovery_fraction),
        format!("{:.4}", s.disagreement),
        format!("{:.5}", s.bc_loss),
        format!("{:.5}", s.value_loss),
        format!("{:.3e}", s.learning_rate),
        val_mean,
        val_fail,
    ]
}

/// GAIL's two configuration tables (`train gail --config`): the
/// generator's PPO and the discriminator's.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GailRunConfig {
    /// The generator's PPO.
    pub ppo: PpoConfig,
    /// The discriminator and reward.
    pub gail: GailConfig,
}

/// A finished run.
#[derive(Clone, Debug)]
pub struct Trained {
    /// Architecture.
    pub model: ActorCritic,
    /// Final parameters (θ for the meta-learners).
    pub params: Vec<f32>,
    /// Final normaliser.
    pub normaliser: Normaliser,
    /// Env steps spent.
    pub env_steps: u64,
    /// Training episodes started (see [`CurvePoint::episodes`]).
    pub episodes: u64,
    /// Iterations, meta-iterations or rounds done.
    pub iterations: usize,
    /// Labelled samples of the distillation's data set (0 for the others).
    pub labelled: usize,
    /// Every point handed to the callback.
    pub curve: Vec<CurvePoint>,
    /// The final meta-discriminator (Reptile + GAIL) or discriminator (GAIL).
    pub disc: Option<Vec<f32>>,
    /// The checkpoint chosen on validation episodes, with selection on.
    pub selected: Option<Checkpoint>,
}

/// A checkpoint of a run, scored on validation episodes.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    /// Env steps when it was taken.
    pub env_steps: u64,
    /// Its parameters (θ for the meta-learners).
    pub params: Vec<f32>,
    /// Its normaliser.
    pub normaliser: Normaliser,
    /// Its validation figures.
    pub validation: EvalSummary,
}

impl Checkpoint {
    /// Ordering of checkpoints: fewer failures first, then higher mean return.
    fn better_than(&self, other: &Checkpoint) -> bool {
        let (a, b) = (&self.validation, &other.validation);
        a.failure_rate < b.failure_rate
            || (a.failure_rate == b.failure_rate && a.mean_return > b.mean_return)
    }
}

impl Trained {
    /// The deterministic flight policy of the result.
    pub fn policy(&self) -> MlpPolicy {
        MlpPolicy::new(
            &self.model.actor,
            &self.params[self.model.actor_range()],
            self.normaliser.clone(),
        )
    }
}

/// A run's result: the trained learner and the file to write.
#[derive(Clone, Debug)]
pub struct Outcome {
    /// The run.
    pub trained: Trained,
    /// The chosen checkpoint (or the last parameters) with its provenance:
    /// seed, the run's env steps, the final evaluation (and the chosen
    /// checkpoint's steps when selection chose an earlier one). The caller
    /// stamps the command line, code revision and wall time.
    pub file: PolicyFile,
    /// The final evaluation, if any episodes were asked for.
    pub evaluation: Option<EvalSummary>,
}

/// Why a run could not start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RunError {
    /// A run description out of range.
    #[error("{0}")]
    Spec(String),
    /// Bad PPO configuration.
    #[error("invalid PPO configuration: {0}")]
    Ppo(String),
    /// GAIL refused its inputs.
    #[error(transparent)]
    Gail(#[from] GailError),
    /// Reptile refused its inputs.
    #[error(transparent)]
    Reptile(#[from] ReptileError),
    /// The distillation refused its inputs.
    #[error("{0}")]
    Distill(String),
    /// The distillation refused the starting policy.
    #[error("cannot distil into the --init policy: {0}")]
    DistillInit(String),
    /// A starting policy of another architecture.
    #[error("--init policy does not match the learner's architecture ({0})")]
    InitMismatch(String),
    /// The result does not make a policy file.
    #[error("cannot make a policy file of the result: {0}")]
    File(String),
}

impl From<DistillError> for RunError {
    fn from(e: DistillError) -> Self {
        RunError::Distill(e.to_string())
    }
}

impl From<PolicyFileError> for RunError {
    fn from(e: PolicyFileError) -> Self {
        RunError::File(e.to_string())
    }
}

/// [`evaluate`] of the policies `make` builds, split over `threads` scoped
/// threads (episode seeds and results are those of the sequential call).
pub fn evaluate_parallel(
    make: &(dyn Fn() -> MlpPolicy + Sync),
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
                let mut p = make();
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

/// [`evaluate_parallel`] of a policy file's deterministic policy.
pub fn evaluate_file(
    file: &PolicyFile,
    scenario: &Scenario,
    seed: u64,
    episodes: usize,
    threads: usize,
) -> EvalSummary {
    evaluate_parallel(&|| file.policy(), scenario, seed, episodes, threads)
}

/// The end of every trainer: `file` (whose provenance holds the env steps
/// it was taken at) gets the final deterministic evaluation on the
/// reporting seeds into a fresh provenance of `seed` and `run_steps`, with
/// the file's own steps as `selected_at_env_steps` when they differ.
pub fn finish(
    mut file: PolicyFile,
    seed: u64,
    run_steps: u64,
    eval: &FinalEval,
    threads: usize,
) -> (PolicyFile, Option<EvalSummary>) {
    let steps_at = file.provenance.env_steps;
    let summary = (eval.episodes > 0).then(|| {
        evaluate_file(
            &file,
            &eval.scenario,
            seeds::EVALUATION_SEED,
            eval.episodes,
            threads,
        )
    });
    file.provenance = Provenance {
        command_line: Vec::new(),
        seed,
        code_revision: String::new(),
        env_steps: run_steps,
        wall_time_s: 0.0,
        evaluation: summary.as_ref().map(|e| match serde_json::to_value(e) {
            Ok(serde_json::Value::Object(m)) => m,
            _ => serde_json::Map::new(),
        }),
    };
    if steps_at != run_steps {
        if let Some(e) = file.provenance.evaluation.as_mut() {
            e.insert("selected_at_env_steps".into(), steps_at.into());
        }
    }
    (file, summary)
}

/// A policy file of `params` taken at `env_steps` (its provenance holds
/// only the seed and those steps until [`finish`]).
pub fn policy_file(
    model: &ActorCritic,
    params: &[f32],
    normaliser: &Normaliser,
    seed: u64,
    env_steps: u64,
) -> Result<PolicyFile, PolicyFileError> {
    PolicyFile::with_history(
        model.clone(),
        params.to_vec(),
        normaliser.clone(),
        model_history(model),
        Provenance {
            command_line: Vec::new(),
            seed,
            code_revision: String::new(),
            env_steps,
            wall_time_s: 0.0,
            evaluation: None,
        },
    )
}

fn policy_of(model: &ActorCritic, params: &[f32], norm: &Normaliser) -> MlpPolicy {
    MlpPolicy::with_history(
        &model.actor,
        &params[model.actor_range()],
        norm.clone(),
        model_history(model),
    )
}

fn episode_figures(f: &[EpisodeStats]) -> (f64, f64) {
    if f.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = f.len() as f64;
    (
        f.iter().map(|e| e.ret).sum::<f64>() / n,
        f.iter()
            .filter(|e| !matches!(e.end, EpisodeEnd::TimeLimit))
            .count() as f64
            / n,
    )
}

/// Evaluation bookkeeping and the callback: evaluates at 0, at every
/// crossing of a multiple of `every_steps`, and at the end; scores
/// checkpoints on [`SelectWhen`]'s schedule.
struct Sink<'a, 'b> {
    spec: Option<&'a EvalSpec>,
    next: u64,
    on_progress: &'b mut dyn FnMut(&Progress),
    curve: Vec<CurvePoint>,
    select: Option<&'a Selection>,
    next_select: u64,
    best: Option<Checkpoint>,
    threads: usize,
}

impl<'a, 'b> Sink<'a, 'b> {
    fn new(
        spec: Option<&'a EvalSpec>,
        select: Option<&'a Selection>,
        threads: usize,
        on_progress: &'b mut dyn FnMut(&Progress),
    ) -> Self {
        let next_select = match select.map(|s| s.when) {
            Some(SelectWhen::Multiples(every)) => every.max(1),
            Some(SelectWhen::Spaced { every, after }) => every.max(after),
            _ => 0,
        };
        Sink {
            spec,
            next: 0,
            on_progress,
            curve: Vec::new(),
            select,
            next_select,
            best: None,
            threads,
        }
    }

    fn eval_due(&mut self, steps: u64, last: bool) -> Option<&'a EvalSpec> {
        let s = self.spec?;
        if steps >= self.next || last {
            let every = s.every_steps.max(1);
            self.next = (steps / every + 1) * every;
            Some(s)
        } else {
            None
        }
    }

    fn select_due(&mut self, p: &CurvePoint, last: bool) -> bool {
        let Some(v) = self.select else { return false };
        match v.when {
            SelectWhen::Multiples(every) => {
                let due = p.env_steps > 0 && (p.env_steps >= self.next_select || last);
                if due {
                    let every = every.max(1);
                    self.next_select = (p.env_steps / every + 1) * every;
                }
                due
            }
            SelectWhen::Spaced { every, .. } => {
                let due = p.env_steps >= self.next_select || last;
                if due {
                    self.next_select = p.env_steps + every;
                }
                due
            }
            SelectWhen::Iterations { every, after } => {
                p.iteration > after && (p.iteration.is_multiple_of(every.max(1)) || last)
            }
        }
    }

    /// Emits `p`, with an evaluation of (`model`, `params`, `norm`) if due.
    #[allow(clippy::too_many_arguments)]
    fn emit(
        &mut self,
        mut p: CurvePoint,
        stats: Stats<'_>,
        model: &ActorCritic,
        params: &[f32],
        norm: &Normaliser,
        last: bool,
    ) {
        p.eval_return = f64::NAN;
        p.eval_failure = f64::NAN;
        let make = || policy_of(model, params, norm);
        if let Some(e) = self.eval_due(p.env_steps, last) {
            let r = evaluate_parallel(&make, &e.scenario, e.first_seed, e.episodes, self.threads);
            p.eval_return = r.mean_return;
            p.eval_failure = r.failure_rate;
        }
        let mut validation = None;
        if self.select_due(&p, last) {
            let v = self.select.expect("selection is on");
            let c = Checkpoint {
                env_steps: p.env_steps,
                params: params.to_vec(),
                normaliser: norm.clone(),
                validation: evaluate_parallel(
                    &make,
                    &v.scenario,
                    v.first_seed,
                    v.episodes,
                    self.threads,
                ),
            };
            validation = Some(c.validation.clone());
            if self.best.as_ref().is_none_or(|b| c.better_than(b)) {
                self.best = Some(c);
            }
        }
        (self.on_progress)(&Progress {
            point: &p,
            stats,
            validation: validation.as_ref(),
            last,
        });
        self.curve.push(p);
    }
}

fn start_point() -> CurvePoint {
    CurvePoint {
        train_return: f64::NAN,
        train_failure: f64::NAN,
        d_policy: f64::NAN,
        d_expert: f64::NAN,
        gail_reward: f64::NAN,
        ..CurvePoint::default()
    }
}

/// Trains `learner` for `steps` env steps (whole iterations, at least one)
/// from `init` (or fresh networks seeded by `seed`), handing every point to
/// `on_point`; the first point (0 steps) only evaluates the start. Env
/// threads: `threads`. No selection, no final evaluation: the experiments'
/// entry to [`train_selecting`].
pub fn train(
    learner: &Learner,
    init: Option<Start>,
    seed: u64,
    steps: u64,
    threads: usize,
    eval: Option<&EvalSpec>,
    on_point: &mut dyn FnMut(&CurvePoint),
) -> Result<Trained, RunError> {
    train_selecting(learner, init, seed, steps, threads, eval, None, &mut |p| {
        on_point(p.point)
    })
}

/// [`train`], also scoring checkpoints on the validation episodes of
/// `select` (on its schedule) and returning the best in
/// [`Trained::selected`] (fewest failures, then highest mean return); the
/// callback hears every [`Progress`]. Keep `select`'s seeds apart from the
/// reporting set [`seeds::EVALUATION`] ([`RunSpec::validate`] checks).
#[allow(clippy::too_many_arguments)]
pub fn train_selecting(
    learner: &Learner,
    init: Option<Start>,
    seed: u64,
    steps: u64,
    threads: usize,
    eval: Option<&EvalSpec>,
    select: Option<&Selection>,
    on_progress: &mut dyn FnMut(&Progress),
) -> Result<Trained, RunError> {
    // PPO and the distillation continue whatever networks they are given
    // (as `train ppo|distill --init` always did); the others must match.
    let model = learner.model();
    if let (Some(s), Learner::Gail { .. } | Learner::Reptile { .. } | Learner::ReptileGail { .. }) =
        (&init, learner)
    {
        if s.model != model {
            return Err(RunError::InitMismatch(format!(
                "actor {:?} vs {:?}",
                s.model.actor.sizes(),
                model.actor.sizes()
            )));
        }
    }
    let threads = threads.max(1);
    let mut sink = Sink::new(eval, select, threads, on_progress);
    match learner {
        Learner::Ppo { cfg, scenario, mix } => {
            let scenarios: Vec<&Scenario> = std::iter::once(scenario).chain(mix).collect();
            run_ppo(cfg, &scenarios, None, init, seed, steps, threads, &mut sink)
        }
        Learner::Gail {
            ppo,
            gail,
            scenario,
            expert,
        } => run_ppo(
            ppo,
            &[scenario],
            Some((gail, expert)),
            init,
            seed,
            steps,
            threads,
            &mut sink,
        ),
        Learner::Reptile { cfg, dist } => {
            run_meta(cfg, Inner::Ppo(dist), init, seed, steps, threads, &mut sink)
        }
        Learner::ReptileGail { cfg, pool } => run_meta(
            cfg,
            Inner::Gail(pool),
            init,
            seed,
            steps,
            threads,
            &mut sink,
        ),
        Learner::Distill { cfg, scenario, mix } => {
            let scenarios: Vec<&Scenario> = std::iter::once(scenario).chain(mix).collect();
            run_distill(cfg, &scenarios, init, seed, steps, &mut sink)
        }
    }
}

/// Runs `spec` (validated first) to its [`Outcome`]: training with its
/// curve, evaluations and checkpoint selection, then the chosen
/// checkpoint's file with the final evaluation in its provenance.
pub fn run(spec: &RunSpec, on_progress: &mut dyn FnMut(&Progress)) -> Result<Outcome, RunError> {
    spec.validate()?;
    let trained = train_selecting(
        &spec.learner,
        spec.init.clone(),
        spec.seed,
        spec.steps,
        spec.threads,
        spec.curve_eval.as_ref(),
        spec.select.as_ref(),
        on_progress,
    )?;
    let (params, normaliser, steps_at) = match &trained.selected {
        Some(c) => (&c.params, &c.normaliser, c.env_steps),
        None => (&trained.params, &trained.normaliser, trained.env_steps),
    };
    let file = policy_file(&trained.model, params, normaliser, spec.seed, steps_at)?;
    let (file, evaluation) = finish(
        file,
        spec.seed,
        trained.env_steps,
        &spec.final_eval,
        spec.threads,
    );
    Ok(Outcome {
        trained,
        file,
        evaluation,
    })
}

/// The training streams of a run: one `VecEnv` per scenario, each with its
/// own block of episode seeds.
fn streams(
    scenarios: &[&Scenario],
    n_envs: usize,
    seed: u64,
    threads: usize,
) -> Result<Vec<VecEnv>, RunError> {
    if scenarios.len() > seeds::MAX_STREAMS {
        return Err(RunError::Spec(format!(
            "at most {} --mix scenarios",
            seeds::MAX_STREAMS - 1
        )));
    }
    Ok(scenarios
        .iter()
        .enumerate()
        .map(|(k, s)| {
            VecEnv::new(
                (*s).clone(),
                n_envs,
                seeds::training_stream_base(seed, k),
                threads,
            )
        })
        .collect())
}

enum Flat {
    Ppo(Box<Ppo>),
    Gail(Box<Gail>),
}

impl Flat {
    fn ppo(&self) -> &Ppo {
        match self {
            Flat::Ppo(p) => p,
            Flat::Gail(g) => &g.ppo,
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn run_ppo(
    cfg: &PpoConfig,
    scenarios: &[&Scenario],
    gail: Option<(&GailConfig, &ExpertData)>,
    init: Option<Start>,
    seed: u64,
    steps: u64,
    threads: usize,
    sink: &mut Sink<'_, '_>,
) -> Result<Trained, RunError> {
    let mut cfg = cfg.clone();
    cfg.threads = threads;
    cfg.validate().map_err(RunError::Ppo)?;
    let ppo = match init {
        None => Ppo::new(cfg.clone(), seed, steps),
        Some(s) => Ppo::from_parts(cfg.clone(), s.model, s.params, s.normaliser, seed, steps),
    };
    let mut learner = match gail {
        None => Flat::Ppo(Box::new(ppo)),
        Some((g, _)) if g.dagger => {
            return Err(RunError::Gail(GailError::Config(
                "dagger relabelling needs one task's fixed dynamics and a frozen normaliser: \
                 it runs in Reptile + GAIL's inner loops, not in GAIL alone"
                    .into(),
            )));
        }
        Some((g, e)) => {
            let disc = Discriminator::new(g, e.normaliser(), seed)?;
            Flat::Gail(Box::new(Gail::new(ppo, disc, e.clone(), g.clone(), seed)?))
        }
    };
    {
        let p = learner.ppo();
        sink.emit(
            start_point(),
            Stats::Start,
            &p.model,
            &p.params,
            &p.normaliser,
            false,
        );
    }
    let mut venvs = streams(scenarios, cfg.n_envs, seed, threads)?;
    loop {
        let (s, g) = match &mut learner {
            Flat::Ppo(p) => {
                let k = p.iteration % venvs.len();
                p.use_stream(k);
                (p.iterate(&mut venvs[k]), None)
            }
            Flat::Gail(g) => {
                let s = g.iterate(&mut venvs[0]);
                (s.ppo.clone(), Some(s))
            }
        };
        let p = learner.ppo();
        let (train_return, train_failure) = episode_figures(p.finished());
        let last = p.env_steps >= steps;
        let (d_policy, d_expert, gail_reward) =
            g.as_ref().map_or((f64::NAN, f64::NAN, f64::NAN), |g| {
                (g.d_policy, g.d_expert, g.mean_reward)
            });
        let stats = match &g {
            Some(g) => Stats::Gail(g),
            None => Stats::Ppo(&s),
        };
        sink.emit(
            CurvePoint {
                iteration: s.iteration,
                env_steps: s.env_steps,
                episodes: s.episodes + cfg.n_envs as u64,
                train_return,
                train_failure,
                d_policy,
                d_expert,
                gail_reward,
                ..CurvePoint::default()
            },
            stats,
            &p.model,
            &p.params,
            &p.normaliser,
            last,
        );
        if last {
            break;
        }
    }
    drop(venvs);
    let (disc, p) = match learner {
        Flat::Ppo(p) => (None, *p),
        Flat::Gail(g) => {
            let g = *g;
            (Some(g.disc.params), g.ppo)
        }
    };
    Ok(Trained {
        model: p.model,
        params: p.params,
        normaliser: p.normaliser,
        env_steps: p.env_steps,
        episodes: p.episodes + cfg.n_envs as u64,
        iterations: p.iteration,
        labelled: 0,
        curve: std::mem::take(&mut sink.curve),
        disc,
        selected: sink.best.take(),
    })
}

fn run_meta(
    cfg: &ReptileConfig,
    inner: Inner<'_>,
    init: Option<Start>,
    seed: u64,
    steps: u64,
    threads: usize,
    sink: &mut Sink<'_, '_>,
) -> Result<Trained, RunError> {
    let mut meta = match init {
        None => MetaLearner::new(cfg.clone(), seed, steps, threads)?,
        Some(s) => MetaLearner::from_parts(
            cfg.clone(),
            s.model,
            s.params,
            s.normaliser,
            seed,
            steps,
            threads,
        )?,
    };
    sink.emit(
        start_point(),
        Stats::Start,
        &meta.model,
        &meta.theta,
        &meta.normaliser,
        false,
    );
    let iterations = loop {
        let s = meta.meta_iteration(inner)?;
        let last = meta.env_steps >= steps;
        sink.emit(
            CurvePoint {
                iteration: s.iteration,
                env_steps: s.env_steps,
                episodes: s.episodes + meta.tasks_done * cfg.ppo.n_envs as u64,
                train_return: s.mean_return,
                train_failure: s.failure_rate,
                d_policy: s.d_policy,
                d_expert: s.d_expert,
                gail_reward: s.gail_reward,
                ..CurvePoint::default()
            },
            Stats::Meta(&s),
            &meta.model,
            &meta.theta,
            &meta.normaliser,
            last,
        );
        if last {
            break s.iteration;
        }
    };
    Ok(Trained {
        model: meta.model,
        params: meta.theta,
        normaliser: meta.normaliser,
        env_steps: meta.env_steps,
        episodes: meta.episodes + meta.tasks_done * cfg.ppo.n_envs as u64,
        iterations,
        labelled: 0,
        curve: std::mem::take(&mut sink.curve),
        disc: meta.disc_theta,
        selected: sink.best.take(),
    })
}

fn run_distill(
    cfg: &DistillConfig,
    scenarios: &[&Scenario],
    init: Option<Start>,
    seed: u64,
    steps: u64,
    sink: &mut Sink<'_, '_>,
) -> Result<Trained, RunError> {
    let mut d = match init {
        None => Distiller::new(cfg.clone(), seed, steps)?,
        Some(s) => Distiller::from_parts(cfg.clone(), s.model, s.params, s.normaliser, seed, steps)
            .map_err(|e| RunError::DistillInit(e.to_string()))?,
    };
    // Physics is cheap next to labelling: one env thread per stream, the
    // rest of the cores label on the rayon pool.
    let mut venvs = streams(scenarios, cfg.n_envs, seed, 1)?;
    for v in &venvs {
        d.attach(v);
    }
    sink.emit(
        start_point(),
        Stats::Start,
        &d.model,
        &d.params,
        &d.normaliser,
        false,
    );
    let open = (cfg.n_envs * venvs.len()) as u64;
    while d.env_steps < steps {
        let s = d.round(&mut venvs);
        let last = d.env_steps >= steps;
        sink.emit(
            CurvePoint {
                iteration: s.round,
                env_steps: s.env_steps,
                episodes: s.episodes + open,
                train_return: s.mean_return,
                train_failure: s.failure_rate,
                d_policy: f64::NAN,
                d_expert: f64::NAN,
                gail_reward: f64::NAN,
                ..CurvePoint::default()
            },
            Stats::Distill(&s),
            &d.model,
            &d.params,
            &d.normaliser,
            last,
        );
    }
    drop(venvs);
    Ok(Trained {
        labelled: d.data.len(),
        iterations: d.round,
        episodes: d.episodes + open,
        model: d.model,
        params: d.params,
        normaliser: d.normaliser,
        env_steps: d.env_steps,
        curve: std::mem::take(&mut sink.curve),
        disc: None,
        selected: sink.best.take(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ppo_learner(scenario: &Scenario) -> Learner {
        Learner::Ppo {
            cfg: PpoConfig::fast(),
            scenario: scenario.clone(),
            mix: Vec::new(),
        }
    }

    #[test]
    fn selection_keeps_the_best_validated_checkpoint() {
        let scenario = Scenario::default();
        let learner = ppo_learner(&scenario);
        let select = Selection {
            scenario: scenario.clone(),
            first_seed: seeds::VALIDATION_SEED,
            episodes: 8,
            when: SelectWhen::Multiples(40_000),
        };
        let mut scored = 0;
        let t = train_selecting(
            &learner,
            None,
            3,
            200_000,
            1,
            None,
            Some(&select),
            &mut |p| scored += usize::from(p.validation.is_some()),
        )
        .unwrap();
        assert!(scored >= 4, "{scored} checkpoints scored");
        let c = t.selected.expect("a checkpoint was scored");
        assert!(c.env_steps > 0 && c.env_steps <= t.env_steps);
        // Its figures are those of its parameters on the validation episodes.
        let again = evaluate(
            &mut policy_of(&t.model, &c.params, &c.normaliser),
            |s| scenario.episode_params(s),
            select.first_seed,
            select.episodes,
        )
        .0;
        assert_eq!(again, c.validation);
        // No scored checkpoint is better, the final one included.
        let last = Checkpoint {
            env_steps: t.env_steps,
            validation: evaluate_parallel(
                &|| policy_of(&t.model, &t.params, &t.normaliser),
                &scenario,
                select.first_seed,
                select.episodes,
                2,
            ),
            params: t.params.clone(),
            normaliser: t.normaliser.clone(),
        };
        assert!(!last.better_than(&c));
        // Without selection nothing is chosen, and the run is the same.
        let plain = train(&learner, None, 3, 200_000, 1, None, &mut |_| {}).unwrap();
        assert!(plain.selected.is_none());
        assert_eq!(plain.params, t.params);
    }

    #[test]
    fn the_schedules_score_where_the_trainers_always_did() {
        let scored = |when: SelectWhen, points: &[(usize, u64)]| {
            let sel = Selection {
                scenario: Scenario::default(),
                first_seed: seeds::VALIDATION_SEED,
                episodes: 1,
                when,
            };
            let mut on = |_: &Progress| {};
            let mut sink = Sink::new(None, Some(&sel), 1, &mut on);
            points
                .iter()
                .enumerate()
                .filter(|&(i, &(it, steps))| {
                    let p = CurvePoint {
                        iteration: it,
                        env_steps: steps,
                        ..CurvePoint::default()
                    };
                    sink.select_due(&p, i + 1 == points.len())
                })
                .map(|(_, &(it, _))| it)
                .collect::<Vec<_>>()
        };
        let run: Vec<(usize, u64)> = (0..=7).map(|i| (i, 30 * i as u64)).collect();
        assert_eq!(scored(SelectWhen::Multiples(50), &run), [2, 4, 5, 7]);
        assert_eq!(
            scored(
                SelectWhen::Spaced {
                    every: 50,
                    after: 100
                },
                &run
            ),
            [4, 6, 7]
        );
        assert_eq!(
            scored(SelectWhen::Iterations { every: 3, after: 3 }, &run),
            [6, 7]
        );
    }

    #[test]
    fn parallel_evaluation_is_the_sequential_one() {
        let t = train(
            &ppo_learner(&Scenario::default()),
            None,
            1,
            1,
            1,
            None,
            &mut |_| {},
        )
        .unwrap();
        let make = || policy_of(&t.model, &t.params, &t.normaliser);
        let sc = Scenario::default();
        let first = seeds::EVALUATION_SEED;
        let seq = evaluate(&mut make(), |s| sc.episode_params(s), first, 7).0;
        for threads in [1, 2, 3, 9] {
            assert_eq!(evaluate_parallel(&make, &sc, first, 7, threads), seq);
        }
    }

    #[test]
    fn run_specs_keep_validation_off_the_evaluation_seeds() {
        let sc = Scenario::default();
        let mut spec = RunSpec {
            learner: ppo_learner(&sc),
            init: None,
            seed: 0,
            steps: 1,
            threads: 1,
            curve_eval: None,
            select: Some(Selection {
                scenario: sc.clone(),
                first_seed: 900,
                episodes: 200,
                when: SelectWhen::Multiples(1),
            }),
            final_eval: FinalEval {
                scenario: sc,
                episodes: 0,
            },
        };
        let e = spec.validate().unwrap_err().to_string();
        assert!(
            e.contains("--select-seed") && e.contains("1000..1199"),
            "{e}"
        );
        spec.select.as_mut().unwrap().first_seed = 800;
        assert!(spec.validate().is_ok());
        spec.steps = 0;
        assert!(spec.validate().is_err());
    }
}
