"""Importers (1R2R pickles, D4RL HDF5, Minari) against hand-built sources with known answers."""

import pickle

import h5py
import numpy as np
import pytest

from lmap_client import collect
from lmap_client.datasets import check_file, import_1r2r, import_d4rl, import_minari, validate_dataset, write_dataset

OBS, ACT = 3, 1
ENV = "lmap/CurrencyExchange-v0"  # observation (3,), action (1,) in [-1, 1]


def chain(lengths, seed=0):
    """Episodes whose next_observations continue into the following row; returns (obs, next_obs, actions, rewards)."""
    rng = np.random.default_rng(seed)
    obs, nxt = [], []
    for n in lengths:
        states = rng.normal(size=(n + 1, OBS))
        obs.append(states[:-1])
        nxt.append(states[1:])
    obs, nxt = np.concatenate(obs), np.concatenate(nxt)
    total = len(obs)
    return obs, nxt, rng.uniform(-1, 1, (total, ACT)), rng.normal(size=total)


def assert_arrays(ds, expected):
    for key, value in expected.items():
        got = ds.arrays[key]
        want = np.asarray(value)
        want = want.astype(bool) if want.dtype == bool else want.astype(np.float32)
        assert got.dtype == want.dtype, key
        np.testing.assert_array_equal(got, want, err_msg=key)


def test_1r2r_pickle_synthesizes_timeouts(tmp_path):
    # Episode A: 7 rows ending in a terminal; B: 10 rows, no terminal (limit 10); C: 4 rows, cut by the end.
    obs, nxt, act, rew = chain([7, 10, 4])
    terminals = np.zeros((21, 1))
    terminals[6] = 1.0
    src = tmp_path / "x.pkl"
    with open(src, "wb") as f:
        pickle.dump({"observations": obs, "actions": act, "next_observations": nxt, "rewards": rew[:, None],
                     "terminals": terminals}, f)
    ds = import_1r2r(src, ENV, max_episode_steps=10)
    timeouts = np.zeros(21, bool)
    timeouts[16] = True  # 10 rows after the terminal at row 6
    timeouts[20] = True  # the cut last episode
    assert_arrays(ds, {"observations": obs, "next_observations": nxt, "actions": act, "rewards": rew,
                       "terminals": terminals[:, 0] > 0, "timeouts": timeouts})
    assert ds.metadata["timeouts_synthesized"] and ds.metadata["last_episode_cut"]
    assert ds.metadata["n_episodes"] == 3 and ds.metadata["source"] == "import:1r2r"
    assert validate_dataset(ds) == ([], [])
    # Through the CLI, to a file that passes the validator.
    out = tmp_path / "x.hdf5"
    assert collect.main(["import", "--format", "1r2r", str(src), "--env", ENV, "--out", str(out),
                         "--max-episode-steps", "10"]) == 0
    np.testing.assert_array_equal(check_file(out).arrays["timeouts"], timeouts)


def test_1r2r_hiv_horizon_terminals_become_timeouts(tmp_path):
    rng = np.random.default_rng(1)
    n = 100
    terminals = np.zeros((n, 1), bool)
    terminals[[49, 99]] = True  # the 1R2R HIV env flags t == 50 as terminal
    src = tmp_path / "hiv.pkl"
    states = rng.normal(size=(n, 6))
    nxt = np.concatenate([states[1:], rng.normal(size=(1, 6))])
    nxt[49] = rng.normal(size=6)
    with open(src, "wb") as f:
        pickle.dump({"observations": states, "actions": rng.uniform(-1, 1, (n, 2)), "next_observations": nxt,
                     "rewards": rng.normal(size=(n, 1)), "terminals": terminals}, f)
    ds = import_1r2r(src, "lmap/HIVTreatment-v0")
    assert not ds.arrays["terminals"].any()
    np.testing.assert_array_equal(np.flatnonzero(ds.arrays["timeouts"]), [49, 99])
    assert ds.metadata["max_episode_steps"] == 50 and ds.metadata["horizon_terminals_are_timeouts"]
    kept = import_1r2r(src, "lmap/HIVTreatment-v0", horizon_terminals_are_timeouts=False)
    np.testing.assert_array_equal(np.flatnonzero(kept.arrays["terminals"]), [49, 99])
    assert not kept.arrays["timeouts"].any()


def test_1r2r_missing_key_is_named(tmp_path):
    src = tmp_path / "bad.pkl"
    with open(src, "wb") as f:
        pickle.dump({"observations": np.zeros((3, 3)), "actions": np.zeros((3, 1))}, f)
    with pytest.raises(ValueError, match="next_observations: missing"):
        import_1r2r(src, ENV)


def write_h5(path, arrays):
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f.create_dataset(key, data=value)
        f.create_dataset("metadata/algorithm", data="SAC")


def test_d4rl_v2_file_is_copied(tmp_path):
    obs, nxt, act, rew = chain([5, 8])
    terminals = np.zeros(13, bool)
    terminals[4] = True
    timeouts = np.zeros(13, bool)
    timeouts[12] = True
    qpos = np.random.default_rng(3).normal(size=(13, 4)).astype(np.float32)
    src = tmp_path / "d4rl.hdf5"
    write_h5(src, {"observations": obs.astype(np.float32), "next_observations": nxt.astype(np.float32),
                   "actions": act.astype(np.float32), "rewards": rew.astype(np.float32), "terminals": terminals,
                   "timeouts": timeouts, "infos/qpos": qpos})
    ds = import_d4rl(src, "hopper-medium-v2", max_episode_steps=1000)
    assert_arrays(ds, {"observations": obs, "next_observations": nxt, "actions": act, "rewards": rew,
                       "terminals": terminals, "timeouts": timeouts, "infos/qpos": qpos})
    assert not ds.metadata["last_episode_cut"] and "timeouts_synthesized" not in ds.metadata
    out = write_dataset(tmp_path / "out.hdf5", ds)
    assert check_file(out).metadata["source"] == "import:d4rl"


def test_d4rl_v0_file_gets_timeouts_and_next_observations(tmp_path):
    # v0: no timeouts, no next_observations. Episodes: 3 rows + terminal; then 4 rows cut by a 4-step limit;
    # then 2 rows cut by the end of the file.
    rng = np.random.default_rng(5)
    obs = rng.normal(size=(9, OBS))
    act = rng.uniform(-1, 1, (9, ACT))
    rew = rng.normal(size=9)
    terminals = np.zeros(9, bool)
    terminals[2] = True
    src = tmp_path / "v0.hdf5"
    write_h5(src, {"observations": obs, "actions": act, "rewards": rew, "terminals": terminals})
    ds = import_d4rl(src, ENV, max_episode_steps=4)
    # Synthesised timeout at row 6 (4 rows after the terminal); rows 6 and 8 have no known successor and are
    # dropped, so rows 5 and 7 end their episodes by timeout. Terminal row 2 keeps D4RL's next = obs[3].
    keep = [0, 1, 2, 3, 4, 5, 7]
    assert_arrays(ds, {"observations": obs[keep], "actions": act[keep], "rewards": rew[keep],
                       "next_observations": obs[[1, 2, 3, 4, 5, 6, 8]],
                       "terminals": [False, False, True, False, False, False, False],
                       "timeouts": [False, False, False, False, False, True, True]})
    assert ds.metadata["timeouts_synthesized"] and ds.metadata["next_observations_synthesized"]
    assert validate_dataset(ds)[0] == []


def minari_raw(path, episodes):
    (path / "data").mkdir(parents=True)
    with h5py.File(path / "data" / "main_data.hdf5", "w") as f:
        for k, ep in enumerate(episodes):
            g = f.create_group(f"episode_{k}")
            g.attrs["id"] = k
            g.attrs["total_steps"] = len(ep["actions"])
            for key, value in ep.items():
                g.create_dataset(key, data=value)


def minari_episodes():
    rng = np.random.default_rng(8)
    eps = []
    for n, term, trunc in [(5, True, False), (4, False, True), (3, False, False)]:
        eps.append({"observations": rng.normal(size=(n + 1, OBS)), "actions": rng.uniform(-1, 1, (n, ACT)),
                    "rewards": rng.normal(size=n), "terminations": np.array([False] * (n - 1) + [term]),
                    "truncations": np.array([False] * (n - 1) + [trunc])})
    return eps


def expected_from(eps):
    return {"observations": np.concatenate([e["observations"][:-1] for e in eps]),
            "next_observations": np.concatenate([e["observations"][1:] for e in eps]),
            "actions": np.concatenate([e["actions"] for e in eps]),
            "rewards": np.concatenate([e["rewards"] for e in eps]),
            "terminals": np.concatenate([e["terminations"] for e in eps]),
            # The third episode is stored unfinished: its last row becomes a timeout.
            "timeouts": np.concatenate([eps[0]["truncations"], eps[1]["truncations"], [False, False, True]])}


def test_minari_hdf5_layout_without_the_package(tmp_path):
    eps = minari_episodes()
    minari_raw(tmp_path / "ds", eps)
    ds = import_minari(tmp_path / "ds", ENV, use_api=False)
    assert_arrays(ds, expected_from(eps))
    assert ds.metadata["minari_reader"] == "hdf5" and ds.metadata["n_episodes"] == 3
    assert validate_dataset(ds)[0] == []


def test_minari_api_dataset(tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "root"))
    eps = minari_episodes()
    buffers = [EpisodeBuffer(id=k, observations=list(e["observations"]), actions=list(e["actions"].astype(np.float32)),
                             rewards=list(e["rewards"]), terminations=list(e["terminations"]),
                             truncations=list(e["truncations"]), infos={}) for k, e in enumerate(eps)]
    minari.create_dataset_from_buffers("lmaptest/currency-v0", buffers, env=gym.make(ENV), eval_env=gym.make(ENV),
                                       algorithm_name="test", data_format="hdf5", author="lmap tests",
                                       code_permalink="lmap", author_email="tests@lmap.invalid",
                                       description="importer test")
    expected = expected_from(eps)
    by_id = import_minari("lmaptest/currency-v0", ENV, use_api=True)
    by_path = import_minari(tmp_path / "root" / "lmaptest" / "currency-v0", ENV, use_api=True)
    raw = import_minari(tmp_path / "root" / "lmaptest" / "currency-v0", ENV, use_api=False)
    for ds in (by_id, by_path, raw):
        assert_arrays(ds, expected)
    assert by_id.metadata["minari_reader"] == "minari-api"
