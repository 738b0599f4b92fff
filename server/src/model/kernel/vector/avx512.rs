//! [`Simd`] on AVX-512F + FMA: 16-lane `zmm` vectors ([`Avx512`]) with the AVX2 vectors
//! as their half vectors, and the SiLU rows pass in that build.

use std::arch::x86_64::*;

use super::avx2::Avx2;
use super::Simd;

/// AVX-512F + FMA vectors.
pub(in crate::model::kernel) struct Avx512;

// SAFETY: every method is one AVX-512F instruction; the trait's contract makes the caller
// guarantee the features (with AVX2 for the half vectors).
unsafe impl Simd for Avx512 {
    type V = __m512;
    type Half = Avx2;
    const W: usize = 16;
    const PAIR_COLS: usize = 12;
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn pin(mut v: __m512) -> __m512 {
        std::arch::asm!("/* {0} */", inout(zmm_reg) v, options(pure, nomem, nostack, preserves_flags));
        v
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> __m512 {
        _mm512_set1_ps(x)
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m512 {
        _mm512_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: __m512) {
        _mm512_storeu_ps(p, v)
    }
    #[inline(always)]
    unsafe fn broadcast(p: *const f32) -> __m512 {
        _mm512_set1_ps(*p)
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m512, b: __m512, c: __m512) -> __m512 {
        _mm512_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn fnmadd(a: __m512, b: __m512, c: __m512) -> __m512 {
        _mm512_fnmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn add(a: __m512, b: __m512) -> __m512 {
        _mm512_add_ps(a, b)
    }
    #[inline(always)]
    unsafe fn sub(a: __m512, b: __m512) -> __m512 {
        _mm512_sub_ps(a, b)
    }
    #[inline(always)]
    unsafe fn mul(a: __m512, b: __m512) -> __m512 {
        _mm512_mul_ps(a, b)
    }
    #[inline(always)]
    unsafe fn div(a: __m512, b: __m512) -> __m512 {
        _mm512_div_ps(a, b)
    }
    #[inline(always)]
    unsafe fn max(a: __m512, b: __m512) -> __m512 {
        _mm512_max_ps(a, b)
    }
    #[inline(always)]
    unsafe fn min(a: __m512, b: __m512) -> __m512 {
        _mm512_min_ps(a, b)
    }
    #[inline(always)]
    unsafe fn shl23(v: __m512) -> __m512 {
        _mm512_castsi512_ps(_mm512_slli_epi32(_mm512_castps_si512(v), 23))
    }
}

/// [`silu_rows_simd`](super::silu_rows_simd) on AVX-512F + FMA.
///
/// # Safety
/// The CPU has AVX-512F and FMA; the lengths as for `silu_rows_simd`.
#[target_feature(enable = "avx512f,avx2,fma")]
pub(super) unsafe fn silu_rows_avx512(y: &mut [f32], d: Option<&mut [f32]>, bias: Option<&[f32]>) {
    super::silu_rows_simd::<Avx512>(y, d, bias)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::kernel::dispatch::Isa;

    /// The vector `exp`, SiLU and tanh of the AVX-512 build against f64 references, on
    /// CPUs with AVX-512F + FMA.
    #[test]
    fn fused_activations_are_accurate() {
        if Isa::detect() < Isa::Avx512 {
            return;
        }
        #[target_feature(enable = "avx512f,fma")]
        unsafe fn check() {
            super::super::tests::check_activations::<Avx512>()
        }
        // SAFETY: the CPU has the features.
        unsafe { check() }
    }
}
