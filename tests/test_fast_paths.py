"""The fast simulator paths against straightforward reference implementations kept here.

`ReferenceFleet`, `reference_attitude_torque` and `ReferenceAttitudeLoop` are the vectorised numpy
code of sim_plant/dynamics.py, control/attitude.py and control/filters.py as it was before the
fast paths (commit a2a1d6a), reduced to the behaviour under test and kept deliberately plain: one
derivative function (Eqs. 3-4 with errata E1, E2), one RK4, the ground / frozen / clip
bookkeeping, Eq. 30 and the command filter. The fast code (plain floats per vehicle for small
fleets, fused numpy for large ones) must give the same numbers (to 1e-12 relative) and the same
seeded random draws.
"""

import math

import numpy as np
import pytest

import sim_plant.dynamics as dynamics
from blf_companion.control import attitude as attitude_module
from blf_companion.control.attitude import InnerAttitudeLoop, attitude_torque
from blf_companion.control.barrier import GAP_FLOOR
from blf_companion.control.filters import CommandFilter
from sim_plant.dynamics import FleetParams, FleetState, QuadcopterFleet, SensorNoise, WindModel

RTOL = 1e-12
DT = 1e-3


# ---- reference dynamics (the pre-fast-path numpy code) ---------------------------------------

def reference_derivative(y, thrust_over_mass, torque_over_inertia, coupling, gravity, drag, wind):
    """dy/dt of the packed (12,N) state, Eqs. 3-4 (E1: sψ sφ; E2: a5 = (Ixx − Iyy)/Izz)."""
    s_phi, s_theta, s_psi = np.sin(y[6:9])
    c_phi, c_theta, c_psi = np.cos(y[6:9])
    out = np.empty_like(y)
    out[0:3] = y[3:6]
    out[3] = thrust_over_mass * (c_psi * s_theta * c_phi + s_psi * s_phi)
    out[4] = thrust_over_mass * (s_psi * s_theta * c_phi - c_psi * s_phi)
    out[5] = thrust_over_mass * (c_theta * c_phi) - gravity
    if drag is not None:
        out[3:6] -= drag * (y[3:6] - wind)
    out[6:9] = y[9:12]
    rate = y[9:12]
    out[9:12] = coupling.T * rate[[1, 0, 0]] * rate[[2, 2, 1]] + torque_over_inertia
    return out


class ReferenceFleet:
    """QuadcopterFleet as it was: numpy over the (12,N) state, same seeding and draw order."""

    def __init__(self, params, start, *, seed=None, wind=None, sensor_noise=None):
        n = params.n_vehicles
        self.p = params
        self.y = np.vstack([np.asarray(getattr(start, f), float).T
                            for f in ("position", "velocity", "euler", "euler_rate")])
        ground = params.ground_z_m
        self.time_ns = 0
        self.frozen = np.zeros(n, dtype=bool)
        self.on_ground = np.zeros(n, dtype=bool) if ground is None else self.y[2] <= ground
        self.thrust_clip_count = np.zeros(n, dtype=np.int64)
        self.torque_clip_count = np.zeros(n, dtype=np.int64)
        inertia = params.inertia_kgm2
        ixx, iyy, izz = inertia[:, 0], inertia[:, 1], inertia[:, 2]
        self.coupling = np.stack([(iyy - izz) / ixx, (izz - ixx) / iyy, (ixx - iyy) / izz], axis=-1)
        self.drag = None if params.drag_n_s_per_m == 0.0 else params.drag_n_s_per_m / params.mass_kg
        wind_seed, noise_seed = np.random.SeedSequence(seed).spawn(2)
        self.wind = wind
        self.wind_rng = np.random.default_rng(wind_seed)
        self.noise_rng = np.random.default_rng(noise_seed)
        self.wind_mean = np.zeros((3, 1)) if wind is None else np.reshape(wind.mean_mps, (3, 1))
        self.gust = (np.zeros((3, n)) if wind is None
                     else wind.gust_std_mps * self.wind_rng.standard_normal((3, n)))
        self.wind_now = self.wind_mean + self.gust
        self.noise_std = (None if sensor_noise is None
                          else np.repeat([sensor_noise.position_std_m, sensor_noise.velocity_std_mps,
                                          sensor_noise.attitude_std_rad,
                                          sensor_noise.rate_std_rad_s], 3)[:, None])

    def step(self, dt, thrust, torque):
        p = self.p
        thrust_used = np.minimum(np.maximum(thrust, 0.0), p.max_thrust_n)
        torque_used = np.minimum(np.maximum(torque, -p.max_torque_nm), p.max_torque_nm)
        moving = ~self.frozen
        self.thrust_clip_count += (thrust_used != thrust) & moving
        self.torque_clip_count += (torque_used != torque).any(axis=1) & moving
        resting = self.on_ground & (thrust_used <= p.mass_kg * p.gravity_mps2) & moving
        held = self.frozen | resting
        args = (thrust_used / p.mass_kg, torque_used.T / p.inertia_kgm2.T, self.coupling,
                p.gravity_mps2, self.drag, self.wind_now)
        y = self.y
        k1 = reference_derivative(y, *args)
        k2 = reference_derivative(y + 0.5 * dt * k1, *args)
        k3 = reference_derivative(y + 0.5 * dt * k2, *args)
        k4 = reference_derivative(y + dt * k3, *args)
        y_new = y + dt / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)
        y_new[:, held] = y[:, held]
        y_new[3:8, resting] = 0.0
        y_new[9:12, resting] = 0.0
        if p.ground_z_m is not None:
            below = moving & (y_new[2] < p.ground_z_m)
            y_new[2, below] = p.ground_z_m
            y_new[5, below] = np.maximum(y_new[5, below], 0.0)
            self.on_ground = np.where(moving, resting | below, self.on_ground)
        self.y = y_new
        self.time_ns += round(dt * 1e9)
        if self.wind is not None:
            decay = math.exp(-dt / self.wind.gust_tau_s)
            noise_std = self.wind.gust_std_mps * math.sqrt(1.0 - decay * decay)
            self.gust = self.gust * decay + noise_std * self.wind_rng.standard_normal(self.gust.shape)
            self.wind_now = self.wind_mean + self.gust

    def fields(self, y=None):
        y = self.y if y is None else y
        return y[0:3].T, y[3:6].T, y[6:9].T, y[9:12].T

    def measure(self):
        if self.noise_std is None:
            return self.fields()
        return self.fields(self.y + self.noise_std * self.noise_rng.standard_normal(self.y.shape))


FIELDS = ("position", "velocity", "euler", "euler_rate")


def assert_close(got, expected, rtol=RTOL, err_msg=""):
    """Equal to `rtol` relative to each value or, for values near zero that come out of
    cancellations of O(scale) terms, to `rtol` times the largest magnitude in the array."""
    expected = np.asarray(expected)
    assert np.shape(got) == expected.shape
    np.testing.assert_allclose(got, expected, rtol=rtol, atol=rtol * np.max(np.abs(expected), initial=0.0),
                               err_msg=err_msg)


def assert_same_state(fast_state, reference_fields, rtol=RTOL):
    for name, expected in zip(FIELDS, reference_fields):
        got = getattr(fast_state, name)
        assert got.dtype == np.float64
        assert_close(got, expected, rtol, name)


def mixed_params(n, rng, *, ground=None, drag=0.0):
    """N different vehicles (masses, inertias, limits) so per-vehicle constants are exercised."""
    mass = rng.uniform(0.5, 2.0, n)
    inertia = np.column_stack([rng.uniform(0.005, 0.02, n), rng.uniform(0.005, 0.02, n),
                               rng.uniform(0.01, 0.04, n)])
    return FleetParams(mass_kg=mass, inertia_kgm2=inertia, max_thrust_n=2.0 * 9.81 * mass,
                       max_torque_nm=np.column_stack([rng.uniform(0.05, 0.3, n)] * 2
                                                     + [rng.uniform(0.02, 0.1, n)]),
                       gravity_mps2=9.81, ground_z_m=ground, drag_n_s_per_m=drag)


def random_start(n, rng, ground=None):
    position = np.column_stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(0.0, 3.0, n)])
    if ground is not None:
        position[: n // 3 + 1, 2] = ground           # some start on the ground
    return FleetState(position, rng.normal(0, 1, (n, 3)), rng.normal(0, 0.4, (n, 3)),
                      rng.normal(0, 1.5, (n, 3)))


@pytest.fixture(params=["floats", "arrays"])
def path(request, monkeypatch):
    """Force the plain-float per-vehicle path or the numpy path whatever the fleet size."""
    monkeypatch.setattr(dynamics, "SCALAR_MAX_VEHICLES", 10 ** 6 if request.param == "floats" else 0)
    return request.param


@pytest.mark.parametrize("n", [1, 3, 11])
@pytest.mark.parametrize("features", ["plain", "ground_wind_noise"])
def test_fleet_step_matches_reference_with_clips_ground_frozen_wind_and_noise(path, n, features):
    rng = np.random.default_rng(100 + n)
    with_extras = features != "plain"
    ground = 0.0 if with_extras else None
    params = mixed_params(n, rng, ground=ground, drag=0.3 if with_extras else 0.0)
    start = random_start(n, rng, ground)
    kwargs = {}
    if with_extras:
        kwargs = {"wind": WindModel((1.0, -0.5, 0.2), 0.8, 0.3),
                  "sensor_noise": SensorNoise(0.01, 0.02, 0.003, 0.05)}
    fast = QuadcopterFleet(params, start, seed=7, **kwargs)
    ref = ReferenceFleet(params, start, seed=7, **kwargs)
    assert fast._scalar == (path == "floats")
    weight = params.mass_kg * params.gravity_mps2
    touched_down = 0                                 # steps with a vehicle on the ground
    for k in range(1500):
        # Thrust from nothing (negative: clipped at 0) to above the limit; torques past ±max.
        thrust = weight * rng.uniform(-0.3, 2.6, n)
        if k % 400 < 150:
            thrust = 0.5 * weight                    # fall: vehicles hit the ground and rest
        torque = params.max_torque_nm * rng.uniform(-1.5, 1.5, (n, 3))
        if k == 300:
            mask = rng.uniform(size=n) < 0.5
            fast.frozen = mask
            ref.frozen = mask.copy()
        if k == 700:
            fast.frozen = np.zeros(n, dtype=bool)
            ref.frozen = np.zeros(n, dtype=bool)
        fast.step(DT, thrust, torque)
        ref.step(DT, thrust, torque)
        assert fast.time() == ref.time_ns / 1e9
        np.testing.assert_array_equal(fast.on_ground, ref.on_ground)
        np.testing.assert_array_equal(fast.thrust_clip_count, ref.thrust_clip_count)
        np.testing.assert_array_equal(fast.torque_clip_count, ref.torque_clip_count)
        touched_down += bool(ref.on_ground.any())
        if k % 10 == 0:
            assert_same_state(fast.state, ref.fields())
            assert_same_state(fast.measure(), ref.measure())
            np.testing.assert_array_equal(fast.wind_mps, ref.wind_now.T)
    assert_same_state(fast.state, ref.fields())
    # The run went through what it is meant to exercise.
    assert fast.thrust_clip_count.min() > 0 and fast.torque_clip_count.min() > 0
    if with_extras:
        assert touched_down > 100


def test_float_and_array_paths_agree_on_a_large_fleet(monkeypatch):
    """100 vehicles (the SITL's largest fleet): the numpy path, and the float path forced on it."""
    rng = np.random.default_rng(5)
    n = 100
    params = mixed_params(n, rng, ground=0.0, drag=0.2)
    start = random_start(n, rng, 0.0)
    wind = WindModel((0.5, 0.5, 0.0), 0.5, 1.0)
    assert n > dynamics.SCALAR_MAX_VEHICLES
    arrays = QuadcopterFleet(params, start, seed=3, wind=wind)
    ref = ReferenceFleet(params, start, seed=3, wind=wind)
    monkeypatch.setattr(dynamics, "SCALAR_MAX_VEHICLES", 10 ** 6)
    floats = QuadcopterFleet(params, start, seed=3, wind=wind)
    assert floats._scalar and not arrays._scalar
    weight = params.mass_kg * params.gravity_mps2
    for _ in range(200):
        thrust = weight * rng.uniform(0.0, 2.2, n)
        torque = params.max_torque_nm * rng.uniform(-1.2, 1.2, (n, 3))
        for fleet in (arrays, floats, ref):
            fleet.step(DT, thrust, torque)
    assert_same_state(arrays.state, ref.fields())
    assert_same_state(floats.state, ref.fields())
    for fleet in (arrays, floats):
        np.testing.assert_array_equal(fleet.on_ground, ref.on_ground)
        np.testing.assert_array_equal(fleet.torque_clip_count, ref.torque_clip_count)


def test_float_path_state_and_measure_are_fresh_arrays(path):
    fleet = QuadcopterFleet(mixed_params(3, np.random.default_rng(1)),
                            random_start(3, np.random.default_rng(2)))
    first = fleet.state
    first.position[:] = 99.0
    first.euler_rate[:] = 99.0
    second = fleet.state
    assert not np.any(second.position == 99.0) and not np.any(second.euler_rate == 99.0)
    for name in FIELDS:
        assert getattr(second, name).shape == (3, 3)
        assert getattr(second, name).flags.c_contiguous
    fleet.step(DT, np.zeros(3), np.zeros((3, 3)))
    assert not np.array_equal(fleet.state.position, second.position)   # a snapshot, not a view


@pytest.mark.parametrize("bad", ["nan_thrust", "inf_torque"])
def test_rejected_input_leaves_the_state_untouched(path, bad):
    n = 3
    fleet = QuadcopterFleet(mixed_params(n, np.random.default_rng(1)),
                            random_start(n, np.random.default_rng(2)))
    before = fleet.state
    thrust, torque = np.full(n, 100.0), np.full((n, 3), 10.0)        # would be clipped
    if bad == "nan_thrust":
        thrust[2] = math.nan
    else:
        torque[2, 1] = math.inf
    with pytest.raises(ValueError, match="finite"):
        fleet.step(DT, thrust, torque)
    assert_same_state(fleet.state, [getattr(before, f) for f in FIELDS], rtol=0.0)
    assert fleet.thrust_clip_count.sum() == 0 and fleet.torque_clip_count.sum() == 0
    assert fleet.time() == 0.0


# ---- reference attitude loop (Eq. 30 behind the command filter, the pre-fast-path code) -------

def reference_attitude_torque(euler, rate, ref, ref_rate, ref_acc, inertia, k7, k8, omega):
    """Eq. 30: τ = I(−f2 + α̇8 − B7 e7 − k8 z8), α8 = η̇_d − k7 e7/B7, z8 = η̇ − α8, gap floored."""
    euler, rate, inertia = (np.asarray(a, dtype=float) for a in (euler, rate, inertia))
    e7 = euler - ref
    e7[:, 2] = (e7[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
    e7_dot = rate - ref_rate
    d7 = np.sqrt(np.sum(e7 * e7, axis=-1))
    gap = omega - d7
    breach = gap <= GAP_FLOOR * omega
    gap = np.maximum(gap, GAP_FLOOR * omega)
    inv_b7 = (gap / omega) ** 3
    d7_dot = np.sum(e7 * e7_dot, axis=-1) / np.where(d7 > 0.0, d7, 1.0)
    inv_b7_dot = np.where(breach, 0.0, -3.0 * gap * gap * d7_dot / omega ** 3)
    alpha8 = ref_rate - k7 * e7 * inv_b7[:, None]
    alpha8_dot = ref_acc - k7 * (e7_dot * inv_b7[:, None] + e7 * inv_b7_dot[:, None])
    ixx, iyy, izz = inertia.T
    f2 = np.column_stack([(iyy - izz) / ixx * rate[:, 1] * rate[:, 2],
                          (izz - ixx) / iyy * rate[:, 0] * rate[:, 2],
                          (ixx - iyy) / izz * rate[:, 0] * rate[:, 1]])         # E2
    torque = inertia * (-f2 + alpha8_dot - e7 / inv_b7[:, None] - k8 * (rate - alpha8))
    return torque, (omega - d7) / omega, breach


class ReferenceAttitudeLoop:
    """InnerAttitudeLoop as it was: setpoint hold, Farrell's command filter, Eq. 30."""

    def __init__(self, inertia, k7, k8, omega, wn, zeta, max_rate, max_acc, start, max_hold=0.1):
        n = len(inertia)
        self.inertia, self.k7, self.k8, self.omega = np.array(inertia, float), k7, k8, omega
        self.wn, self.zeta, self.max_rate, self.max_acc = wn, zeta, np.asarray(max_rate), np.asarray(max_acc)
        self.max_hold = max_hold
        self.setpoint, self.rate_ff, self.setpoint_time = start.copy(), np.zeros((n, 3)), np.zeros(n)
        self.value, self.rate, self.acc = start.copy(), np.zeros((n, 3)), np.zeros((n, 3))
        self.reference, self.margin, self.breach = start.copy(), np.ones(n), np.zeros(n, dtype=bool)

    def set_target(self, index, euler, rate_ff, t):
        self.setpoint[index], self.rate_ff[index], self.setpoint_time[index] = euler, rate_ff, t

    def reset(self, index, euler):
        self.setpoint[index] = euler
        self.rate_ff[index] = 0.0
        self.value[index], self.rate[index], self.acc[index] = euler, 0.0, 0.0

    def step(self, dt, t, euler, rate):
        hold = np.clip(t - self.setpoint_time, 0.0, self.max_hold)[:, None]
        command = self.setpoint + self.rate_ff * hold
        unwrapped = self.value + ((command - self.value + np.pi) % (2.0 * np.pi) - np.pi)
        command = np.where([False, False, True], unwrapped, command)
        rate_cmd = np.clip(self.wn / (2.0 * self.zeta) * (command - self.value) + self.rate_ff,
                           -self.max_rate, self.max_rate)
        self.acc = np.clip(2.0 * self.zeta * self.wn * (rate_cmd - self.rate), -self.max_acc, self.max_acc)
        ref, ref_rate = self.value, self.rate
        self.value, self.rate = ref + dt * ref_rate, ref_rate + dt * self.acc
        torque, self.margin, self.breach = reference_attitude_torque(
            euler, rate, ref, ref_rate, self.acc, self.inertia, self.k7, self.k8, self.omega)
        self.reference = ref
        return torque


@pytest.fixture(params=["floats", "arrays"])
def attitude_path(request, monkeypatch):
    """Force the inner loop's plain-float path or its numpy path whatever the fleet size."""
    monkeypatch.setattr(attitude_module, "SCALAR_MAX_VEHICLES", 10 ** 6 if request.param == "floats" else 0)
    return request.param


def limits(kind, n, inertia):
    if kind == "scalar":
        return math.radians(300.0), 400.0
    if kind == "per_axis":
        return np.array([4.0, 5.0, 3.0]), np.array([300.0, 250.0, 60.0])
    return np.full((n, 3), math.radians(300.0)), 0.9 * np.array([3.0, 3.0, 0.75]) / inertia


@pytest.mark.parametrize("n", [1, 3, 14])
@pytest.mark.parametrize("limit_kind", ["scalar", "per_axis", "per_vehicle", "none"])
def test_inner_loop_matches_reference_through_wraps_limits_resets_and_breaches(attitude_path, n, limit_kind):
    rng = np.random.default_rng(20 + n)
    inertia = np.column_stack([rng.uniform(0.008, 0.02, n), rng.uniform(0.008, 0.02, n),
                               rng.uniform(0.015, 0.04, n)])
    start = np.column_stack([rng.normal(0, 0.1, (n, 2)), rng.uniform(-math.pi, math.pi, n)])
    if limit_kind == "none":
        kwargs, (max_rate, max_acc) = {}, (np.inf, np.inf)
    else:
        max_rate, max_acc = limits(limit_kind, n, inertia)
        kwargs = {"max_rate_rad_s": max_rate, "max_acc_rad_s2": max_acc}
    fast = InnerAttitudeLoop(inertia, 60.0, 60.0, 1.5, 80.0, 0.9, initial_euler=start, **kwargs)
    ref = ReferenceAttitudeLoop(inertia, 60.0, 60.0, 1.5, 80.0, 0.9, max_rate, max_acc, start)
    eta = start + rng.normal(0, 0.05, (n, 3))
    rate = rng.normal(0, 0.5, (n, 3))
    breaches = 0
    for k in range(600):
        t = 0.002 * k
        if k % 50 == 0:     # new setpoints, some across yaw ±π, some large (limits, breach)
            index = rng.uniform(size=n) < 0.7
            target = np.column_stack([rng.normal(0, 0.4, (n, 2)), rng.choice([-3.1, 3.1, 0.0], n)])
            if k == 300:
                target[:, 0] += 2.0 * np.sign(rng.normal(size=n))    # a large step
                eta[0, 0] += 2.0                 # a knock: ‖e7‖ beyond Ω7 = 1.5 rad (breach)
            ff = rng.normal(0, 1.0, (n, 3))
            fast.set_target(index, target[index], ff[index], t - 0.01)
            ref.set_target(index, target[index], ff[index], t - 0.01)
        if k == 450:
            mask = rng.uniform(size=n) < 0.5
            fast.reset(mask, eta[mask])
            ref.reset(mask, eta[mask])
        torque = fast.step(0.002, t, eta, rate)
        expected = ref.step(0.002, t, eta, rate)
        assert torque.shape == (n, 3) and torque.dtype == np.float64
        assert_close(torque, expected, err_msg=f"torque, step {k}")
        assert_close(fast.reference, ref.reference, err_msg="reference")
        assert_close(fast.margin, ref.margin, err_msg="margin")
        np.testing.assert_array_equal(fast.breach, ref.breach)
        assert fast.breach.dtype == bool and fast.margin.shape == (n,)
        for name in ("value", "rate", "acc"):
            assert_close(getattr(fast.filter, name), getattr(ref, name), err_msg=name)
        breaches += int(ref.breach.sum())
        # Close the loop on Eq. 9 loosely (clipped torques) so the errors stay varied.
        rate = rate + 0.002 * np.clip(torque, -3.0, 3.0) / inertia
        eta = eta + 0.002 * rate
    assert breaches > 0                       # the barrier's clamped branch was exercised


def test_inner_loop_outputs_are_fresh_arrays_that_later_steps_do_not_touch(attitude_path):
    n = 3
    inertia = np.tile([0.01152, 0.01152, 0.0218], (n, 1))
    loop = InnerAttitudeLoop(inertia, 60.0, 60.0, 1.5, 80.0, 0.9, max_rate_rad_s=5.0)
    loop.set_target(slice(None), np.full((n, 3), 0.2), np.zeros((n, 3)), 0.0)
    torque = loop.step(0.002, 0.0, np.zeros((n, 3)), np.zeros((n, 3)))
    kept = (torque.copy(), loop.reference.copy(), loop.filter.value.copy(), loop.filter.acc.copy())
    reference, value, acc = loop.reference, loop.filter.value, loop.filter.acc
    torque[1] = 0.0                                     # what the autopilot does to idle vehicles
    np.testing.assert_array_equal(loop.filter.value, kept[2])
    loop.step(0.002, 0.002, np.zeros((n, 3)), np.zeros((n, 3)))
    np.testing.assert_array_equal(reference, kept[1])
    np.testing.assert_array_equal(value, kept[2])
    np.testing.assert_array_equal(acc, kept[3])
    assert loop.reference is value                      # η_d tracked at this step = the filter's state
    loop.reset(0, [0.5, 0.5, 0.5])                       # writes the filter's new state only
    np.testing.assert_array_equal(value, kept[2])
    assert loop.filter.value[0].tolist() == [0.5, 0.5, 0.5]


@pytest.mark.parametrize("shape", [(4,), (5, 3), (2, 3, 3)])
def test_command_filter_matches_reference_for_any_shape(shape):
    rng = np.random.default_rng(len(shape))
    wn, zeta, dt = 40.0, 0.8, 0.002
    max_rate, max_acc = rng.uniform(0.5, 3.0, shape[-1:]), 60.0
    angle_axes = None if shape == (4,) else [False, True, True]
    f = CommandFilter(np.zeros(shape), wn, zeta, max_rate=max_rate, max_acc=max_acc,
                      angle_axes=angle_axes)
    value, rate = np.zeros(shape), np.zeros(shape)
    for k in range(300):
        command, command_rate = rng.uniform(-4.0, 4.0, shape), rng.normal(0, 1, shape)
        if angle_axes is not None:
            unwrapped = value + ((command - value + np.pi) % (2.0 * np.pi) - np.pi)
            command_used = np.where(angle_axes, unwrapped, command)
        else:
            command_used = command
        rate_cmd = np.clip(wn / (2.0 * zeta) * (command_used - value) + command_rate, -max_rate, max_rate)
        acc = np.clip(2.0 * zeta * wn * (rate_cmd - rate), -max_acc, max_acc)
        got = f.update(dt, command, command_rate)
        for g, e in zip(got, (value, rate, acc)):
            assert_close(g, e)
        value, rate = value + dt * rate, rate + dt * acc


def test_attitude_torque_matches_reference_including_breach_and_zero_error():
    rng = np.random.default_rng(9)
    n = 50
    euler = rng.normal(0, 0.8, (n, 3))
    ref = euler + rng.normal(0, 0.6, (n, 3))
    ref[0] = euler[0]                                   # e7 = 0: ḋ7's guarded 0/0
    ref[1, 0] = euler[1, 0] + 2.0                        # beyond Ω7: clamped gap, breach
    args = (euler, rng.normal(0, 2, (n, 3)), ref, rng.normal(0, 2, (n, 3)), rng.normal(0, 20, (n, 3)),
            np.column_stack([rng.uniform(0.01, 0.02, (n, 2)), rng.uniform(0.02, 0.04, n)]), 60.0, 50.0, 1.5)
    out = attitude_torque(*args)
    torque, margin, breach = reference_attitude_torque(*args)
    assert_close(out.torque_nm, torque)
    assert_close(out.margin, margin)
    np.testing.assert_array_equal(out.breach, breach)
    assert breach[1] and not breach[0]


def test_attitude_torque_takes_one_vehicle_as_3_vectors():
    args = ([0.1, 0.2, 3.0], [0.3, -0.2, 0.1], [0.0, 0.1, -3.1], [0.1, 0.0, 0.2], [1.0, -2.0, 0.5],
            [0.01, 0.012, 0.02], 60.0, 50.0, 1.5)
    out = attitude_torque(*args)
    torque, margin, breach = reference_attitude_torque(*(np.atleast_2d(a) if isinstance(a, list) else a
                                                         for a in args))
    assert out.torque_nm.shape == (3,) and np.shape(out.margin) == () and np.shape(out.breach) == ()
    assert_close(out.torque_nm, torque[0])
    assert_close(out.margin, margin[0])
    assert out.breach == breach[0]
    knocked = attitude_torque([2.0, 0.0, 0.0], *args[1:])                 # ‖e7‖ ≥ Ω7: clamped
    assert knocked.breach and np.all(np.isfinite(knocked.torque_nm))


def test_closed_loop_of_fleet_and_inner_loop_matches_the_reference_pair(path, attitude_path):
    """The offline simulator's inner cycle (500 Hz Eq. 30, 1 kHz RK4) for 2 s: fast vs reference."""
    rng = np.random.default_rng(11)
    n = 3
    params = FleetParams.uniform(n, mass_kg=1.47, inertia_kgm2=[0.01152, 0.01152, 0.0218],
                                 max_thrust_n=30.0, max_torque_nm=[3.0, 3.0, 0.75], gravity_mps2=9.8)
    start = FleetState.at_rest([[0, 3.9, 0.0], [0, 3.9, 0.5], [0, 3.9, 1.0]])
    inertia = params.inertia_kgm2
    max_acc = 0.9 * params.max_torque_nm / inertia
    fleet, fleet_ref = QuadcopterFleet(params, start, seed=1), ReferenceFleet(params, start, seed=1)
    loop = InnerAttitudeLoop(inertia, 60.0, 60.0, 1.5, 80.0, 0.9, max_rate_rad_s=math.radians(300),
                             max_acc_rad_s2=max_acc, initial_euler=start.euler)
    loop_ref = ReferenceAttitudeLoop(inertia, 60.0, 60.0, 1.5, 80.0, 0.9, math.radians(300), max_acc,
                                     start.euler.copy())
    thrust = np.full(n, 1.47 * 9.8)
    for step in range(2000):
        t = step * DT
        if step % 10 == 0:                          # 100 Hz setpoints
            target = np.column_stack([0.3 * np.sin(2.0 * t + np.arange(n)), rng.normal(0, 0.1, n),
                                      np.full(n, 3.0 * t)])
            loop.set_target(slice(None), target, np.zeros((n, 3)), t)
            loop_ref.set_target(slice(None), target, np.zeros((n, 3)), t)
        if step % 2 == 0:                           # 500 Hz inner loop on the true state
            truth = fleet.state
            torque = loop.step(0.002, t, truth.euler, truth.euler_rate)
            torque_ref = loop_ref.step(0.002, t, *fleet_ref.fields()[2:])
        fleet.step(DT, thrust, torque)
        fleet_ref.step(DT, thrust, torque_ref)
    assert np.abs(fleet_ref.y[6:9]).max() > 0.1          # it did fly something
    assert_same_state(fleet.state, fleet_ref.fields(), rtol=1e-10)


# ---- reference autopilot step (the pre-fast-path FleetAutopilot.step and fail-safes) ----------

from sim_plant.autopilot import AutopilotParams, FleetAutopilot, FlightMode, position_control  # noqa: E402
from sim_plant.cli import DEFAULT_ATTITUDE, ground_fleet  # noqa: E402


class ReferenceAutopilot(FleetAutopilot):
    """FleetAutopilot with its step and fail-safe checks as they were (every mask computed,
    IntEnum comparisons, no all-OFFBOARD shortcut)."""

    def step(self, dt, t, position, velocity, euler, euler_rate, on_ground):
        self.position, self.velocity, self.euler = position, velocity, euler
        self.on_ground = on_ground
        if self._sp_pending.any():
            self._convert_pending_setpoints()
        self._run_failsafes(t)
        offboard = self.armed & (self.mode == FlightMode.OFFBOARD)
        guided = self.armed & ~offboard
        idle = guided & on_ground & (self.mode != FlightMode.AUTO_TAKEOFF)
        guided &= ~idle
        thrust = np.zeros(self.n)
        if offboard.any():
            thrust[offboard] = self.offboard_thrust_n[offboard]
            self.loop.set_target(offboard, self.offboard_euler[offboard],
                                 self.offboard_rate_ff[offboard], self.offboard_time[offboard])
        if guided.any():
            pc_thrust, pc_euler = position_control(
                position[guided], velocity[guided], self.target_yaw[guided],
                self.target_position[guided], self.mode[guided] == FlightMode.AUTO_LAND,
                self.mass[guided], self.max_thrust[guided], self.gravity, self.params)
            thrust[guided] = pc_thrust
            self.loop.set_target(guided, pc_euler, 0.0, t)
        resting = ~(offboard | guided)
        if resting.any():
            self.loop.reset(resting, euler[resting])
        torque = self.loop.step(dt, t, euler, euler_rate)
        torque[resting] = 0.0
        self.thrust_n, self.torque_nm = thrust, torque
        return thrust, torque

    def _run_failsafes(self, t):
        p = self.params
        mode = self.mode
        lost = (mode == FlightMode.OFFBOARD) & (t - self.last_setpoint_s > p.offboard_loss_timeout_s)
        for i in np.flatnonzero(lost):
            self._enter(i, t, FlightMode.AUTO_LOITER, "setpoint loss")
            self.failsafe[i] = True
            self.failsafe_since[i] = t
        give_up = self.failsafe & (mode == FlightMode.AUTO_LOITER) & (t - self.failsafe_since >= p.failsafe_land_after_s)
        for i in np.flatnonzero(give_up):
            self._enter(i, t, FlightMode.AUTO_LAND, "fail-safe")
            self.failsafe[i] = True
        reached = (mode == FlightMode.AUTO_TAKEOFF) & (
            np.abs(self.position[:, 2] - self.target_position[:, 2]) < p.takeoff_tolerance_m)
        for i in np.flatnonzero(reached):
            self._enter(i, t, FlightMode.AUTO_LOITER, "takeoff complete", hold_here=False)
        landing = self.armed & (mode == FlightMode.AUTO_LAND) & self.on_ground
        self.landed_since[~landing] = np.nan
        self.landed_since[landing & np.isnan(self.landed_since)] = t
        for i in np.flatnonzero(landing & (t - self.landed_since >= p.land_disarm_delay_s)):
            self.armed[i] = False
            self.landed_since[i] = np.nan


def test_autopilot_step_matches_reference_through_takeoff_offboard_failsafe_land_and_disarm():
    """Four vehicles through every branch of the step: disarmed (resting), idle on the ground,
    takeoff, Hold, all in OFFBOARD (the shortcut), setpoint loss → fail-safe Hold → LAND →
    landed → disarmed, commanded LAND; outputs and mode bookkeeping compared every step."""
    n = 4
    fleet, _, _ = ground_fleet(n, 0, DEFAULT_ATTITUDE)
    params = AutopilotParams(offboard_loss_timeout_s=0.3, failsafe_land_after_s=0.4,
                             land_disarm_delay_s=0.5, takeoff_altitude_m=1.0)
    start = fleet.state
    pilots = []
    for cls in (FleetAutopilot, ReferenceAutopilot):
        _, loop, _ = ground_fleet(n, 0, DEFAULT_ATTITUDE)
        p = fleet.params
        pilots.append(cls(p.mass_kg, p.max_thrust_n, p.gravity_mps2, start.position, start.euler,
                          fleet.on_ground, loop, params))
    fast, ref = pilots
    hover = float(p.mass_kg[0] * p.gravity_mps2 / p.max_thrust_n[0])
    seen = set()
    all_offboard_steps = 0
    touchdown = None                                        # step vehicle 2 first landed in LAND
    for k in range(4500):                                   # 9 s at 500 Hz
        t = 0.002 * k
        for pilot in pilots:                                # the same commands to both
            if k == 0:
                for i in (0, 1, 2):
                    pilot.arm(i, t, True)
                for i in (0, 1):
                    pilot.takeoff(i, t, None)
            if k == 100:
                pilot.arm(3, t, True)
                pilot.takeoff(2, t, None)
                pilot.takeoff(3, t, None)
            if k >= 250 and k % 10 == 0:                    # 50 Hz setpoints, vehicle 1 stops at 3 s
                for i in range(n):
                    if i != 1 or t < 3.0:
                        roll = 0.05 * math.sin(3.0 * t + i)
                        q = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
                        pilot.attitude_target(i, t, 0, q, (0.1, -0.1, 0.05), hover + 0.02 * math.sin(t), None)
            if k == 900:
                for i in range(n):
                    assert pilot.set_mode(i, t, FlightMode.OFFBOARD)[1] == ""
            if k == 2000:
                pilot.land(2, t)
            if touchdown is not None and k == touchdown + 50:   # Hold on the ground, then land:
                pilot.set_mode(2, t, FlightMode.AUTO_LOITER)   # the disarm delay starts again
            if touchdown is not None and k == touchdown + 100:
                pilot.land(2, t)
        s = fleet.state
        on_ground = fleet.on_ground
        thrust, torque = fast.step(0.002, t, s.position, s.velocity, s.euler, s.euler_rate, on_ground)
        thrust_ref, torque_ref = ref.step(0.002, t, s.position, s.velocity, s.euler, s.euler_rate,
                                          on_ground)
        assert_close(thrust, thrust_ref, err_msg=f"thrust, step {k}")
        assert_close(torque, torque_ref, err_msg=f"torque, step {k}")
        for name in ("mode", "armed", "failsafe", "failsafe_since", "landed_since", "target_position",
                     "target_yaw"):
            np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
        assert fast.thrust_n is thrust and fast.torque_nm is torque
        assert_close(fast.loop.reference, ref.loop.reference)
        seen.update(zip(range(n), fast.mode.tolist(), fast.armed.tolist()))
        if touchdown is None and on_ground[2] and fast.mode[2] == int(FlightMode.AUTO_LAND):
            touchdown = k
        all_offboard_steps += bool(np.all(fast.armed & (fast.mode == int(FlightMode.OFFBOARD))))
        for _ in range(2):
            fleet.step(0.001, thrust_ref, torque_ref)
    assert all_offboard_steps > 500
    assert (1, int(FlightMode.AUTO_LAND), True) in seen and not fast.armed[1]   # fail-safe land, disarmed
    assert (2, int(FlightMode.AUTO_LAND), True) in seen and not fast.armed[2]   # commanded land, disarmed
    assert touchdown is not None and (2, int(FlightMode.AUTO_LOITER), True) in seen
    assert (3, int(FlightMode.AUTO_LOITER), False) in seen                       # disarmed on the ground
    assert fast.flight_mode(0) == FlightMode.OFFBOARD and fast.armed[0]


@pytest.mark.parametrize("pending", [1, 12, 13, 30])
def test_setpoint_conversion_in_floats_and_in_numpy_agree(monkeypatch, pending):
    """SET_ATTITUDE_TARGETs to Euler targets and feed-forward: the per-vehicle float path (a few
    setpoints in a step) and the numpy one (many) give the same numbers, attitude-ignored included."""
    import sim_plant.autopilot as autopilot_module
    from sim_plant.autopilot import TYPEMASK_ATTITUDE_IGNORE
    rng = np.random.default_rng(7)
    n = 30
    quats = rng.normal(size=(n, 4))
    quats[::5] = [[math.cos(0.7), 0.0, math.sin(0.7), 0.0]] * len(quats[::5])   # pitch 80 deg
    quats /= np.linalg.norm(quats, axis=1)[:, None]
    rates = rng.uniform(-3.0, 3.0, (n, 3))
    results = []
    for few in (n, 0):                                   # every count in floats / every count in numpy
        monkeypatch.setattr(autopilot_module, "FEW_SETPOINTS", few)
        fleet, loop, _ = ground_fleet(n, 0, DEFAULT_ATTITUDE)
        p, start = fleet.params, fleet.state
        euler = rng.uniform(-0.5, 0.5, (n, 3)) if not results else results[0][2]
        ap = FleetAutopilot(p.mass_kg, p.max_thrust_n, p.gravity_mps2, start.position, euler,
                            fleet.on_ground, loop, AutopilotParams())
        ap.euler = euler
        for i in range(pending):
            mask = TYPEMASK_ATTITUDE_IGNORE if i % 4 == 3 else 0
            assert ap.attitude_target(i, 0.0, mask, quats[i].tolist(), rates[i].tolist(), 0.5, [0.0] * 3) is None
        ap._convert_pending_setpoints()
        results.append((ap.offboard_euler.copy(), ap.offboard_rate_ff.copy(), euler))
    (euler_f, ff_f, _), (euler_a, ff_a, _) = results
    np.testing.assert_allclose(euler_f, euler_a, rtol=RTOL, atol=1e-15)
    np.testing.assert_allclose(ff_f, ff_a, rtol=RTOL, atol=1e-15)
    assert np.abs(ff_f[:pending]).max() > 0.1                # the setpoints did arrive


def test_command_filter_on_a_scalar_state_with_an_angle_axis():
    f = CommandFilter(3.0, 40.0, 0.8, angle_axes=[True])
    value, rate, acc = f.update(0.002, -3.0)            # −3 is 2π − 6 ≈ 0.28 rad ahead of 3
    assert float(value) == 3.0 and float(rate) == 0.0
    expected = 2.0 * 0.8 * 40.0 * (40.0 / (2.0 * 0.8) * ((-3.0 - 3.0 + math.pi) % (2.0 * math.pi) - math.pi))
    assert float(np.ravel(acc)[0]) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("n", [3, 30])
def test_plant_log_rows_are_the_per_vehicle_rows_byte_for_byte(tmp_path, n):
    """FleetSim's fleet-at-once plant rows against the per-vehicle way they were written (np.clip,
    np.any over the axes, one column_stack, each row formatted by CsvLog from a list): the same
    file bytes, clipped thrust and saturated torques included."""
    from blf_companion.runlog import PLANT_COLUMNS, CsvLog
    from sim_plant.fleet_sim import FleetSim
    fleet, loop, _ = ground_fleet(n, 0, DEFAULT_ATTITUDE)
    sim = FleetSim(fleet, loop, list(range(1, n + 1)), physics_hz=500.0, attitude_hz=500.0,
                   log_dir=tmp_path / "fast")
    for i in range(n):
        sim.execute(i, 400, (1, 0, 0, 0, 0, 0, 0))            # arm
        sim.execute(i, 22, (0, 0, 0, 0, 0, 0, 2.0))           # take off to 2 m above home
    sim.release(0.0, "test")
    sim._next_log_s = math.inf                                # rows only where this test writes them
    reference = [CsvLog(tmp_path / f"reference_{i}.csv", PLANT_COLUMNS) for i in range(n)]
    rng = np.random.default_rng(n)
    for k in range(60):
        sim.step()
        ap = sim.autopilot
        if k % 3 == 0:                                        # out-of-range outputs, as logged
            ap.thrust_n = ap.thrust_n + rng.normal(0.0, 40.0, n)
            ap.torque_nm = ap.torque_nm + rng.normal(0.0, 2.0, (n, 3))
        t = sim.t
        sim._write_csv_rows(t)
        state = sim.fleet.state
        table = np.column_stack([
            np.full(n, t - sim.release_time_s), state.position, state.velocity, state.euler,
            ap.loop.reference, np.clip(ap.thrust_n, 0.0, sim.fleet.params.max_thrust_n), ap.torque_nm,
            ap.loop.margin, np.any(np.abs(ap.torque_nm) > sim.max_torque, axis=1).astype(float)])
        for csv_log, row in zip(reference, table.tolist()):
            csv_log.write(row)
    sim.shutdown()
    for csv_log in reference:
        csv_log.close()
    saturated = 0
    for i in range(n):
        got = (tmp_path / "fast" / f"plant_{i + 1}.csv").read_bytes()
        assert got == (tmp_path / f"reference_{i}.csv").read_bytes(), f"vehicle {i + 1}"
        saturated += got.count(b",1\n")
    assert saturated > 0


def test_stream_schedule_pop_due_matches_the_plain_rule_through_skipped_periods():
    """StreamSchedule.pop_due (the grid computed only when a stream fell behind) against the
    plain rule: every due stream moves one interval on, or back onto its vehicle's grid when
    that is still not after t; staggered vehicles, changed intervals and a stalled loop."""
    from pymavlink.dialects.v20 import common as mavlink
    from sim_plant.telemetry import StreamSchedule
    fast = StreamSchedule(7, 0.01, 0.002)
    fast.set_interval(slice(None), mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50_000, 0.0)   # 20 Hz
    fast.set_interval(3, mavlink.MAVLINK_MSG_ID_HEARTBEAT, 250_000, 0.0)                      # 4 Hz
    next_due = fast.next_due_s.copy()
    t, behind_seen = 0.0, 0
    for k in range(3000):
        t += 0.002 if k % 400 else 0.137                      # now and then the loop stalls
        due = fast.pop_due(t)
        expected_due = next_due <= t + 1e-9
        np.testing.assert_array_equal(due, expected_due)
        interval = fast.interval_s[due]
        phase = np.broadcast_to(fast.phase_s, due.shape)[due]
        following = next_due[due] + interval
        behind_seen += int(np.count_nonzero(following <= t))
        grid = phase + (np.floor((t - phase) / interval + 1e-9) + 1) * interval
        next_due[due] = np.where(following <= t, grid, following)
        np.testing.assert_array_equal(fast.next_due_s, next_due)
    assert behind_seen > 0
