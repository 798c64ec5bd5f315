"""Zenoh neighbour bus: each companion publishes its state and reads its graph neighbours'.

Key expressions (DESIGN.md §3), with ``<fleet>`` the fleet name and ``<id>`` a vehicle id::

    blf/<fleet>/<id>/state      NeighbourState records (binary, fixed layout); a query on it
                                is answered with the vehicle's latest record (fleet status)
    blf/<fleet>/<id>/alive      liveliness token, present while the vehicle's session is up
    blf/<fleet>/<id>/plan       Plan records (dmpc variant: the predicted trajectory), read
                                through blf_companion.plans' filter
    blf/<fleet>/mission/start   MissionStart record: the agreed mission time zero

The records, the hostile-input filter and the loss rule are pure and live in
:mod:`blf_companion.neighbours`; the MAC and replay-proof stamp around every payload in
:mod:`blf_companion.record_seal` (with a fleet key, every record sent is sealed and every record
received must open, else it is dropped and counted); this module is the transport:

- ``NeighbourBus``: one zenoh session. Publisher on the own state key, one subscriber per
  neighbour (a ring of its newest samples, read into the filter by whoever reads the bus),
  liveliness token + liveliness watch, mission start.

The bus reports; it does not decide. What to do with a lost neighbour (hold, land, continue) is
the companion's policy.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from .neighbours import (DEFAULT_STALE_AFTER_S, DecodeError, LossReason, MAX_VEHICLE_ID, MissionStart,
                         NeighbourFilter, NeighbourState, Plausibility, StatusFlags, lost_neighbours)
from .plans import Plan, PlanFilter, plan_sample_time
from .record_seal import RecordSeal

log = logging.getLogger("blf_companion.bus")

START_QUERY_PERIOD_S = 0.1  # late joiners re-ask for the mission start this often
STATE_RING_CAPACITY = 512
"""per neighbour key: the newest samples zenoh keeps between two reads of the bus (one per control
step). A flood on a neighbour's key pushes that neighbour's genuine record out only when more than
this many arrive after it before the next read: 64 let tests/test_hostile.py's flood (about
30 000 records/s there, 300 per 10 ms step) hide vehicle 2 from vehicle 1 past the 0.2 s
neighbour timeout. 512 holds 51 000 records/s at 100 Hz, or that flood through a 17 ms stall;
faster floods (one Python client puts 240 000-470 000/s through the router: bench/record_flood.py) still
hide the neighbour, whose loss policy then holds the fleet (the router's access control,
configs/zenoh_secure_example.json5, is what stops them). The bound is also the most a read opens
under a flood (2-13 ms: the same bench). Only what arrived is held (no memory reserved)."""
STATE_POLL_S = 0.005  # wait_for re-reads the state rings this often [s]

_FLEET_NAME = re.compile(r"[A-Za-z0-9_-]+")  # no '/', '*', '$', '?', '#': one plain key chunk
_LINK_RELIABILITY = re.compile(r"\?(?:[^#]*;)?rel=([01])")  # zenoh endpoint metadata: tcp/h:p?rel=1;prio=...


def state_key(fleet: str, vehicle_id: int | str) -> str:
    """Key expression of a vehicle's NeighbourState stream (vehicle_id "*": every vehicle's)."""
    return f"blf/{fleet}/{vehicle_id}/state"


def plan_key(fleet: str, vehicle_id: int | str) -> str:
    """Key expression of a vehicle's predicted-trajectory records (dmpc variant; plans.Plan)."""
    return f"blf/{fleet}/{vehicle_id}/plan"


def alive_key(fleet: str, vehicle_id: int | str) -> str:
    """Key expression of a vehicle's liveliness token (vehicle_id "*": every vehicle's)."""
    return f"blf/{fleet}/{vehicle_id}/alive"


def mission_start_key(fleet: str) -> str:
    """Key expression of the fleet's mission start."""
    return f"blf/{fleet}/mission/start"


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
    links = links_per_peer([*config.listen, *config.connect])
    if links > json.loads(zconfig.get_json("transport/unicast/max_links")):
        zconfig.insert_json5("transport/unicast/max_links", json.dumps(links))
    return zconfig


def links_per_peer(endpoints: Iterable[str]) -> int:
    """How many links Zenoh's multi-link transport needs to one peer for ``endpoints``: one per
    link reliability they name (endpoint metadata ``?rel=1`` reliable, ``?rel=0`` best effort;
    zenoh routes each message over the link whose reliability matches the message's), else 1.
    Zenoh admits only ``transport/unicast/max_links`` links per peer (default 1), so
    :func:`build_zenoh_config` raises it to this."""
    return max(1, len({m.group(1) for e in endpoints if (m := _LINK_RELIABILITY.search(e))}))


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
        neighbour_timeout_s: float,
        stale_after_s: float | None = DEFAULT_STALE_AFTER_S,
        plausibility: Plausibility | None = None,
        fleet_key: bytes | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        session: zenoh.Session | None = None,
    ):
        """``session``: an open session to share (vehicles flown by one process); its owner
        closes it, and :meth:`close` then only undeclares this bus' token, subscribers and
        publisher. None: the bus opens its own from ``config`` and closes it.
        ``fleet_key`` (32 bytes): seal what we send and accept only authentic records (see
        record_seal; its replay window runs on ``wall_clock``); None: unauthenticated, loudly.
        ``plausibility``: the physics neighbours' states are checked against (None: not checked)."""
        if not _FLEET_NAME.fullmatch(fleet):
            raise ValueError(f"fleet name {fleet!r} must match {_FLEET_NAME.pattern}")
        self.fleet = fleet
        self.vehicle_id = _check_vehicle_id(vehicle_id)
        self.neighbour_ids = frozenset(_check_vehicle_id(j) for j in neighbour_ids)
        if vehicle_id in self.neighbour_ids:
            raise ValueError(f"vehicle {vehicle_id} cannot be its own neighbour")
        self.neighbour_timeout_s = neighbour_timeout_s
        self._clock = clock
        self._filter = NeighbourFilter(self.neighbour_ids, stale_after_s, plausibility)
        self._seal = RecordSeal(fleet_key, clock=wall_clock) if fleet_key is not None else None
        if self._seal is None:
            log.warning("neighbour records are NOT authenticated (no fleet key): anyone who can "
                        "reach the bus can forge them")
        self._own_state_key = state_key(fleet, vehicle_id)
        self._start_payload: bytes | None = None   # the accepted start, as received
        # One re-entrant lock guards everything below (wait_for's predicate calls bus methods);
        # ``_changed`` is notified on any change. The per-step readers take the lock itself:
        # entering the RLock is a C call, the Condition's __enter__ a Python one around it.
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._alive: set[int] = set()
        self._start: MissionStart | None = None
        self._rejected_starts = 0
        self._next_sequence = 0
        self._last_record: bytes | None = None  # the latest record published (answers queries)
        self._declared: list = []
        self._plans = PlanFilter(self.neighbour_ids, stale_after_s)   # dmpc variant: neighbours' plans
        self._plan_publisher = None       # declared by the first publish_plan
        self._plan_rings = None           # declared by the first latest_plans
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
        self._state_rings = []  # (sender id, its state key, the subscriber's ring)
        for j in sorted(self.neighbour_ids):
            key = state_key(self.fleet, j)
            self._state_rings.append(
                (j, key, session.declare_subscriber(key, zenoh.handlers.RingChannel(STATE_RING_CAPACITY))))
        self._subscribers = [ring for _, _, ring in self._state_rings]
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
            express=False,  # batched by zenoh per session (one shared by a process's vehicles)
            # The next record follows one control step later: over a multi-link session (tcp+udp)
            # the records take the best-effort link, lost for good if lost, as on a radio, while
            # declarations, liveliness and queries keep the reliable one. Over a single link they
            # travel as before.
            reliability=zenoh.Reliability.BEST_EFFORT,
        )
        self._token = session.liveliness().declare_token(alive_key(self.fleet, self.vehicle_id))
        # Undeclared in reverse on close() of a shared session: the token first.
        self._declared += [*self._subscribers, self._start_queryable, self._state_queryable,
                           self._publisher, self._token]

    @staticmethod
    def _undeclare(declared: list) -> None:
        while declared:
            declared.pop().undeclare()

    @staticmethod
    def _next_sample(ring) -> zenoh.Sample | None:
        """The oldest sample waiting in ``ring``, None if none (or the subscriber is closed: the
        bus is closing)."""
        try:
            return ring.try_recv()
        except zenoh.ZError:
            return None

    def _received(self, sample: zenoh.Sample, ring, key_expr: str, record_size: int | None,
                  reject: Callable[[str], None]) -> list[bytes]:
        """The payloads of ``sample`` and of those waiting after it in ``ring`` (a subscriber on
        ``key_expr``), opened with the fleet key when there is one; those that do not open are
        passed to ``reject`` (their reason). Callers take the first sample themselves: most reads
        find the ring empty, and run every control step."""
        payloads = []
        while sample is not None:
            payload = sample.payload.to_bytes()
            sample = self._next_sample(ring)
            if self._seal is not None:
                try:
                    payload = self._seal.open(key_expr, payload, record_size)
                except DecodeError as error:
                    reject(error.reason.value)
                    continue
            payloads.append(payload)
        return payloads

    def _read_states(self) -> None:
        """Move every neighbour sample that has arrived into the filter (call under the lock);
        they are received now [s; bus clock]."""
        now = None
        for sender_id, key_expr, ring in self._state_rings:
            sample = self._next_sample(ring)
            if sample is None:
                continue
            now = self._clock() if now is None else now
            for payload in self._received(sample, ring, key_expr, NeighbourState.SIZE, self._filter.reject):
                self._filter.offer(sender_id, payload, now)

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
        """Take the first valid start as the mission's; count invalid ones. A copy of the known
        start (our own put coming back, another vehicle's answer to a query) is no news."""
        with self._changed:
            if payload == self._start_payload:
                return
            try:
                start = self._open_start(payload)
            except DecodeError:
                self._rejected_starts += 1
                self._changed.notify_all()
                return
            if self._start is None:  # the first start seen is the mission's
                self._start, self._start_payload = start, payload
                self._changed.notify_all()

    def _open_start(self, payload: bytes) -> MissionStart:
        """Decode a start payload (call under the lock); with a key, authentic and, unless it
        repeats the known start, new and within the window."""
        if self._seal is None:
            return MissionStart.decode(payload)
        key = mission_start_key(self.fleet)
        start = MissionStart.decode(self._seal.verify(key, payload, MissionStart.SIZE))
        if start != self._start:
            self._seal.open(key, payload, MissionStart.SIZE)
        return start

    def _sealed(self, key_expr: str, record: bytes) -> bytes:
        return self._seal.seal(key_expr, record) if self._seal is not None else record

    def _on_state_query(self, query: zenoh.Query) -> None:
        # A watcher (the launcher's status board) polls instead of taking every record.
        record = self._last_record
        if record is not None:
            query.reply(self._own_state_key, record)

    def _on_start_query(self, query: zenoh.Query) -> None:
        # Late joiners ask; every bus that knows the start answers.
        with self._changed:
            start = self._start
            reply = None if start is None else self._sealed(mission_start_key(self.fleet), start.encode())
        if reply is not None:
            query.reply(query.key_expr, reply)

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
        with self._lock:
            sequence = self._next_sequence
            self._next_sequence += 1
            self._filter.set_own_time(sample_time)
        state = NeighbourState(
            self.vehicle_id, sequence, sample_time,
            tuple(position), tuple(velocity), tuple(error), tuple(error_rate), flags,
        )
        record = self._last_record = self._sealed(self._own_state_key, state.encode())
        self._publisher.put(record)
        return state

    def publish_plan(self, record: bytes) -> None:
        """Publish this vehicle's predicted trajectory (an encoded plans.Plan) on its plan key.

        Declared on first use (only the dmpc variant exchanges plans); the record's sample time
        becomes the own time of the plan filter's staleness checks.
        """
        if self._plan_publisher is None:
            self._plan_publisher = self._session.declare_publisher(
                plan_key(self.fleet, self.vehicle_id), congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.REAL_TIME, express=True)
            self._declared.append(self._plan_publisher)
        with self._changed:
            self._plans.set_own_time(plan_sample_time(record))
            payload = self._sealed(plan_key(self.fleet, self.vehicle_id), record)
        self._plan_publisher.put(payload)

    def latest_plans(self) -> dict[int, Plan | None]:
        """Every neighbour's latest accepted plan (None if none yet, or its token is gone),
        through plans.PlanFilter. Subscribes on first use."""
        with self._changed:
            if self._plan_rings is None:
                self._plan_rings = {j: self._session.declare_subscriber(
                    plan_key(self.fleet, j), zenoh.handlers.RingChannel(STATE_RING_CAPACITY))
                    for j in sorted(self.neighbour_ids)}
                self._declared.extend(self._plan_rings.values())
            for sender_id, ring in self._plan_rings.items():
                if sender_id not in self._alive:
                    self._plans.forget(sender_id)     # a new session restarts its sequence
                sample = self._next_sample(ring)
                if sample is not None:
                    for payload in self._received(sample, ring, plan_key(self.fleet, sender_id), None,
                                                  self._plans.reject):
                        self._plans.offer(sender_id, payload)
            return self._plans.latest()

    def plan_counts(self) -> dict[str, int]:
        """Received plans per plans.PlanDrop and accepted."""
        with self._changed:
            return dict(self._plans.counts)

    def publish_start(self, autopilot_t0_s: float, wall_t0_s: float) -> MissionStart:
        """Announce the mission start (see MissionStart) to the fleet, this bus included."""
        start = MissionStart(self.vehicle_id, autopilot_t0_s, wall_t0_s)
        with self._changed:
            payload = self._sealed(mission_start_key(self.fleet), start.encode())
        self._record_start(payload)
        self._session.put(
            mission_start_key(self.fleet), payload,
            congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME,
        )
        return start

    # -- reading --------------------------------------------------------------------------------

    def latest(self, vehicle_id: int) -> NeighbourState | None:
        """A neighbour's latest accepted state, or None."""
        with self._lock:
            self._read_states()
            return self._filter.latest(vehicle_id)

    def latest_states(self) -> dict[int, NeighbourState | None]:
        """Every neighbour's latest accepted state (None if none yet), read in one go."""
        with self._lock:
            self._read_states()
            return {j: self._filter.latest(j) for j in self.neighbour_ids}

    def alive(self, vehicle_id: int) -> bool:
        """Is the neighbour's liveliness token present?"""
        with self._lock:
            return vehicle_id in self._alive

    def ages(self, now: float | None = None) -> dict[int, float]:
        """Seconds since each neighbour's latest accepted sample (inf if never); ``now`` on the
        bus clock (default: now)."""
        with self._lock:
            self._read_states()
            return self._filter.ages(self._clock() if now is None else now)

    def lost(self, now: float | None = None) -> dict[int, LossReason]:
        """Lost neighbours and why (see lost_neighbours), with this bus' neighbour_timeout_s."""
        with self._lock:
            self._read_states()
            ages = self._filter.ages(self._clock() if now is None else now)
            alive = {j: j in self._alive for j in self.neighbour_ids}
            return lost_neighbours(ages, alive, self.neighbour_timeout_s, self._filter.faulty)

    def counts(self) -> dict[str, int]:
        """Received NeighbourStates per DropReason, ACCEPTED and MISSED, plus ``rejected_starts``."""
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
