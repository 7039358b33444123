"""The per-robot runtime: nodes reproduce the simulator in lock-step, and run in real time over Zenoh.

Zenoh tests run real processes on loopback only (multicast scouting off, explicit endpoints); every wait is
bounded (ready/stop timeouts in `launch`, lock-step waits in `Node`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from formation_mpc.runtime.launch import launch_zenoh, run_inproc
from formation_mpc.scenario import load_scenario
from formation_mpc.sim import TeamSetup, simulate


def _ref(*overrides: str):
    return simulate(TeamSetup.from_scenario(load_scenario("paper-line", list(overrides))))


def test_inproc_lockstep_nodes_reproduce_simulate(tmp_path: Path) -> None:
    """7 nodes (threads, one AgentMPC and one 1-agent plant each) on the in-process bus == `simulate` to 1e-9."""
    ov = ["world.duration=2.0"]
    got = run_inproc("paper-line", ov, tmp_path, lockstep=True, pose_every=1, timeout_s=120).result
    ref = _ref(*ov)
    assert got.poses.shape == ref.poses.shape == (201, 7, 3)
    assert got.theta.shape == ref.theta.shape == (5, 7, 4)
    np.testing.assert_allclose(got.time, ref.time, atol=1e-12)
    np.testing.assert_allclose(got.poses, ref.poses, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.theta, ref.theta, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.leader, ref.leader, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.desired, ref.desired, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.team_cost, ref.team_cost, rtol=1e-9)
    assert (tmp_path / "run.npz").exists() and (tmp_path / "summary.json").exists()


@pytest.mark.network
def test_zenoh_lockstep_processes_reproduce_simulate(tmp_path: Path) -> None:
    """3 node processes over Zenoh (loopback) in lock-step == `simulate` of the same 3-robot line to 1e-9."""
    ov = ["agents.count=3", "formation.count=3", "world.duration=1.2"]
    res = launch_zenoh("paper-line", ov, tmp_path, lockstep=True, pose_every=1, ready_timeout_s=90, timeout_s=120)
    got, ref = res.result, _ref(*ov)
    assert got.poses.shape == ref.poses.shape == (121, 3, 3)
    np.testing.assert_allclose(got.poses, ref.poses, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.theta, ref.theta, rtol=0, atol=1e-9)
    assert sum(res.recorder_drops.values()) == 0
