//! The learned ensemble as a rollout model: [`crate::model::Ensemble::rollout`] with TS1,
//! TSinf or expectation propagation and, optionally, the PETSUS mean path for RAZER's
//! per-step aleatoric / epistemic uncertainty (thesis eq. 5.15–5.16, summed over
//! observation coordinates). The spec's `aleatoric_at` takes 𝔄 at the sampled particles
//! instead (eq. 5.13 in variance form), which sees particles diverging where the members'
//! mean predictions do not go.

use std::ops::ControlFlow;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use foresight_proto::{AleatoricAt, EnsembleSpec, Propagation};

use super::{PlanError, RolloutModel, RolloutOutput, RolloutRequest};
use crate::model::{self, Ensemble, RolloutWorkspace, SharedOut};

/// A shared ensemble snapshot with the propagation settings of an agent's spec. Rollout
/// workspaces are pooled, so concurrent plans on the same snapshot do not allocate after
/// warm-up.
pub struct EnsembleModel {
    ensemble: Arc<Ensemble>,
    particles: usize,
    propagation: Propagation,
    uncertainty: bool,
    aleatoric_at: AleatoricAt,
    pool: Mutex<Vec<RolloutWorkspace>>,
}

impl std::fmt::Debug for EnsembleModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EnsembleModel")
            .field("version", &self.ensemble.version())
            .field("particles", &self.particles)
            .field("propagation", &self.propagation)
            .field("uncertainty", &self.uncertainty)
            .field("aleatoric_at", &self.aleatoric_at)
            .finish()
    }
}

impl EnsembleModel {
    /// Wraps an ensemble snapshot with the particle count and propagation of `spec`; the
    /// mean path (uncertainties) is on. Packs the snapshot's weights for the inference
    /// kernel now (where a model is published), so that the first planning step on it
    /// does not pay for that.
    pub fn new(ensemble: Arc<Ensemble>, spec: &EnsembleSpec) -> Self {
        ensemble.packed();
        Self {
            ensemble,
            particles: spec.particles.max(1) as usize,
            propagation: spec.propagation,
            uncertainty: true,
            aleatoric_at: spec.aleatoric_at,
            pool: Mutex::new(Vec::new()),
        }
    }

    /// Turns the PETSUS mean path on or off. Off, 𝔄 and 𝔈 are reported as 0 and RAZER's
    /// uncertainty terms have no effect, but a step costs `E` fewer rows per candidate.
    pub fn with_uncertainty(mut self, on: bool) -> Self {
        self.uncertainty = on;
        self
    }

    /// The wrapped snapshot.
    pub fn ensemble(&self) -> &Arc<Ensemble> {
        &self.ensemble
    }

    /// Network rows evaluated per candidate and step (particles plus mean-path members).
    pub fn rows_per_candidate_step(&self) -> usize {
        let mean = self.uncertainty || self.propagation == Propagation::Expectation;
        self.particles + if mean { self.ensemble.members() } else { 0 }
    }
}

impl RolloutModel for EnsembleModel {
    fn obs_dim(&self) -> usize {
        self.ensemble.obs_dim()
    }
    fn act_dim(&self) -> usize {
        self.ensemble.act_dim()
    }
    fn version(&self) -> u64 {
        self.ensemble.version()
    }
    fn particles(&self) -> usize {
        self.particles
    }
    fn predicts_reward(&self) -> bool {
        self.ensemble.predicts_reward()
    }
    fn rollout(
        &self,
        req: &RolloutRequest<'_>,
        out: &mut RolloutOutput<'_>,
    ) -> Result<bool, PlanError> {
        let (d, a, p, h, n) = (
            self.obs_dim(),
            self.act_dim(),
            self.particles,
            req.horizon,
            req.candidates,
        );
        req.check(d, a, p, out)?;
        let mut ws = self
            .pool
            .lock()
            .ok()
            .and_then(|mut v| v.pop())
            .unwrap_or_default();
        let traj = (h + 1) * d;
        for r in 0..n * p {
            out.states[r * traj..r * traj + d].copy_from_slice(req.obs);
        }
        let mreq = model::RolloutRequest {
            start_obs: req.obs,
            actions: &req.actions[..n * h * a],
            n_seq: n,
            horizon: h,
            particles: p,
            propagation: self.propagation,
            uncertainty: self.uncertainty,
            seed: req.seed,
        };
        let RolloutOutput {
            states,
            rewards,
            aleatoric,
            epistemic,
        } = out;
        let abort_at = req.abort_at;
        let at_particles = self.aleatoric_at == AleatoricAt::Particles;
        let (states_w, aleatoric_w, epistemic_w) = (
            SharedOut::new(states),
            SharedOut::new(aleatoric),
            SharedOut::new(epistemic),
        );
        let rewards_w = rewards.as_deref_mut().map(SharedOut::new);
        // Called concurrently by the rollout tasks, each for its own candidates.
        let res = self.ensemble.rollout_until(&mreq, &mut ws, |step| {
            let (t, s0, m) = (step.h, step.seq0, step.n_seq);
            // SAFETY: every (step, candidate) is reported once, by the task that owns the
            // candidate; the ranges written below belong to candidates `s0..s0 + m` (their
            // particles' rows) only, and the outputs outlive the rollout.
            unsafe {
                for r in 0..m * p {
                    let dst = (s0 * p + r) * traj + (t + 1) * d;
                    states_w
                        .range(dst, d)
                        .copy_from_slice(&step.next_states[r * d..(r + 1) * d]);
                }
                if let (Some(out_r), Some(r_in)) = (rewards_w, step.reward) {
                    for (r, &v) in r_in.iter().enumerate() {
                        out_r.range((s0 * p + r) * h + t, 1)[0] = v;
                    }
                }
                for s in 0..m {
                    let (a, e) = match step.uncertainty {
                        Some(u) if at_particles => (u.aleatoric_particles[s], u.epistemic_var[s]),
                        Some(u) => (u.aleatoric_var[s], u.epistemic_var[s]),
                        None => (0.0, 0.0),
                    };
                    aleatoric_w.range((s0 + s) * h + t, 1)[0] = a;
                    epistemic_w.range((s0 + s) * h + t, 1)[0] = e;
                }
            }
            // A deadline cuts the rollout between steps (every task checks it); the caller
            // drops the partial iteration.
            match abort_at {
                Some(at) if t + 1 < h && Instant::now() >= at => ControlFlow::Break(()),
                _ => ControlFlow::Continue(()),
            }
        });
        if let Ok(mut v) = self.pool.lock() {
            v.push(ws);
        }
        res.map_err(|e| PlanError::Model(e.to_string()))
    }
}
