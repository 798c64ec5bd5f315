"""The dmpc variant: plan records and their filter, the QP step, its fallback, the plan exchange
on both buses, and flights of the companions' own logic with it (offline)."""

import json
import math
import os
import struct

import numpy as np
import pytest
import yaml

from blf_companion import assembly
import zenoh

from blf_companion.bus import BusConfig, NeighbourBus, plan_key
from blf_companion.control.dmpc import DMPC, DmpcController, DmpcParams, PlanExhausted
from blf_companion.mission import load_mission, mission_from_document
from blf_companion.neighbours import ACCEPTED
from blf_companion.plans import MAX_PLAN_POINTS, PLAN_VERSION, Plan, PlanDrop, PlanFilter
from blf_companion.record_seal import RecordSeal
from blf_companion.tools.cli import fleet
from blf_companion.tools.fleet import free_tcp_ports
from blf_companion.tools.simulate import simulate, with_variant
from sim_plant.impairment import Impairment
from sim_plant.lockstep import MemoryNetwork

from waiting import wait_for

from pathlib import Path

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
G = 9.8
WAIT_S = 5.0


def make_plan(vehicle_id=2, sequence=3, sample_time=1.0, step_s=0.05, points=21):
    errors = np.column_stack([np.linspace(0, 0.01, points), np.zeros(points), -np.linspace(0, 0.02, points)])
    return Plan(vehicle_id, sequence, sample_time, step_s, errors)


def params(**changes):
    base = dict(vehicle_id=1, neighbour_offsets={2: (0.0, 0.0, -0.5)}, omega_track_m=(0.49, 0.25, 0.1),
                omega_pair_m=(0.49, 0.25, 0.1), mass_kg=1.47, gravity_mps2=G, max_thrust_n=30.0,
                tilt_max_rad=math.radians(45), yaw_rad=0.0)
    return DmpcParams(**(base | changes))


def hover_step(ctrl, t, e=(0.0, 0.0, 0.0), de=(0.0, 0.0, 0.0), neighbours=(), plans=None):
    """One step about a hover reference at the origin: position = e, velocity = de."""
    zero = (0.0, 0.0, 0.0)
    return ctrl.step(t, e, de, zero, zero, zero, zero, zero, neighbours, plans=plans)


# ---------------------------------------------------------------------------------------------
# Plan records and their filter

def test_plan_layout_matches_its_documentation_and_round_trips():
    plan = make_plan()
    payload = plan.encode()
    assert len(payload) == 32 + 21 * 24
    assert struct.unpack_from("<HHHHQdd", payload) == (PLAN_VERSION, 2, 21, 0, 3, 1.0, 0.05)
    assert struct.unpack_from("<3d", payload, 32 + 20 * 24) == tuple(plan.errors[20])
    back = Plan.decode(payload)
    assert (back.vehicle_id, back.sequence, back.sample_time, back.step_s) == (2, 3, 1.0, 0.05)
    np.testing.assert_array_equal(back.errors, plan.errors)


def test_plan_interpolates_between_points_and_holds_outside():
    plan = make_plan()
    at = plan.errors_at(np.array([0.5, 1.0 + 0.025, 1.0 + 0.05 * 20, 9.0]))
    assert at[0, 0] == 0.0 and at[3, 0] == pytest.approx(0.01)          # held at both ends
    assert at[1, 0] == pytest.approx(0.5 * plan.errors[1, 0])           # half-way to point 1
    assert at[2, 2] == pytest.approx(-0.02)


def patched(payload: bytes, fmt: str, offset: int, value) -> bytes:
    buffer = bytearray(payload)
    struct.pack_into(fmt, buffer, offset, value)
    return bytes(buffer)


GOOD = make_plan().encode()


@pytest.mark.parametrize("payload, reason", [
    (b"", PlanDrop.WRONG_SIZE),
    (GOOD[:20], PlanDrop.WRONG_SIZE),                                   # version fine, header cut
    (GOOD[:-8], PlanDrop.WRONG_SIZE),                                   # a point cut short
    (GOOD + b"\0" * 24, PlanDrop.WRONG_SIZE),                           # one point more than announced
    (patched(GOOD, "<H", 4, 0), PlanDrop.WRONG_SIZE),                   # zero points
    (patched(GOOD, "<H", 4, MAX_PLAN_POINTS + 1), PlanDrop.WRONG_SIZE),
    (patched(GOOD, "<H", 0, PLAN_VERSION + 1), PlanDrop.WRONG_VERSION),
    (patched(GOOD, "<d", 16, math.nan), PlanDrop.NON_FINITE),
    (patched(GOOD, "<d", 24, math.inf), PlanDrop.NON_FINITE),
    (patched(GOOD, "<d", 32 + 5 * 24, math.nan), PlanDrop.NON_FINITE),
    (patched(GOOD, "<d", 24, 0.0), PlanDrop.IMPLAUSIBLE),               # no time step
    (patched(GOOD, "<d", 24, -0.05), PlanDrop.IMPLAUSIBLE),
    (patched(GOOD, "<d", 32 + 7 * 24, 1e6), PlanDrop.IMPLAUSIBLE),      # an error of 1000 km
])
def test_hostile_plans_are_dropped_with_their_reason(payload, reason):
    filt = PlanFilter([2])
    assert filt.offer(2, payload) is reason
    assert filt.counts[reason.value] == 1 and filt.counts[ACCEPTED] == 0
    assert filt.latest() == {2: None}


def test_plan_filter_checks_sender_order_and_clock():
    filt = PlanFilter([2, 3], stale_after_s=0.5)
    assert filt.offer(4, GOOD) is PlanDrop.UNKNOWN_SENDER
    assert filt.offer(3, GOOD) is PlanDrop.ID_MISMATCH                  # vehicle 2's record on 3's key
    assert filt.offer(2, GOOD) is None
    assert filt.offer(2, GOOD) is PlanDrop.REPLAY
    assert filt.offer(2, make_plan(sequence=4, sample_time=0.9).encode()) is PlanDrop.STALE
    filt.set_own_time(5.0)
    assert filt.offer(2, make_plan(sequence=5, sample_time=4.0).encode()) is PlanDrop.STALE
    assert filt.offer(2, make_plan(sequence=6, sample_time=6.0).encode()) is PlanDrop.FUTURE
    assert filt.offer(2, make_plan(sequence=7, sample_time=5.0).encode()) is None
    assert filt.latest()[2].sequence == 7 and filt.latest()[3] is None
    filt.forget(2)                                                      # its session ended
    assert filt.offer(2, make_plan(sequence=0, sample_time=5.0).encode()) is None
    assert filt.counts[ACCEPTED] == 3


# ---------------------------------------------------------------------------------------------
# The step

def test_on_target_it_hovers_level_and_solves():
    ctrl = DmpcController(params())
    out = hover_step(ctrl, 0.0, neighbours=[(2, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))])
    assert out.thrust_n == pytest.approx(1.47 * G, abs=1e-3)
    assert out.euler_d[0] == pytest.approx(0.0, abs=1e-4) and out.euler_d[1] == pytest.approx(0.0, abs=1e-4)
    assert ctrl.counters["solved"] == 1 and ctrl.last_status == "solved"


def test_an_error_is_driven_back_within_the_tilt_and_thrust_box():
    p = params()
    lo, hi = p.accel_box()
    ctrl = DmpcController(p)
    # 0.2 m east of the reference, flying away at 1 m/s: it must brake west, hard.
    out = hover_step(ctrl, 0.0, e=(0.2, 0.0, 0.0), de=(1.0, 0.0, 0.0))
    accel = np.array(out.accel_cmd)
    assert accel[0] < -0.5 * abs(lo[0])
    assert np.all(accel >= lo - 1e-3) and np.all(accel <= hi + 1e-3)
    assert out.euler_d[1] < 0                                          # ENU: negative pitch accelerates west


def test_closed_loop_on_a_double_integrator_converges_inside_its_bounds():
    p = params(neighbour_offsets={})
    ctrl = DmpcController(p)
    e, de, dt = np.array([0.3, -0.15, 0.05]), np.zeros(3), 0.01
    worst = 0.0
    for k in range(300):
        accel = np.array(hover_step(ctrl, k * dt, e=tuple(e), de=tuple(de)).accel_cmd)
        e, de = e + dt * de + 0.5 * dt * dt * accel, de + dt * accel
        worst = max(worst, np.max(np.abs(e) / np.array(p.omega_track_m)))
    assert np.all(np.abs(e) < 1e-3) and worst < 1.0
    assert ctrl.counters["solved"] == 300


def test_consensus_pulls_towards_the_neighbours_predicted_errors():
    plan = Plan(2, 0, 0.0, 0.05, np.tile([0.1, 0.0, 0.0], (21, 1)))     # neighbour 2 stays 0.1 m east
    with_consensus = hover_step(DmpcController(params()), 0.0, neighbours=[(2, (0.1, 0, 0), (0, 0, 0))],
                                plans={2: plan})
    without = hover_step(DmpcController(params(weight_consensus=0.0)), 0.0,
                         neighbours=[(2, (0.1, 0, 0), (0, 0, 0))], plans={2: plan})
    assert with_consensus.accel_cmd[0] > 0.1 and without.accel_cmd[0] == pytest.approx(0.0, abs=1e-2)


def test_pair_bounds_follow_the_neighbour_plan():
    # Neighbour 2 predicted 0.15 m above its slot: the pair bound |e_z − ê_z| <= 0.9 x 0.1 m asks
    # for e_z >= 0.06 m, which the first steps cannot reach: the soft bound is met as soon as it can be.
    ctrl = DmpcController(params(weight_consensus=0.0))
    plan = Plan(2, 0, 0.0, 0.05, np.tile([0.0, 0.0, 0.15], (21, 1)))
    out = hover_step(ctrl, 0.0, neighbours=[(2, (0.0, 0.0, 0.15), (0, 0, 0))], plans={2: plan})
    assert out.accel_cmd[2] > 1.0                                       # it climbs
    plan_z = Plan.decode(ctrl.plan_record(0.0)).errors[1:, 2]
    assert plan_z[-1] == pytest.approx(0.06, abs=2e-3) and plan_z.max() <= 0.09 + 2e-3
    assert ctrl.counters["bounds_relaxed"] == 1 and ctrl.counters["solved"] == 1


def test_a_failed_solve_flies_the_shifted_plan_then_gives_up():
    p = params(weight_consensus=0.0)
    ctrl = DmpcController(p)
    nb_ok = [(2, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))]
    first = hover_step(ctrl, 0.0, e=(0.1, 0.0, 0.0), neighbours=nb_ok)
    planned = Plan.decode(ctrl.plan_record(0.0))
    # Neighbour 2 (its slot 0.5 m above ours) predicted 0.4 m below it: the separation of 0.3 m
    # along the offsets needs e_z <= -0.2 m from the next point on, out of reach: infeasible.
    nb_bad = [(2, (0.0, 0.0, -0.4), (0.0, 0.0, 0.0))]
    second = hover_step(ctrl, 0.06, e=(0.1, 0.0, 0.0), neighbours=nb_bad)
    # (OSQP proves infeasibility slowly: it may stop at its time or iteration limit first)
    failures = sum(ctrl.counters[k] for k in ("infeasible", "time_limit", "max_iter"))
    assert failures == 1 and ctrl.counters["fallback_steps"] == 1 and ctrl.counters["solved"] == 1
    assert second.accel_cmd != first.accel_cmd                        # input 1 of the old plan, not 0
    assert Plan.decode(ctrl.plan_record(0.06)).sample_time == planned.sample_time == 0.0
    with pytest.raises(PlanExhausted):
        hover_step(ctrl, p.horizon_steps * p.step_s + 0.01, e=(0.1, 0.0, 0.0), neighbours=nb_bad)
    assert ctrl.counters["exhausted"] == 1


def test_a_solve_out_of_time_is_a_counted_failure():
    ctrl = DmpcController(params(time_limit_s=1e-7))
    with pytest.raises(PlanExhausted):                                  # and no earlier plan to fly
        hover_step(ctrl, 0.0, e=(0.1, 0.0, 0.0))
    assert ctrl.counters["time_limit"] == 1 and ctrl.counters["exhausted"] == 1


def test_non_finite_input_is_refused_before_the_solver():
    ctrl = DmpcController(params())
    with pytest.raises(ValueError):
        hover_step(ctrl, 0.0, e=(math.nan, 0.0, 0.0))
    with pytest.raises(ValueError):
        hover_step(ctrl, 0.0, neighbours=[(2, (math.inf, 0.0, 0.0), (0.0, 0.0, 0.0))])
    assert ctrl.counters["solved"] == 0


def test_mission_selects_dmpc_and_its_settings():
    mission = with_variant(load_mission(CONFIGS / "paper_3quads.yaml"), DMPC)
    ctrl = assembly.formation_controller(mission, 2)
    assert isinstance(ctrl, DmpcController)
    assert ctrl.params.neighbour_offsets == {1: (0.0, 0.0, 0.5), 3: (0.0, 0.0, -0.5)}
    raw = yaml.safe_load((CONFIGS / "paper_3quads.yaml").read_text())
    raw["controller"]["variant"] = "dmpc"
    raw["controller"]["dmpc"] = {"horizon_steps": 12, "step_s": 0.1}
    tuned = mission_from_document(raw, "test")
    assert assembly.dmpc_params(tuned, 1).horizon_steps == 12
    raw["controller"]["dmpc"] = {"horizon_steps": 1}
    with pytest.raises(ValueError, match="horizon_steps"):
        mission_from_document(raw, "test")


# ---------------------------------------------------------------------------------------------
# The exchange

def test_memory_bus_carries_plans_with_the_network_delay():
    clock = [0.0]
    network = MemoryNetwork(lambda: clock[0], Impairment(delay_s=0.02))
    a, b = network.bus(1, [2], 0.2), network.bus(2, [1], 0.2)
    a.publish_plan(make_plan(vehicle_id=1, sample_time=0.0).encode())
    assert b.latest_plans() == {1: None}
    clock[0] = 0.02
    assert b.latest_plans()[1].sequence == 3 and b.plan_counts()[ACCEPTED] == 1
    assert b.latest_states() == {1: None}                               # plans do not pass as states
    a.close()
    assert b.latest_plans() == {1: None}                                # token gone: forgotten


def test_zenoh_bus_carries_plans_on_their_own_key():
    ports = free_tcp_ports(2)
    a = NeighbourBus(BusConfig(listen=(f"tcp/127.0.0.1:{ports[0]}",)), "dmpctest", 1, [2], neighbour_timeout_s=0.2)
    b = NeighbourBus(BusConfig(listen=(f"tcp/127.0.0.1:{ports[1]}",), connect=(f"tcp/127.0.0.1:{ports[0]}",)),
                     "dmpctest", 2, [1], neighbour_timeout_s=0.2)
    try:
        b.latest_plans()                                                 # subscribes
        wait_for(lambda: b.alive(1) and a.alive(2), WAIT_S, "both tokens")
        sequence = iter(range(10_000))

        def received():
            a.publish_plan(make_plan(vehicle_id=1, sequence=next(sequence), sample_time=0.0).encode())
            return b.latest_plans()[1]

        plan = wait_for(received, WAIT_S, "a plan from vehicle 1")
        assert plan.vehicle_id == 1 and plan.errors.shape == (21, 3)
        a.publish_plan(b"\x01\x00garbage")
        wait_for(lambda: b.latest_plans() and b.plan_counts()["wrong_size"] >= 1, WAIT_S, "the garbage dropped")
        assert b.latest_states() == {1: None}
    finally:
        b.close()
        a.close()


def test_plans_are_sealed_with_the_fleet_key_and_forgeries_counted():
    key, ports = os.urandom(32), free_tcp_ports(2)
    a = NeighbourBus(BusConfig(listen=(f"tcp/127.0.0.1:{ports[0]}",)), "dmpctest", 1, [2], neighbour_timeout_s=0.2,
                     fleet_key=key)
    b = NeighbourBus(BusConfig(listen=(f"tcp/127.0.0.1:{ports[1]}",), connect=(f"tcp/127.0.0.1:{ports[0]}",)),
                     "dmpctest", 2, [1], neighbour_timeout_s=0.2, fleet_key=key)
    config = zenoh.Config()
    config.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{ports[0]}"]))
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("scouting/multicast/enabled", "false")
    try:
        b.latest_plans()
        wait_for(lambda: b.alive(1) and a.alive(2), WAIT_S, "both tokens")
        sequence = iter(range(10_000))

        def received():
            a.publish_plan(make_plan(vehicle_id=1, sequence=next(sequence), sample_time=0.0).encode())
            return b.latest_plans()[1]

        genuine = wait_for(received, WAIT_S, "a sealed plan from vehicle 1")
        key_expr = plan_key("dmpctest", 1)
        forged = make_plan(vehicle_id=1, sequence=10**9, sample_time=0.0).encode()
        with zenoh.open(config) as attacker:
            def forgery_counted():                                       # (re-sent until routed: bounded by WAIT_S)
                attacker.put(key_expr, forged)                           # unsealed
                attacker.put(key_expr, RecordSeal(os.urandom(32)).seal(key_expr, forged))   # wrong key
                return b.latest_plans() and b.plan_counts().get("bad_mac", 0) >= 2

            wait_for(forgery_counted, WAIT_S, "the forgeries counted")
        assert b.latest_plans()[1].sequence < 10**9 and b.latest_plans()[1].sequence >= genuine.sequence
    finally:
        b.close()
        a.close()


# ---------------------------------------------------------------------------------------------
# Flights (offline: the companions' own logic over the lockstep simulator)

def test_paper_mission_flies_with_dmpc_and_exchanges_plans(tmp_path):
    mission = load_mission(CONFIGS / "paper_3quads.yaml")
    result = simulate(mission, tmp_path, variant=DMPC, duration_s=4.0)
    assert result.status.value == "completed"
    assert json.loads((tmp_path / "run.json").read_text())["variant"] == DMPC
    for vid in mission.vehicle_ids:
        summary = json.loads((tmp_path / f"companion_{vid}.json").read_text())["dmpc"]
        assert summary["solved"] >= 400 and summary["exhausted"] == 0
        assert summary["plans"][ACCEPTED] >= 2 * 390                    # both neighbours' plans, every step
        assert sum(v for k, v in summary["plans"].items() if k != ACCEPTED) == 0


def test_dmpc_flights_offline_are_deterministic(tmp_path):
    mission = load_mission(CONFIGS / "paper_3quads.yaml")
    for name in ("a", "b"):
        simulate(mission, tmp_path / name, variant=DMPC, duration_s=1.5)
    for vid in mission.vehicle_ids:
        first = (tmp_path / "a" / f"controller_{vid}.csv").read_bytes()
        assert first == (tmp_path / "b" / f"controller_{vid}.csv").read_bytes() and len(first) > 10_000


def test_a_dead_neighbour_still_hands_a_dmpc_vehicle_to_hold(tmp_path, capsys):
    out = tmp_path / "run"
    assert fleet(["simulate", str(CONFIGS / "paper_3quads.yaml"), "--variant", "dmpc", "--out", str(out),
                       "--duration", "3", "--quiet", "--no-compare", "--fault", "companion_dies:2@1"]) == 1
    events = json.loads((out / "run.json").read_text())["events"]
    lost = [e for e in events if e["kind"] == "neighbour_lost"]
    assert {e["vehicle"] for e in lost} == {1, 3}
    assert {e["vehicle"] for e in events if e["kind"] == "failsafe"} >= {1, 3}


def test_run_variant_hands_the_companions_a_mission_file_with_it(tmp_path, monkeypatch):
    import blf_companion.tools.fleet as fleet_module
    seen = {}

    def fake_run_fleet(mission, mission_path, run_dir, **options):
        seen.update(variant=mission.controller.variant, file=load_mission(mission_path).controller.variant,
                    path=mission_path, run_dir=run_dir)
        return 0

    monkeypatch.setattr(fleet_module, "run_fleet", fake_run_fleet)
    assert fleet(["run", str(CONFIGS / "paper_3quads.yaml"), "--variant", "dmpc", "--out", str(tmp_path / "r"),
                  "--quiet"]) == 0
    assert seen["variant"] == seen["file"] == DMPC and seen["path"] == tmp_path / "r" / "config.yaml"
