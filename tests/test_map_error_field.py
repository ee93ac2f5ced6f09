"""The map error as a 2-D field of position (gravnav.map_error_field; mpf with map_error_model = "field").

Exact cases: the basis represents the Gaussian kernel, its separable rows are the bumps, it joins
bumps lazily; mpf's field states are Gaussian-process regression with that kernel when the positions
are known. A fixed-seed check on realistic-alaska, whose track turns back within a correlation
length of where it has been.
"""

from __future__ import annotations

import numpy as np
import pytest

from gravnav.map_error_field import GaussianFieldBasis
from gravnav.maps.grid import GravityMap
from gravnav.matchers.registry import make_config, make_matcher
from gravnav.sampling import MatchingSample
from gravnav.scenario.config import load_scenario
from gravnav.scenario.world import build_world, matcher_rng

SIGMA, L = 6.2, 41000.0


def test_the_basis_represents_the_gaussian_kernel():
    basis = GaussianFieldBasis(SIGMA, L)
    rng = np.random.default_rng(0)
    p = rng.uniform(-60e3, 60e3, (40, 2))
    basis.activate(p)
    C = basis.covariance(p, p)
    r = np.hypot(*(p[:, None, :] - p[None, :, :]).transpose(2, 0, 1))
    kernel = SIGMA**2 * np.exp(-(r / L) ** 2)
    print(f"largest difference from the kernel: {np.abs(C - kernel).max() / SIGMA**2:.2e} sigma^2")
    assert np.abs(C - kernel).max() < 0.01 * SIGMA**2  # the lattice's ripple and the truncation
    assert abs(basis.covariance(p[:1], p[:1])[0, 0] / SIGMA**2 - 1.0) < 0.01


def test_its_rows_are_the_truncated_bumps_and_they_join_lazily():
    basis = GaussianFieldBasis(SIGMA, L)
    assert basis.size == 0
    p = np.array([[1000.0, 2000.0], [9000.0, -3000.0]])
    added = basis.activate(p)
    assert added == basis.size > 0 and basis.activate(p) == 0  # idempotent
    near = basis.centres - p[0]
    assert (np.hypot(*near.T) <= basis.radius_m).sum() >= 9  # every bump within reach is there
    idx = np.arange(basis.size)
    r2 = ((p[:, None, :] - basis.centres[None]) ** 2).sum(-1)
    direct = np.where(r2 <= basis.radius_m**2, np.exp(-r2 / basis.width_m**2), 0.0)
    np.testing.assert_allclose(basis.rows(p, idx), direct, rtol=1e-12, atol=1e-300)
    far = basis.local(np.array([1e6, 1e6]), 0.0)
    assert far.size == 0 and basis.rows(p, far).shape == (2, 0)
    assert basis.activate(np.array([[200e3, 0.0]])) > 0  # a new region adds its own bumps


@pytest.mark.parametrize("bad", [(0.0, L), (SIGMA, -1.0), (float("nan"), L)])
def test_bad_field_parameters_are_refused(bad):
    with pytest.raises(ValueError, match="sigma_mgal|correlation_m"):
        GaussianFieldBasis(*bad)


def test_mpf_accepts_the_field_model_and_refuses_unknown_ones():
    assert make_config("mpf", {"map_error_model": "field"}).map_error_model == "field"
    with pytest.raises(ValueError, match="map_error_model"):
        make_config("mpf", {"map_error_model": "fields"})


def _known_position_samples(rng):
    """Out east 60 km, back 5 km north of it (1 km per sample), the INS exact (P_INS of a centimetre)."""
    out = np.c_[np.arange(0.0, 60e3, 1000.0), np.zeros(60)]
    back = np.c_[np.arange(60e3, 0.0, -1000.0), np.full(60, 5000.0)]
    p = np.vstack([out, back])
    tiny = np.eye(2) * 1e-4
    full = np.eye(12) * 1e-12
    full[:2, :2] = tiny
    samples = []
    for k, pk in enumerate(p):
        ds = pk - p[k - 1] if k else np.zeros(2)
        samples.append(MatchingSample(k=k, t=60.0 * k, p_ins=pk, delta_s=ds, P_ins=tiny, Q_step=np.zeros((2, 2)),
                                      z=float(rng.normal(0.0, 5.0)), speed=float(np.hypot(*ds)) / 60.0, dt=60.0,
                                      Phi_ins=np.eye(12), Q_ins=np.zeros((12, 12)), P_ins_full=full, n_z=60))
    return p, samples


def test_with_known_positions_the_field_states_are_gaussian_process_regression():
    """Exact: the filter's field + datum at each position equals the GP posterior mean of the basis's kernel."""
    rng = np.random.default_rng(3)
    p, samples = _known_position_samples(rng)
    grid = GravityMap(values=np.zeros((200, 200)), x0=-50e3, y0=-50e3, dx=1000.0, dy=1000.0)
    options = {"map_error_model": "field", "map_error_sigma_mgal": SIGMA, "map_error_correlation_m": L,
               "gravimeter_sigma_mgal": 0.5, "gravimeter_rate_hz": 1.0, "bias": "state", "bias_sigma0_mgal": 10.0,
               "bias_prior_mgal": 0.0, "bias_process_sigma_mgal": 0.0, "r_scale_max": 1.0, "n_particles": 50,
               "physics": False, "nis_threshold": 1e9}
    mpf = make_matcher("mpf", grid, np.random.default_rng(0), options)
    fixes = [mpf.reset(s) if s.k == 0 else mpf.step(s) for s in samples]
    z = np.array([s.z for s in samples])
    sigma_v2 = 0.5**2 / 60
    for n in (1, 30, 60, 90, 120):  # after the n-th sample, at its position
        pn = p[:n]
        K = mpf._field.covariance(pn, pn) + 10.0**2 + sigma_v2 * np.eye(n)
        k_star = mpf._field.covariance(p[n - 1 : n], pn)[0] + 10.0**2
        gp_mean = float(k_star @ np.linalg.solve(K, z[:n]))
        d = fixes[n - 1].diagnostics
        assert abs(d["map_error_mgal"] + d["bias_mgal"] - gp_mean) < 1e-4, (n, gp_mean)
    assert mpf._field.size > 9


def test_on_realistic_alaska_the_field_keeps_what_the_along_track_model_forgets():
    """Seed 1 of realistic-alaska (measured: the third-order along-track model ends 1.5 km off after the track
    turns back, 791 m RMSE; the field 526 m), with the filter consistent."""
    world = build_world(load_scenario("realistic-alaska"), 1)
    samples = world.matching_samples()
    truth = world.truth_at(np.array([s.t for s in samples]))
    options = dict(world.config.experiment.matcher_options.get("mpf", {}), map_error_model="field")
    mpf = make_matcher("mpf", world.maps, matcher_rng(1, "mpf"), options, belief=world.config.navigator_belief())
    fixes = [mpf.reset(s) if s.k == 0 else mpf.step(s) for s in samples]
    d = np.array([f.position for f in fixes]) - truth
    cov = np.array([f.covariance for f in fixes])
    rmse = float(np.sqrt(np.mean(np.sum(d[59:] ** 2, axis=1))))
    nees = float(np.mean(np.einsum("ti,tij,tj->t", d[59:], np.linalg.inv(cov[59:]), d[59:]))) / 2.0
    print(f"realistic-alaska seed 1, field: RMSE {rmse:.0f} m, final {np.hypot(*d[-1]):.0f} m, NEES/2 {nees:.2f}")
    assert rmse < 650.0 and np.hypot(*d[-1]) < 900.0
    assert nees < 3.0


def test_bumps_left_far_behind_are_forgotten_and_the_rest_keep_their_places():
    basis = GaussianFieldBasis(SIGMA, L)
    basis.activate(np.array([[0.0, 0.0]]))
    basis.activate(np.array([[400e3, 0.0]]))
    before = basis.centres.copy()
    keep = basis.forget(np.array([400e3, 0.0]), 3 * basis.radius_m)
    assert 0 < keep.size < len(before)
    np.testing.assert_array_equal(basis.centres, before[keep])
    assert (np.hypot(*(basis.centres - [400e3, 0.0]).T) <= 3 * basis.radius_m).all()
    assert basis.activate(np.array([[400e3, 0.0]])) == 0  # what is kept is still known
    assert basis.activate(np.array([[0.0, 0.0]])) > 0  # what was forgotten joins anew


def test_a_long_track_carries_a_bounded_field_state():
    """200 km straight with a 5-km field: the bumps behind are forgotten; the state stays the same size."""
    rng = np.random.default_rng(4)
    tiny = np.eye(2) * 1e-4
    full = np.eye(12) * 1e-12
    full[:2, :2] = tiny
    step = np.array([1000.0, 0.0])
    samples = [MatchingSample(k=k, t=60.0 * k, p_ins=k * step, delta_s=step if k else np.zeros(2), P_ins=tiny,
                              Q_step=np.zeros((2, 2)), z=float(rng.normal(0.0, 1.0)), speed=1000.0 / 60.0, dt=60.0,
                              Phi_ins=np.eye(12), Q_ins=np.zeros((12, 12)), P_ins_full=full, n_z=60)
               for k in range(200)]
    grid = GravityMap(values=np.zeros((30, 260)), x0=-30e3, y0=-15e3, dx=1000.0, dy=1000.0)
    mpf = make_matcher("mpf", grid, np.random.default_rng(0), {
        "map_error_model": "field", "map_error_sigma_mgal": 1.0, "map_error_correlation_m": 5000.0,
        "gravimeter_sigma_mgal": 0.5, "gravimeter_rate_hz": 1.0, "n_particles": 20, "nis_threshold": 1e9})
    sizes = []
    for s in samples:
        fix = mpf.reset(s) if s.k == 0 else mpf.step(s)
        sizes.append(mpf._field.size)
        assert mpf._xl.shape[1] == mpf._P.shape[0] == mpf._ne + 11 and np.isfinite(fix.position).all()
    print(f"field states along 200 km: {sizes[10]} after 10 km, {sizes[100]} after 100, {sizes[-1]} at the end")
    assert fix.diagnostics["reinitializations"] == 0
    assert max(sizes[100:]) - min(sizes[100:]) <= 0.1 * max(sizes[100:]) and max(sizes) < 200
    assert (np.hypot(*(mpf._field.centres - samples[-1].p_ins).T) <= 3.01 * mpf._field.radius_m).all()


def test_a_field_filter_pickled_mid_run_goes_on_exactly_as_the_one_never_stopped():
    """The checkpoints (gravnav.checkpoint) pickle the whole matcher: the lattice and its states go with it."""
    import pickle

    _, samples = _known_position_samples(np.random.default_rng(5))
    grid = GravityMap(values=np.zeros((200, 200)), x0=-50e3, y0=-50e3, dx=1000.0, dy=1000.0)
    options = {"map_error_model": "field", "map_error_sigma_mgal": SIGMA, "map_error_correlation_m": L,
               "gravimeter_sigma_mgal": 0.5, "gravimeter_rate_hz": 1.0, "bias": "state", "bias_sigma0_mgal": 10.0,
               "bias_prior_mgal": 0.0, "n_particles": 50}
    a = make_matcher("mpf", grid, np.random.default_rng(1), options)
    first = [a.reset(s) if s.k == 0 else a.step(s) for s in samples[:70]]
    b = pickle.loads(pickle.dumps(a))
    rest_a = [a.step(s) for s in samples[70:]]
    rest_b = [b.step(s) for s in samples[70:]]
    assert first[-1].diagnostics["map_error_mgal"] == first[-1].diagnostics["map_error_mgal"]  # a number
    np.testing.assert_array_equal([f.position for f in rest_a], [f.position for f in rest_b])
    np.testing.assert_array_equal([f.diagnostics["map_error_mgal"] for f in rest_a],
                                  [f.diagnostics["map_error_mgal"] for f in rest_b])
