//! The AVX-512F + FMA forward pass of [`PackedNets`]: a register-blocked micro-kernel of
//! 2 row vectors × 12 output columns with the activation fused into its epilogue, and the
//! 16-lane `exp`, SiLU and tanh it uses.

use std::arch::x86_64::*;

use foresight_proto::Activation;

use super::{PackedNets, MAX_WIDTH, NB, RB};
use crate::model::kernel::head::Decode;
use crate::model::kernel::mlp::Mlp;

impl PackedNets {
    /// [`PackedNets::forward`] on AVX-512F + FMA.
    ///
    /// # Safety
    /// The CPU has AVX-512F and FMA, `self` is ready and packed from the members `net`
    /// belongs to (at index `k`), `x` holds `rows × in` and `out` `rows × out` values, and
    /// `dec` (if any) decodes `out / 2` values.
    #[target_feature(enable = "avx512f,fma")]
    pub(super) unsafe fn forward_avx512(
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
        let mut bufs = std::mem::MaybeUninit::<[[f32; RB * MAX_WIDTH]; 2]>::uninit();
        let base = bufs.as_mut_ptr() as *mut f32;
        let buf = |i: usize| base.add(i * RB * MAX_WIDTH);
        let mut r0 = 0;
        while r0 < rows {
            let nr = (rows - r0).min(RB);
            // Input block, feature-major; the lanes past `nr` are zero (computed, never
            // stored).
            let xt = buf(0);
            for f in 0..din {
                for r in 0..RB {
                    *xt.add(f * RB + r) = if r < nr {
                        *x.get_unchecked((r0 + r) * din + f)
                    } else {
                        0.0
                    };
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
                layer_avx512(
                    nr,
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
            let yt = buf(src);
            if let Some(d) = dec {
                // Inlined here, so the lane loops are compiled for AVX-512 too.
                d.decode_lanes(std::slice::from_raw_parts_mut(yt, dout * RB), RB);
            }
            for r in 0..nr {
                let row = out.get_unchecked_mut((r0 + r) * dout..(r0 + r + 1) * dout);
                for (c, v) in row.iter_mut().enumerate() {
                    *v = *yt.add(c * RB + r);
                }
            }
            r0 += nr;
        }
    }
}

/// One layer on one feature-major block: `y[c·RB + r] = act(Σ_kk x[kk·RB + r]·w[c, kk] +
/// b[c])` for the `nr ≤ RB` rows of the block (one or two row vectors; all 16 lanes of a
/// vector are computed), in blocks of [`NB`] columns.
#[target_feature(enable = "avx512f,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn layer_avx512(
    nr: usize,
    k: usize,
    n: usize,
    x: *const f32,
    w: *const f32,
    bias: *const f32,
    act: Activation,
    y: *mut f32,
) {
    let two = nr > 16;
    let mut c0 = 0;
    while c0 < n {
        let nc = (n - c0).min(NB);
        let (wb, bb, yb) = (w.add(c0 * k), bias.add(c0), y.add(c0 * RB));
        macro_rules! go {
            ($($nc:literal)*) => {
                match (nc, two) {
                    $(($nc, true) => micro_avx512::<2, $nc>(k, x, wb, bb, act, yb),
                      ($nc, false) => micro_avx512::<1, $nc>(k, x, wb, bb, act, yb),)*
                    _ => unreachable!(),
                }
            };
        }
        go!(1 2 3 4 5 6 7 8 9 10 11 12);
        c0 += nc;
    }
}

/// `RV` row vectors (16 rows each) × `NC ≤ NB` columns: `RV·NC` zmm accumulators
/// initialised with the bias; per `kk`, `RV` contiguous loads of the block's inputs and
/// `NC` broadcasts of the weights at constant offsets (no address arithmetic), `RV·NC`
/// FMAs (FMA-bound for `RV = 2, NC = 12`: 24 accumulators, 14 loads per 24 FMAs). Then
/// the activation in registers ([`silu_avx512`]) and contiguous stores, feature-major.
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn micro_avx512<const RV: usize, const NC: usize>(
    k: usize,
    x: *const f32,
    w: *const f32,
    bias: *const f32,
    act: Activation,
    y: *mut f32,
) {
    let mut acc = [[_mm512_setzero_ps(); RV]; NC];
    for (c, a) in acc.iter_mut().enumerate() {
        let b = _mm512_set1_ps(*bias.add(c));
        for v in a.iter_mut() {
            *v = b;
        }
    }
    let (mut xp, mut wp) = (x, w);
    for _ in 0..k {
        let mut xv = [_mm512_setzero_ps(); RV];
        for (v, xr) in xv.iter_mut().enumerate() {
            *xr = _mm512_loadu_ps(xp.add(16 * v));
        }
        for (c, a) in acc.iter_mut().enumerate() {
            let wv = _mm512_set1_ps(*wp.add(c));
            for v in 0..RV {
                a[v] = _mm512_fmadd_ps(xv[v], wv, a[v]);
            }
        }
        xp = xp.add(RB);
        wp = wp.add(NB);
    }
    match act {
        Activation::Identity => {}
        Activation::Silu => acc.iter_mut().flatten().for_each(|v| *v = silu_avx512(*v)),
        Activation::Relu => acc
            .iter_mut()
            .flatten()
            .for_each(|v| *v = _mm512_max_ps(*v, _mm512_setzero_ps())),
        Activation::Tanh => acc.iter_mut().flatten().for_each(|v| *v = tanh_avx512(*v)),
    }
    for (c, a) in acc.iter().enumerate() {
        for (v, &val) in a.iter().enumerate() {
            _mm512_storeu_ps(y.add(c * RB + 16 * v), val);
        }
    }
}

/// `eˣ` of 16 lanes for the fused activations: `x` clamped to `[-87, 88]` like
/// [`exp_approx`], `x = n·ln 2 + r` with `n` rounded to nearest by the 1.5·2²³ trick and
/// `r` by two-constant Cody–Waite, `eʳ = 1 + r·q(r)` with a degree-4 near-minimax `q`
/// (relative error ≈ 2e-7 in single precision, a few ulp), and `vscalefps` for `2ⁿ`.
/// Twelve vector operations, against sixteen for the Cephes form of [`exp_approx`].
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn exp_avx512(x: __m512) -> __m512 {
    exp_signed_avx512::<false>(x)
}

/// `e⁻ˣ` of 16 lanes: [`exp_avx512`] of `−x` with the negation folded in (see
/// [`exp_signed_avx512`]): the same bits, one instruction fewer (SiLU's epilogue runs it
/// once per accumulator).
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn exp_neg_avx512(x: __m512) -> __m512 {
    exp_signed_avx512::<true>(x)
}

/// `eˣ` (`NEG = false`) or `e⁻ˣ` (`NEG = true`), the computation of [`exp_avx512`]. With
/// `NEG` it works on `y = −r` throughout: the clamp bounds are mirrored and every `fmadd`
/// on the reduced argument becomes an `fnmadd` (and the reduction's `fnmadd`s `fmadd`s).
/// Each operation then rounds the negated value of the `eˣ` one at `−x`, so both give the
/// same bits (tested).
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn exp_signed_avx512<const NEG: bool>(x: __m512) -> __m512 {
    let c = _mm512_set1_ps;
    // `fma!(neg; a, b, c)`: `−(a·b) + c` when `neg`, else `a·b + c`. The polynomial in the
    // reduced argument uses `neg = NEG`, the Cody–Waite reduction the opposite.
    macro_rules! fma {
        ($neg:expr; $a:expr, $b:expr, $c:expr) => {
            if $neg {
                _mm512_fnmadd_ps($a, $b, $c)
            } else {
                _mm512_fmadd_ps($a, $b, $c)
            }
        };
    }
    let (lo, hi) = if NEG { (-88.0, 87.0) } else { (-87.0, 88.0) };
    let x = _mm512_min_ps(_mm512_max_ps(x, c(lo)), c(hi));
    let t = fma!(NEG; x, c(std::f32::consts::LOG2_E), c(12_582_912.0));
    let n = _mm512_sub_ps(t, c(12_582_912.0));
    let r = fma!(!NEG; n, c(0.693_359_4), x);
    let r = fma!(!NEG; n, c(-2.121_944_4e-4), r);
    let mut q = fma!(NEG; c(8.363_346e-3), r, c(4.187_685_6e-2));
    q = fma!(NEG; q, r, c(0.166_665_76));
    q = fma!(NEG; q, r, c(0.499_993_65));
    q = fma!(NEG; q, r, c(1.0));
    _mm512_scalef_ps(fma!(NEG; q, r, c(1.0)), n)
}

/// `1 / d` of 16 lanes: `vrcp14ps` and one Newton step (relative error ≈ 2⁻²⁷).
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn recip_avx512(d: __m512) -> __m512 {
    let y = _mm512_rcp14_ps(d);
    _mm512_mul_ps(y, _mm512_fnmadd_ps(d, y, _mm512_set1_ps(2.0)))
}

/// `x·σ(x) = x / (1 + e⁻ˣ)` of 16 lanes ([`exp_avx512`], [`recip_avx512`]); agrees with
/// the scalar SiLU of [`activate`] to a few ulp.
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn silu_avx512(x: __m512) -> __m512 {
    let e = exp_neg_avx512(x);
    _mm512_mul_ps(x, recip_avx512(_mm512_add_ps(e, _mm512_set1_ps(1.0))))
}

/// `tanh x = 2 / (1 + e⁻²ˣ) − 1` of 16 lanes, as [`activate`] computes it.
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn tanh_avx512(x: __m512) -> __m512 {
    let e = exp_avx512(_mm512_mul_ps(x, _mm512_set1_ps(-2.0)));
    let s = recip_avx512(_mm512_add_ps(e, _mm512_set1_ps(1.0)));
    _mm512_fmsub_ps(s, _mm512_set1_ps(2.0), _mm512_set1_ps(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::kernel::dispatch::Isa;

    /// The vector `exp`, SiLU and tanh of the packed kernel's store stage against f64
    /// references, on CPUs with AVX-512F + FMA.
    #[test]
    fn fused_activations_are_accurate() {
        if Isa::detect() == Isa::Avx512 {
            #[target_feature(enable = "avx512f,fma")]
            unsafe fn eval(xs: &[f32], f: unsafe fn(__m512) -> __m512) -> Vec<f32> {
                xs.chunks(16)
                    .flat_map(|c| {
                        let mut v = [0.0f32; 16];
                        v[..c.len()].copy_from_slice(c);
                        let mut out = [0.0f32; 16];
                        _mm512_storeu_ps(out.as_mut_ptr(), f(_mm512_loadu_ps(v.as_ptr())));
                        out[..c.len()].to_vec()
                    })
                    .collect()
            }
            let xs: Vec<f32> = (0..200_000).map(|i| -100.0 + i as f32 * 0.001).collect();
            // The folded e⁻ˣ gives the bits of eˣ at −x (also ±0, the clamps, ±∞).
            #[target_feature(enable = "avx512f,fma")]
            unsafe fn exp_of_neg(x: __m512) -> __m512 {
                exp_avx512(_mm512_sub_ps(_mm512_setzero_ps(), x))
            }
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
            // SAFETY: the CPU has the features.
            let (a, b) = unsafe { (eval(&edge, exp_neg_avx512), eval(&edge, exp_of_neg)) };
            for ((x, a), b) in edge.iter().zip(&a).zip(&b) {
                assert_eq!(a.to_bits(), b.to_bits(), "e^-x at {x}: {a} vs {b}");
            }
            // SAFETY: the CPU has the features.
            let (e, s, t) = unsafe {
                (
                    eval(&xs, exp_avx512),
                    eval(&xs, silu_avx512),
                    eval(&xs, tanh_avx512),
                )
            };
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
            // SAFETY: as above.
            let s = unsafe { eval(&big, silu_avx512) };
            assert_eq!(s[0], f32::INFINITY);
            assert_eq!(s[2], 1e30);
            assert!(s[1] <= 0.0 && s[3] <= 0.0 && s[3] > -1e-6, "{s:?}");
        }
    }
}
