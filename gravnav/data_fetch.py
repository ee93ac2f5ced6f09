"""Catalogue of the public data files gravnav uses, and a verified downloader.

Each file is fetched from its public origin into the user cache folder
(:func:`gravnav.data_path.user_cache_dir`), written to a temporary file in the
destination, checked against its SHA-256 (and size) and only then moved into
place, so a failed or corrupted download leaves nothing behind. The hashes are
those of the copies the project's tests run on (``../shared/data``).

Credit the origins when a result uses them:

* GMT's public data cache (``gmtserver-admin``, ``cache/``; Wessel et al., GMT 6):
  the Gulf of Alaska and Tasman Sea free-air grids (Sandwell & Smith marine
  gravity), the South-Atlantic ship/satellite track pair and cruise RC2308;
* Fatiando a Terra's data repository: EIGEN-6C4 (Förste et al. 2014, GFZ/ICGEM)
  gravity at 10 km height, CC-BY 4.0, doi:10.5281/zenodo.5882207;
* NOAA NCEI marine trackline geophysics archive (MGD77/MGD77T): cruise DME28.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import urllib.request
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from gravnav.data_path import user_cache_dir

#: Mirror of GMT's remote-file cache (the files GMT fetches for ``@name``).
GMT_CACHE_URL = "https://oceania.generic-mapping-tools.org/cache"
_GMT_CREDIT = "GMT public data cache (GenericMappingTools/gmtserver-admin, cache/); GMT 6, Wessel et al. 2019"


class DataIntegrityError(ValueError):
    """A downloaded file does not match the catalogue's hash or size."""


@dataclass(frozen=True, kw_only=True)
class DataFile:
    """One catalogued data file.

    Parameters
    ----------
    name : str
        File name on disk.
    url : str or None
        Direct download address; None when the file is a derived extract with no
        direct public copy (see ``info_url``).
    sha256 : str or None
        Expected SHA-256 (hex) of the file; None = not verified.
    size : int or None
        Expected size [bytes]; None = not checked.
    licence : str
        Licence / terms of use.
    credit : str
        Whom to credit.
    info_url : str
        Human-readable page about the data set.
    """

    name: str
    url: str | None
    sha256: str | None
    size: int | None
    licence: str
    credit: str
    info_url: str = ""

    def __post_init__(self):
        if not self.name or os.sep in self.name or "/" in self.name:
            raise ValueError(f"name must be a bare file name, got {self.name!r}")
        if self.sha256 is not None and (len(self.sha256) != 64 or any(c not in "0123456789abcdef" for c in self.sha256)):
            raise ValueError(f"sha256 of {self.name!r} must be 64 lowercase hex digits, got {self.sha256!r}")
        if self.size is not None and self.size < 0:
            raise ValueError(f"size of {self.name!r} must be >= 0 bytes, got {self.size}")


def _entries(*files: DataFile) -> dict[str, DataFile]:
    return {f.name: f for f in files}


#: The public data files, by name.
CATALOGUE: dict[str, DataFile] = _entries(
    DataFile(
        name="AK_gulf_grav.nc",
        url=f"{GMT_CACHE_URL}/AK_gulf_grav.nc",
        sha256="db1177ca1f6f44f56d11e437ce958781f20d8b6e652d6f0c28e40e4bc6b2cc48",
        size=229880,
        licence="GMT data cache: freely redistributable example data (marine gravity: Sandwell & Smith, public)",
        credit=_GMT_CREDIT + "; marine free-air anomaly, Sandwell & Smith",
        info_url="https://docs.generic-mapping-tools.org/latest/datasets/remote-data.html",
    ),
    DataFile(
        name="tasman_grav.nc",
        url=f"{GMT_CACHE_URL}/tasman_grav.nc",
        sha256="e71e63a1640de65de7be0e8065a482e4ed6f1b5ef7bdb18f6d5998337d5e4cfd",
        size=690185,
        licence="GMT data cache: freely redistributable example data (Sandwell & Smith V15.2, public)",
        credit=_GMT_CREDIT + "; Sandwell & Smith marine gravity V15.2 (GMT example 27)",
        info_url="https://docs.generic-mapping-tools.org/latest/gallery/ex27.html",
    ),
    DataFile(
        name="ship_03.txt",
        url=f"{GMT_CACHE_URL}/ship_03.txt",
        sha256="a530078d7c34b83d3f55bebccc0593415c799fed3beda5619ce1675bd5c01d26",
        size=209490,
        licence="GMT data cache: freely redistributable example data",
        credit=_GMT_CREDIT + " (GMT example 3)",
        info_url="https://docs.generic-mapping-tools.org/latest/gallery/ex03.html",
    ),
    DataFile(
        name="sat_03.txt",
        url=f"{GMT_CACHE_URL}/sat_03.txt",
        sha256="06f0677ab85f9e8e9a5bbef981fc2ba7bcfee9bb6faaafc6dcc2dce017fabfa8",
        size=15637,
        licence="GMT data cache: freely redistributable example data",
        credit=_GMT_CREDIT + " (GMT example 3)",
        info_url="https://docs.generic-mapping-tools.org/latest/gallery/ex03.html",
    ),
    DataFile(
        name="c2308.txt",
        url=f"{GMT_CACHE_URL}/c2308.txt",
        sha256="85f8fc05f66f417dae15e7b6dea934d7c613b0682d01c160bbc20475569f869d",
        size=426281,
        licence="GMT data cache: freely redistributable test data (cruise RC2308, LDEO / NCEI)",
        credit=_GMT_CREDIT + " (x2sys test x2sys_06); cruise RC2308, R/V Robert D. Conrad, 1982",
        info_url="https://docs.generic-mapping-tools.org/latest/supplements/x2sys/x2sys_cross.html",
    ),
    DataFile(
        name="earth-gravity-10arcmin.nc",
        url="https://github.com/fatiando-data/earth-gravity-10arcmin/releases/download/v1/earth-gravity-10arcmin.nc",
        sha256="d55134501da0d984f318c0f92e1a15a8472176ec7babde5edfdb58855190273e",
        size=2518901,
        licence="CC-BY 4.0",
        credit="Fatiando a Terra data (fatiando-data/earth-gravity-10arcmin v1, doi:10.5281/zenodo.5882207); "
        "EIGEN-6C4, Förste et al. 2014, GFZ Data Services, doi:10.5880/icgem.2015.1",
        info_url="https://github.com/fatiando-data/earth-gravity-10arcmin",
    ),
    DataFile(
        name="dme28_pacific.m77t",
        url=None,
        sha256="44a23a56ad50fa1825d8517df80968cc2003211e29b3b775bda8c507de572a41",
        size=323050,
        licence="US government public data (NOAA NCEI)",
        credit="NOAA NCEI Marine Trackline Geophysical Data archive (MGD77T), cruise DME28 (1982), 10-min extract",
        info_url="https://www.ncei.noaa.gov/products/marine-trackline-geophysical-data",
    ),
)


def sha256_of(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _lookup(name: str) -> DataFile:
    try:
        return CATALOGUE[name]
    except KeyError:
        raise ValueError(f"unknown data file {name!r}; known: {', '.join(sorted(CATALOGUE))}") from None


def _is_good(path: Path, entry: DataFile) -> bool:
    if not path.is_file():
        return False
    if entry.size is not None and path.stat().st_size != entry.size:
        return False
    return entry.sha256 is None or sha256_of(path) == entry.sha256


def fetch(
    names: str | Iterable[str],
    dest: str | os.PathLike | None = None,
    *,
    opener: Callable = urllib.request.urlopen,
    force: bool = False,
    timeout: float = 60.0,
) -> list[Path]:
    """Download catalogued files into ``dest`` (default the user cache), verified.

    Parameters
    ----------
    names : str or iterable of str
        Catalogue names (see :data:`CATALOGUE`).
    dest : path, optional
        Destination folder, created if needed; default :func:`user_cache_dir`.
    opener : callable
        ``opener(url, timeout=seconds)`` returning a readable, closable response
        (default :func:`urllib.request.urlopen`); inject one to test without network.
    force : bool
        Download even when a verified copy is already present.
    timeout : float
        Network timeout per file [s].

    Returns
    -------
    list of Path
        The verified files, in the order asked.

    Raises
    ------
    ValueError
        An unknown name, or a file without a direct download address.
    DataIntegrityError
        The downloaded bytes do not match the catalogued SHA-256 or size; nothing is
        left in ``dest`` (an older verified copy is kept).
    """
    if isinstance(names, str):
        names = [names]
    entries = [_lookup(n) for n in names]
    dest = Path(dest) if dest is not None else user_cache_dir()
    out: list[Path] = []
    for entry in entries:
        target = dest / entry.name
        if not force and _is_good(target, entry):
            out.append(target)
            continue
        if entry.url is None:
            raise ValueError(
                f"{entry.name!r} has no direct download address; obtain it from {entry.info_url} "
                f"and place it in {dest}"
            )
        dest.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{entry.name}.", suffix=".part", dir=dest)
        tmp = Path(tmp_name)
        try:
            h = hashlib.sha256()
            size = 0
            with os.fdopen(fd, "wb") as f, opener(entry.url, timeout=timeout) as resp:
                while block := resp.read(1 << 20):
                    f.write(block)
                    h.update(block)
                    size += len(block)
            digest = h.hexdigest()
            if entry.size is not None and size != entry.size:
                raise DataIntegrityError(
                    f"{entry.name}: downloaded {size} bytes from {entry.url}, expected {entry.size}"
                )
            if entry.sha256 is not None and digest != entry.sha256:
                raise DataIntegrityError(
                    f"{entry.name}: SHA-256 {digest} of the download from {entry.url} "
                    f"does not match the catalogue's {entry.sha256}"
                )
            os.replace(tmp, target)
        finally:
            if tmp.exists():
                tmp.unlink()
        out.append(target)
    return out
