"""The ``gravnav`` command line (the top floor: it may import everything; nothing imports it).

Examples
--------
    gravnav scenario list
    gravnav scenario show paper-sim --set trajectory.duration_h=2
    gravnav scenario plot paper-sim --out paper-sim.png
    gravnav experiment --preset paper-sim --seeds 10 --out runs/paper-sim
    gravnav bench
    gravnav replay runs/bench-paper-sim-seed0/session.mcap
    gravnav serve map --preset paper-sim --mode client --connect tcp/127.0.0.1:7447
    gravnav mcap info runs/bench-paper-sim-seed0/session.mcap
    gravnav data where
    gravnav conformance -- python examples/foreign_matcher/foreign_matcher.py --connect {connect} --run {run} --label {label}
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from services.runtime.scenario_args import overrides_from as _overrides

SERVICES = ("router", "map", "simulator", "replayer", "matcher", "recorder", "evaluator", "foxglove_bridge")

EXAMPLES = {
    "scenario": "gravnav scenario show paper-sim --set trajectory.duration_h=2",
    "experiment": "gravnav experiment --preset paper-sim --seeds 10 --out runs/paper-sim",
    "bench": "gravnav bench --preset paper-sim --seed 0 --out runs/bench",
    "replay": "gravnav replay runs/bench/session.mcap --out runs/replay",
    "serve": "gravnav serve matcher --run RUN --matcher pf --mode client --connect tcp/127.0.0.1:7447",
    "mcap": "gravnav mcap info runs/bench/session.mcap",
    "data": "gravnav data fetch AK_gulf_grav.nc",
    "matchers": "gravnav matchers",
    "benchmark": "gravnav benchmark matchers --ns 200,10000 --json runs/bench-matchers.json",
    "export": "gravnav export runs/paper-sim --format mat --out paper-sim-seed0.mat",
    "import-fixes": "gravnav import-fixes my_fixes.csv --run runs/paper-sim --label mine",
    "conformance": "gravnav conformance -- ./my_matcher --connect {connect} --run {run} --label {label}",
}


def _progress(total: int, desc: str):
    """A tqdm bar on a TTY, silent otherwise."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not sys.stderr.isatty(), leave=False)


# ---------------------------------------------------------------- scenario
def cmd_scenario(args) -> int:
    from gravnav.configio import merge, to_dict
    from gravnav.scenario.config import load_scenario, preset_names
    from gravnav.scenario.cruise import resolve_cruise
    from services.runtime.scenario_args import cruise_overrides

    if args.action == "list":
        for name in preset_names():
            cfg = load_scenario(name)
            print(f"{name:12s} {cfg.description}")
        return 0
    name = args.name or ("cruise" if args.track else None)
    if not name:
        raise SystemExit("gravnav scenario: give a preset name or TOML file (see `gravnav scenario list`), or --track")
    overrides = _overrides(args.set)
    if args.track:
        overrides = merge(cruise_overrides(args.track, args.map), overrides)
    elif args.map:
        overrides = merge({"map": {"source": args.map, "region": None}}, overrides)
    cfg = resolve_cruise(load_scenario(name, overrides))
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
                   workers=None, quiet=False, executor: str = "process", scheduler: str | None = None) -> dict:
    from gravnav.experiment.executors import open_executor
    from gravnav.experiment.plan import load_experiment
    from gravnav.experiment.report import write_run_report
    from gravnav.experiment.results import build_results, write_results
    from gravnav.experiment.runner import run_tasks

    exp = load_experiment(preset, matchers=matchers, overrides=overrides)
    first = exp.runs[0].scenario.experiment
    n = seeds if seeds is not None else first.seeds
    s0 = seed0 if seed0 is not None else first.seed0
    if n < 1:
        raise ValueError(f"--seeds: must be >= 1, got {n}")
    if s0 < 0:
        raise ValueError(f"--seed0: must be >= 0 (seeds are numpy SeedSequence entropy), got {s0}")
    for run in exp.runs:
        cfg = run.scenario
        if cfg.sampling.match_interval_s != "auto":
            n_samples = int(cfg.trajectory.duration_h * 3600.0 / cfg.sampling.match_interval_s) + 1
            if n_samples <= cfg.experiment.score_from:
                raise ValueError(
                    f"trajectory.duration_h: {cfg.trajectory.duration_h:g} h gives {n_samples} matching samples, but scoring "
                    f"starts at sample {cfg.experiment.score_from + 1} (experiment.score_from); make the run longer")
    seed_list = list(range(s0, s0 + n))
    tasks = [(run.scenario, s, run.cases) for run in exp.runs for s in seed_list]
    t0 = time.perf_counter()
    bar = _progress(len(tasks), f"{exp.name}")
    if executor == "process" and len(tasks) <= 1:
        workers = 1 if workers is None else workers  # one task: no pool to start
    with open_executor(executor, workers=workers, scheduler=scheduler) as pool:
        results_raw = run_tasks(tasks, workers=1, progress=lambda r: bar.update(1), executor=pool)  # None: here
    bar.close()
    results = build_results(exp, results_raw, seeds=seed_list)
    results["wall_s"] = round(time.perf_counter() - t0, 2)
    write_results(out, results, results_raw)
    write_run_report(out, results)  # figures (with matplotlib), report.md, report.html
    if not quiet:
        print_table(results)
        print(f"\nwrote {out / 'results.json'} and {out / 'report.md'} ({results['wall_s']:.1f} s)")
    return results


def scenario_lines(sc: dict) -> list[str]:
    """What a cruise run did with its grid and track, the estimated misfit, and how fixes were scored."""
    from gravnav.scenario.cruise import cruise_lines

    lines = cruise_lines(sc["cruise"]) if sc.get("cruise") else []
    m = sc.get("misfit_estimated")
    if m and sc.get("pcrlb_noise") == "estimated":
        lines.append(f"  misfit     ship - grid along the GPS track (estimated, for evaluation only): datum {m['datum_mgal']:+.1f} "
                     f"mGal, sigma {m['sigma_mgal']:.1f} mGal ({m['correlated_fraction'] * 100:.0f}% correlated over "
                     f"{m['correlation_m'] / 1e3:.1f} km), {m['n_used']:.0f} residuals")
    shapes = sc.get("misfit_shapes")
    if shapes:
        fits = "; ".join(f"{k} {f['sigma_correlated_mgal']:.1f} mGal over {f['correlation_m'] / 1e3:.1f} km + "
                         f"{f['sigma_white_mgal']:.2f} white, log-likelihood {f['log_likelihood']:.1f}"
                         for k, f in shapes["fits"].items())
        lines.append(f"  shapes     maximum likelihood: {fits}; preferred {shapes['preferred']} (ahead by "
                     f"{shapes['lead']:.1f}{'' if shapes['decisive'] else ', not decisive'})")
    rows = list(sc["matchers"].values())
    off = rows[0].get("off_grid_fixes", 0) if rows else 0
    if off:
        lines.append(f"  scoring    score_on = {sc.get('score_on')}: {rows[0].get('scored_fixes')} fixes per run scored, "
                     f"{off} off-grid fixes over all seeds reported apart (off-grid RMSE column)")
    return lines


def bound_text(sc: dict) -> str:
    """``, full-state PCRLB A m (first-order misfit), B m (second-order), C m (Gaussian misfit, ...)``, or ''."""
    from gravnav.experiment.results import exact_bound_label

    bound = sc.get("pcrlb_rmse_m")
    if not bound:
        return ""
    estimated = sc.get("pcrlb_noise") == "estimated"
    if not (sc.get("pcrlb_smooth_rmse_m") and sc.get("pcrlb_gaussian_rmse_m")):
        return f", full-state PCRLB {bound:.0f} m" + (" (noise model estimated from the data)" if estimated else "")
    return (f", full-state PCRLB {bound:.0f} m (first-order misfit), {sc['pcrlb_smooth_rmse_m']:.0f} m (second-order), "
            f"{sc['pcrlb_gaussian_rmse_m']:.0f} m ({exact_bound_label(sc)})"
            + (f", estimated {sc['pcrlb_estimated_rmse_m']:.0f} m (the shape the data prefers: "
               f"{sc['pcrlb_estimated_shape']})" if sc.get("pcrlb_estimated_rmse_m") else ""))


def print_table(results: dict) -> None:
    for name, sc in results["scenarios"].items():
        print(f"\n{name}: {len(results['seeds'])} seed(s)" + bound_text(sc)
              + (f", gradient along track {sc['gradient_rms_mgal_per_km']:.2f} mGal/km" if sc.get("gradient_rms_mgal_per_km") else ""))
        for line in scenario_lines(sc):
            print(line)
        width = max(24, *(len(label) + 1 for label in sc["matchers"]))
        print(f"{'matcher':{width}s} {'RMSE m':>8s} {'final m':>8s} {'p95 m':>8s} {'success':>8s} {'ms/step':>8s} {'diverged':>8s}")
        nan = float("nan")
        for label, row in sc["matchers"].items():
            g = {k: (nan if row.get(k) is None else row[k]) for k in ("rmse_m", "final_m", "p95_m", "success_rate", "step_ms_median")}
            print(f"{label:{width}s} {g['rmse_m']:8.0f} {g['final_m']:8.0f} {g['p95_m']:8.0f} "
                  f"{g['success_rate'] * 100:7.1f}% {g['step_ms_median']:8.2f} {row['diverged_runs']:8d}")


def cmd_experiment(args) -> int:
    from gravnav.configio import merge

    matchers = args.matchers.split(",") if args.matchers else None
    overrides = _overrides(args.set)
    preset = args.preset
    if args.track:  # a real cruise: the `cruise` scenario with this track and grid
        preset = preset or "cruise"
        from services.runtime.scenario_args import cruise_overrides

        overrides = merge(cruise_overrides(args.track, args.map), overrides)
    elif args.map:
        raise SystemExit("gravnav experiment: --map needs --track (a simulated scenario sets its map with --set map.source=...)")
    preset = preset or "paper-sim"
    out = Path(args.out or f"runs/{Path(args.track).stem if args.track else preset}")
    run_experiment(preset, seeds=args.seeds, seed0=args.seed0, out=out, matchers=matchers,
                   overrides=overrides, workers=args.workers, executor=args.executor, scheduler=args.scheduler)
    return 0


def _external(items) -> dict[str, str]:
    from services.bench_plan import BenchError

    out = {}
    for item in items or []:
        label, sep, cmd = item.partition("=")
        if not sep or not label or not cmd:
            raise BenchError(f"--external: must be LABEL=COMMAND, got {item!r}")
        out[label] = cmd
    return out


def print_bus_summary(results: dict) -> None:
    bench, bus = results.get("bench", {}), results.get("bus", {})
    eos = bus.get("end_of_stream", {})
    print(f"\nbench: {bench.get('wall_s', float('nan')):.1f} s wall ({bench.get('ready_s', float('nan')):.1f} s to ready, "
          f"{bench.get('stream_s', float('nan')):.1f} s streaming), {eos.get('epochs', '?')} epochs")
    gaps = sum(s["gaps"] for s in bus.get("streams", []))
    print(f"messages seen by the evaluator: {sum(s['received'] for s in bus.get('streams', []))}, gaps {gaps}, "
          f"dropped malformed {bus.get('evaluator', {}).get('dropped_malformed', 0)}")
    rec = bench.get("recorder") or {}
    if rec:
        gaps_rec = sum(v for k, v in rec.items() if k.startswith("gaps_"))
        print(f"recorder: {rec.get('written', '?')} messages written to {bench.get('session_mcap')}, gaps {gaps_rec}")
    for f in bench.get("faults", []):
        how = f.get("signal") or f"exit code {f['exit_code']}"
        after = (f"restarted, down {f['downtime_s']:.2f} s" if f.get("downtime_s") is not None else "restarted")
        print(f"fault: {f['child']} died ({how}) at {f['at_s']:.1f} s; "
              + (after if f.get("restarted") else f"not restarted ({f.get('reason', 'failed')})"))
    rows = bus.get("matchers", {})
    if rows:
        nan = float("nan")
        print(f"{'matcher':24s} {'fixes':>6s} {'gaps':>5s} {'latency ms (median / p99)':>26s} {'in matcher ms':>16s}")
        for label, r in rows.items():
            lat = f"{r.get('latency_ms_median', nan):.1f} / {r.get('latency_ms_p99', nan):.1f}"
            proc = f"{r.get('processing_ms_median', nan):.2f} / {r.get('processing_ms_p99', nan):.2f}"
            print(f"{label:24s} {r['fixes_received']:6d} {r['message_gaps']:5d} {lat:>26s} {proc:>16s}")
        if not bench.get("realtime"):
            print("(latency: gravity sample published -> fix published. Unpaced, the simulator runs as fast as the slowest\n"
                  " matcher takes it, so this is mostly time spent queued in transport buffers; `--realtime X` measures\n"
                  " the latency a vehicle would see.)")


def bench_plan_of(args):
    """The :class:`~services.bench_plan.BenchPlan` of ``gravnav bench``'s arguments, every one of them checked.

    Raises BenchError (one line naming the option or field) before anything starts.
    """
    from services.bench_plan import BenchError, cruise_plan, simulated_plan

    matchers = [m for m in args.matchers.split(",") if m] if args.matchers is not None else None
    if args.zenoh_configs is not None and not Path(args.zenoh_configs).is_dir():
        raise BenchError(f"--zenoh-configs: {args.zenoh_configs} is not a folder")
    common = dict(seed=args.seed, matchers=matchers, overrides=args.set, realtime=args.realtime,
                  external=_external(args.external), router=args.router, timeout_s=args.timeout,
                  log_level=args.log_level, run_id=args.run_id, remote=[m for m in (args.remote or "").split(",") if m])
    if args.track:
        args.preset = args.preset or "cruise"
        out = Path(args.out or f"runs/bench-{Path(args.track).stem}-seed{args.seed}")
        if out.exists() and not out.is_dir():
            raise BenchError(f"--out: {str(out)!r} exists and is not a folder")
        plan = cruise_plan(args.track, out=out, grid=args.map, preset=args.preset, **common)
    else:
        if args.map:
            raise BenchError("--map: needs --track (a simulated scenario sets its map with --set map.source=...)")
        args.preset = args.preset or "paper-sim"
        out = Path(args.out or f"runs/bench-{args.preset}-seed{args.seed}")
        if out.exists() and not out.is_dir():
            raise BenchError(f"--out: {str(out)!r} exists and is not a folder")
        plan = simulated_plan(args.preset, out=out, **common)
    plan.foxglove = bool(args.foxglove)
    plan.checkpoints = not args.no_checkpoints
    plan.fork_services = not args.fresh_interpreters
    plan.zenoh_configs = Path(args.zenoh_configs) if args.zenoh_configs is not None else None
    return plan


def cmd_bench(args) -> int:
    from services.bench_plan import expected_samples
    from services.launcher import Bench, LiveTable

    plan = bench_plan_of(args)
    out = plan.out
    print(f"gravnav bench: run {plan.run_id}, '{args.preset}' seed {args.seed}, matchers "
          f"{', '.join(plan.labels + list(plan.external))} -> {out}", flush=True)
    results = Bench(plan, live=LiveTable(expected_samples(plan))).run()
    if "incomplete" in results:
        print_bus_summary(results)
        print(f"gravnav bench: error: the run is incomplete: {results['incomplete']} (facts in {out / 'results.json'})",
              file=sys.stderr)
        return 1
    print_table(results)
    print_bus_summary(results)
    print(f"\nwrote {out / 'results.json'}, {out / 'report.md'} and {out / 'session.mcap'}")
    return 0


def cmd_replay(args) -> int:
    from services.bench_plan import replay_plan
    from services.files.sessions import compare_with_recording
    from services.launcher import Bench, LiveTable

    out = Path(args.out or (Path(args.mcap).parent / "replay"))
    plan = replay_plan(Path(args.mcap), out=out, matchers=args.matchers.split(",") if args.matchers else None,
                       realtime=args.realtime, timeout_s=args.timeout, log_level=args.log_level)
    print(f"gravnav replay: {args.mcap} as run {plan.run_id}, matchers {', '.join(plan.labels)} -> {out}", flush=True)
    results = Bench(plan, live=LiveTable(0)).run()
    print_table(results)
    verdict = compare_with_recording(Path(args.mcap), out / "session.mcap", plan.labels)
    results["replay"] = verdict
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    print("\nreplay against the recording:")
    for label, v in verdict["matchers"].items():
        print(f"  {label:24s} {v['fixes']:5d} fixes  {'identical' if v['identical'] else 'DIFFERENT: ' + v['first_difference']}")
    return 0 if verdict["identical"] else 1


def cmd_serve(args) -> int:
    import importlib

    module = importlib.import_module(f"services.{args.service}")
    return int(module.main(args.args) or 0)


def cmd_mcap(args) -> int:
    from services.files import mcap_tools

    if args.action == "info":
        print(mcap_tools.info_text(Path(args.file)))
        return 0
    if args.action == "recover":
        out = Path(args.out or Path(args.file).with_suffix(".recovered.mcap"))
        kept = mcap_tools.recover(Path(args.file), out)
        print(f"wrote {out}: " + ", ".join(f"{k} {v}" for k, v in kept.items() if not isinstance(v, (dict, list))))
        return 0
    raise SystemExit(f"gravnav mcap: unknown action {args.action!r}")


# ---------------------------------------------------------------- data
def cmd_data(args) -> int:
    from gravnav import data_fetch
    from gravnav.data_path import data_dirs, download, locate

    if args.action == "where":
        for d in data_dirs():
            print(f"{'*' if d.exists() else ' '} {d}")
        mirror = data_fetch.mirror_url()
        print(f"downloads go to {data_fetch.user_cache_dir()}, "
              + (f"from the mirror {mirror} ({data_fetch.MIRROR_ENV_VAR})" if mirror else "from each file's origin"))
        return 0
    if args.action == "list":
        for name, entry in data_fetch.CATALOGUE.items():
            here = locate(name)
            print(f"{name:28s} {entry.size / 1e6:6.2f} MB  {'found ' + str(here) if here else 'missing'}\n"
                  f"{'':28s} from {data_fetch.source_url(entry)}")
        return 0
    if args.action == "fetch":
        names = args.names or list(data_fetch.CATALOGUE)
        for name in names:
            data_fetch.lookup(name)  # every name checked before anything is fetched
        for name in names:
            here = None if args.force else locate(name)
            if here is None:
                print(f"fetched {download(name, force=args.force)}")
            elif not args.quiet:
                print(f"found   {here}")
        return 0
    raise SystemExit(f"gravnav data: unknown action {args.action!r}")


# ---------------------------------------------------------------- export / import-fixes
def cmd_export(args) -> int:
    from gravnav.exchange import world_arrays, write_world
    from gravnav.experiment.run_folder import RunFolder

    run = RunFolder.open(args.run, scenario=args.scenario, seed=args.seed)
    world, samples = run.rebuild()  # checked against what the run recorded, bit for bit
    arrays = world_arrays(world, samples, {label: run.tracks[label] for label in run.matchers})
    suffix = {"npz": ".npz", "mat": ".mat"}.get(args.format, "")
    out = Path(args.out or Path(args.run) / f"world-{run.scenario}-seed{run.seed}{suffix}")
    written = write_world(arrays, out, args.format)
    ny, nx = arrays["map_z"].shape
    print(f"{run.scenario}, seed {run.seed}: {len(samples)} matching samples, map {ny} x {nx}, fixes of "
          f"{', '.join(run.matchers) or 'no matcher'} (layout: docs/export.md)")
    for path in written:
        print(f"wrote {path}")
    return 0


def cmd_import_fixes(args) -> int:
    from gravnav.exchange import read_fixes
    from gravnav.experiment.imported import score_outside_fixes, write_scored_run
    from gravnav.experiment.run_folder import RunFolder

    run = RunFolder.open(args.run, scenario=args.scenario, seed=args.seed)
    label = args.label or Path(args.file).stem
    results, tracks = score_outside_fixes(run, read_fixes(args.file, label=label), label, source=str(args.file))
    run_dir = Path(args.run)
    out = Path(args.out or run_dir.with_name(f"{run_dir.name}+{label}"))
    write_scored_run(out, results, tracks)
    print_table(results)
    print(f"\nwrote {out / 'results.json'} and {out / 'report.md'}: {label!r} scored beside the run's matchers")
    return 0


def cmd_conformance(args) -> int:
    from services.conformance import run_conformance

    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        raise SystemExit("gravnav conformance: give the matcher's command after --, e.g. "
                         "gravnav conformance -- ./my_matcher --connect {connect} --run {run} --label {label}")
    phases = [p for p in args.phases.split(",") if p]
    report = run_conformance(command, label=args.label, phases=phases, out=Path(args.out) if args.out else None,
                             preset=args.preset, timeout_s=args.timeout)
    print(report.text())
    return 0 if report.passed else 1


def cmd_matchers(args) -> int:
    from gravnav.matchers.registry import available, matcher_class

    for name in available():
        cls = matcher_class(name)
        doc = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
        print(f"{name:14s} {cls.__module__}.{cls.__name__}: {doc}")
    return 0


def cmd_benchmark(args) -> int:
    from gravnav.experiment.speed import matcher_benchmark

    try:
        ns = tuple(int(n) for n in args.ns.split(","))
    except ValueError:
        raise SystemExit(f"gravnav benchmark: --ns: expected comma-separated particle counts, got {args.ns!r}") from None
    if not ns or min(ns) < 2:
        raise SystemExit(f"gravnav benchmark: --ns: every particle count must be >= 2, got {args.ns!r}")
    out = matcher_benchmark(ns=ns)
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    return 0


# ---------------------------------------------------------------- parser
class OneLineErrors(argparse.ArgumentParser):
    """An argument parser whose errors are one line (``PROG: error: ...``, exit code 2), without the usage."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def add_benchmark_parser(add) -> None:
    """The ``benchmark`` subcommand."""
    bm = add("benchmark", "per-step time and peak memory of the matchers (ALGORITHM.md §7)")
    bm.add_argument("what", choices=["matchers"], help="what to time (the other benchmarks: `make bench-perf`)")
    bm.add_argument("--ns", default="200,1000,10000,100000", help="particle counts of the particle filters")
    bm.add_argument("--json", help="also write the figures to this JSON file")
    bm.set_defaults(func=cmd_benchmark)


def add_experiment_parser(add) -> None:
    """The ``experiment`` subcommand (``add(name, help)`` makes a subparser)."""
    ex = add("experiment", "run scenario x matchers x seeds offline and write results.json + report.md")
    ex.add_argument("--preset", default=None,
                    help="experiment preset (paper-sim, ablation, scenarios, sensitivity, real-data) or scenario (default paper-sim; with --track: cruise)")
    ex.add_argument("--track", help="a real cruise: track file (MGD77T, MGD77, lon lat [time] value); its GPS is the truth, "
                                    "its measured free-air anomaly the gravimeter")
    ex.add_argument("--map", help="with --track: the reference grid file (GMT/COARDS netCDF, Mercator, EIGEN-6C4, ASCII)")
    ex.add_argument("--seeds", type=int, help="number of Monte Carlo seeds (default: the preset's)")
    ex.add_argument("--seed0", type=int, help="first seed (default 0)")
    ex.add_argument("--matchers", help="comma-separated matcher names (default: the preset's)")
    ex.add_argument("--out", help="output folder (default runs/PRESET)")
    ex.add_argument("--workers", type=int, help="local worker processes (default: number of cores)")
    ex.add_argument("--executor", choices=["process", "dask"], default="process",
                    help="where the cases run: a local process pool (default) or an existing Dask cluster (--scheduler)")
    ex.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                    help="with --executor dask: the Dask scheduler's address (docs/distributed.md); results are "
                         "bit-identical to a local run")
    ex.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a scenario field (repeatable)")
    ex.set_defaults(func=cmd_experiment)


def add_bench_parser(add) -> None:
    """The ``bench`` subcommand (``add(name, help)`` makes a subparser)."""
    be = add("bench", "run the distributed navigation bench on this host and print the comparison table")
    be.add_argument("--preset", default=None, help="scenario preset or TOML file (default paper-sim; with --track: cruise)")
    be.add_argument("--track", help="bench on a real cruise: track file (MGD77T, MGD77, lon lat [time] value) replayed as the source")
    be.add_argument("--map", help="with --track: the reference grid file (default the preset's)")
    be.add_argument("--matchers", help="comma-separated matcher labels (default ins,tercom,iccp,sitan,pf,pc-mapf-gm)")
    be.add_argument("--seed", type=int, default=0, help="run seed (default 0)")
    be.add_argument("--out", help="run folder (default runs/bench-PRESET-seedS)")
    be.add_argument("--set", action="append", metavar="FIELD=VALUE", help="override a scenario field (repeatable)")
    be.add_argument("--realtime", type=float, default=0.0, metavar="X", help="pace the sensors at X times real time (default: as fast as possible)")
    be.add_argument("--external", action="append", metavar="LABEL=COMMAND",
                    help="also start a matcher from a shell command; {connect} {run} {label} {python} are substituted (repeatable)")
    be.add_argument("--router", metavar="ENDPOINT", help="use this running router instead of starting one")
    be.add_argument("--foxglove", action="store_true",
                    help="also record Foxglove views (LocationFix / PosesInFrame of truth, INS and fixes; the map as a Grid)")
    be.add_argument("--run-id", help="run id (default: a new timestamped id); give it to matchers on other hosts")
    be.add_argument("--no-checkpoints", action="store_true",
                    help="start the matchers without --checkpoint-dir (by default they checkpoint into RUN/checkpoints "
                         "and a restarted matcher goes on from its checkpoint)")
    be.add_argument("--fresh-interpreters", action="store_true",
                    help="start every service as a new Python interpreter (by default they are forks of one fork server "
                         "that has imported numpy, scipy, zenoh and the project once, and so is a restart)")
    be.add_argument("--zenoh-configs", metavar="DIR",
                    help="folder of zenoh json5 files per child (NAME.json5, e.g. matcher-tercom.json5, else SERVICE.json5, "
                         "else client.json5; launcher.json5 for the launcher): per-service credentials for an ACL router")
    be.add_argument("--remote", metavar="LABELS",
                    help="comma-separated labels of matchers started on other hosts (`gravnav serve matcher --run RUN ...`): "
                         "waited for and evaluated, not started here; `--matchers ''` starts no local matcher")
    be.add_argument("--timeout", type=float, default=900.0, help="give up after this long streaming [s]")
    be.add_argument("--log-level", default="INFO", help="log level of the services (logs in RUN/logs/)")
    be.set_defaults(func=cmd_bench)


def add_conformance_parser(add) -> None:
    """The ``conformance`` subcommand (``add(name, help)`` makes a subparser)."""
    co = add("conformance", "check a matcher of any make against the wire contract: the golden fixtures and a short live run")
    co.add_argument("command", nargs=argparse.REMAINDER, metavar="-- COMMAND ...",
                    help="the matcher's command line; {connect} {run} {label} {python} are substituted")
    co.add_argument("--label", default="candidate", help="the label it runs under (default candidate)")
    co.add_argument("--phases", default="golden,live", help="golden, live or both (default golden,live)")
    co.add_argument("--preset", default="strong", help="scenario of the live run (default strong, a quarter of an hour)")
    co.add_argument("--timeout", type=float, default=30.0, help="wait this long for its liveliness token [s] (default 30)")
    co.add_argument("--out", help="keep the logs and the live run's folder here (default: a temporary folder)")
    co.set_defaults(func=cmd_conformance)


def build_parser() -> argparse.ArgumentParser:
    p = OneLineErrors(prog="gravnav", description="Scalar-gravity matching navigation test bench.",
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
    sc.add_argument("--track", help="a real cruise: track file (MGD77T, MGD77, lon lat [time] value), all of it; "
                                    "the preset defaults to cruise")
    sc.add_argument("--map", help="the reference grid file (its whole extent, unless --set map.region=...)")
    sc.set_defaults(func=cmd_scenario)
    add_experiment_parser(add)
    add_bench_parser(add)

    rp = add("replay", "re-run the matchers of a recorded session and check they reproduce the recorded fixes")
    rp.add_argument("mcap", help="session.mcap of a bench run")
    rp.add_argument("--out", help="run folder (default: replay/ beside the recording)")
    rp.add_argument("--matchers", help="comma-separated labels (default: those recorded)")
    rp.add_argument("--realtime", type=float, default=0.0, metavar="X")
    rp.add_argument("--timeout", type=float, default=900.0)
    rp.add_argument("--log-level", default="INFO")
    rp.set_defaults(func=cmd_replay)

    sv = add("serve", "run one service of the bus (router, map, simulator, replayer, matcher, recorder, evaluator)")
    sv.add_argument("service", choices=SERVICES)
    sv.add_argument("args", nargs=argparse.REMAINDER, help="the service's own options (see gravnav serve NAME --help)")
    sv.set_defaults(func=cmd_serve)

    mc = add("mcap", "summarize or recover an MCAP recording")
    mc.add_argument("action", choices=["info", "recover"])
    mc.add_argument("file")
    mc.add_argument("--out", help="`recover`: output file (default FILE.recovered.mcap)")
    mc.set_defaults(func=cmd_mcap)

    da = add("data", "find or fetch the public gravity grids and tracks (verified by SHA-256)")
    da.add_argument("action", choices=["where", "list", "fetch"],
                    help="where: the search order; list: the catalogue; fetch: download what the data path lacks "
                         "into the user cache (GRAVNAV_DATA_URL=BASE fetches BASE/NAME from a mirror)")
    da.add_argument("names", nargs="*", help="catalogue names (default: all)")
    da.add_argument("--force", action="store_true", help="download into the user cache even if found")
    da.add_argument("--quiet", action="store_true", help="`fetch`: print only what was downloaded")
    da.set_defaults(func=cmd_data)

    xp = add("export", "write a run's matching-sample world (map, samples, truth, INS, fixes) for other tools")
    xp.add_argument("run", metavar="RUN", help="run folder of `gravnav experiment` or `gravnav bench` (with results.json)")
    xp.add_argument("--format", choices=["npz", "csv", "mat", "parquet"], default="npz",
                    help="npz or mat: one file; csv or parquet: a folder (parquet needs the parquet extra); "
                         "layout in docs/export.md")
    xp.add_argument("--out", metavar="PATH", help="file (npz, mat) or folder (csv, parquet); "
                                                  "default RUN/world-SCENARIO-seedK[.npz|.mat]")
    xp.add_argument("--scenario", help="which scenario of the run (needed when it has several)")
    xp.add_argument("--seed", type=int, help="which seed of the run (needed when it has several)")
    xp.set_defaults(func=cmd_export)

    im = add("import-fixes", "score an outside matcher's fixes (K x 2, one per matching sample) against a run")
    im.add_argument("file", metavar="FILE", help="the fixes [m]: .npy, .npz, .mat (one K x 2 array or fix_LABEL) "
                                                 "or .csv/.txt (columns x y)")
    im.add_argument("--run", required=True, metavar="RUN", help="the run folder the fixes were computed on")
    im.add_argument("--label", help="the matcher's row name (default: the file's stem)")
    im.add_argument("--scenario", help="which scenario of the run (needed when it has several)")
    im.add_argument("--seed", type=int, help="which seed of the run (needed when it has several)")
    im.add_argument("--out", help="run folder to write (default RUN+LABEL beside RUN)")
    im.set_defaults(func=cmd_import_fixes)

    add_conformance_parser(add)
    ma = add("matchers", "list the registered matchers and plugins")
    ma.set_defaults(func=cmd_matchers)
    add_benchmark_parser(add)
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
