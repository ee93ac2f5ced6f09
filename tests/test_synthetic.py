"""Synthetic scenario fields and the map-error field (ALGORITHM.md §2, §8)."""

import numpy as np
import pytest

from gravnav.conventions import heading_to_unit
from gravnav.maps.grid import GravityMap
from gravnav.maps.synthetic import (
    correlated_noise,
    flat_field,
    map_error_field,
    strong_field,
    striped_field,
    truth_field,
)

SMALL = dict(nx=240, ny=200, spacing_m=500.0)


def rms_gradient_mgal_per_km(m: GravityMap) -> float:
    gy, gx = np.gradient(m.values, m.dy / 1000.0, m.dx / 1000.0)
    return float(np.sqrt(np.mean(gx**2 + gy**2)))


def lag_correlation(e: np.ndarray, lag: int, axis: int) -> float:
    a = np.moveaxis(e, axis, -1)
    x, y = a[..., :-lag], a[..., lag:]
    return float(np.mean(x * y) / np.sqrt(np.mean(x * x) * np.mean(y * y)))


@pytest.mark.parametrize("gen", [strong_field, flat_field, striped_field])
def test_generators_are_deterministic_per_seed(gen):
    a = gen(np.random.default_rng(7), **SMALL)
    b = gen(np.random.default_rng(7), **SMALL)
    c = gen(np.random.default_rng(8), **SMALL)
    np.testing.assert_array_equal(a.values, b.values)
    assert np.max(np.abs(a.values - c.values)) > 0.1
    assert a.shape == (200, 240) and a.dx == a.dy == 500.0 and a.frame is None
    # centred on the local origin
    x0, x1, y0, y1 = a.extent
    assert x0 == pytest.approx(-x1) and y0 == pytest.approx(-y1)


def test_map_error_is_deterministic_per_seed():
    g = flat_field(np.random.default_rng(0), **SMALL)
    a = map_error_field(g, np.random.default_rng(3))
    b = map_error_field(g, np.random.default_rng(3))
    c = map_error_field(g, np.random.default_rng(4))
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 0.1


def test_strong_field_is_much_rougher_than_flat_field():
    strong = strong_field(np.random.default_rng(1))
    flat = flat_field(np.random.default_rng(1))
    g_strong, g_flat = rms_gradient_mgal_per_km(strong), rms_gradient_mgal_per_km(flat)
    assert 2.0 < g_strong < 8.0  # several mGal/km
    assert g_strong > 10.0 * g_flat
    # tens of mGal of seamounts and a negative trench
    assert strong.values.max() > 40.0 and strong.values.min() < -20.0


def test_flat_field_range_and_gradient():
    flat = flat_field(np.random.default_rng(2))
    assert rms_gradient_mgal_per_km(flat) == pytest.approx(0.2, rel=1e-12)
    assert 1.0 < np.ptp(flat.values) < 10.0  # a few mGal
    assert abs(flat.values.mean()) < 1e-9
    other = flat_field(np.random.default_rng(2), rms_gradient_mgal_per_km=0.1)
    assert rms_gradient_mgal_per_km(other) == pytest.approx(0.1, rel=1e-12)


@pytest.mark.parametrize("heading_deg", [0.0, 30.0, 100.0])
def test_striped_field_autocorrelation_peaks_at_the_period(heading_deg):
    period = 15_000.0
    m = striped_field(np.random.default_rng(5), period_m=period, heading_deg=heading_deg)
    normal = heading_to_unit(np.deg2rad(heading_deg + 90.0))
    along = heading_to_unit(np.deg2rad(heading_deg))
    step = 250.0
    s = np.arange(-100_000.0, 100_000.0 + step, step)
    offsets = np.linspace(-40_000.0, 40_000.0, 9)
    profiles = offsets[:, None, None] * along + s[None, :, None] * normal  # (9, n, 2)
    z = m.interp(profiles)
    assert np.isfinite(z).all()
    z = z - z.mean(axis=1, keepdims=True)
    n = z.shape[1]
    lags = np.arange(1, n // 2)
    ac = np.array([np.mean(z[:, :-k] * z[:, k:]) for k in lags]) / np.mean(z * z)
    first_min = np.argmax(ac < 0)
    k_peak = lags[first_min + np.argmax(ac[first_min : first_min + int(1.5 * period / step)])]
    assert k_peak * step == pytest.approx(period, rel=0.10)
    assert ac[k_peak - 1] > 0.7  # a strong secondary peak: ambiguous across ridges
    # along the crests the field barely changes: every along-ridge shift matches
    crest = m.interp(s[:, None] * along)
    assert np.std(crest) < 0.15 * np.std(m.values)


def test_striped_field_rejects_a_sub_nyquist_period():
    with pytest.raises(ValueError, match="period_m"):
        striped_field(np.random.default_rng(0), period_m=900.0)


def test_map_error_std_and_gaussian_correlation_length():
    corr = 5000.0
    grid = GravityMap(np.zeros((400, 400)), 0.0, 0.0, 500.0, 500.0)
    e = map_error_field(grid, np.random.default_rng(11), sigma_mgal=1.3, correlation_m=corr)
    assert e.shape == (400, 400)
    assert e.std() == pytest.approx(1.3, abs=1e-9)
    assert abs(e.mean()) < 1e-12
    lag = int(corr / 500.0)
    for axis in (0, 1):
        # Gaussian correlation exp(-r^2 / (2 l^2)): exp(-1/2) at l, exp(-2) at 2 l
        assert lag_correlation(e, lag, axis) == pytest.approx(np.exp(-0.5), abs=0.1)
        assert lag_correlation(e, 2 * lag, axis) == pytest.approx(np.exp(-2.0), abs=0.1)
        assert lag_correlation(e, lag // 2, axis) == pytest.approx(np.exp(-0.125), abs=0.1)


def test_map_error_correlation_is_in_metres_on_anisotropic_grids():
    grid = GravityMap(np.zeros((300, 600)), 0.0, 0.0, 250.0, 1000.0)  # dx 250 m, dy 1 km
    e = map_error_field(grid, np.random.default_rng(12), sigma_mgal=1.0, correlation_m=5000.0)
    assert lag_correlation(e, 20, axis=1) == pytest.approx(np.exp(-0.5), abs=0.1)  # 20 x 250 m
    assert lag_correlation(e, 5, axis=0) == pytest.approx(np.exp(-0.5), abs=0.1)  # 5 x 1 km


def test_white_map_error_and_zero_sigma():
    grid = GravityMap(np.zeros((200, 200)), 0.0, 0.0, 500.0, 500.0)
    e = map_error_field(grid, np.random.default_rng(0), sigma_mgal=1.0, correlation_m=0.0)
    assert abs(lag_correlation(e, 1, 1)) < 0.05
    assert np.all(map_error_field(grid, np.random.default_rng(0), sigma_mgal=0.0) == 0.0)
    with pytest.raises(ValueError, match="sigma_mgal"):
        map_error_field(grid, np.random.default_rng(0), sigma_mgal=-1.0)
    with pytest.raises(ValueError, match="correlation_m"):
        map_error_field(grid, np.random.default_rng(0), correlation_m=-5.0)


def test_truth_is_reference_plus_error_plus_offset():
    ref = strong_field(np.random.default_rng(0), **SMALL)
    values = ref.values.copy()
    values[10:20, 30:40] = np.nan
    ref = ref.with_values(values)
    truth = truth_field(
        ref, np.random.default_rng(9), error_sigma_mgal=1.0, correlation_m=5000.0, datum_offset_mgal=7.5
    )
    e = map_error_field(ref, np.random.default_rng(9), sigma_mgal=1.0, correlation_m=5000.0)
    np.testing.assert_allclose(truth.values, ref.values + e + 7.5, rtol=0, atol=1e-12)
    assert np.array_equal(np.isnan(truth.values), np.isnan(ref.values))
    assert (truth.x0, truth.y0, truth.dx, truth.dy, truth.method) == (ref.x0, ref.y0, ref.dx, ref.dy, ref.method)
    # no inverse crime: the truth differs from the matcher's map by ~sigma
    d = truth.values - ref.values - 7.5
    assert np.nanstd(d) == pytest.approx(1.0, abs=0.05)


def test_correlated_noise_is_unit_and_rejects_negative_sigma():
    e = correlated_noise(np.random.default_rng(0), (50, 60), (2.0, 3.0))
    assert e.shape == (50, 60)
    assert e.std() == pytest.approx(1.0, abs=1e-12) and abs(e.mean()) < 1e-12
    with pytest.raises(ValueError, match="sigma_cells"):
        correlated_noise(np.random.default_rng(0), (5, 5), (-1.0, 1.0))
