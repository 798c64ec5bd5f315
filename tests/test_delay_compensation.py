"""Delay compensation (issue 12): the predictor against the model's closed form, the delay
estimate, the mission setting, TIMESYNC's clock estimate, and an offline flight at 20 % MAVLink
loss + 50 ms latency each way that completes with compensation and breaches without it."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import common as mavlink

from blf_companion.control.compensated import realised_acceleration
from blf_companion.control.delay import (MAX_DELAY_S, MIN_DELAY_S, SUBSTEP_S, DelayCompensator, VehicleModel,
                                           predict_state)
from blf_companion.frames import wrap_angle
from blf_companion.flight import FlightStatus
from blf_companion.interfaces import AutopilotStatus, Command, LinkCounters
from blf_companion.link import RoundTripMeter
from blf_companion.mission import MissionError, mission_from_document
from blf_companion.offboard import Offboard, OffboardState
from blf_companion.protocol import PX4_OFFBOARD
from blf_companion.tools import report
from tests.perturbation import Perturbation, fly, perturbed_raw

PAPER = Path(__file__).resolve().parent.parent / "configs" / "paper_3quads.yaml"
SEPARATION_FLOOR_M = 0.4
M, G, TAU = 1.5, 9.8, 0.025
MODEL = VehicleModel(M, G, TAU, max_rate_rad_s=100.0)


# ---- the predictor ------------------------------------------------------------------------------

def test_level_constant_thrust_is_the_parabola():
    thrust = 18.0
    p, v, eta = predict_state((1.0, 2.0, 3.0), (0.5, -0.2, 0.1), (0.0, 0.0, 0.3), 10.0, 10.1,
                              [(9.0, (0.0, 0.0, 0.3), thrust)], MODEL)
    a_z, t = thrust / M - G, 0.1
    assert p == pytest.approx((1.0 + 0.5 * t, 2.0 - 0.2 * t, 3.0 + 0.1 * t + 0.5 * a_z * t * t), abs=1e-12)
    assert v == pytest.approx((0.5, -0.2, 0.1 + a_z * t), abs=1e-12)
    assert eta == pytest.approx((0.0, 0.0, 0.3), abs=1e-15)


def test_attitude_follows_the_first_order_lag_and_its_rate_limit():
    _, _, eta = predict_state((0, 0, 0), (0, 0, 0), (0.0, 0.0, 0.0), 0.0, 0.07,
                              [(0.0, (0.2, -0.1, 0.0), M * G)], MODEL)
    lag = 1.0 - math.exp(-0.07 / TAU)
    assert eta == pytest.approx((0.2 * lag, -0.1 * lag, 0.0), abs=1e-12)
    slow = VehicleModel(M, G, TAU, max_rate_rad_s=1.0)           # 1 rad/s: the step is rate-limited
    _, _, eta = predict_state((0, 0, 0), (0, 0, 0), (0.0, 0.0, 0.0), 0.0, 0.05,
                              [(0.0, (0.5, 0.0, 0.0), M * G)], slow)
    assert eta[0] == pytest.approx(0.05, abs=1e-12)


def test_a_setpoint_acts_from_its_arrival_and_a_tilt_accelerates_along_eq4():
    """Level hover until 0.03 s, then a pitch setpoint: the closed-form attitude from 0.03 s on, and
    the position against a fine integration of the same model (v̇ = u1/m R(η) e_z − g e_z)."""
    thrust, pitch = M * G / math.cos(0.3), 0.3
    setpoints = [(0.0, (0.0, 0.0, 0.0), M * G), (0.03, (0.0, pitch, 0.0), thrust)]
    p, v, eta = predict_state((0, 0, 0), (1.0, 0, 0), (0.0, 0.0, 0.0), 0.0, 0.1, setpoints, MODEL)
    assert eta[1] == pytest.approx(pitch * (1.0 - math.exp(-0.07 / TAU)), abs=1e-12)
    h, t, pf, vf = 1e-5, 0.0, np.zeros(3), np.array([1.0, 0.0, 0.0])
    while t < 0.1 - 1e-12:
        th = 0.0 if t < 0.03 else pitch * (1.0 - math.exp(-(t - 0.03) / TAU))
        u1 = M * G if t < 0.03 else thrust
        a = np.array([u1 / M * math.sin(th), 0.0, u1 / M * math.cos(th) - G])
        pf, vf, t = pf + h * vf, vf + h * a, t + h
    assert p == pytest.approx(tuple(pf), abs=2e-5) and v == pytest.approx(tuple(vf), abs=5e-4)
    fine_p, fine_v, _ = predict_state((0, 0, 0), (1.0, 0, 0), (0.0, 0.0, 0.0), 0.0, 0.1, setpoints, MODEL,
                                      substep_s=0.0005)                  # converges to the solution
    assert fine_p == pytest.approx(tuple(pf), abs=2e-6) and fine_v == pytest.approx(tuple(vf), abs=2e-5)
    assert v[0] > 1.0 + 0.5 * G * math.tan(pitch) * 0.04    # it did accelerate along x


def test_no_window_or_no_setpoint_is_the_measured_state():
    state = ((1.0, 2.0, 3.0), (0.1, 0.2, 0.3), (0.01, 0.02, 0.03))
    assert predict_state(*state, 1.0, 1.0, [(0.0, (0, 0, 0), 20.0)], MODEL) == state
    assert predict_state(*state, 1.0, 1.1, [], MODEL) == state


def test_the_delay_estimate_is_the_median_round_trip_and_bounded():
    comp = DelayCompensator(MODEL)
    assert comp.round_trip_s == 0.0                         # nothing measured: nothing predicted
    for rtt in (0.10, 0.104, 0.6, 0.102, 0.098):            # one outlier (a burst of loss)
        comp.observe_round_trip(rtt)
    assert comp.round_trip_s == pytest.approx(0.102) and comp.downlink_s == pytest.approx(0.051)
    for _ in range(30):
        comp.observe_round_trip(0.5)
    assert comp.round_trip_s == pytest.approx(0.2)          # MAX_DELAY_S
    short = DelayCompensator(MODEL)
    short.observe_round_trip(0.004)                         # below MIN_DELAY_S: not compensated
    assert short.round_trip_s == 0.0
    fixed = DelayCompensator(MODEL, fixed_delay_s=0.08)
    fixed.observe_round_trip(0.01)
    assert fixed.round_trip_s == pytest.approx(0.08)
    fixed.sent(5.0, (0.0, 0.0, 0.0), 20.0)                  # acts 40 ms later: level, 20 N
    t1, p, v, _ = fixed.predict(5.0, (0, 0, 0), (0, 0, 0), (0.0, 0.0, 0.0))
    assert t1 == pytest.approx(5.08)
    # hover thrust before 5.04 s (the first setpoint stands for what acted before it), 20 N after
    assert v[2] == pytest.approx((20.0 / M - G) * 0.08, abs=1e-12)


# ---- the fast predictor against the plain one it replaced ----------------------------------------

def reference_predict_state(position, velocity, euler, t0_s, t1_s, setpoints, model, disturbance=(0.0, 0.0, 0.0),
                            substep_s=SUBSTEP_S):
    """predict_state as it was (commit 86aed59): lists per axis, one loop per equation."""
    p, v, eta = list(position), list(velocity), list(euler)
    if not setpoints or not t1_s > t0_s:
        return tuple(p), tuple(v), tuple(eta)
    m, g, tau, rate = model.mass_kg, model.gravity_mps2, model.attitude_time_constant_s, model.max_rate_rad_s

    def acceleration(thrust_n, euler):
        a = realised_acceleration(thrust_n, euler, m, g)
        return (a[0] + disturbance[0], a[1] + disturbance[1], a[2] + disturbance[2])
    k = 0
    while k + 1 < len(setpoints) and setpoints[k + 1][0] <= t0_s:
        k += 1
    t = t0_s
    a = acceleration(setpoints[k][2], eta)
    while t < t1_s - 1e-12:
        if k + 1 < len(setpoints) and setpoints[k + 1][0] <= t + 1e-12:
            while k + 1 < len(setpoints) and setpoints[k + 1][0] <= t + 1e-12:
                k += 1
            a = acceleration(setpoints[k][2], eta)
        h = min(substep_s, t1_s - t)
        if k + 1 < len(setpoints):
            h = min(h, setpoints[k + 1][0] - t)
        _, target, thrust = setpoints[k]
        decay = math.exp(-h / tau) if tau > 0.0 else 0.0
        cap = rate * h
        for i in range(3):
            error = target[i] - eta[i]
            if i == 2:
                error = wrap_angle(error)
            eta[i] += max(-cap, min(cap, (1.0 - decay) * error))
        a_next = acceleration(thrust, eta)
        for i in range(3):
            dv = 0.5 * h * (a[i] + a_next[i])
            p[i] += h * v[i] + h * h * (a[i] / 3.0 + a_next[i] / 6.0)
            v[i] += dv
        a, t = a_next, t + h
    return tuple(p), tuple(v), tuple(eta)


@pytest.mark.parametrize("seed", range(4))
def test_compensator_matches_the_plain_predictor_bit_for_bit_through_rising_and_falling_delays(seed):
    """Every step of a flight-like sequence (round trips jumping up and falling, then bimodal so
    that the median flips every few steps and the setpoints kept zigzag in t_apply, where a
    bisection would start elsewhere than the plain scan; a disturbance; yaw across ±π): the
    compensator's estimate is the sorted median, and its prediction is the plain predictor's on
    every setpoint kept, to the bit."""
    rng = np.random.default_rng(seed)
    model = VehicleModel(M, G, TAU, max_rate_rad_s=float(rng.uniform(1.0, 100.0)))
    comp, trips = DelayCompensator(model), []
    out_of_order = 0
    for k in range(400):
        level = (0.15 if (k // 60) % 2 else 0.02) if k < 200 else float(rng.choice([0.02, 0.18]))
        trip = float(level + rng.normal(0.0, 0.004))
        comp.observe_round_trip(trip)
        trips = (trips + [trip])[-25:]
        median = sorted(trips)[len(trips) // 2]
        assert comp.round_trip_s == (0.0 if median < MIN_DELAY_S else min(median, MAX_DELAY_S))
        t = 1.0 + 0.01 * k
        state = (tuple(rng.normal(0.0, 1.0, 3)), tuple(rng.normal(0.0, 0.5, 3)),
                 (*rng.normal(0.0, 0.2, 2), float(rng.uniform(-math.pi, math.pi))))
        disturbance = tuple(rng.normal(0.0, 0.3, 3))
        got = comp.predict(t, *state, disturbance)
        kept = list(comp._sent)
        out_of_order += any(b[0] < a[0] for a, b in zip(kept, kept[1:]))
        assert got == (t + comp.round_trip_s, *reference_predict_state(*state, t, t + comp.round_trip_s, kept,
                                                                       model, disturbance))
        comp.sent(t + comp.downlink_s, (*rng.normal(0.0, 0.3, 2), float(rng.uniform(-math.pi, math.pi))),
                  float(rng.uniform(5.0, 25.0)))
    assert out_of_order > 0                                    # the slow path was exercised too


# ---- the setting ---------------------------------------------------------------------------------

@pytest.mark.parametrize("value, expected", [("auto", "auto"), ("off", "off"), (0.1, 0.1), (0, 0.0)])
def test_the_setting_accepts_auto_off_and_seconds(value, expected):
    raw = yaml.safe_load(PAPER.read_text())
    raw["companion"]["delay_compensation"] = value
    assert mission_from_document(raw, "test").companion.delay_compensation == expected


@pytest.mark.parametrize("value", [0.5, -0.01, "sometimes", True, None])
def test_the_setting_refuses_anything_else_by_name(value):
    raw = yaml.safe_load(PAPER.read_text())
    raw["companion"]["delay_compensation"] = value
    with pytest.raises(MissionError, match="companion.delay_compensation"):
        mission_from_document(raw, "test")


# ---- TIMESYNC ------------------------------------------------------------------------------------

def test_timesync_round_trip_is_the_median_of_our_own_answered_requests():
    meter = RoundTripMeter()
    assert meter.round_trip_s is None
    for sent_s, rtt_s in ((1.0, 0.12), (2.0, 0.10), (3.0, 0.30)):
        meter.answer(meter.request(sent_s), sent_s + rtt_s)
    assert meter.round_trip_s == pytest.approx(0.12, abs=1e-9)
    meter.answer(123, 4.0)                                   # not our request: ignored
    meter.answer(meter.request(5.0), 7.0)                    # slower than max_rtt_s: ignored
    assert meter.round_trip_s == pytest.approx(0.12, abs=1e-9)


def test_the_lockstep_link_measures_both_transits(tmp_path):
    """Offline the round trip comes from the simulated messages' own transit, as TIMESYNC's does."""
    raw = yaml.safe_load(PAPER.read_text())
    raw["simulation"]["mavlink_link"] = {"delay_s": 0.03}
    result = fly(raw, tmp_path, duration_s=0.5)
    assert result.status is FlightStatus.COMPLETED
    for vehicle in (1, 2, 3):
        summary = json.loads((tmp_path / f"companion_{vehicle}.json").read_text())["delay_compensation"]
        assert summary["setting"] == "auto"
        assert 60.0 <= summary["round_trip_ms"] <= 64.0            # 2 x 30 ms + the 2 ms attitude grid


# ---- the fleet at 20 % loss + 50 ms each way, offline ---------------------------------------------

@pytest.fixture(scope="module")
def lossy_slow_start():
    raw = yaml.safe_load(PAPER.read_text())
    raw["simulation"]["mavlink_link"] = {"delay_s": 0.05, "drop_probability": 0.2}
    raw = perturbed_raw(raw, np.random.default_rng(12), Perturbation(track_frac=0.3, pair_frac=0.3,
                                                                     vel_err_mps=0.05))
    raw["simulation"]["mavlink_link"] = {"delay_s": 0.05, "drop_probability": 0.2}
    return raw


@pytest.mark.parametrize("setting", ["auto", "off"])
def test_fifty_ms_each_way_completes_compensated_and_breaches_without(lossy_slow_start, tmp_path, setting):
    raw = dict(lossy_slow_start, companion=dict(lossy_slow_start["companion"], delay_compensation=setting))
    result = fly(raw, tmp_path, duration_s=4.0)
    m = report.compute_metrics(tmp_path)
    if setting == "off":
        assert result.status is FlightStatus.BREACH and m["first_breach_t_s"] is not None
        return
    assert result.status is FlightStatus.COMPLETED, result.events[:3]
    assert m["first_breach_t_s"] is None and m["min_barrier_margin"] > 0.1
    assert m["min_separation_m"] > SEPARATION_FLOOR_M


# ---- OFFBOARD shown by the release (SITL start under loss and latency) -----------------------------

class SlowHeartbeatLink:
    """An AutopilotLink whose OFFBOARD request is still unanswered and whose HEARTBEATs lag."""

    def __init__(self):
        self.status, self.counters, self.latest = AutopilotStatus(armed=True), LinkCounters(), None
        self.release_ms = None

    def set_mode(self, main, sub=0, label=None):
        return Command(mavlink.MAV_CMD_DO_SET_MODE, (main, sub), label or "mode")    # not done yet

    def request_message(self, msg_id, label=None):
        return Command(mavlink.MAV_CMD_REQUEST_MESSAGE, (msg_id,), label or "request")


def test_the_release_shows_offboard_and_older_heartbeats_do_not_fail_it():
    link = SlowHeartbeatLink()
    offboard = Offboard(link, clock=lambda: 1.0)
    offboard.state, offboard._command = OffboardState.ENGAGING, link.set_mode(PX4_OFFBOARD)
    offboard.update()
    assert offboard.state is OffboardState.ENGAGING          # no ACK, no HEARTBEAT, no release
    link.release_ms = 3000                                  # sim_plant released the fleet
    offboard.update()
    assert offboard.state is OffboardState.ENGAGED
    offboard.update()                                       # the last HEARTBEAT (not OFFBOARD) is older
    assert offboard.state is OffboardState.ENGAGED
    link.status.heartbeats += 1                              # a new one, not in OFFBOARD: it left it
    offboard.update()
    assert offboard.state is OffboardState.FAILED
