"""Flight physics through MAVLink, against a real sim-plant process.

Four vehicles spawn in flight (frozen) from a mission file; the test plays their companions:
it streams SET_ATTITUDE_TARGET (zero thrust, hover thrust, a pitch and a roll), arms them and
switches them to OFFBOARD, which releases the fleet. Expectations come from the physics:
free fall z = ½ g τ², hover holds height, a tilt φ or θ at thrust m g / cos(tilt) accelerates
g·tan(tilt) north (pitch) or east (roll) in NED. τ is mission time, learnt from REL_MS.
"""
import math

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import common as mavlink

from blf_companion.runlog import load_log
from sim_plant.client import running_plant, wait_until

G = 9.81
MASS, MAX_THRUST = 1.47, 30.0
HOVER = MASS * G / MAX_THRUST
TILT = 0.1          # [rad]
START_Z = 20.0      # [m; ENU up]
SPEED = 2.0
MISSION_S = 2.2     # [s] of mission time to record


def write_mission(path, vehicles, ground_z_m=None):
    """A minimal mission: the given vehicles (position_m, velocity_mps, euler_deg; ENU), wide
    barriers (this test flies no formation law), the paper's quadcopter."""
    ref = vehicles[0]["position_m"]
    gains = {axis: {"k_pos": 1.0, "k_vel": 1.0} for axis in "xyz"}
    omega = {axis: {"track_m": 100.0, "pair_m": 100.0} for axis in "xyz"}
    doc = {
        "fleet": "test", "duration_s": 10.0, "gravity_mps2": G,
        "controller": {"gains": {**gains, "attitude": {"k_att": 20.0, "k_rate": 20.0}},
                       "omega": {**omega, "attitude_rad": 1.5}},
        "graph": {"complete": True},
        "reference": {"type": "hover", "point_m": list(ref)},
        "vehicle_defaults": {"mass_kg": MASS, "inertia_kgm2": [0.01152, 0.01152, 0.0218],
                             "max_thrust_n": MAX_THRUST, "max_torque_nm": [2.0, 2.0, 0.5]},
        "vehicles": [{"id": k + 1, "offset_m": [float(a - b) for a, b in zip(v["position_m"], ref)],
                      "initial": v} for k, v in enumerate(vehicles)],
        "simulation": {"seed": 3, "ground_z_m": ground_z_m},
    }
    path.write_text(yaml.safe_dump(doc))
    return path


def quat_from_euler_ned(roll, pitch, yaw):
    """ZYX Euler (NED/FRD) -> quaternion w, x, y, z (textbook formula, independent of the plant)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


# Facing north: ENU yaw 90° is NED yaw 0. (NED roll, NED pitch, normalised thrust)
SETPOINTS = {
    "fall": (0.0, 0.0, 0.0),
    "hover": (0.0, 0.0, HOVER),
    "pitch": (0.0, -TILT, HOVER / math.cos(TILT)),     # nose down: accelerates north
    "roll": (TILT, 0.0, HOVER / math.cos(TILT)),       # right side down: accelerates east
    "thrust_body": (0.0, 0.0, 0.0),                    # thrust field 0, bit 32: thrust_body z = -HOVER
}
HOVER_DRIFT_EAST = 0.5   # [m/s] initial velocity of the hover vehicle (ENU x = east)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("flight")
    vehicles = [{"position_m": [5.0 * k, 0.0, START_Z], "euler_deg": [0.0, 0.0, 90.0],
                 "velocity_mps": [HOVER_DRIFT_EAST if name == "hover" else 0.0, 0.0, 0.0]}
                for k, name in enumerate(SETPOINTS)]
    mission = write_mission(tmp / "mission.yaml", vehicles)
    log_dir = tmp / "logs"
    args = ["--config", str(mission), "--speed", str(SPEED), "--log-dir", str(log_dir)]
    with running_plant(args, len(SETPOINTS), tmp / "plant.log") as (proc, clients):
        for c, (name, (roll, pitch, thrust)) in zip(clients, SETPOINTS.items()):
            c.record |= {"LOCAL_POSITION_NED", "ATTITUDE"}
            q = quat_from_euler_ned(roll, pitch, 0.0)
            if name == "thrust_body":
                c.stream(lambda c=c, q=q: c.attitude_target_thrust_body(q, (0.0, 0.0, -HOVER)), 50.0)
            else:
                c.stream(lambda c=c, q=q, thrust=thrust: c.attitude_target(q=q, thrust=thrust), 50.0)
        wait_until(clients, lambda: all(c.received["HEARTBEAT"] for c in clients), 10, "heartbeats")
        # Some frozen telemetry before the release (OFFBOARD, and so the release, can follow at once).
        wait_until(clients, lambda: all(len(c.history["LOCAL_POSITION_NED"]) >= 3 for c in clients), 10,
                   "positions before arming")
        before = {name: c.latest["LOCAL_POSITION_NED"] for name, c in zip(SETPOINTS, clients)}
        for c in clients:
            assert c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
        for c in clients:
            wait_until(clients, lambda c=c: c.set_mode(6).result == mavlink.MAV_RESULT_ACCEPTED, 10,
                       "OFFBOARD accepted")
        release = [wait_until(clients, lambda c=c: c.history["NAMED_VALUE_INT"], 10, "REL_MS")[0]
                   for c in clients]
        release_ms = release[0].value
        wait_until(clients, lambda: all(c.latest["ATTITUDE"].time_boot_ms >= release_ms + 1000 * MISSION_S
                                        for c in clients), 30, "the recorded mission time")
        histories = {name: (c.history["LOCAL_POSITION_NED"], c.history["ATTITUDE"])
                     for name, c in zip(SETPOINTS, clients)}
    return dict(before=before, release=release, release_ms=release_ms, histories=histories, log_dir=log_dir)


def samples(flight, name, kind=0):
    """(τ [s], messages) after the release for one vehicle (kind 0: LOCAL_POSITION_NED, 1: ATTITUDE)."""
    msgs = [m for m in flight["histories"][name][kind] if m.time_boot_ms >= flight["release_ms"]]
    return np.array([(m.time_boot_ms - flight["release_ms"]) / 1000.0 for m in msgs]), msgs


def at(flight, name, tau, kind=0):
    t, msgs = samples(flight, name, kind)
    return msgs[int(np.argmin(np.abs(t - tau)))]


def test_release_is_one_instant_for_all_and_frozen_before(flight):
    assert len({m.value for m in flight["release"]}) == 1
    assert all(m.name == "REL_MS" for m in flight["release"])
    for name, c_before in flight["before"].items():
        positions = [m for m in flight["histories"][name][0] if m.time_boot_ms < flight["release_ms"]]
        assert positions, "telemetry before the release"
        assert all(m.z == pytest.approx(-START_Z, abs=1e-6) for m in positions)    # frozen in place
    hover_before = [m for m in flight["histories"]["hover"][0] if m.time_boot_ms < flight["release_ms"]]
    assert hover_before[-1].vy == pytest.approx(HOVER_DRIFT_EAST)    # reports its configured velocity
    assert hover_before[-1].y == hover_before[0].y                     # ... while held in place


def test_free_fall_with_zero_thrust(flight):
    t, msgs = samples(flight, "fall")
    z = np.array([m.z for m in msgs]) + START_Z                     # NED: positive down
    vz = np.array([m.vz for m in msgs])
    assert t[-1] >= MISSION_S - 0.05
    assert z == pytest.approx(0.5 * G * t ** 2, abs=2e-3)
    assert vz == pytest.approx(G * t, abs=2e-3)


@pytest.mark.parametrize("name", ["hover", "thrust_body"])
def test_hover_at_hover_thrust(flight, name):
    t, msgs = samples(flight, name)
    assert [m.z for m in msgs] == pytest.approx([-START_Z] * len(msgs), abs=0.01)
    drift = HOVER_DRIFT_EAST if name == "hover" else 0.0
    x0 = flight["before"][name].y                                    # east
    assert [m.y - x0 for m in msgs] == pytest.approx(list(drift * t), abs=0.01)
    for m in samples(flight, name, kind=1)[1]:
        assert abs(m.roll) < 1e-3 and abs(m.pitch) < 1e-3


@pytest.mark.parametrize("name, axis, other", [("pitch", "vx", "vy"), ("roll", "vy", "vx")])
def test_tilt_accelerates_north_for_pitch_and_east_for_roll(flight, name, axis, other):
    # After the attitude has settled (≈ 0.3 s), a = g tan(tilt) along north (pitch) / east (roll).
    early, late = at(flight, name, 1.0), at(flight, name, 2.0)
    dt = (late.time_boot_ms - early.time_boot_ms) / 1000.0
    acceleration = (getattr(late, axis) - getattr(early, axis)) / dt
    assert acceleration == pytest.approx(G * math.tan(TILT), rel=0.02)
    assert abs(getattr(late, other)) < 0.02 and abs(late.vz) < 0.05
    attitude = at(flight, name, 2.0, kind=1)
    assert (attitude.roll, attitude.pitch) == pytest.approx(SETPOINTS[name][:2], abs=2e-3)
    assert attitude.yaw == pytest.approx(0.0, abs=2e-3)


def test_plant_log_starts_at_release_and_matches_free_fall(flight):
    log = load_log(flight["log_dir"] / "plant_1.csv")
    assert log["t_s"][0] == pytest.approx(0.0, abs=1e-9)
    assert np.all(np.diff(log["t_s"]) > 0)
    assert START_Z - log["z_m"] == pytest.approx(0.5 * G * log["t_s"] ** 2, abs=1e-6)
    assert np.all(log["thrust_n"] == 0.0)


def test_release_command_releases_the_whole_fleet_at_once(tmp_path):
    """MAV_CMD_USER_1 (param1 = 1) to one vehicle releases all; disarmed vehicles then fall."""
    vehicles = [{"position_m": [5.0 * k, 0.0, START_Z]} for k in range(2)]
    mission = write_mission(tmp_path / "mission.yaml", vehicles)
    with running_plant(["--config", str(mission), "--speed", str(SPEED)], 2, tmp_path / "plant.log") as (_, clients):
        for c in clients:
            c.record.add("LOCAL_POSITION_NED")
        first, second = clients
        assert second.command(mavlink.MAV_CMD_USER_1, 0).result == mavlink.MAV_RESULT_DENIED
        assert second.command(mavlink.MAV_CMD_USER_1, 1).result == mavlink.MAV_RESULT_ACCEPTED
        releases = [wait_until(clients, lambda c=c: c.history["NAMED_VALUE_INT"], 10, "REL_MS")[0].value
                    for c in clients]
        assert releases[0] == releases[1]
        wait_until(clients, lambda: all(c.latest["LOCAL_POSITION_NED"].time_boot_ms >= releases[0] + 1000
                                        for c in clients), 20, "1 s after the release")
        for c in clients:
            for m in c.history["LOCAL_POSITION_NED"]:
                tau = max(0.0, (m.time_boot_ms - releases[0]) / 1000)
                assert m.z + START_Z == pytest.approx(0.5 * G * tau ** 2, abs=2e-3)
