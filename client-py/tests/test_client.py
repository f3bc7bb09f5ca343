"""The planner client's own logic: status codes to typed errors, retries, overrides, pickling, addresses.

The tests that need a server use the fake of planner_fixture.py, because they inject what a real server does
not do on demand: every gRPC status code, UNAVAILABLE before or after a call ran (a lost answer). Everything
else the client does with a server (round trips, numpy conversion, episodes, streams, the server's own
errors, tokens) is tested against the real lmap-server in tests/test_client_e2e.py.
"""

from __future__ import annotations

import asyncio

import grpc
import numpy as np
import pytest

from lmap_client import errors
from lmap_client.client import (
    NO_RETRY,
    AsyncPlannerClient,
    PlannerClient,
    RetryPolicy,
    parse_override,
    settings_message,
)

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


def test_overrides_are_parsed_and_checked_client_side():
    # (that an unknown override never reaches the server: tests/test_client_e2e.py)
    with pytest.raises(ValueError, match="bogus"):
        settings_message({"bogus": 1})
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


# ------------------------------------------------------------------------------------------ failover, fail-fast

UNAVAILABLE = (C.UNAVAILABLE, "down", "", "")


def _two(fixture_servers):
    """Two fixture replicas and a client over both; (a, b, client) with ``a`` the first."""
    a, b = fixture_servers(2)
    return a, b, PlannerClient([a.address, b.address], retry=FAST_RETRY)


def _on(client, server, **kw):
    from lmap_client.routing import episode_id_for

    return client.episode(episode_id=episode_id_for(client.ring, server.address), **kw)


def test_act_fails_over_to_the_next_replica_when_its_replica_dies(fixture_servers):
    from lmap_client.routing import episode_id_for

    a, b, client = _two(fixture_servers)
    obs = np.array([0.1, 0.2, 0.3])
    with _on(client, a, seed=9, budget_ms=40, depth=2) as ep:
        ep.act(obs)
        assert ep.replica == a.address and ep.decisions == 1
        a.stop()  # the replica dies with the episode's session
        action = ep.act(obs)
        # started again on the next replica of the ring with the same id, seed, budget and settings, and the same
        # observation answered there: a fresh tree, decision 1 of that replica, decision 2 of the episode
        assert ep.replica == b.address == client.ring.next_node(ep.id, a.address)
        started = b.servicer.episodes[ep.id]
        assert started["seed"] == 9 and started["budget"] == 40 and started["settings"].depth == 2
        assert started["settings"] == ep.settings
        from planner_fixture import expected_macro

        np.testing.assert_array_equal(action, expected_macro(9, 1, obs, 3, 1)[0])
        assert ep.last.decision == 2 and ep.decisions == 2 and ep.last.replica == b.address
        assert ep.failovers == 1 and len(ep.failover_stalls_s) == 1 and ep.failover_stalls_s[0] > 0
        assert ep.last.latency_s == ep.failover_stalls_s[0]
        ep.act(obs)
        assert ep.decisions == 3 and b.servicer.episodes[ep.id]["decisions"] == 2
    assert ep.end_decisions == 3 and ep.id not in b.servicer.episodes  # ended where it lives
    assert ep.failover_calls == ["Act"]
    m = client.metrics.as_dict()
    assert m["failovers"] == m["act_failovers"] == 1 and m["failover_stall_s"] == ep.failover_stalls_s
    assert m["failover_calls"] == ["Act"] and m["marked_down"] == 1
    assert client.health.is_down(a.address)
    # while a is down, new episodes of a's ids start on b at once (no failed call, no stall)
    with client.episode(episode_id=episode_id_for(client.ring, a.address), seed=1) as ep2:
        assert ep2.replica == b.address and ep2.failovers == 0
        ep2.act(obs)
    assert client.metrics.rerouted == 1 and client.metrics.failovers == 1
    client.close()


def test_a_lost_act_answer_moves_the_episode_but_leaves_a_live_replica_up(fixture_servers):
    a, b, client = _two(fixture_servers)
    with _on(client, a, seed=3) as ep:
        a.servicer.lose_answer["Act"] = 1  # a ran the Act, the answer was lost: never resent to a
        ep.act(np.zeros(3))
        assert ep.replica == b.address and ep.failovers == 1
        assert a.servicer.calls["Act"] == 1 and b.servicer.episodes[ep.id]["decisions"] == 1
        assert not client.health.is_down(a.address)  # it connects: only the call was lost
        # b loses one too: the next after b is a again, which still holds the first incarnation (same id)
        b.servicer.lose_answer["Act"] = 1
        ep.act(np.zeros(3))
        assert ep.replica == a.address and ep.failovers == 2 and ep.decisions == 2
        assert a.servicer.calls["EndEpisode"] == 1 and a.servicer.episodes[ep.id]["decisions"] == 1
    assert ep.end_decisions == 2
    client.close()


def test_episodes_on_a_replica_marked_down_move_without_calling_it(fixture_servers):
    a, b, client = _two(fixture_servers)
    with _on(client, a, seed=5) as ep:
        ep.act(np.zeros(3))
        client.health.mark_down(a.address)
        ep.act(np.zeros(3))
        assert ep.replica == b.address and ep.failovers == 1 and a.servicer.calls["Act"] == 1
    client.close()


def test_start_fails_over_when_the_owner_is_unavailable(fixture_servers):
    a, b, client = _two(fixture_servers)
    # a server that was up: its retries first, then the next replica
    a.servicer.fail_next["StartEpisode"] = [UNAVAILABLE] * FAST_RETRY.max_attempts
    with _on(client, a, seed=2) as ep:
        assert ep.replica == b.address and ep.failovers == 1 and ep.failover_stalls_s[0] > 0
        assert ep.failover_calls == ["StartEpisode"]
        assert a.servicer.calls["StartEpisode"] == FAST_RETRY.max_attempts and ep.id in b.servicer.episodes
    assert client.health.is_down(a.address) and client.metrics.retries == FAST_RETRY.max_attempts - 1
    client.close()
    # a replica that refuses connections: no retries, at once to the next one
    a.stop()
    client = PlannerClient([a.address, b.address], retry=FAST_RETRY)
    with _on(client, a, seed=2) as ep:
        assert ep.replica == b.address and ep.failovers == 1
    m = client.metrics.as_dict()
    assert m["retries"] == 0 and m["connect_failures"] == 1 and m["failovers"] == 1 and m["act_failovers"] == 0
    client.close()


def test_no_failover_when_disabled_or_nowhere_to_go(fixture_servers):
    a, b = fixture_servers(2)
    client = PlannerClient([a.address, b.address], retry=FAST_RETRY, failover=False)
    with _on(client, a, seed=1) as ep:
        a.servicer.fail_next["Act"] = [UNAVAILABLE]
        with pytest.raises(errors.Unavailable):
            ep.act(np.zeros(3))
    client.close()
    client = PlannerClient([a.address, b.address], retry=FAST_RETRY)
    with _on(client, a, seed=1) as ep:
        b.stop()
        a.stop()
        with pytest.raises(errors.Unavailable):
            ep.act(np.zeros(3))
        assert ep.replica == a.address and ep.failovers == 0
    assert ep.end_decisions is None  # its replica is gone: nothing to end, no error
    client.close()


def test_async_failover(fixture_servers):
    from lmap_client.routing import episode_id_for

    a, b = fixture_servers(2)

    async def main():
        async with AsyncPlannerClient([a.address, b.address], retry=FAST_RETRY) as client:
            async with client.episode(episode_id=episode_id_for(client.ring, a.address), seed=4) as ep:
                await ep.act(np.zeros(3))
                a.stop()
                await ep.act(np.zeros(3))
                assert ep.replica == b.address and ep.failovers == 1 and ep.decisions == 2
                assert b.servicer.episodes[ep.id]["seed"] == 4
            assert ep.end_decisions == 2
            async with client.episode(episode_id=episode_id_for(client.ring, a.address), seed=4) as ep2:
                assert ep2.replica == b.address  # a is marked down
            return client.metrics.as_dict()

    m = asyncio.run(main())
    assert m["failovers"] == 1 and m["rerouted"] == 1 and m["marked_down"] == 1


def _closed_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_nothing_listening_fails_fast_naming_the_address():
    import time

    addr = f"127.0.0.1:{_closed_port()}"
    for call in (lambda c: c.get_model_info(), lambda c: c.start_episode(seed=1), lambda c: c.stream().start()):
        client = PlannerClient(addr)
        t0 = time.monotonic()
        with pytest.raises(errors.Unavailable) as ei:
            call(client)
        assert time.monotonic() - t0 < 2.0
        assert f"cannot connect to {addr}" in str(ei.value) and ei.value.replica == addr
        assert client.metrics.retries == 0 and client.metrics.connect_failures == 1
        client.close()

    async def main():
        async with AsyncPlannerClient(addr) as client:
            t0 = time.monotonic()
            with pytest.raises(errors.Unavailable) as ei:
                await client.get_model_info()
            assert time.monotonic() - t0 < 2.0 and f"cannot connect to {addr}" in str(ei.value)

    asyncio.run(main())


def test_a_listener_that_never_answers_fails_after_connect_timeout():
    import socket
    import time

    with socket.socket() as s:  # accepts TCP connections (the backlog) but never speaks HTTP/2
        s.bind(("127.0.0.1", 0))
        s.listen(8)
        addr = f"127.0.0.1:{s.getsockname()[1]}"
        client = PlannerClient(addr, connect_timeout_s=0.5)
        t0 = time.monotonic()
        with pytest.raises(errors.Unavailable) as ei:
            client.get_model_info()
        assert 0.4 < time.monotonic() - t0 < 2.0  # not gRPC's 20 s connect timeout
        assert f"cannot connect to {addr}: no gRPC server answered within 0.5 s" in str(ei.value)
        client.close()

        async def main():
            async with AsyncPlannerClient(addr, connect_timeout_s=0.5) as client:
                t0 = time.monotonic()
                with pytest.raises(errors.Unavailable, match="no gRPC server answered"):
                    await client.get_model_info()
                assert time.monotonic() - t0 < 2.0

        asyncio.run(main())


def test_a_server_that_was_up_gets_the_retries(fixture_server):
    import time

    client = PlannerClient(fixture_server.address, retry=FAST_RETRY)
    assert client.get_model_info().obs_dim == 3
    fixture_server.stop()
    with pytest.raises(errors.Unavailable) as ei:
        client.get_model_info()
    assert "cannot connect" not in str(ei.value)  # a plain UNAVAILABLE, after the retries
    assert client.metrics.retries == FAST_RETRY.max_attempts - 1 and client.health.is_down(fixture_server.address)
    # marked down: the next call checks the connection first and fails at once
    t0 = time.monotonic()
    with pytest.raises(errors.Unavailable, match="cannot connect"):
        client.get_model_info()
    assert time.monotonic() - t0 < 1.0 and client.metrics.retries == FAST_RETRY.max_attempts - 1
    client.close()
