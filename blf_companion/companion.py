"""``blf-companion``: the per-vehicle process that flies one quadcopter of the formation.

    blf-companion --config MISSION.yaml --vehicle ID [--autopilot-url URL] [--log-dir DIR] ...

(``--vehicle`` repeated flies several vehicles from one process, each exactly as it would fly
alone: see :func:`run_several`; meant for SITL fleets too large for a process per vehicle.)

It reads its autopilot over MAVLink (:mod:`blf_companion.link`), trades state with its graph
neighbours over Zenoh (:mod:`blf_companion.bus`), runs the control core's per-vehicle step
(:class:`blf_companion.control.formation.FormationController`, Theorems 1 and 2 of the paper)
and streams SET_ATTITUDE_TARGET. The same process flies sim_plant or a real PX4: only the
autopilot URL changes.

Phases (one at a time, logged at INFO):

    PREFLIGHT   first HEARTBEAT, telemetry streams, first sample; the barrier precondition
                (|e(0)| < Omega) checked against the vehicle's real state
    WAIT_FLEET  every graph neighbour alive (liveliness token) and publishing; the pair
                precondition checked with their real positions
    ENGAGE      stream setpoints, arm, optional takeoff, OFFBOARD (link.Offboard)
    WAIT_START  mission time zero: the autopilot's release (sim_plant REL_MS) or the fleet's
                start on blf/<fleet>/mission/start (announced by the lowest vehicle id)
    TRACK       the formation law, reference optionally blended in from the hover point over
                join_s, until duration_s
    END         end_action: land (then the disarm) or hold
    FAILSAFE    a fault (breach, lost neighbour, non-finite input): Hold or Land commanded
    HANDED_BACK the autopilot flies by itself; the companion keeps publishing and logging
                until mission end or a signal
    DONE

Control loop: event-driven, one step per fresh telemetry sample (ATTITUDE + LOCAL_POSITION_NED), so a faster plant speeds the fleet up. Mission time is the autopilot's clock
minus the agreed time zero; before the start it is held at 0. Each step: reference → neighbour
errors carried to our sample time (predict_neighbour_error) → control step → SET_ATTITUDE_TARGET
(thrust normalised by max_thrust_n, attitude as an NED/FRD quaternion, body-rate feed-forward
from the attitude reference's derivative) → our state on the bus → one CSV row. The latency
from the telemetry datagram's arrival to the setpoint's send is logged for every setpoint.

Neighbour samples: a neighbour whose samples stop for neighbour_timeout_s, whose liveliness
token disappears, or that reports HOLD/LANDING after its mission clock started, is lost (except
in the mission's last END_GRACE_S, when neighbours that end first hold and exit); the policy is
``hold``, ``land`` or ``continue`` (its barrier terms are dropped, loudly).

Run folder (``log_dir``): controller_<id>.csv (runlog.CONTROLLER_COLUMNS), mavlink_<id>.tlog,
companion_<id>.log (the INFO log) and companion_<id>.json (status, events, counters, latency).

Exit status: 0 mission completed or stopped by a signal, 1 the mission failed (fail-safe,
timeout, link lost), 2 bad input (mission file, vehicle id, key, barrier precondition).
"""
from __future__ import annotations

import argparse
import contextlib
import contextvars
import enum
import functools
import gc
import json
import logging
import math
import os
import selectors
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import zenoh
from pymavlink.dialects.v20 import common as mavlink

from . import assembly, frames
from .bus import BusConfig, NeighbourBus, StatusFlags, build_zenoh_config
from .control.formation import ControlOutput, predict_neighbour_error
from .link import COMPANION_COMPONENT, PX4_AUTO, PX4_AUTO_LOITER, Link, Offboard, OffboardState, Telemetry
from .mission import Mission, MissionError, check_barrier_precondition, load_mission
from .runlog import CONTROLLER_COLUMNS, CsvLog, controller_log_path, controller_row, make_event
from .signing import SigningKeyError, load_signing_key
from .trajectory import septic_smoothstep

log = logging.getLogger("blf_companion.companion")

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
LOOP_PERIOD_S = 0.02          # the loop wakes at least this often without telemetry [s]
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


FLYING_PHASES = (Phase.ENGAGE, Phase.WAIT_START, Phase.TRACK)
"""phases in which the companion may be streaming setpoints"""
_STOPPED = StatusFlags.HOLD | StatusFlags.LANDING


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
    s, s1, s2, s3 = septic_smoothstep(np.array([max(t_s, 0.0) / join_s]))[:, 0]
    s1, s2, s3 = s1 / join_s, s2 / join_s ** 2, s3 / join_s ** 3
    d = [position[i] - hover_point[i] for i in range(3)]
    return (tuple(hover_point[i] + s * d[i] for i in range(3)),
            tuple(s1 * d[i] + s * velocity[i] for i in range(3)),
            tuple(s2 * d[i] + 2 * s1 * velocity[i] + s * acceleration[i] for i in range(3)),
            tuple(s3 * d[i] + 3 * s2 * velocity[i] + 3 * s1 * acceleration[i] + s * jerk[i]
                  for i in range(3)))


def stopped_neighbours(latest: dict, own_started: bool) -> dict[int, str]:
    """Neighbours that report holding or landing after their mission clock started.

    ``latest``: id -> NeighbourState (or None). Before our own start nobody counts as stopped
    (everyone holds while waiting). Returns id -> reason.
    """
    if not own_started:
        return {}
    out = {}
    for vehicle_id, state in latest.items():
        if state is not None and state.sample_time > 0.0 and state.flags & _STOPPED:
            out[vehicle_id] = "holding" if state.flags & StatusFlags.HOLD else "landing"
    return out


def latency_summary(latencies_ms) -> dict:
    """p50 / p99 / max of the setpoint latencies [ms] (NaN when there are none)."""
    values = np.asarray(latencies_ms, dtype=float)
    if values.size == 0:
        return {"count": 0, "p50_ms": math.nan, "p99_ms": math.nan, "max_ms": math.nan}
    return {"count": int(values.size), "p50_ms": float(np.percentile(values, 50)),
            "p99_ms": float(np.percentile(values, 99)), "max_ms": float(values.max())}


# ---------------------------------------------------------------------------------------------
# Options: the mission's settings for this vehicle, with the command line's overrides
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Options:
    """Everything :func:`run` needs besides the mission (resolved from it and the flags)."""

    autopilot_url: str
    """pymavlink connection string"""
    bus: BusConfig
    """zenoh session settings"""
    log_dir: Path
    """run folder"""
    duration_s: float
    """mission length [s] (mission time at which end_action runs)"""
    signing_key: bytes | None = None
    """MAVLink 2 signing key, None: unsigned"""


def resolve_options(mission: Mission, vehicle_id: int, *, autopilot_url: str | None = None,
                    zenoh_listen=None, zenoh_connect=None, zenoh_config: str | None = None,
                    zenoh_mode: str | None = None, log_dir: str | Path | None = None, duration_s: float | None = None,
                    signing_key_file: str | None = None, environ=None) -> Options:
    """Options from the mission file, overridden where an argument is given.

    Raises KeyError for an unknown vehicle, SigningKeyError for a bad key.
    """
    vehicle = mission.vehicle(vehicle_id)
    zenoh = vehicle.zenoh
    config_file = zenoh_config if zenoh_config is not None else zenoh.config_file
    bus = BusConfig(listen=tuple(zenoh_listen if zenoh_listen else zenoh.listen),
                    connect=tuple(zenoh_connect if zenoh_connect else zenoh.connect),
                    multicast_scouting=None if config_file else False,
                    zenoh_config_file=config_file, mode=zenoh_mode or zenoh.mode)
    key = load_signing_key(signing_key_file or vehicle.signing_key_file,
                           os.environ if environ is None else environ)
    return Options(
        autopilot_url=autopilot_url or vehicle.autopilot_url,
        bus=bus,
        log_dir=Path(log_dir or mission.companion.log_dir or Path("runs") / mission.fleet),
        duration_s=mission.duration_s if duration_s is None else float(duration_s),
        signing_key=key)


def default_link(mission: Mission, vehicle_id: int, options: Options) -> Link:
    """The MAVLink link of ``vehicle_id``: telemetry at the control rate, tlog in the run folder."""
    vehicle = mission.vehicle(vehicle_id)
    interval_us = 1e6 / mission.rates.control_hz
    return Link(options.autopilot_url, vehicle.mavlink_system_id,
                source_system=vehicle.mavlink_system_id, source_component=COMPANION_COMPONENT,
                signing_key=options.signing_key, tlog_path=options.log_dir / f"mavlink_{vehicle_id}.tlog",
                silence_timeout_s=mission.companion.link_timeout_s,
                # ATTITUDE rather than ATTITUDE_QUATERNION: its conversion is the cheaper one.
                stream_intervals_us={mavlink.MAVLINK_MSG_ID_ATTITUDE: interval_us,
                                     mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: interval_us,
                                     mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: -1})


def default_bus(mission: Mission, vehicle_id: int, options: Options, session=None) -> NeighbourBus:
    """The zenoh neighbour bus of ``vehicle_id`` (on its own session, or on ``session``)."""
    return NeighbourBus(options.bus, mission.fleet, vehicle_id, mission.neighbours(vehicle_id),
                        neighbour_timeout_s=mission.companion.neighbour_timeout_s, session=session)


# ---------------------------------------------------------------------------------------------
# The process
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Answer:
    """A control step whose setpoint has left (Companion.respond), for Companion.record."""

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


class Companion:
    """One vehicle's companion: phases, the event-driven control loop, fail-safes, logs.

    Build it, call :meth:`run` (returns the exit status). ``stop`` is set by signal handlers
    (or tests) to end the mission early: the vehicle is handed to stop_action first.
    """

    def __init__(self, mission: Mission, vehicle_id: int, options: Options, link: Link,
                 bus: NeighbourBus, stop: threading.Event | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.mission, self.vehicle_id, self.options = mission, vehicle_id, options
        self.settings = mission.companion
        self.link, self.bus = link, bus
        self.stop = stop or threading.Event()
        self.clock = clock
        self.offboard = Offboard(link, clock)
        self.controller = assembly.formation_controller(mission, vehicle_id)
        self.reference = mission.vehicle_reference(vehicle_id)
        self.neighbours = set(mission.neighbours(vehicle_id))
        """neighbours whose barrier terms are used (``continue`` drops lost ones)"""
        self.csv = CsvLog(controller_log_path(options.log_dir, vehicle_id), CONTROLLER_COLUMNS)
        self.phase = Phase.PREFLIGHT
        self.phase_since_s = clock()
        self.started_s = clock()
        self.status = "running"
        self.exit_code = EXIT_OK
        self.events: list[dict] = []
        self.latencies_ms: list[float] = []
        self.steps = 0
        self.start_mode = self.settings.start          # 'auto' is resolved in PREFLIGHT
        self.t0_autopilot_s: float | None = None        # mission time zero on the autopilot clock
        self._pending_t0_s: float | None = None         # a start heard, not yet reached
        self.mission_time_s = 0.0                       # of the latest sample
        self.hover_point: tuple | None = None            # join start [m; ENU]
        self.fault: tuple[str, str] | None = None       # (kind, detail) to act on
        self._probe = None
        self._announced_start = False
        self._margin_low = False
        self._fleet_deadline_s = math.inf
        self._prefetched: tuple = (math.nan, None)     # (mission time, reference) sampled ahead
        self._last_t = math.nan
        self._policy_command = None
        self._flags = StatusFlags(0)
        self._connects_seen = 0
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
    def event(self, kind: str, detail: str = "", level: int = logging.INFO) -> None:
        """Record (and log) something that happened; see runlog.make_event."""
        entry = make_event(self.mission_time_s, kind, self.vehicle_id, detail)
        entry["wall_time_s"] = time.time()
        self.events.append(entry)
        log.log(level, "%s: %s", kind, detail)

    def enter(self, phase: Phase) -> None:
        if phase is not self.phase:
            log.info("phase: %s -> %s", self.phase.value, phase.value)
            if phase is Phase.TRACK:
                self._track_clocks = (time.monotonic(), time.process_time(), self.steps)
            elif self.phase is Phase.TRACK:
                self._measure_track_cpu()
            self.phase, self.phase_since_s = phase, self.clock()

    def _measure_track_cpu(self) -> None:
        """What TRACK cost (every thread of the process: control loop, MAVLink, Zenoh; shared
        evenly when the process flies several vehicles): steps, wall [s], this vehicle's share of
        the CPU [s], CPU per step [ms] and CPU cores (CPU s per wall s)."""
        wall0, cpu0, steps0 = self._track_clocks
        wall_s, steps = time.monotonic() - wall0, self.steps - steps0
        cpu_s = (time.process_time() - cpu0) / self.vehicles_in_process
        self.track_cpu = {"steps": steps, "wall_s": wall_s, "cpu_s": cpu_s,
                          "vehicles_in_process": self.vehicles_in_process,
                          "cpu_per_step_ms": 1e3 * cpu_s / steps if steps else math.nan,
                          "cpu_cores": cpu_s / wall_s if wall_s > 0 else math.nan}
        log.info("TRACK: %d steps in %.1f s, %.3f ms CPU per step (%.2f cores)", steps, wall_s,
                 self.track_cpu["cpu_per_step_ms"], self.track_cpu["cpu_cores"])

    def finish(self, status: str, exit_code: int, detail: str = "") -> None:
        """End the run (the loop stops at its next iteration)."""
        if self.status == "running":
            self.status, self.exit_code = status, exit_code
            self.event("finish", f"{status}{': ' + detail if detail else ''}",
                       logging.INFO if exit_code == EXIT_OK else logging.ERROR)
        self.enter(Phase.DONE)

    # ---- main loop -----------------------------------------------------------------------------
    def run(self) -> int:
        """Fly the mission; returns the exit status."""
        self.begin()
        try:
            while self.phase is not Phase.DONE:
                self.run_once(LOOP_PERIOD_S)
        except BaseException as error:          # a crash still leaves its logs and reason
            self.crashed(error)
            raise
        finally:
            self.close()
        return self.exit_code

    def begin(self) -> None:
        """Log what is about to fly (call once, before the first :meth:`run_once`)."""
        log.info("vehicle %d of fleet %r: %d neighbour(s) %s, policy %s, start %s, duration %g s, "
                 "logs in %s", self.vehicle_id, self.mission.fleet, len(self.neighbours),
                 sorted(self.neighbours), self.settings.neighbour_loss_policy, self.settings.start,
                 self.options.duration_s, self.options.log_dir)
        # Start-up's objects (modules, zenoh, pymavlink tables) never die: keep them out of the
        # cyclic collector, so a full collection costs microseconds instead of ~5 ms mid-flight.
        gc.freeze()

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
        if answer is not None:
            self.record(answer)
        self.advance()

    def crashed(self, error: BaseException) -> None:
        """The loop raised: record why and hand the vehicle to Hold (one try); close() follows."""
        self.finish("aborted", EXIT_FAILED, f"{type(error).__name__}: {error}")
        if self.offboard.streaming or self.offboard.state is OffboardState.ENGAGED:
            self.link.set_mode(PX4_AUTO, PX4_AUTO_LOITER, "hold (companion crashed)")

    def close(self) -> None:
        self.csv.close()
        summary = {
            "vehicle": self.vehicle_id, "fleet": self.mission.fleet, "status": self.status,
            "exit_code": self.exit_code, "start": self.start_mode, "steps": self.steps,
            "latency": latency_summary(self.latencies_ms), "track_cpu": self.track_cpu,
            "events": self.events,
            "link": self.link.counters.as_dict(), "bus": self.bus.counts(),
            "neighbours_used_at_end": sorted(self.neighbours),
        }
        path = self.options.log_dir / f"companion_{self.vehicle_id}.json"
        path.write_text(json.dumps(summary, indent=2, default=float) + "\n")
        log.info("latency telemetry -> setpoint: %s; link %s; bus %s", summary["latency"],
                 summary["link"], summary["bus"])
        self.bus.close()
        self.link.close()

    # ---- the control step (hot path) ------------------------------------------------------------
    def on_sample(self, sample) -> None:
        """One fresh telemetry sample: control step, setpoint, bus, log row."""
        answer = self.respond(sample)
        if answer is not None:
            self.record(answer)

    def respond(self, sample) -> Answer | None:
        """The latency path of a step: reference, neighbours, control step, setpoint out.
        Returns what :meth:`record` needs, or None if the step refused its input."""
        started = self.t0_autopilot_s is not None
        t = max(sample.time_s - self.t0_autopilot_s, 0.0) if started else 0.0
        self.mission_time_s = t
        p_d, v_d, a_d, j_d = self._reference_at(t)
        if self.hover_point is not None:
            p_d, v_d, a_d, j_d = join_reference(p_d, v_d, a_d, j_d, self.hover_point, t,
                                                self.settings.join_s)
        neighbours, age_max_s = [], -math.inf
        states = self.bus.latest_states()
        for j in self.neighbours:
            state = states[j]
            if state is not None:
                age_s = t - state.sample_time
                e_j, de_j = predict_neighbour_error(state.error, state.error_rate, age_s)
                neighbours.append((j, e_j, de_j))
                age_max_s = max(age_max_s, age_s)
        step_start = time.perf_counter()
        try:
            out = self.controller.step(t, sample.position_m, sample.velocity_mps, sample.euler_rad,
                                       p_d, v_d, a_d, j_d, neighbours)
        except ValueError as error:               # non-finite input: never sent to a motor
            if self.phase in FLYING_PHASES and self.fault is None:
                self.fault = ("aborted", f"control step refused its input: {error}")
            return None
        compute_us = (time.perf_counter() - step_start) * 1e6
        rate_ff = frames.euler_rates_to_body_rates_tuple(out.euler_d, out.euler_rate_d)
        sent = self.offboard.streaming and self.fault is None
        latency_ms = math.nan
        if sent:
            self.link.send_attitude_target(out.euler_d, rate_ff, out.thrust_norm, sample.time_s)
            latency_ms = (time.perf_counter() - sample.received_s) * 1e3
            self.latencies_ms.append(latency_ms)
        self.steps += 1
        return Answer(t, started, self.phase is Phase.TRACK and sent, sample, p_d, v_d, out, rate_ff,
                      compute_us, latency_ms, age_max_s * 1e3 if neighbours else math.nan)

    def record(self, answer: Answer) -> None:
        """The rest of a step, off the latency path: our state on the bus, the log row, the
        barrier watch, the next reference."""
        a, out, sample = answer, answer.out, answer.sample
        flags = self._flags if out.breach is None else self._flags | StatusFlags.BREACH
        self.bus.publish(a.t if a.started else 0.0, sample.position_m, sample.velocity_mps, out.error,
                         out.error_rate, flags)
        if a.logged:
            self.csv.write(controller_row(a.t, sample.position_m, sample.velocity_mps, sample.euler_rad,
                                          a.p_d, a.v_d, out, a.rate_ff, a.compute_us, a.latency_ms,
                                          a.neighbour_age_max_ms))
            self._watch_barriers(out)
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
            self.fault = ("breach", str(out.breach))
        low = out.margin_min < self.settings.margin_warning
        if low and not self._margin_low:
            self.event("margin_warning", f"barrier margin {out.margin_min:.3f} below "
                       f"{self.settings.margin_warning:g}", logging.WARNING)
        self._margin_low = low

    # ---- phases ------------------------------------------------------------------------------
    def advance(self) -> None:
        """Phase logic, run every loop iteration (after the sample, off the latency path)."""
        now = self.clock()
        link = self.link
        self.offboard.update()
        if link.connects > max(self._connects_seen, 1):
            self.event("link_restored", f"autopilot heartbeat back in phase {self.phase.value}")
        self._connects_seen = link.connects
        if self.stop.is_set() and self.phase not in (Phase.STOPPING, Phase.DONE):
            self._on_stop()
        if not link.connected and link.connects and self.phase in (
                *FLYING_PHASES, Phase.END, Phase.FAILSAFE) and self.status == "running":
            self._on_link_lost()
        if self.fault is not None and self.phase in FLYING_PHASES:
            kind, detail = self.fault
            self._fault_now(kind, detail)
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
                self.finish("aborted", EXIT_FAILED, f"no HEARTBEAT from system {link.target_system} "
                            f"on {self.options.autopilot_url} within {self.settings.connect_timeout_s:g} s")
            elif self.settings.link_loss == "exit" and link.connects:
                self.finish("aborted", EXIT_FAILED, "autopilot link lost before the flight")
            return
        if self.start_mode == "auto":
            if self._probe is None:
                self._probe = link.request_message(mavlink.MAVLINK_MSG_ID_NAMED_VALUE_INT,
                                                   "ask whether the autopilot announces a release")
            if not self._probe.done:
                return
            # sim_plant answers TEMPORARILY_REJECTED before its release, and the REL_MS itself
            # after it; any other autopilot needs the fleet's start on the bus.
            announces = (self._probe.mav_result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                         or link.release_ms is not None)
            self.start_mode = "plant" if announces else "bus"
            log.info("start: %s (%s)", self.start_mode, "the autopilot announces its release (REL_MS)"
                     if self.start_mode == "plant" else "agreed on the Zenoh bus")
        if link.latest is None:
            return
        if self._precondition_refused({self.vehicle_id: link.latest.position_m}):
            return
        self._fleet_deadline_s = now + self.settings.fleet_timeout_s
        self.enter(Phase.WAIT_FLEET)

    def _precondition_refused(self, positions: dict) -> bool:
        """Refuse to start when the barrier precondition fails at mission time 0 (no join)."""
        if self.settings.join_s > 0:
            return False    # the join starts every error at zero
        problems = check_barrier_precondition(self.mission, positions, 0.0)
        if problems:
            self.finish("refused", EXIT_BAD_INPUT,
                        "barrier precondition violated, refusing to start: " + "; ".join(problems))
        return bool(problems)

    def _wait_fleet(self, now: float) -> None:
        if not self.link.connected:
            if self.settings.link_loss == "exit":
                self.finish("aborted", EXIT_FAILED, "autopilot link lost before the flight")
            return
        if now > self._fleet_deadline_s:
            missing = [j for j in sorted(self.neighbours) if not (self.bus.alive(j) and self.bus.latest(j))]
            self.finish("aborted", EXIT_FAILED, f"fleet not ready within {self.settings.fleet_timeout_s:g} s "
                        f"(waiting for vehicles {missing})")
            return
        if not self.bus.neighbours_ready():
            return
        positions = {self.vehicle_id: self.link.latest.position_m}
        positions.update({j: self.bus.latest(j).position for j in self.neighbours})
        if self._precondition_refused(positions):
            return
        self.event("fleet_ready", f"neighbours {sorted(self.neighbours)} alive")
        self.offboard.engage(self.settings.takeoff_altitude_m)
        self.enter(Phase.ENGAGE)

    def _engage(self, now: float) -> None:
        state = self.offboard.state
        if state is OffboardState.FAILED:
            self.finish("aborted", EXIT_FAILED, f"could not engage OFFBOARD: {self.offboard.failure}")
        elif state is OffboardState.ENGAGED:
            self._flags = StatusFlags.HOLD          # engaged, waiting for the start
            self.enter(Phase.WAIT_START)
        elif now > self._fleet_deadline_s:
            self._fault_now("aborted", f"not engaged within fleet_timeout_s = {self.settings.fleet_timeout_s:g} s")

    def _wait_start(self, now: float) -> None:
        if self._check_engaged_and_neighbours():
            return
        if self._pending_t0_s is not None:
            if self.link.latest.time_s >= self._pending_t0_s:
                self._start(self._pending_t0_s)
        elif self.start_mode == "plant":
            if self.link.release_ms is not None:
                self._pending_t0_s = self.link.release_ms / 1000.0
                log.info("start: the autopilot released the fleet (REL_MS = %d)", self.link.release_ms)
        else:
            start = self.bus.wait_for_start(0.0)
            if start is not None:
                # Wall clocks are common (NTP/GPS); autopilot clocks need not be.
                self._pending_t0_s = self.link.latest.time_s + (start.wall_t0_s - time.time())
                log.info("start: fleet start from vehicle %d, %.3f s from now", start.sender_id,
                         start.wall_t0_s - time.time())
            elif self._is_start_leader() and not self._announced_start and self._fleet_waiting():
                delay = self.settings.start_delay_s
                self.bus.publish_start(self.link.latest.time_s + delay, time.time() + delay)
                self._announced_start = True
                log.info("announced the fleet start, %g s from now", delay)
        if self.phase is Phase.WAIT_START and now > self._fleet_deadline_s:
            self._fault_now("aborted", f"no mission start within fleet_timeout_s = "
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
        self.event("start", f"mission time zero at autopilot time {t0_autopilot_s:.3f} s "
                   f"({self.start_mode} start)")
        self.enter(Phase.TRACK)

    def _track(self, now: float) -> None:
        if self._check_engaged_and_neighbours():
            return
        if self.mission_time_s >= self.options.duration_s:
            self.event("end", f"mission time {self.mission_time_s:.2f} s reached; {self.settings.end_action}")
            self._flags = StatusFlags.LANDING if self.settings.end_action == "land" else StatusFlags.HOLD
            (self.offboard.land if self.settings.end_action == "land" else self.offboard.hold)()
            self.enter(Phase.END)

    def _check_engaged_and_neighbours(self) -> bool:
        """In WAIT_START / TRACK: the autopilot still in OFFBOARD, every used neighbour alive.
        Applies the loss policy; True when the phase changed."""
        if self.offboard.state is OffboardState.FAILED:
            self.event("failsafe", f"autopilot took the vehicle back: {self.offboard.failure}", logging.ERROR)
            self.status, self.exit_code = "failsafe", EXIT_FAILED
            self._flags = StatusFlags.HOLD
            self.enter(Phase.HANDED_BACK)
            return True
        if self.mission_time_s >= self.options.duration_s - END_GRACE_S:
            return False    # neighbours ending first (they hold, then exit) are not losses
        lost = {j: reason.value for j, reason in self.bus.lost().items() if j in self.neighbours}
        lost.update({j: reason for j, reason in stopped_neighbours(
            self.bus.latest_states(), self.t0_autopilot_s is not None).items()
            if j in self.neighbours and j not in lost})
        if not lost:
            return False
        detail = ", ".join(f"vehicle {j} ({reason})" for j, reason in sorted(lost.items()))
        self.event("neighbour_lost", detail, logging.WARNING)
        policy = self.settings.neighbour_loss_policy
        if policy == "continue":
            self.neighbours -= set(lost)
            self.event("policy", f"continue: flying on WITHOUT the barrier terms of {detail}; the "
                       f"safe sets toward them are no longer enforced", logging.WARNING)
            return False
        self._fault_now(policy, f"neighbour lost: {detail}")
        return True

    def _fault_now(self, kind: str, detail: str) -> None:
        """A fault in flight: hand the vehicle to Hold (or Land for the land policy)."""
        action = "land" if kind == "land" else "hold"
        self.event("failsafe", f"{detail} -> {action}", logging.ERROR)
        self.status, self.exit_code = "failsafe", EXIT_FAILED
        self._flags = StatusFlags.LANDING if action == "land" else StatusFlags.HOLD
        self._policy_command = (self.offboard.land if action == "land" else self.offboard.hold)()
        self.enter(Phase.FAILSAFE)

    def _failsafe(self, now: float) -> None:
        command = self._policy_command
        if command is not None and command.done:
            self.event("failsafe_ack", f"{command.label} {command.result.value}",
                       logging.INFO if command.accepted else logging.ERROR)
            self._policy_command = None
        if self.offboard.handed_back or (self.offboard.state in (OffboardState.FAILED, OffboardState.LANDING)
                                         and (command is None or command.done)):
            self.enter(Phase.HANDED_BACK)

    def _handed_back(self, now: float) -> None:
        if self.t0_autopilot_s is not None and self.mission_time_s >= self.options.duration_s:
            self.finish(self.status if self.status != "running" else "failsafe", EXIT_FAILED)

    def _end(self, now: float) -> None:
        state = self.offboard.state
        if state in (OffboardState.HELD, OffboardState.LANDED):
            self.finish("completed", EXIT_OK, f"vehicle {state.value}")
        elif state is OffboardState.FAILED:
            self.finish("aborted", EXIT_FAILED, f"end action failed: {self.offboard.failure}")
        elif state is OffboardState.LANDING and now - self.phase_since_s > self.settings.land_timeout_s:
            self.finish("aborted", EXIT_FAILED, f"not landed within land_timeout_s = "
                        f"{self.settings.land_timeout_s:g} s")

    # ---- signals and link loss -----------------------------------------------------------------
    def _on_stop(self) -> None:
        flying = self.offboard.streaming or self.offboard.state is OffboardState.ENGAGED
        if self.phase in FLYING_PHASES and flying:
            action = self.settings.stop_action
            self.event("stop", f"signal: {action}")
            (self.offboard.land if action == "land" else self.offboard.hold)()
            self.enter(Phase.STOPPING)
        else:
            self.event("stop", f"signal in phase {self.phase.value}")
            self._finish_stopped()

    def _stopping(self, now: float) -> None:
        if self.offboard.handed_back or self.offboard.state in (OffboardState.FAILED, OffboardState.LANDING) \
                or now - self.phase_since_s > STOP_TIMEOUT_S:
            self._finish_stopped()

    def _finish_stopped(self) -> None:
        if self.status == "running":
            self.finish("stopped", EXIT_OK)
        else:
            self.enter(Phase.DONE)

    def _on_link_lost(self) -> None:
        self.offboard.streaming = False
        self.event("link_lost", f"autopilot silent for {self.settings.link_timeout_s:g} s in phase "
                   f"{self.phase.value}: setpoint stream stopped", logging.ERROR)
        if self.settings.link_loss == "exit":
            self.finish("aborted", EXIT_FAILED, "autopilot link lost")
            return
        self.status, self.exit_code = "failsafe", EXIT_FAILED
        self._flags = StatusFlags.HOLD
        log.info("waiting for the autopilot's heartbeat; its own fail-safe has the vehicle")
        self.enter(Phase.HANDED_BACK)


# ---------------------------------------------------------------------------------------------
# Entry points
# ---------------------------------------------------------------------------------------------


def run(mission: Mission, vehicle_id: int, options: Options, *,
        link_factory: Callable[[Mission, int, Options], Link] = default_link,
        bus_factory: Callable[[Mission, int, Options], NeighbourBus] = default_bus,
        stop: threading.Event | None = None) -> int:
    """Fly ``vehicle_id`` of ``mission``; returns the exit status (0, 1 or 2, see module doc).

    The factories build the link and the bus (tests inject their own); ``stop`` ends the
    mission early (hand-over to stop_action).
    """
    return _build(mission, vehicle_id, options, link_factory, bus_factory, stop).run()


def _build(mission, vehicle_id, options, link_factory, bus_factory, stop) -> Companion:
    """A Companion on a fresh bus and link (the bus closed again if the link cannot open)."""
    options.log_dir.mkdir(parents=True, exist_ok=True)
    bus = bus_factory(mission, vehicle_id, options)
    try:
        link = link_factory(mission, vehicle_id, options)
    except BaseException:
        bus.close()
        raise
    return Companion(mission, vehicle_id, options, link, bus, stop)


def run_several(mission: Mission, options: dict[int, Options], *,
                link_factory: Callable[[Mission, int, Options], Link] = default_link,
                bus_factory: Callable[[Mission, int, Options], NeighbourBus] | None = None,
                stop: threading.Event | None = None) -> int:
    """Fly the vehicles ``options`` names (id -> Options) from this one process; returns the
    worst exit status.

    For SITL fleets too large for a process per vehicle on one machine: each vehicle still has
    its own Companion, link, bus, logs and fail-safes, exactly as with :func:`run`; one event
    loop serves them all (a vehicle steps when its telemetry arrives, and runs its phase logic at
    least every LOOP_PERIOD_S). A vehicle whose loop raises is aborted, handed to Hold and closed;
    the others fly on. Log records are tagged with the vehicle being served (:func:`serving`).
    Without a ``bus_factory`` the buses share one zenoh session (the vehicles' Zenoh settings
    must then agree): traffic between vehicles of this process stays in it, and the router
    sees one client.
    """
    stop = stop or threading.Event()
    session = None
    if bus_factory is None:
        configs = {o.bus for o in options.values()}
        if len(configs) != 1:
            raise ValueError("vehicles sharing a process need the same Zenoh settings")
        session = zenoh.open(build_zenoh_config(configs.pop()))
        bus_factory = functools.partial(default_bus, session=session)
    try:
        return _serve_vehicles(mission, options, link_factory, bus_factory, stop)
    finally:
        if session is not None:
            session.close()


def _serve_vehicles(mission, options, link_factory, bus_factory, stop) -> int:
    """run_several's body once the buses' session is settled: build, serve, close."""
    companions: list[Companion] = []
    try:
        for vehicle_id, vehicle_options in options.items():
            with serving(vehicle_id):
                companions.append(_build(mission, vehicle_id, vehicle_options, link_factory, bus_factory, stop))
                companions[-1].vehicles_in_process = len(options)
    except BaseException:
        for companion in companions:
            companion.bus.close()
            companion.link.close()
        raise
    selector = selectors.DefaultSelector()
    last_run_s = {}
    for companion in companions:
        selector.register(companion.link.fileno(), selectors.EVENT_READ, companion)
        last_run_s[companion.vehicle_id] = -math.inf
        with serving(companion.vehicle_id):
            companion.begin()
    active = list(companions)
    try:
        while active:
            ready = {key.data.vehicle_id for key, _ in selector.select(LOOP_PERIOD_S)}
            now = time.monotonic()
            due = [c for c in active if c.vehicle_id in ready or now - last_run_s[c.vehicle_id] >= LOOP_PERIOD_S]
            # Every due vehicle's setpoint first, then everyone's bookkeeping: a vehicle whose
            # telemetry came in the same wake-up does not wait for the others' logs.
            answers = {}
            for companion in due:
                last_run_s[companion.vehicle_id] = now
                answers[companion.vehicle_id] = _guarded(companion, companion.answer_telemetry, 0.0)
            for companion in due:
                _guarded(companion, companion.finish_iteration, answers[companion.vehicle_id])
                if companion.phase is Phase.DONE:
                    selector.unregister(companion.link.fileno())
                    with serving(companion.vehicle_id):
                        companion.close()
                    active.remove(companion)
    finally:
        for companion in active:                   # only on an exception escaping the loop
            with serving(companion.vehicle_id):
                companion.finish("aborted", EXIT_FAILED, "the process stopped")
                companion.close()
    return max(c.exit_code for c in companions)


def _guarded(companion: Companion, method: Callable, *args):
    """``method(*args)`` for one vehicle of run_several; if it raises, that vehicle is aborted
    (crashed) and the others go on. Returns its result (None after a failure)."""
    with serving(companion.vehicle_id):
        if companion.phase is Phase.DONE:
            return None
        try:
            return method(*args)
        except Exception as error:              # noqa: BLE001 - this vehicle only
            log.exception("vehicle %d: the companion loop failed", companion.vehicle_id)
            companion.crashed(error)
            return None


_SERVING: contextvars.ContextVar[int | None] = contextvars.ContextVar("serving", default=None)


@contextlib.contextmanager
def serving(vehicle_id: int):
    """Tag this thread's log records with ``vehicle_id`` while the block runs (run_several)."""
    token = _SERVING.set(vehicle_id)
    try:
        yield
    finally:
        _SERVING.reset(token)


class _VehicleTag(logging.Filter):
    """Stamps ``record.vehicle`` (the vehicle being served, else ``default``); with ``only``,
    passes only that vehicle's records."""

    def __init__(self, default, only: int | None = None):
        super().__init__()
        self.default, self.only = default, only

    def filter(self, record: logging.LogRecord) -> bool:
        serving_id = _SERVING.get()
        record.vehicle = self.default if serving_id is None else serving_id
        return self.only is None or serving_id == self.only


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="blf-companion",
        description="Fly one vehicle of a BLF formation: MAVLink to its autopilot, Zenoh to its "
                    "graph neighbours, the paper's distributed formation law (Theorems 1-2) "
                    "streamed as SET_ATTITUDE_TARGET. Settings come from the mission file; the "
                    "flags below override them.",
        epilog="MAVLink signing key: the vehicle's signing_key_file in the mission, else "
               "$BLF_MAVLINK_KEY_FILE (a path), else $BLF_MAVLINK_KEY (64 hex digits); never on "
               "the command line. Exit status: 0 mission completed or stopped by SIGINT/SIGTERM "
               "(the vehicle is first handed to companion.stop_action, Hold by default), 1 the "
               "mission failed (fail-safe, timeout, "
               "link lost), 2 bad input.")
    parser.add_argument("--config", type=Path, required=True, metavar="MISSION.yaml",
                        help="mission file (vehicles, graph, gains, reference, companion settings)")
    parser.add_argument("--vehicle", type=int, required=True, action="append", metavar="ID",
                        help="id of the vehicle to fly (vehicles[].id in the mission); repeat it to "
                             "fly several vehicles from one process, for SITL fleets too large for "
                             "a process each (they need a Zenoh router)")
    parser.add_argument("--autopilot-url", metavar="URL", action="append", default=None,
                        help="pymavlink connection to the autopilot, e.g. udpin:127.0.0.1:14540 or "
                             "/dev/ttyACM0,921600; with several --vehicle, ID=URL, repeated "
                             "(default: the vehicle's autopilot_url, else "
                             "udpin:127.0.0.1:<14540 + its index>)")
    parser.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT", default=None,
                        help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447; repeat for more "
                             "(default: the vehicle's zenoh.listen)")
    parser.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT", default=None,
                        help="zenoh endpoint to connect to (other vehicles or a router); repeat for "
                             "more (default: the vehicle's zenoh.connect)")
    parser.add_argument("--zenoh-config", metavar="FILE", default=None,
                        help="zenoh JSON5 config file (TLS, user/password, access control), passed "
                             "through; listen/connect endpoints override its own "
                             "(default: the vehicle's zenoh.config_file)")
    parser.add_argument("--zenoh-mode", choices=["peer", "client"], default=None,
                        help="zenoh session mode: peer (a mesh of companions) or client (behind a "
                             "router) (default: the vehicle's zenoh.mode, else the config file's, "
                             "else peer)")
    parser.add_argument("--log-dir", type=Path, default=None, metavar="DIR",
                        help="run folder for controller_<id>.csv, mavlink_<id>.tlog, "
                             "companion_<id>.log/.json (default: companion.log_dir, else runs/<fleet>)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="mission length in seconds of mission time (default: duration_s)")
    parser.add_argument("--signing-key-file", default=None, metavar="PATH",
                        help="file holding the MAVLink 2 signing key (32 raw bytes or 64 hex digits); "
                             "overrides the mission's signing_key_file")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        help="log verbosity (INFO shows everything the companion does)")
    return parser


def _configure_logging(level: str, vehicle_ids: list[int], log_dir: Path) -> None:
    """stderr gets every record; companion_<id>.log its vehicle's (all records with one vehicle)."""
    formatter = logging.Formatter("%(asctime)s %(levelname)s companion %(vehicle)s %(name)s: %(message)s")
    root = logging.getLogger()
    root.setLevel(level)
    single = vehicle_ids[0] if len(vehicle_ids) == 1 else None
    handlers = [(logging.StreamHandler(sys.stderr), _VehicleTag(single if single is not None else "-"))]
    handlers += [(logging.FileHandler(log_dir / f"companion_{vid}.log", mode="w"),
                  _VehicleTag(vid, only=None if single is not None else vid)) for vid in vehicle_ids]
    for handler, tag in handlers:
        handler.addFilter(tag)
        handler.setFormatter(formatter)
        root.addHandler(handler)


def autopilot_urls(values: list[str] | None, vehicle_ids: list[int]) -> dict[int, str | None]:
    """``--autopilot-url`` values -> id -> URL (None: the mission's). One vehicle takes a plain
    URL; several take ``ID=URL`` entries. Raises ValueError naming the problem."""
    urls: dict[int, str | None] = dict.fromkeys(vehicle_ids)
    for value in values or []:
        head, sep, tail = value.partition("=")
        if not sep or not head.strip().isdigit():
            if len(vehicle_ids) != 1 or len(values) != 1:
                raise ValueError(f"--autopilot-url {value!r}: with several --vehicle, give ID=URL")
            urls[vehicle_ids[0]] = value
            continue
        vehicle_id = int(head)
        if vehicle_id not in urls:
            raise ValueError(f"--autopilot-url {value!r}: vehicle {vehicle_id} is not one of --vehicle")
        urls[vehicle_id] = tail
    return urls


def main(argv: list[str] | None = None) -> int:
    """``blf-companion`` as a function: parse, load, install signal handlers, run."""
    args = build_parser().parse_args(argv)
    vehicle_ids = args.vehicle
    try:
        mission = load_mission(args.config)
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            raise ValueError("--duration must be a number > 0")
        if len(set(vehicle_ids)) != len(vehicle_ids):
            raise ValueError(f"--vehicle: an id is given twice ({vehicle_ids})")
        if len(vehicle_ids) > 1 and args.zenoh_listen:
            raise ValueError("--zenoh-listen takes one --vehicle: vehicles sharing a process reach "
                             "the fleet through a router (--zenoh-connect, --zenoh-mode client)")
        urls = autopilot_urls(args.autopilot_url, vehicle_ids)
        options = {vid: resolve_options(
            mission, vid, autopilot_url=urls[vid], zenoh_listen=args.zenoh_listen,
            zenoh_connect=args.zenoh_connect, zenoh_config=args.zenoh_config, zenoh_mode=args.zenoh_mode,
            log_dir=args.log_dir, duration_s=args.duration, signing_key_file=args.signing_key_file)
            for vid in vehicle_ids}
    except (MissionError, SigningKeyError, ValueError) as error:
        print(f"blf-companion: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyError as error:
        print(f"blf-companion: --vehicle: {error.args[0]}", file=sys.stderr)
        return EXIT_BAD_INPUT
    log_dir = options[vehicle_ids[0]].log_dir
    log_dir.mkdir(parents=True, exist_ok=True)
    _configure_logging(args.log_level, vehicle_ids, log_dir)
    stop = threading.Event()

    def request_stop(signum, _frame):
        log.info("%s received", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    try:
        if len(vehicle_ids) == 1:
            return run(mission, vehicle_ids[0], options[vehicle_ids[0]], stop=stop)
        return run_several(mission, options, stop=stop)
    except OSError as error:        # e.g. an autopilot URL's port is taken: nothing has flown
        urls = ", ".join(o.autopilot_url for o in options.values())
        log.error("cannot open the autopilot link(s) %s: %s", urls, error)
        print(f"blf-companion: cannot open the autopilot link(s) {urls}: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
