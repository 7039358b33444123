"""Centralized reference: one shared θ minimizing the team cost Σ_i J_i(θ), by SciPy's L-BFGS-B.

This is the optimum the distributed PI optimizer must reach (a test oracle) and the `centralized`
optimizer option of `formation-mpc run`, for comparison. It needs every agent's rollout in one place,
which is exactly what the distributed method avoids.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize

from formation_mpc.rollout import RolloutProblem


@dataclass(frozen=True)
class CentralizedResult:
    """The team optimum: theta (4,), its cost Σ_i J_i, the gradient norm there, and SciPy's status."""

    theta: NDArray[np.float64]
    cost: float
    grad_norm: float
    iterations: int
    success: bool
    message: str


def team_cost(problem: RolloutProblem, theta: ArrayLike) -> tuple[float, NDArray[np.float64]]:
    """(Σ_i J_i(θ), Σ_i ∇J_i(θ) (4,)) for one θ shared by every agent; non-free components have zero gradient."""
    j, g = problem.evaluate(np.asarray(theta, dtype=float))
    return float(j.sum()), g.sum(axis=0)


def solve_centralized(
    problem: RolloutProblem, theta0: ArrayLike, bounds: ArrayLike, *, tol: float = 1e-12, max_iter: int = 500
) -> CentralizedResult:
    """Minimize Σ_i J_i over the free components of θ within bounds (4, 2), from theta0 (4,).

    Non-free components stay at their theta0 values. Uses the exact gradient of the rollouts.
    """
    theta0 = np.asarray(theta0, dtype=float).reshape(4)
    bounds = np.asarray(bounds, dtype=float).reshape(4, 2)
    free = problem.free
    base = theta0.copy()

    def fun(x: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        th = base.copy()
        th[free] = x
        c, g = team_cost(problem, th)
        return c, g[free]

    x0 = np.clip(theta0[free], bounds[free, 0], bounds[free, 1])
    res = minimize(
        fun,
        x0,
        jac=True,
        method="L-BFGS-B",
        bounds=list(map(tuple, bounds[free])),
        options={"ftol": tol, "gtol": tol, "maxiter": max_iter},
    )
    theta = base.copy()
    theta[free] = res.x
    c, g = team_cost(problem, theta)
    # the projected gradient: components pinned at a bound do not count
    at_lo = (theta <= bounds[:, 0]) & (g > 0)
    at_hi = (theta >= bounds[:, 1]) & (g < 0)
    g_proj = np.where(free & ~at_lo & ~at_hi, g, 0.0)
    return CentralizedResult(theta, c, float(np.linalg.norm(g_proj)), int(res.nit), bool(res.success), str(res.message))
