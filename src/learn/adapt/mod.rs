//! On-site few-shot adaptation: the inner loop of the paper's Algorithm 2
//! run on a vehicle (or the in-process SITL core), sans-IO.
//!
//! # API
//!
//! ```text
//! let mut ad = Adapter::new(&policy_file, &demos, AdaptConfig::default(), seed)?;
//! for k in 0..ad.config().steps {
//!     let sampler = ad.sampler(seed_k);      // a Policy: fly it, record Segments
//!     let segments: Vec<Segment> = fly(sampler);
//!     let report = ad.inner_step(&segments)?; // D update, PPO on −log D, BC
//! }
//! let adapted: PolicyFile = ad.policy();     // deterministic in flight
//! match choose(&eval(original), &eval(adapted)) { Choice::Original => .., Choice::Adapted => .. }
//! ```
//!
//! The [`Adapter`] never flies anything: the caller (the companion in
//! `metafly adapt`, or [`collect_offline`] / [`adapt_offline`] here) flies a
//! [`Sampler`] and hands back [`Segment`]s, contiguous pieces of flight each
//! ending either in a failure ([`SegmentEnd::Terminal`], absorbing: no value
//! after it) or anything else ([`SegmentEnd::Truncated`]: time limit, safety
//! hand-back to AUTO, link loss, the end of the data budget; the learner
//! bootstraps from the critic's value of `last_obs`).
//!
//! # Actions: what is flown is what is recorded
//!
//! [`Sampler::act`] returns `clip(μ(s) + σ ε, −1, 1)`: the policy's Gaussian
//! sample clipped to the action bounds, so it honours the [`Policy`] contract
//! wherever it is flown (the companion's `action_to_thrust` clamps too, the
//! in-process env does not). `Segment::actions` must hold exactly what `act`
//! returned. The learner uses the exact likelihood of such a clipped
//! ("censored") Gaussian: a density inside (−1, 1), and the probability mass
//! `Φ((μ − 1)/σ)` (resp. `Φ((−1 − μ)/σ)`) for a component at the bound
//! (Fujita & Maeda 2018, clipped action policy gradient). Recording the raw
//! unclipped sample instead would need a side channel past the companion's
//! `Step` event, and training on the clipped value with the plain density
//! would bias the importance ratios exactly where the policy saturates (the
//! recovery after the throw).
//!
//! # One inner step
//!
//! Algorithm 2's inner iteration is: imitate E_s (line 10), roll out, train
//! `D_s` (line 11), update π_s on `D_s`'s score (line 12). Here
//! [`Adapter::new`] runs line 10 of the first iteration (the first rollout
//! already flies the behaviour-cloned policy, at no flight cost) and
//! [`Adapter::inner_step`] runs, on the rollout it is given:
//!
//! 1. **discriminator** (line 11): `disc.disc_steps` minibatch steps of
//!    eq. (2) ([`super::gail`]) of demo pairs against rollout pairs; the
//!    discriminator is pretrained in [`Adapter::new`] on demo pairs against
//!    the *unadapted policy's own noisy actions at the demo states* (free:
//!    no flight needed), so it already tells the expert's actions from the
//!    meta-policy's when the first rollout arrives;
//! 2. **PPO on the GAIL reward** (line 12): `r = −log D(s, a)` on every
//!    rollout pair, `critic_warmup_epochs` value-only epochs (the policy
//!    file's critic was fitted to the env reward), GAE(γ, λ), then
//!    `ppo_epochs` epochs of the clipped surrogate in minibatches, critic
//!    regression and a behaviour-cloning term `bc_weight · Huber(μ(s_E) −
//!    a_E)` on a demo minibatch in the same gradient (PPO's own minibatch
//!    update, [`super::ppo_update`], with the censored likelihood and the
//!    trainable-parameter mask, on one thread);
//! 3. **line 10 of the next iteration**: `bc_steps` Adam steps of
//!    behaviour cloning on the demos.
//!
//! **What adapts** ([`Trainable`], default [`Trainable::Auto`]: for a
//! memoryless policy [`Trainable::InOutBiases`], for a history policy
//! [`Trainable::Biases`], see below):
//! only the actor's first- and output-layer biases; log σ and the critic
//! learn freely. 3600 rollout pairs cannot move a 4,866-parameter actor
//! usefully, and cloning a few AUTO episodes into all its weights destroys
//! the meta-policy's recovery from the throw (measured in
//! `docs/adaptation.md`: 67.5 % of AUTO's return against 86.8 % with the
//! biases). What a heavier, weaker-motored or windy vehicle changes is
//! mostly offsets — motor trims (output biases) and how the state is read,
//! e.g. the tilt held against wind (first-layer biases). The
//! behaviour-cloning loss is Huber ([`super::bc`], threshold `bc_huber`),
//! so AUTO's few large, saturated recovery actions do not dominate the fit
//! of those offsets. Measured honestly: on the held-out scenarios the PPO
//! step on `−log D` adds nothing over discriminator + behaviour cloning
//! (86.7 vs 86.8 % of AUTO on average); it is kept because it is the GAIL inner loop the
//! issue specifies and costs 0.3 s.
//!
//! # Policies with a history
//!
//! A `metafly-policy/2` policy reads `[o_t | Δo_k, a_{t−k}]`
//! ([`crate::policy::history`]), and every input the learner trains on is
//! the one the policy saw (or, for a demonstration, would have seen):
//!
//! * **Flight**: the [`Sampler`] keeps the policy's [`crate::policy::History`]
//!   exactly as [`MlpPolicy`] does (`reset`, `history_break`), pushing the
//!   action it flew, and **records** the input it used
//!   ([`Sampler::last_input`]) rather than having the learner rebuild it:
//!   in flight the companion resets the history for reasons no segment
//!   shows (a lost state, a mode change, servo outputs that stopped
//!   following), and a segment's first state may sit inside a history that
//!   began before it (one lost state splits a segment but not the
//!   history). Segments carry these as [`Segment::inputs`], and a truncated
//!   end the input at `last_obs` had the flight gone on
//!   ([`Sampler::input_at`]) for the critic's bootstrap. Offline,
//!   [`collect_offline`] copies them from the sampler (reset per episode,
//!   broken after the throw step, as evaluation does); over MAVLink,
//!   `metafly adapt`'s collector mirrors the sampler's history from the
//!   companion's `Step` events, which report each reset.
//! * **Checked, not trusted**: [`Adapter::inner_step`] refuses
//!   ([`AdaptError::BadSegment`]) a history policy's segment without
//!   inputs, and any row that does not start with its observation or whose
//!   history is neither empty nor the previous row's shifted by the
//!   previous step of the segment: inputs that belong to other steps are
//!   never trained on.
//! * **Demonstrations** are sequences: their inputs are rebuilt by
//!   [`crate::policy::history::replay_inputs`] (history broken after `t =
//!   0`). Rebuilding is exact only if every episode's pairs are contiguous
//!   and run `t = 0, 1, …` without a gap; [`check_demos_for_history`]
//!   refuses anything else ([`AdaptError::DemoHistory`], naming the pair
//!   and the field).
//! * **Normalisation**: the policy's `8 + 10H`-dim normaliser normalises
//!   the inputs for actor and critic; the discriminator reads the raw
//!   observation of each pair (the first 8 dims), as in [`super::gail`].
//! * The adapted file is `metafly-policy/2` with the input's history.
//!
//! **What adapts for a history policy**: every bias ([`Trainable::Biases`]).
//! Measured on the 8-step stand-in (88-128-128-2 ReLU) on heavy, laggy and
//! weak-rear-motor, K = 5, three adaptation seeds, validation episodes
//! 5000–5199 (`docs/adaptation.md`): failures 12.8 % before, 10.9 % with the
//! first- and output-layer biases, 10.3 % with all biases (and a higher
//! return in 9 of 9 runs); the last layer or all weights make failures
//! worse. The margin is small (about one episode in 200) but the same on
//! every seed. Memoryless policies keep [`Trainable::InOutBiases`], which
//! is what was measured for them.
//!
//! # Divergence
//!
//! After an update the adapter checks every loss, gradient norm and
//! parameter for finiteness, the mean approximate KL of the PPO epochs
//! against `max_kl` and the behaviour-cloning loss against `max_bc_loss`.
//! A diverged update is **rolled back** (policy, critic, discriminator and
//! optimiser states restored to before the step) and reported with
//! `rolled_back = true` and the reason; the step still counts (its flight
//! data is spent). `max_rollbacks` consecutive rollbacks end adaptation with
//! [`AdaptError::Diverged`].
//!
//! # Demonstrations
//!
//! Demos come from [`super::demos::read`], which already refuses files whose
//! observation layout or action mapping differ from this build's; a policy
//! file is refused on load for the same reasons. [`Adapter::new`] still
//! checks the in-memory header (demos may be built without the reader) so
//! that demos and policy provably share layout and mapping.

mod collect;
pub mod report;
mod session;

pub use collect::{collect_offline, Collector};
pub use session::{drive_offline, Computed, Finished, Order, Session, SessionConfig, Work};

use std::time::Instant;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::bc::BcLoss;
use super::demos::{DemoPair, Demos};
use super::eval::EvalSummary;
use super::gail::{Discriminator, ExpertData, GailConfig, GailError, DISC_IN};
use super::ppo::{gae, normalise_advantages};
use super::ppo_update::{
    BcTerm, Likelihood, Minibatch, ParamMask, PpoUpdate, UpdateConfig, UpdateWork,
};
use crate::frames::ACTION_MAPPING;
use crate::nn::censored_log_prob;
use crate::nn::{clip_grad_norm, Adam, AdamConfig, InitGains, Mlp, MlpWorkspace};
use crate::policy::history::{HistorySpec, PAD_ACTION};
use crate::policy::{MlpPolicy, Normaliser, Policy, PolicyFile, PolicyFileError};
use crate::sim::scenario::Scenario;
use crate::sim::{Action, Obs, ACT_DIM, OBS_DIM, OBS_LAYOUT};

/// Which actor parameters adaptation may change (log σ and the critic
/// always learn).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Trainable {
    /// Every actor weight.
    All,
    /// The output layer's weights and biases.
    LastLayer,
    /// The output layer's biases: a learned action offset per motor.
    OutputBias,
    /// The first and the output layer's biases: offsets of the features
    /// (how the policy reads the state, e.g. the tilt it holds against a
    /// steady wind) and of the actions (e.g. the hover thrust).
    InOutBiases,
    /// Every layer's biases (BitFit): offsets of the features, the hidden
    /// set-points and the actions, 130 numbers for a 64×64 actor.
    Biases,
    /// The measured choice for the policy at hand: [`Trainable::InOutBiases`]
    /// for a memoryless policy, [`Trainable::Biases`] for one with a history
    /// (see the module docs).
    Auto,
}

impl Trainable {
    /// What adapts for a policy over `history`: [`Trainable::Auto`]
    /// resolved, any other choice as it is.
    pub fn resolve(self, history: HistorySpec) -> Trainable {
        match self {
            Trainable::Auto if history.is_none() => Trainable::InOutBiases,
            Trainable::Auto => Trainable::Biases,
            t => t,
        }
    }
}

/// Adaptation hyper-parameters. [`Default`] is what the held-out targets
/// of issue 6 were measured with (`docs/adaptation.md`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptConfig {
    /// Inner steps K.
    pub steps: u32,
    /// Which actor parameters adapt.
    pub trainable: Trainable,
    /// Discount.
    pub gamma: f64,
    /// GAE λ.
    pub gae_lambda: f64,
    /// PPO surrogate clip range.
    pub clip_range: f64,
    /// PPO epochs over each rollout (0 = no PPO update: discriminator and
    /// behaviour cloning only, an ablation).
    pub ppo_epochs: usize,
    /// PPO minibatch size (rollout pairs).
    pub ppo_batch: usize,
    /// Adam learning rate of actor, log-std and critic.
    pub policy_lr: f64,
    /// Value-loss coefficient.
    pub vf_coef: f64,
    /// Entropy coefficient.
    pub ent_coef: f64,
    /// Global gradient-norm bound of the PPO step.
    pub max_grad_norm: f64,
    /// Multiplies `−log D` in GAE.
    pub reward_scale: f64,
    /// Critic-only epochs before the PPO epochs of a step (the policy
    /// file's critic was fitted to the env reward, not to `−log D`).
    pub critic_warmup_epochs: usize,
    /// The sampler's log σ is at least this (the meta-policy's own σ is
    /// tiny, ≈ 0.02, and would explore nothing).
    pub min_log_std: f64,
    /// Weight of the behaviour-cloning term inside each PPO minibatch.
    pub bc_weight: f64,
    /// Behaviour-cloning Adam steps per inner step (Algorithm 2 line 10).
    pub bc_steps: usize,
    /// Demo pairs per behaviour-cloning minibatch.
    pub bc_batch: usize,
    /// Behaviour-cloning learning rate.
    pub bc_lr: f64,
    /// Huber threshold δ of the behaviour-cloning loss per action component
    /// (0 = plain ½e²): beyond δ the loss grows linearly, so the few
    /// saturated recovery actions of the demos do not dominate the fit.
    pub bc_huber: f64,
    /// The discriminator (its `bc_*` and `absorbing` fields are unused:
    /// behaviour cloning is configured above, failure ends cut GAE).
    pub disc: GailConfig,
    /// Discriminator pretraining steps in [`Adapter::new`] (demo pairs
    /// against the unadapted policy's actions at the demo states).
    pub disc_pretrain_steps: usize,
    /// Roll back an update whose mean approximate KL exceeds this.
    pub max_kl: f64,
    /// Roll back an update whose behaviour-cloning loss exceeds this
    /// (actions live in [-1, 1]: a loss of 2 is worse than any constant).
    pub max_bc_loss: f64,
    /// Consecutive rollbacks before [`AdaptError::Diverged`].
    pub max_rollbacks: u32,
    /// Proximal regularisation: `prox_l2 · ½‖θ − θ_meta‖²` on the trainable
    /// actor parameters is added to every behaviour-cloning and PPO step
    /// (iMAML-style: adaptation stays near the meta-parameters; 0 = off).
    pub prox_l2: f64,
    /// Demo pairs with step index `t` below this (the recovery right after
    /// the throw) are drawn `bc_early_weight` times as often into the
    /// behaviour-cloning minibatches (0 = uniform).
    pub bc_early_steps: u32,
    /// Relative sampling weight of those early demo pairs (≥ 1).
    pub bc_early_weight: f64,
    /// The actor parameters outside `trainable` move too, by this fraction
    /// of each Adam step (0 = frozen): the non-trainable weights get a
    /// learning rate `other_lr_scale` times the trainable ones'.
    pub other_lr_scale: f64,
}

impl Default for AdaptConfig {
    fn default() -> Self {
        AdaptConfig {
            steps: 5,
            trainable: Trainable::Auto,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: 0.2,
            ppo_epochs: 10,
            ppo_batch: 64,
            policy_lr: 3e-4,
            vf_coef: 0.5,
            ent_coef: 0.0,
            max_grad_norm: 0.5,
            reward_scale: 1.0,
            critic_warmup_epochs: 5,
            min_log_std: -2.0,
            bc_weight: 1.0,
            bc_steps: 50,
            bc_batch: 256,
            bc_lr: 3e-4,
            bc_huber: 0.02,
            disc: GailConfig {
                disc_steps: 50,
                disc_max_accuracy: 1.0,
                ..GailConfig::default()
            },
            disc_pretrain_steps: 200,
            max_kl: 0.5,
            max_bc_loss: 2.0,
            max_rollbacks: 3,
            prox_l2: 0.0,
            bc_early_steps: 0,
            bc_early_weight: 1.0,
            other_lr_scale: 0.0,
        }
    }
}

impl AdaptConfig {
    /// Checks the values are usable.
    pub fn validate(&self) -> Result<(), AdaptError> {
        let bad = |m: String| Err(AdaptError::Config(m));
        if self.steps == 0 {
            return bad("steps must be positive".into());
        }
        if self.ppo_batch == 0 || self.bc_batch == 0 {
            return bad("ppo_batch and bc_batch must be positive".into());
        }
        if !(0.0..=1.0).contains(&self.gamma) || !(0.0..=1.0).contains(&self.gae_lambda) {
            return bad("gamma and gae_lambda must lie in [0, 1]".into());
        }
        for (k, v) in [
            ("clip_range", self.clip_range),
            ("policy_lr", self.policy_lr),
            ("max_grad_norm", self.max_grad_norm),
            ("reward_scale", self.reward_scale),
            ("bc_lr", self.bc_lr),
            ("max_kl", self.max_kl),
            ("max_bc_loss", self.max_bc_loss),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(format!("{k} must be positive and finite, got {v}"));
            }
        }
        for (k, v) in [
            ("vf_coef", self.vf_coef),
            ("ent_coef", self.ent_coef),
            ("bc_weight", self.bc_weight),
            ("prox_l2", self.prox_l2),
            ("other_lr_scale", self.other_lr_scale),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(format!("{k} must be finite and >= 0, got {v}"));
            }
        }
        if !self.min_log_std.is_finite() {
            return bad(format!(
                "min_log_std must be finite, got {}",
                self.min_log_std
            ));
        }
        if !(self.bc_early_weight >= 1.0 && self.bc_early_weight.is_finite()) {
            return bad(format!(
                "bc_early_weight must be finite and >= 1, got {}",
                self.bc_early_weight
            ));
        }
        if self.max_rollbacks == 0 {
            return bad("max_rollbacks must be positive".into());
        }
        self.disc.validate()?;
        Ok(())
    }
}

/// Why adaptation could not start or go on.
#[derive(Debug, thiserror::Error)]
pub enum AdaptError {
    /// An unusable hyper-parameter.
    #[error("invalid adaptation configuration: {0}")]
    Config(String),
    /// The demos' observation layout is not the policy's.
    #[error("demonstrations use observation layout {found:?}, the policy uses {expected:?}")]
    ObsLayout {
        /// The demos' layout.
        found: String,
        /// The policy's (this build's) layout.
        expected: String,
    },
    /// The policy reads a history, and the demonstrations' sequence cannot
    /// give the inputs it would have seen (see [`check_demos_for_history`]).
    #[error(
        "demonstration pair {pair} (episode {episode}, t {t}): field {field}: {what}; the policy reads a history of {len} past steps, so every demo episode must hold its steps from t = 0 on, in order and without gaps, to rebuild the inputs it would have seen"
    )]
    DemoHistory {
        /// 1-based index of the offending pair in the file's order.
        pair: usize,
        /// Its episode.
        episode: u32,
        /// Its step index.
        t: u32,
        /// The field at fault (`t` or `episode`).
        field: &'static str,
        /// What is wrong.
        what: String,
        /// The policy's history length.
        len: usize,
    },
    /// The demos' action mapping is not the policy's.
    #[error("demonstrations use action mapping {found:?}, the policy uses {expected:?}")]
    ActionMapping {
        /// The demos' mapping.
        found: String,
        /// The policy's (this build's) mapping.
        expected: String,
    },
    /// The demonstrations are unusable (empty, non-finite).
    #[error("demonstrations: {0}")]
    Demos(#[from] GailError),
    /// The rollout holds no pair.
    #[error("inner step {step}: the rollout holds no state-action pair")]
    NoSamples {
        /// 1-based inner step.
        step: u32,
    },
    /// A segment is malformed.
    #[error("inner step {step}, segment {segment}: {what}")]
    BadSegment {
        /// 1-based inner step.
        step: u32,
        /// Index of the segment in the rollout.
        segment: usize,
        /// What is wrong.
        what: String,
    },
    /// `max_rollbacks` consecutive updates diverged.
    #[error("inner step {step}: update diverged ({what}) {count} times in a row; the policy was kept as before the first of them")]
    Diverged {
        /// 1-based inner step.
        step: u32,
        /// Why the last one was rejected.
        what: String,
        /// Consecutive rollbacks.
        count: u32,
    },
    /// The policy file cannot be adapted.
    #[error("policy: {0}")]
    Policy(String),
    /// The adapted policy could not be bundled.
    #[error(transparent)]
    PolicyFile(#[from] PolicyFileError),
    /// A [`Session`] was given an answer it did not order.
    #[error("adaptation session: {0}")]
    Session(&'static str),
}

/// One contiguous piece of flight flown by a [`Sampler`].
#[derive(Clone, Debug, PartialEq)]
pub struct Segment {
    /// Observations acted on, in order.
    pub obs: Vec<Obs>,
    /// Exactly what [`Sampler::act`] returned for each observation.
    pub actions: Vec<Action>,
    /// For a policy with a history: the unnormalised network input the
    /// sampler computed at each observation ([`Sampler::last_input`]),
    /// `input_dim` values each, row-major. Empty for a memoryless policy,
    /// whose input is the observation. See the module docs.
    pub inputs: Vec<f64>,
    /// How the piece ended.
    pub end: SegmentEnd,
}

impl Segment {
    /// An empty segment ending `end`.
    pub fn new(end: SegmentEnd) -> Segment {
        Segment {
            obs: Vec::new(),
            actions: Vec::new(),
            inputs: Vec::new(),
            end,
        }
    }
}

/// How a [`Segment`] ended.
#[derive(Clone, Debug, PartialEq)]
pub enum SegmentEnd {
    /// Crashed or failed: absorbing, no value after the last step.
    Terminal,
    /// Anything else (time limit, safety hand-back to AUTO, link loss, the
    /// data budget): the episode would have gone on from `last_obs`, the
    /// observation after the last action; the learner bootstraps from it.
    Truncated {
        /// The observation after the last recorded action.
        last_obs: Obs,
        /// For a policy with a history: the network input at `last_obs` had
        /// the flight gone on, i.e. after the segment's last step entered
        /// the history ([`Sampler::input_at`]); the critic's bootstrap
        /// reads it. Empty for a memoryless policy.
        last_input: Vec<f64>,
    },
}

/// The stochastic rollout policy of the next inner step:
/// `clip(μ(s) + σ ε, −1, 1)` with the adapter's current actor and σ. With
/// a history policy it keeps the policy's [`crate::policy::History`]
/// exactly as [`MlpPolicy`] does (same `reset` and `history_break`), except
/// that what enters it is the action flown, the sample.
#[derive(Clone, Debug)]
pub struct Sampler {
    policy: MlpPolicy,
    std: [f32; ACT_DIM],
    rng: ChaCha8Rng,
    step: u32,
}

impl Sampler {
    /// The inner step (0-based) whose rollout this sampler flies.
    pub fn step(&self) -> u32 {
        self.step
    }

    /// The standard deviations of the Gaussian [action units].
    pub fn std(&self) -> [f32; ACT_DIM] {
        self.std
    }

    /// The history layout of the inputs.
    pub fn history_spec(&self) -> HistorySpec {
        self.policy.history_spec()
    }

    /// The unnormalised network input of the last [`Policy::act`] call
    /// (`history_spec().input_dim()` values): what a [`Segment`] records.
    pub fn last_input(&self) -> &[f64] {
        self.policy.input()
    }

    /// The network input at `obs` if the flight goes on from here (the
    /// history so far; nothing is recorded): a truncated segment's
    /// `last_input`.
    pub fn input_at(&self, obs: &Obs) -> Vec<f64> {
        let mut out = vec![0.0; self.history_spec().input_dim()];
        self.policy.history().features(obs, &mut out);
        out
    }
}

impl Policy for Sampler {
    fn act(&mut self, obs: &Obs) -> Action {
        let mu = self.policy.mean(obs);
        let a = std::array::from_fn(|k| {
            let e: f64 = self.rng.sample(StandardNormal);
            let a = mu[k] + self.std[k] * e as f32;
            // A NaN mean (only from a NaN observation) flies hover thrust.
            if a.is_nan() {
                0.0
            } else {
                a.clamp(-1.0, 1.0)
            }
        });
        self.policy.record(obs, a);
        a
    }

    fn reset(&mut self) {
        self.policy.reset();
    }

    fn history_break(&mut self) {
        self.policy.history_break();
    }
}

/// Checks that demonstrations can give a policy reading the history `spec`
/// the inputs it would have seen at every pair: every episode's pairs must
/// be contiguous in the file and run `t = 0, 1, 2, …` without a gap (the
/// inputs are rebuilt by [`crate::policy::history::replay_inputs`], which
/// would silently restart the history at a gap or a missing start and so
/// train on inputs no flight produces). Always true for a memoryless
/// policy.
pub fn check_demos_for_history(spec: HistorySpec, pairs: &[DemoPair]) -> Result<(), AdaptError> {
    if spec.is_none() {
        return Ok(());
    }
    let mut seen = std::collections::HashSet::new();
    let mut last: Option<&DemoPair> = None;
    for (i, p) in pairs.iter().enumerate() {
        let err = |field, what: String| AdaptError::DemoHistory {
            pair: i + 1,
            episode: p.episode,
            t: p.t,
            field,
            what,
            len: spec.len,
        };
        match last {
            Some(q) if q.episode == p.episode => {
                if p.t != q.t.wrapping_add(1) {
                    return Err(err(
                        "t",
                        format!("expected {} after t {} of the same episode", q.t + 1, q.t),
                    ));
                }
            }
            _ => {
                if !seen.insert(p.episode) {
                    return Err(err(
                        "episode",
                        "the episode appeared earlier in the file, then another one".into(),
                    ));
                }
                if p.t != 0 {
                    return Err(err(
                        "t",
                        "the episode's first pair must have t 0 (its earlier steps are missing)"
                            .into(),
                    ));
                }
            }
        }
        last = Some(p);
    }
    Ok(())
}

/// Figures of one inner step.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct InnerStepReport {
    /// 1-based inner step.
    pub step: u32,
    /// Rollout pairs used.
    pub samples: usize,
    /// Segments in the rollout.
    pub segments: usize,
    /// Segments that ended in failure.
    pub terminal_segments: usize,
    /// Mean discriminator loss over the step's discriminator updates.
    pub disc_loss: f64,
    /// Fraction of demo pairs classified expert (last discriminator minibatch).
    pub disc_expert_acc: f64,
    /// Fraction of rollout pairs classified policy (last discriminator minibatch).
    pub disc_policy_acc: f64,
    /// Mean clipped-surrogate loss over the PPO minibatches.
    pub policy_loss: f64,
    /// Mean value loss.
    pub value_loss: f64,
    /// Mean behaviour-cloning loss (`½‖μ − a_E‖²`) of the line-10 steps.
    pub bc_loss: f64,
    /// Mean approximate KL between the rollout policy and the updated one.
    pub approx_kl: f64,
    /// Fraction of rollout pairs whose ratio was clipped.
    pub clip_fraction: f64,
    /// Mean unscaled GAIL reward `−log D` over the rollout.
    pub mean_gail_reward: f64,
    /// The update diverged and was undone.
    pub rolled_back: bool,
    /// Why it was rolled back.
    pub rollback_reason: Option<String>,
    /// Wall-clock compute of this step in s (reporting only).
    pub compute_s: f64,
}

/// Keep-the-better decision after adaptation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Choice {
    /// Keep the input policy.
    Original,
    /// Use the adapted policy.
    Adapted,
}

/// The better of two policies evaluated on the same episodes: the adapted
/// one only if its mean return is strictly higher (the env return already
/// charges failures: a failed episode stops earning and pays −10), and
/// only if both evaluations are non-empty and of the same size; otherwise
/// the original.
pub fn choose(original: &EvalSummary, adapted: &EvalSummary) -> Choice {
    let comparable = original.episodes > 0
        && original.episodes == adapted.episodes
        && adapted.mean_return.is_finite();
    if comparable && adapted.mean_return > original.mean_return {
        Choice::Adapted
    } else {
        Choice::Original
    }
}

/// First episode seed of inner step `k` of an offline run with `seed`:
/// above training (2⁴⁰..), meta-task (2⁴¹..) and demo (2⁴²..) seeds and far
/// from evaluation seeds (1000.., 5000..), 2¹⁶ episodes per step.
pub fn adapt_episode_base(seed: u64, k: u64) -> u64 {
    (1u64 << 43)
        .wrapping_add(seed.wrapping_mul(1 << 24))
        .wrapping_add(k << 16)
}

/// State saved before an update, restored on rollback.
#[derive(Clone)]
struct Snapshot {
    params: Vec<f32>,
    adam: Adam<f32>,
    bc_adam: Adam<f32>,
    disc: Discriminator,
}

/// The on-site adaptation learner (see the module docs).
pub struct Adapter {
    cfg: AdaptConfig,
    actor: Mlp,
    critic: Mlp,
    /// `[actor | log_std | critic]`.
    params: Vec<f32>,
    /// The actor parameters that may change, how the others move, the
    /// proximal anchor (the meta-policy's actor parameters).
    mask: ParamMask,
    normaliser: Normaliser,
    /// The policy's input layout (memoryless or a history).
    history: HistorySpec,
    disc: Discriminator,
    expert: ExpertData,
    /// The policy's network inputs at the demo pairs (with a history:
    /// rebuilt from the demo sequence), normalised by its normaliser.
    expert_x: Vec<f32>,
    expert_rows: Vec<f32>,
    adam: Adam<f32>,
    bc_adam: Adam<f32>,
    rng: ChaCha8Rng,
    base: PolicyFile,
    steps_done: u32,
    samples_used: u64,
    rollbacks_in_a_row: u32,
    pretrain: (f64, f64),
    /// Cumulative behaviour-cloning sampling weights of the demo pairs.
    bc_cdf: Vec<f64>,
}

/// Rollout tensors of one inner step.
struct Batch {
    x: Vec<f32>,
    actions: Vec<f32>,
    logp: Vec<f32>,
    values: Vec<f32>,
    rows: Vec<f32>,
    bootstrap: Vec<f32>,
    dones: Vec<bool>,
    terminal: usize,
}

/// Figures of one update (before the divergence checks).
#[derive(Default)]
struct UpdateFigures {
    policy_loss: f64,
    value_loss: f64,
    approx_kl: f64,
    clip_fraction: f64,
    grad_norm: f64,
}

impl Adapter {
    /// An adapter for `policy` on the task `demos` demonstrates. A policy
    /// file without a critic gets a fresh one (orthogonal init from `seed`)
    /// of the actor's hidden widths. Runs the discriminator's pretraining
    /// and the first behaviour-cloning steps (no flight needed).
    pub fn new(
        policy: &PolicyFile,
        demos: &Demos,
        cfg: AdaptConfig,
        seed: u64,
    ) -> Result<Adapter, AdaptError> {
        cfg.validate()?;
        if demos.header.obs_layout != OBS_LAYOUT {
            return Err(AdaptError::ObsLayout {
                found: demos.header.obs_layout.clone(),
                expected: OBS_LAYOUT.into(),
            });
        }
        if demos.header.action_mapping != ACTION_MAPPING {
            return Err(AdaptError::ActionMapping {
                found: demos.header.action_mapping.clone(),
                expected: ACTION_MAPPING.into(),
            });
        }
        let history = policy.history();
        check_demos_for_history(history, &demos.pairs)?;
        // Failure ends only matter for DAC's absorbing rows, which are off.
        let expert = ExpertData::with_history(&demos.pairs, u32::MAX, history)?;
        let (early_steps, early_weight) = (cfg.bc_early_steps, cfg.bc_early_weight);
        let model = policy.model();
        let actor = model.actor.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6164_6170);
        let critic_params: Vec<f32>;
        let critic = match (&model.critic, policy.critic_params()) {
            (Some(c), Some(p)) => {
                critic_params = p.to_vec();
                c.clone()
            }
            _ => {
                let mut sizes = actor.sizes().to_vec();
                *sizes.last_mut().expect("validated actor") = 1;
                let c = Mlp::new(&sizes, actor.activation())
                    .map_err(|e| AdaptError::Policy(e.to_string()))?;
                let mut p = vec![0.0f32; c.n_params()];
                c.init_orthogonal(&mut p, InitGains::VALUE, &mut rng);
                critic_params = p;
                c
            }
        };
        let mut params = policy.actor_params().to_vec();
        params.extend(
            policy
                .log_std()
                .iter()
                .map(|&l| l.max(cfg.min_log_std as f32)),
        );
        params.extend(critic_params);
        let normaliser = policy.normaliser().clone();
        let disc = Discriminator::new(&cfg.disc, expert.normaliser(), seed)?;
        let expert_rows = expert.rows(&disc, false);
        let mut expert_x = vec![0.0f32; expert.len() * history.input_dim()];
        if history.is_none() {
            normaliser.apply_rows(&expert.obs, &mut expert_x);
        } else {
            normaliser.apply_flat(&expert.inputs, &mut expert_x);
        }
        let adam = Adam::new(
            params.len(),
            AdamConfig {
                lr: cfg.policy_lr,
                ..AdamConfig::default()
            },
        );
        let bc_adam = Adam::new(
            actor.n_params(),
            AdamConfig {
                lr: cfg.bc_lr,
                ..AdamConfig::default()
            },
        );
        let last = *actor.layers().last().expect("validated actor");
        let trainable = match cfg.trainable.resolve(history) {
            Trainable::All => std::iter::once(0..actor.n_params()).collect(),
            Trainable::LastLayer => {
                std::iter::once(last.w_offset..last.b_offset + last.outputs).collect()
            }
            Trainable::OutputBias => {
                std::iter::once(last.b_offset..last.b_offset + last.outputs).collect()
            }
            Trainable::InOutBiases => {
                let first = actor.layers()[0];
                vec![
                    first.b_offset..first.b_offset + first.outputs,
                    last.b_offset..last.b_offset + last.outputs,
                ]
            }
            Trainable::Biases | Trainable::Auto => actor
                .layers()
                .iter()
                .map(|l| l.b_offset..l.b_offset + l.outputs)
                .collect(),
        };
        let mask = ParamMask {
            trainable,
            actor_len: actor.n_params(),
            other_lr_scale: cfg.other_lr_scale,
            prox_l2: cfg.prox_l2,
            anchor: policy.actor_params().to_vec(),
        };
        let mut ad = Adapter {
            mask,
            cfg,
            actor,
            critic,
            params,
            normaliser,
            history,
            disc,
            expert,
            expert_x,
            expert_rows,
            adam,
            bc_adam,
            rng,
            base: policy.clone(),
            steps_done: 0,
            samples_used: 0,
            rollbacks_in_a_row: 0,
            pretrain: (f64::NAN, f64::NAN),
            bc_cdf: demos
                .pairs
                .iter()
                .scan(0.0, |c, p| {
                    *c += if p.t < early_steps { early_weight } else { 1.0 };
                    Some(*c)
                })
                .collect(),
        };
        let d = ad.pretrain_discriminator();
        let bc = ad.behaviour_cloning();
        ad.pretrain = (d, bc);
        Ok(ad)
    }

    /// The configuration.
    pub fn config(&self) -> &AdaptConfig {
        &self.cfg
    }

    /// Inner steps done (rolled-back ones included: their data is spent).
    pub fn steps_done(&self) -> u32 {
        self.steps_done
    }

    /// Rollout pairs consumed so far.
    pub fn samples_used(&self) -> u64 {
        self.samples_used
    }

    /// (discriminator loss, behaviour-cloning loss) of the work done in
    /// [`Adapter::new`].
    pub fn pretrain_losses(&self) -> (f64, f64) {
        self.pretrain
    }

    fn a_len(&self) -> usize {
        self.actor.n_params()
    }

    /// Network inputs per step (`8 + 10·H`).
    fn in_dim(&self) -> usize {
        self.history.input_dim()
    }

    fn log_std(&self) -> [f32; ACT_DIM] {
        let a = self.a_len();
        std::array::from_fn(|k| self.params[a + k])
    }

    /// The rollout policy for the next inner step, its noise from `seed`.
    pub fn sampler(&self, seed: u64) -> Sampler {
        let a = self.a_len();
        Sampler {
            policy: MlpPolicy::with_history(
                &self.actor,
                &self.params[..a],
                self.normaliser.clone(),
                self.history,
            ),
            std: self.log_std().map(f32::exp),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x7361_6d70),
            step: self.steps_done,
        }
    }

    /// The current adapted policy (deterministic in flight) as a policy
    /// file: the input's architecture, normaliser and log-std, this
    /// adapter's actor and critic, provenance extended by the adaptation.
    pub fn policy(&self) -> PolicyFile {
        let a = self.a_len();
        let mut params = self.params[..a].to_vec();
        // The file keeps its own σ: the sampler's floor is an exploration
        // choice of adaptation, not part of the flight policy.
        params.extend_from_slice(self.base.log_std());
        if self.base.model().critic.is_some() {
            params.extend_from_slice(&self.params[a + ACT_DIM..]);
        }
        let mut prov = self.base.provenance.clone();
        prov.env_steps += self.samples_used;
        let mut ev = serde_json::Map::new();
        ev.insert(
            "adaptation".into(),
            serde_json::json!({
                "inner_steps": self.steps_done,
                "rollout_pairs": self.samples_used,
                "demo_pairs": self.expert.len(),
            }),
        );
        if let Some(old) = &prov.evaluation {
            ev.insert(
                "before_adaptation".into(),
                serde_json::Value::Object(old.clone()),
            );
        }
        prov.evaluation = Some(ev);
        PolicyFile::with_history(
            self.base.model().clone(),
            params,
            self.normaliser.clone(),
            self.history,
            prov,
        )
        .and_then(|f| f.with_guard(self.base.guard().cloned()))
        .expect("the input's architecture with finite parameters (rollbacks keep them finite) and its checked guard")
    }

    /// One inner step of Algorithm 2 on `rollout` (flown by the sampler of
    /// this step): discriminator update, PPO on the GAIL reward, then the
    /// next iteration's behaviour cloning. A diverged update is rolled back
    /// and reported; see the module docs.
    pub fn inner_step(&mut self, rollout: &[Segment]) -> Result<InnerStepReport, AdaptError> {
        let t0 = Instant::now();
        let step = self.steps_done + 1;
        let batch = self.build_batch(rollout, step)?;
        let n = batch.dones.len();
        let snapshot = Snapshot {
            params: self.params.clone(),
            adam: self.adam.clone(),
            bc_adam: self.bc_adam.clone(),
            disc: self.disc.clone(),
        };
        let (disc_loss, acc_e, acc_p) = self.train_discriminator(&batch.rows);
        let mut rewards = vec![0.0f32; n];
        self.disc.rewards(&batch.rows, &mut rewards);
        let mean_reward = rewards.iter().map(|&r| r as f64).sum::<f64>() / n as f64;
        let mut adv = vec![0.0f32; n];
        let figs = self.ppo_update(&batch, &rewards, &mut adv);
        let bc_loss = self.behaviour_cloning();
        self.steps_done = step;
        self.samples_used += n as u64;
        let reason = self.divergence(&figs, disc_loss, bc_loss);
        let rolled_back = reason.is_some();
        if rolled_back {
            self.params = snapshot.params;
            self.adam = snapshot.adam;
            self.bc_adam = snapshot.bc_adam;
            self.disc = snapshot.disc;
            self.rollbacks_in_a_row += 1;
            if self.rollbacks_in_a_row >= self.cfg.max_rollbacks {
                return Err(AdaptError::Diverged {
                    step,
                    what: reason.unwrap_or_default(),
                    count: self.rollbacks_in_a_row,
                });
            }
        } else {
            self.rollbacks_in_a_row = 0;
        }
        Ok(InnerStepReport {
            step,
            samples: n,
            segments: rollout.len(),
            terminal_segments: batch.terminal,
            disc_loss,
            disc_expert_acc: acc_e,
            disc_policy_acc: acc_p,
            policy_loss: figs.policy_loss,
            value_loss: figs.value_loss,
            bc_loss,
            approx_kl: figs.approx_kl,
            clip_fraction: figs.clip_fraction,
            mean_gail_reward: mean_reward,
            rolled_back,
            rollback_reason: reason,
            compute_s: t0.elapsed().as_secs_f64(),
        })
    }

    fn divergence(&self, f: &UpdateFigures, disc_loss: f64, bc_loss: f64) -> Option<String> {
        for (k, v) in [
            ("policy loss", f.policy_loss),
            ("value loss", f.value_loss),
            ("approximate KL", f.approx_kl),
            ("gradient norm", f.grad_norm),
            ("discriminator loss", disc_loss),
            ("behaviour-cloning loss", bc_loss),
        ] {
            if v.is_nan() || v.is_infinite() {
                return Some(format!("{k} is {v}"));
            }
        }
        if let Some(i) = self.params.iter().position(|p| !p.is_finite()) {
            return Some(format!("policy parameter {i} is {}", self.params[i]));
        }
        if let Some(i) = self.disc.params.iter().position(|p| !p.is_finite()) {
            return Some(format!(
                "discriminator parameter {i} is {}",
                self.disc.params[i]
            ));
        }
        if f.approx_kl > self.cfg.max_kl {
            return Some(format!(
                "approximate KL {:.3} > max_kl {}",
                f.approx_kl, self.cfg.max_kl
            ));
        }
        if bc_loss > self.cfg.max_bc_loss {
            return Some(format!(
                "behaviour-cloning loss {bc_loss:.3} > max_bc_loss {}",
                self.cfg.max_bc_loss
            ));
        }
        None
    }

    /// Segments → normalised observations, actions, log-probabilities and
    /// values under the current (rollout) policy, discriminator rows, and
    /// the GAE bookkeeping: every segment's last step cuts the recursion;
    /// a truncated one adds `γ V(last_obs)` there, a terminal one nothing.
    fn build_batch(&mut self, rollout: &[Segment], step: u32) -> Result<Batch, AdaptError> {
        let bad = |segment: usize, what: String| AdaptError::BadSegment {
            step,
            segment,
            what,
        };
        let mut n = 0;
        for (i, s) in rollout.iter().enumerate() {
            if s.obs.len() != s.actions.len() {
                return Err(bad(
                    i,
                    format!(
                        "{} observations but {} actions",
                        s.obs.len(),
                        s.actions.len()
                    ),
                ));
            }
            if let Some(k) = s.obs.iter().position(|o| o.iter().any(|v| !v.is_finite())) {
                return Err(bad(i, format!("observation {k} is not finite")));
            }
            if let Some(k) = s
                .actions
                .iter()
                .position(|a| a.iter().any(|v| !v.is_finite()))
            {
                return Err(bad(i, format!("action {k} is not finite")));
            }
            if let SegmentEnd::Truncated { last_obs, .. } = &s.end {
                if last_obs.iter().any(|v| !v.is_finite()) {
                    return Err(bad(i, "last_obs is not finite".into()));
                }
            }
            self.check_inputs(s).map_err(|w| bad(i, w))?;
            n += s.obs.len();
        }
        if n == 0 {
            return Err(AdaptError::NoSamples { step });
        }
        let d = self.in_dim();
        let mut obs: Vec<Obs> = Vec::with_capacity(n);
        let mut raw: Vec<f64> = Vec::with_capacity(n * d);
        let mut actions = Vec::with_capacity(n * ACT_DIM);
        let mut dones = vec![false; n];
        let mut bootstrap = vec![0.0f32; n];
        let mut truncated: Vec<usize> = Vec::new();
        let mut last_raw: Vec<f64> = Vec::new();
        let mut terminal = 0;
        for s in rollout.iter().filter(|s| !s.obs.is_empty()) {
            obs.extend_from_slice(&s.obs);
            if s.inputs.is_empty() {
                // Memoryless (checked above): the input is the observation.
                s.obs.iter().for_each(|o| raw.extend_from_slice(o));
            } else {
                raw.extend_from_slice(&s.inputs);
            }
            for a in &s.actions {
                actions.extend(a.iter().map(|v| v.clamp(-1.0, 1.0)));
            }
            let last = obs.len() - 1;
            dones[last] = true;
            match &s.end {
                SegmentEnd::Terminal => terminal += 1,
                SegmentEnd::Truncated {
                    last_obs,
                    last_input,
                } => {
                    truncated.push(last);
                    if last_input.is_empty() {
                        last_raw.extend_from_slice(last_obs);
                    } else {
                        last_raw.extend_from_slice(last_input);
                    }
                }
            }
        }
        let mut x = vec![0.0f32; n * d];
        self.normaliser.apply_flat(&raw, &mut x);
        let a = self.a_len();
        let mut ws = MlpWorkspace::new();
        let means = self.actor.forward_batch(&self.params[..a], &x, &mut ws);
        let ls = self.log_std();
        let logp: Vec<f32> = (0..n)
            .map(|i| {
                (0..ACT_DIM)
                    .map(|k| {
                        censored_log_prob(
                            means[i * ACT_DIM + k] as f64,
                            ls[k] as f64,
                            actions[i * ACT_DIM + k] as f64,
                        )
                        .0
                    })
                    .sum::<f64>() as f32
            })
            .collect();
        let cp = &self.params[a + ACT_DIM..];
        let values = self.critic.forward_batch(cp, &x, &mut ws).to_vec();
        if !truncated.is_empty() {
            let mut lx = vec![0.0f32; last_raw.len()];
            self.normaliser.apply_flat(&last_raw, &mut lx);
            let v = self.critic.forward_batch(cp, &lx, &mut ws);
            for (&i, &v) in truncated.iter().zip(v) {
                bootstrap[i] = self.cfg.gamma as f32 * v;
            }
        }
        let mut rows = Vec::with_capacity(n * DISC_IN);
        for (i, o) in obs.iter().enumerate() {
            rows.extend_from_slice(
                &self
                    .disc
                    .pair_row(o, &actions[i * ACT_DIM..(i + 1) * ACT_DIM]),
            );
        }
        Ok(Batch {
            x,
            actions,
            logp,
            values,
            rows,
            bootstrap,
            dones,
            terminal,
        })
    }

    /// Checks a segment's network inputs against its own sequence (see the
    /// module docs, "Policies with a history"): one row per observation,
    /// each starting with its observation, finite, and each row's history
    /// either empty (reset) or the previous row's shifted by this
    /// segment's previous step; the same for a truncated end's
    /// `last_input`. The first row's past precedes the segment and is taken
    /// as recorded.
    fn check_inputs(&self, s: &Segment) -> Result<(), String> {
        const E: usize = OBS_DIM + ACT_DIM;
        let d = self.in_dim();
        let h = self.history.len;
        let last_input = match &s.end {
            SegmentEnd::Truncated {
                last_obs,
                last_input,
            } if !(h == 0 && last_input.is_empty()) => Some((last_obs, last_input)),
            _ => None,
        };
        if s.inputs.is_empty() && last_input.is_none() {
            if h == 0 || s.obs.is_empty() {
                return Ok(());
            }
            return Err(format!(
                "inputs: none, but the policy reads a history of {h} past steps and must be trained on the {d} inputs the sampler used at each step"
            ));
        }
        if s.inputs.len() != s.obs.len() * d {
            return Err(format!(
                "inputs: {} values for {} observations of {d} inputs each",
                s.inputs.len(),
                s.obs.len()
            ));
        }
        let pad = PAD_ACTION.map(f64::from);
        let is_pad = |e: &[f64]| e[..OBS_DIM].iter().all(|&v| v == 0.0) && e[OBS_DIM..] == pad;
        let n = s.obs.len();
        // The window ends here; the means, if any, follow it.
        let w_end = OBS_DIM + h * E;
        // The means (drone2d-hist/2) end here; magnified errors, if any,
        // follow them (drone2d-hist/3).
        let m_end = w_end + if self.history.mean { ACT_DIM } else { 0 };
        let spec = self.history;
        // What a history with no past gives at `obs`: padding in the window
        // and means, the magnified errors of `obs` itself.
        let empty_at = |obs: &Obs| {
            let mut e = vec![0.0; d];
            crate::policy::History::new(spec).features(obs, &mut e);
            e
        };
        let rows: Vec<&[f64]> = s.inputs.chunks_exact(d).collect();
        let name = |k: usize| {
            if k < n {
                format!("inputs row {k}")
            } else {
                "last_input".to_string()
            }
        };
        // Row k (k = n: last_input) at observation `obs`.
        let check = |k: usize, row: &[f64], obs: &Obs| -> Result<(), String> {
            if let Some(i) = row.iter().position(|v| !v.is_finite()) {
                return Err(format!("{}: value {i} is not finite", name(k)));
            }
            if row[..OBS_DIM] != obs[..] {
                return Err(format!("{}: does not start with its observation", name(k)));
            }
            let empty = empty_at(obs);
            if row[m_end..] != empty[m_end..] {
                return Err(format!(
                    "{}: its magnified errors are not its observation's",
                    name(k)
                ));
            }
            if k == 0 || h == 0 {
                return Ok(());
            }
            let (prev, prev_obs, prev_a) = (rows[k - 1], &s.obs[k - 1], &s.actions[k - 1]);
            // The same arithmetic as History::features, so equality is exact.
            let newest = &row[OBS_DIM..OBS_DIM + E];
            let continued = (0..OBS_DIM).all(|i| newest[i] == obs[i] - prev_obs[i])
                && (0..ACT_DIM)
                    .all(|i| newest[OBS_DIM + i] == f64::from(prev_a[i].clamp(-1.0, 1.0)))
                && row[OBS_DIM + E..w_end] == prev[OBS_DIM..w_end - E];
            // A reset also forgets the means (drone2d-hist/2).
            let reset = row[OBS_DIM..w_end].chunks_exact(E).all(is_pad)
                && row[w_end..m_end] == empty[w_end..m_end];
            if continued || reset {
                Ok(())
            } else {
                Err(format!(
                    "{}: its history is neither empty nor the previous row's continued by the previous step",
                    name(k)
                ))
            }
        };
        for (k, (row, o)) in rows.iter().zip(&s.obs).enumerate() {
            check(k, row, o)?;
        }
        if let Some((last_obs, li)) = last_input {
            if li.len() != d {
                return Err(format!("last_input: {} values, expected {d}", li.len()));
            }
            check(n, li, last_obs)?;
        }
        Ok(())
    }

    /// Discriminator pretraining: demo pairs against the unadapted
    /// policy's deterministic actions at the same states (with the
    /// sampler's noise, so that the negatives look like rollout pairs).
    fn pretrain_discriminator(&mut self) -> f64 {
        if self.cfg.disc_pretrain_steps == 0 {
            return f64::NAN;
        }
        let a = self.a_len();
        let mut ws = MlpWorkspace::new();
        let means = self
            .actor
            .forward_batch(&self.params[..a], &self.expert_x, &mut ws)
            .to_vec();
        let std = self.log_std().map(f32::exp);
        let mut rows = Vec::with_capacity(self.expert.len() * DISC_IN);
        for (i, o) in self.expert.obs.iter().enumerate() {
            let act: [f32; ACT_DIM] = std::array::from_fn(|k| {
                let e: f64 = self.rng.sample(StandardNormal);
                (means[i * ACT_DIM + k] + std[k] * e as f32).clamp(-1.0, 1.0)
            });
            rows.extend_from_slice(&self.disc.pair_row(o, &act));
        }
        let steps = self.cfg.disc_pretrain_steps;
        self.disc_steps(&rows, steps).0
    }

    fn train_discriminator(&mut self, policy_rows: &[f32]) -> (f64, f64, f64) {
        self.disc_steps(policy_rows, self.cfg.disc.disc_steps)
    }

    /// Up to `steps` minibatch steps of eq. (2), stopping early once a
    /// minibatch is classified with `disc_max_accuracy`; returns the mean
    /// loss and the last minibatch's accuracies.
    fn disc_steps(&mut self, policy_rows: &[f32], steps: usize) -> (f64, f64, f64) {
        if steps == 0 {
            return (f64::NAN, f64::NAN, f64::NAN);
        }
        let m = self.cfg.disc.disc_batch;
        let n_e = self.expert_rows.len() / DISC_IN;
        let n_p = policy_rows.len() / DISC_IN;
        let (mut be, mut bp) = (
            Vec::with_capacity(m * DISC_IN),
            Vec::with_capacity(m * DISC_IN),
        );
        let (mut loss, mut last, mut done) = (0.0, Default::default(), 0usize);
        for _ in 0..steps {
            be.clear();
            bp.clear();
            for _ in 0..m {
                let i = self.rng.random_range(0..n_e);
                be.extend_from_slice(&self.expert_rows[i * DISC_IN..(i + 1) * DISC_IN]);
                let j = self.rng.random_range(0..n_p);
                bp.extend_from_slice(&policy_rows[j * DISC_IN..(j + 1) * DISC_IN]);
            }
            let s: super::gail::DiscStep =
                self.disc
                    .train_step(&be, &bp, self.cfg.disc.disc_entropy_coef);
            loss += s.loss;
            last = s;
            done += 1;
            if 0.5 * (s.acc_expert + s.acc_policy) >= self.cfg.disc.disc_max_accuracy {
                break;
            }
        }
        (loss / done as f64, last.acc_expert, last.acc_policy)
    }

    /// Algorithm 2 line 10: `bc_steps` Adam steps of the behaviour-cloning
    /// loss (Huber with δ = `bc_huber`, or `½‖μ(s_E) − a_E‖²` for δ = 0) on
    /// the actor; returns the mean loss.
    fn behaviour_cloning(&mut self) -> f64 {
        if self.cfg.bc_steps == 0 {
            return 0.0;
        }
        let a = self.a_len();
        let m = self.cfg.bc_batch;
        let mut ws = MlpWorkspace::new();
        let mut xb = Vec::with_capacity(m * self.in_dim());
        let mut ab = Vec::with_capacity(m * ACT_DIM);
        let mut d = vec![0.0f32; m * ACT_DIM];
        let mut g = vec![0.0f32; a];
        let mut total = 0.0;
        let bc = BcLoss::huber_or_half_squared(self.cfg.bc_huber);
        for _ in 0..self.cfg.bc_steps {
            self.demo_minibatch(m, &mut xb, &mut ab);
            let mu = self.actor.forward_batch(&self.params[..a], &xb, &mut ws);
            total += bc.eval(mu, &ab, None, &mut d);
            g.fill(0.0);
            self.actor
                .backward_batch(&self.params[..a], &mut ws, &d, &mut g, None);
            self.mask.mask_grads(&self.params, &mut g);
            let before = self.mask.before_step(&self.params);
            self.bc_adam.step(&mut self.params[..a], &g);
            self.mask.after_step(&mut self.params, before);
        }
        total / self.cfg.bc_steps as f64
    }

    fn demo_minibatch(&mut self, m: usize, xb: &mut Vec<f32>, ab: &mut Vec<f32>) {
        xb.clear();
        ab.clear();
        let total = *self.bc_cdf.last().expect("non-empty demos");
        for _ in 0..m {
            let k = if self.cfg.bc_early_steps == 0 {
                self.rng.random_range(0..self.expert.len())
            } else {
                let u = self.rng.random_range(0.0..total);
                self.bc_cdf
                    .partition_point(|&c| c <= u)
                    .min(self.expert.len() - 1)
            };
            let d = self.in_dim();
            xb.extend_from_slice(&self.expert_x[k * d..(k + 1) * d]);
            ab.extend_from_slice(&self.expert.actions[k]);
        }
    }

    /// GAE on the scaled GAIL reward, critic warm-up, then the PPO epochs
    /// (clipped surrogate on the censored likelihood + value loss + the
    /// behaviour-cloning term) on actor, log σ and critic.
    fn ppo_update(&mut self, b: &Batch, rewards: &[f32], adv: &mut [f32]) -> UpdateFigures {
        if self.cfg.ppo_epochs == 0 {
            return UpdateFigures::default();
        }
        let n = b.dones.len();
        let cfg = self.cfg.clone();
        let a = self.a_len();
        let c0 = a + ACT_DIM;
        let mut ws_c = MlpWorkspace::new();
        let mut grads = vec![0.0f32; self.params.len()];
        let mut returns = vec![0.0f32; n];
        let gae_run = |values: &[f32], adv: &mut [f32], returns: &mut [f32]| {
            gae(
                rewards,
                &b.bootstrap,
                values,
                &b.dones,
                &[0.0],
                1,
                cfg.gamma as f32,
                cfg.gae_lambda as f32,
                cfg.reward_scale as f32,
                adv,
            );
            for ((r, a), v) in returns.iter_mut().zip(adv.iter()).zip(values) {
                *r = a + v;
            }
        };
        gae_run(&b.values, adv, &mut returns);
        let mut perm: Vec<usize> = (0..n).collect();
        let bs = cfg.ppo_batch.min(n);
        let d = self.in_dim();
        let mut xb = Vec::with_capacity(bs * d);
        let mut rb = Vec::with_capacity(bs);
        let mut dv = vec![0.0f32; bs];
        // Critic warm-up: regress on the λ-returns, then recompute them
        // with the refitted values (GAE with a critic of the wrong reward
        // is mostly noise).
        if cfg.critic_warmup_epochs > 0 {
            for _ in 0..cfg.critic_warmup_epochs {
                perm.shuffle(&mut self.rng);
                for chunk in perm.chunks(bs) {
                    xb.clear();
                    rb.clear();
                    for &i in chunk {
                        xb.extend_from_slice(&b.x[i * d..(i + 1) * d]);
                        rb.push(returns[i]);
                    }
                    let v = self
                        .critic
                        .forward_batch(&self.params[c0..], &xb, &mut ws_c);
                    dv.resize(chunk.len(), 0.0);
                    crate::nn::value_loss(v, &rb, &mut dv);
                    grads.fill(0.0);
                    self.critic.backward_batch(
                        &self.params[c0..],
                        &mut ws_c,
                        &dv,
                        &mut grads[c0..],
                        None,
                    );
                    clip_grad_norm(&mut grads[c0..], cfg.max_grad_norm);
                    self.adam.step(&mut self.params, &grads);
                }
            }
            let values = self
                .critic
                .forward_batch(&self.params[c0..], &b.x, &mut ws_c)
                .to_vec();
            gae_run(&values, adv, &mut returns);
        }
        let mut f = UpdateFigures::default();
        let mut count = 0usize;
        let mut ab = Vec::with_capacity(bs * ACT_DIM);
        let mut lpo = Vec::with_capacity(bs);
        let mut advb = Vec::with_capacity(bs);
        let mut bc_x = Vec::new();
        let mut bc_a = Vec::new();
        let bc_loss = BcLoss::huber_or_half_squared(cfg.bc_huber).with_coef(cfg.bc_weight);
        let ucfg = UpdateConfig {
            likelihood: Likelihood::Censored,
            clip_range: cfg.clip_range,
            clip_range_vf: None,
            vf_coef: cfg.vf_coef,
            ent_coef: cfg.ent_coef,
            bound_coef: 0.0,
            bound: 1.0,
            max_grad_norm: cfg.max_grad_norm,
            separate_grad_clip: false,
            target_kl: None,
            log_std_cap: None,
            // One thread: the other core belongs to the companion.
            parallel: false,
        };
        let mut work = UpdateWork::default();
        for _ in 0..cfg.ppo_epochs {
            perm.shuffle(&mut self.rng);
            for chunk in perm.chunks(bs) {
                let m = chunk.len();
                xb.clear();
                ab.clear();
                lpo.clear();
                advb.clear();
                rb.clear();
                for &i in chunk {
                    xb.extend_from_slice(&b.x[i * d..(i + 1) * d]);
                    ab.extend_from_slice(&b.actions[i * ACT_DIM..(i + 1) * ACT_DIM]);
                    lpo.push(b.logp[i]);
                    advb.push(adv[i]);
                    rb.push(returns[i]);
                }
                if m > 1 {
                    normalise_advantages(&mut advb);
                }
                let bc = (cfg.bc_weight > 0.0).then(|| {
                    self.demo_minibatch(cfg.bc_batch, &mut bc_x, &mut bc_a);
                    BcTerm {
                        obs: &bc_x,
                        labels: &bc_a,
                        loss: bc_loss,
                    }
                });
                let mb = Minibatch {
                    obs: &xb,
                    actions: &ab,
                    logp_old: &lpo,
                    advantages: &advb,
                    returns: &rb,
                    values_old: &[],
                };
                let update = PpoUpdate {
                    actor: &self.actor,
                    critic: &self.critic,
                    cfg: &ucfg,
                    mask: Some(&self.mask),
                };
                let s = update
                    .step(&mut self.params, &mut self.adam, &mb, bc, &mut work)
                    .expect("no target_kl: every minibatch steps");
                f.policy_loss += s.policy_loss;
                f.value_loss += s.value_loss;
                f.approx_kl += s.approx_kl;
                f.clip_fraction += s.clip_fraction;
                f.grad_norm += s.grad_norm;
                count += 1;
            }
        }
        let c = count.max(1) as f64;
        f.policy_loss /= c;
        f.value_loss /= c;
        f.approx_kl /= c;
        f.clip_fraction /= c;
        f.grad_norm /= c;
        f
    }
}

/// Offline adaptation in the in-process SITL core: K inner steps, each
/// flying the step's sampler for `flight_steps_per_inner` env steps on
/// episodes [`adapt_episode_base`]`(seed, k)..` of `scenario`; `on_step`
/// sees each report. A [`Session`] without evaluation, driven by
/// [`drive_offline`]. Returns the adapted policy and the reports.
pub fn adapt_offline(
    policy: &PolicyFile,
    demos: &Demos,
    scenario: &Scenario,
    cfg: &AdaptConfig,
    flight_steps_per_inner: usize,
    seed: u64,
    mut on_step: impl FnMut(&InnerStepReport),
) -> Result<(PolicyFile, Vec<InnerStepReport>), AdaptError> {
    let session_cfg = SessionConfig {
        steps_per_inner: flight_steps_per_inner,
        eval_flights: 0,
        seed,
        identify: false,
    };
    let mut s = Session::new(policy, demos, cfg.clone(), session_cfg)?;
    drive_offline(&mut s, scenario, 0, |r, _| on_step(r))?;
    let f = s.finish();
    Ok((f.adapted, f.reports))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiments::adapt::{auto_demos, evaluate_on};
    use crate::learn::demos::DemoHeader;
    use crate::learn::meta::demo_seed_base;
    use crate::nn::{Activation, ActorCritic};
    use crate::policy::{History, Provenance};
    use crate::sim::env::Env;

    fn small_policy(seed: u64) -> PolicyFile {
        let model = ActorCritic::mlp_64x64(OBS_DIM, ACT_DIM, Activation::Tanh);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let params = model.init::<f32, _>(-0.5, &mut rng);
        PolicyFile::new(model, params, Normaliser::identity(), Provenance::default()).unwrap()
    }

    /// A random policy over a history of `h` steps, with a normaliser that
    /// is not the identity (so that normalisation is exercised).
    fn history_policy(seed: u64, h: usize) -> PolicyFile {
        spec_policy(seed, HistorySpec::new(h))
    }

    /// [`history_policy`] over any history layout.
    fn spec_policy(seed: u64, spec: HistorySpec) -> PolicyFile {
        let d = spec.input_dim();
        let model = ActorCritic::mlp_64x64(d, ACT_DIM, Activation::Tanh);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let params = model.init::<f32, _>(-0.5, &mut rng);
        let mut stats = crate::policy::RunningStats::new(d);
        for _ in 0..50 {
            let x: Vec<f64> = (0..d).map(|_| rng.random_range(-0.5..0.5)).collect();
            stats.push(&x);
        }
        let norm = Normaliser::from_stats(&stats).unwrap();
        PolicyFile::with_history(model, params, norm, spec, Provenance::default()).unwrap()
    }

    fn meta() -> PolicyFile {
        PolicyFile::load(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/policies/meta-default.json"
        ))
        .unwrap()
    }

    fn demos(sc: &str, episodes: usize) -> Demos {
        auto_demos(&Scenario::shipped(sc).unwrap(), demo_seed_base(0), episodes)
    }

    fn fast_cfg() -> AdaptConfig {
        AdaptConfig {
            bc_steps: 20,
            disc_pretrain_steps: 20,
            ..AdaptConfig::default()
        }
    }

    #[test]
    fn segments_become_a_batch_with_terminal_and_truncated_ends() {
        let policy = small_policy(1);
        let mut ad = Adapter::new(&policy, &demos("default", 1), fast_cfg(), 3).unwrap();
        let o = |v: f64| -> Obs { std::array::from_fn(|d| v + 0.01 * d as f64) };
        let last = o(0.4);
        let rollout = vec![
            Segment {
                obs: vec![o(0.1), o(0.2), o(0.3)],
                actions: vec![[0.1, 0.2], [1.0, -1.0], [0.0, 0.5]],
                inputs: vec![],
                end: SegmentEnd::Terminal,
            },
            Segment::new(SegmentEnd::Terminal),
            Segment {
                obs: vec![o(-0.1), o(-0.2)],
                actions: vec![[0.3, 0.3], [2.0, -0.2]],
                inputs: vec![],
                end: SegmentEnd::Truncated {
                    last_obs: last,
                    last_input: vec![],
                },
            },
        ];
        let b = ad.build_batch(&rollout, 1).unwrap();
        assert_eq!(b.dones, vec![false, false, true, false, true]);
        assert_eq!(b.terminal, 1);
        assert_eq!(b.bootstrap[..4], [0.0; 4]);
        // γ V(last_obs) from the critic, independently.
        let a = ad.a_len();
        let x = ad.normaliser.apply(&last);
        let mut ws = MlpWorkspace::new();
        let v = ad
            .critic
            .forward_batch(&ad.params[a + ACT_DIM..], &x, &mut ws)[0];
        assert!((b.bootstrap[4] - 0.99 * v).abs() < 1e-6);
        // What was flown beyond the bound is taken as clipped.
        assert_eq!(&b.actions[8..10], &[1.0, -0.2]);
        assert_eq!(b.rows.len(), 5 * DISC_IN);
        // GAE stops at each segment's end: the terminal step's advantage is
        // r − V(s), the truncated one's r + γV(last) − V(s).
        let r = [1.0f32; 5];
        let mut adv = [0.0f32; 5];
        gae(
            &r,
            &b.bootstrap,
            &b.values,
            &b.dones,
            &[0.0],
            1,
            0.99,
            0.95,
            1.0,
            &mut adv,
        );
        assert!((adv[2] - (1.0 - b.values[2])).abs() < 1e-6);
        assert!((adv[4] - (1.0 + b.bootstrap[4] - b.values[4])).abs() < 1e-6);
        // Malformed rollouts are refused with the segment named.
        let mut bad = rollout.clone();
        bad[2].actions.pop();
        assert!(matches!(
            ad.build_batch(&bad, 1),
            Err(AdaptError::BadSegment { segment: 2, .. })
        ));
        let mut bad = rollout.clone();
        bad[0].obs[1][3] = f64::NAN;
        assert!(matches!(
            ad.inner_step(&bad),
            Err(AdaptError::BadSegment { segment: 0, .. })
        ));
        assert!(matches!(
            ad.inner_step(&rollout[1..2]),
            Err(AdaptError::NoSamples { step: 1 })
        ));
        assert_eq!(ad.steps_done(), 0);
    }

    #[test]
    fn mismatched_or_empty_demos_are_refused() {
        let policy = small_policy(2);
        let good = demos("default", 1);
        let mut d = good.clone();
        d.header.obs_layout = "drone2d-obs/0".into();
        assert!(matches!(
            Adapter::new(&policy, &d, fast_cfg(), 0),
            Err(AdaptError::ObsLayout { .. })
        ));
        let mut d = good.clone();
        d.header = DemoHeader {
            action_mapping: "a -> u = a".into(),
            ..d.header
        };
        let e = Adapter::new(&policy, &d, fast_cfg(), 0).err().unwrap();
        assert!(matches!(e, AdaptError::ActionMapping { .. }));
        assert!(e.to_string().contains("a -> u = a"), "{e}");
        let mut d = good.clone();
        d.pairs.clear();
        assert!(matches!(
            Adapter::new(&policy, &d, fast_cfg(), 0),
            Err(AdaptError::Demos(GailError::NoExpertPairs))
        ));
        let bad_cfg = AdaptConfig {
            steps: 0,
            ..AdaptConfig::default()
        };
        assert!(matches!(
            Adapter::new(&policy, &good, bad_cfg, 0),
            Err(AdaptError::Config(_))
        ));
        for bad in [
            AdaptConfig {
                prox_l2: -1.0,
                ..AdaptConfig::default()
            },
            AdaptConfig {
                other_lr_scale: f64::NAN,
                ..AdaptConfig::default()
            },
            AdaptConfig {
                bc_early_weight: 0.5,
                ..AdaptConfig::default()
            },
        ] {
            assert!(matches!(bad.validate(), Err(AdaptError::Config(_))));
        }
    }

    #[test]
    fn frozen_parameters_move_only_at_their_reduced_rate() {
        let policy = small_policy(4);
        let demos = demos("heavy", 1);
        // The first layer's weights: frozen under InOutBiases.
        let moved = |cfg: AdaptConfig| {
            let ad = Adapter::new(&policy, &demos, cfg, 3).unwrap();
            let first = ad.actor.layers()[0];
            (first.w_offset..first.b_offset)
                .map(|i| (ad.params[i] - ad.mask.anchor[i]).abs())
                .sum::<f32>()
        };
        let base = AdaptConfig {
            bc_early_steps: 30,
            bc_early_weight: 3.0,
            ..fast_cfg()
        };
        assert_eq!(moved(base.clone()), 0.0);
        let slow = moved(AdaptConfig {
            other_lr_scale: 0.01,
            ..base.clone()
        });
        let fast = moved(AdaptConfig {
            other_lr_scale: 1.0,
            ..base
        });
        assert!(slow > 0.0 && fast > 10.0 * slow, "{slow} vs {fast}");
    }

    #[test]
    fn diverging_updates_are_rolled_back_then_refused() {
        let policy = small_policy(4);
        let sc = Scenario::shipped("heavy").unwrap();
        let cfg = AdaptConfig {
            policy_lr: 1e4,
            bc_lr: 1e4,
            max_rollbacks: 2,
            ..fast_cfg()
        };
        let mut ad = Adapter::new(&policy, &demos("heavy", 1), cfg, 5).unwrap();
        let before = ad.params.clone();
        let disc_before = ad.disc.params.clone();
        let mut s = ad.sampler(1);
        let segs = collect_offline(&sc, &mut s, 300, 77);
        let r = ad.inner_step(&segs).unwrap();
        assert!(r.rolled_back, "{r:?}");
        assert!(r.rollback_reason.is_some());
        assert_eq!(ad.params, before, "policy restored");
        assert_eq!(ad.disc.params, disc_before, "discriminator restored");
        assert_eq!(ad.steps_done(), 1);
        match ad.inner_step(&segs) {
            Err(AdaptError::Diverged {
                step: 2, count: 2, ..
            }) => {}
            other => panic!("expected Diverged, got {other:?}"),
        }
        assert_eq!(ad.params, before);
        // A sane configuration on the same data does not roll back.
        let mut ok = Adapter::new(&policy, &demos("heavy", 1), fast_cfg(), 5).unwrap();
        let r = ok.inner_step(&segs).unwrap();
        assert!(!r.rolled_back, "{r:?}");
        assert_ne!(ok.params, before);
    }

    #[test]
    fn offline_collection_flies_exactly_the_budget_within_bounds() {
        let policy = small_policy(6);
        let sc = Scenario::shipped("default").unwrap();
        let ad = Adapter::new(&policy, &demos("default", 1), fast_cfg(), 0).unwrap();
        let mut s = ad.sampler(9);
        let segs = collect_offline(&sc, &mut s, 1234, 5000);
        assert_eq!(segs.iter().map(|s| s.obs.len()).sum::<usize>(), 1234);
        assert!(segs.iter().all(|s| s.obs.len() == s.actions.len()));
        assert!(segs
            .iter()
            .flat_map(|s| &s.actions)
            .all(|a| a.iter().all(|v| (-1.0..=1.0).contains(v))));
        assert!(matches!(
            segs.last().unwrap().end,
            SegmentEnd::Truncated { .. }
        ));
        // Exploration: the sampler does not fly the deterministic action.
        let mut det = policy.policy();
        let o = segs[0].obs[3];
        assert_ne!(det.act(&o), segs[0].actions[3]);
        assert!(collect_offline(&sc, &mut s, 0, 1).is_empty());
    }

    #[test]
    fn adaptation_is_deterministic_for_a_seed() {
        let policy = small_policy(7);
        let sc = Scenario::shipped("windy").unwrap();
        let d = demos("windy", 1);
        let cfg = AdaptConfig {
            steps: 2,
            ..fast_cfg()
        };
        let run = |seed| adapt_offline(&policy, &d, &sc, &cfg, 200, seed, |_| {}).unwrap();
        let (a, ra) = run(3);
        let (b, rb) = run(3);
        assert_eq!(a.params(), b.params());
        assert_eq!(ra.len(), 2);
        assert_eq!(
            ra.iter().map(|r| r.policy_loss).collect::<Vec<_>>(),
            rb.iter().map(|r| r.policy_loss).collect::<Vec<_>>()
        );
        let (c, _) = run(4);
        assert_ne!(a.params(), c.params());
        // The input policy's σ and architecture are kept; provenance records the adaptation.
        assert_eq!(a.log_std(), policy.log_std());
        let ev = a.provenance.evaluation.as_ref().unwrap();
        assert_eq!(ev["adaptation"]["inner_steps"], 2);
        assert_eq!(ev["adaptation"]["rollout_pairs"], 400);
        assert_eq!(a.provenance.env_steps, policy.provenance.env_steps + 400);
    }

    #[test]
    fn a_tiny_budget_adaptation_improves_the_meta_policy_on_a_shifted_task() {
        // Wind: the meta-policy (trained on default-like dynamics) drifts;
        // 3 inner steps of 720 flight steps on 4 AUTO demo episodes.
        let sc = Scenario::shipped("windy").unwrap();
        let meta = meta();
        let cfg = AdaptConfig {
            steps: 3,
            ..AdaptConfig::default()
        };
        let (adapted, reports) =
            adapt_offline(&meta, &demos("windy", 4), &sc, &cfg, 720, 1, |_| {}).unwrap();
        assert!(reports.iter().all(|r| !r.rolled_back && r.samples == 720));
        let before = evaluate_on(&mut meta.policy(), &sc, 1000, 40, |_| {});
        let after = evaluate_on(&mut adapted.policy(), &sc, 1000, 40, |_| {});
        assert!(
            after.mean_return > before.mean_return * 1.05,
            "{:.1} -> {:.1}",
            before.mean_return,
            after.mean_return
        );
        assert_eq!(choose(&before, &after), Choice::Adapted);
        assert_eq!(choose(&after, &before), Choice::Original);
    }

    /// The network inputs of a history policy over `segs` by the documented
    /// rules, independently of the sampler: each segment is one episode's
    /// run of steps at `t0[i]..` (a gap in t = steps flown by someone else).
    fn replayed(spec: HistorySpec, segs: &[Segment], t: &[Vec<u32>], episode: &[u32]) -> Vec<f64> {
        use crate::policy::history::{replay_inputs, RecordedStep};
        replay_inputs(
            spec,
            segs.iter().zip(t).zip(episode).flat_map(|((s, t), &e)| {
                s.obs
                    .iter()
                    .zip(&s.actions)
                    .zip(t)
                    .map(move |((o, a), &t)| RecordedStep {
                        episode: e,
                        t,
                        obs: o,
                        action: *a,
                    })
            }),
        )
    }

    #[test]
    fn a_history_learner_trains_on_exactly_the_inputs_the_sampler_flew() {
        let spec = HistorySpec::new(3);
        let d = spec.input_dim();
        let policy = history_policy(11, 3);
        // Hover-like means (the output layer's weights shrunk) so that the
        // random network flies the 30 steps without crashing.
        let mut policy = policy;
        {
            let model = policy.model().clone();
            let mut p = policy.params().to_vec();
            let parts = model.split_mut(&mut p);
            model
                .actor
                .layer_mut(parts.actor, 2)
                .w
                .iter_mut()
                .for_each(|w| *w *= 0.05);
            policy = PolicyFile::with_history(
                model,
                p,
                policy.normaliser().clone(),
                spec,
                Provenance::default(),
            )
            .unwrap();
        }
        let sc = Scenario::shipped("heavy").unwrap();
        let mut ad = Adapter::new(&policy, &demos("heavy", 1), fast_cfg(), 2).unwrap();
        let mut s = ad.sampler(5);
        // One episode flown by hand: the sampler from the throw (t = 0) to
        // t = 11, a hand-back (AUTO flies t = 12..19, the sampler is not
        // asked), then the sampler again from a fresh history, as the
        // companion resets it when it takes control back.
        let mut env = Env::new(sc.params);
        let seed = 4242;
        let mut obs = sc.reset(&mut env, seed);
        let mut auto = crate::control::ObsPilot::new(&sc.episode_params(seed));
        s.reset();
        let mut flown = Vec::new();
        let mut segs = vec![Segment::new(SegmentEnd::Terminal)];
        let mut ts = vec![Vec::new()];
        for t in 0..30u32 {
            let ours = !(12..20).contains(&t);
            if t == 20 {
                s.reset();
                segs.push(Segment::new(SegmentEnd::Terminal));
                ts.push(Vec::new());
            }
            let a = if ours { s.act(&obs) } else { auto.act(&obs) };
            let r = env.step(a);
            if t == 0 {
                s.history_break();
            }
            if ours {
                let seg = segs.last_mut().unwrap();
                flown.extend_from_slice(s.last_input());
                seg.inputs.extend_from_slice(s.last_input());
                seg.obs.push(obs);
                seg.actions.push(a);
                ts.last_mut().unwrap().push(t);
            }
            if t == 11 || t == 29 {
                segs.last_mut().unwrap().end = SegmentEnd::Truncated {
                    last_obs: r.obs,
                    last_input: s.input_at(&r.obs),
                };
            }
            assert!(!r.done, "the test needs one long episode");
            obs = r.obs;
        }
        // The sampler's history follows the documented rules: broken after
        // the throw step, forgotten over the hand-back.
        assert_eq!(flown, replayed(spec, &segs, &ts, &[0, 0]));
        let mut fresh = vec![0.0; d];
        History::new(spec).features(&segs[0].obs[1], &mut fresh);
        assert_eq!(&flown[d..2 * d], &fresh[..], "t = 1 starts afresh");
        assert_ne!(&flown[2 * d..3 * d], &fresh[..]);
        // ... then the offline collector's episodes (several throws, a cut
        // by the budget).
        let mut s2 = ad.sampler(6);
        let more = collect_offline(&sc, &mut s2, 700, 99);
        assert!(more.len() >= 2);
        let eps: Vec<u32> = (0..more.len() as u32).collect();
        let tt: Vec<Vec<u32>> = more
            .iter()
            .map(|s| (0..s.obs.len() as u32).collect())
            .collect();
        let want = replayed(spec, &more, &tt, &eps);
        assert_eq!(
            more.iter()
                .flat_map(|s| s.inputs.clone())
                .collect::<Vec<_>>(),
            want
        );
        segs.extend(more);
        // The learner's inputs are those, normalised, row for row, and the
        // bootstrap of a truncated end reads the input had the flight gone on.
        let b = ad.build_batch(&segs, 1).unwrap();
        let raw: Vec<f64> = segs.iter().flat_map(|s| s.inputs.clone()).collect();
        let mut x = vec![0.0f32; raw.len()];
        policy.normaliser().apply_flat(&raw, &mut x);
        assert_eq!(b.x, x);
        let SegmentEnd::Truncated {
            last_input,
            last_obs,
        } = &segs[0].end
        else {
            panic!("truncated")
        };
        let mut h = History::new(spec);
        for (o, a) in segs[0].obs.iter().zip(&segs[0].actions).skip(1) {
            h.push(o, *a);
        }
        let mut li = vec![0.0; d];
        h.features(last_obs, &mut li);
        assert_eq!(last_input, &li);
        let mut lx = vec![0.0f32; d];
        policy.normaliser().apply_flat(last_input, &mut lx);
        let a = ad.a_len();
        let v = ad
            .critic
            .forward_batch(&ad.params[a + ACT_DIM..], &lx, &mut MlpWorkspace::new())[0];
        assert!((b.bootstrap[11] - 0.99 * v).abs() < 1e-6);
        // The discriminator sees the observations alone.
        assert_eq!(
            &b.rows[..DISC_IN],
            &ad.disc.pair_row(&segs[0].obs[0], &b.actions[..2])[..]
        );
        // Inputs that do not belong to their steps are refused, never trained on.
        let mut shifted = segs.clone();
        shifted[1].inputs.rotate_left(d);
        let mut missing = segs.clone();
        missing[0].inputs.clear();
        let mut short = segs.clone();
        short[0].end = SegmentEnd::Truncated {
            last_obs: *last_obs,
            last_input: vec![],
        };
        let mut cases = vec![(shifted, 1), (missing, 0), (short, 0)];
        if spec.zoom {
            // A row whose magnified errors are another observation's.
            let mut zoomed = segs.clone();
            zoomed[1].inputs[2 * d - 1] += 0.5;
            cases.push((zoomed, 1));
        }
        for (bad, k) in cases {
            match ad.inner_step(&bad) {
                Err(AdaptError::BadSegment { segment, what, .. }) => {
                    assert_eq!(segment, k, "{what}")
                }
                other => panic!("expected BadSegment, got {other:?}"),
            }
        }
        assert!(ad.inner_step(&segs).is_ok());
    }

    #[test]
    fn a_history_policy_adapts_offline_and_keeps_its_history() {
        // Every layout: drone2d-hist/2's rows end with the mean action and
        // drone2d-hist/3's with the magnified errors after it, which the
        // segment check must accept as flown.
        for spec in [
            HistorySpec::new(4),
            HistorySpec::with_mean(4),
            HistorySpec::with_zoom(4),
        ] {
            adapts_offline_and_keeps(spec);
        }
    }

    fn adapts_offline_and_keeps(spec: HistorySpec) {
        let policy = spec_policy(12, spec);
        let sc = Scenario::shipped("weak-rear-motor").unwrap();
        let cfg = AdaptConfig {
            steps: 2,
            ..fast_cfg()
        };
        let (adapted, reports) = adapt_offline(
            &policy,
            &demos("weak-rear-motor", 1),
            &sc,
            &cfg,
            300,
            3,
            |_| {},
        )
        .unwrap();
        assert_eq!(reports.len(), 2);
        for r in &reports {
            assert!(!r.rolled_back, "{r:?}");
            for v in [
                r.disc_loss,
                r.policy_loss,
                r.value_loss,
                r.bc_loss,
                r.approx_kl,
            ] {
                assert!(v.is_finite(), "{r:?}");
            }
        }
        // By default a history policy adapts every bias (BitFit), and only them.
        let hidden = policy.model().actor.layers()[1];
        let (before, after) = (policy.actor_params(), adapted.actor_params());
        let b = hidden.b_offset..hidden.b_offset + hidden.outputs;
        assert_ne!(before[b.clone()], after[b]);
        assert_eq!(
            before[hidden.w_offset..hidden.b_offset],
            after[hidden.w_offset..hidden.b_offset]
        );
        assert_eq!(
            Trainable::Auto.resolve(HistorySpec::NONE),
            Trainable::InOutBiases
        );
        assert_eq!(adapted.history(), spec);
        let text = adapted.to_json();
        assert!(
            text.contains(crate::policy::POLICY_FORMAT_V2),
            "saved as v2"
        );
        let back = PolicyFile::from_json(text.as_bytes()).unwrap();
        assert_eq!(back.history(), spec);
        assert_eq!(back.params(), adapted.params());
        assert_eq!(back.normaliser(), policy.normaliser());
        let ev = evaluate_on(&mut back.policy(), &sc, 5000, 3, |_| {});
        assert!(ev.mean_return.is_finite());
    }

    #[test]
    fn demos_that_cannot_give_the_history_are_refused() {
        let policy = history_policy(13, 2);
        let good = demos("default", 2);
        assert!(Adapter::new(&policy, &good, fast_cfg(), 0).is_ok());
        let second = good.pairs.iter().position(|p| p.episode == 1).unwrap();
        let mut gap = good.clone();
        gap.pairs.remove(10);
        let mut no_start = good.clone();
        no_start.pairs.drain(second..second + 5);
        let mut split = good.clone();
        split.pairs.push(good.pairs[0]);
        let cases = [
            ("a gap", gap, 11, "t"),
            ("no start", no_start, second + 1, "t"),
            ("split episode", split, good.pairs.len() + 1, "episode"),
        ];
        for (what, d, pair, field) in cases {
            let e = Adapter::new(&policy, &d, fast_cfg(), 0).err().unwrap();
            match &e {
                AdaptError::DemoHistory {
                    pair: p,
                    field: f,
                    len: 2,
                    ..
                } => {
                    assert_eq!((*p, *f), (pair, field), "{what}: {e}")
                }
                other => panic!("{what}: expected DemoHistory, got {other:?}"),
            }
            assert!(e.to_string().contains(&format!("field {field}")), "{e}");
            // A memoryless policy does not read a history: the same demos serve.
            assert!(
                Adapter::new(&small_policy(1), &d, fast_cfg(), 0).is_ok(),
                "{what}"
            );
        }
    }

    #[test]
    fn adapter_and_sampler_can_move_to_a_flight_thread() {
        fn send<T: Send>() {}
        fn clone<T: Clone>() {}
        send::<Adapter>();
        send::<Sampler>();
        clone::<Sampler>();
    }

    #[test]
    fn choose_keeps_the_original_unless_strictly_better_on_the_same_episodes() {
        let s = |ret: f64, n: usize| EvalSummary {
            episodes: n,
            mean_return: ret,
            median_return: ret,
            std_return: 0.0,
            failure_rate: 0.0,
            mean_length: 500.0,
            arrival_rate: 1.0,
            mean_final_distance_m: 0.1,
            first_seed: 1000,
        };
        assert_eq!(choose(&s(100.0, 5), &s(101.0, 5)), Choice::Adapted);
        assert_eq!(choose(&s(100.0, 5), &s(100.0, 5)), Choice::Original);
        assert_eq!(choose(&s(100.0, 5), &s(200.0, 4)), Choice::Original);
        assert_eq!(choose(&s(100.0, 5), &s(f64::NAN, 5)), Choice::Original);
        assert_eq!(choose(&s(100.0, 0), &s(200.0, 0)), Choice::Original);
    }
}
