"""How the fleet fares on imperfect links: the paper mission (default controller) against loss and
latency, one Markdown table.

Rows:
- offline MAVLink: ``blf-fleet simulate`` with ``simulation.mavlink_link`` (every vehicle, both
  directions: telemetry and setpoints; commands pass) over loss x latency (one way);
- offline neighbour records: ``simulation.neighbour_link`` loss, then delay;
- SITL MAVLink: ``blf-fleet run`` (sim-plant impairs every datagram, commands included) at the
  points given by ``--sitl`` (default 0 %/0 ms, 20 %/0 ms and 20 %/50 ms).

Columns: status; first breach [s of mission time]; minimum separation [m] (floor 0.4 m: the
closest pair's 0.5 m less Omega_z,pair); smallest barrier margin; RMSE [m]; vehicles that went to a
fail-safe; the measured drop ratio; and for SITL rows the loop latency p50 [ms] (the companion's
own, sample out of the impaired link to setpoint at the plant's socket: the injected delay is not
in it) and the missed deadlines (setpoints that reached the plant's socket after the next sample
had left the link). Every run is bounded (``RUN_TIMEOUT_S`` of wall time).

Usage:
  .venv/bin/python bench/link_impairment.py                     # about 4 min on 2 shared cores
  .venv/bin/python bench/link_impairment.py --offline-only --duration 10
  .venv/bin/python bench/link_impairment.py --sitl-only --sitl 0.2,0.05 --sitl 0.4,0.1
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

from blf_companion.runlog import markdown_table

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper_3quads.yaml"
FLEET = [sys.executable, "-m", "blf_companion.tools.cli"]
SEPARATION_FLOOR_M = 0.4
RUN_TIMEOUT_S = 300.0
LOSSES = (0.0, 0.1, 0.2, 0.4)
LATENCIES_S = (0.0, 0.025, 0.05, 0.1)
PORT_BASE = 27540


def mission_file(work: Path, name: str, duration_s: float, **simulation) -> Path:
    raw = yaml.safe_load(PAPER.read_text())
    raw["duration_s"] = duration_s
    raw["simulation"].update(simulation)
    path = work / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def fly(command: str, mission: Path, out: Path, *flags: str) -> tuple[int, dict, str]:
    """(exit code, metrics.json or {}, output) of one bounded run."""
    try:
        done = subprocess.run([*FLEET, command, str(mission), "--out", str(out), "--quiet", "--no-compare", *flags],
                              capture_output=True, text=True, timeout=RUN_TIMEOUT_S, cwd=ROOT)
        code, text = done.returncode, done.stdout + done.stderr
    except subprocess.TimeoutExpired:
        code, text = -1, f"timed out after {RUN_TIMEOUT_S:g} s"
    try:
        return code, json.loads((out / "metrics.json").read_text()), text
    except (OSError, ValueError):
        return code, {}, text


def failsafes(out: Path) -> int:
    try:
        events = json.loads((out / "run.json").read_text())["events"]
    except (OSError, ValueError, KeyError):
        return -1
    return len({e["vehicle"] for e in events if e["kind"] == "failsafe"})


def mavlink_drop_ratio(out: Path) -> float | None:
    """SITL: the plant's counted losses over everything it offered the links, both ways."""
    try:
        vehicles = json.loads((out / "plant_summary.json").read_text())["vehicles"].values()
    except (OSError, ValueError):
        return None
    counts = [c for v in vehicles for c in v.get("link_impairment", {}).values()]
    sent = sum(c["sent"] for c in counts)
    return sum(c["dropped"] for c in counts) / sent if sent else 0.0


def neighbour_drop_ratio(out: Path) -> float | None:
    """Offline: the records the vehicles' filters saw missing (sequence gaps) over those expected."""
    buses = [json.loads(p.read_text())["bus"] for p in sorted(out.glob("companion_*.json"))]
    expected = sum(b["missed"] + b["accepted"] for b in buses)
    return sum(b["missed"] for b in buses) / expected if expected else None


def row(link: str, loss: float, latency_s: float, out: Path, code: int, m: dict, drop) -> list[str]:
    def f(key, fmt):
        value = m.get(key)
        return "-" if value is None else format(value, fmt)
    separation = f("min_separation_m", ".3f")
    if m.get("min_separation_m") is not None and m["min_separation_m"] < SEPARATION_FLOOR_M:
        separation += " **!**"
    return [link, f"{100 * loss:g}", f"{1e3 * latency_s:g}", f"{m.get('status', '?')} ({code})",
            f("first_breach_t_s", ".2f"), separation, f("min_barrier_margin", ".3f"), f("rmse_m", ".4f"),
            str(failsafes(out)), "-" if drop is None else f"{drop:.3f}", f("loop_latency_ms_p50", ".1f"),
            f("deadline_miss_ratio", ".3f")]


HEADER = ["link", "loss [%]", "latency [ms]", "status (exit)", "first breach [s]", "min separation [m]",
          "min margin", "RMSE [m]", "vehicles in fail-safe", "drop ratio", "loop latency p50 [ms]",
          "missed deadlines"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=15.0, help="mission time per run [s] (default 15)")
    only = ap.add_mutually_exclusive_group()
    only.add_argument("--offline-only", action="store_true", help="no SITL rows")
    only.add_argument("--sitl-only", action="store_true", help="only the SITL rows")
    ap.add_argument("--sitl", action="append", default=None, metavar="LOSS,LATENCY_S",
                    help="a SITL point (default: 0,0, 0.2,0 and 0.2,0.05); repeat for more")
    args = ap.parse_args()
    if not args.duration > 0:
        ap.error("--duration must be > 0")
    try:
        sitl_points = [tuple(float(x) for x in p.split(",")) for p in (args.sitl or ["0,0", "0.2,0", "0.2,0.05"])]
        assert all(len(p) == 2 for p in sitl_points)
    except (ValueError, AssertionError):
        ap.error("--sitl: need LOSS,LATENCY_S (e.g. 0.2,0.05)")
    rows = []
    with tempfile.TemporaryDirectory(prefix="link-impairment-") as tmp:
        work = Path(tmp)
        for loss in LOSSES if not args.sitl_only else ():
            for latency in LATENCIES_S:
                name = f"mav_{loss:g}_{latency:g}"
                mission = mission_file(work, name, args.duration,
                                       mavlink_link={"drop_probability": loss, "delay_s": latency})
                code, m, _ = fly("simulate", mission, work / name)
                rows.append(row("offline MAVLink", loss, latency, work / name, code, m, None))
        neighbour_points = [(p, 0.0) for p in LOSSES[1:]] + [(0.0, d) for d in LATENCIES_S[1:]]
        for loss, latency in neighbour_points if not args.sitl_only else ():
            name = f"nb_{loss:g}_{latency:g}"
            mission = mission_file(work, name, args.duration,
                                   neighbour_link={"drop_probability": loss, "delay_s": latency})
            code, m, _ = fly("simulate", mission, work / name)
            rows.append(row("offline neighbour records", loss, latency, work / name, code, m,
                            neighbour_drop_ratio(work / name)))
        if not args.offline_only:
            for k, (loss, latency) in enumerate(sitl_points):
                name = f"sitl_{loss:g}_{latency:g}"
                mission = mission_file(work, name, args.duration,
                                       mavlink_link={"drop_probability": loss, "delay_s": latency})
                code, m, _ = fly("run", mission, work / name, "--port-base", str(PORT_BASE + 100 * k))
                rows.append(row("SITL MAVLink", loss, latency, work / name, code, m,
                                mavlink_drop_ratio(work / name)))
    print(f"Link impairment: paper mission, {args.duration:g} s, default controller; MAVLink rows impair every "
          f"vehicle's link both ways (latency one way); separation floor {SEPARATION_FLOOR_M} m")
    print()
    print(markdown_table(HEADER, rows))


if __name__ == "__main__":
    main()
