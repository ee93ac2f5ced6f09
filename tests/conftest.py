"""Suite-wide settings: caches go to a temporary folder, never the user's home."""

import os
import tempfile

# set before any gravnav import computes a cache path
os.environ.setdefault("GRAVNAV_CACHE", tempfile.mkdtemp(prefix="gravnav-test-cache-"))
os.environ.setdefault("MPLBACKEND", "Agg")
