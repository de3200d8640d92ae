//! Proximal Policy Optimisation following Stable-Baselines3 / CleanRL
//! `ppo_continuous_action`: GAE, the clipped surrogate, per-minibatch
//! advantage normalisation, MSE value loss (optionally clipped), entropy
//! bonus, minibatch epochs, global grad-norm clipping, actions clipped to
//! the bounds only for the env (the unclipped sample is what is trained on),
//! bootstrapping on time-limit truncation, orthogonal init and optional
//! linear learning-rate annealing.
//!
//! The learner is split in three calls so that GAIL can swap the reward:
//! [`Ppo::collect`] fills the rollout buffer from a [`VecEnv`],
//! [`Ppo::compute_advantages`] runs GAE over the env reward or any other
//! per-step reward, [`Ppo::update`] does the epochs. [`Ppo::iterate`] is the
//! three in a row with the env reward. Each minibatch step is
//! [`super::ppo_update`]'s, the one adaptation uses too.
//!
//! Speed: the rollout evaluates actor and critic once per step for all envs
//! as one batch; the update runs the actor and the critic on the two cores
//! (`rayon::join`) over batched matrix kernels of [`crate::nn`].
//!
//! Normalisation follows the paper: observation statistics are gathered
//! from the experience of a training stage and frozen; at a stage boundary
//! the new statistics replace the old ones and the first layers of the actor
//! and critic are re-parameterised so that the networks compute exactly the
//! same function of the raw observation (see [`fold_normaliser`]).

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::ppo_update::{Likelihood, Minibatch, PpoUpdate, UpdateConfig, UpdateWork};
use crate::nn::{Activation, ActorCritic, Adam, AdamConfig, DiagGaussian, Mlp, MlpWorkspace};
use crate::policy::history::{HistoryLanes, HistorySpec, HISTORY_MAX};
use crate::policy::normaliser::{Normaliser, RunningStats};
use crate::sim::vec_env::{EpisodeEnd, EpisodeStats, VecEnv};
use crate::sim::{Obs, ACT_DIM, OBS_DIM};

/// PPO hyper-parameters. [`PpoConfig::sb3`] is Stable-Baselines3's default
/// schedule; [`PpoConfig::fast`] is this crate's best measured schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Parallel envs.
    pub n_envs: usize,
    /// Steps per env per rollout (rollout batch = n_envs × n_steps).
    pub n_steps: usize,
    /// Minibatch size.
    pub batch_size: usize,
    /// Passes over each rollout.
    pub n_epochs: usize,
    /// Discount.
    pub gamma: f64,
    /// GAE λ.
    pub gae_lambda: f64,
    /// Surrogate clip range.
    pub clip_range: f64,
    /// Value clip range (SB3 `clip_range_vf`), none by default.
    pub clip_range_vf: Option<f64>,
    /// Entropy coefficient.
    pub ent_coef: f64,
    /// Value-loss coefficient.
    pub vf_coef: f64,
    /// Global gradient-norm bound.
    pub max_grad_norm: f64,
    /// Adam learning rate (start value when annealing).
    pub learning_rate: f64,
    /// Anneal the learning rate linearly to 0 over the run.
    pub anneal_lr: bool,
    /// Adam ε.
    pub adam_eps: f64,
    /// L2 coefficient (the paper uses 1e-3 for its policy; SB3 0).
    pub weight_decay: f64,
    /// Normalise advantages per minibatch.
    pub normalize_advantage: bool,
    /// Multiplies the reward the learner sees (the env's is reported unscaled).
    pub reward_scale: f64,
    /// Hidden widths of actor and critic.
    pub hidden: Vec<usize>,
    /// Hidden activation.
    pub activation: Activation,
    /// Initial log standard deviation.
    pub log_std_init: f64,
    /// Refit and freeze the observation normaliser every this many
    /// iterations (0 = never: keep the one the model came with).
    pub normalise_every: usize,
    /// Env threads.
    pub threads: usize,
    /// Anneal an upper bound on the log standard deviation linearly from
    /// `log_std_init` to this value over the run (none = SB3: log-std is
    /// free). The learned log-std is clamped to the bound after each
    /// minibatch step, so late training explores less and refines more.
    pub log_std_final: Option<f64>,
    /// Anneal the entropy coefficient linearly from `ent_coef` to this
    /// value over the run (none = constant, as SB3).
    pub ent_coef_final: Option<f64>,
    /// SB3's `target_kl`: stop the epochs of an update once the approximate
    /// KL of a minibatch exceeds 1.5 × this (none = never).
    pub target_kl: Option<f64>,
    /// Clip the actor's and the critic's gradient norms separately, each to
    /// `max_grad_norm` (SB3 and CleanRL clip the joint vector, so a large
    /// value-loss gradient also shrinks the policy's step).
    pub separate_grad_clip: bool,
    /// With `anneal_lr`, the learning rate ends at this fraction of the
    /// start value instead of 0.
    pub lr_final_frac: f64,
    /// Coefficient of the action-bound loss `c·mean(Σ_k max(|μ_k| − b, 0)²)`
    /// on the Gaussian means (0 = off, as SB3). Actions are clipped to
    /// [-1, 1] for the env, so a mean far outside carries no signal and
    /// stays there; keeping it near the bounds keeps the policy responsive.
    pub bound_coef: f64,
    /// The soft bound `b` of the action-bound loss.
    pub bound: f64,
    /// Past steps the policy sees (`H` of [`crate::policy::history`]; 0 =
    /// memoryless). Every lane keeps its own [`History`](crate::policy::history::History), broken after an
    /// episode's first step as evaluation and flight break it.
    pub history: usize,
    /// Also read the mean applied action (layout `drone2d-hist/2`,
    /// [`crate::policy::history`]); needs `history ≥ 1`.
    pub history_mean: bool,
    /// Also read the magnified target errors and velocities (layout
    /// `drone2d-hist/3`, [`crate::policy::history`]); needs `history_mean`.
    pub history_zoom: bool,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self::sb3()
    }
}

impl PpoConfig {
    /// SB3 2.x PPO defaults with `MlpPolicy` (2×64 tanh actor and critic),
    /// the rollout of 2048 steps spread over 16 envs.
    pub fn sb3() -> Self {
        PpoConfig {
            n_envs: 16,
            n_steps: 128,
            batch_size: 64,
            n_epochs: 10,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: 0.2,
            clip_range_vf: None,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            learning_rate: 3e-4,
            anneal_lr: false,
            adam_eps: 1e-5,
            weight_decay: 0.0,
            normalize_advantage: true,
            reward_scale: 1.0,
            hidden: vec![64, 64],
            activation: Activation::Tanh,
            log_std_init: 0.0,
            normalise_every: 0,
            threads: 2,
            log_std_final: None,
            ent_coef_final: None,
            target_kl: None,
            separate_grad_clip: false,
            lr_final_frac: 0.0,
            bound_coef: 0.0,
            bound: 1.0,
            history: 0,
            history_mean: false,
            history_zoom: false,
        }
    }

    /// This crate's fast schedule: larger rollouts and minibatches (better
    /// kernel efficiency), scaled rewards, annealing, staged normaliser
    /// refits. The shipped expert is trained with it plus overrides
    /// (`policies/recipes/`).
    pub fn fast() -> Self {
        PpoConfig {
            n_envs: 64,
            n_steps: 64,
            batch_size: 512,
            n_epochs: 5,
            gamma: 0.99,
            gae_lambda: 0.95,
            learning_rate: 1e-3,
            anneal_lr: true,
            reward_scale: 0.05,
            log_std_init: -0.5,
            normalise_every: 10,
            ..Self::sb3()
        }
    }

    /// Rollout batch size.
    pub fn rollout_len(&self) -> usize {
        self.n_envs * self.n_steps
    }

    /// Checks the values are usable.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |v: f64, k: &str| {
            if v > 0.0 && v.is_finite() {
                Ok(())
            } else {
                Err(format!("{k} must be positive, got {v}"))
            }
        };
        if self.n_envs == 0 || self.n_steps == 0 || self.batch_size == 0 || self.n_epochs == 0 {
            return Err("n_envs, n_steps, batch_size and n_epochs must be positive".into());
        }
        if self.batch_size > self.rollout_len() {
            return Err(format!(
                "batch_size {} exceeds the rollout of {}",
                self.batch_size,
                self.rollout_len()
            ));
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.gae_lambda) {
            return Err("gamma and gae_lambda must lie in [0, 1]".into());
        }
        pos(self.clip_range, "clip_range")?;
        pos(self.learning_rate, "learning_rate")?;
        pos(self.max_grad_norm, "max_grad_norm")?;
        pos(self.reward_scale, "reward_scale")?;
        if !(self.bound_coef >= 0.0 && self.bound_coef.is_finite()) {
            return Err(format!(
                "bound_coef must be finite and >= 0, got {}",
                self.bound_coef
            ));
        }
        pos(self.bound, "bound")?;
        if let Some(t) = self.target_kl {
            pos(t, "target_kl")?;
        }
        if !(0.0..=1.0).contains(&self.lr_final_frac) {
            return Err(format!(
                "lr_final_frac must lie in [0, 1], got {}",
                self.lr_final_frac
            ));
        }
        for (k, v) in [
            ("ent_coef", Some(self.ent_coef)),
            ("ent_coef_final", self.ent_coef_final),
            ("log_std_init", Some(self.log_std_init)),
            ("log_std_final", self.log_std_final),
        ] {
            if v.is_some_and(|v| !v.is_finite()) {
                return Err(format!("{k} must be finite"));
            }
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err("hidden widths must be positive".into());
        }
        if self.history > HISTORY_MAX {
            return Err(format!(
                "history must be at most {HISTORY_MAX} steps, got {}",
                self.history
            ));
        }
        if self.history_mean && self.history == 0 {
            return Err("history_mean needs history >= 1".into());
        }
        if self.history_zoom && !self.history_mean {
            return Err("history_zoom needs history_mean".into());
        }
        Ok(())
    }

    /// The history layout of the policy's inputs.
    pub fn history_spec(&self) -> HistorySpec {
        HistorySpec {
            len: self.history,
            mean: self.history_mean,
            zoom: self.history_zoom,
        }
    }

    /// Trains with the inputs of `h` (its length and layout).
    pub fn set_history_spec(&mut self, h: HistorySpec) {
        (self.history, self.history_mean, self.history_zoom) = (h.len, h.mean, h.zoom);
    }

    /// The actor-critic architecture of this configuration.
    pub fn model(&self) -> ActorCritic {
        ActorCritic::mlp(
            self.history_spec().input_dim(),
            &self.hidden,
            ACT_DIM,
            self.activation,
        )
        .expect("validated widths")
    }
}

/// Figures of one finished iteration, for progress bars and learning curves.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct IterStats {
    /// Iterations done.
    pub iteration: usize,
    /// Env steps so far.
    pub env_steps: u64,
    /// Episodes finished so far.
    pub episodes: u64,
    /// Episodes finished in this iteration.
    pub iter_episodes: usize,
    /// Mean env return of those (NaN if none finished).
    pub mean_return: f64,
    /// Their mean length.
    pub mean_length: f64,
    /// Their failure fraction.
    pub failure_rate: f64,
    /// Mean surrogate loss over the update.
    pub policy_loss: f64,
    /// Mean value loss.
    pub value_loss: f64,
    /// Fraction of samples whose ratio was clipped.
    pub clip_fraction: f64,
    /// Approximate KL between old and new policy.
    pub approx_kl: f64,
    /// Mean pre-clip gradient norm.
    pub grad_norm: f64,
    /// Current learning rate.
    pub learning_rate: f64,
    /// Policy standard deviations.
    pub std: [f64; ACT_DIM],
    /// Minibatch steps taken (fewer than `n_epochs × ⌈n / batch_size⌉`
    /// when `target_kl` stopped the update).
    pub minibatches: usize,
}

/// A PPO learner: model, optimiser, frozen normaliser and rollout buffers.
pub struct Ppo {
    /// Configuration.
    pub cfg: PpoConfig,
    /// Architecture.
    pub model: ActorCritic,
    /// Flat parameters `[actor | log_std | critic]`.
    pub params: Vec<f32>,
    /// The frozen normaliser applied to every network input.
    pub normaliser: Normaliser,
    adam: Adam<f32>,
    rng: ChaCha8Rng,
    head: DiagGaussian,
    stats: RunningStats,
    /// Network inputs per step (`8 + 10·H`).
    in_dim: usize,
    /// Each lane's recent past.
    history: HistoryLanes,
    /// Steps into each lane's running episode.
    ep_step: Vec<u32>,
    /// Which `VecEnv` the lanes above follow, and the parked lanes of the
    /// others (a curriculum collects from several, [`Ppo::use_stream`]).
    stream: usize,
    parked: Vec<Option<(HistoryLanes, Vec<u32>)>>,
    // Rollout buffer, time-major [t][env]; `obs` holds normalised network
    // inputs, `in_dim` per step.
    obs: Vec<f32>,
    actions: Vec<f32>,
    /// The raw observations acted on (what an observing teacher labels).
    raw_obs: Vec<Obs>,
    logp: Vec<f32>,
    values: Vec<f32>,
    env_rewards: Vec<f32>,
    /// γ·V(terminal obs) at truncated steps, 0 elsewhere.
    bootstrap: Vec<f32>,
    dones: Vec<bool>,
    last_values: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
    finished: Vec<EpisodeStats>,
    /// Env steps collected so far.
    pub env_steps: u64,
    /// Episodes finished so far.
    pub episodes: u64,
    /// Iterations done.
    pub iteration: usize,
    total_steps: u64,
    work: Work,
}

/// Reused scratch buffers (no allocation in the hot loop).
struct Work {
    ws_actor: MlpWorkspace<f32>,
    ws_critic: MlpWorkspace<f32>,
    obs_batch: Vec<f32>,
    feat: Vec<f64>,
    prev_obs: Vec<Obs>,
    term_feat: Vec<f64>,
    term_x: Vec<f32>,
    act_flat: Vec<f32>,
    mb_obs: Vec<f32>,
    mb_act: Vec<f32>,
    mb_logp_old: Vec<f32>,
    mb_adv: Vec<f32>,
    mb_ret: Vec<f32>,
    mb_val_old: Vec<f32>,
    perm: Vec<usize>,
    /// The minibatch update's own buffers.
    update: UpdateWork,
}

impl Work {
    fn new() -> Self {
        Work {
            ws_actor: MlpWorkspace::new(),
            ws_critic: MlpWorkspace::new(),
            obs_batch: Vec::new(),
            feat: Vec::new(),
            prev_obs: Vec::new(),
            term_feat: Vec::new(),
            term_x: Vec::new(),
            act_flat: Vec::new(),
            mb_obs: Vec::new(),
            mb_act: Vec::new(),
            mb_logp_old: Vec::new(),
            mb_adv: Vec::new(),
            mb_ret: Vec::new(),
            mb_val_old: Vec::new(),
            perm: Vec::new(),
            update: UpdateWork::default(),
        }
    }
}

/// Re-parameterises the first layer of `mlp` (params `p`) so that, fed
/// inputs normalised by `new`, it computes what it computed fed inputs
/// normalised by `old`: with σ = √(var + ε),
/// `W' = W·diag(σ_new/σ_old)` and `b' = b + W·((μ_new − μ_old)/σ_old)`.
pub fn fold_normaliser(mlp: &Mlp, p: &mut [f32], old: &Normaliser, new: &Normaliser) {
    let l = mlp.layer_mut(p, 0);
    let (so, sn) = (old.std(), new.std());
    let (mo, mn) = (old.mean(), new.mean());
    for o in 0..l.outputs {
        let row = &mut l.w[o * l.inputs..(o + 1) * l.inputs];
        let mut shift = 0.0f64;
        for i in 0..l.inputs {
            shift += row[i] as f64 * (mn[i] - mo[i]) / so[i];
            row[i] = (row[i] as f64 * sn[i] / so[i]) as f32;
        }
        l.b[o] = (l.b[o] as f64 + shift) as f32;
    }
}

impl Ppo {
    /// A fresh learner with orthogonally initialised networks and an
    /// identity normaliser; `total_steps` sets the annealing horizon.
    pub fn new(cfg: PpoConfig, seed: u64, total_steps: u64) -> Self {
        let model = cfg.model();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let params = model.init::<f32, _>(cfg.log_std_init, &mut rng);
        let identity = Normaliser::identity_dim(cfg.history_spec().input_dim());
        Self::from_parts(cfg, model, params, identity, seed, total_steps)
    }

    /// A learner continuing from given networks and normaliser (fine-tuning,
    /// GAIL inner loops, Reptile tasks).
    pub fn from_parts(
        cfg: PpoConfig,
        model: ActorCritic,
        params: Vec<f32>,
        normaliser: Normaliser,
        seed: u64,
        total_steps: u64,
    ) -> Self {
        assert_eq!(params.len(), model.n_params(), "parameter vector length");
        assert!(model.critic.is_some(), "PPO needs a critic");
        let spec = cfg.history_spec();
        let in_dim = spec.input_dim();
        assert_eq!(
            model.actor.inputs(),
            in_dim,
            "actor inputs = history layout"
        );
        assert_eq!(
            normaliser.dim(),
            in_dim,
            "normaliser dimension = history layout"
        );
        let adam = Adam::new(
            params.len(),
            AdamConfig {
                lr: cfg.learning_rate,
                eps: cfg.adam_eps,
                weight_decay: cfg.weight_decay,
                ..AdamConfig::default()
            },
        );
        let n = cfg.rollout_len();
        Ppo {
            head: DiagGaussian::new(ACT_DIM),
            stats: RunningStats::new(in_dim),
            in_dim,
            history: HistoryLanes::new(spec, cfg.n_envs),
            ep_step: vec![0; cfg.n_envs],
            stream: 0,
            parked: Vec::new(),
            obs: vec![0.0; n * in_dim],
            actions: vec![0.0; n * ACT_DIM],
            raw_obs: vec![[0.0; OBS_DIM]; n],
            logp: vec![0.0; n],
            values: vec![0.0; n],
            env_rewards: vec![0.0; n],
            bootstrap: vec![0.0; n],
            dones: vec![false; n],
            last_values: vec![0.0; cfg.n_envs],
            advantages: vec![0.0; n],
            returns: vec![0.0; n],
            finished: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x7070_6f00),
            adam,
            cfg,
            model,
            params,
            normaliser,
            env_steps: 0,
            episodes: 0,
            iteration: 0,
            total_steps,
            work: Work::new(),
        }
    }

    /// The raw observations of the last rollout, time-major.
    pub fn rollout_raw_obs(&self) -> &[Obs] {
        &self.raw_obs
    }

    /// The stored (unclipped) actions of the last rollout, time-major.
    pub fn rollout_actions(&self) -> &[f32] {
        &self.actions
    }

    /// The stored normalised network inputs of the last rollout,
    /// time-major, [`Ppo::input_dim`] per step (the observation first).
    pub fn rollout_obs(&self) -> &[f32] {
        &self.obs
    }

    /// Network inputs per step: the observation and, with a history, its
    /// past ([`crate::policy::history`]).
    pub fn input_dim(&self) -> usize {
        self.in_dim
    }

    /// Makes the next collections follow `VecEnv` number `k` of a
    /// curriculum: every `VecEnv` a learner alternates between needs its
    /// own lane histories. A learner with one `VecEnv` never calls this.
    pub fn use_stream(&mut self, k: usize) {
        if k == self.stream {
            return;
        }
        if self.parked.len() <= k.max(self.stream) {
            self.parked.resize(k.max(self.stream) + 1, None);
        }
        let fresh = || {
            (
                HistoryLanes::new(self.cfg.history_spec(), self.cfg.n_envs),
                vec![0; self.cfg.n_envs],
            )
        };
        let next = self.parked[k].take().unwrap_or_else(fresh);
        let prev = (
            std::mem::replace(&mut self.history, next.0),
            std::mem::replace(&mut self.ep_step, next.1),
        );
        self.parked[self.stream] = Some(prev);
        self.stream = k;
    }

    /// Forgets every lane's past and episode position: call it after
    /// resetting the `VecEnv` this learner collects from.
    pub fn reset_history(&mut self) {
        for j in 0..self.history.len() {
            self.history.reset(j);
        }
        self.ep_step.fill(0);
    }

    /// Episode-end flags of the last rollout, time-major.
    pub fn rollout_dones(&self) -> &[bool] {
        &self.dones
    }

    /// Env rewards of the last rollout (unscaled), time-major.
    pub fn rollout_env_rewards(&self) -> &[f32] {
        &self.env_rewards
    }

    /// Episodes that finished during the last rollout.
    pub fn finished(&self) -> &[EpisodeStats] {
        &self.finished
    }

    /// Every lane's network input for `raw` (its current observations),
    /// unnormalised into `feat` and normalised into `out`.
    fn inputs(&self, raw: &[Obs], feat: &mut Vec<f64>, out: &mut Vec<f32>) {
        self.history.features(raw, feat);
        out.resize(feat.len(), 0.0);
        self.normaliser.apply_flat(feat, out);
    }

    /// Runs `n_steps` steps in every env with sampled actions and fills the
    /// rollout buffer; gathers observation statistics for the next
    /// normaliser refit.
    pub fn collect(&mut self, venv: &mut VecEnv) {
        let (n_envs, n_steps) = (self.cfg.n_envs, self.cfg.n_steps);
        assert_eq!(venv.len(), n_envs, "VecEnv size must equal n_envs");
        let gamma = self.cfg.gamma as f32;
        self.finished.clear();
        let mut w = std::mem::replace(&mut self.work, Work::new());
        let d = self.in_dim;
        for t in 0..n_steps {
            self.inputs(venv.obs(), &mut w.feat, &mut w.obs_batch);
            self.stats.push_rows(&w.feat);
            let parts = self.model.split(&self.params);
            let means = self
                .model
                .actor
                .forward_batch(parts.actor, &w.obs_batch, &mut w.ws_actor);
            let critic = self.model.critic.as_ref().expect("critic");
            let values = critic.forward_batch(
                parts.critic.expect("critic"),
                &w.obs_batch,
                &mut w.ws_critic,
            );
            let base = t * n_envs;
            w.act_flat.clear();
            for j in 0..n_envs {
                let i = base + j;
                let mean = &means[j * ACT_DIM..(j + 1) * ACT_DIM];
                let a = &mut self.actions[i * ACT_DIM..(i + 1) * ACT_DIM];
                self.head.sample(mean, parts.log_std, &mut self.rng, a);
                self.logp[i] = self.head.log_prob(mean, parts.log_std, a);
                self.values[i] = values[j];
                w.act_flat.extend(a.iter().map(|v| v.clamp(-1.0, 1.0)));
            }
            self.obs[base * d..(base + n_envs) * d].copy_from_slice(&w.obs_batch);
            w.prev_obs.clear();
            w.prev_obs.extend_from_slice(venv.obs());
            self.raw_obs[base..base + n_envs].copy_from_slice(&w.prev_obs);
            venv.step_flat(&w.act_flat);
            self.advance_history(&w.prev_obs, &w.act_flat);
            for j in 0..n_envs {
                let i = base + j;
                self.env_rewards[i] = venv.rewards()[j] as f32;
                self.dones[i] = venv.done(j);
                self.bootstrap[i] = 0.0;
            }
            // Time-limit truncation: bootstrap from the value of the
            // terminal observation, as SB3 does.
            for j in 0..n_envs {
                if venv.truncated()[j] {
                    if let Some(term) = venv.terminal_obs(j) {
                        w.term_feat.resize(d, 0.0);
                        w.term_x.resize(d, 0.0);
                        self.history.lane(j).features(term, &mut w.term_feat);
                        self.normaliser.apply_flat(&w.term_feat, &mut w.term_x);
                        let critic = self.model.critic.as_ref().expect("critic");
                        let parts = self.model.split(&self.params);
                        let v = critic.forward_batch(
                            parts.critic.expect("critic"),
                            &w.term_x,
                            &mut w.ws_critic,
                        )[0];
                        self.bootstrap[base + j] = gamma * v;
                    }
                }
            }
            for j in 0..n_envs {
                if venv.done(j) {
                    self.history.reset(j);
                    self.ep_step[j] = 0;
                }
            }
            for s in venv.finished() {
                self.finished.push(*s);
            }
        }
        self.inputs(venv.obs(), &mut w.feat, &mut w.obs_batch);
        let parts = self.model.split(&self.params);
        let critic = self.model.critic.as_ref().expect("critic");
        let v = critic.forward_batch(
            parts.critic.expect("critic"),
            &w.obs_batch,
            &mut w.ws_critic,
        );
        self.last_values.copy_from_slice(v);
        self.work = w;
        self.env_steps += (n_envs * n_steps) as u64;
        self.episodes += self.finished.len() as u64;
    }

    /// Records the step just taken in every lane's history (`obs` observed,
    /// `actions` applied, flat); the first step of an episode spans the
    /// throw and fall and is not a control period, so it breaks the
    /// history (as [`crate::policy::Policy::history_break`] does in
    /// evaluation). Episode ends are handled after the bootstrap, which
    /// still needs the finished episode's past.
    fn advance_history(&mut self, obs: &[Obs], actions: &[f32]) {
        if self.in_dim == OBS_DIM {
            return;
        }
        let acts: Vec<[f32; ACT_DIM]> = actions
            .chunks_exact(ACT_DIM)
            .map(|a| [a[0], a[1]])
            .collect();
        self.history.push(obs, &acts);
        for (j, s) in self.ep_step.iter_mut().enumerate() {
            if *s == 0 {
                self.history.reset(j);
            }
            *s += 1;
        }
    }

    /// GAE(γ, λ) over `rewards` (time-major, one per stored step; `None` =
    /// the env reward), scaled by `reward_scale`.
    pub fn compute_advantages(&mut self, rewards: Option<&[f32]>) {
        let (n_envs, n_steps) = (self.cfg.n_envs, self.cfg.n_steps);
        let rewards = rewards.unwrap_or(&self.env_rewards);
        assert_eq!(
            rewards.len(),
            n_envs * n_steps,
            "one reward per stored step"
        );
        gae(
            rewards,
            &self.bootstrap,
            &self.values,
            &self.dones,
            &self.last_values,
            n_envs,
            self.cfg.gamma as f32,
            self.cfg.gae_lambda as f32,
            self.cfg.reward_scale as f32,
            &mut self.advantages,
        );
        for ((r, a), v) in self
            .returns
            .iter_mut()
            .zip(&self.advantages)
            .zip(&self.values)
        {
            *r = a + v;
        }
    }

    /// Fraction of the run done before the last rollout, in [0, 1]: the
    /// clock of the annealing schedules.
    pub fn progress(&self) -> f64 {
        if self.total_steps == 0 {
            return 0.0;
        }
        let done = self.env_steps.saturating_sub(self.cfg.rollout_len() as u64);
        (done as f64 / self.total_steps as f64).clamp(0.0, 1.0)
    }

    /// The epochs of minibatch updates over the last rollout.
    pub fn update(&mut self) -> IterStats {
        let n = self.cfg.rollout_len();
        let bs = self.cfg.batch_size;
        let progress = self.progress();
        let lr = if self.cfg.anneal_lr && self.total_steps > 0 {
            let f = self.cfg.lr_final_frac;
            self.cfg.learning_rate * (f + (1.0 - f) * (1.0 - progress))
        } else {
            self.cfg.learning_rate
        };
        self.adam.config.lr = lr;
        let ent_coef = match self.cfg.ent_coef_final {
            Some(e) => self.cfg.ent_coef + (e - self.cfg.ent_coef) * progress,
            None => self.cfg.ent_coef,
        };
        let log_std_cap = self
            .cfg
            .log_std_final
            .map(|f| (self.cfg.log_std_init + (f - self.cfg.log_std_init) * progress) as f32);
        let ucfg = UpdateConfig {
            likelihood: Likelihood::Gaussian,
            clip_range: self.cfg.clip_range,
            clip_range_vf: self.cfg.clip_range_vf,
            vf_coef: self.cfg.vf_coef,
            ent_coef,
            bound_coef: self.cfg.bound_coef,
            bound: self.cfg.bound,
            max_grad_norm: self.cfg.max_grad_norm,
            separate_grad_clip: self.cfg.separate_grad_clip,
            target_kl: self.cfg.target_kl,
            log_std_cap,
            parallel: true,
        };
        let update = PpoUpdate {
            actor: &self.model.actor,
            critic: self.model.critic.as_ref().expect("critic"),
            cfg: &ucfg,
            mask: None,
        };
        let mut w = std::mem::replace(&mut self.work, Work::new());
        w.perm.clear();
        w.perm.extend(0..n);
        let (mut pl_sum, mut vl_sum, mut cf_sum, mut kl_sum, mut gn_sum, mut count) =
            (0.0, 0.0, 0.0, 0.0, 0.0, 0usize);
        let mut stop = false;
        for _ in 0..self.cfg.n_epochs {
            if stop {
                break;
            }
            w.perm.shuffle(&mut self.rng);
            for start in (0..n).step_by(bs) {
                // SB3 drops nothing: a short last minibatch is used as is.
                let m = bs.min(n - start);
                w.mb_obs.clear();
                w.mb_act.clear();
                w.mb_logp_old.clear();
                w.mb_adv.clear();
                w.mb_ret.clear();
                w.mb_val_old.clear();
                for k in start..start + m {
                    let i = w.perm[k];
                    w.mb_obs
                        .extend_from_slice(&self.obs[i * self.in_dim..(i + 1) * self.in_dim]);
                    w.mb_act
                        .extend_from_slice(&self.actions[i * ACT_DIM..(i + 1) * ACT_DIM]);
                    w.mb_logp_old.push(self.logp[i]);
                    w.mb_adv.push(self.advantages[i]);
                    w.mb_ret.push(self.returns[i]);
                    w.mb_val_old.push(self.values[i]);
                }
                if self.cfg.normalize_advantage && m > 1 {
                    normalise_advantages(&mut w.mb_adv);
                }
                let mb = Minibatch {
                    obs: &w.mb_obs,
                    actions: &w.mb_act,
                    logp_old: &w.mb_logp_old,
                    advantages: &w.mb_adv,
                    returns: &w.mb_ret,
                    values_old: &w.mb_val_old,
                };
                let Some(s) =
                    update.step(&mut self.params, &mut self.adam, &mb, None, &mut w.update)
                else {
                    // SB3 skips this minibatch's step and ends the update.
                    stop = true;
                    break;
                };
                pl_sum += s.policy_loss;
                vl_sum += s.value_loss;
                cf_sum += s.clip_fraction;
                kl_sum += s.approx_kl;
                gn_sum += s.grad_norm;
                count += 1;
            }
        }
        self.work = w;
        if self.cfg.normalise_every > 0
            && (self.iteration + 1).is_multiple_of(self.cfg.normalise_every)
        {
            self.refit_normaliser();
        }
        self.iteration += 1;
        let c = count.max(1) as f64;
        let f = &self.finished;
        let k = f.len();
        let kk = k.max(1) as f64;
        let log_std = self.model.split(&self.params).log_std;
        IterStats {
            iteration: self.iteration,
            env_steps: self.env_steps,
            episodes: self.episodes,
            iter_episodes: k,
            mean_return: if k == 0 {
                f64::NAN
            } else {
                f.iter().map(|e| e.ret).sum::<f64>() / kk
            },
            mean_length: if k == 0 {
                f64::NAN
            } else {
                f.iter().map(|e| e.len as f64).sum::<f64>() / kk
            },
            failure_rate: if k == 0 {
                f64::NAN
            } else {
                f.iter()
                    .filter(|e| !matches!(e.end, EpisodeEnd::TimeLimit))
                    .count() as f64
                    / kk
            },
            policy_loss: pl_sum / c,
            value_loss: vl_sum / c,
            clip_fraction: cf_sum / c,
            approx_kl: kl_sum / c,
            grad_norm: gn_sum / c,
            learning_rate: lr,
            std: [(log_std[0] as f64).exp(), (log_std[1] as f64).exp()],
            minibatches: count,
        }
    }

    /// Freezes the statistics gathered since the last refit into a new
    /// normaliser and folds the change into the first layers, so the
    /// networks' function of the raw observation is unchanged.
    pub fn refit_normaliser(&mut self) {
        if self.stats.count() < 2 {
            return;
        }
        let Ok(new) = Normaliser::from_stats(&self.stats) else {
            return;
        };
        let old = std::mem::replace(&mut self.normaliser, new);
        let a_len = self.model.actor.n_params();
        let (actor, rest) = self.params.split_at_mut(a_len);
        fold_normaliser(&self.model.actor, actor, &old, &self.normaliser);
        if let Some(c) = &self.model.critic {
            let critic = &mut rest[self.model.act_dim()..];
            fold_normaliser(c, critic, &old, &self.normaliser);
        }
        // The first layers' moments refer to the old parameterisation.
        self.adam.reset();
        self.stats = RunningStats::new(self.in_dim);
    }

    /// One full iteration on the env reward: collect, GAE, update.
    pub fn iterate(&mut self, venv: &mut VecEnv) -> IterStats {
        self.collect(venv);
        self.compute_advantages(None);
        self.update()
    }

    /// Hands over the raw-observation statistics gathered since the last
    /// normaliser refit and starts afresh: a meta-learner that owns the
    /// normaliser (Reptile, with `normalise_every = 0` in its inner loops)
    /// merges them over tasks and refits between meta-iterations.
    pub fn take_obs_stats(&mut self) -> RunningStats {
        std::mem::replace(&mut self.stats, RunningStats::new(self.in_dim))
    }
}

/// Generalised advantage estimation over a time-major buffer of `n_envs`
/// columns. `bootstrap[i]` (γ·V of a truncated episode's terminal state) is
/// added to the reward; `dones[i]` cuts the recursion after step `i`;
/// `last_values` are V of the observations after the rollout.
#[allow(clippy::too_many_arguments)]
pub fn gae(
    rewards: &[f32],
    bootstrap: &[f32],
    values: &[f32],
    dones: &[bool],
    last_values: &[f32],
    n_envs: usize,
    gamma: f32,
    lambda: f32,
    reward_scale: f32,
    advantages: &mut [f32],
) {
    let n = rewards.len();
    let n_steps = n / n_envs;
    for (j, &last) in last_values.iter().enumerate().take(n_envs) {
        let mut next_adv = 0.0f32;
        let mut next_value = last;
        for t in (0..n_steps).rev() {
            let i = t * n_envs + j;
            let not_done = if dones[i] { 0.0 } else { 1.0 };
            // The bootstrap is a value, already in scaled-reward units.
            let r = rewards[i] * reward_scale + bootstrap[i];
            let delta = r + gamma * next_value * not_done - values[i];
            next_adv = delta + gamma * lambda * not_done * next_adv;
            advantages[i] = next_adv;
            next_value = values[i];
        }
    }
}

/// Normalises advantages to zero mean and unit (unbiased) standard
/// deviation, in f64: the one normalisation of PPO and of adaptation's
/// PPO step.
pub(crate) fn normalise_advantages(x: &mut [f32]) {
    let n = x.len() as f64;
    let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n;
    // SB3 uses torch's unbiased std.
    let var = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    let inv = 1.0 / (var.sqrt() + 1e-8);
    for v in x {
        *v = ((*v as f64 - mean) * inv) as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::MlpPolicy;

    #[test]
    fn gae_matches_hand_computation() {
        // One env, three steps, episode ends after step 1 (index 1).
        let r = [1.0, 2.0, 3.0];
        let v = [0.5, 0.25, 1.0];
        let dones = [false, true, false];
        let boot = [0.0, 0.0, 0.0];
        let (g, l) = (0.9f32, 0.8f32);
        let mut adv = [0.0; 3];
        gae(&r, &boot, &v, &dones, &[2.0], 1, g, l, 1.0, &mut adv);
        let d2 = 3.0 + g * 2.0 - 1.0;
        let a2 = d2;
        let d1 = 2.0 - 0.25; // done: no bootstrap from step 2
        let a1 = d1;
        let d0 = 1.0 + g * 0.25 - 0.5;
        let a0 = d0 + g * l * a1;
        for (x, y) in adv.iter().zip([a0, a1, a2]) {
            assert!((x - y).abs() < 1e-6, "{adv:?}");
        }
    }

    #[test]
    fn gae_adds_truncation_bootstrap_and_scales_rewards() {
        let mut adv = [0.0; 2];
        // Two envs, one step each; env 1 was truncated with γV(term) = 5.
        gae(
            &[10.0, 10.0],
            &[0.0, 5.0],
            &[0.0, 0.0],
            &[false, true],
            &[1.0, 100.0],
            2,
            0.5,
            1.0,
            0.1,
            &mut adv,
        );
        assert!((adv[0] - (1.0 + 0.5 * 1.0)).abs() < 1e-6);
        assert!((adv[1] - (1.0 + 5.0)).abs() < 1e-6);
    }

    fn mean_return(stats: &[IterStats]) -> f64 {
        let v: Vec<f64> = stats
            .iter()
            .map(|s| s.mean_return)
            .filter(|r| r.is_finite())
            .collect();
        v.iter().sum::<f64>() / v.len() as f64
    }

    #[test]
    fn short_run_learns_to_fly() {
        let cfg = PpoConfig::fast();
        let scenario = crate::sim::scenario::Scenario::shipped("default").unwrap();
        let iters = 40;
        let mut venv = VecEnv::new(scenario, cfg.n_envs, 1 << 40, 2);
        let mut ppo = Ppo::new(cfg.clone(), 7, (iters * cfg.rollout_len()) as u64);
        let stats: Vec<IterStats> = (0..iters).map(|_| ppo.iterate(&mut venv)).collect();
        let first = mean_return(&stats[..3]);
        let last = mean_return(&stats[iters - 5..]);
        // Random-ish flight scores a few hundred; flying to the target scores thousands.
        assert!(first < 1000.0, "first iterations already good? {first}");
        assert!(
            last > 3.0 * first && last > 2000.0,
            "no learning: first {first:.0}, last {last:.0}"
        );
        assert!(ppo.params.iter().all(|p| p.is_finite()));
        assert_eq!(ppo.env_steps, (iters * cfg.rollout_len()) as u64);
    }

    #[test]
    fn folding_a_new_normaliser_keeps_the_function() {
        let cfg = PpoConfig::sb3();
        let model = cfg.model();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut params = model.init::<f32, _>(0.0, &mut rng);
        let old = Normaliser::identity();
        let new = Normaliser::new(
            [0.1, -0.2, 0.0, 0.3, -0.1, 0.2, 0.05, -0.05],
            [0.04, 0.09, 0.01, 0.25, 0.3, 0.2, 0.1, 0.5],
            100,
        )
        .unwrap();
        let obs: Obs = [0.2, -0.1, 0.05, 0.3, -0.4, 0.5, 0.1, -0.2];
        let before = {
            let mut ws = MlpWorkspace::new();
            model
                .actor
                .forward_batch(model.split(&params).actor, &old.apply(&obs)[..], &mut ws)
                .to_vec()
        };
        let a_len = model.actor.n_params();
        fold_normaliser(&model.actor, &mut params[..a_len], &old, &new);
        let mut ws = MlpWorkspace::new();
        let after = model
            .actor
            .forward_batch(model.split(&params).actor, &new.apply(&obs)[..], &mut ws)
            .to_vec();
        for (b, a) in before.iter().zip(&after) {
            assert!((b - a).abs() < 1e-5, "{before:?} vs {after:?}");
        }
    }

    fn small(cfg: PpoConfig) -> PpoConfig {
        PpoConfig {
            n_envs: 8,
            n_steps: 32,
            batch_size: 64,
            threads: 1,
            ..cfg
        }
    }

    fn venv(cfg: &PpoConfig) -> VecEnv {
        let scenario = crate::sim::scenario::Scenario::shipped("default").unwrap();
        VecEnv::new(scenario, cfg.n_envs, 1 << 40, cfg.threads)
    }

    #[test]
    fn rollout_inputs_are_the_history_of_what_was_flown() {
        use crate::policy::history::{replay_inputs, RecordedStep};
        // Random early policies crash within the rollout, so lanes cross
        // episode ends and the first-step break; two streams alternate.
        let cfg = PpoConfig {
            history: 3,
            n_envs: 3,
            n_steps: 200,
            ..small(PpoConfig::fast())
        };
        let d = cfg.history_spec().input_dim();
        let mut venvs = [venv(&cfg), {
            let sc = crate::sim::scenario::Scenario::shipped("laggy").unwrap();
            VecEnv::new(sc, cfg.n_envs, 1 << 41, 1)
        }];
        let mut ppo = Ppo::new(cfg.clone(), 5, 0);
        let mut t_of = [vec![0u32; 3], vec![0u32; 3]];
        let mut episode = [vec![0u32; 3], vec![0u32; 3]];
        let mut ends = 0;
        for round in 0..4 {
            let k = round % 2;
            ppo.use_stream(k);
            ppo.collect(&mut venvs[k]);
            let (x, acts, dones) = (
                ppo.rollout_obs(),
                ppo.rollout_actions(),
                ppo.rollout_dones(),
            );
            for j in 0..3 {
                // The identity normaliser: stored inputs are the raw ones
                // (up to f32), observations first.
                let mut obs = Vec::new();
                let mut steps = Vec::new();
                for t in 0..cfg.n_steps {
                    let i = t * 3 + j;
                    let o: Obs = std::array::from_fn(|q| x[i * d + q] as f64);
                    obs.push(o);
                    steps.push((episode[k][j], t_of[k][j], [acts[2 * i], acts[2 * i + 1]]));
                    t_of[k][j] += 1;
                    if dones[i] {
                        t_of[k][j] = 0;
                        episode[k][j] += 1;
                        ends += 1;
                    }
                }
                // Replay this rollout's steps, preceded by nothing: the
                // first steps of a lane continuing an episode from the last
                // rollout are checked only after its next episode start.
                let first_start = steps.iter().position(|s| s.1 == 0).unwrap_or(steps.len());
                let replayed = replay_inputs(
                    cfg.history_spec(),
                    steps[first_start..].iter().zip(&obs[first_start..]).map(
                        |(&(episode, t, action), obs)| RecordedStep {
                            episode,
                            t,
                            obs,
                            action,
                        },
                    ),
                );
                let stored: Vec<f32> = (first_start..cfg.n_steps)
                    .flat_map(|t| &x[(t * 3 + j) * d..(t * 3 + j + 1) * d])
                    .copied()
                    .collect();
                assert_eq!(stored.len(), replayed.len());
                for (n, (&a, &r)) in stored.iter().zip(&replayed).enumerate() {
                    let r = r as f32;
                    assert!(
                        (a - r).abs() <= 1e-6 * r.abs().max(1.0),
                        "round {round} lane {j} input {n}: {a} vs {r}"
                    );
                }
            }
        }
        assert!(ends > 3, "the rollouts must cross episode ends ({ends})");
    }

    #[test]
    fn log_std_bound_anneals_to_its_final_value() {
        let run = |log_std_final| {
            let cfg = small(PpoConfig {
                log_std_init: -0.5,
                log_std_final,
                ..PpoConfig::fast()
            });
            let iters = 8;
            let mut v = venv(&cfg);
            let mut ppo = Ppo::new(cfg.clone(), 3, (iters * cfg.rollout_len()) as u64);
            let stats: Vec<IterStats> = (0..iters).map(|_| ppo.iterate(&mut v)).collect();
            stats.last().unwrap().std
        };
        // Free, the std barely moves from e^-0.5 in 8 iterations.
        let free = run(None);
        assert!(free.iter().all(|s| (s.ln() + 0.5).abs() < 0.1), "{free:?}");
        // Bounded, the last update ran at progress 7/8: bound −0.5 + (−2.5 + 0.5)·7/8.
        let cap = (-0.5f64 + (-2.5 + 0.5) * 7.0 / 8.0).exp();
        let bounded = run(Some(-2.5));
        assert!(
            bounded
                .iter()
                .all(|s| *s <= cap * (1.0 + 1e-6) && *s > 0.9 * cap),
            "{bounded:?} vs cap {cap}"
        );
    }

    #[test]
    fn target_kl_ends_the_update_early() {
        let run = |target_kl| {
            let cfg = small(PpoConfig {
                learning_rate: 1e-2,
                anneal_lr: false,
                target_kl,
                ..PpoConfig::fast()
            });
            let mut v = venv(&cfg);
            let mut ppo = Ppo::new(cfg, 5, 0);
            ppo.iterate(&mut v)
        };
        let full = run(None);
        assert_eq!(full.minibatches, 5 * 4);
        let stopped = run(Some(1e-4));
        assert!(
            (1..full.minibatches).contains(&stopped.minibatches),
            "{} minibatches",
            stopped.minibatches
        );
    }

    #[test]
    fn action_bound_loss_pulls_saturated_means_back() {
        // Actor output biases at +3: every mean far beyond the bound.
        let mean_after = |bound_coef| {
            let cfg = small(PpoConfig {
                bound_coef,
                ..PpoConfig::fast()
            });
            let mut ppo = Ppo::new(cfg.clone(), 9, 0);
            let last = ppo.model.actor.layers().len() - 1;
            let a_len = ppo.model.actor.n_params();
            let actor = &mut ppo.params[..a_len];
            ppo.model.actor.layer_mut(actor, last).b.fill(3.0);
            let mut v = venv(&cfg);
            for _ in 0..3 {
                ppo.iterate(&mut v);
            }
            let mut p = MlpPolicy::new(
                &ppo.model.actor,
                ppo.model.split(&ppo.params).actor,
                ppo.normaliser.clone(),
            );
            p.mean(&[0.0; OBS_DIM])
        };
        let free = mean_after(0.0);
        let bounded = mean_after(10.0);
        assert!(
            bounded.iter().zip(&free).all(|(b, f)| *b < f - 0.5),
            "bounded {bounded:?}, free {free:?}"
        );
    }

    #[test]
    fn advantage_normalisation_is_zero_mean_unit_std() {
        let mut x = [1.0f32, 2.0, 3.0, 4.0];
        normalise_advantages(&mut x);
        let mean: f32 = x.iter().sum::<f32>() / 4.0;
        let var: f32 = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / 3.0;
        assert!(mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-5);
    }
}
