//! APEX through the agent, in process: the policy is trained in the background from the
//! planner's answers, scheduled in `auto` mode (its episode relabelled by the trainer),
//! served in `policy` mode and as the reflex for a deadline the planner cannot meet, and
//! comes back with its labels after a restart. Bad requests and specs get clear codes.

use std::path::Path;
use std::time::{Duration, Instant};

use foresight_proto::{
    ActMode, ActRequest, AgentSpec, ApexVariant, Controller, ErrorCode, Goal, PolicySpec,
};
use foresight_server::agent::{resolve_spec, Agent, Hosting};

use foresight_server::trainer::TrainerOptions;

const STEPS: u32 = 40;

fn spec(variant: ApexVariant) -> AgentSpec {
    let mut s = AgentSpec::for_env("apex", "pendulum:max_steps=40");
    s.planner.budget = 120;
    s.planner.horizon = 15;
    s.seed = 5;
    s.policy = Some(PolicySpec {
        variant,
        hidden_layers: 2,
        hidden_width: 32,
        iterations: 300,
        batch_size: 256,
        learning_rate: 2e-3,
        train_every_labels: STEPS,
        planner_episodes: 2,
        ..PolicySpec::default()
    });
    s
}

fn open(s: &AgentSpec, dir: &Path) -> Agent {
    let (agent, _) = Agent::open(s.clone(), dir, Hosting::default()).unwrap();
    agent.start_training(TrainerOptions {
        nice: 0,
        sched_idle: false,
        cpus: None,
    });
    agent
}

/// Runs one episode in `mode`; returns the controllers that acted and the return.
fn episode(agent: &Agent, id: u64, mode: ActMode) -> (Vec<Controller>, f32) {
    let mut env = foresight_envs::make("pendulum:max_steps=40").unwrap();
    let mut obs = env.reset(id);
    let mut controllers = Vec::new();
    let mut ret = 0.0;
    for step in 0..STEPS {
        let mut req = ActRequest::new(id, step, obs.clone());
        req.mode = mode;
        let reply = agent.act(&req, Instant::now()).unwrap();
        controllers.push(reply.controller);
        let r = env.step(&reply.action);
        ret += r.reward;
        obs = r.observation;
    }
    (controllers, ret)
}

fn wait_for(what: &str, mut ok: impl FnMut() -> bool) {
    let until = Instant::now() + Duration::from_secs(120);
    while !ok() {
        assert!(Instant::now() < until, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn apex_trains_schedules_relabels_serves_and_restarts() {
    let dir = tempfile::tempdir().unwrap();
    let s = spec(ApexVariant::Apex);
    let agent = open(&s, dir.path());
    // Untrained: auto plans; every planner answer is a label.
    for e in 0..2 {
        let (c, _) = episode(&agent, e, ActMode::Auto);
        assert!(c.iter().all(|&c| c == Controller::Planner));
    }
    wait_for("the first policy and both episodes' labels", || {
        let st = agent.status();
        st.policy_version > 0 && st.policy_labels >= 2 * STEPS as u64
    });
    let st = agent.status();
    // The schedule: two planner episodes, then a policy episode (episode index 2 of the
    // agent counts from 0: 0, 1 planner; 2 policy once trained).
    let (c, _) = episode(&agent, 2, ActMode::Auto);
    assert!(c.iter().all(|&c| c == Controller::Policy), "{c:?}");
    // Its states are relabelled by the trainer and stored.
    let before = st.policy_labels;
    wait_for("the relabelled states", || {
        agent.status().policy_labels >= before + STEPS as u64
    });
    let (c, _) = episode(&agent, 3, ActMode::Auto);
    assert!(c.iter().all(|&c| c == Controller::Planner));
    // mode = policy answers from the policy, with its version.
    let mut req = ActRequest::new(9, 0, vec![1.0, 0.0, 0.0]);
    req.mode = ActMode::Policy;
    let r = agent.act(&req, Instant::now()).unwrap();
    assert_eq!(r.controller, Controller::Policy);
    assert!(r.policy_version > 0 && r.iterations == 0);
    assert!(r.action[0].abs() <= 2.0);
    // Reflex: a deadline the planner cannot meet is answered by the policy in time.
    for deadline_us in [1u64, 30] {
        let mut req = ActRequest::new(10 + deadline_us, 0, vec![-1.0, 0.0, 0.0]);
        req.mode = ActMode::Plan;
        req.deadline_us = Some(deadline_us);
        let t = Instant::now();
        let r = agent.act(&req, t).unwrap();
        let took = t.elapsed();
        assert_eq!(
            r.controller,
            Controller::PolicyReflex,
            "deadline {deadline_us} µs"
        );
        assert!(
            took <= Duration::from_micros(deadline_us + 1000),
            "answered after {took:?}"
        );
    }
    // Restart: the last policy checkpoint loads and every stored label is still there.
    wait_for("the trainer to settle", || !agent.status().training);
    let st = agent.status();
    assert!(agent.shutdown(Duration::from_secs(60)).is_empty());
    drop(agent);
    let agent = open(&s, dir.path());
    let back = agent.status();
    assert_eq!(back.policy_version, st.policy_version);
    assert!(back.policy_labels >= st.policy_labels);
    let r = agent.act(&req_policy(), Instant::now()).unwrap();
    assert_eq!(r.policy_version, st.policy_version);
}

fn req_policy() -> ActRequest {
    let mut req = ActRequest::new(99, 0, vec![1.0, 0.0, 0.0]);
    req.mode = ActMode::Policy;
    req
}

#[test]
fn bad_input_gets_clear_codes() {
    let dir = tempfile::tempdir().unwrap();
    // No policy section: a policy request is refused with no_policy.
    let plain = AgentSpec::for_env("plain", "pendulum");
    let agent = open(&plain, &dir.path().join("plain"));
    let e = agent.act(&req_policy(), Instant::now()).unwrap_err();
    assert_eq!(e.code, ErrorCode::NoPolicy, "{}", e.message);
    // A goal-conditioned policy: the goal must have goal_dim values.
    let mut gs = spec(ApexVariant::Bc);
    gs.policy.as_mut().unwrap().goal_dim = 2;
    let agent = open(&gs, &dir.path().join("goal"));
    let mut req = req_policy();
    let e = agent.act(&req, Instant::now()).unwrap_err();
    assert_eq!(e.code, ErrorCode::WrongLength, "{}", e.message);
    req.goal = Some(Goal {
        task: 0,
        values: vec![0.5],
    });
    assert_eq!(
        agent.act(&req, Instant::now()).unwrap_err().code,
        ErrorCode::WrongLength
    );
    req.goal = Some(Goal {
        task: 0,
        values: vec![0.5, 0.1],
    });
    assert_eq!(
        agent.act(&req, Instant::now()).unwrap().controller,
        Controller::Policy
    );
    // An APEX spec without a model to plan on, and GPS on a planner that cannot be
    // warm-started.
    let mut none = spec(ApexVariant::Apex);
    none.env = None;
    none.obs_dim = 3;
    none.act_dim = 1;
    none.action_low = vec![-2.0];
    none.action_high = vec![2.0];
    let e = resolve_spec(none).unwrap_err();
    assert_eq!(e.code, ErrorCode::InvalidSpec);
    assert!(e.message.contains("needs a model"), "{}", e.message);
    let mut cem = spec(ApexVariant::GpsFixed);
    cem.planner.kind = foresight_proto::PlannerKind::Cem;
    let e = resolve_spec(cem).unwrap_err();
    assert!(e.message.contains("icem"), "{}", e.message);
}
