"""Crash-safe recording and process hygiene of `formation-mpc launch` (Zenoh on loopback, multicast scouting off).

3 robots in wall-clock time; the launcher, the recorder or a node is killed at a random time after the
recording started; every wait is bounded and every process a test started is killed in its `finally`.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from _signals import sigint_default
from formation_mpc import io
from formation_mpc.result import RunResult
from formation_mpc.runtime.launch import read_events

pytestmark = pytest.mark.network


@pytest.fixture(autouse=True)
def _compiled() -> None:
    from formation_mpc.warmup import ensure_compiled

    ensure_compiled()


def _launch(out: Path, duration: float = 30.0) -> subprocess.Popen:
    src = str(Path(__file__).resolve().parents[1] / "src")
    env = dict(os.environ, PYTHONPATH=src + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "formation_mpc.cli", "launch", "paper-line", "--set", "agents.count=3",
           "--set", "formation.count=3", "--duration", str(duration), "--out", str(out)]  # fmt: skip
    return subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env=env, preexec_fn=sigint_default)  # fmt: skip


def _procs(*texts: str) -> list[int]:
    """Processes (not this one) whose command line holds every text."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdecimal() or int(d.name) == os.getpid():
            continue
        try:
            cmdline = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if all(t in cmdline for t in texts):
            found.append(int(d.name))
    return found


def _poll(cond: Callable[[], bool], timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() >= end:
            return False
        time.sleep(0.02)
    return True


def _recording(out: Path) -> bool:
    started = all(any(e.get("event") == "start" for e in read_events(out / "nodes" / f"node-{i}.jsonl"))
                  for i in range(3))  # fmt: skip
    return started and (out / "chunks" / "steps-000000.npz").exists()


def _cleanup(launcher: subprocess.Popen, out: Path) -> None:
    if launcher.poll() is None:
        os.killpg(launcher.pid, signal.SIGKILL)
        launcher.wait(timeout=10)
    for pid in _procs(str(out / "keys")):
        os.kill(pid, signal.SIGKILL)


def _loads_partial(out: Path) -> RunResult:
    result = RunResult.load(out)
    arrays, meta = io.load_run(out)
    io.check_run(arrays, meta, str(out), tuple(io.RUN_SHAPES))
    assert meta["partial"] is True
    assert result.summary()["partial"] is True
    assert np.all(np.diff(result.time) > 0)
    return result


def test_sigkill_of_the_launcher_takes_its_children_along_and_leaves_a_partial_run(tmp_path: Path) -> None:
    """Twice, at a random time: SIGKILL of the launcher; its 4 children (3 nodes, the recorder) are gone within
    2 s, and the folder loads as a partial run."""
    rng = random.Random(7)
    for k in range(2):
        out = tmp_path / f"run{k}"
        launcher = _launch(out)
        try:
            assert _poll(lambda out=out: _recording(out), 120.0), "the launch did not start recording"
            time.sleep(rng.uniform(0.0, 2.0))
            assert len(_procs(str(out / "keys"))) == 4
            os.kill(launcher.pid, signal.SIGKILL)
            launcher.wait(timeout=10)
            assert _poll(lambda out=out: not _procs(str(out / "keys")), 2.0), "a child outlived the launcher"
            _loads_partial(out)
        finally:
            _cleanup(launcher, out)


def test_sigkill_of_the_recorder_leaves_a_partial_run_and_one_line(tmp_path: Path) -> None:
    out = tmp_path / "run"
    launcher = _launch(out)
    try:
        assert _poll(lambda: _recording(out), 120.0)
        time.sleep(random.Random(3).uniform(0.5, 2.0))
        (recorder,) = _procs(" record ", str(out / "keys"))
        os.kill(recorder, signal.SIGKILL)
        _, err = launcher.communicate(timeout=60)
        assert launcher.returncode == 1
        assert "recorder exited early" in err
        assert _poll(lambda: not _procs(str(out / "keys")), 10.0)
        assert _loads_partial(out).time.shape[0] >= 1
    finally:
        _cleanup(launcher, out)


def test_ctrl_c_on_launch_writes_a_partial_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    launcher = _launch(out)
    try:
        assert _poll(lambda: _recording(out), 120.0)
        time.sleep(1.0)
        os.kill(launcher.pid, signal.SIGINT)
        _, err = launcher.communicate(timeout=60)
        assert launcher.returncode == 130
        assert f"partial run in {out}" in err
        manifest = json.loads((out / "manifest.json").read_text())
        assert manifest["complete"] is False
        assert not (out / "chunks").exists()
        result = _loads_partial(out)
        assert 0.5 < result.time[-1] < 30.0
    finally:
        _cleanup(launcher, out)


def test_a_dead_node_is_reported_and_left_out_of_the_formation_error(tmp_path: Path) -> None:
    """SIGKILL of robot 1's node: the launch ends with exit 1 and one line naming robot 1, the summary lists
    it as dead and its frozen poses are not in the formation measures."""
    out = tmp_path / "run"
    launcher = _launch(out, duration=8.0)
    try:
        assert _poll(lambda: _recording(out), 120.0)
        time.sleep(1.0)
        (node,) = _procs(" node ", "--id 1 ", str(out / "keys"))
        os.kill(node, signal.SIGKILL)
        _, err = launcher.communicate(timeout=120)
        assert launcher.returncode == 1, err
        lines = [ln for ln in err.splitlines() if "died" in ln]
        assert len(lines) == 1
        assert "robot 1 died (node exit code -9)" in lines[0]
        summary = json.loads((out / "summary.json").read_text())
        assert summary["dead_robots"] == [1]
        result = RunResult.load(out)
        assert io.summarize(result, exclude=[1])["formation_max_distance_m"] == pytest.approx(
            summary["formation_max_distance_m"], rel=1e-12
        )
        # robot 1 stands still from its death on: its pose over the last cycles is constant
        np.testing.assert_array_equal(result.poses[-1, 1], result.poses[-20, 1])
    finally:
        _cleanup(launcher, out)


def test_the_recorder_keeps_poses_of_nodes_behind_real_time() -> None:
    """Wall-clock nodes on a busy computer fall behind real time; the recorder still files their POSEs (signed,
    in sequence) as long as they belong to the run, and drops only replays and messages older than the run."""
    from formation_mpc.runtime.messages import Drop, PoseMessage, encode, team_id
    from formation_mpc.runtime.recorder import Recorder
    from formation_mpc.scenario import load_scenario
    from formation_mpc.setup import TeamSetup

    setup = TeamSetup.from_scenario(load_scenario("paper-line", ["agents.count=2", "formation.count=2",
                                                                 "world.duration=10"]))  # fmt: skip
    key = bytes(range(32))

    class Wire:
        def __init__(self) -> None:
            self.inbox: list[bytes] = []

        def receive(self) -> list[bytes]:
            out, self.inbox = self.inbox, []
            return out

        def alive_peers(self) -> set[int]:
            return {0, 1}

        def publish_round(self, data: bytes) -> None:
            pass

    wire = Wire()
    clock = [1000.0]
    rec = Recorder(setup, wire, key, "team", lockstep=False, start_time=1000.0, clock=lambda: clock[0])
    team = team_id("team")

    def pose(sender: int, seq: int, t: float) -> bytes:
        return encode(PoseMessage(team, sender, seq, t, (t, float(sender), 0.0), (0.5, 0.0)), key)

    clock[0] = 1000.0 + 9.0  # 9 s into the run: node 0 is 8 s behind (measured: up to 241 s at a load of 32)
    wire.inbox = [pose(0, 1, 1.0), pose(1, 1, 8.9), pose(0, 1, 1.0)]
    rec.pump()
    assert sorted(rec.poses) == [100, 890]
    assert rec.poses[100][0][0] == (1.0, 0.0, 0.0)
    assert rec.decoder.drops[Drop.REPLAY] == 1
    clock[0] = 1000.0 + 40.0  # a message from before the run's 10 s plus four cycles is stale
    wire.inbox = [pose(1, 2, 9.0)]
    rec.pump()
    assert rec.decoder.drops[Drop.STALE] == 1
