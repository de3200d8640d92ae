//! Reptile (Nichol, Achiam & Schulman 2018; the paper's Algorithm 1) and
//! Reptile + GAIL (the paper's Algorithm 2) over the policy's flat
//! parameter vector.
//!
//! # The outer loop
//!
//! A meta-iteration samples `tasks` (N) tasks, runs `inner_iters` (K) inner
//! iterations on each starting from the meta-parameters, and moves the
//! meta-parameters toward the adapted ones:
//!
//! ```text
//! θ ← θ + β (Φ − θ)                                  (reptile_update)
//! ```
//!
//! over the whole vector `[actor | log_std | critic]` (and the
//! discriminator's, with GAIL). Two ways to form Φ ([`ReptileMode`]):
//!
//! * `mean` — batched Reptile (Nichol et al., §3): every task starts from θ
//!   and Φ is the mean of the N adapted vectors. Algorithm 1 is its N = 1
//!   case. Default of `metafly train reptile`.
//! * `chain` — Algorithm 2 as written: Φ starts at θ, task s starts from the
//!   current Φ ("initialise π_s with Φ", line 6) and Φ becomes its result
//!   (line 14), so the N tasks are trained one after the other and θ moves
//!   toward the end of the chain (line 16). Default of `metafly train
//!   reptile-gail`.
//!
//! One inner iteration (one of K) is one rollout of `ppo.n_envs ×
//! ppo.n_steps` env steps and one PPO update of `n_epochs` passes in
//! minibatches of `batch_size` (Table 2: 64); with GAIL also `disc_steps`
//! discriminator steps and, if enabled, line 10's behaviour-cloning steps
//! (see [`super::gail`]). Each task gets a fresh Adam (the inner loop's
//! optimiser state is not meta-learned), its own `VecEnv` and episode seeds.
//!
//! # Discriminator
//!
//! Algorithm 2 line 7 "initialise discriminator D_s". With
//! [`DiscInit::Meta`] (default) D_s starts from meta-discriminator
//! parameters ψ, which the outer loop moves exactly like θ (chained or
//! averaged); with [`DiscInit::Fresh`] every task starts a new random
//! discriminator (the literal reading; measured slightly worse, 7,539 vs
//! 7,742 after 1M steps, `docs/results.md`). Its input normaliser is the
//! expert pool's, fixed for the run.
//!
//! # Normalisation
//!
//! As in the paper (§4), observation statistics are gathered over a stage of
//! training (all inner rollouts of `normalise_every` meta-iterations), then
//! frozen; the inner loops never refit. At a refit the new statistics are
//! folded into θ's first layers ([`super::ppo::fold_normaliser`]), so the
//! meta-policy's function is unchanged by it.
//!
//! # Meta step
//!
//! β is `meta_step` (default 0.5), optionally annealed linearly to 0 over
//! the env-step budget (Nichol et al. anneal it). The paper's β = 0.001
//! barely moves θ here (each meta-iteration moves θ 0.1 % of the way to Φ:
//! 277 after 1M steps against 7,742 with β = 0.5); the measured comparison
//! is in `docs/results.md`.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::gail::{Discriminator, ExpertData, Gail, GailConfig, GailError};
use super::meta::{task_seed, ExpertPool, Task, TaskDistribution};
use super::ppo::{fold_normaliser, Ppo, PpoConfig};
use crate::nn::ActorCritic;
use crate::policy::normaliser::{Normaliser, RunningStats};
use crate::sim::vec_env::{EpisodeEnd, EpisodeStats, VecEnv};

/// `θ ← θ + β (Φ − θ)`, element by element.
pub fn reptile_update(theta: &mut [f32], phi: &[f32], beta: f64) {
    assert_eq!(theta.len(), phi.len(), "θ and Φ of the same model");
    let b = beta as f32;
    for (t, &p) in theta.iter_mut().zip(phi) {
        *t += b * (p - *t);
    }
}

/// The element-wise mean of parameter vectors (accumulated in f64).
pub fn mean_params(vs: &[Vec<f32>]) -> Vec<f32> {
    assert!(!vs.is_empty(), "at least one vector");
    let n = vs[0].len();
    let mut acc = vec![0.0f64; n];
    for v in vs {
        assert_eq!(v.len(), n, "vectors of one model");
        for (a, &x) in acc.iter_mut().zip(v) {
            *a += x as f64;
        }
    }
    let k = vs.len() as f64;
    acc.into_iter().map(|a| (a / k) as f32).collect()
}

/// How Φ is formed from the tasks of a meta-iteration.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ReptileMode {
    /// Every task from θ; Φ = mean of the adapted vectors.
    Mean,
    /// Tasks one after the other from the running Φ (Algorithm 2).
    Chain,
}

/// Where each task's discriminator starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DiscInit {
    /// From meta-discriminator parameters, Reptile-updated like θ.
    Meta,
    /// A new random discriminator per task.
    Fresh,
}

/// Reptile hyper-parameters, inner learners included.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReptileConfig {
    /// β of `θ ← θ + β(Φ − θ)` (Table 2: 0.001; see the module docs).
    pub meta_step: f64,
    /// Anneal β linearly to 0 over the env-step budget.
    pub anneal_meta_step: bool,
    /// Tasks per meta-iteration (N; Table 2: 5, 10, 15, 20).
    pub tasks: usize,
    /// Inner iterations per task (K; Table 2: 5).
    pub inner_iters: usize,
    /// How Φ is formed.
    pub mode: ReptileMode,
    /// Refit the meta-normaliser every this many meta-iterations (0 = never).
    pub normalise_every: usize,
    /// Target sub-zone side as a fraction of the target square.
    pub zone_fraction: f64,
    /// Where each task's discriminator starts (GAIL only).
    pub disc_init: DiscInit,
    /// The inner PPO (its `normalise_every` and `anneal_lr` are ignored:
    /// the meta-learner owns the normaliser, the inner loops are short).
    pub ppo: PpoConfig,
    /// The inner GAIL (Reptile + GAIL only).
    pub gail: GailConfig,
}

impl Default for ReptileConfig {
    fn default() -> Self {
        Self::reptile_gail()
    }
}

impl ReptileConfig {
    /// The inner PPO both meta-learners use: Table 2's policy learning rate
    /// 3·10⁻⁴ and batch 64, 2×64 networks, 5 epochs, and short rollouts of
    /// 8 envs × 64 steps, so that a task's K = 5 iterations cost 2560 env
    /// steps (measured: per env step this learns much faster than 8 × 256
    /// or 32 × 64; the inner loops then see the first 320 steps of their
    /// episodes, the rest of which is hovering at the target).
    pub fn inner_ppo() -> PpoConfig {
        PpoConfig {
            n_envs: 8,
            n_steps: 64,
            batch_size: 64,
            n_epochs: 5,
            learning_rate: 3e-4,
            anneal_lr: false,
            reward_scale: 0.05,
            log_std_init: -0.5,
            normalise_every: 0,
            ..PpoConfig::sb3()
        }
    }

    /// Reptile alone (Algorithm 1, batched): PPO on the env reward inside.
    pub fn reptile() -> Self {
        ReptileConfig {
            meta_step: 0.5,
            anneal_meta_step: false,
            tasks: 5,
            inner_iters: 5,
            mode: ReptileMode::Mean,
            normalise_every: 5,
            zone_fraction: 0.35,
            disc_init: DiscInit::Meta,
            ppo: Self::inner_ppo(),
            gail: GailConfig::default(),
        }
    }

    /// Reptile + GAIL (Algorithm 2): chained tasks, GAIL inside with line
    /// 10's behaviour cloning (16 minibatch steps per inner iteration).
    pub fn reptile_gail() -> Self {
        ReptileConfig {
            mode: ReptileMode::Chain,
            gail: GailConfig {
                bc_steps: 16,
                ..GailConfig::default()
            },
            ..Self::reptile()
        }
    }

    /// The PPO configuration of one inner loop.
    pub fn inner_config(&self) -> PpoConfig {
        PpoConfig {
            normalise_every: 0,
            anneal_lr: false,
            ..self.ppo.clone()
        }
    }

    /// Checks the values are usable.
    pub fn validate(&self) -> Result<(), ReptileError> {
        if !(self.meta_step > 0.0 && self.meta_step <= 1.0) {
            return Err(ReptileError::Config(format!(
                "meta_step must lie in (0, 1], got {}",
                self.meta_step
            )));
        }
        if self.tasks == 0 || self.inner_iters == 0 {
            return Err(ReptileError::Config(
                "tasks and inner_iters must be positive".into(),
            ));
        }
        if !(self.zone_fraction > 0.0 && self.zone_fraction <= 1.0) {
            return Err(ReptileError::Config(format!(
                "zone_fraction must lie in (0, 1], got {}",
                self.zone_fraction
            )));
        }
        self.ppo.validate().map_err(ReptileError::Config)?;
        self.gail.validate()?;
        Ok(())
    }
}

/// Why a meta-learner could not be built or run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReptileError {
    /// An unusable hyper-parameter.
    #[error("invalid Reptile configuration: {0}")]
    Config(String),
    /// The GAIL inner loop refused its inputs.
    #[error(transparent)]
    Gail(#[from] GailError),
    /// A starting model that does not fit.
    #[error("starting model: {0}")]
    Model(String),
}

/// What a meta-iteration's inner loops run on.
#[derive(Clone, Copy, Debug)]
pub enum Inner<'a> {
    /// PPO on the env reward, tasks drawn from the distribution.
    Ppo(&'a TaskDistribution),
    /// GAIL on the demonstrations of tasks drawn from the expert pool.
    Gail(&'a ExpertPool),
}

/// Figures of one meta-iteration.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct MetaIterStats {
    /// Meta-iterations done.
    pub iteration: usize,
    /// Env steps so far (all inner rollouts).
    pub env_steps: u64,
    /// Episodes finished so far.
    pub episodes: u64,
    /// Episodes finished in this meta-iteration.
    pub iter_episodes: usize,
    /// Their mean env return (NaN if none).
    pub mean_return: f64,
    /// Their mean length.
    pub mean_length: f64,
    /// Their failure fraction.
    pub failure_rate: f64,
    /// β used.
    pub meta_step: f64,
    /// ‖θ_new − θ_old‖₂.
    pub shift: f64,
    /// Mean `D` on the policy's pairs (GAIL; NaN otherwise).
    pub d_policy: f64,
    /// Mean `D` on the expert's pairs (GAIL; NaN otherwise).
    pub d_expert: f64,
    /// Mean unscaled GAIL reward per step (NaN without GAIL).
    pub gail_reward: f64,
}

/// One adapted task.
#[derive(Clone, Debug)]
pub struct Adapted {
    /// Adapted policy parameters.
    pub params: Vec<f32>,
    /// Adapted discriminator parameters (GAIL).
    pub disc: Option<Vec<f32>>,
    /// Episodes finished during adaptation.
    pub finished: Vec<EpisodeStats>,
    /// Env steps taken.
    pub env_steps: u64,
    /// Raw observation statistics of the rollouts.
    pub obs_stats: RunningStats,
    /// Per inner iteration: (mean D policy, mean D expert, mean reward) for GAIL.
    pub gail: Vec<(f64, f64, f64)>,
}

/// First episode seed of the `m`-th task of a run: above the training seeds
/// of `train ppo` (2⁴⁰ + …) and far from evaluation seeds; 2¹⁶ episodes per
/// task before two tasks' seeds could meet (wrapping).
pub fn task_episode_base(seed: u64, m: u64) -> u64 {
    crate::learn::seeds::task_episode_base(seed, m)
}

/// The Reptile meta-learner: meta-parameters, meta-normaliser and, with
/// GAIL, the meta-discriminator.
pub struct MetaLearner {
    /// Hyper-parameters.
    pub cfg: ReptileConfig,
    /// Architecture of θ.
    pub model: ActorCritic,
    /// Meta-parameters `[actor | log_std | critic]`.
    pub theta: Vec<f32>,
    /// Frozen normaliser of θ's inputs.
    pub normaliser: Normaliser,
    /// Meta-discriminator ψ (created at the first GAIL meta-iteration).
    pub disc_theta: Option<Vec<f32>>,
    /// Meta-iterations done.
    pub iteration: usize,
    /// Env steps so far.
    pub env_steps: u64,
    /// Episodes so far.
    pub episodes: u64,
    /// Tasks adapted so far.
    pub tasks_done: u64,
    total_steps: u64,
    seed: u64,
    threads: usize,
    stats: RunningStats,
    rng: ChaCha8Rng,
}

impl MetaLearner {
    /// Fresh meta-parameters (orthogonal init, identity normaliser).
    /// `total_steps` is the budget β is annealed over; `threads` the env
    /// threads of each task's `VecEnv`.
    pub fn new(
        cfg: ReptileConfig,
        seed: u64,
        total_steps: u64,
        threads: usize,
    ) -> Result<Self, ReptileError> {
        cfg.validate()?;
        let model = cfg.ppo.model();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let theta = model.init::<f32, _>(cfg.ppo.log_std_init, &mut rng);
        let identity = Normaliser::identity_dim(cfg.ppo.history_spec().input_dim());
        Self::from_parts(cfg, model, theta, identity, seed, total_steps, threads)
    }

    /// Meta-parameters from given networks (restarting from a policy file).
    pub fn from_parts(
        cfg: ReptileConfig,
        model: ActorCritic,
        theta: Vec<f32>,
        normaliser: Normaliser,
        seed: u64,
        total_steps: u64,
        threads: usize,
    ) -> Result<Self, ReptileError> {
        cfg.validate()?;
        if model.critic.is_none() {
            return Err(ReptileError::Model(
                "needs a critic for the inner PPO".into(),
            ));
        }
        let in_dim = cfg.ppo.history_spec().input_dim();
        if model.actor.inputs() != in_dim || normaliser.dim() != in_dim {
            return Err(ReptileError::Model(format!(
                "a history of {} steps needs {in_dim} inputs; the actor takes {} and the \
                 normaliser {}",
                cfg.ppo.history,
                model.actor.inputs(),
                normaliser.dim()
            )));
        }
        if theta.len() != model.n_params() {
            return Err(ReptileError::Model(format!(
                "{} parameters for a model of {}",
                theta.len(),
                model.n_params()
            )));
        }
        Ok(MetaLearner {
            cfg,
            model,
            theta,
            normaliser,
            disc_theta: None,
            iteration: 0,
            env_steps: 0,
            episodes: 0,
            tasks_done: 0,
            total_steps,
            seed,
            threads: threads.max(1),
            stats: RunningStats::new(in_dim),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x7265_7074),
        })
    }

    /// β for the next meta-iteration.
    pub fn current_meta_step(&self) -> f64 {
        if self.cfg.anneal_meta_step && self.total_steps > 0 {
            let frac = 1.0 - self.env_steps as f64 / self.total_steps as f64;
            self.cfg.meta_step * frac.clamp(0.0, 1.0)
        } else {
            self.cfg.meta_step
        }
    }

    /// Runs K inner iterations on `task` from `start` (and, with `expert`,
    /// GAIL with a discriminator from `disc_start` or fresh). Used by the
    /// outer loop and for adapting a meta-policy to a new task.
    pub fn adapt(
        &self,
        task: &Task,
        start: Vec<f32>,
        expert: Option<(&ExpertData, &Normaliser, Option<Vec<f32>>)>,
        episode_base: u64,
        seed: u64,
    ) -> Result<Adapted, ReptileError> {
        let cfg = self.cfg.inner_config();
        let mut venv = VecEnv::new(task.scenario(), cfg.n_envs, episode_base, self.threads);
        let ppo = Ppo::from_parts(
            cfg,
            self.model.clone(),
            start,
            self.normaliser.clone(),
            seed,
            0,
        );
        let mut finished = Vec::new();
        let mut gail_stats = Vec::new();
        let (params, disc, env_steps, obs_stats) = match expert {
            None => {
                let mut ppo = ppo;
                for _ in 0..self.cfg.inner_iters {
                    ppo.iterate(&mut venv);
                    finished.extend_from_slice(ppo.finished());
                }
                let s = ppo.take_obs_stats();
                (ppo.params, None, ppo.env_steps, s)
            }
            Some((data, norm, disc_start)) => {
                let gcfg = self.cfg.gail.clone();
                let disc = match disc_start {
                    Some(p) => Discriminator::from_params(&gcfg, norm.clone(), p)?,
                    None => Discriminator::new(&gcfg, norm.clone(), seed)?,
                };
                let mut g = Gail::new(ppo, disc, data.clone(), gcfg, seed)?;
                if self.cfg.gail.dagger {
                    g.set_teacher(task.params);
                }
                for _ in 0..self.cfg.inner_iters {
                    let s = g.iterate(&mut venv);
                    finished.extend_from_slice(g.ppo.finished());
                    gail_stats.push((s.d_policy, s.d_expert, s.mean_reward));
                }
                let s = g.ppo.take_obs_stats();
                let steps = g.ppo.env_steps;
                (g.ppo.params, Some(g.disc.params), steps, s)
            }
        };
        Ok(Adapted {
            params,
            disc,
            finished,
            env_steps,
            obs_stats,
            gail: gail_stats,
        })
    }

    /// One meta-iteration: N tasks, K inner iterations each, the Reptile
    /// step on θ (and ψ), and every `normalise_every` a normaliser refit.
    pub fn meta_iteration(&mut self, inner: Inner<'_>) -> Result<MetaIterStats, ReptileError> {
        let n = self.cfg.tasks;
        // The tasks of this meta-iteration.
        let picks: Vec<(Task, Option<&ExpertData>)> = match inner {
            Inner::Ppo(dist) => (0..n as u64)
                .map(|i| (dist.sample(task_seed(self.seed, self.tasks_done + i)), None))
                .collect(),
            Inner::Gail(pool) => {
                let mut idx: Vec<usize> = (0..pool.tasks.len()).collect();
                idx.shuffle(&mut self.rng);
                (0..n)
                    .map(|i| {
                        let t = &pool.tasks[idx[i % idx.len()]];
                        (t.task.clone(), Some(&t.data))
                    })
                    .collect()
            }
        };
        let disc_norm = match inner {
            Inner::Gail(pool) => Some(pool.normaliser.clone()),
            Inner::Ppo(_) => None,
        };
        if disc_norm.is_some() && self.disc_theta.is_none() && self.cfg.disc_init == DiscInit::Meta
        {
            self.disc_theta = Some(Discriminator::init_params(&self.cfg.gail, self.seed)?);
        }
        let mut adapted_params = Vec::new();
        let mut adapted_discs = Vec::new();
        let mut chain_phi = self.theta.clone();
        let mut chain_psi = self.disc_theta.clone();
        let mut finished: Vec<EpisodeStats> = Vec::new();
        let mut gail = Vec::new();
        for (i, (task, data)) in picks.iter().enumerate() {
            let m = self.tasks_done + i as u64;
            let task_rng_seed = task_seed(self.seed ^ 0x696e_6e72, m);
            let (start, disc_start) = match self.cfg.mode {
                ReptileMode::Mean => (self.theta.clone(), self.disc_theta.clone()),
                ReptileMode::Chain => (chain_phi.clone(), chain_psi.clone()),
            };
            let disc_start = match self.cfg.disc_init {
                DiscInit::Meta => disc_start,
                DiscInit::Fresh => None,
            };
            let expert = match (data, &disc_norm) {
                (Some(d), Some(norm)) => Some((*d, norm, disc_start)),
                _ => None,
            };
            let a = self.adapt(
                task,
                start,
                expert,
                task_episode_base(self.seed, m),
                task_rng_seed,
            )?;
            self.env_steps += a.env_steps;
            self.stats.merge(&a.obs_stats);
            finished.extend_from_slice(&a.finished);
            gail.extend_from_slice(&a.gail);
            match self.cfg.mode {
                ReptileMode::Mean => {
                    adapted_params.push(a.params);
                    if let Some(d) = a.disc {
                        adapted_discs.push(d);
                    }
                }
                ReptileMode::Chain => {
                    chain_phi = a.params;
                    if a.disc.is_some() {
                        chain_psi = a.disc;
                    }
                }
            }
        }
        self.tasks_done += n as u64;
        let beta = self.current_meta_step();
        let before = self.theta.clone();
        let (phi, psi) = match self.cfg.mode {
            ReptileMode::Mean => (
                mean_params(&adapted_params),
                (!adapted_discs.is_empty()).then(|| mean_params(&adapted_discs)),
            ),
            ReptileMode::Chain => (chain_phi, chain_psi),
        };
        reptile_update(&mut self.theta, &phi, beta);
        if self.cfg.disc_init == DiscInit::Meta {
            if let (Some(t), Some(p)) = (self.disc_theta.as_mut(), psi) {
                reptile_update(t, &p, beta);
            }
        }
        let shift = before
            .iter()
            .zip(&self.theta)
            .map(|(a, b)| ((a - b) as f64).powi(2))
            .sum::<f64>()
            .sqrt();
        self.iteration += 1;
        if self.cfg.normalise_every > 0 && self.iteration.is_multiple_of(self.cfg.normalise_every) {
            self.refit_normaliser();
        }
        self.episodes += finished.len() as u64;
        let k = finished.len();
        let kk = k.max(1) as f64;
        let nan_if_empty = |v: f64| if k == 0 { f64::NAN } else { v };
        let g = gail.len().max(1) as f64;
        let gmean = |f: fn(&(f64, f64, f64)) -> f64| {
            if gail.is_empty() {
                f64::NAN
            } else {
                gail.iter().map(f).sum::<f64>() / g
            }
        };
        Ok(MetaIterStats {
            iteration: self.iteration,
            env_steps: self.env_steps,
            episodes: self.episodes,
            iter_episodes: k,
            mean_return: nan_if_empty(finished.iter().map(|e| e.ret).sum::<f64>() / kk),
            mean_length: nan_if_empty(finished.iter().map(|e| e.len as f64).sum::<f64>() / kk),
            failure_rate: nan_if_empty(
                finished
                    .iter()
                    .filter(|e| !matches!(e.end, EpisodeEnd::TimeLimit))
                    .count() as f64
                    / kk,
            ),
            meta_step: beta,
            shift,
            d_policy: gmean(|s| s.0),
            d_expert: gmean(|s| s.1),
            gail_reward: gmean(|s| s.2),
        })
    }

    /// Freezes the statistics of the stage into a new normaliser and folds
    /// the change into θ (actor and critic).
    pub fn refit_normaliser(&mut self) {
        if self.stats.count() < 2 {
            return;
        }
        let Ok(new) = Normaliser::from_stats(&self.stats) else {
            return;
        };
        let old = std::mem::replace(&mut self.normaliser, new);
        let a_len = self.model.actor.n_params();
        let (actor, rest) = self.theta.split_at_mut(a_len);
        fold_normaliser(&self.model.actor, actor, &old, &self.normaliser);
        if let Some(c) = &self.model.critic {
            fold_normaliser(c, &mut rest[self.model.act_dim()..], &old, &self.normaliser);
        }
        self.stats = RunningStats::new(self.normaliser.dim());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::meta::ExpertPool;
    use crate::policy::MlpPolicy;
    use crate::sim::scenario::Scenario;

    #[test]
    fn reptile_step_moves_by_exactly_beta_times_the_difference() {
        let theta0: Vec<f32> = (0..97).map(|i| (i as f32 * 0.37).sin()).collect();
        let phis: Vec<Vec<f32>> = (0..3)
            .map(|k| {
                (0..97)
                    .map(|i| ((i + 11 * k) as f32 * 0.23).cos() * 2.0)
                    .collect()
            })
            .collect();
        let phi = mean_params(&phis);
        for (i, &p) in phi.iter().enumerate() {
            let m = (phis[0][i] as f64 + phis[1][i] as f64 + phis[2][i] as f64) / 3.0;
            assert_eq!(p, m as f32);
        }
        for beta in [0.001, 0.1, 0.5, 1.0] {
            let mut theta = theta0.clone();
            reptile_update(&mut theta, &phi, beta);
            for i in 0..97 {
                let want = theta0[i] + beta as f32 * (phi[i] - theta0[i]);
                assert_eq!(theta[i], want, "β {beta} element {i}");
                let moved = (theta[i] - theta0[i]) as f64;
                let expect = beta * (phi[i] - theta0[i]) as f64;
                assert!((moved - expect).abs() <= 1e-6 * (1.0 + expect.abs()));
            }
        }
        let mut theta = theta0.clone();
        reptile_update(&mut theta, &phi, 1.0);
        for (t, p) in theta.iter().zip(&phi) {
            assert!((t - p).abs() <= 1e-6 * p.abs().max(1.0), "β = 1 lands on Φ");
        }
    }

    #[test]
    fn meta_iteration_applies_the_update_to_the_adapted_parameters() {
        // One task in chain mode: Φ is the adapted vector, which we
        // recompute by adapting from the same start with the same seeds.
        let cfg = ReptileConfig {
            meta_step: 1.0,
            tasks: 1,
            inner_iters: 1,
            normalise_every: 0,
            ppo: PpoConfig {
                n_envs: 8,
                n_steps: 32,
                ..ReptileConfig::inner_ppo()
            },
            mode: ReptileMode::Chain,
            ..ReptileConfig::reptile()
        };
        let dist = TaskDistribution::new(Scenario::shipped("randomized").unwrap(), 0.35);
        let mut meta = MetaLearner::new(cfg.clone(), 3, 0, 1).unwrap();
        let theta0 = meta.theta.clone();
        let task = dist.sample(task_seed(3, 0));
        let want = meta
            .adapt(
                &task,
                theta0.clone(),
                None,
                task_episode_base(3, 0),
                task_seed(3 ^ 0x696e_6e72, 0),
            )
            .unwrap();
        let s = meta.meta_iteration(Inner::Ppo(&dist)).unwrap();
        assert_eq!(s.env_steps, 8 * 32);
        assert_ne!(want.params, theta0);
        for ((t, t0), p) in meta.theta.iter().zip(&theta0).zip(&want.params) {
            assert_eq!(*t, t0 + 1.0 * (p - t0));
        }
        // β = 0.25 from the same start moves a quarter of the way.
        let mut m2 = MetaLearner::new(
            ReptileConfig {
                meta_step: 0.25,
                ..cfg
            },
            3,
            0,
            1,
        )
        .unwrap();
        m2.meta_iteration(Inner::Ppo(&dist)).unwrap();
        for ((t, t0), p) in m2.theta.iter().zip(&theta0).zip(&want.params) {
            assert_eq!(*t, t0 + 0.25 * (p - t0));
        }
    }

    #[test]
    fn refit_keeps_the_meta_policy_function() {
        let cfg = ReptileConfig {
            tasks: 1,
            inner_iters: 1,
            normalise_every: 0,
            ppo: PpoConfig {
                n_envs: 8,
                n_steps: 32,
                ..ReptileConfig::inner_ppo()
            },
            ..ReptileConfig::reptile()
        };
        let dist = TaskDistribution::new(Scenario::shipped("default").unwrap(), 1.0);
        let mut meta = MetaLearner::new(cfg, 1, 0, 1).unwrap();
        meta.meta_iteration(Inner::Ppo(&dist)).unwrap();
        assert_eq!(meta.normaliser, Normaliser::identity());
        let a = meta.model.actor_range();
        let obs: Vec<crate::sim::Obs> = (0..20)
            .map(|k| std::array::from_fn(|d| ((k * 8 + d) as f64 * 0.61).sin() * 0.9))
            .collect();
        let mut p = MlpPolicy::new(
            &meta.model.actor,
            &meta.theta[a.clone()],
            meta.normaliser.clone(),
        );
        let before: Vec<[f32; 2]> = obs.iter().map(|o| p.mean(o)).collect();
        meta.refit_normaliser();
        assert_ne!(meta.normaliser, Normaliser::identity());
        assert_eq!(meta.normaliser.count(), 8 * 32);
        let mut p = MlpPolicy::new(&meta.model.actor, &meta.theta[a], meta.normaliser.clone());
        for (o, b) in obs.iter().zip(&before) {
            let m = p.mean(o);
            for k in 0..2 {
                assert!((m[k] - b[k]).abs() < 1e-3, "{m:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn reptile_gail_on_a_tiny_budget_improves_its_return() {
        // The reference SB3 expert's 20 demonstrated episodes on the default
        // task; Algorithm 2 with N = 2, K = 2 and short rollouts.
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/expert_demos.jsonl.gz"
        );
        let demos = crate::learn::demos::read(std::path::Path::new(path)).unwrap();
        let sc = Scenario::shipped("default").unwrap();
        let pool =
            ExpertPool::from_demos(&sc, &demos, crate::policy::history::HistorySpec::NONE).unwrap();
        let cfg = ReptileConfig {
            tasks: 2,
            inner_iters: 2,
            ppo: PpoConfig {
                n_envs: 8,
                n_steps: 64,
                ..ReptileConfig::inner_ppo()
            },
            ..ReptileConfig::reptile_gail()
        };
        let mut meta = MetaLearner::new(cfg, 5, 0, 2).unwrap();
        let eval = |m: &MetaLearner| {
            let a = m.model.actor_range();
            let mut p = MlpPolicy::new(&m.model.actor, &m.theta[a], m.normaliser.clone());
            crate::learn::eval::evaluate(&mut p, |_| sc.params, 5000, 10)
                .0
                .mean_return
        };
        let before = eval(&meta);
        let mut last = None;
        for _ in 0..30 {
            last = Some(meta.meta_iteration(Inner::Gail(&pool)).unwrap());
        }
        let after = eval(&meta);
        let s = last.unwrap();
        assert_eq!(s.env_steps, 30 * 2 * 2 * 8 * 64);
        assert!(s.d_policy.is_finite() && s.d_expert.is_finite() && s.gail_reward > 0.0);
        assert!(
            after > 2.0 * before && after > 1500.0,
            "no improvement: {before:.0} -> {after:.0}"
        );
    }

    #[test]
    fn bad_configurations_are_refused() {
        for c in [
            ReptileConfig {
                meta_step: 0.0,
                ..ReptileConfig::reptile()
            },
            ReptileConfig {
                meta_step: 1.5,
                ..ReptileConfig::reptile()
            },
            ReptileConfig {
                tasks: 0,
                ..ReptileConfig::reptile()
            },
            ReptileConfig {
                zone_fraction: 0.0,
                ..ReptileConfig::reptile()
            },
        ] {
            assert!(
                matches!(c.validate(), Err(ReptileError::Config(_))),
                "{c:?}"
            );
        }
        let cfg = ReptileConfig::reptile();
        let model = cfg.ppo.model();
        assert!(matches!(
            MetaLearner::from_parts(cfg, model, vec![0.0; 5], Normaliser::identity(), 0, 0, 1),
            Err(ReptileError::Model(_))
        ));
    }
}
