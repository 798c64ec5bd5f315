# Ground start: three quadcopters take off, join a triangle formation, fly a climbing helix in
# formation, land and disarm.  Flown by `blf-fleet run configs/ground_helix_3quads.yaml`.
#
# Sequence per vehicle (blf-companion): arm on the ground, NAV_TAKEOFF to takeoff_altitude_m,
# OFFBOARD, then the reference is blended from the vehicle's hover point into its formation slot
# over join_s (so every error starts inside its barrier), the formation tracks the helix for
# duration_s, then each vehicle lands (AUTO.LAND) and the autopilot disarms it on the ground.
#
# Formation: an equilateral triangle of 1 m radius around the virtual centre (1.73 m sides).
# The centre flies x = 2 + 2 sin(0.3 t), y = 2 cos(0.3 t), z = 3 + 0.05 t (Eq. 34's helix form).
# Barrier bounds of 0.5 m on every tracking and pair error keep the vehicles apart: along each
# axis no two vehicles drift more than 0.5 m from their relative slot positions.
# Gains are gentler than the paper scenario's: nothing starts near a barrier here.

fleet: helix3
duration_s: 30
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
  tilt_max_deg: 35
  gains:
    z: {k_pos: 2.0, k_vel: 4.0}
    x: {k_pos: 2.0, k_vel: 4.0}
    y: {k_pos: 2.0, k_vel: 4.0}
    attitude: {k_att: 40.0, k_rate: 40.0}
  omega:
    z: {track_m: 0.5, pair_m: 0.5}
    x: {track_m: 0.5, pair_m: 0.5}
    y: {track_m: 0.5, pair_m: 0.5}
    attitude_rad: 1.5
  attitude_filter: {natural_freq_rad_s: 60.0, damping: 0.9, max_rate_deg_s: 200, max_acc_fraction: 0.9}

rates: {control_hz: 100, attitude_hz: 500, physics_hz: 500}

graph:
  complete: true

reference:
  type: helix
  centre_m: [2.0, 0.0, 3.0]
  radius_m: 2.0
  angular_rate_rad_s: 0.3
  climb_rate_mps: 0.05

vehicle_defaults:
  mass_kg: 1.47
  inertia_kgm2: [0.01152, 0.01152, 0.0218]
  max_thrust_n: 30.0
  max_torque_nm: [3.0, 3.0, 0.75]

vehicles:                          # on the ground under their slots at the helix start (2, 2)
  - id: 1
    offset_m: [1.0, 0.0, 0.0]
    initial: {position_m: [3.0, 2.0, 0.0]}
  - id: 2
    offset_m: [-0.5, 0.866, 0.0]
    initial: {position_m: [1.5, 2.866, 0.0]}
  - id: 3
    offset_m: [-0.5, -0.866, 0.0]
    initial: {position_m: [1.5, 1.134, 0.0]}

companion:
  takeoff_altitude_m: 2.0          # climb 2 m with NAV_TAKEOFF before OFFBOARD
  join_s: 6.0                      # blend from the hover point into the formation [s]
  end_action: land

simulation:
  seed: 1
  ground_z_m: 0.0                  # flat ground at z = 0 (ENU)
