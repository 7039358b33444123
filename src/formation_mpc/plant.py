"""The robots' motion: each agent's model of its own closed loop, and the plants `simulate` steps.

`plant_step` is one step of N agents' closed loops under their *executed* parameters: the same per-agent
`follower.closed_loop_step` the MPC rollouts differentiate, evaluated with constant duals, lifted across
agents here (numba `prange`), once. The controller predicts x_0 with it.

A `Plant` moves the robots under the controller's commands: `Unicycle` is the exact unicycle (the arc of
each held (v, ω), the same arithmetic as the closed loop's step, so a plant that follows the commands is
the model); `ActuatorNoise`, `InputDelay` and `WheelLimits` wrap a plant to study model mismatch.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc import backend, numpy_kernels
from formation_mpc import dual as d
from formation_mpc.follower import HALF_AXLE, N_LIMITS, WHEEL_MAX, as_limits, closed_loop_step
from formation_mpc.jit import kernel, prange, run_threaded, threaded_kernel
from formation_mpc.obstacles import FieldParams
from formation_mpc.unicycle import arc_step


@d.agent_body
def _step_one(pose, leader0, theta, s, dt, tau, limits, obstacles, active, count, field, out_pose, out_input):
    qx, qy, psi, v, w = closed_loop_step(
        d.const(pose[0]), d.const(pose[1]), d.const(pose[2]), leader0,
        d.const(theta[0]), d.const(theta[1]), d.const(theta[2]), d.const(theta[3]),
        s, dt, tau, limits, obstacles, active, count, field,
    )  # fmt: skip
    out_pose[0] = qx[0]
    out_pose[1] = qy[0]
    out_pose[2] = psi[0]
    out_input[0] = v[0]
    out_input[1] = w[0]


def _step_batch(poses, leader0, theta, s, dt, tau, limits, obstacles, active, count, field, out_poses, out_inputs):
    # across threads from PARALLEL_ROWS rows (the same numbers: each row is the same compiled `_step_one`)
    kernel = _step_threads if run_threaded(poses.shape[0]) else _step_loop
    kernel(poses, leader0, theta, s, dt, tau, limits, obstacles, active, count, field, out_poses, out_inputs)


@kernel
def _step_loop(poses, leader0, theta, s, dt, tau, limits, obstacles, active, count, field, out_poses, out_inputs):
    for i in range(poses.shape[0]):
        _step_one(poses[i], leader0[i], theta[i], s[i], dt, tau[i], limits[i], obstacles, active[i], count[i], field,
                  out_poses[i], out_inputs[i])  # fmt: skip


@threaded_kernel
def _step_threads(poses, leader0, theta, s, dt, tau, limits, obstacles, active, count, field, out_poses, out_inputs):
    for i in prange(poses.shape[0]):
        _step_one(poses[i], leader0[i], theta[i], s[i], dt, tau[i], limits[i], obstacles, active[i], count[i], field,
                  out_poses[i], out_inputs[i])  # fmt: skip


def plant_step(
    poses: NDArray[np.float64],
    leader0: NDArray[np.float64],
    theta: NDArray[np.float64],
    s: NDArray[np.float64],
    dt: float,
    tau: NDArray[np.float64],
    limits: NDArray[np.float64],
    obstacles: NDArray[np.float64],
    active: NDArray[np.int64],
    count: NDArray[np.int64],
    field: FieldParams,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(poses after dt (N, 3), inputs applied (N, 2) [v m/s, ω rad/s]) for N agents.

    poses (N, 3) [m, m, rad]; leader0 (N, 3): each agent's executed leader pose at its switch time;
    theta (N, 4): each agent's executed (Ψ, γ, v_l, ω_l); s (N,): time since that switch [s];
    tau (N, 2); limits (N, 6) (`follower.limits_array`); obstacles (M, 3) with per-agent active lists (N, K) and
    counts (N,).
    """
    if limits.shape[-1] != N_LIMITS:
        limits = as_limits(limits, poses.shape[0])
    if backend.current() == "numpy":
        return numpy_kernels.closed_loop_step(poses, leader0, theta, s, float(dt), tau, limits, obstacles, active,
                                              count, field)  # fmt: skip
    out_poses = np.empty((poses.shape[0], 3))
    out_inputs = np.empty((poses.shape[0], 2))
    _step_batch(poses, leader0, theta, s, float(dt), tau, limits, obstacles, active, count, field, out_poses,
                out_inputs)  # fmt: skip
    return out_poses, out_inputs


def plant_run(
    poses: NDArray[np.float64],
    leader0: NDArray[np.float64],
    theta: NDArray[np.float64],
    s: NDArray[np.float64],
    dts: NDArray[np.float64],
    tau: NDArray[np.float64],
    limits: NDArray[np.float64],
    obstacles: NDArray[np.float64],
    active: NDArray[np.int64],
    count: NDArray[np.int64],
    field: FieldParams,
) -> NDArray[np.float64]:
    """`plant_step` T times: the poses (N, 3) after steps of dts (T,) [s], step k starting s[k] (T, N) [s] after
    the switch. On the NumPy backend the leader's side of all steps is computed at once."""
    if limits.shape[-1] != N_LIMITS:
        limits = as_limits(limits, poses.shape[0])
    if len(dts) == 0:
        return poses
    if backend.current() == "numpy":
        return numpy_kernels.closed_loop_run(poses, leader0, theta, s, dts, tau, limits, obstacles, active, count,
                                             field)  # fmt: skip
    x = poses
    for k in range(len(dts)):
        x, _ = plant_step(x, leader0, theta, s[k], float(dts[k]), tau, limits, obstacles, active, count, field)
    return x


# ------------------------------------------------------------------------------------------------- plants


class Plant(Protocol):
    """What `simulate` steps: the robots' motion under the controller's commands (model mismatch goes here).

    `step(poses (N, 3), inputs (N, 2), dt)` returns the poses after dt [s] with the inputs [v m/s, ω rad/s]
    (what the robots are told to do; a plant may apply something else, e.g. noisy or delayed).

    >>> class Frozen:  # a plant that ignores its inputs
    ...     def step(self, poses, inputs, dt):
    ...         return poses
    """

    def step(self, poses: NDArray[np.float64], inputs: NDArray[np.float64], dt: float) -> NDArray[np.float64]: ...


class Unicycle:
    """The exact unicycle: each robot moves on the arc of its (v, ω) held over the step (zero-order hold).

    >>> import numpy as np
    >>> Unicycle().step(np.zeros((1, 3)), np.array([[1.0, 0.0]]), 0.5).round(6).tolist()
    [[0.5, 0.0, 0.0]]
    """

    def step(self, poses: NDArray[np.float64], inputs: NDArray[np.float64], dt: float) -> NDArray[np.float64]:
        if backend.current() == "numpy":
            return numpy_kernels.arc_step(np.asarray(poses, dtype=float), np.asarray(inputs, dtype=float), float(dt))
        return arc_step(poses, inputs, dt)


class ActuatorNoise:
    """A plant whose actuators add noise: v and ω each scaled by (1 + σ_rel N(0, 1)) plus σ_abs N(0, 1).

    relative (2,) and absolute (2,) [m/s, rad/s] standard deviations; the draws come from `seed`.

    >>> plant = ActuatorNoise(Unicycle(), relative=(0.05, 0.05), seed=1)  # simulate(task, plant=plant)
    """

    def __init__(self, base: Plant, relative: ArrayLike = (0.0, 0.0), absolute: ArrayLike = (0.0, 0.0),
                 seed: int = 0) -> None:  # fmt: skip
        self.base = base
        self.relative = np.asarray(relative, dtype=float)
        self.absolute = np.asarray(absolute, dtype=float)
        self.rng = np.random.default_rng(seed)

    def step(self, poses: NDArray[np.float64], inputs: NDArray[np.float64], dt: float) -> NDArray[np.float64]:
        noise = self.rng.standard_normal((2, *inputs.shape))
        u = inputs * (1.0 + self.relative * noise[0]) + self.absolute * noise[1]
        return self.base.step(poses, u, dt)


class InputDelay:
    """A plant that applies each command `steps` plant steps late (zero inputs before the first arrives).

    >>> plant = InputDelay(Unicycle(), steps=3)  # 30 ms late at plant_dt = 0.01 s
    """

    def __init__(self, base: Plant, steps: int) -> None:
        if steps < 0:
            raise ValueError(f"an input delay is a number of steps >= 0, got {steps}")
        self.base = base
        self.steps = int(steps)
        self._queue: list[NDArray[np.float64]] = []

    def step(self, poses: NDArray[np.float64], inputs: NDArray[np.float64], dt: float) -> NDArray[np.float64]:
        self._queue.append(np.array(inputs, dtype=float))
        u = self._queue.pop(0) if len(self._queue) > self.steps else np.zeros_like(inputs)
        return self.base.step(poses, u, dt)


class WheelLimits:
    """A differential-drive plant: (v, ω) → wheel speeds v ± ω b/2, each clipped to ±wheel_max [m/s], and back.

    axle: the wheel separation b [m]; both may be one number or one per robot (N,). The plant of a scenario with
    `agents.limits.wheel` (`default_plant`): the controller's saturation keeps its commands within the wheels'
    limit, so this plant then moves the robots as the controller's model does. With other limits it models a
    robot whose wheels saturate before the controller's limits do.

    >>> plant = WheelLimits(Unicycle(), axle=0.105, wheel_max=0.2)
    """

    def __init__(self, base: Plant, axle: ArrayLike, wheel_max: ArrayLike) -> None:
        self.base = base
        self.axle = np.asarray(axle, dtype=float)
        self.wheel_max = np.asarray(wheel_max, dtype=float)
        if np.any(self.axle <= 0.0) or np.any(self.wheel_max <= 0.0):
            raise ValueError("WheelLimits needs axle > 0 and wheel_max > 0")

    def step(self, poses: NDArray[np.float64], inputs: NDArray[np.float64], dt: float) -> NDArray[np.float64]:
        half = 0.5 * self.axle * inputs[:, 1]
        right = np.clip(inputs[:, 0] + half, -self.wheel_max, self.wheel_max)
        left = np.clip(inputs[:, 0] - half, -self.wheel_max, self.wheel_max)
        u = np.stack([0.5 * (right + left), (right - left) / self.axle], axis=1)
        # a command within the limits passes unchanged (the round trip through the wheels may move its last bit)
        inside = (np.abs(inputs[:, 0]) + half * np.sign(inputs[:, 1]) <= self.wheel_max)[:, None]
        return self.base.step(poses, np.where(inside, inputs, u), dt)


def default_plant(limits: ArrayLike) -> Plant:
    """The plant for robots with these limits (N, 6): `WheelLimits` around the exact unicycle where a wheel limit
    is set (`agents.limits.wheel`), else the exact unicycle."""
    lim = np.asarray(limits, dtype=float)
    if lim.shape[-1] != N_LIMITS or not np.any(np.isfinite(lim[:, WHEEL_MAX])):
        return Unicycle()
    return WheelLimits(Unicycle(), axle=np.where(lim[:, HALF_AXLE] > 0.0, 2.0 * lim[:, HALF_AXLE], 1.0),
                       wheel_max=np.where(np.isfinite(lim[:, WHEEL_MAX]), lim[:, WHEEL_MAX], np.inf))  # fmt: skip
