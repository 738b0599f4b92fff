//! One `act` query, with and without options.
//!
//! ```sh
//! foresightd &   # then create an agent "pendulum", e.g. with the `episodes` example
//! cargo run --release -p foresight-client --example act -- tcp/127.0.0.1:7447 pendulum
//! ```

use std::time::Duration;

use foresight_client::{ActOptions, Client, ClientConfig, ClientError};
use foresight_proto::ActMode;

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<(), ClientError> {
    let mut args = std::env::args().skip(1);
    let endpoint = args.next().unwrap_or_else(|| "tcp/127.0.0.1:7447".into());
    let agent_name = args.next().unwrap_or_else(|| "pendulum".into());
    let client = Client::connect(&ClientConfig {
        connect: vec![endpoint],
        timeout: Duration::from_secs(5),
        ..ClientConfig::default()
    })
    .await?;
    let agent = client.agent(&agent_name);
    let spec = agent.spec().await?;
    println!(
        "agent {}: obs {} · act {} in {:?}..{:?}",
        spec.name, spec.obs_dim, spec.act_dim, spec.action_low, spec.action_high
    );
    let obs = vec![0.0; spec.obs_dim as usize];
    let reply = agent.act(1, 0, obs.clone()).await?;
    println!(
        "action {:?} from {:?} ({} iterations, {} µs)",
        reply.action, reply.controller, reply.iterations, reply.planning_us
    );
    // The planner with a 20 ms deadline.
    let opts = ActOptions {
        mode: ActMode::Plan,
        deadline: Some(Duration::from_millis(20)),
        ..ActOptions::default()
    };
    let reply = agent.act_opts(1, 1, obs, &opts).await?;
    println!(
        "with a 20 ms deadline: {:?} in {} µs",
        reply.action, reply.planning_us
    );
    match client.agent("no-such-agent").status().await {
        Err(e) => println!("typed error: {e} (code {:?})", e.code()),
        Ok(_) => println!("unexpected: an agent named no-such-agent exists"),
    }
    client.close().await
}
