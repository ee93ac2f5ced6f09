"""Bench wall vs offline wall, back to back, and the paced latency per matcher (issue 14, item 6).

* ``ratio``: ``gravnav experiment`` (one process, ``--workers 1``) and ``gravnav bench``
  of the same preset, seed and matchers (default: the bench's seven, the 8-h
  paper-sim), each a fresh command line, timed from start to exit, one after the
  other, ``--pairs`` times (the order alternates); the ratio of each pair and
  their median. The target is bench <= 1.5 x offline. The machine is shared:
  the load average at each run is recorded, compare ratios measured back to back.
* ``latency``: ``gravnav bench --realtime X`` (default 120x); per matcher the
  p99 / median of the end-to-end latency from the publication of the gravity
  reading that completed a sample (read back from the session recording: the
  ``gravity`` message at the sample's ``end_t_ns``) to the publication of its
  fix, the step's own ``compute_ms`` and the bus's share (latency - compute).
  The target is p99 < 5 ms.

Run: ``python -m benchmarks.bench_speed [--pairs N] [--json OUT] [--skip-latency]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.figures import write_figures
from services.bench_plan import DEFAULT_BENCH_MATCHERS


def _timed(cmd: list[str]) -> tuple[float, float]:
    """``(wall [s], load average at the start)`` of a command line run to its end (it must exit 0)."""
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0, load


def offline_cmd(preset: str, seed: int, matchers: list[str], sets: list[str], out: Path) -> list[str]:
    """``gravnav experiment`` of one seed in this process's Python, in one worker."""
    overrides = [a for s in sets for a in ("--set", s)]
    return [sys.executable, "-m", "services.cli", "experiment", "--preset", preset, "--seeds", "1", "--seed0",
            str(seed), "--matchers", ",".join(matchers), "--workers", "1", *overrides, "--out", str(out)]


def bench_cmd(preset: str, seed: int, matchers: list[str], sets: list[str], out: Path, realtime: float = 0.0):
    """``gravnav bench`` of the same run."""
    overrides = [a for s in sets for a in ("--set", s)]
    return [sys.executable, "-m", "services.cli", "bench", "--preset", preset, "--seed", str(seed), "--matchers",
            ",".join(matchers), *overrides, "--realtime", str(realtime), "--out", str(out)]


def ratio_pairs(preset: str, seed: int, matchers: list[str], sets: list[str], pairs: int, tmp: Path) -> dict:
    """Offline and bench walls back to back, ``pairs`` times, alternating which goes first."""
    rows = []
    for i in range(pairs):
        runs = {}
        order = ("offline", "bench") if i % 2 == 0 else ("bench", "offline")
        for kind in order:
            make = offline_cmd if kind == "offline" else bench_cmd
            runs[kind] = _timed(make(preset, seed, matchers, sets, tmp / f"{kind}{i}"))
        bench = json.loads((tmp / f"bench{i}" / "results.json").read_text())["bench"]
        rows.append({"offline_s": round(runs["offline"][0], 2), "bench_s": round(runs["bench"][0], 2),
                     "ratio": round(runs["bench"][0] / runs["offline"][0], 3),
                     "load_offline": round(runs["offline"][1], 2), "load_bench": round(runs["bench"][1], 2),
                     "bench_ready_s": bench.get("ready_s"), "bench_stream_s": bench.get("stream_s")})
        print(f"pair {i}: offline {rows[-1]['offline_s']:.1f} s (load {rows[-1]['load_offline']:.1f}), bench "
              f"{rows[-1]['bench_s']:.1f} s (load {rows[-1]['load_bench']:.1f}; ready {bench.get('ready_s')} s, "
              f"streaming {bench.get('stream_s')} s): ratio {rows[-1]['ratio']:.2f}", flush=True)
    return {"pairs": rows, "ratio_median": statistics.median(r["ratio"] for r in rows),
            "offline_s_median": statistics.median(r["offline_s"] for r in rows),
            "bench_s_median": statistics.median(r["bench_s"] for r in rows)}


def gravity_to_fix_ms(session: Path) -> dict[str, list[tuple[float, float]]]:
    """Per matcher label, ``(latency [ms], compute [ms])`` of every fix: gravity completing its sample -> fix."""
    from gravnav.conventions import ns_to_s
    from messages.codec import decode
    from services.files.mcap_reader import iter_session

    gravity_stamp, sample_end, fixes = {}, {}, []
    for rec in iter_session(session, kinds=["gravity", "sample", "fix"]):
        msg = decode(rec.payload)
        if rec.kind == "gravity":
            gravity_stamp[msg.t_ns] = msg.stamp_ns
        elif rec.kind == "sample":
            sample_end[msg.k] = msg.end_t_ns
        else:
            fixes.append(msg)
    out: dict[str, list[tuple[float, float]]] = {}
    for f in fixes:
        g = gravity_stamp.get(sample_end.get(f.k, -1))
        if g is not None:
            out.setdefault(f.matcher, []).append((ns_to_s(f.stamp_ns - g) * 1e3, f.compute_ms))
    return out


def paced_latency(preset: str, seed: int, matchers: list[str], sets: list[str], realtime: float, tmp: Path) -> dict:
    """Per matcher: p99 / median latency gravity -> fix, compute and bus share, of one paced bench."""
    import numpy as np

    wall, load = _timed(bench_cmd(preset, seed, matchers, sets, tmp / "paced", realtime))
    rows = {}
    for label, pairs in sorted(gravity_to_fix_ms(tmp / "paced" / "session.mcap").items()):
        lat, comp = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
        rows[label] = {"fixes": len(pairs), "latency_ms_p99": round(float(np.percentile(lat, 99)), 3),
                       "latency_ms_median": round(float(np.median(lat)), 3),
                       "compute_ms_p99": round(float(np.percentile(comp, 99)), 3),
                       "bus_ms_p99": round(float(np.percentile(lat - comp, 99)), 3)}
        r = rows[label]
        print(f"{label:12s} gravity->fix p99 {r['latency_ms_p99']:8.2f} ms (median {r['latency_ms_median']:.2f}); "
              f"compute p99 {r['compute_ms_p99']:.2f} ms; bus share p99 {r['bus_ms_p99']:.2f} ms", flush=True)
    return {"realtime": realtime, "wall_s": round(wall, 2), "load": round(load, 2), "matchers": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="paper-sim")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--matchers", default=",".join(DEFAULT_BENCH_MATCHERS))
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="scenario override (repeatable)")
    ap.add_argument("--pairs", type=int, default=3, help="offline/bench pairs (median reported; 0: latency only)")
    ap.add_argument("--realtime", type=float, default=120.0, help="pace of the latency run (x real time)")
    ap.add_argument("--paced-set", action="append", default=[], metavar="FIELD=VALUE",
                    help="extra override of the latency run only, e.g. trajectory.duration_h=2")
    ap.add_argument("--skip-latency", action="store_true")
    ap.add_argument("--json", help="write the figures to this JSON file")
    args = ap.parse_args(argv)
    matchers = [m for m in args.matchers.split(",") if m]
    with tempfile.TemporaryDirectory() as tmp:
        out = {"preset": args.preset, "seed": args.seed, "matchers": matchers, "sets": args.set,
               "cores": os.cpu_count()}
        if args.pairs > 0:  # --pairs 0: the latency run only
            out["ratio"] = ratio_pairs(args.preset, args.seed, matchers, args.set, args.pairs, Path(tmp))
            print(f"bench / offline: median ratio {out['ratio']['ratio_median']:.2f} (offline median "
                  f"{out['ratio']['offline_s_median']:.1f} s, bench median {out['ratio']['bench_s_median']:.1f} s)",
                  flush=True)
        if not args.skip_latency:
            out["latency"] = paced_latency(args.preset, args.seed, matchers, args.set + args.paced_set, args.realtime,
                                           Path(tmp))
    write_figures(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
