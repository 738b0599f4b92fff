"""The Python client against a real ``foresightd`` (ground-truth pendulum agent)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest

from foresight_client import (
    AgentSpec,
    Client,
    DaemonError,
    ErrorCode,
    NoReplyError,
    PlannerSpec,
    Transition,
    run_gym,
)
from foresight_client.messages import PlannerKind

from conftest import Daemon, free_port


def test_act_returns_a_bounded_action(client: Client) -> None:
    agent = client.agent("pendulum")
    agent.new_episode()
    a = agent.act([1.0, 0.0, 0.0])
    assert isinstance(a, np.ndarray) and a.dtype == np.float32 and a.shape == (1,)
    assert -2.0 <= float(a[0]) <= 2.0
    reply = agent.act_full(np.array([0.0, 1.0, 0.5], np.float32))
    assert reply.step == 1 and reply.iterations >= 1


def test_wrong_length_observation_gets_the_daemons_code_and_message(client: Client) -> None:
    with pytest.raises(DaemonError) as e:
        client.agent("pendulum").act([1.0, 0.0])
    assert e.value.code == ErrorCode.WRONG_LENGTH == 3
    assert e.value.name == "wrong_length"
    assert "observation has length 2, expected 3" in e.value.message
    assert "wrong_length (3)" in str(e.value)


def test_wrong_length_transition_and_non_finite_are_rejected(client: Client) -> None:
    agent = client.agent("pendulum")
    bad = Transition(1, 0, [1.0, 0.0], [0.1], -1.0, [1.0, 0.0, 0.0])
    with pytest.raises(DaemonError) as e:
        agent.ingest([bad])
    assert e.value.code == ErrorCode.WRONG_LENGTH
    assert "transitions[0].observation" in e.value.message
    with pytest.raises(DaemonError) as e:
        agent.act([float("nan"), 0.0, 0.0])
    assert e.value.code == ErrorCode.NON_FINITE


def test_unknown_agent(client: Client) -> None:
    with pytest.raises(DaemonError) as e:
        client.agent("nobody").status()
    assert e.value.code == ErrorCode.UNKNOWN_AGENT


def test_ingest_is_acknowledged_and_deduplicated(client: Client) -> None:
    agent = client.agent("pendulum")
    before = agent.status().transitions
    ts = [Transition(424242, s, [1.0, 0.0, 0.0], [0.5], -0.1, [1.0, 0.0, 0.1]) for s in range(10)]
    ack = agent.ingest(ts)
    assert (ack.accepted, ack.duplicates, ack.stored_total) == (10, 0, before + 10)
    again = agent.ingest(ts[5:])
    assert (again.accepted, again.duplicates) == (0, 5)
    assert agent.status().transitions == before + 10


def test_create_agent_from_a_spec_and_configure(client: Client) -> None:
    spec = AgentSpec(
        name="pend-created",
        env="pendulum",
        planner=PlannerSpec(kind=PlannerKind.CEM, budget=100, horizon=10),
    )
    created = client.create_agent(spec)
    assert (created.obs_dim, created.act_dim) == (3, 1)
    assert created.action_low == [-2.0] and created.action_high == [2.0]
    assert "pend-created" in client.list_agents()
    with pytest.raises(DaemonError) as e:
        client.create_agent({"name": "pend-created", "env": "pendulum"})
    assert e.value.code == ErrorCode.AGENT_EXISTS
    patched = client.agent("pend-created").configure(budget=50)
    assert patched.planner.budget == 50
    with pytest.raises(DaemonError) as e:
        client.create_agent(AgentSpec(name="bad/name", env="pendulum"))
    assert e.value.code == ErrorCode.INVALID_SPEC


def test_delete_agent_and_over_limit_specs(client: Client) -> None:
    client.create_agent(AgentSpec(name="pend-deleted", env="pendulum"))
    left = client.delete_agent("pend-deleted", remove_data=True)
    assert "pend-deleted" not in left and "pendulum" in left
    with pytest.raises(DaemonError) as e:
        client.agent("pend-deleted").act([1.0, 0.0, 0.0])
    assert e.value.code == ErrorCode.UNKNOWN_AGENT
    with pytest.raises(DaemonError) as e:
        client.delete_agent("pend-deleted")
    assert e.value.code == ErrorCode.UNKNOWN_AGENT
    huge = AgentSpec(name="pend-huge", env="pendulum", planner=PlannerSpec(population=2**32 - 1))
    with pytest.raises(DaemonError) as e:
        client.create_agent(huge)
    assert e.value.code == ErrorCode.OVER_LIMIT and "limits." in str(e.value)


def test_gym_runner_streams_every_transition(client: Client) -> None:
    agent = client.agent("pendulum")
    before = agent.status()
    env = gym.make("Pendulum-v1")
    results = run_gym(env, agent, episodes=2, seed=3, max_steps=40, batch=16)
    env.close()
    assert [r.steps for r in results] == [40, 40]
    assert results[0].episode + 1 == results[1].episode
    after = agent.status()
    assert after.transitions == before.transitions + 80
    assert after.episodes == before.episodes + 2


def test_no_daemon_names_the_endpoint() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    with Client.connect(ep, timeout=0.5) as c:
        t = time.monotonic()
        with pytest.raises(NoReplyError) as e:
            c.agent("pendulum").act([1.0, 0.0, 0.0])
        assert ep in str(e.value) and "0.5" in str(e.value)
        assert time.monotonic() - t < 5


def test_cli_run(gt_daemon: Daemon) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "foresight_client", "run", "--gym-env", "Pendulum-v1",
         "--agent", "pendulum", "--episodes", "2", "--max-steps", "30",
         "--connect", gt_daemon.endpoint, "--json"],
        capture_output=True, text=True, timeout=120, env={**os.environ},
    )
    assert out.returncode == 0, out.stderr
    lines = [json.loads(x) for x in out.stdout.splitlines()]
    assert [x["type"] for x in lines] == ["episode", "episode", "summary"]
    assert lines[0]["steps"] == 30
    bad = subprocess.run(
        [sys.executable, "-m", "foresight_client", "status", "--agent", "nobody",
         "--connect", gt_daemon.endpoint],
        capture_output=True, text=True, timeout=60,
    )
    assert bad.returncode == 1 and "unknown_agent (5)" in bad.stderr
