"""Behaviour-policy training: online SAC (stable-baselines3) in an lmap environment.

Resumable: every ``--checkpoint-every`` steps it writes the SB3 model and replay buffer (to resume),
a small numpy actor (``actors/step_NNNNNNNN.npz``, kept for dataset rebuilding) and one JSON line of
evaluation results to ``progress.jsonl``. Running the same command again continues where it stopped;
with only ``model.zip`` (a committed resume point, the buffer being too large to commit) it goes on
from the networks with a buffer refilled by the current policy.
With ``until_medium`` it stops as soon as the saved buffer holds the run's medium checkpoint (the first one in
the window, ``collection.pick_medium``), which is all a medium-replay dataset needs of a run.
Needs the ``train`` extra (torch and stable-baselines3); one torch thread, since two threads on two
shared cores are many times slower.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from . import envs  # noqa: F401  (registers the lmap/ environments)
from .policy import ActorPolicy


@dataclass
class EvalResult:
    deterministic: list[float]
    stochastic: list[float]
    lengths: list[int]


def evaluate_actor(policy: ActorPolicy, env_id: str, episodes: int, seed: int) -> EvalResult:
    """Episodes with the deterministic (tanh(mu)) and the sampled actor, seeds seed, seed+1, ..."""
    env = gym.make(env_id)
    det: list[float] = []
    sto: list[float] = []
    lengths: list[int] = []
    for mode in ("deterministic", "stochastic"):
        for k in range(episodes):
            rng = None if mode == "deterministic" else np.random.default_rng(seed + k)
            obs, _ = env.reset(seed=seed + k)
            total, steps, done = 0.0, 0, False
            while not done:
                action, _ = policy.act(obs, rng)
                obs, reward, terminated, truncated, _ = env.step(action)
                total += float(reward)
                steps += 1
                done = terminated or truncated
            (det if mode == "deterministic" else sto).append(total)
            lengths.append(steps)
    env.close()
    return EvalResult(det, sto, lengths)


def refill_replay_buffer(model, env, steps: int, seed: int) -> None:  # type: ignore[no-untyped-def]
    """Adds ``steps`` transitions of the model's sampled policy to its (empty) replay buffer, stored
    as SB3 stores its own (scaled actions; a time-limit end is not a terminal)."""
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        action, _ = model.predict(obs, deterministic=False)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
        info = {"TimeLimit.truncated": truncated and not terminated}
        model.replay_buffer.add(obs[None], next_obs[None], model.policy.scale_action(action)[None],
                                np.array([reward]), np.array([done]), [info])
        obs = next_obs
        if done:
            obs, _ = env.reset()


def medium_in_buffer(run_dir: Path, window: tuple[float, float]) -> bool:
    """The run's medium checkpoint (window: fractions of the expert reference) lies before its last checkpoint,
    so the buffer saved there holds it (a buffer saved at checkpoint N lacks step N's own transition)."""
    from .collection import pick_medium

    if not (run_dir / "progress.jsonl").exists():
        return False
    pick = pick_medium(run_dir, *window)
    return pick["medium"] is not None and pick["medium"]["step"] < pick["last_step"]


def use_fused_adam(model) -> None:  # type: ignore[no-untyped-def]
    """Switch a SAC model's three Adam optimisers (actor, critic, entropy coefficient) to torch's fused kernel:
    the same update rule and state, computed in one call instead of SB3's default per-tensor Python loop, which
    was about 12 % of a step (py-spy, Walker2d). Applied after creating or loading, so resumed runs get it too."""
    for opt in (model.actor.optimizer, model.critic.optimizer, getattr(model, "ent_coef_optimizer", None)):
        if opt is None:
            continue
        for group in opt.param_groups:
            group["foreach"], group["fused"] = None, True
        opt.defaults["fused"] = True


def train_sac(env_id: str, run_dir: Path, total_steps: int, seed: int, checkpoint_every: int,
              eval_episodes: int, learning_starts: int, until_medium: tuple[float, float] | None = None) -> None:
    """``until_medium``: stop at the first checkpoint whose saved buffer holds the medium one (window as
    fractions of the expert reference, e.g. ``collection.MEDIUM_RANGE``), or at ``total_steps``."""
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    if until_medium is not None:
        from . import scores

        try:
            scores.reference_scores(env_id)
        except ValueError as e:
            raise ValueError(f"until_medium: {env_id} has no frozen expert reference, so its medium window moves "
                             f"with the run's best checkpoint; train to a fixed --steps ({e})") from None
        if medium_in_buffer(run_dir, until_medium):
            print(f"{run_dir}: the saved buffer already holds the medium checkpoint", flush=True)
            return
    torch.set_num_threads(1)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "actors").mkdir(exist_ok=True)
    model_path, buffer_path = run_dir / "model.zip", run_dir / "replay_buffer.pkl"
    env = gym.make(env_id)
    env.reset(seed=seed)

    if model_path.exists() and buffer_path.exists():
        model = SAC.load(model_path, env=env, device="cpu")
        model.load_replay_buffer(buffer_path)
        print(f"resuming {run_dir} at step {model.num_timesteps}", flush=True)
    elif model_path.exists():
        # A committed model without its replay buffer (too large to commit): a new machine goes
        # on from the networks and optimiser state, with a buffer refilled by the current policy.
        model = SAC.load(model_path, env=env, device="cpu")
        refill_replay_buffer(model, env, learning_starts, seed=seed + model.num_timesteps)
        print(f"resuming {run_dir} at step {model.num_timesteps} without its replay buffer: "
              f"refilled {learning_starts} transitions with the current policy", flush=True)
    else:
        model = SAC("MlpPolicy", env, seed=seed, learning_starts=learning_starts, device="cpu", verbose=0)
        (run_dir / "config.json").write_text(json.dumps({
            "env_id": env_id, "seed": seed, "total_steps": total_steps, "learning_starts": learning_starts,
            "checkpoint_every": checkpoint_every, "eval_episodes": eval_episodes,
            "algorithm": "SAC (stable-baselines3 defaults)",
        }, indent=2))

    use_fused_adam(model)
    started = time.time()
    start_steps = model.num_timesteps

    class Checkpoint(BaseCallback):
        def _on_step(self) -> bool:
            step = self.model.num_timesteps
            if step % checkpoint_every == 0:
                meta = {"env_id": env_id, "seed": seed, "sac_steps": step}
                actor = ActorPolicy.from_sb3(self.model, meta)
                actor.save(run_dir / "actors" / f"step_{step:08d}.npz")
                result = evaluate_actor(actor, env_id, eval_episodes, seed=10_000 + step)
                self.model.save(model_path)
                self.model.save_replay_buffer(buffer_path)
                rate = (step - start_steps) / max(time.time() - started, 1e-9)
                line = {"step": step, "wall_s": round(time.time() - started, 1), "steps_per_s": round(rate, 1),
                        "det_mean": float(np.mean(result.deterministic)), "sto_mean": float(np.mean(result.stochastic)),
                        "det_returns": result.deterministic, "sto_returns": result.stochastic,
                        "mean_length": float(np.mean(result.lengths))}
                with open(run_dir / "progress.jsonl", "a") as f:
                    f.write(json.dumps(line) + "\n")
                print(f"[{env_id}] step {step:>8} | {rate:5.1f} steps/s | return det {line['det_mean']:8.1f} "
                      f"sto {line['sto_mean']:8.1f} | len {line['mean_length']:.0f}", flush=True)
                if until_medium is not None and medium_in_buffer(run_dir, until_medium):
                    print(f"[{env_id}] step {step:>8} | the saved buffer holds the medium checkpoint: stop", flush=True)
                    return False
            return True

    remaining = total_steps - model.num_timesteps
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=Checkpoint(), reset_num_timesteps=False)
