"""Attitude law of Theorem 3 (Eq. 30) and the inner attitude loop built on it.

Runs on the autopilot side (sim_plant's inner loop at ``attitude_hz``); vectorised over N vehicles.
States are the paper's Eq. 9: x7 = η = (φ, θ, ψ) [rad; ZYX, ENU world / FLU body] and
x8 = η̇ [rad/s; Euler rates].  Inputs are body torques u2..u4 [N·m; FLU body axes].

The loop's step has two implementations giving the same numbers (the same floating-point
operations in the same order; only the cube in B7 can differ in its last bit, numpy's power and
libm's pow not being the same code): numpy over the (N,3) arrays, and plain floats per vehicle
for small fleets (up to ``SCALAR_MAX_VEHICLES``), where numpy's per-call cost on 3-vectors
dominates. tests/test_fast_paths.py checks both against the plain numpy reference.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..frames import wrap_angle
from .barrier import GAP_FLOOR
from .filters import CommandFilter

# Fleets up to this size run the inner loop's step in plain floats, vehicle by vehicle; larger
# ones with numpy. Measured (CPython 3.11 on this 2-core VM, bench/dynamics_step.py --both and
# the same forced per size): floats cost about 2.8 us per vehicle plus 5 us per step, numpy
# about 46 us per step up to 16 vehicles (50 us at 25, 62 us at 100); they meet near 16.
SCALAR_MAX_VEHICLES = 16



@dataclass
class AttitudeOutput:
    """Result of one evaluation of Eq. 30 for N vehicles."""

    torque_nm: np.ndarray   # (N,3) u2, u3, u4 [N·m; FLU body]
    margin: np.ndarray      # (N,) (Ω7 − ‖e7‖)/Ω7; ≤ 0 means the attitude barrier is breached
    breach: np.ndarray      # (N,) bool, ‖e7‖ ≥ Ω7 (B7 was evaluated at the clamped gap)


# Index arrays of the per-axis products (f₂ of Eq. 9 and its coefficients), made once: a list
# index is converted to an array on every use.
_NEXT, _AFTER = np.array([1, 2, 0]), np.array([2, 0, 1])
_RATE_FIRST, _RATE_SECOND = np.array([1, 0, 0]), np.array([2, 2, 1])


def _f2_coefficients(inertia: np.ndarray) -> np.ndarray:
    """(…,3) [Ixx, Iyy, Izz] -> (…,3) Eq. 9 coefficients with erratum E2:
    a1 = (Iyy−Izz)/Ixx, a3 = (Izz−Ixx)/Iyy, a5 = (Ixx−Iyy)/Izz."""
    return (inertia[..., _NEXT] - inertia[..., _AFTER]) / inertia


def attitude_torque(euler, euler_rate, euler_ref, euler_rate_ref, euler_acc_ref,
                    inertia_kgm2, k_att, k_rate, omega_rad) -> AttitudeOutput:
    """Eq. 30:  τ = I ( −f₂ + α̇₈ − B₇ e₇ − k₈ z₈ ),  with α₈ = η̇_d − k₇ e₇ / B₇,  z₈ = η̇ − α₈.

    All arrays (N,3) except inertia (N,3) [Ixx, Iyy, Izz; kg·m²].  e₇ = η − η_d with the yaw
    component wrapped to [−π, π).  B₇ = Ω₇³/(Ω₇ − ‖e₇‖)³; at or beyond the barrier the gap is
    floored (``GAP_FLOOR``·Ω₇) so the output stays finite, and ``breach`` says so.
    f₂ uses the corrected coefficients of erratum E2: a1 = (Iyy−Izz)/Ixx, a3 = (Izz−Ixx)/Iyy,
    a5 = (Ixx−Iyy)/Izz.
    """
    inertia = np.asarray(inertia_kgm2, dtype=float)
    return _attitude_torque_arrays(euler, euler_rate, euler_ref, euler_rate_ref, euler_acc_ref,
                                   inertia, _f2_coefficients(inertia), k_att, k_rate, omega_rad)


def _attitude_torque_arrays(euler, euler_rate, euler_ref, euler_rate_ref, euler_acc_ref,
                            inertia, f2_coefficients, k_att, k_rate, omega_rad) -> AttitudeOutput:
    """`attitude_torque` with the f₂ coefficients given (the loop computes them once)."""
    rate = np.asarray(euler_rate, dtype=float)
    e7 = np.subtract(euler, euler_ref, dtype=float)
    e7[..., 2] = wrap_angle(e7[..., 2])                   # yaw error wrapped to [−π, π)
    e7_dot = rate - euler_rate_ref
    d7 = np.sqrt(np.add.reduce(e7 * e7, axis=-1))
    gap = omega_rad - d7
    floor = GAP_FLOOR * omega_rad
    breach = gap <= floor
    gap = np.maximum(gap, floor)     # (no out=: gap is a numpy scalar for one vehicle's (3,))
    inv_b7 = (gap / omega_rad) ** 3                       # 1/B7
    b7 = 1.0 / inv_b7
    # d/dt(1/B7) = −3 (Ω−d)² ḋ / Ω³, with ḋ = e7·ė7/‖e7‖ (0 at e7 = 0).
    d7_dot = np.add.reduce(e7 * e7_dot, axis=-1) / np.where(d7 > 0.0, d7, 1.0)
    inv_b7_dot = np.where(breach, 0.0, -3.0 * gap * gap * d7_dot / omega_rad ** 3)
    inv_b7 = inv_b7[..., None]
    alpha8 = k_att * e7
    alpha8 *= inv_b7
    np.subtract(euler_rate_ref, alpha8, out=alpha8)                 # α8 = η̇_d − k7 e7 / B7
    alpha8_dot = e7_dot * inv_b7
    alpha8_dot += e7 * inv_b7_dot[..., None]
    alpha8_dot *= k_att
    np.subtract(euler_acc_ref, alpha8_dot, out=alpha8_dot)          # α̇8
    z8 = rate - alpha8
    # f2 = [a1 θ'ψ', a3 φ'ψ', a5 φ'θ'] (Eq. 9, E2).
    f2 = f2_coefficients * rate[..., _RATE_FIRST]
    f2 *= rate[..., _RATE_SECOND]
    torque = np.negative(f2, out=f2)
    torque += alpha8_dot
    torque -= b7[..., None] * e7
    z8 *= k_rate
    torque -= z8
    torque *= inertia
    return AttitudeOutput(torque_nm=torque, margin=(omega_rad - d7) / omega_rad, breach=breach)


def _per_vehicle_axes(limit: np.ndarray, n: int):
    """A filter limit (scalar, (3,) or (N,3)) as n lists of 3 floats; None for other shapes."""
    if limit.ndim == 0:
        return [[float(limit)] * 3] * n
    if limit.shape == (3,):
        return [limit.tolist()] * n
    if limit.shape == (n, 3):
        return limit.tolist()
    return None


def _filter_acceleration(command: float, value: float, rate: float, command_rate: float, max_rate: float,
                         max_acc: float, k_pos: float, k_vel: float, wrap: bool) -> float:
    """One axis of the command filter (filters.CommandFilter.update) in plain floats: the filter's
    acceleration ẋ₂ = clip(2ζω_n [clip(ω_n/(2ζ)(r − x₁) + ṙ, ±R) − x₂], ±A), the command unwrapped
    against the state first on an angle axis (yaw)."""
    if wrap:
        command = value + wrap_angle(command - value)
    rate_cmd = k_pos * (command - value) + command_rate
    if rate_cmd < -max_rate:              # min(max(·)) written out: the builtins cost more
        rate_cmd = -max_rate
    if rate_cmd > max_rate:
        rate_cmd = max_rate
    acc = k_vel * (rate_cmd - rate)
    if acc < -max_acc:
        acc = -max_acc
    if acc > max_acc:
        acc = max_acc
    return acc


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
        self._f2_coefficients = _f2_coefficients(self.inertia)      # Eq. 9 (E2), constant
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
        n = self.inertia.shape[0]
        if n <= SCALAR_MAX_VEHICLES:
            torque = self._step_floats(dt, t_s, euler_rad, euler_rate_rad_s)
            if torque is not None:
                return torque
        hold = np.minimum(np.maximum(t_s - self.setpoint_time, 0.0), self.max_extrapolation_s)
        command = self.rate_ff * hold[:, None]
        command += self.setpoint
        ref, ref_rate, ref_acc = self.filter.update(dt, command, self.rate_ff)
        out = _attitude_torque_arrays(euler_rad, euler_rate_rad_s, ref, ref_rate, ref_acc,
                                      self.inertia, self._f2_coefficients, self.k_att,
                                      self.k_rate, self.omega)
        self.reference, self.margin, self.breach = ref, out.margin, out.breach
        return out.torque_nm

    def _step_floats(self, dt: float, t_s: float, euler_rad, euler_rate_rad_s):
        """`step` in plain floats, vehicle by vehicle: the same operations as the numpy path
        (hold, CommandFilter.update, Eq. 30) in the same order (x**3 is libm's pow here, which
        can differ from numpy's in the last bit). Returns None (nothing changed) when the
        filter's shapes are not the loop's usual (N,3) ones; the numpy path runs then."""
        f = self.filter
        n = self.inertia.shape[0]
        value = f.value
        if (value.shape != (n, 3) or f.rate.shape != (n, 3) or self.setpoint.shape != (n, 3)
                or self.rate_ff.shape != (n, 3) or self.setpoint_time.shape != (n,)
                or self.inertia.shape != (n, 3)
                or (f.angle_axes is not None and f.angle_axes.shape != (3,))):
            return None
        max_rate = _per_vehicle_axes(f.max_rate, n)
        max_acc = _per_vehicle_axes(f.max_acc, n)
        if max_rate is None or max_acc is None:
            return None
        euler = np.asarray(euler_rad, dtype=float)
        euler_rate = np.asarray(euler_rate_rad_s, dtype=float)
        if euler.shape != (n, 3) or euler_rate.shape != (n, 3):
            return None
        wrap = [False] * 3 if f.angle_axes is None else f.angle_axes.tolist()
        wrap_x, wrap_y, wrap_z = wrap
        wn, zeta = f.natural_freq, f.damping
        k_pos = wn / (2.0 * zeta)           # Farrell's filter: ω_n/(2ζ) and 2ζω_n
        k_vel = 2.0 * zeta * wn
        k_att, k_rate, omega = self.k_att, self.k_rate, self.omega
        floor = GAP_FLOOR * omega
        omega3 = omega ** 3
        max_hold = self.max_extrapolation_s
        sqrt = math.sqrt
        new_value, new_rate, new_acc, torques, margins, breaches = [], [], [], [], [], []
        put_value, put_rate, put_acc, put_torque = (new_value.extend, new_rate.extend,
                                                    new_acc.extend, torques.extend)
        for (sp_x, sp_y, sp_z), (ff_x, ff_y, ff_z), t_sp, (v_x, v_y, v_z), (r_x, r_y, r_z), \
                (rmax_x, rmax_y, rmax_z), (amax_x, amax_y, amax_z), (ixx, iyy, izz), \
                (eta_x, eta_y, eta_z), (w_x, w_y, w_z) in zip(
                    self.setpoint.tolist(), self.rate_ff.tolist(), self.setpoint_time.tolist(),
                    value.tolist(), f.rate.tolist(), max_rate, max_acc, self.inertia.tolist(),
                    euler.tolist(), euler_rate.tolist()):
            # Setpoint hold with first-order extrapolation, capped.
            hold = t_s - t_sp
            if hold < 0.0:                    # min(max(·, lo), hi) written out: same result,
                hold = 0.0                    # without the builtins' call cost
            if hold > max_hold:
                hold = max_hold
            c_x, c_y, c_z = ff_x * hold + sp_x, ff_y * hold + sp_y, ff_z * hold + sp_z
            # Command filter (filters.py), explicit Euler.
            acc_x = _filter_acceleration(c_x, v_x, r_x, ff_x, rmax_x, amax_x, k_pos, k_vel, wrap_x)
            acc_y = _filter_acceleration(c_y, v_y, r_y, ff_y, rmax_y, amax_y, k_pos, k_vel, wrap_y)
            acc_z = _filter_acceleration(c_z, v_z, r_z, ff_z, rmax_z, amax_z, k_pos, k_vel, wrap_z)
            put_value((v_x + dt * r_x, v_y + dt * r_y, v_z + dt * r_z))
            put_rate((r_x + dt * acc_x, r_y + dt * acc_y, r_z + dt * acc_z))
            put_acc((acc_x, acc_y, acc_z))
            # Eq. 30 on (η_d, η̇_d, η̈_d) = (v, r, acc) before the filter's advance.
            e_x, e_y = eta_x - v_x, eta_y - v_y
            e_z = wrap_angle(eta_z - v_z)                       # yaw error wrapped to [−π, π)
            de_x, de_y, de_z = w_x - r_x, w_y - r_y, w_z - r_z
            d7 = sqrt(e_x * e_x + e_y * e_y + e_z * e_z)
            gap = omega - d7
            breach = gap <= floor
            if gap < floor:
                gap = floor
            inv_b7 = (gap / omega) ** 3                          # 1/B7 = (Ω7 − ‖e7‖)³/Ω7³
            b7 = 1.0 / inv_b7
            # d/dt(1/B7) = −3 (Ω−d)² ḋ / Ω³, with ḋ = e7·ė7/‖e7‖ (0 at e7 = 0).
            d7_dot = (e_x * de_x + e_y * de_y + e_z * de_z) / (d7 if d7 > 0.0 else 1.0)
            inv_b7_dot = 0.0 if breach else -3.0 * gap * gap * d7_dot / omega3
            # α8 = η̇_d − k7 e7/B7, z8 = η̇ − α8, α̇8; τ = I(−f2 + α̇8 − B7 e7 − k8 z8) with
            # f2 = [a1 θ'ψ', a3 φ'ψ', a5 φ'θ'] (Eq. 9, E2).
            put_torque((
                ixx * (-((iyy - izz) / ixx * w_y * w_z)
                       + (acc_x - k_att * (de_x * inv_b7 + e_x * inv_b7_dot))
                       - b7 * e_x - k_rate * (w_x - (r_x - k_att * e_x * inv_b7))),
                iyy * (-((izz - ixx) / iyy * w_x * w_z)
                       + (acc_y - k_att * (de_y * inv_b7 + e_y * inv_b7_dot))
                       - b7 * e_y - k_rate * (w_y - (r_y - k_att * e_y * inv_b7))),
                izz * (-((ixx - iyy) / izz * w_x * w_y)
                       + (acc_z - k_att * (de_z * inv_b7 + e_z * inv_b7_dot))
                       - b7 * e_z - k_rate * (w_z - (r_z - k_att * e_z * inv_b7)))))
            margins.append((omega - d7) / omega)
            breaches.append(breach)
        # The filter's new state and outputs, as CommandFilter.update leaves them: new (N,3)
        # arrays (one allocation: four disjoint C-contiguous blocks of one buffer).
        block = np.array(new_value + new_rate + new_acc + torques).reshape(4, n, 3)
        f.value, f.rate, f.acc = block[0], block[1], block[2]
        self.reference = value
        self.margin = np.array(margins)
        self.breach = np.array(breaches, dtype=bool)
        return block[3]
