"""Suitability index A(p) (ALGORITHM.md §4): components, normalization, fusion, cache."""

import numpy as np
import pytest

import gravnav.maps.suitability as suit_mod
from gravnav.maps.grid import GravityMap
from gravnav.maps.suitability import (
    SuitabilityConfig,
    cache_path,
    default_cache_dir,
    normalize_component,
    suitability,
    suitability_components,
    uniqueness_shifts,
)
from gravnav.maps.synthetic import correlated_noise, striped_field

CFG = SuitabilityConfig()


def grid(values, d=500.0):
    return GravityMap(np.asarray(values, dtype=float), 0.0, 0.0, d, d, name="t")


# ---------------------------------------------------------------- brute-force references
def window_nodes(v, i, j, h):
    ny, nx = v.shape
    out = []
    for a in range(i - h, i + h + 1):
        for b in range(j - h, j + h + 1):
            if 0 <= a < ny and 0 <= b < nx and np.isfinite(v[a, b]):
                out.append((a, b))
    return out


def ref_g2(v, i, j, h):
    vals = np.array([v[a, b] for a, b in window_nodes(v, i, j, h)])
    return vals.std()


def ref_g3(v, i, j, h, bins):
    lo, hi = np.nanmin(v), np.nanmax(v)
    vals = np.array([v[a, b] for a, b in window_nodes(v, i, j, h)])
    k = np.clip(np.floor((vals - lo) / (hi - lo) * bins).astype(int), 0, bins - 1)
    p = np.bincount(k, minlength=bins) / len(vals)
    p = p[p > 0]
    return -np.sum(p * np.log(p))


def ref_g4(v, i, j, cfg):
    w = cfg.window_cells
    h = (w - 1) // 2
    ny, nx = v.shape
    floor = 1e-12 * np.nanmean((v - np.nanmedian(v)) ** 2)
    half = uniqueness_shifts(cfg)
    best = -np.inf
    for di, dj in np.concatenate([half, -half]):
        a, b = [], []
        for r in range(i - h, i + h + 1):
            for c in range(j - h, j + h + 1):
                r2, c2 = r + di, c + dj
                inside = 0 <= r < ny and 0 <= c < nx and 0 <= r2 < ny and 0 <= c2 < nx
                if inside and np.isfinite(v[r, c]) and np.isfinite(v[r2, c2]):
                    a.append(v[r, c])
                    b.append(v[r2, c2])
        if len(a) < cfg.min_pair_fraction * w * w:
            continue
        a, b = np.array(a), np.array(b)
        va, vb = a.var(), b.var()
        if va <= floor:
            rho = 1.0
        elif vb <= floor:
            rho = 0.0
        else:
            rho = np.mean((a - a.mean()) * (b - b.mean())) / np.sqrt(va * vb)
        best = max(best, rho)
    return 0.0 if best == -np.inf else 1.0 - best


@pytest.fixture(scope="module")
def rough():
    rng = np.random.default_rng(3)
    v = 5.0 * correlated_noise(rng, (48, 52), (1.5, 1.5)) + 0.02 * np.arange(52)[None, :]
    v[20:24, 30:35] = np.nan  # a coverage gap
    return v


def test_components_match_brute_force_at_sample_nodes(rough):
    comps = suitability_components(rough, 500.0, 400.0, CFG)
    h = 4
    nodes = [(24, 26), (0, 0), (2, 50), (47, 10), (19, 29), (25, 36), (10, 10)]
    for i, j in nodes:
        assert comps["G2"][i, j] == pytest.approx(ref_g2(rough, i, j, h), rel=1e-9, abs=1e-9)
        assert comps["G3"][i, j] == pytest.approx(ref_g3(rough, i, j, h, CFG.bins), abs=1e-9)
        assert comps["G4"][i, j] == pytest.approx(ref_g4(rough, i, j, CFG), abs=1e-7)
    # G1: central differences with the spacing, away from the gap
    gy, gx = np.gradient(rough, 400.0, 500.0)
    np.testing.assert_allclose(comps["G1"][5:15, 5:45], np.hypot(gx, gy)[5:15, 5:45], rtol=1e-12)
    # next to the gap G1 uses one-sided differences (finite, not NaN)
    assert np.isfinite(comps["G1"][24, 32])
    assert comps["G1"][24, 32] == pytest.approx(
        np.hypot((rough[24, 33] - rough[24, 31]) / 1000.0, (rough[25, 32] - rough[24, 32]) / 400.0)
    )
    for k in ("G1", "G2", "G3", "G4"):
        assert np.array_equal(np.isnan(comps[k]), np.isnan(rough)), k


@pytest.mark.parametrize("shape", [(40, 44), (12, 30), (5, 5)])
def test_gap_free_fast_path_equals_the_general_pair_masked_path(shape, monkeypatch):
    v = 3.0 * correlated_noise(np.random.default_rng(5), shape, (1.2, 1.2))
    fast = suitability_components(v, 500.0, 500.0, CFG)["G4"]
    general = suit_mod._pair_box_sums
    monkeypatch.setattr(
        suit_mod, "_pair_box_sums", lambda v0, vf, all_valid, *rest: general(v0, vf, False, *rest)
    )
    slow = suitability_components(v, 500.0, 500.0, CFG)["G4"]
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-12)
    for i, j in [(0, 0), (shape[0] // 2, shape[1] // 2), (shape[0] - 1, 1), (2, shape[1] - 3)]:
        assert fast[i, j] == pytest.approx(ref_g4(v, i, j, CFG), abs=1e-7)


def test_constant_map_has_zero_suitability_everywhere():
    m = grid(np.full((40, 50), 12.345))
    comps = suitability_components(m.values, m.dx, m.dy, CFG)
    for k, g in comps.items():
        assert np.all(g == 0.0), k
    a = suitability(m, cache=False)
    assert a.shape == m.shape
    assert np.all(a.values == 0.0)


def test_strong_corner_feature_scores_higher_than_the_flat_part():
    rng = np.random.default_rng(0)
    ny = nx = 80
    y, x = np.mgrid[0:ny, 0:nx]
    v = 0.05 * correlated_noise(rng, (ny, nx), (3.0, 3.0))
    v += 40.0 * np.exp(-((x - 12.0) ** 2 + (y - 12.0) ** 2) / (2 * 6.0**2))
    v += 25.0 * np.exp(-((x - 22.0) ** 2 + (y - 6.0) ** 2) / (2 * 3.0**2))
    a = suitability(grid(v), cache=False).values
    assert np.all((a >= 0.0) & (a <= 1.0))
    corner = a[:30, :30].mean()
    flat = a[45:, 45:].mean()
    assert corner > 0.4
    assert flat < 0.1
    assert corner > flat + 0.3


def test_global_bins_give_near_zero_entropy_on_a_nearly_flat_region():
    rng = np.random.default_rng(1)
    ny = nx = 60
    y, x = np.mgrid[0:ny, 0:nx]
    v = 100.0 * np.exp(-((x - 8.0) ** 2 + (y - 8.0) ** 2) / (2 * 4.0**2))
    v += 0.05 * rng.standard_normal((ny, nx))  # white noise, much smaller than one bin (~3 mGal)
    comps = suitability_components(v, 500.0, 500.0, CFG)
    flat_g3 = comps["G3"][30:, 30:]
    assert flat_g3.max() < 0.25 and flat_g3.mean() < 0.05
    # per-window bin edges (the rejected alternative) would give the noise nearly full entropy
    win = v[40:49, 40:49].ravel()
    k = np.clip(np.floor((win - win.min()) / np.ptp(win) * 32).astype(int), 0, 31)
    p = np.bincount(k, minlength=32) / k.size
    p = p[p > 0]
    assert -np.sum(p * np.log(p)) > 2.5
    # and the feature itself has high entropy
    assert comps["G3"][8, 8] > 1.5


def test_uniqueness_is_lower_on_stripes_than_on_a_rough_random_field():
    m_striped = striped_field(np.random.default_rng(2), nx=90, ny=90, period_m=15_000.0, heading_deg=30.0,
                              perturbation_mgal=0.3)
    v_rough = 10.0 * correlated_noise(np.random.default_rng(2), (90, 90), (1.0, 1.0))
    g4_striped = suitability_components(m_striped.values, 500.0, 500.0, CFG)["G4"][20:70, 20:70]
    g4_rough = suitability_components(v_rough, 500.0, 500.0, CFG)["G4"][20:70, 20:70]
    assert np.median(g4_striped) < 0.1
    assert np.median(g4_rough) > 0.4
    assert np.median(g4_rough) > 5 * np.median(g4_striped)


def test_uniqueness_shift_set():
    for w in (3, 5, 9, 15):
        cfg = SuitabilityConfig(window_cells=w)
        s = uniqueness_shifts(cfg)
        length = np.hypot(s[:, 0], s[:, 1])
        assert np.all(length >= (w - 1) // 2) and np.all(length <= 2 * w)
        pairs = {tuple(t) for t in s}
        assert not any((-a, -b) in pairs for a, b in pairs)
    s = uniqueness_shifts(CFG)
    assert len(s) == 24  # 8 half-circle directions x 3 lengths (the other 8 directions by symmetry)
    assert {(0, 4), (4, 0), (0, 18), (18, 0)} <= {tuple(t) for t in s}


def test_normalization_exact_cases():
    g = np.arange(101, dtype=float)  # percentiles 1 and 99 are exactly 1 and 99
    n = normalize_component(g, (1.0, 99.0))
    assert n[0] == 0.0 and n[1] == 0.0 and n[100] == 1.0 and n[99] == 1.0
    assert n[50] == pytest.approx(49.0 / 98.0)
    assert np.all(normalize_component(np.full(7, 3.3)) == 0.0)
    # degenerate percentile range: fall back to min / max
    g = np.zeros(1000)
    g[:3] = 5.0
    n = normalize_component(g)
    assert n[0] == 1.0 and n[-1] == 0.0
    g = np.array([1.0, np.nan, 3.0])
    n = normalize_component(g, (0.0, 100.0))
    assert n[0] == 0.0 and np.isnan(n[1]) and n[2] == 1.0


def test_fused_index_is_the_weighted_sum_and_nan_at_nan_nodes(rough):
    cfg = SuitabilityConfig(alphas=(0.1, 0.2, 0.3, 0.4))
    comps = suitability_components(rough, 500.0, 500.0, cfg)
    keys = ("G1", "G2", "G3", "G4")
    expected = sum(a * normalize_component(comps[k], cfg.percentiles) for a, k in zip(cfg.alphas, keys))
    a = suitability(grid(rough), cfg, cache=False).values
    np.testing.assert_allclose(a, expected, rtol=0, atol=1e-15)
    assert np.array_equal(np.isnan(a), np.isnan(rough))
    finite = a[np.isfinite(a)]
    assert finite.min() >= 0.0 and finite.max() <= 1.0
    only_g1 = suitability(grid(rough), SuitabilityConfig(alphas=(1, 0, 0, 0)), cache=False).values
    np.testing.assert_array_equal(only_g1, normalize_component(comps["G1"]))


def test_cache_writes_then_loads(tmp_path, monkeypatch, rough):
    m = grid(rough)
    a1 = suitability(m, cache_dir=tmp_path)
    files = list(tmp_path.glob("suitability-*.npy"))
    assert files == [cache_path(m, CFG, tmp_path)]
    assert a1.name == "t-suitability" and (a1.x0, a1.dx) == (m.x0, m.dx)

    def boom(*args, **kwargs):
        raise AssertionError("recomputed despite a cache hit")

    monkeypatch.setattr(suit_mod, "suitability_components", boom)
    a2 = suitability(m, cache_dir=tmp_path)
    np.testing.assert_array_equal(a1.values, a2.values)
    # another configuration or another map is another key, hence computed
    with pytest.raises(AssertionError, match="recomputed"):
        suitability(m, SuitabilityConfig(window_cells=7), cache_dir=tmp_path)
    with pytest.raises(AssertionError, match="recomputed"):
        suitability(m.with_values(rough + 1.0), cache_dir=tmp_path)
    # cache=False never reads
    with pytest.raises(AssertionError, match="recomputed"):
        suitability(m, cache=False)


def test_cache_disabled_writes_nothing_and_corrupt_files_are_recomputed(tmp_path, monkeypatch, rough):
    monkeypatch.setenv("GRAVNAV_CACHE", str(tmp_path / "root"))
    assert default_cache_dir() == tmp_path / "root" / "suitability"
    m = grid(rough)
    suitability(m, cache=False)
    assert not (tmp_path / "root").exists()
    a = suitability(m)  # default directory from GRAVNAV_CACHE
    path = cache_path(m, CFG)
    assert path.parent == tmp_path / "root" / "suitability" and path.exists()
    path.write_bytes(b"not a numpy file")
    b = suitability(m)
    np.testing.assert_array_equal(a.values, b.values)
    assert np.array_equal(np.load(path), a.values, equal_nan=True)


def test_default_cache_dir_without_env(monkeypatch, tmp_path):
    monkeypatch.delenv("GRAVNAV_CACHE", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / ".cache" / "gravnav" / "suitability"


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(window_cells=8), "window_cells"),
        (dict(window_cells=1), "window_cells"),
        (dict(bins=1), "bins"),
        (dict(alphas=(0.5, 0.5, 0.5, 0.5)), "alphas"),
        (dict(alphas=(1.0, 0.0, 0.0)), "alphas"),
        (dict(alphas=(1.5, -0.5, 0.0, 0.0)), "alphas"),
        (dict(percentiles=(99.0, 1.0)), "percentiles"),
        (dict(uniqueness_directions=7), "uniqueness_directions"),
        (dict(uniqueness_lengths=0), "uniqueness_lengths"),
        (dict(min_pair_fraction=0.0), "min_pair_fraction"),
    ],
)
def test_config_rejects_invalid_values(kwargs, field):
    with pytest.raises(ValueError, match=field):
        SuitabilityConfig(**kwargs)


def test_config_is_frozen_keyword_only_and_normalizes_lists():
    cfg = SuitabilityConfig(alphas=[0.25, 0.25, 0.25, 0.25], percentiles=[1, 99])
    assert cfg == CFG and isinstance(cfg.alphas, tuple)
    with pytest.raises(TypeError):
        SuitabilityConfig(9)  # keyword-only
    with pytest.raises(AttributeError):
        cfg.bins = 3


def test_all_nan_map_gives_all_nan():
    v = np.full((10, 12), np.nan)
    comps = suitability_components(v, 1.0, 1.0, CFG)
    assert all(np.isnan(g).all() for g in comps.values())
