"""Benchmark: one vehicle's formation control step with two neighbours, as the companion calls it.

Prints p50 / p99 / mean in µs over many calls on a moving state (the paper's scenario, vehicle 1,
neighbours 2 and 3 with small errors).  The paper reports 53.7 µs per calculation (Table 1).
Beside it, the CPython floor of the same law (:func:`floor_step`: the `compensated` step's
arithmetic for one vehicle and two neighbours in straight-line plain floats, without the
controller's structure, breach bookkeeping or outputs); bench/fleet_scale.py sets the companion's
CPU per vehicle-step against it.
Usage:  .venv/bin/python bench/control_step.py [--calls N] [--variant V]
"""
import argparse
import math
import statistics
import time
from pathlib import Path

from blf_companion import assembly
from blf_companion.mission import load_mission

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "paper_3quads.yaml"

# The floor's constants (the paper's scenario's magnitudes; the cost does not depend on them).
_K1, _K2, _OMEGA, _OMEGA_PAIR, _PAIR_WEIGHT, _SHAPING = 1.0, 4.0, 0.5, 0.5, 1.0, 1.0
_MASS, _G, _U_MAX, _S_MAX, _ELL, _DT = 1.47, 9.81, 30.0, math.sin(0.6), 5.0, 0.01


def floor_step(pos, vel, euler, p_d, v_d, a_d, j_d, nbs, obs):
    """The `compensated` law for one vehicle, straight-line plain floats: the least CPython work
    a step of it takes. Per axis the log barrier with its pair terms and the saturated shaping
    (control/compensated.py, log_axis_law), the disturbance observer and Farrell's compensation
    state; then Eq. 16 (u1), Eq. 27 (u_v) with the direction-keeping tilt scale, Eq. 29 (roll,
    pitch) and the reference's attitude rate (E6). ``nbs``: ((e_j), (ė_j)) per neighbour [m, m/s;
    ENU]; ``obs``: [ζ, d̂, ξ] per axis and the last u1 [N], updated in place. Returns u1 [N],
    roll_d, pitch_d [rad] and the reference's roll rate [rad/s]."""
    cr, sr, cp, sp = math.cos(euler[0]), math.sin(euler[0]), math.cos(euler[1]), math.sin(euler[1])
    cy, sy = math.cos(euler[2]), math.sin(euler[2])
    f = obs[3] / _MASS
    a_r = (f * (cr * sp * cy + sr * sy), f * (cr * sp * sy - sr * cy), f * cr * cp - _G)
    om2, op2 = _OMEGA * _OMEGA, _OMEGA_PAIR * _OMEGA_PAIR
    w = [0.0, 0.0, 0.0]
    for i in range(3):
        zeta, d_hat, xi = obs[i]
        e, e_dot = pos[i] - p_d[i], vel[i] - v_d[i]
        d2 = e * e
        den = om2 - d2
        b = om2 / den
        A, A_dot = b * e, e_dot * b * (om2 + d2) / den
        for e_j, e_dot_j in nbs:
            delta = e - e_j[i]
            dd2 = delta * delta
            den = op2 - dd2
            b = op2 / den
            A += 2.0 * _PAIR_WEIGHT * b * delta
            A_dot += 2.0 * _PAIR_WEIGHT * (e_dot - e_dot_j[i]) * b * (op2 + dd2) / den
        th = math.tanh(_K1 * A / _SHAPING)
        z = e_dot + _SHAPING * th
        w[i] = a_d[i] - _K1 * (1.0 - th * th) * A_dot - A - _K2 * z - d_hat
        zeta += _DT * (a_r[i] + d_hat)
        obs[i] = (zeta, _ELL * (vel[i] - zeta), xi + _DT * (a_r[i] - w[i] - _K2 * xi))
    u1 = min(max((_G + w[2]) * _MASS / max(cr * cp, 0.17), 0.0), _U_MAX)
    obs[3] = u1
    u_v3, u_v5 = w[0] * _MASS / u1, w[1] * _MASS / u1
    b, a = u_v3 * sy - u_v5 * cy, u_v3 * cy + u_v5 * sy
    q = a * a + _S_MAX * _S_MAX * b * b
    lam = _S_MAX / math.sqrt(q) if q > _S_MAX * _S_MAX else 1.0
    roll = math.asin(max(-_S_MAX, min(_S_MAX, lam * b)))
    pitch = math.asin(max(-_S_MAX, min(_S_MAX, lam * a / math.cos(roll))))
    ax, ay, az = a_d[0], a_d[1], a_d[2] + _G            # the reference's roll rate (E6, yaw 0)
    thrust = math.sqrt(ax * ax + ay * ay + az * az)
    thrust_dot = (ax * j_d[0] + ay * j_d[1] + az * j_d[2]) / thrust
    return u1, roll, pitch, (ay * thrust_dot - j_d[1] * thrust) / (thrust * thrust)


def floor_us(calls: int = 20_000) -> float:
    """p50 of :func:`floor_step` [µs] over ``calls`` calls on a moving state (one vehicle, two
    neighbours): the median, so that a shared machine's preemptions, which hit few calls, do not
    move it."""
    obs = [(0.0, 0.0, 0.0)] * 3 + [_MASS * _G]
    times = []
    for k in range(calls):
        wobble = 1e-3 * math.sin(0.37 * k)
        pos, vel = (wobble, -wobble, 5.0 + 0.5 * wobble), (-wobble, 0.0, wobble)
        nbs = (((0.5 * wobble, wobble, 0.0), (0.0, 0.1 * wobble, 0.0)),
               ((-wobble, 0.0, 0.2 * wobble), (0.1 * wobble, 0.0, 0.0)))
        t0 = time.perf_counter_ns()
        floor_step(pos, vel, (0.05, -0.08, 0.0), (0.0, 0.0, 5.0), (0.1, 0.0, 0.0), (0.0, 0.01, 0.0),
                   (0.0, 0.0, 0.001), nbs, obs)
        times.append(time.perf_counter_ns() - t0)
    times.sort()
    return times[len(times) // 2] / 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=50_000, help="number of timed steps (default 50000)")
    parser.add_argument("--variant", default=None, help="controller variant (default: the mission's)")
    args = parser.parse_args()
    mission = load_mission(CONFIG)
    ctrl = assembly.formation_controller(mission, 1, args.variant)
    ref = mission.vehicle_reference(1)
    times = []
    for k in range(args.calls):
        t = 0.01 * (k % 6000)
        s = ref.sample(t)
        p, v = s.position_m.tolist(), s.velocity_mps.tolist()
        a, j = s.acceleration_mps2.tolist(), s.jerk_mps3.tolist()
        wobble = 1e-3 * math.sin(0.37 * k)
        pos = [p[0] + wobble, p[1] - wobble, p[2] + 0.5 * wobble]
        vel = [v[0] - wobble, v[1], v[2] + wobble]
        nbs = [(2, (0.5 * wobble, wobble, 0.0), (0.0, 0.1 * wobble, 0.0)),
               (3, (-wobble, 0.0, 0.2 * wobble), (0.1 * wobble, 0.0, 0.0))]
        euler = (0.05, -0.08, 0.0)
        t0 = time.perf_counter_ns()
        ctrl.step(t, pos, vel, euler, p, v, a, j, nbs)
        times.append(time.perf_counter_ns() - t0)
    times.sort()
    us = [x / 1000 for x in times]
    print(f"{ctrl.params.variant}: control step, 1 vehicle + 2 neighbours, {args.calls} calls: "
          f"p50 {us[len(us) // 2]:.2f} µs, p99 {us[int(len(us) * 0.99)]:.2f} µs, "
          f"mean {statistics.fmean(us):.2f} µs  (paper, Table 1: 53.7 µs); CPython floor of the law "
          f"(floor_step) p50 {floor_us():.2f} µs")


if __name__ == "__main__":
    main()
