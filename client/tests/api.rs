//! The client library against the real `foresightd`: act with options, acknowledged and
//! de-duplicated ingest, status, spec and configuration, agent creation, typed errors.

use std::time::{Duration, Instant};

use foresight_client::{ActOptions, Client, ClientConfig, ClientError, EpisodeOptions};
use foresight_proto::{ActMode, AgentSpec, ConfigPatch, ErrorCode, Goal, PlannerKind, Transition};
use foresight_testkit::{connect_client, free_port, Daemon};

const CONFIG: &str = "[[agents]]\nname = \"pend\"\nenv = \"pendulum\"\n\
    planner = { kind = \"random_shooting\", budget = 64, horizon = 10 }\n";

fn transition(episode: u64, step: u32) -> Transition {
    Transition {
        episode,
        step,
        observation: vec![1.0, 0.0, 0.0],
        action: vec![0.5],
        reward: -0.25,
        next_observation: vec![0.99, 0.01, 0.2],
        terminated: false,
        truncated: false,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn library_against_the_real_daemon() {
    let (mut daemon, dir) = Daemon::start_in_temp_dir("api", CONFIG);
    let client = connect_client(&ClientConfig {
        connect: vec![daemon.endpoint.clone()],
        timeout: Duration::from_secs(5),
        ..ClientConfig::default()
    })
    .await;
    let agent = client.agent("pend");

    // act, plain and with options.
    let r = agent.act(5, 0, vec![1.0, 0.0, 0.0]).await.unwrap();
    assert_eq!((r.episode, r.step, r.action.len()), (5, 0, 1));
    let opts = ActOptions {
        goal: Some(Goal {
            task: 0,
            values: vec![0.0],
        }),
        mode: ActMode::Plan,
        deadline: Some(Duration::from_millis(50)),
    };
    let r = agent
        .act_opts(5, 1, vec![0.0, 1.0, 0.0], &opts)
        .await
        .unwrap();
    assert!(r.action[0].abs() <= 2.0);

    // ingest: acknowledged, split, de-duplicated.
    let batch: Vec<Transition> = (0..50).map(|s| transition(9, s)).collect();
    let ack = agent.ingest(&batch).await.unwrap();
    assert_eq!(
        (ack.accepted, ack.duplicates, ack.stored_total),
        (50, 0, 50)
    );
    let ack = agent.ingest(&batch[40..]).await.unwrap();
    assert_eq!((ack.accepted, ack.duplicates), (0, 10));

    // The episode helper numbers episodes and steps and streams in the background.
    let set = agent.episodes(EpisodeOptions {
        batch: 7,
        queue: 4,
        episode_base: Some(100),
        ..EpisodeOptions::default()
    });
    for _ in 0..2 {
        let mut ep = set.begin();
        for _ in 0..20 {
            let reply = ep.act(&[1.0, 0.0, 0.0]).await.unwrap();
            assert_eq!((reply.episode, reply.step), (ep.id(), ep.step()));
            ep.record(
                &[1.0, 0.0, 0.0],
                &reply.action,
                -1.0,
                &[1.0, 0.0, 0.0],
                false,
                false,
            )
            .await
            .unwrap();
        }
        ep.end().await.unwrap();
    }
    assert_eq!(set.next_id(), 102);
    let stats = set.finish().await.unwrap();
    assert_eq!(
        (stats.recorded, stats.acknowledged, stats.accepted),
        (40, 40, 40)
    );
    assert!(stats.batches >= 6);

    // status, spec, configure.
    let st = agent.status().await.unwrap();
    assert_eq!((st.transitions, st.episodes), (90, 3));
    assert!(st.acts >= 42);
    let spec = agent.spec().await.unwrap();
    assert_eq!((spec.obs_dim, spec.act_dim), (3, 1));
    let patched = agent
        .configure(&ConfigPatch {
            budget: Some(32),
            ..ConfigPatch::default()
        })
        .await
        .unwrap();
    assert_eq!(patched.planner.budget, 32);

    // create an agent; a second creation is rejected with agent_exists.
    let mut spec = AgentSpec::for_env("pend2", "pendulum");
    spec.planner.kind = PlannerKind::Cem;
    spec.planner.budget = 50;
    let created = client.create_agent(&spec).await.unwrap();
    assert_eq!(created.action_high, vec![2.0]);
    assert!(client
        .list_agents()
        .await
        .unwrap()
        .contains(&"pend2".to_string()));
    let e = client.create_agent(&spec).await.unwrap_err();
    assert_eq!(e.code(), Some(ErrorCode::AgentExists));

    // typed rejections: wrong length, unknown agent.
    let e = agent.act(5, 2, vec![1.0, 0.0]).await.unwrap_err();
    match &e {
        ClientError::Rejected {
            code,
            name,
            message,
        } => {
            assert_eq!((*code, *name), (3, "wrong_length"));
            assert!(
                message.contains("observation has length 2, expected 3"),
                "{message}"
            );
        }
        other => panic!("expected a rejection, got {other}"),
    }
    assert!(!e.is_transient());
    let e = client.agent("nobody").status().await.unwrap_err();
    assert_eq!(e.code(), Some(ErrorCode::UnknownAgent));

    client.close().await.unwrap();
    daemon.terminate(Duration::from_secs(10));
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_daemon_is_reported_with_endpoint_and_timeout() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let client = Client::connect(&ClientConfig {
        connect: vec![endpoint.clone()],
        timeout: Duration::from_millis(300),
        ..ClientConfig::default()
    })
    .await
    .unwrap();
    let started = Instant::now();
    let e = client
        .agent("pend")
        .act(0, 0, vec![0.0; 3])
        .await
        .unwrap_err();
    // Never answered: one timeout of patience, not the recovery window.
    assert!(started.elapsed() < Duration::from_secs(5));
    match &e {
        ClientError::NoReply {
            key,
            endpoints,
            timeout,
        } => {
            assert_eq!(key, "foresight/agents/pend/act");
            assert_eq!(endpoints, &endpoint);
            assert!(*timeout >= Duration::from_millis(300));
        }
        other => panic!("expected NoReply, got {other}"),
    }
    assert!(e.to_string().contains(&endpoint));
    assert!(e.is_transient());
    client.close().await.unwrap();
}
