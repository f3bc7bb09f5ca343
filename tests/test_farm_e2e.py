"""The evaluation farm's lmap policy against two real ``lmap-server`` replicas.

The farm plays episodes of the point-mass environment of test_deploy_support (obs 4, act 2, 5 steps) with
``execute_actions`` = 2: each Act's first two actions are executed. Over two worker processes: every episode
is routed by the hash ring and finishes, its planner seed is the farm's rule, and the servers' counters agree
with the rows (episodes started, Acts, no session left open). On one in-process worker, where no two searches
compete for the CPU and so none is cut short: each decision stops at the iterations asked for, each return is
what the served macros give when replayed here Act by Act with the same planner seeds, and the stream path
gives the same episodes over one ActStream per replica it used. Budgets are generous and iterations capped,
so a search that is not cut is reproducible from its seed.
"""

from __future__ import annotations

import csv

import gymnasium as gym
import pytest

from lmap_client.client import PlannerClient
from lmap_client.farm import FarmConfig, evaluate, planner_seed, write_outputs
from lmap_client.routing import HashRing
from test_deploy_support import POINTMASS_ENV_ID, Server, make_checkpoint, metric_sum

BUDGET_MS = 5000
ITERATIONS = 12
EXECUTE = 2
EPISODES = 6


@pytest.fixture(scope="module")
def replicas(tmp_path_factory):
    d = tmp_path_factory.mktemp("farm")
    ck = make_checkpoint(d)
    # One precision on both: a replay may land on the other replica, and bf16 and f32 episodes differ.
    servers = [Server(ck, d / f"server{i}.log", "--precision", "f32") for i in range(2)]
    try:
        for s in servers:
            s.wait_serving()
        yield servers
    finally:
        for s in servers:
            s.stop()


def _config(addrs: list[str], workers: int, stream: bool = False) -> FarmConfig:
    return FarmConfig(env_id=POINTMASS_ENV_ID, policy="lmap", episodes=EPISODES, workers=workers, seed=7,
                      servers=addrs, budget_ms=BUDGET_MS, execute_actions=EXECUTE, max_iterations=ITERATIONS,
                      overrides={"depth": 2}, stream=stream)


def _counters(servers: list[Server]) -> dict[str, float]:
    pages = [s.metrics() for s in servers]
    return {"starts": sum(metric_sum(p, "lmap_requests_total", rpc="StartEpisode") for p in pages),
            "acts": sum(metric_sum(p, "lmap_requests_total", rpc="Act") for p in pages),
            "streams": sum(metric_sum(p, "lmap_requests_total", rpc="ActStream") for p in pages),
            "active": sum(metric_sum(p, "lmap_sessions_active") for p in pages)}


def _replay(client: PlannerClient, env_seed: int) -> tuple[float, int]:
    """Return and length of one episode played here: the farm's seeds, the first EXECUTE actions of each macro."""
    env = gym.make(POINTMASS_ENV_ID)
    obs, _ = env.reset(seed=env_seed)
    total, n, done = 0.0, 0, False
    with client.episode(seed=planner_seed(env_seed), budget_ms=BUDGET_MS, max_iterations=ITERATIONS,
                        execute_actions=EXECUTE, depth=2) as ep:
        while not done:
            ep.act(obs)
            for a in ep.last.macro[:EXECUTE]:
                obs, r, term, trunc, _ = env.step(a)
                total += float(r)
                n += 1
                done = term or trunc
                if done:
                    break
    return total, n


def test_lmap_policy_over_two_workers_and_two_replicas(replicas, tmp_path):
    addrs = [s.address for s in replicas]
    before = _counters(replicas)
    res = evaluate(_config(addrs, workers=2), progress=False)
    after = _counters(replicas)
    ring = HashRing(addrs)
    assert [r["episode"] for r in res.rows] == list(range(EPISODES))
    for r in res.rows:
        assert not r["error"], r["error"]
        assert r["replica"] in addrs and r["replica"] == ring.node_for(r["episode_id"])
        assert r["planner_seed"] == planner_seed(r["env_seed"])
        assert r["decisions"] == -(-r["length"] // EXECUTE)  # two actions per Act
        assert 1 <= r["iterations_mean"] <= ITERATIONS
    # the servers saw exactly that, and every episode was ended
    assert after["starts"] - before["starts"] == EPISODES
    assert after["acts"] - before["acts"] == sum(r["decisions"] for r in res.rows)
    assert after["active"] == 0
    summ = res.summary
    assert summ["episodes"] == EPISODES and summ["failed"] == 0
    assert sum(summ["episodes_per_replica"].values()) == EPISODES
    assert set(res.model_info) == set(addrs) and res.model_info[addrs[0]]["obs_dim"] == 4
    write_outputs(res, tmp_path)
    with open(tmp_path / "episodes.csv") as f:
        assert {row["replica"] for row in csv.DictReader(f)} <= set(addrs)


def test_lmap_policy_executes_the_served_macros(replicas):
    addrs = [s.address for s in replicas]
    res = evaluate(_config(addrs, workers=1), progress=False)
    for r in res.rows:
        assert not r["error"], r["error"]
        assert r["iterations_mean"] == ITERATIONS and r["budget_cut_frac"] == 0.0
    assert res.summary["iterations_per_decision"]["mean"] == ITERATIONS
    # the same episodes, replayed here Act by Act
    with PlannerClient(addrs) as client:
        for r in res.rows:
            ret, n = _replay(client, r["env_seed"])
            assert r["return"] == pytest.approx(ret, rel=1e-6) and r["length"] == n

    # the stream path gives the same episodes
    before = _counters(replicas)
    res1 = evaluate(_config(addrs, workers=1, stream=True), progress=False)
    assert [r["return"] for r in res1.rows] == [r["return"] for r in res.rows]
    used = {r["replica"] for r in res1.rows}
    assert _counters(replicas)["streams"] - before["streams"] == len(used)  # one stream per replica in the worker
