//! End-to-end tests of the foundation: the real `foresightd` binary serving ground-truth
//! random-shooting planning over real Zenoh, the CLI, and every bad-input case.

use std::time::Duration;

use foresight_client::runner::{run_episodes, RunOptions};
use foresight_client::{Client, ClientError};
use foresight_proto::{
    encode, ActRequest, AgentSpec, ConfigPatch, ErrorCode, Transition, TransitionBatch,
    MAX_BATCH_TRANSITIONS, PROTOCOL_VERSION,
};
use foresight_testkit::{foresight_cli, free_port, pendulum_config, Daemon};

fn start(budget: u32) -> (tempfile::TempDir, Daemon) {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start(
        &pendulum_config(budget),
        &dir.path().join("data"),
        free_port(),
    );
    (dir, d)
}

fn rejected_code(e: &ClientError) -> u16 {
    match e {
        ClientError::Rejected { code, .. } => *code,
        other => panic!("expected a rejection, got {other}"),
    }
}

/// After a bad query, the daemon must still answer a good one.
async fn still_serves(client: &Client) {
    let reply = client
        .agent("pendulum")
        .act(99, 0, vec![1.0, 0.0, 0.0])
        .await
        .expect("daemon keeps serving after bad input");
    assert_eq!(reply.action.len(), 1);
    assert!(reply.action[0].abs() <= 2.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_simulator_clients_balance_the_pendulum_at_once() {
    let (_dir, daemon) = start(600);
    let c1 = daemon.client().await;
    let c2 = daemon.client().await;
    let run = |client: Client, seed: u64| async move {
        let mut env = foresight_envs::make("pendulum").unwrap();
        let opts = RunOptions {
            episodes: 1,
            seed,
            ..RunOptions::default()
        };
        run_episodes(
            &client.agent("pendulum"),
            env.as_mut(),
            &opts,
            |_, _| {},
            |_| {},
        )
        .await
        .unwrap()
    };
    let (r1, r2) = tokio::join!(run(c1.clone(), 10), run(c2.clone(), 20));
    for r in r1.iter().chain(&r2) {
        assert_eq!(r.steps, 200);
        // Random actions score about -1200; planning on the ground truth swings up. Random
        // shooting at budget 600 occasionally needs a second swing (≈ -480 seen once in
        // CI; episode ids, and so the planner's seeds, differ per run), so each episode is
        // held to -600 here; the demo test holds the mean to -400.
        assert!(r.episode_return > -600.0, "return {}", r.episode_return);
    }
    // Both clients' transitions were acknowledged and stored.
    let status = c1.agent("pendulum").status().await.unwrap();
    assert_eq!(status.transitions, 400);
    assert_eq!(status.episodes, 2);
    assert!(status.acts >= 400);
    assert!(status.act_p99_us >= status.act_p50_us && status.act_p50_us > 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn undecodable_bytes_are_rejected() {
    let (_dir, daemon) = start(100);
    let client = daemon.client().await;
    let key = client.keys().act("pendulum");
    // The right version header, then bytes that are no ActRequest.
    let mut payload = PROTOCOL_VERSION.to_le_bytes().to_vec();
    payload.extend([0xff, 0xff, 3]);
    let e = client.query_raw(&key, payload).await.unwrap_err();
    assert_eq!(rejected_code(&e), ErrorCode::Decode.as_u16());
    assert!(
        e.to_string().contains("does not decode as ActRequest"),
        "{e}"
    );
    still_serves(&client).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_protocol_version_is_rejected() {
    let (_dir, daemon) = start(100);
    let client = daemon.client().await;
    let mut req = ActRequest::new(1, 0, vec![1.0, 0.0, 0.0]);
    req.version = 9;
    let key = client.keys().act("pendulum");
    let e = client.query_raw(&key, encode(&req)).await.unwrap_err();
    assert_eq!(rejected_code(&e), ErrorCode::VersionMismatch.as_u16());
    assert!(e.to_string().contains("version 9"), "{e}");
    still_serves(&client).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn observation_of_wrong_length_is_rejected() {
    let (_dir, daemon) = start(100);
    let client = daemon.client().await;
    let e = client
        .agent("pendulum")
        .act(1, 0, vec![1.0, 0.0])
        .await
        .unwrap_err();
    assert_eq!(rejected_code(&e), ErrorCode::WrongLength.as_u16());
    assert!(e.to_string().contains("length 2, expected 3"), "{e}");
    still_serves(&client).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nan_and_inf_are_rejected() {
    let (_dir, daemon) = start(100);
    let client = daemon.client().await;
    let agent = client.agent("pendulum");
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let e = agent.act(1, 0, vec![1.0, bad, 0.0]).await.unwrap_err();
        assert_eq!(rejected_code(&e), ErrorCode::NonFinite.as_u16());
        assert!(e.to_string().contains("observation[1]"), "{e}");
    }
    let mut t = transition(0);
    t.reward = f32::NAN;
    let e = agent.ingest(&[t]).await.unwrap_err();
    assert_eq!(rejected_code(&e), ErrorCode::NonFinite.as_u16());
    assert_eq!(
        agent.status().await.unwrap().transitions,
        0,
        "nothing stored"
    );
    still_serves(&client).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_agent_is_rejected() {
    let (_dir, daemon) = start(100);
    let client = daemon.client().await;
    let e = client
        .agent("nobody")
        .act(1, 0, vec![1.0, 0.0, 0.0])
        .await
        .unwrap_err();
    assert_eq!(rejected_code(&e), ErrorCode::UnknownAgent.as_u16());
    assert!(e.to_string().contains("nobody"), "{e}");
    let e = client.agent("nobody").status().await.unwrap_err();
    assert_eq!(rejected_code(&e), ErrorCode::UnknownAgent.as_u16());
    still_serves(&client).await;
}

fn transition(step: u32) -> Transition {
    Transition {
        episode: 5,
        step,
        observation: vec![1.0, 0.0, 0.0],
        action: vec![0.0],
        reward: -1.0,
        next_observation: vec![1.0, 0.0, 0.0],
        terminated: false,
        truncated: false,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_batch_is_rejected_and_nothing_is_stored() {
    let (_dir, daemon) = start(100);
    let client = daemon.client().await;
    let agent = client.agent("pendulum");
    let big: Vec<_> = (0..MAX_BATCH_TRANSITIONS as u32 + 1)
        .map(transition)
        .collect();
    let key = client.keys().ingest("pendulum");
    let e = client
        .query_raw(&key, encode(&TransitionBatch::new(big)))
        .await
        .unwrap_err();
    assert_eq!(rejected_code(&e), ErrorCode::TooLarge.as_u16());
    assert!(e.to_string().contains("limit"), "{e}");
    assert_eq!(agent.status().await.unwrap().transitions, 0);
    // A batch at the limit is fine, and a retry of it is de-duplicated.
    let ok: Vec<_> = (0..10).map(transition).collect();
    let ack = agent.ingest(&ok).await.unwrap();
    assert_eq!(
        (ack.accepted, ack.duplicates, ack.stored_total),
        (10, 0, 10)
    );
    let ack = agent.ingest(&ok).await.unwrap();
    assert_eq!(
        (ack.accepted, ack.duplicates, ack.stored_total),
        (0, 10, 10)
    );
    still_serves(&client).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn agents_are_created_at_run_time_and_config_changes_persist() {
    let (dir, mut daemon) = start(100);
    let client = daemon.client().await;
    let mut spec = AgentSpec::for_env("second", "pendulum");
    spec.planner.budget = 50;
    let created = client.create_agent(&spec).await.unwrap();
    assert_eq!((created.obs_dim, created.act_dim), (3, 1));
    assert_eq!(created.action_high, vec![2.0]);
    let e = client.create_agent(&spec).await.unwrap_err();
    assert_eq!(rejected_code(&e), ErrorCode::AgentExists.as_u16());
    let mut bad = AgentSpec::for_env("third", "pendulum");
    bad.planner.horizon = 0;
    let e = client.create_agent(&bad).await.unwrap_err();
    assert_eq!(rejected_code(&e), ErrorCode::InvalidSpec.as_u16());
    let e = client
        .query_raw(&client.keys().admin_agents(), vec![7])
        .await
        .unwrap_err();
    assert_eq!(rejected_code(&e), ErrorCode::Decode.as_u16());
    // The new agent answers at once.
    let reply = client
        .agent("second")
        .act(1, 0, vec![-1.0, 0.0, 0.0])
        .await
        .unwrap();
    assert!(reply.iterations >= 1);
    assert_eq!(reply.action.len(), 1);
    // A config patch is validated, applied and persisted.
    let bad_patch = ConfigPatch {
        budget: Some(0),
        ..ConfigPatch::default()
    };
    let e = client
        .agent("second")
        .configure(&bad_patch)
        .await
        .unwrap_err();
    assert_eq!(rejected_code(&e), ErrorCode::InvalidConfig.as_u16());
    let patch = ConfigPatch {
        budget: Some(77),
        ..ConfigPatch::default()
    };
    assert_eq!(
        client
            .agent("second")
            .configure(&patch)
            .await
            .unwrap()
            .planner
            .budget,
        77
    );
    client
        .agent("second")
        .ingest(&[transition(0), transition(1)])
        .await
        .unwrap();
    drop(client);
    // SIGTERM is a clean shutdown.
    let status = daemon
        .terminate(Duration::from_secs(15))
        .expect("exit status");
    assert!(status.success(), "foresightd exited with {status}");
    // Restart on the same data directory: both agents, the patch and the data are back.
    let daemon = Daemon::start(&pendulum_config(100), &dir.path().join("data"), free_port());
    let client = daemon.client().await;
    let mut names = client.list_agents().await.unwrap();
    names.sort();
    assert_eq!(names, vec!["pendulum", "second"]);
    assert_eq!(
        client.agent("second").spec().await.unwrap().planner.budget,
        77
    );
    assert_eq!(
        client.agent("second").status().await.unwrap().transitions,
        2
    );
}

#[test]
fn cli_reports_a_missing_daemon_with_endpoint_and_timeout() {
    let port = free_port();
    let out = std::process::Command::new(foresight_cli())
        .args([
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "--timeout-ms",
            "300",
        ])
        .args(["status"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(&format!("tcp/127.0.0.1:{port}")), "{err}");
    assert!(err.contains("300ms"), "{err}");
    assert!(err.contains("no daemon answered"), "{err}");
}

#[test]
fn cli_output_into_a_closed_pipe_ends_quietly() {
    // `foresight envs | head -c 10`: the reader leaves early; the CLI must not panic.
    let mut child = std::process::Command::new(foresight_cli())
        .arg("envs")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take()); // close the read end before the CLI writes
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.is_empty(), "unexpected stderr: {err}");
}

#[test]
fn cli_act_and_status_against_a_daemon() {
    let (_dir, daemon) = start(200);
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async { drop(daemon.client().await) });
    let cli = |args: &[&str]| {
        std::process::Command::new(foresight_cli())
            .args(["--connect", &daemon.endpoint, "--json"])
            .args(args)
            .output()
            .unwrap()
    };
    let out = cli(&["act", "--agent", "pendulum", "--obs", "-1,0,0"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["action"].as_array().unwrap().len(), 1);
    assert_eq!(v["controller"], "planner");
    let out = cli(&["status"]);
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["name"], "pendulum");
    assert_eq!(v["acts"], 1);
    let out = cli(&["act", "--agent", "pendulum", "--obs", "1,2"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("wrong_length (3)"));
}

#[test]
fn demo_runs_on_an_embedded_daemon_and_balances_the_pendulum() {
    let out = std::process::Command::new(foresight_cli())
        .args(["demo", "--episodes", "3", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 4, "3 episodes and a summary");
    let mean = lines[3]["mean_return"].as_f64().unwrap();
    assert!(mean > -400.0, "demo mean return {mean}");
}
