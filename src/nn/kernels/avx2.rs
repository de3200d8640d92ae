//! AVX2 + FMA `f32` kernels: a 6 × 16 register-tiled broadcast-FMA product
//! (12 accumulators, the widest tile that fits 16 ymm registers with the two
//! B vectors and a broadcast) and an 8 × 8 shuffle transpose.
//!
//! Every function here requires the caller to have checked that the CPU has
//! AVX2 and FMA and that every access is in bounds (see `super::gemm`).

use std::arch::x86_64::*;

use super::{Epi, Init};
use crate::nn::tanh::{P, Q, TANH_CLAMP};

/// Tile height (rows of A / C).
const MR: usize = 6;
/// Tile width in vectors of 8.
const NV: usize = 2;

/// Per-tile view of the initialiser (pointers already offset to the tile).
#[derive(Clone, Copy)]
enum TInit {
    Zero,
    Bias(*const f32),
    Acc,
}

#[derive(Clone, Copy)]
enum TEpi {
    Linear,
    Tanh,
    Relu,
    TanhGrad(*const f32, usize),
    ReluGrad(*const f32, usize),
}

/// The fast tanh on 8 lanes, operation for operation the fused scalar form.
#[inline(always)]
pub(crate) unsafe fn tanh8(x: __m256) -> __m256 {
    let x = _mm256_min_ps(
        _mm256_set1_ps(TANH_CLAMP),
        _mm256_max_ps(_mm256_set1_ps(-TANH_CLAMP), x),
    );
    let z = _mm256_mul_ps(x, x);
    let mut p = _mm256_fmadd_ps(_mm256_set1_ps(P[4]), z, _mm256_set1_ps(P[3]));
    p = _mm256_fmadd_ps(p, z, _mm256_set1_ps(P[2]));
    p = _mm256_fmadd_ps(p, z, _mm256_set1_ps(P[1]));
    p = _mm256_fmadd_ps(p, z, _mm256_set1_ps(P[0]));
    let mut q = _mm256_fmadd_ps(_mm256_set1_ps(Q[4]), z, _mm256_set1_ps(Q[3]));
    q = _mm256_fmadd_ps(q, z, _mm256_set1_ps(Q[2]));
    q = _mm256_fmadd_ps(q, z, _mm256_set1_ps(Q[1]));
    q = _mm256_fmadd_ps(q, z, _mm256_set1_ps(Q[0]));
    let r = _mm256_div_ps(_mm256_mul_ps(x, p), q);
    _mm256_min_ps(_mm256_set1_ps(1.0), _mm256_max_ps(_mm256_set1_ps(-1.0), r))
}

#[inline(always)]
unsafe fn relu8(x: __m256) -> __m256 {
    _mm256_max_ps(x, _mm256_setzero_ps())
}

/// One `R × (8·V)` tile of `C = init + A·B`, then the epilogue.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<const R: usize, const V: usize>(
    k: usize,
    a: *const f32,
    rsa: usize,
    csa: usize,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    init: TInit,
    epi: TEpi,
) {
    let mut acc = [[_mm256_setzero_ps(); V]; R];
    match init {
        TInit::Zero => {}
        TInit::Bias(bias) => {
            for (r, row) in acc.iter_mut().enumerate() {
                let bv = _mm256_broadcast_ss(&*bias.add(r));
                for x in row.iter_mut() {
                    *x = bv;
                }
            }
        }
        TInit::Acc => {
            for (r, row) in acc.iter_mut().enumerate() {
                for (v, x) in row.iter_mut().enumerate() {
                    *x = _mm256_loadu_ps(c.add(r * ldc + 8 * v));
                }
            }
        }
    }
    let mut ap = a;
    let mut bp = b;
    for _ in 0..k {
        let mut bv = [_mm256_setzero_ps(); V];
        for (v, x) in bv.iter_mut().enumerate() {
            *x = _mm256_loadu_ps(bp.add(8 * v));
        }
        for (r, row) in acc.iter_mut().enumerate() {
            let av = _mm256_broadcast_ss(&*ap.add(r * rsa));
            for (x, &bx) in row.iter_mut().zip(bv.iter()) {
                *x = _mm256_fmadd_ps(av, bx, *x);
            }
        }
        ap = ap.add(csa);
        bp = bp.add(ldb);
    }
    for (r, row) in acc.iter_mut().enumerate() {
        for (v, x) in row.iter_mut().enumerate() {
            *x = match epi {
                TEpi::Linear => *x,
                TEpi::Tanh => tanh8(*x),
                TEpi::Relu => relu8(*x),
                TEpi::TanhGrad(h, ldh) => {
                    let hv = _mm256_loadu_ps(h.add(r * ldh + 8 * v));
                    _mm256_mul_ps(*x, _mm256_fnmadd_ps(hv, hv, _mm256_set1_ps(1.0)))
                }
                TEpi::ReluGrad(h, ldh) => {
                    let hv = _mm256_loadu_ps(h.add(r * ldh + 8 * v));
                    _mm256_and_ps(*x, _mm256_cmp_ps::<_CMP_GT_OQ>(hv, _mm256_setzero_ps()))
                }
            };
            _mm256_storeu_ps(c.add(r * ldc + 8 * v), *x);
        }
    }
}

/// See `super::gemm` for the contract.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn gemm(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    rsa: usize,
    csa: usize,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    init: Init<'_, f32>,
    epi: Epi<'_, f32>,
) {
    let (ap, bp, cp) = (a.as_ptr(), b.as_ptr(), c.as_mut_ptr());
    let mut j = 0;
    while j < n {
        let nv = ((n - j) / 8).min(NV);
        let mut i = 0;
        while i < m {
            let mr = (m - i).min(MR);
            let ti = match init {
                Init::Zero => TInit::Zero,
                Init::Accumulate => TInit::Acc,
                Init::Bias(x) => TInit::Bias(x.as_ptr().add(i)),
            };
            let te = match epi {
                Epi::Linear => TEpi::Linear,
                Epi::Tanh => TEpi::Tanh,
                Epi::Relu => TEpi::Relu,
                Epi::TanhGrad(h, l) => TEpi::TanhGrad(h.as_ptr().add(i * l + j), l),
                Epi::ReluGrad(h, l) => TEpi::ReluGrad(h.as_ptr().add(i * l + j), l),
            };
            let args = (
                k,
                ap.add(i * rsa),
                rsa,
                csa,
                bp.add(j),
                ldb,
                cp.add(i * ldc + j),
                ldc,
                ti,
                te,
            );
            macro_rules! go {
                ($r:literal, $v:literal) => {
                    tile::<$r, $v>(
                        args.0, args.1, args.2, args.3, args.4, args.5, args.6, args.7, args.8,
                        args.9,
                    )
                };
            }
            match (mr, nv) {
                (6, 2) => go!(6, 2),
                (5, 2) => go!(5, 2),
                (4, 2) => go!(4, 2),
                (3, 2) => go!(3, 2),
                (2, 2) => go!(2, 2),
                (1, 2) => go!(1, 2),
                (6, _) => go!(6, 1),
                (5, _) => go!(5, 1),
                (4, _) => go!(4, 1),
                (3, _) => go!(3, 1),
                (2, _) => go!(2, 1),
                _ => go!(1, 1),
            }
            i += mr;
        }
        j += nv * 8;
    }
}

/// `dst[j·ldd + i] = src[i·lds + j]`, in 8 × 8 register blocks.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn transpose(
    rows: usize,
    cols: usize,
    src: &[f32],
    lds: usize,
    dst: &mut [f32],
    ldd: usize,
) {
    let (s, d) = (src.as_ptr(), dst.as_mut_ptr());
    let (rb, cb) = (rows / 8 * 8, cols / 8 * 8);
    for i0 in (0..rb).step_by(8) {
        for j0 in (0..cb).step_by(8) {
            let r: [__m256; 8] = [
                _mm256_loadu_ps(s.add(i0 * lds + j0)),
                _mm256_loadu_ps(s.add((i0 + 1) * lds + j0)),
                _mm256_loadu_ps(s.add((i0 + 2) * lds + j0)),
                _mm256_loadu_ps(s.add((i0 + 3) * lds + j0)),
                _mm256_loadu_ps(s.add((i0 + 4) * lds + j0)),
                _mm256_loadu_ps(s.add((i0 + 5) * lds + j0)),
                _mm256_loadu_ps(s.add((i0 + 6) * lds + j0)),
                _mm256_loadu_ps(s.add((i0 + 7) * lds + j0)),
            ];
            let t0 = _mm256_unpacklo_ps(r[0], r[1]);
            let t1 = _mm256_unpackhi_ps(r[0], r[1]);
            let t2 = _mm256_unpacklo_ps(r[2], r[3]);
            let t3 = _mm256_unpackhi_ps(r[2], r[3]);
            let t4 = _mm256_unpacklo_ps(r[4], r[5]);
            let t5 = _mm256_unpackhi_ps(r[4], r[5]);
            let t6 = _mm256_unpacklo_ps(r[6], r[7]);
            let t7 = _mm256_unpackhi_ps(r[6], r[7]);
            let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
            let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
            let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
            let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
            let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
            let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
            let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
            let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
            let o = [
                _mm256_permute2f128_ps::<0x20>(u0, u4),
                _mm256_permute2f128_ps::<0x20>(u1, u5),
                _mm256_permute2f128_ps::<0x20>(u2, u6),
                _mm256_permute2f128_ps::<0x20>(u3, u7),
                _mm256_permute2f128_ps::<0x31>(u0, u4),
                _mm256_permute2f128_ps::<0x31>(u1, u5),
                _mm256_permute2f128_ps::<0x31>(u2, u6),
                _mm256_permute2f128_ps::<0x31>(u3, u7),
            ];
            for (jj, v) in o.iter().enumerate() {
                _mm256_storeu_ps(d.add((j0 + jj) * ldd + i0), *v);
            }
        }
    }
    // Tails (right columns for all rows, bottom rows for the blocked columns).
    for i in 0..rows {
        let j_start = if i < rb { cb } else { 0 };
        for j in j_start..cols {
            *d.add(j * ldd + i) = *s.add(i * lds + j);
        }
    }
}

/// `out[i] += Σ_{j < n} a[i·lda + j]`.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn row_sums_acc(m: usize, n: usize, a: &[f32], lda: usize, out: &mut [f32]) {
    let ap = a.as_ptr();
    for (i, o) in out[..m].iter_mut().enumerate() {
        let row = ap.add(i * lda);
        let mut acc = [_mm256_setzero_ps(); 4];
        let mut j = 0;
        while j + 32 <= n {
            for (v, x) in acc.iter_mut().enumerate() {
                *x = _mm256_add_ps(*x, _mm256_loadu_ps(row.add(j + 8 * v)));
            }
            j += 32;
        }
        while j + 8 <= n {
            acc[0] = _mm256_add_ps(acc[0], _mm256_loadu_ps(row.add(j)));
            j += 8;
        }
        let v = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
        let h = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let h = _mm_add_ps(h, _mm_movehl_ps(h, h));
        let mut s = _mm_cvtss_f32(_mm_add_ss(h, _mm_movehdup_ps(h)));
        while j < n {
            s += *row.add(j);
            j += 1;
        }
        *o += s;
    }
}
