"""The paper's baseline: consensus-based distributed MPC (``controller.variant: dmpc``).

Kuriki & Namerikawa, *Formation control with collision avoidance for a multi-UAV system using
decentralized MPC and consensus-based control*, SICE JCMSI 8(4) 2015, is the controller the
paper's Table 1 compares its BLF law with. Each vehicle i solves, every control step, one QP
over a horizon of N steps of h seconds on the linearised hover model of its tracking error
(a double integrator per ENU axis, exact for the translational dynamics Eq. 4 linearised about
hover, input = the acceleration beyond the reference's):

    x = (e, ė),  e = p − p_d [m],  x_{k+1} = A x_k + B u_k,  A = [[I, hI], [0, I]],
    B = [[h²/2 I], [h I]],  u_k = a_k − a_d(t + kh) [m/s²; ENU]

    min  Σ_{k=1..N} w_k (q_e |e_k|² + q_v |ė_k|² + q_c Σ_j |e_k − ê_j,k|²) + Σ_{k<N} r |u_k|²
         (w_k = 1, w_N = terminal factor; ê_j,k: neighbour j's predicted error from its last
          broadcast plan, the consensus on the formation offsets of Kuriki & Namerikawa)
    s.t. x_0 = measured,  dynamics,
         a_lo ≤ a_d,k + u_k ≤ a_hi           tilt / thrust box (linearised Eqs. 16, 29)
         |e_k| ≤ β Ω,  |e_k − ê_j,k| ≤ β Ω_ij   the tracking and pair bounds as state constraints
                                               (softened by an exact L1 penalty: met when they can be)
         n_ij · (p_i,k − p_j,k) ≥ d_min        linearised separation, n_ij = (L_i − L_j)/|L_i − L_j|
                                               along the formation offsets L (every axis, not only z)

Solved with OSQP (sparse; the matrices are built once per neighbour set, each step updates only
q, l and u and warm-starts from the last solution). The first input gives the commanded
acceleration a_d + u_0, turned into u1 by Eq. 16 and the attitude target by Eq. 27 and Eq. 29
(:func:`~blf_companion.control.formation.desired_roll_pitch`), as the BLF laws do. When OSQP
fails (infeasible, iteration or time limit) the last solved plan is flown on, shifted to now;
once it has run out the step raises :class:`PlanExhausted` and the flight logic hands the
vehicle to Hold. Every outcome is counted (:attr:`DmpcController.counters`).

Pure apart from the solver's own state: arrays in, arrays out; positions [m], velocities [m/s],
accelerations [m/s²] in ENU world; attitude ZYX [rad] ENU/FLU; thrust [N]; times [s, mission clock].
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..plans import Plan
from .barrier import GAP_FLOOR, BarrierBreach
from .formation import AXES, ControlOutput, desired_roll_pitch, nominal_euler_rate

DMPC = "dmpc"
# OSQP's status (its info.status text) -> the outcome counted; the first two are flown.
_OUTCOMES = {"solved": "solved", "solved inaccurate": "inaccurate",   # inaccurate: within 10x the tolerances
             "primal infeasible": "infeasible", "primal infeasible inaccurate": "infeasible",
             "dual infeasible": "infeasible", "dual infeasible inaccurate": "infeasible",
             "maximum iterations reached": "max_iter", "run time limit reached": "time_limit"}
_FLOWN = ("solved", "inaccurate")
_NX, _NU = 6, 3
_SLACK_LINEAR = 1e3       # L1 weight on the state-bound slack [1/m]: above the bounds' multipliers
_SLACK_QUADRATIC = 1e3    # and a quadratic one, so that P stays positive definite [1/m²]
_SLACK_USED_M = 1e-3      # slack beyond this counts as a step that could not meet the bounds [m]


class PlanExhausted(ValueError):
    """No solved plan covers now: the flight logic treats it as a refused step (Hold)."""


@dataclass(frozen=True)
class DmpcParams:
    """Everything the DMPC step needs besides the measurements."""

    vehicle_id: int
    neighbour_offsets: Mapping[int, tuple]   # j -> L_i − L_j, formation offset difference [m; ENU]
    omega_track_m: tuple                     # Ω per axis (x, y, z) [m]
    omega_pair_m: tuple                      # Ω_ij per axis (x, y, z) [m]
    mass_kg: float
    gravity_mps2: float
    max_thrust_n: float                      # thrust that normalised 1.0 stands for [N]
    tilt_max_rad: float                      # limit on |φ_d| and |θ_d| [rad]
    yaw_rad: float                           # desired yaw ψ_d [rad; ENU]
    horizon_steps: int = 20                  # N
    step_s: float = 0.05                     # h [s]
    weight_error: float = 100.0              # q_e [1/m²]
    weight_rate: float = 10.0                # q_v [s²/m²]
    weight_consensus: float = 50.0           # q_c [1/m²]
    weight_input: float = 1.0                # r [s⁴/m²]
    terminal_factor: float = 10.0            # w_N [-]
    bound_fraction: float = 0.9              # β: state constraints at this share of Ω, Ω_ij [-]
    accel_fraction: float = 0.8              # share of the tilt/thrust envelope the plan may use [-]
    min_separation_m: float = 0.3            # d_min [m]
    max_iter: int = 500                      # OSQP iteration limit per solve: the deterministic time budget
                                             # (warm solves take 5-20, a cold one ~100; 500 cost < 3 ms here)
    time_limit_s: float = 0.0                # OSQP's wall-time limit per solve [s]; 0 = none (a wall-time
                                             # limit makes offline runs depend on the machine's load)

    def __post_init__(self):
        if self.horizon_steps < 2 or not self.step_s > 0:
            raise ValueError(f"horizon_steps must be >= 2 and step_s > 0, got {self.horizon_steps}, {self.step_s}")
        if not 0 < self.bound_fraction <= 1 or not 0 < self.accel_fraction <= 1:
            raise ValueError("bound_fraction and accel_fraction must be in (0, 1]")
        if min(self.weight_error, self.weight_rate, self.weight_consensus) < 0 or not self.weight_input > 0:
            raise ValueError("weights must be >= 0 (weight_input > 0)")

    def accel_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(a_lo, a_hi) (3,) [m/s²; ENU]: the commanded acceleration the vehicle can realise.

        Vertical: thrust between 10 % of hover and max thrust at the tilt limit (Eq. 16);
        horizontal, per axis: g·tan(tilt) (Eq. 29 with u1 = m g), each scaled by accel_fraction.
        """
        g, f = self.gravity_mps2, self.accel_fraction
        horizontal = f * g * math.tan(self.tilt_max_rad)
        up = f * (self.max_thrust_n * math.cos(self.tilt_max_rad) / self.mass_kg - g)
        down = f * 0.9 * g
        return np.array([-horizontal, -horizontal, -down]), np.array([horizontal, horizontal, up])


class _Problem:
    """The OSQP problem for one set of present neighbours (built once, vectors updated per step).

    Variables z = (x_0 … x_N, u_0 … u_{N−1}, s_1 … s_N), s ≥ 0 the slack of the state bounds
    (exact L1 penalty: zero whenever the hard bounds can be met, so a start outside them or a
    neighbour's plan that pushes them apart leaves a solvable QP instead of none). Rows:
    x_0 = measured (6), dynamics (6N), input box (3N), e_k − s_k ≤ hi (3N), e_k + s_k ≥ lo (3N),
    s ≥ 0 (3N), separation (N per neighbour with L_i ≠ L_j; hard).
    """

    def __init__(self, p: DmpcParams, neighbours: tuple[int, ...]):
        import osqp                      # here, not at the top: only a dmpc flight pays their import
        import scipy.sparse as sparse    # (0.2 s, on every companion's start-up otherwise)

        n, h = p.horizon_steps, p.step_s
        self.neighbours = neighbours
        self.separated = tuple(j for j in neighbours if np.linalg.norm(p.neighbour_offsets[j]) > 0)
        nx_all, nu_all, ns_all = _NX * (n + 1), _NU * n, 3 * n
        self.n_var = nx_all + nu_all + ns_all
        self.slack_columns = slice(nx_all + nu_all, self.n_var)
        # Cost: ½ zᵀ P z + qᵀ z.
        stage = np.ones(n + 1)
        stage[0] = 0.0
        stage[n] = p.terminal_factor
        self.stage = stage
        w_e = 2.0 * (p.weight_error + p.weight_consensus * len(neighbours)) * stage
        w_v = 2.0 * p.weight_rate * stage
        diag = np.concatenate([np.concatenate([np.full(3, w_e[k]), np.full(3, w_v[k])]) for k in range(n + 1)]
                              + [np.full(nu_all, 2.0 * p.weight_input), np.full(ns_all, 2.0 * _SLACK_QUADRATIC)])
        P = sparse.csc_matrix(sparse.diags(diag))
        # Dynamics: x_{k+1} − A x_k − B u_k = 0.
        a = sparse.block_array([[sparse.eye(3), h * sparse.eye(3)], [None, sparse.eye(3)]])
        b = sparse.vstack([0.5 * h * h * sparse.eye(3), h * sparse.eye(3)])
        ax = sparse.kron(sparse.eye(n + 1), sparse.eye(_NX)) - sparse.kron(sparse.eye(n + 1, k=-1), a)
        bu = sparse.kron(sparse.vstack([sparse.csc_array((1, n)), sparse.eye(n)]), -b)
        dynamics = sparse.hstack([ax, bu, sparse.csc_array((nx_all, ns_all))])
        inputs = sparse.hstack([sparse.csc_array((nu_all, nx_all)), sparse.eye(nu_all),
                                sparse.csc_array((nu_all, ns_all))])
        pick_e = sparse.hstack([sparse.csc_array((ns_all, _NX)),
                                sparse.kron(sparse.eye(n), sparse.hstack([sparse.eye(3), sparse.csc_array((3, 3))])),
                                sparse.csc_array((ns_all, nu_all))])
        upper = sparse.hstack([pick_e, -sparse.eye(ns_all)])
        lower = sparse.hstack([pick_e, sparse.eye(ns_all)])
        slack = sparse.hstack([sparse.csc_array((ns_all, nx_all + nu_all)), sparse.eye(ns_all)])
        blocks = [dynamics, inputs, upper, lower, slack]
        for j in self.separated:
            normal = np.asarray(p.neighbour_offsets[j], dtype=float)
            normal = normal / np.linalg.norm(normal)
            row = sparse.hstack([sparse.csc_array(normal.reshape(1, 3)), sparse.csc_array((1, 3))])
            blocks.append(sparse.hstack([sparse.csc_array((n, _NX)), sparse.kron(sparse.eye(n), row),
                                         sparse.csc_array((n, nu_all + ns_all))]))
        A = sparse.csc_matrix(sparse.vstack(blocks))
        self.rows_inputs = slice(nx_all, nx_all + nu_all)
        self.rows_upper = slice(self.rows_inputs.stop, self.rows_inputs.stop + ns_all)
        self.rows_lower = slice(self.rows_upper.stop, self.rows_upper.stop + ns_all)
        self.rows_separation = self.rows_lower.stop + ns_all
        self.q = np.zeros(self.n_var)
        self.q[self.slack_columns] = _SLACK_LINEAR
        self.l = np.zeros(A.shape[0])
        self.u = np.zeros(A.shape[0])
        self.l[self.rows_upper] = -np.inf
        self.u[self.rows_lower.start:] = np.inf
        self.solver = osqp.OSQP()
        self.solver.setup(P, self.q, A, self.l, self.u, verbose=False, warm_starting=True, polishing=False,
                          eps_abs=1e-3, eps_rel=1e-3, rho=1.0, max_iter=p.max_iter,
                          adaptive_rho_interval=25, check_termination=5,
                          **({"time_limit": p.time_limit_s} if p.time_limit_s > 0 else {}))
        self.solver.solve(raise_error=False)   # OSQP counts the setup into its first solve's time limit


PREBUILD_ALL_SETS_UP_TO = 4   # neighbours; above, only the full set and each neighbour alone


def _prebuilt_sets(neighbours: tuple[int, ...]) -> list[tuple[int, ...]]:
    """Every subset of ``neighbours`` (at most 2^PREBUILD_ALL_SETS_UP_TO problems), else the
    empty, single and full sets."""
    if len(neighbours) <= PREBUILD_ALL_SETS_UP_TO:
        return [c for k in range(len(neighbours) + 1) for c in itertools.combinations(neighbours, k)]
    return [(), *((j,) for j in neighbours), neighbours]


class DmpcController:
    """Per-vehicle DMPC step (see the module doc); same call as
    :meth:`~blf_companion.control.formation.FormationController.step`, plus the neighbours'
    plans, and :meth:`plan_record` for this vehicle's own broadcast."""

    def __init__(self, params: DmpcParams):
        self.params = params
        self._a_lo, self._a_hi = params.accel_box()
        n, h = params.horizon_steps, params.step_s
        self._k_times = h * np.arange(1, n + 1)           # horizon instants after now [s]
        self._u_times = h * np.arange(n)                  # input instants [s]
        self._track_bound = np.tile(params.bound_fraction * np.asarray(params.omega_track_m), (n, 1))   # β Ω (N, 3)
        self._pair_bound = params.bound_fraction * np.asarray(params.omega_pair_m)                    # β Ω_ij (3,)
        self._problems: dict[tuple, _Problem] = {}
        self.counters: dict[str, int] = {"solved": 0, "inaccurate": 0, "infeasible": 0, "max_iter": 0, "time_limit": 0,
                                         "other_failure": 0, "bounds_relaxed": 0, "fallback_steps": 0, "exhausted": 0,
                                         "iterations": 0}
        self.last_iterations = 0          # OSQP iterations of the last solve
        self.last_solve_s = math.nan      # OSQP's own time of the last solve [s] (the step adds Python around it)
        self.last_status = "none"         # "solved" or the failure counted
        self._sequence = 0
        # Build (and warm up) now the problems of the neighbour sets a flight meets as its
        # neighbours engage one by one and the fleet starts: a build in flight costs its step ~10 ms.
        for present in _prebuilt_sets(tuple(sorted(params.neighbour_offsets))):
            self._problems[present] = _Problem(params, present)
        self.reset()

    def reset(self) -> None:
        """Forget the last plan (the warm starts stay: they only speed the next solve up)."""
        self._plan_t = math.nan          # mission time of the last solved plan [s]
        self._plan_x = None              # its states (N+1, 6)
        self._plan_u = None              # its inputs (N, 3)

    def step(self, t_s: float, position_m, velocity_mps, euler_rad,
             ref_position_m, ref_velocity_mps, ref_acceleration_mps2, ref_jerk_mps3,
             neighbours: Sequence[tuple[int, Sequence[float], Sequence[float]]] = (),
             plans: Mapping[int, Plan | None] | None = None) -> ControlOutput:
        """u1 and the attitude target from the vehicle's state, its neighbours' (id, e_j, ė_j)
        (carried to ``t_s``) and their latest plans (id -> Plan or None)."""
        p = self.params
        e = np.subtract(position_m, ref_position_m, dtype=float)
        de = np.subtract(velocity_mps, ref_velocity_mps, dtype=float)
        a_d = np.asarray(ref_acceleration_mps2, dtype=float)
        if not (math.isfinite(t_s) and np.isfinite(e).all() and np.isfinite(de).all()
                and all(map(math.isfinite, euler_rad))):
            raise ValueError(f"vehicle {p.vehicle_id}: non-finite control input at t={t_s} "
                             f"(state {position_m}, {velocity_mps}, {euler_rad})")
        present = tuple(sorted(j for j, _, _ in neighbours if j in p.neighbour_offsets))
        predicted = self._neighbour_predictions(t_s, neighbours, plans or {})
        if not all(np.isfinite(predicted[j]).all() for j in present):
            raise ValueError(f"vehicle {p.vehicle_id}: non-finite neighbour input at t={t_s}")
        problem = self._problems.get(present)
        if problem is None:
            problem = self._problems[present] = _Problem(p, present)
        accel = self._solve(problem, t_s, e, de, a_d, np.asarray(ref_jerk_mps3, dtype=float), predicted)
        return self._output(t_s, e, de, ref_velocity_mps, a_d + accel, euler_rad, ref_acceleration_mps2,
                            ref_jerk_mps3, neighbours)

    def _neighbour_predictions(self, t_s, neighbours, plans) -> dict[int, np.ndarray]:
        """ê_j,k (N, 3) per present neighbour: its plan where one covers the horizon's start,
        else its current (e_j, ė_j) carried forward at constant ė_j."""
        out = {}
        horizon_s = self.params.horizon_steps * self.params.step_s
        times = t_s + self._k_times
        for j, e_j, de_j in neighbours:
            plan = plans.get(j)
            if plan is not None and 0.0 <= t_s - plan.sample_time <= horizon_s:
                out[j] = plan.errors_at(times)
            else:
                out[j] = np.asarray(e_j, dtype=float) + np.outer(self._k_times, np.asarray(de_j, dtype=float))
        return out

    def _solve(self, problem: _Problem, t_s, e, de, a_d, j_d, predicted) -> np.ndarray:
        """Update the vectors, solve, fall back if need be; returns u (3,) for now [m/s²]."""
        p = self.params
        n = p.horizon_steps
        q, l, u = problem.q, problem.l, problem.u
        # x_0 = measured; the dynamics rows stay 0.
        l[:3], l[3:6], u[:3], u[3:6] = e, de, e, de
        # Input box about the reference acceleration, a_d(t + kh) ≈ a_d + j_d kh over the horizon.
        a_ref = a_d + np.outer(self._u_times, j_d)
        l[problem.rows_inputs] = (self._a_lo - a_ref).ravel()
        u[problem.rows_inputs] = (self._a_hi - a_ref).ravel()
        # State bounds: the tracking bounds, intersected with every pair bound around ê_j,k.
        pair = self._pair_bound
        lo, hi = -self._track_bound, self._track_bound.copy()
        consensus = np.zeros((n, 3))
        for j in problem.neighbours:
            e_j = predicted[j]
            np.maximum(lo, e_j - pair, out=lo)
            np.minimum(hi, e_j + pair, out=hi)
            consensus += e_j
        u[problem.rows_upper] = hi.ravel()
        l[problem.rows_lower] = lo.ravel()
        # Separation: n·e_i,k ≥ d_min − |L_i − L_j| + n·ê_j,k.
        row = problem.rows_separation
        for j in problem.separated:
            offset = np.asarray(p.neighbour_offsets[j], dtype=float)
            distance = np.linalg.norm(offset)
            l[row:row + n] = p.min_separation_m - distance + predicted[j] @ (offset / distance)
            row += n
        # Linear cost: the consensus term −2 q_c Σ_j ê_j,k · e_k, weighted per stage.
        q_e = q[:_NX * (n + 1)].reshape(n + 1, _NX)
        q_e[1:, :3] = -2.0 * p.weight_consensus * consensus * problem.stage[1:, None]
        problem.solver.update(q=q, l=l, u=u)
        result = problem.solver.solve(raise_error=False)
        outcome = _OUTCOMES.get(result.info.status, "other_failure")
        self.last_iterations = int(result.info.iter)
        self.last_solve_s = float(result.info.solve_time)
        self.counters["iterations"] += self.last_iterations
        self.last_status = outcome
        self.counters[outcome] += 1
        if outcome in _FLOWN:
            z = result.x
            self._plan_t = t_s
            self._plan_x = z[:_NX * (n + 1)].reshape(n + 1, _NX).copy()
            self._plan_u = z[_NX * (n + 1):_NX * (n + 1) + _NU * n].reshape(n, _NU).copy()
            if z[problem.slack_columns].max() > _SLACK_USED_M:
                self.counters["bounds_relaxed"] += 1
            return self._plan_u[0]
        k = int(math.floor((t_s - self._plan_t) / p.step_s + 1e-9)) if self._plan_u is not None else -1
        if not 0 <= k < n:
            self.counters["exhausted"] += 1
            raise PlanExhausted(f"vehicle {p.vehicle_id}: DMPC solve {outcome} at t={t_s:.3f} s and no "
                                f"earlier plan covers it")
        self.counters["fallback_steps"] += 1
        return self._plan_u[k]

    def _output(self, t_s, e, de, v_d, accel, euler_rad, a_d, j_d, neighbours) -> ControlOutput:
        """Eq. 16, Eq. 27, Eq. 29 on the commanded acceleration; margins and the first breach."""
        p = self.params
        m, g = p.mass_kg, p.gravity_mps2
        roll, pitch, yaw = euler_rad[0], euler_rad[1], euler_rad[2]
        tilt_factor = max(math.cos(roll) * math.cos(pitch), 0.17)      # as the BLF laws (80° floor)
        u1 = (g + float(accel[2])) * m / tilt_factor
        sat_thrust = not (0.0 <= u1 <= p.max_thrust_n)
        u1 = min(max(u1, 0.0), p.max_thrust_n)
        inv = m / max(u1, 0.1 * m * g)
        roll_d, pitch_d, sat_tilt = desired_roll_pitch(float(accel[0]) * inv, float(accel[1]) * inv, yaw,
                                                       math.sin(p.tilt_max_rad))
        euler_d = (roll_d, pitch_d, p.yaw_rad)
        if not math.isfinite(u1 + roll_d + pitch_d):
            raise ValueError(f"vehicle {p.vehicle_id}: non-finite control output at t={t_s}")
        margin, breach, weights = _margins(p, t_s, e, neighbours)
        plan_v = self._plan_x[1, 3:] if self._plan_x is not None else de
        alpha = tuple(float(v_d[i] + plan_v[i]) for i in range(3))
        return ControlOutput(u1, u1 / p.max_thrust_n, euler_d, nominal_euler_rate(a_d, j_d, p.yaw_rad, g),
                             tuple(e.tolist()), tuple(de.tolist()), weights, (0.0, 0.0, 0.0), alpha,
                             margin, bool(sat_tilt), sat_thrust, breach, accel_cmd=tuple(accel.tolist()))

    def plan_record(self, sample_time: float) -> bytes:
        """This vehicle's broadcast: the errors of its last solved plan (shifted plans keep their
        own time), or, before any, its measured error held over the horizon at ``sample_time``."""
        p = self.params
        if self._plan_x is not None:
            errors, t_plan = self._plan_x[:, :3], self._plan_t
        else:
            errors, t_plan = np.zeros((p.horizon_steps + 1, 3)), sample_time
        record = Plan(p.vehicle_id, self._sequence, t_plan, p.step_s, errors).encode()
        self._sequence += 1
        return record


def _margins(p: DmpcParams, t_s: float, e: np.ndarray, neighbours) -> tuple[float, BarrierBreach | None, tuple]:
    """Smallest (Ω − d)/Ω over the tracking and pair bounds, the first one reached (or None), and
    the tracking barrier weights B = Ω³/(Ω − |e|)³ per axis (for the logs; the MPC does not use them)."""
    margin, breach, weights = math.inf, None, []
    for i, axis in enumerate(AXES):
        omega = p.omega_track_m[i]
        d = abs(float(e[i]))
        gap = max(omega - d, GAP_FLOOR * omega)
        weights.append((omega / gap) ** 3)
        margin = min(margin, (omega - d) / omega)
        if breach is None and d >= omega * (1.0 - GAP_FLOOR):
            breach = BarrierBreach("track", axis, p.vehicle_id, None, d, omega, t_s)
        omega_pair = p.omega_pair_m[i]
        for j, e_j, _ in neighbours:
            d = abs(float(e[i]) - e_j[i])
            margin = min(margin, (omega_pair - d) / omega_pair)
            if breach is None and d >= omega_pair * (1.0 - GAP_FLOOR):
                breach = BarrierBreach("pair", axis, p.vehicle_id, j, d, omega_pair, t_s)
    return margin, breach, tuple(weights)
