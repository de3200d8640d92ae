//! Dense kernels behind the networks: one broadcast-FMA matrix product with
//! fused bias and activation (forward) or activation-derivative (backward)
//! epilogues, a transpose, and row sums (bias gradients).
//!
//! The networks keep activations feature-major (one row per unit, samples
//! along the row, rows padded to [`LANE_PAD`]), so every product vectorises
//! over samples whatever the layer widths (2 actions or 1 value included).
//!
//! `f32` dispatches at run time to AVX-512F or AVX2+FMA kernels when the CPU
//! has them (`is_x86_feature_detected!`), otherwise to the portable code,
//! which is also what `f64` always runs (and what the SIMD kernels are
//! tested against).

#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;

#[cfg(target_arch = "x86_64")]
pub(crate) use avx2::tanh8 as tanh8_avx2;

use super::real::{as_f32, as_f32_mut, Real};

/// Row padding (in elements) of feature-major buffers and the column
/// multiple the product kernel requires.
pub const LANE_PAD: usize = 16;
/// The product's column count must be a multiple of this.
pub const COL_MULTIPLE: usize = 8;

/// Which kernel family runs the `f32` products.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// Plain Rust loops (any CPU; what `f64` always uses).
    Portable,
    /// x86-64 AVX2 + FMA, 256-bit.
    Avx2Fma,
    /// x86-64 AVX-512F, 512-bit (for the products; the transposes and
    /// single-sample inference use the AVX2 code, so AVX2 + FMA are required
    /// too, as every AVX-512 CPU has them).
    Avx512,
}

impl Backend {
    /// The fastest backend this CPU supports.
    pub fn best() -> Backend {
        [Backend::Avx512, Backend::Avx2Fma]
            .into_iter()
            .find(|b| b.available())
            .unwrap_or(Backend::Portable)
    }

    /// True when this CPU can run the backend.
    pub fn available(self) -> bool {
        match self {
            Backend::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Backend::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Backend::Avx512 => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// Every backend this CPU supports, portable first.
    pub fn all_available() -> Vec<Backend> {
        [Backend::Portable, Backend::Avx2Fma, Backend::Avx512]
            .into_iter()
            .filter(|b| b.available())
            .collect()
    }

    /// `self` if available, otherwise the portable backend (so a backend
    /// chosen on one machine never faults on another).
    pub(crate) fn checked(self) -> Backend {
        if self.available() {
            self
        } else {
            Backend::Portable
        }
    }
}

/// Initial value of the product's output tile.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Init<'a, T> {
    /// `C = A·B`.
    Zero,
    /// `C = bias[i] + A·B` for row `i`.
    Bias(&'a [T]),
    /// `C += A·B`.
    Accumulate,
}

/// What is applied to each output element before it is stored.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Epi<'a, T> {
    /// Nothing.
    Linear,
    /// `tanh_act(z)`.
    Tanh,
    /// `max(z, 0)`.
    Relu,
    /// `z · (1 − h²)`, `h` read from the given matrix at the same position
    /// with the given row stride (the stored tanh output).
    TanhGrad(&'a [T], usize),
    /// `z` where `h > 0`, else 0 (the stored relu output).
    ReluGrad(&'a [T], usize),
}

/// `C[m × n] = init + A·B` then the epilogue, where
/// `A[i, p] = a[i·rsa + p·csa]` (any strides, read as scalars),
/// `B` is row-major `k × n` with row stride `ldb` and `C` row-major with
/// row stride `ldc`. `n` must be a multiple of [`COL_MULTIPLE`].
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm<T: Real>(
    backend: Backend,
    (m, n, k): (usize, usize, usize),
    (a, rsa, csa): (&[T], usize, usize),
    (b, ldb): (&[T], usize),
    (c, ldc): (&mut [T], usize),
    init: Init<'_, T>,
    epi: Epi<'_, T>,
) {
    assert_eq!(
        n % COL_MULTIPLE,
        0,
        "gemm: n = {n} not a multiple of {COL_MULTIPLE}"
    );
    if m == 0 || n == 0 {
        return;
    }
    // Bounds of every access, checked once so the kernels may use raw pointers.
    if k > 0 {
        assert!((m - 1) * rsa + (k - 1) * csa < a.len(), "gemm: A too short");
        assert!((k - 1) * ldb + n <= b.len(), "gemm: B too short");
    }
    assert!((m - 1) * ldc + n <= c.len(), "gemm: C too short");
    assert!(ldb >= n && ldc >= n);
    if let Init::Bias(bias) = init {
        assert!(bias.len() >= m, "gemm: bias too short");
    }
    match epi {
        Epi::TanhGrad(h, ldh) | Epi::ReluGrad(h, ldh) => {
            assert!(
                ldh >= n && (m - 1) * ldh + n <= h.len(),
                "gemm: H too short"
            );
        }
        Epi::Linear | Epi::Tanh | Epi::Relu => {}
    }
    #[cfg(target_arch = "x86_64")]
    {
        let backend = backend.checked();
        if backend != Backend::Portable {
            if let (Some(a), Some(b)) = (as_f32(a), as_f32(b)) {
                let c = as_f32_mut(c).expect("same T");
                let init = match init {
                    Init::Zero => Init::Zero,
                    Init::Accumulate => Init::Accumulate,
                    Init::Bias(x) => Init::Bias(as_f32(x).expect("same T")),
                };
                let epi = match epi {
                    Epi::Linear => Epi::Linear,
                    Epi::Tanh => Epi::Tanh,
                    Epi::Relu => Epi::Relu,
                    Epi::TanhGrad(h, l) => Epi::TanhGrad(as_f32(h).expect("same T"), l),
                    Epi::ReluGrad(h, l) => Epi::ReluGrad(as_f32(h).expect("same T"), l),
                };
                // SAFETY: the CPU supports the backend (checked) and every
                // access is within the bounds asserted above.
                unsafe {
                    match backend {
                        Backend::Avx512 => {
                            avx512::gemm(m, n, k, a, rsa, csa, b, ldb, c, ldc, init, epi)
                        }
                        _ => avx2::gemm(m, n, k, a, rsa, csa, b, ldb, c, ldc, init, epi),
                    }
                }
                return;
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (backend, as_f32::<T>, as_f32_mut::<T>);
    gemm_portable(m, n, k, a, rsa, csa, b, ldb, c, ldc, init, epi);
}

#[allow(clippy::too_many_arguments)]
fn gemm_portable<T: Real>(
    m: usize,
    n: usize,
    k: usize,
    a: &[T],
    rsa: usize,
    csa: usize,
    b: &[T],
    ldb: usize,
    c: &mut [T],
    ldc: usize,
    init: Init<'_, T>,
    epi: Epi<'_, T>,
) {
    for i in 0..m {
        let row = &mut c[i * ldc..i * ldc + n];
        match init {
            Init::Zero => row.fill(T::ZERO),
            Init::Bias(bias) => row.fill(bias[i]),
            Init::Accumulate => {}
        }
        for p in 0..k {
            let av = a[i * rsa + p * csa];
            let brow = &b[p * ldb..p * ldb + n];
            for (cv, &bv) in row.iter_mut().zip(brow) {
                *cv += av * bv;
            }
        }
        match epi {
            Epi::Linear => {}
            Epi::Tanh => row.iter_mut().for_each(|v| *v = v.tanh_act()),
            Epi::Relu => row.iter_mut().for_each(|v| *v = v.relu()),
            Epi::TanhGrad(h, ldh) => {
                for (v, &hv) in row.iter_mut().zip(&h[i * ldh..i * ldh + n]) {
                    *v *= T::ONE - hv * hv;
                }
            }
            Epi::ReluGrad(h, ldh) => {
                for (v, &hv) in row.iter_mut().zip(&h[i * ldh..i * ldh + n]) {
                    if hv <= T::ZERO {
                        *v = T::ZERO;
                    }
                }
            }
        }
    }
}

/// `out[i] += Σ_{j < n} a[i·lda + j]` for `i < m` (bias gradients: sums
/// of feature-major rows over the batch).
pub(crate) fn row_sums_acc<T: Real>(
    backend: Backend,
    (m, n): (usize, usize),
    (a, lda): (&[T], usize),
    out: &mut [T],
) {
    if m == 0 {
        return;
    }
    assert!(
        lda >= n && (m - 1) * lda + n <= a.len(),
        "row_sums: A too short"
    );
    assert!(out.len() >= m, "row_sums: out too short");
    #[cfg(target_arch = "x86_64")]
    {
        let backend = backend.checked();
        if backend != Backend::Portable {
            if let Some(a) = as_f32(a) {
                let out = as_f32_mut(out).expect("same T");
                // SAFETY: backend available, bounds asserted above.
                unsafe {
                    match backend {
                        Backend::Avx512 => avx512::row_sums_acc(m, n, a, lda, out),
                        _ => avx2::row_sums_acc(m, n, a, lda, out),
                    }
                }
                return;
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = backend;
    for (i, o) in out[..m].iter_mut().enumerate() {
        *o += sum_lanes(&a[i * lda..i * lda + n]);
    }
}

/// Sum with eight independent partial sums (one long dependency chain
/// would be several times slower).
fn sum_lanes<T: Real>(x: &[T]) -> T {
    let mut acc = [T::ZERO; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += *v;
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for v in rest {
        s += *v;
    }
    s
}

/// `dst[j·ldd + i] = src[i·lds + j]` for `i < rows`, `j < cols`.
pub(crate) fn transpose<T: Real>(
    backend: Backend,
    (rows, cols): (usize, usize),
    (src, lds): (&[T], usize),
    (dst, ldd): (&mut [T], usize),
) {
    if rows == 0 || cols == 0 {
        return;
    }
    assert!(
        lds >= cols && (rows - 1) * lds + cols <= src.len(),
        "transpose: src too short"
    );
    assert!(
        ldd >= rows && (cols - 1) * ldd + rows <= dst.len(),
        "transpose: dst too short"
    );
    #[cfg(target_arch = "x86_64")]
    if backend.checked() != Backend::Portable {
        if let Some(s) = as_f32(src) {
            let d = as_f32_mut(dst).expect("same T");
            // SAFETY: both SIMD backends require AVX2 + FMA (see
            // `Backend::available`), bounds asserted above.
            unsafe { avx2::transpose(rows, cols, s, lds, d, ldd) };
            return;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = backend;
    transpose_portable(rows, cols, src, lds, dst, ldd);
}

fn transpose_portable<T: Real>(
    rows: usize,
    cols: usize,
    src: &[T],
    lds: usize,
    dst: &mut [T],
    ldd: usize,
) {
    // Blocks of 8 × 8 keep both sides within a few cache lines.
    for i0 in (0..rows).step_by(8) {
        for j0 in (0..cols).step_by(8) {
            for i in i0..(i0 + 8).min(rows) {
                for j in j0..(j0 + 8).min(cols) {
                    dst[j * ldd + i] = src[i * lds + j];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn rand_vec(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    /// Every SIMD backend against the portable kernel on awkward shapes
    /// (row tails, single-vector column tails, strided A, every epilogue).
    #[test]
    fn simd_gemm_matches_portable() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let backends: Vec<_> = Backend::all_available()
            .into_iter()
            .filter(|b| *b != Backend::Portable)
            .collect();
        for &(m, n, k) in &[
            (1, 8, 1),
            (2, 64, 64),
            (7, 24, 9),
            (13, 40, 64),
            (64, 16, 8),
            (64, 136, 64),
            (6, 8, 300),
        ] {
            for transposed_a in [false, true] {
                let (rsa, csa) = if transposed_a { (1, m) } else { (k, 1) };
                let a = rand_vec(&mut rng, m * k);
                let ldb = n + 8;
                let b = rand_vec(&mut rng, k * ldb);
                let ldc = n + 16;
                let h: Vec<f32> = rand_vec(&mut rng, m * ldc);
                let bias = rand_vec(&mut rng, m);
                let c0 = rand_vec(&mut rng, m * ldc);
                for e in 0..5 {
                    for i in 0..3 {
                        let epi = match e {
                            0 => Epi::Linear,
                            1 => Epi::Tanh,
                            2 => Epi::Relu,
                            3 => Epi::TanhGrad(&h, ldc),
                            _ => Epi::ReluGrad(&h, ldc),
                        };
                        let init = match i {
                            0 => Init::Zero,
                            1 => Init::Bias(&bias),
                            _ => Init::Accumulate,
                        };
                        let mut want = c0.clone();
                        gemm(
                            Backend::Portable,
                            (m, n, k),
                            (&a, rsa, csa),
                            (&b, ldb),
                            (&mut want, ldc),
                            init,
                            epi,
                        );
                        for &be in &backends {
                            let mut got = c0.clone();
                            gemm(
                                be,
                                (m, n, k),
                                (&a, rsa, csa),
                                (&b, ldb),
                                (&mut got, ldc),
                                init,
                                epi,
                            );
                            for r in 0..m {
                                for j in 0..ldc {
                                    let (w, g) = (want[r * ldc + j], got[r * ldc + j]);
                                    if j >= n {
                                        // Outside the n columns nothing is written.
                                        assert_eq!(g.to_bits(), c0[r * ldc + j].to_bits());
                                        continue;
                                    }
                                    let tol = 1e-5 * (1.0 + k as f32).sqrt() * (1.0 + w.abs());
                                    assert!(
                                        (w - g).abs() <= tol,
                                        "{be:?} m{m} n{n} k{k} t{transposed_a} e{e} i{i} at ({r},{j}): {w} vs {g}"
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn row_sums_all_backends() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for &(m, n) in &[(1, 1), (3, 7), (64, 64), (5, 100), (2, 2048), (7, 17)] {
            let lda = n + 5;
            let a = rand_vec(&mut rng, m * lda);
            let want: Vec<f64> = (0..m)
                .map(|i| {
                    0.5 + a[i * lda..i * lda + n]
                        .iter()
                        .map(|&v| v as f64)
                        .sum::<f64>()
                })
                .collect();
            for be in Backend::all_available() {
                let mut out = vec![0.5f32; m + 1];
                row_sums_acc(be, (m, n), (&a, lda), &mut out);
                for i in 0..m {
                    assert!(
                        (out[i] as f64 - want[i]).abs() < 1e-4,
                        "{be:?} {m}x{n} row {i}"
                    );
                }
                assert_eq!(out[m], 0.5, "wrote past m rows");
            }
        }
    }

    #[test]
    fn transpose_all_backends() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for &(rows, cols) in &[(1, 1), (8, 8), (10, 64), (64, 13), (17, 33)] {
            let lds = cols + 3;
            let src = rand_vec(&mut rng, rows * lds);
            let ldd = rows + 5;
            for be in Backend::all_available() {
                let mut dst = vec![f32::NAN; cols * ldd];
                transpose(be, (rows, cols), (&src, lds), (&mut dst, ldd));
                for i in 0..rows {
                    for j in 0..cols {
                        assert_eq!(dst[j * ldd + i].to_bits(), src[i * lds + j].to_bits());
                    }
                }
                for j in 0..cols {
                    for i in rows..ldd.min(dst.len() - j * ldd) {
                        assert!(dst[j * ldd + i].is_nan(), "wrote outside the block");
                    }
                }
            }
        }
    }

    #[test]
    fn simd_tanh_epilogue_is_the_fused_scalar_tanh_bit_for_bit() {
        // Identity A so that C = B; the epilogue then sees exactly B.
        let n = 64;
        let xs: Vec<f32> = (0..n * 16).map(|i| (i as f32 - 512.0) * 0.02).collect();
        let m = 16;
        let mut a = vec![0.0f32; m * m];
        (0..m).for_each(|i| a[i * m + i] = 1.0);
        for be in Backend::all_available() {
            if be == Backend::Portable {
                continue;
            }
            let mut c = vec![0.0f32; m * n];
            gemm(
                be,
                (m, n, m),
                (&a, m, 1),
                (&xs, n),
                (&mut c, n),
                Init::Zero,
                Epi::Tanh,
            );
            for (x, y) in xs.iter().zip(&c) {
                assert_eq!(
                    y.to_bits(),
                    crate::nn::tanh::tanh_f32_fused(*x).to_bits(),
                    "{be:?} at {x}"
                );
            }
        }
    }
}
