"""Simulated PX4-like autopilots for N vehicles: arming, flight modes, offboard attitude and
position/velocity/acceleration setpoints, fail-safes, a PX4-like position controller (takeoff /
hold / land / RTL / offboard trajectories) and the inner attitude loop.

Pure logic, no sockets: the plant hands it commands and setpoints (already decoded from MAVLink)
and the measured state, and gets thrust and torques back. Everything is vectorised over the N
vehicles; per-message work is scalar Python only (the quaternion maths of a batch of new
setpoints is done once per control step).

Frames: the state and all control code are ENU world / FLU body with ZYX Euler angles; offboard
setpoints arrive as MAVLink has them (quaternion NED→FRD, body rates FRD) and are converted with
blf_companion.frames. Times are plant (simulation) time [s].

PX4 behaviour reproduced (DESIGN.md §3):

* Modes (PX4 custom_mode, main mode in bits 16-23, sub mode in bits 24-31): POSCTL (3; without
  sticks it holds position, like Hold), OFFBOARD (6), AUTO (4) with TAKEOFF (2), LOITER (3 = Hold),
  RTL (5) and LAND (6). Boot mode is Hold.
* OFFBOARD is accepted when the newest valid setpoint of a supported kind (SET_ATTITUDE_TARGET,
  SET_POSITION_TARGET_LOCAL_NED / GLOBAL_INT) is younger than ``offboard_loss_timeout_s``
  (COM_OF_LOSS_T), as PX4's offboardCheck.cpp ``data_is_recent``; otherwise DENIED. So MAVSDK's
  order "set a setpoint, then start at once" works.
* Offboard setpoint loss: no valid setpoint for ``offboard_loss_timeout_s`` in OFFBOARD → Hold
  at the current position; still in that fail-safe Hold after ``failsafe_land_after_s`` → LAND.
  Landed in LAND (or RTL's landing) for ``land_disarm_delay_s`` → disarmed.
* Disarming in the air is DENIED unless forced (param2 = 21196, as PX4). NAV_TAKEOFF needs an
  armed vehicle; it climbs to the requested altitude, or without one ``takeoff_altitude_m``
  (MIS_TAKEOFF_ALT) above the current position, then switches to Hold. A requested altitude
  below home is raised to home + MIS_TAKEOFF_ALT ("Using minimum takeoff altitude"; PX4 before
  v1.14 did that for anything below it); one between home and the current altitude keeps the
  current altitude ("Already higher than takeoff altitude", PX4's takeoff.cpp), so a takeoff
  never waits below its target forever.
* RTL as PX4's: climb to ``rtl_return_altitude_m`` above home (RTL_RETURN_ALT) if lower, fly
  to home at that altitude, then land there and disarm.
* SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT (PX4's mavlink_receiver): type_mask bits 1/2/4
  ignore x/y/z, 8/16/32 vx/vy/vz, 64/128/256 the acceleration, 1024 yaw, 2048 yaw rate; 512
  (force) is rejected. An ignored or NaN field is not used. Position P → velocity setpoint
  (+ the velocity as feed-forward) → velocity P → acceleration (+ the acceleration as
  feed-forward), PX4's PositionControl: an axis without a position follows its velocity, one
  without either its acceleration; an axis with none of the three, or inf in a field, is
  rejected. Yaw is held when both yaw and yaw rate are ignored.
* SET_ATTITUDE_TARGET (type_mask bits: 1/2/4 ignore body roll/pitch/yaw rate, 32 use thrust_body,
  64 ignore thrust, 128 ignore attitude): attitude q is NED→FRD; body rates are a feed-forward;
  thrust 0..1 is a fraction of the vehicle's max thrust (with bit 32: −thrust_body[z], the FRD z
  axis pointing down). A setpoint with NaN/inf in a used field, or a quaternion whose norm is off
  by more than ``quaternion_norm_tolerance``, is rejected and counted. With the attitude ignored
  the setpoint attitude is the measured one and the body rates drive it (rate control).
  Out-of-range thrust is clipped to 0..1.

The inner attitude loop is the paper's attitude BLF (Theorem 3, Eq. 30) behind a command filter
(blf_companion.control.attitude.InnerAttitudeLoop); the position controller only produces its
attitude targets (via the paper's Eq. 29) and a collective thrust, as PX4's does.
"""
from __future__ import annotations

import enum
import logging
import math
import operator
from collections import deque
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from blf_companion import frames
from blf_companion.control.formation import desired_roll_pitch
from blf_companion.frames import ARRAY_MATH
from blf_companion.protocol import (PX4_AUTO, PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_AUTO_RTL, PX4_AUTO_TAKEOFF,
                                    PX4_OFFBOARD, PX4_POSCTL, TYPEMASK_ATTITUDE_IGNORE, TYPEMASK_PITCH_RATE_IGNORE,
                                    TYPEMASK_ROLL_RATE_IGNORE, TYPEMASK_THROTTLE_IGNORE, TYPEMASK_THRUST_BODY_SET,
                                    TYPEMASK_YAW_RATE_IGNORE, px4_custom_mode)
from blf_companion.control.attitude import InnerAttitudeLoop

log = logging.getLogger("sim_plant.autopilot")

# SET_POSITION_TARGET_*.type_mask bits (MAVLink POSITION_TARGET_TYPEMASK).
POSITION_IGNORE = (1, 2, 4)
VELOCITY_IGNORE = (8, 16, 32)
ACCELERATION_IGNORE = (64, 128, 256)
FORCE_SET = 512
YAW_IGNORE = 1024
YAW_RATE_IGNORE = 2048

MAX_NOTICES = 100                            # notices kept when nobody takes them (offline runs)
MAX_MODE_CHANGES = 200                       # per vehicle, the newest kept (a companion may toggle modes)
RTL_CLIMB, RTL_RETURN, RTL_LAND = 0, 1, 2    # RTL phases
RTL_ARRIVED_M = 0.3                          # RTL: within this horizontal distance of home: land


class FlightMode(enum.IntEnum):
    """The PX4 flight modes the simulated autopilot supports."""

    POSCTL = 0
    OFFBOARD = 1
    AUTO_TAKEOFF = 2
    AUTO_LOITER = 3
    AUTO_LAND = 4
    AUTO_RTL = 5

    @property
    def px4_main_sub(self) -> tuple[int, int]:
        """(main mode, sub mode) of PX4's custom_mode."""
        return _PX4_MODES[self]

    @property
    def custom_mode(self) -> int:
        """HEARTBEAT.custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
        return px4_custom_mode(*_PX4_MODES[self])

    @property
    def label(self) -> str:
        return _LABELS[self]

    @classmethod
    def from_px4(cls, main_mode: int, sub_mode: int) -> FlightMode | None:
        """The mode of a DO_SET_MODE (param2 main, param3 sub); None when not supported."""
        for mode, (main, sub) in _PX4_MODES.items():
            # Only AUTO has sub modes we distinguish; PX4 ignores the sub mode of the others.
            if main == main_mode and (main != PX4_AUTO or sub == sub_mode):
                return mode
        return None


_PX4_MODES = {
    FlightMode.POSCTL: (PX4_POSCTL, 0),
    FlightMode.OFFBOARD: (PX4_OFFBOARD, 0),
    FlightMode.AUTO_TAKEOFF: (PX4_AUTO, PX4_AUTO_TAKEOFF),
    FlightMode.AUTO_LOITER: (PX4_AUTO, PX4_AUTO_LOITER),
    FlightMode.AUTO_LAND: (PX4_AUTO, PX4_AUTO_LAND),
    FlightMode.AUTO_RTL: (PX4_AUTO, PX4_AUTO_RTL),
}
_LABELS = {
    FlightMode.POSCTL: "POSCTL",
    FlightMode.OFFBOARD: "OFFBOARD",
    FlightMode.AUTO_TAKEOFF: "TAKEOFF",
    FlightMode.AUTO_LOITER: "HOLD",
    FlightMode.AUTO_LAND: "LAND",
    FlightMode.AUTO_RTL: "RTL",
}

# The modes as plain ints for the per-step masks (an IntEnum member costs an attribute lookup
# through EnumType and a conversion in every numpy comparison).
_OFFBOARD = int(FlightMode.OFFBOARD)
_AUTO_TAKEOFF = int(FlightMode.AUTO_TAKEOFF)
_AUTO_LOITER = int(FlightMode.AUTO_LOITER)
_AUTO_LAND = int(FlightMode.AUTO_LAND)
_AUTO_RTL = int(FlightMode.AUTO_RTL)
# Up to this many setpoints converted in one step, plain floats per vehicle beat numpy (timed:
# 3 + 4.3 µs a setpoint against 66-80 µs for any number; break-even near 15). The lockstep world
# converts one or two per step, sim-plant about N/5 per period at N vehicles.
FEW_SETPOINTS = 12
_RATE_IGNORE_BITS = (TYPEMASK_ROLL_RATE_IGNORE, TYPEMASK_PITCH_RATE_IGNORE, TYPEMASK_YAW_RATE_IGNORE)
"""SET_ATTITUDE_TARGET type_mask bits of the roll, pitch and yaw rates"""

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED


@dataclass(frozen=True)
class AutopilotParams:
    """Autopilot settings shared by all vehicles (PX4 parameter names in brackets)."""

    offboard_loss_timeout_s: float = 1.0
    """setpoint silence in OFFBOARD that triggers the fail-safe Hold [s] (COM_OF_LOSS_T)"""
    failsafe_land_after_s: float = 5.0
    """time in the fail-safe Hold before it lands [s]"""
    land_disarm_delay_s: float = 2.0
    """time landed in LAND before the automatic disarm [s] (COM_DISARM_LAND)"""
    takeoff_altitude_m: float = 2.5
    """NAV_TAKEOFF without an altitude: climb this far above the current position; the minimum
    above home for a requested altitude below home [m] (MIS_TAKEOFF_ALT)"""
    rtl_return_altitude_m: float = 10.0
    """RTL climbs to this height above home before returning [m] (RTL_RETURN_ALT; PX4's default
    is 60 m, far above the few metres these missions fly at)"""
    takeoff_tolerance_m: float = 0.15
    """takeoff is complete (→ Hold) within this distance of the target altitude [m]"""
    climb_speed_mps: float = 1.5
    """maximum climb rate of the position controller [m/s] (MPC_Z_VEL_MAX_UP)"""
    land_speed_mps: float = 0.7
    """descent rate in LAND, also the position controller's maximum sink rate [m/s] (MPC_LAND_SPEED)"""
    max_horizontal_speed_mps: float = 3.0
    """horizontal speed limit of the position controller [m/s] (MPC_XY_VEL_MAX)"""
    tilt_max_rad: float = math.radians(35.0)
    """tilt limit of the position controller [rad] (MPC_TILTMAX_AIR, in degrees there)"""
    position_gain_xy_1_s: float = 1.0
    """horizontal position error → velocity setpoint gain [1/s] (MPC_XY_P)"""
    position_gain_z_1_s: float = 1.0
    """vertical position error → velocity setpoint gain [1/s] (MPC_Z_P)"""
    velocity_gain_xy_1_s: float = 4.0
    """horizontal velocity error → acceleration setpoint gain [1/s] (MPC_XY_VEL_P_ACC)"""
    velocity_gain_z_1_s: float = 4.0
    """vertical velocity error → acceleration setpoint gain [1/s] (MPC_Z_VEL_P_ACC)"""
    quaternion_norm_tolerance: float = 1e-3
    """a setpoint quaternion with | ‖q‖ − 1 | above this is rejected [-]"""


def position_control(position, velocity, yaw, target_position, descend, mass_kg, max_thrust_n,
                     gravity_mps2: float, params: AutopilotParams, velocity_ff=None, acceleration_ff=None):
    """PX4-like cascade for N vehicles (PX4's PositionControl): position P → velocity setpoint →
    velocity P → acceleration.

    position, velocity, target_position (N,3) [m, m/s; ENU]; yaw (N,) [rad] target; descend (N,)
    bool: vertical velocity setpoint −land_speed instead of the altitude loop (LAND).
    velocity_ff, acceleration_ff (N,3) [m/s, m/s²; ENU] or None: feed-forwards (offboard
    trajectories). NaN in target_position: that axis has no position loop; its velocity setpoint
    is the velocity feed-forward alone, and where that is NaN too its acceleration is the
    acceleration feed-forward alone (0 where NaN).
    Returns thrust (N,) [N; body +z] and the attitude target (N,3) [rad; ZYX, ENU/FLU]: the
    acceleration a is turned into a thrust vector F = m (a + g ẑ) and the tilt that points body z
    along F is the paper's Eq. 29 with u_v = F_xy / ‖F‖.
    """
    gain_p = np.array([params.position_gain_xy_1_s, params.position_gain_xy_1_s, params.position_gain_z_1_s])
    gain_v = np.array([params.velocity_gain_xy_1_s, params.velocity_gain_xy_1_s, params.velocity_gain_z_1_s])
    vel_sp = gain_p * (target_position - position)
    if velocity_ff is not None:                       # PX4's addIfNotNan
        vel_sp = np.where(np.isnan(vel_sp), velocity_ff, vel_sp + np.nan_to_num(velocity_ff))
        speed_xy = np.hypot(np.nan_to_num(vel_sp[:, 0]), np.nan_to_num(vel_sp[:, 1]))
    else:
        speed_xy = np.hypot(vel_sp[:, 0], vel_sp[:, 1])
    vel_sp[:, :2] *= np.minimum(1.0, params.max_horizontal_speed_mps / np.maximum(speed_xy, 1e-9))[:, None]
    vel_sp[:, 2] = np.where(descend, -params.land_speed_mps,
                            np.clip(vel_sp[:, 2], -params.land_speed_mps, params.climb_speed_mps))
    acc = gain_v * (vel_sp - velocity)
    if acceleration_ff is not None:
        acc = np.where(np.isnan(acc), np.nan_to_num(acceleration_ff), acc + np.nan_to_num(acceleration_ff))
    acc[:, 2] = np.clip(acc[:, 2], -0.5 * gravity_mps2, gravity_mps2)
    # Tilt limit: horizontal acceleration at most (g + a_z) tan(tilt_max).
    acc_xy = np.hypot(acc[:, 0], acc[:, 1])
    acc_xy_max = (gravity_mps2 + acc[:, 2]) * math.tan(params.tilt_max_rad)
    acc[:, :2] *= np.minimum(1.0, acc_xy_max / np.maximum(acc_xy, 1e-9))[:, None]
    force = mass_kg[:, None] * (acc + np.array([0.0, 0.0, gravity_mps2]))
    force_norm = np.linalg.norm(force, axis=1)
    u3, u5 = force[:, 0] / force_norm, force[:, 1] / force_norm
    roll, pitch, _ = desired_roll_pitch(u3, u5, yaw, 1.0, ARRAY_MATH)             # Eq. 29
    thrust = np.clip(force_norm, 0.0, max_thrust_n)
    return thrust, np.stack([roll, pitch, yaw], axis=1)


class FleetAutopilot:
    """N simulated PX4 autopilots. Commands return (MAV_RESULT, reason); :meth:`step` flies.

    ``attitude_loop``: the inner loop (Eq. 30) for the same N vehicles, e.g. from
    sim_plant.build.inner_attitude_loop, so the SITL flies the offline simulator's numbers.

    Public per-vehicle state (read it, don't write it): ``armed`` (N,) bool, ``mode`` (N,) int
    (FlightMode values), ``thrust_n`` (N,) and ``torque_nm`` (N,3) last outputs [N, N·m; FLU],
    ``rejected_setpoints`` (N,) count, ``failsafe`` (N,) bool (in a setpoint-loss fail-safe).
    ``notices``: (vehicle index, MAV_SEVERITY, text) the autopilot has to tell its operator (PX4
    sends them as STATUSTEXT); the transport takes them (:meth:`take_notices`).
    ``params`` may be replaced at any time (the parameter protocol does): it takes effect at once.
    """

    def __init__(self, mass_kg, max_thrust_n, gravity_mps2: float, home_position_m, initial_euler_rad,
                 on_ground, attitude_loop: InnerAttitudeLoop, params: AutopilotParams = AutopilotParams(),
                 vehicle_ids=None):
        self.mass = np.asarray(mass_kg, dtype=float)
        self.max_thrust = np.asarray(max_thrust_n, dtype=float)
        self.gravity = float(gravity_mps2)
        self.params = params
        n = self.mass.shape[0]
        self.n = n
        self.home = np.array(home_position_m, dtype=float)       # start point [m; ENU]
        self.ids = list(range(n)) if vehicle_ids is None else list(vehicle_ids)   # names in logs
        self.loop = attitude_loop
        self.armed = np.zeros(n, dtype=bool)
        self.mode = np.full(n, int(FlightMode.AUTO_LOITER))
        self.failsafe = np.zeros(n, dtype=bool)
        self.failsafe_since = np.full(n, np.nan)                 # [s] fail-safe Hold entered
        self.landed_since = np.full(n, np.nan)                   # [s] touched down in LAND
        self.target_position = self.home.copy()                  # position-controller target [m; ENU]
        self.target_yaw = np.array(initial_euler_rad, dtype=float)[:, 2].copy()   # [rad; ENU]
        self.thrust_n = np.zeros(n)
        self.torque_nm = np.zeros((n, 3))
        self.rejected_setpoints = np.zeros(n, dtype=np.int64)
        self.notices: deque[tuple[int, int, str]] = deque(maxlen=MAX_NOTICES)
        self.mode_changes: list[deque[tuple[float, str, str, str]]] = [
            deque(maxlen=MAX_MODE_CHANGES) for _ in range(n)]
        """per vehicle, its newest mode changes: (t [s; plant time], from, to, why), the labels and
        the reasons of the log's "mode A -> B (why, t)" lines (why: commanded, setpoint loss,
        fail-safe, takeoff complete)"""
        self.mode_change_count = np.zeros(n, dtype=np.int64)    # every change, kept or not
        self.rtl_phase = np.zeros(n, dtype=int)                  # RTL_CLIMB / RTL_RETURN / RTL_LAND
        # Offboard setpoints: raw as received (MAVLink frames), converted once per step.
        self.last_setpoint_s = np.full(n, -np.inf)               # [s] newest valid setpoint
        self.trajectory = np.zeros(n, dtype=bool)                # newest setpoint: position target
        self.trajectory_position = np.full((n, 3), np.nan)       # [m; ENU], NaN: axis not used
        self.trajectory_velocity = np.full((n, 3), np.nan)       # [m/s; ENU]
        self.trajectory_acceleration = np.full((n, 3), np.nan)   # [m/s²; ENU]
        self.trajectory_yaw_rate = np.zeros(n)                   # [rad/s; ENU], integrated into target_yaw
        self._sp_quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))    # (w,x,y,z) NED→FRD
        self._sp_rate_frd = np.zeros((n, 3))                     # body rates [rad/s; FRD]
        self._sp_attitude_ignored = np.zeros(n, dtype=bool)
        self._sp_pending = np.zeros(n, dtype=bool)
        self.offboard_euler = np.array(initial_euler_rad, dtype=float)   # [rad; ENU/FLU ZYX]
        self.offboard_rate_ff = np.zeros((n, 3))                 # Euler-rate feed-forward [rad/s]
        self.offboard_thrust_n = np.zeros(n)                     # [N]
        self.offboard_time = np.zeros(n)                         # [s] setpoint receipt time
        # Latest measured state (ENU/FLU), set by step().
        self.position = self.home.copy()
        self.velocity = np.zeros((n, 3))
        self.euler = np.array(initial_euler_rad, dtype=float)
        self.on_ground = np.array(on_ground, dtype=bool)

    # ---- queries ------------------------------------------------------------------------
    def flight_mode(self, i: int) -> FlightMode:
        return FlightMode(int(self.mode[i]))

    def setpoint_recent(self, i: int, t: float) -> bool:
        """Vehicle i's newest valid setpoint is younger than COM_OF_LOSS_T (PX4's data_is_recent)."""
        return t - self.last_setpoint_s[i] < self.params.offboard_loss_timeout_s

    def notify(self, i: int, severity: int, text: str) -> None:
        """Queue a STATUSTEXT for vehicle i's operator (and log it)."""
        self.notices.append((i, severity, text))
        log.info("vehicle %d: %s", self.ids[i], text)

    def take_notices(self) -> list[tuple[int, int, str]]:
        """The notices queued since the last call (oldest first)."""
        notices = list(self.notices)
        self.notices.clear()
        return notices

    def landed_state(self, i: int) -> int:
        """Vehicle i's MAV_LANDED_STATE for EXTENDED_SYS_STATE (plain ints: the plant asks per
        message and the lockstep world per sample)."""
        if self.on_ground[i]:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        mode = self.mode[i]
        if mode == _AUTO_TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if mode == _AUTO_LAND or (mode == _AUTO_RTL and self.rtl_phase[i] == RTL_LAND):
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    # ---- commands (each returns (MAV_RESULT, reason)) -------------------------------------
    def arm(self, i: int, t: float, arm: bool, force: bool = False) -> tuple[int, str]:
        """MAV_CMD_COMPONENT_ARM_DISARM for vehicle i."""
        if arm == bool(self.armed[i]):
            return ACCEPTED, ""
        if not arm and not self.on_ground[i] and not force:
            return DENIED, "disarm denied: not landed (force with param2=21196)"
        self.armed[i] = arm
        self.landed_since[i] = np.nan
        if arm:
            self.loop.reset(i, self.euler[i])
            self._hold_here(i)
        log.info("vehicle %d: %s%s (mode %s, t=%.3f s)", self.ids[i], "armed" if arm else "disarmed",
                 " (forced)" if force else "", self.flight_mode(i).label, t)
        return ACCEPTED, ""

    def set_mode(self, i: int, t: float, mode: FlightMode | None) -> tuple[int, str]:
        """MAV_CMD_DO_SET_MODE for vehicle i (mode None: a PX4 mode this simulator lacks)."""
        if mode is None:
            return DENIED, "mode not supported by sim_plant"
        if mode == FlightMode.OFFBOARD and not self.setpoint_recent(i, t):
            return DENIED, (f"Switching to OFFBOARD denied: no setpoint within COM_OF_LOSS_T "
                            f"({self.params.offboard_loss_timeout_s:g} s)")
        if mode == FlightMode.AUTO_TAKEOFF:
            return self.takeoff(i, t, None)
        if mode == FlightMode.AUTO_RTL and not self.armed[i]:
            return DENIED, "RTL denied: disarmed"
        self._enter(i, t, mode, "commanded")
        if mode == FlightMode.AUTO_RTL:
            self.rtl_phase[i] = RTL_CLIMB
        return ACCEPTED, ""

    def takeoff(self, i: int, t: float, altitude_m: float | None) -> tuple[int, str]:
        """MAV_CMD_NAV_TAKEOFF: climb to ``altitude_m`` [m; ENU z] (None: the current height +
        MIS_TAKEOFF_ALT; below home: home + MIS_TAKEOFF_ALT; below the current height: stay)."""
        if not self.armed[i]:
            return DENIED, "takeoff denied: disarmed"
        current_z, home_z, minimum = self.position[i, 2], self.home[i, 2], self.params.takeoff_altitude_m
        if altitude_m is None or not math.isfinite(altitude_m):
            altitude_m = current_z + minimum
            self.notify(i, mavlink.MAV_SEVERITY_INFO, f"Using default takeoff altitude: {minimum:.1f} m")
        elif altitude_m < home_z:
            altitude_m = home_z + minimum
            self.notify(i, mavlink.MAV_SEVERITY_CRITICAL, f"Using minimum takeoff altitude: {minimum:.1f} m")
        elif altitude_m < current_z:
            altitude_m = current_z
            self.notify(i, mavlink.MAV_SEVERITY_CRITICAL, "Already higher than takeoff altitude")
        self._enter(i, t, FlightMode.AUTO_TAKEOFF, "commanded")
        self.target_position[i, 2] = altitude_m
        return ACCEPTED, ""

    def return_to_launch(self, i: int, t: float) -> tuple[int, str]:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH: RTL (see the module docstring)."""
        return self.set_mode(i, t, FlightMode.AUTO_RTL)

    def land(self, i: int, t: float) -> tuple[int, str]:
        """MAV_CMD_NAV_LAND: descend where it is, then disarm once landed."""
        self._enter(i, t, FlightMode.AUTO_LAND, "commanded")
        return ACCEPTED, ""

    def _hold_here(self, i: int) -> None:
        self.target_position[i] = self.position[i]
        self.target_yaw[i] = self.euler[i, 2]

    def _enter(self, i: int, t: float, mode: FlightMode, why: str, hold_here: bool = True) -> None:
        """Switch vehicle i to ``mode``; the position controller's target becomes the current
        position unless ``hold_here`` is False (Hold after takeoff keeps the takeoff target)."""
        previous = self.flight_mode(i)
        self.failsafe[i] = False
        self.failsafe_since[i] = np.nan
        if mode != previous:
            if hold_here and mode != FlightMode.OFFBOARD:
                self._hold_here(i)
            self.mode[i] = int(mode)
            self.mode_changes[i].append((t, previous.label, mode.label, why))
            self.mode_change_count[i] += 1
            log.info("vehicle %d: mode %s -> %s (%s, t=%.3f s)", self.ids[i], previous.label, mode.label, why, t)

    # ---- offboard setpoints -------------------------------------------------------------
    def attitude_target(self, i: int, t: float, type_mask: int, q, body_rate_frd, thrust: float,
                        thrust_body_frd) -> str | None:
        """Take a SET_ATTITUDE_TARGET for vehicle i (fields as in MAVLink); returns the reason
        it was rejected (a fixed phrase), or None. Scalar checks only; the maths happens in :meth:`step`."""
        use_attitude = not type_mask & TYPEMASK_ATTITUDE_IGNORE
        use_thrust_body = bool(type_mask & TYPEMASK_THRUST_BODY_SET)
        use_thrust = not type_mask & TYPEMASK_THROTTLE_IGNORE and not use_thrust_body
        rates = [0.0 if type_mask & bit else float(w) for bit, w in zip(_RATE_IGNORE_BITS, body_rate_frd)]
        used = list(rates)
        if use_attitude:
            used += q
        if use_thrust:
            used.append(thrust)
        if use_thrust_body:
            used += thrust_body_frd
        if not all(map(math.isfinite, used)):
            return self.reject_setpoint(i, "NaN or inf in a used field")
        if use_attitude:
            norm = math.sqrt(sum(map(operator.mul, q, q)))      # Σ c·c, in order
            if abs(norm - 1.0) > self.params.quaternion_norm_tolerance:
                return self.reject_setpoint(i, "non-unit quaternion")
            self._sp_quat[i] = q
        self._sp_attitude_ignored[i] = not use_attitude
        self._sp_rate_frd[i] = rates
        if use_thrust:
            self.offboard_thrust_n[i] = min(max(thrust, 0.0), 1.0) * self.max_thrust[i]
        elif use_thrust_body:
            self.offboard_thrust_n[i] = min(max(-thrust_body_frd[2], 0.0), 1.0) * self.max_thrust[i]
        self._sp_pending[i] = True
        self.offboard_time[i] = t
        self.last_setpoint_s[i] = t
        self.trajectory[i] = False
        return None

    def position_target(self, i: int, t: float, type_mask: int, position_enu, velocity_enu,
                        acceleration_enu, yaw_enu: float, yaw_rate_enu: float) -> str | None:
        """Take a SET_POSITION_TARGET_* for vehicle i, already in the local frame: position [m],
        velocity [m/s], acceleration [m/s²] (3-sequences, ENU), yaw [rad] and yaw rate [rad/s]
        (ENU, about +z up); ``type_mask`` as MAVLink's (see the module docstring). Returns the
        reason it was rejected, or None."""
        if type_mask & FORCE_SET:
            return self.reject_setpoint(i, "force setpoints are not supported")

        def used(values, ignore_bits):
            return [math.nan if type_mask & bit else float(v) for v, bit in zip(values, ignore_bits)]

        position = used(position_enu, POSITION_IGNORE)
        velocity = used(velocity_enu, VELOCITY_IGNORE)
        acceleration = used(acceleration_enu, ACCELERATION_IGNORE)
        yaw = math.nan if type_mask & YAW_IGNORE else float(yaw_enu)
        yaw_rate = math.nan if type_mask & YAW_RATE_IGNORE else float(yaw_rate_enu)
        values = position + velocity + acceleration + [yaw, yaw_rate]
        if any(math.isinf(v) for v in values):
            return self.reject_setpoint(i, "inf in a used field")
        if any(all(math.isnan(v) for v in axis) for axis in zip(position, velocity, acceleration)):
            return self.reject_setpoint(i, "an axis without position, velocity or acceleration")
        if not self.trajectory[i] and math.isnan(yaw) and math.isnan(yaw_rate):
            self.target_yaw[i] = self.euler[i, 2]          # hold the heading it has
        if math.isfinite(yaw):
            self.target_yaw[i] = yaw
        self.trajectory_position[i] = position
        self.trajectory_velocity[i] = velocity
        self.trajectory_acceleration[i] = acceleration
        self.trajectory_yaw_rate[i] = 0.0 if math.isnan(yaw_rate) else yaw_rate
        self.trajectory[i] = True
        self.last_setpoint_s[i] = t
        return None

    def reject_setpoint(self, i: int, reason: str) -> str:
        """Count a setpoint for vehicle i that was not acted on; returns ``reason``."""
        self.rejected_setpoints[i] += 1
        return reason

    def _convert_pending_setpoints(self) -> None:
        """Turn the setpoints received since the last step into ENU/FLU Euler targets (a few:
        plain floats per vehicle; more: numpy for them all at once, whose per-call cost is the
        larger below FEW_SETPOINTS)."""
        idx = np.flatnonzero(self._sp_pending)
        self._sp_pending[idx] = False
        if len(idx) <= FEW_SETPOINTS:
            for i in idx.tolist():
                euler = (self.euler[i].tolist() if self._sp_attitude_ignored[i]
                         else frames.quat_ned_frd_to_euler_enu_flu_tuple(self._sp_quat[i].tolist()))
                rate_flu = frames.flu_to_frd_tuple(self._sp_rate_frd[i].tolist())   # FRD -> FLU (an involution)
                self.offboard_euler[i] = euler
                self.offboard_rate_ff[i] = frames.body_rates_to_euler_rates_tuple(euler, rate_flu)
            return
        euler = frames.quat_ned_frd_to_euler_enu_flu(self._sp_quat[idx])
        ignored = self._sp_attitude_ignored[idx]
        euler[ignored] = self.euler[idx[ignored]]
        rate_flu = frames.frd_to_flu(self._sp_rate_frd[idx])
        self.offboard_euler[idx] = euler
        self.offboard_rate_ff[idx] = frames.body_rates_to_euler_rates(euler, rate_flu)

    # ---- the control step -----------------------------------------------------------------
    def step(self, dt: float, t: float, position, velocity, euler, euler_rate, on_ground):
        """One attitude-loop period: fail-safes, setpoint selection, Eq. 30.

        Measured state (N,3) [m, m/s, rad, rad/s; ENU/FLU, Euler rates]; on_ground (N,) bool.
        Returns (thrust (N,) [N], torque (N,3) [N·m; FLU body]) to apply for dt [s].
        """
        self.position, self.velocity, self.euler = position, velocity, euler
        self.on_ground = on_ground
        count = np.count_nonzero             # a C call; ndarray.any() goes through Python
        if count(self._sp_pending):
            self._convert_pending_setpoints()
        self._run_failsafes(t)

        mode, n = self.mode, self.n
        offboard = self.armed & (mode == _OFFBOARD)
        n_offboard = count(offboard)
        trajectory = offboard & self.trajectory
        n_trajectory = count(trajectory)
        if n_offboard == n and not n_trajectory:
            # Every vehicle in OFFBOARD (a fleet in flight): all setpoints to the inner loop,
            # nothing guided, idle or resting (what the general case below does then).
            thrust = self.offboard_thrust_n.copy()
            self.loop.set_target(slice(None), self.offboard_euler, self.offboard_rate_ff,
                                 self.offboard_time)
            torque = self.loop.step(dt, t, euler, euler_rate)
            self.thrust_n, self.torque_nm = thrust, torque
            return thrust, torque
        guided = self.armed & ~offboard
        # On the ground and not taking off: motors idle, like PX4 after landing or before takeoff.
        idle = guided & on_ground & (mode != _AUTO_TAKEOFF) & ~((mode == _AUTO_RTL) & (self.rtl_phase != RTL_LAND))
        guided &= ~idle
        thrust = np.zeros(n)
        if n_trajectory:
            attitude_offboard = offboard & ~trajectory
            n_offboard = count(attitude_offboard)
        else:
            attitude_offboard = offboard
        if n_offboard:
            thrust[attitude_offboard] = self.offboard_thrust_n[attitude_offboard]
            self.loop.set_target(attitude_offboard, self.offboard_euler[attitude_offboard],
                                 self.offboard_rate_ff[attitude_offboard], self.offboard_time[attitude_offboard])
        if count(guided):
            descend = mode[guided] == _AUTO_LAND
            if count(mode[guided] == _AUTO_RTL):
                descend |= (mode[guided] == _AUTO_RTL) & (self.rtl_phase[guided] == RTL_LAND)
            pc_thrust, pc_euler = position_control(
                position[guided], velocity[guided], self.target_yaw[guided],
                self.target_position[guided], descend,
                self.mass[guided], self.max_thrust[guided], self.gravity, self.params)
            thrust[guided] = pc_thrust
            self.loop.set_target(guided, pc_euler, 0.0, t)
        if n_trajectory:
            yaw_rate = self.trajectory_yaw_rate[trajectory]
            self.target_yaw[trajectory] += yaw_rate * dt
            pc_thrust, pc_euler = position_control(
                position[trajectory], velocity[trajectory], self.target_yaw[trajectory],
                self.trajectory_position[trajectory], np.zeros(n_trajectory, dtype=bool),
                self.mass[trajectory], self.max_thrust[trajectory], self.gravity, self.params,
                velocity_ff=self.trajectory_velocity[trajectory],
                acceleration_ff=self.trajectory_acceleration[trajectory])
            thrust[trajectory] = pc_thrust
            rate_ff = np.zeros((n_trajectory, 3))
            rate_ff[:, 2] = yaw_rate
            self.loop.set_target(trajectory, pc_euler, rate_ff, t)
            guided = guided | trajectory
        resting = ~(offboard | guided)
        any_resting = count(resting)
        if any_resting:
            self.loop.reset(resting, euler[resting])
        torque = self.loop.step(dt, t, euler, euler_rate)
        if any_resting:
            torque[resting] = 0.0
        self.thrust_n, self.torque_nm = thrust, torque
        return thrust, torque

    def _run_failsafes(self, t: float) -> None:
        p = self.params
        count = np.count_nonzero
        mode = self.mode
        lost = (mode == _OFFBOARD) & (t - self.last_setpoint_s > p.offboard_loss_timeout_s)
        if count(lost):
            for i in np.flatnonzero(lost):
                log.warning("vehicle %d: offboard setpoints lost for %.2f s -> HOLD (fail-safe, t=%.3f s)",
                            self.ids[i], t - self.last_setpoint_s[i], t)
                self._enter(i, t, FlightMode.AUTO_LOITER, "setpoint loss")
                self.failsafe[i] = True
                self.failsafe_since[i] = t
        if count(self.failsafe):
            give_up = self.failsafe & (mode == _AUTO_LOITER) & (t - self.failsafe_since >= p.failsafe_land_after_s)
            for i in np.flatnonzero(give_up):
                log.warning("vehicle %d: still no setpoints after %.1f s of fail-safe HOLD -> LAND",
                            self.ids[i], p.failsafe_land_after_s)
                self._enter(i, t, FlightMode.AUTO_LAND, "fail-safe")
                self.failsafe[i] = True
        returning = mode == _AUTO_RTL
        if count(returning):
            self._run_rtl(returning)
        taking_off = mode == _AUTO_TAKEOFF
        if count(taking_off):
            reached = taking_off & (
                np.abs(self.position[:, 2] - self.target_position[:, 2]) < p.takeoff_tolerance_m)
            for i in np.flatnonzero(reached):
                self._enter(i, t, FlightMode.AUTO_LOITER, "takeoff complete", hold_here=False)
        landing = self.armed & ((mode == _AUTO_LAND) | (returning & (self.rtl_phase == RTL_LAND))) & self.on_ground
        if not count(landing):
            self.landed_since.fill(np.nan)       # what the masked updates below do then
            return
        self.landed_since[~landing] = np.nan
        self.landed_since[landing & np.isnan(self.landed_since)] = t
        for i in np.flatnonzero(landing & (t - self.landed_since >= p.land_disarm_delay_s)):
            log.info("vehicle %d: landed -> disarming (t=%.3f s)", self.ids[i], t)
            self.armed[i] = False
            self.landed_since[i] = np.nan

    def _run_rtl(self, returning) -> None:
        """RTL's phases for the vehicles ``returning``: climb to home + RTL_RETURN_ALT (if lower),
        fly to home at that height, land there (PX4's RTL without its descend-and-loiter step)."""
        p = self.params
        for i in np.flatnonzero(returning):
            home, phase = self.home[i], self.rtl_phase[i]
            return_z = max(home[2] + p.rtl_return_altitude_m, self.target_position[i, 2]
                           if phase == RTL_CLIMB else -math.inf)
            if phase == RTL_CLIMB:
                self.target_position[i, 2] = return_z
                if self.position[i, 2] > return_z - p.takeoff_tolerance_m:
                    self.rtl_phase[i] = RTL_RETURN
                    self.target_position[i, :2] = home[:2]
            elif phase == RTL_RETURN:
                if math.hypot(*(self.position[i, :2] - home[:2])) < RTL_ARRIVED_M:
                    self.rtl_phase[i] = RTL_LAND
                    log.info("vehicle %d: RTL: home reached, landing", self.ids[i])

    def reset_attitude(self, mask) -> None:
        """Restart the inner loop of vehicles ``mask`` at their measured attitude (e.g. on release)."""
        self.loop.reset(mask, self.euler[mask])
