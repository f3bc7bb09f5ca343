"""scripts/frontier.py's kept points: the compact iteration counts read back as every decision's iterations, files
of the older form (one entry per decision) still read, and the committed hopper-mod-medium points redraw the
committed table without measuring anything (no server is started: every point is there)."""

from __future__ import annotations

import csv
import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def frontier():
    sys.path.insert(0, str(ROOT / "scripts"))
    spec = importlib.util.spec_from_file_location("frontier", ROOT / "scripts" / "frontier.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_iteration_counts_round_trip():
    f = frontier()
    decisions = [100.0, 3.0, 100.0, 0.0, 27.0, 100.0]
    counts = f.iteration_counts(decisions)
    assert counts == {"100": 3, "3": 1, "0": 1, "27": 1}
    assert sorted(f.iterations_of({"iteration_counts": counts})) == sorted(decisions)
    assert f.iterations_of({"iterations": [1, 2.0]}) == [1.0, 2.0]


def test_committed_points_redraw_the_committed_table(tmp_path):
    shutil.copytree(ROOT / "docs/frontier/points/hopper-mod-medium", tmp_path / "points")
    checkpoints = [a for s in range(3) for a in ("--checkpoint", f"models/seeds/hopper-mod-medium-s{s}")]
    subprocess.run([sys.executable, "scripts/frontier.py", "--name", "hopper-mod-medium", *checkpoints,
                    "--budgets", "100,20,5,10,50,200", "--out", str(tmp_path), "--server-bin", "/nonexistent"],
                   cwd=ROOT, check=True, capture_output=True)
    redrawn = list(csv.DictReader((tmp_path / "frontier.csv").read_text().splitlines()))
    committed = list(csv.DictReader((ROOT / "docs/frontier/hopper-mod-medium.csv").read_text().splitlines()))
    assert redrawn == committed
    assert "| 20 | 51.39 ± 2.93 | 34.3 | 29 |" in (tmp_path / "frontier.md").read_text()
