"""The distributed BLF position laws (Theorems 1 and 2) and the per-vehicle control step.

One generic per-axis law (:func:`axis_law`) serves z (paper index 1), x (3) and y (5); the altitude
law Eq. 16 and the translational laws Eq. 27 differ only in how its output is turned into an input.
Written in plain Python floats: a step for one vehicle with two neighbours costs a few µs, which
numpy's per-call overhead on 3-vectors would multiply.

Frames and units: positions [m], velocities [m/s] in ENU world; attitude ZYX (roll, pitch, yaw)
[rad] ENU world / FLU body; thrust u1 [N] along body +z.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

from ..frames import FLOAT_MATH
from .barrier import GAP_FLOOR, BarrierBreach
from .compensated import COMPENSATED, log_axis_law, realised_acceleration, tilt_scale

REGULARIZED = "regularized"
PAPER = "paper"
VARIANTS = (COMPENSATED, REGULARIZED, PAPER)
AXES = ("x", "y", "z")
_A_EPS = 1e-12  # |A| below which the paper variant's e²/A is taken at its 0/0 limit


class AxisResult(NamedTuple):
    """Output of :func:`axis_law` for one vehicle and one axis."""

    accel: float        # commanded axis acceleration w = α̇ − A − k₂ z [m/s²] (Eqs. 16, 27 before scaling)
    alpha: float        # virtual velocity α [m/s] (Eq. 17, or its regularized form)
    A: float            # A_i = B_i e_i + 2 Σ B_ij (e_i − e_j) [m, weighted]
    B: float            # tracking barrier weight B_i [-]
    margin: float       # smallest (Ω − d)/Ω over this axis' tracking and pair barriers [-]
    breached: bool      # some barrier of this axis was at or beyond its pole


def axis_law(e: float, e_dot: float, v_d: float, a_d: float,
             nb_e: Sequence[float], nb_e_dot: Sequence[float],
             k_pos: float, k_vel: float, omega_track: float, omega_pair: float,
             variant: str) -> AxisResult:
    """Distributed BLF backstepping law for one position axis of vehicle i (DESIGN.md §2).

    e, e_dot: own tracking error p − p_d [m] and its rate [m/s]; v_d, a_d: reference velocity and
    acceleration on this axis; nb_e, nb_e_dot: the neighbours' (e_j, ė_j).  Returns the commanded
    acceleration w = α̇ − A − k₂ z so that Eq. 16 is u1 = (g + w_z)·m/(cosφ cosθ) and Eq. 27 is
    u_v = w·m/u1.

        B_i  = Ω³/(Ω − |e_i|)³,   B_ij = Ω_ij³/(Ω_ij − |e_i − e_j|)³  (E4: |e_i − e_j|, not |d_ij − L_ij|)
        A_i  = B_i e_i + 2 Σ_j B_ij (e_i − e_j)  = D_i e_i − 2 Σ_j B_ij e_j   (Eq. 17; D_i per E3)
        α    = v_d − k₁ e²/A  (paper, Eq. 17)   or   α = v_d − k₁ A  (regularized, E5)
        z    = v − α,  w = α̇ − A − k₂ z                                      (Eqs. 16, 27)

    α̇ is analytic (E6): d/dt(B e) = B ė (1 + 3|e|/(Ω − |e|)) and likewise for each pair term.
    """
    size = abs(e)
    gap = omega_track - size
    margin = gap / omega_track                   # true margin, negative once breached
    floor = GAP_FLOOR * omega_track
    breached = gap <= floor
    if breached:
        gap = floor
    ratio = omega_track / gap
    b_track = ratio * ratio * ratio
    A = b_track * e
    A_dot = b_track * e_dot * (1.0 + 3.0 * size / gap)
    D = b_track
    floor = GAP_FLOOR * omega_pair
    for e_j, e_dot_j in zip(nb_e, nb_e_dot):
        delta = e - e_j
        size = abs(delta)
        gap = omega_pair - size
        m = gap / omega_pair
        if m < margin:
            margin = m
        if gap <= floor:
            breached = True
            gap = floor
        ratio = omega_pair / gap
        b_pair = ratio * ratio * ratio
        A += 2.0 * b_pair * delta
        A_dot += 2.0 * b_pair * (e_dot - e_dot_j) * (1.0 + 3.0 * size / gap)
        D += 2.0 * b_pair
    if variant == REGULARIZED:
        shaping = k_pos * A                      # α = v_d − k₁ A
        shaping_dot = k_pos * A_dot
    elif abs(A) > _A_EPS:                        # paper, Eq. 17: α = v_d − k₁ e²/A
        shaping = k_pos * e * e / A
        shaping_dot = k_pos * (2.0 * e * e_dot * A - e * e * A_dot) / (A * A)
    else:                                        # paper at its 0/0 point: e²/A → e/D as A → D e
        shaping = k_pos * e / D
        shaping_dot = k_pos * e_dot / D
    alpha = v_d - shaping
    alpha_dot = a_d - shaping_dot
    z = e_dot + shaping                          # z = v − α, with v = v_d + ė
    return AxisResult(alpha_dot - A - k_vel * z, alpha, A, b_track, margin, breached)


def desired_roll_pitch(u_v3, u_v5, yaw, s_max, m=FLOAT_MATH):
    """Eq. 29 with E1 (sinψ sinφ in Eq. 7): the desired roll and pitch [rad; ZYX, ENU/FLU] that
    point the thrust along the virtual inputs u_v3, u_v5 [-] at yaw ψ [rad], each sine limited
    to ±``s_max``. Returns (roll, pitch, clipped). Plain floats, or numpy arrays with
    ``m=frames.ARRAY_MATH`` (the autopilot's position controller): one formula for both.

        sin φ_d = u_v3 sinψ − u_v5 cosψ,   sin θ_d = (u_v3 cosψ + u_v5 sinψ) / cos φ_d
    """
    s_yaw, c_yaw = m.sin(yaw), m.cos(yaw)
    s_roll = u_v3 * s_yaw - u_v5 * c_yaw
    s_roll_clipped = m.clip(s_roll, -s_max, s_max)
    roll = m.asin(s_roll_clipped)
    s_pitch = (u_v3 * c_yaw + u_v5 * s_yaw) / m.cos(roll)
    s_pitch_clipped = m.clip(s_pitch, -s_max, s_max)
    return roll, m.asin(s_pitch_clipped), (s_roll != s_roll_clipped) | (s_pitch != s_pitch_clipped)


def nominal_euler_rate(acc, jerk, yaw: float, gravity: float) -> tuple:
    """η̇ of the attitude that flies the reference exactly (e ≡ 0), from its acceleration and jerk.

    On the reference, Eq. 4 gives the specific thrust T = ‖a + g e_z‖ and Eq. 29 the attitude
    sinφ = (a_x sinψ − a_y cosψ)/T, sinθ = (a_x cosψ + a_y sinψ)/(T cosφ); differentiating with
    ȧ = jerk and ψ̇ = 0 gives the rates (E6, the analytic option: open loop, so it cannot feed the
    closed-loop error back through the rate feed-forward).  Returns (φ̇, θ̇, ψ̇) [rad/s].
    """
    ax, ay, az = acc[0], acc[1], acc[2] + gravity
    jx, jy, jz = jerk[0], jerk[1], jerk[2]
    s_yaw, c_yaw = math.sin(yaw), math.cos(yaw)
    thrust = math.sqrt(ax * ax + ay * ay + az * az)
    thrust_dot = (ax * jx + ay * jy + az * jz) / thrust
    n_roll = ax * s_yaw - ay * c_yaw                      # T sinφ
    s_roll = n_roll / thrust
    c_roll = math.sqrt(max(1.0 - s_roll * s_roll, 1e-12))
    roll_dot = ((jx * s_yaw - jy * c_yaw) * thrust - n_roll * thrust_dot) / (thrust * thrust * c_roll)
    n_pitch = ax * c_yaw + ay * s_yaw                     # T cosφ sinθ
    d_pitch = thrust * c_roll
    d_pitch_dot = thrust_dot * c_roll - thrust * s_roll * roll_dot
    s_pitch = n_pitch / d_pitch
    c_pitch = math.sqrt(max(1.0 - s_pitch * s_pitch, 1e-12))
    pitch_dot = ((jx * c_yaw + jy * s_yaw) * d_pitch - n_pitch * d_pitch_dot) / (d_pitch * d_pitch * c_pitch)
    return (roll_dot, pitch_dot, 0.0)


def predict_neighbour_error(error, error_rate, age_s: float) -> tuple:
    """A neighbour's (e, ė) sampled ``age_s`` [s] ago, carried to now at constant ė.

    Neighbour samples arrive one control step late; the pair terms B_ij (e_i − e_j) of Eq. 17 are
    differences of nearly equal errors, so comparing a fresh e_i with a stale e_j injects an error
    of ė·age that the barrier weights amplify during transients.
    """
    return ((error[0] + error_rate[0] * age_s, error[1] + error_rate[1] * age_s, error[2] + error_rate[2] * age_s),
            tuple(error_rate))


@dataclass(frozen=True)
class AxisParams:
    """Gains and barrier bounds of one position axis (paper pairs (k1,k2) z, (k3,k4) x, (k5,k6) y)."""

    k_pos: float            # k₁/k₃/k₅ [1/s]
    k_vel: float            # k₂/k₄/k₆ [1/s]
    omega_track_m: float    # Ω_idH [m]
    omega_pair_m: float     # Ω_ijH [m]


@dataclass(frozen=True)
class VehicleLawParams:
    """Everything the per-vehicle step needs besides the measurements."""

    vehicle_id: int
    axes: tuple[AxisParams, AxisParams, AxisParams]   # x, y, z
    variant: str                     # "compensated" | "regularized" | "paper"
    mass_kg: float
    gravity_mps2: float
    max_thrust_n: float              # thrust that normalised 1.0 stands for [N]
    tilt_max_rad: float              # limit on |φ_d| and |θ_d|
    yaw_rad: float                   # desired yaw ψ_d [rad; ENU, 0 = east], held constant
    # Only the "compensated" variant reads the fields below (control/compensated.py).
    pair_weight: float = 1.0         # c in A_i = B_i e_i + 2c Σ_j B_ij (e_i − e_j) [-], > 0
    observer_gain: float = 0.0       # ℓ of the disturbance observer [1/s]; 0 = no observer
    max_disturbance: float = 3.0     # clamp on |d̂| per axis [m/s²]
    max_dt_s: float = 0.1            # longest step integrated at once [s] (a gap beyond is clamped)
    shaping_speed: float = 0.0       # V̄: |α − v_d| < V̄ via V̄ tanh(k₁A/V̄) [m/s]; 0 = linear k₁A

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        if not self.pair_weight > 0:
            raise ValueError(f"pair_weight must be > 0, got {self.pair_weight!r}")
        if not self.observer_gain >= 0:
            raise ValueError(f"observer_gain must be >= 0, got {self.observer_gain!r}")


class ControlOutput(NamedTuple):
    """One setpoint and the diagnostics the logs need.  Frames: ENU world, FLU body, ZYX Euler."""

    thrust_n: float                  # u1 after clipping [N]
    thrust_norm: float               # u1 / max thrust, in [0, 1]
    euler_d: tuple                   # (φ_d, θ_d, ψ_d) [rad] (Eq. 29, after tilt clipping)
    euler_rate_d: tuple              # η̇ of the nominal trajectory [rad/s] (feed-forward; body rates at the link)
    error: tuple                     # e = p − p_d (x, y, z) [m]
    error_rate: tuple                # ė = v − v_d [m/s]
    B: tuple                         # tracking barrier weights (x, y, z)
    A: tuple                         # (x, y, z)
    alpha: tuple                     # virtual velocities (x, y, z) [m/s]
    margin_min: float                # smallest (Ω − d)/Ω over every position barrier of this vehicle
    sat_tilt: bool                   # φ_d or θ_d was clipped to the tilt limit
    sat_thrust: bool                 # u1 was clipped to [0, max thrust]
    breach: BarrierBreach | None     # the first barrier found at or beyond its pole, else None
    # Fields below are filled by the "compensated" variant only (defaults for the others).
    accel_cmd: tuple = (0.0, 0.0, 0.0)        # commanded w_c (x, y, z) before saturation [m/s²; ENU]
    accel_realised: tuple = (0.0, 0.0, 0.0)   # a_r from measured attitude and last thrust [m/s²; ENU]
    disturbance: tuple = (0.0, 0.0, 0.0)      # observer estimate d̂ [m/s²; ENU]
    compensation: tuple = (0.0, 0.0, 0.0)     # Farrell compensation state ξ [m/s; ENU]
    lyapunov: float = 0.0                     # this vehicle's share of V = V₁ + ½Σz̄² [m²]
    budget: float = 0.0                       # ∫ Σ max(0, A(ξ − σ)) dt so far [m²]: V(t) ≤ V(0) + Σ budgets (+ d̃ term)


class FormationController:
    """Per-vehicle step of the formation law; the companion calls :meth:`step` once per telemetry sample.

    ``paper`` and ``regularized`` are stateless: the same inputs always give the same setpoint.
    ``compensated`` keeps, per ENU axis, the observer state ζ [m/s], the compensation state
    ξ [m/s], the last commanded acceleration w_c [m/s²] and the last thrust u1 [N], advanced by the
    time between successive ``t_s`` (first call and non-increasing t_s: no advance — a step back
    becomes the new time origin — the observer
    re-seated on the measured velocity with d̂ kept; a gap longer than ``max_dt_s`` is integrated
    as ``max_dt_s``).  :meth:`reset` forgets them (e.g. on arming
    or when offboard starts).
    """

    def __init__(self, params: VehicleLawParams):
        self.params = params
        self._s_max = math.sin(params.tilt_max_rad)                  # tilt limit as a sine
        self._u_min = 0.1 * params.mass_kg * params.gravity_mps2     # compensated: thrust floor [N]
        self.reset()

    def reset(self) -> None:
        """Forget the compensated variant's internal states (observer, compensation, last inputs)."""
        self._t_prev = None               # t_s of the last step [s]
        self._zeta = [0.0, 0.0, 0.0]      # observer state ζ [m/s]
        self._d_hat = [0.0, 0.0, 0.0]     # d̂ [m/s²]
        self._xi = [0.0, 0.0, 0.0]        # ξ [m/s]
        self._w_prev = [0.0, 0.0, 0.0]    # w_c of the last step [m/s²]
        self._a_prev = [0.0, 0.0, 0.0]    # a_r at the last step [m/s²]
        self._u1_prev = self.params.mass_kg * self.params.gravity_mps2   # last thrust sent [N]
        self._budget = 0.0
        self._decay_dt = None             # dt for which _decay = e^(−k₂ dt) was computed [s]
        self._decay = [1.0, 1.0, 1.0]

    def step(self, t_s: float, position_m, velocity_mps, euler_rad,
             ref_position_m, ref_velocity_mps, ref_acceleration_mps2, ref_jerk_mps3,
             neighbours: Sequence[tuple[int, Sequence[float], Sequence[float]]] = ()) -> ControlOutput:
        """Compute u1 and the attitude target from the vehicle's state and its neighbours' errors.

        position/velocity/euler: own state (3 floats each; ENU, ZYX); ref_*: the vehicle's reference
        p_d, v_d, a_d, j_d; neighbours: ``(id, e_j (x,y,z) [m], ė_j (x,y,z) [m/s])`` for each live
        neighbour.
        """
        p = self.params
        if p.variant == COMPENSATED:
            return self._step_compensated(t_s, position_m, velocity_mps, euler_rad, ref_position_m,
                                          ref_velocity_mps, ref_acceleration_mps2, ref_jerk_mps3, neighbours)
        e = (position_m[0] - ref_position_m[0], position_m[1] - ref_position_m[1],
             position_m[2] - ref_position_m[2])
        e_dot = (velocity_mps[0] - ref_velocity_mps[0], velocity_mps[1] - ref_velocity_mps[1],
                 velocity_mps[2] - ref_velocity_mps[2])
        if neighbours:      # the neighbours' e_j and ė_j per axis
            nb_e = tuple(zip(*[nb[1] for nb in neighbours]))
            nb_e_dot = tuple(zip(*[nb[2] for nb in neighbours]))
        else:
            nb_e = nb_e_dot = ((), (), ())
        variant = p.variant
        ax, ay, az = p.axes
        rx = axis_law(e[0], e_dot[0], ref_velocity_mps[0], ref_acceleration_mps2[0], nb_e[0], nb_e_dot[0],
                      ax.k_pos, ax.k_vel, ax.omega_track_m, ax.omega_pair_m, variant)
        ry = axis_law(e[1], e_dot[1], ref_velocity_mps[1], ref_acceleration_mps2[1], nb_e[1], nb_e_dot[1],
                      ay.k_pos, ay.k_vel, ay.omega_track_m, ay.omega_pair_m, variant)
        rz = axis_law(e[2], e_dot[2], ref_velocity_mps[2], ref_acceleration_mps2[2], nb_e[2], nb_e_dot[2],
                      az.k_pos, az.k_vel, az.omega_track_m, az.omega_pair_m, variant)
        roll, pitch, yaw = euler_rad[0], euler_rad[1], euler_rad[2]
        m = p.mass_kg
        # Eq. 16: u1 = (g + α̇ − A − k₂z)·m/(cosφ cosθ), with the tilt factor floored at 80° of tilt.
        tilt_factor = max(math.cos(roll) * math.cos(pitch), 0.17)
        u1 = (p.gravity_mps2 + rz.accel) * m / tilt_factor
        sat_thrust = not (0.0 <= u1 <= p.max_thrust_n)
        u1 = min(max(u1, 0.0), p.max_thrust_n)
        # Eq. 27: u_v = (α̇ − A − k z)·m/u1 (u1 floored at 10 % of hover to stay finite).
        inv_g4 = m / max(u1, 0.1 * m * p.gravity_mps2)
        u_v3 = rx.accel * inv_g4
        u_v5 = ry.accel * inv_g4
        roll_d, pitch_d, sat_tilt = desired_roll_pitch(u_v3, u_v5, yaw, self._s_max)
        euler_d = (roll_d, pitch_d, p.yaw_rad)
        if not math.isfinite(u1 + roll_d + euler_d[1]):
            raise ValueError(f"vehicle {p.vehicle_id}: non-finite control input at t={t_s} "
                             f"(state {position_m}, {velocity_mps}, {euler_rad}; neighbours {neighbours})")
        euler_rate_d = nominal_euler_rate(ref_acceleration_mps2, ref_jerk_mps3, p.yaw_rad, p.gravity_mps2)
        margin_min = min(rx.margin, ry.margin, rz.margin)
        breach = None
        if rx.breached or ry.breached or rz.breached:
            breach = self._first_breach(t_s, e, neighbours)
        return ControlOutput(u1, u1 / p.max_thrust_n, euler_d, euler_rate_d, e, e_dot,
                             (rx.B, ry.B, rz.B), (rx.A, ry.A, rz.A), (rx.alpha, ry.alpha, rz.alpha),
                             margin_min, sat_tilt, sat_thrust, breach)

    def _step_compensated(self, t_s, position_m, velocity_mps, euler_rad, ref_position_m,
                          ref_velocity_mps, ref_acceleration_mps2, ref_jerk_mps3, neighbours) -> ControlOutput:
        """The saturation-aware law (control/compensated.py for the equations and the guarantee)."""
        p = self.params
        m, g = p.mass_kg, p.gravity_mps2
        e = [position_m[i] - ref_position_m[i] for i in range(3)]
        e_dot = [velocity_mps[i] - ref_velocity_mps[i] for i in range(3)]
        # Refuse a non-finite sample before it reaches the observer / compensation states (one bad
        # sample must not poison every later step).
        if not math.isfinite(t_s + sum(e) + sum(e_dot) + euler_rad[0] + euler_rad[1] + euler_rad[2]):
            raise ValueError(f"vehicle {p.vehicle_id}: non-finite control input at t={t_s} "
                             f"(state {position_m}, {velocity_mps}, {euler_rad})")
        # Time step from successive t_s: nothing to integrate on the first call or unless time
        # advanced (a step back, e.g. a restarted mission clock, becomes the new origin).
        first = self._t_prev is None
        dt = 0.0 if first else min(t_s - self._t_prev, p.max_dt_s)
        self._t_prev = t_s
        # Realised virtual input: the last thrust sent, at the attitude the vehicle has now.
        a_r = realised_acceleration(self._u1_prev, euler_rad, m, g)
        ell = p.observer_gain
        zeta, d_hat, xi = self._zeta, self._d_hat, self._xi
        if first or dt <= 0.0:
            # Re-seat ζ on the measured velocity, keeping d̂ (0 on the first call): while mission time
            # does not advance (e.g. the companion before start) the observer neither integrates
            # nor jumps when it does.
            for i in range(3):
                zeta[i] = velocity_mps[i] - (d_hat[i] / ell if ell > 0.0 else 0.0)
        else:
            dmax = p.max_disturbance
            if dt != self._decay_dt:              # e^(−k₂ dt) per axis, recomputed only when dt changes
                self._decay_dt = dt
                self._decay = [math.exp(-p.axes[i].k_vel * dt) for i in range(3)]
            decays = self._decay
            for i in range(3):
                # Observer ζ̇ = a_r + d̂ (trapezoid on a_r), d̂ = ℓ(v − ζ), clamped (anti-windup).
                zeta[i] += dt * (0.5 * (a_r[i] + self._a_prev[i]) + d_hat[i])
                d = ell * (velocity_mps[i] - zeta[i])
                if d > dmax or d < -dmax:
                    d = math.copysign(dmax, d)
                    zeta[i] = velocity_mps[i] - d / ell
                d_hat[i] = d
                # Farrell's compensation: ξ̇ = −k₂ ξ + (a_r − w_c), exact discretisation of the decay.
                decay = decays[i]
                xi[i] = decay * xi[i] + (1.0 - decay) / p.axes[i].k_vel * (a_r[i] - self._w_prev[i])
        self._a_prev = a_r
        results = []
        for i in range(3):
            ax = p.axes[i]
            results.append(log_axis_law(e[i], e_dot[i], ref_velocity_mps[i], ref_acceleration_mps2[i],
                                        [nb[1][i] for nb in neighbours], [nb[2][i] for nb in neighbours],
                                        ax.k_pos, ax.k_vel, ax.omega_track_m, ax.omega_pair_m, p.pair_weight,
                                        p.shaping_speed))
        rx, ry, rz = results
        w = [rx.accel - d_hat[0], ry.accel - d_hat[1], rz.accel - d_hat[2]]
        if not math.isfinite(w[0] + w[1] + w[2]):     # e.g. a non-finite neighbour: before any clamp hides it
            raise ValueError(f"vehicle {p.vehicle_id}: non-finite control input at t={t_s} "
                             f"(state {position_m}, {velocity_mps}, {euler_rad}; neighbours {neighbours})")
        roll, pitch, yaw = euler_rad[0], euler_rad[1], euler_rad[2]
        # Eq. 16 on w_z: thrust for the vertical demand at the current tilt (floored at 80°).
        tilt_factor = max(math.cos(roll) * math.cos(pitch), 0.17)
        u1 = (g + w[2]) * m / tilt_factor
        u_min = self._u_min
        sat_thrust = not (u_min <= u1 <= p.max_thrust_n)
        u1 = min(max(u1, u_min), p.max_thrust_n)
        # Eq. 27, then Eq. 29 on the direction-preserving scaled (u_v3, u_v5): no per-angle clipping.
        u_v3, u_v5 = w[0] * m / u1, w[1] * m / u1
        s_max = self._s_max
        lam = tilt_scale(u_v3, u_v5, yaw, s_max)
        sat_tilt = lam < 1.0
        u_v3 *= lam
        u_v5 *= lam
        roll_d, pitch_d, _ = desired_roll_pitch(u_v3, u_v5, yaw, s_max)   # inside by λ; clip is a guard
        euler_d = (roll_d, pitch_d, p.yaw_rad)
        if not math.isfinite(u1 + roll_d + euler_d[1]):
            raise ValueError(f"vehicle {p.vehicle_id}: non-finite control input at t={t_s} "
                             f"(state {position_m}, {velocity_mps}, {euler_rad}; neighbours {neighbours})")
        self._w_prev = w
        self._u1_prev = u1
        euler_rate_d = nominal_euler_rate(ref_acceleration_mps2, ref_jerk_mps3, p.yaw_rad, g)
        margin_min = min(rx.margin, ry.margin, rz.margin)
        breach = None
        if rx.breached or ry.breached or rz.breached:
            breach = self._first_breach(t_s, e, neighbours)
        lyap = rx.V + ry.V + rz.V
        spent = 0.0
        for i, r in enumerate(results):
            sigma = ref_velocity_mps[i] - r.alpha                 # shaping term σ = v_d − α
            zbar = e_dot[i] + sigma - xi[i]                       # z̄ = v − α − ξ
            lyap += 0.5 * zbar * zbar
            residual = r.A * (xi[i] - sigma)                      # the part of V̇ not ≤ 0 in (*)
            if residual > 0.0:
                spent += residual
        if dt > 0.0:
            self._budget += spent * dt
        return ControlOutput(u1, u1 / p.max_thrust_n, euler_d, euler_rate_d, tuple(e), tuple(e_dot),
                             (rx.B, ry.B, rz.B), (rx.A, ry.A, rz.A), (rx.alpha, ry.alpha, rz.alpha),
                             margin_min, sat_tilt, sat_thrust, breach,
                             tuple(w), a_r, tuple(d_hat), tuple(xi), lyap, self._budget)

    def _first_breach(self, t_s, e, neighbours) -> BarrierBreach:
        """Name the barrier that was reached (rare path, only called on a breach)."""
        p = self.params
        for i, name in enumerate(AXES):
            ax = p.axes[i]
            if abs(e[i]) >= ax.omega_track_m * (1.0 - GAP_FLOOR):
                return BarrierBreach("track", name, p.vehicle_id, None, abs(e[i]), ax.omega_track_m, t_s)
            for nb_id, e_j, _ in neighbours:
                d = abs(e[i] - e_j[i])
                if d >= ax.omega_pair_m * (1.0 - GAP_FLOOR):
                    return BarrierBreach("pair", name, p.vehicle_id, nb_id, d, ax.omega_pair_m, t_s)
        raise AssertionError("breach flagged but no barrier found")
