//! The packed forward pass written once over a vector type ([`Simd`]): the input and output
//! transposes of a row block, the register-blocked micro-kernel, the activation pass over a
//! block's outputs, and the vector `exp`, SiLU and tanh. `avx2.rs` and `avx512.rs`
//! implement [`Simd`] with their intrinsics and instantiate [`PackedNets::forward_simd`]
//! inside a `#[target_feature]` function; every function here is `#[inline(always)]`, so it
//! is compiled into that function with its features (and the intrinsics inline).
//!
//! Both builds do the same operations in the same order per lane, so they give the same
//! bits wherever they both run.

use foresight_proto::Activation;

use super::{PackedNets, GROUP_ROWS, MAX_WIDTH, NB, RB_MAX};
use crate::model::kernel::head::Decode;
use crate::model::kernel::mlp::Mlp;

/// One vector instruction set for the packed kernel: an `f32` vector of [`Simd::W`] lanes
/// and the operations the kernel uses, each one instruction.
///
/// # Safety
/// The methods may only be called where the CPU has the implementation's features (inside
/// the `#[target_feature]` function of its kernel).
pub(super) unsafe trait Simd {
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
pub(super) unsafe fn exp_signed<S: Simd, const NEG: bool>(x: S::V) -> S::V {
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
pub(super) struct SiluConsts<S: Simd> {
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
    pub(super) unsafe fn new() -> Self {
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
pub(super) unsafe fn silu<S: Simd>(x: S::V) -> S::V {
    silu_with::<S>(x, &SiluConsts::new())
}

/// `x·σ(x) = x / (1 + e⁻ˣ)`: thirteen instructions, as every one costs an FMA slot on the
/// narrower cores. `e⁻ʸ` at `y = clamp(x, −87, 87)` with a single-constant reduction
/// `w = y + n·ln 2` (one rounding with FMA; relative error of `e⁻ʸ` below `|n|·2⁻²⁸`),
/// `1 + e⁻ʸ` in one multiply-add with `2ⁿ`, and a true division (pipelined apart from the
/// multiply-adds, and correctly rounded). Beyond the clamp `1 + e⁻ʸ` is 1 (x > 87) or
/// `e⁸⁷` (x < −87, where `x·σ(x)` is below 10⁻³⁵ anyway).
#[inline(always)]
pub(super) unsafe fn silu_with<S: Simd>(x: S::V, k: &SiluConsts<S>) -> S::V {
    let y = S::min(S::max(x, k.neg_bound), k.bound);
    // t = −y·log₂e rounded, plus the bias: e⁻ʸ = 2ⁿ·e^(−w), w = y + n·ln 2.
    let t = S::fnmadd(y, k.log2e, k.round);
    let n = S::sub(t, k.round);
    let w = S::fmadd(n, k.ln2, y);
    let e = exp_reduced_with::<S, true>(w, &k.q, k.one);
    S::div(x, S::fmadd(e, S::shl23(t), k.one))
}

/// `tanh x = 2 / (1 + e⁻²ˣ) − 1` (a true division: `2s − 1` near 0 would double a
/// reciprocal's error).
#[inline(always)]
pub(super) unsafe fn tanh<S: Simd>(x: S::V) -> S::V {
    let e = exp_signed::<S, false>(S::mul(x, S::splat(-2.0)));
    let s = S::div(S::splat(2.0), S::add(e, S::splat(1.0)));
    S::sub(s, S::splat(1.0))
}

/// `RV` row vectors × `NC ≤ NB` columns of a weight block (row stride [`NB`]): `RV·NC`
/// accumulators initialised with the bias; per `kk`, `RV` contiguous loads of the block's
/// inputs and `NC` broadcasts of the weights at constant offsets, `RV·NC` FMAs; then
/// contiguous stores, feature-major. Every output is the same FMA chain in its own lane
/// whatever `RV` and `NC` are, so a row's result does not depend on which call computed
/// it.
#[inline(always)]
unsafe fn micro<S: Simd, const RB: usize, const RV: usize, const NC: usize>(
    k: usize,
    x: *const f32,
    w: *const f32,
    bias: *const f32,
    y: *mut f32,
) {
    let mut acc = [[S::splat(0.0); RV]; NC];
    for (c, a) in acc.iter_mut().enumerate() {
        let b = S::broadcast(bias.add(c));
        for v in a.iter_mut() {
            *v = b;
        }
    }
    let (mut xp, mut wp) = (x, w);
    for _ in 0..k {
        let mut xv = [S::splat(0.0); RV];
        for (v, xr) in xv.iter_mut().enumerate() {
            *xr = S::load(xp.add(S::W * v));
        }
        for (c, a) in acc.iter_mut().enumerate() {
            let wv = S::broadcast(wp.add(c));
            for v in 0..RV {
                a[v] = S::fmadd(xv[v], wv, a[v]);
            }
        }
        xp = xp.add(RB);
        wp = wp.add(NB);
    }
    for (c, a) in acc.iter().enumerate() {
        for (v, &val) in a.iter().enumerate() {
            S::store(y.add(c * RB + S::W * v), val);
        }
    }
}

/// How the `nr ≤ RB` rows of a block are covered: `full` whole vectors of `S`, then
/// (if `half`) one vector of `S::Half` when the last rows fill at most half a vector.
#[inline(always)]
fn cover<S: Simd>(nr: usize) -> (usize, bool) {
    let rem = nr % S::W;
    if rem == 0 {
        (nr / S::W, false)
    } else if rem <= S::W / 2 {
        (nr / S::W, true)
    } else {
        (nr / S::W + 1, false)
    }
}

/// Lanes of a block of `nr` rows that [`layer`] computes (a multiple of `S::W / 2`).
#[inline(always)]
fn lanes<S: Simd>(nr: usize) -> usize {
    let (full, half) = cover::<S>(nr);
    full * S::W + if half { S::W / 2 } else { 0 }
}

/// One layer on a group of `rows` rows held as consecutive feature-major blocks of `RB`
/// rows (block `b`'s inputs at `x + b·RB·k`, `x[kk·RB + r]`; its outputs likewise at
/// `y + b·RB·n`): `y[c·RB + r] = act(Σ_kk x[kk·RB + r]·w[c, kk] + b[c])`. Each weight
/// block of [`NB`] columns is read against every block of the group before the next one,
/// so a call streams a layer's weights once per group rather than once per block (which
/// matters once a member's weights outgrow L2). In each block ([`cover`]), pairs of
/// vectors go through the `2 × PAIR_COLS` micro-kernel, a last odd vector through the
/// `1 × NB` one, and last rows that fill at most half a vector through the `1 × NB` one
/// of `S::Half` (half the work on cores whose wide FMAs are two narrow ones); then the
/// activation ([`activate`]).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn layer<S: Simd, const RB: usize>(
    rows: usize,
    k: usize,
    n: usize,
    x: *const f32,
    w: *const f32,
    bias: *const f32,
    act: Activation,
    y: *mut f32,
) {
    let blocks = rows.div_ceil(RB);
    let block_rows = |b: usize| (rows - b * RB).min(RB);
    let mut c0 = 0;
    while c0 < n {
        let nc = (n - c0).min(NB);
        let (wb, bb) = (w.add(c0 * k), bias.add(c0));
        for b in 0..blocks {
            let (full, half) = cover::<S>(block_rows(b));
            let (xb, yb) = (x.add(b * RB * k), y.add(b * RB * n + c0 * RB));
            let mut v = 0;
            while v + 2 <= full {
                let (xv, yv) = (xb.add(v * S::W), yb.add(v * S::W));
                let mut h = 0;
                while h < nc {
                    let hc = (nc - h).min(S::PAIR_COLS);
                    let (wh, bh, yh) = (wb.add(h), bb.add(h), yv.add(h * RB));
                    macro_rules! go2 {
                        ($($nc:literal)*) => {
                            match hc {
                                $($nc => micro::<S, RB, 2, $nc>(k, xv, wh, bh, yh),)*
                                _ => unreachable!(),
                            }
                        };
                    }
                    go2!(1 2 3 4 5 6 7 8 9 10 11 12);
                    h += hc;
                }
                v += 2;
            }
            macro_rules! go1 {
                ($s:ty; $($nc:literal)*) => {{
                    let (xv, yv) = (xb.add(v * S::W), yb.add(v * S::W));
                    match nc {
                        $($nc => micro::<$s, RB, 1, $nc>(k, xv, wb, bb, yv),)*
                        _ => unreachable!(),
                    }
                }};
            }
            if v < full {
                go1!(S; 1 2 3 4 5 6 7 8 9 10 11 12);
                v += 1;
            }
            if half {
                go1!(S::Half; 1 2 3 4 5 6 7 8 9 10 11 12);
            }
        }
        c0 += nc;
    }
    for b in 0..blocks {
        let (full, half) = cover::<S>(block_rows(b));
        activate::<S, RB>(act, n, full, half, y.add(b * RB * n));
    }
}

/// `act` in place on the `n` outputs of a block computed by [`layer`] (`full` vectors and
/// maybe a half vector per output), in one pass after the products: a stream of
/// independent vectors, throughput-bound, where applying it in the micro-kernel's epilogue
/// left the multiply-add pipes idle for the activation's dependency chains (measured: SiLU
/// took twice the time there). The same operations per lane either way.
#[inline(always)]
unsafe fn activate<S: Simd, const RB: usize>(
    act: Activation,
    n: usize,
    full: usize,
    half: bool,
    y: *mut f32,
) {
    macro_rules! each {
        ($f:ident) => {
            for c in 0..n {
                let row = y.add(c * RB);
                for v in 0..full {
                    let p = row.add(v * S::W);
                    S::store(p, $f::<S>(S::load(p)));
                }
                if half {
                    let p = row.add(full * S::W);
                    S::Half::store(p, $f::<S::Half>(S::Half::load(p)));
                }
            }
        };
    }
    match act {
        Activation::Identity => {}
        // The whole vectors, then the half ones, each with its constants pinned (both sets
        // at once would not fit the register file).
        Activation::Silu => {
            if full > 0 {
                let k = SiluConsts::<S>::new();
                for c in 0..n {
                    let row = y.add(c * RB);
                    for v in 0..full {
                        let p = row.add(v * S::W);
                        S::store(p, silu_with::<S>(S::load(p), &k));
                    }
                }
            }
            if half {
                let k = SiluConsts::<S::Half>::new();
                for c in 0..n {
                    let p = y.add(c * RB + full * S::W);
                    S::Half::store(p, silu_with::<S::Half>(S::Half::load(p), &k));
                }
            }
        }
        Activation::Relu => each!(relu),
        Activation::Tanh => each!(tanh),
    }
}

/// `max(x, 0)`.
#[inline(always)]
unsafe fn relu<S: Simd>(x: S::V) -> S::V {
    S::max(x, S::splat(0.0))
}

impl PackedNets {
    /// [`PackedNets::forward`] on the vector type `S`, in blocks of `RB` rows (a multiple
    /// of two vectors, at most [`RB_MAX`]).
    ///
    /// # Safety
    /// Only inside a function with `S`'s target features; `self` is ready and packed from
    /// the members `net` belongs to (at index `k`), `x` holds `rows × in` and `out`
    /// `rows × out` values, and `dec` (if any) decodes `out / 2` values.
    #[inline(always)]
    pub(super) unsafe fn forward_simd<S: Simd, const RB: usize>(
        &self,
        net: &Mlp,
        k: usize,
        rows: usize,
        x: &[f32],
        out: &mut [f32],
        dec: Option<&Decode<'_>>,
    ) {
        let (din, dout) = (net.in_dim(), net.out_dim());
        let n = net.layers.len();
        const { assert!(RB <= RB_MAX && RB.is_multiple_of(2 * S::W)) };
        const { assert!(GROUP_ROWS.is_multiple_of(RB)) };
        let group = if self.grouped { GROUP_ROWS } else { RB };
        let mut bufs = std::mem::MaybeUninit::<[[f32; GROUP_ROWS * MAX_WIDTH]; 2]>::uninit();
        let base = bufs.as_mut_ptr() as *mut f32;
        let buf = |i: usize| base.add(i * GROUP_ROWS * MAX_WIDTH);
        let mut r0 = 0;
        while r0 < rows {
            let gr = (rows - r0).min(group);
            let blocks = gr.div_ceil(RB);
            // Input blocks, feature-major; the lanes past a block's rows that [`layer`]
            // computes are zero (computed, never stored), the lanes past them are not
            // touched.
            let xt = buf(0);
            for b in 0..blocks {
                let nr = (gr - b * RB).min(RB);
                let lanes = lanes::<S>(nr);
                let (xb, rb0) = (xt.add(b * RB * din), r0 + b * RB);
                for f in 0..din {
                    for r in 0..lanes {
                        *xb.add(f * RB + r) = if r < nr {
                            *x.get_unchecked((rb0 + r) * din + f)
                        } else {
                            0.0
                        };
                    }
                }
            }
            let mut src = 0;
            for (i, l) in net.layers.iter().enumerate() {
                let (w0, b0) = self.offsets[k * self.layers + i];
                let act = if i + 1 < n {
                    l.activation
                } else {
                    Activation::Identity
                };
                layer::<S, RB>(
                    gr,
                    l.in_dim,
                    l.out_dim,
                    buf(src),
                    self.data.as_ptr().add(w0),
                    self.data.as_ptr().add(b0),
                    act,
                    buf(1 - src),
                );
                src = 1 - src;
            }
            for b in 0..blocks {
                let nr = (gr - b * RB).min(RB);
                let lanes = lanes::<S>(nr);
                let yt = buf(src).add(b * RB * dout);
                if let Some(d) = dec {
                    // Inlined here, so the lane loops are compiled with the kernel's
                    // features. Lanes no row of the block uses were never written: zero
                    // them so that every lane decoded is defined (lanes are independent
                    // and those are not stored).
                    if lanes < RB {
                        for c in 0..dout {
                            std::ptr::write_bytes(yt.add(c * RB + lanes), 0, RB - lanes);
                        }
                    }
                    d.decode_lanes(std::slice::from_raw_parts_mut(yt, dout * RB), RB);
                }
                let rb0 = r0 + b * RB;
                for r in 0..nr {
                    let row = out.get_unchecked_mut((rb0 + r) * dout..(rb0 + r + 1) * dout);
                    for (c, v) in row.iter_mut().enumerate() {
                        *v = *yt.add(c * RB + r);
                    }
                }
            }
            r0 += gr;
        }
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// `f` applied to `xs` in vectors of `S` (the caller has `S`'s features).
    #[inline(always)]
    pub(in crate::model::kernel::packed) unsafe fn eval<S: Simd>(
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
    pub(in crate::model::kernel::packed) unsafe fn check_activations<S: Simd>() {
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
}
