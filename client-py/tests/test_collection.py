"""Run-directory tools: pick-medium, build (medium / medium-expert / medium-replay), random and replay."""

import json

import numpy as np
import pytest

from conftest import make_run
from lmap_client import collect
from lmap_client.collection import build, pick_medium, replay, resume_cuts, rollout
from lmap_client.datasets import check_file, validate_dataset

ENV = "lmap/HopperModNoise-v0"
# Hopper expert reference 3234.3: medium range [970.29, 1455.435].
ROWS = [(10_000, 200.0, True), (20_000, 1000.0, False), (30_000, 1100.0, True), (40_000, 1500.0, True),
        (50_000, 1200.0, True), (60_000, 900.0, True)]


@pytest.fixture
def run(tmp_path):
    return make_run(tmp_path / "run", ENV, ROWS, obs_dim=11, act_dim=3)


def test_pick_medium(run, capsys):
    pick = pick_medium(run)
    # 20k is in range but has no actor file; 30k is the first usable one; 40k is the best ("expert").
    assert pick["medium"]["step"] == 30_000 and pick["medium"]["sto_mean"] == 1100.0
    assert pick["expert"]["step"] == 40_000
    assert pick["range"] == pytest.approx([0.3 * 3234.3, 0.45 * 3234.3])
    assert pick["medium"]["normalized"] == pytest.approx(100 * (1100 + 20.272305) / (3234.3 + 20.272305))
    assert collect.main(["pick-medium", "--run-dir", str(run)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["medium"]["step"] == 30_000 and out["expert"]["actor"].endswith("step_00040000.npz")


def test_pick_medium_none_in_range(tmp_path):
    run = make_run(tmp_path / "r", ENV, [(10_000, 100.0, True), (20_000, 2000.0, True)], 11, 3)
    pick = pick_medium(run)
    assert pick["medium"] is None and pick["expert"]["step"] == 20_000
    with pytest.raises(ValueError, match="no checkpoint"):
        build(run, "medium", 100)


def test_pick_medium_without_a_frozen_reference_uses_random_and_best(tmp_path, monkeypatch):
    # HIV has no D4RL pair: medium is 0.3-0.45 of the way from the uniform-random return to the run's best.
    from lmap_client import collection

    monkeypatch.setattr(collection, "random_return", lambda env_id: -50.0)
    rows = [(5_000, -49.0, True), (10_000, -30.0, True), (15_000, -15.0, True), (20_000, 50.0, True)]
    run = make_run(tmp_path / "hiv", "lmap/HIVTreatment-v0", rows, obs_dim=6, act_dim=2)
    pick = pick_medium(run)
    assert pick["range"] == pytest.approx([-20.0, -5.0])
    assert pick["random_return"] == -50.0 and pick["best_return"] == 50.0
    assert pick["medium"]["step"] == 15_000 and pick["medium"]["normalized"] == pytest.approx(35.0)
    assert pick["expert"]["step"] == 20_000


def test_random_return_is_the_uniform_policy_mean():
    from lmap_client.collection import random_return

    r = random_return("lmap/CurrencyExchange-v0", episodes=200)
    assert 95 < r < 118  # about 106 at H = 20 (environments reference, 5000 episodes)


def test_build_medium_and_medium_expert(run, tmp_path):
    from lmap_client.policy import ActorPolicy

    medium = build(run, "medium", 1500, seed=2)
    direct = rollout(ENV, 1500, 2, ActorPolicy.load(run / "actors" / "step_00030000.npz"))
    np.testing.assert_array_equal(medium.arrays["actions"], direct.arrays["actions"])
    assert medium.metadata["medium_step"] == 30_000 and medium.metadata["sac_steps"] == 30_000

    out = tmp_path / "me.hdf5"
    assert collect.main(["build", "--run-dir", str(run), "--kind", "medium-expert", "--steps", "1500", "--seed", "2",
                         "--out", str(out)]) == 0
    me = check_file(out)
    assert len(me) == 3000
    np.testing.assert_array_equal(me.arrays["observations"][:1500], medium.arrays["observations"])
    expert = rollout(ENV, 1500, 2 + 10_000, ActorPolicy.load(run / "actors" / "step_00040000.npz"))
    np.testing.assert_array_equal(me.arrays["actions"][1500:], expert.arrays["actions"])
    assert me.metadata["medium_step"] == 30_000 and me.metadata["expert_step"] == 40_000
    assert me.metadata["source"] == "concat" and me.metadata["medium_rows"] == 1500
    assert me.arrays["timeouts"][1499] and me.arrays["timeouts"][-1]  # both parts end in a cut episode
    np.testing.assert_array_equal(me.metadata["cut_rows"], [1499, 2999])
    np.testing.assert_array_equal(me.metadata["expert_policy/mu.weight"], expert.metadata["policy/mu.weight"])


def test_random_currency_cli(tmp_path):
    out = tmp_path / "cur.hdf5"
    assert collect.main(["random", "--env", "lmap/CurrencyExchange-v0", "--steps", "2000", "--seed", "1",
                         "--out", str(out)]) == 0
    ds = check_file(out)
    a = ds.arrays
    assert ds.metadata["source"] == "random" and ds.metadata["max_episode_steps"] == 20
    assert not a["timeouts"][:-1].any()  # currency episodes end by a true terminal (t == 20 or money gone)
    term_t = a["next_observations"][a["terminals"], 0]
    term_m = a["next_observations"][a["terminals"], 1]
    assert np.all((term_t == 20) | (term_m < 0.1))
    # Uniform density on [-1, 1]: log-prob -log 2 for every action.
    np.testing.assert_allclose(a["infos/action_log_probs"], -np.log(2.0), rtol=1e-6)
    assert 90 < ds.metadata["behaviour_return_mean"] < 125  # random-policy mean is about 106 at H = 20


def test_hiv_rollout_records_time_limit_as_timeout(tmp_path):
    ds = rollout("lmap/HIVTreatment-v0", 120, seed=0)
    np.testing.assert_array_equal(np.flatnonzero(ds.arrays["timeouts"]), [49, 99, 119])
    assert not ds.arrays["terminals"].any()
    assert ds.metadata["last_episode_cut"] and validate_dataset(ds)[0] == []


def test_replay_buffer_medium_replay(tmp_path):
    pytest.importorskip("torch")
    sb3 = pytest.importorskip("stable_baselines3")
    import gymnasium as gym

    run = make_run(tmp_path / "run", "lmap/HopperNoNoise-v0", [(600, 1000.0, True)], 11, 3)
    env = gym.make("lmap/HopperNoNoise-v0", max_episode_steps=15)  # short limit: both terminals and timeouts
    model = sb3.SAC("MlpPolicy", env, learning_starts=10_000, seed=0, device="cpu")
    model.learn(700)
    model.save_replay_buffer(run / "replay_buffer.pkl")
    buf = model.replay_buffer

    ds = replay(run, 600)
    n = 600
    dones, truncated = buf.dones[:n, 0] > 0, buf.timeouts[:n, 0] > 0
    np.testing.assert_array_equal(ds.arrays["terminals"], dones & ~truncated)
    assert ds.arrays["terminals"].any() and ds.arrays["timeouts"][:-1].any()
    np.testing.assert_array_equal(ds.arrays["observations"], buf.observations[:n, 0].astype(np.float32))
    np.testing.assert_array_equal(ds.arrays["next_observations"], buf.next_observations[:n, 0].astype(np.float32))
    assert validate_dataset(ds)[0] == []
    assert ds.metadata["source"] == "replay" and ds.metadata["sac_steps"] == 600

    out = tmp_path / "mr.hdf5"
    assert collect.main(["build", "--run-dir", str(run), "--kind", "medium-replay", "--out", str(out)]) == 0
    assert len(check_file(out)) == 600
    with pytest.raises(ValueError, match="until_step"):
        replay(run, 10_000)


def test_resume_cuts_marks_episodes_a_resume_broke():
    obs = np.arange(6, dtype=np.float32)[:, None]
    next_obs = obs + 1
    next_obs[2] = 99.0  # row 3 starts a fresh episode after a resume, row 2 was not done
    next_obs[4] = 50.0  # row 4 is done: a reset follows, not a cut
    dones = np.array([False, False, False, False, True, False])
    np.testing.assert_array_equal(np.flatnonzero(resume_cuts(obs, next_obs, dones)), [2])
    assert not resume_cuts(obs[:1], next_obs[:1], dones[:1]).any()


def test_replay_of_a_resumed_run_keeps_episodes_whole(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("stable_baselines3")
    from lmap_client.sac import train_sac

    run = tmp_path / "run"
    args = {"env_id": "lmap/HopperNoNoise-v0", "run_dir": run, "seed": 0, "checkpoint_every": 300,
            "eval_episodes": 1, "learning_starts": 10_000}
    train_sac(total_steps=300, **args)
    train_sac(total_steps=600, **args)  # resumes from the step-300 checkpoint, whose in-flight episode is lost
    ds = replay(run, 598)  # each saved buffer lacks its checkpoint step's transition: 299 + 299 rows
    assert validate_dataset(ds)[0] == []
    a = ds.arrays
    assert a["terminals"][298] or a["timeouts"][298]  # the row before the resume ends an episode
    assert ds.metadata["resume_cuts"] <= 1
    with pytest.raises(ValueError, match="past step 599"):
        replay(run, 599)


def test_a_rollout_gives_the_same_rows_whatever_kernels_the_cpu_would_pick(tmp_path):
    """OPENBLAS_CORETYPE=Prescott stands for a CPU on which OpenBLAS would choose other kernels (an AVX-512
    machine picks SkylakeX): the build pins the AVX2 ones, so the rows stay those of an AVX2 machine."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from lmap_client.datasets import content_digest

    actor = Path(__file__).resolve().parents[1] / "policies" / "sac-hopper-mod-s0" / "actors" / "step_00110000.npz"
    base = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES",
                                                            "LMAP_NATIVE_KERNELS")}

    def rollout_file(name, **env):
        out = tmp_path / f"{name}.hdf5"
        subprocess.run([sys.executable, "-m", "lmap_client.collect", "rollout", "--actor", str(actor), "--env", ENV,
                        "--steps", "300", "--seed", "0", "--out", str(out)],
                       env={**base, **env}, check=True, capture_output=True)
        return check_file(out)

    here = rollout_file("here")
    other_cpu = rollout_file("other-cpu", OPENBLAS_CORETYPE="Prescott")
    unpinned = rollout_file("unpinned", OPENBLAS_CORETYPE="Prescott", LMAP_NATIVE_KERNELS="1")
    assert content_digest(other_cpu) == content_digest(here)
    assert other_cpu.metadata["blas_kernel"] == here.metadata["blas_kernel"] == "Haswell"
    assert other_cpu.metadata["kernels_pinned"] == "yes"
    # The stand-in is a real difference: left to choose, those kernels give other rows from the first action.
    assert unpinned.metadata["blas_kernel"] == "Katmai" and unpinned.metadata["kernels_pinned"] == "no"
    assert not np.array_equal(unpinned.arrays["actions"][0], here.arrays["actions"][0])


def test_until_medium_stops_once_the_saved_buffer_holds_the_medium_checkpoint(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("stable_baselines3")
    from lmap_client.sac import train_sac

    run = tmp_path / "run"
    # A window of -10..10 x the expert reference holds any return: the first checkpoint (300) is "medium".
    args = {"env_id": "lmap/HopperNoNoise-v0", "run_dir": run, "seed": 0, "checkpoint_every": 300,
            "eval_episodes": 1, "learning_starts": 10_000, "until_medium": (-10.0, 10.0)}
    train_sac(total_steps=3000, **args)
    steps = [json.loads(line)["step"] for line in (run / "progress.jsonl").read_text().splitlines()]
    assert steps == [300, 600]  # 600's buffer holds step 300's row
    assert len(replay(run, 300)) == 300
    train_sac(total_steps=3000, **args)  # run again: it has what it needs, nothing is trained
    assert len((run / "progress.jsonl").read_text().splitlines()) == 2
    with pytest.raises(ValueError, match="until_medium: lmap/HIVTreatment-v0 has no frozen expert reference"):
        train_sac(total_steps=300, **{**args, "env_id": "lmap/HIVTreatment-v0", "run_dir": tmp_path / "hiv"})


def test_fused_adam_gives_the_default_update_and_survives_a_resume(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("stable_baselines3")
    import copy

    import gymnasium as gym
    import torch
    from stable_baselines3 import SAC

    from lmap_client.sac import train_sac, use_fused_adam

    env = gym.make("lmap/HopperNoNoise-v0")
    model = SAC("MlpPolicy", env, seed=0, learning_starts=0, batch_size=64, device="cpu")
    model.learn(total_timesteps=100)  # fills the buffer and initialises the optimisers' state
    fused = copy.deepcopy(model)
    use_fused_adam(fused)
    assert all(g["fused"] for opt in (fused.actor.optimizer, fused.critic.optimizer, fused.ent_coef_optimizer)
               for g in opt.param_groups)
    before = [p.detach().clone() for p in model.policy.parameters()]
    for m in (model, fused):  # the same 20 gradient steps: the same batches and action noise
        np.random.seed(1)
        torch.manual_seed(1)
        m.train(gradient_steps=20, batch_size=64)
    assert not all(torch.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    for a, b in zip(model.policy.parameters(), fused.policy.parameters(), strict=True):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6)

    run = tmp_path / "run"
    args = {"env_id": "lmap/HopperNoNoise-v0", "run_dir": run, "seed": 0, "checkpoint_every": 200,
            "eval_episodes": 1, "learning_starts": 100}
    train_sac(total_steps=200, **args)
    train_sac(total_steps=400, **args)  # resumed: SAC.load builds default optimisers, use_fused_adam switches them
    saved = SAC.load(run / "model.zip", device="cpu")
    for opt in (saved.actor.optimizer, saved.critic.optimizer, saved.ent_coef_optimizer):
        assert all(g["fused"] for g in opt.param_groups)
