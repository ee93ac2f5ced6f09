"""A stand-in service for ``tests/test_forked_start.py``: says what it sees, ends with the code it is given."""

from __future__ import annotations

import os
import sys


def main(argv: list[str]) -> int:
    print(f"probe={os.environ.get('GRAVNAV_FORK_PROBE')} getenv={os.getenv('GRAVNAV_FORK_PROBE')} argv={sys.argv[1:]}")
    if argv[0] == "raise":
        raise RuntimeError("the probe's own failure")
    return int(argv[0])
