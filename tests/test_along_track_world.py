"""The diagnostic world whose misfit is a Markov process along the track (``world.map_error_process``).

Its misfit is the marginalized filter's own model, so its bound is that model's exact one
(ALGORITHM.md §7): the filter's efficiency apart from any model mismatch.
"""

import dataclasses

import numpy as np
import pytest

from gravnav.configio import ConfigError
from gravnav.experiment.bound import accuracy_bounds, bound_inputs, noise_model
from gravnav.experiment.results import exact_bound_label
from gravnav.map_error_process import sample_along_track
from gravnav.pcrlb import pcrlb_full_state
from gravnav.scenario.config import load_scenario
from gravnav.scenario.world import build_world


@pytest.mark.parametrize("model", ["gm1", "gm3"])
def test_the_process_has_its_sigma_and_falls_to_one_over_e_at_its_length(model):
    rng = np.random.default_rng(1)
    s = np.arange(0.0, 300e3, 500.0)
    draws = np.array([sample_along_track(model, 6.2, 41000.0, s, rng) for _ in range(300)])
    var = draws.var(axis=0).mean()
    lag = int(41000.0 / 500.0)
    corr = np.mean(draws[:, :-lag] * draws[:, lag:]) / var
    assert np.sqrt(var) == pytest.approx(6.2, rel=0.06)
    assert corr == pytest.approx(np.exp(-1.0), abs=0.06)
    # smooth orders change little over a short step, the first order like a random walk
    step = np.sqrt(np.mean(np.diff(draws, axis=1) ** 2)) / 6.2
    assert (0.1 < step < 0.2) if model == "gm1" else step < 0.05  # sqrt(2 d / L) = 0.16 for the first order


def test_the_draw_is_the_generators_and_checks_its_arguments():
    s = np.linspace(0.0, 50e3, 300)
    a = sample_along_track("gm2", 1.0, 5000.0, s, np.random.default_rng(7))
    b = sample_along_track("gm2", 1.0, 5000.0, s, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(sample_along_track("gm2", 0.0, 5000.0, s, np.random.default_rng(7)), 0.0)
    with pytest.raises(ValueError, match="map_error_model"):
        sample_along_track("gm9", 1.0, 5000.0, s, np.random.default_rng(7))
    with pytest.raises(ValueError, match="correlation_m"):
        sample_along_track("gm1", 1.0, 0.0, s, np.random.default_rng(7))


@pytest.fixture(scope="module")
def along_track_config():
    return load_scenario("paper-sim", {"trajectory": {"duration_h": 1.5},
                                       "world": {"map_error_process": "gm2", "datum_offset_mgal": 2.0,
                                                 "map_error_sigma_mgal": 5.0}})


def test_the_truth_is_the_map_plus_the_datum_and_the_misfit_is_read_along_the_track(along_track_config):
    w = build_world(along_track_config, 3)
    np.testing.assert_array_equal(w.truth.values, w.reference.values + 2.0)
    resid = w.z - w.truth.interp(w.trajectory.p)  # the process along the track + the gravimeter's white noise
    noise = along_track_config.gravimeter.noise_mgal
    assert np.std(np.diff(resid)) / np.sqrt(2.0) == pytest.approx(noise, rel=0.05)
    assert np.sqrt(np.mean(resid**2)) > 2.0 * noise  # (a fixed seed: 5 mGal over two correlation lengths)
    again, bare = build_world(along_track_config, 3), build_world(along_track_config, 3, sensors=False)
    np.testing.assert_array_equal(again.z, w.z)
    np.testing.assert_array_equal(bare.truth.values, w.truth.values)
    other = build_world(along_track_config, 4)
    assert not np.array_equal(other.z, w.z)


def test_its_exact_bound_is_the_markov_recursions_and_is_labelled(along_track_config):
    w = build_world(along_track_config, 0)
    samples = w.matching_samples()
    k0 = along_track_config.experiment.score_from
    bounds = accuracy_bounds(w, samples, score_from=k0)
    _, grad, trans, dist = bound_inputs(w, samples)
    noise = noise_model(w, None)
    markov = pcrlb_full_state(trans, grad, dist, sigma_map_mgal=noise["sigma_map"], map_corr_m=noise["corr_1e_m"],
                              sigma_v_mgal=noise["sigma_v"], bias_sigma_mgal=noise["datum_sigma"], match_start=k0,
                              map_error_model="gm2")
    assert bounds["pcrlb_gaussian_kernel"] == "gm2"
    assert bounds["pcrlb_gaussian_rmse_m"] == pytest.approx(markov.pcrlb_rmse_m, rel=1e-8)
    assert bounds["pcrlb_smooth_rmse_m"] == pytest.approx(markov.pcrlb_rmse_m, rel=1e-8)  # the same model
    assert "gm2 misfit along track" in exact_bound_label(bounds)
    field = accuracy_bounds(build_world(dataclasses.replace(
        along_track_config, world=dataclasses.replace(along_track_config.world, map_error_process="field")), 0),
        samples, score_from=k0)
    assert field["pcrlb_gaussian_kernel"] == "gaussian"
    assert exact_bound_label(field) == "Gaussian misfit, the world's own"


def test_an_unknown_process_is_refused_by_name():
    with pytest.raises(ConfigError, match="world.map_error_process"):
        load_scenario("paper-sim", {"world": {"map_error_process": "gaussian"}})
