//! Orthogonal weight initialisation (Saxe et al.), as PyTorch's
//! `nn.init.orthogonal_` does it and as SB3/CleanRL apply it to PPO
//! networks: `√2` for hidden layers, 0.01 for the policy output, 1 for the
//! value output; biases zero.

use nalgebra::DMatrix;
use rand::Rng;
use rand_distr::StandardNormal;

use super::mlp::Mlp;
use super::real::Real;

/// Gains for orthogonal initialisation of an [`Mlp`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InitGains {
    /// Gain of every hidden layer.
    pub hidden: f64,
    /// Gain of the output layer.
    pub output: f64,
}

impl InitGains {
    /// Policy (Gaussian mean) network: `√2` hidden, 0.01 output.
    pub const POLICY: InitGains = InitGains {
        hidden: std::f64::consts::SQRT_2,
        output: 0.01,
    };
    /// Value network: `√2` hidden, 1 output.
    pub const VALUE: InitGains = InitGains {
        hidden: std::f64::consts::SQRT_2,
        output: 1.0,
    };
}

/// A `rows × cols` matrix with orthonormal rows (if `rows ≤ cols`) or
/// columns (otherwise), times `gain`: the Q factor of a standard-normal
/// matrix with the signs fixed so that R has a positive diagonal (which makes
/// the distribution uniform over orthogonal matrices). Row-major output.
pub fn orthogonal<R: Rng + ?Sized>(rows: usize, cols: usize, gain: f64, rng: &mut R) -> Vec<f64> {
    // Factor the tall orientation, transpose back if the matrix is wide.
    let (tall_r, tall_c) = (rows.max(cols), rows.min(cols));
    let g = DMatrix::<f64>::from_fn(tall_r, tall_c, |_, _| rng.sample(StandardNormal));
    let qr = g.qr();
    let (mut q, r) = (qr.q(), qr.r());
    for j in 0..tall_c {
        if r[(j, j)] < 0.0 {
            q.column_mut(j).neg_mut();
        }
    }
    let mut out = vec![0.0; rows * cols];
    for i in 0..rows {
        for j in 0..cols {
            out[i * cols + j] = gain * if rows >= cols { q[(i, j)] } else { q[(j, i)] };
        }
    }
    out
}

impl Mlp {
    /// Orthogonal weights with `gains`, zero biases, drawn from `rng`
    /// (typically a seeded `rand_chacha::ChaCha8Rng`).
    pub fn init_orthogonal<T: Real, R: Rng + ?Sized>(
        &self,
        params: &mut [T],
        gains: InitGains,
        rng: &mut R,
    ) {
        let n = self.layers().len();
        for l in 0..n {
            let v = self.layer_mut(params, l);
            let gain = if l + 1 == n {
                gains.output
            } else {
                gains.hidden
            };
            let w = orthogonal(v.outputs, v.inputs, gain, rng);
            v.w.iter_mut()
                .zip(&w)
                .for_each(|(d, s)| *d = T::from_f64(*s));
            v.b.fill(T::ZERO);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::Activation;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn gram(w: &[f64], rows: usize, cols: usize, of_rows: bool) -> DMatrix<f64> {
        let m = DMatrix::from_row_slice(rows, cols, w);
        if of_rows {
            &m * m.transpose()
        } else {
            m.transpose() * &m
        }
    }

    #[test]
    fn orthonormal_rows_or_columns_with_gain() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for &(r, c) in &[(64, 8), (8, 64), (64, 64), (2, 64), (1, 64), (5, 5)] {
            let gain = 1.7;
            let w = orthogonal(r, c, gain, &mut rng);
            let g = gram(&w, r, c, r <= c) / (gain * gain);
            let id = DMatrix::<f64>::identity(g.nrows(), g.ncols());
            assert!((g - id).amax() < 1e-12, "{r}x{c}");
        }
    }

    #[test]
    fn seeded_and_reproducible_with_zero_biases() {
        let mlp = Mlp::new(&[8, 64, 64, 2], Activation::Tanh).unwrap();
        let mut a = vec![1.0f32; mlp.n_params()];
        let mut b = vec![2.0f32; mlp.n_params()];
        mlp.init_orthogonal(&mut a, InitGains::POLICY, &mut ChaCha8Rng::seed_from_u64(5));
        mlp.init_orthogonal(&mut b, InitGains::POLICY, &mut ChaCha8Rng::seed_from_u64(5));
        assert_eq!(a, b);
        let mut c = vec![0.0f32; mlp.n_params()];
        mlp.init_orthogonal(&mut c, InitGains::POLICY, &mut ChaCha8Rng::seed_from_u64(6));
        assert_ne!(a, c);
        for l in 0..3 {
            assert!(mlp.layer(&a, l).b.iter().all(|&v| v == 0.0));
        }
        // Output rows have norm = gain 0.01; hidden 64×64 rows have norm √2.
        let out = mlp.layer(&a, 2);
        let n0: f32 = out.w[..64].iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((n0 - 0.01).abs() < 1e-6);
        let hid = mlp.layer(&a, 1);
        let n1: f32 = hid.w[..64].iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((n1 - std::f32::consts::SQRT_2).abs() < 1e-5);
    }
}
