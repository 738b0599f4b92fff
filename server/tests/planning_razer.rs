//! Acceptance: RAZER's aleatoric cost on ThreeBridges (thesis 5.5, Fig. 5.7), with the
//! wind as the model's noise: the ground-truth model's particles are independent noisy
//! copies, so the planner sees the wind's spread as aleatoric uncertainty.

#[path = "planning_util.rs"]
mod util;

use foresight_proto::PlannerKind;
use foresight_server::planning::{GroundTruthModel, Planner};
use rayon::prelude::*;
use util::*;

fn env_name() -> String {
    std::env::var("ENV").unwrap_or_else(|_| "three_bridges:wind=3".into())
}

/// Success rate (ball alive on the goal platform at the end) over `episodes`.
fn success_rate(
    w_alea: f32,
    budget: u32,
    particles: usize,
    episodes: u64,
    steps: u32,
) -> (f64, f64) {
    let mut s = spec(&env_name(), PlannerKind::Icem, budget, 2.0);
    s.cost.aleatoric_weight = w_alea;
    if let Some(h) = std::env::var("H").ok().and_then(|v| v.parse().ok()) {
        s.planner.horizon = h;
    }
    let planner = Planner::new(&s).unwrap();
    let model = GroundTruthModel::new(foresight_envs::make(&env_name()).unwrap())
        .unwrap()
        .with_particles(particles);
    let eps: Vec<Episode> = (0..episodes)
        .into_par_iter()
        .map(|seed| {
            let mut real = foresight_envs::make(&env_name()).unwrap();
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
    let budget: u32 = std::env::var("B")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100);
    let p: usize = std::env::var("P")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    let n: u64 = std::env::var("N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10);
    let steps: u32 = std::env::var("S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(80);
    let ws: Vec<f32> = std::env::var("W")
        .unwrap_or("0,0.1,0.3,1".into())
        .split(',')
        .map(|x| x.parse().unwrap())
        .collect();
    for w in ws {
        let t = std::time::Instant::now();
        let (sr, ret) = success_rate(w, budget, p, n, steps);
        println!(
            "w={w} success={sr:.2} return={ret:.2} ({:.1}s)",
            t.elapsed().as_secs_f64()
        );
    }
}
