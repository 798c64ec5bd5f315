"""Delay compensation: the vehicle's state predicted forward over the MAVLink round trip.

A sample of age τ_down reaches the companion, and the setpoint it computes acts τ_up later: the
law of Theorems 1-2 then closes its loop on a state τ = τ_down + τ_up old, which with the paper
mission's gains (velocity loop ~8 rad/s, a rate-limited attitude chain) costs the phase margin
at τ ≈ 50-100 ms (README "Faults", "Imperfect links"). A Smith-style predictor restores it: the
measured state is carried to the instant the new setpoint takes effect with the vehicle's own
model, driven by the setpoints already sent (which act during that window):

    η̇ = sat_R((η_sp − η) / τ_att)        attitude toward the setpoint through the inner loop
                                           (first order; time constant τ_att = 2ζ/ω_n of the
                                           command filter, rate limit R = its max rate)
    v̇ = a(u1, η) + d̂                     Eq. 4 (compensated.realised_acceleration) with the
    ṗ = v                                 thrust last commanded, plus the observer's estimate

Per substep h the attitude is advanced exactly (η_sp + (η − η_sp) e^(−h/τ_att), the step capped
at R h), the velocity and position by the trapezoid on a (exact for constant a).

Frames and units: positions [m], velocities [m/s] ENU world; attitude ZYX (roll, pitch, yaw)
[rad] ENU world / FLU body; thrust [N]; times [s; the autopilot's clock].
"""
from __future__ import annotations

import bisect
import collections
import itertools
import math
import operator
from dataclasses import dataclass
from typing import Sequence

from ..frames import wrap_angle
from .compensated import realised_acceleration

MAX_DELAY_S = 0.2
"""the largest round trip compensated [s]: beyond it the model's error outgrows the delay's"""
MIN_DELAY_S = 0.01
"""a measured round trip below this (a control period at 100 Hz) is not compensated: the law is
tuned and validated at zero delay offline, and there the model's own error is the size of the
delay (the 10-vehicle rings SITL, loaded to 0.66x real time: 2-4 ms compensated raised the
formation RMSE from 3.2e-5 to 3.9e-5 m) [s]"""
SUBSTEP_S = 0.005
"""integration substep of the prediction [s]"""
_APPLY_TIME = operator.itemgetter(0)     # of a sent setpoint (t_apply, euler_sp, thrust_n)


@dataclass(frozen=True)
class VehicleModel:
    """What the predictor knows of the vehicle: mass [kg], g [m/s²], the inner loop's time constant
    τ_att [s] and rate limit [rad/s]."""

    mass_kg: float
    gravity_mps2: float
    attitude_time_constant_s: float
    max_rate_rad_s: float


def predict_state(position, velocity, euler, t0_s: float, t1_s: float,
                  setpoints: Sequence[tuple], model: VehicleModel, disturbance=(0.0, 0.0, 0.0),
                  substep_s: float = SUBSTEP_S) -> tuple[tuple, tuple, tuple]:
    """The state (p, v, η) at ``t1_s`` from the one measured at ``t0_s`` (the model above).

    ``setpoints``: ``(t_apply, euler_sp, thrust_n)`` sorted by t_apply; the one in force at t is
    the last with t_apply <= t (before the first: the first). ``disturbance``: d̂ [m/s²; ENU].
    t1 <= t0 or no setpoints: the measured state unchanged.

    Plain floats per axis (runs once per control step: tuples and per-axis loops cost more than
    the arithmetic), every operation in the order of the equations above.
    """
    if not setpoints or not t1_s > t0_s:
        return tuple(position), tuple(velocity), tuple(euler)
    m, g, tau, rate = model.mass_kg, model.gravity_mps2, model.attitude_time_constant_s, model.max_rate_rad_s
    px, py, pz = position
    vx, vy, vz = velocity
    roll, pitch, yaw = euler
    dx, dy, dz = disturbance
    n = len(setpoints)
    k = 0
    while k + 1 < n and setpoints[k + 1][0] <= t0_s:
        k += 1
    t = t0_s
    ax, ay, az = realised_acceleration(setpoints[k][2], (roll, pitch, yaw), m, g)
    ax, ay, az = ax + dx, ay + dy, az + dz
    while t < t1_s - 1e-12:
        if k + 1 < n and setpoints[k + 1][0] <= t + 1e-12:
            while k + 1 < n and setpoints[k + 1][0] <= t + 1e-12:
                k += 1
            ax, ay, az = realised_acceleration(setpoints[k][2], (roll, pitch, yaw), m, g)   # the thrust steps here
            ax, ay, az = ax + dx, ay + dy, az + dz
        h = min(substep_s, t1_s - t)
        if k + 1 < n:
            h = min(h, setpoints[k + 1][0] - t)     # a new setpoint starts a substep
        _, target, thrust = setpoints[k]
        decay = math.exp(-h / tau) if tau > 0.0 else 0.0
        cap = rate * h
        gain = 1.0 - decay
        roll += max(-cap, min(cap, gain * (target[0] - roll)))
        pitch += max(-cap, min(cap, gain * (target[1] - pitch)))
        yaw += max(-cap, min(cap, gain * wrap_angle(target[2] - yaw)))
        nx, ny, nz = realised_acceleration(thrust, (roll, pitch, yaw), m, g)
        nx, ny, nz = nx + dx, ny + dy, nz + dz
        half_h, h2 = 0.5 * h, h * h
        px += h * vx + h2 * (ax / 3.0 + nx / 6.0)
        py += h * vy + h2 * (ay / 3.0 + ny / 6.0)
        pz += h * vz + h2 * (az / 3.0 + nz / 6.0)
        vx += half_h * (ax + nx)
        vy += half_h * (ay + ny)
        vz += half_h * (az + nz)
        ax, ay, az, t = nx, ny, nz, t + h
    return (px, py, pz), (vx, vy, vz), (roll, pitch, yaw)


class DelayCompensator:
    """The setpoints sent over the last round trip and the delay estimate, for :func:`predict_state`.

    ``fixed_delay_s``: a configured round trip [s] (None: measured, ``auto``). The measured one is
    the link's (MAVLink TIMESYNC's round trip on a real link: sample taken -> its setpoint acts is
    the downlink plus the uplink), the median of the last ``window`` observations (robust to the
    jitter of loss), 0 below MIN_DELAY_S, bounded to ``max_delay_s``; the downlink is taken as half
    of it.
    """

    def __init__(self, model: VehicleModel, fixed_delay_s: float | None = None,
                 max_delay_s: float = MAX_DELAY_S, window: int = 25):
        self.model, self.fixed_delay_s, self.max_delay_s = model, fixed_delay_s, max_delay_s
        self._round_trips = collections.deque(maxlen=window)
        self._ordered: list[float] = []      # the same values, sorted (kept so, not re-sorted per step)
        self._sent: collections.deque = collections.deque(maxlen=64)
        self._sent_count = 0                 # setpoints ever given to sent()
        self._descent = 0                    # number (in sent() order) of the last one applying
                                             # before its predecessor (a round trip that fell)
        self._estimate_s = 0.0 if fixed_delay_s is None else min(fixed_delay_s, max_delay_s)

    def observe_round_trip(self, round_trip_s: float) -> None:
        """The link's measured round trip [s] (ignored when not finite or negative, or with a
        fixed delay); the estimate is updated here, once per observation, not on every read."""
        if self.fixed_delay_s is not None or not (math.isfinite(round_trip_s) and round_trip_s >= 0.0):
            return
        trips, ordered = self._round_trips, self._ordered
        if len(trips) == trips.maxlen:       # the oldest leaves the window (the leftmost of its equals)
            del ordered[bisect.bisect_left(ordered, trips[0])]
        trips.append(round_trip_s)
        bisect.insort_right(ordered, round_trip_s)
        measured = ordered[len(ordered) // 2]
        self._estimate_s = 0.0 if measured < MIN_DELAY_S else min(measured, self.max_delay_s)

    @property
    def round_trip_s(self) -> float:
        """The delay compensated: sample taken -> its setpoint acts [s] (0 until measured)."""
        return self._estimate_s

    @property
    def downlink_s(self) -> float:
        """The telemetry's estimated age when it arrives [s]: half the round trip."""
        return 0.5 * self.round_trip_s

    def sent(self, now_s: float, euler_sp, thrust_n: float) -> None:
        """A setpoint left at ``now_s`` [s; the autopilot's clock, i.e. the sample's time plus its
        age]: it acts half a round trip later."""
        sent = self._sent
        t_apply = now_s + 0.5 * self.round_trip_s
        if sent and not t_apply >= sent[-1][0]:
            self._descent = self._sent_count
        sent.append((t_apply, tuple(euler_sp), float(thrust_n)))
        self._sent_count += 1
        horizon = now_s - 2.0 * self.max_delay_s
        while len(sent) > 1 and sent[1][0] < horizon:
            sent.popleft()

    def predict(self, sample_time_s: float, position, velocity, euler, disturbance=(0.0, 0.0, 0.0)):
        """(t_pred, p, v, η): the state at the instant a setpoint computed now acts.

        predict_state starts from the last setpoint applying by ``sample_time_s`` (it scans from
        the first while the next applies by then): when the setpoints kept are in order of
        t_apply (no descent left but at index 0) that one is found by bisection and the ones
        before it are not handed over (the same start, the same numbers)."""
        t1 = sample_time_s + self.round_trip_s
        sent = self._sent
        if self._sent_count - len(sent) >= self._descent:       # in order from the first kept on
            first = max(bisect.bisect_right(sent, sample_time_s, key=_APPLY_TIME) - 1, 0)
            setpoints = list(itertools.islice(sent, first, None))
        else:
            setpoints = list(sent)
        return (t1, *predict_state(position, velocity, euler, sample_time_s, t1, setpoints,
                                   self.model, disturbance))
