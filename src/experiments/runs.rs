//! One training run of any of the four learners (PPO, GAIL, Reptile,
//! Reptile + GAIL) behind one driver, so that `metafly train …` and the
//! experiments produce their curves the same way.
//!
//! A run iterates its learner until the env-step budget is spent and hands
//! one [`CurvePoint`] per iteration (a PPO/GAIL rollout+update, or a
//! meta-iteration) to a callback. Each point has the mean env return of the
//! training episodes that finished in it (exploration noise, the inner
//! loops' adapted policies for the meta-learners) and, every
//! `eval.every_steps` env steps, a deterministic evaluation of the *current*
//! policy (θ before any adaptation for the meta-learners) on a fixed set of
//! episodes, which is what makes the four learners comparable.
//!
//! Wall time is not measured here (the library takes no clock); callers
//! that print it time the callback.

use serde::Serialize;

use crate::learn::eval::{evaluate, EvalSummary};
use crate::learn::gail::{Discriminator, ExpertData, Gail, GailConfig, GailError};
use crate::learn::meta::{ExpertPool, TaskDistribution};
use crate::learn::ppo::{Ppo, PpoConfig};
use crate::learn::reptile::{Inner, MetaLearner, ReptileConfig, ReptileError};
use crate::nn::ActorCritic;
use crate::policy::history::HistorySpec;
use crate::policy::normaliser::Normaliser;
use crate::policy::MlpPolicy;
use crate::sim::scenario::Scenario;
use crate::sim::vec_env::{EpisodeEnd, EpisodeStats, VecEnv};

/// First episode seed of a PPO/GAIL training run: far above any evaluation
/// seed (the same rule as `metafly train ppo`).
pub fn training_seed_base(seed: u64) -> u64 {
    (1u64 << 40) + (seed << 24)
}

/// First seed of the evaluation episodes behind learning curves: away from
/// the reporting set 1000–1199 so curves never select on it.
pub const CURVE_EVAL_SEED: u64 = 5000;

/// What to train.
#[derive(Clone, Debug)]
pub enum Learner {
    /// PPO on the env reward of `scenario`.
    Ppo {
        /// Hyper-parameters.
        cfg: PpoConfig,
        /// Training scenario.
        scenario: Scenario,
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
}

impl Learner {
    /// Short name for files and tables.
    pub fn name(&self) -> &'static str {
        match self {
            Learner::Ppo { .. } => "ppo",
            Learner::Gail { .. } => "gail",
            Learner::Reptile { .. } => "reptile",
            Learner::ReptileGail { .. } => "reptile-gail",
        }
    }

    fn model(&self) -> ActorCritic {
        match self {
            Learner::Ppo { cfg, .. } => cfg.model(),
            Learner::Gail { ppo, .. } => ppo.model(),
            Learner::Reptile { cfg, .. } | Learner::ReptileGail { cfg, .. } => cfg.ppo.model(),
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
    /// Architecture (must match the learner's).
    pub model: ActorCritic,
    /// Parameters `[actor | log_std | critic]`.
    pub params: Vec<f32>,
    /// Its frozen normaliser.
    pub normaliser: Normaliser,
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

/// One iteration's figures.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct CurvePoint {
    /// Iterations (PPO/GAIL) or meta-iterations done.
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
    /// Every point handed to the callback.
    pub curve: Vec<CurvePoint>,
    /// The final meta-discriminator (Reptile + GAIL) or discriminator (GAIL).
    pub disc: Option<Vec<f32>>,
    /// The checkpoint chosen on validation episodes, with [`train_selecting`].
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

/// Why a run could not start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RunError {
    /// Bad PPO configuration.
    #[error("invalid PPO configuration: {0}")]
    Ppo(String),
    /// GAIL refused its inputs.
    #[error(transparent)]
    Gail(#[from] GailError),
    /// Reptile refused its inputs.
    #[error(transparent)]
    Reptile(#[from] ReptileError),
    /// A starting policy of another architecture.
    #[error("--init policy does not match the learner's architecture ({0})")]
    InitMismatch(String),
}

fn eval_policy(
    model: &ActorCritic,
    params: &[f32],
    norm: &Normaliser,
    e: &EvalSpec,
) -> EvalSummary {
    let mut p = MlpPolicy::with_history(
        &model.actor,
        &params[model.actor_range()],
        norm.clone(),
        model_history(model),
    );
    evaluate(
        &mut p,
        |s| e.scenario.episode_params(s),
        e.first_seed,
        e.episodes,
    )
    .0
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
/// crossing of a multiple of `every_steps`, and at the end.
struct Sink<'a, 'b> {
    spec: Option<&'a EvalSpec>,
    next: u64,
    on_point: &'b mut dyn FnMut(&CurvePoint),
    curve: Vec<CurvePoint>,
    select: Option<&'a EvalSpec>,
    next_select: u64,
    best: Option<Checkpoint>,
}

impl Sink<'_, '_> {
    fn eval_due(&mut self, steps: u64, last: bool) -> Option<&EvalSpec> {
        let s = self.spec?;
        if steps >= self.next || last {
            let every = s.every_steps.max(1);
            self.next = (steps / every + 1) * every;
            Some(s)
        } else {
            None
        }
    }

    /// Emits `p`, with an evaluation of (`model`, `params`, `norm`) if due.
    fn emit(
        &mut self,
        mut p: CurvePoint,
        model: &ActorCritic,
        params: &[f32],
        norm: &Normaliser,
        last: bool,
    ) {
        p.eval_return = f64::NAN;
        p.eval_failure = f64::NAN;
        if let Some(e) = self.eval_due(p.env_steps, last) {
            let r = eval_policy(model, params, norm, e);
            p.eval_return = r.mean_return;
            p.eval_failure = r.failure_rate;
        }
        if let Some(v) = self.select {
            if p.env_steps > 0 && (p.env_steps >= self.next_select || last) {
                let every = v.every_steps.max(1);
                self.next_select = (p.env_steps / every + 1) * every;
                let c = Checkpoint {
                    env_steps: p.env_steps,
                    params: params.to_vec(),
                    normaliser: norm.clone(),
                    validation: eval_policy(model, params, norm, v),
                };
                if self.best.as_ref().is_none_or(|b| c.better_than(b)) {
                    self.best = Some(c);
                }
            }
        }
        (self.on_point)(&p);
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
/// threads: `threads`.
pub fn train(
    learner: &Learner,
    init: Option<Start>,
    seed: u64,
    steps: u64,
    threads: usize,
    eval: Option<&EvalSpec>,
    on_point: &mut dyn FnMut(&CurvePoint),
) -> Result<Trained, RunError> {
    train_selecting(learner, init, seed, steps, threads, eval, None, on_point)
}

/// [`train`], also scoring a checkpoint on the validation episodes of
/// `select` whenever the run crosses a multiple of its `every_steps` (and at
/// the end), and returning the best in [`Trained::selected`] (fewest
/// failures, then highest mean return). Keep `select`'s seeds apart from
/// the reporting set 1000–1199.
#[allow(clippy::too_many_arguments)]
pub fn train_selecting(
    learner: &Learner,
    init: Option<Start>,
    seed: u64,
    steps: u64,
    threads: usize,
    eval: Option<&EvalSpec>,
    select: Option<&EvalSpec>,
    on_point: &mut dyn FnMut(&CurvePoint),
) -> Result<Trained, RunError> {
    let model = learner.model();
    if let Some(s) = &init {
        if s.model != model {
            return Err(RunError::InitMismatch(format!(
                "actor {:?} vs {:?}",
                s.model.actor.sizes(),
                model.actor.sizes()
            )));
        }
    }
    let mut sink = Sink {
        spec: eval,
        next: 0,
        on_point,
        curve: Vec::new(),
        select,
        next_select: select.map_or(0, |v| v.every_steps.max(1)),
        best: None,
    };
    let threads = threads.max(1);
    match learner {
        Learner::Ppo { cfg, scenario } => {
            run_ppo(cfg, scenario, None, init, seed, steps, threads, &mut sink)
        }
        Learner::Gail {
            ppo,
            gail,
            scenario,
            expert,
        } => run_ppo(
            ppo,
            scenario,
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
    }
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
    scenario: &Scenario,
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
        sink.emit(start_point(), &p.model, &p.params, &p.normaliser, false);
    }
    let mut venv = VecEnv::new(
        scenario.clone(),
        cfg.n_envs,
        training_seed_base(seed),
        threads,
    );
    loop {
        let (s, d_policy, d_expert, gail_reward) = match &mut learner {
            Flat::Ppo(p) => (p.iterate(&mut venv), f64::NAN, f64::NAN, f64::NAN),
            Flat::Gail(g) => {
                let s = g.iterate(&mut venv);
                (s.ppo, s.d_policy, s.d_expert, s.mean_reward)
            }
        };
        let p = learner.ppo();
        let (train_return, train_failure) = episode_figures(p.finished());
        let last = p.env_steps >= steps;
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
            &p.model,
            &p.params,
            &p.normaliser,
            last,
        );
        if last {
            break;
        }
    }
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
        &meta.model,
        &meta.theta,
        &meta.normaliser,
        false,
    );
    loop {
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
            &meta.model,
            &meta.theta,
            &meta.normaliser,
            last,
        );
        if last {
            break;
        }
    }
    Ok(Trained {
        model: meta.model,
        params: meta.theta,
        normaliser: meta.normaliser,
        env_steps: meta.env_steps,
        episodes: meta.episodes + meta.tasks_done * cfg.ppo.n_envs as u64,
        curve: std::mem::take(&mut sink.curve),
        disc: meta.disc_theta,
        selected: sink.best.take(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selection_keeps_the_best_validated_checkpoint() {
        let scenario = Scenario::default();
        let learner = Learner::Ppo {
            cfg: PpoConfig::fast(),
            scenario: scenario.clone(),
        };
        let select = EvalSpec {
            scenario: scenario.clone(),
            first_seed: 5000,
            episodes: 8,
            every_steps: 40_000,
        };
        let t = train_selecting(
            &learner,
            None,
            3,
            200_000,
            1,
            None,
            Some(&select),
            &mut |_| {},
        )
        .unwrap();
        let c = t.selected.expect("a checkpoint was scored");
        assert!(c.env_steps > 0 && c.env_steps <= t.env_steps);
        // Its figures are those of its parameters on the validation episodes.
        let again = eval_policy(&t.model, &c.params, &c.normaliser, &select);
        assert_eq!(again.mean_return, c.validation.mean_return);
        // No scored checkpoint is better, the final one included.
        let last = Checkpoint {
            env_steps: t.env_steps,
            validation: eval_policy(&t.model, &t.params, &t.normaliser, &select),
            params: t.params.clone(),
            normaliser: t.normaliser.clone(),
        };
        assert!(!last.better_than(&c));
        // Without selection nothing is chosen, and the run is the same.
        let plain = train(&learner, None, 3, 200_000, 1, None, &mut |_| {}).unwrap();
        assert!(plain.selected.is_none());
        assert_eq!(plain.params, t.params);
    }
}
