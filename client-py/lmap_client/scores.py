"""Scores: D4RL normalisation, CVaR and mean ± standard error.

Locomotion uses the D4RL constants for every noise level (as L-MAP does). HIV and currency have no
frozen constants yet: report raw returns and CVaR; ``normalized_score`` refuses those domains unless
the caller passes its own (measured, frozen) reference pair.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, overload

import numpy as np
import numpy.typing as npt

# Returns: a list or a 1-d array of floats.
Returns = Sequence[float] | npt.NDArray[Any]

# D4RL gym_mujoco ref_min_score (random policy) / ref_max_score (expert), per domain.
D4RL_REF: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
    "halfcheetah": (-280.178953, 12135.0),
}


def domain_of(name: str) -> str:
    """'hopper' for 'lmap/HopperModNoise-v0', 'hopper-medium-v2', 'Hopper'; ValueError if no domain matches."""
    lowered = name.lower()
    for domain in ("halfcheetah", "walker2d", "hopper"):
        if domain in lowered or (domain == "walker2d" and "walker" in lowered):
            return domain
    if "hiv" in lowered:
        return "hiv"
    if "currency" in lowered:
        return "currency"
    raise ValueError(f"no score domain for {name!r}")


def reference_scores(name: str) -> tuple[float, float]:
    domain = domain_of(name)
    if domain not in D4RL_REF:
        raise ValueError(f"{name!r}: no frozen reference scores for domain {domain!r}; report raw returns and CVaR")
    return D4RL_REF[domain]


@overload
def normalized_score(name: str, returns: float, ref: tuple[float, float] | None = None) -> float: ...
@overload
def normalized_score(name: str, returns: Returns,
                     ref: tuple[float, float] | None = None) -> npt.NDArray[np.float64]: ...
def normalized_score(name: str, returns: float | Returns,
                     ref: tuple[float, float] | None = None) -> float | npt.NDArray[np.float64]:
    """100 (R - R_random) / (R_expert - R_random), elementwise; ``ref`` overrides the D4RL pair.

    A float for one return, an array for a sequence of them."""
    lo, hi = ref if ref is not None else reference_scores(name)
    r = np.asarray(returns, dtype=np.float64)
    out = 100.0 * (r - lo) / (hi - lo)
    return float(out) if out.ndim == 0 else out


def cvar(returns: Returns, alpha: float = 0.1) -> float:
    """Mean of the worst ceil(alpha * n) returns (at least one): CVaR_alpha of the return distribution."""
    r = np.sort(np.asarray(returns, dtype=np.float64))
    if r.size == 0:
        raise ValueError("cvar of no returns")
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"alpha must lie in (0, 1], not {alpha}")
    k = max(1, math.ceil(alpha * r.size - 1e-9))
    return float(r[:k].mean())


def mean_stderr(values: Returns) -> tuple[float, float]:
    """Mean and standard error std(ddof=1)/sqrt(n); the error is 0 for a single value."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        raise ValueError("mean of no values")
    if v.size == 1:
        return float(v[0]), 0.0
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size))


def summarize(returns: Returns, name: str | None = None, alpha: float = 0.1) -> dict[str, float]:
    """Mean ± s.e., CVaR_alpha, min/max of raw returns; D4RL-normalised mean ± s.e. where the domain has one."""
    mean, se = mean_stderr(returns)
    out = {"episodes": float(len(returns)), "return_mean": mean, "return_stderr": se,
           f"return_cvar{alpha:g}": cvar(returns, alpha), "return_min": float(np.min(returns)),
           "return_max": float(np.max(returns))}
    if name is not None:
        try:
            norm = normalized_score(name, returns)
        except ValueError:
            return out
        out["normalized_mean"], out["normalized_stderr"] = mean_stderr(np.atleast_1d(norm))
    return out
