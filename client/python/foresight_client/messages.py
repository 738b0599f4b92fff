"""The messages of the Foresight protocol, as Python dataclasses.

Field order is wire order (each class's ``__wire__``); defaults are the daemon's. Vectors of
``f32`` accept any sequence or numpy array and decode to lists of floats. Enums with data
(``ModelSpec``, ``TaskCost``, ``CostTerm``) are one dataclass per variant:

- model: :class:`GroundTruth` | :class:`EnsembleSpec`
- task cost: :class:`EnvCost` | :class:`DeclarativeCost` | :class:`LearnedReward`
- cost term: :class:`GoalTerm` | :class:`LinearTerm` | :class:`QuadraticTerm` |
  :class:`AngleTerm` | :class:`ActionTerm`
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Optional, Sequence, Union as TUnion

from .codec import (
    BOOL,
    F32,
    PROTOCOL_VERSION,
    STR,
    U16,
    U32,
    U64,
    Enum,
    Opt,
    Struct,
    Union,
    Vec,
    Wire,
    WireEnum,
)

import numpy as np

FloatVec = TUnion[Sequence[float], np.ndarray]
"""A vector of f32: any sequence of numbers or a 1-D numpy array."""


class ErrorCode(WireEnum):
    """Stable error codes of ``ErrorReply`` (``u16`` on the wire, in its own field)."""

    DECODE = 1
    VERSION_MISMATCH = 2
    WRONG_LENGTH = 3
    NON_FINITE = 4
    UNKNOWN_AGENT = 5
    TOO_LARGE = 6
    INVALID_SPEC = 7
    AGENT_EXISTS = 8
    INVALID_CONFIG = 9
    STORAGE = 10
    UNAVAILABLE = 11
    INTERNAL = 12
    OVER_LIMIT = 13
    NO_POLICY = 14
    UNKNOWN_TASK = 15


class ActMode(WireEnum):
    """Which controller answers an ``act`` query.

    ``PLAN`` plans (warm-started by the agent's policy for the ``gps_fixed`` and ``apex``
    variants); a plan the daemon cannot finish before ``deadline_us`` (or cannot start
    because its compute pool is full) is answered by the policy, if the agent has one,
    with ``Controller.POLICY_REFLEX``. ``POLICY`` answers from the policy alone (error
    ``NO_POLICY`` without one). ``AUTO`` follows the agent's APEX schedule: planner
    episodes, then one policy episode whose states the trainer relabels.
    """

    PLAN = 0
    POLICY = 1
    AUTO = 2


class Controller(WireEnum):
    """Which controller produced an action."""

    PLANNER = 0
    POLICY = 1
    POLICY_REFLEX = 2
    CWYC = 3


class EventKind(WireEnum):
    """What an :class:`Event` reports."""

    MODEL_UPDATED = 0
    CHECKPOINT_WRITTEN = 1
    TRAINING_FAILED = 2
    STORE_RECOVERED = 3
    STORE_QUARANTINED = 4
    AGENT_CREATED = 5
    CONFIG_CHANGED = 6
    AGENT_REFUSED = 7
    AGENT_DELETED = 8
    POLICY_UPDATED = 9
    TASK_MASTERED = 10


class Activation(WireEnum):
    """Hidden-layer activation of an ensemble."""

    SILU = 0
    RELU = 1
    TANH = 2
    IDENTITY = 3


class Propagation(WireEnum):
    """How particles travel through the ensemble."""

    TS1 = 0
    TS_INF = 1
    EXPECTATION = 2

    @property
    def wire_name(self) -> str:
        """serde's names: ``ts1``, ``ts_inf``, ``expectation``."""
        return self.name.lower()


class AleatoricAt(WireEnum):
    """Where an ensemble's aleatoric uncertainty is taken: on the PETSUS mean path
    (eq. 5.15) or at the sampled particles (eq. 5.13)."""

    MEAN_PATH = 0
    PARTICLES = 1


class PlannerKind(WireEnum):
    """The trajectory optimizer."""

    RANDOM_SHOOTING = 0
    CEM = 1
    CEM_MPC = 2
    CEM_PETS = 3
    ICEM = 4
    MPPI = 5


# --------------------------------------------------------------------------------------
# Acting
# --------------------------------------------------------------------------------------


@dataclass
class Goal(Wire):
    """A goal for goal-conditioned agents: task index and target values."""

    task: int
    values: FloatVec
    __wire__: ClassVar = (("task", U32), ("values", Vec(F32)))


@dataclass
class ActRequest(Wire):
    """``<p>/agents/<agent>/act`` query."""

    episode: int
    step: int
    observation: FloatVec
    goal: Optional[Goal] = None
    mode: ActMode = ActMode.AUTO
    deadline_us: Optional[int] = None
    version: int = PROTOCOL_VERSION
    __wire__: ClassVar = (
        ("version", U16),
        ("episode", U64),
        ("step", U32),
        ("observation", Vec(F32)),
        ("goal", Opt(Struct(Goal))),
        ("mode", Enum(ActMode)),
        ("deadline_us", Opt(U64)),
    )


@dataclass
class CwycStep(Wire):
    """A CWYC agent's trial at one step: final task and goal, active sub-task and sub-goal.

    ``reached``: the observation reached the final goal; the trial is over (a success) and
    the client should end its episode.
    """

    trial: int
    trial_step: int
    final_task: int
    goal: FloatVec
    task: int
    sub_goal: FloatVec
    reached: bool = False
    snapshot: int = 0
    __wire__: ClassVar = (
        ("trial", U64),
        ("trial_step", U32),
        ("final_task", U32),
        ("goal", Vec(F32)),
        ("task", U32),
        ("sub_goal", Vec(F32)),
        ("reached", BOOL),
        ("snapshot", U64),
    )


@dataclass
class ActReply(Wire):
    """Answer to an :class:`ActRequest`.

    ``controller`` says who acted; ``policy_version`` is the agent's policy snapshot (0 =
    untrained or no policy). A policy answer has ``iterations = 0`` and zero costs.
    """

    episode: int
    step: int
    action: FloatVec
    controller: Controller
    model_version: int
    planning_us: int
    iterations: int
    predicted_cost: float
    aleatoric: float
    epistemic: float
    policy_version: int = 0
    cwyc: Optional[CwycStep] = None
    version: int = PROTOCOL_VERSION
    __wire__: ClassVar = (
        ("version", U16),
        ("episode", U64),
        ("step", U32),
        ("action", Vec(F32)),
        ("controller", Enum(Controller)),
        ("model_version", U64),
        ("planning_us", U64),
        ("iterations", U32),
        ("predicted_cost", F32),
        ("aleatoric", F32),
        ("epistemic", F32),
        ("policy_version", U64),
        ("cwyc", Opt(Struct(CwycStep))),
    )


# --------------------------------------------------------------------------------------
# Transitions
# --------------------------------------------------------------------------------------


@dataclass
class Transition(Wire):
    """One environment transition; ``(episode, step)`` identifies it."""

    episode: int
    step: int
    observation: FloatVec
    action: FloatVec
    reward: float
    next_observation: FloatVec
    terminated: bool = False
    truncated: bool = False
    __wire__: ClassVar = (
        ("episode", U64),
        ("step", U32),
        ("observation", Vec(F32)),
        ("action", Vec(F32)),
        ("reward", F32),
        ("next_observation", Vec(F32)),
        ("terminated", BOOL),
        ("truncated", BOOL),
    )


@dataclass
class TransitionBatch(Wire):
    """``ingest`` query or ``transitions`` publication."""

    transitions: list[Transition]
    version: int = PROTOCOL_VERSION
    __wire__: ClassVar = (("version", U16), ("transitions", Vec(Struct(Transition))))


@dataclass
class IngestAck(Wire):
    """Answer to ``ingest``: the batch is durably stored."""

    accepted: int
    duplicates: int
    stored_total: int
    version: int = PROTOCOL_VERSION
    __wire__: ClassVar = (
        ("version", U16),
        ("accepted", U32),
        ("duplicates", U32),
        ("stored_total", U64),
    )


# --------------------------------------------------------------------------------------
# Status and events
# --------------------------------------------------------------------------------------


@dataclass
class CwycStatus(Wire):
    """What a CWYC agent has learned: competence, success rates, scheduler, planner B."""

    tasks: list[str]
    trials: int
    env_steps: int
    competence: float
    success_rates: FloatVec
    probabilities: FloatVec
    planner: FloatVec
    skill_updates: int
    snapshot: int
    mastered: list[bool]
    __wire__: ClassVar = (
        ("tasks", Vec(STR)),
        ("trials", U64),
        ("env_steps", U64),
        ("competence", F32),
        ("success_rates", Vec(F32)),
        ("probabilities", Vec(F32)),
        ("planner", Vec(F32)),
        ("skill_updates", U64),
        ("snapshot", U64),
        ("mastered", Vec(BOOL)),
    )


@dataclass
class AgentStatus(Wire):
    """Answer to a ``status`` query."""

    name: str
    model_version: int
    transitions: int
    episodes: int
    training: bool
    trainings_done: int
    last_train_loss: Optional[float]
    last_validation: Optional[float]
    last_error: Optional[str]
    acts: int
    act_p50_us: int
    act_p99_us: int
    mean_iterations: float
    live_episodes: int
    episodes_finished: int
    episodes_trained: int
    episodes_evicted: int
    uptime_s: int
    policy_version: int = 0
    policy_labels: int = 0
    policy_acts: int = 0
    cwyc: Optional[CwycStatus] = None
    version: int = PROTOCOL_VERSION
    __wire__: ClassVar = (
        ("version", U16),
        ("name", STR),
        ("model_version", U64),
        ("transitions", U64),
        ("episodes", U64),
        ("training", BOOL),
        ("trainings_done", U64),
        ("last_train_loss", Opt(F32)),
        ("last_validation", Opt(F32)),
        ("last_error", Opt(STR)),
        ("acts", U64),
        ("act_p50_us", U64),
        ("act_p99_us", U64),
        ("mean_iterations", F32),
        ("live_episodes", U32),
        ("episodes_finished", U64),
        ("episodes_trained", U64),
        ("episodes_evicted", U64),
        ("uptime_s", U64),
        ("policy_version", U64),
        ("policy_labels", U64),
        ("policy_acts", U64),
        ("cwyc", Opt(Struct(CwycStatus))),
    )


@dataclass
class Event(Wire):
    """Published on ``<p>/agents/<agent>/events``."""

    agent: str
    seq: int
    unix_ms: int
    kind: EventKind
    model_version: int
    message: str
    version: int = PROTOCOL_VERSION
    __wire__: ClassVar = (
        ("version", U16),
        ("agent", STR),
        ("seq", U64),
        ("unix_ms", U64),
        ("kind", Enum(EventKind)),
        ("model_version", U64),
        ("message", STR),
    )


@dataclass
class AgentList(Wire):
    """Answer to an empty ``admin/agents`` query."""

    agents: list[str]
    version: int = PROTOCOL_VERSION
    __wire__: ClassVar = (("version", U16), ("agents", Vec(STR)))


@dataclass
class DeleteAgent(Wire):
    """Payload of an ``admin/delete`` query; the reply is the :class:`AgentList` left.
    With ``remove_data`` false the agent's data directory is kept aside."""

    name: str
    remove_data: bool = False
    version: int = PROTOCOL_VERSION
    __wire__: ClassVar = (("version", U16), ("name", STR), ("remove_data", BOOL))


@dataclass
class ErrorReply(Wire):
    """Payload of every Zenoh ``reply_err``."""

    code: int
    message: str
    version: int = PROTOCOL_VERSION
    __wire__: ClassVar = (("version", U16), ("code", U16), ("message", STR))


# --------------------------------------------------------------------------------------
# Agent specification
# --------------------------------------------------------------------------------------


@dataclass
class GroundTruth(Wire):
    """Model variant 0: plan on a copy of the agent's ``env``."""

    __wire__: ClassVar = ()


@dataclass
class EnsembleSpec(Wire):
    """Model variant 1: a learned probabilistic ensemble (PETS / PETSUS)."""

    members: int = 5
    hidden_layers: int = 4
    hidden_width: int = 200
    activation: Activation = Activation.SILU
    propagation: Propagation = Propagation.TS1
    particles: int = 20
    predict_reward: bool = False
    min_logvar: float = -10.0
    max_logvar: float = 0.5
    learning_rate: float = 1e-3
    weight_decay: float = 5e-5
    batch_size: int = 256
    aleatoric_at: AleatoricAt = AleatoricAt.MEAN_PATH
    __wire__: ClassVar = (
        ("members", U32),
        ("hidden_layers", U32),
        ("hidden_width", U32),
        ("activation", Enum(Activation)),
        ("propagation", Enum(Propagation)),
        ("particles", U32),
        ("predict_reward", BOOL),
        ("min_logvar", F32),
        ("max_logvar", F32),
        ("learning_rate", F32),
        ("weight_decay", F32),
        ("batch_size", U32),
        ("aleatoric_at", Enum(AleatoricAt)),
    )


ModelSpec = TUnion[GroundTruth, EnsembleSpec]
MODEL_SPEC = Union("ModelSpec", [("ground_truth", GroundTruth), ("ensemble", EnsembleSpec)])


@dataclass
class PlannerSpec(Wire):
    """Planner settings (``budget`` picks iterations and population when they are 0)."""

    kind: PlannerKind = PlannerKind.ICEM
    budget: int = 300
    horizon: int = 30
    iterations: int = 0
    population: int = 0
    elites: int = 10
    init_std: float = 0.5
    momentum: float = 0.1
    decay: float = 1.25
    keep_elites: float = 0.3
    beta: float = 2.0
    temperature: float = 1.0
    episode_idle_s: int = 300
    #: Noisy simulator copies per candidate when the model is ``GroundTruth``.
    ground_truth_particles: int = 1
    __wire__: ClassVar = (
        ("kind", Enum(PlannerKind)),
        ("budget", U32),
        ("horizon", U32),
        ("iterations", U32),
        ("population", U32),
        ("elites", U32),
        ("init_std", F32),
        ("momentum", F32),
        ("decay", F32),
        ("keep_elites", F32),
        ("beta", F32),
        ("temperature", F32),
        ("episode_idle_s", U32),
        ("ground_truth_particles", U32),
    )


@dataclass
class GoalTerm(Wire):
    """Cost term 0: Σ_i w_i (s'_{d_i} − g_i)²; empty ``target`` = the query's goal."""

    dims: Sequence[int]
    weights: FloatVec
    target: FloatVec = field(default_factory=list)
    __wire__: ClassVar = (("dims", Vec(U32)), ("weights", Vec(F32)), ("target", Vec(F32)))


@dataclass
class LinearTerm(Wire):
    """Cost term 1: w · s'_d."""

    dim: int
    weight: float
    __wire__: ClassVar = (("dim", U32), ("weight", F32))


@dataclass
class QuadraticTerm(Wire):
    """Cost term 2: w · (s'_d − c)²."""

    dim: int
    weight: float
    center: float = 0.0
    __wire__: ClassVar = (("dim", U32), ("weight", F32), ("center", F32))


@dataclass
class AngleTerm(Wire):
    """Cost term 3: w · wrap(atan2(s'_sin, s'_cos) − target)²."""

    cos_dim: int
    sin_dim: int
    weight: float
    target: float = 0.0
    __wire__: ClassVar = (
        ("cos_dim", U32),
        ("sin_dim", U32),
        ("weight", F32),
        ("target", F32),
    )


@dataclass
class ActionTerm(Wire):
    """Cost term 4: w · ‖a‖²."""

    weight: float
    __wire__: ClassVar = (("weight", F32),)


CostTerm = TUnion[GoalTerm, LinearTerm, QuadraticTerm, AngleTerm, ActionTerm]
COST_TERM = Union(
    "CostTerm",
    [
        ("goal", GoalTerm),
        ("linear", LinearTerm),
        ("quadratic", QuadraticTerm),
        ("angle", AngleTerm),
        ("action", ActionTerm),
    ],
)


@dataclass
class DeclarativeCost(Wire):
    """Task cost variant 1: a sum of terms; the horizon's last step × ``terminal_weight``."""

    terms: list[Any] = field(default_factory=list)
    terminal_weight: float = 1.0
    __wire__: ClassVar = (("terms", Vec(COST_TERM)), ("terminal_weight", F32))


@dataclass
class EnvCost(Wire):
    """Task cost variant 0: the named environment's own cost (−reward)."""

    __wire__: ClassVar = ()


@dataclass
class LearnedReward(Wire):
    """Task cost variant 2: −(reward predicted by the ensemble's reward head)."""

    __wire__: ClassVar = ()


TaskCost = TUnion[EnvCost, DeclarativeCost, LearnedReward]
TASK_COST = Union(
    "TaskCost",
    [("env", EnvCost), ("declarative", DeclarativeCost), ("learned_reward", LearnedReward)],
)


@dataclass
class SafetyBox(Wire):
    """A forbidden axis-aligned box over chosen observation coordinates."""

    dims: Sequence[int]
    low: FloatVec
    high: FloatVec
    __wire__: ClassVar = (("dims", Vec(U32)), ("low", Vec(F32)), ("high", Vec(F32)))


@dataclass
class CostSpec(Wire):
    """The planning cost: task cost plus RAZER's uncertainty and safety terms."""

    task: Any = field(default_factory=EnvCost)
    aleatoric_weight: float = 0.0
    epistemic_weight: float = 0.0
    safety_weight: float = 0.0
    safety_delta: float = 0.0
    safety_boxes: list[SafetyBox] = field(default_factory=list)
    env_safety_regions: bool = False
    __wire__: ClassVar = (
        ("task", TASK_COST),
        ("aleatoric_weight", F32),
        ("epistemic_weight", F32),
        ("safety_weight", F32),
        ("safety_delta", F32),
        ("safety_boxes", Vec(Struct(SafetyBox))),
        ("env_safety_regions", BOOL),
    )


@dataclass
class TrainingSpec(Wire):
    """When and how the training worker refits the agent's model."""

    enabled: bool = True
    every_transitions: int = 200
    every_seconds: float = 0.0
    every_episodes: int = 1
    epochs: int = 50
    patience: int = 5
    validation_fraction: float = 0.1
    threads: int = 1
    max_transitions: int = 1_000_000
    __wire__: ClassVar = (
        ("enabled", BOOL),
        ("every_transitions", U32),
        ("every_seconds", F32),
        ("every_episodes", U32),
        ("epochs", U32),
        ("patience", U32),
        ("validation_fraction", F32),
        ("threads", U32),
        ("max_transitions", U64),
    )


class ApexVariant(WireEnum):
    """How a policy is extracted from the planner (thesis 4.2.2)."""

    BC = 0
    BC_DAGGER = 1
    GPS_FIXED = 2
    APEX = 3


@dataclass
class PolicySpec(Wire):
    """A diagonal-Gaussian MLP policy and its training (thesis Tables C.4–C.5)."""

    variant: ApexVariant = ApexVariant.APEX
    hidden_layers: int = 3
    hidden_width: int = 128
    activation: Activation = Activation.RELU
    goal_dim: int = 0
    learning_rate: float = 5e-4
    batch_size: int = 1024
    l1: float = 1e-6
    l2: float = 1e-5
    iterations: int = 1000
    train_every_labels: int = 200
    max_labels: int = 200_000
    planner_episodes: int = 5
    guidance_scale: float = 0.025
    fixed_lambda: float = 1.0
    __wire__: ClassVar = (
        ("variant", Enum(ApexVariant)),
        ("hidden_layers", U32),
        ("hidden_width", U32),
        ("activation", Enum(Activation)),
        ("goal_dim", U32),
        ("learning_rate", F32),
        ("batch_size", U32),
        ("l1", F32),
        ("l2", F32),
        ("iterations", U32),
        ("train_every_labels", U32),
        ("max_labels", U32),
        ("planner_episodes", U32),
        ("guidance_scale", F32),
        ("fixed_lambda", F32),
    )


@dataclass
class CwycSpec(Wire):
    """Serve a CWYC agent. ``config`` is the algorithm's configuration as JSON (empty =
    thesis Table B.1)."""

    config: str = ""
    trial_steps: int = 0
    mastery: float = 0.8
    checkpoint_every_trials: int = 10
    __wire__: ClassVar = (
        ("config", STR),
        ("trial_steps", U32),
        ("mastery", F32),
        ("checkpoint_every_trials", U32),
    )


@dataclass
class AgentSpec(Wire):
    """Everything that defines a hosted agent (``admin/agents`` payload to create one).

    For an environment the daemon has no code for, leave ``env`` unset and give
    ``obs_dim``, ``act_dim``, the action bounds, an :class:`EnsembleSpec` model and a
    :class:`DeclarativeCost` (or :class:`LearnedReward`) task cost.
    """

    name: str
    env: Optional[str] = None
    obs_dim: int = 0
    act_dim: int = 0
    action_low: FloatVec = field(default_factory=list)
    action_high: FloatVec = field(default_factory=list)
    model: Any = field(default_factory=GroundTruth)
    planner: PlannerSpec = field(default_factory=PlannerSpec)
    cost: CostSpec = field(default_factory=CostSpec)
    training: TrainingSpec = field(default_factory=TrainingSpec)
    seed: int = 0
    policy: Optional[PolicySpec] = None
    cwyc: Optional[CwycSpec] = None
    version: int = PROTOCOL_VERSION
    __wire__: ClassVar = (
        ("version", U16),
        ("name", STR),
        ("env", Opt(STR)),
        ("obs_dim", U32),
        ("act_dim", U32),
        ("action_low", Vec(F32)),
        ("action_high", Vec(F32)),
        ("model", MODEL_SPEC),
        ("planner", Struct(PlannerSpec)),
        ("cost", Struct(CostSpec)),
        ("training", Struct(TrainingSpec)),
        ("seed", U64),
        ("policy", Opt(Struct(PolicySpec))),
        ("cwyc", Opt(Struct(CwycSpec))),
    )


@dataclass
class ConfigPatch(Wire):
    """``config`` query: fields to change (``None`` = no change)."""

    planner_kind: Optional[PlannerKind] = None
    budget: Optional[int] = None
    horizon: Optional[int] = None
    beta: Optional[float] = None
    aleatoric_weight: Optional[float] = None
    epistemic_weight: Optional[float] = None
    safety_weight: Optional[float] = None
    safety_delta: Optional[float] = None
    training_enabled: Optional[bool] = None
    train_every_transitions: Optional[int] = None
    train_every_seconds: Optional[float] = None
    train_epochs: Optional[int] = None
    train_every_episodes: Optional[int] = None
    version: int = PROTOCOL_VERSION
    __wire__: ClassVar = (
        ("version", U16),
        ("planner_kind", Opt(Enum(PlannerKind))),
        ("budget", Opt(U32)),
        ("horizon", Opt(U32)),
        ("beta", Opt(F32)),
        ("aleatoric_weight", Opt(F32)),
        ("epistemic_weight", Opt(F32)),
        ("safety_weight", Opt(F32)),
        ("safety_delta", Opt(F32)),
        ("training_enabled", Opt(BOOL)),
        ("train_every_transitions", Opt(U32)),
        ("train_every_seconds", Opt(F32)),
        ("train_epochs", Opt(U32)),
        ("train_every_episodes", Opt(U32)),
    )


MESSAGES: dict[str, type[Wire]] = {
    c.__name__: c
    for c in (
        ActRequest,
        ActReply,
        TransitionBatch,
        IngestAck,
        AgentStatus,
        AgentSpec,
        AgentList,
        DeleteAgent,
        ConfigPatch,
        Event,
        ErrorReply,
    )
}
"""The top-level messages by name."""


def pendulum_cost() -> DeclarativeCost:
    """A declarative cost equal to gymnasium ``Pendulum-v1``'s negated reward on its
    observation ``(cos θ, sin θ, θ̇)``: θ² + 0.1 θ̇² + 0.001 u²."""
    return DeclarativeCost(
        terms=[
            AngleTerm(cos_dim=0, sin_dim=1, weight=1.0, target=0.0),
            QuadraticTerm(dim=2, weight=0.1, center=0.0),
            ActionTerm(weight=0.001),
        ]
    )
