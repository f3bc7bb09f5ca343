"""NoisyLocomotion: exact reproduction of the v5 bases without noise, and the push random walk."""

import gymnasium as gym
import numpy as np
import pytest

import lmap_client.envs  # noqa: F401  (registers the lmap/ environments)
from lmap_client.envs import NOISE_BOUNDS, locomotion_id
from lmap_client.envs.mujoco_noise import FORCE_SEED_OFFSET

BASES = [("Hopper", {}), ("Walker2d", {"xml_file": "walker2d.xml"}), ("HalfCheetah", {})]


@pytest.mark.parametrize(("base", "kwargs"), BASES)
def test_no_noise_reproduces_base_step_for_step(base, kwargs):
    ours = gym.make(locomotion_id(base, "none"))
    ref = gym.make(f"{base}-v5", **kwargs)
    rng = np.random.default_rng(11)
    seed = 100
    o1, _ = ours.reset(seed=seed)
    o2, _ = ref.reset(seed=seed)
    np.testing.assert_array_equal(o1, o2)
    terminations = truncations = 0
    for _ in range(1200):
        action = rng.uniform(-1.0, 1.0, ref.action_space.shape)
        o1, r1, te1, tr1, _ = ours.step(action)
        o2, r2, te2, tr2, _ = ref.step(action)
        np.testing.assert_array_equal(o1, o2)
        assert (te1, tr1) == (te2, tr2)
        # Exactly the base reward, plus the documented +1 (v3 scale) on a terminating step.
        assert r1 == r2 + (1.0 if te2 else 0.0)
        if te2 or tr2:
            terminations += te2
            truncations += tr2
            seed += 1
            o1, _ = ours.reset(seed=seed)
            o2, _ = ref.reset(seed=seed)
            np.testing.assert_array_equal(o1, o2)
    if base == "HalfCheetah":
        assert truncations == 1 and terminations == 0
    else:
        assert terminations > 10  # the +1 path was exercised


def test_walker_keeps_v3_foot_friction():
    model = gym.make(locomotion_id("Walker2d", "mod")).unwrapped.model
    import mujoco

    right = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "foot_geom")
    left = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "foot_left_geom")
    assert model.geom_friction[right, 0] == pytest.approx(0.9)
    assert model.geom_friction[left, 0] == pytest.approx(1.9)


def expected_forces(seed: int, bound: float, steps: int) -> np.ndarray:
    """The walk replayed from its documented generator: F <- clip(F + U(-1, 1) * 0.1 * bound, +-bound)."""
    rng = np.random.default_rng(seed + FORCE_SEED_OFFSET)
    force, out = 0.0, []
    for _ in range(steps):
        force = float(np.clip(force + rng.uniform(-1.0, 1.0) * (0.1 * bound), -bound, bound))
        out.append(force)
    return np.array(out)


@pytest.mark.parametrize(("base", "noise"), [("Hopper", "mod"), ("Hopper", "high"), ("Walker2d", "mod"),
                                             ("Walker2d", "high")])
def test_force_random_walk(base, noise):
    bound = NOISE_BOUNDS[base][noise]
    env = gym.make(locomotion_id(base, noise))
    _, info = env.reset(seed=3)
    assert info["force"] == 0.0
    assert not env.unwrapped.data.xfrc_applied.any()
    nbody = env.unwrapped.model.nbody
    assert nbody == {"Hopper": 5, "Walker2d": 8}[base]
    forces = []
    # Keep stepping through terminations (no reset) so that the walk runs long enough to hit its bounds.
    for _ in range(1500):
        _, _, _, _, info = env.step(np.zeros(env.action_space.shape))
        forces.append(info["force"])
        xfrc = env.unwrapped.data.xfrc_applied
        np.testing.assert_array_equal(xfrc[:, 0], np.full(nbody, info["force"]))
        assert not xfrc[:, 1:].any()
    forces = np.array(forces)
    assert np.all(np.abs(forces) <= bound)
    steps = np.diff(np.concatenate([[0.0], forces]))
    assert np.all(np.abs(steps) <= 0.1 * bound + 1e-12)
    assert np.abs(forces).max() == pytest.approx(bound)  # the clip was reached
    np.testing.assert_array_equal(forces, expected_forces(3, bound, len(forces)))

    _, info = env.reset(seed=4)
    assert info["force"] == 0.0 and env.get_wrapper_attr("force") == 0.0
    assert not env.unwrapped.data.xfrc_applied.any()


def test_same_seed_same_forces_and_push_matters():
    def run(seed, noise="high"):
        env = gym.make(locomotion_id("Hopper", noise))
        obs, _ = env.reset(seed=seed)
        forces, observations = [], [obs]
        for _ in range(60):
            obs, _, terminated, truncated, info = env.step(np.zeros(3))
            forces.append(info["force"])
            observations.append(obs)
            if terminated or truncated:
                break
        return np.array(forces), np.array(observations)

    f1, o1 = run(5)
    f2, o2 = run(5)
    f3, _ = run(6)
    np.testing.assert_array_equal(f1, f2)
    np.testing.assert_array_equal(o1, o2)
    assert not np.array_equal(f1[:10], f3[:10])
    _, o_none = run(5, "none")
    n = min(len(o1), len(o_none))
    np.testing.assert_array_equal(o1[0], o_none[0])  # same reset noise ...
    assert not np.allclose(o1[1:n], o_none[1:n])  # ... but the push moves the hopper
