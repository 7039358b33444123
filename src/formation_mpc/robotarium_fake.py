"""A test double of the Robotarium simulator's Python API: the contract an experiment's `main.py` talks to.

Georgia Tech's Robotarium runs an experiment as a script that builds `Robotarium(...)` and, every step, calls
`get_poses()` once, `set_velocities(ids, u)` and `step()`, and at the end `call_at_scripts_end()`. Its simulator is
not on the package registries, so the adapter (`formation_mpc.robotarium`) and the exported experiment are tested
against this double of the documented contract (simulator v2.1.0):

* `FakeRobotarium(number_of_robots=N, show_figure=False, initial_conditions=IC, sim_in_real_time=False)`, IC a
  float array (3, N) (an integer array or a wrong shape is refused); at most 50 robots;
* `get_poses()` → (3, N) poses [x m, y m, heading rad]; calling it twice without a `step()` between is an error,
  as is a `step()` without a `get_poses()` before it;
* `set_velocities(ids, u)`, u (2, N) rows v [m/s] and ω [rad/s];
* `step()` converts the commands to wheel speeds (v ± ω L/2)/R, counts the step as an actuator-limit violation
  when a wheel exceeds MAX_WHEEL_VELOCITY and clips the wheels (their ratio kept), then moves each robot as a
  unicycle over TIME_STEP (forward Euler, as the simulator does) and wraps the heading to (−π, π]; it then counts
  the step as a collision when two robots' points COLLISION_OFFSET ahead of their centres are closer than
  COLLISION_DIAMETER, and as a boundary violation when a robot's centre is outside BOUNDARIES;
* `debug()` / `call_at_scripts_end()` print the counts (collisions and boundary violations are errors that get an
  experiment rejected, actuator limits a warning) and return them; `errors` holds them, with the first step of
  each kind in `first_step`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

TIME_STEP = 0.033  #: [s]
MAX_LINEAR_VELOCITY = 0.2  #: [m/s]
ROBOT_DIAMETER = 0.11  #: [m]
WHEEL_RADIUS = 0.016  #: [m]
BASE_LENGTH = 0.11  #: wheel separation [m]
MAX_WHEEL_VELOCITY = MAX_LINEAR_VELOCITY / WHEEL_RADIUS  #: [rad/s]
COLLISION_DIAMETER = 0.135  #: [m] between the robots' offset points
COLLISION_OFFSET = 0.025  #: [m] ahead of each robot's centre
BOUNDARIES = (-1.6, 1.6, -1.0, 1.0)  #: xmin, xmax, ymin, ymax [m]
MAX_ROBOTS = 50


class RobotariumContractError(RuntimeError):
    """A call the Robotarium refuses (wrong order, shape or type)."""


def wheel_speeds(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """Wheel speeds (2, N) [rad/s] (right, left) of commands u (2, N) [v m/s, ω rad/s]."""
    half = 0.5 * BASE_LENGTH * u[1]
    return np.stack([(u[0] + half) / WHEEL_RADIUS, (u[0] - half) / WHEEL_RADIUS])


def within_actuator_limits(u: ArrayLike) -> NDArray[np.bool_]:
    """Per robot, whether commands u (2, N) keep both wheels within MAX_WHEEL_VELOCITY."""
    return np.all(np.abs(wheel_speeds(np.asarray(u, dtype=float))) <= MAX_WHEEL_VELOCITY, axis=0)


class FakeRobotarium:
    """The Robotarium simulator's contract, without a figure (see the module docstring)."""

    time_step = TIME_STEP

    def __init__(
        self,
        number_of_robots: int = -1,
        show_figure: bool = False,
        sim_in_real_time: bool = False,
        initial_conditions: Any = None,
    ) -> None:
        if not isinstance(number_of_robots, int) or not 0 < number_of_robots <= MAX_ROBOTS:
            raise RobotariumContractError(f"number_of_robots must be an int in 1..{MAX_ROBOTS}, "
                                          f"got {number_of_robots!r}")  # fmt: skip
        ic = np.asarray(initial_conditions) if initial_conditions is not None else np.zeros((0,))
        if ic.shape != (3, number_of_robots) or not np.issubdtype(ic.dtype, np.floating):
            raise RobotariumContractError(f"initial_conditions must be a float array (3, {number_of_robots}), "
                                          f"got {ic.dtype} {ic.shape}")  # fmt: skip
        self.number_of_robots = number_of_robots
        self.show_figure = show_figure
        self.sim_in_real_time = sim_in_real_time
        self.poses = ic.astype(float).copy()
        self.velocities = np.zeros((2, number_of_robots))
        self.steps = 0
        self.errors = {"collision": 0, "boundary": 0, "actuator": 0}
        self.first_step: dict[str, int] = {}
        self.closest = np.inf  #: the closest pair of offset points seen [m]
        self._poses_read = False
        self._finished = False

    def get_poses(self) -> NDArray[np.float64]:
        if self._poses_read:
            raise RobotariumContractError("get_poses() called twice without step() between: call it once per step")
        self._poses_read = True
        return self.poses.copy()

    def set_velocities(self, ids: Any, velocities: ArrayLike) -> None:
        u = np.asarray(velocities, dtype=float)
        if u.shape != (2, self.number_of_robots) or not np.all(np.isfinite(u)):
            raise RobotariumContractError(f"velocities must be finite (2, {self.number_of_robots}), got {u.shape}")
        self.velocities = u.copy()

    def step(self) -> None:
        if self._finished:
            raise RobotariumContractError("step() after call_at_scripts_end()")
        if not self._poses_read:
            raise RobotariumContractError("step() without get_poses() first: call get_poses() once every step")
        self._poses_read = False
        wheels = wheel_speeds(self.velocities)
        peak = np.abs(wheels).max(axis=0)
        over = peak > MAX_WHEEL_VELOCITY
        if over.any():
            self._flag("actuator")
            wheels[:, over] *= MAX_WHEEL_VELOCITY / peak[over]
        v = 0.5 * WHEEL_RADIUS * (wheels[0] + wheels[1])
        w = WHEEL_RADIUS * (wheels[0] - wheels[1]) / BASE_LENGTH
        p = self.poses
        p[0] += TIME_STEP * np.cos(p[2]) * v
        p[1] += TIME_STEP * np.sin(p[2]) * v
        p[2] = np.arctan2(np.sin(p[2] + TIME_STEP * w), np.cos(p[2] + TIME_STEP * w))
        self.steps += 1
        self._validate()

    def _validate(self) -> None:
        p = self.poses
        pts = p[:2] + COLLISION_OFFSET * np.stack([np.cos(p[2]), np.sin(p[2])])
        if self.number_of_robots > 1:
            diff = pts[:, :, None] - pts[:, None, :]
            dist = np.sqrt((diff * diff).sum(axis=0))
            dist[np.diag_indices(self.number_of_robots)] = np.inf
            closest = float(dist.min())
            self.closest = min(self.closest, closest)
            if closest < COLLISION_DIAMETER:
                self._flag("collision")
        xmin, xmax, ymin, ymax = BOUNDARIES
        if np.any((p[0] < xmin) | (p[0] > xmax) | (p[1] < ymin) | (p[1] > ymax)):
            self._flag("boundary")

    def _flag(self, kind: str) -> None:
        self.errors[kind] += 1
        self.first_step.setdefault(kind, self.steps)

    def debug(self) -> dict[str, int]:
        """Print and return the violation counts (steps with a collision, a boundary or an actuator violation)."""
        e = self.errors
        print(f"robotarium (test double): {self.steps} steps; collisions: {e['collision']} steps, boundary: "
              f"{e['boundary']} steps (errors: rejected), actuator limits: {e['actuator']} steps "
              "(warning)")  # fmt: skip
        return dict(e)

    def call_at_scripts_end(self) -> dict[str, int]:
        """The end of an experiment: the `debug()` report."""
        self._finished = True
        return self.debug()


#: The name an experiment's `main.py` uses.
Robotarium = FakeRobotarium
