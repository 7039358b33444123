"""`AgentMPC`: N single-agent instances exchanging values in-process reproduce the batched `TeamMPC`."""

from __future__ import annotations

import numpy as np

from formation_mpc.graph import build_graph
from formation_mpc.mpc import AgentMPC, TeamMPC
from formation_mpc.obstacles import reachable
from formation_mpc.plant import plant_step
from formation_mpc.scenario import load_scenario
from formation_mpc.sim import TeamSetup, simulate


def _agents_run(setup: TeamSetup, n_cycles: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-agent Algorithm 1 (one AgentMPC and one 1-agent plant per robot): (θ (C,N,4), leader (C,N,3),
    poses at the switches (C,N,3), costs (C,N))."""
    st = setup.mpc
    n = setup.n_agents
    agents = [AgentMPC(st, setup.theta0, setup.leader0, agent_id=i) for i in range(n)]
    poses = setup.poses0.copy()
    spc = round(st.delta_execute / setup.plant_dt)
    reach = setup.limits[:, 2] * (st.delta_execute * 2 + st.cost.steps * st.cost.dt) + setup.limits[:, 0]
    wp, goal = 0, setup.waypoints[0]
    thetas, leaders, at_switch, costs = [], [], [], []
    t = 0.0
    for c in range(n_cycles):
        t0 = (c + 1) * st.delta_execute
        graph = build_graph(setup.graph, poses[:, :2])
        nbrs = [[int(j) for j in graph.nbr[i, : graph.deg[i]]] for i in range(n)]
        new_poses = np.empty_like(poses)
        for i, a in enumerate(agents):
            active, count = reachable(poses[i : i + 1, :2], reach[i : i + 1], setup.obstacles, st.field)
            x0 = poses[i : i + 1]
            for k in range(spc):
                x0, _ = plant_step(x0, a.leader_exec[None], a.theta_exec[None], np.array([t + k * setup.plant_dt
                                   - a.t_switch]), setup.plant_dt, setup.tau[i : i + 1], setup.limits[i : i + 1],
                                   setup.obstacles, active, count, st.field)  # fmt: skip
            a.begin_cycle(x0[0], t0, setup.tau[i], setup.limits[i], goal, setup.obstacles, degree=len(nbrs[i]))
            p = poses[i : i + 1]
            for k in range(spc):
                p, _ = plant_step(p, a.leader_exec[None], a.theta_exec[None], np.array([t + k * setup.plant_dt
                                  - a.t_switch]), setup.plant_dt, setup.tau[i : i + 1], setup.limits[i : i + 1],
                                  setup.obstacles, active, count, st.field)  # fmt: skip
            new_poses[i] = p[0]
        for r in range(st.rounds):
            sent = [(a.theta.copy(), a.leader_est.copy(), a.owner) for a in agents]  # what each publishes this round
            for i, a in enumerate(agents):
                th = np.array([sent[j][0] for j in nbrs[i]]).reshape(-1, 4)
                ld = np.array([sent[j][1] for j in nbrs[i]]).reshape(-1, 3)
                a.round(th, ld, r, [sent[j][2] for j in nbrs[i]])
        for a in agents:
            a.switch(t0)
        poses, t = new_poses, t0
        thetas.append([a.theta_exec for a in agents])
        leaders.append([a.leader_exec for a in agents])
        at_switch.append(poses.copy())
        costs.append([a.cost for a in agents])
        lead = np.array([a.leader_exec[:2] for a in agents]).mean(axis=0)
        if np.linalg.norm(lead - goal) <= setup.waypoint_radius and wp < len(setup.waypoints) - 1:
            wp += 1
            goal = setup.waypoints[wp]
    return np.array(thetas), np.array(leaders), np.array(at_switch), np.array(costs)


def test_agents_reproduce_team_mpc_over_several_cycles() -> None:
    setup = TeamSetup.from_scenario(load_scenario("paper-line", ["world.duration=2.0"]))
    ref = simulate(setup)
    n_cycles = ref.cycle_time.shape[0]
    assert n_cycles == 5
    theta, leader, poses, costs = _agents_run(setup, n_cycles)
    np.testing.assert_allclose(theta, ref.theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(leader, ref.leader, rtol=0, atol=1e-12)
    spc = round(setup.mpc.delta_execute / setup.plant_dt)
    np.testing.assert_allclose(poses, ref.poses[spc::spc], rtol=0, atol=1e-12)
    np.testing.assert_allclose(costs.sum(axis=1), ref.team_cost, rtol=1e-12)
    # the run did something: θ moved away from its start and the agents disagree before the agreement rounds
    assert np.abs(theta[-1] - setup.theta0).max() > 1e-3


def test_agents_reproduce_team_mpc_with_flood_agreement() -> None:
    """agreement "flood": each agent adopts the values of the lowest owner id it hears in the agreement rounds
    (`consensus.flood_step` per agent, `flood_batch` in TeamMPC): the per-agent run == simulate, and every switch
    agrees exactly (the 7-robot graph's diameter is below the 25 agreement rounds)."""
    setup = TeamSetup.from_scenario(load_scenario("paper-line", ["world.duration=2.0", "optimizer.agreement=flood"]))
    ref = simulate(setup)
    theta, leader, poses, costs = _agents_run(setup, ref.cycle_time.shape[0])
    np.testing.assert_allclose(theta, ref.theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(leader, ref.leader, rtol=0, atol=1e-12)
    spc = round(setup.mpc.delta_execute / setup.plant_dt)
    np.testing.assert_allclose(poses, ref.poses[spc::spc], rtol=0, atol=1e-12)
    np.testing.assert_allclose(costs.sum(axis=1), ref.team_cost, rtol=1e-12)
    assert np.all(theta == theta[:, :1])  # everyone executes agent 0's values: exact agreement
    assert np.abs(theta[-1] - setup.theta0).max() > 1e-3


def test_join_zeroes_the_integral_and_adopts_the_given_values() -> None:
    setup = TeamSetup.from_scenario(load_scenario("paper-line", []))
    a = AgentMPC(setup.mpc, setup.theta0, setup.leader0)
    a.z[:] = 1.0
    a.join([0.1, 0.9, 0.5, 0.2], [1.0, 2.0, 0.3], t_switch=4.0)
    np.testing.assert_array_equal(a.z, 0.0)
    np.testing.assert_array_equal(a.theta_exec, [0.1, 0.9, 0.5, 0.2])
    # the leader moves on the adopted arc: after 1 s at (v_l, ω_l) = (0.5, 0.2) it turned by 0.2 rad
    np.testing.assert_allclose(a.leader_at(5.0)[2], 0.5, atol=1e-12)


def test_team_mpc_and_agent_mpc_start_equal() -> None:
    setup = TeamSetup.from_scenario(load_scenario("paper-line", []))
    team = TeamMPC(setup.mpc, setup.theta0, setup.leader0, setup.n_agents)
    a = AgentMPC(setup.mpc, setup.theta0, setup.leader0)
    np.testing.assert_array_equal(team.leader_at(1.3)[3], a.leader_at(1.3))


def test_agents_reproduce_team_mpc_under_rate_limits() -> None:
    """With mpc.speed_feasible the cycle's box narrows around θ̄ (TeamMPC.cycle_bounds): AgentMPC uses the same box."""
    # 12 cycles: the line shrinks toward gate A faster than the γ limit allows
    setup = TeamSetup.from_scenario(load_scenario("paper-line", ["world.duration=4.8", "mpc.speed_feasible=true"]))
    assert np.isfinite(setup.mpc.rate_limit).any()
    ref = simulate(setup)
    theta, leader, _, _ = _agents_run(setup, ref.cycle_time.shape[0])
    np.testing.assert_allclose(theta, ref.theta, rtol=0, atol=1e-9)
    np.testing.assert_allclose(leader, ref.leader, rtol=0, atol=1e-9)
    # the limits bind: some component moved by exactly its rate limit in one cycle
    step = np.abs(np.diff(np.concatenate([np.broadcast_to(setup.theta0, (1, 7, 4)), ref.theta]), axis=0))
    assert np.any(np.isclose(step, setup.mpc.rate_limit, rtol=0, atol=1e-9))
