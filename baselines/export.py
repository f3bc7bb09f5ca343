"""Export a d3rlpy actor (BC / IQL / CQL with the default ReLU VectorEncoder) to lmap's ActorPolicy .npz.

The deterministic action of all three is ``tanh(mu(encoder(obs)))``, which ActorPolicy computes with
``--deterministic``; BC's actor has no spread, so its file says ``"policy": "deterministic"`` and is never
sampled (IQL's and CQL's say ``"gaussian"``).  The export checks itself: the saved file is loaded back
with the project's own ``lmap_client.policy.ActorPolicy`` and compared with d3rlpy's ``predict`` on
dataset observations; it raises when the max abs difference exceeds ``TOLERANCE``.

Standalone use (re-export a saved model)::

    .venv-baselines/bin/python baselines/export.py --model runs/baselines/medium/iql-s0/model.d3 \
        --data data/hopper-mod-medium.hdf5 --out baselines/policies/hopper-mod-medium/iql-s0.npz
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np

TOLERANCE = 1e-4
N_CHECK = 5000
_POLICY_PY = Path(__file__).resolve().parents[1] / "client-py" / "lmap_client" / "policy.py"


def _actor_policy_class():
    """lmap_client.policy.ActorPolicy, loaded from its file: lmap_client is not installed in this venv (its
    pinned gymnasium 1.4 conflicts with d3rlpy's gymnasium 1.0), and policy.py needs numpy only."""
    spec = importlib.util.spec_from_file_location("lmap_client_policy", _POLICY_PY)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.ActorPolicy


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float32).copy()


def actor_arrays(algo):
    """(layers, mu, log_std, kind) of a d3rlpy deterministic or Gaussian actor with a ReLU VectorEncoder;
    kind is "deterministic" (log_std a zero placeholder, never to be sampled) or "gaussian"."""
    import torch
    from d3rlpy.models.torch.encoders import VectorEncoder
    from d3rlpy.models.torch.policies import DeterministicPolicy, NormalPolicy

    if algo.observation_scaler is not None or algo.action_scaler is not None:
        raise ValueError("observation/action scalers are not folded into the export")
    policy = algo.impl.policy
    enc = policy._encoder
    if type(enc) is not VectorEncoder:
        raise ValueError(f"unsupported encoder {type(enc).__name__}")
    mods = list(enc._layers)
    layers = []
    for i in range(0, len(mods), 2):
        lin, act = mods[i], mods[i + 1] if i + 1 < len(mods) else None
        if not isinstance(lin, torch.nn.Linear) or not isinstance(act, torch.nn.ReLU):
            raise ValueError(f"encoder is not Linear/ReLU pairs: {mods}")
        layers.append((_np(lin.weight), _np(lin.bias)))
    act_dim = algo.impl.action_size
    hidden = layers[-1][0].shape[0]
    if isinstance(policy, DeterministicPolicy):
        mu = (_np(policy._fc.weight), _np(policy._fc.bias))
        log_std = (np.zeros((act_dim, hidden), np.float32), np.zeros(act_dim, np.float32))
        kind = "deterministic"
    elif isinstance(policy, NormalPolicy):
        mu = (_np(policy._mu.weight), _np(policy._mu.bias))
        if policy._use_std_parameter:
            # State-independent: logstd = min + sigmoid(p) * (max - min), written as the bias of a zero layer.
            p = torch.sigmoid(policy._logstd.detach())
            eff = policy._min_logstd + p * (policy._max_logstd - policy._min_logstd)
            log_std = (np.zeros((act_dim, hidden), np.float32), _np(eff).reshape(act_dim))
        else:
            # ActorPolicy clips to [-20, 2]; d3rlpy clamps to [min_logstd, max_logstd] (only sampling uses it).
            log_std = (_np(policy._logstd.weight), _np(policy._logstd.bias))
        kind = "gaussian"
    else:
        raise ValueError(f"unsupported policy {type(policy).__name__}")
    return layers, mu, log_std, kind


def export_actor(algo, observations: np.ndarray, path: str | os.PathLike, meta: dict | None = None,
                 n_check: int = N_CHECK, seed: int = 12345) -> dict:
    """Write the .npz, reload it with ActorPolicy and check it against ``algo.predict``; raise on mismatch."""
    ActorPolicy = _actor_policy_class()
    layers, mu, log_std, kind = actor_arrays(algo)
    ActorPolicy(layers, mu, log_std, {**(meta or {}), "policy": kind}).save(path)
    loaded = ActorPolicy.load(path)

    rng = np.random.default_rng(seed)
    idx = rng.choice(len(observations), size=min(n_check, len(observations)), replace=False)
    x = np.ascontiguousarray(observations[idx], dtype=np.float32)
    ref = np.asarray(algo.predict(x), dtype=np.float64)
    ours = np.stack([loaded.act(o, None)[0] for o in x]).astype(np.float64)  # one obs at a time, as evaluate does
    diff = float(np.max(np.abs(ours - ref)))
    print(f"export check: {len(x)} dataset observations, max |ActorPolicy - d3rlpy.predict| = {diff:.3e} "
          f"(tolerance {TOLERANCE:g})", flush=True)
    if not np.isfinite(diff) or diff > TOLERANCE:
        raise RuntimeError(f"exported actor disagrees with d3rlpy.predict: max abs diff {diff:.3e} > {TOLERANCE:g}")
    return {"n_obs": len(x), "max_abs_diff": diff, "tolerance": TOLERANCE,
            "hidden_layers": [int(w.shape[0]) for w, _ in layers]}


def main() -> int:
    import argparse

    import h5py

    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    import d3rlpy
    import torch

    torch.set_num_threads(1)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="a d3rlpy model.d3 (algo.save)")
    ap.add_argument("--data", required=True, help="hdf5 whose observations are used for the check")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    algo = d3rlpy.load_learnable(args.model, device="cpu:0")
    with h5py.File(args.data, "r") as h:
        obs = h["observations"][:].astype(np.float32)
    meta = {"source": "d3rlpy", "algo": type(algo).__name__.lower(), "d3rlpy": d3rlpy.__version__,
            "dataset": os.path.basename(args.data)}
    print(export_actor(algo, obs, args.out, meta))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
