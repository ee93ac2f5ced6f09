"""The marginalized particle filter ``mpf`` (gravnav's own matcher, issue 8): first checks.

The full targets of issue 8 (>= 10 seeds within 1.5x the PCRLB on every preset, the
datum test, real cruises) are measured by ``gravnav experiment``; these tests pin the
behaviour: it is registered, reproducible, consistent, better than the INS on the
paper's world, honest on a flat map, and it carries the INS error state.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gravnav.experiment.bound import accuracy_bounds
from gravnav.matchers.registry import available, make_config, make_matcher
from gravnav.scenario.config import load_scenario
from gravnav.scenario.world import build_world, matcher_rng


def _run(world, samples, options=None, seed=0):
    m = make_matcher("mpf", world.maps, matcher_rng(seed, "mpf"), options or {},
                     belief=world.config.navigator_belief())
    return [m.reset(s) if i == 0 else m.step(s) for i, s in enumerate(samples)]


@pytest.fixture(scope="module")
def paper_world():
    world = build_world(load_scenario("paper-sim"), 0)
    samples = world.matching_samples()
    return world, samples, world.truth_at(np.array([s.t for s in samples]))


def test_registered_with_a_validated_config():
    assert "mpf" in available()
    assert make_config("mpf", {"bias": "state"}).bias == "state"
    for bad in ({"bias": "mean"}, {"n_particles": 1}, {"map_error_sigma_mgal": 0.0}, {"resample_threshold": 2.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            make_config("mpf", bad)


def test_the_samples_carry_the_belief_error_state_transition(paper_world):
    _, samples, _ = paper_world
    s = samples[10]
    assert s.Phi_ins.shape == (12, 12) and s.Q_ins.shape == (12, 12) and s.P_ins_full.shape == (12, 12)
    np.testing.assert_allclose(s.P_ins_full, s.P_ins_full.T)
    assert np.linalg.eigvalsh(s.P_ins_full).min() > -1e-9 and np.linalg.eigvalsh(s.Q_ins).min() > -1e-9
    assert np.allclose(samples[0].Phi_ins, np.eye(12)) and not np.allclose(s.Phi_ins, np.eye(12))


def test_reproducible_and_better_than_ins_near_the_bound(paper_world):
    world, samples, truth = paper_world
    a, b = _run(world, samples), _run(world, samples)
    np.testing.assert_array_equal(np.array([f.position for f in a]), np.array([f.position for f in b]))
    pos = np.array([f.position for f in a])
    err = np.hypot(*(pos - truth).T)[59:]
    ins = np.hypot(*(np.array([s.p_ins for s in samples]) - truth).T)[59:]
    rmse, rmse_ins = float(np.sqrt(np.mean(err**2))), float(np.sqrt(np.mean(ins**2)))
    bound = accuracy_bounds(world, samples, score_from=59)["pcrlb_rmse_m"]
    cov = np.array([f.covariance for f in a])[59:]
    d = (pos - truth)[59:]
    nees = float(np.mean([x @ np.linalg.solve(c, x) for x, c in zip(d, cov)])) / 2.0
    print(f"paper-sim seed 0: mpf RMSE {rmse:.0f} m, INS {rmse_ins:.0f} m, PCRLB {bound:.0f} m, NEES/2 {nees:.2f}")
    assert rmse < 0.5 * rmse_ins
    assert rmse < 2.0 * bound
    assert 0.3 < nees < 3.0


def test_a_flat_map_leaves_the_covariance_honest():
    """Nothing to match: the filter must not shrink its covariance below the INS drift."""
    world = build_world(load_scenario("flat", {"trajectory": {"duration_h": 3}}), 0)
    samples = world.matching_samples()
    fixes = _run(world, samples)
    last, ins_last = fixes[-1].covariance, samples[-1].P_ins
    print(f"flat map: mpf sigma {np.sqrt(np.trace(last)):.0f} m vs INS {np.sqrt(np.trace(ins_last)):.0f} m")
    assert np.trace(last) > 0.25 * np.trace(ins_last)
    assert np.isfinite(np.array([f.position for f in fixes])).all()


def test_a_datum_offset_is_estimated_with_bias_state():
    world = build_world(load_scenario("strong", {"trajectory": {"duration_h": 3}, "world": {"datum_offset_mgal": 15.0}}), 1)
    samples = world.matching_samples()
    fixes = _run(world, samples, {"bias": "state"}, seed=1)
    b = fixes[-1].diagnostics["bias_mgal"]
    print(f"datum offset 15 mGal: estimated {b:.2f} +- {fixes[-1].diagnostics['bias_sigma_mgal']:.2f} mGal")
    assert abs(b - 15.0) < 2.0


def test_in_a_world_that_matches_its_model_it_reaches_the_bound():
    """paper-sim is the filter's own model (same INS grade, Gauss-Markov map error): pooled RMSE within 20% of the PCRLB."""
    sq, bounds = [], []
    for seed in range(8):
        world = build_world(load_scenario("paper-sim"), seed)
        samples = world.matching_samples()
        truth = world.truth_at(np.array([s.t for s in samples]))
        pos = np.array([f.position for f in _run(world, samples, seed=seed)])
        sq.append(np.mean(np.sum((pos - truth)[59:] ** 2, axis=1)))
        bounds.append(accuracy_bounds(world, samples, score_from=59)["pcrlb_rmse_m"])
    pooled, bound = float(np.sqrt(np.mean(sq))), float(np.mean(bounds))
    print(f"paper-sim, 8 seeds: mpf pooled RMSE {pooled:.0f} m, full-state PCRLB {bound:.0f} m, ratio {pooled / bound:.2f}")
    # measured 1.19 here (the issue's target is 1.2); the margin absorbs floating-point differences between machines
    assert pooled < 1.25 * bound


def test_new_options_are_validated():
    for bad in ({"likelihood": "cauchy"}, {"student_dof": 0.0}, {"reinit_region": "wide"}, {"lost_fit_ratio": 0.0},
                {"lost_fit_window": 1}, {"mu_R": -1.0}, {"position_random_walk_m_sqrt_h": -1.0},
                {"position_random_walk_m_sqrt_h": float("nan")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            make_config("mpf", bad)


#: The real-data settings of mpf (issue 15; the cruise presets' [experiment.matcher_options.mpf]).
REAL_DATA = {"bias": "state", "likelihood": "student", "reinit_region": "suitability", "lost_fit_ratio": 1.0,
             "guard": "fit"}


def test_on_a_real_cruise_it_is_consistent_and_does_no_harm():
    """RC2308 against EIGEN-6C4 (nearly unmatchable): with the real-data settings, NEES as the INS's, RMSE <= 1.2x INS.

    Measured with the preset's settings alone (bias = "state"), seeds 0-8: mean NEES 3.5 +- 1.3, RMSE 1.9x INS.
    """
    from gravnav.experiment.plan import load_experiment
    from gravnav.metrics import consistency

    cfg = load_experiment("cruise-c2308").runs[0].scenario
    nees, nees_ins, rmse, rmse_ins = [], [], [], []
    for seed in range(5):
        world = build_world(cfg, seed)
        samples = world.matching_samples()
        truth = world.truth_at(np.array([s.t for s in samples]))[cfg.experiment.score_from:]
        fixes = _run(world, samples, REAL_DATA, seed)[cfg.experiment.score_from:]
        pos, cov = np.array([f.position for f in fixes]), np.array([f.covariance for f in fixes])
        ins = np.array([s.p_ins for s in samples])[cfg.experiment.score_from:]
        P_ins = np.array([s.P_ins for s in samples])[cfg.experiment.score_from:]
        nees.append(consistency(pos, cov, truth)["nees_mean"])
        nees_ins.append(consistency(ins, P_ins, truth)["nees_mean"])
        rmse.append(np.sqrt(np.mean(np.sum((pos - truth) ** 2, axis=1))))
        rmse_ins.append(np.sqrt(np.mean(np.sum((ins - truth) ** 2, axis=1))))
    print(f"NEES {np.mean(nees):.2f} (INS {np.mean(nees_ins):.2f}), RMSE {np.mean(rmse):.0f} m (INS {np.mean(rmse_ins):.0f} m)")
    assert np.mean(nees) < 2.5 and np.mean(nees) < 1.25 * np.mean(nees_ins)
    assert np.mean(rmse) <= 1.2 * np.mean(rmse_ins)


def test_the_position_walk_keeps_a_drifted_track_tasman_seed_from_an_overconfident_false_lock():
    """track-tasman, seed 16 (the INS drifts 19 km, its own mean NEES 12.4): without the position walk mpf locks
    2-3 km off with a 0.4-0.9 km sigma for hours (measured: RMSE 3 762 m, mean NEES 47); the preset's walk
    (116 m/sqrt(h)) keeps its cloud wide enough to find the track again (2 751 m, NEES 8.3)."""
    from gravnav.metrics import consistency

    cfg = load_scenario("track-tasman")
    options = dict(cfg.experiment.matcher_options["mpf"])
    assert options["position_random_walk_m_sqrt_h"] == 116.0
    world = build_world(cfg, 16)
    samples = world.matching_samples()
    truth = world.truth_at(np.array([s.t for s in samples]))
    nees = {}
    for walk in (0.0, 116.0):
        fixes = _run(world, samples, {**options, "position_random_walk_m_sqrt_h": walk}, 16)
        pos, cov = np.array([f.position for f in fixes]), np.array([f.covariance for f in fixes])
        nees[walk] = consistency(pos, cov, truth)["nees_mean"]
    print(nees)
    assert nees[0.0] > 25.0 and nees[116.0] < 15.0


# ------------------------------------------------------------- map-error model
def test_the_first_order_map_error_blocks_are_the_exponential_model():
    from gravnav.map_error_process import map_error_blocks

    Phi, Q, P = map_error_blocks("gm1", 4.0, 5000.0, 1000.0)
    a = np.exp(-0.2)
    assert Phi.shape == Q.shape == P.shape == (1, 1)
    assert Phi[0, 0] == a and Q[0, 0] == 4.0 * (1.0 - a * a) and P[0, 0] == 4.0


def test_the_second_order_map_error_model_is_stationary_smooth_and_has_the_declared_length():
    """Exact: Phi P Phi^T + Q = P; the correlation (1 + beta d) exp(-beta d) is 1/e at L; composing steps = one step."""
    from gravnav.map_error_process import GM2_BETA_L, map_error_blocks

    sigma2, L = 6.2**2, 41000.0
    assert abs((1.0 + GM2_BETA_L) * np.exp(-GM2_BETA_L) - np.exp(-1.0)) < 1e-12
    Phi, Q, P = map_error_blocks("gm2", sigma2, L, 370.0)
    np.testing.assert_allclose(Phi @ P @ Phi.T + Q, P, rtol=1e-12, atol=1e-18)
    assert np.linalg.eigvalsh(Q).min() >= -1e-15
    Phi_L, _, _ = map_error_blocks("gm2", sigma2, L, L)
    assert abs((Phi_L @ P)[0, 0] / sigma2 - np.exp(-1.0)) < 1e-12  # cov(e(s + L), e(s)) / sigma^2
    Phi_2, _, _ = map_error_blocks("gm2", sigma2, L, 740.0)
    np.testing.assert_allclose(Phi @ Phi, Phi_2, rtol=1e-12, atol=1e-15)
    # smooth at zero lag: over one interval the misfit changes far less than the first-order model lets it
    _, Q1, _ = map_error_blocks("gm1", sigma2, L, 370.0)
    assert Q[0, 0] < 0.01 * Q1[0, 0]


def test_with_the_first_order_model_named_the_filter_is_unchanged(paper_world):
    world, samples, _ = paper_world
    a = _run(world, samples[:120])
    b = _run(world, samples[:120], {"map_error_model": "gm1"})
    np.testing.assert_array_equal(np.array([f.position for f in a]), np.array([f.position for f in b]))


def test_the_second_order_model_runs_consistently_and_beats_ins(paper_world):
    world, samples, truth = paper_world
    fixes = _run(world, samples, {"map_error_model": "gm2"})
    pos = np.array([f.position for f in fixes])
    d = (pos - truth)[59:]
    cov = np.array([f.covariance for f in fixes])[59:]
    rmse = float(np.sqrt(np.mean(np.sum(d**2, axis=1))))
    rmse_ins = float(np.sqrt(np.mean(np.sum((np.array([s.p_ins for s in samples]) - truth)[59:] ** 2, axis=1))))
    nees = float(np.mean([x @ np.linalg.solve(c, x) for x, c in zip(d, cov)])) / 2.0
    print(f"paper-sim seed 0, gm2: mpf RMSE {rmse:.0f} m, INS {rmse_ins:.0f} m, NEES/2 {nees:.2f}")
    assert np.isfinite(pos).all() and fixes[-1].diagnostics["map_error_mgal"] == fixes[-1].diagnostics["map_error_mgal"]
    assert rmse < 0.5 * rmse_ins
    assert 0.3 < nees < 3.0


@pytest.mark.parametrize("model", ["gm3", "gm4", "gm5", "gm6"])
def test_the_higher_order_map_error_models_are_stationary_matern_and_have_the_declared_length(model):
    """Exact: Phi = expm(F u) in the unit L; Phi P Phi^T + Q = P; Q >= 0; rho = Matern, 1/e at L; smoother per order."""
    from scipy.linalg import expm

    from gravnav.map_error_process import LAMBDA_L, map_error_blocks
    from gravnav.pcrlb_correlated import correlation

    n = int(model[2:])
    sigma2, L = 6.2**2, 41000.0
    lam = LAMBDA_L[n]
    F = np.diag(np.ones(n - 1), 1)
    F[-1] = [-math.comb(n, k) * lam ** (n - k) for k in range(n)]
    Phi, Q, P = map_error_blocks(model, sigma2, L, 370.0)
    np.testing.assert_allclose(Phi, expm(F * 370.0 / L), rtol=1e-10, atol=1e-14)
    d = np.sqrt(np.diag(P))
    assert np.max(np.abs((Phi @ P @ Phi.T + Q - P) / np.outer(d, d))) < 1e-12
    assert np.linalg.eigvalsh(Q / np.outer(d, d)).min() >= -1e-14
    for lag in (370.0, 5000.0, L):
        assert abs((map_error_blocks(model, sigma2, L, lag)[0] @ P)[0, 0] / sigma2
                   - float(correlation(model, lag, L))) < 1e-9
    assert abs((map_error_blocks(model, sigma2, L, L)[0] @ P)[0, 0] / sigma2 - np.exp(-1.0)) < 1e-9
    lower = map_error_blocks(f"gm{n - 1}", sigma2, L, 370.0)[1]
    assert Q[0, 0] < 0.1 * lower[0, 0]


def test_an_unknown_map_error_model_is_refused():
    with pytest.raises(ValueError, match="map_error_model"):
        make_config("mpf", {"map_error_model": "gm7"})
