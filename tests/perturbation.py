"""Perturb a mission's raw dict (initial errors, velocity errors, noise, gusts) and fly it offline.

Used by tests/test_saturation.py and bench/perturb_sweep.py.  Only the public API of the offline
simulator is used: ``simulate(mission, run_dir, variant=..., duration_s=...)`` → SimulationResult.

Perturbations are expressed relative to the mission's own barrier bounds: an initial position
error drawn so that |e_i| ≤ track_frac·Ω_track per axis *and* |e_i − e_j| ≤ pair_frac·Ω_pair on
every edge (rejection on the pair condition), velocity errors uniform in ±vel_err [m/s] around the
mission's own initial velocity (the paper's start keeps its ė_x(0) = −0.5 m/s), and the simulation's sensor noise / gust settings overwritten.
"""
from __future__ import annotations

import copy
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from blf_companion.mission import load_mission
from blf_companion.tools.simulate import simulate

AXES = ("x", "y", "z")


@dataclass(frozen=True)
class Perturbation:
    track_frac: float = 0.0       # |e_i(0)| ≤ track_frac · Ω_track, per axis
    pair_frac: float = 0.0        # |e_i(0) − e_j(0)| ≤ pair_frac · Ω_pair, per axis and edge
    vel_err_mps: float = 0.0      # ė_i(0) uniform in ±vel_err_mps, per axis
    pos_noise_m: float = 0.0      # sensor noise std
    vel_noise_mps: float = 0.0
    gust_std_mps: float = 0.0     # wind gusts (drag is switched on when gusts or mean wind are set)
    mean_wind_mps: tuple = (0.0, 0.0, 0.0)
    drag_n_s_per_m: float = 0.3


def load_raw(path) -> dict:
    return yaml.safe_load(Path(path).read_text())


def _edges(raw: dict, n: int) -> list[tuple[int, int]]:
    graph = raw.get("graph", {}) or {}
    if graph.get("complete"):
        return [(a, b) for a in range(n) for b in range(a + 1, n)]
    ids = [v["id"] for v in raw["vehicles"]]
    return [(ids.index(a), ids.index(b)) for a, b in graph.get("edges") or []]


def perturbed_raw(raw: dict, rng: np.random.Generator, p: Perturbation) -> dict:
    """A copy of ``raw`` whose initial states, noise and wind are drawn from ``p`` with ``rng``.

    The nominal initial state is the reference at t = 0 plus the mission's own initial error, so
    missions that start on their reference get errors of the requested size around it.
    """
    out = copy.deepcopy(raw)
    mission = _mission(raw)
    n = len(mission.vehicles)
    edges = _edges(raw, n)
    omega = out["controller"]["omega"]
    refs = [mission.vehicle_reference(v.id).sample(0.0) for v in mission.vehicles]
    for a, axis in enumerate(AXES):
        om_t, om_p = omega[axis]["track_m"], omega[axis]["pair_m"]
        for _ in range(10_000):
            e = rng.uniform(-1.0, 1.0, n) * p.track_frac * om_t
            if all(abs(e[i] - e[j]) <= p.pair_frac * om_p for i, j in edges):
                break
        else:  # pragma: no cover - a tight pair bound: shrink towards the common mode
            e = np.full(n, rng.uniform(-1.0, 1.0) * p.track_frac * om_t)
        for k, v in enumerate(out["vehicles"]):
            init = v.setdefault("initial", {})
            init.setdefault("position_m", [float(x) for x in mission.vehicles[k].initial.position_m])
            init.setdefault("velocity_mps", [float(x) for x in mission.vehicles[k].initial.velocity_mps])
            init["position_m"] = list(init["position_m"])
            init["velocity_mps"] = list(init["velocity_mps"])
            init["position_m"][a] = float(refs[k].position_m[a] + e[k])
            init["velocity_mps"][a] = float(mission.vehicles[k].initial.velocity_mps[a]
                                            + rng.uniform(-1.0, 1.0) * p.vel_err_mps)
    sim = out.setdefault("simulation", {})
    noise = sim.setdefault("sensor_noise", {})
    noise["position_std_m"] = float(p.pos_noise_m)
    noise["velocity_std_mps"] = float(p.vel_noise_mps)
    wind = sim.setdefault("wind", {})
    windy = p.gust_std_mps > 0 or any(abs(w) > 0 for w in p.mean_wind_mps)
    wind["mean_mps"] = [float(w) for w in p.mean_wind_mps]
    wind["gust_std_mps"] = float(p.gust_std_mps)
    wind["drag_n_s_per_m"] = float(p.drag_n_s_per_m if windy else wind.get("drag_n_s_per_m", 0.0))
    sim["seed"] = int(rng.integers(0, 2**31 - 1))
    comp = out.setdefault("companion", {})
    comp["join_s"] = 0.0                      # the initial errors are the point: no join
    comp["takeoff_altitude_m"] = None
    return out


def _mission(raw: dict):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mission.yaml"
        path.write_text(yaml.safe_dump(raw, sort_keys=False))
        return load_mission(path)


def fly(raw: dict, run_dir, *, variant: str | None = None, duration_s: float | None = None):
    """Load ``raw`` as a mission and fly it offline; returns the SimulationResult."""
    return simulate(_mission(raw), run_dir, variant=variant, duration_s=duration_s)


def sweep(raw: dict, p: Perturbation, *, draws: int, seed: int, variant: str | None,
          duration_s: float, work_dir) -> list:
    """Fly ``draws`` random perturbations of ``raw``; returns [(draw, status, first event)]."""
    rng = np.random.default_rng(seed)
    results = []
    for k in range(draws):
        r = perturbed_raw(raw, rng, p)
        res = fly(r, Path(work_dir) / f"draw{k}", variant=variant, duration_s=duration_s)
        results.append((k, res.status, res.events[0]["detail"] if res.events else ""))
    return results
