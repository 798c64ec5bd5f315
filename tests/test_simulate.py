"""blf-fleet simulate / validate / report end to end, and the paper scenario's acceptance figures."""
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from blf_companion.tools.cli import fleet
from blf_companion.runlog import load_log

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper_3quads.yaml"


def paper_raw():
    return yaml.safe_load(PAPER.read_text())


def write_config(tmp_path, raw, name="mission.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(raw))
    return path


def test_validate_accepts_paper_and_rejects_bad_input(tmp_path, capsys):
    assert fleet(["validate", str(PAPER)]) == 0
    raw = paper_raw()
    raw["controller"]["omega"]["y"]["track_m"] = 0.05   # e_y(0) = −0.1 is then outside its barrier
    bad = write_config(tmp_path, raw)
    capsys.readouterr()
    assert fleet(["validate", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err and "precondition" in err


def test_simulate_refuses_bad_input_and_runs_nothing(tmp_path, capsys):
    raw = paper_raw()
    raw["vehicles"][0]["mass_kg"] = -1.0
    bad = write_config(tmp_path, raw)
    out = tmp_path / "run"
    assert fleet(["simulate", str(bad), "--out", str(out), "--quiet"]) == 2
    assert not out.exists()
    assert "mass_kg" in capsys.readouterr().err


def test_short_simulation_writes_a_complete_deterministic_run_folder(tmp_path):
    runs = [tmp_path / "a", tmp_path / "b"]
    for run in runs:
        assert fleet(["simulate", str(PAPER), "--out", str(run), "--duration", "2", "--quiet"]) == 0
    a, b = runs
    for name in ("config.yaml", "run.json", "metrics.json", "report.md", "controller_1.csv", "plant_3.csv"):
        assert (a / name).is_file(), name
    assert len(list((a / "plots").glob("*.png"))) >= 7
    info = json.loads((a / "run.json").read_text())
    assert info["mode"] == "simulate" and info["variant"] == "compensated" and info["status"] == "completed"
    # The other variant flown beside it.
    assert json.loads((a / "variants" / "regularized" / "run.json").read_text())["variant"] == "regularized"
    log_a = load_log(a / "controller_2.csv")
    # Tracking from the start (a few control periods for the release to be heard, as in the SITL)
    # to the end, one row per control period (control_hz = 100).
    # Its samples are staggered against vehicle 1's by 2 ms, as sim-plant staggers them.
    assert log_a["t_s"][0] <= 0.05 and log_a["t_s"][-1] == pytest.approx(2.0, abs=0.01)
    assert np.allclose(np.diff(log_a["t_s"]), 0.01)
    for name in ("controller_1.csv", "controller_2.csv", "controller_3.csv", "plant_1.csv", "run.json"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name    # deterministic
    # Logged errors are position minus reference, as the column says.
    assert np.allclose(log_a["ey_m"], log_a["y_m"] - log_a["yd_m"])
    metrics = json.loads((a / "metrics.json").read_text())
    assert metrics["mode"] == "simulate" and metrics["duration_s"] == pytest.approx(60.0)


def test_an_infeasible_mission_is_refused_before_anything_flies(tmp_path, capsys):
    # A 1° tilt limit cannot hold the 1 m/s² circle (it needs ~5.8°): a breach is certain.
    raw = paper_raw()
    raw["controller"]["tilt_max_deg"] = 1.0
    cfg = write_config(tmp_path, raw)
    out = tmp_path / "run"
    assert fleet(["simulate", str(cfg), "--out", str(out), "--duration", "10", "--quiet", "--no-compare"]) == 2
    assert "refuse: reference" in capsys.readouterr().err and not out.exists()


def test_a_breach_in_flight_is_reported_and_the_vehicle_holds(tmp_path, capsys):
    # The regularized law from issue 9's asymmetric start (y errors -0.10/-0.09/-0.08 m): it
    # breaches a pair barrier within a second (tests/test_saturation.py for every variant).
    raw = paper_raw()
    for vehicle, y in zip(raw["vehicles"], (3.90, 3.91, 3.92)):
        vehicle["initial"]["position_m"][1] = y
    cfg = write_config(tmp_path, raw)
    out = tmp_path / "run"
    assert fleet(["simulate", str(cfg), "--out", str(out), "--duration", "3", "--quiet", "--no-compare",
                  "--variant", "regularized"]) == 1
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "breach"
    event = next(e for e in info["events"] if e["kind"] == "breach")
    assert "barrier breach" in event["detail"] and event["t_s"] < 3
    # The breaching vehicle's last tracked step is the breach; then its fail-safe holds.
    log = load_log(out / f"controller_{event['vehicle']}.csv")
    assert log["t_s"][-1] == pytest.approx(event["t_s"])
    assert np.all(np.isfinite(log["u1_n"])) and log["breach"][-1] == 1.0
    assert any(e["kind"] == "failsafe" and e["vehicle"] == event["vehicle"] for e in info["events"])
    assert "breach" in capsys.readouterr().err
    assert (out / "report.md").is_file()


def test_report_rerenders_from_logs(tmp_path):
    out = tmp_path / "run"
    assert fleet(["simulate", str(PAPER), "--out", str(out), "--duration", "1", "--quiet", "--no-compare"]) == 0
    (out / "report.md").unlink()
    (out / "metrics.json").unlink()
    assert fleet(["report", str(out)]) == 0
    assert (out / "report.md").is_file() and (out / "metrics.json").is_file()
    assert fleet(["report", str(tmp_path)]) == 2      # not a run folder


def test_paper_scenario_meets_the_acceptance_figures(tmp_path):
    """Issue 'Control core …', Done when: the regularized variant on configs/paper_3quads.yaml
    (no longer the default; the compensated default's figures are in tests/test_saturation.py)."""
    out = tmp_path / "paper"
    assert fleet(["simulate", str(PAPER), "--out", str(out), "--quiet", "--no-compare",
                  "--variant", "regularized"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["variant"] == "regularized" and m["duration_s"] == 60
    assert m["rmse_m"] <= 0.0065
    assert m["steady_state_error_m"] <= 0.001
    assert m["settling_time_s"] <= 2.0
    assert m["min_barrier_margin"] > 0
    g = 9.8
    expected_u1 = 1.47 * math.sqrt(g * g + (4 * 0.5 ** 2) ** 2)   # E7: m √(g² + a_c²) = 14.48 N
    assert len(m["u1_final_n"]) == 3
    for u1 in m["u1_final_n"]:
        assert abs(u1 - expected_u1) <= 0.002 * expected_u1


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "configs").glob("*.yaml")))
def test_every_shipped_mission_validates(name):
    assert fleet(["validate", str(ROOT / "configs" / name)]) == 0
