"""Vectorised rigid-body model of N quadcopters (the paper's Eqs. 3-4), integrated with RK4.

Frames: ENU world / FLU body, ZYX Euler angles (roll phi about x, pitch theta about y, yaw psi
about z), thrust along body +z (up). Units are SI throughout.

Model, per vehicle i (vectorised over all vehicles at once):

* Translation, Eq. 4 in full (no small-angle approximation)::

      acc = (u1/m) * R(euler) @ [0, 0, 1] - [0, 0, g] + F_ext/m,   R = Rz(psi) Ry(theta) Rx(phi)
      R[:, 2] = [cψ sθ cφ + sψ sφ,  sψ sθ cφ − cψ sφ,  cθ cφ]      (DESIGN.md E1: sψ sφ, not sψ cφ)
      F_ext   = −c · (v − wind)                                    linear drag, c = drag_n_s_per_m

* Rotation, Eq. 3 with erratum E2 (a5 = (Ixx − Iyy)/Izz; the paper prints (Izz − Ixx)/Iyy),
  acting on the Euler-angle rates::

      φ'' = a1 θ'ψ' + u2/Ixx,  a1 = (Iyy − Izz)/Ixx
      θ'' = a3 φ'ψ' + u3/Iyy,  a3 = (Izz − Ixx)/Iyy
      ψ'' = a5 φ'θ' + u4/Izz,  a5 = (Ixx − Iyy)/Izz

  The propeller gyroscopic terms ∓I_r·Ω_r·θ'/Ixx and ±I_r·Ω_r·φ'/Iyy of Eq. 3 are neglected, as the
  paper does for Eq. 9 ("assuming that I_r is very small"). Like the paper, the model treats the
  body torques u2..u4 as driving the Euler-angle rates directly, which is the small-angle reading
  of Eq. 3 (Euler rates ≈ body rates near level); the same model underlies the attitude law
  (Eq. 30), so the inner loop and the plant agree. With zero torque these are exactly Euler's
  equations of a torque-free rigid body, so kinetic energy and |angular momentum| are conserved
  (only with the E2 coefficient).

Yaw is not wrapped: the state's euler angles are continuous, as the ODE produces them.

Public API: `FleetParams` (per-vehicle constants), `FleetState` (the 12 states as four (N,3)
arrays), `WindModel`, `SensorNoise`, and `QuadcopterFleet` (time / step / state / measure /
shutdown, plus `frozen`, `on_ground`, clip counters). `coupling_coefficients` and
`euler_coupling_accel` give the Eq. 3 coupling (f2 of Eq. 9) for controllers that need it.
The derivative `_fleet_derivative` is pure (arrays in, arrays out) and states the model once;
everything else is bookkeeping around it (saturation, ground, freezing, wind, noise).

Speed: the offline simulator and the SITL step the fleet at 500 Hz by default (one step per
attitude period, mission.DEFAULT_RATES_HZ), so the step's per-call cost matters more than its
arithmetic. Fleets up to `SCALAR_MAX_VEHICLES` vehicles keep their state in
a flat list of floats and integrate each vehicle in plain floats (`_rk4_floats`, all four RK4
stages written out); larger fleets use numpy over the packed (12,N) state with preallocated
buffers (`_FleetArrays`). Both perform the same floating-point operations in the same order, so
they give the same numbers (tests/test_fast_paths.py checks both against the plain numpy
reference, and the seeded wind and noise streams draw the same numbers in the same order).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

# Row layout of the packed (12, N) state used internally (component-first, for speed).
_POS = slice(0, 3)
_VEL = slice(3, 6)
_EUL = slice(6, 9)
_RATE = slice(9, 12)
_STATE_SIZE = 12
# Index pairs for f2 = coupling * rate[first] * rate[second] (Eq. 9): θ'ψ', φ'ψ', φ'θ'.
_COUPLED_FIRST = np.array([1, 0, 0])
_COUPLED_SECOND = np.array([2, 2, 1])


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def battery_thrust_scale(t_s: float, voltage_sag: float, sag_duration_s: float) -> float:
    """Thrust of a fixed command relative to a full battery [-] at time ``t_s`` [s]: the voltage
    falls linearly by ``voltage_sag`` over ``sag_duration_s`` and the thrust with its square."""
    voltage = 1.0 - voltage_sag * min(t_s / sag_duration_s, 1.0)
    return voltage * voltage


def rotor_thrust(thrust_n, max_thrust_n, model_factor: float, scale: float):
    """The collective thrust [N] the rotors give for a commanded ``thrust_n`` [N] in
    [0, max_thrust_n] (the autopilot's linear reading of its normalised command u):
    max · scale · ((1 − f)·u + f·u²), u = thrust_n / max_thrust_n (PX4's THR_MDL_FAC model).
    Floats or numpy arrays."""
    u = thrust_n / max_thrust_n
    return max_thrust_n * scale * ((1.0 - model_factor) * u + model_factor * u * u)


@dataclasses.dataclass(frozen=True, eq=False)
class FleetParams:
    """Physical parameters of N vehicles (arrays are copied and made read-only)."""

    mass_kg: np.ndarray
    """(N,) vehicle mass [kg]."""
    inertia_kgm2: np.ndarray
    """(N,3) principal moments of inertia [kg·m²] about FLU body axes: Ixx, Iyy, Izz."""
    max_thrust_n: np.ndarray
    """(N,) collective thrust limit [N]; commanded thrust is clipped to [0, max]."""
    max_torque_nm: np.ndarray
    """(N,3) torque limit [N·m] per FLU body axis; torque is clipped to ±max."""
    gravity_mps2: float = 9.81
    """Gravitational acceleration [m/s²], acting along ENU −z."""
    ground_z_m: float | None = None
    """ENU height [m] of a flat ground plane; None means no ground."""
    drag_n_s_per_m: float = 0.0
    """Linear drag coefficient c [N·s/m]: drag force = −c·(v − wind), same for all vehicles."""
    thrust_model_factor: float = 0.0
    """The rotors' thrust curve f (PX4's THR_MDL_FAC) left uncompensated by the autopilot's mixer
    [-, 0..1]: a command u = thrust_n / max_thrust_n gives max·((1 − f)·u + f·u²); 0 = linear."""
    battery_voltage_sag: float = 0.0
    """Fraction of the battery voltage lost, linearly over ``battery_sag_duration_s`` [-, 0..1);
    the thrust of a given command scales with the voltage squared (rotor speed ∝ voltage)."""
    battery_sag_duration_s: float = math.inf
    """Time over which the voltage sags by ``battery_voltage_sag`` [s of simulation time]."""

    def __post_init__(self) -> None:
        mass = np.array(self.mass_kg, dtype=float).reshape(-1)
        n = mass.shape[0]
        shapes = {"inertia_kgm2": (n, 3), "max_thrust_n": (n,), "max_torque_nm": (n, 3)}
        arrays = {"mass_kg": mass}
        for name, shape in shapes.items():
            value = np.array(getattr(self, name), dtype=float)
            if value.shape != shape:
                raise ValueError(f"FleetParams.{name}: shape {value.shape}, expected {shape}")
            arrays[name] = value
        if n == 0:
            raise ValueError("FleetParams: need at least one vehicle")
        for name, value in arrays.items():
            if not np.all(np.isfinite(value)) or np.any(value <= 0.0):
                raise ValueError(f"FleetParams.{name}: every entry must be finite and > 0")
            object.__setattr__(self, name, _read_only(value))
        if not (math.isfinite(self.gravity_mps2) and self.gravity_mps2 >= 0.0):
            raise ValueError("FleetParams.gravity_mps2 must be finite and >= 0")
        if self.ground_z_m is not None and not math.isfinite(self.ground_z_m):
            raise ValueError("FleetParams.ground_z_m must be finite or None")
        if not (math.isfinite(self.drag_n_s_per_m) and self.drag_n_s_per_m >= 0.0):
            raise ValueError("FleetParams.drag_n_s_per_m must be finite and >= 0")
        if not 0.0 <= self.thrust_model_factor <= 1.0:
            raise ValueError("FleetParams.thrust_model_factor must be in [0, 1]")
        if not 0.0 <= self.battery_voltage_sag < 1.0:
            raise ValueError("FleetParams.battery_voltage_sag must be in [0, 1)")
        if not self.battery_sag_duration_s > 0.0:
            raise ValueError("FleetParams.battery_sag_duration_s must be > 0")

    @property
    def shapes_thrust(self) -> bool:
        """The rotors are not the linear, full-battery ideal (thrust curve or voltage sag)."""
        return self.thrust_model_factor != 0.0 or self.battery_voltage_sag != 0.0

    @property
    def n_vehicles(self) -> int:
        return self.mass_kg.shape[0]

    @classmethod
    def uniform(cls, n_vehicles: int, *, mass_kg: float, inertia_kgm2, max_thrust_n: float,
                max_torque_nm, **scalars) -> FleetParams:
        """N identical vehicles; inertia_kgm2 and max_torque_nm are (3,) [Ixx,Iyy,Izz] / per axis.

        `scalars` are passed through (gravity_mps2, ground_z_m, drag_n_s_per_m).
        """
        return cls(mass_kg=np.full(n_vehicles, float(mass_kg)),
                   inertia_kgm2=np.tile(np.asarray(inertia_kgm2, dtype=float), (n_vehicles, 1)),
                   max_thrust_n=np.full(n_vehicles, float(max_thrust_n)),
                   max_torque_nm=np.tile(np.asarray(max_torque_nm, dtype=float), (n_vehicles, 1)),
                   **scalars)


@dataclasses.dataclass(eq=False)
class FleetState:
    """Kinematic state of N vehicles; every field is an (N,3) float array."""

    position: np.ndarray
    """Position [m; ENU world]."""
    velocity: np.ndarray
    """Velocity [m/s; ENU world]."""
    euler: np.ndarray
    """Attitude [rad]: ZYX Euler angles roll, pitch, yaw of the FLU body in the ENU world."""
    euler_rate: np.ndarray
    """Time derivative of `euler` [rad/s] (not body rates)."""

    @property
    def n_vehicles(self) -> int:
        return self.position.shape[0]

    def copy(self) -> FleetState:
        """Deep copy (new arrays)."""
        return FleetState(self.position.copy(), self.velocity.copy(), self.euler.copy(),
                          self.euler_rate.copy())

    @classmethod
    def at_rest(cls, position_m, yaw_rad=None) -> FleetState:
        """Vehicles at `position_m` (N,3) [m; ENU], level, still; optional yaw (N,) [rad]."""
        position = np.array(position_m, dtype=float).reshape(-1, 3)
        euler = np.zeros_like(position)
        if yaw_rad is not None:
            euler[:, 2] = yaw_rad
        return cls(position, np.zeros_like(position), euler, np.zeros_like(position))


@dataclasses.dataclass(frozen=True)
class WindModel:
    """Wind at each vehicle = mean + an independent Ornstein–Uhlenbeck gust per vehicle and axis.

    The gust g obeys dg = −g/τ dt + σ·sqrt(2/τ) dW (stationary std σ, correlation time τ); it is
    drawn from its stationary distribution at start and advanced exactly (not Euler–Maruyama)
    after every step. Wind acts only through the drag force −c·(v − wind).
    """

    mean_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Mean wind velocity [m/s; ENU world] (the velocity of the air, not the direction it comes from)."""
    gust_std_mps: float = 0.0
    """Stationary standard deviation σ of each gust component [m/s]."""
    gust_tau_s: float = 1.0
    """Gust correlation time τ [s]."""

    def __post_init__(self) -> None:
        if len(self.mean_mps) != 3 or not all(math.isfinite(v) for v in self.mean_mps):
            raise ValueError("WindModel.mean_mps must be 3 finite numbers (ENU)")
        if not (math.isfinite(self.gust_std_mps) and self.gust_std_mps >= 0.0):
            raise ValueError("WindModel.gust_std_mps must be finite and >= 0")
        if not (math.isfinite(self.gust_tau_s) and self.gust_tau_s > 0.0):
            raise ValueError("WindModel.gust_tau_s must be finite and > 0")


@dataclasses.dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of the zero-mean Gaussian noise `QuadcopterFleet.measure()` adds."""

    position_std_m: float = 0.0
    """Per position component [m]."""
    velocity_std_mps: float = 0.0
    """Per velocity component [m/s]."""
    attitude_std_rad: float = 0.0
    """Per Euler angle [rad]."""
    rate_std_rad_s: float = 0.0
    """Per Euler-angle rate [rad/s]."""

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"SensorNoise.{field.name} must be finite and >= 0")



def coupling_coefficients(inertia_kgm2: np.ndarray) -> np.ndarray:
    """(…,3) inertias [Ixx,Iyy,Izz] -> (…,3) Eq. 3 coefficients [a1, a3, a5] (with erratum E2)."""
    inertia = np.asarray(inertia_kgm2, dtype=float)
    ixx, iyy, izz = inertia[..., 0], inertia[..., 1], inertia[..., 2]
    return np.stack([(iyy - izz) / ixx, (izz - ixx) / iyy, (ixx - iyy) / izz], axis=-1)


def euler_coupling_accel(euler_rate: np.ndarray, coupling: np.ndarray) -> np.ndarray:
    """The paper's f2 (Eq. 9): [a1 θ'ψ', a3 φ'ψ', a5 φ'θ'] [rad/s²] from (…,3) euler rates and
    (…,3) coefficients of `coupling_coefficients`."""
    rate = np.asarray(euler_rate)
    return coupling * rate[..., _COUPLED_FIRST] * rate[..., _COUPLED_SECOND]


def _fleet_derivative(y: np.ndarray, out: np.ndarray, thrust_over_mass: np.ndarray,
                      torque_over_inertia: np.ndarray, coupling: np.ndarray, gravity: float,
                      drag_over_mass: np.ndarray | None, wind: np.ndarray) -> None:
    """Writes dy/dt of the packed state `y` into `out` (Eqs. 3-4, inputs held constant).

    Component-first layout for speed: y, out are (12,N); torque_over_inertia, wind are (3,N);
    coupling is (N,3) as from `coupling_coefficients`; thrust_over_mass, drag_over_mass are (N,).
    This is the plain statement of the model; `QuadcopterFleet` integrates the same formulas
    (the same floating-point operations in the same order) through `_FleetArrays` (large fleets)
    or `_rk4_floats` (small fleets).
    """
    sin_e = np.sin(y[_EUL])
    cos_e = np.cos(y[_EUL])
    s_phi, s_theta, s_psi = sin_e
    c_phi, c_theta, c_psi = cos_e
    s_theta_c_phi = s_theta * c_phi
    out[_POS] = y[_VEL]
    # Eq. 4: (u1/m) times the third column of Rz(ψ)Ry(θ)Rx(φ), minus gravity.
    np.multiply(thrust_over_mass, c_psi * s_theta_c_phi + s_psi * s_phi, out=out[3])
    np.multiply(thrust_over_mass, s_psi * s_theta_c_phi - c_psi * s_phi, out=out[4])
    np.multiply(thrust_over_mass, c_theta * c_phi, out=out[5])
    out[5] -= gravity
    if drag_over_mass is not None:
        out[_VEL] -= drag_over_mass * (y[_VEL] - wind)
    out[_EUL] = y[_RATE]
    # Eq. 3 (E2, I_r neglected).
    np.add(euler_coupling_accel(y[_RATE].T, coupling).T, torque_over_inertia, out=out[_RATE])


# Fleets up to this size are stepped in plain floats, vehicle by vehicle (`_rk4_floats`); larger
# ones with numpy over the packed (12,N) state (`_FleetArrays`). Measured (CPython 3.11 on this
# 2-core VM, bench/dynamics_step.py --both and the same forced per size): floats cost about
# 3 us per vehicle and step plus 1.5 us, numpy about 70 us per step up to 20 vehicles (85 us at
# 32 and 100); they meet between 24 and 32 vehicles.
SCALAR_MAX_VEHICLES = 24


def _derivative_floats(ex, ey, ez, vx, vy, vz, wx, wy, wz, thrust_over_mass, tau_x, tau_y, tau_z,
                       a1, a3, a5, drag, wind, gravity):
    """One vehicle's velocity and Euler-rate derivatives at one RK4 stage, in plain floats:
    (v̇x, v̇y, v̇z, η̈x, η̈y, η̈z) [m/s², rad/s²; ENU, Euler] (the same formulas, in the same order,
    as `_fleet_derivative`)."""
    # Eq. 4: acc = (u1/m) R(η)[:, 2] − g ẑ (E1), R = Rz(ψ)Ry(θ)Rx(φ).
    s_phi, s_theta, s_psi = math.sin(ex), math.sin(ey), math.sin(ez)
    c_phi, c_theta, c_psi = math.cos(ex), math.cos(ey), math.cos(ez)
    stc = s_theta * c_phi
    ax = thrust_over_mass * (c_psi * stc + s_psi * s_phi)
    ay = thrust_over_mass * (s_psi * stc - c_psi * s_phi)
    az = thrust_over_mass * (c_theta * c_phi) - gravity
    if drag is not None:
        ax -= drag * (vx - wind[0])
        ay -= drag * (vy - wind[1])
        az -= drag * (vz - wind[2])
    # Eq. 3 with E2 (I_r neglected): η̈ = [a1 θ'ψ', a3 φ'ψ', a5 φ'θ'] + τ/I.
    return ax, ay, az, a1 * wy * wz + tau_x, a3 * wx * wz + tau_y, a5 * wx * wy + tau_z


def _rk4_floats(flat: list, n: int, dt: float, jobs: list, gravity: float) -> None:
    """One classical RK4 step, in plain floats, in place in `flat`, of each vehicle in `jobs`.

    `flat` holds the whole fleet's state field by field: positions of vehicles 0..n−1, then
    velocities, Euler angles, Euler rates (index f·3n + 3i + c). Each job is
    (i, u1/m, τx/Ixx, τy/Iyy, τz/Izz, a1, a3, a5, drag c/m or None, wind (3,) or None), inputs
    held over the step; a1, a3, a5 are the Eq. 3 coefficients (E2).

    The same model as `_fleet_derivative` (`_derivative_floats` per stage), with the same
    floating-point operations in the same order as the array path (so both give the same
    numbers): stage = y + (h·k), y_new = y + ((2(k2 + k3) + k1) + k4)·(dt/6). Position's
    derivative is the stage's velocity.
    """
    half = 0.5 * dt
    sixth = dt / 6.0
    derivative = _derivative_floats
    for i, thrust_over_mass, tau_x, tau_y, tau_z, a1, a3, a5, drag, wind in jobs:
        p = 3 * i
        v = p + 3 * n
        e = v + 3 * n
        w = e + 3 * n
        inputs = (thrust_over_mass, tau_x, tau_y, tau_z, a1, a3, a5, drag, wind, gravity)
        px, py, pz = flat[p], flat[p + 1], flat[p + 2]
        vx, vy, vz = flat[v], flat[v + 1], flat[v + 2]
        ex, ey, ez = flat[e], flat[e + 1], flat[e + 2]
        wx, wy, wz = flat[w], flat[w + 1], flat[w + 2]
        a1x, a1y, a1z, r1x, r1y, r1z = derivative(ex, ey, ez, vx, vy, vz, wx, wy, wz, *inputs)
        v2x, v2y, v2z = vx + a1x * half, vy + a1y * half, vz + a1z * half
        w2x, w2y, w2z = wx + r1x * half, wy + r1y * half, wz + r1z * half
        a2x, a2y, a2z, r2x, r2y, r2z = derivative(ex + wx * half, ey + wy * half, ez + wz * half,
                                                  v2x, v2y, v2z, w2x, w2y, w2z, *inputs)
        v3x, v3y, v3z = vx + a2x * half, vy + a2y * half, vz + a2z * half
        w3x, w3y, w3z = wx + r2x * half, wy + r2y * half, wz + r2z * half
        a3x, a3y, a3z, r3x, r3y, r3z = derivative(ex + w2x * half, ey + w2y * half, ez + w2z * half,
                                                  v3x, v3y, v3z, w3x, w3y, w3z, *inputs)
        v4x, v4y, v4z = vx + a3x * dt, vy + a3y * dt, vz + a3z * dt
        w4x, w4y, w4z = wx + r3x * dt, wy + r3y * dt, wz + r3z * dt
        a4x, a4y, a4z, r4x, r4y, r4z = derivative(ex + w3x * dt, ey + w3y * dt, ez + w3z * dt,
                                                  v4x, v4y, v4z, w4x, w4y, w4z, *inputs)
        flat[p] = px + ((v2x + v3x) * 2.0 + vx + v4x) * sixth
        flat[p + 1] = py + ((v2y + v3y) * 2.0 + vy + v4y) * sixth
        flat[p + 2] = pz + ((v2z + v3z) * 2.0 + vz + v4z) * sixth
        flat[v] = vx + ((a2x + a3x) * 2.0 + a1x + a4x) * sixth
        flat[v + 1] = vy + ((a2y + a3y) * 2.0 + a1y + a4y) * sixth
        flat[v + 2] = vz + ((a2z + a3z) * 2.0 + a1z + a4z) * sixth
        flat[e] = ex + ((w2x + w3x) * 2.0 + wx + w4x) * sixth
        flat[e + 1] = ey + ((w2y + w3y) * 2.0 + wy + w4y) * sixth
        flat[e + 2] = ez + ((w2z + w3z) * 2.0 + wz + w4z) * sixth
        flat[w] = wx + ((r2x + r3x) * 2.0 + r1x + r4x) * sixth
        flat[w + 1] = wy + ((r2y + r3y) * 2.0 + r1y + r4y) * sixth
        flat[w + 2] = wz + ((r2z + r3z) * 2.0 + r1z + r4z) * sixth


class _FleetArrays:
    """The RK4 step over the packed (12,N) state with numpy, for large fleets: preallocated
    buffers and `out=` everywhere, the four stages evaluated by one derivative routine."""

    def __init__(self, n: int, coupling: np.ndarray, gravity: float,
                 drag_over_mass: np.ndarray | None) -> None:
        self.coupling = np.ascontiguousarray(coupling.T)                  # (3,N) a1, a3, a5
        self.gravity = gravity
        self.drag = drag_over_mass
        self.k = [np.empty((_STATE_SIZE, n)) for _ in range(4)]
        self.stage = np.empty((_STATE_SIZE, n))
        self.trig = np.empty((6, n))
        self.tmp = np.empty((3, n))
        self.tmp3 = np.empty((3, n))

    def derivative(self, y: np.ndarray, out: np.ndarray, thrust_over_mass: np.ndarray,
                   torque_over_inertia: np.ndarray, wind: np.ndarray) -> None:
        """`_fleet_derivative`'s formulas (Eqs. 3-4, E1, E2) into `out`, without temporaries."""
        trig, tmp = self.trig, self.tmp
        np.sin(y[_EUL], out=trig[0:3])
        np.cos(y[_EUL], out=trig[3:6])
        s_phi, s_theta, s_psi, c_phi, c_theta, c_psi = trig
        stc, t1, t2 = tmp
        np.multiply(s_theta, c_phi, out=stc)
        out[_POS] = y[_VEL]
        # Eq. 4: (u1/m) times the third column of Rz(ψ)Ry(θ)Rx(φ), minus gravity (E1).
        np.multiply(c_psi, stc, out=t1)
        np.multiply(s_psi, s_phi, out=t2)
        t1 += t2
        np.multiply(thrust_over_mass, t1, out=out[3])
        np.multiply(s_psi, stc, out=t1)
        np.multiply(c_psi, s_phi, out=t2)
        t1 -= t2
        np.multiply(thrust_over_mass, t1, out=out[4])
        np.multiply(c_theta, c_phi, out=t1)
        np.multiply(thrust_over_mass, t1, out=out[5])
        out[5] -= self.gravity
        if self.drag is not None:
            np.subtract(y[_VEL], wind, out=self.tmp3)
            np.multiply(self.drag, self.tmp3, out=self.tmp3)
            out[_VEL] -= self.tmp3
        out[_EUL] = y[_RATE]
        # Eq. 3 (E2, I_r neglected): [a1 θ'ψ', a3 φ'ψ', a5 φ'θ'] + τ/I.
        a = self.coupling
        np.multiply(a[0], y[10], out=out[9])
        out[9] *= y[11]
        np.multiply(a[1], y[9], out=out[10])
        out[10] *= y[11]
        np.multiply(a[2], y[9], out=out[11])
        out[11] *= y[10]
        out[_RATE] += torque_over_inertia

    def rk4(self, y: np.ndarray, dt: float, thrust_over_mass: np.ndarray,
            torque_over_inertia: np.ndarray, wind: np.ndarray) -> np.ndarray:
        """Classical 4th-order Runge–Kutta step of the packed state; returns a new array."""
        k1, k2, k3, k4 = self.k
        stage = self.stage
        args = (thrust_over_mass, torque_over_inertia, wind)
        self.derivative(y, k1, *args)
        np.multiply(k1, 0.5 * dt, out=stage)
        stage += y
        self.derivative(stage, k2, *args)
        np.multiply(k2, 0.5 * dt, out=stage)
        stage += y
        self.derivative(stage, k3, *args)
        np.multiply(k3, dt, out=stage)
        stage += y
        self.derivative(stage, k4, *args)
        k2 += k3
        k2 *= 2.0
        k2 += k1
        k2 += k4
        k2 *= dt / 6.0
        return y + k2


class QuadcopterFleet:
    """N quadcopters stepped together (Crazyswarm2-like backend: time / step / state / measure).

    seed: one seed drives both the wind gusts and the sensor noise (independent streams, so
    turning one on does not change the other). Same seed and same calls give the same results;
    seed=None draws fresh OS entropy.

    Up to `SCALAR_MAX_VEHICLES` vehicles the state lives in a flat list of floats and each step
    runs per vehicle in plain floats (numpy's per-call cost dominates on such small arrays);
    larger fleets use numpy over the packed (12,N) state. Both give the same numbers.
    """

    def __init__(self, params: FleetParams, initial_state: FleetState, *, seed: int | None = None,
                 wind: WindModel | None = None, sensor_noise: SensorNoise | None = None) -> None:
        n = self._n = params.n_vehicles
        self._params = params
        y = np.empty((_STATE_SIZE, n))     # packed state, component-first (rows _POS.._RATE)
        for rows, name in ((_POS, "position"), (_VEL, "velocity"), (_EUL, "euler"),
                           (_RATE, "euler_rate")):
            value = np.asarray(getattr(initial_state, name), dtype=float)
            if value.shape != (n, 3) or not np.isfinite(value).all():
                raise ValueError(f"initial_state.{name}: need finite shape ({n}, 3), got {value.shape}")
            y[rows] = value.T
        ground = params.ground_z_m
        if ground is not None and np.any(y[2] < ground):
            raise ValueError(f"initial_state: vehicles below the ground (z < {ground} m)")
        if wind is not None and params.drag_n_s_per_m == 0.0:
            raise ValueError("wind acts through drag: set FleetParams.drag_n_s_per_m > 0")

        self._time_ns = 0
        self._frozen = np.zeros(n, dtype=bool)
        self._on_ground = np.zeros(n, dtype=bool) if ground is None else y[2] <= ground
        self._thrust_clip_count = np.zeros(n, dtype=np.int64)
        self._thrust_scale: float | None = None
        self._torque_clip_count = np.zeros(n, dtype=np.int64)

        # Per-vehicle constants precomputed for the RK4 derivative.
        self._inv_mass = 1.0 / params.mass_kg
        self._inv_inertia = np.ascontiguousarray(1.0 / params.inertia_kgm2.T)      # (3,N)
        self._coupling = coupling_coefficients(params.inertia_kgm2)                # (N,3)
        self._weight_n = params.mass_kg * params.gravity_mps2
        self._drag_over_mass = (None if params.drag_n_s_per_m == 0.0
                                else params.drag_n_s_per_m * self._inv_mass)
        self._scalar = n <= SCALAR_MAX_VEHICLES
        if self._scalar:
            # State as floats, field by field: [positions, velocities, eulers, rates], each
            # vehicle's 3 components together (the (4,N,3) layout of FleetState, flattened).
            self._flat = y.reshape(4, 3, n).transpose(0, 2, 1).ravel().tolist()
            drag = [None] * n if self._drag_over_mass is None else self._drag_over_mass.tolist()
            self._vehicle_constants = list(zip(
                params.max_thrust_n.tolist(), params.max_torque_nm.tolist(),
                self._inv_mass.tolist(), self._inv_inertia.T.tolist(), self._coupling.tolist(),
                self._weight_n.tolist(), drag))
        else:
            self._y = y
            self._arrays = _FleetArrays(n, self._coupling, params.gravity_mps2,
                                        self._drag_over_mass)

        wind_seed, noise_seed = np.random.SeedSequence(seed).spawn(2)
        self._wind = wind
        self._wind_rng = np.random.default_rng(wind_seed)
        self._noise_rng = np.random.default_rng(noise_seed)
        self._wind_mean = np.zeros((3, 1)) if wind is None else np.reshape(wind.mean_mps, (3, 1))
        self._gust = (np.zeros((3, n)) if wind is None                              # (3,N)
                      else wind.gust_std_mps * self._wind_rng.standard_normal((3, n)))
        self._wind_now = self._wind_mean + self._gust                               # (3,N)
        self._noise_std = (None if sensor_noise is None                             # (12,1)
                           else np.repeat([sensor_noise.position_std_m, sensor_noise.velocity_std_mps,
                                           sensor_noise.attitude_std_rad,
                                           sensor_noise.rate_std_rad_s], 3)[:, None])

    # ---- read-only views -------------------------------------------------------------------
    @property
    def params(self) -> FleetParams:
        return self._params

    @property
    def n_vehicles(self) -> int:
        return self._params.n_vehicles

    def time(self) -> float:
        """Simulation time [s] since construction (kept in integer ns, so exact to 1 ns)."""
        return self._time_ns / 1e9

    @property
    def state(self) -> FleetState:
        """True state, as a copy (mutating it does not affect the simulation)."""
        if self._scalar:
            fields = np.array(self._flat).reshape(4, self._params.n_vehicles, 3)
            return FleetState(fields[0], fields[1], fields[2], fields[3])
        return _unpack(self._y)

    @property
    def on_ground(self) -> np.ndarray:
        """(N,) bool: vehicle touching the ground plane (always False without a ground). Copy."""
        return self._on_ground.copy()

    @property
    def wind_mps(self) -> np.ndarray:
        """(N,3) wind velocity [m/s; ENU] at each vehicle during the next step. Copy."""
        return self._wind_now.T.copy()

    @property
    def thrust_clip_count(self) -> np.ndarray:
        """(N,) number of steps whose thrust command was outside [0, max_thrust_n]. Copy."""
        return self._thrust_clip_count.copy()

    @property
    def torque_clip_count(self) -> np.ndarray:
        """(N,) number of steps with any torque axis outside ±max_torque_nm. Copy."""
        return self._torque_clip_count.copy()

    @property
    def frozen(self) -> np.ndarray:
        """(N,) bool: frozen vehicles keep their state exactly (inputs ignored, not clip-counted,
        time still advances). Settable; a copy is returned and stored."""
        return self._frozen.copy()

    @frozen.setter
    def frozen(self, mask) -> None:
        mask = np.asarray(mask)
        if mask.shape != (self.n_vehicles,) or mask.dtype != bool:
            raise ValueError(f"frozen: need a bool array of shape ({self.n_vehicles},)")
        self._frozen = mask.copy()

    # ---- simulation ------------------------------------------------------------------------
    def step(self, dt: float, thrust_n, torque_nm) -> None:
        """Advance every vehicle by one RK4 step of `dt` [s] (2 ms for the default 500 Hz rate).

        thrust_n: (N,) collective thrust [N] along body +z, clipped to [0, max_thrust_n]; with
        a thrust curve or battery sag (FleetParams) the rotors then give `rotor_thrust` of it.
        torque_nm: (N,3) torques [N·m] about the FLU body axes, clipped to ±max_torque_nm.
        Inputs are held constant over the step.

        Ground (if any): a vehicle that would end the step below it is put on it with its
        downward velocity removed; a vehicle on it with thrust <= its weight rests: it stays
        put, level (yaw kept), with zero velocity and euler rates. Above-weight thrust lifts off.
        """
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        n = self._n
        thrust = np.asarray(thrust_n, dtype=float)
        torque = np.asarray(torque_nm, dtype=float)
        if thrust.shape != (n,) or torque.shape != (n, 3):
            raise ValueError(f"need thrust_n ({n},) and torque_nm ({n}, 3), "
                             f"got {thrust.shape} and {torque.shape}")
        p = self._params
        # The battery's thrust scale during this step [-]; None: ideal rotors (the numbers stay bit-exact)
        self._thrust_scale = (battery_thrust_scale(self.time(), p.battery_voltage_sag, p.battery_sag_duration_s)
                              if p.shapes_thrust else None)
        if self._scalar:
            self._step_floats(dt, thrust.tolist(), torque.tolist())
        else:
            self._step_arrays(dt, thrust, torque)
        self._time_ns += round(dt * 1e9)
        if self._wind is not None:
            self._advance_gusts(dt)

    def _step_floats(self, dt: float, thrust: list, torque: list) -> None:
        """`step` for a small fleet: per vehicle, plain floats (the same rules as `_step_arrays`)."""
        isfinite = math.isfinite
        for u, (tx, ty, tz) in zip(thrust, torque):
            if not (isfinite(u) and isfinite(tx) and isfinite(ty) and isfinite(tz)):
                raise ValueError("thrust_n and torque_nm must be finite")
        n = len(thrust)
        flat = self._flat
        frozen = self._frozen.tolist()
        on_ground = self._on_ground.tolist()
        wind = self._wind_now.T.tolist() if self._drag_over_mass is not None else None
        jobs = []
        resting_now = []
        scale, model_factor = self._thrust_scale, self._params.thrust_model_factor
        for i, (max_thrust, (mx, my, mz), inv_mass, (jx, jy, jz), (a1, a3, a5), weight,
                drag) in enumerate(self._vehicle_constants):
            if frozen[i]:
                continue                          # held exactly: inputs ignored, not counted
            u, (tx, ty, tz) = thrust[i], torque[i]
            # Clipping, min(max(x, lo), hi) written out (the same result without the builtins'
            # call cost); the counters count steps with a clipped input.
            u_used = 0.0 if u < 0.0 else u
            if u_used > max_thrust:
                u_used = max_thrust
            if u_used != u:
                self._thrust_clip_count[i] += 1
            if scale is not None:
                u_used = rotor_thrust(u_used, max_thrust, model_factor, scale)
            tx_used = -mx if tx < -mx else tx
            if tx_used > mx:
                tx_used = mx
            ty_used = -my if ty < -my else ty
            if ty_used > my:
                ty_used = my
            tz_used = -mz if tz < -mz else tz
            if tz_used > mz:
                tz_used = mz
            if tx_used != tx or ty_used != ty or tz_used != tz:
                self._torque_clip_count[i] += 1
            if on_ground[i] and u_used <= weight:
                resting_now.append(i)
            else:
                jobs.append((i, u_used * inv_mass, tx_used * jx, ty_used * jy, tz_used * jz,
                             a1, a3, a5, drag, None if wind is None else wind[i]))
        _rk4_floats(flat, n, dt, jobs, self._params.gravity_mps2)
        for i in resting_now:
            # Held in place, level (yaw kept), velocity and euler rates zero.
            v = 3 * (n + i)
            flat[v] = flat[v + 1] = flat[v + 2] = 0.0
            flat[v + 3 * n] = flat[v + 3 * n + 1] = 0.0
            w = v + 6 * n
            flat[w] = flat[w + 1] = flat[w + 2] = 0.0
        ground = self._params.ground_z_m
        if ground is not None:
            for i in range(n):
                if frozen[i]:
                    continue
                z = 3 * i + 2
                below = flat[z] < ground
                if below:
                    flat[z] = ground
                    v = z + 3 * n
                    flat[v] = max(flat[v], 0.0)           # remove downward velocity
                if below or i in resting_now:
                    if not on_ground[i]:
                        self._on_ground[i] = True
                elif on_ground[i]:
                    self._on_ground[i] = False

    def _step_arrays(self, dt: float, thrust: np.ndarray, torque: np.ndarray) -> None:
        """`step` for a large fleet: numpy over the packed (12,N) state."""
        count = np.count_nonzero             # a C call; ndarray.any() / .all() go through Python
        n = self._n
        if count(np.isfinite(thrust)) != n or count(np.isfinite(torque)) != 3 * n:
            raise ValueError("thrust_n and torque_nm must be finite")
        p = self._params
        thrust_used = np.minimum(np.maximum(thrust, 0.0), p.max_thrust_n)
        torque_used = np.minimum(np.maximum(torque, -p.max_torque_nm), p.max_torque_nm)
        moving = ~self._frozen
        self._thrust_clip_count += (thrust_used != thrust) & moving
        if self._thrust_scale is not None:
            thrust_used = rotor_thrust(thrust_used, p.max_thrust_n, p.thrust_model_factor, self._thrust_scale)
        clipped = torque_used != torque
        self._torque_clip_count += (clipped[:, 0] | clipped[:, 1] | clipped[:, 2]) & moving

        resting = self._on_ground & (thrust_used <= self._weight_n) & moving
        held = self._frozen | resting

        y_old = self._y
        y_new = self._arrays.rk4(y_old, dt, thrust_used * self._inv_mass,
                                 torque_used.T * self._inv_inertia, self._wind_now)
        if count(held):
            y_new[:, held] = y_old[:, held]
            if count(resting):
                y_new[3:8, resting] = 0.0     # velocity, roll, pitch (level)
                y_new[_RATE, resting] = 0.0   # euler rates; yaw angle kept
        if p.ground_z_m is not None:
            below = moving & (y_new[2] < p.ground_z_m)
            if count(below):
                y_new[2, below] = p.ground_z_m
                y_new[5, below] = np.maximum(y_new[5, below], 0.0)   # remove downward velocity
            self._on_ground = np.where(moving, resting | below, self._on_ground)
        self._y = y_new

    def _advance_gusts(self, dt: float) -> None:
        """Exact Ornstein–Uhlenbeck update of the gusts over dt."""
        decay = math.exp(-dt / self._wind.gust_tau_s)
        noise_std = self._wind.gust_std_mps * math.sqrt(1.0 - decay * decay)
        self._gust *= decay
        self._gust += noise_std * self._wind_rng.standard_normal(self._gust.shape)
        np.add(self._wind_mean, self._gust, out=self._wind_now)

    def measure(self) -> FleetState:
        """The state as a sensor suite sees it: a copy plus seeded Gaussian noise (if configured).

        Each call draws fresh noise from the fleet's seeded noise stream.
        """
        if self._noise_std is None:
            return self.state
        n = self._params.n_vehicles
        noise = self._noise_std * self._noise_rng.standard_normal((_STATE_SIZE, n))   # (12,N)
        if self._scalar:
            fields = (np.array(self._flat).reshape(4, n, 3)
                      + noise.reshape(4, 3, n).transpose(0, 2, 1))
            return FleetState(fields[0], fields[1], fields[2], fields[3])
        return _unpack(self._y + noise)

    def shutdown(self) -> None:
        """Nothing to release (kept for the backend interface)."""


def _unpack(y: np.ndarray) -> FleetState:
    """Packed (12,N) state -> FleetState of new (N,3) arrays."""
    return FleetState(y[_POS].T.copy(), y[_VEL].T.copy(), y[_EUL].T.copy(), y[_RATE].T.copy())
