"""Stochastic MuJoCo locomotion: the 1R2R horizontal-push random walk on gymnasium v5 bases.

At every agent step, before the physics substeps, a horizontal force F follows a bounded random walk
F <- clip(F + U(-1, 1) * 0.1 * bound, -bound, bound) and is applied along world x at every body.
F restarts at 0 on each reset. The walk has its own seeded generator, so episodes are reproducible
and independent of the environment's reset noise. With noise "none" the wrapper is the base
environment exactly, except for the v3 reward-scale fix below (which the base never triggers for
HalfCheetah, since it never terminates).

Reward scale: gymnasium v5 gives no healthy reward on the terminating step; v3 (and therefore D4RL
and 1R2R) gave +1. The wrapper adds +1 on a terminating step so returns match the D4RL references.
"""

from __future__ import annotations

from typing import Any, SupportsFloat, cast

import gymnasium as gym
import numpy as np
import numpy.typing as npt

# Force bounds in newtons, per base environment and noise level (1R2R's mod/high classes).
NOISE_BOUNDS: dict[str, dict[str, float]] = {
    "Hopper": {"none": 0.0, "mod": 2.5, "high": 5.0},
    "Walker2d": {"none": 0.0, "mod": 7.0, "high": 12.0},
    "HalfCheetah": {"none": 0.0},
}
NOISE_STEP = 0.1
# Added to the reset seed for the force generator, so env and force streams differ.
FORCE_SEED_OFFSET = 1_000_000

_BASE_KWARGS: dict[str, dict[str, Any]] = {
    "Hopper": {},
    # walker2d.xml keeps the v2-v4 foot frictions (0.9 / 1.9) of the D4RL and 1R2R data.
    "Walker2d": {"xml_file": "walker2d.xml"},
    "HalfCheetah": {},
}


class NoisyLocomotion(gym.Wrapper[npt.NDArray[np.float64], npt.NDArray[np.float32], npt.NDArray[np.float64],
                                  npt.NDArray[np.float32]]):
    """A gymnasium v5 locomotion task with the 1R2R random-walk push and the v3 reward scale."""

    def __init__(self, base: str, noise: str = "none", seed: int | None = None, **kwargs: Any) -> None:
        if base not in NOISE_BOUNDS:
            raise ValueError(f"base: unknown locomotion task {base!r}; expected one of {sorted(NOISE_BOUNDS)}")
        if noise not in NOISE_BOUNDS[base]:
            raise ValueError(f"noise: {base} has levels {sorted(NOISE_BOUNDS[base])}, not {noise!r}")
        env = gym.make(f"{base}-v5", **{**_BASE_KWARGS[base], **kwargs})
        super().__init__(env)
        self.base = base
        self.noise = noise
        self.bound = NOISE_BOUNDS[base][noise]
        self.force = 0.0
        self._force_rng = np.random.default_rng(None if seed is None else seed + FORCE_SEED_OFFSET)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[npt.NDArray[np.float64], dict[str, Any]]:
        if seed is not None:
            self._force_rng = np.random.default_rng(seed + FORCE_SEED_OFFSET)
        obs, info = self.env.reset(seed=seed, options=options)
        self.force = 0.0
        self._data().xfrc_applied[:] = 0.0
        info["force"] = self.force
        return obs, info

    def _data(self) -> Any:
        """The base MuJoCo env's ``mujoco.MjData`` (untyped)."""
        return cast(Any, self.unwrapped).data

    def step(self, action: npt.NDArray[np.float32]
             ) -> tuple[npt.NDArray[np.float64], SupportsFloat, bool, bool, dict[str, Any]]:
        if self.bound > 0.0:
            step = self.bound * NOISE_STEP
            self.force = float(np.clip(self.force + self._force_rng.uniform(-1.0, 1.0) * step, -self.bound, self.bound))
            xfrc = self._data().xfrc_applied
            xfrc[:] = 0.0
            xfrc[:, 0] = self.force
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated:
            reward = float(reward) + 1.0
        info["force"] = self.force
        return obs, reward, terminated, truncated, info
