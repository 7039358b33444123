"""Run a scenario's controller on the Robotarium: against any object with the Robotarium simulator's API.

    >>> from formation_mpc import load_scenario
    >>> from formation_mpc.robotarium import initial_conditions, run_on_robotarium
    >>> from formation_mpc.robotarium_fake import FakeRobotarium
    >>> from formation_mpc.setup import TeamSetup
    >>> setup = TeamSetup.from_scenario(load_scenario("robotarium-line", ["world.duration=0.66"]))
    >>> r = FakeRobotarium(number_of_robots=setup.n_agents, initial_conditions=initial_conditions(setup))
    >>> run = run_on_robotarium(r, setup)
    >>> run.errors["collision"], run.errors["boundary"]
    (0, 0)

The Robotarium's contract (its Python simulator, v2.1.0; `robotarium_fake` is a test double of it): every step,
exactly once each, `get_poses()` → (3, N), `set_velocities(ids, u)` with u (2, N) [v m/s, ω rad/s], `step()`,
the step being TIME_STEP = 0.033 s; at the end `call_at_scripts_end()`. The arena is x ∈ [−1.6, 1.6] m,
y ∈ [−1, 1] m; each wheel turns at most 0.2 m/s at its rim (|v ± 0.055 ω| ≤ 0.2).

`run_on_robotarium` first drives the robots onto the scenario's start poses (`drive_to_poses`: a go-to-pose
controller of its own, inside the wheel limits: turn towards the target, drive, then turn to the target
heading), then runs `FormationController` at the Robotarium's step, the controller's time t = k · TIME_STEP from
the end of the start-up, and records what `simulate` records, so `RunResult.save` / `io.write_run` write the
same run files as `formation-mpc run`.
"""

from __future__ import annotations

import ast
import math
import shutil
import time as _time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from formation_mpc.controller import Event, FormationController, SwitchEvent
from formation_mpc.errors import UsageError
from formation_mpc.metrics import min_separation
from formation_mpc.obstacles import clearance
from formation_mpc.result import RunResult
from formation_mpc.robotarium_fake import (
    BASE_LENGTH,
    BOUNDARIES,
    MAX_LINEAR_VELOCITY,
    MAX_ROBOTS,
    TIME_STEP,
)
from formation_mpc.scenario import Scenario
from formation_mpc.setup import TeamSetup

#: Start-up tolerances: position [m] and heading [rad] error at which a robot counts as on its start pose.
POSITION_TOL = 0.02
HEADING_TOL = 0.1
#: The start-up drive's share of the wheel-speed limit (the rest is margin for the Robotarium's own clipping).
STARTUP_SPEED_SHARE = 0.75


class RobotariumAPI(Protocol):
    """What the adapter needs of a Robotarium object (the simulator, the testbed or `FakeRobotarium`)."""

    def get_poses(self) -> NDArray[np.float64]: ...

    def set_velocities(self, ids: Any, velocities: NDArray[np.float64]) -> None: ...

    def step(self) -> None: ...


def wheel_scale(u: NDArray[np.float64], wheel_max: float = MAX_LINEAR_VELOCITY) -> NDArray[np.float64]:
    """Commands u (N, 2) [v, ω] scaled per robot (both together) so that |v ± ω L/2| ≤ wheel_max [m/s]."""
    peak = np.abs(u[:, 0]) + 0.5 * BASE_LENGTH * np.abs(u[:, 1])
    return u * np.minimum(1.0, wheel_max / np.maximum(peak, 1e-300))[:, None]


def go_to_pose(poses: NDArray[np.float64], targets: NDArray[np.float64], k_v: float = 1.0,
               k_w: float = 2.5) -> NDArray[np.float64]:  # fmt: skip
    """Commands (N, 2) [v m/s, ω rad/s] driving poses (N, 3) onto targets (N, 3), within the wheel limits.

    Far from its target position a robot turns towards it (or away, driving backwards, whichever is the smaller
    turn) and drives in proportion to the distance once facing it; within POSITION_TOL it turns in place to the
    target heading. The result is scaled into STARTUP_SPEED_SHARE of the wheel limit.
    """
    e = targets[:, :2] - poses[:, :2]
    dist = np.hypot(e[:, 0], e[:, 1])
    bearing = np.arctan2(e[:, 1], e[:, 0])
    err = _wrap(bearing - poses[:, 2])
    back = np.abs(err) > 0.5 * math.pi
    err = np.where(back, _wrap(err + math.pi), err)
    v = k_v * dist * np.cos(err) ** 3 * np.where(back, -1.0, 1.0)
    w = k_w * err
    at = dist <= POSITION_TOL
    v = np.where(at, 0.0, v)
    w = np.where(at, k_w * _wrap(targets[:, 2] - poses[:, 2]), w)
    return wheel_scale(np.stack([v, w], axis=1), STARTUP_SPEED_SHARE * MAX_LINEAR_VELOCITY)


def _wrap(a: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.arctan2(np.sin(a), np.cos(a))


def on_poses(poses: NDArray[np.float64], targets: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Per robot, whether its pose (N, 3) is within POSITION_TOL and HEADING_TOL of its target (N, 3)."""
    dist = np.hypot(*(targets[:, :2] - poses[:, :2]).T)
    return (dist <= POSITION_TOL) & (np.abs(_wrap(targets[:, 2] - poses[:, 2])) <= HEADING_TOL)


def drive_to_poses(r: RobotariumAPI, targets: NDArray[np.float64], max_steps: int = 3000) -> tuple[int, NDArray]:
    """Drive the Robotarium's robots onto targets (N, 3); returns (steps taken, the poses (N, 3) read last).

    Every step reads the poses once, commands `go_to_pose` and steps. Stops (with the next step's poses read,
    as the control loop needs them) once every robot is on its target; raises UsageError after max_steps.
    """
    ids = np.arange(targets.shape[0])
    for k in range(max_steps + 1):
        x = np.asarray(r.get_poses(), dtype=float).T.copy()
        if on_poses(x, targets).all():
            return k, x
        if k == max_steps:
            break
        r.set_velocities(ids, go_to_pose(x, targets).T)
        r.step()
    far = np.flatnonzero(~on_poses(x, targets))
    raise UsageError(f"the start-up drive did not bring robots {far.tolist()} onto their start poses in "
                     f"{max_steps} steps ({max_steps * TIME_STEP:.0f} s); check that the start poses are reachable "
                     "and apart")  # fmt: skip


def check_arena(setup: TeamSetup) -> None:
    """UsageError naming the field if the task does not fit the Robotarium (team size, starts and waypoints)."""
    n = setup.n_agents
    if n > MAX_ROBOTS:
        raise UsageError(f"agents.count = {n}: the Robotarium runs at most {MAX_ROBOTS} robots")
    xmin, xmax, ymin, ymax = BOUNDARIES
    for what, pts in (("the start poses (agents.initial)", setup.poses0[:, :2]), ("waypoints.points", setup.waypoints)):
        out = (pts[:, 0] < xmin) | (pts[:, 0] > xmax) | (pts[:, 1] < ymin) | (pts[:, 1] > ymax)
        if out.any():
            p = pts[np.flatnonzero(out)[0]]
            raise UsageError(f"{what}: ({p[0]:g}, {p[1]:g}) lies outside the Robotarium's arena x in [{xmin:g}, "
                             f"{xmax:g}] m, y in [{ymin:g}, {ymax:g}] m; scale the scenario to the arena")  # fmt: skip


def initial_conditions(setup: TeamSetup, offset: float = 0.04, heading: float = 0.4) -> NDArray[np.float64]:
    """Initial conditions (3, N) for a simulated Robotarium: the start poses displaced by the seeded draws
    (position up to `offset` [m] each way, heading up to `heading` [rad]), so the start-up drive has work."""
    rng = np.random.default_rng(setup.seed)
    n = setup.n_agents
    ic = setup.poses0.copy()
    ic[:, :2] += rng.uniform(-offset, offset, (n, 2))
    ic[:, 2] = _wrap(ic[:, 2] + rng.uniform(-heading, heading, n))
    return np.ascontiguousarray(ic.T, dtype=float)


def spread_rounds(setup: TeamSetup, free_agreement: bool = False) -> int:
    """Rounds per Robotarium step that spread a cycle's rounds over its steps (no step does a cycle's work);
    with free_agreement only its gradient rounds (`FormationController`'s free_agreement)."""
    steps = max(1, round(setup.mpc.delta_execute / TIME_STEP))
    return max(1, math.ceil((setup.mpc.pi_rounds if free_agreement else setup.mpc.rounds) / steps))


def setup_rounds(setup: TeamSetup, rounds_per_step: int) -> int:
    """How many fewer rounds the step that begins a cycle runs (`FormationController`'s setup_rounds): its
    curvature (the "tracking" and "jacobi" step rules: one more rollout per free component of θ, batched on the
    NumPy backend) and x_0 prediction take about as long as that many rounds; at most rounds_per_step − 1, and
    none when the cycle's gradient rounds would then not fit in its steps (agreement rounds, which roll nothing
    out, may run at the switch)."""
    st = setup.mpc
    if st.gains.step_rule == "fixed":
        return 0
    steps = max(1, round(st.delta_execute / TIME_STEP))
    n = min(int(np.count_nonzero(st.free)), rounds_per_step - 1)
    return n if steps * rounds_per_step - n >= st.pi_rounds else 0


@dataclass
class RobotariumRun:
    """A run on the Robotarium: its records (`result`), the start-up's length and the violations counted.

    errors: the Robotarium object's counts if it keeps them (`FakeRobotarium.errors`), else {}; step_time:
    the controller's compute time of each control step [s] (on the testbed a step has TIME_STEP for it), wall
    clock; step_cpu_time: the same in this process's CPU time (without the waits for a core of a busy machine).
    """

    result: RunResult
    startup_steps: int
    steps: int
    errors: dict[str, int] = field(default_factory=dict)
    step_time: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    step_cpu_time: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))


def run_on_robotarium(
    r: RobotariumAPI,
    setup: TeamSetup,
    *,
    startup: bool = True,
    rounds_per_step: int | None = None,
    controller: FormationController | None = None,
    on_step: Callable[[float, NDArray[np.float64], NDArray[np.float64]], None] | None = None,
) -> RobotariumRun:
    """Drive the robots onto the start poses (unless not `startup`), then run the team task to its end.

    rounds_per_step: default `spread_rounds` of the gradient rounds, the agreement rounds free (they roll
    nothing out) and the step that begins a cycle running `setup_rounds` fewer (the result does not depend on
    it, the longest step does).

    on_step(t, poses (N, 3), commands (N, 2)): called with what each control step read and sent. Does not call
    `call_at_scripts_end()` (the experiment's script does, once, at its very end).
    """
    check_arena(setup)
    wall0 = _time.perf_counter()
    n = setup.n_agents
    ids = np.arange(n)
    if startup:
        startup_steps, x = drive_to_poses(r, setup.poses0)
    else:
        startup_steps, x = 0, np.asarray(r.get_poses(), dtype=float).T.copy()
    if controller is None:
        budget = rounds_per_step or spread_rounds(setup, free_agreement=True)
        controller = FormationController(setup, rounds_per_step=budget, setup_rounds=setup_rounds(setup, budget),
                                         free_agreement=True)  # fmt: skip
    ctrl = controller
    switches: list[SwitchEvent] = []

    def on_event(event: Event) -> None:
        if isinstance(event, SwitchEvent):
            switches.append(event)

    ctrl.listeners.append(on_event)
    rec_t, rec_p, rec_u, rec_d = [], [], [], []
    max_steps = math.ceil(setup.duration / TIME_STEP) + 1
    k = 0
    t = 0.0
    step_time, step_cpu = [], []
    while True:
        t = k * TIME_STEP
        tic, cpu = _time.perf_counter(), _time.process_time()
        u = ctrl.step(t, x)
        step_time.append(_time.perf_counter() - tic)
        step_cpu.append(_time.process_time() - cpu)
        if ctrl.done or k >= max_steps:
            break
        if on_step is not None:
            on_step(t, x, u)
        if k % setup.log_every == 0:
            rec_t.append(t)
            rec_p.append(x)
            rec_u.append(u)
            rec_d.append(ctrl.desired_points(t))
        r.set_velocities(ids, np.ascontiguousarray(u.T))
        r.step()
        x = np.asarray(r.get_poses(), dtype=float).T.copy()
        k += 1
    ctrl.listeners.remove(on_event)
    rec_t.append(t)
    rec_p.append(x)
    rec_u.append(np.full((n, 2), np.nan))
    rec_d.append(ctrl.desired_points(t))
    poses_log = np.array(rec_p)
    logs = [e.log for e in switches]
    errors = dict(getattr(r, "errors", {}))
    result = RunResult(
        time=np.array(rec_t), poses=poses_log, inputs=np.array(rec_u), desired=np.array(rec_d),
        cycle_time=np.array([e.time for e in switches]), theta=np.array([lg.theta for lg in logs]),
        leader=np.array([lg.leader for lg in logs]), theta_spread=np.array([lg.theta_spread for lg in logs]),
        leader_spread=np.array([lg.leader_spread for lg in logs]), team_cost=np.array([lg.cost for lg in logs]),
        goal=np.array([e.goal for e in switches]),
        waypoint_index=np.array([e.waypoint for e in switches], dtype=np.int64),
        tau=setup.tau, obstacles=setup.obstacles, waypoints=setup.waypoints, reached=ctrl.goal_rule.reached,
        min_clearance=clearance(poses_log[:, :, :2], setup.obstacles).min(axis=1),
        min_separation=min_separation(poses_log[:, :, :2]), wall_time=_time.perf_counter() - wall0,
        meta={"scenario": setup.source, "seed": setup.seed, "optimizer": setup.optimizer,
              "log_every": setup.log_every},
    )  # fmt: skip
    return RobotariumRun(result, startup_steps, k, errors, np.array(step_time[:k]), np.array(step_cpu[:k]))


def run_command(scn: Scenario, out: Path | None, *, force: bool = False,
                command: list[str] | None = None) -> tuple[dict[str, Any], Path, dict[str, int]]:  # fmt: skip
    """`formation-mpc robotarium SCENARIO --out DIR`: the run against `FakeRobotarium` (started from
    `initial_conditions`), written as `formation-mpc run` writes its runs; returns (summary, out, violations)."""
    from formation_mpc import backend
    from formation_mpc.inputs import check_output_dir
    from formation_mpc.io import check_out_dir, default_out_dir, write_run
    from formation_mpc.robotarium_fake import FakeRobotarium

    setup = TeamSetup.from_scenario(scn)
    check_arena(setup)
    out = out if out is not None else default_out_dir(scn.name)
    check_out_dir(out, force)
    check_output_dir(out)
    r = FakeRobotarium(number_of_robots=setup.n_agents, initial_conditions=initial_conditions(setup))
    t0 = _time.perf_counter()
    run = run_on_robotarium(r, setup)
    loop_end = _time.perf_counter()
    extra = {"optimizer": setup.optimizer, "log_every": setup.log_every, "backend": backend.current(),
             "robotarium": {"simulator": "formation_mpc.robotarium_fake", "time_step_s": TIME_STEP,
                            "startup_steps": run.startup_steps, "violations": run.errors,
                            "step_time_s": _percentiles(run.step_time)}}  # fmt: skip
    summary = write_run(out, run.result, scn.to_dict(), scn.seed, extra, loop_time=loop_end - t0,
                        loop_end=loop_end, command=command)  # fmt: skip
    summary = {
        **summary,
        "robotarium_startup_steps": run.startup_steps,
        "robotarium_violations": run.errors,
        "robotarium_step_time_s": _percentiles(run.step_time),
    }
    return summary, out, run.errors


def _percentiles(x: NDArray[np.float64]) -> dict[str, float | None]:
    """Median, p99 and max of the step times [s] (None without steps)."""
    if not x.size:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)), "max": float(x.max())}


# ------------------------------------------------------------------------------------------ the experiment

#: The modules an exported experiment starts from; `export_experiment` adds every package module they import.
_EXPERIMENT_ROOTS = ("formation_mpc", "formation_mpc.robotarium", "formation_mpc.backend",
                     "formation_mpc.numpy_kernels", "formation_mpc.scenario", "formation_mpc.setup",
                     "formation_mpc.controller")  # fmt: skip

_MAIN = """\
\"\"\"A Robotarium experiment: formation-mpc's distributed formation controller on the scenario {name!r}.

Written by `formation-mpc robotarium {name} --export`. The scenario is scenario.yaml; the controller is the copy
of the formation_mpc package next to this file, on its NumPy backend (it needs numpy, scipy and PyYAML, not
numba). The robots first drive onto the scenario's start poses, then the team runs Algorithm 1 at the
Robotarium's step until it reaches the last waypoint or the scenario's duration ends.
\"\"\"

import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import rps.robotarium as robotarium  # noqa: E402

from formation_mpc import backend  # noqa: E402
from formation_mpc.robotarium import initial_conditions, run_on_robotarium  # noqa: E402
from formation_mpc.scenario import load_scenario  # noqa: E402
from formation_mpc.setup import TeamSetup  # noqa: E402

backend.set_backend("numpy")
setup = TeamSetup.from_scenario(load_scenario(os.path.join(HERE, "scenario.yaml")))
r = robotarium.Robotarium(number_of_robots=setup.n_agents, show_figure=True,
                          initial_conditions=initial_conditions(setup), sim_in_real_time=True)
run = run_on_robotarium(r, setup)
result = run.result
print(f"start-up {{run.startup_steps}} steps, then {{run.steps}} control steps; last waypoint reached: "
      f"{{'yes' if result.reached else 'no'}}; closest pair of robot centres {{result.min_separation.min():.3f}} m; "
      f"controller step time p99 {{1e3 * float(np.percentile(run.step_time, 99)):.0f}} ms")
r.call_at_scripts_end()
"""


def _module_file(root: Path, name: str) -> Path:
    p = root.joinpath(*name.split(".")[1:])
    return p / "__init__.py" if (p / "__init__.py").exists() else p.with_suffix(".py")


def experiment_modules() -> list[Path]:
    """The package's source files an exported experiment needs (relative to the package's parent folder):
    `_EXPERIMENT_ROOTS` and every formation_mpc module they import, at any depth (lazy imports included)."""
    root = Path(__file__).resolve().parent
    seen: dict[str, Path] = {}
    todo = list(_EXPERIMENT_ROOTS)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = _module_file(root, name)
        seen[name] = path
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("formation_mpc"):
                todo.append(node.module)
                todo += [f"{node.module}.{a.name}" for a in node.names
                         if _module_file(root, f"{node.module}.{a.name}").exists()]  # fmt: skip
            elif isinstance(node, ast.Import):
                todo += [a.name for a in node.names if a.name.startswith("formation_mpc")]
    return sorted(p.relative_to(root.parent) for p in seen.values())


def export_experiment(scn: Scenario, out: Path, force: bool = False) -> list[Path]:
    """Write a self-contained Robotarium experiment for the scenario into out: main.py, scenario.yaml, the
    formation_mpc modules it imports (see `experiment_modules`) and the built-in scenarios; returns the files
    written.

    Raises UsageError if the scenario does not fit the Robotarium or out holds files and not force.
    """
    import yaml

    from formation_mpc.io import check_out_dir, write_atomic

    setup = TeamSetup.from_scenario(scn)
    check_arena(setup)
    check_out_dir(out, force)
    out.mkdir(parents=True, exist_ok=True)
    src = Path(__file__).resolve().parent.parent
    written = []
    for rel in experiment_modules():
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src / rel, out / rel)
        written.append(out / rel)
    builtin = Path("formation_mpc") / "scenario" / "builtin"  # the scenario loader lists the built-in names
    (out / builtin).mkdir(parents=True, exist_ok=True)
    for yml in sorted((src / builtin).glob("*.yaml")):
        shutil.copyfile(yml, out / builtin / yml.name)
        written.append(out / builtin / yml.name)
    text = yaml.safe_dump(scn.to_dict(), sort_keys=False)
    write_atomic(out / "scenario.yaml", lambda f: f.write(f"# formation-mpc scenario {scn.name}, resolved\n{text}"))
    write_atomic(out / "main.py", lambda f: f.write(_MAIN.format(name=scn.name)))
    return [out / "main.py", out / "scenario.yaml", *written]
