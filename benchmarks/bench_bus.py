"""The distributed bench as a benchmark (issue: 8-h paper-sim, 6 matchers, < 60 s wall, zero gaps).

Two runs through the whole bus (router, map, simulator, six matcher processes,
recorder, evaluator on this host):

* ``full_speed``: the default ``make bench`` run, as fast as back-pressure allows;
  wall time, the real-time factor (8 h of mission / wall), message counts and gaps.
  The end-to-end latency here is mostly waiting in transport buffers, since the
  simulator is throttled by the slowest subscriber.
* ``paced``: the same matchers paced at ``--realtime`` x real time on a shorter
  mission, where the latency from a gravity sample to its fix is the one a
  vehicle would see.

Run: ``python -m benchmarks.bench_bus [--json OUT] [--runs N]``. Medians over the
runs; compare figures as ratios, the machine is shared.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

from benchmarks.figures import write_figures

MATCHERS = ["ins", "tercom", "iccp", "sitan", "pf", "pc-mapf-gm"]


def _run(preset: str, sets: list[str], realtime: float, out: Path) -> dict:
    from services.bench_plan import simulated_plan
    from services.launcher import Bench

    plan = simulated_plan(preset, out=out, seed=0, matchers=MATCHERS, overrides=sets, realtime=realtime, timeout_s=1200)
    r = Bench(plan).run()
    bus, bench = r["bus"], r["bench"]
    mission_s = r["scenarios"][next(iter(r["scenarios"]))]["config"]["trajectory"]["duration_h"] * 3600.0
    lat = {m: {k: v for k, v in row.items() if k.startswith(("latency", "processing"))} for m, row in bus["matchers"].items()}
    return {
        "wall_s": bench["wall_s"],
        "ready_s": bench["ready_s"],
        "stream_s": bench["stream_s"],
        "realtime_factor": mission_s / bench["wall_s"],
        "epochs": bus["end_of_stream"].get("epochs"),
        "messages_recorded": (bench.get("recorder") or {}).get("written"),
        "gaps": sum(s["gaps"] for s in bus["streams"]) + sum(m["message_gaps"] for m in bus["matchers"].values()),
        "fixes": {m: row["fixes_received"] for m, row in bus["matchers"].items()},
        "latency_ms": lat,
        "latency_ms_median_all": statistics.median(v["latency_ms_median"] for v in lat.values()),
        "latency_ms_p99_max": max(v["latency_ms_p99"] for v in lat.values()),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", help="write the figures to this JSON file")
    ap.add_argument("--runs", type=int, default=3, help="full-speed runs (median reported)")
    ap.add_argument("--realtime", type=float, default=120.0, help="pace of the latency run (x real time)")
    ap.add_argument("--paced-hours", type=float, default=1.0, help="mission length of the latency run [h]")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        full = [_run("paper-sim", [], 0.0, Path(tmp) / f"full{i}") for i in range(args.runs)]
        paced = _run("paper-sim", [f"trajectory.duration_h={args.paced_hours}"], args.realtime, Path(tmp) / "paced")
    out = {
        "full_speed": {
            "runs": full,
            "wall_s_median": statistics.median(r["wall_s"] for r in full),
            "realtime_factor_median": statistics.median(r["realtime_factor"] for r in full),
            "gaps_total": sum(r["gaps"] for r in full),
        },
        "paced": {"realtime": args.realtime, **paced},
    }
    print(json.dumps(out, indent=2))
    write_figures(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
