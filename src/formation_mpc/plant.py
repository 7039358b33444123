"""The plant of N agents: each closed loop stepped at the plant step with its *executed* parameters.

This is the same per-agent `follower.closed_loop_step` the MPC rollouts differentiate, evaluated with
constant duals, lifted across agents here (numba `prange`), once.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from formation_mpc import dual as d
from formation_mpc.follower import closed_loop_step
from formation_mpc.obstacles import FieldParams


@njit(cache=True, fastmath=d.KERNEL_FASTMATH)
def _step_one(pose, leader0, theta, s, dt, tau, limits, obstacles, active, count, field, out_pose, out_input):
    # a separate (not inlined) function: numba's parfor analysis cannot see through the inlined tuple code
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


@njit(cache=True, parallel=True)
def _step_batch(poses, leader0, theta, s, dt, tau, limits, obstacles, active, count, field, out_poses, out_inputs):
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
    tau (N, 2); limits (N, 4); obstacles (M, 3) with per-agent active lists (N, K) and counts (N,).
    """
    out_poses = np.empty_like(poses)
    out_inputs = np.empty((poses.shape[0], 2))
    _step_batch(poses, leader0, theta, s, float(dt), tau, limits, obstacles, active, count, field, out_poses,
                out_inputs)  # fmt: skip
    return out_poses, out_inputs
