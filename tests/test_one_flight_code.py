"""One flight code: the offline simulator flies the companions' own logic, so it reproduces a SITL
run's phases, events and figures, and a fault's fail-safes; the drone's side never loads the SITL.
"""
import ast
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from blf_companion.mission import FaultConfig, FaultKind, load_mission
from blf_companion.runlog import load_log
from blf_companion.tools.cli import fleet
from blf_companion.tools.report import compute_metrics
from blf_companion.tools.simulate import simulate
from missions import shortened
from waiting import wait_for

ROOT = Path(__file__).resolve().parent.parent
CONTROL_PERIOD_S = 0.01
# A killed companion's fail-safes offline and in the SITL: the offline bus sees the death at once,
# zenoh when the killed session's link closes (a few ms on an idle machine, tens under load), and
# at the latest the neighbour timeout (companion.neighbour_timeout_s, 0.2 s by default)
# would: the bound the flight logic promises whatever the scheduling.
FAILSAFE_TOLERANCE_S = 0.2
# Per shipped SITL mission: a shortened duration [s] (past its join) and the SITL speed (1: at
# speed 2 two shared cores add timing jitter that the figures compared here would show).
SHIPPED = {"paper_3quads.yaml": (6.0, 1.0), "ground_helix_3quads.yaml": (9.0, 1.0),
           "rings_10quads.yaml": (20.0, 1.0)}


def kinds_by_vehicle(events):
    """Each vehicle's event kinds in order (margin warnings depend on noise-level timing)."""
    out = {}
    for event in events:
        if event["kind"] != "margin_warning":
            out.setdefault(event["vehicle"], []).append(event["kind"])
    return out


def test_every_shipped_sitl_mission_has_a_config_here():
    sitl = {p.name for p in (ROOT / "configs").glob("*.yaml") if load_mission(p).autopilots == "sitl"}
    assert sitl == set(SHIPPED)


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_simulate_flies_the_sitl_runs_phases_events_and_rmse(tmp_path, name):
    duration_s, speed = SHIPPED[name]
    mission = shortened(tmp_path, duration_s, name)
    out = tmp_path / "sitl"
    port_base = 26000 + 100 * sorted(SHIPPED).index(name)
    assert fleet(["run", str(mission), "--out", str(out), "--speed", str(speed), "--port-base", str(port_base),
                  "--quiet"]) == 0
    sitl = json.loads((out / "run.json").read_text())
    offline = json.loads((out / "variants" / "offline" / "run.json").read_text())
    assert sitl["status"] == offline["status"] == "completed"
    assert kinds_by_vehicle(offline["events"]) == kinds_by_vehicle(sitl["events"])
    sitl, offline = compute_metrics(out), compute_metrics(out / "variants" / "offline")
    # Without a join the whole flight compares; with one, the formation phase after it (the
    # join's first second depends on how settled each takeoff was when it ended: SITL runs of
    # the same file differ there by more than 10 %).
    key = "rmse_formation_m"
    assert abs(offline[key] - sitl[key]) <= 0.10 * sitl[key], (offline[key], sitl[key])
    report = (out / "report.md").read_text()
    assert ("RMSE after the join" in report) == bool(load_mission(mission).companion.join_s)
    if not load_mission(mission).companion.join_s:
        assert offline["rmse_m"] == offline[key]
        assert abs(offline["rmse_m"] - sitl["rmse_m"]) <= 0.10 * sitl["rmse_m"], (offline["rmse_m"], sitl["rmse_m"])


def failsafe_times(events, killed):
    """Per surviving vehicle: mission times of its neighbour_lost and failsafe events."""
    out = {}
    for event in events:
        if event["vehicle"] != killed and event["kind"] in ("neighbour_lost", "failsafe"):
            out.setdefault(event["vehicle"], []).append((event["kind"], event["t_s"]))
    return out


def test_a_killed_companion_gives_the_same_failsafes_offline_as_in_the_sitl(tmp_path):
    mission_path = shortened(tmp_path, 12.0, "ground_helix_3quads.yaml")
    kill_at_s = 3.0
    # SITL: SIGKILL vehicle 2's companion once its log shows mission time kill_at_s.
    out = tmp_path / "sitl"
    launcher = subprocess.Popen([sys.executable, "-m", "blf_companion.tools.cli", "run", str(mission_path),
                                 "--out", str(out), "--speed", "1", "--port-base", "26500", "--quiet",
                                 "--no-compare"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        def tracked_past_kill_time():
            path = out / "controller_2.csv"
            if not path.is_file() or path.stat().st_size < 2000:
                return False
            log = load_log(path)
            return len(log) > 0 and log["t_s"][-1] >= kill_at_s
        wait_for(tracked_past_kill_time, 120, "vehicle 2 to track past the kill time")
        pid = int(subprocess.run(["pgrep", "-f", f"companion_cli.*--vehicle 2 .*{out}"], capture_output=True,
                                 text=True, check=True).stdout.split()[0])
        subprocess.run(["kill", "-s", "KILL", str(pid)], check=True)
        assert launcher.wait(120) == 1                      # the mission failed: a fail-safe held
    finally:
        if launcher.poll() is None:
            launcher.send_signal(signal.SIGINT)
            launcher.wait(60)
    sitl_events = json.loads((out / "run.json").read_text())["events"]
    # Its last setpoint as the plant received it (the plant's log is complete; the killed
    # companion's own CSV lost its last unflushed half second).
    killed_sitl_s = load_log(out / "setpoints_2.csv")["t_s"][-1]
    # Offline: the same mission, vehicle 2's companion dies at that instant.
    mission = load_mission(mission_path)
    result = simulate(mission, tmp_path / "offline",
                      faults=[FaultConfig(FaultKind.COMPANION_DIES, 2, killed_sitl_s + CONTROL_PERIOD_S, float("inf"))])
    # The killed companion's story up to its death (its events_<id>.jsonl), then its abort, in both.
    for events in (sitl_events, result.events):
        assert [k for k in kinds_by_vehicle(events)[2] if k != "fault"] == ["fleet_ready", "start", "aborted"]
    offline = failsafe_times(result.events, killed=2)
    sitl = failsafe_times(sitl_events, killed=2)
    assert set(offline) == set(sitl) == {1, 3}
    for vehicle in (1, 3):
        assert [k for k, _ in offline[vehicle]] == [k for k, _ in sitl[vehicle]] == ["neighbour_lost", "failsafe"]
        for (_, t_off), (_, t_sitl) in zip(offline[vehicle], sitl[vehicle]):
            assert abs(t_off - t_sitl) <= FAILSAFE_TOLERANCE_S, (vehicle, t_off, t_sitl)


DRONE_SIDE = ["blf_companion.companion", "blf_companion.companion_cli", "blf_companion.flight",
              "blf_companion.link", "blf_companion.bus"]


def test_the_drone_side_never_loads_the_sitl_or_the_tools():
    code = ("import sys; " + "; ".join(f"import {m}" for m in DRONE_SIDE)
            + "; print([m for m in sys.modules if m.startswith(('sim_plant', 'blf_companion.tools'))])")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def module_imports():
    """Every project module -> the project modules it imports (static, any depth of the file)."""
    graph = {}
    for package in ("blf_companion", "sim_plant"):
        for path in (ROOT / package).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            base = name.rsplit(".", 1)[0] if path.name != "__init__.py" else name
            targets = set()
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Import):
                    targets.update(a.name for a in node.names)
                elif isinstance(node, ast.ImportFrom):
                    if node.level:
                        anchor = base.rsplit(".", node.level - 1)[0] if node.level > 1 else base
                        module = f"{anchor}.{node.module}" if node.module else anchor
                        targets.update([module] + ([f"{module}.{a.name}" for a in node.names] if not node.module
                                                   else []))
                    else:
                        targets.add(node.module)
            graph[name] = {t for t in targets if t and t.split(".")[0] in ("blf_companion", "sim_plant")}
    return {m: {t for t in ts if t in graph} for m, ts in graph.items()}


def test_the_import_graph_has_no_cycle_and_runs_one_way():
    graph = module_imports()
    assert "blf_companion.flight" in graph and "sim_plant.lockstep" in graph
    for module, targets in graph.items():
        if module.startswith("sim_plant"):
            assert not {t for t in targets if t.startswith("blf_companion.tools")}, module
            assert not targets & {"blf_companion.companion", "blf_companion.companion_cli"}, module
        elif not module.startswith("blf_companion.tools"):
            assert not {t for t in targets if t.startswith(("sim_plant", "blf_companion.tools"))}, module
    state = {}

    def visit(module, path):
        state[module] = "open"
        for target in graph[module]:
            assert state.get(target) != "open", " -> ".join(path + [target])
            if target not in state:
                visit(target, path + [target])
        state[module] = "done"
    for module in graph:
        if module not in state:
            visit(module, [module])


def protocol_members(protocol):
    """(methods, data attributes) a Protocol class declares."""
    methods = {name for name, value in vars(protocol).items() if callable(value) and not name.startswith("_")}
    return methods, set(getattr(protocol, "__annotations__", {}))


def test_every_backend_and_fake_implements_the_flight_interfaces(tmp_path):
    import test_companion as fakes
    from blf_companion.bus import NeighbourBus
    from blf_companion.interfaces import AutopilotLink, NeighbourLink
    from blf_companion.link import Link
    from sim_plant.lockstep import LockstepLink, LockstepWorld, MemoryBus

    world = LockstepWorld(load_mission(ROOT / "configs" / "paper_3quads.yaml"))
    fake_link, fake_bus = fakes.FakeLink(), fakes.FakeBus([2, 3])
    for protocol, classes, instances in (
            (AutopilotLink, (Link, LockstepLink, fakes.FakeLink), (world.links[0], fake_link)),
            (NeighbourLink, (NeighbourBus, MemoryBus, fakes.FakeBus), (world.buses[0], fake_bus))):
        methods, data = protocol_members(protocol)
        assert methods and (data or protocol is NeighbourLink)
        for cls in classes:
            assert methods <= {name for name in dir(cls) if callable(getattr(cls, name))}, (cls, methods)
        for instance in instances:
            assert all(hasattr(instance, name) for name in data), (type(instance), data)
