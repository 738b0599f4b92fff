//! CWYC through the real `foresightd` over Zenoh, driven by `foresight run --env warehouse`.
//!
//! - **Learning while serving.** A small CWYC agent learns locomotion (`--task 0`: every
//!   trial's final task is the robot's position, its goal drawn by the client) on the small
//!   Warehouse of the experiment's preset from the trials the simulator client runs (the
//!   daemon acts with the active sub-task's skill and trains in its trainer while the client
//!   goes on): its success ends clearly above what uniformly random actions reach on the
//!   same resets and goals.
//! - **Crash safety.** `kill -9` while the trainer runs, restart: the agent comes back with
//!   the learner of its last checkpoint (trials, success rates) and learns on.
//! - **Bad input** gets clear codes: a CWYC spec on an environment without task spaces, a
//!   goal for a task that does not exist, a goal of the wrong length; the daemon serves on.

use std::process::Command;
use std::time::{Duration, Instant};

use foresight_proto::{
    encode, ActReply, ActRequest, AgentSpec, Controller, CwycSpec, ErrorCode, ErrorReply,
    EventKind, Goal,
};
use foresight_server::cwyc::{CwycConfig, Learner};
use foresight_server::trainer::cwyc_fit::cwyc_checkpoints;
use foresight_testkit::{copy_dir, foresight_cli, free_port, Daemon, Peer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const STEPS: u32 = 50;
const ENV: &str = "warehouse:arena=4,grab=1,max_steps=50";
const PATIENCE: Duration = Duration::from_secs(60);
/// Trials per round and rounds of learning.
const PER_ROUND: u32 = 30;
const ROUNDS: u32 = 5;

/// Small networks (the experiment's SAC 2 × 64 at lr 1e-3) and few updates per trial, so
/// that the rounds fit in about a CPU-minute.
const CWYC: &str = r#"{"sac":{"layer_size":64,"lr":0.001,"buffer_size":20000,"train_iterations":100},"surprise":{"layers":2,"layer_size":32,"train_iterations":20,"warmup":50},"goals":{"train_iterations":10}}"#;

fn config(seed: u64) -> String {
    format!(
        r#"
trainer_nice = 0
compute_threads = 1
[[agents]]
name = "cwyc"
env = "{ENV}"
seed = {seed}
cwyc = {{ trial_steps = {STEPS}, checkpoint_every_trials = 10, mastery = 0.5, config = '{CWYC}' }}
"#
    )
}

/// The daemon's agent seed (`FORESIGHT_CWYC_SEED` overrides it, to check other seeds).
fn seed() -> u64 {
    std::env::var("FORESIGHT_CWYC_SEED").map_or(3, |s| s.parse().expect("a seed"))
}

/// `foresight run --task 0` of `episodes` trials from `seed`; the JSON lines it printed.
fn run(daemon: &Daemon, episodes: u32, seed: u64) -> Vec<serde_json::Value> {
    let out = Command::new(foresight_cli())
        .args([
            "--connect",
            &daemon.endpoint,
            "--timeout-ms",
            "60000",
            "--json",
        ])
        .args(["run", "--env", ENV, "--agent", "cwyc", "--task", "0"])
        .args([
            "--episodes",
            &episodes.to_string(),
            "--seed",
            &seed.to_string(),
        ])
        .output()
        .expect("run foresight");
    assert!(
        out.status.success(),
        "foresight run failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// Trials of a run's lines that reached their goal, of how many.
fn reached(lines: &[serde_json::Value]) -> (u32, u32) {
    let done: Vec<&serde_json::Value> = lines.iter().filter(|l| l["type"] == "trial").collect();
    let ok = done.iter().filter(|l| l["success"] == true).count();
    (ok as u32, done.len() as u32)
}

/// Waits until the agent has learned from `trials` trials.
fn wait_learned(peer: &Peer, trials: u64) -> foresight_proto::CwycStatus {
    let until = Instant::now() + Duration::from_secs(300);
    loop {
        let c = peer.status("cwyc").cwyc.expect("a CWYC status");
        if c.trials >= trials {
            return c;
        }
        assert!(
            Instant::now() < until,
            "the trainer learned {} of {trials} trials",
            c.trials
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The share of locomotion trials that uniformly random actions solve on the resets and
/// goals `foresight run --task 0` uses for `seeds`.
fn random_success(seeds: std::ops::Range<u64>) -> f32 {
    let mut env = foresight_envs::make(ENV).unwrap();
    let space = env.task_spaces()[0].clone();
    let mut next = vec![0.0; env.obs_dim()];
    let mut ok = 0u32;
    for seed in seeds.clone() {
        let mut obs = env.reset(seed);
        let mut goal = vec![0.0; space.dims.len()];
        env.sample_goal(
            0,
            &obs,
            &mut rand::rngs::StdRng::seed_from_u64(seed),
            &mut goal,
        );
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        for _ in 0..STEPS {
            let d2: f32 = space
                .dims
                .iter()
                .zip(&goal)
                .map(|(&d, g)| (obs[d] - g).powi(2))
                .sum();
            if d2.sqrt() <= 1.0 {
                ok += 1;
                break;
            }
            let a: [f32; 2] = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            env.step_into(&a, &mut next);
            obs.copy_from_slice(&next);
        }
    }
    ok as f32 / (seeds.end - seeds.start) as f32
}

#[test]
fn cwyc_learns_while_serving_resumes_after_kill_9_and_refuses_bad_goals() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let mut daemon = Daemon::start(&config(seed()), &data, free_port());
    let peer = Peer::connect(&daemon.endpoint);
    let events = peer.events("cwyc");

    // Learning while serving, in rounds (the client does not wait for the trainer; between
    // rounds the test lets it catch up so each round acts on what was learned).
    let mut trials = 0u64;
    let mut per_round = Vec::new();
    for round in 0..ROUNDS {
        let lines = run(&daemon, PER_ROUND, (round * PER_ROUND) as u64);
        let (ok, n) = reached(&lines);
        assert_eq!(n, PER_ROUND);
        per_round.push(ok);
        trials += PER_ROUND as u64;
        let c = wait_learned(&peer, trials);
        eprintln!(
            "round {round}: {ok}/{PER_ROUND} reached · locomotion success rate {:.2} · {} steps",
            c.success_rates[0], c.env_steps
        );
    }
    let learned = wait_learned(&peer, trials);
    let random = random_success(0..(ROUNDS * PER_ROUND) as u64);
    let last = *per_round.last().unwrap() as f32 / PER_ROUND as f32;
    eprintln!(
        "served CWYC: last round {last:.2}, success rate {:.2}; random actions on the same \
         resets and goals: {random:.3}; per round {per_round:?}",
        learned.success_rates[0]
    );
    // Random actions reach next to no goal (0 of 150 on seed 3), so a round of 30 at 0.3
    // (the best) or 0.15 (the last; the small skill's success still swings between rounds)
    // is far outside what chance gives; learning shows against the first round.
    let best = *per_round.iter().max().unwrap() as f32 / PER_ROUND as f32;
    assert!(
        best >= random + 0.3 && last >= random + 0.15 && per_round.iter().max() > per_round.first(),
        "served locomotion (best {best:.2}, last {last:.2}) is not clearly above the random \
         level {random:.3}: {per_round:?}"
    );
    assert!(learned.success_rates[0] >= random + 0.15, "{learned:?}");
    assert_eq!(learned.trials, trials);
    assert!(learned.skill_updates > 0);
    let p: f32 = learned.probabilities.iter().sum();
    assert!((p - 1.0).abs() < 1e-4, "{:?}", learned.probabilities);
    assert_eq!(learned.planner.len(), 5 * 6);
    let st = peer.status("cwyc");
    assert!(st.acts > 0 && st.transitions > 0);
    if learned.mastered[0] {
        assert!(
            events
                .all()
                .iter()
                .any(|e| e.kind == EventKind::TaskMastered),
            "locomotion is mastered but no event announced it"
        );
    }

    // kill -9 while the trainer runs (a round in flight), restart: the last checkpoint's
    // learner is back.
    let mut driver = Command::new(foresight_cli())
        .args([
            "--connect",
            &daemon.endpoint,
            "--timeout-ms",
            "60000",
            "--json",
        ])
        .args(["run", "--env", ENV, "--agent", "cwyc", "--task", "0"])
        .args(["--episodes", "40", "--seed", "5000"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("run foresight");
    let until = Instant::now() + Duration::from_secs(120);
    loop {
        let st = peer.status("cwyc");
        if st.training && st.cwyc.as_ref().is_some_and(|c| c.trials > trials) {
            break;
        }
        assert!(Instant::now() < until, "the trainer never ran: {st:?}");
        std::thread::sleep(Duration::from_millis(5));
    }
    let before_kill = peer.status("cwyc").cwyc.unwrap();
    daemon.kill();
    // The client would ride through the restart; it is not part of what is checked.
    let _ = driver.kill();
    let _ = driver.wait();
    drop(events);
    peer.close();
    let copy = tmp.path().join("copy");
    copy_dir(&data, &copy);
    let (ck, problems) = cwyc_checkpoints(&copy.join("agents").join("cwyc")).load(|_| Ok(()));
    assert!(problems.is_empty(), "{problems:?}");
    let ck = ck.expect("a checkpoint on disk");
    let on_disk = ck.learner.counters.1;
    // Checkpoints come at most 10 trials apart; none can be newer than what was learned.
    assert!(
        on_disk + 10 > trials && on_disk <= before_kill.trials + 40,
        "{on_disk}"
    );

    daemon.spawn();
    let peer = Peer::connect(&daemon.endpoint);
    let back = peer.status("cwyc").cwyc.expect("a CWYC status");
    eprintln!(
        "killed at {} trials learned (success rate {:.2}); checkpoint of {on_disk}; back with {} \
         trials, success rate {:.2}",
        before_kill.trials, before_kill.success_rates[0], back.trials, back.success_rates[0]
    );
    assert_eq!(
        back.trials, on_disk,
        "the last checkpoint's learner is served"
    );
    // The success window is part of the checkpoint: it is back as it was saved.
    let saved_rate = {
        let env = foresight_envs::make(ENV).unwrap();
        let cfg: CwycConfig = serde_json::from_str(CWYC).unwrap();
        let mut l = Learner::new(env.as_ref(), &cfg, &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
        l.load_state(&ck.learner).unwrap();
        l.success_rates()[0]
    };
    assert!(
        (back.success_rates[0] - saved_rate).abs() < 1e-6 && back.success_rates[0] >= random + 0.15,
        "success rate after restart {:.2}, at the checkpoint {saved_rate:.2}, random {random:.3}",
        back.success_rates[0]
    );
    // It learns on from there, and acts with what it had learned.
    let (ok, n) = reached(&run(&daemon, PER_ROUND, 9000));
    let on = wait_learned(&peer, on_disk + PER_ROUND as u64);
    eprintln!("after the restart: {ok}/{n} reached");
    assert!(on.trials >= on_disk + PER_ROUND as u64);
    assert!(
        ok as f32 / n as f32 >= random + 0.1,
        "after the restart {ok}/{n} reached, random {random:.3}"
    );

    bad_input_gets_clear_codes(&peer);
    // The daemon serves on.
    let r = act(&peer, "cwyc", &ActRequest::new(77, 0, warehouse_obs()))
        .expect("answered")
        .expect("acts");
    assert_eq!(r.controller, Controller::Cwyc);
    peer.close();
    assert!(
        daemon
            .terminate(Duration::from_secs(30))
            .is_some_and(|s| s.success()),
        "graceful stop"
    );
}

fn warehouse_obs() -> Vec<f32> {
    let mut env = foresight_envs::make(ENV).unwrap();
    env.reset(1)
}

fn act(peer: &Peer, agent: &str, req: &ActRequest) -> Option<Result<ActReply, ErrorReply>> {
    peer.query(&peer.keys.act(agent), encode(req), PATIENCE)
}

fn assert_code(e: &ErrorReply, want: ErrorCode) {
    assert_eq!(e.code, want.as_u16(), "want {want:?}, got {e:?}");
}

fn bad_input_gets_clear_codes(peer: &Peer) {
    // A CWYC spec on an environment without task spaces.
    let mut spec = AgentSpec::for_env("cwyc_pendulum", "pendulum");
    spec.cwyc = Some(CwycSpec::default());
    let e = peer
        .query::<AgentSpec>(&peer.keys.admin_agents(), encode(&spec), PATIENCE)
        .expect("admin answers")
        .unwrap_err();
    assert_code(&e, ErrorCode::InvalidSpec);
    assert!(e.message.contains("task spaces"), "{}", e.message);
    // A configuration that is not CWYC's.
    let mut spec = AgentSpec::for_env("cwyc_bad", "warehouse");
    spec.cwyc = Some(CwycSpec {
        config: r#"{"sac": {"lr2": 1}}"#.into(),
        ..CwycSpec::default()
    });
    let e = peer
        .query::<AgentSpec>(&peer.keys.admin_agents(), encode(&spec), PATIENCE)
        .expect("admin answers")
        .unwrap_err();
    assert_code(&e, ErrorCode::InvalidSpec);
    assert!(e.message.contains("cwyc.config"), "{}", e.message);

    // A goal for a task that does not exist, and one of the wrong length, at a trial's
    // first step.
    let mut req = ActRequest::new(88, 0, warehouse_obs());
    req.goal = Some(Goal {
        task: 7,
        values: vec![0.0, 0.0],
    });
    let e = act(peer, "cwyc", &req).expect("answered").unwrap_err();
    assert_code(&e, ErrorCode::UnknownTask);
    assert!(e.message.contains("task 7"), "{}", e.message);
    req.goal = Some(Goal {
        task: 1,
        values: vec![0.0],
    });
    let e = act(peer, "cwyc", &req).expect("answered").unwrap_err();
    assert_code(&e, ErrorCode::WrongLength);
    // A good client goal is taken as the final task and goal.
    req.goal = Some(Goal {
        task: 1,
        values: vec![4.0, -4.0],
    });
    let r = act(peer, "cwyc", &req).expect("answered").expect("acts");
    let c = r.cwyc.expect("a CWYC step");
    assert_eq!((c.final_task, c.goal.as_slice()), (1, &[4.0, -4.0][..]));
    assert_eq!(c.trial_step, 0);
    assert!(r.action.iter().all(|a| (-1.0..=1.0).contains(a)));
}
