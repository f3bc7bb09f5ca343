"""baselines/committed.py, which baselines/run_queue.sh asks before training a run on a machine without runs/: a run
the repository holds whole, having spent at least 90 % of its CPU budget, is not trained again; any other is."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def ask(policies: Path, name: str, budget: str) -> tuple[int, str]:
    done = subprocess.run([sys.executable, str(ROOT / "baselines/committed.py"), str(policies), name, budget],
                          capture_output=True, text=True)
    return done.returncode, done.stdout.strip()


FILES = (".npz", ".train.json", ".eval.json")


def commit_run(policies: Path, name: str, train_cpu_s: float | None, files: tuple[str, ...] = FILES) -> None:
    policies.mkdir(parents=True, exist_ok=True)
    for ext in files:
        record = {"algo": "iql", "steps": 1000} | ({} if train_cpu_s is None else {"train_cpu_s": train_cpu_s})
        (policies / f"{name}{ext}").write_text(json.dumps(record) if ext == ".train.json" else "{}")


def test_a_run_committed_with_its_budget_spent_is_skipped(tmp_path: Path) -> None:
    commit_run(tmp_path, "iql-s1-1350cpu", 1282.7)
    assert ask(tmp_path, "iql-s1-1350cpu", "1350cpu") == (0, "committed, 1283 of 1350 CPU s spent")


def test_a_run_that_spent_under_nine_tenths_of_its_budget_is_trained_again(tmp_path: Path) -> None:
    commit_run(tmp_path, "iql-s0-1350cpu", 1049.4)
    code, why = ask(tmp_path, "iql-s0-1350cpu", "1350cpu")
    assert code == 1 and "spent 1049 of 1350" in why
    # The line is 90 %: 1215 of 1350 stands.
    commit_run(tmp_path, "bc-s0-1350cpu", 1215.0)
    assert ask(tmp_path, "bc-s0-1350cpu", "1350cpu")[0] == 0


def test_a_run_missing_a_file_or_its_cpu_record_is_trained(tmp_path: Path) -> None:
    commit_run(tmp_path, "cql-s0-1290cpu", 1327.0, files=(".npz", ".train.json"))
    code, why = ask(tmp_path, "cql-s0-1290cpu", "1290cpu")
    assert code == 1 and "cql-s0-1290cpu.eval.json" in why
    commit_run(tmp_path, "bc-s2-1290cpu", None)
    assert ask(tmp_path, "bc-s2-1290cpu", "1290cpu")[0] == 1
    assert ask(tmp_path, "bc-s9-1290cpu", "1290cpu")[0] == 1


def test_a_step_budget_needs_only_the_files(tmp_path: Path) -> None:
    commit_run(tmp_path, "bc-s0", None)
    assert ask(tmp_path, "bc-s0", "20000") == (0, "committed")


def test_the_shipped_rows_reruns_are_the_runs_short_of_their_budget() -> None:
    # The reruns the compute plan queues (docs/results.md, "Equal compute is spent") are what the rule picks.
    evals = (ROOT / "baselines/policies").glob("*/*cpu.eval.json")
    names = [(p.parent, p.name.removesuffix(".eval.json")) for p in evals]
    assert len(names) >= 25
    short = sorted(f"{d.name}/{n}" for d, n in names if ask(d, n, n.rsplit("-", 1)[1])[0] != 0)
    queued = {"currency-random/iql-s0-1350cpu", "currency-random/bc-s1-1350cpu", "currency-random/bc-s2-1350cpu",
              "walker2d-mod-medium/iql-s0-3000cpu", "walker2d-mod-medium/bc-s2-3000cpu"}
    assert set(short) <= queued, short
