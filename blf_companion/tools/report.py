"""Run report: metrics (metrics.json), plots mirroring the paper's Figures 3-9, report.md.

Entry point: :func:`write_report` (run folder in, files out). The folder layout and log
columns are defined in :mod:`blf_companion.runlog`.

Adding a metric is one function decorated with :func:`metric`; it receives the loaded
run (:class:`~blf_companion.runlog.RunLogs`) and returns a JSON value (None: not
available). It lands in metrics.json, and report.md lists it under "Further metrics"
unless the report formats it explicitly.

Sections: pure math on arrays; the metric registry; plots; report.md; write_report.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from ..runlog import (CONFIG_FILE, PLANT_SUMMARY_FILE, RUN_INFO_FILE, SETPOINT_COLUMNS, EventKind, FlightStatus, RunLogs,
                      controller_log_path, fleet_outcome, last_logged_time, live_events, empty_log, load_log, load_run, read_json_or_none, read_run_info, setpoint_log_path, variant_dirs)

SETTLING_BAND_M = 0.01          # settling band on |p - p_d| [m] (the paper's Fig. 9 / Table 1)
STEADY_STATE_WINDOW_S = 10.0    # steady-state error: max |p - p_d| over the last 10 s [s]
U1_FINAL_WINDOW_S = 5.0         # u1_final_n: mean u1 over the last 5 s [s]
PLOT_MAX_POINTS = 2000          # lines are decimated to at most this many points
FORMATION_SNAPSHOTS = 5         # formation snapshots in fig8
MIN_Y_SPAN = 0.02               # a time plot's y axis spans at least this (in its unit), so an
                                # almost constant signal reads 1.73, not an offset 1e-5+1.732
ACTUAL_STYLE = dict(linewidth=1.8, alpha=0.75, zorder=2)    # measured lines, under ...
DESIRED_STYLE = dict(linestyle="--", linewidth=1.2, zorder=3)  # ... the dashed references

POSITION = ("x_m", "y_m", "z_m")
REFERENCE = ("xd_m", "yd_m", "zd_m")
ERROR = ("ex_m", "ey_m", "ez_m")

# Paper, Table 1, "Proposed method" row (seed/000_7ea46081d61a078c.txt).
PAPER_TABLE1 = {
    "settling_time_s": 50.0,
    "rmse_m": 0.0083,
    "controller_step_us_mean": 53.741,   # printed as 0.000053741 s
    "steady_state_error_m": 0.0083,
}
# Paper, Table 1, "Kuriki and Namerikawa (2015)" row: the DMPC baseline as the paper quotes it
# (settling printed as "Fluctuating behavior"; calculation time 0.005 s).
PAPER_TABLE1_DMPC = {
    "settling_time_s": None,
    "rmse_m": 0.2374,
    "controller_step_us_mean": 5000.0,
    "steady_state_error_m": 0.2288,
}
DMPC_VARIANT = "dmpc"

# ----------------------------------------------------------------------------------------
# Pure math (arrays in, arrays out)
# ----------------------------------------------------------------------------------------


def columns(log: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """Stack structured-array fields ``names`` into an (n, len(names)) float array."""
    return np.column_stack([log[name] for name in names]) if len(log) else np.empty((0, len(names)))


def error_norm(log: np.ndarray) -> np.ndarray:
    """|p - p_d| per controller row [m]."""
    return np.linalg.norm(columns(log, ERROR), axis=1)


def last_window(t: np.ndarray, seconds: float) -> np.ndarray:
    """Boolean mask of the samples within ``seconds`` of the last sample (all of a shorter log)."""
    return t >= t[-1] - seconds if len(t) else np.zeros(0, dtype=bool)


def settling_time(t: np.ndarray, err: np.ndarray, band: float) -> float | None:
    """Time after which ``err`` stays <= ``band`` [s]; None if it ends outside (or no samples).

    The exit from the band is located by linear interpolation between the last sample
    outside and the next one. A signal that is never outside settles at ``t[0]``.
    """
    if len(t) == 0:
        return None
    outside = np.flatnonzero(err > band)
    if len(outside) == 0:
        return float(t[0])
    k = outside[-1]
    if k == len(t) - 1:
        return None
    fraction = (err[k] - band) / (err[k] - err[k + 1])
    return float(t[k] + fraction * (t[k + 1] - t[k]))


def union_grid(times: Sequence[np.ndarray]) -> np.ndarray:
    """Union of the sample times of all series, over every series' whole span [s].

    Logs from the simulator share identical times (the grid is those times); SITL logs do
    not, and every series is interpolated onto the union (:func:`resample`), NaN where a
    series has no samples (before its first row, after its last: a vehicle whose companion
    died stops there, the others go on).
    """
    times = [t for t in times if len(t)]
    return np.unique(np.concatenate(times)) if times else np.empty(0)


def resample(t: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Linear interpolation of (n, k) ``values`` sampled at ``t`` onto ``grid``: (len(grid), k);
    NaN outside [t[0], t[-1]] (no extrapolation)."""
    if len(t) == 0:
        return np.full((len(grid), values.shape[1]), np.nan)
    out = np.column_stack([np.interp(grid, t, values[:, c]) for c in range(values.shape[1])])
    out[(grid < t[0]) | (grid > t[-1])] = np.nan
    return out


def pair_min_distance(t_a: np.ndarray, p_a: np.ndarray, t_b: np.ndarray, p_b: np.ndarray,
                      window: tuple[float, float] = (-math.inf, math.inf)) -> float | None:
    """Smallest |p_a - p_b| [m] of two (n, 3) position series over their overlapping span
    inside ``window`` [s], on the union of their sample times there (interpolated); None if
    they do not overlap."""
    if len(t_a) == 0 or len(t_b) == 0:
        return None
    start, end = max(t_a[0], t_b[0], window[0]), min(t_a[-1], t_b[-1], window[1])
    if start > end:
        return None
    grid = np.unique(np.concatenate([t_a, t_b, [start, end]]))
    grid = grid[(grid >= start) & (grid <= end)]
    return float(np.linalg.norm(resample(t_a, p_a, grid) - resample(t_b, p_b, grid), axis=1).min())


def min_separation(series: Sequence[tuple[np.ndarray, np.ndarray]],
                   window: tuple[float, float] = (-math.inf, math.inf)) -> float | None:
    """Smallest distance [m] between any two vehicles over each pair's overlapping span inside
    ``window`` [s]; ``series``: per vehicle (t [s], (n, 3) positions [m; ENU world]). None
    with fewer than two vehicles or no overlap."""
    values = [d for a in range(len(series)) for b in range(a + 1, len(series))
              if (d := pair_min_distance(*series[a], *series[b], window)) is not None]
    return min(values) if values else None


# ----------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------

MetricFn = Callable[[RunLogs], Any]


@dataclass(frozen=True)
class _Metric:
    name: str
    fn: MetricFn
    modes: tuple[str, ...] | None   # run.json modes it applies to; None: every mode


_METRICS: list[_Metric] = []


def metric(name: str, modes: Sequence[str] | None = None) -> Callable[[MetricFn], MetricFn]:
    """Register ``fn(run) -> JSON value`` as ``metrics[name]`` (for run.json mode in ``modes``)."""
    def register(fn: MetricFn) -> MetricFn:
        _METRICS.append(_Metric(name, fn, tuple(modes) if modes is not None else None))
        return fn
    return register


def aligned(run: RunLogs, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Controller columns ``names`` of every vehicle on the union of their sample times
    (:func:`union_grid`; NaN where a vehicle has no row): (grid, (V, n, k))."""
    logs = [run.controller[v] for v in run.vehicle_ids]
    grid = union_grid([log["t_s"] for log in logs])
    if len(grid) == 0:
        return grid, np.empty((len(logs), 0, len(names)))
    return grid, np.stack([resample(log["t_s"], columns(log, names), grid) for log in logs])


def _finite_or_none(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def _controller_logs(run: RunLogs) -> list[np.ndarray]:
    return [run.controller[v] for v in run.vehicle_ids]


def _plant_logs(run: RunLogs) -> list[np.ndarray]:
    return [run.plant[v] for v in run.vehicle_ids]


def _pooled(logs: list[np.ndarray], name: str) -> np.ndarray:
    values = np.concatenate([log[name] for log in logs]) if logs else np.empty(0)
    return values[np.isfinite(values)]


@metric("mode")
def _mode(run: RunLogs) -> str:
    return run.info["mode"]


@metric("variant")
def _variant(run: RunLogs) -> str:
    return run.info["variant"]


@metric("status")
def _status(run: RunLogs) -> str:
    return run.info["status"]


@metric("duration_s")
def _duration(run: RunLogs) -> float:
    """Planned mission length from run.json [s]."""
    return float(run.info["duration_s"])


@metric("logged_duration_s")
def _logged_duration(run: RunLogs) -> float | None:
    """Span of the controller logs, first to last sample over all vehicles [s]."""
    t = np.concatenate([log["t_s"] for log in _controller_logs(run)])
    return float(t.max() - t.min()) if len(t) else None


@metric("first_breach_t_s")
def _first_breach(run: RunLogs) -> float | None:
    """Mission time of the first controller step flagged ``breach`` [s]."""
    times = [log["t_s"][log["breach"] > 0] for log in _controller_logs(run)]
    t = np.concatenate(times)
    return float(t.min()) if len(t) else None


@metric("status_detail")
def _status_detail(run: RunLogs) -> str:
    """Status in words: "completed", or e.g. "breach at t=12.34 s (vehicle 2: z pair barrier)".

    Uses the earliest run.json event whose kind equals the status; for a breach without such
    an event, the first breach-flagged controller step.
    """
    status = run.info["status"]
    if status == "completed":
        return status
    if status == FlightStatus.RUNNING:
        return ("unfinished: run.json still says running (the launcher was killed, or the run is still "
                "going); the logs end where shown")
    if status == UNKNOWN_STATUS:
        return "unknown: no run.json (rebuilt from config.yaml); the logs end where shown"
    for event in sorted(run.info.get("events", []), key=lambda e: e.get("t_s") or 0.0):
        if event.get("kind") == status:
            who = [f"vehicle {event['vehicle']}"] if event.get("vehicle") is not None else []
            what = [event["detail"]] if event.get("detail") else []
            suffix = f" ({': '.join(who + what)})" if who or what else ""
            return f"{status} at t={event['t_s']:.3f} s{suffix}"
    t_breach = _first_breach(run)
    if status == "breach" and t_breach is not None:
        return f"breach at t={t_breach:.3f} s"
    return status


@metric("rmse_m")
def _rmse(run: RunLogs) -> float | None:
    """sqrt(mean over samples and vehicles of |p - p_d|^2) [m]."""
    squared = np.concatenate([error_norm(log) ** 2 for log in _controller_logs(run)])
    return float(np.sqrt(squared.mean())) if len(squared) else None


@metric("rmse_formation_m")
def _rmse_formation(run: RunLogs) -> float | None:
    """As rmse_m over the formation phase only: from the end of the join (run.json ``join_s``;
    0 without a join) [m]. A ground start's whole-flight RMSE is dominated by the join's first
    second, whose size depends on how settled the takeoff was; this one is not."""
    join_s = float(run.info.get("join_s", 0.0))
    squared = np.concatenate([error_norm(log)[log["t_s"] >= join_s] ** 2 for log in _controller_logs(run)])
    return float(np.sqrt(squared.mean())) if len(squared) else None


@metric("steady_state_error_m")
def _steady_state_error(run: RunLogs) -> float | None:
    """max |p - p_d| over each vehicle's last 10 s of log (all of it if shorter), all vehicles [m]."""
    tails = [error_norm(log)[last_window(log["t_s"], STEADY_STATE_WINDOW_S)]
             for log in _controller_logs(run)]
    values = np.concatenate(tails)
    return float(values.max()) if len(values) else None


@metric("settling_time_s")
def _settling_time(run: RunLogs) -> float | None:
    """Time after which every vehicle stays within 0.01 m of its reference [s]; None: never."""
    times = [settling_time(log["t_s"], error_norm(log), SETTLING_BAND_M) for log in _controller_logs(run)]
    return None if not times or any(t is None for t in times) else max(times)


def flight_positions(run: RunLogs, vehicle_id: int) -> tuple[np.ndarray, np.ndarray]:
    """A vehicle's positions over its whole flight: (t [s], (n, 3) [m; ENU world]).

    The controller log's rows (what the companion flew on), extended before its first row and
    after its last by the plant log's (the autopilot's side: the takeoff, and everything after
    the companion stopped stepping: a hold, a landing, a killed companion's fail-safe)."""
    ctrl, plant = run.controller[vehicle_id], run.plant[vehicle_id]
    if len(ctrl) == 0:
        return plant["t_s"], columns(plant, POSITION)
    outside = (plant["t_s"] < ctrl["t_s"][0]) | (plant["t_s"] > ctrl["t_s"][-1])
    t = np.concatenate([ctrl["t_s"], plant["t_s"][outside]])
    order = np.argsort(t, kind="stable")
    return t[order], np.concatenate([columns(ctrl, POSITION), columns(plant[outside], POSITION)])[order]


@metric("min_separation_m")
def _min_separation(run: RunLogs) -> float | None:
    """Smallest distance between any two vehicles over each pair's overlapping span of their
    whole flights (:func:`flight_positions`: after faults included) [m]."""
    return min_separation([flight_positions(run, v) for v in run.vehicle_ids])


# Event kinds that mark the start of a fault: a fault injected, a fail-safe, a lost link or
# neighbour, a vehicle or the run aborted, a stop request.
FAULT_EVENT_KINDS = frozenset({EventKind.FAULT, EventKind.FAILSAFE, EventKind.LINK_LOST, EventKind.NEIGHBOUR_LOST,
                               EventKind.ABORTED, EventKind.STOP})


@metric("first_fault_t_s")
def _first_fault(run: RunLogs) -> float | None:
    """Mission time of the first fault event in run.json (FAULT_EVENT_KINDS) [s]; None: none."""
    times = [float(e["t_s"]) for e in run.info.get("events", []) if e.get("kind") in FAULT_EVENT_KINDS]
    return min(times) if times else None


@metric("min_separation_after_fault_m")
def _min_separation_after_fault(run: RunLogs) -> float | None:
    """As min_separation_m from the first fault on (None without a fault) [m]."""
    t_fault = _first_fault(run)
    if t_fault is None:
        return None
    return min_separation([flight_positions(run, v) for v in run.vehicle_ids], (t_fault, math.inf))


def phase_spans(run: RunLogs) -> dict[str, tuple[float, float]]:
    """The run's phases in mission time [s]: ``join`` (mission time zero to run.json
    ``join_s``, ground starts only), ``formation`` (to the first fault or the end) and
    ``after_fault`` (from the first fault on); a phase the run did not have is left out."""
    join_s = float(run.info.get("join_s", 0.0))
    t_fault = _first_fault(run)
    spans = {"join": (-math.inf, join_s)} if join_s > 0 else {}
    spans["formation"] = (join_s if join_s > 0 else -math.inf, math.inf if t_fault is None else t_fault)
    if t_fault is not None:
        spans["after_fault"] = (t_fault, math.inf)
    return {name: span for name, span in spans.items() if span[0] < span[1]}


def _rows_within(log: np.ndarray, span: tuple[float, float]) -> np.ndarray:
    return log[(log["t_s"] >= span[0]) & (log["t_s"] < span[1])]


@metric("phases")
def _phases(run: RunLogs) -> dict[str, dict]:
    """Per phase (:func:`phase_spans`): its span (``from_s``/``to_s`` [s]; null: open), RMSE
    [m] and smallest position barrier margin [-] over the controller rows inside it, smallest
    attitude margin [-] over the plant rows, minimum separation [m] over the whole flights."""
    positions = [flight_positions(run, v) for v in run.vehicle_ids]
    out = {}
    for name, span in phase_spans(run).items():
        squared = np.concatenate([error_norm(_rows_within(log, span)) ** 2 for log in _controller_logs(run)])
        position = _pooled([_rows_within(log, span) for log in _controller_logs(run)], "margin_min")
        attitude = _pooled([_rows_within(log, span) for log in _plant_logs(run)], "att_margin")
        out[name] = {
            "from_s": _finite_or_none(span[0]), "to_s": _finite_or_none(span[1]),
            "rmse_m": float(np.sqrt(squared.mean())) if len(squared) else None,
            "min_position_margin": float(position.min()) if len(position) else None,
            "min_attitude_margin": float(attitude.min()) if len(attitude) else None,
            "min_separation_m": min_separation(positions, span),
        }
    return out


def _min_margins(run: RunLogs) -> dict[str, float | None]:
    position = _pooled(_controller_logs(run), "margin_min")
    attitude = _pooled(_plant_logs(run), "att_margin")
    return {
        "position": float(position.min()) if len(position) else None,
        "attitude": float(attitude.min()) if len(attitude) else None,
    }


@metric("min_barrier_margin")
def _min_barrier_margin(run: RunLogs) -> float | None:
    """Smallest (Omega - d)/Omega over time, vehicles, tracking, pair and attitude barriers [-]."""
    values = [v for v in _min_margins(run).values() if v is not None]
    return min(values) if values else None


@metric("min_barrier_margin_by_kind")
def _min_barrier_margin_by_kind(run: RunLogs) -> dict[str, float | None]:
    """min_barrier_margin split into position axes (controller) and attitude (plant)."""
    return _min_margins(run)


@metric("u1_final_n")
def _u1_final(run: RunLogs) -> list[float | None]:
    """Mean u1 over each vehicle's last 5 s, in run.json vehicle order [N]."""
    means = []
    for log in _controller_logs(run):
        tail = log["u1_n"][last_window(log["t_s"], U1_FINAL_WINDOW_S)]
        means.append(float(tail.mean()) if len(tail) else None)
    return means


def _step_time_percentile(run: RunLogs, q: float) -> float | None:
    values = _pooled(_controller_logs(run), "compute_us")
    return float(np.percentile(values, q)) if len(values) else None


@metric("controller_step_us_p50")
def _step_p50(run: RunLogs) -> float | None:
    return _step_time_percentile(run, 50)


@metric("controller_step_us_p99")
def _step_p99(run: RunLogs) -> float | None:
    return _step_time_percentile(run, 99)


@metric("controller_step_us_mean")
def _step_mean(run: RunLogs) -> float | None:
    """Average controller step time [us] (Table 1's "average calculation time")."""
    values = _pooled(_controller_logs(run), "compute_us")
    return float(values.mean()) if len(values) else None


@metric("saturation_events_by_kind")
def _saturation_by_kind(run: RunLogs) -> dict[str, int]:
    """Rows flagged per kind: tilt and thrust (controller steps), torque (plant samples)."""
    return {
        "tilt": int(sum((log["sat_tilt"] > 0).sum() for log in _controller_logs(run))),
        "thrust": int(sum((log["sat_thrust"] > 0).sum() for log in _controller_logs(run))),
        "torque": int(sum((log["sat_torque"] > 0).sum() for log in _plant_logs(run))),
    }


@metric("saturation_events")
def _saturation_events(run: RunLogs) -> int:
    """Rows with any saturation flag: controller steps (tilt or thrust) + plant samples (torque)."""
    controller = sum(((log["sat_tilt"] > 0) | (log["sat_thrust"] > 0)).sum() for log in _controller_logs(run))
    plant = sum((log["sat_torque"] > 0).sum() for log in _plant_logs(run))
    return int(controller + plant)


# ---- SITL-only metrics: the loop as the plant saw it, the links, the bus -------------------------

def _setpoint_logs(run: RunLogs) -> list[np.ndarray]:
    """Each vehicle's setpoints_<id>.csv (plant side: loop latency per setpoint)."""
    return [load_log(p) if p.is_file() else empty_log(SETPOINT_COLUMNS)
            for p in (setpoint_log_path(run.run_dir, v) for v in run.vehicle_ids)]


def _latency_percentile(run: RunLogs, q: float) -> float | None:
    values = _pooled(_setpoint_logs(run), "latency_ms")
    return float(np.percentile(values, q)) if len(values) else None


@metric("loop_latency_ms_p50", modes=("sitl",))
def _loop_latency_p50(run: RunLogs) -> float | None:
    """Wall time from the plant sending a telemetry sample to it receiving the setpoint [ms]."""
    return _latency_percentile(run, 50)


@metric("loop_latency_ms_p99", modes=("sitl",))
def _loop_latency_p99(run: RunLogs) -> float | None:
    return _latency_percentile(run, 99)


@metric("setpoint_rate_hz", modes=("sitl",))
def _setpoint_rate(run: RunLogs) -> list[float | None]:
    """Per vehicle: setpoints answering a telemetry sample, per second of mission time."""
    rates = []
    for log in _setpoint_logs(run):
        span = float(log["t_s"][-1] - log["t_s"][0]) if len(log) > 1 else 0.0
        rates.append((len(log) - 1) / span if span > 0 else None)
    return rates


@metric("deadline_miss_ratio", modes=("sitl",))
def _deadline_miss_ratio(run: RunLogs) -> float | None:
    """Share of setpoints that reached the plant after the next telemetry sample had gone out."""
    late = _pooled(_setpoint_logs(run), "late")
    return float(late.mean()) if len(late) else None


def _companion_summaries(run: RunLogs) -> list[dict]:
    summaries = (read_json_or_none(run.run_dir / f"companion_{v}.json") for v in run.vehicle_ids)
    return [s for s in summaries if isinstance(s, dict)]


@metric("neighbour_drop_ratio", modes=("sitl",))
def _neighbour_drop_ratio(run: RunLogs) -> float | None:
    """Neighbour samples dropped by the receivers' filters / all received, over the fleet."""
    accepted = dropped = 0
    for summary in _companion_summaries(run):
        counts = dict(summary.get("bus", {}))
        counts.pop("rejected_starts", None)
        accepted += counts.pop("accepted", 0)
        dropped += sum(counts.values())
    total = accepted + dropped
    return dropped / total if total else None


_NOT_REJECTIONS = {"accepted", "datagrams", "setpoints_sent", "send_errors", "handler_errors"}


def _summed(counter_dicts) -> dict[str, int]:
    """Counter dicts added key by key, without the counts of accepted or sent traffic."""
    total: dict[str, int] = {}
    for counters in counter_dicts:
        for key, value in counters.items():
            if key not in _NOT_REJECTIONS:
                total[key] = total.get(key, 0) + int(value)
    return total


@metric("rejected_input", modes=("sitl",))
def _rejected_input(run: RunLogs) -> dict:
    """What the fleet refused, summed over the vehicles, per reason: neighbour records (the
    receivers' filters, incl. ``missed``: sequence gaps), mission-start records, the dmpc
    variant's plan records, MAVLink frames
    at the companions (``other_address``: datagrams from anyone but the autopilot) and at the
    plant (unsigned, forged, replayed, malformed)."""
    summaries = _companion_summaries(run)
    records = _summed(s.get("bus", {}) for s in summaries)
    plant = _plant_summary(run)
    return {"neighbour_records": {k: v for k, v in records.items() if k != "rejected_starts"},
            "mission_starts": records.get("rejected_starts", 0),
            "companion_mavlink": _summed(s.get("link", {}) for s in summaries),
            "plant_mavlink": _summed(v.get("link", {}) for v in plant["vehicles"].values()) if plant else {},
            "plans": _summed(s.get("dmpc", {}).get("plans", {}) for s in summaries)}


def _plant_summary(run: RunLogs) -> dict | None:
    summary = read_json_or_none(run.run_dir / PLANT_SUMMARY_FILE)
    return summary if isinstance(summary, dict) else None


@metric("mavlink_bad_packets", modes=("sitl",))
def _mavlink_bad_packets(run: RunLogs) -> int | None:
    """Frames the plant dropped as malformed, unknown or failing signing, over every vehicle."""
    summary = _plant_summary(run)
    return None if summary is None else int(sum(v["mavlink_bad_packets"] for v in summary["vehicles"].values()))


@metric("real_time_factor", modes=("sitl",))
def _real_time_factor(run: RunLogs) -> float | None:
    """Plant seconds per wall second from the release to the end (the target is the run's
    --speed); below it, the machine could not keep up and every wall-time figure is stretched."""
    summary = _plant_summary(run)
    return None if summary is None else _finite_or_none(summary.get("real_time_factor", math.nan))


@metric("plant_cpu_cores", modes=("sitl",))
def _plant_cpu_cores(run: RunLogs) -> float | None:
    """sim_plant's CPU seconds per wall second from the release to the end."""
    summary = _plant_summary(run)
    return None if summary is None else _finite_or_none(summary.get("cpu_cores", math.nan))


@metric("companion_cpu_per_step_ms", modes=("sitl",))
def _companion_cpu_per_step(run: RunLogs) -> list[float | None]:
    """Per vehicle: the companion process's CPU time per control step in TRACK [ms] (all its
    threads: control loop, MAVLink, Zenoh)."""
    return [_finite_or_none(s.get("track_cpu", {}).get("cpu_per_step_ms", math.nan))
            for s in _companion_summaries(run)]


@metric("dmpc_solver")
def _dmpc_solver(run: RunLogs) -> dict[str, int] | None:
    """The DMPC variant's solver outcomes summed over the vehicles (companion_<id>.json "dmpc":
    solved, inaccurate, each failure, fallback steps on the shifted plan, exhausted = Hold); None
    for the BLF laws."""
    counters = [s["dmpc"] for s in _companion_summaries(run) if s.get("dmpc")]
    if not counters:
        return None
    return {k: sum(c.get(k, 0) for c in counters) for k in counters[0] if k != "plans"}


@metric("missing")
def _missing(run: RunLogs) -> list[str]:
    """What this run folder lacks, one line each: run.json (rebuilt), logs absent or unreadable,
    per-vehicle summaries (a killed companion leaves none), and in SITL runs the tlogs, the
    setpoint logs and the plant's summary."""
    lines = [] if not run.info.get("rebuilt") else [f"{RUN_INFO_FILE}: absent (rebuilt from {CONFIG_FILE})"]
    lines += run.missing
    expected = [f"companion_{v}.json" for v in run.vehicle_ids]
    if run.info["mode"] == "sitl":
        expected += [f"mavlink_{v}.tlog" for v in run.vehicle_ids]
        expected += [setpoint_log_path(run.run_dir, v).name for v in run.vehicle_ids] + [PLANT_SUMMARY_FILE]
    lines += [f"{name}: absent" for name in expected if not (run.run_dir / name).is_file()]
    return lines


@metric("log_lost")
def _log_lost(run: RunLogs) -> dict:
    """What the writers could not log (a full disk), from the companions' and the plant's
    summaries: rows and frames counted, and ``seconds``: the most controller rows one vehicle
    lost times the control period (the median step of the controller logs) [s]."""
    steps = np.concatenate([np.diff(log["t_s"]) for log in _controller_logs(run)] or [np.empty(0)])
    period = float(np.median(steps)) if len(steps) else 0.0      # the control period, as logged [s]
    lost = [summary.get("log_lost", {}) for summary in _companion_summaries(run)]
    rows = [int(v.get("controller_rows", 0)) for v in lost]
    controller_rows, tlog_frames = sum(rows), sum(int(v.get("tlog_frames", 0)) for v in lost)
    seconds = max(rows, default=0) * period
    plant = _plant_summary(run) or {}
    return {"controller_rows": controller_rows, "tlog_frames": tlog_frames,
            "plant_rows": int(sum(plant.get("log_lost", {}).values())), "seconds": seconds}


def metrics_of(run: RunLogs) -> dict:
    """Every registered metric that applies to the run's mode, in registration order."""
    mode = run.info["mode"]
    return {m.name: m.fn(run) for m in _METRICS if m.modes is None or mode in m.modes}


UNKNOWN_STATUS = "unknown"


def load_any_run(run_dir: str | os.PathLike) -> RunLogs:
    """:func:`load_run` of any run folder, a partial one too: without a readable run.json its
    description is rebuilt from config.yaml (status "unknown", no events, ``rebuilt``: True; the
    mode guessed from the files: a SITL run leaves plant.log). Raises ValueError if the folder has
    neither."""
    from .. import assembly
    from ..mission import MissionError, load_mission

    run_dir = Path(run_dir)
    try:
        return load_run(run_dir, _with_vehicle_events(run_dir, read_run_info(run_dir)))
    except (OSError, ValueError) as error:
        problem = f"{RUN_INFO_FILE}: {error.strerror if isinstance(error, OSError) else error}"
    try:
        mission = load_mission(run_dir / CONFIG_FILE)
    except (OSError, MissionError):
        raise ValueError(f"{run_dir}: not a run folder ({problem}; no readable {CONFIG_FILE} either)") from None
    mode = "sitl" if (run_dir / "plant.log").is_file() else "simulate"
    info = {**assembly.run_info(mission, mode=mode, variant=mission.controller.variant, status=UNKNOWN_STATUS,
                                events=[]), "rebuilt": True}
    return load_run(run_dir, _with_vehicle_events(run_dir, info))


def _with_vehicle_events(run_dir: Path, info: dict) -> dict:
    """``info`` of an unfinished run ("running": its launcher died; "unknown": rebuilt) with the
    vehicles' events from their companion_<id>.json summaries, which the launcher did not live to
    merge (runlog.fleet_outcome; a vehicle without one gets an event saying so). Others: as is."""
    if info["status"] not in (FlightStatus.RUNNING, UNKNOWN_STATUS):
        return info
    ids = [int(v["id"]) for v in info["vehicles"]]
    summaries = {v: read_json_or_none(run_dir / f"companion_{v}.json") or {} for v in ids}
    _, events = fleet_outcome({v: (s.get("exit_code"), s) for v, s in summaries.items()}, info["events"],
                              last_t_s={v: last_logged_time(controller_log_path(run_dir, v)) for v in ids},
                              live_events=live_events(run_dir, ids))
    return {**info, "events": events}


def compute_metrics(run_dir: str | os.PathLike) -> dict:
    """Metrics of the run folder ``run_dir`` (see the module docstring for the keys)."""
    return metrics_of(load_any_run(run_dir))


def _to_json(value: Any) -> Any:
    """Plain JSON: numpy scalars to Python numbers, NaN/inf to null."""
    if isinstance(value, dict):
        return {k: _to_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_json(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return _finite_or_none(float(value))
    return value


def _write_metrics(run_dir: Path, metrics: dict) -> None:
    (run_dir / "metrics.json").write_text(json.dumps(_to_json(metrics), indent=2) + "\n")


# ----------------------------------------------------------------------------------------
# Plots (matplotlib object API, Agg canvas: no pyplot, no global backend state)
# ----------------------------------------------------------------------------------------


def _decimated(log: np.ndarray) -> np.ndarray:
    return log[:: max(1, math.ceil(len(log) / PLOT_MAX_POINTS))]


def _colour(k: int) -> str:
    return f"C{k % 10}"


def _time_axes(fig: Figure, labels: Sequence[str], title: str, run: RunLogs) -> list:
    """Stacked time plots over the mission span (:func:`_span`), plain tick labels (no offset)."""
    axes = fig.subplots(len(labels), 1, sharex=True, squeeze=False)[:, 0]
    for ax, label in zip(axes, labels):
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.ticklabel_format(useOffset=False)
    axes[-1].set_xlabel("mission time t [s]")
    axes[-1].set_xlim(*_span(run))
    fig.suptitle(title)
    return list(axes)


def _span(run: RunLogs) -> tuple[float, float]:
    """The mission time every time plot shows [s]: the controller logs' span (the tracking
    phase), so Figs. 3-6 and 9 cover the same interval (the plant logs go on through the landing)."""
    logs = [log for log in _controller_logs(run) if len(log)]
    if not logs:
        return 0.0, 1.0
    start, end = min(float(log["t_s"][0]) for log in logs), max(float(log["t_s"][-1]) for log in logs)
    return start, max(end, start + 1e-3)


def _within(log: np.ndarray, span: tuple[float, float]) -> np.ndarray:
    """The rows of ``log`` inside ``span`` [s], decimated for plotting."""
    return _decimated(log[(log["t_s"] >= span[0]) & (log["t_s"] <= span[1])])


def _readable_y(axes) -> None:
    """Widen a linear y axis to at least MIN_Y_SPAN around its data, so an almost constant
    signal is drawn flat with plain ticks."""
    for ax in axes:
        low, high = ax.get_ylim()
        if high - low < MIN_Y_SPAN:
            middle = 0.5 * (low + high)
            ax.set_ylim(middle - MIN_Y_SPAN / 2, middle + MIN_Y_SPAN / 2)


def _edges(run: RunLogs) -> list[tuple[int, int]]:
    """Graph edges from run.json; all pairs when none are given."""
    edges = [(int(i), int(j)) for i, j in run.info.get("edges", [])]
    ids = run.vehicle_ids
    return edges or [(ids[a], ids[b]) for a in range(len(ids)) for b in range(a + 1, len(ids))]


def _plot_distances(run: RunLogs, fig: Figure) -> None:
    grid, actual = aligned(run, POSITION)
    _, reference = aligned(run, REFERENCE)
    index = {v: k for k, v in enumerate(run.vehicle_ids)}
    step = max(1, math.ceil(len(grid) / PLOT_MAX_POINTS))
    (ax,) = _time_axes(fig, ["distance [m]"], "Fig. 3 - inter-agent distances |p_i - p_j|", run)
    for n, (i, j) in enumerate(_edges(run)):
        a, b = index[i], index[j]
        d = np.linalg.norm(actual[a] - actual[b], axis=1)[::step]
        d_ref = np.linalg.norm(reference[a] - reference[b], axis=1)[::step]
        ax.plot(grid[::step], d, color=_colour(n), label=f"{i}-{j}", **ACTUAL_STYLE)
        ax.plot(grid[::step], d_ref, color=_colour(n), label=f"{i}-{j} desired", **DESIRED_STYLE)
    _readable_y([ax])
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize="small", ncol=2)


def _plot_attitude(run: RunLogs, fig: Figure) -> None:
    labels = ["roll phi [rad]", "pitch theta [rad]", "yaw psi [rad]"]
    axes = _time_axes(fig, labels, "Fig. 4 - attitude (plant) vs desired (controller, Eq. 29)", run)
    span = _span(run)
    for k, v in enumerate(run.vehicle_ids):
        ctrl = _within(run.controller[v], span)
        plant = _within(run.plant[v], span) if len(run.plant[v]) else ctrl
        for ax, angle in zip(axes, ("roll", "pitch", "yaw")):
            ax.plot(plant["t_s"], plant[f"{angle}_rad"], color=_colour(k), label=f"vehicle {v}", **ACTUAL_STYLE)
            ax.plot(ctrl["t_s"], ctrl[f"{angle}_d_rad"], color=_colour(k), label=f"vehicle {v} desired",
                    **DESIRED_STYLE)
    _readable_y(axes)
    axes[0].legend(loc="best", fontsize="small", ncol=2)


def _plot_position_errors(run: RunLogs, fig: Figure) -> None:
    labels = ["e_x [m]", "e_y [m]", "e_z [m]"]
    axes = _time_axes(fig, labels, "Fig. 5 - position tracking errors e = p - p_d", run)
    for k, v in enumerate(run.vehicle_ids):
        ctrl = _decimated(run.controller[v])
        for ax, name in zip(axes, ERROR):
            ax.plot(ctrl["t_s"], ctrl[name], color=_colour(k), label=f"vehicle {v}")
    _readable_y(axes)
    axes[0].legend(loc="best", fontsize="small")


def _plot_inputs(run: RunLogs, fig: Figure) -> None:
    labels = ["u1 thrust [N]", "u2 tau_x [N m]", "u3 tau_y [N m]", "u4 tau_z [N m]"]
    axes = _time_axes(fig, labels, "Fig. 6 - control inputs (u1 companion, u2..u4 inner loop)", run)
    span = _span(run)
    for k, v in enumerate(run.vehicle_ids):
        ctrl = _within(run.controller[v], span)
        plant = _within(run.plant[v], span)
        axes[0].plot(ctrl["t_s"], ctrl["u1_n"], color=_colour(k), label=f"vehicle {v}")
        for ax, name in zip(axes[1:], ("tau_x_nm", "tau_y_nm", "tau_z_nm")):
            ax.plot(plant["t_s"], plant[name], color=_colour(k), label=f"vehicle {v}")
    _readable_y(axes)
    axes[0].legend(loc="best", fontsize="small")


def _plot_paths(run: RunLogs, fig: Figure) -> None:
    ax = fig.add_subplot(projection="3d")
    for k, v in enumerate(run.vehicle_ids):
        ctrl = _decimated(run.controller[v])
        ax.plot(ctrl["x_m"], ctrl["y_m"], ctrl["z_m"], color=_colour(k), label=f"vehicle {v}", **ACTUAL_STYLE)
        ax.plot(ctrl["xd_m"], ctrl["yd_m"], ctrl["zd_m"], color=_colour(k), label=f"vehicle {v} reference",
                **DESIRED_STYLE)
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_zlabel("z up [m]")
    ax.set_title("Fig. 7 - 3D paths and references")
    ax.legend(loc="best", fontsize="small")


def _formation_panel(ax, run: RunLogs, grid: np.ndarray, actual: np.ndarray,
                     reference: np.ndarray, axes_xy: tuple[int, int]) -> None:
    """Paths plus FORMATION_SNAPSHOTS snapshots (positions, references, graph edges) in the
    plane of world axes ``axes_xy`` (0 x east, 1 y north, 2 z up)."""
    h, v = axes_xy
    index = {vid: k for k, vid in enumerate(run.vehicle_ids)}
    step = max(1, math.ceil(len(grid) / PLOT_MAX_POINTS))
    for k, vid in enumerate(run.vehicle_ids):
        ax.plot(actual[k, ::step, h], actual[k, ::step, v], color=_colour(k), alpha=0.35,
                linewidth=0.8, label=f"vehicle {vid} path")
    for n, shade in zip(_snapshots(grid), np.linspace(0.3, 1.0, FORMATION_SNAPSHOTS)):
        # Later snapshots darker; their times go in the panel title (labels beside the
        # snapshots overlapped wherever the formation stood still).
        for i, j in _edges(run):
            a, b = index[i], index[j]
            ax.plot(actual[[a, b], n, h], actual[[a, b], n, v], color="0.2", linewidth=1.0, alpha=shade)
        for k in range(len(run.vehicle_ids)):
            ax.plot(actual[k, n, h], actual[k, n, v], "o", color=_colour(k), alpha=shade)
            ax.plot(reference[k, n, h], reference[k, n, v], "o", markerfacecolor="none",
                    markersize=10, color=_colour(k), alpha=shade)
    names = ("x east [m]", "y north [m]", "z up [m]")
    ax.set_xlabel(names[h])
    ax.set_ylabel(names[v])
    ax.grid(True, alpha=0.3)


def _snapshots(grid: np.ndarray) -> np.ndarray:
    """Indices into ``grid`` of the FORMATION_SNAPSHOTS formation snapshots (evenly spaced)."""
    return np.linspace(0, len(grid) - 1, FORMATION_SNAPSHOTS).astype(int) if len(grid) else np.zeros(0, int)


def _plot_formation(run: RunLogs, fig: Figure) -> None:
    grid, actual = aligned(run, POSITION)
    _, reference = aligned(run, REFERENCE)
    top, side = fig.subplots(1, 2)
    times = ", ".join(f"{grid[n]:.1f}" for n in _snapshots(grid))
    _formation_panel(top, run, grid, actual, reference, (0, 1))
    top.set_aspect("equal", adjustable="datalim")
    top.set_title(f"top view; snapshots at t = {times} s (later darker)", fontsize="medium")
    _formation_panel(side, run, grid, actual, reference, (0, 2))
    side.set_title("side view")
    top.plot([], [], "o", color="0.4", label="position (snapshot)")
    top.plot([], [], "o", markerfacecolor="none", color="0.4", label="reference (snapshot)")
    top.plot([], [], color="0.2", label="graph edges")
    fig.legend(*top.get_legend_handles_labels(), loc="outside lower center", ncol=3, fontsize="small")
    fig.suptitle("Fig. 8 - formation shape at snapshots")


def _plot_error_norm(run: RunLogs, fig: Figure) -> None:
    (ax,) = _time_axes(fig, ["|p - p_d| [m]"], "Fig. 9 - tracking error norm", run)
    ax.set_yscale("log")
    any_positive = False
    for k, v in enumerate(run.vehicle_ids):
        ctrl = _decimated(run.controller[v])
        err = error_norm(ctrl)
        err[err <= 0] = np.nan  # off the log axis
        any_positive |= bool(np.isfinite(err).any())
        ax.plot(ctrl["t_s"], err, color=_colour(k), label=f"vehicle {v}")
    if not any_positive:  # nothing to autoscale a log axis on: frame the band
        ax.set_ylim(SETTLING_BAND_M / 10, SETTLING_BAND_M * 10)
    ax.axhline(SETTLING_BAND_M, color="k", linestyle=":", label=f"{SETTLING_BAND_M} m settling band")
    settled = _settling_time(run)
    if settled is not None:
        ax.axvline(settled, color="k", linestyle="--", label=f"settled at {settled:.2f} s")
    ax.legend(loc="best", fontsize="small")


# (file name, caption, renderer, figure size [in]) in the paper's order.
PLOTS: tuple[tuple[str, str, Callable[[RunLogs, Figure], None], tuple[float, float]], ...] = (
    ("fig3_distances.png", "Fig. 3 - inter-agent distances", _plot_distances, (8, 4)),
    ("fig4_attitude.png", "Fig. 4 - attitude vs desired", _plot_attitude, (8, 7)),
    ("fig5_position_errors.png", "Fig. 5 - position errors per axis", _plot_position_errors, (8, 7)),
    ("fig6_inputs.png", "Fig. 6 - control inputs u1..u4", _plot_inputs, (8, 8)),
    ("fig7_paths_3d.png", "Fig. 7 - 3D paths", _plot_paths, (7, 6)),
    ("fig8_formation.png", "Fig. 8 - formation shape", _plot_formation, (11, 6)),
    ("fig9_error_norm.png", "Fig. 9 - tracking error norm", _plot_error_norm, (8, 4)),
)


def render_plots(run: RunLogs) -> list[Path]:
    """Render every figure of PLOTS into ``run_dir/plots/``; returns the PNG paths."""
    out_dir = run.run_dir / "plots"
    out_dir.mkdir(exist_ok=True)
    paths = []
    for file_name, _, render, size in PLOTS:
        fig = Figure(figsize=size, dpi=100, layout="constrained")
        render(run, fig)
        path = out_dir / file_name
        fig.savefig(path, format="png")
        paths.append(path)
    return paths


# ----------------------------------------------------------------------------------------
# report.md
# ----------------------------------------------------------------------------------------


def _fmt(value: float | None, unit: str = "", missing: str = "n/a") -> str:
    if value is None:
        return missing
    return f"{value:.5g}{' ' + unit if unit else ''}"


def _table1_row(label: str, m: dict, status: str, with_join: bool, settling_missing: str = "not settled") -> str:
    cells = [
        label,
        _fmt(m.get("settling_time_s"), missing=settling_missing),
        _fmt(m.get("rmse_m")),
        *([_fmt(m.get("rmse_formation_m"))] if with_join else []),
        _fmt(m.get("controller_step_us_mean"), missing="not timed"),
        _fmt(m.get("controller_step_us_p50"), missing="–"),
        _fmt(m.get("controller_step_us_p99"), missing="–"),
        _fmt(m.get("steady_state_error_m")),
        status,
    ]
    return "| " + " | ".join(cells) + " |"


def compute_ratio_lines(rows: Sequence[tuple[str, dict]]) -> list[str]:
    """Lines giving each timed DMPC row's step time against each timed BLF row's (same run
    folder: same machine, same session), as BLF : DMPC of the medians and of the means."""
    timed = [(label, m) for label, m in rows if m.get("controller_step_us_p50") is not None]
    dmpc = [(label, m) for label, m in timed if m.get("variant") == DMPC_VARIANT]
    blf = [(label, m) for label, m in timed if m.get("variant") != DMPC_VARIANT]
    return [f"- Compute ratio BLF : DMPC, {b_label} : {d_label}: medians 1 : "
            f"{d['controller_step_us_p50'] / b['controller_step_us_p50']:.3g}, means 1 : "
            f"{d['controller_step_us_mean'] / b['controller_step_us_mean']:.3g} (paper: 1 : 93)"
            for b_label, b in blf for d_label, d in dmpc]


def dmpc_outcome_line(label: str, m: dict) -> str | None:
    """The DMPC solver's outcomes of a run (None if it flew no DMPC)."""
    outcomes = m.get("dmpc_solver")
    if not outcomes:
        return None
    parts = ", ".join(f"{k} {v}" for k, v in outcomes.items() if k != "iterations")
    return f"- DMPC solver, {label}: {parts} (steps over every vehicle)"


# Metrics the report formats itself; any other key goes to "Further metrics".
_FORMATTED = {
    "mode", "variant", "status", "status_detail", "duration_s", "logged_duration_s",
    "settling_time_s", "rmse_m", "rmse_formation_m", "controller_step_us_mean", "steady_state_error_m",
    "min_separation_m", "min_barrier_margin", "min_barrier_margin_by_kind", "u1_final_n",
    "saturation_events", "saturation_events_by_kind", "controller_step_us_p50",
    "controller_step_us_p99", "first_breach_t_s", "loop_latency_ms_p50", "loop_latency_ms_p99",
    "setpoint_rate_hz", "deadline_miss_ratio", "neighbour_drop_ratio", "mavlink_bad_packets",
    "real_time_factor", "plant_cpu_cores", "companion_cpu_per_step_ms", "rejected_input", "dmpc_solver",
    "first_fault_t_s", "min_separation_after_fault_m", "phases", "missing", "log_lost",
}
REAL_TIME_TOLERANCE = 0.95
"""below this share of its target speed, report.md says the SITL did not keep up"""


def render_markdown(run: RunLogs, metrics: dict, variants: dict[str, dict]) -> str:
    """report.md text for ``run`` with its ``metrics`` and the sub-runs' metrics by name."""
    info = run.info
    join_s = float(info.get("join_s", 0.0))
    with_join = join_s > 0
    vehicles = ", ".join(f"{v['id']} ({v['mass_kg']} kg)" for v in info["vehicles"])
    edges = ", ".join(f"{i}-{j}" for i, j in info.get("edges", [])) or "none given"
    lines = [
        f"# Run report: {run.run_dir.name}",
        "",
        f"- Mode: {metrics['mode']}; controller variant: `{metrics['variant']}`; fleet: {info['fleet']}",
        f"- Vehicles (id, mass): {vehicles}; graph edges: {edges}",
        f"- Duration: {_fmt(metrics['duration_s'], 's')} planned, "
        f"{_fmt(metrics['logged_duration_s'], 's', missing='no samples')} logged",
        f"- Status: **{metrics['status_detail']}**",
    ]
    events = info.get("events", [])
    if events:
        lines += ["", "Events:", ""]
        for e in events:
            who = f" (vehicle {e['vehicle']})" if e.get("vehicle") is not None else ""
            detail = f": {e['detail']}" if e.get("detail") else ""
            lines.append(f"- t={e['t_s']:.3f} s {e['kind']}{who}{detail}")

    lines += [
        "",
        "## Comparison with the paper's Table 1",
        "",
        f"Settling: every vehicle stays within {SETTLING_BAND_M} m of its reference. Steady-state error: "
        f"max |p - p_d| over the last {STEADY_STATE_WINDOW_S:g} s. Calculation time: mean controller step "
        f"(not timed offline unless `--time-steps`; p50/p99 over every step of every vehicle)." + (f" RMSE after the join: the formation phase, from t = {join_s:g} s (the "
                                   f"join's first second depends on how settled each takeoff was)."
                                   if with_join else ""),
        "",
        f"| | Settling time (s) | RMSE (m) |{' RMSE after the join (m) |' if with_join else ''} "
        f"Average calculation time (µs) | step p50 (µs) | step p99 (µs) | Steady-state error (m) | Status |",
        "|---|---|---|---|---|---|---|---|" + ("---|" if with_join else ""),
    ]
    if info.get("paper_reference"):
        lines.append(_table1_row("Paper (Table 1), proposed BLF", PAPER_TABLE1, "reported", with_join))
        lines.append(_table1_row("Paper (Table 1), Kuriki & Namerikawa 2015 (DMPC)", PAPER_TABLE1_DMPC,
                                 "reported", with_join, settling_missing="fluctuating"))
    rows = [(f"This run (`{metrics['variant']}`)", metrics)]
    rows += [(f"variants/{name} (`{m['variant']}`)", m) for name, m in variants.items()]
    lines += [_table1_row(label, m, m["status_detail"], with_join) for label, m in rows]
    notes = compute_ratio_lines(rows) + [line for label, m in rows if (line := dmpc_outcome_line(label, m))]
    if notes:
        lines += [""] + notes

    by_kind = metrics["min_barrier_margin_by_kind"]
    sat = metrics["saturation_events_by_kind"]
    u1 = ", ".join(f"vehicle {v}: {_fmt(u, 'N')}" for v, u in zip(run.vehicle_ids, metrics["u1_final_n"]))
    lines += [
        "",
        "## Other metrics",
        "",
        f"- Minimum separation between any two vehicles: {_fmt(metrics['min_separation_m'], 'm')}",
        f"- Minimum barrier margin (Omega - d)/Omega: {_fmt(metrics['min_barrier_margin'])} "
        f"(position axes {_fmt(by_kind['position'])}, attitude {_fmt(by_kind['attitude'])})",
        f"- u1 final (mean over the last {U1_FINAL_WINDOW_S:g} s): {u1}",
        f"- Saturation: {metrics['saturation_events']} flagged rows "
        f"(tilt {sat['tilt']}, thrust {sat['thrust']}, torque {sat['torque']})",
        f"- Controller step time: p50 {_fmt(metrics['controller_step_us_p50'], 'µs')}, "
        f"p99 {_fmt(metrics['controller_step_us_p99'], 'µs')}, "
        f"mean {_fmt(metrics['controller_step_us_mean'], 'µs')}",
        f"- First breach-flagged step: {_fmt(metrics['first_breach_t_s'], 's', missing='none')}",
        f"- First fault: {_fmt(metrics['first_fault_t_s'], 's', missing='none')}"
        + (f"; minimum separation from then on: {_fmt(metrics['min_separation_after_fault_m'], 'm')}"
           if metrics["first_fault_t_s"] is not None else ""),
        "- Per phase (separation over the whole flights, the plant's positions where the controller "
        "logged none):",
        *(f"  - {name} ({_fmt(p['from_s'], missing='start')} to {_fmt(p['to_s'], 's', missing='end')}): "
          f"RMSE {_fmt(p['rmse_m'], 'm')}, min margin position {_fmt(p['min_position_margin'])} / attitude "
          f"{_fmt(p['min_attitude_margin'])}, min separation {_fmt(p['min_separation_m'], 'm')}"
          for name, p in metrics["phases"].items()),
    ]
    if metrics.get("mode") == "sitl":
        rates = ", ".join(_fmt(r, "Hz") for r in metrics["setpoint_rate_hz"])
        per_step = [c for c in metrics["companion_cpu_per_step_ms"] if c is not None]
        cpu = (f"mean {_fmt(float(np.mean(per_step)))} / max {_fmt(max(per_step))}" if per_step else "n/a")
        speed = (_plant_summary(run) or {}).get("speed")
        lines += [
            "", "## The loop through MAVLink and Zenoh (SITL)", "",
            f"- Loop latency (plant sends a telemetry sample → plant receives its setpoint): "
            f"p50 {_fmt(metrics['loop_latency_ms_p50'], 'ms')}, p99 {_fmt(metrics['loop_latency_ms_p99'], 'ms')}",
            f"- Setpoint rate per vehicle: {rates}",
            f"- Setpoints after the next telemetry sample (missed deadlines): "
            f"{_fmt(None if metrics['deadline_miss_ratio'] is None else 100 * metrics['deadline_miss_ratio'], '%')}",
            f"- Neighbour samples dropped by the receivers: "
            f"{_fmt(None if metrics['neighbour_drop_ratio'] is None else 100 * metrics['neighbour_drop_ratio'], '%')}",
            f"- Bad MAVLink packets at the plant: {_fmt(metrics['mavlink_bad_packets'])}",
            f"- Pace: real-time factor {_fmt(metrics['real_time_factor'])} (target {_fmt(speed)}); "
            f"CPU: sim_plant {_fmt(metrics['plant_cpu_cores'], 'cores')}, companions {cpu} ms per step",
        ]
        rejected = metrics["rejected_input"]
        lines += ["", "## Input the fleet refused (counts over every vehicle)", ""]
        for label, key in (("Neighbour records", "neighbour_records"), ("MAVLink at the companions", "companion_mavlink"),
                           ("MAVLink at the plant", "plant_mavlink"), ("Plan records (dmpc)", "plans")):
            nonzero = {k: v for k, v in rejected.get(key, {}).items() if v}
            lines.append(f"- {label}: " + (", ".join(f"{k} {v}" for k, v in sorted(nonzero.items())) or "none"))
        lines.append(f"- Mission-start records: {rejected['mission_starts'] or 'none'}")
        rtf = metrics["real_time_factor"]
        if rtf is not None and speed is not None and rtf < REAL_TIME_TOLERANCE * speed:
            lines += [f"- **The SITL fell behind:** it ran at {rtf:.2f}x wall time instead of "
                      f"{speed:g}x, so this machine could not fly the fleet at this speed; the "
                      f"latencies above are from a slowed-down loop."]
    lost = metrics["log_lost"]
    if metrics["missing"] or any(lost[k] for k in ("controller_rows", "tlog_frames", "plant_rows")):
        lines += ["", "## Missing from this run folder", ""]
        lines += [f"- {line}" for line in metrics["missing"]]
        if any(lost[k] for k in ("controller_rows", "tlog_frames", "plant_rows")):
            lines.append(f"- Not logged (the disk refused them): {lost['controller_rows']} controller rows "
                         f"(about {lost['seconds']:.2f} s), {lost['tlog_frames']} tlog frames, "
                         f"{lost['plant_rows']} plant rows")
    further = {k: v for k, v in metrics.items() if k not in _FORMATTED and k != "variants"}
    if further:
        lines += ["", "## Further metrics", ""]
        lines += [f"- {k}: {json.dumps(_to_json(v))}" for k, v in further.items()]

    lines += ["", "## Figures", ""]
    for file_name, caption, _, _ in PLOTS:
        lines += [f"![{caption}](plots/{file_name})", ""]
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------
# Entry point
# ----------------------------------------------------------------------------------------


def write_report(run_dir: str | os.PathLike) -> dict:
    """Write metrics.json, plots/*.png and report.md into ``run_dir``; return its metrics.

    Each ``variants/<name>/`` sub-run gets its own metrics.json and a row in the Table-1
    comparison; the returned (and written) metrics carry them under ``"variants"``. Any run
    folder, a partial one too (:func:`load_any_run`). A file the disk cannot take is skipped:
    the returned metrics list it under ``"unwritten"`` (file: why); the others are still written.
    """
    run = load_any_run(run_dir)
    metrics = metrics_of(run)
    unwritten: dict[str, str] = {}

    def attempt(name: str, write: Callable[[], object]) -> None:
        try:
            write()
        except OSError as error:
            unwritten[name] = error.strerror or str(error)

    variants = {}
    for sub_dir in variant_dirs(run.run_dir):
        variants[sub_dir.name] = compute_metrics(sub_dir)
        attempt(f"variants/{sub_dir.name}/metrics.json", lambda: _write_metrics(sub_dir, variants[sub_dir.name]))
    attempt("plots/", lambda: render_plots(run))
    attempt("report.md", lambda: (run.run_dir / "report.md").write_text(render_markdown(run, metrics, variants) + "\n"))
    metrics["variants"] = variants
    attempt("metrics.json", lambda: _write_metrics(run.run_dir, metrics))
    metrics["unwritten"] = unwritten
    return metrics
