"""Resampling schemes and log-domain weight utilities (ALGORITHM.md §5, step 6)."""

from __future__ import annotations

import numpy as np
import pytest

from gravnav.matchers.resampling import (
    RESAMPLERS,
    effective_sample_size,
    get_resampler,
    log_sum_exp,
    normalize_log_weights,
    resample_log,
    residual,
    stratified,
    systematic,
)

SCHEMES = sorted(RESAMPLERS)


def test_registry_names():
    assert set(RESAMPLERS) == {"systematic", "stratified", "multinomial", "residual"}
    assert get_resampler("systematic") is systematic
    with pytest.raises(ValueError, match="resampler"):
        get_resampler("nope")


@pytest.mark.parametrize("name", SCHEMES)
def test_all_weight_on_particle_10(name):
    w = np.zeros(50)
    w[10] = 1.0
    for seed in range(5):
        idx = RESAMPLERS[name](w, np.random.default_rng(seed))
        assert idx.shape == (50,)
        assert np.all(idx == 10)


@pytest.mark.parametrize("name", ["systematic", "stratified", "residual"])
def test_uniform_weights_give_identity(name):
    n = 37
    for seed in range(10):
        idx = RESAMPLERS[name](np.full(n, 1.0 / n), np.random.default_rng(seed))
        np.testing.assert_array_equal(idx, np.arange(n))


def test_systematic_counts_are_floor_or_ceil():
    rng = np.random.default_rng(3)
    w = rng.random(100) ** 3
    w /= w.sum()
    for seed in range(20):
        idx = systematic(w, np.random.default_rng(seed))
        counts = np.bincount(idx, minlength=100)
        assert counts.sum() == 100
        assert np.all(counts >= np.floor(100 * w) - 1e-9) and np.all(counts <= np.ceil(100 * w) + 1e-9)


def test_residual_keeps_deterministic_copies():
    w = np.array([0.55, 0.3, 0.1, 0.05])
    for seed in range(20):
        counts = np.bincount(residual(w, np.random.default_rng(seed), 10), minlength=4)
        assert counts.sum() == 10
        assert np.all(counts >= np.floor(10 * w))


@pytest.mark.parametrize("name", SCHEMES)
def test_unbiased_counts(name):
    w = np.array([0.5, 0.25, 0.125, 0.0625, 0.0625, 0.0])
    rng = np.random.default_rng(11)
    reps = 2000
    counts = np.zeros(6)
    for _ in range(reps):
        counts += np.bincount(RESAMPLERS[name](w, rng), minlength=6)
    mean = counts / reps
    np.testing.assert_allclose(mean, 6 * w, atol=0.06)
    assert counts[-1] == 0  # a zero-weight particle is never picked


@pytest.mark.parametrize("name", SCHEMES)
def test_output_size_sorted_and_reproducible(name):
    w = np.random.default_rng(0).random(30)
    w /= w.sum()
    a = RESAMPLERS[name](w, np.random.default_rng(5), 45)
    b = RESAMPLERS[name](w, np.random.default_rng(5), 45)
    assert a.shape == (45,) and a.dtype.kind == "i"
    np.testing.assert_array_equal(a, b)
    assert np.all(np.diff(a) >= 0) and a.min() >= 0 and a.max() < 30


def test_bad_weights_raise():
    with pytest.raises(ValueError):
        systematic(np.zeros(4), np.random.default_rng(0))
    with pytest.raises(ValueError):
        stratified(np.array([0.5, -0.1, 0.6]), np.random.default_rng(0))
    with pytest.raises(ValueError):
        systematic(np.array([0.5, np.nan]), np.random.default_rng(0))


def test_effective_sample_size_exact_cases():
    assert effective_sample_size(np.zeros(200)) == pytest.approx(200.0, rel=1e-12)
    assert effective_sample_size(np.full(64, -1234.5)) == pytest.approx(64.0, rel=1e-12)
    one_hot = np.full(10, -np.inf)
    one_hot[3] = 0.0
    assert effective_sample_size(one_hot) == pytest.approx(1.0)
    two = np.array([np.log(0.5), np.log(0.5), -np.inf])
    assert effective_sample_size(two) == pytest.approx(2.0)
    # weights (0.75, 0.25): 1 / (0.5625 + 0.0625) = 1.6
    assert effective_sample_size(np.log([3.0, 1.0])) == pytest.approx(1.6)
    assert effective_sample_size(np.full(5, -np.inf)) == 0.0


def test_normalize_log_weights_huge_negative_does_not_underflow():
    lw = np.array([-1e6, -1e6 - 1.0, -1e6 - 2.0, -np.inf])
    out = normalize_log_weights(lw)
    assert np.all(np.isfinite(out[:3])) and out[3] == -np.inf
    w = np.exp(out)
    assert w.sum() == pytest.approx(1.0, rel=1e-12)
    e = np.exp(-np.arange(3.0))
    np.testing.assert_allclose(w[:3], e / e.sum(), rtol=1e-12)
    assert log_sum_exp(lw) == pytest.approx(-1e6 + np.log(e.sum()), rel=0, abs=1e-9)
    # naive exp would give 0/0 here
    with np.errstate(invalid="ignore", divide="ignore"):
        assert np.isnan(np.exp(lw) / np.exp(lw).sum()).all()


def test_normalize_log_weights_degenerate_raises():
    with pytest.raises(ValueError, match="log_w"):
        normalize_log_weights(np.full(4, -np.inf))
    with pytest.raises(ValueError, match="log_w"):
        normalize_log_weights(np.array([0.0, np.nan]))


def test_resample_log_matches_linear():
    lw = np.array([-1e5, -1e5 + np.log(3.0)])
    idx = resample_log(lw, np.random.default_rng(2), "systematic", 8)
    assert np.bincount(idx, minlength=2).tolist() == [2, 6]
