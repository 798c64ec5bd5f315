"""File-system faults: output folders refused before anything starts (exit 2, one line), a disk
that fills mid-flight never raises (the flight goes on, the loss is counted), and any run
folder, a partial one too, gets a report that says what is missing."""

import contextlib
import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from blf_companion import companion_cli
from missions import shortened
from blf_companion.link import Tlog
from blf_companion.mission import load_mission
from blf_companion.outdir import OutputDirError, check_output_dir, estimated_bytes, free_bytes
from blf_companion import runlog
from blf_companion.runlog import (CONTROLLER_COLUMNS, CsvLog, FlightStatus, RUN_INFO_FILE, controller_log_path,
                                  drop_ballast, load_log, plant_log_path, reserve_ballast)
from blf_companion.tools import report
from blf_companion.tools.cli import fleet
from blf_companion.tools.simulate import simulate
from sim_plant import cli as plant_cli

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper_3quads.yaml"
DEV_FULL = Path("/dev/full")        # every write: ENOSPC, as a full disk
needs_dev_full = pytest.mark.skipif(not DEV_FULL.exists(), reason="no /dev/full on this system")


@contextlib.contextmanager
def tmpfs(path: Path, size: str, read_only: bool = False):
    """A tmpfs of ``size`` mounted on ``path`` while the block runs; skips without the right to mount."""
    path.mkdir(parents=True, exist_ok=True)
    mount = shutil.which("mount")
    if mount is None or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root and mount(8)")
    options = f"size={size}" + (",ro" if read_only else "")
    done = subprocess.run([mount, "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", str(path)], check=True)


# ---- before anything starts -----------------------------------------------------------------

def test_check_output_dir_refuses_a_file_a_path_under_a_file_and_too_little_room(tmp_path):
    a_file = tmp_path / "taken"
    a_file.write_text("x")
    with pytest.raises(OutputDirError, match="exists and is not a folder"):
        check_output_dir(a_file, 0)
    with pytest.raises(OutputDirError, match="cannot create it: Not a directory"):
        check_output_dir(a_file / "run", 0)
    with pytest.raises(OutputDirError, match="MB free, the run needs about"):
        check_output_dir(tmp_path / "run", free_bytes(tmp_path) + 10**9)
    assert check_output_dir(tmp_path / "new" / "run", 1000).is_dir()


def test_a_read_only_folder_is_refused(tmp_path):
    with tmpfs(tmp_path / "ro", "1m", read_only=True) as ro:
        with pytest.raises(OutputDirError, match="not writable: Read-only file system"):
            check_output_dir(ro, 0)


def test_the_estimate_grows_with_the_mission():
    mission = load_mission(PAPER)
    short, long = (estimated_bytes(mission, ("controller",), duration_s=d, report=False) for d in (10.0, 100.0))
    # rows: control rate x (duration + join + landing) x vehicles, at the measured row size
    assert long - short == pytest.approx(90.0 * mission.rates.control_hz * len(mission.vehicles) * 930, rel=1e-6)


def one_error_line(capsys) -> str:
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    return lines[0]


@pytest.mark.parametrize("tool", ["simulate", "run", "campaign", "blf-companion", "sim-plant"])
def test_every_tool_exits_2_with_one_line_for_an_output_path_that_is_a_file(tmp_path, capsys, tool):
    taken = tmp_path / "taken"
    taken.write_text("x")
    calls = {
        "simulate": lambda: fleet(["simulate", str(PAPER), "--out", str(taken), "--quiet"]),
        "run": lambda: fleet(["run", str(PAPER), "--out", str(taken), "--quiet"]),
        "campaign": lambda: fleet(["campaign", str(PAPER), "--out", str(taken), "--runs", "1", "--quiet"]),
        "blf-companion": lambda: companion_cli.main(["--config", str(PAPER), "--vehicle", "1", "--log-dir", str(taken)]),
        "sim-plant": lambda: plant_cli.main(["--config", str(PAPER), "--log-dir", str(taken)]),
    }
    assert calls[tool]() == 2
    line = one_error_line(capsys)
    assert str(taken) in line and "exists and is not a folder" in line
    assert taken.read_text() == "x"                  # untouched


def test_a_folder_without_room_is_refused_before_anything_flies(tmp_path, capsys):
    with tmpfs(tmp_path / "tiny", "256k") as tiny:
        assert fleet(["simulate", str(PAPER), "--out", str(tiny / "run"), "--quiet"]) == 2
        assert "MB free, the run needs about" in one_error_line(capsys)
        assert not (tiny / "run" / RUN_INFO_FILE).exists()


# ---- a disk that fills mid-flight ---------------------------------------------------------------

@needs_dev_full
def test_writers_on_a_full_disk_count_what_they_lose_and_never_raise(tmp_path):
    log = CsvLog(DEV_FULL, CONTROLLER_COLUMNS)        # the header's flush already fails
    for _ in range(5):
        log.write([0.0] * len(CONTROLLER_COLUMNS))
    log.close()
    assert log.error == os.strerror(28) and log.rows_lost == 5
    tlog = Tlog(DEV_FULL, flush_interval_s=0.0)
    for _ in range(3):
        tlog.write(b"\xfd" + bytes(20), 1.0)
    tlog.close()
    assert tlog.error == os.strerror(28) and tlog.frames_lost == 3
    good = CsvLog(tmp_path / "ok.csv", ("t_s",))
    good.write([1.0])
    good.close()
    assert good.error is None and good.rows_lost == 0 and len(load_log(tmp_path / "ok.csv")) == 1


@needs_dev_full
def test_a_vehicle_whose_log_cannot_be_written_refuses_to_fly_and_the_fleet_stays_down(tmp_path):
    mission = load_mission(PAPER)
    controller_log_path(tmp_path, 2).symlink_to(DEV_FULL)      # vehicle 2's disk is full
    result = simulate(mission, tmp_path, duration_s=3.0)
    assert result.status is FlightStatus.ABORTED and result.end_time_s == 0.0       # nobody was released
    summaries = {v: json.loads((tmp_path / f"companion_{v}.json").read_text()) for v in (1, 2, 3)}
    assert [summaries[v]["status"] for v in (1, 2, 3)] == ["stopped", "refused", "stopped"]
    assert summaries[2]["exit_code"] == 3                                       # never commanded: safe to retry
    kinds = {(e["kind"], e["vehicle"]) for e in result.events}
    assert ("aborted", None) in kinds and not {k for k, _ in kinds} & {"start", "fleet_ready", "failsafe"}
    m = report.write_report(tmp_path)
    assert m["log_lost"]["seconds"] == 0.0 and m["log_lost"]["controller_rows"] == 0


@needs_dev_full
def test_a_sitl_companion_that_cannot_log_refuses_and_the_launcher_stops_the_fleet(tmp_path):
    # Real processes: companion 2 exits 3 (never commanded), the launcher stops the other two at
    # once instead of letting them wait out fleet_timeout_s; none of them was commanded either.
    mission = shortened(tmp_path, 5.0)
    out = tmp_path / "run"
    out.mkdir()
    controller_log_path(out, 2).symlink_to(DEV_FULL)
    done = subprocess.run([sys.executable, "-m", "blf_companion.tools.cli", "run", str(mission), "--out", str(out),
                           "--quiet", "--no-compare", "--port-base", "25740"], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 1, done.stderr
    info = json.loads((out / RUN_INFO_FILE).read_text())
    assert [e["vehicle"] for e in info["events"] if e["kind"] == "aborted"] == [None]
    summaries = {v: json.loads((out / f"companion_{v}.json").read_text()) for v in (1, 2, 3)}
    assert summaries[2]["status"] == "refused" and summaries[2]["exit_code"] == 3
    assert {summaries[v]["status"] for v in (1, 3)} == {"stopped"}
    assert not [e for e in info["events"] if e["kind"] in ("fleet_ready", "start")]   # nobody engaged
    assert "Traceback" not in done.stdout + done.stderr


@needs_dev_full
def test_with_require_log_false_a_vehicle_flies_without_its_log_and_counts_the_loss(tmp_path):
    loaded = load_mission(PAPER)
    mission = dataclasses.replace(loaded, companion=dataclasses.replace(loaded.companion, require_log=False))
    controller_log_path(tmp_path, 2).symlink_to(DEV_FULL)
    result = simulate(mission, tmp_path, duration_s=3.0)
    assert result.status is FlightStatus.COMPLETED
    summary = json.loads((tmp_path / "companion_2.json").read_text())
    assert summary["status"] == "completed" and summary["log_lost"]["errors"] == [os.strerror(28)]
    rows_flown = len(load_log(controller_log_path(tmp_path, 1)))   # vehicle 1 logged the same steps
    assert abs(summary["log_lost"]["controller_rows"] - rows_flown) <= 1
    m = report.write_report(tmp_path)
    assert m["log_lost"]["seconds"] == pytest.approx(3.0, abs=0.05)
    assert "controller_2.csv: absent" in m["missing"]
    assert "Not logged (the disk refused them)" in (tmp_path / "report.md").read_text()


def test_a_disk_that_fills_mid_flight_leaves_a_folder_the_report_reads(tmp_path):
    mission = load_mission(PAPER)
    with tmpfs(tmp_path / "small", "320k") as small:
        result = simulate(mission, small / "run", duration_s=4.0)       # ~2 MB of logs: it fills
        assert result.status is FlightStatus.COMPLETED                 # every vehicle flew it out
        assert sorted(result.controller_rows_lost) == [1, 2, 3]        # counted where the disk cannot say it
        assert all(0 < rows <= 401 for rows in result.controller_rows_lost.values())
        m = report.write_report(small / "run")
        assert m["unwritten"]                                          # said, not raised
        assert m["status_detail"]


def fill(folder: Path) -> int:
    """Another writer takes every free byte of ``folder``'s file system; returns how many."""
    written, chunk = 0, b"\0" * (1 << 16)
    with open(folder / "filler", "wb", buffering=0) as filler:
        for _ in range(1 << 16):                 # bounded: 4 GB at most
            try:
                written += filler.write(chunk)
            except OSError as error:
                assert error.errno == 28
                break
    return written


@pytest.fixture
def no_reserve_left():
    yield
    drop_ballast()


def test_a_disk_filled_by_another_writer_costs_a_log_at_most_one_flush_interval(tmp_path, no_reserve_left):
    now = [0.0]                                   # the writer's clock [s]: 100 rows a second
    with tmpfs(tmp_path / "small", "4m") as small:
        assert reserve_ballast(small, 1_000_000, "test")
        columns = ("t_s", *(f"c{i}" for i in range(12)))          # about 180 B a row
        log = CsvLog(small / "controller_1.csv", columns, clock=lambda: now[0])
        for k in range(800):
            if k == 150:
                assert fill(small) > 0            # the disk is full now, and the log runs into it
            now[0] = k / 100
            log.write([now[0], *[123456.789012] * 12])
        log.close()
        assert log.error is None                  # it went on
        assert 0 < log.rows_lost <= 100 * runlog.FLUSH_INTERVAL_S + 1   # one flush interval of rows (100 a second), at most
        rows = load_log(small / "controller_1.csv")
        assert rows["t_s"][-1] == pytest.approx(7.99)            # to the end
        assert 800 - len(rows) <= log.rows_lost                  # the count bounds what is missing
        assert not list(small.glob(runlog.BALLAST_PREFIX + "*"))   # released


@needs_dev_full
def test_with_a_reserve_a_log_on_dev_full_is_still_refused_and_counted(tmp_path, no_reserve_left):
    assert reserve_ballast(tmp_path, 10_000, "test")
    log = CsvLog(DEV_FULL, CONTROLLER_COLUMNS)     # releasing the reserve cannot help /dev/full
    for _ in range(5):
        log.write([0.0] * len(CONTROLLER_COLUMNS))
    log.close()
    assert log.error == os.strerror(28) and log.rows_lost == 5
    assert not (tmp_path / f"{runlog.BALLAST_PREFIX}test").exists()


def test_a_reserve_the_disk_cannot_take_is_skipped(tmp_path, no_reserve_left):
    with tmpfs(tmp_path / "tiny", "64k") as tiny:
        assert not reserve_ballast(tiny, 10_000_000, "test")
        assert not list(tiny.iterdir())
        assert not runlog.release_ballast()


# ---- partial folders ----------------------------------------------------------------------------

def test_report_renders_a_folder_with_no_run_json_and_a_cut_log(tmp_path, capsys):
    run = tmp_path / "run"
    simulate(load_mission(PAPER), run, duration_s=1.0)
    (run / RUN_INFO_FILE).unlink()                                 # a launcher killed before its first write
    text = plant_log_path(run, 3).read_text()
    plant_log_path(run, 3).write_text(text[: len(text) // 2])      # cut mid-row
    controller_log_path(run, 2).write_text("")                     # created, never written
    (run / "companion_1.json").write_text('{"vehicle": 1, "sta')   # cut mid-write
    assert fleet(["report", str(run)]) == 0
    err = capsys.readouterr().err
    assert f"{RUN_INFO_FILE}: absent (rebuilt from config.yaml)" in err
    assert "controller_2.csv: unreadable" in err
    m = json.loads((run / "metrics.json").read_text())
    assert m["status"] == "unknown" and m["rmse_m"] is not None
    assert "## Missing from this run folder" in (run / "report.md").read_text()


def test_report_of_a_running_folder_says_it_is_unfinished(tmp_path):
    run = tmp_path / "run"
    simulate(load_mission(PAPER), run, duration_s=1.0)
    info = json.loads((run / RUN_INFO_FILE).read_text())
    (run / RUN_INFO_FILE).write_text(json.dumps({**info, "status": "running", "events": []}))
    (run / "companion_3.json").unlink()                  # its companion died with the launcher
    m = report.write_report(run)
    assert m["status_detail"].startswith("unfinished: run.json still says running")
    events = json.loads((run / RUN_INFO_FILE).read_text())      # the file itself is left as it was
    assert events["events"] == []
    text = (run / "report.md").read_text()                # the vehicles' own events, from their summaries
    assert "start (vehicle 1)" in text and "aborted (vehicle 3): exited None without a summary" in text


def test_report_refuses_a_folder_that_is_no_run(tmp_path, capsys):
    assert fleet(["report", str(tmp_path)]) == 2
    assert "not a run folder" in one_error_line(capsys)
