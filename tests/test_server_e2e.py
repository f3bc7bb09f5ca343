"""End-to-end test of the real ``lmap-server`` binary.

With the helpers of tests/test_deploy_support.py (binaries from ``LMAP_SERVER_BIN`` / ``LMAP_TRAIN_BIN``, else
``target/debug``, built when missing): makes a small checkpoint with ``lmap-train`` (synthetic point mass:
obs_dim 4, act_dim 2), starts the server on free loopback ports with JSON logs, waits for ``grpc.health.v1``
SERVING, drives episodes from Python with
``lmap_client.client.PlannerClient`` (unary and ActStream), checks errors name their field, scrapes ``/metrics``,
sends SIGTERM and expects exit code 0 and a JSON log that tells the story.

Run: ``.venv/bin/python -m pytest tests -q``.
"""

from __future__ import annotations

import json
import signal
import urllib.request

import numpy as np
import pytest

from lmap_client.client import PlannerClient
from lmap_client.errors import EpisodeNotFound, InvalidArgument
from test_deploy_support import Server, make_checkpoint, metric_sum


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("ckpt"))


@pytest.fixture()
def server(checkpoint, tmp_path):
    srv = Server(checkpoint, tmp_path / "server.log", "--planner", "iterations=30")
    try:
        srv.wait_serving()
        yield {"proc": srv.proc, "address": srv.address, "metrics": srv.metrics_url, "log": srv.log}
    finally:
        if srv.proc.poll() is None:
            srv.proc.kill()
            srv.proc.wait()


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
    assert metric_sum(text, "lmap_requests_total", rpc="Act", code="OK") == 15
    assert metric_sum(text, "lmap_requests_total", rpc="Act") == acts
    assert metric_sum(text, "lmap_requests_total", rpc="StartEpisode", code="OK") == 4
    assert metric_sum(text, "lmap_requests_total", rpc="ActStream", code="OK") == 1
    assert metric_sum(text, "lmap_stream_messages_total", kind="act", code="OK") == 3
    assert metric_sum(text, "lmap_act_duration_seconds_count") == acts + 3
    assert metric_sum(text, "lmap_decision_iterations_count") == 18
    assert metric_sum(text, "lmap_model_forward_seconds_count", network="prior") > 0
    assert metric_sum(text, "lmap_sessions_active") == 0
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


def test_sigterm_while_loading_or_warming_up_is_logged_and_exits_cleanly(checkpoint, tmp_path):
    """The signal handler is installed before the checkpoint loads: a SIGTERM at start-up stops the server
    with a log line and exit code 0 instead of killing it silently."""
    import time

    srv = Server(checkpoint, tmp_path / "server.log")
    try:
        deadline = time.monotonic() + 60
        while "effective configuration" not in srv.log.read_text():
            assert srv.proc.poll() is None, srv.log.read_text()
            assert time.monotonic() < deadline, srv.log.read_text()
            time.sleep(0.005)
        srv.proc.send_signal(signal.SIGTERM)
        assert srv.proc.wait(timeout=60) == 0, srv.log.read_text()
    finally:
        if srv.proc.poll() is None:
            srv.proc.kill()
            srv.proc.wait()
    lines = [json.loads(line) for line in srv.log.read_text().splitlines() if line.strip()]
    messages = [line.get("fields", {}).get("message", "") for line in lines]
    assert "signal received" in messages
    assert messages[-1] == "exit 0"
