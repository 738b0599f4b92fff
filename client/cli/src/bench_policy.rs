//! `foresight bench policy`: the policy's inference against this machine's single-thread
//! sgemm (kernel rows, [`foresight_server::policy::bench`]), then `act` in `policy` mode
//! against `plan` mode through an embedded daemon on loopback: the round trip and the
//! server-side time (`planning_us`, the policy's inference time in `policy` mode).

use std::time::{Duration, Instant};

use foresight_client::{Client, ClientConfig};
use foresight_proto::{ActMode, ActRequest, AgentSpec, PolicySpec};
use foresight_server::service::{Daemon, DaemonConfig};
use serde::Serialize;

use crate::pct;

/// `act` latency of one mode through the daemon.
#[derive(Debug, Clone, Serialize)]
pub struct ActRow {
    /// `policy` or `plan`.
    pub mode: String,
    /// Queries timed.
    pub queries: u32,
    /// Round trip p50, µs.
    pub rtt_p50_us: u64,
    /// Round trip p99, µs.
    pub rtt_p99_us: u64,
    /// Server-side time p50 (`planning_us`), µs.
    pub server_p50_us: u64,
    /// Server-side time p99, µs.
    pub server_p99_us: u64,
}

/// Runs the daemon half with `queries` queries per mode on a pendulum agent (ground-truth
/// model, iCEM budget 300, H 30, policy `hidden_layers × hidden_width`).
pub async fn act_rows(
    queries: u32,
    hidden_layers: u32,
    hidden_width: u32,
) -> anyhow::Result<Vec<ActRow>> {
    let scratch = crate::Scratch::new("policy")?;
    let endpoint = scratch.endpoint.clone();
    let mut spec = AgentSpec::for_env("bench-policy", "pendulum");
    spec.policy = Some(PolicySpec {
        hidden_layers,
        hidden_width,
        ..PolicySpec::default()
    });
    let daemon = Daemon::start(DaemonConfig {
        listen: vec![endpoint.clone()],
        data_dir: scratch.data_dir.clone(),
        agents: vec![spec],
        ..DaemonConfig::default()
    })
    .await?;
    let result = async {
        let client = Client::connect(&ClientConfig {
            connect: vec![endpoint.clone()],
            timeout: Duration::from_secs(30),
            ..ClientConfig::default()
        })
        .await?;
        client.wait_for_daemon(Duration::from_secs(30)).await?;
        let handle = client.agent("bench-policy");
        let mut rows = Vec::new();
        for (k, (mode, name)) in [(ActMode::Policy, "policy"), (ActMode::Plan, "plan")]
            .into_iter()
            .enumerate()
        {
            let (mut rtt, mut server) = (Vec::new(), Vec::new());
            let warmup = 20;
            for q in 0..queries + warmup {
                let th = (q as f32 * 0.1).sin() * 3.0;
                let mut req = ActRequest::new(
                    1000 * k as u64 + (q / 50) as u64,
                    q % 50,
                    vec![th.cos(), th.sin(), 0.5],
                );
                req.mode = mode;
                let t = Instant::now();
                let r = handle.act_with(&req).await?;
                if q >= warmup {
                    rtt.push(t.elapsed().as_micros() as u64);
                    server.push(r.planning_us);
                }
            }
            rtt.sort_unstable();
            server.sort_unstable();
            rows.push(ActRow {
                mode: name.into(),
                queries,
                rtt_p50_us: pct(&rtt, 0.5),
                rtt_p99_us: pct(&rtt, 0.99),
                server_p50_us: pct(&server, 0.5),
                server_p99_us: pct(&server, 0.99),
            });
        }
        anyhow::Ok(rows)
    }
    .await;
    daemon.shutdown(Duration::from_secs(30)).await?;
    result
}
