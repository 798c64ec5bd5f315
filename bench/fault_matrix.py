"""The fault matrix: each fault this machine can produce, struck once, and what the fleet did.

Prints one Markdown table: the fault; what the fleet did (run status, the fail-safes and who
confirmed them); how fast (first confirmed Hold/Land after the fault [s of mission time]); which
of the vehicles the fault touched had their Hold/Land confirmed (and by whom, if not by their
companion); the minimum separation from the fault on [m] (whole flight without one) against the
mission's smallest nominal distance; the smallest barrier margin; seconds of log lost; the exit code
(expected in brackets); and whether any output of any process held a Python traceback.

Offline rows fly ``blf-fleet simulate`` (the companions' own flight code over the lockstep plant);
SITL rows fly ``blf-fleet run`` (real processes: sim-plant, one blf-companion per vehicle, Zenoh)
on the paper mission shortened to ``--sitl-duration`` and strike at mission time ``--at``; the two
impaired-link SITL rows write the fault into the mission instead (``simulation.mavlink_link`` 20 %
loss + 50 ms latency on every link; an ``autopilot_silent`` fault on vehicle 2, which sim-plant
honours on its mission clock). The disk-full rows put vehicle 2's controller log on /dev/full
(offline and SITL: its companion refuses to fly, companion.require_log, and the others are
stopped). The kernel-level neighbour loss and disk-filled rows need root (and nft, mount):
without, they say "skipped" and why.
Usage:
  .venv/bin/python bench/fault_matrix.py                 # every row (about 7 min on 2 cores)
  .venv/bin/python bench/fault_matrix.py --offline-only  # the cheap rows (about 1 min)
"""
from __future__ import annotations

import argparse
import json
import math
import re
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from blf_companion.runlog import markdown_table

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper_3quads.yaml"
FLEET = [sys.executable, "-m", "blf_companion.tools.cli"]
PORT_BASE = 26540          # away from the tests' and the default 14540
NOMINAL_SEPARATION_M = 0.5  # the paper formation's closest pair (z offsets 0.5 m) ...
SEPARATION_FLOOR_M = 0.4    # ... less Omega_z,pair = 0.1 m: the pair barriers keep it above this
STRIKE_TIMEOUT_S = 120.0   # wall time a SITL fleet gets to reach the strike time
RUN_TIMEOUT_S = 240.0      # wall time any one row may take


@dataclass
class Row:
    fault: str
    did: str
    fault_t_s: float | None
    response_s: float | None
    min_separation_m: float | None
    min_margin: float | None
    log_lost_s: float | None
    exit_code: int
    expected_exit: int
    traceback: bool
    confirmed: str = "-"
    """which vehicles' Hold/Land a HEARTBEAT confirmed, of those the fault touched"""

    def cells(self) -> list[str]:
        def f(x, fmt):
            return "-" if x is None else format(x, fmt)
        code = f"{self.exit_code} ({self.expected_exit})" + ("" if self.exit_code == self.expected_exit else " **!**")
        separation = f(self.min_separation_m, ".3f") + (
            " **!**" if self.min_separation_m is not None and self.min_separation_m < SEPARATION_FLOOR_M else "")
        lost = f(self.log_lost_s, ".2f") + (" **!**" if self.log_lost_s is not None and self.log_lost_s > 1.0 else "")
        return [self.fault, self.did, f(self.fault_t_s, ".3f"), f(self.response_s, ".3f"), self.confirmed,
                separation, f(self.min_margin, ".3f"), lost, code, "yes **!**" if self.traceback else "no"]


HEADER = ["fault", "what the fleet did", "first fault event at [s]", "Hold/Land after [s]", "Hold/Land confirmed",
          "min separation [m]", "min margin", "log lost [s]", "exit (expected)", "traceback"]


def tracebacks_in(run_dir: Path, *texts: str) -> bool:
    """Any 'Traceback' in the processes' outputs (the run folder's .log/.out files, ``texts``)."""
    files = [p for p in run_dir.rglob("*") if p.suffix in (".log", ".out") and p.is_file()] if run_dir.is_dir() else []
    return any("Traceback" in t for t in texts) or any("Traceback" in p.read_text(errors="replace") for p in files)


def outcome(run_dir: Path) -> tuple:
    """(what the fleet did, first fault [s; mission time], response [s], min separation after the
    fault [m], min margin, log lost [s]) of a reported run folder. A fail-safe's answer
    (failsafe_ack "... accepted") and a stop's (stop_ack "... confirmed") both count as the
    vehicle's confirmation."""
    metrics = json.loads((run_dir / "metrics.json").read_text())
    events = run_events(run_dir)
    t_fault = metrics["first_fault_t_s"]
    by_vehicle: dict = {}                    # vehicle -> (its first fault event, its last Hold/Land answer)
    for e in events:
        if e["vehicle"] is None:
            continue
        first, ack = by_vehicle.get(e["vehicle"], (None, None))
        if e["kind"] in FAULT_KINDS and first is None:
            first = e["kind"] + ("" if e["kind"] != "aborted" else " (no summary: killed)")
        if e["kind"] in ACK_KINDS:
            ack = (e["t_s"], e["detail"])
        by_vehicle[e["vehicle"]] = (first, ack)
    statuses = {s["vehicle"]: s["status"] for s in map(_read_json, sorted(run_dir.glob("companion_*.json"))) if s}
    statuses.update({e["vehicle"]: e["detail"].split(": refusing", 1)[0] for e in events      # why it refused
                     if e["kind"] == "finish" and e["detail"].startswith("refused: ")})
    parts = [metrics["status"]]
    for v in sorted(set(by_vehicle) | set(statuses)):
        first, ack = by_vehicle.get(v, (None, None))
        words = [w for w in (statuses.get(v), first, ack and ack[1]) if w]
        parts.append(f"{v}: {', '.join(words)}")
    acks = {v: ack for v, (_, ack) in by_vehicle.items() if ack and _confirmed(ack[1])}
    dead = [e["vehicle"] for e in events if e["kind"] == "aborted" and e["vehicle"] is not None]
    response = min(t for t, _ in acks.values()) - t_fault if acks and t_fault is not None else None
    separation = metrics["min_separation_after_fault_m"] if t_fault is not None else metrics["min_separation_m"]
    lost = metrics["log_lost"]["seconds"]
    for vehicle in dead:                     # a killed writer: its buffered rows before the fault
        last = _last_row(run_dir / f"controller_{vehicle}.csv")
        detected = min((e["t_s"] for e in events if e["kind"] in ("neighbour_lost", "failsafe")
                        and e["vehicle"] != vehicle), default=None)
        if last is not None and detected is not None:
            lost = max(lost, detected - last)
    return "; ".join(parts), t_fault, response, separation, metrics["min_barrier_margin"], lost


FAULT_KINDS = ("fault", "failsafe", "link_lost", "neighbour_lost", "aborted", "stop")
ACK_KINDS = ("failsafe_ack", "stop_ack")


def run_events(run_dir: Path) -> list[dict]:
    """run.json's events, plus those of each vehicle it has none of from the vehicle's own summary
    (a killed launcher did not live to merge them)."""
    events = json.loads((run_dir / "run.json").read_text())["events"]
    merged = {e["vehicle"] for e in events}
    for summary in map(_read_json, sorted(run_dir.glob("companion_*.json"))):
        if summary and summary.get("vehicle") not in merged:
            events += summary.get("events", [])
    return events


def _confirmed(detail: str) -> bool:
    """A failsafe_ack / stop_ack detail that says the Hold/Land took ("hold accepted", "hold
    confirmed", "hold accepted (no COMMAND_ACK: shown by HEARTBEAT)"; not "... not confirmed")."""
    result = detail.split(" (", 1)[0]
    return result.endswith(("accepted", "confirmed")) and not result.endswith("not confirmed")


def confirmations(run_dir: Path, why_none: str = "") -> str:
    """"1, 3 of 1, 2, 3": the vehicles a fault touched (a fault event of theirs) whose Hold/Land
    was confirmed; ``why_none`` follows when none could be."""
    events = run_events(run_dir)
    touched = sorted({e["vehicle"] for e in events if e["vehicle"] is not None and e["kind"] in FAULT_KINDS})
    confirmed = sorted({e["vehicle"] for e in events if e["vehicle"] is not None and e["kind"] in ACK_KINDS
                        and _confirmed(e["detail"])})
    if not touched:
        return "-"
    text = f"{', '.join(map(str, confirmed)) or 'none'} of {', '.join(map(str, touched))}"
    if why_none and not confirmed:
        return f"{text} ({why_none})"
    plant_log = run_dir / "plant.log"
    plant_holds = re.findall(r"vehicle (\d+): offboard setpoints lost .* -> HOLD \(fail-safe, t=([\d.]+) s\)",
                             plant_log.read_text(errors="replace")) if plant_log.exists() else []
    release_s = (_read_json(run_dir / "plant_summary.json") or {}).get("release_time_s") or 0.0
    by_autopilot = [f"{v}: its autopilot's own fail-safe Hold at t = {float(t) - release_s:.2f} s" for v, t in plant_holds
                    if int(v) in touched and int(v) not in confirmed]   # plant time less the release: mission time
    return text + (f" ({'; '.join(by_autopilot)})" if by_autopilot else "")


def _read_json(path: Path):
    from blf_companion.runlog import read_json_or_none
    return read_json_or_none(path)


def _last_row(path: Path) -> float | None:
    from blf_companion.runlog import last_logged_time
    return last_logged_time(path)


def run(argv: list[str], timeout_s: float = RUN_TIMEOUT_S) -> tuple[int, str]:
    done = subprocess.run(argv, capture_output=True, text=True, timeout=timeout_s, cwd=ROOT)
    return done.returncode, done.stdout + done.stderr


# ---- offline rows --------------------------------------------------------------------------------

def offline(name: str, work: Path, *flags: str, expected: int, prepare=None, duration: float = 15.0) -> Row:
    out = work / name.replace(" ", "_")
    if prepare is not None:
        prepare(out)
    code, text = run([*FLEET, "simulate", str(PAPER), "--out", str(out), "--duration", f"{duration:g}",
                      "--quiet", "--no-compare", *flags])
    return Row(f"offline: {name}", *outcome(out), code, expected, tracebacks_in(out, text), confirmations(out))


def full_disk_for_vehicle_2(out: Path) -> None:
    out.mkdir(parents=True)
    (out / "controller_2.csv").symlink_to("/dev/full")      # every write: ENOSPC


def _prepared(out: Path, prepare) -> Path:
    prepare(out)
    return out


def output_is_a_file(work: Path) -> Row:
    target = work / "a_file"
    target.write_text("not a folder\n")
    code, text = run([*FLEET, "simulate", str(PAPER), "--out", str(target), "--quiet"])
    lines = [line.replace(str(target), "FILE") for line in text.splitlines() if line.startswith("blf-fleet:")]
    return Row("output folder is a file (simulate, run, campaign, companion, plant: each tested)",
               f"refused before start: {lines[-1] if lines else '?'}", None, None, None, None, 0.0, code, 2,
               "Traceback" in text)


# ---- SITL rows -----------------------------------------------------------------------------------

def sitl_mission(work: Path, duration_s: float) -> Path:
    raw = yaml.safe_load(PAPER.read_text())
    raw["duration_s"] = duration_s
    path = work / "paper_short.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def _progress(out: Path) -> dict:
    try:
        return json.loads((out / "run.json").read_text())
    except (OSError, ValueError):
        return {}


def sitl(name: str, work: Path, mission: Path, port_base: int, strike, at_s: float, expected: int,
         report_after: bool = False, out: Path | None = None, flags: tuple = (), why_none: str = "") -> Row:
    """Fly ``mission`` with blf-fleet run (``flags`` added; into ``out``, default a folder of
    ``work``); at mission time ``at_s`` call ``strike(launcher, run.json)`` (None: no strike).
    ``why_none``: why no Hold/Land can be confirmed after this fault, for the table."""
    out = out or work / name.replace(" ", "_")
    launcher = subprocess.Popen([*FLEET, "run", str(mission), "--out", str(out), "--port-base", str(port_base),
                                 "--quiet", "--no-compare", *flags], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    try:
        # Mission time zero in wall time: each run.json update says (its wall time, the latest mission
        # time heard), heard late by up to a refresh; the least late of them dates zero best (speed 1).
        deadline, zero_unix_s = time.monotonic() + STRIKE_TIMEOUT_S, math.inf
        while launcher.poll() is None and time.monotonic() < deadline and time.time() < zero_unix_s + at_s:
            progress = _progress(out).get("progress", {})
            if progress.get("mission_time_s", 0.0) > 0.0:
                zero_unix_s = min(zero_unix_s, progress["updated_unix_s"] - progress["mission_time_s"])
            time.sleep(0.02)                  # polling interval of a bounded wait on run.json
        info = _progress(out)
        if launcher.poll() is None and info and strike is not None:
            strike(launcher, info)
        text = launcher.communicate(timeout=RUN_TIMEOUT_S)[0]
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    code = launcher.returncode
    if report_after:                          # the launcher could not: render what it left
        _wait_gone(info.get("processes", {}).values())
        rcode, rtext = run([*FLEET, "report", str(out)])
        text += rtext
        name += f" (then blf-fleet report: exit {rcode})"
    return Row(f"SITL: {name}", *outcome(out), code, expected, tracebacks_in(out, text),
               confirmations(out, why_none))


def _wait_gone(pids, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while any(Path(f"/proc/{pid}").exists() for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.05)


def kill_child(name: str, sig: int):
    def strike(_launcher, info):
        os.kill(info["processes"][name], sig)
    return strike


def stall_child(name: str, for_s: float):
    def strike(_launcher, info):
        pid = info["processes"][name]
        os.kill(pid, signal.SIGSTOP)
        time.sleep(for_s)                     # the length of the stall itself
        os.kill(pid, signal.SIGCONT)
    return strike


def signal_launcher(sig: int):
    def strike(launcher, _info):
        launcher.send_signal(sig)
    return strike


def ports_taken(work: Path, mission: Path, port_base: int) -> Row:
    out = work / "ports_taken"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as squatter:
        squatter.bind(("127.0.0.1", port_base))
        code, text = run([*FLEET, "run", str(mission), "--out", str(out), "--port-base", str(port_base), "--quiet"])
    lines = [line for line in text.splitlines() if line.startswith("blf-fleet:")]
    return Row("SITL: a companion port taken", f"refused before start: {lines[-1] if lines else '?'}",
               None, None, None, None, 0.0, code, 2, "Traceback" in text)


# ---- rows that need root: kernel-level neighbour loss, a disk that fills mid-flight ---------------

def skipped(fault: str, why: str) -> Row:
    return Row(fault, f"skipped: {why}", None, None, None, None, None, 0, 0, False)


def kernel_neighbour_loss(work: Path, mission: Path, port_base: int, at_s: float, loss: float = 0.2) -> Row:
    """The fleet in a private network namespace over Zenoh's multi-link transport (session and
    declarations over TCP, records over UDP), each vehicle's UDP packets, i.e. its neighbour
    records, dropped by the kernel with ``loss`` (blf-fleet run --zenoh-transport tcp+udp
    --neighbour-loss-kernel); no other strike. Expected: completes (exit 0)."""
    from blf_companion.tools import netns
    name = f"neighbour records {loss:.0%} lost (kernel, records over UDP)".replace("%", " %")
    why = netns.unavailable()
    if why is not None:
        return skipped(f"SITL: {name}", why)
    row = sitl(name, work, mission, port_base, None, at_s, 0,
               flags=("--zenoh-transport", "tcp+udp", "--neighbour-loss-kernel", str(loss)))
    packets = json.loads((work / name.replace(" ", "_") / "run.json").read_text())["neighbour_loss_kernel"]["packets"]
    sent, dropped = (sum(p.get(k, 0) for p in packets.values()) for k in ("sent", "dropped"))
    row.did += f" (kernel dropped {dropped} of {sent} record packets, {dropped / max(sent, 1):.1%})"
    return row


DISK_MB = 80          # the tmpfs the disk row flies on: room for the run (estimated) and the reserves


def disk_filled_mid_flight(work: Path, mission: Path, port_base: int, at_s: float) -> Row:
    """The run folder on a small tmpfs that another writer fills at ``at_s`` (root only)."""
    name = "disk filled mid-flight by another writer (tmpfs)"
    disk = work / "small_disk"
    disk.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return skipped(f"SITL: {name}", "mounting a tmpfs needs root and mount(8)")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={DISK_MB}m", "tmpfs", str(disk)], capture_output=True)
    if done.returncode != 0:
        return skipped(f"SITL: {name}", f"cannot mount a tmpfs: {done.stderr.decode().strip()}")
    try:
        row = sitl(name, work, mission, port_base, fill_disk(disk), at_s, 0, out=disk / "run")
        lost = json.loads((disk / "run" / "metrics.json").read_text())["log_lost"]
        filler = (disk / "filler").stat().st_size / 1e6 if (disk / "filler").exists() else 0.0
        row.did += (f" (another writer filled the last {filler:.1f} MB of {DISK_MB} MB; lost: {lost['controller_rows']} "
                    f"controller rows, {lost['tlog_frames']} tlog frames, {lost['plant_rows']} plant rows)")
        return row
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def fill_disk(disk: Path):
    def strike(_launcher, _info):
        with open(disk / "filler", "wb", buffering=0) as filler:
            for _ in range(DISK_MB * 16):            # 64 kB at a time, bounded by the disk's size
                try:
                    filler.write(bytes(1 << 16))
                except OSError:
                    return                           # full: the other writer stops, as dd would
    return strike

# ---- SITL rows on an impaired MAVLink link (sim-plant's simulation.mavlink_link / faults) ----------

def impaired_mission(work: Path, mission: Path, name: str, **simulation) -> Path:
    """``mission`` with ``simulation`` keys laid over its simulation section."""
    raw = yaml.safe_load(mission.read_text())
    raw["simulation"].update(simulation)
    path = work / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def impaired_rows(work: Path, mission: Path, port_base: int, at: float) -> list[Row]:
    lossy = impaired_mission(work, mission, "lossy", mavlink_link={"drop_probability": 0.2, "delay_s": 0.05})
    silent = impaired_mission(work, mission, "silent", faults=[
        {"kind": "autopilot_silent", "vehicle": 2, "at_s": at, "for_s": 3.0}])
    # Expected: the lossy, slow links complete (exit 0: the companions predict their state over
    # the round trip TIMESYNC measures, README Faults "Imperfect links"); a silent link makes the
    # neighbours hold (exit 1).
    return [sitl("MAVLink 20 % loss + 50 ms latency (every link)", work, lossy, port_base, None, at, 0),
            sitl("autopilot link 2 silent 3 s then back", work, silent, port_base + 100, None, at, 1)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--offline-only", action="store_true", help="only the offline rows")
    ap.add_argument("--at", type=float, default=8.0, help="mission time of the strike [s] (default 8)")
    ap.add_argument("--sitl-duration", type=float, default=15.0, help="SITL mission length [s] (default 15)")
    args = ap.parse_args()
    at = args.at
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="fault-matrix-") as tmp:
        work = Path(tmp)
        rows.append(offline("companion 2 killed", work, "--fault", f"companion_dies:2@{at:g}", expected=1))
        rows.append(offline("autopilot link 2 silent 3 s", work, "--fault", f"autopilot_silent:2@{at:g}+3", expected=1))
        rows.append(offline("neighbour link 2 silent 1 s then back", work, "--fault", f"neighbour_silent:2@{at:g}+1",
                            expected=1))
        rows.append(offline("neighbour records 20 % lost", work, "--neighbour-drop", "0.2", expected=0))
        rows.append(offline("neighbour records 50 ms late", work, "--neighbour-delay", "0.05", expected=0))
        # Expected: vehicle 2 refuses to fly without its log (companion.require_log), the others are stopped (exit 1).
        rows.append(offline("disk full under vehicle 2's log", work, expected=1, prepare=full_disk_for_vehicle_2))
        rows.append(output_is_a_file(work))
        if not args.offline_only:
            mission = sitl_mission(work, args.sitl_duration)
            dead = "the autopilots died with the plant: nothing can confirm"
            cases = [("companion 2 killed (SIGKILL)", kill_child("companion 2", signal.SIGKILL), 1, False, ""),
                     ("companion 2 stalled 2 s (SIGSTOP, SIGCONT)", stall_child("companion 2", 2.0), 1, False, ""),
                     ("plant killed (SIGKILL)", kill_child("plant", signal.SIGKILL), 1, False, dead),
                     ("Ctrl-C to the launcher", signal_launcher(signal.SIGINT), 130, False, ""),
                     ("launcher killed (SIGKILL)", signal_launcher(signal.SIGKILL), -9, True, "")]
            for k, (name, strike, expected, report_after, why_none) in enumerate(cases):
                rows.append(sitl(name, work, mission, PORT_BASE + 100 * k, strike, at, expected, report_after,
                                 why_none=why_none))
            rows.append(sitl("disk full under companion 2's log (/dev/full)", work, mission, PORT_BASE + 100 * len(cases),
                             None, at, 1, out=_prepared(work / "dev_full", full_disk_for_vehicle_2)))
            rows.append(ports_taken(work, mission, PORT_BASE + 100 * len(cases)))
            rows.append(kernel_neighbour_loss(work, mission, PORT_BASE + 100 * (len(cases) + 1), at))
            rows.append(disk_filled_mid_flight(work, mission, PORT_BASE + 100 * (len(cases) + 2), at))
            rows.extend(impaired_rows(work, mission, PORT_BASE + 100 * (len(cases) + 3), at))
    print(f"Fault matrix: paper mission, strike at t = {at:g} s; closest pair nominally {NOMINAL_SEPARATION_M} m, "
          f"floor {SEPARATION_FLOOR_M} m (nominal less Omega_z,pair); '!' marks a figure off its bound")
    print()
    print(markdown_table(HEADER, [row.cells() for row in rows]))


if __name__ == "__main__":
    main()
