//! How the policy guides the planner (thesis 4.2.2.2): the GPS cost [`PolicyKl`] and the
//! warm start ([`ActionPrior`] for [`GaussianPolicy`]).
//!
//! The GPS cost of a candidate is `Σ_h KL(π_θ(· | ŝ_h) ‖ N(a_h, σ_h²))` over its predicted
//! states `ŝ_h` (the particle mean at each step, the state the action `a_h` acts in), with
//! `σ_h` the sampling distribution's std of the iteration (eq. 4.4; floored at 10⁻³ of half
//! the range). Weighted by the adaptive `λ = c · R(J) / (R(C) + ε)` of eq. 4.5–4.7, or by a
//! fixed λ (the `gps_fixed` baseline).

use std::cell::RefCell;
use std::sync::Arc;

use super::GaussianPolicy;
use crate::planning::{ActionPrior, AuxInput, AuxiliaryCost};

#[derive(Default)]
struct Scratch {
    x: Vec<f32>,
    st: Vec<f32>,
    mean: Vec<f32>,
    std: Vec<f32>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

impl GaussianPolicy {
    /// Writes `rows` policy inputs (observation then goal, zero-padded) into `x`.
    fn inputs(&self, obs: &[f32], rows: usize, goal: Option<&[f32]>, x: &mut [f32]) {
        let (od, din) = (self.obs_dim, self.in_dim());
        let g = goal.unwrap_or(&[]);
        for r in 0..rows {
            let row = &mut x[r * din..(r + 1) * din];
            row[..od].copy_from_slice(&obs[r * od..(r + 1) * od]);
            for (i, v) in row[od..].iter_mut().enumerate() {
                *v = g.get(i).copied().unwrap_or(0.0);
            }
        }
    }
}

impl ActionPrior for GaussianPolicy {
    fn mean_actions(&self, obs: &[f32], rows: usize, goal: Option<&[f32]>, out: &mut [f32]) {
        SCRATCH.with(|s| {
            let s = &mut *s.borrow_mut();
            grow(&mut s.x, rows * self.in_dim());
            self.inputs(obs, rows, goal, &mut s.x);
            GaussianPolicy::with_workspace(|ws| self.forward(rows, &s.x, ws, out, &mut []));
        })
    }
}

/// The GPS cost of a policy snapshot (see the module docs).
pub struct PolicyKl {
    policy: Arc<GaussianPolicy>,
    scale: f32,
    fixed: Option<f32>,
}

impl PolicyKl {
    /// The adaptive-λ cost with scaling constant `c` (APEX).
    pub fn adaptive(policy: Arc<GaussianPolicy>, c: f32) -> Self {
        Self {
            policy,
            scale: c,
            fixed: None,
        }
    }

    /// The fixed-λ cost (GPS baseline).
    pub fn fixed(policy: Arc<GaussianPolicy>, lambda: f32) -> Self {
        Self {
            policy,
            scale: 1.0,
            fixed: Some(lambda),
        }
    }
}

impl AuxiliaryCost for PolicyKl {
    fn scale(&self) -> f32 {
        self.scale
    }

    fn fixed_weight(&self) -> Option<f32> {
        self.fixed
    }

    fn cost(&self, obs: &[f32], actions: &[f32], states: &[f32], particles: usize) -> f32 {
        self.cost_of(&AuxInput {
            obs,
            goal: None,
            actions,
            states,
            particles,
            std: &[],
        })
    }

    fn cost_of(&self, c: &AuxInput<'_>) -> f32 {
        let p = &*self.policy;
        let (a, d) = (p.act_dim, p.obs_dim);
        let h = c.actions.len() / a;
        let pc = c.particles.max(1);
        SCRATCH.with(|s| {
            let s = &mut *s.borrow_mut();
            grow(&mut s.mean, h * a);
            grow(&mut s.std, h * a);
            grow(&mut s.st, h * d);
            grow(&mut s.x, h * p.in_dim());
            // Particle-mean states ŝ_0 … ŝ_{H−1}, then the policy's inputs.
            for t in 0..h {
                let dst = &mut s.st[t * d..(t + 1) * d];
                dst.iter_mut().for_each(|x| *x = 0.0);
                for q in 0..pc {
                    let st = &c.states[(q * (h + 1) + t) * d..][..d];
                    for (x, &v) in dst.iter_mut().zip(st) {
                        *x += v / pc as f32;
                    }
                }
            }
            p.inputs(&s.st, h, c.goal, &mut s.x);
            GaussianPolicy::with_workspace(|ws| {
                p.forward(h, &s.x, ws, &mut s.mean, &mut s.std[..h * a])
            });
            let mut kl = 0.0f32;
            for t in 0..h {
                for j in 0..a {
                    let q = t * a + j;
                    let floor = 1e-3 * p.half[j];
                    let sig = c.std.get(q).copied().unwrap_or(p.half[j]).max(floor);
                    let (mp, sp) = (s.mean[q], s.std[q]);
                    let e = mp - c.actions[q];
                    kl += (sig / sp).ln() + (sp * sp + e * e) / (2.0 * sig * sig) - 0.5;
                }
            }
            kl
        })
    }
}

#[cfg(test)]
mod tests {
    use foresight_proto::{AgentSpec, PolicySpec};

    use super::*;

    #[test]
    fn kl_is_smallest_at_the_policy_mean() {
        let mut s = AgentSpec::for_env("p", "pendulum");
        s.obs_dim = 3;
        s.act_dim = 1;
        s.action_low = vec![-2.0];
        s.action_high = vec![2.0];
        s.policy = Some(PolicySpec {
            hidden_width: 16,
            ..PolicySpec::default()
        });
        let p = Arc::new(GaussianPolicy::new(&s).unwrap());
        let states = [0.5f32, 0.1, -0.2, 0.4, 0.2, 0.0, 0.3, 0.3, 0.1];
        let mut mean = [0.0f32; 2];
        p.mean_actions(&states[..6], 2, None, &mut mean);
        let kl = PolicyKl::adaptive(p.clone(), 0.025);
        let at = |acts: &[f32]| {
            kl.cost_of(&AuxInput {
                obs: &states[..3],
                goal: None,
                actions: acts,
                states: &states,
                particles: 1,
                std: &[0.5, 0.5],
            })
        };
        let best = at(&mean);
        assert!(best.is_finite());
        assert!(at(&[mean[0] + 0.5, mean[1]]) > best);
        assert!(at(&[mean[0], mean[1] - 0.3]) > best);
    }
}
