//! Value-function losses for PPO's critic, with their gradients.
//!
//! * [`value_loss`]: SB3's `F.mse_loss(returns, values)` = `mean((v − R)²)`
//!   (SB3's default, `clip_range_vf = None`).
//! * [`clipped_value_loss`]: the clipped form (CleanRL `clip_vloss`, SB3
//!   with `clip_range_vf`): `mean(max((v − R)², (v_old + clip(v − v_old, −c, c) − R)²))`.
//!
//! Both return the loss and overwrite `d_values` with ∂loss/∂v; the caller
//! scales by its value coefficient (SB3 `vf_coef` 0.5).

use super::real::Real;

/// `mean((v − R)²)`; writes `∂/∂v = 2 (v − R) / n` into `d_values`.
pub fn value_loss<T: Real>(values: &[T], returns: &[T], d_values: &mut [T]) -> T {
    assert!(values.len() == returns.len() && d_values.len() == values.len());
    if values.is_empty() {
        return T::ZERO;
    }
    let inv_n = T::ONE / T::from_f64(values.len() as f64);
    let mut loss = T::ZERO;
    for ((d, &v), &r) in d_values.iter_mut().zip(values).zip(returns) {
        let e = v - r;
        loss += e * e;
        *d = T::from_f64(2.0) * e * inv_n;
    }
    loss * inv_n
}

/// The clipped value loss around `old_values` with clip range `clip`;
/// writes ∂/∂v into `d_values` (the gradient of whichever branch is larger;
/// zero through the clipped branch when the clip is active).
pub fn clipped_value_loss<T: Real>(
    values: &[T],
    old_values: &[T],
    returns: &[T],
    clip: T,
    d_values: &mut [T],
) -> T {
    assert!(
        values.len() == returns.len()
            && values.len() == old_values.len()
            && d_values.len() == values.len()
    );
    if values.is_empty() {
        return T::ZERO;
    }
    let inv_n = T::ONE / T::from_f64(values.len() as f64);
    let two = T::from_f64(2.0);
    let mut loss = T::ZERO;
    for (((d, &v), &vo), &r) in d_values.iter_mut().zip(values).zip(old_values).zip(returns) {
        let delta = v - vo;
        let (clipped, inside) = if delta > clip {
            (vo + clip, false)
        } else if delta < -clip {
            (vo - clip, false)
        } else {
            (v, true)
        };
        let (e1, e2) = (v - r, clipped - r);
        if e1 * e1 >= e2 * e2 {
            loss += e1 * e1;
            *d = two * e1 * inv_n;
        } else {
            loss += e2 * e2;
            *d = if inside { two * e2 * inv_n } else { T::ZERO };
        }
    }
    loss * inv_n
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fd_check(loss: impl Fn(&[f64]) -> f64, v: &[f64], d: &[f64]) {
        let h = 1e-6;
        for i in 0..v.len() {
            let (mut p, mut m) = (v.to_vec(), v.to_vec());
            p[i] += h;
            m[i] -= h;
            let fd = (loss(&p) - loss(&m)) / (2.0 * h);
            assert!(
                (d[i] - fd).abs() < 1e-7,
                "component {i}: analytic {} vs fd {fd}",
                d[i]
            );
        }
    }

    #[test]
    fn mse_value_and_gradient() {
        let v = [0.5, -1.0, 2.0, 0.0];
        let r = [1.0, -1.5, 0.5, 0.25];
        let mut d = [0.0; 4];
        let l = value_loss(&v, &r, &mut d);
        let want: f64 = (0.25 + 0.25 + 2.25 + 0.0625) / 4.0;
        assert!((l - want).abs() < 1e-15);
        fd_check(|x| value_loss(x, &r, &mut [0.0; 4]), &v, &d);
    }

    #[test]
    fn clipped_value_and_gradient_on_every_branch() {
        // Away from the kinks: sample 0 the clipped branch wins with the
        // clip active (zero gradient), 1 and 3 the unclipped one, 2 lies
        // inside the clip range.
        let old = [0.0, 0.0, 0.0, 1.0];
        let v = [0.5, 0.5, 0.05, 1.3];
        let r = [2.0, -1.0, 1.0, 0.0];
        let mut d = [0.0; 4];
        let c = 0.2;
        let l = clipped_value_loss(&v, &old, &r, c, &mut d);
        let want = ((0.2f64 - 2.0).powi(2)
            + (0.5f64 + 1.0).powi(2)
            + (0.05f64 - 1.0).powi(2)
            + 1.3f64.powi(2))
            / 4.0;
        assert!((l - want).abs() < 1e-12, "{l} vs {want}");
        assert_eq!(d[0], 0.0);
        assert!(d[1] != 0.0 && d[2] != 0.0 && d[3] != 0.0);
        fd_check(
            |x| clipped_value_loss(x, &old, &r, c, &mut [0.0; 4]),
            &v,
            &d,
        );
    }
}
