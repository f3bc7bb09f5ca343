"""Step one episode against a running lmap server and print, per decision, the observation, the
action taken, the reward and the planner's expected (normalized) return: the way to see what the
search does in a state.

    python scripts/trace_episode.py --server 127.0.0.1:50051 --env lmap/CurrencyExchange-v0 --seed 1001
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--server", required=True)
    parser.add_argument("--env", required=True)
    parser.add_argument("--seed", type=int, default=0, help="env reset seed (also the planner's seed)")
    parser.add_argument("--budget-ms", type=int, default=100)
    parser.add_argument("--override", "-o", action="append", default=[], metavar="NAME=VALUE",
                        help="planner setting override, repeatable")
    args = parser.parse_args()

    import lmap_client.envs  # noqa: F401  (registers the lmap/ environments)
    from lmap_client.client import PlannerClient, parse_override

    env = gym.make(args.env)
    obs, _ = env.reset(seed=args.seed)
    np.set_printoptions(precision=2, suppress=True)
    with PlannerClient(args.server) as client:
        ep = client.episode(seed=args.seed, budget_ms=args.budget_ms, **dict(parse_override(o) for o in args.override))
        total, step, done = 0.0, 0, False
        while not done:
            ep.act(obs)
            action = ep.last.action
            next_obs, reward, terminated, truncated, _ = env.step(action)
            print(f"step {step:4d}  obs {obs}  action {action}  reward {reward:9.3f}  "
                  f"expected return {ep.last.expected_return:+.3f}")
            total += float(reward)
            obs, step, done = next_obs, step + 1, terminated or truncated
        ep.close()
    print(f"return {total:.2f} over {step} steps")


if __name__ == "__main__":
    main()
