"""`FormationController`: Algorithm 1 from measured poses; `simulate` is the plant loop around it.

simulate == a hand loop of `controller.step` over the plant == the same with the rounds spread over the steps
of each cycle (the step that begins a cycle running fewer, the agreement rounds not counted), bit for bit (the
runtime tests add: == lock-step nodes).
"""

from __future__ import annotations

import numpy as np
import pytest

from formation_mpc.controller import FormationController, SwitchEvent, WaypointEvent
from formation_mpc.plant import ActuatorNoise, InputDelay, Unicycle, WheelLimits
from formation_mpc.result import RunResult
from formation_mpc.scenario import load_scenario
from formation_mpc.setup import TeamSetup
from formation_mpc.sim import simulate

SHORT = ["waypoints.points=[[3.5,0.0],[6.0,0.5]]", "world.duration=6.0"]


def _hand_loop(setup: TeamSetup, rounds_per_step: int | None, **schedule: object) -> tuple[np.ndarray, list]:
    """The plant loop a user writes: poses → controller.step → the exact unicycle; (poses (T, N, 3), switches)."""
    ctrl = FormationController(setup, rounds_per_step=rounds_per_step, **schedule)  # type: ignore[arg-type]
    events: list[SwitchEvent] = []
    ctrl.listeners.append(lambda e: events.append(e) if isinstance(e, SwitchEvent) else None)
    plant, poses, out = Unicycle(), setup.poses0.copy(), []
    for k in range(setup.n_cycles * setup.steps_per_cycle + 1):
        u = ctrl.step(setup.step_time(k), poses)
        out.append(poses)
        if ctrl.done:
            break
        poses = plant.step(poses, u, setup.plant_dt)
    return np.array(out), events


def _assert_same_run(a: RunResult, b: RunResult) -> None:
    for key, value in a.arrays().items():
        np.testing.assert_array_equal(value, b.arrays()[key], err_msg=key)


def _check_equal(overrides: list[str], ref: RunResult | None = None) -> RunResult:
    """ref: simulate's run of these overrides, when the caller has it."""
    setup = TeamSetup.from_scenario(load_scenario("paper-line", overrides))
    ref = simulate(setup) if ref is None else ref
    spread = simulate(setup, rounds_per_step=3)  # 40 rounds over 14 of the 40 steps of a cycle
    one = simulate(setup, rounds_per_step=1)
    _assert_same_run(ref, spread)
    _assert_same_run(ref, one)
    # a cycle's first step runs one round, the agreement rounds run with the last gradient rounds
    poses, events = _hand_loop(setup, rounds_per_step=2, setup_rounds=1, free_agreement=True)
    np.testing.assert_array_equal(poses, ref.poses)
    np.testing.assert_array_equal(np.array([e.log.theta for e in events]), ref.theta)
    np.testing.assert_array_equal(np.array([e.time for e in events]), ref.cycle_time)
    return ref


def test_simulate_equals_a_hand_loop_and_spread_rounds() -> None:
    ref = _check_equal(SHORT)
    assert ref.waypoint_index.max() == 1  # a waypoint switch happened in between
    assert ref.theta_spread.max() > 0.0 or np.abs(ref.theta[-1] - ref.theta[0]).max() > 1e-3


def test_simulate_equals_a_hand_loop_with_drops_and_flooding() -> None:
    _check_equal(["world.duration=2.0", "graph.drop_probability=0.3", "optimizer.agreement=flood"])


@pytest.mark.slow
def test_simulate_equals_a_hand_loop_and_spread_rounds_over_the_whole_paper_line(builtin_run) -> None:
    ref = _check_equal([], builtin_run("paper-line"))
    assert ref.reached


def test_listeners_hear_every_switch_and_each_waypoint() -> None:
    setup = TeamSetup.from_scenario(load_scenario("paper-line", SHORT))
    events: list[object] = []
    ctrl = FormationController(setup, rounds_per_step=5)
    ctrl.listeners.append(events.append)
    r = simulate(setup, controller=ctrl)
    switches = [e for e in events if isinstance(e, SwitchEvent)]
    waypoints = [e for e in events if isinstance(e, WaypointEvent)]
    assert len(switches) == r.cycle_time.shape[0]
    np.testing.assert_array_equal([e.log.cost for e in switches], r.team_cost)
    np.testing.assert_array_equal([e.log.theta_spread for e in switches], r.theta_spread)
    assert [e.waypoint for e in waypoints] == [1] + ([1] if r.reached else [])
    assert waypoints[0].cycle == int(np.flatnonzero(np.diff(r.waypoint_index))[0])


def test_controller_at_a_period_that_does_not_divide_the_cycle() -> None:
    """At the Robotarium's 0.033 s the switches land on the first step at or after each t_0 = c δ; the team still
    keeps formation (commands held 0.033 s against a 0.01 s model)."""
    setup = TeamSetup.from_scenario(load_scenario("paper-line", ["world.duration=4.0", "obstacles=[]"]))
    ctrl = FormationController(setup, rounds_per_step=3)
    times: list[float] = []
    ctrl.listeners.append(lambda e: times.append(e.time) if isinstance(e, SwitchEvent) else None)
    plant, poses, t = Unicycle(), setup.poses0.copy(), 0.0
    switch_steps = []
    for k in range(int(4.0 / 0.033)):
        t = k * 0.033
        before = len(times)
        poses = plant.step(poses, ctrl.step(t, poses), 0.033)
        if len(times) > before:
            switch_steps.append(t)
    np.testing.assert_allclose(times, 0.4 * np.arange(1, len(times) + 1), rtol=0, atol=1e-12)
    assert all(0.0 <= s - c < 0.033 for s, c in zip(switch_steps, times, strict=True))
    err = np.linalg.norm(poses[:, :2] - ctrl.desired_points(t), axis=1)
    assert err.max() < 0.1  # within ε of the commanded points


def test_plants_for_model_mismatch() -> None:
    setup = TeamSetup.from_scenario(load_scenario("paper-line", ["world.duration=2.0"]))
    ref = simulate(setup)
    # wrappers that do nothing are the exact unicycle, bit for bit
    _assert_same_run(ref, simulate(setup, plant=InputDelay(Unicycle(), 0)))
    _assert_same_run(ref, simulate(setup, plant=ActuatorNoise(Unicycle())))
    # unsaturated wheels: the same motion up to the rounding of (v, ω) → wheel speeds → (v, ω)
    wide = simulate(setup, plant=WheelLimits(Unicycle(), axle=0.1, wheel_max=100.0))
    np.testing.assert_allclose(wide.poses, ref.poses, rtol=0, atol=1e-12)
    tight = simulate(setup, plant=WheelLimits(Unicycle(), axle=0.1, wheel_max=0.45))
    assert np.abs(tight.poses - ref.poses).max() > 1e-3
    noisy = simulate(setup, plant=ActuatorNoise(Unicycle(), relative=(0.05, 0.05), absolute=(0.01, 0.05), seed=3))
    late = simulate(setup, plant=InputDelay(Unicycle(), 5))
    for r in (noisy, late):
        assert np.all(np.isfinite(r.poses))
        assert 0.0 < np.abs(r.poses - ref.poses).max() < 0.2  # different, still a formation
    # a delayed plant stands still for the delay
    np.testing.assert_array_equal(late.poses[:6], np.broadcast_to(setup.poses0, (6, *setup.poses0.shape)))


def test_step_before_start_and_after_the_end() -> None:
    setup = TeamSetup.from_scenario(load_scenario("paper-line", ["world.duration=0.4"]))
    ctrl = FormationController(setup)
    assert ctrl.step(0.0, setup.poses0).shape == (7, 2)
    with pytest.raises(ValueError, match="rounds_per_step"):
        FormationController(setup, rounds_per_step=0)
    with pytest.raises(ValueError, match="setup_rounds"):
        FormationController(setup, setup_rounds=-1)
    u = ctrl.step(0.4, setup.poses0)  # the only cycle's switch: the task is over, the robots stand
    assert ctrl.done
    np.testing.assert_array_equal(u, 0.0)
