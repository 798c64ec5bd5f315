"""Run-folder layout and the per-vehicle CSV log format.

Every run (offline simulator now, SITL fleet later) leaves one folder::

    RUN/
      config.yaml            resolved mission (written by the caller)
      run.json               run description, see RUN_INFO_KEYS below
      controller_<id>.csv    one row per control step (companion side), CONTROLLER_COLUMNS
      plant_<id>.csv         one row per telemetry sample (autopilot/plant side), PLANT_COLUMNS
      variants/<name>/       optional: the same mission flown with another controller variant
      metrics.json, report.md, plots/   written by blf_companion.tools.report.write_report

The CSV files are plain comma-separated text with one header line, loadable with
``numpy.genfromtxt(path, delimiter=",", names=True)``, ``pandas.read_csv(path)`` or
:func:`load_log`. Floats are written with ``%.17g`` (17 significant digits, trailing zeros
dropped: every double reads back exactly, so 1e-4 m tracking errors lose nothing; a third
cheaper than the shortest ``repr``, which mattered at 100 rows a second per vehicle). Flags
are 0/1. NaN means "not available for this row".

Frames: ENU world (x east, y north, z up), FLU body (x forward, y left, z up), ZYX Euler
angles (roll about x, pitch about y, yaw about z), as in the paper and all control code.
"""

from __future__ import annotations

import enum
import errno
import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------------------
# Column lists. The single place where the log columns are defined.
# ----------------------------------------------------------------------------------------

CONTROLLER_COLUMNS: tuple[str, ...] = (
    "t_s",                                   # mission time [s] (autopilot clock)
    "x_m", "y_m", "z_m",                     # position p [m; ENU world]
    "vx_mps", "vy_mps", "vz_mps",            # velocity v [m/s; ENU world]
    "roll_rad", "pitch_rad", "yaw_rad",      # attitude [rad; ZYX Euler, ENU/FLU]
    "xd_m", "yd_m", "zd_m",                  # reference position p_d [m; ENU world]
    "vxd_mps", "vyd_mps", "vzd_mps",         # reference velocity v_d [m/s; ENU world]
    "ex_m", "ey_m", "ez_m",                  # tracking error e = p - p_d [m; ENU world]
    "evx_mps", "evy_mps", "evz_mps",         # velocity error v - v_d [m/s; ENU world]
    "Bx", "By", "Bz",                        # tracking barrier weight B_i per axis [-]
    "Ax", "Ay", "Az",                        # A_i = B_i e_i + 2 sum_j B_ij (e_i - e_j) per axis [m]
    "alphax", "alphay", "alphaz",            # virtual velocity alpha_i per axis [m/s; ENU world]
    "margin_min",                            # min over tracking and pair barriers (position axes)
                                             #   of (Omega - d) / Omega [-]; <= 0 means breached
    "u1_n",                                  # collective thrust u1 [N; along body +z]
    "thrust_norm",                           # normalised thrust sent to the autopilot [0..1]
    "roll_d_rad", "pitch_d_rad", "yaw_d_rad",  # attitude target (Eq. 29) [rad; ZYX Euler]
    "rate_ff_p", "rate_ff_q", "rate_ff_r",   # body-rate feed-forward [rad/s; FLU body]
    "sat_tilt",                              # 1 if the tilt target was clipped this step
    "sat_thrust",                            # 1 if the thrust was clipped this step
    "breach",                                # 1 if any barrier was at/over its limit this step
    "compute_us",                            # controller step wall time [us]
    "sample_age_ms",                         # telemetry sample age when the setpoint left [ms]
    "neighbour_age_max_ms",                  # oldest neighbour sample used this step [ms]
)

PLANT_COLUMNS: tuple[str, ...] = (
    "t_s",                                   # mission time [s] (autopilot clock)
    "x_m", "y_m", "z_m",                     # position [m; ENU world]
    "vx_mps", "vy_mps", "vz_mps",            # velocity [m/s; ENU world]
    "roll_rad", "pitch_rad", "yaw_rad",      # attitude [rad; ZYX Euler, ENU/FLU]
    "roll_sp_rad", "pitch_sp_rad", "yaw_sp_rad",  # attitude setpoint tracked by the inner loop
                                             #   after its command filter [rad; ZYX Euler]
    "thrust_n",                              # applied collective thrust [N; body +z]
    "tau_x_nm", "tau_y_nm", "tau_z_nm",      # inner-loop torques u2, u3, u4 [N m; FLU body]
    "att_margin",                            # attitude barrier margin (Omega7 - |e7|) / Omega7 [-]
    "sat_torque",                            # 1 if a torque was clipped this sample
)

def controller_row(t_s: float, position_m, velocity_mps, euler_rad, ref_position_m, ref_velocity_mps,
                   out, body_rate_ff_flu, compute_us: float, sample_age_ms: float,
                   neighbour_age_max_ms: float) -> tuple:
    """One CONTROLLER_COLUMNS row from a control step's inputs and its ``ControlOutput`` ``out``.

    Shared by the offline simulator and the companion so both logs mean the same thing.
    ``body_rate_ff_flu``: the feed-forward actually sent, as body rates [rad/s; FLU body].
    """
    return (t_s, *position_m, *velocity_mps, *euler_rad, *ref_position_m, *ref_velocity_mps,
            *out.error, *out.error_rate, *out.B, *out.A, *out.alpha, out.margin_min, out.thrust_n,
            out.thrust_norm, *out.euler_d, *body_rate_ff_flu, out.sat_tilt, out.sat_thrust,
            out.breach is not None, compute_us, sample_age_ms, neighbour_age_max_ms)


SETPOINT_COLUMNS: tuple[str, ...] = (
    "t_s",                                   # mission time of the telemetry sample answered [s]
    "latency_ms",                            # wall time, plant sent that sample -> plant received
                                             #   the setpoint computed from it [ms]
    "late",                                  # 1 if a newer sample had been sent before it arrived
)


# ----------------------------------------------------------------------------------------
# Folder layout
# ----------------------------------------------------------------------------------------

CONFIG_FILE = "config.yaml"
RUN_INFO_FILE = "run.json"
VARIANTS_DIR = "variants"

# Keys of run.json (all required):
#   mode "simulate"|"sitl"; variant (controller variant name); fleet (fleet name);
#   duration_s (planned mission length [s]); gravity_mps2 [m/s^2];
#   vehicles [{"id": int, "mass_kg": float}, ...] (this order is the report's vehicle order);
#   edges [[id_i, id_j], ...] (communication graph); omega {"z"|"x"|"y": {"track_m", "pair_m"},
#   "attitude_rad": float} (barrier limits); paper_reference (compare with the paper's Table 1);
#   status "completed"|"breach"|"aborted"; events [see make_event]. Optional: join_s (the
#   companions' join [s] after mission time zero; 0 or absent without one); SITL runs, while the
#   launcher runs (refreshed every second, status "running"): progress {"mission_time_s",
#   "vehicles": {id: phase}, "updated_unix_s"} and processes {child name: pid}; rebuilt (True:
#   the report rebuilt this description from config.yaml, the folder had no run.json).
RUN_INFO_KEYS: tuple[str, ...] = (
    "mode", "variant", "fleet", "duration_s", "gravity_mps2", "vehicles", "edges",
    "omega", "paper_reference", "status", "events",
)


def figure(value, digits: int = 4) -> str:
    """A measured figure for a printed line: ``digits`` significant digits; n/a for None or NaN."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:.{digits}g}" if isinstance(value, float) else str(value)


def markdown_table(header, rows) -> str:
    """A Markdown table (the benches' printed results): ``header`` cells, then each row's cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(cells) + " |" for cells in rows])


def controller_log_path(run_dir: str | os.PathLike, vehicle_id: int) -> Path:
    """Path of vehicle ``vehicle_id``'s controller log inside ``run_dir``."""
    return Path(run_dir) / f"controller_{vehicle_id}.csv"


def plant_log_path(run_dir: str | os.PathLike, vehicle_id: int) -> Path:
    """Path of vehicle ``vehicle_id``'s plant (autopilot side) log inside ``run_dir``."""
    return Path(run_dir) / f"plant_{vehicle_id}.csv"


def events_log_path(run_dir: str | os.PathLike, vehicle_id: int) -> Path:
    """Path of vehicle ``vehicle_id``'s events as they happened, one JSON object a line (its
    companion writes and flushes each at once: what a killed companion leaves)."""
    return Path(run_dir) / f"events_{vehicle_id}.jsonl"


def read_events(path: str | os.PathLike) -> list[dict]:
    """The events of an events_<id>.jsonl ([] if it is absent); a line cut short (the writer
    killed mid-line, a full disk) and anything after it are left out."""
    try:
        lines = Path(path).read_text().split("\n")
    except OSError:
        return []
    events = []
    for line in lines[:-1]:                 # the last is "" after a complete line, else cut short
        try:
            events.append(json.loads(line))
        except ValueError:
            break
    return events


def live_events(run_dir: str | os.PathLike, vehicle_ids: Iterable[int]) -> dict[int, list[dict]]:
    """Per vehicle, the events its events_<id>.jsonl holds (for fleet_outcome's ``live_events``)."""
    return {vid: read_events(events_log_path(run_dir, vid)) for vid in vehicle_ids}


def setpoint_log_path(run_dir: str | os.PathLike, vehicle_id: int) -> Path:
    """Path of the plant's per-setpoint loop-latency log of ``vehicle_id`` (SITL runs only)."""
    return Path(run_dir) / f"setpoints_{vehicle_id}.csv"


class FlightStatus(enum.StrEnum):
    """How a vehicle's flight (companion_<id>.json ``status``) or a whole run (run.json
    ``status``) stands or ended. A StrEnum: it is written to JSON as its value."""

    RUNNING = "running"        # still flying (a vehicle only)
    COMPLETED = "completed"    # the mission ran to its end and the end action was confirmed
    FAILSAFE = "failsafe"      # a fail-safe took the vehicle (Hold/Land, or the autopilot's own)
    ABORTED = "aborted"        # it could not go on (no autopilot, no fleet, a crash, a kill)
    REFUSED = "refused"        # a precondition failed: it never flew
    STOPPED = "stopped"        # ended early on request (a signal), the vehicle handed back
    BREACH = "breach"          # a run whose barrier was breached (offline: where it stopped)


class EventKind(enum.StrEnum):
    """``kind`` of a run.json / companion_<id>.json event (see make_event)."""

    FLEET_READY = "fleet_ready"        # every neighbour alive and heard: engaging
    START = "start"                    # mission time zero
    END = "end"                        # duration reached: the end action commanded
    FINISH = "finish"                  # the vehicle's flight ended (detail: its status)
    FAILSAFE = "failsafe"              # a fault handed the vehicle to Hold/Land
    FAILSAFE_ACK = "failsafe_ack"      # the autopilot's answer to that command
    NEIGHBOUR_LOST = "neighbour_lost"
    POLICY = "policy"                  # the neighbour-loss policy 'continue' dropped barrier terms
    LINK_LOST = "link_lost"            # the autopilot fell silent
    LINK_RESTORED = "link_restored"
    MARGIN_WARNING = "margin_warning"  # a barrier margin fell below companion.margin_warning
    STOP = "stop"                      # a signal (or a stop request) in flight
    STOP_ACK = "stop_ack"              # that stop's Hold/Land confirmed (or not) by a HEARTBEAT
    BREACH = "breach"                  # a barrier breach seen by the offline run
    ABORTED = "aborted"                # the run (not one vehicle) could not go on
    FAULT = "fault"                    # a fault injected into an offline run


NOTICED_WITHIN_S = 2.0
"""a vehicle that left no summary is dated by the first loss the fleet reports (a fault injected
into it, a neighbour or link lost by the others) within this much mission time after its log's last row (the rows it buffered died with it: up to one flush
interval), else by that row [s]"""


def fleet_outcome(vehicles: Mapping[int, tuple[int | None, Mapping[str, Any]]], run_events: Sequence[dict] = (),
                  log_name: str = "companion_{vehicle}.log",
                  last_t_s: Mapping[int, float | None] | None = None,
                  live_events: Mapping[int, Sequence[dict]] | None = None) -> tuple[FlightStatus, list[dict]]:
    """The run's status and events from its vehicles' flights (SITL and offline alike).

    ``vehicles``: id -> (exit status of its flight or process, None if unknown; its
    companion_<id>.json summary, {} if none); ``run_events``: the run's own (the launcher's, the
    simulator's), which come first; then the vehicles', vehicle by vehicle, each in its own order
    (a vehicle without a summary: those it logged as they happened, ``live_events``, see
    :func:`live_events`); last, an ``aborted`` event per vehicle that left no summary, dated as
    NOTICED_WITHIN_S says from ``last_t_s`` (per vehicle, the mission time of its log's last row
    [s], see last_logged_time; 0 if unknown).
    The run completed only if every vehicle exited 0 with a completed flight; a breach event
    anywhere makes it a breach. ``log_name``: where a vehicle without a summary left its story
    ({vehicle}: its id).
    """
    status, events = FlightStatus.COMPLETED, list(run_events)
    silent = []
    for vehicle_id, (exit_code, summary) in vehicles.items():
        for event in summary.get("events", []) if summary else (live_events or {}).get(vehicle_id, []):
            events.append(make_event(event.get("t_s") or 0.0, event.get("kind", "event"), vehicle_id,
                                     event.get("detail", "")))
        if exit_code != 0 or summary.get("status") != FlightStatus.COMPLETED:
            status = FlightStatus.ABORTED
            if not summary:
                silent.append((vehicle_id, exit_code))
    for vehicle_id, exit_code in silent:
        last = (last_t_s or {}).get(vehicle_id)
        noticed = None if last is None else min(
            (e["t_s"] for e in events if e["kind"] in _LOSS_KINDS and (e["vehicle"] != vehicle_id or e["kind"] == EventKind.FAULT)
             and last <= e["t_s"] <= last + NOTICED_WITHIN_S), default=None)
        ends = "" if last is None else f"; its log ends at t={last:.3f} s"
        events.append(make_event(noticed if noticed is not None else last or 0.0, EventKind.ABORTED, vehicle_id,
                                 f"exited {exit_code} without a summary{ends} (see {log_name.format(vehicle=vehicle_id)})"))
    if any(e["kind"] == EventKind.BREACH for e in events):
        status = FlightStatus.BREACH
    return status, events


_LOSS_KINDS = (EventKind.NEIGHBOUR_LOST, EventKind.FAULT, EventKind.LINK_LOST)


PLANT_SUMMARY_FILE = "plant_summary.json"
"""Written by sim_plant on shutdown: per-vehicle link counters and setpoint counts."""


def make_event(t_s: float, kind: str, vehicle: int | None = None, detail: str = "") -> dict:
    """One entry of run.json ``events``.

    ``t_s`` mission time [s]; ``kind`` e.g. "breach", "abort", "saturation", "failsafe";
    ``vehicle`` the vehicle id it concerns (None: whole fleet); ``detail`` free text.
    The report describes a non-completed run by its first event whose kind equals the status.
    """
    return {"t_s": float(t_s), "kind": str(kind), "vehicle": vehicle, "detail": detail}


def write_run_info(run_dir: str | os.PathLike, info: Mapping[str, Any], *, fail_soft: bool = False) -> Path | None:
    """Write run.json atomically (temp file + rename); refuses a dict missing RUN_INFO_KEYS.

    With ``fail_soft``, an OSError (a full disk) is logged and None returned: the previous
    run.json, if any, stays whole."""
    missing = [key for key in RUN_INFO_KEYS if key not in info]
    if missing:
        raise ValueError(f"run.json is missing keys: {', '.join(missing)}")
    path = Path(run_dir) / RUN_INFO_FILE
    tmp = path.with_suffix(".json.tmp")
    try:
        tmp.write_text(json.dumps(dict(info), indent=2) + "\n")
        os.replace(tmp, path)
    except OSError as error:
        if not fail_soft:
            raise
        log.error("cannot write %s (%s): it stays as last written", path, error.strerror or error)
        return None
    return path


def read_json_or_none(path: str | os.PathLike) -> Any:
    """The JSON document at ``path``; None if it is absent, unreadable or cut short (a process
    killed, or a disk that filled, while writing it)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def read_run_info(run_dir: str | os.PathLike) -> dict:
    """Read run.json of ``run_dir``."""
    return json.loads((Path(run_dir) / RUN_INFO_FILE).read_text())


def variant_dirs(run_dir: str | os.PathLike) -> list[Path]:
    """Sub-run folders under ``run_dir/variants/`` that hold a run.json, sorted by name."""
    root = Path(run_dir) / VARIANTS_DIR
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if (p / RUN_INFO_FILE).is_file())


# ----------------------------------------------------------------------------------------
# Writer
# ----------------------------------------------------------------------------------------

BALLAST_PREFIX = ".ballast-"
"""a process's reserve file in its output folder: ``.ballast-<name>`` (the report ignores it)"""
_ballast: Path | None = None       # this process's reserve file, until released


def reserve_ballast(folder: Path, size_bytes: int, name: str) -> bool:
    """Reserve ``size_bytes`` [B] of ``folder``'s file system for this process's logs: a file
    ``.ballast-<name>`` allocated now and unlinked at the first ENOSPC a FailSoftFile meets
    (:func:`release_ballast`), so the logs go on where the disk filled under them; removed at a
    clean exit (:func:`drop_ballast`). Size it from the mission (outdir.estimated_bytes: the rest of
    the flight must fit in it). Best effort: returns False (and reserves nothing) if the disk
    cannot take it."""
    global _ballast
    path = Path(folder) / f"{BALLAST_PREFIX}{name}"
    try:
        with open(path, "wb") as reserve:
            os.posix_fallocate(reserve.fileno(), 0, max(int(size_bytes), 1))
    except OSError as error:
        log.warning("%s: no room for a %.1f MB log reserve (%s): a disk that fills loses the logs from there on",
                    path, size_bytes / 1e6, error.strerror or error)
        path.unlink(missing_ok=True)
        return False
    _ballast = path
    return True


def release_ballast() -> bool:
    """Unlink this process's reserve (the disk is full); True if there was one to release."""
    global _ballast
    if _ballast is None:
        return False
    path, _ballast = _ballast, None
    try:
        size = path.stat().st_size
        path.unlink()
    except OSError:
        return False
    log.error("the disk is full: released the log reserve %s (%.1f MB); the logs go on", path, size / 1e6)
    return True


def drop_ballast() -> None:
    """Remove the reserve at a clean exit (quietly)."""
    global _ballast
    if _ballast is not None:
        _ballast.unlink(missing_ok=True)
        _ballast = None


FLUSH_INTERVAL_S = 0.5
"""logs are handed to the OS at least this often [s; wall]: what a crash or a full disk can cost
(the fault matrix's bound is 1 s of log, and a full disk's count adds the row that met it)"""


class FailSoftFile:
    """A buffered output file that never raises once open is attempted: a full disk, an I/O
    error or a vanished mount must not stop a flight or a plant.

    The first ENOSPC while this process holds a log reserve (:func:`reserve_ballast`) releases it
    and retries the flush: the file goes on, and what was written since the last successful
    flush counts as lost (an upper bound: the text layer may have dropped one chunk of it), so at
    most ``flush_interval_s`` of rows. Otherwise the first OSError (on open, write, flush or
    close) stops the writing for good: it is logged once, kept in ``error``, and from then on
    ``lost`` counts every item (row, frame) given to :meth:`write`, plus those written since the
    last successful flush (they may not have reached the disk: an upper bound). Flushed to the OS
    when a write finds the last flush at least ``flush_interval_s`` of wall time old (``clock``:
    monotonic [s]), and on :meth:`close`.
    """

    def __init__(self, path: str | os.PathLike, binary: bool, flush_interval_s: float = FLUSH_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path)
        self.error: str | None = None
        self.lost = 0
        self._pending = 0
        self._flush_interval_s = flush_interval_s
        self._clock = clock
        self._last_flush = clock()
        self._file = None
        try:
            self._file = (open(self.path, "wb", buffering=1 << 16) if binary
                          else open(self.path, "w", newline="", buffering=1 << 16))
        except OSError as exc:
            self._fail(exc)

    def write(self, data: str | bytes, items: int = 1) -> None:
        """Append ``data`` (``items`` rows or frames of it, for the count of what was lost);
        after :meth:`close`, a ValueError as for any closed file."""
        if self.error is not None:
            self.lost += items
            return
        try:
            self._file.write(data)
        except OSError as exc:
            if not self._resumed(exc, items):
                self._fail(exc, items)
            return
        self._pending += items
        if self._clock() - self._last_flush >= self._flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Hand buffered data to the OS now."""
        if self.error is not None or self._file.closed:
            return
        try:
            self._file.flush()
        except OSError as exc:
            if not self._resumed(exc):
                self._fail(exc)
            return
        self._pending = 0
        self._last_flush = self._clock()

    def _resumed(self, exc: OSError, items: int = 0) -> bool:
        """A full disk and a reserve to release: release it, flush again; True if that worked
        (the items since the last good flush, ``items`` included, are counted as lost)."""
        if exc.errno != errno.ENOSPC or not release_ballast():
            return False
        try:
            self._file.flush()
        except OSError:
            return False
        self.lost += self._pending + items
        log.error("%s: the disk was full; up to %d item(s) since the last flush lost, the log goes on",
                  self.path, self._pending + items)
        self._pending = 0
        self._last_flush = self._clock()
        return True

    def close(self) -> None:
        """Flush and close (idempotent)."""
        self.flush()
        if self._file is not None and not self._file.closed:
            try:
                self._file.close()
            except OSError as exc:
                self._fail(exc)

    def _fail(self, exc: OSError, items: int = 0) -> None:
        self.error = exc.strerror or str(exc)
        self.lost += self._pending + items
        self._pending = 0
        log.error("%s: cannot write (%s): this log stops here; what follows is counted as lost", self.path, self.error)
        if self._file is not None and not self._file.closed:
            try:
                self._file.close()                   # drops the buffer it could not write
            except OSError:
                pass


class CsvLog:
    """Append-only CSV writer: header on open, one row per :meth:`write`.

    Rows are buffered and flushed to the OS when a write finds the last flush at least
    ``flush_interval_s`` of wall time old, and on :meth:`close`. So the rows a crash can
    lose were all written within one ``flush_interval_s`` window. ``clock`` returns wall
    time [s] (monotonic); tests inject a fake one. A full disk never raises (FailSoftFile):
    ``rows_lost`` counts the rows that may not be on disk, ``error`` says why (None: none).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        columns: Sequence[str],
        flush_interval_s: float = FLUSH_INTERVAL_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if len(set(columns)) != len(columns):
            raise ValueError("duplicate column names")
        self.path = Path(path)
        self.columns = tuple(columns)
        self._index = {name: i for i, name in enumerate(self.columns)}
        self._format = ",".join(["%.17g"] * len(self.columns)) + "\n"   # see the module doc
        self._file = FailSoftFile(self.path, binary=False, flush_interval_s=flush_interval_s, clock=clock)
        self._file.write(",".join(self.columns) + "\n", items=0)
        self.flush()

    @property
    def rows_lost(self) -> int:
        """Rows given to :meth:`write` that may not be on disk (the disk filled, say)."""
        return self._file.lost

    @property
    def error(self) -> str | None:
        """Why the log stopped writing (an OSError's text); None while it writes."""
        return self._file.error

    def write(self, row: Sequence[float] | Mapping[str, float]) -> None:
        """Append one row: a sequence in column order, or a dict with exactly the columns."""
        if type(row) is tuple and len(row) == len(self.columns):    # the companion's rows (controller_row)
            self._file.write(self._format % row)
            return
        if isinstance(row, Mapping):
            if row.keys() != self._index.keys():
                missing = sorted(self._index.keys() - row.keys())
                unknown = sorted(row.keys() - self._index.keys())
                raise ValueError(f"row keys differ from columns: missing {missing}, unknown {unknown}")
            values = tuple([row[name] for name in self.columns])
        else:
            values = tuple(row)
            if len(values) != len(self.columns):
                raise ValueError(f"row has {len(values)} values, log has {len(self.columns)} columns")
        self._file.write(self._format % values)

    def flush(self) -> None:
        """Hand buffered rows to the OS now."""
        self._file.flush()

    def close(self) -> None:
        """Flush and close (idempotent)."""
        self._file.close()

    def __enter__(self) -> CsvLog:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


# ----------------------------------------------------------------------------------------
# Readers
# ----------------------------------------------------------------------------------------

def load_log(path: str | os.PathLike) -> np.ndarray:
    """Load a CSV log as a 1-D numpy structured array of float64 fields named by the header.

    ``log["t_s"]`` is the time column, ``len(log)`` the row count, ``log.dtype.names`` the
    columns. A final line without a newline (the writer was killed mid-row) is dropped.
    A header-only file gives an empty array that still has the named fields.
    """
    text = Path(path).read_text()
    lines = text.split("\n")
    # After split, the last element is "" when the file ends in a newline; otherwise it is
    # a partial row (or a partial header) and is discarded.
    complete = lines[:-1]
    if not complete:
        raise ValueError(f"{path}: no header line")
    names = complete[0].split(",")
    dtype = np.dtype([(name, np.float64) for name in names])
    rows = [line for line in complete[1:] if line]
    if not rows:
        return np.empty(0, dtype=dtype)
    values = np.loadtxt(rows, delimiter=",", dtype=np.float64, ndmin=2)
    out = np.empty(values.shape[0], dtype=dtype)
    for i, name in enumerate(names):
        out[name] = values[:, i]
    return out


def last_logged_time(path: str | os.PathLike, tail_bytes: int = 4096) -> float | None:
    """``t_s`` [s] of the last complete row of the CSV log at ``path`` (reads only its tail);
    None if it is not a regular file (missing; a device) or has no complete row."""
    if not Path(path).is_file():
        return None
    try:
        with open(path, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - tail_bytes))
            lines = f.read(tail_bytes).split(b"\n")[:-1]      # the last element: "" or a partial row
    except OSError:
        return None
    for line in reversed(lines):
        try:
            return float(line.split(b",", 1)[0])
        except ValueError:                          # the header (or a cut first line of the tail)
            continue
    return None


def empty_log(columns: Sequence[str]) -> np.ndarray:
    """A zero-row structured array with ``columns`` (stands in for a log never written)."""
    return np.empty(0, dtype=[(name, np.float64) for name in columns])


@dataclass
class RunLogs:
    """Everything in one run folder, loaded.

    ``info`` is run.json; ``vehicle_ids`` the vehicles in run.json order; ``controller`` and
    ``plant`` map vehicle id to its log (a zero-row array when the file does not exist,
    e.g. a process that died before its first step, or cannot be read); ``missing`` names the
    logs that were absent or unreadable, with why.
    """

    run_dir: Path
    info: dict
    vehicle_ids: list[int]
    controller: dict[int, np.ndarray] = field(default_factory=dict)
    plant: dict[int, np.ndarray] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)


def load_run(run_dir: str | os.PathLike, info: dict | None = None) -> RunLogs:
    """Load run.json (or take ``info``) and every vehicle's controller and plant log from ``run_dir``."""
    run_dir = Path(run_dir)
    info = read_run_info(run_dir) if info is None else info
    ids = [int(v["id"]) for v in info["vehicles"]]
    missing: list[str] = []

    def load_or_empty(path: Path, columns: Sequence[str]) -> np.ndarray:
        if not path.is_file():
            missing.append(f"{path.name}: absent")
            return empty_log(columns)
        try:
            return load_log(path)
        except (OSError, ValueError) as error:      # cut before its header, or garbled
            missing.append(f"{path.name}: unreadable ({error})")
            return empty_log(columns)

    controller = {i: load_or_empty(controller_log_path(run_dir, i), CONTROLLER_COLUMNS) for i in ids}
    plant = {i: load_or_empty(plant_log_path(run_dir, i), PLANT_COLUMNS) for i in ids}
    return RunLogs(run_dir=run_dir, info=info, vehicle_ids=ids, controller=controller, plant=plant, missing=missing)
