"""blf_companion.flight and the companion process without sockets: pure helpers, the phase logic
and fail-safes driven through a fake link and a fake bus, and the command line.

The fake link is an ideal PX4: every command is accepted at once and takes effect (arm, modes);
the fake bus holds whatever neighbour states a test puts in it.
"""
import collections
import copy
import json
import logging
import math
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import common as M

from blf_companion import companion as C
from blf_companion import companion_cli as CLI
from blf_companion import flight as F
from blf_companion.neighbours import LossReason, MissionStart, NeighbourState, StatusFlags
from blf_companion.interfaces import AutopilotStatus, Command, CommandResult, LinkCounters, Telemetry
from blf_companion.link import Link
from blf_companion.protocol import PX4_AUTO, PX4_AUTO_LAND, PX4_AUTO_LOITER, PX4_OFFBOARD
from blf_companion.mission import load_mission
from blf_companion.runlog import controller_log_path, load_log
from blf_companion.trajectory import Helix

HOVER = [0.0, 0.0, 5.0]
MISSION = {
    "fleet": "unit",
    "duration_s": 2.0,
    "controller": {
        "gains": {axis: {"k_pos": 2.0, "k_vel": 3.0} for axis in "xyz"} | {
            "attitude": {"k_att": 20.0, "k_rate": 20.0}},
        "omega": {axis: {"track_m": 0.5, "pair_m": 0.5} for axis in "xyz"} | {"attitude_rad": 1.0},
    },
    "graph": {"complete": True},
    "reference": {"type": "hover", "point_m": HOVER},
    "vehicle_defaults": {"mass_kg": 1.0, "inertia_kgm2": [0.01, 0.01, 0.02], "max_thrust_n": 20.0,
                         "max_torque_nm": [1, 1, 0.5]},
    "vehicles": [{"id": i, "offset_m": [i - 1.0, 0, 0], "initial": {"position_m": [i - 1.0, 0, 5]}}
                 for i in (1, 2, 3)],
}


def write_mission(tmp_path, edit=None, name="mission.yaml"):
    document = copy.deepcopy(MISSION)
    if edit:
        edit(document)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(document))
    return path


# ---- pure helpers -------------------------------------------------------------------------------


def test_join_starts_at_rest_on_the_hover_point_and_ends_on_the_formation():
    helix = Helix([0, 0, 0], 4.0, 0.5, 0.0, -0.1)
    hover, join = (0.3, 3.0, -0.2), 2.0

    def blended(t):
        s = helix.sample(t)
        return F.join_reference(s.position_m, s.velocity_mps, s.acceleration_mps2, s.jerk_mps3,
                                hover, t, join)
    p, v, a, j = blended(0.0)
    assert p == pytest.approx(hover) and v == pytest.approx((0, 0, 0)) and a == pytest.approx((0, 0, 0))
    assert j == pytest.approx((0, 0, 0))      # the septic smoothstep starts with zero jerk
    s = helix.sample(join)
    assert blended(join)[0] == pytest.approx(s.position_m)
    assert blended(join)[1] == pytest.approx(s.velocity_mps)
    assert blended(0.99999 * join)[2] == pytest.approx(s.acceleration_mps2, abs=1e-3)
    # Each derivative is the finite difference of the one before it.
    for t in (0.3, 1.0, 1.7):
        h = 1e-5
        for k in range(3):
            numeric = (np.array(blended(t + h)[k]) - np.array(blended(t - h)[k])) / (2 * h)
            np.testing.assert_allclose(numeric, blended(t)[k + 1], atol=1e-5)


def test_without_a_join_the_reference_is_the_formation():
    out = F.join_reference((1, 2, 3), (4, 5, 6), (7, 8, 9), (1, 1, 1), (0, 0, 0), 0.5, 0.0)
    assert out == ((1, 2, 3), (4, 5, 6), (7, 8, 9), (1, 1, 1))


def state(vehicle_id, t, flags=StatusFlags.TRACKING, error=(0.0, 0.0, 0.0), sequence=1, position=None):
    position = position or (vehicle_id - 1.0, 0.0, 5.0)
    return NeighbourState(vehicle_id, sequence, t, position, (0.0, 0.0, 0.0), error, (0.0, 0.0, 0.0), flags)


def test_a_neighbour_holding_after_its_start_counts_as_stopped():
    latest = {2: state(2, 1.0, StatusFlags.HOLD), 3: state(3, 0.0, StatusFlags.HOLD),
              4: state(4, 1.0, StatusFlags.LANDING), 5: state(5, 1.0), 6: None}
    assert {j: F.stop_reason(s, own_started=True) for j, s in latest.items()} == {
        2: "holding", 3: None, 4: "landing", 5: None, 6: None}
    assert {F.stop_reason(s, own_started=False) for s in latest.values()} == {None}


def test_latency_summary():
    summary = F.latency_summary(np.arange(1, 101, dtype=float))
    assert summary["count"] == 100 and summary["p50_ms"] == pytest.approx(50.5)
    assert summary["p99_ms"] == pytest.approx(99.01) and summary["max_ms"] == 100
    assert math.isnan(F.latency_summary([])["p50_ms"])


# ---- the phases, with a fake autopilot and bus ------------------------------------------------


class FakeLink:
    """An ideal PX4 behind the Link interface the companion uses."""

    set_mode = Link.set_mode
    request_message = Link.request_message

    def __init__(self, release_probe=M.MAV_RESULT_TEMPORARILY_REJECTED):
        self.status = AutopilotStatus(heartbeats=1, main_mode=PX4_AUTO, sub_mode=PX4_AUTO_LOITER)
        self.counters = LinkCounters()
        self.connected, self.connects, self.target_system = True, 1, 1
        self.latest, self.release_ms = None, None
        self.round_trip_s = None                   # an ideal link: nothing to compensate
        self.release_probe = release_probe
        self.samples, self.setpoints, self.commands = [], [], []

    def command(self, command_id, *params, label=None):
        params = params + (0.0,) * (7 - len(params))
        command = Command(command_id, params, label or str(command_id))
        result = M.MAV_RESULT_ACCEPTED
        if command_id == M.MAV_CMD_COMPONENT_ARM_DISARM:
            self.status.armed = params[0] == 1
        elif command_id == M.MAV_CMD_DO_SET_MODE:
            self.status.main_mode, self.status.sub_mode = int(params[1]), int(params[2])
            if self.status.main_mode == PX4_AUTO and self.status.sub_mode == PX4_AUTO_LAND:
                self.status.armed = False          # lands at once
            if self.status.main_mode == PX4_OFFBOARD and self.release_ms is None:
                self.release_ms = round(self.latest.time_s * 1000)   # a plant releases at once
        elif command_id == M.MAV_CMD_REQUEST_MESSAGE and params[0] == M.MAVLINK_MSG_ID_NAMED_VALUE_INT:
            result = self.release_probe
        command.mav_result = result
        command.result = CommandResult.ACCEPTED if result == M.MAV_RESULT_ACCEPTED else CommandResult.REJECTED
        self.commands.append(command)
        return command

    def send_attitude_target(self, euler, rate, thrust, sample_time_s=None):
        self.setpoints.append((euler, rate, thrust))
        self.counters.setpoints_sent += 1

    def poll(self, timeout_s=0.0):
        sample = self.samples.pop(0) if self.samples else None
        if sample is not None:
            self.latest = sample
        return sample

    def close(self):
        pass


class FakeBus:
    def __init__(self, neighbours):
        self.neighbour_ids = set(neighbours)
        self.states = {}
        self.alive_ids = set(neighbours)
        self.published = []
        self.start = None
        self.received_ages = {}                   # id -> seconds since its latest sample arrived

    def latest(self, vehicle_id):
        return self.states.get(vehicle_id)

    def latest_states(self):
        return {j: self.states.get(j) for j in self.neighbour_ids}

    def alive(self, vehicle_id):
        return vehicle_id in self.alive_ids

    def ages(self):
        return {j: self.received_ages.get(j, 0.0) if j in self.states else math.inf for j in self.neighbour_ids}

    def neighbours_ready(self):
        return all(j in self.alive_ids and j in self.states for j in self.neighbour_ids)

    def lost(self):                            # as NeighbourBus.lost, with a 0.2 s timeout
        lost = {j: LossReason.TIMEOUT for j, age in self.ages().items() if age > 0.2}
        return lost | {j: LossReason.TOKEN_GONE for j in self.neighbour_ids if j not in self.alive_ids}

    def publish(self, t, position, velocity, error, error_rate, flags):
        self.published.append((t, tuple(error), flags))

    def publish_plan(self, record):           # dmpc variant: no plans in these tests
        raise AssertionError("a BLF flight published a plan")

    def latest_plans(self):
        return dict.fromkeys(self.neighbour_ids)

    def plan_counts(self):
        return {}

    def publish_start(self, autopilot_t0_s, wall_t0_s):
        self.start = MissionStart(1, autopilot_t0_s, wall_t0_s)

    def wait_for_start(self, timeout_s):
        return self.start

    def counts(self):
        return {"accepted": len(self.states)}

    def close(self):
        pass


class Flight:
    """A companion for vehicle 1 of MISSION flying a fake vehicle that sits where it is put."""

    def __init__(self, tmp_path, companion=None, vehicle_id=1, release_probe=M.MAV_RESULT_TEMPORARILY_REJECTED,
                 edit=None):
        def full_edit(document):
            document["companion"] = companion or {}
            if edit:
                edit(document)
        self.mission = load_mission(write_mission(tmp_path, full_edit))
        self.vehicle_id = vehicle_id
        self.link = FakeLink(release_probe)
        self.bus = FakeBus(self.mission.neighbours(vehicle_id))
        self.time_ms = 1000
        self.now = 0.0                            # the companion's clock [s], 10 ms per sample
        self.companion = F.VehicleFlight(self.mission, vehicle_id, self.link, self.bus, log_dir=tmp_path,
                                         duration_s=self.mission.duration_s, clock=lambda: self.now)
        self.offset = (vehicle_id - 1.0, 0.0, 0.0)

    def neighbour_states(self, flags=StatusFlags.TRACKING, t=None):
        t = self.companion.mission_time_s if t is None else t
        for j in self.bus.neighbour_ids:
            self.bus.states[j] = state(j, t, flags, sequence=self.time_ms)

    def step(self, error=(0.0, 0.0, 0.0), n=1, position=None):
        """n telemetry samples 10 ms apart, the vehicle ``error`` off its reference."""
        for _ in range(n):
            self.time_ms += 10
            self.now += 0.01
            where = position or tuple(HOVER[i] + self.offset[i] + error[i] for i in range(3))
            self.link.samples.append(Telemetry(self.time_ms / 1000.0, where, (0.0, 0.0, 0.0),
                                               (0.0, 0.0, 0.0), time.perf_counter()))
            self.companion.run_once(0.0)

    def fly_to_tracking(self):
        self.neighbour_states(StatusFlags.HOLD, t=0.0)
        for _ in range(300):
            self.step()
            if self.companion.phase is F.Phase.TRACK:
                return
        raise AssertionError(f"stuck in phase {self.companion.phase}")


def modes(link):
    return [(int(c.params[1]), int(c.params[2])) for c in link.commands if c.command == M.MAV_CMD_DO_SET_MODE]


def test_phases_run_in_order_and_the_mission_completes(tmp_path):
    flight = Flight(tmp_path, {"end_action": "hold"})
    flight.fly_to_tracking()
    assert flight.link.status.armed and flight.link.setpoints
    while flight.companion.phase is not F.Phase.DONE:
        flight.neighbour_states()
        flight.step()
    assert flight.companion.status == "completed" and flight.companion.exit_code == 0
    assert modes(flight.link) == [(PX4_OFFBOARD, 0), (PX4_AUTO, PX4_AUTO_LOITER)]
    flight.companion.close()
    log = load_log(controller_log_path(tmp_path, 1))
    assert log["t_s"][0] >= 0 and log["t_s"][-1] >= flight.mission.duration_s - 0.01
    assert np.all(np.diff(log["t_s"]) > 0)
    # A perfect vehicle on a hover reference: hover thrust m g / max thrust.
    assert log["thrust_norm"] == pytest.approx(1.0 * 9.81 / 20.0)


@pytest.mark.parametrize("policy, expected_mode", [("hold", (PX4_AUTO, PX4_AUTO_LOITER)),
                                                   ("land", (PX4_AUTO, PX4_AUTO_LAND))])
def test_a_lost_neighbour_triggers_hold_or_land(tmp_path, policy, expected_mode):
    flight = Flight(tmp_path, {"neighbour_loss_policy": policy})
    flight.fly_to_tracking()
    flight.neighbour_states()
    flight.step(n=5)
    sent = len(flight.link.setpoints)
    flight.bus.alive_ids.discard(3)            # vehicle 3's token disappears
    flight.step()                              # seen before the step: no setpoint leaves
    assert len(flight.link.setpoints) == sent
    assert modes(flight.link)[-1] == expected_mode
    assert flight.companion.status == "failsafe" and flight.companion.exit_code == 1
    flight.step(n=5)
    assert len(flight.link.setpoints) == sent  # no setpoint after the fail-safe
    assert [e["kind"] for e in flight.companion.events][-3:] == ["neighbour_lost", "failsafe", "failsafe_ack"]


@pytest.mark.parametrize("stale", ["sample time", "receive time"])
def test_no_setpoint_is_computed_from_a_stale_neighbour_sample(tmp_path, stale):
    """After a stall the ring may still hold what arrived before it (old sample times), or
    nothing new may have arrived (old receive times): either way the fail-safe comes first."""
    flight = Flight(tmp_path)
    flight.fly_to_tracking()
    for _ in range(80):                        # 0.8 s of tracking
        flight.neighbour_states()
        flight.step()
    sent = len(flight.link.setpoints)
    t = flight.companion.mission_time_s
    if stale == "sample time":
        flight.neighbour_states(t=t - 0.6)     # 0.6 s behind our clock, read just now
    else:
        flight.bus.received_ages[2] = 0.25     # > neighbour_timeout_s (0.2 s)
    flight.step()
    assert len(flight.link.setpoints) == sent
    assert modes(flight.link)[-1] == (PX4_AUTO, PX4_AUTO_LOITER)
    assert [e["kind"] for e in flight.companion.events][-3:] == ["neighbour_lost", "failsafe", "failsafe_ack"]


def test_a_neighbour_that_has_not_heard_the_start_counts_as_measured_when_its_record_arrived(tmp_path):
    """A neighbour whose release came late (a lossy link) stamps its fresh records 0, its error
    against its reference at t = 0. At our t its error is that less the reference's motion since
    (exactly the record a started neighbour would send), not that carried over t at its rate
    (which adds the neighbour's velocity times t)."""
    speed = 0.2                                    # [m/s] along x: the reference, we and they fly it

    def line(document):
        document["reference"] = {"type": "line", "start_m": HOVER, "velocity_mps": [speed, 0.0, 0.0]}
    setpoints = {}
    for case in ("started", "not started"):
        (tmp_path / case.replace(" ", "_")).mkdir()
        flight = Flight(tmp_path / case.replace(" ", "_"), edit=line)
        flight.fly_to_tracking()
        for _ in range(15):                        # 0.15 s into the mission, on our reference
            flight.neighbour_states()
            t_next = flight.companion.mission_time_s + 0.01
            flight.step(position=(HOVER[0] + speed * t_next, HOVER[1], HOVER[2]))
        t_next = flight.companion.mission_time_s + 0.01      # the step below
        for j in flight.bus.neighbour_ids:         # each 5 mm ahead of its slot, moving with the reference
            held = case == "not started"           # its reference held at t = 0: speed t behind
            error = (0.005 + (speed * t_next if held else 0.0), 0.0, 0.0)
            flight.bus.states[j] = NeighbourState(j, 99, 0.0 if held else t_next, (j - 1.0, 0.0, 5.0),
                                                  (speed, 0.0, 0.0), error, (0.0, 0.0, 0.0),
                                                  StatusFlags.HOLD if held else StatusFlags.TRACKING)
        sent = len(flight.link.setpoints)
        flight.step(position=(HOVER[0] + speed * t_next, HOVER[1], HOVER[2]))
        assert len(flight.link.setpoints) == sent + 1 and flight.companion.phase is F.Phase.TRACK
        setpoints[case] = flight.link.setpoints[-1]
    assert 0.001 < abs(setpoints["started"][0][1]) < 0.5      # the pair terms tilt it, short of the limit
    assert setpoints["not started"][0] == pytest.approx(setpoints["started"][0], abs=1e-6)
    assert setpoints["not started"][2] == pytest.approx(setpoints["started"][2], abs=1e-6)


def test_a_neighbour_not_yet_engaged_adds_no_pair_terms(tmp_path):
    """Before it engages, a neighbour's error is relative to a reference it does not fly."""
    flight = Flight(tmp_path)
    flight.neighbour_states(StatusFlags.HOLD, t=0.0)
    flight.bus.states[3] = state(3, 0.0, StatusFlags(0), error=(0.0, 0.0, -0.8))   # taking off
    for _ in range(300):
        flight.step()
        if flight.link.setpoints:
            break
    assert flight.link.setpoints[-1][0][:2] == pytest.approx((0.0, 0.0), abs=1e-9)
    assert flight.link.setpoints[-1][2] == pytest.approx(1.0 * 9.81 / 20.0)


def test_continue_policy_drops_the_lost_neighbours_terms_and_flies_on(tmp_path):
    flight = Flight(tmp_path, {"neighbour_loss_policy": "continue"})
    flight.fly_to_tracking()
    # Vehicle 3's error differs from ours: its pair term pulls on vehicle 1 while it is used.
    flight.neighbour_states()
    flight.bus.states[3] = state(3, flight.companion.mission_time_s, error=(0.2, 0.0, 0.0))
    flight.step()
    pulled = flight.link.setpoints[-1]
    flight.bus.alive_ids.discard(3)
    flight.step()                              # the loss is noticed
    flight.step()                              # the first step without vehicle 3
    assert flight.companion.neighbours == {2} and flight.companion.phase is F.Phase.TRACK
    assert flight.link.setpoints[-1] != pulled
    # With only on-target neighbours left, vehicle 1 on target gets a level attitude.
    assert flight.link.setpoints[-1][0][:2] == pytest.approx((0.0, 0.0), abs=1e-9)
    assert any(e["kind"] == "policy" and "WITHOUT" in e["detail"] for e in flight.companion.events)


def test_a_neighbour_that_stops_tracking_counts_as_lost(tmp_path):
    flight = Flight(tmp_path)
    flight.fly_to_tracking()
    flight.neighbour_states()
    flight.step(n=3)
    flight.bus.states[2] = state(2, flight.companion.mission_time_s, StatusFlags.HOLD, sequence=10 ** 6)
    flight.step()
    assert modes(flight.link)[-1] == (PX4_AUTO, PX4_AUTO_LOITER)
    (lost,) = [e for e in flight.companion.events if e["kind"] == "neighbour_lost"]
    assert lost["detail"] == "vehicle 2 (holding)"


def test_neighbours_ending_first_are_not_losses(tmp_path):
    flight = Flight(tmp_path, {"end_action": "hold"})
    flight.fly_to_tracking()
    while flight.companion.mission_time_s < flight.mission.duration_s - 0.05:
        flight.neighbour_states()
        flight.step()
    flight.bus.alive_ids.clear()               # both neighbours already held and exited
    while flight.companion.phase is not F.Phase.DONE:
        flight.step()
    assert (flight.companion.status, flight.companion.exit_code) == ("completed", 0)
    assert not [e for e in flight.companion.events if e["kind"] == "neighbour_lost"]


def test_breach_holds_and_margin_warning_is_logged_once(tmp_path, caplog):
    flight = Flight(tmp_path)
    flight.fly_to_tracking()
    caplog.set_level(logging.WARNING)
    for error in (0.48, 0.485, 0.49):          # margins 4 %, 3 %, 2 % of Omega = 0.5 m
        flight.neighbour_states()
        flight.step(error=(error, 0.0, 0.0))
    assert [e["kind"] for e in flight.companion.events].count("margin_warning") == 1
    assert flight.companion.phase is F.Phase.TRACK
    flight.neighbour_states()
    flight.step(error=(0.6, 0.0, 0.0))          # beyond the tracking barrier
    assert modes(flight.link)[-1] == (PX4_AUTO, PX4_AUTO_LOITER)
    assert any(e["kind"] == "failsafe" and "breach" in e["detail"] for e in flight.companion.events)


def test_non_finite_telemetry_is_never_sent_and_holds(tmp_path):
    flight = Flight(tmp_path)
    flight.fly_to_tracking()
    flight.neighbour_states()
    sent = len(flight.link.setpoints)
    flight.step(position=(math.nan, 0.0, 5.0))
    assert len(flight.link.setpoints) == sent
    assert modes(flight.link)[-1] == (PX4_AUTO, PX4_AUTO_LOITER)


def test_stop_request_in_flight_holds_and_exits_zero(tmp_path):
    flight = Flight(tmp_path, {"stop_action": "hold"})
    flight.fly_to_tracking()
    flight.companion.stop.set()
    flight.neighbour_states()
    flight.step(n=2)
    assert modes(flight.link)[-1] == (PX4_AUTO, PX4_AUTO_LOITER)
    assert flight.companion.phase is F.Phase.DONE
    assert (flight.companion.status, flight.companion.exit_code) == ("stopped", 0)
    acks = [e["detail"] for e in flight.companion.events if e["kind"] == "stop_ack"]
    assert acks == ["hold confirmed"]                  # the HEARTBEAT showed AUTO.LOITER


@pytest.mark.parametrize("action, answer", [("hold", M.MAV_RESULT_DENIED), ("land", None)])
def test_a_stop_whose_hold_or_land_is_not_confirmed_says_so(tmp_path, action, answer):
    flight = Flight(tmp_path, {"stop_action": action})
    flight.fly_to_tracking()
    accept = flight.link.command

    def modes_unanswered(command_id, *params, label=None):
        if command_id != M.MAV_CMD_DO_SET_MODE:
            return accept(command_id, *params, label=label)
        command = Command(command_id, params, label)     # denied, or no COMMAND_ACK yet
        if answer is not None:
            command.result, command.mav_result = CommandResult.REJECTED, answer
        return command

    flight.link.command = modes_unanswered
    flight.companion.stop.set()
    for _ in range(int(F.STOP_TIMEOUT_S / 0.01) + 20):       # bounded: past STOP_TIMEOUT_S
        flight.neighbour_states()
        flight.step()
        if flight.companion.phase is F.Phase.DONE:
            break
    (ack,) = [e["detail"] for e in flight.companion.events if e["kind"] == "stop_ack"]
    assert ack == (f"hold failed: hold rejected (MAV_RESULT {answer})" if answer is not None
                   else f"land not confirmed within {F.STOP_TIMEOUT_S:g} s (no COMMAND_ACK)")
    assert flight.companion.phase is F.Phase.DONE


def test_real_state_outside_the_barrier_is_refused_before_arming(tmp_path):
    flight = Flight(tmp_path)
    flight.step(position=(0.0, 0.0, 5.7))       # 0.7 m above the reference, Omega_z = 0.5 m
    flight.step()
    assert (flight.companion.status, flight.companion.exit_code) == ("refused", 2)
    assert not flight.link.status.armed and not flight.link.setpoints
    assert "vehicle 1 z" in flight.companion.events[-1]["detail"]


def test_pair_precondition_is_checked_with_the_neighbours_real_positions(tmp_path):
    flight = Flight(tmp_path)
    flight.neighbour_states(StatusFlags(0), t=0.0)
    flight.bus.states[2] = state(2, 0.0, StatusFlags(0), position=(1.6, 0.0, 5.0))  # e_2x = 0.6
    flight.step(n=5)
    assert flight.companion.status == "refused"
    assert "vehicle 2 x" in flight.companion.events[-1]["detail"]


def test_preflight_refuses_a_start_no_vehicle_could_brake_from(tmp_path):
    # Neighbour 2 is measured flying 5 m/s towards its x barrier, 0.5 m away: stopping needs
    # 25 m/s², the 35° tilt limit gives 6.9: the feasibility check (validate's) refuses.
    flight = Flight(tmp_path)
    flight.neighbour_states(StatusFlags(0), t=0.0)
    flight.bus.states[2] = NeighbourState(2, 1, 0.0, (1.0, 0.0, 5.0), (5.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                                          (5.0, 0.0, 0.0), StatusFlags(0))
    flight.step(n=5)
    assert (flight.companion.status, flight.companion.exit_code) == ("refused", 2)
    assert not flight.link.status.armed and not flight.link.setpoints
    assert "braking" in flight.companion.events[-1]["detail"]


def test_bus_start_is_announced_by_the_lowest_id_once_the_fleet_waits(tmp_path):
    flight = Flight(tmp_path, release_probe=M.MAV_RESULT_UNSUPPORTED,
                    companion={"start": "auto", "start_delay_s": 0.0})
    flight.fly_to_tracking()
    assert flight.companion.start_mode == "bus"
    assert flight.bus.start is not None and flight.bus.start.sender_id == 1
    assert flight.companion.t0_autopilot_s == pytest.approx(flight.bus.start.autopilot_t0_s, abs=0.05)


def test_a_follower_waits_for_the_announced_start(tmp_path):
    flight = Flight(tmp_path, vehicle_id=2, companion={"start": "bus"})
    flight.neighbour_states(StatusFlags.HOLD, t=0.0)
    flight.step(n=100)
    assert flight.companion.phase is F.Phase.WAIT_START and flight.bus.start is None
    flight.bus.start = MissionStart(1, 0.0, time.time() + 0.05)
    deadline = time.monotonic() + 5
    while flight.companion.phase is F.Phase.WAIT_START and time.monotonic() < deadline:
        flight.step()
    assert flight.companion.phase is F.Phase.TRACK


# ---- options and the command line -------------------------------------------------------------


def test_options_come_from_the_mission_and_the_flags_override_them(tmp_path):
    def edit(document):
        document["vehicles"][1]["zenoh"] = {"listen": ["tcp/127.0.0.1:7000"], "connect": ["tcp/10.0.0.1:7"]}
        document["companion"] = {"log_dir": str(tmp_path / "logs")}
    mission = load_mission(write_mission(tmp_path, edit))
    options = C.resolve_options(mission, 2, environ={})
    assert options.autopilot_url == "udpin:127.0.0.1:14541"
    assert options.bus.listen == ("tcp/127.0.0.1:7000",) and options.bus.connect == ("tcp/10.0.0.1:7",)
    assert options.bus.multicast_scouting is False
    assert options.log_dir == tmp_path / "logs" and options.signing_key is None
    assert options.duration_s == mission.duration_s
    options = C.resolve_options(mission, 2, autopilot_url="tcp:1.2.3.4:5760", zenoh_listen=["tcp/a:1"],
                                zenoh_config=str(tmp_path / "z.json5"), log_dir=tmp_path / "x",
                                duration_s=3.0, environ={"BLF_MAVLINK_KEY": "ab" * 32})
    assert options.autopilot_url == "tcp:1.2.3.4:5760" and options.bus.listen == ("tcp/a:1",)
    assert options.bus.zenoh_config_file == str(tmp_path / "z.json5")
    assert options.bus.multicast_scouting is None        # the file decides
    assert options.log_dir == tmp_path / "x" and options.duration_s == 3.0
    assert options.signing_key == bytes.fromhex("ab" * 32)
    default = C.resolve_options(load_mission(write_mission(tmp_path, name="plain.yaml")), 1, environ={})
    assert default.log_dir.as_posix() == "runs/unit"


def test_help_explains_every_flag(capsys):
    parser = CLI.build_parser()
    with pytest.raises(SystemExit) as exit_info:
        CLI.main(["--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for action in parser._actions:
        for option in action.option_strings:
            assert option in text
        assert action.help, action.option_strings
    assert "BLF_MAVLINK_KEY" in text and "Exit status" in text


@pytest.mark.parametrize("args, message", [
    (["--vehicle", "9"], "no vehicle 9"),
    (["--vehicle", "1", "--duration", "-1"], "--duration"),
    (["--vehicle", "1", "--signing-key-file", "/nonexistent/key"], "signing key file"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, args, message):
    config = write_mission(tmp_path)
    assert CLI.main(["--config", str(config), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err


def test_invalid_mission_exits_2(tmp_path, capsys):
    config = write_mission(tmp_path, lambda d: d.update(companion={"neighbour_loss_policy": "panic"}))
    assert CLI.main(["--config", str(config), "--vehicle", "1"]) == 2
    assert "companion.neighbour_loss_policy" in capsys.readouterr().err


def test_no_autopilot_exits_3_after_the_connect_timeout(tmp_path):
    """Nothing was commanded: EXIT_NOT_STARTED, the exit a service unit may restart."""
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    config = write_mission(tmp_path, lambda d: d.update(companion={"connect_timeout_s": 0.5}))
    started = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "blf_companion.companion_cli", "--config", str(config),
                             "--vehicle", "1", "--autopilot-url", f"udpin:127.0.0.1:{port}",
                             "--log-dir", str(tmp_path / "run")], capture_output=True, text=True, timeout=60)
    assert result.returncode == F.EXIT_NOT_STARTED == 3
    assert "no HEARTBEAT from system 1" in result.stderr
    assert time.monotonic() - started < 30
    summary = (tmp_path / "run" / "companion_1.json").read_text()
    assert '"status": "aborted"' in summary


def test_autopilot_port_in_use_exits_2_without_a_traceback(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as busy:
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
        config = write_mission(tmp_path)
        result = subprocess.run([sys.executable, "-m", "blf_companion.companion_cli", "--config", str(config),
                                 "--vehicle", "1", "--autopilot-url", f"udpin:127.0.0.1:{port}",
                                 "--log-dir", str(tmp_path / "run")], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "cannot open the autopilot link" in result.stderr and "Traceback" not in result.stderr


# ---- several vehicles in one process --------------------------------------------------------


def test_autopilot_urls_plain_for_one_vehicle_id_equals_url_for_several():
    assert CLI.autopilot_urls(None, [1, 2]) == {1: None, 2: None}
    assert CLI.autopilot_urls(["udpin:127.0.0.1:14540"], [1]) == {1: "udpin:127.0.0.1:14540"}
    assert CLI.autopilot_urls(["2=udpin:127.0.0.1:14541", "1=/dev/ttyACM0,921600"], [1, 2]) == {
        1: "/dev/ttyACM0,921600", 2: "udpin:127.0.0.1:14541"}
    with pytest.raises(ValueError, match="give ID=URL"):
        CLI.autopilot_urls(["udpin:127.0.0.1:14540"], [1, 2])
    with pytest.raises(ValueError, match="vehicle 3 is not one of --vehicle"):
        CLI.autopilot_urls(["3=udpin:127.0.0.1:14540"], [1, 2])


@pytest.mark.parametrize("extra, message", [
    (["--vehicle", "1"], "given twice"),
    (["--vehicle", "2", "--zenoh-listen", "tcp/127.0.0.1:7447"], "--zenoh-listen takes one --vehicle"),
    (["--vehicle", "2", "--autopilot-url", "udpin:127.0.0.1:14540"], "give ID=URL"),
])
def test_several_vehicles_bad_flags_exit_2_with_one_line(tmp_path, capsys, extra, message):
    path = write_mission(tmp_path)
    assert CLI.main(["--config", str(path), "--vehicle", "1", *extra, "--log-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


class SharedProcessLink(FakeLink):
    """A FakeLink with what run_several needs: a file descriptor to watch, and close()."""

    def __init__(self, fail_with=None, on_fail=None):
        super().__init__()
        self._pair = socket.socketpair()
        self.fail_with, self.on_fail = fail_with, on_fail

    def fileno(self):
        return self._pair[0].fileno()

    def poll(self, timeout_s=0.0):
        if self.fail_with is not None:
            self.on_fail()
            raise self.fail_with
        return super().poll(timeout_s)

    def close(self):
        for s in self._pair:
            s.close()


def test_a_vehicle_whose_loop_raises_is_aborted_and_the_others_fly_on(tmp_path):
    mission = load_mission(write_mission(tmp_path))
    stop = C.threading.Event()
    links = {1: SharedProcessLink(), 2: SharedProcessLink(RuntimeError("decoder bug"), stop.set)}
    options = {vid: C.Options(autopilot_url="fake", bus=None, log_dir=tmp_path, duration_s=mission.duration_s)
               for vid in links}
    status = C.run_several(mission, options, link_factory=lambda m, vid, o: links[vid],
                           bus_factory=lambda m, vid, o: FakeBus(m.neighbours(vid)), stop=stop)
    summaries = {vid: json.loads((tmp_path / f"companion_{vid}.json").read_text()) for vid in links}
    # It crashed before commanding anything: not started (a service may retry it).
    assert summaries[2]["status"] == "aborted" and summaries[2]["exit_code"] == F.EXIT_NOT_STARTED
    assert any("RuntimeError: decoder bug" in e["detail"] for e in summaries[2]["events"])
    assert summaries[1]["status"] == "stopped" and summaries[1]["exit_code"] == 0   # the stop, not the crash
    assert status == F.EXIT_NOT_STARTED       # the worse of the two (0 and 3)


class ReadableLink(SharedProcessLink):
    """A SharedProcessLink that has telemetry only when some arrived: a byte on its socket."""

    def arrive(self):
        self._pair[1].send(b"t")

    def poll(self, timeout_s=0.0):
        try:
            self._pair[0].recv(64, socket.MSG_DONTWAIT)
        except BlockingIOError:
            return None
        return Telemetry(0.01, (0.0, 0.0, 5.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), time.perf_counter())


def test_telemetry_that_arrives_during_the_bookkeeping_is_answered_before_the_rest_of_it(tmp_path, monkeypatch):
    """run_several answers every vehicle whose telemetry is in, then records one vehicle at a time,
    looking for telemetry between two: a vehicle's new sample is answered before the other
    vehicles' log rows, and each vehicle's answer is recorded before its next one."""
    mission = load_mission(write_mission(tmp_path))
    stop = C.threading.Event()
    links = {vid: ReadableLink() for vid in (1, 2, 3)}
    calls = []                                  # (vehicle, "answer" | "record"), in call order
    injected = []                               # where in calls vehicle 3's sample arrived
    answer, finish = F.VehicleFlight.answer_telemetry, F.VehicleFlight.finish_iteration

    def answer_logged(self, timeout_s):
        calls.append((self.vehicle_id, "answer"))
        return answer(self, timeout_s)

    def finish_logged(self, result):
        calls.append((self.vehicle_id, "record"))
        if not injected and len(calls) > 20 and calls[-4:] == [(1, "answer"), (2, "answer"), (3, "answer"),
                                                               (1, "record")]:
            injected.append(len(calls))
            links[3].arrive()                  # vehicle 3's sample, while 2 and 3 wait for their rows
        if len(calls) > 100:
            stop.set()
        return finish(self, result)

    monkeypatch.setattr(F.VehicleFlight, "answer_telemetry", answer_logged)
    monkeypatch.setattr(F.VehicleFlight, "finish_iteration", finish_logged)
    options = {vid: C.Options(autopilot_url="fake", bus=None, log_dir=tmp_path, duration_s=mission.duration_s)
               for vid in links}
    C.run_several(mission, options, link_factory=lambda m, vid, o: links[vid],
                  bus_factory=lambda m, vid, o: FakeBus(m.neighbours(vid)), stop=stop)
    assert injected, "the three were never answered in one wake"
    after = calls[injected[0]:]
    # vehicle 3's row first (its previous answer), then its new answer, then vehicle 2's row
    assert after[:3] == [(3, "record"), (3, "answer"), (2, "record")]
    for vid in links:                          # answer, record, answer, record, ...
        own = [kind for v, kind in calls if v == vid]
        assert own[::2] == ["answer"] * len(own[::2]) and own[1::2] == ["record"] * len(own[1::2])


class CountingBus(FakeBus):
    """A FakeBus that counts the reads the flight makes of it."""

    def __init__(self, neighbours):
        super().__init__(neighbours)
        self.reads = collections.Counter()

    def latest_states(self):
        self.reads["latest_states"] += 1
        return super().latest_states()

    def lost(self):
        self.reads["lost"] += 1
        return super().lost()


def test_the_neighbours_are_judged_once_per_tracking_step_and_between_samples(tmp_path):
    flight = Flight(tmp_path)
    flight.bus = flight.companion.bus = CountingBus(flight.mission.neighbours(1))
    flight.fly_to_tracking()
    flight.neighbour_states()
    flight.bus.reads.clear()
    flight.step(n=10)
    # one reading and one loss decision per step: the phase logic after it does not redo them
    assert flight.bus.reads == {"latest_states": 10, "lost": 10}
    flight.companion.run_once(0.0)             # an iteration without a sample still judges them
    assert flight.bus.reads == {"latest_states": 11, "lost": 11}
    flight.bus.alive_ids.discard(3)            # a loss between samples: the phase logic finds it
    flight.companion.run_once(0.0)
    assert flight.companion.phase is F.Phase.FAILSAFE
    assert [e["kind"] for e in flight.companion.events][-2:] == ["neighbour_lost", "failsafe"]
