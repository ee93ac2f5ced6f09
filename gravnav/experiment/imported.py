"""Score an outside matcher's fixes against a run, as a built-in matcher of that run is scored.

The fixes (one position per matching sample of one scenario and seed of a run
folder, e.g. computed by another tool from ``gravnav export``) become one more
matcher row: :func:`score_outside_fixes` scores them with the run's own
:func:`~gravnav.experiment.runner.score_run` on the rebuilt (and checked) world, beside
the run's matchers for that seed, and :func:`write_scored_run` writes a run folder
with ``results.json``, the tracks, ``report.md`` / ``report.html`` and the plots, so
the outside matcher appears in every table and figure like the others.
"""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path

import numpy as np

from gravnav.experiment.results import aggregate_rows, new_run_id
from gravnav.experiment.run_folder import RunFolder
from gravnav.experiment.runner import MatcherRun, on_grid_at, score_run, scored_mask
from gravnav.matchers.base import Fix


def _row_for_seed(row: dict, seed: int) -> dict:
    """A matcher's results row narrowed to one seed (re-aggregated from its per-seed row)."""
    per = [{k: (np.nan if v is None else v) for k, v in p.items()} for p in row["per_seed"] if int(p["seed"]) == seed]
    if not per:
        raise ValueError(f"results.json: matcher row has no per-seed row for seed {seed}")
    out = aggregate_rows(per)
    out.update(matcher=row.get("matcher"), options=row.get("options", {}))
    return out


def score_outside_fixes(run: RunFolder, xy: np.ndarray, label: str, *, source: str = "") -> tuple[dict, dict]:
    """The run narrowed to its scenario and seed, with the outside fixes as matcher ``label``.

    Parameters
    ----------
    run : RunFolder
        The run and the chosen (scenario, seed).
    xy : ndarray, shape (K, 2)
        The outside matcher's position at every matching sample [m] (NaN = no fix).
    label : str
        Its row name; must not be a matcher of the run already.
    source : str
        Where the fixes came from (recorded in ``results["imported"]``).

    Returns
    -------
    results : dict
        A ``results.json`` of this one scenario and seed.
    tracks : dict of ndarray
        The run's recorded tracks plus ``label`` (and ``label.cov``, NaN).

    Raises
    ------
    ValueError
        A label already in the run, or fixes of the wrong shape.
    RunMismatch
        The rebuilt world is not the one the run recorded.
    """
    from gravnav.experiment.bound import accuracy_bounds
    from gravnav.experiment.results import _json_safe

    if not label or label in run.scenario_results["matchers"]:
        raise ValueError(f"--label: {label!r} is {'empty' if not label else 'already a matcher of the run'}; choose another")
    world, samples = run.rebuild()
    k = len(samples)
    xy = np.asarray(xy, dtype=np.float64)
    if xy.shape != (k, 2):
        raise ValueError(f"FILE: the run ({run.scenario}, seed {run.seed}) has {k} matching samples: the fixes "
                         f"must have shape ({k}, 2), got {xy.shape}")
    cfg = world.config
    fixes = [Fix(k=i, t=float(s.t), position=xy[i], covariance=None, matched=True) for i, s in enumerate(samples)]
    p_true = world.truth_at(np.array([s.t for s in samples]))
    on_grid = on_grid_at(world, p_true)
    row = score_run(MatcherRun(label, fixes, np.full(k, np.nan)), p_true, score_from=cfg.experiment.score_from,
                    success_radius_m=cfg.experiment.success_radius_m, on_grid=on_grid, score_on=cfg.experiment.score_on)
    matchers = {name: _row_for_seed(r, run.seed) for name, r in run.scenario_results["matchers"].items()}
    matchers[label] = aggregate_rows([dict(seed=run.seed, **row)])
    digest = hashlib.sha256(xy.tobytes()).hexdigest()
    matchers[label].update(matcher="imported", options={"source": source, "sha256": digest})
    bounds = accuracy_bounds(world, samples, score_from=cfg.experiment.score_from,
                             scored=scored_mask(k, score_from=cfg.experiment.score_from, on_grid=on_grid,
                                                score_on=cfg.experiment.score_on))
    bounds.pop("misfit", None)
    bounds.pop("misfit_shapes", None)
    scenario = {k2: v for k2, v in copy.deepcopy(run.scenario_results).items() if k2 != "matchers"}
    scenario.update(bounds, matchers=matchers)
    results = {k2: v for k2, v in run.results.items() if k2 not in ("scenarios", "matchers", "bus")}
    results.update(run_id=new_run_id(), seeds=[run.seed], scenarios={run.scenario: scenario}, matchers=matchers,
                   pcrlb_rmse_m=bounds.get("pcrlb_rmse_m"),
                   imported={"label": label, "source": source, "sha256": digest, "from_run": str(run.path),
                             "from_run_id": run.results.get("run_id"), "scenario": run.scenario, "seed": run.seed})
    tracks = dict(run.tracks)
    tracks[label] = xy
    tracks[label + ".cov"] = np.full((k, 2, 2), np.nan)
    return _json_safe(results), tracks


def write_scored_run(out: Path, results: dict, tracks: dict) -> Path:
    """Write ``results.json``, the tracks, the report and the plots of a scored run into ``out``."""
    from gravnav.experiment.report import write_run_report
    from gravnav.experiment.results import write_results

    (scenario,) = results["scenarios"]
    (seed,) = results["seeds"]
    path = write_results(Path(out), results, [{"scenario": scenario, "seed": seed, "tracks": tracks}])
    write_run_report(Path(out), results)
    return path
