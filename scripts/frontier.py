"""Quality per millisecond: score and iterations per decision of lmap's defaults at each time budget, pooled over
training seeds (one checkpoint each), with the no-search ablation and a baseline as horizontal lines. The curve
a user reads to choose a budget.

    python scripts/frontier.py --name currency-random --checkpoint models/zoo/currency-random \\
        --checkpoint models/seeds/currency-random-s1 --checkpoint models/seeds/currency-random-s2 \\
        --baseline "IQL=129.2+-6.0" --out runs/frontier/currency-random

Each point: EPISODES episodes (env seeds SEED..) per checkpoint, the server's defaults (the model's manifest
defaults included) at that budget, one env worker. Writes OUT/frontier.csv (one row per budget and per seed),
OUT/frontier.md (the pooled table) and OUT/frontier.png. Scores are D4RL normalized where the environment has a
reference, else raw returns. Budget-limited results depend on the CPU: the table names it.

Resumable: each finished point is kept in OUT/points/ (its episodes' scores and how many decisions ran each number
of iterations: a few kB, small enough to commit beside the table), and a rerun with the same arguments measures only
the points not there yet, so a new --baseline only redraws. Points run in the order given.
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
from collections import Counter
from pathlib import Path

import numpy as np

from eval_lmap import SERVER_BIN, serve

BUDGETS = (5, 10, 20, 50, 100, 200)


def cpu_model() -> str:
    """The model name with what tells same-named CPUs apart: "AMD EPYC" is an AVX2 part (family 25) on some
    machines and a faster AVX-512 one (family 26) on others, and a budget buys more iterations on the second."""
    fields: dict[str, str] = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    except OSError:
        return platform.processor() or "unknown CPU"
    flags = set(fields.get("flags", "").split())
    simd = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2"
    extra = [name for flag, name in (("avx512_bf16", "AVX512-BF16"), ("amx_bf16", "AMX")) if flag in flags]
    return (f"{fields.get('model name', 'unknown CPU')} (family {fields.get('cpu family', '?')}, "
            + ", ".join([simd, *extra]) + ")")


def score_of(row: dict) -> float:
    n = row.get("normalized_score")
    return float(n) if isinstance(n, float) and not np.isnan(n) else float(row["return"])


def iteration_counts(iterations: list) -> dict[str, int]:
    """How many decisions ran each number of iterations (a point's file keeps this, not every decision's)."""
    return dict(Counter(str(int(i)) for i in iterations))


def iterations_of(measured: dict) -> list[float]:
    """Every decision's iterations of a kept point (files from before 2026-12-24 list them one by one)."""
    if "iteration_counts" in measured:
        return [float(i) for i, n in measured["iteration_counts"].items() for _ in range(n)]
    return [float(i) for i in measured["iterations"]]


def parse_baseline(text: str) -> tuple[str, float, float]:
    name, _, value = text.partition("=")
    mean, _, se = value.partition("+-")
    if not name or not mean:
        raise SystemExit(f"--baseline: {text!r} is not NAME=MEAN[+-SE]")
    return name, float(mean), float(se or 0.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--name", required=True, help="the dataset, for the table and plot titles")
    parser.add_argument("--checkpoint", required=True, action="append", type=Path, help="one per training seed")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--budgets", default=",".join(map(str, BUDGETS)), help="milliseconds, comma-separated")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--baseline", action="append", default=[], metavar="NAME=MEAN+-SE",
                        help="a horizontal line (the best baseline's score on the same episodes)")
    parser.add_argument("--precision", default="auto", choices=["auto", "f32", "bf16"])
    parser.add_argument("--server-bin", type=Path, default=SERVER_BIN)
    args = parser.parse_args()
    budgets = [int(b) for b in args.budgets.split(",")]
    baselines = [parse_baseline(b) for b in args.baseline]

    from lmap_client.farm import FarmConfig, evaluate

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "points").mkdir(exist_ok=True)
    rows: list[dict] = []
    scores: dict[str, list[float]] = {}  # point ("nosearch" or the budget) -> every episode's score
    iterations: dict[str, list[float]] = {}  # point -> every decision's iterations
    for seed_i, ck in enumerate(args.checkpoint):
        env_id = json.loads((ck / "manifest.json").read_text())["env"]["env_id"]
        points = [("nosearch", 100, {"no_search": True})] + [(str(b), b, {}) for b in budgets]
        done = {point: args.out / "points" / f"{seed_i}-{point}.json" for point, _, _ in points}
        todo = [p for p in points if not done[p[0]].exists()]
        if todo:
            with serve(ck, args.out / f"server-{seed_i}.log", args.precision, [], args.server_bin) as address:
                for point, budget, overrides in todo:
                    cfg = FarmConfig(env_id=env_id, policy="lmap", episodes=args.episodes, workers=1,
                                     seed=args.seed, servers=[address], budget_ms=budget, overrides=overrides)
                    result = evaluate(cfg, progress=False)
                    ok = [r for r in result.rows if not r.get("error")]
                    lat = result.summary.get("latency_ms") or {}
                    measured = {"checkpoint": str(ck), "episodes": args.episodes, "seed": args.seed,
                                "failed": len(result.rows) - len(ok), "scores": [score_of(r) for r in ok],
                                "iteration_counts": iteration_counts([i for r in ok for i in r.get("_iterations", [])]),
                                "latency_p50_ms": lat.get("p50", ""), "latency_p99_ms": lat.get("p99", "")}
                    tmp = done[point].with_suffix(".tmp")
                    tmp.write_text(json.dumps(measured))
                    tmp.replace(done[point])
                    its = iterations_of(measured)
                    print(f"{ck} {point:>8}: score {np.mean(measured['scores']):8.2f}  iterations "
                          f"{np.mean(its) if its else 0.0:6.1f}"
                          f"  failed {measured['failed']}", flush=True)
        for point, budget, _ in points:
            measured = json.loads(done[point].read_text())
            if (measured["checkpoint"], measured["episodes"], measured["seed"]) != (str(ck), args.episodes, args.seed):
                raise SystemExit(f"{done[point]} was measured with other arguments: remove it or choose another --out")
            ep_scores, its = measured["scores"], iterations_of(measured)
            scores.setdefault(point, []).extend(ep_scores)
            iterations.setdefault(point, []).extend(its)
            rows.append({"checkpoint": str(ck), "point": point, "budget_ms": budget, "episodes": len(ep_scores),
                         "failed": measured["failed"], "score_mean": float(np.mean(ep_scores)),
                         "iterations_mean": float(np.mean(its)) if its else 0.0,
                         "latency_p50_ms": measured["latency_p50_ms"], "latency_p99_ms": measured["latency_p99_ms"]})
    budgets = sorted(budgets)

    with open(args.out / "frontier.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)

    def pooled(point: str) -> tuple[float, float]:
        v = np.asarray(scores[point])
        return float(v.mean()), float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0

    cpu = cpu_model()
    lines = [f"### {args.name}: quality per millisecond", "",
             f"lmap defaults, {len(args.checkpoint)} training seed(s) x {args.episodes} episodes (env seeds "
             f"{args.seed}-{args.seed + args.episodes - 1}), one env worker, CPU: {cpu}.", "",
             "| budget (ms) | score (mean ± s.e.) | iterations / decision (mean) | p50 iterations |",
             "|---:|---:|---:|---:|"]
    for b in budgets:
        m, se = pooled(str(b))
        its = np.asarray(iterations[str(b)])
        lines.append(f"| {b} | {m:.2f} ± {se:.2f} | {its.mean():.1f} | {np.percentile(its, 50):.0f} |")
    m, se = pooled("nosearch")
    lines.append(f"| no search | {m:.2f} ± {se:.2f} | - | - |")
    for name, bm, bse in baselines:
        lines.append(f"| {name} | {bm:.2f} ± {bse:.2f} | - | - |")
    (args.out / "frontier.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax_it) = plt.subplots(1, 2, figsize=(11, 4.2))
    ms = [pooled(str(b)) for b in budgets]
    ax.errorbar(budgets, [m for m, _ in ms], yerr=[se for _, se in ms], marker="o", capsize=3, label="lmap defaults")
    m, se = pooled("nosearch")
    ax.axhline(m, color="gray", linestyle="--", label=f"no search ({m:.1f})")
    ax.axhspan(m - se, m + se, color="gray", alpha=0.15)
    for (name, bm, bse), color in zip(baselines, ("tab:red", "tab:green", "tab:purple"), strict=False):
        ax.axhline(bm, color=color, linestyle=":", label=f"{name} ({bm:.1f})")
        ax.axhspan(bm - bse, bm + bse, color=color, alpha=0.1)
    for a in (ax, ax_it):
        a.set_xscale("log")
        a.set_xticks(budgets, [str(b) for b in budgets])
        a.set_xlabel("budget per decision (ms)")
    ax.set_ylabel("score")
    ax.set_title(f"{args.name}: score vs budget")
    ax.legend(fontsize=8)
    ax_it.plot(budgets, [np.mean(iterations[str(b)]) for b in budgets], marker="o")
    ax_it.set_ylabel("iterations per decision (mean)")
    ax_it.set_title(cpu, fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out / "frontier.png", dpi=110)
    print(f"wrote {args.out / 'frontier.md'}, {args.out / 'frontier.csv'}, {args.out / 'frontier.png'}")


if __name__ == "__main__":
    main()
