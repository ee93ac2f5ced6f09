"""Offline experiments: scenario x matchers x seeds, in-process (ALGORITHM.md §7).

One *case* is a labelled matcher configuration (``label``, registry ``name``,
config ``options``); one *task* is a (scenario, seed) pair: the world is built
once and every case runs on the very same matching samples. Tasks spread over a
process pool or on any executor (a Dask cluster, :mod:`gravnav.experiment.executors`);
results do not depend on where they run (each task is deterministic).
"""

from __future__ import annotations

import time
from concurrent.futures import Executor, as_completed
from dataclasses import dataclass, field

import numpy as np

from gravnav.experiment.executors import open_executor
from gravnav.matchers.base import Fix, mark_coverage
from gravnav.matchers.registry import make_matcher
from gravnav.metrics import consistency, horizontal_errors, summarize_errors
from gravnav.sampling import MatchingSample
from gravnav.scenario.config import ScenarioConfig
from gravnav.scenario.world import World, build_world, matcher_rng

#: Matching sample from which every matcher is scored: the paper starts matching
#: at the 60th sample (window L = 60), so all rows are compared on the same samples.
DEFAULT_SCORE_FROM = 59


@dataclass(frozen=True)
class Case:
    """A labelled matcher configuration.

    Parameters
    ----------
    label : str
        Row name in tables (e.g. ``"pc-mapf-gm[eta=0.3]"``).
    name : str
        Registry name of the matcher.
    options : dict
        Config overrides.
    """

    label: str
    name: str
    options: dict = field(default_factory=dict)


@dataclass
class MatcherRun:
    """The fixes of one case in one world, with per-step compute times [ms]."""

    label: str
    fixes: list[Fix]
    step_ms: np.ndarray
    bias_mode: str | None = None

    @property
    def positions(self) -> np.ndarray:
        return np.array([f.position for f in self.fixes])

    @property
    def covariances(self) -> np.ndarray:
        return np.array([f.covariance if f.covariance is not None else np.full((2, 2), np.nan) for f in self.fixes])


def run_case(world: World, case: Case, samples: list[MatchingSample]) -> MatcherRun:
    """Run one matcher over all matching samples of ``world``."""
    matcher = make_matcher(case.name, world.maps, matcher_rng(world.seed, case.label), case.options,
                           belief=world.config.navigator_belief())
    fixes = []
    step_ms = np.empty(len(samples))
    for i, sample in enumerate(samples):
        t0 = time.perf_counter()
        fix = matcher.reset(sample) if i == 0 else matcher.step(sample)
        step_ms[i] = (time.perf_counter() - t0) * 1e3
        fixes.append(mark_coverage(fix, world.maps))
    return MatcherRun(case.label, fixes, step_ms, getattr(matcher.config, "bias", None))


def scored_mask(n: int, *, score_from: int, on_grid: np.ndarray | None = None, score_on: str = "all") -> np.ndarray:
    """Which of ``n`` fixes are scored: from ``score_from`` on, and on the grid only when ``score_on = "grid"``."""
    sel = np.arange(n) >= score_from
    if score_on == "grid" and on_grid is not None:
        sel &= np.asarray(on_grid, dtype=bool)
    return sel


def on_grid_at(world: World, p_true: np.ndarray) -> np.ndarray:
    """Whether the ship is on the reference map (a finite value there) at the true positions ``p_true`` [m].

    An unknown truth (NaN: its sample was lost on the bus) counts as on the grid: that fix
    is scored as missing, as before."""
    ref = world.reference
    p = np.asarray(p_true, dtype=float)
    known = np.isfinite(p).all(axis=-1)
    q = np.where(known[:, None], p, 0.0)
    return ~known | (ref.contains(q) & np.isfinite(ref.interp(q)))


def score_run(run: MatcherRun, p_true: np.ndarray, *, score_from: int, success_radius_m: float,
              p_ins: np.ndarray | None = None, on_grid: np.ndarray | None = None, score_on: str = "all") -> dict:
    """Per-seed metrics of one run (errors from matching sample ``score_from`` on).

    A failed fix (a non-finite position, or none: a fix lost on the bus) is never left
    out of the score: it is scored at ``p_ins``, the INS position the vehicle falls back
    to, flagged diverged, and counted in ``failed_fixes``.

    With ``on_grid`` (whether the ship was on the map at each fix) and ``score_on =
    "grid"`` only the fixes on the grid are scored; the fixes from ``score_from`` on
    taken off the grid are counted in ``off_grid_fixes`` and their RMSE is
    ``off_grid_rmse_m`` (None without any), whatever ``score_on``.
    """
    pos = run.positions
    failed = ~np.isfinite(pos).all(axis=-1)
    if p_ins is not None and failed.any():
        pos = np.where(failed[:, None], np.asarray(p_ins, dtype=float), pos)
    n = len(pos)
    sel = scored_mask(n, score_from=score_from, on_grid=on_grid, score_on=score_on)
    off = (np.arange(n) >= score_from) & (~np.asarray(on_grid, dtype=bool) if on_grid is not None else False)
    err_all = horizontal_errors(pos, p_true)
    row = summarize_errors(err_all[sel], success_radius_m=success_radius_m)
    cov = run.covariances[sel]
    if np.isfinite(cov).all() and sel.any():
        row.update(consistency(pos[sel], cov, p_true[sel]))
    steps = run.step_ms[1:] if len(run.step_ms) > 1 else run.step_ms
    row["step_ms_median"] = float(np.nanmedian(steps)) if np.isfinite(steps).any() else float("nan")
    row["step_ms_p95"] = float(np.nanpercentile(steps, 95)) if np.isfinite(steps).any() else float("nan")
    row["diverged_steps"] = int(sum(bool(f.diagnostics.get("diverged", False)) or bad for f, bad in zip(run.fixes, failed)))
    row["failed_fixes"] = int(failed.sum())
    row["no_map_fixes"] = int(sum(bool(f.diagnostics.get("no_map", False)) for f in run.fixes))
    row["scored_fixes"] = int(sel.sum())
    row["off_grid_fixes"] = int(np.count_nonzero(off))
    row["off_grid_rmse_m"] = float(np.sqrt(np.nanmean(err_all[off] ** 2))) if np.any(off) else None
    row["bias"] = run.bias_mode
    biases = [f.diagnostics.get("bias_mgal") for f in run.fixes]
    biases = [float(b) for b in biases if b is not None and np.isfinite(b)]
    row["bias_final_mgal"] = biases[-1] if biases else None
    row["fixes"] = len(run.fixes)
    return row


def assemble_task(world: World, samples: list[MatchingSample], runs: list[MatcherRun], truths: list[np.ndarray],
                  score_from: int | None = None, transitions=None) -> dict:
    """Score matcher runs of one world and add the bound: the task result of :func:`run_task`.

    Parameters
    ----------
    world : World
    samples : list of MatchingSample
        The run's matching samples (for the reference track and the bound).
    runs : list of MatcherRun
    truths : list of ndarray, shape (len(run.fixes), 2)
        True position at each fix of each run [m].
    score_from : int, optional
        First scored matching sample; default the scenario's ``experiment.score_from``.
    transitions : IntervalTransitions, optional
        The bound's interval transitions, composed while the samples arrived
        (:class:`gravnav.experiment.bound.SampleTransitions`); None composes them here.
    """
    from gravnav.experiment.bound import accuracy_bounds

    if score_from is None:
        score_from = world.config.experiment.score_from

    t = np.array([s.t for s in samples])
    rows, tracks = {}, {"t": t, "truth": world.truth_at(t), "ins": np.array([s.p_ins for s in samples])}
    exp = world.config.experiment
    on_grid = on_grid_at(world, tracks["truth"])
    tracks["on_grid"] = on_grid
    for run, p_true in zip(runs, truths):
        rows[run.label] = score_run(run, p_true, score_from=score_from, success_radius_m=exp.success_radius_m,
                                    p_ins=tracks["ins"], on_grid=on_grid_at(world, p_true), score_on=exp.score_on)
        tracks[run.label] = run.positions
        tracks[run.label + ".cov"] = run.covariances
        radius = np.array([f.diagnostics.get("search_radius_m", np.nan) for f in run.fixes], dtype=float)
        if np.isfinite(radius).any():  # the search radius the matcher used (for the suitability figure)
            tracks[run.label + ".search_radius_m"] = radius
    bounds = accuracy_bounds(world, samples, score_from=score_from, per_sample=True,
                             scored=scored_mask(len(samples), score_from=score_from, on_grid=on_grid, score_on=exp.score_on),
                             transitions=transitions)
    tracks["pcrlb"] = bounds.pop("pcrlb_per_sample_m")
    if "pcrlb_gaussian_per_sample_m" in bounds:
        tracks["pcrlb_gaussian"] = bounds.pop("pcrlb_gaussian_per_sample_m")
    misfit = bounds.pop("misfit", None)
    shapes = bounds.pop("misfit_shapes", None)
    return {"scenario": world.config.name, "seed": int(world.seed), "rows": rows, "bounds": bounds, "tracks": tracks,
            "misfit": misfit, "misfit_shapes": shapes}


def run_task(config: ScenarioConfig, seed: int, cases: tuple[Case, ...], score_from: int | None = None):
    """Build the world of ``(config, seed)`` and run every case; returns rows, tracks and the bound."""
    world = build_world(config, seed)
    samples = world.matching_samples()
    p_true = world.truth_at(np.array([s.t for s in samples]))
    runs = [run_case(world, case, samples) for case in cases]
    return assemble_task(world, samples, runs, [p_true] * len(runs), score_from)


def run_tasks(tasks: list[tuple[ScenarioConfig, int, tuple[Case, ...]]], *, workers: int | None = None, progress=None,
              executor: Executor | None = None):
    """Run tasks (in a local process pool, or on ``executor``); results in task order.

    Parameters
    ----------
    tasks : list of (ScenarioConfig, seed, cases)
    workers : int, optional
        Local worker processes when no ``executor`` is given (default: the cores; 1 = in this process).
    progress : callable, optional
        Called with each finished task's result (for a progress bar), in the order they finish.
    executor : concurrent.futures.Executor, optional
        Where to run the tasks, e.g. a Dask cluster's (:func:`gravnav.experiment.executors.open_executor`).
        Each task is deterministic, so the results do not depend on it.
    """
    if executor is not None:
        return _run_on(executor, tasks, progress)
    with open_executor("process", workers=1 if len(tasks) <= 1 else workers) as pool:
        return _run_on(pool, tasks, progress)


def _run_on(executor: Executor | None, tasks, progress) -> list[dict]:
    """Every task on ``executor`` (None: here, one after the other)."""
    if executor is None:
        results = []
        for cfg, seed, cases in tasks:
            results.append(run_task(cfg, seed, cases))
            if progress:
                progress(results[-1])
        return results
    futures = {executor.submit(run_task, cfg, seed, cases): i for i, (cfg, seed, cases) in enumerate(tasks)}
    results: list[dict | None] = [None] * len(tasks)
    for fut in as_completed(futures):
        results[futures[fut]] = fut.result()
        if progress:
            progress(results[futures[fut]])
    return results
