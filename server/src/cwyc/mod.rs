//! CWYC, "Control What You Can" (thesis ch. 3, Alg. 1, Tables B.1–B.2): the components of the
//! curious, task-planning agent, as pure computation (no Zenoh, no files).
//!
//! | module | job | thesis |
//! | --- | --- | --- |
//! | [`net`] | what the skills need beyond the kernel: input gradients, soft updates, flat Adam | — |
//! | [`sac`] | one goal-conditioned SAC skill per task space | 3.2.6, Table B.1 (C) |
//! | [`surprise`] | forward model, prediction error per task space, surprise detector | eq. 3.6–3.8 |
//! | [`progress`] | success rates over the last attempts, learning progress, competence | eq. 3.3–3.5, 3.24 |
//! | [`scheduler`] | the bandit that picks the final task | eq. 3.9–3.11 |
//! | [`task_planner`] | the matrix B and the backtracked task chain | eq. 3.12–3.13 |
//! | [`goal_proposal`] | the attention networks `G_{ℓ→k}`, their targets and sub-goals | eq. 3.14–3.18 |
//! | [`her`] | hindsight relabelling of the skills' transitions ("future") | beyond the thesis |
//! | [`baseline`] | learned, oracle (Fig. 3.11) or no task planning | 3.4 |
//! | [`agent`] | the step API: [`ActSnapshot`] begins, acts in and advances a [`Trial`]; [`Learner`] learns from finished trials and publishes snapshots; [`CwycAgent`] runs whole trials on an [`Env`](foresight_envs::Env) | Alg. 1 |
//!
//! Every choice the thesis leaves open is a field of [`CwycConfig`] (serde, defaults = the
//! thesis' values where it gives them):
//! success rate over the last `Z` = 10 attempts, divided by `Z` as in eq. 3.4; progress
//! `ρ = sr(i) − sr(i−Z)` per window (so that β = 0.1 is small against it, as 3.2.3 says; not
//! normalised over tasks, which kept a mastered task's jitter on top). The scheduler adds
//! `q₀` = 0.01 to Q when drawing; past surprises fade by 0.99 per trial
//! (scheduler and planner). B has an explicit start column, empty windows count 0, `q₀` =
//! 1e-4; the chain is backtracked greedily on B (ties to the start; the ε-draw is uniform
//! among the candidates: the start and the tasks solved as a final task within their last
//! `Z` attempts, `solved_predecessors_only`), and a sub-task whose
//! sub-goal already holds when it becomes active leaves the chain (`skip_reached`: else a
//! hovering drone or an unmoved anvil counts as solved and B learns it as a prerequisite).
//! A surprise in task space `k` counts for `G_{ℓ→k}` at steps where `ℓ`'s skill ran or
//! `ℓ`'s entity moved (`goals.credit_moved`: every Warehouse skill drives the robot).
//! `G`'s pairs range over the task spaces' coordinates (`goals.inputs`), the ones a
//! sub-goal can move: over flags and velocities too it explains its positives by them.
//! Surprise moments are exact for 10⁴ derivatives, then exponential; none before 100.
//! Networks see inputs scaled to [−1, 1] by the bounds; the skills' reward is eq. 3.2 over
//! the half-range² (Q stays small). Sub-goals: exact least squares with ridge 1e-3 towards the current observation.
//! Beyond the thesis: hindsight relabelling of the skills' data ([`her`], on by default),
//! and surprise only once the forward model's training loss has settled ([`surprise`]).
//! The baselines of 3.4 are fields: [`Planning`] (oracle graph, flat SAC),
//! `surprise_enabled`, `scheduler.uniform`.

pub mod agent;
pub mod baseline;
pub mod goal_proposal;
pub mod her;
pub mod net;
pub mod progress;
pub mod sac;
pub mod scheduler;
pub mod surprise;
pub mod task_planner;

use serde::{Deserialize, Serialize};

pub use agent::{
    ActSnapshot, CwycAgent, CwycError, Learner, LearnerState, StepOutcome, Trial, TrialReport,
};
pub use baseline::{OracleGraph, Planning};
pub use goal_proposal::{GoalInputs, GoalNet, GoalNetConfig};
pub use her::HerConfig;
pub use progress::{Competence, ProgressConfig};
pub use sac::{ActScratch, SacActor, SacConfig, SacSkill};
pub use scheduler::{Scheduler, SchedulerConfig};
pub use surprise::{ForwardModel, SurpriseConfig, SurpriseDetector};
pub use task_planner::{PlannerConfig, TaskPlanner};

/// All CWYC hyper-parameters (Table B.1 for Warehouse, plus the choices the thesis leaves
/// open).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CwycConfig {
    /// δ: a (sub-)goal is reached within this distance (eq. 3.19; Table B.1: 1.0).
    pub delta: f32,
    /// Whether surprise feeds scheduler, planner and goal networks (false: CWYC without
    /// surprise, CWYC^{s−}).
    pub surprise_enabled: bool,
    /// Goal-conditioned SAC skills.
    pub sac: SacConfig,
    /// Forward model and surprise.
    pub surprise: SurpriseConfig,
    /// Success rates and learning progress.
    pub progress: ProgressConfig,
    /// Task scheduler.
    pub scheduler: SchedulerConfig,
    /// Task planner.
    pub planner: PlannerConfig,
    /// Goal-proposal networks.
    pub goals: GoalNetConfig,
    /// Hindsight relabelling of the skills' transitions.
    pub her: HerConfig,
    /// Learned, oracle or no task planning (the baselines).
    pub planning: Planning,
    /// Drop from a trial's chain a sub-task whose sub-goal already holds when it becomes
    /// active (not in the thesis; see [`ActSnapshot`]).
    pub skip_reached: bool,
}

impl Default for CwycConfig {
    fn default() -> Self {
        Self {
            delta: 1.0,
            surprise_enabled: true,
            sac: SacConfig::default(),
            surprise: SurpriseConfig::default(),
            progress: ProgressConfig::default(),
            scheduler: SchedulerConfig::default(),
            planner: PlannerConfig::default(),
            goals: GoalNetConfig::default(),
            her: HerConfig::default(),
            planning: Planning::Learned,
            skip_reached: true,
        }
    }
}

/// Per-coordinate affine scaling into roughly `[−1, 1]` from finite bounds (unit scale
/// where a bound is infinite), shared by the networks' inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct Scaling {
    /// Centre per coordinate.
    pub center: Vec<f32>,
    /// Half-range per coordinate (> 0).
    pub half: Vec<f32>,
}

impl Scaling {
    /// From bounds.
    pub fn from_bounds(low: &[f32], high: &[f32]) -> Self {
        let (center, half) = low
            .iter()
            .zip(high)
            .map(|(&l, &h)| {
                if l.is_finite() && h.is_finite() && h > l {
                    ((l + h) / 2.0, (h - l) / 2.0)
                } else {
                    (0.0, 1.0)
                }
            })
            .unzip();
        Self { center, half }
    }

    /// Writes the scaled `x` into `out`.
    pub fn apply(&self, x: &[f32], out: &mut [f32]) {
        for (((o, &v), &c), &h) in out.iter_mut().zip(x).zip(&self.center).zip(&self.half) {
            *o = (v - c) / h;
        }
    }

    /// Dimension.
    pub fn dim(&self) -> usize {
        self.center.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The defaults are Table B.1's values; an empty spec gives them, a partial one
    /// overrides only what it names, an unknown field is refused.
    #[test]
    fn defaults_are_table_b1_and_specs_override_by_field() {
        let c = CwycConfig::default();
        assert_eq!(c.delta, 1.0);
        assert_eq!(
            (
                c.sac.lr,
                c.sac.batch_size,
                c.sac.discount,
                c.sac.reward_scale
            ),
            (3e-4, 64, 0.99, 5.0)
        );
        assert_eq!(
            (c.sac.tau, c.sac.target_interval, c.sac.buffer_size),
            (5e-3, 1, 1_000_000)
        );
        assert_eq!(
            (c.sac.layers, c.sac.layer_size, c.sac.train_iterations),
            (2, 256, 200)
        );
        assert_eq!(
            (
                c.surprise.theta,
                c.surprise.lr,
                c.surprise.layers,
                c.surprise.layer_size
            ),
            (5.0, 1e-4, 9, 100)
        );
        assert_eq!(
            (c.scheduler.beta, c.scheduler.lr, c.scheduler.random_eps),
            (0.1, 0.1, 0.05)
        );
        assert_eq!(
            (c.planner.gamma, c.planner.window, c.planner.sampling_eps),
            (1e-3, 100, 0.05)
        );
        assert_eq!(
            (
                c.goals.lr,
                c.goals.batch_size,
                c.goals.train_iterations,
                c.goals.gamma_init
            ),
            (1e-4, 64, 100, 1.0)
        );
        let empty: CwycConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(empty, c);
        let partial: CwycConfig =
            serde_json::from_str(r#"{"progress": {"window": 20}, "scheduler": {"uniform": true}}"#)
                .unwrap();
        assert_eq!(partial.progress.window, 20);
        assert!(partial.scheduler.uniform);
        assert_eq!(partial.scheduler.beta, 0.1);
        assert!(serde_json::from_str::<CwycConfig>(r#"{"sac": {"lr2": 1}}"#).is_err());
    }
}
