"""The Python client rides through a daemon crash: SIGKILL mid-episode, restart on the same
port and data dir 1 s later; the gymnasium episode goes on and the daemon's replay log
holds every step exactly once. Also where a second daemon answers ``unknown_agent`` for
the agent while its own daemon is away."""

from __future__ import annotations

import struct
import threading
import zlib
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest

from foresight_client import Client, Transition, run_gym
from foresight_client.codec import Reader, Struct

from conftest import PENDULUM_GT, Daemon


def read_log(path: Path) -> list[Transition]:
    """Every record of a replay log: ``u32`` length, ``u32`` CRC-32, a Transition."""
    data = path.read_bytes()
    out, at = [], 0
    while at < len(data):
        n, crc = struct.unpack_from("<II", data, at)
        payload = data[at + 8 : at + 8 + n]
        assert zlib.crc32(payload) == crc
        r = Reader(payload)
        out.append(Struct(Transition).decode(r))
        assert r.remaining() == 0
        at += 8 + n
    return out


class KillAt(gym.Wrapper):  # type: ignore[type-arg]
    """Kills the daemon before step ``at`` of the first episode; restarts it 1 s later."""

    def __init__(self, env: Any, daemon: Daemon, at: int) -> None:
        super().__init__(env)
        self.daemon, self.at, self.steps = daemon, at, 0
        self.restarter: threading.Timer | None = None

    def step(self, action: Any) -> Any:
        self.steps += 1
        if self.steps == self.at:
            self.daemon.kill()
            self.restarter = threading.Timer(1.0, self.daemon.start)
            self.restarter.start()
        return self.env.step(action)


@pytest.mark.parametrize("second_daemon", [False, True], ids=["alone", "beside_another"])
def test_gym_episode_survives_daemon_restart(second_daemon: bool) -> None:
    daemon = Daemon(PENDULUM_GT)
    other = Daemon(PENDULUM_GT.replace('name = "pendulum"', 'name = "other"')) if second_daemon else None
    try:
        endpoints = [daemon.endpoint] + ([other.endpoint] if other else [])
        client = Client.connect(endpoints, timeout=2.0, recovery=30.0)
        try:
            client.wait_for_daemon(20.0)
            agent = client.agent("pendulum")
            env = KillAt(gym.make("Pendulum-v1"), daemon, at=45)
            results = run_gym(env, agent, episodes=2, seed=0, max_steps=60, batch=8)
            assert env.restarter is not None
            env.restarter.join()
            assert [r.steps for r in results] == [60, 60]
            status = agent.status()
            assert (status.transitions, status.episodes) == (120, 2)
        finally:
            client.close()
        daemon.stop_process()
        log = read_log(daemon.data / "agents" / "pendulum" / "replay.log")
        keys = sorted((t.episode, t.step) for t in log)
        expected = sorted((r.episode, s) for r in results for s in range(60))
        assert keys == expected, "the log must hold every step exactly once"
    finally:
        daemon.stop()
        if other is not None:
            other.stop()
