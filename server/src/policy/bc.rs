//! Behaviour cloning (thesis eq. 4.3): the Gaussian negative log-likelihood of the
//! teacher's actions under `π_θ(· | s)`, minimised with Adam on minibatches, with L1 and L2
//! penalties on the weights (Table C.5), on the kernel's forward/backward pass.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{log_std, GaussianPolicy, LOG_STD_MAX, LOG_STD_MIN};
use crate::model::kernel::{AdamW, MlpBuffers, TrainCache};

/// State–action labels: `rows` inputs (`obs` then `goal`, `in_dim` values each) and the
/// teacher's actions (`act_dim` each).
#[derive(Debug, Clone, Copy)]
pub struct Labels<'a> {
    /// `rows × in_dim`.
    pub inputs: &'a [f32],
    /// `rows × act_dim`.
    pub actions: &'a [f32],
    /// Rows.
    pub rows: usize,
}

/// What a fit did.
#[derive(Debug, Clone)]
pub struct FitReport {
    /// Mean NLL per action coordinate over the last tenth of the iterations.
    pub loss: f32,
    /// Iterations run.
    pub iterations: u32,
}

impl GaussianPolicy {
    /// Refits the input normaliser on `data`, then runs the spec's `iterations` Adam steps
    /// on minibatches of `batch_size` drawn with replacement (seeded by `seed`). Continues
    /// from the current weights.
    pub fn fit(&mut self, data: &Labels<'_>, seed: u64) -> FitReport {
        let (din, a) = (self.in_dim(), self.act_dim);
        let n = data.rows;
        let spec = self.spec.clone();
        if n == 0 || spec.iterations == 0 {
            return FitReport {
                loss: f32::NAN,
                iterations: 0,
            };
        }
        self.refit_normaliser(data);
        let batch = (spec.batch_size as usize).min(n).max(1);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut opt = AdamW::new(&self.net[0], spec.learning_rate, 0.0);
        let mut grads = MlpBuffers::zeros_like(&self.net[0]);
        let mut cache = TrainCache::default();
        let mut x = vec![0.0f32; batch * din];
        let mut target = vec![0.0f32; batch * a];
        let mut d_out = vec![0.0f32; batch * 2 * a];
        let iters = spec.iterations as usize;
        let tail_from = iters - (iters / 10).max(1);
        let (mut tail_loss, mut tail_n) = (0.0f64, 0usize);
        for it in 0..iters {
            for b in 0..batch {
                let r = rng.random_range(0..n);
                for c in 0..din {
                    x[b * din + c] =
                        (data.inputs[r * din + c] - self.input_mean[c]) / self.input_std[c];
                }
                for j in 0..a {
                    // Teacher action in units of half the range, just inside ±1 so that
                    // tanh can reach it.
                    let z = (data.actions[r * a + j] - self.centre[j]) / self.half[j];
                    target[b * a + j] = z.clamp(-0.999, 0.999);
                }
            }
            let net = &self.net[0];
            net.forward_train(batch, &x, &mut cache);
            let loss = nll_and_grad(&cache.out, &target, a, batch, &mut d_out);
            if it >= tail_from {
                tail_loss += loss as f64;
                tail_n += 1;
            }
            net.backward(&mut cache, &mut d_out, &mut grads);
            for (l, (gw, _)) in net
                .layers
                .iter()
                .zip(grads.weight.iter_mut().zip(grads.bias.iter()))
            {
                for (g, &w) in gw.iter_mut().zip(&l.weight) {
                    *g += spec.l1 * w.signum() + 2.0 * spec.l2 * w;
                }
            }
            opt.step(&mut self.net[0], &grads);
        }
        FitReport {
            loss: (tail_loss / tail_n.max(1) as f64) as f32,
            iterations: spec.iterations,
        }
    }

    fn refit_normaliser(&mut self, data: &Labels<'_>) {
        let din = self.in_dim();
        let n = data.rows as f64;
        for c in 0..din {
            let mut s = 0.0f64;
            let mut s2 = 0.0f64;
            for r in 0..data.rows {
                let v = data.inputs[r * din + c] as f64;
                s += v;
                s2 += v * v;
            }
            let m = s / n;
            let var = (s2 / n - m * m).max(0.0);
            self.input_mean[c] = m as f32;
            // Constant inputs (e.g. a fixed target) keep unit scale.
            self.input_std[c] = if var.sqrt() < 1e-6 {
                1.0
            } else {
                var.sqrt() as f32
            };
        }
    }

    /// Mean NLL per coordinate of `actions` (`rows × act_dim`, action units) under the
    /// policy, for evaluation.
    pub fn nll(&self, data: &Labels<'_>) -> f32 {
        let (din, a) = (self.in_dim(), self.act_dim);
        let mut mean = vec![0.0; data.rows * a];
        let mut std = vec![0.0; data.rows * a];
        let mut ws = super::PolicyWorkspace::default();
        self.forward(data.rows, data.inputs, &mut ws, &mut mean, &mut std);
        let _ = din;
        let mut total = 0.0f64;
        for i in 0..data.rows * a {
            let z = (data.actions[i] - mean[i]) / std[i];
            total += (0.5 * z * z + std[i].ln()) as f64;
        }
        (total / (data.rows * a).max(1) as f64) as f32
    }
}

/// Gaussian NLL (per coordinate, in units of half the action range, without the constant)
/// of `target` under the raw outputs `out` (`rows × [u, r]`), and its gradient into `d_out`
/// (averaged over rows). Returns the mean NLL per coordinate.
fn nll_and_grad(out: &[f32], target: &[f32], a: usize, rows: usize, d_out: &mut [f32]) -> f32 {
    let scale = 1.0 / rows as f32;
    let span = LOG_STD_MAX - LOG_STD_MIN;
    let mut total = 0.0f64;
    for r in 0..rows {
        for j in 0..a {
            let u = out[r * 2 * a + j];
            let raw = out[r * 2 * a + a + j];
            let mu = u.tanh();
            let ls = log_std(raw);
            let inv_var = (-2.0 * ls).exp();
            let e = target[r * a + j] - mu;
            total += (0.5 * e * e * inv_var + ls) as f64;
            // ∂/∂u = −e/σ² · (1 − μ²); ∂/∂ℓ = 1 − e²/σ², ∂ℓ/∂r = span · s(1 − s).
            d_out[r * 2 * a + j] = -e * inv_var * (1.0 - mu * mu) * scale;
            let s = (ls - LOG_STD_MIN) / span;
            d_out[r * 2 * a + a + j] = (1.0 - e * e * inv_var) * span * s * (1.0 - s) * scale;
        }
    }
    (total / (rows * a) as f64) as f32
}

#[cfg(test)]
mod tests {
    use foresight_proto::{AgentSpec, PolicySpec};

    use super::*;

    /// BC recovers a smooth teacher: after fitting, the policy's action is close to the
    /// teacher's on held-out states, and the NLL dropped.
    #[test]
    fn bc_fits_a_smooth_teacher() {
        let mut s = AgentSpec::for_env("p", "pendulum");
        s.obs_dim = 3;
        s.act_dim = 1;
        s.action_low = vec![-2.0];
        s.action_high = vec![2.0];
        s.policy = Some(PolicySpec {
            hidden_layers: 2,
            hidden_width: 64,
            iterations: 1500,
            batch_size: 128,
            learning_rate: 3e-3,
            ..PolicySpec::default()
        });
        let teacher = |x: &[f32]| (1.5 * x[0] - x[1] + 0.3 * x[2]).clamp(-2.0, 2.0);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let make = |rng: &mut ChaCha8Rng, n: usize| {
            let x: Vec<f32> = (0..n * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
            let y: Vec<f32> = x.chunks(3).map(teacher).collect();
            (x, y)
        };
        let (x, y) = make(&mut rng, 2000);
        let (xt, yt) = make(&mut rng, 200);
        let mut p = GaussianPolicy::new(&s).unwrap();
        let test = Labels {
            inputs: &xt,
            actions: &yt,
            rows: 200,
        };
        let before = p.nll(&test);
        let rep = p.fit(
            &Labels {
                inputs: &x,
                actions: &y,
                rows: 2000,
            },
            1,
        );
        let after = p.nll(&test);
        assert!(
            rep.loss.is_finite() && after < before - 1.0,
            "{before} → {after}"
        );
        let err: f32 = xt
            .chunks(3)
            .zip(&yt)
            .map(|(o, &t)| (p.act(o, None)[0] - t).abs())
            .sum::<f32>()
            / 200.0;
        assert!(err < 0.15, "mean abs error {err}");
    }
}
