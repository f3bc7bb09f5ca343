"""The lmap rows of docs/results.md for one checkpoint: the server's defaults, ``compat = official`` and
the no-search ablation, each over the same episodes (env seeds SEED..SEED+n-1), served by the real
server binary at its default precision (``auto``: bf16 only where the CPU has AMX-BF16/AVX512-BF16 and
it measures faster; the recorded rows were served in bf16 on AMX, ``--precision bf16`` forces it).

    python scripts/eval_lmap.py --checkpoint runs/ckpt-currency --out runs/eval/currency-s0

Writes OUT/<row>/{results.json,episodes.csv}, OUT/<row>.txt (the printed summary) and OUT/server.log.
The environment is the checkpoint's (``env.env_id`` in its manifest) unless --env is given.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

from demo import ROOT, free_port, stop, wait_ready

# The official planner's row sets back what a model's manifest may change: it multiplies its out-of-distribution
# term by zero (no support penalty), backs up leaf returns only, and searches 3 macros deep with 100 iterations
# (its `mcts_itr`).
OFFICIAL = {"compat": "official", "support_penalty": 0.0, "value_backup": "leaf_returns", "depth": 3, "iterations": 100}
ROWS = {"defaults": {}, "official": OFFICIAL, "nosearch": {"no_search": True}}
SERVER_BIN = ROOT / "target/release/lmap-server"


def parse_sets(sets: list[str], option: str) -> dict:
    """KEY=VALUE settings as lmap-server reads them: a VALUE that parses as JSON is that value, else a string."""
    out = {}
    for kv in sets:
        key, sep, raw = kv.partition("=")
        if not sep:
            raise SystemExit(f"{option}: {kv!r} is not KEY=VALUE")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


@contextlib.contextmanager
def serve(checkpoint: Path, log: Path, precision: str = "auto", planner: list[str] = (),
          server_bin: Path = SERVER_BIN) -> Iterator[str]:
    """The real server on `checkpoint` (log to `log`), ready; yields its address and stops it (SIGTERM) after."""
    from lmap_client.client import PlannerClient

    address = f"127.0.0.1:{free_port()}"
    cmd = [str(server_bin), "--checkpoint", str(checkpoint), "--listen", address, "--no-metrics",
           "--precision", precision, *(f"--planner={kv}" for kv in planner)]
    with open(log, "w") as out:
        server = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env={**os.environ, "RUST_BACKTRACE": "0"})
    try:
        wait_ready(PlannerClient(address), server, log, timeout_s=120)
        yield address
    finally:
        code = stop(server)
    if code != 0:
        sys.exit(f"the server on {checkpoint} exited with {code}; see {log}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, type=Path)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--env", default=None, help="default: the checkpoint's env_id")
    parser.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated subset of {','.join(ROWS)}")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--budget-ms", type=int, default=100)
    parser.add_argument("--precision", default="auto", choices=["auto", "f32", "bf16"],
                        help="lmap-server --precision (default: the server's, auto)")
    parser.add_argument("--server-bin", type=Path, default=SERVER_BIN)
    parser.add_argument("--planner", action="append", default=[], metavar="KEY=VALUE",
                        help="a server-wide planner default (lmap-server --planner); a model's manifest "
                             "defaults apply over it")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a per-episode override (PlannerSettings field) on every row, e.g. "
                             "support_penalty=0.3; the row's own settings win")
    parser.add_argument("--max-iterations", type=int, default=None,
                        help="cap iterations per decision (with a generous --budget-ms, no decision is cut)")
    args = parser.parse_args()
    rows = args.rows.split(",")
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        parser.error(f"--rows: unknown {unknown}, expected a subset of {list(ROWS)}")

    extra = parse_sets(args.set, "--set")

    from lmap_client.farm import FarmConfig, evaluate, format_summary, write_outputs

    env_id = args.env or json.loads((args.checkpoint / "manifest.json").read_text())["env"]["env_id"]
    args.out.mkdir(parents=True, exist_ok=True)
    with serve(args.checkpoint, args.out / "server.log", args.precision, args.planner, args.server_bin) as address:
        for row in rows:
            cfg = FarmConfig(env_id=env_id, policy="lmap", episodes=args.episodes, workers=args.workers,
                             seed=args.seed, servers=[address], budget_ms=args.budget_ms,
                             max_iterations=args.max_iterations, overrides={**extra, **ROWS[row]})
            result = evaluate(cfg)
            text = format_summary(result.summary)
            print(f"== {args.checkpoint} {row}\n{text}", flush=True)
            (args.out / f"{row}.txt").write_text(text + "\n")
            write_outputs(result, args.out / row)


if __name__ == "__main__":
    main()
