//! # foresight-client
//!
//! The Rust client of `foresightd`: connect over Zenoh, then query actions, stream
//! transitions, read status and change configuration of hosted agents.
//!
//! ```no_run
//! # async fn demo() -> Result<(), foresight_client::ClientError> {
//! use foresight_client::{Client, ClientConfig};
//! let client = Client::connect(&ClientConfig::default()).await?;
//! let agent = client.agent("pendulum");
//! let reply = agent.act(1, 0, vec![1.0, 0.0, 0.0]).await?;
//! println!("torque {:?}", reply.action);
//! # Ok(()) }
//! ```
//!
//! Errors are typed ([`ClientError`]): no daemon answered (with the endpoints and the
//! timeout), a rejection with the daemon's stable code and message, or a reply that did
//! not decode.

#![warn(missing_docs)]

pub mod runner;

use std::time::Duration;

use foresight_proto::{
    decode, encode, ActReply, ActRequest, AgentList, AgentSpec, AgentStatus, ConfigPatch,
    ErrorCode, ErrorReply, IngestAck, Keys, Message, Transition, TransitionBatch,
};

/// Where and how to connect.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// Endpoints of the daemon (or a router) to connect to.
    pub connect: Vec<String>,
    /// Zenoh mode of the client session (`peer` or `client`).
    pub mode: String,
    /// Key prefix the daemon serves under.
    pub prefix: String,
    /// How long to wait for a reply.
    pub timeout: Duration,
}

/// The default daemon endpoint.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

impl Default for ClientConfig {
    fn default() -> Self {
        Self {
            connect: vec![DEFAULT_ENDPOINT.to_string()],
            mode: "peer".to_string(),
            prefix: foresight_proto::keys::DEFAULT_PREFIX.to_string(),
            timeout: Duration::from_secs(10),
        }
    }
}

/// Errors of client calls.
#[derive(Debug, Clone, thiserror::Error)]
pub enum ClientError {
    /// Nothing answered within the timeout.
    #[error("no daemon answered on {key} at {endpoints} within {timeout:?}")]
    NoReply {
        /// The queried key.
        key: String,
        /// The endpoints the client is connected to.
        endpoints: String,
        /// The timeout.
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
            ClientError::Decode(_) => false,
        }
    }
}

/// A connection to the Foresight network.
#[derive(Clone)]
pub struct Client {
    session: zenoh::Session,
    keys: Keys,
    timeout: Duration,
    endpoints: String,
}

impl Client {
    /// Opens a Zenoh session connected to the configured endpoints (multicast scouting off,
    /// listening on nothing).
    pub async fn connect(cfg: &ClientConfig) -> Result<Self, ClientError> {
        let keys = Keys::new(&cfg.prefix).map_err(|e| ClientError::Zenoh(e.message))?;
        let mut zc = zenoh::Config::default();
        let set = |zc: &mut zenoh::Config, k: &str, v: String| {
            zc.insert_json5(k, &v)
                .map_err(|e| ClientError::Zenoh(format!("config {k}: {e}")))
        };
        set(&mut zc, "mode", format!("{:?}", cfg.mode))?;
        set(
            &mut zc,
            "connect/endpoints",
            format!("{:?}", cfg.connect),
        )?;
        set(&mut zc, "listen/endpoints", "[]".to_string())?;
        set(&mut zc, "scouting/multicast/enabled", "false".to_string())?;
        let session = zenoh::open(zc)
            .await
            .map_err(|e| ClientError::Zenoh(format!("cannot open session: {e}")))?;
        Ok(Self {
            session,
            keys,
            timeout: cfg.timeout,
            endpoints: cfg.connect.join(","),
        })
    }

    /// The same connection with another reply timeout.
    pub fn with_timeout(&self, timeout: Duration) -> Client {
        Client {
            timeout,
            ..self.clone()
        }
    }

    /// Waits until a daemon answers (polling `list_agents` with short timeouts), for at
    /// most `patience`. A fresh session needs a moment to learn the daemon's queryables.
    pub async fn wait_for_daemon(&self, patience: Duration) -> Result<(), ClientError> {
        let until = std::time::Instant::now() + patience;
        let quick = self.with_timeout(Duration::from_millis(250).min(self.timeout));
        loop {
            match quick.list_agents().await {
                Ok(_) => return Ok(()),
                Err(e) if e.is_transient() && std::time::Instant::now() < until => {
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
                Err(ClientError::NoReply { key, endpoints, .. }) => {
                    return Err(ClientError::NoReply {
                        key,
                        endpoints,
                        timeout: patience,
                    })
                }
                Err(e) => return Err(e),
            }
        }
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

    /// Names of the agents the daemon hosts.
    pub async fn list_agents(&self) -> Result<Vec<String>, ClientError> {
        let list: AgentList = self.query(&self.keys.admin_agents(), Vec::new()).await?;
        Ok(list.agents)
    }

    /// Creates an agent; returns its effective spec.
    pub async fn create_agent(&self, spec: &AgentSpec) -> Result<AgentSpec, ClientError> {
        self.query(&self.keys.admin_agents(), encode(spec)).await
    }

    /// Sends raw bytes to a key and returns the first reply: `Ok(bytes)` for a reply,
    /// `Err(Rejected)` for an error reply.
    pub async fn query_raw(&self, key: &str, payload: Vec<u8>) -> Result<Vec<u8>, ClientError> {
        let mut get = self.session.get(key).timeout(self.timeout);
        if !payload.is_empty() {
            get = get.payload(payload);
        }
        let replies = get
            .await
            .map_err(|e| ClientError::Zenoh(format!("get {key}: {e}")))?;
        match replies.recv_async().await {
            Ok(reply) => match reply.result() {
                Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
                Err(err) => {
                    let bytes = err.payload().to_bytes();
                    let e: ErrorReply = decode(&bytes).map_err(|e| {
                        ClientError::Decode(format!("error reply from {key}: {}", e.message))
                    })?;
                    Err(ClientError::Rejected {
                        code: e.code,
                        name: e.error_code().map(|c| c.name()).unwrap_or("unknown"),
                        message: e.message,
                    })
                }
            },
            Err(_) => Err(ClientError::NoReply {
                key: key.to_string(),
                endpoints: self.endpoints.clone(),
                timeout: self.timeout,
            }),
        }
    }

    /// Sends a payload and decodes the reply as `M`.
    pub async fn query<M: Message>(&self, key: &str, payload: Vec<u8>) -> Result<M, ClientError> {
        let bytes = self.query_raw(key, payload).await?;
        decode(&bytes).map_err(|e| ClientError::Decode(e.to_string()))
    }

    /// Closes the session.
    pub async fn close(self) -> Result<(), ClientError> {
        self.session
            .close()
            .await
            .map_err(|e| ClientError::Zenoh(e.to_string()))
    }
}

/// A handle on one hosted agent.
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

    /// Sends a full [`ActRequest`] (goal, mode, deadline).
    pub async fn act_with(&self, req: &ActRequest) -> Result<ActReply, ClientError> {
        let key = self.client.keys.act(&self.name);
        self.client.query(&key, encode(req)).await
    }

    /// Stores transitions durably; returns the daemon's acknowledgement.
    pub async fn ingest(&self, transitions: Vec<Transition>) -> Result<IngestAck, ClientError> {
        let key = self.client.keys.ingest(&self.name);
        self.client
            .query(&key, encode(&TransitionBatch::new(transitions)))
            .await
    }

    /// [`AgentHandle::ingest`] retried with exponential backoff while the error is
    /// transient (the daemon de-duplicates, so retries never store twice).
    pub async fn ingest_retrying(
        &self,
        transitions: Vec<Transition>,
        attempts: u32,
    ) -> Result<IngestAck, ClientError> {
        let mut delay = Duration::from_millis(50);
        let mut last = None;
        for _ in 0..attempts.max(1) {
            match self.ingest(transitions.clone()).await {
                Ok(ack) => return Ok(ack),
                Err(e) if e.is_transient() => {
                    last = Some(e);
                    tokio::time::sleep(delay).await;
                    delay = (delay * 2).min(Duration::from_secs(2));
                }
                Err(e) => return Err(e),
            }
        }
        Err(last.expect("at least one attempt"))
    }

    /// The agent's status.
    pub async fn status(&self) -> Result<AgentStatus, ClientError> {
        let key = self.client.keys.status(&self.name);
        self.client.query(&key, Vec::new()).await
    }

    /// The agent's effective spec.
    pub async fn spec(&self) -> Result<AgentSpec, ClientError> {
        let key = self.client.keys.config(&self.name);
        self.client.query(&key, Vec::new()).await
    }

    /// Applies a configuration patch; returns the new effective spec.
    pub async fn configure(&self, patch: &ConfigPatch) -> Result<AgentSpec, ClientError> {
        let key = self.client.keys.config(&self.name);
        self.client.query(&key, encode(patch)).await
    }
}
