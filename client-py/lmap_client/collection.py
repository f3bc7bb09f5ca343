"""Dataset collection: policy rollouts, uniform-random data, SB3 replay buffers, and the named recipes.

Seeds: with base seed S, episode k is reset with seed S + k (the MuJoCo push walk then uses
S + k + 10^6, see envs/mujoco_noise.py), and actions are sampled from
``np.random.default_rng(np.random.SeedSequence(S, spawn_key=(1,)))``, a stream independent of every reset
seed. A file records them in ``metadata/seed``, ``metadata/env_seed_rule``, ``metadata/action_seed_rule``.

Recipes, D4RL's three dataset kinds rebuilt from one online SAC run (whose checkpoints keep the actor only):
medium = rollouts of the first checkpoint whose *sampled-action* mean return lies in ``MEDIUM_RANGE`` =
[0.3, 0.45] x the D4RL expert reference return (about a third of it; the references are
``scores.D4RL_REF``: hopper 3234.3, walker2d 4592.3, halfcheetah 12135.0). Where the domain has no reference
(HIV, currency) the window is the same fraction of the way from the uniform-random return (100 episodes) to
the run's best checkpoint. medium-replay = the run's replay buffer up to that checkpoint; medium-expert =
medium ++ rollouts of the best checkpoint (the "expert"), equally many rows each. Sizes are reduced for CPUs
(e.g. 300k medium transitions instead of D4RL's 1M), and every file records its seeds, sizes, behaviour
score, library versions and noise level in ``metadata/*``.
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from . import envs, scores
from .datasets import Dataset, concatenate, finalize
from .envs.mujoco_noise import FORCE_SEED_OFFSET
from .policy import ActorPolicy

MEDIUM_RANGE = (0.3, 0.45)
ACTION_SEED_RULE = "np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))"
ENV_SEED_RULE = "episode k is reset with seed + k"


def action_rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,)))


def _box(space: gym.Space[Any]) -> gym.spaces.Box:
    """The space as a Box (every lmap environment's observation and action spaces are Boxes)."""
    return cast(gym.spaces.Box, space)


def _env_metadata(env_id: str) -> dict[str, Any]:
    try:
        prof = envs.env_profile(env_id)
    except ValueError:
        return {"env_id": env_id, "noise_level": "unknown", "noise_scale": -1.0, "max_episode_steps": -1}
    meta: dict[str, Any] = {"env_id": env_id, "noise_level": prof.noise_level, "noise_scale": float(prof.noise_scale),
                            "max_episode_steps": prof.max_episode_steps, "domain": prof.domain}
    if prof.mujoco:
        meta["force_seed_offset"] = FORCE_SEED_OFFSET
    return meta


def _behaviour_scores(ds: Dataset) -> None:
    returns = ds.episode_returns(complete_only=True)
    if returns.size == 0:
        returns = ds.episode_returns()
    mean, se = scores.mean_stderr(returns)
    ds.metadata["behaviour_return_mean"] = mean
    ds.metadata["behaviour_return_stderr"] = se
    ds.metadata["behaviour_return_cvar0.1"] = scores.cvar(returns, 0.1)
    with contextlib.suppress(ValueError):  # no reference scores for the domain: raw returns only
        norm = scores.normalized_score(ds.metadata["env_id"], returns)
        ds.metadata["behaviour_normalized_score"] = float(np.mean(norm))


def rollout(env_id: str, steps: int, seed: int, policy: ActorPolicy | None = None, deterministic: bool = False,
            progress: bool = False, extra_metadata: dict[str, Any] | None = None) -> Dataset:
    """``steps`` transitions of ``policy`` (sampled actions unless deterministic; uniform random if None).

    Records qpos/qvel before each step for MuJoCo envs and the log-density of each action (NaN is never
    stored: deterministic actions have no density, so their log-probs are left out).
    """
    env = gym.make(env_id)
    base: Any = env.unwrapped  # a MuJoCo env has .model and .data (untyped)
    mujoco = hasattr(base, "data") and hasattr(base.data, "qpos")
    rng = action_rng(seed)
    obs_dim = _box(env.observation_space).shape[0]
    act_space = _box(env.action_space)
    act_dim = act_space.shape[0]
    a: dict[str, np.ndarray] = {
        "observations": np.zeros((steps, obs_dim), np.float32),
        "next_observations": np.zeros((steps, obs_dim), np.float32),
        "actions": np.zeros((steps, act_dim), np.float32), "rewards": np.zeros(steps, np.float32),
        "terminals": np.zeros(steps, bool), "timeouts": np.zeros(steps, bool),
    }
    record_logp = policy is None or not deterministic
    if record_logp:
        a["infos/action_log_probs"] = np.zeros(steps, np.float32)
    if mujoco:
        a["infos/qpos"] = np.zeros((steps, base.model.nq), np.float32)
        a["infos/qvel"] = np.zeros((steps, base.model.nv), np.float32)
    low, high = act_space.low.astype(np.float64), act_space.high.astype(np.float64)
    uniform_logp = -float(np.sum(np.log(high - low)))

    episode = 0
    obs, _ = env.reset(seed=seed + episode)
    for i in tqdm(range(steps), disable=not progress, unit="step", desc=f"rollout {env_id}", mininterval=1.0):
        if mujoco:
            a["infos/qpos"][i] = base.data.qpos
            a["infos/qvel"][i] = base.data.qvel
        action: np.ndarray
        if policy is None:
            action, logp = rng.uniform(low, high), uniform_logp
        else:
            action, logp = policy.act(obs, None if deterministic else rng)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        a["observations"][i] = obs
        a["actions"][i] = action
        a["rewards"][i] = reward
        a["next_observations"][i] = next_obs
        a["terminals"][i] = terminated
        a["timeouts"][i] = truncated and not terminated
        if record_logp:
            a["infos/action_log_probs"][i] = logp
        if terminated or truncated:
            episode += 1
            obs, _ = env.reset(seed=seed + episode)
        else:
            obs = next_obs
    env.close()

    meta: dict[str, Any] = {**_env_metadata(env_id), "source": "random" if policy is None else "rollout",
                            "seed": int(seed), "env_seed_rule": ENV_SEED_RULE, "action_seed_rule": ACTION_SEED_RULE,
                            "requested_steps": int(steps)}
    if policy is None:
        meta.update({"algorithm": "uniform-random", "behaviour_policy": "uniform-random", "sac_steps": 0,
                     "deterministic": False})
    else:
        meta.update({"algorithm": "SAC", "behaviour_policy": "sac-deterministic" if deterministic else "sac-sampled",
                     "deterministic": bool(deterministic), "sac_steps": int(policy.meta.get("sac_steps", -1)),
                     "sac_seed": int(policy.meta.get("seed", -1)),
                     "policy_env_id": str(policy.meta.get("env_id", "unknown"))})
        for key, value in _policy_arrays(policy).items():
            meta[f"policy/{key}"] = value
    meta.update(extra_metadata or {})
    ds = finalize(a, meta)
    _behaviour_scores(ds)
    return ds


def _policy_arrays(policy: ActorPolicy) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for i, (w, b) in enumerate(policy.layers):
        out[f"hidden{i}.weight"], out[f"hidden{i}.bias"] = w, b
    out["mu.weight"], out["mu.bias"] = policy.mu
    out["log_std.weight"], out["log_std.bias"] = policy.log_std
    return out


# ------------------------------------------------------------------------------------------------
# Runs: checkpoints, the medium/expert pick, replay buffers


@dataclass
class Checkpoint:
    step: int
    sto_mean: float
    det_mean: float
    actor: str
    normalized: float


def run_config(run_dir: Path) -> dict[str, Any]:
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: missing (not a train-sac run directory)")
    return json.loads(path.read_text())


RANDOM_REFERENCE_EPISODES = 100


def random_return(env_id: str, episodes: int = RANDOM_REFERENCE_EPISODES, seed: int = 0) -> float:
    """Mean return of uniform-random actions over ``episodes`` complete episodes (the run's score floor)."""
    env = gym.make(env_id)
    rng = action_rng(seed)
    box = _box(env.action_space)
    total = 0.0
    for k in range(episodes):
        env.reset(seed=seed + k)
        done = False
        while not done:
            _, reward, terminated, truncated, _ = env.step(rng.uniform(box.low, box.high))
            total += float(reward)
            done = terminated or truncated
    env.close()
    return total / episodes


def pick_medium(run_dir: str | Path, lo: float = MEDIUM_RANGE[0], hi: float = MEDIUM_RANGE[1]) -> dict[str, Any]:
    """The first checkpoint whose stochastic mean return lies in the medium range (or None), and the best
    checkpoint by stochastic mean return ("expert"); only checkpoints with an actor file.

    Locomotion: [lo, hi] x the D4RL expert reference. Domains without frozen references (HIV, currency):
    R_random + [lo, hi] x (R_best - R_random), with R_random the uniform-random mean over 100 episodes and
    R_best the run's best checkpoint, so "medium" is the same fraction of what this run learned.
    """
    run_dir = Path(run_dir)
    env_id = run_config(run_dir)["env_id"]
    rows = []
    with open(run_dir / "progress.jsonl") as f:
        for line in f:
            if line.strip():
                rows.append(json.loads(line))
    found = [(int(r["step"]), float(r["sto_mean"]), float(r["det_mean"]),
              run_dir / "actors" / f"step_{int(r['step']):08d}.npz") for r in rows]
    found = [f for f in found if f[3].exists()]
    if not found:
        raise ValueError(f"{run_dir}: no checkpoint with an actor file in progress.jsonl")
    best = max(f[1] for f in found)
    try:
        ref = scores.reference_scores(env_id)
        window = (lo * ref[1], hi * ref[1])
        reference = {"expert_reference": ref[1]}
    except ValueError:
        floor = random_return(env_id)
        ref = (floor, best)
        window = (floor + lo * (best - floor), floor + hi * (best - floor))
        reference = {"random_return": floor, "best_return": best}
    checkpoints = [Checkpoint(step, sto, det, str(actor), scores.normalized_score(env_id, sto, ref))
                   for step, sto, det, actor in found]
    medium = next((c for c in checkpoints if window[0] <= c.sto_mean <= window[1]), None)
    expert = max(checkpoints, key=lambda c: c.sto_mean)
    return {"env_id": env_id, "range": list(window), **reference,
            "medium": asdict(medium) if medium else None, "expert": asdict(expert),
            "checkpoints": len(checkpoints), "last_step": checkpoints[-1].step}


def resume_cuts(obs: np.ndarray, next_obs: np.ndarray, dones: np.ndarray) -> np.ndarray:
    """Rows that end an episode cut short by a resumed run (not done, yet the next row starts elsewhere).

    A resumed SB3 run resets its environment, so the episode in flight at the checkpoint stops without a
    done flag; marking its last row a timeout (a truncation) keeps the dataset's episode layout true.
    The last row is never a cut: what follows it is not known.
    """
    cuts = np.zeros(len(obs), dtype=bool)
    if len(obs) > 1:
        cuts[:-1] = ~dones[:-1] & np.any(next_obs[:-1] != obs[1:], axis=tuple(range(1, obs.ndim)))
    return cuts


def replay(run_dir: str | Path, until_step: int, progress: bool = False) -> Dataset:
    """The run's SB3 replay buffer, rows [0, until_step) in chronological order (needs stable-baselines3).

    terminals = done & !timeout, timeouts = SB3's TimeLimit.truncated flag or a resume's cut
    (``resume_cuts``); SB3 stores the real final observation as next_observation at a truncation, so the
    layout's continuity holds. The run directory is only read (the buffer is copied to a temporary file
    first, as a training run may rewrite it).
    """
    from stable_baselines3.common.save_util import load_from_pkl

    run_dir = Path(run_dir)
    config = run_config(run_dir)
    src = run_dir / "replay_buffer.pkl"
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "replay_buffer.pkl"
        shutil.copyfile(src, copy)
        buf = load_from_pkl(copy)
    stored = buf.buffer_size if buf.full else buf.pos
    if buf.full and buf.pos != 0:
        raise ValueError(f"{src}: the buffer has wrapped around (size {buf.buffer_size}); its oldest rows are lost")
    if buf.n_envs != 1:
        raise ValueError(f"{src}: {buf.n_envs} environments; only single-env runs are supported")
    if until_step > stored:
        # SB3 adds a step's transition after its callbacks, so the buffer saved at checkpoint N holds N - 1.
        raise ValueError(f"until_step {until_step} > {stored} transitions stored in {src} (a buffer saved at "
                         f"checkpoint N holds N - 1: run the training past step {until_step})")
    n = int(until_step)
    obs, next_obs = buf.observations[:n, 0], buf.next_observations[:n, 0]
    dones = buf.dones[:n, 0].astype(bool)
    truncated = buf.timeouts[:n, 0].astype(bool) & dones
    cuts = resume_cuts(obs, next_obs, dones)
    a = {"observations": obs, "next_observations": next_obs, "actions": buf.actions[:n, 0],
         "rewards": buf.rewards[:n, 0], "terminals": dones & ~truncated, "timeouts": truncated | cuts}
    meta: dict[str, Any] = {**_env_metadata(config["env_id"]), "source": "replay", "algorithm": "SAC",
                            "seed": int(config.get("seed", -1)), "sac_seed": int(config.get("seed", -1)),
                            "sac_steps": n, "learning_starts": int(config.get("learning_starts", -1)),
                            "run_dir": str(run_dir),
                            "env_seed_rule": "SB3 SAC: env.reset(seed=seed) once, then unseeded",
                            "resume_cuts": int(cuts.sum())}
    ds = finalize(a, meta)
    _behaviour_scores(ds)
    return ds


def build(run_dir: str | Path, kind: str, steps: int, seed: int = 0, progress: bool = False) -> Dataset:
    """Rebuild a named dataset (medium, medium-replay, medium-expert) from a run's committed actors."""
    run_dir = Path(run_dir)
    pick = pick_medium(run_dir)
    if pick["medium"] is None:
        raise ValueError(f"{run_dir}: no checkpoint has a sampled-action return in {pick['range']} yet")
    medium = pick["medium"]
    env_id = pick["env_id"]
    base = {"dataset_kind": kind, "run_dir": str(run_dir), "medium_step": medium["step"],
            "medium_checkpoint_return": medium["sto_mean"]}
    if kind == "medium":
        return rollout(env_id, steps, seed, ActorPolicy.load(medium["actor"]), progress=progress, extra_metadata=base)
    if kind == "medium-replay":
        ds = replay(run_dir, medium["step"], progress=progress)
        ds.metadata.update(base)
        return ds
    if kind == "medium-expert":
        expert = pick["expert"]
        part_m = rollout(env_id, steps, seed, ActorPolicy.load(medium["actor"]), progress=progress)
        part_e = rollout(env_id, steps, seed + 10_000, ActorPolicy.load(expert["actor"]), progress=progress)
        meta = {**_env_metadata(env_id), **base, "source": "concat", "algorithm": "SAC", "seed": int(seed),
                "expert_seed": int(seed + 10_000), "env_seed_rule": ENV_SEED_RULE, "action_seed_rule": ACTION_SEED_RULE,
                "sac_steps": int(expert["step"]), "sac_seed": int(part_m.metadata.get("sac_seed", -1)),
                "expert_step": expert["step"], "expert_checkpoint_return": expert["sto_mean"],
                "medium_rows": len(part_m), "expert_rows": len(part_e),
                "medium_return_mean": part_m.metadata["behaviour_return_mean"],
                "expert_return_mean": part_e.metadata["behaviour_return_mean"]}
        for name, part in (("medium_policy", part_m), ("expert_policy", part_e)):
            for key, value in part.metadata.items():
                if key.startswith("policy/"):
                    meta[f"{name}/{key[len('policy/'):]}"] = value
        r_m, r_e = part_m.metadata["behaviour_return_mean"], part_e.metadata["behaviour_return_mean"]
        ratio = r_e / r_m if r_m != 0 else float("nan")
        meta["expert_to_medium_ratio"] = float(ratio) if math.isfinite(ratio) else -1.0
        ds = concatenate([part_m, part_e], meta)
        _behaviour_scores(ds)
        return ds
    raise ValueError(f"kind: {kind!r}, expected medium, medium-replay or medium-expert")
