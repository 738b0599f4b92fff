//! Branch-free polynomial approximations of `exp`, `ln`, softplus, the sigmoid and the
//! normal quantile, in single precision.
//!
//! `f32::exp` and `f32::ln` are scalar libm calls, which stop a loop from vectorising; these
//! are straight-line arithmetic (polynomials, bit manipulation, selects instead of
//! branches), so loops over slices of them compile to vector code in every build that
//! [`simd_dispatch!`](super::dispatch) makes.

use super::dispatch::simd_dispatch;

/// `eˣ` by range reduction and a degree-6 polynomial (Cephes `expf`), ≤ 2 ulp on
/// `[-87, 88]`, inputs clamped to that range. Branch-free so that loops over slices
/// auto-vectorise.
#[inline(always)]
pub fn exp_approx(x: f32) -> f32 {
    exp_approx_with::<false>(x)
}

/// `a·b + c`, fused (one rounding) when `FMA` — only instantiated with `FMA = true` inside
/// functions compiled with the `fma` target feature, where it is a single instruction.
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// [`exp_approx`] with fused multiply-adds when `FMA` (slightly more accurate, and fewer
/// instructions, in builds that have FMA).
#[inline(always)]
pub fn exp_approx_with<const FMA: bool>(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round x·log2(e) to the nearest integer with the 1.5·2²³ trick; the low mantissa bits
    // of `y` are then the integer itself.
    let y = madd::<FMA>(x, std::f32::consts::LOG2_E, 12_582_912.0);
    let k = (y.to_bits() as i32).wrapping_sub(0x4B40_0000);
    let kf = y - 12_582_912.0;
    let r = madd::<FMA>(kf, -0.693_359_4, x);
    let r = madd::<FMA>(kf, 2.121_944_4e-4, r);
    let mut p = 1.987_569_1e-4f32;
    p = madd::<FMA>(p, r, 1.398_199_9e-3);
    p = madd::<FMA>(p, r, 8.333_452e-3);
    p = madd::<FMA>(p, r, 4.166_579_6e-2);
    p = madd::<FMA>(p, r, 1.666_666_5e-1);
    p = madd::<FMA>(p, r, 0.5);
    let e = madd::<FMA>(p, r * r, r) + 1.0;
    e * f32::from_bits(((k + 127) as u32) << 23)
}

/// Logistic sigmoid through [`exp_approx`].
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_approx(-x))
}

/// `ln(y)` for `y ∈ [1, 2]` (Cephes `logf` polynomial), branch-free.
#[inline(always)]
fn ln_1_to_2(y: f32) -> f32 {
    let big = y > std::f32::consts::SQRT_2;
    let m = if big { 0.5 * y } else { y };
    let e = if big { 1.0f32 } else { 0.0 };
    let x = m - 1.0;
    let z = x * x;
    let mut p = 7.037_683_6e-2f32;
    p = p * x - 1.151_461e-1;
    p = p * x + 1.167_699_9e-1;
    p = p * x - 1.242_014_1e-1;
    p = p * x + 1.424_932_3e-1;
    p = p * x - 1.666_805_8e-1;
    p = p * x + 2.000_071_4e-1;
    p = p * x - 2.499_999_4e-1;
    p = p * x + 0.333_333_3;
    let mut r = x * (z * p);
    r += -2.121_944_4e-4 * e;
    r += -0.5 * z;
    (x + r) + 0.693_359_4 * e
}

/// `ln(1 + eˣ)`, numerically stable, through [`exp_approx`] and a polynomial logarithm
/// (absolute error below 1e-6). Used for the log-variance soft clamp in training and
/// prediction alike.
#[inline(always)]
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + ln_1_to_2(1.0 + exp_approx(-x.abs()))
}

/// `ln(x)` for positive normal `x`: exponent and mantissa split, then the polynomial of
/// `ln` on `[1, 2]` (absolute error below 1e-6 on the mantissa part). Branch-free, so that
/// loops over slices vectorise (unlike `f32::ln`, a scalar libm call).
#[inline(always)]
pub fn ln_approx(x: f32) -> f32 {
    let bits = x.to_bits();
    let e = ((bits >> 23) & 0xff) as i32 - 127;
    let m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    e as f32 * std::f32::consts::LN_2 + ln_1_to_2(m)
}

simd_dispatch! {
    /// [`ln_approx`] of every value, in place, vectorised (the same bits in every build).
    pub fn ln_in_place(x: &mut [f32]) {
        x.iter_mut().for_each(|v| *v = ln_approx(*v));
    }
}

/// The standard normal quantile `Φ⁻¹(u)` for `u ∈ (0, 1)`, as `√2·erfinv(2u − 1)` with
/// Giles' single-precision `erfinv` ("Approximating the erfinv function", GPU Computing
/// Gems, 2011): both polynomial branches are evaluated and one selected, so that the
/// function is branch-free and vectorises. `1 − u` and `1 + (2u − 1)` are formed as
/// `4u(1 − u)`, exact for the dyadic `u` of [`counter_normal`](super::counter_normal).
#[inline(always)]
pub fn normal_quantile(u: f32) -> f32 {
    let (w, p) = quantile_central(u);
    quantile_finish(u, quantile_select(w, p))
}

/// The first half of [`normal_quantile`]: `w = −ln(4u(1 − u))` and the central branch's
/// polynomial `p(w)`, which is the result's `erfinv` part where `w <` [`QUANTILE_TAIL_W`]
/// (all but ≈ 0.34 % of `u`). Split out so that a vector loop can skip the tail branch
/// when no lane needs it (the same bits).
#[inline(always)]
pub(crate) fn quantile_central(u: f32) -> (f32, f32) {
    let w = -ln_approx(4.0 * u * (1.0 - u));
    let c = w - 2.5;
    let mut p = 2.810_226_4e-8f32;
    p = 3.432_739_4e-7 + p * c;
    p = -3.523_387_7e-6 + p * c;
    p = -4.391_506_5e-6 + p * c;
    p = 2.185_808_7e-4 + p * c;
    p = -1.253_725e-3 + p * c;
    p = -4.177_681_6e-3 + p * c;
    p = 2.466_407_3e-1 + p * c;
    p = 1.501_409_4 + p * c;
    (w, p)
}

/// Where [`normal_quantile`] switches to its tail branch.
pub(crate) const QUANTILE_TAIL_W: f32 = 5.0;

/// `p` where `w <` [`QUANTILE_TAIL_W`], else the tail branch's polynomial at `w`.
#[inline(always)]
pub(crate) fn quantile_select(w: f32, p: f32) -> f32 {
    let t = w.max(0.0).sqrt() - 3.0;
    let mut q = -2.002_142_6e-4f32;
    q = 1.009_505_6e-4 + q * t;
    q = 1.349_343_2e-3 + q * t;
    q = -3.673_428_4e-3 + q * t;
    q = 5.739_507_7e-3 + q * t;
    q = -7.622_461_3e-3 + q * t;
    q = 9.438_870_5e-3 + q * t;
    q = 1.001_674 + q * t;
    q = 2.832_976_8 + q * t;
    if w < QUANTILE_TAIL_W {
        p
    } else {
        q
    }
}

/// `√2·r·(2u − 1)`: [`normal_quantile`] from its `erfinv` polynomial `r`.
#[inline(always)]
pub(crate) fn quantile_finish(u: f32, r: f32) -> f32 {
    let x = 2.0 * u - 1.0;
    std::f32::consts::SQRT_2 * r * x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_approx_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let e = exp_approx(x) as f64;
            let t = (x as f64).exp();
            worst = worst.max(((e - t) / t).abs());
            x += 0.0137;
        }
        assert!(worst < 5e-7, "relative error {worst}");
        let mut x = -87.0f32;
        while x < 88.0 {
            let t = (x as f64).exp();
            let e = exp_approx_with::<true>(x) as f64;
            assert!(((e - t) / t).abs() < 5e-7, "fma variant at {x}");
            x += 0.0137;
        }
        assert_eq!(exp_approx(-1000.0), exp_approx(-87.0));
        assert!(exp_approx(1000.0).is_finite());
    }

    #[test]
    fn ln_approx_is_accurate() {
        let mut x = 1e-30f32;
        while x < 1e30 {
            let (a, t) = (ln_approx(x) as f64, (x as f64).ln());
            assert!(
                (a - t).abs() < 2e-6 * (1.0 + t.abs()),
                "ln({x}) = {a}, want {t}"
            );
            x *= 1.0137;
        }
        let mut v: Vec<f32> = (1..1000).map(|i| i as f32 * 0.01).collect();
        let want: Vec<f32> = v.iter().map(|&x| ln_approx(x)).collect();
        ln_in_place(&mut v);
        assert_eq!(v, want, "dispatched build matches the scalar function");
    }

    #[test]
    fn normal_quantile_matches_reference_values() {
        // (u, Φ⁻¹(u)) to 7 digits.
        for (u, z) in [
            (0.5f32, 0.0f64),
            (0.975, 1.959_964),
            (0.841_344_7, 1.0),
            (0.158_655_3, -1.0),
            (0.998_650_1, 3.0),
            (0.001_349_9, -3.0),
            (3.167_124e-5, -4.0),
            (0.9, 1.281_551_6),
        ] {
            let q = normal_quantile(u) as f64;
            assert!(
                (q - z).abs() < 2e-4 * (1.0 + z.abs()),
                "Φ⁻¹({u}) = {q}, want {z}"
            );
        }
    }

    #[test]
    fn softplus_is_accurate() {
        let mut x = -30.0f32;
        while x < 30.0 {
            let t = (x as f64).exp().ln_1p();
            let s = softplus(x) as f64;
            assert!(
                (s - t).abs() < 1e-6 * (1.0 + t),
                "softplus({x}) = {s}, want {t}"
            );
            x += 0.0071;
        }
    }
}
