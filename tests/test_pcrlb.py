"""PCRLB (ALGORITHM.md §7): exact linear-Gaussian cases, limits, monotonicity, Riccati."""

import numpy as np
import pytest
from scipy.linalg import expm, solve_discrete_are

from gravnav.pcrlb import (
    IntervalTransitions,
    along_track_distance,
    information_recursion,
    ins_interval_transitions,
    interval_headings,
    pcrlb_full_state,
    pcrlb_random_walk_2d,
    pcrlb_rmse,
    pcrlb_white,
)

SCHULER_OMEGA = 2.0 * np.pi / 5064.0


class TinyIns:
    """6-state INS error model: dp (2), dv (2), body-fixed accelerometer bias (2).

    dp' = dv;  dv' = -w_s^2 dp + C(psi) b + w_a;  b' = 0, with C(psi) = [u(psi) | r(psi)]
    (forward, starboard). Van Loan discretization.
    """

    n_states = 6

    def __init__(self, *, bias=1e-3, vrw=2e-4, p0=30.0, v0=0.02, omega=SCHULER_OMEGA):
        self.bias, self.vrw, self.p0, self.v0, self.omega = bias, vrw, p0, v0, omega
        self.calls = 0

    def F(self, psi):
        F = np.zeros((6, 6))
        F[0, 2] = F[1, 3] = 1.0
        F[2, 0] = F[3, 1] = -self.omega**2
        s, c = np.sin(psi), np.cos(psi)
        F[2:4, 4:6] = [[s, c], [c, -s]]
        return F

    def discretize(self, heading, dt):
        self.calls += 1
        n = 6
        Qc = np.zeros((n, n))
        Qc[2, 2] = Qc[3, 3] = self.vrw**2
        M = np.zeros((2 * n, 2 * n))
        F = self.F(heading)
        M[:n, :n] = -F
        M[:n, n:] = Qc
        M[n:, n:] = F.T
        E = expm(M * dt)
        Phi = E[n:, n:].T
        Qd = Phi @ E[:n, n:]
        return Phi, 0.5 * (Qd + Qd.T)

    def initial_covariance(self):
        return np.diag([self.p0**2] * 2 + [self.v0**2] * 2 + [self.bias**2] * 2)


def assert_cov_close(actual, desired, rtol=1e-9):
    """Covariances equal to ``rtol`` relative to sqrt(P_ii P_jj) (off-diagonals near 0 included)."""
    actual, desired = np.asarray(actual), np.asarray(desired)
    d = np.sqrt(np.abs(np.diagonal(desired, axis1=-2, axis2=-1)))
    scale = d[..., :, None] * d[..., None, :]
    assert np.all(np.abs(actual - desired) <= rtol * scale), np.max(np.abs(actual - desired) / scale)


def naive_propagation(model, headings_1s, P0):
    """P after each 1-s step, by brute force."""
    P = P0.copy()
    out = [P.copy()]
    steps = {}
    for psi in headings_1s:
        if psi not in steps:
            steps[psi] = model.discretize(psi, 1.0)
        Phi, Q = steps[psi]
        P = Phi @ P @ Phi.T + Q
        out.append(P.copy())
    return np.array(out)


def turning_track(K, m=60, speed=2.5):
    """Headings (1 Hz) of a track with a straight leg, a slow turn and another leg; sample epochs."""
    T = (K - 1) * m
    psi = np.zeros(T + 1)
    t = np.arange(T + 1)
    turn = (t > T // 3) & (t <= T // 3 + 300)
    psi[turn] = np.cumsum(np.full(turn.sum(), np.pi / 300))
    psi[t > T // 3 + 300] = np.pi
    p = np.cumsum(speed * np.stack([np.sin(psi), np.cos(psi)], axis=-1), axis=0)
    idx = np.arange(K) * m
    return psi, p, idx


@pytest.fixture(scope="module")
def tiny_setup():
    model = TinyIns()
    K = 40
    psi, p, idx = turning_track(K)
    ins = ins_interval_transitions(model, interval_headings(psi, idx), 1.0)
    s = along_track_distance(p)[idx]
    return model, psi, p, idx, ins, s


# --------------------------------------------------------------------------- transitions


def test_interval_transitions_match_brute_force_in_turns(tiny_setup):
    model, psi, p, idx, ins, s = tiny_setup
    assert ins.phi.shape == (len(idx) - 1, 6, 6) and ins.n_samples == len(idx)
    P0 = model.initial_covariance()
    brute = naive_propagation(model, psi[:-1], P0)[idx]
    P = P0
    for k in range(1, len(idx)):
        P = ins.phi[k - 1] @ P @ ins.phi[k - 1].T + ins.qd[k - 1]
        assert_cov_close(P, brute[k])


def test_interval_transitions_cache_discretizations(tiny_setup):
    model = TinyIns()
    psi, p, idx = turning_track(40)
    ins_interval_transitions(model, interval_headings(psi, idx), 1.0)
    # one call per distinct heading: 2 legs + 300 turn steps, not 39 x 60
    assert model.calls == len(np.unique(psi[:-1]))
    assert model.calls < 310
    # a heading quantum merges nearly-equal headings
    coarse = TinyIns()
    ins_interval_transitions(coarse, interval_headings(psi, idx), 1.0, heading_quantum_rad=0.05)
    assert coarse.calls < 70


def test_interval_transitions_one_interval_at_a_time_are_the_same_to_the_bit(tiny_setup):
    from gravnav.pcrlb import IntervalTransitionsBuilder

    model, psi, p, idx, ins, s = tiny_setup
    builder = IntervalTransitionsBuilder(TinyIns(), 1.0)
    for hs in interval_headings(psi, idx):
        builder.add(hs)
        assert len(builder) <= len(idx) - 1
    got = builder.result()
    assert len(builder) == len(idx) - 1
    np.testing.assert_array_equal(got.phi, ins.phi)
    np.testing.assert_array_equal(got.qd, ins.qd)
    np.testing.assert_array_equal(got.p0, ins.p0)
    small = IntervalTransitionsBuilder(TinyIns(), 1.0)
    small.MEMO_LIMIT = 5  # a run that turns all day: the memo is dropped, the matrices are the same to the bit
    for hs in interval_headings(psi, idx):
        small.add(hs)
        assert len(small._steps) <= 5 + 60
    np.testing.assert_array_equal(small.result().phi, ins.phi)
    np.testing.assert_array_equal(small.result().qd, ins.qd)
    with pytest.raises(ValueError, match="finite"):
        builder.add([0.1, np.nan])
    with pytest.raises(ValueError, match="dt_sub"):
        IntervalTransitionsBuilder(TinyIns(), 0.0)


def test_the_evaluators_transitions_as_the_samples_come_equal_the_bounds_own():
    from gravnav.experiment.bound import SampleTransitions, accuracy_bounds, bound_inputs
    from gravnav.scenario.config import load_scenario
    from gravnav.scenario.world import build_world
    import dataclasses

    cfg = load_scenario("paper-sim")
    cfg = dataclasses.replace(cfg, trajectory=dataclasses.replace(cfg.trajectory, duration_h=1.0))
    world = build_world(cfg, 2)
    samples = world.matching_samples()
    ahead = SampleTransitions(build_world(cfg, 2, sensors=False))
    for smp in samples:
        assert ahead.add(smp.t)
    assert not ahead.add(samples[3].t)  # one that comes again (or late) is ignored
    trans = ahead.transitions_for(samples)
    own = bound_inputs(world, samples)[2]
    np.testing.assert_array_equal(trans.phi, own.phi)
    np.testing.assert_array_equal(trans.qd, own.qd)
    a = accuracy_bounds(world, samples, score_from=5, per_sample=True)
    b = accuracy_bounds(world, samples, score_from=5, per_sample=True, transitions=trans)
    np.testing.assert_array_equal(a.pop("pcrlb_per_sample_m"), b.pop("pcrlb_per_sample_m"))
    assert a.keys() == b.keys() and all(a[k] == b[k] or a[k] is b[k] for k in a if not isinstance(a[k], np.ndarray))
    assert ahead.transitions_for(samples[:-1]) is None  # not the samples it saw: the bound composes its own
    assert ahead.transitions_for(samples[1:]) is None


def test_interval_transitions_heading_matters():
    model = TinyIns()
    a = ins_interval_transitions(model, [np.zeros(60)], 1.0)
    b = ins_interval_transitions(model, [np.full(60, np.pi / 2)], 1.0)
    assert not np.allclose(a.phi, b.phi)
    with pytest.raises(ValueError, match="dt_sub"):
        ins_interval_transitions(model, [np.zeros(3)], 0.0)


def test_along_track_distance_and_interval_headings():
    p = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 10.0]])
    np.testing.assert_allclose(along_track_distance(p), [0.0, 5.0, 11.0])
    hs = interval_headings(np.arange(7.0), [0, 2, 6])
    assert [h.tolist() for h in hs] == [[0.0, 1.0], [2.0, 3.0, 4.0, 5.0]]
    with pytest.raises(ValueError):
        interval_headings(np.arange(7.0), [0, 9])


# --------------------------------------------------------------------------- recursion


def kalman_covariances(phi, qd, h, r, p0):
    """Textbook KF (predict, then the standard update) with an explicit inverse."""
    P = p0.copy()
    out = []
    for k in range(h.shape[0]):
        if k:
            P = phi[k - 1] @ P @ phi[k - 1].T + qd[k - 1]
        if np.all(np.isfinite(h[k])):
            H = h[k][None, :]
            S = H @ P @ H.T + r
            Kg = P @ H.T @ np.linalg.inv(S)
            P = (np.eye(len(P)) - Kg @ H) @ P
        out.append(P)
    return np.array(out)


def test_recursion_equals_kalman_filter_scalar():
    # x_{k+1} = 0.9 x_k + w, q = 4; z = 2 x + v, r = 1; P0 = 10
    K = 30
    phi = np.full((K - 1, 1, 1), 0.9)
    qd = np.full((K - 1, 1, 1), 4.0)
    h = np.full((K, 1), 2.0)
    C = information_recursion(phi, qd, h, 1.0, np.array([[10.0]]))
    # hand-computed first step: J0 = 1/10 + 4 -> C0 = 10/41
    assert C[0, 0, 0] == pytest.approx(10.0 / 41.0, rel=1e-14)
    np.testing.assert_allclose(C, kalman_covariances(phi, qd, h, 1.0, np.array([[10.0]])), rtol=1e-9)
    # steady state of the scalar Riccati equation
    a, q, g, r = 0.9, 4.0, 2.0, 1.0
    Pp = solve_discrete_are(np.array([[a]]), np.array([[g]]), np.array([[q]]), np.array([[r]]))[0, 0]
    assert C[-1, 0, 0] == pytest.approx(Pp - Pp**2 * g**2 / (g**2 * Pp + r), rel=1e-9)


def test_recursion_equals_kalman_filter_and_information_form_2d():
    rng = np.random.default_rng(3)
    K = 25
    phi = np.stack([np.eye(2) + 0.1 * rng.normal(size=(2, 2)) for _ in range(K - 1)])
    A = rng.normal(size=(K - 1, 2, 2))
    qd = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(2)
    h = rng.normal(size=(K, 2))
    h[7] = np.nan  # a sample off the map
    p0 = np.array([[5.0, 1.0], [1.0, 3.0]])
    C = information_recursion(phi, qd, h, 0.5, p0)
    np.testing.assert_allclose(C, kalman_covariances(phi, qd, h, 0.5, p0), rtol=1e-9, atol=1e-12)
    # the literal information form J_{k+1} = (Q + Phi J^-1 Phi^T)^-1 + h h^T / r
    J = np.linalg.inv(p0) + np.outer(h[0], h[0]) / 0.5
    for k in range(1, K):
        J = np.linalg.inv(qd[k - 1] + phi[k - 1] @ np.linalg.inv(J) @ phi[k - 1].T)
        if k != 7:
            J = J + np.outer(h[k], h[k]) / 0.5
        np.testing.assert_allclose(C[k], np.linalg.inv(J), rtol=1e-9, atol=1e-12)
    # at the NaN sample the bound is the pure prediction
    pred = phi[6] @ C[6] @ phi[6].T + qd[6]
    np.testing.assert_allclose(C[7], pred, rtol=1e-12)


def test_recursion_rejects_bad_inputs():
    with pytest.raises(ValueError, match="p0"):
        information_recursion(np.zeros((1, 1, 1)), np.zeros((1, 1, 1)), np.ones((2, 1)), 1.0, np.array([[np.inf]]))
    with pytest.raises(ValueError, match="r must"):
        information_recursion(np.zeros((1, 1, 1)), np.zeros((1, 1, 1)), np.ones((2, 1)), 0.0, np.eye(1))
    with pytest.raises(ValueError, match="K-1"):
        information_recursion(np.zeros((3, 1, 1)), np.zeros((3, 1, 1)), np.ones((2, 1)), 1.0, np.eye(1))


# --------------------------------------------------------------------------- bounds


def sinusoidal_gradient(s, amplitude=5e-3, wavelength=8000.0):
    """A gradient [mGal/m] of constant magnitude rotating slowly along track."""
    ang = 2.0 * np.pi * s / wavelength
    return amplitude * np.stack([np.cos(ang), np.sin(ang)], axis=-1)


def test_zero_gradient_gives_the_ins_covariance_growth(tiny_setup):
    model, psi, p, idx, ins, s = tiny_setup
    K = len(idx)
    brute = naive_propagation(model, psi[:-1], model.initial_covariance())[idx][:, :2, :2]
    for bound in (
        pcrlb_full_state(ins, np.zeros((K, 2)), s),
        pcrlb_full_state(ins, np.zeros((K, 2)), s, bias_sigma_mgal=10.0),
        pcrlb_white(ins, np.zeros((K, 2))),
        pcrlb_white(ins, np.full((K, 2), np.nan)),
    ):
        assert_cov_close(bound.position_covariance, brute)
    # the INS error grows: the bound is not trivially small
    assert np.sqrt(np.trace(brute[-1])) > 5 * np.sqrt(np.trace(brute[0]))


def test_larger_gradient_gives_a_smaller_bound(tiny_setup):
    model, psi, p, idx, ins, s = tiny_setup
    g = sinusoidal_gradient(s)
    prev = None
    for scale in (0.0, 0.5, 1.0, 2.0, 4.0):
        b = pcrlb_full_state(ins, scale * g, s).rmse_bound_m
        if prev is not None:
            assert np.all(b <= prev * (1 + 1e-12))
            assert b[-1] < 0.9 * prev[-1]
        prev = b


def test_full_state_is_less_optimistic_than_white(tiny_setup):
    model, psi, p, idx, ins, s = tiny_setup
    g = sinusoidal_gradient(s)
    full = pcrlb_full_state(ins, g, s, sigma_map_mgal=1.0, map_corr_m=5000.0, sigma_v_mgal=0.5, match_start=10)
    white = pcrlb_white(ins, g, sigma_map_mgal=1.0, sigma_v_mgal=0.5, match_start=10)
    assert full.label == "full-state" and "optimistic" in white.label
    assert np.all(full.rmse_bound_m[10:] >= white.rmse_bound_m[10:])
    ratio = full.pcrlb_rmse_m / white.pcrlb_rmse_m
    assert 1.05 < ratio < 1.6, ratio


def test_white_map_error_limit_of_the_full_state_bound(tiny_setup):
    # map correlation distance -> 0: the Gauss-Markov map error is white, both bounds coincide
    model, psi, p, idx, ins, s = tiny_setup
    g = sinusoidal_gradient(s)
    full = pcrlb_full_state(ins, g, s, sigma_map_mgal=1.0, map_corr_m=1e-9, sigma_v_mgal=0.5)
    white = pcrlb_white(ins, g, sigma_map_mgal=1.0, sigma_v_mgal=0.5)
    np.testing.assert_allclose(full.position_covariance, white.position_covariance, rtol=1e-8)
    # and a perfectly correlated map error over a very long distance is a bias state
    biased = pcrlb_white(ins, g, sigma_map_mgal=0.0, sigma_v_mgal=0.5, bias_sigma_mgal=1.0)
    const = pcrlb_full_state(ins, g, s, sigma_map_mgal=1.0, map_corr_m=1e30, sigma_v_mgal=0.5)
    np.testing.assert_allclose(const.position_covariance, biased.position_covariance, rtol=1e-8)


def test_bias_state_and_larger_map_error_only_loosen_the_bound(tiny_setup):
    model, psi, p, idx, ins, s = tiny_setup
    g = sinusoidal_gradient(s)
    base = pcrlb_full_state(ins, g, s).rmse_bound_m
    with_bias = pcrlb_full_state(ins, g, s, bias_sigma_mgal=10.0).rmse_bound_m
    noisier = pcrlb_full_state(ins, g, s, sigma_map_mgal=2.0).rmse_bound_m
    assert np.all(with_bias >= base * (1 - 1e-12)) and with_bias[-1] > base[-1]
    assert np.all(noisier >= base * (1 - 1e-12)) and noisier[-1] > base[-1]


def test_full_state_bound_is_the_mse_of_the_optimal_filter_in_a_linear_world():
    """Monte Carlo: on a linear map (constant gradient) the world is linear-Gaussian, so
    the bound is attained by the Kalman filter; simulate the world independently at 1 Hz."""
    rng = np.random.default_rng(11)
    model = TinyIns()
    K, m, speed, ell, sig_m, sig_v = 30, 60, 2.5, 3000.0, 1.0, 0.5
    psi, p, idx = turning_track(K, m, speed)
    s = along_track_distance(p)[idx]
    g = np.array([4e-3, -3e-3])
    N = 3000
    # world: INS error at 1 Hz, map error Gauss-Markov along track, white noise
    P0 = model.initial_covariance()
    x = rng.standard_normal((N, 6)) * np.sqrt(np.diag(P0))
    steps = {}
    X = [x]
    for k in range(len(psi) - 1):
        if psi[k] not in steps:
            Phi, Q = model.discretize(psi[k], 1.0)
            w, V = np.linalg.eigh(Q)
            steps[psi[k]] = (Phi, V * np.sqrt(np.clip(w, 0, None)))
        Phi, L = steps[psi[k]]
        x = x @ Phi.T + rng.standard_normal((N, 6)) @ L.T
        X.append(x)
    dp = np.array(X)[idx][:, :, :2]  # (K, N, 2)
    a = np.exp(-np.diff(s) / ell)
    e = np.empty((K, N))
    e[0] = sig_m * rng.standard_normal(N)
    for k in range(1, K):
        e[k] = a[k - 1] * e[k - 1] + sig_m * np.sqrt(1 - a[k - 1] ** 2) * rng.standard_normal(N)
    # y = z - g . p_ins = -g . dp + e + v
    y = -(dp @ g) + e + sig_v * rng.standard_normal((K, N))

    ins = ins_interval_transitions(model, interval_headings(psi, idx), 1.0)
    bound = pcrlb_full_state(ins, np.tile(g, (K, 1)), s, sigma_map_mgal=sig_m, map_corr_m=ell, sigma_v_mgal=sig_v)
    # the optimal (Kalman) filter on [dx_INS, e], gains shared by all runs
    n = 7
    H = np.concatenate([-g, np.zeros(4), [1.0]])
    P = np.zeros((n, n))
    P[:6, :6] = P0
    P[6, 6] = sig_m**2
    xh = np.zeros((N, n))
    mse = []
    for k in range(K):
        if k:
            F = np.zeros((n, n))
            F[:6, :6] = ins.phi[k - 1]
            F[6, 6] = a[k - 1]
            Q = np.zeros((n, n))
            Q[:6, :6] = ins.qd[k - 1]
            Q[6, 6] = sig_m**2 * (1 - a[k - 1] ** 2)
            P = F @ P @ F.T + Q
            xh = xh @ F.T
        S = H @ P @ H + sig_v**2
        Kg = P @ H / S
        xh = xh + np.outer(y[k] - xh @ H, Kg)
        P = P - np.outer(Kg, H @ P)
        np.testing.assert_allclose(P, bound.covariance[k], rtol=1e-7, atol=1e-14)
        mse.append(np.mean(np.sum((xh[:, :2] - dp[k]) ** 2, axis=1)))
    mse = np.array(mse)
    tr = np.trace(bound.position_covariance, axis1=1, axis2=2)
    # sampling error of a mean of N chi-square-like terms: ~ sqrt(2/N) = 2.6%
    np.testing.assert_allclose(mse[5:], tr[5:], rtol=0.12)
    assert np.mean(mse[5:] / tr[5:]) == pytest.approx(1.0, abs=0.04)


def test_random_walk_bound_matches_the_riccati_steady_state():
    # gradient along east, Q diagonal: east decouples (scalar Riccati), north grows linearly
    K = 400
    gx, q_e, q_n, sig_v = 5e-3, 15.0**2, 10.0**2, 0.5
    grad = np.tile([gx, 0.0], (K, 1))
    Q = np.tile(np.diag([q_e, q_n]), (K, 1, 1))
    P0 = np.diag([500.0**2, 200.0**2])
    b = pcrlb_random_walk_2d(grad, Q, P0, sig_v, match_start=100)
    assert "diagnostic" in b.label
    Pp = solve_discrete_are(np.eye(1), np.array([[gx]]), np.array([[q_e]]), np.array([[sig_v**2]]))[0, 0]
    # closed form of the predicted steady state: P^2 - q P - q r / g^2 = 0
    r = sig_v**2
    assert Pp == pytest.approx(0.5 * (q_e + np.sqrt(q_e**2 + 4 * q_e * r / gx**2)), rel=1e-9)
    P_ss = Pp - Pp**2 * gx**2 / (gx**2 * Pp + r)
    assert b.position_covariance[-1, 0, 0] == pytest.approx(P_ss, rel=1e-9)
    np.testing.assert_allclose(b.position_covariance[:, 1, 1], P0[1, 1] + q_n * np.arange(K), rtol=1e-12)
    np.testing.assert_allclose(b.position_covariance[:, 0, 1], 0.0, atol=1e-9)
    # the rmse summary is sqrt(mean trace) over k >= match_start
    tr = b.position_covariance[100:, 0, 0] + b.position_covariance[100:, 1, 1]
    assert b.pcrlb_rmse_m == pytest.approx(np.sqrt(np.mean(tr)), rel=1e-12)
    assert pcrlb_rmse(b.position_covariance, 100) == b.pcrlb_rmse_m
    np.testing.assert_allclose(b.rmse_bound_m, np.sqrt(np.trace(b.position_covariance, axis1=1, axis2=2)))


def test_random_walk_2d_with_a_rotating_gradient_is_bounded():
    K = 300
    s = np.arange(K) * 150.0
    grad = sinusoidal_gradient(s)  # |g| = 5e-3 mGal/m, direction rotating
    q, r, g = 100.0, 0.25, 5e-3
    Q = np.tile(np.eye(2) * q, (K, 1, 1))
    b = pcrlb_random_walk_2d(grad, Q, np.eye(2) * 1e6, np.sqrt(r))
    # lower limit: each axis at best sees the full gradient every step (scalar steady state)
    Pp = 0.5 * (q + np.sqrt(q * q + 4 * q * r / g**2))
    per_axis = Pp * r / (g * g * Pp + r)
    tail = b.rmse_bound_m[K // 2 :]
    assert np.all(tail > np.sqrt(2 * per_axis))
    assert np.all(tail < 1.5 * np.sqrt(2 * per_axis))  # bounded, not a random walk
    assert b.rmse_bound_m[0] > 900.0  # the first sample only sees one direction


def test_bounds_validate_their_arguments(tiny_setup):
    model, psi, p, idx, ins, s = tiny_setup
    K = len(idx)
    g = np.zeros((K, 2))
    with pytest.raises(ValueError, match="grad"):
        pcrlb_full_state(ins, np.zeros((K - 1, 2)), s)
    with pytest.raises(ValueError, match="distance"):
        pcrlb_full_state(ins, g, s[:-1])
    with pytest.raises(ValueError, match="map_corr_m"):
        pcrlb_full_state(ins, g, s, map_corr_m=0.0)
    with pytest.raises(ValueError, match="sigma_v_mgal"):
        pcrlb_full_state(ins, g, s, sigma_v_mgal=0.0)
    with pytest.raises(ValueError, match="sigma_map_mgal"):
        pcrlb_white(ins, g, sigma_map_mgal=-1.0)
    with pytest.raises(ValueError, match="P0"):
        pcrlb_white(ins, g, P0=np.eye(2))
    with pytest.raises(ValueError, match="match_start"):
        pcrlb_white(ins, g, match_start=K)
    with pytest.raises(ValueError, match="Q_steps"):
        pcrlb_random_walk_2d(g, np.zeros((K, 3, 3)), np.eye(2), 0.5)
    with pytest.raises(ValueError, match="sigma_v"):
        pcrlb_random_walk_2d(g, np.zeros((K, 2, 2)), np.eye(2), 0.0)
    bad = IntervalTransitions(phi=ins.phi, qd=ins.qd, p0=np.full((6, 6), np.inf))
    with pytest.raises(ValueError, match="p0"):
        pcrlb_white(bad, g)


# --------------------------------------------------------------------------- the simulator's model


def test_zero_gradient_full_state_bound_is_the_simulators_ins_covariance():
    """With the world's InsErrorModel the bound's INS part is exactly the simulator's P_INS."""
    from gravnav.world.ins import InsErrorModel, InsGrade, simulate_ins
    from gravnav.world.trajectory import lawnmower

    model = InsErrorModel(InsGrade(), 30.0)
    traj = lawnmower(origin=[0.0, 0.0], leg_length_m=4000.0, leg_spacing_m=1000.0, n_legs=3, speed_ms=2.5)
    sol = simulate_ins(traj, model, np.random.default_rng(0), process_noise=False)
    idx = np.arange(0, len(traj), 60)
    ins = ins_interval_transitions(model, interval_headings(traj.heading, idx), traj.dt)
    assert ins.n_states == 12
    s = along_track_distance(traj.p)[idx]
    K = len(idx)
    b = pcrlb_full_state(ins, np.zeros((K, 2)), s, bias_sigma_mgal=5.0)
    assert b.covariance.shape == (K, 14, 14)
    assert_cov_close(b.position_covariance, sol.P_ins[idx], rtol=1e-9)
    # with a 5 mGal/km gradient the bound drops far below the INS covariance
    g = sinusoidal_gradient(s)
    full = pcrlb_full_state(ins, g, s, match_start=30)
    white = pcrlb_white(ins, g, match_start=30)
    ins_rms = pcrlb_rmse(sol.P_ins[idx], 30)
    assert white.pcrlb_rmse_m < full.pcrlb_rmse_m < 0.8 * ins_rms


# --------------------------------------------------- second-order map error
def test_second_order_map_error_limits(tiny_setup):
    """gm2: no gradient = the INS growth; a very long 1/e distance = a datum bias; one more state."""
    model, psi, p, idx, ins, s = tiny_setup
    K = len(idx)
    brute = naive_propagation(model, psi[:-1], model.initial_covariance())[idx][:, :2, :2]
    flat = pcrlb_full_state(ins, np.zeros((K, 2)), s, map_error_model="gm2")
    assert_cov_close(flat.position_covariance, brute)
    assert flat.covariance.shape[-1] == pcrlb_full_state(ins, np.zeros((K, 2)), s).covariance.shape[-1] + 1
    g = sinusoidal_gradient(s)
    biased = pcrlb_white(ins, g, sigma_map_mgal=0.0, sigma_v_mgal=0.5, bias_sigma_mgal=1.0)
    const = pcrlb_full_state(ins, g, s, sigma_map_mgal=1.0, map_corr_m=1e30, sigma_v_mgal=0.5, map_error_model="gm2")
    np.testing.assert_allclose(const.position_covariance, biased.position_covariance, rtol=1e-6)


def test_a_smooth_map_error_is_more_predictable_than_a_rough_one(tiny_setup):
    """Same sigma and 1/e distance: the second-order error barely changes per interval, so it costs less position."""
    model, psi, p, idx, ins, s = tiny_setup
    g = sinusoidal_gradient(s)
    rough = pcrlb_full_state(ins, g, s, sigma_map_mgal=1.0, map_corr_m=5000.0, sigma_v_mgal=0.1, match_start=10)
    smooth = pcrlb_full_state(ins, g, s, sigma_map_mgal=1.0, map_corr_m=5000.0, sigma_v_mgal=0.1, match_start=10,
                              map_error_model="gm2")
    white = pcrlb_white(ins, g, sigma_map_mgal=1.0, sigma_v_mgal=0.1, match_start=10)
    print(f"tiny track: first-order {rough.pcrlb_rmse_m:.1f} m, second-order {smooth.pcrlb_rmse_m:.1f} m, "
          f"white {white.pcrlb_rmse_m:.1f} m")
    assert smooth.pcrlb_rmse_m < rough.pcrlb_rmse_m
    with pytest.raises(ValueError, match="map_error_model"):
        pcrlb_full_state(ins, g, s, map_error_model="gm7")
