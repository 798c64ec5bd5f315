"""Protocol facts shared by the companion and the SITL: PX4 custom modes, SET_ATTITUDE_TARGET
type-mask bits, the release announcement, the default ports (DESIGN.md §3).

Numbers only, no I/O: both sides of a MAVLink link import them from here, so the companion and
sim_plant cannot drift apart on what a mode or a bit means.
"""
from __future__ import annotations

# PX4 main modes and AUTO sub modes (px4_custom_mode.h); HEARTBEAT.custom_mode carries the main
# mode in bits 16-23 and the sub mode in bits 24-31.
PX4_MANUAL, PX4_ALTCTL, PX4_POSCTL, PX4_AUTO, PX4_ACRO, PX4_OFFBOARD = 1, 2, 3, 4, 5, 6
PX4_AUTO_READY, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_MISSION, PX4_AUTO_RTL, PX4_AUTO_LAND = 1, 2, 3, 4, 5, 6

_MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
               7: "STABILIZED", 8: "RATTITUDE"}
_SUB_NAMES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode of PX4 main mode ``main`` and sub mode ``sub``."""
    return (main << 16) | (sub << 24)


def px4_mode(custom_mode: int) -> tuple[int, int]:
    """(main mode, sub mode) of a PX4 HEARTBEAT.custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def px4_mode_name(main: int, sub: int) -> str:
    """A readable PX4 mode name, e.g. 'OFFBOARD', 'AUTO.LOITER' (Hold), 'AUTO.LAND'."""
    name = _MAIN_NAMES.get(main, f"main{main}")
    return f"{name}.{_SUB_NAMES.get(sub, sub)}" if main == PX4_AUTO else name


# SET_ATTITUDE_TARGET.type_mask bits (MAVLink ATTITUDE_TARGET_TYPEMASK).
TYPEMASK_ROLL_RATE_IGNORE = 1
TYPEMASK_PITCH_RATE_IGNORE = 2
TYPEMASK_YAW_RATE_IGNORE = 4
TYPEMASK_THRUST_BODY_SET = 32     # not in the installed pymavlink's common.xml, but in MAVLink's
TYPEMASK_THROTTLE_IGNORE = 64
TYPEMASK_ATTITUDE_IGNORE = 128

FORCE_ARM_MAGIC = 21196.0
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces arming/disarming (PX4, MAVSDK)."""

RELEASE_COMMAND = 31010
"""MAV_CMD_USER_1: with param1 = 1, sim_plant releases its frozen fleet (mission time zero)."""
REL_MS_NAME = "REL_MS"
"""NAMED_VALUE_INT carrying the release instant (mission time zero) in time_boot_ms."""

# Ports (PX4 SITL convention): vehicle i's companion link listens on 14540 + i, its autopilot
# sends from 14580 + i, and a ground station listens on 14550.
COMPANION_PORT_BASE = 14540
AUTOPILOT_PORT_BASE = 14580
GCS_PORT = 14550
