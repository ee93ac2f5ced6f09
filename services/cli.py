"""The ``gravnav`` command line (the top floor: it may import everything; nothing imports it).

Examples
--------
    gravnav scenario list
    gravnav scenario show paper-sim --set trajectory.duration_h=2
    gravnav scenario plot paper-sim --out paper-sim.png
    gravnav experiment --preset paper-sim --seeds 10 --out runs/paper-sim
    gravnav bench
    gravnav data where
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

EXAMPLES = {
    "scenario": "gravnav scenario show paper-sim --set trajectory.duration_h=2",
    "experiment": "gravnav experiment --preset paper-sim --seeds 10 --out runs/paper-sim",
    "bench": "gravnav bench --preset paper-sim --seed 0 --out runs/bench",
    "data": "gravnav data fetch AK_gulf_grav.nc",
    "benchmark": "gravnav benchmark matchers --json runs/bench-matchers.json",
    "matchers": "gravnav matchers",
}


def _overrides(items):
    from gravnav.configio import merge
    from gravnav.scenario.config import parse_override

    out: dict = {}
    for item in items or []:
        out = merge(out, parse_override(item))
    return out


def _progress(total: int, desc: str):
    """A tqdm bar on a TTY, silent otherwise."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not sys.stderr.isatty(), leave=False)


# ---------------------------------------------------------------- scenario
def cmd_scenario(args) -> int:
    from gravnav.configio import to_dict
    from gravnav.scenario.config import load_scenario, preset_names

    if args.action == "list":
        for name in preset_names():
            cfg = load_scenario(name)
            print(f"{name:12s} {cfg.description}")
        return 0
    if not args.name:
        raise SystemExit("gravnav scenario: give a preset name or TOML file (see `gravnav scenario list`)")
    cfg = load_scenario(args.name, _overrides(args.set))
    if args.action == "show":
        from gravnav.scenario.summary import describe_world

        print(json.dumps(to_dict(cfg), indent=2))
        if not args.config_only:
            print(describe_world(cfg, args.seed))
        return 0
    if args.action == "plot":
        from gravnav.plots import plot_scenario
        from gravnav.scenario.world import build_world

        out = Path(args.out or f"{cfg.name}.png")
        plot_scenario(build_world(cfg, args.seed), out)
        print(f"wrote {out}")
        return 0
    raise SystemExit(f"gravnav scenario: unknown action {args.action!r}")


# ---------------------------------------------------------------- experiment
def run_experiment(preset: str, *, seeds: int | None, seed0: int | None, out: Path, matchers=None, overrides=None,
                   workers=None, quiet=False) -> dict:
    from gravnav.experiment.plan import load_experiment
    from gravnav.experiment.report import write_report
    from gravnav.experiment.results import build_results, write_results
    from gravnav.experiment.runner import run_tasks

    exp = load_experiment(preset, matchers=matchers, overrides=overrides)
    first = exp.runs[0].scenario.experiment
    n = seeds if seeds is not None else first.seeds
    s0 = seed0 if seed0 is not None else first.seed0
    seed_list = list(range(s0, s0 + n))
    tasks = [(run.scenario, s, run.cases) for run in exp.runs for s in seed_list]
    t0 = time.perf_counter()
    bar = _progress(len(tasks), f"{exp.name}")
    results_raw = run_tasks(tasks, workers=workers, progress=lambda r: bar.update(1))
    bar.close()
    results = build_results(exp, results_raw, seeds=seed_list)
    results["wall_s"] = round(time.perf_counter() - t0, 2)
    write_results(out, results, results_raw)
    write_report(out, results)
    try:
        from gravnav.plots import plot_run

        plot_run(out, results)
    except ImportError:
        pass
    if not quiet:
        print_table(results)
        print(f"\nwrote {out / 'results.json'} and {out / 'report.md'} ({results['wall_s']:.1f} s)")
    return results


def print_table(results: dict) -> None:
    for name, sc in results["scenarios"].items():
        bound = sc.get("pcrlb_rmse_m")
        print(f"\n{name}: {len(results['seeds'])} seed(s)"
              + (f", full-state PCRLB {bound:.0f} m" if bound else "")
              + (f", gradient along track {sc['gradient_rms_mgal_per_km']:.2f} mGal/km" if sc.get("gradient_rms_mgal_per_km") else ""))
        width = max(24, *(len(label) + 1 for label in sc["matchers"]))
        print(f"{'matcher':{width}s} {'RMSE m':>8s} {'final m':>8s} {'p95 m':>8s} {'success':>8s} {'ms/step':>8s} {'diverged':>8s}")
        for label, row in sc["matchers"].items():
            print(f"{label:{width}s} {row['rmse_m']:8.0f} {row['final_m']:8.0f} {row['p95_m']:8.0f} "
                  f"{row['success_rate'] * 100:7.1f}% {row['step_ms_median']:8.2f} {row['diverged_runs']:8d}")


def cmd_experiment(args) -> int:
    matchers = args.matchers.split(",") if args.matchers else None
    out = Path(args.out or f"runs/{args.preset}")
    run_experiment(args.preset, seeds=args.seeds, seed0=args.seed0, out=out, matchers=matchers,
                   overrides=_overrides(args.set), workers=args.workers)
    return 0


def cmd_bench(args) -> int:
    # Until the distributed bench lands, `gravnav bench` runs the offline experiment of one seed.
    matchers = args.matchers.split(",") if args.matchers else None
    out = Path(args.out or f"runs/bench-{args.preset}-seed{args.seed}")
    print(f"gravnav bench: offline run of '{args.preset}', seed {args.seed} (the distributed bus is not built yet)")
    run_experiment(args.preset, seeds=1, seed0=args.seed, out=out, matchers=matchers, overrides=_overrides(args.set),
                   workers=1)
    return 0


# ---------------------------------------------------------------- data
def cmd_data(args) -> int:
    from gravnav import data_fetch
    from gravnav.data_path import data_dirs

    if args.action == "where":
        for d in data_dirs():
            print(f"{'*' if d.exists() else ' '} {d}")
        return 0
    if args.action == "list":
        for name, entry in data_fetch.CATALOGUE.items():
            print(f"{name:28s} {entry.url}")
        return 0
    if args.action == "fetch":
        names = args.names or list(data_fetch.CATALOGUE)
        for p in data_fetch.fetch(names, force=args.force):
            print(p)
        return 0
    raise SystemExit(f"gravnav data: unknown action {args.action!r}")


# ---------------------------------------------------------------- benchmark
def cmd_benchmark(args) -> int:
    if args.what == "suitability":
        from benchmarks.bench_suitability import main as bench

        return bench(["--json", args.json] if args.json else [])
    if args.what == "matchers":
        from benchmarks.bench_matchers import main as bench

        return bench(["--json", args.json] if args.json else [])
    raise SystemExit(f"gravnav benchmark: unknown target {args.what!r}")


def cmd_matchers(args) -> int:
    from gravnav.matchers.registry import available, matcher_class

    for name in available():
        cls = matcher_class(name)
        doc = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
        print(f"{name:14s} {cls.__module__}.{cls.__name__}: {doc}")
    return 0


# ---------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gravnav", description="Scalar-gravity matching navigation test bench.",
                                epilog="examples:\n  " + "\n  ".join(EXAMPLES.values()),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = p.add_subparsers(dest="command", required=True)

    def add(name, help_):
        return sub.add_parser(name, help=help_, description=help_, epilog=f"example:\n  {EXAMPLES[name]}",
                              formatter_class=argparse.RawDescriptionHelpFormatter)

    sc = add("scenario", "list, show or plot a scenario preset")
    sc.add_argument("action", choices=["list", "show", "plot"])
    sc.add_argument("name", nargs="?", help="preset name or TOML file")
    sc.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    sc.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a config field (repeatable)")
    sc.add_argument("--out", help="PNG path for `plot`")
    sc.add_argument("--config-only", action="store_true", help="`show`: print only the resolved config")
    sc.set_defaults(func=cmd_scenario)

    ex = add("experiment", "run scenario x matchers x seeds offline and write results.json + report.md")
    ex.add_argument("--preset", default="paper-sim", help="experiment preset (paper-sim, ablation, scenarios, sensitivity) or scenario")
    ex.add_argument("--seeds", type=int, help="number of Monte Carlo seeds (default: the preset's)")
    ex.add_argument("--seed0", type=int, help="first seed (default 0)")
    ex.add_argument("--matchers", help="comma-separated matcher names (default: the preset's)")
    ex.add_argument("--out", help="output folder (default runs/PRESET)")
    ex.add_argument("--workers", type=int, help="worker processes (default: number of cores)")
    ex.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a scenario field (repeatable)")
    ex.set_defaults(func=cmd_experiment)

    be = add("bench", "run the navigation bench and print the comparison table")
    be.add_argument("--preset", default="paper-sim")
    be.add_argument("--matchers", help="comma-separated matcher names")
    be.add_argument("--seed", type=int, default=0)
    be.add_argument("--out", help="run folder (default runs/bench-PRESET-seedS)")
    be.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a scenario field (repeatable)")
    be.set_defaults(func=cmd_bench)

    da = add("data", "find or fetch the public gravity grids and tracks")
    da.add_argument("action", choices=["where", "list", "fetch"])
    da.add_argument("names", nargs="*")
    da.add_argument("--force", action="store_true")
    da.set_defaults(func=cmd_data)

    bm = add("benchmark", "speed benchmarks (matchers, suitability)")
    bm.add_argument("what", choices=["matchers", "suitability"])
    bm.add_argument("--json", help="write the figures to this JSON file")
    bm.set_defaults(func=cmd_benchmark)

    ma = add("matchers", "list the registered matchers and plugins")
    ma.set_defaults(func=cmd_matchers)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # one clear line unless --debug
        if args.debug:
            raise
        print(f"gravnav: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
