"""``blf-companion``'s process: the flight logic of one vehicle (or several) over real MAVLink
and Zenoh, on the wall clocks.

    blf-companion --config MISSION.yaml --vehicle ID [--autopilot-url URL] [--log-dir DIR] ...

The flight itself (phases, control step, fail-safes, logs) is :class:`blf_companion.flight.VehicleFlight`;
this module builds its link (:mod:`blf_companion.link`) and bus (:mod:`blf_companion.bus`) and
runs its event-driven loop: one step per fresh telemetry sample, the phase logic at least every
LOOP_PERIOD_S. ``--vehicle`` repeated flies several vehicles from one process, each exactly as
it would fly alone (:func:`run_several`; meant for SITL fleets too large for a process per
vehicle). The command line is :mod:`blf_companion.companion_cli`.

Run folder (``log_dir``): controller_<id>.csv (runlog.CONTROLLER_COLUMNS), mavlink_<id>.tlog,
companion_<id>.log (the INFO log) and companion_<id>.json (status, events, counters, latency).

Exit status: 0 mission completed or stopped by a signal, 1 the mission failed (fail-safe,
timeout, link lost), 2 bad input (mission file, vehicle id, key, barrier precondition).
"""
from __future__ import annotations

import functools
import gc
import logging
import math
import os
import select
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import zenoh
from pymavlink.dialects.v20 import common as mavlink

from . import assembly
from .bus import BusConfig, NeighbourBus, build_zenoh_config
from .flight import EXIT_FAILED, Answer, Phase, VehicleFlight, serving
from .link import COMPANION_COMPONENT, Link
from .mission import Mission
from .runlog import FlightStatus
from .record_seal import load_fleet_key
from .signing import load_signing_key

log = logging.getLogger("blf_companion.companion_cli")

LOOP_PERIOD_S = 0.02          # the loop wakes at least this often without telemetry [s]


# ---------------------------------------------------------------------------------------------
# Options: the mission's settings for this vehicle, with the command line's overrides
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Options:
    """Everything :func:`run` needs besides the mission (resolved from it and the flags)."""

    autopilot_url: str
    """pymavlink connection string"""
    bus: BusConfig
    """zenoh session settings"""
    log_dir: Path
    """run folder"""
    duration_s: float
    """mission length [s] (mission time at which end_action runs)"""
    signing_key: bytes | None = None
    """MAVLink 2 signing key, None: unsigned"""
    fleet_key: bytes | None = None
    """key authenticating neighbour records (record_seal), None: unauthenticated"""


def resolve_options(mission: Mission, vehicle_id: int, *, autopilot_url: str | None = None,
                    zenoh_listen=None, zenoh_connect=None, zenoh_config: str | None = None,
                    zenoh_mode: str | None = None, log_dir: str | Path | None = None, duration_s: float | None = None,
                    signing_key_file: str | None = None, fleet_key_file: str | None = None,
                    environ=None) -> Options:
    """Options from the mission file, overridden where an argument is given.

    Raises KeyError for an unknown vehicle, SigningKeyError for a bad key.
    """
    vehicle = mission.vehicle(vehicle_id)
    zenoh = vehicle.zenoh
    config_file = zenoh_config if zenoh_config is not None else zenoh.config_file
    bus = BusConfig(listen=tuple(zenoh_listen if zenoh_listen else zenoh.listen),
                    connect=tuple(zenoh_connect if zenoh_connect else zenoh.connect),
                    multicast_scouting=None if config_file else False,
                    zenoh_config_file=config_file, mode=zenoh_mode or zenoh.mode)
    environ = os.environ if environ is None else environ
    key = load_signing_key(signing_key_file or vehicle.signing_key_file, environ)
    fleet_key = load_fleet_key(fleet_key_file or mission.companion.fleet_key_file, environ)
    return Options(
        autopilot_url=autopilot_url or vehicle.autopilot_url,
        bus=bus,
        log_dir=Path(log_dir or mission.companion.log_dir or Path("runs") / mission.fleet),
        duration_s=mission.duration_s if duration_s is None else float(duration_s),
        signing_key=key, fleet_key=fleet_key)


def default_link(mission: Mission, vehicle_id: int, options: Options) -> Link:
    """The MAVLink link of ``vehicle_id``: telemetry at the control rate, tlog in the run folder."""
    vehicle = mission.vehicle(vehicle_id)
    interval_us = 1e6 / mission.rates.control_hz
    return Link(options.autopilot_url, vehicle.mavlink_system_id,
                source_system=vehicle.mavlink_system_id, source_component=COMPANION_COMPONENT,
                signing_key=options.signing_key, tlog_path=options.log_dir / f"mavlink_{vehicle_id}.tlog",
                silence_timeout_s=mission.companion.link_timeout_s, fleet_origin=mission.frame_origin,
                # ATTITUDE rather than ATTITUDE_QUATERNION: its conversion is the cheaper one.
                stream_intervals_us={mavlink.MAVLINK_MSG_ID_ATTITUDE: interval_us,
                                     mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: interval_us,
                                     mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: -1})


def default_bus(mission: Mission, vehicle_id: int, options: Options, session=None) -> NeighbourBus:
    """The zenoh neighbour bus of ``vehicle_id`` (on its own session, or on ``session``)."""
    return NeighbourBus(options.bus, mission.fleet, vehicle_id, mission.neighbours(vehicle_id),
                        neighbour_timeout_s=mission.companion.neighbour_timeout_s,
                        plausibility=assembly.neighbour_plausibility(mission), fleet_key=options.fleet_key,
                        session=session)


# ---------------------------------------------------------------------------------------------
# The process
# ---------------------------------------------------------------------------------------------


def run(mission: Mission, vehicle_id: int, options: Options, *,
        link_factory: Callable[[Mission, int, Options], Link] = default_link,
        bus_factory: Callable[[Mission, int, Options], NeighbourBus] = default_bus,
        stop: threading.Event | None = None) -> int:
    """Fly ``vehicle_id`` of ``mission``; returns the exit status (0, 1 or 2, see module doc).

    The factories build the link and the bus (tests inject their own); ``stop`` ends the
    mission early (hand-over to stop_action).
    """
    flight = _build(mission, vehicle_id, options, link_factory, bus_factory, stop)
    _begin(flight)
    try:
        while flight.phase is not Phase.DONE:
            flight.run_once(LOOP_PERIOD_S)
    except BaseException as error:          # a crash still leaves its logs and reason
        flight.crashed(error)
        raise
    finally:
        flight.close()
    return flight.exit_code


def _begin(flight: VehicleFlight) -> None:
    flight.begin()
    # Start-up's objects (modules, zenoh, pymavlink tables) never die: keep them out of the
    # cyclic collector, so a full collection costs microseconds instead of ~5 ms mid-flight.
    gc.freeze()


def _build(mission, vehicle_id, options, link_factory, bus_factory, stop) -> VehicleFlight:
    """A VehicleFlight on a fresh bus and link (the bus closed again if the link cannot open)."""
    options.log_dir.mkdir(parents=True, exist_ok=True)
    bus = bus_factory(mission, vehicle_id, options)
    try:
        link = link_factory(mission, vehicle_id, options)
    except BaseException:
        bus.close()
        raise
    return VehicleFlight(mission, vehicle_id, link, bus, log_dir=options.log_dir, duration_s=options.duration_s,
                         stop=stop, autopilot_label=options.autopilot_url)


def run_several(mission: Mission, options: dict[int, Options], *,
                link_factory: Callable[[Mission, int, Options], Link] = default_link,
                bus_factory: Callable[[Mission, int, Options], NeighbourBus] | None = None,
                stop: threading.Event | None = None) -> int:
    """Fly the vehicles ``options`` names (id -> Options) from this one process; returns the
    worst exit status.

    For SITL fleets too large for a process per vehicle on one machine: each vehicle still has
    its own VehicleFlight, link, bus, logs and fail-safes, exactly as with :func:`run`; one event
    loop serves them all (a vehicle steps when its telemetry arrives, and runs its phase logic at
    least every LOOP_PERIOD_S; the setpoints of the telemetry in go out before anyone's
    bookkeeping, which then runs a vehicle at a time with a look for new telemetry between two).
    A vehicle whose loop raises is aborted, handed to Hold and closed; the others fly on. Log
    records are tagged with the vehicle being served (:func:`serving`).
    Without a ``bus_factory`` the buses share one zenoh session (the vehicles' Zenoh settings
    must then agree): traffic between vehicles of this process stays in it, and the router
    sees one client.
    """
    stop = stop or threading.Event()
    session = None
    if bus_factory is None:
        configs = {o.bus for o in options.values()}
        if len(configs) != 1:
            raise ValueError("vehicles sharing a process need the same Zenoh settings")
        session = zenoh.open(build_zenoh_config(configs.pop()))
        bus_factory = functools.partial(default_bus, session=session)
    try:
        return _serve_vehicles(mission, options, link_factory, bus_factory, stop)
    finally:
        if session is not None:
            session.close()


def _serve_vehicles(mission, options, link_factory, bus_factory, stop) -> int:
    """run_several's body once the buses' session is settled: build, serve, close."""
    flights: list[VehicleFlight] = []
    try:
        for vehicle_id, vehicle_options in options.items():
            with serving(vehicle_id):
                flights.append(_build(mission, vehicle_id, vehicle_options, link_factory, bus_factory, stop))
                flights[-1].vehicles_in_process = len(options)
    except BaseException:
        for flight in flights:
            flight.bus.close()
            flight.link.close()
        raise
    # One epoll for every link (select.epoll itself, not the selectors module: its Python layer
    # costs a few µs per wake and per event).
    epoll = hasattr(select, "epoll")           # Linux; select.poll elsewhere
    poller = select.epoll() if epoll else select.poll()
    by_fd: dict[int, VehicleFlight] = {}
    tags = {flight: serving(flight.vehicle_id) for flight in flights}   # one log tag per vehicle, reused
    last_run_s: dict[VehicleFlight, float] = {}      # [s; monotonic] each vehicle's last iteration
    for flight in flights:
        poller.register(flight.link.fileno(), select.POLLIN)
        by_fd[flight.link.fileno()] = flight
        last_run_s[flight] = -math.inf
        with serving(flight.vehicle_id):
            _begin(flight)
    active = list(flights)
    sweep_s = -math.inf          # [s; monotonic] when the next vehicle may have gone LOOP_PERIOD_S unserved
    # Answered, not yet recorded (insertion order): the bookkeeping is done one vehicle at a time,
    # and telemetry that arrives meanwhile is answered first.
    unrecorded: dict[VehicleFlight, Answer | None] = {}

    def record(flight: VehicleFlight) -> None:
        """The second half of ``flight``'s iteration; a flight that is done leaves the loop."""
        _guarded(flight, tags[flight], flight.finish_iteration, unrecorded.pop(flight))
        if flight.phase is Phase.DONE:
            poller.unregister(flight.link.fileno())
            del by_fd[flight.link.fileno()]
            with serving(flight.vehicle_id):
                flight.close()
            active.remove(flight)
            del last_run_s[flight]

    try:
        while active:
            # One epoll wait per wake (no wait while bookkeeping is left); every vehicle whose
            # telemetry is in is answered. The vehicles without telemetry are looked for only
            # when one of them can be due (not on every wake: with 50 vehicles a process wakes
            # about 1000 times a second).
            wait_s = 0.0 if unrecorded else max(0.0, min(LOOP_PERIOD_S, sweep_s - time.monotonic()))
            events = poller.poll(wait_s if epoll else wait_s * 1e3)     # select.poll's timeout is in ms
            now = time.monotonic()
            due = [by_fd[fd] for fd, _ in events]
            if now >= sweep_s:
                ready = set(due)
                due += [f for f in active if f not in ready and f not in unrecorded
                        and now - last_run_s[f] >= LOOP_PERIOD_S]
            # Every due vehicle's setpoint first, then one vehicle's bookkeeping (its log row,
            # its state on the bus, its phase logic), then a look for telemetry again: a vehicle
            # whose telemetry comes in does not wait for the others' logs. A vehicle answers
            # again only after its previous answer is recorded.
            for flight in due:
                if flight in unrecorded:
                    record(flight)
                    if flight.phase is Phase.DONE:
                        continue
                last_run_s[flight] = now
                unrecorded[flight] = _guarded(flight, tags[flight], flight.answer_telemetry, 0.0)
            if unrecorded:
                record(next(iter(unrecorded)))
            if now >= sweep_s and last_run_s:
                sweep_s = min(last_run_s.values()) + LOOP_PERIOD_S
    finally:
        if epoll:
            poller.close()
        for flight in active:                   # only on an exception escaping the loop
            with serving(flight.vehicle_id):
                flight.finish(FlightStatus.ABORTED, EXIT_FAILED, "the process stopped")
                flight.close()
    codes = {f.exit_code for f in flights}
    return EXIT_FAILED if EXIT_FAILED in codes else max(codes)   # one failed flight fails the process


def _guarded(flight: VehicleFlight, tag: serving, method: Callable, *args):
    """``method(*args)`` for one vehicle of run_several, its log records tagged by ``tag`` (that
    vehicle's :func:`serving`, made once and entered per call: half the cost of a new one, about
    0.8 µs); if it raises, that vehicle is aborted (crashed) and the others go on. Returns its
    result (None after a failure, and for a vehicle already done)."""
    if flight.phase is Phase.DONE:
        return None
    with tag:
        try:
            return method(*args)
        except Exception as error:              # noqa: BLE001 - this vehicle only
            log.exception("vehicle %d: the flight loop failed", flight.vehicle_id)
            flight.crashed(error)
            return None
