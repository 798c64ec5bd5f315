"""Mission file: YAML -> typed, frozen, validated configuration.

``load_mission(path)`` reads a mission YAML (see ``configs/paper_3quads.yaml`` for an annotated
example) and returns a :class:`Mission`. Problems raise :class:`MissionError`; it carries every
problem found (``problems``, ``lines()``), each one line naming the file, the key path and the
reason (``str`` is the first)::

    configs/x.yaml: controller.gains.z.k_pos: must be > 0 (got -1)
    configs/x.yaml: vehicles[2].mass_kg: missing required key (give it here or in vehicle_defaults)

Every schema problem is found in one pass; the cross-field checks run once the schema holds.
A key a vehicle inherits from ``vehicle_defaults`` is named there: its problem is reported once,
at ``vehicle_defaults.<key>``.

How it works, in three steps:

1. ``SCHEMA`` (below) declares every key: its check, its default (or that it is required), and the
   nesting. A generic walk applies it, rejecting unknown keys and wrong types, and returns the
   *resolved* document (plain data, defaults filled in; kept as ``Mission.raw``).
   Adding a key is one line in ``SCHEMA``, e.g. ``"neighbour_timeout_s": Key(positive, 0.5),``
   (a key without a default is required), plus the field on the typed dataclass it feeds.
2. Cross-field checks that a schema cannot express: loop rates that divide the physics rate,
   unique vehicle ids, the graph (unknown vehicles, self-loops, duplicates, connectivity), the
   reference, hover thrust.
3. The typed objects are built and the BLF precondition (Theorems 1 and 2: the initial errors must
   lie inside the barrier sets) is checked for the configured initial state (unless
   ``companion.join_s`` > 0: then the reference starts where each vehicle hovers).

Frames: positions and velocities ENU world, body quantities FLU body, Euler angles ZYX (roll about
x, pitch about y, yaw about z). Angles are degrees in the YAML, radians in the typed objects.
"""

from __future__ import annotations

import copy
import dataclasses
import enum
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import yaml

from blf_companion import frames
from blf_companion.control.delay import MAX_DELAY_S
from blf_companion.protocol import COMPANION_PORT_BASE
from blf_companion.trajectory import Helix, Hover, Line, Offset, Trajectory, Waypoints

AXES = ("x", "y", "z")
"""Position axes in ENU array order (paper indices 3, 5, 1)."""



class MissionError(ValueError):
    """An invalid mission file: ``source``, ``path`` and ``reason`` of its first problem and
    ``problems``, every problem found (MissionErrors of one problem each, itself when alone).
    ``str`` is the first problem's line, ``<file>: <key path>: <reason>``; :meth:`lines` all."""

    def __init__(self, source: str, path: str, reason: str, problems: list[MissionError] | None = None):
        self.source, self.path = source, path
        self.reason = " ".join(reason.split())  # always one line
        self.problems = list(problems) if problems else [self]
        super().__init__(f"{source}: {path}: {self.reason}" if path else f"{source}: {self.reason}")

    def lines(self) -> list[str]:
        """One line per problem."""
        return [str(p) for p in self.problems]

    @classmethod
    def of(cls, problems: list[MissionError]) -> MissionError:
        """One error carrying all ``problems`` (at least one)."""
        first = problems[0]
        return problems[0] if len(problems) == 1 else cls(first.source, first.path, first.reason, problems)


# ---------------------------------------------------------------------------------------------
# Typed configuration
# ---------------------------------------------------------------------------------------------


def _frozen_array(values: Any) -> np.ndarray:
    array = np.array(values, dtype=float)
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class AxisConfig:
    """Gains and barrier bounds of one position axis (paper: z -> k1, k2, Omega1; x -> k3, k4,
    Omega3; y -> k5, k6, Omega5)."""

    k_pos: float
    """position-stage gain k1 / k3 / k5 [1/s]"""
    k_vel: float
    """velocity-stage gain k2 / k4 / k6 [1/s]"""
    omega_track_m: float
    """tracking barrier bound Omega_id: |e_i| must stay below it [m]"""
    omega_pair_m: float
    """inter-agent barrier bound Omega_ij: |e_i - e_j| must stay below it [m] (E4)"""


@dataclass(frozen=True)
class AttitudeConfig:
    """Attitude law (Theorem 3, Eq. 30) and the command filter that differentiates eta_d (E6)."""

    k_att: float
    """attitude-stage gain k7 [1/s]"""
    k_rate: float
    """rate-stage gain k8 [1/s]"""
    omega_rad: float
    """attitude barrier bound Omega7 on ||eta - eta_d|| [rad]"""
    filter_natural_freq_rad_s: float
    """natural frequency of the 2nd-order command filter (Farrell et al. 2009) [rad/s]"""
    filter_damping: float
    """damping ratio of that filter [-]"""
    filter_max_rate_rad_s: float
    """rate limit of the filtered attitude reference [rad/s]"""
    filter_max_acc_fraction: float
    """acceleration limit of the filtered reference, as a fraction of max torque / inertia [-]"""


@dataclass(frozen=True)
class ControllerConfig:
    """The formation law: variant, attitude targets, per-axis and attitude settings."""

    variant: str
    """'compensated' (saturation-aware, control/compensated.py), 'regularized' (alpha = v_d - k1*A) or
    'paper' (alpha = v_d - k1*e^2/A, Eq. 17); see E5"""
    yaw_rad: float
    """desired yaw psi_d [rad; ENU: 0 = east, counter-clockwise positive]"""
    tilt_max_rad: float
    """limit on the desired roll and pitch [rad]"""
    axes: Mapping[str, AxisConfig]
    """'x', 'y', 'z' -> that axis's gains and barrier bounds (read-only mapping)"""
    attitude: AttitudeConfig
    pair_weight: float = 0.5
    """compensated variant: weight c of the inter-agent barriers in V1 [-]"""
    observer_gain_1_s: float = 2.0
    """compensated variant: disturbance-observer gain l [1/s]; 0 = no observer"""
    max_disturbance_mps2: float = 3.0
    """compensated variant: clamp on each component of the disturbance estimate [m/s^2]"""
    shaping_speed_mps: float = 0.5
    """compensated variant: bound V of the saturated shaping term V tanh(k1 A / V) [m/s]; 0 = k1 A"""
    dmpc: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    """dmpc variant: controller.dmpc as resolved, keys = control.dmpc.DmpcParams' tuning fields"""


@dataclass(frozen=True)
class RatesConfig:
    """Loop rates."""

    control_hz: float
    """companion position-loop (formation law) rate [Hz]"""
    attitude_hz: float
    """autopilot attitude-loop rate [Hz]"""
    physics_hz: float
    """simulator integration rate [Hz]"""


@dataclass(frozen=True, eq=False)
class InitialState:
    """A vehicle's state at mission time 0 (simulator start / precondition check)."""

    position_m: np.ndarray
    """position (3,) [m; ENU world]"""
    velocity_mps: np.ndarray
    """velocity (3,) [m/s; ENU world]"""
    euler_rad: np.ndarray
    """(roll, pitch, yaw) (3,) [rad; ZYX, ENU world / FLU body]"""
    body_rate_rad_s: np.ndarray
    """angular velocity (3,) [rad/s; FLU body]"""


@dataclass(frozen=True)
class ZenohConfig:
    """How one vehicle's companion opens its zenoh session (blf_companion.bus.BusConfig)."""

    listen: tuple[str, ...]
    """endpoints to listen on, e.g. ('tcp/127.0.0.1:7447',); empty: none (or the config file's)"""
    connect: tuple[str, ...]
    """endpoints to connect to (other vehicles, or a router)"""
    config_file: str | None
    """zenoh JSON5 config (TLS, user/password, access control) passed through as is; None: none"""
    mode: str | None
    """'peer' | 'client' | 'router'; None: the config file's, else zenoh's default (peer)"""


@dataclass(frozen=True, eq=False)
class VehicleConfig:
    """One quadcopter of the fleet."""

    id: int
    """vehicle id (positive, unique); names it in the graph and in Zenoh keys"""
    mavlink_system_id: int
    """MAVLink system id (1..255); defaults to ``id``"""
    offset_m: np.ndarray
    """formation offset from the virtual centre (3,) [m; ENU world]"""
    initial: InitialState
    mass_kg: float
    """mass [kg]"""
    inertia_kgm2: np.ndarray
    """principal inertia (Ixx, Iyy, Izz) (3,) [kg m^2; FLU body]"""
    max_thrust_n: float
    """maximum collective thrust [N]; maps newtons to MAVLink's normalised thrust"""
    max_torque_nm: np.ndarray
    """torque limits about body x, y, z (3,) [N m; FLU body]"""
    autopilot_url: str
    """its autopilot's link URL (MAVSDK's or pymavlink's form, blf_companion.link_urls); default
    udpin:127.0.0.1:<14540 + index>"""
    zenoh: ZenohConfig
    signing_key_file: str | None
    """MAVLink 2 signing key (32 raw bytes or 64 hex digits); None: $BLF_MAVLINK_KEY_FILE or
    $BLF_MAVLINK_KEY if set, else no signing"""
    ekf_origin_offset_m: np.ndarray
    """sim-plant only: where this vehicle's EKF (LOCAL_POSITION_NED) origin lies (3,) [m; ENU
    world]; (0, 0, 0): at the plant's datum, shared with the others"""


@dataclass(frozen=True)
class CompanionConfig:
    """How each blf-companion flies the mission (phases, fail-safes, logs)."""

    log_dir: str | None
    """run folder for logs; None: runs/<fleet>"""
    neighbour_timeout_s: float
    """a neighbour silent this long [s; wall clock] counts as lost"""
    neighbour_loss_policy: LossPolicy
    """on a lost (or stopped) neighbour: 'hold' (autopilot Hold), 'land', or 'continue' (drop
    that neighbour's barrier terms)"""
    start: StartMode
    """mission time zero: 'plant' (the autopilot's REL_MS release, sim_plant), 'bus' (agreed on
    blf/<fleet>/mission/start), 'auto' (plant if the autopilot announces releases, else bus)"""
    start_delay_s: float
    """bus start: time zero is announced this far in the future [s] so every vehicle hears it"""
    takeoff_altitude_m: float | None
    """climb this far above the start point (MAV_CMD_NAV_TAKEOFF) before offboard [m]; None: no
    takeoff (the vehicle is already in the air, e.g. a sim_plant in-flight spawn)"""
    join_s: float
    """blend the reference from the hover point into the formation over this time [s]; 0: none"""
    end_action: HandBack
    """after duration_s: 'land' (then wait for the disarm) or 'hold'"""
    stop_action: HandBack
    """on SIGINT / SIGTERM in flight: 'hold' or 'land'"""
    require_log: bool
    """refuse to fly (before commanding anything) when this vehicle's controller log or tlog
    cannot be written, like PX4's COM_ARM_SDCARD; False: fly, count what the log lost"""
    link_timeout_s: float
    """autopilot silent this long [s] -> stop streaming, wait for it or exit (link_loss)"""
    link_loss: LinkLoss
    """'wait' (re-establish the link when heartbeats return) or 'exit'"""
    connect_timeout_s: float
    """give up if no autopilot heartbeat arrives within this time [s]"""
    fleet_timeout_s: float
    """give up if the fleet is not ready and started within this time [s]"""
    land_timeout_s: float
    """end_action land: stop waiting for the disarm after this time [s]"""
    margin_warning: float
    """warn when the smallest barrier margin (Omega - d)/Omega falls below this [-]"""
    delay_compensation: str | float
    """the MAVLink round trip the law predicts the state over (control/delay.py): 'auto' (measured:
    twice the telemetry's age on the autopilot clock), 'off', or a fixed value [s]"""
    fleet_key_file: str | None
    """file of the fleet key that authenticates neighbour records (record_seal); None: the
    environment's ($BLF_FLEET_KEY_FILE / $BLF_FLEET_KEY), else records are unauthenticated"""
    plausibility: dict
    """limits a neighbour's successive states must respect (assembly.neighbour_plausibility):
    max_speed_mps [m/s], accel_margin [-] on thrust/mass + g, position_tolerance_m [m],
    velocity_tolerance_mps [m/s], jitter_s [s], faulty_after [samples in a row]"""
    hover_thrust: HoverThrustConfig
    """the newtons-to-command map: learnt in flight, or fixed by max_thrust_n"""


@dataclass(frozen=True)
class HoverThrustConfig:
    """``companion.hover_thrust``: the in-flight hover-thrust estimator (control/hover_thrust.py)."""

    estimate: bool
    """map u1 [N] to the normalised command through the estimated hover thrust h (h·u1/(m g));
    False: u1 / max_thrust_n, today's fixed map"""
    initial: float | None
    """h before it is learnt [-] (PX4's MPC_THR_HOVER); None: m g / max_thrust_n"""
    process_noise: float
    """how fast h may drift [-/s] (PX4's HTE_HT_NOISE, 0.0036 there; the default 0.02 follows a
    battery sagging over minutes with a lag of about 1 % of full command)"""


@dataclass(frozen=True, eq=False)
class WindConfig:
    """Wind acting on every simulated vehicle."""

    mean_mps: np.ndarray
    """mean wind velocity (3,) [m/s; ENU world]"""
    gust_std_mps: float
    """standard deviation of the gust (first-order Gauss-Markov) per axis [m/s]"""
    gust_tau_s: float
    """gust correlation time [s]"""
    drag_n_s_per_m: float
    """linear drag coefficient on the air-relative velocity [N s/m]"""


@dataclass(frozen=True)
class SensorNoiseConfig:
    """White noise the simulator adds to telemetry (standard deviations, per axis)."""

    position_std_m: float
    """[m]"""
    velocity_std_mps: float
    """[m/s]"""
    attitude_std_rad: float
    """[rad]"""
    rate_std_rad_s: float
    """[rad/s]"""


class StartMode(enum.StrEnum):
    """How a companion learns mission time zero (``companion.start``)."""

    AUTO = "auto"      # PLANT if the autopilot announces a release, else BUS
    PLANT = "plant"    # the autopilot's release (sim_plant's REL_MS)
    BUS = "bus"        # agreed on blf/<fleet>/mission/start (announced by the lowest vehicle id)


class HandBack(enum.StrEnum):
    """What the autopilot is told to do when the companion gives the vehicle back."""

    HOLD = "hold"      # PX4 AUTO.LOITER
    LAND = "land"      # PX4 AUTO.LAND (then the disarm)


class LossPolicy(enum.StrEnum):
    """``companion.neighbour_loss_policy``: what a lost neighbour makes the vehicle do."""

    HOLD = "hold"
    LAND = "land"
    CONTINUE = "continue"  # fly on without that neighbour's barrier terms


class LinkLoss(enum.StrEnum):
    """``companion.link_loss``: what a silent autopilot makes the companion do."""

    WAIT = "wait"      # stop streaming, wait for its heartbeat (its own fail-safe has the vehicle)
    EXIT = "exit"


class FaultKind(enum.StrEnum):
    """Faults the offline simulator can inject (``simulation.faults``, ``blf-fleet simulate --fault``)."""

    COMPANION_DIES = "companion_dies"      # the vehicle's companion stops dead (as SIGKILL): no
                                           # setpoints, no state records, its liveliness token gone
    AUTOPILOT_SILENT = "autopilot_silent"  # the companion-autopilot link carries nothing, both ways,
                                           # for ``for_s`` seconds
    NEIGHBOUR_SILENT = "neighbour_silent"  # the vehicle's neighbour link carries nothing, both ways,
                                           # for ``for_s`` seconds (a radio out of range; its session
                                           # and liveliness token stay): offline only


TIMED_FAULTS = (FaultKind.AUTOPILOT_SILENT, FaultKind.NEIGHBOUR_SILENT)
"""fault kinds that last ``for_s`` seconds"""


@dataclass(frozen=True)
class FaultConfig:
    """One injected fault."""

    kind: FaultKind
    vehicle: int
    """vehicle id it strikes"""
    at_s: float
    """mission time it strikes [s]"""
    for_s: float
    """how long it lasts [s] (inf: for good)"""


@dataclass(frozen=True)
class NeighbourLinkConfig:
    """The offline simulator's neighbour network (the SITL's is the real Zenoh one), impaired by
    sim_plant.impairment's model (its module doc: the order of the draws)."""

    delay_s: float
    """added to every state record's delivery, on top of the one control period it takes [s]"""
    drop_probability: float
    """each record to each receiver is lost with this probability [-]"""
    jitter_s: float = 0.0
    """extra delay drawn uniform in [0, jitter_s] per record and receiver [s] (reorders records)"""
    duplicate_probability: float = 0.0
    """a record is delivered twice with this probability [-]"""
    reorder_probability: float = 0.0
    """a record is held back ``reorder_hold_s`` more with this probability [-]"""
    reorder_hold_s: float = 0.02
    """[s]"""


class LinkDirection(enum.StrEnum):
    """``simulation.mavlink_link.direction``: which way the impairment acts."""

    BOTH = "both"
    UPLINK = "uplink"        # companion -> autopilot (setpoints, commands): held on receive
    DOWNLINK = "downlink"    # autopilot -> companion (telemetry, acknowledgements)


@dataclass(frozen=True)
class MavlinkLinkConfig:
    """``simulation.mavlink_link``: sim-plant impairs each chosen vehicle's MAVLink link with
    sim_plant.impairment's model, per datagram, each direction drawn on its own seeded stream
    (in wall time: latency [s of wall time]); the offline simulator its telemetry and setpoints
    (in plant time). Outages: ``simulation.faults`` of kind ``autopilot_silent``, which the
    plant honours too."""

    delay_s: float
    """one-way latency [s]"""
    drop_probability: float
    """each datagram is lost with this probability [-]"""
    jitter_s: float
    """extra latency uniform in [0, jitter_s] per datagram [s]"""
    duplicate_probability: float
    """a datagram is delivered twice with this probability [-]"""
    reorder_probability: float
    """a datagram is held back ``reorder_hold_s`` more with this probability [-]"""
    reorder_hold_s: float
    """[s]"""
    queue_limit: int
    """datagrams held at once per vehicle and direction, at most (more are lost, counted)"""
    direction: LinkDirection
    vehicles: tuple[int, ...] | None
    """vehicle ids whose link is impaired; None: every vehicle"""


@dataclass(frozen=True, eq=False)
class SimulationConfig:
    """Options of the offline simulator and of the SITL plant."""

    seed: int
    """random seed (gusts, noise, record drops)"""
    ground_z_m: float | None
    """height of the ground [m; ENU world]; None = no ground"""
    wind: WindConfig
    sensor_noise: SensorNoiseConfig
    neighbour_link: NeighbourLinkConfig
    mavlink_link: MavlinkLinkConfig
    """the MAVLink links' impairment: sim-plant's (every datagram), the offline simulator's
    (telemetry and setpoints; its commands pass unimpaired)"""
    faults: tuple[FaultConfig, ...]
    """injected by the offline simulator; sim-plant injects the ``autopilot_silent`` ones too"""
    rotors: RotorConfig
    """what the plant's rotors give for a command (defaults: ideal, today's numbers)"""


@dataclass(frozen=True)
class RotorConfig:
    """``simulation.rotors``: the simulated rotors' thrust against the autopilot's command."""

    thrust_model_factor: float
    """the motors' thrust curve f (PX4's THR_MDL_FAC), uncompensated: thrust = max((1-f)u + f u^2) [-]"""
    max_thrust_scale: float
    """the rotors' real maximum thrust / each vehicle's max_thrust_n [-] (1: the file is right)"""
    battery_voltage_sag: float
    """fraction of the battery voltage lost, linearly, over battery_sag_duration_s [-]; thrust ~ V^2"""
    battery_sag_duration_s: float | None
    """[s of plant time]; None: the mission's duration_s"""


@dataclass(frozen=True, eq=False)
class Mission:
    """A validated mission. Build it with :func:`load_mission`."""

    source: str
    """the file it was read from"""
    fleet: str
    """fleet name ([a-z0-9_-]+), used in Zenoh keys ``blf/<fleet>/...``"""
    duration_s: float
    """tracking duration [s]"""
    gravity_mps2: float
    """gravitational acceleration g [m/s^2]"""
    compare_with_paper: bool
    """the paper's own scenario: reports put the paper's Table 1 beside the run"""
    autopilots: str
    """'sitl': ``blf-fleet run`` starts the bundled sim-plant; 'external': the vehicles'
    ``autopilot_url`` point at autopilots already running (PX4 SITL, real vehicles)"""
    controller: ControllerConfig
    rates: RatesConfig
    edges: tuple[tuple[int, int], ...]
    """undirected communication graph as sorted (i, j) pairs of vehicle ids, i < j"""
    reference: Trajectory
    """the formation's virtual centre p_c(t) [m; ENU world], t = mission time [s]"""
    vehicles: tuple[VehicleConfig, ...]
    simulation: SimulationConfig
    companion: CompanionConfig
    frame_origin: frames.Geodetic | None
    """the fleet frame's geodetic origin (``frame.origin``): every position of the mission is ENU
    at it and each companion converts its autopilot's local positions into it; None: the
    autopilots' local frames are used as they are (they must share one origin)"""
    raw: dict = field(repr=False)
    notes: tuple[str, ...] = ()
    """one-line remarks of the validation, e.g. a value it implied (``validate`` prints them)"""
    """the resolved config as plain data (defaults filled in), e.g. to write a run's config.yaml"""

    @property
    def vehicle_ids(self) -> tuple[int, ...]:
        """Ids of all vehicles, in file order."""
        return tuple(vehicle.id for vehicle in self.vehicles)

    def vehicle(self, vehicle_id: int) -> VehicleConfig:
        """The vehicle with this id (KeyError if none)."""
        for vehicle in self.vehicles:
            if vehicle.id == vehicle_id:
                return vehicle
        raise KeyError(f"no vehicle {vehicle_id} in {self.source} (ids: {self.vehicle_ids})")

    def neighbours(self, vehicle_id: int) -> tuple[int, ...]:
        """Sorted ids of the vehicles sharing a graph edge with this one (the paper's N_i)."""
        self.vehicle(vehicle_id)  # KeyError for an unknown id
        return tuple(sorted({j if i == vehicle_id else i
                             for i, j in self.edges if vehicle_id in (i, j)}))

    def vehicle_reference(self, vehicle_id: int) -> Trajectory:
        """This vehicle's reference p_d,i(t) = p_c(t) + offset_i [m; ENU world]."""
        return Offset(self.reference, self.vehicle(vehicle_id).offset_m)


# ---------------------------------------------------------------------------------------------
# Schema: value checks and the declarative key tree
# ---------------------------------------------------------------------------------------------


class _Invalid(Exception):
    """A value failed its check; ``subpath`` locates it inside the value (e.g. ``[1]``)."""

    def __init__(self, reason: str, subpath: str = ""):
        super().__init__(reason)
        self.reason, self.subpath = reason, subpath


def _describe(value: Any) -> str:
    """'string 'abc'', 'list', 'null', ... for error messages, in YAML's vocabulary."""
    if value is None:
        return "null"
    kinds = {bool: "boolean", int: "integer", float: "number", str: "string"}
    if type(value) in kinds:
        return f"{kinds[type(value)]} {value!r}"
    return {dict: "mapping", list: "list"}.get(type(value), type(value).__name__)


def number(*, gt: float | None = None, ge: float | None = None,
           lt: float | None = None, le: float | None = None) -> Callable[[Any], float]:
    """A finite real number within the given bounds."""
    def check(value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _Invalid(f"expected a number, got {_describe(value)}")
        if not math.isfinite(value):
            raise _Invalid(f"must be finite (got {value})")
        if gt is not None and not value > gt:
            raise _Invalid(f"must be > {gt:g} (got {value})")
        if ge is not None and not value >= ge:
            raise _Invalid(f"must be >= {ge:g} (got {value})")
        if lt is not None and not value < lt:
            raise _Invalid(f"must be < {lt:g} (got {value})")
        if le is not None and not value <= le:
            raise _Invalid(f"must be <= {le:g} (got {value})")
        return float(value)
    bounds = {"exclusiveMinimum": gt, "minimum": ge, "exclusiveMaximum": lt, "maximum": le}
    return _described(check, {"type": "number", **{k: v for k, v in bounds.items() if v is not None}})


def _described(check: Callable[[Any], Any], json_schema: dict) -> Callable[[Any], Any]:
    """``check`` with the JSON Schema of the values it accepts attached (:func:`json_schema`)."""
    check.json_schema = json_schema
    return check


def fault_entry(value: Any) -> dict:
    """One ``simulation.faults`` entry: {kind, vehicle, at_s[, for_s]} (for_s: autopilot_silent only)."""
    if not isinstance(value, dict):
        raise _Invalid(f"expected a mapping, got {_describe(value)}")
    unknown = set(value) - {"kind", "vehicle", "at_s", "for_s"}
    if unknown:
        raise _Invalid(f"unknown key(s) {sorted(unknown)}")
    kinds = [k.value for k in FaultKind]
    entry = {"kind": choice(*kinds)(value.get("kind")), "vehicle": integer(ge=1)(value.get("vehicle")),
             "at_s": number(ge=0)(value.get("at_s"))}
    if entry["kind"] in TIMED_FAULTS:
        entry["for_s"] = number(gt=0)(value.get("for_s"))
    elif "for_s" in value:
        raise _Invalid(f"for_s applies to {' and '.join(k.value for k in TIMED_FAULTS)} only")
    return entry


fault_entry.json_schema = {
    "type": "object", "additionalProperties": False, "required": ["kind", "vehicle", "at_s"],
    "properties": {"kind": {"enum": [k.value for k in FaultKind]}, "vehicle": {"type": "integer", "minimum": 1},
                   "at_s": {"type": "number", "minimum": 0},
                   "for_s": {"type": "number", "exclusiveMinimum": 0,
                             "description": f"{' and '.join(k.value for k in TIMED_FAULTS)} only"}}}


def integer(*, ge: int | None = None, le: int | None = None) -> Callable[[Any], int]:
    """An integer within the given bounds (booleans are not integers here)."""
    def check(value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _Invalid(f"expected an integer, got {_describe(value)}")
        if (ge is not None and value < ge) or (le is not None and value > le):
            raise _Invalid(f"must be in {ge if ge is not None else '-inf'}.."
                           f"{le if le is not None else 'inf'} (got {value})")
        return value
    bounds = {"minimum": ge, "maximum": le}
    return _described(check, {"type": "integer", **{k: v for k, v in bounds.items() if v is not None}})


def text(pattern: str) -> Callable[[Any], str]:
    """A string matching the regular expression ``pattern`` in full."""
    def check(value: Any) -> str:
        if not isinstance(value, str):
            raise _Invalid(f"expected a string, got {_describe(value)}")
        if not re.fullmatch(pattern, value):
            raise _Invalid(f"must match {pattern} (got {value!r})")
        return value
    return _described(check, {"type": "string", "pattern": f"^(?:{pattern})$"})


def choice(*options: str) -> Callable[[Any], str]:
    """One of the given strings."""
    def check(value: Any) -> str:
        if not isinstance(value, str) or value not in options:
            raise _Invalid(f"must be one of {', '.join(options)} (got {_describe(value)})")
        return value
    return _described(check, {"enum": list(options)})


def delay_setting(value: Any) -> str | float:
    """``companion.delay_compensation``: 'auto' (measured), 'off', or a fixed round trip [s] in
    [0, control.delay.MAX_DELAY_S]."""
    if value in ("auto", "off"):
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= MAX_DELAY_S:
        raise _Invalid(f"must be auto, off or a round trip in seconds within [0, {MAX_DELAY_S:g}] "
                       f"(got {_describe(value)})")
    return float(value)


delay_setting.json_schema = {"anyOf": [{"enum": ["auto", "off"]},
                                       {"type": "number", "minimum": 0, "maximum": MAX_DELAY_S}]}


def boolean(value: Any) -> bool:
    """true or false."""
    if not isinstance(value, bool):
        raise _Invalid(f"expected true or false, got {_describe(value)}")
    return value


boolean.json_schema = {"type": "boolean"}


def nullable(check: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """null, or a value passing ``check``."""
    return _described(lambda value: None if value is None else check(value),
                      {"anyOf": [{"type": "null"}, check.json_schema]})


def list_of(item: Callable[[Any], Any], *, length: int | None = None,
            min_length: int = 0) -> Callable[[Any], list]:
    """A list whose items pass ``item``; exactly ``length`` items if given, else >= min_length."""
    def check(value: Any) -> list:
        if not isinstance(value, list):
            raise _Invalid(f"expected a list, got {_describe(value)}")
        if length is not None and len(value) != length:
            raise _Invalid(f"expected {length} items, got {len(value)}")
        if len(value) < min_length:
            raise _Invalid(f"expected at least {min_length} items, got {len(value)}")
        checked = []
        for index, entry in enumerate(value):
            try:
                checked.append(item(entry))
            except _Invalid as error:
                raise _Invalid(error.reason, f"[{index}]{error.subpath}") from None
        return checked
    sizes = {"minItems": length, "maxItems": length} if length is not None else (
        {"minItems": min_length} if min_length else {})
    return _described(check, {"type": "array", "items": item.json_schema, **sizes})


finite = number()
positive = number(gt=0)
non_negative = number(ge=0)
vector3 = list_of(finite, length=3)
positive_vector3 = list_of(positive, length=3)


_REQUIRED = object()
_ABSENT = object()


@dataclass(frozen=True)
class Key:
    """A leaf key: its value check and its default (``_REQUIRED`` if it must be given)."""

    check: Callable[[Any], Any]
    default: Any = _REQUIRED


@dataclass(frozen=True)
class Section:
    """A mapping of known keys. ``partial``: a template (``vehicle_defaults``) whose keys are all
    optional and get no defaults filled in."""

    keys: Mapping[str, Key | Section | Tagged | ListOf]
    partial: bool = False


@dataclass(frozen=True)
class Tagged:
    """A mapping whose ``tag`` key (e.g. ``type``) selects which Section applies to the rest."""

    tag: str
    options: Mapping[str, Section]


@dataclass(frozen=True)
class ListOf:
    """A required list of entries, each checked against ``item``."""

    item: Section
    min_length: int = 1


GROUND_TOLERANCE_M = 0.01
"""a ground start's vehicles stand within this of simulation.ground_z_m [m]"""
DEFAULT_RATES_HZ = {"control_hz": 100.0, "attitude_hz": 500.0, "physics_hz": 500.0}
"""the loops' rates when a mission gives none (the SITL's defaults too)"""
_GAINS = Section({"k_pos": Key(positive), "k_vel": Key(positive)})
_OMEGA = Section({"track_m": Key(positive), "pair_m": Key(positive)})
_ZERO3 = [0.0, 0.0, 0.0]
_LINK_IMPAIRMENT = {  # sim_plant.impairment's keys beyond delay and loss, shared by both links
    "jitter_s": Key(non_negative, 0.0),
    "duplicate_probability": Key(number(ge=0, lt=1), 0.0),
    "reorder_probability": Key(number(ge=0, lt=1), 0.0),
    "reorder_hold_s": Key(positive, 0.02),
}
_VEHICLE_BODY = {  # the keys ``vehicle_defaults`` may give for every vehicle
    "offset_m": Key(vector3, _ZERO3),
    "initial": Section({
        "position_m": Key(vector3),
        "velocity_mps": Key(vector3, _ZERO3),
        "euler_deg": Key(vector3, _ZERO3),
        "body_rate_deg_s": Key(vector3, _ZERO3),
    }),
    "mass_kg": Key(positive),
    "inertia_kgm2": Key(positive_vector3),
    "max_thrust_n": Key(positive),
    "max_torque_nm": Key(positive_vector3),
    "zenoh": Section({"listen": Key(list_of(text(r"\S+")), []),
                      "connect": Key(list_of(text(r"\S+")), []),
                      "config_file": Key(nullable(text(r".+")), None),
                      "mode": Key(nullable(choice("peer", "client", "router")), None)}),
    "signing_key_file": Key(nullable(text(r".+")), None),
    "ekf_origin_offset_m": Key(vector3, _ZERO3),    # sim-plant: this vehicle's own EKF origin [m; ENU]
}

SCHEMA = Section({
    "fleet": Key(text(r"[a-z0-9_-]+")),
    "duration_s": Key(positive),
    "gravity_mps2": Key(positive, 9.81),
    "compare_with_paper": Key(boolean, False),   # report shows the paper's Table 1 beside the run
    "autopilots": Key(choice("sitl", "external"), "sitl"),  # blf-fleet run: start sim-plant, or not
    # The fleet frame: [latitude deg, longitude deg, altitude m AMSL], or null (local frames as they are)
    "frame": Section({"origin": Key(nullable(vector3), None)}),
    "controller": Section({
        "variant": Key(choice("compensated", "regularized", "paper", "dmpc"), "regularized"),
        # Only the dmpc variant reads these (control/dmpc.py: the distributed MPC baseline).
        "dmpc": Section({"horizon_steps": Key(integer(ge=2, le=200), 20),
                         "step_s": Key(number(gt=0, lt=1), 0.05),
                         "weight_error": Key(non_negative, 100.0),
                         "weight_rate": Key(non_negative, 10.0),
                         "weight_consensus": Key(non_negative, 50.0),
                         "weight_input": Key(positive, 1.0),
                         "terminal_factor": Key(positive, 10.0),
                         "bound_fraction": Key(number(gt=0, lt=1), 0.9),
                         "accel_fraction": Key(number(gt=0, lt=1), 0.8),
                         "min_separation_m": Key(non_negative, 0.3),
                         "max_iter": Key(integer(ge=1), 500),
                         "time_limit_s": Key(number(ge=0, lt=1), 0.0)}),   # 0: none
        # Only the compensated variant reads these (control/compensated.py).
        "compensated": Section({"pair_weight": Key(positive, 0.5),
                                "observer_gain_1_s": Key(non_negative, 2.0),
                                "max_disturbance_mps2": Key(positive, 3.0),
                                "shaping_speed_mps": Key(non_negative, 0.5)}),
        "yaw_deg": Key(finite, 0.0),
        "tilt_max_deg": Key(number(gt=0, lt=90), 35.0),
        "gains": Section({"z": _GAINS, "x": _GAINS, "y": _GAINS,
                          "attitude": Section({"k_att": Key(positive), "k_rate": Key(positive)})}),
        "omega": Section({"z": _OMEGA, "x": _OMEGA, "y": _OMEGA,
                          "attitude_rad": Key(positive)}),
        "attitude_filter": Section({"natural_freq_rad_s": Key(positive, 40.0),
                                    "damping": Key(positive, 0.9),
                                    "max_rate_deg_s": Key(positive, 200.0),
                                    "max_acc_fraction": Key(number(gt=0, lt=1), 0.7)}),
    }),
    "rates": Section({name: Key(positive, hz) for name, hz in DEFAULT_RATES_HZ.items()}),
    "graph": Section({"complete": Key(boolean, False),
                      "edges": Key(nullable(list_of(list_of(integer(), length=2))), None)}),
    "reference": Tagged("type", {
        "hover": Section({"point_m": Key(vector3)}),
        "line": Section({"start_m": Key(vector3), "velocity_mps": Key(vector3)}),
        "helix": Section({"centre_m": Key(vector3), "radius_m": Key(positive),
                          "angular_rate_rad_s": Key(finite), "phase_deg": Key(finite, 0.0),
                          "climb_rate_mps": Key(finite, 0.0)}),
        "waypoints": Section({"points_m": Key(list_of(vector3, min_length=2)),
                              "speed_mps": Key(positive), "start_time_s": Key(finite, 0.0)}),
    }),
    "vehicle_defaults": Section(_VEHICLE_BODY, partial=True),
    "vehicles": ListOf(Section({
        "id": Key(integer(ge=1)),
        "mavlink_system_id": Key(nullable(integer(ge=1, le=255)), None),  # None: same as id
        "autopilot_url": Key(nullable(text(r"\S+")), None),  # None: udpin:127.0.0.1:<14540+index>
        **_VEHICLE_BODY,
    })),
    "simulation": Section({
        "seed": Key(integer(ge=0), 0),
        "ground_z_m": Key(nullable(finite), None),
        "wind": Section({"mean_mps": Key(vector3, _ZERO3), "gust_std_mps": Key(non_negative, 0.0),
                         "gust_tau_s": Key(positive, 2.0),
                         "drag_n_s_per_m": Key(non_negative, 0.0)}),
        "sensor_noise": Section({"position_std_m": Key(non_negative, 0.0),
                                 "velocity_std_mps": Key(non_negative, 0.0),
                                 "attitude_std_rad": Key(non_negative, 0.0),
                                 "rate_std_rad_s": Key(non_negative, 0.0)}),
        "neighbour_link": Section({"delay_s": Key(non_negative, 0.0),
                                   "drop_probability": Key(number(ge=0, lt=1), 0.0),
                                   **_LINK_IMPAIRMENT}),
        "mavlink_link": Section({"delay_s": Key(non_negative, 0.0),
                                 "drop_probability": Key(number(ge=0, le=1), 0.0),
                                 **_LINK_IMPAIRMENT,
                                 "queue_limit": Key(integer(ge=1), 4096),
                                 "direction": Key(choice(*LinkDirection), LinkDirection.BOTH.value),
                                 "vehicles": Key(nullable(list_of(integer(ge=1))), None)}),
        "faults": Key(list_of(fault_entry), []),
        "rotors": Section({"thrust_model_factor": Key(number(ge=0, lt=1), 0.0),
                           "max_thrust_scale": Key(positive, 1.0),
                           "battery_voltage_sag": Key(number(ge=0, lt=1), 0.0),
                           "battery_sag_duration_s": Key(nullable(positive), None)}),
    }),
    "campaign": Section({   # blf-fleet campaign's perturbation envelope (tools/campaign.py)
        "track_fraction": Key(number(ge=0, lt=1), 0.6),        # |e_i| <= this x Omega
        "pair_fraction": Key(number(ge=0, lt=1), 0.8),         # |e_i - e_j| <= this x Omega_ij
        "velocity_error_mps": Key(non_negative, 0.1),
        "position_noise_std_m": Key(non_negative, 0.003),
        "velocity_noise_std_mps": Key(non_negative, 0.01),
        "gust_std_mps": Key(non_negative, 0.5),
        "drag_n_s_per_m": Key(non_negative, 0.3),              # where the mission has no drag
        "neighbour_delay_s": Key(non_negative, 0.0),           # drawn uniform up to this
        "neighbour_drop_probability": Key(number(ge=0, lt=1), 0.0),
        "in_air": Key(boolean, True),                          # ground starts start at the reference
    }),
    "companion": Section({
        "log_dir": Key(nullable(text(r".+")), None),
        "require_log": Key(boolean, True),
        "neighbour_timeout_s": Key(positive, 0.2),
        "neighbour_loss_policy": Key(choice(*LossPolicy), LossPolicy.HOLD.value),
        "start": Key(choice(*StartMode), StartMode.AUTO.value),
        "start_delay_s": Key(non_negative, 1.0),
        "takeoff_altitude_m": Key(nullable(positive), None),
        "join_s": Key(non_negative, 0.0),
        "end_action": Key(choice(*HandBack), HandBack.LAND.value),
        "stop_action": Key(choice(*HandBack), HandBack.HOLD.value),
        "link_timeout_s": Key(positive, 1.0),
        "link_loss": Key(choice(*LinkLoss), LinkLoss.WAIT.value),
        "connect_timeout_s": Key(positive, 30.0),
        "fleet_timeout_s": Key(positive, 60.0),
        "land_timeout_s": Key(positive, 60.0),
        "margin_warning": Key(number(gt=0, lt=1), 0.05),
        "delay_compensation": Key(delay_setting, "auto"),
        "fleet_key_file": Key(nullable(text(r".+")), None),
        "plausibility": Section({"max_speed_mps": Key(positive, 15.0),
                                 "accel_margin": Key(number(ge=1), 2.0),
                                 "position_tolerance_m": Key(positive, 0.1),
                                 "velocity_tolerance_mps": Key(positive, 0.5),
                                 "jitter_s": Key(non_negative, 0.02),
                                 "faulty_after": Key(integer(ge=1), 5)}),
        "hover_thrust": Section({"estimate": Key(boolean, False),
                                 "initial": Key(nullable(number(ge=0.1, lt=0.9)), None),
                                 "process_noise": Key(positive, 0.02)}),
    }),
})
"""Every key of a mission file. A key with no default is required."""


def _child(path: str, key: Any) -> str:
    return f"{path}.{key}" if path else str(key)


def _has_required(node: Key | Section | Tagged | ListOf) -> bool:
    if isinstance(node, Key):
        return node.default is _REQUIRED
    if isinstance(node, Section):
        return not node.partial and any(_has_required(child) for child in node.keys.values())
    return True


def json_schema() -> dict:
    """A JSON Schema (draft 2020-12) of the mission file, generated from ``SCHEMA``: editors
    complete and check mission files with it. What it cannot say: keys a vehicle inherits from
    ``vehicle_defaults`` (only ``id`` is required in a vehicle entry) and the cross-field checks."""
    document = _node_schema(SCHEMA, partial=False)
    vehicle = document["properties"]["vehicles"]["items"]
    vehicle["required"] = ["id"]
    vehicle["description"] = "other keys may come from vehicle_defaults"
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "blf-formation mission file", "description": __doc__.split("\n\n")[0], **document}


def _node_schema(node: Key | Section | Tagged | ListOf, partial: bool) -> dict:
    if isinstance(node, Key):
        schema = dict(node.check.json_schema)
        if node.default is not _REQUIRED:
            schema["default"] = node.default
        return schema
    if isinstance(node, ListOf):
        return {"type": "array", "items": _node_schema(node.item, partial), "minItems": node.min_length}
    if isinstance(node, Tagged):
        return {"type": "object", "required": [node.tag], "oneOf": [
            _section_schema(option, partial, {node.tag: {"const": name}}, [node.tag])
            for name, option in node.options.items()]}
    return _section_schema(node, partial or node.partial)


def _section_schema(section: Section, partial: bool, extra: dict | None = None,
                    required: list | None = None) -> dict:
    properties = {**(extra or {}), **{key: _node_schema(child, partial) for key, child in section.keys.items()}}
    required = list(required or []) + ([] if partial else [key for key, child in section.keys.items()
                                                           if _has_required(child)])
    schema = {"type": ["object", "null"] if not required else "object", "additionalProperties": False,
              "properties": properties}
    if required:
        schema["required"] = required
    return schema


def _resolve(node: Key | Section | Tagged | ListOf, value: Any, path: str, source: str,
             problems: list[MissionError], partial: bool = False) -> Any:
    """Check ``value`` against ``node``; return it as plain data with defaults filled in.

    ``value`` is ``_ABSENT`` for a key missing from the file. Returns ``_ABSENT`` for a key left
    out of a partial (template) section, and for a value with a problem: the problem is appended
    to ``problems`` and the walk goes on, so one pass finds them all.
    """
    def problem(at: str, reason: str):
        problems.append(MissionError(source, at, reason))
        return _ABSENT

    if isinstance(node, Key):
        if value is _ABSENT:
            if partial:
                return _ABSENT
            if node.default is _REQUIRED:
                return problem(path, "missing required key")
            return copy.deepcopy(node.default)
        try:
            return node.check(value)
        except _Invalid as error:
            return problem(path + error.subpath, error.reason)

    if value is _ABSENT:
        if partial or (isinstance(node, Section) and node.partial):
            return _ABSENT
        if _has_required(node):
            return problem(path, "missing required section")
        value = {}
    if isinstance(node, ListOf):
        if not isinstance(value, list):
            return problem(path, f"expected a list, got {_describe(value)}")
        if len(value) < node.min_length:
            return problem(path, f"must list at least {node.min_length} entry")
        return [_resolve(node.item, entry, f"{path}[{index}]", source, problems, partial)
                for index, entry in enumerate(value)]

    if value is None:  # an empty YAML section (``wind:``) means "all defaults"
        value = {}
    if not isinstance(value, dict):
        return problem(path, f"expected a mapping, got {_describe(value)}")
    if isinstance(node, Tagged):
        tag_path = _child(path, node.tag)
        if node.tag not in value:
            return problem(tag_path, "missing required key")
        tag = value[node.tag]
        if not isinstance(tag, str) or tag not in node.options:
            return problem(tag_path, f"must be one of {', '.join(node.options)} (got {_describe(tag)})")
        keys = {node.tag: Key(lambda tag_value: tag_value), **node.options[tag].keys}
    else:
        keys = node.keys
        partial = partial or node.partial
    for key in value:
        if key not in keys:
            problem(_child(path, key), f"unknown key (expected one of: {', '.join(keys)})")
    resolved = {key: _resolve(child, value.get(key, _ABSENT), _child(path, key), source, problems, partial)
                for key, child in keys.items()}
    return {key: entry for key, entry in resolved.items() if entry is not _ABSENT}


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------


class _MissionYamlLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate keys and reads YAML 1.2 floats without a dot (1e-3)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen = set()
        for key_node, _ in node.value:
            if isinstance(key_node, yaml.ScalarNode) and key_node.tag != "tag:yaml.org,2002:merge":
                if key_node.value in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {key_node.value!r}", key_node.start_mark)
                seen.add(key_node.value)
        return super().construct_mapping(node, deep)


_MissionYamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+$"),
    list("-+0123456789"))


def _read_yaml(path: Path, source: str) -> Any:
    try:
        text_ = path.read_text(encoding="utf-8")
    except OSError as error:
        reason = f"cannot read the file ({error.strerror or error})"
        raise MissionError(source, "", reason) from None
    try:
        return yaml.load(text_, Loader=_MissionYamlLoader)
    except yaml.MarkedYAMLError as error:
        mark = error.problem_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise MissionError(source, where, f"invalid YAML: {error.problem}") from None
    except yaml.YAMLError as error:
        raise MissionError(source, "", f"invalid YAML: {error}") from None


def _deep_merge(defaults: dict, entry: dict) -> dict:
    """``entry`` laid over ``defaults``; nested mappings are merged key by key."""
    merged = copy.deepcopy(defaults)
    for key, value in entry.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _deep_merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def _apply_vehicle_defaults(document: dict) -> dict:
    """The document with ``vehicle_defaults`` (as written; checked with the rest) merged under
    each vehicle entry."""
    defaults, vehicles = document.get("vehicle_defaults"), document.get("vehicles")
    if not isinstance(defaults, dict) or not isinstance(vehicles, list):
        return document
    merged = [_deep_merge(defaults, entry) if isinstance(entry, dict) else entry
              for entry in vehicles]
    return {**document, "vehicles": merged}


_VEHICLE_PATH = re.compile(r"vehicles\[(\d+)\]\.([A-Za-z0-9_.]+)(.*)")


def _point_at_vehicle_defaults(problems: list[MissionError], document: dict) -> list[MissionError]:
    """Vehicle problems in terms of ``vehicle_defaults``: a bad value a vehicle inherits is
    reported once, at ``vehicle_defaults.<key>`` (the walk checks it there too), and a missing
    required vehicle key says where it may be given."""
    defaults = document.get("vehicle_defaults")
    defaults = defaults if isinstance(defaults, dict) else {}
    vehicles = document.get("vehicles") if isinstance(document.get("vehicles"), list) else []
    reported = {p.path for p in problems}
    kept = []
    for p in problems:
        match = _VEHICLE_PATH.fullmatch(p.path)
        if match is None:
            kept.append(p)
            continue
        index, key_path = int(match.group(1)), match.group(2)
        own = vehicles[index] if index < len(vehicles) and isinstance(vehicles[index], dict) else {}
        if _lookup(defaults, key_path) is not _ABSENT and _lookup(own, key_path) is _ABSENT:
            inherited = f"vehicle_defaults.{key_path}{match.group(3)}"
            if inherited not in reported:
                kept.append(MissionError(p.source, p.path, f"{p.reason} (inherited from {inherited})"))
        elif p.reason == "missing required key" and "." not in key_path:
            kept.append(MissionError(p.source, p.path, f"{p.reason} (give it here or in vehicle_defaults)"))
        else:
            kept.append(p)
    return kept


def _lookup(document: Any, key_path: str) -> Any:
    """The value at dotted ``key_path`` in nested mappings, or _ABSENT."""
    for key in key_path.split("."):
        if not isinstance(document, dict) or key not in document:
            return _ABSENT
        document = document[key]
    return document


def load_mission(path: str | Path) -> Mission:
    """Read, validate and type a mission file; raises :class:`MissionError` on any problem."""
    source = str(path)
    document = _read_yaml(Path(path), source)
    if document is None:
        raise MissionError(source, "", "the file is empty")
    return mission_from_document(document, source)


def mission_from_document(document: Any, source: str) -> Mission:
    """Validate and type a mission given as data (a parsed file, or a ``Mission.raw`` edited by a
    tool); ``source`` names it in errors. Raises :class:`MissionError` on any problem."""
    if not isinstance(document, dict):
        raise MissionError(source, "", f"expected a mapping at the top level, "
                                       f"got {_describe(document)}")
    problems: list[MissionError] = []
    raw = _resolve(SCHEMA, _apply_vehicle_defaults(document), "", source, problems)
    if problems:
        raise MissionError.of(_point_at_vehicle_defaults(problems, document))
    results = []
    for check in (lambda: _check_rates(raw["rates"], source), lambda: _check_vehicles(raw, source),
                  lambda: _check_faults(raw, source), lambda: _check_companion(raw["companion"], source),
                  lambda: _check_ground(raw, source), lambda: _graph_edges(raw, source)):
        try:
            results.append(check())
        except MissionError as error:
            problems.extend(error.problems)
    if problems:
        raise MissionError.of(problems)
    *_, ground_note, edges = results
    mission = _build_mission(raw, edges, source)
    if ground_note:
        mission = dataclasses.replace(mission, notes=(ground_note,))
    index_of = {vehicle.id: index for index, vehicle in enumerate(mission.vehicles)}
    initial = {vehicle.id: vehicle.initial.position_m for vehicle in mission.vehicles}
    # With a join the reference starts at each vehicle's hover point, so every error starts at 0.
    violations = [] if mission.companion.join_s > 0 else _barrier_violations(mission, initial, 0.0)
    if violations:        # one problem (the start), its first violation named, the others counted
        vehicle_id, message = violations[0]
        more = f" (and {len(violations) - 1} more)" if len(violations) > 1 else ""
        raise MissionError(source, f"vehicles[{index_of[vehicle_id]}].initial.position_m",
                           f"barrier precondition violated at t = 0: {message}{more}")
    return mission


def _check_faults(raw: dict, source: str) -> None:
    ids = {vehicle["id"] for vehicle in raw["vehicles"]}
    problems = [MissionError(source, f"simulation.faults[{index}].vehicle", f"no vehicle {fault['vehicle']}")
                for index, fault in enumerate(raw["simulation"]["faults"]) if fault["vehicle"] not in ids]
    problems += [MissionError(source, f"simulation.mavlink_link.vehicles[{index}]", f"no vehicle {vehicle}")
                 for index, vehicle in enumerate(raw["simulation"]["mavlink_link"]["vehicles"] or ())
                 if vehicle not in ids]
    if problems:
        raise MissionError.of(problems)


def _check_ground(raw: dict, source: str) -> str | None:
    """A ground start (companion.takeoff_altitude_m) needs a ground under every vehicle: without
    simulation.ground_z_m the simulators spawn the vehicles in flight, frozen until the release,
    and their takeoff never ends. Vehicles all at one height imply the ground there (set in
    ``raw``; the returned note says so); at different heights the ground must be given."""
    if raw["companion"]["takeoff_altitude_m"] is None:
        return None
    ground_z = raw["simulation"]["ground_z_m"]
    heights = [vehicle["initial"]["position_m"][2] for vehicle in raw["vehicles"]]
    if ground_z is None:
        if max(heights) - min(heights) > GROUND_TOLERANCE_M:
            raise MissionError(source, "simulation.ground_z_m",
                               f"required with companion.takeoff_altitude_m (a ground start) when the vehicles "
                               f"start at different heights ({min(heights):g} to {max(heights):g} m): give the "
                               f"height they stand on; without a ground they spawn in flight, frozen, and the "
                               f"takeoff never completes")
        raw["simulation"]["ground_z_m"] = heights[0]
        return (f"{source}: simulation.ground_z_m: not given; a ground start (companion.takeoff_altitude_m) "
                f"implies the ground at the vehicles' height z = {heights[0]:g} m")
    problems = [MissionError(source, f"vehicles[{index}].initial.position_m",
                             f"z = {z:g} m is not on the ground (simulation.ground_z_m = {ground_z:g} m): a "
                             f"ground start (companion.takeoff_altitude_m) takes off from the ground")
                for index, z in enumerate(heights) if abs(z - ground_z) > GROUND_TOLERANCE_M]
    if problems:
        raise MissionError.of(problems)
    return None


def _companion_config(companion: dict) -> CompanionConfig:
    """The typed companion settings (the choices as their enums)."""
    return CompanionConfig(**{**companion, "start": StartMode(companion["start"]),
                              "neighbour_loss_policy": LossPolicy(companion["neighbour_loss_policy"]),
                              "end_action": HandBack(companion["end_action"]),
                              "stop_action": HandBack(companion["stop_action"]),
                              "link_loss": LinkLoss(companion["link_loss"]),
                              "hover_thrust": HoverThrustConfig(**companion["hover_thrust"])})


def _check_companion(companion: dict, source: str) -> None:
    """A takeoff ends at a hover point that is not the formation's: it needs a join."""
    if companion["takeoff_altitude_m"] is not None and not companion["join_s"] > 0:
        raise MissionError(source, "companion.join_s",
                           "must be > 0 with takeoff_altitude_m: the join blends the reference from "
                           "the hover point into the formation so the errors start inside their "
                           "barriers")


def _check_rates(rates: dict, source: str) -> None:
    """The simulators step the loops every whole number of physics steps."""
    for key in ("control_hz", "attitude_hz"):
        steps = rates["physics_hz"] / rates[key]
        if steps < 1 or abs(steps - round(steps)) > 1e-9:
            raise MissionError(source, f"rates.{key}",
                               f"physics_hz ({rates['physics_hz']:g}) must be a whole multiple of "
                               f"{key} (got {rates[key]:g})")


def _check_vehicles(raw: dict, source: str) -> None:
    """Unique ids and MAVLink ids, and enough thrust to hover. Fills in ``mavlink_system_id``
    and ``autopilot_url``."""
    first_index: dict[tuple[str, int], int] = {}
    for index, vehicle in enumerate(raw["vehicles"]):
        path = f"vehicles[{index}]"
        if vehicle["mavlink_system_id"] is None:
            if vehicle["id"] > 255:
                raise MissionError(source, f"{path}.mavlink_system_id",
                                   f"required when id > 255 (id is {vehicle['id']})")
            vehicle["mavlink_system_id"] = vehicle["id"]
        if vehicle["autopilot_url"] is None:  # PX4 SITL convention: vehicle i on 14540 + i
            vehicle["autopilot_url"] = f"udpin:127.0.0.1:{COMPANION_PORT_BASE + index}"
        for key in ("id", "mavlink_system_id"):
            seen = first_index.setdefault((key, vehicle[key]), index)
            if seen != index:
                raise MissionError(source, f"{path}.{key}",
                                   f"duplicate {key} {vehicle[key]} (also vehicles[{seen}])")
        hover_thrust_n = vehicle["mass_kg"] * raw["gravity_mps2"]
        if not vehicle["max_thrust_n"] > hover_thrust_n:
            raise MissionError(source, f"{path}.max_thrust_n",
                               f"must exceed the hover thrust mass_kg * gravity_mps2 = "
                               f"{hover_thrust_n:.4g} N (got {vehicle['max_thrust_n']:g})")


def _graph_edges(raw: dict, source: str) -> tuple[tuple[int, int], ...]:
    """The undirected edges as sorted (i, j) pairs, i < j, after checking the graph."""
    graph, ids = raw["graph"], [vehicle["id"] for vehicle in raw["vehicles"]]
    if graph["complete"] == (graph["edges"] is not None):
        raise MissionError(source, "graph", "give exactly one of complete: true or "
                                            "edges: [[i, j], ...]")
    if graph["complete"]:
        return tuple((i, j) for a, i in enumerate(sorted(ids)) for j in sorted(ids)[a + 1:])
    first_index: dict[tuple[int, int], int] = {}
    for index, (i, j) in enumerate(graph["edges"]):
        path = f"graph.edges[{index}]"
        for end in (i, j):
            if end not in ids:
                raise MissionError(source, path, f"vehicle {end} is not in vehicles "
                                                 f"(ids: {', '.join(map(str, ids))})")
        if i == j:
            raise MissionError(source, path, f"self-loop on vehicle {i}")
        seen = first_index.setdefault((min(i, j), max(i, j)), index)
        if seen != index:
            raise MissionError(source, path, f"duplicate edge {i}-{j} (also graph.edges[{seen}])")
    edges = tuple(sorted(first_index))
    reached, frontier = {ids[0]}, [ids[0]]
    while frontier:
        node = frontier.pop()
        for i, j in edges:
            for here, there in ((i, j), (j, i)):
                if here == node and there not in reached:
                    reached.add(there)
                    frontier.append(there)
    if len(reached) != len(ids):
        cut_off = ", ".join(str(i) for i in ids if i not in reached)
        raise MissionError(source, "graph.edges", f"the graph is disconnected: vehicle(s) "
                                                  f"{cut_off} cannot reach vehicle {ids[0]}")
    return edges


_REFERENCE_BUILDERS: dict[str, Callable[[dict], Trajectory]] = {
    "hover": lambda r: Hover(r["point_m"]),
    "line": lambda r: Line(r["start_m"], r["velocity_mps"]),
    "helix": lambda r: Helix(r["centre_m"], r["radius_m"], r["angular_rate_rad_s"],
                             math.radians(r["phase_deg"]), r["climb_rate_mps"]),
    "waypoints": lambda r: Waypoints(r["points_m"], r["speed_mps"], r["start_time_s"]),
}


def _build_mission(raw: dict, edges: tuple[tuple[int, int], ...], source: str) -> Mission:
    """The typed objects from the resolved (already checked) document."""
    control = raw["controller"]
    gains, omega = control["gains"], control["omega"]
    controller = ControllerConfig(
        variant=control["variant"],
        yaw_rad=math.radians(control["yaw_deg"]),
        tilt_max_rad=math.radians(control["tilt_max_deg"]),
        axes=MappingProxyType({
            axis: AxisConfig(k_pos=gains[axis]["k_pos"], k_vel=gains[axis]["k_vel"],
                             omega_track_m=omega[axis]["track_m"],
                             omega_pair_m=omega[axis]["pair_m"])
            for axis in AXES}),
        attitude=AttitudeConfig(
            k_att=gains["attitude"]["k_att"], k_rate=gains["attitude"]["k_rate"],
            omega_rad=omega["attitude_rad"],
            filter_natural_freq_rad_s=control["attitude_filter"]["natural_freq_rad_s"],
            filter_damping=control["attitude_filter"]["damping"],
            filter_max_rate_rad_s=math.radians(control["attitude_filter"]["max_rate_deg_s"]),
            filter_max_acc_fraction=control["attitude_filter"]["max_acc_fraction"]),
        pair_weight=control["compensated"]["pair_weight"],
        observer_gain_1_s=control["compensated"]["observer_gain_1_s"],
        max_disturbance_mps2=control["compensated"]["max_disturbance_mps2"],
        shaping_speed_mps=control["compensated"]["shaping_speed_mps"],
        dmpc=MappingProxyType(dict(control["dmpc"])),
    )
    try:
        reference = _REFERENCE_BUILDERS[raw["reference"]["type"]](raw["reference"])
    except ValueError as error:
        raise MissionError(source, "reference", str(error)) from None
    vehicles = tuple(
        VehicleConfig(
            id=v["id"], mavlink_system_id=v["mavlink_system_id"],
            offset_m=_frozen_array(v["offset_m"]),
            initial=InitialState(
                position_m=_frozen_array(v["initial"]["position_m"]),
                velocity_mps=_frozen_array(v["initial"]["velocity_mps"]),
                euler_rad=_frozen_array(np.radians(v["initial"]["euler_deg"])),
                body_rate_rad_s=_frozen_array(np.radians(v["initial"]["body_rate_deg_s"]))),
            mass_kg=v["mass_kg"], inertia_kgm2=_frozen_array(v["inertia_kgm2"]),
            max_thrust_n=v["max_thrust_n"], max_torque_nm=_frozen_array(v["max_torque_nm"]),
            autopilot_url=v["autopilot_url"],
            zenoh=ZenohConfig(listen=tuple(v["zenoh"]["listen"]),
                              connect=tuple(v["zenoh"]["connect"]),
                              config_file=v["zenoh"]["config_file"], mode=v["zenoh"]["mode"]),
            signing_key_file=v["signing_key_file"],
            ekf_origin_offset_m=_frozen_array(v["ekf_origin_offset_m"]))
        for v in raw["vehicles"])
    sim = raw["simulation"]
    simulation = SimulationConfig(
        seed=sim["seed"], ground_z_m=sim["ground_z_m"],
        wind=WindConfig(mean_mps=_frozen_array(sim["wind"]["mean_mps"]),
                        gust_std_mps=sim["wind"]["gust_std_mps"],
                        gust_tau_s=sim["wind"]["gust_tau_s"],
                        drag_n_s_per_m=sim["wind"]["drag_n_s_per_m"]),
        sensor_noise=SensorNoiseConfig(**sim["sensor_noise"]),
        neighbour_link=NeighbourLinkConfig(**sim["neighbour_link"]),
        mavlink_link=MavlinkLinkConfig(**{**sim["mavlink_link"], "direction": LinkDirection(
            sim["mavlink_link"]["direction"]), "vehicles": None if sim["mavlink_link"]["vehicles"] is None
            else tuple(sim["mavlink_link"]["vehicles"])}),
        faults=tuple(FaultConfig(FaultKind(f["kind"]), f["vehicle"], f["at_s"], f.get("for_s", math.inf))
                     for f in sim["faults"]),
        rotors=RotorConfig(**sim["rotors"]),
    )
    return Mission(
        source=source, fleet=raw["fleet"], duration_s=raw["duration_s"],
        gravity_mps2=raw["gravity_mps2"], compare_with_paper=raw["compare_with_paper"],
        autopilots=raw["autopilots"],
        controller=controller,
        rates=RatesConfig(**raw["rates"]), edges=edges, reference=reference, vehicles=vehicles,
        simulation=simulation, companion=_companion_config(raw["companion"]),
        frame_origin=_frame_origin(raw["frame"]["origin"], source), raw=raw,
    )


def _frame_origin(origin: list | None, source: str) -> frames.Geodetic | None:
    if origin is None:
        return None
    try:
        return frames.Geodetic(*origin)
    except ValueError as error:
        raise MissionError(source, "frame.origin", str(error)) from None


# ---------------------------------------------------------------------------------------------
# BLF precondition (Theorems 1 and 2)
# ---------------------------------------------------------------------------------------------


def check_barrier_precondition(mission: Mission, positions_m: Mapping[int, Any],
                               time_s: float = 0.0) -> list[str]:
    """Why the barrier guarantees cannot hold from these positions; an empty list means they can.

    ``positions_m`` maps vehicle id -> position (3,) [m; ENU world] at mission time ``time_s`` [s]
    (0 = mission start). With e_i = p_i - (p_c(t) + offset_i), Theorems 1 and 2 need, per axis,
    |e_a,i| < Omega_track,a for every given vehicle and |e_a,i - e_a,j| < Omega_pair,a for every
    graph edge whose two ends are both given (so a companion can check itself and the neighbours
    it has heard from). Unknown vehicle ids raise ValueError.
    """
    return [message for _, message in _barrier_violations(mission, positions_m, time_s)]


def _barrier_violations(mission: Mission, positions_m: Mapping[int, Any],
                        time_s: float) -> list[tuple[int, str]]:
    """(vehicle id, message) per violated barrier condition, in vehicle then edge order."""
    unknown = sorted(set(positions_m) - set(mission.vehicle_ids))
    if unknown:
        raise ValueError(f"unknown vehicle id(s) {unknown}; mission has {mission.vehicle_ids}")
    errors = {}
    for vehicle_id, position in positions_m.items():
        reference = mission.vehicle_reference(vehicle_id).sample(time_s).position_m
        errors[vehicle_id] = (np.asarray(position, dtype=float).reshape(3), reference)
    violations = []
    for vehicle_id, (position, reference) in errors.items():
        for index, axis in enumerate(AXES):
            error, bound = position[index] - reference[index], mission.controller.axes[axis]
            if not abs(error) < bound.omega_track_m:
                violations.append((vehicle_id, (
                    f"vehicle {vehicle_id} {axis}: tracking error |e| = {abs(error):.4g} m is not "
                    f"< omega.{axis}.track_m = {bound.omega_track_m:g} m (position "
                    f"{position[index]:.4g} m, reference {reference[index]:.4g} m)")))
    for i, j in mission.edges:
        if i not in errors or j not in errors:
            continue
        e_i, e_j = (errors[k][0] - errors[k][1] for k in (i, j))
        for index, axis in enumerate(AXES):
            gap, bound = abs(e_i[index] - e_j[index]), mission.controller.axes[axis].omega_pair_m
            if not gap < bound:
                violations.append((j, (
                    f"vehicles {i}-{j} {axis}: pair error |e_{i} - e_{j}| = {gap:.4g} m is not "
                    f"< omega.{axis}.pair_m = {bound:g} m (e_{i} = {e_i[index]:.4g} m, "
                    f"e_{j} = {e_j[index]:.4g} m)")))
    return violations
