//! Extracted neural-network policies (thesis 4.2.2, APEX): a diagonal-Gaussian MLP policy
//! [`GaussianPolicy`] `π_θ(a | s [, goal])`, its behaviour-cloning fit ([`bc`]), the GPS
//! cost and the warm start it gives the planner ([`gps`]), and its checkpoint format
//! ([`checkpoint`]). No Zenoh; files only in `checkpoint`.
//!
//! **Network.** Input `x = concat(obs, goal)` normalised with the label statistics
//! (`(x − mean) / std`), hidden layers of the spec's width and activation, a linear output
//! `[u (act_dim), r (act_dim)]`, run on the model kernel ([`Members`] of one net through
//! [`run_members`]: the packed kernel where the CPU has one, sgemm otherwise).
//!
//! **Bounds.** Actions stay in the agent's bounds by construction: the mean is
//! `centre + half · tanh(u)`, the standard deviation `half · exp(ℓ)` with
//! `ℓ = ln σ_min + (ln σ_max − ln σ_min) · sigmoid(r)`, `σ_min = 0.01`, `σ_max = 1` (in units
//! of half the action range). The executed action is the mean (deterministic policy); the
//! std enters the BC likelihood and the GPS cost.

pub mod bc;
pub mod bench;
pub mod checkpoint;
pub mod gps;

use std::cell::RefCell;

use foresight_proto::{AgentSpec, PolicySpec};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::model::kernel::{run_members, BatchWorkspace, Members, Mlp};

/// `ln σ_min` of the policy's std, in units of half the action range.
pub const LOG_STD_MIN: f32 = -4.605_17; // ln 0.01
/// `ln σ_max`.
pub const LOG_STD_MAX: f32 = 0.0;

/// A diagonal-Gaussian MLP policy (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct GaussianPolicy {
    pub(crate) net: Members,
    /// Input normaliser, `obs_dim + goal_dim` values each.
    pub(crate) input_mean: Vec<f32>,
    pub(crate) input_std: Vec<f32>,
    /// Centre and half width of the action bounds.
    pub(crate) centre: Vec<f32>,
    pub(crate) half: Vec<f32>,
    pub(crate) obs_dim: usize,
    pub(crate) goal_dim: usize,
    pub(crate) act_dim: usize,
    pub(crate) spec: PolicySpec,
    pub(crate) version: u64,
}

/// Reusable inference buffers (one per thread in [`GaussianPolicy::act`]).
#[derive(Debug, Default)]
pub struct PolicyWorkspace {
    batch: BatchWorkspace,
}

thread_local! {
    static WORKSPACE: RefCell<PolicyWorkspace> = RefCell::new(PolicyWorkspace::default());
}

/// Errors of policies.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The spec has no policy section or inconsistent dimensions.
    #[error("policy: {0}")]
    Spec(String),
    /// A checkpoint could not be written or read.
    #[error("policy checkpoint: {0}")]
    Checkpoint(String),
    /// I/O.
    #[error(transparent)]
    Io(#[from] std::io::Error),
}

impl GaussianPolicy {
    /// An untrained policy (version 0) for a resolved spec with a `policy` section.
    pub fn new(spec: &AgentSpec) -> Result<Self, PolicyError> {
        let p = spec
            .policy
            .clone()
            .ok_or_else(|| PolicyError::Spec("the spec has no policy section".into()))?;
        let (od, ad) = (spec.obs_dim as usize, spec.act_dim as usize);
        let gd = p.goal_dim as usize;
        if spec.action_low.len() != ad || spec.action_high.len() != ad {
            return Err(PolicyError::Spec("the spec is not resolved".into()));
        }
        let mut sizes = vec![od + gd];
        sizes.extend(std::iter::repeat_n(
            p.hidden_width as usize,
            p.hidden_layers as usize,
        ));
        sizes.push(2 * ad);
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed ^ 0xA9E7_0000_0000_0001);
        let mut mlp = Mlp::new(&sizes, p.activation, &mut rng);
        // A near-zero output layer: the untrained policy acts near the centre with a wide
        // std, instead of a random saturated tanh.
        if let Some(last) = mlp.layers.last_mut() {
            last.weight.iter_mut().for_each(|w| *w *= 0.01);
        }
        Ok(Self {
            net: Members::new(vec![mlp]),
            input_mean: vec![0.0; od + gd],
            input_std: vec![1.0; od + gd],
            centre: (0..ad)
                .map(|j| 0.5 * (spec.action_low[j] + spec.action_high[j]))
                .collect(),
            half: (0..ad)
                .map(|j| 0.5 * (spec.action_high[j] - spec.action_low[j]))
                .collect(),
            obs_dim: od,
            goal_dim: gd,
            act_dim: ad,
            spec: p,
            version: 0,
        })
    }

    /// Whether this policy (e.g. a loaded checkpoint) fits `spec`: dimensions, bounds and
    /// architecture.
    pub fn matches(&self, spec: &AgentSpec) -> Result<(), String> {
        let Some(p) = &spec.policy else {
            return Err("the agent has no policy".into());
        };
        let same = self.obs_dim == spec.obs_dim as usize
            && self.act_dim == spec.act_dim as usize
            && self.goal_dim == p.goal_dim as usize
            && self.spec.hidden_layers == p.hidden_layers
            && self.spec.hidden_width == p.hidden_width
            && self.spec.activation == p.activation;
        let bounds = (0..self.act_dim).all(|j| {
            (self.centre[j] - 0.5 * (spec.action_low[j] + spec.action_high[j])).abs() < 1e-6
                && (self.half[j] - 0.5 * (spec.action_high[j] - spec.action_low[j])).abs() < 1e-6
        });
        if same && bounds {
            Ok(())
        } else {
            Err("it does not match the agent's dimensions, bounds or policy architecture".into())
        }
    }

    /// Version (0 = untrained).
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Sets the version.
    pub fn set_version(&mut self, v: u64) {
        self.version = v;
    }

    /// Observation dimension.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Goal values appended to the input.
    pub fn goal_dim(&self) -> usize {
        self.goal_dim
    }

    /// Action dimension.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Input width (`obs_dim + goal_dim`).
    pub fn in_dim(&self) -> usize {
        self.obs_dim + self.goal_dim
    }

    /// The spec it was built from.
    pub fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    /// Multiply-adds per row.
    pub fn macs_per_row(&self) -> usize {
        self.net[0].macs_per_row()
    }

    /// Mean and std (action units) of `rows` inputs `x` (`rows × in_dim`, obs then goal,
    /// unnormalised) into `mean` and `std` (`rows × act_dim` each; `std` may be empty).
    /// Allocation-free once `ws` has grown to `rows` rows.
    pub fn forward(
        &self,
        rows: usize,
        x: &[f32],
        ws: &mut PolicyWorkspace,
        mean: &mut [f32],
        std: &mut [f32],
    ) {
        let (din, a) = (self.in_dim(), self.act_dim);
        assert!(x.len() >= rows * din && mean.len() >= rows * a);
        let with_std = !std.is_empty();
        if with_std {
            assert!(std.len() >= rows * a);
        }
        if ws.batch.capacity() < rows.min(crate::model::kernel::ROW_CHUNK) {
            ws.batch
                .reserve(&self.net, rows.min(crate::model::kernel::ROW_CHUNK));
        }
        // Rows are pushed in chunks that fit the workspace.
        let chunk = ws.batch.capacity().min(rows.max(1));
        let mut r0 = 0;
        while r0 < rows {
            let n = (rows - r0).min(chunk);
            let (im, is) = (&self.input_mean, &self.input_std);
            let xin = &x[r0 * din..(r0 + n) * din];
            run_members(
                &self.net,
                self.net.packed(),
                &[n],
                &mut ws.batch,
                None,
                |_, q0, inp| {
                    let src = &xin[q0 * din..q0 * din + inp.len()];
                    for (i, (d, &s)) in inp.iter_mut().zip(src).enumerate() {
                        let c = i % din;
                        *d = (s - im[c]) / is[c];
                    }
                },
                |_, q0, out| {
                    for (r, row) in out.chunks_exact(2 * a).enumerate() {
                        let g = r0 + q0 + r;
                        for j in 0..a {
                            mean[g * a + j] = self.centre[j] + self.half[j] * row[j].tanh();
                            if with_std {
                                std[g * a + j] = self.half[j] * log_std(row[a + j]).exp();
                            }
                        }
                    }
                },
            );
            r0 += n;
        }
    }

    /// The action (the mean) for one observation and goal, on this thread's workspace.
    /// The goal is padded with zeros or cut to `goal_dim` (validate it first).
    pub fn act(&self, obs: &[f32], goal: Option<&[f32]>) -> Vec<f32> {
        let mut x = Vec::with_capacity(self.in_dim());
        x.extend_from_slice(&obs[..self.obs_dim]);
        let g = goal.unwrap_or(&[]);
        x.extend((0..self.goal_dim).map(|i| g.get(i).copied().unwrap_or(0.0)));
        let mut mean = vec![0.0; self.act_dim];
        WORKSPACE.with(|ws| self.forward(1, &x, &mut ws.borrow_mut(), &mut mean, &mut []));
        mean
    }

    /// Runs `f` with this thread's inference workspace.
    pub fn with_workspace<R>(f: impl FnOnce(&mut PolicyWorkspace) -> R) -> R {
        WORKSPACE.with(|ws| f(&mut ws.borrow_mut()))
    }
}

/// `ℓ(r) = ln σ_min + (ln σ_max − ln σ_min) · sigmoid(r)`.
#[inline]
pub(crate) fn log_std(r: f32) -> f32 {
    LOG_STD_MIN + (LOG_STD_MAX - LOG_STD_MIN) / (1.0 + (-r).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> AgentSpec {
        let mut s = AgentSpec::for_env("p", "pendulum");
        s.obs_dim = 3;
        s.act_dim = 1;
        s.action_low = vec![-2.0];
        s.action_high = vec![2.0];
        s.policy = Some(PolicySpec {
            hidden_width: 32,
            ..PolicySpec::default()
        });
        s
    }

    #[test]
    fn actions_stay_in_bounds_and_rows_are_independent() {
        let mut p = GaussianPolicy::new(&spec()).unwrap();
        // Large weights saturate the tanh: still inside the bounds.
        for l in &mut p.net[0].layers {
            l.weight.iter_mut().for_each(|w| *w *= 50.0);
        }
        let x: Vec<f32> = (0..30).map(|i| (i as f32 * 0.37).sin() * 5.0).collect();
        let (mut m, mut s) = (vec![0.0; 10], vec![0.0; 10]);
        let mut ws = PolicyWorkspace::default();
        p.forward(10, &x, &mut ws, &mut m, &mut s);
        assert!(m.iter().all(|a| a.abs() <= 2.0), "{m:?}");
        assert!(s.iter().all(|&v| (0.019..=2.0001).contains(&v)), "{s:?}");
        for r in 0..10 {
            let one = p.act(&x[r * 3..r * 3 + 3], None);
            assert_eq!(one[0].to_bits(), m[r].to_bits());
        }
    }
}
