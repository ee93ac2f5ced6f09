"""Catalogue of the public data files gravnav uses, and their verified download (pooch).

Each file is fetched from its public origin into the user cache folder
(:func:`user_cache_dir`) by :mod:`pooch`, which downloads to a temporary file
beside the destination, checks the SHA-256 and only then moves it into place: a
failed or corrupted download leaves nothing behind, and a cached copy whose hash
no longer matches is downloaded again. The hashes are those of the copies the
project's tests run on (``../shared/data``).

Offline sites set ``GRAVNAV_DATA_URL`` to one mirror base URL; every file is then
fetched from ``<base>/<file name>`` instead of its origin (the hash is checked all
the same).

Credit the origins when a result uses them:

* GMT's public data cache (``gmtserver-admin``, ``cache/``; Wessel et al., GMT 6):
  the Gulf of Alaska and Tasman Sea free-air grids (Sandwell & Smith marine
  gravity), the South-Atlantic ship/satellite track pair and cruise RC2308;
* Fatiando a Terra's data repository: EIGEN-6C4 (Förste et al. 2014, GFZ/ICGEM)
  gravity at 10 km height, CC-BY 4.0, doi:10.5281/zenodo.5882207;
* NOAA NCEI marine trackline geophysics archive (MGD77/MGD77T): cruise DME28.
"""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import platformdirs

#: Environment variable holding one mirror base URL that replaces every origin.
MIRROR_ENV_VAR = "GRAVNAV_DATA_URL"

#: Mirror of GMT's remote-file cache (the files GMT fetches for ``@name``).
GMT_CACHE_URL = "https://oceania.generic-mapping-tools.org/cache"
#: NCEI's marine trackline archive, by platform and survey (MGD77/MGD77T files).
NCEI_TRACKLINE_URL = "https://www.ngdc.noaa.gov/mgg/trk/trackline"
_GMT_CREDIT = "GMT public data cache (GenericMappingTools/gmtserver-admin, cache/); GMT 6, Wessel et al. 2019"


@dataclass(frozen=True, kw_only=True)
class DataFile:
    """One catalogued data file.

    Parameters
    ----------
    name : str
        File name on disk (and on a mirror).
    url : str
        Its public origin (direct download address).
    sha256 : str
        Expected SHA-256 (64 lowercase hex digits).
    size : int
        Expected size [bytes] (shown by ``gravnav data list``, sizes the progress bar).
    licence : str
        Licence / terms of use.
    credit : str
        Whom to credit.
    info_url : str
        Human-readable page about the data set.
    """

    name: str
    url: str
    sha256: str
    size: int
    licence: str
    credit: str
    info_url: str = ""

    def __post_init__(self):
        if not self.name or os.sep in self.name or "/" in self.name:
            raise ValueError(f"name must be a bare file name, got {self.name!r}")
        if not self.url or "://" not in self.url:
            raise ValueError(f"url of {self.name!r} must be an absolute URL, got {self.url!r}")
        if len(self.sha256) != 64 or any(c not in "0123456789abcdef" for c in self.sha256):
            raise ValueError(f"sha256 of {self.name!r} must be 64 lowercase hex digits, got {self.sha256!r}")
        if self.size < 0:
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
        # NCEI serves each survey's MGD77T file under <platform>/<survey>/mgd77/; the
        # bytes are verified by the hash, whatever the address (a mirror works alike).
        name="dme28_pacific.m77t",
        url=f"{NCEI_TRACKLINE_URL}/dmitriy_mendeleev/dme28/mgd77/dme28.m77t",
        sha256="44a23a56ad50fa1825d8517df80968cc2003211e29b3b775bda8c507de572a41",
        size=323050,
        licence="US government public data (NOAA NCEI)",
        credit="NOAA NCEI Marine Trackline Geophysical Data archive (MGD77T), cruise DME28 (1982)",
        info_url="https://www.ncei.noaa.gov/products/marine-trackline-geophysical-data",
    ),
)


def user_cache_dir() -> Path:
    """The per-user download folder for data files (may not exist yet).

    ``platformdirs.user_cache_dir("gravnav") / "data"`` (what ``pooch.os_cache`` returns;
    pooch itself is imported only to download): ``$XDG_CACHE_HOME/gravnav/data`` or
    ``~/.cache/gravnav/data`` on Linux, ``~/Library/Caches/gravnav/data`` on macOS,
    the local app-data cache on Windows.
    """
    return Path(platformdirs.user_cache_dir("gravnav")) / "data"


def lookup(name: str) -> DataFile:
    """The catalogue entry called ``name``.

    Raises
    ------
    ValueError
        An unknown name, listing the known ones.
    """
    try:
        return CATALOGUE[name]
    except KeyError:
        raise ValueError(f"unknown data file {name!r}; known: {', '.join(sorted(CATALOGUE))}") from None


def mirror_url() -> str | None:
    """The mirror base URL from ``$GRAVNAV_DATA_URL`` (no trailing slash), or None when unset."""
    mirror = os.environ.get(MIRROR_ENV_VAR, "").strip().rstrip("/")
    return mirror or None


def source_url(entry: DataFile) -> str:
    """Where ``entry`` is downloaded from: ``$GRAVNAV_DATA_URL/<name>`` if set, else its origin."""
    mirror = mirror_url()
    return f"{mirror}/{entry.name}" if mirror else entry.url


def _progress_bar(entry: DataFile, enabled: bool | None):
    """A tqdm bar sized from the catalogue; silent when not on a terminal (``enabled=None``)."""
    from tqdm import tqdm

    show = sys.stderr.isatty() if enabled is None else bool(enabled)
    return tqdm(total=max(entry.size, 1), desc=entry.name, unit="B", unit_scale=True, disable=not show,
                leave=True, file=sys.stderr)


def fetch(
    names: str | Iterable[str],
    dest: str | os.PathLike | None = None,
    *,
    force: bool = False,
    progressbar: bool | None = None,
    timeout: float = 60.0,
) -> list[Path]:
    """Download catalogued files into ``dest`` (default the user cache), verified.

    Parameters
    ----------
    names : str or iterable of str
        Catalogue names (see :data:`CATALOGUE`); all are checked before anything is fetched.
    dest : path, optional
        Destination folder, created if needed; default :func:`user_cache_dir`.
    force : bool
        Download even when a verified copy is already present.
    progressbar : bool or None
        Show a download bar on stderr; None (default) = only on a terminal.
    timeout : float
        Network timeout per request [s].

    Returns
    -------
    list of Path
        The verified files, in the order asked.

    Raises
    ------
    ValueError
        An unknown name, or downloaded bytes that do not match the catalogued SHA-256
        (nothing is left in ``dest``).
    requests.exceptions.RequestException
        The origin (or mirror) cannot be reached or answers with an error.
    """
    if isinstance(names, str):
        names = [names]
    entries = [lookup(n) for n in names]
    dest = Path(dest) if dest is not None else user_cache_dir()
    out: list[Path] = []
    for entry in entries:
        if not force:
            out.append(_retrieve(entry, dest, progressbar, timeout))
            continue
        dest.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix=".refresh-", dir=dest) as fresh:  # the old copy stays until verified
            os.replace(_retrieve(entry, Path(fresh), progressbar, timeout), dest / entry.name)
        out.append(dest / entry.name)
    return out


def _retrieve(entry: DataFile, dest: Path, progressbar: bool | None, timeout: float) -> Path:
    """pooch's verified download of one entry into ``dest`` (nothing is fetched when a verified copy is there)."""
    import pooch  # 0.11 s of CPU that every process locating a file would otherwise pay

    bar = _progress_bar(entry, progressbar)
    try:
        return Path(pooch.retrieve(
            source_url(entry), known_hash=f"sha256:{entry.sha256}", fname=entry.name, path=dest,
            downloader=pooch.HTTPDownloader(progressbar=bar, timeout=timeout),
        ))
    finally:
        bar.close()
