"""sim_plant.dynamics against closed-form physics (expectations derived by hand, not from the code).

Frames: ENU world / FLU body, ZYX Euler angles; Eq. numbers refer to the paper.
"""

import math

import numpy as np
import pytest

from sim_plant.dynamics import (FleetParams, FleetState, QuadcopterFleet, SensorNoise, WindModel,
                                coupling_coefficients)

G = 9.81
MASS = 1.47                                  # paper, Sec. 4
PAPER_INERTIA = (0.01152, 0.01152, 0.0218)   # paper, Sec. 4: Ixx = Iyy, Izz
ASYM_INERTIA = (0.01, 0.02, 0.03)            # a1 = -1, a3 = +1, a5 = -1/3 (E2)
DT = 1e-3


def uniform_params(n, *, inertia=PAPER_INERTIA, max_thrust=40.0, max_torque=(10.0, 10.0, 10.0),
                   **scalars):
    return FleetParams.uniform(n, mass_kg=MASS, inertia_kgm2=inertia, max_thrust_n=max_thrust,
                               max_torque_nm=max_torque, **scalars)


def state(position, velocity=None, euler=None, euler_rate=None):
    position = np.array(position, dtype=float).reshape(-1, 3)

    def field(value):
        return np.zeros_like(position) if value is None else np.array(value, float).reshape(-1, 3)

    return FleetState(position, field(velocity), field(euler), field(euler_rate))


def run(fleet, seconds, thrust, torque=None):
    """Constant inputs for `seconds` (a whole number of DT steps)."""
    torque = np.zeros((fleet.n_vehicles, 3)) if torque is None else torque
    for _ in range(round(seconds / DT)):
        fleet.step(DT, thrust, torque)


# ---- translational dynamics (Eq. 4) ------------------------------------------------------------

def test_free_fall_follows_z0_plus_v0t_minus_half_g_t_squared():
    p0 = np.array([[0.0, 0.0, 10.0], [1.0, -2.0, 50.0]])
    v0 = np.array([[0.0, 0.0, 2.0], [3.0, -1.0, -4.0]])
    tilt = [[0.0, 0.0, 0.0], [0.3, -0.2, 1.0]]          # irrelevant with zero thrust
    fleet = QuadcopterFleet(uniform_params(2), state(p0, v0, tilt))
    t = 1.5
    run(fleet, t, np.zeros(2))
    expected_p = p0 + v0 * t - np.array([0, 0, G * t * t / 2])
    expected_v = v0 - np.array([0, 0, G * t])
    np.testing.assert_allclose(fleet.state.position, expected_p, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fleet.state.velocity, expected_v, rtol=1e-9, atol=1e-12)
    assert fleet.time() == t


def test_hover_at_weight_stays_put_at_any_yaw():
    yaws = np.array([0.0, math.pi / 2, math.pi, -2.0])
    p0 = np.array([[0.0, 0.0, 1.0], [5.0, 0.0, 2.0], [0.0, 5.0, 3.0], [-1.0, -1.0, 4.0]])
    fleet = QuadcopterFleet(uniform_params(4), FleetState.at_rest(p0, yaws))
    run(fleet, 2.0, np.full(4, MASS * G))
    np.testing.assert_allclose(fleet.state.position, p0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fleet.state.velocity, 0.0, atol=1e-12)
    np.testing.assert_allclose(fleet.state.euler[:, 2], yaws, rtol=0, atol=0)


ANGLE = 0.1
TILT_CASES = {
    # name: (roll, pitch, yaw, expected horizontal acceleration [m/s²; ENU])
    "pitch at yaw 0 accelerates +x": (0.0, ANGLE, 0.0, (G * math.tan(ANGLE), 0.0)),
    "roll at yaw 0 accelerates -y": (ANGLE, 0.0, 0.0, (0.0, -G * math.tan(ANGLE))),
    "pitch at yaw 90 accelerates +y": (0.0, ANGLE, math.pi / 2, (0.0, G * math.tan(ANGLE))),
    "roll at yaw 90 accelerates +x (E1)": (ANGLE, 0.0, math.pi / 2, (G * math.tan(ANGLE), 0.0)),
}


@pytest.mark.parametrize("roll, pitch, yaw, horizontal_acc", TILT_CASES.values(), ids=TILT_CASES)
def test_constant_tilt_with_level_thrust_accelerates_at_g_tan_tilt(roll, pitch, yaw, horizontal_acc):
    euler0 = [roll, pitch, yaw]
    fleet = QuadcopterFleet(uniform_params(1), state([0, 0, 5], euler=euler0))
    thrust = MASS * G / (math.cos(roll) * math.cos(pitch))     # vertical component = weight
    t = 1.0
    run(fleet, t, np.array([thrust]))
    acc = np.array([horizontal_acc[0], horizontal_acc[1], 0.0])
    np.testing.assert_allclose(fleet.state.position[0], [0, 0, 5] + acc * t * t / 2, atol=1e-9)
    np.testing.assert_allclose(fleet.state.velocity[0], acc * t, atol=1e-9)
    np.testing.assert_allclose(fleet.state.euler[0], euler0, atol=0)


def rotation_zyx(roll, pitch, yaw):
    """R = Rz(yaw) Ry(pitch) Rx(roll), built from the elementary rotations."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def test_thrust_acts_along_body_z_of_rz_ry_rx_for_any_attitude():
    rng = np.random.default_rng(7)
    n = 6
    euler0 = rng.uniform(-0.8, 0.8, (n, 3)) * [1, 1, 4]
    thrust = rng.uniform(5.0, 30.0, n)
    fleet = QuadcopterFleet(uniform_params(n), state(np.zeros((n, 3)), euler=euler0))
    t = 0.5
    run(fleet, t, thrust)
    for i in range(n):
        acc = thrust[i] / MASS * rotation_zyx(*euler0[i]) @ [0, 0, 1] - [0, 0, G]
        np.testing.assert_allclose(fleet.state.position[i], acc * t * t / 2, rtol=1e-9, atol=1e-12)


# ---- rotational dynamics (Eq. 3 with E2) -------------------------------------------------------

def test_constant_torque_gives_angle_acceleration_torque_over_inertia():
    torques = np.diag([0.02, -0.03, 0.05])      # vehicle i: torque about body axis i only
    fleet = QuadcopterFleet(uniform_params(3, inertia=ASYM_INERTIA), state(np.zeros((3, 3))))
    t = 0.5
    run(fleet, t, np.zeros(3), torques)
    angular_acc = torques / np.array(ASYM_INERTIA)          # u2/Ixx, u3/Iyy, u4/Izz
    np.testing.assert_allclose(fleet.state.euler_rate, angular_acc * t, rtol=1e-12, atol=0)
    np.testing.assert_allclose(fleet.state.euler, angular_acc * t * t / 2, rtol=1e-12, atol=0)


def test_e2_coupling_coefficients():
    # Ixx, Iyy, Izz = 0.01, 0.02, 0.03: a1 = (Iyy-Izz)/Ixx = -1, a3 = (Izz-Ixx)/Iyy = 1,
    # a5 = (Ixx-Iyy)/Izz = -1/3 (the paper's misprint (Izz-Ixx)/Iyy would give +1).
    np.testing.assert_allclose(coupling_coefficients(ASYM_INERTIA), [-1.0, 1.0, -1.0 / 3.0],
                               rtol=1e-15)


COUPLING_CASES = {
    # initial euler rates with one zero component, the axis whose rate then starts changing,
    # and its hand-computed initial angular acceleration a * (product of the other two rates)
    "yaw: a5 * roll' * pitch'": ((1.0, 2.0, 0.0), 2, (-1.0 / 3.0) * 1.0 * 2.0),
    "roll: a1 * pitch' * yaw'": ((0.0, 2.0, 3.0), 0, (-1.0) * 2.0 * 3.0),
    "pitch: a3 * roll' * yaw'": ((1.5, 0.0, -2.0), 1, (1.0) * 1.5 * -2.0),
}


@pytest.mark.parametrize("rates0, axis, angular_acc", COUPLING_CASES.values(), ids=COUPLING_CASES)
def test_gyroscopic_coupling_sign_and_magnitude(rates0, axis, angular_acc):
    # Yaw case: psi'(dt) = psi''(0) dt + psi'''(0) dt^2/2 + O(dt^3), psi'' = a5 phi' theta',
    # psi''' = a5 (phi'' theta' + phi' theta''); psi'(0) = 0 makes phi'' = a1 theta' psi' and
    # theta'' = a3 phi' psi' zero at t=0, so psi'(dt) = a5 phi' theta' dt (1 + O(dt^2)).
    # Same argument for the other two axes.
    fleet = QuadcopterFleet(uniform_params(1, inertia=ASYM_INERTIA),
                            state([0, 0, 0], euler_rate=rates0))
    small_dt = 1e-3
    fleet.step(small_dt, np.zeros(1), np.zeros((1, 3)))
    assert fleet.state.euler_rate[0, axis] == pytest.approx(angular_acc * small_dt, rel=1e-5)


def test_torque_free_rotation_conserves_energy_and_angular_momentum():
    # With zero torque Eq. 3 (with E2) are Euler's rigid-body equations: T = ½ΣIω² and |Iω| are
    # invariants: dT/dt = pqr[(Iyy-Izz) + (Izz-Ixx) + Izz*a5], zero only for a5 = (Ixx-Iyy)/Izz.
    inertia = np.array(ASYM_INERTIA)
    rates0 = np.array([1.0, -2.0, 3.0])
    fleet = QuadcopterFleet(uniform_params(1, inertia=inertia), state([0, 0, 0], euler_rate=rates0))
    run(fleet, 2.0, np.zeros(1))
    rates = fleet.state.euler_rate[0]
    assert not np.allclose(rates, rates0, atol=0.1)             # it did tumble
    assert np.sum(inertia * rates**2) == pytest.approx(np.sum(inertia * rates0**2), rel=1e-8)
    assert np.sum((inertia * rates)**2) == pytest.approx(np.sum((inertia * rates0)**2), rel=1e-8)


def test_symmetric_vehicle_yaw_rate_unaffected_by_roll_pitch_rates():
    # Ixx = Iyy (paper's vehicle): a5 = 0 under E2, so ψ'' = 0 for any roll/pitch rates.
    fleet = QuadcopterFleet(uniform_params(1), state([0, 0, 0], euler_rate=[2.0, 3.0, 0.5]))
    run(fleet, 0.5, np.zeros(1))
    assert fleet.state.euler_rate[0, 2] == pytest.approx(0.5, abs=1e-12)


# ---- saturation ---------------------------------------------------------------------------------

def test_thrust_and_torque_clipping_is_applied_and_counted_separately():
    max_thrust, max_torque = 20.0, np.array([0.1, 0.1, 0.05])
    params = uniform_params(3, inertia=ASYM_INERTIA, max_thrust=max_thrust, max_torque=max_torque)
    fleet = QuadcopterFleet(params, state(np.zeros((3, 3))))
    thrust = np.array([2 * max_thrust, -5.0, MASS * G])      # too high, negative, fine
    torque = np.array([[0, 0, 0.01],                           # fine
                       [-2 * max_torque[0], 0, 0],             # roll too low (no thrust: no tilt effect)
                       [0, 0, 3 * max_torque[2]]])             # yaw too high (yaw keeps thrust vertical)
    steps, t = 50, 50 * DT
    for _ in range(steps):
        fleet.step(DT, thrust, torque)
    np.testing.assert_array_equal(fleet.thrust_clip_count, [steps, steps, 0])
    np.testing.assert_array_equal(fleet.torque_clip_count, [0, steps, steps])
    z_acc = np.array([max_thrust / MASS - G, -G, 0.0])
    np.testing.assert_allclose(fleet.state.position[:, 2], z_acc * t * t / 2, rtol=1e-9, atol=1e-13)
    expected_rate = np.array([[0, 0, 0.01 / ASYM_INERTIA[2]],
                              [-max_torque[0] / ASYM_INERTIA[0], 0, 0],
                              [0, 0, max_torque[2] / ASYM_INERTIA[2]]]) * t
    np.testing.assert_allclose(fleet.state.euler_rate, expected_rate, rtol=1e-12, atol=0)

# ---- ground contact -----------------------------------------------------------------------------

GROUND_Z = 2.0


def test_falling_vehicle_stops_on_ground_and_stays():
    height = 1.0
    x_speed = 1.0
    fleet = QuadcopterFleet(uniform_params(1, ground_z_m=GROUND_Z),
                            state([0, 0, GROUND_Z + height], [x_speed, 0, 0], [0.2, -0.1, 0.7]))
    assert not fleet.on_ground[0]
    t_contact = math.sqrt(2 * height / G)
    for k in range(1, round(t_contact / DT)):                 # strictly before contact
        fleet.step(DT, np.zeros(1), np.zeros((1, 3)))
        assert not fleet.on_ground[0]
        assert fleet.state.position[0, 2] == pytest.approx(GROUND_Z + height - G * (k * DT)**2 / 2,
                                                           rel=1e-9)
    for _ in range(10):                                        # contact within a few steps
        fleet.step(DT, np.zeros(1), np.zeros((1, 3)))
        if fleet.on_ground[0]:
            break
    assert fleet.on_ground[0]
    assert t_contact <= fleet.time() <= t_contact + DT
    assert fleet.state.position[0, 2] == GROUND_Z
    assert fleet.state.velocity[0, 2] == 0.0                   # downward velocity removed
    run(fleet, 0.5, np.zeros(1))
    landed = fleet.state
    assert fleet.on_ground[0]
    assert landed.position[0, 2] == GROUND_Z
    assert landed.position[0, 0] == pytest.approx(x_speed * t_contact, abs=2 * DT)   # no sliding
    np.testing.assert_array_equal(landed.velocity[0], 0.0)
    np.testing.assert_array_equal(landed.euler[0], [0.0, 0.0, 0.7])           # level, yaw kept
    np.testing.assert_array_equal(landed.euler_rate[0], 0.0)
    # below-weight thrust and a torque: still no motion at all
    run(fleet, 1.0, np.array([0.9 * MASS * G]), np.array([[0.01, 0.02, 0.03]]))
    np.testing.assert_array_equal(fleet.state.position, landed.position)
    np.testing.assert_array_equal(fleet.state.euler, landed.euler)
    assert fleet.on_ground[0]


def test_thrust_above_weight_lifts_off_and_weight_alone_does_not():
    fleet = QuadcopterFleet(uniform_params(2, ground_z_m=GROUND_Z),
                            FleetState.at_rest([[0, 0, GROUND_Z], [3, 0, GROUND_Z]]))
    assert fleet.on_ground.all()
    t = 0.5
    run(fleet, t, np.array([1.2 * MASS * G, MASS * G]))
    np.testing.assert_array_equal(fleet.on_ground, [False, True])
    z = fleet.state.position[:, 2]
    assert z[0] == pytest.approx(GROUND_Z + 0.2 * G * t * t / 2, rel=1e-9)
    assert z[1] == GROUND_Z


def test_initial_state_below_ground_is_rejected():
    with pytest.raises(ValueError, match="below the ground"):
        QuadcopterFleet(uniform_params(1, ground_z_m=GROUND_Z), state([0, 0, GROUND_Z - 0.1]))


# ---- frozen vehicles ----------------------------------------------------------------------------

def test_frozen_vehicle_holds_state_until_released():
    p0 = np.array([[0.0, 0.0, 5.0], [10.0, 0.0, 5.0]])
    v0 = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    fleet = QuadcopterFleet(uniform_params(2, max_thrust=20.0), state(p0, v0, [[0, 0.1, 0]] * 2))
    fleet.frozen = np.array([True, False])
    t = 0.1
    run(fleet, t, np.array([100.0, 0.0]), np.array([[1.0, 1.0, 1.0], [0, 0, 0]]))
    held = fleet.state
    np.testing.assert_array_equal(held.position[0], p0[0])
    np.testing.assert_array_equal(held.velocity[0], v0[0])
    np.testing.assert_array_equal(held.euler[0], [0, 0.1, 0])
    np.testing.assert_array_equal(held.euler_rate[0], 0.0)
    assert fleet.time() == pytest.approx(t, abs=1e-12)
    free_fall = np.array([t, 0, -G * t * t / 2])
    np.testing.assert_allclose(held.position[1], p0[1] + free_fall, rtol=1e-9)
    np.testing.assert_array_equal(fleet.thrust_clip_count, [0, 0])   # frozen: inputs not applied
    fleet.frozen = np.array([False, False])
    run(fleet, t, np.zeros(2))
    np.testing.assert_allclose(fleet.state.position[0], p0[0] + free_fall, rtol=1e-9)


def test_frozen_mask_must_match_fleet():
    fleet = QuadcopterFleet(uniform_params(2), state(np.zeros((2, 3))))
    with pytest.raises(ValueError):
        fleet.frozen = np.array([True])
    with pytest.raises(ValueError):
        fleet.frozen = np.array([1, 0])


# ---- sensor noise and wind ----------------------------------------------------------------------

NOISE = SensorNoise(position_std_m=0.1, velocity_std_mps=0.2, attitude_std_rad=0.03,
                    rate_std_rad_s=0.05)


def noisy_fleet(seed, n=3):
    return QuadcopterFleet(uniform_params(n), state(np.arange(3 * n).reshape(n, 3)), seed=seed,
                           sensor_noise=NOISE)


def test_measure_without_noise_is_the_true_state():
    fleet = QuadcopterFleet(uniform_params(2), state([[1, 2, 3], [4, 5, 6]], euler=[[0.1] * 3] * 2))
    measured, true = fleet.measure(), fleet.state
    for name in ("position", "velocity", "euler", "euler_rate"):
        np.testing.assert_array_equal(getattr(measured, name), getattr(true, name))


def test_sensor_noise_is_seeded_reproducible_and_seed_dependent():
    a, b, c = noisy_fleet(5), noisy_fleet(5), noisy_fleet(6)
    for _ in range(3):
        ma, mb, mc = a.measure(), b.measure(), c.measure()
        np.testing.assert_array_equal(ma.position, mb.position)
        np.testing.assert_array_equal(ma.euler_rate, mb.euler_rate)
        assert not np.allclose(ma.position, mc.position)
    np.testing.assert_array_equal(a.state.position, np.arange(9).reshape(3, 3))  # truth untouched


def test_sensor_noise_has_the_configured_standard_deviations():
    n, draws = 200, 10
    fleet = noisy_fleet(11, n)
    true = fleet.state
    expected = {"position": NOISE.position_std_m, "velocity": NOISE.velocity_std_mps,
                "euler": NOISE.attitude_std_rad, "euler_rate": NOISE.rate_std_rad_s}
    samples = [fleet.measure() for _ in range(draws)]
    for name, std in expected.items():
        errors = np.stack([getattr(s, name) - getattr(true, name) for s in samples])
        # 6000 samples: std estimate has ~0.9% standard error, mean ~std/77
        assert errors.std() == pytest.approx(std, rel=0.05)
        assert abs(errors.mean()) < 5 * std / math.sqrt(errors.size)


def test_mean_wind_through_drag_matches_first_order_closed_form():
    drag = 0.5
    wind = np.array([2.0, -1.0, 0.0])
    fleet = QuadcopterFleet(uniform_params(1, drag_n_s_per_m=drag), state([0, 0, 3]),
                            wind=WindModel(tuple(wind), gust_std_mps=0.0, gust_tau_s=1.0))
    t = 2.0
    run(fleet, t, np.array([MASS * G]))
    rate = drag / MASS       # m v' = -c (v - w)  =>  v = w (1 - exp(-c t / m))
    expected_v = wind * (1 - math.exp(-rate * t))
    expected_p = [0, 0, 3] + wind * (t - (1 - math.exp(-rate * t)) / rate)
    np.testing.assert_allclose(fleet.state.velocity[0], expected_v, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fleet.state.position[0], expected_p, rtol=1e-9, atol=1e-12)


def gusty_fleet(seed, n=3, sensor_noise=None, gust_std=0.8, tau=0.2):
    return QuadcopterFleet(uniform_params(n, drag_n_s_per_m=0.3), state(np.zeros((n, 3)) + 5.0),
                           seed=seed, wind=WindModel((1.0, 0.0, 0.0), gust_std, tau),
                           sensor_noise=sensor_noise)


def test_gusts_are_seeded_reproducible_and_seed_dependent():
    a, b, c = gusty_fleet(1), gusty_fleet(1, sensor_noise=NOISE), gusty_fleet(2)
    for fleet in (a, b, c):
        for _ in range(100):
            fleet.step(DT, np.full(3, MASS * G), np.zeros((3, 3)))
            fleet.measure()
    # same seed: same wind and flight, whether or not sensor noise also draws numbers
    np.testing.assert_array_equal(a.wind_mps, b.wind_mps)
    np.testing.assert_array_equal(a.state.position, b.state.position)
    assert not np.allclose(a.state.position, c.state.position, rtol=0, atol=1e-9)
    assert np.abs(a.state.velocity).max() > 1e-3                      # the wind did act


def test_gusts_have_stationary_std_and_exponential_correlation():
    n, gust_std, tau = 500, 0.8, 0.2
    fleet = gusty_fleet(3, n=n, gust_std=gust_std, tau=tau)
    mean = np.array([1.0, 0.0, 0.0])
    gust0 = fleet.wind_mps - mean
    run(fleet, tau, np.full(n, MASS * G))
    gust1 = fleet.wind_mps - mean
    # 1500 samples each: std standard error ~1.8%, correlation standard error ~0.022
    assert gust0.std() == pytest.approx(gust_std, rel=0.08)
    assert gust1.std() == pytest.approx(gust_std, rel=0.08)
    correlation = np.corrcoef(gust0.ravel(), gust1.ravel())[0, 1]
    assert correlation == pytest.approx(math.exp(-1.0), abs=0.08)


def test_wind_without_drag_is_rejected():
    with pytest.raises(ValueError, match="drag"):
        QuadcopterFleet(uniform_params(1), state([0, 0, 1]), wind=WindModel((1.0, 0.0, 0.0)))


# ---- vectorisation ------------------------------------------------------------------------------

def test_fleet_of_different_vehicles_equals_separate_single_vehicle_fleets():
    n = 4
    rng = np.random.default_rng(42)
    params = FleetParams(mass_kg=[1.0, 1.47, 2.0, 0.5],
                         inertia_kgm2=[[0.01, 0.02, 0.03], PAPER_INERTIA, [0.02, 0.02, 0.04],
                                       [0.005, 0.006, 0.01]],
                         max_thrust_n=[15.0, 30.0, 40.0, 8.0],
                         max_torque_nm=[[0.1, 0.1, 0.05], [1, 1, 1], [0.2, 0.2, 0.1],
                                        [0.02, 0.02, 0.01]],
                         ground_z_m=0.0, drag_n_s_per_m=0.2)
    start = state([[0, 0, 1.0], [1, 0, 2.0], [2, 0, 0.3], [3, 0, 4.0]],
                  rng.normal(0, 1, (n, 3)), rng.normal(0, 0.2, (n, 3)), rng.normal(0, 0.5, (n, 3)))
    hover = params.mass_kg * G
    inputs = [(hover * rng.uniform(0.0, 1.6, n), rng.normal(0, 0.05, (n, 3))) for _ in range(300)]

    fleet = QuadcopterFleet(params, start)
    singles = [QuadcopterFleet(FleetParams(params.mass_kg[i:i + 1], params.inertia_kgm2[i:i + 1],
                                           params.max_thrust_n[i:i + 1],
                                           params.max_torque_nm[i:i + 1], ground_z_m=0.0,
                                           drag_n_s_per_m=0.2),
                               FleetState(start.position[i:i + 1], start.velocity[i:i + 1],
                                          start.euler[i:i + 1], start.euler_rate[i:i + 1]))
               for i in range(n)]
    for thrust, torque in inputs:
        fleet.step(DT, thrust, torque)
        for i, single in enumerate(singles):
            single.step(DT, thrust[i:i + 1], torque[i:i + 1])

    assert fleet.thrust_clip_count.sum() > 0 and fleet.torque_clip_count.sum() > 0
    for i, single in enumerate(singles):
        for name in ("position", "velocity", "euler", "euler_rate"):
            np.testing.assert_allclose(getattr(fleet.state, name)[i], getattr(single.state, name)[0],
                                       rtol=1e-12, atol=1e-12)
        assert fleet.thrust_clip_count[i] == single.thrust_clip_count[0]
        assert fleet.torque_clip_count[i] == single.torque_clip_count[0]
        assert fleet.on_ground[i] == single.on_ground[0]


# ---- interface contracts ------------------------------------------------------------------------

def test_state_is_a_copy_and_time_counts_steps_exactly():
    fleet = QuadcopterFleet(uniform_params(1), state([0, 0, 1]))
    snapshot = fleet.state
    snapshot.position[:] = 99.0
    assert fleet.state.position[0, 2] == 1.0
    copied = snapshot.copy()
    copied.velocity[:] = 5.0
    assert snapshot.velocity[0, 0] == 0.0
    run(fleet, 1.0, np.array([MASS * G]))
    assert fleet.time() == 1.0
    fleet.shutdown()


@pytest.mark.parametrize("dt, thrust, torque", [
    (DT, np.zeros(1), np.zeros(3)),                         # torque not (N,3)
    (DT, np.zeros(2), np.zeros((1, 3))),                    # thrust not (N,)
    (DT, np.array([math.nan]), np.zeros((1, 3))),           # NaN thrust
    (DT, np.zeros(1), np.array([[0.0, math.inf, 0.0]])),    # infinite torque
    (0.0, np.zeros(1), np.zeros((1, 3))),                   # zero dt
    (-DT, np.zeros(1), np.zeros((1, 3))),                   # negative dt
    (math.nan, np.zeros(1), np.zeros((1, 3))),              # NaN dt
])
def test_step_rejects_bad_inputs(dt, thrust, torque):
    fleet = QuadcopterFleet(uniform_params(1), state([0, 0, 1]))
    with pytest.raises(ValueError):
        fleet.step(dt, thrust, torque)


@pytest.mark.parametrize("override", [{"mass_kg": [0.0]}, {"inertia_kgm2": [[0.01, 0.01]]},
                                      {"max_thrust_n": [-1.0]}, {"max_torque_nm": [[1, 1, math.nan]]}])
def test_params_reject_invalid_values(override):
    values = {"mass_kg": [1.0], "inertia_kgm2": [PAPER_INERTIA], "max_thrust_n": [20.0],
              "max_torque_nm": [[1.0, 1.0, 1.0]]}
    with pytest.raises(ValueError):
        FleetParams(**{**values, **override})
