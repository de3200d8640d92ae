//! State normalisation as in the paper: per-dimension mean and variance
//! gathered from an experience buffer during training, then frozen and
//! stored with the policy.
//!
//! [`RunningStats`] accumulates (Welford per sample, Chan et al.'s parallel
//! formula to merge), so several rollout threads can each gather their own
//! statistics and combine them exactly. [`Normaliser`] is the frozen result:
//! `apply(o) = clip((o − mean) / sqrt(var + 1e-8), −10, 10)`.
//!
//! This differs from a running normaliser such as SB3's `VecNormalize`,
//! which updates its statistics during every rollout, so the inputs a policy
//! saw early in training were scaled differently from later ones, and the
//! statistics must be shipped and reloaded separately. Here the statistics
//! only change between training stages (the trainer freezes a new
//! `Normaliser` and keeps training with it), so a policy's weights and the
//! statistics its inputs were scaled with never drift apart; the policy file
//! carries them, and the flight program applies exactly the stored values.
//! A fresh policy uses the identity normaliser (mean 0, variance 1; the
//! `1e-8` still applies, which is a relative change of 5·10⁻⁹).

use serde::{Deserialize, Serialize};

use crate::sim::{Obs, OBS_DIM};

/// Added to the variance before the square root.
pub const NORM_EPS: f64 = 1e-8;
/// Normalised values are clipped to ±`NORM_CLIP`.
pub const NORM_CLIP: f64 = 10.0;

/// Why statistics cannot become a normaliser.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NormaliserError {
    /// Statistics of the wrong dimension.
    #[error("normaliser needs {expected} dimensions, statistics have {found}")]
    Dimension {
        /// [`OBS_DIM`].
        expected: usize,
        /// What was given.
        found: usize,
    },
    /// No samples were gathered.
    #[error("normaliser statistics hold no samples")]
    Empty,
    /// NaN or infinite mean or variance.
    #[error("normaliser {field}[{dim}] is not finite ({value})")]
    NonFinite {
        /// `"mean"` or `"var"`.
        field: &'static str,
        /// Dimension index.
        dim: usize,
        /// The offending value.
        value: f64,
    },
    /// A variance below zero.
    #[error("normaliser var[{dim}] is negative ({value})")]
    NegativeVariance {
        /// Dimension index.
        dim: usize,
        /// The offending value.
        value: f64,
    },
}

/// Mergeable running mean and (population) variance per dimension.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunningStats {
    count: u64,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl RunningStats {
    /// No samples yet, `dim` dimensions.
    pub fn new(dim: usize) -> RunningStats {
        RunningStats {
            count: 0,
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
        }
    }

    /// Dimensions.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Samples seen.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Per-dimension mean (zeros before the first sample).
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// Per-dimension population variance (`M2 / n`, as SB3's
    /// `RunningMeanStd`); zeros before the first sample.
    pub fn variance(&self) -> Vec<f64> {
        let n = self.count.max(1) as f64;
        self.m2.iter().map(|m| m / n).collect()
    }

    /// Adds one sample (Welford).
    pub fn push(&mut self, x: &[f64]) {
        assert_eq!(x.len(), self.dim(), "sample dimension");
        self.count += 1;
        let n = self.count as f64;
        for ((m, s), &v) in self.mean.iter_mut().zip(&mut self.m2).zip(x) {
            let d = v - *m;
            *m += d / n;
            *s += d * (v - *m);
        }
    }

    /// Adds every row of `xs` (`n × dim`, row-major).
    pub fn push_rows(&mut self, xs: &[f64]) {
        assert_eq!(
            xs.len() % self.dim().max(1),
            0,
            "rows of {} values",
            self.dim()
        );
        for row in xs.chunks_exact(self.dim().max(1)) {
            self.push(row);
        }
    }

    /// Combines `other` into `self` (Chan, Golub & LeVeque): the result is
    /// what one accumulator over both sample sets would hold, up to rounding.
    pub fn merge(&mut self, other: &RunningStats) {
        assert_eq!(other.dim(), self.dim(), "statistics dimension");
        if other.count == 0 {
            return;
        }
        if self.count == 0 {
            *self = other.clone();
            return;
        }
        let (na, nb) = (self.count as f64, other.count as f64);
        let n = na + nb;
        for i in 0..self.dim() {
            let d = other.mean[i] - self.mean[i];
            self.mean[i] += d * nb / n;
            self.m2[i] += other.m2[i] + d * d * na * nb / n;
        }
        self.count += other.count;
    }
}

/// Frozen input normaliser (see the module docs): [`OBS_DIM`] dimensions
/// for a memoryless policy, the history layout's input dimension
/// ([`super::history::HistorySpec::input_dim`]) for one with history.
#[derive(Clone, Debug, PartialEq)]
pub struct Normaliser {
    mean: Vec<f64>,
    var: Vec<f64>,
    count: u64,
    std: Vec<f64>,
}

impl Default for Normaliser {
    fn default() -> Self {
        Normaliser::identity()
    }
}

impl Normaliser {
    /// Mean 0, variance 1 over [`OBS_DIM`] inputs: what a fresh
    /// memoryless policy uses.
    pub fn identity() -> Normaliser {
        Normaliser::identity_dim(OBS_DIM)
    }

    /// Mean 0, variance 1 over `dim` inputs.
    pub fn identity_dim(dim: usize) -> Normaliser {
        Normaliser::new(vec![0.0; dim], vec![1.0; dim], 0).expect("valid")
    }

    /// A normaliser from explicit statistics; `count` is the number of
    /// samples they came from (provenance only, 0 for the identity).
    pub fn new(
        mean: impl Into<Vec<f64>>,
        var: impl Into<Vec<f64>>,
        count: u64,
    ) -> Result<Normaliser, NormaliserError> {
        let (mean, var): (Vec<f64>, Vec<f64>) = (mean.into(), var.into());
        if mean.is_empty() || var.len() != mean.len() {
            return Err(NormaliserError::Dimension {
                expected: mean.len().max(1),
                found: var.len(),
            });
        }
        for (field, values) in [("mean", &mean), ("var", &var)] {
            if let Some((dim, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(NormaliserError::NonFinite { field, dim, value });
            }
        }
        if let Some((dim, &value)) = var.iter().enumerate().find(|(_, v)| **v < 0.0) {
            return Err(NormaliserError::NegativeVariance { dim, value });
        }
        let std = var.iter().map(|v| (v + NORM_EPS).sqrt()).collect();
        Ok(Normaliser {
            mean,
            var,
            count,
            std,
        })
    }

    /// Freezes gathered statistics (of any dimension).
    pub fn from_stats(stats: &RunningStats) -> Result<Normaliser, NormaliserError> {
        if stats.count() == 0 {
            return Err(NormaliserError::Empty);
        }
        Normaliser::new(stats.mean().to_vec(), stats.variance(), stats.count())
    }

    /// Number of inputs.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Per-dimension mean.
    pub fn mean(&self) -> &[f64] {
        &self.mean
    }

    /// Per-dimension variance.
    pub fn var(&self) -> &[f64] {
        &self.var
    }

    /// Per-dimension scale `sqrt(var + 1e-8)` that inputs are divided by.
    pub fn std(&self) -> &[f64] {
        &self.std
    }

    /// Number of samples the statistics came from.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// `clip((o − mean) / sqrt(var + 1e-8), −10, 10)`, computed in f64 and
    /// rounded to f32 (the networks' input precision). NaN stays NaN. For
    /// an observation normaliser ([`OBS_DIM`] inputs; panics otherwise).
    #[inline]
    pub fn apply(&self, obs: &Obs) -> [f32; OBS_DIM] {
        assert_eq!(
            self.dim(),
            OBS_DIM,
            "Normaliser::apply on a history normaliser"
        );
        let mut out = [0.0f32; OBS_DIM];
        self.apply_into(obs, &mut out);
        out
    }

    /// [`Normaliser::apply`] for inputs of any dimension: `x` and `out`
    /// have [`Normaliser::dim`] values.
    #[inline]
    pub fn apply_into(&self, x: &[f64], out: &mut [f32]) {
        assert!(
            x.len() == self.dim() && out.len() == self.dim(),
            "normaliser input length"
        );
        for (((o, &v), &m), &s) in out.iter_mut().zip(x).zip(&self.mean).zip(&self.std) {
            *o = ((v - m) / s).clamp(-NORM_CLIP, NORM_CLIP) as f32;
        }
    }

    /// [`Normaliser::apply`] over many observations into `out`
    /// (`obs.len() × OBS_DIM`, row-major) for batched training.
    pub fn apply_rows(&self, obs: &[Obs], out: &mut [f32]) {
        assert_eq!(out.len(), obs.len() * OBS_DIM, "output length");
        for (o, row) in obs.iter().zip(out.chunks_exact_mut(OBS_DIM)) {
            self.apply_into(o, row);
        }
    }

    /// [`Normaliser::apply_into`] over rows of [`Normaliser::dim`] values
    /// (`x` and `out` row-major, the same number of rows).
    pub fn apply_flat(&self, x: &[f64], out: &mut [f32]) {
        let d = self.dim();
        assert_eq!(x.len(), out.len(), "normaliser rows");
        for (xr, or) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
            self.apply_into(xr, or);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn data(seed: u64, n: usize) -> Vec<[f64; OBS_DIM]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                std::array::from_fn(|i| {
                    100.0 + i as f64 + rng.random_range(-1.0..1.0) * (i + 1) as f64
                })
            })
            .collect()
    }

    fn two_pass(xs: &[[f64; OBS_DIM]]) -> ([f64; OBS_DIM], [f64; OBS_DIM]) {
        let n = xs.len() as f64;
        let mean: [f64; OBS_DIM] =
            std::array::from_fn(|i| xs.iter().map(|x| x[i]).sum::<f64>() / n);
        let var =
            std::array::from_fn(|i| xs.iter().map(|x| (x[i] - mean[i]).powi(2)).sum::<f64>() / n);
        (mean, var)
    }

    #[test]
    fn welford_and_chan_merge_match_two_pass() {
        let xs = data(1, 1000);
        let (mean, var) = two_pass(&xs);
        let mut all = RunningStats::new(OBS_DIM);
        xs.iter().for_each(|x| all.push(x));
        // Two "threads" with uneven shares, merged.
        let (mut a, mut b) = (RunningStats::new(OBS_DIM), RunningStats::new(OBS_DIM));
        xs[..137].iter().for_each(|x| a.push(x));
        b.push_rows(&xs[137..].iter().flatten().copied().collect::<Vec<_>>());
        a.merge(&b);
        let mut empty = RunningStats::new(OBS_DIM);
        empty.merge(&a);
        a.merge(&RunningStats::new(OBS_DIM));
        for s in [&all, &a, &empty] {
            assert_eq!(s.count(), 1000);
            let v = s.variance();
            for i in 0..OBS_DIM {
                assert!((s.mean()[i] - mean[i]).abs() < 1e-11, "mean {i}");
                assert!((v[i] - var[i]).abs() < 1e-11 * (1.0 + var[i]), "var {i}");
            }
        }
    }

    #[test]
    fn apply_normalises_and_clips() {
        let xs = data(2, 5000);
        let mut s = RunningStats::new(OBS_DIM);
        xs.iter().for_each(|x| s.push(x));
        let n = Normaliser::from_stats(&s).unwrap();
        assert_eq!(n.count(), 5000);
        let z: Vec<[f32; OBS_DIM]> = xs.iter().map(|x| n.apply(x)).collect();
        let (m, v) = two_pass(&z.iter().map(|r| r.map(|v| v as f64)).collect::<Vec<_>>());
        for i in 0..OBS_DIM {
            assert!(
                m[i].abs() < 1e-6 && (v[i] - 1.0).abs() < 1e-5,
                "dim {i}: {} {}",
                m[i],
                v[i]
            );
        }
        let mut far = xs[0];
        far[3] = 1e9;
        far[4] = -1e9;
        let out = n.apply(&far);
        assert_eq!((out[3], out[4]), (10.0, -10.0));
        let mut rows = vec![0.0f32; 2 * OBS_DIM];
        n.apply_rows(&[xs[0], far], &mut rows);
        assert_eq!(&rows[OBS_DIM..], &out);
    }

    #[test]
    fn identity_is_the_default_and_nearly_exact() {
        let n = Normaliser::default();
        assert_eq!(n, Normaliser::identity());
        let o = [0.5, -0.25, 1.0, -1.0, 0.0, 0.125, 0.75, -0.5];
        let a = n.apply(&o);
        for i in 0..OBS_DIM {
            assert_eq!(a[i], o[i] as f32);
        }
        assert!(n.apply(&[f64::NAN; OBS_DIM])[0].is_nan());
    }

    #[test]
    fn refuses_bad_statistics() {
        let mut var = [1.0; OBS_DIM];
        var[2] = -0.5;
        assert_eq!(
            Normaliser::new([0.0; OBS_DIM], var, 1),
            Err(NormaliserError::NegativeVariance {
                dim: 2,
                value: -0.5
            })
        );
        let mut mean = [0.0; OBS_DIM];
        mean[5] = f64::INFINITY;
        assert!(matches!(
            Normaliser::new(mean, [1.0; OBS_DIM], 1),
            Err(NormaliserError::NonFinite {
                field: "mean",
                dim: 5,
                ..
            })
        ));
        assert!(matches!(
            Normaliser::new([0.0; OBS_DIM], [f64::NAN; OBS_DIM], 1),
            Err(NormaliserError::NonFinite {
                field: "var",
                dim: 0,
                ..
            })
        ));
        assert_eq!(
            Normaliser::from_stats(&RunningStats::new(OBS_DIM)),
            Err(NormaliserError::Empty)
        );
        assert!(matches!(
            Normaliser::new(vec![0.0; 3], vec![1.0; 2], 1),
            Err(NormaliserError::Dimension {
                expected: 3,
                found: 2
            })
        ));
        // Statistics of any dimension freeze (history inputs).
        let mut s3 = RunningStats::new(3);
        s3.push(&[1.0, 2.0, 3.0]);
        s3.push(&[3.0, 2.0, 1.0]);
        let n3 = Normaliser::from_stats(&s3).unwrap();
        assert_eq!(n3.dim(), 3);
        let mut out = [0.0f32; 3];
        n3.apply_into(&[2.0, 2.0, 2.0], &mut out);
        assert_eq!(out, [0.0; 3]);
    }
}
