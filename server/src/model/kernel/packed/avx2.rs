//! The AVX2 + FMA forward pass of [`PackedNets`]: the packing and row blocks of the
//! AVX-512 kernel, with 8-lane vectors and micro-kernels sized for 16 `ymm` registers
//! (2 row vectors × 6 columns, or 1 row vector × 12 columns), the activation fused into
//! their epilogue, and the 8-lane `exp`, SiLU and tanh they use.

use std::arch::x86_64::*;

use foresight_proto::Activation;

use super::{PackedNets, MAX_WIDTH, NB, RB};
use crate::model::kernel::head::Decode;
use crate::model::kernel::mlp::Mlp;

/// Lanes of one `ymm` vector.
const L: usize = 8;

impl PackedNets {
    /// [`PackedNets::forward`] on AVX2 + FMA.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA, `self` is ready and packed from the members `net`
    /// belongs to (at index `k`), `x` holds `rows × in` and `out` `rows × out` values, and
    /// `dec` (if any) decodes `out / 2` values.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn forward_avx2(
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
            // Input block, feature-major; the lanes past `nr` up to the next whole vector
            // are zero (computed, never stored), the vectors past them are not touched.
            let lanes = nr.div_ceil(L) * L;
            let xt = buf(0);
            for f in 0..din {
                for r in 0..lanes {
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
                layer_avx2(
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
                // Inlined here, so the lane loops are compiled for AVX2 too. Vectors no
                // row of the block uses were never written: zero them so that every lane
                // decoded is defined (lanes are independent and those are not stored).
                if lanes < RB {
                    for c in 0..dout {
                        std::ptr::write_bytes(yt.add(c * RB + lanes), 0, RB - lanes);
                    }
                }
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
/// b[c])` for the `nr ≤ RB` rows of the block, in whole 8-row vectors: pairs of vectors
/// through the 2 × 6 micro-kernel (two calls per 12-column weight block), a last odd
/// vector through the 1 × 12 one. Both compute every output as the same FMA chain in its
/// own lane, so a row's result does not depend on which kernel ran it.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn layer_avx2(
    nr: usize,
    k: usize,
    n: usize,
    x: *const f32,
    w: *const f32,
    bias: *const f32,
    act: Activation,
    y: *mut f32,
) {
    let nv = nr.div_ceil(L);
    let mut c0 = 0;
    while c0 < n {
        let nc = (n - c0).min(NB);
        let (wb, bb, yb) = (w.add(c0 * k), bias.add(c0), y.add(c0 * RB));
        let mut v = 0;
        while v + 2 <= nv {
            let (xv, yv) = (x.add(v * L), yb.add(v * L));
            let mut h = 0;
            while h < nc {
                let hc = (nc - h).min(NB / 2);
                macro_rules! go2 {
                    ($($nc:literal)*) => {
                        match hc {
                            $($nc => micro_avx2::<2, $nc>(
                                k, xv, wb.add(h), bb.add(h), act, yv.add(h * RB)
                            ),)*
                            _ => unreachable!(),
                        }
                    };
                }
                go2!(1 2 3 4 5 6);
                h += hc;
            }
            v += 2;
        }
        if v < nv {
            let (xv, yv) = (x.add(v * L), yb.add(v * L));
            macro_rules! go1 {
                ($($nc:literal)*) => {
                    match nc {
                        $($nc => micro_avx2::<1, $nc>(k, xv, wb, bb, act, yv),)*
                        _ => unreachable!(),
                    }
                };
            }
            go1!(1 2 3 4 5 6 7 8 9 10 11 12);
        }
        c0 += nc;
    }
}

/// `RV` row vectors (8 rows each) × `NC` columns of a weight block (row stride [`NB`]):
/// `RV·NC` ymm accumulators initialised with the bias; per `kk`, `RV` contiguous loads of
/// the block's inputs and `NC` broadcasts of the weights at constant offsets, `RV·NC`
/// FMAs (for `RV = 2, NC = 6`: 12 accumulators, 8 loads per 12 FMAs, FMA-bound on two
/// FMA pipes with ten or more independent chains). Then the activation in registers and
/// contiguous stores, feature-major.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn micro_avx2<const RV: usize, const NC: usize>(
    k: usize,
    x: *const f32,
    w: *const f32,
    bias: *const f32,
    act: Activation,
    y: *mut f32,
) {
    let mut acc = [[_mm256_setzero_ps(); RV]; NC];
    for (c, a) in acc.iter_mut().enumerate() {
        let b = _mm256_set1_ps(*bias.add(c));
        for v in a.iter_mut() {
            *v = b;
        }
    }
    let (mut xp, mut wp) = (x, w);
    for _ in 0..k {
        let mut xv = [_mm256_setzero_ps(); RV];
        for (v, xr) in xv.iter_mut().enumerate() {
            *xr = _mm256_loadu_ps(xp.add(L * v));
        }
        for (c, a) in acc.iter_mut().enumerate() {
            let wv = _mm256_broadcast_ss(&*wp.add(c));
            for v in 0..RV {
                a[v] = _mm256_fmadd_ps(xv[v], wv, a[v]);
            }
        }
        xp = xp.add(RB);
        wp = wp.add(NB);
    }
    match act {
        Activation::Identity => {}
        Activation::Silu => acc.iter_mut().flatten().for_each(|v| *v = silu_avx2(*v)),
        Activation::Relu => acc
            .iter_mut()
            .flatten()
            .for_each(|v| *v = _mm256_max_ps(*v, _mm256_setzero_ps())),
        Activation::Tanh => acc.iter_mut().flatten().for_each(|v| *v = tanh_avx2(*v)),
    }
    for (c, a) in acc.iter().enumerate() {
        for (v, &val) in a.iter().enumerate() {
            _mm256_storeu_ps(y.add(c * RB + L * v), val);
        }
    }
}

/// `eˣ` (`NEG = false`) or `e⁻ˣ` (`NEG = true`) of 8 lanes: the computation of the
/// AVX-512 kernel's exponential (clamp to `[-87, 88]`, `n` rounded by the 1.5·2²³ trick,
/// two-constant Cody–Waite, degree-4 `q`), with `2ⁿ` built in the exponent field from the
/// low bits of the rounding sum instead of `vscalefps` (exact for the clamped range, so
/// the product rounds once, as `vscalefps` does). With `NEG` it works on `−r` throughout,
/// as there, giving the bits of `eˣ` at `−x`.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn exp_signed_avx2<const NEG: bool>(x: __m256) -> __m256 {
    let c = _mm256_set1_ps;
    macro_rules! fma {
        ($neg:expr; $a:expr, $b:expr, $c:expr) => {
            if $neg {
                _mm256_fnmadd_ps($a, $b, $c)
            } else {
                _mm256_fmadd_ps($a, $b, $c)
            }
        };
    }
    let (lo, hi) = if NEG { (-88.0, 87.0) } else { (-87.0, 88.0) };
    let x = _mm256_min_ps(_mm256_max_ps(x, c(lo)), c(hi));
    let t = fma!(NEG; x, c(std::f32::consts::LOG2_E), c(12_582_912.0));
    let n = _mm256_sub_ps(t, c(12_582_912.0));
    let r = fma!(!NEG; n, c(0.693_359_4), x);
    let r = fma!(!NEG; n, c(-2.121_944_4e-4), r);
    let mut q = fma!(NEG; c(8.363_346e-3), r, c(4.187_685_6e-2));
    q = fma!(NEG; q, r, c(0.166_665_76));
    q = fma!(NEG; q, r, c(0.499_993_65));
    q = fma!(NEG; q, r, c(1.0));
    // `t = 1.5·2²³ + n` holds `n` in its low mantissa bits; `n + 127 ∈ [1, 254]`.
    let pow2n = _mm256_castsi256_ps(_mm256_slli_epi32(
        _mm256_add_epi32(_mm256_castps_si256(t), _mm256_set1_epi32(127)),
        23,
    ));
    _mm256_mul_ps(fma!(NEG; q, r, c(1.0)), pow2n)
}

/// `eˣ` of 8 lanes ([`exp_signed_avx2`]).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn exp_avx2(x: __m256) -> __m256 {
    exp_signed_avx2::<false>(x)
}

/// `1 / d` of 8 lanes: `vrcpps` (12 bits) and one Newton step (relative error ≈ 2⁻²²).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn recip_avx2(d: __m256) -> __m256 {
    let y = _mm256_rcp_ps(d);
    _mm256_mul_ps(y, _mm256_fnmadd_ps(d, y, _mm256_set1_ps(2.0)))
}

/// `x·σ(x) = x / (1 + e⁻ˣ)` of 8 lanes. `e⁻ˣ` is taken at `max(x, −87)`, so that
/// `1 + e⁻ˣ` stays below 2¹²⁶ and `vrcpps` (which flushes subnormal results to zero)
/// keeps `x·σ(x)` from becoming `−∞·0`; the change is below 10⁻³⁵.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn silu_avx2(x: __m256) -> __m256 {
    let e = exp_signed_avx2::<true>(_mm256_max_ps(x, _mm256_set1_ps(-87.0)));
    _mm256_mul_ps(x, recip_avx2(_mm256_add_ps(e, _mm256_set1_ps(1.0))))
}

/// `tanh x = 2 / (1 + e⁻²ˣ) − 1` of 8 lanes (a true division: `2s − 1` near 0 would
/// double the reciprocal's error).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn tanh_avx2(x: __m256) -> __m256 {
    let e = exp_avx2(_mm256_mul_ps(x, _mm256_set1_ps(-2.0)));
    let s = _mm256_div_ps(_mm256_set1_ps(2.0), _mm256_add_ps(e, _mm256_set1_ps(1.0)));
    _mm256_sub_ps(s, _mm256_set1_ps(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::kernel::dispatch::Isa;

    /// The vector `exp`, SiLU and tanh of the AVX2 kernel's store stage against f64
    /// references, on CPUs with AVX2 + FMA.
    #[test]
    fn fused_activations_are_accurate() {
        if Isa::detect() < Isa::Avx2 {
            return;
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn eval(xs: &[f32], f: unsafe fn(__m256) -> __m256) -> Vec<f32> {
            xs.chunks(8)
                .flat_map(|c| {
                    let mut v = [0.0f32; 8];
                    v[..c.len()].copy_from_slice(c);
                    let mut out = [0.0f32; 8];
                    _mm256_storeu_ps(out.as_mut_ptr(), f(_mm256_loadu_ps(v.as_ptr())));
                    out[..c.len()].to_vec()
                })
                .collect()
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn exp_neg(x: __m256) -> __m256 {
            exp_signed_avx2::<true>(x)
        }
        #[target_feature(enable = "avx2,fma")]
        unsafe fn exp_of_neg(x: __m256) -> __m256 {
            exp_avx2(_mm256_sub_ps(_mm256_setzero_ps(), x))
        }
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
        // SAFETY: the CPU has the features.
        let (a, b) = unsafe { (eval(&edge, exp_neg), eval(&edge, exp_of_neg)) };
        for ((x, a), b) in edge.iter().zip(&a).zip(&b) {
            assert_eq!(a.to_bits(), b.to_bits(), "e^-x at {x}: {a} vs {b}");
        }
        // SAFETY: the CPU has the features.
        let (e, s, t) = unsafe {
            (
                eval(&xs, exp_avx2),
                eval(&xs, silu_avx2),
                eval(&xs, tanh_avx2),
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
        let s = unsafe { eval(&big, silu_avx2) };
        assert_eq!(s[0], f32::INFINITY);
        // `vrcpps` + one Newton step is within an ulp or two of 1 at 1.
        assert!((s[2] / 1e30 - 1.0).abs() < 2e-7, "{s:?}");
        assert!(s[1] <= 0.0 && s[3] <= 0.0 && s[3] > -1e-6, "{s:?}");
    }
}
