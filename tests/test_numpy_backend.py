"""The NumPy backend computes what the numba kernels compute: rollout value and exact gradient, model step, commands."""

from __future__ import annotations

import numpy as np
import pytest

from formation_mpc import backend
from formation_mpc.controller import FormationController
from formation_mpc.follower import limits_array
from formation_mpc.formation import desired_points, grid
from formation_mpc.obstacles import FieldParams
from formation_mpc.plant import Unicycle, plant_run, plant_step
from formation_mpc.rollout import CostParams, RolloutProblem
from formation_mpc.scenario import load_scenario
from formation_mpc.setup import TeamSetup

KINDS = ["near_obstacles", "saturated", "omega_zero", "grid_with_obstacles", "robust_change"]


def _problem(kind: str, n: int, seed: int) -> tuple[RolloutProblem, np.ndarray]:
    """n random agents of one kind, obstacles whose field they start in or cross, and per-agent θ (n, 4)."""
    rng = np.random.default_rng(seed)
    tau = grid(n, spacing=0.5) if kind == "grid_with_obstacles" else rng.uniform(-1.5, 1.5, (n, 2))
    leader0 = np.c_[rng.uniform(-0.5, 0.5, (n, 2)), rng.uniform(-np.pi, np.pi, n)]
    theta = np.c_[rng.uniform(-1, 1, n), rng.uniform(0.5, 1.5, n), rng.uniform(0.2, 0.8, n), rng.uniform(-0.6, 0.6, n)]
    if kind == "omega_zero":
        theta[: n // 2, 3] = 0.0
        theta[n // 2 :, 3] = rng.uniform(-1e-9, 1e-9, n - n // 2)
    q_fd = desired_points(tau, leader0[:, :2], leader0[:, 2], theta[:, 0], theta[:, 1])
    x0 = np.c_[q_fd + rng.normal(scale=0.3, size=(n, 2)), leader0[:, 2] + rng.normal(scale=0.5, size=n)]
    v_max, omega_max = 1.5, 6.0  # large turns: the closed forms of the arc terms, not only their series
    if kind == "saturated":
        v_max, omega_max = 0.35, 1.2
        x0[:, :2] += rng.normal(scale=1.0, size=(n, 2))
    m = min(n, 10)
    ang = rng.uniform(-np.pi, np.pi, m)
    near = x0[:m, :2] + (0.35 + rng.uniform(0, 0.9, m))[:, None] * np.c_[np.cos(ang), np.sin(ang)]
    far = rng.uniform(-8.0, 8.0, (5, 2))
    obstacles = np.c_[np.r_[near, far], rng.uniform(0.2, 0.4, m + 5)]
    limits = limits_array(0.1, rng.uniform(0.8, 2.0, n), v_max, omega_max, n)
    goal = rng.uniform(3.0, 8.0, (n, 2))
    robust = 0.5 if kind == "robust_change" else 0.0
    cost = CostParams(1.0, 1.0, 1.0, 1.0, 0.2, 1.0, 60, 0.05, robust)
    extra: dict = {}
    if kind == "saturated":
        extra = {"free": np.array([True, True, False, True])}  # derivative slots for the free components only
    if kind == "robust_change":
        extra = {"theta_ref": theta + rng.normal(scale=0.1, size=theta.shape), "change_weight": [0.5, 1.0, 2.0, 0.7]}
    problem = RolloutProblem(x0, leader0, tau, limits, goal, obstacles, FieldParams(), cost, **extra)
    return problem, theta


@pytest.mark.parametrize("kind", KINDS)
def test_rollout_value_and_gradient_equal_the_kernel(kind: str) -> None:
    problem, theta = _problem(kind, 24, seed=KINDS.index(kind))
    assert problem.count.max() > 0
    with backend.use("numba"):
        j_ref, g_ref = problem.evaluate(theta)
    with backend.use("numpy"):
        j, g = problem.evaluate(theta)
    # measured: at most 8e-13 apart, relative (the kernels' fast-math rounding); 1e-9 is the promise
    np.testing.assert_allclose(j, j_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-9)
    assert np.abs(g_ref).max() > 1e-3  # a gradient that is there, not all zero


@pytest.mark.parametrize("kind", ["near_obstacles", "saturated"])
def test_model_step_and_plant_equal_the_kernel(kind: str) -> None:
    problem, theta = _problem(kind, 16, seed=7)
    s = np.linspace(0.0, 0.4, 16)
    args = (problem.x0, problem.leader0, theta, s, 0.05, problem.tau, problem.limits, problem.obstacles,
            problem.active, problem.count, problem.field)  # fmt: skip
    with backend.use("numba"):
        p_ref, u_ref = plant_step(*args)
        a_ref = Unicycle().step(problem.x0, u_ref, 0.033)
    with backend.use("numpy"):
        p, u = plant_step(*args)
        a = Unicycle().step(problem.x0, u_ref, 0.033)
    np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a, a_ref, rtol=0, atol=1e-12)
    if kind == "saturated":
        assert np.any(np.isclose(np.abs(u_ref[:, 0]), 0.35) | np.isclose(np.abs(u_ref[:, 1]), 1.2))


def test_controller_commands_equal_across_backends() -> None:
    """Two cycles of paper-line: the controller's commands under either backend agree step by step."""
    setup = TeamSetup.from_scenario(load_scenario("paper-line", ["world.duration=0.8"]))
    out = {}
    for name in ("numba", "numpy"):
        with backend.use(name):
            ctrl = FormationController(setup)
            poses = setup.poses0.copy()
            us = []
            for k in range(16):
                u = ctrl.step(setup.step_time(k), poses)
                us.append(u)
                poses = Unicycle().step(poses, u, setup.plant_dt)
            out[name] = np.array(us)
    assert np.abs(out["numba"]).max() > 0.05
    np.testing.assert_allclose(out["numpy"], out["numba"], rtol=0, atol=1e-9)


def test_unknown_backend_is_refused() -> None:
    with pytest.raises(Exception, match="backend must be one of numba, numpy"):
        backend.set_backend("jax")
    assert backend.current() in backend.BACKENDS


def test_curvature_of_the_batched_sets_equals_the_kernel() -> None:
    """On NumPy the curvature's rollouts (θ and θ moved in each free component) are one batch of rows."""
    problem, theta = _problem("near_obstacles", 12, seed=3)
    with backend.use("numba"):
        ref = problem.curvature(theta)
    with backend.use("numpy"):
        got = problem.curvature(theta)
    # measured: at most 1.4e-10 apart, relative (gradient rounding over the difference step of 1e-3)
    np.testing.assert_allclose(got, ref, rtol=1e-8)
    assert ref.min() > 0.0


def test_prediction_over_several_steps_equals_the_kernel() -> None:
    """`plant.plant_run` (the x_0 prediction): on NumPy the leader's side of all steps at once."""
    problem, theta = _problem("near_obstacles", 16, seed=11)
    s = np.linspace(0.0, 0.3, 16)[None] + 0.033 * np.arange(12)[:, None]
    dts = np.r_[np.full(11, 0.033), 0.021]
    args = (problem.x0, problem.leader0, theta, s, dts, problem.tau, problem.limits, problem.obstacles,
            problem.active, problem.count, problem.field)  # fmt: skip
    with backend.use("numba"):
        ref = plant_run(*args)
    with backend.use("numpy"):
        got = plant_run(*args)
    assert np.abs(ref - problem.x0).max() > 0.05  # the robots moved
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-14)  # measured: 9e-16 apart
