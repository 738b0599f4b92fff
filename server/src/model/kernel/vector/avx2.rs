//! [`Simd`] on AVX2 + FMA: 8-lane `ymm` vectors ([`Avx2`]), with 4-lane `xmm` vectors
//! ([`Sse`]) as their half vectors, and the SiLU rows pass in that build.

use std::arch::x86_64::*;

use super::Simd;

/// AVX2 + FMA vectors.
pub(in crate::model::kernel) struct Avx2;

// SAFETY: every method is one AVX / AVX2 / FMA instruction; the trait's contract makes the
// caller guarantee the features.
unsafe impl Simd for Avx2 {
    type V = __m256;
    type Half = Sse;
    const W: usize = 8;
    const PAIR_COLS: usize = 6;
    #[inline]
    #[target_feature(enable = "avx")]
    unsafe fn pin(mut v: __m256) -> __m256 {
        std::arch::asm!("/* {0} */", inout(ymm_reg) v, options(pure, nomem, nostack, preserves_flags));
        v
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> __m256 {
        _mm256_set1_ps(x)
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m256 {
        _mm256_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: __m256) {
        _mm256_storeu_ps(p, v)
    }
    #[inline(always)]
    unsafe fn broadcast(p: *const f32) -> __m256 {
        _mm256_broadcast_ss(&*p)
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m256, b: __m256, c: __m256) -> __m256 {
        _mm256_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn fnmadd(a: __m256, b: __m256, c: __m256) -> __m256 {
        _mm256_fnmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn add(a: __m256, b: __m256) -> __m256 {
        _mm256_add_ps(a, b)
    }
    #[inline(always)]
    unsafe fn sub(a: __m256, b: __m256) -> __m256 {
        _mm256_sub_ps(a, b)
    }
    #[inline(always)]
    unsafe fn mul(a: __m256, b: __m256) -> __m256 {
        _mm256_mul_ps(a, b)
    }
    #[inline(always)]
    unsafe fn div(a: __m256, b: __m256) -> __m256 {
        _mm256_div_ps(a, b)
    }
    #[inline(always)]
    unsafe fn max(a: __m256, b: __m256) -> __m256 {
        _mm256_max_ps(a, b)
    }
    #[inline(always)]
    unsafe fn min(a: __m256, b: __m256) -> __m256 {
        _mm256_min_ps(a, b)
    }
    #[inline(always)]
    unsafe fn shl23(v: __m256) -> __m256 {
        _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_castps_si256(v), 23))
    }
}

/// 4-lane `xmm` vectors with FMA: the half vectors of [`Avx2`].
pub(in crate::model::kernel) struct Sse;

// SAFETY: every method is one SSE / AVX / AVX2 / FMA instruction on `xmm` registers; the
// trait's contract makes the caller guarantee the features.
unsafe impl Simd for Sse {
    type V = __m128;
    type Half = Sse;
    const W: usize = 4;
    const PAIR_COLS: usize = 6;
    #[inline]
    #[target_feature(enable = "sse")]
    unsafe fn pin(mut v: __m128) -> __m128 {
        std::arch::asm!("/* {0} */", inout(xmm_reg) v, options(pure, nomem, nostack, preserves_flags));
        v
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> __m128 {
        _mm_set1_ps(x)
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> __m128 {
        _mm_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: __m128) {
        _mm_storeu_ps(p, v)
    }
    #[inline(always)]
    unsafe fn broadcast(p: *const f32) -> __m128 {
        _mm_broadcast_ss(&*p)
    }
    #[inline(always)]
    unsafe fn fmadd(a: __m128, b: __m128, c: __m128) -> __m128 {
        _mm_fmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn fnmadd(a: __m128, b: __m128, c: __m128) -> __m128 {
        _mm_fnmadd_ps(a, b, c)
    }
    #[inline(always)]
    unsafe fn add(a: __m128, b: __m128) -> __m128 {
        _mm_add_ps(a, b)
    }
    #[inline(always)]
    unsafe fn sub(a: __m128, b: __m128) -> __m128 {
        _mm_sub_ps(a, b)
    }
    #[inline(always)]
    unsafe fn mul(a: __m128, b: __m128) -> __m128 {
        _mm_mul_ps(a, b)
    }
    #[inline(always)]
    unsafe fn div(a: __m128, b: __m128) -> __m128 {
        _mm_div_ps(a, b)
    }
    #[inline(always)]
    unsafe fn max(a: __m128, b: __m128) -> __m128 {
        _mm_max_ps(a, b)
    }
    #[inline(always)]
    unsafe fn min(a: __m128, b: __m128) -> __m128 {
        _mm_min_ps(a, b)
    }
    #[inline(always)]
    unsafe fn shl23(v: __m128) -> __m128 {
        _mm_castsi128_ps(_mm_slli_epi32(_mm_castps_si128(v), 23))
    }
}

/// [`silu_rows_simd`](super::silu_rows_simd) on AVX2 + FMA.
///
/// # Safety
/// The CPU has AVX2 and FMA; the lengths as for `silu_rows_simd`.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn silu_rows_avx2(y: &mut [f32], d: Option<&mut [f32]>, bias: Option<&[f32]>) {
    super::silu_rows_simd::<Avx2>(y, d, bias)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::kernel::dispatch::Isa;

    /// The vector `exp`, SiLU and tanh of the AVX2 build (both vector widths) against f64
    /// references, and the SiLU rows pass of the sgemm-based layers, on CPUs with
    /// AVX2 + FMA.
    #[test]
    fn fused_activations_are_accurate() {
        if Isa::detect() < Isa::Avx2 {
            return;
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn check() {
            super::super::tests::check_activations::<Avx2>();
            super::super::tests::check_activations::<Sse>();
            super::super::tests::check_silu_rows::<Avx2>();
            super::super::tests::check_silu_rows::<Sse>();
        }
        // SAFETY: the CPU has the features.
        unsafe { check() }
    }
}
