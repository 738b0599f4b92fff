//! A plain Zenoh peer session to a daemon: raw queries (to see exactly what the daemon
//! answers, error replies included) and its event stream, without the client library's
//! retries.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use foresight_proto::{decode, ErrorReply, Event, Keys, Message};
use zenoh::Wait;

/// A Zenoh peer connected to one daemon.
pub struct Peer {
    /// The session.
    pub session: zenoh::Session,
    /// Keys under the default prefix.
    pub keys: Keys,
}

impl Peer {
    /// Connects (multicast scouting off, listening on nothing) and waits until the daemon
    /// answers its admin queryable.
    pub fn connect(endpoint: &str) -> Self {
        let mut c = zenoh::Config::default();
        c.insert_json5("mode", "\"peer\"").unwrap();
        c.insert_json5("connect/endpoints", &format!("[\"{endpoint}\"]"))
            .unwrap();
        c.insert_json5("listen/endpoints", "[]").unwrap();
        c.insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        let session = zenoh::open(c).wait().expect("zenoh session");
        let peer = Self {
            session,
            keys: Keys::new("foresight").unwrap(),
        };
        let until = Instant::now() + Duration::from_secs(30);
        loop {
            let key = peer.keys.admin_agents();
            if peer
                .raw(&key, Vec::new(), Duration::from_millis(300))
                .is_some()
            {
                return peer;
            }
            assert!(
                Instant::now() < until,
                "daemon at {endpoint} never answered"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// One query: `Some(Ok(bytes))`, `Some(Err(error reply))` or `None` (no answer,
    /// Zenoh's own "Timeout" included).
    pub fn raw(
        &self,
        key: &str,
        payload: Vec<u8>,
        timeout: Duration,
    ) -> Option<Result<Vec<u8>, ErrorReply>> {
        let mut get = self.session.get(key).timeout(timeout);
        if !payload.is_empty() {
            get = get.payload(payload);
        }
        let replies = get.wait().ok()?;
        let reply = replies.recv().ok()?;
        Some(match reply.result() {
            Ok(s) => Ok(s.payload().to_bytes().into_owned()),
            Err(e) => {
                let bytes = e.payload().to_bytes();
                // No daemon answered (a test killed it with the query in flight), as the
                // client library reads it.
                if foresight_client::is_zenoh_timeout(&bytes) {
                    return None;
                }
                Err(decode(&bytes).unwrap_or_else(|_| {
                    panic!(
                        "{key}: not an ErrorReply: {:?} (no answer within {timeout:?}?)",
                        String::from_utf8_lossy(&bytes)
                    )
                }))
            }
        })
    }

    /// A query decoded as `M`; `None` without an answer.
    pub fn query<M: Message>(
        &self,
        key: &str,
        payload: Vec<u8>,
        timeout: Duration,
    ) -> Option<Result<M, ErrorReply>> {
        self.raw(key, payload, timeout)
            .map(|r| r.map(|b| decode(&b).expect("reply decodes")))
    }

    /// The status of an agent (panics without an answer).
    pub fn status(&self, agent: &str) -> foresight_proto::AgentStatus {
        self.query(
            &self.keys.status(agent),
            Vec::new(),
            Duration::from_secs(10),
        )
        .expect("status answered")
        .expect("status ok")
    }

    /// Collects the events of `agent` from now on.
    pub fn events(&self, agent: &str) -> Events {
        let store = Arc::new(Mutex::new(Vec::new()));
        let s2 = store.clone();
        let sub = self
            .session
            .declare_subscriber(self.keys.events(agent))
            .callback(move |sample| {
                if let Ok(ev) = decode::<Event>(&sample.payload().to_bytes()) {
                    s2.lock().unwrap().push(ev);
                }
            })
            .wait()
            .expect("subscriber");
        Events { store, _sub: sub }
    }

    /// Closes the session.
    pub fn close(self) {
        let _ = self.session.close().wait();
    }
}

/// Events received so far.
pub struct Events {
    store: Arc<Mutex<Vec<Event>>>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Events {
    /// A copy of the events received.
    pub fn all(&self) -> Vec<Event> {
        self.store.lock().unwrap().clone()
    }

    /// Waits until an event satisfies `pred`, for at most `patience`.
    pub fn wait_for(&self, patience: Duration, pred: impl Fn(&Event) -> bool) -> Option<Event> {
        let until = Instant::now() + patience;
        loop {
            if let Some(e) = self.all().into_iter().find(|e| pred(e)) {
                return Some(e);
            }
            if Instant::now() >= until {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}
