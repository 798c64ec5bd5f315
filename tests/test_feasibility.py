"""The preflight feasibility check (control/feasibility.py) and `blf-fleet validate`'s use of it."""
from pathlib import Path

import pytest
import yaml

from blf_companion.tools.cli import fleet
from blf_companion.control.compensated import COMPENSATED
from blf_companion.control.feasibility import FeasibilityCheck, check_feasibility
from blf_companion.control.formation import REGULARIZED
from blf_companion.mission import load_mission

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper_3quads.yaml"


def mission_with(tmp_path, edit):
    raw = yaml.safe_load(PAPER.read_text())
    edit(raw)
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def narrow_y(raw):
    raw["controller"]["omega"]["y"] = {"track_m": 0.11, "pair_m": 0.11}


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "configs").glob("*.yaml")))
def test_shipped_missions_are_feasible_with_their_default_law(name):
    mission = load_mission(ROOT / "configs" / name)
    report = check_feasibility(mission)
    assert report.variant == COMPENSATED and report.level == "ok", report.lines()


def test_narrow_y_barrier_is_flagged_with_numbers(tmp_path, capsys):
    # Issue 9's example: Ω_y = 0.11 m, e_y(0) = −0.1 m passes the precondition at 91 % of the barrier.
    path = mission_with(tmp_path, narrow_y)
    assert fleet(["validate", str(path)]) == 0                # a warning, not a certain breach
    out = capsys.readouterr().out
    assert out.count("warn: margin: vehicle") == 3 and "is 91 % of Ω = 0.11 m (margin 9 %)" in out
    assert "ok with warnings" in out
    # The regularized law asks for far more than the vehicle has at that start (it clips 174 times
    # offline): the check names the demanded tilt and thrust and the bandwidth.
    report = check_feasibility(load_mission(path), REGULARIZED)
    demand = [f for f in report.findings if f.check == "demand" and f.level == "warn"]
    assert len(demand) == 6 and all(f.value > f.limit for f in demand)
    tilt = [f for f in demand if "tilt" in f.message]
    assert all(f.value > 1.5 for f in tilt)                   # ~90° asked, 45° available
    band = [f for f in report.findings if f.check == "bandwidth" and f.level == "warn" and "vehicle" in f.message]
    assert band and all(f.value > 3 * f.limit for f in band)


def test_reference_beyond_the_tilt_limit_is_refused(tmp_path, capsys):
    # A 1° tilt limit cannot fly the 1 m/s² circle (it needs atan(1/9.8) = 5.83°): breach certain.
    path = mission_with(tmp_path, lambda r: r["controller"].update(tilt_max_deg=1.0))
    assert fleet(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert "refuse: reference: vehicle 1: the reference needs 5.83° of tilt (limit 1.0°;" in err
    assert "infeasible" in err


def test_a_brief_tilt_peak_of_the_reference_is_a_warning_not_a_refusal(tmp_path):
    # A 0.4 m step smoothed over 0.5 s peaks above 45° for a moment: the shortfall moves the
    # vehicle far less than its 0.6 m barrier (tests/test_companion_sitl.py flies it).
    def step(raw):
        raw["reference"] = {"type": "waypoints", "points_m": [[0, 0, 1.5], [0.4, 0, 1.5]], "speed_mps": 0.8,
                            "start_time_s": 3.0}
        raw["duration_s"] = 7.0
        raw["controller"]["omega"]["x"] = {"track_m": 0.6, "pair_m": 0.6}
        for v in raw["vehicles"]:
            v["initial"]["position_m"] = [0.0, 0.0, 1.5]
            v["initial"]["velocity_mps"] = [0.0, 0.0, 0.0]
            v["offset_m"] = [0.0, 0.0, 0.0]
    report = check_feasibility(load_mission(mission_with(tmp_path, step)))
    reference = [f for f in report.findings if f.check == "reference" and "tilt" in f.message]
    assert reference and all(f.level == "warn" for f in reference), [f.message for f in reference]


def test_initial_velocity_that_cannot_brake_is_refused(tmp_path, capsys):
    # e_y(0) = −0.1 m with ė_y(0) = −8 m/s: 64/(2·0.15) = 213 m/s² needed to stop before Ω_y.
    def edit(raw):
        raw["vehicles"][1]["initial"]["velocity_mps"][1] = -8.0
    path = mission_with(tmp_path, edit)
    assert fleet(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert "refuse: braking: vehicle 2 y track" in err and "213.33 m/s² to stop" in err


def test_preflight_can_pass_measured_states():
    mission = load_mission(PAPER)
    ok = check_feasibility(mission)
    assert ok.level == "ok"
    s = mission.vehicle_reference(1).sample(0.0)
    near = (s.position_m - [0.0, 0.24, 0.0], s.velocity_mps)     # e_y = −0.24 m: 96 % of Ω_y
    report = check_feasibility(mission, initial={1: near})
    assert report.level == "warn"
    assert any(f.check == "margin" and "vehicle 1 y track" in f.message and f.level == "warn"
               for f in report.findings)
    outside = (s.position_m + [0.0, 0.26, 0.0], s.velocity_mps)  # beyond Ω_y: precondition fails
    assert check_feasibility(mission, initial={1: outside}).level == "refuse"


def test_fastest_formation_mode_is_checked_against_the_attitude_bandwidth():
    # Complete graph on 3: λ_max(L) = 3.  c = 1 (regularized): gain ×7, pole 24.1 rad/s > 60/3;
    # the compensated default's c = 0.5: gain ×4, pole 13.2 rad/s.
    mission = load_mission(PAPER)
    modes = {v: [f for f in check_feasibility(mission, v).findings if "formation mode" in f.message]
             for v in (REGULARIZED, COMPENSATED)}
    assert [f.level for f in modes[REGULARIZED]] == ["warn"] * 3
    assert modes[REGULARIZED][0].value == pytest.approx(24.1, abs=0.05)
    assert [f.level for f in modes[COMPENSATED]] == ["ok"] * 3
    assert modes[COMPENSATED][0].value == pytest.approx(13.2, abs=0.05)


def test_a_ground_start_with_a_join_is_checked_from_zero_errors_even_with_measured_states():
    # A companion's preflight passes the measured states: on the ground, 3 m below the formation.
    # The join starts every error at zero, so only the reference and bandwidth checks apply.
    mission = load_mission(ROOT / "configs" / "ground_helix_3quads.yaml")
    measured = {v.id: (v.initial.position_m, (0.0, 0.0, 0.05)) for v in mission.vehicles}
    report = check_feasibility(mission, initial=measured)
    assert report.level != "refuse", report.lines()
    assert not [f for f in report.findings if f.check in ("margin", "braking") and f.level != "ok"]


def test_per_vehicle_checks_together_make_the_fleet_check():
    """A companion checks only its own vehicle (FeasibilityCheck(vehicles=[id])): over the fleet,
    those reports hold exactly the findings of the whole-fleet check, pairs included, from a
    measured start where every pair error differs (vehicle 1 pushed near its z barrier, 2 moving)."""
    mission = load_mission(ROOT / "configs" / "rings_10quads.yaml")
    initial = {}
    for k, vid in enumerate(mission.vehicle_ids):
        v = mission.vehicle(vid)
        p = [float(c) for c in v.initial.position_m]
        p[2] += 0.013 * k * (-1) ** k
        initial[vid] = (p, [0.0, 0.02 * k, 0.0])
    whole = check_feasibility(mission, initial=initial)
    parts = [f for vid in mission.vehicle_ids
             for f in FeasibilityCheck(mission, vehicles=[vid]).report(initial).findings]
    assert len({f.message for f in whole.findings}) > len(mission.vehicle_ids)
    assert sorted(f.message for f in whole.findings) == sorted(set(f.message for f in parts))
    assert any("pair" in f.message for f in parts)
