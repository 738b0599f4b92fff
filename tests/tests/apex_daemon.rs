//! APEX through the real `foresightd` over Zenoh.
//!
//! - **Crash safety.** An `apex` pendulum agent (ground-truth model) is driven in `auto`
//!   mode: planner episodes (every answer a label) alternate with policy episodes whose
//!   states the trainer relabels with the planner (DAgger) and then fits the policy on. The
//!   daemon is `kill -9`ed at a random moment while that job runs, five times. After each
//!   restart the last policy checkpoint is served (same version, same actions as the
//!   checkpoint on disk computes) and every label the daemon had acknowledged (counted in
//!   `policy_labels`, which counts only `fsync`ed labels) is still in the label log, with
//!   the same content.
//! - **Reflex.** A planning request whose deadline the planner cannot meet is answered by
//!   the policy, marked `PolicyReflex`, within the deadline + 1 ms as the daemon measures it
//!   (its act latency from the query's arrival, in status).
//! - **Bad input** gets clear codes through the daemon: a `policy` request to an agent
//!   without a policy, a goal of the wrong size for a goal-conditioned policy, an APEX spec
//!   on an agent without a model.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use foresight_proto::{
    encode, ActMode, ActReply, ActRequest, AgentSpec, ApexVariant, Controller, ErrorCode,
    ErrorReply, EventKind, Goal, Keys, PolicySpec,
};
use foresight_server::policy::GaussianPolicy;
use foresight_server::store::labels::{LabelLog, LabelSource};
use foresight_server::trainer::policy_fit::{policy_checkpoints, LABELS_FILE};
use foresight_testkit::{copy_dir, free_port, kill_seed, xorshift, Daemon, Peer};

const STEPS: u32 = 40;
const PATIENCE: Duration = Duration::from_secs(30);

const CONFIG: &str = r#"
trainer_nice = 0
compute_threads = 1
[[agents]]
name = "apex"
env = "pendulum:max_steps=40"
seed = 5
planner = { kind = "icem", budget = 120, horizon = 15 }
policy = { variant = "apex", hidden_layers = 2, hidden_width = 32, iterations = 400, batch_size = 256, learning_rate = 2e-3, train_every_labels = 40, planner_episodes = 1 }
"#;

/// Observation, goal and action widths of a label row of the pendulum agent.
const LABEL_WIDTH: usize = 3 + 1;

/// Fixed observations on which the served policy is compared with the checkpoint on disk.
fn probes() -> Vec<Vec<f32>> {
    (0..8)
        .map(|i| {
            let th = -3.0 + 0.8 * i as f32;
            vec![th.cos(), th.sin(), 0.7 * i as f32 - 2.5]
        })
        .collect()
}

fn act(peer: &Peer, req: &ActRequest) -> Option<Result<ActReply, ErrorReply>> {
    peer.query(&peer.keys.act("apex"), encode(req), PATIENCE)
}

/// Drives `auto` episodes until `stop` (or until the daemon is gone); counts the policy
/// episodes it saw in `policy_episodes`.
fn drive(
    session: zenoh::Session,
    first_episode: u64,
    stop: Arc<AtomicBool>,
    policy_episodes: Arc<AtomicU64>,
) -> u64 {
    let peer = Peer {
        session,
        keys: Keys::new("foresight").unwrap(),
    };
    let mut env = foresight_envs::make("pendulum:max_steps=40").unwrap();
    let mut episode = first_episode;
    'episodes: while !stop.load(Ordering::Acquire) {
        let mut obs = env.reset(episode);
        let mut by_policy = true;
        for step in 0..STEPS {
            let mut req = ActRequest::new(episode, step, obs.clone());
            req.mode = ActMode::Auto;
            let reply = match act(&peer, &req) {
                Some(Ok(r)) => r,
                Some(Err(e)) => panic!("act refused: {e:?}"),
                None => break 'episodes, // the daemon died under us
            };
            by_policy &= reply.controller == Controller::Policy;
            obs = env.step(&reply.action).observation;
        }
        if by_policy {
            policy_episodes.fetch_add(1, Ordering::AcqRel);
        }
        episode += 1;
    }
    episode + 1
}

/// The policy version a `policy_updated` event names ("policy v7 trained …").
fn announced_version(message: &str) -> Option<u64> {
    let rest = message.strip_prefix("policy v")?;
    rest.split(|c: char| !c.is_ascii_digit())
        .next()?
        .parse()
        .ok()
}

/// Checks that the daemon serves `on_disk` (the newest policy checkpoint of the crashed
/// directory): its version, and bit for bit its actions on the probes.
fn serves(peer: &Peer, on_disk: &GaussianPolicy, rep: u32) {
    for (i, obs) in probes().into_iter().enumerate() {
        let mut req = ActRequest::new(1_000_000 + i as u64, 0, obs.clone());
        req.mode = ActMode::Policy;
        let r = act(peer, &req).expect("answered").expect("policy answers");
        assert_eq!(r.controller, Controller::Policy);
        assert_eq!(
            r.policy_version,
            on_disk.version(),
            "rep {rep}: a different policy is served than the last checkpoint"
        );
        assert_eq!(
            r.action,
            on_disk.act(&obs, None),
            "rep {rep}: probe {i}: served weights differ from the checkpoint's"
        );
    }
}

#[test]
fn kill_9_during_policy_training_and_relabelling_loses_no_label_nor_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let mut acked_labels = 0u64;
    let mut announced = 0u64;
    let mut before: Vec<f32> = Vec::new();
    let mut on_disk: Option<GaussianPolicy> = None;
    let mut seed = kill_seed();
    let mut next_episode = 0u64;
    let mut relabelled = 0usize;
    for rep in 0..5u32 {
        let mut daemon = Daemon::start(CONFIG, &data, free_port());
        let peer = Peer::connect(&daemon.endpoint);
        let events = peer.events("apex");
        let st = peer.status("apex");
        assert!(
            st.policy_labels >= acked_labels,
            "rep {rep}: {} labels after restart, {acked_labels} were acknowledged",
            st.policy_labels
        );
        assert!(
            st.policy_version >= announced,
            "rep {rep}: policy v{} after restart, v{announced} was announced",
            st.policy_version
        );
        if let Some(p) = &on_disk {
            serves(&peer, p, rep);
        }
        // Drive episodes while the trainer relabels and fits; watch what is acknowledged.
        let stop = Arc::new(AtomicBool::new(false));
        let policy_episodes = Arc::new(AtomicU64::new(0));
        let driver = {
            let (session, stop, pe) = (peer.session.clone(), stop.clone(), policy_episodes.clone());
            let first = next_episode;
            std::thread::spawn(move || drive(session, first, stop, pe))
        };
        let watch = |acked: &mut u64, served: &mut u64| {
            let st = peer.status("apex");
            *acked = (*acked).max(st.policy_labels);
            *served = (*served).max(st.policy_version);
            st
        };
        // Kill while the policy job runs after a policy episode (so its relabelling is due
        // or running), at a random moment of it or of the next jobs.
        let until = Instant::now() + Duration::from_secs(180);
        let seen_policy = policy_episodes.load(Ordering::Acquire);
        loop {
            let st = watch(&mut acked_labels, &mut announced);
            if st.training && policy_episodes.load(Ordering::Acquire) > seen_policy {
                break;
            }
            assert!(
                Instant::now() < until,
                "rep {rep}: no policy episode with the trainer running: {st:?}"
            );
            std::thread::sleep(Duration::from_millis(2));
        }
        let delay = Duration::from_micros(xorshift(&mut seed) % 600_000);
        let kill_at = Instant::now() + delay;
        while Instant::now() < kill_at {
            watch(&mut acked_labels, &mut announced);
        }
        daemon.kill();
        stop.store(true, Ordering::Release);
        next_episode = driver.join().unwrap();
        for e in events.all() {
            if e.kind == EventKind::PolicyUpdated {
                announced = announced.max(announced_version(&e.message).expect("names v"));
            }
        }
        drop(events);
        peer.close();

        // What the crashed directory holds (on a copy: the daemon repairs the original).
        let copy = tmp.path().join(format!("copy-{rep}"));
        copy_dir(&data, &copy);
        let agent_dir = copy.join("agents").join("apex");
        let log = LabelLog::open(&agent_dir.join(LABELS_FILE), LABEL_WIDTH).unwrap();
        assert!(
            log.len() as u64 >= acked_labels,
            "rep {rep}: {} labels on disk, {acked_labels} were acknowledged",
            log.len()
        );
        assert_eq!(
            &log.rows()[..before.len()],
            &before[..],
            "rep {rep}: a label stored before changed"
        );
        before = log.rows().to_vec();
        relabelled = log
            .sources()
            .iter()
            .filter(|&&s| s == LabelSource::Relabelled)
            .count();
        let (policy, problems) = policy_checkpoints(&agent_dir).load(|_| Ok(()));
        assert!(problems.is_empty(), "rep {rep}: {problems:?}");
        let v = policy.as_ref().map_or(0, |p| p.version());
        assert!(
            v >= announced,
            "rep {rep}: policy checkpoint v{v} on disk, v{announced} was announced"
        );
        eprintln!(
            "rep {rep}: killed {delay:?} into a policy job; {acked_labels} labels acknowledged, \
             {} on disk ({relabelled} relabelled), policy v{v}",
            log.len()
        );
        on_disk = policy;
    }
    assert!(announced > 0, "no policy was ever trained");
    assert!(relabelled > 0, "no state was ever relabelled");

    // A last restart: the reflex first (so the act latency in status is the reflexes'
    // alone), then the checkpoint check, then bad input.
    let mut daemon = Daemon::start(CONFIG, &data, free_port());
    let peer = Peer::connect(&daemon.endpoint);
    reflex_answers_within_the_deadline(&peer, on_disk.as_ref().unwrap().version());
    serves(&peer, on_disk.as_ref().unwrap(), 5);
    let st = peer.status("apex");
    assert!(st.policy_labels >= acked_labels);
    bad_input_gets_clear_codes(&peer);
    peer.close();
    assert!(
        daemon
            .terminate(Duration::from_secs(30))
            .is_some_and(|s| s.success()),
        "graceful stop"
    );
}

/// Plan requests with deadlines no planning iteration fits in (one iCEM iteration at budget
/// 120 and horizon 15 takes longer than 10 µs) are answered by the policy, marked as the reflex.
fn reflex_answers_within_the_deadline(peer: &Peer, policy_version: u64) {
    let acts_before = peer.status("apex").acts;
    let deadlines = [1u64, 3, 10];
    let mut answered = 0u64;
    for (i, &deadline_us) in deadlines.iter().cycle().take(30).enumerate() {
        let th = 0.2 * i as f32;
        let mut req = ActRequest::new(2_000_000 + i as u64, 0, vec![th.cos(), th.sin(), 0.5]);
        req.mode = ActMode::Plan;
        req.deadline_us = Some(deadline_us);
        let r = act(peer, &req)
            .expect("answered")
            .expect("the reflex answers");
        assert_eq!(
            r.controller,
            Controller::PolicyReflex,
            "deadline {deadline_us} µs"
        );
        assert_eq!(r.policy_version, policy_version);
        assert_eq!(r.iterations, 0);
        assert!(r.action[0].abs() <= 2.0, "{:?}", r.action);
        answered += 1;
    }
    // The daemon's own measure, from the query's arrival to its answer.
    let st = peer.status("apex");
    assert_eq!(st.acts - acts_before, answered);
    let bound = deadlines.iter().max().unwrap() + 1000;
    assert!(
        st.act_p99_us <= bound,
        "reflex p99 {} µs (p50 {} µs), want ≤ {bound} µs",
        st.act_p99_us,
        st.act_p50_us
    );
    eprintln!(
        "reflex: {answered} answers, server-side p50 {} µs, p99 {} µs",
        st.act_p50_us, st.act_p99_us
    );
}

fn create(peer: &Peer, spec: &AgentSpec) -> Result<AgentSpec, ErrorReply> {
    peer.query(&peer.keys.admin_agents(), encode(spec), PATIENCE)
        .expect("admin answers")
}

/// Asserts that `e` has code `want`.
fn assert_code(e: &ErrorReply, want: ErrorCode) {
    assert_eq!(e.code, want.as_u16(), "want {want:?}, got {e:?}");
}

fn bad_input_gets_clear_codes(peer: &Peer) {
    // A policy request to an agent without a policy.
    create(peer, &AgentSpec::for_env("plain", "pendulum")).expect("plain agent");
    let mut req = ActRequest::new(1, 0, vec![1.0, 0.0, 0.0]);
    req.mode = ActMode::Policy;
    let e = peer
        .query::<ActReply>(&peer.keys.act("plain"), encode(&req), PATIENCE)
        .expect("answered")
        .unwrap_err();
    assert_code(&e, ErrorCode::NoPolicy);
    assert!(e.message.contains("no policy"), "{}", e.message);

    // A goal-conditioned policy: no goal, or one of the wrong size.
    let mut goal = AgentSpec::for_env("goal", "pendulum");
    goal.policy = Some(PolicySpec {
        variant: ApexVariant::Bc,
        goal_dim: 2,
        hidden_layers: 1,
        hidden_width: 8,
        ..PolicySpec::default()
    });
    create(peer, &goal).expect("goal-conditioned agent");
    let key = peer.keys.act("goal");
    for values in [None, Some(vec![0.5]), Some(vec![0.5, 0.1, 0.2])] {
        req.goal = values.map(|values| Goal { task: 0, values });
        let e = peer
            .query::<ActReply>(&key, encode(&req), PATIENCE)
            .expect("answered")
            .unwrap_err();
        assert_code(&e, ErrorCode::WrongLength);
        assert!(
            e.message.contains("goal must have 2 values"),
            "{}",
            e.message
        );
    }
    req.goal = Some(Goal {
        task: 0,
        values: vec![0.5, 0.1],
    });
    let r = peer
        .query::<ActReply>(&key, encode(&req), PATIENCE)
        .expect("answered")
        .expect("a goal of the right size is answered");
    assert_eq!(r.controller, Controller::Policy);

    // An APEX spec on an agent without a model to plan on.
    let mut none = AgentSpec::for_env("nomodel", "pendulum");
    none.env = None;
    none.obs_dim = 3;
    none.act_dim = 1;
    none.action_low = vec![-2.0];
    none.action_high = vec![2.0];
    none.policy = Some(PolicySpec::default());
    let e = create(peer, &none).unwrap_err();
    assert_code(&e, ErrorCode::InvalidSpec);
    assert!(e.message.contains("needs a model"), "{}", e.message);
}
