//! Trajectory optimisation: rollout models and the planners that optimise action sequences
//! on them. No I/O, no async.
//!
//! The daemon talks to this module through [`Planner`] only: built once per agent spec,
//! then [`Planner::plan`] per query with the agent's current [`RolloutModel`] and the
//! episode's [`EpisodeMemory`].

pub mod ground_truth;

use std::time::Instant;

use foresight_proto::{AgentSpec, PlannerKind};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use ground_truth::GroundTruthModel;

/// Errors of planning.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    /// The spec asks for something this planner cannot do.
    #[error("planner: {0}")]
    Unsupported(String),
    /// The model could not roll out from this observation.
    #[error("model: {0}")]
    Model(String),
}

/// A batched dynamics model that scores candidate action sequences.
pub trait RolloutModel: Send + Sync {
    /// Observation dimension.
    fn obs_dim(&self) -> usize;
    /// Action dimension.
    fn act_dim(&self) -> usize;
    /// Version of the model (0 for ground truth).
    fn version(&self) -> u64 {
        0
    }
    /// Rolls out `costs.len()` action sequences, each `horizon × act_dim` (row-major,
    /// sequences back to back in `actions`), from `obs`, and writes each sequence's total
    /// cost into `costs`.
    fn evaluate(
        &self,
        obs: &[f32],
        actions: &[f32],
        horizon: usize,
        costs: &mut [f32],
    ) -> Result<(), PlanError>;
}

/// What a query asks of the planner.
#[derive(Debug, Clone)]
pub struct PlanInput<'a> {
    /// Current observation.
    pub observation: &'a [f32],
    /// Goal values sent with the query, if any.
    pub goal: Option<&'a [f32]>,
    /// Stop before an iteration that would end after this instant.
    pub deadline: Option<Instant>,
    /// Seed of this step's sampling (the agent derives it from its seed, episode and step).
    pub seed: u64,
}

/// The planner's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanOutput {
    /// First action of the best sequence.
    pub action: Vec<f32>,
    /// Iterations completed.
    pub iterations: u32,
    /// Model cost of the best sequence.
    pub predicted_cost: f32,
    /// Σ √𝔄_h of the best sequence.
    pub aleatoric: f32,
    /// Σ √𝔈_h of the best sequence.
    pub epistemic: f32,
}

/// Planner state carried from step to step of one episode.
#[derive(Debug, Clone, Default)]
pub struct EpisodeMemory {
    /// Best sequence of the previous step (`horizon × act_dim`), if any.
    pub previous_best: Option<Vec<f32>>,
}

/// A configured planner for one agent.
#[derive(Debug, Clone)]
pub struct Planner {
    kind: PlannerKind,
    budget: usize,
    horizon: usize,
    low: Vec<f32>,
    high: Vec<f32>,
}

impl Planner {
    /// Builds the planner of a resolved spec.
    pub fn new(spec: &AgentSpec) -> Result<Self, PlanError> {
        let p = &spec.planner;
        Ok(Self {
            kind: p.kind,
            budget: p.budget as usize,
            horizon: p.horizon as usize,
            low: spec.action_low.clone(),
            high: spec.action_high.clone(),
        })
    }

    /// Plans one step.
    pub fn plan(
        &self,
        model: &dyn RolloutModel,
        input: &PlanInput<'_>,
        memory: &mut EpisodeMemory,
    ) -> Result<PlanOutput, PlanError> {
        let _ = self.kind;
        let (h, a) = (self.horizon, self.low.len());
        let mut rng = ChaCha8Rng::seed_from_u64(input.seed);
        let n = self.budget;
        let mut actions = vec![0.0f32; n * h * a];
        for (j, x) in actions.iter_mut().enumerate() {
            let d = j % a;
            *x = rng.random_range(self.low[d]..=self.high[d]);
        }
        // Keep the previous plan, shifted by one step, as the first candidate.
        if let Some(prev) = &memory.previous_best {
            actions[..(h - 1) * a].copy_from_slice(&prev[a..]);
        }
        let mut costs = vec![0.0f32; n];
        model.evaluate(input.observation, &actions, h, &mut costs)?;
        let best = (0..n)
            .min_by(|&i, &j| costs[i].total_cmp(&costs[j]))
            .expect("budget is at least 1");
        let seq = actions[best * h * a..(best + 1) * h * a].to_vec();
        let out = PlanOutput {
            action: seq[..a].to_vec(),
            iterations: 1,
            predicted_cost: costs[best],
            aleatoric: 0.0,
            epistemic: 0.0,
        };
        memory.previous_best = Some(seq);
        Ok(out)
    }
}
