//! The client rides through a daemon restart: the real `foresightd` binary is SIGKILLed
//! mid-episode and started again on the same port and data directory; the episode goes on,
//! and the daemon's replay log holds exactly the episode's steps, none twice, none lost.
//! The same holds where a second daemon answers `unknown_agent` while the agent's own one
//! is away.
//!
//! Needs the daemon binary: `cargo build --release -p foresight-server --bin foresightd`.
//! It is found through `$FORESIGHTD`, else next to this test's profile directory
//! (`target/release/foresightd` for `cargo test --release`).

use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use foresight_client::{Client, ClientConfig, EpisodeOptions};
use foresight_proto::{ErrorCode, Transition};
use foresight_testkit::{connect_client, Daemon};

/// Reads every record of the replay log as written (duplicates included), from the
/// documented format: `u32` length, `u32` CRC, then a transition in the wire encoding.
fn read_log(path: &Path) -> Vec<Transition> {
    fn take<'a>(b: &mut &'a [u8], n: usize) -> &'a [u8] {
        let (h, t) = b.split_at(n);
        *b = t;
        h
    }
    fn u32_(b: &mut &[u8]) -> u32 {
        u32::from_le_bytes(take(b, 4).try_into().unwrap())
    }
    fn u64_(b: &mut &[u8]) -> u64 {
        u64::from_le_bytes(take(b, 8).try_into().unwrap())
    }
    fn f32_(b: &mut &[u8]) -> f32 {
        f32::from_le_bytes(take(b, 4).try_into().unwrap())
    }
    fn vec_(b: &mut &[u8]) -> Vec<f32> {
        let n = u64_(b) as usize;
        (0..n).map(|_| f32_(b)).collect()
    }
    let bytes = std::fs::read(path).expect("read the replay log");
    let mut rest = bytes.as_slice();
    let mut out = Vec::new();
    while !rest.is_empty() {
        let len = u32_(&mut rest) as usize;
        let _crc = u32_(&mut rest);
        let mut rec = take(&mut rest, len);
        let t = Transition {
            episode: u64_(&mut rec),
            step: u32_(&mut rec),
            observation: vec_(&mut rec),
            action: vec_(&mut rec),
            reward: f32_(&mut rec),
            next_observation: vec_(&mut rec),
            terminated: take(&mut rec, 1)[0] == 1,
            truncated: take(&mut rec, 1)[0] == 1,
        };
        assert!(rec.is_empty(), "record has trailing bytes");
        out.push(t);
    }
    out
}

/// A client of `connect` whose queries retry for 30 s once a daemon has answered.
async fn riding_client(connect: Vec<String>) -> Client {
    connect_client(&ClientConfig {
        connect,
        timeout: Duration::from_secs(2),
        recovery: Duration::from_secs(30),
        ..ClientConfig::default()
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn episode_survives_daemon_restart_without_duplicates_or_losses() {
    let (daemon, dir) = Daemon::start_in_temp_dir(
        "restart",
        "[[agents]]\nname = \"pend\"\nenv = \"pendulum\"\n\
         planner = { kind = \"random_shooting\", budget = 64, horizon = 10 }\n",
    );
    let endpoint = daemon.endpoint.clone();
    let daemon = Arc::new(Mutex::new(daemon));

    let client = riding_client(vec![endpoint.clone()]).await;
    let agent = client.agent("pend");
    let episodes = agent.episodes(EpisodeOptions {
        batch: 16,
        linger: Duration::from_millis(30),
        episode_base: Some(7_000),
        ..EpisodeOptions::default()
    });

    let mut env = foresight_envs::make("pendulum").unwrap();
    let steps = 200u32;
    // (episode index, step) at which the daemon is SIGKILLed; it comes back 1 s later.
    let kills = [(0u32, 60u32), (1, 140)];
    let mut recorded: Vec<Transition> = Vec::new();
    let mut restarts = Vec::new();
    let mut next = vec![0.0f32; env.obs_dim()];
    for index in 0..2u32 {
        let mut ep = episodes.begin();
        let mut obs = env.reset(index as u64);
        for step in 0..steps {
            if kills.contains(&(index, step)) {
                daemon.lock().unwrap().kill();
                let d = daemon.clone();
                restarts.push(std::thread::spawn(move || {
                    std::thread::sleep(Duration::from_millis(1000));
                    d.lock().unwrap().spawn();
                }));
            }
            assert_eq!(ep.step(), step);
            let reply = ep.act(&obs).await.unwrap_or_else(|e| {
                panic!("act at episode {index} step {step} failed: {e}");
            });
            assert_eq!((reply.episode, reply.step), (ep.id(), step));
            let info = env.step_into(&reply.action, &mut next);
            let truncated = step + 1 == steps;
            ep.record(&obs, &reply.action, info.reward, &next, false, truncated)
                .await
                .unwrap();
            recorded.push(Transition {
                episode: ep.id(),
                step,
                observation: obs.clone(),
                action: reply.action.clone(),
                reward: info.reward,
                next_observation: next.clone(),
                terminated: false,
                truncated,
            });
            obs.copy_from_slice(&next);
        }
        ep.end().await.unwrap();
    }
    let stats = episodes
        .finish()
        .await
        .expect("every transition acknowledged");
    for r in restarts {
        r.join().unwrap();
    }
    assert_eq!(stats.recorded, 400);
    assert_eq!(stats.acknowledged, 400);
    assert_eq!(stats.accepted + stats.duplicates, 400);
    let status = agent.status().await.unwrap();
    assert_eq!((status.transitions, status.episodes), (400, 2));
    client.close().await.unwrap();
    daemon.lock().unwrap().terminate(Duration::from_secs(10));

    // The log as written: every (episode, step) exactly once, equal to what was recorded.
    let mut log = read_log(&dir.join("data/agents/pend/replay.log"));
    assert_eq!(
        log.len(),
        recorded.len(),
        "the log has {} records for {} recorded transitions",
        log.len(),
        recorded.len()
    );
    log.sort_by_key(|t| (t.episode, t.step));
    assert_eq!(log, recorded);
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_rides_through_its_daemon_leaving_while_another_daemon_answers() {
    let agent_cfg = |name: &str| {
        format!(
            "[[agents]]\nname = \"{name}\"\nenv = \"pendulum\"\n\
             planner = {{ kind = \"random_shooting\", budget = 32, horizon = 8 }}\n"
        )
    };
    let (home, dir) = Daemon::start_in_temp_dir("away-home", &agent_cfg("pend"));
    let (other, other_dir) = Daemon::start_in_temp_dir("away-other", &agent_cfg("else"));
    let client = riding_client(vec![home.endpoint.clone(), other.endpoint.clone()]).await;
    let home = Arc::new(Mutex::new(home));
    let agent = client.agent("pend");
    let mut env = foresight_envs::make("pendulum").unwrap();
    let mut obs = env.reset(3);
    let mut next = vec![0.0f32; env.obs_dim()];
    let (episode, steps, leave_at) = (5u64, 90u32, 30u32);
    let mut comeback = None;
    for step in 0..steps {
        if step == leave_at {
            home.lock().unwrap().kill();
            // While it is away only the other daemon answers: without recovery, a clear
            // error naming the agent's absent daemon.
            let e = client
                .with_recovery(Duration::ZERO)
                .with_timeout(Duration::from_millis(300))
                .agent("pend")
                .act(episode + 1, 0, obs.clone())
                .await
                .expect_err("nobody serves pend now");
            assert_eq!(e.code(), Some(ErrorCode::UnknownAgent), "{e}");
            assert!(e.to_string().contains("away"), "{e}");
            let h = home.clone();
            comeback = Some(std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(1500));
                h.lock().unwrap().spawn();
            }));
        }
        // With recovery, the query in flight waits for the daemon to come back.
        let reply = agent
            .act(episode, step, obs.clone())
            .await
            .unwrap_or_else(|e| panic!("act at step {step}: {e}"));
        let info = env.step_into(&reply.action, &mut next);
        let t = Transition {
            episode,
            step,
            observation: obs.clone(),
            action: reply.action,
            reward: info.reward,
            next_observation: next.clone(),
            terminated: false,
            truncated: step + 1 == steps,
        };
        let ack = agent
            .ingest(std::slice::from_ref(&t))
            .await
            .expect("ingest");
        assert_eq!(ack.accepted, 1, "step {step} stored once");
        obs.copy_from_slice(&next);
    }
    comeback.expect("the daemon left").join().unwrap();
    assert_eq!(agent.status().await.unwrap().transitions, u64::from(steps));
    client.close().await.unwrap();
    home.lock().unwrap().terminate(Duration::from_secs(10));
    let mut log = read_log(&dir.join("data/agents/pend/replay.log"));
    log.sort_by_key(|t| t.step);
    let logged: Vec<u32> = log.iter().map(|t| t.step).collect();
    assert_eq!(logged, (0..steps).collect::<Vec<_>>(), "every step once");
    drop(other);
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&other_dir);
}
