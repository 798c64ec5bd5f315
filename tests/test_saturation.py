"""The saturation-aware ('compensated') law: its pieces, its Lyapunov budget (*), and closed-loop
flights from asymmetric starts for every variant (issue 9).

The paper's own start makes every pair error zero, so it never exercises the pair terms; the
flights below start the vehicles apart.  For ``paper`` and ``regularized`` they document where the
safe sets do *not* hold (status 'breach'); for ``compensated`` they assert that they do.
"""
import math

import numpy as np
import pytest

from blf_companion.control.compensated import COMPENSATED, log_axis_law, realised_acceleration, tilt_scale
from blf_companion.control.formation import (PAPER, REGULARIZED, AxisParams, FormationController,
                                             VehicleLawParams, axis_law)
from perturbation import Perturbation, fly, load_raw, perturbed_raw

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PAPER_CFG = ROOT / "configs" / "paper_3quads.yaml"
G, MASS = 9.8, 1.47


def comp_params(omega=(0.49, 0.25, 0.1), k=(3.5, 8.0), tilt_deg=45.0, observer=2.0, shaping=0.3,
                pair_weight=1.0, vehicle_id=1, max_thrust=30.0):
    axes = tuple(AxisParams(k[0], k[1], o, o) for o in omega)
    return VehicleLawParams(vehicle_id, axes, COMPENSATED, MASS, G, max_thrust, math.radians(tilt_deg), 0.0,
                            pair_weight=pair_weight, observer_gain=observer, shaping_speed=shaping)


# ------------------------------------------------------------------------------------------
# Pieces
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("shaping,pair_weight", [(0.0, 1.0), (0.3, 1.0), (0.5, 0.4)])
def test_log_law_alpha_dot_matches_finite_difference(shaping, pair_weight):
    def signals(t):
        e, de = 0.05 * math.sin(1.3 * t) + 0.02, 0.065 * math.cos(1.3 * t)
        nb_e = [0.03 * math.cos(0.7 * t), -0.04 * math.sin(2.1 * t)]
        nb_de = [-0.021 * math.sin(0.7 * t), -0.084 * math.cos(2.1 * t)]
        return e, de, nb_e, nb_de, 2.0 * math.cos(0.5 * t), -1.0 * math.sin(0.5 * t)

    k_pos, k_vel, om_t, om_p, h = 3.0, 5.0, 0.1, 0.12, 1e-6
    for t in (0.3, 1.1, 2.7, 4.0):
        e, de, nb_e, nb_de, v_d, a_d = signals(t)
        res = log_axis_law(e, de, v_d, a_d, nb_e, nb_de, k_pos, k_vel, om_t, om_p, pair_weight, shaping)
        sp, sm = signals(t + h), signals(t - h)
        ap = log_axis_law(sp[0], sp[1], sp[4], sp[5], sp[2], sp[3], k_pos, k_vel, om_t, om_p, pair_weight, shaping)
        am = log_axis_law(sm[0], sm[1], sm[4], sm[5], sm[2], sm[3], k_pos, k_vel, om_t, om_p, pair_weight, shaping)
        fd = (ap.alpha - am.alpha) / (2 * h)
        alpha_dot = res.accel + res.A + k_vel * (v_d + de - res.alpha)      # from w = α̇ − A − k₂ z
        assert alpha_dot == pytest.approx(fd, rel=1e-6, abs=1e-7)
        # A is the gradient of this vehicle's V share in its own error (pair terms counted twice: 2c).
        hv = 1e-7
        vp = log_axis_law(e + hv, de, v_d, a_d, nb_e, nb_de, k_pos, k_vel, om_t, om_p, pair_weight, shaping).V
        vm = log_axis_law(e - hv, de, v_d, a_d, nb_e, nb_de, k_pos, k_vel, om_t, om_p, pair_weight, shaping).V
        own = om_t ** 2 * e / (om_t ** 2 - e * e)
        assert res.A - own == pytest.approx(2 * ((vp - vm) / (2 * hv) - own), rel=1e-5, abs=1e-9)


def test_log_barrier_gain_is_far_below_the_cubic_one_inside_the_set():
    # Local position gain ∂A/∂e of an isolated vehicle at 60 % and 80 % of Ω.
    om, h = 0.25, 1e-7
    for frac, log_max, cubic_min in ((0.6, 3.5, 80.0), (0.8, 13.0, 1500.0)):
        e = frac * om
        log = (log_axis_law(e + h, 0, 0, 0, [], [], 1, 1, om, om, 1.0).A
               - log_axis_law(e - h, 0, 0, 0, [], [], 1, 1, om, om, 1.0).A) / (2 * h)
        cubic = (axis_law(e + h, 0, 0, 0, [], [], 1, 1, om, om, REGULARIZED).A
                 - axis_law(e - h, 0, 0, 0, [], [], 1, 1, om, om, REGULARIZED).A) / (2 * h)
        assert log < log_max and cubic > cubic_min
    # Near the origin both are the identity: the law is the paper's there.
    assert log_axis_law(1e-6, 0, 0, 0, [], [], 1, 1, om, om, 1.0).B == pytest.approx(1.0, abs=1e-9)


def test_saturated_shaping_bounds_the_correction_speed():
    res = log_axis_law(0.1, 0.0, 1.0, 0.0, [-0.1], [0.0], 3.5, 8.0, 0.25, 0.25, 1.0, 0.3)
    assert not res.breached and 0.29 < 1.0 - res.alpha <= 0.3
    free = log_axis_law(0.1, 0.0, 1.0, 0.0, [-0.1], [0.0], 3.5, 8.0, 0.25, 0.25, 1.0, 0.0)
    assert 1.0 - free.alpha > 3.0


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.0])
def test_tilt_scale_keeps_direction_and_respects_both_angles(yaw):
    s = math.sin(math.radians(30))
    rng = np.random.default_rng(3)
    for _ in range(200):
        u3, u5 = rng.uniform(-2, 2, 2)
        lam = tilt_scale(u3, u5, yaw, s)
        assert 0 < lam <= 1
        b = lam * (u3 * math.sin(yaw) - u5 * math.cos(yaw))
        a = lam * (u3 * math.cos(yaw) + u5 * math.sin(yaw))
        assert abs(b) <= s + 1e-12 and abs(a) / math.sqrt(1 - b * b) <= s + 1e-12
        if lam < 1:   # on the boundary of one of the two limits
            assert max(abs(b), abs(a) / math.sqrt(1 - b * b)) == pytest.approx(s)


def test_realised_acceleration_of_the_commanded_attitude_is_the_command():
    # Eq. 16/27/29 then Eq. 4: at the attitude it asks for, the thrust gives back w (no saturation).
    ctrl = FormationController(comp_params())
    out = ctrl.step(0.0, [0.03, -0.02, 0.01], [0.1, 0.05, -0.02], [0.0, 0.0, 0.0],
                    [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0])
    assert not out.sat_tilt and not out.sat_thrust
    # u1 is computed at the measured (level) attitude; at the desired one its vertical part is
    # u1 cosφ_d cosθ_d, so compare the horizontal components and the direction.
    a = realised_acceleration(out.thrust_n, out.euler_d, MASS, G)
    assert a[0] == pytest.approx(out.accel_cmd[0], rel=1e-9) and a[1] == pytest.approx(out.accel_cmd[1], rel=1e-9)


def test_other_variants_leave_the_new_fields_at_their_defaults():
    p = comp_params()
    for variant in (PAPER, REGULARIZED):
        params = VehicleLawParams(1, p.axes, variant, MASS, G, 30.0, p.tilt_max_rad, 0.0)
        out = FormationController(params).step(0.0, [0.01, 0, 0], [0, 0, 0], [0, 0, 0],
                                               [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0])
        assert out.disturbance == (0.0, 0.0, 0.0) and out.budget == 0.0 and out.compensation == (0.0, 0.0, 0.0)


def test_time_step_guards_and_reset():
    ctrl = FormationController(comp_params())
    args = ([0.05, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0])
    first = ctrl.step(1.0, *args)
    assert first.compensation == (0.0, 0.0, 0.0) and first.disturbance == (0.0, 0.0, 0.0)
    second = ctrl.step(1.01, *args)
    assert second.compensation != (0.0, 0.0, 0.0)          # level vehicle did not realise the command
    state = (second.compensation, second.disturbance)
    again = ctrl.step(1.01, *args)                          # same time: nothing integrated
    back = ctrl.step(0.5, *args)                            # time went back: nothing integrated
    assert (again.compensation, again.disturbance) == state == (back.compensation, back.disturbance)
    ctrl.reset()
    assert ctrl.step(2.0, *args).compensation == (0.0, 0.0, 0.0)


# ------------------------------------------------------------------------------------------
# Point-mass closed loop: exact attitude, thrust along body z, so only the tilt/thrust limits
# separate the realised from the commanded input.
# ------------------------------------------------------------------------------------------

def point_mass_fleet(params_list, e0, de0, t_end, dt=0.01, disturbance=(0.0, 0.0, 0.0), substeps=10):
    """Fly N point masses (the reference is hover at the origin) with the law; returns per-step data."""
    ctrls = [FormationController(p) for p in params_list]
    n = len(ctrls)
    pos = [list(e) for e in e0]
    vel = [list(v) for v in de0]
    euler = [[0.0, 0.0, 0.0] for _ in range(n)]
    thrust = [MASS * G] * n
    history = []
    zero = [0.0, 0.0, 0.0]
    for k in range(int(round(t_end / dt)) + 1):
        t = k * dt
        outs = []
        for i, c in enumerate(ctrls):
            nbs = [(j + 1, tuple(pos[j]), tuple(vel[j])) for j in range(n) if j != i]
            outs.append(c.step(t, pos[i], vel[i], euler[i], zero, zero, zero, zero, nbs))
        history.append((t, [list(p) for p in pos], outs))
        for i, out in enumerate(outs):
            euler[i], thrust[i] = list(out.euler_d), out.thrust_n
        h = dt / substeps
        for _ in range(substeps):
            for i in range(n):
                a = realised_acceleration(thrust[i], euler[i], MASS, G)
                for ax in range(3):
                    vel[i][ax] += h * (a[ax] + disturbance[ax])
                    pos[i][ax] += h * vel[i][ax]
    return history


def total_v(history_entry):
    return sum(o.lyapunov for o in history_entry[2])


def test_lyapunov_bound_holds_under_tilt_saturation():
    # A 10° tilt limit and a large asymmetric start: the command saturates for a long stretch.
    params = [comp_params(tilt_deg=10.0, observer=0.0, vehicle_id=i + 1) for i in range(3)]
    e0 = [[0.25, 0.1, 0.0], [-0.2, -0.1, 0.02], [0.05, 0.0, -0.02]]
    de0 = [[0.3, 0.0, 0.0], [-0.2, 0.1, 0.0], [0.0, 0.0, 0.0]]
    hist = point_mass_fleet(params, e0, de0, 4.0)
    sat = sum(o.sat_tilt for _, _, outs in hist for o in outs)
    assert sat > 20                                           # the limit was really hit
    v0 = total_v(hist[1])                                     # from the first integrated step
    budget0 = sum(o.budget for o in hist[1][2])
    worst = max(total_v(h) - v0 - (sum(o.budget for o in h[2]) - budget0) for h in hist[1:])
    assert worst <= 0.02 * v0                                 # V(t) ≤ V(0) + b(t) (discretisation slack)
    assert sum(o.budget for o in hist[-1][2]) > 0             # the budget did pay for the saturation
    assert all(o.breach is None for _, _, outs in hist for o in outs)
    assert max(abs(e) for e in hist[-1][1][0]) < 0.02         # and it still converges


def test_observer_removes_a_constant_disturbance():
    d = (0.4, -0.3, 0.5)                                      # [m/s²], e.g. steady wind through drag
    with_obs = point_mass_fleet([comp_params(observer=2.0)], [[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], 10.0,
                                disturbance=d)
    without = point_mass_fleet([comp_params(observer=0.0)], [[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], 10.0,
                               disturbance=d)
    err_with = max(abs(x) for x in with_obs[-1][1][0])
    err_without = max(abs(x) for x in without[-1][1][0])
    assert err_with < 1e-4 and err_without > 0.005
    assert with_obs[-1][2][0].disturbance == pytest.approx(d, abs=1e-3)


def test_observer_does_not_wind_up_under_saturation():
    # A 5° tilt limit cannot hold 1.5 m/s² sideways: the vehicle drifts, but d̂ reports the real
    # disturbance (it integrates measured quantities), not the growing tracking error.
    d = (1.5, 0.0, 0.0)
    hist = point_mass_fleet([comp_params(tilt_deg=5.0, omega=(5.0, 5.0, 0.5))], [[0, 0, 0]], [[0, 0, 0]], 6.0,
                            disturbance=d)
    assert hist[-1][2][0].sat_tilt
    assert hist[-1][2][0].disturbance[0] == pytest.approx(1.5, abs=0.02)


# ------------------------------------------------------------------------------------------
# Offline closed loop (simulate()) from asymmetric starts: a few seconds each
# ------------------------------------------------------------------------------------------

def paper_with(edit):
    raw = load_raw(PAPER_CFG)
    edit(raw)
    return raw


def set_initial(raw, axis, values, key="position_m"):
    for v, x in zip(raw["vehicles"], values):
        v["initial"][key][axis] = x


ASYMMETRIC = {
    # issue 9's cases: y errors −0.10/−0.09/−0.08 m; x ±5 cm; ±2 cm/s velocity errors; 3 mm noise
    "y 3.90/3.91/3.92": lambda r: set_initial(r, 1, [3.90, 3.91, 3.92]),
    "x ±5 cm": lambda r: set_initial(r, 0, [0.05, -0.05, 0.0]),
    "velocity ±2 cm/s": lambda r: set_initial(r, 1, [0.02, -0.02, 0.0], "velocity_mps"),
    "noise 3 mm": lambda r: r["simulation"]["sensor_noise"].update(position_std_m=0.003),
}


@pytest.mark.parametrize("case", sorted(ASYMMETRIC))
def test_compensated_holds_every_asymmetric_start(tmp_path, case):
    res = fly(paper_with(ASYMMETRIC[case]), tmp_path / "run", variant=COMPENSATED, duration_s=2.5)
    assert res.status == "completed", res.events


@pytest.mark.parametrize("variant", [REGULARIZED, PAPER])
def test_the_symmetric_start_laws_breach_off_the_symmetric_start(tmp_path, variant):
    """paper / regularized: most of issue 9's starts breach within 4 s (which ones, and when,
    depends on timing details: the lockstep simulator's staggered telemetry moved x ±5 cm and
    ±2 cm/s; carrying a not-yet-started neighbour by the reference's motion moved the paper law's
    ±2 cm/s breach past 2.5 s)."""
    breached = []
    for case, edit in sorted(ASYMMETRIC.items()):
        res = fly(paper_with(edit), tmp_path / case.replace(" ", "_").replace("/", "-"), variant=variant,
                  duration_s=4.0)
        if res.status == "breach":
            assert any(e["kind"] == "breach" for e in res.events)
            breached.append(case)
    assert len(breached) >= 3, breached


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_compensated_holds_in_the_target_envelope(tmp_path, seed):
    """60 % of Ω_track, 80 % of Ω_pair, ±0.1 m/s, noise 3 mm / 1 cm/s, gusts 0.5 m/s (issue 9)."""
    p = Perturbation(0.6, 0.8, 0.1, 0.003, 0.01, 0.5)
    raw = perturbed_raw(load_raw(PAPER_CFG), np.random.default_rng(seed), p)
    res = fly(raw, tmp_path / "run", variant=COMPENSATED, duration_s=3.0)
    assert res.status == "completed", res.events


def test_regularized_breaches_in_the_target_envelope(tmp_path):
    p = Perturbation(0.6, 0.8, 0.1, 0.003, 0.01, 0.5)
    raw = perturbed_raw(load_raw(PAPER_CFG), np.random.default_rng(1), p)
    assert fly(raw, tmp_path / "run", variant=REGULARIZED, duration_s=3.0).status == "breach"


def test_steady_wind_leaves_no_steady_error(tmp_path):
    """Mean wind 2 m/s with 0.5 m/s gusts: ≤ 2 cm steady error with the observer, barriers held."""
    from blf_companion.tools.report import compute_metrics

    def windy(observer):
        def edit(r):
            r["simulation"]["wind"] = {"mean_mps": [2.0, 0.0, 0.0], "gust_std_mps": 0.5, "gust_tau_s": 2.0,
                                       "drag_n_s_per_m": 0.3}
            r["controller"].setdefault("compensated", {})["observer_gain_1_s"] = observer
        return edit

    out = {}
    for observer in (2.0, 0.0):
        run = tmp_path / f"obs{observer}"
        res = fly(paper_with(windy(observer)), run, variant=COMPENSATED, duration_s=14.0)
        assert res.status == "completed", res.events
        out[observer] = compute_metrics(run)["steady_state_error_m"]   # max |e| over the last 10 s
    assert out[2.0] <= 0.02
    assert out[0.0] > 1.5 * out[2.0]      # without the observer the wind leaves a steady offset


def test_paper_mission_nominal_figures_with_the_default_law(tmp_path):
    """Issue 9, Done when: RMSE ≤ 0.0083 m, settling ≤ 2 s, steady state ≤ 1 mm, u1 = m√(g² + a_c²).

    Flies 12 s of the 60 s mission.  The RMSE of the whole mission is bounded from above by
    assuming the error stays at its worst value of the last 2 s for the remaining 48 s.
    """
    from blf_companion.tools.report import compute_metrics, error_norm
    from blf_companion.runlog import load_log

    raw = load_raw(PAPER_CFG)
    assert raw["controller"]["variant"] == COMPENSATED          # the shipped default
    run = tmp_path / "run"
    assert fly(raw, run, duration_s=12.0).status == "completed"
    m = compute_metrics(run)
    assert m["settling_time_s"] <= 2.0
    assert m["steady_state_error_m"] <= 0.001                  # max |e| over the last 10 s
    sq, count, tail = 0.0, 0, 0.0
    for vid in (1, 2, 3):
        log = load_log(run / f"controller_{vid}.csv")
        err = error_norm(log)
        sq += float(np.sum(err ** 2))
        count += len(err)
        tail = max(tail, float(err[log["t_s"] >= log["t_s"][-1] - 2.0].max()))
    n60 = count * 60.0 / 12.0
    rmse_60_bound = math.sqrt((sq + (n60 - count) * tail ** 2) / n60)
    assert rmse_60_bound <= 0.0083
    expected_u1 = MASS * math.sqrt(G * G + (4 * 0.5 ** 2) ** 2)   # E7: 14.481 N
    for u1 in m["u1_final_n"]:
        assert abs(u1 - expected_u1) <= 0.002 * expected_u1
    assert m["min_barrier_margin"] > 0.5


def test_observer_is_quiet_while_mission_time_stands_still():
    # The companion steps the law at t = 0 until the mission starts; the vehicle may move meanwhile.
    ctrl = FormationController(comp_params(observer=2.0))
    zero = [0.0, 0.0, 0.0]
    ctrl.step(0.0, zero, zero, zero, zero, zero, zero, zero)
    for _ in range(50):
        ctrl.step(0.0, zero, [0.5, 0.0, 0.3], zero, zero, zero, zero, zero)
    out = ctrl.step(0.01, zero, [0.5, 0.0, 0.3], zero, zero, zero, zero, zero)
    assert max(abs(d) for d in out.disturbance) < 0.2           # ℓ·Δv = 1 m/s² without re-seating


@pytest.mark.parametrize("pattern", [(0.6, -0.2, 0.6), (-0.6, -0.6, -0.6)])
def test_compensated_holds_at_the_corners_of_the_envelope(tmp_path, pattern):
    """Every axis at ±60 % of Ω_track, pairs at 80 % of Ω_ij, 0.1 m/s outward, noise and gusts."""
    from blf_companion.mission import load_mission

    raw = load_raw(PAPER_CFG)
    mission = load_mission(PAPER_CFG)
    for k, v in enumerate(raw["vehicles"]):
        ref = mission.vehicle_reference(v["id"]).sample(0.0)
        for a, axis in enumerate("xyz"):
            omega = raw["controller"]["omega"][axis]["track_m"]
            v["initial"]["position_m"][a] = float(ref.position_m[a] + pattern[k] * omega)
            v["initial"]["velocity_mps"][a] += 0.1 * math.copysign(1.0, pattern[k])
    raw["simulation"]["sensor_noise"].update(position_std_m=0.003, velocity_std_mps=0.01)
    raw["simulation"]["wind"] = {"mean_mps": [0, 0, 0], "gust_std_mps": 0.5, "gust_tau_s": 2.0,
                                 "drag_n_s_per_m": 0.3}
    res = fly(raw, tmp_path / "run", variant=COMPENSATED, duration_s=3.0)
    assert res.status == "completed", res.events


def test_a_non_finite_sample_is_refused_without_poisoning_the_states():
    ctrl = FormationController(comp_params())
    zero = [0.0, 0.0, 0.0]
    ctrl.step(0.0, [0.01, 0, 0], zero, zero, zero, zero, zero, zero)
    good = ctrl.step(0.01, [0.01, 0, 0], zero, zero, zero, zero, zero, zero)
    for bad in ([float("nan"), 0, 0], [0, float("inf"), 0]):
        with pytest.raises(ValueError):
            ctrl.step(0.02, [0.01, 0, 0], bad, zero, zero, zero, zero, zero)
    with pytest.raises(ValueError):                          # a bad neighbour is refused too
        ctrl.step(0.02, [0.01, 0, 0], zero, zero, zero, zero, zero, zero,
                  [(2, (float("nan"), 0.0, 0.0), (0.0, 0.0, 0.0))])
    after = ctrl.step(0.02, [0.01, 0, 0], zero, zero, zero, zero, zero, zero)
    assert all(math.isfinite(x) for x in after.disturbance + after.compensation)
    assert math.isfinite(after.thrust_n) and abs(after.thrust_n - good.thrust_n) < 1.0
