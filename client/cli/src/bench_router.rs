//! `foresight bench router`: the `act` round trip client → router → daemon with the secure
//! deployment of `deploy/secure` (TLS, mutual TLS for the daemon, passwords, access
//! control) against plain TCP on the same topology, in one process on loopback.
//!
//! Two routers ([`router::config`]), each with an embedded daemon in client mode hosting the
//! same pendulum agent (random shooting 100 × 15 on the ground-truth model, so planning is
//! short and steady). For each emulated one-way delay, the client's link to each router
//! goes through a [`Relay`] adding it (none at zero delay: the client connects directly);
//! acts to the two routers are interleaved, so drift on a shared host hits both alike.
//!
//! Per row: p50/p99 round trip of each side, the TLS/TCP p50 ratio (the cost of the
//! security), and the median time above the emulated round trip plus the daemon's own
//! planning time (what the network path adds beyond the link's delay).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use foresight_client::{Client, ClientConfig};
use foresight_proto::{AgentSpec, PlannerKind, PlannerSpec};
use foresight_server::service::{Daemon, DaemonConfig, Mode};
use serde::Serialize;

use crate::relay::Relay;
use crate::{free_port, pct, router};

/// What to measure.
#[derive(Debug, Clone)]
pub struct Options {
    /// The output directory of `deploy/secure/make-dev-certs.sh` (its router certificate
    /// must name `127.0.0.1`, the script's default).
    pub secure_dir: PathBuf,
    /// One-way delays of the client's link, one row each.
    pub delays: Vec<Duration>,
    /// Timed acts per side and row (after a warm-up).
    pub queries: u32,
}

/// One row of the table.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// Emulated round trip (twice the one-way delay), µs.
    pub rtt_us: u64,
    /// Plain TCP round trip p50, µs.
    pub tcp_p50_us: u64,
    /// Plain TCP round trip p99, µs.
    pub tcp_p99_us: u64,
    /// Secure (TLS, auth, ACL) round trip p50, µs.
    pub tls_p50_us: u64,
    /// Secure round trip p99, µs.
    pub tls_p99_us: u64,
    /// `tls_p50 / tcp_p50`.
    pub tls_tcp_p50_ratio: f64,
    /// Median of round trip − emulated RTT − planning time, plain TCP, µs.
    pub tcp_above_us: u64,
    /// The same through the secure router, µs.
    pub tls_above_us: u64,
    /// Acts timed per side.
    pub queries: u32,
}

/// One router with its daemon.
struct Side {
    _router: zenoh::Session,
    daemon: Daemon,
    data_dir: PathBuf,
    /// Where clients reach the router: `(scheme, port)`.
    client_port: u16,
    scheme: &'static str,
    /// The client's Zenoh config file (TLS root and login), if any.
    client_zenoh: Option<PathBuf>,
}

const AGENT: &str = "bench-router";

fn spec() -> AgentSpec {
    let mut s = AgentSpec::for_env(AGENT, "pendulum");
    s.planner = PlannerSpec {
        kind: PlannerKind::RandomShooting,
        budget: 100,
        horizon: 15,
        ..PlannerSpec::default()
    };
    s
}

async fn side(secure: Option<&Path>) -> anyhow::Result<Side> {
    let (client_port, daemon_port) = (free_port()?, free_port()?);
    let scheme = if secure.is_some() { "tls" } else { "tcp" };
    let listen = match secure {
        Some(_) => vec![
            format!("tls/127.0.0.1:{client_port}"),
            format!("tls/127.0.0.1:{daemon_port}#enable_mtls=true"),
        ],
        None => vec![format!("tcp/127.0.0.1:{client_port}")],
    };
    let file = secure.map(|d| d.join("router.json5"));
    let mut zc = router::config(file.as_deref(), &listen)?;
    zc.insert_json5("scouting/multicast/enabled", "false")
        .map_err(|e| anyhow::anyhow!("router config: {e}"))?;
    let router = zenoh::open(zc)
        .await
        .map_err(|e| anyhow::anyhow!("cannot start the {scheme} router: {e}"))?;
    let data_dir = std::env::temp_dir().join(format!(
        "foresight-bench-router-{}-{client_port}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&data_dir);
    let daemon_ep = match secure {
        Some(_) => format!("tls/127.0.0.1:{daemon_port}"),
        None => format!("tcp/127.0.0.1:{client_port}"),
    };
    let daemon = Daemon::start(DaemonConfig {
        mode: Mode::Client,
        listen: Vec::new(),
        connect: vec![daemon_ep],
        zenoh_config: secure.map(|d| d.join("daemon.json5")),
        data_dir: data_dir.clone(),
        compute_threads: 1,
        agents: vec![spec()],
        ..DaemonConfig::default()
    })
    .await?;
    Ok(Side {
        _router: router,
        daemon,
        data_dir,
        client_port,
        scheme,
        client_zenoh: secure.map(|d| d.join("client.json5")),
    })
}

impl Side {
    /// A client through a relay adding `one_way` (directly at zero), and the relay.
    async fn client(&self, one_way: Duration) -> anyhow::Result<(Client, Option<Relay>)> {
        let router = format!("127.0.0.1:{}", self.client_port).parse()?;
        let relay = if one_way.is_zero() {
            None
        } else {
            Some(Relay::start("127.0.0.1:0".parse()?, router, one_way)?)
        };
        let port = relay
            .as_ref()
            .map_or(self.client_port, |r| r.local_addr().port());
        let client = Client::connect(&ClientConfig {
            connect: vec![format!("{}/127.0.0.1:{port}", self.scheme)],
            mode: "client".into(),
            timeout: Duration::from_secs(5),
            zenoh_config: self.client_zenoh.clone(),
            ..ClientConfig::default()
        })
        .await?;
        // The router learns the daemon's queryables, the session the router's: the first
        // act is answered once both have.
        let until = Instant::now() + Duration::from_secs(30);
        while client.agent(AGENT).act(1, 0, obs(0)).await.is_err() {
            anyhow::ensure!(
                Instant::now() < until,
                "no daemon answered through the {} router",
                self.scheme
            );
        }
        Ok((client, relay))
    }
}

fn obs(step: u32) -> Vec<f32> {
    let th = step as f32 * 0.1;
    vec![th.cos(), th.sin(), 0.0]
}

/// The secure directory to use: `given`, else one made now by the repository's
/// `deploy/secure/make-dev-certs.sh` (found from the working directory) in a temporary
/// directory, which is returned for removal.
pub fn secure_dir(given: Option<PathBuf>) -> anyhow::Result<(PathBuf, Option<PathBuf>)> {
    if let Some(d) = given {
        anyhow::ensure!(
            d.join("router.json5").exists(),
            "{} holds no router.json5: make it with deploy/secure/make-dev-certs.sh {}",
            d.display(),
            d.display()
        );
        return Ok((d, None));
    }
    let script = Path::new("deploy/secure/make-dev-certs.sh");
    anyhow::ensure!(
        script.exists(),
        "pass --secure-dir DIR, made by deploy/secure/make-dev-certs.sh DIR (or run from the \
         repository's root, where that script is)"
    );
    let dir = std::env::temp_dir().join(format!("foresight-bench-secure-{}", std::process::id()));
    let out = std::process::Command::new("bash")
        .arg(script)
        .arg(&dir)
        .output()?;
    anyhow::ensure!(
        out.status.success(),
        "make-dev-certs.sh failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    Ok((dir.clone(), Some(dir)))
}

/// Runs the benchmark (see the module docs). Needs no running daemon or router.
pub async fn run(opts: &Options, progress: impl Fn(&str)) -> anyhow::Result<Vec<Row>> {
    let plain = side(None).await?;
    let secure = side(Some(&opts.secure_dir)).await?;
    let mut rows = Vec::new();
    let result = async {
        for &one_way in &opts.delays {
            progress(&format!("one-way delay {one_way:?}"));
            let rtt = one_way * 2;
            let (tcp, _r1) = plain.client(one_way).await?;
            let (tls, _r2) = secure.client(one_way).await?;
            let mut took = [Vec::new(), Vec::new()];
            let mut above = [Vec::new(), Vec::new()];
            let warmup = 10;
            for q in 0..opts.queries + warmup {
                for (i, c) in [&tcp, &tls].into_iter().enumerate() {
                    let t = Instant::now();
                    let r = c
                        .agent(AGENT)
                        .act(2 + u64::from(q / 100), q % 100, obs(q))
                        .await?;
                    let d = t.elapsed();
                    if q >= warmup {
                        took[i].push(d.as_micros() as u64);
                        let plan = Duration::from_micros(r.planning_us);
                        above[i].push(d.saturating_sub(rtt + plan).as_micros() as u64);
                    }
                }
            }
            for v in took.iter_mut().chain(above.iter_mut()) {
                v.sort_unstable();
            }
            let (tcp50, tls50) = (pct(&took[0], 0.5), pct(&took[1], 0.5));
            rows.push(Row {
                rtt_us: rtt.as_micros() as u64,
                tcp_p50_us: tcp50,
                tcp_p99_us: pct(&took[0], 0.99),
                tls_p50_us: tls50,
                tls_p99_us: pct(&took[1], 0.99),
                tls_tcp_p50_ratio: tls50 as f64 / tcp50.max(1) as f64,
                tcp_above_us: pct(&above[0], 0.5),
                tls_above_us: pct(&above[1], 0.5),
                queries: opts.queries,
            });
            tcp.close().await?;
            tls.close().await?;
        }
        anyhow::Ok(())
    }
    .await;
    for s in [plain, secure] {
        s.daemon.shutdown(Duration::from_secs(30)).await?;
        let _ = std::fs::remove_dir_all(&s.data_dir);
    }
    result.map(|()| rows)
}

/// Prints `rows` as the benchmark's table.
pub fn print(rows: &[Row]) {
    println!(
        "act round trip client → router → daemon on loopback, pendulum random shooting 100 × 15; \
         TLS = deploy/secure (TLS, mutual TLS for the daemon, passwords, access control)"
    );
    println!(
        "{:>9} {:>10} {:>10} {:>10} {:>10} {:>8} {:>14} {:>14}",
        "RTT ms",
        "TCP p50",
        "TCP p99",
        "TLS p50",
        "TLS p99",
        "TLS/TCP",
        "TCP above ms",
        "TLS above ms"
    );
    let ms = |us: u64| us as f64 / 1e3;
    for r in rows {
        println!(
            "{:>9.1} {:>10.3} {:>10.3} {:>10.3} {:>10.3} {:>8.2} {:>14.3} {:>14.3}",
            ms(r.rtt_us),
            ms(r.tcp_p50_us),
            ms(r.tcp_p99_us),
            ms(r.tls_p50_us),
            ms(r.tls_p99_us),
            r.tls_tcp_p50_ratio,
            ms(r.tcp_above_us),
            ms(r.tls_above_us),
        );
    }
    println!(
        "(times in ms; \"above\": median round trip − emulated RTT − the daemon's planning time)"
    );
}
