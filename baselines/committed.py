"""Whether a baseline run is already in the repository, so that a queue on a fresh machine does not train it again.

    python baselines/committed.py baselines/policies/DATASET NAME BUDGET   # exit 0: committed, 1: train it

A run counts as committed when its policy, its training record and its evaluation (``NAME.npz``, ``NAME.train.json``,
``NAME.eval.json``: what ``run_queue.sh`` and ``summarize.py`` leave in ``baselines/policies/DATASET``) are all there,
and, for a CPU-seconds budget (``NNNcpu``), the run spent at least 90 % of it: runs from before the budget was replanned
during training spent as little as 55 %, and those are to be trained again.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

SPENT_ENOUGH = 0.9


def committed(policies: Path, name: str, budget: str) -> tuple[bool, str]:
    """(whether the run ``name`` in ``policies`` stands as done for ``budget``, why)."""
    missing = [p.name for p in (policies / f"{name}{ext}" for ext in (".npz", ".train.json", ".eval.json"))
               if not p.is_file()]
    if missing:
        return False, f"not committed ({', '.join(missing)} missing)"
    if budget.endswith("cpu"):
        want = float(budget.removesuffix("cpu"))
        spent = json.loads((policies / f"{name}.train.json").read_text()).get("train_cpu_s")
        if spent is None:
            return False, "committed without train_cpu_s: cannot tell what it spent"
        if spent < SPENT_ENOUGH * want:
            return False, f"committed but spent {spent:.0f} of {want:.0f} CPU s (under {SPENT_ENOUGH:.0%})"
        return True, f"committed, {spent:.0f} of {want:.0f} CPU s spent"
    return True, "committed"


def main(argv: list[str]) -> int:
    if len(argv) != 3:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    done, why = committed(Path(argv[0]), argv[1], argv[2])
    print(why)
    return 0 if done else 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
