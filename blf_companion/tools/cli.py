"""Console entry point ``blf-fleet`` (run / simulate / validate / report).

Thin shells over library functions; exit status 0 = success, 1 = the mission ran but failed
(breach, abort), 2 = bad input (nothing ran). Errors are one line each, ``blf-fleet: <message>``
(as blf-companion and sim-plant write theirs); figures are printed rounded (:func:`figure`).
"""
from __future__ import annotations

import argparse
import copy
import logging
import math
import re
import sys
import tempfile
import time
from pathlib import Path

import yaml

from ..flight import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK
from ..control.feasibility import check_feasibility
from ..assembly import CONTROLLER_VARIANTS
from ..control.dmpc import DMPC
from ..control.formation import COMPENSATED, PAPER, REGULARIZED
from ..mission import TIMED_FAULTS, FaultConfig, FaultKind, MissionError, load_mission, mission_from_document
from ..outdir import REPORT_BYTES, SIM_PARTS, SITL_PARTS, OutputDirError, check_output_dir, estimated_bytes
from ..protocol import COMPANION_PORT_BASE
from ..runlog import CONFIG_FILE, EventKind, FlightStatus, figure
from ..version import package_version

ROUTINE_EVENTS = (EventKind.FLEET_READY, EventKind.START, EventKind.END)
"""events of every healthy flight: ``simulate`` prints the others"""
PROG = "blf-fleet"
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


def error(message: str) -> None:
    """Print one error line in the tools' common style."""
    print(f"{PROG}: {message}", file=sys.stderr)


def _fleet_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Fly a quadcopter formation with the distributed BLF law "
                    "(Sadeghzadeh-Nokhodberiz et al. 2024) and report on it.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="log more: -v INFO (what each step does), -vv DEBUG")
    parser.add_argument("--log-level", choices=LOG_LEVELS, default=None,
                        help="log level of the tool's own log lines on stderr (default WARNING; overrides -v)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser(
        "run", help="fly the mission with real processes through the SITL (or external autopilots)",
        description="Start the Zenoh side (a mesh of loopback peers, or a router for fleets of more than "
                    "5 vehicles), sim-plant (unless the mission's autopilots is external) and one "
                    "blf-companion per vehicle; show a live status; stop everything cleanly at the end "
                    "or on Ctrl-C; write the run folder and the report (with the offline simulation of "
                    "the same file beside it). Exit 0 if every vehicle completed the mission.")
    run.add_argument("config", type=Path, help="mission YAML file")
    run.add_argument("--out", type=Path, default=None,
                     help="run folder to write (default: runs/<fleet>-run-<UTC time>)")
    run.add_argument("--speed", type=float, default=1.0, metavar="X",
                     help="plant time per wall time (default 1; >1 runs faster than real time)")
    run.add_argument("--port-base", type=int, default=COMPANION_PORT_BASE, metavar="PORT",
                     help="UDP port of vehicle 0's companion link (PX4 SITL convention, default 14540); "
                          "the plant listens on PORT+40+i (PORT+N+i above 40 vehicles)")
    run.add_argument("--no-compare", action="store_true",
                     help="do not also run the offline simulation for comparison")
    run.add_argument("--vehicles-per-process", type=int, default=1, metavar="K",
                     help="SITL fleets on one machine: fly up to K vehicles from each companion "
                          "process (each keeps its own link, bus, logs and fail-safes; one event "
                          "loop serves them). Needs the router, so applies above 5 vehicles. "
                          "Default 1: one process per vehicle, as on real vehicles")
    run.add_argument("--quiet", action="store_true", help="no live status")
    run.add_argument("--variant", choices=CONTROLLER_VARIANTS, default=None,
                     help="controller variant to fly (default: the mission's controller.variant); the "
                          "companions then fly RUN/config.yaml, the mission with it")
    run.add_argument("--key-file", type=Path, default=None, metavar="PATH",
                     help="key (32 raw bytes or 64 hex digits) that signs MAVLink and authenticates the "
                          "neighbour records; default: a fresh key per run, RUN/fleet.key (mode 0600)")
    run.add_argument("--unsigned", action="store_true",
                     help="no MAVLink signing, no record authentication (a warning says so): any "
                          "process on the machine can then command the vehicles")
    _add_neighbour_link_flags(run)

    sim = sub.add_parser(
        "simulate", help="fly the mission offline: the companions' own flight logic over sim_plant, in lockstep",
        description="Fly the mission offline in one process, deterministically: every vehicle's "
                    "companion flight logic (phases, takeoff and join, the formation law at "
                    "rates.control_hz, fail-safes, end action) over sim_plant's autopilots (Eq. 30 at "
                    "rates.attitude_hz) and RK4 dynamics (rates.physics_hz), neighbour records on an "
                    "in-memory bus, on a simulated clock. Writes a run folder (per-vehicle CSV logs, "
                    "run.json with the same events as a SITL run, metrics.json, plots, report.md). "
                    "By default the other controller variant is flown too, into RUN/variants/, and "
                    "compared in the report. Faults come from simulation.faults in the mission and "
                    "from --fault.",
        epilog="Exit 0 if every vehicle completed the mission, 1 if not (breach, fail-safe), 2 bad input.")
    sim.add_argument("config", type=Path, help="mission YAML file")
    sim.add_argument("--out", type=Path, default=None,
                     help="run folder to write (default: runs/<fleet>-simulate-<UTC time>)")
    sim.add_argument("--variant", choices=CONTROLLER_VARIANTS, default=None,
                     help="controller variant to fly (default: the mission's controller.variant); "
                          "dmpc is the distributed MPC baseline, compared with the mission's BLF law")
    sim.add_argument("--duration", type=float, default=None, metavar="S",
                     help="mission duration [s] (default: the mission's duration_s)")
    sim.add_argument("--no-compare", action="store_true",
                     help="do not also fly the other variant for comparison")
    sim.add_argument("--time-steps", action="store_true",
                     help="time every control step with the companion's stopwatch (the report's calculation "
                          "time and the BLF : DMPC compute ratio, both variants in this one run); the run is "
                          "then not byte-identical")
    sim.add_argument("--fault", action="append", default=[], metavar="KIND:VEHICLE@T[+S]",
                     help="inject a fault at mission time T [s]: companion_dies:2@8 (vehicle 2's companion "
                          "stops dead, as a SIGKILL), autopilot_silent:1@5+2 (vehicle 1's autopilot link "
                          "carries nothing for 2 s), neighbour_silent:2@8+1 (vehicle 2's neighbour link "
                          "carries nothing for 1 s, both ways); repeat for more")
    sim.add_argument("--neighbour-delay", type=float, default=None, metavar="S",
                     help="extra delay of every neighbour record [s] (default: simulation.neighbour_link.delay_s)")
    sim.add_argument("--neighbour-drop", type=float, default=None, metavar="P",
                     help="probability that a neighbour record is lost, 0 <= P < 1 (default: "
                          "simulation.neighbour_link.drop_probability)")
    sim.add_argument("--neighbour-jitter", type=float, default=None, metavar="S",
                     help="extra delay drawn uniform in [0, S] per record and receiver [s]; reorders records "
                          "less than S apart (default: simulation.neighbour_link.jitter_s)")
    sim.add_argument("--neighbour-duplicate", type=float, default=None, metavar="P",
                     help="probability that a neighbour record arrives twice, 0 <= P < 1 (default: "
                          "simulation.neighbour_link.duplicate_probability)")
    sim.add_argument("--neighbour-reorder", type=float, default=None, metavar="P",
                     help="probability that a record is held back reorder_hold_s (default 20 ms) more, so later "
                          "ones overtake it, 0 <= P < 1 (default: simulation.neighbour_link.reorder_probability)")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")

    camp = sub.add_parser(
        "campaign", help="Monte Carlo safety campaign: many perturbed offline runs, breach rate with its CI",
        description="Fly the mission offline N times from perturbed starts (initial position errors up to a "
                    "fraction of each tracking and pairwise barrier, velocity errors, sensor noise, gusts, "
                    "neighbour delay and loss; the envelope is the mission's campaign section, the flags "
                    "override it), in parallel processes. Run k uses seed S + k, so the campaign is "
                    "reproducible from its seed. Writes campaign.json, campaign.md (breach rate with its "
                    "95 %% Wilson interval, margins, RMSE, saturation), margins.png and worst_run.yaml (the "
                    "worst run as a mission file: blf-fleet simulate flies it again).",
        epilog="Exit 0 if no run breached a barrier, 1 if one did, 2 bad input.")
    camp.add_argument("config", type=Path, help="mission YAML file")
    camp.add_argument("--runs", type=int, required=True, metavar="N", help="number of runs")
    camp.add_argument("--seed", type=int, default=0, metavar="S", help="seed of run 0 (default 0)")
    camp.add_argument("--jobs", type=int, default=None, metavar="J",
                      help="parallel processes (default: the cores this process may use)")
    camp.add_argument("--out", type=Path, default=None,
                      help="folder to write (default: runs/<fleet>-campaign-<UTC time>)")
    camp.add_argument("--duration", type=float, default=None, metavar="S",
                      help="mission time per run [s] (default: the mission's duration_s)")
    camp.add_argument("--variant", choices=CONTROLLER_VARIANTS, default=None, help="controller variant (default: the mission's)")
    env = camp.add_argument_group("envelope (default: the mission's campaign section)")
    for flag, name, unit in (("--track-fraction", "track_fraction", "of each tracking Omega"),
                             ("--pair-fraction", "pair_fraction", "of each pairwise Omega_ij"),
                             ("--velocity-error", "velocity_error_mps", "m/s, per axis"),
                             ("--position-noise", "position_noise_std_m", "m, std"),
                             ("--velocity-noise", "velocity_noise_std_mps", "m/s, std"),
                             ("--gust-std", "gust_std_mps", "m/s"),
                             ("--neighbour-delay", "neighbour_delay_s", "s, drawn uniform up to it"),
                             ("--neighbour-drop", "neighbour_drop_probability", "probability per record")):
        env.add_argument(flag, dest=name, type=float, default=None, metavar="X", help=f"largest draw ({unit})")
    env.add_argument("--on-ground", dest="in_air", action="store_false", default=None,
                     help="keep a ground start's takeoff and join (errors then start at zero)")
    camp.add_argument("--quiet", action="store_true", help="no progress counter")

    val = sub.add_parser("validate", help="check a mission file and exit",
                         description="Load and validate a mission file (schema, graph, barrier "
                                     "precondition, the barriers' feasibility against the vehicles' tilt, "
                                     "thrust and bandwidth limits, as every companion checks it before "
                                     "arming); print one line per finding, with its numbers. Exit 0 if valid "
                                     "(warnings included), 2 if not or if a barrier breach is certain.")
    val.add_argument("config", type=Path, help="mission YAML file")

    sch = sub.add_parser("schema", help="print the mission file's JSON Schema (for editors)",
                         description="Print the JSON Schema of the mission file, generated from the one "
                                     "schema the loader checks (configs/mission.schema.json is this output; "
                                     "point your editor's YAML support at it, e.g. a first line "
                                     "'# yaml-language-server: $schema=mission.schema.json').")
    sch.add_argument("--out", type=Path, default=None, help="write it to this file instead of stdout")

    rep = sub.add_parser("report", help="re-render the report of a run folder",
                         description="Recompute metrics.json, the plots and report.md from the logs in RUN_DIR.")
    rep.add_argument("run_dir", type=Path, help="a run folder written by simulate (or run)")
    return parser


def _default_run_dir(mission, kind: str) -> Path:
    """runs/<fleet>-<kind>-<UTC time>: a new folder per run."""
    return Path("runs") / f"{mission.fleet}-{kind}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"


def _load(path: Path, *, quiet_feasibility: bool = False):
    """(mission, its feasibility level), or (None, None) after printing the one-line reason; also
    (None, "refuse") after its findings when the feasibility check finds a barrier breach certain,
    so nothing flies it. Warnings are printed unless ``quiet_feasibility``."""
    try:
        mission = load_mission(path)
    except MissionError as exc:
        for line in exc.lines():              # every problem, one line each
            error(line)
        return None, None
    for note in mission.notes:
        print(note)
    report = check_feasibility(mission)      # the same check every companion's preflight makes
    for line in report.lines():
        if not quiet_feasibility or line.startswith("refuse"):
            print(f"{path}: {line}", file=sys.stderr if line.startswith("refuse") else sys.stdout)
    if report.level == "refuse":
        error(f"{path}: infeasible: a barrier breach is certain (see 'refuse' above)")
        return None, report.level
    return mission, report.level


def parse_fault(text: str, mission) -> FaultConfig:
    """``KIND:VEHICLE@T[+S]`` -> FaultConfig; raises ValueError naming the problem."""
    match = re.fullmatch(r"([a-z_]+):(\d+)@([0-9.]+)(?:\+([0-9.]+))?", text.strip())
    kinds = [k.value for k in FaultKind]
    if match is None or match.group(1) not in kinds:
        raise ValueError(f"--fault {text!r}: expected KIND:VEHICLE@T[+S] with KIND one of {', '.join(kinds)}")
    kind, vehicle, at_s = FaultKind(match.group(1)), int(match.group(2)), float(match.group(3))
    if vehicle not in mission.vehicle_ids:
        raise ValueError(f"--fault {text!r}: no vehicle {vehicle} in the mission")
    if (kind in TIMED_FAULTS) != (match.group(4) is not None):
        raise ValueError(f"--fault {text!r}: +S (a duration) goes with {' and '.join(k.value for k in TIMED_FAULTS)} "
                         "only")
    for_s = float(match.group(4)) if match.group(4) is not None else math.inf
    if kind in TIMED_FAULTS and not for_s > 0:
        raise ValueError(f"--fault {text!r}: the duration must be > 0")
    return FaultConfig(kind, vehicle, at_s, for_s)


def _with_flags(mission, section: tuple[str, ...], values: dict, flags: str):
    """``mission`` with the flags' ``values`` (None: not given) laid over its section ``section``
    (a key path), validated by the mission schema like the file itself; raises MissionError."""
    given = {key: value for key, value in values.items() if value is not None}
    if not given:
        return mission
    raw = copy.deepcopy(dict(mission.raw))
    node = raw
    for key in section:
        node = node[key]
    node.update(given)
    return mission_from_document(raw, f"{mission.source} with {flags}")


def _output_dir_ok(path: Path, needed_bytes: int, flag: str = "--out") -> bool:
    """check_output_dir, its refusal printed as the tool's one error line (then exit 2)."""
    try:
        check_output_dir(path, needed_bytes, flag)
    except OutputDirError as problem:
        error(str(problem))
        return False
    return True


def _simulate(args) -> int:
    from .report import write_report
    from .simulate import progress_bar, simulate

    mission, _ = _load(args.config)
    if mission is None:
        return EXIT_BAD_INPUT
    if args.duration is not None and not args.duration > 0:
        error("--duration must be > 0")
        return EXIT_BAD_INPUT
    try:
        faults = [parse_fault(text, mission) for text in args.fault]
        mission = _with_flags(mission, ("simulation", "neighbour_link"),
                              {"delay_s": args.neighbour_delay, "drop_probability": args.neighbour_drop,
                               "jitter_s": args.neighbour_jitter, "duplicate_probability": args.neighbour_duplicate,
                               "reorder_probability": args.neighbour_reorder},
                              "--neighbour-delay/-drop/-jitter/-duplicate/-reorder")
    except (ValueError, MissionError) as exc:
        error(str(exc))
        return EXIT_BAD_INPUT
    out = args.out or _default_run_dir(mission, "simulate")
    variant = args.variant or mission.controller.variant
    runs = [(variant, out)]
    if not args.no_compare:
        other = _comparison_variant(variant, mission.controller.variant)
        runs.append((other, out / "variants" / other))
    if not _output_dir_ok(out, len(runs) * estimated_bytes(mission, SIM_PARTS, duration_s=args.duration)):
        return EXIT_BAD_INPUT
    main_status = None
    for name, run_dir in runs:
        progress = None if args.quiet else progress_bar(f"{name:>11}")
        result = simulate(mission, run_dir, variant=name, duration_s=args.duration, faults=faults,
                          progress=progress, time_steps=args.time_steps)
        for event in result.events:
            if event["kind"] not in ROUTINE_EVENTS and not event["detail"].startswith(FlightStatus.COMPLETED):
                print(f"{name}: vehicle {event['vehicle']}: {event['kind']} at t={figure(event['t_s'])} s: "
                      f"{event['detail']}", file=sys.stderr)
        for vehicle, rows in result.controller_rows_lost.items():
            print(f"{name}: vehicle {vehicle}: {rows} controller rows not logged (the disk refused them)",
                  file=sys.stderr)
        main_status = main_status or result.status
    metrics = write_report(out)
    print(f"variant {variant}: {metrics['status']}; rmse {figure(metrics['rmse_m'])} m, steady-state error "
          f"{figure(metrics['steady_state_error_m'])} m, settling {figure(metrics['settling_time_s'])} s, "
          f"min barrier margin {figure(metrics['min_barrier_margin'])}")
    report_written(metrics, out)
    return EXIT_OK if main_status is FlightStatus.COMPLETED and not metrics["unwritten"] else EXIT_FAILED


def _comparison_variant(variant: str, mission_variant: str) -> str:
    """The variant simulate flies beside ``variant``: DMPC beside the mission's BLF law
    (compensated if the mission itself is dmpc); a BLF law beside another BLF law."""
    if variant == DMPC:
        return COMPENSATED if mission_variant == DMPC else mission_variant
    return PAPER if variant == REGULARIZED else REGULARIZED


def _add_neighbour_link_flags(run: argparse.ArgumentParser) -> None:
    """``blf-fleet run``'s neighbour-link flags: Zenoh's transport and kernel-level loss."""
    from .fleet import ZENOH_TRANSPORTS
    run.add_argument("--no-gcs", action="store_true",
                     help="sim-plant streams to no ground station (by default it also sends every vehicle's "
                          "telemetry to a GCS port, for QGroundControl or MAVProxy: twice the datagrams, a "
                          "noticeable share of the plant's CPU at 50-100 vehicles)")
    run.add_argument("--zenoh-transport", choices=tuple(ZENOH_TRANSPORTS), default="tcp",
                     help="Zenoh's links between the vehicles, on 127.0.0.1: tcp (default; a lost "
                          "segment is sent again, late), udp (unicast datagrams: a lost one is gone, "
                          "as on a radio, declarations and liveliness tokens too) or tcp+udp (Zenoh "
                          "multi-link, up to 5 vehicles: the session, declarations, liveliness and "
                          "queries over TCP, the neighbour records over UDP; --neighbour-loss-kernel "
                          "then drops only the UDP packets: record loss)")
    run.add_argument("--neighbour-loss-kernel", type=float, default=None, metavar="P",
                     help="fly the fleet in a private network namespace (its own loopback; the host's "
                          "network and firewall untouched) where the kernel (nftables, numgen random) "
                          "drops each vehicle's Zenoh packets with probability P in [0, 1), per vehicle "
                          "and packet; the counts go to run.json. Needs root and nft; one vehicle per "
                          "companion process; SITL autopilots only")


def _neighbour_loss_refusal(args, mission) -> str | None:
    """Why ``--zenoh-transport`` or ``--neighbour-loss-kernel`` cannot be honoured (one line), or None."""
    from . import netns
    from .fleet import transport_refusal
    why = transport_refusal(args.zenoh_transport, mission)
    if why is not None or args.neighbour_loss_kernel is None:
        return why
    if not 0.0 <= args.neighbour_loss_kernel < 1.0:
        return "--neighbour-loss-kernel must be in [0, 1)"
    why = netns.unavailable()
    if why is not None:
        return f"--neighbour-loss-kernel {why}"
    if mission.autopilots != "sitl":
        return "--neighbour-loss-kernel: external autopilots are outside the fleet's private network namespace"
    if args.vehicles_per_process != 1:
        return "--neighbour-loss-kernel tells vehicles apart by process: needs --vehicles-per-process 1"
    return None


def _run(args) -> int:
    from ..signing import SigningKeyError
    from .fleet import PortsTaken, run_fleet
    from .netns import KernelLossError

    mission, _ = _load(args.config)
    if mission is None:
        return EXIT_BAD_INPUT
    if not (args.speed > 0 and args.speed < 1000):
        error("--speed must be in (0, 1000)")
        return EXIT_BAD_INPUT
    if args.vehicles_per_process < 1:
        error("--vehicles-per-process must be >= 1")
        return EXIT_BAD_INPUT
    if args.unsigned and args.key_file is not None:
        error("--unsigned and --key-file exclude each other")
        return EXIT_BAD_INPUT
    refusal = _neighbour_loss_refusal(args, mission)
    if refusal is not None:
        error(refusal)
        return EXIT_BAD_INPUT
    if any(f.kind is FaultKind.NEIGHBOUR_SILENT for f in mission.simulation.faults):
        error(f"{args.config}: simulation.faults: neighbour_silent is offline only (blf-fleet simulate); for real "
              "processes see --neighbour-loss-kernel")
        return EXIT_BAD_INPUT
    if args.vehicles_per_process != 1 and any(f.kind is FaultKind.COMPANION_DIES for f in mission.simulation.faults):
        error(f"{args.config}: simulation.faults: companion_dies kills its vehicle's companion process: "
              "needs --vehicles-per-process 1")
        return EXIT_BAD_INPUT
    out = args.out or _default_run_dir(mission, "run")
    needed = estimated_bytes(mission, SITL_PARTS) + (0 if args.no_compare else estimated_bytes(mission, SIM_PARTS))
    if not _output_dir_ok(out, needed):
        return EXIT_BAD_INPUT
    config = args.config
    if args.variant is not None:      # every process reads the mission file: give them the variant's
        from .simulate import with_variant
        mission = with_variant(mission, args.variant)
        out.mkdir(parents=True, exist_ok=True)
        config = out / CONFIG_FILE
        config.write_text(yaml.safe_dump(mission.raw, sort_keys=False))
    try:
        return run_fleet(mission, config, out, speed=args.speed, port_base=args.port_base,
                         compare_offline=not args.no_compare, quiet=args.quiet,
                         vehicles_per_process=args.vehicles_per_process, key_file=args.key_file,
                         unsigned=args.unsigned, transport=args.zenoh_transport, gcs=not args.no_gcs,
                         neighbour_loss_kernel=args.neighbour_loss_kernel)
    except (PortsTaken, SigningKeyError) as problem:
        error(str(problem))
        return EXIT_BAD_INPUT
    except KernelLossError as problem:
        error(f"--neighbour-loss-kernel: {problem}")
        return EXIT_BAD_INPUT
    except OSError as problem:        # writing the run folder's first files (key, config): nothing started
        error(f"--out {out}: {problem.strerror or problem}")
        return EXIT_BAD_INPUT


def _validate(args) -> int:
    mission, level = _load(args.config)
    if mission is None:
        return EXIT_BAD_INPUT
    verdict = "ok" if level == "ok" else "ok with warnings"
    print(f"{args.config}: {verdict} ({len(mission.vehicles)} vehicles, {len(mission.edges)} edges, "
          f"variant {mission.controller.variant}, {figure(mission.duration_s)} s)")
    return EXIT_OK


def _schema(args) -> int:
    import json
    from ..mission import json_schema

    text_ = json.dumps(json_schema(), indent=2) + "\n"
    if args.out is None:
        sys.stdout.write(text_)
    else:
        args.out.write_text(text_)
        print(f"schema: {args.out}")
    return EXIT_OK


def _report(args) -> int:
    from .report import write_report

    if not args.run_dir.is_dir():
        error(f"{args.run_dir}: no such folder")
        return EXIT_BAD_INPUT
    try:
        metrics = write_report(args.run_dir)
    except ValueError as problem:            # neither run.json nor config.yaml
        error(str(problem))
        return EXIT_BAD_INPUT
    report_written(metrics, args.run_dir)
    return EXIT_OK if not metrics["unwritten"] else EXIT_FAILED


def report_written(metrics: dict, run_dir: Path) -> None:
    """Print where the report is, what of the folder is missing, and what could not be written."""
    for line in metrics["missing"]:
        print(f"report: missing: {line}", file=sys.stderr)
    for name, why in metrics["unwritten"].items():
        error(f"{run_dir / name}: not written: {why}")
    print(f"report: {run_dir / 'report.md'}")


def _campaign(args) -> int:
    from .campaign import Envelope, default_jobs, progress_counter, run_campaign

    mission, _ = _load(args.config)
    if mission is None:
        return EXIT_BAD_INPUT
    names = ("track_fraction", "pair_fraction", "velocity_error_mps", "position_noise_std_m",
             "velocity_noise_std_mps", "gust_std_mps", "neighbour_delay_s", "neighbour_drop_probability", "in_air")
    try:
        if args.runs < 1 or (args.jobs is not None and args.jobs < 1):
            raise ValueError("--runs and --jobs must be >= 1")
        if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
            raise ValueError("--duration must be a number > 0")
        mission = _with_flags(mission, ("campaign",), {name: getattr(args, name) for name in names},
                              "the campaign flags")
    except (ValueError, MissionError) as exc:
        error(str(exc))
        return EXIT_BAD_INPUT
    out = args.out or _default_run_dir(mission, "campaign")
    jobs = args.jobs or default_jobs()
    # Each worker flies its run in a temporary folder (deleted after); the campaign folder gets the summary.
    if not (_output_dir_ok(out, REPORT_BYTES) and _output_dir_ok(
            Path(tempfile.gettempdir()), min(jobs, args.runs) * estimated_bytes(mission, SIM_PARTS, duration_s=args.duration,
                                                                                report=False), "the temporary folder")):
        return EXIT_BAD_INPUT
    summary = run_campaign(mission, out, runs=args.runs, seed=args.seed, jobs=jobs,
                           envelope=Envelope.of(mission), duration_s=args.duration, variant=args.variant,
                           progress=None if args.quiet else progress_counter())
    low, high = summary["breach_rate_95ci"]
    print(f"campaign: {summary['breaches']} breach(es) in {summary['runs']} runs (95 % CI {low:.3f}-{high:.3f}); "
          f"min barrier margin {summary['min_barrier_margin']['min']:.3f}; {summary['runs_per_minute']:.1f} runs/min")
    print(f"report: {out / 'campaign.md'}")
    return EXIT_OK if summary["breaches"] == 0 else EXIT_FAILED


def _log_to_stderr(level: str) -> None:
    """The tool's log lines at ``level`` and up on stderr (the handler filters, so a run log that
    lowers the root logger's level for its file does not flood the terminal)."""
    root = logging.getLogger()
    if _STDERR_LOG not in root.handlers:
        _STDERR_LOG.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root.addHandler(_STDERR_LOG)
    _STDERR_LOG.setLevel(level)
    root.setLevel(level)


_STDERR_LOG = logging.StreamHandler(sys.stderr)


def fleet(argv: list[str] | None = None) -> int:
    """``blf-fleet`` as a function (for tests): returns the exit status."""
    args = _fleet_parser().parse_args(argv)
    logging.raiseExceptions = False     # a log line the disk cannot take is dropped, never a traceback
    _log_to_stderr(args.log_level or LOG_LEVELS[max(2 - args.verbose, 0)])
    commands = {"run": _run, "simulate": _simulate, "campaign": _campaign, "validate": _validate,
                "schema": _schema, "report": _report}
    return commands[args.command](args)


def fleet_main() -> None:
    sys.exit(fleet())


if __name__ == "__main__":
    fleet_main()
