"""Where gravnav looks for its real data files (maps, cruises).

Search order, first hit wins:

1. every directory in the environment variable ``GRAVNAV_DATA``
   (``os.pathsep``-separated, empty entries ignored);
2. ``../shared/data`` next to the repository root (the checkout holding the
   ``gravnav`` package), then ``../shared/data`` relative to the current directory;
3. the user cache folder, ``$XDG_CACHE_HOME/gravnav/data`` or
   ``~/.cache/gravnav/data``, which is where ``gravnav data fetch NAME`` puts
   downloaded files (see :mod:`gravnav.data_fetch`).
"""

from __future__ import annotations

import os
from pathlib import Path

#: Environment variable holding extra data directories.
ENV_VAR = "GRAVNAV_DATA"


def user_cache_dir() -> Path:
    """The per-user download folder for data files (may not exist yet)."""
    base = os.environ.get("XDG_CACHE_HOME", "").strip()
    root = Path(base).expanduser() if base else Path.home() / ".cache"
    return root / "gravnav" / "data"


def data_dirs() -> list[Path]:
    """The data directories in search order, duplicates removed (existing or not)."""
    dirs: list[Path] = []
    for entry in os.environ.get(ENV_VAR, "").split(os.pathsep):
        if entry.strip():
            dirs.append(Path(entry.strip()).expanduser())
    repo_root = Path(__file__).resolve().parents[1]
    dirs.append(repo_root.parent / "shared" / "data")
    dirs.append(Path.cwd().parent / "shared" / "data")
    dirs.append(user_cache_dir())
    unique: list[Path] = []
    seen: set[str] = set()
    for d in dirs:
        key = os.path.normcase(os.path.abspath(d))
        if key not in seen:
            seen.add(key)
            unique.append(d)
    return unique


def find_data_file(name: str | os.PathLike) -> Path:
    """The first existing data file called ``name`` in :func:`data_dirs`.

    A ``name`` with a directory part (``"maps/x.nc"``, an absolute path) is taken
    as a path and only checked for existence.

    Raises
    ------
    FileNotFoundError
        Naming every place searched and the command that downloads the file.
    """
    path = Path(name)
    if path.is_absolute() or len(path.parts) > 1:
        if path.is_file():
            return path
        raise FileNotFoundError(f"data file {str(path)!r} does not exist")
    searched = []
    for d in data_dirs():
        candidate = d / path
        if candidate.is_file():
            return candidate
        searched.append(str(candidate))
    raise FileNotFoundError(
        f"data file {str(path)!r} not found; searched:\n  "
        + "\n  ".join(searched)
        + f"\nRun `gravnav data fetch {path}` to download it, or set {ENV_VAR} to the folder holding it."
    )
