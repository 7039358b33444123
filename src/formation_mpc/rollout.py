"""Behavior-based MPC: one agent's horizon rollout, its cost J_i(θ) and the exact gradient ∇_θ J_i.

Agent i scores a parameter vector θ = (Ψ, γ, v_l, ω_l) by simulating *its own* closed loop (paper
Sec. III-A, docs/math.md §3) over H steps of dt from its predicted state x_0^i and the agreed leader
pose at t_0: leader arc → desired point → ε-point control with obstacle field and saturation →
exact unicycle step — the very `follower.closed_loop_step` the plant runs. The cost is

    J_i = ρ_1 Σ_k Σ_o c(clearance_o(q_k))             obstacle (and wall) proximity, summed over the horizon's H steps
        + ρ_2 ½ (γ − γ_desired)²                       scaling
        + ρ_3 φ_δ(‖q(T) − q_fd(T)‖)                    formation tracking at the horizon's end
        + ρ_4 (1 − h(ψ_l(T)) · ĝ(T))                   leader heading toward the goal, ĝ the unit vector q_l → goal
        + ρ_5 φ_δ(‖q_l(T) − q_goal‖)                   goal distance (paper footnote 3; free v_l, no obstacles)
        + ½ Σ_c w_c (θ_c − θ̄_c)²                       change of θ from the executed θ̄ (an addition to the paper)
        + ρ_s Σ_j ½ max(0, 1 − (γ d_ij − D)/(D/2))²     separation of the formation's desired points (`safety`)

φ_δ(e) = δ² (√(1 + e²/δ²) − 1) is the pseudo-Huber form of ½e² (`robust_sq`; δ = 0 gives ½e², the paper's
form): quadratic near the target, linear far from it, so every term's gradient is bounded by its form.

(forms reconstructed, docs/math.md §3). The proximity term is the usual discrete-time stage cost, a sum over
the rollout steps, not a dt-weighted integral: with the integral it is 1/dt = 20 times weaker against the
terminal terms, and in the paper's "all ones" GT trial the team then keeps desired points inside obstacles
for seconds (max formation error 0.79 m, worse than "leader only"; 0.30 m with the sum).

The rollout runs in forward-mode dual arithmetic, so the gradient is the exact derivative of the
*discretized* rollout (saturation contributes zero slope where active, which is exact almost everywhere).

**The change term** ½ Σ_c w_c (θ_c − θ̄_c)², θ̄ the agent's executed values, is an addition to the paper
(weights 0 give the paper's problem). Nothing else in the per-cycle problem ties θ to what the team is
executing, so its exact optimum may rotate the formation by radians from one cycle to the next; with the
term the optimum moves θ by a fraction of the way per cycle, and the problem has curvature at least w_c
in every free component, which also sets the optimizer's step (`consensus`).

**Bounded gradients.** The PI optimizer needs bounded gradients (paper Sec. III-A). They come from the
costs' forms: the pseudo-Huber terms grow linearly far from their targets, the proximity hinge and the
heading term are bounded in slope, θ lives in a box. `bound_gradient` can still cap each agent's gradient
norm (`mpc.gradient_clip`), but a cap that binds moves the optimizer's fixed point off the team optimum
(it then satisfies Σ_i clip(∇J_i) = 0), so the built-ins leave it off.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc import backend, numpy_kernels
from formation_mpc import dual as d
from formation_mpc.follower import EPS, V_MAX, as_limits, follower_step
from formation_mpc.jit import kernel, kernel_array, prange, run_threaded, threaded_kernel
from formation_mpc.obstacles import FieldParams, as_obstacles, proximity_cost, reachable
from formation_mpc.safety import Separation, separation_cost

#: Names of the components of θ, in order.
THETA_NAMES = ("Psi", "gamma", "v_l", "omega_l")
#: Names of the cost weights ρ, in order.
WEIGHT_NAMES = ("obstacle", "scale", "formation", "heading", "goal")

_GOAL_DELTA2 = 1e-12


class CostParams(NamedTuple):
    """Weights and horizon of the MPC cost (shared by all agents)."""

    rho_obstacle: float = 1.0
    rho_scale: float = 1.0
    rho_formation: float = 1.0
    rho_heading: float = 1.0
    rho_goal: float = 0.0
    gamma_desired: float = 1.0
    steps: int = 80  #: horizon length H in steps
    dt: float = 0.05  #: rollout step [s]
    #: δ [m] of the pseudo-Huber form of the formation and goal terms (0: the squared form ½‖e‖²)
    robust_scale: float = 0.0


@d.helper
def robust_sq(half_sq, delta):
    """δ² (√(1 + 2 s/δ²) − 1) for s = ½‖e‖² (a dual): ≈ s for ‖e‖ ≪ δ, slope δ per metre beyond; s itself if δ = 0.

    The pseudo-Huber form keeps the squared term's minimum and curvature there, but its gradient in e is
    bounded by δ, so a robot far from its desired point cannot dominate the team's gradient.
    """
    if delta <= 0.0:
        return half_sq
    d2 = delta * delta
    return d.scale(d.addc(d.sqrt(d.addc(d.scale(half_sq, 2.0 / d2), 1.0)), -1.0), d2)


@d.agent_body
def rollout_agent(x0, leader0, theta, tau, limits, goal, obstacles, active, n_active, field, cost, traj):
    """J_i(θ) of one agent as a dual: value and ∂J/∂(Ψ, γ, v_l, ω_l).

    x0: (3,) the agent's pose at t_0 [m, m, rad]; leader0: (3,) leader pose at t_0; theta: (4,);
    tau: (2,) offset [m]; limits: (6,) [ε, k_track, v_max, ω_max, wheel_max, b/2]; goal: (2,) [m]; obstacles (M, 3);
    active/n_active: obstacle indices this agent can reach; field: FieldParams; cost: CostParams;
    traj: (H+1, 5) filled with [x, y, ψ, v, ω] per step if it has H+1 rows, else ignored (pass (0, 5)).
    """
    Psi = d.seed(theta[0], 0)
    gamma = d.seed(theta[1], 1)
    v_l = d.seed(theta[2], 2)
    omega_l = d.seed(theta[3], 3)
    c_Psi = d.cos(Psi)
    s_Psi = d.sin(Psi)
    dt = cost.dt
    # the leader runs a constant arc: one step of it is a fixed advance and a fixed rotation by ω_l dt, so its
    # pose is propagated by rotation instead of re-evaluating the closed form (and its trigonometry) each step
    S_l, C_l, st_l, ct_l = d.arc_terms_trig(d.scale(omega_l, dt))
    step_l = d.scale(v_l, dt)
    q_lx = d.const(leader0[0])
    q_ly = d.const(leader0[1])
    cl = d.const(math.cos(leader0[2]))
    sl = d.const(math.sin(leader0[2]))
    qx = d.const(x0[0])
    qy = d.const(x0[1])
    c = d.const(math.cos(x0[2]))
    s = d.const(math.sin(x0[2]))
    psi = x0[2]
    record = traj.shape[0] == cost.steps + 1
    if record:
        traj[0, 0] = x0[0]
        traj[0, 1] = x0[1]
        traj[0, 2] = x0[2]
    j_obs = d.const(0.0)
    walls = field.xmin > -math.inf or field.xmax < math.inf or field.ymin > -math.inf or field.ymax < math.inf
    proximity = cost.rho_obstacle != 0.0 and (n_active > 0 or walls)
    for k in range(cost.steps):
        ca, sa = d.rotate(cl, sl, c_Psi, s_Psi)  # h(ψ_l + Ψ)
        qx, qy, c, s, turn, v, w = follower_step(
            qx, qy, c, s, q_lx, q_ly, cl, sl, ca, sa, gamma, v_l, omega_l, dt, tau, limits, obstacles, active,
            n_active, field,
        )  # fmt: skip
        q_lx = d.add(q_lx, d.mul(step_l, d.sub(d.mul(S_l, cl), d.mul(C_l, sl))))
        q_ly = d.add(q_ly, d.mul(step_l, d.add(d.mul(S_l, sl), d.mul(C_l, cl))))
        cl, sl = d.rotate(cl, sl, ct_l, st_l)
        psi += turn[0]
        if proximity:
            j_obs = d.add(j_obs, proximity_cost(qx, qy, obstacles, active, n_active, field))
        if record:
            traj[k, 3] = v[0]
            traj[k, 4] = w[0]
            traj[k + 1, 0] = qx[0]
            traj[k + 1, 1] = qy[0]
            traj[k + 1, 2] = psi
    # terminal terms at T = H dt, with the leader where the recurrence took it
    ca, sa = d.rotate(cl, sl, c_Psi, s_Psi)
    gx = d.scale(gamma, tau[0])
    gy = d.scale(gamma, tau[1])
    ex = d.sub(qx, d.add(q_lx, d.sub(d.mul(ca, gx), d.mul(sa, gy))))  # q(T) − q_fd(T), eq. (1)
    ey = d.sub(qy, d.add(q_ly, d.add(d.mul(sa, gx), d.mul(ca, gy))))
    j_form = robust_sq(d.scale(d.add(d.mul(ex, ex), d.mul(ey, ey)), 0.5), cost.robust_scale)
    dg = d.addc(gamma, -cost.gamma_desired)
    j_scale = d.scale(d.mul(dg, dg), 0.5)
    to_gx = d.sub(d.const(goal[0]), q_lx)
    to_gy = d.sub(d.const(goal[1]), q_ly)
    dist2 = d.add(d.mul(to_gx, to_gx), d.mul(to_gy, to_gy))
    along = d.add(d.mul(cl, to_gx), d.mul(sl, to_gy))
    j_head = d.addc(d.neg(d.div(along, d.sqrt(d.addc(dist2, _GOAL_DELTA2)))), 1.0)
    j_goal = robust_sq(d.scale(dist2, 0.5), cost.robust_scale)
    total = d.scale(j_obs, cost.rho_obstacle)
    total = d.add(total, d.scale(j_scale, cost.rho_scale))
    total = d.add(total, d.scale(j_form, cost.rho_formation))
    total = d.add(total, d.scale(j_head, cost.rho_heading))
    total = d.add(total, d.scale(j_goal, cost.rho_goal))
    return total


def rollout_batch(x0, leader0, theta, tau, limits, goal, obstacles, active, count, field, cost, out_j, out_grad):
    """Value and gradient for N agents, each at its own θ_i (rows of every (N, ·) input); fills out_j, out_grad.

    From `jit.PARALLEL_ROWS` rows on, the rows run across threads; the numbers are the same either way."""
    kernel = _rollout_threads if run_threaded(x0.shape[0]) else _rollout_loop
    kernel(x0, leader0, theta, tau, limits, goal, obstacles, active, count, field, cost, out_j, out_grad)


@kernel
def _rollout_loop(x0, leader0, theta, tau, limits, goal, obstacles, active, count, field, cost, out_j, out_grad):
    no_traj = out_grad[:0]  # no rows: rollout_agent records nothing (and numba compiles no array constructor)
    for i in range(x0.shape[0]):
        r = rollout_agent(x0[i], leader0[i], theta[i], tau[i], limits[i], goal[i], obstacles, active[i], count[i],
                          field, cost, no_traj)  # fmt: skip
        out_j[i] = r[0]
        out_grad[i, 0] = r[1]
        out_grad[i, 1] = r[2]
        out_grad[i, 2] = r[3]
        out_grad[i, 3] = r[4]


@threaded_kernel
def _rollout_threads(x0, leader0, theta, tau, limits, goal, obstacles, active, count, field, cost, out_j, out_grad):
    # `_rollout_loop` across threads
    no_traj = out_grad[:0]
    for i in prange(x0.shape[0]):
        r = rollout_agent(x0[i], leader0[i], theta[i], tau[i], limits[i], goal[i], obstacles, active[i], count[i],
                          field, cost, no_traj)  # fmt: skip
        out_j[i] = r[0]
        out_grad[i, 0] = r[1]
        out_grad[i, 1] = r[2]
        out_grad[i, 2] = r[3]
        out_grad[i, 3] = r[4]


@kernel
def _trajectory(x0, leader0, theta, tau, limits, goal, obstacles, active, n_active, field, cost, traj):
    # the Python entry of one agent's rollout recording its trajectory (`rollout_agent` itself has none)
    rollout_agent(x0, leader0, theta, tau, limits, goal, obstacles, active, n_active, field, cost, traj)


def bound_gradient(grad: NDArray[np.float64], g_max: float) -> NDArray[np.float64]:
    """Gradients (N, 4) rescaled row-wise to a norm of at most g_max (identity below it; direction kept)."""
    norm = np.linalg.norm(grad, axis=-1, keepdims=True)
    return grad * np.minimum(1.0, g_max / np.maximum(norm, 1e-300))


def _rows(x: ArrayLike, n: int, width: int) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=float)
    if a.ndim == 1:
        a = np.broadcast_to(a, (n, width))
    if a.shape != (n, width):
        raise ValueError(f"expected shape ({n}, {width}) or ({width},), got {a.shape}")
    # always a writable C array: a read-only one (a broadcast row) is another numba type, compiled separately,
    # and under fast-math the two compilations need not round alike (one agent's row then differs from a team's)
    return np.ascontiguousarray(a) if a.flags.writeable else np.array(a, order="C")


def _tile(a: NDArray, k: int) -> NDArray:
    """k copies of the rows of a, one after the other."""
    return a if k == 1 else np.concatenate([a] * k)


@dataclass(frozen=True)
class RolloutProblem:
    """Everything one MPC cycle's rollouts need, for N agents, except θ.

    x0: (N, 3) predicted agent poses at t_0 [m, m, rad]; leader0: (N, 3) each agent's leader pose at t_0;
    tau: (N, 2) offsets [m]; limits: (N, 6) [ε, k_track, v_max, ω_max, wheel_max, b/2] (`follower.limits_array`;
    rows of 4 mean no wheel limit); goal: (N, 2) or (2,) [m];
    obstacles: (M, 3) [x, y, r]; free: (4,) bool, the components of θ being optimized.
    Obstacles beyond an agent's reach within the horizon (v_max T + ε) are culled once, here.
    """

    x0: NDArray[np.float64]
    leader0: NDArray[np.float64]
    tau: NDArray[np.float64]
    limits: NDArray[np.float64]
    goal: NDArray[np.float64]
    obstacles: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    field: FieldParams = dataclasses.field(default_factory=FieldParams)
    cost: CostParams = dataclasses.field(default_factory=CostParams)
    free: NDArray[np.bool_] = dataclasses.field(default_factory=lambda: np.ones(4, dtype=bool))
    #: (N, 4) or (4,) the executed θ̄ the change term is centred on, and its weights w (4,) (zeros: no term)
    theta_ref: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(4))
    change_weight: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(4))
    #: the separation term of robot-to-robot safety, its pairs the agents' rows (`safety.Separation`), or None
    separation: Separation | None = None
    active: NDArray[np.int64] = dataclasses.field(init=False, repr=False)
    count: NDArray[np.int64] = dataclasses.field(init=False, repr=False)
    #: the last evaluation (backend, θ, leader poses, J, ∇J)
    _memo: tuple | None = dataclasses.field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        x0 = np.ascontiguousarray(np.atleast_2d(np.asarray(self.x0, dtype=float)))
        n = x0.shape[0]
        set_ = object.__setattr__
        set_(self, "x0", _rows(x0, n, 3))
        set_(self, "leader0", _rows(self.leader0, n, 3))
        set_(self, "tau", _rows(self.tau, n, 2))
        set_(self, "limits", as_limits(self.limits, n))
        set_(self, "goal", _rows(self.goal, n, 2))
        set_(self, "obstacles", as_obstacles(self.obstacles))
        set_(self, "free", np.asarray(self.free, dtype=bool).reshape(4))
        set_(self, "theta_ref", _rows(self.theta_ref, n, 4))
        w = np.asarray(self.change_weight, dtype=float).reshape(4)
        if np.any(w < 0.0) or not np.all(np.isfinite(w)):
            raise ValueError(f"change_weight must be 4 finite numbers >= 0, got {w}")
        set_(self, "change_weight", w)
        cost = CostParams(*self.cost[:6], int(self.cost.steps), float(self.cost.dt), float(self.cost.robust_scale))
        set_(self, "cost", cost)
        reach = self.limits[:, V_MAX] * self.cost.steps * self.cost.dt + self.limits[:, EPS]
        active, count = reachable(self.x0[:, :2], reach, self.obstacles, self.field)
        set_(self, "active", active)
        set_(self, "count", count)

    @property
    def n_agents(self) -> int:
        return int(self.x0.shape[0])

    def evaluate(
        self, theta: ArrayLike, leader0: ArrayLike | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(J (N,), ∇_θ J (N, 4)) at per-agent parameters theta (N, 4) or one shared θ (4,).

        leader0: (N, 3) leader poses at t_0 replacing the problem's (each round of consensus moves them).
        The gradient is exact and zero in the components that are not free; it is not bounded here
        (see `bound_gradient`). Both include the change term ½ Σ_c w_c (θ_c − θ̄_c)² and the separation term
        (`safety.separation_cost`, a function of γ alone) if set.
        """
        th = _rows(theta, self.n_agents, 4)
        # the last evaluation (of the first set) is kept: a cycle's first round asks again for the point its
        # curvature estimate started from (`curvature`), which is one batched rollout of about 34 per cycle
        memo = self._memo
        lead = self.leader0 if leader0 is None else _rows(leader0, self.n_agents, 3)
        if memo is not None and memo[0] == backend.current() and np.array_equal(memo[1], th) and \
                np.array_equal(memo[2], lead):  # fmt: skip
            return memo[3].copy(), memo[4].copy()
        j, g = self._evaluate_sets(th[None], leader0)
        return j[0], g[0]

    def _evaluate_sets(self, thetas: NDArray[np.float64], leader0: ArrayLike | None) -> tuple[NDArray, NDArray]:
        """`evaluate` at S sets of per-agent parameters thetas (S, N, 4): (J (S, N), ∇_θ J (S, N, 4)).

        The S sets go through one rollout call of S N rows on either backend (one parallel region instead of S:
        at a few agents the cost is per call, not per row); each row is its own rollout, so a set's values do
        not depend on the others."""
        n_sets = thetas.shape[0]
        lead = self.leader0 if leader0 is None else _rows(leader0, self.n_agents, 3)
        k = n_sets
        args = (_tile(self.x0, k), _tile(lead, k), np.ascontiguousarray(thetas.reshape(-1, 4)), _tile(self.tau, k),
                _tile(self.limits, k), _tile(self.goal, k), self.obstacles, _tile(self.active, k),
                _tile(self.count, k), self.field, self.cost)  # fmt: skip
        if backend.current() == "numpy":
            out_j, out_g = numpy_kernels.rollout_batch(*args, self.free)
        else:
            out_j, out_g = np.empty(k * self.n_agents), np.empty((k * self.n_agents, 4))
            rollout_batch(*args, out_j, out_g)
        out_j = out_j.reshape(n_sets, self.n_agents)
        out_g = out_g.reshape(n_sets, self.n_agents, 4)
        diff = thetas - self.theta_ref
        out_j += 0.5 * (self.change_weight * diff * diff).sum(axis=-1)
        out_g += self.change_weight * diff
        sep = self.separation
        if sep is not None and sep.weight > 0.0:
            j_sep, g_sep = separation_cost(thetas[..., 1], sep.pairs, sep.distance, sep.weight)
            out_j += j_sep
            out_g[..., 1] += g_sep
        out_g[..., ~self.free] = 0.0
        object.__setattr__(self, "_memo", (backend.current(), thetas[0].copy(), lead.copy(), out_j[0].copy(),
                                           out_g[0].copy()))  # fmt: skip
        return out_j, out_g

    def curvature(self, theta: ArrayLike, leader0: ArrayLike | None = None, rel_step: float = 1e-3) -> NDArray:
        """Each agent's own diagonal curvature |∂²J_i/∂θ_c²| (N, 4) at theta (N, 4), by forward differences of
        the exact gradient (one batched evaluation per free component), at least the change weight w_c.

        It sizes the optimizer's steps (`consensus.jacobi_steps`); zero in the components that are not free.
        """
        th = _rows(theta, self.n_agents, 4).copy()
        free = np.flatnonzero(self.free)
        sets = np.repeat(th[None], 1 + free.size, axis=0)  # θ, then θ moved in each free component
        steps = rel_step * np.maximum(1.0, np.abs(th[:, free]))  # per agent, so a row does not depend on the others
        for k, c in enumerate(free):
            sets[1 + k, :, c] += steps[:, k]
        _, g = self._evaluate_sets(sets, leader0)
        out = np.zeros_like(th)
        for k, c in enumerate(free):
            out[:, c] = np.maximum(np.abs(g[1 + k, :, c] - g[0, :, c]) / steps[:, k], self.change_weight[c])
        return out

    def hessian(
        self, theta: ArrayLike, leader0: ArrayLike | None = None, rel_step: float = 1e-4
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(J (N,), ∇J (N, 4), ∇²J (N, 4, 4)) of each agent's own cost at theta (N, 4), the Hessian by forward
        differences of the exact gradient (one batched evaluation of 1 + the free components' sets), symmetrized;
        rows and columns of the components that are not free are zero. The step is rel_step · max(1, |θ_c|) per
        agent, so that a row does not depend on the others (a robot computes its own row alone)."""
        th = _rows(theta, self.n_agents, 4).copy()
        free = np.flatnonzero(self.free)
        sets = np.repeat(th[None], 1 + free.size, axis=0)
        steps = rel_step * np.maximum(1.0, np.abs(th[:, free]))
        for k, c in enumerate(free):
            sets[1 + k, :, c] += steps[:, k]
        j, g = self._evaluate_sets(sets, leader0)
        hess = np.zeros((self.n_agents, 4, 4))
        for k, c in enumerate(free):
            hess[:, :, c] = (g[1 + k] - g[0]) / steps[:, k : k + 1]
        return j[0], g[0], 0.5 * (hess + hess.transpose(0, 2, 1))

    def trajectory(self, i: int, theta: ArrayLike) -> NDArray[np.float64]:
        """Agent i's predicted closed loop (H+1, 5): rows [x, y, ψ, v, ω], the input of row k applied over step k."""
        traj = np.zeros((self.cost.steps + 1, 5))
        _trajectory(
            self.x0[i],
            self.leader0[i],
            kernel_array(np.asarray(theta, dtype=float).reshape(4)),
            self.tau[i],
            self.limits[i],
            self.goal[i],
            self.obstacles,
            self.active[i],
            self.count[i],
            self.field,
            self.cost,
            traj,
        )
        return traj
