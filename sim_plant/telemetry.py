"""What the simulated autopilots send: the per-vehicle message schedule and the message builders.

Streams (default rates; MAV_CMD_SET_MESSAGE_INTERVAL changes them per vehicle and message):

    HEARTBEAT 1 Hz, SYS_STATUS 1 Hz, EXTENDED_SYS_STATE 5 Hz, HOME_POSITION 0.5 Hz,
    ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED at the telemetry rate (100 Hz),
    GLOBAL_POSITION_INT 10 Hz, GPS_RAW_INT 5 Hz, NAMED_VALUE_INT "REL_MS" once the mission is
    released: 100 Hz for its first second, then 10 Hz (so a lossy link delays a companion's start
    by ~10 ms per lost announcement: a start skewed by 0.4-0.6 s between vehicles breached
    barriers under 20 % loss).

Intervals are in plant (simulation) time, like every time stamp: time_boot_ms / time_usec count
from plant start, so a plant running faster than real time speeds its clients up consistently.

Frames: LOCAL_POSITION_NED is the mission's world frame converted to NED (its origin is the
configured home, shared by all vehicles, so positions of different vehicles are comparable),
unless the vehicles have EKF origins of their own (:class:`LocalFrames`, answered as
GPS_GLOBAL_ORIGIN on request);
GLOBAL_POSITION_INT maps it to latitude/longitude/altitude around that home (flat earth);
GPS_RAW_INT carries the same latitude/longitude/altitude (one function, :func:`geodetic`, and
its inverse :func:`local_ned` for SET_POSITION_TARGET_GLOBAL_INT): a 3D fix, 10 satellites.
SYS_STATUS reports the sensors present, enabled and healthy, with the pre-arm check passed
(MAV_SYS_STATUS_PREARM_CHECK: MAVSDK's ``health.is_armable``), since the simulated autopilot
never refuses to arm.
HOME_POSITION is each vehicle's start point. Attitude is NED/FRD; body rates are FRD.

The builders fill one shared pymavlink message object per message type and return it; the
caller packs it at once (Endpoint.queue), so no message object is created per send. The three
state streams at the telemetry rate are packed for the whole fleet at once instead
(:meth:`Snapshot.state_payloads`, framed per vehicle by Endpoint.queue_payload).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from blf_companion import frames
from blf_companion.fast_mavlink import FrameEncoder
from blf_companion.protocol import REL_MS_NAME

EARTH_RADIUS_M = 6_378_137.0

M = mavlink
DEFAULT_INTERVALS_S = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
    M.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
    M.MAVLINK_MSG_ID_ATTITUDE: None,               # None: the telemetry rate
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: None,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: None,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 0.2,
    M.MAVLINK_MSG_ID_NAMED_VALUE_INT: math.inf,    # switched to RELEASE_INTERVAL_S at release
}
RELEASE_INTERVAL_S = 0.1
RELEASE_BURST_INTERVAL_S, RELEASE_BURST_S = 0.01, 1.0
"""REL_MS every 10 ms for the first second after the release, then every RELEASE_INTERVAL_S: on a
lossy link each lost announcement then delays a companion's start by 10 ms, not 100 (four lost
in a row had one vehicle fly 0.4 s of a released mission on its held setpoints)"""
_STATE_STREAMS = (M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                  M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                  M.MAVLINK_MSG_ID_GPS_RAW_INT)
FTP_NAK = 129                  # MAVLink FTP opcodes and error codes
FTP_ERROR_FILE_NOT_FOUND = 10
STATUSTEXT_CHUNK = 50          # characters per STATUSTEXT; longer texts go in chunks (id, chunk_seq)
GPS_SATELLITES = 10
GPS_EPH_EPV = (70, 100)        # HDOP, VDOP × 100 of a good 3D fix [-]

PX4_FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255    # "1.15.0 release"
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)
_SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_PREARM_CHECK)
# PX4's base_mode flags per mode family (besides CUSTOM_MODE_ENABLED and SAFETY_ARMED).
_BASE_FLAGS_AUTO = M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
_BASE_FLAGS_POSCTL = (M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
                      | M.MAV_MODE_FLAG_GUIDED_ENABLED)


@dataclass(frozen=True)
class Home:
    """Geodetic position of the local (mission) frame's origin."""

    lat_deg: float = 47.397742    # PX4 SITL's default home (Zurich)
    lon_deg: float = 8.545594
    alt_m: float = 488.0          # AMSL


class LocalFrames:
    """Each vehicle's EKF origin, the origin of its LOCAL_POSITION_NED (PX4 SITL instances and
    real vehicles each have their own): vehicle i's origin lies at ``offsets_enu_m[i]`` [m; ENU
    world, the plant's frame at ``home``]. Its local position is exactly R_i p + t_i and its
    local yaw ψ + δψ_i (:class:`blf_companion.frames.FrameChange`, the same conversion a
    companion applies the other way). GLOBAL_POSITION_INT and HOME_POSITION's latitude and
    longitude stay absolute; GPS_GLOBAL_ORIGIN names each vehicle's origin."""

    def __init__(self, home: Home, offsets_enu_m):
        datum = frames.Geodetic(home.lat_deg, home.lon_deg, home.alt_m)
        self.origins = [frames.enu_to_geodetic(tuple(offset), datum) for offset in np.asarray(offsets_enu_m, float)]
        """each vehicle's EKF origin (frames.Geodetic)"""
        changes = [frames.FrameChange(datum, origin) for origin in self.origins]
        self.rotation = np.array([c.rotation for c in changes])            # (N,3,3)
        self.offset_m = np.array([c.offset_m for c in changes])            # (N,3) [m]
        self.yaw_offset_rad = np.array([c.yaw_offset_rad for c in changes])  # (N,) [rad]

    def position(self, position_enu):
        """(N,3) world positions [m; ENU at home] -> each vehicle's local ENU position [m]."""
        return np.einsum("nij,nj->ni", self.rotation, position_enu) + self.offset_m

    def vector(self, vector_enu):
        """(N,3) world vectors (velocities) -> each vehicle's local ENU axes."""
        return np.einsum("nij,nj->ni", self.rotation, vector_enu)


class StreamSchedule:
    """Per vehicle and streamed message: interval and next due time [s; plant time]."""

    def __init__(self, n_vehicles: int, telemetry_interval_s: float, min_interval_s: float,
                 stagger: bool = True):
        """``stagger``: vehicle i's streams run on a grid offset by (i mod k)·min_interval_s
        (k periods of the loop per telemetry period), as unsynchronised autopilots would, so
        a fleet's companions do not all wake at the same instant."""
        defaults = [telemetry_interval_s if v is None else v for v in DEFAULT_INTERVALS_S.values()]
        periods = max(int(round(telemetry_interval_s / min_interval_s)), 1) if stagger else 1
        self.phase_s = (np.arange(n_vehicles) % periods) * min_interval_s
        self.message_ids = tuple(DEFAULT_INTERVALS_S)
        self.row = {msg_id: k for k, msg_id in enumerate(self.message_ids)}
        self.default_s = np.array(defaults)
        self.min_interval_s = min_interval_s
        self.interval_s = np.repeat(self.default_s[:, None], n_vehicles, axis=1)
        self.next_due_s = np.where(np.isfinite(self.interval_s), self.phase_s[None, :], np.inf)
        self._once: np.ndarray | None = None     # (S,N) sends asked for by send_now, off the grid
        self.state_rows = [self.row[m] for m in _STATE_STREAMS]

    def set_interval(self, i, msg_id: int, interval_us: float, t: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: −1 off, 0 default, > 0 interval [µs].
        ``i``: vehicle index or mask. False when ``msg_id`` is not a stream of this autopilot."""
        row = self.row.get(msg_id)
        if row is None or not math.isfinite(interval_us):
            return False
        if interval_us < 0:
            interval = math.inf
        elif interval_us == 0:
            interval = self.default_s[row]
        else:
            interval = max(interval_us * 1e-6, self.min_interval_s)
        self.interval_s[row, i] = interval
        # On the vehicle's grid of whole intervals, so streams of one rate (ATTITUDE and
        # LOCAL_POSITION_NED at 100 Hz) go out together and carry one time_boot_ms.
        phase = self.phase_s[i]
        self.next_due_s[row, i] = (phase + np.ceil((t - phase) / interval - 1e-9) * interval
                                   if math.isfinite(interval) else math.inf)
        return True

    def send_now(self, i, msg_id: int) -> None:
        """One extra send of stream ``msg_id`` of vehicle(s) ``i`` at the next pop_due; its
        regular sends stay on the vehicle's grid, so a stream at the telemetry rate goes on
        riding in the vehicle's state datagram (sim-plant's REL_MS burst after the release:
        one datagram per vehicle and tick, not two)."""
        if self._once is None:
            self._once = np.zeros(self.next_due_s.shape, dtype=bool)
        self._once[self.row[msg_id], i] = True

    def interval_us(self, i: int, msg_id: int) -> int | None:
        """Current interval [µs] (−1: off) or None for a message that is not streamed."""
        row = self.row.get(msg_id)
        if row is None:
            return None
        interval = self.interval_s[row, i]
        return -1 if not math.isfinite(interval) else int(round(interval * 1e6))

    def pop_due(self, t: float) -> np.ndarray:
        """(S,N) mask of the streams due at ``t`` (and of those send_now asked for); the due
        ones' next due times move one interval on."""
        due = self.next_due_s <= t + 1e-9
        if np.count_nonzero(due):
            interval = self.interval_s[due]
            following = self.next_due_s[due] + interval
            behind = following <= t                  # skipped a period: back onto the grid
            if np.count_nonzero(behind):
                phase = np.broadcast_to(self.phase_s, due.shape)[due]
                grid = phase + (np.floor((t - phase) / interval + 1e-9) + 1) * interval
                following = np.where(behind, grid, following)
            self.next_due_s[due] = following
        if self._once is not None:
            due |= self._once
            self._once = None
        return due


# The state streams at the telemetry rate, packed for the whole fleet at once (numpy records in
# pymavlink's wire order, float32 rounded to nearest as struct's "f" does) and framed per vehicle
# by fast_mavlink.FrameEncoder: pymavlink's bytes (tests/test_sim_plant_encoding.py).
_ATTITUDE_WIRE = np.dtype([("time_boot_ms", "<u4"), ("euler", "<f4", 3), ("rates", "<f4", 3)])
_QUATERNION_WIRE = np.dtype([("time_boot_ms", "<u4"), ("q", "<f4", 4), ("rates", "<f4", 3),
                             ("repr_offset_q", "<f4", 4)])
_LOCAL_POSITION_WIRE = np.dtype([("time_boot_ms", "<u4"), ("position", "<f4", 3), ("velocity", "<f4", 3)])
STATE_FRAMES = (FrameEncoder(M.MAVLink_attitude_message), FrameEncoder(M.MAVLink_attitude_quaternion_message),
                FrameEncoder(M.MAVLink_local_position_ned_message))
"""framers of :meth:`Snapshot.state_payloads`' three payloads, in that order"""
for _wire, _frames in zip((_ATTITUDE_WIRE, _QUATERNION_WIRE, _LOCAL_POSITION_WIRE), STATE_FRAMES):
    assert _wire.itemsize == _frames.payload.size


class GlobalFields(NamedTuple):
    """Per vehicle (lists), world frame: latitude, longitude [1e-7 deg], altitude [mm AMSL],
    NED velocity [cm/s], ground speed [cm/s], course over ground and heading [cdeg, 0..35999]."""

    lat_e7: list
    lon_e7: list
    alt_mm: list
    vel_cm_s: list
    ground_speed_cm_s: list
    course_cdeg: list
    heading_cdeg: list


class Snapshot:
    """Telemetry quantities of all vehicles at one instant: arrays (N,3)/(N,4) for the state
    streams (:meth:`state_payloads`), Python lists for cheap indexing for the others (:attr:`geo`)."""

    def __init__(self, position_enu, velocity_enu, euler_enu, euler_rate, home: Home,
                 local_frames: LocalFrames | None = None):
        pos_ned = frames.enu_to_ned(position_enu)
        vel_ned = frames.enu_to_ned(velocity_enu)
        self.rates_frd = frames.flu_to_frd(frames.euler_rates_to_body_rates(euler_enu, euler_rate))
        """body rates [rad/s; FRD]"""
        if local_frames is not None:        # each vehicle's own EKF origin (absolute positions below stay world)
            euler_enu = np.column_stack([euler_enu[:, :2], euler_enu[:, 2] + local_frames.yaw_offset_rad])
            self.pos_ned = frames.enu_to_ned(local_frames.position(position_enu))
            self.vel_ned = frames.enu_to_ned(local_frames.vector(velocity_enu))
        else:
            self.pos_ned, self.vel_ned = pos_ned, vel_ned
        """position [m] and velocity [m/s] in each vehicle's LOCAL_POSITION_NED frame"""
        euler_ned = self.euler_ned = frames.euler_enu_flu_to_euler_ned_frd(euler_enu)
        """roll, pitch, yaw [rad; NED/FRD, yaw in the local frame]"""
        self.quat = frames.euler_to_quat(euler_ned)
        """attitude quaternion (w, x, y, z) [NED/FRD]"""
        self._world_ned, self._home = (pos_ned, vel_ned), home

    @cached_property
    def geo(self) -> "GlobalFields":
        """GLOBAL_POSITION_INT's and GPS_RAW_INT's quantities, computed on first use (those
        streams are due on few loop periods)."""
        (pos_ned, vel_ned), euler_ned = self._world_ned, self.euler_ned
        lat, lon, alt = geodetic(pos_ned, self._home)
        cog = np.degrees(np.arctan2(vel_ned[:, 1], vel_ned[:, 0])) % 360.0
        return GlobalFields(
            lat_e7=np.round(lat * 1e7).astype(np.int64).tolist(),
            lon_e7=np.round(lon * 1e7).astype(np.int64).tolist(),
            alt_mm=np.round(alt * 1e3).astype(np.int64).tolist(),
            vel_cm_s=np.clip(np.round(vel_ned * 100.0), -32767, 32767).astype(np.int64).tolist(),
            ground_speed_cm_s=np.round(np.hypot(vel_ned[:, 0], vel_ned[:, 1]) * 100.0).astype(np.int64).tolist(),
            course_cdeg=(np.round(cog * 100.0).astype(np.int64) % 36000).tolist(),
            heading_cdeg=(np.round(np.degrees(euler_ned[:, 2]) * 100.0).astype(np.int64) % 36000).tolist())

    def state_payloads(self, time_ms: int) -> tuple[bytes, bytes, bytes]:
        """ATTITUDE, ATTITUDE_QUATERNION and LOCAL_POSITION_NED payloads stamped ``time_ms``
        [ms; time_boot_ms]: each N whole wire-order payloads end to end (vehicle i's is bytes
        i·size..(i+1)·size; :data:`STATE_FRAMES` frames them)."""
        n = len(self.pos_ned)
        attitude = np.empty(n, _ATTITUDE_WIRE)
        attitude["time_boot_ms"], attitude["euler"], attitude["rates"] = time_ms, self.euler_ned, self.rates_frd
        quaternion = np.zeros(n, _QUATERNION_WIRE)
        quaternion["time_boot_ms"], quaternion["q"], quaternion["rates"] = time_ms, self.quat, self.rates_frd
        local = np.empty(n, _LOCAL_POSITION_WIRE)
        local["time_boot_ms"], local["position"], local["velocity"] = time_ms, self.pos_ned, self.vel_ned
        return attitude.tobytes(), quaternion.tobytes(), local.tobytes()


def geodetic(pos_ned, home: Home):
    """NED position(s) [m] around ``home`` → (lat [deg], lon [deg], alt [m AMSL]) (flat earth)."""
    pos_ned = np.asarray(pos_ned, dtype=float)
    lat = home.lat_deg + np.degrees(pos_ned[..., 0] / EARTH_RADIUS_M)
    lon = home.lon_deg + np.degrees(pos_ned[..., 1] / (EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))))
    return lat, lon, home.alt_m - pos_ned[..., 2]


def local_ned(lat_deg, lon_deg, alt_m, home: Home):
    """The inverse of :func:`geodetic`: (lat [deg], lon [deg], alt [m AMSL]) → NED [m] around ``home``."""
    north = np.radians(np.asarray(lat_deg, dtype=float) - home.lat_deg) * EARTH_RADIUS_M
    east = (np.radians(np.asarray(lon_deg, dtype=float) - home.lon_deg)
            * EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg)))
    return np.stack([north, east, home.alt_m - np.asarray(alt_m, dtype=float)], axis=-1)


def base_mode(armed: bool, mode_main: int) -> int:
    """HEARTBEAT.base_mode as PX4 reports it."""
    flags = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (_BASE_FLAGS_POSCTL if mode_main == 3 else _BASE_FLAGS_AUTO)
    return flags | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)


class MessageBuilder:
    """Fills the shared message objects for vehicle i from a :class:`Snapshot` and plant status."""

    def __init__(self, home: Home, home_position_ned, local_frames: LocalFrames | None = None):
        self.home = home
        self.home_ned = (np.asarray(home_position_ned, dtype=float) if local_frames is None else frames.enu_to_ned(
            local_frames.position(frames.ned_to_enu(home_position_ned)))).tolist()
        """each vehicle's home in its local frame (HOME_POSITION x, y, z) [m; NED]"""
        origins = (local_frames.origins if local_frames is not None
                   else [frames.Geodetic(home.lat_deg, home.lon_deg, home.alt_m)] * len(self.home_ned))
        self.origin_e7_mm = [(round(o.lat_deg * 1e7), round(o.lon_deg * 1e7), round(o.alt_m * 1e3)) for o in origins]
        """each vehicle's EKF origin for GPS_GLOBAL_ORIGIN: (lat [1e-7 deg], lon [1e-7 deg], alt [mm])"""
        h_lat, h_lon, h_alt = geodetic(home_position_ned, home)
        self.home_lat_e7 = np.round(h_lat * 1e7).astype(np.int64).tolist()
        self.home_lon_e7 = np.round(h_lon * 1e7).astype(np.int64).tolist()
        self.home_alt_mm = np.round(h_alt * 1e3).astype(np.int64).tolist()
        self.heartbeat = M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0,
                                                     M.MAV_STATE_STANDBY, 3)
        self.global_position = M.MAVLink_global_position_int_message(0, 0, 0, 0, 0, 0, 0, 0, 0)
        self.gps_raw = M.MAVLink_gps_raw_int_message(0, M.GPS_FIX_TYPE_3D_FIX, 0, 0, 0, *GPS_EPH_EPV, 0, 0,
                                                     GPS_SATELLITES, 0, 300, 500, 100, 0, 0)
        self.sys_status = M.MAVLink_sys_status_message(_SENSORS, _SENSORS, _SENSORS, 0, 16000, -1, 100,
                                                       0, 0, 0, 0, 0, 0)
        self.extended_sys_state = M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, 0)
        self.home_position = M.MAVLink_home_position_message(0, 0, 0, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                                             0.0, 0.0, 0.0, 0)
        self.release = M.MAVLink_named_value_int_message(0, REL_MS_NAME.encode(), 0)

    def fill_heartbeat(self, armed: bool, custom_mode: int, mode_main: int, failsafe: bool):
        msg = self.heartbeat
        msg.base_mode = base_mode(armed, mode_main)
        msg.custom_mode = custom_mode
        msg.system_status = (M.MAV_STATE_CRITICAL if failsafe else
                             M.MAV_STATE_ACTIVE if armed else M.MAV_STATE_STANDBY)
        return msg

    def fill_global_position(self, i: int, time_ms: int, s: Snapshot):
        msg, g = self.global_position, s.geo
        msg.time_boot_ms = time_ms
        msg.lat, msg.lon, msg.alt = g.lat_e7[i], g.lon_e7[i], g.alt_mm[i]
        msg.relative_alt = g.alt_mm[i] - self.home_alt_mm[i]
        msg.vx, msg.vy, msg.vz = g.vel_cm_s[i]
        msg.hdg = g.heading_cdeg[i]
        return msg

    def fill_gps_raw(self, i: int, time_us: int, s: Snapshot):
        """GPS_RAW_INT from the same latitude/longitude/altitude as GLOBAL_POSITION_INT."""
        msg, g = self.gps_raw, s.geo
        msg.time_usec = time_us
        msg.lat, msg.lon, msg.alt = g.lat_e7[i], g.lon_e7[i], g.alt_mm[i]
        msg.alt_ellipsoid = g.alt_mm[i]
        msg.vel, msg.cog = g.ground_speed_cm_s[i], g.course_cdeg[i]
        return msg

    def fill_sys_status(self, load_permille: int, errors_comm: int, rejected_setpoints: int,
                        signing_failures: int):
        msg = self.sys_status
        msg.load = min(int(load_permille), 1000)
        msg.errors_comm = min(int(errors_comm), 0xFFFF)
        msg.errors_count1 = min(int(rejected_setpoints), 0xFFFF)
        msg.errors_count2 = min(int(signing_failures), 0xFFFF)
        return msg

    def fill_extended_sys_state(self, landed_state: int):
        msg = self.extended_sys_state
        msg.landed_state = int(landed_state)
        return msg

    def fill_home_position(self, i: int, time_us: int):
        msg = self.home_position
        msg.latitude, msg.longitude, msg.altitude = self.home_lat_e7[i], self.home_lon_e7[i], self.home_alt_mm[i]
        msg.x, msg.y, msg.z = self.home_ned[i]
        msg.time_usec = time_us
        return msg

    def gps_global_origin(self, i: int, time_us: int):
        """GPS_GLOBAL_ORIGIN: vehicle i's EKF origin (its LOCAL_POSITION_NED's)."""
        return M.MAVLink_gps_global_origin_message(*self.origin_e7_mm[i], time_us)

    def fill_release(self, time_ms: int, release_ms: int):
        msg = self.release
        msg.time_boot_ms = time_ms
        msg.value = release_ms
        return msg

    @staticmethod
    def autopilot_version(system_id: int):
        return M.MAVLink_autopilot_version_message(
            CAPABILITIES, PX4_FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, system_id)

    @staticmethod
    def statustext(severity: int, text: str, text_id: int) -> list:
        """STATUSTEXT message(s) for ``text``: one if it fits in 50 characters, else chunks of 50
        sharing ``text_id`` (1..65535) with chunk_seq 0, 1, ...; the last chunk is shorter than
        50 (an empty one follows a text of a whole number of chunks), as MAVLink specifies."""
        data = text.encode("ascii", "replace")
        if len(data) <= STATUSTEXT_CHUNK:
            return [M.MAVLink_statustext_message(severity, data)]
        chunks = [data[k:k + STATUSTEXT_CHUNK] for k in range(0, len(data) + 1, STATUSTEXT_CHUNK)]
        return [M.MAVLink_statustext_message(severity, chunk, text_id, seq) for seq, chunk in enumerate(chunks)]

    @staticmethod
    def param_value(name: str, value: float, count: int, index: int):
        return M.MAVLink_param_value_message(name.encode("ascii"), value, M.MAV_PARAM_TYPE_REAL32, count, index)

    @staticmethod
    def ftp_nak(request_payload, error: int, target_system: int, target_component: int):
        """FILE_TRANSFER_PROTOCOL NAK answering ``request_payload`` (MAVLink FTP: seq+1, opcode
        129, req_opcode, size 1, data[0] = error), so a client falls back to the parameter protocol."""
        seq = request_payload[0] | request_payload[1] << 8
        payload = [0] * 251
        payload[0], payload[1] = (seq + 1) & 0xFF, ((seq + 1) >> 8) & 0xFF
        payload[2], payload[3], payload[4], payload[5] = request_payload[2], FTP_NAK, 1, request_payload[3]
        payload[12] = error
        return M.MAVLink_file_transfer_protocol_message(0, target_system, target_component, payload)
