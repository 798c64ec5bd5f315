"""Commands, modes and fail-safes through MAVLink against a real sim-plant process.

One vehicle on the ground (``--vehicles 1``) at 4x speed: message intervals and requests,
OFFBOARD denied without a recent setpoint (COM_OF_LOSS_T), NAV_TAKEOFF to Hold, OFFBOARD with a stream (which
releases the mission), then the setpoint-loss fail-safe: Hold after COM_OF_LOSS_T, Land after
--failsafe-land-after, disarm once landed. Times are checked in the plant clock (time_boot_ms).
"""
import math

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim_plant.client import running_plant, wait_until

M = mavlink
SPEED = 4.0
LOSS_TIMEOUT_S, LAND_AFTER_S, TAKEOFF_ALT_M = 1.0, 1.0, 2.5
HOVER = 1.47 * 9.81 / 30.0
HOLD, LAND, OFFBOARD = (4, 3), (4, 6), (6, 0)


def plant_ms(client):
    return client.latest["ATTITUDE"].time_boot_ms


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("modes")
    args = ["--vehicles", "1", "--speed", str(SPEED), "--offboard-loss-timeout", str(LOSS_TIMEOUT_S),
            "--failsafe-land-after", str(LAND_AFTER_S), "--takeoff-alt", str(TAKEOFF_ALT_M)]
    with running_plant(args, 1, tmp / "plant.log") as (proc, clients):
        c = clients[0]
        c.record |= {"EXTENDED_SYS_STATE", "LOCAL_POSITION_NED", "AUTOPILOT_VERSION", "MESSAGE_INTERVAL"}
        wait_until([c], lambda: "HEARTBEAT" in c.latest and "EXTENDED_SYS_STATE" in c.latest, 10, "status")
        yield c


def test_boots_disarmed_in_hold_on_the_ground(session):
    c = session
    assert not c.armed and c.main_sub_mode == HOLD
    hb = c.latest["HEARTBEAT"]
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert c.latest["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_ON_GROUND


def test_message_interval_set_get_and_honoured(session):
    c = session
    ack = c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 50_000)   # 20 Hz
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert (ack.target_system, ack.target_component) == (245, 190)    # addressed to its sender
    c.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT)
    reply = wait_until([c], lambda: c.history["MESSAGE_INTERVAL"], 5, "MESSAGE_INTERVAL")[-1]
    assert (reply.message_id, reply.interval_us) == (M.MAVLINK_MSG_ID_HEARTBEAT, 50_000)
    start_count, start_ms = len(c.history["HEARTBEAT"]), plant_ms(c)
    wait_until([c], lambda: plant_ms(c) - start_ms >= 2000, 10, "2 s of plant time")
    rate = (len(c.history["HEARTBEAT"]) - start_count) / ((plant_ms(c) - start_ms) / 1000)
    assert rate == pytest.approx(20.0, rel=0.15)
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 424242, 1000).result == M.MAV_RESULT_UNSUPPORTED


def test_request_message(session):
    c = session
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == M.MAV_RESULT_ACCEPTED
    version = wait_until([c], lambda: c.history["AUTOPILOT_VERSION"], 5, "AUTOPILOT_VERSION")[-1]
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    home_before = c.received["HOME_POSITION"]
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION).result == M.MAV_RESULT_ACCEPTED
    wait_until([c], lambda: c.received["HOME_POSITION"] > home_before, 5, "HOME_POSITION")
    # The release instant does not exist before the release.
    ack = c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_NAMED_VALUE_INT)
    assert ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert c.command(M.MAV_CMD_DO_FLIGHTTERMINATION, 1).result == M.MAV_RESULT_UNSUPPORTED


def test_setpoint_for_another_system_is_rejected_and_counted(session):
    c = session
    c.record.add("SYS_STATUS")

    def rejected():
        before = len(c.history["SYS_STATUS"])
        assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_SYS_STATUS).result == M.MAV_RESULT_ACCEPTED
        return wait_until([c], lambda: c.history["SYS_STATUS"][before:], 5, "SYS_STATUS")[0].errors_count1

    count = rejected()
    c.send(c.attitude_target(thrust=HOVER, target_system=7))
    c.send(c.attitude_target(q=(0.5, 0.5, 0.5, 0.4), thrust=HOVER))            # not a unit quaternion
    assert rejected() == count + 2


def test_timesync_answered_with_plant_clock(session):
    c = session
    c.send(M.MAVLink_timesync_message(0, 123456789))
    reply = wait_until([c], lambda: c.latest.get("TIMESYNC"), 5, "TIMESYNC")
    assert reply.ts1 == 123456789
    assert abs(reply.tc1 / 1e6 - plant_ms(c)) < 100          # ns of plant time, ~ time_boot_ms


def test_offboard_denied_without_a_setpoint_stream(session):
    c = session
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    statustexts = len(c.history["STATUSTEXT"])
    assert c.set_mode(*OFFBOARD).result == M.MAV_RESULT_DENIED
    text = wait_until([c], lambda: c.history["STATUSTEXT"][statustexts:], 5, "STATUSTEXT")[0].text
    assert "offboard" in text.lower()
    c.send(c.attitude_target(thrust=HOVER))                  # one setpoint, then older than COM_OF_LOSS_T
    sent_ms = plant_ms(c)
    wait_until([c], lambda: plant_ms(c) - sent_ms > 1000 * LOSS_TIMEOUT_S + 100, 5, "setpoint gone stale")
    assert c.set_mode(*OFFBOARD).result == M.MAV_RESULT_DENIED
    wait_until([c], lambda: c.armed, 5, "armed")
    assert c.main_sub_mode == HOLD


def statustexts_since(c, count):
    """Whole texts of the STATUSTEXTs after the first ``count``: chunks (id != 0) joined by id."""
    texts, chunks = [], {}
    for msg in c.history["STATUSTEXT"][count:]:
        text = msg.text if isinstance(msg.text, str) else msg.text.decode()
        if msg.id == 0:
            texts.append(text)
        else:
            chunks.setdefault(msg.id, []).append((msg.chunk_seq, text))
            if len(text) < 50:                       # the last chunk
                texts.append("".join(t for _, t in sorted(chunks.pop(msg.id))))
    return texts


def test_rejected_setpoint_answered_by_a_whole_statustext_in_chunks(session):
    c = session
    count = len(c.history["STATUSTEXT"])
    c.send(M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 99, 0xFF8, 1, 2, -3, 0, 0, 0, 0, 0, 0, 0, 0))
    expected = "SET_POSITION_TARGET_LOCAL_NED rejected: coordinate frame 99 unsupported"
    texts = wait_until([c], lambda: statustexts_since(c, count), 5, "STATUSTEXT")
    assert texts == [expected] and len(expected) > 50
    chunks = c.history["STATUSTEXT"][count:]
    assert [m.chunk_seq for m in chunks] == [0, 1] and chunks[0].id == chunks[1].id != 0


def test_parameters_listed_read_set_live_and_ftp_refused(session):
    from sim_plant.params import PARAMETERS
    c = session
    c.record |= {"PARAM_VALUE", "FILE_TRANSFER_PROTOCOL"}
    c.send(M.MAVLink_param_request_list_message(1, 1))
    values = wait_until([c], lambda: (lambda v: v if len(v) >= len(PARAMETERS) else None)(c.history["PARAM_VALUE"]),
                        5, "every PARAM_VALUE")
    names = {v.param_id: v for v in values}
    assert set(names) == {p.name for p in PARAMETERS}
    assert all(v.param_count == len(PARAMETERS) and v.param_type == M.MAV_PARAM_TYPE_REAL32 for v in values)
    assert names["COM_OF_LOSS_T"].param_value == pytest.approx(LOSS_TIMEOUT_S)
    assert names["MPC_TILTMAX_AIR"].param_value == pytest.approx(35.0)          # degrees, as PX4
    count = len(c.history["PARAM_VALUE"])
    c.send(M.MAVLink_param_set_message(1, 1, b"MPC_LAND_SPEED", 0.5, M.MAV_PARAM_TYPE_REAL32))
    echo = wait_until([c], lambda: c.history["PARAM_VALUE"][count:], 5, "PARAM_VALUE echo")[0]
    assert (echo.param_id, echo.param_value) == ("MPC_LAND_SPEED", pytest.approx(0.5))
    count = len(c.history["PARAM_VALUE"])
    c.send(M.MAVLink_param_set_message(1, 1, b"MPC_LAND_SPEED", -1.0, M.MAV_PARAM_TYPE_REAL32))
    refused = wait_until([c], lambda: c.history["PARAM_VALUE"][count:], 5, "unchanged value")[0]
    assert refused.param_value == pytest.approx(0.5)
    count = len(c.history["PARAM_VALUE"])
    c.send(M.MAVLink_param_set_message(1, 1, b"MPC_LAND_SPEED", 0.7, M.MAV_PARAM_TYPE_REAL32))  # as before
    wait_until([c], lambda: c.history["PARAM_VALUE"][count:], 5, "PARAM_VALUE echo")
    count = len(c.history["PARAM_VALUE"])
    c.send(M.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
    read = wait_until([c], lambda: c.history["PARAM_VALUE"][count:], 5, "PARAM_VALUE read")[-1]
    assert (read.param_id, read.param_value) == ("MIS_TAKEOFF_ALT", pytest.approx(TAKEOFF_ALT_M))
    request = [0] * 251
    request[0], request[3] = 7, 4                              # seq 7, OpenFileRO
    c.send(M.MAVLink_file_transfer_protocol_message(0, 1, 1, request))
    nak = wait_until([c], lambda: c.history["FILE_TRANSFER_PROTOCOL"], 5, "FTP answer")[0]
    assert (nak.payload[0], nak.payload[3], nak.payload[5]) == (8, 129, 4)   # seq + 1, NAK, to OpenFileRO
    assert (nak.target_system, nak.target_component) == (245, 190)


def test_gps_raw_int_is_a_3d_fix_at_the_global_position(session):
    c = session
    gps = wait_until([c], lambda: c.latest.get("GPS_RAW_INT"), 5, "GPS_RAW_INT")
    position = c.latest["GLOBAL_POSITION_INT"]
    assert gps.fix_type == M.GPS_FIX_TYPE_3D_FIX and gps.satellites_visible >= 6
    assert (gps.lat, gps.lon, gps.alt) == (position.lat, position.lon, position.alt)   # at rest: same sample
    status = c.latest["SYS_STATUS"]
    for field in ("onboard_control_sensors_present", "onboard_control_sensors_enabled",
                  "onboard_control_sensors_health"):
        assert getattr(status, field) & M.MAV_SYS_STATUS_PREARM_CHECK


def test_takeoff_climbs_to_takeoff_altitude_then_holds(session):
    c = session
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan).result \
        == M.MAV_RESULT_ACCEPTED
    wait_until([c], lambda: c.main_sub_mode == HOLD and -c.latest["LOCAL_POSITION_NED"].z > 2.3, 20,
               "takeoff complete")
    wait_until([c], lambda: abs(c.latest["LOCAL_POSITION_NED"].z + TAKEOFF_ALT_M) < 0.05, 20, "altitude held")
    assert c.latest["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_IN_AIR


def test_offboard_with_stream_releases_then_setpoint_loss_fails_safe(session):
    c = session
    c.stream(lambda: c.attitude_target(thrust=HOVER), 20.0)            # 5 Hz in plant time
    wait_until([c], lambda: c.set_mode(*OFFBOARD).result == M.MAV_RESULT_ACCEPTED, 5, "OFFBOARD")
    # A single armed vehicle in OFFBOARD is the whole fleet: the mission is released.
    release = wait_until([c], lambda: c.history["NAMED_VALUE_INT"], 5, "REL_MS")[0]
    assert release.name == "REL_MS"
    assert 0 <= release.time_boot_ms - release.value < 50          # first sent at the release
    requested = len(c.history["NAMED_VALUE_INT"])
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_NAMED_VALUE_INT).result == M.MAV_RESULT_ACCEPTED
    again = wait_until([c], lambda: c.history["NAMED_VALUE_INT"][requested:], 5, "requested REL_MS")[0]
    assert again.value == release.value
    wait_until([c], lambda: c.main_sub_mode == OFFBOARD, 5, "OFFBOARD in HEARTBEAT")

    c.stream(None)                                                     # the companion goes silent
    last_setpoint_ms = plant_ms(c)
    heartbeats = len(c.history["HEARTBEAT"])
    wait_until([c], lambda: c.main_sub_mode == HOLD, 10, "fail-safe HOLD")
    hold_ms = plant_ms(c)
    # HEARTBEAT at 20 Hz (set above): the switch is seen within 50 ms of plant time.
    assert (hold_ms - last_setpoint_ms) / 1000 == pytest.approx(LOSS_TIMEOUT_S, abs=0.1)
    assert c.latest["HEARTBEAT"].system_status == M.MAV_STATE_CRITICAL
    assert all(hb.custom_mode >> 16 & 0xFF == 6 for hb in c.history["HEARTBEAT"][heartbeats:-1])
    wait_until([c], lambda: c.main_sub_mode == LAND, 10, "fail-safe LAND")
    assert (plant_ms(c) - hold_ms) / 1000 == pytest.approx(LAND_AFTER_S, abs=0.1)
    land_ms = plant_ms(c)
    wait_until([c], lambda: plant_ms(c) - land_ms >= 1500, 10, "1.5 s of descent")
    assert c.latest["LOCAL_POSITION_NED"].vz == pytest.approx(0.7, abs=0.02)     # MPC_LAND_SPEED
    wait_until([c], lambda: not c.armed, 20, "disarmed after landing")
    assert c.latest["EXTENDED_SYS_STATE"].landed_state == M.MAV_LANDED_STATE_ON_GROUND
    assert abs(c.latest["LOCAL_POSITION_NED"].z) < 0.01
