"""baselines/train_d3rlpy.py resumes a killed run from its last resume point, with the same steps.

Runs in the baselines' own venv, not in `make test` (d3rlpy's PyPI torch wheel is a CUDA build of several
GB, which the test command does not install): `make baselines-test` (see baselines/README.md).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
PYTHON = Path(sys.executable)
TRAIN = ROOT / "baselines/train_d3rlpy.py"


def tiny_dataset(path: Path) -> Path:
    rng = np.random.default_rng(0)
    n = 2000
    with h5py.File(path, "w") as h:
        h["observations"] = rng.normal(size=(n, 3)).astype(np.float32)
        h["actions"] = rng.uniform(-1, 1, size=(n, 1)).astype(np.float32)
        h["rewards"] = rng.normal(size=n).astype(np.float32)
        h["terminals"] = np.zeros(n, bool)
        h["timeouts"] = np.arange(n) % 100 == 99
    return path


def command(data: Path, out: Path, seed: int = 0) -> list[str]:
    return [str(PYTHON), str(TRAIN), "--algo", "bc", "--data", str(data), "--seed", str(seed), "--steps", "1000",
            "--steps-per-epoch", "100", "--save-interval", "1", "--out", str(out)]


def test_a_killed_run_resumes_from_its_last_resume_point_to_the_steps_it_was_given(tmp_path: Path) -> None:
    data, out = tiny_dataset(tmp_path / "tiny.hdf5"), tmp_path / "bc"
    run = subprocess.Popen(command(data, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while run.poll() is None and not (out / "resume.json").exists():
        time.sleep(0.01)
    run.kill()
    run.wait()
    assert not (out / "train.json").exists(), "the run finished before it could be killed"
    killed_at = json.loads((out / "resume.json").read_text())["step"]
    assert 0 < killed_at < 1000

    # Other settings on the same --out are refused, naming the setting; the resume point stays.
    other = subprocess.run(command(data, out, seed=1), capture_output=True, text=True)
    assert other.returncode != 0
    assert "seed: 1, but the run" in other.stderr, other.stderr
    assert (out / "resume.json").exists()

    again = subprocess.run(command(data, out), capture_output=True, text=True)
    assert again.returncode == 0, again.stdout + again.stderr
    assert f"resuming at step {killed_at}/1000" in again.stdout
    record = json.loads((out / "train.json").read_text())
    assert record["steps"] == 1000 and record["resumed_from_step"] == killed_at
    assert record["train_cpu_s"] > 0 and record["export_check"]["max_abs_diff"] < 1e-4
    assert json.loads((out / "progress.json").read_text())["step"] == 1000
    assert not (out / "resume.json").exists() and not list(out.glob("resume-*.d3"))
