"""Scoring bus fixes with the library's own functions, as the offline runner does.

The evaluator collects each matcher's :class:`~messages.types.Fix` messages; here
they become the library's ``MatcherRun`` (one entry per matching sample, aligned by
``k``: :func:`matcher_run`) and go through ``assemble_task`` and ``build_results``
(:func:`write_run`), so a bench run and ``gravnav experiment`` score the same way.
:func:`latency_ms` and :func:`outages` describe what the bus did to the fixes.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from gravnav.conventions import ns_to_s, s_to_ns
from messages.types import Fix, RunInfo
from services.runtime.logs import log_event


def latency_ms(fixes: list[Fix]) -> dict:
    """Latency of the fixes [ms], median / p99 / max, from the wall-clock stamps the matcher kept.

    ``latency_ms_*``: end to end, publication of the newest gravity sample in the
    fix to publication of the fix (transport, queueing and the matcher's step);
    ``processing_ms_*``: from the matcher receiving that sample to the fix. At full
    speed the stream is throttled by back-pressure, so the end-to-end figure is
    dominated by messages waiting in the transport buffers; paced at real time x
    N it is the latency a vehicle would see.
    """
    out = {}
    for name, key in (("latency_ms", "bus.gravity_stamp_ns"), ("processing_ms", "bus.gravity_received_ns")):
        lat = [ns_to_s(f.stamp_ns - int(f.diagnostics[key])) * 1e3 for f in fixes if key in f.diagnostics]
        if lat:
            a = np.array(lat)
            out.update({f"{name}_median": float(np.median(a)), f"{name}_p99": float(np.percentile(a, 99)),
                        f"{name}_max": float(a.max())})
    return out


def matcher_run(label: str, fixes: list[Fix], t_samples: np.ndarray, bias_mode: str | None = None):
    """The library's ``MatcherRun`` of a matcher's bus fixes, one entry per matching sample.

    A sample whose fix never arrived gets a NaN position and no covariance (scored
    as a failed fix); a fix with ``k`` beyond the run's samples is ignored.
    """
    from gravnav.experiment.runner import MatcherRun
    from gravnav.matchers.base import Fix as LibFix

    by_k = {f.k: f for f in fixes}
    lib, step_ms = [], []
    for k, t in enumerate(t_samples):
        f = by_k.get(k)
        if f is None:
            lib.append(LibFix(k=k, t=float(t), position=np.full(2, np.nan), covariance=None, matched=False,
                              diagnostics={"missing": True}))
            step_ms.append(np.nan)
            continue
        lib.append(LibFix(k=f.k, t=ns_to_s(f.t_ns), position=np.array(f.position),
                          covariance=None if f.covariance is None else np.array(f.covariance),
                          matched=f.matched, diagnostics=dict(f.diagnostics)))
        step_ms.append(f.compute_ms)
    return MatcherRun(label, lib, np.array(step_ms, dtype=float), bias_mode)


def bias_mode(name: str, options: dict) -> str | None:
    """The bias handling of a registered matcher's config (None for a foreign one)."""
    from gravnav.matchers.registry import available, make_config

    if name not in available():
        return None
    return getattr(make_config(name, options), "bias", None)


def outages(fixes: list[Fix], t_samples) -> list[dict]:
    """Runs of matching samples without a fix: ``{k_first, k_last, t_first_s, t_last_s, samples}`` each."""
    have = {f.k for f in fixes}
    out: list[dict] = []
    for k in range(len(t_samples)):
        if k in have:
            continue
        if out and out[-1]["k_last"] == k - 1:
            out[-1].update(k_last=k, t_last_s=float(t_samples[k]), samples=out[-1]["samples"] + 1)
        else:
            out.append({"k_first": k, "k_last": k, "t_first_s": float(t_samples[k]), "t_last_s": float(t_samples[k]),
                        "samples": 1})
    return out


def write_run(out: Path, info: RunInfo, world, samples, fixes: dict[str, list[Fix]], names: dict[str, str],
              truth: dict[int, np.ndarray], bus: dict, *, figure_executor=None, transitions=None) -> dict:
    """Score every matcher, write results.json, tracks, report and plots into ``out``; return the results.

    Parameters
    ----------
    fixes : dict
        Label -> the matcher's bus fixes (matchers without any are left out).
    names : dict
        Label -> registry name.
    truth : dict
        ``t_ns`` -> true position [m] at the run's matching samples.
    bus : dict
        The ``bus`` section (``bus["matchers"][label]`` has ``message_gaps`` and ``fixes_received``).
    figure_executor : concurrent.futures.Executor, optional
        Draws some of the figures beside this process (``gravnav.plots.EXECUTOR_KINDS``;
        ``services.runtime.figure_process``).
    transitions : IntervalTransitions, optional
        The bound's interval transitions composed as the samples came
        (:class:`gravnav.experiment.bound.SampleTransitions`); None composes them here.
    """
    from gravnav.experiment.plan import Experiment, ExperimentRun
    from gravnav.experiment.results import build_results, write_results
    from gravnav.experiment.runner import Case, assemble_task

    config = world.config
    t_samples = np.array([s.t for s in samples])
    cases, runs, truths = [], [], []
    nan = np.full(2, np.nan)  # a fix whose truth sample was lost is scored as missing
    for label, got in fixes.items():
        if not got:
            continue
        options = dict(config.experiment.matcher_options.get(label, {}))
        run = matcher_run(label, got, t_samples, bias_mode(names[label], options))
        runs.append(run)
        truths.append(np.array([truth.get(s_to_ns(f.t), nan) for f in run.fixes]))
        cases.append(Case(label, names[label], options))
    task = assemble_task(world, samples, runs, truths, transitions=transitions)
    exp = Experiment(name=info.scenario, description=config.description,
                     reference="scenarios" if config.name in ("strong", "flat", "striped") else "simulation",
                     runs=(ExperimentRun(config, tuple(cases)),))
    results = build_results(exp, [task], seeds=[info.seed], run_id=info.run_id)
    results["source"] = "bench"
    results["bus"] = bus
    for label, row in results["matchers"].items():
        row["message_gaps"] = bus["matchers"][label]["message_gaps"]
        row["fixes"] = bus["matchers"][label]["fixes_received"]
        for seed_row in row.get("per_seed", []):
            seed_row["fixes"] = row["fixes"]
    write_results(out, results, [task])
    _write_report(out, results, figure_executor)
    return results


def _write_report(out: Path, results: dict, executor=None) -> None:
    """Figures (with matplotlib), report.md, report.html: a report that cannot be drawn never costs the results."""
    from gravnav.experiment.report import write_run_report

    try:
        write_run_report(out, results, executor=executor)
    except Exception as exc:
        log_event(logging.getLogger("gravnav.services.evaluator"), "report_failed", logging.ERROR, error=repr(exc)[:300])
