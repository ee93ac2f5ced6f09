"""Data catalogue and verified downloader, without network (file:// URLs, injected openers)."""

import dataclasses
import io
import shutil

import pytest

from gravnav import data_fetch
from gravnav.data_fetch import CATALOGUE, DataFile, DataIntegrityError, fetch, sha256_of
from gravnav.data_path import find_data_file


def _serve(monkeypatch, tmp_path, name="sat_03.txt"):
    """Point the catalogue entry ``name`` at a file:// copy of the real file."""
    src_dir = tmp_path / "origin"
    src_dir.mkdir(exist_ok=True)
    src = src_dir / name
    shutil.copyfile(find_data_file(name), src)
    monkeypatch.setitem(CATALOGUE, name, dataclasses.replace(CATALOGUE[name], url=src.as_uri()))
    return src


class CountingOpener:
    def __init__(self, payload: bytes | None = None):
        self.calls = []
        self.payload = payload

    def __call__(self, url, timeout=None):
        self.calls.append(url)
        if self.payload is None:
            raise AssertionError("no download expected")
        return io.BytesIO(self.payload)


@pytest.mark.parametrize("name", sorted(CATALOGUE))
def test_catalogue_hashes_and_sizes_match_the_local_copies(name):
    entry = CATALOGUE[name]
    local = find_data_file(name)
    assert entry.sha256 == sha256_of(local)
    assert entry.size == local.stat().st_size
    assert entry.name == name and entry.credit and entry.licence


def test_catalogue_origins():
    assert CATALOGUE["AK_gulf_grav.nc"].url.endswith("/cache/AK_gulf_grav.nc")
    assert "fatiando-data/earth-gravity-10arcmin" in CATALOGUE["earth-gravity-10arcmin.nc"].url
    assert CATALOGUE["earth-gravity-10arcmin.nc"].licence == "CC-BY 4.0"
    assert all(e.url is None or e.url.startswith("https://") for e in CATALOGUE.values())


def test_fetch_file_url_downloads_and_verifies(monkeypatch, tmp_path):
    src = _serve(monkeypatch, tmp_path)
    dest = tmp_path / "cache"
    (out,) = fetch("sat_03.txt", dest)
    assert out == dest / "sat_03.txt"
    assert out.read_bytes() == src.read_bytes()
    assert sorted(p.name for p in dest.iterdir()) == ["sat_03.txt"]  # no temp file left


def test_present_verified_file_is_not_downloaded_again(monkeypatch, tmp_path):
    _serve(monkeypatch, tmp_path)
    dest = tmp_path / "cache"
    fetch(["sat_03.txt"], dest)
    opener = CountingOpener(None)
    assert fetch(["sat_03.txt"], dest, opener=opener) == [dest / "sat_03.txt"]
    assert opener.calls == []
    # force downloads anyway
    good = (dest / "sat_03.txt").read_bytes()
    opener = CountingOpener(good)
    fetch("sat_03.txt", dest, opener=opener, force=True)
    assert len(opener.calls) == 1


def test_corrupted_local_copy_is_replaced(monkeypatch, tmp_path):
    src = _serve(monkeypatch, tmp_path)
    dest = tmp_path / "cache"
    dest.mkdir()
    (dest / "sat_03.txt").write_bytes(b"garbage")
    fetch("sat_03.txt", dest)
    assert (dest / "sat_03.txt").read_bytes() == src.read_bytes()


def test_wrong_hash_raises_and_leaves_nothing(monkeypatch, tmp_path):
    real = find_data_file("sat_03.txt").read_bytes()
    tampered = bytearray(real)
    tampered[100] ^= 0x01  # same size, different bytes: only the hash can catch it
    dest = tmp_path / "cache"
    with pytest.raises(DataIntegrityError, match="SHA-256"):
        fetch("sat_03.txt", dest, opener=CountingOpener(bytes(tampered)))
    assert not dest.exists() or list(dest.iterdir()) == []


def test_wrong_size_raises_and_keeps_the_old_good_copy(monkeypatch, tmp_path):
    _serve(monkeypatch, tmp_path)
    dest = tmp_path / "cache"
    fetch("sat_03.txt", dest)
    before = (dest / "sat_03.txt").read_bytes()
    with pytest.raises(DataIntegrityError, match="bytes"):
        fetch("sat_03.txt", dest, opener=CountingOpener(b"short"), force=True)
    assert (dest / "sat_03.txt").read_bytes() == before
    assert sorted(p.name for p in dest.iterdir()) == ["sat_03.txt"]


def test_failing_opener_leaves_no_partial_file(tmp_path):
    def broken(url, timeout=None):
        raise OSError("network down")

    dest = tmp_path / "cache"
    with pytest.raises(OSError, match="network down"):
        fetch("sat_03.txt", dest, opener=broken)
    assert list(dest.iterdir()) == []


def test_unknown_name_is_an_error_listing_known_names(tmp_path):
    with pytest.raises(ValueError, match="unknown data file 'nope.nc'.*AK_gulf_grav.nc"):
        fetch(["sat_03.txt", "nope.nc"], tmp_path, opener=CountingOpener(None))
    assert list(tmp_path.iterdir()) == []  # checked before anything is fetched


def test_file_without_download_address_says_where_to_get_it(tmp_path):
    with pytest.raises(ValueError, match="no direct download address.*ncei"):
        fetch("dme28_pacific.m77t", tmp_path, opener=CountingOpener(None))


def test_default_destination_is_the_user_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    _serve(monkeypatch, tmp_path)
    (out,) = fetch("sat_03.txt")
    assert out == tmp_path / "xdg" / "gravnav" / "data" / "sat_03.txt"


def test_datafile_validation():
    with pytest.raises(ValueError, match="sha256"):
        DataFile(name="x", url=None, sha256="abc", size=None, licence="", credit="")
    with pytest.raises(ValueError, match="bare file name"):
        DataFile(name="a/b", url=None, sha256=None, size=None, licence="", credit="")
    with pytest.raises(ValueError, match="size"):
        DataFile(name="x", url=None, sha256=None, size=-1, licence="", credit="")


def test_unverified_entry_downloads_without_hash(monkeypatch, tmp_path):
    monkeypatch.setitem(
        CATALOGUE, "free.bin", DataFile(name="free.bin", url="https://example.invalid/free.bin", sha256=None,
                                        size=None, licence="", credit="")
    )
    (out,) = fetch("free.bin", tmp_path, opener=CountingOpener(b"abc"))
    assert out.read_bytes() == b"abc"
    assert data_fetch.CATALOGUE["free.bin"].sha256 is None
