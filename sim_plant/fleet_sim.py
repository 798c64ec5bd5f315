"""The simulated vehicles themselves, without any transport: N quadcopters (dynamics) and their
PX4-like autopilots, stepped one attitude-loop period at a time on plant time.

Both backends are built on it: :class:`sim_plant.plant.Plant` (MAVLink over UDP, paced to wall
time) and :class:`sim_plant.lockstep.LockstepWorld` (in-process, as fast as it computes). So a
command, a release and a logged row mean the same in a SITL run and in an offline one.

The small interface (Crazyswarm2's backends have the same): :meth:`FleetSim.time`,
:meth:`FleetSim.step`, :meth:`FleetSim.shutdown`; commands via :meth:`FleetSim.execute`.
Frames: ENU world / FLU body; times are plant time [s].
"""
from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Sequence

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from blf_companion.control.attitude import InnerAttitudeLoop
from blf_companion.protocol import FORCE_ARM_MAGIC, RELEASE_COMMAND
from blf_companion.runlog import PLANT_COLUMNS, CsvLog, plant_log_path
from sim_plant.autopilot import ACCEPTED, DENIED, AutopilotParams, FleetAutopilot, FlightMode
from sim_plant.dynamics import FleetState, QuadcopterFleet

log = logging.getLogger("sim_plant")
M = mavlink


class FleetSim:
    """N vehicles: dynamics + autopilots + the release (mission time zero) + plant logs.

    ``fleet`` at its start state and ``attitude_loop`` for the same N vehicles (see
    :mod:`sim_plant.build`); ``vehicle_ids`` name them in logs; vehicles that start off the
    ground are frozen until the release. ``home_alt_m`` [m AMSL] is the local frame's origin
    (NAV_TAKEOFF altitudes are AMSL). With ``log_dir``, ``plant_<id>.csv``
    (runlog.PLANT_COLUMNS, true state) gets one row per ``log_period_s`` from the release on.
    """

    def __init__(self, fleet: QuadcopterFleet, attitude_loop: InnerAttitudeLoop, vehicle_ids: Sequence[int], *,
                 physics_hz: float, attitude_hz: float, autopilot: AutopilotParams = AutopilotParams(),
                 home_alt_m: float = 0.0, log_dir: Path | None = None, log_period_s: float = 0.01):
        n = self.n = fleet.n_vehicles
        if len(vehicle_ids) != n or attitude_loop.inertia.shape[0] != n:
            raise ValueError("fleet, attitude loop and vehicle list must have the same length")
        ratio = physics_hz / attitude_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError("physics_hz must be a whole multiple of attitude_hz")
        self.vehicle_ids = list(vehicle_ids)
        self.fleet = fleet
        self.dt_attitude = 1.0 / attitude_hz
        self.substeps = round(ratio)
        self.dt_physics = 1.0 / physics_hz
        self.home_alt_m = home_alt_m
        params, start = fleet.params, fleet.state
        self.fleet.frozen = ~self.fleet.on_ground          # spawned in the air: frozen until release
        self.autopilot = FleetAutopilot(params.mass_kg, params.max_thrust_n, params.gravity_mps2,
                                        start.position, start.euler, fleet.on_ground, attitude_loop,
                                        autopilot, self.vehicle_ids)
        self.max_torque = params.max_torque_nm
        self.release_time_s: float | None = None
        self.t = 0.0                                        # plant time [s]
        self.measured: FleetState = fleet.measure()
        """the state the autopilots and the telemetry see at ``t`` (sensor noise included)"""
        self._log_dir, self._log_period_s = log_dir, log_period_s
        self._csv_logs: list[CsvLog] = []
        self._next_log_s = math.inf

    # ---- the interface -------------------------------------------------------------------------
    def time(self) -> float:
        """Plant time [s]."""
        return self.t

    def step(self) -> FleetState:
        """One attitude period: the release when every vehicle is armed and in OFFBOARD, the
        autopilots (fail-safes, Eq. 30) on the state at t, the physics to t + dt; returns the
        measured state at the new ``t``."""
        t, autopilot, measured = self.t, self.autopilot, self.measured
        # Released before the control step, so the first step after the release starts from
        # re-seated attitude loops.
        if self.release_time_s is None and np.all(autopilot.armed & (autopilot.mode == FlightMode.OFFBOARD)):
            self.release(t, "all vehicles armed and in OFFBOARD")
        thrust, torque = autopilot.step(self.dt_attitude, t, measured.position, measured.velocity,
                                        measured.euler, measured.euler_rate, self.fleet.on_ground)
        if self._csv_logs and t >= self._next_log_s - 1e-9:
            self._write_csv_rows(t)                     # state at t, inputs applied from t on
        for _ in range(self.substeps):
            self.fleet.step(self.dt_physics, thrust, torque)
        self.t = self.fleet.time()
        self.measured = self.fleet.measure()
        return self.measured

    def shutdown(self) -> None:
        """Close the plant logs (idempotent)."""
        for csv_log in self._csv_logs:
            csv_log.close()
        self.fleet.shutdown()

    # ---- release ---------------------------------------------------------------------------------
    def release(self, t: float, why: str) -> bool:
        """Unfreeze every vehicle now; this instant becomes mission time zero (REL_MS).
        Returns False if the fleet was released already."""
        if self.release_time_s is not None:
            return False
        frozen = self.fleet.frozen
        self.fleet.frozen = np.zeros(self.n, dtype=bool)
        self.autopilot.reset_attitude(frozen)
        self.release_time_s = t
        for i in np.flatnonzero(frozen & ~self.autopilot.armed):
            log.warning("vehicle %d released while disarmed: it will fall", self.vehicle_ids[i])
        log.info("release at t=%.3f s (REL_MS=%d): %s; %d vehicle(s) unfrozen", t, self.release_ms,
                 why, int(frozen.sum()))
        if self._log_dir is not None:
            self._log_dir.mkdir(parents=True, exist_ok=True)
            self._csv_logs = [CsvLog(plant_log_path(self._log_dir, vid), PLANT_COLUMNS) for vid in self.vehicle_ids]
            self._next_log_s = t
        return True

    @property
    def release_ms(self) -> int | None:
        """Release instant in the time_boot_ms clock, or None before the release."""
        return None if self.release_time_s is None else int(round(self.release_time_s * 1000))

    # ---- commands --------------------------------------------------------------------------------
    def execute(self, i: int, command: int, p) -> tuple[int, str] | None:
        """The flight commands (arm/disarm, mode, takeoff, land, RTL, release) for vehicle i, params
        ``p`` = param1..param7; returns (MAV_RESULT, reason), or None for a command that is not
        one of them (the transport's own: message intervals, requests)."""
        ap, t = self.autopilot, self.t
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            return ap.arm(i, t, arm=p[0] >= 0.5, force=abs(p[1] - FORCE_ARM_MAGIC) < 0.5)
        if command == M.MAV_CMD_DO_SET_MODE:
            if not _finite(p[0], p[1], p[2]) or not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return DENIED, "only PX4 custom modes are supported"
            return ap.set_mode(i, t, FlightMode.from_px4(int(p[1]), int(p[2])))
        if command == M.MAV_CMD_NAV_TAKEOFF:
            altitude = p[6] - self.home_alt_m if _finite(p[6]) else None   # AMSL -> ENU z
            return ap.takeoff(i, t, altitude)
        if command == M.MAV_CMD_NAV_LAND:
            return ap.land(i, t)
        if command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ap.return_to_launch(i, t)
        if command == RELEASE_COMMAND:
            if p[0] != 1:
                return DENIED, "release: param1 must be 1"
            self.release(t, f"release command to vehicle {self.vehicle_ids[i]}")
            return ACCEPTED, ""
        return None

    # ---- logs ------------------------------------------------------------------------------------
    def _write_csv_rows(self, t: float) -> None:
        """One PLANT_COLUMNS row per vehicle: the fleet's table built column-first with one
        array per quantity, each row handed to its log as a tuple (CsvLog.write's fast path;
        the same ``%.17g`` text)."""
        self._next_log_s += self._log_period_s
        state, ap = self.fleet.state, self.autopilot
        thrust = np.minimum(np.maximum(ap.thrust_n, 0.0), self.fleet.params.max_thrust_n)   # np.clip's values
        over = np.abs(ap.torque_nm) > self.max_torque
        saturated = over[:, 0] | over[:, 1] | over[:, 2]
        table = np.empty((len(PLANT_COLUMNS), self.n))
        table[0] = t - self.release_time_s
        table[1:4], table[4:7], table[7:10] = state.position.T, state.velocity.T, state.euler.T
        table[10:13], table[13], table[14:17] = ap.loop.reference.T, thrust, ap.torque_nm.T
        table[17], table[18] = ap.loop.margin, saturated
        for csv_log, row in zip(self._csv_logs, table.T.tolist()):
            csv_log.write(tuple(row))


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)

