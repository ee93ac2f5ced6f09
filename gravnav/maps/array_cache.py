"""Derived arrays of a map kept on disk: one ``.npy`` file per key, written atomically.

Used by the suitability index (:mod:`gravnav.maps.suitability`) and the low-passed
scales of the pyramid (:mod:`gravnav.maps.pyramid`): both are functions of a map's
content and a configuration, costly to compute (and, for the low-pass, to import:
``scipy.ndimage`` costs 0.45 s of CPU in each process that loads it) and cheap to read.
A file is written to a temporary name and renamed into place, so concurrent processes
never see half of one; an unreadable file, or one of another shape or dtype, counts as
absent (it is computed again and rewritten). Only derived arrays are kept there,
outside the repository.
"""

from __future__ import annotations

import os
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np


def cache_root() -> Path:
    """``$GRAVNAV_CACHE`` if set, else ``~/.cache/gravnav``."""
    root = os.environ.get("GRAVNAV_CACHE")
    return Path(root).expanduser() if root else Path.home() / ".cache" / "gravnav"


def load_array(path: Path, shape: tuple[int, ...]) -> np.ndarray | None:
    """The float64 array of shape ``shape`` stored at ``path``, or None (absent, unreadable or another array)."""
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError):
        return None
    if a.shape != tuple(shape) or a.dtype != np.float64:
        return None
    return a


def store_array(path: Path, a: np.ndarray, what: str) -> None:
    """Write ``a`` to ``path`` atomically; a failure is a ``RuntimeWarning`` naming ``what`` cache, never an error."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem[:16]}-", suffix=".npy.tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                np.save(f, a, allow_pickle=False)
            os.chmod(tmp, 0o644)  # mkstemp makes 0600; a cache is meant to be shared
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError as exc:
        warnings.warn(f"could not write the {what} cache {path}: {exc}", RuntimeWarning, stacklevel=3)


def cached_array(path: Path | None, shape: tuple[int, ...], compute: Callable[[], np.ndarray], what: str) -> np.ndarray:
    """The array stored at ``path``, else ``compute()`` stored there (``path`` None: computed, nothing kept)."""
    a = load_array(path, shape) if path is not None else None
    if a is None:
        a = compute()
        if path is not None:
            store_array(path, a, what)
    return a
