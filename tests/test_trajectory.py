"""Reference trajectories: analytic derivatives, closed forms (paper Eq. 34), waypoint time law."""

import numpy as np
import pytest

from blf_companion.trajectory import (
    Helix,
    Hover,
    Line,
    Offset,
    Waypoints,
    septic_smoothstep,
    septic_smoothstep_at,
)

LEVELS = ("position_m", "velocity_mps", "acceleration_mps2", "jerk_mps3")

# The paper's Eq. 34 reference for quadcopter 1 (R = 4 m, w = 0.5 rad/s, z = -0.1 t).
PAPER_HELIX = Helix(centre=[0, 0, 0], radius_m=4.0, angular_rate_rad_s=0.5, climb_rate_mps=-0.1)
# Legs of length 5 (a 3-4-5 triangle), 2 and 3 m: 2.5 s, 1 s, 1.5 s at 2 m/s.
WAYPOINTS = Waypoints([[0, 0, 1], [3, 4, 1], [3, 4, 3], [0, 4, 3]], speed_mps=2.0, start_time_s=1.0)

TRAJECTORIES = {
    "hover": Hover([1.0, -2.0, 3.0]),
    "line": Line(start=[1.0, 2.0, 3.0], velocity=[0.5, -0.25, 0.1]),
    "paper_helix": PAPER_HELIX,
    "helix_phase_ccw": Helix([1, -1, 2], radius_m=2.5, angular_rate_rad_s=-1.3, phase_rad=0.7,
                             climb_rate_mps=0.3),
    "waypoints": WAYPOINTS,
    "offset_helix": Offset(PAPER_HELIX, [0.0, 0.0, 0.5]),
}


@pytest.mark.parametrize("name", TRAJECTORIES)
def test_each_derivative_matches_central_difference_of_the_level_below(name):
    trajectory = TRAJECTORIES[name]
    # Inside the waypoint legs, before the start and after the end, away from the joins (where
    # snap, one level above what is tested, jumps).
    t = np.array([-0.7, 0.3, 1.2, 2.0, 3.1, 3.9, 4.4, 5.3, 5.9, 11.0])
    h = 1e-5
    ahead, behind, here = trajectory.sample(t + h), trajectory.sample(t - h), trajectory.sample(t)
    for lower, upper in zip(LEVELS, LEVELS[1:]):
        finite_difference = (getattr(ahead, lower) - getattr(behind, lower)) / (2 * h)
        np.testing.assert_allclose(getattr(here, upper), finite_difference, rtol=1e-7, atol=1e-6,
                                   err_msg=f"{name}: d/dt {lower} != {upper}")


def test_paper_eq34_closed_form_at_t0():
    # Eq. 34: x = 4 sin(0.5 t), y = 4 cos(0.5 t), z = -0.1 t (+ offset).
    s = Offset(PAPER_HELIX, [0, 0, 0.5]).sample(0.0)
    np.testing.assert_allclose(s.position_m, [0.0, 4.0, 0.5], atol=1e-15)
    np.testing.assert_allclose(s.velocity_mps, [2.0, 0.0, -0.1], atol=1e-15)
    np.testing.assert_allclose(s.acceleration_mps2, [0.0, -1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(s.jerk_mps3, [-0.5, 0.0, 0.0], atol=1e-15)


def test_paper_eq34_closed_form_at_quarter_turn():
    # 0.5 t = pi/2 at t = pi: x = 4, y = 0, z = -0.1 pi; v = (0, -2, -0.1); a = (-1, 0, 0).
    s = PAPER_HELIX.sample(np.pi)
    np.testing.assert_allclose(s.position_m, [4.0, 0.0, -0.1 * np.pi], atol=1e-12)
    np.testing.assert_allclose(s.velocity_mps, [0.0, -2.0, -0.1], atol=1e-12)
    np.testing.assert_allclose(s.acceleration_mps2, [-1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(s.jerk_mps3, [0.0, 0.5, 0.0], atol=1e-12)


def test_paper_helix_has_constant_speed_and_centripetal_acceleration():
    # |v_xy| = R w = 2 m/s and |a| = R w^2 = 1 m/s^2 (the a_c of DESIGN E7), pointing at the axis.
    s = PAPER_HELIX.sample(np.linspace(0, 60, 241))
    np.testing.assert_allclose(np.linalg.norm(s.velocity_mps[:, :2], axis=1), 2.0, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(s.acceleration_mps2, axis=1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(s.acceleration_mps2[:, :2], -0.25 * s.position_m[:, :2], atol=1e-12)
    np.testing.assert_allclose(s.position_m[:, 2], -0.1 * np.linspace(0, 60, 241), atol=1e-12)


def test_helix_phase_and_centre():
    s = Helix([1, 2, 3], radius_m=2.0, angular_rate_rad_s=1.0, phase_rad=np.pi / 2).sample(0.0)
    np.testing.assert_allclose(s.position_m, [3.0, 2.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(s.velocity_mps, [0.0, -2.0, 0.0], atol=1e-12)


def test_line_and_hover_closed_form():
    line = Line(start=[1, 2, 3], velocity=[0.5, -1, 2]).sample(4.0)
    np.testing.assert_allclose(line.position_m, [3.0, -2.0, 11.0])
    np.testing.assert_array_equal(line.velocity_mps, [0.5, -1, 2])
    np.testing.assert_array_equal(line.acceleration_mps2, 0.0)
    hover = Hover([1, 2, 3]).sample([0.0, 100.0])
    np.testing.assert_array_equal(hover.position_m, [[1, 2, 3], [1, 2, 3]])
    np.testing.assert_array_equal(hover.velocity_mps, 0.0)


def test_offset_shifts_position_only():
    shifted = Offset(WAYPOINTS, [1.0, -2.0, 0.5]).sample(np.linspace(0, 8, 17))
    base = WAYPOINTS.sample(np.linspace(0, 8, 17))
    np.testing.assert_allclose(shifted.position_m - base.position_m,
                               np.tile([1.0, -2.0, 0.5], (17, 1)), atol=1e-15)
    for level in LEVELS[1:]:
        np.testing.assert_array_equal(getattr(shifted, level), getattr(base, level))


def test_septic_smoothstep_ends_and_midpoint():
    s = septic_smoothstep(np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(s[0], [0.0, 0.5, 1.0], atol=1e-15)
    np.testing.assert_allclose(s[1:, [0, 2]], 0.0, atol=1e-15)  # rest to rest, jerk-free ends
    assert s[1, 1] == pytest.approx(35 / 16)  # peak rate at mid-leg
    assert s[2, 1] == pytest.approx(0.0) and s[3, 1] != 0.0


def test_septic_smoothstep_derivatives_match_central_difference():
    tau, h = np.linspace(0.05, 0.95, 19), 1e-5
    ahead, behind, here = (septic_smoothstep(tau + dt) for dt in (h, -h, 0.0))
    np.testing.assert_allclose(here[1:], (ahead[:-1] - behind[:-1]) / (2 * h), atol=1e-6)


def test_septic_smoothstep_at_one_float_is_the_array_column():
    tau = np.array([-0.5, 0.0, 1e-3, 0.25, 0.5, 0.7, 0.999, 1.0, 2.0])
    np.testing.assert_allclose(np.array([septic_smoothstep_at(t) for t in tau]).T, septic_smoothstep(tau),
                               rtol=1e-14, atol=1e-15)


def test_waypoint_leg_times_come_from_length_and_mean_speed():
    # Leg lengths 5, 2, 3 m at 2 m/s from t = 1 s.
    np.testing.assert_allclose(WAYPOINTS.leg_start_times_s, [1.0, 3.5, 4.5, 6.0])


def test_waypoints_rest_at_each_waypoint_and_hold_outside():
    points = np.array([[0, 0, 1], [3, 4, 1], [3, 4, 3], [0, 4, 3]], dtype=float)
    times = np.array([-5.0, 1.0, 3.5, 4.5, 6.0, 50.0])
    expected = points[[0, 0, 1, 2, 3, 3]]
    s = WAYPOINTS.sample(times)
    np.testing.assert_allclose(s.position_m, expected, atol=1e-12)
    for level in LEVELS[1:]:
        np.testing.assert_allclose(getattr(s, level), 0.0, atol=1e-12)


def test_waypoint_leg_midpoint_and_mean_speed():
    # Mid-leg of the 5 m leg (t = 2.25 s): halfway along, at 35/16 times the 2 m/s mean speed.
    s = WAYPOINTS.sample(2.25)
    np.testing.assert_allclose(s.position_m, [1.5, 2.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(s.velocity_mps, 35 / 16 * 2.0 * np.array([0.6, 0.8, 0.0]),
                               atol=1e-12)
    # Integrated speed over the leg equals its length.
    t = np.linspace(1.0, 3.5, 20001)
    speed = np.linalg.norm(WAYPOINTS.sample(t).velocity_mps, axis=1)
    assert np.sum((speed[1:] + speed[:-1]) / 2 * np.diff(t)) == pytest.approx(5.0, rel=1e-6)


@pytest.mark.parametrize("join_s", [1.0, 3.5, 4.5, 6.0])
def test_waypoint_law_is_continuous_up_to_jerk_at_joins(join_s):
    # Across a join each level may change by at most (bound on the level above) * 2 eps: with
    # |snap| <= 840 * 3 m / (1 s)^4 here, that is < 1e-5 for jerk; a jump would be O(1).
    eps = 1e-9
    before, after = WAYPOINTS.sample(join_s - eps), WAYPOINTS.sample(join_s + eps)
    for level in LEVELS:
        np.testing.assert_allclose(getattr(before, level), getattr(after, level), atol=1e-5,
                                   err_msg=f"{level} jumps at t = {join_s}")


@pytest.mark.parametrize("name", TRAJECTORIES)
def test_array_and_scalar_time_agree(name):
    trajectory = TRAJECTORIES[name]
    times = np.array([-1.0, 0.0, 1.7, 3.5, 9.0])
    batch = trajectory.sample(times)
    for k, t in enumerate(times):
        single = trajectory.sample(float(t))
        for level in LEVELS:
            assert getattr(single, level).shape == (3,)
            assert getattr(batch, level).shape == (5, 3)
            np.testing.assert_allclose(getattr(single, level), getattr(batch, level)[k], atol=1e-15)


def test_two_dimensional_time_is_rejected():
    with pytest.raises(ValueError, match="1-D"):
        PAPER_HELIX.sample(np.zeros((2, 2)))


@pytest.mark.parametrize(
    "points, speed, match",
    [
        ([[0, 0, 0], [1, 0, 0], [1, 0, 0]], 1.0, r"points\[2\] repeats points\[1\]"),
        ([[0, 0, 0]], 1.0, "k >= 2"),
        ([[0, 0], [1, 1]], 1.0, "shape"),
        ([[0, 0, 0], [1, 0, 0]], 0.0, "speed_mps must be > 0"),
    ],
)
def test_bad_waypoints_are_rejected(points, speed, match):
    with pytest.raises(ValueError, match=match):
        Waypoints(points, speed_mps=speed)


def test_trajectory_vectors_are_read_only():
    with pytest.raises(ValueError):
        PAPER_HELIX.centre[0] = 1.0


@pytest.mark.parametrize("trajectory", [
    Hover([1.0, -2.0, 3.0]),
    Line([1.0, 2.0, 3.0], [0.5, -0.25, 0.1]),
    Helix([0.5, -1.0, 10.0], 4.0, 0.5, phase_rad=0.3, climb_rate_mps=-0.1),
    Waypoints([[0, 0, 1], [3, 4, 1], [3, 4, 6]], speed_mps=1.5, start_time_s=0.5),
    Offset(Helix([0.0, 0.0, 10.0], 4.0, 0.5), [2.0, -1.0, 0.5]),
    Offset(Waypoints([[0, 0, 1], [3, 4, 1]], speed_mps=2.0), [1.0, 1.0, 0.0]),
])
def test_sample_one_gives_the_array_samples_as_float_tuples(trajectory):
    for t in (0.0, 0.37, 1.0, 2.5, 7.9):
        one = trajectory.sample_one(t)
        s = trajectory.sample(t)
        for got, want in zip(one, (s.position_m, s.velocity_mps, s.acceleration_mps2, s.jerk_mps3)):
            assert len(got) == 3 and all(type(x) is float for x in got)
            np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-13)
