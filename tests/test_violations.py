"""summary.json's near-collisions (robot pairs under the minimum distance) and boundary violations (centres outside
world.bounds), and the one warning line the CLI prints: closed-form cases through both summary paths (in memory
and from a run's chunks), and a real run recounted from its run.npz."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from formation_mpc import cli
from formation_mpc.io import summarize, violation_warning
from formation_mpc.metrics import DEFAULT_ROBOT_RADIUS, near_collision_distance, outside_bounds, pairs_within
from formation_mpc.result import RunResult
from formation_mpc.runlog import ChunkLog, finalize

BOX = [-1.0, 1.0, -1.0, 1.0]
TIMES = np.array([0.0, 0.1, 0.2, 0.3, 0.4])


def _positions() -> np.ndarray:
    """3 robots over 5 steps: robot 1 is 0.10 m from robot 0 at t = 0.1 and 0.15 m at t = 0.3 (else 0.5 m);
    robot 2 is 0.3 m right of the box at t = 0.2 and 0.3, and 0.4 m above it at t = 0.4."""
    p = np.zeros((5, 3, 2))
    p[:, 1] = [0.5, 0.0]
    p[1, 1] = [0.1, 0.0]
    p[3, 1] = [0.15, 0.0]
    p[:, 2] = [0.9, 0.0]
    p[2:4, 2] = [1.3, 0.0]
    p[4, 2] = [1.0, 1.4]
    return p


def _result(scenario: dict[str, Any]) -> RunResult:
    pos = _positions()
    poses = np.concatenate([pos, np.zeros((5, 3, 1))], axis=-1)
    tau = np.array([[0.0, 0.0], [0.0, -0.5], [0.0, 0.5]])
    return RunResult(time=TIMES, poses=poses, inputs=np.zeros((5, 3, 2)), desired=pos.copy(),
                     cycle_time=np.zeros(0), theta=np.zeros((0, 3, 4)), leader=np.zeros((0, 3, 3)),
                     theta_spread=np.zeros((0, 4)), leader_spread=np.zeros((0, 2)), team_cost=np.zeros(0),
                     goal=np.zeros((0, 2)), waypoint_index=np.zeros(0, dtype=np.int64), tau=tau,
                     obstacles=np.zeros((0, 3)), waypoints=np.array([[5.0, 0.0]]), reached=False,
                     meta={"scenario": scenario, "seed": 0})  # fmt: skip


def _from_chunks(tmp_path: Path, result: RunResult) -> dict[str, Any]:
    """The summary of the same records streamed through a run log's chunks (the path of `run` and `launch`)."""
    out = tmp_path / "chunked"
    log = ChunkLog(out, 3, tau=result.tau, obstacles=result.obstacles, waypoints=result.waypoints,
                   meta=result.meta, chunk_bytes=200)  # several chunks  # fmt: skip
    for k in range(TIMES.size):
        log.add_step(time=result.time[k], poses=result.poses[k], inputs=result.inputs[k], desired=result.desired[k])
    log.close(complete=True)
    summary = finalize(out)
    assert json.loads((out / "summary.json").read_text())["near_collision_steps"] == summary["near_collision_steps"]
    return summary


def test_closed_form_counts_times_and_details_in_memory_and_from_chunks(tmp_path: Path) -> None:
    result = _result({"world": {"bounds": BOX}, "safety": {"min_distance": 0.2, "radius": 0.01}})
    for s in (summarize(result), _from_chunks(tmp_path, result)):
        assert s["near_collision_distance_m"] == 0.2  # safety.min_distance wins over the radius
        assert s["near_collision_steps"] == 2
        assert s["near_collision_pairs"] == 1
        assert s["near_collision_first_time_s"] == pytest.approx(0.1)
        (pair,) = s["violations"]["near_collisions"]
        assert pair["pair"] == [0, 1]
        assert pair["steps"] == 2
        assert pair["first_time_s"] == pytest.approx(0.1)
        assert pair["min_time_s"] == pytest.approx(0.1)
        assert pair["min_distance_m"] == pytest.approx(0.1, abs=1e-15)
        assert s["boundary_violation_steps"] == 3
        assert s["boundary_violation_robots"] == 1
        assert s["boundary_violation_first_time_s"] == pytest.approx(0.2)
        (robot,) = s["violations"]["boundary"]
        assert robot["robot"] == 2
        assert robot["steps"] == 3
        assert robot["max_outside_m"] == pytest.approx(0.4, abs=1e-12)  # straight above the edge at t = 0.4
    line = violation_warning(summarize(result))
    assert line is not None
    assert "\n" not in line
    assert "1 robot pair(s) closer than 0.200 m in 2 logged step(s), first at t = 0.10 s" in line
    assert "1 robot(s) outside world.bounds in 3 logged step(s), first at t = 0.20 s" in line


def test_minimum_distance_from_the_robot_radius_or_the_default() -> None:
    s = summarize(_result({"world": {"bounds": None}, "safety": {"radius": 0.06}}))  # 2 r = 0.12
    assert s["near_collision_distance_m"] == pytest.approx(0.12)
    assert s["near_collision_steps"] == 1  # 0.10 m at t = 0.1; 0.15 m at t = 0.3 is not under 0.12
    assert s["boundary_violation_steps"] is None
    assert s["violations"]["boundary"] == []
    line = violation_warning(s)
    assert line is not None
    assert "world.bounds" not in line
    assert near_collision_distance({}) == 2 * DEFAULT_ROBOT_RADIUS == near_collision_distance(None)
    assert near_collision_distance({"safety": {"min_distance": None, "radius": 0.05}}) == pytest.approx(0.1)
    assert near_collision_distance({"safety": {"enabled": False, "min_distance": 0.3}}) == 0.3
    clean = summarize(_result({"world": {"bounds": [-2.0, 2.0, -2.0, 2.0]}, "safety": {"min_distance": 0.05}}))
    assert clean["near_collision_steps"] == 0
    assert clean["near_collision_first_time_s"] is None
    assert clean["boundary_violation_steps"] == 0
    assert clean["boundary_violation_first_time_s"] is None
    assert violation_warning(clean) is None


def test_outside_bounds_and_pairs_within_closed_form() -> None:
    d = outside_bounds(np.array([[0.0, 0.0], [1.0, 1.0], [4.0, 0.5], [-4.0, -5.0]]), BOX)
    np.testing.assert_allclose(d, [0.0, 0.0, 3.0, 5.0])  # on the edge is inside; a corner: Euclidean
    pts = np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.4], [5.0, 5.0], [5.0, 5.0]])
    ij, dist = pairs_within(pts, 0.4)  # strictly under: (0, 2) at exactly 0.4 is not one
    order = np.lexsort(ij.T[::-1])
    assert ij[order].tolist() == [[0, 1], [3, 4]]
    np.testing.assert_allclose(dist[order], [0.3, 0.0])


def _recount(run_dir: Path, d_min: float, box: list[float]) -> tuple[int, set[tuple[int, int]], int, set[int]]:
    """Near-collision steps and pairs, boundary steps and robots of run.npz, by brute force over all pairs."""
    pos = np.load(run_dir / "run.npz")["poses"][:, :, :2]
    dist = np.linalg.norm(pos[:, :, None] - pos[:, None, :], axis=-1)
    i, j = np.triu_indices(pos.shape[1], k=1)
    close = dist[:, i, j] < d_min
    x, y = pos[..., 0], pos[..., 1]
    out = (x < box[0]) | (x > box[1]) | (y < box[2]) | (y > box[3])
    pairs = {(int(i[k]), int(j[k])) for k in np.flatnonzero(close.any(axis=0))}
    robots = set(np.flatnonzero(out.any(axis=0)).tolist())
    return int(close.any(axis=1).sum()), pairs, int(out.any(axis=1).sum()), robots


def test_real_run_matches_a_brute_force_recount_and_warns_once(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """open-field with robot 2 starting 0.046 m from robot 0, in an arena: the summary's counts equal a brute-force
    recount of run.npz, and one warning line is printed. Then the same trajectories against a box that they cross
    (the front robot moves past its start): the boundary counts equal the recount, first time and all."""
    box = [-2.0, 9.0, -0.7, 9.0]
    starts = "[[0.491,0,0],[0.082,0.287,0],[0.45,-0.02,0],[-0.328,0.574,0],[-0.328,-0.45,0]]"
    out = tmp_path / "run"
    argv = ["run", "open-field", "--set", "world.duration=1.2", "--set", f"world.bounds={json.dumps(box)}",
            "--set", f"agents.initial={starts}", "--set", "agents.initial_noise=[0,0]", "--out", str(out)]  # fmt: skip
    assert cli.main(argv) == 0
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if "warning:" in line]
    assert len(warnings) == 1
    assert warnings[0].startswith("formation-mpc run: warning: ")
    s = json.loads((out / "summary.json").read_text())
    near_steps, pairs, out_steps, robots = _recount(out, s["near_collision_distance_m"], box)
    assert near_steps > 0
    assert s["near_collision_steps"] == near_steps
    assert {tuple(p["pair"]) for p in s["violations"]["near_collisions"]} == pairs == {(0, 2)}
    assert s["near_collision_first_time_s"] == 0.0
    assert s["boundary_violation_steps"] == out_steps
    assert {r["robot"] for r in s["violations"]["boundary"]} == robots

    result = RunResult.load(out)
    x = result.poses[:, :, 0]
    assert x.max() > x[0].max() + 0.01  # the team moves ahead
    tight = [-2.0, 0.5 * float(x[0].max() + x.max()), -9.0, 9.0]  # the front robot crosses xmax halfway
    result.meta["scenario"]["world"]["bounds"] = tight
    again = summarize(result)
    _, _, out_steps, robots = _recount(out, s["near_collision_distance_m"], tight)
    assert out_steps > 0
    assert again["boundary_violation_steps"] == out_steps
    assert {r["robot"] for r in again["violations"]["boundary"]} == robots
    first = result.time[np.argmax(x.max(axis=1) > tight[1])]
    assert again["boundary_violation_first_time_s"] == first
