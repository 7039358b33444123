"""The per-robot runtime: nodes reproduce the simulator in lock-step, and run in real time over Zenoh.

Zenoh tests run real processes on loopback only (multicast scouting off, explicit endpoints); every wait is
bounded (ready/stop timeouts in `launch`, lock-step waits in `Node`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from formation_mpc.errors import UsageError
from formation_mpc.runtime.launch import launch_zenoh, run_inproc
from formation_mpc.scenario import load_scenario
from formation_mpc.setup import TeamSetup
from formation_mpc.sim import simulate


def _ref(*overrides: str):
    return simulate(TeamSetup.from_scenario(load_scenario("paper-line", list(overrides))))


def test_inproc_lockstep_nodes_reproduce_simulate(tmp_path: Path) -> None:
    """7 nodes (threads, one AgentMPC and one 1-agent plant each) on the in-process bus == `simulate` to 1e-9.

    12 s through gate A and on to the second waypoint: 30 cycles, a waypoint switch, and communication links
    that appear and vanish as the line bends (a neighbour test at the wrong instant diverged here at 7.6 s).
    """
    ov = ["waypoints.points=[[3.5,0.0],[6.0,0.5]]", "world.duration=12.0"]
    res = run_inproc("paper-line", ov, tmp_path, lockstep=True, pose_every=1, timeout_s=300)
    got, ref = res.result, _ref(*ov)
    assert got.poses.shape == ref.poses.shape
    assert got.theta.shape == ref.theta.shape
    assert got.theta.shape[0] >= 20
    np.testing.assert_allclose(got.time, ref.time, atol=1e-12)
    np.testing.assert_allclose(got.poses, ref.poses, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.inputs[:-1], ref.inputs[:-1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.theta, ref.theta, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.leader, ref.leader, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.desired, ref.desired, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.team_cost, ref.team_cost, rtol=1e-9)
    assert got.reached == ref.reached
    np.testing.assert_array_equal(got.waypoint_index, ref.waypoint_index)
    assert ref.waypoint_index.max() == 1
    # the run exercises a changing graph: each node's neighbour sets (logged per cycle) are not all the same
    nbr_sets = {tuple(e["nbrs"]) for e in res.events[5] if e["event"] == "cycle"}
    assert len(nbr_sets) > 1
    assert (tmp_path / "run.npz").exists()
    assert (tmp_path / "summary.json").exists()


def test_inproc_lockstep_nodes_with_flood_agreement_reproduce_simulate(tmp_path: Path) -> None:
    """agreement "flood" over the wire (ROUND carries the owner id): lock-step nodes == `simulate`, bitwise."""
    ov = ["world.duration=2.0", "optimizer.agreement=flood"]
    got = run_inproc("paper-line", ov, tmp_path, lockstep=True, pose_every=1, timeout_s=120).result
    ref = _ref(*ov)
    np.testing.assert_array_equal(got.poses, ref.poses)
    np.testing.assert_array_equal(got.theta, ref.theta)
    np.testing.assert_array_equal(got.leader, ref.leader)
    assert np.all(got.theta_spread == 0.0)


def test_inproc_lockstep_nodes_spread_rounds_over_the_steps_and_reproduce_simulate(tmp_path: Path, monkeypatch) -> None:
    """rounds_per_step=1 with 50 rounds in a cycle of 40 plant steps: each node hears round r (< 40) after
    exactly max(1, r) plant steps of its cycle (step 0 publishes the pose the graph needs first) and rounds
    40..49 after the last one, before the switch; the run is bitwise `simulate` with the same spreading (and
    without: the values do not depend on it)."""
    from formation_mpc.controller import RobotController
    from formation_mpc.runtime.node import Node

    order: list[tuple[int, str, int]] = []  # (agent, "step" | "round", plant steps done | round index)
    advance, hear = Node._advance, RobotController.hear

    def _advance(self, t, step, to):
        done = advance(self, t, step, to)
        order.append((self.i, "step", done))
        return done

    def _hear(self, r, *args):
        order.append((self.i, "round", r))
        return hear(self, r, *args)

    monkeypatch.setattr(Node, "_advance", _advance)
    monkeypatch.setattr(RobotController, "hear", _hear)
    ov = ["world.duration=1.2", "optimizer.rounds=50"]
    got = run_inproc("paper-line", ov, tmp_path, lockstep=True, pose_every=1, timeout_s=120, rounds_per_step=1).result
    setup = TeamSetup.from_scenario(load_scenario("paper-line", ov))
    spread, ref = simulate(setup, rounds_per_step=1), simulate(setup)
    for name in ("poses", "theta", "leader", "inputs"):
        np.testing.assert_array_equal(getattr(spread, name), getattr(ref, name))
    np.testing.assert_array_equal(got.poses, ref.poses)
    np.testing.assert_array_equal(got.inputs[:-1], ref.inputs[:-1])
    np.testing.assert_array_equal(got.theta, ref.theta)
    np.testing.assert_array_equal(got.leader, ref.leader)
    for i in range(setup.n_agents):
        steps, seen = 0, []
        for agent, kind, value in order:
            if agent != i:
                continue
            if kind == "step":
                steps = value  # plant steps done in the current cycle
            else:
                seen.append((value, steps))
        assert len(seen) == 3 * 50
        assert all(steps == (max(1, r) if r < 40 else 40) for r, steps in seen), seen[:60]


def test_wall_clock_round_deadlines_come_after_the_goal_wait_and_follow_the_step_budget() -> None:
    """Round r's deadline (wall-clock mode): after the cycle start's wait for the GOAL (GOAL_WAIT δ: no round
    is due while a node may still be waiting for it), strictly increasing, the last at ROUND_END δ; with
    rounds_per_step k at the end of control step r // k counted from there, never after ROUND_END δ."""
    from formation_mpc.runtime.node import GOAL_WAIT, ROUND_END, Node
    from formation_mpc.runtime.transport import InProcBus

    setup = TeamSetup.from_scenario(load_scenario("paper-line"))
    bus, t, delta, dt = InProcBus(), 4.0, setup.mpc.delta_execute, setup.plant_dt
    even = Node(setup, 0, bus.connect(0), b"k" * 16, lockstep=False, start_time=0.0)
    d = np.array([even.round_deadline(t, r) for r in range(setup.mpc.rounds)])
    assert d[0] > t + GOAL_WAIT * delta
    assert np.all(np.diff(d) > 0)
    assert d[-1] == pytest.approx(t + ROUND_END * delta)
    paced = Node(setup, 1, bus.connect(1), b"k" * 16, lockstep=False, start_time=0.0, rounds_per_step=2)
    d2 = [paced.round_deadline(t, r) for r in range(setup.mpc.rounds)]
    assert d2 == [min(t + GOAL_WAIT * delta + (r // 2 + 1) * dt, t + ROUND_END * delta) for r in range(40)]
    with pytest.raises(UsageError, match="--rounds-per-step"):
        Node(setup, 2, bus.connect(2), b"k" * 16, rounds_per_step=0)


def _late_node_rounds(round_cost_s: float) -> tuple[list[tuple[int, int, float]], int, int]:
    """One wall-clock node, alone, whose every gradient round takes `round_cost_s` of its clock: (cycle, round,
    lateness [s] when it is heard) of each round it ran, the gradient rounds it skipped and the gradient rounds
    per cycle."""
    from formation_mpc.runtime.launch import warm_up
    from formation_mpc.runtime.node import Node
    from formation_mpc.runtime.transport import InProcBus

    setup = TeamSetup.from_scenario(load_scenario("paper-line"))
    warm_up(setup)  # as a launch does: loading the compiled kernels on a first call would make cycle 0 late
    spent = [0.0]
    node = Node(setup, 0, InProcBus().connect(0), b"k" * 16, lockstep=False, start_time=time.time() + 0.05,
                n_cycles=2, clock=lambda: time.time() + spent[0])  # fmt: skip
    ran: list[tuple[int, int, float]] = []
    hear = node.controller.hear

    def slow_hear(r, *args):
        t = setup.cycle_start(node.cycle)
        ran.append((node.cycle, r, node.now(t) - node.round_deadline(t, r)))
        spent[0] += round_cost_s if r < setup.mpc.pi_rounds else 0.0
        return hear(r, *args)

    node.controller.hear = slow_hear  # type: ignore[method-assign]
    node.run()
    return ran, node.stats.skipped, setup.mpc.pi_rounds


def test_wall_clock_node_short_of_time_skips_late_gradient_rounds_and_runs_the_agreement_rounds() -> None:
    """A wall-clock node whose gradient rounds take 6 round budgets each (short of CPU) skips each gradient round
    whose deadline passed before it began, so the next one it runs is on time; it runs every agreement round
    (no gradient: cheap, and what brings the team to one θ before the switch). A node on time skips at most a
    round or two, when the shared machine wakes it late."""
    ran, skipped, pi = _late_node_rounds(0.05)  # the deadlines of paper-line's rounds are 8 ms apart
    assert len(ran) + skipped == 2 * 40
    for c in (0, 1):
        rounds = [r for cyc, r, _ in ran if cyc == c]
        assert set(range(pi, 40)) <= set(rounds)  # all agreement rounds
        gradient = [r for r in rounds if r < pi]
        assert 2 <= len(gradient) <= 10  # about 1 in 6 (measured 5 and 5)
    # each gradient round it ran was heard before its deadline (measured: 0.5-7.7 ms before), give or take a
    # scheduling delay of the shared machine
    assert max(late for _, r, late in ran if r < pi) < 0.01
    ran, skipped, _ = _late_node_rounds(0.0)
    assert skipped <= 2  # a late wake-up of the shared machine (measured: 0 and 1)
    assert len(ran) + skipped == 2 * 40


def test_wall_clock_node_without_the_goal_decides_it_with_the_broadcasters_rule() -> None:
    """No GOAL by its deadline (lost, or the recorder late): the node decides the goal of the next cycle with the
    broadcaster's rule from its own executed leader position (the team agreed on it), instead of negotiating for
    the old waypoint while its neighbours take the new one; a GOAL of that cycle arriving later replaces it."""
    from formation_mpc.controller import GoalRule
    from formation_mpc.runtime.messages import GoalMessage, encode
    from formation_mpc.runtime.node import BROADCASTER_ID, Node
    from formation_mpc.runtime.transport import InProcBus

    # the first waypoint 0.5 m ahead of the leader's start: within its 1 m radius at the first switch
    setup = TeamSetup.from_scenario(load_scenario("paper-line", ["waypoints.points=[[0.5,0.0],[6.0,0.5]]"]))
    bus = InProcBus()
    node = Node(setup, 0, bus.connect(0), b"k" * 16, lockstep=False, start_time=time.time() + 0.05, n_cycles=1)
    node.run()
    assert node.stats.goals_missed == 1
    rule = GoalRule(setup.waypoints, setup.waypoint_radius)
    assert rule.update(node.agent.leader_exec[:, :2])  # the broadcaster's rule advances too
    assert (node.goal.cycle, node.goal.waypoint, node.goal.reached) == (1, rule.waypoint, False) == (1, 1, False)
    late = GoalMessage(node.team, BROADCASTER_ID, 7, node.goal.time, 1, 0, False)  # the broadcaster disagrees
    bus.connect(BROADCASTER_ID).publish_round(encode(late, b"k" * 16))
    node.pump(0.0)
    assert node.goal.waypoint == 0


@pytest.mark.network
def test_zenoh_lockstep_processes_reproduce_simulate(tmp_path: Path) -> None:
    """3 node processes over Zenoh (loopback) in lock-step == `simulate` of the same 3-robot line to 1e-9."""
    ov = ["agents.count=3", "formation.count=3", "world.duration=1.2"]
    # a node log of an earlier launch into the same directory must not mix into this one
    (tmp_path / "nodes").mkdir()
    (tmp_path / "nodes" / "node-0.jsonl").write_text('{"event": "done", "cycle": 99}\n')
    res = launch_zenoh("paper-line", ov, tmp_path, lockstep=True, pose_every=1, ready_timeout_s=90, timeout_s=120)
    got, ref = res.result, _ref(*ov)
    assert [e["cycle"] for e in res.events[0] if e["event"] == "done"] == [3]
    assert got.poses.shape == ref.poses.shape == (121, 3, 3)
    # lock-step publishers use Zenoh's BLOCK congestion control: every POSE sample arrives (DROP lost ~10 %)
    assert res.heard.all()
    np.testing.assert_allclose(got.poses, ref.poses, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.inputs[:-1], ref.inputs[:-1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.theta, ref.theta, rtol=0, atol=1e-9)
    assert sum(res.recorder_drops.values()) == 0
    # the recorder process wrote the files of `run`, closest distances included
    np.testing.assert_allclose(got.min_separation, ref.min_separation, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.min_clearance, ref.min_clearance, rtol=0, atol=1e-9)
    for name in ("run.npz", "run.json", "summary.json"):
        assert (tmp_path / name).exists()


# The 20 % drop test takes a short path: the sim reaches these two waypoints (past obstacle gate A) in ~10 s.
RT = ["waypoints.points=[[3.5,0.0],[6.0,0.5]]", "world.duration=20.0"]


def _done(res, i: int) -> dict:
    return next(e for e in res.events[i] if e["event"] == "done")


#: The wall-clock tests' teams: robots of paper-line's line. A node needs about 0.15 CPU-s per 0.4 s cycle
#: (Zenoh, authentication, the rounds, 40 plant steps), so on 2 cores 3-5 nodes and the recorder keep up and 7 do
#: not: on an idle 2-core machine 7 nodes skipped 75-80 % of their gradient rounds as late (4 nodes: 10-20 %,
#: 3 nodes: under 1 %).
RT4 = [*RT, "agents.count=4", "formation.count=4"]
WHOLE3 = ["agents.count=3", "formation.count=3"]


@pytest.mark.network
def test_zenoh_realtime_paper_line_reaches_the_waypoint_like_the_simulator(tmp_path: Path) -> None:
    """paper-line's whole path (~55 s: the four waypoints and both obstacle gates) with a line of 3 robots, 3
    processes in wall-clock time: every waypoint is reached, the mean formation error is within ε/2 = 0.05 m of
    the simulator's and the θ disagreement at every switch below 0.05 (measured over three runs: 0.0002 m
    against the simulator's 0.0002 m, disagreement below 5e-5, 16-97 of 3,300 gradient rounds skipped)."""
    res = launch_zenoh("paper-line", WHOLE3, tmp_path, ready_timeout_s=90, timeout_s=150)
    from formation_mpc.io import summarize

    ref = summarize(_ref(*WHOLE3))
    s = res.summary
    assert s["final_waypoint_reached"]
    assert ref["final_waypoint_reached"]
    assert s["waypoints_reached"] == ref["waypoints_reached"] == 4
    assert abs(s["formation_mean_distance_m"] - ref["formation_mean_distance_m"]) < 0.05
    assert max(s["max_disagreement_theta"]) < 0.05
    assert s["min_obstacle_clearance_m"] > 0.0
    assert all(_done(res, i)["rounds"] > 0 for i in range(3))


@pytest.mark.network
def test_zenoh_20_percent_drop_still_reaches_the_waypoint(tmp_path: Path) -> None:
    """Every node drops 20 % of what it receives (GOAL messages too: each is sent three times, and a node
    without one decides it itself): the team still arrives and the θ disagreement at the switches stays below
    0.2 (rad / - / rad/s), the leader-pose one below 0.01 m (measured over four runs: at most 7e-4 and 5e-12,
    38-52 % of the neighbours' round messages missing, dropped or skipped)."""
    res = launch_zenoh("paper-line", RT4, tmp_path, drop_p=0.2, ready_timeout_s=90, timeout_s=90)
    s = res.summary
    assert s["final_waypoint_reached"]
    assert max(s["max_disagreement_theta"]) < 0.2
    assert s["max_disagreement_leader"][0] < 0.01
    assert sum(_done(res, i)["missing"] for i in range(4)) > 0


@pytest.mark.network
def test_zenoh_rogue_without_the_key_changes_nothing(tmp_path: Path) -> None:
    """A rogue peer that has the team's link credentials (so it can reach the members) but other message keys
    floods forged θ on the team's key expressions: lock-step result == simulate, and every member's gate counts
    the forgeries as bad_mac before they take an inbox slot (so the decoders never see them)."""
    from formation_mpc.runtime.keys import LinkCredentials, link_credentials
    from formation_mpc.runtime.messages import MemberKeys, RoundMessage, encode, team_id
    from formation_mpc.runtime.zenoh_transport import ZenohTransport, loopback_endpoint

    ov = ["agents.count=3", "formation.count=3", "world.duration=1.2"]
    rogue: list[ZenohTransport] = []
    wrong: list[MemberKeys] = []
    sent = [0]

    def during(team) -> None:
        if not rogue:  # dial every node and the recorder; flood only once connected (bounded wait)
            link = link_credentials(team.key_files[1])  # robot 1's user and password, but a Zenoh id of its own
            own = LinkCredentials(link.user, link.password, link.users_file)
            rogue.append(ZenohTransport("team", 1, None, [loopback_endpoint(p) for p in team.ports], announce=False,
                                        credentials=own))  # fmt: skip
            wrong.append(MemberKeys.derive(b"not-the-team-secret-at-all", 1, team.members))
            end = time.monotonic() + 5.0
            while len(list(rogue[0]._rx.info.peers_zid())) < len(team.ports) and time.monotonic() < end:
                time.sleep(0.001)
        if sent[0] < 2000:
            for c in range(3):
                for r in range(40):
                    msg = RoundMessage(team_id("team"), 1, 10**18 + sent[0], 0.0, (2.0, 0.5, 0.5, 0.9),
                                       (5.0, 5.0, 1.0), (0.0, 0.0, 0.0), c, r)  # fmt: skip
                    rogue[0].publish_round(encode(msg, wrong[0]))
                    sent[0] += 1
                    if sent[0] % 1000 == 0:
                        return

    try:
        res = launch_zenoh("paper-line", ov, tmp_path, lockstep=True, pose_every=1, ready_timeout_s=90,
                           timeout_s=120, during=during)  # fmt: skip
    finally:
        for tr in rogue:
            tr.close()
    ref = _ref(*ov)
    assert res.heard.mean() > 0.5  # most samples compared (0.895 seen on a busy host; only arrivals count)
    np.testing.assert_allclose(res.result.poses[res.heard], ref.poses[res.heard], rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.result.theta, ref.theta, rtol=0, atol=1e-9)
    gates = res.security["members"]
    # the rogue poses as robot 1 (a transport ignores its own key expressions): robots 0 and 2 see its forgeries
    # (the rogue publishes with DROP congestion control: not every one of its `sent` messages leaves it)
    assert all(sent[0] // 2 < gates[str(i)]["rejected"]["bad_mac"] <= sent[0] for i in (0, 2))
    assert gates["recorder"]["rejected"] == {}  # the recorder takes no ROUND: ignored unchecked, not rejected
    assert gates["recorder"]["ignored"] > sent[0] // 2
    assert res.security["rejected"] == sum(gates[str(i)]["rejected"]["bad_mac"] for i in (0, 2))
    assert res.security["floods"] >= 2
    assert sum(_done(res, i)["drops"]["bad_mac"] for i in range(3)) == 0  # none reached a decoder


@pytest.mark.parametrize(
    ("overrides", "needle"),
    [
        (["graph.kind=knn"], "graph.kind 'knn' cannot be decided by each robot"),
        (["optimizer.method=centralized"], "optimizer.method 'centralized' has no per-robot form"),
        (["graph.drop_probability=0.2"], "lock-step nodes wait for every message"),
    ],
)
def test_launch_rejects_what_nodes_cannot_honour_in_one_line(overrides, needle, tmp_path: Path, capsys) -> None:
    """Every scenario field is honoured by the nodes or rejected before anything starts (exit 2, one line)."""
    from formation_mpc.cli import main

    args = ["launch", "paper-line", "--transport", "inproc", "--lockstep", "--out", str(tmp_path / "run")]
    assert main([*args, *[x for o in overrides for x in ("--set", o)]]) == 2
    # (the first launch after a code change may also say that it compiled the kernels)
    lines = [ln for ln in capsys.readouterr().err.strip().splitlines() if "compil" not in ln]
    assert len(lines) == 1, lines
    assert needle in lines[0]
    assert not (tmp_path / "run").exists()


def test_nodes_honour_the_scenarios_drop_probability(tmp_path: Path) -> None:
    """graph.drop_probability in wall-clock nodes: each node drops that share of what it receives."""
    res = run_inproc("paper-line", ["world.duration=1.2", "graph.drop_probability=0.3"], tmp_path, lockstep=False,
                     timeout_s=60)  # fmt: skip
    missing = sum(e["missing"] for i in res.events for e in res.events[i] if e["event"] == "done")
    rounds = sum(e["rounds"] for i in res.events for e in res.events[i] if e["event"] == "done")
    assert rounds > 0
    assert missing > 0.1 * rounds  # ~0.3 of the neighbour messages, counted per round with any missing


@pytest.mark.network
@pytest.mark.slow
def test_zenoh_lockstep_seven_processes_reproduce_simulate_bitwise_over_the_whole_path(
    tmp_path: Path, builtin_run
) -> None:
    """paper-line as built in, its 7 robots as 7 node processes over Zenoh in lock-step, the whole path: all
    four gates and waypoints (146 cycles, ~58 s), links that come and go as the line bends, shrinks and turns:
    bitwise `simulate` (~80 s on 2 cores at a load average of 5)."""
    res = launch_zenoh("paper-line", [], tmp_path, lockstep=True, pose_every=1, ready_timeout_s=120, timeout_s=900)
    got, ref = res.result, builtin_run("paper-line")
    assert res.heard.all()
    assert got.poses.shape == ref.poses.shape
    assert ref.reached
    assert ref.waypoint_index.max() == 3
    np.testing.assert_allclose(got.time, ref.time, rtol=0, atol=1e-12)  # k·dt against the cycle start + j·dt
    np.testing.assert_array_equal(got.poses, ref.poses)
    np.testing.assert_array_equal(got.inputs[:-1], ref.inputs[:-1])
    np.testing.assert_array_equal(got.theta, ref.theta)
    np.testing.assert_array_equal(got.leader, ref.leader)
    np.testing.assert_array_equal(got.waypoint_index, ref.waypoint_index)
    assert got.reached == ref.reached
    assert sum(res.recorder_drops.values()) == 0


def _one_sided_team(cycles: int, ignore_lists: bool = False) -> tuple[list, list[list[dict]]]:
    """4 lock-step nodes (threads, in-process bus) of paper-line in which robot 3 does not count robot 0 (robot 0,
    the others and the simulator's graph count everyone: views that differ at each cycle's start, as near the
    range boundary in wall-clock time); the nodes after `cycles` cycles (their state that of the last cycle's
    rounds) and the events each logged. ignore_lists: every ROUND is taken to list its receiver (the nodes never
    drop a neighbour)."""
    import dataclasses
    import threading

    from formation_mpc.runtime.messages import GoalMessage, encode, team_id
    from formation_mpc.runtime.node import BROADCASTER_ID, Node
    from formation_mpc.runtime.transport import InProcBus

    class OneSided(Node):
        def neighbours(self, t, me=None):
            return [j for j in super().neighbours(t, me) if (self.i, j) != (3, 0)]

        def pump(self, t_sim):
            super().pump(t_sim)
            for box in self.rounds.values() if ignore_lists else ():
                for j, m in box.items():
                    box[j] = dataclasses.replace(m, neighbours=tuple(k for k in range(4) if k != j))

    setup = TeamSetup.from_scenario(load_scenario("paper-line", ["agents.count=4", "formation.count=4"]))
    key, bus = b"k" * 16, InProcBus()
    transports = [bus.connect(i) for i in range(4)]
    goals = bus.connect(BROADCASTER_ID)
    for c in range(1, cycles + 1):  # the broadcaster's decisions (waypoint 0), in before they are waited for
        goals.publish_round(encode(GoalMessage(team_id("team"), BROADCASTER_ID, c, 0.0, c, 0, False), key))
    events: list[list[dict]] = [[] for _ in range(4)]
    nodes = [OneSided(setup, i, transports[i], key, lockstep=True, wait_s=60.0, log=events[i].append)
             for i in range(4)]  # fmt: skip
    errors: list[BaseException] = []

    def run(node: Node) -> None:
        try:
            for _ in range(cycles):
                node.run_cycle()
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(nd,)) for nd in nodes]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=120)
    assert not errors, errors
    assert not any(th.is_alive() for th in threads)
    return nodes, events


def test_nodes_whose_views_differ_drop_the_one_sided_link_and_keep_the_push_sum_sums_exactly() -> None:
    """Robot 3 does not count robot 0 but robot 0 counts robot 3: robot 0 reads robot 3's list in the first
    round, drops it and takes back the shares it allotted to it. Every message is heard in lock-step, so nothing
    is in flight after the rounds: the weights sum to the team's 4 and the tracked curvatures to the robots' own
    (to rounding), and the push-sum has converged to v_i = 4 (1 + d_i) / Σ_j (1 + d_j) on the links both robots
    count (every v bounded away from 0). Nodes that ignore the lists (as before them) break the sums: robot 0
    takes shares robot 3 never allotted to it and leaves its own to robot 3 uncollected (measured: the weights
    sum to 4.09, the curvatures are 2.3 % off)."""
    nodes, events = _one_sided_team(cycles=2)
    agents = [nd.agent for nd in nodes]
    assert [nd.stats.unlisted for nd in nodes] == [2, 0, 0, 0]  # once per cycle
    drops = [(e["cycle"], e["round"], e["peers"]) for e in events[0] if e["event"] == "unlisted"]
    assert drops == [(0, 0, [3]), (1, 0, [3])]
    deg = np.array([int(a.cycle_deg[0]) for a in agents])
    np.testing.assert_array_equal(deg, [2, 3, 3, 2])  # 0: {1, 2}, 1: {0, 2, 3}, 2: {0, 1, 3}, 3: {1, 2}
    v = np.array([float(a.state.v[0]) for a in agents])
    assert abs(v.sum() - 4.0) < 1e-13  # measured 7e-15
    np.testing.assert_allclose(v, 4.0 * (1 + deg) / (1 + deg).sum(), rtol=0, atol=1e-13)
    hess = sum(a.state.hess[0] for a in agents)
    q = sum(a.state.q[0] for a in agents)
    assert np.abs(hess).max() > 100.0  # curvature the team tracks (its gradient is 0 to 1e-18 here)
    assert np.abs(q - hess).max() < 1e-13 * np.abs(hess).max()  # measured 9.8e-16 of it
    blind = [nd.agent for nd in _one_sided_team(cycles=2, ignore_lists=True)[0]]
    assert abs(sum(float(a.state.v[0]) for a in blind) - 4.0) > 0.05  # measured 0.091


def test_nodes_refuse_a_team_larger_than_a_round_message_can_list() -> None:
    from types import SimpleNamespace

    from formation_mpc.runtime.messages import MAX_LISTED
    from formation_mpc.runtime.node import runtime_support

    with pytest.raises(UsageError, match=f"agents.count {MAX_LISTED + 2}: a node's ROUND messages list at most"):
        runtime_support(SimpleNamespace(n_agents=MAX_LISTED + 2))  # type: ignore[arg-type]
