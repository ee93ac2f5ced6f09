"""Tests for gravnav.world.ins (ALGORITHM.md §2: Schuler, reference drift, consistency, Q_k)."""

import numpy as np
import pytest
from scipy import stats
from scipy.linalg import expm

from gravnav.conventions import EARTH_RADIUS, G0
from gravnav.world.ins import (
    ATT,
    GYRO_BIAS,
    N_STATES,
    POS,
    VEL,
    InsCovariancePropagator,
    InsErrorModel,
    InsGrade,
    body_to_enu,
    simulate_ins,
)
from gravnav.world.trajectory import waypoint_track

SCHULER_S = 2 * np.pi * np.sqrt(EARTH_RADIUS / G0)


def _van_loan(F, Qc, dt):
    n = F.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -F
    M[:n, n:] = Qc
    M[n:, n:] = F.T
    E = expm(M * dt)
    Phi = E[n:, n:].T
    return Phi, Phi @ E[:n, n:]


def test_schuler_period_constant():
    assert SCHULER_S / 60 == pytest.approx(84.4, abs=0.05)
    assert InsErrorModel(InsGrade(), 30.0).schuler_period_s == pytest.approx(SCHULER_S)


def test_body_to_enu_frd_at_cardinal_headings():
    # heading north: forward -> north, starboard -> east, down -> -up
    assert np.allclose(body_to_enu(0.0), [[0, 1, 0], [1, 0, 0], [0, 0, -1]])
    # heading east: forward -> east, starboard -> south
    assert np.allclose(body_to_enu(np.pi / 2) @ [1, 0, 0], [1, 0, 0], atol=1e-15)
    assert np.allclose(body_to_enu(np.pi / 2) @ [0, 1, 0], [0, -1, 0], atol=1e-15)
    C = body_to_enu(0.83)
    assert np.allclose(C @ C.T, np.eye(3)) and np.linalg.det(C) == pytest.approx(1.0)


@pytest.mark.parametrize("tau", [None, 3600.0])
def test_discretize_equals_direct_van_loan(tau):
    """The rotated cached discretization equals expm of the body-frame F(psi) itself."""
    model = InsErrorModel(InsGrade(bias_correlation_time_s=tau), 47.0)
    for heading in (0.0, 0.7, -2.9):
        Phi, Qd = model.discretize(heading, 10.0)
        Phi_ref, Qd_ref = _van_loan(model.F(heading), model.Qc, 10.0)
        assert np.allclose(Phi, Phi_ref, rtol=1e-10, atol=1e-14)
        assert np.allclose(Qd, Qd_ref, rtol=1e-8, atol=1e-22)
        assert np.allclose(Qd, Qd.T) and np.min(np.linalg.eigvalsh(Qd)) > -1e-20
    # the heading really matters for the bias coupling
    assert not np.allclose(model.discretize(0.0, 10.0)[0], model.discretize(1.0, 10.0)[0])


def test_F_structure_schuler_loop_and_bias_signs():
    model = InsErrorModel(InsGrade(), 30.0, earth_rate_rad_s=0.0)
    F = model.F(0.0)
    eig = np.linalg.eigvals(F)
    ws = np.sqrt(G0 / EARTH_RADIUS)
    assert np.sum(np.isclose(np.abs(eig.imag), ws, rtol=1e-9)) == 4  # +-i w_s on both axes
    # heading north: b_gy (starboard = east) drives phi_E negatively; b_ax (forward) drives dv_N
    assert F[4, 8] == -1.0 and F[3, 10] == pytest.approx(1.0)
    # heading north: b_gz (down) drives the heading error phi_U positively (-(-1))
    assert F[6, 9] == 1.0


def test_schuler_period_from_simulated_response():
    """Initial north velocity error, no biases, Earth rate off: dv_N oscillates at 84.4 min."""
    model = InsErrorModel(InsGrade(), 30.0, earth_rate_rad_s=0.0)
    Phi, _ = model.discretize(0.0, 5.0)
    x = np.zeros(N_STATES)
    x[3] = 0.1
    dvn = []
    for _ in range(int(6 * 3600 / 5)):
        dvn.append(x[3])
        x = Phi @ x
    dvn = np.array(dvn)
    t = np.arange(dvn.size) * 5.0
    i = np.nonzero(np.sign(dvn[1:]) != np.sign(dvn[:-1]))[0]
    crossings = t[i] - dvn[i] * 5.0 / (dvn[i + 1] - dvn[i])  # linear interpolation
    period = 2 * np.mean(np.diff(crossings))
    assert len(crossings) >= 7
    assert period / 60 == pytest.approx(84.4, rel=0.01)
    assert period == pytest.approx(SCHULER_S, rel=1e-3)
    # the position error stays bounded (amplitude v0 / w_s ~ 81 m), no secular drift
    assert np.max(np.abs(dvn)) == pytest.approx(0.1, rel=1e-3)


def _reference_drift(model):
    track = waypoint_track([[0.0, 0.0], [0.0, 2.5 * 4 * 3600 + 10.0]], speed_ms=2.5, dt=1.0)
    assert np.all(track.heading == 0.0)  # northbound
    sol = simulate_ins(track, model, np.random.default_rng(0), biases="positive", initial="zero", process_noise=False)
    return np.array([np.hypot(*sol.position_error[h * 3600]) for h in (1, 2, 3, 4)])


def test_reference_drift_all_biases_positive_lat30_northbound():
    """ALGORITHM.md §2: ~1.0 / 1.7 / 2.55 / 3.7 km at 1 / 2 / 3 / 4 h (each within 15%)."""
    drift = _reference_drift(InsErrorModel(InsGrade(), 30.0))
    assert drift == pytest.approx(np.array([1000.0, 1700.0, 2550.0, 3700.0]), rel=0.15)
    # measured with this model: 0.99 / 1.63 / 2.50 / 3.69 km; keep them from wandering
    assert drift == pytest.approx(np.array([987.0, 1631.0, 2501.0, 3691.0]), rel=0.01)


def test_reference_drift_needs_the_earth_rate_heading_coupling():
    """Without the Earth rate the vertical-gyro / heading-error contribution is missing."""
    drift = _reference_drift(InsErrorModel(InsGrade(), 30.0, earth_rate_rad_s=0.0))
    # pure Schuler + horizontal gyro bias: R eps (t - sin(w t)/w) per axis, two axes
    ws = np.sqrt(G0 / EARTH_RADIUS)
    eps = np.deg2rad(0.005) / 3600
    t = 3 * 3600.0
    gyro_only = np.sqrt(2) * EARTH_RADIUS * eps * (t - np.sin(ws * t) / ws)
    assert gyro_only == pytest.approx(2250.0, rel=0.02)
    assert drift[2] == pytest.approx(gyro_only, rel=0.06)  # + the small accelerometer term
    assert drift[3] < 0.9 * 3700.0


def test_zero_errors_stay_zero_and_positions_add():
    model = InsErrorModel(InsGrade(), 30.0)
    track = waypoint_track([[0.0, 0.0], [0.0, 2000.0]], speed_ms=2.0)
    sol = simulate_ins(track, model, np.random.default_rng(1), biases="zero", initial="zero", process_noise=False)
    assert np.all(sol.error_states == 0.0)
    assert np.array_equal(sol.p_ins, track.p) and np.array_equal(sol.v_ins, track.v)
    with pytest.raises(ValueError, match="biases"):
        simulate_ins(track, model, np.random.default_rng(1), biases="plus")


@pytest.fixture(scope="module")
def monte_carlo():
    """200 runs of a 2-h track with turns, random biases, initial errors and noise (dt = 10 s)."""
    model = InsErrorModel(InsGrade(), 30.0)
    track = waypoint_track(
        [[0, 0], [0, 6000], [5000, 9000], [9000, 3000], [3000, -2000]], speed_ms=2.5, dt=10.0, turn_radius_m=400.0
    )
    track = track.truncated(7200.0)
    rng = np.random.default_rng(20240611)
    runs = [simulate_ins(track, model, rng) for _ in range(200)]
    dp = np.stack([r.position_error for r in runs])  # (runs, K, 2)
    return model, track, runs, dp


def test_monte_carlo_nees_consistent(monte_carlo):
    model, track, runs, dp = monte_carlo
    P = runs[0].P_ins
    assert all(np.array_equal(r.P_ins, P) for r in runs)  # the covariance is deterministic
    n = dp.shape[0]
    lo, hi = stats.chi2.ppf([0.005, 0.995], 2 * n) / n
    for minutes in (10, 30, 60, 90, 120):
        k = int(minutes * 60 / track.dt)
        e = dp[:, k]
        nees = np.einsum("ri,ij,rj->r", e, np.linalg.inv(P[k]), e)
        assert lo <= nees.mean() <= hi, (minutes, nees.mean(), lo, hi)
    # the errors are km-scale at 2 h, so this is not a vacuous check
    assert np.sqrt(np.trace(P[-1])) > 500.0


def test_increment_covariance_matches_monte_carlo(monte_carlo):
    model, track, runs, dp = monte_carlo
    k0 = int(3600 / track.dt)
    k1 = k0 + int(60 / track.dt)
    inc = dp[:, k1] - dp[:, k0]
    Q_mc = np.cov(inc.T)
    prop = InsCovariancePropagator(InsErrorModel(InsGrade(), 30.0))  # a separate (belief) instance
    for k in range(k0):
        prop.advance(track.heading[k], track.dt)
    assert np.allclose(prop.P_pos, runs[0].P_ins[k0], rtol=1e-9)
    P_before = prop.P_pos
    prop.mark()
    assert np.allclose(prop.increment_covariance(), 0.0, atol=1e-9)
    for k in range(k0, k1):
        prop.advance(track.heading[k], track.dt)
    Q = prop.increment_covariance()
    assert np.trace(Q_mc) == pytest.approx(np.trace(Q), rel=0.2)
    assert np.linalg.norm(Q_mc - Q) < 0.3 * np.linalg.norm(Q)
    assert 10.0 < np.sqrt(np.trace(Q)) < 100.0  # tens of metres per minute
    growth = np.trace(prop.P_pos) - np.trace(P_before)
    assert np.trace(Q) < 0.05 * growth  # far below the growth of P_INS over the interval


def test_belief_is_a_separate_model():
    truth = InsErrorModel(InsGrade(), 30.0)
    belief = InsErrorModel(InsGrade(gyro_bias_deg_h=0.01), 30.0)
    a, b = InsCovariancePropagator(truth), InsCovariancePropagator(belief)
    for _ in range(60):
        a.advance(0.0, 60.0)
        b.advance(0.0, 60.0)
    assert np.trace(b.P_pos) > 2.0 * np.trace(a.P_pos)
    assert a.elapsed_s == 3600.0
    P0 = np.diag(np.r_[np.full(2, 100.0), np.zeros(10)])
    c = InsCovariancePropagator(truth, P0)
    assert np.allclose(c.P_pos, 100.0 * np.eye(2))
    with pytest.raises(ValueError):
        InsCovariancePropagator(truth, np.eye(3))


def test_grade_validation_and_initial_covariance():
    with pytest.raises(ValueError, match="gyro_bias_deg_h"):
        InsGrade(gyro_bias_deg_h=-1.0)
    with pytest.raises(ValueError, match="bias_correlation_time_s"):
        InsGrade(bias_correlation_time_s=0.0)
    with pytest.raises(ValueError, match="lat_deg"):
        InsErrorModel(InsGrade(), 90.0)
    g = InsGrade()
    P0 = InsErrorModel(g, 10.0).initial_covariance()
    assert P0[0, 0] == 100.0 and P0[2, 2] == pytest.approx(1e-4)
    assert np.sqrt(P0[7, 7]) == pytest.approx(np.deg2rad(0.005) / 3600)
    assert np.sqrt(P0[10, 10]) == pytest.approx(10e-6 * G0)
    assert np.sqrt(P0[6, 6]) == pytest.approx(np.deg2rad(0.02))


def test_simulation_of_eight_hours_at_1hz_is_finite_and_drifts():
    model = InsErrorModel(InsGrade(), 30.0)
    from gravnav.world.trajectory import lawnmower_for_duration

    track = lawnmower_for_duration(8 * 3600.0, origin=[0, 0], leg_length_m=10_000, leg_spacing_m=2000, speed_ms=2.57)
    sol = simulate_ins(track, model, np.random.default_rng(5))
    assert sol.p_ins.shape == (28801, 2)
    assert np.isfinite(sol.p_ins).all() and np.isfinite(sol.P_ins).all()
    drift = np.linalg.norm(sol.p_ins - track.p, axis=-1)
    assert 100.0 < drift[-1] < 20_000.0


@pytest.mark.optional
def test_cross_check_with_pyins_strapdown():
    """Full strapdown (pyins >= 1.0) with all biases +1 sigma, northbound at 30 deg: same drift.

    pyins uses NED navigation and FRD body axes, the body convention of this model;
    the vertical channel is frozen (``with_altitude=False``), as here.
    """
    pytest.importorskip("pyins", reason="python-ins (pyins) is not installed; optional cross-check")
    from pyins import sim, strapdown
    from pyins.util import ACCEL_COLS, GYRO_COLS, LLA_COLS

    dt, hours, v = 1.0, 3, 2.5
    time = np.arange(0.0, hours * 3600 + dt, dt)
    vel_n = np.zeros((time.size, 3))
    vel_n[:, 0] = v  # NED: north
    rph = np.zeros((time.size, 3))  # level, heading north
    traj, imu = sim.generate_imu(time, [30.0, 0.0, 0.0], rph, vel_n, sensor_type="increment")
    imu = imu.copy()
    imu[GYRO_COLS] += np.deg2rad(0.005) / 3600 * dt  # all three gyros +1 sigma
    imu[ACCEL_COLS[:2]] += 10e-6 * G0 * dt  # horizontal accelerometers +1 sigma
    integ = strapdown.Integrator(traj.iloc[0].copy(), with_altitude=False)
    out = integ.integrate(strapdown.compute_increments_from_imu(imu, "increment")).reindex(traj.index)
    lat_c, lon_c = LLA_COLS[0], LLA_COLS[1]
    lat = np.deg2rad(traj[lat_c].to_numpy())
    dn = np.deg2rad(out[lat_c].to_numpy() - traj[lat_c].to_numpy()) * EARTH_RADIUS
    de = np.deg2rad(out[lon_c].to_numpy() - traj[lon_c].to_numpy()) * EARTH_RADIUS * np.cos(lat)
    theirs = np.hypot(de, dn)[[3600, 7200, 10800]]
    ours = _reference_drift(InsErrorModel(InsGrade(), 30.0))[:3]
    assert theirs == pytest.approx(ours, rel=0.1)
