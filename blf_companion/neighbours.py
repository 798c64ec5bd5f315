"""Neighbour records and the pure rules for trusting them: no transport, no threads, no I/O.

- ``NeighbourState`` / ``MissionStart``: the wire records (``encode()`` / ``decode()``).
- ``NeighbourFilter``: keeps the latest good sample per neighbour and drops (and counts per
  ``DropReason``) anything malformed, foreign, replayed or stale.
- ``lost_neighbours()``: the pure loss decision (timeout vs token gone).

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


ACCEPTED = "accepted"  # the counts key of accepted samples


class DecodeError(ValueError):
    """A payload is not a valid record; ``reason`` says why."""

    def __init__(self, reason: DropReason, detail: str):
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason


Vector3 = tuple[float, float, float]

# version u16 | vehicle_id u16 | flags u32 | sequence u64 | sample_time f64 | 12 x f64
_STATE = struct.Struct("<HHIQ13d")
_VERSION = struct.Struct("<H")


@dataclass(frozen=True, slots=True)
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

    def encode(self) -> bytes:
        """The wire record. Values are not checked: receivers drop non-finite records."""
        return _STATE.pack(
            STATE_VERSION, self.vehicle_id, int(self.flags), self.sequence, self.sample_time,
            *self.position, *self.velocity, *self.error, *self.error_rate,
        )

    @classmethod
    def decode(cls, payload: bytes) -> NeighbourState:
        """Parse a wire record; raise DecodeError if it is not a valid one."""
        if len(payload) < _VERSION.size:
            raise DecodeError(DropReason.WRONG_SIZE, f"{len(payload)} bytes")
        (version,) = _VERSION.unpack_from(payload)
        if version != STATE_VERSION:
            raise DecodeError(DropReason.WRONG_VERSION, f"version {version}")
        if len(payload) != _STATE.size:
            raise DecodeError(DropReason.WRONG_SIZE, f"{len(payload)} bytes, want {_STATE.size}")
        _, vehicle_id, flags, sequence, *floats = _STATE.unpack(payload)
        if flags & ~_KNOWN_FLAGS:
            raise DecodeError(DropReason.UNKNOWN_FLAGS, f"flags {flags:#x}")
        if not all(map(math.isfinite, floats)):
            raise DecodeError(DropReason.NON_FINITE, "NaN or inf field")
        return cls(
            vehicle_id=vehicle_id, sequence=sequence, sample_time=floats[0],
            position=tuple(floats[1:4]), velocity=tuple(floats[4:7]),
            error=tuple(floats[7:10]), error_rate=tuple(floats[10:13]),
            flags=StatusFlags(flags),
        )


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
        if len(payload) < _VERSION.size:
            raise DecodeError(DropReason.WRONG_SIZE, f"{len(payload)} bytes")
        (version,) = _VERSION.unpack_from(payload)
        if version != START_VERSION:
            raise DecodeError(DropReason.WRONG_VERSION, f"version {version}")
        if len(payload) != _START.size:
            raise DecodeError(DropReason.WRONG_SIZE, f"{len(payload)} bytes, want {_START.size}")
        _, sender_id, autopilot_t0_s, wall_t0_s = _START.unpack(payload)
        if not (math.isfinite(autopilot_t0_s) and math.isfinite(wall_t0_s)):
            raise DecodeError(DropReason.NON_FINITE, "NaN or inf time")
        return cls(sender_id, autopilot_t0_s, wall_t0_s)


@dataclass(frozen=True, slots=True)
class _Received:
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
       make every later honest sample look stale).

    Rejected samples change nothing but ``counts``.
    """

    def __init__(self, neighbour_ids: Iterable[int], stale_after_s: float | None = DEFAULT_STALE_AFTER_S):
        self.neighbour_ids = frozenset(neighbour_ids)
        self.stale_after_s = stale_after_s
        self.counts: dict[str, int] = {reason.value: 0 for reason in DropReason} | {ACCEPTED: 0}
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
        self._latest[sender_id] = _Received(state, receive_time)
        return None

    def forget(self, vehicle_id: int) -> None:
        """Drop everything known about a neighbour (its session ended; a new one restarts at
        sequence 0 and must not be taken for a replay)."""
        self._latest.pop(vehicle_id, None)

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


def lost_neighbours(
    ages: Mapping[int, float], alive: Mapping[int, bool], timeout_s: float
) -> dict[int, LossReason]:
    """Which neighbours are lost, and why. Neighbours not in the result are healthy.

    ``ages``: seconds since each neighbour's latest sample (NeighbourFilter.ages);
    ``alive``: whether its liveliness token is present. A missing token wins over a timeout:
    it is the definitive signal, the timeout the fast one (a silent link keeps the token until
    zenoh's lease expires, 10 s by default).
    """
    lost = {}
    for vehicle_id in ages.keys() | alive.keys():
        if not alive.get(vehicle_id, False):
            lost[vehicle_id] = LossReason.TOKEN_GONE
        elif ages.get(vehicle_id, math.inf) > timeout_s:
            lost[vehicle_id] = LossReason.TIMEOUT
    return lost
