"""Where a `blf-fleet run`'s wall time goes, phase by phase, from its run folder.

Reads the folder's own records: the launcher's first files (fleet.key or config.yaml), the
router's and the plant's first log lines, every companion's "phase: A -> B" lines, the plant's
stop, and when run.json (the SITL part), variants/offline/run.json (the offline comparison) and
report.md were last written. Each companion phase: when the first vehicle entered it [s from the
launcher's first file], and the median and longest time a vehicle spent in it.

Usage:  .venv/bin/blf-fleet run configs/rings_10quads.yaml --out runs/rings
        .venv/bin/python bench/run_phases.py runs/rings
"""
import argparse
import re
import statistics
from datetime import datetime
from pathlib import Path

LINE_TIME = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")
PHASE_CHANGE = re.compile(r"phase: (.+?) -> (.+)$")


def line_time(line: str) -> float | None:
    """A log line's timestamp [s; UNIX] (the logging module's local-time asctime), or None."""
    match = LINE_TIME.match(line)
    return datetime.strptime(match.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp() if match else None


def first_time(path: Path, containing: str = "") -> float | None:
    """The timestamp of the first line of ``path`` that contains ``containing``."""
    if not path.is_file():
        return None
    for line in path.read_text(errors="replace").splitlines():
        if containing in line and line_time(line) is not None:
            return line_time(line)
    return None


def phase_spans(log: Path) -> list[tuple[str, float, float]]:
    """(phase, entered [s; UNIX], left [s; UNIX]) for one companion, in order; the first phase
    (preflight) runs from the log's first line."""
    spans, current, since = [], None, None
    for line in log.read_text(errors="replace").splitlines():
        t, change = line_time(line), PHASE_CHANGE.search(line)
        if t is None:
            continue
        if current is None:
            current, since = "preflight", t
        if change:
            spans.append((change.group(1), since, t))
            current, since = change.group(2), t
    return spans


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path, help="a folder written by blf-fleet run --out")
    run = parser.parse_args().run_dir
    starts = [p.stat().st_mtime for p in (run / "fleet.key", run / "config.yaml") if p.is_file()]
    if not starts or not list(run.glob("companion_*.log")):
        raise SystemExit(f"{run}: not a blf-fleet run folder (no config.yaml or companion logs)")
    t0 = min(starts)
    rows = [("launcher: key and mission written", 0.0, None, None)]
    for label, t in (("router listening", first_time(run / "router.log", "listening")),
                     ("plant listening", first_time(run / "plant.log"))):
        if t is not None:
            rows.append((label, t - t0, None, None))
    per_phase: dict[str, list[tuple[float, float]]] = {}
    for log in sorted(run.glob("companion_*.log")):
        for phase, entered, left in phase_spans(log):
            per_phase.setdefault(phase, []).append((entered, left))
    for phase, spans in per_phase.items():
        times = [left - entered for entered, left in spans]
        rows.append((f"companions: {phase} ({len(spans)})", min(e for e, _ in spans) - t0,
                     statistics.median(times), max(times)))
    marks = (("plant stopped", first_time(run / "plant.log", "stopping")),
             ("SITL part written (run.json)", (run / "run.json").stat().st_mtime if (run / "run.json").is_file() else None),
             ("offline comparison done", (run / "variants" / "offline" / "run.json").stat().st_mtime
              if (run / "variants" / "offline" / "run.json").is_file() else None),
             ("report written", (run / "report.md").stat().st_mtime if (run / "report.md").is_file() else None))
    previous = None
    for label, t in marks:
        if t is not None:
            rows.append((label, t - t0, None if previous is None else t - previous, None))
            previous = t
    print(f"{run}: wall time from the launcher's first file")
    print(f"{'phase':<44} {'start [s]':>9} {'median [s]':>10} {'longest [s]':>11}")
    for label, start, median, longest in rows:
        print(f"{label:<44} {start:9.2f} {'' if median is None else f'{median:10.2f}':>10} "
              f"{'' if longest is None else f'{longest:11.2f}':>11}")


if __name__ == "__main__":
    main()
