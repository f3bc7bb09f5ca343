"""The planner client (``lmap_client.client``) against the real ``lmap-server``.

Every RPC round trip (sync, asyncio, ActStream), the numpy conversion of actions and macros, episode contexts
and what they send, the server's typed errors with their fields and reasons (NOT_FOUND unknown/ended, busy,
invalid observation, budget, overrides and episode id), bearer tokens, and client-side validation that never
reaches the server (read off the server's own request counters). The client logic that a real server cannot be
made to exercise on demand (every status code, retries after UNAVAILABLE, lost answers) is tested against the
fake server of client-py/tests/planner_fixture.py.

One server for the module (the tiny point-mass checkpoint of test_deploy_support: obs 4, act 2), plus one
that requires a token. Budgets are generous and iterations capped, so every search stops at its cap and a
seed reproduces it.
"""

from __future__ import annotations

import asyncio
import re
import threading
import time

import grpc
import numpy as np
import pytest

from lmap_client import errors
from lmap_client.client import NO_RETRY, ActResult, AsyncPlannerClient, PlannerClient
from test_deploy_support import Server, make_checkpoint, metric_sum

DEFAULT_BUDGET_MS = 4000  # the episodes' default budget here
LONG_BUDGET_MS = 6000  # a budget sent with one Act: its deadline tells which of the two applied
ID_RE = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("ckpt"))


@pytest.fixture(scope="module")
def server(checkpoint, tmp_path_factory):
    srv = Server(checkpoint, tmp_path_factory.mktemp("client") / "server.log", "--planner", "iterations=30")
    try:
        srv.wait_serving()
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="module")
def info(server):
    with PlannerClient(server.address) as client:
        return client.get_model_info()


def _requests(server: Server, **labels: str) -> float:
    return metric_sum(server.metrics(), "lmap_requests_total", **labels)


def test_round_trip_every_rpc(server, info):
    with PlannerClient(server.address) as client:
        got = client.get_model_info()
        assert (got.obs_dim, got.act_dim, got.env_id) == (4, 2, "synthetic/pointmass") and got.macro_len >= 1
        assert got.planner_defaults.iterations == 30 and got.limits.max_budget_ms >= LONG_BUDGET_MS

        resp, replica = client.start_episode(seed=11, budget_ms=DEFAULT_BUDGET_MS, root_candidates=8,
                                             selection="puct", widening=False)
        assert replica == server.address
        assert resp.seed == 11 and resp.default_budget_ms == DEFAULT_BUDGET_MS and len(resp.episode_id) == 32
        assert resp.settings.root_candidates == 8 and resp.settings.selection == "puct"
        # the overrides merged into the server's defaults
        assert resp.settings.widening is False and resp.settings.depth == got.planner_defaults.depth

        obs = np.array([0.5, -0.25, 0.125, 0.0])  # float64 in, float32 on the wire
        r = client.act(resp.episode_id, obs, budget_ms=LONG_BUDGET_MS, max_iterations=7, execute_actions=2)
        assert isinstance(r, ActResult)
        assert r.action.dtype == np.float32 and r.action.shape == (2,)
        assert r.macro.dtype == np.float32 and r.macro.shape == (got.macro_len, 2)
        np.testing.assert_array_equal(r.action, np.asarray(r.response.action, dtype=np.float32))
        np.testing.assert_array_equal(r.macro.ravel(), np.asarray(r.response.macro_actions, dtype=np.float32))
        np.testing.assert_array_equal(r.action, r.macro[0])
        assert np.all(np.isfinite(r.macro))
        assert r.decision == 1 and r.stats.iterations == 7 and r.latency_s > 0 and r.replica == replica
        assert DEFAULT_BUDGET_MS / 1000 < r.stats.deadline_seconds <= LONG_BUDGET_MS / 1000  # the budget sent
        # nothing sent: the episode's default budget and the server's iteration count apply
        r2 = client.act(resp.episode_id, obs)
        assert r2.decision == 2 and r2.stats.iterations == got.planner_defaults.iterations
        assert r2.stats.deadline_seconds <= DEFAULT_BUDGET_MS / 1000
        assert client.end_episode(resp.episode_id) == 2
        with pytest.raises(errors.EpisodeNotFound) as ei:
            client.act(resp.episode_id, obs)
        assert ei.value.reason == "ended"

        # a seed reproduces the decision of an iteration-capped search
        again, _ = client.start_episode(seed=11, budget_ms=DEFAULT_BUDGET_MS, root_candidates=8, selection="puct",
                                        widening=False)
        r3 = client.act(again.episode_id, obs, budget_ms=LONG_BUDGET_MS, max_iterations=7, execute_actions=2)
        np.testing.assert_array_equal(r3.macro, r.macro)
        assert client.end_episode(again.episode_id) == 1


def test_episode_context_manager(server, info):
    m = info.macro_len
    with PlannerClient(server.address) as client:
        with client.episode(seed=5, budget_ms=DEFAULT_BUDGET_MS, max_iterations=9, execute_actions=m,
                            depth=2) as ep:
            assert ep.seed == 5 and ep.default_budget_ms == DEFAULT_BUDGET_MS and ep.settings.depth == 2
            assert ep.last is None
            for d in range(1, 4):
                obs = np.full(4, 0.1 * d, dtype=np.float32)
                a = ep.act(obs)
                assert a.dtype == np.float32 and a.shape == (2,)
                np.testing.assert_array_equal(a, ep.last.macro[0])
                assert ep.last.decision == d and ep.decisions == d and ep.last.macro.shape == (m, 2)
                # the episode's max_iterations went with the Act; its default budget applied server-side
                assert ep.last.stats.iterations == 9
                assert ep.last.stats.deadline_seconds <= DEFAULT_BUDGET_MS / 1000
            ep.act(obs, budget_ms=LONG_BUDGET_MS)
            assert ep.last.stats.deadline_seconds > DEFAULT_BUDGET_MS / 1000
            eid = ep.id
        assert ep.closed and ep.end_decisions == 4
        with pytest.raises(errors.EpisodeNotFound):
            client.act(eid, obs)  # ended on the server
        with pytest.raises(RuntimeError):
            ep.act(obs)
        # the episode's execute_actions goes with every Act: an invalid one is the server's error
        with client.episode(seed=5, execute_actions=m + 1) as bad, pytest.raises(errors.InvalidArgument) as ei:
            bad.act(obs)
        assert ei.value.field == "execute_actions"
        # the exception that ends a block is not masked by the episode's own end
        with pytest.raises(KeyError), client.episode(seed=1):
            raise KeyError("boom")
        # a server-chosen id
        with client.episode(seed=1, episode_id="") as ep2:
            assert ID_RE.match(ep2.id) and ep2.seed == 1
        # a client-chosen one, and a server-chosen seed
        with client.episode(episode_id="my.episode:1") as ep3:
            assert ep3.id == "my.episode:1" and ep3.seed > 0
            assert ep3.act(np.zeros(4)).shape == (2,)


def test_unknown_override_is_rejected_client_side(server):
    before = _requests(server, rpc="StartEpisode")
    with PlannerClient(server.address) as client, pytest.raises(ValueError, match="bogus"):
        client.start_episode(bogus=1)
    assert _requests(server, rpc="StartEpisode") == before  # never reached the server


def test_server_reasons_not_found_busy_invalid(server, info):
    with PlannerClient(server.address) as client:
        with pytest.raises(errors.EpisodeNotFound) as ei:
            client.act("never-started", np.zeros(4))
        assert (ei.value.reason, ei.value.field) == ("unknown", "episode_id")
        ep = client.episode(seed=1)
        with pytest.raises(errors.InvalidArgument) as ei:
            ep.act(np.zeros(5))
        assert ei.value.field == "observation" and ei.value.message.startswith("observation:")
        with pytest.raises(errors.InvalidArgument) as ei:
            ep.act([0.0, float("nan"), 0.0, 0.0])
        assert ei.value.field == "observation"
        with pytest.raises(errors.InvalidArgument) as ei:
            ep.act(np.zeros(4), budget_ms=info.limits.max_budget_ms + 1)
        assert ei.value.field == "budget_ms"
        with pytest.raises(errors.InvalidArgument) as ei:
            client.start_episode(root_candidates=info.limits.max_root_candidates + 1)
        assert ei.value.field == "overrides.root_candidates"
        with pytest.raises(errors.InvalidArgument) as ei:
            client.start_episode(episode_id="bad id!")
        assert ei.value.field == "episode_id"

        # busy: a second Act while the first is in flight (a long, uncapped search)
        first: list[object] = []
        t = threading.Thread(target=lambda: first.append(
            ep.act(np.zeros(4), budget_ms=3000, max_iterations=info.limits.max_iterations)))
        t.start()
        time.sleep(0.2)
        assert t.is_alive(), "the first Act finished before the second was sent"
        with pytest.raises(errors.EpisodeBusy) as ei:
            client.act(ep.id, np.zeros(4))
        t.join()
        assert first and ei.value.reason == "busy" and ei.value.code == grpc.StatusCode.FAILED_PRECONDITION
        assert ep.close() == 1
        with pytest.raises(errors.EpisodeNotFound) as ei:
            client.act(ep.id, np.zeros(4))
        assert ei.value.reason == "ended"
        # an episode the server already dropped closes quietly
        ep2 = client.episode()
        client.end_episode(ep2.id)
        assert ep2.close() is None and ep2.closed


def test_bearer_token_sent_and_required(checkpoint, tmp_path):
    token = tmp_path / "token"
    token.write_text("s3cret\n")
    srv = Server(checkpoint, tmp_path / "server.log", "--auth-token-file", str(token))
    try:
        srv.wait_serving()  # health stays open
        with PlannerClient(srv.address, token="s3cret") as client, client.episode(seed=1) as ep:
            assert client.get_model_info().obs_dim == 4
            ep.act(np.zeros(4))
        with PlannerClient(srv.address, retry=NO_RETRY) as client, pytest.raises(errors.Unauthenticated):
            client.get_model_info()
        with PlannerClient(srv.address, token="wrong") as client, pytest.raises(errors.Unauthenticated) as ei:
            client.start_episode()
        assert ei.value.field == "authorization"

        async def main():
            async with AsyncPlannerClient(srv.address, token="s3cret") as client:
                async with client.episode(seed=1) as ep:
                    await ep.act(np.zeros(4))
                async with client.stream() as st:
                    await st.start(seed=1)

        asyncio.run(main())
        with PlannerClient(srv.address, token="s3cret") as client, client.stream() as st:
            st.start(seed=1)
        with PlannerClient(srv.address) as client, client.stream() as st, pytest.raises(errors.Unauthenticated):
            st.start(seed=1)
        page = srv.metrics()
        # every call with the token passed, every one without it was refused
        assert metric_sum(page, "lmap_requests_total", code="UNAUTHENTICATED") == 3
        assert metric_sum(page, "lmap_requests_total", rpc="ActStream", code="OK") == 2
        assert metric_sum(page, "lmap_requests_total", rpc="Act", code="OK") == 2
    finally:
        srv.stop()


def test_stream_sync(server):
    page = server.metrics()
    before = {k: metric_sum(page, "lmap_stream_messages_total", kind=k) for k in ("start", "act", "end")}
    streams = metric_sum(page, "lmap_requests_total", rpc="ActStream")
    obs = np.array([0.0, 1.0, 0.5, -0.5])
    with PlannerClient(server.address) as client, client.stream() as st:
        with st.episode(seed=9, budget_ms=DEFAULT_BUDGET_MS, max_iterations=12, depth=2) as ep:
            assert ep.seed == 9 and ep.settings.depth == 2
            a1 = ep.act(obs)
            assert a1.dtype == np.float32 and a1.shape == (2,)
            np.testing.assert_array_equal(a1, ep.last.macro[0])
            first = ep.last.macro
            # an error answers its request; the stream stays open
            with pytest.raises(errors.InvalidArgument) as ei:
                ep.act(np.zeros(5))
            assert ei.value.field == "observation" and ei.value.method == "ActStream"
            with pytest.raises(errors.EpisodeNotFound) as ei:
                st.act("nope", obs)
            assert ei.value.reason == "unknown"
            ep.act(obs)
            assert ep.last.decision == 2
        assert ep.end_decisions == 2
        # the same decision as over unary calls
        with client.episode(seed=9, budget_ms=DEFAULT_BUDGET_MS, max_iterations=12, depth=2) as unary:
            unary.act(obs)
            np.testing.assert_array_equal(unary.last.macro, first)
    page = server.metrics()
    assert metric_sum(page, "lmap_requests_total", rpc="ActStream") == streams + 1
    after = {k: metric_sum(page, "lmap_stream_messages_total", kind=k) for k in ("start", "act", "end")}
    assert {k: after[k] - before[k] for k in after} == {"start": 1, "act": 4, "end": 1}


def test_async_round_trip_and_stream(server, info):
    async def main():
        async with AsyncPlannerClient(server.address) as client:
            got = await client.get_model_info()
            assert got.act_dim == 2
            obs = np.array([0.25, 0.5, 0.0, 0.1], dtype=np.float32)
            async with client.episode(seed=4, budget_ms=DEFAULT_BUDGET_MS, max_iterations=3) as ep:
                a = await ep.act(obs)
                assert a.dtype == np.float32 and a.shape == (2,)
                np.testing.assert_array_equal(a, ep.last.macro[0])
                assert ep.last.stats.iterations == 3
                eid = ep.id
            assert ep.end_decisions == 1
            with pytest.raises(errors.EpisodeNotFound) as ei:
                await client.act(eid, obs)
            assert ei.value.reason == "ended"
            ep2 = await client.episode(seed=1)
            await ep2.act(np.zeros(4))
            assert await ep2.close() == 1
            with pytest.raises(errors.EpisodeNotFound):
                await client.act("nope", np.zeros(4))
            async with client.stream() as st:
                async with st.episode(seed=4, budget_ms=DEFAULT_BUDGET_MS, max_iterations=3) as sep:
                    a2 = await sep.act(obs)
                    np.testing.assert_array_equal(a2, a)  # the same seed, the same decision
                    with pytest.raises(errors.InvalidArgument):
                        await sep.act(np.zeros(2))
                    await sep.act(obs)
                assert sep.end_decisions == 2

    asyncio.run(main())
