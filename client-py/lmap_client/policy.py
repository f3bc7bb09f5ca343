"""A SAC actor that runs on numpy alone: tanh-squashed Gaussian over a ReLU MLP.

The weights are the ones stable-baselines3's SAC learns (``actor.latent_pi``, ``actor.mu``,
``actor.log_std``), exported to a small ``.npz`` so that datasets can be rebuilt without torch.
The same file holds the offline baselines' actors (``baselines/export.py``); a deterministic one
(d3rlpy's BC) says so in its metadata (``"policy": "deterministic"``) and has no spread to sample.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float32]
Layer = tuple[Array, Array]  # (W [out, in], b [out])

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0


class ActorPolicy:
    """layers: [(W, b), ...] hidden ReLU layers; mu and log_std heads map the last hidden to actions."""

    def __init__(self, layers: list[Layer], mu: Layer, log_std: Layer, meta: dict[str, Any] | None = None) -> None:
        self.layers = layers
        self.mu = mu
        self.log_std = log_std
        self.meta = meta or {}

    @property
    def deterministic(self) -> bool:
        """A policy trained without a spread (its log_std head is a placeholder): always tanh(mu)."""
        return self.meta.get("policy") == "deterministic"

    @property
    def obs_dim(self) -> int:
        return int(self.layers[0][0].shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.mu[0].shape[0])

    def _heads(self, obs: npt.ArrayLike) -> tuple[Array, Array]:
        h = np.asarray(obs, dtype=np.float32)
        for w, b in self.layers:
            h = np.maximum(h @ w.T + b, 0.0)
        mu = h @ self.mu[0].T + self.mu[1]
        log_std = np.clip(h @ self.log_std[0].T + self.log_std[1], LOG_STD_MIN, LOG_STD_MAX)
        return mu, log_std

    def act(self, obs: npt.ArrayLike, rng: np.random.Generator | None = None) -> tuple[Array, float]:
        """An action in [-1, 1]^A and its log-probability; deterministic (tanh(mu)) when rng is None
        or the policy is (sampling its placeholder log_std would add noise it never had)."""
        mu, log_std = self._heads(obs)
        if rng is None or self.deterministic:
            return np.tanh(mu), float("nan")
        std = np.exp(log_std)
        eps = rng.standard_normal(mu.shape).astype(np.float32)
        pre = mu + std * eps
        action = np.tanh(pre)
        gauss = -0.5 * eps**2 - log_std - 0.5 * np.log(2.0 * np.pi)
        # The log-det of tanh in its numerically stable form.
        log_det = 2.0 * (np.log(2.0) - pre - np.logaddexp(0.0, -2.0 * pre))
        return action, float(np.sum(gauss - log_det))

    def save(self, path: str | Path) -> None:
        arrays: dict[str, npt.NDArray[Any]] = {}
        for i, (w, b) in enumerate(self.layers):
            arrays[f"hidden{i}.weight"], arrays[f"hidden{i}.bias"] = w, b
        arrays["mu.weight"], arrays["mu.bias"] = self.mu
        arrays["log_std.weight"], arrays["log_std.bias"] = self.log_std
        arrays["meta"] = np.frombuffer(json.dumps(self.meta, sort_keys=True).encode(), dtype=np.uint8)
        np.savez_compressed(path, allow_pickle=False, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> ActorPolicy:
        with np.load(path) as z:
            n_hidden = sum(1 for k in z.files if k.startswith("hidden") and k.endswith(".weight"))
            layers = [(z[f"hidden{i}.weight"], z[f"hidden{i}.bias"]) for i in range(n_hidden)]
            meta = json.loads(bytes(z["meta"]).decode()) if "meta" in z.files else {}
            return cls(layers, (z["mu.weight"], z["mu.bias"]), (z["log_std.weight"], z["log_std.bias"]), meta)

    @classmethod
    def from_sb3(cls, model: Any, meta: dict[str, Any] | None = None) -> ActorPolicy:
        """Export the actor of a stable-baselines3 SAC model."""
        actor = model.policy.actor
        linears = [m for m in actor.latent_pi if hasattr(m, "weight")]

        def t(p: Any) -> Array:
            return np.asarray(p.detach().cpu().numpy(), dtype=np.float32)

        layers = [(t(m.weight), t(m.bias)) for m in linears]
        return cls(layers, (t(actor.mu.weight), t(actor.mu.bias)),
                   (t(actor.log_std.weight), t(actor.log_std.bias)), meta)
