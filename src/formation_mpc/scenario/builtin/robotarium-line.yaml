# A line of 5 robots crosses the Robotarium's arena (3.2 m x 2 m) through a gate, sized for its robots:
# 0.11 m across, wheels at most 0.2 m/s at the rim (|v +- 0.055 omega| <= 0.2), 0.033 s steps. The line is 1.2 m wide at
# gamma = 1 and the gate leaves 0.56 m between the obstacles' surfaces (0.36 m once inflated by the field's
# margin), so the line must shrink (gamma is kept >= 0.6: robots stay 0.18 m apart) and rotate toward a column
# to pass. The controller scales (v, omega) into the wheels' limit (agents.limits.wheel; 12.4 rad/s of the
# Robotarium's 12.5 leaves room for rounding): straight driving may use 0.198 m/s, turns trade speed for rate.
# The leader drives at 0.08 m/s; the path is ~2.4 m: ~30 s. Run it with `formation-mpc robotarium`.
# Units: m, s, rad.
schema_version: 1
name: robotarium-line
description: "5 Robotarium robots in a line pass a gate by 3 waypoints in the 3.2 x 2 m arena"
seed: 0
world:
  duration: 70.0          # s
  plant_dt: 0.033         # s: the Robotarium's step
  bounds: [-1.6, 1.6, -1.0, 1.0]
agents:
  count: 5
  initial: formation
  initial_noise: [0.0, 0.0]
  limits:
    eps: 0.05
    k_track: 1.0
    omega_max: 2.0
    wheel: {radius: 0.016, axle: 0.11, max_speed: 12.4}   # m, m, rad/s: the GRITSbot's
formation:
  shape: line
  count: 5
  spacing: 0.3            # m
  gamma_desired: 1.0
leader:
  initial: [-1.2, 0.0, 0.0]
  v_l: 0.08               # m/s, fixed
  omega_l: 0.0
  Psi: 0.0
  gamma: 1.0
obstacles:
  - {center: [0.0, 0.75], radius: 0.2}
  - {center: [0.0, -0.75], radius: 0.2}
field: {d_inf: 0.15, margin: 0.07, k_n: 0.5, kappa: 0.2, bias: 0.1, d_cost: 0.25}
waypoints:
  points: [[-0.5, 0.0], [0.5, 0.0], [1.1, 0.0]]
  radius: 0.1             # m
mpc:
  horizon: 4.0            # s
  dt: 0.1                 # s
  delta_execute: 0.33     # s: 10 Robotarium steps
  weights: {obstacle: 1.0, scale: 1.0, formation: 5.0, heading: 1.0, goal: 0.0}
  free: [Psi, gamma]
  bounds: {Psi: [-0.6, 0.6], gamma: [0.7, 1.2], v_l: [0.0, 0.1], omega_l: [-0.5, 0.5]}
  robust_scale: 0.2
optimizer:
  method: pi
  rounds: 30
  agreement_rounds: 10
graph:
  kind: complete
safety:
  radius: 0.055           # m: the GRITSbot is 0.11 m across
  min_distance: 0.16      # m between centres: the simulator's collision test (points 0.025 m ahead of the
                          # centres, 0.135 m apart) passes for robots side by side or following each other
