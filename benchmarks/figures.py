"""Where the benchmarks put their figures: JSON files under ``runs/perf`` (``make bench-perf``)."""

from __future__ import annotations

import json
from pathlib import Path


def write_figures(path: str | Path | None, out: dict) -> None:
    """The figures as JSON into ``path`` (its folder made), when a path is given."""
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(out, indent=2) + "\n")
