"""The Gaussian-sum diagnostic of benchmarks/posterior_agreement.py: its split is exact, and on a plane it is
the Kalman filter that mpf approximates."""

import re

import numpy as np

from benchmarks import posterior_agreement as pa


def test_a_split_keeps_the_mean_and_the_covariance_of_the_component():
    rng = np.random.default_rng(3)
    n, K = 6, 4
    G = rng.standard_normal((K, n, n))
    P = G @ np.swapaxes(G, 1, 2) + 0.1 * np.eye(n)
    x = rng.standard_normal((K, n))
    lam, vec = np.linalg.eigh(P[:, :2, :2])
    step = np.sqrt(lam[:, 1])[:, None] * vec[:, :, 1]
    xs, Ps, log_w = pa.split_component(x, P, step)
    w = np.exp(log_w)
    assert np.isclose(w.sum(), 1.0)
    mean = np.einsum("j,jki->ki", w, xs)
    d = xs - mean[None]
    cov = Ps + np.einsum("j,jki,jkl->kil", w, d, d)
    assert np.allclose(mean, x, atol=1e-12)
    assert np.allclose(cov, P, atol=1e-10)
    assert np.all(np.linalg.eigvalsh(Ps) > 0)  # each part a proper Gaussian
    # the parts spread along the major axis of the position block only, and narrower there
    assert np.allclose(np.einsum("ki,kij,kj->k", vec[:, :, 0], Ps[:, :2, :2], vec[:, :, 0]), lam[:, 0])
    assert np.all(np.einsum("ki,kij,kj->k", vec[:, :, 1], Ps[:, :2, :2], vec[:, :, 1]) < lam[:, 1])


def test_on_a_plane_mpf_agrees_with_the_exact_kalman_filter(capsys):
    rc = pa.main(["--seeds", "1", "--ramp", "3", "--filters", "gsf,mpf", "--particles", "5000"])
    assert rc == 0
    out = capsys.readouterr().out
    rmse = {k: float(v) for k, v in re.findall(r"^(gsf|mpf): RMSE (\d+)", out, re.M)}
    assert set(rmse) == {"gsf", "mpf"}
    # one seed of a linear-Gaussian world: the Kalman filter is exact, mpf's 5 000 particles approximate it (2 000: 1.7x)
    assert 0.7 < rmse["mpf"] / rmse["gsf"] < 1.4, out


def test_no_split_where_the_map_is_a_plane_and_splits_within_n_max_where_it_bends():
    from gravnav.scenario.config import load_scenario
    from gravnav.scenario.world import build_world

    config = load_scenario("realistic-alaska", {"world": {"map_error_process": "gm3"}})
    real_world = build_world(config, 0)
    world, plane = pa.ramp_world(real_world, 3.0)
    samples = world.matching_samples()[:120]
    belief = pa.MpfConfig.belief_values(config.navigator_belief())
    options = {**config.experiment.matcher_options.get("mpf", {}), "bias_process_sigma_mgal": 0.0,
               "position_random_walk_m_sqrt_h": 0.0, "map_error_model": "gm3"}
    cfg = pa.MpfConfig(**{k: v for k, v in belief.items() if k not in options}, **options)
    bank = pa.GaussianSumBank(cfg, plane, np.random.default_rng(0), n_max=50, tau=0.01)
    counts = [(bank.reset(s) if i == 0 else bank.step(s)).diagnostics["n_components"] for i, s in enumerate(samples)]
    assert max(counts) == 1  # a plane does not bend: nothing to split even at a tiny threshold
    real = pa.GaussianSumBank(cfg, real_world.maps, np.random.default_rng(0), n_max=50, tau=0.01)
    real_samples = real_world.matching_samples()[:120]
    counts = [(real.reset(s) if i == 0 else real.step(s)).diagnostics["n_components"]
              for i, s in enumerate(real_samples)]
    assert max(counts) > 1  # the real map bends: the bank splits (and stays within n_max)
    assert max(counts) <= 50


def test_on_a_plane_mpf_collapses_without_the_position_walk_and_keeps_the_exact_spread_with_it():
    """Path degeneracy (mpf.py's docstring): where one Kalman filter is exact, mpf's cloud shrinks to a quarter of
    the exact spread by sample 600 of seed 3 (N_eff stays above half); the position random walk keeps it."""
    import math

    from gravnav.scenario.config import load_scenario
    from gravnav.scenario.world import build_world, matcher_rng

    config = load_scenario("realistic-alaska", {"world": {"map_error_process": "gm3"}})
    world, plane = pa.ramp_world(build_world(config, 3), 3.0)
    samples = world.matching_samples()[:601]
    belief = pa.MpfConfig.belief_values(config.navigator_belief())

    def config_with(walk):
        options = {**config.experiment.matcher_options.get("mpf", {}), "bias_process_sigma_mgal": 0.0,
                   "position_random_walk_m_sqrt_h": walk, "map_error_model": "gm3"}
        return pa.MpfConfig(**{k: v for k, v in belief.items() if k not in options}, **options)

    def spread(matcher):
        for i, sample in enumerate(samples):
            fix = matcher.reset(sample) if i == 0 else matcher.step(sample)
        return math.sqrt(np.trace(fix.covariance))

    exact = spread(pa.GaussianSumBank(config_with(0.0), plane, np.random.default_rng(0), n_max=1))
    collapsed = spread(pa.MarginalizedParticleFilter(config_with(0.0), plane, matcher_rng(3, "mpf")))
    kept = spread(pa.MarginalizedParticleFilter(config_with(116.0), plane, matcher_rng(3, "mpf")))
    assert collapsed < 0.4 * exact  # measured 550 m against 2 312 m
    assert 0.7 * exact < kept < 1.6 * exact  # measured 2 925 m: the walk's own variance on top


def test_the_bound_with_the_misfit_along_track_is_the_worlds_and_on_a_straight_track_equals_the_2d_one():
    from gravnav.scenario.config import load_scenario
    from gravnav.scenario.world import build_world

    straight = {"world": {"map_error_process": "gm3"},
                "trajectory": {"kind": "waypoints", "duration_h": 3, "waypoints_m": [[0.0, 0.0], [30000.0, 0.0]]}}
    world = build_world(load_scenario("strong", straight), 0)
    b = pa.world_bounds(world, world.matching_samples())
    # the gm3 world's misfit is a process along the track: its exact bound is the along-track one, to rounding
    assert np.isclose(b["exact_m"], b["along_track_m"], rtol=1e-9), b
    # a straight track never comes back: the distances along it are the 2-D distances
    assert np.isclose(b["field_2d_m"], b["along_track_m"], rtol=1e-6), b
    assert 0 < b["exact_m"] < 5000, b
    # a lawnmower comes back within a correlation length (3-km legs, 5-km misfit): the 2-D misfit is worth a little
    # more there (measured: 373 against 380 m)
    world = build_world(load_scenario("paper-sim", {"world": {"map_error_process": "gm3"}, "trajectory": {"duration_h": 3}}), 0)
    mower = pa.world_bounds(world, world.matching_samples())
    assert mower["field_2d_m"] < mower["along_track_m"], mower
