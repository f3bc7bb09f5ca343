"""Shared helpers: tiny random numpy SAC actors and fake train-sac run directories; and the CI rule on skips."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

import lmap_client.envs  # noqa: F401  (registers the lmap/ environments)
from lmap_client.policy import ActorPolicy

# A test that cannot run on some machine kind says so in its skip reason; CI fails on any other skip.
MACHINE_KIND_SKIP = "cannot run on this machine kind"


def pytest_sessionfinish(session, exitstatus):
    """Under CI (``CI=true``), a skip fails the run unless its reason says why the test cannot run on this
    machine kind: setup installs everything the suite exercises, so any other skip is a path CI stopped
    testing. (A session-wide hook: it sees the skips of every test directory in the run.)"""
    if os.environ.get("CI", "").lower() not in ("1", "true"):
        return
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter else []
    unexplained = [r for r in skipped if MACHINE_KIND_SKIP not in str(r.longrepr)]
    for r in unexplained:
        where, line, reason = r.longrepr if isinstance(r.longrepr, tuple) else (r.nodeid, "", str(r.longrepr))
        reporter.write_line(f"CI: {where}:{line}: {reason}: only '{MACHINE_KIND_SKIP}' may skip in CI")
    if unexplained:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def tiny_actor(obs_dim: int, act_dim: int, seed: int = 0, hidden: int = 16, meta: dict | None = None) -> ActorPolicy:
    rng = np.random.default_rng(seed)

    def linear(n_out: int, n_in: int, scale: float = 0.3):
        return (rng.normal(0.0, scale, (n_out, n_in)).astype(np.float32),
                rng.normal(0.0, 0.1, n_out).astype(np.float32))

    return ActorPolicy([linear(hidden, obs_dim), linear(hidden, hidden)], linear(act_dim, hidden),
                       linear(act_dim, hidden, 0.05), meta or {"env_id": "test", "seed": seed, "sac_steps": 0})


def make_run(run_dir: Path, env_id: str, rows: list[tuple[int, float, bool]], obs_dim: int, act_dim: int) -> Path:
    """A train-sac-like run: config.json, progress.jsonl rows (step, sto_mean, has_actor) and actor files."""
    (run_dir / "actors").mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps({"env_id": env_id, "seed": 7, "learning_starts": 100}))
    with open(run_dir / "progress.jsonl", "w") as f:
        for step, sto, has_actor in rows:
            f.write(json.dumps({"step": step, "sto_mean": sto, "det_mean": sto + 1.0}) + "\n")
            if has_actor:
                meta = {"env_id": env_id, "seed": 7, "sac_steps": step}
                tiny_actor(obs_dim, act_dim, seed=step, meta=meta).save(run_dir / "actors" / f"step_{step:08d}.npz")
    return run_dir


@pytest.fixture
def hopper_actor() -> ActorPolicy:
    return tiny_actor(11, 3, seed=1, meta={"env_id": "lmap/HopperModNoise-v0", "seed": 3, "sac_steps": 4242})


@pytest.fixture
def fixture_servers():
    """Factory of in-process fake planner servers (planner_fixture.py: injected failures), stopped after the test."""
    from planner_fixture import FixtureServer

    started = []

    def make(n: int = 1, **kwargs):
        for _ in range(n):
            started.append(FixtureServer(**kwargs))
        return started[-n:]

    yield make
    for s in started:
        s.stop()


@pytest.fixture
def fixture_server(fixture_servers):
    """One in-process fake planner server (obs_dim 3, act_dim 1, macro_len 3: the currency env's sizes)."""
    return fixture_servers(1)[0]
