"""End-to-end test of the real ``lmap-server`` binary.

Builds the binaries if they are missing (``cargo build -p lmap-server --bin lmap-server`` and
``cargo build -p lmap-models --bin lmap-train``; set ``LMAP_SERVER_BIN`` / ``LMAP_TRAIN_BIN`` to use others),
makes a small checkpoint with ``lmap-train`` (synthetic point mass: obs_dim 4, act_dim 2), starts the server on free
loopback ports with JSON logs, waits for ``grpc.health.v1`` SERVING, drives episodes from Python with
``lmap_client.client.PlannerClient`` (unary and ActStream), checks errors name their field, scrapes ``/metrics``,
sends SIGTERM and expects exit code 0 and a JSON log that tells the story.

Run: ``.venv/bin/python -m pytest tests -q``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import time
import urllib.request
from pathlib import Path

import grpc
import numpy as np
import pytest

from lmap_client.client import PlannerClient
from lmap_client.errors import EpisodeNotFound, InvalidArgument

ROOT = Path(__file__).resolve().parents[1]


def _binary(env_var: str, name: str, package: str) -> Path:
    if os.environ.get(env_var):
        return Path(os.environ[env_var])
    path = ROOT / "target" / "debug" / name
    if not path.exists():
        subprocess.run(["cargo", "build", "-p", package, "--bin", name], cwd=ROOT, check=True, timeout=3600)
    return path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _health(address: str, service: str = "lmap.v1.Planner") -> int:
    """grpc.health.v1.Health/Check with hand-encoded messages (no grpcio-health-checking needed)."""
    svc = service.encode()
    req = b"\x0a" + bytes([len(svc)]) + svc
    with grpc.insecure_channel(address) as ch:
        raw = ch.unary_unary("/grpc.health.v1.Health/Check", request_serializer=lambda b: b,
                             response_deserializer=lambda b: b)(req, timeout=2)
    return raw[1] if len(raw) >= 2 and raw[0] == 0x08 else 0  # ServingStatus: 1 SERVING, 2 NOT_SERVING


def _metric(text: str, name: str, **labels: str) -> float:
    total = 0.0
    for line in text.splitlines():
        if line.startswith("#") or not re.match(rf"{re.escape(name)}[{{ ]", line):
            continue
        if all(f'{k}="{v}"' in line for k, v in labels.items()):
            total += float(line.rsplit(" ", 1)[1])
    return total


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    train = _binary("LMAP_TRAIN_BIN", "lmap-train", "lmap-models")
    d = tmp_path_factory.mktemp("ckpt")
    data, ck = d / "data.hdf5", d / "pointmass"
    def run(*args: str) -> None:
        subprocess.run([str(train), *args], cwd=ROOT, check=True, timeout=600, stdout=subprocess.DEVNULL)

    run("synth", "--out", str(data), "--steps", "3000")
    run("vqvae", "--data", str(data), "--env", "synthetic/pointmass", "--out", str(ck),
        "--steps", "30", "--batch-size", "64", "--quiet")
    run("prior", "--ckpt", str(ck), "--data", str(data), "--steps", "30", "--batch-size", "64", "--quiet")
    return ck


@pytest.fixture()
def server(checkpoint, tmp_path):
    binary = _binary("LMAP_SERVER_BIN", "lmap-server", "lmap-server")
    port, mport = _free_port(), _free_port()
    log = tmp_path / "server.log"
    env = dict(os.environ, RUST_BACKTRACE="0")
    with open(log, "wb") as logf:
        proc = subprocess.Popen([str(binary), "--checkpoint", str(checkpoint), "--listen", f"127.0.0.1:{port}",
                                 "--metrics-listen", f"127.0.0.1:{mport}", "--log-format", "json",
                                 "--planner", "iterations=30", "--session-ttl-s", "60"],
                                cwd=ROOT, stdout=logf, stderr=subprocess.STDOUT, env=env)
    address = f"127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        assert proc.poll() is None, log.read_text()
        try:
            if _health(address) == 1:
                break
        except grpc.RpcError:
            pass
        assert time.monotonic() < deadline, "server did not become SERVING:\n" + log.read_text()
        time.sleep(0.1)
    yield {"proc": proc, "address": address, "metrics": f"http://127.0.0.1:{mport}/metrics", "log": log}
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def test_real_server_plans_reports_metrics_and_drains_on_sigterm(server):
    acts = 0
    with PlannerClient(server["address"]) as client:
        info = client.get_model_info()
        assert (info.obs_dim, info.act_dim, info.env_id) == (4, 2, "synthetic/pointmass")
        assert info.model_digest.startswith("sha256:")
        assert info.planner_defaults.iterations == 30
        rng = np.random.default_rng(0)
        for seed in range(3):
            with client.episode(seed=seed, budget_ms=500) as ep:
                obs = rng.normal(size=4).astype(np.float32)
                for _ in range(5):
                    action = ep.act(obs)
                    acts += 1
                    assert action.shape == (2,) and np.all(np.isfinite(action))
                    assert ep.last.macro.shape == (info.macro_len, 2)
                    assert ep.last.stats.iterations >= 1
                    obs = (obs + 0.1 * rng.normal(size=4)).astype(np.float32)
                assert ep.decisions == 5
        # Errors name their field.
        with client.episode(seed=9) as ep:
            with pytest.raises(InvalidArgument) as e:
                ep.act(np.array([0.0, np.nan, 0.0, 0.0], dtype=np.float32))
            assert e.value.field == "observation"
            acts += 1
            with pytest.raises(InvalidArgument) as e:
                ep.act(np.zeros(5, dtype=np.float32))
            assert e.value.field == "observation"
            acts += 1
        with pytest.raises(EpisodeNotFound) as e:
            client.act("no-such-episode", np.zeros(4, dtype=np.float32))
        assert (e.value.field, e.value.reason) == ("episode_id", "unknown")
        acts += 1
        # The same calls over one ActStream.
        with client.stream() as stream, stream.episode(seed=4, budget_ms=300) as ep:
            for _ in range(3):
                assert ep.act(np.zeros(4, dtype=np.float32)).shape == (2,)

    text = urllib.request.urlopen(server["metrics"], timeout=5).read().decode()
    assert _metric(text, "lmap_requests_total", rpc="Act", code="OK") == 15
    assert _metric(text, "lmap_requests_total", rpc="Act") == acts
    assert _metric(text, "lmap_requests_total", rpc="StartEpisode", code="OK") == 4
    assert _metric(text, "lmap_requests_total", rpc="ActStream", code="OK") == 1
    assert _metric(text, "lmap_stream_messages_total", kind="act", code="OK") == 3
    assert _metric(text, "lmap_act_duration_seconds_count") == acts + 3
    assert _metric(text, "lmap_decision_iterations_count") == 18
    assert _metric(text, "lmap_model_forward_seconds_count", model="prior") > 0
    assert _metric(text, "lmap_sessions_active") == 0
    assert 'lmap_build_info{version="' in text

    proc = server["proc"]
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0
    lines = [json.loads(line) for line in server["log"].read_text().splitlines() if line.strip()]
    messages = [line.get("fields", {}).get("message", "") for line in lines]
    assert "checkpoint loaded" in messages
    assert "planner ready: health SERVING" in messages
    assert "signal received" in messages
    assert any(m.startswith("shutting down") for m in messages)
    assert messages[-1] == "exit 0"
    # The effective configuration is logged, and no secret could be in it.
    assert any(m == "effective configuration" for m in messages)
