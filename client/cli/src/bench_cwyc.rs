//! `foresight bench cwyc`: a CWYC agent served by an embedded `foresightd`, measured from a
//! client over Zenoh (TCP loopback).
//!
//! 1. **Served loop, trainer idle**: one long Warehouse episode, each step an `act` round
//!    trip (client → daemon → client), the simulator step and the transition streamed to
//!    `ingest`, while a second client steps one endless episode of its own; no trial ends,
//!    so the trainer has nothing to learn.
//! 2. **Served loop, trainer busy**: the same, but the second client's episodes last 20
//!    steps, each a trial the trainer learns from (skills, forward model, goal networks at
//!    the Table B.1 sizes by default), so a job runs nearly all the time.
//!    Goal: act p99 busy / idle ≤ 1.5.
//!
//! Both phases carry the same traffic, so they differ by the training alone. The second
//! client paces itself ([`FEED_PAUSE`] after each step): a trial every few tens of
//! milliseconds is more than the trainer consumes (a job takes about a second), and a
//! client looping flat out would saturate the core the trainer leaves.
//! 3. **SAC updates** of one skill in process (Table B.1: 2 × 256, batch 64), against the
//!    single-thread sgemm peak measured in the same run. FLOPs per update are counted as
//!    forward + backward (6 · batch · parameters) for π, Q₁, Q₂ and V, a forward pass
//!    (2 · batch · parameters) for the target V, and Q₁, Q₂ forward + input gradient for
//!    the policy loss (4 · batch · parameters each): an estimate, the kernel's own count.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use foresight_client::{Client, ClientConfig, EpisodeOptions};
use foresight_proto::{AgentSpec, CwycSpec};
use foresight_server::cwyc::{SacConfig, SacSkill};
use foresight_server::service::{Daemon, DaemonConfig};
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::Scratch;

/// What to measure.
#[derive(Debug, Clone, Serialize)]
pub struct BenchCwycOptions {
    /// Served-loop steps per phase (after warm-up).
    pub steps: u32,
    /// SAC updates timed.
    pub sac_updates: u32,
    /// The agent's `cwyc.config` (empty = Table B.1).
    pub config: String,
}

impl Default for BenchCwycOptions {
    fn default() -> Self {
        Self {
            steps: 1000,
            sac_updates: 300,
            config: String::new(),
        }
    }
}

/// One served-loop phase.
#[derive(Debug, Clone, Serialize)]
pub struct LoopPhase {
    /// Steps measured.
    pub steps: u32,
    /// Environment steps per second of the whole loop.
    pub steps_per_s: f64,
    /// Median `act` round trip, µs.
    pub act_p50_us: u64,
    /// 99th-percentile `act` round trip, µs.
    pub act_p99_us: u64,
    /// Share of status samples that saw a training job running.
    pub training_share: f64,
    /// Trials the trainer learned from during the phase.
    pub trials_learned: u64,
}

/// SAC update throughput.
#[derive(Debug, Clone, Serialize)]
pub struct SacRate {
    /// Updates per second (one skill, one thread).
    pub updates_per_s: f64,
    /// Estimated GFLOP/s of those updates.
    pub gflops: f64,
    /// Single-thread sgemm peak of this run, GFLOP/s.
    pub sgemm_peak_gflops: f64,
    /// `gflops / sgemm_peak_gflops`.
    pub ratio_to_peak: f64,
}

/// Result of [`run`].
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// What was measured.
    pub options: BenchCwycOptions,
    /// Trainer idle.
    pub idle: LoopPhase,
    /// Trainer busy.
    pub busy: LoopPhase,
    /// busy p99 / idle p99.
    pub busy_idle_p99_ratio: f64,
    /// Whether the ratio is ≤ 1.5.
    pub busy_idle_ok: bool,
    /// SAC updates.
    pub sac: SacRate,
}

/// Runs the benchmark (see the module docs); needs no running daemon, leaves nothing
/// behind.
pub async fn run(opts: BenchCwycOptions) -> anyhow::Result<Report> {
    let sac = sac_rate(opts.sac_updates)?;
    let scratch = Scratch::new("cwyc")?;
    let (idle, busy) = served(&opts, &scratch.endpoint, &scratch.data_dir).await?;
    let ratio = busy.act_p99_us as f64 / idle.act_p99_us.max(1) as f64;
    Ok(Report {
        options: opts,
        idle,
        busy,
        busy_idle_p99_ratio: ratio,
        busy_idle_ok: ratio <= 1.5,
        sac,
    })
}

async fn served(
    opts: &BenchCwycOptions,
    endpoint: &str,
    data_dir: &std::path::Path,
) -> anyhow::Result<(LoopPhase, LoopPhase)> {
    let mut spec = AgentSpec::for_env("cwyc", "warehouse");
    spec.seed = 7;
    spec.cwyc = Some(CwycSpec {
        config: opts.config.clone(),
        checkpoint_every_trials: 1_000_000,
        ..CwycSpec::default()
    });
    let cfg = DaemonConfig {
        listen: vec![endpoint.to_string()],
        data_dir: data_dir.to_path_buf(),
        agents: vec![spec],
        ..DaemonConfig::default()
    };
    let daemon = Daemon::start(cfg).await?;
    let client = Client::connect(&ClientConfig {
        connect: vec![endpoint.to_string()],
        timeout: Duration::from_secs(30),
        ..ClientConfig::default()
    })
    .await?;
    client.wait_for_daemon(Duration::from_secs(30)).await?;
    // The same second client in both phases: one endless episode, then trials that end
    // every 20 steps and keep the trainer busy.
    let stop = Arc::new(AtomicBool::new(false));
    let feeder = spawn_feed(&client, &stop, None, 3 << 40);
    let idle = phase(&client, opts.steps, 1 << 40).await;
    stop.store(true, Ordering::Release);
    feeder.await??;
    let idle = idle?;
    anyhow::ensure!(idle.trials_learned == 0, "a trial ended in the idle phase");
    stop.store(false, Ordering::Release);
    let feeder = spawn_feed(&client, &stop, Some(20), 4 << 40);
    let until = Instant::now() + Duration::from_secs(120);
    while !client.agent("cwyc").status().await?.training {
        anyhow::ensure!(Instant::now() < until, "the trainer never started");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let busy = phase(&client, opts.steps, 2 << 40).await;
    stop.store(true, Ordering::Release);
    feeder.await??;
    let busy = busy?;
    client.close().await?;
    daemon.shutdown(Duration::from_secs(10)).await?;
    Ok((idle, busy))
}

/// Pause of the second client after each step (see the module docs).
const FEED_PAUSE: Duration = Duration::from_millis(2);

/// The second client on its own task: [`feed`] until `stop`.
fn spawn_feed(
    client: &Client,
    stop: &Arc<AtomicBool>,
    trial: Option<u32>,
    base: u64,
) -> tokio::task::JoinHandle<anyhow::Result<()>> {
    let (client, stop) = (client.clone(), stop.clone());
    tokio::spawn(async move { feed(&client, &stop, trial, base).await })
}

/// Episodes of `trial` steps back to back (`None`: one episode that does not end), one
/// step per [`FEED_PAUSE`] at most, until `stop`.
async fn feed(
    client: &Client,
    stop: &AtomicBool,
    trial: Option<u32>,
    base: u64,
) -> anyhow::Result<()> {
    let agent = client.agent("cwyc");
    let episodes = agent.episodes(EpisodeOptions {
        episode_base: Some(base),
        ..EpisodeOptions::default()
    });
    let len = trial.unwrap_or(u32::MAX);
    let mut env = foresight_envs::make(&format!("warehouse:max_steps={}", len.min(1_000_000)))?;
    let mut next = vec![0.0; env.obs_dim()];
    let mut seed = 0;
    while !stop.load(Ordering::Acquire) {
        let mut ep = episodes.begin();
        let mut obs = env.reset(seed);
        seed += 1;
        let mut step = 0;
        while step < len && !stop.load(Ordering::Acquire) {
            let r = ep.act(&obs).await?;
            if r.cwyc.as_ref().is_some_and(|c| c.reached) {
                break;
            }
            env.step_into(&r.action, &mut next);
            let last = trial.is_some() && step + 1 == len;
            ep.record(&obs, &r.action, 0.0, &next, false, last).await?;
            obs.copy_from_slice(&next);
            step += 1;
            tokio::time::sleep(FEED_PAUSE).await;
        }
        if trial.is_some() {
            ep.end().await?;
        }
    }
    episodes.finish().await?;
    Ok(())
}

/// One long episode of `steps` measured steps (after 50 of warm-up).
async fn phase(client: &Client, steps: u32, base: u64) -> anyhow::Result<LoopPhase> {
    let agent = client.agent("cwyc");
    let before = agent.status().await?.cwyc.map_or(0, |c| c.trials);
    let episodes = agent.episodes(EpisodeOptions {
        episode_base: Some(base),
        ..EpisodeOptions::default()
    });
    let mut env = foresight_envs::make("warehouse:max_steps=1000000")?;
    let mut ep = episodes.begin();
    let mut obs = env.reset(1);
    let mut next = vec![0.0; env.obs_dim()];
    let mut rtt = Vec::with_capacity(steps as usize);
    let (mut samples, mut training) = (0u32, 0u32);
    let mut started = Instant::now();
    for step in 0..steps + 50 {
        if step == 50 {
            started = Instant::now();
        }
        let t = Instant::now();
        let r = ep.act(&obs).await?;
        if step >= 50 {
            rtt.push(t.elapsed().as_micros() as u64);
        }
        env.step_into(&r.action, &mut next);
        ep.record(&obs, &r.action, 0.0, &next, false, false).await?;
        obs.copy_from_slice(&next);
        if step >= 50 && step % 25 == 0 {
            samples += 1;
            training += agent.status().await?.training as u32;
        }
    }
    let secs = started.elapsed().as_secs_f64();
    ep.end().await?;
    episodes.finish().await?;
    let after = agent.status().await?.cwyc.map_or(0, |c| c.trials);
    rtt.sort_unstable();
    let q = |p: f64| crate::pct(&rtt, p);
    Ok(LoopPhase {
        steps,
        steps_per_s: steps as f64 / secs.max(1e-9),
        act_p50_us: q(0.5),
        act_p99_us: q(0.99),
        training_share: training as f64 / samples.max(1) as f64,
        trials_learned: after - before,
    })
}

/// SAC updates of one Warehouse skill at Table B.1's sizes, against the single-thread
/// sgemm peak.
fn sac_rate(updates: u32) -> anyhow::Result<SacRate> {
    let env = foresight_envs::make("warehouse")?;
    let (ol, oh) = (&env.observation_space().low, &env.observation_space().high);
    let (al, ah) = (&env.action_space().low, &env.action_space().high);
    let cfg = SacConfig::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut skill = SacSkill::new(ol, oh, &[0, 1], al, ah, &cfg, &mut rng);
    let n = env.obs_dim();
    for _ in 0..4 * cfg.batch_size {
        let o: Vec<f32> = (0..n).map(|_| rng.random_range(-9.0..9.0)).collect();
        let o2: Vec<f32> = o.iter().map(|x| x + rng.random_range(-0.2..0.2)).collect();
        let a: [f32; 2] = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        let g: [f32; 2] = [rng.random_range(-9.0..9.0), rng.random_range(-9.0..9.0)];
        let r = skill.reward(&o2, &g);
        skill.push(&o, &g, &a, r, &o2, false);
    }
    for _ in 0..10 {
        skill.update(&mut rng);
    }
    let started = Instant::now();
    for _ in 0..updates {
        skill.update(&mut rng);
    }
    let secs = started.elapsed().as_secs_f64();
    let (nin, a, h, l, b) = (n + 2, 2usize, cfg.layer_size, cfg.layers, cfg.batch_size);
    let params = |i: usize, o: usize| -> f64 {
        let mut dims = vec![i];
        dims.extend(std::iter::repeat_n(h, l));
        dims.push(o);
        dims.windows(2).map(|w| (w[0] * w[1] + w[1]) as f64).sum()
    };
    let (pi, q, v) = (params(nin, 2 * a), params(nin + a, 1), params(nin, 1));
    let bf = b as f64;
    let flops = 6.0 * bf * (pi + 2.0 * q + v) + 2.0 * bf * v + 4.0 * bf * 2.0 * q;
    let peak = rayon_one(|| foresight_server::planning::bench::sgemm_peak(1.0))?;
    let updates_per_s = updates as f64 / secs.max(1e-9);
    let gflops = updates_per_s * flops / 1e9;
    Ok(SacRate {
        updates_per_s,
        gflops,
        sgemm_peak_gflops: peak,
        ratio_to_peak: gflops / peak.max(1e-9),
    })
}

/// Runs `f` in a one-thread rayon pool (sgemm's peak on one core, like one SAC update).
fn rayon_one(f: impl FnOnce() -> f64 + Send) -> anyhow::Result<f64> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    Ok(pool.install(f))
}

/// Prints the report.
pub fn print(r: &Report) {
    println!(
        "{:<14} {:>8} {:>10} {:>10} {:>10} {:>9} {:>8}",
        "trainer", "steps", "steps/s", "p50 ms", "p99 ms", "training", "trials"
    );
    for (name, p) in [("idle", &r.idle), ("busy", &r.busy)] {
        println!(
            "{:<14} {:>8} {:>10.0} {:>10.3} {:>10.3} {:>8.0}% {:>8}",
            name,
            p.steps,
            p.steps_per_s,
            p.act_p50_us as f64 / 1e3,
            p.act_p99_us as f64 / 1e3,
            100.0 * p.training_share,
            p.trials_learned
        );
    }
    println!(
        "act p99 busy/idle: {:.2} (goal ≤ 1.5: {})",
        r.busy_idle_p99_ratio,
        if r.busy_idle_ok { "met" } else { "missed" }
    );
    println!(
        "SAC updates (2 × {} , batch {}): {:.0}/s ≈ {:.2} GFLOP/s, {:.1}% of the one-thread sgemm peak {:.1} GFLOP/s",
        SacConfig::default().layer_size,
        SacConfig::default().batch_size,
        r.sac.updates_per_s,
        r.sac.gflops,
        100.0 * r.sac.ratio_to_peak,
        r.sac.sgemm_peak_gflops
    );
}
