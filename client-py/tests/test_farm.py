"""The evaluation farm: worker processes, the random / actor: policies, outputs and determinism.

The lmap policy against real servers is tested in tests/test_farm_e2e.py; here it meets the fake server of
planner_fixture.py only where a failure is injected (an Act refused with RESOURCE_EXHAUSTED), and fakes of
an episode whose Acts time out.
"""

from __future__ import annotations

import csv
import json
import os

import gymnasium as gym
import numpy as np
import pytest

from conftest import tiny_actor
from lmap_client import evaluate as cli
from lmap_client.farm import (
    CSV_COLUMNS,
    NONDETERMINISTIC_COLUMNS,
    FarmConfig,
    action_rng,
    evaluate,
    planner_seed,
    write_outputs,
)
from lmap_client.policy import ActorPolicy

ENV = "lmap/CurrencyExchange-v0"


def _deterministic(rows):
    def norm(v):
        return None if isinstance(v, float) and np.isnan(v) else v

    return [{k: norm(v) for k, v in r.items() if k in CSV_COLUMNS and k not in NONDETERMINISTIC_COLUMNS}
            for r in rows]


def _replay(env_id, env_seed, choose):
    """Return and length of one episode, replayed here with the farm's seeding rules."""
    env = gym.make(env_id)
    obs, _ = env.reset(seed=env_seed)
    total, n, done = 0.0, 0, False
    d = 0
    while not done:
        d += 1
        for a in choose(obs, d):
            obs, r, term, trunc, _ = env.step(a)
            total += r
            n += 1
            done = term or trunc
            if done:
                break
    return total, n


def test_seeds():
    assert planner_seed(5) == planner_seed(5) != planner_seed(6)
    assert 0 <= planner_seed(0) < 2**63
    assert action_rng(3).uniform() == action_rng(3).uniform() != action_rng(4).uniform()


@pytest.fixture
def actor_path(tmp_path):
    path = tmp_path / "actor.npz"
    tiny_actor(3, 1, seed=4).save(path)
    return path


def test_random_and_actor_over_two_workers(tmp_path, actor_path):
    for policy in ("random", f"actor:{actor_path}"):
        cfg = FarmConfig(env_id=ENV, policy=policy, episodes=6, workers=2, seed=100)
        res = evaluate(cfg, progress=False)
        assert [r["episode"] for r in res.rows] == list(range(6))
        here = f"{os.uname().nodename}:{os.getpid()}"
        assert all(r["worker"] != here for r in res.rows) and all(not r["error"] for r in res.rows)
        # independent replay: env seed base+k, actions from action_rng(base+k)
        actor = tiny_actor(3, 1, seed=4)
        for r in res.rows:
            rng = action_rng(r["env_seed"])

            def choose(obs, d, rng=rng, actor=actor, policy=policy):
                if policy == "random":
                    return [rng.uniform(np.array([-1.0]), np.array([1.0]))]
                return [actor.act(obs, rng)[0]]

            ret, n = _replay(ENV, 100 + r["episode"], choose)
            assert r["env_seed"] == 100 + r["episode"]
            assert r["return"] == pytest.approx(ret, abs=1e-9) and r["length"] == n == r["decisions"]
        # the same seeds on one in-process worker give the same table
        again = evaluate(FarmConfig(env_id=ENV, policy=policy, episodes=6, workers=1, seed=100), progress=False)
        assert all(r["worker"] == here for r in again.rows)
        assert _deterministic(again.rows) == _deterministic(res.rows)
        other = evaluate(FarmConfig(env_id=ENV, policy=policy, episodes=6, workers=1, seed=101), progress=False)
        assert [r["return"] for r in other.rows] != [r["return"] for r in res.rows]

        s = res.summary
        assert s["episodes"] == 6 and s["failed"] == 0 and s["normalized_score"] is None  # currency: raw only
        rets = [r["return"] for r in res.rows]
        assert s["return"]["mean"] == pytest.approx(np.mean(rets))
        assert s["return"]["stderr"] == pytest.approx(np.std(rets, ddof=1) / np.sqrt(6))
        assert s["return"]["cvar0.1"] == pytest.approx(min(rets))
        assert s["latency_ms"]["decisions"] == sum(r["decisions"] for r in res.rows)
        assert s["iterations_per_decision"] is None

        out = tmp_path / policy.split(":")[0]
        write_outputs(res, out)
        with open(out / "episodes.csv") as f:
            reader = csv.DictReader(f)
            assert reader.fieldnames == CSV_COLUMNS
            csv_rows = list(reader)
        assert len(csv_rows) == 6 and float(csv_rows[2]["return"]) == pytest.approx(rets[2])
        data = json.loads((out / "results.json").read_text())
        assert data["summary"]["return"]["mean"] == pytest.approx(s["return"]["mean"])
        assert data["config"]["policy"] == policy and data["csv_columns"] == CSV_COLUMNS


def test_a_deterministic_actor_is_not_sampled_even_without_the_flag(tmp_path):
    """An offline baseline's deterministic actor (d3rlpy BC) carries a placeholder log_std of 0; sampling it
    would add noise of std 1 it never had and score it at the random data's level."""
    # A first layer scaled down so that currency's observations (money up to 100) leave tanh unsaturated.
    base = tiny_actor(3, 1, seed=4)
    layers = [(base.layers[0][0] * 1e-3, base.layers[0][1]), *base.layers[1:]]
    gaussian = ActorPolicy(layers, base.mu, base.log_std, {"algo": "iql", "policy": "gaussian"})
    deterministic = ActorPolicy(layers, base.mu, base.log_std, {"algo": "bc", "policy": "deterministic"})
    gaussian.save(tmp_path / "iql.npz")
    deterministic.save(tmp_path / "bc.npz")
    obs = np.array([0.1, 0.2, 0.3])
    assert deterministic.deterministic and not gaussian.deterministic
    rng = np.random.default_rng(0)
    assert gaussian.act(obs, rng)[0] != gaussian.act(obs, None)[0]
    assert deterministic.act(obs, rng)[0] == deterministic.act(obs, None)[0]

    def returns(name, **kw):
        cfg = FarmConfig(env_id=ENV, policy=f"actor:{tmp_path / name}", episodes=3, workers=1, seed=100, **kw)
        return [r["return"] for r in evaluate(cfg, progress=False).rows]

    # The same weights: sampling shows in the returns of the Gaussian actor, not in those of BC's.
    assert returns("iql.npz") != returns("iql.npz", deterministic=True) == returns("bc.npz", deterministic=True)
    assert returns("bc.npz") == returns("bc.npz", deterministic=True)


def test_normalized_score_for_locomotion_and_given_refs():
    cfg = FarmConfig(env_id="lmap/HopperNoNoise-v0", policy="random", episodes=2, max_steps=5)
    res = evaluate(cfg, progress=False)
    r = res.rows[0]
    assert r["length"] <= 5 and r["normalized_score"] == pytest.approx(100 * (r["return"] + 20.272305) /
                                                                       (3234.3 + 20.272305))
    assert res.summary["normalized_score"]["mean"] == pytest.approx(np.mean([x["normalized_score"] for x in res.rows]))
    res2 = evaluate(FarmConfig(env_id=ENV, policy="random", episodes=2, ref=(0.0, 200.0)), progress=False)
    assert res2.rows[1]["normalized_score"] == pytest.approx(res2.rows[1]["return"] / 2.0)


def test_failed_episodes_are_recorded_and_exit_nonzero(fixture_server, tmp_path, capsys):
    from grpc import StatusCode

    fixture_server.servicer.fail_next["Act"] = [(StatusCode.RESOURCE_EXHAUSTED, "observation: busy", "", "")]
    rc = cli.main(["--env", ENV, "--policy", "lmap", "--server", fixture_server.address, "--episodes", "3",
                   "--out", str(tmp_path), "--no-progress", "-o", "depth=2", "--token", "t0k"])
    assert rc == 1
    with open(tmp_path / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows[0]["error"].startswith("ResourceExhausted") and not rows[1]["error"]
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["summary"]["failed"] == 1 and data["summary"]["episodes"] == 2
    assert data["config"]["token"] == "<redacted>" and data["config"]["overrides"] == {"depth": 2}
    assert "policy=lmap" in capsys.readouterr().out
    assert not fixture_server.servicer.episodes  # the failed episode was ended too


def test_cli_random_with_plots(tmp_path, capsys):
    rc = cli.main(["--env", ENV, "--policy", "random", "--episodes", "4", "--seed", "3", "--out", str(tmp_path),
                   "--plots", "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "return" in out and "CVaR0.1" in out and "decision latency" in out
    assert (tmp_path / "results.json").exists() and (tmp_path / "episodes.csv").exists()
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        assert not (tmp_path / "returns.png").exists()
    else:
        assert (tmp_path / "returns.png").stat().st_size > 0 and (tmp_path / "latency.png").stat().st_size > 0
    with pytest.raises(SystemExit):
        cli.main(["--env", ENV, "--policy", "lmap", "--server", ""])
    with pytest.raises(SystemExit):
        cli.main(["--env", ENV, "--policy", "nonsense"])


def test_ray_local_cluster():
    pytest.importorskip("ray")
    cfg = FarmConfig(env_id=ENV, policy="random", episodes=4, workers=2, seed=5)
    res = evaluate(cfg, ray_address="local", progress=False)
    local = evaluate(FarmConfig(env_id=ENV, policy="random", episodes=4, workers=1, seed=5), progress=False)
    assert _deterministic(res.rows) == _deterministic(local.rows)


class _FlakyEpisode:
    """An episode whose first `failures` Acts find the server too busy to decide."""

    def __init__(self, failures: int):
        import grpc

        from lmap_client.errors import make_error

        self.failures, self.calls, self.last = failures, 0, None
        self.error = make_error(grpc.StatusCode.DEADLINE_EXCEEDED, "budget_ms: no decision", "budget_ms")

    def act(self, obs):
        from types import SimpleNamespace

        self.calls += 1
        if self.calls <= self.failures:
            raise self.error
        stats = SimpleNamespace(iterations=3, budget_cut=False)
        self.last = SimpleNamespace(macro=np.zeros((3, 2), np.float32), action=np.ones(2, np.float32), stats=stats,
                                    expected_return=0.5)
        return self.last.action


@pytest.mark.parametrize("failures", [1, 2])
def test_lmap_policy_asks_again_when_no_decision_was_made(failures):
    from lmap_client.farm import FarmConfig, _LmapPolicy

    policy = _LmapPolicy.__new__(_LmapPolicy)
    policy.cfg = FarmConfig(env_id="lmap/CurrencyExchange-v0", policy="lmap", servers=["127.0.0.1:1"])
    policy.ep = _FlakyEpisode(failures)
    actions, info = policy.decide(np.zeros(3))
    assert info["deadline_retries"] == failures and policy.ep.calls == failures + 1
    assert actions.shape == (1, 2)


def test_lmap_policy_gives_up_after_its_retries():
    from lmap_client.errors import DeadlineExceeded
    from lmap_client.farm import FarmConfig, _LmapPolicy

    policy = _LmapPolicy.__new__(_LmapPolicy)
    policy.cfg = FarmConfig(env_id="lmap/CurrencyExchange-v0", policy="lmap", servers=["127.0.0.1:1"])
    policy.ep = _FlakyEpisode(_LmapPolicy.DEADLINE_RETRIES + 1)
    with pytest.raises(DeadlineExceeded):
        policy.decide(np.zeros(3))


def test_failover_summary_counts_moves_and_sums_the_workers_counters():
    from lmap_client.farm import format_summary, summarize

    def row(k, worker, calls, stalls, client):
        return {"episode": k, "worker": worker, "error": "", "return": 1.0, "normalized_score": float("nan"),
                "length": 3, "_latencies_ms": [1.0], "_iterations": [2], "budget_cut_frac": 0.0, "replica": "a:1",
                "failovers": len(stalls), "failover_stall_s": sum(stalls), "_failover_calls": calls,
                "_failover_stalls_s": stalls, "_client": client}

    def counters(failovers, act_failovers, marked_down):
        return {"calls": 10, "retries": 1, "connect_failures": 0, "marked_down": marked_down, "rerouted": 2,
                "failovers": failovers, "act_failovers": act_failovers}

    rows = [row(0, "w1", ["Act"], [0.5], counters(1, 1, 1)),
            row(1, "w1", [], [], counters(1, 1, 1)),
            row(2, "w2", ["StartEpisode"], [0.25], counters(1, 0, 1)),
            row(3, "w2", ["StartEpisode", "Act"], [0.01, 1.5], counters(3, 1, 2))]  # cumulative per worker
    cfg = FarmConfig(env_id=ENV, policy="lmap", servers=["a:1"], episodes=4)
    fo = summarize(cfg, rows)["failovers"]
    assert fo["count"] == 4 and fo["episodes"] == 3
    assert fo["stall_s"] == {"median": pytest.approx(0.375), "mean": pytest.approx(2.26 / 4), "max": 1.5}
    assert fo["by_call"]["Act"] == {"count": 2, "stall_s": {"median": 1.0, "mean": 1.0, "max": 1.5}}
    assert fo["by_call"]["StartEpisode"]["count"] == 2
    # each worker's last counters are its totals: w1 1 failover, w2 3
    assert fo["client"]["failovers"] == 4 == fo["count"] and fo["client"]["act_failovers"] == 2
    assert fo["client"]["marked_down"] == 3 and fo["client"]["calls"] == 20
    text = format_summary(summarize(cfg, rows))
    assert "failovers            4 in 3 episodes" in text and "at Act" in text
    # no failovers: no line
    assert "failovers" not in format_summary(summarize(cfg, [row(0, "w1", [], [], counters(0, 0, 0))]))
