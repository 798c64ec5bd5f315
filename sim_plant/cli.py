"""``sim-plant``: the bundled multi-vehicle SITL (N quadcopters + PX4-like autopilots, MAVLink 2/UDP).

    sim-plant --vehicles 3                      # 3 vehicles on the ground, 2 m apart (east)
    sim-plant --config configs/paper_3quads.yaml --speed 2 --log-dir runs/x

Vehicle i (0-based, file order) is MAVLink system i+1 (or the mission's mavlink_system_id),
listens on UDP 14580+i and sends to 14540+i (the companion / MAVSDK ``udpin://:14540``) and to
the GCS port 14550, PX4-style (HEARTBEAT, ATTITUDE[_QUATERNION], LOCAL_POSITION_NED, ...).

Vehicles placed in the air are frozen until the release: the instant every vehicle is armed and
in OFFBOARD, or a COMMAND_LONG MAV_CMD_USER_1 (31010) with param1 = 1 to any vehicle. That
instant is mission time zero; each vehicle then sends NAMED_VALUE_INT "REL_MS" (value = the
release time in the time_boot_ms clock) at 100 Hz for a second, then 10 Hz. Details: sim_plant/plant.py.

SIGUSR1 means "the launcher died": ``blf-fleet run`` makes it the plant's parent-death signal
(PR_SET_PDEATHSIG; the companions get SIGTERM at the same instant and hand their vehicles to
Hold), so the plant outlives the launcher until no vehicle has been in OFFBOARD for one
HEARTBEAT period (the companions can see their Holds confirmed), at most ORPHAN_LINGER_S, and
says so in plant_summary.json (``launcher_lost``).

Signing: the 32-byte key comes from ``--signing-key-file PATH`` (32 raw bytes or 64 hex digits),
else from the file named by $BLF_MAVLINK_KEY_FILE, else from $BLF_MAVLINK_KEY (64 hex digits);
never from the command line itself. Exit codes: 0 clean stop (Ctrl-C / SIGTERM / --duration),
2 bad arguments, mission or key.
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from blf_companion.control.attitude import InnerAttitudeLoop
from blf_companion.mission import DEFAULT_RATES_HZ, FaultKind, LinkDirection
from blf_companion.outdir import PLANT_PARTS, OutputDirError, check_output_dir, estimated_bytes
from blf_companion.runlog import drop_ballast, reserve_ballast
from blf_companion.protocol import AUTOPILOT_PORT_BASE, COMPANION_PORT_BASE, GCS_PORT
from blf_companion.signing import KEY_FILE_ENV, KEY_HEX_ENV, load_signing_key
from blf_companion.version import package_version
from sim_plant.autopilot import AutopilotParams, FlightMode
from sim_plant.dynamics import FleetParams, FleetState, QuadcopterFleet
from sim_plant.impairment import Impairment
from sim_plant.plant import LinkImpairmentConfig, NetworkConfig, Plant, PlantConfig, VehicleIdentity
from sim_plant.serial_port import SerialPort
from sim_plant.telemetry import Home

log = logging.getLogger("sim_plant")

GROUND_SPACING_M = 2.0
ORPHAN_LINGER_S = 3.0         # an orphaned plant runs on at most this long [s; wall]
ORPHAN_SETTLED_S = 1.0        # ... and stops once no vehicle was in OFFBOARD for this long (a HEARTBEAT period)

# --vehicles N: the paper's quadcopter (m = 1.47 kg, Ixx = Iyy = 0.01152, Izz = 0.0218 kg m²) with
# the limits and inner-loop settings of configs/paper_3quads.yaml (and the mission defaults): a
# well-damped ~20 rad/s attitude response (near e7 = 0 the loop is s² + (k7 + k8) s + 1 + k7 k8).
DEFAULT_VEHICLE = dict(mass_kg=1.47, inertia_kgm2=(0.01152, 0.01152, 0.0218), max_thrust_n=30.0,
                       max_torque_nm=(2.0, 2.0, 0.5))
DEFAULT_ATTITUDE = dict(k_att=20.0, k_rate=20.0, omega_rad=1.5, filter_natural_freq_rad_s=40.0,
                        filter_damping=0.9, filter_max_rate_rad_s=math.radians(200.0),
                        filter_max_acc_fraction=0.7)


class UsageError(Exception):
    """Bad input; printed as one line, exit code 2."""


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows defaults, except the None ones (those are explained in the help text)."""

    def _get_help_string(self, action):
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sim-plant", description=__doc__.replace("``", ""),
                                formatter_class=_HelpFormatter)
    p.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", type=Path, metavar="MISSION.yaml",
                     help="mission file: vehicles, initial states (in flight: frozen until release), "
                          "attitude gains, rates, simulation options")
    src.add_argument("--vehicles", type=int, metavar="N",
                     help="N default vehicles on the ground (z = 0), 2 m apart along east")
    p.add_argument("--speed", type=float, default=1.0,
                   help="plant time per wall time; above 1 runs faster than real time where the CPU allows. "
                        "Every rate and timeout (telemetry, HEARTBEAT, COM_OF_LOSS_T, the parameters' times) is in "
                        "plant time: at speed X a companion sending at R Hz is seen at R/X Hz")
    p.add_argument("--seed", type=int, default=None, help="random seed for wind and sensor noise "
                   "(default: the mission's simulation.seed, else 0)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds of plant time (default: run until Ctrl-C / SIGTERM)")
    rates = p.add_argument_group(f"rates (default: the mission's, else {DEFAULT_RATES_HZ['physics_hz']:g}/"
                                 f"{DEFAULT_RATES_HZ['attitude_hz']:g})")
    rates.add_argument("--physics-hz", type=float, default=None, help="RK4 integration rate")
    rates.add_argument("--attitude-hz", type=float, default=None,
                       help="inner attitude loop (Eq. 30) rate; physics-hz must be a multiple of it")
    rates.add_argument("--telemetry-hz", type=float, default=DEFAULT_RATES_HZ["control_hz"],
                       help="rate of ATTITUDE, ATTITUDE_QUATERNION and LOCAL_POSITION_NED")
    gains = p.add_argument_group("inner attitude loop (default: the mission's controller section)")
    gains.add_argument("--k-att", type=float, default=None, help="Eq. 30 gain k7 [1/s]")
    gains.add_argument("--k-rate", type=float, default=None, help="Eq. 30 gain k8 [1/s]")
    gains.add_argument("--omega7", type=float, default=None, help="attitude barrier bound Omega7 [rad]")
    fs = p.add_argument_group("fail-safes and automatic modes")
    fs.add_argument("--offboard-loss-timeout", type=float, default=AutopilotParams.offboard_loss_timeout_s, metavar="S",
                    help="COM_OF_LOSS_T: no setpoint for S s in OFFBOARD -> HOLD")
    fs.add_argument("--failsafe-land-after", type=float, default=AutopilotParams.failsafe_land_after_s, metavar="S",
                    help="fail-safe HOLD lasting S s -> LAND (then disarm once landed)")
    fs.add_argument("--takeoff-alt", type=float, default=AutopilotParams.takeoff_altitude_m, metavar="M",
                    help="MIS_TAKEOFF_ALT: NAV_TAKEOFF without an altitude climbs M metres (a requested altitude "
                         "below home: to M above home). This and the other PX4 parameters can be changed "
                         "while running with the MAVLink parameter protocol (sim_plant/params.py)")
    net = p.add_argument_group("network (vehicle i uses base + i)")
    net.add_argument("--bind-host", default="127.0.0.1", help="address the vehicles listen on")
    net.add_argument("--listen-port-base", type=int, default=AUTOPILOT_PORT_BASE,
                     help="vehicle i listens on this + i (0: OS-assigned ports, logged at start)")
    net.add_argument("--companion-host", default="127.0.0.1", help="where companions / MAVSDK listen")
    net.add_argument("--companion-port-base", type=int, default=COMPANION_PORT_BASE, help="vehicle i sends to this + i")
    net.add_argument("--gcs-host", default="127.0.0.1", help="ground station host")
    net.add_argument("--gcs-port", type=int, default=GCS_PORT, help="ground station port (0: none)")
    net.add_argument("--home", default=None, metavar="LAT,LON,ALT",
                     help="geodetic origin of the plant's frame [deg, deg, m AMSL] for GLOBAL_POSITION_INT "
                          "(default: the mission's frame.origin, else PX4 SITL's 47.397742,8.545594,488.0); "
                          "a vehicle's ekf_origin_offset_m moves its own LOCAL_POSITION_NED origin from it")
    net.add_argument("--serial-pty", action="append", default=[], metavar="ID=PATH[:BAUD]",
                     help="expose vehicle ID's companion link as a serial device: a pseudo-terminal "
                          "linked at PATH (like a flight controller on USB), BAUD default 921600; "
                          "the companion opens serial://PATH:BAUD. That vehicle's companion UDP port "
                          "is taken by the bridge. Repeat for more vehicles")
    imp = p.add_argument_group(
        "MAVLink link impairment (sim_plant/impairment.py; default: the mission's simulation.mavlink_link, "
        "else none). Per datagram, on the wall clock; each vehicle and direction draws on its own seeded stream")
    imp.add_argument("--link-drop", type=float, default=None, metavar="P",
                     help="probability that a datagram is lost, 0 <= P <= 1")
    imp.add_argument("--link-delay", type=float, default=None, metavar="S", help="one-way latency [s]")
    imp.add_argument("--link-jitter", type=float, default=None, metavar="S",
                     help="extra latency drawn uniform in [0, S] per datagram [s] (datagrams less than S apart "
                          "may overtake each other)")
    imp.add_argument("--link-duplicate", type=float, default=None, metavar="P",
                     help="probability that a datagram is delivered twice, 0 <= P < 1")
    imp.add_argument("--link-reorder", type=float, default=None, metavar="P",
                     help="probability that a datagram is held back --link-reorder-hold more, 0 <= P < 1")
    imp.add_argument("--link-reorder-hold", type=float, default=None, metavar="S",
                     help="how long a reordered datagram is held back [s] (default 0.02)")
    imp.add_argument("--link-queue", type=int, default=None, metavar="N",
                     help="datagrams held at once per vehicle and direction; more are lost, counted (default 4096)")
    imp.add_argument("--link-direction", choices=[d.value for d in LinkDirection], default=None,
                     help="which way: uplink (companion -> autopilot, held on receive), downlink "
                          "(autopilot -> companion) or both (default)")
    imp.add_argument("--link-vehicles", default=None, metavar="ID[,ID...]",
                     help="impair only these vehicles' links (default: every vehicle)")
    imp.add_argument("--link-silent", action="append", default=[], metavar="ID@T+S",
                     help="vehicle ID's link carries nothing, either way, from mission time T for S seconds "
                          "(as the mission's autopilot_silent faults, which the plant honours too); repeat for more")
    p.add_argument("--signing-key-file", type=Path, default=None, metavar="PATH",
                   help=f"MAVLink 2 signing key (32 raw bytes or 64 hex digits); else ${KEY_FILE_ENV} "
                        f"(a path) or ${KEY_HEX_ENV} (hex). With a key, only correctly signed "
                        "messages are acted on and everything sent is signed")
    p.add_argument("--log-dir", type=Path, default=None, metavar="DIR",
                   help="write DIR/plant_<vehicle id>.csv (true state, from the release on)")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                   help="INFO tells the story: arming, modes, release, fail-safes, denials with reasons, "
                        "and every 5 s the real-time factor and dropped-frame counters")
    return p


def ground_fleet(n: int, seed: int, attitude: dict):
    """--vehicles N: N default vehicles at z = 0 on a ground plane, 2 m apart along ENU x (east),
    system ids 1..N, with inner attitude loops configured by ``attitude`` (DEFAULT_ATTITUDE keys)."""
    if not 1 <= n <= 254:
        raise UsageError("--vehicles: need 1..254")
    v = DEFAULT_VEHICLE
    params = FleetParams.uniform(n, gravity_mps2=9.81, ground_z_m=0.0, **v)
    start = FleetState.at_rest(np.column_stack([GROUND_SPACING_M * np.arange(n), np.zeros(n), np.zeros(n)]))
    loop = InnerAttitudeLoop(
        params.inertia_kgm2, attitude["k_att"], attitude["k_rate"], attitude["omega_rad"],
        attitude["filter_natural_freq_rad_s"], attitude["filter_damping"],
        max_rate_rad_s=attitude["filter_max_rate_rad_s"],
        max_acc_rad_s2=attitude["filter_max_acc_fraction"] * params.max_torque_nm / params.inertia_kgm2,
        initial_euler=start.euler)
    identities = [VehicleIdentity(vehicle_id=i + 1, system_id=i + 1) for i in range(n)]
    return QuadcopterFleet(params, start, seed=seed), loop, identities


def mission_fleet(path: Path, seed: int | None, gains: dict):
    """--config: the mission's vehicles (file order: vehicle i gets ports base + i), built by
    blf_companion.assembly like the offline simulator; ``gains`` overrides the attitude law."""
    from sim_plant import build
    from blf_companion.mission import MissionError, load_mission
    try:
        mission = load_mission(path)
    except MissionError as exc:
        raise UsageError(str(exc)) from None
    attitude = dataclasses.replace(mission.controller.attitude, **gains)
    simulation = mission.simulation if seed is None else dataclasses.replace(mission.simulation, seed=seed)
    mission = dataclasses.replace(mission, simulation=simulation, controller=dataclasses.replace(
        mission.controller, attitude=attitude))
    identities = [VehicleIdentity(vehicle_id=v.id, system_id=v.mavlink_system_id,
                                  ekf_origin_offset_m=tuple(v.ekf_origin_offset_m)) for v in mission.vehicles]
    return (build.quadcopter_fleet(mission), build.inner_attitude_loop(mission), identities,
            mission.rates, mission.frame_origin, mission.simulation)


def _home(text: str | None, mission_origin=None) -> Home:
    if text is None:
        return Home(*mission_origin) if mission_origin is not None else Home()
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise UsageError(f"--home: need LAT,LON,ALT, got {text!r}") from None
    if not (abs(lat) < 90 and abs(lon) <= 180 and math.isfinite(alt)):
        raise UsageError(f"--home: out of range: {text!r}")
    return Home(lat, lon, alt)


def build_plant(args: argparse.Namespace) -> Plant:
    """Vehicles and configuration from the arguments (and the mission, with --config)."""
    for name in ("offboard_loss_timeout", "failsafe_land_after", "takeoff_alt", "speed", "telemetry_hz",
                 "k_att", "k_rate", "omega7", "physics_hz", "attitude_hz", "duration"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise UsageError(f"--{name.replace('_', '-')}: must be a number > 0")
    gains = {key: value for key, value in (("k_att", args.k_att), ("k_rate", args.k_rate),
                                           ("omega_rad", args.omega7)) if value is not None}
    physics_hz, attitude_hz = DEFAULT_RATES_HZ["physics_hz"], DEFAULT_RATES_HZ["attitude_hz"]
    frame_origin = None
    try:
        if args.config is not None:
            fleet, loop, identities, rates, frame_origin, simulation = mission_fleet(args.config, args.seed, gains)
            physics_hz, attitude_hz = rates.physics_hz, rates.attitude_hz
        else:
            fleet, loop, identities = ground_fleet(args.vehicles, args.seed or 0, {**DEFAULT_ATTITUDE, **gains})
            simulation = None
        impairment = link_impairment(args, simulation, [v.vehicle_id for v in identities])
        network = NetworkConfig(bind_host=args.bind_host, listen_port_base=args.listen_port_base,
                                companion_host=args.companion_host, companion_port_base=args.companion_port_base,
                                gcs_host=args.gcs_host, gcs_port=args.gcs_port or None)
        autopilot = AutopilotParams(offboard_loss_timeout_s=args.offboard_loss_timeout,
                                    failsafe_land_after_s=args.failsafe_land_after,
                                    takeoff_altitude_m=args.takeoff_alt)
        config = PlantConfig(physics_hz=args.physics_hz or physics_hz, attitude_hz=args.attitude_hz or attitude_hz,
                             telemetry_hz=args.telemetry_hz, speed=args.speed, home=_home(args.home, frame_origin),
                             autopilot=autopilot, network=network,
                             signing_key=load_signing_key(args.signing_key_file), log_dir=args.log_dir,
                             link_impairment=impairment)
        return Plant(fleet, loop, identities, config)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:   # a port in use
        raise UsageError(f"cannot open the MAVLink sockets: {exc}") from None


_LINK_FLAGS = {"drop_probability": "--link-drop", "delay_s": "--link-delay", "jitter_s": "--link-jitter",
               "duplicate_probability": "--link-duplicate", "reorder_probability": "--link-reorder",
               "reorder_hold_s": "--link-reorder-hold", "queue_limit": "--link-queue"}


def link_impairment(args, simulation, vehicle_ids: list[int]) -> LinkImpairmentConfig:
    """The --link-* flags laid over the mission's ``simulation.mavlink_link`` and its
    ``autopilot_silent`` faults (``simulation`` None: the flags alone); raises UsageError."""
    section = simulation.mavlink_link if simulation is not None else None
    values = {} if section is None else {name: getattr(section, name) for name in _LINK_FLAGS}
    values.update({name: getattr(args, flag[2:].replace("-", "_")) for name, flag in _LINK_FLAGS.items()
                   if getattr(args, flag[2:].replace("-", "_")) is not None})
    try:
        impairment = Impairment(**values)
    except ValueError as exc:
        name = str(exc).split()[0]
        raise UsageError(f"{_LINK_FLAGS.get(name, 'simulation.mavlink_link')}: {exc}") from None
    direction = args.link_direction or (section.direction.value if section is not None else "both")
    vehicles = section.vehicles if section is not None else None
    if args.link_vehicles is not None:
        try:
            vehicles = tuple(int(v) for v in args.link_vehicles.split(","))
        except ValueError:
            raise UsageError(f"--link-vehicles: need ID[,ID...], got {args.link_vehicles!r}") from None
    unknown = sorted(set(vehicles or ()) - set(vehicle_ids))
    if unknown:
        raise UsageError(f"--link-vehicles: no vehicle {unknown[0]} (vehicles: {vehicle_ids})")
    outages = [(f.vehicle, f.at_s, f.at_s + f.for_s) for f in (simulation.faults if simulation is not None else ())
               if f.kind == FaultKind.AUTOPILOT_SILENT]
    for spec in args.link_silent:
        outages.append(_outage(spec, vehicle_ids))
    seed = args.seed if args.seed is not None else (simulation.seed if simulation is not None else 0)
    return LinkImpairmentConfig(impairment, direction, vehicles, tuple(outages), seed)


def _outage(spec: str, vehicle_ids: list[int]) -> tuple[int, float, float]:
    """``--link-silent ID@T+S`` -> (vehicle id, from, to [s; mission time])."""
    head, _, tail = spec.partition("@")
    at, _, length = tail.partition("+")
    try:
        vehicle, at_s, for_s = int(head), float(at), float(length)
    except ValueError:
        raise UsageError(f"--link-silent {spec!r}: need ID@T+S (e.g. 2@8+3)") from None
    if vehicle not in vehicle_ids:
        raise UsageError(f"--link-silent {spec!r}: no vehicle {vehicle} (vehicles: {vehicle_ids})")
    if not (math.isfinite(at_s) and at_s >= 0 and math.isfinite(for_s) and for_s > 0):
        raise UsageError(f"--link-silent {spec!r}: need T >= 0 and S > 0 [s]")
    return vehicle, at_s, at_s + for_s


def _log_bytes(args) -> int:
    """Room the plant's logs need [B]: estimated from --config's mission (0 without one)."""
    from blf_companion.mission import MissionError, load_mission
    if args.config is None:
        return 0
    try:
        return estimated_bytes(load_mission(args.config), PLANT_PARTS, report=False)
    except MissionError:
        return 0                     # build_plant says what is wrong with it


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.raiseExceptions = False     # a log line the disk cannot take is dropped, never a traceback
    try:
        if args.log_dir is not None:
            check_output_dir(args.log_dir, _log_bytes(args), "--log-dir")
    except OutputDirError as exc:
        print(f"sim-plant: {exc}", file=sys.stderr)
        return 2
    try:
        plant = build_plant(args)
    except UsageError as exc:
        print(f"sim-plant: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def request_stop(signum, _frame):
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    def launcher_died(_signum, _frame):
        threading.Thread(target=outlive_launcher, args=(plant, stop), daemon=True).start()

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    signal.signal(signal.SIGUSR1, launcher_died)
    try:
        serial_ports = open_serial_ports(plant, args.serial_pty)
    except UsageError as exc:
        plant.close()
        print(f"sim-plant: {exc}", file=sys.stderr)
        return 2
    if args.log_dir is not None:              # a disk that fills loses <= 1 s of the plant's logs
        reserve_ballast(args.log_dir, _log_bytes(args), "plant")
    try:
        plant.run(stop, until_s=args.duration)
    finally:
        for port in serial_ports:
            port.close()
        plant.close()
        drop_ballast()
    return 0


def outlive_launcher(plant: Plant, stop: threading.Event, linger_s: float = ORPHAN_LINGER_S,
                     settled_s: float = ORPHAN_SETTLED_S) -> None:
    """The launcher is gone (SIGUSR1, its parent-death signal): keep flying until
    no vehicle has been in OFFBOARD for ``settled_s`` (its companion's Hold/Land took and a
    HEARTBEAT has shown it), at most ``linger_s`` [s; wall]; then stop the plant. What it saw goes
    into plant_summary.json as ``launcher_lost``."""
    log.warning("SIGUSR1: the launcher is gone: running on until every vehicle is out of OFFBOARD "
                "(at most %g s)", linger_s)
    start = time.monotonic()
    t_lost, settled_since = plant.t, None
    while not stop.wait(0.02):               # a bounded watch on the plant's modes, 50 Hz
        now = time.monotonic()
        in_offboard = bool(np.any(plant.autopilot.mode == FlightMode.OFFBOARD))
        settled_since = None if in_offboard else (settled_since or now)
        if now - start >= linger_s or (settled_since is not None and now - settled_since >= settled_s):
            break
    modes = {str(v.vehicle_id): {"mode": plant.autopilot.flight_mode(i).name, "armed": bool(plant.autopilot.armed[i])}
             for i, v in enumerate(plant.vehicles)}
    plant.summary_extra["launcher_lost"] = {"t_s": t_lost, "lingered_s": round(time.monotonic() - start, 3),
                                            "all_out_of_offboard": settled_since is not None, "vehicles": modes}
    log.warning("stopping %.2f s after the launcher: %s", time.monotonic() - start,
                ", ".join(f"{vid} {m['mode']}" for vid, m in modes.items()))
    stop.set()


def open_serial_ports(plant: Plant, specs: list[str]) -> list[SerialPort]:
    """``--serial-pty ID=PATH[:BAUD]`` values -> started pty bridges (sim_plant.serial_port)."""
    net = plant.config.network
    index = {v.vehicle_id: i for i, v in enumerate(plant.vehicles)}
    ports: list[SerialPort] = []
    try:
        for spec in specs:
            head, sep, tail = spec.partition("=")
            path, _, baud = tail.rpartition(":") if tail.rpartition(":")[2].isdigit() else (tail, "", "921600")
            if not sep or not head.strip().isdigit() or int(head) not in index or not path:
                raise UsageError(f"--serial-pty {spec!r}: need ID=PATH[:BAUD] with ID one of {sorted(index)}")
            i = index[int(head)]
            ports.append(SerialPort(path, int(baud), plant.endpoints[i].listen_address,
                                    (net.companion_host, net.companion_port_base + i)))
    except (OSError, ValueError, UsageError) as exc:
        for port in ports:
            port.close()
        raise exc if isinstance(exc, UsageError) else UsageError(f"--serial-pty: {exc}") from None
    for port in ports:
        port.start()
    return ports


if __name__ == "__main__":
    sys.exit(main())
