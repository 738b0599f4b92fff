//! Environment throughput benchmark (what `foresight bench envs` prints).
//!
//! API:
//! - [`run`]`(name, steps, threads) -> BenchRow` (panics on an unknown name) and
//!   [`try_run`] (returns an error instead) benchmark one registered environment;
//! - [`run_all`]`(steps, threads)` benchmarks every environment of [`crate::registry`];
//! - [`BenchRow`] implements `Display` as one table row; [`BenchRow::HEADER`] is the header.
//!
//! Each measurement steps the environment `steps` times with uniformly random actions
//! (drawn up front, so RNG cost is not measured), resetting whenever an episode ends (resets
//! are included in the time). Single-threaded: one instance on the calling thread.
//! Multi-threaded: `threads` instances on `threads` OS threads (0 = all cores, from
//! `std::thread::available_parallelism`), each doing `steps` steps; the reported rate is the
//! total over all threads. The row also reports the mean cost of one snapshot and one restore
//! (what a ground-truth planner pays per candidate).

use std::fmt;
use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::{make, registry, Env, EnvError};

/// One benchmark result.
#[derive(Debug, Clone, PartialEq)]
pub struct BenchRow {
    /// Environment name.
    pub name: String,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Steps per measurement (per thread in the multi-threaded one).
    pub steps: u64,
    /// Steps per second on one thread.
    pub single_steps_per_s: f64,
    /// Threads used in the multi-threaded measurement.
    pub threads: usize,
    /// Total steps per second over all threads.
    pub multi_steps_per_s: f64,
    /// Mean time of one [`Env::snapshot`], microseconds.
    pub snapshot_us: f64,
    /// Mean time of one [`Env::restore`], microseconds.
    pub restore_us: f64,
}

impl BenchRow {
    /// Table header matching the `Display` of a row.
    pub const HEADER: &'static str = "env                  obs act   steps/s (1 thread) \
         steps/s (all threads) threads snapshot µs restore µs";

    /// Multi-threaded steps per second per thread.
    pub fn per_thread_steps_per_s(&self) -> f64 {
        self.multi_steps_per_s / self.threads.max(1) as f64
    }
}

impl fmt::Display for BenchRow {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{:<20} {:>3} {:>3} {:>20.0} {:>21.0} {:>7} {:>11.3} {:>10.3}",
            self.name,
            self.obs_dim,
            self.act_dim,
            self.single_steps_per_s,
            self.multi_steps_per_s,
            self.threads,
            self.snapshot_us,
            self.restore_us
        )
    }
}

fn actions(env: &dyn Env, seed: u64) -> Vec<f32> {
    let s = env.action_space();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = 4096 * s.dim();
    (0..n)
        .map(|i| {
            let d = i % s.dim();
            rng.random_range(s.low[d]..=s.high[d])
        })
        .collect()
}

/// Steps `env` `steps` times; returns the elapsed seconds.
fn drive(env: &mut dyn Env, steps: u64, seed: u64) -> f64 {
    let acts = actions(env, seed);
    let ad = env.act_dim();
    let n_act = acts.len() / ad;
    let mut obs = vec![0.0; env.obs_dim()];
    let mut episode = seed.wrapping_mul(1_000_003);
    env.reset(episode);
    let t = Instant::now();
    for i in 0..steps as usize {
        let k = (i % n_act) * ad;
        let info = env.step_into(&acts[k..k + ad], &mut obs);
        if info.terminated || info.truncated {
            episode += 1;
            env.reset(episode);
        }
    }
    std::hint::black_box(&obs);
    t.elapsed().as_secs_f64()
}

/// Benchmarks environment `name` (a registry spec, options allowed); see the module docs.
pub fn try_run(name: &str, steps: u64, threads: usize) -> Result<BenchRow, EnvError> {
    let mut env = make(name)?;
    let steps = steps.max(1);
    let threads = if threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        threads
    };
    // Warm up (allocations, caches), then measure.
    drive(&mut *env, (steps / 10).max(1), 1);
    let single = steps as f64 / drive(&mut *env, steps, 2);
    let t = Instant::now();
    std::thread::scope(|s| {
        for k in 0..threads {
            let mut e = env.boxed_clone();
            s.spawn(move || drive(&mut *e, steps, 3 + k as u64));
        }
    });
    let multi = (steps * threads as u64) as f64 / t.elapsed().as_secs_f64();
    // Snapshot and restore, mid-episode.
    env.reset(4);
    drive(&mut *env, 5, 4);
    let reps = 2000u32;
    let t = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(env.snapshot());
    }
    let snapshot_us = t.elapsed().as_secs_f64() * 1e6 / reps as f64;
    let snap = env.snapshot();
    let t = Instant::now();
    for _ in 0..reps {
        env.restore(&snap)?;
        std::hint::black_box(&*env);
    }
    let restore_us = t.elapsed().as_secs_f64() * 1e6 / reps as f64;
    Ok(BenchRow {
        name: env.name().to_string(),
        obs_dim: env.obs_dim(),
        act_dim: env.act_dim(),
        steps,
        single_steps_per_s: single,
        threads,
        multi_steps_per_s: multi,
        snapshot_us,
        restore_us,
    })
}

/// Benchmarks environment `name`; panics if there is no such environment (see [`try_run`]).
pub fn run(name: &str, steps: u64, threads: usize) -> BenchRow {
    try_run(name, steps, threads).unwrap_or_else(|e| panic!("bench {name}: {e}"))
}

/// Benchmarks every registered environment with its default options.
pub fn run_all(steps: u64, threads: usize) -> Vec<BenchRow> {
    registry()
        .iter()
        .map(|e| run(e.name, steps, threads))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_runs_and_reports() {
        let r = run("pendulum:max_steps=10", 2000, 2);
        assert_eq!(r.name, "pendulum");
        assert_eq!((r.obs_dim, r.act_dim, r.threads), (3, 1, 2));
        assert!(r.single_steps_per_s > 0.0 && r.multi_steps_per_s > 0.0);
        assert!(format!("{r}").starts_with("pendulum"));
        assert!(try_run("nope", 10, 1).is_err());
    }
}
