"""A dataset's row of the quality table from its committed evaluations: lmap's three rows (the server's
defaults, ``compat = official``, no search) and each baseline, one line per run, then per method the mean ±
s.e. pooled over all its seeds' episodes.

    python baselines/summarize.py walker2d-high-medium [more datasets ...] [--root DIR]
    python baselines/summarize.py --quality [datasets ...]     # the quality table's rows and summary row

It first files the evaluations that runs/ holds, each beside its kind's committed artifacts (a newer
evaluation replaces the copy):

    runs/eval/<ds>-s<seed>/<row>/            (scripts/eval_lmap.py, row_queue.sh)
        -> models/evaluations/<ds>/lmap-s<seed>-<row>.eval.json and .episodes.csv
    runs/baselines/eval/<ds>/<algo>-s<seed>[-<budget>]/    (baselines/run_queue.sh)
        -> baselines/policies/<ds>/<name>.eval.json and .episodes.csv (beside <name>.train.json)
    data/<ds>.hdf5 (its `collect summary`: episodes, mean return, content digest)
        -> models/evaluations/<ds>/data.json (kept when a rebuilt file's content differs: said on stderr)

and then reads the committed copies alone, so that a fresh clone prints the same tables. The pooled mean and
s.e. (std(ddof=1)/sqrt(n) over all episodes, as lmap_client.scores.mean_stderr) are computed from each run's
episode count, mean and s.e., which determine them exactly; the pooled CVaR needs every run's episodes.

``--quality`` prints one line per dataset (every dataset of models/evaluations/ by default): lmap's three rows and the
baselines at equal compute (the ``NNNcpu`` budget with the most runs), pooled, the data's own score (its data.json),
each training seed's defaults (the recipe's spread), and the issue's checks: the defaults ahead of the best
baseline, at least MIN_GAIN ahead of their no-search ablation, and every training seed's defaults at or above the
data. A row is complete with 3 seeds in every column and every baseline run at >= 90 % of its budget (committed.py);
the summary line is the mean over the complete rows with normalized scores (the MuJoCo ones).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import shutil
import sys
from collections import defaultdict
from pathlib import Path

from committed import SPENT_ENOUGH

from lmap_client.scores import cvar

ROOT = Path(__file__).resolve().parents[1]
LMAP_ROWS = {"defaults": "lmap, server defaults", "official": "lmap, compat = official", "nosearch": "lmap, no search"}
ORDER = {"defaults": 0, "official": 1, "nosearch": 2, "bc": 3, "iql": 4, "cql": 5}
# A baseline run: <algo>-s<seed>, with -<budget> for an equal-compute one (run_queue.sh: NNNs wall-clock
# seconds, NNNcpu CPU seconds); runs of different budgets are different methods and never pooled.
BASELINE_RUN = re.compile(r"^(?P<algo>[a-z]+)-s(?P<seed>\d+)(?:-(?P<budget>\d+(?:s|cpu)))?$")
# lmap's rows are scripts/eval_lmap.py's ROWS.
LMAP_RUN = re.compile(rf"^lmap-s(?P<seed>\d+)-(?P<row>{'|'.join(LMAP_ROWS)})$")
BASELINES = ("BC", "IQL", "CQL")
SEEDS = 3  # a complete row: every column at this many training seeds (issue #19)
MIN_GAIN = 5.0  # the defaults' lead over their no-search ablation that a row aims at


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


def file_data_summary(root: Path, ds: str) -> None:
    """Files data/<ds>.hdf5's summary (``collect summary``: episodes, returns, content digest) as the row's
    models/evaluations/<ds>/data.json, where the row has evaluations. A file whose content digest differs from the
    filed one is another dataset than the one the row was measured on: said on stderr, and the filed copy stays."""
    path, kept = root / "data" / f"{ds}.hdf5", root / "models/evaluations" / ds / "data.json"
    if not path.is_file() or not kept.parent.is_dir():
        return
    if kept.is_file() and kept.stat().st_mtime >= path.stat().st_mtime:
        return  # filed from this file (or a later one) already
    from lmap_client.datasets import read_dataset, summary

    stats = {"file": f"data/{ds}.hdf5", **summary(read_dataset(path))}
    if kept.is_file():
        filed = json.loads(kept.read_text())["content_sha256"]
        if filed != stats["content_sha256"]:
            print(f"{path}: content {stats['content_sha256']} is not the data this row was measured on ({filed}, "
                  f"{kept}); {kept} is left as it is", file=sys.stderr)
            return
    kept.write_text(json.dumps(stats, indent=1) + "\n")


def pool(parts: list[tuple[int, float, float]]) -> tuple[int, float, float]:
    """(n, mean, s.e.) of all episodes together from each run's (n, mean, s.e. = std(ddof=1)/sqrt(n))."""
    n = sum(k for k, _, _ in parts)
    mean = sum(k * m for k, m, _ in parts) / n
    if n < 2:
        return n, mean, 0.0
    squares = sum((k - 1) * k * se * se + k * (m - mean) ** 2 for k, m, se in parts)
    return n, mean, math.sqrt(squares / (n - 1) / n)


Parts = dict[str, dict[str, list]]


def collect(root: Path, ds: str) -> tuple[Parts, dict[str, int], list[str]]:
    """Per method label, its runs' (n, mean, s.e.) of score, return and length, seeds, steps, CPU seconds spent
    and episode returns; the labels' table order; the table's per-run lines."""
    evals = [p for d in (root / "models/evaluations" / ds, root / "baselines/policies" / ds)
             for p in d.glob("*.eval.json")]
    runs = sorted(((p, p.name.removesuffix(".eval.json")) for p in evals), key=lambda r: (*method(r[1])[:2], r[1]))
    if not runs:
        raise SystemExit(f"{ds}: no evaluations in models/evaluations/{ds} or baselines/policies/{ds}")
    lines = []
    parts: Parts = defaultdict(lambda: defaultdict(list))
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
            p["cpu_spent"].append(tr.get("train_cpu_s") or 0.0)
        it = s.get("iterations_per_decision")
        iterations = f"{it['mean']:.1f}" if it else "—"
        score = f"{ns['mean']:.2f} ± {ns['stderr']:.2f}" if ns else "—"
        lines.append(f"| {label} | {seed} | {score} | {rt['mean']:.1f} ± {rt['stderr']:.1f} "
                     f"| {ln['mean']:.1f} ± {ln['stderr']:.1f} | {lat['p50']:.3f} / {lat['p99']:.3f} | {iterations} "
                     f"| {steps} | {cpu} |")
    return parts, order, lines


def table(root: Path, ds: str) -> str:
    parts, order, runs = collect(root, ds)
    lines = [f"### {ds}", "",
             "| method | seed | normalized score | return | length | latency p50 / p99 (ms) | iterations/decision "
             "| steps | train (CPU s) |",
             "|---|---|---|---|---|---|---|---|---|", *runs]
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


def data_score(root: Path, ds: str, normalized: bool) -> float | None:
    """The data's own score (its complete episodes' mean, normalized where the row is) from the row's filed
    data.json; None where no machine has filed it yet."""
    kept = root / "models/evaluations" / ds / "data.json"
    if not kept.is_file():
        return None
    return float(json.loads(kept.read_text())["normalized_mean" if normalized else "return_mean"])


def equal_compute_budget(parts: Parts) -> str | None:
    """The CPU-seconds budget ("2400") that most of the row's baseline runs were given."""
    runs: dict[str, int] = defaultdict(int)
    for label, p in parts.items():
        if m := re.fullmatch(rf"(?:{'|'.join(BASELINES)}) \((\d+) CPU s\)", label):
            runs[m[1]] += len(p["seeds"])
    return max(runs, key=lambda b: (runs[b], int(b))) if runs else None


def quality_row(root: Path, ds: str) -> dict:
    """One dataset's cells of the quality table and the issue's checks on them."""
    parts, _, _ = collect(root, ds)
    lmap = [LMAP_ROWS[r] for r in ("defaults", "official", "nosearch")]
    normalized = all(parts[label]["score"] for label in lmap)
    key = "score" if normalized else "return"
    budget = equal_compute_budget(parts)
    columns = lmap + [f"{algo} ({budget} CPU s)" for algo in BASELINES]
    row: dict = {"dataset": ds, "normalized": normalized, "budget": budget, "cells": {}, "seeds": {}, "missing": []}
    for label in columns:
        p = parts.get(label)
        if not p or not p[key]:
            row["cells"][label] = None
            row["missing"].append(f"{label}: no runs")
            continue
        row["cells"][label] = pool(p[key])
        row["seeds"][label] = len(p["seeds"])
        if len(p["seeds"]) < SEEDS:
            row["missing"].append(f"{label}: {len(p['seeds'])} of {SEEDS} seeds")
        short = [c for c in p["cpu_spent"] if budget and c < SPENT_ENOUGH * float(budget)]
        if short:
            row["missing"].append(f"{label}: {len(short)} run(s) under {SPENT_ENOUGH:.0%} of the budget")
    row["data"] = data_score(root, ds, normalized)
    defaults, nosearch = row["cells"][lmap[0]], row["cells"][lmap[2]]
    baselines = [(label, row["cells"][label]) for label in columns[3:] if row["cells"][label]]
    row["complete"] = not row["missing"]
    if defaults and baselines:
        label, best = max(baselines, key=lambda b: b[1][1])
        row["best_baseline"] = label.split(" ")[0]
        row["lead"] = (defaults[1] - best[1], math.hypot(defaults[2], best[2]))
    if defaults and nosearch:
        row["gain"] = defaults[1] - nosearch[1]
    if defaults:
        row["by_seed"] = sorted(zip(parts[lmap[0]]["seeds"], (m for _, m, _ in parts[lmap[0]][key]), strict=True))
        row["worst_seed"] = min(m for _, m in row["by_seed"])
    checks = [row.get("lead", (-1.0, 0))[0] > 0, row.get("gain", -1.0) >= MIN_GAIN,
              row["data"] is None or row.get("worst_seed", -math.inf) >= row["data"]]
    row["verdict"] = ("✓" if all(checks) else "✗") if row["complete"] else "incomplete"
    return row


def quality(root: Path, datasets: list[str]) -> str:
    rows = [quality_row(root, ds) for ds in datasets]
    head = [*(LMAP_ROWS[r] for r in ("defaults", "official", "nosearch")), *BASELINES]
    lines = ["| dataset | " + " | ".join(head) + " | the data | seeds (lmap; baselines at CPU s) "
             "| lead over the best baseline (s.e.) | lead over no search | worst seed over the data | defaults by seed "
             "| verdict |",
             "|---|" + "---:|" * (len(head) + 1) + "---|---:|---:|---:|---|---|"]
    for r in rows:
        digits = 2 if r["normalized"] else 1
        cells = [f"{c[1]:.{digits}f} ± {c[2]:.{digits}f}" if c else "—" for c in r["cells"].values()]
        data = f"{r['data']:.{digits}f}" if r["data"] is not None else "—"
        counts = list(r["seeds"].values())
        seeds = f"{min(counts[:3], default=0)}; {min(counts[3:], default=0)}"
        lead = "{:+.{d}f} ({:.1f} s.e.; {})".format(r["lead"][0], r["lead"][0] / r["lead"][1] if r["lead"][1] else 0,
                                                  r["best_baseline"], d=digits) if "lead" in r else "—"
        gain = f"{r['gain']:+.{digits}f}" if "gain" in r else "—"
        worst = f"{r['worst_seed'] - r['data']:+.{digits}f}" if "worst_seed" in r and r["data"] is not None else "—"
        by_seed = ", ".join(f"s{seed} {m:.{digits}f}" for seed, m in r.get("by_seed", [])) or "—"
        verdict = r["verdict"] + (f": {'; '.join(r['missing'])}" if r["missing"] else "")
        lines.append(f"| {r['dataset']} | {' | '.join(cells)} | {data} | {seeds} at {r['budget'] or '—'} | {lead} "
                     f"| {gain} | {worst} | {by_seed} | {verdict} |")
    complete = [r for r in rows if r["complete"] and r["normalized"]]
    if complete:
        columns = [[c[1] for c in r["cells"].values()] for r in complete]
        means = [sum(column) / len(complete) for column in zip(*columns, strict=True)]
        data = [r["data"] for r in complete]
        data_mean = f"{sum(data) / len(data):.2f}" if None not in data else "—"
        lines.append(f"| **mean of the {len(complete)} complete rows with normalized scores** | "
                     + " | ".join(f"{m:.2f}" for m in means) + f" | {data_mean} | | | | | | |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("datasets", nargs="*", help="with --quality, every dataset of models/evaluations/ by default")
    ap.add_argument("--root", type=Path, default=ROOT, help="the repository (default: this one)")
    ap.add_argument("--quality", action="store_true", help="the quality table's rows and summary row instead")
    args = ap.parse_args(argv)
    datasets = args.datasets
    if args.quality and not datasets:
        kept = args.root / "models/evaluations"
        datasets = sorted(d.name for d in kept.iterdir() if d.is_dir()) if kept.is_dir() else []
    if not datasets:
        ap.error("name a dataset (or --quality for all of them)")
    for ds in datasets:
        file_new_evaluations(args.root, ds)
        file_data_summary(args.root, ds)
    print(quality(args.root, datasets) if args.quality else "\n".join(table(args.root, ds) for ds in datasets))


if __name__ == "__main__":
    main()
