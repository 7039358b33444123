# No obstacles: a wedge of 5 agents negotiates all of theta = (Psi, gamma, v_l, omega_l), the leader's speed
# included, with the goal-distance cost of the paper's footnote 3 regulating v_l so that the leader arrives
# at each goal. Starts with a little position and heading noise. Units: m, s, rad.
schema_version: 1
name: open-field
description: "5 agents in a wedge, no obstacles, v_l free, goal-distance cost, 2 waypoints"
seed: 0
world:
  duration: 60.0          # s
  plant_dt: 0.01          # s
  bounds: null
agents:
  count: 5
  initial: formation
  initial_noise: [0.05, 0.1]   # m, rad
  limits: {eps: 0.1, k_track: 1.5, v_max: 1.0, omega_max: 4.0}
formation:
  shape: wedge
  count: 5
  spacing: 0.5
  gamma_desired: 1.0
leader:
  initial: [0.0, 0.0, 0.0]
  v_l: 0.3                # m/s, initial value (free)
  omega_l: 0.0
  Psi: 0.0
  gamma: 1.0
obstacles: []
field: {d_inf: 0.5, margin: 0.15, k_n: 0.5, kappa: 0.2, bias: 0.1, d_cost: 0.6}
waypoints:
  points: [[8.0, 0.0], [8.0, 8.0]]
  radius: 1.0
mpc:
  horizon: 4.0
  dt: 0.05
  delta_execute: 0.4
  weights: {obstacle: 0.0, scale: 1.0, formation: 1.0, heading: 1.0, goal: 1.0}
  free: [Psi, gamma, v_l, omega_l]
  bounds: {Psi: [-3.14159, 3.14159], gamma: [0.3, 2.0], v_l: [0.0, 1.0], omega_l: [-1.0, 1.0]}
optimizer:
  method: pi
  k_G: 1.0
  k_P: 2.5
  k_I: 1.5
  rounds: 40              # per cycle: one round every 0.01 s of delta_execute = 0.4 s
  agreement_rounds: 10
  consensus_gain: 1.0
graph:
  kind: range
  range: 1.2
  k: 6
  file: null
  drop_probability: 0.0
