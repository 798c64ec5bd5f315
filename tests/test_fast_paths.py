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
