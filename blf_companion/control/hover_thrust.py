"""In-flight hover-thrust estimation: the normalised thrust command that holds the vehicle's
weight, learnt from its vertical acceleration (PX4's ``mc_hover_thrust_estimator``,
``ZeroOrderHoverThrustEkf``), and the newtons-to-command map built on it.

Why: the companion commands a force u1 [N] (the law, Eq. 16) but an autopilot takes a
normalised thrust in [0, 1]. A fixed ``max_thrust_n`` maps them only if the rotors are linear
and the battery full; the real map bends (PX4's THR_MDL_FAC) and sags with the voltage, and a
wrong map is a steady altitude error. The estimate h makes the map right where the vehicle
flies: ``command = h · u1 / (m g)`` (:func:`thrust_command`), exact at hover and first-order
right around it (PX4's own position controller scales its thrust by MPC_THR_HOVER the same way).

The filter (a scalar Kalman filter with a zero-order state model, as PX4's):

    state       h                       hover thrust [-, normalised command]
    predict     P += q · dt²            (PX4's form; q = HTE_HT_NOISE²)
    measure     a_z = g (T_z / h − 1)   vertical acceleration [m/s²; ENU up] for the vertical
                                        thrust command T_z = T cosφ cosθ [-]
    H = ∂a_z/∂h = −g T_z / h²,  S = H² P + R,  K = P H / S,  h += K (a_z − g(T_z/h − 1))
    gate        (innovation²)/(γ² S) < 1 (γ = 3); a rejected sample bumps P unless the
                innovations keep one sign (a large offset, which the bump would chase)
    R           learnt from the residuals' variance (time constant 2 s), in [1, 400] (m/s²)²

The acceleration is the vertical velocity's difference over one telemetry period (the vehicle's
LOCAL_POSITION_NED), paired with the command that acted during it. Pure: floats in, floats out.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

GATE_SIZE = 3.0                      # innovation gate [standard deviations] (HTE_ACC_GATE)
MEASUREMENT_VAR_LIMITS = (1.0, 400.0)  # bounds on the learnt R [(m/s²)²] (PX4's)
HOVER_LIMITS = (0.1, 0.9)            # the estimate stays in this range [-] (PX4's)
RESIDUAL_TIME_CONSTANT_S = 1.0       # low-pass of residual and signed test ratio [s]
NOISE_LEARNING_TIME_CONSTANT_S = 2.0  # learning of R [s]
LARGE_OFFSET_RATIO = 0.2             # |low-passed signed test ratio| above this: an offset, not noise


@dataclass
class HoverThrustEstimator:
    """PX4's zero-order hover-thrust EKF (see the module doc). Call :meth:`update` once per
    telemetry period with the measured vertical acceleration and the command that caused it."""

    hover_thrust: float
    """estimate h [-, normalised command that holds the weight]"""
    variance: float = 0.01
    """P [-²] (HTE_HT_ERR_INIT 0.1 squared)"""
    process_noise: float = 0.0036
    """q^½ [-/s] (HTE_HT_NOISE)"""
    measurement_var: float = 5.0
    """R [(m/s²)²], learnt in flight"""
    gravity_mps2: float = 9.81
    residual_lpf: float = 0.0
    """low-passed residual [m/s²]"""
    test_ratio_lpf: float = 0.0
    """low-passed signed innovation test ratio [-]"""
    updates: int = 0
    """samples fused"""
    rejected: int = 0
    """samples outside the gate"""

    def __post_init__(self):
        if not HOVER_LIMITS[0] <= self.hover_thrust <= HOVER_LIMITS[1]:
            raise ValueError(f"hover thrust {self.hover_thrust:g} is outside {HOVER_LIMITS}")

    def update(self, dt_s: float, accel_up_mps2: float, thrust_vertical: float) -> float:
        """Fuse one sample: ``dt_s`` [s] since the last, vertical acceleration [m/s²; ENU up],
        the vertical thrust command T cosφ cosθ [-] that acted. Returns the estimate h [-]."""
        if not (dt_s > 0 and math.isfinite(accel_up_mps2) and math.isfinite(thrust_vertical)):
            return self.hover_thrust
        g, h = self.gravity_mps2, self.hover_thrust
        process_var = self.process_noise ** 2
        self.variance += process_var * dt_s * dt_s
        big_h = -g * thrust_vertical / (h * h)
        innovation_var = max(big_h * self.variance * big_h + self.measurement_var, self.measurement_var)
        innovation = accel_up_mps2 - (g * thrust_vertical / h - g)
        test_ratio = innovation * innovation / (GATE_SIZE * GATE_SIZE * innovation_var)
        residual = innovation
        if test_ratio < 1.0:
            gain = self.variance * big_h / innovation_var
            self.hover_thrust = min(max(h + gain * innovation, HOVER_LIMITS[0]), HOVER_LIMITS[1])
            self.variance = min(max((1.0 - gain * big_h) * self.variance, 1e-10), 1.0)
            residual = accel_up_mps2 - (g * thrust_vertical / self.hover_thrust - g)
            self.updates += 1
        else:
            self.rejected += 1
            if abs(self.test_ratio_lpf) <= LARGE_OFFSET_RATIO:
                self.variance += 1e3 * process_var * dt_s * dt_s
        alpha = dt_s / (RESIDUAL_TIME_CONSTANT_S + dt_s)
        self.residual_lpf = (1.0 - alpha) * self.residual_lpf + alpha * residual
        signed_ratio = math.copysign(min(test_ratio, 1.0), innovation)
        self.test_ratio_lpf = (1.0 - alpha) * self.test_ratio_lpf + alpha * signed_ratio
        beta = dt_s / (NOISE_LEARNING_TIME_CONSTANT_S + dt_s)
        unbiased = residual - self.residual_lpf
        self.measurement_var = min(max(
            (1.0 - beta) * self.measurement_var + beta * (unbiased * unbiased + big_h * self.variance * big_h),
            MEASUREMENT_VAR_LIMITS[0]), MEASUREMENT_VAR_LIMITS[1])
        return self.hover_thrust


def thrust_command(thrust_n: float, hover_thrust: float, mass_kg: float, gravity_mps2: float) -> float:
    """Collective thrust u1 [N; body +z] -> normalised command [0, 1] through the hover point:
    h · u1 / (m g), clipped."""
    return min(max(hover_thrust * thrust_n / (mass_kg * gravity_mps2), 0.0), 1.0)


def vertical_thrust(thrust_norm: float, roll_rad: float, pitch_rad: float) -> float:
    """The vertical part of a normalised thrust command at attitude (roll, pitch) [rad; ZYX,
    ENU/FLU]: T cosφ cosθ (the thrust vector's world-z component, Eq. 4)."""
    return thrust_norm * math.cos(roll_rad) * math.cos(pitch_rad)


MAX_SAMPLE_GAP_S = 0.05    # two samples further apart are not paired into an acceleration [s]


class HoverThrustMap:
    """The companion's newtons-to-command map through the estimated hover thrust.

    :meth:`command` maps u1 [N] with the current estimate; :meth:`observe` is called once per
    telemetry sample the law answered in flight, with the command sent: it pairs the vertical
    velocity's change since the previous such sample with the command sent then, and fuses the
    acceleration into the estimator. :meth:`interrupt` (a sample not flown by the law) breaks
    the pairing. ``initial``: h before learning [-]; None: m g / max_thrust_n.
    """

    def __init__(self, mass_kg: float, gravity_mps2: float, max_thrust_n: float,
                 initial: float | None = None, process_noise: float = 0.02):
        self.mass_kg, self.gravity_mps2 = mass_kg, gravity_mps2
        guess = initial if initial is not None else mass_kg * gravity_mps2 / max_thrust_n
        self.estimator = HoverThrustEstimator(min(max(guess, HOVER_LIMITS[0]), HOVER_LIMITS[1]),
                                              process_noise=process_noise, gravity_mps2=gravity_mps2)
        self.initial = self.estimator.hover_thrust
        self._previous: tuple | None = None   # (time [s], vertical velocity [m/s], T cosφ cosθ [-])

    @property
    def hover_thrust(self) -> float:
        return self.estimator.hover_thrust

    def command(self, thrust_n: float) -> float:
        """u1 [N] -> normalised thrust command [0, 1] (:func:`thrust_command`)."""
        return thrust_command(thrust_n, self.estimator.hover_thrust, self.mass_kg, self.gravity_mps2)

    def observe(self, time_s: float, velocity_up_mps: float, euler_rad, thrust_norm: float) -> None:
        """A flown sample: time [s; autopilot clock], vertical velocity [m/s; ENU up], attitude
        (roll, pitch, yaw) [rad; ZYX, ENU/FLU], the command sent in answer [-]."""
        previous = self._previous
        if previous is not None and 0.0 < time_s - previous[0] <= MAX_SAMPLE_GAP_S:
            dt = time_s - previous[0]
            self.estimator.update(dt, (velocity_up_mps - previous[1]) / dt, previous[2])
        self._previous = (time_s, velocity_up_mps, vertical_thrust(thrust_norm, euler_rad[0], euler_rad[1]))

    def interrupt(self) -> None:
        """The next sample starts a new pair (the law did not fly the last one)."""
        self._previous = None

    def summary(self) -> dict:
        e = self.estimator
        return {"initial": self.initial, "final": e.hover_thrust, "std": math.sqrt(e.variance),
                "updates": e.updates, "rejected": e.rejected}
