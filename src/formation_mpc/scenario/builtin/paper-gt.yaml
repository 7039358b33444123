# The paper's GT trial (Droge, Sec. IV-B, Fig. 4 bottom row): the 16-agent "GT" (Georgia Tech logo)
# formation crosses the same obstacle field by the same waypoints as paper-line, negotiating Psi, gamma and
# omega_l with v_l held at 0.5 m/s. The GT is 1.5 m across at gamma = 1: it must shrink to gamma ~ 0.7 for
# the 1.8 m gate near x = 16 m (rotation helps it little). Units: m, s, rad.
schema_version: 1
name: paper-gt
description: "16 agents in a GT formation cross the paper-line obstacle field (paper Fig. 4, bottom)"
seed: 0
world:
  duration: 90.0          # s
  plant_dt: 0.01          # s
  bounds: null
agents:
  count: 16
  initial: formation
  initial_noise: [0.0, 0.0]
  limits: {eps: 0.1, k_track: 1.5, v_max: 1.0, omega_max: 4.0}
formation:
  shape: gt               # 16 agents; nearest-neighbour distances 0.19-0.57 m at gamma = 1
  spacing: 0.5            # gt scale 1
  gamma_desired: 1.0
leader:
  initial: [0.0, 0.0, 0.0]
  v_l: 0.5                # m/s, fixed
  omega_l: 0.0
  Psi: 0.0
  gamma: 1.0
obstacles:
  - {center: [4.0, 1.8], radius: 0.5}
  - {center: [4.3, -1.9], radius: 0.7}
  - {center: [9.4, 2.7], radius: 0.5}
  - {center: [10.6, -0.3], radius: 0.6}
  - {center: [16.3, 3.0], radius: 0.4}
  - {center: [15.6, 0.2], radius: 0.7}
  - {center: [22.2, 2.0], radius: 0.5}
  - {center: [21.7, -1.1], radius: 0.6}
  - {center: [7.2, 3.0], radius: 0.3}
  - {center: [12.3, -1.6], radius: 0.4}
field: {d_inf: 0.5, margin: 0.15, k_n: 0.5, kappa: 0.2, bias: 0.1, d_cost: 0.6}
waypoints:
  points: [[7.0, 0.0], [13.0, 2.5], [19.0, 1.0], [25.0, 0.0]]
  radius: 1.0
mpc:
  horizon: 4.0
  dt: 0.05
  delta_execute: 0.4
  weights: {obstacle: 1.0, scale: 1.0, formation: 1.0, heading: 1.0, goal: 0.0}
  free: [Psi, gamma, omega_l]
  # gamma <= 1.5: at gamma = 2 the range graph of the GT fell apart into two parts (with a 1.2 m range)
  bounds: {Psi: [-3.14159, 3.14159], gamma: [0.3, 1.5], v_l: [0.0, 1.0], omega_l: [-1.0, 1.0]}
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
  range: 2.0              # m: as paper-line, more than the widest gap an obstacle opens between two agents
                          # passing it on either side, 2 (0.7 + 0.15 + 0.1) = 1.9 m
  k: 6
  file: null
  drop_probability: 0.0
