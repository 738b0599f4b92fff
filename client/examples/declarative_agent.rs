//! An agent for an environment the daemon has no code for: the spec carries only the
//! dimensions, the action bounds, a learned ensemble and a declarative cost (here the
//! pendulum's: θ² + 0.1 θ̇² + 0.001 u² on the observation `(cos θ, sin θ, θ̇)`). The
//! daemon learns the dynamics from the transitions clients stream in.
//!
//! ```sh
//! foresightd &
//! cargo run --release -p foresight-client --example declarative_agent -- tcp/127.0.0.1:7447
//! ```

use std::time::Duration;

use foresight_client::{Client, ClientConfig, ClientError};
use foresight_proto::{
    AgentSpec, CostSpec, CostTerm, DeclarativeCost, EnsembleSpec, ModelSpec, PlannerKind,
    PlannerSpec, TaskCost, TrainingSpec, PROTOCOL_VERSION,
};

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> Result<(), ClientError> {
    let endpoint = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "tcp/127.0.0.1:7447".into());
    let client = Client::connect(&ClientConfig {
        connect: vec![endpoint],
        ..ClientConfig::default()
    })
    .await?;
    client.wait_for_daemon(Duration::from_secs(10)).await?;
    let spec = AgentSpec {
        version: PROTOCOL_VERSION,
        name: "my-pendulum".into(),
        env: None,
        obs_dim: 3,
        act_dim: 1,
        action_low: vec![-2.0],
        action_high: vec![2.0],
        model: ModelSpec::Ensemble(EnsembleSpec {
            hidden_layers: 3,
            hidden_width: 64,
            particles: 4,
            ..EnsembleSpec::default()
        }),
        planner: PlannerSpec {
            kind: PlannerKind::Icem,
            budget: 200,
            horizon: 25,
            ..PlannerSpec::default()
        },
        cost: CostSpec {
            task: TaskCost::Declarative(DeclarativeCost {
                terms: vec![
                    CostTerm::Angle {
                        cos_dim: 0,
                        sin_dim: 1,
                        weight: 1.0,
                        target: 0.0,
                    },
                    CostTerm::Quadratic {
                        dim: 2,
                        weight: 0.1,
                        center: 0.0,
                    },
                    CostTerm::Action { weight: 0.001 },
                ],
                terminal_weight: 1.0,
            }),
            ..CostSpec::default()
        },
        training: TrainingSpec {
            every_transitions: 200,
            epochs: 40,
            ..TrainingSpec::default()
        },
        seed: 1,
        policy: None,
        cwyc: None,
    };
    match client.create_agent(&spec).await {
        Ok(created) => println!(
            "created {}: obs {} · act {} · model {:?}",
            created.name, created.obs_dim, created.act_dim, created.model
        ),
        Err(e) => println!("not created: {e}"),
    }
    let status = client.agent("my-pendulum").status().await?;
    println!(
        "{}: model v{}, {} transitions",
        status.name, status.model_version, status.transitions
    );
    client.close().await
}
