"""The companion's MAVLink 2 link to its autopilot (pymavlink): the real :class:`AutopilotLink`.

Layers, from small to large:

- signing keys and verification: :mod:`blf_companion.signing` (keys never from the command line).
- :class:`Tlog`: the link recorded as a ``.tlog`` (8-byte big-endian UNIX time [µs] + one raw
  frame, both directions), which pymavlink's ``mavlogdump.py`` and MAVProxy read.
- :class:`~blf_companion.interfaces.Command` (one COMMAND_LONG), retried like MAVSDK (0.5 s timeout, 3 tries, the
  ``confirmation`` field counting retransmissions); commands with the same id are sent one at a
  time (a COMMAND_ACK names only the command id).
- :class:`UdpPeerSocket`: the ``udpin`` transport, bound exclusively and answering only its
  autopilot (pymavlink's own UDP server shares its port with any process that asks and streams
  to every address that ever sent it a byte).
- :class:`Link`: transport by URL (MAVSDK's or pymavlink's forms, serial with baud and flow
  control: :mod:`blf_companion.link_urls`), codec (every message it reads but STATUSTEXT, and
  SET_ATTITUDE_TARGET, by :mod:`blf_companion.fast_mavlink`'s precompiled structs; damage,
  split frames and the rest by pymavlink),
  signing, autopilot status from HEARTBEAT, telemetry pairing, setpoints, silence detection.

The hand-over state machine that runs over it is :mod:`blf_companion.offboard`.

Conventions (DESIGN.md §3): MAVLink 2 only, PX4 custom modes (main mode in bits 16-23, sub mode in
bits 24-31). The companion is component MAV_COMP_ID_ONBOARD_COMPUTER (191) of its vehicle's
system (PX4's onboard convention); it only listens to the autopilot (the target system,
component 1) and accepts a COMMAND_ACK only from it and addressed to us (or to 0/0), like MAVSDK.
Every frame conversion goes through :mod:`blf_companion.frames`.

Nothing here blocks: :meth:`Link.poll` waits at most its timeout for data, and commands,
retries, the 1 Hz companion HEARTBEAT and silence detection all advance inside it.
"""
from __future__ import annotations

import collections
import logging
import math
import os
import select
import socket
import struct
import time
from pathlib import Path
from typing import Callable

from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from . import frames
from .fast_mavlink import AttitudeTargetEncoder, FastDecoder, FastMessage
from .link_urls import DEFAULT_SERIAL_BAUD, parse_link_url
from .protocol import REL_MS_NAME, px4_mode, px4_mode_name
from .runlog import FLUSH_INTERVAL_S, FailSoftFile
from .interfaces import AutopilotStatus, Command, CommandResult, LinkCounters, Telemetry
from .signing import MessageSigning, signing_clock_at, signing_clock_now

log = logging.getLogger("blf_companion.link")
M = mavlink

COMMAND_TIMEOUT_S = 0.5      # MAVSDK's default command timeout
COMMAND_TRIES = 3            # sends per command, the first included
HEARTBEAT_INTERVAL_S = 1.0   # the companion's own HEARTBEAT
TIMESYNC_INTERVAL_S = 0.5   # a TIMESYNC request this often (the autopilot clock, delay compensation) [s]
ORIGIN_WAIT_S = 1.0          # GPS_GLOBAL_ORIGIN expected this soon after its request's ACK [s]
AUTOPILOT_COMPONENT = M.MAV_COMP_ID_AUTOPILOT1
COMPANION_COMPONENT = M.MAV_COMP_ID_ONBOARD_COMPUTER
RECEIVE_BUFFER_BYTES = 1 << 22  # udpin socket receive buffer requested [bytes]
_TLOG_STAMP = struct.Struct(">Q")  # a tlog record's UNIX time [µs]
_REL_MS_RAW = REL_MS_NAME.encode()  # the NAMED_VALUE_INT name announcing sim_plant's release

# ---------------------------------------------------------------------------------------------
# Signing key and tlog
# ---------------------------------------------------------------------------------------------


class Tlog:
    """A ``.tlog`` file: per frame, the UNIX time [µs] as a big-endian u64, then the raw frame.

    :meth:`write` only queues a record; :meth:`commit` (the link calls it once per poll) hands
    the queue to the file in one write, so a loop iteration costs one file write, not one per
    frame; the records keep their order. Buffered; flushed when a commit finds the last flush
    ``flush_interval_s`` old (so a crash loses at most that much and one iteration's records)
    and on :meth:`flush` and :meth:`close`. A full disk never raises (runlog.FailSoftFile):
    ``frames_lost`` counts the frames that may not be on disk.
    """

    def __init__(self, path: str | os.PathLike, flush_interval_s: float = FLUSH_INTERVAL_S):
        self.path = Path(path)
        self._file = FailSoftFile(self.path, binary=True, flush_interval_s=flush_interval_s)
        self._queued: list[bytes] = []     # records (stamp + frame) not yet handed to the file
        self._stamp_s, self._stamp = math.nan, b""   # the last stamp packed, and its time [s; UNIX]

    @property
    def frames_lost(self) -> int:
        """Frames that may not be on disk (queued ones included once the file has failed)."""
        return self._file.lost + (len(self._queued) if self._file.error is not None else 0)

    @property
    def error(self) -> str | None:
        """Why the tlog stopped writing; None while it writes."""
        return self._file.error

    def write(self, frame: bytes, unix_time_s: float) -> None:
        """Queue one frame, stamped ``unix_time_s`` [s; UNIX], until the next :meth:`commit`."""
        if unix_time_s != self._stamp_s:    # the frames of one datagram share their stamp
            self._stamp_s, self._stamp = unix_time_s, _TLOG_STAMP.pack(int(unix_time_s * 1e6))
        self._queued.append(self._stamp + frame)

    def commit(self) -> None:
        """Hand the queued records to the file, in order, as one write."""
        queued = self._queued
        if queued:
            self._file.write(b"".join(queued), items=len(queued))
            queued.clear()

    def flush(self) -> None:
        """Hand queued and buffered frames to the OS now (a disk that refuses them sets ``error``)."""
        self.commit()
        self._file.flush()

    def close(self) -> None:
        self.commit()
        self._file.close()


# ---------------------------------------------------------------------------------------------
# The udpin transport
# ---------------------------------------------------------------------------------------------


class UdpPeerSocket:
    """A ``udpin:HOST:PORT`` transport that only its autopilot can use.

    - Bound without SO_REUSEADDR: while it is open no other process can bind the port (a second
      instance fails with EADDRINUSE instead of silently taking the vehicle's telemetry).
    - One peer: until :meth:`lock_to_last_sender` (the Link calls it at the autopilot's first
      valid HEARTBEAT: with signing on, a verified one) every datagram is read and nothing is
      sent; afterwards datagrams from any other address are dropped unparsed and counted in
      ``counters.other_address``, and everything is sent to the peer alone.
    - Only while the autopilot is lost (silent past the link timeout; :meth:`unlock`) are other
      senders read again, so that an autopilot restarted on another port is found at its next
      valid HEARTBEAT; replies still go to the old peer until then. (Unsigned, a rogue sender
      could win that race; with signing it cannot produce a valid heartbeat.)
    """

    def __init__(self, host: str, port: int, counters: LinkCounters):
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        # Room for bursts (a flood of junk must not push the autopilot's telemetry out of a full
        # buffer before the next poll drains it); the kernel caps it at net.core.rmem_max.
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        try:
            self.sock.bind((host, port))
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        self.fd = self.sock.fileno()
        self.counters = counters
        self.peer: tuple | None = None
        """the autopilot's address, once locked"""
        self.locked = False
        self.last_sender: tuple | None = None
        """sender of the latest datagram returned"""

    def recv(self, size: int) -> bytes:
        """The next datagram from the peer (before the lock: from anyone), b"" if none waits."""
        while True:
            try:
                data, address = self.sock.recvfrom(size)
            except BlockingIOError:
                return b""
            if address == self.peer or not self.locked:
                self.last_sender = address
                return data
            self.counters.other_address += 1

    def lock_to_last_sender(self) -> None:
        """Accept (and answer) only the sender of the latest datagram read from now on."""
        if self.last_sender is not None and not self.locked:
            self.peer, self.locked = self.last_sender, True
            log.info("MAVLink peer locked to %s:%d; other senders are dropped", *self.peer[:2])

    def unlock(self) -> None:
        """The autopilot is lost: read other senders again until the next lock."""
        self.locked = False

    def write(self, frame: bytes) -> None:
        if self.peer is not None:
            self.sock.sendto(frame, self.peer)

    def close(self) -> None:
        self.sock.close()


class RoundTripMeter:
    """The MAVLink round trip from TIMESYNC (for the delay compensation, control/delay.py).

    A request carries ts1 = our time [ns; ``time.perf_counter``]; the autopilot answers it with its
    own clock in tc1 and our ts1 echoed, so rtt = now − ts1 on our clock alone (a simulated
    autopilot's clock may run slower than ours under load: its offset is not needed). The
    estimate is the median of the last ``window`` round trips; answers to requests we did not
    send, or slower than ``max_rtt_s``, are ignored.
    """

    def __init__(self, window: int = 8, max_rtt_s: float = 1.0):
        self.max_rtt_s = max_rtt_s
        self._rtts: collections.deque = collections.deque(maxlen=window)   # [s]
        self._pending: collections.deque = collections.deque(maxlen=16)    # ts1 sent [ns]
        self.round_trip_s: float | None = None
        """None until an answer came [s]"""

    def request(self, now_s: float) -> int:
        """The ts1 [ns] of a request sent at ``now_s`` [s; perf_counter]."""
        ts1 = int(now_s * 1e9)
        self._pending.append(ts1)
        return ts1

    def answer(self, ts1_ns: int, now_s: float) -> None:
        """An answer (tc1 != 0) echoing ``ts1_ns``, received at ``now_s``."""
        if ts1_ns not in self._pending:
            return
        self._pending.remove(ts1_ns)
        rtt = now_s - ts1_ns * 1e-9
        if 0.0 <= rtt <= self.max_rtt_s:
            self._rtts.append(rtt)
            ordered = sorted(self._rtts)
            self.round_trip_s = ordered[len(ordered) // 2]


def open_transport(url: str, counters: LinkCounters, *, source_system: int, source_component: int):
    """Open the autopilot connection named by ``url`` (MAVSDK's or pymavlink's forms,
    :mod:`blf_companion.link_urls`): ``udpin`` as a :class:`UdpPeerSocket` (its drops counted in
    ``counters``), a serial port at its baud rate (RTS/CTS when asked), other UDP or TCP sockets
    through pymavlink. Raises ValueError for a malformed URL, OSError when it cannot be opened
    (e.g. the port is taken)."""
    target = parse_link_url(url)
    if target.kind == "udpin":
        host, _, port = target.device[len("udpin:"):].rpartition(":")
        return UdpPeerSocket(host.strip("[]") or "0.0.0.0", int(port), counters)
    transport = mavutil.mavlink_connection(target.device, baud=target.baud or DEFAULT_SERIAL_BAUD,
                                           source_system=source_system, source_component=source_component)
    if target.flow_control:
        transport.set_rtscts(True)
    return transport


# ---------------------------------------------------------------------------------------------
# The link
# ---------------------------------------------------------------------------------------------


class Link:
    """The companion's MAVLink 2 connection to one autopilot (system ``target_system``, comp 1).

    ``url`` is a link URL in MAVSDK's or pymavlink's form (``serial:///dev/ttyAMA0:921600``,
    ``udpin://0.0.0.0:14540``, ``tcpout://host:port``, ``udpin:127.0.0.1:14540``,
    ``/dev/ttyACM0,921600``; :mod:`blf_companion.link_urls`); tests may pass ``transport`` (anything with
    ``recv(n)``, ``write(bytes)``, ``fd`` and ``close()``) instead. ``clock`` (monotonic seconds)
    drives every timeout; tests inject a fake one and poll with timeout 0.

    Telemetry: a :class:`Telemetry` is emitted once both an attitude (ATTITUDE, or
    ATTITUDE_QUATERNION) and a LOCAL_POSITION_NED have arrived since the last one; its time is
    the later time_boot_ms.
    With ``fleet_origin`` (the mission's frame.origin), positions, velocities and yaw are
    converted from the autopilot's local frame into the fleet's (frames.FrameChange) and the yaw
    of setpoints back; the autopilot's EKF origin comes from GPS_GLOBAL_ORIGIN (or, failing that,
    HOME_POSITION's geodetic and local positions, when GPS_GLOBAL_ORIGIN is refused or has not
    come ORIGIN_WAIT_S after its ACK), both requested on connect. Until it is known
    no Telemetry is emitted (``awaiting_origin``): a vehicle never flies in an unknown frame.
    ``connected`` turns False when nothing arrives from the autopilot for ``silence_timeout_s``
    and True again on its next HEARTBEAT; the configured stream rates are (re)sent on every
    connect.
    """

    def __init__(self, url: str | None, target_system: int, *, source_system: int,
                 source_component: int = COMPANION_COMPONENT, signing_key: bytes | None = None,
                 tlog_path: str | os.PathLike | None = None, silence_timeout_s: float = 1.0,
                 stream_intervals_us: dict[int, float] | None = None,
                 fleet_origin: frames.Geodetic | None = None,
                 clock: Callable[[], float] = time.monotonic, transport=None):
        self.url = url
        self.target_system = target_system
        self.source_system, self.source_component = source_system, source_component
        self.silence_timeout_s = silence_timeout_s
        self.stream_intervals_us = dict(stream_intervals_us or {})
        self._clock = clock
        self.counters = LinkCounters()
        self._transport = transport if transport is not None else open_transport(
            url, self.counters, source_system=source_system, source_component=source_component)
        self._tx = M.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._rx = M.MAVLink(None)           # decoder only: signatures are checked below
        self._rx.robust_parsing = True
        # The step's telemetry is decoded by precompiled structs (fast_mavlink); the rest by _rx.
        self._decoder = FastDecoder(self._rx, [
            FastMessage(M.MAVLink_attitude_message, ("time_boot_ms", "roll", "pitch", "yaw"), self._on_attitude),
            FastMessage(M.MAVLink_attitude_quaternion_message, ("time_boot_ms", "q1", "q2", "q3", "q4"),
                        self._on_attitude),
            FastMessage(M.MAVLink_local_position_ned_message, ("time_boot_ms", "x", "y", "z", "vx", "vy", "vz"),
                        self._on_local_position),
            FastMessage(M.MAVLink_global_position_int_message, ("alt",), self._on_global_position),
            FastMessage(M.MAVLink_extended_sys_state_message, ("landed_state",), self._on_extended_sys_state),
            FastMessage(M.MAVLink_gps_raw_int_message, (), None),       # streamed, not read
            FastMessage(M.MAVLink_sys_status_message, (), None),
            # The slower messages too, so that pymavlink's parser sees only damage and the rare rest.
            FastMessage(M.MAVLink_heartbeat_message, ("base_mode", "custom_mode", "system_status"),
                        self._on_heartbeat),
            FastMessage(M.MAVLink_named_value_int_message, ("name", "value"), self._on_named_value_int),
            FastMessage(M.MAVLink_timesync_message, ("tc1", "ts1"), self._on_timesync),
            FastMessage(M.MAVLink_command_ack_message, ("command", "result", "target_system", "target_component"),
                        self._on_command_ack),
            FastMessage(M.MAVLink_gps_global_origin_message, ("latitude", "longitude", "altitude"),
                        self._on_gps_global_origin),
            FastMessage(M.MAVLink_home_position_message, ("latitude", "longitude", "altitude", "x", "y", "z"),
                        self._on_home_position),
        ])
        self._encoder = AttitudeTargetEncoder(self._tx)
        self.signing = MessageSigning(signing_key) if signing_key is not None else None
        if self.signing is not None:
            self.signing.configure_sender(self._tx)
        self.tlog = Tlog(tlog_path) if tlog_path is not None else None
        self.status = AutopilotStatus()
        self.connected = False
        self.connects = 0
        """times the link was (re-)established"""
        self.release_ms: int | None = None
        """sim_plant's release instant (mission time zero) in time_boot_ms, once announced"""
        self.latest: Telemetry | None = None
        """the newest complete sample"""
        self.last_heard_s = -math.inf
        """[s; link clock] last frame from the autopilot"""
        self.fleet_origin = fleet_origin
        """the fleet frame's origin; None: positions stay in the autopilot's local frame"""
        self.ekf_origin: frames.Geodetic | None = None
        """the autopilot's EKF (LOCAL_POSITION_NED) origin, once reported"""
        self.ekf_origin_source: str | None = None
        """the message it came from: GPS_GLOBAL_ORIGIN, or HOME_POSITION (the fallback)"""
        self._to_fleet: frames.FrameChange | None = None   # local ENU -> fleet ENU, once known
        self._origin_request: Command | None = None        # REQUEST_MESSAGE GPS_GLOBAL_ORIGIN
        self._origin_from_home: frames.Geodetic | None = None   # the fallback, from HOME_POSITION
        self._attitude: tuple | None = None   # (time_boot_ms, NED/FRD Euler (3) or quaternion (4)) as decoded
        self._position: tuple | None = None   # (time_boot_ms, x, y, z, vx, vy, vz) [ms; m, m/s NED] as decoded
        self._commands: dict[int, collections.deque[Command]] = collections.defaultdict(collections.deque)
        self._next_heartbeat_s = -math.inf
        self._next_timesync_s = -math.inf
        self.round_trips = RoundTripMeter()
        """TIMESYNC's round trip (round_trip_s)"""
        self._boot_s = clock()
        log.info("MAVLink link %s to system %d (we are %d/%d), signing %s%s", url or "(injected)",
                 target_system, source_system, source_component,
                 "on" if self.signing else "off", f", tlog {tlog_path}" if tlog_path else "")

    # ---- receiving ----------------------------------------------------------------------------
    def fileno(self) -> int:
        return self._transport.fd

    def poll(self, timeout_s: float = 0.0) -> Telemetry | None:
        """Wait up to ``timeout_s`` for data, handle everything pending, run timers.

        Returns the newest Telemetry completed during this call, or None.
        """
        sample = None
        if timeout_s > 0:
            select.select([self._transport.fd], [], [], timeout_s)
        transport, decoder, admit = self._transport, self._decoder, self._admit
        while True:
            try:
                data = transport.recv(65535)
            except OSError as error:           # e.g. ECONNREFUSED surfacing from an ICMP error
                log.debug("receive: %s", error)
                data = b""
            if not data:
                break
            # One reading of each clock per datagram, shared by its frames.
            received_s, heard_s, unix_s = time.perf_counter(), self._clock(), time.time()
            signing_now = signing_clock_at(unix_s) if self.signing is not None else 0
            for item in decoder.parse(data):
                if type(item) is tuple:        # FastDecoder's: (FastMessage, frame, system, component, values)
                    fast, frame, system, component, values = item
                    completed = (fast.handler(values, received_s)
                                 if admit(frame, system, component, heard_s, unix_s, signing_now)
                                 and fast.handler is not None else None)
                else:
                    completed = self._handle(item, received_s, heard_s, unix_s, signing_now)
                if completed is not None:
                    sample = completed
        self._run_timers()
        if self.tlog is not None:
            self.tlog.commit()
        return sample

    def _admit(self, frame: bytes, src_system: int, src_component: int, heard_s: float, unix_s: float,
               signing_now: int) -> bool:
        """Signature (with signing on; ``signing_now`` our signing clock [10 µs]) and source
        checks of one MAVLink 2 frame, counted; an admitted frame refreshes the link's liveness
        (``heard_s`` [s; link clock]) and goes into the tlog (stamped ``unix_s`` [s; UNIX])."""
        counters = self.counters
        if self.signing is not None:
            failure = self.signing.verify(frame, src_system, src_component, signing_now)
            if failure is not None:
                setattr(counters, failure, getattr(counters, failure) + 1)
                return False
        if src_system != self.target_system or src_component != AUTOPILOT_COMPONENT:
            counters.other_source += 1
            return False
        counters.accepted += 1
        self.last_heard_s = heard_s
        if self.tlog is not None:
            self.tlog.write(frame, unix_s)
        return True

    def _handle(self, message, received_s: float, heard_s: float, unix_s: float,
                signing_now: int) -> Telemetry | None:
        """A message pymavlink decoded (or could not: BAD_DATA); the clocks as for :meth:`_admit`."""
        counters = self.counters
        if message.get_type() == "BAD_DATA":
            counters.bad_data += 1
            return None
        frame = bytes(message.get_msgbuf())
        if frame[0] != M.PROTOCOL_MARKER_V2:
            counters.mavlink1 += 1
            return None
        header = message._header
        if not self._admit(frame, header.srcSystem, header.srcComponent, heard_s, unix_s, signing_now):
            return None
        msg_id = message.get_msgId()      # not .id: STATUSTEXT has a field of that name
        fast = self._decoder.messages.get(msg_id)
        if fast is not None:
            return fast.handler(fast.values_of(message), received_s) if fast.handler is not None else None
        if msg_id == M.MAVLINK_MSG_ID_STATUSTEXT:
            log.info("autopilot says: %s", message.text)
        return None

    # Handlers of the FastDecoder's messages: ``values`` in the order their FastMessage names.
    def _on_attitude(self, values: tuple, received_s: float) -> Telemetry | None:
        """ATTITUDE (time_boot_ms, roll, pitch, yaw) or ATTITUDE_QUATERNION (time_boot_ms, q1..q4)."""
        self._attitude = values
        return self._complete(received_s)

    def _on_local_position(self, values: tuple, received_s: float) -> Telemetry | None:
        """LOCAL_POSITION_NED (time_boot_ms, x, y, z, vx, vy, vz) [ms; m, m/s NED]."""
        self._position = values
        return self._complete(received_s)

    def _on_named_value_int(self, values: tuple, received_s: float) -> None:
        """NAMED_VALUE_INT (name [bytes, NULs stripped], value): sim_plant's release instant."""
        name, value = values
        # pymavlink's ``name`` is the raw name cut at its first NUL, decoded (non-ASCII replaced).
        if name.split(b"\0", 1)[0] == _REL_MS_RAW and self.release_ms != value:
            self.release_ms = int(value)
            log.info("autopilot release (mission time zero) at time_boot_ms %d", self.release_ms)

    def _on_timesync(self, values: tuple, received_s: float) -> None:
        """TIMESYNC (tc1, ts1) [ns]: an answer (tc1 != 0) to our request; the autopilot's own
        requests are not answered."""
        if values[0] != 0:
            self.round_trips.answer(values[1], received_s)

    def _on_gps_global_origin(self, values: tuple, received_s: float) -> None:
        """GPS_GLOBAL_ORIGIN (latitude, longitude [1e-7 deg], altitude [mm AMSL])."""
        if self.fleet_origin is not None:
            self._set_ekf_origin(frames.Geodetic(values[0] * 1e-7, values[1] * 1e-7, values[2] * 1e-3),
                                 "GPS_GLOBAL_ORIGIN")

    def _on_home_position(self, values: tuple, received_s: float) -> None:
        """HOME_POSITION (latitude, longitude [1e-7 deg], altitude [mm AMSL], x, y, z [m; local NED])."""
        if self.fleet_origin is not None and self.ekf_origin is None:
            home = frames.Geodetic(values[0] * 1e-7, values[1] * 1e-7, values[2] * 1e-3)
            self._origin_from_home = frames.ekf_origin_from_home(home, values[3:6])

    def _on_global_position(self, values: tuple, received_s: float) -> None:
        """GLOBAL_POSITION_INT (alt,) [mm AMSL]."""
        self.status.altitude_amsl_m = values[0] / 1000.0

    def _on_extended_sys_state(self, values: tuple, received_s: float) -> None:
        """EXTENDED_SYS_STATE (landed_state,)."""
        self.status.landed_state = values[0]

    @property
    def awaiting_origin(self) -> bool:
        """A fleet frame is configured but the autopilot's EKF origin is not known yet."""
        return self.fleet_origin is not None and self._to_fleet is None

    def ekf_origin_summary(self) -> dict | None:
        """The EKF origin the link converts from (companion_<id>.json): the message it came from,
        its geodetic position (frames.Geodetic's lat_deg, lon_deg, alt_m) and where it lies in the
        fleet frame [m; ENU]; None while it is not known (or no fleet frame is configured)."""
        if self.ekf_origin is None:
            return None
        return {"source": self.ekf_origin_source, "lat_deg": self.ekf_origin.lat_deg,
                "lon_deg": self.ekf_origin.lon_deg, "alt_m": self.ekf_origin.alt_m,
                "in_fleet_frame_m": [float(c) for c in self._to_fleet.offset_m]}

    def _set_ekf_origin(self, origin: frames.Geodetic, source: str) -> None:
        """The first origin reported is used for the whole flight (a moved origin would move
        every position; it is logged, not applied)."""
        if self.ekf_origin is None:
            self.ekf_origin, self.ekf_origin_source = origin, source
            self._to_fleet = frames.FrameChange(origin, self.fleet_origin)
            log.info("EKF origin from %s: %.7f deg, %.7f deg, %.3f m; in the fleet frame at %s m", source,
                     *origin, [round(c, 3) for c in self._to_fleet.offset_m])
        elif max(abs(c) for c in frames.geodetic_to_enu(origin, self.ekf_origin)) > 0.01:
            log.warning("autopilot reports another EKF origin (%s: %.7f, %.7f, %.3f); keeping %s",
                        source, *origin, self.ekf_origin)

    def _complete(self, received_s: float) -> Telemetry | None:
        attitude, position = self._attitude, self._position
        if attitude is None or position is None:
            return None
        self._attitude = self._position = None
        euler = (frames.euler_ned_frd_to_euler_enu_flu_tuple(attitude[1:]) if len(attitude) == 4
                 else frames.quat_ned_frd_to_euler_enu_flu_tuple(attitude[1:]))
        position_m, velocity_mps = frames.ned_to_enu_tuple(position[1:4]), frames.ned_to_enu_tuple(position[4:7])
        if self.fleet_origin is not None:
            to_fleet = self._to_fleet
            if to_fleet is None:
                return None          # never a position in an unknown frame
            position_m, velocity_mps = to_fleet.position(position_m), to_fleet.vector(velocity_mps)
            euler = (euler[0], euler[1], to_fleet.yaw(euler[2]))
        sample = Telemetry(
            time_s=max(attitude[0], position[0]) / 1000.0, position_m=position_m,
            velocity_mps=velocity_mps, euler_rad=euler, received_s=received_s)
        self.latest = sample
        return sample

    def _on_heartbeat(self, values: tuple, received_s: float) -> None:
        """HEARTBEAT (base_mode, custom_mode, system_status): the autopilot's status; the link
        (re-)established on the first one after silence."""
        base_mode, custom_mode, system_status = values
        status = self.status
        armed = bool(base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        main, sub = px4_mode(custom_mode)
        if (armed, main, sub) != (status.armed, status.main_mode, status.sub_mode) or not status.heartbeats:
            log.info("autopilot: %s, mode %s", "armed" if armed else "disarmed", px4_mode_name(main, sub))
        status.armed, status.main_mode, status.sub_mode = armed, main, sub
        status.system_status = system_status
        status.heartbeats += 1
        if not self.connected:
            lock = getattr(self._transport, "lock_to_last_sender", None)
            if lock is not None:
                lock()
            self.connected = True
            self.connects += 1
            log.info("autopilot system %d %s (heartbeat)", self.target_system,
                     "connected" if self.connects == 1 else "is back: link re-established")
            for msg_id, interval_us in self.stream_intervals_us.items():
                self.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us,
                             label=f"stream {M.mavlink_map[msg_id].msgname} every {interval_us:g} us"
                             if msg_id in M.mavlink_map else f"stream {msg_id}")
            if self.awaiting_origin:
                self._origin_request = self.request_message(M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
                                                            "request GPS_GLOBAL_ORIGIN")
                self.request_message(M.MAVLINK_MSG_ID_HOME_POSITION, "request HOME_POSITION")

    def _on_command_ack(self, values: tuple, received_s: float) -> None:
        """COMMAND_ACK (command, result, target_system, target_component): only one addressed to
        us (or to 0/0) settles the oldest command in flight with that id."""
        command_id, result, target_system, target_component = values
        if (target_system, target_component) not in ((self.source_system, self.source_component), (0, 0)):
            return
        queue = self._commands.get(command_id)
        if not queue:
            return
        command = queue[0]
        if result == M.MAV_RESULT_IN_PROGRESS:
            command.deadline_s = self._clock() + COMMAND_TIMEOUT_S
            return
        command.mav_result = result
        self._finish(command, CommandResult.ACCEPTED if result == M.MAV_RESULT_ACCEPTED
                     else CommandResult.REJECTED)

    # ---- timers -------------------------------------------------------------------------------
    def _run_timers(self) -> None:
        now = self._clock()
        request = self._origin_request
        if (self.awaiting_origin and self._origin_from_home is not None and request is not None and request.done
                and (not request.accepted or now - request.done_at_s > ORIGIN_WAIT_S)):
            # No GPS_GLOBAL_ORIGIN (refused, or lost after its ACK): the origin HOME_POSITION implies.
            self._set_ekf_origin(self._origin_from_home, "HOME_POSITION")
        if self.connected and now - self.last_heard_s > self.silence_timeout_s:
            self.connected = False
            unlock = getattr(self._transport, "unlock", None)
            if unlock is not None:
                unlock()
            self._attitude = self._position = None
            log.warning("autopilot silent for %.1f s: link lost, setpoint stream stopped; "
                        "waiting for its heartbeat", now - self.last_heard_s)
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + HEARTBEAT_INTERVAL_S
            self.send(M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID,
                                                  0, 0, M.MAV_STATE_ACTIVE, 3))
        if self.connected and now >= self._next_timesync_s:
            self._next_timesync_s = now + TIMESYNC_INTERVAL_S
            self.send(M.MAVLink_timesync_message(0, self.round_trips.request(time.perf_counter())))
        for queue in list(self._commands.values()) if self._commands else ():
            command = queue[0]
            if command.sends == 0 or now >= command.deadline_s:
                if command.sends >= COMMAND_TRIES:
                    self._finish(command, CommandResult.TIMEOUT)
                else:
                    self._send_command(command, now)

    # ---- commands -----------------------------------------------------------------------------
    def command(self, command_id: int, *params: float, label: str | None = None) -> Command:
        """Queue a COMMAND_LONG to the autopilot; it is sent at once unless one with the same
        id is in flight. Returns the Command to watch."""
        padded = tuple(float(p) for p in params) + (0.0,) * (7 - len(params))
        command = Command(command_id, padded, label or f"command {command_id}")
        queue = self._commands[command_id]
        queue.append(command)
        if len(queue) == 1:
            self._send_command(command, self._clock())
        return command

    def _send_command(self, command: Command, now: float) -> None:
        if command.sends == 0:
            command.sent_at_s = now
        else:
            log.info("%s: no COMMAND_ACK within %.1f s, retrying (%d/%d)", command.label,
                     COMMAND_TIMEOUT_S, command.sends + 1, COMMAND_TRIES)
        self.send(M.MAVLink_command_long_message(self.target_system, AUTOPILOT_COMPONENT,
                                                 command.command, command.sends, *command.params))
        command.sends += 1
        command.deadline_s = now + COMMAND_TIMEOUT_S

    def _finish(self, command: Command, result: CommandResult) -> None:
        command.result, command.done_at_s = result, self._clock()
        queue = self._commands[command.command]
        queue.popleft()
        if not queue:
            del self._commands[command.command]    # only ids with a command in flight stay
        level = logging.INFO if result is CommandResult.ACCEPTED else logging.WARNING
        log.log(level, "%s: %s%s", command.label, result.value,
                f" (MAV_RESULT {command.mav_result})" if result is CommandResult.REJECTED else "")
        if queue:
            self._send_command(queue[0], self._clock())

    def set_mode(self, main: int, sub: int = 0, label: str | None = None) -> Command:
        """MAV_CMD_DO_SET_MODE with a PX4 custom mode."""
        return self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub,
                            label=label or f"mode {px4_mode_name(main, sub)}")

    def request_message(self, msg_id: int, label: str | None = None) -> Command:
        """MAV_CMD_REQUEST_MESSAGE: ask for one message now."""
        return self.command(M.MAV_CMD_REQUEST_MESSAGE, msg_id, label=label or f"request message {msg_id}")

    # ---- sending ------------------------------------------------------------------------------
    @property
    def round_trip_s(self) -> float | None:
        """The link's round trip [s] (TIMESYNC, median of the last answers; None: none yet)."""
        return self.round_trips.round_trip_s

    def send(self, message) -> None:
        """Pack (sign, with signing on) and send one message to the autopilot; record it."""
        self._advance_signing_clock()
        self._write(message.pack(self._tx))

    def _advance_signing_clock(self) -> None:
        """Keep the signing timestamp at or above the wall clock (see sim_plant.endpoint)."""
        if self.signing is not None:
            signing = self._tx.signing
            signing.timestamp = max(signing.timestamp, signing_clock_now())

    def _write(self, frame: bytes) -> None:
        """Send one packed frame (the sequence number advances) and record it."""
        tx = self._tx
        tx.seq = (tx.seq + 1) & 0xFF
        try:
            self._transport.write(frame)
        except OSError as error:
            log.debug("send: %s", error)
        if self.tlog is not None:
            self.tlog.write(frame, time.time())

    def send_attitude_target(self, euler_rad, body_rate_flu_rad_s, thrust_norm: float,
                             sample_time_s: float | None = None) -> None:
        """SET_ATTITUDE_TARGET: attitude (roll, pitch, yaw) [rad; ZYX, ENU/FLU], body-rate
        feed-forward [rad/s; FLU body], normalised thrust [0..1]; all fields used (type_mask 0).

        ``sample_time_s``: the autopilot-clock time of the telemetry sample the setpoint answers;
        it goes into time_boot_ms so the autopilot side can measure the loop latency (sim_plant
        does; PX4 ignores the field).  None: this link's own clock.
        """
        stamp_s = self._clock() - self._boot_s if sample_time_s is None else sample_time_s
        if self._to_fleet is not None:     # the setpoint's yaw back into the autopilot's frame
            euler_rad = (euler_rad[0], euler_rad[1], euler_rad[2] - self._to_fleet.yaw_offset_rad)
        self._advance_signing_clock()
        self._write(self._encoder.pack(
            int(round(stamp_s * 1000)) & 0xFFFFFFFF, self.target_system, AUTOPILOT_COMPONENT, 0,
            frames.euler_enu_flu_to_quat_ned_frd_tuple(euler_rad), frames.flu_to_frd_tuple(body_rate_flu_rad_s),
            thrust_norm))
        self.counters.setpoints_sent += 1

    def close(self) -> None:
        if self.tlog is not None:
            self.tlog.close()
        self._transport.close()
