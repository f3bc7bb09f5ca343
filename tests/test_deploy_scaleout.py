"""Scale-out on one machine: two lmap-server replicas, episodes routed by consistent hash.

Two real servers (same tiny point-mass checkpoint) on two loopback ports. The evaluation farm runs the
same 16 episodes twice: through the CLI on both replicas (``python -m lmap_client.evaluate --server A,B
--workers 2``), and through ``lmap_client.farm.evaluate`` on replica A alone. Checks:

- every episode is served by one replica: its row names the replica, which is the one the hash ring
  assigns to its episode id; both replicas got episodes;
- the servers' own counters agree, per replica: episodes started and ended, Act calls and decisions
  equal what the farm's rows attributed to it; no sessions are left open;
- the two-replica table has the single-server table's shape: same columns, same episodes, seeds, lengths
  and decision counts.

The environment is the 4-d point mass of test_deploy_support (obs 4, act 2, 5 steps), registered with
gymnasium as ``test_deploy_support:LmapTestPointMass-v0`` so that the farm's spawned workers import it by name.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lmap_client.farm import CSV_COLUMNS, FarmConfig, evaluate
from lmap_client.routing import HashRing
from test_deploy_support import POINTMASS_ENV_ID, ROOT, Server, make_checkpoint, metric_sum

ENV_ID = POINTMASS_ENV_ID
EPISODES = 16


@pytest.fixture(scope="module")
def replicas(tmp_path_factory):
    d = tmp_path_factory.mktemp("scaleout")
    ck = make_checkpoint(d)
    servers = [Server(ck, d / f"server{i}.log", "--planner", "iterations=10") for i in range(2)]
    try:
        for s in servers:
            s.wait_serving()
        yield servers
    finally:
        for s in servers:
            s.stop()


def _counters(server: Server) -> dict[str, float]:
    page = server.metrics()
    return {"started": metric_sum(page, "lmap_sessions_started_total"),
            "ended": metric_sum(page, "lmap_sessions_closed_total", reason="ended"),
            "acts": metric_sum(page, "lmap_requests_total", rpc="Act", code="OK"),
            "decisions": metric_sum(page, "lmap_decisions_total"),
            "active": metric_sum(page, "lmap_sessions_active")}


def _read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames), list(reader)


def test_two_replicas_serve_whole_episodes_by_consistent_hash(replicas, tmp_path):
    a, b = replicas
    before = {s.address: _counters(s) for s in replicas}
    out = tmp_path / "two"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), str(ROOT / "client-py"),
                                                       os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "lmap_client.evaluate", "--env", ENV_ID, "--policy", "lmap",
           "--server", f"{a.address},{b.address}", "--episodes", str(EPISODES), "--workers", "2", "--seed", "3",
           "--budget-ms", "2000", "--max-iterations", "10", "--out", str(out), "--no-progress"]
    run = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert run.returncode == 0, run.stdout + run.stderr
    columns, rows = _read_csv(out / "episodes.csv")
    assert columns == CSV_COLUMNS
    assert len(rows) == EPISODES and all(r["error"] == "" for r in rows), [r["error"] for r in rows]

    # Each episode on one replica: the one the ring assigns to its id.
    ring = HashRing([a.address, b.address])
    for r in rows:
        assert r["replica"] == ring.node_for(r["episode_id"]), r
    per_replica = {s.address: [r for r in rows if r["replica"] == s.address] for s in replicas}
    assert all(per_replica.values()), {k: len(v) for k, v in per_replica.items()}

    # The servers saw exactly that: no Act of an episode reached the other replica.
    for s in replicas:
        after, was, mine = _counters(s), before[s.address], per_replica[s.address]
        delta = {k: after[k] - was[k] for k in ("started", "ended", "acts", "decisions")}
        decisions = sum(int(r["decisions"]) for r in mine)
        assert delta == {"started": len(mine), "ended": len(mine), "acts": decisions, "decisions": decisions}, \
            (s.address, delta, len(mine), decisions)
        assert after["active"] == 0

    # The same episodes on one replica: the table has the same shape.
    single = evaluate(FarmConfig(env_id=ENV_ID, policy="lmap", episodes=EPISODES, workers=1, seed=3,
                                 servers=[a.address], budget_ms=2000, max_iterations=10), progress=False)
    assert all(not r["error"] for r in single.rows), [r["error"] for r in single.rows]
    assert {r["replica"] for r in single.rows} == {a.address}
    assert [list(r)[: len(CSV_COLUMNS)] for r in single.rows] == [CSV_COLUMNS] * EPISODES
    key = ("episode", "env_seed", "planner_seed", "policy", "length", "decisions", "terminated", "truncated")
    assert [tuple(str(r[k]) for k in key) for r in single.rows] == [tuple(r[k] for k in key) for r in rows]
    assert single.summary["episodes_per_replica"] == {a.address: EPISODES}
