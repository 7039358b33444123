"""Large teams: k-d tree obstacle culling, speed-feasible parameter limits, per-cycle trust regions."""

from __future__ import annotations

import numpy as np
import pytest

from formation_mpc.consensus import PIGains, pi_step_batch
from formation_mpc.follower import limits_array
from formation_mpc.formation import grid
from formation_mpc.leader import desired_motion_batch
from formation_mpc.mpc import MPCSettings, TeamMPC
from formation_mpc.obstacles import FieldParams, reachable
from formation_mpc.rollout import CostParams
from formation_mpc.scenario import load_scenario
from formation_mpc.setup import TeamSetup, speed_feasible_limits
from formation_mpc.sim import simulate

#: the tracking rule's settings (the scenario defaults; the fixed and jacobi rules do not read them)
TRACKING = {"tracking_damping": 0.3, "curvature_floor": 10.0, "step_max": (0.2, 0.2, 0.2, 0.1), "overshoot_shrink": 0.5}

FIELD = FieldParams()
GAINS = PIGains(k_G=1.0, k_P=2.5, k_I=1.5, step=0.05, step_rule="fixed", damping=0.5, **TRACKING)


def test_kd_tree_culling_equals_brute_force() -> None:
    rng = np.random.default_rng(0)
    for n, m in [(1, 1), (50, 7), (400, 300)]:
        pos = rng.uniform(-20, 20, (n, 2))
        obs = np.c_[rng.uniform(-25, 25, (m, 2)), rng.uniform(0.2, 1.0, m)]
        reach = rng.uniform(0.5, 6.0, n)
        active, count = reachable(pos, reach, obs, FIELD)
        band = max(FIELD.d_inf, FIELD.d_cost) + FIELD.margin
        dist = np.linalg.norm(pos[:, None] - obs[None, :, :2], axis=-1)
        near = dist <= reach[:, None] + obs[None, :, 2] + band
        np.testing.assert_array_equal(count, near.sum(axis=1))
        for i in range(n):
            np.testing.assert_array_equal(active[i, : count[i]], np.flatnonzero(near[i]))
            assert np.all(active[i, count[i] :] == -1)


def test_speed_feasible_limits_keep_every_desired_eps_point_within_v_max() -> None:
    n = 400
    tau = grid(n, 0.5)
    lim = limits_array(0.1, 1.5, np.linspace(0.9, 1.2, n), 4.0, n)
    bounds = np.array([[-0.5, 0.5], [0.5, 1.2], [0.0, 1.0], [-1.0, 1.0]])
    out, rate = speed_feasible_limits(tau, lim, bounds, 0.4, v_l_max=0.5)
    w = out[3, 1]
    r = np.linalg.norm(tau, axis=1)
    assert w == np.min(0.5 * (lim[:, 2] - 0.5) / (1.2 * r + 0.1)), "closed form of the turn-rate bound"
    assert w < 1.0
    rng = np.random.default_rng(1)
    for _ in range(50):  # random parameters inside the tightened bounds: every ε-point within its v_max
        Psi, gamma, om = rng.uniform(*out[0]), rng.uniform(*out[1]), rng.uniform(*out[3])
        _, _, v_fd = desired_motion_batch(tau, [0.0, 0.0], rng.uniform(-3, 3), Psi, gamma, 0.5, om)
        assert np.all(v_fd + lim[:, 0] * abs(om) <= 0.5 + 0.5 * (lim[:, 2] - 0.5) + 1e-12)
    # a change of Ψ or γ by the rate limit moves no desired point by more than a quarter of its spare speed × δ
    shift_psi = 1.2 * r * rate[0]
    shift_gamma = r * rate[1]
    assert np.all(shift_psi <= 0.25 * (lim[:, 2] - 0.5) * 0.4 + 1e-12)
    assert np.all(shift_gamma <= 0.25 * (lim[:, 2] - 0.5) * 0.4 + 1e-12)
    assert np.all(np.isinf(rate[2:]))


def test_trust_region_bounds_and_per_agent_projection() -> None:
    settings = MPCSettings(
        CostParams(), FIELD, np.array([True, True, False, True]), np.array([[-1.0, 1.0], [0.5, 2.0], [0, 1], [-1, 1]]),
        1.0, GAINS, 40, 25, "average", 1.0, 0.4, np.zeros(4), True, rate_limit=np.array([0.01, 0.02, np.inf, np.inf]),
    )  # fmt: skip
    team = TeamMPC(settings, [0.995, 1.0, 0.5, 0.0], [0.0, 0.0, 0.0], 3)
    b = team.cycle_bounds()
    assert b.shape == (3, 4, 2)
    np.testing.assert_allclose(b[0, 0], [0.985, 1.0])  # clipped by the box's hi = 1
    np.testing.assert_allclose(b[0, 1], [0.98, 1.02])
    np.testing.assert_array_equal(b[0, 3], [-1.0, 1.0])
    rng = np.random.default_rng(2)
    theta = np.tile([0.995, 1.0, 0.5, 0.0], (3, 1))
    grad = rng.normal(scale=50, size=(3, 4))
    nbr = np.array([[1, -1], [0, 2], [1, -1]])
    deg = np.array([1, 2, 1])
    gains = GAINS
    t1, _ = pi_step_batch(theta, np.zeros((3, 4)), grad, nbr, deg, nbr >= 0, gains, settings.free, b)
    for i in range(3):  # each row on its local team (itself, then its neighbours) with its own box
        js = nbr[i, : deg[i]]
        lnbr = np.full((deg[i] + 1, max(deg[i], 1)), -1)
        lnbr[0, : deg[i]] = np.arange(1, deg[i] + 1)
        ldeg = np.r_[deg[i], np.zeros(deg[i], dtype=np.int64)]
        th = np.concatenate([theta[i : i + 1], theta[js]])
        g = np.concatenate([grad[i : i + 1], np.zeros((deg[i], 4))])
        one, _ = pi_step_batch(th, np.zeros_like(th), g, lnbr, ldeg, lnbr >= 0, gains, settings.free, b[i])
        np.testing.assert_array_equal(t1[i], one[0])
        assert np.all(t1[i] >= b[i, :, 0] - 1e-15)
        assert np.all(t1[i] <= b[i, :, 1] + 1e-15)


def test_scale_demo_scenario_runs_a_few_cycles_for_a_thousand_robots() -> None:
    scn = load_scenario("scale-demo", ["world.duration=0.8"])
    setup = TeamSetup.from_scenario(scn)
    assert setup.n_agents == 1000
    assert setup.log_every == 10
    r = simulate(setup)
    assert r.poses.shape == (9, 1000, 3)  # 80 plant steps logged every 10th, plus the final pose
    assert np.all(np.isfinite(r.poses))
    assert r.min_separation.min() > 0.3, "the grid keeps its 0.5 m spacing while moving off"
    # every switch stays inside the speed-feasible turn-rate bound
    assert np.all(np.abs(r.theta[:, :, 3]) <= setup.mpc.bounds[3, 1] + 1e-15)


def test_obstacles_too_close_to_pass_between_are_rejected_with_the_fix() -> None:
    from formation_mpc.scenario import ScenarioError

    with pytest.raises(ScenarioError) as err:
        load_scenario("paper-line", ["obstacles[1].center=[4.0,0.7]"])
    msg = str(err.value)
    assert "obstacles[0] and obstacles[1]" in msg
    assert "2 × field.margin = 0.3 m" in msg
    assert "replace them by one obstacle" in msg
    assert "\n" not in msg
    # 0.31 m apart is passable and accepted
    load_scenario("paper-line", ["obstacles[1].center=[4.0,0.49]", "obstacles[1].radius=0.5"])
