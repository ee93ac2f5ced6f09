"""True vehicle trajectories of the simulated world (ALGORITHM.md §1, §2).

A :class:`Trajectory` is the *truth*: time, position, velocity and heading sampled
on a uniform grid ``t_k = t_0 + k dt``. Positions are local ENU metres
(``p[:, 0]`` east, ``p[:, 1]`` north), heading ``psi`` is clockwise from north
(:mod:`gravnav.conventions`).

Geometry
--------
Synthetic tracks are built from a chain of path segments parametrized by arc
length ``s`` and sampled at ``s_k = v t_k`` (constant speed ``v``):

* straight line from ``a`` on heading ``psi``: ``p(s) = a + s u(psi)``,
  ``u(psi) = [sin psi, cos psi]``;
* circular arc of radius ``r`` entered on heading ``psi_0``, turning right
  (``sigma = +1``, clockwise, heading increasing) or left (``sigma = -1``):
  ``psi(s) = psi_0 + sigma s / r``, centre ``c = a + sigma r n(psi_0)`` with the
  starboard normal ``n(psi) = [cos psi, -sin psi]``, and
  ``p(s) = c - sigma r n(psi(s))``.

Position, velocity ``v u(psi(s))`` and heading are evaluated analytically, so the
speed is exactly constant and the heading rate is ``0`` on legs and ``v / r``
in turns.

* :func:`waypoint_track` joins straight legs between waypoints with fillet arcs
  tangent to both legs: for a turn of ``|Delta psi|`` at a waypoint the arc starts
  ``d = r tan(|Delta psi| / 2)`` before it and ends ``d`` after it, length
  ``r |Delta psi|``.
* :func:`lawnmower` runs parallel legs joined by U-turns: two quarter arcs of
  radius ``r`` with a straight crossing of length ``spacing - 2 r`` between them
  (a semicircle when ``r = spacing / 2``, the default).
* :func:`from_track_points` resamples a real track (e.g. a ship's navigation)
  at ``dt`` by linear interpolation of the positions; velocity by central
  differences of the resampled positions; heading from the velocity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gravnav.conventions import heading_to_unit, unit_to_heading

__all__ = [
    "Trajectory",
    "waypoint_track",
    "lawnmower",
    "lawnmower_for_duration",
    "from_track_points",
]


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A true trajectory sampled at a uniform time step.

    Parameters
    ----------
    t : ndarray, shape (K,)
        Time [s], uniformly spaced, strictly increasing.
    p : ndarray, shape (K, 2)
        Position east/north [m].
    v : ndarray, shape (K, 2)
        Velocity east/north [m/s].
    heading : ndarray, shape (K,)
        Heading [rad, clockwise from north], unwrapped (continuous, may leave
        ``(-pi, pi]``).
    """

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    heading: np.ndarray

    def __post_init__(self):
        t = np.asarray(self.t, dtype=float)
        p = np.asarray(self.p, dtype=float)
        v = np.asarray(self.v, dtype=float)
        h = np.asarray(self.heading, dtype=float)
        if t.ndim != 1 or t.size < 1:
            raise ValueError(f"t must be a non-empty 1-D array, got shape {t.shape}")
        k = t.size
        if p.shape != (k, 2):
            raise ValueError(f"p must have shape ({k}, 2), got {p.shape}")
        if v.shape != (k, 2):
            raise ValueError(f"v must have shape ({k}, 2), got {v.shape}")
        if h.shape != (k,):
            raise ValueError(f"heading must have shape ({k},), got {h.shape}")
        if k > 1 and not np.all(np.diff(t) > 0):
            raise ValueError("t must be strictly increasing")
        for name, arr in (("t", t), ("p", p), ("v", v), ("heading", h)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return self.t.size

    @property
    def dt(self) -> float:
        """Time step [s] (``t[1] - t[0]``; 0 for a single sample)."""
        return float(self.t[1] - self.t[0]) if self.t.size > 1 else 0.0

    @property
    def speed(self) -> np.ndarray:
        """Speed over ground, shape (K,) [m/s]."""
        return np.hypot(self.v[:, 0], self.v[:, 1])

    @property
    def duration(self) -> float:
        """``t[-1] - t[0]`` [s]."""
        return float(self.t[-1] - self.t[0])

    @property
    def path_length(self) -> float:
        """Length of the sampled polyline [m]."""
        return float(np.sum(np.hypot(*np.diff(self.p, axis=0).T))) if self.t.size > 1 else 0.0

    def truncated(self, t_end: float) -> "Trajectory":
        """The samples with ``t <= t_end`` (+1e-9 s)."""
        keep = self.t <= t_end + 1e-9
        if not np.any(keep):
            raise ValueError(f"t_end={t_end} is before the first sample t={self.t[0]}")
        return Trajectory(t=self.t[keep], p=self.p[keep], v=self.v[keep], heading=self.heading[keep])


# --------------------------------------------------------------------------- segments


@dataclass(frozen=True)
class _Segment:
    """A line (``sigma = 0``) or an arc (``sigma = +-1``) starting at ``a`` on heading ``psi0``."""

    a: np.ndarray
    psi0: float
    length: float
    sigma: int = 0
    radius: float = np.inf

    def evaluate(self, s: np.ndarray):
        """Position (n, 2) and heading (n,) at arc lengths ``s`` (n,) from the segment start."""
        if self.sigma == 0:
            u = heading_to_unit(self.psi0)
            return self.a + s[:, None] * u, np.full(s.shape, self.psi0)
        sg, r = self.sigma, self.radius
        n0 = np.array([np.cos(self.psi0), -np.sin(self.psi0)])
        c = self.a + sg * r * n0
        psi = self.psi0 + sg * s / r
        n = np.stack([np.cos(psi), -np.sin(psi)], axis=-1)
        return c - sg * r * n, psi

    @property
    def end(self):
        """(end position (2,), end heading)."""
        p, psi = self.evaluate(np.array([self.length]))
        return p[0], float(psi[0])


def _line(a, psi, length) -> _Segment:
    return _Segment(a=np.asarray(a, dtype=float), psi0=float(psi), length=float(length))


def _arc(a, psi0, radius, sweep) -> _Segment:
    """Arc from ``a`` entered on ``psi0``; ``sweep`` [rad] > 0 turns right (clockwise)."""
    return _Segment(
        a=np.asarray(a, dtype=float),
        psi0=float(psi0),
        length=float(radius * abs(sweep)),
        sigma=1 if sweep > 0 else -1,
        radius=float(radius),
    )


def _sample_segments(segments: list[_Segment], speed_ms: float, dt: float) -> Trajectory:
    """Sample a segment chain at constant speed: ``t_k = k dt`` while ``v t_k <= total length``."""
    lengths = np.array([seg.length for seg in segments])
    total = float(lengths.sum())
    n = int(np.floor(total / (speed_ms * dt) + 1e-9)) + 1
    t = np.arange(n) * dt
    s = np.minimum(t * speed_ms, total)
    starts = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    idx = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(segments) - 1)
    p = np.empty((n, 2))
    psi = np.empty(n)
    for i, seg in enumerate(segments):  # loop over a handful of segments, vectorized over samples
        sel = idx == i
        if np.any(sel):
            p[sel], psi[sel] = seg.evaluate(s[sel] - starts[i])
    v = speed_ms * heading_to_unit(psi)
    return Trajectory(t=t, p=p, v=v, heading=psi)


def _wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _check_positive(name, value):
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")


# --------------------------------------------------------------------------- constructors


def waypoint_track(points, *, speed_ms: float, dt: float = 1.0, turn_radius_m: float = 500.0) -> Trajectory:
    """Straight legs between waypoints joined by circular fillet turns.

    Parameters
    ----------
    points : array_like, shape (M, 2)
        Waypoints east/north [m], M >= 2. The track starts at the first and ends
        (within one step ``speed_ms * dt``) at the last; intermediate waypoints are
        cut by the turn arcs.
    speed_ms : float
        Constant speed [m/s].
    dt : float
        Sample interval [s].
    turn_radius_m : float
        Turn radius [m]. Must leave room on every leg for the fillets at both
        ends; U-turns (a reversal of direction at a waypoint) are not allowed.

    Returns
    -------
    Trajectory
        Sampled at ``t = 0, dt, ...`` while the path length is not exceeded.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2:
        raise ValueError(f"points must have shape (M >= 2, 2), got {pts.shape}")
    _check_positive("speed_ms", speed_ms)
    _check_positive("dt", dt)
    _check_positive("turn_radius_m", turn_radius_m)
    d = np.diff(pts, axis=0)
    leg = np.hypot(d[:, 0], d[:, 1])
    if np.any(leg <= 0):
        raise ValueError("points must not repeat consecutively")
    psi = unit_to_heading(d)
    turn = _wrap(np.diff(psi))  # (M-2,) signed turn at each interior waypoint, > 0 = right
    if np.any(np.abs(turn) > np.pi - 1e-6):
        raise ValueError("a waypoint reverses the direction of travel (U-turn); add an intermediate waypoint")
    tangent = turn_radius_m * np.tan(np.abs(turn) / 2.0)
    cut = np.zeros(leg.size + 1)  # cut[i] = fillet tangent length at point i (0 at the ends)
    cut[1:-1] = tangent
    straight = leg - cut[:-1] - cut[1:]
    if np.any(straight < -1e-6):
        raise ValueError(
            f"turn_radius_m={turn_radius_m} is too large for the legs (the fillets overlap); "
            "use a smaller radius or longer legs"
        )
    straight = np.maximum(straight, 0.0)
    segments: list[_Segment] = []
    for i in range(leg.size):
        u = heading_to_unit(psi[i])
        start = pts[i] + cut[i] * u
        if straight[i] > 0:
            segments.append(_line(start, psi[i], straight[i]))
        if i < turn.size and turn[i] != 0.0:
            segments.append(_arc(pts[i + 1] - cut[i + 1] * u, psi[i], turn_radius_m, turn[i]))
    # make the heading continuous (unwrapped) along the chain
    return _sample_segments(_unwrap_segments(segments), speed_ms, dt)


def _unwrap_segments(segments: list[_Segment]) -> list[_Segment]:
    out = []
    prev_end = None
    for seg in segments:
        psi0 = seg.psi0 if prev_end is None else prev_end + _wrap(seg.psi0 - prev_end)
        seg = _Segment(a=seg.a, psi0=psi0, length=seg.length, sigma=seg.sigma, radius=seg.radius)
        out.append(seg)
        prev_end = psi0 + (seg.sigma * seg.length / seg.radius if seg.sigma else 0.0)
    return out


def lawnmower(
    *,
    origin,
    leg_length_m: float,
    leg_spacing_m: float,
    n_legs: int,
    heading_deg: float = 0.0,
    speed_ms: float,
    dt: float = 1.0,
    turn_radius_m: float | None = None,
    first_turn: str = "right",
) -> Trajectory:
    """Parallel survey legs joined by U-turns.

    Parameters
    ----------
    origin : array_like, shape (2,)
        Start of the first leg, east/north [m].
    leg_length_m : float
        Length of each straight leg [m].
    leg_spacing_m : float
        Perpendicular distance between consecutive legs [m].
    n_legs : int
        Number of legs (>= 1).
    heading_deg : float
        Direction of the first leg [deg, clockwise from north]; legs alternate
        between this heading and its reverse.
    speed_ms : float
        Constant speed [m/s].
    dt : float
        Sample interval [s].
    turn_radius_m : float or None
        Turn radius [m], ``0 < r <= leg_spacing_m / 2``; default
        ``leg_spacing_m / 2`` (semicircular turns). A smaller radius inserts a
        straight crossing of ``leg_spacing_m - 2 r`` between two quarter arcs.
    first_turn : {"right", "left"}
        Side to which the pattern advances (the direction of the first turn).
    """
    o = np.asarray(origin, dtype=float)
    if o.shape != (2,):
        raise ValueError(f"origin must have shape (2,), got {o.shape}")
    _check_positive("leg_length_m", leg_length_m)
    _check_positive("leg_spacing_m", leg_spacing_m)
    _check_positive("speed_ms", speed_ms)
    _check_positive("dt", dt)
    if int(n_legs) != n_legs or n_legs < 1:
        raise ValueError(f"n_legs must be an integer >= 1, got {n_legs!r}")
    r = leg_spacing_m / 2.0 if turn_radius_m is None else float(turn_radius_m)
    _check_positive("turn_radius_m", r)
    if r > leg_spacing_m / 2.0 + 1e-9:
        raise ValueError(f"turn_radius_m={r} must be <= leg_spacing_m / 2 = {leg_spacing_m / 2}")
    if first_turn not in ("right", "left"):
        raise ValueError(f"first_turn must be 'right' or 'left', got {first_turn!r}")
    sg = 1.0 if first_turn == "right" else -1.0
    psi = np.deg2rad(heading_deg)
    crossing = leg_spacing_m - 2.0 * r
    segments: list[_Segment] = []
    a = o
    for i in range(int(n_legs)):
        segments.append(_line(a, psi, leg_length_m))
        if i == n_legs - 1:
            break
        a, psi_e = segments[-1].end
        quarter = sg * np.pi / 2.0
        segments.append(_arc(a, psi_e, r, quarter))
        a, psi_e = segments[-1].end
        if crossing > 1e-9:
            segments.append(_line(a, psi_e, crossing))
            a, psi_e = segments[-1].end
        segments.append(_arc(a, psi_e, r, quarter))
        a, psi = segments[-1].end
        sg = -sg  # the next U-turn goes the other way (heading back to the first leg's)
    return _sample_segments(segments, speed_ms, dt)


def lawnmower_for_duration(
    duration_s: float,
    *,
    origin,
    leg_length_m: float,
    leg_spacing_m: float,
    heading_deg: float = 0.0,
    speed_ms: float,
    dt: float = 1.0,
    turn_radius_m: float | None = None,
    first_turn: str = "right",
) -> Trajectory:
    """A :func:`lawnmower` with just enough legs to last ``duration_s``, truncated to it.

    Parameters
    ----------
    duration_s : float
        Duration [s]; the result has ``t[-1] = floor(duration_s / dt) dt``.
    Other parameters
        As :func:`lawnmower`.
    """
    _check_positive("duration_s", duration_s)
    _check_positive("speed_ms", speed_ms)
    r = leg_spacing_m / 2.0 if turn_radius_m is None else float(turn_radius_m)
    _check_positive("leg_length_m", leg_length_m)
    turn_len = np.pi * r + max(leg_spacing_m - 2.0 * r, 0.0)
    need = duration_s * speed_ms
    n_legs = max(1, int(np.ceil((need + turn_len) / (leg_length_m + turn_len))) + 1)
    traj = lawnmower(
        origin=origin,
        leg_length_m=leg_length_m,
        leg_spacing_m=leg_spacing_m,
        n_legs=n_legs,
        heading_deg=heading_deg,
        speed_ms=speed_ms,
        dt=dt,
        turn_radius_m=turn_radius_m,
        first_turn=first_turn,
    )
    return traj.truncated(duration_s)


def from_track_points(p, t, *, dt: float = 1.0) -> Trajectory:
    """Resample a recorded track at a uniform step.

    Parameters
    ----------
    p : array_like, shape (M, 2)
        Track positions east/north [m].
    t : array_like, shape (M,)
        Their times [s], strictly increasing.
    dt : float
        Output sample interval [s].

    Returns
    -------
    Trajectory
        ``t_k = t[0] + k dt`` up to ``t[-1]``; positions linearly interpolated;
        velocity by central differences of the resampled positions (one-sided at
        the ends); heading from the velocity, carried over from the previous
        sample where the vehicle is stationary, then unwrapped.
    """
    p = np.asarray(p, dtype=float)
    t = np.asarray(t, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2:
        raise ValueError(f"p must have shape (M >= 2, 2), got {p.shape}")
    if t.shape != (p.shape[0],):
        raise ValueError(f"t must have shape ({p.shape[0]},), got {t.shape}")
    if not np.all(np.diff(t) > 0):
        raise ValueError("t must be strictly increasing")
    _check_positive("dt", dt)
    n = int(np.floor((t[-1] - t[0]) / dt + 1e-9)) + 1
    tk = t[0] + np.arange(n) * dt
    pk = np.stack([np.interp(tk, t, p[:, 0]), np.interp(tk, t, p[:, 1])], axis=-1)
    if n >= 2:
        vk = np.gradient(pk, dt, axis=0)
    else:
        vk = np.zeros_like(pk)
    speed = np.hypot(vk[:, 0], vk[:, 1])
    moving = speed > 1e-9
    psi = unit_to_heading(vk)
    if np.any(moving):
        last = np.where(moving, np.arange(n), -1)
        last = np.maximum.accumulate(last)
        first_moving = int(np.argmax(moving))
        last[last < 0] = first_moving  # leading stationary samples take the first heading
        psi = psi[last]
    else:
        psi = np.zeros(n)
    return Trajectory(t=tk, p=pk, v=vk, heading=np.unwrap(psi))
