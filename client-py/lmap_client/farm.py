"""The evaluation farm: N episodes of one policy on one environment, over W worker processes or a Ray cluster.

Policies (one episode loop for all of them, so their tables compare like with like):

- ``lmap``: the planning server(s) (``servers``): one StartEpisode per episode (seed = the planner seed below,
  ``budget_ms`` its default budget, ``overrides`` the planner settings), one Act per decision, EndEpisode at
  the end. With ``execute_actions`` = K the first K actions of each returned macro are executed before the next
  Act (the server is told, so it can re-root its warm tree);
- ``random``: uniform actions over the action box;
- ``actor:PATH.npz``: a numpy SAC actor (``lmap_client.policy``), sampled unless ``deterministic``.

Seeds: episode k (0-based) resets the environment with ``env_seed = seed + k``; the planner seed is
``planner_seed(env_seed)`` and the random/actor action stream is ``action_rng(env_seed)`` (independent
SeedSequence children of env_seed). An episode's result therefore depends on (seed, k) only, not on the
worker count or on which worker ran it.

Failover (``lmap`` over unary calls, the client's default): when an episode's replica dies, the client moves
the episode to the next replica of the ring and the episode goes on there (``lmap_client.client`` module doc).
Each row counts its moves (``failovers``) and their total stall (``failover_stall_s``); the summary gives the
stall per failover (median, mean, max; all of them and ``by_call``: moved at an Act, mid-episode, or at its
StartEpisode) and the clients' counters summed over the workers (``client``).

"Latency" is the client-measured wall time of one decision (an Act round trip for ``lmap``, one policy
evaluation otherwise). Scores: ``lmap_client.scores`` (D4RL-normalised for locomotion; HIV and currency report
raw returns unless ``ref`` = (random, expert) returns is given).
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, cast

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from . import scores

if TYPE_CHECKING:
    from .client import ActStream, Episode, PlannerClient

CSV_COLUMNS = [
    "episode", "env_seed", "planner_seed", "policy", "return", "normalized_score", "length", "terminated",
    "truncated", "decisions", "latency_p50_ms", "latency_p99_ms", "latency_mean_ms", "iterations_mean",
    "budget_cut_frac", "expected_return_mean", "deadline_retries", "failovers", "failover_stall_s", "replica",
    "episode_id", "model", "model_version", "worker", "wall_s", "error",
]
# Columns that vary from run to run (timing, placement); everything else is a function of (seed, k).
NONDETERMINISTIC_COLUMNS = {"latency_p50_ms", "latency_p99_ms", "latency_mean_ms", "worker", "wall_s", "episode_id",
                            "deadline_retries", "failovers", "failover_stall_s"}
# The client counters each lmap row carries (cumulative in its worker's client; summed over workers in the summary).
CLIENT_COUNTERS = ("calls", "retries", "connect_failures", "marked_down", "rerouted", "failovers", "act_failovers")


def planner_seed(env_seed: int) -> int:
    """The planner seed of the episode reset with env_seed (63 bits, so every consumer reads it as non-negative)."""
    state = np.random.SeedSequence(int(env_seed), spawn_key=(2,)).generate_state(1, dtype=np.uint64)[0]
    return int(state) & ((1 << 63) - 1)


def action_rng(env_seed: int) -> np.random.Generator:
    """The action stream of a random or actor policy in the episode reset with env_seed."""
    return np.random.default_rng(np.random.SeedSequence(int(env_seed), spawn_key=(1,)))


@dataclass
class FarmConfig:
    env_id: str
    policy: str = "random"  # "lmap" | "random" | "actor:PATH.npz"
    episodes: int = 10
    workers: int = 1
    seed: int = 0
    servers: list[str] = field(default_factory=list)
    budget_ms: int | None = None
    max_iterations: int | None = None
    execute_actions: int = 1
    overrides: dict[str, Any] = field(default_factory=dict)
    token: str | None = None
    root_cert: str | None = None
    tls: bool | None = None
    stream: bool = False  # lmap over one ActStream per worker instead of unary calls
    deterministic: bool = False  # actor: tanh(mu) instead of sampled actions
    max_steps: int | None = None  # cap on an episode's length (then truncated)
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    ref: tuple[float, float] | None = None  # (random, expert) returns for normalisation
    alpha: float = 0.1  # CVaR level
    model: str = ""  # lmap: the served model to plan with ("": the server's only one)

    def __post_init__(self) -> None:
        if self.policy != "lmap" and self.policy != "random" and not self.policy.startswith("actor:"):
            raise ValueError(f"policy: {self.policy!r} is not lmap, random or actor:PATH.npz")
        if self.policy == "lmap" and not self.servers:
            raise ValueError("policy lmap needs servers (--server ADDR[,ADDR...])")
        if self.episodes < 1 or self.workers < 1:
            raise ValueError("episodes and workers must be >= 1")
        if self.execute_actions < 1:
            raise ValueError("execute_actions must be >= 1")


# --------------------------------------------------------------------------------------------------- policies


class _Policy(Protocol):
    """One episode loop's policy: ``begin`` an episode, ``decide`` the actions to execute, ``end`` it."""

    name: str

    def begin(self, env_seed: int) -> dict[str, Any]: ...

    def decide(self, obs: npt.NDArray[Any]) -> tuple[npt.NDArray[Any], dict[str, Any]]: ...

    def end(self) -> None: ...

    def stats(self) -> dict[str, Any]:
        """Row fields of the episode just played (after ``end``, also when it failed)."""
        ...

    def close(self) -> None: ...


class _RandomPolicy:
    name = "random"

    def __init__(self, cfg: FarmConfig, env: gym.Env[Any, Any]) -> None:
        box = cast(gym.spaces.Box, env.action_space)
        self.low = box.low.astype(np.float64)
        self.high = box.high.astype(np.float64)

    def begin(self, env_seed: int) -> dict[str, Any]:
        self.rng = action_rng(env_seed)
        return {}

    def decide(self, obs: npt.NDArray[Any]) -> tuple[npt.NDArray[Any], dict[str, Any]]:
        return self.rng.uniform(self.low, self.high)[None, :], {}

    def end(self) -> None:
        pass

    def stats(self) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        pass


class _ActorPolicy(_RandomPolicy):
    name = "actor"

    def __init__(self, cfg: FarmConfig, env: gym.Env[Any, Any]) -> None:
        from .policy import ActorPolicy

        self.actor = ActorPolicy.load(cfg.policy.split(":", 1)[1])
        self.deterministic = cfg.deterministic

    def decide(self, obs: npt.NDArray[Any]) -> tuple[npt.NDArray[Any], dict[str, Any]]:
        action, _ = self.actor.act(obs, None if self.deterministic else self.rng)
        return np.asarray(action)[None, :], {}


class _LmapPolicy:
    name = "lmap"
    # DEADLINE_EXCEEDED means the server made no decision and left the episode untouched, so the
    # same Act can be asked again; a starved machine (workers starting up) can cause it once.
    DEADLINE_RETRIES = 2

    def __init__(self, cfg: FarmConfig, env: gym.Env[Any, Any]) -> None:
        from .client import PlannerClient

        self.cfg = cfg
        self.client = PlannerClient(cfg.servers, token=cfg.token, root_cert=cfg.root_cert, tls=cfg.tls,
                                    model=cfg.model)
        self.streams: dict[str, ActStream] = {}
        self.ep: Episode | None = None
        self.played: Episode | None = None  # the last episode begun (kept after end, for stats)

    def _backend(self, episode_id: str) -> PlannerClient | ActStream:
        if not self.cfg.stream:
            return self.client
        replica = self.client.replica_for(episode_id)
        if replica not in self.streams:
            self.streams[replica] = self.client.stream(replica)
        return self.streams[replica]

    def begin(self, env_seed: int) -> dict[str, Any]:
        from .routing import new_episode_id

        eid = new_episode_id()
        backend = self._backend(eid)
        self.played = None
        ep = backend.episode(seed=planner_seed(env_seed), budget_ms=self.cfg.budget_ms, episode_id=eid,
                             max_iterations=self.cfg.max_iterations, execute_actions=self.cfg.execute_actions,
                             **self.cfg.overrides)
        self.ep = self.played = ep
        return {"planner_seed": ep.seed, "episode_id": ep.id, "replica": ep.replica, "model": ep.model,
                "model_version": ep.model_version}

    def decide(self, obs: npt.NDArray[Any]) -> tuple[npt.NDArray[Any], dict[str, Any]]:
        from .errors import DeadlineExceeded

        ep = self.ep
        if ep is None:
            raise RuntimeError("decide before begin: no episode is open")
        retries = 0
        while True:
            try:
                ep.act(obs)
                break
            except DeadlineExceeded:
                if retries == self.DEADLINE_RETRIES:
                    raise
                retries += 1
        last = ep.last
        assert last is not None  # set by the act above
        k = max(1, min(self.cfg.execute_actions, last.macro.shape[0]))
        actions = last.macro[:k] if self.cfg.execute_actions > 1 else last.action[None, :]
        return actions, {"iterations": last.stats.iterations, "budget_cut": last.stats.budget_cut,
                         "expected_return": last.expected_return, "deadline_retries": retries}

    def end(self) -> None:
        if self.ep is not None:
            ep, self.ep = self.ep, None
            ep.close()

    def stats(self) -> dict[str, Any]:
        metrics = self.client.metrics.as_dict()
        out: dict[str, Any] = {"_client": {k: metrics[k] for k in CLIENT_COUNTERS}}
        ep = self.played
        if ep is not None:  # where it ended (after a failover: not its ring owner), how often it moved
            out.update(replica=ep.replica, failovers=ep.failovers, failover_stall_s=float(sum(ep.failover_stalls_s)),
                       _failover_stalls_s=list(ep.failover_stalls_s), _failover_calls=list(ep.failover_calls))
        return out

    def close(self) -> None:
        for s in self.streams.values():
            s.close()
        self.client.close()


def _make_policy(cfg: FarmConfig, env: gym.Env[Any, Any]) -> _Policy:
    if cfg.policy == "lmap":
        return _LmapPolicy(cfg, env)
    if cfg.policy == "random":
        return _RandomPolicy(cfg, env)
    return _ActorPolicy(cfg, env)


# ----------------------------------------------------------------------------------------------------- worker


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


class EpisodeWorker:
    """Holds one environment and one policy (and its planner connections); ``run(k)`` plays episode k."""

    def __init__(self, cfg: FarmConfig):
        import lmap_client.envs  # noqa: F401  (registers the lmap/ environments in this process)

        self.cfg = cfg
        self.env = gym.make(cfg.env_id, **cfg.env_kwargs)
        self.policy = _make_policy(cfg, self.env)
        self.worker = f"{os.uname().nodename}:{os.getpid()}"

    def run(self, k: int) -> dict[str, Any]:
        cfg = self.cfg
        env_seed = cfg.seed + k
        row: dict[str, Any] = dict.fromkeys(CSV_COLUMNS, "")
        row.update(episode=k, env_seed=env_seed, policy=self.policy.name, worker=self.worker)
        latencies: list[float] = []
        infos: list[dict[str, Any]] = []
        total, length, terminated, truncated = 0.0, 0, False, False
        t_start = time.perf_counter()
        try:
            row.update(self.policy.begin(env_seed))
            obs, _ = self.env.reset(seed=env_seed)
            while not (terminated or truncated):
                t0 = time.perf_counter()
                actions, info = self.policy.decide(obs)
                latencies.append((time.perf_counter() - t0) * 1000.0)
                infos.append(info)
                for a in actions:
                    obs, reward, terminated, truncated, _ = self.env.step(a)
                    total += float(reward)
                    length += 1
                    if cfg.max_steps is not None and length >= cfg.max_steps and not terminated:
                        truncated = True
                    if terminated or truncated:
                        break
        except Exception as e:  # noqa: BLE001  (recorded per episode; the farm reports failures and goes on)
            row["error"] = f"{type(e).__name__}: {e}"
        finally:
            try:
                self.policy.end()
            except Exception as e:  # noqa: BLE001
                row["error"] = row["error"] or f"{type(e).__name__} at end: {e}"
            row.update(self.policy.stats())
        row.update({"return": total, "length": length, "terminated": int(terminated), "truncated": int(truncated),
                    "decisions": len(latencies), "latency_p50_ms": _percentile(latencies, 50),
                    "latency_p99_ms": _percentile(latencies, 99),
                    "latency_mean_ms": float(np.mean(latencies)) if latencies else float("nan"),
                    "wall_s": time.perf_counter() - t_start})
        try:
            row["normalized_score"] = float(scores.normalized_score(cfg.env_id, total, cfg.ref))
        except ValueError:
            row["normalized_score"] = float("nan")
        its = [i["iterations"] for i in infos if "iterations" in i]
        if its:
            row["iterations_mean"] = float(np.mean(its))
            row["budget_cut_frac"] = float(np.mean([i["budget_cut"] for i in infos]))
            row["expected_return_mean"] = float(np.mean([i["expected_return"] for i in infos]))
            row["deadline_retries"] = int(sum(i["deadline_retries"] for i in infos))
        row["_latencies_ms"] = latencies
        row["_iterations"] = its
        return row

    def close(self) -> None:
        self.policy.close()
        self.env.close()


_WORKER: EpisodeWorker | None = None


def _init_worker(cfg: FarmConfig) -> None:
    global _WORKER
    _WORKER = EpisodeWorker(cfg)


def _run_in_worker(k: int) -> dict[str, Any]:
    assert _WORKER is not None
    return _WORKER.run(k)


def _run_local(cfg: FarmConfig) -> Iterable[dict[str, Any]]:
    worker = EpisodeWorker(cfg)
    try:
        for k in range(cfg.episodes):
            yield worker.run(k)
    finally:
        worker.close()


def _run_pool(cfg: FarmConfig) -> Iterable[dict[str, Any]]:
    ctx = mp.get_context("spawn")
    with ctx.Pool(cfg.workers, initializer=_init_worker, initargs=(cfg,)) as pool:
        yield from pool.imap_unordered(_run_in_worker, range(cfg.episodes))


def _run_ray(cfg: FarmConfig, address: str) -> Iterable[dict[str, Any]]:
    try:
        import ray
        from ray.util import ActorPool
    except ImportError as e:
        raise RuntimeError("--ray needs the ray extra: pip install 'lmap-client[ray]'") from e
    started = False
    if not ray.is_initialized():
        ray.init(address=None if address in ("", "local") else address, ignore_reinit_error=True,
                 include_dashboard=False, log_to_driver=False)
        started = True
    try:
        remote_worker = ray.remote(num_cpus=1)(EpisodeWorker)
        actors = [remote_worker.remote(cfg) for _ in range(cfg.workers)]
        yield from ActorPool(actors).map_unordered(lambda a, k: a.run.remote(k), range(cfg.episodes))
    finally:
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------------------------------------- results


@dataclass
class FarmResult:
    config: FarmConfig
    # sorted by episode; CSV_COLUMNS plus _latencies_ms, _iterations and (lmap) _failover_stalls_s,
    # _failover_calls, _client
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    model_info: dict[str, Any] = field(default_factory=dict)
    wall_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        config = asdict(self.config)
        if config.get("token"):
            config["token"] = "<redacted>"
        return {"config": config, "summary": self.summary, "model_info": self.model_info,
                "wall_s": self.wall_s, "csv_columns": CSV_COLUMNS}


def _mean_se(values: Iterable[Any]) -> dict[str, float] | None:
    values = [v for v in values if isinstance(v, int | float) and not math.isnan(v)]
    if not values:
        return None
    m, se = scores.mean_stderr(values)
    return {"mean": m, "stderr": se}


def summarize(cfg: FarmConfig, rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if not r["error"]]
    out: dict[str, Any] = {"env_id": cfg.env_id, "policy": cfg.policy, "episodes": len(ok),
                           "failed": len(rows) - len(ok), "alpha": cfg.alpha}
    if cfg.policy == "lmap":
        out["failovers"] = _failover_summary(rows)
    if not ok:
        return out
    returns = [r["return"] for r in ok]
    return_mean_se = _mean_se(returns)
    assert return_mean_se is not None  # ok is not empty
    out["return"] = {**return_mean_se, f"cvar{cfg.alpha:g}": scores.cvar(returns, cfg.alpha),
                     "min": float(np.min(returns)), "max": float(np.max(returns))}
    norm = [r["normalized_score"] for r in ok]
    out["normalized_score"] = _mean_se(norm)
    if out["normalized_score"] is not None:
        out["normalized_score"][f"cvar{cfg.alpha:g}"] = scores.cvar(norm, cfg.alpha)
    out["length"] = _mean_se([r["length"] for r in ok])
    lat = np.concatenate([np.asarray(r["_latencies_ms"], dtype=np.float64) for r in ok])
    out["latency_ms"] = ({"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                          "mean": float(lat.mean()), "decisions": int(lat.size)} if lat.size else None)
    its = np.concatenate([np.asarray(r["_iterations"], dtype=np.float64) for r in ok])
    out["iterations_per_decision"] = ({"mean": float(its.mean()), "p50": float(np.percentile(its, 50)),
                                       "min": float(its.min()), "max": float(its.max())} if its.size else None)
    if cfg.policy == "lmap":
        out["budget_cut_frac"] = _mean_se([r["budget_cut_frac"] for r in ok])
        replicas: dict[str, int] = {}
        for r in ok:
            replicas[r["replica"]] = replicas.get(r["replica"], 0) + 1
        out["episodes_per_replica"] = replicas
    return out


def _failover_summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Failovers of all rows (failed ones too), the stall per failover, and the clients' counters summed over
    the workers (each row carries its worker's cumulative counters: the last one per worker is its total)."""
    def stats(stalls: list[float]) -> dict[str, float] | None:
        return ({"median": float(np.median(stalls)), "mean": float(np.mean(stalls)), "max": float(np.max(stalls))}
                if stalls else None)

    moves = [(c, float(x)) for r in rows for c, x in zip(r.get("_failover_calls", ()), r.get("_failover_stalls_s", ()),
                                                          strict=True)]
    by_call = {call: [x for c, x in moves if c == call] for call in ("Act", "StartEpisode")}
    out: dict[str, Any] = {"count": len(moves), "episodes": sum(1 for r in rows if r.get("failovers")),
                           "stall_s": stats([x for _, x in moves]),
                           "by_call": {c: {"count": len(xs), "stall_s": stats(xs)} for c, xs in by_call.items() if xs}}
    per_worker: dict[str, dict[str, int]] = {}
    for r in rows:
        counters = r.get("_client")
        if counters:
            totals = per_worker.setdefault(r["worker"], dict.fromkeys(CLIENT_COUNTERS, 0))
            for k in CLIENT_COUNTERS:
                totals[k] = max(totals[k], int(counters.get(k, 0)))
    out["client"] = {k: sum(w[k] for w in per_worker.values()) for k in CLIENT_COUNTERS}
    return out


def format_summary(s: dict[str, Any]) -> str:
    def pm(d: dict[str, float] | None, fmt: str = "{:.2f}") -> str:
        return "n/a" if d is None else f"{fmt.format(d['mean'])} ± {fmt.format(d['stderr'])}"

    a = f"cvar{s['alpha']:g}"
    lines = [f"{s['env_id']}  policy={s['policy']}  episodes={s['episodes']} ({s['failed']} failed)"]
    if s["episodes"]:
        ns = s["normalized_score"]
        lines.append(f"  normalized score     {pm(ns)}" + (f"   CVaR{s['alpha']:g} {ns[a]:.2f}" if ns else
                                                            "   (no reference scores for this domain)"))
        lines.append(f"  return               {pm(s['return'])}   CVaR{s['alpha']:g} {s['return'][a]:.2f}")
        lines.append(f"  episode length       {pm(s['length'], '{:.1f}')}")
        lat = s["latency_ms"]
        if lat:
            lines.append(f"  decision latency     p50 {lat['p50']:.3f} ms   p99 {lat['p99']:.3f} ms   "
                         f"({lat['decisions']} decisions)")
        it = s["iterations_per_decision"]
        lines.append("  iterations/decision  " + ("n/a" if it is None else f"{it['mean']:.1f} (p50 {it['p50']:g})"))
        if "episodes_per_replica" in s:
            lines.append("  replicas             " + ", ".join(f"{k}: {v}" for k, v in
                                                              sorted(s["episodes_per_replica"].items())))
    fo = s.get("failovers")
    if fo and fo["count"]:
        lines.append(f"  failovers            {fo['count']} in {fo['episodes']} episodes, stall per failover median "
                     f"{fo['stall_s']['median']:.3f} s, max {fo['stall_s']['max']:.3f} s")
        for call, c in fo["by_call"].items():
            lines.append(f"    at {call:<17} {c['count']}, stall median {c['stall_s']['median']:.3f} s, "
                         f"max {c['stall_s']['max']:.3f} s")
    return "\n".join(lines)


def write_outputs(result: FarmResult, out_dir: str | Path, plots: bool = False) -> list[Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(result.to_json(), indent=2, default=_json_default) + "\n")
    with open(out / "episodes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
        w.writeheader()
        w.writerows(result.rows)
    written = [out / "results.json", out / "episodes.csv"]
    if plots:
        written += write_plots(result, out)
    return written


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_plots(result: FarmResult, out: Path) -> list[Path]:
    """returns.png and latency.png; [] (with a note on stderr) when matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("plots skipped: matplotlib is not installed (pip install 'lmap-client[plots]')", file=sys.stderr)
        return []
    ok = [r for r in result.rows if not r["error"]]
    paths = []
    title = f"{result.config.env_id} / {result.config.policy} ({len(ok)} episodes)"
    for name, values, xlabel in (
        ("returns.png", [r["return"] for r in ok], "episode return"),
        ("latency.png", [v for r in ok for v in r["_latencies_ms"]], "decision latency (ms, client-measured)"),
    ):
        fig, ax = plt.subplots(figsize=(6, 4))
        if values:
            ax.hist(values, bins=min(50, max(5, len(values) // 4)))
        ax.set_xlabel(xlabel)
        ax.set_ylabel("count")
        ax.set_title(title, fontsize=9)
        fig.tight_layout()
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        paths.append(out / name)
    return paths


def _model_info(cfg: FarmConfig) -> dict[str, Any]:
    if cfg.policy != "lmap":
        return {}
    from .client import PlannerClient, message_dict

    with PlannerClient(cfg.servers, token=cfg.token, root_cert=cfg.root_cert, tls=cfg.tls, model=cfg.model) as client:
        infos = {r: message_dict(i) for r, i in client.get_model_infos().items()}
    digests = {i["model_digest"] for i in infos.values()}
    if len(digests) > 1:
        print(f"warning: replicas serve different models: {sorted(digests)}", file=sys.stderr)
    return infos


def evaluate(cfg: FarmConfig, *, ray_address: str | None = None, progress: bool = True,
             on_row: Callable[[dict[str, Any]], None] | None = None) -> FarmResult:
    """Run the farm; rows come back sorted by episode index."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    model_info = _model_info(cfg)
    if ray_address is not None:
        it = _run_ray(cfg, ray_address)
    elif cfg.workers > 1:
        it = _run_pool(cfg)
    else:
        it = _run_local(cfg)
    rows = []
    with tqdm(total=cfg.episodes, disable=not progress, unit="ep", desc=f"{cfg.policy} {cfg.env_id}",
              file=sys.stderr) as bar:
        for row in it:
            rows.append(row)
            if on_row is not None:
                on_row(row)
            bar.update(1)
            bar.set_postfix_str(f"R={row['return']:.1f}" + (" ERR" if row["error"] else ""), refresh=False)
    rows.sort(key=lambda r: r["episode"])
    return FarmResult(cfg, rows, summarize(cfg, rows), model_info, time.perf_counter() - t0)


# ------------------------------------------------------------------------------------------- several models


def evaluate_models(cfg: FarmConfig, models: Sequence[str], **kwargs: Any) -> list[FarmResult]:
    """Evaluate each served model (``lmap-server --model-repository``) on the same episodes: the same env seeds and
    planner seeds, one farm run after another, so that the table compares models and nothing else."""
    if cfg.policy != "lmap":
        raise ValueError("models: only the lmap policy plans with a served model")
    if len(set(models)) != len(models) or not models:
        raise ValueError(f"models: expected distinct names, got {list(models)}")
    return [evaluate(replace(cfg, model=m), **kwargs) for m in models]


COMPARISON_COLUMNS = ["model", "model_version", "model_digest", "episodes", "failed", "return_mean", "return_stderr",
                      "return_cvar", "score_mean", "score_stderr", "score_cvar", "latency_p50_ms", "latency_p99_ms",
                      "iterations_mean"]


def comparison_rows(results: Sequence[FarmResult]) -> list[dict[str, Any]]:
    """One row per model: its version and digest (as the first replica served them), scores and latency."""
    rows = []
    for r in results:
        s, a = r.summary, f"cvar{r.summary['alpha']:g}"
        info: dict[str, Any] = next(iter(r.model_info.values()), {})
        versions = sorted({str(x["model_version"]) for x in r.rows if x.get("model_version")})
        ret, ns, lat, its = s.get("return"), s.get("normalized_score"), s.get("latency_ms"), \
            s.get("iterations_per_decision")
        rows.append({"model": r.config.model, "model_version": ",".join(versions) or info.get("model_version", ""),
                     "model_digest": info.get("model_digest", ""), "episodes": s["episodes"], "failed": s["failed"],
                     "return_mean": ret["mean"] if ret else "", "return_stderr": ret["stderr"] if ret else "",
                     "return_cvar": ret[a] if ret else "", "score_mean": ns["mean"] if ns else "",
                     "score_stderr": ns["stderr"] if ns else "", "score_cvar": ns[a] if ns else "",
                     "latency_p50_ms": lat["p50"] if lat else "", "latency_p99_ms": lat["p99"] if lat else "",
                     "iterations_mean": its["mean"] if its else ""})
    return rows


def format_comparison(results: Sequence[FarmResult]) -> str:
    """The models side by side, as a Markdown table."""
    def num(v: Any, fmt: str) -> str:
        return fmt.format(v) if isinstance(v, int | float) else "n/a"

    a = f"{results[0].summary['alpha']:g}" if results else ""
    head = ["model", "version", "episodes", "failed", "return", f"CVaR{a}", "normalized score", "p50 ms", "p99 ms"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in comparison_rows(results):
        cells = [row["model"], row["model_version"], str(row["episodes"]), str(row["failed"]),
                 f"{num(row['return_mean'], '{:.1f}')} ± {num(row['return_stderr'], '{:.1f}')}",
                 num(row["return_cvar"], "{:.1f}"),
                 f"{num(row['score_mean'], '{:.1f}')} ± {num(row['score_stderr'], '{:.1f}')}",
                 num(row["latency_p50_ms"], "{:.1f}"), num(row["latency_p99_ms"], "{:.1f}")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_comparison(results: Sequence[FarmResult], out_dir: str | Path, plots: bool = False) -> list[Path]:
    """models.csv and models.md (the table) in out_dir, and each model's own outputs in out_dir/MODEL/."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "models.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COMPARISON_COLUMNS)
        w.writeheader()
        w.writerows(comparison_rows(results))
    (out / "models.md").write_text(format_comparison(results) + "\n")
    written = [out / "models.csv", out / "models.md"]
    for r in results:
        written += write_outputs(r, out / r.config.model, plots=plots)
    return written
