//! Generative Adversarial Imitation Learning (Ho & Ermon 2016; the paper's
//! §3.2) over the PPO learner of [`super::ppo`].
//!
//! # Discriminator and loss
//!
//! The discriminator is an MLP (2×64 tanh, Adam at 3·10⁻⁴, the paper's
//! Table 2) on one row per state–action pair: the observation normalised by
//! the discriminator's own frozen [`Normaliser`] (fitted on the expert's
//! observations, so a refit of the policy's normaliser never shifts the
//! discriminator's inputs), the action clipped to [-1, 1]² as the env
//! executed it (the expert's recorded actions are clipped too; an unclipped
//! Gaussian sample beyond ±1 would be a give-away that says nothing about
//! behaviour), and an absorbing-state flag (see below). Its output is a
//! logit `z`; `D = σ(z)` is, **in the paper's convention**, the probability
//! that the pair comes from the *policy* (expert → 0, policy → 1), and the
//! loss is the paper's eq. (2):
//!
//! ```text
//! L(φ) = −E_π[log D(s,a)] − E_E[log(1 − D(s,a))] − c_H · E[H(D)]
//!      =  E_π[softplus(−z)] + E_E[softplus(z)]   − c_H · E[H(σ(z))]
//! ```
//!
//! evaluated on minibatches of `disc_batch` expert and `disc_batch` policy
//! rows (Table 2's batch 64).
//!
//! # Reward for the generator
//!
//! `r(s,a) = −log D(s,a) = softplus(−z)` with the paper's `D`: it is large
//! when the discriminator believes the pair is the expert's (`D → 0`) and
//! goes to 0 when it is sure the pair is the policy's (`D → 1`). (The
//! paper's prose after eq. (2) describes `D ≈ 1` as "expert-like", which
//! contradicts its own loss; we follow the loss.) We chose this form over the
//! alternatives because:
//!
//! * `log(1 − D) = −softplus(z)` (the original GAN generator objective in
//!   this convention) is never positive: every extra step costs reward, so a
//!   PPO learner is paid to crash early — the opposite of this task, where
//!   the expert flies the full 500 steps. It also saturates (vanishing
//!   differences between pairs) exactly where `D → 0`, i.e. for the pairs we
//!   most want to tell apart from slightly worse ones.
//! * the logit `−z = log(1 − D) − log D` (AIRL-style) has no fixed sign, so
//!   whether surviving pays changes during training.
//! * `−log D ≥ 0` is a survival bonus, which agrees with the env's own
//!   shaped reward (positive while flying, −10 and the end on failure) and
//!   with the expert's behaviour; it does not saturate while the
//!   discriminator still wins (`D → 1`), which is the situation early in
//!   training. It is reported unscaled and multiplied by `reward_scale`
//!   (0.01, Table 2) in the learner's GAE.
//!
//! The env's reward is never used by the learner; it is only reported.
//!
//! # Failure modes guarded
//!
//! * **Discriminator overfitting** (1000 expert pairs are few; measured: with
//!   16 unconditional steps per iteration `D` reaches 0.99 on policy pairs
//!   and 0.005 on expert pairs within 2M env steps, the reward collapses to
//!   ~0.01 everywhere and the policy's return falls from its peak):
//!   - accuracy-gated steps: an iteration's discriminator steps stop as soon
//!     as one minibatch is classified with `disc_max_accuracy` (0.8), so `D`
//!     stays near the point where its reward still orders pairs;
//!   - at most `disc_steps` minibatch steps per policy iteration;
//!   - L2 on its weights (`disc_weight_decay`, Table 2's 10⁻³);
//!   - Ho & Ermon's entropy bonus on its output (`disc_entropy_coef`, 10⁻³);
//!   - optional instance noise on its inputs (`disc_input_noise`).
//!
//!   A gradient penalty would need second derivatives of the MLP, which
//!   [`crate::nn`] does not have.
//! * **Absorbing-state bias** at episode ends (Kostrikov et al. 2019, DAC).
//!   Time-limit ends are not absorbing (the episode would have gone on): PPO
//!   bootstraps them with `γ V(s_T)` as for the env reward. At a *failure*
//!   end the default (`absorbing = false`) cuts GAE: the value after a
//!   failure is 0, which is the lower bound of `−log D ≥ 0`, i.e. failing
//!   forfeits all future imitation reward. That is exactly DAC's solution
//!   when the expert never fails (its learned `D(absorbing) → 1`, reward 0).
//!   With `absorbing = true` the DAC state is learned: each failure end adds
//!   one absorbing row (zeros, flag 1) to its side's data, and the policy's
//!   reward at a failure step becomes `r(s,a) + γ/(1−γ) · r_abs` with
//!   `r_abs = −log D(absorbing)`. Measured here it is harmful: the absorbing
//!   row is one row per episode, so `D` learns it slowly, and until it does
//!   `r_abs ≈ ln 2` times γ/(1−γ) = 99 pays ≈ 69 for crashing at once, more
//!   than surviving a hundred steps; the learner then learns to crash
//!   (GAIL alone: return 96 against 4,021 without it, `docs/results.md`;
//!   inside Reptile + GAIL, where behaviour cloning dominates, it is
//!   harmless). It is kept for demonstrations that do fail (low-quality
//!   experts), where the lower bound would be wrong. A demo pair marked `done` counts as a failure end
//!   when its `t + 1 < max_steps`.
//!
//! # Behaviour cloning (Algorithm 2, line 10)
//!
//! The paper's Algorithm 2 has three steps per inner iteration: "train π_s
//! by imitating E_s" (10), train `D_s` (11), update π_s to maximise the
//! score of `D_s` (12). `bc_steps > 0` implements line 10 as minibatch
//! steps of `½‖μ(s) − a_E‖²` between the actor's mean and the expert's
//! action ([`super::bc`], [`BcShape::HalfSquared`]; its own Adam, at the start of an iteration so that PPO's
//! importance ratios refer to the policy that collected the rollout).
//! `bc_steps = 0` is plain GAIL.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::bc::{BcLoss, BcShape};
use super::demos::DemoPair;
use super::ppo::{IterStats, Ppo};
use crate::control::ObsPilot;
use crate::nn::{Activation, Adam, AdamConfig, InitGains, Mlp, MlpWorkspace};
use crate::policy::history::{replay_inputs, HistorySpec, RecordedStep};
use crate::policy::normaliser::{Normaliser, RunningStats};
use crate::sim::params::TaskParams;
use crate::sim::vec_env::{EpisodeEnd, VecEnv};
use crate::sim::Action;
use crate::sim::{Obs, ACT_DIM, OBS_DIM};

/// Width of a discriminator input row: normalised observation, clipped
/// action, absorbing flag.
pub const DISC_IN: usize = OBS_DIM + ACT_DIM + 1;

/// GAIL hyper-parameters (the discriminator's, the reward's and line 10's).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GailConfig {
    /// Hidden widths of the discriminator (Table 2: 2 × 64).
    pub disc_hidden: Vec<usize>,
    /// Discriminator Adam learning rate (Table 2: 3·10⁻⁴).
    pub disc_lr: f64,
    /// Expert rows and policy rows per discriminator minibatch (Table 2: 64).
    pub disc_batch: usize,
    /// Discriminator minibatch steps per policy iteration.
    pub disc_steps: usize,
    /// L2 coefficient on the discriminator's parameters (Table 2: 10⁻³).
    pub disc_weight_decay: f64,
    /// Weight of the entropy bonus on `D`'s output.
    pub disc_entropy_coef: f64,
    /// Std of Gaussian noise added to every discriminator training row
    /// (normalised observation and action; instance noise), 0 = none.
    pub disc_input_noise: f64,
    /// Skip the rest of an iteration's discriminator steps once a
    /// minibatch is classified with at least this accuracy (1 = never skip).
    pub disc_max_accuracy: f64,
    /// Multiplies `−log D` in the learner's GAE (Table 2: 0.01).
    pub reward_scale: f64,
    /// Learn the reward of an absorbing state after failure ends (DAC).
    pub absorbing: bool,
    /// Behaviour-cloning minibatch steps per iteration (Algorithm 2 line 10; 0 = plain GAIL).
    pub bc_steps: usize,
    /// Expert pairs per behaviour-cloning minibatch.
    pub bc_batch: usize,
    /// Behaviour-cloning Adam learning rate.
    pub bc_lr: f64,
    /// DAgger-style relabelling (needs a teacher, [`Gail::set_teacher`]):
    /// line 10's behaviour cloning fits the teacher's labels of the states
    /// the policy itself visited in this task's rollouts so far, instead of
    /// the demonstrations' states, after each PPO update.
    pub dagger: bool,
    /// Loss weight of relabelled states in which the teacher's recovery
    /// planner flies (the throw recoveries).
    pub dagger_recovery_weight: f64,
    /// Loss weight of relabelled states within `dagger_early_steps` of an
    /// episode start (multiplies the recovery weight).
    pub dagger_early_weight: f64,
    /// See `dagger_early_weight`.
    pub dagger_early_steps: u32,
}

impl Default for GailConfig {
    fn default() -> Self {
        GailConfig {
            disc_hidden: vec![64, 64],
            disc_lr: 3e-4,
            disc_batch: 64,
            disc_steps: 16,
            disc_weight_decay: 1e-3,
            disc_entropy_coef: 1e-3,
            disc_input_noise: 0.0,
            disc_max_accuracy: 0.8,
            reward_scale: 0.01,
            absorbing: false,
            bc_steps: 0,
            bc_batch: 64,
            bc_lr: 3e-4,
            dagger: false,
            dagger_recovery_weight: 10.0,
            dagger_early_weight: 3.0,
            dagger_early_steps: 100,
        }
    }
}

impl GailConfig {
    /// Checks the values are usable.
    pub fn validate(&self) -> Result<(), GailError> {
        let bad = |m: String| Err(GailError::Config(m));
        if self.disc_hidden.is_empty() || self.disc_hidden.contains(&0) {
            return bad("disc_hidden widths must be positive".into());
        }
        for (k, v) in [
            ("disc_lr", self.disc_lr),
            ("reward_scale", self.reward_scale),
            ("bc_lr", self.bc_lr),
            ("dagger_recovery_weight", self.dagger_recovery_weight),
            ("dagger_early_weight", self.dagger_early_weight),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return bad(format!("{k} must be positive, got {v}"));
            }
        }
        for (k, v) in [
            ("disc_weight_decay", self.disc_weight_decay),
            ("disc_entropy_coef", self.disc_entropy_coef),
            ("disc_input_noise", self.disc_input_noise),
            ("disc_max_accuracy", self.disc_max_accuracy),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return bad(format!("{k} must be >= 0, got {v}"));
            }
        }
        if self.disc_batch == 0 || self.bc_batch == 0 {
            return bad("disc_batch and bc_batch must be positive".into());
        }
        Ok(())
    }
}

/// Why a GAIL learner could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GailError {
    /// No expert state–action pair to imitate.
    #[error("the expert demonstrations hold no state-action pairs")]
    NoExpertPairs,
    /// An unusable hyper-parameter.
    #[error("invalid GAIL configuration: {0}")]
    Config(String),
    /// A parameter vector of the wrong length.
    #[error(
        "discriminator parameter vector has {found} values, the architecture needs {expected}"
    )]
    ParamLength {
        /// What the architecture needs.
        expected: usize,
        /// What was given.
        found: usize,
    },
    /// NaN or infinite values in the demonstrations.
    #[error("expert pair {index}: non-finite observation or action")]
    NonFinite {
        /// Index of the pair.
        index: usize,
    },
}

/// `ln(1 + eˣ)` without overflow.
#[inline]
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// `1 / (1 + e⁻ᶻ)` without overflow.
#[inline]
pub fn sigmoid(z: f32) -> f32 {
    if z >= 0.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        let e = z.exp();
        e / (1.0 + e)
    }
}

/// The generator's reward for a discriminator logit `z` (with `D = σ(z)` the
/// probability of "policy"): `−log D = softplus(−z)`, ≥ 0, larger for more
/// expert-like pairs.
#[inline]
pub fn gail_reward(z: f32) -> f32 {
    softplus(-z)
}

/// Loss of eq. (2) with the entropy bonus over one batch whose first
/// `n_expert` logits are expert rows and the rest policy rows; writes
/// ∂loss/∂z into `d_logits` and returns (loss, expert rows classified
/// expert, policy rows classified policy).
pub fn disc_loss(
    logits: &[f32],
    n_expert: usize,
    entropy_coef: f32,
    d_logits: &mut [f32],
) -> (f64, usize, usize) {
    assert_eq!(logits.len(), d_logits.len(), "one gradient per logit");
    assert!(
        n_expert > 0 && n_expert < logits.len(),
        "both sides present"
    );
    let n_pol = logits.len() - n_expert;
    let (we, wp) = (1.0 / n_expert as f64, 1.0 / n_pol as f64);
    let wh = entropy_coef as f64 / logits.len() as f64;
    let (mut loss, mut ok_e, mut ok_p) = (0.0f64, 0, 0);
    for (i, (&z, d)) in logits.iter().zip(d_logits.iter_mut()).enumerate() {
        let zf = z as f64;
        let p = sigmoid(z) as f64;
        // H(p) = −p ln p − (1−p) ln(1−p); dH/dz = −z p (1 − p).
        let h = softplus(z) as f64 - zf * p;
        loss -= wh * h;
        let mut g = wh * zf * p * (1.0 - p);
        if i < n_expert {
            loss += we * softplus(z) as f64;
            g += we * p;
            ok_e += usize::from(z < 0.0);
        } else {
            loss += wp * softplus(-z) as f64;
            g += wp * (p - 1.0);
            ok_p += usize::from(z > 0.0);
        }
        *d = g as f32;
    }
    (loss, ok_e, ok_p)
}

/// Figures of one discriminator minibatch step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct DiscStep {
    /// Loss of eq. (2) with the entropy bonus.
    pub loss: f64,
    /// Fraction of expert rows classified expert (`z < 0`).
    pub acc_expert: f64,
    /// Fraction of policy rows classified policy (`z > 0`).
    pub acc_policy: f64,
}

/// The GAIL discriminator: architecture, flat parameters (a Reptile
/// meta-learner interpolates them like the policy's), frozen input
/// normaliser and optimiser.
#[derive(Clone, Debug)]
pub struct Discriminator {
    /// Architecture `DISC_IN → hidden → 1` (tanh).
    pub mlp: Mlp,
    /// Flat parameters ([`Mlp`] layout).
    pub params: Vec<f32>,
    /// Normalises the observation part of every row.
    pub normaliser: Normaliser,
    adam: Adam<f32>,
    ws: MlpWorkspace<f32>,
    grads: Vec<f32>,
    batch: Vec<f32>,
    d_out: Vec<f32>,
}

impl Discriminator {
    /// The architecture for `hidden` widths.
    pub fn architecture(hidden: &[usize]) -> Result<Mlp, GailError> {
        let mut sizes = vec![DISC_IN];
        sizes.extend(hidden);
        sizes.push(1);
        Mlp::new(&sizes, Activation::Tanh).map_err(|e| GailError::Config(e.to_string()))
    }

    /// Fresh parameters: orthogonal, `√2` hidden gain, 0.01 on the output
    /// so that every pair starts at `D ≈ ½` (reward `ln 2`).
    pub fn init_params(cfg: &GailConfig, seed: u64) -> Result<Vec<f32>, GailError> {
        let mlp = Self::architecture(&cfg.disc_hidden)?;
        let mut p = vec![0.0f32; mlp.n_params()];
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6469_7363);
        mlp.init_orthogonal(&mut p, InitGains::POLICY, &mut rng);
        Ok(p)
    }

    /// A freshly initialised discriminator.
    pub fn new(cfg: &GailConfig, normaliser: Normaliser, seed: u64) -> Result<Self, GailError> {
        let p = Self::init_params(cfg, seed)?;
        Self::from_params(cfg, normaliser, p)
    }

    /// A discriminator with given parameters (a Reptile meta-discriminator,
    /// a continued run) and a fresh optimiser.
    pub fn from_params(
        cfg: &GailConfig,
        normaliser: Normaliser,
        params: Vec<f32>,
    ) -> Result<Self, GailError> {
        cfg.validate()?;
        let mlp = Self::architecture(&cfg.disc_hidden)?;
        if params.len() != mlp.n_params() {
            return Err(GailError::ParamLength {
                expected: mlp.n_params(),
                found: params.len(),
            });
        }
        let adam = Adam::new(
            params.len(),
            AdamConfig {
                lr: cfg.disc_lr,
                weight_decay: cfg.disc_weight_decay,
                eps: 1e-8,
                ..AdamConfig::default()
            },
        );
        Ok(Discriminator {
            grads: vec![0.0; mlp.n_params()],
            mlp,
            params,
            normaliser,
            adam,
            ws: MlpWorkspace::new(),
            batch: Vec::new(),
            d_out: Vec::new(),
        })
    }

    /// The input row of a pair (observation in env units as built by
    /// [`crate::sim::obs::observe`], action as the policy output it).
    pub fn pair_row(&self, obs: &Obs, action: &[f32]) -> [f32; DISC_IN] {
        let mut r = [0.0f32; DISC_IN];
        r[..OBS_DIM].copy_from_slice(&self.normaliser.apply(obs));
        for (d, a) in r[OBS_DIM..OBS_DIM + ACT_DIM].iter_mut().zip(action) {
            *d = a.clamp(-1.0, 1.0);
        }
        r
    }

    /// The row of the absorbing state after a failure.
    pub fn absorbing_row() -> [f32; DISC_IN] {
        let mut r = [0.0f32; DISC_IN];
        r[DISC_IN - 1] = 1.0;
        r
    }

    /// Logits for `rows` (`n × DISC_IN`, row-major).
    pub fn logits(&mut self, rows: &[f32]) -> &[f32] {
        self.mlp.forward_batch(&self.params, rows, &mut self.ws)
    }

    /// `D` (probability of "policy") for every row.
    pub fn prob_policy(&mut self, rows: &[f32]) -> Vec<f32> {
        self.logits(rows).iter().map(|&z| sigmoid(z)).collect()
    }

    /// The generator's reward `−log D` for every row into `out`.
    pub fn rewards(&mut self, rows: &[f32], out: &mut [f32]) {
        let z = self.logits(rows);
        assert_eq!(z.len(), out.len(), "one reward per row");
        for (r, &z) in out.iter_mut().zip(z) {
            *r = gail_reward(z);
        }
    }

    /// One Adam step on eq. (2) over `expert` and `policy` rows (both
    /// non-empty, `DISC_IN` values per row).
    pub fn train_step(&mut self, expert: &[f32], policy: &[f32], entropy_coef: f64) -> DiscStep {
        assert!(
            !expert.is_empty() && !policy.is_empty(),
            "both sides present"
        );
        let n_e = expert.len() / DISC_IN;
        let n = n_e + policy.len() / DISC_IN;
        self.batch.clear();
        self.batch.extend_from_slice(expert);
        self.batch.extend_from_slice(policy);
        self.d_out.resize(n, 0.0);
        let z = self
            .mlp
            .forward_batch(&self.params, &self.batch, &mut self.ws);
        let (loss, ok_e, ok_p) = disc_loss(z, n_e, entropy_coef as f32, &mut self.d_out);
        self.grads.fill(0.0);
        self.mlp.backward_batch(
            &self.params,
            &mut self.ws,
            &self.d_out,
            &mut self.grads,
            None,
        );
        self.adam.step(&mut self.params, &self.grads);
        DiscStep {
            loss,
            acc_expert: ok_e as f64 / n_e as f64,
            acc_policy: ok_p as f64 / (n - n_e) as f64,
        }
    }
}

/// The expert side of GAIL: state–action pairs (env units) and the number
/// of failure ends among their episodes (one absorbing row each).
#[derive(Clone, Debug, PartialEq)]
pub struct ExpertData {
    /// Observations acted on.
    pub obs: Vec<Obs>,
    /// Actions taken, in [-1, 1]².
    pub actions: Vec<[f32; ACT_DIM]>,
    /// Episodes that ended in failure (before `max_steps`).
    pub failure_ends: usize,
    /// The history layout of `inputs`.
    pub history: HistorySpec,
    /// With a history: the policy's network input at every pair, rebuilt
    /// from the recorded sequence ([`replay_inputs`]), `history.input_dim()`
    /// each (behaviour cloning fits on these). Empty when memoryless.
    pub inputs: Vec<f64>,
}

impl ExpertData {
    /// From demonstration pairs; a pair marked `done` with `t + 1 <
    /// max_steps` ends its episode in failure.
    pub fn from_pairs(pairs: &[DemoPair], max_steps: u32) -> Result<Self, GailError> {
        Self::with_history(pairs, max_steps, HistorySpec::NONE)
    }

    /// [`ExpertData::from_pairs`] for a policy that reads a history of
    /// `history`: the inputs it would have seen at every pair are rebuilt
    /// from the pairs' episode and step indices.
    pub fn with_history(
        pairs: &[DemoPair],
        max_steps: u32,
        history: HistorySpec,
    ) -> Result<Self, GailError> {
        if pairs.is_empty() {
            return Err(GailError::NoExpertPairs);
        }
        let mut d = ExpertData {
            obs: Vec::with_capacity(pairs.len()),
            actions: Vec::with_capacity(pairs.len()),
            failure_ends: 0,
            history,
            inputs: Vec::new(),
        };
        for (index, p) in pairs.iter().enumerate() {
            if p.obs.iter().any(|v| !v.is_finite()) || p.a.iter().any(|v| !v.is_finite()) {
                return Err(GailError::NonFinite { index });
            }
            d.obs.push(p.obs);
            d.actions.push(p.a);
            if p.done && p.t + 1 < max_steps {
                d.failure_ends += 1;
            }
        }
        if !history.is_none() {
            d.inputs = replay_inputs(
                history,
                pairs.iter().map(|p| RecordedStep {
                    episode: p.episode,
                    t: p.t,
                    obs: &p.obs,
                    action: p.a,
                }),
            );
        }
        Ok(d)
    }

    /// The policy's (unnormalised) network input at pair `k`.
    pub fn input(&self, k: usize) -> &[f64] {
        if self.history.is_none() {
            &self.obs[k]
        } else {
            let d = self.history.input_dim();
            &self.inputs[k * d..(k + 1) * d]
        }
    }

    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.obs.len()
    }

    /// True without pairs.
    pub fn is_empty(&self) -> bool {
        self.obs.is_empty()
    }

    /// The frozen normaliser of the expert's observations (the
    /// discriminator's input normaliser).
    pub fn normaliser(&self) -> Normaliser {
        let mut s = RunningStats::new(OBS_DIM);
        for o in &self.obs {
            s.push(o);
        }
        Normaliser::from_stats(&s).unwrap_or_default()
    }

    /// Discriminator rows of all pairs, then one absorbing row per failure
    /// end if `absorbing`.
    pub fn rows(&self, disc: &Discriminator, absorbing: bool) -> Vec<f32> {
        let extra = if absorbing { self.failure_ends } else { 0 };
        let mut rows = Vec::with_capacity((self.len() + extra) * DISC_IN);
        for (o, a) in self.obs.iter().zip(&self.actions) {
            rows.extend_from_slice(&disc.pair_row(o, a));
        }
        for _ in 0..extra {
            rows.extend_from_slice(&Discriminator::absorbing_row());
        }
        rows
    }
}

/// Figures of one GAIL iteration.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct GailIterStats {
    /// The PPO side (env return, length, failures: reporting only).
    pub ppo: IterStats,
    /// Mean discriminator loss over the iteration's steps.
    pub disc_loss: f64,
    /// Mean fraction of expert rows classified expert.
    pub disc_acc_expert: f64,
    /// Mean fraction of policy rows classified policy.
    pub disc_acc_policy: f64,
    /// Mean `D` over the rollout after the discriminator's update.
    pub d_policy: f64,
    /// Mean `D` over (a sample of) the expert rows.
    pub d_expert: f64,
    /// Mean unscaled `−log D` per rollout step.
    pub mean_reward: f64,
    /// `−log D(absorbing)` (NaN with `absorbing = false`).
    pub absorbing_reward: f64,
    /// Failure ends in the rollout.
    pub failure_ends: usize,
    /// Mean behaviour-cloning loss (NaN without line 10).
    pub bc_loss: f64,
}

/// A GAIL learner: PPO generator on `−log D`, its discriminator and the
/// expert data.
pub struct Gail {
    /// The generator (its `cfg.reward_scale` is GAIL's).
    pub ppo: Ppo,
    /// The discriminator.
    pub disc: Discriminator,
    /// Hyper-parameters.
    pub cfg: GailConfig,
    expert: ExpertData,
    expert_rows: Vec<f32>,
    policy_rows: Vec<f32>,
    rewards: Vec<f32>,
    failure_steps: Vec<usize>,
    sample_e: Vec<f32>,
    sample_p: Vec<f32>,
    bc_adam: Adam<f32>,
    bc_ws: MlpWorkspace<f32>,
    bc_obs: Vec<f32>,
    bc_d: Vec<f32>,
    bc_grads: Vec<f32>,
    teacher: Option<Relabeller>,
    rng: ChaCha8Rng,
}

/// The teacher of DAgger-style relabelling: one AUTO pilot per env lane on
/// the task's true dynamics, kept in step with the rollouts (it shadows the
/// flown actions, [`ObsPilot::label`]), and the aggregated labelled states.
struct Relabeller {
    params: TaskParams,
    pilots: Vec<ObsPilot>,
    ep_step: Vec<u32>,
    /// Normalised network inputs, `dim` each.
    x: Vec<f32>,
    labels: Vec<f32>,
    weights: Vec<f32>,
    dim: usize,
}

impl Relabeller {
    /// Labels every state of `ppo`'s last rollout (lanes in parallel, each
    /// pilot stepping through its lane in time order) and adds them.
    fn label_rollout(&mut self, ppo: &Ppo, cfg: &GailConfig) {
        let n_envs = ppo.cfg.n_envs;
        let (raw, acts, dones) = (
            ppo.rollout_raw_obs(),
            ppo.rollout_actions(),
            ppo.rollout_dones(),
        );
        let n_steps = dones.len() / n_envs;
        let params = self.params;
        let per_lane: Vec<Vec<(usize, Action, f32)>> = self
            .pilots
            .par_iter_mut()
            .zip(self.ep_step.par_iter_mut())
            .enumerate()
            .map(|(j, (pilot, t))| {
                let mut out = Vec::with_capacity(n_steps);
                for s in 0..n_steps {
                    let i = s * n_envs + j;
                    if *t == 0 {
                        *pilot = ObsPilot::new(&params);
                    }
                    let label = pilot.label(&raw[i]);
                    let mut w = 1.0;
                    if pilot.recovering() {
                        w *= cfg.dagger_recovery_weight;
                    }
                    if *t < cfg.dagger_early_steps {
                        w *= cfg.dagger_early_weight;
                    }
                    pilot.applied([
                        acts[2 * i].clamp(-1.0, 1.0),
                        acts[2 * i + 1].clamp(-1.0, 1.0),
                    ]);
                    out.push((i, label, w as f32));
                    *t = if dones[i] { 0 } else { *t + 1 };
                }
                out
            })
            .collect();
        let x = ppo.rollout_obs();
        let d = self.dim;
        for lane in per_lane {
            for (i, label, w) in lane {
                self.x.extend_from_slice(&x[i * d..(i + 1) * d]);
                self.labels.extend_from_slice(&label);
                self.weights.push(w);
            }
        }
    }
}

impl Gail {
    /// A learner from a generator, a discriminator and expert data; sets the
    /// generator's reward scale to `cfg.reward_scale`.
    pub fn new(
        mut ppo: Ppo,
        disc: Discriminator,
        expert: ExpertData,
        cfg: GailConfig,
        seed: u64,
    ) -> Result<Self, GailError> {
        cfg.validate()?;
        if expert.is_empty() {
            return Err(GailError::NoExpertPairs);
        }
        ppo.cfg.reward_scale = cfg.reward_scale;
        let expert_rows = expert.rows(&disc, cfg.absorbing);
        let a_len = ppo.model.actor.n_params();
        Ok(Gail {
            bc_adam: Adam::new(
                a_len,
                AdamConfig {
                    lr: cfg.bc_lr,
                    ..AdamConfig::default()
                },
            ),
            bc_grads: vec![0.0; a_len],
            ppo,
            disc,
            cfg,
            expert,
            expert_rows,
            policy_rows: Vec::new(),
            rewards: Vec::new(),
            failure_steps: Vec::new(),
            sample_e: Vec::new(),
            sample_p: Vec::new(),
            bc_ws: MlpWorkspace::new(),
            bc_obs: Vec::new(),
            bc_d: Vec::new(),
            teacher: None,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x6761_696c),
        })
    }

    /// Gives the learner its DAgger teacher: AUTO on the true dynamics
    /// `params` of the task every episode of the rollouts flies (a
    /// Reptile task; the dynamics must not change between episodes). With
    /// [`GailConfig::dagger`] the behaviour cloning then fits its labels of
    /// the visited states. The generator's normaliser must stay frozen
    /// while the labelled set grows (inner loops never refit).
    pub fn set_teacher(&mut self, params: TaskParams) {
        let n = self.ppo.cfg.n_envs;
        self.teacher = Some(Relabeller {
            params,
            pilots: (0..n).map(|_| ObsPilot::new(&params)).collect(),
            ep_step: vec![0; n],
            x: Vec::new(),
            labels: Vec::new(),
            weights: Vec::new(),
            dim: self.ppo.input_dim(),
        });
    }

    /// The expert data.
    pub fn expert(&self) -> &ExpertData {
        &self.expert
    }

    /// One iteration: behaviour cloning (if enabled), a rollout, the
    /// discriminator's steps on it, rewards `−log D` from the updated
    /// discriminator, GAE and the PPO update.
    pub fn iterate(&mut self, venv: &mut VecEnv) -> GailIterStats {
        let dagger = self.cfg.dagger && self.teacher.is_some();
        let mut bc_loss = if dagger {
            f64::NAN
        } else {
            self.behaviour_cloning()
        };
        self.ppo.collect(venv);
        if dagger {
            let mut t = self.teacher.take().expect("teacher");
            t.label_rollout(&self.ppo, &self.cfg);
            self.teacher = Some(t);
        }
        self.build_policy_rows();
        let (disc_loss, acc_e, acc_p) = self.train_discriminator();
        let (mean_reward, d_policy, r_abs) = self.compute_rewards();
        let d_expert = self.expert_d();
        self.ppo.compute_advantages(Some(&self.rewards));
        let ppo = self.ppo.update();
        if dagger {
            bc_loss = self.dagger_cloning();
        }
        GailIterStats {
            ppo,
            disc_loss,
            disc_acc_expert: acc_e,
            disc_acc_policy: acc_p,
            d_policy,
            d_expert,
            mean_reward,
            absorbing_reward: r_abs,
            failure_ends: self.failure_steps.len(),
            bc_loss,
        }
    }

    /// Algorithm 2, line 10: `bc_steps` Adam steps on ½‖μ(s) − a_E‖².
    fn behaviour_cloning(&mut self) -> f64 {
        if self.cfg.bc_steps == 0 {
            return f64::NAN;
        }
        let m = self.cfg.bc_batch;
        let mut total = 0.0f64;
        let mut acts = Vec::with_capacity(m * ACT_DIM);
        let d = self.ppo.input_dim();
        assert_eq!(
            self.expert.history.input_dim(),
            d,
            "expert inputs follow the policy's history layout"
        );
        for _ in 0..self.cfg.bc_steps {
            self.bc_obs.clear();
            self.bc_obs.resize(m * d, 0.0);
            acts.clear();
            for row in self.bc_obs.chunks_exact_mut(d) {
                let k = self.rng.random_range(0..self.expert.len());
                self.ppo.normaliser.apply_into(self.expert.input(k), row);
                acts.extend_from_slice(&self.expert.actions[k]);
            }
            let bc = BcLoss::new(BcShape::HalfSquared);
            total += self.bc_adam_step(|mu, d_mu| bc.eval(mu, &acts, None, d_mu));
        }
        total / self.cfg.bc_steps as f64
    }

    /// One behaviour-cloning Adam step on the actor for the minibatch in
    /// `bc_obs`: `loss` gets the means and fills ∂loss/∂μ, returning the
    /// loss.
    fn bc_adam_step(&mut self, loss: impl FnOnce(&[f32], &mut [f32]) -> f64) -> f64 {
        let a_len = self.ppo.model.actor.n_params();
        let actor = &self.ppo.model.actor;
        let params = &self.ppo.params[..a_len];
        let mu = actor.forward_batch(params, &self.bc_obs, &mut self.bc_ws);
        self.bc_d.resize(mu.len(), 0.0);
        let l = loss(mu, &mut self.bc_d);
        self.bc_grads.fill(0.0);
        actor.backward_batch(
            params,
            &mut self.bc_ws,
            &self.bc_d,
            &mut self.bc_grads,
            None,
        );
        self.bc_adam
            .step(&mut self.ppo.params[..a_len], &self.bc_grads);
        l
    }

    /// Line 10 with DAgger relabelling: `bc_steps` Adam steps of the
    /// weighted, saturation-aware squared behaviour-cloning loss
    /// ([`super::bc`], as distillation's) on minibatches of the teacher-labelled
    /// states aggregated so far.
    fn dagger_cloning(&mut self) -> f64 {
        // Out of `self` while the steps borrow the learner mutably.
        let t = self.teacher.take().expect("teacher");
        let n = t.weights.len();
        let loss = if self.cfg.bc_steps == 0 || n == 0 {
            f64::NAN
        } else {
            let (m, d) = (self.cfg.bc_batch, t.dim);
            let (mut labels, mut weights) =
                (Vec::with_capacity(m * ACT_DIM), Vec::with_capacity(m));
            let mut total = 0.0f64;
            let bc = BcLoss::new(BcShape::Squared).saturation_aware(true);
            for _ in 0..self.cfg.bc_steps {
                self.bc_obs.clear();
                labels.clear();
                weights.clear();
                for _ in 0..m {
                    let k = self.rng.random_range(0..n);
                    self.bc_obs.extend_from_slice(&t.x[k * d..(k + 1) * d]);
                    labels.extend_from_slice(&t.labels[k * ACT_DIM..(k + 1) * ACT_DIM]);
                    weights.push(t.weights[k]);
                }
                total += self.bc_adam_step(|mu, d_mu| bc.eval(mu, &labels, Some(&weights), d_mu));
            }
            total / self.cfg.bc_steps as f64
        };
        self.teacher = Some(t);
        loss
    }

    /// Discriminator rows of the last rollout (observations recovered from
    /// the generator's normalised copies), the failure steps, and one
    /// absorbing row per failure end.
    fn build_policy_rows(&mut self) {
        let n_envs = self.ppo.cfg.n_envs;
        let norm = &self.ppo.normaliser;
        let (mean, std) = (norm.mean(), norm.std());
        let obs = self.ppo.rollout_obs();
        let acts = self.ppo.rollout_actions();
        let n = self.ppo.rollout_dones().len();
        self.policy_rows.clear();
        self.policy_rows.reserve(n * DISC_IN);
        let d = self.ppo.input_dim();
        for i in 0..n {
            // The observation leads every input layout.
            let x = &obs[i * d..i * d + OBS_DIM];
            // Exact up to f32 rounding except where the normaliser clipped
            // at ±10σ, far outside the data the statistics came from.
            let raw: Obs = std::array::from_fn(|d| x[d] as f64 * std[d] + mean[d]);
            let row = self
                .disc
                .pair_row(&raw, &acts[i * ACT_DIM..(i + 1) * ACT_DIM]);
            self.policy_rows.extend_from_slice(&row);
        }
        // Episode ends are stored in time-major order, as are the finished
        // episodes (per step, in env order): match them one to one.
        self.failure_steps.clear();
        let finished = self.ppo.finished();
        let mut k = 0;
        for (i, &d) in self.ppo.rollout_dones().iter().enumerate() {
            if !d {
                continue;
            }
            let e = finished[k];
            k += 1;
            assert_eq!(
                e.env,
                i % n_envs,
                "episode ends out of step with the rollout"
            );
            if !matches!(e.end, EpisodeEnd::TimeLimit) {
                self.failure_steps.push(i);
            }
        }
        if self.cfg.absorbing {
            for _ in 0..self.failure_steps.len() {
                self.policy_rows
                    .extend_from_slice(&Discriminator::absorbing_row());
            }
        }
    }

    fn train_discriminator(&mut self) -> (f64, f64, f64) {
        if self.cfg.disc_steps == 0 {
            return (f64::NAN, f64::NAN, f64::NAN);
        }
        let m = self.cfg.disc_batch;
        let n_e = self.expert_rows.len() / DISC_IN;
        let n_p = self.policy_rows.len() / DISC_IN;
        let (mut l, mut ae, mut ap) = (0.0, 0.0, 0.0);
        let noise = (self.cfg.disc_input_noise > 0.0)
            .then(|| Normal::new(0.0, self.cfg.disc_input_noise as f32).ok())
            .flatten();
        let mut done = 0usize;
        for _ in 0..self.cfg.disc_steps {
            self.sample_e.clear();
            self.sample_p.clear();
            for _ in 0..m {
                let i = self.rng.random_range(0..n_e);
                self.sample_e
                    .extend_from_slice(&self.expert_rows[i * DISC_IN..(i + 1) * DISC_IN]);
                let j = self.rng.random_range(0..n_p);
                self.sample_p
                    .extend_from_slice(&self.policy_rows[j * DISC_IN..(j + 1) * DISC_IN]);
            }
            if let Some(n) = &noise {
                // The absorbing flag stays exact: it is a label, not a measurement.
                for rows in [&mut self.sample_e, &mut self.sample_p] {
                    for row in rows.chunks_exact_mut(DISC_IN) {
                        for v in &mut row[..OBS_DIM + ACT_DIM] {
                            *v += n.sample(&mut self.rng);
                        }
                    }
                }
            }
            let s =
                self.disc
                    .train_step(&self.sample_e, &self.sample_p, self.cfg.disc_entropy_coef);
            l += s.loss;
            ae += s.acc_expert;
            ap += s.acc_policy;
            done += 1;
            if 0.5 * (s.acc_expert + s.acc_policy) >= self.cfg.disc_max_accuracy {
                break;
            }
        }
        let k = done as f64;
        (l / k, ae / k, ap / k)
    }

    /// `−log D` per rollout step, plus `γ/(1−γ)·r_abs` at failure steps;
    /// returns (mean unscaled reward, mean D, r_abs).
    fn compute_rewards(&mut self) -> (f64, f64, f64) {
        let n = self.ppo.rollout_dones().len();
        self.rewards.resize(n, 0.0);
        let z = self.disc.logits(&self.policy_rows[..n * DISC_IN]).to_vec();
        let (mut rs, mut ds) = (0.0f64, 0.0f64);
        for (r, &z) in self.rewards.iter_mut().zip(&z) {
            *r = gail_reward(z);
            rs += *r as f64;
            ds += sigmoid(z) as f64;
        }
        let r_abs = if self.cfg.absorbing {
            let z = self.disc.logits(&Discriminator::absorbing_row())[0];
            let r = gail_reward(z);
            let g = self.ppo.cfg.gamma as f32;
            let tail = if g < 1.0 { g / (1.0 - g) } else { 0.0 };
            for &i in &self.failure_steps {
                self.rewards[i] += tail * r;
            }
            r as f64
        } else {
            f64::NAN
        };
        (rs / n as f64, ds / n as f64, r_abs)
    }

    fn expert_d(&mut self) -> f64 {
        let n_e = self.expert_rows.len() / DISC_IN;
        let take = n_e.min(512);
        let rows = self.expert_rows[..take * DISC_IN].to_vec();
        let d = self.disc.prob_policy(&rows);
        d.iter().map(|&v| v as f64).sum::<f64>() / take.max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reward_is_minus_log_d_and_prefers_expert_like_pairs() {
        for &d in &[0.01f32, 0.2, 0.5, 0.8, 0.99] {
            let z = (d / (1.0 - d)).ln();
            assert!((sigmoid(z) - d).abs() < 1e-6);
            assert!((gail_reward(z) - (-d.ln())).abs() < 1e-5, "d {d}");
        }
        // D is the probability of "policy": lower D = more expert-like = more reward.
        let zs = [-8.0f32, -2.0, 0.0, 2.0, 8.0];
        for w in zs.windows(2) {
            assert!(gail_reward(w[0]) > gail_reward(w[1]));
        }
        assert!(gail_reward(40.0) >= 0.0 && gail_reward(40.0) < 1e-6);
        assert!((gail_reward(-40.0) - 40.0).abs() < 1e-4);
    }

    #[test]
    fn loss_gradient_matches_finite_differences() {
        let z = [-1.3f32, 0.4, 2.2, -0.1, 0.9];
        let n_e = 2;
        let c = 0.05;
        let mut d = [0.0f32; 5];
        let (l0, ok_e, ok_p) = disc_loss(&z, n_e, c, &mut d);
        assert_eq!((ok_e, ok_p), (1, 2));
        let mut scratch = [0.0f32; 5];
        for i in 0..5 {
            let h = 1e-2f32;
            let (mut zp, mut zm) = (z, z);
            zp[i] += h;
            zm[i] -= h;
            let lp = disc_loss(&zp, n_e, c, &mut scratch).0;
            let lm = disc_loss(&zm, n_e, c, &mut scratch).0;
            let fd = (lp - lm) / (2.0 * h as f64);
            assert!(
                (fd - d[i] as f64).abs() < 2e-4,
                "i {i}: fd {fd} vs {}",
                d[i]
            );
        }
        // Eq. (2) without the bonus: −mean log(1−D(expert)) − mean log D(policy).
        let (l, _, _) = disc_loss(&z, n_e, 0.0, &mut scratch);
        let want = -((1.0 - sigmoid(z[0]) as f64).ln() + (1.0 - sigmoid(z[1]) as f64).ln()) / 2.0
            - (z[2..]
                .iter()
                .map(|&v| (sigmoid(v) as f64).ln())
                .sum::<f64>())
                / 3.0;
        assert!((l - want).abs() < 1e-5 && l0 < l, "{l} vs {want}");
    }

    /// Expert pairs follow a fixed smooth law `a = clip(W o)`; "random"
    /// pairs have the same observations with uniform actions.
    fn synthetic(seed: u64, n: usize) -> (Vec<Obs>, Vec<[f32; 2]>, Vec<[f32; 2]>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let w = [
            [0.9, -0.4, 0.3, 1.2, -0.8, 0.5, 0.1, -0.6],
            [-0.7, 0.6, -0.2, -1.1, 0.4, 0.9, -0.3, 0.2],
        ];
        let mut obs = Vec::new();
        let mut exp = Vec::new();
        let mut rnd = Vec::new();
        for _ in 0..n {
            let o: Obs = std::array::from_fn(|_| rng.random_range(-0.8..0.8));
            let a: [f32; 2] = std::array::from_fn(|k| {
                (w[k].iter().zip(&o).map(|(w, x)| w * x).sum::<f64>() as f32).clamp(-1.0, 1.0)
            });
            obs.push(o);
            exp.push(a);
            rnd.push([rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)]);
        }
        (obs, exp, rnd)
    }

    fn rows(disc: &Discriminator, obs: &[Obs], acts: &[[f32; 2]]) -> Vec<f32> {
        obs.iter()
            .zip(acts)
            .flat_map(|(o, a)| disc.pair_row(o, a))
            .collect()
    }

    #[test]
    fn discriminator_separates_expert_from_random_pairs_and_rewards_expert_ones() {
        let cfg = GailConfig::default();
        let (obs, exp, rnd) = synthetic(1, 1000);
        let mut stats = RunningStats::new(OBS_DIM);
        obs.iter().for_each(|o| stats.push(o));
        let norm = Normaliser::from_stats(&stats).unwrap();
        let mut disc = Discriminator::new(&cfg, norm, 3).unwrap();
        let e_rows = rows(&disc, &obs, &exp);
        let r_rows = rows(&disc, &obs, &rnd);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (mut be, mut bp) = (Vec::new(), Vec::new());
        let mut last = DiscStep::default();
        for _ in 0..3000 {
            be.clear();
            bp.clear();
            for _ in 0..64 {
                let i = rng.random_range(0..1000);
                be.extend_from_slice(&e_rows[i * DISC_IN..(i + 1) * DISC_IN]);
                let j = rng.random_range(0..1000);
                bp.extend_from_slice(&r_rows[j * DISC_IN..(j + 1) * DISC_IN]);
            }
            last = disc.train_step(&be, &bp, cfg.disc_entropy_coef);
        }
        assert!(last.loss < 0.8, "{last:?}");
        // Held-out pairs.
        let (obs, exp, rnd) = synthetic(2, 500);
        let de = disc.prob_policy(&rows(&disc, &obs, &exp));
        let dr = disc.prob_policy(&rows(&disc, &obs, &rnd));
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        let acc = (de.iter().filter(|&&d| d < 0.5).count()
            + dr.iter().filter(|&&d| d > 0.5).count()) as f64
            / 1000.0;
        assert!(acc > 0.85, "held-out accuracy {acc}");
        assert!(
            mean(&de) < 0.35 && mean(&dr) > 0.65,
            "{} {}",
            mean(&de),
            mean(&dr)
        );
        // The reward orders the pairs of one state: expert action above random.
        let mut re = vec![0.0; 500];
        let mut rr = vec![0.0; 500];
        disc.rewards(&rows(&disc, &obs, &exp), &mut re);
        disc.rewards(&rows(&disc, &obs, &rnd), &mut rr);
        let ordered = re.iter().zip(&rr).filter(|(a, b)| a > b).count();
        assert!(
            ordered > 425,
            "only {ordered}/500 states reward the expert action more"
        );
        assert!(mean(&re) > mean(&rr) + 0.5);
    }

    #[test]
    fn expert_data_counts_failure_ends_and_builds_absorbing_rows() {
        let p = |episode, t, done| DemoPair {
            episode,
            t,
            obs: [0.1; 8],
            a: [0.5, -0.5],
            done,
        };
        let pairs = [
            p(0, 0, false),
            p(0, 1, true),
            p(1, 0, false),
            p(1, 499, true),
        ];
        let e = ExpertData::from_pairs(&pairs, 500).unwrap();
        assert_eq!((e.len(), e.failure_ends), (4, 1));
        let cfg = GailConfig::default();
        let disc = Discriminator::new(&cfg, Normaliser::identity(), 1).unwrap();
        let rows = e.rows(&disc, true);
        assert_eq!(rows.len(), 5 * DISC_IN);
        assert_eq!(&rows[4 * DISC_IN..], &Discriminator::absorbing_row());
        assert_eq!(e.rows(&disc, false).len(), 4 * DISC_IN);
        assert_eq!(rows[OBS_DIM], 0.5);
        assert_eq!(
            ExpertData::from_pairs(&[], 500),
            Err(GailError::NoExpertPairs)
        );
        let mut bad = pairs;
        bad[2].obs[3] = f64::NAN;
        assert_eq!(
            ExpertData::from_pairs(&bad, 500),
            Err(GailError::NonFinite { index: 2 })
        );
    }

    #[test]
    fn rebuilt_expert_inputs_are_what_a_history_policy_saw() {
        use crate::learn::meta::fly_demos;
        use crate::nn::{ActorCritic, MlpWorkspace};
        use crate::policy::history::HistorySpec;
        use crate::policy::MlpPolicy;
        // A deterministic history policy flies demos (episodes crash and
        // end early, so episode ends and the throw step are crossed); its
        // actor on the rebuilt inputs must give back every recorded action.
        let spec = HistorySpec::new(4);
        let model =
            ActorCritic::mlp(spec.input_dim(), &[16], 2, crate::nn::Activation::Tanh).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let params = model.init::<f32, _>(0.0, &mut rng);
        let actor = &params[model.actor_range()];
        let norm = Normaliser::identity_dim(spec.input_dim());
        let mut pol = MlpPolicy::with_history(&model.actor, actor, norm.clone(), spec);
        let sc = crate::sim::scenario::Scenario::shipped("laggy").unwrap();
        let (pairs, out) = fly_demos(&mut pol, &sc, 77, 3, 0.0, 0);
        assert_eq!(out.len(), 3);
        let e = ExpertData::with_history(&pairs, 500, spec).unwrap();
        assert_eq!(e.inputs.len(), pairs.len() * spec.input_dim());
        let mut ws = MlpWorkspace::new();
        for (k, p) in pairs.iter().enumerate() {
            let mut x = vec![0.0f32; spec.input_dim()];
            norm.apply_into(e.input(k), &mut x);
            let mu = model.actor.forward_batch(actor, &x, &mut ws);
            for (&m, &flown) in mu.iter().zip(&p.a) {
                // The flight's inference kernel rounds differently in f32.
                let got = m.clamp(-1.0, 1.0);
                assert!(
                    (got - flown).abs() < 1e-5,
                    "pair {k} (t = {}): {got} vs {flown}",
                    p.t
                );
            }
        }
    }

    #[test]
    fn dagger_labels_every_visited_state_as_a_shadowing_auto_would() {
        use crate::learn::ppo::PpoConfig;
        let sc = crate::sim::scenario::Scenario::shipped("heavy").unwrap();
        let cfg = PpoConfig {
            n_envs: 2,
            n_steps: 300,
            batch_size: 100,
            history: 2,
            threads: 1,
            ..PpoConfig::fast()
        };
        let mut venv = VecEnv::new(sc.clone(), 2, crate::learn::seeds::training_base(0), 1);
        let ppo = Ppo::new(cfg, 3, 0);
        let (pairs, _) = crate::learn::meta::fly_demos_by(
            &mut crate::learn::demos::Demonstrator::Auto,
            &sc,
            9,
            1,
            0.0,
            0,
        );
        let e = ExpertData::with_history(&pairs, 500, ppo.cfg.history_spec()).unwrap();
        let gcfg = GailConfig {
            dagger: true,
            bc_steps: 4,
            ..GailConfig::default()
        };
        let disc = Discriminator::new(&gcfg, e.normaliser(), 1).unwrap();
        let mut g = Gail::new(ppo, disc, e, gcfg, 1).unwrap();
        g.set_teacher(sc.params);
        let s = g.iterate(&mut venv);
        assert!(s.bc_loss.is_finite(), "the DAgger step ran");
        let t = g.teacher.as_ref().unwrap();
        assert_eq!(t.weights.len(), 600);
        // Lane 1 replayed by hand (the rollout starts at an episode start;
        // a new pilot at every episode end). Labels are stored lane by lane.
        let (raw, acts, dones) = (
            g.ppo.rollout_raw_obs(),
            g.ppo.rollout_actions(),
            g.ppo.rollout_dones(),
        );
        let mut pilot = ObsPilot::new(&sc.params);
        let mut early = 0;
        for s in 0..300 {
            let i = s * 2 + 1;
            let label = pilot.label(&raw[i]);
            pilot.applied([
                acts[2 * i].clamp(-1.0, 1.0),
                acts[2 * i + 1].clamp(-1.0, 1.0),
            ]);
            assert_eq!(
                &t.labels[(300 + s) * 2..(300 + s) * 2 + 2],
                &label,
                "step {s}"
            );
            early += usize::from(t.weights[300 + s] > 1.0);
            if dones[i] {
                pilot = ObsPilot::new(&sc.params);
            }
        }
        assert!(early >= 100, "early steps weigh more ({early})");
    }

    #[test]
    fn bad_configurations_are_refused() {
        let c = GailConfig {
            disc_lr: 0.0,
            ..GailConfig::default()
        };
        assert!(matches!(c.validate(), Err(GailError::Config(m)) if m.contains("disc_lr")));
        let c = GailConfig {
            disc_hidden: vec![],
            ..GailConfig::default()
        };
        assert!(c.validate().is_err());
        let cfg = GailConfig::default();
        assert!(matches!(
            Discriminator::from_params(&cfg, Normaliser::identity(), vec![0.0; 3]),
            Err(GailError::ParamLength { found: 3, .. })
        ));
    }
}
