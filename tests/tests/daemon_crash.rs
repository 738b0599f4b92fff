//! Crash safety of the real `foresightd`: acknowledged batches are sent while the trainer
//! runs, the daemon is `kill -9`ed at a random moment, restarted on the same data
//! directory, and must come back with every acknowledged transition (count and content)
//! and the last checkpoint it announced. Five kills at different moments, once with one
//! fsync per ingest and one sender, once with group commit and four concurrent senders
//! (whose acknowledgements then share fsyncs).

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use foresight_proto::{EventKind, IngestAck, ModelSpec, Transition};
use foresight_server::store::ReplayStore;
use foresight_server::trainer;
use foresight_testkit::{
    batch, copy_dir, free_port, kill_seed, transition, xorshift, Daemon, Peer,
};

const AGENT: &str = r#"
trainer_nice = 0
compute_threads = 1
[[agents]]
name = "crash"
env = "pendulum"
seed = 3
model = { ensemble = { members = 3, hidden_layers = 2, hidden_width = 48, particles = 4 } }
planner = { kind = "random_shooting", budget = 50, horizon = 10 }
training = { every_transitions = 48, epochs = 8, patience = 3 }
"#;

#[test]
fn kill_9_while_training_loses_nothing_acknowledged() {
    crash_run("[store]\nfsync = \"always\"\n", 1);
}

#[test]
fn kill_9_with_group_commit_loses_nothing_acknowledged() {
    crash_run(
        "[store]\nfsync = \"group\"\ngroup_commit_window_us = 300\n",
        4,
    );
}

/// Five kill-and-restart rounds with the `[store]` table `store` and `senders` threads
/// streaming acknowledged batches.
fn crash_run(store: &str, senders: u64) {
    // `[store]` must come after the top-level keys and before `[[agents]]`.
    let (top, agents) = AGENT.split_at(AGENT.find("[[agents]]").unwrap());
    let config = format!("{top}{store}{agents}");
    let config = config.as_str();
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let mut acked: HashMap<(u64, u32), Transition> = HashMap::new();
    let mut last_checkpoint = 0u64;
    let mut seed = kill_seed();
    let mut next_episode = 0u64;
    let mut kill_delays = Vec::new();
    for rep in 0..5u32 {
        let mut daemon = Daemon::start(config, &data, free_port());
        let peer = Peer::connect(&daemon.endpoint);
        let events = peer.events("crash");
        // Everything acknowledged before, and the last announced checkpoint, survived.
        let st = peer.status("crash");
        assert!(
            st.transitions >= acked.len() as u64,
            "rep {rep}: {} stored after restart, {} were acknowledged",
            st.transitions,
            acked.len()
        );
        assert!(
            st.model_version >= last_checkpoint,
            "rep {rep}: model v{} served after restart, v{last_checkpoint} was checkpointed",
            st.model_version
        );
        // Stream acknowledged batches from other threads while training runs (sender `j`
        // uses the episodes `first + j`, `first + j + senders`, …).
        let stop = Arc::new(AtomicBool::new(false));
        let new_acked = Arc::new(Mutex::new(Vec::<Transition>::new()));
        let sender_threads: Vec<_> = (0..senders)
            .map(|j| {
                let (stop, new_acked) = (stop.clone(), new_acked.clone());
                let key = peer.keys.ingest("crash");
                let session = peer.session.clone();
                let first_episode = next_episode + j;
                std::thread::spawn(move || {
                    let peer = Peer {
                        session,
                        keys: foresight_proto::Keys::new("foresight").unwrap(),
                    };
                    let mut ep = first_episode;
                    while !stop.load(Ordering::Acquire) {
                        let ts: Vec<Transition> = (0..16).map(|s| transition(ep, s)).collect();
                        match peer.query::<IngestAck>(
                            &key,
                            batch(ts.clone()),
                            // Generous: a loaded machine's disk can stall an fsync.
                            Duration::from_secs(20),
                        ) {
                            Some(Ok(ack)) => {
                                assert_eq!(ack.accepted + ack.duplicates, 16);
                                new_acked.lock().unwrap().extend(ts);
                            }
                            Some(Err(e)) => panic!("ingest rejected: {e:?}"),
                            None => break, // the daemon died under us
                        }
                        ep += senders;
                    }
                    ep
                })
            })
            .collect();
        // Wait until a training job runs, then kill at a random moment of it (or of the
        // next ones: the delay spans several jobs and checkpoint writes).
        let until = Instant::now() + Duration::from_secs(60);
        while !peer.status("crash").training {
            assert!(
                Instant::now() < until,
                "rep {rep}: the trainer never started"
            );
            std::thread::sleep(Duration::from_millis(2));
        }
        let delay = Duration::from_micros(xorshift(&mut seed) % 1_500_000);
        kill_delays.push(delay);
        std::thread::sleep(delay);
        daemon.kill();
        stop.store(true, Ordering::Release);
        for t in sender_threads {
            next_episode = next_episode.max(t.join().unwrap() + 1);
        }
        for t in new_acked.lock().unwrap().drain(..) {
            acked.insert((t.episode, t.step), t);
        }
        if let Some(v) = events
            .all()
            .iter()
            .filter(|e| e.kind == EventKind::CheckpointWritten)
            .map(|e| e.model_version)
            .max()
        {
            last_checkpoint = last_checkpoint.max(v);
        }
        drop(events);
        peer.close();

        // Content check on a copy of the crashed directory (the daemon does its own
        // recovery on the original when it restarts).
        let copy = tmp.path().join(format!("copy-{rep}"));
        copy_dir(&data, &copy);
        let agent_dir = copy.join("agents").join("crash");
        let (store, _) = ReplayStore::open(&agent_dir, u64::MAX).unwrap();
        let stored: HashMap<(u64, u32), &Transition> = store
            .transitions()
            .iter()
            .map(|t| ((t.episode, t.step), t))
            .collect();
        for (k, t) in &acked {
            assert_eq!(
                stored.get(k).copied(),
                Some(t),
                "rep {rep}: transition {k:?} lost or changed"
            );
        }
        let spec = foresight_server::agent::read_spec(&agent_dir).unwrap();
        let ModelSpec::Ensemble(ens) = &spec.model else {
            panic!("ensemble spec")
        };
        let (model, _) = trainer::load_checkpoint(&agent_dir.join(trainer::MODEL_DIR), &spec, ens);
        let on_disk = model.map(|m| m.version()).unwrap_or(0);
        assert!(
            on_disk >= last_checkpoint,
            "rep {rep}: checkpoint v{on_disk} on disk, v{last_checkpoint} was announced"
        );
        eprintln!(
            "rep {rep}: killed {delay:?} into training; {} acknowledged, {} stored, checkpoint v{on_disk}",
            acked.len(),
            store.len()
        );
    }
    // A last restart, then a graceful stop: everything is still there.
    let mut daemon = Daemon::start(config, &data, free_port());
    let peer = Peer::connect(&daemon.endpoint);
    let st = peer.status("crash");
    assert!(st.transitions >= acked.len() as u64);
    assert!(st.model_version >= last_checkpoint);
    assert!(last_checkpoint > 0, "no checkpoint was ever announced");
    peer.close();
    assert!(
        daemon
            .terminate(Duration::from_secs(30))
            .is_some_and(|s| s.success()),
        "graceful stop"
    );
    let (store, rec) = ReplayStore::open(&data.join("agents").join("crash"), u64::MAX).unwrap();
    assert!(
        rec.problem.is_none(),
        "a graceful stop leaves a clean log: {rec:?}"
    );
    let stored: HashMap<(u64, u32), &Transition> = store
        .transitions()
        .iter()
        .map(|t| ((t.episode, t.step), t))
        .collect();
    assert!(acked.iter().all(|(k, t)| stored.get(k).copied() == Some(t)));
    eprintln!("kill delays: {kill_delays:?}");
}
