//! A simulator loop with the [`Episodes`](foresight_client::Episodes) helper: episode and
//! step numbering, `act` per step, transitions streamed in the background with
//! backpressure, every one acknowledged at the end. Creates a ground-truth pendulum agent
//! if the daemon does not host one yet.
//!
//! ```sh
//! foresightd &          # listens on tcp/127.0.0.1:7447
//! cargo run --release -p foresight-client --example episodes -- tcp/127.0.0.1:7447 3
//! ```
//!
//! Kill and restart the daemon while it runs: the episode waits for it and goes on.

use std::time::Duration;

use foresight_client::{Client, ClientConfig, EpisodeOptions};
use foresight_proto::{AgentSpec, PlannerKind};

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let endpoint = args.next().unwrap_or_else(|| "tcp/127.0.0.1:7447".into());
    let episodes: u32 = args.next().map(|s| s.parse()).transpose()?.unwrap_or(3);
    let client = Client::connect(&ClientConfig {
        connect: vec![endpoint],
        recovery: Duration::from_secs(120),
        ..ClientConfig::default()
    })
    .await?;
    client.wait_for_daemon(Duration::from_secs(10)).await?;
    if !client.list_agents().await?.iter().any(|a| a == "pendulum") {
        let mut spec = AgentSpec::for_env("pendulum", "pendulum");
        spec.planner.kind = PlannerKind::Icem;
        spec.planner.budget = 300;
        client.create_agent(&spec).await?;
        println!("created agent pendulum (iCEM on the ground-truth pendulum)");
    }
    let agent = client.agent("pendulum");
    let set = agent.episodes(EpisodeOptions::default());
    let mut env = foresight_envs::make("pendulum")?;
    let mut next = vec![0.0f32; env.obs_dim()];
    for i in 0..episodes {
        let mut ep = set.begin();
        let mut obs = env.reset(i as u64);
        let mut ret = 0.0f64;
        for step in 0..env.max_episode_steps() {
            let reply = ep.act(&obs).await?;
            let info = env.step_into(&reply.action, &mut next);
            ret += info.reward as f64;
            let last = step + 1 == env.max_episode_steps();
            ep.record(
                &obs,
                &reply.action,
                info.reward,
                &next,
                info.terminated,
                last,
            )
            .await?;
            obs.copy_from_slice(&next);
            if info.terminated {
                break;
            }
        }
        println!(
            "episode {} (id {}): return {ret:.1} in {} steps",
            i,
            ep.id(),
            ep.step()
        );
        ep.end().await?;
    }
    let stats = set.finish().await?;
    println!(
        "{} transitions acknowledged in {} batches ({} new, {} already stored); the agent holds {}",
        stats.acknowledged, stats.batches, stats.accepted, stats.duplicates, stats.stored_total
    );
    client.close().await?;
    Ok(())
}
