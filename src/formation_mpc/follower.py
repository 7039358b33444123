"""The ε-point follower controller (eqs. 6–10) with obstacle avoidance and saturation, and one closed-loop step.

One agent's control, in dual arithmetic (see `dual`):

    q_fdε = q_fd + ε h(ψ_fd),  q̇_fdε = v_fd h(ψ_fd) + ε ω_fd J h(ψ_fd)          (eqs. 6–7)
    q_fε = q_f + ε h(ψ_f),     u = q̇_fdε + k_track (q_fdε − q_fε), then the obstacle field (eq. 10)
    [v, ω] = diag(1, 1/ε) R(−ψ_f) u, then (v, ω) scaled together into |v| ≤ v_max, |ω| ≤ ω_max  (eq. 9)

Saturation scales v and ω by one factor rather than clipping each: the ε-point then still moves in the
commanded direction, only slower, so the obstacle field's "around, never into" holds even at the limits.
(Clipping each channel turns a saturated agent's sharp swerve into a straight line into the obstacle.)

Without saturation and obstacles the ε-point obeys q̇_fε = u, so its error decays as exp(−k_track t)
(Lemma II.2). `closed_loop_step` chains leader arc → desired motion → control → exact unicycle step; the
plant simulation and the MPC rollout both call it, so the prediction is the plant's own model.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc import dual as d
from formation_mpc.jit import prange, threaded_kernel
from formation_mpc.leader import desired_motion_h
from formation_mpc.obstacles import FieldParams, as_obstacles, avoid
from formation_mpc.unicycle import arc, arc_h

#: Columns of the per-agent limits array (N, 6): ε, k_track, v_max, ω_max, and a differential drive's wheel
#: limit: the largest wheel rim speed [m/s] (inf: none) and half the axle length b/2 [m].
EPS, K_TRACK, V_MAX, OMEGA_MAX, WHEEL_MAX, HALF_AXLE = 0, 1, 2, 3, 4, 5
#: Width of the limits array.
N_LIMITS = 6


@d.helper
def control(qx, qy, psi, q_fdx, q_fdy, h_fdx, h_fdy, v_fd, omega_fd, limits, obstacles, active, n_active, field):
    """Saturated inputs (v [m/s], ω [rad/s]) of one agent, duals.

    (qx, qy, ψ): the agent's pose; q_fd, h_fd, v_fd, ω_fd: its desired motion (from `desired_motion`);
    limits: the agent's row [ε, k_track, v_max, ω_max, wheel_max, b/2] (`limits_array`); obstacles, active,
    n_active, field: see `avoid`.
    """
    return control_h(qx, qy, d.cos(psi), d.sin(psi), q_fdx, q_fdy, h_fdx, h_fdy, v_fd, omega_fd, limits, obstacles,
                     active, n_active, field)  # fmt: skip


@d.helper
def control_h(qx, qy, c, s, q_fdx, q_fdy, h_fdx, h_fdy, v_fd, omega_fd, limits, obstacles, active, n_active, field):
    """`control` with the agent's heading given as (cos ψ, sin ψ) = (c, s); duals."""
    eps = limits[EPS]
    k = limits[K_TRACK]
    # desired ε-point and its velocity (eqs. 6–7)
    q_dex = d.add(q_fdx, d.scale(h_fdx, eps))
    q_dey = d.add(q_fdy, d.scale(h_fdy, eps))
    w_eps = d.scale(omega_fd, eps)
    dq_dex = d.sub(d.mul(v_fd, h_fdx), d.mul(w_eps, h_fdy))
    dq_dey = d.add(d.mul(v_fd, h_fdy), d.mul(w_eps, h_fdx))
    # the agent's ε-point and the commanded ε-point velocity (eq. 10)
    pex = d.add(qx, d.scale(c, eps))
    pey = d.add(qy, d.scale(s, eps))
    ux = d.add(dq_dex, d.scale(d.sub(q_dex, pex), k))
    uy = d.add(dq_dey, d.scale(d.sub(q_dey, pey), k))
    ux, uy = avoid(pex, pey, ux, uy, obstacles, active, n_active, field)
    # eq. (9): body-frame components, the lateral one scaled by 1/ε
    v = d.add(d.mul(c, ux), d.mul(s, uy))
    w = d.scale(d.sub(d.mul(c, uy), d.mul(s, ux)), 1.0 / eps)
    return d.saturate_pair(v, w, limits[V_MAX], limits[OMEGA_MAX], limits[WHEEL_MAX], limits[HALF_AXLE])


@d.helper
def follower_step(qx, qy, c, s, q_lx, q_ly, cl, sl, ca, sa, gamma, v_l, omega_l, dt, tau, limits, obstacles, active,
                  n_active, field):  # fmt: skip
    """One step dt [s] of one agent's closed loop given the leader's state: (qx, qy, c, s, turn, v, ω), duals.

    Agent pose (qx, qy) with heading (c, s) = h(ψ); leader position q_l, h(ψ_l) = (cl, sl) and
    h(ψ_l + Ψ) = (ca, sa); γ, v_l, ω_l duals (θ); tau (2,). Returns the pose after dt (heading as h(ψ + turn)),
    the turn ω dt, and the inputs held over the step. The plant and the MPC rollout both step through here.
    """
    q_fdx, q_fdy, h_fdx, h_fdy, v_fd = desired_motion_h(tau[0], tau[1], q_lx, q_ly, cl, sl, ca, sa, gamma, v_l,
                                                        omega_l)  # fmt: skip
    v, w = control_h(qx, qy, c, s, q_fdx, q_fdy, h_fdx, h_fdy, v_fd, omega_l, limits, obstacles, active, n_active,
                     field)  # fmt: skip
    qx1, qy1, c1, s1, turn = arc_h(qx, qy, c, s, v, w, dt)
    return qx1, qy1, c1, s1, turn, v, w


@d.helper
def closed_loop_step(
    qx, qy, psi, leader0, Psi, gamma, v_l, omega_l, s, dt, tau, limits, obstacles, active, n_active, field
):
    """One step dt [s] of one agent's closed loop at time s [s] after t_0: (qx, qy, ψ, v, ω), duals.

    leader0: the leader pose at t_0 (3,) [m, m, rad]; Ψ, γ, v_l, ω_l: duals (θ); tau: the offset (2,).
    The leader pose at s is the exact arc from leader0 (no accumulated error); the input is held for dt.
    """
    q_lx, q_ly, psi_l = arc(d.const(leader0[0]), d.const(leader0[1]), d.const(leader0[2]), v_l, omega_l, s)
    a = d.add(psi_l, Psi)
    qx1, qy1, _, _, turn, v, w = follower_step(
        qx, qy, d.cos(psi), d.sin(psi), q_lx, q_ly, d.cos(psi_l), d.sin(psi_l), d.cos(a), d.sin(a), gamma, v_l,
        omega_l, dt, tau, limits, obstacles, active, n_active, field,
    )  # fmt: skip
    return qx1, qy1, d.add(psi, turn), v, w


@d.agent_body
def _control_one(pose, q_fd, h_fd, v_fd, omega_fd, limits, obstacles, active, count, field, out):
    v, w = control(
        d.const(pose[0]), d.const(pose[1]), d.const(pose[2]), d.const(q_fd[0]), d.const(q_fd[1]),
        d.const(h_fd[0]), d.const(h_fd[1]), d.const(v_fd), d.const(omega_fd), limits, obstacles, active, count, field,
    )  # fmt: skip
    out[0] = v[0]
    out[1] = w[0]


@threaded_kernel
def _control_batch(poses, q_fd, h_fd, v_fd, omega_fd, limits, obstacles, active, count, field, out):
    for i in prange(poses.shape[0]):
        _control_one(poses[i], q_fd[i], h_fd[i], v_fd[i], omega_fd[i], limits[i], obstacles, active[i], count[i],
                     field, out[i])  # fmt: skip


def follower_control(
    poses: ArrayLike,
    q_fd: ArrayLike,
    h_fd: ArrayLike,
    v_fd: ArrayLike,
    omega_fd: ArrayLike,
    limits: ArrayLike,
    obstacles: ArrayLike | None = None,
    field: FieldParams | None = None,
) -> NDArray[np.float64]:
    """Saturated inputs (N, 2) [v m/s, ω rad/s] of N agents (eqs. 9–10 plus the obstacle field).

    poses (N, 3) [m, m, rad]; q_fd (N, 2) [m]; h_fd (N, 2) unit heading of the desired motion; v_fd (N,)
    [m/s]; omega_fd (N,) [rad/s]; limits (N, 6) or (N, 4) rows [ε, k_track, v_max, ω_max, ...]
    (`limits_array`); obstacles (M, 3).
    """
    poses = np.ascontiguousarray(np.atleast_2d(np.asarray(poses, dtype=float)))
    n = poses.shape[0]
    obs = as_obstacles(obstacles)
    m = obs.shape[0]
    active = np.tile(np.arange(max(m, 1), dtype=np.int64), (n, 1))
    count = np.full(n, m, dtype=np.int64)
    out = np.empty((n, 2))
    _control_batch(
        poses,
        np.ascontiguousarray(np.broadcast_to(np.asarray(q_fd, dtype=float), (n, 2))),
        np.ascontiguousarray(np.broadcast_to(np.asarray(h_fd, dtype=float), (n, 2))),
        np.ascontiguousarray(np.broadcast_to(np.asarray(v_fd, dtype=float), (n,))),
        np.ascontiguousarray(np.broadcast_to(np.asarray(omega_fd, dtype=float), (n,))),
        as_limits(limits, n),
        obs,
        active,
        count,
        field or FieldParams(),
        out,
    )
    return out


def limits_array(
    eps: ArrayLike,
    k_track: ArrayLike,
    v_max: ArrayLike,
    omega_max: ArrayLike,
    n: int,
    wheel_max: ArrayLike = np.inf,
    half_axle: ArrayLike = 0.0,
) -> NDArray[np.float64]:
    """Per-agent limits (n, 6) [ε m, k_track 1/s, v_max m/s, ω_max rad/s, wheel_max m/s, b/2 m], each broadcast
    from a scalar or (n,); wheel_max = inf: no wheel limit (a differential drive's wheels turn at v ± ω b/2)."""
    cols = [np.broadcast_to(np.asarray(x, dtype=float), (n,))
            for x in (eps, k_track, v_max, omega_max, wheel_max, half_axle)]  # fmt: skip
    return np.ascontiguousarray(np.stack(cols, axis=1))


def as_limits(limits: ArrayLike, n: int) -> NDArray[np.float64]:
    """Limits as a writable C array (n, 6), from rows of 6 or of 4 (no wheel limit), or one row for all."""
    a = np.asarray(limits, dtype=float)
    if a.ndim == 1:
        a = np.broadcast_to(a, (n, a.shape[0]))
    if a.shape not in ((n, 4), (n, N_LIMITS)):
        raise ValueError(f"limits: expected shape ({n}, {N_LIMITS}), ({n}, 4) or one row, got {a.shape}")
    if a.shape[1] == 4:
        a = np.concatenate([a, np.tile([np.inf, 0.0], (n, 1))], axis=1)
    return np.array(a, order="C")
