"""Zenoh neighbour bus: each companion publishes its state and reads its graph neighbours'.

Key expressions (DESIGN.md §3), with ``<fleet>`` the fleet name and ``<id>`` a vehicle id::

    blf/<fleet>/<id>/state      NeighbourState records (binary, fixed layout); a query on it
                                is answered with the vehicle's latest record (fleet status)
    blf/<fleet>/<id>/alive      liveliness token, present while the vehicle's session is up
    blf/<fleet>/mission/start   MissionStart record: the agreed mission time zero

Three layers, from pure to I/O:

- ``NeighbourState`` / ``MissionStart``: the wire records (``encode()`` / ``decode()``).
- ``NeighbourFilter``: pure bookkeeping, no I/O, no threads. Keeps the latest good sample per
  neighbour and drops (and counts per ``DropReason``) anything malformed, foreign, replayed or
  stale. ``lost_neighbours()`` is the pure loss decision (timeout vs token gone).
- ``NeighbourBus``: one zenoh session. Publisher on the own state key, one subscriber per
  neighbour (a ring of its newest samples, read into the filter by whoever reads the bus),
  liveliness token + liveliness watch, mission start.

The bus reports; it does not decide. What to do with a lost neighbour (hold, land, continue) is
the companion's policy.

Clock requirement: ``sample_time`` must be on a fleet-common clock (mission time, or the shared
autopilot clock of one ``sim_plant``). The receiver compares neighbours' sample times with its own
(the ``sample_time`` of its last ``publish``); pass ``stale_after_s=None`` where clocks are not
common, which leaves only the per-neighbour ordering checks.
"""

from __future__ import annotations

import enum
import json
import math
import re
import struct
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

STATE_VERSION = 1
START_VERSION = 1
MAX_VEHICLE_ID = 0xFFFF
DEFAULT_NEIGHBOUR_TIMEOUT_S = 0.2
DEFAULT_STALE_AFTER_S = 0.5
START_QUERY_PERIOD_S = 0.1  # late joiners re-ask for the mission start this often
STATE_RING_CAPACITY = 16  # per neighbour: newest samples zenoh keeps between two reads of the bus
STATE_POLL_S = 0.005  # wait_for re-reads the state rings this often [s]

_FLEET_NAME = re.compile(r"[A-Za-z0-9_-]+")  # no '/', '*', '$', '?', '#': one plain key chunk


def state_key(fleet: str, vehicle_id: int | str) -> str:
    """Key expression of a vehicle's NeighbourState stream (vehicle_id "*": every vehicle's)."""
    return f"blf/{fleet}/{vehicle_id}/state"


def alive_key(fleet: str, vehicle_id: int | str) -> str:
    """Key expression of a vehicle's liveliness token (vehicle_id "*": every vehicle's)."""
    return f"blf/{fleet}/{vehicle_id}/alive"


def mission_start_key(fleet: str) -> str:
    """Key expression of the fleet's mission start."""
    return f"blf/{fleet}/mission/start"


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
    ages: Mapping[int, float], alive: Mapping[int, bool], timeout_s: float = DEFAULT_NEIGHBOUR_TIMEOUT_S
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


@dataclass(frozen=True)
class BusConfig:
    """How to open the zenoh session.

    ``zenoh_config_file`` (JSON5, e.g. configs/zenoh_secure_example.json5 with TLS, user/password
    and access control) is loaded as is; the fields below override it only where set:
    ``mode`` if not None, ``connect`` if not empty, ``multicast_scouting`` if not None, and
    ``listen`` if not empty. Without a file, ``listen`` is always applied, so an empty list
    means "listen nowhere" instead of zenoh's default of every interface.
    """

    listen: Sequence[str] = ()  # endpoints to listen on, e.g. ("tcp/127.0.0.1:7447",)
    connect: Sequence[str] = ()  # endpoints to connect to
    multicast_scouting: bool | None = False  # off by default: fleets use explicit endpoints
    zenoh_config_file: str | Path | None = None
    mode: str | None = None  # "peer" | "client" | "router"; None: the file's, or zenoh's "peer"


def build_zenoh_config(config: BusConfig) -> zenoh.Config:
    """The zenoh.Config for a BusConfig (see BusConfig for the override rules)."""
    has_file = config.zenoh_config_file is not None
    zconfig = zenoh.Config.from_file(str(config.zenoh_config_file)) if has_file else zenoh.Config()
    if config.mode is not None:
        zconfig.insert_json5("mode", json.dumps(config.mode))
    if config.listen or not has_file:
        zconfig.insert_json5("listen/endpoints", json.dumps(list(config.listen)))
    if config.connect:
        zconfig.insert_json5("connect/endpoints", json.dumps(list(config.connect)))
    if config.multicast_scouting is not None:
        zconfig.insert_json5("scouting/multicast/enabled", json.dumps(config.multicast_scouting))
    return zconfig


def _on_network_thread(callback: Callable) -> zenoh.handlers.Callback:
    """Run ``callback`` directly on zenoh's receiving thread: no hop through a helper Python
    thread (lower latency, and no non-daemon threads that would block interpreter exit)."""
    return zenoh.handlers.Callback(callback, indirect=False)


def _check_vehicle_id(vehicle_id: int) -> int:
    if not 0 <= vehicle_id <= MAX_VEHICLE_ID:
        raise ValueError(f"vehicle id {vehicle_id} outside 0..{MAX_VEHICLE_ID}")
    return vehicle_id


class NeighbourBus:
    """One vehicle's zenoh session for neighbour states, liveliness and mission start.

    Thread model: neighbour states wait in zenoh-side rings (no Python on zenoh's threads, so the
    control loop never waits for the GIL to come back from a network thread); every reading
    method first moves what has arrived into the filter, so a sample's receive time is when the
    bus was next read (the control loop reads it every step). Liveliness and mission-start
    callbacks run on zenoh's threads and notify under one lock. Every public method is
    thread-safe. ``publish`` is meant to run every control step.
    """

    def __init__(
        self,
        config: BusConfig,
        fleet: str,
        vehicle_id: int,
        neighbour_ids: Iterable[int],
        *,
        neighbour_timeout_s: float = DEFAULT_NEIGHBOUR_TIMEOUT_S,
        stale_after_s: float | None = DEFAULT_STALE_AFTER_S,
        clock: Callable[[], float] = time.monotonic,
        session: zenoh.Session | None = None,
    ):
        """``session``: an open session to share (vehicles flown by one process); its owner
        closes it, and :meth:`close` then only undeclares this bus' token, subscribers and
        publisher. None: the bus opens its own from ``config`` and closes it."""
        if not _FLEET_NAME.fullmatch(fleet):
            raise ValueError(f"fleet name {fleet!r} must match {_FLEET_NAME.pattern}")
        self.fleet = fleet
        self.vehicle_id = _check_vehicle_id(vehicle_id)
        self.neighbour_ids = frozenset(_check_vehicle_id(j) for j in neighbour_ids)
        if vehicle_id in self.neighbour_ids:
            raise ValueError(f"vehicle {vehicle_id} cannot be its own neighbour")
        self.neighbour_timeout_s = neighbour_timeout_s
        self._clock = clock
        self._filter = NeighbourFilter(self.neighbour_ids, stale_after_s)
        self._changed = threading.Condition()  # guards everything below; notified on any change
        self._alive: set[int] = set()
        self._start: MissionStart | None = None
        self._rejected_starts = 0
        self._next_sequence = 0
        self._last_record: bytes | None = None  # the latest record published (answers queries)
        self._declared: list = []
        if session is None:
            self._session = zenoh.open(build_zenoh_config(config))
            # close() closes it; so does interpreter exit if nobody did (zenoh threads calling
            # back into a finalising interpreter abort the process).
            self._close = weakref.finalize(self, self._session.close)
        else:
            self._session = session
            self._close = weakref.finalize(self, self._undeclare, self._declared)
        try:
            self._declare()
        except BaseException:
            self.close()
            raise

    def _declare(self) -> None:
        # Everything we listen to is declared before the token announcing us.
        session = self._session
        self._state_rings = {
            j: session.declare_subscriber(state_key(self.fleet, j), zenoh.handlers.RingChannel(STATE_RING_CAPACITY))
            for j in sorted(self.neighbour_ids)
        }
        self._subscribers = list(self._state_rings.values())
        self._subscribers.append(
            session.liveliness().declare_subscriber(
                alive_key(self.fleet, "*"), _on_network_thread(self._on_liveliness), history=True
            )
        )
        start = mission_start_key(self.fleet)
        self._subscribers.append(
            session.declare_subscriber(start, _on_network_thread(self._on_start_sample))
        )
        self._start_queryable = session.declare_queryable(
            start, _on_network_thread(self._on_start_query)
        )
        self._state_queryable = session.declare_queryable(
            state_key(self.fleet, self.vehicle_id), _on_network_thread(self._on_state_query)
        )
        self._publisher = session.declare_publisher(
            state_key(self.fleet, self.vehicle_id),
            congestion_control=zenoh.CongestionControl.DROP,  # never block the control loop
            priority=zenoh.Priority.REAL_TIME,
            express=True,  # no batching: latency over throughput
        )
        self._token = session.liveliness().declare_token(alive_key(self.fleet, self.vehicle_id))
        # Undeclared in reverse on close() of a shared session: the token first.
        self._declared += [*self._subscribers, self._start_queryable, self._state_queryable,
                           self._publisher, self._token]

    @staticmethod
    def _undeclare(declared: list) -> None:
        while declared:
            declared.pop().undeclare()

    def _read_states(self) -> None:
        """Move every neighbour sample that has arrived into the filter (call under the lock)."""
        now = None
        for sender_id, ring in self._state_rings.items():
            while True:
                try:
                    sample = ring.try_recv()
                except zenoh.ZError:         # the subscriber is closed (the bus is closing)
                    break
                if sample is None:
                    break
                now = self._clock() if now is None else now
                self._filter.offer(sender_id, sample.payload.to_bytes(), now)

    # -- zenoh callbacks (zenoh threads) ------------------------------------------------------

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        # key: blf/<fleet>/<id>/alive
        chunk = str(sample.key_expr).split("/")[2]
        if not chunk.isdigit() or int(chunk) not in self.neighbour_ids:
            return
        vehicle_id = int(chunk)
        with self._changed:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(vehicle_id)
            else:
                self._alive.discard(vehicle_id)
                self._read_states()              # what its ended session sent goes first
                self._filter.forget(vehicle_id)
            self._changed.notify_all()

    def _on_start_sample(self, sample: zenoh.Sample) -> None:
        self._record_start(sample.payload.to_bytes())

    def _on_start_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self._record_start(reply.ok.payload.to_bytes())

    def _record_start(self, payload: bytes) -> None:
        try:
            start = MissionStart.decode(payload)
        except DecodeError:
            with self._changed:
                self._rejected_starts += 1
                self._changed.notify_all()
            return
        with self._changed:
            if self._start is None:  # the first start seen is the mission's
                self._start = start
                self._changed.notify_all()

    def _on_state_query(self, query: zenoh.Query) -> None:
        # A watcher (the launcher's status board) polls instead of taking every record.
        record = self._last_record
        if record is not None:
            query.reply(state_key(self.fleet, self.vehicle_id), record)

    def _on_start_query(self, query: zenoh.Query) -> None:
        # Late joiners ask; every bus that knows the start answers.
        with self._changed:
            start = self._start
        if start is not None:
            query.reply(query.key_expr, start.encode())

    # -- publishing -----------------------------------------------------------------------------

    def publish(
        self,
        sample_time: float,
        position: Sequence[float],
        velocity: Sequence[float],
        error: Sequence[float],
        error_rate: Sequence[float],
        flags: StatusFlags = StatusFlags.TRACKING,
    ) -> NeighbourState:
        """Publish this vehicle's state (units as in NeighbourState); returns the record sent.

        The bus stamps its vehicle id and the next sequence number, and takes ``sample_time`` as
        its own mission time for the neighbours' staleness checks.
        """
        with self._changed:
            sequence = self._next_sequence
            self._next_sequence += 1
            self._filter.set_own_time(sample_time)
        state = NeighbourState(
            self.vehicle_id, sequence, sample_time,
            tuple(position), tuple(velocity), tuple(error), tuple(error_rate), flags,
        )
        record = self._last_record = state.encode()
        self._publisher.put(record)
        return state

    def publish_start(self, autopilot_t0_s: float, wall_t0_s: float) -> MissionStart:
        """Announce the mission start (see MissionStart) to the fleet, this bus included."""
        start = MissionStart(self.vehicle_id, autopilot_t0_s, wall_t0_s)
        self._session.put(
            mission_start_key(self.fleet), start.encode(),
            congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME,
        )
        self._record_start(start.encode())
        return start

    # -- reading --------------------------------------------------------------------------------

    def latest(self, vehicle_id: int) -> NeighbourState | None:
        """A neighbour's latest accepted state, or None."""
        with self._changed:
            self._read_states()
            return self._filter.latest(vehicle_id)

    def latest_states(self) -> dict[int, NeighbourState | None]:
        """Every neighbour's latest accepted state (None if none yet), read in one go."""
        with self._changed:
            self._read_states()
            return {j: self._filter.latest(j) for j in self.neighbour_ids}

    def alive(self, vehicle_id: int) -> bool:
        """Is the neighbour's liveliness token present?"""
        with self._changed:
            return vehicle_id in self._alive

    def ages(self, now: float | None = None) -> dict[int, float]:
        """Seconds since each neighbour's latest accepted sample (inf if never); ``now`` on the
        bus clock (default: now)."""
        with self._changed:
            self._read_states()
            return self._filter.ages(self._clock() if now is None else now)

    def lost(self, now: float | None = None) -> dict[int, LossReason]:
        """Lost neighbours and why (see lost_neighbours), with this bus' neighbour_timeout_s."""
        with self._changed:
            self._read_states()
            ages = self._filter.ages(self._clock() if now is None else now)
            alive = {j: j in self._alive for j in self.neighbour_ids}
        return lost_neighbours(ages, alive, self.neighbour_timeout_s)

    def counts(self) -> dict[str, int]:
        """Received NeighbourStates per DropReason and ACCEPTED, plus ``rejected_starts``."""
        with self._changed:
            self._read_states()
            return dict(self._filter.counts, rejected_starts=self._rejected_starts)

    def neighbours_ready(self) -> bool:
        """Every neighbour alive and heard from."""
        with self._changed:
            return self._ready()

    def _ready(self) -> bool:
        self._read_states()
        return self._alive >= self.neighbour_ids and all(
            self._filter.latest(j) is not None for j in self.neighbour_ids
        )

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Block until ``predicate()`` is true (re-checked on every liveliness or start change,
        and every STATE_POLL_S for neighbour states) or the timeout; returns its last value.
        ``predicate`` runs under the bus lock and may call bus methods."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                self._read_states()
                if predicate():
                    return True
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._changed.wait(min(remaining, STATE_POLL_S))

    def wait_for_neighbours(self, timeout_s: float) -> bool:
        """Block until every neighbour is alive and has sent a sample; False on timeout.

        Neighbours must keep publishing meanwhile (from another thread if this one is the
        publisher: or call ``neighbours_ready()`` from the control loop instead).
        """
        return self.wait_for(self._ready, timeout_s)

    def wait_for_start(self, timeout_s: float) -> MissionStart | None:
        """Block until the mission start is known; None on timeout.

        A bus started after the announcement asks the fleet for it every START_QUERY_PERIOD_S.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            with self._changed:
                if self._start is not None:
                    return self._start
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            period = min(START_QUERY_PERIOD_S, remaining)
            # Outside the lock: zenoh may answer on another thread, or on this one.
            self._session.get(
                mission_start_key(self.fleet), _on_network_thread(self._on_start_reply),
                timeout=period,
            )
            self.wait_for(lambda: self._start is not None, period)

    # -- lifetime -------------------------------------------------------------------------------

    def close(self) -> None:
        """Close the session, or leave a shared one (idempotent); neighbours see this vehicle's
        token disappear."""
        self._close()

    def __enter__(self) -> NeighbourBus:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()
