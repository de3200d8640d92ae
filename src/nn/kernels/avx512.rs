//! AVX-512F `f32` product kernel: a 6 × 64 register tile (24 zmm
//! accumulators + 4 B vectors of the 32 registers), with the column tail
//! handled by a lane mask on the last vector instead of scalar code.
//!
//! The caller must have checked that the CPU has AVX-512F and that every
//! access is in bounds (see `super::gemm`).

use std::arch::x86_64::*;

use super::{Epi, Init};
use crate::nn::tanh::{P, Q, TANH_CLAMP};

const MR: usize = 6;
const NV: usize = 4;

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

/// The fast tanh on 16 lanes, operation for operation the fused scalar form.
#[inline(always)]
pub(crate) unsafe fn tanh16(x: __m512) -> __m512 {
    let x = _mm512_min_ps(
        _mm512_set1_ps(TANH_CLAMP),
        _mm512_max_ps(_mm512_set1_ps(-TANH_CLAMP), x),
    );
    let z = _mm512_mul_ps(x, x);
    let mut p = _mm512_fmadd_ps(_mm512_set1_ps(P[4]), z, _mm512_set1_ps(P[3]));
    p = _mm512_fmadd_ps(p, z, _mm512_set1_ps(P[2]));
    p = _mm512_fmadd_ps(p, z, _mm512_set1_ps(P[1]));
    p = _mm512_fmadd_ps(p, z, _mm512_set1_ps(P[0]));
    let mut q = _mm512_fmadd_ps(_mm512_set1_ps(Q[4]), z, _mm512_set1_ps(Q[3]));
    q = _mm512_fmadd_ps(q, z, _mm512_set1_ps(Q[2]));
    q = _mm512_fmadd_ps(q, z, _mm512_set1_ps(Q[1]));
    q = _mm512_fmadd_ps(q, z, _mm512_set1_ps(Q[0]));
    let r = _mm512_div_ps(_mm512_mul_ps(x, p), q);
    _mm512_min_ps(_mm512_set1_ps(1.0), _mm512_max_ps(_mm512_set1_ps(-1.0), r))
}

/// One `R × (16·V)` tile; the last of the `V` vectors uses lane mask `last`.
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
    last: __mmask16,
    init: TInit,
    epi: TEpi,
) {
    let mask = |v: usize| if v + 1 == V { last } else { 0xFFFF };
    let mut acc = [[_mm512_setzero_ps(); V]; R];
    match init {
        TInit::Zero => {}
        TInit::Bias(bias) => {
            for (r, row) in acc.iter_mut().enumerate() {
                let bv = _mm512_set1_ps(*bias.add(r));
                for x in row.iter_mut() {
                    *x = bv;
                }
            }
        }
        TInit::Acc => {
            for (r, row) in acc.iter_mut().enumerate() {
                for (v, x) in row.iter_mut().enumerate() {
                    *x = _mm512_maskz_loadu_ps(mask(v), c.add(r * ldc + 16 * v));
                }
            }
        }
    }
    let mut ap = a;
    let mut bp = b;
    for _ in 0..k {
        let mut bv = [_mm512_setzero_ps(); V];
        for (v, x) in bv.iter_mut().enumerate() {
            *x = _mm512_maskz_loadu_ps(mask(v), bp.add(16 * v));
        }
        for (r, row) in acc.iter_mut().enumerate() {
            let av = _mm512_set1_ps(*ap.add(r * rsa));
            for (x, &bx) in row.iter_mut().zip(bv.iter()) {
                *x = _mm512_fmadd_ps(av, bx, *x);
            }
        }
        ap = ap.add(csa);
        bp = bp.add(ldb);
    }
    for (r, row) in acc.iter_mut().enumerate() {
        for (v, x) in row.iter_mut().enumerate() {
            *x = match epi {
                TEpi::Linear => *x,
                TEpi::Tanh => tanh16(*x),
                TEpi::Relu => _mm512_max_ps(*x, _mm512_setzero_ps()),
                TEpi::TanhGrad(h, ldh) => {
                    let hv = _mm512_maskz_loadu_ps(mask(v), h.add(r * ldh + 16 * v));
                    _mm512_mul_ps(*x, _mm512_fnmadd_ps(hv, hv, _mm512_set1_ps(1.0)))
                }
                TEpi::ReluGrad(h, ldh) => {
                    let hv = _mm512_maskz_loadu_ps(mask(v), h.add(r * ldh + 16 * v));
                    let pos = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(hv, _mm512_setzero_ps());
                    _mm512_maskz_mov_ps(pos, *x)
                }
            };
            _mm512_mask_storeu_ps(c.add(r * ldc + 16 * v), mask(v), *x);
        }
    }
}

/// See `super::gemm` for the contract.
#[target_feature(enable = "avx512f")]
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
        let rem = n - j;
        let nv = rem.div_ceil(16).min(NV);
        let last_lanes = (rem - (nv - 1) * 16).min(16);
        let last: __mmask16 = if last_lanes == 16 {
            0xFFFF
        } else {
            (1u16 << last_lanes) - 1
        };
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
                last,
                ti,
                te,
            );
            macro_rules! go {
                ($r:literal, $v:literal) => {
                    tile::<$r, $v>(
                        args.0, args.1, args.2, args.3, args.4, args.5, args.6, args.7, args.8,
                        args.9, args.10,
                    )
                };
            }
            macro_rules! rows {
                ($v:literal) => {
                    match mr {
                        6 => go!(6, $v),
                        5 => go!(5, $v),
                        4 => go!(4, $v),
                        3 => go!(3, $v),
                        2 => go!(2, $v),
                        _ => go!(1, $v),
                    }
                };
            }
            match nv {
                4 => rows!(4),
                3 => rows!(3),
                2 => rows!(2),
                _ => rows!(1),
            }
            i += mr;
        }
        j += nv * 16;
    }
}

/// `out[i] += Σ_{j < n} a[i·lda + j]`, the row tail by lane mask.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn row_sums_acc(m: usize, n: usize, a: &[f32], lda: usize, out: &mut [f32]) {
    let ap = a.as_ptr();
    for (i, o) in out[..m].iter_mut().enumerate() {
        let row = ap.add(i * lda);
        let mut acc = [_mm512_setzero_ps(); 4];
        let mut j = 0;
        while j + 64 <= n {
            for (v, x) in acc.iter_mut().enumerate() {
                *x = _mm512_add_ps(*x, _mm512_loadu_ps(row.add(j + 16 * v)));
            }
            j += 64;
        }
        while j + 16 <= n {
            acc[0] = _mm512_add_ps(acc[0], _mm512_loadu_ps(row.add(j)));
            j += 16;
        }
        if j < n {
            let mask: __mmask16 = (1u16 << (n - j)) - 1;
            acc[1] = _mm512_add_ps(acc[1], _mm512_maskz_loadu_ps(mask, row.add(j)));
        }
        let v = _mm512_add_ps(_mm512_add_ps(acc[0], acc[1]), _mm512_add_ps(acc[2], acc[3]));
        *o += _mm512_reduce_add_ps(v);
    }
}
