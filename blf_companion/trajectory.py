"""Reference trajectories for the formation's virtual centre, with analytic derivatives.

Pure math, no I/O. Every trajectory answers ``sample(t)`` with position, velocity,
acceleration and jerk in the ENU world frame, computed in closed form (never by finite
differences): the BLF law needs the reference velocity and acceleration (alpha-dot, DESIGN E6),
and jerk lets a command filter or feed-forward go one level further.

``t`` is mission time [s]. A scalar ``t`` gives arrays of shape (3,); a 1-D array of n times gives
arrays of shape (n, 3). ``sample_one(t)`` gives the same for one time as plain-float tuples, for
the companion's per-step path; closed-form primitives write their formula once (``_terms``, given
``math`` or ``numpy``) and serve both.

Primitives: :class:`Hover`, :class:`Line`, :class:`Helix` (the paper's Eq. 34), :class:`Waypoints`
(rest-to-rest legs with a septic smoothstep), and :class:`Offset` (a per-vehicle reference: the
centre plus a constant formation offset).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike


@dataclass(frozen=True, eq=False)
class TrajectorySample:
    """Reference state at one or more times: each field is (3,) for scalar t, (n, 3) for n times."""

    position_m: np.ndarray
    """position [m; ENU world]"""
    velocity_mps: np.ndarray
    """velocity [m/s; ENU world]"""
    acceleration_mps2: np.ndarray
    """acceleration [m/s^2; ENU world]"""
    jerk_mps3: np.ndarray
    """jerk [m/s^3; ENU world]"""


def _vector3(value: ArrayLike, name: str) -> np.ndarray:
    """A finite, read-only float vector of shape (3,)."""
    vector = np.array(value, dtype=float)
    if vector.shape != (3,) or not np.all(np.isfinite(vector)):
        raise ValueError(f"{name} must be 3 finite numbers (got {value!r})")
    vector.setflags(write=False)
    return vector


class Trajectory(ABC):
    """A reference p(t) with analytic first to third derivatives [ENU world]."""

    def sample(self, t: ArrayLike) -> TrajectorySample:
        """Position, velocity, acceleration and jerk at mission time ``t`` [s] (scalar or 1-D)."""
        times = np.asarray(t, dtype=float)
        if times.ndim > 1:
            raise ValueError(f"t must be a scalar or a 1-D array (got shape {times.shape})")
        derivatives = self._derivatives(np.atleast_1d(times))
        if times.ndim == 0:
            derivatives = derivatives[:, 0, :]
        return TrajectorySample(*derivatives)

    def sample_one(self, t: float) -> tuple[tuple, tuple, tuple, tuple]:
        """(position, velocity, acceleration, jerk) at one mission time ``t`` [s], each a tuple of
        3 floats [m, m/s, m/s², m/s³; ENU world]; the same values as :meth:`sample`."""
        return tuple(tuple(row) for row in self._derivatives(np.array([float(t)]))[:, 0, :].tolist())

    @abstractmethod
    def _derivatives(self, t: np.ndarray) -> np.ndarray:
        """Array (4, n, 3): position, velocity, acceleration, jerk at the n times ``t`` [s]."""


class ClosedForm(Trajectory):
    """A trajectory given by one formula, :meth:`_terms`, evaluated with numpy for arrays of
    times and with math for :meth:`sample_one`."""

    @abstractmethod
    def _terms(self, m, t) -> tuple:
        """((x, y, z) position, velocity, acceleration, jerk) at ``t``: floats when ``m`` is
        math and ``t`` a float, arrays (or constants) when ``m`` is numpy and ``t`` an array."""

    def _derivatives(self, t: np.ndarray) -> np.ndarray:
        out = np.empty((4, t.size, 3))
        for k, row in enumerate(self._terms(np, t)):
            for axis, value in enumerate(row):
                out[k, :, axis] = value
        return out

    def sample_one(self, t: float) -> tuple[tuple, tuple, tuple, tuple]:
        p, v, a, j = self._terms(math, float(t))     # map, not generators: once per control step
        return tuple(map(float, p)), tuple(map(float, v)), tuple(map(float, a)), tuple(map(float, j))


_ZERO = (0.0, 0.0, 0.0)


@dataclass(frozen=True, eq=False)
class Hover(ClosedForm):
    """Stay at one point."""

    point: ArrayLike
    """the point [m; ENU world]"""

    def __post_init__(self) -> None:
        object.__setattr__(self, "point", _vector3(self.point, "point"))
        object.__setattr__(self, "_point", tuple(self.point.tolist()))   # as floats, once

    def _terms(self, m, t) -> tuple:
        return self._point, _ZERO, _ZERO, _ZERO


@dataclass(frozen=True, eq=False)
class Line(ClosedForm):
    """Constant velocity: p(t) = start + velocity * t."""

    start: ArrayLike
    """position at t = 0 [m; ENU world]"""
    velocity: ArrayLike
    """constant velocity [m/s; ENU world]"""

    def __post_init__(self) -> None:
        object.__setattr__(self, "start", _vector3(self.start, "start"))
        object.__setattr__(self, "velocity", _vector3(self.velocity, "velocity"))
        object.__setattr__(self, "_start_velocity", (self.start.tolist(), self.velocity.tolist()))   # once

    def _terms(self, m, t) -> tuple:
        (x, y, z), (vx, vy, vz) = self._start_velocity
        return (x + vx * t, y + vy * t, z + vz * t), (vx, vy, vz), _ZERO, _ZERO


@dataclass(frozen=True, eq=False)
class Helix(ClosedForm):
    """The paper's reference (Eq. 34), generalised; a circle when ``climb_rate_mps`` is 0.

    x = cx + R sin(w t + phi0),  y = cy + R cos(w t + phi0),  z = cz + vz t.
    With R = 4, w = 0.5, vz = -0.1 this is Eq. 34 (erratum E8: every y reference is 4 cos(0.5 t)).
    Note the paper's sin/cos order: at phase 0 the start point is (cx, cy + R) and, for w > 0,
    the motion is clockwise seen from above.
    """

    centre: ArrayLike
    """circle centre at t = 0 [m; ENU world]; its z is the height at t = 0"""
    radius_m: float
    """radius R [m]"""
    angular_rate_rad_s: float
    """angular rate w [rad/s]"""
    phase_rad: float = 0.0
    """phase phi0 at t = 0 [rad]"""
    climb_rate_mps: float = 0.0
    """vertical speed vz [m/s; ENU, positive up]"""

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre", _vector3(self.centre, "centre"))
        for name in ("radius_m", "angular_rate_rad_s", "phase_rad", "climb_rate_mps"):
            value = float(getattr(self, name))
            if not np.isfinite(value):
                raise ValueError(f"{name} must be finite (got {value})")
            object.__setattr__(self, name, value)

    def _terms(self, m, t) -> tuple:
        radius, rate, vz = self.radius_m, self.angular_rate_rad_s, self.climb_rate_mps
        cx, cy, cz = self.centre.tolist()
        angle = rate * t + self.phase_rad
        sin, cos = m.sin(angle), m.cos(angle)
        # Successive derivatives of (R sin, R cos) rotate by 90 degrees and scale by w.
        return ((cx + radius * sin, cy + radius * cos, cz + vz * t),
                (radius * rate * cos, -radius * rate * sin, vz),
                (-radius * rate**2 * sin, -radius * rate**2 * cos, 0.0),
                (-radius * rate**3 * cos, radius * rate**3 * sin, 0.0))


def _septic_terms(tau, rest) -> tuple:
    # s = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7 and its three derivatives (rest = 1 - tau),
    # for floats and arrays alike.
    return (tau**4 * (35.0 - 84.0 * tau + 70.0 * tau**2 - 20.0 * tau**3),
            140.0 * tau**3 * rest**3,
            420.0 * tau**2 * rest**2 * (1.0 - 2.0 * tau),
            840.0 * tau * rest * (1.0 - 5.0 * tau + 5.0 * tau**2))


def septic_smoothstep(tau: np.ndarray) -> np.ndarray:
    """Array (4, n): s(tau) = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7 and its 3 derivatives.

    s goes from 0 to 1 on tau in [0, 1]; s', s'' and s''' vanish at both ends, so chaining legs
    keeps position, velocity, acceleration and jerk continuous. ``tau`` is clipped to [0, 1].
    """
    tau = np.clip(tau, 0.0, 1.0)
    return np.stack(_septic_terms(tau, 1.0 - tau))


def septic_smoothstep_at(tau: float) -> tuple:
    """As :func:`septic_smoothstep` for one float: a tuple of s and its first three derivatives."""
    tau = min(max(float(tau), 0.0), 1.0)
    return _septic_terms(tau, 1.0 - tau)


@dataclass(frozen=True, eq=False)
class Waypoints(Trajectory):
    """A polyline through ``points``, stopping at each one; holds the last point afterwards.

    Each leg moves along its straight segment with the septic smoothstep time law, so position to
    jerk are continuous everywhere and the reference is at rest at every waypoint. A leg of length
    L lasts L / speed_mps, so ``speed_mps`` is the mean speed of each leg; the peak speed is
    35/16 (about 2.19) times that, at mid-leg. Before ``start_time_s`` it holds the first point.
    """

    points: ArrayLike
    """waypoints, shape (k, 3), k >= 2 [m; ENU world]; consecutive points must differ"""
    speed_mps: float
    """mean speed along each leg [m/s] (> 0)"""
    start_time_s: float = 0.0
    """mission time at which the first leg starts [s]"""

    def __post_init__(self) -> None:
        points = np.array(self.points, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) < 2:
            raise ValueError(f"points must have shape (k, 3) with k >= 2 (got {points.shape})")
        if not np.all(np.isfinite(points)):
            raise ValueError("points must be finite")
        lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
        if np.any(lengths == 0.0):
            leg = int(np.argmax(lengths == 0.0))
            raise ValueError(f"points[{leg + 1}] repeats points[{leg}] (zero-length leg)")
        if not (np.isfinite(self.speed_mps) and self.speed_mps > 0):
            raise ValueError(f"speed_mps must be > 0 (got {self.speed_mps})")
        points.setflags(write=False)
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "speed_mps", float(self.speed_mps))
        object.__setattr__(self, "start_time_s", float(self.start_time_s))

    @property
    def leg_start_times_s(self) -> np.ndarray:
        """Mission times at which the reference leaves each waypoint, then reaches the last [s]."""
        lengths = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        return self.start_time_s + np.concatenate([[0.0], np.cumsum(lengths / self.speed_mps)])

    def _derivatives(self, t: np.ndarray) -> np.ndarray:
        times = self.leg_start_times_s
        # Leg index per time; times before the start or after the end fall on the first or last
        # leg, where the clipped smoothstep holds the end point at rest.
        leg = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(self.points) - 2)
        duration = times[leg + 1] - times[leg]
        s = septic_smoothstep((t - times[leg]) / duration)
        step = (self.points[leg + 1] - self.points[leg])[None, :, :]
        scale = duration[None, :, None] ** -np.arange(4.0)[:, None, None]
        out = step * s[:, :, None] * scale
        out[0] += self.points[leg]
        return out


@dataclass(frozen=True, eq=False)
class Offset(Trajectory):
    """``base`` shifted by a constant offset: a vehicle's reference = centre + formation offset."""

    base: Trajectory
    """the trajectory being shifted (usually the formation's virtual centre)"""
    offset_m: ArrayLike
    """constant offset [m; ENU world]"""

    def __post_init__(self) -> None:
        object.__setattr__(self, "offset_m", _vector3(self.offset_m, "offset_m"))
        object.__setattr__(self, "_offset", tuple(self.offset_m.tolist()))   # as floats, once

    def _derivatives(self, t: np.ndarray) -> np.ndarray:
        out = self.base._derivatives(t).copy()
        out[0] += self.offset_m
        return out

    def sample_one(self, t: float) -> tuple[tuple, tuple, tuple, tuple]:
        (x, y, z), v, a, j = self.base.sample_one(t)
        ox, oy, oz = self._offset
        return (x + ox, y + oy, z + oz), v, a, j
