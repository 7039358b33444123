"""Baseline of the rollout benchmark: the rollout value J_i(θ_i) in plain NumPy, gradients by finite differences.

`NumpyRollout(problem)` evaluates exactly the formulas of the numba kernel `formation_mpc.rollout.rollout_agent`
(leader arc with the series of `dual.arc_terms`, `leader.desired_motion` with the V_FD_DELTA regularization,
the ε-point control of `follower.control`, the obstacle field `obstacles.avoid` including its `clear >= d_inf`
skip, the joint (v, ω) saturation, the exact unicycle step, `obstacles.proximity_cost`, the terminal costs), in the same
floating-point order, so the two agree to rounding of the transcendental functions. It is vectorized over
agents: every quantity is an array over rows (one row per agent and perturbation), with a Python loop over the
H time steps only. Obstacles are handled as a flat list of (row, obstacle) pairs from the problem's own culling
lists (`RolloutProblem.active`); per step, the pairs inside the field's band are compacted and only those get
the full field computation. Per-row sums and products run in obstacle order, as in the kernel.

`fd_gradient` is the baseline's gradient: central differences, two evaluations per free component of θ, all
of them batched into rows of one evaluation (in chunks of `chunk` rows, which keeps the temporaries cache-sized).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc.follower import EPS, K_TRACK, OMEGA_MAX, V_MAX
from formation_mpc.leader import V_FD_DELTA
from formation_mpc.rollout import RolloutProblem

_TINY = 1e-12  # obstacles._TINY: regularization of distances and ‖u‖
_GOAL_DELTA2 = 1e-12  # rollout._GOAL_DELTA2
_SERIES = 1e-2  # dual.arc_terms switches to its series below this turn angle

Array = NDArray[np.float64]


def arc_terms(x: Array) -> tuple[Array, Array]:
    """(sin x / x, (1 − cos x)/x) elementwise, with the series of `dual.arc_terms` for |x| < 1e-2."""
    small = np.abs(x) < _SERIES
    x2 = x * x
    x4 = x2 * x2
    s_series = 1.0 - x2 / 6.0 + x4 / 120.0
    c_series = x * (0.5 - x2 / 24.0 + x4 / 720.0)
    xs = np.where(small, 1.0, x)  # keeps the closed form finite where the series is used
    s_closed = np.sin(xs) / xs
    c_closed = (1.0 - np.cos(xs)) / xs
    return np.where(small, s_series, s_closed), np.where(small, c_series, c_closed)


def arc(
    qx: Array, qy: Array, psi: Array, c: Array, sn: Array, v: Array, omega: Array, s: float | Array
) -> tuple[Array, Array, Array]:
    """Pose (x, y, ψ) after moving for s [s] at constant (v, ω), as `unicycle.arc`; c, sn = cos ψ, sin ψ.

    Arrays broadcast: s may be a column of times (H, 1) against rows (R,), giving (H, R).
    """
    turn = s * omega
    S, C = arc_terms(turn)
    ds = s * v
    return qx + ds * (S * c - C * sn), qy + ds * (S * sn + C * c), psi + turn


class NumpyRollout:
    """NumPy evaluation of a `RolloutProblem`'s J_i(θ_i) for all agents, and its finite-difference gradient."""

    def __init__(self, problem: RolloutProblem, chunk: int = 16384) -> None:
        if chunk < 1:
            raise ValueError(f"chunk must be a positive number of rows, got {chunk}")
        self.problem = problem
        self.chunk = int(chunk)
        n = problem.n_agents
        m = problem.obstacles.shape[0]
        near = np.zeros((n, max(m, 1)), dtype=bool)
        for i in range(n):  # once per problem, not in the timed path
            near[i, problem.active[i, : problem.count[i]]] = True
        self._near = near[:, :m]

    @property
    def mean_obstacles_kept(self) -> float:
        """Average number of obstacles per agent that survive the culling (the kernel's n_active)."""
        return float(self.problem.count.mean()) if self.problem.n_agents else 0.0

    def value(self, theta: ArrayLike) -> Array:
        """J (N,) at per-agent parameters theta (N, 4) or a shared θ (4,)."""
        n = self.problem.n_agents
        th = np.ascontiguousarray(np.broadcast_to(np.asarray(theta, dtype=float), (n, 4)))
        return self._rows(np.arange(n), th)

    def fd_gradient(self, theta: ArrayLike, step: float = 1e-6) -> Array:
        """∇_θ J (N, 4) by central differences of step `step` in each free component (zero in the others).

        The 2 n_free perturbed copies of all agents are evaluated as rows of one batched rollout.
        """
        p = self.problem
        n = p.n_agents
        th = np.ascontiguousarray(np.broadcast_to(np.asarray(theta, dtype=float), (n, 4)))
        free = np.flatnonzero(p.free)
        grad = np.zeros((n, 4))
        if free.size == 0:
            return grad
        rows = np.tile(np.arange(n), 2 * free.size)
        pert = np.tile(th, (2 * free.size, 1))
        for j, k in enumerate(free):
            pert[2 * j * n : (2 * j + 1) * n, k] += step
            pert[(2 * j + 1) * n : (2 * j + 2) * n, k] -= step
        values = self._rows(rows, pert).reshape(2 * free.size, n)
        for j, k in enumerate(free):
            # divide by the step actually taken (θ ± h is rounded)
            width = pert[2 * j * n : (2 * j + 1) * n, k] - pert[(2 * j + 1) * n : (2 * j + 2) * n, k]
            grad[:, k] = (values[2 * j] - values[2 * j + 1]) / width
        return grad

    def _rows(self, rows: NDArray[np.int64], theta: Array) -> Array:
        """J of each row (R,): agent rows[r] at parameters theta[r], in chunks of self.chunk rows."""
        out = np.empty(rows.shape[0])
        for start in range(0, rows.shape[0], self.chunk):
            sl = slice(start, start + self.chunk)
            out[sl] = self._rollout(rows[sl], theta[sl])
        return out

    def _rollout(self, rows: NDArray[np.int64], theta: Array) -> Array:
        """J (R,) of one chunk: the closed loop of `follower.closed_loop_step` over H steps, then the terminal costs."""
        p = self.problem
        field, cost = p.field, p.cost
        obs = p.obstacles
        dt = cost.dt
        # per-row constants (hoisted: the kernel recomputes them every step with identical results)
        Psi, gamma, v_l, omega_l = (np.ascontiguousarray(theta[:, k]) for k in range(4))
        lx, ly, lpsi = (p.leader0[rows, k] for k in range(3))
        lc, ls = np.cos(lpsi), np.sin(lpsi)
        gx = gamma * p.tau[rows, 0]
        gy = gamma * p.tau[rows, 1]
        lim = p.limits[rows]
        eps, k_track, v_max, omega_max = (np.ascontiguousarray(lim[:, k]) for k in (EPS, K_TRACK, V_MAX, OMEGA_MAX))
        inv_eps = 1.0 / eps
        w_eps = eps * omega_l
        # (row, obstacle) pairs of the culling lists, row-major so each row meets its obstacles in index order
        pair_row, pair_obs = np.nonzero(self._near[rows])
        ox, oy = obs[pair_obs, 0], obs[pair_obs, 1]
        r_inflated = obs[pair_obs, 2] + field.margin
        has_obstacles = pair_row.size > 0
        n_rows = rows.shape[0]
        inv_cost_band = 1.0 / field.d_cost

        qx, qy, psi = (p.x0[rows, k].copy() for k in range(3))
        j_obs = np.zeros(n_rows)
        for k in range(cost.steps):
            # leader arc and desired ε-point motion (unicycle.arc, leader.desired_motion, follower.control eqs. 6–7)
            q_lx, q_ly, psi_l = arc(lx, ly, lpsi, lc, ls, v_l, omega_l, k * dt)
            a = psi_l + Psi
            ca, sa = np.cos(a), np.sin(a)
            rx = ca * gx - sa * gy
            ry = sa * gx + ca * gy
            vx = v_l * np.cos(psi_l) - omega_l * ry
            vy = v_l * np.sin(psi_l) + omega_l * rx
            v_fd = np.sqrt(vx * vx + vy * vy + V_FD_DELTA * V_FD_DELTA)
            inv = 1.0 / v_fd
            h_fdx, h_fdy = vx * inv, vy * inv
            q_dex = q_lx + rx + eps * h_fdx
            q_dey = q_ly + ry + eps * h_fdy
            dq_dex = v_fd * h_fdx - w_eps * h_fdy
            dq_dey = v_fd * h_fdy + w_eps * h_fdx
            # the agent's ε-point and the commanded ε-point velocity (eq. 10), obstacle field, eq. (9), saturation
            c, s = np.cos(psi), np.sin(psi)
            pex = qx + eps * c
            pey = qy + eps * s
            ux = dq_dex + k_track * (q_dex - pex)
            uy = dq_dey + k_track * (q_dey - pey)
            if has_obstacles:
                ux, uy = self._avoid(pex, pey, ux, uy, pair_row, ox, oy, r_inflated, n_rows)
            v = c * ux + s * uy
            w = inv_eps * (c * uy - s * ux)
            # dual.saturate_pair: scale (v, ω) together into the limits, the binding channel exactly on its bound
            av, aw = np.abs(v), np.abs(w)
            v_binds = av * omega_max >= aw * v_max
            sat = (av > v_max) | (aw > omega_max)
            with np.errstate(divide="ignore", invalid="ignore"):
                shrink = np.where(v_binds, v_max / av, omega_max / aw)
            v_new = np.where(v_binds, np.copysign(v_max, v), v * shrink)
            w_new = np.where(v_binds, w * shrink, np.copysign(omega_max, w))
            v = np.where(sat, v_new, v)
            w = np.where(sat, w_new, w)
            # exact unicycle step over dt
            qx, qy, psi = arc(qx, qy, psi, c, s, v, w, dt)
            if cost.rho_obstacle != 0.0 and has_obstacles:
                # obstacles.proximity_cost at the agent centre: ½ max(0, 1 − clear/d_cost)² per pair
                dx = qx[pair_row] - ox
                dy = qy[pair_row] - oy
                clear = np.sqrt(dx * dx + dy * dy + _TINY) - r_inflated
                hinge = np.maximum(1.0 - inv_cost_band * clear, 0.0)
                j_obs += np.bincount(pair_row, 0.5 * hinge * hinge, minlength=n_rows)
        # terminal costs (rollout.rollout_agent)
        T = cost.steps * dt
        q_lx, q_ly, psi_l = arc(lx, ly, lpsi, lc, ls, v_l, omega_l, T)
        a = psi_l + Psi
        ca, sa = np.cos(a), np.sin(a)
        ex = qx - (q_lx + (ca * gx - sa * gy))
        ey = qy - (q_ly + (sa * gx + ca * gy))
        j_form = 0.5 * (ex * ex + ey * ey)
        dg = gamma - cost.gamma_desired
        j_scale = 0.5 * (dg * dg)
        to_gx = p.goal[rows, 0] - q_lx
        to_gy = p.goal[rows, 1] - q_ly
        dist2 = to_gx * to_gx + to_gy * to_gy
        along = np.cos(psi_l) * to_gx + np.sin(psi_l) * to_gy
        j_head = 1.0 - along * (1.0 / np.sqrt(dist2 + _GOAL_DELTA2))
        j_goal = 0.5 * dist2
        total = cost.rho_obstacle * j_obs
        total = total + cost.rho_scale * j_scale
        total = total + cost.rho_formation * j_form
        total = total + cost.rho_heading * j_head
        return total + cost.rho_goal * j_goal

    def _avoid(
        self,
        pex: Array,
        pey: Array,
        ux: Array,
        uy: Array,
        pair_row: NDArray[np.int64],
        ox: Array,
        oy: Array,
        r_inflated: Array,
        n_rows: int,
    ) -> tuple[Array, Array]:
        """ε-point command (u_x, u_y) after the field of `obstacles.avoid`, all rows; pairs outside the band skipped."""
        field = self.problem.field
        dx = pex[pair_row] - ox
        dy = pey[pair_row] - oy
        dist = np.sqrt(dx * dx + dy * dy + _TINY)
        clear = dist - r_inflated
        inside = np.flatnonzero(clear < field.d_inf)
        if inside.size == 0:
            return ux, uy  # the kernel's keep·u + Σ = 1·u + 0 = u exactly
        row = pair_row[inside]
        dx, dy, dist = dx[inside], dy[inside], dist[inside]
        s = (1.0 / field.d_inf) * clear[inside]
        w = 1.0 - np.where(s <= 0.0, 0.0, np.where(s >= 1.0, 1.0, s * s * (3.0 - 2.0 * s)))  # 1 − smoothstep
        inv_dist = 1.0 / dist
        nx = dx * inv_dist
        ny = dy * inv_dist
        u_norm = np.sqrt(ux * ux + uy * uy + _TINY)[row]
        uxr, uyr = ux[row], uy[row]
        u_t = (uxr * -ny + uyr * nx) * (1.0 / u_norm)  # u·t̂, t̂ = J n̂ = (−n_y, n_x)
        sgn = np.tanh((1.0 / field.kappa) * u_t + field.bias)
        gx = sgn * -ny + field.k_n * nx
        gy = sgn * nx + field.k_n * ny
        wu = (w * u_norm) * (1.0 / np.sqrt(gx * gx + gy * gy))
        keep = np.ones(n_rows)
        np.multiply.at(keep, row, 1.0 - w)  # in pair order, i.e. each row's obstacles in index order
        sx = np.bincount(row, wu * gx, minlength=n_rows)
        sy = np.bincount(row, wu * gy, minlength=n_rows)
        return keep * ux + sx, keep * uy + sy
