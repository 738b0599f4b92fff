//! The messages of the Foresight protocol.
//!
//! Each struct documents its wire layout as a table of fields in order; the encoding of each
//! field type is in the [crate-level table](crate#encoding). Structs that are also read from
//! configuration files (TOML, JSON5) use `snake_case` names there; enums are written
//! externally tagged (`"icem"`, or `{ ensemble = { ... } }`).

use serde::{Deserialize, Serialize};

use crate::PROTOCOL_VERSION;

fn proto_version() -> u16 {
    PROTOCOL_VERSION
}

// ---------------------------------------------------------------------------------------------
// Acting
// ---------------------------------------------------------------------------------------------

/// Which controller should answer an [`ActRequest`].
///
/// Wire: `u32` — `0` plan, `1` policy, `2` auto.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ActMode {
    /// Run the model-predictive planner (warm-started by the agent's policy when its
    /// [`PolicySpec::variant`] uses warm starts). A request whose `deadline_us` the planner
    /// cannot meet (or that the daemon would refuse as `unavailable` because its compute pool
    /// is full) is answered by the policy, if the agent has one, with
    /// [`Controller::PolicyReflex`].
    Plan,
    /// Answer from the agent's current policy alone (no planning, microseconds). An agent
    /// without a `policy` section answers with the error `no_policy`.
    Policy,
    /// Follow the agent's schedule: without a policy, plan; with one (APEX, thesis
    /// Alg. 3), `planner_episodes` planner episodes, then one episode acted by the policy
    /// whose states the trainer relabels with the planner's actions (DAgger variants), and
    /// so on. The reply's `controller` says which acted. The first policy episode comes
    /// once a trained policy is served.
    #[default]
    Auto,
}

/// A goal for goal-conditioned agents: which task (space) and the target values.
///
/// | field | type |
/// | --- | --- |
/// | `task` | `u32` |
/// | `values` | `Vec<f32>` |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Goal {
    /// Index of the task (a task space or a declarative goal term).
    pub task: u32,
    /// Target values, one per coordinate of the task.
    pub values: Vec<f32>,
}

/// `<prefix>/agents/<agent>/act` query: the current observation, answered by an [`ActReply`].
///
/// | field | type | meaning |
/// | --- | --- | --- |
/// | `version` | `u16` | [`PROTOCOL_VERSION`] |
/// | `episode` | `u64` | client-chosen episode id; planner memory is kept per episode |
/// | `step` | `u32` | step index inside the episode, from 0 |
/// | `observation` | `Vec<f32>` | length = the agent's `obs_dim` |
/// | `goal` | `Option<Goal>` | for goal-conditioned costs |
/// | `mode` | [`ActMode`] | |
/// | `deadline_us` | `Option<u64>` | planning budget in µs, counted from when the daemon receives the query |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActRequest {
    /// Protocol version.
    pub version: u16,
    /// Episode id chosen by the client.
    pub episode: u64,
    /// Step index inside the episode.
    pub step: u32,
    /// Current observation.
    pub observation: Vec<f32>,
    /// Optional goal.
    pub goal: Option<Goal>,
    /// Which controller to use.
    pub mode: ActMode,
    /// Optional planning deadline in microseconds from receipt.
    pub deadline_us: Option<u64>,
}

impl ActRequest {
    /// A plan-or-policy request with no goal and no deadline.
    pub fn new(episode: u64, step: u32, observation: Vec<f32>) -> Self {
        Self {
            version: PROTOCOL_VERSION,
            episode,
            step,
            observation,
            goal: None,
            mode: ActMode::Auto,
            deadline_us: None,
        }
    }
}

/// Which controller produced an action.
///
/// Wire: `u32` — `0` planner, `1` policy, `2` policy reflex, `3` CWYC skill.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Controller {
    /// The model-predictive planner.
    Planner,
    /// The extracted neural-network policy (asked for by `mode`, or the schedule of `auto`).
    Policy,
    /// The policy, answering a planning request that could not be planned in time (its
    /// deadline would pass, or the compute pool was full).
    PolicyReflex,
    /// A CWYC agent's skill for the active sub-task ([`ActReply::cwyc`]).
    Cwyc,
}

/// Answer to an [`ActRequest`].
///
/// | field | type | meaning |
/// | --- | --- | --- |
/// | `version` | `u16` | |
/// | `episode` | `u64` | echoed |
/// | `step` | `u32` | echoed |
/// | `action` | `Vec<f32>` | length = `act_dim`, inside the action bounds |
/// | `controller` | [`Controller`] | |
/// | `model_version` | `u64` | version of the model snapshot used (0 = ground truth / untrained) |
/// | `planning_us` | `u64` | time spent planning |
/// | `iterations` | `u32` | optimizer iterations completed |
/// | `predicted_cost` | `f32` | cost of the chosen plan under the model |
/// | `aleatoric` | `f32` | Σ_h √𝔄_h of the chosen plan (0 without a probabilistic model) |
/// | `epistemic` | `f32` | Σ_h √𝔈_h of the chosen plan (0 without an ensemble) |
/// | `policy_version` | `u64` | version of the agent's policy snapshot served now (0 = untrained or no policy); the one that acted when `controller` is a policy |
/// | `cwyc` | `Option<CwycStep>` | a CWYC agent's trial: final task and goal, active sub-task and sub-goal |
///
/// A policy answer has `iterations = 0`, `predicted_cost = aleatoric = epistemic = 0` and
/// `planning_us` the policy's inference time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActReply {
    /// Protocol version.
    pub version: u16,
    /// Episode id of the request.
    pub episode: u64,
    /// Step of the request.
    pub step: u32,
    /// The action to execute.
    pub action: Vec<f32>,
    /// Which controller produced it.
    pub controller: Controller,
    /// Model snapshot version used.
    pub model_version: u64,
    /// Planning time in microseconds.
    pub planning_us: u64,
    /// Optimizer iterations completed.
    pub iterations: u32,
    /// Predicted cost of the chosen plan.
    pub predicted_cost: f32,
    /// Aleatoric uncertainty of the chosen plan.
    pub aleatoric: f32,
    /// Epistemic uncertainty of the chosen plan.
    pub epistemic: f32,
    /// Version of the agent's policy (0 = untrained or none).
    pub policy_version: u64,
    /// A CWYC agent's trial state at this step (none for other agents).
    pub cwyc: Option<CwycStep>,
}

/// Where a CWYC agent's trial stands at one step ([`ActReply::cwyc`]).
///
/// | field | type | meaning |
/// | --- | --- | --- |
/// | `trial` | `u64` | the trial's number within the agent, from 0 |
/// | `trial_step` | `u32` | steps of the trial before this one |
/// | `final_task` | `u32` | `T*`, picked by the scheduler at the trial's first step (or the request's goal) |
/// | `goal` | `Vec<f32>` | `T*`'s goal |
/// | `task` | `u32` | the active sub-task (the skill that acts) |
/// | `sub_goal` | `Vec<f32>` | its goal (`goal` once `task` is `T*`) |
/// | `reached` | `bool` | this observation reached `T*`'s goal: the trial is over, a success, and the client should end the episode (the action is still the skill's) |
/// | `snapshot` | `u64` | version of the learned state that acted |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CwycStep {
    /// Trial number within the agent.
    pub trial: u64,
    /// Steps of the trial before this one.
    pub trial_step: u32,
    /// The final task.
    pub final_task: u32,
    /// Its goal.
    pub goal: Vec<f32>,
    /// The active sub-task.
    pub task: u32,
    /// The active sub-goal.
    pub sub_goal: Vec<f32>,
    /// The observation reached the final goal: the trial succeeded.
    pub reached: bool,
    /// Version of the learned state that acted.
    pub snapshot: u64,
}

// ---------------------------------------------------------------------------------------------
// Transitions
// ---------------------------------------------------------------------------------------------

/// One environment transition.
///
/// | field | type |
/// | --- | --- |
/// | `episode` | `u64` |
/// | `step` | `u32` |
/// | `observation` | `Vec<f32>` (`obs_dim`) |
/// | `action` | `Vec<f32>` (`act_dim`) |
/// | `reward` | `f32` |
/// | `next_observation` | `Vec<f32>` (`obs_dim`) |
/// | `terminated` | `bool` |
/// | `truncated` | `bool` |
///
/// `(episode, step)` identifies a transition: the daemon stores each at most once.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    /// Episode id.
    pub episode: u64,
    /// Step index inside the episode.
    pub step: u32,
    /// Observation before the action.
    pub observation: Vec<f32>,
    /// Action taken.
    pub action: Vec<f32>,
    /// Reward received.
    pub reward: f32,
    /// Observation after the action.
    pub next_observation: Vec<f32>,
    /// The episode ended in a terminal state.
    pub terminated: bool,
    /// The episode was cut short (time limit).
    pub truncated: bool,
}

/// `<prefix>/agents/<agent>/ingest` query (acknowledged) or `…/transitions` publication
/// (fire-and-forget).
///
/// | field | type |
/// | --- | --- |
/// | `version` | `u16` |
/// | `transitions` | `Vec<Transition>`, at most [`MAX_BATCH_TRANSITIONS`](crate::MAX_BATCH_TRANSITIONS) |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransitionBatch {
    /// Protocol version.
    pub version: u16,
    /// The transitions.
    pub transitions: Vec<Transition>,
}

impl TransitionBatch {
    /// Wraps transitions in a batch of the current version.
    pub fn new(transitions: Vec<Transition>) -> Self {
        Self {
            version: PROTOCOL_VERSION,
            transitions,
        }
    }
}

/// Answer to an `ingest` query: the batch is durably stored.
///
/// | field | type | meaning |
/// | --- | --- | --- |
/// | `version` | `u16` | |
/// | `accepted` | `u32` | transitions newly stored |
/// | `duplicates` | `u32` | transitions already stored before (same episode and step), skipped |
/// | `stored_total` | `u64` | transitions the agent holds now |
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct IngestAck {
    /// Protocol version.
    pub version: u16,
    /// Newly stored transitions.
    pub accepted: u32,
    /// Already-known transitions skipped.
    pub duplicates: u32,
    /// Total stored transitions.
    pub stored_total: u64,
}

// ---------------------------------------------------------------------------------------------
// Status and events
// ---------------------------------------------------------------------------------------------

/// Answer to a `<prefix>/agents/<agent>/status` query (the query has no payload).
///
/// | field | type |
/// | --- | --- |
/// | `version` | `u16` |
/// | `name` | `String` |
/// | `model_version` | `u64` |
/// | `transitions` | `u64` |
/// | `episodes` | `u64` |
/// | `training` | `bool` |
/// | `trainings_done` | `u64` |
/// | `last_train_loss` | `Option<f32>` |
/// | `last_validation` | `Option<f32>` |
/// | `last_error` | `Option<String>` |
/// | `acts` | `u64` |
/// | `act_p50_us` | `u64` |
/// | `act_p99_us` | `u64` |
/// | `mean_iterations` | `f32` |
/// | `live_episodes` | `u32` |
/// | `episodes_finished` | `u64` |
/// | `episodes_trained` | `u64` |
/// | `episodes_evicted` | `u64` |
/// | `uptime_s` | `u64` |
/// | `policy_version` | `u64` | policy served now (0 = untrained or no policy) |
/// | `policy_labels` | `u64` | state–action labels the policy learns from (planner actions and DAgger relabels), durably stored |
/// | `policy_acts` | `u64` | `act` queries answered by the policy (including reflexes) |
/// | `cwyc` | `Option<CwycStatus>` | a CWYC agent's learning |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AgentStatus {
    /// Protocol version.
    pub version: u16,
    /// Agent name.
    pub name: String,
    /// Version of the model currently served (0 = none trained / ground truth).
    pub model_version: u64,
    /// Transitions stored.
    pub transitions: u64,
    /// Distinct episodes stored.
    pub episodes: u64,
    /// A training job is running now.
    pub training: bool,
    /// Training jobs completed.
    pub trainings_done: u64,
    /// Training loss of the last job.
    pub last_train_loss: Option<f32>,
    /// Validation score (held-out NLL) of the last job.
    pub last_validation: Option<f32>,
    /// Last training or storage error.
    pub last_error: Option<String>,
    /// `act` queries answered.
    pub acts: u64,
    /// Median `act` latency in µs (receipt to reply).
    pub act_p50_us: u64,
    /// 99th percentile `act` latency in µs.
    pub act_p99_us: u64,
    /// Mean optimizer iterations per `act` query.
    pub mean_iterations: f32,
    /// Episodes with live planner memory: acted on, not yet ended by a terminal or
    /// truncated transition, not evicted.
    pub live_episodes: u32,
    /// Episodes ended (a terminal or truncated transition acknowledged) since the agent was
    /// loaded.
    pub episodes_finished: u64,
    /// Of `episodes_finished`, how many the data of the last successful training job
    /// covered: a client that ended an episode waits until this reaches the
    /// `episodes_finished` it read after its last ingest.
    pub episodes_trained: u64,
    /// Episodes whose planner memory was evicted (least recently used first) because the
    /// agent or the daemon held its cap of live episodes; their next act starts afresh.
    pub episodes_evicted: u64,
    /// Seconds since the agent was loaded.
    pub uptime_s: u64,
    /// Version of the policy served now (0 = untrained or no policy).
    pub policy_version: u64,
    /// Durably stored policy labels.
    pub policy_labels: u64,
    /// `act` queries answered by the policy.
    pub policy_acts: u64,
    /// A CWYC agent's learning (none for other agents).
    pub cwyc: Option<CwycStatus>,
}

/// What a CWYC agent has learned ([`AgentStatus::cwyc`]).
///
/// | field | type | meaning |
/// | --- | --- | --- |
/// | `tasks` | `Vec<String>` | the task spaces' names |
/// | `trials` | `u64` | trials learned from |
/// | `env_steps` | `u64` | environment steps of those trials |
/// | `competence` | `f32` | mean success rate over the tasks (eq. 3.24) |
/// | `success_rates` | `Vec<f32>` | per task, over its last attempts (eq. 3.4) |
/// | `probabilities` | `Vec<f32>` | the scheduler's probability of each task (eq. 3.11) |
/// | `planner` | `Vec<f32>` | B row by row: row `k` is `[B_{k,start}, B_{k,0}, …]` (eq. 3.13) |
/// | `skill_updates` | `u64` | SAC updates done, all skills |
/// | `snapshot` | `u64` | version of the learned state acting reads |
/// | `mastered` | `Vec<bool>` | per task: its success rate has reached the mastery level |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CwycStatus {
    /// Task names.
    pub tasks: Vec<String>,
    /// Trials learned from.
    pub trials: u64,
    /// Environment steps learned from.
    pub env_steps: u64,
    /// Overall competence.
    pub competence: f32,
    /// Success rate per task.
    pub success_rates: Vec<f32>,
    /// Scheduler probability per task.
    pub probabilities: Vec<f32>,
    /// The planner matrix B, row by row.
    pub planner: Vec<f32>,
    /// SAC updates, all skills.
    pub skill_updates: u64,
    /// Version of the served learned state.
    pub snapshot: u64,
    /// Tasks mastered.
    pub mastered: Vec<bool>,
}

/// What an [`Event`] reports.
///
/// Wire: `u32` — `0` model updated, `1` checkpoint written, `2` training failed,
/// `3` store recovered, `4` store quarantined, `5` agent created, `6` config changed,
/// `7` agent refused, `8` agent deleted, `9` policy updated, `10` task mastered.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// A new model snapshot is served.
    ModelUpdated,
    /// A checkpoint was written to disk.
    CheckpointWritten,
    /// A training job failed (the previous model keeps serving).
    TrainingFailed,
    /// The replay log had a torn or corrupt tail and was repaired.
    StoreRecovered,
    /// A corrupt file was moved aside.
    StoreQuarantined,
    /// An agent was created.
    AgentCreated,
    /// The agent's configuration changed.
    ConfigChanged,
    /// A persisted agent was not loaded at start (its spec is over the daemon's limits or
    /// does not open); the other agents are served.
    AgentRefused,
    /// The agent was deleted.
    AgentDeleted,
    /// A new policy snapshot is served (the message names its version).
    PolicyUpdated,
    /// A CWYC agent's success rate on a task reached its mastery level (the message names
    /// the task).
    TaskMastered,
}

/// Published on `<prefix>/agents/<agent>/events`.
///
/// | field | type |
/// | --- | --- |
/// | `version` | `u16` |
/// | `agent` | `String` |
/// | `seq` | `u64` (per agent, from 0, increasing) |
/// | `unix_ms` | `u64` |
/// | `kind` | [`EventKind`] |
/// | `model_version` | `u64` |
/// | `message` | `String` |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Event {
    /// Protocol version.
    pub version: u16,
    /// Agent name.
    pub agent: String,
    /// Sequence number.
    pub seq: u64,
    /// Wall-clock time in ms since the Unix epoch.
    pub unix_ms: u64,
    /// What happened.
    pub kind: EventKind,
    /// Model version after the event.
    pub model_version: u64,
    /// Human-readable detail.
    pub message: String,
}

/// Query payload on `<prefix>/admin/delete`: deletes an agent. The reply is the
/// [`AgentList`] of the agents left.
///
/// | field | type | meaning |
/// | --- | --- | --- |
/// | `version` | `u16` | |
/// | `name` | `String` | the agent to delete |
/// | `remove_data` | `bool` | also remove its data directory (replay log, checkpoints); otherwise it is moved aside to `agents/.deleted/<name>-<unix ms>` |
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct DeleteAgent {
    /// Protocol version.
    pub version: u16,
    /// The agent to delete.
    pub name: String,
    /// Remove the data directory instead of keeping it aside.
    pub remove_data: bool,
}

/// Answer to an empty query on `<prefix>/admin/agents`: the hosted agents' names.
///
/// | field | type |
/// | --- | --- |
/// | `version` | `u16` |
/// | `agents` | `Vec<String>` |
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct AgentList {
    /// Protocol version.
    pub version: u16,
    /// Agent names, sorted.
    pub agents: Vec<String>,
}

// ---------------------------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------------------------

/// Stable numeric error codes. The number is what goes on the wire (in [`ErrorReply::code`]);
/// codes are never renumbered, only appended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u16)]
pub enum ErrorCode {
    /// 1 — the payload does not decode as the expected message.
    Decode = 1,
    /// 2 — the message's protocol version is not [`PROTOCOL_VERSION`].
    VersionMismatch = 2,
    /// 3 — a vector has the wrong length for the agent's spec.
    WrongLength = 3,
    /// 4 — a value is NaN or infinite.
    NonFinite = 4,
    /// 5 — no agent of that name is hosted.
    UnknownAgent = 5,
    /// 6 — too many transitions in a batch, or a payload over the size limit.
    TooLarge = 6,
    /// 7 — an agent spec is invalid.
    InvalidSpec = 7,
    /// 8 — an agent of that name exists already.
    AgentExists = 8,
    /// 9 — a configuration patch is invalid.
    InvalidConfig = 9,
    /// 10 — the daemon could not make the data durable; nothing was acknowledged.
    Storage = 10,
    /// 11 — the daemon is shutting down or overloaded; retry later.
    Unavailable = 11,
    /// 12 — an unexpected internal failure.
    Internal = 12,
    /// 13 — the spec or request is over one of the daemon's resource limits (the message
    /// names the limit, the computed cost and the spec fields that drive it).
    OverLimit = 13,
    /// 14 — a `policy` request to an agent that has no policy.
    NoPolicy = 14,
    /// 15 — a goal for a task the agent does not have.
    UnknownTask = 15,
}

impl ErrorCode {
    /// All codes, in numeric order.
    pub const ALL: [ErrorCode; 15] = [
        ErrorCode::Decode,
        ErrorCode::VersionMismatch,
        ErrorCode::WrongLength,
        ErrorCode::NonFinite,
        ErrorCode::UnknownAgent,
        ErrorCode::TooLarge,
        ErrorCode::InvalidSpec,
        ErrorCode::AgentExists,
        ErrorCode::InvalidConfig,
        ErrorCode::Storage,
        ErrorCode::Unavailable,
        ErrorCode::Internal,
        ErrorCode::OverLimit,
        ErrorCode::NoPolicy,
        ErrorCode::UnknownTask,
    ];

    /// The numeric wire value.
    pub fn as_u16(self) -> u16 {
        self as u16
    }

    /// The code for a wire value, if known.
    pub fn from_u16(v: u16) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.as_u16() == v)
    }

    /// A stable snake_case name, for logs and CLI output.
    pub fn name(self) -> &'static str {
        match self {
            ErrorCode::Decode => "decode",
            ErrorCode::VersionMismatch => "version_mismatch",
            ErrorCode::WrongLength => "wrong_length",
            ErrorCode::NonFinite => "non_finite",
            ErrorCode::UnknownAgent => "unknown_agent",
            ErrorCode::TooLarge => "too_large",
            ErrorCode::InvalidSpec => "invalid_spec",
            ErrorCode::AgentExists => "agent_exists",
            ErrorCode::InvalidConfig => "invalid_config",
            ErrorCode::Storage => "storage",
            ErrorCode::Unavailable => "unavailable",
            ErrorCode::Internal => "internal",
            ErrorCode::OverLimit => "over_limit",
            ErrorCode::NoPolicy => "no_policy",
            ErrorCode::UnknownTask => "unknown_task",
        }
    }
}

/// Payload of every Zenoh `reply_err`.
///
/// | field | type | meaning |
/// | --- | --- | --- |
/// | `version` | `u16` | |
/// | `code` | `u16` | an [`ErrorCode`] value |
/// | `message` | `String` | what was wrong, for a human |
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ErrorReply {
    /// Protocol version.
    pub version: u16,
    /// Stable error code ([`ErrorCode`] as `u16`).
    pub code: u16,
    /// Description.
    pub message: String,
}

impl ErrorReply {
    /// An error reply of the current version.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            version: PROTOCOL_VERSION,
            code: code.as_u16(),
            message: message.into(),
        }
    }

    /// The typed code, if known to this version.
    pub fn error_code(&self) -> Option<ErrorCode> {
        ErrorCode::from_u16(self.code)
    }
}

// ---------------------------------------------------------------------------------------------
// Agent specification
// ---------------------------------------------------------------------------------------------

/// Everything that defines a hosted agent. Sent as the payload of an `<prefix>/admin/agents`
/// query to create one (answered with the effective spec, defaults filled in), returned by
/// the `config` queryable, and written in the daemon's config file under `[[agents]]`.
///
/// | field | type | meaning |
/// | --- | --- | --- |
/// | `version` | `u16` | |
/// | `name` | `String` | `[A-Za-z0-9_-]{1,64}` |
/// | `env` | `Option<String>` | an environment of the `envs` registry (ground-truth model, named cost, defaults for dimensions and bounds) |
/// | `obs_dim` | `u32` | 0 = take from `env` |
/// | `act_dim` | `u32` | 0 = take from `env` |
/// | `action_low` | `Vec<f32>` | empty = take from `env` |
/// | `action_high` | `Vec<f32>` | empty = take from `env` |
/// | `model` | [`ModelSpec`] | |
/// | `planner` | [`PlannerSpec`] | |
/// | `cost` | [`CostSpec`] | |
/// | `training` | [`TrainingSpec`] | |
/// | `seed` | `u64` | all of the agent's randomness derives from it |
/// | `policy` | `Option<PolicySpec>` | an extracted neural-network policy (APEX); none by default |
/// | `cwyc` | `Option<CwycSpec>` | serve a CWYC agent (curious task planning over the env's task spaces) instead of the planner; none by default |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentSpec {
    /// Protocol version.
    #[serde(default = "proto_version")]
    pub version: u16,
    /// Agent name.
    pub name: String,
    /// Environment name in the `envs` registry.
    #[serde(default)]
    pub env: Option<String>,
    /// Observation dimension (0 = from `env`).
    #[serde(default)]
    pub obs_dim: u32,
    /// Action dimension (0 = from `env`).
    #[serde(default)]
    pub act_dim: u32,
    /// Lower action bounds (empty = from `env`).
    #[serde(default)]
    pub action_low: Vec<f32>,
    /// Upper action bounds (empty = from `env`).
    #[serde(default)]
    pub action_high: Vec<f32>,
    /// Dynamics model.
    #[serde(default)]
    pub model: ModelSpec,
    /// Planner.
    #[serde(default)]
    pub planner: PlannerSpec,
    /// Cost.
    #[serde(default)]
    pub cost: CostSpec,
    /// Training schedule.
    #[serde(default)]
    pub training: TrainingSpec,
    /// Seed of all randomness of the agent.
    #[serde(default)]
    pub seed: u64,
    /// The agent's extracted policy, if any.
    #[serde(default)]
    pub policy: Option<PolicySpec>,
    /// Serve a CWYC agent (its `env` must have task spaces).
    #[serde(default)]
    pub cwyc: Option<CwycSpec>,
}

/// A CWYC agent (thesis ch. 3): the daemon picks each trial's final task and goal, acts
/// with the skill of the active sub-task, and learns from the transitions the client
/// streams, in trainer jobs while acting goes on.
///
/// | field | type | default | meaning |
/// | --- | --- | --- | --- |
/// | `config` | `String` | `""` | the algorithm's hyper-parameters as JSON (the server's `CwycConfig`: `sac`, `surprise`, `progress`, `scheduler`, `planner`, `goals`, `her`, `planning`, `delta`, `surprise_enabled`, `skip_reached`); fields left out take Table B.1's values, unknown ones are refused |
/// | `trial_steps` | `u32` | 0 | steps per trial (0 = the environment's episode limit) |
/// | `mastery` | `f32` | 0.8 | success rate at which a task counts as mastered (a `task_mastered` event) |
/// | `checkpoint_every_trials` | `u32` | 10 | trials between checkpoints of the learned state |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CwycSpec {
    /// Hyper-parameters as JSON (empty = the defaults).
    pub config: String,
    /// Steps per trial (0 = the environment's limit).
    pub trial_steps: u32,
    /// Mastery level of a task's success rate.
    pub mastery: f32,
    /// Trials between checkpoints.
    pub checkpoint_every_trials: u32,
}

impl Default for CwycSpec {
    fn default() -> Self {
        Self {
            config: String::new(),
            trial_steps: 0,
            mastery: 0.8,
            checkpoint_every_trials: 10,
        }
    }
}

impl AgentSpec {
    /// A spec with defaults for everything but the name and environment.
    pub fn for_env(name: impl Into<String>, env: impl Into<String>) -> Self {
        Self {
            version: PROTOCOL_VERSION,
            name: name.into(),
            env: Some(env.into()),
            obs_dim: 0,
            act_dim: 0,
            action_low: Vec::new(),
            action_high: Vec::new(),
            model: ModelSpec::default(),
            planner: PlannerSpec::default(),
            cost: CostSpec::default(),
            training: TrainingSpec::default(),
            seed: 0,
            policy: None,
            cwyc: None,
        }
    }
}

/// The dynamics model an agent plans on.
///
/// Wire: `u32` variant — `0` ground truth (no fields), `1` ensemble followed by an
/// [`EnsembleSpec`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ModelSpec {
    /// A copy of the agent's `env` set to the observed state (the observation must be the
    /// full state).
    #[default]
    GroundTruth,
    /// A learned probabilistic ensemble (PETS / PETSUS).
    Ensemble(EnsembleSpec),
}

/// Hidden-layer activation.
///
/// Wire: `u32` — `0` SiLU, `1` ReLU, `2` tanh, `3` identity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// x·σ(x).
    #[default]
    Silu,
    /// max(0, x).
    Relu,
    /// tanh(x).
    Tanh,
    /// x.
    Identity,
}

/// Where an ensemble's aleatoric uncertainty 𝔄_h is taken (thesis 5.2.4), in variance
/// form: the members' predicted variance on the PETSUS mean path (eq. 5.15), or the
/// predicted variance at each sampled particle, averaged over the particles (eq. 5.13 in
/// variance form). At the particles, 𝔄 grows where particles diverge into a noisy region
/// that the members' mean predictions do not reach.
///
/// Wire: `u32` — `0` mean path, `1` particles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum AleatoricAt {
    /// `(1/E) Σ_k Σᵏ` at the members' mean-path states.
    #[default]
    MeanPath,
    /// `(1/P) Σ_j Σ^{k(j)}` at the sampled particle states.
    Particles,
}

/// How particles travel through the ensemble during planning (thesis 5.2.3).
///
/// Wire: `u32` — `0` TS1, `1` TSinf, `2` expectation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Propagation {
    /// Each particle is reassigned to a random member at every step.
    #[default]
    Ts1,
    /// Each particle keeps its member for the whole horizon.
    TsInf,
    /// Particles follow the mean prediction of their member (no sampling).
    Expectation,
}

/// A learned probabilistic ensemble.
///
/// | field | type | default |
/// | --- | --- | --- |
/// | `members` | `u32` | 5 |
/// | `hidden_layers` | `u32` | 4 |
/// | `hidden_width` | `u32` | 200 |
/// | `activation` | [`Activation`] | SiLU |
/// | `propagation` | [`Propagation`] | TS1 |
/// | `particles` | `u32` | 20 (particles per candidate sequence) |
/// | `predict_reward` | `bool` | false |
/// | `min_logvar` | `f32` | −10 |
/// | `max_logvar` | `f32` | 0.5 |
/// | `learning_rate` | `f32` | 1e-3 |
/// | `weight_decay` | `f32` | 5e-5 |
/// | `batch_size` | `u32` | 256 |
/// | `aleatoric_at` | [`AleatoricAt`] | mean path |
///
/// [`EnsembleSpec::table_d1`] is the thesis' ThreeBridges model (Table D.1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnsembleSpec {
    /// Ensemble members.
    pub members: u32,
    /// Hidden layers per member.
    pub hidden_layers: u32,
    /// Units per hidden layer.
    pub hidden_width: u32,
    /// Hidden activation.
    pub activation: Activation,
    /// Particle propagation.
    pub propagation: Propagation,
    /// Particles per candidate action sequence.
    pub particles: u32,
    /// Also predict the reward (enables the learned-reward cost).
    pub predict_reward: bool,
    /// Lower soft bound of the predicted log-variance.
    pub min_logvar: f32,
    /// Upper soft bound of the predicted log-variance.
    pub max_logvar: f32,
    /// AdamW learning rate.
    pub learning_rate: f32,
    /// AdamW weight decay.
    pub weight_decay: f32,
    /// Minibatch size.
    pub batch_size: u32,
    /// Where the aleatoric uncertainty is taken (RAZER's 𝔄, eq. 5.13 or 5.15).
    pub aleatoric_at: AleatoricAt,
}

impl EnsembleSpec {
    /// The ensemble of thesis Table D.1 (ThreeBridges): 5 members of 6 × 400 SiLU, TS1,
    /// log-variance bounds −10 and 4, learning rate 2e-3, weight decay 1e-5, batch 512
    /// (the table's gradient-norm clip 2 is the fit's default; its 25 epochs are the
    /// training spec's).
    pub fn table_d1() -> Self {
        Self {
            members: 5,
            hidden_layers: 6,
            hidden_width: 400,
            activation: Activation::Silu,
            propagation: Propagation::Ts1,
            min_logvar: -10.0,
            max_logvar: 4.0,
            learning_rate: 2e-3,
            weight_decay: 1e-5,
            batch_size: 512,
            ..Self::default()
        }
    }
}

impl Default for EnsembleSpec {
    fn default() -> Self {
        Self {
            members: 5,
            hidden_layers: 4,
            hidden_width: 200,
            activation: Activation::Silu,
            propagation: Propagation::Ts1,
            particles: 20,
            predict_reward: false,
            min_logvar: -10.0,
            max_logvar: 0.5,
            learning_rate: 1e-3,
            weight_decay: 5e-5,
            batch_size: 256,
            aleatoric_at: AleatoricAt::MeanPath,
        }
    }
}

/// The trajectory optimizer.
///
/// Wire: `u32` — `0` random shooting, `1` CEM, `2` CEM_MPC, `3` CEM_PETS, `4` iCEM, `5` MPPI.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum PlannerKind {
    /// Best of `budget` random sequences.
    RandomShooting,
    /// Plain CEM.
    Cem,
    /// CEM with momentum, truncated normal and shift initialisation (thesis eq. 4.8–4.10).
    CemMpc,
    /// CEM_MPC with bounds at ±2σ and σ ≤ b/2 (Chua et al. 2018).
    CemPets,
    /// iCEM (thesis Alg. 2).
    #[default]
    Icem,
    /// Model-predictive path integral control.
    Mppi,
}

/// Planner settings.
///
/// | field | type | default | meaning |
/// | --- | --- | --- | --- |
/// | `kind` | [`PlannerKind`] | iCEM | |
/// | `budget` | `u32` | 300 | trajectories per step; picks iterations/population from thesis Table 4.1 |
/// | `horizon` | `u32` | 30 | |
/// | `iterations` | `u32` | 0 | 0 = from `budget` |
/// | `population` | `u32` | 0 | 0 = from `budget` |
/// | `elites` | `u32` | 10 | K |
/// | `init_std` | `f32` | 0.5 | σ_init, as a fraction of half the action range |
/// | `momentum` | `f32` | 0.1 | α |
/// | `decay` | `f32` | 1.25 | γ |
/// | `keep_elites` | `f32` | 0.3 | ζ |
/// | `beta` | `f32` | 2.0 | colored-noise exponent |
/// | `temperature` | `f32` | 1.0 | MPPI λ |
/// | `episode_idle_s` | `u32` | 300 | planner memory of an episode idle longer is evicted |
/// | `ground_truth_particles` | `u32` | 1 | noisy copies per candidate when the model is [`ModelSpec::GroundTruth`] (the ensemble's are [`EnsembleSpec::particles`]) |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerSpec {
    /// Optimizer.
    pub kind: PlannerKind,
    /// Trajectories per planning step.
    pub budget: u32,
    /// Planning horizon.
    pub horizon: u32,
    /// Iterations per step (0 = from budget).
    pub iterations: u32,
    /// Samples in the first iteration (0 = from budget).
    pub population: u32,
    /// Elite-set size.
    pub elites: u32,
    /// Initial standard deviation, relative to half the action range.
    pub init_std: f32,
    /// Momentum of the distribution update.
    pub momentum: f32,
    /// Population decay per iteration.
    pub decay: f32,
    /// Fraction of elites kept across iterations and steps.
    pub keep_elites: f32,
    /// Colored-noise exponent β.
    pub beta: f32,
    /// MPPI temperature.
    pub temperature: f32,
    /// Idle time after which an episode's planner memory is evicted.
    pub episode_idle_s: u32,
    /// Particles per candidate on a ground-truth model: independent noisy copies of the
    /// environment (common random numbers across candidates). 1 suits a deterministic
    /// environment; a noisy one (ThreeBridges' wind, NoisyPickPlace's grip) needs more for
    /// the expected cost and RAZER's aleatoric and safety terms to see its noise. Ignored by
    /// the learned ensemble, whose particles are [`EnsembleSpec::particles`].
    pub ground_truth_particles: u32,
}

impl Default for PlannerSpec {
    fn default() -> Self {
        Self {
            kind: PlannerKind::Icem,
            budget: 300,
            horizon: 30,
            iterations: 0,
            population: 0,
            elites: 10,
            init_std: 0.5,
            momentum: 0.1,
            decay: 1.25,
            keep_elites: 0.3,
            beta: 2.0,
            temperature: 1.0,
            episode_idle_s: 300,
            ground_truth_particles: 1,
        }
    }
}

/// The task part of the cost.
///
/// Wire: `u32` variant — `0` env (no fields), `1` declarative followed by a
/// [`DeclarativeCost`], `2` learned reward (no fields).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TaskCost {
    /// The named environment's own cost (−reward).
    #[default]
    Env,
    /// A cost written in the spec, for environments the daemon has no code for.
    Declarative(DeclarativeCost),
    /// −(reward predicted by the ensemble's reward head).
    LearnedReward,
}

/// A cost written as a sum of terms, evaluated on each predicted next observation `s'` and
/// action `a`; the last step of the horizon is multiplied by `terminal_weight`.
///
/// | field | type |
/// | --- | --- |
/// | `terms` | `Vec<CostTerm>` |
/// | `terminal_weight` | `f32` |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeclarativeCost {
    /// The terms, summed.
    pub terms: Vec<CostTerm>,
    /// Multiplier of the last step's cost.
    #[serde(default = "one")]
    pub terminal_weight: f32,
}

fn one() -> f32 {
    1.0
}

/// One term of a [`DeclarativeCost`].
///
/// Wire: `u32` variant then fields in order:
///
/// | index | variant | fields | cost |
/// | --- | --- | --- | --- |
/// | 0 | `goal` | `dims: Vec<u32>`, `weights: Vec<f32>`, `target: Vec<f32>` | Σ_i w_i (s'_{d_i} − g_i)²; empty `target` = the query's goal values |
/// | 1 | `linear` | `dim: u32`, `weight: f32` | w · s'_d |
/// | 2 | `quadratic` | `dim: u32`, `weight: f32`, `center: f32` | w · (s'_d − c)² |
/// | 3 | `angle` | `cos_dim: u32`, `sin_dim: u32`, `weight: f32`, `target: f32` | w · wrap(atan2(s'_sin, s'_cos) − target)² |
/// | 4 | `action` | `weight: f32` | w · ‖a‖² |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum CostTerm {
    /// Weighted squared distance of chosen coordinates to a goal.
    Goal {
        /// Observation coordinates.
        dims: Vec<u32>,
        /// One weight per coordinate.
        weights: Vec<f32>,
        /// Fixed goal (empty = the goal sent with the query).
        target: Vec<f32>,
    },
    /// A linear term on one coordinate.
    Linear {
        /// Coordinate.
        dim: u32,
        /// Weight.
        weight: f32,
    },
    /// A quadratic term on one coordinate.
    Quadratic {
        /// Coordinate.
        dim: u32,
        /// Weight.
        weight: f32,
        /// Center.
        center: f32,
    },
    /// Squared wrapped angle of a (cos, sin) pair of coordinates to a target angle.
    Angle {
        /// Coordinate holding cos θ.
        cos_dim: u32,
        /// Coordinate holding sin θ.
        sin_dim: u32,
        /// Weight.
        weight: f32,
        /// Target angle in radians.
        target: f32,
    },
    /// Squared norm of the action.
    Action {
        /// Weight.
        weight: f32,
    },
}

/// An axis-aligned box over chosen observation coordinates (coordinates not listed are
/// unconstrained). Entering it is a safety violation.
///
/// | field | type |
/// | --- | --- |
/// | `dims` | `Vec<u32>` |
/// | `low` | `Vec<f32>` |
/// | `high` | `Vec<f32>` |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyBox {
    /// Constrained coordinates.
    pub dims: Vec<u32>,
    /// Lower corner, one per coordinate.
    pub low: Vec<f32>,
    /// Upper corner, one per coordinate.
    pub high: Vec<f32>,
}

/// The planning cost: a task cost plus RAZER's uncertainty and safety terms (thesis 5.2.7).
///
/// | field | type | default | meaning |
/// | --- | --- | --- | --- |
/// | `task` | [`TaskCost`] | env | |
/// | `aleatoric_weight` | `f32` | 0 | w_𝔄 (eq. 5.20) |
/// | `epistemic_weight` | `f32` | 0 | w_𝔈 (eq. 5.21; a bonus) |
/// | `safety_weight` | `f32` | 0 | w_C (eq. 5.22) |
/// | `safety_delta` | `f32` | 0 | δ (eq. 5.22) |
/// | `safety_boxes` | `Vec<SafetyBox>` | empty | forbidden regions |
/// | `env_safety_regions` | `bool` | false | also use the env's safety regions |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CostSpec {
    /// Task cost.
    pub task: TaskCost,
    /// Aleatoric cost weight.
    pub aleatoric_weight: f32,
    /// Epistemic bonus weight.
    pub epistemic_weight: f32,
    /// Safety cost weight.
    pub safety_weight: f32,
    /// Safety probability threshold.
    pub safety_delta: f32,
    /// Forbidden boxes.
    pub safety_boxes: Vec<SafetyBox>,
    /// Add the environment's own safety regions.
    pub env_safety_regions: bool,
}

impl Default for CostSpec {
    fn default() -> Self {
        Self {
            task: TaskCost::Env,
            aleatoric_weight: 0.0,
            epistemic_weight: 0.0,
            safety_weight: 0.0,
            safety_delta: 0.0,
            safety_boxes: Vec::new(),
            env_safety_regions: false,
        }
    }
}

/// When and how the training worker refits the agent's model.
///
/// | field | type | default | meaning |
/// | --- | --- | --- | --- |
/// | `enabled` | `bool` | true | train at all (ignored for ground-truth models) |
/// | `every_transitions` | `u32` | 200 | train after this many new transitions (0 = never by count) |
/// | `every_seconds` | `f32` | 0 | train at least this often while new data exists (0 = never by time) |
/// | `every_episodes` | `u32` | 1 | train after this many episodes ended (a terminal or truncated transition; 0 = never by episode) |
/// | `epochs` | `u32` | 50 | maximum epochs per job |
/// | `patience` | `u32` | 5 | early-stopping patience in epochs |
/// | `validation_fraction` | `f32` | 0.1 | held-out share of the data |
/// | `threads` | `u32` | 1 | threads of the training worker |
/// | `max_transitions` | `u64` | 1 000 000 | retention: beyond this the transitions that arrived first are dropped |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainingSpec {
    /// Train at all.
    pub enabled: bool,
    /// New transitions that trigger a job.
    pub every_transitions: u32,
    /// Seconds between jobs while new data exists.
    pub every_seconds: f32,
    /// Ended episodes that trigger a job.
    pub every_episodes: u32,
    /// Maximum epochs per job.
    pub epochs: u32,
    /// Early-stopping patience.
    pub patience: u32,
    /// Held-out validation share.
    pub validation_fraction: f32,
    /// Training threads.
    pub threads: u32,
    /// Retention bound in transitions.
    pub max_transitions: u64,
}

impl Default for TrainingSpec {
    fn default() -> Self {
        Self {
            enabled: true,
            every_transitions: 200,
            every_seconds: 0.0,
            every_episodes: 1,
            epochs: 50,
            patience: 5,
            validation_fraction: 0.1,
            threads: 1,
            max_transitions: 1_000_000,
        }
    }
}

/// How a policy is extracted from the planner (thesis 4.2.2, Alg. 3): which of the
/// thesis' methods, selected from configuration alone.
///
/// Wire: `u32` — `0` bc, `1` bc_dagger, `2` gps_fixed, `3` apex.
///
/// | variant | labels | planner cost | warm start |
/// | --- | --- | --- | --- |
/// | `bc` | planner actions (eq. 4.3) | J | no |
/// | `bc_dagger` | + policy episodes relabelled by the planner | J | no |
/// | `gps_fixed` | as `bc_dagger` | J + λ·KL, λ = `fixed_lambda` | yes |
/// | `apex` | as `bc_dagger` | J + λ·KL, λ adaptive (eq. 4.5–4.7, c = `guidance_scale`) | yes |
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ApexVariant {
    /// Behaviour cloning on the planner's actions.
    Bc,
    /// BC plus DAgger relabelling of the policy's own states.
    BcDagger,
    /// BC-DAgger with the GPS cost at a fixed weight and warm starts.
    GpsFixed,
    /// BC-DAgger with the GPS cost at the adaptive weight and warm starts (APEX).
    #[default]
    Apex,
}

/// A diagonal-Gaussian MLP policy `π_θ(a | s [, goal])` and how it is trained (thesis
/// Tables C.4–C.5).
///
/// | field | type | default | meaning |
/// | --- | --- | --- | --- |
/// | `variant` | [`ApexVariant`] | apex | |
/// | `hidden_layers` | `u32` | 3 | |
/// | `hidden_width` | `u32` | 128 | |
/// | `activation` | [`Activation`] | ReLU | |
/// | `goal_dim` | `u32` | 0 | goal values appended to the policy's input (the query's goal); 0 = observation only |
/// | `learning_rate` | `f32` | 5e-4 | Adam |
/// | `batch_size` | `u32` | 1024 | |
/// | `l1` | `f32` | 1e-6 | L1 penalty on the weights |
/// | `l2` | `f32` | 1e-5 | L2 penalty on the weights |
/// | `iterations` | `u32` | 1000 | gradient steps per training call |
/// | `train_every_labels` | `u32` | 200 | train after this many new labels |
/// | `max_labels` | `u32` | 200 000 | the newest labels trained on (Table C.5: "latest rollouts") |
/// | `planner_episodes` | `u32` | 5 | planner episodes per APEX iteration before a policy episode (`auto` mode; Table C.4's n) |
/// | `guidance_scale` | `f32` | 0.025 | c of eq. 4.6 (`apex`) |
/// | `fixed_lambda` | `f32` | 1.0 | λ of the GPS cost (`gps_fixed`) |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicySpec {
    /// Which extraction method.
    pub variant: ApexVariant,
    /// Hidden layers.
    pub hidden_layers: u32,
    /// Units per hidden layer.
    pub hidden_width: u32,
    /// Hidden activation.
    pub activation: Activation,
    /// Goal values appended to the input (0 = none).
    pub goal_dim: u32,
    /// Adam learning rate.
    pub learning_rate: f32,
    /// Minibatch size.
    pub batch_size: u32,
    /// L1 weight penalty.
    pub l1: f32,
    /// L2 weight penalty.
    pub l2: f32,
    /// Gradient steps per training call.
    pub iterations: u32,
    /// New labels that trigger a training call.
    pub train_every_labels: u32,
    /// Newest labels trained on.
    pub max_labels: u32,
    /// Planner episodes before each policy episode in `auto` mode.
    pub planner_episodes: u32,
    /// Scaling constant c of the adaptive GPS weight.
    pub guidance_scale: f32,
    /// Fixed GPS weight (`gps_fixed`).
    pub fixed_lambda: f32,
}

impl Default for PolicySpec {
    fn default() -> Self {
        Self {
            variant: ApexVariant::Apex,
            hidden_layers: 3,
            hidden_width: 128,
            activation: Activation::Relu,
            goal_dim: 0,
            learning_rate: 5e-4,
            batch_size: 1024,
            l1: 1e-6,
            l2: 1e-5,
            iterations: 1000,
            train_every_labels: 200,
            max_labels: 200_000,
            planner_episodes: 5,
            guidance_scale: 0.025,
            fixed_lambda: 1.0,
        }
    }
}

impl ApexVariant {
    /// Whether policy episodes are relabelled by the planner (DAgger).
    pub fn relabels(self) -> bool {
        !matches!(self, ApexVariant::Bc)
    }

    /// Whether the planner is guided by the policy (GPS cost and warm start).
    pub fn guides(self) -> bool {
        matches!(self, ApexVariant::GpsFixed | ApexVariant::Apex)
    }
}

/// `<prefix>/agents/<agent>/config` query: fields to change (none = no change). Answered with
/// the new effective [`AgentSpec`]. An empty query payload returns the spec unchanged.
///
/// | field | type |
/// | --- | --- |
/// | `version` | `u16` |
/// | `planner_kind` | `Option<PlannerKind>` |
/// | `budget` | `Option<u32>` |
/// | `horizon` | `Option<u32>` |
/// | `beta` | `Option<f32>` |
/// | `aleatoric_weight` | `Option<f32>` |
/// | `epistemic_weight` | `Option<f32>` |
/// | `safety_weight` | `Option<f32>` |
/// | `safety_delta` | `Option<f32>` |
/// | `training_enabled` | `Option<bool>` |
/// | `train_every_transitions` | `Option<u32>` |
/// | `train_every_seconds` | `Option<f32>` |
/// | `train_epochs` | `Option<u32>` |
/// | `train_every_episodes` | `Option<u32>` |
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ConfigPatch {
    /// Protocol version.
    pub version: u16,
    /// New optimizer.
    pub planner_kind: Option<PlannerKind>,
    /// New budget.
    pub budget: Option<u32>,
    /// New horizon.
    pub horizon: Option<u32>,
    /// New colored-noise exponent.
    pub beta: Option<f32>,
    /// New aleatoric weight.
    pub aleatoric_weight: Option<f32>,
    /// New epistemic weight.
    pub epistemic_weight: Option<f32>,
    /// New safety weight.
    pub safety_weight: Option<f32>,
    /// New safety threshold.
    pub safety_delta: Option<f32>,
    /// Enable or disable training.
    pub training_enabled: Option<bool>,
    /// New training trigger by count.
    pub train_every_transitions: Option<u32>,
    /// New training trigger by time.
    pub train_every_seconds: Option<f32>,
    /// New maximum epochs.
    pub train_epochs: Option<u32>,
    /// New training trigger by ended episodes.
    pub train_every_episodes: Option<u32>,
}

impl Default for ConfigPatch {
    fn default() -> Self {
        Self {
            version: PROTOCOL_VERSION,
            planner_kind: None,
            budget: None,
            horizon: None,
            beta: None,
            aleatoric_weight: None,
            epistemic_weight: None,
            safety_weight: None,
            safety_delta: None,
            training_enabled: None,
            train_every_transitions: None,
            train_every_seconds: None,
            train_epochs: None,
            train_every_episodes: None,
        }
    }
}

impl ConfigPatch {
    /// Applies the patch to a spec (no validation; see [`crate::validate::spec`]).
    pub fn apply(&self, spec: &mut AgentSpec) {
        if let Some(v) = self.planner_kind {
            spec.planner.kind = v;
        }
        if let Some(v) = self.budget {
            spec.planner.budget = v;
            spec.planner.iterations = 0;
            spec.planner.population = 0;
        }
        if let Some(v) = self.horizon {
            spec.planner.horizon = v;
        }
        if let Some(v) = self.beta {
            spec.planner.beta = v;
        }
        if let Some(v) = self.aleatoric_weight {
            spec.cost.aleatoric_weight = v;
        }
        if let Some(v) = self.epistemic_weight {
            spec.cost.epistemic_weight = v;
        }
        if let Some(v) = self.safety_weight {
            spec.cost.safety_weight = v;
        }
        if let Some(v) = self.safety_delta {
            spec.cost.safety_delta = v;
        }
        if let Some(v) = self.training_enabled {
            spec.training.enabled = v;
        }
        if let Some(v) = self.train_every_transitions {
            spec.training.every_transitions = v;
        }
        if let Some(v) = self.train_every_seconds {
            spec.training.every_seconds = v;
        }
        if let Some(v) = self.train_epochs {
            spec.training.epochs = v;
        }
        if let Some(v) = self.train_every_episodes {
            spec.training.every_episodes = v;
        }
    }
}
