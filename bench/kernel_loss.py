"""How the fleet fares when the kernel drops its neighbour records: blf-fleet run
--neighbour-loss-kernel P (a private network namespace, nftables ``numgen random`` per vehicle
and packet), swept over loss and Zenoh transport, on the paper mission. With the transport
tcp+udp (Zenoh multi-link) the kernel drops only the UDP link's data datagrams, i.e. the
neighbour records; over tcp or udp, every Zenoh packet.

Prints one Markdown table: transport, loss P, the share the kernel actually dropped, the packets
the kernel saw per record published to a neighbour (about 1 when every record took a lossy link:
one datagram each; well below 1 over tcp+udp would mean records on the TCP link), the run's
status and its first fault event [s; mission time] (what it was), the neighbour record age the
control steps used (p50 / p99 / max over every vehicle's steps [ms]; the companion declares a
neighbour lost beyond neighbour_timeout_s), minimum separation [m] and barrier margin, exit code.
Needs root and nft (blf-fleet refuses otherwise, exit 2).

Usage:
  .venv/bin/python bench/kernel_loss.py                               # TCP at 1, 5, 20 %: a few minutes
  .venv/bin/python bench/kernel_loss.py --transport tcp udp --loss 0.2 --duration 15
  .venv/bin/python bench/kernel_loss.py --transport tcp+udp --loss 0 0.05 0.2 --duration 15
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from blf_companion.mission import load_mission  # noqa: E402
from blf_companion.runlog import controller_log_path, load_log, markdown_table  # noqa: E402
from blf_companion.tools.fleet import ZENOH_TRANSPORTS  # noqa: E402

PAPER = ROOT / "configs" / "paper_3quads.yaml"
RUN_TIMEOUT_S = 400.0       # wall time any one run may take


def fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def one_run(mission: Path, out: Path, transport: str, loss: float, port_base: int) -> list[str]:
    done = subprocess.run([sys.executable, "-m", "blf_companion.tools.cli", "run", str(mission), "--out", str(out),
                           "--quiet", "--no-compare", "--port-base", str(port_base), "--zenoh-transport", transport,
                           "--neighbour-loss-kernel", str(loss)], capture_output=True, text=True,
                          timeout=RUN_TIMEOUT_S, cwd=ROOT)
    if done.returncode == 2:
        return [transport, f"{loss:g}", "-", "-", f"refused: {done.stderr.strip().splitlines()[-1]}", "-", "-", "-", "-",
                "2"]
    info = json.loads((out / "run.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    packets = info["neighbour_loss_kernel"]["packets"]
    sent, dropped = (sum(p.get(k, 0) for p in packets.values()) for k in ("sent", "dropped"))
    first = min((e for e in info["events"] if e["kind"] in ("neighbour_lost", "failsafe", "aborted")),
                key=lambda e: e["t_s"], default=None)
    ages, records = [], 0
    plan = load_mission(mission)
    for vid in plan.vehicle_ids:
        path = controller_log_path(out, vid)
        if path.exists():
            log = load_log(path)
            records += len(log) * len(plan.neighbours(vid))   # one record per control step, to each neighbour
            column = log["neighbour_age_max_ms"]
            ages.append(column[np.isfinite(column)])
    ages = np.concatenate(ages) if ages else np.array([])
    age = (" / ".join(f"{a:.0f}" for a in (*np.percentile(ages, [50, 99]), ages.max())) if ages.size else "-")
    fault = "-" if first is None else f"{first['t_s']:.2f} ({first['kind']}: {first['detail']})"
    per_record = "-" if records == 0 else f"{sent / records:.2f}"
    return [transport, f"{loss:g}", f"{dropped / max(sent, 1):.1%} of {sent}", per_record, metrics["status"], fault, age,
            fmt(metrics["min_separation_m"], ".3f"), fmt(metrics["min_barrier_margin"], ".3f"), str(done.returncode)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--loss", type=float, nargs="+", default=[0.01, 0.05, 0.2], help="drop probabilities")
    ap.add_argument("--transport", nargs="+", choices=tuple(ZENOH_TRANSPORTS), default=["tcp"], help="Zenoh transports")
    ap.add_argument("--duration", type=float, default=None, help="mission length [s] (default: the mission's, 60)")
    ap.add_argument("--neighbour-timeout", type=float, default=None,
                    help="companion.neighbour_timeout_s [s] (default: the mission's, 0.2)")
    args = ap.parse_args()
    raw = yaml.safe_load(PAPER.read_text())
    if args.duration is not None:
        raw["duration_s"] = args.duration
    if args.neighbour_timeout is not None:
        raw.setdefault("companion", {})["neighbour_timeout_s"] = args.neighbour_timeout
    header = ["transport", "loss P", "dropped by the kernel", "packets per record", "status", "first fault event at [s]",
              "neighbour age p50 / p99 / max [ms]", "min separation [m]", "min margin", "exit"]
    rows = []
    with tempfile.TemporaryDirectory(prefix="kernel-loss-") as tmp:
        mission = Path(tmp) / "paper.yaml"
        mission.write_text(yaml.safe_dump(raw, sort_keys=False))
        for transport in args.transport:
            for loss in args.loss:
                out = Path(tmp) / f"{transport}_{loss:g}"
                rows.append(one_run(mission, out, transport, loss, 14540))   # its own namespace: no clash
    print(f"Paper mission, {raw['duration_s']:g} s, neighbour_timeout_s "
          f"{raw.get('companion', {}).get('neighbour_timeout_s', 0.2):g} s, kernel-level loss per vehicle and packet")
    print()
    print(markdown_table(header, rows))


if __name__ == "__main__":
    main()
