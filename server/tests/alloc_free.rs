//! The planner's inner loop does not allocate: once a rollout workspace has grown to a
//! request, an ensemble rollout (TS1 and TS∞ with the PETSUS mean path, on two rayon
//! threads) on the packed kernel (AVX-512 or AVX2) makes no heap allocation at all, and a whole iCEM
//! planning step on the learned ensemble, in a running episode, allocates at most 4 times
//! (measured: 2), at budget 100 as at 1000.
//!
//! The sgemm fallback (the generic path, layers wider than 512) is the exception this
//! test pins down: `matrixmultiply` allocates its packing buffer once per product (one
//! per layer, member, rollout task and step), and nothing else in the rollout does.
//!
//! A counting global allocator sees every thread's allocations, so this binary holds a
//! single test (no other test may run concurrently in the process). It re-runs itself
//! with `FORESIGHT_ISA` forced to every lower path the CPU has.

use std::ops::ControlFlow;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use foresight_proto::{EnsembleSpec, Propagation};
use foresight_server::model::{Ensemble, RolloutRequest, RolloutWorkspace};
use foresight_server::planning::bench::agent_spec;
use foresight_server::planning::{EnsembleModel, EpisodeMemory, PlanInput, Planner};

mod counting_alloc;
use counting_alloc::{allocations_in, assert_counting};

#[test]
fn rollouts_do_not_allocate_and_a_planning_step_barely_does() {
    assert_counting();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    pool.install(|| {
        let (od, ad, h) = (18usize, 6usize, 30usize);
        // The path the kernel dispatches to (a forced FORESIGHT_ISA included).
        use foresight_server::model::kernel::{isa, Isa};
        let packed_path = isa() >= Isa::Avx2;
        // 200 wide: the packed kernel where the path has one; 520 wide: sgemm.
        for width in [200u32, 520] {
            let packed = packed_path && width <= 512;
            let spec = EnsembleSpec {
                members: 5,
                hidden_layers: 2,
                hidden_width: width,
                particles: 5,
                ..Default::default()
            };
            let ens = Ensemble::new(&spec, od, ad, 3).unwrap();
            assert_eq!(
                ens.packed().is_some(),
                packed,
                "width {width} on {isa:?}",
                isa = isa()
            );
            let mut ws = RolloutWorkspace::default();
            let obs = vec![0.1f32; od];
            for (prop, n_seq) in [(Propagation::Ts1, 43), (Propagation::TsInf, 37)] {
                let actions: Vec<f32> = (0..n_seq * h * ad)
                    .map(|i| ((i % 13) as f32 / 6.5 - 1.0) * 0.7)
                    .collect();
                let req = |seed: u64| RolloutRequest {
                    start_obs: &obs,
                    actions: &actions,
                    n_seq,
                    horizon: h,
                    particles: 5,
                    propagation: prop,
                    uncertainty: true,
                    seed,
                };
                let visited = AtomicUsize::new(0);
                let on_step = |_: &foresight_server::model::RolloutStep<'_>| {
                    visited.fetch_add(1, Ordering::Relaxed);
                    ControlFlow::Continue(())
                };
                // Warm-up: the workspace grows to the request.
                assert!(ens.rollout_until(&req(1), &mut ws, on_step).unwrap());
                let before = visited.load(Ordering::Relaxed);
                let n = allocations_in(|| {
                    for seed in 2..5 {
                        assert!(ens.rollout_until(&req(seed), &mut ws, on_step).unwrap());
                    }
                });
                // One report per rollout task and step (a task handed part of its
                // sequences to an idle worker makes two from then on).
                let reports = visited.load(Ordering::Relaxed) - before;
                assert!(reports >= 3 * 2 * h, "two tasks per rollout at least");
                // sgemm: at most one packing buffer per product (reports × 5 members × 3
                // layers).
                let bound = if packed { 0 } else { reports * 5 * 3 };
                assert!(
                    n <= bound,
                    "width {width}, {prop:?}: {n} allocations in 3 rollouts (bound {bound})"
                );
            }
        }

        // A whole planning step (iCEM, learned ensemble, RAZER uncertainty on), steps 3..
        // of an episode, at budgets 100 and 1000 (40 vs 270 samples per iteration).
        let espec = EnsembleSpec {
            members: 5,
            hidden_layers: 2,
            hidden_width: 64,
            particles: 5,
            ..Default::default()
        };
        let ens = Arc::new(Ensemble::new(&espec, 18, 6, 5).unwrap());
        let model = EnsembleModel::new(ens, &espec);
        let mut per_step = Vec::new();
        for budget in [100u32, 1000] {
            // The bench's agent (HalfCheetah-like declarative cost), with RAZER's
            // aleatoric term so the mean path runs.
            let mut spec = agent_spec(18, 6, budget, 20);
            spec.cost.aleatoric_weight = 0.1;
            let planner = Planner::new(&spec).unwrap();
            let mut mem = EpisodeMemory::default();
            let obs = vec![0.1f32; 18];
            let step = |seed: u64, mem: &mut EpisodeMemory| {
                let input = PlanInput {
                    observation: &obs,
                    goal: None,
                    deadline: None,
                    seed,
                };
                planner.plan(&model, &input, mem).unwrap();
            };
            for seed in 0..3 {
                step(seed, &mut mem);
            }
            let n = allocations_in(|| {
                for seed in 3..8 {
                    step(seed, &mut mem);
                }
            });
            per_step.push(n / 5);
        }
        println!("allocations per planning step at budgets 100, 1000: {per_step:?}");
        if packed_path {
            // Measured: 2 per step at either budget.
            assert!(
                per_step.iter().all(|&n| n <= 4),
                "a planning step allocates {per_step:?} times"
            );
        }
    });
    // Every lower path this CPU has: the binary re-runs this test with the path forced
    // (after the measurements, so the re-run's own allocations are not counted).
    use foresight_server::model::kernel::{dispatch::ISA_ENV, isa, Isa};
    if std::env::var_os(ISA_ENV).is_none() {
        for lower in [Isa::Avx2, Isa::Generic].into_iter().filter(|&l| l < isa()) {
            let out = std::process::Command::new(std::env::current_exe().unwrap())
                .env(ISA_ENV, lower.name())
                .args([
                    "--exact",
                    "rollouts_do_not_allocate_and_a_planning_step_barely_does",
                    "--nocapture",
                ])
                .output()
                .unwrap();
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(
                out.status.success() && stdout.contains("1 passed"),
                "on {lower:?}:\n{stdout}\n{}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
    }
}
