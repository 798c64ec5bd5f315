"""Offline runs: the companions' own flight logic over sim_plant's vehicles, in lockstep, in one process.

Every vehicle is a :class:`blf_companion.flight.VehicleFlight`, the same object the
``blf-companion`` process drives, here over the lockstep backend (:mod:`sim_plant.lockstep`):
its phases (preflight, fleet, engage, start, takeoff/join, track, end), its fail-safes and its
logs are those of a SITL run, so a ground start takes off, joins, lands and disarms, and a
fault gives the same fail-safe events. Per attitude period (plant time):

    plant step (autopilots, Eq. 30, physics) → the vehicles whose telemetry is due (every
    1/control_hz, staggered over the attitude periods as sim-plant does) answer their sample
    (control step, setpoint applied at once), then do their bookkeeping (state record on the
    bus, CSV row, phase logic).

Neighbour records therefore reach a step as old as the staggering makes them (up to one control
period), plus the mission's ``simulation.neighbour_link.delay_s``. Faults (``simulation.faults`` or ``faults=``) strike at
mission time: ``companion_dies`` (no setpoints, no records, token gone, no summary: as a
SIGKILL), ``autopilot_silent`` (the link carries nothing, both ways, for ``for_s``),
``neighbour_silent`` (the vehicle's neighbour records, to and from it, lost for ``for_s``; its
liveliness stays).

Deterministic: the same mission and seed give byte-identical controller/plant CSVs and
run.json (nothing is timed: the compute-time and latency columns are NaN; time the step with
``bench/control_step.py``). The companions' and the autopilots' log lines go to
``simulate.log`` in the run folder, each stamped with plant time and the vehicle it is about.
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import yaml

from .. import assembly
from ..flight import EXIT_FAILED, NEVER_FLEW_EXITS, Phase, VehicleFlight, VehicleTag, serving
from ..mission import FaultConfig, FaultKind, Mission
from ..runlog import (CONFIG_FILE, EventKind, FlightStatus, controller_log_path, fleet_outcome, last_logged_time,
                      live_events, make_event, write_run_info)
from sim_plant.lockstep import LockstepWorld

log = logging.getLogger("blf_companion.simulate")

KILLED_EXIT = -9           # a dead companion's "exit status" (what SIGKILL gives a process)
EXTRA_SIM_S = 30.0         # plant time allowed past the companions' own timeouts
LOG_FILE = "simulate.log"


@dataclass
class SimulationResult:
    """How an offline run ended."""

    run_dir: Path
    status: FlightStatus  # of the run: COMPLETED, BREACH or ABORTED
    events: list          # run.json events
    end_time_s: float     # mission time reached [s]
    controller_rows_lost: dict[int, int] = dataclasses.field(default_factory=dict)
    """per vehicle: controller rows its log could not take (a full disk); nonzero entries only"""


def with_variant(mission: Mission, variant: str | None) -> Mission:
    """``mission`` flown with controller variant ``variant`` (None: as it is)."""
    if variant is None or variant == mission.controller.variant:
        return mission
    raw = {**mission.raw, "controller": {**mission.raw["controller"], "variant": variant}}
    return dataclasses.replace(mission, controller=dataclasses.replace(mission.controller, variant=variant), raw=raw)


def simulate(mission: Mission, run_dir: str | Path, *, variant: str | None = None,
             duration_s: float | None = None, faults: Sequence[FaultConfig] = (),
             progress: Callable[[float, float], None] | None = None, time_steps: bool = False) -> SimulationResult:
    """Fly ``mission`` offline; write the run folder (config.yaml, run.json, controller/plant CSVs,
    companion_<id>.json).

    ``variant`` / ``duration_s`` override the mission's; ``faults`` add to its
    ``simulation.faults``; ``progress(t, duration)`` is called about a hundred times;
    ``time_steps`` times each control step with the companion's stopwatch (time.perf_counter:
    the compute_us column; the run is then no longer byte-identical).
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    mission = with_variant(mission, variant)
    duration = mission.duration_s if duration_s is None else float(duration_s)
    try:
        (run_dir / CONFIG_FILE).write_text(yaml.safe_dump(mission.raw, sort_keys=False))
    except OSError as error:                         # a full disk: fly anyway, the logs say what they lost
        log.error("cannot write %s (%s)", run_dir / CONFIG_FILE, error.strerror or error)
    # From the first moment, a folder the report can read (status running until the end).
    write_run_info(run_dir, assembly.run_info(mission, mode="simulate", variant=mission.controller.variant,
                                              status=FlightStatus.RUNNING.value, events=[]), fail_soft=True)
    world = LockstepWorld(mission, log_dir=run_dir)
    with _run_log(run_dir / LOG_FILE, world.time):
        return _fly(mission, world, run_dir, duration, faults, progress, time.perf_counter if time_steps else None)


@contextlib.contextmanager
def _run_log(path: Path, plant_time: Callable[[], float]):
    """INFO and up from the flight logic and the plant into ``path`` while the block runs (and
    not to stderr: the CLI prints the run's events)."""
    handler = logging.FileHandler(path, mode="w", delay=True)   # opened at the first line (a full disk: dropped)
    handler.addFilter(VehicleTag("-"))
    handler.addFilter(_PlantTime(plant_time))
    handler.setFormatter(logging.Formatter("t=%(plant_t_s).3f %(levelname)s vehicle %(vehicle)s %(name)s: %(message)s"))
    root = logging.getLogger()
    previous_level = root.level
    root.addHandler(handler)
    root.setLevel(min(previous_level, logging.INFO) if previous_level else logging.INFO)
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(previous_level)
        try:
            handler.close()
        except OSError:                              # a full disk: the lines it could not take are lost
            pass


class _PlantTime(logging.Filter):
    """Stamps ``record.plant_t_s`` [s; plant time] on the records of an offline run."""

    def __init__(self, clock: Callable[[], float]):
        super().__init__()
        self.clock = clock

    def filter(self, record: logging.LogRecord) -> bool:
        record.plant_t_s = self.clock()
        return True


def _fly(mission: Mission, world: LockstepWorld, run_dir: Path, duration: float, faults, progress,
         step_stopwatch) -> SimulationResult:
    """simulate's body once the world and the log are set up."""
    flights = {vid: VehicleFlight(mission, vid, link, bus, log_dir=run_dir, duration_s=duration,
                                  clock=world.time, wall_clock=world.time, stopwatch=None, step_stopwatch=step_stopwatch,
                                  autopilot_label=f"lockstep vehicle {vid}")
               for vid, link, bus in zip(mission.vehicle_ids, world.links, world.buses)}
    index = {vid: k for k, vid in enumerate(mission.vehicle_ids)}
    pending = sorted((*mission.simulation.faults, *faults), key=lambda f: f.at_s)
    run_events: list = []
    outcomes: dict[int, tuple[int, dict]] = {}
    attitude_breached = np.zeros(world.n, dtype=bool)
    settings = mission.companion
    budget_s = (settings.connect_timeout_s + settings.fleet_timeout_s + duration + settings.join_s
                + settings.land_timeout_s + EXTRA_SIM_S)
    for flight in flights.values():
        with serving(flight.vehicle_id):
            flight.begin()
    active = list(flights.values())
    progress_every, next_progress = duration / 100, 0.0
    try:
        while active and world.t < budget_s:
            released = world.release_time_s is not None
            world.step()
            if not released and world.release_time_s is not None:
                world.announce_release()             # the REL_MS datagram wakes every companion
                for flight in active:
                    with serving(flight.vehicle_id):
                        flight.finish_iteration(None)
            mission_t = world.t - world.release_time_s if world.release_time_s is not None else -math.inf
            while pending and mission_t >= pending[0].at_s:
                fault = pending.pop(0)
                _inject(fault, world, flights[fault.vehicle], index[fault.vehicle], run_events, outcomes)
                if fault.kind is FaultKind.COMPANION_DIES and flights[fault.vehicle] in active:
                    active.remove(flights[fault.vehicle])
            newly = world.autopilot.loop.breach & ~attitude_breached
            for k in np.flatnonzero(newly):
                run_events.append(make_event(mission_t, EventKind.BREACH, mission.vehicle_ids[k],
                                             f"attitude barrier: margin {world.autopilot.loop.margin[k]:.3g} <= 0"))
            attitude_breached |= newly
            due = world.deliver_telemetry()
            if not due:
                continue
            stepping = [f for f in active if index[f.vehicle_id] in due]
            answers = []
            for flight in stepping:
                with serving(flight.vehicle_id):
                    answers.append(flight.answer_telemetry(0.0))
            for flight, answer in zip(stepping, answers):
                with serving(flight.vehicle_id):
                    flight.finish_iteration(answer)
                    if flight.phase is Phase.DONE:
                        outcomes[flight.vehicle_id] = (flight.exit_code, flight.close())
                        active.remove(flight)
                        if flight.exit_code in NEVER_FLEW_EXITS and active:
                            _stop_the_others(flight, active, mission_t, run_events)
            if progress is not None and mission_t >= next_progress:
                progress(min(mission_t, duration), duration)
                next_progress += progress_every
    finally:
        for flight in active:                        # out of plant time (or an exception)
            with serving(flight.vehicle_id):
                flight.finish(FlightStatus.ABORTED, EXIT_FAILED, f"no end within {budget_s:g} s of plant time")
                outcomes[flight.vehicle_id] = (flight.exit_code, flight.close())
        world.shutdown()
    status, events = fleet_outcome({vid: outcomes[vid] for vid in mission.vehicle_ids}, run_events, log_name=LOG_FILE,
                                   last_t_s={vid: last_logged_time(controller_log_path(run_dir, vid))
                                             for vid in mission.vehicle_ids},
                                   live_events=live_events(run_dir, mission.vehicle_ids))
    end_t = world.t - world.release_time_s if world.release_time_s is not None else 0.0
    if progress is not None:
        progress(min(end_t, duration), duration)
    write_run_info(run_dir, assembly.run_info(mission, mode="simulate", variant=mission.controller.variant,
                                              status=status, events=events), fail_soft=True)
    lost = {vid: summary["log_lost"]["controller_rows"] for vid, (_, summary) in outcomes.items()
            if summary and summary["log_lost"]["controller_rows"]}
    return SimulationResult(run_dir, status, events, end_t, lost)


def _stop_the_others(quitter: VehicleFlight, active: list[VehicleFlight], mission_t: float, run_events: list) -> None:
    """A vehicle gave up without flying (refused, not started): the fleet cannot fly as planned,
    so the others are stopped as blf-fleet run's SIGINT stops them (a flying one holds)."""
    run_events.append(make_event(max(mission_t, 0.0), EventKind.ABORTED, None,
                                 f"vehicle {quitter.vehicle_id} exited {quitter.exit_code} without flying: "
                                 "the others are stopped"))
    for flight in active:
        flight.stop.set()


def _inject(fault: FaultConfig, world: LockstepWorld, flight: VehicleFlight, k: int, run_events: list,
            outcomes: dict) -> None:
    """Strike ``fault`` now (see the module doc)."""
    t = world.t - world.release_time_s
    if fault.kind is FaultKind.COMPANION_DIES:
        if fault.vehicle in outcomes:                # its flight had ended already
            return
        detail = "companion killed (no setpoints, no state records)"
        flight.csv.close()                           # what it flushed survives; no summary
        flight.bus.close()
        outcomes[fault.vehicle] = (KILLED_EXIT, {})
    elif fault.kind is FaultKind.NEIGHBOUR_SILENT:
        detail = f"neighbour link silent for {fault.for_s:g} s"
        world.network.silence(fault.vehicle, world.t + fault.for_s)
    else:
        detail = f"autopilot link silent for {fault.for_s:g} s"
        world.links[k].silence(world.t + fault.for_s)
    run_events.append(make_event(t, EventKind.FAULT, fault.vehicle, f"{fault.kind.value}: {detail}"))
    log.info("fault at t=%.3f s, vehicle %d: %s", t, fault.vehicle, detail)


def progress_bar(label: str, stream=sys.stderr) -> Callable[[float, float], None]:
    """A one-line text progress bar for :func:`simulate` (redraws in place on a terminal)."""
    tty = stream.isatty()
    last = [-1]

    def show(t: float, duration: float) -> None:
        frac = 1.0 if duration <= 0 else min(max(t / duration, 0.0), 1.0)
        pct = int(frac * 100)
        if pct == last[0] or (not tty and pct % 25 and pct != 100):
            return
        last[0] = pct
        bar = "#" * (pct // 4) + "." * (25 - pct // 4)
        start, end = ("\r", "\n" if pct == 100 else "") if tty else ("", "\n")
        stream.write(f"{start}{label} [{bar}] {pct:3d}%  t={t:6.1f}/{duration:.1f} s{end}")
        stream.flush()

    return show
