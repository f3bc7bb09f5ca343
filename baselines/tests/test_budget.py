"""baselines/train_d3rlpy.py spends an equal-compute budget: it ends at the whole epoch nearest its CPU seconds
whatever its one-epoch calibration measured, and IQL's cosine schedule ends at zero on the last step.

Runs in the baselines' own venv: `make baselines-test` (see test_resume.py).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from test_resume import PYTHON, TRAIN, tiny_dataset

BUDGET_S = 6.0
STEPS_PER_EPOCH = 100


def train(algo: str, data: Path, out: Path) -> dict:
    done = subprocess.run([str(PYTHON), str(TRAIN), "--algo", algo, "--data", str(data), "--seed", "0",
                           "--cpu-seconds", str(BUDGET_S), "--steps-per-epoch", str(STEPS_PER_EPOCH),
                           "--save-interval", "2", "--out", str(out)], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    return json.loads((out / "train.json").read_text())


def test_a_cpu_budget_is_spent_to_the_nearest_epoch_not_to_the_calibrations_estimate(tmp_path: Path) -> None:
    record = train("bc", tiny_dataset(tmp_path / "tiny.hdf5"), tmp_path / "bc")
    epoch_cpu = record["train_cpu_s"] * STEPS_PER_EPOCH / record["steps"]
    # Half an epoch by the rounding, and the first epochs' warm-up in the rate the plan used.
    assert abs(record["train_cpu_s"] - BUDGET_S) <= 1.5 * epoch_cpu, record
    assert record["steps"] % STEPS_PER_EPOCH == 0
    assert record["calibration"]["first_plan_steps"] > 0 and record["cpu_budget_s"] == BUDGET_S


def test_iqls_cosine_schedule_follows_the_plan_to_zero_at_the_last_step(tmp_path: Path) -> None:
    import d3rlpy

    record = train("iql", tiny_dataset(tmp_path / "tiny.hdf5"), tmp_path / "iql")
    schedule = d3rlpy.load_learnable(str(tmp_path / "iql/model.d3")).impl.modules.actor_optim._lr_scheduler
    assert schedule.T_max == schedule.last_epoch == record["steps"]
    assert schedule.get_last_lr()[0] < 1e-12
