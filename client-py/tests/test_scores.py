import math

import numpy as np
import pytest

from lmap_client import scores


def test_d4rl_normalized_score_constants():
    assert scores.normalized_score("lmap/HopperModNoise-v0", 3234.3) == pytest.approx(100.0)
    assert scores.normalized_score("hopper-medium-v2", -20.272305) == pytest.approx(0.0)
    # Hand-computed: 100 * (1000 + 20.272305) / (3234.3 + 20.272305).
    assert scores.normalized_score("Hopper", 1000.0) == pytest.approx(31.348_890_40, abs=1e-6)
    half = 1.629008 + 0.5 * (4592.3 - 1.629008)
    assert scores.normalized_score("lmap/Walker2dHighNoise-v0", half) == pytest.approx(50.0)
    assert scores.normalized_score("lmap/HalfCheetahNoNoise-v0", 12135.0) == pytest.approx(100.0)
    assert scores.normalized_score("halfcheetah", -280.178953) == pytest.approx(0.0)
    np.testing.assert_allclose(scores.normalized_score("walker2d", [1.629008, 4592.3]), [0.0, 100.0])


def test_hiv_and_currency_have_no_frozen_constants():
    with pytest.raises(ValueError, match="no frozen reference"):
        scores.normalized_score("lmap/HIVTreatment-v0", -47.0)
    with pytest.raises(ValueError):
        scores.normalized_score("lmap/CurrencyExchange-v0", 100.0)
    assert scores.normalized_score("lmap/CurrencyExchange-v0", 120.0, ref=(100.0, 140.0)) == pytest.approx(50.0)


def test_cvar_is_mean_of_worst_tenth():
    returns = list(range(1, 21))  # 20 returns: the worst 10 % are 1 and 2
    assert scores.cvar(returns, 0.1) == pytest.approx(1.5)
    assert scores.cvar(np.arange(15.0)[::-1], 0.1) == pytest.approx(0.5)  # ceil(1.5) = 2 worst: 0, 1
    assert scores.cvar([5.0, 3.0], 0.1) == pytest.approx(3.0)  # at least one
    assert scores.cvar([4.0, -2.0, 7.0, 1.0], 0.5) == pytest.approx(-0.5)
    with pytest.raises(ValueError):
        scores.cvar([], 0.1)


def test_mean_stderr_and_summary():
    mean, se = scores.mean_stderr([1.0, 2.0, 3.0, 4.0])
    assert mean == pytest.approx(2.5)
    assert se == pytest.approx(math.sqrt(5.0 / 3.0) / 2.0)  # std(ddof=1) = sqrt(5/3), n = 4
    assert scores.mean_stderr([7.0]) == (7.0, 0.0)
    s = scores.summarize([3234.3, -20.272305], "hopper")
    assert s["normalized_mean"] == pytest.approx(50.0)
    assert s["normalized_stderr"] == pytest.approx(50.0)
    assert "normalized_mean" not in scores.summarize([1.0, 2.0], "lmap/HIVTreatment-v0")
