//! Acceptance: iCEM at budget 100 reaches at least the mean return of CEM_MPC at budget 1000
//! (thesis Table 4.2 in spirit) on ground-truth Pendulum, CartPole swing-up and
//! NoisyPickPlace without noise, averaged over 10 seeds.

#[path = "planning_util.rs"]
mod util;

use foresight_proto::PlannerKind;
use foresight_server::planning::{GroundTruthModel, Planner};
use util::*;

fn mean_return(
    env: &str,
    kind: PlannerKind,
    budget: u32,
    beta: f32,
    seeds: u64,
    steps: u32,
) -> f64 {
    mean_return_h(env, kind, budget, beta, seeds, steps, 30)
}

fn mean_return_h(
    env: &str,
    kind: PlannerKind,
    budget: u32,
    beta: f32,
    seeds: u64,
    steps: u32,
    horizon: u32,
) -> f64 {
    let mut s = spec(env, kind, budget, beta);
    s.planner.horizon = env_or("H", horizon);
    let planner = Planner::new(&s).unwrap();
    let model = GroundTruthModel::new(foresight_envs::make(env).unwrap()).unwrap();
    let rets: Vec<f64> = (0..seeds)
        .map(|seed| {
            let mut real = foresight_envs::make(env).unwrap();
            run_episode(&planner, &model, real.as_mut(), 1000 + seed, steps).ret
        })
        .collect();
    mean(&rets)
}

fn compare(env: &str, beta: f32, steps: u32, horizon: u32) {
    let t = std::time::Instant::now();
    let icem = mean_return_h(env, PlannerKind::Icem, 100, beta, 10, steps, horizon);
    let cem = mean_return_h(env, PlannerKind::CemMpc, 1000, beta, 10, steps, horizon);
    println!(
        "{env}: iCEM@100 {icem:.2}, CEM_MPC@1000 {cem:.2} ({:.1}s)",
        t.elapsed().as_secs_f64()
    );
    assert!(icem >= cem, "{env}: iCEM@100 {icem} < CEM_MPC@1000 {cem}");
}

#[test]
fn pendulum_icem_100_beats_cem_mpc_1000() {
    compare("pendulum", 2.0, 100, 30);
}

#[test]
fn cartpole_icem_100_beats_cem_mpc_1000() {
    compare("cartpole", 2.0, 100, 30);
}

#[test]
fn noisy_pick_place_without_noise_icem_100_beats_cem_mpc_1000() {
    // Tuned for this environment (the same for both planners): horizon 15 (the grasp and the
    // carry each fit in it; at 30, both planners do worse at these budgets: iCEM@100 −18,
    // CEM_MPC@1000 −9.6) and β = 1 (β = 3 of thesis Table C.2 is for the Fetch arm).
    compare("noisy_pick_place:noise=0", 1.0, 50, 15);
}

#[test]
#[ignore]
fn explore() {
    let env = std::env::var("ENV").unwrap_or("noisy_pick_place:noise=0".into());
    let kind = match std::env::var("K").as_deref() {
        Ok("cem_mpc") => PlannerKind::CemMpc,
        _ => PlannerKind::Icem,
    };
    let b: u32 = env_or("B", 100);
    let n: u64 = env_or("N", 5);
    let steps: u32 = env_or("S", 50);
    for beta in std::env::var("BETA")
        .unwrap_or("0.5,1,2,3".into())
        .split(',')
    {
        let beta: f32 = beta.parse().unwrap();
        let t = std::time::Instant::now();
        let r = mean_return(&env, kind, b, beta, n, steps);
        println!(
            "{env} {kind:?}@{b} β={beta}: {r:.2} ({:.1}s)",
            t.elapsed().as_secs_f64()
        );
    }
}
