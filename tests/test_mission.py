"""Mission files: validation errors (one line: file, key path, reason), the paper config, graphs,
the BLF precondition."""

import copy
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from blf_companion.mission import MissionError, check_barrier_precondition, load_mission
from blf_companion.trajectory import Helix, Line, Waypoints

PAPER_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "paper_3quads.yaml"

# A small valid mission: three vehicles in a row along x, hovering around (0, 0, 5).
BASE = {
    "fleet": "test-fleet_1",
    "duration_s": 10,
    "controller": {
        "gains": {
            "z": {"k_pos": 1.0, "k_vel": 2.0},
            "x": {"k_pos": 3.0, "k_vel": 4.0},
            "y": {"k_pos": 5.0, "k_vel": 6.0},
            "attitude": {"k_att": 7.0, "k_rate": 8.0},
        },
        "omega": {
            "z": {"track_m": 0.1, "pair_m": 0.2},
            "x": {"track_m": 0.3, "pair_m": 0.4},
            "y": {"track_m": 0.5, "pair_m": 0.6},
            "attitude_rad": 1.0,
        },
    },
    "graph": {"complete": True},
    "reference": {"type": "hover", "point_m": [0, 0, 5]},
    "vehicle_defaults": {"mass_kg": 1.0, "inertia_kgm2": [0.01, 0.01, 0.02],
                         "max_thrust_n": 20.0, "max_torque_nm": [1, 1, 0.5]},
    "vehicles": [
        {"id": 1, "offset_m": [0, 0, 0], "initial": {"position_m": [0, 0, 5]}},
        {"id": 2, "offset_m": [1, 0, 0], "initial": {"position_m": [1, 0, 5]}},
        {"id": 3, "offset_m": [2, 0, 0], "initial": {"position_m": [2, 0, 5]}},
    ],
}


def write(tmp_path, document, name="mission.yaml"):
    path = tmp_path / name
    path.write_text(document if isinstance(document, str) else yaml.safe_dump(document))
    return path


def edited(edit):
    document = copy.deepcopy(BASE)
    edit(document)
    return document


def assert_mission_error(tmp_path, document, key_path, *reason_parts):
    path = write(tmp_path, document)
    with pytest.raises(MissionError) as info:
        load_mission(path)
    message = str(info.value)
    assert "\n" not in message
    prefix = f"{path}: {key_path}: " if key_path else f"{path}: "
    assert message.startswith(prefix), message
    for part in reason_parts:
        assert part in message, message
    return message


def test_base_mission_is_valid(tmp_path):
    mission = load_mission(write(tmp_path, BASE))
    assert mission.vehicle_ids == (1, 2, 3)


def test_the_briefs_example_message(tmp_path):
    def edit(d):
        d["controller"]["gains"]["z"]["k_pos"] = -1
    path = write(tmp_path, edited(edit))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert str(info.value) == f"{path}: controller.gains.z.k_pos: must be > 0 (got -1)"
    assert info.value.path == "controller.gains.z.k_pos"


def _set(path, value):
    """An edit that sets a dotted path (list indices as integers) in the document."""
    def edit(document):
        node = document
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return edit


def _delete(path):
    def edit(document):
        node = document
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]
    return edit


BAD_INPUTS = {
    # unknown keys, anywhere
    "unknown top-level key": (_set(["flet"], "x"), "flet", "unknown key"),
    "unknown nested key": (_set(["controller", "gains", "z", "k_pso"], 1.0),
                           "controller.gains.z.k_pso", "unknown key", "k_pos"),
    "unknown vehicle key": (_set(["vehicles", 1, "colour"], "red"), "vehicles[1].colour",
                            "unknown key"),
    "unknown initial key": (_set(["vehicles", 0, "initial", "speed"], 1),
                            "vehicles[0].initial.speed", "unknown key"),
    "key of another reference type": (_set(["reference", "radius_m"], 4.0), "reference.radius_m",
                                      "unknown key"),
    "unknown vehicle_defaults key": (_set(["vehicle_defaults", "id"], 4), "vehicle_defaults.id",
                                     "unknown key"),
    # wrong types
    "string for a number": (_set(["duration_s"], "60"), "duration_s",
                            "expected a number, got string '60'"),
    "boolean for a number": (_set(["controller", "gains", "x", "k_pos"], True),
                             "controller.gains.x.k_pos", "expected a number, got boolean True"),
    "mapping for the vehicle list": (_set(["vehicles"], {"id": 1}), "vehicles", "expected a list"),
    "list for a section": (_set(["controller", "omega"], [1, 2]), "controller.omega",
                           "expected a mapping, got list"),
    "bad vector element": (_set(["vehicles", 0, "offset_m"], [0, "a", 0]),
                           "vehicles[0].offset_m[1]", "expected a number"),
    "short vector": (_set(["vehicles", 2, "initial", "position_m"], [0, 0]),
                     "vehicles[2].initial.position_m", "expected 3 items, got 2"),
    "float vehicle id": (_set(["vehicles", 0, "id"], 1.5), "vehicles[0].id", "expected an integer"),
    "string for complete": (_set(["graph", "complete"], "yes please"), "graph.complete",
                            "expected true or false"),
    "non-finite number": (_set(["duration_s"], float("inf")), "duration_s", "must be finite"),
    # missing required fields
    "missing fleet": (_delete(["fleet"]), "fleet", "missing required key"),
    "missing gain": (_delete(["controller", "gains", "z", "k_pos"]), "controller.gains.z.k_pos",
                     "missing required key"),
    "missing omega section": (_delete(["controller", "omega"]), "controller.omega",
                              "missing required section"),
    "missing initial position": (_delete(["vehicles", 1, "initial", "position_m"]),
                                 "vehicles[1].initial.position_m", "missing required key"),
    "missing mass without defaults": (_delete(["vehicle_defaults"]), "vehicles[0].mass_kg",
                                      "missing required key"),
    "missing reference": (_delete(["reference"]), "reference", "missing required section"),
    "empty vehicle list": (_set(["vehicles"], []), "vehicles", "at least 1"),
    # Omega <= 0
    "zero tracking bound": (_set(["controller", "omega", "z", "track_m"], 0),
                            "controller.omega.z.track_m", "must be > 0 (got 0)"),
    "negative pair bound": (_set(["controller", "omega", "y", "pair_m"], -0.5),
                            "controller.omega.y.pair_m", "must be > 0 (got -0.5)"),
    "zero attitude bound": (_set(["controller", "omega", "attitude_rad"], 0.0),
                            "controller.omega.attitude_rad", "must be > 0"),
    # gains <= 0
    "zero velocity gain": (_set(["controller", "gains", "y", "k_vel"], 0),
                           "controller.gains.y.k_vel", "must be > 0 (got 0)"),
    "negative attitude gain": (_set(["controller", "gains", "attitude", "k_rate"], -3),
                               "controller.gains.attitude.k_rate", "must be > 0 (got -3)"),
    # graph
    "edge to unknown vehicle": (_set(["graph"], {"edges": [[1, 2], [2, 4]]}), "graph.edges[1]",
                                "vehicle 4 is not in vehicles", "1, 2, 3"),
    "self-loop": (_set(["graph"], {"edges": [[1, 2], [3, 3]]}), "graph.edges[1]",
                  "self-loop on vehicle 3"),
    "duplicate edge": (_set(["graph"], {"edges": [[1, 2], [2, 3], [2, 1]]}), "graph.edges[2]",
                       "duplicate edge 2-1", "graph.edges[0]"),
    "disconnected graph": (_set(["graph"], {"edges": [[1, 2]]}), "graph.edges", "disconnected",
                           "3 cannot reach vehicle 1"),
    "edge with three ends": (_set(["graph"], {"edges": [[1, 2, 3]]}), "graph.edges[0]",
                             "expected 2 items"),
    "both complete and edges": (_set(["graph"], {"complete": True, "edges": [[1, 2], [2, 3]]}),
                                "graph", "exactly one of"),
    "no graph at all": (_delete(["graph"]), "graph", "exactly one of"),
    # duplicate ids
    "duplicate vehicle id": (_set(["vehicles", 2, "id"], 1), "vehicles[2].id",
                             "duplicate id 1 (also vehicles[0])"),
    "duplicate MAVLink id": (_set(["vehicles", 2, "mavlink_system_id"], 2),
                             "vehicles[2].mavlink_system_id", "duplicate mavlink_system_id 2"),
    "id too large for MAVLink": (_set(["vehicles", 0, "id"], 300), "vehicles[0].mavlink_system_id",
                                 "required when id > 255"),
    # names and choices
    "bad variant": (_set(["controller", "variant"], "fast"), "controller.variant",
                    "must be one of compensated, regularized, paper, dmpc (got string 'fast')"),
    "bad reference type": (_set(["reference", "type"], "spiral"), "reference.type",
                           "must be one of hover, line, helix, waypoints (got string 'spiral')"),
    "missing reference type": (_delete(["reference", "type"]), "reference.type",
                               "missing required key"),
    "bad fleet name": (_set(["fleet"], "Paper Fleet"), "fleet", "must match"),
    "tilt limit of 90 degrees": (_set(["controller", "tilt_max_deg"], 90),
                                 "controller.tilt_max_deg", "must be < 90"),
    # rates
    "zero control rate": (_set(["rates"], {"control_hz": 0}), "rates.control_hz",
                          "must be > 0 (got 0)"),
    "negative physics rate": (_set(["rates"], {"physics_hz": -1000}), "rates.physics_hz",
                              "must be > 0"),
    "control rate not dividing physics rate": (_set(["rates"], {"control_hz": 300}),
                                               "rates.control_hz", "whole multiple", "(got 300)"),
    "attitude rate above physics rate": (_set(["rates"], {"attitude_hz": 2000}),
                                         "rates.attitude_hz", "whole multiple"),
    # physics and reference
    "cannot hover": (_set(["vehicle_defaults", "max_thrust_n"], 9.0), "vehicles[0].max_thrust_n",
                     "hover thrust", "9.81 N"),
    "bad default value": (_set(["vehicle_defaults", "mass_kg"], -1.0), "vehicle_defaults.mass_kg",
                          "must be > 0"),
    "negative noise": (_set(["simulation"], {"sensor_noise": {"position_std_m": -0.1}}),
                       "simulation.sensor_noise.position_std_m", "must be >= 0"),
    "repeated waypoint": (_set(["reference"], {"type": "waypoints", "speed_mps": 1.0,
                                               "points_m": [[0, 0, 5], [0, 0, 5], [1, 0, 5]]}),
                          "reference", "points[1] repeats points[0]"),
    "single waypoint": (_set(["reference"], {"type": "waypoints", "speed_mps": 1.0,
                                             "points_m": [[0, 0, 5]]}),
                        "reference.points_m", "at least 2 items"),
    "zero helix radius": (_set(["reference"], {"type": "helix", "centre_m": [0, 0, 5],
                                               "radius_m": 0, "angular_rate_rad_s": 0.5}),
                          "reference.radius_m", "must be > 0"),
}


@pytest.mark.parametrize("case", BAD_INPUTS)
def test_bad_input_names_file_key_path_and_reason(tmp_path, case):
    edit, key_path, *reason_parts = BAD_INPUTS[case]
    assert_mission_error(tmp_path, edited(edit), key_path, *reason_parts)


def test_tracking_precondition_violation_names_vehicle_axis_and_numbers(tmp_path):
    # Vehicle 2 starts 0.15 m above its reference: |e_z| = 0.15 >= Omega1 = 0.1.
    message = assert_mission_error(
        tmp_path, edited(_set(["vehicles", 1, "initial", "position_m"], [1, 0, 5.15])),
        "vehicles[1].initial.position_m", "barrier precondition", "vehicle 2 z",
        "|e| = 0.15 m", "omega.z.track_m = 0.1 m")
    # Its z differences with vehicles 1 and 3 (0.15 m) stay inside Omega1ij = 0.2 m: one problem.
    assert "more" not in message


def test_pair_precondition_violation_names_edge_axis_and_numbers(tmp_path):
    # Both inside the x tracking bound 0.3, but e_1 - e_2 = 0.25 - (-0.25) = 0.5 >= Omega3ij = 0.4.
    def edit(d):
        d["vehicles"][0]["initial"]["position_m"] = [0.25, 0, 5]
        d["vehicles"][1]["initial"]["position_m"] = [0.75, 0, 5]
    assert_mission_error(tmp_path, edited(edit), "vehicles[1].initial.position_m",
                         "vehicles 1-2 x: pair error", "= 0.5 m", "omega.x.pair_m = 0.4 m")


def test_precondition_is_strict_at_the_bound(tmp_path):
    # |e_y| = 0.5 = Omega5 exactly: the barrier is at its pole, so this must be refused.
    assert_mission_error(tmp_path, edited(_set(["vehicles", 0, "initial", "position_m"],
                                               [0, 0.5, 5])),
                         "vehicles[0].initial.position_m", "vehicle 1 y")


def test_several_precondition_violations_are_counted(tmp_path):
    def edit(d):
        for vehicle in d["vehicles"]:
            vehicle["initial"]["position_m"][2] += 1.0  # all three 1 m too high
    assert_mission_error(tmp_path, edited(edit), "vehicles[0].initial.position_m",
                         "vehicle 1 z", "(and 2 more)")


@pytest.mark.parametrize(
    "text, where, reason",
    [
        ("fleet: a\nfleet: b\n", "line 2, column 1", "duplicate key 'fleet'"),
        ("fleet: [a, b\n", "line 2, column 1", "invalid YAML"),
        ("- 1\n- 2\n", "", "expected a mapping at the top level, got list"),
        ("", "", "the file is empty"),
    ],
)
def test_unreadable_documents(tmp_path, text, where, reason):
    assert_mission_error(tmp_path, text, where, reason)


def test_missing_file(tmp_path):
    with pytest.raises(MissionError, match="cannot read the file"):
        load_mission(tmp_path / "nope.yaml")


# --- the paper's Section 6 configuration --------------------------------------------------------


@pytest.fixture(scope="module")
def paper():
    return load_mission(PAPER_CONFIG)


def test_paper_config_matches_section_6(paper):
    assert paper.fleet == "paper"
    assert paper.duration_s == 60
    assert paper.gravity_mps2 == 9.8
    assert paper.vehicle_ids == (1, 2, 3)
    for vehicle, z0 in zip(paper.vehicles, (0.0, 0.5, 1.0)):
        assert vehicle.mass_kg == 1.47
        np.testing.assert_array_equal(vehicle.inertia_kgm2, [0.01152, 0.01152, 0.0218])
        np.testing.assert_array_equal(vehicle.initial.position_m, [0.0, 3.9, z0])   # x3, x5, x1
        np.testing.assert_array_equal(vehicle.initial.velocity_mps, [1.5, 0.0, -0.08])  # x4, x6, x2
        np.testing.assert_array_equal(vehicle.initial.euler_rad, 0.0)                # x7
        np.testing.assert_array_equal(vehicle.initial.body_rate_rad_s, 0.0)          # x8
        np.testing.assert_array_equal(vehicle.offset_m, [0.0, 0.0, z0])
        assert vehicle.mavlink_system_id == vehicle.id
    axes, attitude = paper.controller.axes, paper.controller.attitude
    assert (axes["z"].omega_track_m, axes["z"].omega_pair_m) == (0.1, 0.1)     # Omega1, Omega1ij
    assert (axes["x"].omega_track_m, axes["x"].omega_pair_m) == (0.49, 0.49)   # Omega3, Omega3ij
    assert (axes["y"].omega_track_m, axes["y"].omega_pair_m) == (0.25, 0.25)   # Omega5, Omega5ij
    assert attitude.omega_rad == 1.5                                           # Omega7
    assert paper.compare_with_paper   # the gains are ours (E9) and are checked by what they fly
    assert paper.controller.variant == "compensated"
    assert paper.controller.yaw_rad == 0.0


def test_paper_references_follow_eq34(paper):
    # z_id = -0.1 t + (0, 0.5, 1), x_id = 4 sin(0.5 t), y_id = 4 cos(0.5 t) (E8).
    t = np.array([0.0, 1.0, np.pi, 17.0, 60.0])
    for vehicle_id, z0 in zip((1, 2, 3), (0.0, 0.5, 1.0)):
        s = paper.vehicle_reference(vehicle_id).sample(t)
        np.testing.assert_allclose(s.position_m[:, 0], 4 * np.sin(0.5 * t), atol=1e-12)
        np.testing.assert_allclose(s.position_m[:, 1], 4 * np.cos(0.5 * t), atol=1e-12)
        np.testing.assert_allclose(s.position_m[:, 2], -0.1 * t + z0, atol=1e-12)
    assert isinstance(paper.reference, Helix)


def test_paper_steady_thrust_is_figure_6_value(paper):
    # E7: u1 -> m sqrt(g^2 + a_c^2) = 14.48 N (Fig. 6) with the config's m, g and reference.
    a_c = np.linalg.norm(paper.reference.sample(5.0).acceleration_mps2)
    assert paper.vehicle(1).mass_kg * math.hypot(paper.gravity_mps2, a_c) == pytest.approx(
        14.48, abs=0.005)


def test_paper_initial_state_satisfies_precondition(paper):
    initial = {v.id: v.initial.position_m for v in paper.vehicles}
    assert check_barrier_precondition(paper, initial) == []


def test_complete_graph_neighbour_sets(paper):
    assert paper.edges == ((1, 2), (1, 3), (2, 3))
    assert paper.neighbours(1) == (2, 3)
    assert paper.neighbours(2) == (1, 3)
    assert paper.neighbours(3) == (1, 2)
    with pytest.raises(KeyError):
        paper.neighbours(4)


def test_explicit_edges_neighbour_sets(tmp_path):
    mission = load_mission(write(tmp_path, edited(_set(["graph"], {"edges": [[3, 2], [2, 1]]}))))
    assert mission.edges == ((1, 2), (2, 3))
    assert mission.neighbours(1) == (2,)
    assert mission.neighbours(2) == (1, 3)
    assert mission.neighbours(3) == (2,)


def test_single_vehicle_complete_graph_has_no_neighbours(tmp_path):
    mission = load_mission(write(tmp_path, edited(_set(["vehicles"], BASE["vehicles"][:1]))))
    assert mission.edges == () and mission.neighbours(1) == ()


# --- check_barrier_precondition against live states ---------------------------------------------


def test_precondition_on_reference_states_later_in_time(paper):
    t = 12.3
    on_reference = {i: paper.vehicle_reference(i).sample(t).position_m for i in (1, 2, 3)}
    assert check_barrier_precondition(paper, on_reference, time_s=t) == []
    # The t = 0 positions are far from where the reference is at t = 12.3.
    initial = {v.id: v.initial.position_m for v in paper.vehicles}
    assert check_barrier_precondition(paper, initial, time_s=t)


def test_precondition_reports_each_violation(paper):
    positions = {1: [0.0, 3.7, 0.0], 2: [0.0, 4.0, 0.5]}  # vehicle 1: e_y = -0.3 (Omega5 = 0.25)
    problems = check_barrier_precondition(paper, positions)
    assert len(problems) == 2
    assert "vehicle 1 y: tracking error |e| = 0.3 m" in problems[0]
    assert "vehicles 1-2 y: pair error" in problems[1] and "0.3 m" in problems[1]


def test_precondition_checks_only_the_given_vehicles(paper):
    # A companion that knows only itself: its own tracking bound, no pairs.
    assert check_barrier_precondition(paper, {3: [0.0, 4.0, 1.0]}) == []
    assert len(check_barrier_precondition(paper, {3: [0.0, 4.0, 1.2]})) == 1


def test_precondition_flags_nan_and_rejects_unknown_ids(paper):
    assert check_barrier_precondition(paper, {1: [np.nan, 4.0, 0.0]})
    with pytest.raises(ValueError, match="unknown vehicle"):
        check_barrier_precondition(paper, {9: [0, 0, 0]})


# --- defaults, units, typed objects -------------------------------------------------------------


def test_defaults_are_filled_in(tmp_path):
    mission = load_mission(write(tmp_path, BASE))
    assert mission.gravity_mps2 == 9.81
    assert mission.controller.variant == "regularized"
    assert mission.controller.tilt_max_rad == pytest.approx(math.radians(35))
    assert (mission.rates.control_hz, mission.rates.attitude_hz, mission.rates.physics_hz) == (
        100, 500, 500)
    assert mission.controller.attitude.filter_natural_freq_rad_s == 40.0
    assert mission.controller.attitude.filter_damping == 0.9
    assert mission.simulation.ground_z_m is None and mission.simulation.seed == 0
    np.testing.assert_array_equal(mission.vehicle(2).initial.velocity_mps, 0.0)
    assert [v.mavlink_system_id for v in mission.vehicles] == [1, 2, 3]
    assert mission.raw["vehicles"][1]["mavlink_system_id"] == 2


def test_axes_gains_and_bounds_map_to_the_right_axis(tmp_path):
    axes = load_mission(write(tmp_path, BASE)).controller.axes
    assert (axes["z"].k_pos, axes["z"].k_vel, axes["x"].k_pos, axes["x"].k_vel,
            axes["y"].k_pos, axes["y"].k_vel) == (1, 2, 3, 4, 5, 6)
    assert (axes["z"].omega_pair_m, axes["x"].omega_pair_m, axes["y"].omega_pair_m) == (
        0.2, 0.4, 0.6)


def test_degrees_become_radians(tmp_path):
    def edit(d):
        d["controller"]["yaw_deg"] = 90
        d["vehicles"][0]["initial"]["euler_deg"] = [10, -20, 180]
        d["vehicles"][0]["initial"]["body_rate_deg_s"] = [0, 0, 45]
        d["controller"]["omega"]["attitude_rad"] = 4.0  # keep the attitude bound out of the way
    mission = load_mission(write(tmp_path, edited(edit)))
    assert mission.controller.yaw_rad == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(mission.vehicle(1).initial.euler_rad,
                               [math.pi / 18, -math.pi / 9, math.pi])
    np.testing.assert_allclose(mission.vehicle(1).initial.body_rate_rad_s, [0, 0, math.pi / 4])


def test_vehicle_defaults_merge_deeply_and_entries_win(tmp_path):
    def edit(d):
        d["vehicle_defaults"]["initial"] = {"velocity_mps": [0.1, 0.2, 0.3]}
        d["vehicles"][2]["mass_kg"] = 1.5
        d["vehicles"][2]["initial"]["velocity_mps"] = [1, 1, 1]
    mission = load_mission(write(tmp_path, edited(edit)))
    assert [v.mass_kg for v in mission.vehicles] == [1.0, 1.0, 1.5]
    np.testing.assert_array_equal(mission.vehicle(1).initial.velocity_mps, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(mission.vehicle(1).initial.position_m, [0, 0, 5])
    np.testing.assert_array_equal(mission.vehicle(3).initial.velocity_mps, [1, 1, 1])


@pytest.mark.parametrize(
    "reference, kind, check_time, expected_position",
    [
        ({"type": "line", "start_m": [0, 0, 5], "velocity_mps": [1, 0, 0]}, Line, 2.0, [2, 0, 5]),
        ({"type": "helix", "centre_m": [0, 0, 5], "radius_m": 2.0, "angular_rate_rad_s": 1.0,
          "phase_deg": 90}, Helix, 0.0, [2, 0, 5]),
        ({"type": "waypoints", "points_m": [[0, 0, 5], [0, 3, 5], [4, 3, 5]], "speed_mps": 1.0,
          "start_time_s": 1.0}, Waypoints, 8.0, [4, 3, 5]),
    ],
)
def test_reference_types_build_their_trajectory(tmp_path, reference, kind, check_time,
                                                expected_position):
    def edit(d):
        d["reference"] = reference
        d["controller"]["omega"] = {axis: {"track_m": 10.0, "pair_m": 10.0} for axis in "xyz"}
        d["controller"]["omega"]["attitude_rad"] = 1.0
    mission = load_mission(write(tmp_path, edited(edit)))
    assert isinstance(mission.reference, kind)
    np.testing.assert_allclose(mission.reference.sample(check_time).position_m, expected_position,
                               atol=1e-12)


def test_yaml_1_2_exponent_floats_are_numbers(tmp_path):
    text = yaml.safe_dump(BASE) + "simulation: {sensor_noise: {position_std_m: 1e-3}}\n"
    mission = load_mission(write(tmp_path, text))
    assert mission.simulation.sensor_noise.position_std_m == 1e-3


def test_resolved_raw_reloads_to_the_same_mission(tmp_path, paper):
    again = load_mission(write(tmp_path, paper.raw, "resolved.yaml"))
    assert again.raw == paper.raw
    assert again.edges == paper.edges


def test_mission_is_frozen(paper):
    with pytest.raises(dataclasses.FrozenInstanceError):
        paper.duration_s = 1.0
    with pytest.raises(TypeError):
        paper.controller.axes["z"] = None
    with pytest.raises(ValueError):
        paper.vehicle(1).initial.position_m[0] = 5.0
