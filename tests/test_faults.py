"""Faults told truthfully: metrics over every vehicle's whole flight (after a fault included),
fault times from the logs, the live status per phase; the fault matrix's cheap rows."""

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from blf_companion.bus import NeighbourState, StatusFlags
from blf_companion.mission import FaultConfig, FaultKind, load_mission
from blf_companion.runlog import (CONTROLLER_COLUMNS, PLANT_COLUMNS, FlightStatus, EventKind, events_log_path,
                                  fleet_outcome, last_logged_time, live_events, load_log, make_event, plant_log_path,
                                  read_events)
from blf_companion.tools import report
from blf_companion.tools.fleet import Child, FleetPlan, StatusBoard
from blf_companion.tools.simulate import simulate
from sim_plant.autopilot import FlightMode
from sim_plant.cli import outlive_launcher
from missions import shortened
from test_report import make_run, times, write_log
from waiting import wait_for

ROOT = Path(__file__).resolve().parents[1]
CONTROL_PERIOD_S = 0.01       # the paper mission's control rate is 100 Hz


def test_separation_after_the_controller_logs_end_comes_from_the_plant_logs(tmp_path):
    # Three vehicles 2 m apart in x. Every controller log stops at t = 8 s (the companions hold,
    # one is dead); the plant logs go on to 20 s, where vehicle 2 drifts to 0.5 m of vehicle 1.
    t_ctrl, t_plant = times(8.0), times(20.0)
    drift = np.clip(t_plant - 8.0, 0.0, None) * 0.125          # 1.5 m by t = 20 s
    run = make_run(tmp_path, {
        1: (t_ctrl, {"x_m": 0.0, "margin_min": 0.9}, {}),
        2: (t_ctrl, {"x_m": 2.0, "margin_min": 0.8, "ex_m": 0.01}, {}),
        3: (t_ctrl, {"x_m": 4.0, "margin_min": 0.9}, {}),
    }, status="aborted", events=[make_event(8.0, EventKind.FAULT, 2, "companion_dies"),
                                 make_event(8.01, EventKind.FAILSAFE, 1, "neighbour lost -> hold")])
    for vid, plant in {1: {"x_m": 0.0, "att_margin": 0.99}, 2: {"x_m": 2.0 - drift, "att_margin": 0.7},
                       3: {"x_m": 4.0, "att_margin": 0.99}}.items():
        write_log(plant_log_path(run, vid), PLANT_COLUMNS, t_plant, plant)
    m = report.compute_metrics(run)
    assert m["min_separation_m"] == pytest.approx(0.5)
    assert m["first_fault_t_s"] == 8.0
    assert m["min_separation_after_fault_m"] == pytest.approx(0.5)
    formation, after = m["phases"]["formation"], m["phases"]["after_fault"]
    assert formation["to_s"] == 8.0 and after["from_s"] == 8.0 and after["to_s"] is None
    assert formation["min_separation_m"] == pytest.approx(2.0)
    assert after["min_separation_m"] == pytest.approx(0.5)
    assert formation["min_position_margin"] == pytest.approx(0.8) and formation["rmse_m"] > 0
    assert after["min_attitude_margin"] == pytest.approx(0.7)


def test_min_separation_is_over_each_pairs_overlap_not_the_shortest_log(tmp_path):
    # Vehicle 3 logs only until 2 s; vehicles 1 and 2 close in at t = 10 s.
    t = times(12.0)
    gap = 1.0 + np.abs(t - 10.0)
    run = make_run(tmp_path, {1: (t, {"y_m": 0.0}, {}), 2: (t, {"y_m": gap}, {"y_m": gap}),
                              3: (times(2.0), {"y_m": 50.0}, {"y_m": 50.0})})
    write_log(plant_log_path(run, 1), PLANT_COLUMNS, t, {})      # at the origin, like its controller log
    assert report.compute_metrics(run)["min_separation_m"] == pytest.approx(1.0)


def test_a_vehicle_that_left_no_summary_is_dated_by_its_last_logged_row(tmp_path):
    path = tmp_path / "controller_2.csv"
    path.write_text(",".join(CONTROLLER_COLUMNS) + "\n" + "7.5," * 10 + "\n8.0,1,2\n8.01,3")   # cut last row
    assert last_logged_time(path) == 8.0
    assert last_logged_time(tmp_path / "missing.csv") is None
    status, events = fleet_outcome({1: (1, {"status": "failsafe", "events": []}), 2: (-9, {})},
                                   last_t_s={2: last_logged_time(path)})
    assert status is FlightStatus.ABORTED
    (aborted,) = [e for e in events if e["kind"] == EventKind.ABORTED]
    assert aborted["vehicle"] == 2 and aborted["t_s"] == 8.0            # nobody noticed: its log's end
    # Its last rows died in its buffer: the neighbour that lost it at 8.6 s dates it, not one at 11 s.
    noticed = {"status": "failsafe", "events": [make_event(8.6, EventKind.NEIGHBOUR_LOST, None, "vehicle 2"),
                                                  make_event(11.0, EventKind.NEIGHBOUR_LOST, None, "vehicle 3")]}
    _, events = fleet_outcome({1: (1, noticed), 2: (-9, {})}, last_t_s={2: 8.0})
    assert [e["t_s"] for e in events if e["kind"] == EventKind.ABORTED] == [8.6]


def test_a_vehicle_without_a_summary_brings_the_events_it_logged_as_they_happened(tmp_path):
    started = make_event(0.0, EventKind.START, 2, "mission time zero")
    lost = make_event(4.2, EventKind.NEIGHBOUR_LOST, 2, "vehicle 3")
    # Killed while writing its third line: the two complete ones count, the cut one does not.
    events_log_path(tmp_path, 2).write_text(json.dumps(started) + "\n" + json.dumps(lost) + "\n" + '{"t_s": 5.')
    assert read_events(events_log_path(tmp_path, 2)) == [started, lost]
    assert read_events(events_log_path(tmp_path, 9)) == []
    summary = {"status": "completed", "events": [make_event(0.0, EventKind.START, 1, "mission time zero")]}
    events_log_path(tmp_path, 1).write_text(json.dumps(summary["events"][0]) + "\n")
    _, events = fleet_outcome({1: (0, summary), 2: (-9, {})}, last_t_s={2: 4.5},
                              live_events=live_events(tmp_path, [1, 2]))
    # Vehicle 1's from its summary (not twice), vehicle 2's from its live log, then its abort.
    assert [(e["vehicle"], e["kind"], e["t_s"]) for e in events] == [
        (1, EventKind.START, 0.0), (2, EventKind.START, 0.0), (2, EventKind.NEIGHBOUR_LOST, 4.2),
        (2, EventKind.ABORTED, 4.5)]


def test_companion_killed_at_8_s_offline_shows_at_8_s_with_the_post_fault_separation(tmp_path):
    mission = load_mission(ROOT / "configs" / "paper_3quads.yaml")
    result = simulate(mission, tmp_path, duration_s=14.0,
                      faults=[FaultConfig(FaultKind.COMPANION_DIES, 2, 8.0, 0.0)])
    assert result.status is FlightStatus.ABORTED
    m = report.compute_metrics(tmp_path)
    assert m["first_fault_t_s"] == pytest.approx(8.0, abs=0.05)
    dated = re.match(r"aborted at t=([\d.]+) s \(vehicle 2: exited -9", m["status_detail"])   # the fault itself
    assert dated and float(dated.group(1)) == pytest.approx(8.0, abs=2 * CONTROL_PERIOD_S)
    # The fault (the simulator's event), what the killed vehicle logged before it died (its
    # events_2.jsonl), its abort.
    assert [e["kind"] for e in result.events if e["vehicle"] == 2] == [EventKind.FAULT, EventKind.FLEET_READY,
                                                                        EventKind.START, EventKind.ABORTED]
    # Independently: the plant logs share one time grid offline; separation from t = 8 s on.
    plant = {v: load_log(plant_log_path(tmp_path, v)) for v in mission.vehicle_ids}
    n = min(len(p) for p in plant.values())
    after = plant[1]["t_s"][:n] >= m["first_fault_t_s"]
    xyz = {v: np.column_stack([p[c][:n] for c in ("x_m", "y_m", "z_m")])[after] for v, p in plant.items()}
    expected = min(np.linalg.norm(xyz[a] - xyz[b], axis=1).min() for a, b in ((1, 2), (1, 3), (2, 3)))
    assert m["min_separation_after_fault_m"] == pytest.approx(expected, abs=1e-3)
    assert m["min_separation_after_fault_m"] < m["phases"]["formation"]["min_separation_m"] - 0.005


def test_status_board_shows_no_breach_or_margin_off_the_formation_and_stops_its_clock():
    mission = load_mission(ROOT / "configs" / "paper_3quads.yaml")    # 60 s, Ω_z 0.1
    board = StatusBoard(mission)

    def record(vid, error, flags, t):
        state = NeighbourState(vid, 1, t, (0.0,) * 3, (0.0,) * 3, error, (0.0,) * 3, flags)
        board.on_sample(SimpleNamespace(payload=state.encode()))

    record(1, (0.0, 0.0, -0.66), StatusFlags.BREACH, 0.0)                          # taking off
    record(2, (0.0, 0.0, 0.6), StatusFlags.HOLD | StatusFlags.BREACH, 61.0)        # holding
    record(3, (0.0, 0.0, 0.05), StatusFlags.TRACKING, 63.5)                        # past the end
    assert board.margins() == {3: pytest.approx(0.5)}       # no pair with a vehicle off the formation
    plan = FleetPlan(None, None, {vid: Child(f"c{vid}", [], Path("/dev/null")) for vid in (1, 2, 3)}, None)
    lines = board.lines(plan, stale_after_s=1.0)
    assert "BREACH" not in "".join(lines)
    assert "engaging" in lines[1] and "hold" in lines[2] and "tracking" in lines[3]
    assert lines[1].split()[2:4] == ["-", "-"] and lines[2].split()[2:4] == ["-", "-"]
    assert "60.0 / 60 s" in lines[-1] and "#" * 30 in lines[-1]
    progress = board.progress()                       # what run.json carries while the launcher runs
    assert progress["mission_time_s"] == 60.0
    assert progress["vehicles"] == {"1": "engaging", "2": "hold", "3": "tracking"}


SEPARATION_FLOOR_M = 0.4     # paper formation: closest pair 0.5 m, less Omega_z,pair 0.1 m


def test_neighbour_link_silent_then_back_every_vehicle_holds_within_the_timeout(tmp_path):
    mission = load_mission(ROOT / "configs" / "paper_3quads.yaml")
    result = simulate(mission, tmp_path, duration_s=5.0,
                      faults=[FaultConfig(FaultKind.NEIGHBOUR_SILENT, 2, 3.0, 1.0)])
    assert result.status is FlightStatus.ABORTED
    lost = {e["vehicle"]: e["t_s"] for e in result.events if e["kind"] == EventKind.NEIGHBOUR_LOST}
    assert set(lost) == {1, 2, 3}                      # vehicle 2 loses them as they lose it
    timeout = mission.companion.neighbour_timeout_s
    assert all(3.0 < t <= 3.0 + timeout + 2 * CONTROL_PERIOD_S for t in lost.values()), lost
    acks = {e["vehicle"]: e["detail"] for e in result.events if e["kind"] == EventKind.FAILSAFE_ACK}
    assert sorted(acks) == [1, 2, 3] and all(a.startswith("hold accepted") for a in acks.values())
    assert report.compute_metrics(tmp_path)["min_separation_after_fault_m"] > SEPARATION_FLOOR_M


def test_autopilot_link_silent_the_neighbours_hold_confirmed_and_keep_their_distance(tmp_path):
    mission = load_mission(ROOT / "configs" / "paper_3quads.yaml")
    result = simulate(mission, tmp_path, duration_s=6.0,
                      faults=[FaultConfig(FaultKind.AUTOPILOT_SILENT, 2, 3.0, 1.5)])
    assert result.status is FlightStatus.ABORTED
    acks = {e["vehicle"]: e["detail"] for e in result.events if e["kind"] == EventKind.FAILSAFE_ACK}
    assert acks[1] == "hold accepted" and acks[3] == "hold accepted"
    # Vehicle 2's own Hold could not cross the silent link; once it is heard again, it is confirmed.
    restored = [e["t_s"] for e in result.events if e["kind"] == EventKind.LINK_RESTORED and e["vehicle"] == 2]
    assert restored and acks[2].startswith("hold accepted")    # by its ACK, or its HEARTBEAT if the ACKs were lost
    m = report.compute_metrics(tmp_path)
    assert m["first_fault_t_s"] == pytest.approx(3.0, abs=0.05)
    assert m["min_separation_after_fault_m"] > SEPARATION_FLOOR_M


def test_a_fifth_of_the_neighbour_records_lost_the_paper_mission_completes_above_the_floor(tmp_path):
    import dataclasses
    mission = load_mission(ROOT / "configs" / "paper_3quads.yaml")
    lossy = dataclasses.replace(mission, simulation=dataclasses.replace(
        mission.simulation, neighbour_link=dataclasses.replace(mission.simulation.neighbour_link,
                                                               drop_probability=0.2)))
    assert simulate(lossy, tmp_path, duration_s=6.0).status is FlightStatus.COMPLETED
    bus = json.loads((tmp_path / "companion_1.json").read_text())["bus"]
    assert 0.1 < bus["missed"] / (bus["missed"] + bus["accepted"]) < 0.3      # the loss did happen
    m = report.compute_metrics(tmp_path)
    assert m["min_separation_m"] > SEPARATION_FLOOR_M and m["min_barrier_margin"] > 0


# ---- a confirmed Hold for every vehicle a shutdown touches --------------------------------------

class OrphanedPlant:
    """What outlive_launcher reads of a plant: the modes of two vehicles in OFFBOARD."""

    def __init__(self):
        self.t, self.summary_extra = 10.0, {}
        self.vehicles = [SimpleNamespace(vehicle_id=1), SimpleNamespace(vehicle_id=2)]
        self.autopilot = SimpleNamespace(mode=np.array([FlightMode.OFFBOARD] * 2), armed=np.array([True, True]),
                                         flight_mode=lambda i: FlightMode(int(self.autopilot.mode[i])))


@pytest.mark.parametrize("holds", [(1, 2), (1,)])
def test_an_orphaned_plant_runs_on_until_every_vehicle_left_offboard_then_stops(holds):
    plant, stop = OrphanedPlant(), threading.Event()
    for vid in holds:                                 # their companions' Holds have taken
        plant.autopilot.mode[vid - 1] = FlightMode.AUTO_LOITER
    watcher = threading.Thread(target=outlive_launcher, args=(plant, stop), kwargs=dict(linger_s=1.0, settled_s=0.2))
    watcher.start()
    watcher.join(5.0)
    assert stop.is_set() and not watcher.is_alive()
    lost = plant.summary_extra["launcher_lost"]
    assert lost["all_out_of_offboard"] is (len(holds) == 2)
    assert lost["lingered_s"] < 0.5 if len(holds) == 2 else lost["lingered_s"] >= 1.0   # settled, or the cap
    assert lost["vehicles"]["1"] == {"mode": "AUTO_LOITER", "armed": True}


def test_a_killed_launcher_leaves_every_vehicle_in_a_confirmed_hold(tmp_path):
    mission = shortened(tmp_path, 20.0)
    out = tmp_path / "run"
    launcher = subprocess.Popen([sys.executable, "-m", "blf_companion.tools.cli", "run", str(mission), "--out", str(out),
                                 "--quiet", "--no-compare", "--port-base", "25540"], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        def flying():
            info = json.loads((out / "run.json").read_text()) if (out / "run.json").exists() else {}
            return info if info.get("progress", {}).get("mission_time_s", 0.0) > 2.0 else None
        pids = wait_for(flying, 120.0, "the fleet flying")["processes"].values()
        reserves = sorted(p.name for p in out.glob(".ballast-*"))        # each process's log reserve
        launcher.kill()                               # SIGKILL: its children get SIGTERM together
        launcher.wait(10.0)
        wait_for(lambda: not any(os.path.exists(f"/proc/{pid}") for pid in pids), 30.0, "the children gone")
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    for vid in (1, 2, 3):
        events = json.loads((out / f"companion_{vid}.json").read_text())["events"]
        assert [e["detail"] for e in events if e["kind"] == EventKind.STOP_ACK] == ["hold confirmed"]
    assert reserves == [".ballast-companion_1", ".ballast-companion_2", ".ballast-companion_3", ".ballast-plant"]
    assert not list(out.glob(".ballast-*"))                         # removed at their clean exits
    lost = json.loads((out / "plant_summary.json").read_text())["launcher_lost"]
    assert lost["all_out_of_offboard"] and lost["lingered_s"] < 3.0
    assert {v["mode"] for v in lost["vehicles"].values()} == {"AUTO_LOITER"}


def test_the_launcher_strikes_a_missions_companion_dies_on_the_mission_clock_it_reads():
    """blf-fleet run honours simulation.faults' companion_dies: the mission clock, read from the
    status board, runs at half wall speed here (a loaded plant): the kill waits for mission time,
    it does not fire when wall time says so."""
    from blf_companion.tools.fleet import CompanionKills
    killed = []
    process = SimpleNamespace(kill=lambda: killed.append(time.time()))
    plan = SimpleNamespace(companions={2: SimpleNamespace(returncode=None, process=process)})
    mission = SimpleNamespace(simulation=SimpleNamespace(faults=[FaultConfig(FaultKind.COMPANION_DIES, 2, 1.7, 0.0)]))
    events = []
    kills = CompanionKills(mission, plan, events, speed=1.0)
    now = time.time()
    kills.schedule(now - 1.0, 1.0)            # the first reading: the clock's rate is not known yet
    assert not kills._timers
    kills.schedule(now, 1.5)                  # 0.5 mission s per wall s: 1.7 s is 0.4 s away, not 0.2
    wait_for(lambda: killed, 10.0, "the kill")
    assert killed[0] >= now + 0.35
    assert [(e["kind"], e["vehicle"], e["t_s"]) for e in events] == [("fault", 2, 1.7)]
    kills.schedule(time.time(), 2.0)          # struck once
    kills.cancel()
    assert len(killed) == 1
