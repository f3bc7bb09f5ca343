"""Offline datasets in the D4RL HDF5 layout: write, read, validate, import.

Layout (one flat HDF5 file, rows in time order, episodes concatenated, N rows):

=============================  ============  ============================================================
key                            dtype         shape / meaning
=============================  ============  ============================================================
``observations``               float32       (N, obs_dim)
``actions``                    float32       (N, act_dim)
``rewards``                    float32       (N,)
``terminals``                  bool          (N,) true termination only (an absorbing state)
``timeouts``                   bool          (N,) the episode was cut here (time limit, or end of data)
``next_observations``          float32       (N, obs_dim)
``infos/qpos``, ``infos/qvel``  float32       (N, nq), (N, nv): MuJoCo state *before* the step (rollouts)
``infos/action_log_probs``     float32       (N,) log-density of the behaviour action (rollouts)
``metadata/*``                 scalars       see ``REQUIRED_METADATA``; ``metadata/policy/*`` actor weights
=============================  ============  ============================================================

Conventions: a row is never both terminal and timeout; every episode ends in a row with one of
the two, including the last, cut episode of a file (``metadata/last_episode_cut``); within an
episode ``next_observations[i] == observations[i + 1]``. Scalars are read with ``ds[()]``.

The validator (:func:`validate_file`, CLI ``python -m lmap_client.collect validate FILE``) checks all
of that and names the key and the problem. The importers turn local D4RL HDF5 files, 1R2R pickles and
Minari datasets into the same layout.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import pickle
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import h5py
import numpy as np

CORE_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations")
FLOAT_KEYS = ("observations", "actions", "rewards", "next_observations")
BOOL_KEYS = ("terminals", "timeouts")
INFO_KEYS = ("infos/qpos", "infos/qvel", "infos/action_log_probs")
# Every lmap dataset carries these under metadata/ (unknown values are -1 or "unknown", never NaN).
REQUIRED_METADATA = (
    "env_id", "source", "noise_level", "noise_scale", "seed", "n_transitions", "n_episodes",
    "max_episode_steps", "behaviour_return_mean", "sac_steps", "last_episode_cut",
    "gymnasium_version", "mujoco_version", "numpy_version", "h5py_version", "lmap_client_version",
)
# Sources whose rows come from lmap's own collectors (stricter checks than for imports).
OWN_SOURCES = ("rollout", "random", "replay", "concat")


class DatasetError(ValueError):
    """A dataset that does not pass the validator; ``problems`` lists every finding."""

    def __init__(self, where: str, problems: list[str]):
        self.problems = problems
        super().__init__(f"{where}: " + "; ".join(problems))


@dataclass
class Dataset:
    """arrays: flat keys ('observations', 'infos/qpos', ...); metadata: keys below metadata/ ('env_id',
    'policy/mu.weight')."""

    arrays: dict[str, np.ndarray]
    metadata: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.arrays["observations"])

    def episode_ends(self) -> np.ndarray:
        return np.flatnonzero(self.arrays["terminals"] | self.arrays["timeouts"])

    def episodes(self) -> list[slice]:
        """Row slices of the episodes, split after every terminal or timeout (and at the end)."""
        out, start = [], 0
        for end in self.episode_ends():
            out.append(slice(start, int(end) + 1))
            start = int(end) + 1
        if start < len(self):
            out.append(slice(start, len(self)))
        return out

    def episode_returns(self, complete_only: bool = False) -> np.ndarray:
        """Undiscounted returns; complete_only drops episodes cut by the end of the data or a concatenation."""
        rewards = self.arrays["rewards"].astype(np.float64)
        cut = self.cut_rows()
        return np.array([rewards[s].sum() for s in self.episodes()
                         if not (complete_only and (s.stop - 1) in cut)])

    def cut_rows(self) -> set[int]:
        """Rows where an episode was cut by the collector (end of data), not by the environment."""
        rows = {int(r) for r in np.atleast_1d(self.metadata.get("cut_rows", np.zeros(0, np.int64)))}
        if self.metadata.get("last_episode_cut", False):
            rows.add(len(self) - 1)
        return rows


def library_versions() -> dict[str, str]:
    import gymnasium

    from . import __version__

    try:
        import mujoco

        mujoco_version = mujoco.__version__
    except ImportError:  # pragma: no cover - mujoco is a dependency
        mujoco_version = "absent"
    return {"gymnasium_version": gymnasium.__version__, "mujoco_version": mujoco_version,
            "numpy_version": np.__version__, "h5py_version": h5py.__version__, "lmap_client_version": __version__}


def count_episodes(terminals: np.ndarray, timeouts: np.ndarray) -> int:
    ends = np.asarray(terminals) | np.asarray(timeouts)
    return int(ends.sum()) + int(len(ends) > 0 and not ends[-1])


def finalize(arrays: dict[str, np.ndarray], metadata: dict[str, Any]) -> Dataset:
    """Cast to the layout's dtypes, mark a cut last episode as a timeout, fill sizes, returns and versions."""
    out: dict[str, np.ndarray] = {}
    for key, value in arrays.items():
        value = np.asarray(value)
        if key in BOOL_KEYS:
            value = value.reshape(-1).astype(bool)
        elif key in ("rewards", "infos/action_log_probs"):
            value = value.reshape(-1).astype(np.float32)
        elif np.issubdtype(value.dtype, np.floating):
            value = value.astype(np.float32)
        out[key] = np.ascontiguousarray(value)
    meta = dict(metadata)
    n = len(out["observations"])
    cut = bool(n > 0 and not (out["terminals"][-1] or out["timeouts"][-1]))
    if cut:
        out["timeouts"] = out["timeouts"].copy()
        out["timeouts"][-1] = True
    meta["last_episode_cut"] = bool(meta.get("last_episode_cut", False) or cut)
    meta["n_transitions"] = n
    meta["n_episodes"] = count_episodes(out["terminals"], out["timeouts"])
    ds = Dataset(out, meta)
    returns = ds.episode_returns(complete_only=True)
    if returns.size == 0:  # only cut episodes: use them rather than report nothing
        returns = ds.episode_returns()
    meta.setdefault("behaviour_return_mean", float(returns.mean()) if returns.size else 0.0)
    meta.setdefault("behaviour_complete_episodes", len(ds.episode_returns(complete_only=True)))
    for key, version in library_versions().items():
        meta.setdefault(key, version)
    if meta.get("source") in OWN_SOURCES:  # the rows were computed here: by which kernels
        from . import kernels

        for key, kernel in kernels.in_use().items():
            meta.setdefault(key, kernel)
    return ds


def content_digest(ds: Dataset) -> str:
    """sha256 of the core arrays alone: equal for two builds of the same rows, whatever versions the
    files record (the file's own digest changes with its metadata)."""
    h = hashlib.sha256()
    for key in CORE_KEYS:
        a = np.ascontiguousarray(ds.arrays[key])
        h.update(f"{key}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return "sha256:" + h.hexdigest()


# ------------------------------------------------------------------------------------------------
# HDF5 I/O


def write_dataset(path: str | Path, ds: Dataset, validate: bool = True) -> Path:
    """Write ``ds`` (validated first unless told otherwise); returns the path."""
    path = Path(path)
    if validate:
        problems = validate_dataset(ds)[0]
        if problems:
            raise DatasetError(str(path), problems)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    with h5py.File(tmp, "w") as f:
        for key, value in ds.arrays.items():
            f.create_dataset(key, data=value)
        for key, value in ds.metadata.items():
            if isinstance(value, str):
                f.create_dataset(f"metadata/{key}", data=value, dtype=h5py.string_dtype())
            else:
                f.create_dataset(f"metadata/{key}", data=np.asarray(value))
    tmp.replace(path)
    return path


def _scalar(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if isinstance(value, np.generic):
        return value.item()
    return value


def read_dataset(path: str | Path) -> Dataset:
    """Read any file in the layout (arrays with ds[:], scalars with ds[()]), lmap's or D4RL's."""
    arrays: dict[str, np.ndarray] = {}
    metadata: dict[str, Any] = {}
    with h5py.File(path, "r") as f:
        def visit(name: str, obj: Any) -> None:
            if not isinstance(obj, h5py.Dataset):
                return
            value = obj[()]
            if name.startswith("metadata/"):
                metadata[name[len("metadata/"):]] = _scalar(value)
            else:
                arrays[name] = value
        f.visititems(visit)
    return Dataset(arrays, metadata)


# ------------------------------------------------------------------------------------------------
# Validation


Spaces = tuple[tuple[int, ...], tuple[int, ...], float, float]


def _env_spaces(env_id: str) -> Spaces | None:
    """(observation shape, action shape, action low, action high) of an lmap env, or None for other ids."""
    from . import envs

    if env_id in _SPACE_CACHE:
        return _SPACE_CACHE[env_id]
    try:
        envs.env_profile(env_id)
    except ValueError:
        return None
    import gymnasium as gym

    env = gym.make(env_id)
    obs_space, act_space = cast(gym.spaces.Box, env.observation_space), cast(gym.spaces.Box, env.action_space)
    spaces = (obs_space.shape, act_space.shape, float(np.min(act_space.low)), float(np.max(act_space.high)))
    env.close()
    _SPACE_CACHE[env_id] = spaces
    return spaces


_SPACE_CACHE: dict[str, Spaces] = {}


def validate_dataset(ds: Dataset) -> tuple[list[str], list[str]]:
    """(errors, warnings) for an in-memory dataset; each message starts with the key it concerns."""
    errors: list[str] = []
    warnings_: list[str] = []
    a, meta = ds.arrays, ds.metadata
    for key in CORE_KEYS:
        if key not in a:
            errors.append(f"{key}: missing")
    for key in REQUIRED_METADATA:
        if key not in meta:
            errors.append(f"metadata/{key}: missing")
    if "observations" not in a:
        return errors, warnings_
    n = len(a["observations"])
    if n == 0:
        errors.append("observations: empty (0 rows)")
        return errors, warnings_

    for key, value in a.items():
        if value.ndim == 0:
            errors.append(f"{key}: a scalar, expected an array of {n} rows")
            continue
        if len(value) != n:
            errors.append(f"{key}: length {len(value)}, expected {n} (the length of observations)")
        if key in BOOL_KEYS:
            if value.dtype != np.bool_:
                errors.append(f"{key}: dtype {value.dtype}, expected bool")
            if value.ndim != 1:
                errors.append(f"{key}: shape {value.shape}, expected ({n},)")
            continue
        if not np.issubdtype(value.dtype, np.number):
            errors.append(f"{key}: dtype {value.dtype}, expected float32")
            continue
        if (key in FLOAT_KEYS or key.startswith("infos/")) and value.dtype != np.float32:
            errors.append(f"{key}: dtype {value.dtype}, expected float32")
        bad = ~np.isfinite(value)
        if bad.any():
            rows = np.flatnonzero(bad.reshape(len(value), -1).any(axis=1))
            errors.append(f"{key}: {int(bad.sum())} NaN/Inf value(s), first at row {int(rows[0])}")

    for key in ("rewards", "infos/action_log_probs"):
        if key in a and a[key].ndim != 1:
            errors.append(f"{key}: shape {a[key].shape}, expected ({n},)")
    for key in ("observations", "actions", "next_observations", "infos/qpos", "infos/qvel"):
        if key in a and a[key].ndim != 2:
            errors.append(f"{key}: shape {a[key].shape}, expected (N, dim)")
    if "next_observations" in a and a["next_observations"].shape != a["observations"].shape:
        errors.append(f"next_observations: shape {a['next_observations'].shape}, expected {a['observations'].shape} "
                      "(the shape of observations)")

    env_id = meta.get("env_id")
    spaces = _env_spaces(env_id) if isinstance(env_id, str) else None
    if spaces is not None:
        obs_shape, act_shape, low, high = spaces
        if a["observations"].shape[1:] != obs_shape:
            dims = ", ".join(map(str, obs_shape))
            errors.append(f"observations: shape {a['observations'].shape}, expected (N, {dims}) for {env_id}")
        if "actions" in a:
            if a["actions"].shape[1:] != act_shape:
                errors.append(f"actions: shape {a['actions'].shape}, expected (N, {', '.join(map(str, act_shape))}) "
                              f"for {env_id}")
            elif np.issubdtype(a["actions"].dtype, np.number):
                outside = int(((a["actions"] < low - 1e-6) | (a["actions"] > high + 1e-6)).sum())
                if outside:
                    errors.append(f"actions: {outside} value(s) outside the action space [{low:g}, {high:g}]")
    if errors:
        return errors, warnings_

    terminals, timeouts = a["terminals"], a["timeouts"]
    both = np.flatnonzero(terminals & timeouts)
    if both.size:
        errors.append(f"terminals/timeouts: {both.size} row(s) flagged as both, first at row {int(both[0])}")
    if not (terminals[-1] or timeouts[-1]):
        errors.append("timeouts: the last row ends no episode (a cut last episode must be marked as a timeout)")
    for key, expected in (("n_transitions", n), ("n_episodes", count_episodes(terminals, timeouts))):
        if key in meta and meta[key] != expected:
            errors.append(f"metadata/{key}: {meta[key]}, expected {expected}")
    for key, value in meta.items():
        if isinstance(value, float) and not math.isfinite(value):
            errors.append(f"metadata/{key}: {value} (not finite)")

    source = str(meta.get("source", ""))
    max_steps = meta.get("max_episode_steps", -1)
    lengths = np.diff(np.concatenate([[-1], ds.episode_ends()]))
    if isinstance(max_steps, int) and max_steps > 0 and lengths.size and lengths.max() > max_steps:
        errors.append(f"terminals/timeouts: an episode of {int(lengths.max())} rows exceeds max_episode_steps "
                      f"{max_steps} (a missing episode boundary)")
    inside = ~(terminals | timeouts)[:-1]
    if inside.any():
        mismatch = np.flatnonzero(inside & np.any(a["next_observations"][:-1] != a["observations"][1:], axis=1))
        if mismatch.size:
            message = (f"next_observations: differs from the next row's observations inside an episode at "
                       f"{mismatch.size} row(s), first at row {int(mismatch[0])}")
            (errors if source in OWN_SOURCES else warnings_).append(message)
    if source in ("rollout", "random") and spaces is not None and isinstance(env_id, str):
        from . import envs

        if envs.env_profile(env_id).mujoco:
            for key in ("infos/qpos", "infos/qvel"):
                if key not in a:
                    errors.append(f"{key}: missing (required for MuJoCo rollouts)")
        if "infos/action_log_probs" not in a:
            errors.append("infos/action_log_probs: missing (required for rollouts)")
    return errors, warnings_


def validate_file(path: str | Path) -> tuple[list[str], list[str]]:
    """(errors, warnings) for a file; an unreadable file gives one error."""
    try:
        ds = read_dataset(path)
    except (OSError, KeyError) as exc:
        return [f"{path}: not a readable HDF5 file ({exc})"], []
    return validate_dataset(ds)


def check_file(path: str | Path) -> Dataset:
    """Read and validate; DatasetError naming every problem if it fails."""
    ds = read_dataset(path)
    errors, _ = validate_dataset(ds)
    if errors:
        raise DatasetError(str(path), errors)
    return ds


def summary(ds: Dataset) -> dict[str, Any]:
    """Per-dataset numbers of the validation checklist (raw and, where defined, D4RL-normalised returns)."""
    from . import scores

    returns = ds.episode_returns(complete_only=True)
    out: dict[str, Any] = {"env_id": ds.metadata.get("env_id"), "transitions": len(ds),
                           "episodes": ds.metadata.get("n_episodes"), "complete_episodes": int(returns.size),
                           "terminated_fraction": float(ds.arrays["terminals"].sum() / max(1, len(ds.episodes()))),
                           "content_sha256": content_digest(ds)}
    if returns.size:
        out.update({"return_mean": float(returns.mean()), "return_median": float(np.median(returns)),
                    "return_min": float(returns.min()), "return_max": float(returns.max())})
        with contextlib.suppress(ValueError):  # no reference scores for the domain
            out["normalized_mean"] = float(np.mean(scores.normalized_score(str(out["env_id"]), returns)))
    return out


def concatenate(parts: list[Dataset], metadata: dict[str, Any]) -> Dataset:
    """Rows of ``parts`` one after another (each part's last episode already ends in a terminal/timeout)."""
    keys = set(parts[0].arrays)
    for p in parts[1:]:
        keys &= set(p.arrays)
    arrays = {k: np.concatenate([p.arrays[k] for p in parts]) for k in sorted(keys)}
    cut: list[int] = []
    offset = 0
    for p in parts:
        cut.extend(offset + r for r in p.cut_rows())
        offset += len(p)
    meta = {**metadata, "cut_rows": np.array(sorted(cut), dtype=np.int64)}
    meta.setdefault("last_episode_cut", False)
    return finalize(arrays, meta)


# ------------------------------------------------------------------------------------------------
# Importers


def synthesize_timeouts(terminals: np.ndarray, max_episode_steps: int) -> np.ndarray:
    """A timeout on every max_episode_steps-th row since the last episode end (D4RL / L-MAP convention)."""
    terminals = np.asarray(terminals).reshape(-1).astype(bool)
    timeouts = np.zeros_like(terminals)
    count = 0
    for i, term in enumerate(terminals):
        count += 1
        if term:
            count = 0
        elif count == max_episode_steps:
            timeouts[i] = True
            count = 0
    return timeouts


def horizon_terminals_to_timeouts(terminals: np.ndarray, timeouts: np.ndarray,
                                  max_episode_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Turn a terminal that falls exactly on the max_episode_steps-th row of its episode into a timeout."""
    terminals, timeouts = terminals.copy(), timeouts.copy()
    count = 0
    for i in range(len(terminals)):
        count += 1
        if terminals[i] and count == max_episode_steps:
            terminals[i], timeouts[i] = False, True
        if terminals[i] or timeouts[i]:
            count = 0
    return terminals, timeouts


def _import_metadata(source: str, src: Path, env_id: str, noise_level: str, noise_scale: float,
                     max_episode_steps: int) -> dict[str, Any]:
    return {"env_id": env_id, "source": source, "source_file": str(src), "noise_level": noise_level,
            "noise_scale": float(noise_scale), "seed": -1, "sac_steps": -1, "max_episode_steps": int(max_episode_steps)}


def _profile_defaults(env_id: str, noise_level: str | None, noise_scale: float | None,
                      max_episode_steps: int | None) -> tuple[str, float, int]:
    from . import envs

    try:
        prof = envs.env_profile(env_id)
    except ValueError:
        prof = None
    level = noise_level if noise_level is not None else (prof.noise_level if prof else "unknown")
    scale = noise_scale if noise_scale is not None else (prof.noise_scale if prof else -1.0)
    steps = max_episode_steps if max_episode_steps is not None else (prof.max_episode_steps if prof else 1000)
    return level, float(scale), int(steps)


def import_d4rl(src: str | Path, env_id: str, noise_level: str | None = None, noise_scale: float | None = None,
                max_episode_steps: int | None = None) -> Dataset:
    """A local D4RL HDF5 file (v0, v1 or v2). Missing timeouts are synthesised every max_episode_steps since
    the last terminal (as D4RL's qlearning_dataset does); missing next_observations (v0) are taken from the
    next row, as D4RL does (the next episode's first observation after a terminal), and rows whose successor
    is unknown (a timeout, the last row) are dropped, the episode then ending one row earlier by timeout."""
    src = Path(src)
    level, scale, max_steps = _profile_defaults(env_id, noise_level, noise_scale, max_episode_steps)
    with h5py.File(src, "r") as f:
        missing = [k for k in ("observations", "actions", "rewards", "terminals") if k not in f]
        if missing:
            raise DatasetError(str(src), [f"{k}: missing" for k in missing])
        arrays = {k: f[k][:] for k in ("observations", "actions", "rewards", "terminals")}
        for key in ("timeouts", "next_observations", *INFO_KEYS):
            if key in f:
                arrays[key] = f[key][:]
    meta = _import_metadata("import:d4rl", src, env_id, level, scale, max_steps)
    arrays["rewards"] = arrays["rewards"].reshape(-1)
    arrays["terminals"] = arrays["terminals"].reshape(-1).astype(bool)
    if "timeouts" in arrays:
        arrays["timeouts"] = arrays["timeouts"].reshape(-1).astype(bool)
    else:
        arrays["timeouts"] = synthesize_timeouts(arrays["terminals"], max_steps)
        meta["timeouts_synthesized"] = True
    if "next_observations" not in arrays:
        arrays = _next_from_successor(arrays)
        meta["next_observations_synthesized"] = True
    return finalize(arrays, meta)


def _next_from_successor(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    obs, terminals, timeouts = arrays["observations"], arrays["terminals"], arrays["timeouts"].copy()
    n = len(obs)
    keep = ~timeouts
    keep[n - 1] = False
    for i in np.flatnonzero(~keep):
        # The episode now ends one row earlier, by timeout (unless that row already ends an episode).
        if i > 0 and keep[i - 1] and not (terminals[i - 1] or timeouts[i - 1]):
            timeouts[i - 1] = True
    next_obs = np.concatenate([obs[1:], obs[-1:]])
    out = {k: v[keep] for k, v in arrays.items() if k != "timeouts"}
    out["timeouts"] = timeouts[keep]
    out["next_observations"] = next_obs[keep]
    return out


def import_1r2r(src: str | Path, env_id: str, max_episode_steps: int | None = None,
                horizon_terminals_are_timeouts: bool | None = None, noise_level: str | None = None,
                noise_scale: float | None = None) -> Dataset:
    """A 1R2R pickle: dict with observations, actions, next_observations, rewards (N, 1), terminals (N, 1).

    Without ``timeouts`` one is synthesised every max_episode_steps rows since the last episode end
    (default: the lmap env's horizon, else 1000). ``horizon_terminals_are_timeouts`` (default: True for
    lmap/HIVTreatment-v0, whose 1R2R env flags t == 50 as terminal) turns those terminals into timeouts.
    """
    src = Path(src)
    with open(src, "rb") as f:
        data = pickle.load(f)
    if not isinstance(data, dict):
        raise DatasetError(str(src), [f"not a dict but {type(data).__name__}"])
    missing = [k for k in ("observations", "actions", "next_observations", "rewards", "terminals") if k not in data]
    if missing:
        raise DatasetError(str(src), [f"{k}: missing" for k in missing])
    level, scale, max_steps = _profile_defaults(env_id, noise_level, noise_scale, max_episode_steps)
    if horizon_terminals_are_timeouts is None:
        from . import envs

        horizon_terminals_are_timeouts = env_id == envs.HIV_ID
    arrays = {k: np.asarray(data[k]) for k in ("observations", "actions", "next_observations")}
    arrays["rewards"] = np.asarray(data["rewards"]).reshape(-1)
    arrays["terminals"] = np.asarray(data["terminals"]).reshape(-1).astype(bool)
    meta = _import_metadata("import:1r2r", src, env_id, level, scale, max_steps)
    if "timeouts" in data:
        arrays["timeouts"] = np.asarray(data["timeouts"]).reshape(-1).astype(bool)
    else:
        arrays["timeouts"] = synthesize_timeouts(arrays["terminals"], max_steps)
        meta["timeouts_synthesized"] = True
    if horizon_terminals_are_timeouts:
        arrays["terminals"], arrays["timeouts"] = horizon_terminals_to_timeouts(
            arrays["terminals"], arrays["timeouts"], max_steps)
        meta["horizon_terminals_are_timeouts"] = True
    return finalize(arrays, meta)


def _minari_episodes_raw(path: Path) -> Iterator[dict[str, np.ndarray]]:
    """Episodes of a Minari HDF5 dataset directory (``.../data/main_data.hdf5``) read without minari."""
    file = path / "data" / "main_data.hdf5" if path.is_dir() else path
    if path.is_dir() and not file.exists():
        file = path / "main_data.hdf5"
    with h5py.File(file, "r") as f:
        names = sorted((k for k in f if k.startswith("episode_")), key=lambda k: int(k.split("_")[1]))
        for name in names:
            g = f[name]
            for key in ("observations", "actions", "rewards", "terminations", "truncations"):
                if key not in g or not isinstance(g[key], h5py.Dataset):
                    problem = f"{name}/{key}: missing or not a plain array (Dict spaces are not supported)"
                    raise DatasetError(str(file), [problem])
            yield {k: g[k][()] for k in ("observations", "actions", "rewards", "terminations", "truncations")}


def _minari_episodes_api(path_or_id: str) -> Iterator[dict[str, np.ndarray]]:
    import minari

    path = Path(path_or_id)
    if path.is_dir():
        dataset = minari.MinariDataset(path / "data" if (path / "data").is_dir() else path)
    else:
        dataset = minari.load_dataset(path_or_id)
    for ep in dataset.iterate_episodes():
        yield {"observations": np.asarray(ep.observations), "actions": np.asarray(ep.actions),
               "rewards": np.asarray(ep.rewards), "terminations": np.asarray(ep.terminations),
               "truncations": np.asarray(ep.truncations)}


def import_minari(path_or_id: str | Path, env_id: str, use_api: bool | None = None, noise_level: str | None = None,
                  noise_scale: float | None = None, max_episode_steps: int | None = None) -> Dataset:
    """A Minari dataset: a dataset directory (containing ``data/``) or, with the minari package, a dataset id.

    Uses the minari API when it is installed (``use_api=None``), else reads the HDF5 layout directly.
    Per episode: observations[:-1] -> observations, observations[1:] -> next_observations, terminations ->
    terminals, truncations -> timeouts (each episode's last row then ends it; see finalize).
    """
    if use_api is None:
        try:
            import minari  # noqa: F401

            use_api = True
        except ImportError:
            use_api = False
    episodes = _minari_episodes_api(str(path_or_id)) if use_api else _minari_episodes_raw(Path(path_or_id))
    level, scale, max_steps = _profile_defaults(env_id, noise_level, noise_scale, max_episode_steps)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in CORE_KEYS}
    for ep in episodes:
        obs = ep["observations"]
        steps = len(ep["actions"])
        if len(obs) != steps + 1:
            problem = f"observations: {len(obs)} rows for {steps} actions, expected {steps + 1}"
            raise DatasetError(str(path_or_id), [problem])
        terminals = ep["terminations"].reshape(-1).astype(bool)
        timeouts = ep["truncations"].reshape(-1).astype(bool) & ~terminals
        if steps and not (terminals[-1] or timeouts[-1]):
            timeouts[-1] = True  # an episode stored unfinished: it was cut there
        parts["observations"].append(obs[:-1])
        parts["next_observations"].append(obs[1:])
        parts["actions"].append(ep["actions"].reshape(steps, -1))
        parts["rewards"].append(ep["rewards"].reshape(-1))
        parts["terminals"].append(terminals)
        parts["timeouts"].append(timeouts)
    if not parts["observations"]:
        raise DatasetError(str(path_or_id), ["no episodes"])
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    meta = _import_metadata("import:minari", Path(path_or_id), env_id, level, scale, max_steps)
    meta["minari_reader"] = "minari-api" if use_api else "hdf5"
    return finalize(arrays, meta)
