"""blf-companion processes flying the real sim_plant over loopback (the issue's Done-when).

Every test starts sim-plant and one or more ``python -m blf_companion.companion`` processes on
ports no other test uses (free loopback UDP/TCP ports found by binding), Zenoh on explicit
tcp/127.0.0.1 endpoints with multicast scouting off, then judges the run from the files it
leaves: the controller CSVs, the plant CSVs, the companions' JSON summaries, events and logs,
and the tlogs.
"""
from __future__ import annotations

import copy
import json
import math
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
import zenoh
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from blf_companion.bus import NeighbourState, StatusFlags, state_key
from blf_companion.tools.fleet import free_tcp_ports
from blf_companion.runlog import (PLANT_SUMMARY_FILE, controller_log_path, events_log_path, load_log, plant_log_path,
                                  read_events)
from sim_plant.client import bind_consecutive, start_plant
from waiting import wait_for

ROOT = Path(__file__).resolve().parents[1]
PAPER = yaml.safe_load((ROOT / "configs" / "paper_3quads.yaml").read_text())


class Sitl:
    """One plant and its companions on private loopback ports, logs in ``run``."""

    def __init__(self, tmp_path, mission: dict, speed: float, companion: dict | None = None):
        self.run = tmp_path / "run"
        self.run.mkdir()
        self.mission = copy.deepcopy(mission)
        self.ids = [v["id"] for v in self.mission["vehicles"]]
        udp = bind_consecutive(len(self.ids))             # the companions' telemetry ports
        plant_udp = bind_consecutive(len(self.ids))       # the plant's listen ports (another range)
        self.udp_base = udp[0].getsockname()[1]
        self.plant_udp_base = plant_udp[0].getsockname()[1]
        for s in udp + plant_udp:
            s.close()
        self.zenoh_ports = free_tcp_ports(len(self.ids))
        for k, vehicle in enumerate(self.mission["vehicles"]):
            vehicle["autopilot_url"] = f"udpin:127.0.0.1:{self.udp_base + k}"
            vehicle["zenoh"] = {"listen": [f"tcp/127.0.0.1:{self.zenoh_ports[k]}"],
                                "connect": [f"tcp/127.0.0.1:{p}" for p in self.zenoh_ports[:k]]}
        self.mission["companion"] = {"log_dir": str(self.run), **(companion or {})}
        self.config = tmp_path / "mission.yaml"
        self.config.write_text(yaml.safe_dump(self.mission))
        self.speed = speed
        self.plant = None
        self.companions: dict[int, subprocess.Popen] = {}
        self.plant_starts = 0

    @property
    def zenoh_endpoints(self):
        return [f"tcp/127.0.0.1:{p}" for p in self.zenoh_ports]

    def start_plant(self, *extra):
        self.plant_starts += 1
        self.plant = start_plant(["--config", str(self.config), "--speed", str(self.speed),
                                  "--log-dir", str(self.run), *extra], self.udp_base,
                                 self.run / f"plant{self.plant_starts}.log", listen_port_base=self.plant_udp_base)
        return self.plant

    def plant_port(self, vehicle_index=0):
        """The UDP port the plant's vehicle listens on (the plant is started on plant_udp_base)."""
        return self.plant_udp_base + vehicle_index

    def start_companion(self, vehicle_id, *extra, env=None):
        self.companions[vehicle_id] = subprocess.Popen(
            [sys.executable, "-m", "blf_companion.companion_cli", "--config", str(self.config),
             "--vehicle", str(vehicle_id), *extra],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        return self.companions[vehicle_id]

    def start_all(self, *extra):
        self.start_plant()
        for vehicle_id in self.ids:
            self.start_companion(vehicle_id, *extra)

    def wait_companions(self, timeout, ids=None):
        deadline = time.monotonic() + timeout
        return {i: self.companions[i].wait(timeout=max(0.1, deadline - time.monotonic()))
                for i in (ids or self.ids)}

    def companion_log(self, vehicle_id):
        path = self.run / f"companion_{vehicle_id}.log"
        return path.read_text() if path.exists() else ""

    def summary(self, vehicle_id):
        return json.loads((self.run / f"companion_{vehicle_id}.json").read_text())

    def plant_mode_changes(self):
        """{vehicle id: [(from, to, why), ...]} from the plant's summary (written as it exits)."""
        vehicles = json.loads((self.run / PLANT_SUMMARY_FILE).read_text())["vehicles"]
        return {int(v): [(c["from"], c["to"], c["why"]) for c in s["mode_changes"]] for v, s in vehicles.items()}

    def tlog(self, vehicle_id, message_type):
        """The messages of ``message_type`` in the vehicle's tlog so far (sent and heard, in order;
        ``_timestamp`` is the UNIX time [s] the companion stamped; flushed every half second)."""
        tlog = mavutil.mavlink_connection(str(self.run / f"mavlink_{vehicle_id}.tlog"))
        try:
            return list(iter(lambda: tlog.recv_match(type=message_type), None))
        finally:
            tlog.close()

    def events(self, vehicle_id, kind):
        return [e for e in self.summary(vehicle_id)["events"] if e["kind"] == kind]

    def live_events(self, vehicle_id, kind):
        """The vehicle's events of ``kind`` so far (events_<id>.jsonl, written as they happen)."""
        return [e for e in read_events(events_log_path(self.run, vehicle_id)) if e["kind"] == kind]

    def controller(self, vehicle_id):
        return load_log(controller_log_path(self.run, vehicle_id))

    def plant_csv(self, vehicle_id):
        return load_log(plant_log_path(self.run, vehicle_id))

    def tracking(self, vehicle_id):
        return bool(self.live_events(vehicle_id, "start"))          # mission time zero: TRACK begins

    def close(self):
        for process in [*self.companions.values(), self.plant]:
            if process is not None and process.poll() is None:
                process.kill()
                process.wait(timeout=10)


@pytest.fixture
def sitl_factory(tmp_path):
    made = []

    def make(mission, speed, companion=None):
        made.append(Sitl(tmp_path, mission, speed, companion))
        return made[-1]
    yield make
    for sitl in made:
        sitl.close()


def paper(vehicle_ids=(1, 2, 3), duration=10.0):
    """The paper mission (current gains) with a subset of its vehicles and a shorter duration."""
    mission = copy.deepcopy(PAPER)
    mission["vehicles"] = [v for v in mission["vehicles"] if v["id"] in vehicle_ids]
    mission["duration_s"] = duration
    return mission


def error_norm(log):
    return np.sqrt(log["ex_m"] ** 2 + log["ey_m"] ** 2 + log["ez_m"] ** 2)


def assert_safe_and_converged(sitl, duration):
    """Every row inside every barrier; errors at the end a small fraction of the initial ones."""
    for vehicle_id in sitl.ids:
        log = sitl.controller(vehicle_id)
        assert log["t_s"][0] < 0.05 and log["t_s"][-1] >= duration - 0.05, vehicle_id
        assert np.all(log["margin_min"] > 0) and not np.any(log["breach"]), vehicle_id
        error = error_norm(log)
        final = error[log["t_s"] > duration - 1.0]
        # Initial errors are 0.1 m (e_y); converged = the last second below 10 % of that.
        assert error[0] > 0.05 and final.max() < 0.1 * error[0], (vehicle_id, error[0], final.max())


def min_pairwise_distance(sitl):
    logs = {i: sitl.plant_csv(i) for i in sitl.ids}
    rows = min(len(log) for log in logs.values())
    positions = {i: np.column_stack([log["x_m"][:rows], log["y_m"][:rows], log["z_m"][:rows]])
                 for i, log in logs.items()}
    return min(np.linalg.norm(positions[i] - positions[j], axis=1).min()
               for a, i in enumerate(sitl.ids) for j in sitl.ids[a + 1:])


# ---------------------------------------------------------------------------------------------


def test_one_companion_takes_off_hovers_and_tracks_a_step(sitl_factory):
    """Ground start: takeoff, join into a hover, a 0.4 m step east, land, disarm."""
    mission = paper(vehicle_ids=(1,), duration=7.0)
    mission["controller"]["omega"].update({"x": {"track_m": 0.6, "pair_m": 0.6},
                                           "y": {"track_m": 0.3, "pair_m": 0.3},
                                           "z": {"track_m": 0.3, "pair_m": 0.3}})
    hover, step = [0.0, 0.0, 1.5], [0.4, 0.0, 1.5]
    # A step smoothed over 0.5 s (mean 0.8 m/s), starting at mission time 3 s.
    mission["reference"] = {"type": "waypoints", "points_m": [hover, step], "speed_mps": 0.8,
                            "start_time_s": 3.0}
    mission["vehicles"][0].update(offset_m=[0, 0, 0], initial={"position_m": [0.0, 0.0, 0.0]})
    mission["simulation"]["ground_z_m"] = 0.0
    sitl = sitl_factory(mission, speed=3.0, companion={"takeoff_altitude_m": 1.5, "join_s": 1.5,
                                                        "end_action": "land"})
    sitl.start_all()
    assert sitl.wait_companions(timeout=60) == {1: 0}
    summary = sitl.summary(1)
    assert summary["status"] == "completed"
    log = sitl.controller(1)
    assert np.all(log["margin_min"] > 0)
    # Hovering before the step: within 2 cm of the hover point.
    before = (log["t_s"] > 2.0) & (log["t_s"] < 3.0)
    assert np.abs(np.column_stack([log["x_m"], log["y_m"], log["z_m"]])[before] - hover).max() < 0.02
    # The step: the x error grows while the reference moves, then settles within 2 cm at the target.
    during = (log["t_s"] > 3.0) & (log["t_s"] < 3.5)
    after = log["t_s"] > 5.5
    assert np.abs(log["ex_m"][during]).max() > 0.02
    assert np.abs(log["x_m"][after] - step[0]).max() < 0.02
    assert np.abs(log["z_m"][after] - step[2]).max() < 0.02
    text = sitl.companion_log(1)
    order = ["takeoff complete", "-> engaged", "phase: wait for start -> track", "end: mission time",
             "landed and disarmed", "finish: completed"]
    positions = [text.find(marker) for marker in order]
    assert all(p >= 0 for p in positions) and positions == sorted(positions), positions


def test_three_companions_fly_the_paper_formation_with_the_safe_sets_held(sitl_factory):
    duration = 10.0
    # Speed 1: the paper's transient (e_y(0) at 40 % of its barrier) saturates the tilt, and the
    # setpoint timing jitter of a faster plant on two shared cores can tip it over (README).
    sitl = sitl_factory(paper(duration=duration), speed=1.0, companion={"end_action": "hold"})
    sitl.start_all()
    assert sitl.wait_companions(timeout=90) == {1: 0, 2: 0, 3: 0}
    assert_safe_and_converged(sitl, duration)
    # The formation: a vertical column 0.5 m apart (offsets), still at the end.
    end = {i: sitl.controller(i) for i in sitl.ids}
    assert end[2]["z_m"][-1] - end[1]["z_m"][-1] == pytest.approx(0.5, abs=0.01)
    assert end[3]["z_m"][-1] - end[2]["z_m"][-1] == pytest.approx(0.5, abs=0.01)
    for i in sitl.ids:
        summary = sitl.summary(i)
        assert summary["start"] == "plant" and summary["status"] == "completed"
        assert summary["bus"]["accepted"] > 0
        log = sitl.controller(i)
        # Every setpoint carries its latency and the age of the neighbour samples it used.
        assert np.all(log["sample_age_ms"] > 0) and np.all(log["compute_us"] > 0)
        assert np.all(np.isfinite(log["neighbour_age_max_ms"]))


def test_killed_neighbour_makes_the_others_hold_within_half_a_second(sitl_factory):
    sitl = sitl_factory(paper(duration=6.0), speed=1.0,
                        companion={"end_action": "hold", "neighbour_loss_policy": "hold"})
    sitl.start_all()
    wait_for(lambda: all(sitl.tracking(i) for i in sitl.ids), 40, "all three tracking")
    wait_for(lambda: len(sitl.controller(1)) > 150, 20, "1.5 s of tracking")   # flushed each second
    killed_at = time.time()
    sitl.companions[3].send_signal(signal.SIGKILL)
    codes = sitl.wait_companions(timeout=30, ids=[1, 2])
    assert codes == {1: 1, 2: 1}             # the mission failed: fail-safe
    for i in (1, 2):
        (lost,) = sitl.events(i, "neighbour_lost")
        assert "vehicle 3" in lost["detail"]
        (ack,) = sitl.events(i, "failsafe_ack")
        assert "hold accepted" in ack["detail"]
        assert lost["wall_time_s"] - killed_at < 0.5 and ack["wall_time_s"] - killed_at < 0.5, (
            lost["wall_time_s"] - killed_at, ack["wall_time_s"] - killed_at)
    sitl.plant.send_signal(signal.SIGTERM)
    sitl.plant.wait(timeout=10)
    changes = sitl.plant_mode_changes()
    assert ("OFFBOARD", "HOLD", "commanded") in changes[1]
    assert ("OFFBOARD", "HOLD", "commanded") in changes[2]
    assert ("OFFBOARD", "HOLD", "setpoint loss") in changes[3]     # the killed one's autopilot
    # Nothing collides: the column is 0.5 m apart; nobody came within 0.3 m of another.
    assert min_pairwise_distance(sitl) > 0.3


@pytest.mark.parametrize("link_loss", ["exit", "wait"])
def test_plant_killed_the_companion_stops_streaming_within_a_second(sitl_factory, link_loss):
    sitl = sitl_factory(paper(vehicle_ids=(1,), duration=60.0), speed=1.0,
                        companion={"link_loss": link_loss, "end_action": "hold"})
    sitl.start_all()
    wait_for(lambda: sitl.tracking(1), 30, "tracking")
    killed_at = time.time()
    sitl.plant.send_signal(signal.SIGKILL)
    sitl.plant.wait(timeout=10)
    if link_loss == "exit":
        assert sitl.wait_companions(timeout=5) == {1: 1}
        exited_at = time.time()
        assert exited_at - killed_at < 2.5
    else:
        wait_for(lambda: sitl.live_events(1, "link_lost"), 5, "link loss")
        assert sitl.companions[1].poll() is None            # still there, waiting
        restarted_at = time.time()
        sitl.start_plant()
        wait_for(lambda: sitl.live_events(1, "link_restored"), 20, "the link back")

        def streams_reconfigured():
            """The ATTITUDE stream's interval sent again after the restart, and a
            SET_MESSAGE_INTERVAL accepted by the new plant after that."""
            sent = [m._timestamp for m in sitl.tlog(1, "COMMAND_LONG")
                    if m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL and m.param1 == M.MAVLINK_MSG_ID_ATTITUDE
                    and m._timestamp > restarted_at]
            return sent and any(a._timestamp > sent[0] and a.command == M.MAV_CMD_SET_MESSAGE_INTERVAL
                                and a.result == M.MAV_RESULT_ACCEPTED for a in sitl.tlog(1, "COMMAND_ACK"))
        wait_for(streams_reconfigured, 10, "streams reconfigured")
        sitl.companions[1].send_signal(signal.SIGTERM)
        assert sitl.wait_companions(timeout=10) == {1: 1}   # the mission had failed
        assert sitl.events(1, "link_restored")
    (lost,) = sitl.events(1, "link_lost")
    assert 0.9 < lost["wall_time_s"] - killed_at < 1.5
    # The tlog's last setpoint left within a second of the plant's death.
    setpoint_times = [m._timestamp for m in sitl.tlog(1, "SET_ATTITUDE_TARGET")]
    assert setpoint_times and max(setpoint_times) - killed_at < 1.0


def test_hostile_publisher_on_the_neighbour_key_changes_nothing(sitl_factory):
    duration = 6.0
    sitl = sitl_factory(paper(vehicle_ids=(1, 2), duration=duration), speed=1.0,
                        companion={"end_action": "hold"})
    config = zenoh.Config()
    config.insert_json5("connect/endpoints", json.dumps(sitl.zenoh_endpoints))
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("scouting/multicast/enabled", "false")
    captured = []
    sitl.start_all()
    wait_for(lambda: sitl.live_events(2, "fleet_ready"), 30, "the fleet's buses up")
    with zenoh.open(config) as session:
        key = state_key(sitl.mission["fleet"], 2)
        subscriber = session.declare_subscriber(key, lambda s: captured.append(s.payload.to_bytes()))
        wait_for(lambda: sitl.tracking(1) and len(captured) > 50, 40, "tracking, genuine samples seen")
        genuine = NeighbourState.decode(captured[10])
        nan_state = NeighbourState(2, 10 ** 12, genuine.sample_time, (math.nan,) * 3, genuine.velocity,
                                   genuine.error, genuine.error_rate, StatusFlags.TRACKING).encode()
        wrong_version = (99).to_bytes(2, "little") + captured[-1][2:]
        short = (1).to_bytes(2, "little") + b"short"
        attacks = [b"\x00garbage", b"", short, nan_state, wrong_version, *captured[:40]]
        for k in range(600):                        # ~3 s of attack, bounded
            session.put(key, attacks[k % len(attacks)])
            time.sleep(0.005)
        assert sitl.wait_companions(timeout=60) == {1: 0, 2: 0}
        subscriber.undeclare()
    assert_safe_and_converged(sitl, duration)
    counts = sitl.summary(1)["bus"]
    assert counts["wrong_size"] > 0 and counts["non_finite"] > 0 and counts["wrong_version"] > 0
    assert counts["replay"] + counts["stale"] > 0
    # Only genuine samples were used: a few telemetry periods old at most (the replays were >= 1 s).
    assert np.nanmax(sitl.controller(1)["neighbour_age_max_ms"]) < 50.0


def test_unsigned_setpoints_are_ignored_when_signing_is_on(sitl_factory, tmp_path):
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(bytes(range(32)).hex())
    duration = 5.0
    mission = paper(vehicle_ids=(1,), duration=duration)
    mission["vehicles"][0]["signing_key_file"] = str(key_file)
    sitl = sitl_factory(mission, speed=1.0, companion={"end_action": "hold"})
    sitl.start_plant("--signing-key-file", str(key_file))
    sitl.start_companion(1)
    plant_port = sitl.plant_port()
    wait_for(lambda: sitl.tracking(1), 30, "tracking")
    # An unsigned sender streams "motors off, upside down" to the vehicle, and fake telemetry
    # to the companion.
    hostile = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav = M.MAVLink(None, srcSystem=1, srcComponent=191)
    fake_autopilot = M.MAVLink(None, srcSystem=1, srcComponent=1)
    attack = M.MAVLink_set_attitude_target_message(0, 1, 1, 0, [0.0, 1.0, 0.0, 0.0], 0, 0, 0, 0.0)
    fake_position = M.MAVLink_local_position_ned_message(0, 50.0, 50.0, 50.0, 0.0, 0.0, 0.0)
    try:
        for _ in range(200):                           # ~2 s, bounded
            hostile.sendto(attack.pack(mav), ("127.0.0.1", plant_port))
            hostile.sendto(fake_position.pack(fake_autopilot), ("127.0.0.1", sitl.udp_base))
            time.sleep(0.01)
    finally:
        hostile.close()
    assert sitl.wait_companions(timeout=30) == {1: 0}
    assert_safe_and_converged(sitl, duration)
    # The fake telemetry came from another address than the autopilot's: dropped unread.
    assert sitl.summary(1)["link"]["other_address"] >= 100
    # The autopilot counted the unsigned frames as signing failures (SYS_STATUS.errors_count2).
    assert max(status.errors_count2 for status in sitl.tlog(1, "SYS_STATUS")) >= 100


def test_a_stalled_and_resumed_companion_never_steps_on_stale_neighbour_data(sitl_factory):
    """SIGSTOP one companion for 0.6 s in TRACK, then SIGCONT, with real processes: every
    setpoint it ever sent used neighbour data younger than the timeout, and both vehicles end in
    a fail-safe. (Here zenoh's thread refills the rings before the control thread reads them, so
    this flight passes with the old after-the-step check too; the rule itself - the loss
    evaluation before the step - is pinned by test_companion.py's stale-sample tests.)"""
    sitl = sitl_factory(paper(vehicle_ids=(1, 2), duration=30.0), speed=1.0, companion={"end_action": "hold"})
    timeout_ms = 1e3 * sitl.mission["companion"].get("neighbour_timeout_s", 0.2)
    sitl.start_all()
    wait_for(lambda: sitl.tracking(1) and sitl.tracking(2), 30, "tracking")
    wait_for(lambda: len(sitl.controller(1)["t_s"]) > 100, 10, "a second of tracking rows")
    stalled = sitl.companions[1]
    stalled.send_signal(signal.SIGSTOP)
    try:
        time.sleep(0.6)      # the stimulus: a 0.6 s stall (as an overloaded board might)
    finally:
        stalled.send_signal(signal.SIGCONT)
    wait_for(lambda: sitl.live_events(2, "neighbour_lost"), 5, "vehicle 2 losing vehicle 1")
    wait_for(lambda: sitl.live_events(1, "failsafe"), 10, "vehicle 1's fail-safe")
    for process in sitl.companions.values():
        process.send_signal(signal.SIGTERM)
    assert sitl.wait_companions(timeout=30) == {1: 1, 2: 1}       # both left for a fail-safe
    ages = sitl.controller(1)["neighbour_age_max_ms"]
    assert len(ages) > 100 and np.nanmax(ages) <= timeout_ms
    assert sitl.events(1, "failsafe") and sitl.events(2, "failsafe")
