"""scripts/queue_status.py reads the files the queues write (a SAC run's progress.jsonl, an lmap seed's manifest,
metrics and evaluation rows, a baseline run's progress.json, the table workers' logs) and says where each stands."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def status(root: Path) -> str:
    done = subprocess.run([sys.executable, str(ROOT / "scripts/queue_status.py"), "--root", str(root)],
                          capture_output=True, text=True, check=True)
    return done.stdout


def test_it_reports_each_queue_from_its_files(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    sac = runs / "sac-walker2d-mod-s0-rerun"
    sac.mkdir(parents=True)
    lines = [{"step": 300000, "wall_s": 100.0, "sto_mean": 667.2}, {"step": 310000, "wall_s": 300.0, "sto_mean": 693.6}]
    (sac / "progress.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))

    trained, training = runs / "lmap/walker2d-mod-medium-expert-s0", runs / "lmap/walker2d-mod-medium-expert-s1"
    for ck in (trained, training):
        ck.mkdir(parents=True)
    (trained / "manifest.json").write_text(json.dumps({"vqvae": {"cpu_seconds": 1964.0},
                                                       "prior": {"cpu_seconds": 476.0}}))
    for row in ("defaults", "official"):
        (runs / "eval/walker2d-mod-medium-expert-s0" / row).mkdir(parents=True)
        (runs / "eval/walker2d-mod-medium-expert-s0" / row / "results.json").write_text("{}")
    (runs / "lmap/hopper-high-medium-s0").mkdir()  # its lock taken, nothing trained yet
    (runs / "lmap/hopper-mod-medium-s1").mkdir()  # a seed the repository holds: row_queue.sh skips it
    (tmp_path / "models/evaluations/hopper-mod-medium").mkdir(parents=True)
    (tmp_path / "models/evaluations/hopper-mod-medium/lmap-s1-defaults.eval.json").write_text("{}")
    (training / "metrics.jsonl").write_text(json.dumps({"phase": "vqvae", "step": 5150}) + "\n")

    bc = runs / "baselines/walker2d-mod-medium-expert/bc-s0-2440cpu"
    bc.mkdir(parents=True)
    (bc / "progress.json").write_text(json.dumps({"epoch": 149, "step": 149000, "elapsed_s": 1412.1}))
    (runs / "logs").mkdir()
    (runs / "logs/table-B.log").write_text("06:05:20 budget\n[bc s0] step 1000\n06:05:22 train bc-s0-2440cpu\nnoise\n")

    out = status(tmp_path)
    assert "sac-walker2d-mod-s0-rerun" in out and "step  310000" in out and "50 steps/s lately" in out
    assert "walker2d-mod-medium-expert-s0" in out and "trained (2440 CPU s); evaluated: defaults, official" in out
    assert "walker2d-mod-medium-expert-s1" in out and "training vqvae at step 5150; evaluated: no" in out
    assert "hopper-high-medium-s0                not started" in out
    assert "hopper-mod-medium-s1                 committed (models/evaluations), not trained here" in out
    assert "walker2d-mod-medium-expert/bc-s0-2440cpu: epoch 149, step 149000" in out
    assert "table-B.log: 06:05:22 train bc-s0-2440cpu" in out


def test_an_empty_machine_reports_nothing_running(tmp_path: Path) -> None:
    out = status(tmp_path)
    for title in ("SAC runs:\n  none", "lmap seeds:\n  none", "baseline runs in flight:\n  none",
                  "table workers' last steps:\n  none"):
        assert title in out
