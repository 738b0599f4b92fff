//! Row-major single-precision matrix products on `matrixmultiply::sgemm`: the forward
//! product and the two transposed products of the backward pass.
//!
//! `sgemm` is always called single-threaded (matrixmultiply is built without its
//! `threading` feature); callers parallelise over rows and members with rayon (see
//! [`run_batched`](super::run_batched)).

/// `c (m×n) = a (m×k) · b (k×n) + beta · c`, all row-major contiguous (single-threaded
/// sgemm; callers split rows over rayon). Also used by the benchmarks' peak measurement.
#[inline]
pub(crate) fn gemm(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], beta: f32, c: &mut [f32]) {
    assert!(a.len() >= m * k && b.len() >= k * n && c.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the asserts above bound every access of the strided views.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            k as isize,
            1,
            b.as_ptr(),
            n as isize,
            1,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// `c (k×n) = aᵀ · b + beta · c` where `a` is `m × k` and `b` is `m × n` (weight gradients).
#[inline]
pub(super) fn gemm_at_b(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    b: &[f32],
    beta: f32,
    c: &mut [f32],
) {
    assert!(a.len() >= m * k && b.len() >= m * n && c.len() >= k * n);
    if k == 0 || n == 0 {
        return;
    }
    // SAFETY: the asserts above bound every access of the strided views.
    unsafe {
        matrixmultiply::sgemm(
            k,
            m,
            n,
            1.0,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            n as isize,
            1,
            beta,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
    }
}

/// `c (m×k) = a · bᵀ` where `a` is `m × n` and `b` is `k × n` (input gradients; also
/// CWYC's gradient with respect to a network's input).
#[inline]
pub(crate) fn gemm_a_bt(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    assert!(a.len() >= m * n && b.len() >= k * n && c.len() >= m * k);
    if m == 0 || k == 0 {
        return;
    }
    // SAFETY: the asserts above bound every access of the strided views.
    unsafe {
        matrixmultiply::sgemm(
            m,
            n,
            k,
            1.0,
            a.as_ptr(),
            n as isize,
            1,
            b.as_ptr(),
            1,
            n as isize,
            0.0,
            c.as_mut_ptr(),
            k as isize,
            1,
        );
    }
}
