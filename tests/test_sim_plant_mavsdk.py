"""Fly sim-plant with MAVSDK (the ``mavsdk`` 4.x package: the native C++ library behind a ctypes
binding; no mavsdk_server process), an independent MAVLink client that knows PX4.

MAVSDK listens (udpin) where a PX4 SITL vehicle sends; the plant is started with its companion
port pointing there. The test discovers the autopilot, reads the telemetry the issue lists, arms,
streams offboard attitude setpoints (MAVSDK resends them at 20 Hz), climbs with thrust above
hover, descends with thrust below it, then lands and disarms through ``action``.
"""
import math
import socket

import pytest

mavsdk = pytest.importorskip("mavsdk")
from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import Attitude, Offboard, OffboardError  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode, LandedState, Telemetry  # noqa: E402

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

    # Climb: thrust above hover. OFFBOARD needs the setpoint stream to be flowing first (> 2 Hz).
    offboard.set_attitude(Attitude(0.0, 0.0, 90.0, HOVER + 0.15))

    def start_offboard():
        try:
            offboard.start()
            return True
        except OffboardError:
            return False

    wait_for(start_offboard, 10, "offboard start accepted")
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
