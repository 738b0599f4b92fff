"""Runs gymnasium environments against a Foresight agent.

:func:`run_gym` resets the environment, asks the agent for every action, steps the
environment and streams each transition to the daemon's ``ingest`` queryable from a
background thread (:class:`TransitionStream`): batches are acknowledged and retried, and a
bounded queue holds the simulator back when the daemon cannot keep up (backpressure).
Any environment with a flat ``Box`` observation and action space works; the daemon never
needs its code.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np

from .client import Agent, ForesightError
from .messages import Transition


@dataclass
class EpisodeResult:
    """One finished episode."""

    index: int
    episode: int
    episode_return: float
    steps: int
    mean_act_ms: float
    model_version: int
    terminated: bool


@dataclass
class StreamStats:
    """What a :class:`TransitionStream` has done."""

    recorded: int = 0
    acknowledged: int = 0
    accepted: int = 0
    duplicates: int = 0
    batches: int = 0
    stored_total: int = 0


_FLUSH = object()
_STOP = object()


@dataclass
class TransitionStream:
    """Streams transitions to ``agent`` from a background thread in acknowledged batches.

    ``put`` blocks while ``queue_size`` transitions wait (backpressure); ``flush`` waits
    until everything put so far is acknowledged; a failure of the stream is raised by the
    next ``put``/``flush``/``close``.
    """

    agent: Agent
    batch: int = 64
    queue_size: int = 1024
    linger: float = 0.2
    stats: StreamStats = field(default_factory=StreamStats)

    def __post_init__(self) -> None:
        self._q: "queue.Queue[Any]" = queue.Queue(maxsize=max(1, self.queue_size))
        self._error: Optional[BaseException] = None
        self._thread = threading.Thread(target=self._run, name="foresight-ingest", daemon=True)
        self._thread.start()

    def _send(self, pending: list[Transition]) -> None:
        ack = self.agent.ingest(pending)
        self.stats.acknowledged += len(pending)
        self.stats.accepted += ack.accepted
        self.stats.duplicates += ack.duplicates
        self.stats.batches += 1
        self.stats.stored_total = ack.stored_total
        pending.clear()

    def _run(self) -> None:
        pending: list[Transition] = []
        try:
            while True:
                try:
                    item = self._q.get(timeout=self.linger if pending else None)
                except queue.Empty:
                    self._send(pending)
                    continue
                if isinstance(item, Transition):
                    pending.append(item)
                    if len(pending) >= self.batch:
                        self._send(pending)
                else:
                    if pending:
                        self._send(pending)
                    if isinstance(item, threading.Event):
                        item.set()
                    elif item is _STOP:
                        return
        except BaseException as e:  # noqa: BLE001 - reported to the producer
            self._error = e
            # Unblock producers and waiters.
            while True:
                try:
                    item = self._q.get_nowait()
                except queue.Empty:
                    break
                if isinstance(item, threading.Event):
                    item.set()

    def _check(self) -> None:
        if self._error is not None:
            raise ForesightError(f"the ingest stream failed: {self._error}") from self._error

    def put(self, t: Transition) -> None:
        """Queues one transition (waits while the queue is full)."""
        self._check()
        self.stats.recorded += 1
        while True:
            try:
                self._q.put(t, timeout=0.5)
                return
            except queue.Full:
                self._check()

    def flush(self) -> StreamStats:
        """Waits until every transition put so far is acknowledged."""
        self._check()
        ev = threading.Event()
        self._q.put(ev)
        while not ev.wait(0.5):
            self._check()
        self._check()
        return self.stats

    def close(self) -> StreamStats:
        """Sends what is left, waits for the acknowledgements and stops the thread."""
        if self._thread.is_alive():
            self._q.put(_STOP)
            self._thread.join()
        self._check()
        return self.stats


def run_gym(
    env: Any,
    agent: Agent,
    episodes: int = 1,
    *,
    seed: Optional[int] = 0,
    max_steps: Optional[int] = None,
    ingest: bool = True,
    batch: int = 64,
    deadline: Optional[float] = None,
    train_between_episodes: Optional[float] = None,
    on_episode: Optional[Callable[[EpisodeResult], None]] = None,
) -> list[EpisodeResult]:
    """Runs ``episodes`` episodes of the gymnasium environment ``env`` with actions from
    ``agent`` and returns one :class:`EpisodeResult` each.

    Episode ``i`` is reset with ``seed + i`` (``seed=None``: unseeded). Transitions are
    streamed to the daemon unless ``ingest`` is false; an episode's transitions are all
    acknowledged before ``on_episode`` is called for it. ``deadline`` is the planning
    budget per step in seconds.

    ``train_between_episodes`` (seconds) makes the loop episodic model-based RL: after each
    episode, wait up to that long for the daemon to finish a training job whose data holds
    the episode (:meth:`Agent.wait_for_episode_training`; with the default
    ``training.every_episodes = 1`` every ended episode triggers one) before the next
    episode starts. Useful when the
    simulator runs much faster than real time and would otherwise outrun the trainer.
    """
    stream = TransitionStream(agent, batch=batch) if ingest else None
    results: list[EpisodeResult] = []
    try:
        for index in range(episodes):
            episode = agent.new_episode()
            obs, _ = env.reset(seed=None if seed is None else seed + index)
            obs = np.asarray(obs, dtype=np.float32).ravel()
            ret, act_s, model_version, terminated = 0.0, 0.0, 0, False
            step = 0
            while True:
                t0 = time.monotonic()
                reply = agent.act_full(obs, episode=episode, step=step, deadline=deadline)
                act_s += time.monotonic() - t0
                model_version = reply.model_version
                action = np.asarray(reply.action, dtype=np.float32)
                space = getattr(env, "action_space", None)
                shape = getattr(space, "shape", None)
                env_action = action.reshape(shape) if shape else action
                nxt, reward, term, trunc, _ = env.step(env_action)
                nxt = np.asarray(nxt, dtype=np.float32).ravel()
                step += 1
                cut = max_steps is not None and step >= max_steps
                done = bool(term) or bool(trunc) or cut
                ret += float(reward)
                if stream is not None:
                    stream.put(
                        Transition(
                            episode=episode,
                            step=step - 1,
                            observation=obs,
                            action=action,
                            reward=float(reward),
                            next_observation=nxt,
                            terminated=bool(term),
                            truncated=done and not bool(term),
                        )
                    )
                obs = nxt
                if done:
                    terminated = bool(term)
                    break
            if stream is not None:
                stream.flush()
                if train_between_episodes is not None and index + 1 < episodes:
                    agent.wait_for_episode_training(train_between_episodes)
            r = EpisodeResult(
                index=index,
                episode=episode,
                episode_return=ret,
                steps=step,
                mean_act_ms=1e3 * act_s / max(step, 1),
                model_version=model_version,
                terminated=terminated,
            )
            if on_episode is not None:
                on_episode(r)
            results.append(r)
    except BaseException:
        if stream is not None:
            try:
                stream.close()
            except ForesightError:
                pass  # the episode's own error is the one to report
        raise
    if stream is not None:
        stream.close()
    return results
