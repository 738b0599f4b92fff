"""Learning from Python alone: a learned-ensemble agent with a declarative cost equal to
Pendulum-v1's reward learns to swing up gymnasium's pendulum through the daemon, which
never sees the environment's code.

The loop is episodic model-based RL: after each episode the client waits (at most 60 s)
for the daemon's training worker to refit the ensemble on everything stored, so that the
simulator, much faster than real time, does not outrun the trainer. About 75 s on 2 cores.
"""

from __future__ import annotations

import time

import gymnasium as gym

from foresight_client import (
    AgentSpec,
    CostSpec,
    EnsembleSpec,
    PlannerKind,
    PlannerSpec,
    TrainingSpec,
    pendulum_cost,
    run_gym,
)

from conftest import Daemon

EPISODES = 15


def learned_pendulum_spec(name: str) -> AgentSpec:
    """An agent for an environment the daemon has no code for: dimensions, bounds, a
    small PETS ensemble, iCEM and Pendulum-v1's reward as a declarative cost."""
    return AgentSpec(
        name=name,
        env=None,
        obs_dim=3,
        act_dim=1,
        action_low=[-2.0],
        action_high=[2.0],
        model=EnsembleSpec(members=5, hidden_layers=3, hidden_width=64, particles=4),
        planner=PlannerSpec(kind=PlannerKind.ICEM, budget=200, horizon=25, beta=2.0),
        cost=CostSpec(task=pendulum_cost()),
        training=TrainingSpec(every_transitions=200, epochs=40, patience=5),
        seed=1,
    )


def test_learned_ensemble_swings_up_gymnasium_pendulum() -> None:
    daemon = Daemon("", compute_threads=2)
    try:
        client = daemon.client(timeout=30.0)
        try:
            created = client.create_agent(learned_pendulum_spec("pendulum-learned"))
            assert (created.obs_dim, created.act_dim) == (3, 1)
            agent = client.agent("pendulum-learned")
            env = gym.make("Pendulum-v1")
            started = time.monotonic()
            returns: list[float] = []

            def log(r) -> None:  # type: ignore[no-untyped-def]
                returns.append(r.episode_return)
                print(
                    f"episode {r.index}: return {r.episode_return:.1f}, model v{r.model_version}, "
                    f"{r.mean_act_ms:.1f} ms/act, {time.monotonic() - started:.0f} s",
                    flush=True,
                )

            # Episodic model-based RL: after each episode the daemon refits its ensemble on
            # everything stored (every 200 transitions = every episode) before the next one.
            run_gym(
                env,
                agent,
                EPISODES,
                seed=0,
                deadline=0.15,
                train_between_episodes=60.0,
                on_episode=log,
            )
            env.close()
            status = agent.status()
            assert status.transitions == 200 * EPISODES
            assert status.trainings_done > 0, (
                f"the daemon never trained the model (last error: {status.last_error})"
            )
            mean_last5 = sum(returns[-5:]) / 5
            assert mean_last5 > -400, f"mean return of the last 5 episodes {mean_last5:.1f}: {returns}"
        finally:
            client.close()
    finally:
        daemon.stop()
