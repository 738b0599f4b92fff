//! The Zenoh service: queryables, the compute pool, agent lifecycle.
//!
//! One queryable on `<prefix>/**` serves every key: each agent's leaves (`act`, `ingest`,
//! `status`, `config`) and the admin keys. A query for an agent that does not exist gets an
//! `unknown_agent` error, a key that is no leaf gets `decode`, never silence; an agent
//! created at run time is served from the moment it exists, with no declaration race.
//! Zenoh's callback threads only look at the key and hand the query to a pool: `act` to the
//! compute pool (planning) through a [`fair::FairQueue`] (least recently served agent
//! first), everything else to the I/O pool (fsync, status, admin). Replies are sent from
//! the pool thread — except an `ingest`'s, which is sent once the `fsync` covering its batch
//! has returned, by the thread that ran that `fsync` (group commit:
//! [`crate::store::SharedStore`]).
//!
//! Every spec entering the daemon — created, patched, or loaded from the data directory at
//! start — is priced ([`crate::resources`]) and checked against `[limits]`; a persisted
//! spec over them is not loaded (an `agent_refused` event says why) and the other agents
//! are served.

pub mod config;
pub mod fair;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use foresight_proto::{
    decode, encode, keys::check_agent_name, validate, AgentList, AgentSpec, ConfigPatch,
    DeleteAgent, ErrorCode, Event, EventKind, Keys, ProtoError, TransitionBatch, PROTOCOL_VERSION,
};
use zenoh::Wait;

use crate::affinity::Placement;
use crate::agent::{read_spec, resolve_spec, Agent, Hosting, SPEC_FILE};
use crate::episodes::EpisodeCap;
use crate::fsutil::{unix_ms, write_atomic};
use crate::resources::Limits;
use crate::store::StoreConfig;
use crate::trainer::TrainerOptions;
pub use config::{DaemonConfig, Mode};
use fair::FairQueue;

/// How long a problem found at start waits for a subscriber of the agent's events before
/// it is published anyway.
pub const STARTUP_EVENT_PATIENCE: Duration = Duration::from_secs(10);

/// A running daemon.
pub struct Daemon {
    inner: Arc<Inner>,
    session: zenoh::Session,
    queryable: Option<zenoh::query::Queryable<()>>,
    subscriber: Option<zenoh::pubsub::Subscriber<()>>,
}

struct Inner {
    keys: Keys,
    /// This daemon's name among several (`DaemonConfig::instance`).
    instance: Option<String>,
    agents: RwLock<BTreeMap<String, Arc<Agent>>>,
    data_dir: PathBuf,
    compute: rayon::ThreadPool,
    fair: FairQueue,
    /// Steps priced above `limits.heavy_step_flops`, at `heavy_nice`.
    heavy: rayon::ThreadPool,
    heavy_fair: FairQueue,
    io: rayon::ThreadPool,
    session: zenoh::Session,
    inflight_acts: AtomicUsize,
    inflight: AtomicUsize,
    max_inflight_acts: usize,
    closing: AtomicBool,
    trainer: TrainerOptions,
    store: StoreConfig,
    limits: Limits,
    episode_cap: Arc<EpisodeCap>,
}

/// Where a spec comes from, for the checks it gets.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Origin {
    /// Created through `admin/agents`.
    Admin,
    /// Loaded at start (persisted, or from the config file).
    Startup,
}

/// The tombstone of a deleted agent in the `agents/` directory `agents` (a file; the
/// start-up scan reads directories only).
fn tombstone_path(agents: &Path, name: &str) -> PathBuf {
    agents.join(format!("{name}.deleted"))
}

/// Directory (under `agents/`) where deleted agents' data is kept.
const DELETED_DIR: &str = ".deleted";

impl Inner {
    fn agent(&self, name: &str) -> Result<Arc<Agent>, ProtoError> {
        self.agents
            .read()
            .expect("agents lock")
            .get(name)
            .cloned()
            .ok_or_else(|| {
                ProtoError::new(
                    ErrorCode::UnknownAgent,
                    format!("no agent named {name:?} is hosted here"),
                )
            })
    }

    fn agent_dir(&self, name: &str) -> PathBuf {
        self.data_dir.join("agents").join(name)
    }

    fn publish(&self, ev: Event) {
        let agent = ev.agent.clone();
        if let Err(e) = self
            .session
            .put(self.keys.events(&agent), encode(&ev))
            .wait()
        {
            tracing::warn!(agent, error = %e, "could not publish event");
        }
    }

    /// Publishes an event produced before anyone could subscribe (a problem found while
    /// loading an agent at start): a background thread waits up to
    /// [`STARTUP_EVENT_PATIENCE`] for a matching subscriber, then publishes.
    fn publish_patiently(&self, ev: Event) {
        let session = self.session.clone();
        let key = self.keys.events(&ev.agent);
        let spawned = std::thread::Builder::new()
            .name("foresight-startup-event".into())
            .spawn(move || {
                let Ok(publisher) = session.declare_publisher(key.clone()).wait() else {
                    return;
                };
                let until = Instant::now() + STARTUP_EVENT_PATIENCE;
                while Instant::now() < until
                    && !publisher
                        .matching_status()
                        .wait()
                        .map(|m| m.matching())
                        .unwrap_or(false)
                {
                    std::thread::sleep(Duration::from_millis(20));
                }
                if let Err(e) = publisher.put(encode(&ev)).wait() {
                    tracing::warn!(key, error = %e, "could not publish startup event");
                }
                let _ = publisher.undeclare().wait();
            });
        if let Err(e) = spawned {
            tracing::warn!(error = %e, "could not start the startup-event thread");
        }
    }

    /// The event sink of an agent: publishes on its events key.
    fn sink(self: &Arc<Self>) -> crate::agent::EventSink {
        let weak = Arc::downgrade(self);
        Arc::new(move |ev: Event| {
            if let Some(inner) = weak.upgrade() {
                inner.publish(ev);
            }
        })
    }

    /// Opens an agent and registers it. Fails if the name is taken, the daemon hosts
    /// `max_agents` already, or the spec is over the limits.
    fn add_agent(
        self: &Arc<Self>,
        spec: AgentSpec,
        origin: Origin,
    ) -> Result<Arc<Agent>, ProtoError> {
        check_agent_name(&spec.name)?;
        let name = spec.name.clone();
        {
            let map = self.agents.read().expect("agents lock");
            if map.contains_key(&name) {
                return Err(ProtoError::new(
                    ErrorCode::AgentExists,
                    format!("an agent named {name:?} exists already"),
                ));
            }
            if map.len() >= self.limits.max_agents as usize {
                return Err(ProtoError::new(
                    ErrorCode::OverLimit,
                    format!(
                        "the daemon hosts {} agents, limits.max_agents = {}",
                        map.len(),
                        self.limits.max_agents
                    ),
                ));
            }
        }
        // Price the spec before anything is allocated or written for it.
        self.limits.check_spec(&resolve_spec(spec.clone())?)?;
        if origin == Origin::Admin {
            // A new agent of a deleted one's name starts afresh.
            let _ = std::fs::remove_file(self.tombstone(&name));
        }
        let hosting = Hosting {
            store: self.store,
            max_live_episodes: self.limits.max_live_episodes,
            episode_cap: self.episode_cap.clone(),
        };
        let (agent, recovery) = Agent::open(spec, &self.agent_dir(&name), hosting)?;
        let agent = Arc::new(agent);
        {
            let mut map = self.agents.write().expect("agents lock");
            if map.contains_key(&name) {
                return Err(ProtoError::new(
                    ErrorCode::AgentExists,
                    format!("an agent named {name:?} exists already"),
                ));
            }
            map.insert(name.clone(), agent.clone());
        }
        let _ = recovery;
        // Startup problems (repaired log, quarantined checkpoint) were queued as events.
        for ev in agent.set_event_sink(self.sink()) {
            self.publish_patiently(ev);
        }
        agent.start_training(self.trainer);
        tracing::info!(agent = %name, transitions = agent.status().transitions, "agent loaded");
        Ok(agent)
    }

    fn handle_act(
        &self,
        agent: &str,
        payload: &[u8],
        received: Instant,
    ) -> Result<Vec<u8>, ProtoError> {
        let agent = self.agent(agent)?;
        let req = decode(payload)?;
        Ok(encode(&agent.act(&req, received)?))
    }

    /// The policy's answer to an act query that the full compute pool cannot take, for an
    /// agent with a policy (`None` otherwise).
    fn reflex(
        &self,
        agent: &str,
        query: &zenoh::query::Query,
        received: Instant,
    ) -> Option<Result<Vec<u8>, ProtoError>> {
        let agent = self.agent(agent).ok()?;
        let payload = query
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        let req: foresight_proto::ActRequest = match decode(&payload) {
            Ok(r) => r,
            Err(e) => return Some(Err(e)),
        };
        agent.reflex(&req, received).map(|r| r.map(|x| encode(&x)))
    }

    /// Stores a batch; `done` gets the encoded acknowledgement once it is on disk.
    fn handle_ingest(
        &self,
        agent: &str,
        payload: &[u8],
        done: impl FnOnce(Result<Vec<u8>, ProtoError>) + Send + 'static,
    ) {
        let parsed = self
            .agent(agent)
            .and_then(|a| Ok((a, decode::<TransitionBatch>(payload)?)));
        match parsed {
            Ok((agent, batch)) => agent.ingest_then(&batch, move |r| done(r.map(|a| encode(&a)))),
            Err(e) => done(Err(e)),
        }
    }

    fn handle_status(&self, agent: &str, payload: &[u8]) -> Result<Vec<u8>, ProtoError> {
        let a = self.agent(agent)?;
        if !payload.is_empty() {
            return Err(ProtoError::new(
                ErrorCode::Decode,
                format!("status takes an empty payload, got {} bytes", payload.len()),
            ));
        }
        Ok(encode(&a.status()))
    }

    fn handle_config(&self, agent: &str, payload: &[u8]) -> Result<Vec<u8>, ProtoError> {
        let a = self.agent(agent)?;
        if payload.is_empty() {
            return Ok(encode(a.spec().as_ref()));
        }
        let patch: ConfigPatch = decode(payload)?;
        // Price the patched spec before the agent applies it.
        self.limits
            .check_spec(&validate::config_patch(&a.spec(), &patch)?)?;
        let spec = a.reconfigure(&patch)?;
        a.emit(EventKind::ConfigChanged, format!("{patch:?}"));
        Ok(encode(&spec))
    }

    fn handle_admin(self: &Arc<Self>, payload: &[u8]) -> Result<Vec<u8>, ProtoError> {
        if payload.is_empty() {
            return Ok(encode(&self.agent_list()));
        }
        let spec: AgentSpec = decode(payload)?;
        let agent = self.add_agent(spec, Origin::Admin)?;
        let spec = agent.spec();
        agent.emit(EventKind::AgentCreated, "created through admin".into());
        Ok(encode(spec.as_ref()))
    }

    /// Marks a deleted agent's name so that an agent of the daemon's config file with that
    /// name is not created again at the next start.
    fn tombstone(&self, name: &str) -> PathBuf {
        tombstone_path(&self.data_dir.join("agents"), name)
    }

    /// Deletes an agent: unregistered first (new queries get `unknown_agent`), its queries
    /// in flight finish, its trainer stops, its log is flushed; then its data directory is
    /// removed or moved aside and the deletion is persisted.
    fn handle_delete(&self, payload: &[u8]) -> Result<Vec<u8>, ProtoError> {
        let req: DeleteAgent = decode(payload)?;
        check_agent_name(&req.name)?;
        let agent = self
            .agents
            .write()
            .expect("agents lock")
            .remove(&req.name)
            .ok_or_else(|| {
                ProtoError::new(
                    ErrorCode::UnknownAgent,
                    format!("no agent named {:?} is hosted here", req.name),
                )
            })?;
        agent.emit(
            EventKind::AgentDeleted,
            format!(
                "deleted through admin (data {})",
                if req.remove_data { "removed" } else { "kept" }
            ),
        );
        for p in agent.shutdown(Duration::from_secs(10)) {
            tracing::warn!(agent = %req.name, "while deleting: {p}");
        }
        let dir = self.agent_dir(&req.name);
        let storage = |e: std::io::Error| {
            ProtoError::new(
                ErrorCode::Storage,
                format!(
                    "agent {} is deleted, but its data directory {}: {e}",
                    req.name,
                    dir.display()
                ),
            )
        };
        write_atomic(&self.tombstone(&req.name), b"").map_err(storage)?;
        if req.remove_data {
            std::fs::remove_dir_all(&dir).map_err(storage)?;
        } else {
            let aside = self.data_dir.join("agents").join(DELETED_DIR);
            std::fs::create_dir_all(&aside).map_err(storage)?;
            let ms = unix_ms();
            std::fs::rename(&dir, aside.join(format!("{}-{ms}", req.name))).map_err(storage)?;
        }
        tracing::info!(agent = %req.name, remove_data = req.remove_data, "agent deleted");
        Ok(encode(&self.agent_list()))
    }

    fn agent_list(&self) -> AgentList {
        AgentList {
            version: PROTOCOL_VERSION,
            agents: self
                .agents
                .read()
                .expect("agents lock")
                .keys()
                .cloned()
                .collect(),
        }
    }

    fn dispatch(self: &Arc<Self>, query: zenoh::query::Query, received: Instant) {
        let key = query.key_expr().as_str().to_string();
        let payload = query
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        let result = if self.closing.load(Ordering::Acquire) {
            Err(ProtoError::new(
                ErrorCode::Unavailable,
                "the daemon is shutting down",
            ))
        } else if self
            .instance
            .as_ref()
            .is_some_and(|i| key == self.keys.admin_daemon_agents(i))
        {
            self.handle_admin(&payload)
        } else if key == self.keys.admin_agents() {
            match &self.instance {
                Some(i) if !payload.is_empty() => Err(ProtoError::new(
                    ErrorCode::InvalidSpec,
                    format!(
                        "several daemons serve {key}, so agents are created on one of them: \
                         this is daemon {i:?}, create through {}",
                        self.keys.admin_daemon_agents(i)
                    ),
                )),
                _ => self.handle_admin(&payload),
            }
        } else if key == self.keys.admin_delete() {
            self.handle_delete(&payload)
        } else {
            match self.keys.parse_agent_key(&key) {
                Some((agent, "act")) => self.handle_act(agent, &payload, received),
                Some((agent, "ingest")) => {
                    // Acknowledged only once on disk: the reply is sent by whoever completes
                    // the fsync covering the batch (maybe another ingest's thread).
                    let k = key.clone();
                    return self.handle_ingest(agent, &payload, move |r| send_reply(&query, &k, r));
                }
                Some((agent, "status")) => self.handle_status(agent, &payload),
                Some((agent, "config")) => self.handle_config(agent, &payload),
                Some((agent, leaf)) if matches!(leaf, "transitions" | "events") => {
                    Err(ProtoError::new(
                        ErrorCode::Decode,
                        format!(
                            "{key} is not queryable: agent {agent:?}'s {leaf} are published, not queried"
                        ),
                    ))
                }
                _ => Err(ProtoError::new(
                    ErrorCode::Decode,
                    format!(
                        "no such key {key}: the daemon answers <prefix>/agents/<agent>/{{act,ingest,status,config}}, \
                         <prefix>/admin/agents and <prefix>/admin/delete"
                    ),
                )),
            }
        };
        send_reply(&query, &key, result);
    }
}

/// Sends a query's reply: the bytes, or the error as an `ErrorReply`.
fn send_reply(query: &zenoh::query::Query, key: &str, result: Result<Vec<u8>, ProtoError>) {
    let sent = match result {
        Ok(bytes) => query.reply(query.key_expr().clone(), bytes).wait(),
        Err(e) => {
            tracing::debug!(key, code = e.code.name(), "rejected: {}", e.message);
            query.reply_err(encode(&e.to_reply())).wait()
        }
    };
    if let Err(e) = sent {
        tracing::warn!(key, error = %e, "could not send reply");
    }
}

/// Counts a job in flight for as long as it lives.
struct InflightGuard<'a>(&'a AtomicUsize);
impl Drop for InflightGuard<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Daemon {
    /// Opens the Zenoh session, loads the agents (persisted ones from the data directory,
    /// then those of the config not persisted yet) and declares the queryables.
    pub async fn start(cfg: DaemonConfig) -> anyhow::Result<Self> {
        let keys = Keys::new(&cfg.prefix)?;
        if let Some(i) = &cfg.instance {
            check_agent_name(i).map_err(|e| anyhow::anyhow!("instance {i:?}: {}", e.message))?;
        }
        let threads = cfg.planning_threads();
        let placement = (cfg.pin_cores && cfg.compute_threads == 0)
            .then(|| Placement::for_process(cfg.training_cores))
            .flatten();
        if let Some(p) = placement {
            p.apply();
            tracing::info!(serving = ?p.serving, training = ?p.training, "threads pinned");
        }
        // The pools are created on the serving CPUs now and inherit them.
        let compute = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("foresight-plan-{i}"))
            .build()?;
        let heavy_opts = TrainerOptions {
            nice: cfg.heavy_nice,
            sched_idle: false,
            cpus: None,
        };
        let heavy = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("foresight-plan-heavy-{i}"))
            .start_handler(move |_| crate::trainer::lower_priority(heavy_opts))
            .build()?;
        let io = rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.io_threads.max(1))
            .thread_name(|i| format!("foresight-io-{i}"))
            .build()?;
        std::fs::create_dir_all(cfg.data_dir.join("agents"))?;
        let session = zenoh::open(cfg.zenoh()?)
            .await
            .map_err(|e| anyhow::anyhow!("cannot open the Zenoh session: {e}"))?;
        let inner = Arc::new(Inner {
            keys: keys.clone(),
            instance: cfg.instance.clone(),
            agents: RwLock::new(BTreeMap::new()),
            data_dir: cfg.data_dir.clone(),
            compute,
            fair: FairQueue::default(),
            heavy,
            heavy_fair: FairQueue::default(),
            io,
            session: session.clone(),
            inflight_acts: AtomicUsize::new(0),
            inflight: AtomicUsize::new(0),
            max_inflight_acts: cfg.max_inflight_acts.max(1),
            closing: AtomicBool::new(false),
            trainer: TrainerOptions {
                nice: cfg.trainer_nice,
                sched_idle: cfg.trainer_sched_idle,
                cpus: placement.map(|p| p.training),
            },
            store: cfg.store,
            limits: Limits {
                planning_threads: threads as u32,
                ..cfg.limits
            },
            episode_cap: EpisodeCap::new(cfg.limits.max_live_episodes_total),
        });
        let (specs, quarantined) = startup_specs(&cfg)?;
        for spec in specs {
            let name = spec.name.clone();
            // One agent that cannot be served (over the limits, a spec that no longer
            // validates) must not keep the others from being served: refuse it, say why.
            if let Err(e) = inner.add_agent(spec, Origin::Startup) {
                let msg = format!("agent {name} was not loaded: {e}");
                tracing::error!("{msg}");
                inner.publish_patiently(Event {
                    version: PROTOCOL_VERSION,
                    agent: name,
                    seq: 0,
                    unix_ms: unix_ms(),
                    kind: EventKind::AgentRefused,
                    model_version: 0,
                    message: msg,
                });
            }
        }

        for (agent, msg) in quarantined {
            let model_version = inner.agent(&agent).map(|a| a.model_version()).unwrap_or(0);
            inner.publish_patiently(Event {
                version: PROTOCOL_VERSION,
                agent,
                seq: 0,
                unix_ms: unix_ms(),
                kind: EventKind::StoreQuarantined,
                model_version,
                message: msg,
            });
        }

        let inner2 = inner.clone();
        let key = keys.everything();
        let queryable = session
            .declare_queryable(key.clone())
            .callback(move |query| {
                let received = Instant::now();
                let inner = inner2.clone();
                let act_of = inner
                    .keys
                    .parse_agent_key(query.key_expr().as_str())
                    .and_then(|(agent, leaf)| (leaf == "act").then(|| agent.to_string()));
                if act_of.is_some() {
                    let n = inner.inflight_acts.fetch_add(1, Ordering::AcqRel);
                    if n >= inner.max_inflight_acts {
                        inner.inflight_acts.fetch_sub(1, Ordering::AcqRel);
                        // Policy reflex: an agent with a policy answers from it (microseconds,
                        // on this thread) instead of refusing.
                        if let Some(r) = act_of
                            .as_deref()
                            .and_then(|a| inner.reflex(a, &query, received))
                        {
                            send_reply(&query, query.key_expr().as_str(), r);
                            return;
                        }
                        let e = ProtoError::new(
                            ErrorCode::Unavailable,
                            format!("{n} act queries are in flight; retry later"),
                        );
                        let _ = query.reply_err(encode(&e.to_reply())).wait();
                        return;
                    }
                }
                inner.inflight.fetch_add(1, Ordering::AcqRel);
                let job_inner = inner.clone();
                let is_act = act_of.is_some();
                let job = move || {
                    let _all = InflightGuard(&job_inner.inflight);
                    let _acts = is_act.then(|| InflightGuard(&job_inner.inflight_acts));
                    job_inner.dispatch(query, received);
                };
                match act_of {
                    Some(agent) => {
                        let heavy = inner
                            .agents
                            .read()
                            .expect("agents lock")
                            .get(&agent)
                            .is_some_and(|a| a.step_flops() > inner.limits.heavy_step_flops);
                        if heavy {
                            inner.heavy_fair.spawn(&inner.heavy, &agent, job)
                        } else {
                            inner.fair.spawn(&inner.compute, &agent, job)
                        }
                    }
                    None => inner.io.spawn(job),
                }
            })
            .await
            .map_err(|e| anyhow::anyhow!("cannot declare queryable {key}: {e}"))?;
        let inner2 = inner.clone();
        let subscriber = session
            .declare_subscriber(keys.any_agent("transitions"))
            .callback(move |sample| {
                let inner = inner2.clone();
                let key = sample.key_expr().as_str().to_string();
                let payload = sample.payload().to_bytes().into_owned();
                inner.inflight.fetch_add(1, Ordering::AcqRel);
                let job_inner = inner.clone();
                inner.io.spawn(move || {
                    let _g = InflightGuard(&job_inner.inflight);
                    let Some((agent, _)) = job_inner.keys.parse_agent_key(&key) else {
                        return;
                    };
                    let name = agent.to_string();
                    job_inner.handle_ingest(agent, &payload, move |r| {
                        if let Err(e) = r {
                            tracing::warn!(
                                agent = name,
                                code = e.code.name(),
                                "dropped published transitions: {}",
                                e.message
                            );
                        }
                    });
                });
            })
            .await
            .map_err(|e| anyhow::anyhow!("cannot declare the transitions subscriber: {e}"))?;
        tracing::info!(
            listen = ?cfg.listen,
            connect = ?cfg.connect,
            prefix = %cfg.prefix,
            agents = inner.agents.read().expect("agents lock").len(),
            "foresightd serving"
        );
        Ok(Self {
            inner,
            session,
            queryable: Some(queryable),
            subscriber: Some(subscriber),
        })
    }

    /// The daemon's Zenoh session (for in-process tools such as `foresight bench serve`,
    /// which measures a raw Zenoh round trip on the same session as the daemon's queries).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// Names of the hosted agents.
    pub fn agent_names(&self) -> Vec<String> {
        self.inner
            .agents
            .read()
            .expect("agents lock")
            .keys()
            .cloned()
            .collect()
    }

    /// A hosted agent.
    pub fn agent(&self, name: &str) -> Option<Arc<Agent>> {
        self.inner
            .agents
            .read()
            .expect("agents lock")
            .get(name)
            .cloned()
    }

    /// Stops serving: new queries are refused, the queryables are undeclared, queries in
    /// flight finish (up to `grace`), the training workers stop (a running job may finish
    /// within what is left of `grace`), the replay logs are flushed, a checkpoint of every
    /// served model that has none yet is written, and the session is closed.
    pub async fn shutdown(mut self, grace: Duration) -> anyhow::Result<()> {
        self.inner.closing.store(true, Ordering::Release);
        if let Some(q) = self.queryable.take() {
            let _ = q.undeclare().await;
        }
        if let Some(s) = self.subscriber.take() {
            let _ = s.undeclare().await;
        }
        let until = Instant::now() + grace;
        while self.inner.inflight.load(Ordering::Acquire) > 0 && Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        let agents: Vec<Arc<Agent>> = self
            .inner
            .agents
            .read()
            .expect("agents lock")
            .values()
            .cloned()
            .collect();
        let left = until
            .saturating_duration_since(Instant::now())
            .max(Duration::from_secs(1));
        let stops: Vec<_> = agents
            .into_iter()
            .map(|a| std::thread::spawn(move || a.shutdown(left)))
            .collect();
        for s in stops {
            let _ = s.join();
        }
        self.session
            .close()
            .await
            .map_err(|e| anyhow::anyhow!("closing the Zenoh session: {e}"))?;
        tracing::info!("foresightd stopped");
        Ok(())
    }
}

/// The specs to load at start: every agent persisted in the data directory (its spec there
/// includes run-time changes and wins), then the config's agents that are not persisted.
/// An unreadable `spec.json` is moved aside (`spec.json.quarantine-<unix ms>`) and reported
/// in the second list (agent directory name, message) instead of stopping the daemon.
#[allow(clippy::type_complexity)]
fn startup_specs(cfg: &DaemonConfig) -> anyhow::Result<(Vec<AgentSpec>, Vec<(String, String)>)> {
    let mut specs: BTreeMap<String, AgentSpec> = BTreeMap::new();
    let mut quarantined = Vec::new();
    let dir = cfg.data_dir.join("agents");
    let mut entries: Vec<_> = std::fs::read_dir(&dir)?.filter_map(Result::ok).collect();
    entries.sort_by_key(|e| e.file_name());
    for entry in entries {
        let path: &Path = &entry.path();
        if !path.is_dir() {
            continue;
        }
        match read_spec(path) {
            Ok(spec) => {
                specs.insert(spec.name.clone(), spec);
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => {
                let ms = unix_ms();
                let from = path.join(SPEC_FILE);
                let to = path.join(format!("{SPEC_FILE}.quarantine-{ms}"));
                let moved = std::fs::rename(&from, &to);
                let msg = match moved {
                    Ok(()) => format!(
                        "unreadable agent spec {} ({e}), moved to {}",
                        from.display(),
                        to.display()
                    ),
                    Err(m) => format!(
                        "unreadable agent spec {} ({e}), could not move it: {m}",
                        from.display()
                    ),
                };
                tracing::error!("{msg}");
                quarantined.push((entry.file_name().to_string_lossy().into_owned(), msg));
            }
        }
    }
    for spec in &cfg.agents {
        if tombstone_path(&dir, &spec.name).exists() {
            tracing::info!(agent = %spec.name, "not created from the config: it was deleted");
            continue;
        }
        specs
            .entry(spec.name.clone())
            .or_insert_with(|| spec.clone());
    }
    Ok((specs.into_values().collect(), quarantined))
}
