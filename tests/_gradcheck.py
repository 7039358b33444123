"""Shared check: a rollout problem's exact gradient against central differences, where the cost is smooth."""

from __future__ import annotations

import numpy as np

from formation_mpc.rollout import RolloutProblem


def central_differences(problem: RolloutProblem, theta: np.ndarray, h: float) -> np.ndarray:
    """∂J_i/∂θ (N, 4) by central differences of step h in each component of theta (N, 4)."""
    out = np.zeros_like(theta)
    for k in range(4):
        tp, tm = theta.copy(), theta.copy()
        tp[:, k] += h
        tm[:, k] -= h
        out[:, k] = (problem.evaluate(tp)[0] - problem.evaluate(tm)[0]) / (2 * h)
    return out


def assert_gradient_matches_central_differences(problem: RolloutProblem, theta: np.ndarray) -> None:
    """The exact gradient equals central differences to 1e-5 (relative) on the rows where two step sizes agree
    (no switch of a branch inside the bracket), and those rows are at least 60 % of them."""
    _, grad = problem.evaluate(theta)
    a, b = central_differences(problem, theta, 1e-5), central_differences(problem, theta, 5e-6)
    scale = np.maximum(np.linalg.norm(a, axis=1), 1e-3)
    smooth = np.linalg.norm(a - b, axis=1) <= 1e-6 * scale
    assert smooth.sum() >= 0.6 * len(theta)
    assert np.max(np.linalg.norm(grad - a, axis=1)[smooth] / scale[smooth]) <= 1e-5
