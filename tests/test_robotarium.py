"""The Robotarium adapter against the test double of the Robotarium's API, and the exported experiment."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from formation_mpc.cli import main
from formation_mpc.controller import FormationController
from formation_mpc.errors import UsageError
from formation_mpc.result import RunResult
from formation_mpc.robotarium import (
    check_arena,
    drive_to_poses,
    experiment_modules,
    go_to_pose,
    initial_conditions,
    run_on_robotarium,
    spread_rounds,
)
from formation_mpc.robotarium_fake import (
    COLLISION_DIAMETER,
    MAX_WHEEL_VELOCITY,
    TIME_STEP,
    FakeRobotarium,
    RobotariumContractError,
    wheel_speeds,
    within_actuator_limits,
)
from formation_mpc.scenario import load_scenario
from formation_mpc.setup import TeamSetup


def _fake(poses: np.ndarray) -> FakeRobotarium:
    return FakeRobotarium(number_of_robots=poses.shape[1], initial_conditions=np.asarray(poses, dtype=float))


# ----------------------------------------------------------------------------------------- the test double


def test_fake_enforces_the_call_order_and_the_initial_conditions_type() -> None:
    r = _fake(np.array([[0.0, 0.5], [0.0, 0.0], [0.0, 0.0]]))
    with pytest.raises(RobotariumContractError, match="without get_poses"):
        r.step()
    r.get_poses()
    with pytest.raises(RobotariumContractError, match="twice"):
        r.get_poses()
    r.set_velocities(np.arange(2), np.zeros((2, 2)))
    r.step()
    with pytest.raises(RobotariumContractError, match="float array"):
        FakeRobotarium(number_of_robots=2, initial_conditions=np.zeros((3, 2), dtype=int))
    with pytest.raises(RobotariumContractError, match=r"int in 1\.\.50"):
        FakeRobotarium(number_of_robots=51, initial_conditions=np.zeros((3, 51)))


def test_fake_moves_unicycles_clips_wheels_and_flags_each_violation() -> None:
    r = _fake(np.array([[0.0, 1.0], [0.0, 0.0], [0.0, np.pi / 2]]))
    r.get_poses()
    r.set_velocities(np.arange(2), np.array([[0.1, 0.1], [0.0, 0.0]]))
    r.step()
    x = r.get_poses()
    np.testing.assert_allclose(x[:, 0], [0.1 * TIME_STEP, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(x[:, 1], [1.0, 0.1 * TIME_STEP, np.pi / 2], atol=1e-15)
    assert r.errors == {"collision": 0, "boundary": 0, "actuator": 0}
    # a wheel over its limit: counted, clipped with the wheels' ratio kept
    u = np.array([[0.2, 0.0], [1.0, 0.0]])
    assert not within_actuator_limits(u)[0]
    r.set_velocities(np.arange(2), u)
    r.step()
    assert r.errors["actuator"] == 1
    moved = r.get_poses()[:, 0] - x[:, 0]
    v_applied = np.hypot(moved[0], moved[1]) / TIME_STEP
    peak = np.abs(wheel_speeds(u)[:, 0]).max()
    assert v_applied == pytest.approx(0.2 * MAX_WHEEL_VELOCITY / peak, rel=1e-3)
    # two robots closer than the collision diameter, one outside the arena
    r2 = _fake(np.array([[0.0, COLLISION_DIAMETER - 0.01, 1.7], [0.0, 0.0, 0.0], [0.0, np.pi, 0.0]]))
    r2.get_poses()
    r2.set_velocities(np.arange(3), np.zeros((2, 3)))
    r2.step()
    assert r2.errors == {"collision": 1, "boundary": 1, "actuator": 0}
    assert r2.call_at_scripts_end() == r2.errors


# ----------------------------------------------------------------------------------------- start-up drive


def test_start_up_drive_reaches_the_poses_within_the_wheel_limits() -> None:
    rng = np.random.default_rng(3)
    targets = np.c_[np.linspace(-1.0, 1.0, 6), rng.uniform(-0.3, 0.3, 6), rng.uniform(-np.pi, np.pi, 6)]
    start = targets.copy()
    start[:, :2] += rng.uniform(-0.15, 0.15, (6, 2))
    start[:, 2] += rng.uniform(-2.5, 2.5, 6)  # some must turn past a right angle (or drive backwards)
    u = go_to_pose(start, targets)
    assert np.all(within_actuator_limits(u.T))
    r = _fake(start.T)
    steps, x = drive_to_poses(r, targets)
    assert 0 < steps < 1000
    assert np.hypot(*(x[:, :2] - targets[:, :2]).T).max() <= 0.02
    assert r.errors["actuator"] == 0


def test_start_up_drive_that_cannot_finish_says_so() -> None:
    r = _fake(np.array([[0.0], [0.0], [0.0]]))
    with pytest.raises(UsageError, match="did not bring robots \\[0\\]"):
        drive_to_poses(r, np.array([[1.0, 0.0, 0.0]]), max_steps=5)


def test_a_scenario_outside_the_arena_is_refused() -> None:
    with pytest.raises(UsageError, match="outside the Robotarium's arena"):
        check_arena(TeamSetup.from_scenario(load_scenario("paper-line")))


# ----------------------------------------------------------------------------------------- the adapter


def test_robotarium_line_reaches_every_waypoint_without_a_flag_and_sends_the_controllers_commands() -> None:
    setup = TeamSetup.from_scenario(load_scenario("robotarium-line"))
    assert setup.plant_dt == TIME_STEP
    sent: list[np.ndarray] = []

    class Spy(FakeRobotarium):
        def set_velocities(self, ids, velocities):  # type: ignore[no-untyped-def]
            sent.append(np.array(velocities, dtype=float))
            super().set_velocities(ids, velocities)

    r = Spy(number_of_robots=setup.n_agents, initial_conditions=initial_conditions(setup))
    seen: list[tuple[float, np.ndarray]] = []
    run = run_on_robotarium(r, setup, on_step=lambda t, x, u: seen.append((t, x.copy())))
    res = run.result
    assert run.startup_steps > 10  # the initial conditions are off the start poses: the drive did work
    assert res.reached
    assert sorted(set(res.waypoint_index.tolist())) == [0, 1, 2]
    assert run.errors == {"collision": 0, "boundary": 0, "actuator": 0}
    # measured: closest offset points 0.182 m (limit 0.135), obstacle clearance 0.155 m
    assert r.closest > COLLISION_DIAMETER + 0.02
    assert res.min_clearance.min() > 0.1
    # the gate makes the line shrink below gamma = 1
    assert res.theta[:, :, 1].min() < 0.8
    # the commands the Robotarium got are the controller's: replay the poses it read into a fresh controller
    control = sent[run.startup_steps :]
    assert len(control) == len(seen) == run.steps
    ctrl = FormationController(setup, rounds_per_step=spread_rounds(setup))
    for (t, x), u in zip(seen, control, strict=True):
        np.testing.assert_array_equal(ctrl.step(t, x).T, u)
    np.testing.assert_array_equal(res.inputs[:-1], np.array([u.T for u in control])[:: setup.log_every])


def test_cli_robotarium_writes_the_run_files_of_run(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "r"
    assert main(["robotarium", "robotarium-line", "--set", "world.duration=3.3", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "collisions 0, boundary 0, actuator limits 0" in text
    assert main(["run", "robotarium-line", "--set", "world.duration=0.66", "--out", str(tmp_path / "sim")]) == 0
    assert {p.name for p in out.iterdir()} == {p.name for p in (tmp_path / "sim").iterdir()}
    assert {"run.npz", "run.json", "summary.json"} <= {p.name for p in out.iterdir()}
    res = RunResult.load(out)
    assert res.poses.shape[1:] == (5, 3)
    meta = json.loads((out / "run.json").read_text())
    assert meta["robotarium"]["violations"] == {"collision": 0, "boundary": 0, "actuator": 0}
    assert meta["backend"] in ("numba", "numpy")
    times = meta["robotarium"]["step_time_s"]
    assert 0 < times["p50"] <= times["p99"] <= times["max"]
    assert main(["robotarium", "robotarium-line", "--out", str(out)]) == 2  # not silently overwritten
    assert "--force" in capsys.readouterr().err
    assert main(["robotarium", "paper-line", "--out", str(tmp_path / "p")]) == 2
    assert "outside the Robotarium's arena" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------- the experiment


def test_export_holds_main_the_scenario_and_the_modules_it_imports(tmp_path: Path) -> None:
    out = tmp_path / "exp"
    assert main(["robotarium", "robotarium-line", "--export", str(out)]) == 0
    assert (out / "main.py").is_file()
    assert load_scenario(str(out / "scenario.yaml")) == load_scenario("robotarium-line")
    names = {str(p) for p in experiment_modules()}
    for needed in ("formation_mpc/numpy_kernels.py", "formation_mpc/controller.py", "formation_mpc/jit.py",
                   "formation_mpc/scenario/schema.py", "formation_mpc/robotarium.py"):  # fmt: skip
        assert needed in names
        assert (out / needed).is_file()
    assert not list(out.rglob("*.nb?"))


def _fake_rps(where: Path) -> Path:
    """A folder with an `rps.robotarium` module whose Robotarium is the test double (numpy only)."""
    pkg = where / "rps"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    src = Path(__file__).resolve().parents[1] / "src" / "formation_mpc" / "robotarium_fake.py"
    shutil.copyfile(src, pkg / "robotarium.py")
    return where


@pytest.mark.slow
def test_exported_experiment_runs_against_the_fake_in_a_venv_without_numba(tmp_path: Path) -> None:
    """A fresh venv with numpy, scipy, matplotlib and PyYAML only (what the Robotarium's servers offer of ours)."""
    env_dir = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(env_dir)], check=True, timeout=120)
    py = str(env_dir / "bin" / "python")
    subprocess.run([py, "-m", "pip", "install", "-q", "--disable-pip-version-check", "numpy", "scipy", "matplotlib",
                    "PyYAML"], check=True, timeout=900)  # fmt: skip
    listed = subprocess.run([py, "-m", "pip", "list", "--format=json"], capture_output=True, text=True, check=True)
    names = {p["name"].lower() for p in json.loads(listed.stdout)}
    assert not names & {"numba", "llvmlite", "formation-mpc", "eclipse-zenoh"}
    exp = tmp_path / "exp"
    # 3.3 s of the task (10 cycles) bounds the time: the NumPy backend runs slower than real time
    assert main(["robotarium", "robotarium-line", "--set", "world.duration=3.3", "--export", str(exp)]) == 0
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PYTHONPATH"] = str(_fake_rps(tmp_path / "sim"))
    env["MPLBACKEND"] = "Agg"
    proc = subprocess.run([py, str(exp / "main.py")], capture_output=True, text=True, timeout=900, env=env,
                          cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "collisions: 0 steps, boundary: 0 steps" in proc.stdout, proc.stdout
    assert "actuator limits: 0 steps" in proc.stdout
    assert "then 100 control steps" in proc.stdout, proc.stdout
