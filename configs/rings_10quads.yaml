# Ten quadcopters in two rings of five (a pentagonal prism) tracking a circle, from a ground
# start: take off, join, track, land, disarm.  Flown by `blf-fleet run configs/rings_10quads.yaml`
# (more than five vehicles: the launcher puts a Zenoh router in the middle).
#
# Formation around the virtual centre: an inner ring of radius 1.5 m (vehicles 1-5) and an outer
# ring of radius 3 m, 0.5 m higher (vehicles 6-10), spokes aligned. The centre flies a circle of
# radius 3 m at 4 m height, x = 3 sin(0.15 t), y = 3 cos(0.15 t). Every vehicle starts on the
# ground under its slot at t = 0, so the join paths are parallel and never cross.
#
# Graph: each ring is a cycle and every inner vehicle talks to the outer one on its spoke (15
# edges, 3 neighbours each). On this graph the law's differential modes see A ≈ (1 + 2·5.6)·e,
# about 12 times the common mode, so k_pos stays low; the pair barriers (0.5 m per axis) are what
# bounds how close two vehicles may come (closest slots: 1.5 m along a spoke, 1.76 m on the
# inner ring).

fleet: rings10
duration_s: 40
gravity_mps2: 9.81

controller:
  variant: compensated             # compensated (saturation-aware, README "The law under saturation")
                                   # | regularized (alpha = v_d - k1*A) | paper (Eq. 17), see E5
  compensated:                     # read by the compensated variant only (control/compensated.py)
    shaping_speed_mps: 0.5         # V: |alpha - v_d| <= V via V tanh(k1 A / V) [m/s]
    observer_gain_1_s: 2.0         # disturbance observer l [1/s]: no steady error under steady wind
    pair_weight: 0.5               # c on the inter-agent barriers in V1 (any c > 0 keeps them);
                                   # 0.5 slows the differential modes (x(1 + 2c lambda_max(L)))
    max_disturbance_mps2: 3.0      # clamp on each component of the estimate [m/s^2]
  yaw_deg: 0
  tilt_max_deg: 30
  gains:
    z: {k_pos: 1.0, k_vel: 4.0}
    x: {k_pos: 1.0, k_vel: 4.0}
    y: {k_pos: 1.0, k_vel: 4.0}
    attitude: {k_att: 40.0, k_rate: 40.0}
  omega:
    z: {track_m: 0.5, pair_m: 0.5}
    x: {track_m: 0.5, pair_m: 0.5}
    y: {track_m: 0.5, pair_m: 0.5}
    attitude_rad: 1.5
  attitude_filter: {natural_freq_rad_s: 60.0, damping: 0.9, max_rate_deg_s: 200, max_acc_fraction: 0.9}

rates: {control_hz: 100, attitude_hz: 500, physics_hz: 500}

graph:
  edges: [[1, 2], [2, 3], [3, 4], [4, 5], [5, 1], [6, 7], [7, 8], [8, 9], [9, 10], [10, 6], [1, 6], [2, 7], [3, 8], [4, 9], [5, 10]]

reference:
  type: helix                      # a circle: no climb
  centre_m: [0.0, 0.0, 4.0]
  radius_m: 3.0
  angular_rate_rad_s: 0.15

vehicle_defaults:
  mass_kg: 1.47
  inertia_kgm2: [0.01152, 0.01152, 0.0218]
  max_thrust_n: 30.0
  max_torque_nm: [3.0, 3.0, 0.75]

vehicles:
  - id: 1                         # inner ring
    offset_m: [0.000, 1.500, 0.0]
    initial: {position_m: [0.000, 4.500, 0.0]}
  - id: 2                         # inner ring
    offset_m: [-1.427, 0.464, 0.0]
    initial: {position_m: [-1.427, 3.464, 0.0]}
  - id: 3                         # inner ring
    offset_m: [-0.882, -1.214, 0.0]
    initial: {position_m: [-0.882, 1.786, 0.0]}
  - id: 4                         # inner ring
    offset_m: [0.882, -1.214, 0.0]
    initial: {position_m: [0.882, 1.786, 0.0]}
  - id: 5                         # inner ring
    offset_m: [1.427, 0.464, 0.0]
    initial: {position_m: [1.427, 3.464, 0.0]}
  - id: 6                         # outer ring
    offset_m: [0.000, 3.000, 0.5]
    initial: {position_m: [0.000, 6.000, 0.0]}
  - id: 7                         # outer ring
    offset_m: [-2.853, 0.927, 0.5]
    initial: {position_m: [-2.853, 3.927, 0.0]}
  - id: 8                         # outer ring
    offset_m: [-1.763, -2.427, 0.5]
    initial: {position_m: [-1.763, 0.573, 0.0]}
  - id: 9                         # outer ring
    offset_m: [1.763, -2.427, 0.5]
    initial: {position_m: [1.763, 0.573, 0.0]}
  - id: 10                         # outer ring
    offset_m: [2.853, 0.927, 0.5]
    initial: {position_m: [2.853, 3.927, 0.0]}

companion:
  takeoff_altitude_m: 2.0
  join_s: 10.0
  end_action: land

simulation:
  seed: 1
  ground_z_m: 0.0
