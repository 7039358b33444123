"""The scenario's `faults:` schedule: validated field by field, followed by the simulator through the controller,
and by in-process lock-step nodes (a killed node stops, a fresh one rejoins) with the same result."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from formation_mpc.errors import ScenarioError, UsageError
from formation_mpc.result import RunResult
from formation_mpc.runtime.launch import run_inproc
from formation_mpc.scenario import load_scenario
from formation_mpc.setup import TeamSetup
from formation_mpc.sim import simulate

# paper-line's 7 robots abreast: kill 2 at 1.0 s and 5 at 1.3 s (effective at the cycle starts 1.2 s and 1.6 s),
# rejoin 2 at 2.8 s (a cycle start); the survivors stay connected (range 2 m, 0.5 m apart)
FAULTS = ("faults=[{time: 1.0, agent: 2, action: kill}, {time: 1.3, agent: 5, action: kill}, "
          "{time: 2.8, agent: 2, action: rejoin}]")  # fmt: skip
OV = ["world.duration=6.0", FAULTS]
DESIRED_ATOL = 1e-14  # [m]


def _faults(*events: str) -> list[str]:
    return ["world.duration=6.0", f"faults=[{', '.join(events)}]"]


@pytest.mark.parametrize(
    ("events", "needle"),
    [
        (["{time: 1.0, agent: 7, action: kill}"], "faults[0].agent = 7: must be an agent index 0..6"),
        (["{time: 1.0, agent: -1, action: kill}"], "faults[0].agent = -1: must be an integer >= 0"),
        (["{time: 1.0, agent: 1.5, action: kill}"], "faults[0].agent = 1.5: must be an integer"),
        (["{time: 1.0, agent: 2, action: rejoin}"], "faults[0].action = 'rejoin': agent 2 is alive at 1 s (never"),
        (
            ["{time: 1.0, agent: 2, action: kill}", "{time: 2.0, agent: 2, action: kill}"],
            "faults[1].action = 'kill': agent 2 is already dead at 2 s (killed by faults[0]); rejoin it first",
        ),
        (
            ["{time: 1.0, agent: 2, action: kill}", "{time: 1.1, agent: 2, action: rejoin}"],
            "faults[1].time = 1.1: agent 2's rejoin takes effect at the same cycle start (1.2 s) as faults[0]",
        ),
        (["{time: -0.5, agent: 2, action: kill}"], "faults[0].time = -0.5: must be a number >= 0"),
        (["{time: 5.7, agent: 2, action: kill}"], "faults[0].time = 5.7: must be at most 5.6 s, the last cycle"),
        (["{time: 1.0, agent: 2, action: crash}"], "faults[0].action = 'crash': must be one of kill, rejoin"),
        (["{time: 1.0, agent: 2}"], "faults[0].action is required"),
        (["{time: 1.0, agent: 2, action: kill, when: 3}"], "unknown key 'faults[0].when'"),
        ([f"{{time: 1.0, agent: {i}, action: kill}}" for i in range(7)], "action: 'kill'}: leaves no agent alive"),
    ],
)
def test_bad_fault_entries_get_one_line_naming_the_field(events: list[str], needle: str) -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("paper-line", _faults(*events))
    message = str(info.value)
    assert "\n" not in message
    assert needle in message, message


def test_faults_must_be_a_list() -> None:
    with pytest.raises(ScenarioError, match=r"^faults = 3: must be a list of \{time: s, agent: i, action"):
        load_scenario("paper-line", ["faults=3"])


def test_a_rejoin_needs_an_agent_running_on_from_the_cycle_before() -> None:
    # agent 0 alone survives 1.2..2.0, then dies as 1 rejoins at the same cycle start: nobody to adopt from
    events = [f"{{time: 1.0, agent: {i}, action: kill}}" for i in range(1, 7)]
    events += ["{time: 2.0, agent: 0, action: kill}", "{time: 2.0, agent: 1, action: rejoin}"]
    with pytest.raises(ScenarioError, match=r"^faults\[7\] = .*: no agent runs on from the cycle before"):
        load_scenario("paper-line", _faults(*events))


def test_the_schedule_round_trips_and_resolves_to_cycles() -> None:
    scn = load_scenario("paper-line", OV)
    assert load_scenario("paper-line", OV).to_dict()["faults"] == [
        {"time": 1.0, "agent": 2, "action": "kill"}, {"time": 1.3, "agent": 5, "action": "kill"},
        {"time": 2.8, "agent": 2, "action": "rejoin"}]  # fmt: skip
    setup = TeamSetup.from_scenario(scn)
    assert [(f.agent, f.action, f.cycle) for f in setup.faults] == [(2, "kill", 3), (5, "kill", 4), (2, "rejoin", 7)]
    assert setup.alive_in(2).all()
    assert setup.alive_in(3).tolist() == [True, True, False, True, True, True, True]
    assert setup.alive_in(6).tolist() == [True, True, False, True, True, False, True]
    assert setup.alive_in(7).tolist() == [True, True, True, True, True, False, True]
    assert setup.adopt_source(7) == 0


def test_simulator_kills_and_rejoins_through_the_controller() -> None:
    """Killed: zero commands from its cycle start on, the robot stands, nobody negotiates with it (it reports
    NaN); rejoined: at its cycle start it executes agent 0's values, tracking from its own gradient."""
    from formation_mpc.controller import FormationController

    setup = TeamSetup.from_scenario(load_scenario("paper-line", OV))
    ctrl = FormationController(setup)
    seen: dict[int, dict] = {}

    def spy(event) -> None:
        if hasattr(event, "log"):
            y = ctrl.team.state.y
            assert y is not None  # the tracking rule (the built-in's)
            seen[event.cycle] = {"y2": y[2].copy(), "exec": ctrl.team.theta_exec.copy()}

    ctrl.listeners.append(spy)
    res = simulate(setup, controller=ctrl)
    k_kill2, k_kill5, k_back = (round(t / setup.plant_dt) for t in (1.2, 1.6, 2.8))
    # killed: zero inputs, standing still until the rejoin (5 for the rest of the run)
    assert np.all(res.inputs[k_kill2:k_back, 2] == 0.0)
    assert np.all(res.poses[k_kill2 : k_back + 1, 2] == res.poses[k_kill2, 2])
    assert np.all(res.inputs[k_kill5:-1, 5] == 0.0)
    assert np.all(res.poses[k_kill5:, 5] == res.poses[k_kill5, 5])
    assert np.any(res.inputs[k_kill2 - 1, 2] != 0.0)
    assert np.any(res.inputs[k_back, 2] != 0.0)
    # its switches report nothing while dead; the survivors' spread excludes it
    dead2 = (res.cycle_time > 1.2 + 1e-9) & (res.cycle_time < 2.8 + 1e-9)
    assert np.all(np.isnan(res.theta[dead2, 2]))
    assert np.all(np.isfinite(res.theta[~dead2, 2]))
    assert np.all(np.isnan(res.theta[res.cycle_time > 1.6 + 1e-9, 5]))
    assert np.all(np.isfinite(res.theta[:, [0, 1, 3, 4, 6]]))
    # the rejoin at cycle 7 (t = 2.8 s): agent 0's executed values; its tracked gradient restarted from its own,
    # so after the cycle's rounds it differs from where it was when it died
    assert 2 in ctrl.alive.nonzero()[0]
    last_dead, first_back = seen[6], seen[7]
    np.testing.assert_array_equal(last_dead["exec"][2], seen[2]["exec"][2])  # dead: its values froze at the kill
    assert not np.allclose(first_back["y2"], last_dead["y2"])
    assert res.theta_spread[-1].max() < 1e-3  # it agrees with the team again


def _compare(got, ref, rejoin_window: tuple[float, float]) -> None:
    """Everything the recorder writes bitwise equal to `simulate`, except what it cannot know (see below)."""
    assert got.poses.shape == ref.poses.shape
    np.testing.assert_allclose(got.time, ref.time, rtol=0, atol=1e-12)  # k·dt against the cycle start + j·dt
    np.testing.assert_array_equal(got.poses, ref.poses)
    np.testing.assert_array_equal(got.inputs[:-1][got_heard(got)], ref.inputs[:-1][got_heard(got)])
    np.testing.assert_array_equal(got.theta, ref.theta)  # NaN where dead, in both
    np.testing.assert_array_equal(got.leader, ref.leader)
    np.testing.assert_array_equal(got.theta_spread, ref.theta_spread)
    np.testing.assert_array_equal(got.leader_spread, ref.leader_spread)
    np.testing.assert_array_equal(got.waypoint_index, ref.waypoint_index)
    np.testing.assert_array_equal(got.min_separation, ref.min_separation)
    np.testing.assert_allclose(got.team_cost, ref.team_cost, rtol=1e-12)  # summed per node, in another order
    # desired points: the recorder rebuilds them from SWITCH reports; a rejoined robot's first report comes at
    # the end of its first cycle back, so in that cycle the recorder continues its values from before the kill
    # while the simulator has the adopted ones. Elsewhere equal up to the time stamps' last bits: the recorder
    # evaluates the leader's arc at k·dt, the simulator at the cycle start + j·dt (≤ 1e-15 s apart; measured
    # ≤ 9e-16 m here and ≤ DESIRED_ATOL over the whole paper-line).
    lo, hi = rejoin_window
    window = (ref.time >= lo - 1e-9) & (ref.time < hi - 1e-9)
    np.testing.assert_allclose(got.desired[~window], ref.desired[~window], rtol=0, atol=DESIRED_ATOL)
    np.testing.assert_allclose(np.delete(got.desired[window], 2, axis=1), np.delete(ref.desired[window], 2, axis=1),
                               rtol=0, atol=DESIRED_ATOL)  # fmt: skip


def got_heard(got) -> np.ndarray:
    return np.isfinite(got.inputs[:-1, :, 0])


@pytest.fixture(scope="module")
def faults_ref() -> RunResult:
    """`simulate` of OV: what the in-process and the Zenoh lock-step nodes are compared with (one run for both)."""
    return simulate(TeamSetup.from_scenario(load_scenario("paper-line", OV)))


def test_inproc_lockstep_nodes_follow_the_faults_like_the_simulator(tmp_path: Path, faults_ref: RunResult) -> None:
    """The same faults in lock-step nodes: node 2 stops at 1.2 s and a fresh node 2 (zero state, its robot where
    it stood) rejoins at 2.8 s from node 0's SWITCH report; node 5 stops at 1.6 s. Poses, inputs, θ, leader
    estimates, spreads and waypoints bitwise equal to `simulate`."""
    res = run_inproc("paper-line", OV, tmp_path, lockstep=True, pose_every=1, timeout_s=300)
    ref = faults_ref
    got = res.result
    assert ref.theta.shape[0] == 15
    _compare(got, ref, (2.8, 3.2))
    ev2 = res.events[2]
    assert [e["cycle"] for e in ev2 if e["event"] == "killed"] == [3]
    rejoined = [e for e in ev2 if e["event"] == "rejoined"]
    assert [(e["cycle"], e["from"]) for e in rejoined] == [(7, 0)]
    assert [e["cycle"] for e in res.events[5] if e["event"] == "killed"] == [4]
    # nobody counts a dead robot as a neighbour; robot 2's line neighbours count it again after the rejoin
    for i in (1, 3):
        cycles = {e["cycle"]: e["nbrs"] for e in res.events[i] if e["event"] == "cycle"}
        assert all(2 not in cycles[c] for c in range(3, 7))
        assert all(2 in cycles[c] for c in range(7, 15))
    assert all(5 not in e["nbrs"] for i in (4, 6) for e in res.events[i] if e["event"] == "cycle" and e["cycle"] >= 4)


def test_faults_need_simulated_time(tmp_path: Path, capsys) -> None:
    from formation_mpc.cli import main

    with pytest.raises(UsageError, match="faults: are followed in simulated time"):
        run_inproc("paper-line", OV, tmp_path / "a", lockstep=False)
    args = ["launch", "paper-line", "--out", str(tmp_path / "run"), "--set", OV[0], "--set", FAULTS]
    assert main(args) == 2
    lines = [ln for ln in capsys.readouterr().err.strip().splitlines() if "compil" not in ln]
    assert len(lines) == 1, lines
    assert "faults: are followed in simulated time: launch with --lockstep" in lines[0]
    assert not (tmp_path / "run").exists()
    node = ["node", "--scenario", "paper-line", "--id", "2", "--listen-port", "1", "--lockstep", "--rejoin",
            "--set", OV[0], "--set", FAULTS]  # fmt: skip
    assert main(node) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "--lockstep --rejoin needs --rejoin-cycle C" in err[0]


@pytest.mark.network
def test_zenoh_lockstep_processes_follow_the_faults_like_the_simulator(tmp_path: Path, faults_ref: RunResult) -> None:
    """The same faults over Zenoh: node processes 2 and 5 exit at their kills, the launcher starts a fresh
    `node --lockstep --rejoin --rejoin-cycle 7` for robot 2 from the pose where it stood; survivors repeat their
    SWITCH report and cycle-start POSE (the recorder its GOAL) while they wait for it, since the new process may
    subscribe after those were sent. Equal to `simulate` as the in-process nodes are (~25 s)."""
    from formation_mpc.runtime.launch import launch_zenoh, read_events

    res = launch_zenoh("paper-line", OV, tmp_path, lockstep=True, pose_every=1, ready_timeout_s=120, timeout_s=300)
    ref = faults_ref
    _compare(res.result, ref, (2.8, 3.2))
    assert sum(res.recorder_drops.values()) == 0
    first = read_events(tmp_path / "nodes" / "node-2.jsonl")
    assert [e["cycle"] for e in first if e["event"] == "killed"] == [3]
    assert [(e["cycle"], e["from"]) for e in res.events[2] if e["event"] == "rejoined"] == [(7, 0)]
    assert [e["cycle"] for e in res.events[5] if e["event"] == "killed"] == [4]
    assert not (tmp_path / "nodes" / "node-5-r1.jsonl").exists()


@pytest.mark.slow
def test_inproc_lockstep_nodes_equal_simulate_bitwise_over_the_whole_paper_line(tmp_path: Path, builtin_run) -> None:
    """The built-in paper-line to its last waypoint (~50 s, ~125 cycles, 4 waypoints, obstacle gates A and B):
    7 lock-step nodes on the in-process bus == `simulate`, bitwise (~70 s on this machine)."""
    res = run_inproc("paper-line", [], tmp_path, lockstep=True, pose_every=1, timeout_s=600)
    ref = builtin_run("paper-line")
    got = res.result
    assert ref.reached
    assert got.reached
    assert ref.waypoint_index.max() == 3
    assert ref.theta.shape[0] > 100
    _compare(got, ref, (0.0, 0.0))
