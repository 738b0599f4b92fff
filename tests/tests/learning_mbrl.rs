//! The model-based RL loop end to end with the real binaries: a fresh `foresightd` hosting
//! a learned-ensemble iCEM agent (PETS: the first episode plans on the untrained ensemble,
//! i.e. explores at random; later ones plan on the ensemble the trainer refits after
//! every episode) and
//! `foresight run --env <env> --episodes 15 --wait-training 120` streaming the
//! transitions, each episode started once the trainer has refitted on the earlier ones.
//!
//! The last test adds an APEX policy extracted from that planner and scores it alone.
//!
//! Budgets are small so that both runs fit the CI budget on two cores (measured numbers
//! in the test output and in ARCHITECTURE.md).

use std::process::Command;
use std::time::{Duration, Instant};

use foresight_testkit::{foresight_cli, free_port, Daemon};

struct Run {
    returns: Vec<f64>,
    model_versions: Vec<u64>,
    iterations: Vec<f64>,
    policy_steps: Vec<u64>,
    policy_versions: Vec<u64>,
}

/// `foresight run` with `extra` arguments (seed, mode, …).
fn run_cli_with(daemon: &Daemon, env: &str, agent: &str, episodes: u32, extra: &[&str]) -> Run {
    let out = Command::new(foresight_cli())
        .args([
            "--connect",
            &daemon.endpoint,
            "--timeout-ms",
            "60000",
            "--json",
            "run",
        ])
        .args([
            "--env",
            env,
            "--agent",
            agent,
            "--episodes",
            &episodes.to_string(),
        ])
        .args(extra)
        .output()
        .expect("run foresight");
    assert!(
        out.status.success(),
        "foresight run failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut run = Run {
        returns: Vec::new(),
        model_versions: Vec::new(),
        iterations: Vec::new(),
        policy_steps: Vec::new(),
        policy_versions: Vec::new(),
    };
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let v: serde_json::Value = serde_json::from_str(line).expect("json line");
        if v["type"] == "episode" {
            run.returns.push(v["return"].as_f64().unwrap());
            run.model_versions
                .push(v["model_version"].as_u64().unwrap());
            run.iterations.push(v["mean_iterations"].as_f64().unwrap());
            run.policy_steps.push(v["policy_steps"].as_u64().unwrap());
            run.policy_versions
                .push(v["policy_version"].as_u64().unwrap());
        }
    }
    assert_eq!(run.returns.len(), episodes as usize);
    run
}

/// The two runs take turns: each measures its own episodes, not the other's load.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn mbrl(env: &str, config: &str, random_below: f64, goal: f64) {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let mut daemon = Daemon::start(config, &tmp.path().join("data"), free_port());
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        daemon.client().await.close().await.ok();
    });
    let started = Instant::now();
    // Each episode waits for the refit on the ones before it, so the run (and the returns
    // asserted) does not depend on when a training job happens to finish mid-episode;
    // fixed episode ids fix the planner's per-step seeds.
    let run = run_cli_with(
        &daemon,
        env,
        "pets",
        15,
        &[
            "--seed",
            "100",
            "--wait-training",
            "120",
            "--episode-base",
            "1000",
        ],
    );
    let secs = started.elapsed().as_secs_f64();
    let last5 = run.returns[10..].iter().sum::<f64>() / 5.0;
    eprintln!(
        "{env}: returns {:?}\nmodel versions {:?}\nmean iterations {:?}\nmean of episodes 11-15: {last5:.1} ({secs:.0} s)",
        run.returns.iter().map(|r| r.round()).collect::<Vec<_>>(),
        run.model_versions,
        run.iterations
    );
    // Episode 1 is exploration: no trained model yet (the agent plans on the untrained
    // ensemble, whose actions are in effect random).
    assert_eq!(run.model_versions[0], 0);
    assert!(
        run.returns[0] < random_below,
        "{env}: the first episode ({:.1}) should be near random",
        run.returns[0]
    );
    assert!(
        last5 > goal,
        "{env}: mean return of episodes 11-15 is {last5:.1}, want > {goal}"
    );
    let status = rt.block_on(async {
        let c = daemon.client().await;
        let st = c.agent("pets").status().await.expect("status");
        c.close().await.ok();
        st
    });
    eprintln!("{env}: final status {status:?}");
    assert!(
        status.trainings_done >= 10,
        "trained after (almost) every episode"
    );
    assert!(status.model_version >= 10);
    assert!(status.last_train_loss.is_some() && status.last_validation.is_some());
    assert_eq!(status.transitions, 15 * 200);
    assert!(daemon
        .terminate(Duration::from_secs(60))
        .is_some_and(|s| s.success()));
}

/// Pendulum swing-up. Random actions score about −1200; PETS gets below −300 within a
/// handful of episodes.
#[test]
fn pets_learns_pendulum_in_15_episodes() {
    mbrl(
        "pendulum",
        r#"
trainer_nice = 0
[[agents]]
name = "pets"
env = "pendulum"
seed = 7
model = { ensemble = { members = 5, hidden_layers = 3, hidden_width = 64, particles = 5 } }
planner = { kind = "icem", budget = 100, horizon = 25 }
training = { every_transitions = 200, epochs = 50, patience = 5 }
"#,
        -600.0,
        -300.0,
    );
}

/// CartPole swing-up. Random actions score about 5 (the pole hangs down: reward ≈ 0.02 per
/// step); the same planner (iCEM, budget 100, horizon 25) on the ground-truth simulator
/// scores about 178 (three episodes: 177.8, 177.2, 181.7). With this small ensemble
/// (5 × 3 × 64, 5 TS1 particles) and 15 episodes, measured runs reach 64–120 over
/// episodes 11–15 (e.g. 78, 86, 99, 156, 182 and 78, 64, 66, 66, 44): the pole is swung up
/// and held for part of each episode, but not yet as long as with the true dynamics. The
/// threshold, 50 (10× random, 28 % of ground truth), cannot be reached without swinging
/// the pole up and is below every measured run.
#[test]
fn pets_learns_cartpole_swing_up_in_15_episodes() {
    mbrl(
        "cartpole",
        r#"
trainer_nice = 0
[[agents]]
name = "pets"
env = "cartpole"
seed = 7
model = { ensemble = { members = 5, hidden_layers = 3, hidden_width = 64, particles = 5 } }
planner = { kind = "icem", budget = 100, horizon = 25 }
training = { every_transitions = 200, epochs = 50, patience = 5 }
"#,
        30.0,
        50.0,
    );
}

/// `foresight run --wait-training`: each episode after the first starts only once the
/// trainer has refitted on the previous one, so episode `i` plans on model version ≥ `i`
/// even though a 30-step episode is much faster than a training job (300 epochs of a
/// 5 × 3 × 200 ensemble).
#[test]
fn run_with_wait_training_plans_each_episode_on_a_fresh_model() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let config = r#"
trainer_nice = 0
[[agents]]
name = "pets"
env = "pendulum"
seed = 3
model = { ensemble = { members = 5, hidden_layers = 3, hidden_width = 200, particles = 5 } }
planner = { kind = "icem", budget = 20, horizon = 10 }
training = { every_transitions = 30, epochs = 300, patience = 300 }
"#;
    let mut daemon = Daemon::start(config, &tmp.path().join("data"), free_port());
    let out = Command::new(foresight_cli())
        .args(["--connect", &daemon.endpoint, "--timeout-ms", "60000"])
        .args(["--json", "run", "--env", "pendulum", "--agent", "pets"])
        .args([
            "--episodes",
            "3",
            "--max-steps",
            "30",
            "--wait-training",
            "120",
        ])
        .output()
        .expect("run foresight");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let versions: Vec<u64> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["type"] == "episode")
        .map(|v| v["model_version"].as_u64().unwrap())
        .collect();
    assert_eq!(versions.len(), 3);
    assert_eq!(versions[0], 0, "{versions:?}");
    assert!(versions[1] >= 1 && versions[2] >= 2, "{versions:?}");
    assert!(daemon
        .terminate(Duration::from_secs(60))
        .is_some_and(|s| s.success()));
}

/// APEX on a learned model (the thesis uses the ground truth): a fresh pendulum agent with
/// a learned ensemble and the `apex` variant, driven by `foresight run` in `auto` mode (the
/// APEX schedule: two planner episodes, then one acted by the policy, whose states the
/// trainer relabels), three episodes at a time. After each three the policy alone
/// (`--act-mode policy`, not ingested) runs five evaluation episodes from fixed initial states.
/// Within 30 driven episodes its mean return must beat −400 (random actions score about
/// −1200; the planner teacher reaches −300 within about ten episodes).
///
/// The policy trains on the newest 2000 labels (`max_labels`, ten episodes): with a learned
/// model the first episodes' labels come from a planner on a poor model. Measured on a
/// 2-core AMD EPYC host: with the window the policy alone scored −162, −165, −163 after 18
/// episodes and −212 after 21 (quiet host), −363 after 12 and −369 after 15 with two busy
/// processes competing; with every label kept, −313 after 18 and −381 after 21. About a
/// minute of wall-clock on a quiet host.
#[test]
fn apex_policy_alone_swings_the_pendulum_up_within_30_episodes() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let tmp = tempfile::tempdir().unwrap();
    let config = r#"
trainer_nice = 0
[[agents]]
name = "apex"
env = "pendulum"
seed = 7
model = { ensemble = { members = 5, hidden_layers = 3, hidden_width = 64, particles = 5 } }
planner = { kind = "icem", budget = 100, horizon = 25 }
training = { every_transitions = 200, epochs = 50, patience = 5 }
policy = { variant = "apex", hidden_layers = 2, hidden_width = 64, iterations = 500, batch_size = 256, learning_rate = 1e-3, train_every_labels = 200, planner_episodes = 2, max_labels = 2000 }
"#;
    let mut daemon = Daemon::start(config, &tmp.path().join("data"), free_port());
    let started = Instant::now();
    let (mut driven, mut policy_steps) = (0u32, 0u64);
    let mut evaluations = Vec::new();
    let mut driven_returns = Vec::new();
    let best = loop {
        let run = run_cli_with(
            &daemon,
            "pendulum",
            "apex",
            3,
            &[
                "--seed",
                &(100 + driven).to_string(),
                "--wait-training",
                "120",
            ],
        );
        driven += 3;
        policy_steps += run.policy_steps.iter().sum::<u64>();
        driven_returns.extend(run.returns.iter().map(|r| r.round()));
        let eval = run_cli_with(
            &daemon,
            "pendulum",
            "apex",
            5,
            &["--seed", "1000", "--act-mode", "policy", "--no-ingest"],
        );
        assert!(
            eval.policy_steps.iter().all(|&s| s == 200),
            "{:?}",
            eval.policy_steps
        );
        let mean = eval.returns.iter().sum::<f64>() / 5.0;
        evaluations.push((driven, eval.policy_versions[0], mean.round()));
        if mean > -400.0 || driven >= 30 {
            break mean;
        }
    };
    eprintln!(
        "apex pendulum: driven returns {driven_returns:?}\npolicy alone after (episodes, policy version, mean of 5): {evaluations:?} ({:.0} s)",
        started.elapsed().as_secs_f64()
    );
    // The schedule handed whole episodes to the policy, and they were relabelled: every
    // driven step is a label (a planner's answer or a relabelled state).
    assert!(policy_steps >= 200, "no policy episode in auto mode");
    let rt = tokio::runtime::Runtime::new().unwrap();
    let until = Instant::now() + Duration::from_secs(120);
    loop {
        let st = rt.block_on(async {
            let c = daemon.client().await;
            let st = c.agent("apex").status().await.expect("status");
            c.close().await.ok();
            st
        });
        if st.policy_labels >= driven as u64 * 200 {
            break;
        }
        assert!(Instant::now() < until, "labels missing: {st:?}");
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(
        best > -400.0,
        "the policy alone scores {best:.1} after {driven} episodes, want > -400"
    );
    assert!(daemon
        .terminate(Duration::from_secs(60))
        .is_some_and(|s| s.success()));
}
