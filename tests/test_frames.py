"""ENU/FLU <-> NED/FRD conversions (DESIGN.md §2: hover at yaw 0, 90°, 180°; pitch north; roll east)."""
import math

import numpy as np
import pytest

from blf_companion import frames


def quat_rotate(q, v):
    """Rotate vector v by unit quaternion q = (w, x, y, z) via q v q* (independent of frames.py)."""
    w, x, y, z = q
    qv = np.array([x, y, z])
    t = 2.0 * np.cross(qv, v)
    return v + w * t + np.cross(qv, t)


def thrust_accel_ned(q_ned_frd, specific_thrust):
    """Acceleration [m/s²; NED] from thrust along body −z (FRD) plus gravity (+z down)."""
    return quat_rotate(q_ned_frd, np.array([0.0, 0.0, -specific_thrust])) + np.array([0, 0, 9.81])


@pytest.mark.parametrize("yaw_enu_deg, yaw_ned_deg", [(0, 90), (90, 0), (180, -90), (-90, 180)])
def test_hover_quaternion_at_yaw(yaw_enu_deg, yaw_ned_deg):
    q = frames.euler_enu_flu_to_quat_ned_frd([0.0, 0.0, math.radians(yaw_enu_deg)])
    half = math.radians(yaw_ned_deg) / 2
    expected = np.array([math.cos(half), 0.0, 0.0, math.sin(half)])
    assert np.allclose(q, expected, atol=1e-12) or np.allclose(q, -expected, atol=1e-12)
    # Level hover: hover thrust cancels gravity exactly, whatever the yaw.
    assert np.allclose(thrust_accel_ned(q, 9.81), 0.0, atol=1e-12)
    # Body forward axis points where the ENU yaw says (east at 0°, north at 90°).
    forward_ned = quat_rotate(q, np.array([1.0, 0.0, 0.0]))
    expected_ned = frames.enu_to_ned([math.cos(math.radians(yaw_enu_deg)), math.sin(math.radians(yaw_enu_deg)), 0])
    assert np.allclose(forward_ned, expected_ned, atol=1e-12)


def test_pitch_nose_down_accelerates_north():
    # Facing north (ENU yaw 90°, NED yaw 0), the paper's positive pitch tilts thrust forward.
    theta = math.radians(10)
    q = frames.euler_enu_flu_to_quat_ned_frd([0.0, theta, math.pi / 2])
    euler_ned = frames.euler_enu_flu_to_euler_ned_frd([0.0, theta, math.pi / 2])
    assert euler_ned[1] == pytest.approx(-theta)          # FRD: nose down is negative pitch
    acc = thrust_accel_ned(q, 9.81 / math.cos(theta))
    assert acc[0] == pytest.approx(9.81 * math.tan(theta))  # north
    assert abs(acc[1]) < 1e-12 and abs(acc[2]) < 1e-12


def test_roll_right_accelerates_east():
    # NED yaw 0 (facing north), roll +10° (right wing down) must accelerate east.
    phi = math.radians(10)
    euler_enu = frames.euler_ned_frd_to_euler_enu_flu([phi, 0.0, 0.0])
    q = frames.euler_enu_flu_to_quat_ned_frd(euler_enu)
    acc = thrust_accel_ned(q, 9.81 / math.cos(phi))
    assert acc[1] == pytest.approx(9.81 * math.tan(phi))
    assert abs(acc[0]) < 1e-12
    # The paper's Eq. 4 in ENU gives the same: ẍ (east) = g tanφ... at ψ = 90°: sinψ sinφ term.
    r, p, y = euler_enu
    ax_enu = (9.81 / math.cos(phi)) * (math.cos(y) * math.sin(p) * math.cos(r) + math.sin(y) * math.sin(r))
    assert ax_enu == pytest.approx(9.81 * math.tan(phi))


def test_vectors_and_body_maps_are_involutions():
    v = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, -6.0]])
    assert np.allclose(frames.enu_to_ned(v), [[2, 1, -3], [5, -4, 6]])
    assert np.allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    assert np.allclose(frames.flu_to_frd(v), [[1, -2, -3], [-4, -5, 6]])
    assert np.allclose(frames.frd_to_flu(frames.flu_to_frd(v)), v)


def test_quaternion_round_trip_and_matrix_agree():
    rng = np.random.default_rng(3)
    euler = np.column_stack([rng.uniform(-1.2, 1.2, 50), rng.uniform(-1.2, 1.2, 50), rng.uniform(-3.1, 3.1, 50)])
    q = frames.euler_enu_flu_to_quat_ned_frd(euler)
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0)
    back = frames.quat_ned_frd_to_euler_enu_flu(q)
    assert np.allclose(frames.wrap_angle(back - euler), 0.0, atol=1e-9)
    # R_ned_frd = P R_enu_flu F, checked against quaternion rotation of each basis vector.
    r_enu = frames.euler_zyx_to_matrix(euler)
    p = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])
    f = np.diag([1.0, -1.0, -1.0])
    for k in range(5):
        r_ned = p @ r_enu[k] @ f
        for basis in np.eye(3):
            assert np.allclose(quat_rotate(q[k], basis), r_ned @ basis, atol=1e-12)
    assert np.allclose(frames.matrix_to_euler_zyx(r_enu), euler, atol=1e-9)


def test_euler_rate_body_rate_round_trip():
    rng = np.random.default_rng(4)
    euler = rng.uniform(-0.8, 0.8, (20, 3))
    rates = rng.uniform(-2, 2, (20, 3))
    body = frames.euler_rates_to_body_rates(euler, rates)
    assert np.allclose(frames.body_rates_to_euler_rates(euler, body), rates)
    # At level attitude Euler rates are body rates.
    assert np.allclose(frames.euler_rates_to_body_rates(np.zeros(3), [0.1, 0.2, 0.3]), [0.1, 0.2, 0.3])
    # Body rates from the derivative of R: skew(ω) = Rᵀ Ṙ (finite difference).
    h = 1e-6
    e, de = euler[0], rates[0]
    rdot = (frames.euler_zyx_to_matrix(e + h * de) - frames.euler_zyx_to_matrix(e - h * de)) / (2 * h)
    skew = frames.euler_zyx_to_matrix(e).T @ rdot
    assert np.allclose([skew[2, 1], skew[0, 2], skew[1, 0]], body[0], atol=1e-6)


def test_one_vehicle_tuple_paths_match_the_array_functions():
    rng = np.random.default_rng(7)
    eulers = np.vstack([rng.uniform([-1.5, -1.5, -math.pi], [1.5, 1.5, math.pi], (200, 3)),
                        [[0, 0, math.pi], [0, 0, -math.pi], [0, 0, math.pi / 2], [0.3, -0.2, -math.pi / 2]]])
    for e, rate, v in zip(eulers, rng.normal(size=(len(eulers), 3)), rng.normal(size=(len(eulers), 3))):
        e3, rate3, v3 = tuple(e), tuple(rate), tuple(v)
        assert np.allclose(frames.ned_to_enu_tuple(v3), frames.ned_to_enu(v), atol=0)
        assert np.allclose(frames.flu_to_frd_tuple(v3), frames.flu_to_frd(v), atol=0)
        assert np.allclose(frames.euler_ned_frd_to_euler_enu_flu_tuple(e3),
                           frames.euler_ned_frd_to_euler_enu_flu(e), atol=1e-15)
        q = frames.euler_enu_flu_to_quat_ned_frd(e)
        assert np.allclose(frames.euler_enu_flu_to_quat_ned_frd_tuple(e3), q, atol=1e-15)
        assert np.allclose(frames.quat_ned_frd_to_euler_enu_flu_tuple(tuple(2.0 * q)),
                           frames.quat_ned_frd_to_euler_enu_flu(2.0 * q), atol=1e-12)
        assert np.allclose(frames.euler_rates_to_body_rates_tuple(e3, rate3),
                           frames.euler_rates_to_body_rates(e, rate), atol=1e-15)
        assert all(type(x) is float for x in frames.euler_enu_flu_to_quat_ned_frd_tuple(e3))
