"""Multi-scale pyramid and the along-track low-pass (ALGORITHM.md §3)."""

import numpy as np
import pytest
from scipy import ndimage

from gravnav.maps.grid import GravityMap
from gravnav.maps.pyramid import (
    MultiScaleMap,
    build_pyramid,
    default_sigmas_cells,
    lowpass_map,
    lowpass_sequence,
)
from gravnav.maps.suitability import SuitabilityConfig, suitability
from gravnav.maps.synthetic import strong_field


@pytest.fixture(scope="module")
def strong():
    return strong_field(np.random.default_rng(4), nx=90, ny=80, spacing_m=500.0)


def rms_gradient(values, d):
    gy, gx = np.gradient(values, d)
    return float(np.sqrt(np.nanmean(gx**2 + gy**2)))


def test_default_pyramid_structure(strong, tmp_path):
    p = build_pyramid(strong, cache_dir=tmp_path)
    assert p.n_scales == 3
    assert p.sigmas_cells == (4.0, 2.0, 0.0)
    assert p.finest is strong and p.scales[-1] is strong
    np.testing.assert_array_equal(p.finest.values, strong.values)
    for m, a in zip(p.scales, p.suitability):
        assert (m.x0, m.y0, m.dx, m.dy, m.shape) == (strong.x0, strong.y0, strong.dx, strong.dy, strong.shape)
        assert a.shape == m.shape
        assert np.all((a.values >= 0) & (a.values <= 1))
    # the coarse scales are the Gaussian low-pass of the map, and A_s is the suitability of each scale
    expected = ndimage.gaussian_filter(strong.values, 4.0, mode="nearest")
    np.testing.assert_allclose(p.scales[0].values, expected, atol=1e-12)
    np.testing.assert_array_equal(p.suitability[1].values, suitability(p.scales[1], cache=False).values)
    assert len(list(tmp_path.glob("suitability-*.npy"))) == 3


def test_coarser_scales_are_smoother(strong, tmp_path):
    p = build_pyramid(strong, n_scales=4, sigmas_cells=(6.0, 3.0, 1.5), cache_dir=tmp_path)
    g = [rms_gradient(m.values, 500.0) for m in p.scales]
    assert g[0] < g[1] < g[2] < g[3]
    assert g[0] < 0.9 * g[3]
    # on a rough field (white noise) the low-pass removes most of the gradient
    rough = strong.with_values(np.random.default_rng(0).standard_normal(strong.shape))
    p = build_pyramid(rough, cache=False)
    g = [rms_gradient(m.values, 500.0) for m in p.scales]
    assert g[0] < g[1] < 0.2 * g[2]


def test_constant_map_stays_constant_and_has_zero_suitability(tmp_path):
    m = GravityMap(np.full((40, 30), -3.25), 100.0, -50.0, 250.0, 300.0)
    p = build_pyramid(m, cache_dir=tmp_path)
    for s in p.scales:
        np.testing.assert_allclose(s.values, -3.25, rtol=0, atol=1e-12)
    for a in p.suitability:
        assert np.all(a.values == 0.0)


def test_nan_gap_stays_nan_and_does_not_spread():
    v = np.full((30, 30), 7.0)
    v[10:14, 12:20] = np.nan
    out = lowpass_map(v, 3.0)
    assert np.array_equal(np.isnan(out), np.isnan(v))
    np.testing.assert_allclose(out[np.isfinite(out)], 7.0, rtol=0, atol=1e-12)
    # a linear ramp next to a gap: the normalized convolution stays a weighted mean of valid nodes
    ramp = np.tile(np.arange(30.0), (30, 1))
    ramp[10:14, 12:20] = np.nan
    r = lowpass_map(ramp, 2.0)
    assert np.all(np.isfinite(r[np.isfinite(ramp)]))
    assert np.nanmin(r) >= 0.0 and np.nanmax(r) <= 29.0
    # rows 22.. lie beyond the kernel radius (8 cells) of the gap: the plain low-pass of a ramp
    np.testing.assert_allclose(r[22:28, 9:21], np.tile(np.arange(30.0)[9:21], (6, 1)), atol=1e-9)


def test_single_scale_and_mismatched_sigmas(strong, tmp_path):
    p = build_pyramid(strong, n_scales=1, cache_dir=tmp_path)
    assert p.n_scales == 1 and p.finest is strong and p.sigmas_cells == (0.0,)
    with pytest.raises(ValueError, match="sigmas_cells"):
        build_pyramid(strong, n_scales=3, sigmas_cells=(4.0,), cache=False)
    with pytest.raises(ValueError, match="sigmas_cells"):
        build_pyramid(strong, n_scales=1, sigmas_cells=(4.0, 2.0), cache=False)
    with pytest.raises(ValueError, match="sigmas_cells"):
        build_pyramid(strong, n_scales=3, sigmas_cells=(2.0, 4.0), cache=False)  # not coarse .. fine
    with pytest.raises(ValueError, match="n_scales"):
        build_pyramid(strong, n_scales=0, cache=False)
    assert default_sigmas_cells(3) == (4.0, 2.0)
    assert default_sigmas_cells(2) == (2.0,)
    assert default_sigmas_cells(1) == ()


def test_suitability_config_is_passed_to_every_scale(strong, tmp_path):
    cfg = SuitabilityConfig(window_cells=5, alphas=(1.0, 0.0, 0.0, 0.0))
    p = build_pyramid(strong, n_scales=2, sigmas_cells=(3.0,), suitability=cfg, cache=False)
    for m, a in zip(p.scales, p.suitability):
        np.testing.assert_array_equal(a.values, suitability(m, cfg, cache=False).values)
    assert not list(tmp_path.iterdir())


def test_along_track_sigma_conversion(strong):
    p = build_pyramid(strong, cache=False)
    # 4 cells x 500 m at 150 m between samples
    assert p.along_track_sigma_samples(0, 150.0) == pytest.approx(4.0 * 500.0 / 150.0)
    assert p.along_track_sigma_samples(1, 500.0) == pytest.approx(2.0)
    assert p.along_track_sigma_samples(-1, 150.0) == 0.0
    with pytest.raises(ValueError, match="spacing_m"):
        p.along_track_sigma_samples(0, 0.0)


def test_lowpass_sequence_of_a_constant_and_with_gaps():
    z = np.full(50, 4.5)
    np.testing.assert_allclose(lowpass_sequence(z, 3.0), 4.5, rtol=0, atol=1e-12)
    z[[3, 20, 21, 49]] = np.nan
    out = lowpass_sequence(z, 3.0)
    assert np.array_equal(np.isnan(out), np.isnan(z))
    np.testing.assert_allclose(out[np.isfinite(out)], 4.5, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(lowpass_sequence(z, 0.0), z)
    with pytest.raises(ValueError, match="sigma_samples"):
        lowpass_sequence(z, -1.0)
    # batches along the last axis
    batch = np.stack([np.arange(40.0), np.full(40, 2.0)])
    out = lowpass_sequence(batch, 2.0)
    np.testing.assert_allclose(out[1], 2.0, atol=1e-12)
    np.testing.assert_allclose(out[0], ndimage.gaussian_filter1d(np.arange(40.0), 2.0, mode="nearest"))


def test_sequence_lowpass_matches_the_coarse_map_along_a_track():
    # a field varying only east-west: the 2-D Gaussian low-pass equals the 1-D one along an east track
    x = np.arange(120) * 500.0
    row = 10.0 * np.sin(2 * np.pi * x / 9000.0) + 3.0 * np.cos(2 * np.pi * x / 4000.0)
    m = GravityMap(np.tile(row, (40, 1)), 0.0, 0.0, 500.0, 500.0)
    p = build_pyramid(m, cache=False)
    track = np.stack([x, np.full_like(x, 20 * 500.0)], axis=-1)
    z = m.interp(track)  # samples every 500 m along track
    for s in range(2):
        sig = p.along_track_sigma_samples(s, spacing_m=500.0)
        np.testing.assert_allclose(lowpass_sequence(z, sig), p.scales[s].interp(track), atol=1e-9)


def test_multiscale_map_validates_its_fields(strong):
    a = suitability(strong, cache=False)
    with pytest.raises(ValueError, match="sigmas_cells"):
        MultiScaleMap(scales=(strong,), suitability=(a,), sigmas_cells=(2.0,))
    with pytest.raises(ValueError, match="suitability"):
        MultiScaleMap(scales=(strong, strong), suitability=(a,), sigmas_cells=(2.0, 0.0))


def test_lowpassed_scales_are_cached_beside_the_suitability(strong, tmp_path, monkeypatch):
    import gravnav.maps.pyramid as pyr
    from gravnav.maps.pyramid import cached_lowpass_map, lowpass_cache_path

    first = build_pyramid(strong, cache_dir=tmp_path)
    files = sorted(tmp_path.glob("lowpass-*.npy"))
    assert files == sorted(lowpass_cache_path(strong, s, tmp_path) for s in (4.0, 2.0))
    for s, scale in zip((4.0, 2.0), first.scales[:2]):
        np.testing.assert_array_equal(scale.values, lowpass_map(strong.values, s))  # bit for bit

    def boom(*args, **kwargs):
        raise AssertionError("low-passed again despite a cache hit")

    monkeypatch.setattr(pyr, "lowpass_map", boom)
    again = build_pyramid(strong, cache_dir=tmp_path)
    for a, b in zip(first.scales, again.scales):
        np.testing.assert_array_equal(a.values, b.values)
    with pytest.raises(AssertionError, match="again"):  # another sigma, another map: other keys
        cached_lowpass_map(strong, 3.0, cache_dir=tmp_path)
    with pytest.raises(AssertionError, match="again"):
        cached_lowpass_map(strong.with_values(strong.values + 1.0), 4.0, cache_dir=tmp_path)
    with pytest.raises(AssertionError, match="again"):  # cache=False never reads
        build_pyramid(strong, cache=False)


def test_a_corrupt_lowpass_entry_is_computed_again_and_rewritten(strong, tmp_path):
    from gravnav.maps.pyramid import cached_lowpass_map, lowpass_cache_path

    a = cached_lowpass_map(strong, 4.0, cache_dir=tmp_path)
    path = lowpass_cache_path(strong, 4.0, tmp_path)
    path.write_bytes(b"not a numpy file")
    np.testing.assert_array_equal(cached_lowpass_map(strong, 4.0, cache_dir=tmp_path), a)
    np.testing.assert_array_equal(np.load(path), a)
    np.save(path, a[:-1])  # another shape: not this entry
    np.testing.assert_array_equal(cached_lowpass_map(strong, 4.0, cache_dir=tmp_path), a)


def test_a_process_that_finds_the_pyramid_cached_never_imports_ndimage(tmp_path):
    import os
    import subprocess
    import sys

    code = ("import sys; import numpy as np; from gravnav.maps.pyramid import build_pyramid; "
            "from gravnav.maps.synthetic import strong_field; "
            "m = strong_field(np.random.default_rng(4), nx=90, ny=80, spacing_m=500.0); "
            "p = build_pyramid(m); print(p.scales[0].content_hash(), p.suitability[0].content_hash(), "
            "'scipy.ndimage' in sys.modules)")
    env = {**os.environ, "GRAVNAV_CACHE": str(tmp_path)}
    run = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout.split()
           for _ in range(2)]
    assert run[0][:2] == run[1][:2]  # the same pyramid, computed then read
    assert (run[0][2], run[1][2]) == ("True", "False")
