"""``python -m lmap_client.collect``: behaviour policies and D4RL-format datasets.

Subcommands: train-sac, rollout, random, replay, pick-medium, build, validate, import, summary.
Every dataset command validates what it writes and exits non-zero if the file does not pass. The numeric
kernels are pinned (``lmap_client.kernels``) so that a build command gives the same rows on any CPU.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from . import kernels

kernels.pin()  # before numpy loads (through envs): a dataset's bytes must not depend on the CPU's kernels
from . import envs  # noqa: E402, F401  (registers the environments)

if TYPE_CHECKING:
    from .datasets import Dataset


def _write(ds: Dataset, out: Path) -> None:
    from .datasets import summary, write_dataset

    write_dataset(out, ds)
    print(json.dumps({"out": str(out), **summary(ds)}, indent=2))


def main(argv: list[str] | None = None) -> int:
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
    sac.add_argument("--until-medium", action="store_true",
                     help="stop once the saved replay buffer holds the medium checkpoint (what medium-replay "
                          "needs; locomotion only, whose window is fixed by the expert reference), or at --steps")

    ro = sub.add_parser("rollout", help="roll out a numpy SAC actor (sampled actions unless --deterministic)")
    ro.add_argument("--actor", required=True, type=Path, help="an actors/step_NNNNNNNN.npz file")
    ro.add_argument("--env", required=True)
    ro.add_argument("--steps", required=True, type=int)
    ro.add_argument("--seed", type=int, default=0)
    ro.add_argument("--out", required=True, type=Path)
    ro.add_argument("--deterministic", action="store_true")

    rnd = sub.add_parser("random", help="uniform random actions (e.g. currency-random)")
    rnd.add_argument("--env", required=True)
    rnd.add_argument("--steps", required=True, type=int)
    rnd.add_argument("--seed", type=int, default=0)
    rnd.add_argument("--out", required=True, type=Path)

    rep = sub.add_parser("replay", help="a run's SB3 replay buffer up to a step (needs stable-baselines3)")
    rep.add_argument("--run-dir", required=True, type=Path)
    rep.add_argument("--until-step", required=True, type=int)
    rep.add_argument("--out", required=True, type=Path)

    pm = sub.add_parser("pick-medium", help="the medium checkpoint ([0.3, 0.45] x expert ref) and the best one")
    pm.add_argument("--run-dir", required=True, type=Path)
    pm.add_argument("--low", type=float, default=0.3)
    pm.add_argument("--high", type=float, default=0.45)

    bd = sub.add_parser("build", help="rebuild a named dataset from a run's actors")
    bd.add_argument("--run-dir", required=True, type=Path)
    bd.add_argument("--kind", required=True, choices=["medium", "medium-replay", "medium-expert"])
    bd.add_argument("--steps", type=int, default=300_000,
                    help="rollout transitions (per part for medium-expert; unused by medium-replay)")
    bd.add_argument("--seed", type=int, default=0)
    bd.add_argument("--out", required=True, type=Path)

    va = sub.add_parser("validate", help="check a dataset file; exit 1 naming every problem")
    va.add_argument("file", type=Path)

    sm = sub.add_parser("summary", help="episode statistics of a dataset file")
    sm.add_argument("file", type=Path)

    im = sub.add_parser("import", help="convert a D4RL HDF5 file, a 1R2R pickle or a Minari dataset")
    im.add_argument("--format", required=True, choices=["d4rl", "1r2r", "minari"])
    im.add_argument("src", help="source file, Minari dataset directory or Minari dataset id")
    im.add_argument("--env", required=True, help="the env id to record (an lmap id gives defaults for the rest)")
    im.add_argument("--out", required=True, type=Path)
    im.add_argument("--max-episode-steps", type=int, default=None, help="for synthesised timeouts")
    im.add_argument("--noise-level", default=None)
    im.add_argument("--horizon-terminals-are-timeouts", choices=["yes", "no"], default=None,
                    help="1r2r: turn terminals at the horizon into timeouts (default: yes for HIV)")

    args = parser.parse_args(argv)
    if args.command == "train-sac":
        from .collection import MEDIUM_RANGE
        from .sac import train_sac

        train_sac(args.env, args.run_dir, args.steps, args.seed, args.checkpoint_every, args.eval_episodes,
                  args.learning_starts, until_medium=MEDIUM_RANGE if args.until_medium else None)
        return 0

    from . import collection, datasets

    try:
        if args.command == "rollout":
            from .policy import ActorPolicy

            policy = ActorPolicy.load(args.actor)
            ds = collection.rollout(args.env, args.steps, args.seed, policy, args.deterministic, progress=True,
                                    extra_metadata={"actor_path": str(args.actor)})
            _write(ds, args.out)
        elif args.command == "random":
            _write(collection.rollout(args.env, args.steps, args.seed, None, progress=True), args.out)
        elif args.command == "replay":
            _write(collection.replay(args.run_dir, args.until_step, progress=True), args.out)
        elif args.command == "pick-medium":
            print(json.dumps(collection.pick_medium(args.run_dir, args.low, args.high), indent=2))
        elif args.command == "build":
            _write(collection.build(args.run_dir, args.kind, args.steps, args.seed, progress=True), args.out)
        elif args.command == "validate":
            errors, warnings = datasets.validate_file(args.file)
            for w in warnings:
                print(f"warning: {w}")
            if errors:
                for e in errors:
                    print(f"error: {e}", file=sys.stderr)
                print(f"{args.file}: INVALID ({len(errors)} problem(s))", file=sys.stderr)
                return 1
            print(f"{args.file}: OK")
        elif args.command == "summary":
            print(json.dumps(datasets.summary(datasets.read_dataset(args.file)), indent=2))
        elif args.command == "import":
            kw = {"max_episode_steps": args.max_episode_steps, "noise_level": args.noise_level}
            if args.format == "d4rl":
                ds = datasets.import_d4rl(args.src, args.env, **kw)
            elif args.format == "1r2r":
                answer = args.horizon_terminals_are_timeouts
                flag = None if answer is None else answer == "yes"
                ds = datasets.import_1r2r(args.src, args.env, horizon_terminals_are_timeouts=flag, **kw)
            else:
                ds = datasets.import_minari(args.src, args.env, **kw)
            _write(ds, args.out)
    except (datasets.DatasetError, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
