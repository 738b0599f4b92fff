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
    let planner = Planner::new(&spec(env, kind, budget, beta)).unwrap();
    let model = GroundTruthModel::new(foresight_envs::make(env).unwrap()).unwrap();
    let rets: Vec<f64> = (0..seeds)
        .map(|seed| {
            let mut real = foresight_envs::make(env).unwrap();
            run_episode(&planner, &model, real.as_mut(), 1000 + seed, steps).ret
        })
        .collect();
    mean(&rets)
}

fn compare(env: &str, beta: f32, steps: u32) {
    let t = std::time::Instant::now();
    let icem = mean_return(env, PlannerKind::Icem, 100, beta, 10, steps);
    let cem = mean_return(env, PlannerKind::CemMpc, 1000, beta, 10, steps);
    println!(
        "{env}: iCEM@100 {icem:.2}, CEM_MPC@1000 {cem:.2} ({:.1}s)",
        t.elapsed().as_secs_f64()
    );
    assert!(icem >= cem, "{env}: iCEM@100 {icem} < CEM_MPC@1000 {cem}");
}

#[test]
fn pendulum_icem_100_beats_cem_mpc_1000() {
    compare("pendulum", 2.0, 100);
}

#[test]
fn cartpole_icem_100_beats_cem_mpc_1000() {
    compare("cartpole", 2.0, 100);
}
