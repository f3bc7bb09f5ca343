"""The planner client against the in-process fixture server (tests/planner_fixture.py)."""

from __future__ import annotations

import asyncio
import threading
import time

import grpc
import numpy as np
import pytest

from lmap_client import errors
from lmap_client.client import (
    NO_RETRY,
    ActResult,
    AsyncPlannerClient,
    PlannerClient,
    RetryPolicy,
    parse_override,
    settings_message,
)
from planner_fixture import expected_macro

FAST_RETRY = RetryPolicy(max_attempts=4, initial_backoff_s=0.001, max_backoff_s=0.002)
C = grpc.StatusCode

# Every status code and the exception it must raise (written out here, independently of errors._BY_CODE).
EXPECTED = {
    C.CANCELLED: errors.Cancelled,
    C.UNKNOWN: errors.ServerError,
    C.INVALID_ARGUMENT: errors.InvalidArgument,
    C.DEADLINE_EXCEEDED: errors.DeadlineExceeded,
    C.NOT_FOUND: errors.EpisodeNotFound,
    C.ALREADY_EXISTS: errors.EpisodeExists,
    C.PERMISSION_DENIED: errors.PermissionDenied,
    C.RESOURCE_EXHAUSTED: errors.ResourceExhausted,
    C.FAILED_PRECONDITION: errors.FailedPrecondition,
    C.ABORTED: errors.Aborted,
    C.OUT_OF_RANGE: errors.OutOfRange,
    C.UNIMPLEMENTED: errors.Unimplemented,
    C.INTERNAL: errors.ServerError,
    C.UNAVAILABLE: errors.Unavailable,
    C.DATA_LOSS: errors.ServerError,
    C.UNAUTHENTICATED: errors.Unauthenticated,
}
NON_OK = [c for c in C if c != C.OK]


def test_expected_table_covers_every_code():
    assert set(EXPECTED) == set(NON_OK)
    assert issubclass(errors.EpisodeBusy, errors.FailedPrecondition)
    assert issubclass(errors.OutOfRange, errors.InvalidArgument)
    assert all(issubclass(cls, errors.LmapError) for cls in EXPECTED.values())


def test_round_trip_every_rpc(fixture_server):
    srv = fixture_server.servicer
    with PlannerClient(fixture_server.address) as client:
        info = client.get_model_info()
        assert (info.obs_dim, info.act_dim, info.macro_len, info.env_id) == (3, 1, 3, "lmap/CurrencyExchange-v0")
        assert info.planner_defaults.root_candidates == 16 and info.limits.max_budget_ms == 10_000

        resp, replica = client.start_episode(seed=11, budget_ms=40, root_candidates=8, selection="puct",
                                             widening=False)
        assert replica == fixture_server.address
        assert resp.seed == 11 and resp.default_budget_ms == 40 and len(resp.episode_id) == 32
        assert resp.settings.root_candidates == 8 and resp.settings.selection == "puct"
        assert resp.settings.widening is False and resp.settings.depth == 3  # overrides merged into defaults
        sent = srv.episodes[resp.episode_id]["settings"]
        assert sent.root_candidates == 8

        obs = np.array([1.0, 50.0, 1.25])  # float64 in, float32 on the wire
        r = client.act(resp.episode_id, obs, budget_ms=25, max_iterations=7, execute_actions=2)
        assert isinstance(r, ActResult)
        macro = expected_macro(11, 1, obs.astype(np.float32), 3, 1)
        assert r.action.dtype == np.float32 and r.action.shape == (1,)
        np.testing.assert_array_equal(r.action, macro[0])
        np.testing.assert_array_equal(r.macro, macro)
        assert r.decision == 1 and r.stats.iterations == 7 and r.latency_s > 0 and r.replica == replica
        assert r.stats_dict()["iterations"] == 7 and r.response.decision == 1
        assert srv.episodes[resp.episode_id]["acts"][-1] == {"budget_ms": 25, "execute_actions": 2,
                                                             "max_iterations": 7}
        assert client.act(resp.episode_id, obs).decision == 2
        assert srv.episodes[resp.episode_id]["acts"][-1] == {"budget_ms": None, "execute_actions": None,
                                                             "max_iterations": None}
        assert client.end_episode(resp.episode_id) == 2
        assert resp.episode_id not in srv.episodes


def test_episode_context_manager(fixture_server):
    srv = fixture_server.servicer
    with PlannerClient(fixture_server.address) as client:
        with client.episode(seed=5, budget_ms=30, max_iterations=9, execute_actions=3, depth=2) as ep:
            assert ep.seed == 5 and ep.default_budget_ms == 30 and ep.settings.depth == 2
            assert ep.last is None
            for d in range(1, 4):
                obs = np.full(3, d, dtype=np.float32)
                a = ep.act(obs)
                np.testing.assert_array_equal(a, expected_macro(5, d, obs, 3, 1)[0])
                assert ep.last.decision == d and ep.decisions == d and ep.last.macro.shape == (3, 1)
            assert srv.episodes[ep.id]["acts"][-1] == {"budget_ms": None, "execute_actions": 3, "max_iterations": 9}
            ep.act(obs, budget_ms=99)
            assert srv.episodes[ep.id]["acts"][-1]["budget_ms"] == 99
        assert ep.closed and ep.end_decisions == 4 and ep.id not in srv.episodes
        with pytest.raises(RuntimeError):
            ep.act(obs)
        # the exception that ends a block is not masked by the episode's own end
        with pytest.raises(KeyError), client.episode(seed=1):
            raise KeyError("boom")
        # a server-chosen id
        with client.episode(seed=1, episode_id="") as ep2:
            assert ep2.id.startswith("srv-")
        # a client-chosen one
        with client.episode(episode_id="my.episode:1") as ep3:
            assert ep3.id == "my.episode:1" and ep3.seed > 0


def test_unknown_override_is_rejected_client_side(fixture_server):
    with PlannerClient(fixture_server.address) as client, pytest.raises(ValueError, match="bogus"):
        client.start_episode(bogus=1)
    assert fixture_server.servicer.calls["StartEpisode"] == 0
    assert parse_override("root_candidates=64") == ("root_candidates", 64)
    assert parse_override("keep-ratio=0.25") == ("keep_ratio", 0.25)
    assert parse_override("widening=false") == ("widening", False)
    assert parse_override("selection=puct") == ("selection", "puct")
    with pytest.raises(ValueError):
        parse_override("widening=maybe")
    with pytest.raises(ValueError):
        parse_override("nope=1")
    assert not settings_message({}).HasField("depth")


def _raise(code, field="some_field", reason="some-reason"):
    return (code, f"{field}: injected {code.name}", field, reason)


@pytest.mark.parametrize("code", NON_OK, ids=lambda c: c.name)
def test_error_mapping_sync(fixture_server, code):
    srv = fixture_server.servicer
    with PlannerClient(fixture_server.address, retry=NO_RETRY) as client:
        srv.fail_next["GetModelInfo"] = [_raise(code)]
        with pytest.raises(errors.LmapError) as ei:
            client.get_model_info()
    e = ei.value
    assert type(e) is EXPECTED[code]
    assert (e.code, e.field, e.reason, e.method) == (code, "some_field", "some-reason", "GetModelInfo")
    assert e.message == f"some_field: injected {code.name}" and e.replica == fixture_server.address


@pytest.mark.parametrize("code", NON_OK, ids=lambda c: c.name)
def test_error_mapping_async_and_stream(fixture_server, code):
    srv = fixture_server.servicer

    async def main():
        async with AsyncPlannerClient(fixture_server.address, retry=NO_RETRY) as client:
            srv.fail_next["GetModelInfo"] = [_raise(code)]
            with pytest.raises(errors.LmapError) as ei:
                await client.get_model_info()
            return ei.value

    e = asyncio.run(main())
    assert type(e) is EXPECTED[code] and (e.code, e.field, e.reason) == (code, "some_field", "some-reason")
    # StreamError carries the numeric code; the stream maps it the same way
    se = errors.make_error(code.value[0], "m", "f", "r", method="ActStream")
    assert type(se) is EXPECTED[code] and se.code == code


def test_server_reasons_not_found_busy_invalid(fixture_server):
    srv = fixture_server.servicer
    with PlannerClient(fixture_server.address) as client:
        with pytest.raises(errors.EpisodeNotFound) as ei:
            client.act("never-started", np.zeros(3))
        assert (ei.value.reason, ei.value.field) == ("unknown", "episode_id")
        ep = client.episode(seed=1)
        with pytest.raises(errors.InvalidArgument) as ei:
            ep.act(np.zeros(4))
        assert ei.value.field == "observation" and ei.value.message.startswith("observation:")
        with pytest.raises(errors.InvalidArgument) as ei:
            ep.act([0.0, float("nan"), 0.0])
        assert ei.value.field == "observation"
        with pytest.raises(errors.InvalidArgument) as ei:
            ep.act(np.zeros(3), budget_ms=20_000)
        assert ei.value.field == "budget_ms"
        with pytest.raises(errors.InvalidArgument) as ei:
            client.start_episode(root_candidates=10_000)
        assert ei.value.field == "overrides.root_candidates"
        with pytest.raises(errors.InvalidArgument) as ei:
            client.start_episode(episode_id="bad id!")
        assert ei.value.field == "episode_id"

        # busy: a second Act while the first is in flight
        srv.act_delay_s = 0.3
        t = threading.Thread(target=ep.act, args=(np.zeros(3),))
        t.start()
        time.sleep(0.1)
        with pytest.raises(errors.EpisodeBusy) as ei:
            client.act(ep.id, np.zeros(3))
        t.join()
        srv.act_delay_s = 0.0
        assert ei.value.reason == "busy" and ei.value.code == C.FAILED_PRECONDITION
        assert ep.close() == 1
        with pytest.raises(errors.EpisodeNotFound) as ei:
            client.act(ep.id, np.zeros(3))
        assert ei.value.reason == "ended"
        # an episode the server already dropped closes quietly
        ep2 = client.episode()
        srv.fail_next["EndEpisode"] = [(C.NOT_FOUND, "episode_id: expired", "episode_id", "expired")]
        assert ep2.close() is None and ep2.closed


def test_act_is_not_retried_but_idempotent_calls_are(fixture_server):
    srv = fixture_server.servicer
    unavailable = (C.UNAVAILABLE, "down", "", "")
    with PlannerClient(fixture_server.address, retry=FAST_RETRY) as client:
        srv.fail_next["GetModelInfo"] = [unavailable, unavailable]
        assert client.get_model_info().obs_dim == 3
        assert srv.calls["GetModelInfo"] == 3
        srv.fail_next["GetModelInfo"] = [unavailable] * 4
        with pytest.raises(errors.Unavailable):
            client.get_model_info()
        assert srv.calls["GetModelInfo"] == 3 + 4  # max_attempts in all
        srv.fail_next["GetModelInfo"] = [(C.INVALID_ARGUMENT, "x", "", "")]
        with pytest.raises(errors.InvalidArgument):
            client.get_model_info()
        assert srv.calls["GetModelInfo"] == 8  # only UNAVAILABLE is retried

        ep = client.episode(seed=3)
        srv.fail_next["Act"] = [unavailable]
        with pytest.raises(errors.Unavailable):
            ep.act(np.zeros(3))
        assert srv.calls["Act"] == 1
        # a lost Act answer: the call ran on the server; the client must not resend it
        srv.lose_answer["Act"] = 1
        with pytest.raises(errors.Unavailable):
            ep.act(np.zeros(3))
        assert srv.calls["Act"] == 2 and srv.episodes[ep.id]["decisions"] == 1
        assert ep.act(np.zeros(3)) is not None and ep.last.decision == 2

        # StartEpisode with a client id: retried; a lost answer is recovered (end + start again)
        n = srv.calls["StartEpisode"]
        srv.fail_next["StartEpisode"] = [unavailable]
        client.start_episode(episode_id="retry-1", seed=4)
        assert srv.calls["StartEpisode"] == n + 2
        srv.lose_answer["StartEpisode"] = 1
        resp, _ = client.start_episode(episode_id="retry-2", seed=4, depth=2)
        assert srv.calls["StartEpisode"] == n + 5 and srv.calls["EndEpisode"] == 1  # lost, exists, fresh
        assert resp.episode_id == "retry-2" and resp.seed == 4 and srv.episodes["retry-2"]["decisions"] == 0
        # an id that really is taken is not "recovered"
        with pytest.raises(errors.EpisodeExists):
            client.start_episode(episode_id="retry-2")
        # with a server-chosen id it is not retried
        srv.fail_next["StartEpisode"] = [unavailable]
        with pytest.raises(errors.Unavailable):
            client.start_episode(episode_id="")
        assert srv.calls["StartEpisode"] == n + 7

        # EndEpisode: retried; NOT_FOUND after a lost answer means it did end
        srv.lose_answer["EndEpisode"] = 1
        assert client.end_episode("retry-2") == 0
        assert "retry-2" not in srv.episodes and srv.calls["EndEpisode"] == 3


def test_async_retries_and_no_act_retry(fixture_server):
    srv = fixture_server.servicer
    unavailable = (C.UNAVAILABLE, "down", "", "")

    async def main():
        async with AsyncPlannerClient(fixture_server.address, retry=FAST_RETRY) as client:
            srv.fail_next["GetModelInfo"] = [unavailable]
            await client.get_model_info()
            async with client.episode(seed=2) as ep:
                srv.fail_next["Act"] = [unavailable]
                with pytest.raises(errors.Unavailable):
                    await ep.act(np.zeros(3))
            srv.lose_answer["StartEpisode"] = 1
            resp, _ = await client.start_episode(episode_id="async-retry", seed=1)
            assert resp.episode_id == "async-retry"

    asyncio.run(main())
    assert srv.calls["GetModelInfo"] == 2 and srv.calls["Act"] == 1


def test_bearer_token_sent_and_required(fixture_servers):
    (server,) = fixture_servers(1, require_token="s3cret")
    srv = server.servicer
    with PlannerClient(server.address, token="s3cret") as client, client.episode(seed=1) as ep:
        ep.act(np.zeros(3))
    assert srv.metadata and all(md.get("authorization") == "Bearer s3cret" for md in srv.metadata)
    with PlannerClient(server.address, retry=NO_RETRY) as client, pytest.raises(errors.Unauthenticated):
        client.get_model_info()
    with PlannerClient(server.address, token="wrong") as client, pytest.raises(errors.Unauthenticated) as ei:
        client.start_episode()
    assert ei.value.field == "authorization"

    async def main():
        async with AsyncPlannerClient(server.address, token="s3cret") as client:
            async with client.episode(seed=1) as ep:
                await ep.act(np.zeros(3))
            async with client.stream() as st:
                await st.start(seed=1)

    n = len(srv.metadata)
    asyncio.run(main())
    assert len(srv.metadata) > n and all(md.get("authorization") == "Bearer s3cret" for md in srv.metadata[n:])
    with PlannerClient(server.address, token="s3cret") as client, client.stream() as st:
        st.start(seed=1)
    assert srv.metadata[-1].get("authorization") == "Bearer s3cret"


def test_stream_sync(fixture_server):
    srv = fixture_server.servicer
    with PlannerClient(fixture_server.address) as client, client.stream() as st:
        with st.episode(seed=9, budget_ms=15, depth=2) as ep:
            assert ep.seed == 9 and ep.settings.depth == 2
            obs = np.array([0.0, 100.0, 1.0])
            a1 = ep.act(obs)
            np.testing.assert_array_equal(a1, expected_macro(9, 1, obs.astype(np.float32), 3, 1)[0])
            np.testing.assert_array_equal(ep.last.macro, expected_macro(9, 1, obs.astype(np.float32), 3, 1))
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
    assert srv.calls["ActStream"] == 1 and srv.calls["stream.act"] == 4 and srv.calls["stream.end"] == 1


def test_async_round_trip_and_stream(fixture_server):
    srv = fixture_server.servicer

    async def main():
        async with AsyncPlannerClient(fixture_server.address) as client:
            info = await client.get_model_info()
            assert info.act_dim == 1
            async with client.episode(seed=4, budget_ms=20, max_iterations=3) as ep:
                obs = np.array([2.0, 80.0, 1.1], dtype=np.float32)
                a = await ep.act(obs)
                np.testing.assert_array_equal(a, expected_macro(4, 1, obs, 3, 1)[0])
                assert ep.last.stats.iterations == 3
                eid = ep.id
            assert ep.end_decisions == 1 and eid not in srv.episodes
            ep2 = await client.episode(seed=1)
            await ep2.act(np.zeros(3))
            assert await ep2.close() == 1
            with pytest.raises(errors.EpisodeNotFound):
                await client.act("nope", np.zeros(3))
            async with client.stream() as st:
                async with st.episode(seed=6) as sep:
                    a = await sep.act(obs)
                    np.testing.assert_array_equal(a, expected_macro(6, 1, obs, 3, 1)[0])
                    with pytest.raises(errors.InvalidArgument):
                        await sep.act(np.zeros(2))
                    await sep.act(obs)
                assert sep.end_decisions == 2

    asyncio.run(main())


def test_pickled_errors_keep_their_fields():
    import pickle

    e = errors.make_error(C.NOT_FOUND, "episode_id: gone", "episode_id", "evicted", "h:1", "Act")
    e2 = pickle.loads(pickle.dumps(e))
    assert type(e2) is errors.EpisodeNotFound and (e2.reason, e2.field, e2.replica) == ("evicted", "episode_id", "h:1")
    assert type(errors.make_error(C.FAILED_PRECONDITION, reason="busy")) is errors.EpisodeBusy
    assert type(errors.make_error(99)) is errors.ServerError


def test_tls_and_address_schemes(tmp_path):
    from lmap_client.client import _target, split_servers

    assert _target("https://h:443") == ("h:443", True)
    assert _target("http://h:80/") == ("h:80", False)
    assert _target("h:1") == ("h:1", None)
    assert split_servers(" a:1, b:2,,a:1 ") == ["a:1", "b:2"]
    with pytest.raises(ValueError):
        split_servers("")
    pem = tmp_path / "ca.pem"
    pem.write_bytes(b"-----BEGIN CERTIFICATE-----\n-----END CERTIFICATE-----\n")
    client = PlannerClient("h:1", root_cert=pem)
    assert client._credentials("h:1")[1] is not None  # secure channel credentials
    assert PlannerClient("h:1")._credentials("h:1")[1] is None
    assert PlannerClient("https://h:1")._credentials("https://h:1") [1] is not None
