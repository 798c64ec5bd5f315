# Paper scenario: three quadcopters tracking a descending helix in a vertical column formation.
#
# Source: Sadeghzadeh-Nokhodberiz et al., "Distributed safe formation tracking control of
# multiquadcopter systems using barrier Lyapunov function", Front. Robot. AI 11:1370104 (2024),
# Section 6 ("Simulation results"). Errata E1-E9 are listed in /work/shared/DESIGN.md.
#
# What comes from the paper (Section 6):
#   * initial conditions: z = 0, 0.5, 1 m with z-dot = -0.08 m/s; x = 0 with x-dot = 1.5 m/s;
#     y = 3.9 m with y-dot = 0; attitude and angular rates 0 (x7 = x8 = 0);
#   * m = 1.47 kg, Ixx = Iyy = 0.01152 kg m^2, Izz = 0.0218 kg m^2, arm length L = 0.28 m
#     (L is not used: the model takes torques directly);
#   * barrier bounds: Omega7 = 1.5 rad (attitude), Omega1 = Omega1ij = 0.1 m (z),
#     Omega3 = Omega3ij = 0.49 m (x), Omega5 = Omega5ij = 0.25 m (y);
#   * reference, Eq. 34: z_id = -0.1 t + (0, 0.5, 1), x_id = 4 sin(0.5 t), y_id = 4 cos(0.5 t)
#     (erratum E8: the paper prints "y2d = y2d"; all three y references are 4 cos(0.5 t)),
#     written below as a helix for the formation's virtual centre plus per-vehicle z offsets;
#   * g = 9.8 m/s^2: the value that reproduces the paper's steady thrust of 14.48 N in Fig. 6,
#     m * sqrt(g^2 + a_c^2) with centripetal acceleration a_c = 4 * 0.5^2 = 1 m/s^2 (E7).
#
# What is ours, not the paper's:
#   * the graph: Fig. 2 is not in the text, so we assume the complete graph on three vehicles (E9);
#   * the gains k1..k8: the paper gives none (E9). The values below are our choice and may be
#     retuned; ENU yaw 0 (east), tilt limit, command-filter and loop-rate settings likewise;
#   * max thrust / torque limits (the paper has no saturation).
#
# Initial errors at t = 0: e_x = 0, e_y = 3.9 - 4 = -0.1 m, e_z = 0 for every vehicle, and zero
# pairwise differences, so the barrier precondition |e(0)| < Omega holds (checked at load).
# The reference descends 0.1 m/s, i.e. 6 m over the 60 s mission; there is no ground (see
# simulation.ground_z_m).

fleet: paper                       # fleet name, used in Zenoh keys blf/paper/...
duration_s: 60                     # tracking duration [s]
gravity_mps2: 9.8                  # [m/s^2], see E7 above
compare_with_paper: true           # this is the paper's scenario: reports show its Table 1 beside ours

controller:
  variant: compensated             # compensated (saturation-aware, README "The law under saturation")
                                   # | regularized (alpha = v_d - k1*A) | paper (Eq. 17), see E5
  compensated:                     # read by the compensated variant only (control/compensated.py)
    shaping_speed_mps: 0.5         # V: |alpha - v_d| <= V via V tanh(k1 A / V) [m/s]
    observer_gain_1_s: 2.0         # disturbance observer l [1/s]: no steady error under steady wind
    pair_weight: 0.5               # c on the inter-agent barriers in V1 (any c > 0 keeps them);
                                   # 0.5 slows the differential modes (x(1 + 2c lambda_max(L)))
    max_disturbance_mps2: 3.0      # clamp on each component of the estimate [m/s^2]
  yaw_deg: 0                       # desired yaw psi_d [deg; ENU: 0 = east, CCW positive]
  tilt_max_deg: 45                 # limit on the desired roll and pitch [deg]
  # OURS (E9): (k1,k2) z, (k3,k4) x, (k5,k6) y, (k7,k8) attitude [1/s]. Chosen by sweeping the
  # offline simulator for the smallest RMSE that stays inside the safe sets with neighbour data
  # 0-3 control steps old and 5 mm asymmetric initial errors. Higher k_pos is faster on paper but
  # the regularized law's velocity gain k1*B*(1 + 3|e|/(Omega - |e|)) (x3 on the differential
  # modes of the complete graph) then outruns the attitude loop: limit cycles, then a breach.
  gains:
    z: {k_pos: 3.5, k_vel: 8.0}
    x: {k_pos: 3.5, k_vel: 8.0}
    y: {k_pos: 3.5, k_vel: 8.0}
    attitude: {k_att: 60.0, k_rate: 60.0}
  omega:                           # barrier bounds, Section 6 of the paper
    z: {track_m: 0.1, pair_m: 0.1}     # Omega1, Omega1ij [m]
    x: {track_m: 0.49, pair_m: 0.49}   # Omega3, Omega3ij [m]
    y: {track_m: 0.25, pair_m: 0.25}   # Omega5, Omega5ij [m]
    attitude_rad: 1.5                  # Omega7 [rad]
  attitude_filter:                 # autopilot-side command filter (Farrell et al. 2009), ours
    natural_freq_rad_s: 80.0
    damping: 0.9
    max_rate_deg_s: 300            # rate limit of the filtered attitude reference
    max_acc_fraction: 0.9          # its acceleration limit, fraction of max torque / inertia

rates: {control_hz: 100, attitude_hz: 500, physics_hz: 500}   # [Hz]

graph:
  complete: true                   # assumed (E9): every vehicle hears the other two

reference:                         # the formation's virtual centre, Eq. 34 without the z offsets
  type: helix                      # x = 4 sin(0.5 t), y = 4 cos(0.5 t), z = -0.1 t
  centre_m: [0, 0, 0]              # [m; ENU]
  radius_m: 4.0                    # [m]
  angular_rate_rad_s: 0.5          # [rad/s]
  climb_rate_mps: -0.1             # [m/s; ENU, negative = descending]

vehicle_defaults:                  # Section 6 physical parameters, shared by all three
  mass_kg: 1.47
  inertia_kgm2: [0.01152, 0.01152, 0.0218]   # Ixx, Iyy, Izz [kg m^2; FLU body]
  max_thrust_n: 30.0               # ours: about twice the 14.4 N hover thrust [N]
  max_torque_nm: [3.0, 3.0, 0.75]  # ours: X frame, 0.28 m arms, 7.5 N per motor [N m; FLU body]

vehicles:                          # offsets [m; ENU]; initial state [m, m/s, deg]
  - id: 1
    offset_m: [0, 0, 0]
    initial: {position_m: [0, 3.9, 0.0], velocity_mps: [1.5, 0, -0.08], euler_deg: [0, 0, 0]}
  - id: 2
    offset_m: [0, 0, 0.5]
    initial: {position_m: [0, 3.9, 0.5], velocity_mps: [1.5, 0, -0.08], euler_deg: [0, 0, 0]}
  - id: 3
    offset_m: [0, 0, 1.0]
    initial: {position_m: [0, 3.9, 1.0], velocity_mps: [1.5, 0, -0.08], euler_deg: [0, 0, 0]}

companion:
  end_action: hold                 # there is no ground to land on in this scenario: hold at the end

simulation:                        # the paper's simulation is noise- and wind-free
  seed: 1
  ground_z_m: null                 # no ground: the reference descends below the start height
  wind: {mean_mps: [0, 0, 0], gust_std_mps: 0.0, gust_tau_s: 2.0, drag_n_s_per_m: 0.0}
  sensor_noise: {position_std_m: 0, velocity_std_mps: 0, attitude_std_rad: 0, rate_std_rad_s: 0}
