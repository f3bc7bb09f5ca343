"""Environments registered with gymnasium under the ``lmap/`` namespace.

Importing ``lmap_client.envs`` registers them (``import lmap_client`` alone does not); then
``gymnasium.make("lmap/HopperModNoise-v0")`` works.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym

from . import currency, hiv
from .currency import CurrencyExchange
from .hiv import HIVTreatment
from .mujoco_noise import NOISE_BOUNDS, NoisyLocomotion

HIV_ID = "lmap/HIVTreatment-v0"
CURRENCY_ID = "lmap/CurrencyExchange-v0"
_NOISE_NAMES = {"none": "NoNoise", "mod": "ModNoise", "high": "HighNoise"}


def locomotion_id(base: str, noise: str) -> str:
    """The registered id of a locomotion task, e.g. ``locomotion_id("Hopper", "mod")``."""
    return f"lmap/{base}{_NOISE_NAMES[noise]}-v0"


def register_all() -> None:
    # String entry points keep the specs serialisable (Minari stores them as JSON).
    for base, levels in NOISE_BOUNDS.items():
        for noise in levels:
            env_id = locomotion_id(base, noise)
            if env_id not in gym.registry:
                # The base v5 env already carries its 1000-step TimeLimit.
                gym.register(env_id, entry_point="lmap_client.envs.mujoco_noise:NoisyLocomotion",
                             kwargs={"base": base, "noise": noise})
    if HIV_ID not in gym.registry:
        # The env never terminates by itself; step 50 is a TimeLimit truncation (see envs/hiv.py).
        gym.register(HIV_ID, entry_point="lmap_client.envs.hiv:HIVTreatment", max_episode_steps=50)
    if CURRENCY_ID not in gym.registry:
        # Terminates by itself at t == horizon (20), a true terminal since t is observed (envs/currency.py).
        gym.register(CURRENCY_ID, entry_point="lmap_client.envs.currency:CurrencyExchange")


register_all()

__all__ = [
    "CURRENCY_ID",
    "HIV_ID",
    "NOISE_BOUNDS",
    "CurrencyExchange",
    "EnvProfile",
    "HIVTreatment",
    "NoisyLocomotion",
    "env_profile",
    "locomotion_id",
    "register_all",
]


@dataclass(frozen=True)
class EnvProfile:
    """What the dataset tools need to know about an lmap environment id."""

    env_id: str
    domain: str  # "hopper", "walker2d", "halfcheetah", "hiv", "currency": the score-table key
    max_episode_steps: int
    mujoco: bool
    noise_level: str
    noise_scale: float


def env_profile(env_id: str) -> EnvProfile:
    """The profile of a registered ``lmap/`` id; ValueError for any other id."""
    if env_id == HIV_ID:
        return EnvProfile(env_id, "hiv", 50, False, "dosage", hiv.DOSAGE_NOISE)
    if env_id == CURRENCY_ID:
        return EnvProfile(env_id, "currency", currency.HORIZON, False, "ou-rate", currency.PRICE_SIGMA)
    for base, levels in NOISE_BOUNDS.items():
        for noise, bound in levels.items():
            if env_id == locomotion_id(base, noise):
                return EnvProfile(env_id, base.lower(), 1000, True, noise, bound)
    raise ValueError(f"env_id: {env_id!r} is not an lmap environment")
