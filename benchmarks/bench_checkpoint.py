"""What a matcher checkpoint costs (gravnav.checkpoint): size, write and load time per matcher.

Each matcher runs the first half of a ``paper-sim`` mission; then its state (the
matcher and the streaming sampler, as the matcher service writes it) is written
``--repeats`` times to a temporary folder and read back (pickling plus the write
into the page cache, no fsync, as the service does). The matcher service pickles at
most one checkpoint every ``--checkpoint-every`` seconds (2 s by default) on its main
thread and leaves the disk write to a thread of its own.

Run: ``python -m benchmarks.bench_checkpoint [--json OUT] [--repeats N]``. Medians;
compare figures as ratios, the machine is shared.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from benchmarks.figures import write_figures

MATCHERS = ["ins", "tercom", "iccp", "sitan", "pf", "pc-mapf-gm", "mpf"]


def measure(repeats: int = 20, hours: float = 2.0) -> dict:
    from gravnav.checkpoint import load_checkpoint, save_checkpoint
    from gravnav.experiment.plan import load_experiment
    from gravnav.matchers.registry import make_matcher
    from gravnav.scenario.world import build_world, matcher_rng, matching_sampler_for

    exp = load_experiment("paper-sim", matchers=MATCHERS, overrides={"trajectory": {"duration_h": hours}})
    world = build_world(exp.runs[0].scenario, 0)
    epochs = list(world.raw_epochs())
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for case in exp.runs[0].cases:
            matcher = make_matcher(case.name, world.maps, matcher_rng(0, case.label), case.options,
                                   belief=world.config.navigator_belief())
            sampler = matching_sampler_for(world.config, world.maps)
            for e in epochs[: len(epochs) // 2]:
                s = sampler.push(e)
                if s is not None:
                    matcher.reset(s) if s.k == 0 else matcher.step(s)
            path = Path(tmp) / f"{case.label}.ckpt"
            state = {"run_id": "bench", "label": case.label, "state": {"matcher": matcher, "sampler": sampler}}
            write, read = [], []
            size = 0
            for _ in range(repeats):
                t0 = time.perf_counter()
                size = save_checkpoint(path, state, world.maps)
                write.append((time.perf_counter() - t0) * 1e3)
                t0 = time.perf_counter()
                load_checkpoint(path, world.maps, run_id="bench")
                read.append((time.perf_counter() - t0) * 1e3)
            rows[case.label] = {"bytes": size, "write_ms_median": statistics.median(write),
                                "load_ms_median": statistics.median(read)}
    return {"preset": "paper-sim", "hours_before_checkpoint": hours / 2, "repeats": repeats, "matchers": rows}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", help="write the figures here")
    p.add_argument("--repeats", type=int, default=20)
    args = p.parse_args(argv)
    out = measure(args.repeats)
    print(f"{'matcher':12s} {'size MB':>9s} {'write ms':>9s} {'load ms':>9s}   (medians of {args.repeats})")
    for label, r in out["matchers"].items():
        print(f"{label:12s} {r['bytes'] / 1e6:9.3f} {r['write_ms_median']:9.2f} {r['load_ms_median']:9.2f}")
    write_figures(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
