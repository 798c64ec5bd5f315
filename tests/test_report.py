"""Report metrics on synthetic run folders with closed-form signals; plots and report.md."""

import json
import math

import numpy as np
import pytest

from blf_companion.tools import report
from blf_companion.runlog import (
    CONTROLLER_COLUMNS, PLANT_COLUMNS, CsvLog, controller_log_path, make_event, plant_log_path,
    write_run_info,
)

DT = 1 / 8  # exact in binary, so window edges such as t = T - 10 fall on samples exactly
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def times(duration_s: float, dt: float = DT, start: float = 0.0) -> np.ndarray:
    return start + np.arange(round(duration_s / dt) + 1) * dt


def write_log(path, cols, t, signals):
    """One CSV log: column t_s = t, columns in ``signals`` (array or scalar), others 0."""
    data = {name: np.zeros(len(t)) for name in cols}
    data["t_s"] = t
    for name, value in signals.items():
        assert name in data, name
        data[name] = np.broadcast_to(value, t.shape)
    with CsvLog(path, cols) as log:
        for k in range(len(t)):
            log.write([data[name][k] for name in cols])


def make_run(run_dir, vehicles, **info):
    """A run folder. ``vehicles``: {id: (t, controller signals, plant signals)}; plant t = t."""
    run_dir.mkdir(parents=True, exist_ok=True)
    ids = list(vehicles)
    base = {
        "mode": "simulate", "variant": "regularized", "fleet": "test", "duration_s": 60.0,
        "gravity_mps2": 9.81, "vehicles": [{"id": i, "mass_kg": 1.47} for i in ids],
        "edges": [[ids[a], ids[b]] for a in range(len(ids)) for b in range(a + 1, len(ids))],
        "omega": {"z": {"track_m": 0.1, "pair_m": 0.1}, "x": {"track_m": 0.49, "pair_m": 0.49},
                  "y": {"track_m": 0.25, "pair_m": 0.25}, "attitude_rad": 1.5},
        "paper_reference": False, "status": "completed", "events": [],
    }
    base.update(info)
    write_run_info(run_dir, base)
    for vid, (t, ctrl, plant) in vehicles.items():
        write_log(controller_log_path(run_dir, vid), CONTROLLER_COLUMNS, t, ctrl)
        write_log(plant_log_path(run_dir, vid), PLANT_COLUMNS, t, plant)
    return run_dir


# ----------------------------------------------------------------------------------------
# Pure helpers
# ----------------------------------------------------------------------------------------


def test_settling_time_uses_last_exit_from_band():
    t = times(8.0)
    # Inside the band on [2, 4), outside again on [4, 6), inside from t = 6 on.
    err = np.where((t < 2) | ((t >= 4) & (t < 6)), 0.05, 0.005)
    settled = report.settling_time(t, err, 0.01)
    # The last outside sample is t = 6 - DT; the linear exit lies between it and t = 6.
    assert 6 - DT < settled < 6
    assert settled == pytest.approx(6 - DT + DT * (0.05 - 0.01) / (0.05 - 0.005))
    assert report.settling_time(t, np.full(t.shape, 0.02), 0.01) is None
    assert report.settling_time(t, np.full(t.shape, 0.001), 0.01) == 0.0
    assert report.settling_time(t[:0], t[:0], 0.01) is None


def test_union_grid_spans_every_series_and_resample_is_nan_outside_each():
    a = np.array([0.0, 1.0, 2.0, 3.0])
    b = np.array([0.5, 1.5, 2.5, 3.5])
    np.testing.assert_array_equal(report.union_grid([a, b]), [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5])
    np.testing.assert_array_equal(report.union_grid([a, a[:0]]), a)
    assert len(report.union_grid([a[:0]])) == 0
    out = report.resample(a, a[:, None] * 2.0, report.union_grid([a, b]))[:, 0]
    np.testing.assert_array_equal(out[:-1], [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    assert math.isnan(out[-1])                       # 3.5: after a's last sample


# ----------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------


def test_rmse_pools_every_sample_of_every_vehicle(tmp_path):
    t1, t2 = times(30 * DT), times(10 * DT)  # 31 and 11 rows
    run = make_run(tmp_path, {
        1: (t1, {"ex_m": 0.003, "ey_m": 0.004}, {}),   # |e| = 0.005
        2: (t2, {"ez_m": -0.012}, {}),                  # |e| = 0.012
    })
    expected = math.sqrt((31 * 0.005**2 + 11 * 0.012**2) / 42)
    assert report.compute_metrics(run)["rmse_m"] == pytest.approx(expected, rel=1e-12)


def test_exponential_decay_steady_state_and_settling(tmp_path):
    t = times(60.0)
    run = make_run(tmp_path, {
        1: (t, {"ex_m": 0.2 * np.exp(-t / 5)}, {}),
        2: (t, {"ey_m": -0.1 * np.exp(-t / 8), "ez_m": 0.0}, {}),
        3: (t, {"ez_m": 0.05 * np.exp(-t / 2)}, {}),
    })
    m = report.compute_metrics(run)
    # Max over the last 10 s ([50, 60]) is vehicle 2 at t = 50.
    assert m["steady_state_error_m"] == pytest.approx(0.1 * math.exp(-50 / 8), rel=1e-12)
    # Each vehicle leaves the 0.01 m band at tau * ln(e0 / 0.01); the slowest one decides.
    slowest = max(5 * math.log(0.2 / 0.01), 8 * math.log(0.1 / 0.01), 2 * math.log(0.05 / 0.01))
    assert m["settling_time_s"] == pytest.approx(slowest, abs=1e-3)
    rms = math.sqrt(np.mean(np.concatenate([(0.2 * np.exp(-t / 5)) ** 2, (0.1 * np.exp(-t / 8)) ** 2,
                                            (0.05 * np.exp(-t / 2)) ** 2])))
    assert m["rmse_m"] == pytest.approx(rms, rel=1e-12)


def test_min_separation_identical_times(tmp_path):
    t = times(5.0)
    # A right triangle with sides 3, 4, 5 that translates: minimum separation 3.
    drift = 0.5 * t
    run = make_run(tmp_path, {
        1: (t, {"x_m": drift, "y_m": 0.0, "z_m": 2.0}, {}),
        2: (t, {"x_m": drift + 3.0, "y_m": 0.0, "z_m": 2.0}, {}),
        3: (t, {"x_m": drift, "y_m": 4.0, "z_m": 2.0}, {}),
    })
    assert report.compute_metrics(run)["min_separation_m"] == pytest.approx(3.0, rel=1e-12)


def test_min_separation_interpolates_unaligned_sitl_times(tmp_path):
    # Vehicle 1 at 100 Hz from t = 0, vehicle 2 at 50 Hz from t = 0.003 (a SITL-like offset).
    t1 = np.arange(0, 1001) * 0.01
    t2 = 0.003 + np.arange(0, 500) * 0.02
    t_kink = t2[250]  # 5.003 s: closest approach, a sample of vehicle 2
    # Both move along x identically (linear: interpolation is exact); the lateral gap is
    # 1 + 0.5 |t - t_kink| (piecewise linear with its kink on a sample): minimum exactly 1.
    run = make_run(tmp_path, {
        1: (t1, {"x_m": t1, "y_m": 0.0}, {}),
        2: (t2, {"x_m": t2, "y_m": 1.0 + 0.5 * np.abs(t2 - t_kink)}, {}),
    })
    m = report.compute_metrics(run)
    assert m["min_separation_m"] == pytest.approx(1.0, abs=1e-9)
    # A naive row-by-row comparison would pair t1[k] with t2[k]: far from 1.
    assert math.hypot(t2[250] - t1[250], 1.0) > 1.0 + 1e-3


def test_margins_thrust_step_times_and_saturation(tmp_path):
    t = times(20.0)  # 161 rows
    n = len(t)
    tilt = np.zeros(n)
    tilt[10:20] = 1                      # 10 rows
    thrust = np.zeros(n)
    thrust[15:25] = 1                    # 10 rows, 5 of them shared with tilt
    torque = np.zeros(n)
    torque[100:107] = 1                  # 7 plant rows
    margin = 0.9 - 0.5 * np.exp(-((t - 7.0) ** 2))   # minimum 0.4 at t = 7 (a sample)
    run = make_run(tmp_path, {
        1: (t, {"margin_min": margin, "u1_n": 14.0 + 0.05 * t, "compute_us": 1.0 + np.arange(n),
                "sat_tilt": tilt, "sat_thrust": thrust},
            {"att_margin": 0.8, "sat_torque": torque}),
        2: (t, {"margin_min": 0.7, "u1_n": 14.5, "compute_us": 1.0 + n + np.arange(n)},
            {"att_margin": 0.95 - 0.6 * np.exp(-((t - 12.0) ** 2))}),  # minimum 0.35 at t = 12
    })
    m = report.compute_metrics(run)
    assert m["min_barrier_margin_by_kind"]["position"] == pytest.approx(0.4, rel=1e-12)
    assert m["min_barrier_margin_by_kind"]["attitude"] == pytest.approx(0.35, rel=1e-12)
    assert m["min_barrier_margin"] == pytest.approx(0.35, rel=1e-12)
    # Mean of a ramp over evenly spaced samples of [15, 20] is its value at 17.5.
    assert m["u1_final_n"] == pytest.approx([14.0 + 0.05 * 17.5, 14.5], rel=1e-12)
    # compute_us pooled = 1..2n; linear-interpolated percentile q is 1 + q/100 (2n - 1).
    assert m["controller_step_us_p50"] == pytest.approx(1 + 0.50 * (2 * n - 1))
    assert m["controller_step_us_p99"] == pytest.approx(1 + 0.99 * (2 * n - 1))
    assert m["controller_step_us_mean"] == pytest.approx((1 + 2 * n) / 2)
    assert m["saturation_events_by_kind"] == {"tilt": 10, "thrust": 10, "torque": 7}
    assert m["saturation_events"] == 15 + 7
    assert m["first_breach_t_s"] is None
    assert (m["mode"], m["variant"], m["status"], m["duration_s"]) == ("simulate", "regularized",
                                                                       "completed", 60.0)
    assert m["status_detail"] == "completed"
    assert m["logged_duration_s"] == 20.0


def test_adding_a_mode_specific_metric_is_one_function(tmp_path, monkeypatch):
    monkeypatch.setattr(report, "_METRICS", list(report._METRICS))

    @report.metric("rows_total", modes=("sitl",))
    def _rows(run):
        return sum(len(run.controller[v]) for v in run.vehicle_ids)

    t = times(2.0)
    sim = make_run(tmp_path / "sim", {1: (t, {}, {})})
    sitl = make_run(tmp_path / "sitl", {1: (t, {}, {}), 2: (t, {"x_m": 1.0}, {})}, mode="sitl")
    assert "rows_total" not in report.compute_metrics(sim)
    assert report.write_report(sitl)["rows_total"] == 2 * len(t)
    assert "- rows_total: 34" in (sitl / "report.md").read_text()


# ----------------------------------------------------------------------------------------
# write_report
# ----------------------------------------------------------------------------------------


def three_vehicle_signals(t):
    """Paper-like circular references with decaying errors and small torques."""
    vehicles = {}
    for k, vid in enumerate((1, 2, 3)):
        xd, yd, zd = 4 * np.sin(0.5 * t), 4 * np.cos(0.5 * t), -0.1 * t + 0.5 * k
        e = 0.05 * np.exp(-t / (3 + k))
        ctrl = {"x_m": xd + e, "y_m": yd, "z_m": zd, "xd_m": xd, "yd_m": yd, "zd_m": zd, "ex_m": e,
                "roll_rad": 0.1 * np.sin(0.5 * t), "roll_d_rad": 0.1 * np.sin(0.5 * t + 0.05),
                "u1_n": 14.5, "margin_min": 1 - e / 0.1, "compute_us": 40.0 + k}
        plant = {"x_m": xd + e, "y_m": yd, "z_m": zd, "roll_rad": 0.1 * np.sin(0.5 * t),
                 "tau_x_nm": 0.01 * np.exp(-t), "thrust_n": 14.5, "att_margin": 0.99}
        vehicles[vid] = (t, ctrl, plant)
    return vehicles


def table_rows(markdown: str) -> dict[str, list[str]]:
    """Markdown table rows by their first cell (label) -> the remaining cells."""
    rows = {}
    for line in markdown.splitlines():
        if line.startswith("| ") and not line.startswith("| |"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            rows[cells[0]] = cells[1:]
    return rows


def assert_png(path):
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and len(data) > 1000, path


def test_write_report_with_paper_row_and_breached_variant(tmp_path):
    t = times(30.0, dt=0.05)
    run = make_run(tmp_path / "run", three_vehicle_signals(t), paper_reference=True, duration_s=30.0)
    t_short = times(3.2, dt=0.05)
    breach = (t_short >= 3.2).astype(float)
    make_run(tmp_path / "run" / "variants" / "paper",
             {vid: (t_short, {"ez_m": 0.02 + 0.02 * t_short, "breach": breach}, {}) for vid in (1, 2, 3)},
             variant="paper", status="breach", duration_s=30.0,
             events=[make_event(3.2, "breach", vehicle=2, detail="z pair barrier")])

    m = report.write_report(run)

    assert json.loads((run / "metrics.json").read_text())["rmse_m"] == pytest.approx(m["rmse_m"])
    sub = json.loads((run / "variants" / "paper" / "metrics.json").read_text())
    assert sub["status_detail"] == "breach at t=3.200 s (vehicle 2: z pair barrier)"
    assert sub["first_breach_t_s"] == pytest.approx(3.2)
    assert m["variants"]["paper"]["variant"] == "paper"
    # Slowest vehicle (tau = 5 s) leaves the band at 5 ln(5).
    assert m["settling_time_s"] == pytest.approx(5 * math.log(5), abs=1e-2)

    text = (run / "report.md").read_text()
    rows = table_rows(text)
    assert rows["Paper (Table 1), proposed BLF"] == ["50", "0.0083", "53.741", "–", "–", "0.0083", "reported"]
    assert rows["Paper (Table 1), Kuriki & Namerikawa 2015 (DMPC)"] == [
        "fluctuating", "0.2374", "5000", "–", "–", "0.2288", "reported"]
    this_run = rows["This run (`regularized`)"]
    assert float(this_run[0]) == pytest.approx(5 * math.log(5), abs=1e-2)
    assert float(this_run[2]) == pytest.approx(41.0)   # mean of 40, 41, 42 us
    assert float(this_run[3]) == pytest.approx(41.0)   # their median
    assert this_run[6] == "completed"
    assert rows["variants/paper (`paper`)"][0] == "not settled"
    assert rows["variants/paper (`paper`)"][6] == "breach at t=3.200 s (vehicle 2: z pair barrier)"
    for file_name, _, _, _ in report.PLOTS:
        assert f"(plots/{file_name})" in text
        assert_png(run / "plots" / file_name)


def test_paper_row_only_when_requested(tmp_path):
    t = times(4.0)
    run = make_run(tmp_path, three_vehicle_signals(t), paper_reference=False)
    report.write_report(run)
    rows = table_rows((run / "report.md").read_text())
    assert not any(label.startswith("Paper") for label in rows)
    assert list(rows) == ["This run (`regularized`)"]


def test_short_breached_run_still_reports(tmp_path):
    t = times(2.0)                      # 2 s of data: less than the 10 s steady-state window
    err = 0.02 + 0.04 * t               # grows until the barrier is hit
    breach = (t >= 1.5).astype(float)
    run = make_run(tmp_path, {
        1: (t, {"ez_m": err, "breach": breach, "u1_n": 15.0}, {}),
        2: (t, {"ez_m": -0.5 * err, "x_m": 1.0}, {}),
    }, status="breach")
    m = report.write_report(run)
    assert m["steady_state_error_m"] == pytest.approx(0.02 + 0.04 * 2.0)  # whole log
    assert m["settling_time_s"] is None
    assert m["u1_final_n"] == [15.0, 0.0]
    assert m["status_detail"] == "breach at t=1.500 s"   # no event: first breach-flagged step
    text = (run / "report.md").read_text()
    assert "not settled" in text and "breach at t=1.500 s" in text
    assert json.loads((run / "metrics.json").read_text())["settling_time_s"] is None
    for file_name, _, _, _ in report.PLOTS:
        assert_png(run / "plots" / file_name)


def test_run_that_never_logged_a_row(tmp_path):
    run = make_run(tmp_path, {1: (times(0.0)[:0], {}, {}), 2: (times(0.0)[:0], {}, {})},
                   status="aborted", events=[make_event(0.0, "aborted", detail="initial error outside barrier")])
    m = report.write_report(run)
    assert m["rmse_m"] is None and m["min_separation_m"] is None and m["u1_final_n"] == [None, None]
    assert m["status_detail"] == "aborted at t=0.000 s (initial error outside barrier)"
    assert "no samples" in (run / "report.md").read_text()


@pytest.mark.parametrize("rtf, behind", [(0.99, False), (0.30, True)])
def test_sitl_pace_and_cpu_reported_and_a_slow_sitl_flagged(tmp_path, rtf, behind):
    t = times(2.0)
    run = make_run(tmp_path / "sitl", {1: (t, {}, {}), 2: (t, {}, {})}, mode="sitl")
    (run / "plant_summary.json").write_text(json.dumps(
        {"speed": 1.0, "real_time_factor": rtf, "cpu_cores": 0.25, "vehicles": {
            "1": {"mavlink_bad_packets": 0}, "2": {"mavlink_bad_packets": 1}}}))
    for vid, per_step in ((1, 0.2), (2, 0.4)):
        (run / f"companion_{vid}.json").write_text(json.dumps(
            {"bus": {}, "track_cpu": {"cpu_per_step_ms": per_step}}))
    m = report.write_report(run)
    assert m["real_time_factor"] == rtf and m["plant_cpu_cores"] == 0.25
    assert m["companion_cpu_per_step_ms"] == [0.2, 0.4] and m["mavlink_bad_packets"] == 1
    text = (run / "report.md").read_text()
    assert f"real-time factor {rtf:.5g} (target 1)" in text
    assert "companions mean 0.3 / max 0.4 ms per step" in text
    assert ("The SITL fell behind" in text) == behind


def test_table_gives_the_blf_dmpc_compute_ratio_and_the_solver_outcomes(tmp_path):
    t = times(4.0)
    signals = three_vehicle_signals(t)                                   # BLF: 40, 41, 42 µs
    dmpc = {vid: (tt, {**ctrl, "compute_us": 10.0 * ctrl["compute_us"]}, plant)
            for vid, (tt, ctrl, plant) in signals.items()}                 # DMPC: 400, 410, 420 µs
    run = make_run(tmp_path / "run", dmpc, variant="dmpc")
    for vid in dmpc:
        (run / f"companion_{vid}.json").write_text(json.dumps(
            {"dmpc": {"solved": 70 + vid, "fallback_steps": vid, "exhausted": 0, "iterations": 500,
                      "plans": {"accepted": 160}}}))
    make_run(tmp_path / "run" / "variants" / "compensated", signals, variant="compensated")
    m = report.write_report(run)
    assert m["dmpc_solver"] == {"solved": 216, "fallback_steps": 6, "exhausted": 0, "iterations": 1500}
    assert m["variants"]["compensated"]["dmpc_solver"] is None
    text = (run / "report.md").read_text()
    ratio = next(line for line in text.splitlines() if line.startswith("- Compute ratio BLF : DMPC"))
    assert "medians 1 : 10," in ratio and "means 1 : 10 " in ratio
    assert "solved 216, fallback_steps 6, exhausted 0" in text
