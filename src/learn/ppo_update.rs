//! The one PPO minibatch update, shared by PPO ([`super::ppo`], and through
//! it GAIL and Reptile) and on-site adaptation's PPO step
//! ([`super::adapt`]).
//!
//! One call of [`PpoUpdate::step`] on a minibatch of a rollout:
//!
//! 1. **clipped surrogate** `−mean min(r·Â, clip(r, 1 ± ε)·Â)` with the
//!    ratio `r = exp(log π(a|s) − log π_old(a|s))` under the chosen
//!    [`Likelihood`]: the plain diagonal Gaussian of the unclipped sample
//!    (PPO trains on what it sampled), or the censored Gaussian of an
//!    action clipped to [−1, 1] (adaptation trains on what a vehicle flew;
//!    see [`crate::nn::censored_log_prob`]);
//! 2. optional **action-bound loss** on the means, **entropy** bonus on log σ;
//! 3. optional **behaviour-cloning term** ([`BcTerm`], a [`BcLoss`] on a demo
//!    minibatch) in the same actor gradient;
//! 4. **value loss** (optionally clipped), `vf_coef`-weighted, on the critic;
//! 5. SB3's `target_kl` stop (no step), an optional **parameter mask**
//!    ([`ParamMask`]: which actor parameters may move, at what fraction of
//!    the step, with an optional proximal pull), gradient-norm clipping
//!    (joint or actor and critic separately), one Adam step, an optional cap
//!    on log σ.
//!
//! Parameters are one flat vector `[actor | log σ | critic]`.
//!
//! **Precision.** Each likelihood keeps the arithmetic its learner was
//! measured with: the Gaussian path runs the ratios in `f32` over the
//! batched head ([`DiagGaussian`]), the censored path in `f64` per
//! component (its tail masses need it). The surrogate is one generic
//! function over both.

use std::ops::Range;

use super::bc::BcLoss;
use crate::nn::{censored_log_prob, clip_grad_norm, Adam, DiagGaussian, Mlp, MlpWorkspace, Real};
use crate::sim::ACT_DIM;

/// The likelihood of the recorded actions under the current policy.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Likelihood {
    /// The diagonal Gaussian density of an unclipped sample (`f32`).
    Gaussian,
    /// The censored Gaussian of an action clipped to [−1, 1]: a density
    /// inside, the tail mass at a bound (`f64`).
    Censored,
}

/// Hyper-parameters of one minibatch update.
#[derive(Clone, Debug, PartialEq)]
pub struct UpdateConfig {
    /// The likelihood of the importance ratios.
    pub likelihood: Likelihood,
    /// Surrogate clip range ε.
    pub clip_range: f64,
    /// Value clip range (SB3 `clip_range_vf`); none = plain MSE.
    pub clip_range_vf: Option<f64>,
    /// Value-loss coefficient.
    pub vf_coef: f64,
    /// Entropy coefficient.
    pub ent_coef: f64,
    /// Coefficient of the action-bound loss `c·mean(Σ_k max(|μ_k| − b, 0)²)`
    /// (0 = off).
    pub bound_coef: f64,
    /// Its soft bound `b`.
    pub bound: f64,
    /// Gradient-norm bound.
    pub max_grad_norm: f64,
    /// Clip actor (with log σ) and critic gradients separately.
    pub separate_grad_clip: bool,
    /// Skip the step (and report it) once the minibatch's approximate KL
    /// exceeds 1.5 × this.
    pub target_kl: Option<f64>,
    /// Clamp log σ to at most this after the step.
    pub log_std_cap: Option<f32>,
    /// Run actor and critic on two threads (`rayon::join`); off where the
    /// other core belongs to someone else (adaptation next to the
    /// companion). The results are the same either way.
    pub parallel: bool,
}

/// One minibatch of rollout data (`m` samples).
#[derive(Clone, Copy, Debug)]
pub struct Minibatch<'a> {
    /// Normalised network inputs, `m × input dim`.
    pub obs: &'a [f32],
    /// Recorded actions, `m × ACT_DIM`.
    pub actions: &'a [f32],
    /// `log π_old(a|s)`.
    pub logp_old: &'a [f32],
    /// Advantages (normalised by the caller if it normalises).
    pub advantages: &'a [f32],
    /// Value targets.
    pub returns: &'a [f32],
    /// The critic's values at collection (read only with `clip_range_vf`).
    pub values_old: &'a [f32],
}

/// A behaviour-cloning term in the actor's gradient: `loss` of the actor's
/// means at `obs` against `labels` (its `coef` is the term's weight).
#[derive(Clone, Copy, Debug)]
pub struct BcTerm<'a> {
    /// Normalised network inputs of the demo minibatch.
    pub obs: &'a [f32],
    /// Demonstrated actions, `batch × ACT_DIM`.
    pub labels: &'a [f32],
    /// The loss (shape, saturation rule, coefficient).
    pub loss: BcLoss,
}

/// Which actor parameters an update may move.
///
/// With `other_lr_scale = 0` the gradients outside `trainable` are zeroed
/// (Adam then leaves those parameters exactly where they are); with
/// `other_lr_scale > 0` they keep their gradient and their Adam step is
/// shrunk to that fraction afterwards. `prox_l2 > 0` adds the gradient of
/// `prox_l2 · ½‖θ − anchor‖²` to the actor before masking.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamMask {
    /// Ranges of the actor's parameters that move at the full step.
    pub trainable: Vec<Range<usize>>,
    /// Number of actor parameters.
    pub actor_len: usize,
    /// Fraction of the step the other actor parameters take.
    pub other_lr_scale: f64,
    /// Weight of the proximal pull to `anchor`.
    pub prox_l2: f64,
    /// The actor parameters the proximal term pulls towards.
    pub anchor: Vec<f32>,
}

impl ParamMask {
    /// Adds the proximal gradient and zeroes the frozen ones in `g` (the
    /// actor's gradient; `params` starts with the actor's parameters).
    pub fn mask_grads(&self, params: &[f32], g: &mut [f32]) {
        if self.prox_l2 > 0.0 {
            let w = self.prox_l2 as f32;
            for ((g, p), a) in g.iter_mut().zip(params).zip(&self.anchor) {
                *g += w * (p - a);
            }
        }
        if self.other_lr_scale > 0.0 {
            return;
        }
        let mut from = 0;
        for r in &self.trainable {
            g[from..r.start].fill(0.0);
            from = r.end;
        }
        g[from..self.actor_len].fill(0.0);
    }

    /// The actor parameters before a step, when the step of the others
    /// must be shrunk after it.
    pub fn before_step(&self, params: &[f32]) -> Option<Vec<f32>> {
        (self.other_lr_scale > 0.0).then(|| params[..self.actor_len].to_vec())
    }

    /// Shrinks the last step of the non-trainable actor parameters to
    /// `other_lr_scale` of its length (`before` from
    /// [`ParamMask::before_step`]).
    pub fn after_step(&self, params: &mut [f32], before: Option<Vec<f32>>) {
        let Some(before) = before else { return };
        let s = self.other_lr_scale as f32;
        let mut from = 0;
        let ends = self
            .trainable
            .iter()
            .map(|r| (r.start, r.end))
            .chain(std::iter::once((before.len(), before.len())));
        for (start, end) in ends {
            for (p, b) in params[from..start].iter_mut().zip(&before[from..start]) {
                *p = b + s * (*p - b);
            }
            from = end;
        }
    }
}

/// Figures of one minibatch (means over its samples).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MinibatchStats {
    /// Surrogate loss.
    pub policy_loss: f64,
    /// Value loss (before `vf_coef`).
    pub value_loss: f64,
    /// Fraction of samples whose ratio left `1 ± ε`.
    pub clip_fraction: f64,
    /// Approximate KL `mean((r − 1) − log r)`.
    pub approx_kl: f64,
    /// Gradient norm before clipping (0 when the step was skipped).
    pub grad_norm: f64,
}

/// Reused buffers of the update (nothing allocates once warm).
#[derive(Default)]
pub struct UpdateWork {
    ws_actor: MlpWorkspace<f32>,
    ws_critic: MlpWorkspace<f32>,
    /// The last minibatch's gradient, `[actor | log σ | critic]`.
    pub grads: Vec<f32>,
    logp32: Vec<f32>,
    d_logp32: Vec<f32>,
    logp64: Vec<f64>,
    d_logp64: Vec<f64>,
    d_mu64: Vec<f64>,
    d_ls64: Vec<f64>,
    d_means: Vec<f32>,
    d_values: Vec<f32>,
    bc_d: Vec<f32>,
}

/// The networks and settings of an update.
#[derive(Clone, Copy, Debug)]
pub struct PpoUpdate<'a> {
    /// The actor (outputs the Gaussian means).
    pub actor: &'a Mlp,
    /// The critic (one output).
    pub critic: &'a Mlp,
    /// Hyper-parameters.
    pub cfg: &'a UpdateConfig,
    /// The actor parameters that may move (none = all).
    pub mask: Option<&'a ParamMask>,
}

impl PpoUpdate<'_> {
    /// One minibatch update of `params` with `adam`: gradients, the
    /// `target_kl` check, mask, clipping, the step. `None` when `target_kl`
    /// stopped it (no step taken; SB3 then ends the epochs).
    pub fn step(
        &self,
        params: &mut [f32],
        adam: &mut Adam<f32>,
        mb: &Minibatch,
        bc: Option<BcTerm>,
        w: &mut UpdateWork,
    ) -> Option<MinibatchStats> {
        let mut s = self.gradients(params, mb, bc, w);
        let cfg = self.cfg;
        if cfg.target_kl.is_some_and(|t| s.approx_kl > 1.5 * t) {
            return None;
        }
        let a_len = self.actor.n_params();
        if let Some(mask) = self.mask {
            mask.mask_grads(params, &mut w.grads[..a_len]);
        }
        s.grad_norm = if cfg.separate_grad_clip {
            let (ga, gc) = w.grads.split_at_mut(a_len + ACT_DIM);
            let na = clip_grad_norm(ga, cfg.max_grad_norm);
            let nc = clip_grad_norm(gc, cfg.max_grad_norm);
            (na * na + nc * nc).sqrt()
        } else {
            clip_grad_norm(&mut w.grads, cfg.max_grad_norm)
        };
        let before = self.mask.and_then(|m| m.before_step(params));
        adam.step(params, &w.grads);
        if let Some(mask) = self.mask {
            mask.after_step(params, before);
        }
        if let Some(cap) = cfg.log_std_cap {
            for v in &mut params[a_len..a_len + ACT_DIM] {
                *v = v.min(cap);
            }
        }
        Some(s)
    }

    /// The gradient of the minibatch's loss into `w.grads` (overwritten,
    /// no mask, no clipping) and its figures (`grad_norm` 0).
    pub fn gradients(
        &self,
        params: &[f32],
        mb: &Minibatch,
        bc: Option<BcTerm>,
        w: &mut UpdateWork,
    ) -> MinibatchStats {
        let m = mb.logp_old.len();
        let cfg = self.cfg;
        let a_len = self.actor.n_params();
        w.grads.clear();
        w.grads.resize(params.len(), 0.0);
        let (g_actor, rest) = w.grads.split_at_mut(a_len);
        let (g_log_std, g_critic) = rest.split_at_mut(ACT_DIM);
        let (p_actor, rest) = params.split_at(a_len);
        let (log_std, p_critic) = rest.split_at(ACT_DIM);
        let UpdateWork {
            ws_actor,
            ws_critic,
            logp32,
            d_logp32,
            logp64,
            d_logp64,
            d_mu64,
            d_ls64,
            d_means,
            d_values,
            bc_d,
            ..
        } = w;
        let actor = self.actor;
        let mut actor_side = || {
            let means = actor.forward_batch(p_actor, mb.obs, ws_actor);
            d_means.resize(m * ACT_DIM, 0.0);
            let (pl, cf, kl) = match cfg.likelihood {
                Likelihood::Gaussian => {
                    let head = DiagGaussian::new(ACT_DIM);
                    logp32.resize(m, 0.0);
                    head.log_prob_batch(means, log_std, mb.actions, logp32);
                    d_logp32.resize(m, 0.0);
                    let f = surrogate(logp32, mb.logp_old, mb.advantages, cfg.clip_range, d_logp32);
                    head.log_prob_backward_batch(
                        means, log_std, mb.actions, d_logp32, d_means, g_log_std,
                    );
                    // Entropy bonus: loss −= c·H, ∂H/∂log σ = 1.
                    let ent = cfg.ent_coef as f32;
                    if ent != 0.0 {
                        head.entropy_grad(-ent, g_log_std);
                    }
                    f
                }
                Likelihood::Censored => {
                    logp64.clear();
                    d_mu64.clear();
                    d_ls64.clear();
                    for j in 0..m {
                        let mut lp = 0.0;
                        for k in 0..ACT_DIM {
                            let (l, gm, gs) = censored_log_prob(
                                means[j * ACT_DIM + k] as f64,
                                log_std[k] as f64,
                                mb.actions[j * ACT_DIM + k] as f64,
                            );
                            lp += l;
                            d_mu64.push(gm);
                            d_ls64.push(gs);
                        }
                        logp64.push(lp);
                    }
                    d_logp64.resize(m, 0.0);
                    let f = surrogate(logp64, mb.logp_old, mb.advantages, cfg.clip_range, d_logp64);
                    let mut g_ls = [0.0f64; ACT_DIM];
                    for (j, &d_lp) in d_logp64.iter().enumerate() {
                        for (k, g) in g_ls.iter_mut().enumerate() {
                            let i = j * ACT_DIM + k;
                            d_means[i] = (d_lp * d_mu64[i]) as f32;
                            *g += d_lp * d_ls64[i];
                        }
                    }
                    // Entropy bonus of the unclipped Gaussian: ∂H/∂log σ = 1.
                    for (d, g) in g_log_std.iter_mut().zip(g_ls) {
                        *d += (g - cfg.ent_coef) as f32;
                    }
                    f
                }
            };
            if cfg.bound_coef != 0.0 {
                let bound = cfg.bound as f32;
                let scale = 2.0 * cfg.bound_coef as f32 * (1.0 / m as f32);
                for (d, &mu) in d_means.iter_mut().zip(means.iter()) {
                    let excess = if mu > bound {
                        mu - bound
                    } else if mu < -bound {
                        mu + bound
                    } else {
                        0.0
                    };
                    *d += scale * excess;
                }
            }
            actor.backward_batch(p_actor, ws_actor, d_means, g_actor, None);
            if let Some(bc) = bc {
                let mu = actor.forward_batch(p_actor, bc.obs, ws_actor);
                bc_d.resize(mu.len(), 0.0);
                bc.loss.eval(mu, bc.labels, None, bc_d);
                actor.backward_batch(p_actor, ws_actor, bc_d, g_actor, None);
            }
            (pl, cf, kl)
        };
        let critic = self.critic;
        let mut critic_side = || {
            let values = critic.forward_batch(p_critic, mb.obs, ws_critic);
            d_values.resize(m, 0.0);
            let vl = match cfg.clip_range_vf {
                None => crate::nn::value_loss(values, mb.returns, d_values),
                Some(c) => crate::nn::clipped_value_loss(
                    values,
                    mb.values_old,
                    mb.returns,
                    c as f32,
                    d_values,
                ),
            };
            let vf = cfg.vf_coef as f32;
            d_values.iter_mut().for_each(|d| *d *= vf);
            critic.backward_batch(p_critic, ws_critic, d_values, g_critic, None);
            vl as f64
        };
        let ((policy_loss, clip_fraction, approx_kl), value_loss) = if cfg.parallel {
            rayon::join(actor_side, critic_side)
        } else {
            (actor_side(), critic_side())
        };
        MinibatchStats {
            policy_loss,
            value_loss,
            clip_fraction,
            approx_kl,
            grad_norm: 0.0,
        }
    }
}

/// The clipped surrogate over `logp` (in the likelihood's precision `R`):
/// writes ∂loss/∂log p per sample into `d_logp` and returns the means of
/// the loss, the clipped fraction and the approximate KL.
fn surrogate<R: Real>(
    logp: &[R],
    logp_old: &[f32],
    adv: &[f32],
    clip: f64,
    d_logp: &mut [R],
) -> (f64, f64, f64) {
    let m = logp.len();
    let clip = R::from_f64(clip);
    let (lo, hi) = (R::ONE - clip, R::ONE + clip);
    let inv_m = R::ONE / R::from_f64(m as f64);
    let (mut pl, mut cf, mut kl) = (0.0f64, 0.0f64, 0.0f64);
    for i in 0..m {
        let log_ratio = logp[i] - R::from_f64(logp_old[i] as f64);
        let ratio = log_ratio.exp();
        let a = R::from_f64(adv[i] as f64);
        let s1 = ratio * a;
        let clamped = if ratio < lo {
            lo
        } else if ratio > hi {
            hi
        } else {
            ratio
        };
        let s2 = clamped * a;
        // loss = −min(s1, s2); its gradient flows only through the
        // unclipped branch when that branch is the minimum.
        pl -= (if s2 < s1 { s2 } else { s1 }).to_f64();
        d_logp[i] = if s1 <= s2 {
            -a * ratio * inv_m
        } else {
            R::ZERO
        };
        let dev = ratio - R::ONE;
        if (if dev < R::ZERO { -dev } else { dev }) > clip {
            cf += 1.0;
        }
        kl += ((ratio - R::ONE) - log_ratio).to_f64();
    }
    let mf = m as f64;
    (pl / mf, cf / mf, kl / mf)
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::learn::bc::BcShape;
    use crate::nn::{Activation, AdamConfig};

    const IN: usize = 4;
    const M: usize = 6;
    const DEMOS: usize = 3;

    /// A small actor and critic, random parameters `[actor | log σ |
    /// critic]` and a minibatch whose recorded actions include both bounds
    /// (the censored likelihood's mass terms) and whose old log-probabilities
    /// put some ratios inside and some outside the clip range.
    struct Fixture {
        actor: Mlp,
        critic: Mlp,
        params: Vec<f32>,
        obs: Vec<f32>,
        actions: Vec<f32>,
        logp_old: Vec<f32>,
        adv: Vec<f32>,
        returns: Vec<f32>,
        bc_obs: Vec<f32>,
        bc_labels: Vec<f32>,
    }

    fn fixture(likelihood: Likelihood) -> Fixture {
        let actor = Mlp::new(&[IN, 7, ACT_DIM], Activation::Tanh).unwrap();
        let critic = Mlp::new(&[IN, 5, 1], Activation::Tanh).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut params: Vec<f32> = (0..actor.n_params())
            .map(|_| rng.random_range(-0.6..0.6))
            .collect();
        params.extend([-0.7f32, -0.4]);
        params.extend((0..critic.n_params()).map(|_| rng.random_range(-0.6f32..0.6)));
        let obs: Vec<f32> = (0..M * IN).map(|_| rng.random_range(-1.5..1.5)).collect();
        let actions: Vec<f32> = (0..M * ACT_DIM)
            .map(|i| match (likelihood, i % 5) {
                (Likelihood::Censored, 1) => 1.0,
                (Likelihood::Censored, 3) => -1.0,
                _ => rng.random_range(-0.9..0.9),
            })
            .collect();
        let f = Fixture {
            actor,
            critic,
            params,
            obs,
            actions,
            logp_old: vec![],
            adv: (0..M).map(|_| rng.random_range(-1.5..1.5)).collect(),
            returns: (0..M).map(|_| rng.random_range(-1.0..1.0)).collect(),
            bc_obs: (0..DEMOS * IN)
                .map(|_| rng.random_range(-1.5..1.5))
                .collect(),
            bc_labels: (0..DEMOS * ACT_DIM)
                .map(|_| rng.random_range(-0.9..0.9))
                .collect(),
        };
        let p64: Vec<f64> = f.params.iter().map(|&v| v as f64).collect();
        let lp = logp(&f, &p64, likelihood);
        // Ratios e^0.05.. inside the clip range, e^±0.6 outside it.
        let shift = [0.05, -0.08, 0.6, -0.6, 0.02, 0.1];
        Fixture {
            logp_old: lp.iter().zip(shift).map(|(l, s)| (l - s) as f32).collect(),
            ..f
        }
    }

    fn means(f: &Fixture, p: &[f64], obs: &[f32]) -> Vec<f64> {
        let x: Vec<f64> = obs.iter().map(|&v| v as f64).collect();
        let mut ws = MlpWorkspace::<f64>::new();
        f.actor
            .forward_batch(&p[..f.actor.n_params()], &x, &mut ws)
            .to_vec()
    }

    /// `log π(a|s)` per sample, written out independently in f64.
    fn logp(f: &Fixture, p: &[f64], likelihood: Likelihood) -> Vec<f64> {
        let mu = means(f, p, &f.obs);
        let ls = &p[f.actor.n_params()..f.actor.n_params() + ACT_DIM];
        (0..M)
            .map(|j| {
                (0..ACT_DIM)
                    .map(|k| {
                        let (m, a) = (mu[j * ACT_DIM + k], f.actions[j * ACT_DIM + k] as f64);
                        match likelihood {
                            Likelihood::Gaussian => {
                                let z = (a - m) / ls[k].exp();
                                -0.5 * z * z - ls[k] - 0.5 * (2.0 * std::f64::consts::PI).ln()
                            }
                            Likelihood::Censored => censored_log_prob(m, ls[k], a).0,
                        }
                    })
                    .sum()
            })
            .collect()
    }

    /// The whole minibatch objective in f64: surrogate − c_H·H + c_V·V + BC.
    fn objective(f: &Fixture, cfg: &UpdateConfig, bc: &BcLoss, p: &[f64]) -> f64 {
        let eps = cfg.clip_range;
        let lp = logp(f, p, cfg.likelihood);
        let surr = -(0..M)
            .map(|j| {
                let r = (lp[j] - f.logp_old[j] as f64).exp();
                let a = f.adv[j] as f64;
                (r * a).min(r.clamp(1.0 - eps, 1.0 + eps) * a)
            })
            .sum::<f64>()
            / M as f64;
        let a_len = f.actor.n_params();
        let entropy: f64 = p[a_len..a_len + ACT_DIM].iter().sum();
        let x: Vec<f64> = f.obs.iter().map(|&v| v as f64).collect();
        let mut ws = MlpWorkspace::<f64>::new();
        let v = f
            .critic
            .forward_batch(&p[a_len + ACT_DIM..], &x, &mut ws)
            .to_vec();
        let value = (0..M)
            .map(|j| (v[j] - f.returns[j] as f64).powi(2))
            .sum::<f64>()
            / M as f64;
        let mu = means(f, p, &f.bc_obs);
        let labels: Vec<f64> = f.bc_labels.iter().map(|&v| v as f64).collect();
        let bc = bc.eval(&mu, &labels, None, &mut vec![0.0; mu.len()]);
        surr - cfg.ent_coef * entropy + cfg.vf_coef * value + bc
    }

    fn config(likelihood: Likelihood) -> UpdateConfig {
        UpdateConfig {
            likelihood,
            clip_range: 0.2,
            clip_range_vf: None,
            vf_coef: 0.5,
            ent_coef: 0.01,
            bound_coef: 0.0,
            bound: 1.0,
            max_grad_norm: 0.5,
            separate_grad_clip: false,
            target_kl: None,
            log_std_cap: None,
            parallel: false,
        }
    }

    fn minibatch(f: &Fixture) -> Minibatch<'_> {
        Minibatch {
            obs: &f.obs,
            actions: &f.actions,
            logp_old: &f.logp_old,
            advantages: &f.adv,
            returns: &f.returns,
            values_old: &[],
        }
    }

    #[test]
    fn the_gradient_matches_central_differences_for_both_likelihoods() {
        for likelihood in [Likelihood::Gaussian, Likelihood::Censored] {
            let f = fixture(likelihood);
            let cfg = config(likelihood);
            let bc = BcLoss::new(BcShape::Huber { delta: 0.3 }).with_coef(0.7);
            let update = PpoUpdate {
                actor: &f.actor,
                critic: &f.critic,
                cfg: &cfg,
                mask: None,
            };
            let term = BcTerm {
                obs: &f.bc_obs,
                labels: &f.bc_labels,
                loss: bc,
            };
            let mut w = UpdateWork::default();
            let s = update.gradients(&f.params, &minibatch(&f), Some(term), &mut w);
            // Two of six ratios sit outside the clip range.
            assert!(
                (s.clip_fraction - 2.0 / 6.0).abs() < 1e-12,
                "{likelihood:?}"
            );
            let p: Vec<f64> = f.params.iter().map(|&v| v as f64).collect();
            let h = 1e-5;
            for i in 0..p.len() {
                let (mut hi, mut lo) = (p.clone(), p.clone());
                hi[i] += h;
                lo[i] -= h;
                let fd =
                    (objective(&f, &cfg, &bc, &hi) - objective(&f, &cfg, &bc, &lo)) / (2.0 * h);
                let g = w.grads[i] as f64;
                assert!(
                    (g - fd).abs() <= 1e-4 + 1e-3 * fd.abs(),
                    "{likelihood:?} parameter {i}: analytic {g} vs fd {fd}"
                );
            }
            // In parallel, the same gradient bit for bit.
            let par = UpdateConfig {
                parallel: true,
                ..cfg.clone()
            };
            let mut w2 = UpdateWork::default();
            let s2 = PpoUpdate {
                cfg: &par,
                ..update
            }
            .gradients(&f.params, &minibatch(&f), Some(term), &mut w2);
            assert_eq!((s, &w.grads), (s2, &w2.grads));
        }
    }

    #[test]
    fn the_mask_freezes_or_slows_the_other_actor_parameters() {
        let f = fixture(Likelihood::Censored);
        let cfg = config(Likelihood::Censored);
        let a_len = f.actor.n_params();
        let last = *f.actor.layers().last().unwrap();
        let bias = last.b_offset..last.b_offset + last.outputs;
        let step = |mask: Option<&ParamMask>| {
            let mut p = f.params.clone();
            let mut adam = Adam::new(p.len(), AdamConfig::default());
            let update = PpoUpdate {
                actor: &f.actor,
                critic: &f.critic,
                cfg: &cfg,
                mask,
            };
            update
                .step(
                    &mut p,
                    &mut adam,
                    &minibatch(&f),
                    None,
                    &mut UpdateWork::default(),
                )
                .unwrap();
            p
        };
        let mut mask = ParamMask {
            trainable: vec![bias.clone()],
            actor_len: a_len,
            other_lr_scale: 0.0,
            prox_l2: 0.0,
            anchor: f.params[..a_len].to_vec(),
        };
        let free = step(None);
        let frozen = step(Some(&mask));
        for (i, (now, was)) in frozen.iter().zip(&f.params[..a_len]).enumerate() {
            if bias.contains(&i) {
                assert_ne!(now, was, "trainable {i} moves");
            } else {
                assert_eq!(now, was, "frozen {i} stays");
            }
        }
        assert!(frozen[a_len..]
            .iter()
            .zip(&f.params[a_len..])
            .all(|(a, b)| a != b));
        // At a tenth of the step the others take a tenth of the free step
        // (same gradients before clipping, so the same Adam step).
        mask.other_lr_scale = 0.1;
        let slow = step(Some(&mask));
        for i in 0..a_len {
            let want = if bias.contains(&i) {
                free[i] - f.params[i]
            } else {
                0.1 * (free[i] - f.params[i])
            };
            let got = slow[i] - f.params[i];
            assert!(
                (got - want).abs() <= 1e-6 * (1.0 + want.abs()),
                "{i}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn target_kl_skips_the_step_and_the_log_std_cap_holds() {
        let f = fixture(Likelihood::Gaussian);
        let mut p = f.params.clone();
        let mut adam = Adam::new(p.len(), AdamConfig::default());
        let cfg = UpdateConfig {
            target_kl: Some(1e-6),
            ..config(Likelihood::Gaussian)
        };
        let update = PpoUpdate {
            actor: &f.actor,
            critic: &f.critic,
            cfg: &cfg,
            mask: None,
        };
        let mut w = UpdateWork::default();
        assert!(update
            .step(&mut p, &mut adam, &minibatch(&f), None, &mut w)
            .is_none());
        assert_eq!(p, f.params);
        let cfg = UpdateConfig {
            log_std_cap: Some(-0.9),
            ..config(Likelihood::Gaussian)
        };
        let s = PpoUpdate {
            cfg: &cfg,
            ..update
        }
        .step(&mut p, &mut adam, &minibatch(&f), None, &mut w)
        .unwrap();
        assert!(s.grad_norm > 0.0);
        let a_len = f.actor.n_params();
        assert!(p[a_len..a_len + ACT_DIM].iter().all(|&l| l <= -0.9));
    }
}
