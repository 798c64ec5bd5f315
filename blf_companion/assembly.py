"""Builds the control core's and the plant's objects from a validated :class:`Mission`.

The one place where mission config fields become controller / dynamics parameters, shared by the
offline simulator, the SITL plant and the companion, so all three fly the same numbers.
"""
from __future__ import annotations

import numpy as np

from sim_plant.dynamics import FleetParams, FleetState, QuadcopterFleet, SensorNoise, WindModel

from . import frames
from .control.attitude import InnerAttitudeLoop
from .control.formation import AxisParams, FormationController, VehicleLawParams
from .mission import Mission


def law_params(mission: Mission, vehicle_id: int, variant: str | None = None) -> VehicleLawParams:
    """The per-vehicle formation law parameters (``variant`` overrides the mission's)."""
    ctrl = mission.controller
    vehicle = mission.vehicle(vehicle_id)
    axes = tuple(AxisParams(ctrl.axes[a].k_pos, ctrl.axes[a].k_vel, ctrl.axes[a].omega_track_m,
                            ctrl.axes[a].omega_pair_m) for a in ("x", "y", "z"))
    return VehicleLawParams(
        vehicle_id=vehicle_id, axes=axes, variant=variant or ctrl.variant,
        mass_kg=vehicle.mass_kg, gravity_mps2=mission.gravity_mps2, max_thrust_n=vehicle.max_thrust_n,
        tilt_max_rad=ctrl.tilt_max_rad, yaw_rad=ctrl.yaw_rad,
        pair_weight=ctrl.pair_weight, observer_gain=ctrl.observer_gain_1_s,
        max_disturbance=ctrl.max_disturbance_mps2, shaping_speed=ctrl.shaping_speed_mps, max_dt_s=5.0 / mission.rates.control_hz)


def formation_controller(mission: Mission, vehicle_id: int, variant: str | None = None) -> FormationController:
    """A fresh per-vehicle controller."""
    return FormationController(law_params(mission, vehicle_id, variant))


def fleet_params(mission: Mission) -> FleetParams:
    """Physical parameters of every vehicle, in mission order."""
    vs = mission.vehicles
    sim = mission.simulation
    return FleetParams(
        mass_kg=np.array([v.mass_kg for v in vs]),
        inertia_kgm2=np.array([v.inertia_kgm2 for v in vs]),
        max_thrust_n=np.array([v.max_thrust_n for v in vs]),
        max_torque_nm=np.array([v.max_torque_nm for v in vs]),
        gravity_mps2=mission.gravity_mps2, ground_z_m=sim.ground_z_m,
        drag_n_s_per_m=sim.wind.drag_n_s_per_m)


def initial_fleet_state(mission: Mission) -> FleetState:
    """Every vehicle's configured initial state (body rates converted to Euler rates)."""
    init = [v.initial for v in mission.vehicles]
    euler = np.array([i.euler_rad for i in init])
    return FleetState(
        position=np.array([i.position_m for i in init]),
        velocity=np.array([i.velocity_mps for i in init]),
        euler=euler,
        euler_rate=frames.body_rates_to_euler_rates(euler, np.array([i.body_rate_rad_s for i in init])))


def quadcopter_fleet(mission: Mission) -> QuadcopterFleet:
    """The simulated fleet at its initial state, with the mission's wind and sensor noise."""
    sim = mission.simulation
    # Wind acts only through drag, so without drag there is no wind to model.
    wind = (WindModel(tuple(float(v) for v in sim.wind.mean_mps), sim.wind.gust_std_mps, sim.wind.gust_tau_s)
            if sim.wind.drag_n_s_per_m > 0 else None)
    noise = sim.sensor_noise
    return QuadcopterFleet(
        fleet_params(mission), initial_fleet_state(mission), seed=sim.seed, wind=wind,
        sensor_noise=SensorNoise(noise.position_std_m, noise.velocity_std_mps,
                                 noise.attitude_std_rad, noise.rate_std_rad_s))


def inner_attitude_loop(mission: Mission) -> InnerAttitudeLoop:
    """The autopilot's attitude loop (Eq. 30 + command filter) for every vehicle."""
    att = mission.controller.attitude
    inertia = np.array([v.inertia_kgm2 for v in mission.vehicles])
    max_torque = np.array([v.max_torque_nm for v in mission.vehicles])
    return InnerAttitudeLoop(
        inertia, att.k_att, att.k_rate, att.omega_rad, att.filter_natural_freq_rad_s, att.filter_damping,
        max_rate_rad_s=att.filter_max_rate_rad_s,
        max_acc_rad_s2=att.filter_max_acc_fraction * max_torque / inertia,
        initial_euler=np.array([v.initial.euler_rad for v in mission.vehicles]))


def run_info(mission: Mission, *, mode: str, variant: str, status: str, events: list) -> dict:
    """The run.json description of a run of this mission (see runlog.RUN_INFO_KEYS)."""
    ctrl = mission.controller
    omega = {a: {"track_m": ctrl.axes[a].omega_track_m, "pair_m": ctrl.axes[a].omega_pair_m}
             for a in ("x", "y", "z")}
    omega["attitude_rad"] = ctrl.attitude.omega_rad
    return {
        "mode": mode, "variant": variant, "fleet": mission.fleet, "duration_s": mission.duration_s,
        "gravity_mps2": mission.gravity_mps2,
        "vehicles": [{"id": v.id, "mass_kg": v.mass_kg} for v in mission.vehicles],
        "edges": [list(e) for e in mission.edges], "omega": omega,
        "paper_reference": mission.compare_with_paper, "status": status, "events": events,
    }
