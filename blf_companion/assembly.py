"""Builds the control core's objects from a validated :class:`Mission`.

The one place where mission config fields become controller parameters, shared by the companion
and the offline simulator, so both fly the same numbers (the plant's builders, from the same
mission, are :mod:`sim_plant.build`).
"""
from __future__ import annotations

from .control.delay import DelayCompensator, VehicleModel
from .control.dmpc import DMPC, DmpcController, DmpcParams
from .control.formation import VARIANTS as BLF_VARIANTS
from .control.formation import AxisParams, FormationController, VehicleLawParams
from .control.hover_thrust import HoverThrustMap
from .mission import Mission
from .neighbours import Plausibility

CONTROLLER_VARIANTS = (*BLF_VARIANTS, DMPC)
"""every ``controller.variant``: the BLF laws (control/formation.py) and the DMPC baseline (control/dmpc.py)"""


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


def dmpc_params(mission: Mission, vehicle_id: int) -> DmpcParams:
    """The per-vehicle DMPC parameters: limits as the BLF laws', offsets to every graph
    neighbour, tuning from ``controller.dmpc``."""
    ctrl = mission.controller
    vehicle = mission.vehicle(vehicle_id)
    offsets = {j: tuple(float(x) for x in vehicle.offset_m - mission.vehicle(j).offset_m)
               for j in mission.neighbours(vehicle_id)}
    return DmpcParams(
        vehicle_id=vehicle_id, neighbour_offsets=offsets,
        omega_track_m=tuple(ctrl.axes[a].omega_track_m for a in ("x", "y", "z")),
        omega_pair_m=tuple(ctrl.axes[a].omega_pair_m for a in ("x", "y", "z")),
        mass_kg=vehicle.mass_kg, gravity_mps2=mission.gravity_mps2, max_thrust_n=vehicle.max_thrust_n,
        tilt_max_rad=ctrl.tilt_max_rad, yaw_rad=ctrl.yaw_rad, **ctrl.dmpc)


def formation_controller(mission: Mission, vehicle_id: int,
                         variant: str | None = None) -> FormationController | DmpcController:
    """A fresh per-vehicle controller for ``variant`` (default: the mission's): a BLF law, or the
    DMPC baseline (which also takes the neighbours' plans and gives its own: flight.py)."""
    if (variant or mission.controller.variant) == DMPC:
        return DmpcController(dmpc_params(mission, vehicle_id))
    return FormationController(law_params(mission, vehicle_id, variant))


def neighbour_plausibility(mission: Mission) -> Plausibility:
    """The physics every neighbour's states are checked against (companion.plausibility): the
    acceleration bound is the fleet's largest thrust/mass plus gravity, times accel_margin."""
    limits = mission.companion.plausibility
    accel = max(v.max_thrust_n / v.mass_kg for v in mission.vehicles) + mission.gravity_mps2
    return Plausibility(max_speed_mps=limits["max_speed_mps"], max_accel_mps2=limits["accel_margin"] * accel,
                        position_tolerance_m=limits["position_tolerance_m"],
                        velocity_tolerance_mps=limits["velocity_tolerance_mps"],
                        jitter_s=limits["jitter_s"], faulty_after=limits["faulty_after"])
def hover_thrust_map(mission: Mission, vehicle_id: int) -> HoverThrustMap | None:
    """The vehicle's in-flight hover-thrust map (companion.hover_thrust), or None when the
    mission keeps the fixed u1 / max_thrust_n map."""
    settings = mission.companion.hover_thrust
    if not settings.estimate:
        return None
    vehicle = mission.vehicle(vehicle_id)
    return HoverThrustMap(vehicle.mass_kg, mission.gravity_mps2, vehicle.max_thrust_n,
                          settings.initial, settings.process_noise)


def delay_compensator(mission: Mission, vehicle_id: int) -> DelayCompensator | None:
    """The vehicle's delay compensation (companion.delay_compensation; None: off). Its model's
    attitude time constant is the command filter's 2ζ/ω_n, its rate limit the filter's."""
    setting = mission.companion.delay_compensation
    if setting == "off":
        return None
    att = mission.controller.attitude
    model = VehicleModel(mission.vehicle(vehicle_id).mass_kg, mission.gravity_mps2,
                         2.0 * att.filter_damping / att.filter_natural_freq_rad_s, att.filter_max_rate_rad_s)
    return DelayCompensator(model, None if setting == "auto" else setting)


def run_info(mission: Mission, *, mode: str, variant: str, status: str, events: list) -> dict:
    """The run.json description of a run of this mission (see runlog.RUN_INFO_KEYS)."""
    ctrl = mission.controller
    omega = {a: {"track_m": ctrl.axes[a].omega_track_m, "pair_m": ctrl.axes[a].omega_pair_m}
             for a in ("x", "y", "z")}
    omega["attitude_rad"] = ctrl.attitude.omega_rad
    return {
        "mode": mode, "variant": variant, "fleet": mission.fleet, "duration_s": mission.duration_s,
        "join_s": mission.companion.join_s,
        "gravity_mps2": mission.gravity_mps2,
        "vehicles": [{"id": v.id, "mass_kg": v.mass_kg} for v in mission.vehicles],
        "edges": [list(e) for e in mission.edges], "omega": omega,
        "paper_reference": mission.compare_with_paper, "status": status, "events": events,
    }
