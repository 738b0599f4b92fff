//! Ground-truth rollout model: copies of an `envs` environment set to the observed state.

use foresight_envs::Env;
use rayon::prelude::*;

use super::{PlanError, RolloutModel};

/// Rolls candidate sequences out on copies of an environment, in parallel with rayon: one
/// copy and one start snapshot per worker chunk, restored before each candidate.
pub struct GroundTruthModel {
    prototype: Box<dyn Env>,
}

impl GroundTruthModel {
    /// A model from an environment whose observation is its full state.
    pub fn new(prototype: Box<dyn Env>) -> Result<Self, PlanError> {
        if !prototype.observation_is_state() {
            return Err(PlanError::Model(format!(
                "{}: observation is not the full state; a ground-truth model cannot be set from it",
                prototype.name()
            )));
        }
        Ok(Self { prototype })
    }
}

/// Candidates per rayon task.
const CHUNK: usize = 16;

impl RolloutModel for GroundTruthModel {
    fn obs_dim(&self) -> usize {
        self.prototype.obs_dim()
    }
    fn act_dim(&self) -> usize {
        self.prototype.act_dim()
    }
    fn evaluate(
        &self,
        obs: &[f32],
        actions: &[f32],
        horizon: usize,
        costs: &mut [f32],
    ) -> Result<(), PlanError> {
        let a = self.act_dim();
        let seq_len = horizon * a;
        costs
            .par_chunks_mut(CHUNK)
            .zip(actions.par_chunks(CHUNK * seq_len))
            .try_for_each(|(cost_chunk, act_chunk)| {
                let mut env = self.prototype.boxed_clone();
                env.set_state_from_observation(obs)
                    .map_err(|e| PlanError::Model(e.to_string()))?;
                let start = env.snapshot();
                let mut next = vec![0.0f32; env.obs_dim()];
                for (c, seq) in cost_chunk.iter_mut().zip(act_chunk.chunks(seq_len)) {
                    env.restore(&start).map_err(|e| PlanError::Model(e.to_string()))?;
                    let mut total = 0.0f32;
                    for u in seq.chunks(a) {
                        let info = env.step_into(u, &mut next);
                        total -= info.reward;
                        if info.terminated {
                            break;
                        }
                    }
                    *c = total;
                }
                Ok(())
            })
    }
}
