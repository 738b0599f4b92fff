//! # foresight-client
//!
//! The Rust client of `foresightd`: connect over Zenoh, then query actions, stream
//! transitions, read status and change the configuration of hosted agents.
//!
//! ```no_run
//! # async fn demo() -> Result<(), foresight_client::ClientError> {
//! use foresight_client::{Client, ClientConfig, EpisodeOptions};
//! let client = Client::connect(&ClientConfig::default()).await?;
//! let agent = client.agent("pendulum");
//!
//! // One query.
//! let reply = agent.act(1, 0, vec![1.0, 0.0, 0.0]).await?;
//! println!("torque {:?}", reply.action);
//!
//! // Episodes: numbered for you, transitions streamed in the background.
//! let episodes = agent.episodes(EpisodeOptions::default());
//! let mut ep = episodes.begin();
//! let obs = vec![1.0, 0.0, 0.0];
//! let action = ep.act(&obs).await?.action;
//! let next = vec![0.99, 0.1, 0.5]; // from your simulator or robot
//! ep.record(&obs, &action, -0.1, &next, false, false).await?;
//! ep.end().await?;
//! let stats = episodes.finish().await?; // every transition acknowledged
//! println!("{} transitions stored", stats.acknowledged);
//! # Ok(()) }
//! ```
//!
//! ## Errors
//!
//! Errors are typed ([`ClientError`]): no daemon answered (with the key, the endpoints and
//! how long the client waited), a rejection with the daemon's stable code and message, a
//! reply that did not decode, an invalid configuration, or a Zenoh session failure.
//!
//! ## Recovery
//!
//! Every query of an [`AgentHandle`] and of [`Client`] is retried with exponential backoff
//! while its failure is transient ([`ClientError::is_transient`]: no reply, or the daemon
//! said `unavailable` / `storage`). Before the client has heard from a daemon at all it
//! retries for at most one [`ClientConfig::timeout`], so that a missing daemon is reported
//! quickly; once a daemon has answered, it retries for up to [`ClientConfig::recovery`],
//! which rides through a daemon restart: the Zenoh session reconnects by itself, and the
//! query is answered by the restarted daemon. Where several daemons serve the prefix, the
//! others answer `unknown_agent` while the one hosting an agent is away: once a daemon has
//! served an agent to this client, an [`AgentHandle`]'s `unknown_agent` is retried within
//! the same window too, and after it the error says the agent's daemon is away (a deleted
//! agent is reported after that window as well). Retries are safe: `act` is a pure query,
//! `ingest` is de-duplicated by the daemon on `(episode, step)`, a configuration patch is
//! idempotent, and a repeated agent creation that finds the agent already there returns
//! its spec.

#![warn(missing_docs)]

pub mod episode;
pub mod runner;

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use foresight_proto::{
    decode, encode, ActMode, ActReply, ActRequest, AgentList, AgentSpec, AgentStatus, ConfigPatch,
    DeleteAgent, ErrorCode, ErrorReply, Goal, IngestAck, Keys, Message, Transition,
    TransitionBatch, MAX_BATCH_TRANSITIONS, MAX_PAYLOAD_BYTES, PROTOCOL_VERSION,
};

pub use episode::{Episode, EpisodeOptions, Episodes, IngestStats};

/// Where and how to connect.
///
/// Can be read from a TOML file ([`ClientConfig::load`]):
///
/// ```toml
/// connect = ["tcp/127.0.0.1:7447"]
/// mode = "peer"          # or "client" (through a Zenoh router)
/// prefix = "foresight"
/// timeout_ms = 10000     # per query
/// recovery_ms = 60000    # how long to ride through a daemon restart
/// zenoh_config = "zenoh-client.json5"   # optional: TLS, user/password, … (JSON5)
/// ```
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// Endpoints of the daemon (or a router) to connect to.
    pub connect: Vec<String>,
    /// Zenoh mode of the client session (`peer` or `client`).
    pub mode: String,
    /// Key prefix the daemon serves under.
    pub prefix: String,
    /// How long one query waits for its reply.
    pub timeout: Duration,
    /// How long a query keeps retrying transient failures once a daemon has answered this
    /// client (the patience window for a daemon restart). Zero disables recovery.
    pub recovery: Duration,
    /// A Zenoh configuration file (JSON5) merged under the settings above: TLS certificates,
    /// user/password authentication and any other Zenoh option go there, while `connect`,
    /// `mode`, listening on nothing and multicast scouting off are Foresight's.
    pub zenoh_config: Option<PathBuf>,
}

/// The default daemon endpoint.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// Whether an error reply's payload is Zenoh's own "Timeout", which a `get` receives when
/// no queryable answered within its timeout (not a reply of the daemon's).
pub fn is_zenoh_timeout(payload: &[u8]) -> bool {
    payload == b"Timeout"
}

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            connect: vec![DEFAULT_ENDPOINT.to_string()],
            mode: "peer".to_string(),
            prefix: foresight_proto::keys::DEFAULT_PREFIX.to_string(),
            timeout: Duration::from_secs(10),
            recovery: Duration::from_secs(60),
            zenoh_config: None,
        }
    }
}

#[derive(serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
struct ConfigFile {
    connect: Vec<String>,
    mode: String,
    prefix: String,
    timeout_ms: u64,
    recovery_ms: u64,
    zenoh_config: Option<PathBuf>,
}

impl Default for ConfigFile {
    fn default() -> Self {
        let d = ClientConfig::default();
        Self {
            connect: d.connect,
            mode: d.mode,
            prefix: d.prefix,
            timeout_ms: d.timeout.as_millis() as u64,
            recovery_ms: d.recovery.as_millis() as u64,
            zenoh_config: None,
        }
    }
}

impl ClientConfig {
    /// Parses a TOML configuration (see the type's docs); missing keys take their defaults.
    pub fn from_toml(text: &str) -> Result<Self, ClientError> {
        let f: ConfigFile =
            toml::from_str(text).map_err(|e| ClientError::Config(format!("client config: {e}")))?;
        let cfg = Self {
            connect: f.connect,
            mode: f.mode,
            prefix: f.prefix,
            timeout: Duration::from_millis(f.timeout_ms),
            recovery: Duration::from_millis(f.recovery_ms),
            zenoh_config: f.zenoh_config,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads a TOML configuration file; a relative `zenoh_config` is taken relative to the
    /// file's directory.
    pub fn load(path: &Path) -> Result<Self, ClientError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ClientError::Config(format!("cannot read {}: {e}", path.display())))?;
        let mut cfg = Self::from_toml(&text)?;
        if let (Some(z), Some(dir)) = (&cfg.zenoh_config, path.parent()) {
            if z.is_relative() {
                cfg.zenoh_config = Some(dir.join(z));
            }
        }
        Ok(cfg)
    }

    /// The Zenoh configuration of the client's session: the `zenoh_config` file if any,
    /// with Foresight's settings over it.
    pub fn zenoh(&self) -> Result<zenoh::Config, ClientError> {
        let mut zc = match &self.zenoh_config {
            Some(p) => zenoh::Config::from_file(p).map_err(|e| {
                ClientError::Config(format!("zenoh config file {}: {e}", p.display()))
            })?,
            None => zenoh::Config::default(),
        };
        let set = |zc: &mut zenoh::Config, k: &str, v: String| {
            zc.insert_json5(k, &v)
                .map_err(|e| ClientError::Config(format!("zenoh config {k} = {v}: {e}")))
        };
        set(&mut zc, "mode", format!("{:?}", self.mode))?;
        set(&mut zc, "connect/endpoints", format!("{:?}", self.connect))?;
        set(&mut zc, "listen/endpoints", "[]".to_string())?;
        set(&mut zc, "scouting/multicast/enabled", "false".to_string())?;
        // Reconnect within a fraction of a second once a restarted daemon listens again.
        set(
            &mut zc,
            "connect/retry",
            "{ period_init_ms: 50, period_max_ms: 500, period_increase_factor: 2 }".to_string(),
        )?;
        Ok(zc)
    }

    /// Checks the mode, the prefix and the timeout.
    pub fn validate(&self) -> Result<(), ClientError> {
        if self.mode != "peer" && self.mode != "client" {
            return Err(ClientError::Config(format!(
                "mode {:?} is not one of peer, client",
                self.mode
            )));
        }
        if self.connect.is_empty() {
            return Err(ClientError::Config(
                "no endpoint to connect to (connect is empty)".into(),
            ));
        }
        if self.timeout.is_zero() {
            return Err(ClientError::Config("timeout must be positive".into()));
        }
        Keys::new(&self.prefix).map_err(|e| ClientError::Config(e.message))?;
        Ok(())
    }
}

/// Errors of client calls.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ClientError {
    /// Nothing answered within the timeout (or, once recovering, within the patience
    /// window).
    #[error(
        "no daemon answered on {key} at {endpoints} within {timeout:?} (none is reachable, \
         or access control on the router does not allow this key to this identity)"
    )]
    NoReply {
        /// The queried key.
        key: String,
        /// The endpoints the client is connected to.
        endpoints: String,
        /// How long the client waited.
        timeout: Duration,
    },
    /// The daemon rejected the request.
    #[error("rejected by the daemon: {name} ({code}): {message}")]
    Rejected {
        /// The wire error code.
        code: u16,
        /// Its stable name (`unknown` for codes newer than this client).
        name: &'static str,
        /// The daemon's message.
        message: String,
    },
    /// A reply did not decode.
    #[error("reply does not decode: {0}")]
    Decode(String),
    /// The client configuration (or a request built by the caller) is invalid.
    #[error("invalid client configuration or request: {0}")]
    Config(String),
    /// The Zenoh session failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
}

impl ClientError {
    /// The daemon's error code, for rejections.
    pub fn code(&self) -> Option<ErrorCode> {
        match self {
            ClientError::Rejected { code, .. } => ErrorCode::from_u16(*code),
            _ => None,
        }
    }

    /// Whether retrying may succeed (no answer, or the daemon said unavailable/storage).
    pub fn is_transient(&self) -> bool {
        match self {
            ClientError::NoReply { .. } | ClientError::Zenoh(_) => true,
            ClientError::Rejected { code, .. } => matches!(
                ErrorCode::from_u16(*code),
                Some(ErrorCode::Unavailable | ErrorCode::Storage)
            ),
            ClientError::Decode(_) | ClientError::Config(_) => false,
        }
    }

    fn rejected(e: ErrorReply) -> Self {
        ClientError::Rejected {
            code: e.code,
            name: e.error_code().map(|c| c.name()).unwrap_or("unknown"),
            message: e.message,
        }
    }
}

/// Options of an `act` query beyond the observation.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ActOptions {
    /// Goal for goal-conditioned agents.
    pub goal: Option<Goal>,
    /// Which controller answers (default: the daemon chooses).
    pub mode: ActMode,
    /// Planning budget in wall-clock time, counted from when the daemon receives the query.
    pub deadline: Option<Duration>,
}

impl ActOptions {
    /// The request these options make for one step.
    pub fn request(&self, episode: u64, step: u32, observation: Vec<f32>) -> ActRequest {
        ActRequest {
            version: PROTOCOL_VERSION,
            episode,
            step,
            observation,
            goal: self.goal.clone(),
            mode: self.mode,
            deadline_us: self
                .deadline
                .map(|d| d.as_micros().min(u64::MAX as u128) as u64),
        }
    }
}

/// First delay of the retry backoff.
const BACKOFF_START: Duration = Duration::from_millis(20);
/// Longest delay of the retry backoff.
const BACKOFF_MAX: Duration = Duration::from_secs(1);

/// A connection to the Foresight network. Cheap to clone (clones share the session).
#[derive(Clone)]
pub struct Client {
    session: zenoh::Session,
    keys: Keys,
    timeout: Duration,
    recovery: Duration,
    endpoints: String,
    /// A daemon has answered this client at least once.
    answered: Arc<AtomicBool>,
    /// Agents a daemon has served this client: `unknown_agent` for one of them means its
    /// daemon is away (another daemon answered), so it is retried like no reply.
    served: Arc<Mutex<HashSet<String>>>,
}

impl Client {
    /// Opens a Zenoh session connected to the configured endpoints (multicast scouting off,
    /// listening on nothing, reconnecting quickly when the link drops).
    pub async fn connect(cfg: &ClientConfig) -> Result<Self, ClientError> {
        cfg.validate()?;
        let keys = Keys::new(&cfg.prefix).map_err(|e| ClientError::Config(e.message))?;
        let zc = cfg.zenoh()?;
        let session = zenoh::open(zc)
            .await
            .map_err(|e| ClientError::Zenoh(format!("cannot open session: {e}")))?;
        Ok(Self {
            session,
            keys,
            timeout: cfg.timeout,
            recovery: cfg.recovery,
            endpoints: cfg.connect.join(","),
            answered: Arc::new(AtomicBool::new(false)),
            served: Arc::default(),
        })
    }

    /// The same connection with another reply timeout.
    pub fn with_timeout(&self, timeout: Duration) -> Client {
        Client {
            timeout,
            ..self.clone()
        }
    }

    /// The same connection with another recovery window (zero: no retries once a daemon
    /// has answered).
    pub fn with_recovery(&self, recovery: Duration) -> Client {
        Client {
            recovery,
            ..self.clone()
        }
    }

    /// The reply timeout of one query.
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// The recovery window.
    pub fn recovery(&self) -> Duration {
        self.recovery
    }

    /// The endpoints this client connects to, comma-separated.
    pub fn endpoints(&self) -> &str {
        &self.endpoints
    }

    /// Waits until a daemon answers (polling `list_agents` with short timeouts), for at
    /// most `patience`. A fresh session needs a moment to learn the daemon's queryables.
    pub async fn wait_for_daemon(&self, patience: Duration) -> Result<(), ClientError> {
        let key = self.keys.admin_agents();
        let quick = self.with_timeout(Duration::from_millis(250).min(self.timeout));
        quick
            .call::<AgentList>(&key, Vec::new(), patience, false)
            .await
            .map(|_| ())
    }

    /// The key builder.
    pub fn keys(&self) -> &Keys {
        &self.keys
    }

    /// The underlying Zenoh session.
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// A handle on one agent.
    pub fn agent(&self, name: &str) -> AgentHandle {
        AgentHandle {
            client: self.clone(),
            name: name.to_string(),
        }
    }

    /// Names of the agents hosted by every daemon that answers (sorted, each once), with
    /// the retries of [`request`](Self::request).
    pub async fn list_agents(&self) -> Result<Vec<String>, ClientError> {
        let key = self.keys.admin_agents();
        let started = Instant::now();
        let patience = self.patience();
        let mut delay = BACKOFF_START;
        loop {
            match self.query_all_raw(&key, Vec::new()).await {
                Ok(replies) => {
                    self.mark_answered();
                    let mut names = Vec::new();
                    for bytes in replies {
                        let list: AgentList =
                            decode(&bytes).map_err(|e| ClientError::Decode(e.to_string()))?;
                        names.extend(list.agents);
                    }
                    names.sort();
                    names.dedup();
                    return Ok(names);
                }
                Err(e) => {
                    if !e.is_transient() || started.elapsed() + delay >= patience {
                        return Err(self.give_up(e, &key, started));
                    }
                }
            }
            tokio::time::sleep(delay).await;
            delay = (delay * 2).min(BACKOFF_MAX);
        }
    }

    /// Creates an agent; returns its effective spec (dimensions, bounds and defaults filled
    /// in). If a retry after a lost reply finds the agent already created, its spec is
    /// returned.
    pub async fn create_agent(&self, spec: &AgentSpec) -> Result<AgentSpec, ClientError> {
        self.create_agent_at(&self.keys.admin_agents(), spec).await
    }

    /// [`create_agent`](Self::create_agent) on one daemon among several: the one started
    /// with `instance` (`<prefix>/admin/daemons/<instance>/agents`).
    pub async fn create_agent_on(
        &self,
        instance: &str,
        spec: &AgentSpec,
    ) -> Result<AgentSpec, ClientError> {
        self.create_agent_at(&self.keys.admin_daemon_agents(instance), spec)
            .await
    }

    async fn create_agent_at(&self, key: &str, spec: &AgentSpec) -> Result<AgentSpec, ClientError> {
        match self
            .call_counted(key, encode(spec), self.patience(), true, None)
            .await
        {
            (Err(e), attempts) if attempts > 1 && e.code() == Some(ErrorCode::AgentExists) => {
                self.agent(&spec.name).spec().await
            }
            (r, _) => r,
        }
    }

    /// Deletes an agent (`admin/delete`) and returns the names of the agents left. Its data
    /// directory is kept aside in the daemon's `agents/.deleted/` unless `remove_data`. A
    /// retry after a lost reply that finds the agent gone counts as done.
    pub async fn delete_agent(
        &self,
        name: &str,
        remove_data: bool,
    ) -> Result<Vec<String>, ClientError> {
        let key = self.keys.admin_delete();
        let msg = DeleteAgent {
            version: PROTOCOL_VERSION,
            name: name.to_string(),
            remove_data,
        };
        match self
            .call_counted::<AgentList>(&key, encode(&msg), self.patience(), true, None)
            .await
        {
            (Ok(list), _) => Ok(list.agents),
            (Err(e), attempts) if attempts > 1 && e.code() == Some(ErrorCode::UnknownAgent) => {
                self.list_agents().await
            }
            (Err(e), _) => Err(e),
        }
    }

    /// Sends raw bytes to a key and returns its answer: `Ok(bytes)` for a reply,
    /// `Err(Rejected)` for an error reply. One attempt, no retry.
    ///
    /// Several daemons may answer one key (each serves every key under the prefix, and
    /// only the one hosting the agent answers with data): the first reply wins at once; an
    /// error reply is kept until every daemon has answered or the timeout passed, and an
    /// `unknown_agent` loses to any other error (it only means that daemon does not host
    /// the agent).
    pub async fn query_raw(&self, key: &str, payload: Vec<u8>) -> Result<Vec<u8>, ClientError> {
        let mut first = None;
        self.gather(key, payload, |bytes| {
            first = Some(bytes);
            false
        })
        .await?;
        Ok(first.expect("gather returns Ok only after a reply"))
    }

    /// Sends raw bytes to a key and returns the replies of every daemon that answered with
    /// data within the timeout (the error of [`query_raw`](Self::query_raw) if none did).
    pub async fn query_all_raw(
        &self,
        key: &str,
        payload: Vec<u8>,
    ) -> Result<Vec<Vec<u8>>, ClientError> {
        let mut all = Vec::new();
        self.gather(key, payload, |bytes| {
            all.push(bytes);
            true
        })
        .await?;
        Ok(all)
    }

    /// One query; `on_reply` gets each data reply and says whether to keep listening.
    /// `Ok` once at least one data reply came, else the best error seen.
    async fn gather(
        &self,
        key: &str,
        payload: Vec<u8>,
        mut on_reply: impl FnMut(Vec<u8>) -> bool,
    ) -> Result<(), ClientError> {
        if payload.len() > MAX_PAYLOAD_BYTES {
            return Err(ClientError::Config(format!(
                "payload of {} bytes exceeds the {MAX_PAYLOAD_BYTES}-byte limit",
                payload.len()
            )));
        }
        // Replies as they come: consolidation would hold them until every daemon answered.
        let mut get = self
            .session
            .get(key)
            .timeout(self.timeout)
            .consolidation(zenoh::query::ConsolidationMode::None);
        if !payload.is_empty() {
            get = get.payload(payload);
        }
        let replies = get
            .await
            .map_err(|e| ClientError::Zenoh(format!("get {key}: {e}")))?;
        let mut data = false;
        let mut error: Option<ClientError> = None;
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) => {
                    data = true;
                    if !on_reply(sample.payload().to_bytes().into_owned()) {
                        return Ok(());
                    }
                }
                Err(err) => {
                    let bytes = err.payload().to_bytes();
                    let e = match decode::<ErrorReply>(&bytes) {
                        Ok(e) => ClientError::rejected(e),
                        // No daemon answered in time.
                        Err(_) if is_zenoh_timeout(&bytes) => continue,
                        Err(e) => {
                            ClientError::Decode(format!("error reply from {key}: {}", e.message))
                        }
                    };
                    let better = match &error {
                        None => true,
                        Some(old) => {
                            old.code() == Some(ErrorCode::UnknownAgent)
                                && e.code() != Some(ErrorCode::UnknownAgent)
                        }
                    };
                    if better {
                        error = Some(e);
                    }
                }
            }
        }
        match (data, error) {
            (true, _) => Ok(()),
            (false, Some(e)) => Err(e),
            (false, None) => Err(ClientError::NoReply {
                key: key.to_string(),
                endpoints: self.endpoints.clone(),
                timeout: self.timeout,
            }),
        }
    }

    /// Sends a payload and decodes the reply as `M`. One attempt, no retry.
    pub async fn query<M: Message>(&self, key: &str, payload: Vec<u8>) -> Result<M, ClientError> {
        let bytes = self.query_raw(key, payload).await?;
        decode(&bytes).map_err(|e| ClientError::Decode(e.to_string()))
    }

    /// Sends a payload and decodes the reply as `M`, retrying transient failures with
    /// backoff (see [recovery](crate#recovery)).
    pub async fn request<M: Message>(&self, key: &str, payload: Vec<u8>) -> Result<M, ClientError> {
        self.call(key, payload, self.patience(), true).await
    }

    /// [`request`](Self::request) on a key of agent `agent`: once a daemon has served the
    /// agent, its `unknown_agent` is retried too (the daemon hosting it is away while
    /// another answers), and reported after the recovery window as such.
    async fn agent_request<M: Message>(
        &self,
        agent: &str,
        key: &str,
        payload: Vec<u8>,
    ) -> Result<M, ClientError> {
        self.call_counted(key, payload, self.patience(), true, Some(agent))
            .await
            .0
    }

    fn was_served(&self, agent: &str) -> bool {
        self.served.lock().is_ok_and(|s| s.contains(agent))
    }

    fn mark_served(&self, agent: &str) {
        if let Ok(mut s) = self.served.lock() {
            if !s.contains(agent) {
                s.insert(agent.to_string());
            }
        }
    }

    /// How long a query retries now: one timeout before any daemon answered, the recovery
    /// window after.
    fn patience(&self) -> Duration {
        if self.answered.load(Ordering::Acquire) {
            self.recovery.max(self.timeout)
        } else {
            self.timeout
        }
    }

    fn mark_answered(&self) {
        self.answered.store(true, Ordering::Release);
    }

    fn give_up(&self, e: ClientError, key: &str, started: Instant) -> ClientError {
        match e {
            ClientError::NoReply { .. } => ClientError::NoReply {
                key: key.to_string(),
                endpoints: self.endpoints.clone(),
                timeout: started.elapsed().max(self.timeout),
            },
            e => e,
        }
    }

    async fn call<M: Message>(
        &self,
        key: &str,
        payload: Vec<u8>,
        patience: Duration,
        mark: bool,
    ) -> Result<M, ClientError> {
        self.call_counted(key, payload, patience, mark, None)
            .await
            .0
    }

    /// [`Client::call`], also returning the attempts made (an admin request whose first
    /// attempt's reply was lost may find its own effect on the retry). With `agent`, the
    /// key is that agent's (see [`agent_request`](Self::agent_request)).
    async fn call_counted<M: Message>(
        &self,
        key: &str,
        payload: Vec<u8>,
        patience: Duration,
        mark: bool,
        agent: Option<&str>,
    ) -> (Result<M, ClientError>, u32) {
        let started = Instant::now();
        let mut delay = BACKOFF_START;
        let mut attempts = 0;
        loop {
            attempts += 1;
            match self.query::<M>(key, payload.clone()).await {
                Ok(m) => {
                    if mark {
                        self.mark_answered();
                    }
                    if let Some(a) = agent {
                        self.mark_served(a);
                    }
                    return (Ok(m), attempts);
                }
                Err(e) => {
                    if mark && matches!(e, ClientError::Rejected { .. }) {
                        self.mark_answered();
                    }
                    let away = agent.filter(|a| {
                        e.code() == Some(ErrorCode::UnknownAgent) && self.was_served(a)
                    });
                    let retry = e.is_transient() || away.is_some();
                    if !retry || started.elapsed() + delay >= patience {
                        let e = match (away, e) {
                            (
                                Some(a),
                                ClientError::Rejected {
                                    code,
                                    name,
                                    message,
                                },
                            ) => ClientError::Rejected {
                                code,
                                name,
                                message: format!(
                                    "{message} (agent {a} was served before: the daemon \
                                         hosting it has been away for {:.1} s)",
                                    started.elapsed().as_secs_f64()
                                ),
                            },
                            (_, e) => e,
                        };
                        return (Err(self.give_up(e, key, started)), attempts);
                    }
                    tracing::debug!(key, error = %e, "retrying in {delay:?}");
                }
            }
            tokio::time::sleep(delay).await;
            delay = (delay * 2).min(BACKOFF_MAX);
        }
    }

    /// Closes the session.
    pub async fn close(self) -> Result<(), ClientError> {
        self.session
            .close()
            .await
            .map_err(|e| ClientError::Zenoh(e.to_string()))
    }
}

/// A handle on one hosted agent. Cheap to clone.
#[derive(Clone)]
pub struct AgentHandle {
    client: Client,
    name: String,
}

impl AgentHandle {
    /// The agent's name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The client this handle queries through.
    pub fn client(&self) -> &Client {
        &self.client
    }

    /// Asks for the action at `step` of `episode` given `observation`.
    pub async fn act(
        &self,
        episode: u64,
        step: u32,
        observation: Vec<f32>,
    ) -> Result<ActReply, ClientError> {
        self.act_with(&ActRequest::new(episode, step, observation))
            .await
    }

    /// Asks for an action with a goal, a controller mode or a deadline.
    pub async fn act_opts(
        &self,
        episode: u64,
        step: u32,
        observation: Vec<f32>,
        opts: &ActOptions,
    ) -> Result<ActReply, ClientError> {
        self.act_with(&opts.request(episode, step, observation))
            .await
    }

    /// Sends a full [`ActRequest`].
    pub async fn act_with(&self, req: &ActRequest) -> Result<ActReply, ClientError> {
        let key = self.client.keys.act(&self.name);
        self.client
            .agent_request(&self.name, &key, encode(req))
            .await
    }

    /// Stores transitions durably and returns the daemon's acknowledgement, summed over
    /// the batches sent: the transitions are split into batches of at most
    /// [`MAX_BATCH_TRANSITIONS`] (and under the payload limit), each acknowledged before
    /// the next is sent and retried with backoff while the failure is transient. The
    /// daemon de-duplicates by `(episode, step)`, so a retried batch is never stored twice.
    pub async fn ingest(&self, transitions: &[Transition]) -> Result<IngestAck, ClientError> {
        let mut total = IngestAck {
            version: PROTOCOL_VERSION,
            accepted: 0,
            duplicates: 0,
            stored_total: 0,
        };
        for chunk in split_batches(transitions, MAX_BATCH_TRANSITIONS) {
            let ack = self.ingest_batch(chunk).await?;
            total.accepted += ack.accepted;
            total.duplicates += ack.duplicates;
            total.stored_total = ack.stored_total;
        }
        Ok(total)
    }

    /// Sends one batch to `ingest` (retried like every query) and checks that the daemon
    /// accounted for every transition of it.
    pub async fn ingest_batch(&self, batch: &[Transition]) -> Result<IngestAck, ClientError> {
        let key = self.client.keys.ingest(&self.name);
        let payload = encode(&TransitionBatch::new(batch.to_vec()));
        let ack: IngestAck = self.client.agent_request(&self.name, &key, payload).await?;
        if (ack.accepted as usize + ack.duplicates as usize) != batch.len() {
            return Err(ClientError::Decode(format!(
                "ingest ack accounts for {} accepted + {} duplicates of a batch of {}",
                ack.accepted,
                ack.duplicates,
                batch.len()
            )));
        }
        Ok(ack)
    }

    /// Publishes transitions fire-and-forget on `<p>/agents/<agent>/transitions` (no
    /// acknowledgement: use [`AgentHandle::ingest`] for data that must not be lost).
    pub async fn publish(&self, transitions: &[Transition]) -> Result<(), ClientError> {
        let key = self.client.keys.transitions(&self.name);
        for chunk in split_batches(transitions, MAX_BATCH_TRANSITIONS) {
            self.client
                .session
                .put(&key, encode(&TransitionBatch::new(chunk.to_vec())))
                .await
                .map_err(|e| ClientError::Zenoh(format!("put {key}: {e}")))?;
        }
        Ok(())
    }

    /// The agent's status.
    pub async fn status(&self) -> Result<AgentStatus, ClientError> {
        let key = self.client.keys.status(&self.name);
        self.client
            .agent_request(&self.name, &key, Vec::new())
            .await
    }

    /// Waits until the daemon has finished a training job beyond `trainings_done` (an
    /// earlier [`AgentStatus::trainings_done`]) and none is running, or `timeout` passes;
    /// returns the last status either way (check `trainings_done` to tell which).
    pub async fn wait_for_training(
        &self,
        trainings_done: u64,
        timeout: Duration,
    ) -> Result<AgentStatus, ClientError> {
        let until = Instant::now() + timeout;
        loop {
            let s = self.status().await?;
            if (s.trainings_done > trainings_done && !s.training) || Instant::now() >= until {
                return Ok(s);
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Waits until a finished training job covers every episode that had ended when this
    /// was called ([`AgentStatus::episodes_trained`] reaches the
    /// [`AgentStatus::episodes_finished`] read first) and none is running, or `timeout`
    /// passes; returns the last status either way. Call it after the transitions that end
    /// an episode are acknowledged: the job waited for is one whose data holds them.
    pub async fn wait_for_episode_training(
        &self,
        timeout: Duration,
    ) -> Result<AgentStatus, ClientError> {
        let until = Instant::now() + timeout;
        let target = self.status().await?.episodes_finished;
        loop {
            let s = self.status().await?;
            if (s.episodes_trained >= target && !s.training) || Instant::now() >= until {
                return Ok(s);
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// The agent's effective spec.
    pub async fn spec(&self) -> Result<AgentSpec, ClientError> {
        let key = self.client.keys.config(&self.name);
        self.client
            .agent_request(&self.name, &key, Vec::new())
            .await
    }

    /// Applies a configuration patch; returns the new effective spec.
    pub async fn configure(&self, patch: &ConfigPatch) -> Result<AgentSpec, ClientError> {
        let key = self.client.keys.config(&self.name);
        self.client
            .agent_request(&self.name, &key, encode(patch))
            .await
    }

    /// Starts numbering episodes of this agent and streaming their transitions (see
    /// [`Episodes`]).
    pub fn episodes(&self, opts: EpisodeOptions) -> Episodes {
        Episodes::new(self.clone(), opts)
    }
}

/// Splits transitions into batches of at most `max` that also stay well under the payload
/// limit.
fn split_batches(transitions: &[Transition], max: usize) -> Vec<&[Transition]> {
    let per = transitions
        .first()
        .map(|t| 40 + 4 * (2 * t.observation.len() + t.action.len()))
        .unwrap_or(1);
    let by_size = (MAX_PAYLOAD_BYTES / 2 / per).max(1);
    let n = max.min(by_size).max(1);
    transitions.chunks(n).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_from_toml() {
        let c = ClientConfig::from_toml(
            "connect = [\"tcp/127.0.0.1:9000\"]\nmode = \"client\"\ntimeout_ms = 250\n",
        )
        .unwrap();
        assert_eq!(c.connect, vec!["tcp/127.0.0.1:9000"]);
        assert_eq!(c.mode, "client");
        assert_eq!(c.timeout, Duration::from_millis(250));
        assert_eq!(c.recovery, ClientConfig::default().recovery);
        assert!(ClientConfig::from_toml("mode = \"router\"").is_err());
        assert!(ClientConfig::from_toml("prefix = \"a/*\"").is_err());
        assert!(ClientConfig::from_toml("colour = 1").is_err());
    }

    #[test]
    fn act_options_make_requests() {
        let o = ActOptions {
            goal: Some(Goal {
                task: 1,
                values: vec![0.5],
            }),
            mode: ActMode::Plan,
            deadline: Some(Duration::from_millis(5)),
        };
        let r = o.request(3, 4, vec![1.0]);
        assert_eq!((r.episode, r.step, r.deadline_us), (3, 4, Some(5000)));
        assert_eq!(r.mode, ActMode::Plan);
        assert_eq!(r.goal.unwrap().task, 1);
    }

    #[test]
    fn batches_split() {
        let t = Transition {
            episode: 0,
            step: 0,
            observation: vec![0.0; 3],
            action: vec![0.0],
            reward: 0.0,
            next_observation: vec![0.0; 3],
            terminated: false,
            truncated: false,
        };
        let v = vec![t; 10];
        let b = split_batches(&v, 4);
        assert_eq!(b.iter().map(|b| b.len()).collect::<Vec<_>>(), vec![4, 4, 2]);
        assert!(split_batches(&[], 4).is_empty());
    }
}
