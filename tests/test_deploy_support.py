"""Shared helpers of the end-to-end tests (tests/test_*.py), plus tests of docker/healthcheck.py.

The helpers start the real binaries: ``lmap-train`` makes a tiny synthetic point-mass checkpoint (obs 4,
act 2) and ``lmap-server`` serves it on free loopback ports. Binaries: ``LMAP_SERVER_BIN`` /
``LMAP_TRAIN_BIN``, else ``target/debug`` (built when missing). ``PointMassEnv`` is a gymnasium environment
of the checkpoint's sizes (registered as ``POINTMASS_ENV_ID``, importable by the farm's spawned workers), so
that the evaluation farm can drive episodes against that server. Every process started here is stopped by the
fixture that started it.
"""

from __future__ import annotations

import atexit
import importlib.util
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import grpc
import gymnasium as gym
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
sys.path.insert(0, str(ROOT / "client-py"))


POINTMASS_ENV_ID = "test_deploy_support:LmapTestPointMass-v0"
POINTMASS_HORIZON = 5


class PointMassEnv(gym.Env):
    """x, y, vx, vy; the action is an acceleration in [-1, 1]^2; reward -|position|; POINTMASS_HORIZON steps."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-10.0, 10.0, shape=(4,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.state = np.zeros(4)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-1.0, 1.0, size=4)
        self.t = 0
        return self.state.astype(np.float32), {}

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.state[2:] = 0.9 * self.state[2:] + 0.1 * a
        self.state[:2] += 0.1 * self.state[2:]
        self.t += 1
        return (self.state.astype(np.float32), -float(np.linalg.norm(self.state[:2])), False,
                self.t >= POINTMASS_HORIZON, {})


if "LmapTestPointMass-v0" not in gym.registry:
    gym.register("LmapTestPointMass-v0", entry_point=f"{__name__}:PointMassEnv")


def load_healthcheck():
    spec = importlib.util.spec_from_file_location("lmap_healthcheck", DOCKER / "healthcheck.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def binary(env_var: str, name: str, package: str) -> Path:
    if os.environ.get(env_var):
        return Path(os.environ[env_var])
    path = ROOT / "target" / "debug" / name
    if not path.exists():
        subprocess.run(["cargo", "build", "-p", package, "--bin", name], cwd=ROOT, check=True, timeout=3600)
    return path


def require_tool(name: str) -> str:
    """The path of a tool that scripts/setup.sh installs; a clear failure (not a skip) when absent."""
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} is not installed: run `bash scripts/setup.sh` (its deploy-tests block installs "
                    f"Debian's prometheus package, which has {name})", pytrace=False)
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# Checkpoints trained in this test session, by seed: training is deterministic, so a later module gets a copy.
_TRAINED: dict[int, Path] = {}


def make_checkpoint(directory: Path, seed: int = 0) -> Path:
    """A small point-mass checkpoint in directory/pointmass (another seed: other weights, another digest); each
    caller gets its own copy of the one trained per seed and session."""
    ck = directory / "pointmass"
    if seed not in _TRAINED or not (_TRAINED[seed] / "manifest.json").is_file():
        # Trained where no caller edits it (the first caller's copy may be changed by its test).
        home = Path(tempfile.mkdtemp(prefix=f"lmap-pointmass-s{seed}-"))
        atexit.register(shutil.rmtree, home, True)
        trained = home / "pointmass"
        train = binary("LMAP_TRAIN_BIN", "lmap-train", "lmap-models")
        data = directory / "data.hdf5"
        seeded = ["--seed", str(seed)] if seed else []
        for args in (["synth", "--out", str(data), "--steps", "3000"],
                     ["vqvae", "--data", str(data), "--env", "synthetic/pointmass", "--out", str(trained),
                      "--steps", "30", "--batch-size", "64", "--quiet", *seeded],
                     ["prior", "--ckpt", str(trained), "--data", str(data), "--steps", "30", "--batch-size", "64",
                      "--quiet", *seeded]):
            subprocess.run([str(train), *args], cwd=ROOT, check=True, timeout=600, stdout=subprocess.DEVNULL)
        _TRAINED[seed] = trained
    shutil.copytree(_TRAINED[seed], ck)
    return ck


class Server:
    """One lmap-server process on free loopback ports (gRPC + /metrics)."""

    def __init__(self, checkpoint: Path | None, log: Path, *extra: str, repository: Path | None = None):
        self.port, self.metrics_port = free_port(), free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.metrics_url = f"http://127.0.0.1:{self.metrics_port}/metrics"
        self.log = log
        source = ["--model-repository", str(repository)] if repository else ["--checkpoint", str(checkpoint)]
        args = [str(binary("LMAP_SERVER_BIN", "lmap-server", "lmap-server")), *source,
                "--listen", self.address, "--metrics-listen", f"127.0.0.1:{self.metrics_port}",
                "--log-format", "json", "--session-ttl-s", "120", *extra]
        with open(log, "wb") as f:
            self.proc = subprocess.Popen(args, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT,
                                         env=dict(os.environ, RUST_BACKTRACE="0"))

    def wait_serving(self, timeout: float = 60.0) -> None:
        hc = load_healthcheck()
        deadline = time.monotonic() + timeout
        while True:
            assert self.proc.poll() is None, "lmap-server exited:\n" + self.log.read_text()
            try:
                if hc.check(self.address) == 1:
                    return
            except grpc.RpcError:
                pass
            assert time.monotonic() < deadline, "lmap-server did not become SERVING:\n" + self.log.read_text()
            time.sleep(0.1)

    def metrics(self) -> str:
        return urllib.request.urlopen(self.metrics_url, timeout=5).read().decode()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def metric_sum(text: str, name: str, **labels: str) -> float:
    """Sum of the samples of ``name`` (exact name) whose labels include ``labels``."""
    total = 0.0
    for line in text.splitlines():
        if line.startswith("#") or not re.match(rf"{re.escape(name)}[{{ ]", line):
            continue
        if all(f'{k}="{v}"' in line for k, v in labels.items()):
            total += float(line.rsplit(" ", 1)[1])
    return total


def exposed_families(text: str) -> set[str]:
    """Metric family names on a /metrics page (histogram series folded into their family)."""
    names = set()
    for line in text.splitlines():
        if line.startswith("#") or not line.strip():
            continue
        name = re.match(r"[a-zA-Z_:][a-zA-Z0-9_:]*", line).group(0)
        names.add(name)
        for suffix in ("_bucket", "_sum", "_count"):
            if name.endswith(suffix):
                names.add(name[: -len(suffix)])
    return names


# ------------------------------------------------------------------------------ docker/healthcheck.py


def test_healthcheck_local_address_reads_lmap_listen():
    hc = load_healthcheck()
    assert hc.local_address("") == "127.0.0.1:50051"
    assert hc.local_address("0.0.0.0:50051") == "127.0.0.1:50051"
    assert hc.local_address("[::]:7000") == "127.0.0.1:7000"
    assert hc.local_address("10.1.2.3:9") == "10.1.2.3:9"
    assert hc._encode_request("lmap.v1.Planner") == b"\x0a\x0flmap.v1.Planner"
    assert hc._decode_status(b"\x08\x01") == 1 and hc._decode_status(b"") == 0


def test_healthcheck_fails_cleanly_when_nothing_listens():
    port = free_port()  # nothing listens there
    out = subprocess.run([sys.executable, str(DOCKER / "healthcheck.py"), "--timeout", "0.5", f"127.0.0.1:{port}"],
                         capture_output=True, text=True, timeout=30, check=False)
    assert out.returncode == 1, out
    assert f"127.0.0.1:{port}" in out.stderr
