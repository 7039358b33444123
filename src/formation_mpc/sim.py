"""The team simulator: the plant loop around `FormationController`.

    >>> from formation_mpc import load_scenario, simulate
    >>> result = simulate(load_scenario("paper-line", ["world.duration=0.8"]), rounds_per_step=4)
    >>> result.cycle_time.tolist()
    [0.4, 0.8]

At every plant step k (time `TeamSetup.step_time(k)`) the controller gets the poses and returns the commands,
and the plant (`plant.default_plant` by default, or any `plant.Plant`) moves the robots by plant_dt; the controller's
switch events fill the per-cycle records. The run ends at the last waypoint or after the duration.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from formation_mpc.controller import Event, FormationController, SwitchEvent
from formation_mpc.metrics import min_separation
from formation_mpc.obstacles import clearance
from formation_mpc.plant import Plant, default_plant
from formation_mpc.result import RunResult
from formation_mpc.scenario import Scenario
from formation_mpc.setup import TeamSetup, speed_feasible_limits

if TYPE_CHECKING:
    from formation_mpc.runlog import ChunkLog

__all__ = ["RunResult", "TeamSetup", "simulate", "simulate_to_log", "speed_feasible_limits"]


def simulate(
    task: TeamSetup | Scenario,
    progress: Callable[[float, float], None] | None = None,
    *,
    plant: Plant | None = None,
    rounds_per_step: int | None = None,
    controller: FormationController | None = None,
) -> RunResult:
    """Run the team task to the last waypoint or the duration; returns its records.

    task: a `TeamSetup` or a `Scenario`; progress(t, duration): called after every switch; plant: what moves
    the robots (default `plant.default_plant`: the exact unicycle, its wheels limited where the scenario sets
    `agents.limits.wheel`); rounds_per_step: the controller's round budget per plant step
    (default: all rounds at a cycle's first step; the result is the same); controller: one built by the caller
    (e.g. with listeners), else one is built from the task.

    >>> result = simulate(load_scenario("paper-line"), plant=InputDelay(Unicycle(), 2))  # doctest: +SKIP
    >>> result.summary()["formation_mean_distance_m"]  # doctest: +SKIP
    """
    wall0 = _time.perf_counter()
    ctrl = controller or FormationController(task, rounds_per_step=rounds_per_step)
    setup = ctrl.setup
    plant = plant or default_plant(setup.limits)
    switches: list[SwitchEvent] = []

    def on_event(event: Event) -> None:
        if isinstance(event, SwitchEvent):
            switches.append(event)
        if progress is not None and isinstance(event, SwitchEvent):
            progress(event.time, setup.duration)

    ctrl.listeners.append(on_event)
    rec_t, rec_p, rec_u, rec_d = [], [], [], []

    def add_step(t: float, p: np.ndarray, u: np.ndarray, d: np.ndarray) -> None:
        rec_t.append(t)
        rec_p.append(p)
        rec_u.append(u)
        rec_d.append(d)

    try:
        _plant_loop(ctrl, plant, add_step)
    finally:
        ctrl.listeners.remove(on_event)
    poses_log = np.array(rec_p)
    logs = [e.log for e in switches]
    return RunResult(
        time=np.array(rec_t), poses=poses_log, inputs=np.array(rec_u), desired=np.array(rec_d),
        cycle_time=np.array([e.time for e in switches]), theta=np.array([lg.theta for lg in logs]),
        leader=np.array([lg.leader for lg in logs]), theta_spread=np.array([lg.theta_spread for lg in logs]),
        leader_spread=np.array([lg.leader_spread for lg in logs]), team_cost=np.array([lg.cost for lg in logs]),
        goal=np.array([e.goal for e in switches]), waypoint_index=np.array([e.waypoint for e in switches],
                                                                           dtype=np.int64),
        tau=setup.tau, obstacles=setup.obstacles, waypoints=setup.waypoints, reached=ctrl.goal_rule.reached,
        min_clearance=clearance(poses_log[:, :, :2], setup.obstacles).min(axis=1),
        min_separation=min_separation(poses_log[:, :, :2]), wall_time=_time.perf_counter() - wall0,
        optimality_gap=np.array([e.optimality_gap for e in switches if e.optimality_gap is not None]),
        meta={"scenario": setup.source, "seed": setup.seed, "optimizer": setup.optimizer,
              "log_every": setup.log_every},
    )  # fmt: skip


def _plant_loop(ctrl: FormationController, plant: Plant, add_step: Callable[..., None]) -> float:
    """Step controller and plant to the end; add_step(t, poses, inputs, desired) per logged step and once at the
    end (inputs NaN: none applied from there). Returns the end time [s]."""
    setup = ctrl.setup
    poses = setup.poses0.copy()
    k = 0
    while True:
        t = setup.step_time(k)
        u = ctrl.step(t, poses)
        if ctrl.done:
            break
        if k % setup.log_every == 0:
            add_step(t, poses, u, ctrl.desired_points(t))
        poses = plant.step(poses, u, setup.plant_dt)
        k += 1
    add_step(t, poses, np.full((setup.n_agents, 2), np.nan), ctrl.desired_points(t))
    return t


def simulate_to_log(
    task: TeamSetup | Scenario,
    log: ChunkLog,
    progress: Callable[[float, float], None] | None = None,
    *,
    plant: Plant | None = None,
    rounds_per_step: int | None = None,
    controller: FormationController | None = None,
) -> bool:
    """`simulate`, with the records streamed into `log` (`runlog.ChunkLog`) instead of kept in memory: memory
    stays bounded whatever the duration. Returns whether the last waypoint was reached; the caller closes the
    log (complete, or partial when this raised)."""
    ctrl = controller or FormationController(task, rounds_per_step=rounds_per_step)
    setup = ctrl.setup

    def on_event(event: Event) -> None:
        if isinstance(event, SwitchEvent):
            lg = event.log
            log.add_cycle(cycle_time=event.time, theta=lg.theta, leader=lg.leader, theta_spread=lg.theta_spread,
                          leader_spread=lg.leader_spread, team_cost=lg.cost, goal=event.goal,
                          waypoint_index=event.waypoint, optimality_gap=event.optimality_gap)  # fmt: skip
            if progress is not None:
                progress(event.time, setup.duration)

    def add_step(t: float, p: np.ndarray, u: np.ndarray, d: np.ndarray) -> None:
        log.add_step(time=t, poses=p, inputs=u, desired=d)

    ctrl.listeners.append(on_event)
    try:
        _plant_loop(ctrl, plant or default_plant(setup.limits), add_step)
    finally:
        ctrl.listeners.remove(on_event)
    return bool(ctrl.goal_rule.reached)
