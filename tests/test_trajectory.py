"""Tests for gravnav.world.trajectory (ALGORITHM.md §2: waypoints / lawnmower, smooth turns)."""

import numpy as np
import pytest

from gravnav.conventions import knots_to_ms
from gravnav.world.trajectory import (
    Trajectory,
    from_track_points,
    lawnmower,
    lawnmower_for_duration,
    waypoint_track,
)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _check_kinematics(tr: Trajectory, speed, radius):
    """Constant speed, continuous heading, velocity consistent with positions and heading."""
    assert np.allclose(tr.speed, speed, atol=1e-6, rtol=0)
    dpsi = np.diff(tr.heading)
    assert np.max(np.abs(dpsi)) <= speed / radius * tr.dt + 1e-9
    # velocity is the unit vector of the heading times the speed
    assert np.allclose(tr.v, speed * np.stack([np.sin(tr.heading), np.cos(tr.heading)], -1), atol=1e-9)
    # positions advance by the velocity: the midpoint rule errs by O(v dt delta^2) inside
    # arcs and O(v dt delta) where a step straddles a line/arc junction, delta = v dt / r
    mid_v = 0.5 * (tr.v[1:] + tr.v[:-1])
    step = np.diff(tr.p, axis=0)
    delta = speed * tr.dt / radius
    assert np.max(np.abs(step - mid_v * tr.dt)) < 0.2 * speed * tr.dt * delta + 1e-9


def test_waypoint_track_square_corner_geometry():
    v, r = 2.5, 500.0
    last = [4000.0 + 3000 * np.sin(np.pi / 4), 5000 - 3000 * np.cos(np.pi / 4)]
    pts = np.array([[0.0, 0.0], [0.0, 5000.0], [4000.0, 5000.0], last])
    tr = waypoint_track(pts, speed_ms=v, dt=1.0, turn_radius_m=r)
    _check_kinematics(tr, v, r)
    # turns: +90 deg at the first corner, +45 deg at the second (both right turns)
    turns = np.array([np.pi / 2, np.pi / 4])
    legs = np.array([5000.0, 4000.0, 3000.0])
    analytic = legs.sum() - np.sum(2 * r * np.tan(turns / 2)) + np.sum(r * turns)
    assert tr.t[-1] * v == pytest.approx(analytic, abs=v * 1.0)
    assert tr.path_length == pytest.approx(tr.t[-1] * v, rel=1e-5)
    # starts at the first waypoint, ends within one step of the last
    assert np.allclose(tr.p[0], pts[0])
    assert np.hypot(*(tr.p[-1] - pts[-1])) <= v * 1.0 + 1e-9
    # initial heading north, final heading 135 deg
    assert tr.heading[0] == pytest.approx(0.0)
    assert _wrap(tr.heading[-1] - 3 * np.pi / 4) == pytest.approx(0.0, abs=1e-12)
    # the fillet of a 90 deg corner passes r (sqrt 2 - 1) from the corner
    dmin = np.min(np.hypot(*(tr.p - pts[1]).T))
    assert dmin == pytest.approx(r * (np.sqrt(2) - 1), abs=0.01)
    # straight legs: the first leg is exactly on x = 0 until the fillet begins (y = 5000 - r)
    first = tr.p[:, 1] < 5000 - r - 1.0
    assert np.allclose(tr.p[first & (tr.t < 1500), 0], 0.0, atol=1e-9)


def test_waypoint_track_left_turn_and_heading_unwrapped():
    # heading crosses +-pi: south-west then south-east (a left turn through south)
    pts = np.array([[0.0, 0.0], [-3000.0, -3000.0], [0.0, -6000.0]])
    tr = waypoint_track(pts, speed_ms=3.0, dt=2.0, turn_radius_m=300.0)
    _check_kinematics(tr, 3.0, 300.0)
    assert tr.heading[0] == pytest.approx(-3 * np.pi / 4)
    # left turn of 90 deg: heading decreases continuously by pi/2
    assert tr.heading[-1] - tr.heading[0] == pytest.approx(-np.pi / 2, abs=1e-9)


def test_waypoint_track_rejects_bad_inputs():
    with pytest.raises(ValueError, match="turn_radius_m"):
        waypoint_track([[0, 0], [0, 600], [600, 600]], speed_ms=2.0, turn_radius_m=1000.0)
    with pytest.raises(ValueError, match="U-turn"):
        waypoint_track([[0, 0], [0, 5000], [0, 0]], speed_ms=2.0)
    with pytest.raises(ValueError, match="speed_ms"):
        waypoint_track([[0, 0], [0, 5000]], speed_ms=0.0)
    with pytest.raises(ValueError, match="points"):
        waypoint_track([[0, 0]], speed_ms=2.0)


@pytest.mark.parametrize("radius", [None, 300.0])
def test_lawnmower_legs_parallel_and_spaced(radius):
    v, L, S, n = knots_to_ms(5.0), 6000.0, 1000.0, 4
    tr = lawnmower(
        origin=[100.0, -200.0], leg_length_m=L, leg_spacing_m=S, n_legs=n, speed_ms=v, dt=1.0, turn_radius_m=radius
    )
    r = S / 2 if radius is None else radius
    _check_kinematics(tr, v, r)
    analytic = n * L + (n - 1) * (np.pi * r + (S - 2 * r))
    assert tr.t[-1] * v == pytest.approx(analytic, abs=v)
    # straight samples: heading exactly north or south; x on the leg lines 100 + i S
    straight = np.isclose(np.cos(tr.heading) ** 2, 1.0, rtol=0, atol=1e-12)
    x = tr.p[straight, 0]
    leg_index = np.rint((x - 100.0) / S)
    assert np.allclose(x, 100.0 + leg_index * S, atol=1e-6)
    assert set(leg_index.astype(int)) == set(range(n))
    # legs alternate north / south, each spans y in [-200, -200 + L]
    for i in range(n):
        sel = straight & np.isclose(tr.p[:, 0], 100.0 + i * S, atol=1e-6)
        vn = tr.v[sel, 1]
        assert np.all(np.sign(vn) == (1 if i % 2 == 0 else -1))
        y = tr.p[sel, 1]
        assert y.min() >= -200.0 - 1e-6 and y.max() <= -200.0 + L + 1e-6
        if i < n - 1:
            assert y.max() - y.min() == pytest.approx(L, abs=2 * v)  # samples fall within v dt of each end
    # never beyond the turn bulge
    assert tr.p[:, 1].max() <= -200.0 + L + r + 1e-6


def test_lawnmower_rotated_and_left():
    v, L, S = 2.0, 3000.0, 800.0
    tr = lawnmower(
        origin=[0, 0], leg_length_m=L, leg_spacing_m=S, n_legs=3, heading_deg=30.0, speed_ms=v, first_turn="left"
    )
    _check_kinematics(tr, v, S / 2)
    u = np.array([np.sin(np.deg2rad(30)), np.cos(np.deg2rad(30))])
    left = np.array([-u[1], u[0]])
    straight = np.abs(np.gradient(tr.heading)) < 1e-12
    off = tr.p[straight] @ left
    idx = np.rint(off / S)
    assert np.allclose(off, idx * S, atol=1e-6)
    assert set(idx.astype(int)) == {0, 1, 2}
    assert tr.heading[0] == pytest.approx(np.deg2rad(30))


def test_lawnmower_rejects_large_radius():
    with pytest.raises(ValueError, match="turn_radius_m"):
        lawnmower(origin=[0, 0], leg_length_m=1000, leg_spacing_m=500, n_legs=2, speed_ms=2, turn_radius_m=300)
    with pytest.raises(ValueError, match="n_legs"):
        lawnmower(origin=[0, 0], leg_length_m=1000, leg_spacing_m=500, n_legs=0, speed_ms=2)


def test_lawnmower_for_duration_eight_hours():
    v = knots_to_ms(5.0)
    tr = lawnmower_for_duration(8 * 3600.0, origin=[0, 0], leg_length_m=10_000, leg_spacing_m=2000, speed_ms=v)
    assert tr.t[0] == 0.0 and tr.t[-1] == 8 * 3600.0
    assert len(tr) == 8 * 3600 + 1
    assert np.allclose(tr.speed, v, atol=1e-6)
    assert tr.duration == 8 * 3600.0


def test_from_track_points_linear_resampling():
    rng = np.random.default_rng(3)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(5.0, 40.0, 50))])
    vel = np.array([1.5, -2.0])
    p = np.array([10.0, 20.0]) + t[:, None] * vel
    tr = from_track_points(p, t, dt=1.0)
    assert tr.t[0] == 0.0 and tr.dt == 1.0
    assert tr.t[-1] == np.floor(t[-1])
    assert np.allclose(tr.p, np.array([10.0, 20.0]) + tr.t[:, None] * vel, atol=1e-9)
    assert np.allclose(tr.v, vel, atol=1e-9)
    assert np.allclose(tr.heading, np.arctan2(1.5, -2.0))


def test_from_track_points_stationary_keeps_heading():
    t = np.array([0.0, 10.0, 20.0, 30.0])
    p = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [10.0, 0.0]])  # east, then stop
    tr = from_track_points(p, t, dt=1.0)
    assert np.allclose(tr.heading, np.pi / 2)
    assert np.allclose(tr.v[-5:], 0.0)
    with pytest.raises(ValueError, match="increasing"):
        from_track_points(p, np.array([0.0, 10.0, 10.0, 30.0]))


def test_trajectory_validates_shapes_and_truncates():
    with pytest.raises(ValueError, match="p must have shape"):
        Trajectory(t=np.arange(3.0), p=np.zeros((2, 2)), v=np.zeros((3, 2)), heading=np.zeros(3))
    tr = Trajectory(t=np.arange(10.0), p=np.zeros((10, 2)), v=np.zeros((10, 2)), heading=np.zeros(10))
    assert len(tr.truncated(4.5)) == 5
    with pytest.raises(ValueError):
        tr.truncated(-1.0)
    with pytest.raises(ValueError):  # frozen arrays
        tr.p[0, 0] = 1.0
