"""Clients of the lmap planning service (``proto/lmap/v1/planner.proto``): sync and asyncio.

Sync::

    from lmap_client.client import PlannerClient
    with PlannerClient("localhost:50051") as client:          # or "a:50051,b:50051", token=..., root_cert=...
        info = client.get_model_info()
        with client.episode(seed=7, budget_ms=50, root_candidates=32) as ep:   # model="walker": one of several
            obs, _ = env.reset(seed=7)
            while True:
                action = ep.act(obs)                          # np.float32 [act_dim]
                ep.last.macro, ep.last.stats.iterations       # the full last response
                obs, r, term, trunc, _ = env.step(action)
                if term or trunc:
                    break

Models: a server with several models (``lmap-server --model-repository DIR``) needs each episode to name one:
``PlannerClient(..., model="walker")`` for every episode of the client, or ``episode(..., model="walker")`` for
one; ``get_model_info()`` then describes that model (with no model named, its ``models`` lists them all). The
episode's ``model`` and ``model_version`` say what it plans with; a reload of the model does not move it.

Async: ``AsyncPlannerClient`` has the same methods as coroutines and ``async with client.episode(...) as ep:
action = await ep.act(obs)``. Streams: ``client.stream()`` opens one ``ActStream`` (bound to one replica) whose
``start``/``act``/``end``/``episode`` mirror the unary calls.

Routing: with several addresses, episode ids are made client-side (uuid4 hex) and each episode goes to the
replica ``HashRing.node_for(episode_id)`` (``lmap_client.routing``); every call of that episode goes there.

Connecting: a replica this client has not reached yet (or one it marked down) is first checked to connect,
for at most ``connect_timeout_s`` (2 s): connection refused fails at once, with no retries, and no answer
within the time fails then, both as ``Unavailable("cannot connect to ADDRESS: ...")``. A replica that has
answered before gets the retries below.

Retries (``RetryPolicy``; only statuses in ``retry.codes``, UNAVAILABLE by default, with exponential backoff):
- GetModelInfo: read-only, retried.
- StartEpisode with a client-chosen id: retried. If a retry meets ALREADY_EXISTS, an earlier attempt did open
  the episode but its answer was lost; since no Act has run, the client ends that episode and starts it again
  (same id, seed and settings, so the same tree). With a server-chosen id it is never retried (a lost answer
  would leak a session on the server until its idle TTL).
- EndEpisode: retried; NOT_FOUND on a retry counts as success (an earlier attempt ended it).
- Act and ActStream: never retried. An Act that failed in transit may have run: it advanced the episode's
  decision counter, RNG and warm tree, so resending it would plan a different decision than the caller asked
  for. The caller decides (usually: end the episode and count it as failed), unless failover applies.

Failover (``failover=True``, the default; episodes of ``client.episode()``, not of streams): when an Act of an
episode fails with UNAVAILABLE, or its StartEpisode does once the retries gave up (at once for a replica that
refuses connections), the episode moves to the next replica of the ring (``HashRing.next_node``: the next
distinct replica clockwise, skipping replicas marked down): StartEpisode there with the same id, seed,
default budget and (all) settings, then the same observation again; the answer is the decision the caller
gets. The warm tree is lost, the episode is not (``ep.replica`` is where it lives now, ``ep.decisions`` keeps
counting). A replica that fails is marked down for ``down_s`` seconds (``routing.ReplicaHealth``): new episodes
start on the next replica and open episodes on it move at their next Act without waiting on it; afterwards its
next call probes it. Each move counts in ``client.metrics`` (``failovers``, ``act_failovers`` for the moves
mid-episode, and ``failover_stall_s``: the time from the start of the failed call to the new replica's answer)
and on the episode (``ep.failovers``, ``ep.failover_stalls_s``, ``ep.failover_calls``). An EndEpisode that
finds the replica unavailable returns None (the session went with the replica, or ends at its idle TTL).

Errors are the typed exceptions of ``lmap_client.errors`` (re-exported here).
"""

from __future__ import annotations

import asyncio
import queue
import random
import threading
import time
from collections.abc import Awaitable, Callable, Generator, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Self, TypeVar

import grpc
import grpc.aio
import numpy as np
import numpy.typing as npt

from .errors import (  # noqa: F401  (re-exported)
    Aborted,
    Cancelled,
    DeadlineExceeded,
    EpisodeBusy,
    EpisodeExists,
    EpisodeNotFound,
    FailedPrecondition,
    InvalidArgument,
    LmapError,
    OutOfRange,
    PermissionDenied,
    ResourceExhausted,
    ServerError,
    Unauthenticated,
    Unavailable,
    Unimplemented,
    from_rpc_error,
    make_error,
)
from .routing import DEFAULT_VNODES, HashRing, ReplicaHealth, episode_id_for, new_episode_id
from .stubs import pb, pb_grpc

SETTINGS_FIELDS: dict[str, Any] = {f.name: f for f in pb.PlannerSettings.DESCRIPTOR.fields}
_RETRY = object()

# What ``act`` accepts as an observation: anything numpy turns into [obs_dim] floats.
Observation = npt.ArrayLike
# A ``recover`` hook of ``_call``: given the error and the attempt number, a response to return, ``_RETRY``, or
# None (raise the error).
_Recover = Callable[["LmapError", int], Any]
_T = TypeVar("_T")
# Channel states that end a connection check: "ready", or "failed" (refused, TLS failure, unresolvable name).
_SETTLED = {grpc.ChannelConnectivity.READY: "ready", grpc.ChannelConnectivity.TRANSIENT_FAILURE: "failed",
            grpc.ChannelConnectivity.SHUTDOWN: "failed"}
_CONNECTIVITY = {c.value[0]: c for c in grpc.ChannelConnectivity}
# Reconnection attempts of a channel to a lost replica back off to at most this (gRPC's default: 120 s), so
# that a replica that is back is found by the probe after its down time.
MAX_RECONNECT_BACKOFF_MS = 5000


@dataclass(frozen=True)
class RetryPolicy:
    """Retries of the idempotent calls: up to max_attempts in all, backoff initial * multiplier^k (+-50% jitter)."""

    max_attempts: int = 4
    initial_backoff_s: float = 0.05
    max_backoff_s: float = 1.0
    multiplier: float = 2.0
    codes: frozenset[grpc.StatusCode] = frozenset({grpc.StatusCode.UNAVAILABLE})

    def backoff(self, attempt: int) -> float:
        base = min(self.max_backoff_s, self.initial_backoff_s * self.multiplier ** (attempt - 1))
        return base * random.uniform(0.5, 1.5)


NO_RETRY = RetryPolicy(max_attempts=1)


@dataclass
class ClientMetrics:
    """Counters of one client (in this process; ``client.metrics``, ``as_dict()`` for a snapshot). Thread-safe."""

    calls: int = 0  # RPC attempts, every try of every unary call
    retries: int = 0  # attempts after the first, made by the RetryPolicy
    connect_failures: int = 0  # replicas found unreachable at first contact or at a probe (no retries made)
    marked_down: int = 0  # times a replica was marked down
    rerouted: int = 0  # episodes started off their ring owner because it was marked down (no failed call)
    failovers: int = 0  # episodes moved to another replica after their replica failed (or was marked down)
    act_failovers: int = 0  # of those, the ones moved at an Act, mid-episode (their warm tree was lost)
    failover_stall_s: list[float] = field(default_factory=list)  # per failover: failed call's start -> answer
    failover_calls: list[str] = field(default_factory=list)  # per failover: "StartEpisode" or "Act"
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            setattr(self, name, getattr(self, name) + n)

    def failover(self, call: str, stall_s: float) -> None:
        with self._lock:
            self.failovers += 1
            self.act_failovers += call == "Act"
            self.failover_stall_s.append(stall_s)
            self.failover_calls.append(call)

    def as_dict(self) -> dict[str, Any]:
        with self._lock:
            return {"calls": self.calls, "retries": self.retries, "connect_failures": self.connect_failures,
                    "marked_down": self.marked_down, "rerouted": self.rerouted, "failovers": self.failovers,
                    "act_failovers": self.act_failovers, "failover_stall_s": list(self.failover_stall_s),
                    "failover_calls": list(self.failover_calls)}


@dataclass(frozen=True)
class _Op:
    """One I/O step of a plan (``_Base._start_plan``, ``_Base._act_plan``), run by the sync or async driver:
    check that a replica connects (-> bool), or StartEpisode / EndEpisode / Act there (-> the response)."""

    kind: Literal["check", "start", "end", "act"]
    replica: str
    request: Any = None
    timeout: float | None = None


@dataclass
class ActResult:
    """One decision: the first action, the whole macro, the search stats and the timings."""

    action: npt.NDArray[np.float32]  # [act_dim], raw units
    macro: npt.NDArray[np.float32]  # [macro_len, act_dim]
    code: int
    expected_return: float
    stats: pb.SearchStats
    queue_seconds: float
    search_seconds: float
    decision: int
    latency_s: float  # client-measured wall time of the call
    episode_id: str = ""
    replica: str = ""
    response: pb.ActResponse | None = field(default=None, repr=False)  # the raw response

    @classmethod
    def from_pb(cls, resp: pb.ActResponse, latency_s: float, episode_id: str = "", replica: str = "") -> ActResult:
        action = np.asarray(resp.action, dtype=np.float32)
        macro = np.asarray(resp.macro_actions, dtype=np.float32)
        act_dim = action.size
        macro = macro.reshape(-1, act_dim) if act_dim and macro.size % act_dim == 0 else macro.reshape(1, -1)
        return cls(action, macro, int(resp.code), float(resp.expected_return), resp.stats, float(resp.queue_seconds),
                   float(resp.search_seconds), int(resp.decision), latency_s, episode_id, replica, resp)

    def stats_dict(self) -> dict[str, Any]:
        return message_dict(self.stats)


def message_dict(msg: Any) -> dict[str, Any]:
    """A flat dict of a message's fields (nested messages as dicts; unset optional fields left out)."""
    out: dict[str, Any] = {}
    for f in msg.DESCRIPTOR.fields:
        repeated = f.is_repeated if hasattr(f, "is_repeated") else f.label == f.LABEL_REPEATED
        if not repeated and f.has_presence and f.message_type is None and not msg.HasField(f.name):
            continue
        value = getattr(msg, f.name)
        if repeated:
            value = [message_dict(v) for v in value] if f.message_type is not None else list(value)
        elif f.message_type is not None:
            value = message_dict(value)
        out[f.name] = value
    return out


def settings_message(overrides: dict[str, Any] | None) -> pb.PlannerSettings:
    """pb.PlannerSettings from keyword overrides; ValueError on an unknown name (before any RPC)."""
    msg = pb.PlannerSettings()
    for key, value in (overrides or {}).items():
        if key not in SETTINGS_FIELDS:
            raise ValueError(f"unknown planner override {key!r}; known: {', '.join(SETTINGS_FIELDS)}")
        if value is not None:
            setattr(msg, key, value)
    return msg


def parse_override(text: str) -> tuple[str, Any]:
    """'root_candidates=64' -> ('root_candidates', 64), typed by the PlannerSettings field."""
    key, sep, raw = text.partition("=")
    key = key.strip().replace("-", "_")
    if not sep or key not in SETTINGS_FIELDS:
        raise ValueError(f"override {text!r}: expected NAME=VALUE with NAME one of {', '.join(SETTINGS_FIELDS)}")
    f = SETTINGS_FIELDS[key]
    raw = raw.strip()
    if f.type == f.TYPE_BOOL:
        if raw.lower() not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
            raise ValueError(f"override {key}: {raw!r} is not a boolean")
        return key, raw.lower() in ("1", "true", "yes", "on")
    if f.type in (f.TYPE_FLOAT, f.TYPE_DOUBLE):
        return key, float(raw)
    if f.type == f.TYPE_STRING:
        return key, raw
    return key, int(raw)


def _observation(obs: Observation) -> list[float]:
    values: list[float] = np.asarray(obs, dtype=np.float32).ravel().tolist()
    return values


def split_servers(servers: str | Sequence[str]) -> list[str]:
    if isinstance(servers, str):
        servers = servers.split(",")
    out = [s.strip() for s in servers if s and s.strip()]
    if not out:
        raise ValueError("no server address given")
    return list(dict.fromkeys(out))


def _target(address: str) -> tuple[str, bool | None]:
    """'https://h:p' -> ('h:p', True); 'http://h:p' or 'grpc://h:p' -> ('h:p', False); else (address, None)."""
    for prefix, tls in (("https://", True), ("grpcs://", True), ("http://", False), ("grpc://", False)):
        if address.startswith(prefix):
            return address[len(prefix):].rstrip("/"), tls
    return address, None


class _Base:
    """What the sync and async clients share: addresses, ring, credentials, metadata and request building."""

    def __init__(self, servers: str | Sequence[str], *, token: str | None = None, root_cert: str | Path | None = None,
                 tls: bool | None = None, retry: RetryPolicy | None = None, timeout_s: float = 30.0,
                 act_timeout_slack_s: float = 10.0, client_episode_ids: bool = True, vnodes: int = DEFAULT_VNODES,
                 metadata: Iterable[tuple[str, str]] = (), channel_options: Sequence[tuple[str, Any]] = (),
                 connect_timeout_s: float = 2.0, failover: bool = True, down_s: float = 5.0,
                 model: str = "") -> None:
        self.replicas = split_servers(servers)
        self.model = model
        self.ring = HashRing(self.replicas, vnodes)
        self.retry = retry if retry is not None else RetryPolicy()
        self.timeout_s = timeout_s
        self.act_timeout_slack_s = act_timeout_slack_s
        self.connect_timeout_s = connect_timeout_s
        self.failover = failover
        self.health = ReplicaHealth(down_s)
        self.metrics = ClientMetrics()
        if not client_episode_ids and len(self.replicas) > 1:
            raise ValueError("routing over several servers needs client-side episode ids")
        self.client_episode_ids = client_episode_ids
        self.metadata: tuple[tuple[str, str], ...] = tuple(metadata)
        if token:
            self.metadata += (("authorization", f"Bearer {token}"),)
        self._root_cert = Path(root_cert).read_bytes() if root_cert else None
        self._tls = tls
        self._options = list(channel_options)
        if not any(k == "grpc.max_reconnect_backoff_ms" for k, _ in self._options):
            self._options.append(("grpc.max_reconnect_backoff_ms", MAX_RECONNECT_BACKOFF_MS))
        self._channels: dict[str, Any] = {}
        self._stubs: dict[str, Any] = {}

    def _credentials(self, address: str) -> tuple[str, grpc.ChannelCredentials | None]:
        target, scheme_tls = _target(address)
        tls = self._tls if self._tls is not None else (scheme_tls or self._root_cert is not None)
        creds = grpc.ssl_channel_credentials(root_certificates=self._root_cert) if tls else None
        return target, creds

    def replica_for(self, episode_id: str) -> str:
        return self.ring.node_for(episode_id)

    def _start_request(self, episode_id: str | None, seed: int | None, budget_ms: int | None,
                       overrides: dict[str, Any]) -> pb.StartEpisodeRequest:
        if episode_id is None:
            episode_id = new_episode_id() if self.client_episode_ids else ""
        if not episode_id and len(self.replicas) > 1:
            raise ValueError("routing over several servers needs a client-chosen episode id")
        # ``model`` is the one keyword of the start calls that is not a planner setting.
        overrides = dict(overrides)
        model = str(overrides.pop("model", None) or self.model)
        req = pb.StartEpisodeRequest(episode_id=episode_id, overrides=settings_message(overrides), model=model)
        if seed is not None:
            req.seed = int(seed)
        if budget_ms is not None:
            req.default_budget_ms = int(budget_ms)
        return req

    @staticmethod
    def _restart_request(ep: Episode) -> pb.StartEpisodeRequest:
        """StartEpisode of ``ep`` elsewhere: its id, seed, default budget and every setting it had."""
        req = pb.StartEpisodeRequest(episode_id=ep.id, seed=ep.seed, default_budget_ms=ep.default_budget_ms,
                                     model=ep.model)
        req.overrides.CopyFrom(ep.settings)
        return req

    @staticmethod
    def _act_request(episode_id: str, obs: Observation, budget_ms: int | None, max_iterations: int | None,
                     execute_actions: int | None) -> pb.ActRequest:
        req = pb.ActRequest(episode_id=episode_id, observation=_observation(obs))
        if budget_ms is not None:
            req.budget_ms = int(budget_ms)
        if max_iterations is not None:
            req.max_iterations = int(max_iterations)
        if execute_actions is not None:
            req.execute_actions = int(execute_actions)
        return req

    def _act_timeout(self, budget_ms: int | None, timeout: float | None) -> float:
        if timeout is not None:
            return timeout
        if budget_ms:
            return budget_ms / 1000.0 + self.act_timeout_slack_s
        return self.timeout_s

    @staticmethod
    def _started_exists(err: LmapError, attempt: int) -> bool:
        return isinstance(err, EpisodeExists) and attempt > 1

    @staticmethod
    def _ended_already(err: LmapError, attempt: int) -> bool:
        return isinstance(err, EpisodeNotFound) and attempt > 1 and err.reason in ("ended", "unknown", "")

    # ----------------------------------------------- reaching replicas and failover: the logic of both clients

    def _mark_down(self, replica: str) -> None:
        self.health.mark_down(replica)
        self.metrics.add("marked_down")

    def _note_check(self, replica: str, state: str) -> bool:
        """Record a connection check ("ready", "failed" or "timeout"): True when ready, else mark it down."""
        if state == "ready":
            self.health.mark_up(replica)
            return True
        self.metrics.add("connect_failures")
        self._mark_down(replica)
        return False

    def _check_before_call(self, replica: str, method: str, state: str) -> bool:
        """The connection check before a call: True when the call is to be made once and not retried (the
        replica refused: that one attempt brings gRPC's reason); raises if nothing answered in time."""
        if self._note_check(replica, state):
            return False
        if state == "timeout":
            raise Unavailable(grpc.StatusCode.UNAVAILABLE, f"cannot connect to {replica}: no gRPC server answered "
                              f"within {self.connect_timeout_s:g} s", replica=replica, method=method)
        return True

    def _failed(self, err: LmapError, replica: str, *, unreachable: bool, retried: bool) -> LmapError:
        """The error a call raises: UNAVAILABLE from an unreachable replica names it; retries that gave up on
        UNAVAILABLE mark the replica down."""
        if err.code != grpc.StatusCode.UNAVAILABLE:
            return err
        if unreachable:
            return Unavailable(err.code, f"cannot connect to {replica}: {err.message}", err.field, err.reason, replica,
                               err.method)
        if retried:
            self._mark_down(replica)
        return err

    def _takeover(self, episode_id: str, after: str, tried: set[str]) -> str | None:
        """Where an episode goes when ``after`` failed: the next replica of the ring not yet tried and not marked
        down (one marked down only if no other is left: its check is quick); None without failover."""
        if not self.failover or not episode_id or len(self.replicas) == 1:
            return None
        return (self.ring.next_node(episode_id, after, tried | self.health.down())
                or self.ring.next_node(episode_id, after, tried))

    def _start_plan(self, req: pb.StartEpisodeRequest, timeout: float
                    ) -> Generator[_Op, Any, tuple[pb.StartEpisodeResponse, str, list[float]]]:
        """StartEpisode on the episode's replica (the next one up if its owner is marked down), moving on to
        the next replica while they are unavailable. -> (response, replica, [stall] if it moved, else [])."""
        eid = req.episode_id
        owner = self.replica_for(eid) if eid else self.replicas[0]
        replica = self.ring.node_for(eid, self.health.down()) if eid and self.failover else owner
        if replica != owner:
            self.metrics.add("rerouted")
        t0 = time.perf_counter()
        tried = {replica}
        while True:
            try:
                resp = yield _Op("start", replica, req, timeout)
            except Unavailable:
                target = self._takeover(eid, replica, tried)
                if target is None:
                    raise
                tried.add(target)
                replica = target
                continue
            stalls = [time.perf_counter() - t0] if len(tried) > 1 else []
            for stall in stalls:
                self.metrics.failover("StartEpisode", stall)
            return resp, replica, stalls

    def _act_plan(self, ep: Episode, req: pb.ActRequest, timeout: float) -> Generator[_Op, Any, ActResult]:
        """An Act of ``ep`` on its replica; if that is unavailable (or marked down), the episode moves: started
        on the next replica with its id, seed and settings, and the same observation sent there."""
        t0 = time.perf_counter()
        replica = ep.replica
        error: LmapError | None = None
        if not (self.health.is_down(replica) and self._takeover(ep.id, replica, {replica})):
            try:
                resp = yield _Op("act", replica, req, timeout)
                return ActResult.from_pb(resp, time.perf_counter() - t0, ep.id, replica)
            except Unavailable as e:
                if self._takeover(ep.id, replica, {replica}) is None:
                    raise
                error = e
                yield _Op("check", replica)  # is it down (marked so), or was only this answer lost?
        tried, after = {replica}, replica
        while (target := self._takeover(ep.id, after, tried)) is not None:
            tried.add(target)
            after = target
            started: pb.StartEpisodeResponse | None = None
            try:
                started = yield from self._restart_plan(target, ep)
                resp = yield _Op("act", target, req, timeout)
            except Unavailable as e:
                error = e
                if started is not None:  # (a failed StartEpisode has marked it down already)
                    yield _Op("check", target)
                continue
            stall = time.perf_counter() - t0
            ep._moved(target, started, stall)
            self.metrics.failover("Act", stall)
            return ActResult.from_pb(resp, stall, ep.id, target)
        raise error or Unavailable(grpc.StatusCode.UNAVAILABLE, f"{replica} is marked down and no other replica "
                                   "is left", replica=replica, method="Act")

    def _restart_plan(self, replica: str, ep: Episode) -> Generator[_Op, Any, pb.StartEpisodeResponse]:
        req = self._restart_request(ep)
        try:
            resp: pb.StartEpisodeResponse = yield _Op("start", replica, req, self.timeout_s)
        except EpisodeExists:  # an earlier incarnation of this episode, left there when it moved away
            yield _Op("end", replica, pb.EndEpisodeRequest(episode_id=ep.id), self.timeout_s)
            resp = yield _Op("start", replica, req, self.timeout_s)
        return resp


# ----------------------------------------------------------------------------------------------------------- sync


class PlannerClient(_Base):
    """Sync client over one or several replicas (``"host:port"``, ``"a:1,b:2"`` or a list). See the module doc.

    token: bearer token sent as ``authorization: Bearer <token>``; root_cert: PEM file of the CA to trust (turns
    TLS on); tls: force TLS on/off (``https://`` addresses turn it on); retry: ``RetryPolicy`` of the idempotent
    calls (``NO_RETRY`` to disable); timeout_s: deadline of the non-Act calls; Acts get their budget plus
    act_timeout_slack_s. Thread-safe (channels are shared); not fork-safe: build one per process.
    """

    def __init__(self, servers: str | Sequence[str], **kwargs: Any) -> None:
        super().__init__(servers, **kwargs)
        self._stub_lock = threading.Lock()

    def _stub(self, replica: str) -> Any:
        stub = self._stubs.get(replica)
        if stub is None:
            with self._stub_lock:  # one channel per replica even when threads share the client
                stub = self._stubs.get(replica)
                if stub is None:
                    target, creds = self._credentials(replica)
                    ch = (grpc.secure_channel(target, creds, options=self._options) if creds
                          else grpc.insecure_channel(target, options=self._options))
                    self._channels[replica] = ch
                    stub = self._stubs[replica] = pb_grpc.PlannerStub(ch)
        return stub

    def _wait_connected(self, replica: str) -> str:
        """Connect the replica's channel: "ready", "failed" (refused, TLS, name) or "timeout" (connect_timeout_s)."""
        self._stub(replica)
        # The channel's core object: the calls grpc's own Channel.subscribe polls with, here in this thread
        # (subscribe's polling thread outlives its callbacks and fails if the channel is closed meanwhile).
        core = self._channels[replica]._channel
        deadline = time.monotonic() + self.connect_timeout_s
        state = _CONNECTIVITY[core.check_connectivity_state(True)]
        while state not in _SETTLED:
            left = deadline - time.monotonic()
            if left <= 0:
                return "timeout"
            core.watch_connectivity_state(state.value[0], time.time() + min(left, 0.25))
            state = _CONNECTIVITY[core.check_connectivity_state(True)]
        return _SETTLED[state]

    def _precheck(self, replica: str, method: str) -> bool:
        """Before a call: the connection check if ``replica`` needs one (see ``_Base._check_before_call``)."""
        return self.health.needs_check(replica) and self._check_before_call(replica, method,
                                                                             self._wait_connected(replica))

    def _call(self, replica: str, method: str, request: Any, *, timeout: float | None, retry: bool,
              recover: _Recover | None = None) -> Any:
        unreachable = self._precheck(replica, method)
        retry = retry and not unreachable
        attempt = 0
        while True:
            attempt += 1
            self.metrics.add("calls")
            try:
                out = getattr(self._stub(replica), method)(request, timeout=timeout, metadata=self.metadata)
            except grpc.RpcError as e:
                err = from_rpc_error(e, replica, method)
            else:
                if unreachable:
                    self.health.mark_up(replica)
                return out
            if retry and attempt < self.retry.max_attempts:
                if err.code in self.retry.codes:
                    self.metrics.add("retries")
                    time.sleep(self.retry.backoff(attempt))
                    continue
                if recover is not None:
                    out = recover(err, attempt)
                    if out is _RETRY:
                        continue
                    if out is not None:
                        return out
            raise self._failed(err, replica, unreachable=unreachable, retried=retry)

    def _drive(self, plan: Generator[_Op, Any, _T]) -> _T:
        """Run a plan of ``_Base`` (its steps here, synchronously): each step's answer or error goes back to it."""
        value: Any = None
        error: LmapError | None = None
        while True:
            try:
                op = plan.throw(error) if error is not None else plan.send(value)
            except StopIteration as stop:
                result: _T = stop.value
                return result
            value, error = None, None
            try:
                value = self._run(op)
            except LmapError as e:
                error = e

    def _run(self, op: _Op) -> Any:
        if op.kind == "check":
            return self._note_check(op.replica, self._wait_connected(op.replica))
        if op.kind == "start":
            return self._start_on(op.replica, op.request, op.timeout)
        if op.kind == "end":
            return self.end_episode(op.request.episode_id, replica=op.replica, timeout=op.timeout)
        return self._call(op.replica, "Act", op.request, timeout=op.timeout, retry=False)

    def _start_on(self, replica: str, req: pb.StartEpisodeRequest, timeout: float | None) -> pb.StartEpisodeResponse:
        def recover(err: LmapError, attempt: int) -> object:
            if self._started_exists(err, attempt):
                self.end_episode(req.episode_id, replica=replica)
                return _RETRY
            return None

        return self._call(replica, "StartEpisode", req, timeout=timeout or self.timeout_s,
                          retry=bool(req.episode_id), recover=recover)

    def get_model_info(self, replica: str | None = None, timeout: float | None = None) -> pb.ModelInfo:
        """pb.ModelInfo of one replica (the first by default). Retried."""
        return self._call(replica or self.replicas[0], "GetModelInfo", pb.GetModelInfoRequest(model=self.model),
                          timeout=timeout or self.timeout_s, retry=True)

    def get_model_infos(self) -> dict[str, pb.ModelInfo]:
        """pb.ModelInfo of every replica, by address."""
        return {r: self.get_model_info(r) for r in self.replicas}

    def start_episode(self, episode_id: str | None = None, seed: int | None = None, budget_ms: int | None = None,
                      timeout: float | None = None, **overrides: Any) -> tuple[pb.StartEpisodeResponse, str]:
        """(pb.StartEpisodeResponse, replica). episode_id None: a client-side uuid (or the server's, see
        client_episode_ids); "" asks the server to pick (one replica only). budget_ms: the episode's default.
        With failover, an unavailable replica hands the episode to the next one (the replica says which)."""
        resp, replica, _ = self._drive(self._start_plan(self._start_request(episode_id, seed, budget_ms, overrides),
                                                        timeout or self.timeout_s))
        return resp, replica

    def act(self, episode_id: str, obs: Observation, budget_ms: int | None = None, max_iterations: int | None = None,
            execute_actions: int | None = None, timeout: float | None = None, replica: str | None = None) -> ActResult:
        """One decision for an open episode. Never retried."""
        replica = replica or self.replica_for(episode_id)
        req = self._act_request(episode_id, obs, budget_ms, max_iterations, execute_actions)
        t0 = time.perf_counter()
        resp = self._call(replica, "Act", req, timeout=self._act_timeout(budget_ms, timeout), retry=False)
        return ActResult.from_pb(resp, time.perf_counter() - t0, episode_id, replica)

    def end_episode(self, episode_id: str, replica: str | None = None, timeout: float | None = None) -> int:
        """Close an episode; the number of decisions it made (0 if a retry found it already ended). Retried."""
        replica = replica or self.replica_for(episode_id)
        resp = self._call(replica, "EndEpisode", pb.EndEpisodeRequest(episode_id=episode_id),
                          timeout=timeout or self.timeout_s, retry=True,
                          recover=lambda err, a: pb.EndEpisodeResponse() if self._ended_already(err, a) else None)
        return int(resp.decisions)

    def episode(self, seed: int | None = None, budget_ms: int | None = None, *, episode_id: str | None = None,
                max_iterations: int | None = None, execute_actions: int | None = None, **overrides: Any) -> Episode:
        """Start an episode; use as ``with client.episode(...) as ep: ep.act(obs)`` (ended on exit). Its Acts
        fail over (see the module doc)."""
        resp, replica, stalls = self._drive(self._start_plan(
            self._start_request(episode_id, seed, budget_ms, overrides), self.timeout_s))
        return Episode(self, resp, replica, max_iterations=max_iterations, execute_actions=execute_actions,
                       failover_stalls_s=stalls)

    def _episode_act(self, ep: Episode, req: pb.ActRequest, timeout: float) -> ActResult:
        return self._drive(self._act_plan(ep, req, timeout))

    def stream(self, replica: str | None = None) -> ActStream:
        """An ActStream on one replica (the first by default)."""
        return ActStream(self, replica or self.replicas[0])

    def close(self) -> None:
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()
        self._stubs.clear()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __getstate__(self) -> dict[str, Any]:  # picklable (for farm workers): channels are rebuilt lazily
        state = self.__dict__.copy()
        state["_channels"], state["_stubs"] = {}, {}
        state["health"] = self.health.down_s  # a copy starts knowing no replica, with zero counters
        del state["_stub_lock"], state["metrics"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.health = ReplicaHealth(state["health"])
        self.metrics = ClientMetrics()
        self._stub_lock = threading.Lock()


class Episode:
    """An open episode: ``act(obs) -> action``; ``last`` is the last ActResult. Ends on ``close()`` / ``with`` exit.

    id, seed, settings (pb.PlannerSettings, all set), default_budget_ms: what StartEpisode answered; replica: the
    server it lives on (the one it moved to after a failover); decisions: Acts answered so far (over all its
    replicas); failovers, failover_stalls_s, failover_calls: how often it moved, the stall of each move (seconds
    from the start of the call that failed to the new replica's answer) and the call that moved it
    ("StartEpisode" or "Act"); results: every ActResult if keep_results is set.
    """

    def __init__(self, backend: PlannerClient | ActStream | AsyncPlannerClient | AsyncActStream,
                 start_response: pb.StartEpisodeResponse, replica: str, *, max_iterations: int | None = None,
                 execute_actions: int | None = None, keep_results: bool = False,
                 failover_stalls_s: Sequence[float] = ()) -> None:
        # The sync backends for Episode, the async ones for AsyncEpisode.
        self._backend: Any = backend
        self.start_response = start_response
        self.id: str = start_response.episode_id
        self.seed: int = int(start_response.seed)
        self.default_budget_ms: int = int(start_response.default_budget_ms)
        self.settings: pb.PlannerSettings = start_response.settings
        # The served model and version it plans with (a server reload does not move it).
        self.model: str = start_response.model
        self.model_version: str = start_response.model_version
        self.replica = replica
        self.max_iterations = max_iterations
        self.execute_actions = execute_actions
        self.last: ActResult | None = None
        self.decisions = 0
        self.closed = False
        self.end_decisions: int | None = None
        self.results: list[ActResult] | None = [] if keep_results else None
        self.failover_stalls_s: list[float] = list(failover_stalls_s)  # StartEpisode's move, if it moved
        self.failover_calls: list[str] = ["StartEpisode"] * len(self.failover_stalls_s)
        self._decision_base = 0  # decisions made on the replicas it left

    @property
    def failovers(self) -> int:
        return len(self.failover_stalls_s)

    def _moved(self, replica: str, start_response: pb.StartEpisodeResponse, stall_s: float) -> None:
        self.replica = replica
        self.settings = start_response.settings
        self._decision_base = self.decisions
        self.failover_stalls_s.append(stall_s)
        self.failover_calls.append("Act")

    def _args(self, budget_ms: int | None, max_iterations: int | None,
              execute_actions: int | None) -> tuple[int | None, int | None, int | None]:
        return (budget_ms if budget_ms is not None else (self.default_budget_ms or None),
                max_iterations if max_iterations is not None else self.max_iterations,
                execute_actions if execute_actions is not None else self.execute_actions)

    def _record(self, result: ActResult) -> npt.NDArray[np.float32]:
        if result.decision:
            result.decision += self._decision_base  # the server counts from 1 again after a failover
        self.last = result
        self.decisions = result.decision or self.decisions + 1
        if self.results is not None:
            self.results.append(result)
        return result.action

    def act(self, obs: Observation, *, budget_ms: int | None = None, max_iterations: int | None = None,
            execute_actions: int | None = None, timeout: float | None = None) -> npt.NDArray[np.float32]:
        if self.closed:
            raise RuntimeError(f"episode {self.id} is closed")
        budget_ms, max_iterations, execute_actions = self._args(budget_ms, max_iterations, execute_actions)
        budget_for_timeout = budget_ms
        # The episode's default budget applies server-side; send a budget only when the caller set one.
        sent_budget = budget_ms if budget_ms != (self.default_budget_ms or None) else None
        timeout = timeout if timeout is not None else self._backend_timeout(budget_for_timeout)
        if isinstance(self._backend, PlannerClient):  # a client: the Act may fail over
            req = self._backend._act_request(self.id, obs, sent_budget, max_iterations, execute_actions)
            return self._record(self._backend._episode_act(self, req, timeout))
        result = self._backend.act(self.id, obs, budget_ms=sent_budget, max_iterations=max_iterations,
                                   execute_actions=execute_actions, timeout=timeout, replica=self.replica)
        return self._record(result)

    def _backend_timeout(self, budget_ms: int | None) -> float:
        client = getattr(self._backend, "client", self._backend)
        timeout: float = client._act_timeout(budget_ms, None)
        return timeout

    def close(self) -> int | None:
        """End the episode on the server (once); its decision count, None if the server no longer had it (or,
        with failover, its replica is unavailable: the session went with it)."""
        if self.closed:
            return self.end_decisions
        self.closed = True
        try:
            self._ended(self._backend.end_episode(self.id, replica=self.replica))
        except (EpisodeNotFound, Unavailable) as e:
            self._end_failed(e)
        return self.end_decisions

    def _ended(self, decisions: int) -> None:
        self.end_decisions = self._decision_base + decisions

    def _end_failed(self, err: LmapError) -> None:
        if isinstance(err, Unavailable) and not getattr(self._backend, "failover", False):
            raise err
        self.end_decisions = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        try:
            self.close()
        except LmapError:
            if exc_type is None:
                raise  # a failing EndEpisode must not hide the exception that ended the block


_END = object()


class ActStream:
    """One ActStream call bound to one replica: ``start``/``act``/``end`` as on the client, one request at a time
    (responses are matched by request_id). Errors answer their request as typed exceptions; the stream stays
    open. Not retried. Use ``with client.stream() as s: with s.episode(...) as ep: ...``."""

    def __init__(self, client: PlannerClient, replica: str) -> None:
        self.client = client
        self.replica = replica
        self._requests: queue.Queue[Any] = queue.Queue()
        self._lock = threading.Lock()
        self._next_id = 0
        self._responses = client._stub(replica).ActStream(iter(self._requests.get, _END), metadata=client.metadata)
        self.closed = False

    def _roundtrip(self, kind: str, msg: Any) -> pb.StreamResponse:
        with self._lock:
            if self.closed:
                raise RuntimeError("stream is closed")
            unreachable = False
            if self._next_id == 0:
                try:
                    unreachable = self.client._precheck(self.replica, "ActStream")
                except Unavailable:
                    self.closed = True
                    self._responses.cancel()
                    raise
            self._next_id += 1
            rid = self._next_id
            self._requests.put(pb.StreamRequest(request_id=rid, **{kind: msg}))
            try:
                resp = next(self._responses)
            except StopIteration:
                self.closed = True
                raise Unavailable(grpc.StatusCode.UNAVAILABLE, "stream ended by the server", replica=self.replica,
                                  method="ActStream") from None
            except grpc.RpcError as e:
                self.closed = True
                raise self.client._failed(from_rpc_error(e, self.replica, "ActStream"), self.replica,
                                          unreachable=unreachable, retried=False) from None
        return _stream_result(resp, rid, self.replica)

    def start(self, episode_id: str | None = None, seed: int | None = None, budget_ms: int | None = None,
              **overrides: Any) -> pb.StartEpisodeResponse:
        """pb.StartEpisodeResponse. With several replicas a fresh id is drawn that routes to this stream's one."""
        if episode_id is None and len(self.client.replicas) > 1:
            episode_id = episode_id_for(self.client.ring, self.replica)
        req = self.client._start_request(episode_id, seed, budget_ms, overrides)
        return self._roundtrip("start", req).started

    def act(self, episode_id: str, obs: Observation, budget_ms: int | None = None, max_iterations: int | None = None,
            execute_actions: int | None = None, timeout: float | None = None, replica: str | None = None) -> ActResult:
        """One decision over the stream (``timeout`` and ``replica`` are accepted for Episode and ignored)."""
        req = self.client._act_request(episode_id, obs, budget_ms, max_iterations, execute_actions)
        t0 = time.perf_counter()
        resp = self._roundtrip("act", req)
        return ActResult.from_pb(resp.action, time.perf_counter() - t0, episode_id, self.replica)

    def end_episode(self, episode_id: str, replica: str | None = None) -> int:
        return int(self._roundtrip("end", pb.EndEpisodeRequest(episode_id=episode_id)).ended.decisions)

    end = end_episode

    def episode(self, seed: int | None = None, budget_ms: int | None = None, *, episode_id: str | None = None,
                max_iterations: int | None = None, execute_actions: int | None = None, **overrides: Any) -> Episode:
        resp = self.start(episode_id, seed, budget_ms, **overrides)
        return Episode(self, resp, self.replica, max_iterations=max_iterations, execute_actions=execute_actions)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._requests.put(_END)
            try:
                for _ in self._responses:  # drain until the server closes its side
                    pass
            except grpc.RpcError:
                pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _stream_result(resp: pb.StreamResponse, rid: int, replica: str) -> pb.StreamResponse:
    if resp.request_id != rid:
        raise ServerError(grpc.StatusCode.INTERNAL, f"stream answered request {resp.request_id}, expected {rid}",
                          replica=replica, method="ActStream")
    if resp.WhichOneof("response") == "error":
        e = resp.error
        raise make_error(e.code, e.message, e.field, e.reason, replica, "ActStream")
    return resp


# ---------------------------------------------------------------------------------------------------------- async


class AsyncPlannerClient(_Base):
    """The asyncio (grpc.aio) twin of PlannerClient; create and use it inside one running event loop."""

    def _stub(self, replica: str) -> Any:
        stub = self._stubs.get(replica)
        if stub is None:
            target, creds = self._credentials(replica)
            ch = (grpc.aio.secure_channel(target, creds, options=self._options) if creds
                  else grpc.aio.insecure_channel(target, options=self._options))
            self._channels[replica] = ch
            stub = self._stubs[replica] = pb_grpc.PlannerStub(ch)
        return stub

    async def _wait_connected(self, replica: str) -> str:
        """Connect the replica's channel: "ready", "failed" (refused, TLS, name) or "timeout" (connect_timeout_s)."""
        self._stub(replica)
        channel = self._channels[replica]
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.connect_timeout_s
        state = channel.get_state(try_to_connect=True)
        while state not in _SETTLED and (left := deadline - loop.time()) > 0:
            try:
                await asyncio.wait_for(channel.wait_for_state_change(state), left)
            except TimeoutError:
                break
            state = channel.get_state(try_to_connect=True)
        return _SETTLED.get(state, "timeout")

    async def _precheck(self, replica: str, method: str) -> bool:
        """Before a call: the connection check if ``replica`` needs one (see ``_Base._check_before_call``)."""
        return self.health.needs_check(replica) and self._check_before_call(replica, method,
                                                                             await self._wait_connected(replica))

    async def _call(self, replica: str, method: str, request: Any, *, timeout: float | None, retry: bool,
                    recover: _Recover | None = None) -> Any:
        unreachable = await self._precheck(replica, method)
        retry = retry and not unreachable
        attempt = 0
        while True:
            attempt += 1
            self.metrics.add("calls")
            try:
                out = await getattr(self._stub(replica), method)(request, timeout=timeout, metadata=self.metadata)
            except grpc.RpcError as e:
                err = from_rpc_error(e, replica, method)
            else:
                if unreachable:
                    self.health.mark_up(replica)
                return out
            if retry and attempt < self.retry.max_attempts:
                if err.code in self.retry.codes:
                    self.metrics.add("retries")
                    await asyncio.sleep(self.retry.backoff(attempt))
                    continue
                if recover is not None:
                    out = recover(err, attempt)
                    if asyncio.iscoroutine(out):
                        out = await out
                    if out is _RETRY:
                        continue
                    if out is not None:
                        return out
            raise self._failed(err, replica, unreachable=unreachable, retried=retry)

    async def _drive(self, plan: Generator[_Op, Any, _T]) -> _T:
        """Run a plan of ``_Base`` (its steps here, awaited): each step's answer or error goes back to it."""
        value: Any = None
        error: LmapError | None = None
        while True:
            try:
                op = plan.throw(error) if error is not None else plan.send(value)
            except StopIteration as stop:
                result: _T = stop.value
                return result
            value, error = None, None
            try:
                value = await self._run(op)
            except LmapError as e:
                error = e

    async def _run(self, op: _Op) -> Any:
        if op.kind == "check":
            return self._note_check(op.replica, await self._wait_connected(op.replica))
        if op.kind == "start":
            return await self._start_on(op.replica, op.request, op.timeout)
        if op.kind == "end":
            return await self.end_episode(op.request.episode_id, replica=op.replica, timeout=op.timeout)
        return await self._call(op.replica, "Act", op.request, timeout=op.timeout, retry=False)

    async def _start_on(self, replica: str, req: pb.StartEpisodeRequest,
                        timeout: float | None) -> pb.StartEpisodeResponse:
        async def recover(err: LmapError, attempt: int) -> object:
            if self._started_exists(err, attempt):
                await self.end_episode(req.episode_id, replica=replica)
                return _RETRY
            return None

        return await self._call(replica, "StartEpisode", req, timeout=timeout or self.timeout_s,
                                retry=bool(req.episode_id), recover=recover)

    async def get_model_info(self, replica: str | None = None, timeout: float | None = None) -> pb.ModelInfo:
        return await self._call(replica or self.replicas[0], "GetModelInfo", pb.GetModelInfoRequest(),
                                timeout=timeout or self.timeout_s, retry=True)

    async def get_model_infos(self) -> dict[str, pb.ModelInfo]:
        infos = await asyncio.gather(*(self.get_model_info(r) for r in self.replicas))
        return dict(zip(self.replicas, infos, strict=True))

    async def start_episode(self, episode_id: str | None = None, seed: int | None = None,
                            budget_ms: int | None = None, timeout: float | None = None,
                            **overrides: Any) -> tuple[pb.StartEpisodeResponse, str]:
        resp, replica, _ = await self._drive(self._start_plan(
            self._start_request(episode_id, seed, budget_ms, overrides), timeout or self.timeout_s))
        return resp, replica

    async def _episode_act(self, ep: Episode, req: pb.ActRequest, timeout: float) -> ActResult:
        return await self._drive(self._act_plan(ep, req, timeout))

    async def act(self, episode_id: str, obs: Observation, budget_ms: int | None = None,
                  max_iterations: int | None = None, execute_actions: int | None = None, timeout: float | None = None,
                  replica: str | None = None) -> ActResult:
        replica = replica or self.replica_for(episode_id)
        req = self._act_request(episode_id, obs, budget_ms, max_iterations, execute_actions)
        t0 = time.perf_counter()
        resp = await self._call(replica, "Act", req, timeout=self._act_timeout(budget_ms, timeout), retry=False)
        return ActResult.from_pb(resp, time.perf_counter() - t0, episode_id, replica)

    async def end_episode(self, episode_id: str, replica: str | None = None, timeout: float | None = None) -> int:
        replica = replica or self.replica_for(episode_id)
        resp = await self._call(replica, "EndEpisode", pb.EndEpisodeRequest(episode_id=episode_id),
                                timeout=timeout or self.timeout_s, retry=True,
                                recover=lambda err, a: pb.EndEpisodeResponse() if self._ended_already(err, a) else None)
        return int(resp.decisions)

    def episode(self, seed: int | None = None, budget_ms: int | None = None, *, episode_id: str | None = None,
                max_iterations: int | None = None, execute_actions: int | None = None,
                **overrides: Any) -> _AsyncEpisodeContext:
        """``async with client.episode(...) as ep`` (or ``ep = await client.episode(...)``)."""
        return _AsyncEpisodeContext(self, lambda: self._drive(self._start_plan(
            self._start_request(episode_id, seed, budget_ms, overrides), self.timeout_s)), max_iterations,
            execute_actions)

    def stream(self, replica: str | None = None) -> AsyncActStream:
        return AsyncActStream(self, replica or self.replicas[0])

    async def close(self) -> None:
        for ch in self._channels.values():
            await ch.close()
        self._channels.clear()
        self._stubs.clear()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


class AsyncEpisode(Episode):
    """Episode with ``await act(obs)`` and ``await close()``."""

    async def act(self, obs: Observation, *, budget_ms: int | None = None,  # type: ignore[override]
                  max_iterations: int | None = None, execute_actions: int | None = None,
                  timeout: float | None = None) -> npt.NDArray[np.float32]:
        if self.closed:
            raise RuntimeError(f"episode {self.id} is closed")
        budget_ms, max_iterations, execute_actions = self._args(budget_ms, max_iterations, execute_actions)
        sent_budget = budget_ms if budget_ms != (self.default_budget_ms or None) else None
        timeout = timeout if timeout is not None else self._backend_timeout(budget_ms)
        if isinstance(self._backend, AsyncPlannerClient):  # a client: the Act may fail over
            req = self._backend._act_request(self.id, obs, sent_budget, max_iterations, execute_actions)
            return self._record(await self._backend._episode_act(self, req, timeout))
        result = await self._backend.act(self.id, obs, budget_ms=sent_budget, max_iterations=max_iterations,
                                         execute_actions=execute_actions, timeout=timeout, replica=self.replica)
        return self._record(result)

    async def close(self) -> int | None:  # type: ignore[override]
        if self.closed:
            return self.end_decisions
        self.closed = True
        try:
            self._ended(await self._backend.end_episode(self.id, replica=self.replica))
        except (EpisodeNotFound, Unavailable) as e:
            self._end_failed(e)
        return self.end_decisions

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        try:
            await self.close()
        except LmapError:
            if exc_type is None:
                raise


class _AsyncEpisodeContext:
    """What ``AsyncPlannerClient.episode`` returns: ``async with`` it or ``await`` it for an AsyncEpisode."""

    def __init__(self, backend: AsyncPlannerClient | AsyncActStream,
                 start: Callable[[], Awaitable[pb.StartEpisodeResponse
                                               | tuple[pb.StartEpisodeResponse, str, list[float]]]],
                 max_iterations: int | None, execute_actions: int | None) -> None:
        self._backend, self._start = backend, start
        self._max_iterations, self._execute_actions = max_iterations, execute_actions
        self.episode: AsyncEpisode | None = None

    async def _open(self) -> AsyncEpisode:
        out = await self._start()
        stalls: list[float] = []
        if isinstance(out, tuple):
            resp, replica, stalls = out
        else:
            assert isinstance(self._backend, AsyncActStream)
            resp, replica = out, self._backend.replica
        self.episode = AsyncEpisode(self._backend, resp, replica, max_iterations=self._max_iterations,
                                    execute_actions=self._execute_actions, failover_stalls_s=stalls)
        return self.episode

    def __await__(self) -> Generator[Any, None, AsyncEpisode]:
        return self._open().__await__()

    async def __aenter__(self) -> AsyncEpisode:
        return await self._open()

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        if self.episode is not None:
            await self.episode.__aexit__(exc_type, exc, tb)


class AsyncActStream:
    """The asyncio twin of ActStream (one request in flight at a time; an asyncio.Lock orders them)."""

    def __init__(self, client: AsyncPlannerClient, replica: str) -> None:
        self.client = client
        self.replica = replica
        self._call: Any = None  # the grpc.aio stream-stream call, opened by the first request
        self._lock = asyncio.Lock()
        self._next_id = 0
        self.closed = False

    async def _roundtrip(self, kind: str, msg: Any) -> pb.StreamResponse:
        async with self._lock:
            if self.closed:
                raise RuntimeError("stream is closed")
            unreachable = False
            if self._call is None:
                try:
                    unreachable = await self.client._precheck(self.replica, "ActStream")
                except Unavailable:
                    self.closed = True
                    raise
                self._call = self.client._stub(self.replica).ActStream(metadata=self.client.metadata)
            self._next_id += 1
            rid = self._next_id
            try:
                await self._call.write(pb.StreamRequest(request_id=rid, **{kind: msg}))
                resp = await self._call.read()
            except grpc.RpcError as e:
                self.closed = True
                raise self.client._failed(from_rpc_error(e, self.replica, "ActStream"), self.replica,
                                          unreachable=unreachable, retried=False) from None
            if resp is grpc.aio.EOF:
                self.closed = True
                raise Unavailable(grpc.StatusCode.UNAVAILABLE, "stream ended by the server", replica=self.replica,
                                  method="ActStream")
        return _stream_result(resp, rid, self.replica)

    async def start(self, episode_id: str | None = None, seed: int | None = None, budget_ms: int | None = None,
                    **overrides: Any) -> pb.StartEpisodeResponse:
        if episode_id is None and len(self.client.replicas) > 1:
            episode_id = episode_id_for(self.client.ring, self.replica)
        req = self.client._start_request(episode_id, seed, budget_ms, overrides)
        return (await self._roundtrip("start", req)).started

    async def act(self, episode_id: str, obs: Observation, budget_ms: int | None = None,
                  max_iterations: int | None = None, execute_actions: int | None = None, timeout: float | None = None,
                  replica: str | None = None) -> ActResult:
        req = self.client._act_request(episode_id, obs, budget_ms, max_iterations, execute_actions)
        t0 = time.perf_counter()
        resp = await self._roundtrip("act", req)
        return ActResult.from_pb(resp.action, time.perf_counter() - t0, episode_id, self.replica)

    async def end_episode(self, episode_id: str, replica: str | None = None) -> int:
        return int((await self._roundtrip("end", pb.EndEpisodeRequest(episode_id=episode_id))).ended.decisions)

    end = end_episode

    def episode(self, seed: int | None = None, budget_ms: int | None = None, *, episode_id: str | None = None,
                max_iterations: int | None = None, execute_actions: int | None = None,
                **overrides: Any) -> _AsyncEpisodeContext:
        return _AsyncEpisodeContext(self, lambda: self.start(episode_id, seed, budget_ms, **overrides),
                                    max_iterations, execute_actions)

    async def close(self) -> None:
        if not self.closed:
            self.closed = True
            if self._call is not None:
                await self._call.done_writing()
                try:
                    while await self._call.read() is not grpc.aio.EOF:
                        pass
                except grpc.RpcError:
                    pass

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


__all__ = [
    "NO_RETRY", "ActResult", "ActStream", "AsyncActStream", "AsyncEpisode", "AsyncPlannerClient", "ClientMetrics",
    "Episode", "LmapError", "PlannerClient", "RetryPolicy", "message_dict", "parse_override", "settings_message",
]
