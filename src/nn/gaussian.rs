//! Diagonal Gaussian policy head with a state-independent log standard
//! deviation (SB3's `DiagGaussianDistribution`, CleanRL's `actor_logstd`):
//! the network outputs the mean `μ(s)`, a free parameter vector `log σ`
//! (one per action dimension, initialised to 0) sets the spread.
//!
//! Where `log σ` lives is up to the owner; [`crate::nn::ActorCritic`] keeps
//! it in the flat parameter vector right after the actor's weights so that
//! Adam, gradient clipping and Reptile see one vector.
//!
//! Per sample, with `d` dimensions and `z_i = (a_i − μ_i) / σ_i`:
//!
//! * `log p(a) = Σ_i [ −z_i²/2 − log σ_i − ln(2π)/2 ]`
//! * `∂ log p / ∂μ_i = z_i / σ_i`, `∂ log p / ∂ log σ_i = z_i² − 1`
//! * `H = Σ_i [ 1/2 + ln(2π)/2 + log σ_i ]`, `∂H / ∂ log σ_i = 1`
//!
//! Actions are sampled unclipped (PPO's log-probabilities refer to these);
//! the env and the flight path clip to [-1, 1] ([`DiagGaussian::deterministic`]).
//! Where only the clipped action is known (what a vehicle flew), its exact
//! likelihood is the censored Gaussian's ([`censored_log_prob`]), whose
//! tail masses come from [`ln_norm_cdf`]: the `libm` crate's `erfc`, and an
//! asymptotic series in log form where that underflows ([`ln_erfc`]).

use rand::Rng;
use rand_distr::StandardNormal;

use super::real::Real;

/// `ln(2π) / 2`.
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// A diagonal Gaussian over `dim` action dimensions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DiagGaussian {
    /// Number of action dimensions.
    pub dim: usize,
}

impl DiagGaussian {
    /// A head over `dim` dimensions.
    pub fn new(dim: usize) -> DiagGaussian {
        DiagGaussian { dim }
    }

    /// `log p(action | mean, log_std)` for one sample.
    pub fn log_prob<T: Real>(&self, mean: &[T], log_std: &[T], action: &[T]) -> T {
        self.check(mean, log_std, action);
        let mut lp = T::ZERO;
        for i in 0..self.dim {
            let z = (action[i] - mean[i]) * (-log_std[i]).exp();
            lp -= T::from_f64(0.5) * z * z + log_std[i] + T::from_f64(HALF_LN_2PI);
        }
        lp
    }

    /// Log-probability and its gradients for one sample: overwrites
    /// `d_mean` with `∂ log p / ∂μ`, adds `∂ log p / ∂ log σ` to
    /// `d_log_std`; returns `log p`.
    pub fn log_prob_grad<T: Real>(
        &self,
        mean: &[T],
        log_std: &[T],
        action: &[T],
        d_mean: &mut [T],
        d_log_std: &mut [T],
    ) -> T {
        self.check(mean, log_std, action);
        assert!(d_mean.len() == self.dim && d_log_std.len() == self.dim);
        let mut lp = T::ZERO;
        for i in 0..self.dim {
            let inv_std = (-log_std[i]).exp();
            let z = (action[i] - mean[i]) * inv_std;
            lp -= T::from_f64(0.5) * z * z + log_std[i] + T::from_f64(HALF_LN_2PI);
            d_mean[i] = z * inv_std;
            d_log_std[i] += z * z - T::ONE;
        }
        lp
    }

    /// Log-probabilities of a batch: `means` and `actions` are
    /// `batch × dim`, `out` is `batch`.
    pub fn log_prob_batch<T: Real>(
        &self,
        means: &[T],
        log_std: &[T],
        actions: &[T],
        out: &mut [T],
    ) {
        assert_eq!(means.len(), out.len() * self.dim, "means length");
        assert_eq!(actions.len(), means.len(), "actions length");
        let norm: T =
            log_std.iter().copied().sum::<T>() + T::from_f64(HALF_LN_2PI * self.dim as f64);
        for ((o, m), a) in out
            .iter_mut()
            .zip(means.chunks_exact(self.dim))
            .zip(actions.chunks_exact(self.dim))
        {
            let mut q = T::ZERO;
            for i in 0..self.dim {
                let z = (a[i] - m[i]) * (-log_std[i]).exp();
                q += z * z;
            }
            *o = -(T::from_f64(0.5) * q) - norm;
        }
    }

    /// Backward of [`DiagGaussian::log_prob_batch`]: given `d_logp`
    /// (∂loss/∂log p per sample), overwrites `d_means` (`batch × dim`) with
    /// ∂loss/∂μ and adds ∂loss/∂log σ to `d_log_std`.
    pub fn log_prob_backward_batch<T: Real>(
        &self,
        means: &[T],
        log_std: &[T],
        actions: &[T],
        d_logp: &[T],
        d_means: &mut [T],
        d_log_std: &mut [T],
    ) {
        assert_eq!(means.len(), d_logp.len() * self.dim, "means length");
        assert_eq!(actions.len(), means.len(), "actions length");
        assert_eq!(d_means.len(), means.len(), "d_means length");
        assert!(log_std.len() == self.dim && d_log_std.len() == self.dim);
        for (((dm, m), a), &g) in d_means
            .chunks_exact_mut(self.dim)
            .zip(means.chunks_exact(self.dim))
            .zip(actions.chunks_exact(self.dim))
            .zip(d_logp)
        {
            for i in 0..self.dim {
                let inv_std = (-log_std[i]).exp();
                let z = (a[i] - m[i]) * inv_std;
                dm[i] = g * z * inv_std;
                d_log_std[i] += g * (z * z - T::ONE);
            }
        }
    }

    /// Entropy (independent of the mean).
    pub fn entropy<T: Real>(&self, log_std: &[T]) -> T {
        assert_eq!(log_std.len(), self.dim);
        log_std.iter().copied().sum::<T>() + T::from_f64((0.5 + HALF_LN_2PI) * self.dim as f64)
    }

    /// Adds `scale · ∂H/∂log σ` (= `scale` per dimension) to `d_log_std`.
    pub fn entropy_grad<T: Real>(&self, scale: T, d_log_std: &mut [T]) {
        assert_eq!(d_log_std.len(), self.dim);
        d_log_std.iter_mut().for_each(|d| *d += scale);
    }

    /// Draws `action = μ + σ ε`, `ε ~ N(0, I)` from `rng` (not clipped).
    pub fn sample<T: Real, R: Rng + ?Sized>(
        &self,
        mean: &[T],
        log_std: &[T],
        rng: &mut R,
        action: &mut [T],
    ) {
        self.check(mean, log_std, action);
        for i in 0..self.dim {
            let eps: f64 = rng.sample(StandardNormal);
            action[i] = mean[i] + log_std[i].exp() * T::from_f64(eps);
        }
    }

    /// [`DiagGaussian::sample`] for every row of `means` (`batch × dim`)
    /// into `actions` (same shape), rows in order (so the draws are the same
    /// as sampling row by row from the same `rng`).
    pub fn sample_batch<T: Real, R: Rng + ?Sized>(
        &self,
        means: &[T],
        log_std: &[T],
        rng: &mut R,
        actions: &mut [T],
    ) {
        assert_eq!(means.len(), actions.len(), "actions length");
        assert_eq!(means.len() % self.dim.max(1), 0, "means length");
        for (m, a) in means
            .chunks_exact(self.dim)
            .zip(actions.chunks_exact_mut(self.dim))
        {
            self.sample(m, log_std, rng, a);
        }
    }

    /// The deterministic action: `clip(μ, −1, 1)` per dimension (NaN → 0,
    /// so a flight path never emits NaN).
    pub fn deterministic<T: Real>(&self, mean: &[T], action: &mut [T]) {
        assert!(mean.len() == self.dim && action.len() == self.dim);
        for (a, m) in action.iter_mut().zip(mean) {
            *a = clip_unit(*m);
        }
    }

    fn check<T>(&self, mean: &[T], log_std: &[T], action: &[T]) {
        assert!(
            mean.len() == self.dim && log_std.len() == self.dim && action.len() == self.dim,
            "Gaussian head over {} dimensions: lengths {}, {}, {}",
            self.dim,
            mean.len(),
            log_std.len(),
            action.len()
        );
    }
}

/// `clip(x, −1, 1)`, NaN → 0.
#[inline]
pub fn clip_unit<T: Real>(x: T) -> T {
    if x > T::ONE {
        T::ONE
    } else if x < -T::ONE {
        -T::ONE
    } else if x.is_finite() {
        x
    } else {
        T::ZERO
    }
}

/// `ln Φ(x)` of the standard normal CDF, accurate for all `x` (no
/// underflow in the far left tail).
pub fn ln_norm_cdf(x: f64) -> f64 {
    // Φ(x) = erfc(−x/√2)/2.
    ln_erfc(-x * std::f64::consts::FRAC_1_SQRT_2) - std::f64::consts::LN_2
}

/// Where [`ln_erfc`] leaves `libm::erfc` for the asymptotic series.
///
/// `erfc(z) ≈ e^{−z²}/(z√π)` leaves the normal `f64` range near z = 26.5
/// (subnormal, losing digits) and is 0 from about z = 27.3, so the logarithm
/// of libm's value would lose precision and then be −∞. The censored
/// likelihood reaches that far: a mean a few tenths past a bound with σ =
/// e⁻⁴ puts `z` in the tens. At z = 20 both forms agree to the last bits
/// (libm is correctly rounded to about 1 ulp there, the series' first
/// omitted term is 1.2·10⁻¹⁷ relative), well before any underflow.
pub const LN_ERFC_TAIL_FROM: f64 = 20.0;

/// `ln erfc(z)` for every `z`: `ln(libm::erfc(z))` below
/// [`LN_ERFC_TAIL_FROM`], beyond it the asymptotic expansion
/// `erfc(z) = e^{−z²}/(z√π) · (1 + Σ_{n≥1} (−1)ⁿ (2n−1)!! / (2z²)ⁿ)` in log
/// form (seven terms: below the `f64` resolution for z ≥ 20), which
/// neither underflows nor loses precision however far the tail.
pub fn ln_erfc(z: f64) -> f64 {
    if z < LN_ERFC_TAIL_FROM {
        return libm::erfc(z).ln();
    }
    let q = 1.0 / (2.0 * z * z);
    let (mut term, mut sum) = (1.0f64, 0.0f64);
    for n in 1..=7 {
        term *= -((2 * n - 1) as f64) * q;
        sum += term;
    }
    // ln(z√π) = ln z + ln(π)/2.
    -z * z - z.ln() - 0.572_364_942_924_700_1 + sum.ln_1p()
}

/// `ln N(x; 0, 1)`.
pub fn ln_norm_pdf(x: f64) -> f64 {
    -0.5 * x * x - 0.918_938_533_204_672_8
}

/// Log-likelihood of one flown (clipped) action component under
/// `N(μ, σ²)` clipped to [−1, 1] (a "censored" Gaussian: a density inside
/// (−1, 1), the probability mass `Φ((μ − 1)/σ)` resp. `Φ((−1 − μ)/σ)` at a
/// bound), with ∂/∂μ and ∂/∂log σ; what adaptation's importance ratios
/// use for the clipped actions a vehicle actually flew.
pub fn censored_log_prob(mu: f64, log_std: f64, a: f64) -> (f64, f64, f64) {
    let sigma = log_std.exp();
    if a >= 1.0 || a <= -1.0 {
        // P(sample beyond the bound) = Φ(x), x = s(μ − s)/σ with s = ±1.
        let s = if a >= 1.0 { 1.0 } else { -1.0 };
        let x = s * (mu - s) / sigma;
        let lp = ln_norm_cdf(x);
        // Inverse Mills ratio φ(x)/Φ(x), stable in both tails.
        let m = (ln_norm_pdf(x) - lp).exp();
        (lp, s * m / sigma, -m * x)
    } else {
        let z = (a - mu) / sigma;
        let lp = ln_norm_pdf(z) - log_std;
        (lp, z / sigma, z * z - 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `ln erfc(z)` to 25 digits (mpmath, 40-digit arithmetic).
    // The digits as computed, beyond f64's: the nearest f64 is the reference.
    #[allow(clippy::excessive_precision)]
    const LN_ERFC: [(f64, f64); 15] = [
        (-3.0, 0.693_136_135_250_446_810_3),
        (-0.5, 0.419_039_147_775_559_580_4),
        (0.0, 0.0),
        (0.5, -0.735_011_129_837_084_403_0),
        (1.0, -1.849_605_509_933_248_248_6),
        (3.0, -10.720_363_041_981_112_567_7),
        (5.0, -27.200_889_545_537_434_422_4),
        (10.0, -102.879_889_024_844_888_574_8),
        (20.0, -403.569_343_334_104_234_963_0),
        (26.0, -679.831_199_763_194_230_262_4),
        (27.0, -732.868_886_507_897_410_976_4),
        (30.0, -903.974_117_110_643_878_079_6),
        (50.0, -2_504.484_587_848_451_371_873),
        (100.0, -10_005.177_585_122_664_332_57),
        (1000.0, -1_000_007.480_120_721_906_212),
    ];

    #[test]
    #[allow(clippy::excessive_precision)]
    fn ln_erfc_is_accurate_on_both_sides_of_the_tail_switch() {
        for &(z, want) in &LN_ERFC {
            let got = ln_erfc(z);
            // A few ulps of the value (or of 1 near 0).
            assert!(
                (got - want).abs() <= 4.0 * f64::EPSILON * want.abs().max(1.0),
                "ln erfc({z}) = {got}, want {want} (off by {:e})",
                got - want
            );
        }
        // Where libm alone fails: subnormal near 27, zero beyond.
        assert!(libm::erfc(27.5) < f64::MIN_POSITIVE && libm::erfc(28.0) == 0.0);
        assert!(ln_erfc(28.0).is_finite() && ln_erfc(1e6).is_finite());
        // Continuous at the switch: libm's value just below and the series
        // just above agree with each other and with libm at the point.
        let z = LN_ERFC_TAIL_FROM;
        let below = ln_erfc(z - 1e-12);
        let above = ln_erfc(z);
        let slope = -2.0 * z - 1.0 / z; // d/dz ln erfc(z) in the tail.
        assert!(
            (above - below - slope * 1e-12).abs() < 1e-12,
            "{below} {above}"
        );
        assert!((above - libm::erfc(z).ln()).abs() <= 2.0 * f64::EPSILON * above.abs());
        // Monotone through the switch.
        let zs: Vec<f64> = (0..200).map(|i| z - 1e-3 + i as f64 * 1e-5).collect();
        assert!(zs.windows(2).all(|w| ln_erfc(w[1]) < ln_erfc(w[0])));
        // ln Φ(x) = ln erfc(−x/√2) − ln 2, to 25 digits (mpmath).
        for &(x, want) in &[
            (-1.0, -1.841_021_645_009_263_505_8),
            (2.0, -0.023_012_909_328_963_488_465),
            (-10.0, -53.231_285_150_512_470_578),
            (-40.0, -804.608_442_013_753_788_167),
        ] {
            let got = ln_norm_cdf(x);
            assert!(
                (got - want).abs() <= 8.0 * f64::EPSILON * want.abs().max(1.0),
                "ln Φ({x}) = {got}, want {want}"
            );
        }
    }

    #[test]
    fn censored_likelihood_matches_finite_differences_and_known_values() {
        assert!((ln_norm_cdf(0.0) - 0.5f64.ln()).abs() < 1e-7);
        assert!((ln_norm_cdf(-1.0) - 0.158_655_253_931_457f64.ln()).abs() < 1e-6);
        assert!((ln_norm_cdf(2.0) - 0.977_249_868_051_821f64.ln()).abs() < 1e-7);
        // Far tail: ln Φ(−10) = −53.2312852…, no underflow.
        assert!((ln_norm_cdf(-10.0) + 53.231_285_2).abs() < 1e-5);
        for &(mu, ls, a) in &[
            (0.3, -1.0, 0.1),
            (0.9, -2.0, 1.0),
            (-0.7, -0.5, -1.0),
            (1.6, -3.0, 1.0),
            (0.2, -1.5, -1.0),
        ] {
            let (_, gm, gs) = censored_log_prob(mu, ls, a);
            let h = 1e-5;
            let fm = (censored_log_prob(mu + h, ls, a).0 - censored_log_prob(mu - h, ls, a).0)
                / (2.0 * h);
            let fs = (censored_log_prob(mu, ls + h, a).0 - censored_log_prob(mu, ls - h, a).0)
                / (2.0 * h);
            assert!(
                (fm - gm).abs() < 1e-4 * (1.0 + gm.abs()),
                "{mu} {ls} {a}: {fm} vs {gm}"
            );
            assert!(
                (fs - gs).abs() < 1e-4 * (1.0 + gs.abs()),
                "{mu} {ls} {a}: {fs} vs {gs}"
            );
        }
        // The clipped mass at the bound is a probability: Φ((μ−1)/σ) ≤ 1.
        let (lp, _, _) = censored_log_prob(3.0, -1.0, 1.0);
        assert!(lp <= 0.0 && lp > -1e-6);
    }

    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn fd(f: impl Fn(f64) -> f64, x: f64) -> f64 {
        let h = 1e-6;
        (f(x + h) - f(x - h)) / (2.0 * h)
    }

    #[test]
    fn log_prob_matches_closed_form_density() {
        let g = DiagGaussian::new(2);
        let (m, ls, a) = ([0.3, -0.2], [-0.5, 0.1], [0.1, 0.4]);
        let dens: f64 = (0..2)
            .map(|i| {
                let s = f64::exp(ls[i]);
                (-(a[i] - m[i]) * (a[i] - m[i]) / (2.0 * s * s)).exp()
                    / (s * (2.0 * std::f64::consts::PI).sqrt())
            })
            .product();
        assert!((g.log_prob(&m, &ls, &a) - dens.ln()).abs() < 1e-12);
        let mut out = [0.0];
        g.log_prob_batch(&m, &ls, &a, &mut out);
        assert!((out[0] - dens.ln()).abs() < 1e-12);
    }

    #[test]
    fn log_prob_and_entropy_gradients_match_central_differences() {
        let g = DiagGaussian::new(3);
        let m = [0.3, -0.2, 0.9];
        let ls = [-0.5, 0.1, -1.2];
        let a = [0.1, 0.4, 0.2];
        let mut dm = [0.0; 3];
        let mut dls = [0.0; 3];
        g.log_prob_grad(&m, &ls, &a, &mut dm, &mut dls);
        for i in 0..3 {
            let f_m = |x: f64| {
                let mut mm = m;
                mm[i] = x;
                g.log_prob(&mm, &ls, &a)
            };
            let f_s = |x: f64| {
                let mut ll = ls;
                ll[i] = x;
                g.log_prob(&m, &ll, &a)
            };
            assert!((dm[i] - fd(f_m, m[i])).abs() < 1e-7, "d mean {i}");
            assert!((dls[i] - fd(f_s, ls[i])).abs() < 1e-7, "d log_std {i}");
            let f_h = |x: f64| {
                let mut ll = ls;
                ll[i] = x;
                g.entropy(&ll)
            };
            let mut dh = [0.0; 3];
            g.entropy_grad(1.0, &mut dh);
            assert!((dh[i] - fd(f_h, ls[i])).abs() < 1e-8, "d entropy {i}");
        }
    }

    #[test]
    fn batched_backward_matches_central_differences() {
        let g = DiagGaussian::new(2);
        let means = [0.3, -0.2, 0.5, 0.1, -0.7, 0.0];
        let actions = [0.1, 0.4, 0.6, -0.3, -0.2, 0.05];
        let ls = [-0.4, 0.3];
        let w = [0.7, -1.3, 0.4]; // loss = Σ w_b log p_b
        let loss = |m: &[f64], l: &[f64]| {
            let mut out = [0.0; 3];
            g.log_prob_batch(m, l, &actions, &mut out);
            out.iter().zip(&w).map(|(a, b)| a * b).sum::<f64>()
        };
        let mut dm = [f64::NAN; 6];
        let mut dls = [0.5, 0.5];
        g.log_prob_backward_batch(&means, &ls, &actions, &w, &mut dm, &mut dls);
        for i in 0..6 {
            let f = |x: f64| {
                let mut mm = means;
                mm[i] = x;
                loss(&mm, &ls)
            };
            assert!((dm[i] - fd(f, means[i])).abs() < 1e-7);
        }
        for i in 0..2 {
            let f = |x: f64| {
                let mut ll = ls;
                ll[i] = x;
                loss(&means, &ll)
            };
            assert!((dls[i] - 0.5 - fd(f, ls[i])).abs() < 1e-7);
        }
    }

    #[test]
    fn entropy_matches_closed_form_and_sampling_has_right_moments() {
        let g = DiagGaussian::new(2);
        let ls = [-0.5f64, 0.2];
        let want: f64 = ls
            .iter()
            .map(|l| 0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln() + l)
            .sum();
        assert!((g.entropy(&ls) - want).abs() < 1e-12);

        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mean = [0.25f32, -0.5];
        let ls32 = [-0.5f32, 0.2];
        let n = 200_000;
        let (mut s, mut s2) = ([0.0f64; 2], [0.0f64; 2]);
        let mut a = [0.0f32; 2];
        for _ in 0..n {
            g.sample(&mean, &ls32, &mut rng, &mut a);
            for i in 0..2 {
                s[i] += a[i] as f64;
                s2[i] += (a[i] as f64).powi(2);
            }
        }
        for i in 0..2 {
            let mu = s[i] / n as f64;
            let sd = (s2[i] / n as f64 - mu * mu).sqrt();
            assert!((mu - mean[i] as f64).abs() < 0.01, "mean {mu}");
            assert!((sd - (ls32[i] as f64).exp()).abs() < 0.01, "std {sd}");
        }
        // Batched sampling is row-by-row sampling.
        let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(4), ChaCha8Rng::seed_from_u64(4));
        let means = [0.1f32, 0.2, -0.3, 0.4, 0.5, -0.6];
        let mut batch = [0.0f32; 6];
        g.sample_batch(&means, &ls32, &mut r1, &mut batch);
        for (m, a) in means.chunks(2).zip(batch.chunks(2)) {
            let mut one = [0.0f32; 2];
            g.sample(m, &ls32, &mut r2, &mut one);
            assert_eq!(one, a);
        }
        // Same seed, same draws.
        let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(4), ChaCha8Rng::seed_from_u64(4));
        let (mut a1, mut a2) = ([0.0f32; 2], [0.0f32; 2]);
        g.sample(&mean, &ls32, &mut r1, &mut a1);
        g.sample(&mean, &ls32, &mut r2, &mut a2);
        assert_eq!(a1, a2);
    }

    #[test]
    fn deterministic_action_is_clipped_mean() {
        let g = DiagGaussian::new(2);
        let mut a = [0.0f32; 2];
        g.deterministic(&[1.7, -0.3], &mut a);
        assert_eq!(a, [1.0, -0.3]);
        g.deterministic(&[f32::NAN, f32::NEG_INFINITY], &mut a);
        assert_eq!(a, [0.0, -1.0]);
    }
}
