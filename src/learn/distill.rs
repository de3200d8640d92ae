//! Distillation of the model-based AUTO controller into an MLP policy:
//! behaviour cloning on the teacher's own rollouts, then DAgger.
//!
//! A round rolls out the current mixture policy in a [`VecEnv`]: at every
//! step each env flies the teacher's action with probability β and the
//! student's deterministic action otherwise, and every visited observation
//! is labelled with the teacher's action. The labelled samples join one
//! aggregated data set (DAgger keeps every round's samples), and the student
//! is retrained on all of it. Round 0 (and the first `bc_rounds` rounds) use
//! β = 1: plain behaviour cloning on the teacher's own trajectories. Later
//! rounds use `β_k = beta0 · beta_decay^(k − bc_rounds)`, so the data moves
//! to the states the student itself reaches, including its own mistakes.
//!
//! **The teacher in shadow.** The teacher ([`ObsPilot`], the AUTO cascade
//! plus its CEM recovery planner) is stateful: a copy of the motor filter, a
//! warm-start plan and a random stream. Each env has its own teacher, reset
//! at each episode start, fed the same observations the student sees;
//! [`ObsPilot::label`] gives its action without assuming it is flown, and
//! [`ObsPilot::applied`] then reports the action that did drive the motors.
//! So off its own trajectory the motor-filter copy follows the motors that
//! were really commanded, and the planner re-plans from the true state each
//! step (its warm start is only a starting point of the search): the label
//! is what AUTO would do from that state. On its own trajectory (β = 1) the
//! labels are exactly its actions (tested).
//!
//! **Loss.** Weighted MSE between the actor's Gaussian mean and the label
//! ([`super::bc`], shape `e²`, saturation-aware); a label at an action bound with the mean beyond it costs
//! nothing, because flight clips the mean to [−1, 1] (the planner flies
//! bang-bang, and chasing ±1 exactly would waste capacity). Samples in
//! which the recovery planner is flying and samples early in an episode
//! (where every failure happens) can be weighted up.
//!
//! **Normaliser.** As in PPO: the observation statistics of the aggregated
//! data set are frozen into a [`Normaliser`] after the first round and every
//! `normalise_every` rounds, folded into the first layers
//! ([`fold_normaliser`]) so the networks' function is unchanged, and stored
//! with the policy.
//!
//! **Value head.** The critic is fitted to the discounted returns of the
//! rollouts (in PPO's scaled reward units, bootstrapped at time-limit
//! truncation), so `metafly train ppo --init` can fine-tune the result.
//!
//! **Cost.** Labelling is the expensive part (the planner runs a CEM search
//! during recoveries); it runs per env in parallel on the rayon pool, and
//! each env's labels depend only on its own teacher, so results are the same
//! for any thread count.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::bc::{BcLoss, BcShape};
use super::ppo::fold_normaliser;
use crate::control::ObsPilot;
use crate::nn::{clip_grad_norm, Activation, ActorCritic, Adam, AdamConfig, MlpWorkspace};
use crate::nn::{clip_unit, Real};
use crate::policy::history::{HistoryLanes, HistorySpec};
use crate::policy::normaliser::{Normaliser, RunningStats};
use crate::policy::MlpPolicy;
use crate::sim::scenario::Scenario;
use crate::sim::vec_env::{EpisodeEnd, EpisodeStats, VecEnv};
use crate::sim::{Action, Obs, ACT_DIM};

/// Errors of the distillation learner's configuration and inputs.
#[derive(Debug, thiserror::Error)]
pub enum DistillError {
    /// A hyper-parameter is out of range.
    #[error("invalid distillation configuration: {0}")]
    Config(String),
    /// The starting model does not fit.
    #[error("unusable starting model: {0}")]
    Model(String),
}

/// Hyper-parameters of [`Distiller`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DistillConfig {
    /// Parallel envs.
    pub n_envs: usize,
    /// Steps per env per round (a round labels `n_envs × round_steps` samples).
    pub round_steps: usize,
    /// Rounds flown by the teacher alone (β = 1: behaviour cloning).
    pub bc_rounds: usize,
    /// β of the first DAgger round (probability that a step flies the teacher).
    pub beta0: f64,
    /// β shrinks by this factor per DAgger round.
    pub beta_decay: f64,
    /// Minibatch gradient samples per collected sample: each round takes
    /// `replay · new samples / batch_size` minibatch steps, minibatches
    /// drawn uniformly from the whole aggregated data set.
    pub replay: f64,
    /// Minibatch size.
    pub batch_size: usize,
    /// Adam learning rate at the start.
    pub learning_rate: f64,
    /// The learning rate falls linearly to this fraction of the start over the run.
    pub lr_final_frac: f64,
    /// Adam ε.
    pub adam_eps: f64,
    /// L2 coefficient (Adam `weight_decay`).
    pub weight_decay: f64,
    /// Gradient-norm bound per network.
    pub max_grad_norm: f64,
    /// Hidden widths of actor and critic.
    pub hidden: Vec<usize>,
    /// Hidden activation.
    pub activation: Activation,
    /// Log standard deviation stored with the policy (not trained here; the
    /// exploration a PPO fine-tune starts with).
    pub log_std_init: f64,
    /// Loss weight of samples in which the teacher's recovery planner flies.
    pub recovery_weight: f64,
    /// Samples within this many steps of an episode start get `early_weight`.
    pub early_steps: u32,
    /// Loss weight of early samples (multiplies `recovery_weight`).
    pub early_weight: f64,
    /// A label at ±1 with the mean beyond it costs nothing (flight clips).
    pub saturation_aware: bool,
    /// Refit the normaliser from the data set after round 0 and every this
    /// many rounds (0 = only after round 0).
    pub normalise_every: usize,
    /// Past steps the student sees (`H` of [`crate::policy::history`]; 0 =
    /// memoryless, a `metafly-policy/1` file).
    pub history: usize,
    /// Also read the mean applied action (layout `drone2d-hist/2`,
    /// [`crate::policy::history`]); needs `history ≥ 1`.
    pub history_mean: bool,
    /// Also read the magnified target errors and velocities (layout
    /// `drone2d-hist/3`, [`crate::policy::history`]); needs `history_mean`.
    pub history_zoom: bool,
    /// Probability per step that an env's history is forgotten mid-episode,
    /// so that the student also flies well right after the companion resets
    /// it (a gap in the states, a hand-back).
    pub history_reset_prob: f64,
    /// Fit the critic to the rollouts' discounted returns.
    pub fit_value: bool,
    /// Discount of the value targets.
    pub gamma: f64,
    /// Reward scale of the value targets (PPO's `reward_scale`, so that a
    /// PPO fine-tune starts with a matching critic).
    pub reward_scale: f64,
}

impl Default for DistillConfig {
    fn default() -> Self {
        DistillConfig {
            n_envs: 64,
            round_steps: 250,
            bc_rounds: 1,
            beta0: 0.5,
            beta_decay: 0.5,
            replay: 8.0,
            batch_size: 512,
            learning_rate: 1e-3,
            lr_final_frac: 0.1,
            adam_eps: 1e-8,
            weight_decay: 0.0,
            max_grad_norm: 1.0,
            hidden: vec![128, 128],
            activation: Activation::Relu,
            log_std_init: -1.0,
            recovery_weight: 4.0,
            early_steps: 75,
            early_weight: 2.0,
            saturation_aware: true,
            normalise_every: 0,
            history: 0,
            history_mean: false,
            history_zoom: false,
            history_reset_prob: 0.0,
            fit_value: true,
            gamma: 0.99,
            reward_scale: 0.05,
        }
    }
}

impl DistillConfig {
    /// Samples labelled per round.
    pub fn round_len(&self) -> usize {
        self.n_envs * self.round_steps
    }

    /// Checks the values are usable.
    pub fn validate(&self) -> Result<(), DistillError> {
        let err = |m: String| Err(DistillError::Config(m));
        if self.n_envs == 0 || self.round_steps == 0 || self.batch_size == 0 {
            return err("n_envs, round_steps and batch_size must be positive".into());
        }
        for (k, v) in [
            ("replay", self.replay),
            ("learning_rate", self.learning_rate),
            ("adam_eps", self.adam_eps),
            ("max_grad_norm", self.max_grad_norm),
            ("recovery_weight", self.recovery_weight),
            ("early_weight", self.early_weight),
            ("reward_scale", self.reward_scale),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return err(format!("{k} must be positive and finite, got {v}"));
            }
        }
        for (k, v) in [
            ("beta0", self.beta0),
            ("beta_decay", self.beta_decay),
            ("lr_final_frac", self.lr_final_frac),
            ("gamma", self.gamma),
            ("history_reset_prob", self.history_reset_prob),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return err(format!("{k} must lie in [0, 1], got {v}"));
            }
        }
        if !(self.weight_decay >= 0.0 && self.weight_decay.is_finite()) {
            return err(format!(
                "weight_decay must be finite and >= 0, got {}",
                self.weight_decay
            ));
        }
        if !self.log_std_init.is_finite() {
            return err("log_std_init must be finite".into());
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return err("hidden widths must be positive".into());
        }
        if self.history > crate::policy::history::HISTORY_MAX {
            return err(format!(
                "history must be at most {}, got {}",
                crate::policy::history::HISTORY_MAX,
                self.history
            ));
        }
        if self.history_mean && self.history == 0 {
            return err("history_mean needs history >= 1".into());
        }
        if self.history_zoom && !self.history_mean {
            return err("history_zoom needs history_mean".into());
        }
        Ok(())
    }

    /// The history layout of the student's inputs.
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

    /// β of round `round` (0-based).
    pub fn beta(&self, round: usize) -> f64 {
        if round < self.bc_rounds {
            1.0
        } else {
            self.beta0 * self.beta_decay.powi((round - self.bc_rounds) as i32)
        }
    }
}

/// Mean squared error over the samples whose target is finite (a NaN
/// target is a return not known yet); writes ∂/∂v (0 for masked samples).
pub fn masked_value_loss<T: Real>(values: &[T], targets: &[T], d_values: &mut [T]) -> T {
    assert!(values.len() == targets.len() && d_values.len() == values.len());
    let n = targets.iter().filter(|t| t.is_finite()).count();
    if n == 0 {
        d_values.iter_mut().for_each(|d| *d = T::ZERO);
        return T::ZERO;
    }
    let inv = T::ONE / T::from_f64(n as f64);
    let mut loss = T::ZERO;
    for ((d, &v), &t) in d_values.iter_mut().zip(values).zip(targets) {
        if t.is_finite() {
            let e = v - t;
            loss += e * e;
            *d = T::from_f64(2.0) * e * inv;
        } else {
            *d = T::ZERO;
        }
    }
    loss * inv
}

/// The aggregated DAgger data set: every labelled sample of every round.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Dataset {
    /// Inputs per sample (the history layout's input dimension).
    pub dim: usize,
    /// The student's raw inputs (history features, unnormalised) the labels
    /// were made on, `dim` per sample.
    pub x: Vec<f64>,
    /// The teacher's actions (labels), in [−1, 1]².
    pub labels: Vec<Action>,
    /// Loss weights.
    pub weights: Vec<f32>,
    /// Discounted scaled return from the sample on (NaN until its episode ends).
    pub returns: Vec<f32>,
    /// The round each sample was collected in.
    pub round: Vec<u32>,
}

impl Dataset {
    /// An empty data set of `dim` inputs per sample.
    pub fn new(dim: usize) -> Dataset {
        Dataset {
            dim,
            ..Dataset::default()
        }
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.labels.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.labels.is_empty()
    }

    /// Sample `i`'s raw inputs.
    pub fn input(&self, i: usize) -> &[f64] {
        &self.x[i * self.dim..(i + 1) * self.dim]
    }

    /// Appends one sample with an unknown return; returns its index.
    pub fn push(&mut self, x: &[f64], label: Action, weight: f32, round: u32) -> usize {
        assert_eq!(x.len(), self.dim, "sample input length");
        self.x.extend_from_slice(x);
        self.labels.push(label);
        self.weights.push(weight);
        self.returns.push(f32::NAN);
        self.round.push(round);
        self.labels.len() - 1
    }

    /// Per-dimension statistics of every input held.
    pub fn obs_stats(&self) -> RunningStats {
        let mut s = RunningStats::new(self.dim);
        s.push_rows(&self.x);
        s
    }
}

/// Figures of one round, for progress bars and learning curves.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct RoundStats {
    /// Rounds done.
    pub round: usize,
    /// β the round flew with.
    pub beta: f64,
    /// Env steps so far.
    pub env_steps: u64,
    /// Episodes finished so far.
    pub episodes: u64,
    /// Episodes finished in this round.
    pub round_episodes: usize,
    /// Their mean return (NaN if none finished).
    pub mean_return: f64,
    /// Their mean length.
    pub mean_length: f64,
    /// Their failure fraction.
    pub failure_rate: f64,
    /// Fraction of this round's labels made by the recovery planner.
    pub recovery_fraction: f64,
    /// Fraction of this round's steps on which student and teacher differ
    /// by more than 0.1 in some action component.
    pub disagreement: f64,
    /// Samples in the aggregated data set.
    pub dataset: usize,
    /// Mean weighted BC loss over the round's minibatches.
    pub bc_loss: f64,
    /// Mean value loss over the round's minibatches.
    pub value_loss: f64,
    /// Learning rate of the round.
    pub learning_rate: f64,
    /// Minibatch steps of the round.
    pub minibatches: usize,
}

/// One env's running episode.
#[derive(Clone, Debug, Default)]
struct Pending {
    /// Data-set indices of the episode's samples and their env rewards.
    steps: Vec<(usize, f64)>,
}

/// The teachers and running episodes of one attached [`VecEnv`].
struct Stream {
    scenario: Scenario,
    teachers: Vec<ObsPilot>,
    pending: Vec<Pending>,
    ep_step: Vec<u32>,
    history: HistoryLanes,
}

impl Stream {
    fn start_episode(&mut self, j: usize, seed: u64) {
        if self.scenario.is_randomized() {
            self.teachers[j] = ObsPilot::new(&self.scenario.episode_params(seed));
        }
        self.teachers[j].reset();
        self.pending[j].steps.clear();
        self.ep_step[j] = 0;
        self.history.reset(j);
    }

    fn empty() -> Stream {
        Stream {
            scenario: Scenario::default(),
            teachers: Vec::new(),
            pending: Vec::new(),
            ep_step: Vec::new(),
            history: HistoryLanes::new(HistorySpec::NONE, 0),
        }
    }
}

/// The DAgger learner: student model, teacher copies, aggregated data.
pub struct Distiller {
    /// Configuration.
    pub cfg: DistillConfig,
    /// Architecture.
    pub model: ActorCritic,
    /// Flat parameters `[actor | log_std | critic]`.
    pub params: Vec<f32>,
    /// The frozen normaliser applied to every network input.
    pub normaliser: Normaliser,
    /// Every labelled sample so far.
    pub data: Dataset,
    /// Env steps collected so far.
    pub env_steps: u64,
    /// Episodes finished so far.
    pub episodes: u64,
    /// Rounds done.
    pub round: usize,
    streams: Vec<Stream>,
    adam_actor: Adam<f32>,
    adam_critic: Adam<f32>,
    rng: ChaCha8Rng,
    total_steps: u64,
    ws_actor: MlpWorkspace<f32>,
    ws_critic: MlpWorkspace<f32>,
}

/// What one env's teacher said at one step.
#[derive(Clone, Copy, Debug, Default)]
struct Label {
    action: Action,
    recovering: bool,
}

impl Distiller {
    /// A fresh student (orthogonal init, identity normaliser);
    /// `total_steps` sets the learning-rate schedule.
    pub fn new(cfg: DistillConfig, seed: u64, total_steps: u64) -> Result<Self, DistillError> {
        cfg.validate()?;
        let model = cfg.model();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let params = model.init::<f32, _>(cfg.log_std_init, &mut rng);
        let normaliser = Normaliser::identity_dim(cfg.history_spec().input_dim());
        Self::from_parts(cfg, model, params, normaliser, seed, total_steps)
    }

    /// A learner continuing from a given model (it must have a critic).
    pub fn from_parts(
        cfg: DistillConfig,
        model: ActorCritic,
        params: Vec<f32>,
        normaliser: Normaliser,
        seed: u64,
        total_steps: u64,
    ) -> Result<Self, DistillError> {
        cfg.validate()?;
        if model.critic.is_none() {
            return Err(DistillError::Model("it has no critic".into()));
        }
        if params.len() != model.n_params() {
            return Err(DistillError::Model(format!(
                "{} parameters for a model of {}",
                params.len(),
                model.n_params()
            )));
        }
        let d = cfg.history_spec().input_dim();
        if model.actor.inputs() != d || normaliser.dim() != d {
            return Err(DistillError::Model(format!(
                "it takes {} inputs, a history of {} steps needs {d}",
                model.actor.inputs(),
                cfg.history
            )));
        }
        let adam = |n| {
            Adam::new(
                n,
                AdamConfig {
                    lr: cfg.learning_rate,
                    eps: cfg.adam_eps,
                    weight_decay: cfg.weight_decay,
                    ..AdamConfig::default()
                },
            )
        };
        let adam_actor = adam(model.actor.n_params());
        let adam_critic = adam(model.critic.as_ref().map_or(0, |c| c.n_params()));
        Ok(Distiller {
            model,
            params,
            normaliser,
            data: Dataset::new(d),
            env_steps: 0,
            episodes: 0,
            round: 0,
            streams: Vec::new(),
            adam_actor,
            adam_critic,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x6461_6767_6572),
            total_steps,
            ws_actor: MlpWorkspace::new(),
            ws_critic: MlpWorkspace::new(),
            cfg,
        })
    }

    /// The deterministic flight policy of the current student.
    pub fn policy(&self) -> MlpPolicy {
        MlpPolicy::with_history(
            &self.model.actor,
            &self.params[self.model.actor_range()],
            self.normaliser.clone(),
            self.cfg.history_spec(),
        )
    }

    /// Starts teachers (one per env, on the true dynamics of `venv`'s
    /// scenario) on the running episodes of a fresh `venv` and returns the
    /// stream index to collect it with; [`Distiller::collect`] keeps them in
    /// step afterwards. Attach several `VecEnv`s for a curriculum.
    pub fn attach(&mut self, venv: &VecEnv) -> usize {
        assert_eq!(venv.len(), self.cfg.n_envs, "VecEnv size must equal n_envs");
        let n = venv.len();
        let scenario = venv.scenario().clone();
        let mut st = Stream {
            teachers: (0..n).map(|_| ObsPilot::new(&scenario.params)).collect(),
            scenario,
            pending: vec![Pending::default(); n],
            ep_step: vec![0; n],
            history: HistoryLanes::new(self.cfg.history_spec(), n),
        };
        for j in 0..n {
            st.start_episode(j, venv.episode_seed(j));
        }
        self.streams.push(st);
        self.streams.len() - 1
    }

    /// The weight of a sample `t` steps into its episode.
    fn weight(&self, t: u32, recovering: bool) -> f32 {
        let mut w = 1.0;
        if recovering {
            w *= self.cfg.recovery_weight;
        }
        if t < self.cfg.early_steps {
            w *= self.cfg.early_weight;
        }
        w as f32
    }

    /// One round of rollouts in `venv` (attached as `stream`) with teacher
    /// probability `beta`: every visited observation is labelled by its
    /// env's teacher and added to the data set. Returns the finished
    /// episodes' statistics, the recovery fraction and the disagreement
    /// fraction.
    pub fn collect(
        &mut self,
        venv: &mut VecEnv,
        stream: usize,
        beta: f64,
    ) -> (Vec<EpisodeStats>, f64, f64) {
        let n = self.cfg.n_envs;
        assert_eq!(venv.len(), n, "VecEnv size must equal n_envs");
        let mut st = std::mem::replace(&mut self.streams[stream], Stream::empty());
        let round = self.round as u32;
        let mut finished = Vec::new();
        let mut labels = vec![Label::default(); n];
        let mut executed: Vec<Action> = vec![[0.0; 2]; n];
        let d = self.cfg.history_spec().input_dim();
        let mut raw = Vec::with_capacity(n * d);
        let mut x = vec![0.0f32; n * d];
        let mut term_raw = vec![0.0; d];
        let (mut recov, mut disagree) = (0usize, 0usize);
        let gamma = self.cfg.gamma;
        for _ in 0..self.cfg.round_steps {
            let obs: Vec<Obs> = venv.obs().to_vec();
            st.teachers
                .par_iter_mut()
                .zip(obs.par_iter())
                .zip(labels.par_iter_mut())
                .for_each(|((t, o), l)| {
                    l.action = t.label(o);
                    l.recovering = t.recovering();
                });
            // Student means for all envs in one batch (only needed when
            // some step may fly the student, but always cheap).
            st.history.features(&obs, &mut raw);
            self.normaliser.apply_flat(&raw, &mut x);
            let means = self.model.actor.forward_batch(
                &self.params[self.model.actor_range()],
                &x,
                &mut self.ws_actor,
            );
            for j in 0..n {
                let student: Action = [clip_unit(means[2 * j]), clip_unit(means[2 * j + 1])];
                let l = labels[j];
                if (student[0] - l.action[0]).abs() > 0.1 || (student[1] - l.action[1]).abs() > 0.1
                {
                    disagree += 1;
                }
                let teacher_flies = beta >= 1.0 || (beta > 0.0 && self.rng.random::<f64>() < beta);
                executed[j] = if teacher_flies { l.action } else { student };
                recov += l.recovering as usize;
            }
            for j in 0..n {
                st.teachers[j].applied(executed[j]);
                let w = self.weight(st.ep_step[j], labels[j].recovering);
                let idx = self
                    .data
                    .push(&raw[j * d..(j + 1) * d], labels[j].action, w, round);
                st.pending[j].steps.push((idx, 0.0));
            }
            st.history.push(&obs, &executed);
            for j in 0..n {
                // The first step spans the throw and fall: not a control
                // period (see crate::policy::history).
                if st.ep_step[j] == 0 {
                    st.history.reset(j);
                }
            }
            if self.cfg.history_reset_prob > 0.0 {
                for j in 0..n {
                    if self.rng.random::<f64>() < self.cfg.history_reset_prob {
                        st.history.reset(j);
                    }
                }
            }
            venv.step(&executed);
            for j in 0..n {
                let r = venv.rewards()[j];
                if let Some(last) = st.pending[j].steps.last_mut() {
                    last.1 = r;
                }
                st.ep_step[j] += 1;
                if venv.done(j) {
                    // Value target: discounted scaled return, bootstrapped
                    // from the critic at a time-limit cut (as PPO does).
                    let mut g = match venv.terminal_obs(j) {
                        Some(term) if venv.truncated()[j] => {
                            st.history.lane(j).features(term, &mut term_raw);
                            self.value(&term_raw)
                        }
                        _ => 0.0,
                    };
                    for &(idx, r) in st.pending[j].steps.iter().rev() {
                        g = r * self.cfg.reward_scale + gamma * g;
                        self.data.returns[idx] = g as f32;
                    }
                    st.start_episode(j, venv.episode_seed(j));
                }
            }
            finished.extend_from_slice(venv.finished());
        }
        self.streams[stream] = st;
        let steps = (n * self.cfg.round_steps) as u64;
        self.env_steps += steps;
        self.episodes += finished.len() as u64;
        (
            finished,
            recov as f64 / steps as f64,
            disagree as f64 / steps as f64,
        )
    }

    /// The critic's value of raw inputs (history features; scaled reward
    /// units).
    pub fn value(&mut self, raw: &[f64]) -> f64 {
        let mut x = vec![0.0f32; raw.len()];
        self.normaliser.apply_into(raw, &mut x);
        let critic = self.model.critic.as_ref().expect("critic");
        let p = &self.params[self.model.critic_range().expect("critic")];
        critic.forward_batch(p, &x, &mut self.ws_critic)[0] as f64
    }

    /// Freezes the data set's observation statistics into a new normaliser
    /// and folds the change into the first layers (function unchanged).
    pub fn refit_normaliser(&mut self) {
        if self.data.len() < 2 {
            return;
        }
        let Ok(new) = Normaliser::from_stats(&self.data.obs_stats()) else {
            return;
        };
        let old = std::mem::replace(&mut self.normaliser, new);
        let a = self.model.actor_range();
        fold_normaliser(
            &self.model.actor,
            &mut self.params[a],
            &old,
            &self.normaliser,
        );
        if let (Some(c), Some(r)) = (&self.model.critic, self.model.critic_range()) {
            fold_normaliser(c, &mut self.params[r], &old, &self.normaliser);
        }
        // The first layers' moments refer to the old parameterisation.
        self.adam_actor.reset();
        self.adam_critic.reset();
    }

    /// The learning rate at the current point of the run.
    pub fn learning_rate(&self) -> f64 {
        let progress = if self.total_steps == 0 {
            1.0
        } else {
            (self.env_steps as f64 / self.total_steps as f64).clamp(0.0, 1.0)
        };
        let f = self.cfg.lr_final_frac;
        self.cfg.learning_rate * (1.0 - (1.0 - f) * progress)
    }

    /// `updates` minibatch steps on the aggregated data set (minibatches
    /// drawn uniformly with replacement); returns the mean BC and value
    /// losses.
    pub fn train(&mut self, updates: usize) -> (f64, f64) {
        if self.data.is_empty() || updates == 0 {
            return (0.0, 0.0);
        }
        let lr = self.learning_rate();
        self.adam_actor.config.lr = lr;
        self.adam_critic.config.lr = lr;
        let m = self.cfg.batch_size;
        let n = self.data.len();
        let mut idx = vec![0usize; m];
        let d = self.data.dim;
        let mut mb_obs = vec![0.0f32; m * d];
        let mut mb_lab = vec![0.0f32; m * ACT_DIM];
        let mut mb_w = vec![0.0f32; m];
        let mut mb_ret = vec![0.0f32; m];
        let mut d_means = vec![0.0f32; m * ACT_DIM];
        let mut d_values = vec![0.0f32; m];
        let mut g_actor = vec![0.0f32; self.model.actor.n_params()];
        let critic = self.model.critic.clone().expect("critic");
        let mut g_critic = vec![0.0f32; critic.n_params()];
        let (mut bc_sum, mut vl_sum) = (0.0, 0.0);
        let fit_value = self.cfg.fit_value;
        let bc = BcLoss::new(BcShape::Squared).saturation_aware(self.cfg.saturation_aware);
        let max_norm = self.cfg.max_grad_norm;
        for _ in 0..updates {
            for i in idx.iter_mut() {
                *i = self.rng.random_range(0..n);
            }
            for (k, &i) in idx.iter().enumerate() {
                self.normaliser
                    .apply_into(self.data.input(i), &mut mb_obs[k * d..(k + 1) * d]);
                mb_lab[k * ACT_DIM..(k + 1) * ACT_DIM].copy_from_slice(&self.data.labels[i]);
                mb_w[k] = self.data.weights[i];
                mb_ret[k] = self.data.returns[i];
            }
            let ar = self.model.actor_range();
            let cr = self.model.critic_range().expect("critic");
            let (head, tail) = self.params.split_at_mut(cr.start);
            let actor_p = &mut head[ar];
            let critic_p = tail;
            let actor = &self.model.actor;
            let (ws_a, ws_c) = (&mut self.ws_actor, &mut self.ws_critic);
            let (adam_a, adam_c) = (&mut self.adam_actor, &mut self.adam_critic);
            let (mb_obs, mb_lab, mb_w, mb_ret) = (&mb_obs, &mb_lab, &mb_w, &mb_ret);
            let (d_means, d_values) = (&mut d_means, &mut d_values);
            let (g_actor, g_critic) = (&mut g_actor, &mut g_critic);
            let critic = &critic;
            let actor_side = move || {
                let means = actor.forward_batch(actor_p, mb_obs, ws_a);
                let l = bc.eval(means, mb_lab, Some(mb_w), d_means);
                g_actor.iter_mut().for_each(|g| *g = 0.0);
                actor.backward_batch(actor_p, ws_a, d_means, g_actor, None);
                clip_grad_norm(g_actor, max_norm);
                adam_a.step(actor_p, g_actor);
                l
            };
            let critic_side = move || {
                if !fit_value {
                    return 0.0;
                }
                let values = critic.forward_batch(critic_p, mb_obs, ws_c);
                let l = masked_value_loss(values, mb_ret, d_values);
                g_critic.iter_mut().for_each(|g| *g = 0.0);
                critic.backward_batch(critic_p, ws_c, d_values, g_critic, None);
                clip_grad_norm(g_critic, max_norm);
                adam_c.step(critic_p, g_critic);
                l as f64
            };
            let (bl, vl) = rayon::join(actor_side, critic_side);
            bc_sum += bl;
            vl_sum += vl;
        }
        (bc_sum / updates as f64, vl_sum / updates as f64)
    }

    /// One DAgger round: collect from every attached `VecEnv` (stream `k`
    /// is `venvs[k]`) with this round's β, refit the normaliser when due,
    /// retrain on the aggregated data.
    pub fn round(&mut self, venvs: &mut [VecEnv]) -> RoundStats {
        assert_eq!(venvs.len(), self.streams.len(), "one VecEnv per stream");
        let beta = self.cfg.beta(self.round);
        let before = self.data.len();
        let mut finished = Vec::new();
        let (mut recovery_fraction, mut disagreement) = (0.0, 0.0);
        let streams = venvs.len() as f64;
        for (k, v) in venvs.iter_mut().enumerate() {
            let (f, r, d) = self.collect(v, k, beta);
            finished.extend(f);
            recovery_fraction += r / streams;
            disagreement += d / streams;
        }
        let due = self.round == 0
            || (self.cfg.normalise_every > 0
                && self.round.is_multiple_of(self.cfg.normalise_every));
        if due {
            self.refit_normaliser();
        }
        let new = self.data.len() - before;
        let updates = ((self.cfg.replay * new as f64) / self.cfg.batch_size as f64).ceil() as usize;
        let learning_rate = self.learning_rate();
        let (bc_loss, value_loss) = self.train(updates);
        self.round += 1;
        let k = finished.len();
        let kk = k.max(1) as f64;
        let nan_if_none = |v: f64| if k == 0 { f64::NAN } else { v };
        RoundStats {
            round: self.round,
            beta,
            env_steps: self.env_steps,
            episodes: self.episodes,
            round_episodes: k,
            mean_return: nan_if_none(finished.iter().map(|e| e.ret).sum::<f64>() / kk),
            mean_length: nan_if_none(finished.iter().map(|e| e.len as f64).sum::<f64>() / kk),
            failure_rate: nan_if_none(
                finished
                    .iter()
                    .filter(|e| !matches!(e.end, EpisodeEnd::TimeLimit))
                    .count() as f64
                    / kk,
            ),
            recovery_fraction,
            disagreement,
            dataset: self.data.len(),
            bc_loss,
            value_loss,
            learning_rate,
            minibatches: updates,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::eval::evaluate_policy;
    use crate::learn::bc::tests::fd_check;
    use crate::learn::eval::evaluate;
    use crate::policy::Policy;
    use crate::sim::params::TaskParams;
    use crate::sim::OBS_DIM;

    #[test]
    fn masked_value_loss_skips_unknown_returns() {
        let v = [0.5, -1.0, 2.0, 0.0];
        let t = [1.0, f64::NAN, 0.5, 0.25];
        let mut d = [0.0; 4];
        let l = masked_value_loss(&v, &t, &mut d);
        assert!((l - (0.25 + 2.25 + 0.0625) / 3.0).abs() < 1e-15);
        assert_eq!(d[1], 0.0);
        fd_check(|x| masked_value_loss(x, &t, &mut [0.0; 4]), &v, &d);
    }

    fn tiny_cfg() -> DistillConfig {
        DistillConfig {
            n_envs: 8,
            round_steps: 100,
            hidden: vec![32, 32],
            ..DistillConfig::default()
        }
    }

    fn venv(cfg: &DistillConfig, base: u64) -> VecEnv {
        VecEnv::new(Scenario::default(), cfg.n_envs, base, 1)
    }

    /// Records what the wrapped pilot did.
    struct Recorder {
        pilot: ObsPilot,
        actions: Vec<Action>,
    }

    impl Policy for Recorder {
        fn act(&mut self, obs: &Obs) -> Action {
            let a = self.pilot.act(obs);
            self.actions.push(a);
            a
        }
    }

    /// With β = 1 the student never flies: each env's labels must be the
    /// actions the AUTO pilot takes flying that episode alone, including
    /// the planner's recoveries.
    #[test]
    fn shadow_labels_equal_the_teachers_own_actions() {
        let cfg = DistillConfig {
            round_steps: 160,
            ..tiny_cfg()
        };
        // Seeds 1036-1043 include throws the planner has to recover.
        let base = 1036;
        let mut v = venv(&cfg, base);
        let mut d = Distiller::new(cfg.clone(), 1, 1).unwrap();
        d.attach(&v);
        let (_, recovery, _) = d.collect(&mut v, 0, 1.0);
        assert!(recovery > 0.0, "the planner must take part");
        let p = TaskParams::default();
        for j in 0..cfg.n_envs {
            let mut rec = Recorder {
                pilot: ObsPilot::new(&p),
                actions: Vec::new(),
            };
            let seed = base + j as u64;
            evaluate_policy(&mut rec, &p, seed..seed + 1, |r| r.pilot.reset());
            // Env j's samples are every n_envs-th, in time order.
            let labels: Vec<Action> = d
                .data
                .labels
                .iter()
                .skip(j)
                .step_by(cfg.n_envs)
                .copied()
                .collect();
            let k = rec.actions.len().min(labels.len());
            assert!(k > 20);
            assert_eq!(&labels[..k], &rec.actions[..k], "env {j}");
        }
    }

    /// Off its own trajectory the motor-filter copy must follow what was
    /// flown: with motor lag, whenever the cascade flies, the shadow's label
    /// is the action of a cascade that heard exactly the flown actions.
    #[test]
    fn shadow_teacher_tracks_the_motors_the_student_drove() {
        use crate::control::obs_pilot::state_from_obs;
        use crate::control::{Cascade, Controller};
        let mut p = TaskParams::default();
        p.dynamics.motor_lag_s = 0.08;
        let mut shadow = ObsPilot::new(&p);
        shadow.reset();
        let mut reference = Cascade::new(&p);
        Controller::reset(&mut reference, &p);
        let mut env = crate::sim::env::Env::new(p);
        let mut obs = env.reset_seeded(7);
        let (mut compared, mut differed) = (0, 0);
        for t in 0..200 {
            let label = shadow.label(&obs);
            if !shadow.recovering() && t > 0 {
                let (s, target) = state_from_obs(&obs, p.mdp.box_size);
                assert_eq!(label, reference.clone().act(&s, target), "step {t}");
                compared += 1;
            }
            // A student that flies something else: a damped copy plus a wobble.
            let flown: Action = [
                (0.7 * label[0] + 0.2 * (t as f32 * 0.3).sin()).clamp(-1.0, 1.0),
                (0.7 * label[1] - 0.1).clamp(-1.0, 1.0),
            ];
            differed += (flown != label) as usize;
            shadow.applied(flown);
            reference.applied(flown);
            let r = env.step(flown);
            obs = r.obs;
            if r.done {
                break;
            }
        }
        assert!(compared > 50 && differed > 50, "{compared} {differed}");
    }

    /// Why an observation-only student falls short of its teacher: the
    /// planner's warm-start plan is memory. The same AUTO with its plan
    /// dropped before every step (labels a function of the state alone)
    /// loses recoverable throws the real one saves.
    #[test]
    fn the_planners_memory_saves_throws_a_memoryless_teacher_loses() {
        let p = TaskParams::default();
        let fails = |memoryless: bool| {
            let mut pilot = ObsPilot::new(&p);
            let mut env = crate::sim::env::Env::new(p);
            let mut failed = Vec::new();
            // Seeds with the hard recoveries (1046, 1092) among them.
            for seed in 1040..1100 {
                pilot.reset();
                let mut obs = env.reset_seeded(seed);
                loop {
                    if memoryless {
                        pilot.forget_plan();
                    }
                    let r = env.step(pilot.act(&obs));
                    obs = r.obs;
                    if r.done {
                        if r.failure.is_some() {
                            failed.push(seed);
                        }
                        break;
                    }
                }
            }
            failed
        };
        let (with, without) = (fails(false), fails(true));
        assert!(
            without.len() > with.len() && with.iter().all(|s| without.contains(s)),
            "with memory {with:?}, memoryless {without:?}"
        );
    }

    #[test]
    fn dagger_aggregates_every_round_and_relabels_student_states() {
        let cfg = DistillConfig {
            beta0: 0.0,
            round_steps: 60,
            ..tiny_cfg()
        };
        let mut v = venv(&cfg, crate::learn::seeds::training_base(0));
        let mut d = Distiller::new(cfg.clone(), 2, 100_000).unwrap();
        d.attach(&v);
        let s0 = d.round(std::slice::from_mut(&mut v));
        assert_eq!(s0.beta, 1.0);
        let first = d.data.clone();
        assert_eq!(first.len(), cfg.round_len());
        // The frozen normaliser holds the data set's statistics.
        let st = first.obs_stats();
        for i in 0..OBS_DIM {
            assert!((d.normaliser.mean()[i] - st.mean()[i]).abs() < 1e-12);
        }
        let s1 = d.round(std::slice::from_mut(&mut v));
        assert_eq!(s1.beta, 0.0);
        assert_eq!(d.data.len(), 2 * cfg.round_len());
        // Round 0's samples are kept as they were.
        assert_eq!(d.data.x[..first.x.len()], first.x[..]);
        assert_eq!(d.data.labels[..first.len()], first.labels[..]);
        assert!(d.data.round[first.len()..].iter().all(|&r| r == 1));
        // Round 1 flew the (barely trained) student, whose actions differ
        // from the labels on its states.
        assert!(s1.disagreement > 0.0);
        // Finished episodes have their returns; weights follow the rule.
        assert!(d.data.returns.iter().any(|r| r.is_finite()));
        assert!(d.data.weights.iter().all(|&w| w >= 1.0));
        assert!(d.data.weights.iter().any(|&w| w > 2.0));
    }

    #[test]
    fn a_tiny_distillation_improves_the_return() {
        let cfg = DistillConfig {
            n_envs: 16,
            round_steps: 125,
            ..tiny_cfg()
        };
        let total = 8 * cfg.round_len() as u64;
        let mut v = venv(&cfg, crate::learn::seeds::training_base(0));
        let mut d = Distiller::new(cfg.clone(), 3, total).unwrap();
        d.attach(&v);
        let p = TaskParams::default();
        let before = evaluate(&mut d.policy(), |_| p, 5000, 30).0;
        while d.env_steps < total {
            d.round(std::slice::from_mut(&mut v));
        }
        let after = evaluate(&mut d.policy(), |_| p, 5000, 30).0;
        assert!(
            after.mean_return > before.mean_return + 2000.0,
            "{} -> {}",
            before.mean_return,
            after.mean_return
        );
    }

    #[test]
    fn refuses_bad_configuration_and_models() {
        let bad = DistillConfig {
            beta0: 1.5,
            ..DistillConfig::default()
        };
        assert!(matches!(bad.validate(), Err(DistillError::Config(m)) if m.contains("beta0")));
        let mut model = DistillConfig::default().model();
        model.critic = None;
        let n = model.n_params();
        let e = Distiller::from_parts(
            DistillConfig::default(),
            model,
            vec![0.0; n],
            Normaliser::identity(),
            0,
            1,
        );
        assert!(matches!(e, Err(DistillError::Model(_))));
    }
}
