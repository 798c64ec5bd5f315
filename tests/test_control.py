"""The control core: analytic α̇, Lyapunov decrease (Theorems 1–3), barriers, saturation, Eq. 29."""
import math

import numpy as np
import pytest

from blf_companion.control.attitude import InnerAttitudeLoop, attitude_torque
from blf_companion.control.filters import CommandFilter
from blf_companion.control.formation import (PAPER, REGULARIZED, AxisParams, ControlOutput, FormationController,
                                             VehicleLawParams, axis_law, desired_roll_pitch, nominal_euler_rate)

G = 9.8
MASS = 1.47


def law_params(variant=REGULARIZED, k=(4.0, 4.0), omega=(0.49, 0.25, 0.1), tilt_deg=35.0, vehicle_id=1):
    axes = tuple(AxisParams(k[0], k[1], o, o) for o in omega)
    return VehicleLawParams(vehicle_id, axes, variant, MASS, G, 30.0, math.radians(tilt_deg), 0.0)


def alpha_dot_from_law(res, k_vel, v_d, e_dot):
    """Recover α̇ from w = α̇ − A − k₂ z with z = v_d + ė − α."""
    return res.accel + res.A + k_vel * (v_d + e_dot - res.alpha)


@pytest.mark.parametrize("variant", [REGULARIZED, PAPER])
def test_alpha_dot_matches_finite_difference(variant):
    # Smooth own/neighbour error trajectories inside their barriers, with exact derivatives.
    def signals(t):
        e, de = 0.05 * math.sin(1.3 * t) + 0.02, 0.065 * math.cos(1.3 * t)
        nb_e = [0.03 * math.cos(0.7 * t), -0.04 * math.sin(2.1 * t)]
        nb_de = [-0.021 * math.sin(0.7 * t), -0.084 * math.cos(2.1 * t)]
        v_d, a_d = 2.0 * math.cos(0.5 * t), -1.0 * math.sin(0.5 * t)
        return e, de, nb_e, nb_de, v_d, a_d

    k_pos, k_vel, om_t, om_p = 3.0, 5.0, 0.2, 0.25
    h = 1e-6
    for t in (0.3, 1.1, 2.7, 4.0):
        e, de, nb_e, nb_de, v_d, a_d = signals(t)
        res = axis_law(e, de, v_d, a_d, nb_e, nb_de, k_pos, k_vel, om_t, om_p, variant)
        sp, sm = signals(t + h), signals(t - h)
        a_plus = axis_law(sp[0], sp[1], sp[4], sp[5], sp[2], sp[3], k_pos, k_vel, om_t, om_p, variant).alpha
        a_minus = axis_law(sm[0], sm[1], sm[4], sm[5], sm[2], sm[3], k_pos, k_vel, om_t, om_p, variant).alpha
        fd = (a_plus - a_minus) / (2 * h)
        assert alpha_dot_from_law(res, k_vel, v_d, de) == pytest.approx(fd, rel=1e-6, abs=1e-7)


def test_paper_variant_singular_where_A_crosses_zero():
    # E5: own error e ≠ 0 but the neighbour term cancels B_i e_i, so A = 0 and e²/A explodes.
    e, om = 0.02, 0.1
    b_i = om ** 3 / (om - e) ** 3
    # Solve B_i e + 2 B_ij (e − e_j) = 0 for e_j with B_ij evaluated at |e − e_j| (fixed point).
    e_j = e
    for _ in range(200):
        delta = e - e_j
        b_ij = om ** 3 / (om - abs(delta)) ** 3
        e_j = e + b_i * e / (2 * b_ij)
    near = axis_law(e, 0.0, 0.0, 0.0, [e_j * (1 + 1e-9)], [0.0], 4.0, 4.0, om, om, PAPER)
    regular = axis_law(e, 0.0, 0.0, 0.0, [e_j * (1 + 1e-9)], [0.0], 4.0, 4.0, om, om, REGULARIZED)
    assert abs(near.A) < 1e-8
    assert abs(near.alpha) > 1e4 and abs(regular.alpha) < 1.0


def test_paper_variant_is_finite_at_its_zero_over_zero_point():
    res = axis_law(0.0, 0.0, 1.0, 0.0, [0.0, 0.0], [0.0, 0.0], 4.0, 4.0, 0.1, 0.1, PAPER)
    assert res.alpha == 1.0 and res.accel == 0.0 and res.A == 0.0
    # On target while a neighbour is not: e = 0, A ≠ 0, so the shaping term is exactly 0.
    res = axis_law(0.0, 0.01, 0.0, 0.0, [0.02], [0.0], 4.0, 4.0, 0.1, 0.1, PAPER)
    assert math.isfinite(res.accel) and res.alpha == 0.0


def test_regularized_reduces_to_pd_near_origin():
    # Far from the barriers B ≈ 1: w ≈ −(1 + k1 k2) e − (k1 + k2) ė for an isolated vehicle.
    e, de = 1e-6, -0.5e-6
    res = axis_law(e, de, 0.0, 0.0, [], [], 3.0, 5.0, 10.0, 10.0, REGULARIZED)
    assert res.accel == pytest.approx(-(1 + 15) * e - 8 * de, rel=1e-5)


def test_hover_on_target_gives_weight_and_level_attitude():
    ctrl = FormationController(law_params())
    out = ctrl.step(0.0, (1.0, 2.0, 3.0), (0, 0, 0), (0, 0, 0), (1.0, 2.0, 3.0), (0, 0, 0), (0, 0, 0), (0, 0, 0),
                    [(2, (0, 0, 0), (0, 0, 0))])
    assert out.thrust_n == pytest.approx(MASS * G)
    assert out.thrust_norm == pytest.approx(MASS * G / 30.0)
    assert out.euler_d == pytest.approx((0.0, 0.0, 0.0))
    assert out.margin_min == pytest.approx(1.0) and out.breach is None
    assert not out.sat_tilt and not out.sat_thrust


def test_steady_circle_thrust_is_e7_value():
    # On the Eq. 34 circle at t = 0: a_d = (0, −1, 0); in steady state the tilt makes u1 = m√(g²+1).
    a_c = 1.0
    ctrl = FormationController(law_params())
    out = ctrl.step(0.0, (0, 4, 0), (2, 0, 0), (0, 0, 0), (0, 4, 0), (2, 0, 0), (0, -a_c, 0), (0, 0, 0))
    # The commanded tilt: y acceleration −1 at yaw 0 means sinφ_d = −u_v5 = a_c m/u1 > 0 (FLU roll right).
    assert out.euler_d[0] > 0 and abs(out.euler_d[1]) < 1e-12
    # Flying at that tilt, Eq. 16 gives the E7 thrust (computed from the paper's formula, not the code).
    roll = math.atan2(a_c, G)
    out = ctrl.step(0.01, (0, 4, 0), (2, 0, 0), (roll, 0, 0), (0, 4, 0), (2, 0, 0), (0, -a_c, 0), (0, 0, 0))
    assert out.thrust_n == pytest.approx(MASS * math.sqrt(G * G + a_c * a_c), rel=1e-12)
    assert out.euler_d[0] == pytest.approx(roll, rel=1e-9)


def test_eq29_directions_at_yaw_0_and_90():
    ctrl = FormationController(law_params())
    east = ctrl.step(0.0, (-0.01, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0))
    assert east.euler_d[1] > 0 and abs(east.euler_d[0]) < 1e-12    # pitch forward (east) at yaw 0
    north = ctrl.step(0.01, (0, -0.01, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0))
    assert north.euler_d[0] < 0 and abs(north.euler_d[1]) < 1e-12  # roll left (north) at yaw 0
    # Facing north (ψ = 90°), a northward demand is a forward pitch.
    north90 = ctrl.step(0.0, (0, -0.01, 0), (0, 0, 0), (0, 0, math.pi / 2), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0))
    assert north90.euler_d[1] > 0 and abs(north90.euler_d[0]) < 1e-9


def test_nominal_euler_rate_is_derivative_of_nominal_attitude():
    # Along the Eq. 34 helix, the open-loop feed-forward equals d/dt of the Eq. 29 attitude that
    # flies it exactly (computed here from Eq. 4 by finite differences).
    from blf_companion.trajectory import Helix
    helix = Helix((0, 0, 0), 4.0, 0.5, 0.0, -0.1)

    def attitude(t, yaw):
        a = helix.sample(t).acceleration_mps2
        f = np.array([a[0], a[1], a[2] + G])
        thrust = np.linalg.norm(f)
        roll = math.asin((f[0] * math.sin(yaw) - f[1] * math.cos(yaw)) / thrust)
        pitch = math.asin((f[0] * math.cos(yaw) + f[1] * math.sin(yaw)) / (thrust * math.cos(roll)))
        return np.array([roll, pitch])

    h = 1e-5
    for t, yaw in ((0.0, 0.0), (1.7, 0.0), (4.2, 0.7)):
        s = helix.sample(t)
        rates = nominal_euler_rate(s.acceleration_mps2, s.jerk_mps3, yaw, G)
        fd = (attitude(t + h, yaw) - attitude(t - h, yaw)) / (2 * h)
        assert rates[:2] == pytest.approx(tuple(fd), rel=1e-6, abs=1e-9)
        assert rates[2] == 0.0
    assert nominal_euler_rate((0, 0, 0), (0, 0, 0), 0.3, G) == (0.0, 0.0, 0.0)


def test_tilt_and_thrust_saturation_are_flagged_and_bounded():
    ctrl = FormationController(law_params(tilt_deg=20.0))
    out = ctrl.step(0.0, (-0.4, 0, 0.09), (0, 0, 0.5), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0))
    assert out.sat_tilt and abs(out.euler_d[1]) == pytest.approx(math.radians(20.0))
    assert out.sat_thrust and out.thrust_n == 0.0  # far above target and climbing: thrust clipped at 0


@pytest.mark.parametrize("variant", [REGULARIZED, PAPER])
def test_breach_is_reported_and_outputs_stay_finite(variant):
    ctrl = FormationController(law_params(variant=variant))
    out = ctrl.step(1.5, (0, 0, 0.2), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0))
    assert out.breach is not None and out.breach.kind == "track" and out.breach.axis == "z"
    assert out.breach.distance == pytest.approx(0.2) and out.breach.t_s == 1.5
    assert out.margin_min == pytest.approx((0.1 - 0.2) / 0.1)
    assert all(math.isfinite(v) for v in (out.thrust_n, *out.euler_d, *out.euler_rate_d))
    pair = ctrl.step(1.6, (0, 0, 0.05), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0),
                     [(7, (0.0, 0.0, -0.06), (0, 0, 0))])
    assert pair.breach.kind == "pair" and pair.breach.neighbour == 7 and pair.breach.axis == "z"


def test_non_finite_input_raises():
    ctrl = FormationController(law_params())
    with pytest.raises(ValueError, match="non-finite"):
        ctrl.step(0.0, (float("nan"), 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0))


def blf(d, omega):
    """½ η² with η = Ω d/(Ω − d) (Eq. 2)."""
    eta = omega * d / (omega - d)
    return 0.5 * eta * eta


def lyapunov_v2(e, e_dot, alpha_minus_vd, edges, om_t, om_p):
    """V2 = Σ_i [V_ie + Σ_j a_ij V_ij] + ½ Σ z² (Eq. 18 and the backstepping term), one axis."""
    v = sum(blf(abs(ei), om_t) for ei in e)
    v += sum(2 * blf(abs(e[i] - e[j]), om_p) for i, j in edges)  # a_ij = a_ji: each edge twice
    z = [e_dot[i] - alpha_minus_vd[i] for i in range(len(e))]
    return v + 0.5 * sum(zi * zi for zi in z)


# Regularized: any errors inside the sets.  Paper: Eq. 17 is singular where A_i crosses 0 with
# e_i ≠ 0 (E5), so its proof only holds on runs where that never happens, e.g. a formation
# already in shape (equal errors, A_i = B_i e_i).
LYAPUNOV_CASES = [
    (REGULARIZED, [0.3, -0.1, 0.1], [-0.2, 0.3, 0.1]),
    (PAPER, [0.3, 0.3, 0.3], [-0.2, -0.2, -0.2]),
]


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("variant, e0, de0", LYAPUNOV_CASES)
def test_lyapunov_v2_non_increasing(axis, variant, e0, de0):
    """Theorem 1 (z through Eq. 16's u1) and Theorem 2 (x, y as double integrators driven by the
    virtual inputs, i.e. attitude tracked exactly): V2 never increases along the closed loop."""
    params = law_params(variant=variant, k=(2.0, 3.0))
    om = params.axes[axis].omega_track_m
    edges = [(0, 1), (0, 2), (1, 2)]
    ctrls = [FormationController(params) for _ in range(3)]
    e = np.array(e0) * om   # errors [m] inside the barriers
    de = np.array(de0) * om

    def accel(e, de):
        out = []
        for i in range(3):
            pos, vel = [0.0] * 3, [0.0] * 3
            pos[axis], vel[axis] = e[i], de[i]
            nbs = []
            for j in range(3):
                if j != i:
                    ej, dej = [0.0] * 3, [0.0] * 3
                    ej[axis], dej[axis] = e[j], de[j]
                    nbs.append((j, ej, dej))
            o = ctrls[i].step(0.0, pos, vel, (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), (0, 0, 0), nbs)
            if axis == 2:   # plant: z̈ = −g + u1/m (level attitude), Eq. 5
                assert not o.sat_thrust  # the theorem is about the unsaturated law
                out.append(o.thrust_n / MASS - G)
            else:           # plant: ẍ = g4 u_v (Eq. 6) = the law's commanded acceleration
                out.append(axis_law(e[i], de[i], 0.0, 0.0, [e[j] for j in range(3) if j != i],
                                    [de[j] for j in range(3) if j != i], params.axes[axis].k_pos,
                                    params.axes[axis].k_vel, om, om, variant).accel)
        return np.array(out)

    def v2(e, de):
        shaping = []
        for i in range(3):
            r = axis_law(e[i], de[i], 0.0, 0.0, [e[j] for j in range(3) if j != i],
                         [de[j] for j in range(3) if j != i], params.axes[axis].k_pos,
                         params.axes[axis].k_vel, om, om, variant)
            shaping.append(r.alpha)  # v_d = 0 so α − v_d = α
        return lyapunov_v2(e, de, shaping, edges, om, om)

    dt = 1e-3
    values = [v2(e, de)]
    for _ in range(3000):  # 3 s, RK4 with the law evaluated at every stage (continuous-time loop)
        k1e, k1v = de, accel(e, de)
        k2e, k2v = de + dt / 2 * k1v, accel(e + dt / 2 * k1e, de + dt / 2 * k1v)
        k3e, k3v = de + dt / 2 * k2v, accel(e + dt / 2 * k2e, de + dt / 2 * k2v)
        k4e, k4v = de + dt * k3v, accel(e + dt * k3e, de + dt * k3v)
        e = e + dt / 6 * (k1e + 2 * k2e + 2 * k3e + k4e)
        de = de + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        values.append(v2(e, de))
    values = np.array(values)
    # Tolerance: RK4 local error, ~1e-12 of V2(0) per step.
    assert np.all(np.diff(values) <= 1e-10 * values[0])
    assert values[-1] < 0.5 * values[0]
    assert np.all(np.abs(e) < om)


def test_attitude_law_lyapunov_v8_non_increasing():
    """Theorem 3: with Eq. 9's plant (η̈ = f₂ + τ/I), V8 = ½η7² + ½‖z8‖² does not increase."""
    inertia = np.array([[0.01152, 0.01152, 0.0218]])
    k7, k8, om = 5.0, 8.0, 1.5
    ref = lambda t: (np.array([[0.2 * math.sin(t), 0.1 * math.cos(2 * t), 0.3 * t]]),
                     np.array([[0.2 * math.cos(t), -0.2 * math.sin(2 * t), 0.3]]),
                     np.array([[-0.2 * math.sin(t), -0.4 * math.cos(2 * t), 0.0]]))
    eta = np.array([[0.5, -0.4, 0.3]])
    rate = np.array([[0.0, 0.5, -0.2]])
    ixx, iyy, izz = inertia[0]
    a = np.array([(iyy - izz) / ixx, (izz - ixx) / iyy, (ixx - iyy) / izz])

    def deriv(t, eta, rate):
        r, dr, ddr = ref(t)
        tau = attitude_torque(eta, rate, r, dr, ddr, inertia, k7, k8, om).torque_nm
        f2 = a * np.array([[rate[0, 1] * rate[0, 2], rate[0, 0] * rate[0, 2], rate[0, 0] * rate[0, 1]]])
        return rate, f2 + tau / inertia

    def v8(t, eta, rate):
        r, dr, _ = ref(t)
        e7 = eta - r
        d = np.linalg.norm(e7)
        inv_b7 = ((om - d) / om) ** 3
        z8 = rate - (dr - k7 * e7 * inv_b7)
        return 0.5 * (om * d / (om - d)) ** 2 + 0.5 * float(np.sum(z8 * z8))

    dt, t = 1e-3, 0.0
    values = [v8(t, eta, rate)]
    for _ in range(3000):
        k1 = deriv(t, eta, rate)
        k2 = deriv(t + dt / 2, eta + dt / 2 * k1[0], rate + dt / 2 * k1[1])
        k3 = deriv(t + dt / 2, eta + dt / 2 * k2[0], rate + dt / 2 * k2[1])
        k4 = deriv(t + dt, eta + dt * k3[0], rate + dt * k3[1])
        eta = eta + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        rate = rate + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        t += dt
        values.append(v8(t, eta, rate))
    values = np.array(values)
    assert np.all(np.diff(values) <= 1e-9 * values[0])
    assert values[-1] < 1e-3 * values[0]


def test_attitude_breach_flagged_and_finite():
    out = attitude_torque(np.array([[1.6, 0.0, 0.0]]), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)),
                          np.zeros((1, 3)), np.array([[0.01, 0.01, 0.02]]), 5.0, 5.0, 1.5)
    assert out.breach[0] and out.margin[0] < 0 and np.all(np.isfinite(out.torque_nm))
    assert out.torque_nm[0, 0] < 0  # pushes the roll back


def test_attitude_yaw_error_is_wrapped():
    # Yaw 179° vs reference −179° is a 2° error, not 358°.
    out = attitude_torque(np.array([[0, 0, math.radians(179)]]), np.zeros((1, 3)),
                          np.array([[0, 0, math.radians(-179)]]), np.zeros((1, 3)), np.zeros((1, 3)),
                          np.array([[0.01, 0.01, 0.02]]), 5.0, 5.0, 1.5)
    assert out.margin[0] == pytest.approx(1 - math.radians(2) / 1.5)
    assert out.torque_nm[0, 2] > 0  # shortest way from 179° to 181°: yaw up


def test_command_filter_tracks_ramp():
    slope, dt, wn, zeta = 0.3, 0.002, 40.0, 0.9
    with_ff = CommandFilter(np.zeros(3), wn, zeta)
    without_ff = CommandFilter(np.zeros(3), wn, zeta)
    for k in range(2001):
        command = np.full(3, slope * k * dt)
        value_ff, rate_ff, acc_ff = with_ff.update(dt, command, slope)
        value, rate, _ = without_ff.update(dt, command, 0.0)
    assert np.allclose(value_ff, command, atol=1e-9)                   # no lag with rate feed-forward
    assert np.allclose(rate_ff, slope) and np.allclose(acc_ff, 0.0, atol=1e-9)
    assert np.allclose(rate, slope, rtol=1e-6)                         # rate estimate converges
    assert np.allclose(value, command - 2 * zeta / wn * slope, atol=1e-9)  # classic lag 2ζ/ω_n


def test_command_filter_respects_rate_and_acceleration_limits():
    f = CommandFilter(np.zeros(2), 80.0, 0.9, max_rate=np.array([2.0, np.inf]), max_acc=np.array([50.0, np.inf]))
    rates, accs = [], []
    for _ in range(500):
        value, rate, acc = f.update(0.002, np.array([1.0, 1.0]))
        rates.append(rate.copy()), accs.append(acc.copy())
    rates, accs = np.array(rates), np.array(accs)
    assert np.max(np.abs(rates[:, 0])) <= 2.0 + 1e-12 and np.max(np.abs(accs[:, 0])) <= 50.0
    assert np.max(np.abs(rates[:, 1])) > 10.0           # the unlimited component is much faster
    assert value[0] == pytest.approx(1.0, abs=1e-3)      # still arrives


def test_command_filter_unwraps_yaw():
    f = CommandFilter(np.array([0.0, 0.0, math.radians(179)]), 40.0, 0.9, angle_axes=[False, False, True])
    value, rate, acc = f.update(0.002, np.array([0.0, 0.0, math.radians(-179)]))
    assert acc[2] == pytest.approx(40.0 ** 2 * math.radians(2))        # a 2° step, not −358°


def test_inner_loop_holds_level_hover_and_follows_setpoint():
    inertia = np.array([[0.01152, 0.01152, 0.0218]] * 2)
    loop = InnerAttitudeLoop(inertia, 20.0, 20.0, 1.5, 40.0, 0.9)
    torque = loop.step(0.002, 0.0, np.zeros((2, 3)), np.zeros((2, 3)))
    assert np.allclose(torque, 0.0)
    loop.set_target(1, [0.1, 0.0, 0.0], [0.0, 0.0, 0.0], 0.0)
    torque = loop.step(0.002, 0.002, np.zeros((2, 3)), np.zeros((2, 3)))
    assert np.allclose(torque[0], 0.0) and torque[1, 0] > 0
    # Close the loop on Eq. 9 (no coupling at these rates): the roll converges to the setpoint.
    eta, rate = np.zeros((2, 3)), np.zeros((2, 3))
    for k in range(1500):
        tau = loop.step(0.002, 0.002 * k, eta, rate)
        rate = rate + 0.002 * tau / inertia
        eta = eta + 0.002 * rate
    assert eta[1, 0] == pytest.approx(0.1, abs=1e-4) and np.allclose(eta[0], 0.0)
    assert loop.margin[1] > 0.99


def test_compensated_law_is_the_regularized_one_near_the_origin():
    # Log and cubic barriers agree to second order at e = 0; with c = 1, no observer and a wide
    # shaping bound the commanded accelerations agree to first order in small errors.
    from blf_companion.control.compensated import log_axis_law
    e, de, nb, nb_d = 2e-4, -1e-4, [1e-4, -3e-4], [2e-4, 0.0]
    cubic = axis_law(e, de, 0.5, 0.1, nb, nb_d, 3.5, 8.0, 0.25, 0.25, REGULARIZED)
    log = log_axis_law(e, de, 0.5, 0.1, nb, nb_d, 3.5, 8.0, 0.25, 0.25, 1.0, 100.0)
    assert log.accel == pytest.approx(cubic.accel, rel=1e-2)
    assert log.alpha == pytest.approx(cubic.alpha, rel=1e-4)
    # ... and they part near a barrier: at 60 % of Ω the cubic law pushes ~10x harder.
    far_c = axis_law(0.15, 0.0, 0.0, 0.0, [], [], 3.5, 8.0, 0.25, 0.25, REGULARIZED)
    far_l = log_axis_law(0.15, 0.0, 0.0, 0.0, [], [], 3.5, 8.0, 0.25, 0.25, 1.0, 0.0)
    assert abs(far_c.A) > 9 * abs(far_l.A)


def reference_step(ctrl, t_s, position_m, velocity_mps, euler_rad, ref_position_m, ref_velocity_mps,
                   ref_acceleration_mps2, ref_jerk_mps3, neighbours=()):
    """FormationController.step (regularized / paper) as it was (commit 86aed59): per-axis lists
    and comprehensions; the fast step must give the same ControlOutput to the bit."""
    p = ctrl.params
    e = [position_m[i] - ref_position_m[i] for i in range(3)]
    e_dot = [velocity_mps[i] - ref_velocity_mps[i] for i in range(3)]
    results = []
    for i in range(3):
        ax = p.axes[i]
        results.append(axis_law(e[i], e_dot[i], ref_velocity_mps[i], ref_acceleration_mps2[i],
                                [nb[1][i] for nb in neighbours], [nb[2][i] for nb in neighbours],
                                ax.k_pos, ax.k_vel, ax.omega_track_m, ax.omega_pair_m, p.variant))
    rx, ry, rz = results
    roll, pitch, yaw = euler_rad[0], euler_rad[1], euler_rad[2]
    m = p.mass_kg
    tilt_factor = max(math.cos(roll) * math.cos(pitch), 0.17)
    u1 = (p.gravity_mps2 + rz.accel) * m / tilt_factor
    sat_thrust = not (0.0 <= u1 <= p.max_thrust_n)
    u1 = min(max(u1, 0.0), p.max_thrust_n)
    inv_g4 = m / max(u1, 0.1 * m * p.gravity_mps2)
    roll_d, pitch_d, sat_tilt = desired_roll_pitch(rx.accel * inv_g4, ry.accel * inv_g4, yaw,
                                                   math.sin(p.tilt_max_rad))
    breach = None
    if rx.breached or ry.breached or rz.breached:
        breach = ctrl._first_breach(t_s, e, neighbours)
    return ControlOutput(u1, u1 / p.max_thrust_n, (roll_d, pitch_d, p.yaw_rad),
                         nominal_euler_rate(ref_acceleration_mps2, ref_jerk_mps3, p.yaw_rad, p.gravity_mps2),
                         tuple(e), tuple(e_dot), (rx.B, ry.B, rz.B), (rx.A, ry.A, rz.A),
                         (rx.alpha, ry.alpha, rz.alpha), min(rx.margin, ry.margin, rz.margin), sat_tilt,
                         sat_thrust, breach)


@pytest.mark.parametrize("variant", [REGULARIZED, PAPER])
def test_step_matches_the_plain_reference_bit_for_bit(variant):
    """Off the symmetric start (every error, rate and neighbour different), 0-3 neighbours, up to
    and past the barriers (breaches, tilt and thrust clipping), a moving reference and yaw."""
    rng = np.random.default_rng(7)
    breaches = clipped = 0
    for _ in range(400):
        ctrl = FormationController(law_params(variant=variant, k=tuple(rng.uniform(0.5, 6.0, 2)),
                                              tilt_deg=float(rng.uniform(10.0, 45.0))))
        ref = tuple(tuple(rng.normal(0.0, s, 3)) for s in (3.0, 1.0, 0.5, 0.2))
        e = rng.normal(0.0, 0.12, 3)
        position = tuple(ref[0] + e)
        velocity = tuple(np.array(ref[1]) + rng.normal(0.0, 0.3, 3))
        euler = (*rng.normal(0.0, 0.2, 2), float(rng.uniform(-math.pi, math.pi)))
        neighbours = [(j, tuple(e + rng.normal(0.0, 0.1, 3)), tuple(rng.normal(0.0, 0.3, 3)))
                      for j in range(int(rng.integers(0, 4)))]
        args = (float(rng.uniform(0.0, 30.0)), position, velocity, euler, *ref, neighbours)
        got = ctrl.step(*args)
        assert got == reference_step(ctrl, *args)
        breaches += got.breach is not None
        clipped += got.sat_tilt or got.sat_thrust
    assert breaches > 20 and clipped > 20
