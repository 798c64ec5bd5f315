"""Attitude law of Theorem 3 (Eq. 30) and the inner attitude loop built on it.

Runs on the autopilot side (sim_plant's inner loop at ``attitude_hz``); vectorised over N vehicles.
States are the paper's Eq. 9: x7 = η = (φ, θ, ψ) [rad; ZYX, ENU world / FLU body] and
x8 = η̇ [rad/s; Euler rates].  Inputs are body torques u2..u4 [N·m; FLU body axes].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .barrier import GAP_FLOOR
from .filters import CommandFilter


@dataclass
class AttitudeOutput:
    """Result of one evaluation of Eq. 30 for N vehicles."""

    torque_nm: np.ndarray   # (N,3) u2, u3, u4 [N·m; FLU body]
    margin: np.ndarray      # (N,) (Ω7 − ‖e7‖)/Ω7; ≤ 0 means the attitude barrier is breached
    breach: np.ndarray      # (N,) bool, ‖e7‖ ≥ Ω7 (B7 was evaluated at the clamped gap)


def attitude_torque(euler, euler_rate, euler_ref, euler_rate_ref, euler_acc_ref,
                    inertia_kgm2, k_att, k_rate, omega_rad) -> AttitudeOutput:
    """Eq. 30:  τ = I ( −f₂ + α̇₈ − B₇ e₇ − k₈ z₈ ),  with α₈ = η̇_d − k₇ e₇ / B₇,  z₈ = η̇ − α₈.

    All arrays (N,3) except inertia (N,3) [Ixx, Iyy, Izz; kg·m²].  e₇ = η − η_d with the yaw
    component wrapped to [−π, π).  B₇ = Ω₇³/(Ω₇ − ‖e₇‖)³; at or beyond the barrier the gap is
    floored (``GAP_FLOOR``·Ω₇) so the output stays finite, and ``breach`` says so.
    f₂ uses the corrected coefficients of erratum E2: a1 = (Iyy−Izz)/Ixx, a3 = (Izz−Ixx)/Iyy,
    a5 = (Ixx−Iyy)/Izz.
    """
    euler = np.asarray(euler, dtype=float)
    rate = np.asarray(euler_rate, dtype=float)
    inertia = np.asarray(inertia_kgm2, dtype=float)
    e7 = euler - euler_ref
    e7[..., 2] = (e7[..., 2] + np.pi) % (2.0 * np.pi) - np.pi
    e7_dot = rate - euler_rate_ref
    d7 = np.sqrt(np.sum(e7 * e7, axis=-1))
    gap = omega_rad - d7
    breach = gap <= GAP_FLOOR * omega_rad
    gap = np.maximum(gap, GAP_FLOOR * omega_rad)
    inv_b7 = (gap / omega_rad) ** 3                       # 1/B7
    b7 = 1.0 / inv_b7
    # d/dt(1/B7) = −3 (Ω−d)² ḋ / Ω³, with ḋ = e7·ė7/‖e7‖ (0 at e7 = 0).
    d7_dot = np.sum(e7 * e7_dot, axis=-1) / np.where(d7 > 0.0, d7, 1.0)
    inv_b7_dot = np.where(breach, 0.0, -3.0 * gap * gap * d7_dot / omega_rad ** 3)
    alpha8 = euler_rate_ref - k_att * e7 * inv_b7[..., None]
    alpha8_dot = euler_acc_ref - k_att * (e7_dot * inv_b7[..., None] + e7 * inv_b7_dot[..., None])
    z8 = rate - alpha8
    ixx, iyy, izz = inertia[..., 0], inertia[..., 1], inertia[..., 2]
    f2 = np.stack([
        (iyy - izz) / ixx * rate[..., 1] * rate[..., 2],
        (izz - ixx) / iyy * rate[..., 0] * rate[..., 2],
        (ixx - iyy) / izz * rate[..., 0] * rate[..., 1],     # E2
    ], axis=-1)
    torque = inertia * (-f2 + alpha8_dot - b7[..., None] * e7 - k_rate * z8)
    return AttitudeOutput(torque_nm=torque, margin=(omega_rad - d7) / omega_rad, breach=breach)


class InnerAttitudeLoop:
    """The autopilot's attitude controller: setpoint hold → command filter → Eq. 30, for N vehicles.

    A setpoint (η_sp, η̇_ff) arrives at the companion's rate and is held with first-order
    extrapolation η_r(t) = η_sp + η̇_ff (t − t_sp) (capped at ``max_extrapolation_s``); the command
    filter (filters.py) turns η_r into the smooth η_d, η̇_d, η̈_d that Eq. 30 needs (erratum E6),
    within ``max_rate_rad_s`` and ``max_acc_rad_s2`` ((N,3) or scalar) so the reference stays
    flyable when the torques saturate.
    """

    def __init__(self, inertia_kgm2, k_att: float, k_rate: float, omega_rad: float,
                 filter_natural_freq_rad_s: float, filter_damping: float, *,
                 max_rate_rad_s=np.inf, max_acc_rad_s2=np.inf,
                 initial_euler=None, max_extrapolation_s: float = 0.1):
        self.inertia = np.array(inertia_kgm2, dtype=float)
        n = self.inertia.shape[0]
        start = np.zeros((n, 3)) if initial_euler is None else np.array(initial_euler, dtype=float)
        self.k_att, self.k_rate, self.omega = float(k_att), float(k_rate), float(omega_rad)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self.setpoint = start.copy()            # η_sp [rad; ENU/FLU ZYX]
        self.rate_ff = np.zeros((n, 3))         # η̇_ff [rad/s]
        self.setpoint_time = np.zeros(n)        # t_sp [s; plant time]
        self.filter = CommandFilter(start, filter_natural_freq_rad_s, filter_damping,
                                    max_rate=max_rate_rad_s, max_acc=max_acc_rad_s2,
                                    angle_axes=[False, False, True])
        self.reference = start.copy()           # filtered η_d tracked at the last step [rad], (N,3)
        self.margin = np.ones(n)                # (Ω7 − ‖e7‖)/Ω7 at the last step
        self.breach = np.zeros(n, dtype=bool)

    def set_target(self, index, euler_sp_rad, euler_rate_ff_rad_s, t_s: float) -> None:
        """New setpoint for vehicle(s) ``index`` (int, slice or mask), received at plant time t_s."""
        self.setpoint[index] = euler_sp_rad
        self.rate_ff[index] = euler_rate_ff_rad_s
        self.setpoint_time[index] = t_s

    def reset(self, index, euler_rad) -> None:
        """Re-seat vehicle(s) ``index`` at attitude ``euler_rad`` (no transient), e.g. on arming."""
        self.setpoint[index] = euler_rad
        self.rate_ff[index] = 0.0
        self.filter.reset(index, euler_rad)

    def step(self, dt: float, t_s: float, euler_rad, euler_rate_rad_s) -> np.ndarray:
        """Advance the filter by dt [s] and return the torques u2..u4 [N·m; FLU body], (N,3)."""
        hold = np.clip(t_s - self.setpoint_time, 0.0, self.max_extrapolation_s)[:, None]
        command = self.setpoint + self.rate_ff * hold
        ref, ref_rate, ref_acc = self.filter.update(dt, command, self.rate_ff)
        out = attitude_torque(euler_rad, euler_rate_rad_s, ref, ref_rate, ref_acc,
                              self.inertia, self.k_att, self.k_rate, self.omega)
        self.reference, self.margin, self.breach = ref, out.margin, out.breach
        return out.torque_nm
