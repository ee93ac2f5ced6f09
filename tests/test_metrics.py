"""Metrics (ALGORITHM.md §7): exact small cases, NaN handling, statistical checks."""

import math
import warnings

import numpy as np
import pytest

from gravnav.metrics import (
    CHI2_2_95,
    consistency,
    horizontal_errors,
    monte_carlo_summary,
    nees,
    summarize_errors,
    timing_summary,
)


def test_horizontal_errors_exact():
    p_hat = np.array([[3.0, 4.0], [0.0, 0.0], [-1.0, 1.0], [np.nan, 0.0]])
    p_true = np.array([[0.0, 0.0], [0.0, 0.0], [2.0, -3.0], [0.0, 0.0]])
    e = horizontal_errors(p_hat, p_true)
    np.testing.assert_allclose(e[:3], [5.0, 0.0, 5.0], rtol=0, atol=1e-12)
    assert np.isnan(e[3])


def test_horizontal_errors_rejects_bad_shape():
    with pytest.raises(ValueError, match="p_hat"):
        horizontal_errors(np.zeros((3, 3)), np.zeros((3, 2)))


def test_summarize_errors_hand_computed():
    e = [100.0, 200.0, 300.0, 400.0, 600.0]
    s = summarize_errors(e)
    # rmse = sqrt((1+4+9+16+36)e4 / 5) = sqrt(13.2e4)
    assert s["rmse_m"] == pytest.approx(math.sqrt(132000.0), rel=1e-12)
    assert s["final_m"] == 600.0
    assert s["max_m"] == 600.0
    # p95 (linear): rank 0.95*4 = 3.8 between 400 and 600 -> 560
    assert s["p95_m"] == pytest.approx(560.0, rel=1e-12)
    assert s["success_rate"] == pytest.approx(0.8)  # 4 of 5 within 500 m (500 itself counts)
    assert s["n"] == 5 and s["n_missing"] == 0
    assert summarize_errors([500.0, 500.0001])["success_rate"] == 0.5
    assert summarize_errors(e, success_radius_m=150.0)["success_rate"] == pytest.approx(0.2)


def test_summarize_errors_nan_safe():
    s = summarize_errors([3.0, np.nan, 4.0, np.nan])
    assert s["n"] == 2 and s["n_missing"] == 2
    assert s["rmse_m"] == pytest.approx(math.sqrt(12.5))
    assert s["final_m"] == 4.0  # the last finite error
    assert s["max_m"] == 4.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        empty = summarize_errors([np.nan, np.nan])
    assert empty["n"] == 0 and empty["n_missing"] == 2
    assert all(math.isnan(empty[k]) for k in ("rmse_m", "final_m", "max_m", "p95_m", "success_rate"))
    with pytest.raises(ValueError, match="success_radius_m"):
        summarize_errors([1.0], success_radius_m=0.0)


def test_summary_values_are_plain_python():
    s = summarize_errors([1.0, 2.0])
    assert all(type(v) in (float, int) for v in s.values())
    c = consistency(np.zeros((2, 2)), np.stack([np.eye(2)] * 2), np.ones((2, 2)))
    assert all(type(v) in (float, int) for v in c.values())


def test_nees_exact():
    p_true = np.zeros((3, 2))
    p_hat = np.array([[2.0, 0.0], [1.0, 1.0], [1.0, -1.0]])
    P = np.array(
        [
            [[4.0, 0.0], [0.0, 1.0]],  # 4/4 = 1
            [[2.0, 1.0], [1.0, 2.0]],  # inv = [[2,-1],[-1,2]]/3 -> (2-2+2)/3 = 2/3
            [[2.0, 1.0], [1.0, 2.0]],  # (2+2+2)/3 = 2
        ]
    )
    np.testing.assert_allclose(nees(p_hat, P, p_true), [1.0, 2.0 / 3.0, 2.0], rtol=1e-12)


def test_nees_skips_missing_nan_and_singular_covariances():
    p_true = np.zeros((5, 2))
    p_hat = np.ones((5, 2))
    P = [
        np.eye(2),  # 2
        None,
        np.full((2, 2), np.nan),
        np.array([[1.0, 1.0], [1.0, 1.0]]),  # singular
        np.array([[1.0, 0.0], [0.0, -1.0]]),  # indefinite
    ]
    eps = nees(p_hat, P, p_true)
    assert eps[0] == pytest.approx(2.0)
    assert np.all(np.isnan(eps[1:]))
    c = consistency(p_hat, P, p_true)
    assert c["n"] == 1 and c["nees_mean"] == pytest.approx(2.0) and c["inside_95"] == 1.0
    none = consistency(p_hat, [None] * 5, p_true)
    assert none["n"] == 0 and math.isnan(none["nees_mean"]) and math.isnan(none["inside_95"])


def test_consistency_counts_the_95_ellipse_exactly():
    # NEES values 1, 5.9, 6.1, 100 with P = I: 2 of 4 inside chi2_2(0.95) = 5.991
    r = np.sqrt([1.0, 5.9, 6.1, 100.0])
    p_hat = np.stack([r, np.zeros(4)], axis=-1)
    c = consistency(p_hat, np.stack([np.eye(2)] * 4), np.zeros((4, 2)))
    assert c["inside_95"] == 0.5
    assert c["nees_mean"] == pytest.approx((1 + 5.9 + 6.1 + 100) / 4)
    assert CHI2_2_95 == pytest.approx(5.991464547, abs=1e-9)


def test_nees_of_a_calibrated_gaussian_sample():
    rng = np.random.default_rng(20240601)
    K = 20000
    # random SPD covariances, errors drawn from them
    A = rng.normal(size=(K, 2, 2)) * np.array([300.0, 50.0])[:, None]
    P = A @ A.transpose(0, 2, 1) + 10.0 * np.eye(2)
    Lc = np.linalg.cholesky(P)
    err = np.einsum("kij,kj->ki", Lc, rng.standard_normal((K, 2)))
    p_true = rng.uniform(-1e4, 1e4, size=(K, 2))
    c = consistency(p_true + err, P, p_true)
    # E[NEES] = 2, sd of the mean = 2/sqrt(K) = 0.014
    assert c["nees_mean"] == pytest.approx(2.0, abs=0.05)
    # binomial sd = sqrt(.95*.05/K) = 0.0015
    assert c["inside_95"] == pytest.approx(0.95, abs=0.006)
    # an over-confident covariance (4x too small) is detected
    c_bad = consistency(p_true + err, P / 4.0, p_true)
    assert c_bad["nees_mean"] == pytest.approx(8.0, abs=0.2)
    assert c_bad["inside_95"] < 0.6


def test_timing_summary():
    t = timing_summary([1.0, 2.0, 3.0, 4.0, 100.0, np.nan])
    assert t["step_ms_median"] == 3.0
    assert t["step_ms_p95"] == pytest.approx(4.0 + 0.8 * 96.0)  # rank 3.8
    e = timing_summary([])
    assert math.isnan(e["step_ms_median"]) and math.isnan(e["step_ms_p95"])


def test_monte_carlo_summary_exact():
    s = monte_carlo_summary([1.0, 2.0, 3.0, 4.0])
    assert s["mean"] == 2.5
    assert s["std"] == pytest.approx(math.sqrt(5.0 / 3.0))
    half = 3.182446305284263 * math.sqrt(5.0 / 3.0) / 2.0  # t_{0.975, 3}
    assert s["ci95_low"] == pytest.approx(2.5 - half, rel=1e-9)
    assert s["ci95_high"] == pytest.approx(2.5 + half, rel=1e-9)
    assert s["n"] == 4


def test_monte_carlo_summary_single_and_empty_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        one = monte_carlo_summary([7.0])
        none = monte_carlo_summary([])
        nan = monte_carlo_summary([np.nan, 3.0, 5.0])
    assert one["mean"] == 7.0 and one["n"] == 1
    assert math.isnan(one["std"]) and math.isnan(one["ci95_low"]) and math.isnan(one["ci95_high"])
    assert none["n"] == 0 and math.isnan(none["mean"])
    assert nan["n"] == 2 and nan["mean"] == 4.0 and nan["std"] == pytest.approx(math.sqrt(2.0))


def test_monte_carlo_interval_covers_the_mean_95_percent():
    rng = np.random.default_rng(7)
    x = rng.normal(10.0, 3.0, size=(4000, 5))
    cover = 0
    for row in x:
        s = monte_carlo_summary(row)
        cover += s["ci95_low"] <= 10.0 <= s["ci95_high"]
    assert cover / 4000 == pytest.approx(0.95, abs=0.012)
