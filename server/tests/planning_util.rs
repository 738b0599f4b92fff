//! Shared helpers of the planning acceptance tests (included with `#[path]`).
#![allow(dead_code)]

use foresight_proto::{AgentSpec, PlannerKind};

// Not every test binary that includes this file uses all of them.
#[allow(unused_imports)]
pub use foresight_server::experiment::episode::{run_episode, run_episode_until, Episode};

/// A resolved spec for an environment of the registry.
pub fn spec(env: &str, kind: PlannerKind, budget: u32, beta: f32) -> AgentSpec {
    foresight_server::experiment::episode::spec(env, kind, budget, beta).expect("env")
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
