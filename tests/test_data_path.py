"""Data search path: order, environment variable, cwd-relative and cache folders, errors."""

import os
from pathlib import Path

import pytest

import gravnav
from gravnav.data_path import data_dirs, find_data_file, user_cache_dir

REPO_SHARED = Path(gravnav.__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture
def clean_env(monkeypatch, tmp_path):
    monkeypatch.delenv("GRAVNAV_DATA", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    return monkeypatch


def test_env_dirs_come_first_in_order_then_repo_then_cwd_then_cache(clean_env, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    clean_env.setenv("GRAVNAV_DATA", os.pathsep.join([str(a), "", str(b)]))
    work = tmp_path / "w1" / "w2"
    work.mkdir(parents=True)
    clean_env.chdir(work)
    dirs = data_dirs()
    assert dirs[:2] == [a, b]
    assert dirs[2] == REPO_SHARED
    assert dirs[3] == tmp_path / "w1" / "shared" / "data"
    assert dirs[-1] == tmp_path / "xdg" / "gravnav" / "data"
    assert len(dirs) == 5


def test_duplicates_are_removed(clean_env):
    clean_env.setenv("GRAVNAV_DATA", str(REPO_SHARED))
    dirs = data_dirs()
    assert dirs.count(REPO_SHARED) == 1 and dirs[0] == REPO_SHARED


def test_first_existing_file_wins(clean_env, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (b / "only_b.txt").write_text("b")
    (a / "both.txt").write_text("a")
    (b / "both.txt").write_text("b")
    clean_env.setenv("GRAVNAV_DATA", os.pathsep.join([str(a), str(b)]))
    assert find_data_file("only_b.txt") == b / "only_b.txt"
    assert find_data_file("both.txt") == a / "both.txt"


def test_cwd_relative_shared_data_is_searched(clean_env, tmp_path):
    shared = tmp_path / "proj" / "shared" / "data"
    shared.mkdir(parents=True)
    (shared / "gravnav_cwd_probe.txt").write_text("x")
    (tmp_path / "proj" / "main").mkdir()
    clean_env.chdir(tmp_path / "proj" / "main")
    assert find_data_file("gravnav_cwd_probe.txt") == Path.cwd().parent / "shared" / "data" / "gravnav_cwd_probe.txt"


def test_cache_dir_from_xdg_and_home(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "c"))
    assert user_cache_dir() == tmp_path / "c" / "gravnav" / "data"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert user_cache_dir() == tmp_path / "home" / ".cache" / "gravnav" / "data"


def test_cache_is_searched_last(clean_env, tmp_path):
    cache = user_cache_dir()
    cache.mkdir(parents=True)
    (cache / "cached_only.bin").write_bytes(b"1")
    assert find_data_file("cached_only.bin") == cache / "cached_only.bin"


def test_missing_uncatalogued_file_message_lists_places(clean_env, tmp_path):
    clean_env.setenv("GRAVNAV_DATA", str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError) as e:
        find_data_file("no_such_grid.nc")
    msg = str(e.value)
    for d in data_dirs():
        assert str(d / "no_such_grid.nc") in msg
    assert "not in the download catalogue" in msg and "GRAVNAV_DATA" in msg


def test_paths_with_directories_are_checked_directly(clean_env, tmp_path):
    f = tmp_path / "sub" / "g.nc"
    f.parent.mkdir()
    f.write_bytes(b"")
    assert find_data_file(f) == f
    with pytest.raises(FileNotFoundError, match="missing.nc"):
        find_data_file(tmp_path / "sub" / "missing.nc")


@pytest.mark.parametrize(
    "name",
    ["AK_gulf_grav.nc", "tasman_grav.nc", "earth-gravity-10arcmin.nc", "ship_03.txt", "sat_03.txt",
     "c2308.txt", "dme28_pacific.m77t"],
)
def test_real_data_files_are_found(name):
    p = find_data_file(name)
    assert p.is_file() and p.stat().st_size > 1000



def test_finding_a_file_does_not_import_pooch():
    """pooch (0.11 s of CPU) is for downloads only: every service locates its grid without it."""
    import subprocess
    import sys

    code = ("import sys; from gravnav.data_path import find_data_file; find_data_file('AK_gulf_grav.nc'); "
            "print('pooch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
