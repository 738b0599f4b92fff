"""The Foresight client: a Zenoh session, queries, typed errors and retries.

>>> from foresight_client import Client
>>> client = Client.connect(["tcp/127.0.0.1:7447"])          # doctest: +SKIP
>>> agent = client.agent("pendulum")                           # doctest: +SKIP
>>> action = agent.act([1.0, 0.0, 0.0])                        # doctest: +SKIP

Every query is retried with exponential backoff while its failure is transient (no reply,
or the daemon said ``unavailable`` / ``storage``): for one ``timeout`` before any daemon has
answered this client, for up to ``recovery`` seconds after, which rides through a daemon
restart. Where several daemons serve the prefix, the others answer ``unknown_agent`` while
the one hosting an agent is away: once a daemon has served an agent to this client, that
agent's ``unknown_agent`` is retried within the same window too, and after it the error
says the agent's daemon is away. Retries are safe: ``act`` is a query, ``ingest`` is
de-duplicated by the daemon on ``(episode, step)``.
"""

from __future__ import annotations

import random
import threading
import time
from typing import Any, Iterable, Optional, Sequence, TypeVar

import numpy as np
import zenoh

from . import codec
from .codec import MAX_BATCH_TRANSITIONS, CodecError, Wire
from .messages import (
    ActMode,
    ActReply,
    ActRequest,
    AgentList,
    AgentSpec,
    AgentStatus,
    ConfigPatch,
    DeleteAgent,
    ErrorCode,
    ErrorReply,
    Goal,
    IngestAck,
    Transition,
    TransitionBatch,
)

M = TypeVar("M", bound=Wire)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where ``foresightd`` listens by default."""


class ForesightError(Exception):
    """Base of the client's errors."""


class DaemonError(ForesightError):
    """The daemon rejected a request: its stable ``code`` (an :class:`ErrorCode` value),
    the code's ``name`` and the daemon's ``message``."""

    def __init__(self, code: int, message: str, key: str = "") -> None:
        self.code = code
        try:
            self.name = ErrorCode(code).wire_name
        except ValueError:
            self.name = "unknown"
        self.message = message
        self.key = key
        super().__init__(f"rejected by the daemon: {self.name} ({code}): {message}")

    @property
    def error_code(self) -> Optional[ErrorCode]:
        """The code as an :class:`ErrorCode`, if this client knows it."""
        try:
            return ErrorCode(self.code)
        except ValueError:
            return None

    @property
    def transient(self) -> bool:
        """Retrying may succeed."""
        return self.code in (ErrorCode.UNAVAILABLE, ErrorCode.STORAGE)


class NoReplyError(ForesightError):
    """No daemon answered ``key`` at ``endpoints`` within ``timeout`` seconds."""

    def __init__(self, key: str, endpoints: str, timeout: float) -> None:
        self.key = key
        self.endpoints = endpoints
        self.timeout = timeout
        super().__init__(f"no daemon answered on {key} at {endpoints} within {timeout:.3g} s")


class DecodeError(ForesightError):
    """A reply did not decode."""


class ConfigError(ForesightError, ValueError):
    """The client configuration is invalid (mode, endpoints, prefix)."""


def _keys(prefix: str) -> None:
    """Checks a key prefix: ``/``-separated chunks without wildcards."""
    bad = not prefix or any(not c for c in prefix.split("/")) or any(ch in prefix for ch in "*$?#")
    if bad:
        raise ConfigError(f"invalid key prefix {prefix!r}")


class Client:
    """A connection to the Foresight network (thread-safe)."""

    def __init__(
        self,
        session: zenoh.Session,
        endpoints: Sequence[str],
        prefix: str = "foresight",
        timeout: float = 10.0,
        recovery: float = 60.0,
    ) -> None:
        _keys(prefix)
        self.session = session
        self.endpoints = list(endpoints)
        self.prefix = prefix
        self.timeout = float(timeout)
        self.recovery = float(recovery)
        self._answered = False
        # Agents a daemon has served: their unknown_agent means the daemon is away.
        self._served: set[str] = set()

    @classmethod
    def connect(
        cls,
        endpoints: Sequence[str] | str = (DEFAULT_ENDPOINT,),
        *,
        mode: str = "peer",
        prefix: str = "foresight",
        timeout: float = 10.0,
        recovery: float = 60.0,
        zenoh_config: Optional[str] = None,
    ) -> "Client":
        """Opens a Zenoh session to ``endpoints`` (``peer`` or ``client`` mode, multicast
        scouting off, listening on nothing, quick reconnection).

        ``zenoh_config`` is a Zenoh configuration file (JSON5) merged under these settings:
        TLS certificates, user/password authentication and any other Zenoh option go there."""
        if isinstance(endpoints, str):
            endpoints = [endpoints]
        if mode not in ("peer", "client"):
            raise ConfigError(f"mode {mode!r} is not one of peer, client")
        if not endpoints:
            raise ConfigError("no endpoint to connect to")
        _keys(prefix)
        if zenoh_config is not None:
            try:
                conf = zenoh.Config.from_file(str(zenoh_config))
            except (zenoh.ZError, OSError) as e:
                raise ConfigError(f"zenoh config file {zenoh_config}: {e}") from None
        else:
            conf = zenoh.Config()
        try:
            conf.insert_json5("mode", f'"{mode}"')
            conf.insert_json5("connect/endpoints", _json_list(endpoints))
        except zenoh.ZError as e:
            raise ConfigError(f"invalid endpoints {list(endpoints)}: {e}") from None
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5(
            "connect/retry",
            "{ period_init_ms: 50, period_max_ms: 500, period_increase_factor: 2 }",
        )
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as e:
            raise ForesightError(f"cannot open a Zenoh session to {list(endpoints)}: {e}") from None
        return cls(session, endpoints, prefix=prefix, timeout=timeout, recovery=recovery)

    def close(self) -> None:
        """Closes the session."""
        self.session.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---------------------------------------------------------------------------------
    # keys

    def key(self, agent: str, leaf: str) -> str:
        """``<prefix>/agents/<agent>/<leaf>``."""
        return f"{self.prefix}/agents/{agent}/{leaf}"

    @property
    def admin_key(self) -> str:
        """``<prefix>/admin/agents``."""
        return f"{self.prefix}/admin/agents"

    # ---------------------------------------------------------------------------------
    # queries

    def query_raw(self, key: str, payload: bytes = b"", timeout: Optional[float] = None) -> bytes:
        """One query, no retry: the reply's bytes, or :class:`DaemonError` for an error
        reply, or :class:`NoReplyError`.

        Several daemons may answer one key; only the one hosting the agent answers with
        data. The first data reply wins; an error is raised only once every daemon has
        answered (or the timeout passed), and ``unknown_agent`` loses to any other error."""
        return self._gather(key, payload, timeout, first=True)[0]

    def query_all_raw(self, key: str, payload: bytes = b"", timeout: Optional[float] = None) -> list[bytes]:
        """The data replies of every daemon that answered within the timeout (the error of
        :meth:`query_raw` if none did)."""
        return self._gather(key, payload, timeout, first=False)

    def _gather(self, key: str, payload: bytes, timeout: Optional[float], first: bool) -> list[bytes]:
        t = self.timeout if timeout is None else timeout
        replies = self.session.get(
            key,
            payload=payload if payload else None,
            timeout=t,
            consolidation=zenoh.ConsolidationMode.NONE,
        )
        data: list[bytes] = []
        error: Optional[ForesightError] = None
        for reply in replies:
            ok = reply.ok
            if ok is not None:
                data.append(bytes(ok.payload.to_bytes()))
                if first:
                    return data
                continue
            err = reply.err
            assert err is not None
            raw = bytes(err.payload.to_bytes())
            e: ForesightError
            try:
                er = codec.decode(ErrorReply, raw)
                e = DaemonError(er.code, er.message, key)
            except CodecError as ce:
                if raw == b"Timeout":
                    continue
                e = DecodeError(f"error reply from {key} does not decode: {ce}")
            unknown = int(ErrorCode.UNKNOWN_AGENT)
            if error is None or (
                isinstance(error, DaemonError) and error.code == unknown and getattr(e, "code", None) != unknown
            ):
                error = e
        if data:
            return data
        if error is not None:
            raise error
        raise NoReplyError(key, ",".join(self.endpoints), t)

    def query(self, key: str, payload: bytes, reply_type: type[M]) -> M:
        """One query decoded as ``reply_type``, no retry."""
        raw = self.query_raw(key, payload)
        try:
            return codec.decode(reply_type, raw)
        except CodecError as e:
            raise DecodeError(f"reply from {key}: {e}") from None

    def request(
        self,
        key: str,
        payload: bytes,
        reply_type: type[M],
        attempts: Optional[list[int]] = None,
        agent: Optional[str] = None,
    ) -> M:
        """A query retried with backoff while its failure is transient (see the module
        docs). ``attempts``, if given, is a one-element list counting the attempts made.
        ``agent``: the agent whose key this is (its ``unknown_agent`` is retried once a
        daemon has served it)."""
        patience = max(self.recovery, self.timeout) if self._answered else self.timeout
        started = time.monotonic()
        delay = 0.02
        while True:
            if attempts is not None:
                attempts[0] += 1
            try:
                out = self.query(key, payload, reply_type)
                self._answered = True
                if agent is not None:
                    self._served.add(agent)
                return out
            except DaemonError as e:
                self._answered = True
                away = (
                    agent is not None
                    and e.code == ErrorCode.UNKNOWN_AGENT
                    and agent in self._served
                )
                waited = time.monotonic() - started
                if not (e.transient or away) or waited + delay >= patience:
                    if away:
                        raise DaemonError(
                            e.code,
                            f"{e.message} (agent {agent} was served before: the daemon "
                            f"hosting it has been away for {waited:.1f} s)",
                            e.key,
                        ) from None
                    raise
            except NoReplyError:
                waited = time.monotonic() - started
                if waited + delay >= patience:
                    raise NoReplyError(key, ",".join(self.endpoints), max(waited, self.timeout))
            time.sleep(delay)
            delay = min(delay * 2, 1.0)

    def wait_for_daemon(self, patience: float = 10.0) -> None:
        """Waits until a daemon answers (a fresh session needs a moment to learn the
        daemon's queryables); :class:`NoReplyError` after ``patience`` seconds."""
        started = time.monotonic()
        while True:
            try:
                self.query(self.admin_key, b"", AgentList)
                self._answered = True
                return
            except NoReplyError:
                if time.monotonic() - started > patience:
                    raise NoReplyError(self.admin_key, ",".join(self.endpoints), patience)
                time.sleep(0.05)

    def list_agents(self) -> list[str]:
        """Names of the agents of every daemon that answers (sorted, each once)."""
        self.request(self.admin_key, b"", AgentList)
        names: set[str] = set()
        for raw in self.query_all_raw(self.admin_key):
            names.update(codec.decode(AgentList, raw).agents)
        return sorted(names)

    def create_agent(self, spec: AgentSpec | dict[str, Any], daemon: Optional[str] = None) -> AgentSpec:
        """Creates an agent from an :class:`AgentSpec` (or its dict form, as in a JSON
        spec file); returns the effective spec with defaults filled in. If a retry after a
        lost reply finds the agent already created, its spec is returned. ``daemon``: the
        ``instance`` of the daemon to create it on, where several serve the prefix."""
        if isinstance(spec, dict):
            spec = codec.from_json(AgentSpec, spec)
        key = self.admin_key if daemon is None else f"{self.prefix}/admin/daemons/{daemon}/agents"
        attempts = [0]
        try:
            return self.request(key, codec.encode(spec), AgentSpec, attempts)
        except DaemonError as e:
            if e.code == ErrorCode.AGENT_EXISTS and attempts[0] > 1:
                return self.agent(spec.name).spec()
            raise

    @property
    def admin_delete_key(self) -> str:
        """``<prefix>/admin/delete``."""
        return f"{self.prefix}/admin/delete"

    def delete_agent(self, name: str, remove_data: bool = False) -> list[str]:
        """Deletes an agent; returns the names of the agents left. Its data directory is
        kept aside (``agents/.deleted/``) unless ``remove_data``. A retry after a lost
        reply that finds the agent gone already counts as done."""
        attempts = [0]
        msg = DeleteAgent(name=name, remove_data=remove_data)
        try:
            return list(
                self.request(self.admin_delete_key, codec.encode(msg), AgentList, attempts).agents
            )
        except DaemonError as e:
            if e.code == ErrorCode.UNKNOWN_AGENT and attempts[0] > 1:
                return self.list_agents()
            raise

    def agent(self, name: str) -> "Agent":
        """A handle on one agent."""
        return Agent(self, name)


def _json_list(items: Iterable[str]) -> str:
    return "[" + ", ".join('"' + i.replace('"', "") + '"' for i in items) + "]"


class Agent:
    """A handle on one hosted agent.

    ``act`` numbers steps for you: call :meth:`new_episode` at every reset (or pass
    ``episode`` and ``step`` explicitly).
    """

    def __init__(self, client: Client, name: str) -> None:
        self.client = client
        self.name = name
        self._lock = threading.Lock()
        self.episode = random.getrandbits(32) << 32
        self.step = 0

    def new_episode(self, episode: Optional[int] = None) -> int:
        """Starts a new episode (the next id, or ``episode``) at step 0; returns its id."""
        with self._lock:
            self.episode = self.episode + 1 if episode is None else int(episode)
            self.step = 0
            return self.episode

    def act_full(
        self,
        observation: Any,
        *,
        episode: Optional[int] = None,
        step: Optional[int] = None,
        goal: Optional[Goal] = None,
        mode: ActMode | str = ActMode.AUTO,
        deadline: Optional[float] = None,
    ) -> ActReply:
        """The full :class:`ActReply` for ``observation``. Without ``episode``/``step``
        the handle's current episode and step are used and the step advances.
        ``deadline`` is a planning budget in seconds."""
        with self._lock:
            if episode is None:
                episode = self.episode
                if step is None:
                    step = self.step
                    self.step += 1
            elif step is None:
                step = 0
        req = ActRequest(
            episode=int(episode),
            step=int(step),
            observation=np.asarray(observation, dtype=np.float64).ravel(),
            goal=goal,
            mode=ActMode.parse(mode),
            deadline_us=None if deadline is None else int(deadline * 1e6),
        )
        return self.client.request(
            self.client.key(self.name, "act"), codec.encode(req), ActReply, agent=self.name
        )

    def act(self, observation: Any, **kw: Any) -> np.ndarray:
        """The action for ``observation`` as a float32 array (options as
        :meth:`act_full`)."""
        return np.asarray(self.act_full(observation, **kw).action, dtype=np.float32)

    def ingest(self, transitions: Sequence[Transition]) -> IngestAck:
        """Stores transitions durably (batches of at most 4096, each acknowledged and
        retried); returns the summed acknowledgement."""
        total = IngestAck(accepted=0, duplicates=0, stored_total=0)
        key = self.client.key(self.name, "ingest")
        for i in range(0, len(transitions), MAX_BATCH_TRANSITIONS):
            chunk = list(transitions[i : i + MAX_BATCH_TRANSITIONS])
            ack = self.client.request(
                key, codec.encode(TransitionBatch(chunk)), IngestAck, agent=self.name
            )
            if ack.accepted + ack.duplicates != len(chunk):
                raise DecodeError(
                    f"ingest ack accounts for {ack.accepted}+{ack.duplicates} of {len(chunk)}"
                )
            total.accepted += ack.accepted
            total.duplicates += ack.duplicates
            total.stored_total = ack.stored_total
        return total

    def status(self) -> AgentStatus:
        """The agent's status."""
        return self.client.request(
            self.client.key(self.name, "status"), b"", AgentStatus, agent=self.name
        )

    def wait_for_training(self, trainings_done: int, timeout: float = 60.0) -> AgentStatus:
        """Waits until the daemon has finished a training job beyond ``trainings_done``
        and none is running (``AgentStatus.trainings_done``), or ``timeout`` seconds pass;
        returns the last status either way."""
        until = time.monotonic() + timeout
        while True:
            s = self.status()
            if (s.trainings_done > trainings_done and not s.training) or time.monotonic() > until:
                return s
            time.sleep(0.05)

    def wait_for_episode_training(self, timeout: float = 60.0) -> AgentStatus:
        """Waits until a finished training job covers every episode that had ended when
        this was called (``AgentStatus.episodes_trained`` reaches the
        ``episodes_finished`` read first) and none is running, or ``timeout`` seconds pass;
        returns the last status either way. Call it once the transitions that end an
        episode are acknowledged."""
        until = time.monotonic() + timeout
        target = self.status().episodes_finished
        while True:
            s = self.status()
            if (s.episodes_trained >= target and not s.training) or time.monotonic() > until:
                return s
            time.sleep(0.05)

    def spec(self) -> AgentSpec:
        """The agent's effective spec."""
        return self.client.request(
            self.client.key(self.name, "config"), b"", AgentSpec, agent=self.name
        )

    def configure(self, patch: ConfigPatch | None = None, **fields: Any) -> AgentSpec:
        """Applies a :class:`ConfigPatch` (or its fields as keywords); returns the new
        effective spec."""
        if patch is None:
            patch = ConfigPatch(**fields)
        return self.client.request(
            self.client.key(self.name, "config"), codec.encode(patch), AgentSpec, agent=self.name
        )
