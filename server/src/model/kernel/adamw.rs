//! AdamW, the optimiser of the members' weights.

use super::dispatch::simd_dispatch;
use super::mlp::{Mlp, MlpBuffers};

/// AdamW (decoupled weight decay on the weight matrices, not on biases).
#[derive(Debug, Clone)]
pub struct AdamW {
    /// Learning rate.
    pub lr: f32,
    /// β₁.
    pub beta1: f32,
    /// β₂.
    pub beta2: f32,
    /// ε.
    pub eps: f32,
    /// Decoupled weight decay.
    pub weight_decay: f32,
    m: MlpBuffers,
    v: MlpBuffers,
    t: u32,
}

impl AdamW {
    /// Optimiser state for one member.
    pub fn new(mlp: &Mlp, lr: f32, weight_decay: f32) -> Self {
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
            m: MlpBuffers::zeros_like(mlp),
            v: MlpBuffers::zeros_like(mlp),
            t: 0,
        }
    }

    /// One update of `mlp` with gradients `g`.
    pub fn step(&mut self, mlp: &mut Mlp, g: &MlpBuffers) {
        self.step_scaled(mlp, g, 1.0);
    }

    /// One update of `mlp` with gradients `scale · g`: gradient clipping without a pass
    /// that rescales `g` (the same bits as scaling `g` first).
    pub fn step_scaled(&mut self, mlp: &mut Mlp, g: &MlpBuffers, scale: f32) {
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        let step = self.lr / c1;
        let c2s = 1.0 / c2.sqrt();
        let (eps, decay) = (self.eps, self.lr * self.weight_decay);
        for (i, l) in mlp.layers.iter_mut().enumerate() {
            update(
                &mut l.weight,
                &g.weight[i],
                &mut self.m.weight[i],
                &mut self.v.weight[i],
                [b1, b2, step, c2s, eps, decay, scale],
            );
            update(
                &mut l.bias,
                &g.bias[i],
                &mut self.m.bias[i],
                &mut self.v.bias[i],
                [b1, b2, step, c2s, eps, 0.0, scale],
            );
        }
    }
}

simd_dispatch! {
    /// One AdamW update of the parameters `w` with gradients `g` and moments `m`, `v`;
    /// `c = [β₁, β₂, lr / (1 − β₁ᵗ), 1 / √(1 − β₂ᵗ), ε, lr · decay, gradient scale]`.
    /// Vectorised (sqrt and division are exact, nothing is fused), so every build gives
    /// the same bits.
    fn update(w: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: [f32; 7]) {
        let [b1, b2, step, c2s, eps, decay, scale] = c;
        for (((w, &gw), m), v) in w.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            let gw = gw * scale;
            *m = b1 * *m + (1.0 - b1) * gw;
            *v = b2 * *v + (1.0 - b2) * gw * gw;
            *w -= step * *m / (v.sqrt() * c2s + eps) + decay * *w;
        }
    }
}
