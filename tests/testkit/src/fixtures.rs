//! Configurations, data and directories for tests.

use std::path::PathBuf;

use foresight_proto::{encode, Transition, TransitionBatch};

/// A fresh directory under the system's temporary directory, named after `what`, the
/// process and a random number (tests remove it when they pass).
pub fn temp_dir(what: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "foresight-{what}-{}-{}",
        std::process::id(),
        rand::random::<u32>()
    ));
    std::fs::create_dir_all(&dir).expect("create a temporary directory");
    dir
}

/// A daemon config with one ground-truth pendulum agent planned by random shooting.
pub fn pendulum_config(budget: u32) -> String {
    format!(
        r#"
[[agents]]
name = "pendulum"
env = "pendulum"
seed = 1
planner = {{ kind = "random_shooting", budget = {budget}, horizon = 30 }}
"#
    )
}

/// A deterministic pendulum-shaped transition (observation 3, action 1) for
/// `(episode, step)`.
pub fn transition(episode: u64, step: u32) -> Transition {
    let th = (episode as f32 * 0.37 + step as f32 * 0.05).sin() * 3.0;
    let thdot = ((episode * 31 + step as u64) % 17) as f32 * 0.5 - 4.0;
    let u = ((episode * 7 + step as u64 * 3) % 11) as f32 / 2.5 - 2.0;
    let th2 = th + 0.05 * thdot;
    let thdot2 = thdot + 0.05 * (3.0 * th.sin() * 5.0 + 3.0 * u);
    Transition {
        episode,
        step,
        observation: vec![th.cos(), th.sin(), thdot],
        action: vec![u],
        reward: -(th * th + 0.1 * thdot * thdot),
        next_observation: vec![th2.cos(), th2.sin(), thdot2],
        terminated: false,
        truncated: false,
    }
}

/// `ts` encoded as one `TransitionBatch` (an ingest payload).
pub fn batch(ts: Vec<Transition>) -> Vec<u8> {
    encode(&TransitionBatch::new(ts))
}

/// Copies directory `from` into `to`, recursively (a crashed daemon's data, kept as it
/// was before a restart changes it).
pub fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).expect("create the copy's directory");
    for e in std::fs::read_dir(from).expect("read the directory") {
        let e = e.expect("directory entry");
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).expect("copy a file");
        }
    }
}

/// One step of xorshift64 over `state` (kill moments; not for statistics).
pub fn xorshift(state: &mut u64) -> u64 {
    *state ^= *state << 13;
    *state ^= *state >> 7;
    *state ^= *state << 17;
    *state
}

/// The seed of a test's kill moments: `$FORESIGHT_KILL_SEED`, else the clock (a new
/// interleaving every run). Printed, so that a failing run can be repeated with it.
pub fn kill_seed() -> u64 {
    let seed = std::env::var("FORESIGHT_KILL_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(1, |d| d.as_nanos() as u64)
        })
        | 1;
    eprintln!("kill moments from seed {seed} (FORESIGHT_KILL_SEED={seed} repeats them)");
    seed
}
