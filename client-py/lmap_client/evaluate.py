"""``python -m lmap_client.evaluate``: the evaluation farm's command line (see lmap_client/farm.py).

Examples::

    # the planner on two replicas, 100 episodes over 8 worker processes
    python -m lmap_client.evaluate --env lmap/HopperModNoise-v0 --policy lmap --server h1:50051,h2:50051 \\
        --episodes 100 --workers 8 --budget-ms 50 -o root_candidates=64 --out runs/eval/hopper-lmap --plots
    # baselines through the same loop and seeds
    python -m lmap_client.evaluate --env lmap/HopperModNoise-v0 --policy random --episodes 100 --workers 8
    python -m lmap_client.evaluate --env lmap/HopperModNoise-v0 --policy actor:runs/R/actors/step_00200000.npz
    # several models of one server (lmap-server --model-repository) on the same episodes: one table
    python -m lmap_client.evaluate --env lmap/HopperModNoise-v0 --server localhost:50051 \\
        --model hopper-mod-s1 --model hopper-mod-s2 --episodes 20 --out runs/eval/seeds

Exit status: 0 when every episode finished, 1 when some failed (their errors are in episodes.csv), 2 on
bad arguments or when the servers do not answer GetModelInfo.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from . import kernels

kernels.pin()  # before numpy loads (through farm): an actor's episodes must not depend on the CPU's kernels
from .farm import (  # noqa: E402
    FarmConfig,
    evaluate,
    evaluate_models,
    format_comparison,
    format_summary,
    write_comparison,
    write_outputs,
)


def _kv(text: str) -> tuple[str, object]:
    key, sep, raw = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=VALUE")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return key.strip(), value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m lmap_client.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True, help="gymnasium id, e.g. lmap/HopperModNoise-v0")
    p.add_argument("--policy", default="lmap", help="lmap | random | actor:PATH.npz (default lmap)")
    p.add_argument("--episodes", "-n", type=int, default=10)
    p.add_argument("--workers", "-w", type=int, default=1, help="worker processes (spawn); 1 runs in-process")
    p.add_argument("--seed", type=int, default=0, help="episode k resets the env with seed+k")
    p.add_argument("--server", default=os.environ.get("LMAP_SERVER", ""),
                   help="ADDR[,ADDR...] of the planner replicas (default $LMAP_SERVER); https:// turns TLS on")
    p.add_argument("--model", action="append", default=[], metavar="NAME",
                   help="served model to plan with (a server with several); repeated: each model on the same "
                        "episodes, one table (models.md, models.csv) and each model's outputs in OUT/NAME/")
    p.add_argument("--budget-ms", type=int, default=None, help="per-decision budget (default: the server's)")
    p.add_argument("--max-iterations", type=int, default=None, help="iteration cap per decision")
    p.add_argument("--execute-actions", type=int, default=1, help="actions of each macro executed per Act")
    p.add_argument("--override", "-o", action="append", default=[], metavar="NAME=VALUE",
                   help="planner setting override (PlannerSettings field), repeatable")
    p.add_argument("--stream", action="store_true", help="use one ActStream per worker and replica")
    p.add_argument("--token", default=None, help="bearer token (default $LMAP_TOKEN; see --token-file)")
    p.add_argument("--token-file", default=None)
    p.add_argument("--root-cert", default=None, help="PEM of the CA to trust (turns TLS on)")
    p.add_argument("--tls", action="store_true", help="TLS with the system's roots")
    p.add_argument("--deterministic", action="store_true", help="actor policy: tanh(mu) instead of sampling")
    p.add_argument("--max-steps", type=int, default=None, help="truncate episodes after this many steps")
    p.add_argument("--env-kwarg", action="append", default=[], type=_kv, metavar="KEY=VALUE",
                   help="gymnasium.make keyword (JSON value), e.g. horizon=50")
    p.add_argument("--ref", type=float, nargs=2, default=None, metavar=("RANDOM", "EXPERT"),
                   help="reference returns for the normalised score (HIV/currency have none built in)")
    p.add_argument("--alpha", type=float, default=0.1, help="CVaR level (default 0.1)")
    p.add_argument("--ray", default=None, metavar="ADDRESS", help="run on a Ray cluster ('local' starts one)")
    p.add_argument("--out", default=None, help="directory for results.json and episodes.csv")
    p.add_argument("--plots", action="store_true", help="also returns.png and latency.png (needs matplotlib)")
    p.add_argument("--no-progress", action="store_true")
    return p


def config_from_args(args: argparse.Namespace) -> FarmConfig:
    from .client import parse_override, split_servers

    token = args.token
    if args.token_file:
        token = Path(args.token_file).read_text().strip()
    token = token or os.environ.get("LMAP_TOKEN") or None
    servers = split_servers(args.server) if args.server else []
    return FarmConfig(env_id=args.env, policy=args.policy, episodes=args.episodes, workers=args.workers,
                      seed=args.seed, servers=servers, budget_ms=args.budget_ms, max_iterations=args.max_iterations,
                      execute_actions=args.execute_actions, overrides=dict(parse_override(o) for o in args.override),
                      token=token, root_cert=args.root_cert, tls=True if args.tls else None, stream=args.stream,
                      deterministic=args.deterministic, max_steps=args.max_steps, env_kwargs=dict(args.env_kwarg),
                      ref=tuple(args.ref) if args.ref else None, alpha=args.alpha,
                      model=args.model[0] if len(args.model) == 1 else "")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = config_from_args(args)
    except (ValueError, OSError) as e:
        parser.error(str(e))
    if args.plots and not args.out:
        parser.error("--plots needs --out")
    from .errors import LmapError

    several = len(args.model) > 1
    try:
        results = (evaluate_models(cfg, args.model, ray_address=args.ray, progress=not args.no_progress) if several
                   else [evaluate(cfg, ray_address=args.ray, progress=not args.no_progress)])
    except ValueError as e:
        parser.error(str(e))
    except LmapError as e:  # e.g. no server answers GetModelInfo, or it serves no such model
        print(f"error: {e}", file=sys.stderr)
        return 2
    for result in results:
        print(format_summary(result.summary))
    if several:
        print(format_comparison(results))
    if args.out:
        paths = (write_comparison(results, args.out, plots=args.plots) if several
                 else write_outputs(results[0], args.out, plots=args.plots))
        for path in paths:
            print(f"wrote {path}")
    failed = [r for result in results for r in result.rows if r["error"]]
    for r in failed[:5]:
        print(f"episode {r['episode']} failed: {r['error']}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
