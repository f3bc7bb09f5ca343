"""scripts/sgemm_preload.sh's library: preloaded into a Python process, torch's fp32 products go through lmap's
sgemm_ (sgemm/src/lib.rs) and give torch's answers, and a process without torch is not disturbed."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROBE = r"""
import ctypes, sys
import numpy as np
import torch
torch.set_num_threads(1)
lib = ctypes.CDLL(sys.argv[1])
lib.lmap_sgemm_calls.restype = ctypes.c_uint64
before = lib.lmap_sgemm_calls()
rng = np.random.default_rng(0)
x, w = rng.standard_normal((300, 128), dtype=np.float32), rng.standard_normal((96, 128), dtype=np.float32)
xt, wt = torch.from_numpy(x).requires_grad_(), torch.from_numpy(w).requires_grad_()
y = torch.nn.functional.linear(xt, wt)
y.sum().backward()
after = lib.lmap_sgemm_calls()
want = x.astype(np.float64) @ w.astype(np.float64).T
err = float(np.abs(y.detach().numpy() - want).max() / np.abs(want).max())
gerr = float(np.abs(wt.grad.numpy() - np.ones((300, 96)).T @ x).max() / np.abs(x).sum(0).max())
print(after - before, err, gerr)
"""


def library() -> Path:
    path = ROOT / "target" / "debug" / "liblmap_sgemm.so"
    subprocess.run(["cargo", "build", "-q", "-p", "lmap-sgemm"], cwd=ROOT, check=True, timeout=1800)
    return path


def test_torchs_products_go_through_the_preloaded_sgemm_and_stay_right() -> None:
    lib = library()
    for kernel in ("gemm", "mkl"):
        env = {**os.environ, "LD_PRELOAD": str(lib), "LMAP_SGEMM": kernel, "OMP_NUM_THREADS": "1"}
        out = subprocess.run([sys.executable, "-c", PROBE, str(lib)], env=env, capture_output=True, text=True,
                             timeout=300)
        assert out.returncode == 0, out.stderr
        calls, err, gerr = out.stdout.split()
        # The forward product and the two gradients' (at least), every one through lmap's sgemm_.
        assert int(calls) >= 2, out.stdout
        assert float(err) < 1e-5 and float(gerr) < 1e-5, (kernel, out.stdout)


def test_a_process_without_torch_runs_unchanged_with_the_library_preloaded() -> None:
    lib = library()
    out = subprocess.run(["bash", "-c", "echo ok"], env={**os.environ, "LD_PRELOAD": str(lib)},
                         capture_output=True, text=True, timeout=60)
    assert (out.returncode, out.stdout, out.stderr) == (0, "ok\n", "")
