"""The results file and its aggregation over Monte Carlo seeds (ARCHITECTURE.md, results file).

``results.json`` (schema ``gravnav.results/1``)::

    run_id, created, git_revision, preset, description, seeds,
    scenarios: {NAME: {config, pcrlb_rmse_m (first-order misfit), pcrlb_smooth_rmse_m
                       (second-order), pcrlb_gaussian_rmse_m (the misfit's own covariance,
                       Gaussian or the world's gmN process: the simulated world's own bound;
                       None beyond its sample limit),
                       pcrlb_white_rmse_m, pcrlb_rw_rmse_m,
                       pcrlb_estimated_rmse_m and pcrlb_estimated_shape (a cruise, or simulated
                       gravity with experiment.estimated_bound: the bound of the misfit shape
                       the residuals prefer; else None),
                       pcrlb_noise ("truth" | "estimated"), pcrlb_gaussian_kernel ("gaussian", or the
                       "gmN" of a world whose misfit is that process along the track),
                       gradient_rms_mgal_per_km,
                       score_on ("grid" | "all"), misfit_estimated (the misfit model of
                       measured minus map along the true track, seed means; gravnav.misfit),
                       misfit_shapes (a cruise: {preferred, lead, decisive, fits: {SHAPE: the
                       maximum-likelihood datum, sigmas, 1/e length, log-likelihood}, seeds};
                       gravnav.misfit_shape),
                       cruise (a real cruise: grid, spacing, region, records kept and why;
                       gravnav.scenario.cruise.cruise_facts), matchers: {LABEL: ROW},
                       ablation: [STEP]  (when the ablation labels are present)}},
    matchers, pcrlb_rmse_m            (those of the first scenario, for convenience)

ROW holds the seed means of rmse_m, final_m, max_m, p95_m, success_rate, the pooled
step_ms_median / step_ms_p95, nees_mean and inside_95 where a covariance exists,
diverged_runs (runs with any step flagged diverged), failed_fixes (over all seeds: fixes
with a non-finite position or none at all, scored at the INS position and flagged
diverged), fixes (per run), no_map_fixes
(fixes over all seeds at a position where the map has no value, diagnostic
``no_map``: the matcher coasts on the INS there), scored_fixes (per run), off_grid_fixes
(over all seeds: fixes after score_from taken while the ship was off the grid; not scored
when score_on = "grid") and off_grid_rmse_m (their RMSE, seed mean, None without any), bias (the datum-offset handling: none | mean | state,
ALGORITHM.md §9) and bias_final_mgal (the seed mean of the last estimated offset, when
the matcher estimates one), per_seed (one row per seed) and summary (mean, std,
ci95_low, ci95_high per metric). STEP is what one of the paper's modules adds, as
paired per-seed differences (:func:`gravnav.experiment.ablation.module_contributions`).
"""

from __future__ import annotations

import datetime as _dt
import json
import subprocess
import uuid
from pathlib import Path

import numpy as np

from gravnav.experiment.ablation import module_contributions
from gravnav.metrics import monte_carlo_summary

SCHEMA = "gravnav.results/1"
SUMMARIZED = ("rmse_m", "final_m", "max_m", "p95_m", "success_rate")

#: The paper's reported figures (ALGORITHM.md §8), to put beside ours.
PAPER_REFERENCE = {
    "simulation": {"ins": 997.18, "tercom": 515.84, "iccp": 384.92, "pc-mapf-gm": 272.56},
    "strong": {"tercom": 358.63, "iccp": 299.16, "pc-mapf-gm": 214.19},
    "flat": {"tercom": 927.41, "iccp": 731.57, "pc-mapf-gm": 417.22},
    "striped": {"tercom": 813.76, "iccp": 642.98, "pc-mapf-gm": 352.94},
    "lake": {"ins": 1953.3, "tercom": 899.9, "iccp": 772.3, "pc-mapf-gm": 528.2},
    "ablation": {"pf": 412.74, "pf+suit": 342.91, "pf+suit+ms": 309.67, "pc-mapf-gm": 272.56},
}
#: Table 4's success rates and per-step times [s].
PAPER_ABLATION = {
    "pf": (0.611, 0.72), "pf+suit": (0.827, 0.68), "pf+suit+ms": (0.902, 0.96), "pc-mapf-gm": (0.983, 1.14),
}


def paper_reference_for(reference: str, scenario: str) -> dict:
    """The paper's RMSE per matcher label [m] to put beside a scenario of a run with ``reference``."""
    if reference == "scenarios":
        return PAPER_REFERENCE.get(scenario, {})
    if reference == "ablation":
        return PAPER_REFERENCE["ablation"]
    return PAPER_REFERENCE.get(reference, PAPER_REFERENCE["simulation"]) if reference else {}


def git_revision(cwd: Path | None = None) -> str:
    """``git describe --always --dirty`` of the source tree, or "unknown"."""
    try:
        here = cwd or Path(__file__).resolve().parents[2]
        out = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=here, capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def new_run_id() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ") + "-" + uuid.uuid4().hex[:6]


def _json_safe(x):
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not np.isfinite(x) else float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    return x


def aggregate_rows(per_seed: list[dict], step_ms_all: np.ndarray | None = None) -> dict:
    """Seed means plus Monte Carlo summaries of one matcher's per-seed rows."""
    row: dict = {}
    summary = {}
    for key in SUMMARIZED:
        vals = np.array([r[key] for r in per_seed], dtype=float)
        row[key] = float(np.mean(vals))
        summary[key] = monte_carlo_summary(vals)
    for key in ("nees_mean", "inside_95"):
        vals = [r[key] for r in per_seed if key in r and r[key] is not None and np.isfinite(r[key])]
        if vals:
            row[key] = float(np.mean(vals))
    row["step_ms_median"] = float(np.median([r["step_ms_median"] for r in per_seed]))
    row["step_ms_p95"] = float(np.median([r["step_ms_p95"] for r in per_seed]))
    row["diverged_runs"] = int(sum(r["diverged_steps"] > 0 for r in per_seed))
    row["failed_fixes"] = int(sum(r.get("failed_fixes", 0) for r in per_seed))
    row["no_map_fixes"] = int(sum(r.get("no_map_fixes", 0) for r in per_seed))
    row["scored_fixes"] = int(per_seed[0].get("scored_fixes", per_seed[0].get("n", 0)))
    row["off_grid_fixes"] = int(sum(r.get("off_grid_fixes", 0) for r in per_seed))
    off = [r["off_grid_rmse_m"] for r in per_seed if r.get("off_grid_rmse_m") is not None]
    row["off_grid_rmse_m"] = float(np.mean(off)) if off else None
    row["bias"] = per_seed[0].get("bias")
    finals = [r["bias_final_mgal"] for r in per_seed if r.get("bias_final_mgal") is not None]
    row["bias_final_mgal"] = float(np.mean(finals)) if finals else None
    row["fixes"] = int(per_seed[0]["fixes"])
    row["per_seed"] = per_seed
    row["summary"] = summary
    return row


def exact_bound_label(sc: dict) -> str:
    """What the Gaussian ("exact") bound of a results scenario ``sc`` conditions on, for tables and legends."""
    if sc.get("pcrlb_noise") == "estimated":
        return "Gaussian misfit, fitted to the data"
    kernel = sc.get("pcrlb_gaussian_kernel", "gaussian")
    return "Gaussian misfit, the world's own" if kernel == "gaussian" else f"{kernel} misfit along track, the world's own"


def mean_bounds(task_results: list[dict]) -> dict:
    """The seed means of the bound figures of one scenario's task results (labels taken as they are)."""
    if not task_results:
        return {}
    first = task_results[0]["bounds"]
    return {k: v if isinstance(v, str) or v is None else float(np.mean([r["bounds"][k] for r in task_results]))
            for k, v in first.items()}


def mean_misfit(task_results: list[dict]) -> dict | None:
    """The seed means of the misfit estimated in each task (:mod:`gravnav.misfit`), None without any."""
    models = [r["misfit"] for r in task_results if r.get("misfit")]
    if not models:
        return None
    out = {k: (v if isinstance(v, str) else float(np.mean([m[k] for m in models]))) for k, v in models[0].items()}
    out["seeds"] = len(models)
    return out


def mean_shapes(task_results: list[dict]) -> dict | None:
    """The seed means of each misfit shape's fit (:mod:`gravnav.misfit_shape`), the preferred shape by the mean
    log-likelihood; None without any (simulated gravity)."""
    fits = [r["misfit_shapes"] for r in task_results if r.get("misfit_shapes")]
    if not fits:
        return None
    from gravnav.misfit_shape import ShapeFit, ShapeFits

    mean = {k: ShapeFit(**{f: (v if isinstance(v, str) else float(np.mean([x["fits"][k][f] for x in fits])))
                           for f, v in first.items()})
            for k, first in fits[0]["fits"].items()}
    return {**ShapeFits(mean).to_dict(), "seeds": len(fits)}


def build_results(experiment, task_results: list[dict], *, seeds: list[int], run_id: str | None = None) -> dict:
    """Aggregate task results (from :func:`~gravnav.experiment.runner.run_tasks`) into the results dict."""
    scenarios = {}
    for run in experiment.runs:
        name = run.scenario.name
        mine = [r for r in task_results if r["scenario"] == name]
        matchers = {}
        for case in run.cases:
            per_seed = [dict(seed=r["seed"], **r["rows"][case.label]) for r in mine]
            matchers[case.label] = aggregate_rows(per_seed)
            matchers[case.label]["matcher"] = case.name
            matchers[case.label]["options"] = case.options
        bounds = mean_bounds(mine)
        scenarios[name] = {"config": run.scenario.to_dict(), **bounds, "score_on": run.scenario.experiment.score_on,
                           "misfit_estimated": mean_misfit(mine), "misfit_shapes": mean_shapes(mine),
                           "matchers": matchers}
        if run.scenario.trajectory.kind == "track" and run.scenario.gravimeter.source == "track":
            from gravnav.scenario.cruise import cruise_facts

            scenarios[name]["cruise"] = cruise_facts(run.scenario)
        steps = module_contributions(matchers)
        if steps:
            scenarios[name]["ablation"] = steps
    first = next(iter(scenarios.values()))
    res = {
        "schema": SCHEMA,
        "run_id": run_id or new_run_id(),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "git_revision": git_revision(),
        "preset": experiment.name,
        "description": experiment.description,
        "reference": experiment.reference,
        "seeds": list(seeds),
        "scenarios": scenarios,
        "matchers": first["matchers"],
        "pcrlb_rmse_m": first.get("pcrlb_rmse_m"),
    }
    return _json_safe(res)


def write_results(out_dir: Path, results: dict, task_results: list[dict] | None = None) -> Path:
    """Write ``results.json`` (and ``tracks/<scenario>-<seed>.npz`` with every fix) into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "results.json"
    path.write_text(json.dumps(results, indent=2, sort_keys=False) + "\n")
    if task_results:
        tdir = out_dir / "tracks"
        tdir.mkdir(exist_ok=True)
        for r in task_results:
            np.savez_compressed(tdir / f"{r['scenario']}-seed{r['seed']}.npz", **r["tracks"])
    return path
