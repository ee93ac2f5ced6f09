"""Offline experiments: reproducible to the bit, results.json schema, report, honest bounds."""

import json

import numpy as np
import pytest

from gravnav.experiment.plan import load_experiment
from gravnav.experiment.runner import Case, run_case, run_task
from gravnav.matchers.registry import available
from gravnav.scenario.config import load_scenario
from gravnav.scenario.world import build_world
from services.cli import run_experiment

SHORT = {"trajectory": {"duration_h": 1.25}}
ALL = ("ins", "tercom", "iccp", "sitan", "pf", "pf+suit", "pf+suit+ms", "pc-mapf-gm")


def test_every_paper_matcher_is_registered():
    assert set(ALL) <= set(available())


@pytest.fixture(scope="module")
def short_world():
    cfg = load_scenario("paper-sim", SHORT)
    w = build_world(cfg, 7)
    return w, w.matching_samples()


@pytest.mark.parametrize("name", ALL)
def test_offline_run_is_reproducible_to_the_bit(short_world, name):
    world, samples = short_world
    a = run_case(world, Case(name, name), samples)
    b = run_case(build_world(world.config, 7), Case(name, name), build_world(world.config, 7).matching_samples())
    pa, pb = a.positions, b.positions
    assert pa.shape == (len(samples), 2) and np.isfinite(pa).all()
    assert pa.tobytes() == pb.tobytes()
    ca, cb = a.covariances, b.covariances
    assert np.array_equal(ca, cb, equal_nan=True)
    assert [f.diagnostics for f in a.fixes] == [f.diagnostics for f in b.fixes] or name in ("ins",)


def test_particle_filters_depend_on_the_seed(short_world):
    world, samples = short_world
    a = run_case(world, Case("pf", "pf"), samples).positions
    other = build_world(world.config, 8)
    b = run_case(other, Case("pf", "pf"), other.matching_samples()).positions
    assert not np.array_equal(a, b)


def test_run_task_scores_rows_and_bounds():
    cfg = load_scenario("strong", SHORT)
    r = run_task(cfg, 0, (Case("ins", "ins"), Case("sitan", "sitan")))
    for label in ("ins", "sitan"):
        row = r["rows"][label]
        assert row["rmse_m"] > 0 and row["max_m"] >= row["p95_m"] >= 0 and 0 <= row["success_rate"] <= 1
        assert row["fixes"] == 76
    # the INS-only error is at least the full-state bound's (a bound must bound)
    b = r["bounds"]
    assert 0 < b["pcrlb_rmse_m"] < r["rows"]["ins"]["rmse_m"]
    assert 0 < b["pcrlb_white_rmse_m"] < r["rows"]["ins"]["rmse_m"]
    # the simulated world's own bound (Gaussian-correlated map error) is below both Markov stand-ins
    assert 0 < b["pcrlb_gaussian_rmse_m"] < b["pcrlb_smooth_rmse_m"] < b["pcrlb_rmse_m"]
    assert len(r["tracks"]["pcrlb"]) == 76


def test_presets_resolve_to_the_papers_rows():
    abl = load_experiment("ablation")
    assert [c.label for c in abl.runs[0].cases] == ["ins", "pf", "pf+suit", "pf+suit+ms", "pc-mapf-gm"]
    sc = load_experiment("scenarios")
    assert [r.scenario.name for r in sc.runs] == ["strong", "flat", "striped", "mismatch"]
    mm = sc.runs[-1].scenario  # the world's map error is twice the declared one, and twice as long
    assert (mm.world.map_error_sigma_mgal, mm.world.map_error_correlation_m) == (2.0, 10000.0)
    assert (mm.belief.map_error_sigma_mgal, mm.belief.map_error_correlation_m) == (1.0, 5000.0)
    sens = load_experiment("sensitivity")
    labels = [c.label for c in sens.runs[0].cases]
    assert "pc-mapf-gm[eta=0.7]" in labels and "pc-mapf-gm[beta=adaptive]" in labels
    case = next(c for c in sens.runs[0].cases if c.label == "pc-mapf-gm[lambda_p=0]")
    assert case.options == {"lambda_p": 0.0}
    # both readings of the roughening side by side (ALGORITHM.md §5 step 6, revision 2)
    first = next(c for c in sens.runs[0].cases if c.label == "pf[first reading: 0.5 cell, current position]")
    assert first.name == "pf"
    assert first.options == {"roughening": "cells", "roughening_sigma0_cells": 0.5, "jitter_history": False}
    assert "pf" in labels and "pc-mapf-gm" in labels


def test_experiment_writes_results_and_report(tmp_path):
    out = tmp_path / "run"
    res = run_experiment("strong", seeds=2, seed0=0, out=out, matchers=["ins", "tercom"], overrides=SHORT,
                         workers=2, quiet=True)
    data = json.loads((out / "results.json").read_text())
    assert data == json.loads(json.dumps(res))
    assert data["schema"] == "gravnav.results/1" and data["seeds"] == [0, 1]
    row = data["matchers"]["tercom"]
    for key in ("rmse_m", "final_m", "max_m", "p95_m", "success_rate", "step_ms_median", "step_ms_p95",
                "diverged_runs", "per_seed", "summary"):
        assert key in row
    assert len(row["per_seed"]) == 2 and row["rmse_m"] == pytest.approx(np.mean([r["rmse_m"] for r in row["per_seed"]]))
    s = row["summary"]["rmse_m"]
    assert s["ci95_low"] <= s["mean"] <= s["ci95_high"]
    assert data["pcrlb_rmse_m"] > 0 and data["scenarios"]["strong"]["config"]["trajectory"]["duration_h"] == 1.25
    report = (out / "report.md").read_text()
    assert "tercom" in report and "PCRLB" in report and "358.63" in report  # the paper's Table 5 figure
    assert (out / "tracks" / "strong-seed0.npz").exists()
    # the pool does not change results
    res1 = run_experiment("strong", seeds=2, seed0=0, out=tmp_path / "run1", matchers=["ins", "tercom"],
                          overrides=SHORT, workers=1, quiet=True)
    assert res1["matchers"]["tercom"]["per_seed"][1]["rmse_m"] == row["per_seed"][1]["rmse_m"]


def test_the_gaussian_bound_is_skipped_beyond_its_sample_limit(monkeypatch):
    """Its memory grows as K^2: a run with more matching samples than the limit reports None, the others as usual."""
    import gravnav.experiment.bound as bound

    monkeypatch.setattr(bound, "MAX_SAMPLES", 50)
    r = run_task(load_scenario("strong", SHORT), 0, (Case("ins", "ins"),))
    assert r["bounds"]["pcrlb_gaussian_rmse_m"] is None and r["bounds"]["pcrlb_rmse_m"] > 0
