"""Fly sim-plant with MAVSDK (the ``mavsdk`` 4.x package: the native C++ library behind a ctypes
binding; no mavsdk_server process), an independent MAVLink client that knows PX4.

MAVSDK listens (udpin) where a PX4 SITL vehicle sends; the plant is started with its companion
port pointing there. The tests run MAVSDK's own example flows: telemetry and health before
arming, takeoff and land (with ``set_takeoff_altitude``), offboard attitude (set, then start at
once, as MAVSDK's examples do), offboard velocity and position, return to launch, parameters.
"""
import math
import socket

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import (Attitude, Offboard, PositionGlobalYaw, PositionNedYaw,  # noqa: E402
                                     VelocityBodyYawspeed, VelocityNedYaw)
from mavsdk.plugins.param import Param  # noqa: E402
from mavsdk.plugins.telemetry import FixType, FlightMode, LandedState, Telemetry  # noqa: E402

from sim_plant.client import start_plant  # noqa: E402
from waiting import wait_for  # noqa: E402

HOVER = 1.47 * 9.81 / 30.0     # the default vehicle of `sim-plant --vehicles N`
SPEED = 2.0                    # MAVSDK's 20 Hz setpoints are 10 Hz of plant time


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def mavsdk_and_plant(tmp_path):
    port = free_udp_port()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    plant = None
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        plant = start_plant(["--vehicles", "1", "--speed", str(SPEED)], port, tmp_path / "plant.log")
        yield sdk
    finally:
        sdk.destroy()
        if plant is not None:
            plant.terminate()
            plant.wait(10)
        print((tmp_path / "plant.log").read_text())


def test_mavsdk_discovers_arms_flies_offboard_lands_and_disarms(mavsdk_and_plant):
    system = mavsdk_and_plant.first_autopilot(15.0)
    assert system is not None and system.get_system_id() == 1
    telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)

    # What MAVSDK sees of a vehicle on the ground, disarmed, in Hold, facing east (NED yaw 90°).
    wait_for(lambda: telemetry.landed_state() == LandedState.ON_GROUND, 10, "landed state")
    wait_for(lambda: telemetry.flight_mode() == FlightMode.HOLD, 10, "flight mode HOLD")
    assert not telemetry.armed()
    start = telemetry.position_velocity_ned()
    assert abs(start.position.down_m) < 1e-3
    attitude = wait_for(lambda: telemetry.attitude_euler() if telemetry.attitude_euler().timestamp_us else None,
                        10, "attitude")
    assert abs(attitude.roll_deg) < 0.1 and abs(attitude.pitch_deg) < 0.1
    assert attitude.yaw_deg == pytest.approx(90.0, abs=0.1)

    action.arm()
    wait_for(telemetry.armed, 10, "armed")

    # Climb: thrust above hover. MAVSDK's example order: one setpoint, then start at once.
    offboard.set_attitude(Attitude(0.0, 0.0, 90.0, HOVER + 0.15))
    offboard.start()                                   # raises OffboardError if denied
    wait_for(lambda: telemetry.flight_mode() == FlightMode.OFFBOARD, 10, "flight mode OFFBOARD")
    wait_for(lambda: telemetry.landed_state() == LandedState.IN_AIR, 10, "in air")
    climbing = wait_for(lambda: (lambda p: p if p.position.down_m < -1.0 else None)(
        telemetry.position_velocity_ned()), 20, "1 m of climb")
    assert climbing.velocity.down_m_s < -0.5
    level = telemetry.attitude_euler()
    assert abs(level.roll_deg) < 1.0 and abs(level.pitch_deg) < 1.0

    # Descend: thrust below hover.
    offboard.set_attitude(Attitude(0.0, 0.0, 90.0, HOVER - 0.15))
    descending = wait_for(lambda: (lambda p: p if p.velocity.down_m_s > 0.3 else None)(
        telemetry.position_velocity_ned()), 20, "descent")
    assert descending.position.down_m < -0.5                     # still in the air

    # Land and disarm through `action` (PX4 disarms by itself shortly after landing, too).
    action.land()
    wait_for(lambda: telemetry.flight_mode() == FlightMode.LAND, 10, "flight mode LAND")
    wait_for(lambda: telemetry.landed_state() == LandedState.ON_GROUND, 30, "landed")
    action.disarm()
    wait_for(lambda: not telemetry.armed(), 10, "disarmed")
    final = telemetry.position_velocity_ned()
    assert abs(final.position.down_m) < 0.01 and math.hypot(final.position.north_m, final.position.east_m) < 0.5


def ready(sdk):
    """The first autopilot, on the ground and in Hold, and its plugins."""
    system = sdk.first_autopilot(15.0)
    assert system is not None
    telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)
    wait_for(lambda: telemetry.landed_state() == LandedState.ON_GROUND, 10, "landed state")
    wait_for(lambda: telemetry.flight_mode() == FlightMode.HOLD, 10, "flight mode HOLD")
    return system, telemetry, action, offboard


def height(telemetry) -> float:
    return -telemetry.position_velocity_ned().position.down_m


def test_mavsdk_gps_and_health_before_arming(mavsdk_and_plant):
    system, telemetry, action, _ = ready(mavsdk_and_plant)
    gps = wait_for(lambda: (lambda g: g if g.num_satellites else None)(telemetry.gps_info()), 10, "gps_info")
    assert gps.fix_type == FixType.FIX_3D and gps.num_satellites >= 6
    raw = telemetry.raw_gps()
    position = telemetry.position()
    assert raw.latitude_deg == pytest.approx(position.latitude_deg, abs=1e-6)     # one origin for both
    assert raw.longitude_deg == pytest.approx(position.longitude_deg, abs=1e-6)
    health = wait_for(lambda: (lambda h: h if h.is_armable else None)(telemetry.health()), 10, "is_armable")
    assert health.is_gyrometer_calibration_ok and health.is_accelerometer_calibration_ok
    assert not telemetry.armed()
    action.arm()                                     # is_armable told the truth
    wait_for(telemetry.armed, 10, "armed")


def test_mavsdk_takeoff_to_set_takeoff_altitude_and_land(mavsdk_and_plant):
    system, telemetry, action, _ = ready(mavsdk_and_plant)
    action.set_takeoff_altitude(5.0)
    assert action.get_takeoff_altitude() == pytest.approx(5.0)
    action.arm()
    action.takeoff()
    wait_for(lambda: telemetry.flight_mode() == FlightMode.HOLD and height(telemetry) > 4.8, 30, "takeoff to 5 m")
    wait_for(lambda: abs(height(telemetry) - 5.0) < 0.05, 20, "5 m held")
    action.land()
    wait_for(lambda: not telemetry.armed(), 40, "landed and disarmed by itself")
    assert abs(height(telemetry)) < 0.01


def offboard_in_the_air(sdk, setpoint):
    """MAVSDK's offboard examples: arm, set a setpoint, start at once."""
    system, telemetry, action, offboard = ready(sdk)
    action.arm()
    wait_for(telemetry.armed, 10, "armed")
    setpoint(offboard)
    offboard.start()
    wait_for(lambda: telemetry.flight_mode() == FlightMode.OFFBOARD, 10, "flight mode OFFBOARD")
    return telemetry, action, offboard


def test_mavsdk_offboard_velocity_climbs_at_the_commanded_rate(mavsdk_and_plant):
    climb = VelocityNedYaw(0.0, 0.0, -1.0, 90.0)                 # 1 m/s up, facing east
    telemetry, action, offboard = offboard_in_the_air(mavsdk_and_plant, lambda o: o.set_velocity_ned(climb))
    wait_for(lambda: height(telemetry) > 1.0, 20, "1 m of climb")
    rates = []
    wait_for(lambda: rates.append(-telemetry.position_velocity_ned().velocity.down_m_s) or height(telemetry) > 3.0,
             20, "3 m of climb")
    assert sum(rates) / len(rates) == pytest.approx(1.0, rel=0.1)
    offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 90.0))
    wait_for(lambda: abs(telemetry.position_velocity_ned().velocity.down_m_s) < 0.05, 10, "stopped")
    offboard.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))   # BODY_NED: forward = east here
    velocity = wait_for(lambda: (lambda v: v if v.east_m_s > 0.95 else None)(
        telemetry.position_velocity_ned().velocity), 10, "1 m/s forward")
    assert abs(velocity.north_m_s) < 0.05 and abs(velocity.down_m_s) < 0.05
    offboard.stop()
    action.land()
    wait_for(lambda: not telemetry.armed(), 40, "landed and disarmed")


def test_mavsdk_offboard_position_reaches_the_point(mavsdk_and_plant):
    def first(offboard):
        offboard.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 90.0))
    telemetry, action, offboard = offboard_in_the_air(mavsdk_and_plant, first)
    start = telemetry.position_velocity_ned().position
    target = (start.north_m + 2.0, start.east_m - 1.0, -3.0)
    offboard.set_position_ned(PositionNedYaw(*target, 45.0))

    def error():
        p = telemetry.position_velocity_ned().position
        return math.dist((p.north_m, p.east_m, p.down_m), target)
    wait_for(lambda: error() < 0.2 and abs(telemetry.attitude_euler().yaw_deg - 45.0) < 2.0, 30, "the point")
    # SET_POSITION_TARGET_GLOBAL_INT: 1.5 m north of home, 2 m above it.
    home = telemetry.home()
    north = math.degrees(1.5 / 6_378_137.0)
    offboard.set_position_global(PositionGlobalYaw(home.latitude_deg + north, home.longitude_deg, 2.0, 0.0,
                                                   PositionGlobalYaw.AltitudeType.REL_HOME))
    target = (start.north_m + 1.5, start.east_m, -2.0)
    wait_for(lambda: error() < 0.2, 30, "the global point")
    offboard.stop()                                   # PX4: stop → Hold
    wait_for(lambda: telemetry.flight_mode() == FlightMode.HOLD, 10, "HOLD")

    # RTL: climb to RTL_RETURN_ALT (4 m) above home, return, land, disarm.
    action.set_return_to_launch_altitude(4.0)
    action.return_to_launch()
    wait_for(lambda: telemetry.flight_mode() == FlightMode.RETURN_TO_LAUNCH, 10, "RTL")
    top = []
    wait_for(lambda: top.append(height(telemetry)) or not telemetry.armed(), 60, "landed and disarmed")
    assert max(top) == pytest.approx(4.0, abs=0.2)
    home = telemetry.position_velocity_ned().position
    assert math.hypot(home.north_m - start.north_m, home.east_m - start.east_m) < 0.35
    assert abs(home.down_m - start.down_m) < 0.01


def test_mavsdk_parameters_and_rtl_altitude(mavsdk_and_plant):
    system, telemetry, action, _ = ready(mavsdk_and_plant)
    param = Param(system)
    assert param.get_param_float("COM_OF_LOSS_T") == pytest.approx(1.0)
    param.set_param_float("MPC_XY_VEL_MAX", 2.5)
    assert param.get_param_float("MPC_XY_VEL_MAX") == pytest.approx(2.5)
    names = {p.name for p in param.get_all_params().float_params}
    assert {"COM_OF_LOSS_T", "MIS_TAKEOFF_ALT", "RTL_RETURN_ALT", "MPC_TILTMAX_AIR", "BLF_ATT_K7"} <= names
    action.set_return_to_launch_altitude(4.0)
    assert action.get_return_to_launch_altitude() == pytest.approx(4.0)
