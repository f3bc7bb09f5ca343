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
