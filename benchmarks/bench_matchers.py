"""Per-step time of the matchers: ``gravnav benchmark matchers`` from the checkout (part of ``make bench-perf``).

Run: ``python -m benchmarks.bench_matchers [--json OUT] [--ns ...]``. Figures are medians over
repeated steps on this machine; compare them as ratios (see :mod:`gravnav.experiment.speed`).
"""

from __future__ import annotations

import argparse
import json

from benchmarks.figures import write_figures
from gravnav.experiment.speed import matcher_benchmark


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", help="write the figures to this JSON file")
    ap.add_argument("--ns", default="200,1000,10000,100000", help="particle counts")
    args = ap.parse_args(argv)
    out = matcher_benchmark(ns=tuple(int(n) for n in args.ns.split(",")))
    print(json.dumps(out, indent=2))
    write_figures(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
