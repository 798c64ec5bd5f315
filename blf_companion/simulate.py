"""Offline closed loop: the control core flying sim_plant's dynamics in one process, no networking.

It runs the loops at the rates the SITL runs them, so its figures predict a SITL run of the same file:

* every 1/control_hz: each vehicle's formation step (the function the companion calls) on the
  measured state, with its neighbours' (e, ė) from the previous control step (what arrives over
  the bus in time for a step); the setpoint reaches the vehicle's inner loop at the same
  instant (SETPOINT_DELAY_ATTITUDE_STEPS = 0), as in sim_plant, which sends a sample before
  waiting for its wall time and applies the answer that arrives meanwhile;
* every 1/attitude_hz: the inner attitude loop (Eq. 30 behind its command filter);
* every 1/physics_hz: one RK4 step of the dynamics.

Deterministic for a given mission (seeded wind and noise).  Stops at the first barrier breach
(a fault, DESIGN.md §2) or non-finite input, and records why in run.json.
"""
from __future__ import annotations

import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import yaml

from . import assembly, frames
from .control.formation import FormationController, predict_neighbour_error
from .mission import Mission
from .runlog import (CONFIG_FILE, CONTROLLER_COLUMNS, PLANT_COLUMNS, CsvLog, controller_log_path, controller_row,
                     make_event, plant_log_path, write_run_info)

NEIGHBOUR_DELAY_STEPS = 1  # neighbour samples are one control step old, as over the bus
SETPOINT_DELAY_ATTITUDE_STEPS = 0  # attitude periods a setpoint takes to reach the inner loop


@dataclass
class SimulationResult:
    """How an offline run ended."""

    run_dir: Path
    status: str          # "completed" | "breach" | "aborted"
    events: list         # run.json events
    end_time_s: float    # mission time reached [s]


def _rates(mission: Mission) -> tuple[int, int]:
    """Physics steps per control step and per attitude step (whole numbers: load_mission checks)."""
    r = mission.rates
    return int(round(r.physics_hz / r.control_hz)), int(round(r.physics_hz / r.attitude_hz))


def simulate(mission: Mission, run_dir: str | Path, *, variant: str | None = None,
             duration_s: float | None = None,
             progress: Callable[[float, float], None] | None = None) -> SimulationResult:
    """Fly ``mission`` offline and write the run folder's logs, config.yaml and run.json.

    ``variant`` / ``duration_s`` override the mission's; ``progress(t, duration)`` is called about a hundred times during the run.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    variant = variant or mission.controller.variant
    duration = mission.duration_s if duration_s is None else float(duration_s)
    per_control, per_attitude = _rates(mission)
    dt = 1.0 / mission.rates.physics_hz
    dt_attitude = per_attitude * dt
    ids = mission.vehicle_ids
    n = len(ids)
    index = {vid: k for k, vid in enumerate(ids)}
    neighbours = [[index[j] for j in mission.neighbours(vid)] for vid in ids]
    controllers: list[FormationController] = [assembly.formation_controller(mission, vid, variant) for vid in ids]
    references = [mission.vehicle_reference(vid) for vid in ids]
    fleet = assembly.quadcopter_fleet(mission)
    loop = assembly.inner_attitude_loop(mission)
    max_thrust = np.array([v.max_thrust_n for v in mission.vehicles])
    thrust = np.array([v.mass_kg * mission.gravity_mps2 for v in mission.vehicles])
    torque = np.zeros((n, 3))
    pending: list = []          # setpoints computed this attitude period: (k, thrust, η_d, η̇_d)
    in_flight: deque = deque()  # such lists, one per attitude period, oldest first
    errors_history: list = []   # [(e, ė)] per vehicle, for the last NEIGHBOUR_DELAY_STEPS + 1 steps
    events: list = []
    status = "completed"
    (run_dir / CONFIG_FILE).write_text(yaml.safe_dump(mission.raw, sort_keys=False))
    ctrl_logs = [CsvLog(controller_log_path(run_dir, vid), CONTROLLER_COLUMNS) for vid in ids]
    plant_logs = [CsvLog(plant_log_path(run_dir, vid), PLANT_COLUMNS) for vid in ids]
    torque_clips = fleet.torque_clip_count.copy()
    n_steps = int(round(duration * mission.rates.physics_hz))
    progress_every = max(1, n_steps // 100)
    t = 0.0
    try:
        for step in range(n_steps + 1):
            t = step * dt
            if step % per_control == 0:
                meas = fleet.measure()
                samples = [ref.sample(t) for ref in references]
                errors = [((meas.position[k] - samples[k].position_m).tolist(),
                           (meas.velocity[k] - samples[k].velocity_mps).tolist()) for k in range(n)]
                errors_history = (errors_history + [errors])[-(NEIGHBOUR_DELAY_STEPS + 1):]
                age = (len(errors_history) - 1) * per_control * dt
                shared = [predict_neighbour_error(e, de, age) for e, de in errors_history[0]]
                for k in range(n):
                    s = samples[k]
                    nbs = [(ids[j], shared[j][0], shared[j][1]) for j in neighbours[k]]
                    pos, vel, eul = meas.position[k].tolist(), meas.velocity[k].tolist(), meas.euler[k].tolist()
                    ref_p, ref_v = s.position_m.tolist(), s.velocity_mps.tolist()
                    ref_a, ref_j = s.acceleration_mps2.tolist(), s.jerk_mps3.tolist()
                    t0 = time.perf_counter()
                    out = controllers[k].step(t, pos, vel, eul, ref_p, ref_v, ref_a, ref_j, nbs)
                    compute_us = (time.perf_counter() - t0) * 1e6
                    pending.append((k, out.thrust_norm * max_thrust[k], out.euler_d, out.euler_rate_d))
                    rate_ff = frames.euler_rates_to_body_rates(out.euler_d, out.euler_rate_d)
                    ctrl_logs[k].write(controller_row(t, pos, vel, eul, ref_p, ref_v, out, rate_ff, compute_us,
                                                      0.0, NEIGHBOUR_DELAY_STEPS * per_control * dt * 1e3))
                    if out.breach is not None and status == "completed":
                        status = "breach"
                        events.append(make_event(t, "breach", ids[k], str(out.breach)))
                clipped = fleet.torque_clip_count > torque_clips
                torque_clips = fleet.torque_clip_count.copy()
                truth = fleet.state
                for k in range(n):
                    plant_logs[k].write((t, *truth.position[k], *truth.velocity[k], *truth.euler[k],
                                         *loop.reference[k], thrust[k], *torque[k], loop.margin[k], clipped[k]))
                if status != "completed":
                    break
            if step == n_steps:
                break
            if step % per_attitude == 0:
                in_flight.append(pending)
                pending = []
                if len(in_flight) > SETPOINT_DELAY_ATTITUDE_STEPS:
                    for k, thrust_k, euler_d, euler_rate_d in in_flight.popleft():
                        thrust[k] = thrust_k
                        loop.set_target(k, euler_d, euler_rate_d, t)
                truth = fleet.state
                torque = loop.step(dt_attitude, t, truth.euler, truth.euler_rate)
                if loop.breach.any():
                    k = int(np.argmax(loop.breach))
                    status = "breach"
                    events.append(make_event(t, "breach", ids[k],
                                             f"attitude barrier: margin {loop.margin[k]:.3g} ≤ 0"))
                    break
            fleet.step(dt, thrust, torque)
            if progress is not None and step % progress_every == 0:
                progress(t, duration)
    except ValueError as exc:          # non-finite input to the control law
        status = "aborted"
        events.append(make_event(t, "aborted", None, str(exc)))
    finally:
        for log in ctrl_logs + plant_logs:
            log.close()
    if progress is not None:
        progress(t, duration)
    write_run_info(run_dir, assembly.run_info(
        mission, mode="simulate", variant=variant, status=status, events=events))
    return SimulationResult(run_dir, status, events, t)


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
