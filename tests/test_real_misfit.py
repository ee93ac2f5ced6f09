"""Issue 15: honest cruise runs (grid, scoring, calibration), the estimated misfit, the realistic preset.

Tiers: *exact* (closed-form values, configuration facts) and *statistical* (an
estimator on a long synthetic series with known parameters, tolerances of several
standard errors). The real files come from ../shared/data; a missing one fails.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gravnav.configio import ConfigError
from gravnav.experiment.runner import Case, run_task, score_run, MatcherRun
from gravnav.misfit import estimate_misfit, gaussian_correlation_for
from gravnav.scenario.config import load_scenario
from gravnav.scenario.cruise import calibration_split, navigation_track, resolve_cruise, scenario_track, track_residuals
from gravnav.scenario.world import build_world, reference_maps
from services.cli import main as cli_main
from services.runtime.scenario_args import cruise_overrides

DME28 = "dme28_pacific.m77t"


def ar1_series(rng, n, spacing_m, ell_m, sigma_corr, sigma_white, datum):
    """``datum`` + a first-order Gauss-Markov series (e-folding ``ell_m``) + white noise, at ``spacing_m``."""
    a = math.exp(-spacing_m / ell_m)
    u = rng.normal(size=n) * sigma_corr * math.sqrt(1 - a * a)
    x = np.empty(n)
    x[0] = rng.normal() * sigma_corr
    for i in range(1, n):
        x[i] = a * x[i - 1] + u[i]
    return datum + x + rng.normal(size=n) * sigma_white, np.arange(n) * spacing_m


# ------------------------------------------------------------------ exact tier
def test_misfit_exact_datum_and_sigma():
    r = 3.0 + np.tile([-1.0, 1.0], 50)
    m = estimate_misfit(r, np.arange(100) * 500.0)
    assert m.datum_mgal == pytest.approx(3.0, abs=1e-12) and m.sigma_mgal == pytest.approx(1.0, abs=1e-12)
    assert m.n_used == 100 and m.n_outliers == 0 and m.spacing_m == 500.0
    assert m.correlated_fraction == 0.0  # alternating: no positive correlation at any lag
    assert gaussian_correlation_for(41000.0) == pytest.approx(41000.0 / math.sqrt(2.0))
    with pytest.raises(ValueError, match="at least 3"):
        estimate_misfit([1.0, np.nan, 2.0], [0.0, 1.0, 2.0])


# ------------------------------------------------------------------ statistical tier
def test_misfit_recovers_a_known_gauss_markov_series():
    rng = np.random.default_rng(7)
    r, s = ar1_series(rng, 20000, 100.0, 2000.0, sigma_corr=3.0, sigma_white=1.0, datum=5.0)
    m = estimate_misfit(r, s)
    # standard error of the mean of a GM series: sigma sqrt(2 ell / L) = 0.13 mGal
    assert m.datum_mgal == pytest.approx(5.0, abs=0.5)
    assert m.sigma_mgal == pytest.approx(math.sqrt(10.0), rel=0.06)
    # over seeds 0-7 the estimates spread by ~10% (ell) and ~0.04 (c): tolerances of ~2 spreads
    assert m.correlation_m == pytest.approx(2000.0, rel=0.2)
    assert m.correlated_fraction == pytest.approx(0.9, abs=0.08)
    assert m.sigma_white_mgal == pytest.approx(1.0, rel=0.3)
    # spikes are dropped and counted, and change nothing
    spiked = r.copy()
    spiked[::1000] += 200.0
    ms = estimate_misfit(spiked, s)
    assert ms.n_outliers == 20 and ms.datum_mgal == pytest.approx(m.datum_mgal, abs=0.05)


# ------------------------------------------------------------------ cruises
def test_cruise_uses_the_grid_at_its_own_spacing_and_extent():
    over = cruise_overrides(DME28, "AK_gulf_grav.nc")
    over["trajectory"]["track_slice"] = [345, 420]
    cfg = resolve_cruise(load_scenario("cruise", {**over, "belief": {"calibration_h": 0.0}}))
    assert cfg.map.grid_spacing_m == "native" and cfg.map.region is None  # whole grid, no region wider than it
    ref = reference_maps(cfg.map).finest
    assert ref.dx == pytest.approx(1852.0 * 2 * 1.0, rel=0.02)  # 2 arc-min of latitude, not 5 km
    eigen = resolve_cruise(load_scenario("cruise", {"trajectory": {"track_slice": [345, 420]}}))
    assert eigen.map.region is not None  # a global grid is cut to the track's box
    assert reference_maps(eigen.map).finest.dx == pytest.approx(18520.0, rel=0.02)  # 10 arc-min
    with pytest.raises(ConfigError, match="map.grid_spacing_m"):
        load_scenario("cruise", {"map": {"grid_spacing_m": "coarse"}})


def test_calibration_leg_sets_the_belief_and_is_never_scored():
    raw = load_scenario("cruise-dme28")
    cfg = resolve_cruise(raw)
    full = scenario_track(cfg.trajectory)
    leg, run = calibration_split(full, 4.0)
    assert len(leg) + len(run) == len(full) and leg.t[-1] < 4 * 3600.0 <= full.t[len(leg)]
    ref = reference_maps(cfg.map).finest
    expected = estimate_misfit(*track_residuals(leg, cfg.trajectory, ref), label="calibration")
    assert cfg.belief.datum_mgal == pytest.approx(expected.datum_mgal)
    assert cfg.belief.map_error_sigma_mgal == pytest.approx(expected.sigma_mgal)
    # the run starts after the leg: the world never sees the calibration records
    world = build_world(cfg, 0)
    np.testing.assert_array_equal(world.track.record, run.record)
    assert cfg.trajectory.duration_h == pytest.approx(run.duration_s / 3600.0)
    # the scored track never feeds the belief: a shorter scored part leaves it as it was
    shorter = resolve_cruise(load_scenario("cruise-dme28", {"trajectory": {"track_slice": [345, 420]}}))
    assert shorter.belief == cfg.belief
    assert resolve_cruise(cfg) == cfg  # idempotent
    with pytest.raises(ConfigError, match="belief.calibration_h"):
        resolve_cruise(load_scenario("track-alaska", {"belief": {"calibration_h": 2.0}}))  # simulated gravity


def test_score_on_grid_counts_only_fixes_on_the_grid():
    small = {"map": {"region": [156.0, 160.0, 20.0, 24.0]},
             "trajectory": {"track_slice": [345, 420], "allow_off_map": True}, "belief": {"calibration_h": 0.0}}
    cases = (Case("ins", "ins"),)
    grid = run_task(resolve_cruise(load_scenario("cruise-dme28", small)), 0, cases)
    every = run_task(resolve_cruise(load_scenario("cruise-dme28", {**small, "experiment": {"score_on": "all"}})), 0, cases)
    g, a = grid["rows"]["ins"], every["rows"]["ins"]
    on = grid["tracks"]["on_grid"]
    k = np.arange(on.size) >= 11
    assert 0 < np.count_nonzero(k & ~on) == g["off_grid_fixes"] == a["off_grid_fixes"]
    assert g["scored_fixes"] == np.count_nonzero(k & on) and a["scored_fixes"] == np.count_nonzero(k)
    err = np.linalg.norm(grid["tracks"]["ins"] - grid["tracks"]["truth"], axis=-1)
    assert g["rmse_m"] == pytest.approx(np.sqrt(np.mean(err[k & on] ** 2)))
    assert a["rmse_m"] == pytest.approx(np.sqrt(np.mean(err[k] ** 2)))
    assert g["off_grid_rmse_m"] == pytest.approx(np.sqrt(np.mean(err[k & ~on] ** 2)))
    assert grid["bounds"]["pcrlb_noise"] == "estimated" and grid["misfit"]["n_used"] > 10
    with pytest.raises(ConfigError, match="experiment.score_on"):
        load_scenario("cruise", {"experiment": {"score_on": "sea"}})


def test_score_run_without_a_grid_mask_is_unchanged():
    pos = np.array([[0.0, 0.0], [3.0, 4.0], [6.0, 8.0]])
    from gravnav.matchers.base import Fix

    run = MatcherRun("x", [Fix(k=i, t=float(i), position=p, covariance=None, matched=True) for i, p in enumerate(pos)],
                     np.zeros(3))
    row = score_run(run, np.zeros((3, 2)), score_from=1, success_radius_m=500.0)
    assert row["rmse_m"] == pytest.approx(math.sqrt((25 + 100) / 2)) and row["off_grid_fixes"] == 0
    assert row["scored_fixes"] == 2 and row["off_grid_rmse_m"] is None


def test_a_cruise_bound_reads_the_grid_smoothly_while_the_matchers_read_it_bilinearly():
    """The ship measured a smooth field: the estimated misfit and the bound's gradient come from a bicubic read."""
    from gravnav.experiment.bound import bound_inputs, sample_misfit

    world = build_world(resolve_cruise(load_scenario("cruise-dme28", {"trajectory": {"track_slice": [345, 420]},
                                                                      "belief": {"calibration_h": 0.0}})), 0)
    assert world.reference.method == "bilinear"  # what the matchers read
    samples = world.matching_samples()
    p_true, grad, _, dist = bound_inputs(world, samples)
    np.testing.assert_array_equal(grad, world.reference.gradient(p_true, "bicubic"))
    r = np.array([s.z for s in samples]) - world.reference.interp(p_true, "bicubic")
    assert sample_misfit(world, samples, p_true, dist) == estimate_misfit(r, dist, label="estimated")
    assert not np.allclose(grad, world.reference.gradient(p_true, "bilinear"))


# ------------------------------------------------------------------ realistic
@pytest.mark.parametrize("name", ["realistic-alaska", "realistic-tasman"])
def test_realistic_preset_builds_and_is_deterministic_per_seed(name):
    cfg = load_scenario(name, {"trajectory": {"track_slice": [3480, 3560] if name.endswith("alaska") else [588, 620]}})
    a, b, c = build_world(cfg, 3), build_world(cfg, 3), build_world(cfg, 4)
    np.testing.assert_array_equal(a.z, b.z)
    np.testing.assert_array_equal(a.truth.values, b.truth.values)
    assert not np.array_equal(a.truth.values, c.truth.values)
    err = a.truth.values - a.reference.values
    assert np.mean(err) == pytest.approx(1.3, abs=1e-9) and np.std(err) == pytest.approx(6.2, rel=1e-9)
    assert a.config.belief.map_error_sigma_mgal == 6.2 and a.config.belief.datum_mgal == 0.0


# ------------------------------------------------------------------ CLI
def test_scenario_show_takes_track_and_map(capsys):
    code = cli_main(["scenario", "show", "--track", DME28, "--map", "earth-gravity-10arcmin.nc",
                     "--set", "trajectory.track_slice=[345,400]"])
    out = capsys.readouterr().out
    assert code == 0
    assert "at its own spacing" in out and "calibration the first 2 h" in out and "ship - map along" in out
    # another track for a preset with its own slice: the slice is not kept
    code = cli_main(["scenario", "show", "cruise-dme28", "--set", "trajectory.track=c2308.txt", "--config-only"])
    printed = capsys.readouterr().out
    assert code == 0
    cfg = json.loads(printed)
    assert cfg["trajectory"]["track"] == "c2308.txt" and cfg["trajectory"]["track_slice"] is None
    assert cfg["map"]["region"] == [156.0, 166.0, 19.0, 24.5]  # same grid: its region stays
    assert navigation_track(load_scenario("cruise", {"trajectory": {"track": "c2308.txt"}})).record[0] > 0
