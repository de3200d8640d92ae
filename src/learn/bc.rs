//! The one behaviour-cloning loss of every learner: distillation of AUTO
//! ([`super::distill`]), GAIL's imitation and DAgger steps
//! ([`super::gail`]) and on-site adaptation ([`super::adapt`]) all fit the
//! actor's Gaussian mean `μ(s)` to demonstrated actions `a` through
//! [`BcLoss::eval`].
//!
//! Per action component the error is `e = μ − a` and the penalty `h(e)` is
//! one of three [`BcShape`]s: `e²` (distillation's weighted MSE), `½e²`
//! (GAIL's imitation step, adaptation's plain variant) or Huber with a
//! threshold δ (adaptation's default: beyond δ the loss grows linearly, so
//! a few large, saturated recovery actions do not dominate a fit of small
//! offsets). The loss is the weighted mean over samples,
//!
//! `L = coef · Σ_i w_i Σ_k h(e_ik) / Σ_i w_i`,
//!
//! with one weight per sample (uniform when none are given, so `Σ w = m`)
//! and a coefficient for its place in a larger objective (adaptation's BC
//! term inside a PPO minibatch). Two rules are explicit options rather than
//! properties of a caller:
//!
//! * **Saturation** ([`BcLoss::saturation_aware`]): a label at an action
//!   bound (`|a| ≥ 1`) with the mean beyond it has `e = 0`. Flight clips the
//!   mean to [−1, 1], so such a mean already flies the label; chasing ±1
//!   exactly (the planner flies bang-bang) would waste capacity.
//! * **Scaling**: the shape carries its own factor (`e²` vs `½e²`), the
//!   normalisation is always the total weight, and `coef` multiplies loss
//!   and gradient alike.
//!
//! Precision: the gradient is computed in the caller's type `T` (what the
//! networks train in), the returned loss is summed in `f64`.

use crate::nn::Real;
use crate::sim::ACT_DIM;

/// The penalty `h(e)` of one action component's error `e = μ − a`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BcShape {
    /// `h(e) = e²`, `h'(e) = 2e`.
    Squared,
    /// `h(e) = ½e²`, `h'(e) = e`.
    HalfSquared,
    /// Huber: `½e²` for `|e| ≤ δ`, `δ(|e| − ½δ)` beyond (`δ > 0`); the
    /// gradient is clipped to `±δ`.
    Huber {
        /// The threshold δ.
        delta: f64,
    },
}

/// A behaviour-cloning loss: its shape, the saturation rule and its
/// coefficient (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BcLoss {
    /// The per-component penalty.
    pub shape: BcShape,
    /// A label at a bound with the mean beyond it costs nothing.
    pub saturation_aware: bool,
    /// Multiplies the loss and its gradient.
    pub coef: f64,
}

impl BcLoss {
    /// `shape` with coefficient 1 and no saturation rule.
    pub fn new(shape: BcShape) -> BcLoss {
        BcLoss {
            shape,
            saturation_aware: false,
            coef: 1.0,
        }
    }

    /// Huber with threshold `delta`, or `½e²` for `delta = 0` (adaptation's
    /// `bc_huber` convention).
    pub fn huber_or_half_squared(delta: f64) -> BcLoss {
        BcLoss::new(if delta > 0.0 {
            BcShape::Huber { delta }
        } else {
            BcShape::HalfSquared
        })
    }

    /// The same loss with the saturation rule on or off.
    pub fn saturation_aware(self, on: bool) -> BcLoss {
        BcLoss {
            saturation_aware: on,
            ..self
        }
    }

    /// The same loss with coefficient `coef`.
    pub fn with_coef(self, coef: f64) -> BcLoss {
        BcLoss { coef, ..self }
    }

    /// The loss of `means` against `labels` (both `batch × ACT_DIM`),
    /// weighted by `weights` (one per sample; `None` = uniform).
    /// Overwrites `d_means` with ∂loss/∂μ and returns the loss (0, with a
    /// zero gradient, for zero total weight).
    pub fn eval<T: Real>(
        &self,
        means: &[T],
        labels: &[T],
        weights: Option<&[T]>,
        d_means: &mut [T],
    ) -> f64 {
        let m = means.len() / ACT_DIM;
        assert!(
            means.len() == labels.len()
                && d_means.len() == means.len()
                && means.len() == m * ACT_DIM
                && weights.is_none_or(|w| w.len() == m),
            "bc loss: mismatched lengths"
        );
        let total = match weights {
            Some(w) => w.iter().fold(T::ZERO, |s, &w| s + w),
            None => T::from_f64(m as f64),
        };
        if total <= T::ZERO {
            d_means.iter_mut().for_each(|d| *d = T::ZERO);
            return 0.0;
        }
        let inv = T::from_f64(self.coef) / total;
        let half = T::from_f64(0.5);
        let two = T::from_f64(2.0);
        let mut loss = 0.0f64;
        for i in 0..m {
            let w = weights.map(|w| w[i]);
            for k in 0..ACT_DIM {
                let j = i * ACT_DIM + k;
                let (mu, a) = (means[j], labels[j]);
                let beyond = (a >= T::ONE && mu > a) || (a <= -T::ONE && mu < a);
                let e = if self.saturation_aware && beyond {
                    T::ZERO
                } else {
                    mu - a
                };
                let (h, g) = match self.shape {
                    BcShape::Squared => (e * e, two * e),
                    BcShape::HalfSquared => (half * (e * e), e),
                    BcShape::Huber { delta } => {
                        let delta = T::from_f64(delta);
                        let abs = if e < T::ZERO { -e } else { e };
                        if abs > delta {
                            let g = if e < T::ZERO { -delta } else { delta };
                            (delta * (abs - half * delta), g)
                        } else {
                            (half * (e * e), e)
                        }
                    }
                };
                // (w·h'(e))·(coef/Σw): the order of the products is part of
                // the callers' recorded results.
                let (h, g) = match w {
                    Some(w) => (w.to_f64() * h.to_f64(), w * g),
                    None => (h.to_f64(), g),
                };
                loss += h;
                d_means[j] = g * inv;
            }
        }
        self.coef * (loss / total.to_f64())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::nn::{Activation, Mlp, MlpWorkspace};
    use crate::sim::OBS_DIM;

    /// Central differences of `f` at `x` against the analytic `d` (also
    /// distillation's value-loss test).
    pub(crate) fn fd_check(f: impl Fn(&[f64]) -> f64, x: &[f64], d: &[f64]) {
        let h = 1e-6;
        for i in 0..x.len() {
            let (mut p, mut m) = (x.to_vec(), x.to_vec());
            p[i] += h;
            m[i] -= h;
            let fd = (f(&p) - f(&m)) / (2.0 * h);
            assert!(
                (d[i] - fd).abs() <= 1e-7 * (1.0 + fd.abs()),
                "component {i}: analytic {} vs fd {fd}",
                d[i]
            );
        }
    }

    // Sample 0: plain; 1: label at +1, mean beyond (free with the
    // saturation rule) and at −1 with the mean inside; 2: zero weight; 3:
    // label −1, mean beyond.
    const MEANS: [f64; 8] = [0.3, -0.2, 1.4, -0.5, 0.7, 0.1, -1.3, 0.9];
    const LABELS: [f64; 8] = [0.1, 0.4, 1.0, -1.0, -0.2, 0.5, -1.0, 1.0];
    const W: [f64; 4] = [1.0, 2.0, 0.0, 0.5];

    #[test]
    fn squared_loss_weights_samples_and_frees_saturated_labels() {
        let sq = BcLoss::new(BcShape::Squared).saturation_aware(true);
        let mut d = [0.0; 8];
        let l = sq.eval(&MEANS, &LABELS, Some(&W), &mut d);
        let want =
            (0.2f64.powi(2) + 0.6f64.powi(2) + 2.0 * 0.5f64.powi(2) + 0.5 * 0.1f64.powi(2)) / 3.5;
        assert!((l - want).abs() < 1e-12, "{l} vs {want}");
        assert_eq!((d[2], d[4], d[5], d[6]), (0.0, 0.0, 0.0, 0.0));
        assert!(d[3] != 0.0 && d[7] != 0.0);
        fd_check(|x| sq.eval(x, &LABELS, Some(&W), &mut [0.0; 8]), &MEANS, &d);
        // Without the saturation rule every error counts.
        let plain = sq.saturation_aware(false);
        let l2 = plain.eval(&MEANS, &LABELS, Some(&W), &mut d);
        assert!(l2 > l);
        assert!(d[2] != 0.0 && d[6] != 0.0);
        fd_check(
            |x| plain.eval(x, &LABELS, Some(&W), &mut [0.0; 8]),
            &MEANS,
            &d,
        );
        assert_eq!(sq.eval(&MEANS, &LABELS, Some(&[0.0; 4]), &mut d), 0.0);
        assert_eq!(d, [0.0; 8]);
    }

    #[test]
    fn half_squared_and_huber_shapes_and_the_coefficient() {
        let mut d = [0.0; 8];
        // ½e², uniform weights: the mean over the 4 samples.
        let half = BcLoss::new(BcShape::HalfSquared);
        let l = half.eval(&MEANS, &LABELS, None, &mut d);
        let e: Vec<f64> = MEANS.iter().zip(&LABELS).map(|(m, a)| m - a).collect();
        let want = e.iter().map(|e| 0.5 * e * e).sum::<f64>() / 4.0;
        assert!((l - want).abs() < 1e-12, "{l} vs {want}");
        for (d, e) in d.iter().zip(&e) {
            assert!((d - e / 4.0).abs() < 1e-15);
        }
        fd_check(|x| half.eval(x, &LABELS, None, &mut [0.0; 8]), &MEANS, &d);
        // Huber δ = 0.3: quadratic inside, linear outside, continuous at δ.
        let hub = BcLoss::new(BcShape::Huber { delta: 0.3 });
        let l = hub.eval(&MEANS, &LABELS, None, &mut d);
        let h = |e: f64| {
            if e.abs() > 0.3 {
                0.3 * (e.abs() - 0.15)
            } else {
                0.5 * e * e
            }
        };
        let want = e.iter().map(|&e| h(e)).sum::<f64>() / 4.0;
        assert!((l - want).abs() < 1e-12, "{l} vs {want}");
        for (d, &e) in d.iter().zip(&e) {
            assert!((d - e.clamp(-0.3, 0.3) / 4.0).abs() < 1e-15);
        }
        fd_check(|x| hub.eval(x, &LABELS, None, &mut [0.0; 8]), &MEANS, &d);
        let (lo, hi) = (h(0.3 - 1e-9), h(0.3 + 1e-9));
        assert!((lo - hi).abs() < 1e-9);
        // Huber with the saturation rule: the free components stay free.
        let mut ds = [0.0; 8];
        hub.saturation_aware(true)
            .eval(&MEANS, &LABELS, None, &mut ds);
        assert_eq!((ds[2], ds[6]), (0.0, 0.0));
        // The coefficient scales loss and gradient; δ = 0 means ½e².
        let mut d3 = [0.0; 8];
        let l3 = hub.with_coef(3.0).eval(&MEANS, &LABELS, None, &mut d3);
        assert!((l3 - 3.0 * l).abs() < 1e-12);
        for (a, b) in d3.iter().zip(&d) {
            assert!((a - 3.0 * b).abs() < 1e-15);
        }
        assert_eq!(
            BcLoss::huber_or_half_squared(0.0).shape,
            BcShape::HalfSquared
        );
        // Weights of 1 are the uniform loss, bit for bit.
        let (mut du, mut dw) = ([0.0f32; 8], [0.0f32; 8]);
        let m32: Vec<f32> = MEANS.iter().map(|&v| v as f32).collect();
        let a32: Vec<f32> = LABELS.iter().map(|&v| v as f32).collect();
        for shape in [
            BcShape::Squared,
            BcShape::HalfSquared,
            BcShape::Huber { delta: 0.3 },
        ] {
            let b = BcLoss::new(shape);
            let lu = b.eval(&m32, &a32, None, &mut du);
            let lw = b.eval(&m32, &a32, Some(&[1.0; 4]), &mut dw);
            assert_eq!((lu, du), (lw, dw));
        }
    }

    /// The loss through the actor network: ∂loss/∂params by backprop
    /// against central differences in f64.
    #[test]
    fn bc_gradient_through_the_network_matches_central_differences() {
        let mlp = Mlp::new(&[OBS_DIM, 9, 7, ACT_DIM], Activation::Tanh).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let params: Vec<f64> = (0..mlp.n_params())
            .map(|_| rng.random_range(-0.8..0.8))
            .collect();
        let batch = 6;
        let x: Vec<f64> = (0..batch * OBS_DIM)
            .map(|_| rng.random_range(-1.5..1.5))
            .collect();
        // Labels inside and at the bounds; none within reach of a kink.
        let labels: Vec<f64> = (0..batch * ACT_DIM)
            .map(|i| match i % 4 {
                0 => 1.0,
                1 => -1.0,
                _ => rng.random_range(-0.9..0.9),
            })
            .collect();
        let w: Vec<f64> = (0..batch).map(|_| rng.random_range(0.5..3.0)).collect();
        let bc = BcLoss::new(BcShape::Squared).saturation_aware(true);
        let loss = |p: &[f64]| {
            let mut ws = MlpWorkspace::<f64>::new();
            let means = mlp.forward_batch(p, &x, &mut ws).to_vec();
            bc.eval(&means, &labels, Some(&w), &mut vec![0.0; means.len()])
        };
        let mut ws = MlpWorkspace::<f64>::new();
        let means = mlp.forward_batch(&params, &x, &mut ws).to_vec();
        let mut d = vec![0.0; means.len()];
        bc.eval(&means, &labels, Some(&w), &mut d);
        let mut g = vec![0.0; mlp.n_params()];
        mlp.backward_batch(&params, &mut ws, &d, &mut g, None);
        fd_check(loss, &params, &g);
    }
}
