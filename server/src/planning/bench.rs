//! Planning benchmark (`foresight bench plan`): iCEM planning steps on the learned ensemble
//! at HalfCheetah sizes (obs 18, act 6, H = 30; by default 5 members × 4 × 200 SiLU, the
//! ensemble of [`Options`] otherwise, such as the thesis' Table D.1 5 × 6 × 400), budgets
//! 100 / 300 / 1000 with 5 and 20 particles per candidate, against this machine's sgemm
//! peak measured in the same run (interleaved with the planning steps: one sgemm repetition
//! before every step, best repetition of the run). Steps run on a pool worker, as in the
//! daemon.
//!
//! The ensemble is freshly initialised (untrained weights cost the same to evaluate); the
//! cost is a declarative HalfCheetah-like cost (−velocity coordinate plus an action
//! penalty), so no simulator is needed. The PETSUS mean path is on (as for RAZER): each
//! candidate costs `P + E` network rows per step; with [`Options::pets`] it is off, as in a
//! plain PETS planner (`P` rows per candidate and step), for equal-work comparisons with
//! other planners. FLOPs count the network matrix products only (2 × multiply–adds per
//! row). The report names the kernel path ([`crate::model::kernel::Isa::inference_path`])
//! and the peak it measured; the peak is matrixmultiply's sgemm, which picks its own
//! instruction set (a forced `FORESIGHT_ISA` lowers the ensemble's path, not the peak).
//!
//! Run it with `foresight bench plan` (or, from the repository, `cargo test --release -p
//! foresight-server planning::bench -- --ignored --nocapture`). The table gives, per budget
//! and particle count, the median and best milliseconds per planning step, the network rows
//! (one member, one input) per second, the achieved GFLOP/s and their ratio to the run's sgemm peak, at the
//! median step and at the best one. Timings move with other load on the host (the median
//! of a row moves, the best sgemm repetition much less; the best step against the best
//! peak compares the least disturbed repetition of each), so compare rows of one run and
//! repeat.

use std::sync::Arc;
use std::time::Instant;

use foresight_proto::{
    AgentSpec, CostSpec, CostTerm, DeclarativeCost, EnsembleSpec, PlannerKind, TaskCost,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use super::{EnsembleModel, EpisodeMemory, PlanError, PlanInput, Planner};
use crate::model::Ensemble;

/// What to measure.
#[derive(Debug, Clone, Serialize)]
pub struct Options {
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Ensemble members.
    pub members: u32,
    /// Hidden layers per member.
    pub hidden_layers: u32,
    /// Hidden width.
    pub hidden_width: u32,
    /// Planning horizon.
    pub horizon: u32,
    /// iCEM budgets (thesis Table 4.1).
    pub budgets: Vec<u32>,
    /// Particles per candidate.
    pub particles: Vec<u32>,
    /// Minimum measured time per row, seconds (at least 3 planning steps are timed).
    pub min_seconds: f64,
    /// Plan without the PETSUS mean path (what a plain PETS planner computes).
    pub pets: bool,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            obs_dim: 18,
            act_dim: 6,
            members: 5,
            hidden_layers: 4,
            hidden_width: 200,
            horizon: 30,
            budgets: vec![100, 300, 1000],
            particles: vec![5, 20],
            min_seconds: 1.0,
            pets: false,
        }
    }
}

/// One measured configuration.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// iCEM budget.
    pub budget: u32,
    /// Particles per candidate.
    pub particles: u32,
    /// Iterations per step.
    pub iterations: u32,
    /// Candidate sequences simulated per step.
    pub trajectories: usize,
    /// Median milliseconds per planning step.
    pub ms_per_step: f64,
    /// Best milliseconds per planning step.
    pub best_ms_per_step: f64,
    /// Network rows (one member, one input) evaluated per second, at the median.
    pub model_evals_per_s: f64,
    /// Achieved GFLOP/s of the network products, at the median.
    pub gflops: f64,
    /// `gflops / peak_gflops`.
    pub ratio_to_peak: f64,
    /// The best step's GFLOP/s over `peak_gflops`: the least disturbed repetition of each,
    /// which on a loaded host compares like with like better than the median.
    pub best_ratio_to_peak: f64,
}

/// Result of [`run`].
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Rayon threads.
    pub threads: usize,
    /// The kernel path the ensemble ran ([`crate::model::kernel::Isa::inference_path`]).
    pub path: String,
    /// sgemm peak (1500×200×200 split over all threads), GFLOP/s.
    pub peak_gflops: f64,
    /// The options measured.
    pub options: Options,
    /// One row per budget × particles.
    pub rows: Vec<Row>,
}

impl Report {
    /// A plain-text table.
    pub fn table(&self) -> String {
        let mut s = format!(
            "threads {}, path {}, ensemble {} × {} × {}, {}, sgemm peak {:.1} GFLOP/s\n{:>7} {:>9} {:>5} {:>6} {:>10} {:>10} {:>14} {:>9} {:>7} {:>7}\n",
            self.threads,
            self.path,
            self.options.members,
            self.options.hidden_layers,
            self.options.hidden_width,
            if self.options.pets {
                "PETS (no mean path)"
            } else {
                "PETSUS mean path"
            },
            self.peak_gflops,
            "budget",
            "particles",
            "iters",
            "trajs",
            "ms/step",
            "best ms",
            "rows/s",
            "GFLOP/s",
            "%peak",
            "best %"
        );
        for r in &self.rows {
            s += &format!(
                "{:>7} {:>9} {:>5} {:>6} {:>10.2} {:>10.2} {:>14.3e} {:>9.1} {:>6.1}% {:>6.1}%\n",
                r.budget,
                r.particles,
                r.iterations,
                r.trajectories,
                r.ms_per_step,
                r.best_ms_per_step,
                r.model_evals_per_s,
                r.gflops,
                100.0 * r.ratio_to_peak,
                100.0 * r.best_ratio_to_peak
            );
        }
        s
    }
}

/// Repeatable sgemm peak measurement: 1500×200×200 products, rows split over all rayon
/// threads; keeps the best repetition.
struct Peak {
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
    best: f64,
}

impl Peak {
    const M: usize = 1500;
    const K: usize = 200;
    const N: usize = 200;

    fn new() -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (m, k, n) = (Self::M, Self::K, Self::N);
        Self {
            a: (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect(),
            b: (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect(),
            c: vec![0.0f32; m * n],
            best: f64::INFINITY,
        }
    }

    /// One repetition.
    fn rep(&mut self) {
        let (m, k, n) = (Self::M, Self::K, Self::N);
        let per = m.div_ceil(rayon::current_num_threads());
        let b = &self.b;
        let t = Instant::now();
        self.c
            .par_chunks_mut(per * n)
            .zip(self.a.par_chunks(per * k))
            .for_each(|(c, a)| crate::model::kernel::gemm(a.len() / k, k, n, a, b, 0.0, c));
        self.best = self.best.min(t.elapsed().as_secs_f64());
    }

    fn gflops(&self) -> f64 {
        2.0 * (Self::M * Self::K * Self::N) as f64 / self.best / 1e9
    }
}

/// sgemm peak over all rayon threads, GFLOP/s (best of repeated 1500×200×200 products).
pub fn sgemm_peak(min_seconds: f64) -> f64 {
    let mut peak = Peak::new();
    let start = Instant::now();
    let mut reps = 0;
    while reps < 5 || start.elapsed().as_secs_f64() < min_seconds {
        peak.rep();
        reps += 1;
    }
    peak.gflops()
}

/// The agent [`run`] plans with: iCEM at `budget` and `horizon` on a model without an
/// environment (`obs_dim`, `act_dim`, actions in [−1, 1]), β = 0.25, and a declarative
/// HalfCheetah-like cost (reward coordinate 0, action penalty 0.1).
pub fn agent_spec(obs_dim: usize, act_dim: usize, budget: u32, horizon: u32) -> AgentSpec {
    let mut spec = AgentSpec::for_env("bench", "none");
    spec.env = None;
    spec.obs_dim = obs_dim as u32;
    spec.act_dim = act_dim as u32;
    spec.action_low = vec![-1.0; act_dim];
    spec.action_high = vec![1.0; act_dim];
    spec.planner.kind = PlannerKind::Icem;
    spec.planner.budget = budget;
    spec.planner.horizon = horizon;
    spec.planner.beta = 0.25;
    spec.cost = CostSpec {
        task: TaskCost::Declarative(DeclarativeCost {
            terms: vec![
                CostTerm::Linear {
                    dim: 0,
                    weight: -1.0,
                },
                CostTerm::Action { weight: 0.1 },
            ],
            terminal_weight: 1.0,
        }),
        ..Default::default()
    };
    spec
}

/// Runs the benchmark on a pool of as many threads as the global rayon pool has. Planning
/// steps are started on a pool worker, as the daemon starts them on its compute pool, so
/// that the planner's parallel loops fork and join inside the pool.
pub fn run(opts: &Options) -> Result<Report, PlanError> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(rayon::current_num_threads())
        .build()
        .map_err(|e| PlanError::Unsupported(format!("thread pool: {e}")))?;
    pool.install(|| run_in_pool(opts))
}

fn run_in_pool(opts: &Options) -> Result<Report, PlanError> {
    // The peak is measured up front and again before every timed planning step, so that
    // on a machine with other load it sees the same conditions as the planner; ratios use
    // the best repetition of the whole run.
    let mut peak = Peak::new();
    let start = Instant::now();
    let mut reps = 0;
    while reps < 5 || start.elapsed().as_secs_f64() < opts.min_seconds.min(1.0) {
        peak.rep();
        reps += 1;
    }
    let mut rows = Vec::new();
    for &particles in &opts.particles {
        let espec = EnsembleSpec {
            members: opts.members,
            hidden_layers: opts.hidden_layers,
            hidden_width: opts.hidden_width,
            particles,
            ..Default::default()
        };
        let ens = Ensemble::new(&espec, opts.obs_dim, opts.act_dim, 7)
            .map_err(|e| PlanError::Model(e.to_string()))?;
        let macs = ens.macs_per_row() as f64;
        let model = EnsembleModel::new(Arc::new(ens), &espec).with_uncertainty(!opts.pets);
        for &budget in &opts.budgets {
            let spec = agent_spec(opts.obs_dim, opts.act_dim, budget, opts.horizon);
            let planner = Planner::new(&spec)?;
            let obs = vec![0.1f32; opts.obs_dim];
            let mut mem = EpisodeMemory::default();
            let mut times = Vec::new();
            let start = Instant::now();
            let mut step = 0u64;
            // One warm-up step (grows the buffers), then timed steps.
            while times.len() < 4 || start.elapsed().as_secs_f64() < opts.min_seconds {
                let input = PlanInput {
                    observation: &obs,
                    goal: None,
                    deadline: None,
                    seed: step,
                };
                peak.rep();
                let t = Instant::now();
                planner.plan(&model, &input, &mut mem)?;
                times.push(t.elapsed().as_secs_f64());
                step += 1;
                if times.len() > 2000 {
                    break;
                }
            }
            times.remove(0);
            // Candidates per step: the population of every iteration, the shifted elites
            // (after the first step) and the mean on the last iteration.
            let s = planner.settings();
            let candidates = s.trajectories_per_step() + s.keep + 1;
            times.sort_by(f64::total_cmp);
            let med = times[times.len() / 2];
            let evals = (candidates * model.rows_per_candidate_step() * s.horizon) as f64;
            let gflops = evals * 2.0 * macs / med / 1e9;
            rows.push(Row {
                budget,
                particles,
                iterations: s.iterations as u32,
                trajectories: candidates,
                ms_per_step: med * 1e3,
                best_ms_per_step: times[0] * 1e3,
                model_evals_per_s: evals / med,
                gflops,
                ratio_to_peak: 0.0,
                best_ratio_to_peak: 0.0,
            });
        }
    }
    let peak = peak.gflops();
    for r in &mut rows {
        r.ratio_to_peak = r.gflops / peak;
        r.best_ratio_to_peak = r.gflops * r.ms_per_step / r.best_ms_per_step / peak;
    }
    Ok(Report {
        threads: rayon::current_num_threads(),
        path: crate::model::kernel::isa().inference_path().to_string(),
        peak_gflops: peak,
        options: opts.clone(),
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_bench_runs() {
        let opts = Options {
            obs_dim: 4,
            act_dim: 2,
            members: 2,
            hidden_layers: 1,
            hidden_width: 16,
            horizon: 5,
            budgets: vec![50],
            particles: vec![2],
            min_seconds: 0.0,
            pets: false,
        };
        let r = run(&opts).unwrap();
        assert_eq!(r.rows.len(), 1);
        assert!(r.rows[0].ms_per_step > 0.0 && r.rows[0].gflops > 0.0);
        assert!(r.table().contains("budget") && r.table().contains(&r.path));
        // Without the mean path a step evaluates P rows per candidate instead of P + E.
        let pets = run(&Options { pets: true, ..opts }).unwrap();
        let per_s = |r: &Report| r.rows[0].model_evals_per_s * r.rows[0].ms_per_step;
        let ratio = per_s(&pets) / per_s(&r);
        assert!(
            (ratio - 2.0 / 4.0).abs() < 1e-9,
            "rows per step ratio {ratio}"
        );
        assert!(pets.table().contains("PETS (no mean path)"));
    }
}
