//! The learning-job interface: what a job is given ([`JobContext`]), what it must answer
//! ([`LearningJob`]) and what it reports ([`JobReport`], [`TrainError`]).
//!
//! A job kind is a type implementing [`LearningJob`], in a file of its own, holding what
//! it alone needs: the [`Publisher`](super::Publisher) of the slot it serves (which also
//! owns its checkpoint directory) and its own state between runs. Everything else comes
//! from the [`JobContext`] the trainer passes to each call. The trainer decides when to
//! ask, runs one job at a time on its worker thread, catches panics, keeps the statistics
//! and publishes the events of the [`JobReport`].

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use arc_swap::ArcSwap;
use foresight_proto::{AgentSpec, EventKind};

use super::{Checkpointed, Events, TrainerOptions};
use crate::model::checkpoint::CheckpointError;
use crate::model::ModelError;
use crate::store::SharedStore;

/// A read handle on an agent's current spec (the agent swaps in a new one on
/// reconfiguration; a job reads it when it starts).
pub type SpecHandle = Arc<ArcSwap<AgentSpec>>;

/// What every job of one agent is given.
pub struct JobContext {
    /// The agent's name (for logs).
    pub agent: String,
    /// The agent's current spec.
    pub spec: SpecHandle,
    /// The agent's committed transitions (the replay store; hold its lock only to copy).
    pub transitions: Arc<SharedStore>,
    /// Where the job's announcements go (the trainer publishes the [`JobReport`]'s).
    pub events: Events,
    /// The trainer's private thread pool (run parallel work inside `pool.install`), whose
    /// threads run at the lowered priority of [`JobContext::priority`].
    pub pool: rayon::ThreadPool,
    /// The scheduling priority of the trainer's threads.
    pub priority: TrainerOptions,
}

impl JobContext {
    /// The spec now.
    pub fn spec(&self) -> Arc<AgentSpec> {
        self.spec.load_full()
    }

    /// Transitions stored now.
    pub fn stored(&self) -> u64 {
        self.transitions.lock().len()
    }
}

/// The trainer's bookkeeping of one job, for its [`LearningJob::due`] decision.
#[derive(Debug, Clone, Copy)]
pub struct JobClock {
    /// New transitions committed since the job last started.
    pub pending: u64,
    /// Episodes ended (their terminal or truncated transition committed) since the job
    /// last started.
    pub pending_episodes: u64,
    /// When the job last started (or the trainer was created).
    pub last_run: Instant,
}

/// A job's answer to "should you run now?".
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Due {
    /// Run it now.
    Now,
    /// Not yet: ask again after this long at the latest (`None`: when something changes:
    /// new data, a config change, or the trainer's idle poll).
    Later(Option<Duration>),
}

/// One kind of learning job of an agent (dynamics-model fit, policy fit, …).
pub trait LearningJob: Send {
    /// A short name, for logs.
    fn name(&self) -> &'static str;

    /// Whether the job should run now (called with the trainer's schedule lock held: be
    /// quick; the clock is reset when the answer is [`Due::Now`]).
    fn due(&self, ctx: &JobContext, clock: &JobClock) -> Due;

    /// Runs the job once: learns, then publishes (checkpoint first, then the slot) through
    /// its [`Publisher`](super::Publisher). A failure leaves whatever is served in place. A
    /// panic is caught by the trainer and reported as [`TrainError::Panicked`].
    fn run(&mut self, ctx: &JobContext) -> Result<JobReport, TrainError>;

    /// What the job serves, for the checkpoint written at shutdown.
    fn checkpointed(&self) -> Option<Arc<dyn Checkpointed>> {
        None
    }
}

/// What a successful run did.
#[derive(Debug)]
pub struct JobReport {
    /// Final training loss, for the status.
    pub loss: Option<f32>,
    /// Best validation loss, for the status.
    pub validation: Option<f32>,
    /// Epochs run.
    pub epochs: u32,
    /// What was published, if anything.
    pub published: Option<Publication>,
}

/// A publication, announced by the trainer: `event` with `message`, then
/// `checkpoint_written` ("checkpoint of {what} written to …") or, if the checkpoint failed,
/// `training_failed` ("{what} is served but its checkpoint failed: …").
#[derive(Debug)]
pub struct Publication {
    /// What was published, as the events name it (`"model v7"`).
    pub what: String,
    /// The event announcing it.
    pub event: EventKind,
    /// The event's message.
    pub message: String,
    /// Where its checkpoint went, or why it failed (it is served either way).
    pub checkpoint: Result<PathBuf, CheckpointError>,
}

/// Why a learning job (or the trainer around it) failed. Displayed in the
/// `training_failed` event and the status' `last_error`.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The fit itself failed.
    #[error("fit on {rows} transitions: {source}")]
    Fit {
        /// Rows trained on.
        rows: usize,
        /// The model's error.
        source: ModelError,
    },
    /// The loss is not finite: nothing is published.
    #[error("training diverged (loss {loss}); the previous model keeps serving")]
    Diverged {
        /// The final loss.
        loss: f32,
    },
    /// Writing a checkpoint failed.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// The planner failed while relabelling a policy episode's states.
    #[error("relabelling: {0}")]
    Relabel(String),
    /// The job panicked.
    #[error("the training job panicked: {0}")]
    Panicked(String),
    /// The trainer's thread pool could not be built.
    #[error("could not build the training pool: {0}")]
    Pool(String),
    /// The trainer's thread could not be started.
    #[error("could not start the training thread: {0}")]
    Thread(std::io::Error),
}
