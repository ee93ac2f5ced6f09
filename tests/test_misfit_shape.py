"""The misfit's covariance shape fitted by maximum likelihood (gravnav.misfit_shape), and the cruise bound it feeds.

Tiers: *exact* (the log-likelihood against scipy's multivariate normal, the GLS datum,
errors), *statistical* (series drawn from a known shape with a fixed seed: the fit
recovers it and prefers it; a white series decides nothing) and *real data* (RC2308:
each bound shape with its own parameters, the estimated bound the preferred shape's).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from gravnav.misfit import estimate_misfit
from gravnav.misfit_shape import (
    DECISIVE_LOG_LIKELIHOOD,
    SHAPES,
    _Lags,
    _negative_log_likelihood,
    fit_misfit_shape,
    fit_misfit_shapes,
)
from gravnav.pcrlb_correlated import correlation


def gp_series(rng, kernel, n, spacing_m, length_m, sigma_c, sigma_w, datum):
    """``datum`` + a Gaussian process of shape ``kernel`` (1/e at ``length_m``) + white noise, at ``spacing_m``."""
    s = np.arange(n) * spacing_m
    C = sigma_c**2 * correlation(kernel, s[:, None] - s[None, :], length_m) + sigma_w**2 * np.eye(n)
    return datum + np.linalg.cholesky(C) @ rng.normal(size=n), s


# ------------------------------------------------------------------ exact tier
@pytest.mark.parametrize("kernel", SHAPES)
def test_log_likelihood_is_the_multivariate_normal_at_the_gls_datum(kernel):
    rng = np.random.default_rng(1)
    s = np.sort(rng.uniform(0, 20e3, 7))
    r = rng.normal(size=7) * 2.0 + 4.0
    sigma_c, length, sigma_w = 1.7, 4e3, 0.4
    C = sigma_c**2 * correlation(kernel, s[:, None] - s[None, :], length) + sigma_w**2 * np.eye(7)
    nll, b = _negative_log_likelihood(np.log([sigma_c, length, sigma_w]), r, _Lags(s), kernel)
    ci = np.linalg.inv(C)
    assert b == pytest.approx(ci.sum(axis=0) @ r / ci.sum(), rel=1e-12)
    assert -nll == pytest.approx(scipy.stats.multivariate_normal(mean=np.full(7, b), cov=C).logpdf(r), rel=1e-10)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="kernel"):
        fit_misfit_shape(np.arange(5.0), np.arange(5.0), "matern")
    with pytest.raises(ValueError, match="at least 3"):
        fit_misfit_shape([1.0, np.nan, 2.0], [0.0, 1.0, 2.0], "gm1")
    with pytest.raises(ValueError, match="non-decreasing"):
        fit_misfit_shape([1.0, 2.0, 3.0, 4.0], [0.0, 2.0, 1.0, 3.0], "gm1")


def test_the_same_series_is_fitted_once_per_process():
    rng = np.random.default_rng(3)
    r, s = gp_series(rng, "gm1", 60, 500.0, 3e3, 2.0, 0.3, 1.0)
    assert fit_misfit_shapes(r, s) is fit_misfit_shapes(r.copy(), s.copy())


# ------------------------------------------------------------------ statistical tier
@pytest.mark.parametrize("kernel", ["gm1", "gaussian"])
def test_a_known_shape_is_recovered_and_preferred(kernel):
    """300 records 500 m apart over 30 lengths of 5 km: the fit finds the drawn parameters and prefers the shape;
    the opposite shape (rough against smooth at zero lag) is decisively worse. Neighbouring orders need not be
    told apart: a second-order process plus white noise imitates a first-order one (seeds 11-13: gm1 leads gm2
    by 0.9-3.8, gaussian leads gm3 by 1.4-9.9)."""
    rng = np.random.default_rng(11)
    r, s = gp_series(rng, kernel, 300, 500.0, 5e3, sigma_c=3.0, sigma_w=0.5, datum=-7.0)
    fits = fit_misfit_shapes(r, s)
    opposite = {"gm1": "gaussian", "gaussian": "gm1"}[kernel]
    assert fits.preferred == kernel
    assert fits.fits[kernel].log_likelihood - fits.fits[opposite].log_likelihood >= 2 * DECISIVE_LOG_LIKELIHOOD
    f = fits.fits[kernel]
    # one 150-km series holds ~30 lengths: the spread of the variance estimate is ~20-25%
    assert f.sigma_correlated_mgal == pytest.approx(3.0, rel=0.3)
    assert f.correlation_m == pytest.approx(5e3, rel=0.35)
    assert f.sigma_white_mgal == pytest.approx(0.5, rel=0.3)
    assert f.datum_mgal == pytest.approx(-7.0, abs=3.0 * 3.0 * np.sqrt(2 * 5e3 / 150e3))  # 3 standard errors
    assert f.n_used == 300


def test_a_smooth_fit_finds_the_white_part_the_exponential_moment_fit_leaves_out():
    """A smooth misfit plus white noise: the moment estimate's exponential shape puts it all in the correlated
    part, the Gaussian shape's own fit finds the white part."""
    rng = np.random.default_rng(5)
    r, s = gp_series(rng, "gaussian", 200, 2000.0, 12e3, sigma_c=2.3, sigma_w=0.7, datum=0.0)
    moment = estimate_misfit(r, s)
    fit = fit_misfit_shapes(r, s, start=moment).fits["gaussian"]
    assert moment.sigma_white_mgal < 0.4 < fit.sigma_white_mgal
    assert fit.sigma_white_mgal == pytest.approx(0.7, rel=0.35)


def test_the_gaussian_shape_sees_a_track_that_comes_back_beside_itself():
    """Out and back 1 km apart: a Gaussian field over the 2-D positions meets the same misfit on both legs; fitted
    over the positions (as its bound takes them) the Gaussian shape explains that, along the track it cannot."""
    rng = np.random.default_rng(4)
    n = 150
    s = np.arange(n) * 1000.0
    leg = np.minimum(s, s[-1] - s)  # out to 75 km and back
    xy = np.column_stack([leg, np.where(s < s[-1] / 2, 0.0, 1000.0)])
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    C = 9.0 * correlation("gaussian", d, 10e3) + 0.25 * np.eye(n)
    r = np.linalg.cholesky(C) @ rng.normal(size=n)
    along = fit_misfit_shape(r, s, "gaussian")
    over = fit_misfit_shape(r, s, "gaussian", positions=xy)
    assert over.log_likelihood > along.log_likelihood + 2 * DECISIVE_LOG_LIKELIHOOD
    assert over.correlation_m == pytest.approx(10e3, rel=0.35) and over.sigma_white_mgal == pytest.approx(0.5, rel=0.35)
    markov = fit_misfit_shape(r, s, "gm2", positions=xy)  # the Markov shapes keep the along-track lags
    assert markov == fit_misfit_shape(r, s, "gm2")
    with pytest.raises(ValueError, match="one per residual"):
        fit_misfit_shape(r, s, "gaussian", positions=xy[:-1])


def test_a_white_series_decides_no_shape():
    rng = np.random.default_rng(2)
    s = np.arange(200) * 1000.0
    fits = fit_misfit_shapes(rng.normal(size=200) * 2.0, s)
    assert not fits.decisive
    for f in fits.fits.values():  # every shape ends as white noise of the drawn sigma
        assert np.hypot(f.sigma_correlated_mgal, f.sigma_white_mgal) == pytest.approx(2.0, rel=0.15)


# ------------------------------------------------------------------ real data
def test_a_cruise_bound_gives_each_shape_its_own_fit():
    """RC2308: every bound shape takes its own maximum-likelihood parameters; the estimated bound is the
    preferred shape's; the results carry every fit."""
    from gravnav.experiment.bound import MIN_WHITE_MGAL
    from gravnav.experiment.runner import run_task
    from gravnav.pcrlb_correlated import field_covariance_at, pcrlb_correlated_misfit
    from gravnav.scenario.config import load_scenario
    from gravnav.scenario.world import build_world
    from gravnav.experiment.bound import bound_inputs, sample_residuals
    from gravnav.experiment.runner import on_grid_at, scored_mask

    cfg = load_scenario("cruise-c2308")
    task = run_task(cfg, 0, ())
    b, shapes = task["bounds"], task["misfit_shapes"]
    assert b["pcrlb_noise"] == "estimated" and set(shapes["fits"]) == set(SHAPES)
    assert b["pcrlb_estimated_shape"] == shapes["preferred"] == max(shapes["fits"],
                                                                    key=lambda k: shapes["fits"][k]["log_likelihood"])
    assert b["pcrlb_estimated_rmse_m"] == {"gm1": b["pcrlb_rmse_m"], "gm2": b["pcrlb_smooth_rmse_m"],
                                           "gaussian": b["pcrlb_gaussian_rmse_m"]}.get(shapes["preferred"],
                                                                                      b["pcrlb_estimated_rmse_m"])
    # the Gaussian bound, recomputed from the Gaussian fit alone
    world = build_world(cfg, 0)
    samples = world.matching_samples()
    p_true, grad, trans, dist = bound_inputs(world, samples)
    g = shapes["fits"]["gaussian"]
    assert g["sigma_white_mgal"] > task["misfit"]["sigma_white_mgal"]  # the white part the moment fit left out
    sf = cfg.experiment.score_from
    scored = scored_mask(len(samples), score_from=sf, on_grid=on_grid_at(world, p_true), score_on=cfg.experiment.score_on)
    res = pcrlb_correlated_misfit(trans, grad, field_covariance_at(p_true, g["sigma_correlated_mgal"], g["correlation_m"]),
                                  sigma_v_mgal=max(g["sigma_white_mgal"], MIN_WHITE_MGAL),
                                  bias_sigma_mgal=max(cfg.belief.datum_sigma_mgal, abs(g["datum_mgal"])), match_start=sf)
    assert b["pcrlb_gaussian_rmse_m"] == pytest.approx(float(np.sqrt(np.mean(res.rmse_bound_m[scored] ** 2))), rel=1e-9)
    r = sample_residuals(world, samples, p_true)
    assert shapes == fit_misfit_shapes(r, dist, positions=p_true).to_dict()


def test_a_simulated_world_can_show_the_bound_a_cruise_would_have_beside_its_own():
    """``experiment.estimated_bound``: the world's exact bounds stay as they are; beside them the bound of the
    misfit shape fitted to the residuals along the true track, as on a cruise."""
    from gravnav.configio import ConfigError
    from gravnav.experiment.runner import run_task
    from gravnav.scenario.config import load_scenario

    short = {"trajectory": {"track_slice": [3480, 3600]}, "experiment": {"score_from": 20}}
    plain = run_task(load_scenario("realistic-alaska", {**short, "experiment": {"score_from": 20,
                                                                                 "estimated_bound": False}}), 0, ())
    shown = run_task(load_scenario("realistic-alaska", short), 0, ())  # the preset sets it
    assert plain["bounds"]["pcrlb_estimated_rmse_m"] is None and plain["misfit_shapes"] is None
    for key in ("pcrlb_rmse_m", "pcrlb_smooth_rmse_m", "pcrlb_gaussian_rmse_m"):
        assert shown["bounds"][key] == plain["bounds"][key]  # the truth's bounds untouched
    assert shown["bounds"]["pcrlb_noise"] == "truth"
    assert shown["bounds"]["pcrlb_estimated_shape"] == shown["misfit_shapes"]["preferred"]
    assert shown["bounds"]["pcrlb_estimated_rmse_m"] > 0
    with pytest.raises(ConfigError, match="estimated_bound"):
        load_scenario("realistic-alaska", {"experiment": {"estimated_bound": "yes"}})
