"""Second-order command filter (Farrell, Polycarpou, Sharma & Dong, "Command filtered backstepping",
IEEE TAC 54(6), 2009), used to give the attitude law (Eq. 30) the reference derivatives η̇_d, η̈_d
that the paper assumes known (erratum E6).

Filter, per component, with natural frequency ω_n [rad/s] and damping ζ:

    ẋ₁ = x₂
    ẋ₂ = ω_n² (r − x₁) + 2 ζ ω_n (ṙ − x₂)

r is the raw command and ṙ an optional feed-forward of its rate (0 when unknown). With ṙ given,
a ramp command is tracked with no steady-state lag; without it x₂ still converges to the ramp's
slope, which is how the companion estimates η̇_d.  Discretised by explicit Euler, with the
outputs taken at the start of the step, where they are exact for a ramp (stable for
ω_n·dt < 2ζ; the defaults give 0.08 at 500 Hz and 0.4 at 100 Hz).
"""
from __future__ import annotations

import numpy as np


def command_filter_step(x, x_rate, command, command_rate, dt, natural_freq, damping):
    """One filter step; works on floats and on numpy arrays alike (plain arithmetic only).

    (x, x_rate) is the state now and ``command`` the command now.  Returns (x_acc, x_next,
    x_rate_next): the filtered acceleration now, and the state dt later.
    """
    x_acc = natural_freq * natural_freq * (command - x) + 2.0 * damping * natural_freq * (command_rate - x_rate)
    return x_acc, x + dt * x_rate, x_rate + dt * x_acc


class CommandFilter:
    """Vectorised command filter over arrays of any shape (e.g. (N, 3) Euler angles of N vehicles).

    ``angle_axes``: boolean mask over the last axis marking wrapped angles (yaw): their command is
    unwrapped relative to the filter state so a ±π crossing is not seen as a 2π step.
    """

    def __init__(self, initial, natural_freq_rad_s: float, damping: float, angle_axes=None):
        self.value = np.array(initial, dtype=float)
        self.rate = np.zeros_like(self.value)
        self.acc = np.zeros_like(self.value)
        self.natural_freq = float(natural_freq_rad_s)
        self.damping = float(damping)
        self.angle_axes = None if angle_axes is None else np.asarray(angle_axes, dtype=bool)

    def reset(self, index, value) -> None:
        """Restart component(s) ``index`` at ``value`` with zero rate and acceleration."""
        self.value[index] = value
        self.rate[index] = 0.0
        self.acc[index] = 0.0

    def update(self, dt: float, command, command_rate=0.0):
        """Filter output now for ``command`` now, then advance the state by dt [s].

        Returns (value, rate, acc) at the current time (new arrays, safe to keep).
        """
        command = np.asarray(command, dtype=float)
        if self.angle_axes is not None:
            unwrapped = self.value + (command - self.value + np.pi) % (2.0 * np.pi) - np.pi
            command = np.where(self.angle_axes, unwrapped, command)
        value, rate = self.value, self.rate
        self.acc, self.value, self.rate = command_filter_step(
            value, rate, command, command_rate, dt, self.natural_freq, self.damping)
        return value, rate, self.acc
