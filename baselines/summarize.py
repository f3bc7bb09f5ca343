"""Markdown tables of the baseline evaluations: one row per run, then per method the pooled mean ± s.e.
over all seeds x episodes (std(ddof=1)/sqrt(n), as lmap_client.scores.mean_stderr).

    python baselines/summarize.py hopper-mod-medium [hopper-mod-medium-replay ...]

Reads runs/baselines/eval/<dataset>/<algo>-s<seed>/{results.json,episodes.csv} and
baselines/policies/<dataset>/<algo>-s<seed>.train.json; copies each results.json next to the policy as
<algo>-s<seed>.eval.json.
"""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
import sys
from collections import defaultdict
from pathlib import Path

from lmap_client.scores import cvar
from lmap_client.scores import mean_stderr as mean_se

ROOT = Path(__file__).resolve().parents[1]
ORDER = {"bc": 0, "iql": 1, "cql": 2}
# A run directory: <algo>-s<seed>, with -<budget> for an equal-compute run (run_queue.sh: NNNs wall-clock
# seconds, NNNcpu CPU seconds); runs of different budgets are different methods and never pooled.
RUN_NAME = re.compile(r"^(?P<algo>[a-z]+)-s(?P<seed>\d+)(?:-(?P<budget>\d+(?:s|cpu)))?$")


def method(name: str) -> tuple[int, str, str]:
    """(algorithm order, method label, seed) of a run directory's name: "IQL" for a step budget,
    "IQL (1350 s)" or "IQL (3000 CPU s)" for an equal-compute one."""
    m = RUN_NAME.match(name)
    if not m:
        raise SystemExit(f"{name}: not a run name <algo>-s<seed>[-<budget>]")
    label, budget = m["algo"].upper(), m["budget"]
    if budget:
        label += f" ({budget[:-3]} CPU s)" if budget.endswith("cpu") else f" ({budget[:-1]} s)"
    return ORDER.get(m["algo"], 9), label, m["seed"]


def table(ds: str) -> str:
    ev = ROOT / "runs/baselines/eval" / ds
    pol = ROOT / "baselines/policies" / ds
    runs = sorted((d for d in ev.iterdir() if (d / "results.json").exists()),
                  key=lambda d: (*method(d.name)[:2], d.name))
    lines = [f"### {ds}", "",
             "| method | seed | normalized score | return | length | latency p50 / p99 (ms) | steps | batch "
             "| train wall (s) | steps/s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    pooled: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    order: dict[str, int] = {}
    steps_of: dict[str, set] = defaultdict(set)
    for d in runs:
        rank, algo, seed = method(d.name)
        order[algo] = rank
        res = json.loads((d / "results.json").read_text())
        shutil.copy(d / "results.json", pol / f"{d.name}.eval.json")
        s = res["summary"]
        tr = json.loads((pol / f"{d.name}.train.json").read_text())
        with open(d / "episodes.csv") as f:
            rows = [r for r in csv.DictReader(f) if not r["error"]]
        for r in rows:
            score = float(r.get("normalized_score") or "nan")
            if math.isfinite(score):  # HIV and currency have no frozen reference pair: raw returns only
                pooled[algo]["score"].append(score)
            pooled[algo]["return"].append(float(r["return"]))
            pooled[algo]["length"].append(float(r["length"]))
        steps_of[algo].add(tr["steps"])
        rt, ln, lat = s["return"], s["length"], s["latency_ms"]
        ns = s.get("normalized_score")
        score = f"{ns['mean']:.2f} ± {ns['stderr']:.2f}" if ns else "—"
        lines.append(f"| {algo} | {seed} | {score} | {rt['mean']:.1f} ± {rt['stderr']:.1f} "
                     f"| {ln['mean']:.1f} ± {ln['stderr']:.1f} | {lat['p50']:.3f} / {lat['p99']:.3f} | {tr['steps']} "
                     f"| {tr['batch_size']} | {tr['train_wall_s']:.0f} | {tr['steps_per_s']:.1f} |")
    lines += ["", "| method | seeds x episodes | normalized score (pooled) | return (pooled) | CVaR0.1 return (pooled) "
              "| length (pooled) | steps |",
              "|---|---|---|---|---|---|---|"]
    for algo in sorted(pooled, key=lambda a: (order[a], a)):
        p = pooled[algo]
        n_seeds = sum(1 for d in runs if method(d.name)[1] == algo)
        n = len(p["return"])
        score = "{:.2f} ± {:.2f}".format(*mean_se(p["score"])) if p["score"] else "—"
        mr, sr = mean_se(p["return"])
        ml, sl = mean_se(p["length"])
        lines.append(f"| {algo} | {n_seeds} x {n // max(n_seeds, 1)} = {n} "
                     f"| {score} | {mr:.1f} ± {sr:.1f} | {cvar(p['return']):.1f} | {ml:.1f} ± {sl:.1f} "
                     f"| {','.join(map(str, sorted(steps_of[algo])))} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print("\n".join(table(ds) for ds in (sys.argv[1:] or ["hopper-mod-medium"])))
