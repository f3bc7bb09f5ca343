"""SAC training throughput (stable-baselines3, the behaviour policies' recipe) with SB3's default Adam and with
torch's fused Adam (`lmap_client.sac.use_fused_adam`), side by side in one process: the two models take turns
in chunks of env steps, so both see the same machine load. Prints steps/s of each and their ratio.

    python scripts/bench_sac.py [--env lmap/Walker2dModNoise-v0] [--chunk 500] [--rounds 4]

Run it as the queue runs SAC (`scripts/sac_queue.sh`): one torch thread, and lmap's `sgemm_` preloaded
(`. scripts/sgemm_preload.sh; with_lmap_sgemm .venv/bin/python scripts/bench_sac.py`) or not, as you want to compare.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import torch
from stable_baselines3 import SAC

from lmap_client import envs  # noqa: F401  (registers the lmap/ environments)
from lmap_client.sac import use_fused_adam


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="lmap/Walker2dModNoise-v0")
    ap.add_argument("--chunk", type=int, default=500, help="env steps (one gradient step each) per turn")
    ap.add_argument("--rounds", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(1)
    models = {}
    for name in ("default Adam", "fused Adam"):
        model = SAC("MlpPolicy", gym.make(args.env), seed=0, learning_starts=1000, device="cpu")
        model.learn(total_timesteps=1000 + args.chunk)  # past learning_starts: every later step trains
        if name == "fused Adam":
            use_fused_adam(model)
        models[name] = model
    seconds = dict.fromkeys(models, 0.0)
    for _ in range(args.rounds):
        for name, model in models.items():
            start = time.perf_counter()
            model.learn(total_timesteps=args.chunk, reset_num_timesteps=False)
            seconds[name] += time.perf_counter() - start
    steps = args.chunk * args.rounds
    for name, s in seconds.items():
        print(f"{name:>12}: {steps / s:6.1f} steps/s ({steps} steps, {args.env})")
    print(f"fused / default: {seconds['default Adam'] / seconds['fused Adam']:.2f}x")


if __name__ == "__main__":
    main()
