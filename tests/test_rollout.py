"""The behavior-based MPC core: rollout, costs, exact gradients, obstacle avoidance, centralized reference."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from formation_mpc import backend
from formation_mpc.centralized import solve_centralized, team_cost
from formation_mpc.follower import follower_control, limits_array
from formation_mpc.formation import desired_points
from formation_mpc.jit import PARALLEL_ROWS
from formation_mpc.leader import desired_velocity, leader_pose
from formation_mpc.obstacles import FieldParams, reachable
from formation_mpc.plant import plant_step
from formation_mpc.rollout import CostParams, RolloutProblem, bound_gradient
from formation_mpc.unicycle import step_exact

FIELD = FieldParams()


def _richardson_fd(problem: RolloutProblem, theta: np.ndarray, h: float) -> np.ndarray:
    """Central differences of every agent's J_i in each of its own θ_i components, Richardson-extrapolated.

    Agents are independent (J_i depends on θ_i only), so one batched evaluation perturbs all agents at once.
    """
    grad = np.zeros_like(theta)
    for k in range(4):

        def central(step: float, k: int = k) -> np.ndarray:
            tp, tm = theta.copy(), theta.copy()
            tp[:, k] += step
            tm[:, k] -= step
            return (problem.evaluate(tp)[0] - problem.evaluate(tm)[0]) / (2.0 * step)

        grad[:, k] = (4.0 * central(h / 2.0) - central(h)) / 3.0
    return grad


def _configs(kind: str, n: int, seed: int):
    """n random single-agent configurations of one kind, as a batched RolloutProblem and θ (n, 4)."""
    rng = np.random.default_rng(seed)
    tau = rng.uniform(-1.5, 1.5, (n, 2))
    leader0 = np.c_[rng.uniform(-0.5, 0.5, (n, 2)), rng.uniform(-np.pi, np.pi, n)]
    theta = np.c_[rng.uniform(-1, 1, n), rng.uniform(0.5, 1.5, n), rng.uniform(0.2, 0.8, n), rng.uniform(-0.6, 0.6, n)]
    q_fd = desired_points(tau, leader0[:, :2], leader0[:, 2], theta[:, 0], theta[:, 1])
    x0 = np.c_[q_fd + rng.normal(scale=0.3, size=(n, 2)), leader0[:, 2] + rng.normal(scale=0.5, size=n)]
    v_max, omega_max = 1.5, 6.0
    obstacles = np.zeros((0, 3))
    if kind == "near_obstacles":
        # obstacles whose band the agent starts in or crosses: centres at 0.3–1.0 m from the start
        m = min(n, 12)
        ang = rng.uniform(-np.pi, np.pi, m)
        obstacles = np.c_[x0[:m, :2] + (0.35 + rng.uniform(0, 0.9, m))[:, None] * np.c_[np.cos(ang), np.sin(ang)],
                          rng.uniform(0.2, 0.4, m)]  # fmt: skip
    if kind == "omega_near_zero":
        theta[:, 3] = rng.uniform(-1e-9, 1e-9, n)
    if kind == "saturated":
        v_max, omega_max = 0.35, 1.2
        x0[:, :2] += rng.normal(scale=1.0, size=(n, 2))
    limits = limits_array(0.1, rng.uniform(0.8, 2.0, n), v_max, omega_max, n)
    goal = rng.uniform(3.0, 8.0, (n, 2))
    cost = CostParams(1.0, 1.0, 1.0, 1.0, 0.2, 1.0, 60, 0.05)
    return RolloutProblem(x0, leader0, tau, limits, goal, obstacles, FIELD, cost), theta


@pytest.mark.parametrize(
    ("kind", "backend_name"),
    # the NumPy backend too on the kinds with branches (the field's band, the saturation)
    [(k, "numba") for k in ("generic", "near_obstacles", "omega_near_zero", "saturated")]
    + [("near_obstacles", "numpy"), ("saturated", "numpy")],
)
def test_gradient_matches_central_differences(kind: str, backend_name: str) -> None:
    with backend.use(backend_name):
        _check_gradient_against_central_differences(kind)


def _check_gradient_against_central_differences(kind: str) -> None:
    n = 64
    # a fixed seed per kind (str hashes are randomized per process)
    seed = {"generic": 1, "near_obstacles": 2, "omega_near_zero": 3, "saturated": 4}[kind]
    problem, theta = _configs(kind, n, seed=seed)
    if kind == "near_obstacles":
        assert np.all(problem.count[:12] > 0), "the obstacle configurations must see obstacles"
    _, grad = problem.evaluate(theta)
    fd = _richardson_fd(problem, theta, 1e-4)
    fd_half = _richardson_fd(problem, theta, 5e-5)
    # smooth where two extrapolated step sizes agree; a saturation switch or a band edge inside the
    # finite-difference bracket makes them disagree, and there the derivative is one-sided
    scale = np.maximum(np.linalg.norm(fd, axis=1), 1e-3)
    smooth = np.linalg.norm(fd - fd_half, axis=1) <= 1e-8 * scale
    assert smooth.sum() >= 0.75 * n, f"only {smooth.sum()} of {n} configurations smooth"
    rel = np.linalg.norm(grad - fd, axis=1) / scale
    assert np.max(rel[smooth]) <= 1e-6, f"worst relative error {np.max(rel[smooth]):.2e}"
    if kind == "saturated":
        traj = problem.trajectory(0, theta[0])
        assert np.any(np.abs(traj[:-1, 3]) >= 0.35 - 1e-12) or np.any(np.abs(traj[:-1, 4]) >= 1.2 - 1e-12)


def test_gradient_count_covers_two_hundred_configurations() -> None:
    """Together with the kinds above (4 × 64 = 256), each free-parameter subset on 16 more configurations."""
    problem, theta = _configs("near_obstacles", 16, seed=7)
    full_j, full_g = problem.evaluate(theta)
    fd = _richardson_fd(problem, theta, 1e-4)
    for r in range(5):
        for subset in itertools.combinations(range(4), r):
            free = np.zeros(4, dtype=bool)
            free[list(subset)] = True
            sub = RolloutProblem(problem.x0, problem.leader0, problem.tau, problem.limits, problem.goal,
                                 problem.obstacles, FIELD, problem.cost, free)  # fmt: skip
            j, g = sub.evaluate(theta)
            np.testing.assert_array_equal(j, full_j)
            np.testing.assert_array_equal(g[:, ~free], 0.0)
            np.testing.assert_allclose(g[:, free], fd[:, free], rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(full_g, fd, rtol=1e-6, atol=1e-8)


def test_batched_equals_looped() -> None:
    """A batch large enough to run across threads (`jit.PARALLEL_ROWS`) equals each row alone (one thread), bit for
    bit, in the rollout and in the plant step."""
    n = PARALLEL_ROWS + 8
    problem, theta = _configs("near_obstacles", n, seed=3)
    j, g = problem.evaluate(theta)
    for i in range(problem.n_agents):
        one = RolloutProblem(problem.x0[i], problem.leader0[i], problem.tau[i], problem.limits[i], problem.goal[i],
                             problem.obstacles, FIELD, problem.cost)  # fmt: skip
        j1, g1 = one.evaluate(theta[i])
        assert j1[0] == j[i]
        np.testing.assert_array_equal(g1[0], g[i])
    s = np.linspace(0.0, 2.0, n)
    args = (problem.tau, problem.limits, problem.obstacles, problem.active, problem.count, FIELD)
    poses, inputs = plant_step(problem.x0, problem.leader0, theta, s, 0.05, *args)
    for i in range(n):
        one_args = (problem.tau[i : i + 1], problem.limits[i : i + 1], problem.obstacles, problem.active[i : i + 1],
                    problem.count[i : i + 1], FIELD)  # fmt: skip
        p1, u1 = plant_step(problem.x0[i : i + 1], problem.leader0[i : i + 1], theta[i : i + 1], s[i : i + 1], 0.05,
                            *one_args)  # fmt: skip
        np.testing.assert_array_equal(p1[0], poses[i])
        np.testing.assert_array_equal(u1[0], inputs[i])


def _numpy_plant(x0, leader0, theta, tau, limits, obstacles, steps, dt):
    """One agent's closed loop from the NumPy-facing functions (independent of the rollout kernel)."""
    poses = [np.asarray(x0, dtype=float)]
    Psi, gamma, v_l, omega_l = theta
    for k in range(steps):
        lp = leader_pose(leader0[:2], leader0[2], v_l, omega_l, k * dt)
        q_fd = desired_points(tau, lp[:2], lp[2], Psi, gamma)
        dq = desired_velocity(tau, lp[:2], lp[2], Psi, gamma, v_l, omega_l)
        v_fd = np.hypot(*dq)
        u = follower_control(poses[-1][None], q_fd[None], (dq / v_fd)[None], [v_fd], [omega_l], limits[None],
                             obstacles)[0]  # fmt: skip
        poses.append(step_exact(poses[-1], u[0], u[1], dt))
    return np.array(poses)


def test_rollout_trajectory_equals_plant_simulation() -> None:
    problem, theta = _configs("near_obstacles", 6, seed=11)
    for i in range(problem.n_agents):
        traj = problem.trajectory(i, theta[i])
        ref = _numpy_plant(problem.x0[i], problem.leader0[i], theta[i], problem.tau[i], problem.limits[i],
                           problem.obstacles, problem.cost.steps, problem.cost.dt)  # fmt: skip
        np.testing.assert_allclose(traj[:, :3], ref, atol=1e-9)
    # and the batched plant step reproduces the rollout step by step
    poses = problem.x0.copy()
    traj = np.stack([problem.trajectory(i, theta[i]) for i in range(problem.n_agents)])
    for k in range(problem.cost.steps):
        s = np.full(problem.n_agents, k * problem.cost.dt)
        poses, inputs = plant_step(poses, problem.leader0, theta, s, problem.cost.dt, problem.tau, problem.limits,
                                   problem.obstacles, problem.active, problem.count, FIELD)  # fmt: skip
        np.testing.assert_allclose(inputs, traj[:, k, 3:], atol=1e-12)
        np.testing.assert_allclose(poses, traj[:, k + 1, :3], atol=1e-12)


def test_unreachable_obstacles_are_culled_and_change_nothing() -> None:
    problem, theta = _configs("near_obstacles", 12, seed=5)
    far = np.array([[100.0, 100.0, 0.5], [-80.0, 40.0, 0.8]])
    with_far = RolloutProblem(problem.x0, problem.leader0, problem.tau, problem.limits, problem.goal,
                              np.concatenate([problem.obstacles, far]), FIELD, problem.cost)  # fmt: skip
    np.testing.assert_array_equal(with_far.count, problem.count)
    j0, g0 = problem.evaluate(theta)
    j1, g1 = with_far.evaluate(theta)
    np.testing.assert_array_equal(j0, j1)
    np.testing.assert_array_equal(g0, g1)
    # culling is conservative: an obstacle beyond reach is never touched by the trajectory or its field
    reach = problem.limits[:, 2] * problem.cost.steps * problem.cost.dt + problem.limits[:, 0]
    active, count = reachable(problem.x0[:, :2], reach, problem.obstacles, FIELD)
    for i in range(problem.n_agents):
        kept = set(active[i, : count[i]].tolist())
        traj = problem.trajectory(i, theta[i])
        for o, (ox, oy, r) in enumerate(problem.obstacles):
            if o not in kept:
                gap = np.hypot(traj[:, 0] - ox, traj[:, 1] - oy) - r - FIELD.margin
                assert gap.min() > max(FIELD.d_inf, FIELD.d_cost)


def _cost(rho, *, x0, theta, goal=(5.0, 0.0), tau=(0.0, 0.0), gamma_desired=1.0, obstacles=None, steps=40):
    problem = RolloutProblem(
        x0, [0.0, 0.0, 0.0], tau, limits_array(0.1, 1.5, 5.0, 20.0, 1), goal,
        np.zeros((0, 3)) if obstacles is None else obstacles, FIELD, CostParams(*rho, gamma_desired, steps, 0.05),
    )  # fmt: skip
    j, _ = problem.evaluate(theta)
    return float(j[0])


def test_each_cost_term_is_zero_at_its_target_and_positive_elsewhere() -> None:
    on_track = [0.0, 0.0, 0.0]  # the agent sits on its desired point with the leader's heading, τ = 0
    # scaling
    assert _cost((0, 1, 0, 0, 0), x0=on_track, theta=[0, 1.3, 0.5, 0], gamma_desired=1.3) == 0.0
    assert _cost((0, 1, 0, 0, 0), x0=on_track, theta=[0, 1.0, 0.5, 0], gamma_desired=1.3) == pytest.approx(0.045)
    # formation tracking: zero when tracking perfectly (start on the desired point, straight leader)
    assert _cost((0, 0, 1, 0, 0), x0=on_track, theta=[0, 1, 0.5, 0]) == pytest.approx(0.0, abs=1e-20)
    assert _cost((0, 0, 1, 0, 0), x0=[-0.5, 0.3, 0.4], theta=[0, 1, 0.5, 0]) > 1e-6
    # heading toward the goal: zero on a straight line at the goal, 1 − cos(angle) otherwise
    assert _cost((0, 0, 0, 1, 0), x0=on_track, theta=[0, 1, 0.5, 0]) == pytest.approx(0.0, abs=1e-12)
    T, v = 2.0, 0.5
    goal = np.array([0.0, 6.0])
    expected = 1.0 - np.dot([1.0, 0.0], (goal - [v * T, 0.0]) / np.linalg.norm(goal - [v * T, 0.0]))
    assert _cost((0, 0, 0, 1, 0), x0=on_track, theta=[0, 1, v, 0], goal=goal) == pytest.approx(expected, rel=1e-12)
    # goal distance
    assert _cost((0, 0, 0, 0, 1), x0=on_track, theta=[0, 1, 0.5, 0], goal=(1.0, 0.0)) == pytest.approx(0.0, abs=1e-20)
    assert _cost((0, 0, 0, 0, 1), x0=on_track, theta=[0, 1, 0.5, 0], goal=(2.0, 0.0)) == pytest.approx(0.5)
    # obstacle proximity: zero far from every obstacle, positive inside the cost band
    far = np.array([[0.0, 30.0, 0.5]])
    near = np.array([[1.0, 0.9, 0.3]])
    assert _cost((1, 0, 0, 0, 0), x0=on_track, theta=[0, 1, 0.5, 0], obstacles=far) == 0.0
    assert _cost((1, 0, 0, 0, 0), x0=on_track, theta=[0, 1, 0.5, 0], obstacles=near) > 0.0


def test_leader_only_weights_leave_only_the_goal_heading() -> None:
    rng = np.random.default_rng(2)
    for _ in range(10):
        x0 = [*rng.normal(size=2), rng.uniform(-3, 3)]
        theta = [rng.uniform(-1, 1), rng.uniform(0.5, 1.5), rng.uniform(0.2, 0.8), rng.uniform(-0.5, 0.5)]
        obstacles = np.array([[1.0, 0.5, 0.4]])
        j = _cost((0, 0, 0, 1, 0), x0=x0, theta=theta, goal=(4.0, 3.0), obstacles=obstacles, tau=(0.3, -0.2))
        lp = leader_pose([0.0, 0.0], 0.0, theta[2], theta[3], 40 * 0.05)
        to_goal = np.array([4.0, 3.0]) - lp[:2]
        assert j == pytest.approx(1.0 - np.dot([np.cos(lp[2]), np.sin(lp[2])], to_goal / np.linalg.norm(to_goal)))


def test_bound_gradient_keeps_direction_and_bounds_norm() -> None:
    g = np.array([[3.0, 4.0, 0.0, 0.0], [1e9, -1e9, 0.0, 5.0], [0.1, 0.0, 0.0, 0.0]])
    b = bound_gradient(g, 10.0)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), [5.0, 10.0, 0.1])
    np.testing.assert_allclose(b[1] / np.linalg.norm(b[1]), g[1] / np.linalg.norm(g[1]))


def _closed_loop(x0, leader0, theta, tau, limits, obstacles, seconds, dt=0.01):
    """Plant run of N agents with fixed parameters; returns poses (T, N, 3)."""
    n = x0.shape[0]
    reach = np.full(n, 1e9)
    active, count = reachable(x0[:, :2], reach, obstacles, FIELD)
    poses = [x0]
    for k in range(round(seconds / dt)):
        nxt, _ = plant_step(poses[-1], leader0, theta, np.full(n, k * dt), dt, tau, limits, obstacles, active,
                            count, FIELD)  # fmt: skip
        poses.append(nxt)
    return np.array(poses)


def test_agent_driven_at_an_obstacle_passes_it_without_stalling() -> None:
    """Leader lines straight through an obstacle from random directions and lateral offsets."""
    rng = np.random.default_rng(42)
    n = 40
    r_o = 0.5
    obstacles = np.array([[0.0, 0.0, r_o]])
    approach = rng.uniform(-np.pi, np.pi, n)
    lateral = rng.uniform(-0.6, 0.6, n)
    lateral[:4] = 0.0  # exactly head-on
    heading = np.c_[np.cos(approach), np.sin(approach)]
    normal = np.c_[-heading[:, 1], heading[:, 0]]
    start = -4.0 * heading + lateral[:, None] * normal
    leader0 = np.c_[start, approach]
    x0 = leader0.copy()
    theta = np.tile([0.0, 1.0, 0.5, 0.0], (n, 1))
    limits = limits_array(0.1, 1.5, 1.0, 4.0, n)
    poses = _closed_loop(x0, leader0, theta, np.zeros((n, 2)), limits, obstacles, seconds=20.0)
    dist = np.linalg.norm(poses[:, :, :2], axis=2) - r_o
    assert dist.min() > 0.0, f"an agent touched the obstacle (clearance {dist.min():.3f})"
    progress = np.einsum("ni,ni->n", poses[-1, :, :2], heading)
    assert np.all(progress > 4.0), "every agent passes the obstacle and continues"
    final_leader = start + 10.0 * heading
    assert np.max(np.linalg.norm(poses[-1, :, :2] - final_leader, axis=1)) < 0.05, "and rejoins its desired point"


def test_centralized_reference_finds_the_known_optimum() -> None:
    """Goal-distance plus scaling: the arc that ends exactly at the goal, and γ = γ_desired, is the optimum."""
    n, T = 4, 3.0
    theta_star = np.array([0.0, 1.25, 0.6, 0.35])
    leader0 = np.array([1.0, -2.0, 0.4])
    goal = leader_pose(leader0[:2], leader0[2], theta_star[2], theta_star[3], T)[:2]
    rng = np.random.default_rng(0)
    tau = rng.uniform(-1, 1, (n, 2))
    x0 = np.c_[desired_points(tau, leader0[:2], leader0[2], 0.0, 1.0), np.full(n, leader0[2])]
    cost = CostParams(0.0, 1.0, 0.0, 0.0, 1.0, 1.25, 60, 0.05)
    free = np.array([False, True, True, True])
    problem = RolloutProblem(x0, np.tile(leader0, (n, 1)), tau, limits_array(0.1, 1.5, 2.0, 5.0, n), goal,
                             cost=cost, free=free)  # fmt: skip
    bounds = np.array([[-np.pi, np.pi], [0.3, 2.0], [0.0, 1.5], [-1.0, 1.0]])
    res = solve_centralized(problem, [0.0, 1.0, 0.3, 0.0], bounds)
    np.testing.assert_allclose(res.theta, theta_star, atol=1e-6)
    assert res.cost == pytest.approx(0.0, abs=1e-12)
    c, g = team_cost(problem, theta_star)
    assert c == pytest.approx(0.0, abs=1e-20)
    np.testing.assert_allclose(g, 0.0, atol=1e-9)
