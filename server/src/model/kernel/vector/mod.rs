//! The vector type the hand-written kernels are written over ([`Simd`]), its AVX2 and
//! AVX-512 builds (`avx2.rs`, `avx512.rs`), the vector `exp`, SiLU and tanh, and the SiLU
//! pass of the sgemm-based layers ([`silu_rows`]). The packed inference kernel
//! (`kernel::packed`) and the activation passes (`kernel::activation`) both build on it;
//! it knows neither networks nor packing. Every function here is `#[inline(always)]`, so
//! it is compiled into the `#[target_feature]` function that calls it, with its features.
//!
//! Both builds do the same operations in the same order per lane, so they give the same
//! bits wherever they both run.

use super::dispatch::{isa, Isa};

#[cfg(target_arch = "x86_64")]
pub(in crate::model::kernel) mod avx2;
#[cfg(target_arch = "x86_64")]
pub(in crate::model::kernel) mod avx512;

/// SiLU over row-major `rows × bias.len()` pre-activations on the vector builds:
/// `y = silu(y + bias)` (without a bias, `y = silu(y)`) with the packed forward pass's
/// bits and, with `d`, the derivative at `y + bias` (see `silu_rows_simd`). Runs on the
/// best vector build [`isa`] allows and returns `true`; on the generic path it does
/// nothing and returns `false`, and the caller computes the activation itself.
pub(in crate::model::kernel) fn silu_rows(
    y: &mut [f32],
    d: Option<&mut [f32]>,
    bias: Option<&[f32]>,
) -> bool {
    let n = bias.map_or(1, |b| b.len().max(1));
    assert!(y.len().is_multiple_of(n) && d.as_ref().is_none_or(|d| d.len() == y.len()));
    match isa() {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `isa()` only reports features the CPU has; the lengths are checked above.
        Isa::Avx512 => unsafe { avx512::silu_rows_avx512(y, d, bias) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx2 => unsafe { avx2::silu_rows_avx2(y, d, bias) },
        _ => return false,
    }
    true
}

/// One vector instruction set: an `f32` vector of [`Simd::W`] lanes and the operations
/// the kernels use, each one instruction.
///
/// # Safety
/// The methods may only be called where the CPU has the implementation's features (inside
/// the `#[target_feature]` function of its build).
pub(in crate::model::kernel) unsafe trait Simd {
    /// The vector type.
    type V: Copy;
    /// The half-width vectors of the same build, for a block's last rows when they fill
    /// at most half a vector (same operations per lane, so the same bits).
    type Half: Simd;
    /// Lanes per vector.
    const W: usize;
    /// Columns of one micro-kernel call on two row vectors (`2 × PAIR_COLS` accumulators
    /// fit the register file with the loaded inputs and a broadcast weight).
    const PAIR_COLS: usize;
    /// `v`, opaque to the compiler (an empty `asm!` with `v` in a register): a constant
    /// passed through it stays in a register for a whole loop, where the compiler would
    /// otherwise load it from the constant pool again at every use.
    unsafe fn pin(v: Self::V) -> Self::V;
    /// All lanes `x`.
    unsafe fn splat(x: f32) -> Self::V;
    /// `W` values from `p` (unaligned).
    unsafe fn load(p: *const f32) -> Self::V;
    /// Stores `W` values at `p` (unaligned).
    unsafe fn store(p: *mut f32, v: Self::V);
    /// All lanes `*p` (a broadcast load).
    unsafe fn broadcast(p: *const f32) -> Self::V;
    /// `a·b + c`, one rounding.
    unsafe fn fmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// `−(a·b) + c`, one rounding.
    unsafe fn fnmadd(a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// `a + b`.
    unsafe fn add(a: Self::V, b: Self::V) -> Self::V;
    /// `a − b`.
    unsafe fn sub(a: Self::V, b: Self::V) -> Self::V;
    /// `a · b`.
    unsafe fn mul(a: Self::V, b: Self::V) -> Self::V;
    /// `a / b`, correctly rounded.
    unsafe fn div(a: Self::V, b: Self::V) -> Self::V;
    /// Lane-wise maximum.
    unsafe fn max(a: Self::V, b: Self::V) -> Self::V;
    /// Lane-wise minimum.
    unsafe fn min(a: Self::V, b: Self::V) -> Self::V;
    /// The bits of every lane shifted left by 23 (an integer in the low mantissa bits
    /// becomes the exponent field).
    unsafe fn shl23(v: Self::V) -> Self::V;
}

/// `1.5·2²³ + 127`: adding it to `|v| < 2²²` rounds `v` to an integer `n` and leaves
/// `n + 127`, the biased exponent of `2ⁿ`, in the low mantissa bits.
const ROUND_BIASED: f32 = 12_583_039.0;

/// `a·b + c` (`NEG = false`) or `−(a·b) + c` (`NEG = true`).
#[inline(always)]
unsafe fn fma_signed<S: Simd, const NEG: bool>(a: S::V, b: S::V, c: S::V) -> S::V {
    if NEG {
        S::fnmadd(a, b, c)
    } else {
        S::fmadd(a, b, c)
    }
}

/// The coefficients of `q` in [`exp_reduced`], highest degree first.
const EXP_Q: [f32; 4] = [8.363_346e-3, 4.187_685_6e-2, 0.166_665_76, 0.499_993_65];

/// `eʳ = 1 + r·q(r)` with `q` the degree-4 near-minimax polynomial of `(eʳ − 1)/r` on
/// `|r| ≤ ln 2 / 2`, or `e⁻ʳ` with `NEG` (every multiply-add negated): five multiply-adds.
#[inline(always)]
unsafe fn exp_reduced<S: Simd, const NEG: bool>(r: S::V) -> S::V {
    let q = EXP_Q.map(|c| S::splat(c));
    exp_reduced_with::<S, NEG>(r, &q, S::splat(1.0))
}

/// [`exp_reduced`] with its coefficients `q` ([`EXP_Q`]) and `one` already in vectors.
#[inline(always)]
unsafe fn exp_reduced_with<S: Simd, const NEG: bool>(r: S::V, q: &[S::V; 4], one: S::V) -> S::V {
    let mut p = fma_signed::<S, NEG>(q[0], r, q[1]);
    p = fma_signed::<S, NEG>(p, r, q[2]);
    p = fma_signed::<S, NEG>(p, r, q[3]);
    p = fma_signed::<S, NEG>(p, r, one);
    fma_signed::<S, NEG>(p, r, one)
}

/// `eˣ` (`NEG = false`) or `e⁻ˣ` (`NEG = true`): `x` clamped to `[-87, 88]` (mirrored for
/// `NEG`), `x = n·ln 2 + r` with `n` rounded by [`ROUND_BIASED`] and `r` by two-constant
/// Cody–Waite, `eʳ = 1 + r·q(r)` ([`exp_reduced`]), and `2ⁿ` built in the exponent field
/// from the rounding sum's low bits (exact for the clamped range, so the product rounds
/// once). With `NEG` every operation on the reduced argument is negated, so it gives the
/// bits of `eˣ` at `−x` (tested).
#[inline(always)]
pub(in crate::model::kernel) unsafe fn exp_signed<S: Simd, const NEG: bool>(x: S::V) -> S::V {
    let (lo, hi) = if NEG { (-88.0, 87.0) } else { (-87.0, 88.0) };
    let x = S::min(S::max(x, S::splat(lo)), S::splat(hi));
    let log2e = S::splat(std::f32::consts::LOG2_E);
    let t = fma_signed::<S, NEG>(x, log2e, S::splat(ROUND_BIASED));
    let n = S::sub(t, S::splat(ROUND_BIASED));
    // The reduction `x − n·ln 2` (for NEG, its negation `x + n·ln 2` at the given `x`).
    let (c1, c2) = (S::splat(0.693_359_4), S::splat(-2.121_944_4e-4));
    let r = if NEG {
        S::fmadd(n, c2, S::fmadd(n, c1, x))
    } else {
        S::fnmadd(n, c2, S::fnmadd(n, c1, x))
    };
    S::mul(exp_reduced::<S, NEG>(r), S::shl23(t))
}

/// The constants of [`silu_with`] in vectors, built once per activation pass and pinned in
/// registers ([`Simd::pin`]) instead of loaded from the constant pool at every use (ten
/// loads for thirteen arithmetic instructions).
pub(in crate::model::kernel) struct SiluConsts<S: Simd> {
    bound: S::V,
    neg_bound: S::V,
    log2e: S::V,
    round: S::V,
    ln2: S::V,
    q: [S::V; 4],
    one: S::V,
}

impl<S: Simd> SiluConsts<S> {
    /// The constants, pinned.
    #[inline(always)]
    pub(in crate::model::kernel) unsafe fn new() -> Self {
        let c = |x: f32| S::pin(S::splat(x));
        Self {
            bound: c(87.0),
            neg_bound: c(-87.0),
            log2e: c(std::f32::consts::LOG2_E),
            round: c(ROUND_BIASED),
            ln2: c(std::f32::consts::LN_2),
            q: EXP_Q.map(c),
            one: c(1.0),
        }
    }
}

/// `x·σ(x) = x / (1 + e⁻ˣ)`, the hidden activation ([`silu_with`] with its constants
/// built here).
#[cfg(test)]
#[inline(always)]
pub(in crate::model::kernel) unsafe fn silu<S: Simd>(x: S::V) -> S::V {
    silu_with::<S>(x, &SiluConsts::new())
}

/// `x·σ(x) = x / (1 + e⁻ˣ)`: thirteen instructions, as every one costs an FMA slot on the
/// narrower cores. `e⁻ʸ` at `y = clamp(x, −87, 87)` with a single-constant reduction
/// `w = y + n·ln 2` (one rounding with FMA; relative error of `e⁻ʸ` below `|n|·2⁻²⁸`),
/// `1 + e⁻ʸ` in one multiply-add with `2ⁿ`, and a true division (pipelined apart from the
/// multiply-adds, and correctly rounded). Beyond the clamp `1 + e⁻ʸ` is 1 (x > 87) or
/// `e⁸⁷` (x < −87, where `x·σ(x)` is below 10⁻³⁵ anyway).
#[inline(always)]
pub(in crate::model::kernel) unsafe fn silu_with<S: Simd>(x: S::V, k: &SiluConsts<S>) -> S::V {
    S::div(x, silu_denominator::<S>(x, k))
}

/// `1 + e⁻ˣ` as [`silu_with`] computes it (its value is `x` divided by this).
#[inline(always)]
unsafe fn silu_denominator<S: Simd>(x: S::V, k: &SiluConsts<S>) -> S::V {
    let y = S::min(S::max(x, k.neg_bound), k.bound);
    // t = −y·log₂e rounded, plus the bias: e⁻ʸ = 2ⁿ·e^(−w), w = y + n·ln 2.
    let t = S::fnmadd(y, k.log2e, k.round);
    let n = S::sub(t, k.round);
    let w = S::fmadd(n, k.ln2, y);
    let e = exp_reduced_with::<S, true>(w, &k.q, k.one);
    S::fmadd(e, S::shl23(t), k.one)
}

/// SiLU on row-major `rows × bias.len()` activations: `y = silu(y + bias)` with
/// [`silu_with`]'s bits (those of the packed forward pass), and with `d` also its
/// derivative `σ·(1 + z·(1 − σ))` at `z = y + bias`, `σ = 1 / (1 + e⁻ᶻ)` from the same
/// denominator. Without a bias, `y` is one row and nothing is added (so `−0` stays `−0`).
/// The sgemm-based layer passes ([`Mlp::forward`], [`Mlp::forward_train`]) use it, so
/// that their activation costs what the packed kernel's does. A row's last
/// `n % W` values go through one vector padded on the stack: the same operations per
/// lane, so the same bits as a full vector.
///
/// # Safety
/// Only inside a function with `S`'s target features; `y.len()` (and `d.len()`, with
/// `d`) is a multiple of `bias.len()`, and `S::W ≤ 16`.
#[inline(always)]
unsafe fn silu_rows_simd<S: Simd>(y: &mut [f32], mut d: Option<&mut [f32]>, bias: Option<&[f32]>) {
    let n = bias.map_or(y.len(), <[f32]>::len);
    if n == 0 {
        return;
    }
    debug_assert!(y.len().is_multiple_of(n) && d.as_ref().is_none_or(|d| d.len() == y.len()));
    let k = SiluConsts::<S>::new();
    let full = n / S::W;
    let tail = n - full * S::W;
    // One lane group: `z = y + b`, the value stored to `yp` and the derivative to `dp`.
    // A function, not a closure: a closure is compiled without the caller's target
    // features, so its intrinsics become calls (the pass ran 7× slower).
    #[inline(always)]
    unsafe fn lanes<S: Simd>(
        k: &SiluConsts<S>,
        yp: *mut f32,
        dp: Option<*mut f32>,
        bp: Option<*const f32>,
    ) {
        let z = match bp {
            Some(bp) => S::add(S::load(yp), S::load(bp)),
            None => S::load(yp),
        };
        let q = silu_denominator::<S>(z, k);
        S::store(yp, S::div(z, q));
        if let Some(dp) = dp {
            let s = S::div(k.one, q);
            S::store(dp, S::mul(s, S::fmadd(z, S::sub(k.one, s), k.one)));
        }
    }
    for r in 0..y.len() / n {
        let yr = y.as_mut_ptr().add(r * n);
        let dr = d.as_deref_mut().map(|d| d.as_mut_ptr().add(r * n));
        for v in 0..full {
            let o = v * S::W;
            lanes(
                &k,
                yr.add(o),
                dr.map(|p| p.add(o)),
                bias.map(|b| b.as_ptr().add(o)),
            );
        }
        if tail > 0 {
            let o = full * S::W;
            let (mut yt, mut dt, mut bt) = ([0.0f32; 16], [0.0f32; 16], [0.0f32; 16]);
            yt[..tail].copy_from_slice(std::slice::from_raw_parts(yr.add(o), tail));
            let btp = bias.map(|b| {
                bt[..tail].copy_from_slice(&b[o..]);
                bt.as_ptr()
            });
            let dtp = dr.map(|_| dt.as_mut_ptr());
            lanes(&k, yt.as_mut_ptr(), dtp, btp);
            std::slice::from_raw_parts_mut(yr.add(o), tail).copy_from_slice(&yt[..tail]);
            if let Some(p) = dr {
                std::slice::from_raw_parts_mut(p.add(o), tail).copy_from_slice(&dt[..tail]);
            }
        }
    }
}

/// `tanh x = 2 / (1 + e⁻²ˣ) − 1` (a true division: `2s − 1` near 0 would double a
/// reciprocal's error).
#[inline(always)]
pub(in crate::model::kernel) unsafe fn tanh<S: Simd>(x: S::V) -> S::V {
    let e = exp_signed::<S, false>(S::mul(x, S::splat(-2.0)));
    let s = S::div(S::splat(2.0), S::add(e, S::splat(1.0)));
    S::sub(s, S::splat(1.0))
}

#[cfg(test)]
pub(in crate::model::kernel) mod tests {
    use super::*;

    /// `f` applied to `xs` in vectors of `S` (the caller has `S`'s features).
    #[inline(always)]
    pub(in crate::model::kernel) unsafe fn eval<S: Simd>(
        xs: &[f32],
        f: impl Fn(S::V) -> S::V,
    ) -> Vec<f32> {
        let w = S::W;
        let mut v = vec![0.0f32; w];
        let mut out = Vec::with_capacity(xs.len());
        for c in xs.chunks(w) {
            v.iter_mut().for_each(|x| *x = 0.0);
            v[..c.len()].copy_from_slice(c);
            let mut o = vec![0.0f32; w];
            S::store(o.as_mut_ptr(), f(S::load(v.as_ptr())));
            out.extend_from_slice(&o[..c.len()]);
        }
        out
    }

    /// The vector `exp`, SiLU and tanh of `S` against f64 references (the caller has
    /// `S`'s features): within a few ulp (SiLU and tanh within 5e-7 of `1 + |f(x)|`), the
    /// folded `e⁻ˣ` giving the bits of `eˣ` at `−x` (also at ±0, the clamps and ±∞), and
    /// SiLU at ±∞ and ±10³⁰.
    #[inline(always)]
    pub(in crate::model::kernel) unsafe fn check_activations<S: Simd>() {
        let xs: Vec<f32> = (0..200_000).map(|i| -100.0 + i as f32 * 0.001).collect();
        let mut edge = xs.clone();
        edge.extend([
            0.0,
            -0.0,
            87.5,
            -88.5,
            1e30,
            -1e30,
            f32::INFINITY,
            -f32::INFINITY,
        ]);
        let a = eval::<S>(&edge, |v| exp_signed::<S, true>(v));
        let b = eval::<S>(&edge, |v| exp_signed::<S, false>(S::sub(S::splat(0.0), v)));
        for ((x, a), b) in edge.iter().zip(&a).zip(&b) {
            assert_eq!(a.to_bits(), b.to_bits(), "e^-x at {x}: {a} vs {b}");
        }
        let e = eval::<S>(&xs, |v| exp_signed::<S, false>(v));
        let s = eval::<S>(&xs, |v| silu::<S>(v));
        let t = eval::<S>(&xs, |v| tanh::<S>(v));
        for (i, &x) in xs.iter().enumerate() {
            let xd = x as f64;
            let want = xd.clamp(-87.0, 88.0).exp();
            assert!(
                ((e[i] as f64 - want) / want).abs() < 4e-7,
                "exp({x}) = {}, want {want}",
                e[i]
            );
            let want = xd / (1.0 + (-xd).exp());
            assert!(
                (s[i] as f64 - want).abs() < 5e-7 * (1.0 + want.abs()),
                "silu({x}) = {}, want {want}",
                s[i]
            );
            assert!(
                (t[i] as f64 - xd.tanh()).abs() < 5e-7,
                "tanh({x}) = {}",
                t[i]
            );
        }
        let big = [f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30];
        let s = eval::<S>(&big, |v| silu::<S>(v));
        assert_eq!(s[0], f32::INFINITY);
        assert_eq!(s[2], 1e30);
        assert!(s[1] <= 0.0 && s[3] <= 0.0 && s[3] > -1e-6, "{s:?}");
    }

    /// [`silu_rows_simd`] of `S` (the caller has `S`'s features) on rows of every width from 1
    /// to 41 (whole vectors and padded tails) and 200: the values are [`silu_with`]'s
    /// bits at `y + bias` with or without the derivative, and without a bias on the
    /// added values as one flat row; the derivative is within
    /// 1e-6 of f64's `σ(z)·(1 + z·(1 − σ(z)))`. Returns every width's values and
    /// derivatives, for comparing builds bit for bit.
    #[inline(always)]
    pub(in crate::model::kernel) unsafe fn check_silu_rows<S: Simd>() -> Vec<f32> {
        let mut all = Vec::new();
        for n in (1..=41).chain([200]) {
            let rows = 5;
            let bias: Vec<f32> = (0..n).map(|j| (j as f32 * 0.37).sin()).collect();
            let y0: Vec<f32> = (0..rows * n)
                .map(|i| match i % 53 {
                    0 => 95.0,
                    1 => -95.0,
                    2 => 0.0,
                    _ => ((i * 7919) % 2001) as f32 * 0.012 - 12.0,
                })
                .collect();
            let z: Vec<f32> = y0
                .iter()
                .enumerate()
                .map(|(i, v)| v + bias[i % n])
                .collect();
            let (mut y, mut d) = (y0.clone(), vec![f32::NAN; rows * n]);
            silu_rows_simd::<S>(&mut y, Some(&mut d), Some(&bias));
            let mut plain = y0.clone();
            silu_rows_simd::<S>(&mut plain, None, Some(&bias));
            let mut flat = z.clone();
            silu_rows_simd::<S>(&mut flat, None, None);
            let want = eval::<S>(&z, |v| silu::<S>(v));
            for i in 0..rows * n {
                assert_eq!(
                    y[i].to_bits(),
                    want[i].to_bits(),
                    "width {n} value at {}",
                    z[i]
                );
                assert_eq!(plain[i].to_bits(), y[i].to_bits(), "width {n} without d");
                assert_eq!(flat[i].to_bits(), y[i].to_bits(), "width {n} flat");
                let zd = z[i] as f64;
                let sg = 1.0 / (1.0 + (-zd).exp());
                let dd = sg * (1.0 + zd * (1.0 - sg));
                assert!(
                    (d[i] as f64 - dd).abs() < 1e-6,
                    "width {n} d({zd}) = {}, want {dd}",
                    d[i]
                );
            }
            all.extend(y);
            all.extend(d);
        }
        all
    }
}
