"""Python client of ``foresightd``, the Foresight planning daemon.

Quick start (a daemon listening on ``tcp/127.0.0.1:7447``)::

    import gymnasium as gym
    from foresight_client import Client, run_gym

    client = Client.connect("tcp/127.0.0.1:7447")
    agent = client.agent("pendulum")
    results = run_gym(gym.make("Pendulum-v1"), agent, episodes=3)

The wire codec (:mod:`foresight_client.codec`, :mod:`foresight_client.messages`) is written
from the layout documented in the ``proto`` crate.
"""

from .client import (
    DEFAULT_ENDPOINT,
    Agent,
    Client,
    ConfigError,
    DaemonError,
    DecodeError,
    ForesightError,
    NoReplyError,
)
from .codec import PROTOCOL_VERSION, CodecError, decode, encode, from_json, to_json
from .gym_runner import EpisodeResult, StreamStats, TransitionStream, run_gym
from .messages import (
    ActionTerm,
    ActMode,
    ActReply,
    ActRequest,
    Activation,
    AleatoricAt,
    AgentList,
    AgentSpec,
    AgentStatus,
    CwycSpec,
    CwycStatus,
    CwycStep,
    AngleTerm,
    ConfigPatch,
    Controller,
    CostSpec,
    DeclarativeCost,
    DeleteAgent,
    EnsembleSpec,
    EnvCost,
    ErrorCode,
    ErrorReply,
    Event,
    EventKind,
    Goal,
    GoalTerm,
    GroundTruth,
    IngestAck,
    LearnedReward,
    LinearTerm,
    PlannerKind,
    PlannerSpec,
    Propagation,
    QuadraticTerm,
    SafetyBox,
    TrainingSpec,
    ApexVariant,
    PolicySpec,
    Transition,
    TransitionBatch,
    pendulum_cost,
)

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_ENDPOINT",
    "PROTOCOL_VERSION",
    "ActionTerm",
    "ApexVariant",
    "PolicySpec",
    "ActMode",
    "ActReply",
    "ActRequest",
    "Activation",
    "AleatoricAt",
    "Agent",
    "AgentList",
    "DeleteAgent",
    "AgentSpec",
    "AgentStatus",
    "CwycSpec",
    "CwycStatus",
    "CwycStep",
    "AngleTerm",
    "Client",
    "CodecError",
    "ConfigError",
    "ConfigPatch",
    "Controller",
    "CostSpec",
    "DaemonError",
    "DecodeError",
    "DeclarativeCost",
    "EnsembleSpec",
    "EnvCost",
    "EpisodeResult",
    "ErrorCode",
    "ErrorReply",
    "Event",
    "EventKind",
    "ForesightError",
    "Goal",
    "GoalTerm",
    "GroundTruth",
    "IngestAck",
    "LearnedReward",
    "LinearTerm",
    "NoReplyError",
    "PlannerKind",
    "PlannerSpec",
    "Propagation",
    "QuadraticTerm",
    "SafetyBox",
    "StreamStats",
    "TrainingSpec",
    "Transition",
    "TransitionBatch",
    "TransitionStream",
    "decode",
    "encode",
    "from_json",
    "pendulum_cost",
    "run_gym",
    "to_json",
]
