"""A dataset's row of the quality table from its committed evaluations: lmap's three rows (the server's
defaults, ``compat = official``, no search) and each baseline, one line per run, then per method the mean ±
s.e. pooled over all its seeds' episodes.

    python baselines/summarize.py walker2d-high-medium [more datasets ...] [--root DIR]

It first files the evaluations that runs/ holds, each beside its kind's committed artifacts (a newer
evaluation replaces the copy):

    runs/eval/<ds>-s<seed>/<row>/            (scripts/eval_lmap.py, row_queue.sh)
        -> models/evaluations/<ds>/lmap-s<seed>-<row>.eval.json and .episodes.csv
    runs/baselines/eval/<ds>/<algo>-s<seed>[-<budget>]/    (baselines/run_queue.sh)
        -> baselines/policies/<ds>/<name>.eval.json and .episodes.csv (beside <name>.train.json)

and then reads the committed copies alone, so that a fresh clone prints the same tables. The pooled mean and
s.e. (std(ddof=1)/sqrt(n) over all episodes, as lmap_client.scores.mean_stderr) are computed from each run's
episode count, mean and s.e., which determine them exactly; the pooled CVaR needs every run's episodes.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import shutil
from collections import defaultdict
from pathlib import Path

from lmap_client.scores import cvar

ROOT = Path(__file__).resolve().parents[1]
LMAP_ROWS = {"defaults": "lmap, server defaults", "official": "lmap, compat = official", "nosearch": "lmap, no search"}
ORDER = {"defaults": 0, "official": 1, "nosearch": 2, "bc": 3, "iql": 4, "cql": 5}
# A baseline run: <algo>-s<seed>, with -<budget> for an equal-compute one (run_queue.sh: NNNs wall-clock
# seconds, NNNcpu CPU seconds); runs of different budgets are different methods and never pooled.
BASELINE_RUN = re.compile(r"^(?P<algo>[a-z]+)-s(?P<seed>\d+)(?:-(?P<budget>\d+(?:s|cpu)))?$")
# lmap's rows are scripts/eval_lmap.py's ROWS.
LMAP_RUN = re.compile(rf"^lmap-s(?P<seed>\d+)-(?P<row>{'|'.join(LMAP_ROWS)})$")


def method(name: str) -> tuple[int, str, str]:
    """(table order, method label, seed) of a run's name: "lmap, no search" for lmap-s0-nosearch; "IQL" for
    a baseline with a step budget, "IQL (1350 s)" or "IQL (3000 CPU s)" for an equal-compute one."""
    if m := LMAP_RUN.match(name):
        return ORDER[m["row"]], LMAP_ROWS[m["row"]], m["seed"]
    m = BASELINE_RUN.match(name)
    if not m:
        raise SystemExit(f"{name}: not a run name lmap-s<seed>-<row> or <algo>-s<seed>[-<budget>]")
    label, budget = m["algo"].upper(), m["budget"]
    if budget:
        label += f" ({budget[:-3]} CPU s)" if budget.endswith("cpu") else f" ({budget[:-1]} s)"
    return ORDER.get(m["algo"], 9), label, m["seed"]


def file_new_evaluations(root: Path, ds: str) -> None:
    """Copies each evaluation in runs/ that is newer than its committed copy (or has none) beside it."""
    found = [(d, root / "baselines/policies" / ds / d.name)
             for d in sorted((root / "runs/baselines/eval" / ds).glob("*"))]
    for d in sorted((root / "runs/eval").glob(f"{ds}-s*")):
        if m := re.fullmatch(re.escape(ds) + r"-s(\d+)", d.name):
            found += [(d / row, root / "models/evaluations" / ds / f"lmap-s{m[1]}-{row}") for row in LMAP_ROWS]
    for src, dst in found:
        results = src / "results.json"
        if not results.is_file():
            continue
        kept, episodes = dst.with_name(dst.name + ".eval.json"), dst.with_name(dst.name + ".episodes.csv")
        same = kept.exists() and kept.read_bytes() == results.read_bytes()
        if kept.exists() and kept.stat().st_mtime >= results.stat().st_mtime and not (same and not episodes.exists()):
            continue  # the committed copy is as new (a copy filed before episodes were kept gets them once)
        kept.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(results, kept)
        if (src / "episodes.csv").is_file():
            shutil.copy2(src / "episodes.csv", episodes)


def pool(parts: list[tuple[int, float, float]]) -> tuple[int, float, float]:
    """(n, mean, s.e.) of all episodes together from each run's (n, mean, s.e. = std(ddof=1)/sqrt(n))."""
    n = sum(k for k, _, _ in parts)
    mean = sum(k * m for k, m, _ in parts) / n
    if n < 2:
        return n, mean, 0.0
    squares = sum((k - 1) * k * se * se + k * (m - mean) ** 2 for k, m, se in parts)
    return n, mean, math.sqrt(squares / (n - 1) / n)


def table(root: Path, ds: str) -> str:
    evals = [p for d in (root / "models/evaluations" / ds, root / "baselines/policies" / ds)
             for p in d.glob("*.eval.json")]
    runs = sorted(((p, p.name.removesuffix(".eval.json")) for p in evals), key=lambda r: (*method(r[1])[:2], r[1]))
    if not runs:
        raise SystemExit(f"{ds}: no evaluations in models/evaluations/{ds} or baselines/policies/{ds}")
    lines = [f"### {ds}", "",
             "| method | seed | normalized score | return | length | latency p50 / p99 (ms) | iterations/decision "
             "| steps | train (CPU s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    parts: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    order: dict[str, int] = {}
    for path, name in runs:
        rank, label, seed = method(name)
        order[label] = rank
        s = json.loads(path.read_text())["summary"]
        n = s["episodes"] - s["failed"]
        rt, ln, lat, ns = s["return"], s["length"], s["latency_ms"], s.get("normalized_score")
        p = parts[label]
        p["seeds"].append(seed)
        p["return"].append((n, rt["mean"], rt["stderr"]))
        p["length"].append((n, ln["mean"], ln["stderr"]))
        if ns:  # HIV and currency have no frozen reference pair: raw returns only
            p["score"].append((n, ns["mean"], ns["stderr"]))
        episodes = path.with_name(name + ".episodes.csv")
        if episodes.is_file():
            with open(episodes) as f:
                p["returns"].extend(float(r["return"]) for r in csv.DictReader(f) if not r["error"])
        else:
            p["missing episodes"].append(name)
        train = path.with_name(name + ".train.json")
        steps = cpu = "—"
        if train.is_file():
            tr = json.loads(train.read_text())
            steps = str(tr["steps"])
            cpu = f"{tr['train_cpu_s']:.0f}" if tr.get("train_cpu_s") else "—"
            p["steps"].append(tr["steps"])
        it = s.get("iterations_per_decision")
        iterations = f"{it['mean']:.1f}" if it else "—"
        score = f"{ns['mean']:.2f} ± {ns['stderr']:.2f}" if ns else "—"
        lines.append(f"| {label} | {seed} | {score} | {rt['mean']:.1f} ± {rt['stderr']:.1f} "
                     f"| {ln['mean']:.1f} ± {ln['stderr']:.1f} | {lat['p50']:.3f} / {lat['p99']:.3f} | {iterations} "
                     f"| {steps} | {cpu} |")
    lines += ["", "| method | seeds x episodes | normalized score (pooled) | return (pooled) | CVaR0.1 return (pooled) "
              "| length (pooled) | steps |",
              "|---|---|---|---|---|---|---|"]
    for label in sorted(parts, key=lambda a: (order[a], a)):
        p = parts[label]
        n, mr, sr = pool(p["return"])
        _, ml, sl = pool(p["length"])
        score = "{:.2f} ± {:.2f}".format(*pool(p["score"])[1:]) if p["score"] else "—"
        tail = f"{cvar(p['returns']):.1f}" if not p["missing episodes"] else "—"
        seeds = len(p["seeds"])
        lines.append(f"| {label} | {seeds} x {n // seeds} = {n} | {score} | {mr:.1f} ± {sr:.1f} | {tail} "
                     f"| {ml:.1f} ± {sl:.1f} | {','.join(map(str, sorted(p['steps']))) or '—'} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("datasets", nargs="+")
    ap.add_argument("--root", type=Path, default=ROOT, help="the repository (default: this one)")
    args = ap.parse_args(argv)
    for ds in args.datasets:
        file_new_evaluations(args.root, ds)
    print("\n".join(table(args.root, ds) for ds in args.datasets))


if __name__ == "__main__":
    main()
