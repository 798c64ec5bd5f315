"""Unit tests of sim_plant.autopilot: PX4 modes, offboard rules, setpoint checks, fail-safes,
the position controller. Pure logic, no sockets: the measured state is given directly."""
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from blf_companion.protocol import TYPEMASK_ATTITUDE_IGNORE, TYPEMASK_THROTTLE_IGNORE, TYPEMASK_THRUST_BODY_SET
from sim_plant.autopilot import MAX_MODE_CHANGES, AutopilotParams, FleetAutopilot, FlightMode, position_control
from sim_plant.cli import DEFAULT_ATTITUDE, ground_fleet

ACCEPTED, DENIED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
POSITION_ONLY = 8 | 16 | 32 | 64 | 128 | 256 | 2048     # MAVSDK set_position_ned: position + yaw
VELOCITY_ONLY = 1 | 2 | 4 | 64 | 128 | 256 | 2048       # MAVSDK set_velocity_ned: velocity + yaw
LEVEL_Q = (1.0, 0.0, 0.0, 0.0)
DT = 0.002


def make_autopilot(n=1, **params):
    fleet, loop, _ = ground_fleet(n, 0, DEFAULT_ATTITUDE)
    p = fleet.params
    start = fleet.state
    return FleetAutopilot(p.mass_kg, p.max_thrust_n, p.gravity_mps2, start.position, start.euler,
                          fleet.on_ground, loop, AutopilotParams(**params))


def step(ap, t, z=0.0, on_ground=True):
    """One control step with every vehicle at rest at height z."""
    pos = ap.home.copy()
    pos[:, 2] = z
    zeros = np.zeros((ap.n, 3))
    return ap.step(DT, t, pos, zeros, zeros, zeros, np.full(ap.n, on_ground))


def test_px4_custom_mode_encoding_matches_px4_union():
    # PX4 custom_mode: uint16 reserved, uint8 main_mode (bits 16-23), uint8 sub_mode (bits 24-31).
    assert FlightMode.OFFBOARD.custom_mode == 6 << 16
    assert FlightMode.POSCTL.custom_mode == 3 << 16
    assert FlightMode.AUTO_LOITER.custom_mode == (4 << 16) | (3 << 24)
    assert FlightMode.AUTO_LAND.custom_mode == (4 << 16) | (6 << 24)
    assert FlightMode.AUTO_TAKEOFF.custom_mode == (4 << 16) | (2 << 24)
    for mode in FlightMode:
        assert FlightMode.from_px4(*mode.px4_main_sub) == mode
    assert FlightMode.from_px4(1, 0) is None           # MANUAL: not simulated
    assert FlightMode.from_px4(4, 4) is None           # AUTO MISSION: not simulated


def test_offboard_accepted_right_after_one_setpoint_as_px4():
    """PX4's offboardCheck: OFFBOARD needs a setpoint younger than COM_OF_LOSS_T, nothing more
    (MAVSDK sets one setpoint and starts at once)."""
    ap = make_autopilot()
    step(ap, 0.0)
    assert ap.set_mode(0, 0.0, FlightMode.OFFBOARD)[0] == DENIED
    assert ap.attitude_target(0, 0.1, 7, LEVEL_Q, (0, 0, 0), 0.0, (0, 0, 0)) is None
    assert ap.set_mode(0, 0.1, FlightMode.OFFBOARD) == (ACCEPTED, "")
    assert ap.flight_mode(0) == FlightMode.OFFBOARD


@pytest.mark.parametrize("kind", ["attitude", "position"])
def test_offboard_denied_once_the_newest_setpoint_is_older_than_com_of_loss_t(kind):
    ap = make_autopilot(offboard_loss_timeout_s=0.5)
    if kind == "attitude":
        ap.attitude_target(0, 1.0, 7, LEVEL_Q, (0, 0, 0), 0.0, (0, 0, 0))
    else:
        assert ap.position_target(0, 1.0, VELOCITY_ONLY, (0, 0, 0), (0, 0, 1.0), (0, 0, 0), 0.0, 0.0) is None
    assert ap.set_mode(0, 1.49, FlightMode.OFFBOARD)[0] == ACCEPTED
    ap.set_mode(0, 1.49, FlightMode.AUTO_LOITER)
    reply = ap.set_mode(0, 1.51, FlightMode.OFFBOARD)
    assert reply[0] == DENIED and "COM_OF_LOSS_T" in reply[1]


@pytest.mark.parametrize("q, thrust, mask, why", [
    ((math.nan, 0, 0, 0), 0.5, 7, "NaN"),
    ((1, 0, 0, 0), math.inf, 7, "NaN or inf"),
    ((0.9, 0, 0, 0), 0.5, 7, "non-unit"),
    ((1, 0, 0, 0.1), 0.5, 7, "non-unit"),
])
def test_bad_setpoints_rejected_and_counted(q, thrust, mask, why):
    ap = make_autopilot()
    reason = ap.attitude_target(0, 0.0, mask, q, (0, 0, 0), thrust, (0, 0, 0))
    assert why in reason
    assert ap.rejected_setpoints[0] == 1
    assert ap.last_setpoint_s[0] == -math.inf          # a rejected setpoint does not feed the stream


def test_ignored_fields_may_hold_nan():
    ap = make_autopilot()
    mask = TYPEMASK_ATTITUDE_IGNORE | TYPEMASK_THROTTLE_IGNORE | 7
    assert ap.attitude_target(0, 0.0, mask, (math.nan,) * 4, (math.nan,) * 3, math.nan, (0, 0, 0)) is None
    assert ap.rejected_setpoints[0] == 0


def test_thrust_mapping():
    ap = make_autopilot()
    max_thrust = ap.max_thrust[0]
    ap.attitude_target(0, 0.0, 7, LEVEL_Q, (0, 0, 0), 0.25, (0, 0, 0))
    assert ap.offboard_thrust_n[0] == pytest.approx(0.25 * max_thrust)
    ap.attitude_target(0, 0.0, 7 | TYPEMASK_THROTTLE_IGNORE, LEVEL_Q, (0, 0, 0), 0.9, (0, 0, 0))
    assert ap.offboard_thrust_n[0] == pytest.approx(0.25 * max_thrust)   # kept
    # thrust_body is FRD: upward thrust is negative z.
    ap.attitude_target(0, 0.0, 7 | TYPEMASK_THRUST_BODY_SET, LEVEL_Q, (0, 0, 0), 0.9, (0.0, 0.0, -0.6))
    assert ap.offboard_thrust_n[0] == pytest.approx(0.6 * max_thrust)
    ap.attitude_target(0, 0.0, 7, LEVEL_Q, (0, 0, 0), 1.7, (0, 0, 0))
    assert ap.offboard_thrust_n[0] == pytest.approx(max_thrust)         # clipped to 1


def test_setpoint_quaternion_and_rates_converted_to_enu_flu():
    ap = make_autopilot()
    # NED/FRD yaw 0 (facing north) pitched nose-down 0.2 rad, body yaw rate 0.3 rad/s (FRD z down).
    half = -0.1
    q = (math.cos(half), 0.0, math.sin(half), 0.0)
    ap.attitude_target(0, 0.0, 0, q, (0.0, 0.0, 0.3), 0.5, (0, 0, 0))
    step(ap, 0.0)
    roll, pitch, yaw = ap.offboard_euler[0]
    # ENU/FLU: facing north is yaw +pi/2; FLU pitch is the negative of FRD pitch.
    assert (roll, pitch, yaw) == pytest.approx((0.0, 0.2, math.pi / 2), abs=1e-9)
    # A yaw rate of +0.3 about FRD z (down) is -0.3 about FLU z (up); near level the Euler yaw
    # rate equals the body rate divided by cos(pitch).
    assert ap.offboard_rate_ff[0, 2] == pytest.approx(-0.3 / math.cos(0.2), rel=1e-9)


def test_disarm_in_air_needs_force():
    ap = make_autopilot()
    step(ap, 0.0)
    assert ap.arm(0, 0.0, True) == (ACCEPTED, "")
    step(ap, 0.002, z=3.0, on_ground=False)
    assert ap.arm(0, 0.004, False)[0] == DENIED
    assert ap.armed[0]
    assert ap.arm(0, 0.004, False, force=True) == (ACCEPTED, "")
    assert not ap.armed[0]


def test_takeoff_denied_when_disarmed_and_climbs_when_armed():
    ap = make_autopilot()
    step(ap, 0.0)
    assert ap.takeoff(0, 0.0, None)[0] == DENIED
    ap.arm(0, 0.0, True)
    assert ap.takeoff(0, 0.0, None) == (ACCEPTED, "")
    assert ap.target_position[0, 2] == pytest.approx(2.5)           # MIS_TAKEOFF_ALT above start
    thrust, _ = step(ap, 0.002)
    assert thrust[0] > ap.mass[0] * ap.gravity                      # lifts off
    step(ap, 1.0, z=2.45, on_ground=False)                          # within tolerance
    assert ap.flight_mode(0) == FlightMode.AUTO_LOITER
    assert ap.target_position[0, 2] == pytest.approx(2.5)           # holds the takeoff altitude


def test_setpoint_loss_holds_then_lands_then_disarms():
    ap = make_autopilot(offboard_loss_timeout_s=1.0, failsafe_land_after_s=3.0, land_disarm_delay_s=2.0)
    step(ap, 0.0, z=5.0, on_ground=False)
    ap.arm(0, 0.0, True)
    for k in range(3):
        ap.attitude_target(0, 0.05 * k, 7, LEVEL_Q, (0, 0, 0), 0.48, (0, 0, 0))
    assert ap.set_mode(0, 0.1, FlightMode.OFFBOARD)[0] == ACCEPTED
    last = 0.1
    step(ap, last + 0.99, z=5.0, on_ground=False)
    assert ap.flight_mode(0) == FlightMode.OFFBOARD
    step(ap, last + 1.01, z=5.0, on_ground=False)
    assert ap.flight_mode(0) == FlightMode.AUTO_LOITER and ap.failsafe[0]
    assert ap.target_position[0] == pytest.approx([0.0, 0.0, 5.0])  # holds where it was
    step(ap, last + 1.01 + 2.9, z=5.0, on_ground=False)
    assert ap.flight_mode(0) == FlightMode.AUTO_LOITER
    step(ap, last + 1.01 + 3.01, z=5.0, on_ground=False)
    assert ap.flight_mode(0) == FlightMode.AUTO_LAND
    touchdown = 10.0
    step(ap, touchdown, z=0.0, on_ground=True)
    step(ap, touchdown + 1.9, z=0.0, on_ground=True)
    assert ap.armed[0]
    step(ap, touchdown + 2.01, z=0.0, on_ground=True)
    assert not ap.armed[0]
    # the plant summary's record of it: (t, from, to, why)
    hold, offboard, land = (m.label for m in (FlightMode.AUTO_LOITER, FlightMode.OFFBOARD, FlightMode.AUTO_LAND))
    assert list(ap.mode_changes[0]) == [(0.1, hold, offboard, "commanded"),
                                        (last + 1.01, offboard, hold, "setpoint loss"),
                                        (last + 1.01 + 3.01, hold, land, "fail-safe")]


def test_mode_changes_keep_the_newest_and_count_them_all():
    ap = make_autopilot()
    step(ap, 0.0, z=5.0, on_ground=False)
    ap.arm(0, 0.0, True)
    modes = (FlightMode.POSCTL, FlightMode.AUTO_LOITER)
    changes = MAX_MODE_CHANGES + 7
    for k in range(changes):
        assert ap.set_mode(0, 0.01 * (k + 1), modes[k % 2])[0] == ACCEPTED
    assert ap.mode_change_count[0] == changes
    assert len(ap.mode_changes[0]) == MAX_MODE_CHANGES
    assert ap.mode_changes[0][-1][0] == pytest.approx(0.01 * changes)          # the newest is kept
    assert ap.mode_changes[0][0][0] == pytest.approx(0.01 * (changes - MAX_MODE_CHANGES + 1))


def test_commanded_mode_clears_failsafe():
    ap = make_autopilot()
    step(ap, 0.0, z=5.0, on_ground=False)
    ap.arm(0, 0.0, True)
    for k in range(3):
        ap.attitude_target(0, 0.05 * k, 7, LEVEL_Q, (0, 0, 0), 0.48, (0, 0, 0))
    ap.set_mode(0, 0.1, FlightMode.OFFBOARD)
    step(ap, 1.5, z=5.0, on_ground=False)
    assert ap.failsafe[0]
    ap.set_mode(0, 1.6, FlightMode.POSCTL)
    assert not ap.failsafe[0]
    step(ap, 20.0, z=5.0, on_ground=False)
    assert ap.flight_mode(0) == FlightMode.POSCTL                  # no fail-safe landing


def test_landed_state_reporting():
    ap = make_autopilot(n=3)
    step(ap, 0.0)
    assert [ap.landed_state(i) for i in range(3)] == [mavlink.MAV_LANDED_STATE_ON_GROUND] * 3
    ap.arm(1, 0.0, True)
    ap.arm(2, 0.0, True)
    ap.takeoff(1, 0.0, None)
    ap.land(2, 0.0)
    step(ap, 0.1, z=1.0, on_ground=False)
    assert [ap.landed_state(i) for i in range(3)] == [mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF,
                                       mavlink.MAV_LANDED_STATE_LANDING]


def test_position_control_hover_and_tilt_direction():
    params = AutopilotParams()
    mass, g = np.array([1.5, 1.5]), 9.81
    pos = np.zeros((2, 3))
    target = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])           # vehicle 1 must go east
    yaw = np.array([0.0, math.pi / 2])                               # facing east / facing north
    thrust, euler = position_control(pos, np.zeros((2, 3)), yaw, target, np.array([False, False]),
                                     mass, np.array([30.0, 30.0]), g, params)
    assert thrust[0] == pytest.approx(mass[0] * g)
    assert euler[0] == pytest.approx([0.0, 0.0, 0.0])
    # The thrust axis R(euler) e3 (Eq. 4) must point along the commanded force: east and up.
    roll, pitch, psi = euler[1]
    axis = np.array([math.cos(psi) * math.sin(pitch) * math.cos(roll) + math.sin(psi) * math.sin(roll),
                     math.sin(psi) * math.sin(pitch) * math.cos(roll) - math.cos(psi) * math.sin(roll),
                     math.cos(pitch) * math.cos(roll)])
    acc = params.velocity_gain_xy_1_s * params.position_gain_xy_1_s * 1.0       # unsaturated: kv * kp * error
    force = mass[1] * np.array([acc, 0.0, g])
    assert axis == pytest.approx(force / np.linalg.norm(force), abs=1e-9)
    assert thrust[1] == pytest.approx(np.linalg.norm(force))
    assert psi == pytest.approx(math.pi / 2)


def fly(ap, fleet, seconds, t0=0.0, each_step=None):
    """Step autopilot and dynamics together for ``seconds`` [s]; returns the end time."""
    t = t0
    for _ in range(round(seconds / DT)):
        if each_step is not None:
            each_step(t)
        s = fleet.state
        thrust, torque = ap.step(DT, t, s.position, s.velocity, s.euler, s.euler_rate, fleet.on_ground)
        for _ in range(2):
            fleet.step(DT / 2, thrust, torque)
        t += DT
    return t


def flying_autopilot(**params):
    fleet, loop, _ = ground_fleet(1, 0, DEFAULT_ATTITUDE)
    p, start = fleet.params, fleet.state
    ap = FleetAutopilot(p.mass_kg, p.max_thrust_n, p.gravity_mps2, start.position, start.euler,
                        fleet.on_ground, loop, AutopilotParams(**params))
    assert ap.arm(0, 0.0, True)[0] == ACCEPTED
    return ap, fleet


def test_velocity_setpoint_climbs_at_the_commanded_rate():
    ap, fleet = flying_autopilot()

    def setpoint(t):                                     # 1 m/s up, heading kept (ENU yaw 0)
        ap.position_target(0, t, VELOCITY_ONLY, (0, 0, 0), (0.0, 0.0, 1.0), (0, 0, 0), 0.0, 0.0)
    setpoint(0.0)
    assert ap.set_mode(0, 0.0, FlightMode.OFFBOARD)[0] == ACCEPTED
    fly(ap, fleet, 3.0, each_step=setpoint)
    assert fleet.state.velocity[0, 2] == pytest.approx(1.0, rel=0.02)
    assert abs(fleet.state.velocity[0, 0]) < 0.02 and abs(fleet.state.position[0, 0]) < 0.05


def test_position_setpoint_reached_with_yaw_and_rejected_masks():
    ap, fleet = flying_autopilot()
    target = (1.0, -0.5, 2.0)

    def setpoint(t):
        assert ap.position_target(0, t, POSITION_ONLY, target, (0, 0, 0), (0, 0, 0), 0.5, 0.0) is None
    setpoint(0.0)
    ap.set_mode(0, 0.0, FlightMode.OFFBOARD)
    fly(ap, fleet, 12.0, each_step=setpoint)
    assert np.linalg.norm(fleet.state.position[0] - target) < 0.05
    assert fleet.state.euler[0, 2] == pytest.approx(0.5, abs=0.02)
    assert ap.flight_mode(0) == FlightMode.OFFBOARD
    rejected = ap.rejected_setpoints[0]
    everything_ignored = POSITION_ONLY | 1 | 2 | 4
    assert "axis" in ap.position_target(0, 12.0, everything_ignored, target, (0, 0, 0), (0, 0, 0), 0.0, 0.0)
    assert "force" in ap.position_target(0, 12.0, POSITION_ONLY | 512, target, (0, 0, 0), (0, 0, 0), 0.0, 0.0)
    assert "inf" in ap.position_target(0, 12.0, POSITION_ONLY, (math.inf, 0, 0), (0, 0, 0), (0, 0, 0), 0.0, 0.0)
    assert ap.rejected_setpoints[0] == rejected + 3


def test_takeoff_altitude_below_home_is_raised_and_never_hangs():
    ap, fleet = flying_autopilot(takeoff_altitude_m=1.2)
    assert ap.takeoff(0, 0.0, -5.0)[0] == ACCEPTED          # below home (z = 0)
    assert ap.take_notices() == [(0, mavlink.MAV_SEVERITY_CRITICAL, "Using minimum takeoff altitude: 1.2 m")]
    t = fly(ap, fleet, 5.0)
    assert ap.flight_mode(0) == FlightMode.AUTO_LOITER
    assert fleet.state.position[0, 2] == pytest.approx(1.2, abs=0.15)
    assert ap.takeoff(0, t, 0.5)[0] == ACCEPTED             # between home and here: stays
    assert "Already higher" in ap.take_notices()[0][2]
    fly(ap, fleet, 0.1, t0=t)
    assert ap.flight_mode(0) == FlightMode.AUTO_LOITER


def test_rtl_climbs_returns_lands_and_disarms():
    ap, fleet = flying_autopilot(rtl_return_altitude_m=3.0, land_disarm_delay_s=0.5)
    ap.takeoff(0, 0.0, 2.0)
    t = fly(ap, fleet, 4.0)

    def away(t):
        ap.position_target(0, t, POSITION_ONLY, (3.0, 2.0, 2.0), (0, 0, 0), (0, 0, 0), 0.0, 0.0)
    away(t)
    ap.set_mode(0, t, FlightMode.OFFBOARD)
    t = fly(ap, fleet, 8.0, t0=t, each_step=away)
    assert np.linalg.norm(fleet.state.position[0] - (3.0, 2.0, 2.0)) < 0.1
    assert ap.return_to_launch(0, t)[0] == ACCEPTED
    top = []
    t = fly(ap, fleet, 25.0, t0=t, each_step=lambda t: top.append(fleet.state.position[0, 2]))
    assert max(top) == pytest.approx(3.0, abs=0.2)          # climbed to RTL_RETURN_ALT first
    assert not ap.armed[0] and fleet.on_ground[0]
    assert np.hypot(*fleet.state.position[0, :2]) < 0.35     # home (the start point)
