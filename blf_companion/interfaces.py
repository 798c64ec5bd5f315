"""The interfaces the per-vehicle flight logic (:mod:`blf_companion.flight`) flies through, and
the values that cross them.

Two backends implement them (Crazyswarm2's shape: one flight code over every backend):

- real: :class:`blf_companion.link.Link` (MAVLink 2 to an autopilot) and
  :class:`blf_companion.bus.NeighbourBus` (Zenoh), driven by the ``blf-companion`` process;
- lockstep: :mod:`sim_plant.lockstep` (sim_plant's autopilot and dynamics in-process, an
  in-memory neighbour bus with delay and drop, a simulated clock), driven by ``blf-fleet simulate``.

The test fakes implement them too. Frames: ENU world / FLU body, ZYX Euler angles; times in
seconds on the clock each member names.
"""
from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink

from .neighbours import LossReason, MissionStart, NeighbourState, StatusFlags
from .plans import Plan
from .protocol import px4_mode_name

M = mavlink




@dataclass(slots=True)
class Telemetry:
    """One fresh sample of the vehicle's state, in the control frames. Treat it as immutable
    (nothing assigns to one); it is not a frozen dataclass only because that costs four times as
    much to build (its __init__ sets every field through object.__setattr__), and two are built
    per control step (the link's sample and the delay-compensated one)."""

    time_s: float
    """autopilot clock: time_boot_ms of the attitude and position messages / 1000 [s]"""
    position_m: tuple
    """position (x, y, z) [m; ENU world, LOCAL_POSITION_NED's origin]"""
    velocity_mps: tuple
    """velocity [m/s; ENU world]"""
    euler_rad: tuple
    """(roll, pitch, yaw) [rad; ZYX, ENU world / FLU body]"""
    received_s: float
    """time.perf_counter() when the datagram completing this sample was read [s]"""


@dataclass
class AutopilotStatus:
    """What the autopilot last said about itself."""

    armed: bool = False
    """HEARTBEAT base_mode has MAV_MODE_FLAG_SAFETY_ARMED"""
    main_mode: int = 0
    """PX4 main mode (custom_mode bits 16-23)"""
    sub_mode: int = 0
    """PX4 sub mode (bits 24-31)"""
    system_status: int = 0
    """MAV_STATE"""
    heartbeats: int = 0
    """HEARTBEATs received (cumulative)"""
    landed_state: int = M.MAV_LANDED_STATE_UNDEFINED
    """EXTENDED_SYS_STATE.landed_state"""
    altitude_amsl_m: float = math.nan
    """GLOBAL_POSITION_INT.alt [m above mean sea level]"""

    @property
    def mode_name(self) -> str:
        return px4_mode_name(self.main_mode, self.sub_mode)

    def in_mode(self, main: int, sub: int | None = None) -> bool:
        """In PX4 main mode ``main`` (and sub mode ``sub`` when given)."""
        return self.main_mode == main and (sub is None or self.sub_mode == sub)


class CommandResult(enum.Enum):
    """How a command ended."""

    ACCEPTED = "accepted"
    REJECTED = "rejected"      # any MAV_RESULT other than ACCEPTED / IN_PROGRESS
    TIMEOUT = "timeout"        # no COMMAND_ACK after COMMAND_TRIES sends


@dataclass
class Command:
    """One COMMAND_LONG and its progress. Read ``done``, ``result``, ``mav_result``."""

    command: int
    """MAV_CMD id"""
    params: tuple
    """param1..param7"""
    label: str
    """for the log, e.g. 'arm'"""
    result: CommandResult | None = None
    """None while pending"""
    mav_result: int | None = None
    """MAV_RESULT of the final COMMAND_ACK, None if none came"""
    sends: int = 0
    """COMMAND_LONGs sent so far (confirmation = sends - 1)"""
    deadline_s: float = math.inf
    """[s; link clock] when the current send times out"""
    sent_at_s: float = math.nan
    """[s; link clock] of the first send"""
    done_at_s: float = math.nan
    """[s; link clock] when the result was known"""

    @property
    def done(self) -> bool:
        return self.result is not None

    @property
    def accepted(self) -> bool:
        return self.result is CommandResult.ACCEPTED


@dataclass
class LinkCounters:
    """Frames received and dropped, by reason (cumulative)."""

    accepted: int = 0
    """frames from the autopilot, decoded and (with signing) verified"""
    bad_data: int = 0
    """bytes that are not a valid frame (CRC, length, junk)"""
    mavlink1: int = 0
    """MAVLink 1 frames (dropped: MAVLink 2 only)"""
    unsigned: int = 0
    """unsigned frames while signing is on"""
    bad_signature: int = 0
    """wrong key or corrupted"""
    replayed: int = 0
    """signature timestamp not newer than the stream's last"""
    other_source: int = 0
    """valid frames from a system/component other than the autopilot"""
    other_address: int = 0
    """datagrams from an address other than the autopilot's (dropped unread; udpin links)"""
    setpoints_sent: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class AutopilotLink(Protocol):
    """What the flight logic needs of its autopilot (see :class:`blf_companion.link.Link`)."""

    target_system: int
    """the autopilot's MAVLink system id"""
    status: AutopilotStatus
    """what the autopilot last said about itself"""
    counters: LinkCounters
    connected: bool
    """the autopilot is heard from (False after ``silence_timeout_s`` of silence)"""
    connects: int
    """times the link was (re-)established"""
    latest: Telemetry | None
    """the newest complete sample"""
    release_ms: int | None
    """sim_plant's release instant (mission time zero) in time_boot_ms, once announced"""
    round_trip_s: float | None
    """the measured round trip, sample out to setpoint in [s] (delay compensation); None: not yet"""

    def poll(self, timeout_s: float = 0.0) -> Telemetry | None:
        """Wait up to ``timeout_s`` for data, handle it, run timers; the newest fresh sample."""

    def command(self, command_id: int, *params: float, label: str | None = None) -> Command:
        """Queue a COMMAND_LONG; returns the Command to watch."""

    def set_mode(self, main: int, sub: int = 0, label: str | None = None) -> Command:
        """MAV_CMD_DO_SET_MODE with a PX4 custom mode."""

    def request_message(self, msg_id: int, label: str | None = None) -> Command:
        """MAV_CMD_REQUEST_MESSAGE."""

    def send_attitude_target(self, euler_rad, body_rate_flu_rad_s, thrust_norm: float,
                             sample_time_s: float | None = None) -> None:
        """SET_ATTITUDE_TARGET: attitude [rad; ZYX, ENU/FLU], body-rate feed-forward
        [rad/s; FLU], normalised thrust [0..1], stamped with the answered sample's time [s]."""

    def close(self) -> None: ...


class NeighbourLink(Protocol):
    """What the flight logic needs of its neighbour exchange (see
    :class:`blf_companion.bus.NeighbourBus`). Sample times are mission time [s]."""

    def publish(self, sample_time: float, position: Sequence[float], velocity: Sequence[float],
                error: Sequence[float], error_rate: Sequence[float],
                flags: StatusFlags = StatusFlags.TRACKING) -> NeighbourState:
        """Publish this vehicle's state [m, m/s; ENU]; returns the record sent."""

    def publish_plan(self, record: bytes) -> None:
        """Publish this vehicle's predicted trajectory (an encoded plans.Plan; dmpc variant)."""

    def latest_plans(self) -> dict[int, Plan | None]:
        """Every neighbour's latest accepted plan (None if none yet), through plans.PlanFilter."""

    def plan_counts(self) -> dict[str, int]:
        """Received plans per plans.PlanDrop and accepted."""

    def publish_start(self, autopilot_t0_s: float, wall_t0_s: float) -> MissionStart:
        """Announce the mission start to the fleet."""

    def wait_for_start(self, timeout_s: float) -> MissionStart | None:
        """The fleet's mission start once known (waits at most ``timeout_s``)."""

    def latest(self, vehicle_id: int) -> NeighbourState | None: ...

    def latest_states(self) -> dict[int, NeighbourState | None]:
        """Every neighbour's latest accepted state (None if none yet)."""

    def alive(self, vehicle_id: int) -> bool:
        """Is the neighbour's liveliness token present?"""

    def ages(self) -> dict[int, float]:
        """Seconds since each neighbour's latest accepted sample was received (inf if never)."""

    def lost(self) -> dict[int, LossReason]:
        """Lost neighbours and why."""

    def neighbours_ready(self) -> bool:
        """Every neighbour alive and heard from."""

    def counts(self) -> dict[str, int]:
        """Received records per drop reason and accepted."""

    def close(self) -> None: ...
