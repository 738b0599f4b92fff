//! Ground-truth rollout model: copies of an `envs` environment set to the observed state.
//!
//! **Particles.** A deterministic environment needs one particle per candidate (the default).
//! For a noisy environment (ThreeBridges' wind, NoisyPickPlace's grip noise) set
//! [`GroundTruthModel::with_particles`]: particle `p` of every candidate is an independent
//! noisy copy whose noise RNG is reseeded ([`Env::reseed_noise`]) from the step's rollout seed
//! and `p` only. All candidates of a planning step therefore see the same `P` noise
//! realisations (common random numbers): their costs are compared on equal terms, a kept
//! elite's cost stays valid across iterations, and the result does not depend on which
//! worker thread ran which candidate. [`GroundTruthModel::with_independent_noise`] keys the
//! seed by the candidate's actions as well (a hash of their bits), so that every candidate
//! gets its own realisations, as the particles of a learned ensemble do (TS1 draws its
//! noise per particle): a sample-based cost then meets the same "lucky candidate"
//! selection effect as with a learned model (a candidate whose few particles happened to
//! miss a risk is preferred). A candidate's result still depends only on its actions and
//! the seed (not on its batch position or the worker threads), as [`RolloutRequest`]
//! requires.
//!
//! **Uncertainty.** The simulator has no epistemic uncertainty (`epistemic = 0`). Its
//! aleatoric measure 𝔄_h is the spread of the particles: the sum over observation coordinates
//! of the particle variance (ddof 0) of the predicted state at step `h + 1`. This is the
//! trace of what RAZER's moment matching sees, and it is what the thesis' noisy-simulator
//! experiments (NoisyPickPlace, Solo8) substitute for the ensemble's predicted variance. With
//! one particle it is 0.

use std::sync::Mutex;
use std::time::Instant;

use foresight_envs::{Env, Snapshot};
use rayon::prelude::*;

use super::{PlanError, RolloutModel, RolloutOutput, RolloutRequest};

/// Rolls candidate sequences out on copies of an environment, in parallel with rayon: one
/// copy and one start snapshot per worker chunk, restored before each particle of each
/// candidate. Copies are pooled, so a planning step does not allocate environments.
pub struct GroundTruthModel {
    prototype: Box<dyn Env>,
    /// State every pooled copy is restored to before it is set from an observation, so
    /// that nothing (step counter, noise RNG) leaks from one rollout batch to the next.
    canonical: Snapshot,
    particles: usize,
    independent_noise: bool,
    pool: Mutex<Vec<Box<dyn Env>>>,
}

impl std::fmt::Debug for GroundTruthModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GroundTruthModel")
            .field("env", &self.prototype.name())
            .field("particles", &self.particles)
            .finish()
    }
}

impl GroundTruthModel {
    /// A model from an environment whose observation is its full state, with one particle.
    pub fn new(prototype: Box<dyn Env>) -> Result<Self, PlanError> {
        if !prototype.observation_is_state() {
            return Err(PlanError::Model(format!(
                "{}: observation is not the full state; a ground-truth model cannot be set from it",
                prototype.name()
            )));
        }
        let canonical = prototype.snapshot();
        Ok(Self {
            prototype,
            canonical,
            particles: 1,
            independent_noise: false,
            pool: Mutex::new(Vec::new()),
        })
    }

    /// Uses `particles ≥ 1` independent noisy copies per candidate (see the module docs).
    pub fn with_particles(mut self, particles: usize) -> Self {
        self.particles = particles.max(1);
        self
    }

    /// Gives every candidate its own noise realisations instead of common random numbers
    /// (see the module docs).
    pub fn with_independent_noise(mut self) -> Self {
        self.independent_noise = true;
        self
    }

    /// The environment this model copies.
    pub fn env(&self) -> &dyn Env {
        self.prototype.as_ref()
    }

    fn take_env(&self) -> Box<dyn Env> {
        let popped = self.pool.lock().map(|mut p| p.pop()).unwrap_or(None);
        popped.unwrap_or_else(|| self.prototype.boxed_clone())
    }

    fn put_env(&self, env: Box<dyn Env>) {
        if let Ok(mut p) = self.pool.lock() {
            p.push(env);
        }
    }
}

/// Candidates per rayon task.
const CHUNK: usize = 8;

/// Noise seed of particle `p` for a step's rollout seed (SplitMix64 of both).
pub(crate) fn particle_seed(seed: u64, p: usize) -> u64 {
    let mut z = seed ^ (p as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A 64-bit key of an action sequence ([`particle_seed`] chained over the bits of its
/// values), for noise that is independent per candidate yet a function of the candidate
/// only.
fn actions_key(actions: &[f32]) -> u64 {
    actions.iter().fold(0x6163_7469_6f6e_7300, |h, &x| {
        particle_seed(h, x.to_bits() as usize)
    })
}

impl RolloutModel for GroundTruthModel {
    fn obs_dim(&self) -> usize {
        self.prototype.obs_dim()
    }
    fn act_dim(&self) -> usize {
        self.prototype.act_dim()
    }
    fn particles(&self) -> usize {
        self.particles
    }
    fn rollout(
        &self,
        req: &RolloutRequest<'_>,
        out: &mut RolloutOutput<'_>,
    ) -> Result<bool, PlanError> {
        let (d, a, h, p) = (self.obs_dim(), self.act_dim(), req.horizon, self.particles);
        let n = req.candidates;
        let traj = (h + 1) * d;
        let seq = h * a;
        req.check(d, a, p, out)?;
        let aborted = std::sync::atomic::AtomicBool::new(false);
        out.states[..n * p * traj]
            .par_chunks_mut(CHUNK * p * traj)
            .zip(req.actions[..n * seq].par_chunks(CHUNK * seq))
            .zip(out.aleatoric[..n * h].par_chunks_mut(CHUNK * h))
            .zip(out.epistemic[..n * h].par_chunks_mut(CHUNK * h))
            .try_for_each(|(((states, acts), alea), epi)| -> Result<(), PlanError> {
                let mut env = self.take_env();
                let res = (|| {
                    env.restore(&self.canonical)
                        .map_err(|e| PlanError::Model(e.to_string()))?;
                    env.set_state_from_observation(req.obs)
                        .map_err(|e| PlanError::Model(e.to_string()))?;
                    let start = env.snapshot();
                    for (c, u_seq) in acts.chunks(seq).enumerate() {
                        if let Some(t) = req.abort_at {
                            if Instant::now() >= t {
                                aborted.store(true, std::sync::atomic::Ordering::Relaxed);
                                return Ok(());
                            }
                        }
                        let key = if self.independent_noise {
                            req.seed ^ actions_key(u_seq)
                        } else {
                            req.seed
                        };
                        for k in 0..p {
                            env.restore(&start)
                                .map_err(|e| PlanError::Model(e.to_string()))?;
                            env.reseed_noise(particle_seed(key, k));
                            let tr = &mut states[(c * p + k) * traj..(c * p + k + 1) * traj];
                            tr[..d].copy_from_slice(req.obs);
                            for (step, u) in u_seq.chunks(a).enumerate() {
                                let next = &mut tr[(step + 1) * d..(step + 2) * d];
                                env.step_into(u, next);
                            }
                        }
                        // Particle spread per step.
                        let cs = &states[c * p * traj..(c + 1) * p * traj];
                        for step in 0..h {
                            let mut var = 0.0f32;
                            if p > 1 {
                                for j in 0..d {
                                    let off = (step + 1) * d + j;
                                    let mean =
                                        (0..p).map(|k| cs[k * traj + off]).sum::<f32>() / p as f32;
                                    var += (0..p)
                                        .map(|k| (cs[k * traj + off] - mean).powi(2))
                                        .sum::<f32>()
                                        / p as f32;
                                }
                            }
                            alea[c * h + step] = var;
                            epi[c * h + step] = 0.0;
                        }
                    }
                    Ok(())
                })();
                self.put_env(env);
                res
            })?;
        Ok(!aborted.load(std::sync::atomic::Ordering::Relaxed))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Particle trajectories of `actions` (candidates back to back, horizon `h`).
    fn states(model: &GroundTruthModel, obs: &[f32], actions: &[f32], h: usize) -> Vec<f32> {
        let (d, a, p) = (model.obs_dim(), model.act_dim(), model.particles());
        let n = actions.len() / (h * a);
        let mut st = vec![0.0; n * p * (h + 1) * d];
        let (mut alea, mut epi) = (vec![0.0; n * h], vec![0.0; n * h]);
        let req = RolloutRequest {
            obs,
            actions,
            candidates: n,
            horizon: h,
            seed: 77,
            abort_at: None,
        };
        let mut out = RolloutOutput {
            states: &mut st,
            rewards: None,
            aleatoric: &mut alea,
            epistemic: &mut epi,
        };
        assert!(model.rollout(&req, &mut out).unwrap());
        st
    }

    /// Common random numbers: a candidate whose actions differ by 1e-4 sees the same noise
    /// (its trajectories move by ~1e-5). Independent noise: it sees other realisations
    /// (trajectories move by the noise scale), while equal actions still give equal bits,
    /// wherever the candidate sits in the batch.
    #[test]
    fn independent_noise_is_per_candidate_and_a_function_of_the_actions() {
        let name = "noisy_pick_place:noise=0,motion_noise=0.5";
        let obs = foresight_envs::make(name).unwrap().reset(0);
        let (h, a, p) = (5, 4, 3);
        let base = vec![0.0f32; h * a];
        let mut nudged = base.clone();
        nudged[0] = 1e-4;
        let batch: Vec<f32> = [base.clone(), base.clone(), nudged.clone()].concat();
        let traj = p * (h + 1) * obs.len();
        let max_diff = |x: &[f32], y: &[f32]| {
            x.iter()
                .zip(y)
                .map(|(u, v)| (u - v).abs())
                .fold(0.0f32, f32::max)
        };
        for independent in [false, true] {
            let mut model = GroundTruthModel::new(foresight_envs::make(name).unwrap())
                .unwrap()
                .with_particles(p);
            if independent {
                model = model.with_independent_noise();
            }
            let s = states(&model, &obs, &batch, h);
            let (c0, c1, c2) = (&s[..traj], &s[traj..2 * traj], &s[2 * traj..]);
            assert_eq!(c0, c1, "equal actions, equal trajectories");
            let spread = max_diff(&c0[..traj / p], &c0[traj / p..2 * traj / p]);
            assert!(
                spread > 5e-3,
                "particles of one candidate differ ({spread})"
            );
            let d = max_diff(c0, c2);
            if independent {
                assert!(
                    d > 5e-3,
                    "independent noise: nudged candidate moved only {d}"
                );
            } else {
                assert!(d < 1e-4, "common noise: nudged candidate moved {d}");
            }
            // Batch position does not matter.
            let swapped: Vec<f32> = [nudged.clone(), base.clone()].concat();
            let s2 = states(&model, &obs, &swapped, h);
            assert_eq!(&s2[traj..], c0);
            assert_eq!(&s2[..traj], c2);
        }
    }
}
