//! An agent's event stream, as a cheap handle its owner clones into its jobs.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use foresight_proto::{Event, EventKind, PROTOCOL_VERSION};

use crate::fsutil::unix_ms;

/// Where an agent's events go (the service publishes them on the agent's events key).
pub type EventSink = Arc<dyn Fn(Event) + Send + Sync>;

struct Inner {
    agent: String,
    seq: AtomicU64,
    model_version: Box<dyn Fn() -> u64 + Send + Sync>,
    sink: Mutex<Option<EventSink>>,
    queued: Mutex<Vec<Event>>,
}

/// The events of one agent: numbered in order, stamped with the model version served at
/// the time, and queued until a sink is set (so that problems found while opening the
/// agent are delivered once the service listens). Clones share the stream.
#[derive(Clone)]
pub struct Events(Arc<Inner>);

impl Events {
    /// The events of agent `agent`; `model_version` tells the version served now.
    pub fn new(agent: String, model_version: impl Fn() -> u64 + Send + Sync + 'static) -> Self {
        Self(Arc::new(Inner {
            agent,
            seq: AtomicU64::new(0),
            model_version: Box::new(model_version),
            sink: Mutex::new(None),
            queued: Mutex::new(Vec::new()),
        }))
    }

    /// Publishes an event, or queues it until a sink is set.
    pub fn emit(&self, kind: EventKind, message: String) {
        let ev = Event {
            version: PROTOCOL_VERSION,
            agent: self.0.agent.clone(),
            seq: self.0.seq.fetch_add(1, Ordering::Relaxed),
            unix_ms: unix_ms(),
            kind,
            model_version: (self.0.model_version)(),
            message,
        };
        let sink = self.0.sink.lock().expect("sink").clone();
        match sink {
            Some(s) => s(ev),
            None => self.0.queued.lock().expect("events").push(ev),
        }
    }

    /// Sets where events go from now on and returns the events queued until now, for the
    /// caller to deliver.
    pub fn set_sink(&self, sink: EventSink) -> Vec<Event> {
        let mut queued = self.0.queued.lock().expect("events");
        *self.0.sink.lock().expect("sink") = Some(sink);
        std::mem::take(&mut *queued)
    }
}
