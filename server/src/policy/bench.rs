//! The kernel half of `foresight bench policy`: policy inference rows/s against the
//! single-thread sgemm peak measured in alternation in the same run, and the latency of
//! one policy action. (The CLI adds `act` in `policy` against `plan` mode through a
//! daemon.)

use foresight_proto::{AgentSpec, PolicySpec};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{GaussianPolicy, PolicyWorkspace};
use crate::agent::resolve_spec;
use crate::model::bench::{row, time, time_interleaved, BenchRow};
use crate::model::kernel::gemm;

/// What to measure.
#[derive(Debug, Clone)]
pub struct Options {
    /// Minimum measuring time per row, seconds.
    pub min_seconds: f64,
    /// Environment of the agent (`pendulum`).
    pub env: String,
    /// Policy width and depth (Table C.5: 3 × 128).
    pub hidden_layers: u32,
    /// Units per hidden layer.
    pub hidden_width: u32,
    /// Rows per batched forward call.
    pub rows: usize,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            min_seconds: 1.0,
            env: "pendulum".into(),
            hidden_layers: 3,
            hidden_width: 128,
            rows: 1024,
        }
    }
}

/// Runs the benchmark; rows in order: sgemm (1 thread), batched policy forward, one policy
/// action.
pub fn run(opts: &Options) -> anyhow::Result<Vec<BenchRow>> {
    let mut spec = AgentSpec::for_env("bench-policy", opts.env.clone());
    spec.policy = Some(PolicySpec {
        hidden_layers: opts.hidden_layers,
        hidden_width: opts.hidden_width,
        ..PolicySpec::default()
    });
    let spec = resolve_spec(spec).map_err(|e| anyhow::anyhow!("{}", e.message))?;
    let policy = GaussianPolicy::new(&spec)?;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (n, din, a) = (opts.rows, policy.in_dim(), policy.act_dim());
    let x: Vec<f32> = (0..n * din).map(|_| rng.random_range(-1.0..1.0)).collect();
    let (mut mean, mut std) = (vec![0.0; n * a], vec![0.0; n * a]);
    let mut ws = PolicyWorkspace::default();
    let flops = 2.0 * (policy.macs_per_row() * n) as f64;
    let mut forward = || policy.forward(n, &x, &mut ws, &mut mean, &mut std);
    // The peak: one thread (the policy runs on one), a square-ish product of the same
    // FLOPs, alternating with the forward pass.
    let (m, k, nn) = (n, opts.hidden_width as usize, opts.hidden_width as usize);
    let ga: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
    let gb: Vec<f32> = (0..k * nn).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut gc = vec![0.0f32; m * nn];
    let gflops = 2.0 * (m * k * nn) as f64;
    let calls = (flops / gflops).ceil().max(1.0) as usize;
    let mut peak_fn = || {
        for _ in 0..calls {
            gemm(m, k, nn, &ga, &gb, 0.0, &mut gc);
        }
    };
    let (tp, tf) = time_interleaved(opts.min_seconds, &mut peak_fn, &mut forward);
    let peak = gflops * calls as f64 / tp.0 / 1e9;
    let mut rows = vec![
        row(
            format!("sgemm {m}x{k}x{nn} (1 thread, {calls} per repetition)"),
            Some(gflops * calls as f64),
            None,
            Some(peak),
            tp,
        ),
        row(
            format!(
                "policy forward {}x{} ReLU, {n} rows (1 thread)",
                opts.hidden_layers, opts.hidden_width
            ),
            Some(flops),
            Some(n as f64),
            Some(peak),
            tf,
        ),
    ];
    let obs = &x[..policy.obs_dim()];
    rows.push(row(
        "policy action, 1 row".into(),
        Some(2.0 * policy.macs_per_row() as f64),
        Some(1.0),
        Some(peak),
        time(opts.min_seconds, || {
            std::hint::black_box(policy.act(obs, None));
        }),
    ));
    Ok(rows)
}
