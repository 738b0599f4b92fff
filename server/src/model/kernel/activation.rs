//! The hidden layers' activations, their derivatives, and the fused bias + activation
//! pass that follows each sgemm, as vectorised in-place loops over slices.

use foresight_proto::Activation;

use super::approx::{exp_approx_with, sigmoid};
use super::dispatch::simd_dispatch;

/// Applies `y = act(y + bias)` row by row, in place; `y` is `rows × bias.len()`.
///
/// The AVX builds compute SiLU with the packed inference kernel's vector code (its bits)
/// and use fused multiply-adds in `exp`, so their results differ from the baseline build
/// in the last bits; on one machine results are always reproducible.
pub fn bias_activation(y: &mut [f32], bias: &[f32], act: Activation) {
    if matches!(act, Activation::Silu) && super::vector::silu_rows(y, None, Some(bias)) {
        return;
    }
    bias_activation_lanes(y, bias, act)
}

simd_dispatch! {
    /// [`bias_activation`] in plain loops (every activation but the vector builds' SiLU).
    fn bias_activation_lanes<const FMA: bool>(y: &mut [f32], bias: &[f32], act: Activation) {
        bias_activation_generic::<FMA>(y, bias, act)
    }
}

/// The body of [`bias_activation`], with fused multiply-adds when `FMA`.
#[inline(always)]
fn bias_activation_generic<const FMA: bool>(y: &mut [f32], bias: &[f32], act: Activation) {
    let n = bias.len();
    if n == 0 {
        return;
    }
    for row in y.chunks_exact_mut(n) {
        for (v, &b) in row.iter_mut().zip(bias) {
            *v += b;
        }
    }
    // One flat pass, so that only the very end of the buffer misses the vector loop.
    activate_generic::<FMA>(y, act);
}

/// Applies `act` element-wise in place, with [`bias_activation`]'s bits (the packed
/// kernel's vector SiLU and fused multiply-adds in the AVX builds).
pub fn activate(y: &mut [f32], act: Activation) {
    if matches!(act, Activation::Silu) && super::vector::silu_rows(y, None, None) {
        return;
    }
    activate_lanes(y, act)
}

simd_dispatch! {
    /// [`activate`] in plain loops (every activation but the vector builds' SiLU).
    fn activate_lanes<const FMA: bool>(y: &mut [f32], act: Activation) {
        activate_generic::<FMA>(y, act)
    }
}

/// The body of [`activate`], with fused multiply-adds when `FMA`.
#[inline(always)]
fn activate_generic<const FMA: bool>(y: &mut [f32], act: Activation) {
    match act {
        Activation::Silu => y
            .iter_mut()
            .for_each(|v| *v /= 1.0 + exp_approx_with::<FMA>(-*v)),
        Activation::Relu => y.iter_mut().for_each(|v| *v = v.max(0.0)),
        Activation::Tanh => y
            .iter_mut()
            .for_each(|v| *v = 2.0 / (1.0 + exp_approx_with::<FMA>(-2.0 * *v)) - 1.0),
        Activation::Identity => {}
    }
}

/// The training forward pass's activation: `z = y + bias` row by row, then `y = act(z)`
/// (the same bits as [`bias_activation`]) and `d = act′(z)`, in one pass; `y` and `d`
/// are `rows × bias.len()`. SiLU's derivative `σ(z)·(1 + z·(1 − σ(z)))` reuses the
/// exponential of its value.
pub fn bias_activation_deriv(y: &mut [f32], d: &mut [f32], bias: &[f32], act: Activation) {
    if matches!(act, Activation::Silu) && super::vector::silu_rows(y, Some(&mut *d), Some(bias)) {
        return;
    }
    bias_activation_deriv_lanes(y, d, bias, act)
}

simd_dispatch! {
    /// [`bias_activation_deriv`] in plain loops (every activation but the vector builds'
    /// SiLU).
    fn bias_activation_deriv_lanes<const FMA: bool>(
        y: &mut [f32],
        d: &mut [f32],
        bias: &[f32],
        act: Activation,
    ) {
        match act {
            Activation::Silu => value_deriv_pass(y, d, bias, |z| {
                let q = 1.0 + exp_approx_with::<FMA>(-z);
                let s = 1.0 / q;
                (z / q, s * (1.0 + z * (1.0 - s)))
            }),
            Activation::Relu => value_deriv_pass(y, d, bias, |z| {
                (z.max(0.0), if z > 0.0 { 1.0 } else { 0.0 })
            }),
            Activation::Tanh => value_deriv_pass(y, d, bias, |z| {
                let t = 2.0 / (1.0 + exp_approx_with::<FMA>(-2.0 * z)) - 1.0;
                (t, 1.0 - t * t)
            }),
            Activation::Identity => value_deriv_pass(y, d, bias, |z| (z, 1.0)),
        }
    }
}

/// `(y, d) = f(y + bias)` element-wise, row by row (one loop per activation, so that it
/// vectorises).
#[inline(always)]
fn value_deriv_pass(y: &mut [f32], d: &mut [f32], bias: &[f32], f: impl Fn(f32) -> (f32, f32)) {
    let n = bias.len();
    if n == 0 {
        return;
    }
    for (row, drow) in y.chunks_exact_mut(n).zip(d.chunks_exact_mut(n)) {
        for ((v, dv), &b) in row.iter_mut().zip(drow).zip(bias) {
            let (a, g) = f(*v + b);
            *v = a;
            *dv = g;
        }
    }
}

simd_dispatch! {
    /// Multiplies `g` (∂loss/∂activation) by the activation's derivative, in place: `z` is
    /// the pre-activation and `a = act(z)`. Vectorised; the same bits in every build.
    pub fn activation_grad(g: &mut [f32], z: &[f32], a: &[f32], act: Activation) {
        match act {
            Activation::Silu => {
                for (g, &zz) in g.iter_mut().zip(z.iter()) {
                    let s = sigmoid(zz);
                    *g *= s * (1.0 + zz * (1.0 - s));
                }
            }
            Activation::Relu => {
                for (g, &zz) in g.iter_mut().zip(z.iter()) {
                    *g = if zz > 0.0 { *g } else { 0.0 };
                }
            }
            Activation::Tanh => {
                for (g, &aa) in g.iter_mut().zip(a.iter()) {
                    *g *= 1.0 - aa * aa;
                }
            }
            Activation::Identity => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn activations_match_reference() {
        let xs: Vec<f32> = (0..200).map(|i| (i as f32 - 100.0) * 0.173).collect();
        for act in [
            Activation::Silu,
            Activation::Relu,
            Activation::Tanh,
            Activation::Identity,
        ] {
            let mut y = xs.clone();
            bias_activation(&mut y, &[0.25], act);
            let mut g = xs.clone();
            bias_activation_generic::<false>(&mut g, &[0.25], act);
            for (&a, &b) in y.iter().zip(&g) {
                assert!(
                    (a - b).abs() <= 1e-6 * (1.0 + b.abs()),
                    "dispatched and baseline builds agree"
                );
            }
            for (&x, &y) in xs.iter().zip(&y) {
                let z = (x + 0.25) as f64;
                let r = match act {
                    Activation::Silu => z / (1.0 + (-z).exp()),
                    Activation::Relu => z.max(0.0),
                    Activation::Tanh => z.tanh(),
                    Activation::Identity => z,
                };
                assert!((y as f64 - r).abs() < 1e-5 * (1.0 + r.abs()), "{act:?} {z}");
            }
        }
    }
}
