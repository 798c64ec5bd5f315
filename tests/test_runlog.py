"""Run-folder log format: column lists, CsvLog writer (flush policy), load_log round trip."""

import csv
import json

import numpy as np
import pytest

from blf_companion import runlog
from blf_companion.runlog import CONTROLLER_COLUMNS, PLANT_COLUMNS, CsvLog, load_log

# The column names as the issue specifies them, in order.
SPEC_CONTROLLER = (
    "t_s x_m y_m z_m vx_mps vy_mps vz_mps roll_rad pitch_rad yaw_rad xd_m yd_m zd_m "
    "vxd_mps vyd_mps vzd_mps ex_m ey_m ez_m evx_mps evy_mps evz_mps Bx By Bz Ax Ay Az "
    "alphax alphay alphaz margin_min u1_n thrust_norm roll_d_rad pitch_d_rad yaw_d_rad "
    "rate_ff_p rate_ff_q rate_ff_r sat_tilt sat_thrust breach compute_us sample_age_ms "
    "neighbour_age_max_ms"
).split()
SPEC_PLANT = (
    "t_s x_m y_m z_m vx_mps vy_mps vz_mps roll_rad pitch_rad yaw_rad roll_sp_rad "
    "pitch_sp_rad yaw_sp_rad thrust_n tau_x_nm tau_y_nm tau_z_nm att_margin sat_torque"
).split()


class FakeClock:
    """Injected wall clock [s]."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def on_disk_rows(path) -> list[str]:
    """Data lines visible to another reader right now (header excluded)."""
    return [line for line in path.read_text().split("\n")[1:] if line]


def test_column_lists_match_spec():
    assert CONTROLLER_COLUMNS == tuple(SPEC_CONTROLLER)
    assert PLANT_COLUMNS == tuple(SPEC_PLANT)


def test_round_trip_exact_floats_sequence_and_dict_rows(tmp_path):
    cols = ("t_s", "ex_m", "flag")
    rows = [
        (0.0, 1.2345678901234567e-4, 0.0),
        (0.01, -3.3e-9, 1.0),
        (1e6 + 0.1, float("nan"), 0.0),
        (2.5, -0.0, float("inf")),
    ]
    path = tmp_path / "log.csv"
    with CsvLog(path, cols) as log:
        for row in rows[:2]:
            log.write(row)
        for row in rows[2:]:
            log.write(dict(zip(cols, row)))
        log.write(np.array([3.0, np.float32(0.5), True]))  # numpy scalars and bools are accepted

    loaded = load_log(path)
    assert loaded.dtype.names == cols
    assert len(loaded) == 5
    expected = np.array(rows + [(3.0, 0.5, 1.0)])
    for c, name in enumerate(cols):
        np.testing.assert_array_equal(loaded[name], expected[:, c])  # bit-exact, NaN == NaN

    # Plain numpy and the csv module read the same file.
    generic = np.genfromtxt(path, delimiter=",", names=True)
    assert generic.dtype.names == cols
    np.testing.assert_array_equal(generic["ex_m"], expected[:, 1])
    with open(path, newline="") as f:
        header = next(csv.reader(f))
    assert tuple(header) == cols


def test_full_controller_columns_round_trip(tmp_path):
    path = tmp_path / "controller_1.csv"
    values = np.arange(len(CONTROLLER_COLUMNS), dtype=float) * 1e-4 + 1e-12
    with CsvLog(path, CONTROLLER_COLUMNS) as log:
        log.write(values)
    loaded = load_log(path)
    assert len(loaded) == 1
    for c, name in enumerate(CONTROLLER_COLUMNS):
        assert loaded[name][0] == values[c]


def test_flush_at_most_one_interval_after_write(tmp_path):
    clock = FakeClock()
    path = tmp_path / "log.csv"
    log = CsvLog(path, ("t_s",), flush_interval_s=1.0, clock=clock)
    assert path.read_text() == "t_s\n"  # the header is on disk at once
    for now in (0.0, 0.3, 0.6, 0.9):
        clock.now = now
        log.write([now])
    # Less than one interval since the last flush: still buffered (64 KiB buffer).
    assert on_disk_rows(path) == []
    clock.now = 1.0
    log.write([1.0])
    assert [float(row) for row in on_disk_rows(path)] == [0.0, 0.3, 0.6, 0.9, 1.0]
    clock.now = 1.5
    log.write([1.5])
    assert len(on_disk_rows(path)) == 5
    log.close()
    assert len(on_disk_rows(path)) == 6
    log.close()  # idempotent


def test_context_manager_flushes_on_exception(tmp_path):
    path = tmp_path / "log.csv"
    with pytest.raises(RuntimeError):
        with CsvLog(path, ("a", "b"), clock=FakeClock()) as log:
            log.write([1.0, 2.0])
            raise RuntimeError("crash inside the loop")
    assert on_disk_rows(path) == ["1,2"]


def test_rejects_malformed_rows(tmp_path):
    with CsvLog(tmp_path / "log.csv", ("a", "b")) as log:
        with pytest.raises(ValueError, match="2 columns"):
            log.write([1.0])
        with pytest.raises(ValueError, match="missing"):
            log.write({"a": 1.0})
        with pytest.raises(ValueError, match="unknown"):
            log.write({"a": 1.0, "b": 2.0, "c": 3.0})
    with pytest.raises(ValueError, match="duplicate"):
        CsvLog(tmp_path / "dup.csv", ("a", "a"))


def test_load_drops_partial_last_line_and_handles_header_only(tmp_path):
    path = tmp_path / "crashed.csv"
    path.write_text("t_s,x_m\n0.0,1.5\n0.01,1.25\n0.02,1.2")  # killed mid-row
    loaded = load_log(path)
    np.testing.assert_array_equal(loaded["t_s"], [0.0, 0.01])
    np.testing.assert_array_equal(loaded["x_m"], [1.5, 1.25])

    empty = tmp_path / "empty.csv"
    CsvLog(empty, PLANT_COLUMNS).close()
    loaded = load_log(empty)
    assert len(loaded) == 0
    assert loaded.dtype.names == PLANT_COLUMNS


def test_run_info_round_trip_and_layout(tmp_path):
    info = {
        "mode": "simulate", "variant": "regularized", "fleet": "f", "duration_s": 60.0,
        "gravity_mps2": 9.81, "vehicles": [{"id": 1, "mass_kg": 1.47}, {"id": 2, "mass_kg": 1.5}],
        "edges": [[1, 2]], "omega": {"z": {"track_m": 0.1, "pair_m": 0.1}, "attitude_rad": 1.5},
        "paper_reference": False, "status": "breach",
        "events": [runlog.make_event(3.25, "breach", vehicle=2, detail="z pair")],
    }
    runlog.write_run_info(tmp_path, info)
    assert runlog.read_run_info(tmp_path) == info
    assert json.loads((tmp_path / "run.json").read_text())["events"][0] == {
        "t_s": 3.25, "kind": "breach", "vehicle": 2, "detail": "z pair"}
    with pytest.raises(ValueError, match="status"):
        runlog.write_run_info(tmp_path, {k: v for k, v in info.items() if k != "status"})

    with CsvLog(runlog.controller_log_path(tmp_path, 1), CONTROLLER_COLUMNS) as log:
        log.write(np.zeros(len(CONTROLLER_COLUMNS)))
    run = runlog.load_run(tmp_path)
    assert run.vehicle_ids == [1, 2]
    assert len(run.controller[1]) == 1
    # Vehicle 2 never logged, no plant logs: zero-row arrays with the right columns.
    assert len(run.controller[2]) == 0 and run.controller[2].dtype.names == CONTROLLER_COLUMNS
    assert run.plant[1].dtype.names == PLANT_COLUMNS

    assert runlog.variant_dirs(tmp_path) == []
    sub = tmp_path / "variants" / "paper"
    sub.mkdir(parents=True)
    (tmp_path / "variants" / "not_a_run").mkdir()
    runlog.write_run_info(sub, info)
    assert runlog.variant_dirs(tmp_path) == [sub]
