"""The mission keys the companion reads: per-vehicle autopilot_url, zenoh, signing_key_file, and
the ``companion`` section (defaults, checks, the join exemption from the load-time precondition)."""
import copy

import pytest
import yaml

from blf_companion.mission import MissionError, load_mission

BASE = {
    "fleet": "keys",
    "duration_s": 5,
    "controller": {
        "gains": {axis: {"k_pos": 1.0, "k_vel": 2.0} for axis in "xyz"} | {
            "attitude": {"k_att": 7.0, "k_rate": 8.0}},
        "omega": {axis: {"track_m": 0.2, "pair_m": 0.2} for axis in "xyz"} | {"attitude_rad": 1.0},
    },
    "graph": {"complete": True},
    "reference": {"type": "hover", "point_m": [0, 0, 5]},
    "vehicle_defaults": {"mass_kg": 1.0, "inertia_kgm2": [0.01, 0.01, 0.02], "max_thrust_n": 20.0,
                         "max_torque_nm": [1, 1, 0.5]},
    "vehicles": [{"id": 7, "offset_m": [0, 0, 0], "initial": {"position_m": [0, 0, 5]}},
                 {"id": 9, "offset_m": [1, 0, 0], "initial": {"position_m": [1, 0, 5]}}],
}


def load(tmp_path, edit=None):
    document = copy.deepcopy(BASE)
    if edit:
        edit(document)
    path = tmp_path / "mission.yaml"
    path.write_text(yaml.safe_dump(document))
    return load_mission(path)


def error(tmp_path, edit):
    with pytest.raises(MissionError) as info:
        load(tmp_path, edit)
    return str(info.value)


def test_defaults(tmp_path):
    mission = load(tmp_path)
    # PX4 SITL convention: the companion link of vehicle i (file order) is UDP 14540 + i.
    assert [v.autopilot_url for v in mission.vehicles] == ["udpin:127.0.0.1:14540", "udpin:127.0.0.1:14541"]
    zenoh = mission.vehicle(9).zenoh
    assert (zenoh.listen, zenoh.connect, zenoh.config_file, zenoh.mode) == ((), (), None, None)
    assert mission.vehicle(7).signing_key_file is None
    c = mission.companion
    assert (c.log_dir, c.neighbour_timeout_s, c.neighbour_loss_policy, c.start) == (None, 0.2, "hold", "auto")
    assert (c.takeoff_altitude_m, c.join_s, c.end_action, c.stop_action) == (None, 0.0, "land", "hold")
    assert (c.link_timeout_s, c.link_loss, c.margin_warning) == (1.0, "wait", 0.05)


def test_given_values_and_vehicle_defaults(tmp_path):
    def edit(d):
        d["vehicle_defaults"]["zenoh"] = {"config_file": "configs/zenoh_secure_example.json5"}
        d["vehicle_defaults"]["signing_key_file"] = "/etc/blf/mavlink.key"
        d["vehicles"][0]["zenoh"] = {"listen": ["tls/0.0.0.0:7447"], "mode": "peer"}
        d["vehicles"][1]["autopilot_url"] = "/dev/ttyAMA0,921600"
        d["companion"] = {"neighbour_loss_policy": "continue", "takeoff_altitude_m": 2.0, "join_s": 3.0,
                          "log_dir": "runs/x", "start": "bus"}
    mission = load(tmp_path, edit)
    assert mission.vehicle(7).zenoh.listen == ("tls/0.0.0.0:7447",)
    assert mission.vehicle(7).zenoh.config_file == "configs/zenoh_secure_example.json5"   # merged
    assert mission.vehicle(9).autopilot_url == "/dev/ttyAMA0,921600"
    assert mission.vehicle(9).signing_key_file == "/etc/blf/mavlink.key"
    assert mission.companion.neighbour_loss_policy == "continue" and mission.companion.join_s == 3.0
    again = tmp_path / "resolved.yaml"
    again.write_text(yaml.safe_dump(mission.raw))
    assert load_mission(again).raw == mission.raw


@pytest.mark.parametrize("edit, where, reason", [
    (lambda d: d.update(companion={"neighbour_loss_policy": "panic"}), "companion.neighbour_loss_policy",
     "hold, land, continue"),
    (lambda d: d.update(companion={"neighbour_timeout_s": 0}), "companion.neighbour_timeout_s", "> 0"),
    (lambda d: d.update(companion={"start": "now"}), "companion.start", "auto, plant, bus"),
    (lambda d: d.update(companion={"margin_warning": 1.5}), "companion.margin_warning", "< 1"),
    (lambda d: d.update(companion={"takeoff_altitude_m": 2.0}), "companion.join_s", "takeoff_altitude_m"),
    (lambda d: d.update(companion={"telemetry": 1}), "companion.telemetry", "unknown key"),
    (lambda d: d["vehicles"][0].update(zenoh={"listen": "tcp/a:1"}), "vehicles[0].zenoh.listen",
     "expected a list"),
    (lambda d: d["vehicles"][0].update(zenoh={"mode": "server"}), "vehicles[0].zenoh.mode", "peer"),
    (lambda d: d["vehicles"][0].update(autopilot_url="udp in"), "vehicles[0].autopilot_url", "must match"),
])
def test_bad_values_name_their_key(tmp_path, edit, where, reason):
    message = error(tmp_path, edit)
    assert f": {where}: " in message and reason in message, message


def test_a_join_exempts_the_configured_start_from_the_precondition(tmp_path):
    def on_the_ground(d):
        for vehicle in d["vehicles"]:
            vehicle["initial"]["position_m"][2] = 0.0      # 5 m below the reference
    assert "barrier precondition violated" in error(tmp_path, on_the_ground)

    def with_join(d):
        on_the_ground(d)
        d["companion"] = {"takeoff_altitude_m": 1.5, "join_s": 4.0}
    assert load(tmp_path, with_join).companion.join_s == 4.0
