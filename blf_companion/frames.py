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
ARRAY_MATH = SimpleNamespace(sin=np.sin, cos=np.cos, atan2=np.arctan2, asin=np.arcsin,
                             sqrt=np.sqrt, clip=np.clip)
FLOAT_MATH = SimpleNamespace(sin=math.sin, cos=math.cos, atan2=math.atan2, asin=math.asin,
                             sqrt=math.sqrt, clip=lambda x, lo, hi: min(max(x, lo), hi))

# ENU <-> NED: swap x/y, negate z (the map is its own inverse).
_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# FLU <-> FRD: negate y and z (its own inverse).
_FLU_FRD = np.diag([1.0, -1.0, -1.0])


def enu_to_ned(v):
    """World vector(s) [any unit; ENU] -> [same unit; NED]."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


ned_to_enu = enu_to_ned  # the permutation is an involution


def flu_to_frd(w):
    """Body vector(s) [any unit; FLU] -> [same unit; FRD]; the inverse map is the same."""
    w = np.asarray(w, dtype=float)
    return np.stack([w[..., 0], -w[..., 1], -w[..., 2]], axis=-1)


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
    return np.stack([roll, pitch, yaw], axis=-1)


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


def _components(a, n: int = 3) -> list:
    a = np.asarray(a, dtype=float)
    return [a[..., k] for k in range(n)]


def euler_enu_flu_to_euler_ned_frd(euler):
    """Attitude as ZYX Euler [rad; ENU world / FLU body] -> ZYX Euler [rad; NED / FRD]."""
    return np.stack(_euler_flip(*_components(euler)), axis=-1)


def euler_ned_frd_to_euler_enu_flu(euler):
    """Attitude as ZYX Euler [rad; NED / FRD] -> ZYX Euler [rad; ENU / FLU] (same formula: an involution)."""
    return euler_enu_flu_to_euler_ned_frd(euler)


def euler_to_quat(euler):
    """ZYX Euler (roll, pitch, yaw) [rad] -> unit quaternion (w, x, y, z) of the same rotation (Hamilton)."""
    return np.stack(_euler_to_quat(ARRAY_MATH, *_components(euler)), axis=-1)


def quat_to_euler(q):
    """Quaternion (w, x, y, z) (need not be unit) -> ZYX Euler (roll, pitch, yaw) [rad]."""
    return np.stack(_quat_to_euler(ARRAY_MATH, *_components(q, 4)), axis=-1)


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
    return np.stack(_body_rates(ARRAY_MATH, roll, pitch, *_components(euler_rate)), axis=-1)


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
    euler = np.asarray(euler, dtype=float)
    w = np.asarray(body_rate, dtype=float)
    sr, cr = np.sin(euler[..., 0]), np.cos(euler[..., 0])
    cp, tp = np.cos(euler[..., 1]), np.tan(euler[..., 1])
    p, q, r = w[..., 0], w[..., 1], w[..., 2]
    return np.stack([p + (sr * q + cr * r) * tp, cr * q - sr * r, (sr * q + cr * r) / cp], axis=-1)
