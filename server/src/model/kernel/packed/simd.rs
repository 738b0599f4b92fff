//! The packed forward pass written once over a vector type ([`Simd`]): the input and output
//! transposes of a row block, the register-blocked micro-kernel and the activation pass
//! over a block's outputs. `avx2.rs` and `avx512.rs` instantiate
//! [`PackedNets::forward_simd`] with their vector type (`kernel::vector`) inside a
//! `#[target_feature]` function; every function here is `#[inline(always)]`, so it is
//! compiled into that function with its features (and the intrinsics inline).
//!
//! Both builds do the same operations in the same order per lane, so they give the same
//! bits wherever they both run.

use foresight_proto::Activation;

use super::{PackedNets, GROUP_ROWS, MAX_WIDTH, NB, RB_MAX};
use crate::model::kernel::head::Decode;
use crate::model::kernel::mlp::Mlp;
use crate::model::kernel::vector::{silu_with, tanh, SiluConsts, Simd};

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
