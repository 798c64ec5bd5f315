"""``blf-fleet campaign``: a Monte Carlo safety campaign over the offline simulator.

Each run flies the mission (:func:`blf_companion.tools.simulate.simulate`, the companions' own
flight logic) from a perturbed start, drawn from the envelope (``campaign`` in the mission file,
or flags; the defaults are issue 9's acceptance envelope):

- initial position errors per vehicle and axis, uniform, |e_i| <= track_fraction * Omega (the
  tracking barrier) with every graph pair |e_i - e_j| <= pair_fraction * Omega_ij (redrawn until
  it holds);
- initial velocity errors per vehicle and axis, uniform in +-velocity_error_mps;
- sensor noise (position, velocity std), gusts (std; with a linear drag of drag_n_s_per_m where
  the mission has none, since wind acts through drag), neighbour-record delay (uniform up to
  neighbour_delay_s) and loss (neighbour_drop_probability); each run its own seed.

A ground start is flown "in the air" (``in_air``): the takeoff and join are dropped and every
vehicle starts at its reference at t = 0 plus its drawn error, as the paper's scenario does
(held there by the plant until the release; the ground stays, so the end action lands).

Run k uses seed ``seed + k``: the campaign is reproducible from its seed, and every run alone
from the mission file it leaves (``worst_run.yaml`` for the worst one: the simulator is
deterministic, so flying that file gives that run again). Results: ``campaign.json`` (every run's
draw and figures), ``campaign.md`` (breach rate with its 95 % Wilson interval, margin histogram,
RMSE distribution, saturation counts), ``margins.png``.
"""
from __future__ import annotations

import copy
import json
import math
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import yaml

from ..mission import Mission, mission_from_document
from ..runlog import FlightStatus
from .report import compute_metrics
from .simulate import simulate

WORST_RUN_FILE = "worst_run.yaml"
MAX_REDRAWS = 1000         # pairwise envelope: draws tried before giving up on a run's start


@dataclass(frozen=True)
class Envelope:
    """What a campaign run may draw (see the module doc; the defaults are the mission schema's
    ``campaign`` section). Units: fractions of Omega [-], m/s, m, m/s, N s/m, s, [-]."""

    track_fraction: float
    pair_fraction: float
    velocity_error_mps: float
    position_noise_std_m: float
    velocity_noise_std_mps: float
    gust_std_mps: float
    drag_n_s_per_m: float
    neighbour_delay_s: float
    neighbour_drop_probability: float
    in_air: bool

    @classmethod
    def of(cls, mission: Mission) -> Envelope:
        """The mission's ``campaign`` section (checked by the mission schema)."""
        return cls(**mission.raw["campaign"])


def perturbed_document(mission: Mission, envelope: Envelope, seed: int) -> dict:
    """The mission file of one run: ``mission.raw`` with a start drawn from ``envelope``."""
    rng = np.random.default_rng(seed)
    raw = copy.deepcopy(dict(mission.raw))
    ids = list(mission.vehicle_ids)
    axes = ("x", "y", "z")
    track = np.array([mission.controller.axes[a].omega_track_m for a in axes])
    pair = np.array([mission.controller.axes[a].omega_pair_m for a in axes])
    index = {vid: k for k, vid in enumerate(ids)}
    edges = [(index[i], index[j]) for i, j in mission.edges]
    for _ in range(MAX_REDRAWS):
        errors = rng.uniform(-1, 1, (len(ids), 3)) * envelope.track_fraction * track
        if all(np.all(np.abs(errors[i] - errors[j]) <= envelope.pair_fraction * pair) for i, j in edges):
            break
    else:
        raise ValueError(f"no start within the pairwise envelope after {MAX_REDRAWS} draws")
    velocity_errors = rng.uniform(-1, 1, (len(ids), 3)) * envelope.velocity_error_mps
    if envelope.in_air:      # the ground stays: an in-air spawn is frozen until the release
        raw["companion"] = {**raw["companion"], "takeoff_altitude_m": None, "join_s": 0.0}
    for k, (vid, entry) in enumerate(zip(ids, raw["vehicles"])):
        sample = mission.vehicle_reference(vid).sample(0.0)
        start = sample.position_m if envelope.in_air else np.array(entry["initial"]["position_m"], dtype=float)
        start_v = sample.velocity_mps if envelope.in_air else np.array(entry["initial"]["velocity_mps"], dtype=float)
        entry["initial"] = {**entry["initial"], "position_m": (start + errors[k]).tolist(),
                            "velocity_mps": (start_v + velocity_errors[k]).tolist()}
    sim = raw["simulation"]
    wind = dict(sim["wind"])
    wind["gust_std_mps"] = envelope.gust_std_mps
    if envelope.gust_std_mps > 0 and wind["drag_n_s_per_m"] == 0:
        wind["drag_n_s_per_m"] = envelope.drag_n_s_per_m
    raw["simulation"] = {
        **sim, "seed": int(seed), "wind": wind,
        "sensor_noise": {**sim["sensor_noise"], "position_std_m": envelope.position_noise_std_m,
                         "velocity_std_mps": envelope.velocity_noise_std_mps},
        "neighbour_link": {"delay_s": float(rng.uniform(0, envelope.neighbour_delay_s)),
                           "drop_probability": envelope.neighbour_drop_probability},
    }
    return raw


def fly_one(job: tuple) -> dict:
    """One run (in a worker process): fly the perturbed mission, keep its figures. ``job``:
    (the mission as data, its source, envelope, seed, duration [s] or None, variant or None)."""
    raw, source, envelope, seed, duration_s, variant = job
    document = perturbed_document(mission_from_document(raw, source), envelope, seed)
    # The run's file says everything about it, so flying that file alone repeats the run.
    if duration_s is not None:
        document["duration_s"] = duration_s
    if variant is not None:
        document["controller"] = {**document["controller"], "variant": variant}
    run_mission = mission_from_document(document, f"{source} (campaign seed {seed})")
    with tempfile.TemporaryDirectory(prefix="blf-campaign-") as out:
        result = simulate(run_mission, out)
        metrics = compute_metrics(out)
    return {"seed": seed, "status": str(result.status), "breach": result.status is FlightStatus.BREACH,
            "min_barrier_margin": metrics.get("min_barrier_margin"), "rmse_m": metrics.get("rmse_m"),
            "first_breach_t_s": metrics.get("first_breach_t_s"),
            "saturation_events_by_kind": metrics.get("saturation_events_by_kind"),
            "start_errors_m": [v["initial"]["position_m"] for v in document["vehicles"]],
            "document": document}


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion (0 successes still gives an upper bound)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def run_campaign(mission: Mission, out_dir: Path, *, runs: int, seed: int = 0, jobs: int = 1,
                 envelope: Envelope | None = None, duration_s: float | None = None, variant: str | None = None,
                 progress=None) -> dict:
    """Fly ``runs`` perturbed runs on ``jobs`` processes; write campaign.json/.md, margins.png and
    worst_run.yaml into ``out_dir``; return the summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    envelope = envelope or Envelope.of(mission)
    source = mission.source
    raw = json.loads(json.dumps(mission.raw))          # plain data: what a worker can be sent
    jobs_list = [(raw, source, envelope, seed + k, duration_s, variant) for k in range(runs)]
    records = []
    start = time.monotonic()
    with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
        for record in pool.map(fly_one, jobs_list):
            records.append(record)
            if progress is not None:
                progress(len(records), runs)
    wall_s = time.monotonic() - start
    breaches = sum(r["breach"] for r in records)
    low, high = wilson_interval(breaches, runs)
    margins = np.array([r["min_barrier_margin"] if r["min_barrier_margin"] is not None else -1.0 for r in records])
    rmse = np.array([r["rmse_m"] for r in records if r["rmse_m"] is not None])
    worst = records[int(np.argmin(margins))]
    (out_dir / WORST_RUN_FILE).write_text(
        f"# Worst run of a blf-fleet campaign of {source}: seed {worst['seed']}, status {worst['status']}, "
        f"min barrier margin {worst['min_barrier_margin']}.\n# Fly it again: blf-fleet simulate {WORST_RUN_FILE}\n"
        + yaml.safe_dump(worst["document"], sort_keys=False))
    saturation = {kind: [r["saturation_events_by_kind"][kind] for r in records if r["saturation_events_by_kind"]]
                  for kind in ("tilt", "thrust", "torque")}
    summary = {
        "mission": source, "variant": variant or mission.controller.variant, "runs": runs, "seed": seed,
        "jobs": jobs, "duration_s": duration_s or mission.duration_s, "envelope": asdict(envelope),
        "breaches": breaches, "breach_rate": breaches / runs if runs else None,
        "breach_rate_95ci": [low, high], "statuses": {s: sum(r["status"] == s for r in records)
                                                      for s in sorted({r["status"] for r in records})},
        "min_barrier_margin": {"min": float(margins.min()), "p05": float(np.percentile(margins, 5)),
                               "median": float(np.median(margins))} if runs else None,
        "rmse_m": {"median": float(np.median(rmse)), "p95": float(np.percentile(rmse, 95)),
                   "max": float(rmse.max())} if len(rmse) else None,
        "saturation_events": {k: {"runs_with_any": int(sum(1 for v in vs if v)), "max": int(max(vs, default=0))}
                              for k, vs in saturation.items()},
        "worst_run": {"seed": worst["seed"], "status": worst["status"],
                      "min_barrier_margin": worst["min_barrier_margin"], "file": WORST_RUN_FILE},
        "wall_s": wall_s, "runs_per_minute": 60.0 * runs / wall_s if wall_s > 0 else None,
        "run_records": [{k: v for k, v in r.items() if k != "document"} for r in records],
    }
    (out_dir / "campaign.json").write_text(json.dumps(summary, indent=2) + "\n")
    _plot_margins(margins, out_dir / "margins.png")
    (out_dir / "campaign.md").write_text(_markdown(summary) + "\n")
    return summary


def _plot_margins(margins: np.ndarray, path: Path) -> None:
    from matplotlib.figure import Figure
    fig = Figure(figsize=(6, 3.5))
    ax = fig.add_subplot()
    ax.hist(margins, bins=min(30, max(5, len(margins) // 5)), color="tab:blue")
    ax.axvline(0.0, color="tab:red", linestyle="--", label="barrier")
    ax.set_xlabel("minimum barrier margin (Ω − d)/Ω over the run [-]")
    ax.set_ylabel("runs")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _markdown(s: dict) -> str:
    low, high = s["breach_rate_95ci"]
    env = s["envelope"]
    lines = [
        f"# Safety campaign: {s['mission']}", "",
        f"- Variant `{s['variant']}`, {s['runs']} runs of {s['duration_s']:g} s, seeds {s['seed']}–"
        f"{s['seed'] + s['runs'] - 1}, {s['jobs']} process(es), {s['wall_s']:.0f} s "
        f"({s['runs_per_minute']:.1f} runs/min)",
        f"- Envelope: initial errors up to {env['track_fraction']:.0%} of each tracking Ω and "
        f"{env['pair_fraction']:.0%} of each pairwise Ω_ij, velocity errors ±{env['velocity_error_mps']:g} m/s, "
        f"sensor noise {env['position_noise_std_m']:g} m / {env['velocity_noise_std_mps']:g} m/s, gusts "
        f"{env['gust_std_mps']:g} m/s std, neighbour delay ≤ {env['neighbour_delay_s']:g} s, drop "
        f"{env['neighbour_drop_probability']:g}{', started in the air' if env['in_air'] else ''}",
        "", f"**Breaches: {s['breaches']} of {s['runs']} (rate {s['breach_rate']:.3f}, 95 % CI "
        f"{low:.3f}–{high:.3f})**", "",
        f"- Outcomes: {', '.join(f'{k} {v}' for k, v in s['statuses'].items())}",
    ]
    if s["min_barrier_margin"]:
        m = s["min_barrier_margin"]
        lines.append(f"- Minimum barrier margin: min {m['min']:.3f}, 5th percentile {m['p05']:.3f}, "
                     f"median {m['median']:.3f} (histogram: margins.png)")
    if s["rmse_m"]:
        r = s["rmse_m"]
        lines.append(f"- RMSE: median {r['median']:.4g} m, 95th percentile {r['p95']:.4g} m, max {r['max']:.4g} m")
    lines.append("- Saturation (runs with any / most in one run): " + ", ".join(
        f"{k} {v['runs_with_any']} / {v['max']}" for k, v in s["saturation_events"].items()))
    w = s["worst_run"]
    lines.append(f"- Worst run: seed {w['seed']} ({w['status']}, margin {w['min_barrier_margin']}); "
                 f"`blf-fleet simulate {w['file']}` flies it again")
    return "\n".join(lines)


def progress_counter(stream=sys.stderr):
    """A one-line ``runs done / total`` counter (redrawn in place on a terminal)."""
    tty = stream.isatty()

    def show(done: int, total: int) -> None:
        if tty or done == total or done % max(1, total // 10) == 0:
            start, end = ("\r", "\n" if done == total else "") if tty else ("", "\n")
            stream.write(f"{start}campaign: {done}/{total} runs{end}")
            stream.flush()
    return show


def default_jobs() -> int:
    return max(1, len(os.sched_getaffinity(0)))

