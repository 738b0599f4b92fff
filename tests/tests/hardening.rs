//! The daemon as an attacker on the same network sees it: specs and patches that would
//! exhaust memory or compute, floods of agent creations, keys that name nothing. Every case
//! gets a clear error reply with a stable code, and the daemon then still answers a valid
//! act at its normal latency.

use std::time::{Duration, Instant};

use foresight_proto::{
    decode, encode, ActRequest, AgentList, AgentSpec, ConfigPatch, DeleteAgent, EnsembleSpec,
    ErrorCode, ErrorReply, EventKind, IngestAck, ModelSpec, PROTOCOL_VERSION,
};
use foresight_testkit::{free_port, pendulum_config, transition, Daemon, Peer};

const PATIENCE: Duration = Duration::from_secs(10);

fn start(config: &str) -> (tempfile::TempDir, Daemon, Peer) {
    let dir = tempfile::tempdir().unwrap();
    let d = Daemon::start(config, &dir.path().join("data"), free_port());
    let peer = Peer::connect(&d.endpoint);
    (dir, d, peer)
}

/// The error reply a query must get (never silence, never success).
fn refused(peer: &Peer, key: &str, payload: Vec<u8>) -> ErrorReply {
    match peer.raw(key, payload, PATIENCE) {
        Some(Err(e)) => e,
        Some(Ok(_)) => panic!("{key}: accepted, expected an error reply"),
        None => panic!("{key}: no reply within {PATIENCE:?}, expected an error reply"),
    }
}

/// A valid act on the config's pendulum agent, answered well within normal latency.
fn still_serves(peer: &Peer) {
    let req = ActRequest::new(1, 0, vec![1.0, 0.0, 0.0]);
    let started = Instant::now();
    let reply = peer
        .raw(&peer.keys.act("pendulum"), encode(&req), PATIENCE)
        .expect("the daemon answers")
        .expect("a valid act is served");
    let took = started.elapsed();
    let reply: foresight_proto::ActReply = decode(&reply).unwrap();
    assert_eq!(reply.action.len(), 1);
    // Random shooting at budget 100 plans in milliseconds: seconds would mean a
    // compute thread is still held by an attack.
    assert!(took < Duration::from_secs(5), "act took {took:?}");
}

fn create(peer: &Peer, spec: &AgentSpec) -> Result<AgentSpec, ErrorReply> {
    peer.query(&peer.keys.admin_agents(), encode(spec), PATIENCE)
        .expect("admin answers")
}

#[test]
fn specs_that_would_exhaust_the_daemon_are_refused_with_the_field_and_the_limit() {
    let (_dir, _d, peer) = start(&pendulum_config(100));
    still_serves(&peer);
    let base = || AgentSpec::for_env("huge", "pendulum");
    let mut cases: Vec<(&str, AgentSpec)> = Vec::new();
    let mut s = base();
    s.planner.population = u32::MAX;
    cases.push(("population 2^32-1", s));
    let mut s = base();
    s.planner.elites = 1 << 31;
    cases.push(("elites 2^31", s));
    let mut s = base();
    s.planner.iterations = u32::MAX;
    cases.push(("iterations 2^32-1", s));
    let mut s = base();
    s.planner.budget = 100_000;
    s.planner.horizon = 1000;
    s.planner.ground_truth_particles = 1024;
    cases.push(("budget 1e5, horizon 1e3, 1024 particles", s));
    let mut s = base();
    s.model = ModelSpec::Ensemble(EnsembleSpec {
        members: 64,
        hidden_layers: 16,
        hidden_width: 4096,
        ..EnsembleSpec::default()
    });
    cases.push(("64 members x 16 layers x 4096", s));
    for (what, spec) in cases {
        let started = Instant::now();
        let e = create(&peer, &spec).expect_err(what);
        let code = e.error_code();
        assert!(
            matches!(code, Some(ErrorCode::OverLimit | ErrorCode::InvalidSpec)),
            "{what}: code {code:?}: {}",
            e.message
        );
        if code == Some(ErrorCode::OverLimit) {
            assert!(e.message.contains("limits."), "{what}: {}", e.message);
        }
        assert!(
            started.elapsed() < Duration::from_secs(2),
            "{what}: refusing took {:?}",
            started.elapsed()
        );
        still_serves(&peer);
    }
    let list: AgentList = peer
        .query(&peer.keys.admin_agents(), Vec::new(), PATIENCE)
        .unwrap()
        .unwrap();
    assert_eq!(list.agents, vec!["pendulum".to_string()]);
}

#[test]
fn a_patch_over_the_limits_is_refused_and_the_spec_is_unchanged() {
    let (_dir, _d, peer) = start(&pendulum_config(100));
    let patch = ConfigPatch {
        budget: Some(100_000),
        horizon: Some(1000),
        ..ConfigPatch::default()
    };
    let e = refused(&peer, &peer.keys.config("pendulum"), encode(&patch));
    assert_eq!(e.error_code(), Some(ErrorCode::OverLimit), "{}", e.message);
    let spec: AgentSpec = peer
        .query(&peer.keys.config("pendulum"), Vec::new(), PATIENCE)
        .unwrap()
        .unwrap();
    assert_eq!((spec.planner.budget, spec.planner.horizon), (100, 30));
    still_serves(&peer);
}

#[test]
fn agent_creations_stop_at_max_agents_and_deleting_frees_a_place_for_good() {
    let config = format!("[limits]\nmax_agents = 3\n{}", pendulum_config(100));
    let (dir, mut d, peer) = start(&config);
    for name in ["a1", "a2"] {
        create(&peer, &AgentSpec::for_env(name, "pendulum")).expect("within max_agents");
    }
    let e = create(&peer, &AgentSpec::for_env("a3", "pendulum")).unwrap_err();
    assert_eq!(e.error_code(), Some(ErrorCode::OverLimit), "{}", e.message);
    assert!(e.message.contains("max_agents"), "{}", e.message);

    let delete = |name: &str, remove_data: bool| {
        peer.query::<AgentList>(
            &peer.keys.admin_delete(),
            encode(&DeleteAgent {
                version: PROTOCOL_VERSION,
                name: name.into(),
                remove_data,
            }),
            PATIENCE,
        )
        .expect("admin/delete answers")
    };
    let left = delete("a1", true).expect("deleted");
    assert_eq!(left.agents, vec!["a2".to_string(), "pendulum".to_string()]);
    let e = delete("a1", true).unwrap_err();
    assert_eq!(e.error_code(), Some(ErrorCode::UnknownAgent));
    let e = refused(
        &peer,
        &peer.keys.act("a1"),
        encode(&ActRequest::new(1, 0, vec![1.0, 0.0, 0.0])),
    );
    assert_eq!(e.error_code(), Some(ErrorCode::UnknownAgent));
    create(&peer, &AgentSpec::for_env("a3", "pendulum")).expect("a place was freed");
    // The config file's own agent, deleted with its data kept aside.
    delete("pendulum", false).expect("deleted");
    let data = dir.path().join("data").join("agents");
    assert!(!data.join("a1").exists(), "a1's data was removed");
    assert!(
        std::fs::read_dir(data.join(".deleted")).unwrap().any(|e| e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .starts_with("pendulum-")),
        "pendulum's data is kept aside"
    );

    // Deletions persist: at restart neither comes back, not even the config's agent.
    peer.close();
    d.terminate(Duration::from_secs(10));
    d.spawn();
    let peer = Peer::connect(&d.endpoint);
    let list: AgentList = peer
        .query(&peer.keys.admin_agents(), Vec::new(), PATIENCE)
        .unwrap()
        .unwrap();
    assert_eq!(list.agents, vec!["a2".to_string(), "a3".to_string()]);
}

#[test]
fn every_key_under_the_prefix_answers() {
    let (_dir, _d, peer) = start(&pendulum_config(100));
    let act = encode(&ActRequest::new(1, 0, vec![1.0, 0.0, 0.0]));
    let mut truncated = PROTOCOL_VERSION.to_le_bytes().to_vec();
    truncated.push(0xff);
    for (key, payload, want) in [
        ("foresight/agents/a/b/act", act.clone(), ErrorCode::Decode),
        ("foresight/agents/../x/act", act.clone(), ErrorCode::Decode),
        (
            "foresight/agents/../act",
            act.clone(),
            ErrorCode::UnknownAgent,
        ),
        (
            "foresight/agents/pendulum/bogus",
            Vec::new(),
            ErrorCode::Decode,
        ),
        (
            "foresight/agents/pendulum/events",
            Vec::new(),
            ErrorCode::Decode,
        ),
        (
            "foresight/agents/pendulum/transitions",
            Vec::new(),
            ErrorCode::Decode,
        ),
        ("foresight/nothing/here", Vec::new(), ErrorCode::Decode),
        ("foresight/admin/other", Vec::new(), ErrorCode::Decode),
        (
            "foresight/agents/pendulum/status",
            vec![0u8; 1 << 20],
            ErrorCode::Decode,
        ),
        ("foresight/admin/delete", truncated, ErrorCode::Decode),
    ] {
        let started = Instant::now();
        let e = refused(&peer, key, payload);
        assert_eq!(e.error_code(), Some(want), "{key}: {}", e.message);
        assert!(started.elapsed() < Duration::from_secs(2), "{key}");
    }
    // An empty status query is still a status.
    assert_eq!(peer.status("pendulum").name, "pendulum");
    still_serves(&peer);
}

#[test]
fn a_persisted_spec_over_the_limits_is_refused_at_start_and_the_others_are_served() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    // What an older daemon without limits would have persisted.
    let mut huge = AgentSpec::for_env("huge", "pendulum");
    huge.planner.population = u32::MAX;
    let agent_dir = data.join("agents").join("huge");
    std::fs::create_dir_all(&agent_dir).unwrap();
    std::fs::write(
        agent_dir.join("spec.json"),
        serde_json::to_vec_pretty(&huge).unwrap(),
    )
    .unwrap();
    let d = Daemon::start(&pendulum_config(100), &data, free_port());
    let peer = Peer::connect(&d.endpoint);
    let events = peer.events("huge");
    still_serves(&peer);
    let e = refused(
        &peer,
        &peer.keys.act("huge"),
        encode(&ActRequest::new(1, 0, vec![1.0, 0.0, 0.0])),
    );
    assert_eq!(e.error_code(), Some(ErrorCode::UnknownAgent));
    let ev = events
        .wait_for(Duration::from_secs(15), |e| {
            e.kind == EventKind::AgentRefused
        })
        .expect("an agent_refused event");
    assert!(ev.message.contains("limits."), "{}", ev.message);
    // Its data is left in place for the operator.
    assert!(agent_dir.join("spec.json").exists());
}

fn act_on(peer: &Peer, agent: &str, episode: u64, step: u32) {
    let req = ActRequest::new(episode, step, vec![1.0, 0.0, 0.0]);
    peer.raw(&peer.keys.act(agent), encode(&req), PATIENCE)
        .expect("the daemon answers")
        .expect("the act is served");
}

fn ingest(peer: &Peer, agent: &str, ts: Vec<foresight_proto::Transition>) -> IngestAck {
    peer.query(
        &peer.keys.ingest(agent),
        foresight_testkit::batch(ts),
        PATIENCE,
    )
    .expect("the daemon answers")
    .expect("the ingest is acknowledged")
}

#[test]
fn invented_episode_ids_are_capped_and_ended_episodes_are_freed_at_once() {
    let config = format!(
        "{}\n[limits]\nmax_live_episodes = 8\n",
        pendulum_config(100)
    );
    let (_dir, _d, peer) = start(&config);
    // One client inventing a new episode id per act: planner memory stays capped.
    for ep in 0..40u64 {
        act_on(&peer, "pendulum", 1000 + ep, 0);
    }
    let s = peer.status("pendulum");
    assert_eq!(s.live_episodes, 8, "{s:?}");
    assert_eq!(s.episodes_evicted, 32, "{s:?}");
    // Terminal and truncated transitions end their episodes: memory is freed at once,
    // and status no longer counts them as live.
    let mut end = transition(1039, 0);
    end.terminated = true;
    let mut cut = transition(1038, 0);
    cut.truncated = true;
    ingest(
        &peer,
        "pendulum",
        vec![end.clone(), cut, transition(1037, 0)],
    );
    let s = peer.status("pendulum");
    assert_eq!((s.live_episodes, s.episodes_finished), (6, 2), "{s:?}");
    // A resent terminal transition is a duplicate, not a second end.
    let again = ingest(&peer, "pendulum", vec![end]);
    assert_eq!((again.accepted, again.duplicates), (0, 1));
    assert_eq!(peer.status("pendulum").episodes_finished, 2);
    still_serves(&peer);
}

#[test]
fn retention_drops_the_oldest_arrivals_and_never_what_it_just_acknowledged() {
    let config = r#"
[[agents]]
name = "pendulum"
env = "pendulum"
planner = { kind = "random_shooting", budget = 100, horizon = 30 }
training = { max_transitions = 20 }
"#;
    let (_dir, _d, peer) = start(config);
    // Episode ids arrive in decreasing order: the newest data has the lowest id.
    for ep in [30u64, 20, 10] {
        let ack = ingest(
            &peer,
            "pendulum",
            (0..10).map(|k| transition(ep, k)).collect(),
        );
        assert_eq!(ack.accepted, 10, "episode {ep}");
    }
    // What was just acknowledged is held, and its resend is a duplicate.
    let again = ingest(
        &peer,
        "pendulum",
        (0..10).map(|k| transition(10, k)).collect(),
    );
    assert_eq!((again.accepted, again.duplicates), (0, 10));
    // So is a resend of what retention dropped (episode 30 arrived first).
    let old = ingest(
        &peer,
        "pendulum",
        (0..10).map(|k| transition(30, k)).collect(),
    );
    assert_eq!((old.accepted, old.duplicates), (0, 10));
    let s = peer.status("pendulum");
    assert!(s.transitions <= 20, "{s:?}");
    still_serves(&peer);
}

#[test]
fn a_heavy_agents_steps_do_not_hold_a_light_agents_acts() {
    let (_dir, _d, peer) = start(&pendulum_config(100));
    // At the edge of the default max_step_flops (2e11): seconds per step here, far
    // over limits.heavy_step_flops, so its steps plan on the low-priority pool.
    let mut heavy = AgentSpec::for_env("heavy", "pendulum");
    heavy.planner.kind = foresight_proto::PlannerKind::Icem;
    heavy.planner.budget = 6000;
    heavy.planner.horizon = 30;
    heavy.model = ModelSpec::Ensemble(EnsembleSpec {
        members: 5,
        hidden_layers: 3,
        hidden_width: 200,
        particles: 5,
        ..EnsembleSpec::default()
    });
    create(&peer, &heavy).expect("the heavy agent fits the limits");
    let key = peer.keys.act("heavy");
    let steps: Vec<_> = (0..2u64)
        .map(|ep| {
            let (endpoint, key) = (_d.endpoint.clone(), key.clone());
            std::thread::spawn(move || {
                let p = Peer::connect(&endpoint);
                let req = ActRequest::new(ep, 0, vec![1.0, 0.0, 0.0]);
                let r = p.raw(&key, encode(&req), Duration::from_secs(120));
                let r: foresight_proto::ActReply = decode(&r.unwrap().unwrap()).unwrap();
                (r.planning_us, Instant::now())
            })
        })
        .collect();
    std::thread::sleep(Duration::from_millis(300));
    let mut slowest = Duration::ZERO;
    for step in 0..5 {
        let started = Instant::now();
        act_on(&peer, "pendulum", 7, step);
        slowest = slowest.max(started.elapsed());
    }
    let light_done = Instant::now();
    let heavy: Vec<(u64, Instant)> = steps.into_iter().map(|t| t.join().unwrap()).collect();
    let first = heavy.iter().map(|h| h.0).min().unwrap();
    // The light acts ran while a heavy step was planning, and were not queued behind it.
    assert!(
        heavy.iter().any(|&(_, done)| done > light_done),
        "the heavy steps ({first} µs) ended before the light acts: no overlap to test"
    );
    assert!(
        slowest < Duration::from_micros(first / 4).max(Duration::from_millis(500)),
        "a light act took {slowest:?} while heavy steps of {first} µs planned"
    );
}
