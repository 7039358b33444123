"""The per-cycle problem and the distributed optimizer at the shipped settings: change term, pseudo-Huber
terms, Jacobi steps, tracked Newton steps, the optimality gap, and the paper's headline claim."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from formation_mpc import mpc as mpc_module
from formation_mpc.consensus import PIGains, jacobi_steps
from formation_mpc.follower import limits_array
from formation_mpc.io import summarize
from formation_mpc.mpc import MPCSettings, Negotiation, negotiation_round
from formation_mpc.obstacles import FieldParams
from formation_mpc.optimality import cycle_gap
from formation_mpc.rollout import CostParams, RolloutProblem
from formation_mpc.scenario import load_scenario
from formation_mpc.setup import TeamSetup
from formation_mpc.sim import simulate

#: the tracking rule's settings (the scenario defaults; the fixed and jacobi rules do not read them)
TRACKING = {"tracking_damping": 0.3, "curvature_floor": 10.0, "step_max": (0.2, 0.2, 0.2, 0.1), "overshoot_shrink": 0.5}


def _problem(robust: float, w: np.ndarray, n: int = 8, seed: int = 1) -> tuple[RolloutProblem, np.ndarray]:
    rng = np.random.default_rng(seed)
    tau = rng.uniform(-1.5, 1.5, (n, 2))
    x0 = np.c_[tau + rng.normal(scale=1.2, size=(n, 2)), rng.normal(scale=0.5, size=n)]
    cost = CostParams(1.0, 1.0, 1.0, 1.0, 0.3, 1.0, 40, 0.05, robust)
    obstacles = np.array([[1.5, 0.5, 0.4]])
    theta_ref = np.c_[rng.uniform(-0.5, 0.5, n), rng.uniform(0.7, 1.3, n), np.full(n, 0.5), rng.uniform(-0.3, 0.3, n)]
    problem = RolloutProblem(x0, [0.0, 0.0, 0.0], tau, limits_array(0.1, 1.5, 1.0, 4.0, n), [6.0, 2.0], obstacles,
                             FieldParams(), cost, theta_ref=theta_ref, change_weight=w)  # fmt: skip
    theta = theta_ref + rng.normal(scale=0.2, size=(n, 4))
    return problem, theta


@pytest.mark.parametrize("robust", [0.0, 0.5])
def test_gradient_with_change_term_and_pseudo_huber_matches_central_differences(robust: float) -> None:
    problem, theta = _problem(robust, np.array([10.0, 10.0, 2.0, 20.0]))
    _, g = problem.evaluate(theta)
    fd = np.zeros_like(theta)
    h = 1e-6
    for k in range(4):
        tp, tm = theta.copy(), theta.copy()
        tp[:, k] += h
        tm[:, k] -= h
        fd[:, k] = (problem.evaluate(tp)[0] - problem.evaluate(tm)[0]) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-7)


def test_change_term_is_the_closed_form_and_zero_weights_are_the_papers_problem() -> None:
    w = np.array([10.0, 10.0, 2.0, 20.0])
    with_term, theta = _problem(0.5, w)
    without, _ = _problem(0.5, np.zeros(4))
    j1, g1 = with_term.evaluate(theta)
    j0, g0 = without.evaluate(theta)
    d = theta - with_term.theta_ref
    np.testing.assert_allclose(j1 - j0, 0.5 * (w * d * d).sum(axis=1), rtol=1e-12)
    np.testing.assert_allclose(g1 - g0, w * d, rtol=1e-12, atol=1e-12)


def test_pseudo_huber_is_quadratic_near_the_target_and_linear_far_from_it() -> None:
    # one agent with only the formation term, standing still e metres from its desired point (k_track = 0)
    def j_form(e: float, delta: float) -> float:
        cost = CostParams(0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1, 0.05, delta)
        p = RolloutProblem([e, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0], limits_array(0.1, 0.0, 1.0, 4.0, 1),
                           [5.0, 0.0], cost=cost)  # fmt: skip
        return float(p.evaluate([0.0, 1.0, 0.0, 0.0])[0][0])

    for e in (0.01, 0.3, 3.0, 30.0):
        assert j_form(e, 0.0) == pytest.approx(0.5 * e * e, rel=1e-12)
        assert j_form(e, 0.5) == pytest.approx(0.25 * (np.sqrt(1.0 + e * e / 0.25) - 1.0), rel=1e-12)
    assert j_form(0.01, 0.5) == pytest.approx(0.5 * 0.01**2, rel=1e-3)
    slope = (j_form(30.0, 0.5) - j_form(29.0, 0.5)) / 1.0
    assert slope == pytest.approx(0.5, rel=1e-3)  # bounded by δ


def test_jacobi_steps_follow_curvature_and_degree() -> None:
    gains = PIGains(k_G=1.0, k_P=2.5, k_I=1.5, step=0.01, step_rule="jacobi", damping=0.5, **TRACKING)
    curv = np.array([[2.0, 10.0, 0.0, 200.0], [2.0, 10.0, 0.0, 200.0]])
    steps = jacobi_steps(curv, np.array([0, 4]), gains)
    np.testing.assert_allclose(steps[0], 0.5 / (curv[0] + 2.5 * 1))  # a lone agent counts one neighbour
    np.testing.assert_allclose(steps[1], 0.5 / (curv[1] + 2.5 * 4))
    assert gains.integral_step == pytest.approx(0.3 * 2.5 / (0.5 * 1.5))
    with pytest.raises(ValueError, match="step_rule"):
        PIGains(k_G=1.0, k_P=2.5, k_I=1.5, step=0.01, step_rule="newton", damping=0.5, **TRACKING)


def _frozen_cycle(name: str, cycle: int) -> tuple[mpc_module.TeamMPC, dict]:
    """The team and the optimize() arguments of a built-in run's cycle (everything the rounds see, frozen)."""
    from formation_mpc import controller as controller_module

    caught: dict = {}
    orig = controller_module.FormationController._begin

    def spy(self, t, poses):
        orig(self, t, poses)
        if not caught and self.cycle == cycle:  # the cycle has begun; its rounds have not run
            team, su = self.team, self.setup
            caught.update(team=team, state=(team.theta.copy(), team.z.copy(), team.leader_est.copy()),
                          args=(team.problem.x0.copy(), self.t0, su.tau, su.limits, np.array(self._goal),
                                su.obstacles, self._graph))  # fmt: skip

    setup = TeamSetup.from_scenario(load_scenario(name, [f"world.duration={0.4 * (cycle + 1):g}"]))
    controller_module.FormationController._begin = spy  # type: ignore[method-assign]
    try:
        simulate(setup)
    finally:
        controller_module.FormationController._begin = orig  # type: ignore[method-assign]
    return caught["team"], caught


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "cycle"),
    [("paper-line", 5), ("paper-line", 40), ("paper-line", 80), ("paper-gt", 5), ("paper-gt", 60), ("paper-gt", 110)],
)
def test_production_rounds_iterated_on_a_frozen_cycle_reach_the_centralized_optimum(name: str, cycle: int) -> None:
    team, cap = _frozen_cycle(name, cycle)
    theta, z, _ = cap["state"]
    team.theta = theta.copy()
    team.state.z = z.copy()
    x0, t0, tau, limits, goal, obstacles, graph = cap["args"]
    rng = np.random.default_rng(0)
    t_switch = team.t_switch
    gaps = []
    for k in range(30):  # the same cycle again and again: the leader estimate restarts from the executed arc
        team.t_switch = t_switch
        team.optimize(x0, t0, tau, limits, goal, obstacles, graph, rng)
        assert team.last_problem is not None
        if k in (0, 29):
            gaps.append(cycle_gap(team.last_problem, team.theta, team.cycle_bounds()))
    # measured (tracking rule): one cycle's rounds from the warm start 2e-12 to 1.7e-6 (paper-line 80), 30
    # cycles 3e-16 to 9.5e-8 (paper-line 80; paper-line 5, the line shrinking before gate A where the PI rounds
    # stayed at 7e-2: 1.2e-8)
    assert gaps[0][0] <= 1e-4, gaps[0]
    assert gaps[-1][0] <= 1e-6, gaps[-1]


@pytest.mark.slow
def test_headline_claim_all_ones_beats_leader_only_and_both_reach(builtin_run) -> None:
    # measured (built-ins): line mean 0.0597 → 0.0013 m, max 1.54 → 0.080 m; GT 0.0313 → 0.0047, 0.81 → 0.035
    leader_only = ["mpc.weights.obstacle=0", "mpc.weights.scale=0", "mpc.weights.formation=0"]
    for name in ("paper-line", "paper-gt"):
        lo = summarize(simulate(TeamSetup.from_scenario(load_scenario(name, leader_only))))
        ones = summarize(builtin_run(name))
        assert lo["final_waypoint_reached"]
        assert ones["final_waypoint_reached"]
        assert ones["formation_mean_distance_m"] < lo["formation_mean_distance_m"]
        assert ones["formation_max_distance_m"] < lo["formation_max_distance_m"]


@pytest.mark.slow
def test_centralized_optimizer_reaches_the_last_waypoint_as_well_as_the_distributed_one(builtin_run) -> None:
    # measured: line mean 0.00125 m, max 0.080 m, as the distributed run's to 3 digits; GT mean 0.00468 (0.00468)
    for name in ("paper-line", "paper-gt"):
        scn = load_scenario(name, [])
        central = summarize(simulate(TeamSetup.from_scenario(scn, optimizer="centralized")))
        distributed = summarize(builtin_run(name))
        assert central["final_waypoint_reached"]
        assert central["formation_mean_distance_m"] <= 1.1 * distributed["formation_mean_distance_m"]


@pytest.mark.slow
def test_a_grid_of_200_turns_toward_a_waypoint_45_degrees_off_and_reaches_it() -> None:
    # measured: heading 0.34 rad after 10 s (25 robots: 0.77), reached at 94 s (25 robots: 92 s)
    n = 200
    ov = [f"agents.count={n}", f"formation.count={n}", "formation.shape=grid", "formation.spacing=0.5",
          "waypoints.points=[[20.0,20.0]]", "mpc.speed_feasible=true", "world.duration=120", "world.log_every=10",
          "mpc.free=[Psi,gamma,omega_l]", "leader.v_l=0.3", "graph.range=1.2"]  # fmt: skip
    res = simulate(TeamSetup.from_scenario(load_scenario("open-field", ov)))
    heading_10s = float(res.leader[np.searchsorted(res.cycle_time, 10.0), 0, 2])
    assert heading_10s > 0.2
    assert res.reached


@pytest.mark.slow
def test_check_optimality_fills_the_summary_with_the_gap() -> None:
    setup = dataclasses.replace(
        TeamSetup.from_scenario(load_scenario("paper-line", ["world.duration=8"])), check_optimality=True
    )
    res = simulate(setup)
    assert res.optimality_gap.shape == res.cycle_time.shape
    s = summarize(res)
    assert s["optimality_gap_median"] == pytest.approx(float(np.median(res.optimality_gap)))
    assert s["optimality_gap_max"] == pytest.approx(float(res.optimality_gap.max()))
    # every gap is measured against a local optimum at least as good as the switched θ (up to disagreement)
    assert res.optimality_gap.min() > -1e-3
    # measured per cycle (tracking rule): 0 in the first three, at most 2.9e-5 in cycles 4-13 (the line
    # shrinking before gate A, where the PI rounds of the jacobi rule stayed 1e-2 to 2e-1 off), median 1.4e-9
    assert s["optimality_gap_median"] <= 1e-6, s
    assert res.optimality_gap.max() <= 1e-3, s
    assert res.optimality_gap[15:].max() <= 1e-8  # measured 6.9e-11 (straight on past the gate)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-line", "paper-gt"])
def test_the_switches_are_within_1pct_of_the_team_optimum_in_95pct_of_the_cycles(name: str, builtin_run) -> None:
    # measured: paper-line 100 % of 123 cycles (max gap 5.1e-5), paper-gt 98.4 % of 124 (max 1.8); the paper's PI
    # rounds (step_rule jacobi) 77 % and 71 %
    setup = dataclasses.replace(TeamSetup.from_scenario(load_scenario(name)), check_optimality=True)
    res = simulate(setup)
    s = summarize(res)
    assert s["optimality_gap_within_1pct"] >= 0.95, s
    assert s["optimality_gap_median"] <= 1e-8, s
    ref = builtin_run(name).arrays()  # measuring the gap changes nothing the run does
    for key, value in res.arrays().items():
        if key != "optimality_gap":
            np.testing.assert_array_equal(value, ref[key], err_msg=key)


@pytest.mark.slow
def test_one_sided_drops_move_the_pi_optimum_and_not_the_tracked_one() -> None:
    """The measurement behind graph.drop_model's default: rounds with 30 % of messages lost, on a static problem
    with a known centralized optimum. Symmetric loss keeps Σ_i z_i = 0 (the PI rules); one-sided loss lets the
    integrals drift and moves the agreed θ. The tracking rule's running sums keep Σ_i y_i = Σ_i ∇J_i (plus the
    shares not yet heard) under either."""
    from formation_mpc.centralized import solve_centralized
    from formation_mpc.consensus import pi_step_batch
    from formation_mpc.graph import graph_from_edges, round_mask

    rng0 = np.random.default_rng(7)
    n = 6
    tau = np.c_[np.zeros(n), (np.arange(n) - (n - 1) / 2) * 0.5]
    x0 = np.c_[tau + rng0.normal(scale=0.4, size=(n, 2)), rng0.normal(scale=0.4, size=n)]
    free = np.array([True, True, False, True])
    bounds = np.array([[-np.pi, np.pi], [0.3, 2.0], [0.0, 1.0], [-1.0, 1.0]])
    cost = CostParams(1, 1, 1, 1, 0, 1, 20, 0.05)
    problem = RolloutProblem(x0, [0.0, 0.0, 0.0], tau, limits_array(0.1, 0.3, 1.0, 4.0, n), [6.0, 2.0],
                             np.array([[2.0, 0.6, 0.4]]), cost=cost, free=free)  # fmt: skip
    star = solve_centralized(problem, [0.0, 1.0, 0.5, 0.0], bounds).theta
    g = graph_from_edges(n, [(i, i + 1) for i in range(n - 1)] + [(0, 2), (3, 5)], drop_probability=0.3)
    shift = {}
    for symmetric in (True, False):
        fixed = PIGains(k_G=1.0, k_P=2.5, k_I=1.5, step=0.1, step_rule="fixed", damping=0.5, **TRACKING)
        jacobi = PIGains(k_G=1.0, k_P=2.5, k_I=1.5, step=0.1, step_rule="jacobi", damping=0.5, **TRACKING)
        for gains in (fixed, jacobi):
            rng = np.random.default_rng(0)
            theta, z, steps = np.tile([0.0, 1.0, 0.5, 0.0], (n, 1)), np.zeros((n, 4)), None
            for r in range(3000):
                heard = round_mask(g, rng, symmetric=symmetric)
                _, grad = problem.evaluate(theta)
                if gains.step_rule == "jacobi" and r % 5 == 0:
                    steps = jacobi_steps(problem.curvature(theta), g.deg, gains)
                theta, z = pi_step_batch(theta, z, grad, g.nbr, g.deg, heard, gains, free, bounds, steps)
            shift[symmetric, gains.step_rule] = float(np.abs(theta.mean(axis=0) - star).max())
        # the tracking rule (the default): the sums of y and q are kept only when both directions are lost
        gains = PIGains(k_G=1.0, k_P=2.5, k_I=1.5, step=0.1, step_rule="tracking", damping=0.5, **TRACKING)
        st = MPCSettings(cost, FieldParams(), free, bounds, np.inf, gains, 2, 1, "average", 1.0, 0.4, np.zeros(4),
                         symmetric)  # fmt: skip
        rng = np.random.default_rng(0)
        state = Negotiation(np.tile([0.0, 1.0, 0.5, 0.0], (n, 1)), np.zeros((n, 4)), np.zeros((n, 3)), np.arange(n))
        state.start_tracking(problem.hessian(state.theta, state.leader), free, np.inf)
        for _ in range(1500):
            heard = round_mask(g, rng, symmetric=symmetric)
            negotiation_round(st, 0, state, problem.evaluate, g.nbr, g.deg, heard, bounds, np.ones(n, dtype=bool),
                              g.deg, problem.hessian)  # fmt: skip
        shift[symmetric, "tracking"] = float(np.abs(state.theta.mean(axis=0) - star).max())
    # measured: symmetric 2e-9 (fixed, jacobi and tracking alike), one-sided 0.008 (fixed), 0.025 (jacobi),
    # 2.1e-9 (tracking)
    for rule in ("fixed", "jacobi", "tracking"):
        assert shift[True, rule] < 1e-7, (rule, shift)
    for rule in ("fixed", "jacobi"):
        assert shift[False, rule] > 1e-3, (rule, shift)
    assert shift[False, "tracking"] < 1e-7, shift
    assert load_scenario("paper-line").graph.drop_model == "symmetric"


def _kinked_rounds(shrink: float, rounds: int = 30) -> np.ndarray:
    """ω_l (rounds,) of 3 agents after each tracking round on J_i = ½ c (ω − t_i)² + k √(ε² + (ω − w₀)²), a
    cost with a bend at w₀ whose Hessian away from it is only c (ω_l free alone, all links heard)."""
    from formation_mpc.graph import graph_from_edges

    c, k, eps, w0, t = 1.0, 20.0, 1e-4, 0.05, np.array([0.3, -0.2, 0.4])
    n = len(t)
    free = np.array([False, False, False, True])
    bounds = np.array([[-np.pi, np.pi], [0.3, 2.0], [0.0, 1.0], [-1.0, 1.0]])

    def hessian(theta: np.ndarray, leader: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = theta[:, 3] - w0
        root = np.sqrt(eps**2 + d**2)
        g, h = np.zeros((n, 4)), np.zeros((n, 4, 4))
        g[:, 3] = c * (theta[:, 3] - t) + k * d / root
        h[:, 3, 3] = c + k * eps**2 / root**3
        return 0.5 * c * (theta[:, 3] - t) ** 2 + k * root, g, h

    gains = PIGains(k_G=1.0, k_P=2.5, k_I=1.5, step=0.1, step_rule="tracking", damping=0.5,
                    **{**TRACKING, "overshoot_shrink": shrink})  # fmt: skip
    st = MPCSettings(CostParams(1, 1, 1, 1, 0, 1, 20, 0.05), FieldParams(), free, bounds, np.inf, gains, 2, 1,
                     "average", 1.0, 0.4, np.zeros(4), True)  # fmt: skip
    g = graph_from_edges(n, [(0, 1), (1, 2), (0, 2)])
    theta0 = np.tile([0.0, 1.0, 0.5, w0 + 0.015], (n, 1))  # half a clipped step (β Δ_max = 0.03) past the bend
    state = Negotiation(theta0, np.zeros((n, 4)), np.zeros((n, 3)), np.arange(n))
    state.start_tracking(hessian(state.theta, state.leader), free, np.inf)
    out = []
    for _ in range(rounds):
        negotiation_round(st, 0, state, lambda th, ld: hessian(th, ld)[:2], g.nbr, g.deg, np.ones_like(g.nbr, bool),
                          bounds, np.ones(n, dtype=bool), g.deg, hessian)  # fmt: skip
        out.append(state.theta[:, 3].mean())
    return np.array(out)


def test_tracking_steps_settle_on_a_bend_their_curvature_does_not_show() -> None:
    # the team optimum: Σ_i J_i is minimal where 3 c (ω − mean t) + 3 k (ω − w₀)/√(ε² + (ω − w₀)²) = 0, at
    # ω* = w₀ + ε a/√(1 − a²) with a = c (mean t − w₀)/k (closed form; 0.05 + 5.8e-7)
    a = (0.5 / 3 - 0.05) / 20.0
    star = 0.05 + 1e-4 * a / np.sqrt(1 - a * a)
    off = _kinked_rounds(1.0)  # without the safeguard: the clipped Newton step jumps across the bend and back
    np.testing.assert_allclose(np.abs(off[-10:] - star), 0.015, atol=1e-6)
    on = _kinked_rounds(0.5)
    # measured: within 3.0e-11 of ω* after 30 rounds (the step scale halves at each crossing)
    assert abs(on[-1] - star) < 1e-9, (on[-5:], star)


@pytest.mark.slow
def test_a_line_of_3_from_noisy_starts_passes_gate_a_about_as_fast_as_from_a_clean_one() -> None:
    """3 robots abreast through gate A to a second waypoint, from the formation and from starts 5 cm / 0.05 rad
    off it (4 seeds): every run reaches the last waypoint, at most 2 s after the clean start. Before the tracked
    Newton step was shortened as a whole (it was clipped per component) and before the overshoot safeguard, one
    of these starts arrived 3.6 s later: its steps jumped back and forth across a robot's bend."""
    ov = ["agents.count=3", "formation.count=3", "waypoints.points=[[3.0,0.0],[5.0,0.5]]", "world.duration=15.0"]
    clean = simulate(TeamSetup.from_scenario(load_scenario("paper-line", ov)))
    assert clean.reached
    arrival, worst = [], []
    for seed in range(4):
        scn = load_scenario("paper-line", [*ov, "agents.initial_noise=[0.05,0.05]", f"seed={seed}"])
        res = simulate(TeamSetup.from_scenario(scn))
        assert res.reached, seed
        arrival.append(float(res.time[-1]))
        worst.append(res.summary()["formation_max_distance_m"])
    # measured: clean 8.4 s; seeds 0-3 8.4, 10.0, 8.4, 8.4 s (seeds 4-11 all 8.4 s), formation max 0.46-0.65 m
    assert max(arrival) <= float(clean.time[-1]) + 2.0, arrival
    assert max(worst) < 1.0, worst
