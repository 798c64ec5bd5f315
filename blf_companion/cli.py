"""Console entry points: ``blf-fleet`` (run / simulate / validate / report) and ``blf-companion``.

Thin shells over library functions; exit status 0 = success, 1 = the mission ran but failed
(breach, abort), 2 = bad input (nothing ran).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .control.formation import PAPER, REGULARIZED, VARIANTS
from .mission import MissionError, load_mission

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def _fleet_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="blf-fleet",
        description="Fly a quadcopter formation with the distributed BLF law "
                    "(Sadeghzadeh-Nokhodberiz et al. 2024) and report on it.")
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
    run.add_argument("--port-base", type=int, default=14540, metavar="PORT",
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

    sim = sub.add_parser(
        "simulate", help="closed loop offline (control core + dynamics, no networking)",
        description="Run the mission offline in one process: the formation law at rates.control_hz, "
                    "the attitude law (Eq. 30) at rates.attitude_hz, RK4 dynamics at rates.physics_hz. "
                    "Writes a run folder (per-vehicle CSV logs, metrics.json, plots, report.md). "
                    "By default the other controller variant is flown too, into RUN/variants/, "
                    "and compared in the report.")
    sim.add_argument("config", type=Path, help="mission YAML file")
    sim.add_argument("--out", type=Path, default=None,
                     help="run folder to write (default: runs/<fleet>-simulate-<UTC time>)")
    sim.add_argument("--variant", choices=VARIANTS, default=None,
                     help="controller variant to fly (default: the mission's controller.variant)")
    sim.add_argument("--duration", type=float, default=None, metavar="S",
                     help="mission duration [s] (default: the mission's duration_s)")
    sim.add_argument("--no-compare", action="store_true",
                     help="do not also fly the other variant for comparison")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")

    val = sub.add_parser("validate", help="check a mission file and exit",
                         description="Load and validate a mission file (schema, graph, barrier "
                                     "precondition); print one line per problem. Exit 0 if valid, 2 if not.")
    val.add_argument("config", type=Path, help="mission YAML file")

    rep = sub.add_parser("report", help="re-render the report of a run folder",
                         description="Recompute metrics.json, the plots and report.md from the logs in RUN_DIR.")
    rep.add_argument("run_dir", type=Path, help="a run folder written by simulate (or run)")
    return parser


def _default_run_dir(mission, kind: str) -> Path:
    """runs/<fleet>-<kind>-<UTC time>: a new folder per run."""
    return Path("runs") / f"{mission.fleet}-{kind}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"


def _load(path: Path):
    """The mission, or None after printing the one-line reason."""
    try:
        return load_mission(path)
    except MissionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None


def _simulate(args) -> int:
    from .report import write_report
    from .simulate import progress_bar, simulate

    mission = _load(args.config)
    if mission is None:
        return EXIT_BAD_INPUT
    if args.duration is not None and not args.duration > 0:
        print("error: --duration must be > 0", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = args.out or _default_run_dir(mission, "simulate")
    variant = args.variant or mission.controller.variant
    runs = [(variant, out)]
    if not args.no_compare:
        other = PAPER if variant == REGULARIZED else REGULARIZED
        runs.append((other, out / "variants" / other))
    main_status = None
    for name, run_dir in runs:
        progress = None if args.quiet else progress_bar(f"{name:>11}")
        result = simulate(mission, run_dir, variant=name, duration_s=args.duration, progress=progress)
        for event in result.events:
            print(f"{name}: {event['kind']} at t={event['t_s']:.3f} s: {event['detail']}", file=sys.stderr)
        main_status = main_status or result.status
    metrics = write_report(out)
    print(f"variant {variant}: {metrics['status']}; rmse {metrics['rmse_m']} m, steady-state error "
          f"{metrics['steady_state_error_m']} m, settling {metrics['settling_time_s']} s, "
          f"min barrier margin {metrics['min_barrier_margin']}")
    print(f"report: {out / 'report.md'}")
    return EXIT_OK if main_status == "completed" else EXIT_FAILED


def _run(args) -> int:
    from .fleet import run_fleet

    mission = _load(args.config)
    if mission is None:
        return EXIT_BAD_INPUT
    if not (args.speed > 0 and args.speed < 1000):
        print("error: --speed must be in (0, 1000)", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.vehicles_per_process < 1:
        print("error: --vehicles-per-process must be >= 1", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = args.out or _default_run_dir(mission, "run")
    return run_fleet(mission, args.config, out, speed=args.speed, port_base=args.port_base,
                     compare_offline=not args.no_compare, quiet=args.quiet,
                     vehicles_per_process=args.vehicles_per_process)


def _validate(args) -> int:
    from .control.feasibility import check_feasibility

    mission = _load(args.config)
    if mission is None:
        return EXIT_BAD_INPUT
    # Feasibility of the barriers against the vehicle's limits (control/feasibility.py).
    report = check_feasibility(mission)
    for line in report.lines():
        print(f"{args.config}: {line}", file=sys.stderr if line.startswith("refuse") else sys.stdout)
    if report.level == "refuse":
        print(f"error: {args.config}: infeasible: a barrier breach is certain (see 'refuse' above)",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    verdict = "ok" if report.level == "ok" else "ok with warnings"
    print(f"{args.config}: {verdict} ({len(mission.vehicles)} vehicles, {len(mission.edges)} edges, "
          f"variant {mission.controller.variant}, {mission.duration_s:g} s)")
    return EXIT_OK


def _report(args) -> int:
    from .report import write_report
    from .runlog import RUN_INFO_FILE

    if not (args.run_dir / RUN_INFO_FILE).is_file():
        print(f"error: {args.run_dir}: not a run folder (no {RUN_INFO_FILE})", file=sys.stderr)
        return EXIT_BAD_INPUT
    write_report(args.run_dir)
    print(f"report: {args.run_dir / 'report.md'}")
    return EXIT_OK


def fleet(argv: list[str] | None = None) -> int:
    """``blf-fleet`` as a function (for tests): returns the exit status."""
    args = _fleet_parser().parse_args(argv)
    commands = {"run": _run, "simulate": _simulate, "validate": _validate, "report": _report}
    return commands[args.command](args)


def fleet_main() -> None:
    sys.exit(fleet())


def companion_main() -> None:
    from .companion import main

    sys.exit(main(sys.argv[1:]))


if __name__ == "__main__":
    fleet_main()
