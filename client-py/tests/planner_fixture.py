"""TEST FIXTURE, not shipped: a fake lmap.v1.Planner service in Python, for failures injected on demand.

The client and farm are tested against the real lmap-server (tests/test_client_e2e.py, tests/test_farm_e2e.py)
wherever it can show the behaviour. This fake is kept only for the client logic that a real server cannot be
made to provoke: an arbitrary gRPC status code on any call (``fail_next``), a call that ran but whose answer was
lost (``lose_answer``), and counting exactly how often each RPC was attempted (``calls``) so that retries and
their absence can be checked. It follows the wire contract of proto/lmap/v1/planner.proto (statuses with
``lmap-error-field`` / ``lmap-error-reason`` trailers, NOT_FOUND reasons unknown/ended) but does no planning:
the macro action of decision d of an episode with seed s is a deterministic function of (s, d, observation)
(``expected_macro``).

Test hooks: ``fail_next[method]`` (a list of (code, message, field, reason) popped one per call),
``lose_answer[method]`` (run the call, then answer UNAVAILABLE, as when a response is lost), ``calls`` (a Counter
of RPCs), ``episodes`` (the open episodes, by id).
"""

from __future__ import annotations

import re
import threading
from collections import Counter
from concurrent import futures

import grpc
import numpy as np

from lmap_client.errors import FIELD_KEY, REASON_KEY
from lmap_client.stubs import pb, pb_grpc

ID_RE = re.compile(r"^[A-Za-z0-9._:-]+$")
DEFAULTS = {"root_candidates": 16, "root_keep_ratio": 0.5, "outcome_samples": 4, "codes_per_state": 8,
            "keep_ratio": 0.5, "depth": 3, "iterations": 50, "exploration": 1.0, "widening_alpha": 0.5,
            "widening_epsilon": 1.0, "leaf_parallelism": 1, "selection": "uct", "compat": "lmap", "widening": True,
            "parallel_expansion": False, "no_search": False, "tree_discount": 0.99, "reroot_tolerance": 0.05}
LIMITS = {"min_budget_ms": 1, "max_budget_ms": 10_000, "default_budget_ms": 20, "max_iterations": 10_000,
          "max_depth": 8, "max_root_candidates": 256, "max_sessions": 64, "max_tree_nodes": 1 << 20,
          "max_episode_id_len": 64, "max_message_bytes": 4 << 20, "session_idle_ttl_s": 60}


class Abort(Exception):
    def __init__(self, code: grpc.StatusCode, message: str, field: str = "", reason: str = ""):
        super().__init__(message)
        self.code, self.message, self.field, self.reason = code, message, field, reason


def expected_macro(seed: int, decision: int, obs: np.ndarray, macro_len: int, act_dim: int) -> np.ndarray:
    """The fixture's 'plan': [macro_len, act_dim] in (-1, 1), a function of seed, decision number and obs."""
    rng = np.random.default_rng([seed, decision])
    shift = float(np.sum(np.asarray(obs, dtype=np.float32))) * 0.01
    return np.tanh(rng.normal(size=(macro_len, act_dim)) + shift).astype(np.float32)


class FixturePlannerServicer(pb_grpc.PlannerServicer):
    def __init__(self, obs_dim: int = 3, act_dim: int = 1, macro_len: int = 3,
                 env_id: str = "lmap/CurrencyExchange-v0", name: str = "fixture"):
        self.obs_dim, self.act_dim, self.macro_len, self.env_id, self.name = obs_dim, act_dim, macro_len, env_id, name
        self.episodes: dict[str, dict] = {}
        self.ended: set[str] = set()
        self.lock = threading.Lock()
        self.calls: Counter[str] = Counter()
        self.fail_next: dict[str, list[tuple]] = {}
        self.lose_answer: Counter[str] = Counter()  # run the call, then answer UNAVAILABLE (a lost response)
        self._seed_counter = 1000

    # ---- plumbing
    def _enter(self, method: str) -> None:
        with self.lock:
            self.calls[method] += 1
            queued = self.fail_next.get(method)
            failure = queued.pop(0) if queued else None
        if failure is not None:
            raise Abort(*failure)

    @staticmethod
    def _abort(context, a: Abort):
        trailers = []
        if a.field:
            trailers.append((FIELD_KEY, a.field))
        if a.reason:
            trailers.append((REASON_KEY, a.reason))
        context.set_trailing_metadata(tuple(trailers))
        context.abort(a.code, a.message)

    def _unary(self, method, handler, request, context):
        try:
            self._enter(method)
            out = handler(request)
            with self.lock:
                lose = self.lose_answer[method] > 0
                self.lose_answer[method] -= lose
            if lose:
                raise Abort(grpc.StatusCode.UNAVAILABLE, "connection reset after the call ran")
            return out
        except Abort as a:
            self._abort(context, a)

    # ---- handlers (raise Abort)
    def _info(self, _req):
        return pb.ModelInfo(env_id=self.env_id, obs_dim=self.obs_dim, act_dim=self.act_dim, macro_len=self.macro_len,
                            codebook_size=64, model_digest="sha256:fixture", model_name=self.name,
                            planner_defaults=pb.PlannerSettings(**DEFAULTS), limits=pb.Limits(**LIMITS),
                            server_version=f"fixture/{self.name}", precision="f32")

    def _start(self, req):
        eid = req.episode_id
        if eid and (len(eid) > LIMITS["max_episode_id_len"] or not ID_RE.match(eid)):
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT, f"episode_id: {eid!r} is not 1..64 of [A-Za-z0-9._:-]",
                        "episode_id")
        o = req.overrides
        if o.HasField("root_candidates") and not 1 <= o.root_candidates <= LIMITS["max_root_candidates"]:
            raise Abort(grpc.StatusCode.INVALID_ARGUMENT, f"overrides.root_candidates: {o.root_candidates} > 256",
                        "overrides.root_candidates")
        settings = pb.PlannerSettings(**DEFAULTS)
        settings.MergeFrom(o)
        with self.lock:
            if not eid:
                self._seed_counter += 1
                eid = f"srv-{self._seed_counter}"
            if eid in self.episodes:
                raise Abort(grpc.StatusCode.ALREADY_EXISTS, f"episode_id: {eid} is already open", "episode_id")
            if len(self.episodes) >= LIMITS["max_sessions"]:
                raise Abort(grpc.StatusCode.RESOURCE_EXHAUSTED, "episode_id: too many open sessions", "episode_id")
            seed = req.seed if req.HasField("seed") else self._seed_counter
            budget = req.default_budget_ms if req.HasField("default_budget_ms") else LIMITS["default_budget_ms"]
            self.episodes[eid] = {"seed": seed, "settings": settings, "decisions": 0, "busy": False, "budget": budget}
            self.ended.discard(eid)
        return pb.StartEpisodeResponse(episode_id=eid, seed=seed, default_budget_ms=budget, settings=settings)

    def _lookup(self, eid: str) -> dict:
        ep = self.episodes.get(eid)
        if ep is None:
            reason = "ended" if eid in self.ended else "unknown"
            raise Abort(grpc.StatusCode.NOT_FOUND, f"episode_id: {eid} is {reason}", "episode_id", reason)
        return ep

    def _act(self, req):
        with self.lock:
            ep = self._lookup(req.episode_id)
            obs = np.asarray(req.observation, dtype=np.float32)
            if obs.size != self.obs_dim or not np.all(np.isfinite(obs)):
                raise Abort(grpc.StatusCode.INVALID_ARGUMENT,
                            f"observation: expected {self.obs_dim} finite values, got {obs.size}", "observation")
            if req.HasField("budget_ms") and not LIMITS["min_budget_ms"] <= req.budget_ms <= LIMITS["max_budget_ms"]:
                raise Abort(grpc.StatusCode.INVALID_ARGUMENT, f"budget_ms: {req.budget_ms} outside [1, 10000]",
                            "budget_ms")
            if req.HasField("execute_actions") and not 1 <= req.execute_actions <= self.macro_len:
                raise Abort(grpc.StatusCode.INVALID_ARGUMENT, f"execute_actions: {req.execute_actions}",
                            "execute_actions")
            if ep["busy"]:
                raise Abort(grpc.StatusCode.FAILED_PRECONDITION, "episode_id: another Act is in flight",
                            "episode_id", "busy")
            ep["busy"] = True
        try:
            with self.lock:
                ep["decisions"] += 1
                d = ep["decisions"]
            macro = expected_macro(ep["seed"], d, obs, self.macro_len, self.act_dim)
            iters = req.max_iterations if req.HasField("max_iterations") else ep["settings"].iterations
            stats = pb.SearchStats(iterations=iters, nodes=iters * 2, model_calls=iters, max_batch=4, mean_batch=2.5,
                                   model_seconds=0.001, tree_seconds=0.0005, budget_cut=False, depth=3,
                                   rerooted=d > 1, reused_nodes=d, deadline_seconds=ep["budget"] / 1000.0)
            return pb.ActResponse(action=macro[0].tolist(), macro_actions=macro.ravel().tolist(), code=d % 64,
                                  expected_return=0.5, stats=stats, queue_seconds=0.0001, search_seconds=0.002,
                                  decision=d)
        finally:
            ep["busy"] = False

    def _end(self, req):
        with self.lock:
            ep = self._lookup(req.episode_id)
            del self.episodes[req.episode_id]
            self.ended.add(req.episode_id)
        return pb.EndEpisodeResponse(decisions=ep["decisions"])

    # ---- the service
    def GetModelInfo(self, request, context):
        return self._unary("GetModelInfo", self._info, request, context)

    def StartEpisode(self, request, context):
        return self._unary("StartEpisode", self._start, request, context)

    def Act(self, request, context):
        return self._unary("Act", self._act, request, context)

    def EndEpisode(self, request, context):
        return self._unary("EndEpisode", self._end, request, context)

    def ActStream(self, request_iterator, context):
        try:
            self._enter("ActStream")
        except Abort as a:
            self._abort(context, a)
        handlers = {"start": (self._start, "started"), "act": (self._act, "action"), "end": (self._end, "ended")}
        for req in request_iterator:
            kind = req.WhichOneof("request")
            with self.lock:
                self.calls[f"stream.{kind}"] += 1
            try:
                if kind is None:
                    raise Abort(grpc.StatusCode.INVALID_ARGUMENT, "request: empty", "request")
                handler, out = handlers[kind]
                yield pb.StreamResponse(request_id=req.request_id, **{out: handler(getattr(req, kind))})
            except Abort as a:
                yield pb.StreamResponse(request_id=req.request_id, error=pb.StreamError(
                    code=a.code.value[0], message=a.message, field=a.field, reason=a.reason))


class FixtureServer:
    """A grpc.server on 127.0.0.1:<free port> with a FixturePlannerServicer; ``address`` is 'host:port'."""

    def __init__(self, **kwargs):
        self.servicer = FixturePlannerServicer(**kwargs)
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=16))
        pb_grpc.add_PlannerServicer_to_server(self.servicer, self.server)
        self.port = self.server.add_insecure_port("127.0.0.1:0")
        self.address = f"127.0.0.1:{self.port}"
        self.server.start()

    def stop(self) -> None:
        """Stop at once and wait until it is stopped (its port then refuses connections)."""
        self.server.stop(0).wait()
