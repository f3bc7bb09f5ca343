"""baselines/summarize.py files a row's evaluations beside the committed artifacts and prints the row from the
committed copies alone: per run, then per method pooled over every seed's episodes, the pooled mean ± s.e.
being exactly what all the episodes together give."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from lmap_client.scores import cvar, mean_stderr

ROOT = Path(__file__).resolve().parents[1]
DS = "toy-medium"


def evaluation(where: Path, returns: list[float]) -> None:
    """An evaluation directory as lmap_client.evaluate writes it (the fields summarize reads)."""
    where.mkdir(parents=True)
    scores = [r / 10 for r in returns]
    stat = lambda v: dict(zip(("mean", "stderr"), mean_stderr(v), strict=True))  # noqa: E731
    summary = {"episodes": len(returns), "failed": 0, "return": stat(returns), "normalized_score": stat(scores),
               "length": stat([100.0] * len(returns)), "latency_ms": {"p50": 1.0, "p99": 2.0},
               "iterations_per_decision": {"mean": 50.0}}
    (where / "results.json").write_text(json.dumps({"summary": summary}))
    with open(where / "episodes.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", "return", "normalized_score", "length", "error"])
        w.writerows([i, r, r / 10, 100, ""] for i, r in enumerate(returns))


def summarize(root: Path) -> str:
    done = subprocess.run([sys.executable, str(ROOT / "baselines/summarize.py"), DS, "--root", str(root)],
                          capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT / "client-py")})
    assert done.returncode == 0, done.stderr
    return done.stdout


def row(text: str, method: str) -> list[str]:
    lines = [ln for ln in text.splitlines() if ln.startswith(f"| {method} |") and " x " in ln]
    assert len(lines) == 1, text
    return [c.strip() for c in lines[0].strip("|").split("|")]


def test_a_rows_evaluations_are_filed_and_pooled_over_all_episodes(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    lmap = {seed: list(rng.normal(1000 + 300 * seed, 200, size=20)) for seed in range(3)}
    iql = {seed: list(rng.normal(900, 150, size=20)) for seed in range(2)}
    for seed, returns in lmap.items():
        for which in ("defaults", "official", "nosearch"):
            evaluation(tmp_path / f"runs/eval/{DS}-s{seed}/{which}", returns)
    policies = tmp_path / "baselines/policies" / DS
    policies.mkdir(parents=True)
    for seed, returns in iql.items():
        evaluation(tmp_path / f"runs/baselines/eval/{DS}/iql-s{seed}-500cpu", returns)
        (policies / f"iql-s{seed}-500cpu.train.json").write_text(json.dumps({"steps": 7000 + seed * 1000,
                                                                             "train_cpu_s": 498.5}))
    first = summarize(tmp_path)

    assert (tmp_path / f"models/evaluations/{DS}/lmap-s2-nosearch.episodes.csv").is_file()
    assert (policies / "iql-s1-500cpu.eval.json").is_file()
    everything = [r for returns in lmap.values() for r in returns]
    cells = row(first, "lmap, server defaults")
    assert cells[1] == "3 x 20 = 60"
    assert cells[3] == "{:.1f} ± {:.1f}".format(*mean_stderr(everything))
    assert cells[2] == "{:.2f} ± {:.2f}".format(*mean_stderr([r / 10 for r in everything]))
    assert cells[4] == f"{cvar(everything):.1f}"
    cells = row(first, "IQL (500 CPU s)")
    assert cells[1] == "2 x 20 = 40" and cells[6] == "7000,8000"
    assert cells[3] == "{:.1f} ± {:.1f}".format(*mean_stderr([r for v in iql.values() for r in v]))

    # A fresh clone has the committed copies only: the same tables.
    shutil.rmtree(tmp_path / "runs")
    assert summarize(tmp_path) == first


def quality(root: Path, *datasets: str) -> list[list[str]]:
    done = subprocess.run([sys.executable, str(ROOT / "baselines/summarize.py"), "--quality", *datasets,
                           "--root", str(root)],
                          capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT / "client-py")})
    assert done.returncode == 0, done.stderr
    lines = [line for line in done.stdout.splitlines()[2:] if line]  # past the header and the rule
    return [[c.strip() for c in line.strip("|").split("|")] for line in lines]


def a_row(root: Path, lmap: dict[str, float], baselines: dict[str, float], seeds: int = 3,
          spent: float = 498.5) -> None:
    """Three lmap seeds of each row and `seeds` seeds of each baseline at 500 CPU s, 20 episodes each, whose
    returns centre on the given means (normalized score = return / 10)."""
    rng = np.random.default_rng(1)
    for seed in range(3):
        for which, mean in lmap.items():
            evaluation(root / f"runs/eval/{DS}-s{seed}/{which}", list(rng.normal(mean, 50, size=20)))
    policies = root / "baselines/policies" / DS
    policies.mkdir(parents=True, exist_ok=True)
    for algo, mean in baselines.items():
        for seed in range(seeds):
            evaluation(root / f"runs/baselines/eval/{DS}/{algo}-s{seed}-500cpu", list(rng.normal(mean, 50, size=20)))
            (policies / f"{algo}-s{seed}-500cpu.train.json").write_text(json.dumps({"steps": 9000,
                                                                                    "train_cpu_s": spent}))


def test_the_quality_line_checks_a_row_as_the_issue_asks(tmp_path: Path) -> None:
    a_row(tmp_path, {"defaults": 600, "official": 580, "nosearch": 400}, {"bc": 350, "iql": 450, "cql": 300})
    row, summary = quality(tmp_path, DS)
    assert row[0] == DS and row[8] == "3; 3 at 500"
    assert row[9].endswith("s.e.; IQL)") and row[9].startswith("+1")  # about 60 - 45 = +15 normalized
    assert float(row[10]) >= 5 and row[11] == "—"  # no data/ file here: the data's column is empty
    assert [c.split()[0] for c in row[12].split(", ")] == ["s0", "s1", "s2"]  # each seed's defaults: the spread
    assert row[-1] == "✓"
    assert summary[0].startswith("**mean of the 1 complete rows")
    assert summary[1] == row[1].split(" ± ")[0]

    # Level with the ablation: short of the 5 points the issue asks for.
    a_row(tmp_path / "flat", {"defaults": 600, "official": 580, "nosearch": 590}, {"bc": 350, "iql": 450, "cql": 300})
    assert quality(tmp_path / "flat", DS)[0][-1] == "✗"
    # A baseline with two seeds, or one that spent too little of its budget, leaves the row incomplete.
    a_row(tmp_path / "two", {"defaults": 600, "official": 580, "nosearch": 400}, {"bc": 350, "iql": 450, "cql": 300},
          seeds=2)
    rows = quality(tmp_path / "two", DS)
    assert rows[0][-1] == "incomplete: BC (500 CPU s): 2 of 3 seeds; IQL (500 CPU s): 2 of 3 seeds; " \
                          "CQL (500 CPU s): 2 of 3 seeds"
    assert len(rows) == 1  # no complete row, no summary
    a_row(tmp_path / "short", {"defaults": 600, "official": 580, "nosearch": 400}, {"bc": 350, "iql": 450, "cql": 300},
          spent=400)
    assert "under 90% of the budget" in quality(tmp_path / "short", DS)[0][-1]



def a_dataset(path: Path, reward: float) -> None:
    """Two 50-step Hopper episodes, each step earning ``reward``."""
    from lmap_client.datasets import finalize, write_dataset

    n = 100
    rng = np.random.default_rng(0)
    terminals = np.zeros(n, bool)
    terminals[[49, 99]] = True
    arrays = {"observations": rng.normal(size=(n, 11)), "actions": rng.uniform(-1, 1, size=(n, 3)),
              "next_observations": rng.normal(size=(n, 11)), "rewards": np.full(n, reward),
              "terminals": terminals, "timeouts": np.zeros(n, bool)}
    path.parent.mkdir(parents=True, exist_ok=True)
    write_dataset(path, finalize(arrays, {"env_id": "lmap/HopperModNoise-v0"}), validate=False)


def test_the_datas_summary_is_filed_and_a_rebuild_with_other_rows_is_told(tmp_path: Path) -> None:
    a_row(tmp_path, {"defaults": 600, "official": 580, "nosearch": 400}, {"bc": 350, "iql": 450, "cql": 300})
    a_dataset(tmp_path / f"data/{DS}.hdf5", reward=3.0)
    summarize(tmp_path)
    filed = json.loads((tmp_path / f"models/evaluations/{DS}/data.json").read_text())
    assert filed["episodes"] == 2 and filed["return_mean"] == 150.0 and filed["content_sha256"].startswith("sha256:")
    row = quality(tmp_path, DS)[0]
    assert row[7] == f"{filed['normalized_mean']:.2f}" and row[11].startswith("+")  # the seeds score ~60, the data ~5

    # A rebuild that gives other rows: said, and the row keeps the digest and score it was measured with.
    os.utime(tmp_path / f"models/evaluations/{DS}/data.json", (0, 0))
    a_dataset(tmp_path / f"data/{DS}.hdf5", reward=4.0)
    done = subprocess.run([sys.executable, str(ROOT / "baselines/summarize.py"), DS, "--root", str(tmp_path)],
                          capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT / "client-py")})
    assert done.returncode == 0 and "is not the data this row was measured on" in done.stderr, done.stderr
    assert json.loads((tmp_path / f"models/evaluations/{DS}/data.json").read_text()) == filed


def test_the_quality_tables_rows_are_what_the_committed_evaluations_give(tmp_path: Path) -> None:
    """docs/results.md's quality table, where a row is complete, has the pooled cells `summarize.py --quality`
    computes from the committed evaluations, and its summary row is their mean."""
    for kept in ("models/evaluations", "baselines/policies"):
        shutil.copytree(ROOT / kept, tmp_path / kept, ignore=shutil.ignore_patterns("*.npz"))
    computed = quality(tmp_path)
    docs = (ROOT / "docs/results.md").read_text().split("## Quality table", 1)[1].split("\n## ", 1)[0]
    table = [[c.strip() for c in line.strip("|").split("|")] for line in docs.splitlines() if line.startswith("| ")]
    minus = "\u2212"  # the docs' minus sign
    first = re.compile(rf"[{minus}-]?\d+\.\d+ ± \d+\.\d+")

    def cells(row: list[str]) -> list[str]:
        found = [first.search(c) for c in row[1:7]]
        return [m[0].replace(minus, "-") if m else c for m, c in zip(found, row[1:7], strict=True)]

    complete = [r for r in computed if r[-1] in ("✓", "✗")]
    assert complete, computed
    for row in complete:
        documented = [d for d in table if re.fullmatch(rf"{re.escape(row[0])}[⁰-⁹¹²³]*( \(raw return\)[⁰-⁹¹²³]*)?",
                                                       d[0])]
        assert len(documented) == 1, (row[0], [d[0] for d in table])
        assert cells(documented[0]) == row[1:7], row[0]
        assert row[-1] in documented[0][1], (row[0], documented[0][1])  # the defaults' cell carries the verdict
    summary = [d for d in table if d[0].startswith("**mean of the")]
    assert len(summary) == 1
    rows = re.fullmatch(r"\*\*mean of the (\d+) complete rows with normalized scores\*\*", computed[-1][0])
    assert rows, computed[-1]
    assert summary[0][0].startswith(f"**mean of the {rows[1]} MuJoCo rows complete"), summary[0][0]
    assert [c.strip("*") for c in summary[0][1:7]] == computed[-1][1:7]
