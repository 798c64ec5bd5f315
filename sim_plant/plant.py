"""The sim_plant process: N quadcopters, their autopilots and MAVLink endpoints in one paced loop.

One thread, one event loop over non-blocking UDP sockets (selectors). Each iteration is one
attitude-loop period (default 2 ms of plant time):

    wait until wall time catches up with plant time / speed, then handle the datagrams that arrived
    → autopilot step (fail-safes, Eq. 30) on the state at t → k physics steps (RK4, default
    1 × 2 ms) with thrust and torques held → measure at t + dt → send the telemetry that is due.

Telemetry for t + dt leaves as soon as that state is known, before the wait for its wall time,
so a companion's answer arrives during the wait and is applied at t + dt itself.

When the CPU cannot keep up, the loop stops waiting and runs as fast as it can; the achieved
real-time factor is logged every ``status_interval_s`` of wall time.

Mission time and release
------------------------
Vehicles that start in the air (no ground plane, or above it) are frozen: the physics holds
their configured position and velocity until release. The plant releases all vehicles at one
instant, once every vehicle is armed and in OFFBOARD, or on a release command:

    COMMAND_LONG MAV_CMD_USER_1 (31010) with param1 = 1, to any vehicle: release the whole fleet now.

That instant is mission time zero. Companions learn it from NAMED_VALUE_INT name "REL_MS" whose
``value`` is the release instant in the time_boot_ms clock; every vehicle sends it at 10 Hz from
the release on, and on MAV_CMD_REQUEST_MESSAGE with param1 = 252 (NAMED_VALUE_INT), which is
TEMPORARILY_REJECTED before the release. time_boot_ms itself counts from plant start and never
jumps. Mission time = (time_boot_ms − REL_MS) / 1000 s.

Commands handled (COMMAND_LONG or COMMAND_INT, each answered by a COMMAND_ACK addressed to its
sender): COMPONENT_ARM_DISARM, DO_SET_MODE, NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH,
SET_MESSAGE_INTERVAL, GET_MESSAGE_INTERVAL, REQUEST_MESSAGE (AUTOPILOT_VERSION, HOME_POSITION,
any streamed message, REL_MS), REQUEST_AUTOPILOT_CAPABILITIES, USER_1 (release). Anything else:
UNSUPPORTED. Denials, rejected setpoints and the autopilot's notices (takeoff altitude clamps)
go out as STATUSTEXT, as PX4 does, in 50-character chunks (id, chunk_seq) when longer; a
rejection repeated within ``STATUSTEXT_REPEAT_S`` is only counted. TIMESYNC requests are
answered with the plant clock [ns].

Offboard setpoints: SET_ATTITUDE_TARGET, SET_POSITION_TARGET_LOCAL_NED (frames LOCAL_NED and
BODY_NED: velocity and acceleration turned by the heading, position relative to the vehicle)
and SET_POSITION_TARGET_GLOBAL_INT (GLOBAL_INT: altitude AMSL; GLOBAL_RELATIVE_ALT_INT: above
home), see sim_plant.autopilot for the type_mask rules.

Parameters (sim_plant.params): PARAM_REQUEST_LIST, PARAM_REQUEST_READ (by index or name) and
PARAM_SET are answered with PARAM_VALUE; a set takes effect at once on every vehicle and is
announced by every vehicle's PARAM_VALUE. MAVLink FTP requests (MAVProxy's parameter download)
get a NAK (file not found), so the client falls back to the parameter protocol at once.

Counters: SYS_STATUS.errors_comm = frames dropped by the link (malformed, unknown, signing),
errors_count1 = setpoints rejected, errors_count2 = signing failures.

Link impairment (``PlantConfig.link_impairment``, sim_plant.impairment): a vehicle's datagrams
out (downlink) and in (uplink) can be lost, delayed, jittered, reordered, duplicated, or all lost
during an outage. Held datagrams are sent / handled by this loop when due (the wait ends at the
next one); without impairment nothing is held and the loop is unchanged. The loop latency stays
the companion's own: from the sample's departure after its downlink delay to the setpoint's
arrival at the socket before its uplink hold (the injected delays are in plant_summary.json).

With ``log_dir`` set, ``log_dir/plant_<vehicle id>.csv`` (blf_companion.runlog.PLANT_COLUMNS,
true state, ENU/FLU) gets one row per telemetry period from the release (t_s = 0) on.
"""
from __future__ import annotations

import gc
import json
import logging
import math
import selectors
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from blf_companion import frames
from blf_companion.mission import DEFAULT_RATES_HZ
from blf_companion.runlog import PLANT_SUMMARY_FILE, SETPOINT_COLUMNS, CsvLog, setpoint_log_path
from blf_companion.control.attitude import InnerAttitudeLoop
from blf_companion.protocol import AUTOPILOT_PORT_BASE, COMPANION_PORT_BASE, GCS_PORT, TYPEMASK_THRUST_BODY_SET
from sim_plant.autopilot import ACCEPTED, DENIED, AutopilotParams
from sim_plant.dynamics import FleetState, QuadcopterFleet
from sim_plant.fleet_sim import FleetSim
from sim_plant.endpoint import HEADER_LEN, Endpoint, MessageSigning
from sim_plant.impairment import ImpairedLink, Impairment
from sim_plant.params import ParameterStore
from sim_plant.telemetry import (FTP_ERROR_FILE_NOT_FOUND, RELEASE_BURST_INTERVAL_S, RELEASE_BURST_S,
                                 RELEASE_INTERVAL_S, STATE_FRAMES, Home, LocalFrames, MessageBuilder, Snapshot,
                                 StreamSchedule, local_ned)

log = logging.getLogger("sim_plant")
M = mavlink

MAX_LAG_S = 0.1            # behind wall time by more than this: stop trying to catch up
MAX_DATAGRAMS_PER_SERVE = 64   # per vehicle and wake-up, so a flooded vehicle cannot stall the loop
LOG_WINDOW_S = 10.0        # per vehicle, at most LOG_LINES_PER_WINDOW command/rejection lines per
LOG_LINES_PER_WINDOW = 20  # window of wall time, so a flood of bad commands cannot flood the log
_THRUST_BODY = struct.Struct("<3f")
_THRUST_BODY_OFFSET = 39    # SET_ATTITUDE_TARGET extension field thrust_body (MAVLink 2 only)
_SET_ATTITUDE_TARGET_FULL_LEN = _THRUST_BODY_OFFSET + _THRUST_BODY.size
STATUSTEXT_REPEAT_S = 1.0   # the same rejection text at most once per this wall time per vehicle
_GLOBAL_FRAMES_AMSL = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
_GLOBAL_FRAMES_RELATIVE = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)


@dataclass(frozen=True)
class VehicleIdentity:
    """Who vehicle i of the fleet is on MAVLink and in logs."""

    vehicle_id: int
    """id used in logs and file names (the mission's vehicle id)"""
    system_id: int
    """MAVLink system id (the component is always 1, the autopilot)"""
    ekf_origin_offset_m: tuple = (0.0, 0.0, 0.0)
    """where its EKF (LOCAL_POSITION_NED) origin lies [m; ENU world] (telemetry.LocalFrames)"""


@dataclass(frozen=True)
class NetworkConfig:
    """UDP addresses. Vehicle i listens on listen_port_base + i (0: an OS-assigned port) and
    sends to companion_port_base + i and to the GCS port (None: no GCS output)."""

    bind_host: str = "127.0.0.1"
    listen_port_base: int = AUTOPILOT_PORT_BASE
    companion_host: str = "127.0.0.1"
    companion_port_base: int = COMPANION_PORT_BASE
    gcs_host: str = "127.0.0.1"
    gcs_port: int | None = GCS_PORT


@dataclass(frozen=True)
class LinkImpairmentConfig:
    """How sim-plant impairs the vehicles' MAVLink links (sim_plant.impairment's model, per
    datagram, on the UNIX wall clock: latency [s of wall time]). Downlink: what the vehicle sends
    is held and sent when due; uplink: what it receives is held and handled when due."""

    impairment: Impairment = Impairment()
    direction: str = "both"
    """'both', 'uplink' (companion -> autopilot) or 'downlink' (autopilot -> companion)"""
    vehicles: tuple[int, ...] | None = None
    """vehicle ids impaired (None: all)"""
    outages: tuple[tuple[int, float, float], ...] = ()
    """(vehicle id, from, to [s; mission time]): that vehicle's link carries nothing either way
    (as ``autopilot_silent``), switched on and off by the loop on the plant's mission clock"""
    seed: int = 0
    """vehicle i's downlink draws on seed stream (seed, i, 0), its uplink on (seed, i, 1)"""

    def links(self, index: int, vehicle_id: int) -> tuple[ImpairedLink | None, ImpairedLink | None]:
        """(downlink, uplink) of vehicle ``index`` (None: that direction untouched)."""
        outage = any(v == vehicle_id for v, _, _ in self.outages)
        chosen = self.impairment.active and (self.vehicles is None or vehicle_id in self.vehicles)
        if not (chosen or outage):
            return None, None
        impairment = self.impairment if chosen else Impairment()
        down = ImpairedLink(impairment if self.direction != "uplink" else Impairment(),
                            seed=(self.seed << 16) + (index << 1))
        up = ImpairedLink(impairment if self.direction != "downlink" else Impairment(),
                          seed=(self.seed << 16) + (index << 1) + 1)
        return (down if down.impairment.active or outage else None), (up if up.impairment.active or outage else None)


@dataclass(frozen=True)
class PlantConfig:
    """How the plant runs (the vehicles themselves come as a QuadcopterFleet + attitude loop)."""

    physics_hz: float = DEFAULT_RATES_HZ["physics_hz"]
    attitude_hz: float = DEFAULT_RATES_HZ["attitude_hz"]
    telemetry_hz: float = DEFAULT_RATES_HZ["control_hz"]
    speed: float = 1.0
    """plant time per wall time"""
    home: Home = Home()
    autopilot: AutopilotParams = AutopilotParams()
    network: NetworkConfig = NetworkConfig()
    signing_key: bytes | None = field(default=None, repr=False)
    log_dir: Path | None = None
    link_impairment: LinkImpairmentConfig = LinkImpairmentConfig()
    status_interval_s: float = 5.0
    """wall time between status log lines (real-time factor, drop counters)"""

    def __post_init__(self):
        ratio = self.physics_hz / self.attitude_hz
        if not (self.speed > 0 and math.isfinite(self.speed)):
            raise ValueError("speed must be a positive number")
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError("physics_hz must be a whole multiple of attitude_hz")
        if not 0 < self.telemetry_hz <= self.attitude_hz:
            raise ValueError("telemetry_hz must be in (0, attitude_hz]")


class Plant(FleetSim):
    """N simulated vehicles behind N MAVLink endpoints. Build it, then :meth:`run`, then :meth:`close`."""

    def __init__(self, fleet: QuadcopterFleet, attitude_loop: InnerAttitudeLoop,
                 vehicles: Sequence[VehicleIdentity], config: PlantConfig):
        """``fleet`` at its start state and ``attitude_loop`` for the same N vehicles (see
        sim_plant.build); vehicles that start off the ground are frozen until release."""
        super().__init__(fleet, attitude_loop, [v.vehicle_id for v in vehicles], physics_hz=config.physics_hz,
                         attitude_hz=config.attitude_hz, autopilot=config.autopilot, home_alt_m=config.home.alt_m,
                         log_dir=config.log_dir, log_period_s=1.0 / config.telemetry_hz)
        n = self.n
        self.config = config
        self.vehicles = list(vehicles)
        start = fleet.state
        self.schedule = StreamSchedule(n, 1.0 / config.telemetry_hz, 1.0 / config.attitude_hz)
        offsets = [v.ekf_origin_offset_m for v in vehicles]
        self.local_frames = LocalFrames(config.home, offsets) if np.any(offsets) else None
        self.builder = MessageBuilder(config.home, frames.enu_to_ned(start.position), self.local_frames)
        self.endpoints: list[Endpoint] = []
        try:
            for i, vehicle in enumerate(vehicles):
                self.endpoints.append(self._make_endpoint(i, vehicle))
        except OSError:                                     # e.g. a port in use: release the others
            for endpoint in self.endpoints:
                endpoint.close()
            raise
        self.selector = selectors.DefaultSelector()
        for i, endpoint in enumerate(self.endpoints):
            self.selector.register(endpoint.sock, selectors.EVENT_READ, i)
        self._impaired: list[tuple[int, Endpoint]] = []   # the endpoints holding datagrams (none: no cost)
        index = {v.vehicle_id: i for i, v in enumerate(vehicles)}
        for i, (vehicle, endpoint) in enumerate(zip(vehicles, self.endpoints)):
            endpoint.downlink, endpoint.uplink = config.link_impairment.links(i, vehicle.vehicle_id)
            if endpoint.downlink is not None or endpoint.uplink is not None:
                self._impaired.append((i, endpoint))
                log.info("vehicle %d: MAVLink link impaired (downlink %s, uplink %s)", vehicle.vehicle_id,
                         endpoint.downlink.impairment if endpoint.downlink is not None else "untouched",
                         endpoint.uplink.impairment if endpoint.uplink is not None else "untouched")
        self._outages = [(self.endpoints[index[vehicle_id]], start_s, end_s)     # both links exist for these
                         for vehicle_id, start_s, end_s in config.link_impairment.outages]
        self._release_clocks: tuple[float, float] | None = None   # (wall [s; monotonic], process CPU [s])
        self._release_burst_until_s = math.inf   # REL_MS at the burst rate until then [s; plant time]
        self._last_step_wall_s = math.nan                       # wall time of the last step [s; monotonic]
        self.real_time_factor = math.nan                    # over the last status interval
        self._load_permille = 0
        self._warned: set[tuple[int, str]] = set()
        self._statustext_sent: dict[tuple[int, str], float] = {}   # (vehicle, text) -> wall time [s]
        self._statustext_id = 0
        self.parameters = ParameterStore(self.autopilot, self._announce_parameter)
        self._log_budget = [[-math.inf, 0] for _ in range(n)]    # per vehicle: window start, lines
        self._suppressed_lines = 0
        self._heard: set[tuple[int, int, int]] = set()
        self.summary_extra: dict = {}    # more top-level keys for plant_summary.json (cli: launcher_lost)
        self._setpoint_logs: list[CsvLog] = []
        # Per vehicle: (time_boot_ms, wall time) of the last telemetry samples sent, newest last,
        # so a SET_ATTITUDE_TARGET stamped with a sample's time_boot_ms gives the loop latency.
        self._samples_sent = [deque(maxlen=64) for _ in range(n)]   # 64: answers held up to ~1 s still match
        self._arrival_s = math.nan      # [s; UNIX] arrival of the datagram being handled
        self.setpoints_received = np.zeros(n, dtype=int)
        self.setpoints_late = np.zeros(n, dtype=int)
        self._snapshot: Snapshot | None = None
        self._state_payloads = (b"", b"", b"")         # the snapshot's (Snapshot.state_payloads)
        self._handlers = {
            M.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._on_set_attitude_target,
            M.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            M.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            M.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            M.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_position_target_local,
            M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self._on_position_target_global,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            M.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            M.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            M.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: self._on_ftp,
        }
        frozen = int(self.fleet.frozen.sum())
        log.info("%d vehicle(s), %d spawned in flight (frozen until release); physics %g Hz, "
                 "attitude %g Hz, telemetry %g Hz, speed x%g, signing %s",
                 n, frozen, config.physics_hz, config.attitude_hz, config.telemetry_hz, config.speed,
                 "on" if config.signing_key else "off")

    def _make_endpoint(self, i: int, vehicle: VehicleIdentity) -> Endpoint:
        net = self.config.network
        listen = (net.bind_host, net.listen_port_base + i if net.listen_port_base else 0)
        destinations = [(net.companion_host, net.companion_port_base + i)]
        if net.gcs_port:
            destinations.append((net.gcs_host, net.gcs_port))
        signing = MessageSigning(self.config.signing_key) if self.config.signing_key else None
        endpoint = Endpoint(vehicle.system_id, listen, destinations, signing)
        log.info("vehicle %d (sysid %d): listening on %s:%d, sending to %s", vehicle.vehicle_id,
                 vehicle.system_id, *endpoint.listen_address,
                 ", ".join(f"{h}:{p}" for h, p in destinations))
        return endpoint

    # ---- the loop ---------------------------------------------------------------------------
    def run(self, stop: threading.Event, until_s: float | None = None) -> None:
        """Run until ``stop`` is set (or plant time reaches ``until_s``), paced to wall × speed."""
        cfg = self.config
        wall0, sim0 = time.monotonic(), self.t
        status_wall, status_sim, idle = wall0, self.t, 0.0
        gc.freeze()      # start-up's objects never die: keep full collections to microseconds
        self._send_telemetry(self.t, self.measured)
        while not stop.is_set() and (until_s is None or self.t < until_s):
            # Telemetry for plant time t went out as soon as the state at t was known (end of the
            # previous iteration), so the answers to it arrive while we wait for t's wall time and
            # are applied at t itself.
            target = wall0 + (self.t - sim0) / cfg.speed
            now = time.monotonic()
            if now < target:
                idle += self._serve_until(target)
            else:
                self._serve(0.0)
                if now - target > MAX_LAG_S:               # CPU-bound: run as fast as we can
                    wall0, sim0 = now, self.t
            measured = self.step()
            if self._outages and self.release_time_s is not None:
                self._silence_links()
            self._send_notices()
            if self.t >= self._release_burst_until_s:
                self._end_release_burst()
            self._send_telemetry(self.t, measured)
            now = self._last_step_wall_s = time.monotonic()
            if now - status_wall >= cfg.status_interval_s:
                self.real_time_factor = (self.t - status_sim) / (now - status_wall)
                self._load_permille = int(1000 * (1.0 - idle / (now - status_wall)))
                self._log_status()
                status_wall, status_sim, idle = now, self.t, 0.0

    def _serve_until(self, deadline: float) -> float:
        """Handle datagrams until wall time ``deadline``; returns the time spent idle [s]."""
        idle = 0.0
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return idle
            idle += self._serve(remaining)

    def _serve(self, timeout: float) -> float:
        """Sleep ``timeout`` s, then handle every datagram that arrived; returns the time slept.
        Held (impaired) datagrams due are sent and handled first, and the sleep ends when the next
        is due.

        One wake-up per loop period rather than one per datagram: what arrives meanwhile waits in
        the socket, stamped with its kernel arrival time, and is handled before the next step,
        as it would have been on arrival (a COMMAND_ACK may leave up to one period later)."""
        if self._impaired:
            timeout = min(timeout, max(self._serve_held(), 0.0))
        start = time.monotonic()
        if timeout > 0:
            time.sleep(timeout)
        waited = time.monotonic() - start
        endpoints = self.endpoints
        for _ in range(MAX_DATAGRAMS_PER_SERVE):      # a datagram per ready vehicle per round: fair
            ready = self.selector.select(0)
            if not ready:
                break
            for key, _ in ready:
                i = key.data
                self._handle(i, endpoints[i].receive_timed(1))
        return waited

    def _serve_held(self) -> float:
        """Send the held downlink datagrams due and handle the uplink ones; returns the time until
        the next one is due [s] (inf: none held)."""
        now = time.time()
        next_due = math.inf
        for i, endpoint in self._impaired:
            if endpoint.downlink is not None:
                endpoint.send_due(now)
            if endpoint.uplink is not None and endpoint.uplink.next_due <= now:
                self._handle(i, endpoint.held_due(now))
            next_due = min(next_due, endpoint.next_due_s)
        return next_due - time.time()

    def _handle(self, i: int, messages) -> None:
        """Hand vehicle i's received (message, frame, arrival) to their handlers; send the replies."""
        endpoint = self.endpoints[i]
        for message, frame, arrival_s in messages:
            handler = self._handlers.get(message.id)
            if handler is None:
                continue
            self._arrival_s = arrival_s
            try:
                handler(i, message, frame)
            except Exception:      # noqa: BLE001 - one bad message must not stop the fleet
                endpoint.counters.handler_errors += 1
                log.exception("vehicle %d: error handling %s (dropped)", self.vehicles[i].vehicle_id,
                              message.get_type())
        endpoint.flush()

    # ---- release -----------------------------------------------------------------------------
    def release(self, t: float, why: str) -> bool:
        """Unfreeze every vehicle now (mission time zero); every vehicle announces REL_MS."""
        if not super().release(t, why):
            return False
        self._release_clocks = (time.monotonic(), time.process_time())
        self.schedule.set_interval(slice(None), M.MAVLINK_MSG_ID_NAMED_VALUE_INT, RELEASE_BURST_INTERVAL_S * 1e6, t)
        self._release_burst_until_s = t + RELEASE_BURST_S
        self.schedule.send_now(slice(None), M.MAVLINK_MSG_ID_NAMED_VALUE_INT)   # companions start now
        if self.config.log_dir is not None:
            self._setpoint_logs = [CsvLog(setpoint_log_path(self.config.log_dir, v.vehicle_id), SETPOINT_COLUMNS)
                                   for v in self.vehicles]
        return True

    def _silence_links(self) -> None:
        """Each configured outage [s; mission time] silences its vehicle's links while it lasts."""
        mission_t = self.t - self.release_time_s
        for endpoint, start_s, end_s in self._outages:
            silent = start_s <= mission_t < end_s
            if silent != endpoint.downlink.silent:
                endpoint.downlink.silent = endpoint.uplink.silent = silent
                log.info("vehicle sysid %d: MAVLink link %s at mission time %.3f s", endpoint.system_id,
                         "silent" if silent else "back", mission_t)

    # ---- telemetry -----------------------------------------------------------------------------
    def _send_telemetry(self, t: float, measured: FleetState) -> None:
        due = self.schedule.pop_due(t)
        count = np.count_nonzero             # a C call; ndarray.any() goes through Python
        if not count(due):
            return
        rows = self.schedule.row
        time_ms, time_us = round(t * 1000), round(t * 1e6)
        if count(due[self.schedule.state_rows]):
            self._snapshot = Snapshot(measured.position, measured.velocity, measured.euler,
                                      measured.euler_rate, self.config.home, self.local_frames)
            self._state_payloads = self._snapshot.state_payloads(time_ms)
        snapshot = self._snapshot
        (attitude, quaternion, local), (f_att, f_quat, f_local) = self._state_payloads, STATE_FRAMES
        s_att, s_quat, s_local = f_att.payload.size, f_quat.payload.size, f_local.payload.size
        builder, ap = self.builder, self.autopilot
        r_hb, r_sys, r_ext, r_home = (rows[M.MAVLINK_MSG_ID_HEARTBEAT], rows[M.MAVLINK_MSG_ID_SYS_STATUS],
                                      rows[M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE], rows[M.MAVLINK_MSG_ID_HOME_POSITION])
        r_att, r_quat, r_local, r_global, r_gps, r_rel = (
            rows[M.MAVLINK_MSG_ID_ATTITUDE], rows[M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION],
            rows[M.MAVLINK_MSG_ID_LOCAL_POSITION_NED], rows[M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT],
            rows[M.MAVLINK_MSG_ID_GPS_RAW_INT], rows[M.MAVLINK_MSG_ID_NAMED_VALUE_INT])
        release_ms = self.release_ms
        endpoints, samples_sent = self.endpoints, self._samples_sent
        vehicles = np.flatnonzero(np.logical_or.reduce(due, axis=0))      # a ufunc: C, not ndarray.any()
        for i, d in zip(vehicles.tolist(), due[:, vehicles].T.tolist()):
            endpoint = endpoints[i]
            queue, queue_payload = endpoint.queue, endpoint.queue_payload
            if d[r_att]:
                queue_payload(f_att, attitude[i * s_att:(i + 1) * s_att])
                samples_sent[i].append((time_ms, time.time()))
            if d[r_quat]:
                queue_payload(f_quat, quaternion[i * s_quat:(i + 1) * s_quat])
            if d[r_local]:
                queue_payload(f_local, local[i * s_local:(i + 1) * s_local])
            if d[r_global]:
                queue(builder.fill_global_position(i, time_ms, snapshot))
            if d[r_gps]:
                queue(builder.fill_gps_raw(i, time_us, snapshot))
            if d[r_hb]:
                queue(self._heartbeat(i))
            if d[r_ext]:
                queue(builder.fill_extended_sys_state(ap.landed_state(i)))
            if d[r_sys]:
                queue(self._sys_status(i))
            if d[r_home]:
                queue(builder.fill_home_position(i, time_us))
            if d[r_rel] and release_ms is not None:
                queue(builder.fill_release(time_ms, release_ms))
            delay_s = endpoint.flush()
            if d[r_att] and delay_s != 0.0:   # held by the downlink: the sample leaves later, or never
                sent = samples_sent[i]
                if delay_s is None:
                    sent.pop()
                else:
                    sent[-1] = (time_ms, sent[-1][1] + delay_s)

    def _heartbeat(self, i: int):
        mode = self.autopilot.flight_mode(i)
        return self.builder.fill_heartbeat(bool(self.autopilot.armed[i]), mode.custom_mode,
                                           mode.px4_main_sub[0], bool(self.autopilot.failsafe[i]))

    def _sys_status(self, i: int):
        c = self.endpoints[i].counters
        return self.builder.fill_sys_status(self._load_permille, c.dropped,
                                            self.autopilot.rejected_setpoints[i],
                                            c.unsigned + c.bad_signature + c.replayed)

    def _requested_message(self, i: int, msg_id: int) -> tuple[int, list]:
        """MAV_CMD_REQUEST_MESSAGE for message ``msg_id``: (MAV_RESULT, messages to send after the ACK)."""
        t = self.t
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return ACCEPTED, [MessageBuilder.autopilot_version(self.vehicles[i].system_id)]
        if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
            return ACCEPTED, [self.builder.fill_home_position(i, round(t * 1e6))]
        if msg_id == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            return ACCEPTED, [self.builder.gps_global_origin(i, round(t * 1e6))]
        if msg_id == M.MAVLINK_MSG_ID_NAMED_VALUE_INT:
            if self.release_time_s is None:
                return M.MAV_RESULT_TEMPORARILY_REJECTED, []
            return ACCEPTED, [self.builder.fill_release(round(t * 1000), self.release_ms)]
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            return ACCEPTED, [self._heartbeat(i)]
        if msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
            return ACCEPTED, [self._sys_status(i)]
        if msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return ACCEPTED, [self.builder.fill_extended_sys_state(self.autopilot.landed_state(i))]
        if msg_id in self.schedule.row:   # a state stream: it goes out with the next telemetry
            self.schedule.next_due_s[self.schedule.row[msg_id], i] = t
            return ACCEPTED, []
        return M.MAV_RESULT_UNSUPPORTED, []

    # ---- incoming messages ----------------------------------------------------------------------
    def _for_us(self, i: int, target_system: int, target_component: int) -> bool:
        return (target_system in (0, self.vehicles[i].system_id)
                and target_component in (0, M.MAV_COMP_ID_AUTOPILOT1))

    def _on_set_attitude_target(self, i: int, msg, frame: bytes) -> None:
        if not self._for_us(i, msg.target_system, msg.target_component):
            reason = self.autopilot.reject_setpoint(i, "addressed to another system")
        else:
            thrust_body = (0.0, 0.0, 0.0)
            if msg.type_mask & TYPEMASK_THRUST_BODY_SET:
                payload = frame[HEADER_LEN:HEADER_LEN + frame[1]].ljust(_SET_ATTITUDE_TARGET_FULL_LEN, b"\0")
                thrust_body = _THRUST_BODY.unpack_from(payload, _THRUST_BODY_OFFSET)
            reason = self.autopilot.attitude_target(
                i, self.t, msg.type_mask, msg.q, (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate),
                msg.thrust, thrust_body)
            if reason is None:
                self._record_loop_latency(i, msg.time_boot_ms)
        if reason is not None:
            self._reject_notice(i, f"SET_ATTITUDE_TARGET rejected: {reason}")

    def _record_loop_latency(self, i: int, sample_ms: int) -> None:
        """Count a setpoint; if it names a recent telemetry sample, log how long the loop took:
        from that sample's send to the setpoint's arrival at our socket (both UNIX wall time)."""
        self.setpoints_received[i] += 1
        arrival_s = self._arrival_s
        late = False          # a newer sample had gone out before this answer arrived
        for sent_ms, sent_s in reversed(self._samples_sent[i]):       # newest first
            if sent_ms == sample_ms:
                if late:
                    self.setpoints_late[i] += 1
                if self._setpoint_logs and self.release_time_s is not None:
                    self._setpoint_logs[i].write((sample_ms / 1000 - self.release_time_s,
                                                  (arrival_s - sent_s) * 1e3, late))
                return
            late = late or sent_s < arrival_s

    def _on_command_long(self, i: int, msg, frame: bytes) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._on_command(i, msg, msg.command, params)

    def _on_command_int(self, i: int, msg, frame: bytes) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._on_command(i, msg, msg.command, params)

    def _on_command(self, i: int, msg, command: int, params) -> None:
        if not self._for_us(i, msg.target_system, msg.target_component):
            return
        result, reason, replies = self._execute(i, command, params)
        header = msg._header
        queue = self.endpoints[i].queue
        queue(M.MAVLink_command_ack_message(command, result, 0, 0, header.srcSystem, header.srcComponent))
        if result != ACCEPTED:
            self._log_limited(i, logging.DEBUG if result == M.MAV_RESULT_UNSUPPORTED else logging.INFO,
                              "vehicle %d: command %d from %d/%d -> result %d%s", self.vehicles[i].vehicle_id,
                              command, header.srcSystem, header.srcComponent, result,
                              f": {reason}" if reason else "")
            if reason:
                self._queue_statustext(i, M.MAV_SEVERITY_WARNING, reason)
        for reply in replies:          # what the command asked for follows its ACK
            queue(reply)
        self._send_notices()

    def _execute(self, i: int, command: int, p) -> tuple[int, str, list]:
        """Run one command for vehicle i; returns (MAV_RESULT, reason, messages to send after the ACK)."""
        t = self.t
        flight = self.execute(i, command, p)
        if flight is not None:
            return (*flight, [])
        if not math.isfinite(p[0]):
            return DENIED, "param1 must be finite", []
        if command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = self.schedule.set_interval(i, int(p[0]), p[1], t)
            return (ACCEPTED if ok else M.MAV_RESULT_UNSUPPORTED), "", []
        if command == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            if not 0 <= p[0] <= 0xFFFF:
                return DENIED, "message id out of range", []
            interval = self.schedule.interval_us(i, int(p[0]))
            return ACCEPTED, "", [M.MAVLink_message_interval_message(int(p[0]), 0 if interval is None else interval)]
        if command in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            wanted = int(p[0]) if command == M.MAV_CMD_REQUEST_MESSAGE else M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            result, replies = self._requested_message(i, wanted)
            return result, "", replies
        return M.MAV_RESULT_UNSUPPORTED, "", []

    def _on_timesync(self, i: int, msg, frame: bytes) -> None:
        if msg.tc1 == 0:   # a request: answer with our clock [ns]
            self.endpoints[i].queue(M.MAVLink_timesync_message(round(self.t * 1e9), msg.ts1))

    def _on_heartbeat(self, i: int, msg, frame: bytes) -> None:
        key = (i, msg._header.srcSystem, msg._header.srcComponent)
        if key not in self._heard:
            self._heard.add(key)
            self._log_limited(i, logging.INFO, "vehicle %d: heartbeat from system %d component %d",
                              self.vehicles[i].vehicle_id, *key[1:])

    def _on_position_target_local(self, i: int, msg, frame: bytes) -> None:
        """SET_POSITION_TARGET_LOCAL_NED in LOCAL_NED or BODY_NED (PX4's two frames)."""
        ap = self.autopilot
        if not self._for_us(i, msg.target_system, msg.target_component):
            reason = ap.reject_setpoint(i, "addressed to another system")
        elif msg.coordinate_frame == M.MAV_FRAME_LOCAL_NED:
            reason = self._position_target(i, msg, (msg.x, msg.y, msg.z))
        elif msg.coordinate_frame == M.MAV_FRAME_BODY_NED:
            # Heading frame (x forward, y right, z down) around the vehicle: turned by the yaw.
            yaw_ned = math.pi / 2 - ap.euler[i, 2]
            c, s = math.cos(yaw_ned), math.sin(yaw_ned)

            def turn(x, y, z):
                return (c * x - s * y, s * x + c * y, z)
            here = frames.enu_to_ned(ap.position[i])
            offset = turn(msg.x, msg.y, msg.z)
            reason = self._position_target(i, msg, tuple(h + o for h, o in zip(here, offset)),
                                           turn(msg.vx, msg.vy, msg.vz), turn(msg.afx, msg.afy, msg.afz))
        else:
            reason = ap.reject_setpoint(i, f"coordinate frame {msg.coordinate_frame} unsupported")
        if reason is not None:
            self._reject_notice(i, f"SET_POSITION_TARGET_LOCAL_NED rejected: {reason}")

    def _on_position_target_global(self, i: int, msg, frame: bytes) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT: altitude AMSL (GLOBAL[_INT]) or above home (RELATIVE_ALT)."""
        ap = self.autopilot
        if not self._for_us(i, msg.target_system, msg.target_component):
            reason = ap.reject_setpoint(i, "addressed to another system")
        elif msg.coordinate_frame in _GLOBAL_FRAMES_AMSL + _GLOBAL_FRAMES_RELATIVE:
            alt = msg.alt
            if msg.coordinate_frame in _GLOBAL_FRAMES_RELATIVE:
                alt += self.builder.home_alt_mm[i] / 1000.0
            position = tuple(local_ned(msg.lat_int / 1e7, msg.lon_int / 1e7, alt, self.config.home).tolist())
            reason = self._position_target(i, msg, position)
        else:
            reason = ap.reject_setpoint(i, f"coordinate frame {msg.coordinate_frame} unsupported")
        if reason is not None:
            self._reject_notice(i, f"SET_POSITION_TARGET_GLOBAL_INT rejected: {reason}")

    def _position_target(self, i: int, msg, position_ned, velocity_ned=None, acceleration_ned=None) -> str | None:
        """Hand a position target in the local NED frame to the autopilot (ENU there)."""
        velocity_ned = (msg.vx, msg.vy, msg.vz) if velocity_ned is None else velocity_ned
        acceleration_ned = (msg.afx, msg.afy, msg.afz) if acceleration_ned is None else acceleration_ned
        return self.autopilot.position_target(
            i, self.t, msg.type_mask, frames.ned_to_enu_tuple(position_ned), frames.ned_to_enu_tuple(velocity_ned),
            frames.ned_to_enu_tuple(acceleration_ned), math.pi / 2 - msg.yaw, -msg.yaw_rate)

    # ---- parameters -------------------------------------------------------------------------------
    def _on_param_request_list(self, i: int, msg, frame: bytes) -> None:
        if self._for_us(i, msg.target_system, msg.target_component):
            for index in range(len(self.parameters)):
                self._queue_param_value(i, index)

    def _on_param_request_read(self, i: int, msg, frame: bytes) -> None:
        if not self._for_us(i, msg.target_system, msg.target_component):
            return
        index = msg.param_index if msg.param_index >= 0 else self.parameters.index(_param_name(msg.param_id))
        if index is not None and 0 <= index < len(self.parameters):
            self._queue_param_value(i, index)

    def _on_param_set(self, i: int, msg, frame: bytes) -> None:
        if not self._for_us(i, msg.target_system, msg.target_component):
            return
        name = _param_name(msg.param_id)
        index, error = self.parameters.set(name, float(msg.param_value))
        if error:
            self._queue_statustext(i, M.MAV_SEVERITY_WARNING, f"parameter refused: {error}")
            self._log_limited(i, logging.WARNING, "vehicle %d: %s", self.vehicles[i].vehicle_id, error)
            if index is not None:              # the unchanged value tells the client it did not take
                self._queue_param_value(i, index)

    def _announce_parameter(self, name: str, value: float) -> None:
        """A parameter changed: every vehicle says so (they share the settings)."""
        log.info("parameter %s = %g", name, value)
        index = self.parameters.index(name)
        for k, endpoint in enumerate(self.endpoints):
            self._queue_param_value(k, index)
            endpoint.flush()

    def _queue_param_value(self, i: int, index: int) -> None:
        name = self.parameters.name(index)
        self.endpoints[i].queue(MessageBuilder.param_value(name, self.parameters.get(index), len(self.parameters),
                                                           index))

    def _on_ftp(self, i: int, msg, frame: bytes) -> None:
        if self._for_us(i, msg.target_system, msg.target_component):
            header = msg._header
            self.endpoints[i].queue(MessageBuilder.ftp_nak(msg.payload, FTP_ERROR_FILE_NOT_FOUND,
                                                           header.srcSystem, header.srcComponent))

    # ---- operator messages --------------------------------------------------------------------------
    def _queue_statustext(self, i: int, severity: int, text: str) -> None:
        """STATUSTEXT(s) for vehicle i: ``text`` whole, in chunks when longer than 50 characters."""
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        for message in MessageBuilder.statustext(severity, text, self._statustext_id):
            self.endpoints[i].queue(message)

    def _end_release_burst(self) -> None:
        """REL_MS from the burst's rate down to RELEASE_INTERVAL_S (see telemetry.RELEASE_BURST_S)."""
        self.schedule.set_interval(slice(None), M.MAVLINK_MSG_ID_NAMED_VALUE_INT, RELEASE_INTERVAL_S * 1e6, self.t)
        self._release_burst_until_s = math.inf

    def _send_notices(self) -> None:
        """The autopilot's notices out as STATUSTEXT."""
        if not self.autopilot.notices:
            return
        touched = set()
        for i, severity, text in self.autopilot.take_notices():
            self._queue_statustext(i, severity, text)
            touched.add(i)
        for i in touched:
            self.endpoints[i].flush()

    def _reject_notice(self, i: int, text: str) -> None:
        """A rejected setpoint: log ``text`` (a fixed phrase) the first time it happens to vehicle
        i, and tell the operator by STATUSTEXT at most once per STATUSTEXT_REPEAT_S."""
        if (i, text) not in self._warned:
            self._warned.add((i, text))
            self._log_limited(i, logging.WARNING, "vehicle %d: %s (further ones only counted)",
                              self.vehicles[i].vehicle_id, text)
        now = time.monotonic()
        if now - self._statustext_sent.get((i, text), -math.inf) >= STATUSTEXT_REPEAT_S:
            self._statustext_sent[(i, text)] = now
            self._queue_statustext(i, M.MAV_SEVERITY_WARNING, text)

    def _log_limited(self, i: int, level: int, fmt: str, *args) -> None:
        budget = self._log_budget[i]
        now = time.monotonic()
        if now - budget[0] > LOG_WINDOW_S:
            budget[0], budget[1] = now, 0
        budget[1] += 1
        if budget[1] <= LOG_LINES_PER_WINDOW:
            log.log(level, fmt, *args)
        else:
            self._suppressed_lines += 1

    # ---- status and logs --------------------------------------------------------------------------
    def _log_status(self) -> None:
        dropped = {self.vehicles[i].vehicle_id: e.counters.dropped
                   for i, e in enumerate(self.endpoints) if e.counters.dropped}
        rejected = {self.vehicles[i].vehicle_id: int(r)
                    for i, r in enumerate(self.autopilot.rejected_setpoints) if r}
        log.info("t=%.1f s, real-time factor %.2f (target %.2f), loop load %.0f%%, released %s%s%s%s",
                 self.t, self.real_time_factor, self.config.speed, self._load_permille / 10,
                 "no" if self.release_time_s is None else f"at t={self.release_time_s:.3f} s",
                 f", dropped frames by vehicle {dropped}" if dropped else "",
                 f", rejected setpoints by vehicle {rejected}" if rejected else "",
                 f", {self._suppressed_lines} repetitive log lines suppressed" if self._suppressed_lines else "")

    def close(self) -> None:
        """Close sockets and logs (idempotent)."""
        for endpoint in self.endpoints:
            try:
                self.selector.unregister(endpoint.sock)
            except (KeyError, ValueError):
                pass
            endpoint.close()
        for csv_log in self._setpoint_logs + self._csv_logs:
            csv_log.close()                  # before the summary, which counts the rows they lost
        if self.config.log_dir is not None:
            self._write_summary()
        self.shutdown()
        pace = self.pace()
        log.info("stopped at t=%.3f s; since the release: real-time factor %.2f (target %.2f), "
                 "%.2f CPU cores", self.t, pace["real_time_factor"], pace["speed"], pace["cpu_cores"])


    def pace(self) -> dict:
        """How the plant kept time from the release to its last step: ``real_time_factor`` (plant
        seconds per wall second; the target is ``speed``) and ``cpu_cores`` (this process's CPU
        seconds per wall second). NaN before the release."""
        figures = {"speed": self.config.speed, "real_time_factor": math.nan, "cpu_cores": math.nan}
        if self._release_clocks is not None:
            wall0, cpu0 = self._release_clocks
            wall_s = self._last_step_wall_s - wall0
            if wall_s > 0:
                figures["real_time_factor"] = (self.t - self.release_time_s) / wall_s
                figures["cpu_cores"] = (time.process_time() - cpu0) / wall_s
        return figures

    def _write_summary(self) -> None:
        """PLANT_SUMMARY_FILE: pace, per-vehicle link counters, setpoint counts and mode changes
        (the newest MAX_MODE_CHANGES, plant time [s]; with their total), for the fleet report and
        the tests."""
        summary = {"release_time_s": self.release_time_s, "end_time_s": self.t, **self.pace(), "vehicles": {
            str(v.vehicle_id): {"link": self.endpoints[i].counters.as_dict(),
                                "mavlink_bad_packets": self.endpoints[i].counters.dropped,
                                "setpoints_received": int(self.setpoints_received[i]),
                                "setpoints_late": int(self.setpoints_late[i]),
                                "setpoints_rejected": int(self.autopilot.rejected_setpoints[i]),
                                "mode_changes": [{"t_s": t, "from": a, "to": b, "why": why}
                                                 for t, a, b, why in self.autopilot.mode_changes[i]],
                                "mode_changes_total": int(self.autopilot.mode_change_count[i])}
            for i, v in enumerate(self.vehicles)}}
        for i, endpoint in self._impaired:
            summary["vehicles"][str(self.vehicles[i].vehicle_id)]["link_impairment"] = {
                name: link.counters.as_dict() for name, link in (("downlink", endpoint.downlink),
                                                                ("uplink", endpoint.uplink)) if link is not None}
        summary["log_lost"] = {csv_log.path.name: csv_log.rows_lost
                               for csv_log in self._setpoint_logs + self._csv_logs if csv_log.rows_lost}
        summary.update(self.summary_extra)
        path = self.config.log_dir / PLANT_SUMMARY_FILE
        tmp = path.with_suffix(".tmp")
        try:
            self.config.log_dir.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(summary, indent=2, default=float) + "\n")
            tmp.replace(path)
        except OSError as error:            # a full disk: say it, keep the figures in the log
            log.error("cannot write %s (%s); summary: %s", path, error.strerror or error,
                      json.dumps(summary, default=float))



def _param_name(param_id) -> str:
    """PARAM_* param_id (16 bytes, NUL-padded; pymavlink may give str or bytes) as text."""
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return param_id.split("\0", 1)[0]
