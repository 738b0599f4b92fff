//! `foresight bench serve`: how responsive the daemon's `act` path is, measured end to end
//! over Zenoh in one process.
//!
//! [`run`] starts an embedded `foresightd` ([`foresight_server::service::Daemon`]) on a free
//! loopback port with a learned-ensemble pendulum agent, feeds it transitions until its
//! first model is trained, and then measures, from a client session connected over TCP:
//!
//! 1. **trainer idle**: `act` round trips with training switched off;
//! 2. **trainer busy**: the same while the training worker runs jobs back to back
//!    (`train_every_seconds` tiny, many epochs, a trickle of new transitions keeps it
//!    due); the share of queries that overlapped a job is reported;
//! 3. **raw Zenoh**: round trips to queryables declared on the daemon's own session that
//!    answer a payload of the size of an `ActReply` without any of the daemon's work:
//!    - *instant echo*, from Zenoh's callback at once — the floor a query pays when every
//!      thread on the path is awake;
//!    - *hand-off*, from another (parked) thread the query was handed to — the hop every
//!      `act` makes to the planning pool;
//!    - *after the same wait*, from that thread once it has busy-waited as long as the idle
//!      phase's median planning time — a raw Zenoh round trip under the conditions of an
//!      `act`: the client's and the network threads have been idle for a planning step, and
//!      waking them (their vCPUs, on a VM) is part of any reply's cost.
//!
//! The daemon's overhead per query is the round trip minus the planner's own time
//! (`ActReply::planning_us`): decoding, validation, the hop to the compute pool, episode
//! memory, encoding and the reply. Goals ([`Goals`]): busy/idle p99 ≤ 1.5, and overhead ≤
//! 1.5 × the raw Zenoh round trip **after the same wait** (both medians; `act` and the raw
//! reply then differ only by the daemon's work). The ratio to the instant echo is reported
//! too: a reply after an idle gap pays for waking idle threads (their vCPUs, on a VM), a
//! cost no server avoids and the instant echo does not pay. Current figures:
//! `server/BENCHMARKS.md`.
//!
//! Last, [`store_throughput`] measures the replay store alone: concurrent ingests per
//! second with one `fsync` per ingest (`[store] fsync = "always"`) and with group commit.

use std::time::{Duration, Instant};

use foresight_proto::{
    encode, ActReply, ActRequest, AgentSpec, ConfigPatch, EnsembleSpec, ModelSpec, PlannerKind,
    PlannerSpec, TrainingSpec, Transition,
};
use foresight_server::service::{Daemon, DaemonConfig};
use foresight_server::store::{FsyncMode, ReplayStore, SharedStore, StoreConfig};
use serde::Serialize;
use zenoh::Wait;

use crate::Scratch;
use foresight_client::{Client, ClientConfig};

/// What to measure.
#[derive(Debug, Clone, Serialize)]
pub struct BenchServeOptions {
    /// `act` queries per phase (after warm-up).
    pub queries: u32,
    /// Warm-up queries per phase (not counted).
    pub warmup: u32,
    /// Raw Zenoh round trips.
    pub raw_queries: u32,
    /// Planner budget (trajectories per step).
    pub budget: u32,
    /// Planning horizon.
    pub horizon: u32,
    /// Ensemble members, hidden layers and width.
    pub members: u32,
    /// Hidden layers per member.
    pub hidden_layers: u32,
    /// Units per hidden layer.
    pub hidden_width: u32,
    /// Particles per candidate.
    pub particles: u32,
    /// Transitions fed before measuring (the first model is trained on them).
    pub transitions: u32,
    /// `nice` of the training threads (the daemon's `trainer_nice`).
    pub trainer_nice: i32,
    /// Planning threads of the daemon (0 = all cores).
    pub compute_threads: usize,
    /// Training threads in `SCHED_IDLE` (the daemon's `trainer_sched_idle`).
    pub trainer_sched_idle: bool,
    /// Concurrent writers of the store throughput measurement.
    pub store_writers: u32,
    /// Ingests per writer of the store throughput measurement.
    pub store_ingests: u32,
}

impl Default for BenchServeOptions {
    fn default() -> Self {
        Self {
            queries: 300,
            warmup: 30,
            raw_queries: 2000,
            budget: 100,
            horizon: 20,
            members: 5,
            hidden_layers: 3,
            hidden_width: 128,
            particles: 10,
            transitions: 2000,
            trainer_nice: DaemonConfig::default().trainer_nice,
            compute_threads: 0,
            trainer_sched_idle: DaemonConfig::default().trainer_sched_idle,
            store_writers: 8,
            store_ingests: 40,
        }
    }
}

/// Latency percentiles of one phase, in µs.
#[derive(Debug, Clone, Serialize)]
pub struct Phase {
    /// Queries measured.
    pub queries: u32,
    /// Median round trip.
    pub p50_us: u64,
    /// 99th-percentile round trip.
    pub p99_us: u64,
    /// Mean round trip.
    pub mean_us: f64,
    /// Median planner time reported by the daemon.
    pub planning_p50_us: u64,
    /// Median of round trip − planner time (the daemon's and Zenoh's share).
    pub overhead_p50_us: u64,
    /// 99th percentile of round trip − planner time.
    pub overhead_p99_us: u64,
    /// Share of queries during which a training job was running.
    pub training_share: f64,
    /// Model version served at the end.
    pub model_version: u64,
}

/// The goals of the issue, evaluated.
#[derive(Debug, Clone, Serialize)]
pub struct Goals {
    /// busy p99 / idle p99.
    pub busy_idle_p99_ratio: f64,
    /// Whether `busy_idle_p99_ratio ≤ 1.5`.
    pub busy_idle_ok: bool,
    /// Daemon overhead (idle median of round trip − planning) / median raw Zenoh round trip
    /// after the same wait (the round trip minus the wait).
    pub overhead_vs_raw: f64,
    /// Whether `overhead_vs_raw ≤ 1.5`.
    pub overhead_ok: bool,
    /// Daemon overhead / median instant-echo round trip (informational: the echo pays no
    /// wake-up after an idle gap).
    pub overhead_vs_instant_echo: f64,
}

/// Result of [`run`].
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// What was measured.
    pub options: BenchServeOptions,
    /// `act` with the trainer idle.
    pub idle: Phase,
    /// `act` with the trainer busy.
    pub busy: Phase,
    /// Raw Zenoh round trip, instant echo: median, µs.
    pub raw_p50_us: u64,
    /// Raw Zenoh round trip, instant echo: 99th percentile, µs.
    pub raw_p99_us: u64,
    /// Median round trip, µs, to a queryable that hands each query to another (parked)
    /// thread, which replies — the hop every daemon `act` makes, without any of the
    /// daemon's work.
    pub handoff_p50_us: u64,
    /// The wait of the raw round trips after a wait: the idle phase's median planning time.
    pub raw_wait_us: u64,
    /// Median of (round trip − wait), µs, when that other thread first busy-waits
    /// `raw_wait_us`: a raw Zenoh reply's cost after the client and the network threads
    /// have been idle as long as during a real `act` (the goal's baseline).
    pub raw_after_wait_p50_us: u64,
    /// 99th percentile of (round trip − wait) of the same, µs.
    pub raw_after_wait_p99_us: u64,
    /// Below Zenoh: median round trip, µs, of a 64-byte ping-pong over a plain loopback TCP
    /// socket between two threads, back to back (`.0`) and after the echoing side first
    /// busy-waits `raw_wait_us` (`.1`, the wait subtracted) — the machine's own cost of
    /// waking idle threads, which every reply after planning pays.
    pub tcp_loopback_p50_us: (u64, u64),
    /// Training jobs completed during the busy phase.
    pub busy_trainings: u64,
    /// Goals.
    pub goals: Goals,
    /// Replay store with one `fsync` per ingest.
    pub store_always: StoreThroughput,
    /// Replay store with group commit.
    pub store_group: StoreThroughput,
}

/// Concurrent ingests into a replay store (16 transitions each, every one acknowledged
/// only once on disk).
#[derive(Debug, Clone, Serialize)]
pub struct StoreThroughput {
    /// Ingests acknowledged.
    pub ingests: u64,
    /// Acknowledged ingests per second.
    pub ingests_per_s: f64,
    /// `fsync` calls made.
    pub fsyncs: u64,
}

/// Measures the replay store alone: `writers` threads each append `ingests` batches of 16
/// transitions to a [`SharedStore`] in a temporary directory next to the system's temp
/// dir, with `config`.
pub fn store_throughput(
    config: StoreConfig,
    writers: u32,
    ingests: u32,
) -> anyhow::Result<StoreThroughput> {
    let dir = std::env::temp_dir().join(format!(
        "foresight-bench-store-{}-{:?}",
        std::process::id(),
        config.fsync
    ));
    let _ = std::fs::remove_dir_all(&dir);
    let (store, _) = ReplayStore::open(&dir, u64::MAX)?;
    let store = std::sync::Arc::new(SharedStore::new(store, config));
    let started = Instant::now();
    let outcome: anyhow::Result<()> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..writers)
            .map(|w| {
                let store = store.clone();
                s.spawn(move || -> std::io::Result<()> {
                    for k in 0..ingests {
                        let base = (w * ingests + k) * 16;
                        let batch: Vec<Transition> =
                            (base..base + 16).map(pendulum_transition).collect();
                        store.append(&batch)?;
                    }
                    Ok(())
                })
            })
            .collect();
        for h in handles {
            h.join()
                .map_err(|_| anyhow::anyhow!("a store writer panicked"))??;
        }
        Ok(())
    });
    let secs = started.elapsed().as_secs_f64();
    let fsyncs = store.fsyncs();
    drop(store);
    let _ = std::fs::remove_dir_all(&dir);
    outcome?;
    let n = writers as u64 * ingests as u64;
    Ok(StoreThroughput {
        ingests: n,
        ingests_per_s: n as f64 / secs.max(1e-9),
        fsyncs,
    })
}

fn percentile(sorted: &[u64], q: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn pendulum_transition(i: u32) -> Transition {
    // A rough pendulum trajectory sweep: enough structure for the model to fit.
    let th = (i as f32 * 0.013).sin() * std::f32::consts::PI;
    let thdot = ((i * 37) % 160) as f32 / 10.0 - 8.0;
    let u = ((i * 13) % 41) as f32 / 10.0 - 2.0;
    let thdot2 = (thdot + (3.0 * 10.0 / 2.0 * th.sin() + 3.0 * u) * 0.05).clamp(-8.0, 8.0);
    let th2 = th + thdot2 * 0.05;
    Transition {
        episode: (i / 200) as u64,
        step: i % 200,
        observation: vec![th.cos(), th.sin(), thdot],
        action: vec![u],
        reward: -(th * th + 0.1 * thdot * thdot + 0.001 * u * u),
        next_observation: vec![th2.cos(), th2.sin(), thdot2],
        terminated: false,
        truncated: false,
    }
}

/// Runs the benchmark (see the module docs). Takes a few tens of seconds with the
/// defaults; needs no running daemon and leaves nothing behind.
pub async fn run(opts: BenchServeOptions) -> anyhow::Result<Report> {
    let scratch = Scratch::new("serve")?;
    run_in(&opts, &scratch.endpoint, &scratch.data_dir).await
}

async fn run_in(
    opts: &BenchServeOptions,
    endpoint: &str,
    data_dir: &std::path::Path,
) -> anyhow::Result<Report> {
    let agent = "bench";
    let mut spec = AgentSpec::for_env(agent, "pendulum");
    spec.seed = 11;
    spec.model = ModelSpec::Ensemble(EnsembleSpec {
        members: opts.members,
        hidden_layers: opts.hidden_layers,
        hidden_width: opts.hidden_width,
        particles: opts.particles,
        ..EnsembleSpec::default()
    });
    spec.planner = PlannerSpec {
        kind: PlannerKind::Icem,
        budget: opts.budget,
        horizon: opts.horizon,
        ..PlannerSpec::default()
    };
    spec.training = TrainingSpec {
        every_transitions: opts.transitions.max(10),
        epochs: 20,
        ..TrainingSpec::default()
    };
    let cfg = DaemonConfig {
        listen: vec![endpoint.to_string()],
        data_dir: data_dir.to_path_buf(),
        compute_threads: opts.compute_threads,
        trainer_nice: opts.trainer_nice,
        trainer_sched_idle: opts.trainer_sched_idle,
        agents: vec![spec],
        ..DaemonConfig::default()
    };
    let daemon = Daemon::start(cfg).await?;
    // The raw Zenoh floor: a queryable on the daemon's own session answering at once.
    let reply_len = encode(&ActReply {
        version: foresight_proto::PROTOCOL_VERSION,
        episode: 0,
        step: 0,
        action: vec![0.0],
        controller: foresight_proto::Controller::Planner,
        model_version: 1,
        planning_us: 0,
        iterations: 0,
        predicted_cost: 0.0,
        aleatoric: 0.0,
        epistemic: 0.0,
        policy_version: 0,
        cwyc: None,
    })
    .len();
    let echo_key = "foresight-bench/echo";
    let echo = daemon
        .session()
        .declare_queryable(echo_key)
        .callback(move |q| {
            let _ = q.reply(q.key_expr().clone(), vec![0u8; reply_len]).wait();
        })
        .await
        .map_err(|e| anyhow::anyhow!("echo queryable: {e}"))?;
    // The same reply from another thread: the query crosses a channel to a parked thread.
    let handoff_key = "foresight-bench/handoff";
    let (tx, rx) = std::sync::mpsc::channel::<zenoh::query::Query>();
    let delay_us = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let delay = delay_us.clone();
    let replier = std::thread::spawn(move || {
        for q in rx {
            // Busy like a planning thread (a sleep would add its own wake-up).
            let until = Instant::now()
                + Duration::from_micros(delay.load(std::sync::atomic::Ordering::Relaxed));
            while Instant::now() < until {
                std::hint::spin_loop();
            }
            let _ = q.reply(q.key_expr().clone(), vec![0u8; reply_len]).wait();
        }
    });
    let tx = std::sync::Mutex::new(tx);
    let handoff = daemon
        .session()
        .declare_queryable(handoff_key)
        .callback(move |q| {
            if let Ok(t) = tx.lock() {
                // The replier only stops after this queryable is undeclared.
                let _ = t.send(q);
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("handoff queryable: {e}"))?;

    let outcome = measure(opts, endpoint, agent, echo_key, (handoff_key, &delay_us)).await;
    let _ = echo.undeclare().await;
    let _ = handoff.undeclare().await; // drops the sender: the replier's loop ends
    let _ = replier.join();
    daemon.shutdown(Duration::from_secs(30)).await?;
    outcome
}

async fn measure(
    opts: &BenchServeOptions,
    endpoint: &str,
    agent: &str,
    echo_key: &str,
    (handoff_key, delay_us): (&str, &std::sync::atomic::AtomicU64),
) -> anyhow::Result<Report> {
    let client = Client::connect(&ClientConfig {
        connect: vec![endpoint.to_string()],
        timeout: Duration::from_secs(30),
        ..ClientConfig::default()
    })
    .await?;
    client.wait_for_daemon(Duration::from_secs(30)).await?;
    let handle = client.agent(agent);
    // Feed data, wait for the first model.
    let n = opts.transitions.max(10);
    let mut i = 0;
    while i < n {
        let k = (n - i).min(1000);
        handle
            .ingest(&(i..i + k).map(pendulum_transition).collect::<Vec<_>>())
            .await?;
        i += k;
    }
    let until = Instant::now() + Duration::from_secs(600);
    while handle.status().await?.model_version == 0 {
        anyhow::ensure!(Instant::now() < until, "the first model was never trained");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }

    // Phase 1: trainer idle.
    handle
        .configure(&ConfigPatch {
            training_enabled: Some(false),
            ..ConfigPatch::default()
        })
        .await?;
    let idle = phase(&client, agent, opts, 1_000_000, None).await?;

    // Phase 2: trainer busy — jobs back to back, kept due by a trickle of transitions.
    handle
        .configure(&ConfigPatch {
            training_enabled: Some(true),
            train_every_transitions: Some(0),
            train_every_seconds: Some(0.001),
            train_epochs: Some(1000),
            ..ConfigPatch::default()
        })
        .await?;
    let before = handle.status().await?.trainings_done;
    handle.ingest(&[pendulum_transition(n)]).await?;
    let until = Instant::now() + Duration::from_secs(60);
    while !handle.status().await?.training {
        anyhow::ensure!(Instant::now() < until, "the trainer did not start");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let busy = phase(&client, agent, opts, 2_000_000, Some(n + 1)).await?;
    let busy_trainings = handle.status().await?.trainings_done - before;
    handle
        .configure(&ConfigPatch {
            training_enabled: Some(false),
            ..ConfigPatch::default()
        })
        .await?;

    // Phase 3: raw Zenoh round trips on the same path.
    let raw = round_trips(&client, echo_key, opts.raw_queries, opts.warmup).await?;
    let (raw_p50_us, raw_p99_us) = (percentile(&raw, 0.5), percentile(&raw, 0.99));
    let hop = round_trips(&client, handoff_key, opts.raw_queries, opts.warmup).await?;
    let handoff_p50_us = percentile(&hop, 0.5);
    let raw_wait_us = idle.planning_p50_us;
    delay_us.store(raw_wait_us, std::sync::atomic::Ordering::Relaxed);
    // As many as the idle phase measured, so both medians rest on the same sample size.
    let late: Vec<u64> = round_trips(&client, handoff_key, opts.queries, opts.warmup)
        .await?
        .into_iter()
        .map(|us| us.saturating_sub(raw_wait_us))
        .collect();
    let (raw_after_wait_p50_us, raw_after_wait_p99_us) =
        (percentile(&late, 0.5), percentile(&late, 0.99));
    let tcp_loopback_p50_us = (
        tcp_ping_pong(opts.raw_queries, 0)?,
        tcp_ping_pong(opts.queries, raw_wait_us)?,
    );
    client.close().await?;

    let store = |fsync| StoreConfig {
        fsync,
        ..StoreConfig::default()
    };
    let store_always = store_throughput(
        store(FsyncMode::Always),
        opts.store_writers,
        opts.store_ingests,
    )?;
    let store_group = store_throughput(
        store(FsyncMode::Group),
        opts.store_writers,
        opts.store_ingests,
    )?;

    let ratio = busy.p99_us as f64 / idle.p99_us.max(1) as f64;
    let over = idle.overhead_p50_us as f64 / raw_after_wait_p50_us.max(1) as f64;
    let over_echo = idle.overhead_p50_us as f64 / raw_p50_us.max(1) as f64;
    Ok(Report {
        options: opts.clone(),
        idle,
        busy,
        raw_p50_us,
        raw_p99_us,
        handoff_p50_us,
        raw_wait_us,
        raw_after_wait_p50_us,
        raw_after_wait_p99_us,
        tcp_loopback_p50_us,
        busy_trainings,
        store_always,
        store_group,
        goals: Goals {
            busy_idle_p99_ratio: ratio,
            busy_idle_ok: ratio <= 1.5,
            overhead_vs_raw: over,
            overhead_ok: over <= 1.5,
            overhead_vs_instant_echo: over_echo,
        },
    })
}

/// `n` timed round trips of a 32-byte query to `key` after `warmup` untimed ones, in µs,
/// sorted.
/// Median of (round trip − `wait_us`), µs, of `n` 64-byte ping-pongs over loopback TCP
/// (`TCP_NODELAY`) to a thread that busy-waits `wait_us` before echoing.
fn tcp_ping_pong(n: u32, wait_us: u64) -> anyhow::Result<u64> {
    use std::io::{Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
    let addr = listener.local_addr()?;
    let echo = std::thread::spawn(move || -> std::io::Result<()> {
        let (mut s, _) = listener.accept()?;
        s.set_nodelay(true)?;
        let mut b = [0u8; 64];
        while s.read_exact(&mut b).is_ok() {
            let until = Instant::now() + Duration::from_micros(wait_us);
            while Instant::now() < until {
                std::hint::spin_loop();
            }
            s.write_all(&b)?;
        }
        Ok(())
    });
    let mut c = std::net::TcpStream::connect(addr)?;
    c.set_nodelay(true)?;
    let mut b = [0u8; 64];
    let mut us = Vec::with_capacity(n as usize);
    for k in 0..n + 10 {
        let t = Instant::now();
        c.write_all(&b)?;
        c.read_exact(&mut b)?;
        if k >= 10 {
            us.push((t.elapsed().as_micros() as u64).saturating_sub(wait_us));
        }
    }
    drop(c);
    let _ = echo.join();
    us.sort_unstable();
    Ok(percentile(&us, 0.5))
}

async fn round_trips(client: &Client, key: &str, n: u32, warmup: u32) -> anyhow::Result<Vec<u64>> {
    let mut us = Vec::with_capacity(n as usize);
    for k in 0..n + warmup {
        let t = Instant::now();
        client.query_raw(key, vec![0u8; 32]).await?;
        if k >= warmup {
            us.push(t.elapsed().as_micros() as u64);
        }
    }
    us.sort_unstable();
    Ok(us)
}

/// One phase of `act` queries on fresh episodes of 50 steps each (iCEM carries its memory
/// from step to step). `trickle`: feed one new transition per query from this index on.
async fn phase(
    client: &Client,
    agent: &str,
    opts: &BenchServeOptions,
    episode_base: u64,
    trickle: Option<u32>,
) -> anyhow::Result<Phase> {
    let handle = client.agent(agent);
    let mut rtt = Vec::new();
    let mut planning = Vec::new();
    let mut overhead = Vec::new();
    let (mut training_hits, mut checks) = (0u32, 0u32);
    let mut model_version = 0;
    let total = opts.queries + opts.warmup;
    for k in 0..total {
        let (episode, step) = (episode_base + (k / 50) as u64, k % 50);
        let th = (k as f32 * 0.1).sin() * 3.0;
        let req = ActRequest::new(episode, step, vec![th.cos(), th.sin(), 0.5]);
        let t = Instant::now();
        let reply = handle.act_with(&req).await?;
        let us = t.elapsed().as_micros() as u64;
        model_version = reply.model_version;
        if k >= opts.warmup {
            rtt.push(us);
            planning.push(reply.planning_us);
            overhead.push(us.saturating_sub(reply.planning_us));
        }
        if let Some(base) = trickle {
            if k % 10 == 0 {
                checks += 1;
                training_hits += handle.status().await?.training as u32;
                handle.ingest(&[pendulum_transition(base + k)]).await?;
            }
        }
    }
    let mean_us = rtt.iter().sum::<u64>() as f64 / rtt.len().max(1) as f64;
    rtt.sort_unstable();
    planning.sort_unstable();
    overhead.sort_unstable();
    Ok(Phase {
        queries: opts.queries,
        p50_us: percentile(&rtt, 0.5),
        p99_us: percentile(&rtt, 0.99),
        mean_us,
        planning_p50_us: percentile(&planning, 0.5),
        overhead_p50_us: percentile(&overhead, 0.5),
        overhead_p99_us: percentile(&overhead, 0.99),
        training_share: if checks == 0 {
            0.0
        } else {
            training_hits as f64 / checks as f64
        },
        model_version,
    })
}
