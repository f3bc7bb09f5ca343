"""HIV treatment: the 1R2R continuous-action, stochastic version of Ernst et al. (2006).

State (raw units, this order): s = (T1, T2, T1*, T2*, V, E) — uninfected CD4+ T cells, uninfected
macrophages, infected T cells, infected macrophages, free virus, cytotoxic T cells. The observation is
log10(s). Every episode starts from the deterministic unhealthy steady state
s0 = (163573, 5, 11945, 46, 63919, 24); a decision step lasts 20 days and is integrated with
``scipy.integrate.odeint(dsdt, s, [0, 20], mxstep=1000)`` (the last point is the next state).

Action a in [-1, 1]^2, mapped to drug efficacies (RTI eps1, PI eps2), constant over the step:

1. nominal: eps_i = (a_i + 1) / 2 * 0.7 for both drugs;
2. multiplicative dosage noise: eps_i <- eps_i * (1 + N(0, 0.15^2)), drawn for eps1 then eps2, from
   the environment's own generator (``self.np_random``, seeded by ``reset(seed=...)``);
3. clip: eps1 in [0, 1.3 * 0.7 = 0.91], eps2 in [0, 1.3 * 0.3 = 0.39].

Reward, on the new raw state and the noisy clipped efficacies:
r = (-0.1 V - 2e4 eps1^2 - 2e3 eps2^2 + 1e3 E) / 1e6 - 1.

Quirks of the 1R2R code that are kept, so that the dynamics match the 1R2R ``hivtreatment`` data:

- eps2's nominal scale uses 0.7 (1R2R's ``max_eps1``) although its clip uses 0.3 (``max_eps2``), so
  eps2 saturates at 0.39 for a1 above about 0.11;
- ``mxstep=1000``: on stiff steps odeint gives up early ("excess work done") and returns its last
  iterate; the same call is kept for fidelity and its ODEintWarning is suppressed;
- the observation is log10 of the raw state, without clipping to the declared Box(-5, 8);
- no reset randomness (the only stochasticity is the dosage noise).

Changed on purpose (1R2R used the global ``np.random``): the noise comes from the seeded
``self.np_random``, so an episode is reproducible from its reset seed.

Time limit (lmap's decision): the 1R2R env returns ``terminal=True`` when t == 50, although nothing
happens to the patient then and time is not in the observation. Here the environment never
terminates; ``gymnasium.make("lmap/HIVTreatment-v0")`` adds a 50-step TimeLimit, so step 50 has
``terminated=False, truncated=True``, and lmap datasets record ``terminals=0, timeouts=1`` there.
A value function must therefore bootstrap through step 50, as for the locomotion time limit. The 1R2R
pickle importer converts its horizon terminals to timeouts (``horizon_terminals_are_timeouts``) so that
imported and regenerated HIV data agree.
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from scipy.integrate import ODEintWarning, odeint

HORIZON = 50
DT_DAYS = 20.0
INITIAL_STATE = np.array([163573.0, 5.0, 11945.0, 46.0, 63919.0, 24.0])
DOSAGE_NOISE = 0.15
MAX_NOISE = 0.3
MAX_EPS1 = 0.7
MAX_EPS2 = 0.3

# Model parameters (Ernst et al. 2006, as in 1R2R).
PARAMS = {"lambda1": 1e4, "lambda2": 31.98, "d1": 0.01, "d2": 0.01, "f": 0.34, "k1": 8e-7, "k2": 1e-4,
          "delta": 0.7, "m1": 1e-5, "m2": 1e-5, "NT": 100.0, "c": 13.0, "rho1": 1.0, "rho2": 1.0, "lambdaE": 1.0,
          "bE": 0.3, "Kb": 100.0, "d_E": 0.25, "Kd": 500.0, "deltaE": 0.1}


def dsdt(s: np.ndarray, t: float, eps1: float, eps2: float) -> np.ndarray:
    """Time derivative of the raw state (days^-1) under constant efficacies."""
    p = PARAMS
    T1, T2, T1s, T2s, V, E = s
    infected = T1s + T2s
    infect_t = (1.0 - eps1) * p["k1"] * V * T1
    infect_m = (1.0 - p["f"] * eps1) * p["k2"] * V * T2
    return np.array([
        p["lambda1"] - p["d1"] * T1 - infect_t,
        p["lambda2"] - p["d2"] * T2 - infect_m,
        infect_t - p["delta"] * T1s - p["m1"] * E * T1s,
        infect_m - p["delta"] * T2s - p["m2"] * E * T2s,
        (1.0 - eps2) * p["NT"] * p["delta"] * infected - p["c"] * V
        - ((1.0 - eps1) * p["rho1"] * p["k1"] * T1 + (1.0 - p["f"] * eps1) * p["rho2"] * p["k2"] * T2) * V,
        p["lambdaE"] + p["bE"] * infected / (infected + p["Kb"]) * E
        - p["d_E"] * infected / (infected + p["Kd"]) * E - p["deltaE"] * E,
    ])


def efficacies(action: npt.ArrayLike, noise: np.ndarray) -> tuple[float, float]:
    """Noisy clipped (eps1, eps2) for an action and the two standard-normal-scaled draws N(0, 0.15^2)."""
    a = np.asarray(action, dtype=np.float64).reshape(2)
    eps1 = (a[0] + 1.0) / 2.0 * MAX_EPS1
    eps2 = (a[1] + 1.0) / 2.0 * MAX_EPS1  # sic: 1R2R scales the PI dose by max_eps1 (kept)
    eps1 *= 1.0 + noise[0]
    eps2 *= 1.0 + noise[1]
    eps1 = float(np.clip(eps1, 0.0, (1.0 + MAX_NOISE) * MAX_EPS1))
    eps2 = float(np.clip(eps2, 0.0, (1.0 + MAX_NOISE) * MAX_EPS2))
    return eps1, eps2


def integrate(state: np.ndarray, eps1: float, eps2: float) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ODEintWarning)
        out: np.ndarray = odeint(dsdt, state, [0.0, DT_DAYS], args=(eps1, eps2), mxstep=1000)[-1]
        return out


def reward_of(state: np.ndarray, eps1: float, eps2: float) -> float:
    V, E = state[4], state[5]
    return float((-0.1 * V - 2e4 * eps1**2 - 2e3 * eps2**2 + 1e3 * E) / 1e6 - 1.0)


class HIVTreatment(gym.Env[npt.NDArray[np.float64], npt.NDArray[np.float32]]):
    """See the module docstring. Observation log10(state) (float64, 6), action Box(-1, 1, (2,))."""

    metadata = {"render_modes": []}  # noqa: RUF012  (gymnasium.Env declares it an instance attribute)

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-5.0, 8.0, shape=(6,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.state = INITIAL_STATE.copy()
        self.t = 0

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[npt.NDArray[np.float64], dict[str, Any]]:
        super().reset(seed=seed)
        self.state = INITIAL_STATE.copy()
        self.t = 0
        return np.log10(self.state), {"t": 0}

    def step(self, action: npt.ArrayLike) -> tuple[npt.NDArray[np.float64], float, bool, bool, dict[str, Any]]:
        self.t += 1
        noise = np.array([self.np_random.normal(scale=DOSAGE_NOISE), self.np_random.normal(scale=DOSAGE_NOISE)])
        eps1, eps2 = efficacies(action, noise)
        self.state = integrate(self.state, eps1, eps2)
        reward = reward_of(self.state, eps1, eps2)
        info = {"t": self.t, "eps1": eps1, "eps2": eps2}
        # Never terminates by itself: the 50-step limit is a TimeLimit truncation (module docstring).
        return np.log10(self.state), reward, False, False, info
