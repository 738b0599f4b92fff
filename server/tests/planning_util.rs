//! Shared helpers of the planning acceptance tests (included with `#[path]`).
#![allow(dead_code)]

use foresight_envs::Env;
use foresight_proto::{AgentSpec, PlannerKind};
use foresight_server::planning::{EpisodeMemory, GroundTruthModel, PlanInput, Planner};

/// A resolved spec for an environment of the registry.
pub fn spec(env: &str, kind: PlannerKind, budget: u32, beta: f32) -> AgentSpec {
    let e = foresight_envs::make(env).expect("env");
    let mut s = AgentSpec::for_env("test", env);
    s.obs_dim = e.obs_dim() as u32;
    s.act_dim = e.act_dim() as u32;
    s.action_low = e.action_space().low.clone();
    s.action_high = e.action_space().high.clone();
    s.planner.kind = kind;
    s.planner.budget = budget;
    s.planner.beta = beta;
    s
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
}

/// Runs one closed-loop episode of at most `steps` with the planner on `model`, in the
/// real env `real` reset with `seed`.
pub fn run_episode(
    planner: &Planner,
    model: &GroundTruthModel,
    real: &mut dyn Env,
    seed: u64,
    steps: u32,
) -> Episode {
    run_episode_until(planner, model, real, seed, steps, |_| false)
}

/// [`run_episode`] that also stops when `stop(observation)` says so.
pub fn run_episode_until(
    planner: &Planner,
    model: &GroundTruthModel,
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
            seed: seed.wrapping_mul(1_000_003).wrapping_add(t as u64),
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

/// Mean of a slice.
pub fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len().max(1) as f64
}

/// The environment variable `name` parsed as a `T`, or `default` if unset or unparsable
/// (knobs of the ignored `explore` tests).
pub fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}
