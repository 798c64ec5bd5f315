"""blf-fleet run end to end: real sim-plant, companions and Zenoh on loopback."""
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from blf_companion.tools.cli import fleet
from blf_companion.runlog import load_log
from waiting import wait_for

ROOT = Path(__file__).resolve().parent.parent
GROUND = ROOT / "configs" / "ground_helix_3quads.yaml"


def short_mission(tmp_path, duration_s, **companion):
    raw = yaml.safe_load(GROUND.read_text())
    raw["duration_s"] = duration_s
    raw["companion"].update(companion)
    path = tmp_path / "mission.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def processes_mentioning(text):
    """PIDs of live processes whose command line contains ``text``."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if text in cmdline and int(entry.name) != os.getpid():
                found.append(int(entry.name))
    return found


def test_ground_start_mission_flies_lands_and_reports(tmp_path):
    mission = short_mission(tmp_path, 6.0, join_s=3.0)
    out = tmp_path / "run"
    status = fleet(["run", str(mission), "--out", str(out), "--speed", "2", "--port-base", "25540",
                    "--quiet", "--no-compare"])
    assert status == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["mode"] == "sitl" and m["status"] == "completed"
    assert m["min_barrier_margin"] > 0                      # the safe sets held
    assert m["min_separation_m"] > 1.0                     # 1.73 m slots, pair barriers 0.5 m
    assert m["steady_state_error_m"] < 0.05
    assert len(m["setpoint_rate_hz"]) == 3
    for rate in m["setpoint_rate_hz"]:
        # Setpoints stream at the telemetry rate (100 Hz) and do not exceed it; how close to 100 a
        # loaded machine keeps it is a speed figure (bench/companion_latency.py), not a test.
        assert 75.0 < rate <= 100.0 * 1.05
    assert m["mavlink_bad_packets"] == 0 and m["neighbour_drop_ratio"] == 0.0
    assert 0.0 <= m["deadline_miss_ratio"] <= 1.0 and m["loop_latency_ms_p50"] > 0
    assert 0.0 < m["real_time_factor"] <= 2.0 * 1.02        # paced to --speed, never faster
    assert 0.0 < m["plant_cpu_cores"] and len(m["companion_cpu_per_step_ms"]) == 3
    for vid in (1, 2, 3):
        summary = json.loads((out / f"companion_{vid}.json").read_text())
        assert summary["status"] == "completed"
        assert any("landed" in e["detail"] for e in summary["events"])   # landed and disarmed
        rows = len(load_log(out / f"controller_{vid}.csv"))
        assert rows > 500
        assert summary["track_cpu"]["steps"] >= rows and summary["track_cpu"]["cpu_per_step_ms"] > 0
        assert (out / f"mavlink_{vid}.tlog").stat().st_size > 0
    info = json.loads((out / "run.json").read_text())
    assert info["mode"] == "sitl" and info["status"] == "completed"
    report = (out / "report.md").read_text()
    assert "Loop latency" in report and "Status: **completed**" in report
    assert not processes_mentioning(str(out))


def test_ctrl_c_stops_every_process_and_leaves_the_logs(tmp_path):
    mission = short_mission(tmp_path, 60.0, join_s=3.0)
    out = tmp_path / "run"
    launcher = subprocess.Popen(
        [sys.executable, "-m", "blf_companion.tools.cli", "run", str(mission), "--out", str(out),
         "--speed", "2", "--port-base", "25640", "--quiet", "--no-compare"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        def tracking():          # every vehicle has flushed over 100 rows of tracking
            paths = [out / f"controller_{vid}.csv" for vid in (1, 2, 3)]
            return all(p.is_file() and p.read_bytes().count(b"\n") > 101 for p in paths)
        wait_for(tracking, 60, "every vehicle to log its tracking")
        launcher.send_signal(signal.SIGINT)
        assert launcher.wait(60) == 130
    finally:
        if launcher.poll() is None:
            launcher.kill()
    assert not processes_mentioning(str(out))               # no orphans
    info = json.loads((out / "run.json").read_text())
    assert info["status"] != "completed"
    assert any("interrupted" in e["detail"] for e in info["events"])
    for vid in (1, 2, 3):
        summary = json.loads((out / f"companion_{vid}.json").read_text())   # flushed on the way out
        assert summary["exit_code"] == 0
        log = load_log(out / f"controller_{vid}.csv")
        assert len(log) > 100 and (log["margin_min"] > 0).all()
    assert (out / "report.md").is_file()


def test_status_board_margins_and_lines_from_state_records():
    from types import SimpleNamespace

    from blf_companion.bus import NeighbourState, StatusFlags
    from blf_companion.tools.fleet import Child, FleetPlan, StatusBoard
    from blf_companion.mission import load_mission

    mission = load_mission(ROOT / "configs" / "paper_3quads.yaml")   # Ω: z 0.1, x 0.49, y 0.25
    board = StatusBoard(mission)

    def record(vid, error, flags=StatusFlags.TRACKING, seq=1, t=2.0):
        state = NeighbourState(vid, seq, t, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), error, (0.0, 0.0, 0.0), flags)
        board.on_sample(SimpleNamespace(payload=state.encode()))

    record(1, (0.0, -0.1, 0.0))                    # y tracking margin (0.25 − 0.1)/0.25 = 0.6
    record(2, (0.0, 0.05, 0.02))                   # y pair with 1: (0.25 − 0.15)/0.25 = 0.4
    record(2, (0.0, 0.0, 0.0), seq=0)              # an older sequence changes nothing
    board.on_sample(SimpleNamespace(payload=b"junk"))
    margins = board.margins()
    assert margins[1] == pytest.approx(0.4) and margins[2] == pytest.approx(0.4)
    assert 3 not in margins and board.mission_time() == 2.0
    plan = FleetPlan(None, None, {vid: Child(f"c{vid}", [], Path("/dev/null")) for vid in (1, 2, 3)}, None)
    lines = board.lines(plan, stale_after_s=1.0)
    assert len(lines) == 5 and "starting" in lines[3] and "tracking" in lines[1]
    assert "2.0 / 60 s" in lines[-1]

    class Replies:                                 # a query's reply channel, as read() sees it:
        def __init__(self, *replies):              # try_recv() until None; a reply has .ok
            self.replies = list(replies)

        def try_recv(self):
            return self.replies.pop(0) if self.replies else None

    later = NeighbourState(3, 5, 4.5, (0.0,) * 3, (0.0,) * 3, (0.0, 0.0, 0.05), (0.0,) * 3, StatusFlags.TRACKING)
    replies = Replies(SimpleNamespace(ok=SimpleNamespace(payload=b"junk")), SimpleNamespace(ok=None),
                      SimpleNamespace(ok=SimpleNamespace(payload=later.encode())))
    board.read(replies)
    assert not replies.replies and board.mission_time() == 4.5
    assert board.margins()[3] == pytest.approx(0.5)      # z tracking: (0.1 − 0.05)/0.1


def _router_plan(tmp_path, script, port):
    from blf_companion.tools.fleet import Child, FleetPlan
    from blf_companion.bus import BusConfig
    router = Child("router", [sys.executable, "-c", script], tmp_path / "router.log")
    router.start()
    return FleetPlan(router, None, {}, BusConfig(), router_port=port)


def test_launcher_waits_for_a_slow_router_and_reports_one_that_dies(tmp_path):
    from blf_companion.tools.fleet import FleetStartError, _wait_for_router, free_tcp_ports
    port = free_tcp_ports(1)[0]
    slow = _router_plan(tmp_path, "import socket, time; time.sleep(0.5); s = socket.socket(); "
                                  f"s.bind(('127.0.0.1', {port})); s.listen(); time.sleep(30)", port)
    try:
        _wait_for_router(slow, timeout_s=10.0)       # returns once it listens
        socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
    finally:
        slow.router.wait_or_kill(0.0)
    dead = _router_plan(tmp_path, "import sys; sys.exit(3)", free_tcp_ports(1)[0])
    with pytest.raises(FleetStartError, match="exited with 3"):
        _wait_for_router(dead, timeout_s=10.0)


def test_vehicles_sharing_processes_fly_with_their_own_logs(tmp_path):
    n = 6                                                   # above the mesh limit: a router
    offsets = [[2.0 * (k % 3), 2.0 * (k // 3), 0.0] for k in range(n)]
    mission = {
        "fleet": "shared", "duration_s": 3.0, "gravity_mps2": 9.81,
        "controller": {
            "gains": {a: {"k_pos": 1.0, "k_vel": 4.0} for a in "xyz"} | {"attitude": {"k_att": 40.0, "k_rate": 40.0}},
            "omega": {a: {"track_m": 0.5, "pair_m": 0.5} for a in "xyz"} | {"attitude_rad": 1.5}},
        "graph": {"edges": [[k + 1, (k + 1) % n + 1] for k in range(n)]},
        "reference": {"type": "hover", "point_m": [0.0, 0.0, 5.0]},
        "vehicle_defaults": {"mass_kg": 1.47, "inertia_kgm2": [0.01152, 0.01152, 0.0218],
                             "max_thrust_n": 30.0, "max_torque_nm": [3.0, 3.0, 0.75]},
        "vehicles": [{"id": k + 1, "offset_m": off, "initial": {"position_m": [off[0], off[1], 5.0]}}
                     for k, off in enumerate(offsets)],
        "companion": {"end_action": "hold"},
    }
    path = tmp_path / "shared.yaml"
    path.write_text(yaml.safe_dump(mission))
    out = tmp_path / "run"
    status = fleet(["run", str(path), "--out", str(out), "--speed", "2", "--port-base", "25740",
                    "--quiet", "--no-compare", "--vehicles-per-process", "3"])
    assert status == 0
    assert sorted(p.name for p in out.glob("companion*.out")) == ["companions_1-3.out", "companions_4-6.out"]
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "completed" and m["min_barrier_margin"] > 0
    for rate in m["setpoint_rate_hz"]:
        assert 75.0 < rate <= 100.0 * 1.05                # every vehicle streams at the sample rate (see above)
    for vid in range(1, n + 1):
        summary = json.loads((out / f"companion_{vid}.json").read_text())
        assert summary["status"] == "completed" and summary["track_cpu"]["vehicles_in_process"] == 3
        lines = (out / f"companion_{vid}.log").read_text().splitlines()
        assert len(lines) > 10 and all(f" companion {vid} " in line for line in lines)
    assert not processes_mentioning(str(out))


def test_no_gcs_leaves_the_plant_without_a_ground_station_stream(tmp_path):
    from blf_companion.mission import load_mission
    from blf_companion.tools.fleet import plan_fleet
    paper = Path(__file__).resolve().parents[1] / "configs" / "paper_3quads.yaml"
    mission = load_mission(paper)
    plans = {gcs: plan_fleet(mission, paper, tmp_path, speed=1.0, port_base=27540, gcs=gcs) for gcs in (True, False)}
    ports = {gcs: int(p.plant.argv[p.plant.argv.index("--gcs-port") + 1]) for gcs, p in plans.items()}
    assert ports[True] == plans[True].network["gcs"] > 0          # the default: QGroundControl can watch
    assert ports[False] == 0 and plans[False].network["gcs"] is None   # sim-plant: 0 is no ground station
