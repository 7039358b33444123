"""The per-robot MPC (`AgentMPC`) is the team's round on the robot's local team: each robot's row equals the team's.

`negotiation_round` is the one implementation of a round; `AgentMPC.hear` runs it on the local team (the robot as
row 0, the neighbours it heard as rows 1..K). These tests take the team state of a real cycle and check, round
by round, that every robot's local round gives exactly its row of the team's round (PI and agreement rounds,
averaging and flooding, dropped messages, rate limits). The lock-step runtime tests close the loop.
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from formation_mpc.controller import FormationController, RobotController
from formation_mpc.graph import round_mask
from formation_mpc.mpc import AgentMPC, MPCSettings
from formation_mpc.scenario import load_scenario
from formation_mpc.setup import TeamSetup


def _mid_run(*overrides: str, cycles: int = 3) -> FormationController:
    """A team controller after `cycles` cycles of paper-line, at the start of the next one (rounds not run)."""
    setup = TeamSetup.from_scenario(load_scenario("paper-line", list(overrides)))
    ctrl = FormationController(setup, rounds_per_step=1)
    from formation_mpc.plant import Unicycle

    plant, poses = Unicycle(), setup.poses0.copy()
    end = cycles * setup.steps_per_cycle
    for k in range(end):
        poses = plant.step(poses, ctrl.step(setup.step_time(k), poses), setup.plant_dt)
    ctrl._switch()  # the first part of the next step: switch, then begin the cycle, without running a round
    ctrl._begin(setup.step_time(end), poses)
    assert ctrl.cycle == cycles
    return ctrl


def _agents_like(ctrl: FormationController) -> list[AgentMPC]:
    """One AgentMPC per robot holding exactly its row of the team's state, for the cycle the team began."""
    team, su = ctrl.team, ctrl.setup
    assert team.problem is not None
    agents = []
    for i in range(su.n_agents):
        a = AgentMPC(su.mpc, team.theta[i], team.leader_exec[i], team.t_switch, agent_id=i)
        a.theta_exec[0] = team.theta_exec[i]
        a.state.z[0] = team.z[i]
        assert ctrl._graph is not None
        a.begin_cycle(team.problem.x0[i : i + 1], ctrl.t0, su.tau[i : i + 1], su.limits[i : i + 1], ctrl._goal,
                      su.obstacles, ctrl._graph.deg[i : i + 1])  # fmt: skip
        agents.append(a)
    return agents


@pytest.mark.parametrize(
    "overrides",
    [[], ["optimizer.agreement=flood"], ["graph.drop_probability=0.3"], ["mpc.speed_feasible=true"],
     ["graph.drop_probability=0.3", "graph.drop_model=asymmetric", "skips"]],
    ids=["average", "flood", "drops", "rate-limits", "one-sided-drops-and-skipped-rounds"],
)  # fmt: skip
def test_each_robots_local_round_is_its_row_of_the_team_round(overrides: list[str]) -> None:
    """skips: in each gradient round but the last, a quarter of the robots skip it, as a node short of CPU does
    (it sends nothing and hears nothing; the team runs it as not live)."""
    skips = "skips" in overrides
    ctrl = _mid_run(*[o for o in overrides if o != "skips"])
    team = ctrl.team
    agents = _agents_like(ctrl)
    graph = ctrl._graph
    assert graph is not None
    rng = np.random.default_rng(5)
    spread = 0.0
    n, pi_rounds = len(agents), ctrl.setup.mpc.pi_rounds
    for r in range(ctrl.setup.mpc.rounds):
        heard = round_mask(graph, rng, symmetric=team.settings.symmetric_drops)
        skip = (rng.random(n) < 0.25) if skips and r < pi_rounds - 1 else np.zeros(n, dtype=bool)
        heard &= ~skip[:, None] & ~skip[np.maximum(graph.nbr, 0)]
        tracking = team.state.sent is not None and r < pi_rounds
        sent = [(a.theta_i.copy(), a.leader_est_i.copy(), a.owner_i, a.outgoing() if tracking else None,
                 int(a.cycle_deg[0])) for a in agents]  # fmt: skip
        team.round(r, graph, heard, ~skip if skips else None)
        for i, a in enumerate(agents):
            if skip[i]:
                continue
            js = [int(j) for j, h in zip(graph.nbr[i, : graph.deg[i]], heard[i, : graph.deg[i]], strict=True) if h]
            tracked = None
            if tracking:  # the tracking rule: what the robots' messages carry besides θ
                tracked = (np.array([sent[j][3] for j in js]).reshape(-1, 21), [sent[j][4] for j in js], js)
            a.hear(r, np.array([sent[j][0] for j in js]).reshape(-1, 4), np.array([sent[j][1] for j in js]).reshape(
                -1, 3), [sent[j][2] for j in js], tracked)  # fmt: skip
            np.testing.assert_array_equal(a.theta_i, team.theta[i], err_msg=f"round {r}, robot {i}")
            np.testing.assert_array_equal(a.z[0], team.z[i])
            if tracked is not None:
                for name in ("y", "q", "v", "sent"):
                    np.testing.assert_array_equal(getattr(a.state, name)[0], getattr(team.state, name)[i], name)
            np.testing.assert_array_equal(a.leader_est_i, team.leader_est[i])
            assert a.owner_i == team.owner[i]
        spread = max(spread, float(np.ptp(team.theta, axis=0).max()))
    assert sum(a.cost for a in agents) == pytest.approx(team.cost, rel=1e-12)
    # the rounds did something: θ moved, and the agents disagreed during the rounds (so the rows are not trivial)
    assert spread > 1e-9
    assert np.abs(team.theta - team.theta_exec).max() > 1e-6


def test_robot_controller_commands_and_prediction_are_the_team_controllers_rows() -> None:
    ctrl = _mid_run(cycles=2)
    su, team = ctrl.setup, ctrl.team
    rng = np.random.default_rng(1)
    poses = su.poses0 + rng.normal(scale=0.05, size=su.poses0.shape) + np.array([1.5, 0.0, 0.0])
    t = su.step_time(ctrl.cycle * su.steps_per_cycle + 7)
    from formation_mpc.controller import commands, cull, predict

    active, count = cull(su, ctrl.rows, poses)
    u_team = commands(su, team, ctrl.rows, t, poses, active, count)
    x_team = predict(su, team, ctrl.rows, t, poses, ctrl.t0, active, count)
    for i in range(su.n_agents):
        rc = RobotController(su, i)
        rc.agent.rejoin(team.theta_exec[i], team.leader_exec[i], team.t_switch)
        rc.cull(poses[i])
        np.testing.assert_array_equal(rc.command(t, poses[i]), u_team[i])
        np.testing.assert_array_equal(rc.predict(t, poses[i], ctrl.t0), x_team[i])


def test_join_zeroes_the_integral_and_adopts_the_given_values() -> None:
    setup = TeamSetup.from_scenario(load_scenario("paper-line", []))
    a = AgentMPC(setup.mpc, setup.theta0, setup.leader0)
    a.z[:] = 1.0
    a.rejoin([0.1, 0.9, 0.5, 0.2], [1.0, 2.0, 0.3], t_switch=4.0)
    np.testing.assert_array_equal(a.z, 0.0)
    np.testing.assert_array_equal(a.theta_exec[0], [0.1, 0.9, 0.5, 0.2])
    # the leader moves on the adopted arc: after 1 s at (v_l, ω_l) = (0.5, 0.2) it turned by 0.2 rad
    np.testing.assert_allclose(a.leader_at(5.0)[0, 2], 0.5, atol=1e-12)


def test_unknown_option_values_are_rejected_by_the_settings() -> None:
    """One place rejects an unknown agreement method, whoever builds the settings (team, robot, scenario)."""
    setup = TeamSetup.from_scenario(load_scenario("paper-line", []))
    with pytest.raises(ValueError, match=re.escape("optimizer.agreement 'flod' is unknown; use one of average, flood")):
        dataclasses.replace(setup.mpc, agreement="flod")
    with pytest.raises(ValueError, match=re.escape("optimizer.agreement_rounds 40")):
        dataclasses.replace(setup.mpc, agreement_rounds=40)
    with pytest.raises(ValueError, match=re.escape("optimizer.method 'magic' is unknown")):
        dataclasses.replace(setup, optimizer="magic")
    from formation_mpc.scenario import ScenarioError

    with pytest.raises(ScenarioError, match=re.escape("optimizer.agreement")):
        load_scenario("paper-line", ["optimizer.agreement=flod"])
    assert isinstance(setup.mpc, MPCSettings)


def test_a_robot_whose_neighbour_leaves_shares_among_the_others() -> None:
    ctrl = _mid_run()
    a = _agents_like(ctrl)[1]
    d = int(a.cycle_deg[0])
    assert d >= 2
    m = a.state.mass()[0]
    np.testing.assert_array_equal(a.outgoing(), m / (1 + d))  # nothing sent yet this cycle
    a.drop_neighbours(1)
    np.testing.assert_array_equal(a.outgoing(), m / d)
    a.drop_neighbours(d + 5)
    np.testing.assert_array_equal(a.outgoing(), m)  # alone: it keeps the whole mass


def _one_sided_rounds(rule: bool, loss: float = 0.2) -> tuple[list[float], list[float], dict[int, list[int]], list]:
    """The gradient rounds of a cycle of 4 robots whose views of the graph differ at its start (robot 3 does not
    count robot 0, robot 1 not robot 2; the others count all three), each message lost one way with probability
    `loss`, every robot acting as a wall-clock node does (`runtime.node`): it hears the robots it counts whose
    message arrived, and with `rule` drops one whose ROUND does not list it after the round, taking back its
    shares (`AgentMPC.drop_neighbours(..., reclaim=True)`).

    Returns per round: the largest residual of the push-sum invariant (the team's masses plus, for each robot j
    and each robot i it counts, σ_j − ρ_ij, against the sums of the robots' own gradients, positive Hessians
    and weights) relative to the sums' scale; the residual of the weights counting in flight only the shares a
    robot can still take (links both robots count); the robots' final neighbours; the agents."""
    ctrl = _mid_run("agents.count=4", "formation.count=4")
    g = ctrl._graph
    assert g is not None
    agents = _agents_like(ctrl)
    n = len(agents)
    views = {i: [int(j) for j in g.nbr[i, : g.deg[i]]] for i in range(n)}
    assert all(len(v) == 3 for v in views.values())  # a complete graph in the simulator's view
    views[3].remove(0)
    views[1].remove(2)
    listed = {i: tuple(v) for i, v in views.items()}  # what each robot's ROUND messages list
    nbrs = {i: list(v) for i, v in views.items()}
    for i, a in enumerate(agents):
        a.cycle_deg[0] = len(views[i])  # its degree as its node counted it
    rng = np.random.default_rng(4)
    full, weights = [], []
    for r in range(ctrl.setup.mpc.pi_rounds):
        sent = [(a.theta_i.copy(), a.leader_est_i.copy(), a.owner_i, a.outgoing(), int(a.cycle_deg[0])) for a in agents]
        for i, a in enumerate(agents):
            heard = [j for j in nbrs[i] if rng.random() >= loss]
            unlisted = [j for j in heard if i not in listed[j]] if rule else []
            nbrs[i] = [j for j in nbrs[i] if j not in unlisted]
            heard = [j for j in heard if j not in unlisted]
            a.hear(
                r,
                np.array([sent[j][0] for j in heard]).reshape(-1, 4),
                np.array([sent[j][1] for j in heard]).reshape(-1, 3),
                [sent[j][2] for j in heard],
                (np.array([sent[j][3] for j in heard]).reshape(-1, 21), [sent[j][4] for j in heard], heard),
            )
            if unlisted:
                a.drop_neighbours(len(unlisted), reclaim=True)
        assert all(int(a.cycle_deg[0]) == len(nbrs[i]) for i, a in enumerate(agents))

        def flight(j: int, i: int) -> np.ndarray:  # robot j's shares robot i has not taken (nothing heard: all)
            return agents[j].state.sent[0] - agents[i]._received.get(j, np.zeros(21))

        mass = sum(a.state.mass()[0] for a in agents)
        own = np.concatenate([sum(a.state.grad[0] for a in agents), sum(a.state.hess[0] for a in agents).ravel(), [n]])
        pending = sum(flight(j, i) for j in range(n) for i in nbrs[j])
        takeable = sum(flight(j, i) for j in range(n) for i in nbrs[j] if j in nbrs[i])
        full.append(float(np.abs(mass + pending - own).max() / np.abs(own).max()))
        weights.append(float(mass[20] + takeable[20] - n))
    return full, weights, nbrs, agents


def test_a_robot_not_counted_by_its_neighbour_takes_its_shares_back_and_the_team_keeps_its_sums() -> None:
    """Views that differ at a cycle's start (wall clock, near the range boundary): with the node's rule (a
    neighbour counts only if its ROUND lists this robot; the shares allotted to one that does not are taken
    back) the push-sum invariant holds to rounding every round, under one-sided loss, and the links left are
    the ones both robots count. Without it, a robot takes shares its neighbour never allotted to it and leaves
    the ones it allots uncollected: the team's weight, 4, drifts (measured: by up to 0.41)."""
    full, weights, nbrs, agents = _one_sided_rounds(rule=True)
    assert max(full) < 1e-13  # measured 1.3e-15 (2.3e-13 of sums up to 178)
    assert max(abs(w) for w in weights) < 1e-13  # measured 8.0e-15: nothing is left to take back
    assert nbrs == {0: [1, 2], 1: [0, 3], 2: [0, 3], 3: [1, 2]}
    assert min(float(a.state.v[0]) for a in agents) > 0.0
    _, weights, nbrs, _ = _one_sided_rounds(rule=False)
    assert nbrs == {0: [1, 2, 3], 1: [0, 3], 2: [0, 1, 3], 3: [1, 2]}
    assert max(abs(w) for w in weights) > 0.2  # measured 0.41
