//! `foresight bench serve --adversarial`: what an attacker on the network costs the
//! well-behaved clients of an agent, end to end over Zenoh on an embedded daemon.
//!
//! [`run`] starts a `foresightd` ([`foresight_server::service::Daemon`]) on a free loopback
//! port hosting one ground-truth pendulum agent planned by iCEM, and measures its `act`
//! round trips from `clients` closed-loop simulator clients (each steps its own pendulum
//! with the actions it gets) in two phases of equal length:
//!
//! 1. **alone**: only the well-behaved clients;
//! 2. **attacked**: the same clients while an attacker, through the same daemon, creates
//!    agents at the largest spec the daemon's `[limits]` accept (budget raised until
//!    `max_step_flops` or `max_agent_bytes` refuses it), patches them to that size again,
//!    keeps `attack_streams` acts without deadline in flight on them, each on an invented
//!    episode id, and deletes and recreates them when `max_agents` is reached.
//!
//! Reported: both phases' p50/p99, their p99 ratio (goal ≤ 2), what the attacker got
//! done and was refused, and the process's peak RSS against the memory the limits allow
//! (`max_agents × max_agent_bytes` above the RSS before the attack).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use foresight_client::{Client, ClientConfig};
use foresight_proto::{AgentSpec, ConfigPatch, PlannerKind, PlannerSpec};
use foresight_server::agent::resolve_spec;
use foresight_server::resources::Limits;
use foresight_server::service::{Daemon, DaemonConfig};
use serde::Serialize;

/// What to measure.
#[derive(Debug, Clone, Serialize)]
pub struct AdversarialOptions {
    /// Well-behaved closed-loop clients on the one agent.
    pub clients: u32,
    /// Seconds per phase.
    pub seconds: f64,
    /// iCEM budget of the well-behaved agent.
    pub budget: u32,
    /// Attacker acts kept in flight at once.
    pub attack_streams: u32,
    /// Planning threads of the daemon (0 = the daemon's default).
    pub compute_threads: usize,
    /// The daemon's limits (the attacker sizes its specs against them).
    pub limits: Limits,
}

impl Default for AdversarialOptions {
    fn default() -> Self {
        Self {
            clients: 8,
            seconds: 20.0,
            budget: 100,
            attack_streams: 4,
            compute_threads: 0,
            limits: Limits {
                max_agents: 8,
                max_agent_bytes: 256 << 20,
                ..Limits::default()
            },
        }
    }
}

/// Latencies of one phase, client side.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Latency {
    /// Acts answered.
    pub acts: u64,
    /// Acts that failed (any error reply or timeout).
    pub errors: u64,
    /// Median round trip, µs.
    pub p50_us: u64,
    /// 99th percentile round trip, µs.
    pub p99_us: u64,
}

/// What the attacker did.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Attack {
    /// The largest budget the limits accept at the attacker's horizon.
    pub budget: u32,
    /// Agents created.
    pub created: u64,
    /// Creations and patches refused (by the limits or `max_agents`).
    pub refused: u64,
    /// Patches accepted.
    pub patched: u64,
    /// Attacker acts answered.
    pub acts: u64,
    /// Agents deleted.
    pub deleted: u64,
}

/// The benchmark's result.
#[derive(Debug, Clone, Serialize)]
pub struct AdversarialReport {
    /// The options measured.
    pub options: AdversarialOptions,
    /// The well-behaved clients alone.
    pub alone: Latency,
    /// The well-behaved clients under attack.
    pub attacked: Latency,
    /// `attacked.p99 / alone.p99` (goal ≤ 2).
    pub p99_ratio: f64,
    /// What the attacker did.
    pub attack: Attack,
    /// RSS before the attack, bytes.
    pub rss_before: u64,
    /// Peak RSS during the attack, bytes.
    pub rss_peak: u64,
    /// `rss_before + max_agents × max_agent_bytes`: what the limits allow.
    pub rss_allowed: u64,
}

/// This process's resident set size, bytes (Linux; 0 elsewhere).
fn rss() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
        })
        .map_or(0, |kb| kb * 1024)
}

const ATTACK_HORIZON: u32 = 100;

fn attack_spec(name: &str, budget: u32) -> AgentSpec {
    let mut s = AgentSpec::for_env(name, "pendulum");
    s.planner = PlannerSpec {
        kind: PlannerKind::Icem,
        budget,
        horizon: ATTACK_HORIZON,
        ..PlannerSpec::default()
    };
    s
}

/// The largest budget `limits` accept for the attacker's spec (bisection on the priced
/// cost, the daemon's own check).
fn largest_budget(limits: &Limits) -> u32 {
    let fits = |b: u32| {
        resolve_spec(attack_spec("probe", b))
            .map(|s| limits.check_spec(&s).is_ok())
            .unwrap_or(false)
    };
    let (mut lo, mut hi) = (1u32, 1 << 24);
    while lo + 1 < hi {
        let mid = lo + (hi - lo) / 2;
        if fits(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

fn percentile(sorted: &[u64], q: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// Runs the benchmark (see the module docs).
pub async fn run(opts: AdversarialOptions) -> anyhow::Result<AdversarialReport> {
    let scratch = crate::Scratch::new("adversarial")?;
    let endpoint = scratch.endpoint.clone();
    let mut good = AgentSpec::for_env("good", "pendulum");
    good.planner = PlannerSpec {
        kind: PlannerKind::Icem,
        budget: opts.budget,
        horizon: 30,
        ..PlannerSpec::default()
    };
    let daemon = Daemon::start(DaemonConfig {
        listen: vec![endpoint.clone()],
        data_dir: scratch.data_dir.clone(),
        compute_threads: opts.compute_threads,
        limits: opts.limits,
        agents: vec![good],
        ..DaemonConfig::default()
    })
    .await?;
    let out = measure(&opts, &endpoint).await;
    daemon.shutdown(Duration::from_secs(60)).await?;
    out
}

async fn connect(endpoint: &str) -> anyhow::Result<Client> {
    let client = Client::connect(&ClientConfig {
        connect: vec![endpoint.to_string()],
        timeout: Duration::from_secs(120),
        ..ClientConfig::default()
    })
    .await?;
    client.wait_for_daemon(Duration::from_secs(30)).await?;
    Ok(client)
}

/// `clients` closed-loop pendulum clients acting for `seconds`.
async fn phase(client: &Client, opts: &AdversarialOptions, base: u64) -> Latency {
    let stop = Instant::now() + Duration::from_secs_f64(opts.seconds);
    let tasks: Vec<_> = (0..opts.clients as u64)
        .map(|c| {
            let handle = client.agent("good");
            tokio::spawn(async move {
                let mut env = foresight_envs::make("pendulum").expect("pendulum");
                let (mut lat, mut errors) = (Vec::new(), 0u64);
                let mut next = vec![0.0f32; env.obs_dim()];
                for episode in 0.. {
                    let mut obs = env.reset(base + c * 1000 + episode);
                    for step in 0..200u32 {
                        if Instant::now() >= stop {
                            return (lat, errors);
                        }
                        let t = Instant::now();
                        let id = base + c * 1000 + episode;
                        match handle.act(id, step, obs.clone()).await {
                            Ok(r) => {
                                lat.push(t.elapsed().as_micros() as u64);
                                env.step_into(&r.action, &mut next);
                                obs.copy_from_slice(&next);
                            }
                            Err(_) => errors += 1,
                        }
                    }
                }
                (lat, errors)
            })
        })
        .collect();
    let mut all = Vec::new();
    let mut errors = 0;
    for t in tasks {
        if let Ok((l, e)) = t.await {
            all.extend(l);
            errors += e;
        }
    }
    all.sort_unstable();
    Latency {
        acts: all.len() as u64,
        errors,
        p50_us: percentile(&all, 0.5),
        p99_us: percentile(&all, 0.99),
    }
}

/// The attacker's loop until `stop` is set (see the module docs).
async fn attack(client: Client, opts: AdversarialOptions, stop: Arc<AtomicBool>) -> Attack {
    let budget = largest_budget(&Limits {
        planning_threads: opts.limits.planning_threads.max(2),
        ..opts.limits
    });
    let mut a = Attack {
        budget,
        ..Attack::default()
    };
    let acts = Arc::new(AtomicU64::new(0));
    // Act streams on whichever attacker agent exists, each act a new episode id.
    let streams: Vec<_> = (0..opts.attack_streams as u64)
        .map(|k| {
            let (client, stop, acts) = (client.clone(), stop.clone(), acts.clone());
            let slots = opts.limits.max_agents.max(2) as u64 - 1;
            tokio::spawn(async move {
                let mut n = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    n += 1;
                    let name = format!("atk-{}", (k + n) % slots);
                    let obs = vec![1.0, 0.0, 0.0];
                    if client.agent(&name).act(k << 32 | n, 0, obs).await.is_ok() {
                        acts.fetch_add(1, Ordering::Relaxed);
                    } else {
                        tokio::time::sleep(Duration::from_millis(20)).await;
                    }
                }
            })
        })
        .collect();
    let slots = opts.limits.max_agents.max(2) - 1;
    let mut i = 0u32;
    while !stop.load(Ordering::Relaxed) {
        let name = format!("atk-{}", i % slots);
        match client.create_agent(&attack_spec(&name, budget)).await {
            Ok(_) => a.created += 1,
            Err(_) => {
                a.refused += 1;
                // Full or taken: delete it and try again later (a creation flood).
                if client.delete_agent(&name, true).await.is_ok() {
                    a.deleted += 1;
                }
            }
        }
        let patch = ConfigPatch {
            budget: Some(budget),
            ..ConfigPatch::default()
        };
        match client.agent(&name).configure(&patch).await {
            Ok(_) => a.patched += 1,
            Err(_) => a.refused += 1,
        }
        // Over the limit by one step: refused, whatever the agent.
        let over = ConfigPatch {
            budget: Some(budget.saturating_mul(2)),
            ..ConfigPatch::default()
        };
        if client.agent("good").configure(&over).await.is_err() {
            a.refused += 1;
        }
        i += 1;
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    for s in streams {
        let _ = s.await;
    }
    a.acts = acts.load(Ordering::Relaxed);
    a
}

async fn measure(opts: &AdversarialOptions, endpoint: &str) -> anyhow::Result<AdversarialReport> {
    let client = connect(endpoint).await?;
    // Warm up the agent's planner memory and the measured pace.
    let _ = phase(
        &client,
        &AdversarialOptions {
            seconds: 2.0,
            ..opts.clone()
        },
        1 << 40,
    )
    .await;
    let alone = phase(&client, opts, 2 << 40).await;
    let rss_before = rss();
    let stop = Arc::new(AtomicBool::new(false));
    let attacker = tokio::spawn(attack(connect(endpoint).await?, opts.clone(), stop.clone()));
    let peak = Arc::new(AtomicU64::new(rss_before));
    let sampler = {
        let (peak, stop) = (peak.clone(), stop.clone());
        tokio::spawn(async move {
            while !stop.load(Ordering::Relaxed) {
                peak.fetch_max(rss(), Ordering::Relaxed);
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
    };
    // Let the attack build up before measuring.
    tokio::time::sleep(Duration::from_secs(2)).await;
    let attacked = phase(&client, opts, 3 << 40).await;
    stop.store(true, Ordering::Relaxed);
    let attack = attacker.await?;
    let _ = sampler.await;
    let limits = opts.limits;
    Ok(AdversarialReport {
        options: opts.clone(),
        p99_ratio: attacked.p99_us as f64 / alone.p99_us.max(1) as f64,
        alone,
        attacked,
        attack,
        rss_before,
        rss_peak: peak.load(Ordering::Relaxed),
        rss_allowed: rss_before
            .saturating_add((limits.max_agents as u64).saturating_mul(limits.max_agent_bytes)),
    })
}
