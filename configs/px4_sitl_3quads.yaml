# Three companions flying three EXTERNAL PX4 SITL instances (no sim-plant): the same processes
# that fly the bundled SITL, pointed at PX4 by its URLs.
#
# Start the autopilots first, e.g. from a PX4-Autopilot checkout (multi-vehicle SITL):
#     Tools/simulation/gazebo-classic/sitl_multiple_run.sh -n 3 -m iris
# Instance i (0-based) then serves the offboard API on UDP 14540+i with MAV_SYS_ID i+1 (the
# PX4 SITL convention this file's autopilot_url and mavlink_system_id follow), then run
#     blf-fleet run configs/px4_sitl_3quads.yaml
# which starts only the Zenoh side and the companions ("autopilots: external").
#
# Differences from sim-plant that matter:
#   * thrust: the companion learns each vehicle's hover thrust in flight (companion.hover_thrust,
#     PX4's hover-thrust estimator run on the companion) and maps newtons through it, so
#     max_thrust_n needs no tuning: a rough figure (about twice the weight) is the law's thrust
#     limit and the estimator's first guess (mass * g / max_thrust_n);
#   * PX4 publishes no release (REL_MS): mission time zero is agreed on the Zenoh bus
#     (companion.start: bus) once every vehicle is airborne in OFFBOARD;
#   * PX4's own attitude controller replaces the paper's Eq. 30 (our attitude gains are unused);
#   * one frame for the fleet: each PX4 instance's LOCAL_POSITION_NED is relative to its own EKF
#     origin (its spawn point: sitl_multiple_run.sh spawns instance i at y = 3 i m), so every
#     companion converts its vehicle's positions into the ENU frame at frame.origin (PX4 SITL's
#     default home; on a real field, any point near it) from the autopilot's GPS_GLOBAL_ORIGIN.
#     offset_m and the reference are in that frame; initial is where each vehicle stands in it
#     (for blf-fleet validate / simulate).
# Only the loopback addresses below are used; nothing leaves the machine.

fleet: px4sitl
autopilots: external
frame:
  origin: [47.397742, 8.545594, 488.0]   # [deg, deg, m AMSL]: PX4 SITL's (Gazebo's) default home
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
  yaw_deg: 90                      # ENU 90 deg = north, PX4's yaw 0
  tilt_max_deg: 25
  gains:
    z: {k_pos: 1.5, k_vel: 3.0}
    x: {k_pos: 1.5, k_vel: 3.0}
    y: {k_pos: 1.5, k_vel: 3.0}
    attitude: {k_att: 20.0, k_rate: 20.0}   # unused on PX4 (its own attitude loop flies)
  omega:
    z: {track_m: 0.6, pair_m: 0.6}
    x: {track_m: 0.6, pair_m: 0.6}
    y: {track_m: 0.6, pair_m: 0.6}
    attitude_rad: 1.5

graph:
  complete: true

reference:
  type: helix
  centre_m: [0.0, 0.0, 3.0]
  radius_m: 2.0
  angular_rate_rad_s: 0.2
  climb_rate_mps: 0.0

vehicle_defaults:
  mass_kg: 1.5
  inertia_kgm2: [0.029, 0.029, 0.055]
  max_thrust_n: 30.0               # rough (about 2 x weight): hover thrust is learnt in flight
  max_torque_nm: [2.0, 2.0, 0.5]

vehicles:
  - id: 1
    mavlink_system_id: 1
    autopilot_url: udpin:127.0.0.1:14540
    offset_m: [1.0, 0.0, 0.0]
    initial: {position_m: [0.0, 0.0, 0.0]}
  - id: 2
    mavlink_system_id: 2
    autopilot_url: udpin:127.0.0.1:14541
    offset_m: [-0.5, 0.866, 0.0]
    initial: {position_m: [0.0, 3.0, 0.0]}
    ekf_origin_offset_m: [0.0, 3.0, 0.0]   # sim-plant: its EKF origin at its spawn point, as PX4's
  - id: 3
    mavlink_system_id: 3
    autopilot_url: udpin:127.0.0.1:14542
    offset_m: [-0.5, -0.866, 0.0]
    initial: {position_m: [0.0, 6.0, 0.0]}
    ekf_origin_offset_m: [0.0, 6.0, 0.0]

companion:
  start: bus                       # PX4 has no release message: agree on time zero over Zenoh
  takeoff_altitude_m: 2.5
  join_s: 8.0
  end_action: land
  connect_timeout_s: 60
  hover_thrust: {estimate: true}   # u1 -> PX4 thrust through the hover thrust learnt in flight

simulation:
  ground_z_m: 0.0
  # Simulated (blf-fleet simulate, sim-plant --config) the rotors are not what max_thrust_n says:
  # an iris-like 24.5 N maximum (the autopilot knows it; the companion learns it).
  rotors: {max_thrust_scale: 0.8167}
