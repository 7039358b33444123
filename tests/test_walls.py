"""Arena walls (`world.bounds`): obstacles of the avoidance field and the proximity cost whose surface is a line.
The field keeps a robot driven at a wall inside, the cost sees the wall with an exact gradient, both backends agree,
and no robot of a built-in with bounds leaves them."""

from __future__ import annotations

import numpy as np
import pytest

from _gradcheck import assert_gradient_matches_central_differences
from formation_mpc import backend, simulate
from formation_mpc.follower import limits_array
from formation_mpc.formation import desired_points
from formation_mpc.obstacles import FieldParams, reachable
from formation_mpc.plant import plant_step
from formation_mpc.rollout import CostParams, RolloutProblem
from formation_mpc.scenario import ScenarioError, load_scenario

BOX = (-2.0, 2.0, -1.5, 1.5)
WALLS = FieldParams(xmin=BOX[0], xmax=BOX[1], ymin=BOX[2], ymax=BOX[3])


def _near_walls(n: int, seed: int, field: FieldParams = WALLS) -> tuple[RolloutProblem, np.ndarray]:
    """n agents in the box whose leader drives them at a wall (or a corner) within the horizon."""
    rng = np.random.default_rng(seed)
    tau = rng.uniform(-0.5, 0.5, (n, 2))
    leader0 = np.c_[rng.uniform(-1.2, 1.2, n), rng.uniform(-0.9, 0.9, n), rng.uniform(-np.pi, np.pi, n)]
    theta = np.c_[rng.uniform(-1, 1, n), rng.uniform(0.5, 1.5, n), rng.uniform(0.3, 0.8, n), rng.uniform(-0.3, 0.3, n)]
    q_fd = desired_points(tau, leader0[:, :2], leader0[:, 2], theta[:, 0], theta[:, 1])
    x0 = np.c_[np.clip(q_fd + rng.normal(scale=0.2, size=(n, 2)), -1.4, 1.4), leader0[:, 2]]
    limits = limits_array(0.1, rng.uniform(0.8, 2.0, n), 1.0, 4.0, n)
    cost = CostParams(1.0, 1.0, 1.0, 1.0, 0.2, 1.0, 40, 0.05)
    goal = rng.uniform(-1.0, 1.0, (n, 2))
    return RolloutProblem(x0, leader0, tau, limits, goal, np.zeros((0, 3)), field, cost), theta


def test_walls_change_the_cost_and_both_backends_agree() -> None:
    problem, theta = _near_walls(24, seed=1)
    free, _ = _near_walls(24, seed=1, field=FieldParams())
    with backend.use("numba"):
        j_ref, g_ref = problem.evaluate(theta)
        j_free, _ = free.evaluate(theta)
    with backend.use("numpy"):
        j, g = problem.evaluate(theta)
    np.testing.assert_allclose(j, j_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-9)
    assert np.sum(j_ref > j_free + 1e-6) >= 12, "most agents must meet a wall within the horizon"
    s = np.linspace(0.0, 0.4, 24)
    args = (problem.x0, problem.leader0, theta, s, 0.05, problem.tau, problem.limits, problem.obstacles,
            problem.active, problem.count, problem.field)  # fmt: skip
    with backend.use("numba"):
        p_ref, u_ref = plant_step(*args)
    with backend.use("numpy"):
        p, u = plant_step(*args)
    np.testing.assert_allclose(p, p_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-12)


def test_far_walls_change_nothing() -> None:
    problem, theta = _near_walls(16, seed=2, field=FieldParams())
    far, _ = _near_walls(16, seed=2, field=FieldParams(xmin=-100.0, xmax=100.0, ymin=-100.0, ymax=100.0))
    j0, g0 = problem.evaluate(theta)
    j1, g1 = far.evaluate(theta)
    np.testing.assert_array_equal(j0, j1)
    np.testing.assert_array_equal(g0, g1)


def test_gradient_near_walls_matches_central_differences() -> None:
    assert_gradient_matches_central_differences(*_near_walls(32, seed=3))


def _drive_out(heading: float, field: FieldParams) -> np.ndarray:
    """Positions (T, 5, 2) of a line of 5 whose leader drives straight out of the box for 15 s (9 m)."""
    n = 5
    tau = np.c_[np.zeros(n), np.linspace(-0.4, 0.4, n)]
    leader0 = np.tile([0.0, 0.0, heading], (n, 1))
    theta = np.tile([0.0, 1.0, 0.6, 0.0], (n, 1))
    poses = np.c_[desired_points(tau, [0.0, 0.0], heading, 0.0, 1.0), np.full(n, heading)]
    limits = limits_array(0.1, 1.5, 1.0, 4.0, n)
    active, count = reachable(poses[:, :2], np.full(n, 1e9), np.zeros((0, 3)), field)
    dt = 0.01
    track = [poses]
    for k in range(1500):
        poses, _ = plant_step(poses, leader0, theta, np.full(n, k * dt), dt, tau, limits, np.zeros((0, 3)), active,
                              count, field)  # fmt: skip
        track.append(poses)
    return np.array(track)[:, :, :2]


def _inside(xy: np.ndarray) -> bool:
    return bool(
        np.all((xy[..., 0] >= BOX[0]) & (xy[..., 0] <= BOX[1]) & (xy[..., 1] >= BOX[2]) & (xy[..., 1] <= BOX[3]))
    )


@pytest.mark.parametrize("heading", [0.0, 0.5, np.pi / 2, 2.6, -2.0, -np.pi / 4])
def test_a_robot_driven_at_a_wall_stays_inside(heading: float) -> None:
    """The leader drives straight out of the box, through a wall or a corner: the followers stay in (held in
    front of the wall, sliding along it), where without the walls they leave."""
    assert _inside(_drive_out(heading, WALLS))
    assert not _inside(_drive_out(heading, FieldParams()))


def test_robotarium_line_stays_in_the_arena() -> None:
    scn = load_scenario("robotarium-line")
    assert scn.field_params().has_walls
    result = simulate(scn)
    xmin, xmax, ymin, ymax = scn.world.bounds
    xy = result.poses[..., :2]
    assert result.reached
    assert xy[..., 0].min() >= xmin
    assert xy[..., 0].max() <= xmax
    assert xy[..., 1].min() >= ymin
    assert xy[..., 1].max() <= ymax


def test_walls_need_a_margin_of_at_least_eps() -> None:
    with pytest.raises(ScenarioError, match=r"field\.margin = 0\.03: must be >= agents\.limits\.eps = 0\.05"):
        load_scenario("robotarium-line", ["field.margin=0.03"])
    assert load_scenario("paper-line", ["field.margin=0.03"]).field.margin == 0.03  # no walls: any margin
