"""The simulated autopilot's settings as PX4 parameters (MAVLink parameter protocol).

Each parameter has its PX4 name and PX4's unit and maps onto one field of
:class:`sim_plant.autopilot.AutopilotParams` (or of the inner attitude loop); setting it
replaces that field at once, so the change takes effect from the next control step. All are
REAL32 (as these are in PX4), so PX4's byte-wise and C-cast encodings give the same bytes.

    name              unit   meaning                                              field
    COM_OF_LOSS_T     s      offboard setpoint loss → fail-safe Hold              offboard_loss_timeout_s
    COM_DISARM_LAND   s      landed → automatic disarm                            land_disarm_delay_s
    MIS_TAKEOFF_ALT   m      NAV_TAKEOFF default / minimum above home             takeoff_altitude_m
    RTL_RETURN_ALT    m      RTL return height above home                         rtl_return_altitude_m
    MPC_Z_VEL_MAX_UP  m/s    climb rate limit                                     climb_speed_mps
    MPC_LAND_SPEED    m/s    landing descent rate, sink rate limit                land_speed_mps
    MPC_XY_VEL_MAX    m/s    horizontal speed limit                               max_horizontal_speed_mps
    MPC_TILTMAX_AIR   deg    tilt limit                                           tilt_max_rad
    MPC_XY_P, MPC_Z_P 1/s    position → velocity gains                            position_gain_{xy,z}_1_s
    MPC_XY_VEL_P_ACC, MPC_Z_VEL_P_ACC  1/s  velocity → acceleration gains         velocity_gain_{xy,z}_1_s
    BLF_ATT_K7        1/s    attitude law gain k7 (Eq. 30; not a PX4 parameter)   InnerAttitudeLoop.k_att
    BLF_ATT_K8        1/s    attitude law gain k8 (Eq. 30)                        InnerAttitudeLoop.k_rate
    BLF_ATT_OMEGA7    rad    attitude barrier bound Omega7 (Eq. 30)               InnerAttitudeLoop.omega

PX4's own MC_*_P attitude gains belong to a different (PID) law, hence the BLF_ names for the
paper's gains. Every value must be finite and > 0 (MPC_TILTMAX_AIR < 90); a bad value is
refused and the unchanged value is sent back.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

from sim_plant.autopilot import FleetAutopilot


@dataclass(frozen=True)
class Parameter:
    """One PX4 parameter: ``name`` (≤ 16 characters), ``unit``, the autopilot field it sets
    (``field``, an AutopilotParams name, or ``loop_attribute`` of the attitude loop) and the
    factor from the field's unit to the parameter's (``scale``: value = field × scale)."""

    name: str
    unit: str
    field: str = ""
    loop_attribute: str = ""
    scale: float = 1.0
    upper: float = math.inf
    """values must be below this [parameter unit]"""


PARAMETERS = (
    Parameter("COM_OF_LOSS_T", "s", "offboard_loss_timeout_s"),
    Parameter("COM_DISARM_LAND", "s", "land_disarm_delay_s"),
    Parameter("MIS_TAKEOFF_ALT", "m", "takeoff_altitude_m"),
    Parameter("RTL_RETURN_ALT", "m", "rtl_return_altitude_m"),
    Parameter("MPC_Z_VEL_MAX_UP", "m/s", "climb_speed_mps"),
    Parameter("MPC_LAND_SPEED", "m/s", "land_speed_mps"),
    Parameter("MPC_XY_VEL_MAX", "m/s", "max_horizontal_speed_mps"),
    Parameter("MPC_TILTMAX_AIR", "deg", "tilt_max_rad", scale=180.0 / math.pi, upper=90.0),
    Parameter("MPC_XY_P", "1/s", "position_gain_xy_1_s"),
    Parameter("MPC_Z_P", "1/s", "position_gain_z_1_s"),
    Parameter("MPC_XY_VEL_P_ACC", "1/s", "velocity_gain_xy_1_s"),
    Parameter("MPC_Z_VEL_P_ACC", "1/s", "velocity_gain_z_1_s"),
    Parameter("BLF_ATT_K7", "1/s", loop_attribute="k_att"),
    Parameter("BLF_ATT_K8", "1/s", loop_attribute="k_rate"),
    Parameter("BLF_ATT_OMEGA7", "rad", loop_attribute="omega"),
)
INDEX = {p.name: k for k, p in enumerate(PARAMETERS)}


class ParameterStore:
    """The parameters of one fleet's autopilots (shared by every vehicle, as the settings are).

    ``get(index)`` → value [parameter unit]; ``set(name, value)`` → (index, error or "").
    ``on_change`` (optional) is told (name, value) after every accepted set."""

    def __init__(self, autopilot: FleetAutopilot, on_change: Callable[[str, float], None] | None = None):
        self.autopilot, self.loop, self.on_change = autopilot, autopilot.loop, on_change

    def __len__(self) -> int:
        return len(PARAMETERS)

    def get(self, index: int) -> float:
        p = PARAMETERS[index]
        raw = getattr(self.autopilot.params, p.field) if p.field else getattr(self.loop, p.loop_attribute)
        return raw * p.scale

    def index(self, name: str) -> int | None:
        return INDEX.get(name)

    def name(self, index: int) -> str:
        return PARAMETERS[index].name

    def set(self, name: str, value: float) -> tuple[int | None, str]:
        """Set parameter ``name`` to ``value`` [its unit]; returns (its index or None, the
        reason it was refused or "")."""
        index = INDEX.get(name)
        if index is None:
            return None, f"unknown parameter {name}"
        p = PARAMETERS[index]
        if not (math.isfinite(value) and 0.0 < value < p.upper):
            bound = "" if math.isinf(p.upper) else f" and < {p.upper:g}"
            return index, f"{name}: must be > 0{bound} [{p.unit}], got {value:g}"
        raw = value / p.scale
        if p.field:
            self.autopilot.params = dataclasses.replace(self.autopilot.params, **{p.field: raw})
        else:
            setattr(self.loop, p.loop_attribute, float(raw))
        if self.on_change is not None:
            self.on_change(name, value)
        return index, ""
