"""PI distributed optimization reaches the centralized optimum; consensus updates are per-agent functions."""

from __future__ import annotations

import numpy as np
import pytest

from formation_mpc.centralized import solve_centralized
from formation_mpc.consensus import (
    PIGains,
    angle_spread,
    average_batch,
    flood_batch,
    jacobi_steps,
    leader_consensus_batch,
    pi_step_batch,
)
from formation_mpc.follower import limits_array
from formation_mpc.graph import GraphSpec, build_graph, graph_from_edges, is_connected, round_mask, union_connected
from formation_mpc.rollout import CostParams, RolloutProblem, bound_gradient

#: the tracking rule's settings (the scenario defaults; the fixed and jacobi rules do not read them)
TRACKING = {"tracking_damping": 0.3, "curvature_floor": 10.0, "step_max": (0.2, 0.2, 0.2, 0.1), "overshoot_shrink": 0.5}

BOUNDS = np.array([[-np.pi, np.pi], [0.3, 2.0], [0.0, 1.0], [-1.0, 1.0]])
FREE = np.array([True, True, False, True])
GAINS = PIGains(k_G=1.0, k_P=2.5, k_I=1.5, step=0.1, step_rule="fixed", damping=0.5, **TRACKING)
#: the paper's PI dynamics with per-agent, per-component steps from curvature and degree
JACOBI = PIGains(k_G=1.0, k_P=2.5, k_I=1.5, step=0.01, step_rule="jacobi", damping=0.5, **TRACKING)
RULES = pytest.mark.parametrize("gains", [GAINS, JACOBI], ids=["fixed", "jacobi"])


def _static_problem(n: int = 6, seed: int = 0) -> RolloutProblem:
    """Agents off their desired points with different offsets: each J_i has its own optimum, the team one more."""
    rng = np.random.default_rng(seed)
    tau = np.c_[np.zeros(n), (np.arange(n) - (n - 1) / 2) * 0.5]
    x0 = np.c_[tau + rng.normal(scale=0.4, size=(n, 2)), rng.normal(scale=0.4, size=n)]
    obstacles = np.array([[2.0, 0.6, 0.4]])
    # a short horizon and slow tracking keep the formation term sensitive to Ψ: a well-conditioned test problem
    cost = CostParams(1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 20, 0.05)
    return RolloutProblem(x0, [0.0, 0.0, 0.0], tau, limits_array(0.1, 0.3, 1.0, 4.0, n), [6.0, 2.0], obstacles,
                          cost=cost, free=FREE)  # fmt: skip


def _run_pi(problem, graphs, rounds, theta0, *, clip=1e3, joins=None, gains=GAINS):
    """Rounds of PI on graphs[r % len]; joins: {round: agent} agents absent (and z=0) before that round."""
    n = problem.n_agents
    theta = np.tile(np.asarray(theta0, dtype=float), (n, 1))
    z = np.zeros((n, 4))
    alive = np.ones(n, dtype=bool)
    joins = joins or {}
    for i in joins.values():
        alive[i] = False
    for r in range(rounds):
        for at, i in joins.items():
            if r == at:
                alive[i] = True
                theta[i] = theta[alive].mean(axis=0) + 0.3 * FREE  # joins with a different opinion, zero integral
                z[i] = 0.0
        g = graphs[(r // 5) % len(graphs)]
        if not alive.all():
            keep = alive[g.nbr] & (g.nbr >= 0)
            nbr = np.where(keep, g.nbr, -1)
            order = np.argsort(~keep, axis=1, kind="stable")
            nbr = np.take_along_axis(nbr, order, axis=1)
            deg = np.where(alive, keep.sum(axis=1), 0)
            g = graph_from_edges(n, [(i, j) for i in range(n) for j in nbr[i, : deg[i]] if i < j], alive=alive)
        _, grad = problem.evaluate(theta)
        grad = bound_gradient(grad, clip)
        # the jacobi rule sizes its steps once per "cycle" (here: each graph period of 5 rounds)
        if gains.step_rule == "jacobi" and r % 5 == 0:
            steps = jacobi_steps(problem.curvature(theta), g.deg, gains)
        elif gains.step_rule == "fixed":
            steps = None
        new_theta, new_z = pi_step_batch(theta, z, grad, g.nbr, g.deg, g.nbr >= 0, gains, FREE, BOUNDS, steps)
        theta = np.where(alive[:, None], new_theta, theta)
        z = np.where(alive[:, None], new_z, z)
        assert np.allclose(z[alive].sum(axis=0), 0.0, atol=1e-9), "the node-stored integrals always sum to zero"
    return theta


def _path(n, edges_extra=()):
    return graph_from_edges(n, [(i, i + 1) for i in range(n - 1)] + list(edges_extra))


@pytest.fixture(scope="module")
def optimum():
    problem = _static_problem()
    res = solve_centralized(problem, [0.0, 1.0, 0.5, 0.0], BOUNDS)
    assert res.success
    assert res.grad_norm < 1e-7
    return problem, res.theta


@RULES
def test_distributed_reaches_centralized_optimum_on_connected_graph(optimum, gains) -> None:
    problem, theta_star = optimum
    theta = _run_pi(problem, [_path(problem.n_agents)], 1500, [0.0, 1.0, 0.5, 0.0], gains=gains)
    np.testing.assert_allclose(theta, np.tile(theta_star, (problem.n_agents, 1)), atol=1e-6)


@RULES
def test_distributed_reaches_optimum_on_switching_graph(optimum, gains) -> None:
    problem, theta_star = optimum
    n = problem.n_agents
    ring_a = _path(n)
    star = graph_from_edges(n, [(0, j) for j in range(1, n)])
    theta = _run_pi(problem, [ring_a, star], 1500, [0.0, 1.0, 0.5, 0.0], gains=gains)
    np.testing.assert_allclose(theta, np.tile(theta_star, (n, 1)), atol=1e-6)


def test_distributed_reaches_optimum_on_only_jointly_connected_graphs(optimum) -> None:
    gains = GAINS  # the fixed rule; the jacobi rule's fixed point on jointly connected graphs is not claimed
    problem, theta_star = optimum
    n = problem.n_agents
    evens = graph_from_edges(n, [(i, i + 1) for i in range(0, n - 1, 2)])
    odds = graph_from_edges(n, [(i, i + 1) for i in range(1, n - 1, 2)])
    assert not is_connected(evens)
    assert not is_connected(odds)
    assert union_connected([evens, odds])
    theta = _run_pi(problem, [evens, odds], 4000, [0.0, 1.0, 0.5, 0.0], gains=gains)
    np.testing.assert_allclose(theta, np.tile(theta_star, (n, 1)), atol=1e-6)


@RULES
def test_joining_agent_does_not_bias_the_result(optimum, gains) -> None:
    problem, theta_star = optimum
    n = problem.n_agents
    theta = _run_pi(problem, [_path(n)], 2000, [0.0, 1.0, 0.5, 0.0], joins={300: n - 1}, gains=gains)
    np.testing.assert_allclose(theta, np.tile(theta_star, (n, 1)), atol=1e-6)


def test_bounded_gradient_still_reaches_optimum_when_agents_gradients_are_within_bound(optimum) -> None:
    problem, theta_star = optimum
    _, g_star = problem.evaluate(theta_star)
    clip = 1.5 * np.linalg.norm(g_star, axis=1).max()
    theta = _run_pi(problem, [_path(problem.n_agents)], 1500, [0.0, 1.0, 0.5, 0.0], clip=clip)
    np.testing.assert_allclose(theta, np.tile(theta_star, (problem.n_agents, 1)), atol=1e-6)


def _local(values: np.ndarray, i: int, js: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Agent i's local team: its row, then the neighbours js (ascending); (values, nbr, deg) of that star."""
    k = js.size
    nbr = np.full((k + 1, max(k, 1)), -1, dtype=np.int64)
    nbr[0, :k] = np.arange(1, k + 1)
    deg = np.zeros(k + 1, dtype=np.int64)
    deg[0] = k
    return np.concatenate([values[i : i + 1], values[js]]), nbr, deg


def test_each_agents_update_on_its_local_team_equals_its_row_of_the_team_update() -> None:
    """What a robot computes alone (the same batched function on itself and the neighbours it heard) is its row of
    the team's update, bit for bit: PI step, leader consensus, averaging and flooding."""
    rng = np.random.default_rng(4)
    n = 12
    g = build_graph(GraphSpec("range", range=1.5, drop_probability=0.3), rng.uniform(0, 4, (n, 2)))
    heard = round_mask(g, rng)
    theta = rng.normal(size=(n, 4))
    z = rng.normal(size=(n, 4))
    grad = rng.normal(size=(n, 4))
    poses = np.c_[rng.normal(size=(n, 2)), rng.uniform(-np.pi, np.pi, n)]
    owner = rng.permutation(n)
    bt, bz = pi_step_batch(theta, z, grad, g.nbr, g.deg, heard, GAINS, FREE, BOUNDS)
    bl = leader_consensus_batch(poses, g.nbr, heard, 0.8)
    ba = average_batch(theta, g.nbr, heard)
    bv, bo = flood_batch(poses, owner, g.nbr, heard)
    assert heard.sum() < (g.nbr >= 0).sum(), "some messages were dropped"
    for i in range(n):
        js = g.nbr[i, : g.deg[i]][heard[i, : g.deg[i]]]
        th, nbr, deg = _local(theta, i, js)
        zl = np.concatenate([z[i : i + 1], np.zeros((js.size, 4))])
        gl = np.concatenate([grad[i : i + 1], np.zeros((js.size, 4))])
        t1, z1 = pi_step_batch(th, zl, gl, nbr, deg, nbr >= 0, GAINS, FREE, BOUNDS)
        np.testing.assert_array_equal(bt[i], t1[0])
        np.testing.assert_array_equal(bz[i], z1[0])
        pl = _local(poses, i, js)[0]
        np.testing.assert_array_equal(bl[i], leader_consensus_batch(pl, nbr, nbr >= 0, 0.8)[0])
        np.testing.assert_array_equal(ba[i], average_batch(th, nbr, nbr >= 0)[0])
        v1, o1 = flood_batch(pl, np.concatenate([owner[i : i + 1], owner[js]]), nbr, nbr >= 0)
        np.testing.assert_array_equal(bv[i], v1[0])
        assert bo[i] == o1[0]


def test_leader_consensus_is_wrap_safe_and_agrees() -> None:
    n = 8
    g = _path(n)
    rng = np.random.default_rng(1)
    poses = np.c_[rng.normal(size=(n, 2)), np.pi - 0.05 + rng.uniform(0, 0.1, n)]
    poses[:, 2] = (poses[:, 2] + np.pi) % (2 * np.pi) - np.pi  # headings straddle ±π
    assert angle_spread(poses[:, 2]) < 0.1
    for _ in range(1000):
        poses = leader_consensus_batch(poses, g.nbr, g.nbr >= 0)
    assert angle_spread(poses[:, 2]) < 1e-9
    assert np.ptp(poses[:, :2], axis=0).max() < 1e-9
    heading = np.arctan2(np.sin(poses[0, 2]), np.cos(poses[0, 2]))
    assert abs(abs(heading) - np.pi) < 0.06, "agreement near ±π, not a jump through 0"


def test_pi_projection_keeps_bounds_and_fixed_components() -> None:
    theta = np.array([3.1, 0.31, 0.5, 0.99])
    grad = np.array([-50.0, 50.0, 7.0, -50.0])
    alone = np.full((1, 1), -1)
    t1, z1 = pi_step_batch(theta[None], np.zeros((1, 4)), grad[None], alone, np.zeros(1, dtype=np.int64),
                           alone >= 0, GAINS, FREE, BOUNDS)  # fmt: skip
    t1, z1 = t1[0], z1[0]
    np.testing.assert_allclose(t1[[0, 1, 3]], [np.pi, 0.3, 1.0])
    assert t1[2] == 0.5, "v_l is not free: it stays"
    np.testing.assert_array_equal(z1, 0.0)


def test_flooding_reaches_exact_agreement_within_the_diameter() -> None:
    n = 9
    g = _path(n)  # diameter n − 1
    rng = np.random.default_rng(8)
    values = rng.normal(size=(n, 7))
    owner = np.arange(n)
    for r in range(n - 1):
        heard = g.nbr >= 0
        new_v, new_o = flood_batch(values, owner, g.nbr, heard)
        values, owner = new_v, new_o
        if r < n - 2:
            assert owner.max() > 0, "the farthest agent has not heard agent 0 yet"
    np.testing.assert_array_equal(owner, 0)
    np.testing.assert_array_equal(values, np.tile(values[0], (n, 1)))


def test_secant_curvature_is_the_curvature_met_along_the_step_and_ignores_short_steps() -> None:
    """On a quadratic J_i = ½ θᵀ H θ the secant of a step is exact: Δθᵀ Δg = Δθᵀ H Δθ. The estimate C grows by
    κ = Δθᵀ H Δθ / Δθᵀ C Δθ where κ > 1 (capped at SECANT_GROWTH_MAX), is kept where κ ≤ 1, and a step shorter
    than SECANT_MIN_STEP of the agent's longest of the cycle leaves it alone (its gradient change is then mostly
    what the leader consensus moved, not curvature)."""
    from formation_mpc.consensus import SECANT_GROWTH_MAX, SECANT_MIN_STEP, secant_curvature

    rng = np.random.default_rng(3)
    h = np.array([[4.0, 40.0, 1.0, 300.0], [0.5, 0.5, 0.5, 0.5], [1e5, 1e5, 1e5, 1e5]])  # diagonal H per agent
    c = np.ones((3, 4))
    d_theta = rng.normal(size=(3, 4))
    d_grad = h * d_theta
    den = (d_theta * c * d_theta).sum(axis=1)
    kappa = (d_theta * h * d_theta).sum(axis=1) / den
    out = secant_curvature(c, d_theta, d_grad, longest=den)
    np.testing.assert_allclose(out[0], c[0] * kappa[0], rtol=1e-14)  # grown by the curvature met
    np.testing.assert_array_equal(out[1], c[1])  # flatter than estimated: kept
    np.testing.assert_allclose(out[2], c[2] * SECANT_GROWTH_MAX, rtol=1e-14)  # capped
    # the same steps, each shorter than the guard's fraction of a longest step: nothing grows
    short = secant_curvature(c, d_theta, d_grad, longest=den / (0.99 * SECANT_MIN_STEP) ** 2)
    np.testing.assert_array_equal(short, c)
    # at exactly the fraction it still counts
    edge = secant_curvature(c, d_theta, d_grad, longest=den / SECANT_MIN_STEP**2)
    np.testing.assert_allclose(edge[0], c[0] * kappa[0], rtol=1e-14)


def test_overshoot_scale_shrinks_after_a_reversed_slope_and_grows_back_to_one() -> None:
    from formation_mpc.consensus import OVERSHOOT_FLOOR, OVERSHOOT_REGROW, OVERSHOOT_REVERSAL, overshoot_scale

    s = np.array([[0.0, 0.1, 0.0, 0.0]] * 4)  # each agent's last step
    before = np.full(4, -1.0)  # slope along it before the step
    # slope after: still descending, reversed by less than the fraction, by more, and the first round (no step)
    grad = np.array([[0.0, -5.0, 0.0, 0.0], [0.0, 4.9, 0.0, 0.0], [0.0, 5.1, 0.0, 0.0], [0.0, 9.0, 0.0, 0.0]])
    scale = np.array([0.25, 0.8, 1.0, 1.0])
    out = overshoot_scale(scale, grad, s, before, 0.5)
    assert OVERSHOOT_REVERSAL == 0.5
    np.testing.assert_allclose(out, [0.25 * OVERSHOOT_REGROW, 1.0, 0.5, 0.5])
    np.testing.assert_allclose(overshoot_scale(np.ones(4), grad, np.zeros((4, 4)), np.zeros(4), 0.5), 1.0)
    np.testing.assert_allclose(overshoot_scale(scale, grad, s, before, 1.0), [0.5, 1.0, 1.0, 1.0])  # off
    # from near the floor: grown as before, shrunk only to the floor
    low = overshoot_scale(np.full(4, 1.5 * OVERSHOOT_FLOOR), grad, s, before, 0.5)
    np.testing.assert_allclose(low, np.array([3.0, 3.0, 1.0, 1.0]) * OVERSHOOT_FLOOR)


def test_tracking_direction_is_the_newton_step_scaled_into_the_box_and_stays_downhill() -> None:
    from formation_mpc.consensus import tracking_direction

    step_max = np.array([0.2, 0.2, 0.2, 0.1])
    q = 1000.0 * np.eye(4)
    q[0, 3] = q[3, 0] = 980.0  # strongly coupled Ψ and ω_l; eigenvalues 20, 1000, 1000, 1980 (above the floor)
    newton = np.array([0.2, 0.0, 0.0, -1.0])
    y = -q @ newton
    wide = np.array([[-9.0, 9.0]] * 4)
    d = tracking_direction(q[None], y[None], np.zeros((1, 4)), wide, np.ones(4, bool), 10.0, step_max)[0]
    np.testing.assert_allclose(d, newton / 10.0, rtol=1e-12, atol=1e-15)  # ω_l at its bound, the rest scaled alike
    assert y @ newton < 0.0
    assert y @ d == pytest.approx((y @ newton) / 10.0, rel=1e-12)
    assert y @ np.clip(newton, -step_max, step_max) > 0.0  # clipped apart, the same step would go uphill
    # within the box: the Newton step itself; a component held at a bound does not move and frees no other
    small = newton / 20.0
    np.testing.assert_allclose(
        tracking_direction(q[None], (-q @ small)[None], np.zeros((1, 4)), wide, np.ones(4, bool), 10.0, step_max)[0],
        small, rtol=1e-12, atol=1e-15)  # fmt: skip
    held = tracking_direction(q[None], y[None], np.array([[0.0, 0.0, 0.0, -9.0]]), wide, np.ones(4, bool), 10.0,
                              step_max)[0]  # fmt: skip
    assert -y[0] / q[0, 0] < -step_max[0]  # alone, Ψ's Newton step is longer than its bound
    np.testing.assert_allclose(held, [-step_max[0], 0.0, 0.0, 0.0], rtol=1e-12)


def test_push_sum_keeps_the_mass_plus_the_shares_in_flight_under_one_sided_loss() -> None:
    from formation_mpc.consensus import push_sent, push_sum_batch

    rng = np.random.default_rng(3)
    g = graph_from_edges(6, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (0, 2), (1, 4)])
    mass = np.c_[rng.normal(size=(6, 4)), np.ones(6)]  # four values and the push-sum weight
    sent, received = np.zeros((6, 5)), np.zeros((6, g.nbr.shape[1], 5))
    total = mass.sum(axis=0)
    for _ in range(60):
        heard = (g.nbr >= 0) & (rng.random(g.nbr.shape) > 0.4)  # each direction lost on its own
        sent = push_sent(mass, sent, g.deg)
        mass, received = push_sum_batch(mass, sent, received, g.nbr, heard, g.deg)
        # in flight: what each neighbour has sent and this agent has not heard yet
        flight = sum(sent[g.nbr[i, k]] - received[i, k] for i in range(6) for k in range(g.deg[i]))
        np.testing.assert_allclose(mass.sum(axis=0) + flight, total, rtol=0, atol=1e-12)
    for _ in range(300):  # every link heard from here on: the shares in flight arrive, the ratios agree
        sent = push_sent(mass, sent, g.deg)
        mass, received = push_sum_batch(mass, sent, received, g.nbr, g.nbr >= 0, g.deg)
    np.testing.assert_allclose(mass.sum(axis=0), total, rtol=0, atol=1e-12)
    np.testing.assert_allclose(mass[:, :4] / mass[:, 4:], np.tile(total[:4] / 6, (6, 1)), rtol=0, atol=1e-9)
