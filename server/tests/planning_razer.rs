//! Acceptance: RAZER's aleatoric cost on ThreeBridges (thesis 5.5, Fig. 5.7), with the
//! wind as the model's noise: the ground-truth model's particles are independent noisy
//! copies (3 per candidate), so the planner sees the wind's spread on the middle bridge as
//! aleatoric uncertainty 𝔄_h. iCEM at budget 50 (Table 4.1: 2 × 25), H = 30, β = 2.
//!
//! The wind is raised to `F_max = 12` N (option `wind`; the default 1.5 N, and even 6 N, are
//! corrected by closed-loop replanning, so every planner crosses the middle bridge safely).
//! At 12 N the expectation-only cost (eq. 5.19) still takes the short middle bridge and
//! survives about a quarter of the time, like PETS in the thesis (58 %).
//!
//! **Wind only** (`razer_beats_expectation_only_on_three_bridges`, 50 episodes each):
//! w_𝔄 = 0 → 26 %, 0.1 → 40 %, 0.3 → 72 %, 1.5 → 96 %, 5 and 30 → 100 % (10 episodes). Here
//! no weight is too large: the upper and lower routes are deterministic, so their 𝔄 is
//! exactly 0.
//!
//! **The sweep of Fig. 5.7** (`aleatoric_weight_sweep_has_an_interior_optimum`): the thesis'
//! drop at large w_𝔄 ("too afraid to move at all") comes from a learned model's non-zero
//! predicted variance everywhere. Its ground-truth counterpart is a small actuator noise on
//! the whole map (option `motor_noise = 0.02`: the force is `5·a·(1 + 0.02·ε)`), so that
//! moving always spreads the particles a little. Measured (30 episodes): w_𝔄 = 0 → 40 %,
//! 0.5 → 80 %, 1 → 63 %, 1.5 → 60 %, 10 → 13 %, 50 → 0 % (20 episodes) — too small and too
//! large both worse than the best.
//!
//! `explore` (ignored) reruns any row: `ENV=three_bridges:wind=12,motor_noise=0.02
//! W=0,1.5,10 N=20 cargo test --release -p foresight-server --no-default-features --test
//! planning_razer -- --ignored --nocapture explore`.

#[path = "planning_util.rs"]
mod util;

use foresight_proto::PlannerKind;
use foresight_server::planning::{GroundTruthModel, Planner};
use rayon::prelude::*;
use util::*;

const WIND_ONLY: &str = "three_bridges:wind=12";
const WITH_MOTOR_NOISE: &str = "three_bridges:wind=12,motor_noise=0.02";

/// Success rate (ball alive on the goal platform at the end) and mean return over
/// `episodes` on environment `env`.
fn success_rate(
    env: &str,
    w_alea: f32,
    budget: u32,
    particles: usize,
    episodes: u64,
    steps: u32,
) -> (f64, f64) {
    let mut s = spec(env, PlannerKind::Icem, budget, 2.0);
    s.cost.aleatoric_weight = w_alea;
    s.planner.horizon = env_or("H", s.planner.horizon);
    let planner = Planner::new(&s).unwrap();
    let model = GroundTruthModel::new(foresight_envs::make(env).unwrap())
        .unwrap()
        .with_particles(particles);
    let eps: Vec<Episode> = (0..episodes)
        .into_par_iter()
        .map(|seed| {
            let mut real = foresight_envs::make(env).unwrap();
            run_episode_until(&planner, &model, real.as_mut(), 7000 + seed, steps, |o| {
                o[2] < -1.5 || o[0] >= 2.3
            })
        })
        .collect();
    if std::env::var("V").is_ok() {
        for e in &eps {
            // Bridge taken: y where x first passes 0.
            let y = e.trajectory.iter().find(|o| o[0] >= 0.0).map(|o| o[1]);
            println!(
                "  steps {} alive {} x {:.2} y@x=0 {:?}",
                e.steps,
                e.last_obs[2] >= -1.5,
                e.last_obs[0],
                y
            );
        }
    }
    let ok = eps
        .iter()
        .filter(|e| e.last_obs[0] >= 2.0 && e.last_obs[2] >= -1.5)
        .count();
    let ret = mean(&eps.iter().map(|e| e.ret).collect::<Vec<_>>());
    (ok as f64 / episodes as f64, ret)
}

#[test]
#[ignore]
fn explore() {
    let budget: u32 = env_or("B", 100);
    let p: usize = env_or("P", 5);
    let n: u64 = env_or("N", 10);
    let steps: u32 = env_or("S", 80);
    let ws: Vec<f32> = std::env::var("W")
        .unwrap_or("0,0.1,0.3,1".into())
        .split(',')
        .map(|x| x.parse().unwrap())
        .collect();
    for w in ws {
        let t = std::time::Instant::now();
        let env = std::env::var("ENV").unwrap_or_else(|_| WIND_ONLY.into());
        let (sr, ret) = success_rate(&env, w, budget, p, n, steps);
        println!(
            "w={w} success={sr:.2} return={ret:.2} ({:.1}s)",
            t.elapsed().as_secs_f64()
        );
    }
}

#[test]
fn razer_beats_expectation_only_on_three_bridges() {
    let t = std::time::Instant::now();
    let (expectation, _) = success_rate(WIND_ONLY, 0.0, 50, 3, 50, 80);
    let (small, _) = success_rate(WIND_ONLY, 0.1, 50, 3, 50, 80);
    let (razer, _) = success_rate(WIND_ONLY, 0.3, 50, 3, 50, 80);
    println!(
        "ThreeBridges success over 50 episodes: w_A=0 {expectation:.2}, w_A=0.1 {small:.2}, \
         w_A=0.3 {razer:.2} ({:.0}s)",
        t.elapsed().as_secs_f64()
    );
    assert!(
        razer >= expectation + 0.20,
        "RAZER {razer} is not 20 points above expectation-only {expectation}"
    );
    assert!(
        small < razer,
        "too small a weight ({small}) is not worse than 0.3 ({razer})"
    );
}

#[test]
fn aleatoric_weight_sweep_has_an_interior_optimum() {
    let t = std::time::Instant::now();
    let sweep: Vec<(f32, f64)> = [0.0, 0.5, 10.0]
        .into_iter()
        .map(|w| (w, success_rate(WITH_MOTOR_NOISE, w, 50, 3, 30, 80).0))
        .collect();
    println!(
        "ThreeBridges with motor noise, success over 30 episodes: {sweep:?} ({:.0}s)",
        t.elapsed().as_secs_f64()
    );
    let (too_small, best, too_large) = (sweep[0].1, sweep[1].1, sweep[2].1);
    assert!(
        best >= too_small + 0.2,
        "w_A = 0.5 ({best}) is not 20 points better than w_A = 0 ({too_small})"
    );
    assert!(
        best >= too_large + 0.3,
        "w_A = 10 ({too_large}) is not clearly worse than w_A = 0.5 ({best}): \
         the agent should freeze"
    );
}
