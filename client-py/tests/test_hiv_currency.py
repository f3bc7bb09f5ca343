"""HIV treatment and currency exchange against values computed here from the model equations."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils import seeding
from scipy.integrate import odeint, solve_ivp

import lmap_client.envs  # noqa: F401  (registers the lmap/ environments)

S0 = np.array([163573.0, 5.0, 11945.0, 46.0, 63919.0, 24.0])


def hiv_rhs(s, t, e1, e2):
    """The six ODEs written out again from the reference (state order T1, T2, T1*, T2*, V, E)."""
    T1, T2, T1s, T2s, V, E = s
    inf = T1s + T2s
    a = (1 - e1) * 8e-7 * V * T1
    b = (1 - 0.34 * e1) * 1e-4 * V * T2
    return [10000.0 - 0.01 * T1 - a,
            31.98 - 0.01 * T2 - b,
            a - 0.7 * T1s - 1e-5 * E * T1s,
            b - 0.7 * T2s - 1e-5 * E * T2s,
            (1 - e2) * 100.0 * 0.7 * inf - 13.0 * V - ((1 - e1) * 8e-7 * T1 + (1 - 0.34 * e1) * 1e-4 * T2) * V,
            1.0 + 0.3 * inf / (inf + 100.0) * E - 0.25 * inf / (inf + 500.0) * E - 0.1 * E]


ACTIONS = [np.array([0.3, -0.5]), np.array([1.0, 1.0]), np.array([-1.0, -1.0]), np.array([-0.2, 0.9]),
           np.array([0.8, 0.0])]


def test_hiv_steps_equal_hand_computed():
    env = gym.make("lmap/HIVTreatment-v0")
    obs, _ = env.reset(seed=42)
    np.testing.assert_array_equal(obs, np.log10(S0))
    rng, _ = seeding.np_random(42)  # the env's generator, replayed
    s = S0.copy()
    for action in ACTIONS * 2:
        action = action.astype(np.float32)
        n1, n2 = rng.normal(0.0, 0.15), rng.normal(0.0, 0.15)
        a0, a1 = float(action[0]), float(action[1])
        e1 = min(max((a0 + 1) / 2 * 0.7 * (1 + n1), 0.0), 0.91)
        e2 = min(max((a1 + 1) / 2 * 0.7 * (1 + n2), 0.0), 0.39)  # 0.7 scale, 0.39 clip: the kept quirk
        s = odeint(hiv_rhs, s, [0.0, 20.0], args=(e1, e2), mxstep=1000)[-1]
        reward = (-0.1 * s[4] - 2e4 * e1**2 - 2e3 * e2**2 + 1e3 * s[5]) / 1e6 - 1.0
        obs, r, terminated, truncated, info = env.step(action)
        assert info["eps1"] == pytest.approx(e1, rel=1e-12) and info["eps2"] == pytest.approx(e2, rel=1e-12)
        np.testing.assert_allclose(obs, np.log10(s), rtol=1e-9)
        assert r == pytest.approx(reward, rel=1e-9)
        assert not terminated and not truncated
    # Full PI dose saturates at 0.39 (1.0 * 0.7 * (1 + noise) > 0.39 for any noise above -44 %).
    _, _, _, _, info = env.step(np.array([1.0, 1.0], np.float32))
    assert info["eps2"] == pytest.approx(0.39)


def test_hiv_integration_is_accurate():
    """odeint(mxstep=1000) against an independent stiff integrator at tight tolerances, first steps."""
    from lmap_client.envs import hiv

    s = S0.copy()
    for e1, e2 in [(0.3, 0.1), (0.7, 0.39), (0.0, 0.0)]:
        ours = hiv.integrate(s, e1, e2)
        ref = solve_ivp(lambda t, y, e1=e1, e2=e2: hiv_rhs(y, t, e1, e2), (0.0, 20.0), s, method="Radau",
                        rtol=1e-10, atol=1e-8).y[:, -1]
        np.testing.assert_allclose(ours, ref, rtol=1e-5)
        s = ours


def test_hiv_time_limit_is_a_truncation():
    env = gym.make("lmap/HIVTreatment-v0")
    env.reset(seed=0)
    for t in range(1, 51):
        _, _, terminated, truncated, info = env.step(np.zeros(2, np.float32))
        assert info["t"] == t
        assert not terminated
        assert truncated == (t == 50)
    # Reset is deterministic whatever the seed; the noise is reproducible from the seed.
    a, _ = env.reset(seed=1)
    b, _ = env.reset(seed=2)
    np.testing.assert_array_equal(a, b)

    def episode(seed):
        env.reset(seed=seed)
        return [env.step(np.zeros(2, np.float32))[1] for _ in range(5)]

    assert episode(9) == episode(9)
    assert episode(9) != episode(10)


def test_currency_steps_equal_hand_computed():
    env = gym.make("lmap/CurrencyExchange-v0")
    obs, _ = env.reset(seed=7)
    rng, _ = seeding.np_random(7)
    p = rng.normal(1.0, 0.05)
    np.testing.assert_array_equal(obs, [0.0, 100.0, p])
    m, t = 100.0, 0
    actions = [-0.5, 0.1, 0.0, 0.25, -1.0, 0.5] + [-0.3] * 20
    total = 0.0
    for a in actions:
        q = min(max(a, 0.0), 1.0)
        m_next = m * (1 - q)
        reward = (m - m_next) * p
        p = min(max(p + 0.05 * (1.5 - p) + 0.2 * rng.normal(), 0.0), 5.0)
        t += 1
        obs, r, terminated, truncated, _ = env.step(np.array([a], np.float32))
        assert r == pytest.approx(reward, rel=1e-6)
        np.testing.assert_allclose(obs, [t, m_next, p], rtol=1e-6)
        assert not truncated
        total += r
        m = m_next
        if t == 20:
            assert terminated  # H = 20, a true terminal (t is observed)
            break
        assert not terminated
    assert t == 20


def test_currency_terminates_when_money_is_converted():
    env = gym.make("lmap/CurrencyExchange-v0")
    obs, _ = env.reset(seed=3)
    _, r, terminated, _, _ = env.step(np.array([1.0], np.float32))
    assert terminated
    assert r == pytest.approx(100.0 * obs[2])
    env.reset(seed=3)
    _, r, terminated, _, _ = env.step(np.array([0.9995], np.float32))  # leaves 0.05 < 0.1
    assert terminated
    env.reset(seed=3)
    _, r, terminated, _, _ = env.step(np.array([0.99], np.float32))  # leaves 1.0
    assert not terminated


def test_currency_l_map_horizon_variant():
    env = gym.make("lmap/CurrencyExchange-v0", horizon=50)
    env.reset(seed=0)
    steps = 0
    while True:
        steps += 1
        if env.step(np.array([-1.0], np.float32))[2]:
            break
    assert steps == 50


def test_hiv_excess_work_warning_is_suppressed_and_result_kept():
    """A stiff step where odeint(mxstep=1000) gives up: same (inaccurate) result as the raw call, no warning."""
    import warnings

    from scipy.integrate import ODEintWarning

    from lmap_client.envs import hiv

    s = np.array([1e6, 1e3, 1e5, 1e3, 1e12, 1e6])
    with pytest.warns(ODEintWarning):
        raw = odeint(hiv_rhs, s, [0.0, 20.0], args=(0.0, 0.0), mxstep=1000)[-1]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ours = hiv.integrate(s, 0.0, 0.0)
    np.testing.assert_allclose(ours, raw, rtol=1e-6)


def test_the_committed_hiv_dataset_is_the_one_its_row_names():
    """The one committed dataset (its source buffer cannot be): valid, HIV's, and the content the
    quality table's HIV row and client-py/policies/README.md name."""
    from pathlib import Path

    from lmap_client.datasets import check_file, content_digest

    path = Path(__file__).resolve().parents[1] / "policies" / "sac-hiv-s0-rerun" / "hiv-medium-replay.hdf5"
    ds = check_file(path)
    assert ds.metadata["env_id"] == "lmap/HIVTreatment-v0"
    assert len(ds) == 40_000 and len(ds.episodes()) == 800
    assert content_digest(ds) == "sha256:adb57566ff8478bb9937d48828ac1fac3fa0efc7bb33f0d95950eb1068c9f3f2"
