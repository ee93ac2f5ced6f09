"""Tests for gravnav.world.gravimeter (ALGORITHM.md §2: white noise + bias + drift)."""

import numpy as np
import pytest

from gravnav.world.gravimeter import GravimeterModel


def test_noise_statistics_fixed_seed():
    n = 200_000
    truth = np.full(n, 12.5)
    t = np.arange(n, dtype=float)
    z = GravimeterModel(noise_mgal=0.5).measure(truth, t, np.random.default_rng(42))
    e = z - truth
    assert abs(e.mean()) < 4 * 0.5 / np.sqrt(n)
    assert e.std() == pytest.approx(0.5, rel=0.01)
    # white: lag-1 autocorrelation ~ 0
    assert abs(np.corrcoef(e[:-1], e[1:])[0, 1]) < 4 / np.sqrt(n)
    # reproducible with the same seed, different with another
    z2 = GravimeterModel(noise_mgal=0.5).measure(truth, t, np.random.default_rng(42))
    assert np.array_equal(z, z2)
    assert not np.array_equal(z, GravimeterModel().measure(truth, t, np.random.default_rng(43)))


def test_bias_and_drift_exact_without_noise():
    truth = np.array([0.0, -3.0, 7.25, np.nan, 1.0])
    t = np.array([0.0, 1800.0, 3600.0, 5400.0, 36000.0])
    g = GravimeterModel(noise_mgal=0.0, bias_mgal=2.0, drift_mgal_per_h=0.3)
    z = g.measure(truth, t, np.random.default_rng(0))
    expected = truth + 2.0 + 0.3 * t / 3600.0
    assert np.array_equal(np.isnan(z), np.isnan(truth))
    assert np.allclose(z[~np.isnan(z)], expected[~np.isnan(expected)], rtol=0, atol=1e-12)
    assert z[4] == pytest.approx(1.0 + 2.0 + 3.0, abs=1e-12)  # 10 h at 0.3 mGal/h


def test_bias_and_drift_with_noise_mean():
    n = 100_000
    t = np.full(n, 7200.0)
    g = GravimeterModel(noise_mgal=0.5, bias_mgal=-1.0, drift_mgal_per_h=0.5)
    z = g.measure(np.zeros(n), t, np.random.default_rng(7))
    assert z.mean() == pytest.approx(-1.0 + 1.0, abs=4 * 0.5 / np.sqrt(n))


def test_validation():
    with pytest.raises(ValueError, match="noise_mgal"):
        GravimeterModel(noise_mgal=-0.1)
    with pytest.raises(ValueError, match="bias_mgal"):
        GravimeterModel(bias_mgal=float("nan"))
    with pytest.raises(ValueError):
        GravimeterModel().measure(np.zeros(3), np.zeros(4), np.random.default_rng(0))
    with pytest.raises(TypeError):
        GravimeterModel(0.5)  # keyword-only
