"""The centralized trajectory-MPC baseline (benchmarks/trajectory_mpc.py).

The NLP's formulation is one function, `nlp_terms`, that CasADi builds its symbols from; here it is evaluated
in NumPy (no casadi needed): exact plans have zero defects and zero cost, perturbations cost what the formulas
say, the whole NLP is invariant under rigid motions of the scene, RK4 converges at fourth order to the exact
unicycle step. The closed-loop check (IPOPT through paper-line) needs the `bench` extra and is skipped without
casadi.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from formation_mpc.unicycle import step_exact


def _load() -> ModuleType:
    """benchmarks/trajectory_mpc.py by file path (benchmarks/ is not a package on the test path)."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "trajectory_mpc.py"
    spec = importlib.util.spec_from_file_location("trajectory_mpc", path)
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["trajectory_mpc"] = module  # dataclasses look their module up while the class is made
    spec.loader.exec_module(module)
    return module


tm = _load()
OPS = tm.NUMPY_OPS
WTS = tm.Weights(formation=1.0, obstacle=1.0, scale=1.0, goal=1.0, smooth=0.1)
MARGIN, D_COST = 0.15, 0.6


def _straight_plan(lay, tau, leader0, v_l, gamma):
    """A plan of a rigid formation driving straight at v_l behind its leader (exactly feasible, zero cost)."""
    w = np.zeros(lay.size)
    c, s = math.cos(leader0[2]), math.sin(leader0[2])
    for k in range(lay.steps + 1):
        lx = leader0[0] + v_l * k * tm.PLAN_DT * c
        ly = leader0[1] + v_l * k * tm.PLAN_DT * s
        w[lay.leader(k, 0) : lay.leader(k, 0) + 3] = [lx, ly, leader0[2]]
        w[lay.gamma(k)] = gamma
        for i in range(lay.n):
            px = lx + gamma * (c * tau[i, 0] - s * tau[i, 1])
            py = ly + gamma * (s * tau[i, 0] + c * tau[i, 1])
            w[lay.x(i, k, 0) : lay.x(i, k, 0) + 3] = [px, py, leader0[2]]
    for i in range(lay.n):
        for k in range(lay.steps):
            w[lay.u(i, k, 0)] = v_l
    return w


def _params(lay, w, goal, obstacles):
    p = np.zeros(lay.p_size)
    for i in range(lay.n):
        p[lay.p_x0(i, 0) : lay.p_x0(i, 0) + 3] = w[lay.x(i, 0, 0) : lay.x(i, 0, 0) + 3]
    p[lay.p_leader0(0) : lay.p_leader0(0) + 3] = w[lay.leader(0, 0) : lay.leader(0, 0) + 3]
    p[lay.p_goal(0) : lay.p_goal(0) + 2] = goal
    positions = np.array([w[lay.x(i, 0, 0) : lay.x(i, 0, 0) + 2] for i in range(lay.n)])
    p[lay.p_obs(0, 0, 0) :] = tm.nearest_obstacles(positions, np.asarray(obstacles).reshape(-1, 3), lay.slots).ravel()
    return p


def _terms(w, p, lay, tau, v_l=0.5, gamma_d=1.0):
    obj, eq, ineq = tm.nlp_terms(w, p, lay, tau, v_l, gamma_d, MARGIN, D_COST, WTS, OPS)
    return float(obj), np.array(eq, dtype=float), np.array(ineq, dtype=float)


TAU = np.array([[0.0, -1.0], [0.0, 0.0], [0.0, 1.0]])
LEADER0 = np.array([1.0, -2.0, 0.3])


def _goal_ahead(distance=100.0):
    return LEADER0[:2] + distance * np.array([math.cos(LEADER0[2]), math.sin(LEADER0[2])])


def test_rk4_converges_to_the_exact_unicycle_step_at_fourth_order():
    pose = np.array([0.3, -0.2, 0.7])
    v, w = 0.8, 2.5
    errors = []
    for dt in (0.2, 0.1, 0.05):
        x, y, psi = tm.rk4_unicycle(pose[0], pose[1], pose[2], v, w, dt, OPS)
        errors.append(np.linalg.norm(np.array([x, y, psi]) - step_exact(pose, v, w, dt)))
    # local error O(dt^5): halving dt divides it by about 32
    assert 25.0 < errors[0] / errors[1] < 40.0
    assert 25.0 < errors[1] / errors[2] < 40.0


def test_a_rigid_straight_plan_is_feasible_and_costs_nothing():
    lay = tm.Layout(3, steps=8)
    w = _straight_plan(lay, TAU, LEADER0, 0.5, 1.0)
    obj, eq, ineq = _terms(w, _params(lay, w, _goal_ahead(), []), lay, TAU)
    assert eq.shape == (3 * (lay.steps + 1) * (lay.n + 1),)
    assert np.abs(eq).max() < 1e-12  # RK4 is exact on straight lines
    assert abs(obj) < 1e-12  # on the desired points, γ = γ_desired, heading at the goal, constant inputs
    assert ineq.shape == (lay.n * lay.steps * lay.slots,)
    assert ineq.min() > 1e6  # empty obstacle slots are far away


def test_each_cost_term_adds_what_its_formula_says():
    lay = tm.Layout(3, steps=8)
    w = _straight_plan(lay, TAU, LEADER0, 0.5, 1.0)
    p = _params(lay, w, _goal_ahead(), [])
    # a robot displaced by d at one step: formation ½ d²
    moved = w.copy()
    moved[lay.x(2, 4, 0)] += 0.3
    moved[lay.x(2, 4, 1)] -= 0.4
    assert _terms(moved, p, lay, TAU)[0] == pytest.approx(0.5 * 0.25, rel=1e-12)
    # γ off by δ at one step k ≥ 1: scale ½ δ² plus every robot off its point by |δ τ_i| there
    scaled = w.copy()
    scaled[lay.gamma(3)] += 0.2
    expected = 0.5 * 0.04 + 0.5 * sum(0.04 * float(t @ t) for t in TAU)
    assert _terms(scaled, p, lay, TAU)[0] == pytest.approx(expected, rel=1e-12)
    # one input changed by δ inside the horizon: smoothness 2 ρ_du δ² (the differences before and after)
    jerk = w.copy()
    jerk[lay.u(1, 3, 1)] += 0.5
    assert _terms(jerk, p, lay, TAU)[0] == pytest.approx(2 * WTS.smooth * 0.25, rel=1e-12)
    # the goal 90° to the left of the leader's heading: heading cost 1 at every step k = 1..H
    left = LEADER0[2] + math.pi / 2
    p_left = p.copy()
    p_left[lay.p_goal(0) : lay.p_goal(0) + 2] = LEADER0[:2] + 1e6 * np.array([math.cos(left), math.sin(left)])
    assert _terms(w, p_left, lay, TAU)[0] == pytest.approx(lay.steps, rel=1e-5)


def test_proximity_is_our_squared_hinge():
    r = 0.5
    for c, expected in ((2.0, 0.0), (D_COST, 0.0), (D_COST / 2, 0.125), (0.0, 0.5)):
        px = r + MARGIN + c
        assert tm.proximity(px, 0.0, 0.0, 0.0, r, MARGIN, D_COST, OPS) == pytest.approx(expected, abs=1e-9)


def test_obstacle_slots_cost_and_constrain():
    lay = tm.Layout(3, steps=8)
    w = _straight_plan(lay, TAU, LEADER0, 0.5, 1.0)
    # an obstacle beside robot 0's track (offset [0, -1]: 1 m right of the leader's line), 0.2 m from its
    # inflated surface at the closest, 0.5 m ahead (the robots drive 0.8 m in the horizon)
    c, s = math.cos(LEADER0[2]), math.sin(LEADER0[2])
    r = 0.3
    side = 1.0 + r + MARGIN + 0.2
    obs = [LEADER0[0] + 0.5 * c + side * s, LEADER0[1] + 0.5 * s - side * c, r]
    obj, _, ineq = _terms(w, _params(lay, w, _goal_ahead(), obs), lay, TAU)
    # the same sum by hand, over the robots' positions at k = 1..H
    expected = 0.0
    least = math.inf
    for i in range(lay.n):
        for k in range(1, lay.steps + 1):
            px, py = w[lay.x(i, k, 0)], w[lay.x(i, k, 1)]
            dist = math.hypot(px - obs[0], py - obs[1])
            expected += 0.5 * max(0.0, 1.0 - (dist - r - MARGIN) / D_COST) ** 2
            least = min(least, dist**2 - (r + MARGIN) ** 2)
    assert expected > 0.1
    assert obj == pytest.approx(expected, rel=1e-9)
    assert ineq.min() == pytest.approx(least, rel=1e-9)


def test_the_nlp_is_invariant_under_rigid_motions_of_the_scene():
    rng = np.random.default_rng(3)
    lay = tm.Layout(3, steps=6)
    w = _straight_plan(lay, TAU, LEADER0, 0.5, 1.0) + rng.normal(0.0, 0.1, lay.size)
    obstacles = np.array([[3.0, -1.0, 0.4], [2.0, 0.5, 0.3]])
    goal = np.array([8.0, 1.0])
    p = _params(lay, w, goal, obstacles)
    a, shift = 1.1, np.array([-4.0, 2.5])
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])

    def move(v, heading=True):
        out = v.copy()
        out[:2] = rot @ v[:2] + shift
        if heading:
            out[2] = v[2] + a
        return out

    w2, p2 = w.copy(), p.copy()
    for i in range(lay.n):
        for k in range(lay.steps + 1):
            j = lay.x(i, k, 0)
            w2[j : j + 3] = move(w[j : j + 3])
        j = lay.p_x0(i, 0)
        p2[j : j + 3] = move(p[j : j + 3])
        for s in range(lay.slots):
            j = lay.p_obs(i, s, 0)
            p2[j : j + 3] = move(p[j : j + 3], heading=False)
    for k in range(lay.steps + 1):
        j = lay.leader(k, 0)
        w2[j : j + 3] = move(w[j : j + 3])
    j = lay.p_leader0(0)
    p2[j : j + 3] = move(p[j : j + 3])
    p2[lay.p_goal(0) : lay.p_goal(0) + 2] = rot @ goal + shift
    obj, eq, ineq = _terms(w, p, lay, TAU)
    obj2, eq2, ineq2 = _terms(w2, p2, lay, TAU)
    assert obj2 == pytest.approx(obj, rel=1e-10)
    np.testing.assert_allclose(ineq2, ineq, rtol=1e-10, atol=1e-10)
    # defects rotate with the scene: same norms per (x, y) pair, same heading defects
    d = eq.reshape(-1, 3)
    d2 = eq2.reshape(-1, 3)
    np.testing.assert_allclose(np.hypot(d2[:, 0], d2[:, 1]), np.hypot(d[:, 0], d[:, 1]), atol=1e-10)
    np.testing.assert_allclose(d2[:, 2], d[:, 2], atol=1e-10)
    assert np.abs(eq).max() > 1e-3  # the noisy plan has real defects, so the comparison means something


def test_warm_start_is_the_plan_advanced_by_the_shift():
    lay = tm.Layout(2, steps=5)
    w = np.arange(lay.size, dtype=float)
    out = tm.shift_plan(w, lay, 2)
    for i in range(lay.n):
        for k in range(lay.steps + 1):
            kk = min(k + 2, lay.steps)
            assert (
                out[lay.x(i, k, 0) : lay.x(i, k, 0) + 3].tolist() == w[lay.x(i, kk, 0) : lay.x(i, kk, 0) + 3].tolist()
            )
        for k in range(lay.steps):
            kk = min(k + 2, lay.steps - 1)
            assert (
                out[lay.u(i, k, 0) : lay.u(i, k, 0) + 2].tolist() == w[lay.u(i, kk, 0) : lay.u(i, kk, 0) + 2].tolist()
            )
    assert out[lay.leader(0, 0)] == w[lay.leader(2, 0)]
    assert out[lay.omega_l(lay.steps - 1)] == w[lay.omega_l(lay.steps - 1)]
    assert out[lay.gamma(0)] == w[lay.gamma(2)]
    assert out[lay.gamma(lay.steps)] == w[lay.gamma(lay.steps)]


def test_nearest_obstacles_by_surface_distance_with_far_empty_slots():
    obstacles = np.array([[3.0, 0.0, 0.1], [4.0, 0.0, 2.0], [-1.5, 0.0, 0.2]])
    slots = tm.nearest_obstacles(np.array([[0.0, 0.0]]), obstacles, 5)
    # surface distances 2.9, 2.0, 1.3 -> order 2, 1, 0; then two empty slots
    np.testing.assert_array_equal(slots[0, :3], obstacles[[2, 1, 0]])
    assert np.all(slots[0, 3:, :2] > 1e3)


@pytest.mark.slow
def test_ipopt_baseline_moves_the_team_through_paper_line():
    pytest.importorskip("casadi")  # in the test extra; a plain install without it skips only this
    from formation_mpc.scenario import load_scenario
    from formation_mpc.setup import TeamSetup

    setup = TeamSetup.from_scenario(load_scenario("paper-line"))
    result = tm.TrajectoryMPC(setup).run()
    assert result["reached"]
    assert result["waypoint_index"] == len(setup.waypoints) - 1
    assert result["min_clearance"] > 0.0  # no robot centre inside an obstacle
    assert np.all(np.isfinite(result["poses"]))


def test_casadi_builds_the_same_nlp_that_numpy_evaluates():
    ca = pytest.importorskip("casadi")  # in the test extra; the NumPy tests above check the formulation itself
    lay = tm.Layout(2, steps=4)
    tau = TAU[:2]
    rng = np.random.default_rng(5)
    w = _straight_plan(lay, tau, LEADER0, 0.5, 1.0) + rng.normal(0.0, 0.2, lay.size)
    p = _params(lay, w, np.array([5.0, 3.0]), [[2.0, -1.5, 0.4]])
    ws, ps = ca.SX.sym("w", lay.size), ca.SX.sym("p", lay.p_size)
    obj, eq, ineq = tm.nlp_terms(
        ws, ps, lay, tau, 0.5, 1.0, MARGIN, D_COST, WTS, tm.Ops(ca.cos, ca.sin, ca.sqrt, ca.fmax)
    )
    f = ca.Function("f", [ws, ps], [obj, ca.vertcat(*eq, *ineq)])
    obj_ca, g_ca = f(w, p)
    obj_np, eq_np, ineq_np = _terms(w, p, lay, tau)
    assert float(obj_ca) == pytest.approx(obj_np, rel=1e-12)
    np.testing.assert_allclose(np.asarray(g_ca).ravel(), np.r_[eq_np, ineq_np], rtol=1e-12, atol=1e-12)
