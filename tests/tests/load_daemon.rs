//! Load: 8 concurrent simulator clients (each its own Zenoh session, in this process)
//! against one real `foresightd` for 30 s while its trainer refits the ensemble: every
//! query is answered, every acknowledged transition is stored, and the daemon's memory
//! (RSS, sampled every second from /proc) stays bounded.

use std::time::{Duration, Instant};

use foresight_client::runner::{run_episodes, RunOptions};
use foresight_testkit::{free_port, Daemon};

const CLIENTS: u64 = 8;
const DURATION: Duration = Duration::from_secs(30);

const CONFIG: &str = r#"
trainer_nice = 10
[[agents]]
name = "load"
env = "pendulum"
seed = 9
model = { ensemble = { members = 3, hidden_layers = 2, hidden_width = 64, particles = 5 } }
planner = { kind = "icem", budget = 60, horizon = 15 }
training = { every_transitions = 500, epochs = 10, patience = 3 }
"#;

/// Resident set size in kB of the process whose command line mentions `needle`.
fn rss_kb_of(needle: &str) -> Option<u64> {
    for e in std::fs::read_dir("/proc").ok()?.filter_map(Result::ok) {
        let p = e.path();
        let Ok(cmd) = std::fs::read(p.join("cmdline")) else {
            continue;
        };
        let cmd = String::from_utf8_lossy(&cmd);
        if cmd.contains("foresightd") && cmd.contains(needle) {
            let status = std::fs::read_to_string(p.join("status")).ok()?;
            let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
            return line.split_whitespace().nth(1)?.parse().ok();
        }
    }
    None
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eight_simulators_for_30_seconds() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("load-data");
    let mut daemon = Daemon::start(CONFIG, &data, free_port());
    let first = daemon.client().await;
    let needle = data.to_string_lossy().into_owned();

    // RSS sampler.
    let (stop_tx, mut stop_rx) = tokio::sync::oneshot::channel::<()>();
    let sampler = {
        let needle = needle.clone();
        tokio::spawn(async move {
            let mut samples = Vec::new();
            loop {
                if let Some(kb) = rss_kb_of(&needle) {
                    samples.push(kb);
                }
                tokio::select! {
                    _ = &mut stop_rx => break,
                    _ = tokio::time::sleep(Duration::from_secs(1)) => {}
                }
            }
            samples
        })
    };

    let started = Instant::now();
    let mut tasks = Vec::new();
    for c in 0..CLIENTS {
        let cfg = daemon.client_config();
        tasks.push(tokio::spawn(async move {
            let client = foresight_client::Client::connect(&cfg)
                .await
                .expect("connect");
            client
                .wait_for_daemon(Duration::from_secs(30))
                .await
                .expect("daemon");
            let agent = client.agent("load");
            let mut env = foresight_envs::make("pendulum").unwrap();
            let (mut steps, mut episodes, mut round) = (0u64, 0u64, 0u64);
            while started.elapsed() < DURATION {
                let opts = RunOptions {
                    episodes: 1,
                    seed: c * 1000 + round,
                    max_steps: Some(50),
                    batch: 16,
                    episode_base: Some((c << 40) | (round << 8)),
                    ..RunOptions::default()
                };
                let reports = run_episodes(&agent, env.as_mut(), &opts, |_, _| {}, |_| {})
                    .await
                    .unwrap_or_else(|e| panic!("client {c}: a query failed: {e}"));
                steps += reports.iter().map(|r| r.steps as u64).sum::<u64>();
                episodes += reports.len() as u64;
                round += 1;
            }
            client.close().await.ok();
            (steps, episodes)
        }));
    }
    let mut total_steps = 0;
    for (c, t) in tasks.into_iter().enumerate() {
        let (steps, episodes) = t.await.expect("client task");
        eprintln!("client {c}: {episodes} episodes, {steps} steps answered and acknowledged");
        assert!(steps > 0, "client {c} made no progress");
        total_steps += steps;
    }
    let elapsed = started.elapsed();
    let _ = stop_tx.send(());
    let rss = sampler.await.unwrap();

    let st = first.agent("load").status().await.expect("status");
    eprintln!(
        "{total_steps} steps in {elapsed:?} ({:.0} queries/s); status: {} transitions, {} episodes, \
         model v{}, {} trainings, act p50 {} µs p99 {} µs; RSS samples (kB): {rss:?}",
        total_steps as f64 / elapsed.as_secs_f64(),
        st.transitions,
        st.episodes,
        st.model_version,
        st.trainings_done,
        st.act_p50_us,
        st.act_p99_us
    );
    assert_eq!(
        st.transitions, total_steps,
        "every acknowledged transition is stored, exactly once"
    );
    assert!(
        st.acts >= total_steps,
        "every query was answered by the agent"
    );
    assert!(st.trainings_done >= 1, "the trainer ran during the load");
    assert!(st.last_error.is_none(), "no error: {:?}", st.last_error);
    // Memory bounded: under 400 MB, and no growth trend over the second half.
    assert!(rss.len() >= 10, "RSS sampled: {rss:?}");
    let max = *rss.iter().max().unwrap();
    assert!(max < 400 * 1024, "RSS peaked at {max} kB");
    let mid = rss[rss.len() / 2];
    let end = *rss.last().unwrap();
    assert!(
        end <= mid + mid / 4 + 16 * 1024,
        "RSS kept growing: {mid} kB at half time, {end} kB at the end"
    );
    first.close().await.ok();
    assert!(
        daemon
            .terminate(Duration::from_secs(30))
            .is_some_and(|s| s.success()),
        "graceful stop"
    );
}
