//! The `f32` tanh every network path uses: a rational approximation that
//! is several times cheaper than `f32::tanh` and vectorises.
//!
//! `tanh(x) ≈ x·P(x²) / Q(x²)` on `|x| ≤ 9` with `P`, `Q` of degree 4 in
//! `x²` and `P(0) = Q(0) = 1` (so the slope at 0 is exactly 1), fitted for
//! minimal maximum absolute error by iteratively reweighted least squares
//! (Lawson) in f64 for this crate. Inputs are clamped to ±9 first (where
//! `1 − tanh(9) ≈ 3·10⁻⁸`, below half an f32 ulp of 1) and the result to
//! [-1, 1], so `1 − h²` (the derivative the backward pass uses) is never
//! negative. NaN propagates.
//!
//! Maximum absolute error against the exact tanh, over all `x`: the fit
//! itself (exact arithmetic) is 2.1·10⁻⁸; evaluated in f32 (with FMA, as
//! the SIMD kernels do, or without) the rounding of the two degree-4
//! Horner chains dominates and the measured maximum is 3.3·10⁻⁷ (about
//! 5.5 ulp of 1, near |x| ≈ 7–9 where tanh is within 10⁻⁶ of 1); the tested
//! bound is [`TANH_MAX_ABS_ERR`]. Below |x| = 1 the relative error stays
//! under 3·10⁻⁷ (about 2 ulp).
//! Rounding noise makes the function monotone only up to that error. Training and inference both call this function (the
//! scalar form here or the lane-wise identical SIMD form in the kernels), so
//! a policy never sees a different activation in flight than in training.
//! The `f64` networks use the exact `tanh` (gradient checks only).

/// Inputs beyond ±`TANH_CLAMP` evaluate as ±`TANH_CLAMP`.
pub const TANH_CLAMP: f32 = 9.0;

/// Tested upper bound of `|tanh_f32(x) − tanh(x)|` for every f32 `x`.
pub const TANH_MAX_ABS_ERR: f64 = 4.0e-7;

/// Numerator coefficients, `P(z) = 1 + p1 z + p2 z² + p3 z³ + p4 z⁴`.
pub(crate) const P: [f32; 5] = [
    1.0,
    0.133_802_25,
    0.003_494_645_2,
    2.059_405_3e-5,
    1.333_489_3e-8,
];
/// Denominator coefficients, `Q(z) = 1 + q1 z + q2 z² + q3 z³ + q4 z⁴`.
pub(crate) const Q: [f32; 5] = [
    1.0,
    0.467_135_43,
    0.025_873_37,
    3.284_112_5e-4,
    7.768_238e-7,
];

/// `a·b + c`, fused where the target has FMA in its baseline (so the
/// portable path is fast there) and unfused otherwise (a software `fmaf`
/// would be slower than the whole approximation).
#[inline(always)]
pub(crate) fn madd(a: f32, b: f32, c: f32) -> f32 {
    #[cfg(any(target_feature = "fma", target_arch = "aarch64"))]
    {
        a.mul_add(b, c)
    }
    #[cfg(not(any(target_feature = "fma", target_arch = "aarch64")))]
    {
        a * b + c
    }
}

/// The fast tanh (see the module docs for the error bound).
#[inline(always)]
pub fn tanh_f32(x: f32) -> f32 {
    let x = x.clamp(-TANH_CLAMP, TANH_CLAMP);
    let z = x * x;
    let p = madd(madd(madd(madd(P[4], z, P[3]), z, P[2]), z, P[1]), z, P[0]);
    let q = madd(madd(madd(madd(Q[4], z, Q[3]), z, Q[2]), z, Q[1]), z, Q[0]);
    ((x * p) / q).clamp(-1.0, 1.0)
}

/// The same function with every multiply-add fused; this is what the AVX2
/// and AVX-512 kernels compute lane by lane (used by the tests to check them
/// bit for bit).
#[cfg(test)]
pub(crate) fn tanh_f32_fused(x: f32) -> f32 {
    let x = x.clamp(-TANH_CLAMP, TANH_CLAMP);
    let z = x * x;
    let f = |a: f32, b: f32, c: f32| a.mul_add(b, c);
    let p = f(f(f(f(P[4], z, P[3]), z, P[2]), z, P[1]), z, P[0]);
    let q = f(f(f(f(Q[4], z, Q[3]), z, Q[2]), z, Q[1]), z, Q[0]);
    ((x * p) / q).clamp(-1.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every 97th f32 in [0, 10] plus a dense grid near 0 and near the clamp.
    fn samples() -> impl Iterator<Item = f32> {
        let stride = (0u32..=10.0f32.to_bits()).step_by(97).map(f32::from_bits);
        let grid = (0..200_000).map(|i| i as f32 * 5.0e-5);
        stride
            .chain(grid)
            .chain([9.0, 9.5, 20.0, 1e30, f32::INFINITY])
    }

    #[test]
    fn max_error_within_documented_bound() {
        let mut worst = (0.0f64, 0.0f32);
        let mut worst_fused = 0.0f64;
        for x in samples() {
            for x in [x, -x] {
                let exact = (x as f64).tanh();
                let e = (tanh_f32(x) as f64 - exact).abs();
                if e > worst.0 {
                    worst = (e, x);
                }
                worst_fused = worst_fused.max((tanh_f32_fused(x) as f64 - exact).abs());
            }
        }
        assert!(
            worst.0 <= TANH_MAX_ABS_ERR,
            "max error {:e} at {}",
            worst.0,
            worst.1
        );
        assert!(
            worst_fused <= TANH_MAX_ABS_ERR,
            "fused max error {worst_fused:e}"
        );
        // The bound is not vacuous: the approximation is not exact.
        assert!(worst.0 > 1e-9);
        // Small arguments: relative accuracy (no cancellation near 0).
        for x in (1..100_000).map(|i| i as f32 * 1e-5) {
            let t = (x as f64).tanh();
            assert!((tanh_f32(x) as f64 - t).abs() < 3e-7 * t, "at {x}");
        }
    }

    #[test]
    fn odd_bounded_monotone_and_nan_propagating() {
        let mut prev = -1.0f32;
        for x in (0..=40_000).map(|i| -10.0 + i as f32 * 5.0e-4) {
            let y = tanh_f32(x);
            assert_eq!(y, -tanh_f32(-x));
            assert!((-1.0..=1.0).contains(&y));
            assert!(
                y as f64 >= prev as f64 - TANH_MAX_ABS_ERR,
                "not monotone at {x}"
            );
            prev = y;
        }
        assert_eq!(tanh_f32(0.0), 0.0);
        assert_eq!(tanh_f32(f32::INFINITY), tanh_f32(TANH_CLAMP));
        assert!(tanh_f32(f32::NAN).is_nan());
        // Slope 1 at the origin: relative error tiny for small inputs.
        let x = 1e-4f32;
        assert!(((tanh_f32(x) as f64) / (x as f64).tanh() - 1.0).abs() < 1e-6);
    }
}
