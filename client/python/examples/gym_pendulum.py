"""Drive gymnasium's Pendulum-v1 with a Foresight agent from Python.

Usage (a daemon on tcp/127.0.0.1:7447)::

    python client/python/examples/gym_pendulum.py [ENDPOINT] [EPISODES]

Creates ``pendulum-learned`` if the daemon does not host it: an agent for an environment
the daemon has no code for (dimensions, bounds, a learned ensemble and Pendulum-v1's
reward as a declarative cost), then runs episodes and prints the returns and the agent's
training progress.
"""

from __future__ import annotations

import sys

import gymnasium as gym

from foresight_client import (
    AgentSpec,
    Client,
    CostSpec,
    EnsembleSpec,
    PlannerKind,
    PlannerSpec,
    pendulum_cost,
    run_gym,
)


def main() -> None:
    """Runs the example."""
    endpoint = sys.argv[1] if len(sys.argv) > 1 else "tcp/127.0.0.1:7447"
    episodes = int(sys.argv[2]) if len(sys.argv) > 2 else 15
    with Client.connect(endpoint) as client:
        client.wait_for_daemon(10.0)
        if "pendulum-learned" not in client.list_agents():
            client.create_agent(
                AgentSpec(
                    name="pendulum-learned",
                    obs_dim=3,
                    act_dim=1,
                    action_low=[-2.0],
                    action_high=[2.0],
                    model=EnsembleSpec(hidden_layers=3, hidden_width=64, particles=4),
                    planner=PlannerSpec(kind=PlannerKind.ICEM, budget=200, horizon=25),
                    cost=CostSpec(task=pendulum_cost()),
                )
            )
        agent = client.agent("pendulum-learned")
        env = gym.make("Pendulum-v1")
        run_gym(
            env,
            agent,
            episodes,
            train_between_episodes=60.0,  # let the daemon refit after every episode
            on_episode=lambda r: print(
                f"episode {r.index}: return {r.episode_return:.1f} (model v{r.model_version})"
            ),
        )
        s = agent.status()
        print(f"{s.transitions} transitions stored, {s.trainings_done} trainings done")


if __name__ == "__main__":
    main()
