//! Recovery of the real `foresightd` from damaged files, each reported as an error event
//! on the agent's events key (and in its status) instead of a crash: a replay log torn in
//! the middle of a record, a flipped byte inside a record, a corrupt checkpoint and an
//! unreadable spec file.

use std::time::Duration;

use foresight_proto::{encode, ActReply, ActRequest, EventKind, IngestAck};
use foresight_server::store::LOG_FILE;
use foresight_server::trainer::{checkpoint_name, CURRENT_FILE, MODEL_DIR};
use foresight_testkit::{batch, free_port, transition, Daemon, Peer};

const CONFIG: &str = r#"
trainer_nice = 0
compute_threads = 1
[[agents]]
name = "rec"
env = "pendulum"
seed = 5
model = { ensemble = { members = 2, hidden_layers = 2, hidden_width = 32, particles = 4 } }
planner = { kind = "random_shooting", budget = 40, horizon = 8 }
training = { every_transitions = 40, epochs = 5 }
"#;

const PATIENCE: Duration = Duration::from_secs(20);

fn act_works(peer: &Peer) {
    let req = ActRequest::new(1, 0, vec![1.0, 0.0, 0.0]);
    let r: ActReply = peer
        .query(&peer.keys.act("rec"), encode(&req), Duration::from_secs(10))
        .expect("act answered")
        .expect("act ok");
    assert_eq!(r.action.len(), 1);
}

#[test]
fn torn_log_flipped_byte_bad_checkpoint_and_spec_are_recovered_with_events() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let dir = data.join("agents").join("rec");
    let log = dir.join(LOG_FILE);

    // 1. 48 transitions, at least one trained model with a checkpoint, clean stop.
    let mut d = Daemon::start(CONFIG, &data, free_port());
    let peer = Peer::connect(&d.endpoint);
    let events = peer.events("rec");
    for ep in 0..3u64 {
        let ts = (0..16).map(|s| transition(ep, s)).collect();
        let ack: IngestAck = peer
            .query(&peer.keys.ingest("rec"), batch(ts), Duration::from_secs(10))
            .unwrap()
            .unwrap();
        assert_eq!(ack.accepted, 16);
    }
    events
        .wait_for(PATIENCE, |e| e.kind == EventKind::CheckpointWritten)
        .expect("a checkpoint is announced");
    let trained = peer.status("rec");
    assert!(trained.model_version >= 1 && trained.trainings_done >= 1);
    assert!(trained.last_train_loss.is_some());
    peer.close();
    assert!(d.terminate(PATIENCE).is_some_and(|s| s.success()));
    let full = std::fs::read(&log).unwrap();
    let rec = full.len() / 48;
    assert_eq!(full.len() % 48, 0, "equal-size records");

    // 2. Torn write: the last record cut in half.
    std::fs::write(&log, &full[..full.len() - rec / 2]).unwrap();
    let mut d = Daemon::start(CONFIG, &data, free_port());
    let peer = Peer::connect(&d.endpoint);
    let events = peer.events("rec");
    let ev = events
        .wait_for(PATIENCE, |e| e.kind == EventKind::StoreRecovered)
        .expect("store_recovered event for the torn log");
    assert!(ev.message.contains("torn"), "{}", ev.message);
    let st = peer.status("rec");
    assert_eq!(st.transitions, 47, "the valid prefix is kept");
    assert!(st.last_error.as_deref().unwrap_or("").contains("torn"));
    assert!(
        st.model_version >= trained.model_version,
        "checkpoint reloaded"
    );
    act_works(&peer);
    peer.close();
    assert!(d.terminate(PATIENCE).is_some_and(|s| s.success()));

    // 3. A flipped byte inside the 10th record.
    let mut bytes = std::fs::read(&log).unwrap();
    assert_eq!(bytes.len(), 47 * rec);
    bytes[9 * rec + 8 + 5] ^= 0x20;
    std::fs::write(&log, &bytes).unwrap();
    let mut d = Daemon::start(CONFIG, &data, free_port());
    let peer = Peer::connect(&d.endpoint);
    let events = peer.events("rec");
    let ev = events
        .wait_for(PATIENCE, |e| e.kind == EventKind::StoreRecovered)
        .expect("store_recovered event for the flipped byte");
    assert!(ev.message.contains("checksum"), "{}", ev.message);
    assert_eq!(
        peer.status("rec").transitions,
        9,
        "records before the damage are kept"
    );
    let quarantined: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(Result::ok)
        .filter(|e| {
            e.file_name()
                .to_string_lossy()
                .starts_with("replay.log.quarantine")
        })
        .collect();
    assert_eq!(quarantined.len(), 2, "both damaged tails are kept aside");
    act_works(&peer);
    peer.close();
    assert!(d.terminate(PATIENCE).is_some_and(|s| s.success()));

    // 4. A corrupt checkpoint: quarantined, the previous one (or none) is used.
    let model_dir = dir.join(MODEL_DIR);
    let current = std::fs::read_to_string(model_dir.join(CURRENT_FILE)).unwrap();
    let current = current.trim();
    let weights = model_dir.join(current).join("model.safetensors");
    let mut w = std::fs::read(&weights).unwrap();
    let n = w.len();
    w[n - 7] ^= 0x01;
    std::fs::write(&weights, &w).unwrap();
    let mut d = Daemon::start(CONFIG, &data, free_port());
    let peer = Peer::connect(&d.endpoint);
    let events = peer.events("rec");
    let ev = events
        .wait_for(PATIENCE, |e| e.kind == EventKind::StoreQuarantined)
        .expect("store_quarantined event for the checkpoint");
    assert!(ev.message.contains(current), "{}", ev.message);
    // (The fallback is the previous checkpoint or an untrained model, which the trainer
    // then retrains from the stored data.)
    assert!(model_dir
        .read_dir()
        .unwrap()
        .filter_map(Result::ok)
        .any(|e| e
            .file_name()
            .to_string_lossy()
            .starts_with(&format!("{current}.quarantine"))));
    act_works(&peer);
    peer.close();
    assert!(d.terminate(PATIENCE).is_some_and(|s| s.success()));
    assert_ne!(checkpoint_name(0), current);

    // 5. An unreadable spec file: moved aside with an event; the agent comes back from
    //    the daemon's config with its data.
    std::fs::write(dir.join("spec.json"), b"{ not json").unwrap();
    let mut d = Daemon::start(CONFIG, &data, free_port());
    let peer = Peer::connect(&d.endpoint);
    let events = peer.events("rec");
    let ev = events
        .wait_for(PATIENCE, |e| e.kind == EventKind::StoreQuarantined)
        .expect("store_quarantined event for the spec");
    assert!(ev.message.contains("spec.json"), "{}", ev.message);
    assert_eq!(peer.status("rec").transitions, 9);
    peer.close();
    assert!(d.terminate(PATIENCE).is_some_and(|s| s.success()));
}
