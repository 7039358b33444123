"""The centralized baseline: conventional trajectory MPC of the whole team, CasADi + IPOPT.

What a practitioner would write for the same team and task, and what the distributed method is compared to in
`scale_comparison`. ONE nonlinear program over all N robots' input trajectories per cycle:

* horizon T = 4 s (the same as ours) in H = 20 steps of dt = 0.2 s (ours rolls out at 0.05 s; a 0.2 s
  transcription keeps the NLP tractable at N = 50), multiple shooting, one RK4 step per interval;
* decision variables: per robot i and step k the state x_ik = (p_ik, ψ_ik) (k = 0..H) and the input
  u_ik = (v_ik, ω_ik) (k = 0..H−1); a virtual leader l_k = (p_l,k, ψ_l,k) that moves at the task's fixed
  speed v_l along its heading with turn rates ω_l,k as decision variables (the leader is the controller's own
  reference: its start l_0 is the previous plan's leader at δ_execute); the formation scale γ_k (k = 0..H);
* constraints: x_i0 = measured pose, x_i,k+1 = RK4(x_ik, u_ik), the same for the leader; |v| ≤ v_max,
  |ω| ≤ ω_max per robot, ω_l and γ in the scenario's θ bounds; hard clearance ‖p_ik − o‖² ≥ (r_o + margin)²
  for k ≥ 1 against each robot's K = 6 nearest obstacles at solve time (parameters, so the NLP is built once);
* cost, summed over k = 1..H:
  ρ_f ½ Σ_i ‖p_ik − (p_l,k + γ_k R(ψ_l,k) τ_i)‖²    formation keeping about the virtual leader
  + ρ_o Σ_i Σ_o ½ max(0, 1 − c_iko / d_cost)²       obstacle proximity, c the clearance to the inflated
                                                    surface: our proximity cost (obstacles.proximity_cost)
  + ρ_s ½ (γ_k − γ_desired)²                        scale
  plus ρ_g ½ ‖p_l,H − goal‖² / H (progress toward the current waypoint: the leader runs at fixed speed, so this
  steers it) and ρ_du Σ_i Σ_k ‖u_i,k+1 − u_ik‖² (input smoothness, which keeps IPOPT's steps well scaled).
  ρ_f, ρ_o, ρ_s are the scenario's weights (formation, obstacle, scale).

Receding horizon at the same δ_execute = 0.4 s: each cycle solves from the measured poses, applies the first
δ_execute of the plan (the first two 0.2 s inputs) zero-order-hold at the plant step with the exact unicycle
step (`unicycle.step_exact`), and warm-starts the next solve from this plan shifted by two steps. The solve is
treated as instantaneous (the plan starts at the poses it was computed from), which favours the baseline: ours
hides its computation inside the executing cycle. There are no robot-robot constraints; ours has none either.

The formulation is written once, in `nlp_terms`, over plain scalar indexing and the four functions of an
`Ops` (cos, sin, sqrt, fmax); CasADi builds its NLP from it with symbols, and the tests evaluate the very same
function in NumPy (tests/test_trajectory_mpc.py), so the casadi-free tests check the NLP IPOPT solves.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from formation_mpc.obstacles import clearance
from formation_mpc.setup import TeamSetup
from formation_mpc.unicycle import step_exact

#: Plan step [s] and steps: T = H dt = 4 s.
PLAN_DT = 0.2
PLAN_STEPS = 20
#: Obstacle slots per robot (its nearest obstacles at solve time).
OBSTACLE_SLOTS = 6
_TINY = 1e-12
_FAR = 1.0e4  # an empty obstacle slot: a tiny obstacle this far away, inactive in cost and constraint


class Ops(NamedTuple):
    """The elementary functions `nlp_terms` needs, from NumPy or CasADi."""

    cos: Any
    sin: Any
    sqrt: Any
    fmax: Any


NUMPY_OPS = Ops(np.cos, np.sin, np.sqrt, np.fmax)


@dataclass(frozen=True)
class Weights:
    """Cost weights of the baseline (formation, obstacle, scale as ours; progress and smoothness its own)."""

    formation: float = 1.0
    obstacle: float = 1.0
    scale: float = 1.0
    goal: float = 1.0
    smooth: float = 0.1


@dataclass(frozen=True)
class Layout:
    """Where each variable sits in the decision vector w and the parameter vector p (all flat, float)."""

    n: int
    steps: int = PLAN_STEPS
    slots: int = OBSTACLE_SLOTS

    def x(self, i: int, k: int, c: int) -> int:
        """Index of robot i's state component c (x, y, ψ) at step k (0..H)."""
        return (i * (self.steps + 1) + k) * 3 + c

    def u(self, i: int, k: int, c: int) -> int:
        """Index of robot i's input component c (v, ω) on interval k (0..H−1)."""
        return self.n * (self.steps + 1) * 3 + (i * self.steps + k) * 2 + c

    def leader(self, k: int, c: int) -> int:
        """Index of the leader's state component c at step k (0..H)."""
        return self.n * ((self.steps + 1) * 3 + self.steps * 2) + k * 3 + c

    def omega_l(self, k: int) -> int:
        """Index of the leader's turn rate on interval k."""
        return self.leader(self.steps + 1, 0) + k

    def gamma(self, k: int) -> int:
        """Index of the formation scale at step k (0..H)."""
        return self.omega_l(self.steps) + k

    @property
    def size(self) -> int:
        """Length of w."""
        return self.gamma(self.steps + 1)

    # parameters: x0 (N, 3), leader0 (3,), goal (2,), obstacle slots (N, K, 3)
    def p_x0(self, i: int, c: int) -> int:
        return i * 3 + c

    def p_leader0(self, c: int) -> int:
        return self.n * 3 + c

    def p_goal(self, c: int) -> int:
        return self.n * 3 + 3 + c

    def p_obs(self, i: int, s: int, c: int) -> int:
        return self.n * 3 + 5 + (i * self.slots + s) * 3 + c

    @property
    def p_size(self) -> int:
        return self.p_obs(self.n, 0, 0)


def rk4_unicycle(px, py, psi, v, w, dt: float, ops: Ops):
    """(x, y, ψ) after dt under constant (v, ω) by one classical RK4 step of q̇ = v h(ψ), ψ̇ = ω."""
    k1x, k1y = v * ops.cos(psi), v * ops.sin(psi)
    p2 = psi + 0.5 * dt * w
    k2x, k2y = v * ops.cos(p2), v * ops.sin(p2)
    # ψ is linear in time, so the two midpoint stages coincide (k3 = k2)
    p4 = psi + dt * w
    k4x, k4y = v * ops.cos(p4), v * ops.sin(p4)
    return px + dt / 6.0 * (k1x + 4.0 * k2x + k4x), py + dt / 6.0 * (k1y + 4.0 * k2y + k4y), psi + dt * w


def formation_error_sq(px, py, lx, ly, lpsi, gamma, tau: NDArray[np.float64], ops: Ops):
    """‖p − (p_l + γ R(ψ_l) τ)‖² [m²]: squared distance of a robot from its desired point, eq. (1) with Ψ = 0."""
    c, s = ops.cos(lpsi), ops.sin(lpsi)
    ex = px - (lx + gamma * (c * tau[0] - s * tau[1]))
    ey = py - (ly + gamma * (s * tau[0] + c * tau[1]))
    return ex * ex + ey * ey


def proximity(px, py, ox, oy, r, margin: float, d_cost: float, ops: Ops):
    """½ max(0, 1 − c/d_cost)², c = ‖p − o‖ − (r + margin): our proximity cost for one obstacle."""
    dx, dy = px - ox, py - oy
    c = ops.sqrt(dx * dx + dy * dy + _TINY) - (r + margin)
    h = ops.fmax(0.0, 1.0 - c / d_cost)
    return 0.5 * h * h


def heading_cost(lx, ly, lpsi, gx, gy, ops: Ops):
    """1 − h(ψ_l) · ĝ, ĝ the unit vector from the leader to the goal: 0 heading straight at it, 2 away."""
    dx, dy = gx - lx, gy - ly
    return 1.0 - (ops.cos(lpsi) * dx + ops.sin(lpsi) * dy) / ops.sqrt(dx * dx + dy * dy + _TINY)


def nlp_terms(w, p, lay: Layout, tau: NDArray[np.float64], v_l: float, gamma_d: float, margin: float,
              d_cost: float, wts: Weights, ops: Ops) -> tuple[Any, list[Any], list[Any]]:  # fmt: skip
    """(objective, equality residuals, inequality residuals ≥ 0) of the plan w for parameters p.

    w, p: flat vectors laid out by `lay` (NumPy arrays or CasADi symbols; only scalar indexing is used);
    tau (N, 2) offsets [m]; v_l the leader's fixed speed [m/s]; margin and d_cost [m] as in FieldParams.
    Equalities: initial states, RK4 defects of robots and leader. Inequalities: squared clearance margins
    ‖p_ik − o‖² − (r + margin)² for k = 1..H and every obstacle slot.
    """
    H, dt = lay.steps, PLAN_DT
    eq: list[Any] = []
    ineq: list[Any] = []
    obj: Any = 0.0
    L = lay.leader
    for c in range(3):
        eq.append(w[L(0, c)] - p[lay.p_leader0(c)])
    for k in range(H):
        nx, ny, npsi = rk4_unicycle(w[L(k, 0)], w[L(k, 1)], w[L(k, 2)], v_l, w[lay.omega_l(k)], dt, ops)
        eq += [w[L(k + 1, 0)] - nx, w[L(k + 1, 1)] - ny, w[L(k + 1, 2)] - npsi]
    for k in range(1, H + 1):
        g = w[lay.gamma(k)]
        obj = obj + wts.scale * 0.5 * (g - gamma_d) * (g - gamma_d)
    for i in range(lay.n):
        X = lay.x
        U = lay.u
        for c in range(3):
            eq.append(w[X(i, 0, c)] - p[lay.p_x0(i, c)])
        for k in range(H):
            nx, ny, npsi = rk4_unicycle(w[X(i, k, 0)], w[X(i, k, 1)], w[X(i, k, 2)], w[U(i, k, 0)], w[U(i, k, 1)],
                                        dt, ops)  # fmt: skip
            eq += [w[X(i, k + 1, 0)] - nx, w[X(i, k + 1, 1)] - ny, w[X(i, k + 1, 2)] - npsi]
        for k in range(1, H + 1):
            px, py = w[X(i, k, 0)], w[X(i, k, 1)]
            e2 = formation_error_sq(px, py, w[L(k, 0)], w[L(k, 1)], w[L(k, 2)], w[lay.gamma(k)], tau[i], ops)
            obj = obj + wts.formation * 0.5 * e2
            for s in range(lay.slots):
                ox, oy, r = p[lay.p_obs(i, s, 0)], p[lay.p_obs(i, s, 1)], p[lay.p_obs(i, s, 2)]
                obj = obj + wts.obstacle * proximity(px, py, ox, oy, r, margin, d_cost, ops)
                dx, dy = px - ox, py - oy
                ineq.append(dx * dx + dy * dy - (r + margin) * (r + margin))
        for k in range(H - 1):
            dv = w[U(i, k + 1, 0)] - w[U(i, k, 0)]
            dw = w[U(i, k + 1, 1)] - w[U(i, k, 1)]
            obj = obj + wts.smooth * (dv * dv + dw * dw)
    for k in range(1, H + 1):
        obj = obj + wts.goal * heading_cost(w[L(k, 0)], w[L(k, 1)], w[L(k, 2)], p[lay.p_goal(0)], p[lay.p_goal(1)], ops)
    return obj, eq, ineq


def nearest_obstacles(positions: NDArray[np.float64], obstacles: NDArray[np.float64], slots: int) -> NDArray:
    """Each robot's `slots` nearest obstacles by surface distance (N, slots, 3); empty slots far away."""
    n = positions.shape[0]
    out = np.tile(np.array([_FAR, _FAR, 1e-3]), (n, slots, 1))
    if obstacles.shape[0] == 0:
        return out
    surf = np.linalg.norm(positions[:, None, :] - obstacles[None, :, :2], axis=-1) - obstacles[None, :, 2]
    order = np.argsort(surf, axis=1)[:, :slots]
    m = order.shape[1]
    out[:, :m] = obstacles[order]
    return out


def shift_plan(w: NDArray[np.float64], lay: Layout, shift: int) -> NDArray[np.float64]:
    """The warm start: plan w advanced by `shift` steps, its last state/input held (a copy of w's layout)."""
    out = w.copy()
    H = lay.steps
    ks = np.minimum(np.arange(H + 1) + shift, H)
    ku = np.minimum(np.arange(H) + shift, H - 1)
    xs = w[: lay.n * (H + 1) * 3].reshape(lay.n, H + 1, 3)
    us = w[lay.u(0, 0, 0) : lay.leader(0, 0)].reshape(lay.n, H, 2)
    ls = w[lay.leader(0, 0) : lay.omega_l(0)].reshape(H + 1, 3)
    wl = w[lay.omega_l(0) : lay.gamma(0)]
    gs = w[lay.gamma(0) :]
    out[: lay.n * (H + 1) * 3] = xs[:, ks].ravel()
    out[lay.u(0, 0, 0) : lay.leader(0, 0)] = us[:, ku].ravel()
    out[lay.leader(0, 0) : lay.omega_l(0)] = ls[ks].ravel()
    out[lay.omega_l(0) : lay.gamma(0)] = wl[ku]
    out[lay.gamma(0) :] = gs[ks]
    return out


def initial_plan(poses: NDArray[np.float64], leader0: NDArray[np.float64], v_l: float, gamma: float,
                 lay: Layout) -> NDArray[np.float64]:  # fmt: skip
    """A first guess: the leader straight ahead at v_l, every robot holding its pose, inputs zero."""
    w = np.zeros(lay.size)
    H = lay.steps
    for i in range(lay.n):
        for k in range(H + 1):
            w[lay.x(i, k, 0) : lay.x(i, k, 0) + 3] = poses[i]
    for k in range(H + 1):
        s = k * PLAN_DT * v_l
        w[lay.leader(k, 0) : lay.leader(k, 0) + 3] = [leader0[0] + s * math.cos(leader0[2]),
                                                       leader0[1] + s * math.sin(leader0[2]), leader0[2]]  # fmt: skip
        w[lay.gamma(k)] = gamma
    return w


class TrajectoryMPC:
    """Centralized trajectory MPC of a team (module docstring): one IPOPT solve per δ_execute cycle.

    setup: the same `TeamSetup` ours runs (offsets, limits, obstacles, waypoints, θ0 for v_l, γ, the leader
    pose, the weights and bounds). max_iter / max_cpu_time cap each IPOPT solve [iterations, s].
    After each `step`: last_solve_s [s], last_iterations, last_status (IPOPT's return status).
    """

    def __init__(self, setup: TeamSetup, *, weights: Weights | None = None, max_iter: int = 100,
                 max_cpu_time: float = 20.0) -> None:  # fmt: skip
        import casadi as ca

        self.setup = setup
        st = setup.mpc
        cost = st.cost
        self.weights = weights or Weights(cost.rho_formation, cost.rho_obstacle, cost.rho_scale)
        self.lay = Layout(setup.n_agents)
        self.v_l = float(setup.theta0[2])
        self.steps_per_cycle = round(st.delta_execute / setup.plant_dt)
        self.shift = round(st.delta_execute / PLAN_DT)
        if abs(self.shift * PLAN_DT - st.delta_execute) > 1e-9:
            raise ValueError("mpc.delta_execute must be a whole number of the baseline's 0.2 s plan steps")
        lay = self.lay
        w = ca.SX.sym("w", lay.size)
        p = ca.SX.sym("p", lay.p_size)
        ops = Ops(ca.cos, ca.sin, ca.sqrt, ca.fmax)
        obj, eq, ineq = nlp_terms(w, p, lay, setup.tau, self.v_l, cost.gamma_desired, st.field.margin,
                                  st.field.d_cost, self.weights, ops)  # fmt: skip
        g = ca.vertcat(*eq, *ineq)
        t0 = time.perf_counter()
        opts: dict[str, Any] = {
            "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": max_iter,
            "ipopt.max_cpu_time": max_cpu_time, "ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-4,
        }  # fmt: skip
        self.solver = ca.nlpsol("trajectory_mpc", "ipopt", {"x": w, "p": p, "f": obj, "g": g}, opts)
        self.build_s = time.perf_counter() - t0
        self.lbg = np.r_[np.zeros(len(eq)), np.zeros(len(ineq))]
        self.ubg = np.r_[np.zeros(len(eq)), np.full(len(ineq), np.inf)]
        lbw, ubw = np.full(lay.size, -np.inf), np.full(lay.size, np.inf)
        for i in range(lay.n):
            v_max, w_max = setup.limits[i, 2], setup.limits[i, 3]
            for k in range(lay.steps):
                lbw[lay.u(i, k, 0)], ubw[lay.u(i, k, 0)] = -v_max, v_max
                lbw[lay.u(i, k, 1)], ubw[lay.u(i, k, 1)] = -w_max, w_max
        for k in range(lay.steps):
            lbw[lay.omega_l(k)], ubw[lay.omega_l(k)] = st.bounds[3]
        for k in range(lay.steps + 1):
            lbw[lay.gamma(k)], ubw[lay.gamma(k)] = st.bounds[1]
        self.lbw, self.ubw = lbw, ubw
        self.leader = np.asarray(setup.leader0, dtype=float).copy()
        self.goal_index = 0
        self.plan: NDArray[np.float64] | None = None
        self.last_solve_s = math.nan
        self.last_iterations = 0
        self.last_status = ""

    @property
    def goal(self) -> NDArray[np.float64]:
        return self.setup.waypoints[self.goal_index]

    def step(self, poses: NDArray[np.float64]) -> NDArray[np.float64]:
        """Inputs for the next δ_execute (S, N, 2) [v m/s, ω rad/s], one row per plant step, from one solve.

        poses (N, 3): the measured poses now. The virtual leader advances to the plan's leader at δ_execute.
        """
        lay = self.lay
        poses = np.asarray(poses, dtype=float)
        if self.plan is None:
            w0 = initial_plan(poses, self.leader, self.v_l, float(self.setup.theta0[1]), lay)
        else:
            w0 = shift_plan(self.plan, lay, self.shift)
        p = np.concatenate([poses.ravel(), self.leader, self.goal,
                            nearest_obstacles(poses[:, :2], self.setup.obstacles, lay.slots).ravel()])  # fmt: skip
        t0 = time.perf_counter()
        sol = self.solver(x0=w0, p=p, lbx=self.lbw, ubx=self.ubw, lbg=self.lbg, ubg=self.ubg)
        self.last_solve_s = time.perf_counter() - t0
        stats = self.solver.stats()
        self.last_iterations = int(stats.get("iter_count", 0))
        self.last_status = str(stats.get("return_status", ""))
        w = np.asarray(sol["x"], dtype=float).ravel()
        self.plan = w
        self.leader = w[lay.leader(self.shift, 0) : lay.leader(self.shift, 0) + 3].copy()
        us = w[lay.u(0, 0, 0) : lay.leader(0, 0)].reshape(lay.n, lay.steps, 2)
        k = (np.arange(self.steps_per_cycle) * self.setup.plant_dt / PLAN_DT + 1e-9).astype(int)
        return np.ascontiguousarray(us[:, k].transpose(1, 0, 2))

    def advance_goal(self) -> bool:
        """Moves to the next waypoint once the leader is within the radius; True when the last one is reached."""
        if np.linalg.norm(self.leader[:2] - self.goal) > self.setup.waypoint_radius:
            return False
        if self.goal_index == len(self.setup.waypoints) - 1:
            return True
        self.goal_index += 1
        return False

    def run(self, duration: float | None = None, cycles: int | None = None) -> dict[str, Any]:
        """Closed loop from setup.poses0 to the last waypoint, `duration` [s] or `cycles`, whichever comes first.

        Returns {"time" (T,), "poses" (T, N, 3), "solve_s" (C,), "iterations" (C,), "status" [C], "leader" (C, 3)
        (the virtual leader at each cycle's end),
        "reached", "waypoint_index", "min_clearance" [m] (closest robot centre to an obstacle surface)}.
        """
        setup = self.setup
        duration = setup.duration if duration is None else duration
        n_cycles = math.ceil(duration / setup.mpc.delta_execute - 1e-9)
        if cycles is not None:
            n_cycles = min(n_cycles, cycles)
        poses = np.asarray(setup.poses0, dtype=float).copy()
        times, log, solve, iters, status, leader = [0.0], [poses], [], [], [], []
        reached = False
        t = 0.0
        for _ in range(n_cycles):
            inputs = self.step(poses)
            solve.append(self.last_solve_s)
            iters.append(self.last_iterations)
            status.append(self.last_status)
            leader.append(self.leader.copy())
            for u in inputs:
                poses = step_exact(poses, u[:, 0], u[:, 1], setup.plant_dt)
                t += setup.plant_dt
                times.append(t)
                log.append(poses)
            if self.advance_goal():
                reached = True
                break
        poses_log = np.array(log)
        return {"time": np.array(times), "poses": poses_log, "solve_s": np.array(solve),
                "iterations": np.array(iters), "status": status, "leader": np.array(leader), "reached": reached,
                "waypoint_index": self.goal_index,
                "min_clearance": float(clearance(poses_log[:, :, :2], setup.obstacles).min())}  # fmt: skip
