"""Runtime faults over Zenoh with real processes: 2 of 5 nodes killed mid-run, one restarted and rejoining.

Loopback only, multicast scouting off; every wait is bounded (launch timeouts); `launch_zenoh` stops every
process it started in its `finally`.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from _signals import sigint_default
from formation_mpc.io import summarize
from formation_mpc.metrics import formation_error
from formation_mpc.runtime.launch import launch_zenoh, read_events
from formation_mpc.scenario import load_scenario
from formation_mpc.setup import TeamSetup
from formation_mpc.sim import simulate

# 5 robots abreast, 0.5 m apart, range 2.0 m: killing the non-adjacent robots 1 and 3 leaves the range graph
# connected (0-2 and 2-4 are 1.0 m apart). Five wall-clock nodes and the recorder fit 2 cores (a node needs about
# 0.15 CPU-s per 0.4 s cycle; eight starved each other and skipped most gradient rounds). No obstacles: what is
# tested is how the team copes with the faults, and with the obstacles of gate B beside the last waypoint the
# largest formation error is a matter of timing on 2 shared cores. The sim reaches the last of these waypoints
# with the robots on their desired points; where ω_l exceeds v_l / 1.0 m in a turn, the inner end robot must
# turn about and the error grows.
OV5 = ["formation.count=5", "agents.count=5", "waypoints.points=[[3.5,0.0],[6.0,0.5],[8.0,0.5],[10.0,1.0]]",
       "world.duration=30.0", "obstacles=[]"]  # fmt: skip
KILLED = (1, 3)
RESTARTED = 1
SURVIVORS = [0, 2, 4]
KILL_AT_S = 2.0  # team-clock time of the kills
RESTART_AT_S = 2.5


def _first(events: list[dict], **match: object) -> dict | None:
    return next((e for e in events if all(e.get(k) == v for k, v in match.items())), None)


@pytest.mark.network
def test_zenoh_kill_two_of_five_nodes_then_restart_one(tmp_path: Path) -> None:
    """Kill robots 1 and 3 of 5 at t = 2 s and restart robot 1 at once:

    - every survivor logs each peer's leave < 1 s after its SIGKILL (liveliness: the killed process's sockets
      close) and no survivor has a dead robot in its neighbour set of a later cycle;
    - the team still reaches the last waypoint;
    - the survivors keep formation: their formation error after the kill (the similarity fit of the 6
      survivors to their own τ), from the kill until the last cycle, has a mean within ε/2 = 0.05 m of the
      simulator's 5-robot run, and no survivor is ever more than 0.5 m (5 ε) from its place in the fitted
      formation (rounds that miss their deadline on 2 shared cores widen the disagreement at the switches and
      can make the inner end robot turn about in a turn: ~0.09 m seen);
    - the restarted robot rejoins: it adopts a survivor's SWITCH (θ and leader estimate) before its first
      cycle, its neighbours log its join and count it in their neighbour sets again, and at every later
      switch its θ is within the survivors' own disagreement (+ 0.01) of every survivor's, with a median
      gap below 0.01 (the survivors' disagreement itself grows with the load of the 2 shared cores: rounds
      that miss their deadline; 0.1 was seen at one switch under a load average of 8).
    """
    st: dict[str, object] = {}

    def during(team) -> None:
        if team.start_time is None:
            return
        now = time.time() - team.start_time
        if "kill" not in st and now >= KILL_AT_S:
            st["kill"] = {i: team.kill(i) for i in KILLED}
        elif "kill" in st and "restart" not in st and now >= RESTART_AT_S:
            st["restart_pose"] = team.last_pose(RESTARTED)
            team.restart(RESTARTED)
            st["restart"] = time.time()

    res = launch_zenoh("paper-line", OV5, tmp_path, ready_timeout_s=90, timeout_s=90, during=during)
    assert "restart" in st
    kill_wall: dict[int, float] = st["kill"]  # type: ignore[assignment]
    first_log = read_events(tmp_path / "nodes" / f"node-{RESTARTED}.jsonl")
    restart_log = res.events[RESTARTED]

    # noticed within a second, and out of the graph
    for i in SURVIVORS:
        for dead in KILLED:
            leave = _first(res.events[i], event="peer_leave", peer=dead)
            assert leave is not None, f"agent {i} never saw {dead} leave"
            assert 0.0 <= leave["wall"] - kill_wall[dead] < 1.0
        later = [e for e in res.events[i] if e["event"] == "cycle" and e["wall"] > kill_wall[3] + 1.0]
        assert later
        assert all(3 not in e["nbrs"] for e in later)

    # reached, in formation
    s = res.summary
    assert s["final_waypoint_reached"]
    r = res.result
    sim = simulate(TeamSetup.from_scenario(load_scenario("paper-line", OV5)))
    ref = summarize(sim)
    # from the kill until the first node stopped (nodes stop at the cycle they learn the last waypoint was reached)
    # (its last cycle excluded: there the robots stop, each at its own step)
    t_end = (min(_first(res.events[i], event="done")["cycle"] for i in SURVIVORS) - 1) * 0.4  # type: ignore[index]
    after = (r.time >= KILL_AT_S + 0.5) & (r.time <= t_end)
    assert np.ptp(r.time[after]) > 10.0  # most of the run is compared (2.5 s .. ~18 s)
    sim_max = formation_error(sim.poses[:, SURVIVORS, :2], sim.tau[SURVIVORS]).max_distance.max()
    fe = formation_error(r.poses[after][:, SURVIVORS, :2], r.tau[SURVIVORS], times=r.time[after]).summary()
    print(f"\nsurvivors' formation error after the kill: mean {fe['mean_distance']:.4f} m, max "
          f"{fe['max_distance']:.4f} m (sim: mean {ref['formation_mean_distance_m']:.4f} m, survivors' max "
          f"{sim_max:.4f} m)")  # fmt: skip
    assert fe["mean_distance"] < ref["formation_mean_distance_m"] + 0.05
    assert fe["max_distance"] < 5 * 0.1  # 5 ε: no survivor leaves the formation (see the docstring)
    assert sim_max < 0.1

    # the dead robot 3 stays where it stopped (carried forward), the restarted one resumes where it stopped
    last3 = [e for e in read_events(tmp_path / "nodes" / "node-3.jsonl") if e["event"] == "pose"][-1]
    np.testing.assert_allclose(r.poses[-1, 3], last3["pose"], atol=1e-12)
    first_pose = next(e for e in restart_log if e["event"] == "pose")
    assert st["restart_pose"] == [e for e in first_log if e["event"] == "pose"][-1]["pose"]
    assert np.linalg.norm(np.subtract(first_pose["pose"][:2], st["restart_pose"][:2])) < 0.05  # type: ignore[index]

    # it rejoined: adopted a survivor's SWITCH before executing, seen alive and counted as a neighbour again
    rejoined = _first(restart_log, event="rejoined")
    adopted = _first(restart_log, event="adopted")
    assert rejoined is not None
    assert adopted is not None
    assert adopted["from"] in SURVIVORS
    first_cycle = _first(restart_log, event="cycle")
    assert first_cycle is not None
    assert first_cycle["cycle"] == adopted["cycle"]
    assert restart_log.index(adopted) < restart_log.index(first_cycle)
    for i in (0, 2):  # its neighbours in the line
        join = [e for e in res.events[i] if e["event"] == "peer_join" and e["peer"] == RESTARTED]
        assert join
        assert join[-1]["wall"] > st["restart"]
        assert any(
            RESTARTED in e["nbrs"] for e in res.events[i] if e["event"] == "cycle" and e["wall"] > join[-1]["wall"]
        )
    # out of range of everyone it follows the team's SWITCH reports; with a neighbour in range it negotiates
    negotiating = [e["cycle"] for e in restart_log if e["event"] == "cycle" and e["nbrs"]]
    assert negotiating, "the restarted robot never came within range of a neighbour"
    free = [0, 1, 3]
    for label, c0 in (("after adopting", adopted["cycle"]), ("negotiating", negotiating[0])):
        rows = np.flatnonzero(r.cycle_time > c0 * 0.4 + 1e-9)
        assert rows.size >= 5
        th = r.theta[rows][:, :, free]
        gap = np.abs(th[:, [RESTARTED]] - th[:, SURVIVORS]).max(axis=(1, 2))  # (rows,) worst pair with robot 1
        team = (th[:, SURVIVORS].max(axis=1) - th[:, SURVIVORS].min(axis=1)).max(axis=1)  # survivors' own spread
        print(f"{label} from cycle {c0}: max |θ_1 − θ_j| at {rows.size} later switches {gap.max():.2e} "
              f"(survivors among themselves up to {team.max():.2e})")  # fmt: skip
        assert np.all(np.isfinite(gap))
        assert np.all(gap <= team + 0.01)  # inside the team's own disagreement (+0.01)
        assert np.median(gap) < 0.01


def test_node_initial_pose_bad_input_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    """`--initial-pose` takes exactly three finite numbers; anything else exits 2 with one line naming it."""
    from formation_mpc.cli import main, pose_triple

    assert pose_triple("1.5,-2,0.25") == (1.5, -2.0, 0.25)
    for bad in ("1,2", "1,2,nan", "a,b,c"):
        code = main(["node", "--scenario", "paper-line", "--id", "0", "--listen-port", "1", "--initial-pose", bad])
        err = capsys.readouterr().err
        assert code == 2
        assert "--initial-pose" in err
        assert len(err.strip().splitlines()) == 1


def _procs_mentioning(text: str) -> list[int]:
    """PIDs of live (non-zombie) processes whose command line contains `text` (a test's unique directory)."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdecimal() or int(d.name) == os.getpid():
            continue
        try:
            cmdline = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmdline:
            found.append(int(d.name))
    return found


def _poll(cond: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() >= end:
            return False
        time.sleep(0.05)
    return True


def _started(out: Path, n: int) -> bool:
    return all(_first(read_events(out / "nodes" / f"node-{i}.jsonl"), event="start") for i in range(n))


@pytest.mark.network
def test_launch_ctrl_c_stops_every_process_it_started(tmp_path: Path) -> None:
    """SIGINT to a running `formation-mpc launch` (3 nodes + the recorder): it exits 130 and none of the 4
    processes it started survives it."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "formation_mpc.cli", "launch", "paper-line", "--set", "agents.count=3",
           "--set", "formation.count=3", "--duration", "30", "--out", str(out)]  # fmt: skip
    launcher = subprocess.Popen(
        cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, preexec_fn=sigint_default
    )
    try:
        assert _poll(lambda: _started(out, 3), 90.0), "the nodes did not start"
        children = _procs_mentioning(str(out / "keys"))
        assert len(children) == 4  # 3 nodes and the recorder
        os.kill(launcher.pid, signal.SIGINT)
        launcher.wait(timeout=30)
        assert launcher.returncode == 130
        assert _poll(lambda: not _procs_mentioning(str(out / "keys")), 10.0)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait(timeout=10)
        if launcher.stderr is not None:
            launcher.stderr.close()
        for pid in _procs_mentioning(str(out / "keys")):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.network
def test_launch_failure_stops_every_process_it_started(tmp_path: Path) -> None:
    """An exception inside a running launch (here from the `during` hook) propagates, and every node and the
    recorder are stopped before it does."""

    def during(team) -> None:
        if team.start_time is not None and time.time() > team.start_time + 0.5:
            raise RuntimeError("injected failure")

    with pytest.raises(RuntimeError, match="injected failure"):
        launch_zenoh("paper-line", ["agents.count=3", "formation.count=3", "world.duration=30"], tmp_path,
                     ready_timeout_s=90, timeout_s=60, during=during)  # fmt: skip
    try:
        assert not _procs_mentioning(str(tmp_path / "keys"))
    finally:
        for pid in _procs_mentioning(str(tmp_path / "keys")):
            os.kill(pid, signal.SIGKILL)


def test_rejoin_adopts_a_peers_switch_with_zero_integral_and_ignores_forgeries() -> None:
    """`Node.rejoin` (in process, wall-clock mode): a forged SWITCH changes nothing; an authentic one from an
    alive peer sets θ, θ̄, the executed leader pose, a zero integral, t_switch = t_0 of that cycle exactly, the
    next cycle and the peer's waypoint, and marks the node joining."""
    from formation_mpc.runtime.messages import Drop, SwitchMessage, encode, team_id
    from formation_mpc.runtime.node import Node
    from formation_mpc.runtime.transport import InProcBus

    setup = TeamSetup.from_scenario(load_scenario("paper-line"))
    key = os.urandom(32)
    bus = InProcBus()
    me, peer = bus.connect(3), bus.connect(2)
    node = Node(setup, 3, me, key, "team", lockstep=False, start_time=time.time() - 4.0)
    node.agent.z[:] = 1.0
    before = (node.agent.theta.copy(), node.agent.leader_exec.copy(), node.cycle)
    sw = SwitchMessage(team_id("team"), 2, 7, 4.003, (0.3, 0.8, 0.5, 0.1), (2.0, 0.5, 0.2), 1.0, 9, 1)
    peer.publish_round(encode(sw, b"some other key, not the team's!"))
    assert not node.rejoin(deadline_s=0.2)
    np.testing.assert_array_equal(node.agent.theta, before[0])
    np.testing.assert_array_equal(node.agent.leader_exec, before[1])
    assert node.cycle == before[2]
    assert not node.joining
    assert node.decoder.drops[Drop.BAD_MAC] == 1

    peer.publish_round(encode(sw, key))
    assert node.rejoin(deadline_s=2.0)
    a = node.agent
    np.testing.assert_array_equal(a.z[0], np.zeros(4))
    np.testing.assert_array_equal(a.theta_i, sw.theta)
    np.testing.assert_array_equal(a.theta_exec[0], sw.theta)
    np.testing.assert_array_equal(a.leader_exec[0], sw.leader_pose)
    np.testing.assert_array_equal(a.leader_est_i, sw.leader_pose)
    assert a.t_switch == 10 * setup.mpc.delta_execute
    assert node.cycle == 10
    assert node.goal.waypoint == 1
    assert node.joining


def test_start_time_from_flag_scenario_or_stdin(capsys: pytest.CaptureFixture[str]) -> None:
    """`--start-at` wins, else the scenario's world.start_time, else a START line (None); bad values: one line."""
    from formation_mpc.cli import main
    from formation_mpc.runtime.launch import resolve_start

    assert resolve_start("1765000000.5", 17.0) == 1765000000.5
    assert resolve_start(None, 1765000000.0) == 1765000000.0
    assert resolve_start(None, None) is None
    assert resolve_start("stdin", 1765000000.0) is None
    for bad in ("soon", "nan", "-3"):
        code = main(["node", "--scenario", "paper-line", "--id", "0", "--listen-port", "1", "--start-at", bad])
        err = capsys.readouterr().err
        assert code == 2
        assert "--start-at" in err
        assert len(err.strip().splitlines()) == 1


@pytest.mark.network
def test_node_alone_starts_at_the_scenarios_start_time(tmp_path: Path) -> None:
    """A node started by hand (no launcher, nothing on stdin) of a 1-robot team with world.start_time set waits
    for that instant, runs its 3 cycles aligned to it and exits 0; its start event carries the scenario's time."""
    import subprocess
    import sys

    from formation_mpc.runtime.keys import generate_key
    from formation_mpc.runtime.zenoh_transport import free_loopback_ports

    generate_key(tmp_path / "team.key")
    start = round(time.time() + 8.0, 3)  # leaves the node time to import and load its kernels
    log = tmp_path / "node-0.jsonl"
    cmd = [sys.executable, "-m", "formation_mpc.cli", "node", "--scenario", "open-field", "--id", "0",
           "--key-file", str(tmp_path / "team.key"), "--listen-port", str(free_loopback_ports(1)[0]),
           "--log", str(log), "--set", "agents.count=1", "--set", "formation.count=1", "--set", "world.duration=1.2",
           "--set", f"world.start_time={start}"]  # fmt: skip
    proc = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0, proc.stderr
    events = read_events(log)
    started = _first(events, event="start")
    assert started is not None
    assert started["start_time"] == start
    assert started["wall"] >= start - 8.0
    cycles = [e for e in events if e["event"] == "cycle"]
    assert [e["cycle"] for e in cycles] == [0, 1, 2]
    # each cycle began at start + c δ_execute (wall clock; a loaded host adds a few ms)
    for e in cycles:
        assert 0.0 <= e["wall"] - (start + 0.4 * e["cycle"]) < 0.2
    assert _first(events, event="done") is not None
