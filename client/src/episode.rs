//! Episodes: numbered for the caller, with their transitions streamed to the daemon's
//! `ingest` queryable in the background.
//!
//! [`Episodes`] hands out [`Episode`]s with fresh ids (`base`, `base + 1`, …); an episode
//! counts its steps from 0 and sends each step's `act` query and [`Transition`] under its
//! `(episode, step)`. The transitions go through a bounded queue to one background task
//! that sends them in batches and waits for each batch's acknowledgement, retrying with
//! backoff while the daemon is away (see [recovery](crate#recovery)). When the queue is
//! full, [`Episode::record`] waits: the simulator slows down to what the daemon can store
//! instead of buffering without bound (backpressure).
//!
//! Guarantees: a transition recorded is sent until acknowledged (or until the stream fails
//! for good, which the next call reports); the daemon stores each `(episode, step)` at most
//! once, so retries after a daemon restart neither duplicate nor lose anything.
//! [`Episodes::finish`] returns once every recorded transition is acknowledged.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use foresight_proto::{ActReply, Transition, MAX_BATCH_TRANSITIONS};
use tokio::sync::{mpsc, oneshot};
use tokio::task::JoinHandle;

use crate::{ActOptions, AgentHandle, ClientError};

/// How episodes are numbered and streamed.
#[derive(Debug, Clone)]
pub struct EpisodeOptions {
    /// Stream transitions to the daemon (off: [`Episode::record`] only counts steps).
    pub ingest: bool,
    /// Transitions per `ingest` batch (at most
    /// [`MAX_BATCH_TRANSITIONS`]).
    pub batch: usize,
    /// Transitions that may wait in the queue before [`Episode::record`] blocks.
    pub queue: usize,
    /// A partial batch is sent after this long without a new transition.
    pub linger: Duration,
    /// Id of the first episode (default: random high 32 bits, so that clients do not
    /// collide); later episodes count up from it.
    pub episode_base: Option<u64>,
}

impl Default for EpisodeOptions {
    fn default() -> Self {
        Self {
            ingest: true,
            batch: 64,
            queue: 1024,
            linger: Duration::from_millis(200),
            episode_base: None,
        }
    }
}

/// What the background stream has done.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct IngestStats {
    /// Transitions recorded (handed to the stream).
    pub recorded: u64,
    /// Transitions acknowledged by the daemon (stored now or before).
    pub acknowledged: u64,
    /// Of those, transitions the daemon reported as newly stored.
    pub accepted: u64,
    /// Of those, transitions the daemon already held (retries after a lost reply).
    pub duplicates: u64,
    /// Batches acknowledged.
    pub batches: u64,
    /// Transitions the agent held after the last acknowledgement.
    pub stored_total: u64,
}

enum Cmd {
    Push(Transition),
    Flush(oneshot::Sender<()>),
}

struct Shared {
    stats: Mutex<IngestStats>,
    error: Mutex<Option<ClientError>>,
}

/// The background ingest stream.
struct Stream {
    tx: mpsc::Sender<Cmd>,
    task: JoinHandle<()>,
    shared: Arc<Shared>,
}

impl Stream {
    fn start(agent: AgentHandle, opts: &EpisodeOptions) -> Self {
        let (tx, mut rx) = mpsc::channel::<Cmd>(opts.queue.max(1));
        let shared = Arc::new(Shared {
            stats: Mutex::new(IngestStats::default()),
            error: Mutex::new(None),
        });
        let batch_max = opts.batch.clamp(1, MAX_BATCH_TRANSITIONS);
        let linger = opts.linger;
        let sh = shared.clone();
        let task = tokio::spawn(async move {
            let mut pending: Vec<Transition> = Vec::with_capacity(batch_max);
            let mut waiters: Vec<oneshot::Sender<()>> = Vec::new();
            loop {
                let cmd = if pending.is_empty() {
                    rx.recv().await
                } else {
                    match tokio::time::timeout(linger, rx.recv()).await {
                        Ok(c) => c,
                        Err(_) => {
                            // Lingered long enough: send the partial batch.
                            if !send(&agent, &sh, &mut pending).await {
                                return;
                            }
                            continue;
                        }
                    }
                };
                let closing = cmd.is_none();
                match cmd {
                    Some(Cmd::Push(t)) => pending.push(t),
                    Some(Cmd::Flush(w)) => waiters.push(w),
                    None => {}
                }
                let flush = closing || !waiters.is_empty();
                let due = pending.len() >= batch_max || (flush && !pending.is_empty());
                if due && !send(&agent, &sh, &mut pending).await {
                    return;
                }
                if pending.is_empty() {
                    for w in waiters.drain(..) {
                        let _ = w.send(());
                    }
                }
                if closing {
                    return;
                }
            }
        });
        Self { tx, task, shared }
    }

    fn error(&self) -> Option<ClientError> {
        self.shared.error.lock().expect("stream error lock").clone()
    }

    fn stopped(&self) -> ClientError {
        self.error()
            .unwrap_or_else(|| ClientError::Zenoh("the ingest stream stopped".into()))
    }

    async fn push(&self, t: Transition) -> Result<(), ClientError> {
        if let Some(e) = self.error() {
            return Err(e);
        }
        self.shared.stats.lock().expect("stats lock").recorded += 1;
        self.tx.send(Cmd::Push(t)).await.map_err(|_| self.stopped())
    }

    async fn flush(&self) -> Result<IngestStats, ClientError> {
        let (w, r) = oneshot::channel();
        self.tx
            .send(Cmd::Flush(w))
            .await
            .map_err(|_| self.stopped())?;
        r.await.map_err(|_| self.stopped())?;
        Ok(self.stats())
    }

    fn stats(&self) -> IngestStats {
        *self.shared.stats.lock().expect("stats lock")
    }

    async fn finish(self) -> Result<IngestStats, ClientError> {
        drop(self.tx);
        self.task
            .await
            .map_err(|e| ClientError::Zenoh(format!("ingest task: {e}")))?;
        if let Some(e) = self.shared.error.lock().expect("stream error lock").clone() {
            return Err(e);
        }
        Ok(*self.shared.stats.lock().expect("stats lock"))
    }
}

/// Sends the pending batch until it is acknowledged; false (with the error stored) if the
/// stream failed for good.
async fn send(agent: &AgentHandle, sh: &Shared, pending: &mut Vec<Transition>) -> bool {
    match agent.ingest_batch(pending).await {
        Ok(ack) => {
            let mut s = sh.stats.lock().expect("stats lock");
            s.acknowledged += pending.len() as u64;
            s.accepted += ack.accepted as u64;
            s.duplicates += ack.duplicates as u64;
            s.batches += 1;
            s.stored_total = ack.stored_total;
            pending.clear();
            true
        }
        Err(e) => {
            tracing::error!(agent = agent.name(), error = %e, "ingest stream failed");
            *sh.error.lock().expect("stream error lock") = Some(e);
            false
        }
    }
}

/// Hands out numbered episodes of one agent and streams their transitions (see the
/// [module docs](self)). Drop it only after [`Episodes::finish`], or transitions still in
/// the queue are not sent.
pub struct Episodes {
    agent: AgentHandle,
    next: Arc<AtomicU64>,
    stream: Option<Arc<Stream>>,
}

impl Episodes {
    /// Starts the stream (if `opts.ingest`) on the current Tokio runtime.
    pub fn new(agent: AgentHandle, opts: EpisodeOptions) -> Self {
        let base = opts
            .episode_base
            .unwrap_or_else(|| (rand::random::<u32>() as u64) << 32);
        let stream = opts
            .ingest
            .then(|| Arc::new(Stream::start(agent.clone(), &opts)));
        Self {
            agent,
            next: Arc::new(AtomicU64::new(base)),
            stream,
        }
    }

    /// The agent.
    pub fn agent(&self) -> &AgentHandle {
        &self.agent
    }

    /// The id the next episode gets.
    pub fn next_id(&self) -> u64 {
        self.next.load(Ordering::Relaxed)
    }

    /// A new episode with the next id, at step 0.
    pub fn begin(&self) -> Episode {
        Episode {
            agent: self.agent.clone(),
            id: self.next.fetch_add(1, Ordering::Relaxed),
            step: 0,
            stream: self.stream.clone(),
            options: ActOptions::default(),
        }
    }

    /// What the stream has done so far.
    pub fn stats(&self) -> IngestStats {
        self.stream.as_ref().map(|s| s.stats()).unwrap_or_default()
    }

    /// Waits until every transition recorded so far is acknowledged.
    pub async fn flush(&self) -> Result<IngestStats, ClientError> {
        match &self.stream {
            Some(s) => s.flush().await,
            None => Ok(IngestStats::default()),
        }
    }

    /// Sends what is left, waits for every acknowledgement and stops the stream. Fails if
    /// the stream failed for good (the error says why), or if an [`Episode`] of this set
    /// is still alive.
    pub async fn finish(self) -> Result<IngestStats, ClientError> {
        let Some(stream) = self.stream else {
            return Ok(IngestStats::default());
        };
        let stream = Arc::try_unwrap(stream).map_err(|s| {
            ClientError::Config(format!(
                "finish called while episodes are alive ({} recorded)",
                s.stats().recorded
            ))
        })?;
        stream.finish().await
    }
}

/// One episode: an id, a step counter, and the stream its transitions go to.
pub struct Episode {
    agent: AgentHandle,
    id: u64,
    step: u32,
    stream: Option<Arc<Stream>>,
    options: ActOptions,
}

impl Episode {
    /// The episode id sent to the daemon.
    pub fn id(&self) -> u64 {
        self.id
    }

    /// The current step (the number of transitions recorded so far).
    pub fn step(&self) -> u32 {
        self.step
    }

    /// Sets the goal, mode and deadline of this episode's `act` queries.
    pub fn set_options(&mut self, options: ActOptions) {
        self.options = options;
    }

    /// Asks for the action at the current step with this episode's options. Retried
    /// through daemon restarts like every query.
    pub async fn act(&self, observation: &[f32]) -> Result<ActReply, ClientError> {
        self.act_opts(observation, &self.options).await
    }

    /// Asks for the action at the current step with explicit options.
    pub async fn act_opts(
        &self,
        observation: &[f32],
        opts: &ActOptions,
    ) -> Result<ActReply, ClientError> {
        self.agent
            .act_with(&opts.request(self.id, self.step, observation.to_vec()))
            .await
    }

    /// Records the current step's transition (queued for the daemon; waits while the queue
    /// is full) and moves to the next step.
    pub async fn record(
        &mut self,
        observation: &[f32],
        action: &[f32],
        reward: f32,
        next_observation: &[f32],
        terminated: bool,
        truncated: bool,
    ) -> Result<(), ClientError> {
        if let Some(s) = &self.stream {
            s.push(Transition {
                episode: self.id,
                step: self.step,
                observation: observation.to_vec(),
                action: action.to_vec(),
                reward,
                next_observation: next_observation.to_vec(),
                terminated,
                truncated,
            })
            .await?;
        }
        self.step += 1;
        Ok(())
    }

    /// Ends the episode: its last partial batch is sent now, without waiting for the
    /// acknowledgement (use [`Episodes::flush`] or [`Episodes::finish`] for that).
    pub async fn end(self) -> Result<(), ClientError> {
        if let Some(s) = &self.stream {
            let (w, _r) = oneshot::channel();
            s.tx.send(Cmd::Flush(w)).await.map_err(|_| s.stopped())?;
            if let Some(e) = s.error() {
                return Err(e);
            }
        }
        Ok(())
    }
}
