//! Small statistics for the figures: mean with a 95 % confidence interval
//! over seeds (Student's t), Welch's t-test between two sets of seeds,
//! curves resampled onto a common grid, moving averages, and PCA by SVD.

use nalgebra::DMatrix;

/// Two-sided 97.5 % quantiles of Student's t for 1..=30 degrees of freedom.
const T975: [f64; 30] = [
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
    2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
    2.052, 2.048, 2.045, 2.042,
];

/// The 95 % Wilson score interval `(lo, hi)` of a proportion with `k`
/// successes in `n` trials (`(NaN, NaN)` for `n = 0`).
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let (z, n, p) = (1.959_963_984_540_054, n as f64, k as f64 / n as f64);
    let d = 1.0 + z * z / n;
    let c = (p + z * z / (2.0 * n)) / d;
    let h = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / d;
    ((c - h).max(0.0), (c + h).min(1.0))
}

/// Mean and 95 % confidence interval `(mean, lo, hi)` of the finite values
/// (`lo = hi = mean` for one value; NaN for none).
pub fn mean_ci(v: &[f64]) -> (f64, f64, f64) {
    let x: Vec<f64> = v.iter().copied().filter(|v| v.is_finite()).collect();
    let n = x.len();
    if n == 0 {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    let m = x.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return (m, m, m);
    }
    let var = x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (n - 1) as f64;
    let t = T975.get(n - 2).copied().unwrap_or(1.96);
    let h = t * (var / n as f64).sqrt();
    (m, m - h, m + h)
}

/// Welch's unequal-variance t-test of two samples.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Welch {
    /// Mean of the first sample minus mean of the second.
    pub diff: f64,
    /// The t statistic (NaN when both samples are constant and equal).
    pub t: f64,
    /// Welch–Satterthwaite degrees of freedom.
    pub df: f64,
    /// Two-sided p-value.
    pub p: f64,
}

/// Welch's t-test of the finite values of `a` against those of `b`
/// (two-sided). Two constant samples: p = 1 if their means are equal,
/// else 0 (any difference is then exact). Fewer than two values on a side:
/// all NaN.
pub fn welch(a: &[f64], b: &[f64]) -> Welch {
    let fin = |v: &[f64]| -> Vec<f64> { v.iter().copied().filter(|x| x.is_finite()).collect() };
    let (a, b) = (fin(a), fin(b));
    let nan = Welch {
        diff: f64::NAN,
        t: f64::NAN,
        df: f64::NAN,
        p: f64::NAN,
    };
    if a.len() < 2 || b.len() < 2 {
        return nan;
    }
    let mv = |x: &[f64]| {
        let m = x.iter().sum::<f64>() / x.len() as f64;
        let v = x.iter().map(|y| (y - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64;
        (m, v / x.len() as f64)
    };
    let ((ma, sa), (mb, sb)) = (mv(&a), mv(&b));
    let diff = ma - mb;
    let se2 = sa + sb;
    if se2 == 0.0 {
        return Welch {
            diff,
            t: if diff == 0.0 {
                f64::NAN
            } else {
                diff.signum() * f64::INFINITY
            },
            df: f64::NAN,
            p: if diff == 0.0 { 1.0 } else { 0.0 },
        };
    }
    let t = diff / se2.sqrt();
    let df = se2 * se2 / (sa * sa / (a.len() - 1) as f64 + sb * sb / (b.len() - 1) as f64);
    // P(|T| > |t|) = I_{df/(df+t²)}(df/2, 1/2).
    let p = reg_inc_beta(df / 2.0, 0.5, df / (df + t * t));
    Welch { diff, t, df, p }
}

/// The regularised incomplete beta function I_x(a, b), by its continued
/// fraction (modified Lentz), using the symmetry I_x(a,b) = 1 − I_{1−x}(b,a)
/// where the fraction converges slowly.
fn reg_inc_beta(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    if x > (a + 1.0) / (a + b + 2.0) {
        return 1.0 - reg_inc_beta(b, a, 1.0 - x);
    }
    let ln_front = ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln();
    let tiny = 1e-300;
    let (mut c, mut d) = (1.0, 1.0 - (a + b) * x / (a + 1.0));
    if d.abs() < tiny {
        d = tiny;
    }
    d = 1.0 / d;
    let mut f = d;
    for m in 1..500 {
        let m = m as f64;
        // Even and odd terms of the fraction.
        for num in [
            m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0)),
        ] {
            d = 1.0 + num * d;
            if d.abs() < tiny {
                d = tiny;
            }
            c = 1.0 + num / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            f *= c * d;
        }
        if (c * d - 1.0).abs() < 1e-15 {
            break;
        }
    }
    ln_front.exp() * f / a
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, 9 terms; relative error ≈ 1e-15).
fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection.
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut s = C[0];
    for (i, c) in C.iter().enumerate().skip(1) {
        s += c / (x + i as f64);
    }
    let t = x + 7.5;
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + s.ln()
}

/// Linear interpolation of `(x, y)` points (x increasing, finite y only) at
/// `x`; NaN outside their range.
pub fn interpolate(points: &[(f64, f64)], x: f64) -> f64 {
    let p: Vec<&(f64, f64)> = points.iter().filter(|p| p.1.is_finite()).collect();
    if p.is_empty() || x < p[0].0 || x > p[p.len() - 1].0 {
        return f64::NAN;
    }
    for w in p.windows(2) {
        let (a, b) = (w[0], w[1]);
        if x >= a.0 && x <= b.0 {
            if b.0 == a.0 {
                return b.1;
            }
            let t = (x - a.0) / (b.0 - a.0);
            return a.1 + t * (b.1 - a.1);
        }
    }
    p[p.len() - 1].1
}

/// Mean and CI over runs of each run's curve interpolated at every `grid` x.
pub fn band(runs: &[Vec<(f64, f64)>], grid: &[f64]) -> Vec<(f64, f64, f64, f64)> {
    grid.iter()
        .map(|&x| {
            let ys: Vec<f64> = runs.iter().map(|r| interpolate(r, x)).collect();
            let (m, lo, hi) = mean_ci(&ys);
            (x, m, lo, hi)
        })
        .collect()
}

/// `n + 1` evenly spaced values from `lo` to `hi`.
pub fn linspace(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let n = n.max(1);
    (0..=n)
        .map(|i| lo + (hi - lo) * i as f64 / n as f64)
        .collect()
}

/// Trailing moving average over `window` values (fewer at the start).
pub fn moving_average(v: &[f64], window: usize) -> Vec<f64> {
    let w = window.max(1);
    (0..v.len())
        .map(|i| {
            let s = &v[i.saturating_sub(w - 1)..=i];
            s.iter().sum::<f64>() / s.len() as f64
        })
        .collect()
}

/// PCA of `rows` (`n × d`): the mean, the top-`k` principal axes (unit
/// vectors, by SVD of the centred data) and each axis' variance fraction.
pub fn pca(rows: &[Vec<f64>], k: usize) -> (Vec<f64>, Vec<Vec<f64>>, Vec<f64>) {
    let n = rows.len();
    let d = rows.first().map_or(0, Vec::len);
    let mut mean = vec![0.0; d];
    for r in rows {
        for (m, v) in mean.iter_mut().zip(r) {
            *m += v / n as f64;
        }
    }
    let x = DMatrix::from_fn(n, d, |i, j| rows[i][j] - mean[j]);
    let svd = x.svd(false, true);
    let vt = svd.v_t.expect("asked for V");
    let mut idx: Vec<usize> = (0..svd.singular_values.len()).collect();
    idx.sort_by(|&a, &b| svd.singular_values[b].total_cmp(&svd.singular_values[a]));
    let total: f64 = svd.singular_values.iter().map(|s| s * s).sum();
    let axes = idx
        .iter()
        .take(k)
        .map(|&i| vt.row(i).iter().copied().collect())
        .collect();
    let frac = idx
        .iter()
        .take(k)
        .map(|&i| svd.singular_values[i].powi(2) / total.max(1e-300))
        .collect();
    (mean, axes, frac)
}

/// Projection of `row` on `axes` after removing `mean`.
pub fn project(row: &[f64], mean: &[f64], axes: &[Vec<f64>]) -> Vec<f64> {
    axes.iter()
        .map(|a| {
            a.iter()
                .zip(row.iter().zip(mean))
                .map(|(a, (x, m))| a * (x - m))
                .sum()
        })
        .collect()
}

/// How consistent arrow directions are locally: the plane is cut into a
/// `cells × cells` grid over the points' range, and in every cell with at
/// least 3 arrows the mean resultant length of their unit directions is
/// taken (1 = all parallel, ≈ 0 = scattered); the result is the
/// arrow-weighted mean over cells.
pub fn arrow_coherence(points: &[(f64, f64)], arrows: &[(f64, f64)], cells: usize) -> f64 {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in points {
        x0 = x0.min(p.0);
        x1 = x1.max(p.0);
        y0 = y0.min(p.1);
        y1 = y1.max(p.1);
    }
    let c = cells.max(1);
    let mut sums = vec![(0.0f64, 0.0f64, 0usize); c * c];
    for (p, a) in points.iter().zip(arrows) {
        let len = (a.0 * a.0 + a.1 * a.1).sqrt();
        if len < 1e-9 {
            continue;
        }
        let cx = (((p.0 - x0) / (x1 - x0).max(1e-12)) * c as f64).min(c as f64 - 1.0) as usize;
        let cy = (((p.1 - y0) / (y1 - y0).max(1e-12)) * c as f64).min(c as f64 - 1.0) as usize;
        let s = &mut sums[cy * c + cx];
        s.0 += a.0 / len;
        s.1 += a.1 / len;
        s.2 += 1;
    }
    let (mut acc, mut n) = (0.0, 0usize);
    for (sx, sy, k) in sums {
        if k >= 3 {
            acc += (sx * sx + sy * sy).sqrt();
            n += k;
        }
    }
    if n == 0 {
        f64::NAN
    } else {
        acc / n as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn welch_matches_known_values() {
        // Two-sided p of t with df degrees of freedom, from tables:
        // t = 2.228 at 10 df is the 97.5 % quantile (p = 0.05).
        let p = reg_inc_beta(5.0, 0.5, 10.0 / (10.0 + 2.228 * 2.228));
        assert!((p - 0.05).abs() < 2e-4, "{p}");
        // 1.96 at very many df: p ≈ 0.05.
        let p = reg_inc_beta(5e5, 0.5, 1e6 / (1e6 + 1.96 * 1.96));
        assert!((p - 0.05).abs() < 1e-3, "{p}");
        // Two samples: by hand t = -3.6742, df = 4; p = 0.02131 from a
        // numerical integration of the t density (4 df) beyond |t|.
        let w = welch(&[1.0, 2.0, 3.0], &[4.0, 5.0, 6.0]);
        assert!((w.t + 3.6742).abs() < 1e-3, "{w:?}");
        assert!((w.df - 4.0).abs() < 1e-9, "{w:?}");
        assert!((w.p - 0.02131).abs() < 1e-4, "{w:?}");
        let same = welch(&[2.0, 2.0], &[2.0, 2.0]);
        assert_eq!(same.p, 1.0);
        assert_eq!(welch(&[1.0, 1.0], &[2.0, 2.0]).p, 0.0);
        assert!(welch(&[1.0], &[2.0, 3.0]).p.is_nan());
        assert!((ln_gamma(5.0) - 24f64.ln()).abs() < 1e-12);
    }

    #[test]
    fn confidence_interval_of_known_samples() {
        let (m, lo, hi) = mean_ci(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(m, 3.0);
        // s = √2.5, t(4) = 2.776: half-width 2.776·√(2.5/5).
        assert!((hi - m - 2.776 * 0.5f64.sqrt()).abs() < 1e-9 && (m - lo - (hi - m)).abs() < 1e-12);
        assert_eq!(mean_ci(&[7.0, f64::NAN]), (7.0, 7.0, 7.0));
        assert!(mean_ci(&[]).0.is_nan());
    }

    #[test]
    fn interpolation_band_and_moving_average() {
        let r = vec![(0.0, 0.0), (10.0, 10.0), (20.0, f64::NAN), (30.0, 30.0)];
        assert_eq!(interpolate(&r, 5.0), 5.0);
        assert_eq!(interpolate(&r, 20.0), 20.0);
        assert!(interpolate(&r, 31.0).is_nan());
        let b = band(&[r.clone(), vec![(0.0, 2.0), (30.0, 32.0)]], &[0.0, 15.0]);
        assert_eq!(b[0].1, 1.0);
        assert_eq!(b[1].1, 16.0);
        assert_eq!(linspace(0.0, 1.0, 4), vec![0.0, 0.25, 0.5, 0.75, 1.0]);
        assert_eq!(
            moving_average(&[1.0, 3.0, 5.0, 7.0], 2),
            vec![1.0, 2.0, 4.0, 6.0]
        );
    }

    #[test]
    fn pca_finds_the_dominant_direction() {
        // Points along (1, 2, 0) with a little spread along z.
        let rows: Vec<Vec<f64>> = (0..50)
            .map(|i| {
                let t = i as f64 - 25.0;
                vec![t, 2.0 * t, 0.1 * ((i * 7) % 5) as f64]
            })
            .collect();
        let (mean, axes, frac) = pca(&rows, 2);
        assert!((mean[1] - 2.0 * mean[0]).abs() < 1e-9);
        let a = &axes[0];
        let cos = (a[0] + 2.0 * a[1]).abs() / 5f64.sqrt();
        assert!(cos > 0.9999, "{a:?}");
        assert!(frac[0] > 0.99 && frac[0] + frac[1] <= 1.0 + 1e-12);
        let p = project(&rows[0], &mean, &axes);
        assert!((p[0].abs() - 24.5 * 5f64.sqrt()).abs() < 0.05, "{p:?}");
    }

    #[test]
    fn coherence_separates_parallel_from_scattered_arrows() {
        let pts: Vec<(f64, f64)> = (0..400)
            .map(|i| ((i % 20) as f64, (i / 20) as f64))
            .collect();
        let parallel = vec![(1.0, 0.5); 400];
        let scattered: Vec<(f64, f64)> = (0..400)
            .map(|i| {
                let a = i as f64 * 2.399;
                (a.cos(), a.sin())
            })
            .collect();
        let c1 = arrow_coherence(&pts, &parallel, 4);
        let c2 = arrow_coherence(&pts, &scattered, 4);
        assert!((c1 - 1.0).abs() < 1e-9 && c2 < 0.3, "{c1} {c2}");
    }
}
