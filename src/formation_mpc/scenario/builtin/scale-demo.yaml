# Scale demo: 1,000 robots in a 32 x 32 grid formation (0.5 m apart, ~15.5 m wide) cross an
# obstacle field by two waypoints. Every robot optimizes with the robots within 2.5 m only (range graph).
# mpc.speed_feasible bounds the leader's turn rate and the per-cycle change of Psi and gamma so that even
# the outer robots, 11 m from the leader, can follow within their own v_max (sim.speed_feasible_limits).
# Units: m, s, rad.
schema_version: 1
name: scale-demo
description: "1,000 robots in a grid formation cross an obstacle field"
seed: 0
world:
  duration: 100.0
  plant_dt: 0.01
  bounds: null
  log_every: 10           # record every 10th plant step (0.1 s): run.npz stays ~70 MB
agents:
  count: 1000
  initial: formation
  initial_noise: [0.0, 0.0]
  limits: {eps: 0.1, k_track: 1.5, v_max: 1.0, omega_max: 4.0}
formation:
  shape: grid
  count: 1000
  spacing: 0.5
  gamma_desired: 1.0
leader:
  initial: [0.0, 0.0, 0.0]
  v_l: 0.5
  omega_l: 0.0
  Psi: 0.0
  gamma: 1.0
obstacles:
  - {center: [14.0, -4.0], radius: 0.6}
  - {center: [15.5, 3.5], radius: 0.5}
  - {center: [18.0, 0.5], radius: 0.8}
  - {center: [20.0, -7.0], radius: 0.5}
  - {center: [21.5, 6.5], radius: 0.6}
  - {center: [23.0, -2.5], radius: 0.4}
  - {center: [25.0, 3.0], radius: 0.7}
  - {center: [27.0, -5.5], radius: 0.5}
  - {center: [28.5, 0.0], radius: 0.6}
  - {center: [30.0, 7.5], radius: 0.4}
  - {center: [32.0, -3.0], radius: 0.8}
  - {center: [33.5, 4.5], radius: 0.5}
  - {center: [35.0, -8.0], radius: 0.6}
  - {center: [36.5, 1.5], radius: 0.4}
  - {center: [38.0, -1.5], radius: 0.5}
  - {center: [40.0, 6.0], radius: 0.7}
  - {center: [41.5, -5.0], radius: 0.6}
  - {center: [43.0, 2.5], radius: 0.5}
  - {center: [45.0, -2.0], radius: 0.3}
  - {center: [46.5, 5.0], radius: 0.5}
field: {d_inf: 0.5, margin: 0.15, k_n: 0.5, kappa: 0.2, bias: 0.1, d_cost: 0.6}
waypoints:
  points: [[30.0, 0.0], [50.0, 2.0]]
  radius: 1.5
mpc:
  horizon: 4.0
  dt: 0.05
  delta_execute: 0.4
  weights: {obstacle: 1.0, scale: 1.0, formation: 1.0, heading: 1.0, goal: 0.0}
  free: [Psi, gamma, omega_l]
  bounds: {Psi: [-0.5, 0.5], gamma: [0.5, 1.2], v_l: [0.0, 1.0], omega_l: [-1.0, 1.0]}
  speed_feasible: true
optimizer:
  method: pi
  k_G: 1.0
  k_P: 2.5
  k_I: 1.5
  step_rule: jacobi       # the paper's PI steps: with 15 gradient rounds on a 13-hop graph the tracked Newton
                          # steps cannot average the team's gradient either, and over the first 30 s they took
                          # 5.5x the time (515 s against 93 s) for a larger error (mean 0.023 m, max 2.04 m
                          # against 0.016 m, 1.55 m)
  rounds: 40
  agreement_rounds: 25
  agreement: average
  consensus_gain: 1.0
graph:
  kind: range
  range: 2.5              # m: ~76 neighbours, a graph diameter of ~13 hops instead of 31, and wider than the
                          # gap the largest obstacle opens (2 (0.8 + 0.15 + 0.1) = 2.1 m), so robots held up
                          # behind an obstacle stay connected. Disagreement at the switch with the 25 averaging
                          # rounds: <= 0.01 (0.04 with the 8 grid neighbours, range 0.8 m)
  k: 6
  file: null
  drop_probability: 0.0
