"""How close the distributed optimizer came to the team optimum of a cycle's problem.

The per-cycle team problem is min_θ Σ_i J_i(θ) over one shared θ (`centralized.solve_centralized`). After a
cycle's rounds the agents switch to their own θ^i; the relative optimality gap of that switch is

    gap = (Σ_i J_i(θ^i) − J*) / max(J*, ε N),    ε = `GAP_FLOOR` per agent,

with J* the centralized optimum of the same problem (the same predicted x_0, leader pose, goal and executed θ̄).
The floor keeps the ratio meaningful where the optimum costs almost nothing (a team on a straight path with
nothing to avoid). The problem is not convex, so J* is the better of two local searches, one from the
executed θ̄ (the warm start a central planner would use) and one from the agents' mean θ^i.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc.centralized import solve_centralized
from formation_mpc.rollout import RolloutProblem

#: ε of the gap's denominator, per agent [cost units]
GAP_FLOOR = 1e-3


def team_optimum(
    problem: RolloutProblem, bounds: ArrayLike, starts: list[NDArray[np.float64]]
) -> tuple[NDArray[np.float64], float]:
    """(θ* (4,), J*) the best of L-BFGS-B searches from each start (4,) within bounds (4, 2)."""
    best: tuple[NDArray[np.float64], float] | None = None
    for start in starts:
        res = solve_centralized(problem, start, bounds, tol=1e-12, max_iter=300)
        if best is None or res.cost < best[1]:
            best = (res.theta, res.cost)
    assert best is not None
    return best


def cycle_gap(problem: RolloutProblem, theta: ArrayLike, bounds: ArrayLike) -> tuple[float, float, float]:
    """(gap, Σ_i J_i(θ^i), J*) of the agents' switched θ^i (N, 4) on their cycle's problem.

    bounds: the cycle's box (4, 2), or per agent (N, 4, 2) (then agent 0's row; all agents' rows agree up to
    their disagreement on θ̄).
    """
    theta = np.asarray(theta, dtype=float).reshape(problem.n_agents, 4)
    b = np.asarray(bounds, dtype=float)
    b = b[0] if b.ndim == 3 else b
    j_sw = float(problem.evaluate(theta)[0].sum())
    starts = [np.clip(problem.theta_ref[0], b[:, 0], b[:, 1]), np.clip(theta.mean(axis=0), b[:, 0], b[:, 1])]
    _, j_star = team_optimum(problem, b, starts)
    gap = (j_sw - j_star) / max(j_star, GAP_FLOOR * problem.n_agents)
    return float(gap), j_sw, float(j_star)
