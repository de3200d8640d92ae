//! Single-sample `f32` inference for the flight path: one observation in,
//! one output out, no allocation, weights repacked once for the CPU.
//!
//! Layers with at least 8 outputs are stored transposed (`inputs × outputs`,
//! padded) and evaluated as broadcast-FMA over output lanes, 8 independent
//! accumulator vectors per 64 outputs; narrower layers (the 2 action means)
//! are evaluated as dot products. AVX2 + FMA is used on every CPU that has
//! it: a 512-bit variant (4 zmm accumulators × 2 input halves) measured no
//! faster at this size (≈ 170 ns either way), so there is none. Hidden activations use the same fast tanh
//! as training (lane-wise identical to the batched kernels); the result
//! agrees with [`Mlp::forward_batch`] to f32 rounding (the sums run in a
//! different order, so not bit for bit).

use super::kernels::Backend;
use super::mlp::{Activation, Mlp};

#[derive(Clone, Debug)]
struct Packed {
    inputs: usize,
    outputs: usize,
    /// `outputs` rounded up to 8.
    out_pad: usize,
    /// `inputs` rounded up to 8.
    in_pad: usize,
    /// Wide: `inputs × out_pad` (Wᵀ); narrow: `outputs × in_pad` (W).
    w: Vec<f32>,
    /// `out_pad`, zero padded.
    b: Vec<f32>,
    wide: bool,
    hidden: bool,
}

/// A network packed for single-sample evaluation.
#[derive(Clone, Debug)]
pub struct InferenceMlp {
    backend: Backend,
    activation: Activation,
    layers: Vec<Packed>,
    bufs: [Vec<f32>; 2],
}

impl InferenceMlp {
    /// Packs `params` (laid out as `mlp` describes) for the fastest backend.
    pub fn new(mlp: &Mlp, params: &[f32]) -> InferenceMlp {
        InferenceMlp::with_backend(mlp, params, Backend::best())
    }

    /// Packs `params` for `backend` (portable if this CPU lacks it).
    pub fn with_backend(mlp: &Mlp, params: &[f32], backend: Backend) -> InferenceMlp {
        let n = mlp.layers().len();
        let mut width = mlp.inputs().div_ceil(8) * 8;
        let layers = (0..n)
            .map(|l| {
                let v = mlp.layer(params, l);
                let (inputs, outputs) = (v.inputs, v.outputs);
                let (in_pad, out_pad) = (inputs.div_ceil(8) * 8, outputs.div_ceil(8) * 8);
                width = width.max(out_pad);
                let wide = outputs >= 8;
                let mut w;
                if wide {
                    w = vec![0.0; inputs * out_pad];
                    for o in 0..outputs {
                        for i in 0..inputs {
                            w[i * out_pad + o] = v.w[o * inputs + i];
                        }
                    }
                } else {
                    w = vec![0.0; outputs * in_pad];
                    for o in 0..outputs {
                        w[o * in_pad..o * in_pad + inputs]
                            .copy_from_slice(&v.w[o * inputs..(o + 1) * inputs]);
                    }
                }
                let mut b = vec![0.0; out_pad];
                b[..outputs].copy_from_slice(v.b);
                Packed {
                    inputs,
                    outputs,
                    out_pad,
                    in_pad,
                    w,
                    b,
                    wide,
                    hidden: l + 1 < n,
                }
            })
            .collect();
        InferenceMlp {
            backend: backend.checked(),
            activation: mlp.activation(),
            layers,
            bufs: [vec![0.0; width], vec![0.0; width]],
        }
    }

    /// Input width.
    pub fn inputs(&self) -> usize {
        self.layers[0].inputs
    }

    /// Output width.
    pub fn outputs(&self) -> usize {
        self.layers.last().expect("layers").outputs
    }

    /// The kernel family in use.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// Evaluates the network on `x` (`inputs`) into `y` (`outputs`).
    /// Panics on wrong lengths.
    pub fn forward(&mut self, x: &[f32], y: &mut [f32]) {
        assert_eq!(x.len(), self.inputs(), "input length");
        assert_eq!(y.len(), self.outputs(), "output length");
        let [b0, b1] = &mut self.bufs;
        b0[..x.len()].copy_from_slice(x);
        b0[x.len()..].fill(0.0);
        let (mut src, mut dst) = (b0, b1);
        for layer in &self.layers {
            match self.backend {
                #[cfg(target_arch = "x86_64")]
                Backend::Avx2Fma | Backend::Avx512 => {
                    // SAFETY: both SIMD backends were checked available and
                    // require AVX2 + FMA; buffers hold `in_pad` / `out_pad`.
                    unsafe { avx2::layer(layer, self.activation, src, dst) }
                }
                _ => portable_layer(layer, self.activation, src, dst),
            }
            std::mem::swap(&mut src, &mut dst);
        }
        y.copy_from_slice(&src[..y.len()]);
    }
}

fn portable_layer(l: &Packed, act: Activation, x: &[f32], y: &mut [f32]) {
    let y = &mut y[..l.out_pad];
    if l.wide {
        y.copy_from_slice(&l.b);
        for (k, &xk) in x[..l.inputs].iter().enumerate() {
            let row = &l.w[k * l.out_pad..(k + 1) * l.out_pad];
            y.iter_mut().zip(row).for_each(|(a, w)| *a += xk * w);
        }
    } else {
        y.fill(0.0);
        for (o, yo) in y.iter_mut().enumerate().take(l.outputs) {
            let row = &l.w[o * l.in_pad..(o + 1) * l.in_pad];
            let mut acc = [0.0f32; 8];
            for (xc, wc) in x[..l.in_pad].chunks_exact(8).zip(row.chunks_exact(8)) {
                for j in 0..8 {
                    acc[j] += xc[j] * wc[j];
                }
            }
            *yo = l.b[o] + acc.iter().sum::<f32>();
        }
    }
    if l.hidden {
        y.iter_mut().for_each(|v| *v = act.apply(*v));
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{Activation, Packed};
    use crate::nn::kernels::tanh8_avx2 as tanh8;

    #[inline(always)]
    unsafe fn activate(v: __m256, hidden: bool, act: Activation) -> __m256 {
        match (hidden, act) {
            (false, _) => v,
            (true, Activation::Tanh) => tanh8(v),
            (true, Activation::Relu) => _mm256_max_ps(v, _mm256_setzero_ps()),
        }
    }

    /// `V` vectors (8·V outputs) of a wide layer, `V` independent FMA chains.
    #[inline(always)]
    unsafe fn wide<const V: usize>(
        l: &Packed,
        col: usize,
        act: Activation,
        x: *const f32,
        y: *mut f32,
    ) {
        let mut acc = [_mm256_setzero_ps(); V];
        for (v, a) in acc.iter_mut().enumerate() {
            *a = _mm256_loadu_ps(l.b.as_ptr().add(col + 8 * v));
        }
        let mut w = l.w.as_ptr().add(col);
        for k in 0..l.inputs {
            let xb = _mm256_broadcast_ss(&*x.add(k));
            for (v, a) in acc.iter_mut().enumerate() {
                *a = _mm256_fmadd_ps(xb, _mm256_loadu_ps(w.add(8 * v)), *a);
            }
            w = w.add(l.out_pad);
        }
        for (v, a) in acc.iter().enumerate() {
            _mm256_storeu_ps(y.add(col + 8 * v), activate(*a, l.hidden, act));
        }
    }

    #[inline(always)]
    unsafe fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_movehdup_ps(s));
        _mm_cvtss_f32(s)
    }

    /// One layer; `x` holds `in_pad` values (zero padded), `y` gets `out_pad`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn layer(l: &Packed, act: Activation, x: &[f32], y: &mut [f32]) {
        assert!(x.len() >= l.in_pad && y.len() >= l.out_pad);
        let (xp, yp) = (x.as_ptr(), y.as_mut_ptr());
        if l.wide {
            let mut col = 0;
            while col < l.out_pad {
                match ((l.out_pad - col) / 8).min(8) {
                    8 => wide::<8>(l, col, act, xp, yp),
                    7 => wide::<7>(l, col, act, xp, yp),
                    6 => wide::<6>(l, col, act, xp, yp),
                    5 => wide::<5>(l, col, act, xp, yp),
                    4 => wide::<4>(l, col, act, xp, yp),
                    3 => wide::<3>(l, col, act, xp, yp),
                    2 => wide::<2>(l, col, act, xp, yp),
                    _ => wide::<1>(l, col, act, xp, yp),
                }
                col += 64;
            }
        } else {
            let mut out = [0.0f32; 8];
            for (o, slot) in out.iter_mut().enumerate().take(l.outputs) {
                let w = l.w.as_ptr().add(o * l.in_pad);
                let mut acc = [_mm256_setzero_ps(); 4];
                for c in 0..l.in_pad / 8 {
                    let p = _mm256_mul_ps(
                        _mm256_loadu_ps(xp.add(8 * c)),
                        _mm256_loadu_ps(w.add(8 * c)),
                    );
                    acc[c % 4] = _mm256_add_ps(acc[c % 4], p);
                }
                let s = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
                *slot = l.b[o] + hsum(s);
            }
            let v = activate(_mm256_loadu_ps(out.as_ptr()), l.hidden, act);
            _mm256_storeu_ps(yp, v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{InitGains, MlpWorkspace};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn matches_batched_forward_for_every_backend() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        for act in [Activation::Tanh, Activation::Relu] {
            for sizes in [
                &[8usize, 64, 64, 2][..],
                &[10, 64, 64, 1],
                &[3, 5, 7, 2],
                &[8, 100, 9, 3],
                &[8, 2],
            ] {
                let mlp = Mlp::new(sizes, act).unwrap();
                let mut p = vec![0.0f32; mlp.n_params()];
                mlp.init_orthogonal(&mut p, InitGains::VALUE, &mut rng);
                // Non-zero biases too.
                for l in 0..mlp.layers().len() {
                    mlp.layer_mut(&mut p, l)
                        .b
                        .iter_mut()
                        .for_each(|b| *b = rng.random_range(-0.5..0.5));
                }
                let batch = 50;
                let x: Vec<f32> = (0..batch * sizes[0])
                    .map(|_| rng.random_range(-2.0..2.0))
                    .collect();
                let mut ws = MlpWorkspace::<f32>::with_backend(Backend::Portable);
                let want = mlp.forward_batch(&p, &x, &mut ws).to_vec();
                for be in Backend::all_available() {
                    let mut inf = InferenceMlp::with_backend(&mlp, &p, be);
                    let mut y = vec![0.0f32; mlp.outputs()];
                    for b in 0..batch {
                        inf.forward(&x[b * sizes[0]..(b + 1) * sizes[0]], &mut y);
                        for (o, v) in y.iter().enumerate() {
                            let w = want[b * mlp.outputs() + o];
                            assert!(
                                (v - w).abs() <= 1e-5 * (1.0 + w.abs()),
                                "{be:?} {sizes:?} {act:?}: {v} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }
}
