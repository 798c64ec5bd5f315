"""Builds the plant's objects (dynamics, the autopilots' inner attitude loop) from a validated
:class:`~blf_companion.mission.Mission`: the one mapping from mission fields to plant
parameters, shared by ``sim-plant`` and the offline simulator so both fly the same numbers.
"""
from __future__ import annotations

import numpy as np

from blf_companion import frames
from blf_companion.control.attitude import InnerAttitudeLoop
from blf_companion.mission import Mission
from sim_plant.dynamics import FleetParams, FleetState, QuadcopterFleet, SensorNoise, WindModel


def fleet_params(mission: Mission) -> FleetParams:
    """Physical parameters of every vehicle, in mission order."""
    vs = mission.vehicles
    sim = mission.simulation
    rotors = sim.rotors
    max_thrust = np.array([v.max_thrust_n for v in vs])
    return FleetParams(
        mass_kg=np.array([v.mass_kg for v in vs]),
        inertia_kgm2=np.array([v.inertia_kgm2 for v in vs]),
        max_thrust_n=max_thrust if rotors.max_thrust_scale == 1.0 else rotors.max_thrust_scale * max_thrust,
        max_torque_nm=np.array([v.max_torque_nm for v in vs]),
        gravity_mps2=mission.gravity_mps2, ground_z_m=sim.ground_z_m,
        drag_n_s_per_m=sim.wind.drag_n_s_per_m, thrust_model_factor=rotors.thrust_model_factor,
        battery_voltage_sag=rotors.battery_voltage_sag,
        battery_sag_duration_s=rotors.battery_sag_duration_s or mission.duration_s)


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
