"""The team simulator: N agents' plants at the plant step, Algorithm 1 running on all of them.

Each agent applies the ε-point controller with its *executed* parameters while the optimizer works on the
next ones (paper Sec. III-B). Because the plant does not depend on the rounds in flight, one cycle is
simulated as: predict x_0 at t_0 (the agents' own model), run the cycle's communication rounds, step
the plants over [t, t_0], switch. Everything is vectorized over agents; the only Python loops are over
cycles, rounds and plant steps.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from formation_mpc.centralized import solve_centralized
from formation_mpc.consensus import PIGains
from formation_mpc.errors import ScenarioError
from formation_mpc.graph import GraphSpec, build_graph, graph_from_edges
from formation_mpc.metrics import min_separation
from formation_mpc.mpc import CycleLog, MPCSettings, TeamMPC
from formation_mpc.obstacles import clearance, reachable
from formation_mpc.optimality import cycle_gap
from formation_mpc.plant import plant_step
from formation_mpc.rollout import CostParams
from formation_mpc.scenario import Scenario


@dataclass(frozen=True)
class TeamSetup:
    """A fully resolved team task (what a scenario file becomes).

    tau (N, 2) offsets [m]; limits (N, 4) [ε, k_track, v_max, ω_max]; poses0 (N, 3) initial poses;
    leader0 (3,) initial leader pose; theta0 (4,) initial (Ψ, γ, v_l, ω_l); obstacles (M, 3);
    waypoints (W, 2) and their arrival radius [m]; duration and plant_dt [s]; mpc; graph; seed;
    optimizer "pi" (distributed) or "centralized" (the SciPy reference, one shared θ).
    """

    tau: NDArray[np.float64]
    limits: NDArray[np.float64]
    poses0: NDArray[np.float64]
    leader0: NDArray[np.float64]
    theta0: NDArray[np.float64]
    obstacles: NDArray[np.float64]
    waypoints: NDArray[np.float64]
    waypoint_radius: float
    duration: float
    plant_dt: float
    mpc: MPCSettings
    graph: GraphSpec
    seed: int = 0
    optimizer: str = "pi"
    log_every: int = 1
    #: per cycle, compare the switched θ with the centralized optimum of the cycle's problem (`optimality`)
    check_optimality: bool = False

    @property
    def n_agents(self) -> int:
        return int(self.tau.shape[0])

    @classmethod
    def from_scenario(cls, scn: Scenario, *, optimizer: str | None = None, log_every: int | None = None) -> TeamSetup:
        """The team task a validated scenario describes (start noise drawn with the scenario's seed)."""
        opt = scn.optimizer
        rho = scn.rho()
        r = [float(x) for x in rho]
        steps = round(scn.mpc.horizon / scn.mpc.dt)
        cost = CostParams(r[0], r[1], r[2], r[3], r[4], scn.formation.gamma_desired, steps, scn.mpc.dt,
                          scn.mpc.robust_scale)  # fmt: skip
        clip = math.inf if scn.mpc.gradient_clip is None else scn.mpc.gradient_clip
        gains = PIGains(opt.k_G, opt.k_P, opt.k_I, opt.step, opt.step_rule, opt.damping)
        settings = MPCSettings(
            cost=cost, field=scn.field_params(), free=scn.free_mask(), bounds=scn.bounds_array(),
            gradient_clip=clip, gains=gains, change_weight=scn.change_weight_array(),
            rounds=opt.rounds, agreement_rounds=opt.agreement_rounds, agreement=opt.agreement,
            consensus_gain=opt.consensus_gain, delta_execute=scn.mpc.delta_execute,
        )  # fmt: skip
        if scn.mpc.speed_feasible:
            v_l_max = settings.bounds[2, 1] if settings.free[2] else abs(float(scn.theta0()[2]))
            bounds, rate = speed_feasible_limits(scn.offsets(), scn.limits(), settings.bounds, settings.delta_execute,
                                                 v_l_max)  # fmt: skip
            settings = dataclasses.replace(settings, bounds=bounds, rate_limit=rate)
        g = scn.graph
        return cls(
            tau=scn.offsets(), limits=scn.limits(), poses0=scn.initial_poses(), leader0=scn.leader_pose0(),
            theta0=scn.theta0(), obstacles=scn.obstacles_array(), waypoints=scn.waypoints_array(),
            waypoint_radius=scn.waypoints.radius, duration=scn.world.duration, plant_dt=scn.world.plant_dt,
            mpc=settings, graph=GraphSpec(g.kind, g.range, g.k, g.file, g.drop_probability), seed=scn.seed,
            optimizer=optimizer or opt.method, log_every=log_every or scn.world.log_every,
        )  # fmt: skip


def speed_feasible_limits(
    tau: NDArray[np.float64],
    limits: NDArray[np.float64],
    bounds: NDArray[np.float64],
    delta_execute: float,
    v_l_max: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(bounds (4, 2), per-cycle rate limits (4,)) that keep every agent's desired motion within its limits.

    Agent i's spare speed is s_i = v_max_i − v_l,max (v_l,max: the largest leader speed, its upper bound if v_l
    is free). Half of it goes to turning: a desired ε-point at offset γτ_i moves at most (γ‖τ_i‖ + ε_i)|ω_l|
    faster than the leader (eqs. 4–7), so |ω_l| ≤ min_i (s_i/2) / (γ_max ‖τ_i‖ + ε_i), and ω_fd = ω_l needs
    |ω_l| ≤ ω_max_i. A quarter goes to reshaping: a change of Ψ or γ between cycles moves the desired point by
    γ‖τ_i‖ |ΔΨ| or ‖τ_i‖ |Δγ|, to be covered within one cycle δ: |ΔΨ| ≤ (s_i/4) δ / (γ_max ‖τ_i‖),
    |Δγ| ≤ (s_i/4) δ / ‖τ_i‖. The last quarter is left for tracking. v_l keeps its bounds and no rate limit.
    For a small team these are loose; for 1,000 robots they keep the outer ones from saturating.
    """
    r = np.linalg.norm(tau, axis=1)
    eps, v_max, w_max = limits[:, 0], limits[:, 2], limits[:, 3]
    spare = v_max - v_l_max
    if np.any(spare <= 0.0):
        raise ScenarioError(
            f"mpc.speed_feasible: v_l up to {v_l_max:g} m/s leaves agent {int(np.argmin(spare))} no speed to spare "
            f"(its v_max is {v_max.min():g} m/s); lower the leader's speed or raise agents.limits.v_max"
        )
    g_max = bounds[1, 1]
    w_lim = float(min(np.min(0.5 * spare / (g_max * r + eps)), np.min(w_max)))
    out = bounds.copy()
    out[3] = np.clip(out[3], -w_lim, w_lim)
    reshape = 0.25 * spare * delta_execute
    r_safe = np.maximum(r, 1e-9)
    rate = np.array([np.min(reshape / (g_max * r_safe)), np.min(reshape / r_safe), np.inf, np.inf])
    return out, rate


@dataclass
class RunResult:
    """A run's records. Arrays per logged plant step (T,), per cycle (C,), as documented in the README."""

    time: NDArray[np.float64]  # (T,) [s]
    poses: NDArray[np.float64]  # (T, N, 3) [m, m, rad]
    inputs: NDArray[np.float64]  # (T, N, 2) [m/s, rad/s], the input applied from time[k] on
    desired: NDArray[np.float64]  # (T, N, 2) commanded desired points q_fd from the executed values [m]
    cycle_time: NDArray[np.float64]  # (C,) switch times t_0 [s]
    theta: NDArray[np.float64]  # (C, N, 4) θ^i switched to
    leader: NDArray[np.float64]  # (C, N, 3) leader pose estimates at t_0 switched to
    theta_spread: NDArray[np.float64]  # (C, 4) disagreement per θ component at the switch
    leader_spread: NDArray[np.float64]  # (C, 2) leader-pose disagreement [m, rad] at the switch
    team_cost: NDArray[np.float64]  # (C,) Σ_i J_i at the cycle's last PI round
    goal: NDArray[np.float64]  # (C, 2) the goal broadcast during the cycle
    waypoint_index: NDArray[np.int64]  # (C,)
    tau: NDArray[np.float64]
    obstacles: NDArray[np.float64]
    waypoints: NDArray[np.float64]
    reached: bool  # the last waypoint was reached
    min_clearance: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))
    # (T,) closest agent centre to an obstacle surface per logged step [m] (inf without obstacles)
    min_separation: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))
    # (T,) closest pair of agent centres per logged step [m]
    optimality_gap: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))
    # (C,) relative gap of the switched θ to the cycle's team optimum (`optimality.cycle_gap`), when checked
    wall_time: float = 0.0

    def arrays(self) -> dict[str, NDArray]:
        """The arrays written to run.npz."""
        out = {k: v for k, v in dataclasses.asdict(self).items() if isinstance(v, np.ndarray)}
        out["reached"] = np.array(self.reached)
        return out


def _desired_points(team: TeamMPC, t: float, tau: NDArray[np.float64]) -> NDArray[np.float64]:
    lead = team.leader_at(t)
    a = lead[:, 2] + team.theta_exec[:, 0]
    g = team.theta_exec[:, 1:2] * tau
    c, s = np.cos(a), np.sin(a)
    return lead[:, :2] + np.stack([c * g[:, 0] - s * g[:, 1], s * g[:, 0] + c * g[:, 1]], axis=1)


def simulate(setup: TeamSetup, progress: Callable[[float, float], None] | None = None) -> RunResult:
    """Run the team task to the last waypoint or the duration; `progress(t, duration)` is called per cycle."""
    import time as _time

    wall0 = _time.perf_counter()
    st = setup.mpc
    n = setup.n_agents
    rng = np.random.default_rng(setup.seed)
    team = TeamMPC(st, setup.theta0, setup.leader0, n)
    steps_per_cycle = round(st.delta_execute / setup.plant_dt)
    if abs(steps_per_cycle * setup.plant_dt - st.delta_execute) > 1e-9:
        raise ValueError("mpc.delta_execute must be a whole number of world.plant_dt steps")
    n_cycles = int(np.ceil(setup.duration / st.delta_execute - 1e-9))
    poses = setup.poses0.copy()
    reach = setup.limits[:, 2] * (st.delta_execute * 2 + st.cost.steps * st.cost.dt) + setup.limits[:, 0]
    wp = 0
    goal = setup.waypoints[wp]
    rec_t, rec_p, rec_u, rec_d = [], [], [], []
    logs: list[CycleLog] = []
    goals, wp_idx, cycle_t = [], [], []
    gaps: list[float] = []
    reached = False
    t = 0.0
    k_global = 0
    for c in range(n_cycles):
        t0 = (c + 1) * st.delta_execute
        # obstacles an agent can meet this cycle and in the next horizon, culled once per cycle
        active, count = reachable(poses[:, :2], reach, setup.obstacles, st.field)
        # step 1a: each agent predicts its pose at t0 with its executed parameters (its own plant model)
        x0 = poses
        for k in range(steps_per_cycle):
            s = np.full(n, t + k * setup.plant_dt - team.t_switch)
            x0, _ = plant_step(x0, team.leader_exec, team.theta_exec, s, setup.plant_dt, setup.tau, setup.limits,
                               setup.obstacles, active, count, st.field)  # fmt: skip
        # steps 2–4: the communication rounds, on this cycle's graph
        graph = build_graph(setup.graph, poses[:, :2]) if setup.graph.kind != "file" else _file_graph(setup, n)
        cycle_box = team.cycle_bounds()
        if setup.optimizer == "centralized":
            cost = _centralized_cycle(team, setup, x0, t0, goal)
        else:
            cost = team.optimize(x0, t0, setup.tau, setup.limits, goal, setup.obstacles, graph, rng)
        # meanwhile the plants execute the current values until t0
        for k in range(steps_per_cycle):
            tk = t + k * setup.plant_dt
            s = np.full(n, tk - team.t_switch)
            nxt, u = plant_step(poses, team.leader_exec, team.theta_exec, s, setup.plant_dt, setup.tau, setup.limits,
                                setup.obstacles, active, count, st.field)  # fmt: skip
            if k_global % setup.log_every == 0:
                rec_t.append(tk)
                rec_p.append(poses)
                rec_u.append(u)
                rec_d.append(_desired_points(team, tk, setup.tau))
            poses = nxt
            k_global += 1
        t = t0
        goals.append(goal)
        wp_idx.append(wp)
        logs.append(team.switch(t0, cost=cost))
        cycle_t.append(t0)
        if setup.check_optimality and team.last_problem is not None:
            gaps.append(cycle_gap(team.last_problem, team.theta_exec, cycle_box)[0])
        # the only central act: broadcast the next goal once the (agreed) leader is within the radius
        leader_pos = team.leader_exec[:, :2].mean(axis=0)
        if np.linalg.norm(leader_pos - goal) <= setup.waypoint_radius:
            if wp == len(setup.waypoints) - 1:
                reached = True
            else:
                wp += 1
                goal = setup.waypoints[wp]
        if progress is not None:
            progress(t, setup.duration)
        if reached:
            break
    rec_t.append(t)
    rec_p.append(poses)
    rec_u.append(np.full((n, 2), np.nan))
    rec_d.append(_desired_points(team, t, setup.tau))
    poses_log = np.array(rec_p)
    return RunResult(
        time=np.array(rec_t), poses=poses_log, inputs=np.array(rec_u), desired=np.array(rec_d),
        cycle_time=np.array(cycle_t), theta=np.array([lg.theta for lg in logs]),
        leader=np.array([lg.leader for lg in logs]), theta_spread=np.array([lg.theta_spread for lg in logs]),
        leader_spread=np.array([lg.leader_spread for lg in logs]), team_cost=np.array([lg.cost for lg in logs]),
        goal=np.array(goals), waypoint_index=np.array(wp_idx, dtype=np.int64), tau=setup.tau,
        obstacles=setup.obstacles, waypoints=setup.waypoints, reached=reached,
        min_clearance=clearance(poses_log[:, :, :2], setup.obstacles).min(axis=1),
        min_separation=min_separation(poses_log[:, :, :2]), optimality_gap=np.array(gaps),
        wall_time=_time.perf_counter() - wall0,
    )  # fmt: skip


def _file_graph(setup: TeamSetup, n: int):
    from formation_mpc.graph import load_edge_list

    assert setup.graph.file is not None
    return graph_from_edges(n, load_edge_list(setup.graph.file, n), drop_probability=setup.graph.drop_probability)


def _centralized_cycle(team: TeamMPC, setup: TeamSetup, x0: NDArray[np.float64], t0: float, goal) -> float:
    """The SciPy reference in place of the rounds: one shared θ and one leader pose for the whole team."""
    st = setup.mpc
    leader = team.leader_at(t0)[0]
    problem = st.problem(x0, leader, setup.tau, setup.limits, goal, setup.obstacles, team.theta_exec)
    team.last_problem = problem
    box = team.cycle_bounds()
    res = solve_centralized(problem, team.theta[0], box[0] if box.ndim == 3 else box, tol=1e-9, max_iter=100)
    team.theta[:] = res.theta
    team.leader_est = np.tile(leader, (team.n_agents, 1))
    return res.cost
