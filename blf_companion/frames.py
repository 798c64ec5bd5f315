"""Frame conversions: the one place where ENU/FLU (the paper, all control code) meets NED/FRD (MAVLink).

Conventions
-----------
* Control side: world ENU (x east, y north, z up), body FLU (x forward, y left, z up),
  Euler angles ZYX ``(roll φ, pitch θ, yaw ψ)`` so that R_world_body = Rz(ψ) Ry(θ) Rx(φ); this is
  the rotation of the paper's Eq. 4 (thrust along body +z).
* MAVLink side: world NED (x north, y east, z down), body FRD (x forward, y right, z down),
  attitude quaternion ``(w, x, y, z)`` rotating FRD body vectors into NED, as in ATTITUDE_QUATERNION
  and SET_ATTITUDE_TARGET.

Both worlds and both bodies are related by fixed axis permutations, so
``R_ned_frd = P_ned_enu · R_enu_flu · P_flu_frd``.  In Euler terms that is
``(φ, θ, ψ)_NED/FRD = (φ, −θ, π/2 − ψ)`` (yaw wrapped to (−π, π]).

All functions accept arrays with any leading shape (``(..., 3)`` or ``(..., 4)``). The ``*_tuple``
variants do the same for one vehicle with plain floats (tuples in, tuples out, no numpy): they
serve the companion's per-step path, where numpy's per-call cost on 3-vectors dominates. Each
formula is written once (the ``_`` cores below, given a math namespace) and serves both.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

# The math a formula needs, for numpy arrays or plain floats: one formula serves both.
ARRAY_MATH = SimpleNamespace(sin=np.sin, cos=np.cos, tan=np.tan, atan2=np.arctan2, asin=np.arcsin,
                             sqrt=np.sqrt, clip=np.clip)
FLOAT_MATH = SimpleNamespace(sin=math.sin, cos=math.cos, tan=math.tan, atan2=math.atan2, asin=math.asin,
                             sqrt=math.sqrt, clip=lambda x, lo, hi: min(max(x, lo), hi))

# ENU <-> NED: swap x/y, negate z (the map is its own inverse).
_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# FLU <-> FRD: negate y and z (its own inverse).
_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def _stack_last(components) -> np.ndarray:
    """``np.stack(components, axis=-1)`` for the fleet's arrays, at about a third of its cost: one
    (k, ...) array with that axis moved last (a transposed view; the same values)."""
    stacked = np.array(components, dtype=float)
    return stacked.T if stacked.ndim <= 2 else np.moveaxis(stacked, 0, -1)


def enu_to_ned(v):
    """World vector(s) [any unit; ENU] -> [same unit; NED]."""
    v = np.asarray(v, dtype=float)
    return _stack_last([v[..., 1], v[..., 0], -v[..., 2]])


ned_to_enu = enu_to_ned  # the permutation is an involution


def flu_to_frd(w):
    """Body vector(s) [any unit; FLU] -> [same unit; FRD]; the inverse map is the same."""
    w = np.asarray(w, dtype=float)
    return _stack_last([w[..., 0], -w[..., 1], -w[..., 2]])


frd_to_flu = flu_to_frd


def wrap_angle(a):
    """Angle(s) [rad] wrapped to [−π, π): a float, or a numpy array elementwise (the one wrap of
    the project: frames, the attitude loop and its command filter use it)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def euler_zyx_to_matrix(euler):
    """ZYX Euler ``(roll, pitch, yaw)`` [rad] -> rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll), shape (..., 3, 3)."""
    euler = np.asarray(euler, dtype=float)
    cr, sr = np.cos(euler[..., 0]), np.sin(euler[..., 0])
    cp, sp = np.cos(euler[..., 1]), np.sin(euler[..., 1])
    cy, sy = np.cos(euler[..., 2]), np.sin(euler[..., 2])
    row0 = np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], axis=-1)
    row1 = np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], axis=-1)
    row2 = np.stack([-sp, cp * sr, cp * cr], axis=-1)
    return np.stack([row0, row1, row2], axis=-2)


def matrix_to_euler_zyx(m):
    """Rotation matrix (..., 3, 3) -> ZYX Euler ``(roll, pitch, yaw)`` [rad]."""
    m = np.asarray(m, dtype=float)
    roll = np.arctan2(m[..., 2, 1], m[..., 2, 2])
    pitch = -np.arcsin(np.clip(m[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return _stack_last([roll, pitch, yaw])


def _euler_flip(roll, pitch, yaw):
    # ENU/FLU <-> NED/FRD Euler angles: (φ, −θ, π/2 − ψ), yaw wrapped to [−π, π).
    return roll, -pitch, wrap_angle(math.pi / 2 - yaw)


def _euler_to_quat(m, roll, pitch, yaw):
    cr, sr, cp, sp = m.cos(roll / 2), m.sin(roll / 2), m.cos(pitch / 2), m.sin(pitch / 2)
    cy, sy = m.cos(yaw / 2), m.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _quat_to_euler(m, w, x, y, z):
    n = m.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return (m.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
            m.asin(m.clip(2 * (w * y - z * x), -1.0, 1.0)),
            m.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _body_rates(m, roll, pitch, droll, dpitch, dyaw):
    sr, cr, sp, cp = m.sin(roll), m.cos(roll), m.sin(pitch), m.cos(pitch)
    return droll - sp * dyaw, cr * dpitch + sr * cp * dyaw, -sr * dpitch + cr * cp * dyaw


def _euler_rates(m, roll, pitch, p, q, r):
    sr, cr, cp, tp = m.sin(roll), m.cos(roll), m.cos(pitch), m.tan(pitch)
    return p + (sr * q + cr * r) * tp, cr * q - sr * r, (sr * q + cr * r) / cp


def _components(a, n: int = 3) -> list:
    a = np.asarray(a, dtype=float)
    return [a[..., k] for k in range(n)]


def euler_enu_flu_to_euler_ned_frd(euler):
    """Attitude as ZYX Euler [rad; ENU world / FLU body] -> ZYX Euler [rad; NED / FRD]."""
    return _stack_last(_euler_flip(*_components(euler)))


def euler_ned_frd_to_euler_enu_flu(euler):
    """Attitude as ZYX Euler [rad; NED / FRD] -> ZYX Euler [rad; ENU / FLU] (same formula: an involution)."""
    return euler_enu_flu_to_euler_ned_frd(euler)


def euler_to_quat(euler):
    """ZYX Euler (roll, pitch, yaw) [rad] -> unit quaternion (w, x, y, z) of the same rotation (Hamilton)."""
    return _stack_last(_euler_to_quat(ARRAY_MATH, *_components(euler)))


def quat_to_euler(q):
    """Quaternion (w, x, y, z) (need not be unit) -> ZYX Euler (roll, pitch, yaw) [rad]."""
    return _stack_last(_quat_to_euler(ARRAY_MATH, *_components(q, 4)))


def euler_enu_flu_to_quat_ned_frd(euler):
    """Attitude [rad; ZYX, ENU/FLU] -> MAVLink quaternion (w, x, y, z) rotating FRD body into NED."""
    return euler_to_quat(euler_enu_flu_to_euler_ned_frd(euler))


def quat_ned_frd_to_euler_enu_flu(q):
    """MAVLink quaternion (w, x, y, z) [FRD body -> NED] -> attitude [rad; ZYX, ENU/FLU]."""
    return euler_ned_frd_to_euler_enu_flu(quat_to_euler(q))


def euler_rates_to_body_rates(euler, euler_rate):
    """ZYX Euler rates (φ̇, θ̇, ψ̇) [rad/s] at attitude ``euler`` -> body rates (p, q, r) [rad/s; same body frame].

    p = φ̇ − sinθ ψ̇,  q = cosφ θ̇ + sinφ cosθ ψ̇,  r = −sinφ θ̇ + cosφ cosθ ψ̇.
    Valid in either convention as long as ``euler`` and the rates are in the same one.
    """
    roll, pitch, _ = _components(euler)
    return _stack_last(_body_rates(ARRAY_MATH, roll, pitch, *_components(euler_rate)))


# ---- one vehicle, plain floats (tuples in, tuples out) ---------------------------------------

def ned_to_enu_tuple(v) -> tuple:
    """As :func:`ned_to_enu` (also ENU -> NED) for one 3-vector."""
    return v[1], v[0], -v[2]


def flu_to_frd_tuple(w) -> tuple:
    """As :func:`flu_to_frd` (also FRD -> FLU) for one 3-vector."""
    return w[0], -w[1], -w[2]


def euler_ned_frd_to_euler_enu_flu_tuple(euler) -> tuple:
    """As :func:`euler_ned_frd_to_euler_enu_flu` (an involution) for one attitude."""
    return _euler_flip(*euler)


def euler_enu_flu_to_quat_ned_frd_tuple(euler) -> tuple:
    """As :func:`euler_enu_flu_to_quat_ned_frd` for one attitude."""
    return _euler_to_quat(FLOAT_MATH, *_euler_flip(*euler))


def quat_ned_frd_to_euler_enu_flu_tuple(q) -> tuple:
    """As :func:`quat_ned_frd_to_euler_enu_flu` for one quaternion."""
    return _euler_flip(*_quat_to_euler(FLOAT_MATH, *q))


def euler_rates_to_body_rates_tuple(euler, euler_rate) -> tuple:
    """As :func:`euler_rates_to_body_rates` for one attitude."""
    return _body_rates(FLOAT_MATH, euler[0], euler[1], *euler_rate)


def body_rates_to_euler_rates(euler, body_rate):
    """Body rates (p, q, r) [rad/s] -> ZYX Euler rates (φ̇, θ̇, ψ̇) [rad/s]; singular at pitch ±90°."""
    roll, pitch, _ = _components(euler)
    return _stack_last(_euler_rates(ARRAY_MATH, roll, pitch, *_components(body_rate)))


def body_rates_to_euler_rates_tuple(euler, body_rate) -> tuple:
    """As :func:`body_rates_to_euler_rates` for one attitude."""
    return _euler_rates(FLOAT_MATH, euler[0], euler[1], *body_rate)


# ---- geodetic: one frame for the fleet (WGS-84) -----------------------------------------------
#
# Each autopilot reports positions (LOCAL_POSITION_NED) relative to its own EKF origin; a fleet
# flies in one ENU frame at a geodetic origin named by the mission. The conversion between two
# such tangent-plane frames is exact (through Earth-centred, Earth-fixed coordinates), not flat
# earth: p_to = R p_from + t (:class:`FrameChange`), R a rotation (a few µrad from identity for
# origins tens of metres apart), t the from-origin's position in the to-frame.

WGS84_A_M = 6_378_137.0                   # semi-major axis [m]
WGS84_F = 1.0 / 298.257223563             # flattening [-]
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)      # first eccentricity squared [-]


class Geodetic(tuple):
    """A point on the WGS-84 ellipsoid: (latitude [deg], longitude [deg], altitude [m above the
    ellipsoid; MAVLink's AMSL altitudes are used as such, the geoid's offset being common to
    points this close])."""

    __slots__ = ()

    def __new__(cls, lat_deg: float, lon_deg: float, alt_m: float):
        lat_deg, lon_deg, alt_m = float(lat_deg), float(lon_deg), float(alt_m)
        if not (math.isfinite(lat_deg) and math.isfinite(lon_deg) and math.isfinite(alt_m)
                and -90.0 < lat_deg < 90.0 and -180.0 <= lon_deg <= 180.0):
            raise ValueError(f"geodetic point ({lat_deg}, {lon_deg}, {alt_m}) out of range "
                             f"(latitude in (-90, 90), longitude in [-180, 180] deg)")
        return super().__new__(cls, (lat_deg, lon_deg, alt_m))

    lat_deg = property(lambda self: self[0])
    lon_deg = property(lambda self: self[1])
    alt_m = property(lambda self: self[2])


def geodetic_to_ecef(point: Geodetic) -> tuple:
    """WGS-84 (lat [deg], lon [deg], alt [m]) -> ECEF (x, y, z) [m]."""
    lat, lon = math.radians(point[0]), math.radians(point[1])
    sin_lat, cos_lat = math.sin(lat), math.cos(lat)
    normal = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)   # prime vertical radius
    r = (normal + point[2]) * cos_lat
    return r * math.cos(lon), r * math.sin(lon), (normal * (1.0 - WGS84_E2) + point[2]) * sin_lat


def ecef_to_geodetic(xyz) -> Geodetic:
    """ECEF (x, y, z) [m] -> WGS-84 Geodetic (fixed-point iteration on the latitude; converges to
    below 1e-12 rad in a few steps anywhere off the poles)."""
    x, y, z = (float(c) for c in xyz)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - WGS84_E2))
    for _ in range(8):
        sin_lat = math.sin(lat)
        normal = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)
        lat = math.atan2(z + WGS84_E2 * normal * sin_lat, p)
    sin_lat = math.sin(lat)
    normal = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)
    alt = p / math.cos(lat) - normal
    return Geodetic(math.degrees(lat), math.degrees(math.atan2(y, x)), alt)


def ecef_to_enu_rotation(origin: Geodetic) -> tuple:
    """Rows (east, north, up) of the tangent plane at ``origin``, in ECEF: enu = R (ecef − ecef₀)."""
    lat, lon = math.radians(origin[0]), math.radians(origin[1])
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return ((-so, co, 0.0), (-sl * co, -sl * so, cl), (cl * co, cl * so, sl))


def _rotate(rows, v) -> tuple:
    # Row by row, spelt out: a generator costs twice the arithmetic (a step's velocity goes through it).
    r0, r1, r2 = rows
    return (r0[0] * v[0] + r0[1] * v[1] + r0[2] * v[2], r1[0] * v[0] + r1[1] * v[1] + r1[2] * v[2],
            r2[0] * v[0] + r2[1] * v[1] + r2[2] * v[2])


def _transpose(rows) -> tuple:
    return tuple(zip(*rows))


def geodetic_to_enu(point: Geodetic, origin: Geodetic) -> tuple:
    """A geodetic point -> its position (x east, y north, z up) [m; ENU at ``origin``]."""
    p, o = geodetic_to_ecef(point), geodetic_to_ecef(origin)
    return _rotate(ecef_to_enu_rotation(origin), (p[0] - o[0], p[1] - o[1], p[2] - o[2]))


def enu_to_geodetic(position_enu, origin: Geodetic) -> Geodetic:
    """A position [m; ENU at ``origin``] -> the geodetic point there."""
    o = geodetic_to_ecef(origin)
    d = _rotate(_transpose(ecef_to_enu_rotation(origin)), position_enu)
    return ecef_to_geodetic((o[0] + d[0], o[1] + d[1], o[2] + d[2]))


class FrameChange:
    """From the ENU frame at one geodetic origin to the ENU frame at another (exact).

    ``position(p)`` = R p + t [m], ``vector(v)`` = R v (velocities), ``yaw(ψ)`` = ψ + the
    from-frame's east axis heading in the to-frame [rad]. One vehicle, plain floats (the
    companion's per-step path); swap the origins to go back. Roll and pitch are referred to the
    local vertical of each frame; the two verticals differ by (distance / Earth radius),
    1.6e-5 rad at 100 m, which is left out of the attitude.
    """

    def __init__(self, from_origin: Geodetic, to_origin: Geodetic):
        self.from_origin, self.to_origin = from_origin, to_origin
        rotation_to = ecef_to_enu_rotation(to_origin)
        from_axes = _transpose(ecef_to_enu_rotation(from_origin))       # columns: e, n, u in ECEF
        self.rotation = tuple(tuple(sum(rotation_to[i][k] * from_axes[k][j] for k in range(3))
                                    for j in range(3)) for i in range(3))
        self.offset_m = geodetic_to_enu(from_origin, to_origin)
        self.yaw_offset_rad = math.atan2(self.rotation[1][0], self.rotation[0][0])

    def position(self, p) -> tuple:
        """Position [m; ENU at from_origin] -> [m; ENU at to_origin]."""
        (r0, r1, r2), t = self.rotation, self.offset_m
        return (r0[0] * p[0] + r0[1] * p[1] + r0[2] * p[2] + t[0], r1[0] * p[0] + r1[1] * p[1] + r1[2] * p[2] + t[1],
                r2[0] * p[0] + r2[1] * p[1] + r2[2] * p[2] + t[2])

    def vector(self, v) -> tuple:
        """A free vector (velocity [m/s]) from the from-frame's axes to the to-frame's."""
        return _rotate(self.rotation, v)

    def yaw(self, yaw_rad: float) -> float:
        """A heading [rad; ENU, from east counter-clockwise] in the from-frame -> the to-frame's."""
        return wrap_angle(yaw_rad + self.yaw_offset_rad)


def ekf_origin_from_home(home: Geodetic, home_local_ned) -> Geodetic:
    """The EKF (LOCAL_POSITION_NED) origin from HOME_POSITION: the home's geodetic position and
    its local position (x north, y east, z down) [m]. The origin is where the home's local
    position, read in the origin's own tangent plane, leads back from (solved by fixed-point
    iteration: the tangent planes at home and origin differ by a few µrad)."""
    home_enu = ned_to_enu_tuple(home_local_ned)
    origin = enu_to_geodetic(tuple(-c for c in home_enu), home)
    for _ in range(3):
        seen = geodetic_to_enu(home, origin)                  # home as the origin's frame sees it
        error = tuple(home_enu[i] - seen[i] for i in range(3))
        origin = enu_to_geodetic(tuple(-c for c in error), origin)
    return origin
