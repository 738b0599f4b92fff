//! Closed-loop episodes of a planner in a simulator, shared by the experiments and the
//! planning acceptance tests.

use foresight_envs::Env;
use foresight_proto::{AgentSpec, PlannerKind};

use crate::planning::{EpisodeMemory, PlanInput, Planner, RolloutModel};

/// A resolved spec (dimensions and action bounds filled in) for an environment of the
/// registry, with the planner `kind`, `budget` and colored-noise exponent `beta`.
pub fn spec(env: &str, kind: PlannerKind, budget: u32, beta: f32) -> anyhow::Result<AgentSpec> {
    let e = foresight_envs::make(env)?;
    let mut s = AgentSpec::for_env("experiment", env);
    s.obs_dim = e.obs_dim() as u32;
    s.act_dim = e.act_dim() as u32;
    s.action_low = e.action_space().low.clone();
    s.action_high = e.action_space().high.clone();
    s.planner.kind = kind;
    s.planner.budget = budget;
    s.planner.beta = beta;
    Ok(s)
}

/// Result of one closed-loop episode.
#[derive(Debug, Clone, Default)]
pub struct Episode {
    /// Sum of rewards.
    pub ret: f64,
    /// Steps whose next observation lies in one of the env's safety regions.
    pub unsafe_steps: u32,
    /// Steps taken.
    pub steps: u32,
    /// Final observation.
    pub last_obs: Vec<f32>,
    /// Whether the episode terminated.
    pub terminated: bool,
    /// Mean planner iterations.
    pub iterations: f64,
    /// Observations visited (the start first).
    pub trajectory: Vec<Vec<f32>>,
    /// Actions taken.
    pub actions: Vec<Vec<f32>>,
}

/// Seed of step `t` of the episode seeded `seed`.
pub fn step_seed(seed: u64, t: u32) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(t as u64)
}

/// Runs one closed-loop episode of at most `steps` with the planner on `model`, in the
/// real env `real` reset with `seed`.
pub fn run_episode(
    planner: &Planner,
    model: &dyn RolloutModel,
    real: &mut dyn Env,
    seed: u64,
    steps: u32,
) -> Episode {
    run_episode_until(planner, model, real, seed, steps, |_| false)
}

/// [`run_episode`] that also stops when `stop(observation)` says so. Panics if the
/// planner refuses the model (a programming error of the experiment, not a result).
pub fn run_episode_until(
    planner: &Planner,
    model: &dyn RolloutModel,
    real: &mut dyn Env,
    seed: u64,
    steps: u32,
    stop: impl Fn(&[f32]) -> bool,
) -> Episode {
    let mut obs = real.reset(seed);
    let regions = real.safety_regions();
    let mut mem = EpisodeMemory::default();
    let mut ep = Episode::default();
    let mut next = vec![0.0f32; real.obs_dim()];
    let mut iters = 0u64;
    ep.trajectory.push(obs.clone());
    for t in 0..steps {
        let input = PlanInput {
            observation: &obs,
            goal: None,
            deadline: None,
            seed: step_seed(seed, t),
        };
        let out = planner.plan(model, &input, &mut mem).expect("plan");
        iters += out.iterations as u64;
        let info = real.step_into(&out.action, &mut next);
        ep.ret += info.reward as f64;
        ep.steps += 1;
        if regions.iter().any(|r| r.contains(&next)) {
            ep.unsafe_steps += 1;
        }
        std::mem::swap(&mut obs, &mut next);
        ep.trajectory.push(obs.clone());
        ep.actions.push(out.action);
        if stop(&obs) {
            break;
        }
        if info.terminated {
            ep.terminated = true;
            break;
        }
        if info.truncated {
            break;
        }
    }
    ep.iterations = iters as f64 / ep.steps.max(1) as f64;
    ep.last_obs = obs;
    ep
}
