"""``blf-companion``'s command line: a thin shell over :func:`blf_companion.companion.run`."""
from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
from pathlib import Path

from .companion import log, resolve_options, run, run_several
from .flight import VehicleTag
from .flight import EXIT_BAD_INPUT
from .outdir import COMPANION_PARTS, OutputDirError, check_output_dir, estimated_bytes
from .runlog import drop_ballast, reserve_ballast
from .link_urls import parse_link_url
from .mission import MissionError, load_mission
from .signing import SigningKeyError
from .version import package_version


VEHICLE_ENV = "BLF_VEHICLE_ID"
"""the vehicle this drone flies, when --vehicle is not given (e.g. from a systemd unit's environment)"""


def vehicle_ids_from(args_vehicle: list[int] | None, environ) -> list[int]:
    """--vehicle values, else $BLF_VEHICLE_ID; ValueError naming what is missing or wrong."""
    if args_vehicle:
        return args_vehicle
    text = environ.get(VEHICLE_ENV, "").strip()
    if not text:
        raise ValueError(f"--vehicle: give the vehicle id, or set ${VEHICLE_ENV}")
    if not text.isdigit():
        raise ValueError(f"${VEHICLE_ENV}={text!r}: not a vehicle id")
    return [int(text)]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="blf-companion",
        description="Fly one vehicle of a BLF formation: MAVLink to its autopilot, Zenoh to its "
                    "graph neighbours, the paper's distributed formation law (Theorems 1-2) "
                    "streamed as SET_ATTITUDE_TARGET. Settings come from the mission file; the "
                    "flags below override them.",
        epilog="MAVLink signing key: the vehicle's signing_key_file in the mission, else "
               "$BLF_MAVLINK_KEY_FILE (a path), else $BLF_MAVLINK_KEY (64 hex digits); fleet key "
               "(authenticates neighbour records): companion.fleet_key_file, else "
               "$BLF_FLEET_KEY_FILE, else $BLF_FLEET_KEY; keys are never on the command line, "
               "only paths. Exit status: 0 mission completed or stopped by SIGINT/SIGTERM "
               "(the vehicle is first handed to companion.stop_action, Hold by default), 1 the "
               "mission failed (fail-safe, timeout, link lost), 2 bad input or refused before "
               "arming, 3 gave up before commanding the vehicle at all (no autopilot heartbeat, "
               "fleet not ready): the only one deploy/blf-companion@.service restarts.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    parser.add_argument("--config", type=Path, required=True, metavar="MISSION.yaml",
                        help="mission file (vehicles, graph, gains, reference, companion settings)")
    parser.add_argument("--vehicle", type=int, action="append", metavar="ID", default=None,
                        help="id of the vehicle to fly (vehicles[].id in the mission), so one mission "
                             f"file serves the whole fleet (default: ${VEHICLE_ENV}); repeat it to "
                             "fly several vehicles from one process, for SITL fleets too large for "
                             "a process each (they need a Zenoh router)")
    parser.add_argument("--autopilot-url", metavar="URL", action="append", default=None,
                        help="connection to the autopilot, MAVSDK's or pymavlink's form: "
                             "serial:///dev/ttyAMA0:921600, serial_flowcontrol:///dev/ttyUSB0:921600 "
                             "(RTS/CTS), udpin://0.0.0.0:14540, udpout://HOST:PORT, tcpout://HOST:PORT, "
                             "udpin:127.0.0.1:14540, /dev/ttyACM0,921600; with several --vehicle, "
                             "ID=URL, repeated "
                             "(default: the vehicle's autopilot_url, else "
                             "udpin:127.0.0.1:<14540 + its index>)")
    parser.add_argument("--zenoh-listen", action="append", metavar="ENDPOINT", default=None,
                        help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447; repeat for more "
                             "(default: the vehicle's zenoh.listen)")
    parser.add_argument("--zenoh-connect", action="append", metavar="ENDPOINT", default=None,
                        help="zenoh endpoint to connect to (other vehicles or a router); repeat for "
                             "more (default: the vehicle's zenoh.connect)")
    parser.add_argument("--zenoh-config", metavar="FILE", default=None,
                        help="zenoh JSON5 config file (TLS, user/password, access control), passed "
                             "through; listen/connect endpoints override its own "
                             "(default: the vehicle's zenoh.config_file)")
    parser.add_argument("--zenoh-mode", choices=["peer", "client"], default=None,
                        help="zenoh session mode: peer (a mesh of companions) or client (behind a "
                             "router) (default: the vehicle's zenoh.mode, else the config file's, "
                             "else peer)")
    parser.add_argument("--log-dir", type=Path, default=None, metavar="DIR",
                        help="run folder for controller_<id>.csv, mavlink_<id>.tlog, "
                             "companion_<id>.log/.json (default: companion.log_dir, else runs/<fleet>)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="mission length in seconds of mission time (default: duration_s)")
    parser.add_argument("--signing-key-file", default=None, metavar="PATH",
                        help="file holding the MAVLink 2 signing key (32 raw bytes or 64 hex digits); "
                             "overrides the mission's signing_key_file")
    parser.add_argument("--fleet-key-file", default=None, metavar="PATH",
                        help="file holding the fleet key that authenticates neighbour records (32 raw "
                             "bytes or 64 hex digits); overrides companion.fleet_key_file. Without "
                             "any fleet key the records are unauthenticated (a warning says so)")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        help="log verbosity (INFO shows everything the companion does)")
    return parser


def _configure_logging(level: str, vehicle_ids: list[int], log_dir: Path) -> None:
    """stderr gets every record; companion_<id>.log its vehicle's (all records with one vehicle)."""
    formatter = logging.Formatter("%(asctime)s %(levelname)s companion %(vehicle)s %(name)s: %(message)s")
    root = logging.getLogger()
    root.setLevel(level)
    single = vehicle_ids[0] if len(vehicle_ids) == 1 else None
    handlers = [(logging.StreamHandler(sys.stderr), VehicleTag(single if single is not None else "-"))]
    handlers += [(logging.FileHandler(log_dir / f"companion_{vid}.log", mode="w"),
                  VehicleTag(vid, only=None if single is not None else vid)) for vid in vehicle_ids]
    for handler, tag in handlers:
        handler.addFilter(tag)
        handler.setFormatter(formatter)
        root.addHandler(handler)


def autopilot_urls(values: list[str] | None, vehicle_ids: list[int]) -> dict[int, str | None]:
    """``--autopilot-url`` values -> id -> URL (None: the mission's). One vehicle takes a plain
    URL; several take ``ID=URL`` entries. Raises ValueError naming the problem."""
    urls: dict[int, str | None] = dict.fromkeys(vehicle_ids)
    for value in values or []:
        head, sep, tail = value.partition("=")
        if not sep or not head.strip().isdigit():
            if len(vehicle_ids) != 1 or len(values) != 1:
                raise ValueError(f"--autopilot-url {value!r}: with several --vehicle, give ID=URL")
            urls[vehicle_ids[0]] = value
            continue
        vehicle_id = int(head)
        if vehicle_id not in urls:
            raise ValueError(f"--autopilot-url {value!r}: vehicle {vehicle_id} is not one of --vehicle")
        urls[vehicle_id] = tail
    return urls


def main(argv: list[str] | None = None) -> int:
    """``blf-companion`` as a function: parse, load, install signal handlers, run."""
    args = build_parser().parse_args(argv)
    try:
        vehicle_ids = vehicle_ids_from(args.vehicle, os.environ)
        mission = load_mission(args.config)
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            raise ValueError("--duration must be a number > 0")
        if len(set(vehicle_ids)) != len(vehicle_ids):
            raise ValueError(f"--vehicle: an id is given twice ({vehicle_ids})")
        if len(vehicle_ids) > 1 and args.zenoh_listen:
            raise ValueError("--zenoh-listen takes one --vehicle: vehicles sharing a process reach "
                             "the fleet through a router (--zenoh-connect, --zenoh-mode client)")
        urls = autopilot_urls(args.autopilot_url, vehicle_ids)
        options = {vid: resolve_options(
            mission, vid, autopilot_url=urls[vid], zenoh_listen=args.zenoh_listen,
            zenoh_connect=args.zenoh_connect, zenoh_config=args.zenoh_config, zenoh_mode=args.zenoh_mode,
            log_dir=args.log_dir, duration_s=args.duration, signing_key_file=args.signing_key_file,
            fleet_key_file=args.fleet_key_file)
            for vid in vehicle_ids}
        for option in options.values():
            parse_link_url(option.autopilot_url)      # a malformed URL is bad input, before anything opens
    except (MissionError, SigningKeyError, ValueError) as error:
        print(f"blf-companion: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyError as error:
        print(f"blf-companion: --vehicle: {error.args[0]}", file=sys.stderr)
        return EXIT_BAD_INPUT
    log_dir = options[vehicle_ids[0]].log_dir
    needed = estimated_bytes(mission, COMPANION_PARTS, duration_s=args.duration, vehicles=len(vehicle_ids),
                             report=False)
    try:
        check_output_dir(log_dir, needed, "--log-dir")
    except OutputDirError as error:
        print(f"blf-companion: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    logging.raiseExceptions = False     # a log line the disk cannot take is dropped, never a traceback
    _configure_logging(args.log_level, vehicle_ids, log_dir)
    stop = threading.Event()

    def request_stop(signum, _frame):
        log.info("%s received", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    reserve_ballast(log_dir, needed, f"companion_{vehicle_ids[0]}")   # a disk that fills loses <= 1 s of log
    try:
        if len(vehicle_ids) == 1:
            return run(mission, vehicle_ids[0], options[vehicle_ids[0]], stop=stop)
        return run_several(mission, options, stop=stop)
    except OSError as error:        # e.g. an autopilot URL's port is taken: nothing has flown
        urls = ", ".join(o.autopilot_url for o in options.values())
        # One line on stderr (the log's stream handler) and in companion_<id>.log.
        log.error("cannot open the autopilot link(s) %s: %s", urls, error.strerror or error)
        return EXIT_BAD_INPUT
    finally:
        drop_ballast()


def entry_point() -> None:
    """The ``blf-companion`` console script."""
    sys.exit(main())


if __name__ == "__main__":
    entry_point()
