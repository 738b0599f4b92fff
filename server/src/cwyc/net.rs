//! What the CWYC networks need beyond the public kernel API: the gradient of an MLP's output
//! with respect to its input (SAC's actor step goes through the critic's action input), the
//! Polyak average of target networks, and Adam over a flat parameter slice (the goal-proposal
//! networks are not MLPs). All allocation-free once their buffers have grown.

use crate::model::kernel::gemm::gemm_a_bt;
use crate::model::kernel::{Mlp, TrainCache};

/// Scratch for [`input_grad`].
#[derive(Debug, Clone, Default)]
pub struct GradScratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

/// ∂loss/∂input (`rows × in`, into `d_in`) of the batch last given to
/// [`Mlp::forward_train`] with `cache`, for ∂loss/∂output `d_out` (`rows × out`). The
/// parameters' gradients are not computed.
pub fn input_grad(
    mlp: &Mlp,
    cache: &TrainCache,
    rows: usize,
    d_out: &[f32],
    scratch: &mut GradScratch,
    d_in: &mut [f32],
) {
    let n = mlp.layers.len();
    let GradScratch { a, b } = scratch;
    a.clear();
    a.extend_from_slice(&d_out[..rows * mlp.out_dim()]);
    let (mut cur, mut nxt) = (a, b);
    for i in (0..n).rev() {
        let l = &mlp.layers[i];
        cache.apply_activation_grad(i, cur);
        if i == 0 {
            gemm_a_bt(rows, l.out_dim, l.in_dim, cur, &l.weight, d_in);
        } else {
            nxt.resize(rows * l.in_dim, 0.0);
            gemm_a_bt(rows, l.out_dim, l.in_dim, cur, &l.weight, nxt);
            std::mem::swap(&mut cur, &mut nxt);
        }
    }
}

/// `target ← (1 − τ)·target + τ·source`, parameter by parameter.
pub fn soft_update(target: &mut Mlp, source: &Mlp, tau: f32) {
    for (t, s) in target.layers.iter_mut().zip(&source.layers) {
        for (x, &y) in t.weight.iter_mut().zip(&s.weight) {
            *x += tau * (y - *x);
        }
        for (x, &y) in t.bias.iter_mut().zip(&s.bias) {
            *x += tau * (y - *x);
        }
    }
}

/// The weights of an [`Mlp`], layer by layer (checkpoints).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MlpWeights(pub Vec<(Vec<f32>, Vec<f32>)>);

impl MlpWeights {
    /// A copy of `mlp`'s weights and biases.
    pub fn of(mlp: &Mlp) -> Self {
        Self(
            mlp.layers
                .iter()
                .map(|l| (l.weight.clone(), l.bias.clone()))
                .collect(),
        )
    }

    /// Writes them into `mlp`, which must have the same shapes.
    pub fn load_into(&self, mlp: &mut Mlp) -> Result<(), String> {
        let same = self.0.len() == mlp.layers.len()
            && self
                .0
                .iter()
                .zip(&mlp.layers)
                .all(|((w, b), l)| w.len() == l.weight.len() && b.len() == l.bias.len());
        if !same {
            return Err("network shapes differ from the configuration's".into());
        }
        for ((w, b), l) in self.0.iter().zip(&mut mlp.layers) {
            l.weight.copy_from_slice(w);
            l.bias.copy_from_slice(b);
        }
        Ok(())
    }
}

/// Adam over one flat parameter slice.
#[derive(Debug, Clone, PartialEq)]
pub struct FlatAdam {
    /// Learning rate.
    pub lr: f32,
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
}

impl FlatAdam {
    /// State for `n` parameters.
    pub fn new(n: usize, lr: f32) -> Self {
        Self {
            lr,
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }

    /// One step of `params` along `grads` (β = 0.9, 0.999, ε = 1e-8).
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        self.t += 1;
        let (b1, b2) = (0.9f32, 0.999f32);
        let c1 = 1.0 - b1.powi(self.t);
        let c2 = 1.0 - b2.powi(self.t);
        for (((p, &g), m), v) in params
            .iter_mut()
            .zip(grads)
            .zip(self.m.iter_mut())
            .zip(self.v.iter_mut())
        {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= self.lr * (*m / c1) / ((*v / c2).sqrt() + 1e-8);
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use foresight_proto::Activation;

    /// The input gradient against central differences of a linear functional.
    #[test]
    fn input_grad_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mlp = Mlp::new(&[5, 16, 16, 3], Activation::Relu, &mut rng);
        let rows = 4;
        let x: Vec<f32> = (0..rows * 5).map(|_| rng.random_range(-1.0..1.0)).collect();
        let w: Vec<f32> = (0..rows * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut cache = TrainCache::default();
        mlp.forward_train(rows, &x, &mut cache);
        let mut d_in = vec![0.0; rows * 5];
        input_grad(
            &mlp,
            &cache,
            rows,
            &w,
            &mut GradScratch::default(),
            &mut d_in,
        );
        let f = |x: &[f32]| -> f64 {
            let mut c = TrainCache::default();
            mlp.forward_train(rows, x, &mut c);
            c.out.iter().zip(&w).map(|(&o, &w)| (o * w) as f64).sum()
        };
        for i in 0..x.len() {
            let h = 1e-3;
            let mut xp = x.clone();
            xp[i] += h;
            let mut xm = x.clone();
            xm[i] -= h;
            let fd = (f(&xp) - f(&xm)) / (2.0 * h as f64);
            assert!(
                (fd - d_in[i] as f64).abs() < 2e-3,
                "{i}: {fd} vs {}",
                d_in[i]
            );
        }
    }
}
