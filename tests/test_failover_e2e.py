"""Failover without losing an episode: a 40-episode farm over two real ``lmap-server`` replicas, one of them
killed with SIGKILL in the middle of the run.

Both replicas serve the shipped default model (``models/zoo/hopper-mod``, the one ``make demo`` serves) to
the farm's lmap policy on ``lmap/HopperModNoise-v0``, over two worker processes. Episodes are short and cheap:
18 steps (``max_steps``), three actions executed per Act (6 Acts), depth 1 and 3 iterations per decision
under a generous budget. Replica B is killed (``kill -9``) once it holds an open episode that has made
between one and three of its six Acts, so that episode has to move to replica A and go on there.

Checks: no episode failed, and every one ran its full length; failovers happened and the counts agree
between the CSV's ``failovers`` column, the summary and the clients' own counters (``ClientMetrics``, summed
over the workers); an episode really went on mid-way (replica A answered fewer Acts than the episodes that
ended on it made: their first Acts were answered by B); A started exactly the episodes that ended on it
and none is left open; after the kill new episodes of B's ring ids started on A at once (``rerouted``), so
they did not each pay the stall. The stall per failover (start of the failed call to the answer of the new
replica) is printed and bounded well below gRPC's connect timeout.
"""

from __future__ import annotations

import csv
import json
import threading
import time

import numpy as np
import pytest

from lmap_client.farm import CSV_COLUMNS, FarmConfig, evaluate, write_outputs
from test_deploy_support import ROOT, Server, metric_sum

MODEL = ROOT / "models" / "zoo" / "hopper-mod"
ENV_ID = "lmap/HopperModNoise-v0"
EPISODES = 40
STEPS = 18
EXECUTE = 3
ACTS = STEPS // EXECUTE  # per episode (no Hopper falls within 18 steps)
MAX_STALL_S = 10.0  # a failover must cost about one StartEpisode and one Act, not a connect timeout (20 s)


@pytest.fixture
def replicas(tmp_path):
    servers = [Server(MODEL, tmp_path / f"server{i}.log") for i in range(2)]
    try:
        for s in servers:
            s.wait_serving(120)
        yield servers
    finally:
        for s in servers:
            s.stop()


def _requests(page: str, rpc: str) -> float:
    return metric_sum(page, "lmap_requests_total", rpc=rpc, code="OK")


class Killer(threading.Thread):
    """Polls B's /metrics and kills it (SIGKILL) while one of its open episodes is partway through."""

    def __init__(self, victim: Server):
        super().__init__(daemon=True)
        self.victim = victim
        self.stop_polling = threading.Event()
        self.killed_at: float | None = None
        self.before: dict[str, float] = {}

    def run(self) -> None:
        last: tuple[float, ...] = ()
        while not self.stop_polling.is_set():
            try:
                page = self.victim.metrics()
            except OSError:
                continue
            active = metric_sum(page, "lmap_sessions_active")
            acts, ends = _requests(page, "Act"), _requests(page, "EndEpisode")
            # the Acts of the open episode: every ended one made ACTS
            open_acts = acts - ACTS * ends
            now = (active, acts, ends)
            # the same on two scrapes 10 ms apart: the answers counted have reached the client
            if active == 1 and 1 <= open_acts <= ACTS // 2 and now == last:
                self.victim.proc.kill()
                self.killed_at = time.monotonic()
                self.victim.proc.wait()
                self.before = {"starts": _requests(page, "StartEpisode"), "acts": acts, "open_acts": open_acts}
                return
            last = now
            time.sleep(0.01)


def test_a_replica_killed_mid_run_loses_no_episode(replicas, tmp_path, capsys):
    a, b = replicas
    killer = Killer(b)
    cfg = FarmConfig(env_id=ENV_ID, policy="lmap", episodes=EPISODES, workers=2, seed=11,
                     servers=[a.address, b.address], budget_ms=5000, max_iterations=3, execute_actions=EXECUTE,
                     max_steps=STEPS, overrides={"depth": 1})
    killer.start()
    t0 = time.monotonic()
    try:
        res = evaluate(cfg, progress=False)
    finally:
        killer.stop_polling.set()
        killer.join()
    wall = time.monotonic() - t0
    assert killer.killed_at is not None, "replica B never held a partway episode to kill"
    assert b.proc.returncode == -9

    rows = res.rows
    assert [r["episode"] for r in rows] == list(range(EPISODES))
    for r in rows:
        assert not r["error"], r["error"]
        assert r["length"] == STEPS and r["decisions"] == ACTS and r["truncated"] == 1
    summ = res.summary
    assert summ["episodes"] == EPISODES and summ["failed"] == 0

    # failovers: counted per episode, in the summary and by the clients, the same
    failovers = sum(r["failovers"] for r in rows)
    fo = summ["failovers"]
    assert failovers > 0 and fo["count"] == failovers == fo["client"]["failovers"]
    assert fo["episodes"] == sum(1 for r in rows if r["failovers"])
    # at least the episode open on B at the kill moved mid-way (at an Act); the others at their StartEpisode
    calls = [c for r in rows for c in r["_failover_calls"]]
    assert fo["client"]["act_failovers"] == calls.count("Act") >= 1
    assert fo["by_call"]["Act"]["count"] == calls.count("Act")
    stalls = [s for r in rows for s in r["_failover_stalls_s"]]
    assert len(stalls) == failovers
    for r in rows:
        assert r["failover_stall_s"] == pytest.approx(sum(r["_failover_stalls_s"]))
        if r["failovers"]:
            assert r["replica"] == a.address  # moved to the survivor
    assert 0 < max(stalls) < MAX_STALL_S
    # B marked down: later episodes of its ring ids start on A with no failed call and no stall
    assert fo["client"]["marked_down"] >= 1 and fo["client"]["rerouted"] > 0

    # the survivor's own counters: it started exactly the episodes that ended on it, and ended them all
    page = a.metrics()
    on_a = [r for r in rows if r["replica"] == a.address]
    assert _requests(page, "StartEpisode") == len(on_a)
    assert metric_sum(page, "lmap_sessions_active") == 0
    # an episode went on mid-way: the Acts it made on B before the kill are not A's
    acts_a = _requests(page, "Act")
    assert acts_a < sum(r["decisions"] for r in on_a)
    assert sum(r["decisions"] for r in on_a) - acts_a >= killer.before["open_acts"]

    # the CSV and results.json carry them
    write_outputs(res, tmp_path / "out")
    with open(tmp_path / "out" / "episodes.csv") as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == CSV_COLUMNS
        csv_rows = list(reader)
    assert sum(int(r["failovers"]) for r in csv_rows) == failovers
    assert sum(float(r["failover_stall_s"]) for r in csv_rows) == pytest.approx(sum(stalls), rel=1e-6)
    saved = json.loads((tmp_path / "out" / "results.json").read_text())["summary"]["failovers"]
    assert saved["count"] == failovers and saved["client"] == fo["client"]

    def line(xs: list[float]) -> str:
        return (f"median {np.median(xs):.3f} s, max {max(xs):.3f} s ({', '.join(f'{x:.3f}' for x in sorted(xs))})"
                if xs else "none")

    moves = [(c, x) for r in rows for c, x in zip(r["_failover_calls"], r["_failover_stalls_s"], strict=True)]
    with capsys.disabled():
        print(f"\nfailover e2e: {EPISODES} episodes in {wall:.1f} s, replica B killed with "
              f"{int(killer.before['open_acts'])} Acts of an open episode answered; {failovers} failovers in "
              f"{fo['episodes']} episodes, 0 failed\n  stall per failover, all: {line(stalls)}")
        for call in ("Act", "StartEpisode"):
            print(f"  stall per failover at {call}: {line([x for c, x in moves if c == call])}")
        print(f"  client counters (2 workers): {fo['client']}")
