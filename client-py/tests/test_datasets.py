"""Collector output: validator, exact round trip, recorded physics, and rejection of corrupted files."""

import shutil

import h5py
import numpy as np
import pytest

from lmap_client import collect
from lmap_client.collection import rollout
from lmap_client.datasets import (
    REQUIRED_METADATA,
    DatasetError,
    check_file,
    read_dataset,
    validate_file,
    write_dataset,
)

ENV = "lmap/HopperModNoise-v0"
STEPS = 3000


@pytest.fixture(scope="module")
def hopper_file(tmp_path_factory):
    from conftest import tiny_actor

    actor = tiny_actor(11, 3, seed=1, meta={"env_id": ENV, "seed": 3, "sac_steps": 4242})
    ds = rollout(ENV, STEPS, seed=5, policy=actor)
    path = tmp_path_factory.mktemp("data") / "hopper.hdf5"
    write_dataset(path, ds)
    return path, ds


def test_rollout_passes_validator_and_round_trips_exactly(hopper_file, tmp_path):
    path, ds = hopper_file
    assert validate_file(path) == ([], [])
    back = check_file(path)
    assert set(back.arrays) == set(ds.arrays)
    for key, value in ds.arrays.items():
        assert back.arrays[key].dtype == value.dtype, key
        np.testing.assert_array_equal(back.arrays[key], value, err_msg=key)
    for key, value in ds.metadata.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(back.metadata[key], value)
        else:
            assert back.metadata[key] == value, key
    # Writing what was read gives the same file contents again.
    again = write_dataset(tmp_path / "again.hdf5", back)
    for key, value in read_dataset(again).arrays.items():
        np.testing.assert_array_equal(value, ds.arrays[key])

    meta = back.metadata
    for key in REQUIRED_METADATA:
        assert key in meta
    assert meta["env_id"] == ENV and meta["source"] == "rollout" and meta["noise_level"] == "mod"
    assert meta["noise_scale"] == 2.5 and meta["seed"] == 5 and meta["sac_steps"] == 4242
    assert meta["n_transitions"] == STEPS == len(back)
    assert meta["behaviour_policy"] == "sac-sampled"
    assert np.isfinite(meta["behaviour_normalized_score"])
    np.testing.assert_array_equal(meta["policy/mu.weight"], ds.metadata["policy/mu.weight"])
    assert back.arrays["observations"].shape == (STEPS, 11) and back.arrays["infos/qpos"].shape == (STEPS, 6)
    assert back.arrays["terminals"].dtype == np.bool_ and back.arrays["rewards"].dtype == np.float32


def test_recorded_state_matches_observations_and_rewards(hopper_file):
    _, ds = hopper_file
    a = ds.arrays
    qpos, qvel, obs = a["infos/qpos"], a["infos/qvel"], a["observations"]
    # Hopper observation = qpos[1:] ++ clip(qvel, -10, 10), with qpos/qvel recorded before the step.
    np.testing.assert_array_equal(obs, np.concatenate([qpos[:, 1:], np.clip(qvel, -10, 10)], axis=1))
    ends = a["terminals"] | a["timeouts"]
    inside = np.flatnonzero(~ends[:-1])
    # Reward identity (v3 scale, +1 every step including the terminating one): forward + 1 - ctrl cost.
    forward = (qpos[inside + 1, 0].astype(np.float64) - qpos[inside, 0]) / 0.008
    expected = forward + 1.0 - 1e-3 * np.sum(a["actions"][inside].astype(np.float64) ** 2, axis=1)
    np.testing.assert_allclose(a["rewards"][inside], expected, atol=2e-3)
    # Terminal only on unhealthy next states, never on healthy ones.
    z, angle = a["next_observations"][:, 0], a["next_observations"][:, 1]
    unhealthy = (z <= 0.7) | (np.abs(angle) >= 0.2) | np.any(np.abs(a["next_observations"][:, 1:]) >= 10, axis=1)
    assert a["terminals"].sum() > 20
    assert np.all(unhealthy[a["terminals"]])
    assert not np.any((z > 0.7)[a["terminals"]] & (np.abs(angle) < 0.2)[a["terminals"]]
                      & ~np.any(np.abs(a["next_observations"][a["terminals"], 1:]) >= 10, axis=1))
    assert np.all(~unhealthy[~a["terminals"]] | a["timeouts"][~a["terminals"]])
    # The only timeout before step 1000 is the cut last episode.
    assert a["timeouts"].sum() == 1 and a["timeouts"][-1] and ds.metadata["last_episode_cut"]
    assert np.all(np.isfinite(a["infos/action_log_probs"])) and np.all(a["infos/action_log_probs"] != 0)


def test_same_seed_same_dataset(hopper_actor):
    d1 = rollout(ENV, 400, seed=9, policy=hopper_actor)
    d2 = rollout(ENV, 400, seed=9, policy=hopper_actor)
    d3 = rollout(ENV, 400, seed=10, policy=hopper_actor)
    for key in d1.arrays:
        np.testing.assert_array_equal(d1.arrays[key], d2.arrays[key])
    assert not np.array_equal(d1.arrays["actions"], d3.arrays["actions"])
    det = rollout(ENV, 200, seed=9, policy=hopper_actor, deterministic=True)
    assert "infos/action_log_probs" not in det.arrays
    obs0 = det.arrays["observations"][0]
    np.testing.assert_array_equal(det.arrays["actions"][0], np.tanh(hopper_actor._heads(obs0)[0]).astype(np.float32))


def corrupt(src, dst, fn):
    shutil.copyfile(src, dst)
    with h5py.File(dst, "a") as f:
        fn(f)
    return dst


def replace(f, key, value):
    del f[key]
    f.create_dataset(key, data=value)


CORRUPTIONS = {
    "nan": (lambda f: f["observations"].__setitem__((5, 2), np.nan), ["observations", "NaN", "row 5"]),
    "inf-info": (lambda f: f["infos/qpos"].__setitem__((7, 0), np.inf), ["infos/qpos", "NaN/Inf", "row 7"]),
    "missing": (lambda f: f.__delitem__("timeouts"), ["timeouts: missing"]),
    "missing-meta": (lambda f: f.__delitem__("metadata/env_id"), ["metadata/env_id: missing"]),
    "missing-qpos": (lambda f: f.__delitem__("infos/qpos"), ["infos/qpos: missing"]),
    "length": (lambda f: replace(f, "rewards", f["rewards"][:-3]), ["rewards: length 2997, expected 3000"]),
    "dtype": (lambda f: replace(f, "terminals", f["terminals"][:].astype(np.float32)),
              ["terminals: dtype float32, expected bool"]),
    "float64": (lambda f: replace(f, "actions", f["actions"][:].astype(np.float64)), ["actions: dtype float64"]),
    "shape": (lambda f: replace(f, "actions", f["actions"][:, :2]), ["actions: shape (3000, 2)", "(N, 3)"]),
    "rewards-2d": (lambda f: replace(f, "rewards", f["rewards"][:][:, None]), ["rewards: shape (3000, 1)"]),
    "both-flags": (lambda f: f["timeouts"].__setitem__(int(np.flatnonzero(f["terminals"][:])[0]), True),
                   ["both"]),
    "continuity": (lambda f: f["next_observations"].__setitem__((1, 0), 9.0), ["next_observations", "row 1"]),
    "count": (lambda f: replace(f, "metadata/n_transitions", 12), ["metadata/n_transitions: 12, expected 3000"]),
    "action-range": (lambda f: f["actions"].__setitem__((3, 1), 1.5), ["actions", "outside the action space"]),
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_validator_rejects_corrupted_file(hopper_file, tmp_path, name, capsys):
    fn, needles = CORRUPTIONS[name]
    bad = corrupt(hopper_file[0], tmp_path / f"{name}.hdf5", fn)
    errors, _ = validate_file(bad)
    assert errors, name
    text = "; ".join(errors)
    for needle in needles:
        assert needle in text, (needle, text)
    with pytest.raises(DatasetError):
        check_file(bad)
    assert collect.main(["validate", str(bad)]) == 1
    assert needles[0] in capsys.readouterr().err


def test_validator_cli_accepts_good_file(hopper_file, capsys):
    assert collect.main(["validate", str(hopper_file[0])]) == 0
    assert "OK" in capsys.readouterr().out


def test_writer_refuses_invalid_dataset(hopper_file, tmp_path):
    ds = read_dataset(hopper_file[0])
    ds.arrays["rewards"] = ds.arrays["rewards"].copy()
    ds.arrays["rewards"][10] = np.nan
    with pytest.raises(DatasetError, match="rewards: 1 NaN/Inf"):
        write_dataset(tmp_path / "x.hdf5", ds)
    assert not (tmp_path / "x.hdf5").exists()


def test_not_an_hdf5_file(tmp_path):
    bad = tmp_path / "junk.hdf5"
    bad.write_bytes(b"not hdf5")
    errors, _ = validate_file(bad)
    assert "not a readable HDF5 file" in errors[0]
