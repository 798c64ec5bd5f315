"""Preflight feasibility of a mission's barriers against the vehicle's limits (pure: no I/O).

The guarantees of Theorems 1–2 assume the virtual input is realised exactly; with tilt, thrust and
torque limits and a rate-limited attitude chain they hold only where the law's demand stays inside
those limits (Tee, Ge & Tay, Automatica 2009, feasibility condition on the virtual control).
:func:`check_feasibility` evaluates, from a mission's Ω, gains, loop rates, limits and its
initial errors:

* **reference** — the tilt and thrust the reference alone needs (e ≡ 0, Eq. 4):
  T = m‖a_d + g e_z‖, tilt = atan(‖a_d,h‖/(a_d,z + g)).  Above the tilt limit the horizontal
  shortfall drives the error (ë = −shortfall): when its double integral over a stretch of
  shortfall reaches twice the horizontal barrier, a breach is certain → ``refuse``; a briefer
  excess → ``warn``. Above the thrust limit → ``refuse``.
* **braking** — an initial velocity error towards a barrier at distance gap = Ω − |e| cannot be
  stopped in time if ė²/(2·gap) exceeds the acceleration left after the reference's (per axis:
  g·tan(tilt_max) − |a_d| horizontally, u_max/m − g − |a_d,z| up, g − |a_d,z| down): a breach is
  certain → ``refuse``.
* **margin** — |e(0)|/Ω and |e_i(0) − e_j(0)|/Ω_ij above ``MARGIN_WARN`` → ``warn``; at or above
  1 (outside the safe set: the theorems' precondition fails) → ``refuse``.
* **initial demand** — the law evaluated at the initial state (the very function the companion
  calls, with the neighbours' initial errors): the tilt and thrust it asks for; beyond the limits
  the first steps saturate → ``warn`` (the ``paper``/``regularized`` guarantees are void while
  clipped; ``compensated`` accounts for it in its budget).
* **bandwidth** — the law linearised at the initial state, per axis, ẅ ≈ −K_p e − K_d ė
  (finite differences of the law in the own error): the fastest pole of s² + K_d s + K_p against
  the attitude loop's bandwidth (poles of Eq. 30's error system s² + (k₇+k₈)s + (1 + k₇k₈) and the
  command filter's ω_n) divided by ``BANDWIDTH_SEPARATION``, and against the control rate
  (ω < 2π·f_c/10); likewise the fleet's fastest (differential) mode at e = 0, from λ_max of the
  graph Laplacian.  Beyond → ``warn`` (a cascade without time-scale separation limit-cycles; issue 9 measured a 2 Hz
  one).

Levels: ``ok`` < ``warn`` < ``refuse``.  ``blf-fleet validate`` prints the findings and exits 2 on
``refuse``.  Units: m, m/s, m/s², rad (printed in degrees), rad/s.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from .compensated import COMPENSATED, log_axis_law, tilt_scale
from .formation import axis_law

AXES = ("x", "y", "z")
MARGIN_WARN = 0.8              # |e|/Ω above which a start is flagged
BANDWIDTH_SEPARATION = 3.0     # position poles should be this much slower than the attitude loop
REFERENCE_SAMPLES = 400        # samples of the reference over the mission for its peak demand
LEVELS = ("ok", "warn", "refuse")


@dataclass(frozen=True)
class Finding:
    level: str          # "ok" | "warn" | "refuse"
    check: str          # "reference" | "braking" | "margin" | "demand" | "bandwidth"
    message: str        # one line, with the numbers
    value: float        # the quantity checked
    limit: float        # what it was checked against


@dataclass(frozen=True)
class FeasibilityReport:
    variant: str
    findings: tuple = field(default_factory=tuple)

    @property
    def level(self) -> str:
        return max((f.level for f in self.findings), key=LEVELS.index, default="ok")

    def lines(self) -> list[str]:
        return [f"{f.level}: {f.check}: {f.message}" for f in self.findings if f.level != "ok"]


def _axis_demand(variant, e, de, v_d, a_d, nb_e, nb_de, ax, ctrl):
    """w = α̇ − A − k₂z of one axis at this state (the law the companion runs)."""
    if variant == COMPENSATED:
        return log_axis_law(e, de, v_d, a_d, nb_e, nb_de, ax.k_pos, ax.k_vel, ax.omega_track_m,
                            ax.omega_pair_m, ctrl.pair_weight, ctrl.shaping_speed_mps).accel
    return axis_law(e, de, v_d, a_d, nb_e, nb_de, ax.k_pos, ax.k_vel, ax.omega_track_m,
                    ax.omega_pair_m, variant).accel


def _fastest_pole(kp: float, kd: float) -> float:
    """|fastest root| of s² + kd s + kp [rad/s] (kp, kd of either sign: the largest modulus)."""
    disc = kd * kd - 4.0 * kp
    if disc >= 0:
        r = math.sqrt(disc)
        return max(abs((-kd + r) / 2.0), abs((-kd - r) / 2.0))
    return math.sqrt(max(kp, 0.0))


def check_feasibility(mission, variant: str | None = None, initial: dict | None = None) -> FeasibilityReport:
    """Findings for ``mission`` (a loaded :class:`~blf_companion.mission.Mission`) under ``variant``
    for every vehicle; ``initial`` as in :meth:`FeasibilityCheck.report`."""
    return FeasibilityCheck(mission, variant).report(initial)


class FeasibilityCheck:
    """The checks of one mission under ``variant``, for ``vehicles`` (default: all).

    Built once: the mission-only checks (the reference's demand over the whole mission, sampled
    ``REFERENCE_SAMPLES`` times per vehicle, and the formation's modes) are computed here;
    :meth:`report` adds the checks of an initial state. A companion builds one for its own vehicle
    before it flies, so the check it makes when the fleet is ready costs no reference scan: with 25
    vehicles in a process, a scan of every vehicle per vehicle had stalled the process for
    seconds. A pair is checked by its lower-id vehicle (given both states).
    """

    def __init__(self, mission, variant: str | None = None, vehicles=None):
        self.mission = mission
        self.variant = variant or mission.controller.variant
        self.ids = [v for v in mission.vehicle_ids if vehicles is None or v in set(vehicles)]
        self.ref_acc, self.findings = self._reference()
        self.findings.extend(_formation_modes(mission, self.variant))

    def _reference(self) -> tuple[dict, list]:
        """(peak |a_d| per vehicle and axis [m/s²], the reference findings) over the mission."""
        mission, ctrl = self.mission, self.mission.controller
        g, tilt_max = mission.gravity_mps2, ctrl.tilt_max_rad
        findings: list[Finding] = []
        ids = self.ids
        # -- the reference alone -------------------------------------------------------------------
        ref_acc = {vid: [0.0, 0.0, 0.0] for vid in ids}
        n = REFERENCE_SAMPLES
        for vid in ids:
            veh = mission.vehicle(vid)
            ref = mission.vehicle_reference(vid)
            worst_t, worst_thrust = 0.0, 0.0
            dt = mission.duration_s / n
            drift_v, drift_x, worst_drift = [0.0, 0.0], [0.0, 0.0], 0.0
            for k in range(n + 1):
                s = ref.sample(mission.duration_s * k / n)
                a = s.acceleration_mps2
                for i in range(3):
                    ref_acc[vid][i] = max(ref_acc[vid][i], abs(float(a[i])))
                ah, az = math.hypot(float(a[0]), float(a[1])), float(a[2]) + g
                tilt = math.atan2(ah, az) if az > 0 else math.pi / 2
                worst_t = max(worst_t, tilt)
                worst_thrust = max(worst_thrust, veh.mass_kg * math.hypot(ah, az))
                # The horizontal acceleration the tilt limit cannot give, and the error it drives
                # (ë = −deficit, from rest at the start of each stretch of shortfall).
                short = ah - max(az, 0.0) * math.tan(tilt_max)
                if short > 0.0:
                    for i in range(2):
                        drift_v[i] += short * float(a[i]) / ah * dt
                        drift_x[i] += drift_v[i] * dt
                    worst_drift = max(worst_drift, math.hypot(*drift_x))
                else:
                    drift_v, drift_x = [0.0, 0.0], [0.0, 0.0]
            # Beyond the tilt limit the error grows by at least the shortfall's double integral; past
            # twice the horizontal barrier no start inside the barrier can absorb it: breach certain.
            omega_h = min(ctrl.axes["x"].omega_track_m, ctrl.axes["y"].omega_track_m)
            level = ("refuse" if worst_drift >= 2.0 * omega_h else "warn") if worst_t >= tilt_max else "ok"
            findings.append(Finding(level, "reference",
                                    f"vehicle {vid}: the reference needs {math.degrees(worst_t):.2f}° of tilt "
                                    f"(limit {math.degrees(tilt_max):.1f}°; the shortfall alone drives a "
                                    f"{worst_drift:.3g} m error, barrier {omega_h:g} m)", worst_t, tilt_max))
            level = "refuse" if worst_thrust >= veh.max_thrust_n else "ok"
            findings.append(Finding(level, "reference",
                                    f"vehicle {vid}: the reference needs {worst_thrust:.2f} N of thrust "
                                    f"(max {veh.max_thrust_n:.2f} N)", worst_thrust, veh.max_thrust_n))
        return ref_acc, findings

    def report(self, initial: dict | None = None) -> FeasibilityReport:
        """The findings, with the initial-state checks at ``initial``: optional {vehicle id:
        (position (3,), velocity (3,)) [m, m/s; ENU]} overriding the mission's initial states (a
        companion passes what it measures). With a join (``companion.join_s`` > 0) the errors
        start at 0 by construction and only the reference and bandwidth checks apply."""
        mission, ctrl, variant, ids, ref_acc = self.mission, self.mission.controller, self.variant, self.ids, self.ref_acc
        g, tilt_max = mission.gravity_mps2, ctrl.tilt_max_rad
        findings: list[Finding] = list(self.findings)
        # -- initial errors --------------------------------------------------------------------------
        nbrs = {vid: mission.neighbours(vid) for vid in ids}
        states = {}
        for v in mission.vehicles:
            if v.id not in nbrs and not any(v.id in nbrs[vid] for vid in ids):
                continue                            # neither checked nor a checked vehicle's neighbour
            p, vel = (initial or {}).get(v.id, (v.initial.position_m, v.initial.velocity_mps))
            s = mission.vehicle_reference(v.id).sample(0.0)
            if mission.companion.join_s > 0:        # the join starts every error at zero, measured or not
                e, de = [0.0] * 3, [0.0] * 3
            else:
                e = [float(p[i]) - float(s.position_m[i]) for i in range(3)]
                de = [float(vel[i]) - float(s.velocity_mps[i]) for i in range(3)]
            states[v.id] = (e, de, s)
        for vid in ids:
            e, de, s = states[vid]
            veh = mission.vehicle(vid)
            for i, name in enumerate(AXES):
                ax = ctrl.axes[name]
                gaps = [(ax.omega_track_m, abs(e[i]), math.copysign(1.0, e[i]) * de[i] if e[i] else abs(de[i]),
                         f"vehicle {vid} {name} track")]
                for j in nbrs[vid]:
                    if j < vid:
                        continue
                    ej, dej, _ = states[j]
                    d = e[i] - ej[i]
                    dd = de[i] - dej[i]
                    gaps.append((ax.omega_pair_m, abs(d), math.copysign(1.0, d) * dd if d else abs(dd),
                                 f"vehicles {vid}-{j} {name} pair"))
                if i < 2:
                    avail = g * math.tan(tilt_max) - ref_acc[vid][i]
                else:
                    avail = min(veh.max_thrust_n / veh.mass_kg - g, g) - ref_acc[vid][i]
                for omega, d, outward, label in gaps:
                    frac = d / omega
                    level = "refuse" if frac >= 1.0 else "warn" if frac > MARGIN_WARN else "ok"
                    findings.append(Finding(level, "margin", f"{label}: |e(0)| = {d:.4g} m is {100 * frac:.0f} % "
                                            f"of Ω = {omega:g} m (margin {100 * (1 - frac):.0f} %)", frac, MARGIN_WARN))
                    if outward > 0:
                        gap = max(omega - d, 1e-9)
                        need = outward * outward / (2.0 * gap)
                        level = "refuse" if need >= avail else "ok"
                        findings.append(Finding(level, "braking", f"{label}: ė(0) = {outward:.3g} m/s towards the barrier "
                                                f"{gap:.3g} m away needs {need:.2f} m/s² to stop; {avail:.2f} m/s² "
                                                f"available", need, avail))
            # -- the law's demand at the start and its bandwidth -------------------------------------
            w, kp, kd = [0.0] * 3, [0.0] * 3, [0.0] * 3
            for i, name in enumerate(AXES):
                ax = ctrl.axes[name]
                nb_e = [states[j][0][i] for j in nbrs[vid]]
                nb_de = [states[j][1][i] for j in nbrs[vid]]
                v_d, a_d = float(s.velocity_mps[i]), float(s.acceleration_mps2[i])
                w[i] = _axis_demand(variant, e[i], de[i], v_d, a_d, nb_e, nb_de, ax, ctrl)
                h = 1e-3 * ax.omega_track_m
                ep = max(min(e[i] + h, ax.omega_track_m * 0.999), -ax.omega_track_m * 0.999)
                em = max(min(e[i] - h, ax.omega_track_m * 0.999), -ax.omega_track_m * 0.999)
                if ep > em:   # (not when e(0) is outside the set: refused above)
                    kp[i] = -(_axis_demand(variant, ep, de[i], v_d, a_d, nb_e, nb_de, ax, ctrl)
                              - _axis_demand(variant, em, de[i], v_d, a_d, nb_e, nb_de, ax, ctrl)) / (ep - em)
                hv = 1e-3
                kd[i] = -(_axis_demand(variant, e[i], de[i] + hv, v_d, a_d, nb_e, nb_de, ax, ctrl)
                          - _axis_demand(variant, e[i], de[i] - hv, v_d, a_d, nb_e, nb_de, ax, ctrl)) / (2 * hv)
            m = veh.mass_kg
            az = g + w[2]
            thrust = m * math.hypot(math.hypot(w[0], w[1]), az)
            tilt = math.atan2(math.hypot(w[0], w[1]), az) if az > 0 else math.pi / 2
            if variant == COMPENSATED and az > 0:
                lam = tilt_scale(w[0] / az, w[1] / az, ctrl.yaw_rad, math.sin(tilt_max))
                clipped = lam < 1.0
            else:
                clipped = tilt > tilt_max
            level = "warn" if clipped else "ok"
            findings.append(Finding(level, "demand", f"vehicle {vid}: the law asks for {math.degrees(tilt):.1f}° of tilt "
                                    f"at t = 0 (w = {w[0]:.2f}, {w[1]:.2f}, {w[2]:.2f} m/s²; limit "
                                    f"{math.degrees(tilt_max):.1f}°)", tilt, tilt_max))
            level = "warn" if thrust > veh.max_thrust_n or az <= 0 else "ok"
            findings.append(Finding(level, "demand", f"vehicle {vid}: the law asks for {thrust:.2f} N at t = 0 "
                                    f"(max {veh.max_thrust_n:.2f} N)", thrust, veh.max_thrust_n))
            att = ctrl.attitude
            k7, k8 = att.k_att, att.k_rate
            att_pole = min(_slowest_pole(1.0 + k7 * k8, k7 + k8), att.filter_natural_freq_rad_s)
            rate_limit = 2.0 * math.pi * mission.rates.control_hz / 10.0
            limit = min(att_pole / BANDWIDTH_SEPARATION, rate_limit)
            for i, name in enumerate(AXES):
                pole = _fastest_pole(kp[i], kd[i])
                level = "warn" if pole > limit else "ok"
                findings.append(Finding(level, "bandwidth", f"vehicle {vid} {name}: position loop at t = 0 has "
                                        f"K_p = {kp[i]:.1f} 1/s², K_d = {kd[i]:.1f} 1/s, fastest pole {pole:.1f} rad/s "
                                        f"(limit {limit:.1f} = min(attitude {att_pole:.1f}/{BANDWIDTH_SEPARATION:g}, "
                                        f"2π·{mission.rates.control_hz:g} Hz/10))", pole, limit))
        return FeasibilityReport(variant, tuple(findings))


def _laplacian_max_eigenvalue(ids, edges) -> float:
    """λ_max of the graph Laplacian of the mission's edges."""
    import numpy as np

    index = {vid: k for k, vid in enumerate(ids)}
    lap = np.zeros((len(ids), len(ids)))
    for i, j in edges:
        a, b = index[i], index[j]
        lap[a, b] -= 1.0
        lap[b, a] -= 1.0
        lap[a, a] += 1.0
        lap[b, b] += 1.0
    return float(np.linalg.eigvalsh(lap)[-1]) if len(ids) else 0.0


def _formation_modes(mission, variant) -> list:
    """The law linearised at e = 0 (B = B_ij = 1) over the whole fleet, per axis.

    A = (I + 2cL) e, so each eigenvector of the Laplacian L (eigenvalue λ) is a mode with
    ë + (k₁μ + k₂) ė + μ(1 + k₁k₂) e = 0, μ = 1 + 2cλ (c = 1 for paper/regularized).  The fastest
    (differential) mode, λ = λ_max(L), must stay below the same bandwidth limit as above: it is
    the mode an asymmetric start or a gust excites, and the one that limit-cycled in issue 9.
    """
    ctrl = mission.controller
    c = ctrl.pair_weight if variant == COMPENSATED else 1.0
    lam = _laplacian_max_eigenvalue(mission.vehicle_ids, mission.edges)
    mu = 1.0 + 2.0 * c * lam
    att = ctrl.attitude
    att_pole = min(_slowest_pole(1.0 + att.k_att * att.k_rate, att.k_att + att.k_rate),
                   att.filter_natural_freq_rad_s)
    limit = min(att_pole / BANDWIDTH_SEPARATION, 2.0 * math.pi * mission.rates.control_hz / 10.0)
    out = []
    for name in AXES:
        ax = ctrl.axes[name]
        pole = _fastest_pole(mu * (1.0 + ax.k_pos * ax.k_vel), ax.k_pos * mu + ax.k_vel)
        level = "warn" if pole > limit else "ok"
        out.append(Finding(level, "bandwidth", f"{name}: fastest formation mode (λ_max(L) = {lam:.2f}, "
                           f"c = {c:g}, gain ×{mu:.2f}) has a pole at {pole:.1f} rad/s (limit {limit:.1f})",
                           pole, limit))
    return out


def _slowest_pole(kp: float, kd: float) -> float:
    """|slowest root| of s² + kd s + kp (stable, kp, kd > 0) [rad/s]."""
    disc = kd * kd - 4.0 * kp
    if disc >= 0:
        return (kd - math.sqrt(disc)) / 2.0
    return math.sqrt(kp)
