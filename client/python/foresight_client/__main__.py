"""``python -m foresight_client``: a small command line for the Python client.

Commands::

    run     --gym-env ENV --agent NAME [--episodes N] [--seed S] [--max-steps N] [--no-ingest]
            [--deadline-ms MS] [--wait-training SECONDS]
    create  SPEC.json          create an agent from a JSON spec (the AgentSpec fields)
    status  [--agent NAME]     print agent status (all agents without --agent)

Options of every command (after the command): ``--connect EP`` (repeatable), ``--mode``,
``--prefix``, ``--timeout`` (seconds), ``--zenoh-config FILE`` (TLS, user/password, ...),
``--json`` (one JSON object per result line).
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any, Optional, Sequence

from . import codec
from .client import DEFAULT_ENDPOINT, Client, ForesightError
from .gym_runner import EpisodeResult, run_gym
from .messages import AgentSpec, AgentStatus


def _parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--connect", action="append", default=None, help="daemon endpoint (repeatable)")
    common.add_argument("--mode", default="peer", choices=["peer", "client"], help="Zenoh mode")
    common.add_argument(
        "--zenoh-config", default=None, help="Zenoh configuration file (JSON5: TLS, user/password, ...)"
    )
    common.add_argument("--prefix", default="foresight", help="key prefix the daemon serves under")
    common.add_argument("--timeout", type=float, default=10.0, help="reply timeout in seconds")
    common.add_argument("--json", action="store_true", help="one JSON object per result line")

    p = argparse.ArgumentParser(prog="python -m foresight_client", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", parents=[common], help="run gymnasium episodes against an agent")
    run.add_argument("--gym-env", required=True, help="gymnasium environment id, e.g. Pendulum-v1")
    run.add_argument("--agent", required=True, help="agent name")
    run.add_argument("--episodes", type=int, default=1)
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--max-steps", type=int, default=None)
    run.add_argument("--deadline-ms", type=float, default=None, help="planning deadline per step")
    run.add_argument("--no-ingest", action="store_true", help="do not stream transitions")
    run.add_argument(
        "--wait-training",
        type=float,
        default=None,
        metavar="SECONDS",
        help="after each episode, wait up to SECONDS for the daemon to retrain on it",
    )
    create = sub.add_parser("create", parents=[common], help="create an agent from a JSON spec")
    create.add_argument("spec", help="JSON file with AgentSpec fields")
    status = sub.add_parser("status", parents=[common], help="print agent status")
    status.add_argument("--agent", default=None)
    return p


def _status_line(s: AgentStatus) -> str:
    return (
        f"{s.name}: model v{s.model_version} · {s.transitions} transitions in {s.episodes} episodes"
        f" · {s.acts} acts, p50 {s.act_p50_us / 1e3:.2f} ms, p99 {s.act_p99_us / 1e3:.2f} ms"
        f" · training {'running' if s.training else 'idle'} ({s.trainings_done} done)"
        + (f" · last error: {s.last_error}" if s.last_error else "")
    )


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Runs the command line; returns the exit code."""
    args = _parser().parse_args(argv)
    endpoints = args.connect or [DEFAULT_ENDPOINT]
    try:
        with Client.connect(
            endpoints, mode=args.mode, prefix=args.prefix, timeout=args.timeout, zenoh_config=args.zenoh_config
        ) as client:
            return _run(client, args)
    except ForesightError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


def _run(client: Client, args: Any) -> int:
    if args.command == "run":
        import gymnasium as gym

        env = gym.make(args.gym_env)
        agent = client.agent(args.agent)

        def report(r: EpisodeResult) -> None:
            if args.json:
                print(json.dumps({"type": "episode", "agent": args.agent, "env": args.gym_env, **r.__dict__}), flush=True)
            else:
                print(
                    f"episode {r.index + 1}/{args.episodes}: return {r.episode_return:9.2f} · {r.steps} steps"
                    f" · {r.mean_act_ms:.2f} ms/act · model v{r.model_version}",
                    flush=True,
                )

        results = run_gym(
            env,
            agent,
            args.episodes,
            seed=args.seed,
            max_steps=args.max_steps,
            ingest=not args.no_ingest,
            deadline=None if args.deadline_ms is None else args.deadline_ms / 1e3,
            train_between_episodes=args.wait_training,
            on_episode=report,
        )
        env.close()
        mean = sum(r.episode_return for r in results) / max(len(results), 1)
        if args.json:
            print(json.dumps({"type": "summary", "episodes": len(results), "mean_return": mean}))
        else:
            print(f"mean return over {len(results)} episodes: {mean:.2f}")
        return 0
    if args.command == "create":
        with open(args.spec, encoding="utf-8") as f:
            spec = codec.from_json(AgentSpec, json.load(f))
        created = client.create_agent(spec)
        if args.json:
            print(json.dumps(codec.to_json(created)))
        else:
            print(f"created agent {created.name} (obs {created.obs_dim}, act {created.act_dim})")
        return 0
    if args.command == "status":
        names = [args.agent] if args.agent else client.list_agents()
        if not names and not args.json:
            print("no agents")
        for name in names:
            s = client.agent(name).status()
            print(json.dumps(codec.to_json(s)) if args.json else _status_line(s))
        return 0
    raise AssertionError(args.command)


if __name__ == "__main__":
    sys.exit(main())
