//! Speed of the ensemble kernel on this machine (`foresight bench model`).
//!
//! [`run`] first measures the single-precision GEMM peak the kernel can reach here
//! (`matrixmultiply::sgemm` on a 1500×200×200 problem, rows split over all rayon threads,
//! each call single-threaded — exactly how the ensemble uses it), alternating with the
//! ensemble forward pass on `rows_per_member` rows per member, and reports the forward
//! pass's GFLOP/s and its ratio to that peak; then one-step prediction, a planning
//! rollout, and one training epoch. GFLOP/s count 2 FLOPs per multiply-add of the matrix
//! products only (activations, bias, normalisation are overhead).

use std::time::Instant;

use foresight_proto::{EnsembleSpec, Propagation};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::kernel::{gemm, run_batched, run_members, BatchWorkspace, PackedNets};
use super::{
    Ensemble, MemberPredictions, RolloutRequest, RolloutWorkspace, TrainConfig, Transitions,
};

/// What to measure. Defaults: HalfCheetah sizes (obs 18, act 6), 5 × 4 × 200 SiLU,
/// 1500 rows per member, rollout 75 sequences × 20 particles × 10 steps with the mean path,
/// one epoch on 10 000 transitions at batch 256.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BenchOptions {
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Ensemble members.
    pub members: u32,
    /// Hidden layers.
    pub hidden_layers: u32,
    /// Hidden width.
    pub hidden_width: u32,
    /// Rows per member of the forward benchmark.
    pub rows_per_member: usize,
    /// Rollout: sequences.
    pub rollout_sequences: usize,
    /// Rollout: particles per sequence.
    pub rollout_particles: usize,
    /// Rollout: horizon.
    pub rollout_horizon: usize,
    /// Transitions of the training epoch.
    pub train_transitions: usize,
    /// Minibatch size of the training epoch.
    pub batch_size: usize,
    /// Minimum measuring time per row, seconds (at least 3 repetitions).
    pub min_seconds: f64,
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self {
            obs_dim: 18,
            act_dim: 6,
            members: 5,
            hidden_layers: 4,
            hidden_width: 200,
            rows_per_member: 1500,
            rollout_sequences: 75,
            rollout_particles: 20,
            rollout_horizon: 10,
            train_transitions: 10_000,
            batch_size: 256,
            min_seconds: 1.0,
        }
    }
}

/// One measured operation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchRow {
    /// What was measured.
    pub name: String,
    /// Achieved GFLOP/s (from the fastest repetition), counting 2 FLOPs per multiply-add
    /// of the matrix products only.
    pub gflops: Option<f64>,
    /// `gflops` over the sgemm peak measured in alternation with this row (forward,
    /// predict, rollout) or over [`Report::peak_gflops`] (the others).
    pub ratio_to_peak: Option<f64>,
    /// Single-member network evaluations (rows) per second.
    pub evals_per_s: Option<f64>,
    /// Fastest repetition, milliseconds.
    pub best_ms: f64,
    /// Median repetition, milliseconds.
    pub median_ms: f64,
    /// Repetitions timed.
    pub repetitions: usize,
}

/// Result of [`run`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Rayon threads used.
    pub threads: usize,
    /// The kernel path of the forward, predict and rollout rows
    /// ([`super::kernel::Isa::inference_path`]; training always runs on sgemm).
    pub path: String,
    /// Measured sgemm peak (all threads), GFLOP/s.
    pub peak_gflops: f64,
    /// The options measured.
    pub options: BenchOptions,
    /// Measurements, peak first.
    pub rows: Vec<BenchRow>,
}

pub(crate) fn time<F: FnMut()>(min_seconds: f64, mut f: F) -> (f64, f64, usize) {
    f(); // warm-up
    let mut t = Vec::new();
    let start = Instant::now();
    while t.len() < 3 || start.elapsed().as_secs_f64() < min_seconds {
        let s = Instant::now();
        f();
        t.push(s.elapsed().as_secs_f64());
        if t.len() >= 10_000 {
            break;
        }
    }
    t.sort_by(f64::total_cmp);
    (t[0], t[t.len() / 2], t.len())
}

/// Best seconds, median seconds and repetitions of one timed function.
pub(crate) type Timing = (f64, f64, usize);

/// Times `f` and `g` in alternation; returns (best, median, repetitions) of each.
pub(crate) fn time_interleaved(
    min_seconds: f64,
    f: &mut dyn FnMut(),
    g: &mut dyn FnMut(),
) -> (Timing, Timing) {
    f();
    g();
    let (mut tf, mut tg) = (Vec::new(), Vec::new());
    let start = Instant::now();
    while tf.len() < 5 || start.elapsed().as_secs_f64() < 2.0 * min_seconds {
        let s = Instant::now();
        f();
        tf.push(s.elapsed().as_secs_f64());
        let s = Instant::now();
        g();
        tg.push(s.elapsed().as_secs_f64());
        if tf.len() >= 10_000 {
            break;
        }
    }
    let stats = |mut t: Vec<f64>| {
        t.sort_by(f64::total_cmp);
        (t[0], t[t.len() / 2], t.len())
    };
    (stats(tf), stats(tg))
}

/// CPU time of the calling thread, seconds (`CLOCK_THREAD_CPUTIME_ID`), or `None` where
/// the clock is missing. Unlike wall-clock time it does not count time the thread waited
/// for a CPU, so it measures the work itself on a host shared with other load.
pub(crate) fn thread_cpu_seconds() -> Option<f64> {
    cpu_clock(libc::CLOCK_THREAD_CPUTIME_ID)
}

/// CPU time of all threads of this process, seconds (`CLOCK_PROCESS_CPUTIME_ID`), or
/// `None` where the clock is missing.
pub(crate) fn process_cpu_seconds() -> Option<f64> {
    cpu_clock(libc::CLOCK_PROCESS_CPUTIME_ID)
}

/// `clock_gettime(id)` in seconds. The kernel brings the running tasks' times up to date
/// on each read (nanosecond resolution), unlike `/proc/*/schedstat`, which lags by up to a
/// scheduler tick.
fn cpu_clock(id: libc::clockid_t) -> Option<f64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec for the duration of the call.
    let rc = unsafe { libc::clock_gettime(id, &mut ts) };
    (rc == 0).then_some(ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9)
}

/// Like [`time_interleaved`], but each repetition is measured by `clock` (a CPU-time
/// clock: [`thread_cpu_seconds`] or [`process_cpu_seconds`]). `None` without that clock.
pub(crate) fn time_interleaved_by(
    clock: fn() -> Option<f64>,
    min_seconds: f64,
    f: &mut dyn FnMut(),
    g: &mut dyn FnMut(),
) -> Option<(Timing, Timing)> {
    clock()?;
    f();
    g();
    let (mut tf, mut tg) = (Vec::new(), Vec::new());
    let start = Instant::now();
    while tf.len() < 5 || start.elapsed().as_secs_f64() < 2.0 * min_seconds {
        let s = clock()?;
        f();
        tf.push(clock()? - s);
        let s = clock()?;
        g();
        tg.push(clock()? - s);
        if tf.len() >= 10_000 {
            break;
        }
    }
    let stats = |mut t: Vec<f64>| {
        t.sort_by(f64::total_cmp);
        (t[0].max(1e-9), t[t.len() / 2], t.len())
    };
    Some((stats(tf), stats(tg)))
}

pub(crate) fn row(
    name: String,
    flops: Option<f64>,
    evals: Option<f64>,
    peak: Option<f64>,
    (best, median, reps): (f64, f64, usize),
) -> BenchRow {
    let gflops = flops.map(|f| f / best / 1e9);
    BenchRow {
        name,
        gflops,
        ratio_to_peak: gflops.zip(peak).map(|(g, p)| g / p),
        evals_per_s: evals.map(|e| e / best),
        best_ms: best * 1e3,
        median_ms: median * 1e3,
        repetitions: reps,
    }
}

/// Runs the benchmark (takes a few seconds per row with the default `min_seconds`).
pub fn run(opts: &BenchOptions) -> Report {
    let threads = rayon::current_num_threads();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut rows = Vec::new();

    // The ensemble whose forward pass is compared with the peak.
    let spec = EnsembleSpec {
        members: opts.members,
        hidden_layers: opts.hidden_layers,
        hidden_width: opts.hidden_width,
        ..Default::default()
    };
    let (od, ad) = (opts.obs_dim, opts.act_dim);
    let model = Ensemble::new(&spec, od, ad, 3).expect("valid bench spec");
    let e = model.members();
    let r = opts.rows_per_member;
    let ind = od + ad;
    let x: Vec<f32> = (0..r * ind).map(|_| rng.random_range(-1.0..1.0)).collect();
    let macs = model.macs_per_row() as f64;
    let fwd_flops = 2.0 * macs * (r * e) as f64;
    let mut ws = BatchWorkspace::default();
    ws.reserve(model.networks(), r);
    // The inference path of predictions and rollouts: packed weights where the CPU allows.
    let packed = model.packed();
    let counts = vec![r; e];
    let mut forward = || {
        run_batched(
            model.networks(),
            packed,
            &counts,
            &mut ws,
            None,
            |_, r0, inp| inp.copy_from_slice(&x[r0 * ind..r0 * ind + inp.len()]),
            |_, _, _| {},
        )
    };

    // 1. sgemm peak: 1500×200×200, rows split over all threads. One repetition runs as
    //    many products as the ensemble forward pass has FLOPs, and repetitions alternate
    //    with those of the forward pass, so that both see the same machine (other load,
    //    clock boost) and the ratio compares like with like.
    let (m, k, n) = (1500usize, 200usize, 200usize);
    let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
    let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut c = vec![0.0f32; m * n];
    let flops = 2.0 * (m * k * n) as f64;
    let calls = (fwd_flops / flops).ceil().max(1.0) as usize;
    let per = m.div_ceil(threads);
    let mut peak_fn = || {
        for _ in 0..calls {
            c.par_chunks_mut(per * n)
                .zip(a.par_chunks(per * k))
                .for_each(|(c, a)| gemm(a.len() / k, k, n, a, &b, 0.0, c));
        }
    };
    let (t_all, t_fwd) = time_interleaved(opts.min_seconds, &mut peak_fn, &mut forward);
    let peak = flops * calls as f64 / t_all.0 / 1e9;
    rows.push(row(
        format!("sgemm peak {m}x{k}x{n} ({threads} threads, {calls} per repetition)"),
        Some(flops * calls as f64),
        None,
        Some(peak),
        t_all,
    ));
    let mut c1 = vec![0.0f32; m * n];
    let t_one = time(opts.min_seconds, || {
        for _ in 0..calls {
            gemm(m, k, n, &a, &b, 0.0, &mut c1)
        }
    });
    rows.push(row(
        format!("sgemm {m}x{k}x{n} (1 thread, {calls} per repetition)"),
        Some(flops * calls as f64),
        None,
        Some(peak),
        t_one,
    ));

    // 2. Ensemble forward (kernel only: inputs already normalised, raw outputs).
    rows.push(row(
        format!(
            "ensemble forward {}x{}x{} {:?}, {r} rows/member",
            e, opts.hidden_layers, opts.hidden_width, spec.activation
        ),
        Some(fwd_flops),
        Some((r * e) as f64),
        Some(peak),
        t_fwd,
    ));

    // 2b. Planning-sized calls: 40 rows per member per call (a budget-100 rollout task's
    //     share), repeated to the FLOPs of one peak repetition, on this path and on sgemm
    //     in alternation, so the packed kernel and sgemm meet the same machine.
    let small = 40usize.min(r);
    let small_calls = (r / small).max(1);
    let small_counts = vec![small; e];
    let mut small_ws = BatchWorkspace::default();
    small_ws.reserve(model.networks(), small);
    let mut small_sgemm_ws = small_ws.clone();
    let small_flops = 2.0 * macs * (small * e * small_calls) as f64;
    let run_small = |pk: Option<&PackedNets>, ws: &mut BatchWorkspace| {
        for _ in 0..small_calls {
            run_members(
                model.networks(),
                pk,
                &small_counts,
                ws,
                None,
                |_, r0, inp| inp.copy_from_slice(&x[r0 * ind..r0 * ind + inp.len()]),
                |_, _, _| {},
            )
        }
    };
    let (t_packed, t_sgemm) = time_interleaved(
        opts.min_seconds,
        &mut || run_small(packed, &mut small_ws),
        &mut || run_small(None, &mut small_sgemm_ws),
    );
    let t_one_small = time(opts.min_seconds, || {
        for _ in 0..(calls * 2).div_ceil(threads.max(1)) {
            gemm(m / 2, k, n, &a, &b, 0.0, &mut c1)
        }
    });
    let one_peak =
        flops * ((calls * 2).div_ceil(threads.max(1))) as f64 / 2.0 / t_one_small.0 / 1e9;
    for (label, t) in [("this path", t_packed), ("sgemm", t_sgemm)] {
        rows.push(row(
            format!("forward {small} rows/member/call, 1 thread, {label}"),
            Some(small_flops),
            Some((small * e * small_calls) as f64),
            Some(one_peak),
            t,
        ));
    }

    // 3. One-step prediction (normalisation and decoding included).
    let obs: Vec<f32> = (0..r * od).map(|_| rng.random_range(-1.0..1.0)).collect();
    let act: Vec<f32> = (0..r * ad).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut pred = MemberPredictions::default();
    let (tp, t) = time_interleaved(opts.min_seconds, &mut peak_fn, &mut || {
        model
            .predict_into(&obs, &act, &mut ws, &mut pred)
            .expect("shapes match")
    });
    let local_peak = flops * calls as f64 / tp.0 / 1e9;
    rows.push(row(
        format!("ensemble predict, {r} rows x {e} members"),
        Some(fwd_flops),
        Some((r * e) as f64),
        Some(local_peak),
        t,
    ));

    // 4. Planning rollout with TS1 and the mean path.
    let (ns, p, hz) = (
        opts.rollout_sequences,
        opts.rollout_particles,
        opts.rollout_horizon,
    );
    let actions: Vec<f32> = (0..ns * hz * ad)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let start = &obs[..od];
    let mut rws = RolloutWorkspace::default();
    let req = RolloutRequest {
        start_obs: start,
        actions: &actions,
        n_seq: ns,
        horizon: hz,
        particles: p,
        propagation: Propagation::Ts1,
        uncertainty: true,
        seed: 9,
    };
    let mut sink = 0.0f32;
    let (tp, t) = time_interleaved(opts.min_seconds, &mut peak_fn, &mut || {
        model
            .rollout(&req, &mut rws, |s| sink += s.next_states[0])
            .expect("shapes match")
    });
    let rollout_peak = flops * calls as f64 / tp.0 / 1e9;
    let evals = ((ns * p + ns * e) * hz) as f64;
    rows.push(row(
        format!("rollout TS1+mean path, {ns} seq x {p} particles x {hz} steps"),
        Some(2.0 * macs * evals),
        Some(evals),
        Some(rollout_peak),
        t,
    ));

    // 5. One training epoch.
    let nt = opts.train_transitions;
    let tobs: Vec<f32> = (0..nt * od).map(|_| rng.random_range(-1.0..1.0)).collect();
    let tact: Vec<f32> = (0..nt * ad).map(|_| rng.random_range(-1.0..1.0)).collect();
    let tnext: Vec<f32> = tobs
        .iter()
        .enumerate()
        .map(|(i, &v)| v + 0.1 * (v * 3.0).sin() + 0.05 * tact[(i / od) * ad + i % ad])
        .collect();
    let data = Transitions {
        obs: &tobs,
        act: &tact,
        next_obs: &tnext,
        reward: None,
    };
    let cfg = TrainConfig {
        max_epochs: 1,
        batch_size: opts.batch_size,
        validation_fraction: 0.0,
        ..TrainConfig::from_spec(&spec)
    };
    let mut tm = model.clone();
    let t = time(opts.min_seconds.min(0.1), || {
        tm.fit(&data, &cfg).expect("valid data");
    });
    // Forward plus the two gradient products per layer.
    rows.push(row(
        format!("train epoch, {nt} transitions, batch {}", opts.batch_size),
        Some(6.0 * macs * (nt * e) as f64),
        Some((nt * e) as f64),
        Some(peak),
        t,
    ));

    // 5b. The same epoch and the same peak repetition in alternation, each timed by the
    //     CPU time of all the process's threads: the FLOPs per CPU-second of training
    //     against those of the peak, which other load on the host does not move.
    let mut tm2 = model.clone();
    if let Some((t_peak, t_train)) = time_interleaved_by(
        process_cpu_seconds,
        opts.min_seconds.min(0.1),
        &mut peak_fn,
        &mut || {
            tm2.fit(&data, &cfg).expect("valid data");
        },
    ) {
        let cpu_peak = flops * calls as f64 / t_peak.0 / 1e9;
        rows.push(row(
            "sgemm peak by CPU time (GFLOP per CPU-second, all threads)".to_string(),
            Some(flops * calls as f64),
            None,
            Some(cpu_peak),
            t_peak,
        ));
        rows.push(row(
            format!(
                "train epoch by CPU time, {nt} transitions, batch {}",
                opts.batch_size
            ),
            Some(6.0 * macs * (nt * e) as f64),
            Some((nt * e) as f64),
            Some(cpu_peak),
            t_train,
        ));
    }

    // 5c. One member's training step (gather, forward, NLL gradient, backward, clipping,
    //     AdamW) on one thread against one thread's share of the peak problem, both by
    //     that thread's CPU time.
    let bs = opts.batch_size.min(nt).max(1);
    let mut mlp = model.networks()[0].clone();
    let mut opt = super::kernel::AdamW::new(&mlp, cfg.learning_rate, cfg.weight_decay);
    let mut cache = super::kernel::TrainCache::default();
    let mut grads = super::kernel::MlpBuffers::zeros_like(&mlp);
    let dim = mlp.out_dim() / 2;
    let xs: Vec<f32> = (0..nt * ind).map(|_| rng.random_range(-1.0..1.0)).collect();
    let ys: Vec<f32> = (0..nt * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
    let order: Vec<usize> = (0..nt).map(|_| rng.random_range(0..nt)).collect();
    let (mut xb, mut yb) = (vec![0.0f32; bs * ind], vec![0.0f32; bs * dim]);
    let mut dout = vec![0.0f32; bs * 2 * dim];
    let mut at = 0usize;
    let (lo, hi) = (spec.min_logvar, spec.max_logvar);
    let clip = cfg.grad_clip;
    let step_flops = 6.0 * macs * bs as f64;
    let share = m.div_ceil(threads.max(1));
    let share_calls = (step_flops / (2.0 * (share * k * n) as f64))
        .ceil()
        .max(1.0) as usize;
    let mut c2 = vec![0.0f32; share * n];
    if let Some((t_gemm, t_step)) = time_interleaved_by(
        thread_cpu_seconds,
        opts.min_seconds,
        &mut || {
            for _ in 0..share_calls {
                gemm(share, k, n, &a, &b, 0.0, &mut c2)
            }
        },
        &mut || {
            for j in 0..bs {
                let r = order[(at + j) % nt];
                xb[j * ind..(j + 1) * ind].copy_from_slice(&xs[r * ind..(r + 1) * ind]);
                yb[j * dim..(j + 1) * dim].copy_from_slice(&ys[r * dim..(r + 1) * dim]);
            }
            at = (at + bs) % nt;
            mlp.forward_train(bs, &xb, &mut cache);
            super::kernel::nll_grad(&cache.out, &yb, bs, dim, lo, hi, &mut dout);
            mlp.backward(&mut cache, &mut dout, &mut grads);
            let norm = grads.norm();
            let scale = if clip > 0.0 && norm > clip {
                clip / norm
            } else {
                1.0
            };
            opt.step_scaled(&mut mlp, &grads, scale);
        },
    ) {
        let one = 2.0 * (share * k * n * share_calls) as f64;
        let one_peak = one / t_gemm.0 / 1e9;
        rows.push(row(
            format!(
                "sgemm {share}x{k}x{n} by thread CPU time (1 thread, {share_calls} per repetition)"
            ),
            Some(one),
            None,
            Some(one_peak),
            t_gemm,
        ));
        rows.push(row(
            format!("train step, 1 member, batch {bs}, by thread CPU time (1 thread)"),
            Some(step_flops),
            Some(bs as f64),
            Some(one_peak),
            t_step,
        ));
    }
    std::hint::black_box(sink);
    Report {
        threads,
        path: super::kernel::isa().inference_path().to_string(),
        peak_gflops: peak,
        options: opts.clone(),
        rows,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bench_runs_small() {
        let opts = BenchOptions {
            hidden_width: 32,
            rows_per_member: 100,
            rollout_sequences: 4,
            rollout_horizon: 3,
            train_transitions: 300,
            min_seconds: 0.0,
            ..Default::default()
        };
        let r = run(&opts);
        // Eight wall-clock rows, and four by CPU time where the kernel reports it.
        let cpu = if thread_cpu_seconds().is_some() { 4 } else { 0 };
        assert_eq!(r.rows.len(), 8 + cpu);
        assert!(r.peak_gflops > 0.0);
        assert!(r.rows.iter().all(|x| x.best_ms > 0.0));
        serde_json::to_string(&r).unwrap();
    }
}
