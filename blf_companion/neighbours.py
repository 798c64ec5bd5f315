"""Neighbour records and the pure rules for trusting them: no transport, no threads, no I/O.

- ``NeighbourState`` / ``MissionStart``: the wire records (``encode()`` / ``decode()``).
- ``NeighbourFilter``: keeps the latest good sample per neighbour and drops (and counts per
  ``DropReason``) anything malformed, foreign, replayed, stale or physically implausible
  (``Plausibility``); a neighbour whose samples keep failing the physics is marked faulty.
- ``lost_neighbours()``: the pure loss decision (token gone, timeout, faulty).

Authentication (the MAC and replay-proof stamp around each record) is the transport's:
:mod:`blf_companion.record_seal`, applied by the Zenoh bus before the filter sees a payload.

Every neighbour transport uses them: the Zenoh bus (:mod:`blf_companion.bus`) on a vehicle, the
in-memory bus of the lockstep simulator (:mod:`sim_plant.lockstep`) offline.

Clock requirement: ``sample_time`` must be on a fleet-common clock (mission time, or the shared
autopilot clock of one ``sim_plant``). The receiver compares neighbours' sample times with its own
(the ``sample_time`` of its last publish); pass ``stale_after_s=None`` where clocks are not
common, which leaves only the per-neighbour ordering checks.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import NamedTuple

STATE_VERSION = 1
START_VERSION = 1
MAX_VEHICLE_ID = 0xFFFF
DEFAULT_STALE_AFTER_S = 0.5

class StatusFlags(enum.IntFlag):
    """Vehicle status bits carried in every NeighbourState."""

    TRACKING = 1  # flying the formation law
    HOLD = 2  # holding position (fail-safe or waiting)
    BREACH = 4  # a barrier (|e| < Omega or |e_i - e_j| < Omega_ij) was breached or clamped
    LANDING = 8  # landing


_KNOWN_FLAGS = int(StatusFlags.TRACKING | StatusFlags.HOLD | StatusFlags.BREACH | StatusFlags.LANDING)
_FLAG_VALUES = tuple(StatusFlags(bits) for bits in range(_KNOWN_FLAGS + 1))   # decode's: no enum call per record


class DropReason(enum.StrEnum):
    """Why a received NeighbourState was dropped (the keys of ``NeighbourFilter.counts``)."""

    WRONG_SIZE = "wrong_size"  # payload length is not the layout's
    WRONG_VERSION = "wrong_version"  # layout version is not STATE_VERSION
    UNKNOWN_FLAGS = "unknown_flags"  # status bits this version does not define
    NON_FINITE = "non_finite"  # NaN or inf in a float field
    UNKNOWN_SENDER = "unknown_sender"  # key's vehicle is not one of our neighbours
    ID_MISMATCH = "id_mismatch"  # record's vehicle id differs from the key's
    REPLAY = "replay"  # sequence not newer than the latest accepted (duplicate/out of order)
    STALE = "stale"  # sample time older than the latest accepted, or too old for our clock
    FUTURE = "future"  # sample time too far ahead of our clock
    UNSIGNED = "unsigned"  # no MAC although the fleet authenticates its records
    BAD_MAC = "bad_mac"  # MAC does not match the fleet key (forged or corrupted)
    OLD_STAMP = "old_stamp"  # authenticated stamp not newer than the sender's last (a replay)
    OUT_OF_WINDOW = "out_of_window"  # authenticated stamp too far from our wall clock
    IMPLAUSIBLE = "implausible"  # state inconsistent with the previous one and the physics


ACCEPTED = "accepted"  # the counts key of accepted samples
MISSED = "missed"  # counts key: a sender's records never seen (sequence gaps: lost in transit,
                   # or overwritten in the receiver's ring before it was read)


class DecodeError(ValueError):
    """A payload is not a valid record; ``reason`` says why."""

    def __init__(self, reason: DropReason, detail: str):
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason


Vector3 = tuple[float, float, float]

# version u16 | vehicle_id u16 | flags u32 | sequence u64 | sample_time f64 | 12 x f64
_STATE = struct.Struct("<HHIQ13d")
_VERSION = struct.Struct("<H")


def _unpack_layout(payload: bytes, version: int, layout: struct.Struct) -> tuple:
    """The fields of a record whose first u16 is its layout version: the version is checked
    before the size (a record of another version is WRONG_VERSION whatever its length)."""
    if len(payload) < _VERSION.size:
        raise DecodeError(DropReason.WRONG_SIZE, f"{len(payload)} bytes")
    (found,) = _VERSION.unpack_from(payload)
    if found != version:
        raise DecodeError(DropReason.WRONG_VERSION, f"version {found}")
    if len(payload) != layout.size:
        raise DecodeError(DropReason.WRONG_SIZE, f"{len(payload)} bytes, want {layout.size}")
    return layout.unpack(payload)


_set_field = object.__setattr__     # how a frozen dataclass sets its fields


@dataclass(frozen=True, slots=True, init=False)
class NeighbourState:
    """One vehicle's state as its neighbours see it.

    Wire layout (little endian, 120 bytes, no padding)::

        offset  type      field
             0  u16       version (STATE_VERSION)
             2  u16       vehicle_id
             4  u32       flags (StatusFlags)
             8  u64       sequence
            16  f64       sample_time
            24  3 x f64   position      x, y, z
            48  3 x f64   velocity      x, y, z
            72  3 x f64   error         x, y, z
            96  3 x f64   error_rate    x, y, z

    ``decode`` checks the version before the size, so a record of another version is reported
    as WRONG_VERSION whatever its length.

    Immutable like any frozen dataclass; its ``__init__`` is written out because the generated
    one looks ``object.__setattr__`` up again for every field, and every record sent or received
    builds one (a third cheaper).
    """

    vehicle_id: int  # fleet vehicle index, 0..65535
    sequence: int  # publisher's counter, +1 per publish, u64
    sample_time: float  # [s; mission clock] time of the telemetry this state comes from
    position: Vector3  # [m; ENU world]
    velocity: Vector3  # [m/s; ENU world]
    error: Vector3  # tracking error e = p - p_d per axis (x, y, z) [m; ENU world]
    error_rate: Vector3  # tracking error rate de/dt = v - v_d (x, y, z) [m/s; ENU world]
    flags: StatusFlags = StatusFlags.TRACKING

    SIZE = _STATE.size

    def __init__(self, vehicle_id: int, sequence: int, sample_time: float, position: Vector3,
                 velocity: Vector3, error: Vector3, error_rate: Vector3,
                 flags: StatusFlags = StatusFlags.TRACKING):
        _set_field(self, "vehicle_id", vehicle_id)
        _set_field(self, "sequence", sequence)
        _set_field(self, "sample_time", sample_time)
        _set_field(self, "position", position)
        _set_field(self, "velocity", velocity)
        _set_field(self, "error", error)
        _set_field(self, "error_rate", error_rate)
        _set_field(self, "flags", flags)

    def encode(self) -> bytes:
        """The wire record. Values are not checked: receivers drop non-finite records."""
        return _STATE.pack(
            STATE_VERSION, self.vehicle_id, int(self.flags), self.sequence, self.sample_time,
            *self.position, *self.velocity, *self.error, *self.error_rate,
        )

    @classmethod
    def decode(cls, payload: bytes) -> NeighbourState:
        """Parse a wire record; raise DecodeError if it is not a valid one."""
        # version, id, flags, sequence, 13 floats; a record of the right size is unpacked at once
        # (the version is then checked as _unpack_layout would), any other goes through it
        if len(payload) == _STATE.size:
            f = _STATE.unpack(payload)
            if f[0] != STATE_VERSION:
                raise DecodeError(DropReason.WRONG_VERSION, f"version {f[0]}")
        else:
            f = _unpack_layout(payload, STATE_VERSION, _STATE)
        flags = f[2]
        if flags & ~_KNOWN_FLAGS:
            raise DecodeError(DropReason.UNKNOWN_FLAGS, f"flags {flags:#x}")
        # A finite sum has finite terms (NaN and inf propagate): the per-field check only runs
        # when the sum is not finite, to tell a NaN or inf field from finite values that overflow.
        if not math.isfinite(sum(f[4:])) and not all(map(math.isfinite, f[4:])):
            raise DecodeError(DropReason.NON_FINITE, "NaN or inf field")
        return cls(f[1], f[3], f[4], f[5:8], f[8:11], f[11:14], f[14:17], _FLAG_VALUES[flags])


# version u16 | sender_id u16 | autopilot_t0 f64 | wall_t0 f64
_START = struct.Struct("<HHdd")


@dataclass(frozen=True, slots=True)
class MissionStart:
    """The fleet's agreed mission time zero.

    Mission time t = (autopilot clock) - autopilot_t0_s on vehicles that share the sender's
    autopilot clock (one sim_plant), or t = (wall clock) - wall_t0_s on vehicles whose
    autopilots have independent clocks but whose companions' wall clocks are synchronised
    (NTP, GPS). Publishing a time zero a little in the future gives every vehicle time to
    receive it before the mission starts.

    Wire layout (little endian, 20 bytes)::

        offset  type  field
             0  u16   version (START_VERSION)
             2  u16   sender_id
             4  f64   autopilot_t0_s
            12  f64   wall_t0_s
    """

    sender_id: int  # vehicle (or launcher) that decided the start, 0..65535
    autopilot_t0_s: float  # [s; sender's autopilot clock] mission time zero
    wall_t0_s: float  # [s; UNIX epoch, sender's wall clock] the same instant

    SIZE = _START.size

    def encode(self) -> bytes:
        return _START.pack(START_VERSION, self.sender_id, self.autopilot_t0_s, self.wall_t0_s)

    @classmethod
    def decode(cls, payload: bytes) -> MissionStart:
        """Parse a wire record; raise DecodeError if it is not a valid one."""
        _, sender_id, autopilot_t0_s, wall_t0_s = _unpack_layout(payload, START_VERSION, _START)
        if not (math.isfinite(autopilot_t0_s) and math.isfinite(wall_t0_s)):
            raise DecodeError(DropReason.NON_FINITE, "NaN or inf time")
        return cls(sender_id, autopilot_t0_s, wall_t0_s)


@dataclass(frozen=True, slots=True)
class Plausibility:
    """The physics a neighbour's consecutive accepted states must respect.

    With dt = max(sample-time step, receive-time step) + ``jitter_s`` between the previous
    accepted state (p0, v0) and a new one (p1, v1) [m, m/s; ENU world]:

        |v1| <= max_speed_mps + velocity_tolerance_mps
        |v1 - v0| <= max_accel_mps2 dt + velocity_tolerance_mps
        |p1 - p0| <= max(|v0|, |v1|) dt + max_accel_mps2 dt^2 / 2 + position_tolerance_m

    ``faulty_after`` implausible samples in a row mark the neighbour faulty (a loss).
    """

    max_speed_mps: float          # fastest a vehicle of the fleet may fly [m/s]
    max_accel_mps2: float         # bound on |acceleration| (thrust/mass + g, with margin) [m/s^2]
    position_tolerance_m: float   # telemetry noise and rounding allowance [m]
    velocity_tolerance_mps: float  # [m/s]
    jitter_s: float = 0.02        # transport jitter added to every dt [s]
    faulty_after: int = 5         # implausible samples in a row that make a neighbour faulty

    def violation(self, previous: NeighbourState, previous_receive_s: float, state: NeighbourState,
                  receive_s: float) -> str | None:
        """Why ``state`` cannot follow ``previous`` (receive times [s; receiver's clock]), or None."""
        dt = max(state.sample_time - previous.sample_time, receive_s - previous_receive_s, 0.0) + self.jitter_s
        speed0, speed1 = math.hypot(*previous.velocity), math.hypot(*state.velocity)
        if speed1 > self.max_speed_mps + self.velocity_tolerance_mps:
            return f"speed {speed1:.2f} m/s above {self.max_speed_mps:g}"
        dv = math.dist(state.velocity, previous.velocity)
        if dv > self.max_accel_mps2 * dt + self.velocity_tolerance_mps:
            return f"velocity jumped {dv:.2f} m/s in {dt * 1e3:.0f} ms"
        dp = math.dist(state.position, previous.position)
        if dp > max(speed0, speed1) * dt + 0.5 * self.max_accel_mps2 * dt * dt + self.position_tolerance_m:
            return f"position jumped {dp:.3f} m in {dt * 1e3:.0f} ms"
        return None


class _Received(NamedTuple):     # one per accepted sample: a NamedTuple costs a third of a frozen dataclass
    state: NeighbourState
    receive_time: float  # [s; receiver's clock, monotonic]


class NeighbourFilter:
    """Latest good NeighbourState per neighbour; drops and counts everything else.

    Pure: no I/O, no threads, no locks (the bus serialises calls). A sample from neighbour j,
    received on j's key, is accepted only if, in this order:

    1. j is a neighbour (else UNKNOWN_SENDER);
    2. the payload decodes (WRONG_SIZE, WRONG_VERSION, UNKNOWN_FLAGS, NON_FINITE);
    3. the record's vehicle id is j (else ID_MISMATCH);
    4. its sequence is newer than j's latest accepted one (else REPLAY), and its sample time not
       older than that one's (else STALE);
    5. when the receiver's own mission time t_own is known and ``stale_after_s`` is not None:
       t_own - stale_after_s <= sample_time (else STALE) and
       sample_time <= t_own + stale_after_s (else FUTURE; one sample from the far future would
       make every later honest sample look stale);
    6. with ``plausibility``, it is physically reachable from j's previous accepted state (else
       IMPLAUSIBLE; ``faulty_after`` of them in a row put j in ``faulty``).

    Rejected samples change nothing but ``counts`` (and the implausible run). Accepted ones
    whose sequence skips numbers add the gap to ``counts[MISSED]``.
    """

    def __init__(self, neighbour_ids: Iterable[int], stale_after_s: float | None = DEFAULT_STALE_AFTER_S,
                 plausibility: Plausibility | None = None):
        self.neighbour_ids = frozenset(neighbour_ids)
        self.stale_after_s = stale_after_s
        self.plausibility = plausibility
        self.counts: dict[str, int] = {reason.value: 0 for reason in DropReason} | {ACCEPTED: 0, MISSED: 0}
        self.faulty: dict[int, str] = {}
        """neighbour id -> why its samples stopped making physical sense (cleared by forget)"""
        self._implausible_run: dict[int, int] = {}
        self._latest: dict[int, _Received] = {}
        self._own_time: float | None = None

    def set_own_time(self, sample_time: float) -> None:
        """Tell the filter the receiver's own mission time [s; mission clock]."""
        self._own_time = sample_time

    def offer(self, sender_id: int, payload: bytes, receive_time: float) -> DropReason | None:
        """Offer a payload received on ``sender_id``'s state key at ``receive_time`` [s].

        Returns None if accepted, else the reason it was dropped.
        """
        reason = self._rejection(sender_id, payload, receive_time)
        self.counts[reason.value if reason else ACCEPTED] += 1
        return reason

    def reject(self, reason: str) -> None:
        """Count a payload the transport dropped before the filter (a DropReason value, e.g.
        ``bad_mac``)."""
        self.counts[reason] += 1

    def _rejection(self, sender_id: int, payload: bytes, receive_time: float) -> DropReason | None:
        if sender_id not in self.neighbour_ids:
            return DropReason.UNKNOWN_SENDER
        try:
            state = NeighbourState.decode(payload)
        except DecodeError as err:
            return err.reason
        if state.vehicle_id != sender_id:
            return DropReason.ID_MISMATCH
        previous = self._latest.get(sender_id)
        if previous is not None:
            if state.sequence <= previous.state.sequence:
                return DropReason.REPLAY
            if state.sample_time < previous.state.sample_time:
                return DropReason.STALE
        if self._own_time is not None and self.stale_after_s is not None:
            if state.sample_time < self._own_time - self.stale_after_s:
                return DropReason.STALE
            if state.sample_time > self._own_time + self.stale_after_s:
                return DropReason.FUTURE
        if previous is not None and self.plausibility is not None:
            why = self.plausibility.violation(previous.state, previous.receive_time, state, receive_time)
            if why is not None:
                run = self._implausible_run[sender_id] = self._implausible_run.get(sender_id, 0) + 1
                if run >= self.plausibility.faulty_after and sender_id not in self.faulty:
                    self.faulty[sender_id] = f"{run} implausible samples in a row, last: {why}"
                return DropReason.IMPLAUSIBLE
            self._implausible_run[sender_id] = 0
        if previous is not None:
            self.counts[MISSED] += state.sequence - previous.state.sequence - 1
        self._latest[sender_id] = _Received(state, receive_time)
        return None

    def forget(self, vehicle_id: int) -> None:
        """Drop everything known about a neighbour (its session ended; a new one restarts at
        sequence 0 and must not be taken for a replay)."""
        self._latest.pop(vehicle_id, None)
        self._implausible_run.pop(vehicle_id, None)
        self.faulty.pop(vehicle_id, None)

    def latest(self, vehicle_id: int) -> NeighbourState | None:
        """The neighbour's latest accepted state, or None if none yet."""
        received = self._latest.get(vehicle_id)
        return received.state if received else None

    def ages(self, now: float) -> dict[int, float]:
        """Seconds since each neighbour's latest accepted sample was received (inf if never)."""
        ages = dict.fromkeys(self.neighbour_ids, math.inf)
        for vehicle_id, received in self._latest.items():
            ages[vehicle_id] = now - received.receive_time
        return ages

    def fresh(self, now: float, timeout_s: float) -> dict[int, bool]:
        """Per neighbour: was its latest sample received within ``timeout_s`` of ``now``?"""
        return {vehicle_id: age <= timeout_s for vehicle_id, age in self.ages(now).items()}


class LossReason(enum.StrEnum):
    """Why a neighbour counts as lost."""

    TOKEN_GONE = "token_gone"  # no liveliness token (its session closed, or was never seen)
    TIMEOUT = "timeout"  # token present but no accepted sample within the timeout
    FAULTY = "faulty"  # its samples keep failing the plausibility checks


def lost_neighbours(
    ages: Mapping[int, float], alive: Mapping[int, bool], timeout_s: float,
    faulty: Iterable[int] = (),
) -> dict[int, LossReason]:
    """Which neighbours are lost, and why. Neighbours not in the result are healthy.

    ``ages``: seconds since each neighbour's latest sample (NeighbourFilter.ages);
    ``alive``: whether its liveliness token is present; ``faulty``: neighbours whose samples
    stopped making physical sense (NeighbourFilter.faulty). A missing token wins over a fault,
    a fault over a timeout: the token is the definitive signal, the timeout the fast one (a
    silent link keeps the token until zenoh's lease expires, 10 s by default).
    """
    faulty = frozenset(faulty)
    lost = {}
    for vehicle_id in ages.keys() | alive.keys():
        if not alive.get(vehicle_id, False):
            lost[vehicle_id] = LossReason.TOKEN_GONE
        elif vehicle_id in faulty:
            lost[vehicle_id] = LossReason.FAULTY
        elif ages.get(vehicle_id, math.inf) > timeout_s:
            lost[vehicle_id] = LossReason.TIMEOUT
    return lost
