"""One frame for the fleet: the geodetic conversions (blf_companion.frames), the link putting an
autopilot's local positions into the fleet frame (and refusing to emit any before its EKF origin
is known), sim-plant's vehicles with EKF origins of their own, and a formation flown by
vehicles whose origins are tens of metres apart."""
from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from blf_companion import frames
from blf_companion.frames import FrameChange, Geodetic
from sim_plant.telemetry import Home, LocalFrames, MessageBuilder, Snapshot
from test_companion_sitl import Sitl, paper
from test_link import FakeAutopilot, FakeClock, make_link

ZURICH = Geodetic(47.397742, 8.545594, 488.0)
A = frames.WGS84_A_M


# ---- geodesy ---------------------------------------------------------------------------------

def test_known_points_and_distances():
    assert frames.geodetic_to_ecef(Geodetic(0.0, 0.0, 0.0)) == pytest.approx((A, 0.0, 0.0))
    assert frames.geodetic_to_ecef(Geodetic(0.0, 90.0, 100.0)) == pytest.approx((0.0, A + 100.0, 0.0), abs=1e-6)
    # Along the equator, one degree of longitude is a chord of 2 a sin(0.5 deg) = 111 315.25 m.
    east = frames.geodetic_to_enu(Geodetic(0.0, 1.0, 0.0), Geodetic(0.0, 0.0, 0.0))
    assert math.dist(east, (0, 0, 0)) == pytest.approx(2 * A * math.sin(math.radians(0.5)), abs=1e-6)
    assert east[0] > 0 and abs(east[1]) < 1e-6 and east[2] < 0      # east, below the tangent plane
    # Straight up is ENU +z; a point 1e-5 deg north of Zurich is ~1.11 m north (meridian radius
    # M = a(1 - e2) / (1 - e2 sin^2 lat)^1.5, plus the altitude).
    assert frames.geodetic_to_enu(Geodetic(*ZURICH[:2], 588.0), ZURICH) == pytest.approx((0, 0, 100.0), abs=1e-6)
    s2 = math.sin(math.radians(ZURICH.lat_deg)) ** 2
    meridian = A * (1 - frames.WGS84_E2) / (1 - frames.WGS84_E2 * s2) ** 1.5
    north = frames.geodetic_to_enu(Geodetic(ZURICH.lat_deg + 1e-5, ZURICH.lon_deg, ZURICH.alt_m), ZURICH)
    assert north[1] == pytest.approx((meridian + ZURICH.alt_m) * math.radians(1e-5), rel=1e-6) and abs(north[0]) < 1e-9


def test_round_trips():
    rng = np.random.default_rng(16)
    for _ in range(50):
        origin = Geodetic(rng.uniform(-80, 80), rng.uniform(-180, 180), rng.uniform(-100, 3000))
        enu = tuple(rng.uniform(-5000, 5000, 3))
        point = frames.enu_to_geodetic(enu, origin)
        assert frames.geodetic_to_enu(point, origin) == pytest.approx(enu, abs=1e-6)
        back = frames.ecef_to_geodetic(frames.geodetic_to_ecef(point))
        assert back[:2] == pytest.approx(point[:2], abs=1e-10) and back[2] == pytest.approx(point[2], abs=1e-6)
        other = frames.enu_to_geodetic(tuple(rng.uniform(-80, 80, 3)), origin)
        change = FrameChange(origin, other)
        p = tuple(rng.uniform(-50, 50, 3))
        assert FrameChange(other, origin).position(change.position(p)) == pytest.approx(p, abs=1e-9)
        # The change between frames is the geodetic truth: a point's position in one frame,
        # changed, is its position in the other.
        assert change.position(frames.geodetic_to_enu(point, origin)) == pytest.approx(
            frames.geodetic_to_enu(point, other), abs=1e-6)


def test_frame_change_between_origins_tens_of_metres_apart():
    origin = frames.enu_to_geodetic((40.0, -30.0, 2.0), ZURICH)
    change = FrameChange(origin, ZURICH)
    assert change.offset_m == pytest.approx((40.0, -30.0, 2.0), abs=1e-9)
    assert change.position((1.0, 2.0, 3.0)) == pytest.approx((41.0, -28.0, 5.0), abs=1e-3)
    # Meridian convergence: north at a point 40 m east points Δλ sin φ west of the grid's north
    # (the meridians meet at the pole), so its axes are turned counter-clockwise by that.
    dlon = math.radians(origin.lon_deg - ZURICH.lon_deg)
    assert change.yaw_offset_rad == pytest.approx(dlon * math.sin(math.radians(ZURICH.lat_deg)), rel=1e-3)
    assert change.vector((0.0, 0.0, 1.0)) == pytest.approx((0.0, 0.0, 1.0), abs=1e-5)


def test_frame_change_is_r_p_plus_t_to_the_last_bit():
    """The per-step conversions (rows spelt out) against R p + t summed term by term in the same
    order, exactly: the fleet frame's positions do not move by a rounding."""
    change = FrameChange(frames.enu_to_geodetic((-700.0, 1200.0, 30.0), ZURICH), ZURICH)
    rng = np.random.default_rng(15)
    r, t = change.rotation, change.offset_m
    for p in rng.uniform(-500.0, 500.0, (50, 3)).tolist():
        rotated = [r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] for i in range(3)]
        assert change.vector(p) == tuple(rotated)
        assert change.position(p) == tuple(rotated[i] + t[i] for i in range(3))


def test_ekf_origin_from_home_position():
    origin = frames.enu_to_geodetic((-25.0, 60.0, -1.0), ZURICH)
    home_local_enu = (3.0, -4.0, 0.5)
    home = frames.enu_to_geodetic(home_local_enu, origin)
    found = frames.ekf_origin_from_home(home, frames.ned_to_enu_tuple(home_local_enu))
    assert frames.geodetic_to_enu(found, origin) == pytest.approx((0, 0, 0), abs=1e-6)


def test_bad_geodetic_points_are_refused():
    with pytest.raises(ValueError, match="out of range"):
        Geodetic(91.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="out of range"):
        Geodetic(0.0, float("nan"), 0.0)


# ---- the link -----------------------------------------------------------------------------------

def test_the_link_emits_no_position_until_it_knows_the_ekf_origin_then_converts():
    clock = FakeClock()
    fleet_origin = ZURICH
    ekf_origin = frames.enu_to_geodetic((30.0, -20.0, 1.0), ZURICH)      # this vehicle's origin
    link, port = make_link(clock, fleet_origin=fleet_origin)
    autopilot = FakeAutopilot(port)
    try:
        autopilot.heartbeat()
        link.poll()
        assert link.connected
        requested = {int(m.param1) for m in autopilot.commands(autopilot.receive(), M.MAV_CMD_REQUEST_MESSAGE)}
        assert M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN in requested
        local = (1.0, 2.0, 3.0)                                           # ENU in its own frame

        def sample():
            autopilot.send(M.MAVLink_attitude_message(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))   # NED yaw 0 = north
            autopilot.send(M.MAVLink_local_position_ned_message(1000, *frames.ned_to_enu_tuple(local),
                                                                0.5, 0.0, 0.0))
            return link.poll()

        assert sample() is None and link.awaiting_origin and link.ekf_origin_summary() is None
        autopilot.send(M.MAVLink_gps_global_origin_message(round(ekf_origin.lat_deg * 1e7),
                                                           round(ekf_origin.lon_deg * 1e7),
                                                           round(ekf_origin.alt_m * 1e3), 0))
        telemetry = sample()
        assert telemetry is not None and not link.awaiting_origin
        # 1e-7 deg of the message's resolution is 1.1 cm at most.
        assert telemetry.position_m == pytest.approx((31.0, -18.0, 4.0), abs=0.02)
        assert telemetry.velocity_mps == pytest.approx((0.0, 0.5, 0.0), abs=1e-4)     # north, rotated by µrad
        assert telemetry.euler_rad[2] == pytest.approx(math.pi / 2, abs=1e-4)
        summary = link.ekf_origin_summary()
        assert summary["source"] == "GPS_GLOBAL_ORIGIN"
        assert summary["in_fleet_frame_m"] == pytest.approx((30.0, -20.0, 1.0), abs=0.02)
    finally:
        link.close()
        autopilot.close()


def test_without_gps_global_origin_the_origin_comes_from_home_position():
    clock = FakeClock()
    ekf_origin = frames.enu_to_geodetic((-12.0, 25.0, 0.0), ZURICH)
    home_local_enu = (2.0, 1.0, 0.0)
    home = frames.enu_to_geodetic(home_local_enu, ekf_origin)
    link, port = make_link(clock, fleet_origin=ZURICH)
    autopilot = FakeAutopilot(port)
    try:
        autopilot.heartbeat()
        link.poll()
        for m in autopilot.commands(autopilot.receive()):
            refuse = m.command == M.MAV_CMD_REQUEST_MESSAGE and int(m.param1) == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
            autopilot.ack(m.command, M.MAV_RESULT_UNSUPPORTED if refuse else M.MAV_RESULT_ACCEPTED)
        link.poll()
        assert link.awaiting_origin                     # refused, and no HOME_POSITION yet
        autopilot.send(M.MAVLink_home_position_message(
            round(home.lat_deg * 1e7), round(home.lon_deg * 1e7), round(home.alt_m * 1e3),
            *frames.ned_to_enu_tuple(home_local_enu), [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0))
        link.poll()
        assert not link.awaiting_origin
        assert frames.geodetic_to_enu(link.ekf_origin, ekf_origin) == pytest.approx((0, 0, 0), abs=0.02)
        assert link.ekf_origin_summary()["source"] == "HOME_POSITION"
        assert link.ekf_origin_summary()["in_fleet_frame_m"] == pytest.approx((-12.0, 25.0, 0.0), abs=0.02)
    finally:
        link.close()
        autopilot.close()


def test_a_companion_whose_autopilot_never_names_its_origin_refuses_to_start(tmp_path):
    from test_companion import Flight
    flight = Flight(tmp_path, companion={"connect_timeout_s": 0.5})
    flight.link.awaiting_origin = True          # what link.Link says while it emits no sample
    for _ in range(60):
        flight.now += 0.01
        flight.companion.run_once(0.0)
    assert (flight.companion.status, flight.companion.exit_code) == ("refused", 2)
    assert "EKF origin is unknown" in flight.companion.events[-1]["detail"]
    assert not flight.link.status.armed and not flight.link.setpoints


# ---- the plant ------------------------------------------------------------------------------------

def test_the_plant_reports_each_vehicle_in_its_own_ekf_frame():
    home = Home(*ZURICH)
    offsets = np.array([[0.0, 0.0, 0.0], [35.0, -20.0, 0.0], [-15.0, 40.0, 2.0]])
    local = LocalFrames(home, offsets)
    world = np.array([[1.0, 2.0, 3.0], [36.0, -18.0, 3.0], [-14.0, 42.0, 5.0]])
    snapshot = Snapshot(world, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), home, local)
    for i in range(3):
        # What a companion does with it: local NED -> ENU -> the fleet frame = the world again.
        back = FrameChange(local.origins[i], ZURICH).position(frames.ned_to_enu_tuple(snapshot.pos_ned[i]))
        assert back == pytest.approx(tuple(world[i]), abs=1e-9)
    assert snapshot.pos_ned[1] == pytest.approx((2.0, 1.0, -3.0), abs=1e-3)       # 1 m east, 2 m north of its origin
    origin = MessageBuilder(home, frames.enu_to_ned(world), local).gps_global_origin(2, 0)
    assert frames.geodetic_to_enu(Geodetic(origin.latitude * 1e-7, origin.longitude * 1e-7, origin.altitude * 1e-3),
                                  ZURICH) == pytest.approx((-15.0, 40.0, 2.0), abs=0.02)


# ---- the formation ----------------------------------------------------------------------------------

def fly_formation(folder, offsets, duration):
    mission = paper(duration=duration)
    mission["frame"] = {"origin": list(ZURICH)}
    for vehicle, offset in zip(mission["vehicles"], offsets):
        vehicle["ekf_origin_offset_m"] = offset
    folder.mkdir()
    sitl = Sitl(folder, mission, speed=1.0, companion={"end_action": "hold"})
    try:
        sitl.start_all()
        assert sitl.wait_companions(timeout=90) == {1: 0, 2: 0, 3: 0}
    finally:
        sitl.close()
    margins, final_errors = [], []
    for vehicle_id in sitl.ids:
        log = sitl.controller(vehicle_id)
        assert not np.any(log["breach"])
        margins.append(log["margin_min"].min())
        tail = log["t_s"] > duration - 1.0
        final_errors.append(np.sqrt(log["ex_m"] ** 2 + log["ey_m"] ** 2 + log["ez_m"] ** 2)[tail].max())
    return sitl, min(margins), max(final_errors)


def test_vehicles_with_ekf_origins_tens_of_metres_apart_fly_the_formation_as_with_one_origin(tmp_path):
    """The paper's formation, 5 s in the SITL: once with one shared EKF origin, once with the
    origins of vehicles 2 and 3 moved 40 m and 43 m away (each companion converts into the
    mission's frame.origin). Same smallest barrier margin (the start's, 0.60), converged."""
    duration = 5.0
    _, shared_margin, shared_final = fly_formation(tmp_path / "shared", [[0, 0, 0]] * 3, duration)
    sitl, apart_margin, apart_final = fly_formation(
        tmp_path / "apart", [[0, 0, 0], [35.0, -20.0, 0.0], [-15.0, 40.0, 2.0]], duration)
    for vehicle_id, offset in ((2, [35.0, -20.0, 0.0]), (3, [-15.0, 40.0, 2.0])):
        origin = sitl.summary(vehicle_id)["ekf_origin"]
        assert origin["source"] == "GPS_GLOBAL_ORIGIN"
        # Where the companion placed its autopilot's origin: the plant's, to GPS_GLOBAL_ORIGIN's
        # resolution (1e-7 deg, about 1 cm; 1 mm in height).
        assert origin["in_fleet_frame_m"] == pytest.approx(offset, abs=0.02)
    # Two real-time flights: the smallest margins differ by the loop's timing too (0.6009 against
    # 0.5907 once in a full suite's run: a hundredth of a barrier's width, 1 mm of z's 0.1 m);
    # a frame error of centimetres shows far more.
    assert apart_margin == pytest.approx(shared_margin, abs=0.02)
    assert apart_margin > 0.5
    assert apart_final < 0.01 and shared_final < 0.01
