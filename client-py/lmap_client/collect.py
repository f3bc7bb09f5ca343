"""``python -m lmap_client.collect``: behaviour policies and D4RL-format datasets."""

from __future__ import annotations

import argparse
from pathlib import Path

from . import envs  # noqa: F401  (registers the environments)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m lmap_client.collect", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    sac = sub.add_parser("train-sac", help="train a SAC behaviour policy (resumable; needs the train extra)")
    sac.add_argument("--env", required=True, help="environment id, e.g. lmap/HopperModNoise-v0")
    sac.add_argument("--run-dir", required=True, type=Path)
    sac.add_argument("--steps", type=int, default=1_000_000)
    sac.add_argument("--seed", type=int, default=0)
    sac.add_argument("--checkpoint-every", type=int, default=10_000)
    sac.add_argument("--eval-episodes", type=int, default=5)
    sac.add_argument("--learning-starts", type=int, default=5_000)

    args = parser.parse_args(argv)
    if args.command == "train-sac":
        from .sac import train_sac

        train_sac(args.env, args.run_dir, args.steps, args.seed, args.checkpoint_every, args.eval_episodes,
                  args.learning_starts)


if __name__ == "__main__":
    main()
