"""A model repository served by the real ``lmap-server`` binary: several models, a farm over them, hot reload.

Two point-mass checkpoints trained with different seeds (test_deploy_support.make_checkpoint) are laid out as a
repository (``--model-repository``, rescanned every 0.2 s):

- two models in one server: GetModelInfo lists both, episodes name theirs, the farm plays the same episodes
  with each and writes one table;
- a reload under load: while episodes act without pause, a new version folder is renamed into place; no Act
  fails, the episodes opened before it keep their version to their end, new ones get the new version, and the
  metrics and log say so; then a broken version is refused (log line, metric) and the good one keeps serving.
"""

from __future__ import annotations

import csv
import json
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from lmap_client.client import PlannerClient
from lmap_client.errors import InvalidArgument, ModelNotFound
from lmap_client.farm import FarmConfig, evaluate_models, format_comparison, write_comparison
from test_deploy_support import POINTMASS_ENV_ID, Server, make_checkpoint, metric_sum

POLL = ["--repository-poll-s", "0.2", "--planner", "iterations=8"]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """Two point-mass checkpoints with different weights."""
    return [make_checkpoint(tmp_path_factory.mktemp(f"ck{seed}"), seed=seed) for seed in (0, 1)]


def _install(src: Path, model_dir: Path, version: str) -> Path:
    """Writes a version the way the server expects it: complete under a hidden name, then renamed."""
    model_dir.mkdir(parents=True, exist_ok=True)
    tmp = model_dir / f".{version}.tmp"
    shutil.copytree(src, tmp)
    return tmp.rename(model_dir / version)


def _log_events(log: Path) -> list[dict]:
    return [json.loads(line) for line in log.read_text().splitlines() if line.startswith("{")]


def _logged(log: Path, message: str, **fields: str) -> list[dict]:
    return [e for e in _log_events(log) if e.get("fields", {}).get("message") == message
            and all(str(e["fields"].get(k)) == v for k, v in fields.items())]


def _wait(what: str, cond, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"never happened: {what}"
        time.sleep(0.05)


def test_two_models_in_one_server_and_a_farm_over_both_writes_one_table(checkpoints, tmp_path):
    repo = tmp_path / "repo"
    shutil.copytree(checkpoints[0], repo / "alpha")  # a checkpoint folder: version 1
    _install(checkpoints[1], repo / "beta", "3")  # version folders: the highest is served
    srv = Server(None, tmp_path / "server.log", *POLL, repository=repo)
    try:
        srv.wait_serving()
        with PlannerClient(srv.address) as client:
            listed = client.get_model_info()
            assert [(m.model_name, m.model_version) for m in listed.models] == [("alpha", "1"), ("beta", "3")]
            digests = {m.model_digest for m in listed.models}
            assert len(digests) == 2, "the two seeds give two models"
            with pytest.raises(InvalidArgument) as e:
                client.start_episode()
            assert e.value.field == "model"
            with pytest.raises(ModelNotFound) as e:
                client.start_episode(model="gamma")
            assert e.value.field == "model"
        cfg = FarmConfig(env_id=POINTMASS_ENV_ID, policy="lmap", episodes=3, seed=11, servers=[srv.address],
                         budget_ms=5000, max_iterations=6, overrides={"depth": 2})
        results = evaluate_models(cfg, ["alpha", "beta"], progress=False)
        for model, r in zip(["alpha", "beta"], results, strict=True):
            assert r.summary["episodes"] == 3 and r.summary["failed"] == 0, r.summary
            assert {row["model"] for row in r.rows} == {model}
        # The same episodes for both: the same env and planner seeds.
        assert [(x["env_seed"], x["planner_seed"]) for x in results[0].rows] == \
            [(x["env_seed"], x["planner_seed"]) for x in results[1].rows]
        table = format_comparison(results)
        assert "| alpha | 1 | 3 | 0 |" in table and "| beta | 3 | 3 | 0 |" in table, table
        write_comparison(results, tmp_path / "out")
        with open(tmp_path / "out" / "models.csv") as f:
            rows = list(csv.DictReader(f))
        assert [(r["model"], r["model_version"], r["episodes"]) for r in rows] == [("alpha", "1", "3"),
                                                                                  ("beta", "3", "3")]
        assert {r["model_digest"] for r in rows} == digests
        assert (tmp_path / "out" / "alpha" / "episodes.csv").is_file()
        page = srv.metrics()
        for model in ("alpha", "beta"):
            assert metric_sum(page, "lmap_decisions_total", model=model) > 0
    finally:
        srv.stop()


def test_a_reload_under_load_fails_no_act_and_a_broken_version_is_refused(checkpoints, tmp_path):
    repo = tmp_path / "repo"
    _install(checkpoints[0], repo / "m", "1")
    log = tmp_path / "server.log"
    srv = Server(None, log, *POLL, repository=repo)
    failures: list[str] = []
    acts_after: dict[str, int] = {}
    stop = threading.Event()
    switched = threading.Event()
    started: list[tuple[str, str]] = []  # (episode id, version) of every episode the load opened
    try:
        srv.wait_serving()
        with PlannerClient(srv.address, model="m") as client:
            old = [client.episode(seed=i, budget_ms=2000, max_iterations=4) for i in range(3)]
            assert {ep.model_version for ep in old} == {"1"}

            def keep_acting(ep) -> None:
                rng = np.random.default_rng(ep.seed)
                while not stop.is_set():
                    try:
                        ep.act(rng.normal(size=4).astype(np.float32))
                        if switched.is_set():
                            acts_after[ep.id] = acts_after.get(ep.id, 0) + 1
                    except Exception as e:  # noqa: BLE001  (every failure is the finding)
                        failures.append(f"{ep.id}: {type(e).__name__}: {e}")
                        return

            def keep_starting() -> None:
                k = 0
                while not stop.is_set():
                    try:
                        with client.episode(seed=100 + k, budget_ms=2000, max_iterations=4) as ep:
                            started.append((ep.id, ep.model_version))
                            ep.act(np.zeros(4, dtype=np.float32))
                    except Exception as e:  # noqa: BLE001
                        failures.append(f"new episode {k}: {type(e).__name__}: {e}")
                        return
                    k += 1

            threads = [threading.Thread(target=keep_acting, args=(ep,)) for ep in old]
            threads.append(threading.Thread(target=keep_starting))
            for t in threads:
                t.start()
            time.sleep(0.5)
            _install(checkpoints[1], repo / "m", "2")
            _wait("version 2 served", lambda: client.get_model_info().model_version == "2")
            switched.set()
            _wait("new episodes on version 2", lambda: any(v == "2" for _, v in started))
            _wait("the old episodes act after the reload", lambda: all(acts_after.get(ep.id, 0) >= 3 for ep in old))

            # A broken version: its weights do not match its manifest.
            broken = tmp_path / "broken"
            shutil.copytree(checkpoints[1], broken)
            for w in broken.glob("*.safetensors"):
                w.write_bytes(w.read_bytes()[: len(w.read_bytes()) // 2])
            _install(broken, repo / "m", "3")
            _wait("version 3 refused", lambda: metric_sum(srv.metrics(), "lmap_model_loads_total", model="m",
                                                          outcome="refused") >= 1)
            time.sleep(0.5)  # the load goes on against version 2
            stop.set()
            for t in threads:
                t.join(timeout=30)
            assert not failures, failures
            assert client.get_model_info().model_version == "2"
            with client.episode(seed=7, budget_ms=2000, max_iterations=4) as ep:
                assert ep.model_version == "2"
                ep.act(np.zeros(4, dtype=np.float32))
            assert {ep.model_version for ep in old} == {"1"}
            page = srv.metrics()
            assert metric_sum(page, "lmap_model_info", model="m", version="2") == 1
            assert metric_sum(page, "lmap_model_info", model="m", version="1") == 0
            assert metric_sum(page, "lmap_model_loads_total", model="m", outcome="loaded") == 1
            assert _logged(log, "model reloaded: new episodes get the new version; open ones finish on theirs",
                           model="m", to="2")
            refused = _logged(log, "model version refused; the served version goes on serving", version="3")
            assert len(refused) == 1, "refused once, not retried every scan"
            assert not _logged(log, "model version unloaded", version="1"), "open episodes still hold version 1"
            for ep in old:
                ep.close()
            _wait("version 1 unloaded when its last episode ended",
                  lambda: _logged(log, "model version unloaded", version="1"))
    finally:
        stop.set()
        srv.stop()
    assert len(started) >= 2
