"""Second-order command filter with rate and acceleration limits (Farrell, Polycarpou, Sharma &
Dong, "Command filtered backstepping", IEEE TAC 54(6), 2009), used by the autopilot's inner loop
to give the attitude law (Eq. 30) the reference derivatives η̇_d, η̈_d that the paper assumes
known (erratum E6).

Per component, with natural frequency ω_n [rad/s], damping ζ, rate limit R and acceleration
limit A (Farrell's form, with the command's rate ṙ fed forward):

    ẋ₁ = x₂
    ẋ₂ = clip( 2ζω_n [ clip( ω_n/(2ζ) (r − x₁) + ṙ, ±R ) − x₂ ], ±A )

Inside the limits this is ẋ₂ = ω_n² (r − x₁) + 2ζω_n (ṙ − x₂): a ramp r with its slope ṙ is
tracked with no lag.  The limits keep the filtered reference one the vehicle can actually fly
(A below the torque limit's angular acceleration), so a saturating command never asks the inner
loop for the impossible.  Discretised by explicit Euler, outputs taken at the start of the step
(exact for a ramp; stable for ω_n·dt < 2ζ).
"""
from __future__ import annotations

import numpy as np

from ..frames import wrap_angle


class CommandFilter:
    """Vectorised command filter over arrays of any shape (e.g. (N, 3) Euler angles of N vehicles).

    ``max_rate`` / ``max_acc``: limits R, A (scalars or arrays broadcasting to the state; inf = none).
    ``angle_axes``: boolean mask over the last axis marking wrapped angles (yaw): their command is
    unwrapped relative to the filter state so a ±π crossing is not seen as a 2π step.
    """

    def __init__(self, initial, natural_freq_rad_s: float, damping: float, *,
                 max_rate=np.inf, max_acc=np.inf, angle_axes=None):
        self.value = np.array(initial, dtype=float)
        self.rate = np.zeros_like(self.value)
        self.acc = np.zeros_like(self.value)
        self.natural_freq = float(natural_freq_rad_s)
        self.damping = float(damping)
        self.max_rate = np.asarray(max_rate, dtype=float)
        self.max_acc = np.asarray(max_acc, dtype=float)
        self.angle_axes = None if angle_axes is None else np.asarray(angle_axes, dtype=bool)

    def reset(self, index, value) -> None:
        """Restart component(s) ``index`` at ``value`` with zero rate and acceleration."""
        self.value[index] = value
        self.rate[index] = 0.0
        self.acc[index] = 0.0

    def update(self, dt: float, command, command_rate=0.0):
        """Filter output now for ``command`` (and its rate) now, then advance the state by dt [s].

        Returns (value, rate, acc) at the current time (new arrays, safe to keep).
        """
        command = np.asarray(command, dtype=float)
        value, rate = self.value, self.rate
        if self.angle_axes is not None:
            unwrapped = value + wrap_angle(command - value)
            command = np.where(self.angle_axes, unwrapped, command)
        wn, zeta = self.natural_freq, self.damping
        # np.clip's Python-level wrapper costs more than the arithmetic on small arrays.
        rate_cmd = np.minimum(np.maximum(wn / (2.0 * zeta) * (command - value) + command_rate,
                                         -self.max_rate), self.max_rate)
        acc = np.minimum(np.maximum(2.0 * zeta * wn * (rate_cmd - rate), -self.max_acc), self.max_acc)
        self.acc, self.value, self.rate = acc, value + dt * rate, rate + dt * acc
        return value, rate, acc
