"""The per-vehicle flight logic: phases, the control step, fail-safes, the vehicle's logs.

One class, :class:`VehicleFlight`, flies one vehicle through an
:class:`~blf_companion.interfaces.AutopilotLink` and a
:class:`~blf_companion.interfaces.NeighbourLink`, on injected clocks. The same code runs in both
backends: the ``blf-companion`` process (:mod:`blf_companion.companion`: real MAVLink and Zenoh,
wall clocks) and ``blf-fleet simulate`` (:mod:`blf_companion.tools.simulate`: sim_plant's
autopilot and dynamics in lockstep, an in-memory bus, the simulated clock).

Phases (one at a time, logged at INFO):

    PREFLIGHT   first HEARTBEAT, telemetry streams, first sample; the logs writable
                (companion.require_log); the barrier precondition (|e(0)| < Omega) checked
                against the vehicle's real state. Nothing is published before it passes.
    WAIT_FLEET  every graph neighbour alive (liveliness token) and publishing; the pair
                precondition checked with their real positions
    ENGAGE      stream setpoints, arm, optional takeoff, OFFBOARD (offboard.Offboard)
    WAIT_START  mission time zero: the autopilot's release (sim_plant REL_MS) or the fleet's
                start on blf/<fleet>/mission/start (announced by the lowest vehicle id)
    TRACK       the formation law, reference optionally blended in from the hover point over
                join_s, until duration_s
    END         end_action: land (then the disarm) or hold
    FAILSAFE    a fault (breach, lost neighbour, non-finite input): Hold or Land commanded
    HANDED_BACK the autopilot flies by itself; the companion keeps publishing and logging
                until mission end or a signal (before mission time zero: until the Hold/Land
                is confirmed)
    DONE

A driver calls :meth:`VehicleFlight.begin` once, then per iteration
``finish_iteration(answer_telemetry(timeout))``: the first half answers a fresh telemetry sample
(reference → neighbour errors carried to our sample time → control step → SET_ATTITUDE_TARGET),
the second half does the bookkeeping off the latency path (our state on the bus, one CSV row)
and the phase logic. Mission time is the autopilot's clock minus the agreed time zero; before
the start it is held at 0.

Neighbour samples: a neighbour whose samples stop for neighbour_timeout_s (by the time they were
received, or by their mission time against ours), whose liveliness token disappears, whose
samples keep failing the physics (neighbours.Plausibility), or that reports HOLD/LANDING after
its mission clock started, is lost (except in the mission's last END_GRACE_S, when neighbours
that end first hold and exit); the policy is ``hold``, ``land`` or ``continue`` (its barrier
terms are dropped, loudly). In WAIT_START and TRACK this is evaluated before every control step,
so no setpoint is ever computed from a sample older than neighbour_timeout_s (after a stall of
the process, the first thing that runs is this evaluation); in every phase a step leaves out a
neighbour sample that old, and one from a neighbour not yet engaged (still taking off: its error
is relative to a reference it does not fly yet; a slow engage once pulled a waiting fleet 0.8 m
down through the pair terms).

Logs (``log_dir``): controller_<id>.csv (runlog.CONTROLLER_COLUMNS), events_<id>.jsonl (each
event as it happens, flushed at once) and, on close, companion_<id>.json (status, events,
counters, latency).
"""
from __future__ import annotations

import contextvars
import enum
import json
import logging
import math
import threading
import time
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import assembly, frames
from .control.dmpc import DMPC
from .control.feasibility import FeasibilityCheck
from .control.formation import ControlOutput, predict_neighbour_error
from .interfaces import AutopilotLink, CommandResult, NeighbourLink, Telemetry
from .mission import HandBack, LinkLoss, LossPolicy, Mission, StartMode, check_barrier_precondition
from .neighbours import StatusFlags
from .offboard import Offboard, OffboardState
from .protocol import PX4_AUTO, PX4_AUTO_LAND, PX4_AUTO_LOITER
from .runlog import (CONTROLLER_COLUMNS, CsvLog, EventKind, FailSoftFile, FlightStatus, controller_log_path,
                     controller_row, events_log_path, make_event)
from .trajectory import septic_smoothstep_at

log = logging.getLogger("blf_companion.flight")

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2   # process exit statuses (every CLI of the project)
EXIT_NOT_STARTED = 3     # the companion gave up before it commanded the vehicle at all (no autopilot
                         # heartbeat, fleet not ready, crashed in preflight): the one a service may retry
NEVER_FLEW_EXITS = (EXIT_BAD_INPUT, EXIT_NOT_STARTED)
"""a companion that exits so never commanded its vehicle: the fleet cannot fly as planned, the
launcher and the offline simulator stop the others"""
PREFETCH_MATCH_S = 1e-6      # a prefetched reference serves a sample this close in time [s]
END_GRACE_S = 0.1            # the fleet's vehicles end within a telemetry period of each other [s]
STOP_TIMEOUT_S = 3.0          # on a signal, wait this long for Hold/Land to be confirmed [s]


class Phase(enum.Enum):
    PREFLIGHT = "preflight"
    WAIT_FLEET = "wait for fleet"
    ENGAGE = "engage"
    WAIT_START = "wait for start"
    TRACK = "track"
    END = "end"
    FAILSAFE = "failsafe"
    HANDED_BACK = "handed back"
    STOPPING = "stopping"
    DONE = "done"


PRE_ENGAGE_PHASES = (Phase.PREFLIGHT, Phase.WAIT_FLEET)
"""phases before the companion commands anything: a failure there is EXIT_NOT_STARTED"""
FLYING_PHASES = (Phase.ENGAGE, Phase.WAIT_START, Phase.TRACK)
"""phases in which the companion may be streaming setpoints"""
_bits = int.__and__
"""``_bits(flags, mask)``: a StatusFlags test as a plain int (``flags & mask`` builds an enum, ~1 µs)"""
_STOPPED = StatusFlags.HOLD | StatusFlags.LANDING
_ENGAGED = StatusFlags.TRACKING | StatusFlags.HOLD
"""a neighbour's error means something to our step only once it flies the formation or waits,
engaged, for the start (before that it is relative to a reference it is not flying)"""


# ---------------------------------------------------------------------------------------------
# Pure helpers
# ---------------------------------------------------------------------------------------------


def join_reference(position, velocity, acceleration, jerk, hover_point, t_s: float,
                   join_s: float) -> tuple[tuple, tuple, tuple, tuple]:
    """The reference blended from ``hover_point`` into the formation reference over ``join_s``.

    p(t) = h + s(t/T) (p_d(t) − h) with the septic smoothstep s (s', s'', s''' vanish at both
    ends, so the blend starts at rest with zero jerk and meets p_d with all derivatives), hence
    v = ṡ d + s v_d, a = s̈ d + 2 ṡ v_d + s a_d, j = s⃛ d + 3 s̈ v_d + 3 ṡ a_d + s j_d, d = p_d − h.
    Inputs (3,) [m, m/s, m/s², m/s³; ENU world]; t_s mission time [s] (held at 0 before the
    start); for t >= join_s (or join_s = 0) the formation reference itself.
    """
    if join_s <= 0.0 or t_s >= join_s:
        return tuple(position), tuple(velocity), tuple(acceleration), tuple(jerk)
    s, s1, s2, s3 = septic_smoothstep_at(t_s / join_s)          # clipped: held at 0 before the start
    s1, s2, s3 = s1 / join_s, s2 / join_s ** 2, s3 / join_s ** 3
    d = [position[i] - hover_point[i] for i in range(3)]
    return (tuple(hover_point[i] + s * d[i] for i in range(3)),
            tuple(s1 * d[i] + s * velocity[i] for i in range(3)),
            tuple(s2 * d[i] + 2 * s1 * velocity[i] + s * acceleration[i] for i in range(3)),
            tuple(s3 * d[i] + 3 * s2 * velocity[i] + 3 * s1 * acceleration[i] + s * jerk[i]
                  for i in range(3)))


def stop_reason(state, own_started: bool) -> str | None:
    """"holding" or "landing" for a neighbour that reports so after its mission clock started,
    else None. ``state``: its NeighbourState (or None); before our own start nobody counts as
    stopped (everyone holds while waiting)."""
    if own_started and state is not None and state.sample_time > 0.0 and _bits(state.flags, _STOPPED):
        return "holding" if _bits(state.flags, StatusFlags.HOLD) else "landing"
    return None


def latency_summary(latencies_ms) -> dict:
    """p50 / p99 / max of the setpoint latencies [ms] (NaN when there are none)."""
    values = np.asarray(latencies_ms, dtype=float)
    if values.size == 0:
        return {"count": 0, "p50_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    return {"count": int(values.size), "p50_ms": float(np.percentile(values, 50)),
            "p99_ms": float(np.percentile(values, 99)), "max_ms": float(values.max())}


class Answer(NamedTuple):
    """A control step whose setpoint has left (VehicleFlight.respond), for VehicleFlight.record.
    A NamedTuple: one is built per step, at a quarter of a frozen dataclass' cost."""

    t: float                      # mission time of the sample [s]
    started: bool                 # the mission clock has started
    logged: bool                  # tracking and sent: the step gets a CSV row
    sample: Telemetry             # the sample answered
    p_d: tuple                    # reference position [m; ENU]
    v_d: tuple                    # reference velocity [m/s; ENU]
    out: ControlOutput
    rate_ff: tuple                # body-rate feed-forward sent [rad/s; FLU]
    compute_us: float             # control step wall time [µs]
    latency_ms: float             # sample received -> setpoint sent [ms] (NaN: not sent)
    neighbour_age_max_ms: float   # oldest neighbour sample used [ms] (NaN: none)


class VehicleFlight:
    """One vehicle's flight: phases, the control step, fail-safes, logs (see the module doc).

    ``link`` / ``bus``: its autopilot and neighbour exchange (real, lockstep or fakes).
    ``stop`` is set by signal handlers (or tests) to end the mission early: the vehicle is
    handed to stop_action first. Clocks: ``clock`` [s; monotonic] drives every timeout;
    ``wall_clock`` [s; UNIX epoch] is the fleet-common clock a bus start is agreed on;
    ``stopwatch`` [s] times the control step and the setpoint latency (None: not timed, the log
    columns are NaN, as in the deterministic lockstep simulator); ``step_stopwatch`` [s], if
    given, times the control step alone (``blf-fleet simulate --time-steps``: the latency stays
    untimed). ``autopilot_label`` names the link in messages and in companion_<id>.json
    (``autopilot``: its URL, or the lockstep vehicle offline).
    """

    def __init__(self, mission: Mission, vehicle_id: int, link: AutopilotLink, bus: NeighbourLink, *,
                 log_dir: Path, duration_s: float, stop: threading.Event | None = None,
                 clock: Callable[[], float] = time.monotonic, wall_clock: Callable[[], float] = time.time,
                 stopwatch: Callable[[], float] | None = time.perf_counter,
                 step_stopwatch: Callable[[], float] | None = None,
                 autopilot_label: str = "the autopilot link"):
        self.mission, self.vehicle_id = mission, vehicle_id
        self.log_dir, self.duration_s, self.autopilot_label = Path(log_dir), float(duration_s), autopilot_label
        self.settings = mission.companion
        self.link, self.bus = link, bus
        self.stop = stop or threading.Event()
        self.clock, self.wall_clock, self.stopwatch = clock, wall_clock, stopwatch
        self.step_stopwatch = step_stopwatch or stopwatch
        self.offboard = Offboard(link, clock)
        self.controller = assembly.formation_controller(mission, vehicle_id)
        self.delay = assembly.delay_compensator(mission, vehicle_id)
        """predicts the state over the MAVLink round trip (control/delay.py; None: off)"""
        self._delay_logged_s = -math.inf
        self.hover_thrust = assembly.hover_thrust_map(mission, vehicle_id)
        """the newtons-to-command map learnt in flight (None: the law's u1 / max_thrust_n)"""
        self.exchanges_plans = mission.controller.variant == DMPC
        """the dmpc variant: the step reads the neighbours' plans and this vehicle publishes its own"""
        self.reference = mission.vehicle_reference(vehicle_id)
        self.feasibility = FeasibilityCheck(mission, vehicles=[vehicle_id])
        """this vehicle's feasibility checks, the mission-only part (the reference scan) done here"""
        self.neighbours = set(mission.neighbours(vehicle_id))
        """neighbours whose barrier terms are used (``continue`` drops lost ones)"""
        self.csv = CsvLog(controller_log_path(self.log_dir, vehicle_id), CONTROLLER_COLUMNS)
        self.event_log = FailSoftFile(events_log_path(self.log_dir, vehicle_id), binary=False, flush_interval_s=0.0)
        """events_<id>.jsonl: each event on disk as it happens (a killed companion's story)"""
        self.phase = Phase.PREFLIGHT
        self.phase_since_s = clock()
        self.started_s = clock()
        self.status = FlightStatus.RUNNING
        self.exit_code = EXIT_OK
        self.events: list[dict] = []
        self.latencies_ms: list[float] = []
        self.steps = 0
        self.start_mode = self.settings.start          # 'auto' is resolved in PREFLIGHT
        self.t0_autopilot_s: float | None = None        # mission time zero on the autopilot clock
        self._pending_t0_s: float | None = None         # a start heard, not yet reached
        self.mission_time_s = 0.0                       # of the latest sample
        self.hover_point: tuple | None = None            # join start [m; ENU]
        self.fault: str | None = None                   # an in-flight fault to hold for (its detail)
        self._probe = None
        self._announced_start = False
        self._margin_low = False
        self._fleet_deadline_s = math.inf
        self._prefetched: tuple = (math.nan, None)     # (mission time, reference) sampled ahead
        self._reference_zero: tuple | None = None        # (p_d, v_d) at mission time 0 [m, m/s; ENU]
        self._last_t = math.nan
        self._policy_command = None
        self._stop_command = None                        # the Hold/Land a signal commanded
        self._flags = StatusFlags(0)
        self._connects_seen = 0
        self._neighbours_checked = False   # this iteration's step checked the neighbours (respond)
        self._phase_handlers = {
            Phase.PREFLIGHT: self._preflight, Phase.WAIT_FLEET: self._wait_fleet,
            Phase.ENGAGE: self._engage, Phase.WAIT_START: self._wait_start, Phase.TRACK: self._track,
            Phase.END: self._end, Phase.FAILSAFE: self._failsafe, Phase.HANDED_BACK: self._handed_back,
            Phase.STOPPING: self._stopping,
        }
        self.vehicles_in_process = 1
        """vehicles this process flies (run_several): its CPU is shared among them"""
        self._track_clocks: tuple | None = None         # (wall, CPU, steps) when TRACK began
        self.track_cpu: dict = {}                       # see _measure_track_cpu

    # ---- bookkeeping ---------------------------------------------------------------------------
    def event(self, kind: EventKind, detail: str = "", level: int = logging.INFO) -> None:
        """Record (and log) something that happened; see runlog.make_event."""
        entry = make_event(self.mission_time_s, kind, self.vehicle_id, detail)
        entry["wall_time_s"] = self.wall_clock()
        self.events.append(entry)
        self.event_log.write(json.dumps(entry, default=float) + "\n")
        log.log(level, "%s: %s", kind, detail)

    def enter(self, phase: Phase) -> None:
        if phase is not self.phase:
            log.info("phase: %s -> %s", self.phase.value, phase.value)
            if phase is Phase.TRACK:
                self._track_clocks = (self.clock(), time.process_time(), self.steps)
            elif self.phase is Phase.TRACK:
                self._measure_track_cpu()
            self.phase, self.phase_since_s = phase, self.clock()

    def _measure_track_cpu(self) -> None:
        """What TRACK cost (every thread of the process: control loop, MAVLink, Zenoh; shared
        evenly when the process flies several vehicles): steps, wall [s], this vehicle's share of
        the CPU [s], CPU per step [ms] and CPU cores (CPU s per wall s)."""
        wall0, cpu0, steps0 = self._track_clocks
        wall_s, steps = self.clock() - wall0, self.steps - steps0
        cpu_s = (time.process_time() - cpu0) / self.vehicles_in_process
        self.track_cpu = {"steps": steps, "wall_s": wall_s, "cpu_s": cpu_s,
                          "vehicles_in_process": self.vehicles_in_process,
                          "cpu_per_step_ms": 1e3 * cpu_s / steps if steps else math.nan,
                          "cpu_cores": cpu_s / wall_s if wall_s > 0 else math.nan}
        log.info("TRACK: %d steps in %.1f s, %.3f ms CPU per step (%.2f cores)", steps, wall_s,
                 self.track_cpu["cpu_per_step_ms"], self.track_cpu["cpu_cores"])

    def finish(self, status: FlightStatus, exit_code: int, detail: str = "") -> None:
        """End the run (the loop stops at its next iteration)."""
        if exit_code == EXIT_FAILED and self.phase in PRE_ENGAGE_PHASES:
            exit_code = EXIT_NOT_STARTED        # nothing was armed or commanded: safe to start again
        if self.status is FlightStatus.RUNNING:
            self.status, self.exit_code = status, exit_code
            self.event(EventKind.FINISH, f"{status.value}{': ' + detail if detail else ''}",
                       logging.INFO if exit_code == EXIT_OK else logging.ERROR)
        self.enter(Phase.DONE)

    # ---- the iteration ---------------------------------------------------------------------------
    def begin(self) -> None:
        """Log what is about to fly (call once, before the first iteration)."""
        log.info("vehicle %d of fleet %r: %d neighbour(s) %s, policy %s, start %s, duration %g s, "
                 "logs in %s", self.vehicle_id, self.mission.fleet, len(self.neighbours),
                 sorted(self.neighbours), self.settings.neighbour_loss_policy, self.settings.start,
                 self.duration_s, self.log_dir)

    def run_once(self, timeout_s: float) -> None:
        """One loop iteration: wait up to ``timeout_s`` for telemetry, step on a fresh sample,
        then the phase logic."""
        self.finish_iteration(self.answer_telemetry(timeout_s))

    def answer_telemetry(self, timeout_s: float) -> Answer | None:
        """The first half of an iteration: wait up to ``timeout_s``, answer a fresh sample."""
        sample = self.link.poll(timeout_s)
        return None if sample is None else self.respond(sample)

    def finish_iteration(self, answer: Answer | None) -> None:
        """The second half: record the answered step (if any), then the phase logic."""
        try:
            if answer is not None:
                self.record(answer)
            self.advance()
        finally:
            self._neighbours_checked = False

    def crashed(self, error: BaseException) -> None:
        """The loop raised: record why and hand the vehicle to Hold (one try); close() follows."""
        self.finish(FlightStatus.ABORTED, EXIT_FAILED, f"{type(error).__name__}: {error}")
        if self.offboard.streaming or self.offboard.state is OffboardState.ENGAGED:
            self.link.set_mode(PX4_AUTO, PX4_AUTO_LOITER, "hold (companion crashed)")

    def log_lost(self) -> dict:
        """What this vehicle could not log (a full disk): controller rows, tlog frames, and why."""
        tlog = getattr(self.link, "tlog", None)
        errors = sorted({e for e in (self.csv.error, tlog and tlog.error) if e})
        return {"controller_rows": self.csv.rows_lost, "tlog_frames": tlog.frames_lost if tlog else 0,
                "errors": errors}

    def close(self) -> dict:
        """Close the logs, write companion_<id>.json, close the bus and the link; returns the summary."""
        self.csv.close()
        self.event_log.close()
        summary = {
            "vehicle": self.vehicle_id, "fleet": self.mission.fleet, "autopilot": self.autopilot_label,
            "status": self.status.value,
            "exit_code": self.exit_code, "start": self.start_mode.value, "steps": self.steps,
            "latency": latency_summary(self.latencies_ms), "track_cpu": self.track_cpu,
            "events": self.events,
            "link": self.link.counters.as_dict(), "bus": self.bus.counts(),
            "neighbours_used_at_end": sorted(self.neighbours),
            "log_lost": self.log_lost(),
        }
        if self.hover_thrust is not None:
            summary["hover_thrust"] = self.hover_thrust.summary()
        ekf_origin_summary = getattr(self.link, "ekf_origin_summary", None)   # a MAVLink link with a fleet frame
        ekf_origin = ekf_origin_summary() if ekf_origin_summary is not None else None
        if ekf_origin is not None:
            summary["ekf_origin"] = ekf_origin
        summary["delay_compensation"] = {"setting": self.settings.delay_compensation, "round_trip_ms":
                                         1e3 * self.delay.round_trip_s if self.delay is not None else 0.0}
        if self.exchanges_plans:   # solver outcomes, fallbacks, plans received (dmpc variant)
            summary["dmpc"] = dict(self.controller.counters, plans=self.bus.plan_counts())
        path = self.log_dir / f"companion_{self.vehicle_id}.json"
        try:
            path.write_text(json.dumps(summary, indent=2, default=float) + "\n")
        except OSError as error:           # a full disk: the flight is over, the vehicle handed back
            log.error("cannot write %s (%s); summary: %s", path, error.strerror or error,
                      json.dumps(summary, default=float))
        log.info("latency telemetry -> setpoint: %s; link %s; bus %s", summary["latency"],
                 summary["link"], summary["bus"])
        self.bus.close()
        self.link.close()
        return summary

    # ---- the control step (hot path) ------------------------------------------------------------
    def respond(self, sample) -> Answer | None:
        """The latency path of a step: reference, neighbours, control step, setpoint out.
        Returns what :meth:`record` needs, or None if the step refused its input."""
        started = self.t0_autopilot_s is not None
        t = max(sample.time_s - self.t0_autopilot_s, 0.0) if started else 0.0
        self.mission_time_s = t
        measured = sample
        if self.delay is not None:
            sample, t = self._predict_over_delay(sample, t, started)
        p_d, v_d, a_d, j_d = self._reference_at(t)
        if self.hover_point is not None:
            p_d, v_d, a_d, j_d = join_reference(p_d, v_d, a_d, j_d, self.hover_point, t,
                                                self.settings.join_s)
        if not started:
            self._reference_zero = (p_d, v_d)
        states = self.bus.latest_states()
        if self.phase in (Phase.WAIT_START, Phase.TRACK):
            if self._check_engaged_and_neighbours(states):
                return None                       # the fail-safe has the vehicle: nothing is sent
            self._neighbours_checked = True
        neighbours, age_max_s = [], -math.inf
        received_ages = self.bus.ages()
        timeout_s = self.settings.neighbour_timeout_s
        for j in self.neighbours:
            state = states[j]
            if (state is not None and _bits(state.flags, _ENGAGED) and received_ages[j] <= timeout_s
                    and not self._stale(state, t)):
                if started and state.sample_time <= 0.0 and self._reference_zero is not None:
                    age_s = received_ages[j]
                    e_j, de_j = self._unstarted_neighbour_error(state, age_s, p_d, v_d)
                else:
                    age_s = t - state.sample_time
                    e_j, de_j = predict_neighbour_error(state.error, state.error_rate, age_s)
                neighbours.append((j, e_j, de_j))
                age_max_s = max(age_max_s, age_s)
        plans = {"plans": self.bus.latest_plans()} if self.exchanges_plans else {}
        stopwatch, step_watch = self.stopwatch, self.step_stopwatch
        step_start = step_watch() if step_watch else math.nan
        try:
            out = self.controller.step(t, sample.position_m, sample.velocity_mps, sample.euler_rad,
                                       p_d, v_d, a_d, j_d, neighbours, **plans)
        except ValueError as error:               # non-finite input: never sent to a motor
            if self.phase in FLYING_PHASES and self.fault is None:
                self.fault = f"control step refused its input: {error}"
            return None
        compute_us = (step_watch() - step_start) * 1e6 if step_watch else math.nan
        rate_ff = frames.euler_rates_to_body_rates_tuple(out.euler_d, out.euler_rate_d)
        if self.hover_thrust is not None:
            out = out._replace(thrust_norm=self.hover_thrust.command(out.thrust_n))
        sent = self.offboard.streaming and self.fault is None
        latency_ms = math.nan
        if sent:
            self.link.send_attitude_target(out.euler_d, rate_ff, out.thrust_norm, measured.time_s)
            if self.delay is not None:
                self.delay.sent(measured.time_s + self.delay.downlink_s, out.euler_d, out.thrust_n)
            if stopwatch:
                latency_ms = (stopwatch() - measured.received_s) * 1e3
                self.latencies_ms.append(latency_ms)
        self.steps += 1
        return Answer(t, started, self.phase is Phase.TRACK and sent, sample, p_d, v_d, out, rate_ff,
                      compute_us, latency_ms, age_max_s * 1e3 if neighbours else math.nan)

    def _unstarted_neighbour_error(self, state, age_s: float, p_d, v_d) -> tuple:
        """(e_j, ė_j) at our mission time of a neighbour that has not heard the start yet (its
        release arrived later than ours, e.g. over a lossy link): its records are stamped 0 and
        its error is against its reference at t = 0, but measured just now (``age_s`` [s]: since
        the record arrived). Carried to our reference time by our own reference's motion since
        t = 0 (the formation moves every reference alike; a join's blends differ by s(t)·(offsets),
        negligible this early), then over ``age_s`` at constant ė (predict_neighbour_error).
        Carrying the held stamp instead would add ė·t, growing with the skew."""
        p_0, v_0 = self._reference_zero
        error = tuple(state.error[k] - (p_d[k] - p_0[k]) for k in range(3))
        error_rate = tuple(state.error_rate[k] - (v_d[k] - v_0[k]) for k in range(3))
        return predict_neighbour_error(error, error_rate, age_s)

    def _predict_over_delay(self, sample: Telemetry, t: float, started: bool) -> tuple[Telemetry, float]:
        """The sample carried forward to when this step's setpoint will act (control/delay.py), and
        its mission time (held at 0 before the start). The round trip is the link's measurement
        (``round_trip_s``: TIMESYNC on MAVLink, the transit of the last sample and setpoint in
        lockstep; None: not measured yet); the estimate is logged every 10 s."""
        delay = self.delay
        measured = self.link.round_trip_s
        if measured is not None:
            delay.observe_round_trip(measured)
        if sample.received_s - self._delay_logged_s >= 10.0:
            self._delay_logged_s = sample.received_s
            source = ("fixed (companion.delay_compensation)" if delay.fixed_delay_s is not None
                      else "measured by the link" if measured is not None else "not measured yet")
            log.info("delay compensation: round trip %.1f ms (%s)", 1e3 * delay.round_trip_s, source)
        t_pred, p, v, eta = delay.predict(sample.time_s, sample.position_m, sample.velocity_mps, sample.euler_rad)
        ahead = t_pred - sample.time_s
        return (Telemetry(t_pred, p, v, eta, sample.received_s), t + ahead if started else t)

    def record(self, answer: Answer) -> None:
        """The rest of a step, off the latency path: our state on the bus, the log row, the
        barrier watch, the next reference."""
        a, out, sample = answer, answer.out, answer.sample
        flags = self._flags if out.breach is None else self._flags | StatusFlags.BREACH
        if self.phase is not Phase.PREFLIGHT:     # heard by the fleet once its own checks passed
            self.bus.publish(a.t if a.started else 0.0, sample.position_m, sample.velocity_mps, out.error,
                             out.error_rate, flags)
        if self.exchanges_plans:
            self.bus.publish_plan(self.controller.plan_record(a.t if a.started else 0.0))
        if a.logged:
            self.csv.write(controller_row(a.t, sample.position_m, sample.velocity_mps, sample.euler_rad,
                                          a.p_d, a.v_d, out, a.rate_ff, a.compute_us, a.latency_ms,
                                          a.neighbour_age_max_ms))
            self._watch_barriers(out)
        if self.hover_thrust is not None:
            if a.logged:
                self.hover_thrust.observe(sample.time_s, sample.velocity_mps[2], sample.euler_rad, out.thrust_norm)
            else:
                self.hover_thrust.interrupt()
        self._prefetch_reference(a.t)

    def _reference_at(self, t: float) -> tuple:
        """The formation reference (p, v, a, j) at mission time ``t`` (prefetched if predicted)."""
        cached_t, cached = self._prefetched
        if abs(cached_t - t) < PREFETCH_MATCH_S:
            return cached
        return self._sample_reference(t)

    def _sample_reference(self, t: float) -> tuple:
        return self.reference.sample_one(t)

    def _prefetch_reference(self, t: float) -> None:
        """After the setpoint has left, sample the reference at the next telemetry time predicted
        from the last interval (keeps the reference's cost off the latency path)."""
        t_next = t + max(t - self._last_t, 0.0) if math.isfinite(self._last_t) else t
        self._last_t = t
        if not abs(self._prefetched[0] - t_next) < PREFETCH_MATCH_S:   # (NaN: nothing cached)
            self._prefetched = (t_next, self._sample_reference(t_next))

    def _watch_barriers(self, out: ControlOutput) -> None:
        if out.breach is not None and self.fault is None:
            self.fault = str(out.breach)
            self.event(EventKind.BREACH, self.fault, logging.ERROR)
        low = out.margin_min < self.settings.margin_warning
        if low and not self._margin_low:
            self.event(EventKind.MARGIN_WARNING, f"barrier margin {out.margin_min:.3f} below "
                       f"{self.settings.margin_warning:g}", logging.WARNING)
        self._margin_low = low

    # ---- phases ------------------------------------------------------------------------------
    def advance(self) -> None:
        """Phase logic, run every loop iteration (after the sample, off the latency path)."""
        now = self.clock()
        link = self.link
        self.offboard.update()
        if link.connects > max(self._connects_seen, 1):
            self.event(EventKind.LINK_RESTORED, f"autopilot heartbeat back in phase {self.phase.value}")
            self._confirm_hold_when_heard()
        self._connects_seen = link.connects
        if self.stop.is_set() and self.phase not in (Phase.STOPPING, Phase.DONE):
            self._on_stop()
        if not link.connected and link.connects and self.phase in (
                *FLYING_PHASES, Phase.END, Phase.FAILSAFE) and self.status is FlightStatus.RUNNING:
            self._on_link_lost()
        if self.fault is not None and self.phase in FLYING_PHASES:
            self._fault_now(HandBack.HOLD, self.fault)
        handler = self._phase_handlers.get(self.phase)
        if handler is not None:
            handler(now)
        if (self.settings.join_s > 0 and self.hover_point is None and self.offboard.streaming
                and link.latest is not None):
            self.hover_point = link.latest.position_m    # the join starts where we hover
            log.info("hover point for the join: %s m", [round(x, 3) for x in self.hover_point])

    def _preflight(self, now: float) -> None:
        link = self.link
        if not link.connected:
            if now - self.started_s > self.settings.connect_timeout_s:
                self.finish(FlightStatus.ABORTED, EXIT_FAILED, f"no HEARTBEAT from system {link.target_system} "
                            f"on {self.autopilot_label} within {self.settings.connect_timeout_s:g} s")
            elif self.settings.link_loss is LinkLoss.EXIT and link.connects:
                self.finish(FlightStatus.ABORTED, EXIT_FAILED, "autopilot link lost before the flight")
            return
        if self.start_mode is StartMode.AUTO:
            if self._probe is None:
                self._probe = link.request_message(mavlink.MAVLINK_MSG_ID_NAMED_VALUE_INT,
                                                   "ask whether the autopilot announces a release")
            if not self._probe.done:
                return
            if (self._probe.result is CommandResult.TIMEOUT and link.release_ms is None
                    and now - self.started_s <= self.settings.connect_timeout_s):
                self._probe = None       # no answer is no "no" (a lossy link): ask again
                return
            # sim_plant answers TEMPORARILY_REJECTED before its release, and the REL_MS itself
            # after it; any other autopilot needs the fleet's start on the bus.
            announces = (self._probe.mav_result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                         or link.release_ms is not None)
            self.start_mode = StartMode.PLANT if announces else StartMode.BUS
            log.info("start: %s (%s)", self.start_mode, "the autopilot announces its release (REL_MS)"
                     if self.start_mode is StartMode.PLANT else "agreed on the Zenoh bus")
        if link.latest is None:
            # A link with a fleet frame (link.Link) emits no sample until the autopilot's EKF origin is known.
            if getattr(link, "awaiting_origin", False) and now - self.started_s > self.settings.connect_timeout_s:
                self.finish(FlightStatus.REFUSED, EXIT_BAD_INPUT, "the autopilot's EKF origin is unknown (no "
                            f"GPS_GLOBAL_ORIGIN or HOME_POSITION within {self.settings.connect_timeout_s:g} s): its "
                            "positions cannot be put in the fleet frame (frame.origin), refusing to start")
            return
        if self._log_refused() or self._precondition_refused({self.vehicle_id: link.latest.position_m}):
            return
        self._fleet_deadline_s = now + self.settings.fleet_timeout_s
        self.enter(Phase.WAIT_FLEET)

    def _log_refused(self) -> bool:
        """Refuse to fly, before commanding anything, when this vehicle's logs cannot be written
        (companion.require_log, as PX4's COM_ARM_SDCARD): the controller CSV (its header was
        flushed on open) and the tlog (the frames heard so far are flushed now). True when refused."""
        tlog = getattr(self.link, "tlog", None)
        if tlog is not None:
            tlog.flush()
        unwritable = [f"{w.path.name} ({w.error})" for w in (self.csv, tlog) if w is not None and w.error]
        if not unwritable:
            return False
        if not self.settings.require_log:
            log.warning("flying without a log (companion.require_log false): cannot write %s", ", ".join(unwritable))
            return False
        self.finish(FlightStatus.REFUSED, EXIT_FAILED, f"cannot write {', '.join(unwritable)}: refusing to fly "
                    "without a log (companion.require_log: false flies anyway, counting what is lost)")
        return True

    def _precondition_refused(self, positions: dict) -> bool:
        """Refuse to start when the barrier precondition fails at mission time 0 (no join)."""
        if self.settings.join_s > 0:
            return False    # the join starts every error at zero
        problems = check_barrier_precondition(self.mission, positions, 0.0)
        if problems:
            self.finish(FlightStatus.REFUSED, EXIT_BAD_INPUT,
                        "barrier precondition violated, refusing to start: " + "; ".join(problems))
        return bool(problems)

    def _infeasible(self) -> bool:
        """The barriers' feasibility against the vehicle's limits (control.feasibility) from the
        real states of this vehicle and its neighbours: warnings are logged, a certain breach
        refuses the flight. True when refused."""
        states = {self.vehicle_id: (self.link.latest.position_m, self.link.latest.velocity_mps)}
        states.update({j: (s.position, s.velocity) for j in self.neighbours if (s := self.bus.latest(j))})
        report = self.feasibility.report(states)
        for line in report.lines():
            log.warning("feasibility: %s", line)
        if report.level == "refuse":
            self.finish(FlightStatus.REFUSED, EXIT_BAD_INPUT, "infeasible, a barrier breach is certain, refusing "
                        "to start: " + "; ".join(line for line in report.lines() if line.startswith("refuse")))
            return True
        return False

    def _wait_fleet(self, now: float) -> None:
        if not self.link.connected:
            if self.settings.link_loss is LinkLoss.EXIT:
                self.finish(FlightStatus.ABORTED, EXIT_FAILED, "autopilot link lost before the flight")
            return
        if now > self._fleet_deadline_s:
            missing = [j for j in sorted(self.neighbours) if not (self.bus.alive(j) and self.bus.latest(j))]
            self.finish(FlightStatus.ABORTED, EXIT_FAILED, f"fleet not ready within {self.settings.fleet_timeout_s:g} s "
                        f"(waiting for vehicles {missing})")
            return
        if not self.bus.neighbours_ready():
            return
        positions = {self.vehicle_id: self.link.latest.position_m}
        positions.update({j: self.bus.latest(j).position for j in self.neighbours})
        if self._precondition_refused(positions) or self._infeasible():
            return
        self.event(EventKind.FLEET_READY, f"neighbours {sorted(self.neighbours)} alive")
        self.offboard.engage(self.settings.takeoff_altitude_m)
        self.enter(Phase.ENGAGE)

    def _engage(self, now: float) -> None:
        state = self.offboard.state
        if state is OffboardState.FAILED:
            self.finish(FlightStatus.ABORTED, EXIT_FAILED, f"could not engage OFFBOARD: {self.offboard.failure}")
        elif state is OffboardState.ENGAGED:
            self._flags = StatusFlags.HOLD          # engaged, waiting for the start
            self.enter(Phase.WAIT_START)
        elif now > self._fleet_deadline_s:
            self._fault_now(HandBack.HOLD, f"not engaged within fleet_timeout_s = {self.settings.fleet_timeout_s:g} s")

    def _wait_start(self, now: float) -> None:
        if self._check_engaged_and_neighbours():
            return
        if self._pending_t0_s is not None:
            if self.link.latest.time_s >= self._pending_t0_s:
                self._start(self._pending_t0_s)
        elif self.start_mode is StartMode.PLANT:
            if self.link.release_ms is not None:
                self._pending_t0_s = self.link.release_ms / 1000.0
                log.info("start: the autopilot released the fleet (REL_MS = %d)", self.link.release_ms)
        else:
            start = self.bus.wait_for_start(0.0)
            if start is not None:
                # Wall clocks are common (NTP/GPS); autopilot clocks need not be.
                self._pending_t0_s = self.link.latest.time_s + (start.wall_t0_s - self.wall_clock())
                log.info("start: fleet start from vehicle %d, %.3f s from now", start.sender_id,
                         start.wall_t0_s - self.wall_clock())
            elif self._is_start_leader() and not self._announced_start and self._fleet_waiting():
                delay = self.settings.start_delay_s
                self.bus.publish_start(self.link.latest.time_s + delay, self.wall_clock() + delay)
                self._announced_start = True
                log.info("announced the fleet start, %g s from now", delay)
        if self.phase is Phase.WAIT_START and now > self._fleet_deadline_s:
            self._fault_now(HandBack.HOLD, f"no mission start within fleet_timeout_s = "
                            f"{self.settings.fleet_timeout_s:g} s")

    def _is_start_leader(self) -> bool:
        return self.vehicle_id == min(self.mission.vehicle_ids)

    def _fleet_waiting(self) -> bool:
        """Every neighbour is engaged and waiting (publishes HOLD before its start)."""
        states = self.bus.latest_states()
        return all((s := states[j]) is not None and s.flags & StatusFlags.HOLD for j in self.neighbours)

    def _start(self, t0_autopilot_s: float) -> None:
        self.t0_autopilot_s = t0_autopilot_s
        if self.hover_point is not None:
            self.hover_point = self.link.latest.position_m   # errors start at zero (join)
        self._flags = StatusFlags.TRACKING
        self.event(EventKind.START, f"mission time zero at autopilot time {t0_autopilot_s:.3f} s "
                   f"({self.start_mode} start)")
        self.enter(Phase.TRACK)

    def _track(self, now: float) -> None:
        if self._check_engaged_and_neighbours():
            return
        if self.mission_time_s >= self.duration_s:
            self.event(EventKind.END, f"mission time {self.mission_time_s:.2f} s reached; {self.settings.end_action}")
            self._hand_back(self.settings.end_action)
            self.enter(Phase.END)

    def _stale(self, state, t: float) -> bool:
        """A started neighbour's sample whose mission time lags ours by more than the timeout."""
        return (self.t0_autopilot_s is not None and state.sample_time > 0.0
                and t - state.sample_time > self.settings.neighbour_timeout_s)

    def _check_engaged_and_neighbours(self, states: dict | None = None) -> bool:
        """In WAIT_START / TRACK: the autopilot still in OFFBOARD, every used neighbour alive,
        fresh and plausible (``states``: the bus' latest, if just read). Applies the loss policy;
        True when the phase changed. The neighbours are read and judged once per iteration: after
        the step's own check (respond), the phase logic of the same iteration only re-checks the
        autopilot (a loss since then is found before the next step, which checks again)."""
        if self.offboard.state is OffboardState.FAILED:
            self.event(EventKind.FAILSAFE, f"autopilot took the vehicle back: {self.offboard.failure}", logging.ERROR)
            self.status, self.exit_code = FlightStatus.FAILSAFE, EXIT_FAILED
            self._flags = StatusFlags.HOLD
            self.enter(Phase.HANDED_BACK)
            return True
        if self.mission_time_s >= self.duration_s - END_GRACE_S:
            return False    # neighbours ending first (they hold, then exit) are not losses
        if self._neighbours_checked:
            return False    # judged on this iteration's reading already, before its step
        states = self.bus.latest_states() if states is None else states
        # Per used neighbour, the first that applies: the bus' loss, a stop, a stale sample.
        bus_lost, own_started, t = self.bus.lost(), self.t0_autopilot_s is not None, self.mission_time_s
        lost = None
        for j in self.neighbours:
            reason = bus_lost.get(j)
            if reason is not None:
                reason = reason.value
            else:
                state = states[j]
                if state is None:
                    continue
                reason = stop_reason(state, own_started)
                if reason is None:
                    if not self._stale(state, t):
                        continue
                    reason = f"stale: its sample is {1e3 * (t - state.sample_time):.0f} ms behind our mission time"
            if lost is None:
                lost = {}
            lost[j] = reason
        if lost is None:
            return False
        detail = ", ".join(f"vehicle {j} ({reason})" for j, reason in sorted(lost.items()))
        self.event(EventKind.NEIGHBOUR_LOST, detail, logging.WARNING)
        policy = self.settings.neighbour_loss_policy
        if policy is LossPolicy.CONTINUE:
            self.neighbours -= set(lost)
            self.event(EventKind.POLICY, f"continue: flying on WITHOUT the barrier terms of {detail}; the "
                       f"safe sets toward them are no longer enforced", logging.WARNING)
            return False
        self._fault_now(HandBack(policy.value), f"neighbour lost: {detail}")
        return True

    def _hand_back(self, action: HandBack):
        """Give the vehicle to the autopilot's Hold or Land, and say so on the bus; returns the command."""
        self._flags = StatusFlags.LANDING if action is HandBack.LAND else StatusFlags.HOLD
        return (self.offboard.land if action is HandBack.LAND else self.offboard.hold)()

    def _fault_now(self, action: HandBack, detail: str) -> None:
        """A fault in flight: hand the vehicle to ``action``."""
        self.event(EventKind.FAILSAFE, f"{detail} -> {action}", logging.ERROR)
        self.status, self.exit_code = FlightStatus.FAILSAFE, EXIT_FAILED
        self._policy_command = self._hand_back(action)
        self.enter(Phase.FAILSAFE)

    def _failsafe(self, now: float) -> None:
        command = self._policy_command
        shown = command is not None and self.offboard.confirmed_without_ack(command)   # its ACK lost or not yet in
        if command is not None and (shown or (command.done and not self.offboard.awaiting_heartbeat(command))):
            if shown:
                self.event(EventKind.FAILSAFE_ACK, f"{command.label} accepted (no COMMAND_ACK: shown by HEARTBEAT)")
            else:
                self.event(EventKind.FAILSAFE_ACK, f"{command.label} {command.result.value}",
                           logging.INFO if command.accepted else logging.ERROR)
            self._policy_command = command = None
        if self.offboard.handed_back or (self.offboard.state in (OffboardState.FAILED, OffboardState.LANDING)
                                         and command is None):
            self.enter(Phase.HANDED_BACK)

    def _handed_back(self, now: float) -> None:
        # Before mission time zero there is no mission to wait out: a confirmed Hold/Land ends the
        # flight (the autopilot keeps the vehicle), an unconfirmed one a mission's duration after
        # the hand-back (instead of never); after it, the flight ends with the mission.
        if self.t0_autopilot_s is None:
            ended = self.offboard.handed_back or now - self.phase_since_s >= self.duration_s
        else:
            ended = self.mission_time_s >= self.duration_s
        if ended:
            self.finish(self.status if self.status is not FlightStatus.RUNNING else FlightStatus.FAILSAFE, EXIT_FAILED)

    def _end(self, now: float) -> None:
        state = self.offboard.state
        if state in (OffboardState.HELD, OffboardState.LANDED):
            self.finish(FlightStatus.COMPLETED, EXIT_OK, f"vehicle {state.value}")
        elif state is OffboardState.FAILED:
            self.finish(FlightStatus.ABORTED, EXIT_FAILED, f"end action failed: {self.offboard.failure}")
        elif state is OffboardState.LANDING and now - self.phase_since_s > self.settings.land_timeout_s:
            self.finish(FlightStatus.ABORTED, EXIT_FAILED, f"not landed within land_timeout_s = "
                        f"{self.settings.land_timeout_s:g} s")

    # ---- signals and link loss -----------------------------------------------------------------
    def _on_stop(self) -> None:
        flying = self.offboard.streaming or self.offboard.state is OffboardState.ENGAGED
        if self.phase in FLYING_PHASES and flying:
            action = self.settings.stop_action
            self.event(EventKind.STOP, f"signal: {action}")
            # Its flags stay: the fleet stops together, and a neighbour seen holding first would
            # turn the others' clean stop into a fail-safe.
            self._stop_command = (self.offboard.land if action is HandBack.LAND else self.offboard.hold)()
            self.enter(Phase.STOPPING)
        else:
            self.event(EventKind.STOP, f"signal in phase {self.phase.value}")
            self._state_uncommanded()
            self._finish_stopped()

    def _state_uncommanded(self) -> None:
        """A stop before this companion commanded anything: the vehicle is where its autopilot
        keeps it; the last HEARTBEAT says whether that is a Hold or the ground (STOP_ACK)."""
        status = self.link.status
        if not status.heartbeats:
            return
        if not status.armed:
            self.event(EventKind.STOP_ACK, "disarmed confirmed (never commanded)")
        elif status.in_mode(PX4_AUTO, PX4_AUTO_LOITER):
            self.event(EventKind.STOP_ACK, "hold confirmed (never commanded: the autopilot's own)")
        else:
            self.event(EventKind.STOP_ACK, f"never commanded: the autopilot flies {status.mode_name}", logging.WARNING)

    def _stopping(self, now: float) -> None:
        """Wait (up to STOP_TIMEOUT_S) for a HEARTBEAT to confirm the stop's Hold (AUTO.LOITER) or
        Land (AUTO.LAND, or disarmed), then end with a STOP_ACK event saying which it was."""
        command, state, status = self._stop_command, self.offboard.state, self.link.status
        landing = state is OffboardState.LANDING and command.accepted and (
            status.in_mode(PX4_AUTO, PX4_AUTO_LAND) or not status.armed)
        if self.offboard.handed_back or landing:
            self.event(EventKind.STOP_ACK, f"{command.label} confirmed")
        elif state is OffboardState.FAILED:
            self.event(EventKind.STOP_ACK, f"{command.label} failed: {self.offboard.failure}", logging.ERROR)
        elif now - self.phase_since_s > STOP_TIMEOUT_S:
            answer = command.result.value if command.done else "no COMMAND_ACK"
            self.event(EventKind.STOP_ACK, f"{command.label} not confirmed within {STOP_TIMEOUT_S:g} s ({answer})",
                       logging.ERROR)
        else:
            return
        self._finish_stopped()

    def _finish_stopped(self) -> None:
        if self.status is FlightStatus.RUNNING:
            self.finish(FlightStatus.STOPPED, EXIT_OK)
        else:
            self.enter(Phase.DONE)

    def _confirm_hold_when_heard(self) -> None:
        """The autopilot is heard again after a fail-safe it could not confirm (the link was silent,
        the Hold timed out or was never sent): command the Hold again so that it is confirmed, unless
        the vehicle is disarmed (a restarted autopilot) or its own fail-safe is landing it."""
        status = self.link.status
        if (self.phase is Phase.HANDED_BACK and self.status is FlightStatus.FAILSAFE and not self.offboard.handed_back
                and status.armed and (status.main_mode, status.sub_mode) != (PX4_AUTO, PX4_AUTO_LAND)):
            self.event(EventKind.FAILSAFE, "autopilot heard again: Hold commanded to confirm it", logging.WARNING)
            self._policy_command = self._hand_back(HandBack.HOLD)
            self.enter(Phase.FAILSAFE)

    def _on_link_lost(self) -> None:
        self.offboard.streaming = False
        self.event(EventKind.LINK_LOST, f"autopilot silent for {self.settings.link_timeout_s:g} s in phase "
                   f"{self.phase.value}: setpoint stream stopped", logging.ERROR)
        if self.settings.link_loss is LinkLoss.EXIT:
            self.finish(FlightStatus.ABORTED, EXIT_FAILED, "autopilot link lost")
            return
        self.status, self.exit_code = FlightStatus.FAILSAFE, EXIT_FAILED
        self._flags = StatusFlags.HOLD
        log.info("waiting for the autopilot's heartbeat; its own fail-safe has the vehicle")
        self.enter(Phase.HANDED_BACK)


# ---- logging: which vehicle a record is about -------------------------------------------------

_SERVING: contextvars.ContextVar[int | None] = contextvars.ContextVar("serving", default=None)


class serving:  # noqa: N801 - used as a function: ``with serving(vehicle_id):``
    """Tag this thread's log records with ``vehicle_id`` while the block runs (a process or a
    simulator flying several). A plain context manager, not a generator: it wraps every step of
    every vehicle a process flies (a third of the generator's cost)."""

    __slots__ = ("vehicle_id", "_token")

    def __init__(self, vehicle_id: int):
        self.vehicle_id = vehicle_id

    def __enter__(self) -> None:
        self._token = _SERVING.set(self.vehicle_id)

    def __exit__(self, *_exc) -> None:
        _SERVING.reset(self._token)


class VehicleTag(logging.Filter):
    """Stamps ``record.vehicle`` (the vehicle being served, else ``default``); with ``only``,
    passes only that vehicle's records."""

    def __init__(self, default, only: int | None = None):
        super().__init__()
        self.default, self.only = default, only

    def filter(self, record: logging.LogRecord) -> bool:
        serving_id = _SERVING.get()
        record.vehicle = self.default if serving_id is None else serving_id
        return self.only is None or serving_id == self.only
