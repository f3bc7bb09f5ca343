"""Currency exchange: the 1R2R optimal-liquidation toy (Almgren & Chriss 2001; Bao & Liu 2019).

State = observation = (t, m, p): step index, money still to convert (starts at 100), exchange rate.
Reset: t = 0, m = 100, p ~ N(1.0, 0.05^2). Action a in [-1, 1]; the fraction converted this step is
q = clip(a, 0, 1) (a <= 0 waits). Step: m' = m (1 - q); reward = (m - m') p, at the *current* rate;
p' = clip(p + 0.05 (1.5 - p) + 0.2 sqrt(dt) N(0, 1), 0, 5) with dt = 1 (an Euler-discretised
Ornstein-Uhlenbeck rate); t' = t + 1. Money not converted by the horizon earns nothing.

Horizon (lmap's decision): H = 20, 1R2R's ``num_steps`` and therefore the horizon of its
``currencyexchange-random-v0`` data. (L-MAP's copy uses 50; evaluating a policy trained on H = 20 data
with H = 50 puts it in states with t > 20 that the data never contains.) ``horizon=50`` can be passed
to ``gymnasium.make`` to reproduce L-MAP's variant.

Termination: the episode ends with ``terminated=True`` when round(t') == H or m' < 0.1, as in 1R2R.
Unlike HIV's time limit this is a true terminal: t is part of the state and the value after the
horizon is 0, so no bootstrapping is wanted; datasets record ``terminals=1, timeouts=0`` there.

Kept from 1R2R: the declared observation bounds (0, 0, 0)-(H, 100, 5) and the rate clip [0, 5]. Changed
on purpose: the randomness comes from the seeded ``self.np_random`` (1R2R used the global
``np.random``), drawn in this order: the initial rate at reset, one N(0, 1) per step.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt

HORIZON = 20
INITIAL_MONEY = 100.0
INIT_PRICE_MU, INIT_PRICE_SIGMA = 1.0, 0.05
PRICE_MU, PRICE_SIGMA, PRICE_THETA = 1.5, 0.2, 0.05
DT = 1.0
MIN_MONEY = 0.1


class CurrencyExchange(gym.Env[npt.NDArray[np.float64], npt.NDArray[np.float32]]):
    """See the module docstring. Observation (t, m, p) float64, action Box(-1, 1, (1,))."""

    metadata = {"render_modes": []}  # noqa: RUF012  (gymnasium.Env declares it an instance attribute)

    def __init__(self, horizon: int = HORIZON) -> None:
        self.horizon = int(horizon)
        self.observation_space = gym.spaces.Box(np.zeros(3), np.array([float(self.horizon), 100.0, 5.0]),
                                                dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.state = np.array([0.0, INITIAL_MONEY, INIT_PRICE_MU])

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[npt.NDArray[np.float64], dict[str, Any]]:
        super().reset(seed=seed)
        price = self.np_random.normal(loc=INIT_PRICE_MU, scale=INIT_PRICE_SIGMA)
        self.state = np.array([0.0, INITIAL_MONEY, float(price)])
        return self.state.copy(), {}

    def step(self, action: npt.ArrayLike) -> tuple[npt.NDArray[np.float64], float, bool, bool, dict[str, Any]]:
        t, m, p = self.state
        q = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], 0.0, 1.0))
        m_next = m * (1.0 - q)
        reward = float((m - m_next) * p)
        p_next = p + PRICE_THETA * (PRICE_MU - p) + PRICE_SIGMA * self.np_random.normal() * np.sqrt(DT)
        p_next = float(np.clip(p_next, 0.0, 5.0))
        t_next = t + 1.0
        terminated = bool(int(np.round(t_next)) == self.horizon or m_next < MIN_MONEY)
        self.state = np.array([t_next, m_next, p_next])
        return self.state.copy(), reward, terminated, False, {"converted": q}
