"""The NumPy baseline of the rollout benchmark computes the numba kernel's rollout: same J, and an FD gradient."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from formation_mpc.follower import limits_array
from formation_mpc.formation import desired_points, grid
from formation_mpc.obstacles import FieldParams
from formation_mpc.rollout import CostParams, RolloutProblem


def _load_baseline() -> ModuleType:
    """benchmarks/numpy_rollout.py by file path (benchmarks/ is not a package on the test path)."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "numpy_rollout.py"
    spec = importlib.util.spec_from_file_location("numpy_rollout", path)
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


NumpyRollout = _load_baseline().NumpyRollout
KINDS = ["near_obstacles", "saturated", "omega_zero", "grid_with_obstacles"]


def _problem(kind: str, n: int, seed: int, rho_obstacle: float = 1.0, with_obstacles: bool = True):
    """n random agents of one kind with obstacles around them, as a RolloutProblem and per-agent θ (n, 4)."""
    rng = np.random.default_rng(seed)
    tau = grid(n, spacing=0.5) if kind == "grid_with_obstacles" else rng.uniform(-1.5, 1.5, (n, 2))
    leader0 = np.c_[rng.uniform(-0.5, 0.5, (n, 2)), rng.uniform(-np.pi, np.pi, n)]
    theta = np.c_[rng.uniform(-1, 1, n), rng.uniform(0.5, 1.5, n), rng.uniform(0.2, 0.8, n), rng.uniform(-0.6, 0.6, n)]
    if kind == "omega_zero":
        theta[: n // 2, 3] = 0.0  # the series branch of the arc at every step
        theta[n // 2 :, 3] = rng.uniform(-1e-9, 1e-9, n - n // 2)
    q_fd = desired_points(tau, leader0[:, :2], leader0[:, 2], theta[:, 0], theta[:, 1])
    x0 = np.c_[q_fd + rng.normal(scale=0.3, size=(n, 2)), leader0[:, 2] + rng.normal(scale=0.5, size=n)]
    v_max, omega_max = 1.5, 6.0
    if kind == "saturated":
        v_max, omega_max = 0.35, 1.2
        x0[:, :2] += rng.normal(scale=1.0, size=(n, 2))
    # obstacles whose field band the agents start in or cross (centres 0.35–1.25 m from a start), plus a few
    # scattered ones that some agents cull
    m = min(n, 10)
    ang = rng.uniform(-np.pi, np.pi, m)
    near = x0[:m, :2] + (0.35 + rng.uniform(0, 0.9, m))[:, None] * np.c_[np.cos(ang), np.sin(ang)]
    far = rng.uniform(-8.0, 8.0, (5, 2))
    obstacles = np.c_[np.r_[near, far], rng.uniform(0.2, 0.4, m + 5)] if with_obstacles else np.zeros((0, 3))
    limits = limits_array(0.1, rng.uniform(0.8, 2.0, n), v_max, omega_max, n)
    goal = rng.uniform(3.0, 8.0, (n, 2))
    cost = CostParams(rho_obstacle, 1.0, 1.0, 1.0, 0.2, 1.0, 60, 0.05)
    return RolloutProblem(x0, leader0, tau, limits, goal, obstacles, FieldParams(), cost), theta


def _well_conditioned(problem: RolloutProblem, theta: np.ndarray) -> np.ndarray:
    """Agents whose J moves by at most 1e-8 when the start heading moves by 1e-12 (numba kernel), (N,) bool.

    A strongly saturated closed loop can chatter (ω flipping between ±ω_max every step) and amplify a one-ulp
    difference several-fold per step; there NumPy's SIMD sin/cos and libm's, which differ in the last bit,
    legitimately give different J. Everywhere else the two implementations must agree to rounding.
    """
    x0 = problem.x0.copy()
    x0[:, 2] += 1e-12
    moved = RolloutProblem(x0, problem.leader0, problem.tau, problem.limits, problem.goal, problem.obstacles,
                           problem.field, problem.cost)  # fmt: skip
    return np.abs(moved.evaluate(theta)[0] - problem.evaluate(theta)[0]) <= 1e-8


@pytest.mark.parametrize("kind", KINDS)
def test_value_equals_numba_kernel(kind: str) -> None:
    n = 48
    problem, theta = _problem(kind, n, seed=len(kind))
    j_numba, _ = problem.evaluate(theta)
    j_numpy = NumpyRollout(problem).value(theta)
    well = _well_conditioned(problem, theta)
    assert well.sum() >= 0.9 * n, f"only {well.sum()} of {n} configurations well-conditioned"
    np.testing.assert_allclose(j_numpy[well], j_numba[well], rtol=1e-10, atol=1e-10)


def test_obstacle_code_paths_are_exercised() -> None:
    """The configurations above see obstacles: the field changes trajectories and the proximity cost is nonzero."""
    n = 48
    problem, theta = _problem("near_obstacles", n, seed=3)
    no_cost, _ = _problem("near_obstacles", n, seed=3, rho_obstacle=0.0)
    no_obstacles, _ = _problem("near_obstacles", n, seed=3, rho_obstacle=0.0, with_obstacles=False)
    assert np.all(problem.count[:10] > 0)
    assert np.any(problem.count < problem.obstacles.shape[0])
    j, j_no_cost, j_free = (NumpyRollout(p).value(theta) for p in (problem, no_cost, no_obstacles))
    assert np.sum(j > j_no_cost + 1e-9) >= 5, "the proximity cost must be active for several agents"
    assert np.sum(np.abs(j_no_cost - j_free) > 1e-9) >= 5, "the field must deflect several agents"
    np.testing.assert_allclose(j_no_cost, no_cost.evaluate(theta)[0], rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(j_free, no_obstacles.evaluate(theta)[0], rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("kind", KINDS)
def test_fd_gradient_agrees_with_exact_gradient(kind: str) -> None:
    n = 48
    problem, theta = _problem(kind, n, seed=100 + len(kind))
    _, grad = problem.evaluate(theta)
    baseline = NumpyRollout(problem)
    fd = baseline.fd_gradient(theta, step=1e-6)
    fd_wide = baseline.fd_gradient(theta, step=2e-6)
    # smooth where two step sizes agree; a saturation switch or band edge inside the bracket breaks that
    scale = np.maximum(np.linalg.norm(grad, axis=1), 1e-3)
    smooth = np.linalg.norm(fd - fd_wide, axis=1) <= 1e-7 * scale
    assert smooth.sum() >= 0.75 * n, f"only {smooth.sum()} of {n} configurations smooth"
    rel = np.linalg.norm(fd - grad, axis=1) / scale
    assert np.max(rel[smooth]) <= 1e-5, f"worst relative error {np.max(rel[smooth]):.2e}"


def test_fd_gradient_is_zero_in_fixed_components() -> None:
    problem, theta = _problem("near_obstacles", 16, seed=5)
    full = NumpyRollout(problem).fd_gradient(theta)
    free = np.array([True, False, True, False])
    sub = RolloutProblem(problem.x0, problem.leader0, problem.tau, problem.limits, problem.goal, problem.obstacles,
                         problem.field, problem.cost, free)  # fmt: skip
    g = NumpyRollout(sub).fd_gradient(theta)
    np.testing.assert_array_equal(g[:, ~free], 0.0)
    np.testing.assert_array_equal(g[:, free], full[:, free])


def test_chunked_equals_one_batch() -> None:
    problem, theta = _problem("near_obstacles", 30, seed=9)
    one = NumpyRollout(problem, chunk=10_000)
    chunked = NumpyRollout(problem, chunk=7)
    np.testing.assert_array_equal(chunked.value(theta), one.value(theta))
    np.testing.assert_array_equal(chunked.fd_gradient(theta), one.fd_gradient(theta))


def test_shared_theta_broadcasts_and_bad_chunk_is_rejected() -> None:
    problem, theta = _problem("near_obstacles", 8, seed=2)
    baseline = NumpyRollout(problem)
    np.testing.assert_array_equal(baseline.value(theta[0]), baseline.value(np.tile(theta[0], (8, 1))))
    with pytest.raises(ValueError, match="chunk"):
        NumpyRollout(problem, chunk=0)
