# The paper's line trial (Droge, Sec. IV-B, Fig. 4 top row): 7 agents abreast cross an obstacle field by
# waypoints, negotiating the formation's rotation Psi, scale gamma and the leader's turn rate omega_l while
# the leader's speed v_l is held at 0.5 m/s (the paper's footnote 2). Other values: the schema defaults.
#
# The field: four gates along the waypoint path, 2.0-2.5 m between obstacle surfaces (the gate near
# x = 16 m is 1.8 m), plus side obstacles. The line is 3 m wide at gamma = 1, so it cannot pass a gate as it
# is: it must shrink (gamma ~ 0.4-0.6) or rotate toward a column. The path is ~26 m: ~52 s at 0.5 m/s.
# Units: m, s, rad.
schema_version: 1
name: paper-line
description: "7 agents in a line cross an obstacle field by 4 waypoints (paper Fig. 4, top)"
seed: 0
world:
  duration: 90.0          # s; ~52 s of path plus detours
  plant_dt: 0.01          # s
  bounds: null
agents:
  count: 7
  initial: formation      # on the desired points of the initial leader pose
  initial_noise: [0.0, 0.0]
  limits: {eps: 0.1, k_track: 1.5, v_max: 1.0, omega_max: 4.0}
formation:
  shape: line
  count: 7
  spacing: 0.5            # m; 3 m wide at gamma = 1
  gamma_desired: 1.0
leader:
  initial: [0.0, 0.0, 0.0]   # x, y, psi_l
  v_l: 0.5                # m/s, fixed (not in mpc.free)
  omega_l: 0.0
  Psi: 0.0
  gamma: 1.0
obstacles:
  # gate A (x ~ 4), 2.5 m gap
  - {center: [4.0, 1.8], radius: 0.5}
  - {center: [4.3, -1.9], radius: 0.7}
  # gate B on the leg (7, 0) -> (13, 2.5), 2.1 m gap
  - {center: [9.4, 2.7], radius: 0.5}
  - {center: [10.6, -0.3], radius: 0.6}
  # gate C on the leg (13, 2.5) -> (19, 1), 1.8 m gap
  - {center: [16.3, 3.0], radius: 0.4}
  - {center: [15.6, 0.2], radius: 0.7}
  # gate D on the leg (19, 1) -> (25, 0), 2.0 m gap
  - {center: [22.2, 2.0], radius: 0.5}
  - {center: [21.7, -1.1], radius: 0.6}
  # beside the path
  - {center: [7.2, 3.0], radius: 0.3}
  - {center: [12.3, -1.6], radius: 0.4}
field: {d_inf: 0.5, margin: 0.15, k_n: 0.5, kappa: 0.2, bias: 0.1, d_cost: 0.6}
waypoints:
  points: [[7.0, 0.0], [13.0, 2.5], [19.0, 1.0], [25.0, 0.0]]
  radius: 1.0             # m
mpc:
  horizon: 4.0            # s
  dt: 0.05                # s
  delta_execute: 0.4      # s
  weights: {obstacle: 1.0, scale: 1.0, formation: 1.0, heading: 1.0, goal: 0.0}   # the paper's "all ones"
  free: [Psi, gamma, omega_l]
  bounds: {Psi: [-3.14159, 3.14159], gamma: [0.3, 2.0], v_l: [0.0, 1.0], omega_l: [-1.0, 1.0]}
optimizer:
  method: pi
  k_G: 1.0
  k_P: 2.5
  k_I: 1.5
  rounds: 40              # per cycle: one round every 0.01 s of delta_execute = 0.4 s
  agreement_rounds: 10    # the last 10 only average theta and the leader pose: disagreement at the switch < 2e-4
  step_rule: tracking     # Newton steps on the tracked team gradient and curvature; `jacobi`: the paper's PI steps
  consensus_gain: 1.0
graph:
  kind: range
  range: 2.0              # m: more than the widest gap an obstacle opens between two agents passing it on
                          # either side, 2 (r_max + margin + eps) = 2 (0.7 + 0.15 + 0.1) = 1.9 m. At 1.2 m a
                          # real-time run split around gate C (agents 2 and 3 1.49 m apart): two teams then
                          # negotiate apart (theta disagreement 0.36, formation error 0.66 m)
  k: 6
  file: null
  drop_probability: 0.0
