"""The on-disk map cache (gravnav.maps.map_cache): bit-identical hits, invalidation, corruption, opt-out."""

import os
import subprocess
import sys

import numpy as np
import pytest

from gravnav.data_path import find_data_file
from gravnav.maps import map_cache
from gravnav.maps import readers as R


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("GRAVNAV_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv(map_cache.ENV_VAR, raising=False)
    return tmp_path / "cache" / "maps"


def _ascii_grid(path, offset=0.0):
    lon = 326.0 + 0.5 * np.arange(6)
    lat = -20.0 + 0.5 * np.arange(4)
    LON, LAT = np.meshgrid(lon, lat)
    z = 1.5 * (LON - 326) - 2.25 * (LAT + 20) + offset
    path.write_text("\n".join(f"{a} {b} {c}" for a, b, c in zip(LON.ravel(), LAT.ravel(), z.ravel())) + "\n")
    return path


def _same(a, b):
    np.testing.assert_array_equal(a.values, b.values)
    assert (a.x0, a.y0, a.dx, a.dy, a.frame, a.name, a.method) == (b.x0, b.y0, b.dx, b.dy, b.frame, b.name, b.method)


def test_a_real_grid_read_twice_is_read_once_and_identical(cache, monkeypatch):
    path = find_data_file("AK_gulf_grav.nc")
    first = R.read_map(path, region=(-141.0, -139.5, 54.8, 55.6), spacing_m=2000.0)
    assert len(list(cache.glob("map-*.npz"))) == 1
    direct = R._read_map_file(path, region=(-141.0, -139.5, 54.8, 55.6), spacing_m=2000.0)
    _same(first, direct)

    def no_reader(*a, **k):
        raise AssertionError("the reader ran on a cache hit")

    monkeypatch.setattr(R, "_read_map_file", no_reader)
    _same(R.read_map(path, region=(-141.0, -139.5, 54.8, 55.6), spacing_m=2000.0), direct)
    with pytest.raises(AssertionError, match="reader ran"):  # other arguments: another entry
        R.read_map(path, region=(-141.0, -139.5, 54.8, 55.5), spacing_m=2000.0)


def test_another_process_loads_the_entry_without_xarray(cache):
    path = find_data_file("AK_gulf_grav.nc")
    m = R.read_map(path, region=(-141.0, -139.5, 54.8, 55.6))
    code = ("import sys; from gravnav.maps import readers as R; "
            f"m = R.read_map({str(path)!r}, region=(-141.0, -139.5, 54.8, 55.6)); "
            "print(m.content_hash(), 'xarray' in sys.modules, 'pyproj' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "GRAVNAV_CACHE": str(cache.parent)}).stdout.split()
    assert out == [m.content_hash(), "False", "False"]


def test_an_edited_file_is_read_again(cache, tmp_path):
    path = _ascii_grid(tmp_path / "g.xyz")
    a = R.read_map(path)
    _ascii_grid(path, offset=10.0)  # within the same clock tick: the content, not the time, tells
    b = R.read_map(path)
    np.testing.assert_allclose(b.values - a.values, 10.0, atol=1e-9)
    assert len(list(cache.glob("map-*.npz"))) == 2


def test_a_corrupt_entry_is_read_again_and_rewritten(cache, tmp_path):
    path = _ascii_grid(tmp_path / "g.xyz")
    a = R.read_map(path)
    (entry,) = cache.glob("map-*.npz")
    entry.write_bytes(b"not an npz")
    _same(R.read_map(path), a)
    _same(map_cache._load(entry), a)


def test_the_cache_can_be_turned_off_and_a_missing_file_still_fails_loudly(cache, tmp_path, monkeypatch):
    monkeypatch.setenv(map_cache.ENV_VAR, "0")
    R.read_map(_ascii_grid(tmp_path / "g.xyz"))
    assert not cache.exists()
    monkeypatch.delenv(map_cache.ENV_VAR)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        R.read_map(tmp_path / "missing.xyz")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        R.read_map(tmp_path)  # a directory


def test_an_unwritable_cache_costs_a_warning_not_the_read(tmp_path, monkeypatch):
    blocker = tmp_path / "cache"
    blocker.write_text("a file where the cache folder should be")
    monkeypatch.setenv("GRAVNAV_CACHE", str(blocker))
    monkeypatch.delenv(map_cache.ENV_VAR, raising=False)
    with pytest.warns(RuntimeWarning, match="map cache not written"):
        m = R.read_map(_ascii_grid(tmp_path / "g.xyz"))
    assert m.values.shape[0] > 1
