"""Environments registered with gymnasium under the ``lmap/`` namespace.

Importing ``lmap_client`` registers them; ``gymnasium.make("lmap/HopperModNoise-v0")`` then works.
"""

from __future__ import annotations

import gymnasium as gym

from .mujoco_noise import NOISE_BOUNDS, NoisyLocomotion

_NOISE_NAMES = {"none": "NoNoise", "mod": "ModNoise", "high": "HighNoise"}


def locomotion_id(base: str, noise: str) -> str:
    """The registered id of a locomotion task, e.g. ``locomotion_id("Hopper", "mod")``."""
    return f"lmap/{base}{_NOISE_NAMES[noise]}-v0"


def register_all() -> None:
    for base, levels in NOISE_BOUNDS.items():
        for noise in levels:
            env_id = locomotion_id(base, noise)
            if env_id not in gym.registry:
                # The base v5 env already carries its 1000-step TimeLimit.
                gym.register(env_id, entry_point=NoisyLocomotion, kwargs={"base": base, "noise": noise})


register_all()

__all__ = ["NOISE_BOUNDS", "NoisyLocomotion", "locomotion_id", "register_all"]
