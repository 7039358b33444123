"""Differential-drive wheel limits: the saturation keeps both wheels within their limit, the rollout is still the
plant (the wheel-limited unicycle), the gradient stays exact, and a scenario's `agents.limits.wheel` reaches all."""

from __future__ import annotations

import numpy as np
import pytest

from _gradcheck import assert_gradient_matches_central_differences
from formation_mpc import backend
from formation_mpc.follower import follower_control, limits_array
from formation_mpc.formation import desired_points
from formation_mpc.obstacles import FieldParams
from formation_mpc.plant import Unicycle, WheelLimits, default_plant, plant_step
from formation_mpc.rollout import CostParams, RolloutProblem
from formation_mpc.scenario import ScenarioError, load_scenario

RIM, HALF = 0.2, 0.055  # the Robotarium's robots: 0.2 m/s at the rim, 0.11 m axle


def _turns(n: int, seed: int) -> tuple[RolloutProblem, np.ndarray]:
    """n agents far off their desired points and facing away: hard turns at full speed, the wheels saturated."""
    rng = np.random.default_rng(seed)
    tau = rng.uniform(-1.0, 1.0, (n, 2))
    leader0 = np.c_[rng.uniform(-0.5, 0.5, (n, 2)), rng.uniform(-np.pi, np.pi, n)]
    theta = np.c_[
        rng.uniform(-1, 1, n), rng.uniform(0.5, 1.5, n), rng.uniform(0.05, 0.15, n), rng.uniform(-0.5, 0.5, n)
    ]
    q_fd = desired_points(tau, leader0[:, :2], leader0[:, 2], theta[:, 0], theta[:, 1])
    x0 = np.c_[q_fd + rng.normal(scale=0.5, size=(n, 2)), leader0[:, 2] + rng.uniform(2.0, 4.0, n)]
    limits = limits_array(0.05, rng.uniform(0.8, 2.0, n), RIM, RIM / HALF, n, RIM, HALF)
    cost = CostParams(1.0, 1.0, 1.0, 1.0, 0.2, 1.0, 60, 0.05)
    obstacles = np.c_[x0[:4, :2] + 0.3, np.full(4, 0.1)]
    return RolloutProblem(
        x0, leader0, tau, limits, rng.uniform(1.0, 3.0, (n, 2)), obstacles, FieldParams(), cost
    ), theta


def test_saturation_keeps_both_wheels_within_the_limit_and_the_curvature() -> None:
    rng = np.random.default_rng(0)
    n = 400
    poses = np.c_[rng.normal(size=(n, 2)), rng.uniform(-np.pi, np.pi, n)]
    q_fd = poses[:, :2] + rng.normal(scale=1.0, size=(n, 2))
    ang = rng.uniform(-np.pi, np.pi, n)
    h_fd = np.c_[np.cos(ang), np.sin(ang)]
    args = (poses, q_fd, h_fd, rng.uniform(0.0, 0.3, n), rng.uniform(-2.0, 2.0, n))
    free = follower_control(*args, limits_array(0.05, 1.0, 1e9, 1e9, n))
    u = follower_control(*args, limits_array(0.05, 1.0, 1e9, 1e9, n, RIM, HALF))
    wheel = np.abs(u[:, 0]) + HALF * np.abs(u[:, 1])
    assert wheel.max() <= RIM * (1 + 1e-12)
    over = np.abs(free[:, 0]) + HALF * np.abs(free[:, 1]) > RIM
    assert over.sum() > n // 4, "most commands must need the wheel limit"
    np.testing.assert_allclose(wheel[over], RIM, rtol=1e-12)  # on the limit, not below it
    np.testing.assert_array_equal(u[~over], free[~over])  # within it: unchanged
    # v and ω scaled together: the same path curvature ω/v
    np.testing.assert_allclose(u[over, 1] * free[over, 0], free[over, 1] * u[over, 0], rtol=1e-10, atol=1e-14)


def test_rollout_is_the_wheel_limited_plant_on_saturated_turns() -> None:
    problem, theta = _turns(12, seed=3)
    n, dt = problem.n_agents, problem.cost.dt
    traj = np.stack([problem.trajectory(i, theta[i]) for i in range(n)])
    plant = default_plant(problem.limits)
    assert isinstance(plant, WheelLimits)
    poses = problem.x0.copy()
    for k in range(problem.cost.steps):
        _, u = plant_step(poses, problem.leader0, theta, np.full(n, k * dt), dt, problem.tau, problem.limits,
                          problem.obstacles, problem.active, problem.count, problem.field)  # fmt: skip
        np.testing.assert_allclose(u, traj[:, k, 3:], rtol=0, atol=1e-12)
        poses = plant.step(poses, u, dt)
        np.testing.assert_allclose(poses, traj[:, k + 1, :3], rtol=0, atol=1e-12)
    wheel = np.abs(traj[:, :-1, 3]) + HALF * np.abs(traj[:, :-1, 4])
    assert wheel.max() <= RIM * (1 + 1e-12), "no wheel command above its limit"
    assert (wheel >= RIM * (1 - 1e-12)).sum() >= 5 * n, "the turns must saturate the wheels"
    # a plant that does not know the wheels' limit moves the robots elsewhere: the limit is what the model has
    assert not np.allclose(WheelLimits(Unicycle(), 2 * HALF, 10 * RIM).step(problem.x0, traj[:, 0, 3:] * 3, dt),
                           plant.step(problem.x0, traj[:, 0, 3:] * 3, dt))  # fmt: skip


def test_gradient_with_wheel_limits_matches_central_differences() -> None:
    assert_gradient_matches_central_differences(*_turns(32, seed=5))


def test_numpy_backend_equals_the_kernels_with_wheel_limits() -> None:
    problem, theta = _turns(16, seed=9)
    with backend.use("numba"):
        j_ref, g_ref = problem.evaluate(theta)
    with backend.use("numpy"):
        j, g = problem.evaluate(theta)
    np.testing.assert_allclose(j, j_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-9)


def test_scenario_wheels_set_the_limits_and_the_plant() -> None:
    base = load_scenario("paper-line")
    assert base.agents.limits.wheel is None
    assert np.all(np.isinf(base.limits()[:, 4]))
    assert not isinstance(default_plant(base.limits()), WheelLimits)
    scn = load_scenario("paper-line", ["agents.limits.wheel={radius: 0.05, axle: 0.2, max_speed: 10}"])
    lim = scn.limits()
    np.testing.assert_allclose(lim[0], [0.1, 1.5, 0.5, 4.0, 0.5, 0.1])  # v_max: what the wheels allow
    assert isinstance(default_plant(lim), WheelLimits)
    assert load_scenario("robotarium-line").limits()[0, 4] < 0.2
    with pytest.raises(ScenarioError, match=r"agents\.limits\.wheel\.axle is required"):
        load_scenario("paper-line", ["agents.limits.wheel={radius: 0.05, max_speed: 10}"])
    with pytest.raises(ScenarioError, match=r"agents\.limits\.wheel\.radius = -1"):
        load_scenario("paper-line", ["agents.limits.wheel={radius: -1, axle: 0.2, max_speed: 10}"])
