"""The hover-thrust estimator (control/hover_thrust.py), the plant's thrust curve and battery sag
(sim_plant/dynamics.py), and the issue's acceptance flight: the paper mission with THR_MDL_FAC
0.3, a 15 % voltage sag and max_thrust_n 20 % off, offline."""
import json
import math

import numpy as np
import pytest
import yaml

from blf_companion.control.hover_thrust import (HoverThrustEstimator, HoverThrustMap, thrust_command,
                                               vertical_thrust)
from blf_companion.tools.cli import fleet
from sim_plant.dynamics import FleetParams, FleetState, QuadcopterFleet, battery_thrust_scale, rotor_thrust
from test_simulate import PAPER, paper_raw, write_config

G = 9.81


def test_rotor_thrust_curve_and_battery_scale_known_values():
    # THR_MDL_FAC 0.3 at half command: 0.7 * 0.5 + 0.3 * 0.25 = 0.425 of the maximum.
    assert rotor_thrust(15.0, 30.0, 0.3, 1.0) == pytest.approx(30.0 * 0.425)
    assert rotor_thrust(30.0, 30.0, 0.3, 1.0) == pytest.approx(30.0)       # full command: full thrust
    assert rotor_thrust(15.0, 30.0, 0.0, 1.0) == pytest.approx(15.0)       # f = 0: linear
    # 15 % voltage sag over 60 s: thrust x 0.85^2 at the end (and after), 0.925^2 halfway.
    assert battery_thrust_scale(60.0, 0.15, 60.0) == pytest.approx(0.7225)
    assert battery_thrust_scale(90.0, 0.15, 60.0) == pytest.approx(0.7225)
    assert battery_thrust_scale(30.0, 0.15, 60.0) == pytest.approx(0.855625)


@pytest.mark.parametrize("n", [1, 30])     # the plain-float path and the numpy path
def test_the_plant_applies_the_curve_and_the_sag_to_the_commanded_thrust(n):
    """A level vehicle commanded half its max thrust accelerates by the shaped thrust."""
    mass, max_thrust = 1.5, 30.0
    params = FleetParams.uniform(n, mass_kg=mass, inertia_kgm2=(0.01, 0.01, 0.02), max_thrust_n=max_thrust,
                                 max_torque_nm=(1.0, 1.0, 0.5), gravity_mps2=G, thrust_model_factor=0.3,
                                 battery_voltage_sag=0.15, battery_sag_duration_s=1.0)
    fleet_model = QuadcopterFleet(params, FleetState.at_rest(np.zeros((n, 3))))
    dt, steps = 0.001, 500            # 0.5 s: the scale falls from 1 to 0.925^2
    for _ in range(steps):
        fleet_model.step(dt, np.full(n, 15.0), np.zeros((n, 3)))
    # v_z = ∫ (F(t)/m − g) dt with F(t) = 30 * 0.425 * (1 − 0.15 t)^2, held per step (left end).
    times = dt * np.arange(steps)
    expected = np.sum((max_thrust * 0.425 * (1 - 0.15 * times) ** 2 / mass - G) * dt)
    assert fleet_model.state.velocity[:, 2] == pytest.approx(np.full(n, expected), rel=1e-9)


def test_defaults_keep_the_ideal_rotors():
    params = FleetParams.uniform(2, mass_kg=1.0, inertia_kgm2=(0.01, 0.01, 0.02), max_thrust_n=20.0,
                                 max_torque_nm=(1.0, 1.0, 0.5))
    assert not params.shapes_thrust


def hover_flight(true_hover_thrust_fn, seconds, model_factor=0.3, noise_mps2=0.0, seed=0):
    """A point mass held at a height by a PD law through the map: the estimate after ``seconds``.
    The true thrust for a command u is m g c(u) / c(h*(t)) with the curve c (THR_MDL_FAC)."""
    mass, dt = 1.5, 0.01
    hover_map = HoverThrustMap(mass, G, max_thrust_n=30.0)                # initial guess m g / 30 = 0.49
    curve = lambda u: (1 - model_factor) * u + model_factor * u * u     # noqa: E731
    rng = np.random.default_rng(seed)
    z = vz = 0.0
    for k in range(int(seconds / dt)):
        t = k * dt
        u1 = mass * (G - 4.0 * z - 3.0 * vz)
        command = hover_map.command(u1)
        hover_map.observe(t, vz + noise_mps2 * dt * rng.standard_normal(), (0.0, 0.0, 0.0), command)
        accel = G * curve(command) / curve(true_hover_thrust_fn(t)) - G
        z, vz = z + vz * dt, vz + accel * dt
    return hover_map, z


def test_the_estimate_converges_to_the_true_hover_thrust_through_a_thrust_curve():
    hover_map, z = hover_flight(lambda t: 0.65, seconds=10.0)
    assert hover_map.initial == pytest.approx(1.5 * G / 30.0)
    assert hover_map.hover_thrust == pytest.approx(0.65, abs=0.005)
    assert abs(z) < 0.01


def test_the_estimate_follows_a_sagging_battery():
    """The true hover command climbs from 0.55 to 0.70 over 60 s (a sagging battery)."""
    hover_map, z = hover_flight(lambda t: 0.55 + 0.15 * min(t / 60.0, 1.0), seconds=60.0)
    assert hover_map.hover_thrust == pytest.approx(0.70, abs=0.015)
    assert abs(z) < 0.05


def test_an_outlier_is_gated_out():
    estimator = HoverThrustEstimator(0.5, measurement_var=1.0, variance=1e-4)
    assert estimator.update(0.01, 60.0, 0.5) == 0.5       # 60 m/s² at the hover command
    assert estimator.rejected == 1 and estimator.updates == 0
    assert estimator.update(0.01, 0.5, 0.5) < 0.5          # a plausible sample is fused
    assert estimator.updates == 1


def test_command_map_through_the_hover_point():
    assert thrust_command(1.5 * G, 0.6, 1.5, G) == pytest.approx(0.6)     # weight -> hover command
    assert thrust_command(3.0 * G, 0.6, 1.5, G) == pytest.approx(1.0)     # clipped at full
    assert thrust_command(-1.0, 0.6, 1.5, G) == 0.0
    assert vertical_thrust(0.5, math.radians(60), 0.0) == pytest.approx(0.25)


# ---- the acceptance flight, offline -------------------------------------------------------

DURATION_S = 30.0


def fly(tmp_path, name, max_thrust_scale, estimate):
    raw = paper_raw()
    raw["duration_s"] = DURATION_S
    raw["simulation"]["rotors"] = {"thrust_model_factor": 0.3, "max_thrust_scale": max_thrust_scale,
                                   "battery_voltage_sag": 0.15}     # over the mission's duration
    raw["companion"]["hover_thrust"] = {"estimate": estimate}
    out = tmp_path / name
    assert fleet(["simulate", str(write_config(tmp_path, raw, f"{name}.yaml")), "--out", str(out),
                  "--quiet", "--no-compare"]) == 0
    return (json.loads((out / "metrics.json").read_text()),
            [json.loads((out / f"companion_{i}.json").read_text()) for i in (1, 2, 3)])


@pytest.mark.parametrize("max_thrust_scale", [0.8, 1.2])
def test_paper_mission_with_thrust_curve_sag_and_a_wrong_max_thrust_holds_within_2_cm(tmp_path, max_thrust_scale):
    """max_thrust_n 20 % off either way (the rotors' real maximum is 0.8x or 1.2x the file's),
    THR_MDL_FAC 0.3, 15 % voltage sag over the mission: no breach, steady state under 2 cm."""
    metrics, companions = fly(tmp_path, "estimated", max_thrust_scale, estimate=True)
    assert metrics["status"] == "completed" and metrics["first_breach_t_s"] is None
    assert metrics["steady_state_error_m"] < 0.02
    # The true hover command at the end: m g = F_max s c(u), c(u) = 0.7 u + 0.3 u^2, s = 0.85^2.
    need = 1.47 * 9.8 / (30.0 * max_thrust_scale * 0.85 ** 2)
    true_hover = (-0.7 + math.sqrt(0.49 + 1.2 * need)) / 0.6
    for summary in companions:
        learnt = summary["hover_thrust"]
        assert learnt["initial"] == pytest.approx(1.47 * 9.8 / 30.0)
        # Learnt from the file's guess (0.14 to 0.39 away) to within 3 % of full command of the
        # truth, the lag behind the sag's ramp included (the disturbance observer carries it).
        assert abs(learnt["final"] - true_hover) < 0.03


def test_without_the_estimator_the_weak_rotors_leave_a_steady_altitude_error(tmp_path):
    metrics, _ = fly(tmp_path, "fixed", 0.8, estimate=False)
    assert metrics["steady_state_error_m"] > 0.02
