//! Adam over one flat parameter slice, with PyTorch's semantics
//! (`torch.optim.Adam`, no AMSGrad), and global gradient-norm clipping
//! (`torch.nn.utils.clip_grad_norm_`).
//!
//! Per step `t` (from 1), for every element:
//!
//! ```text
//! g ← g + weight_decay · θ            (L2 added to the gradient, not AdamW)
//! m ← β1 m + (1 − β1) g
//! v ← β2 v + (1 − β2) g²
//! θ ← θ − (lr / (1 − β1^t)) · m / (√v / √(1 − β2^t) + eps)
//! ```
//!
//! `eps` defaults to 1e-5 (what SB3 and CleanRL pass for PPO; PyTorch's
//! own default is 1e-8). The learning rate may be changed between steps
//! (SB3's linear schedules) through [`Adam::config`].

use serde::{Deserialize, Serialize};

use super::real::Real;
#[cfg(target_arch = "x86_64")]
use super::real::{as_f32, as_f32_mut};

/// Adam hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Added to the bias-corrected `√v`.
    pub eps: f64,
    /// L2 coefficient added to the gradient (`g + wd·θ`); the paper uses 1e-3.
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    /// SB3's PPO: lr 3e-4, betas (0.9, 0.999), eps 1e-5, no weight decay.
    fn default() -> Self {
        AdamConfig {
            lr: 3e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-5,
            weight_decay: 0.0,
        }
    }
}

/// Adam state for a parameter slice of fixed length.
#[derive(Clone, Debug)]
pub struct Adam<T: Real> {
    /// Hyper-parameters (may be changed between steps).
    pub config: AdamConfig,
    m: Vec<T>,
    v: Vec<T>,
    t: u64,
}

impl<T: Real> Adam<T> {
    /// Fresh state (zero moments, step 0) for `n` parameters.
    pub fn new(n: usize, config: AdamConfig) -> Self {
        Adam {
            config,
            m: vec![T::ZERO; n],
            v: vec![T::ZERO; n],
            t: 0,
        }
    }

    /// Number of parameters.
    pub fn len(&self) -> usize {
        self.m.len()
    }

    /// True for zero parameters.
    pub fn is_empty(&self) -> bool {
        self.m.is_empty()
    }

    /// Steps taken since creation or [`Adam::reset`].
    pub fn steps(&self) -> u64 {
        self.t
    }

    /// First and second moment estimates.
    pub fn moments(&self) -> (&[T], &[T]) {
        (&self.m, &self.v)
    }

    /// Forgets the moments and the step count (a fresh optimiser, as at the
    /// start of each Reptile inner loop).
    pub fn reset(&mut self) {
        self.m.fill(T::ZERO);
        self.v.fill(T::ZERO);
        self.t = 0;
    }

    /// One update of `params` along `grads` (∂loss/∂params).
    pub fn step(&mut self, params: &mut [T], grads: &[T]) {
        assert_eq!(params.len(), self.m.len(), "parameter length");
        assert_eq!(grads.len(), self.m.len(), "gradient length");
        self.t += 1;
        let c = self.config;
        let t = self.t.min(i32::MAX as u64) as i32;
        let step_size = T::from_f64(c.lr / (1.0 - c.beta1.powi(t)));
        let bc2_sqrt = T::from_f64((1.0 - c.beta2.powi(t)).sqrt());
        let (b1, b2) = (T::from_f64(c.beta1), T::from_f64(c.beta2));
        let (one_b1, one_b2) = (T::from_f64(1.0 - c.beta1), T::from_f64(1.0 - c.beta2));
        let (eps, wd) = (T::from_f64(c.eps), T::from_f64(c.weight_decay));
        let k = AdamScalars {
            step_size,
            bc2_sqrt,
            b1,
            b2,
            one_b1,
            one_b2,
            eps,
            wd,
            decay: c.weight_decay != 0.0,
        };
        #[cfg(target_arch = "x86_64")]
        if let (Some(p), Some(g), Some(k)) = (as_f32_mut(&mut *params), as_f32(grads), k.as_f32()) {
            let (m, v) = (
                as_f32_mut(&mut self.m).expect("same T"),
                as_f32_mut(&mut self.v).expect("same T"),
            );
            // The same IEEE operations, only in wider vectors (no FMA
            // contraction), so every backend gives bit-identical updates.
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the feature was just detected.
                unsafe { adam_avx512(p, g, m, v, &k) };
            } else if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the feature was just detected.
                unsafe { adam_avx2(p, g, m, v, &k) };
            } else {
                adam_update(p, g, m, v, &k);
            }
            return;
        }
        adam_update(params, grads, &mut self.m, &mut self.v, &k);
    }
}

/// Per-step constants of the update, in the parameter type.
#[derive(Clone, Copy)]
struct AdamScalars<T> {
    step_size: T,
    bc2_sqrt: T,
    b1: T,
    b2: T,
    one_b1: T,
    one_b2: T,
    eps: T,
    wd: T,
    decay: bool,
}

impl<T: Real> AdamScalars<T> {
    #[cfg(target_arch = "x86_64")]
    fn as_f32(&self) -> Option<AdamScalars<f32>> {
        let f = |x: T| as_f32(std::slice::from_ref(&x)).map(|s| s[0]);
        Some(AdamScalars {
            step_size: f(self.step_size)?,
            bc2_sqrt: f(self.bc2_sqrt)?,
            b1: f(self.b1)?,
            b2: f(self.b2)?,
            one_b1: f(self.one_b1)?,
            one_b2: f(self.one_b2)?,
            eps: f(self.eps)?,
            wd: f(self.wd)?,
            decay: self.decay,
        })
    }
}

#[inline(always)]
fn adam_update<T: Real>(
    params: &mut [T],
    grads: &[T],
    m: &mut [T],
    v: &mut [T],
    k: &AdamScalars<T>,
) {
    for (((p, &g), m), v) in params.iter_mut().zip(grads).zip(m).zip(v) {
        let g = if k.decay { g + k.wd * *p } else { g };
        *m = k.b1 * *m + k.one_b1 * g;
        *v = k.b2 * *v + k.one_b2 * g * g;
        let denom = v.sqrt() / k.bc2_sqrt + k.eps;
        *p -= k.step_size * *m / denom;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn adam_avx2(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], k: &AdamScalars<f32>) {
    adam_update(p, g, m, v, k)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn adam_avx512(
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    k: &AdamScalars<f32>,
) {
    adam_update(p, g, m, v, k)
}

/// Scales `grads` so that their global L2 norm is at most `max_norm`
/// (PyTorch: factor `max_norm / (norm + 1e-6)` when below 1); returns the
/// norm before clipping (accumulated in f64).
pub fn clip_grad_norm<T: Real>(grads: &mut [T], max_norm: f64) -> f64 {
    let norm = l2_norm(grads);
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        let c = T::from_f64(coef);
        grads.iter_mut().for_each(|g| *g *= c);
    }
    norm
}

/// L2 norm of a slice, accumulated in f64 over eight partial sums.
pub fn l2_norm<T: Real>(x: &[T]) -> f64 {
    let mut acc = [0.0f64; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            let v = v.to_f64();
            *a += v * v;
        }
    }
    let tail: f64 = rest.iter().map(|v| v.to_f64() * v.to_f64()).sum();
    (acc.iter().sum::<f64>() + tail).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two steps computed by hand from the PyTorch formulas.
    #[test]
    fn matches_hand_computed_pytorch_steps() {
        let cfg = AdamConfig {
            lr: 0.1,
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-5,
            weight_decay: 0.01,
        };
        let mut opt = Adam::<f64>::new(2, cfg);
        let mut p = [1.0, -2.0];
        let g1 = [0.5, 0.25];
        let g2 = [-0.3, 0.1];
        opt.step(&mut p, &g1);
        opt.step(&mut p, &g2);

        let mut q = [1.0f64, -2.0];
        let (mut m, mut v) = ([0.0f64; 2], [0.0f64; 2]);
        for (t, g) in [(1, g1), (2, g2)] {
            for i in 0..2 {
                let gi = g[i] + 0.01 * q[i];
                m[i] = 0.9 * m[i] + 0.1 * gi;
                v[i] = 0.99 * v[i] + 0.01 * gi * gi;
                let mh = m[i] / (1.0 - 0.9f64.powi(t));
                let vh = v[i] / (1.0 - 0.99f64.powi(t));
                q[i] -= 0.1 * mh / (vh.sqrt() + 1e-5);
            }
        }
        for i in 0..2 {
            assert!((p[i] - q[i]).abs() < 1e-12, "{} vs {}", p[i], q[i]);
        }
        assert_eq!(opt.steps(), 2);
        opt.reset();
        assert_eq!(opt.steps(), 0);
        assert!(opt.moments().0.iter().all(|&x| x == 0.0));
    }

    #[test]
    fn first_step_moves_each_parameter_by_about_lr() {
        let mut opt = Adam::<f32>::new(3, AdamConfig::default());
        let mut p = [0.0f32; 3];
        opt.step(&mut p, &[1.0, -100.0, 1e-3]);
        for (x, s) in p.iter().zip([-1.0f32, 1.0, -1.0]) {
            // |Δ| = lr · |g| / (|g| + eps) ≈ lr.
            assert!((x - s * 3e-4).abs() < 3e-4 * 0.02, "{x}");
        }
    }

    #[test]
    fn minimises_a_quadratic() {
        let mut opt = Adam::<f64>::new(
            2,
            AdamConfig {
                lr: 0.05,
                ..AdamConfig::default()
            },
        );
        let mut p = [3.0, -2.0];
        for _ in 0..2000 {
            let g = [2.0 * (p[0] - 1.0), 20.0 * (p[1] + 0.5)];
            opt.step(&mut p, &g);
        }
        assert!(
            (p[0] - 1.0).abs() < 1e-3 && (p[1] + 0.5).abs() < 1e-3,
            "{p:?}"
        );
    }

    #[test]
    fn simd_update_is_bit_identical_to_the_scalar_loop() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
        let n = 1037;
        let cfg = AdamConfig {
            weight_decay: 1e-3,
            ..AdamConfig::default()
        };
        let mut opt = Adam::<f32>::new(n, cfg);
        let mut p: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut q = p.clone();
        let (mut m, mut v) = (vec![0.0f32; n], vec![0.0f32; n]);
        for t in 1..=3 {
            let g: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
            opt.step(&mut p, &g);
            let k = AdamScalars {
                step_size: (cfg.lr / (1.0 - cfg.beta1.powi(t))) as f32,
                bc2_sqrt: (1.0 - cfg.beta2.powi(t)).sqrt() as f32,
                b1: cfg.beta1 as f32,
                b2: cfg.beta2 as f32,
                one_b1: (1.0 - cfg.beta1) as f32,
                one_b2: (1.0 - cfg.beta2) as f32,
                eps: cfg.eps as f32,
                wd: cfg.weight_decay as f32,
                decay: true,
            };
            adam_update(&mut q, &g, &mut m, &mut v, &k);
        }
        assert!(p.iter().zip(&q).all(|(a, b)| a.to_bits() == b.to_bits()));
    }

    #[test]
    fn grad_norm_clipping() {
        let mut g = vec![3.0f32, 4.0, 0.0];
        let n = clip_grad_norm(&mut g, 0.5);
        assert!((n - 5.0).abs() < 1e-12);
        assert!((l2_norm(&g) - 0.5).abs() < 1e-6);
        assert!((g[0] / g[1] - 0.75).abs() < 1e-6, "direction kept");
        let mut small = vec![0.1f64, 0.2];
        let n = clip_grad_norm(&mut small, 0.5);
        assert!((n - 0.05f64.sqrt()).abs() < 1e-15);
        assert_eq!(small, vec![0.1, 0.2], "below the limit nothing changes");
        let long: Vec<f32> = (0..1001).map(|i| i as f32 * 1e-3).collect();
        let want: f64 = long.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt();
        assert!((l2_norm(&long) - want).abs() < 1e-12);
    }
}
