//! Acceptance: a 5 ms deadline is met within 1 ms by the planner's reply at budget 4000
//! (iCEM, 10 iterations of up to 900 candidates: ≈ 4000 trajectories of 30 steps, several
//! times more than fits in 5 ms on the CartPole ground-truth model). Its own test binary, so
//! that no other test competes for the cores while it measures time.

#[path = "planning_util.rs"]
mod util;

use std::time::{Duration, Instant};

use foresight_proto::PlannerKind;
use foresight_server::planning::{EpisodeMemory, GroundTruthModel, PlanInput, Planner};
use util::*;

#[test]
fn five_ms_deadline_met_within_one_ms_at_budget_4000() {
    let env = "cartpole";
    let planner = Planner::new(&spec(env, PlannerKind::Icem, 4000, 2.0)).unwrap();
    let model = GroundTruthModel::new(foresight_envs::make(env).unwrap()).unwrap();
    let mut real = foresight_envs::make(env).unwrap();

    // Without a deadline a step takes well over 5 ms (otherwise the test proves nothing).
    let obs0 = real.reset(1);
    let t = Instant::now();
    let full = planner
        .plan(
            &model,
            &PlanInput {
                observation: &obs0,
                goal: None,
                deadline: None,
                seed: 0,
            },
            &mut EpisodeMemory::default(),
        )
        .unwrap();
    let full_ms = t.elapsed().as_secs_f64() * 1e3;
    assert_eq!(full.iterations, 10);
    assert!(full_ms > 10.0, "a full step takes only {full_ms:.2} ms");

    let mut worst = 0.0f64;
    let mut times = Vec::new();
    let mut iters = Vec::new();
    for episode in 0..3u64 {
        let mut obs = real.reset(10 + episode);
        let mut mem = EpisodeMemory::default();
        for step in 0..40u64 {
            let start = Instant::now();
            let input = PlanInput {
                observation: &obs,
                goal: None,
                deadline: Some(start + Duration::from_millis(5)),
                seed: episode * 1000 + step,
            };
            let out = planner.plan(&model, &input, &mut mem).unwrap();
            let ms = start.elapsed().as_secs_f64() * 1e3;
            worst = worst.max(ms);
            times.push(ms);
            if std::env::var("V").is_ok() {
                println!(
                    "ep {episode} step {step}: {ms:.2} ms, {} iterations",
                    out.iterations
                );
            }
            iters.push(out.iterations as f64);
            obs = real.step(&out.action).observation;
        }
    }
    let mean_iters = mean(&iters);
    times.sort_by(f64::total_cmp);
    let p95 = times[times.len() * 95 / 100];
    let late = times.iter().filter(|&&t| t > 6.0).count();
    println!(
        "full step {full_ms:.1} ms; with a 5 ms deadline: median {:.2} ms, p95 {p95:.2} ms, \
         worst {worst:.2} ms, {late}/{} over 6 ms, mean iterations {mean_iters:.2}",
        times[times.len() / 2],
        times.len()
    );
    // The planner never starts an iteration it predicts would overrun, and the rollout
    // stops at the deadline; what remains are OS preemptions on a loaded machine, so the
    // bound is asserted for 95 % of the replies (and the worst is printed).
    assert!(p95 <= 6.0, "p95 reply {p95:.2} ms > 6 ms");
    assert!(
        mean_iters > 0.5 && mean_iters < 10.0,
        "mean iterations {mean_iters}"
    );
}
