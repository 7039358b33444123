"""The NumPy backend: the hot path's kernels in forward-mode dual arithmetic, vectorized over agents.

A dual here is an array (1 + P, R): row 0 the values of R agents (rows of the problem), rows 1..P their partial
derivatives by θ = (Ψ, γ, v_l, ω_l) (P = 4 in a rollout, P = 0 where only values are needed). Every function
mirrors the numba kernel of the same name operation by operation (`dual`, `unicycle.arc_h`,
`leader.desired_motion_h`, `follower.control_h`, `obstacles.avoid` and `proximity_cost`,
`rollout.rollout_agent`, `follower.closed_loop_step`), with branches as masks, so values and gradients equal the
kernels' to rounding. Python loops run over the horizon's steps and over the columns of the obstacle lists only.
Selected by `formation_mpc.backend`; needs NumPy alone.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from formation_mpc.dual import _F, SERIES_TURN
from formation_mpc.follower import EPS, K_TRACK, OMEGA_MAX, V_MAX
from formation_mpc.leader import V_FD_DELTA
from formation_mpc.obstacles import _TINY, FieldParams

Array = NDArray[np.float64]

_GOAL_DELTA2 = 1e-12  # rollout._GOAL_DELTA2


# ---------------------------------------------------------------------------------------------- dual numbers


def const(x: Array | float, n: int, p: int) -> Array:
    out = np.zeros((1 + p, n))
    out[0] = x
    return out


def seed(x: Array, k: int, p: int) -> Array:
    out = const(x, x.shape[0], p)
    out[1 + k] = 1.0
    return out


def addc(a: Array, c: Array | float) -> Array:
    out = a.copy()
    out[0] = a[0] + c
    return out


def scale(a: Array, c: Array | float) -> Array:
    return c * a


def mul(a: Array, b: Array) -> Array:
    out = a * b[0]  # value a b, and a' b: then + a b' (the kernel's order of the two terms)
    out[1:] += a[0] * b[1:]
    return out


def chain(a: Array, f: Array, df: Array) -> Array:
    out = df * a
    out[0] = f
    return out


def div(a: Array, b: Array) -> Array:
    inv = 1.0 / b[0]
    q = a[0] * inv
    out = np.empty_like(a)
    out[0] = q
    out[1:] = (a[1:] - q * b[1:]) * inv
    return out


def sin(a: Array) -> Array:
    return chain(a, np.sin(a[0]), np.cos(a[0]))


def cos(a: Array) -> Array:
    return chain(a, np.cos(a[0]), -np.sin(a[0]))


def sqrt(a: Array) -> Array:
    r = np.sqrt(a[0])
    return chain(a, r, 0.5 / r)


def tanh(a: Array) -> Array:
    t = np.tanh(a[0])
    return chain(a, t, 1.0 - t * t)


def rotate(c: Array, s: Array, cr: Array, sr: Array) -> tuple[Array, Array]:
    return mul(c, cr) - mul(s, sr), mul(s, cr) + mul(c, sr)


def saturate_pair(v: Array, w: Array, v_max: Array, w_max: Array) -> tuple[Array, Array]:
    """`dual.saturate_pair` for all rows: (v, ω) scaled together into their limits."""
    av = np.abs(v[0])
    aw = np.abs(w[0])
    sat = (av > v_max) | (aw > w_max)
    if not sat.any():
        return v, w
    v_binds = av * w_max >= aw * v_max
    # s = v_max/|v| (v binds) or ω_max/|ω|, as duals; rows that do not saturate divide by 1 and are discarded
    denom = np.where(
        v_binds[None], np.where(v[0] > 0.0, 1.0, -1.0)[None] * v, np.where(w[0] > 0.0, 1.0, -1.0)[None] * w
    )
    denom[0] = np.where(sat, denom[0], 1.0)
    s = div(const(np.where(v_binds, v_max, w_max), v.shape[1], v.shape[0] - 1), denom)
    vs = mul(v, s)
    ws = mul(w, s)
    vs[0] = np.where(v_binds, np.copysign(v_max, v[0]), vs[0])
    ws[0] = np.where(v_binds, ws[0], np.copysign(w_max, w[0]))
    return np.where(sat[None], vs, v), np.where(sat[None], ws, w)


def smoothstep(a: Array) -> Array:
    s = a[0]
    out = chain(a, s * s * (3.0 - 2.0 * s), 6.0 * s * (1.0 - s))
    low, high = s <= 0.0, s >= 1.0
    out[:, low] = 0.0
    out[:, high] = 0.0
    out[0, high] = 1.0
    return out


def hinge_sq(a: Array) -> Array:
    out = chain(a, 0.5 * a[0] * a[0], a[0])
    out[:, a[0] <= 0.0] = 0.0
    return out


def arc_terms_trig(a: Array) -> tuple[Array, Array, Array, Array]:
    """`dual.arc_terms_trig`: (sin a / a, (1 − cos a)/a, sin a, cos a), series below SERIES_TURN."""
    x = a[0]
    small = np.abs(x) <= SERIES_TURN
    u = x * x
    S = 1.0 - u * (_F[3] - u * (_F[5] - u * (_F[7] - u * (_F[9] - u * (_F[11] - u * (_F[13] - u * _F[15]))))))
    dS = -x * (2 * _F[3] - u * (4 * _F[5] - u * (6 * _F[7] - u * (8 * _F[9] - u * (10 * _F[11] - u * (
        12 * _F[13] - u * 14 * _F[15]))))))  # fmt: skip
    Cx = _F[2] - u * (_F[4] - u * (_F[6] - u * (_F[8] - u * (_F[10] - u * (_F[12] - u * (_F[14] - u * _F[16]))))))
    dC = _F[2] - u * (3 * _F[4] - u * (5 * _F[6] - u * (7 * _F[8] - u * (9 * _F[10] - u * (11 * _F[12] - u * (
        13 * _F[14] - u * 15 * _F[16]))))))  # fmt: skip
    C = x * Cx
    sx = x * S
    cx = 1.0 - u * Cx
    if not small.all():
        big = ~small
        xb = x[big]
        sb, cb = np.sin(xb), np.cos(xb)
        S[big] = sb / xb
        dS[big] = (xb * cb - sb) / (xb * xb)
        C[big] = (1.0 - cb) / xb
        dC[big] = (xb * sb - (1.0 - cb)) / (xb * xb)
        sx[big] = sb
        cx[big] = cb
    return chain(a, S, dS), chain(a, C, dC), chain(a, sx, cx), chain(a, cx, -sx)


# ---------------------------------------------------------------------------------------------- the models


def arc(qx: Array, qy: Array, psi: Array, v: Array, omega: Array, s: Array) -> tuple[Array, Array, Array]:
    """`unicycle.arc`: the pose after s [s] (per row) at constant (v, ω)."""
    turn = scale(omega, s)
    S, C, _, _ = arc_terms_trig(turn)
    c = cos(psi)
    sn = sin(psi)
    ds = scale(v, s)
    qx1 = qx + mul(ds, mul(S, c) - mul(C, sn))
    qy1 = qy + mul(ds, mul(S, sn) + mul(C, c))
    return qx1, qy1, psi + turn


def arc_h(qx: Array, qy: Array, c: Array, sn: Array, v: Array, omega: Array, s: float):
    """`unicycle.arc_h`: (qx, qy, cos ψ(s), sin ψ(s), ω s)."""
    turn = scale(omega, s)
    S, C, st, ct = arc_terms_trig(turn)
    ds = scale(v, s)
    qx1 = qx + mul(ds, mul(S, c) - mul(C, sn))
    qy1 = qy + mul(ds, mul(S, sn) + mul(C, c))
    c1, s1 = rotate(c, sn, ct, st)
    return qx1, qy1, c1, s1, turn


def desired_motion_h(tau_x, tau_y, q_lx, q_ly, cl, sl, ca, sa, gamma, v_l, omega_l):
    """`leader.desired_motion_h`: (q_fd_x, q_fd_y, h_fd_x, h_fd_y, v_fd)."""
    gx = scale(gamma, tau_x)
    gy = scale(gamma, tau_y)
    rx = mul(ca, gx) - mul(sa, gy)
    ry = mul(sa, gx) + mul(ca, gy)
    vx = mul(v_l, cl) - mul(omega_l, ry)
    vy = mul(v_l, sl) + mul(omega_l, rx)
    v_fd = sqrt(addc(mul(vx, vx) + mul(vy, vy), V_FD_DELTA * V_FD_DELTA))
    return q_lx + rx, q_ly + ry, div(vx, v_fd), div(vy, v_fd), v_fd


def avoid(px, py, ux, uy, obstacles: Array, active: NDArray[np.int64], count: NDArray[np.int64], field: FieldParams):
    """`obstacles.avoid` for all rows: column k of `active` is each row's k-th obstacle (if k < its count)."""
    n_cols = int(count.max(initial=0))
    if n_cols == 0:
        return ux, uy
    u_norm = sqrt(addc(mul(ux, ux) + mul(uy, uy), _TINY))
    keep = const(1.0, ux.shape[1], ux.shape[0] - 1)
    sx = np.zeros_like(ux)
    sy = np.zeros_like(uy)
    inv_band = 1.0 / field.d_inf
    for k in range(n_cols):
        o = np.where(k < count, active[:, k], 0)
        ox, oy, r = obstacles[o, 0], obstacles[o, 1], obstacles[o, 2] + field.margin
        ex = px[0] - ox
        ey = py[0] - oy
        take = (k < count) & ~(np.sqrt(ex * ex + ey * ey + _TINY) - r >= field.d_inf)
        if not take.any():
            continue  # every row outside the band: the kernel skips the obstacle
        dx = addc(px, -ox)
        dy = addc(py, -oy)
        dist = sqrt(addc(mul(dx, dx) + mul(dy, dy), _TINY))
        clear = addc(dist, -r)
        w = addc(-smoothstep(scale(clear, inv_band)), 1.0)
        nx = div(dx, dist)
        ny = div(dy, dist)
        tx = -ny
        ty = nx
        u_t = div(mul(ux, tx) + mul(uy, ty), u_norm)
        sgn = tanh(addc(scale(u_t, 1.0 / field.kappa), field.bias))
        gx = mul(sgn, tx) + scale(nx, field.k_n)
        gy = mul(sgn, ty) + scale(ny, field.k_n)
        g_norm = sqrt(mul(gx, gx) + mul(gy, gy))
        wu = div(mul(w, u_norm), g_norm)
        t = take[None]
        sx = np.where(t, sx + mul(wu, gx), sx)
        sy = np.where(t, sy + mul(wu, gy), sy)
        keep = np.where(t, mul(keep, addc(-w, 1.0)), keep)
    return mul(keep, ux) + sx, mul(keep, uy) + sy


def proximity_cost(qx, qy, obstacles: Array, active: NDArray[np.int64], count: NDArray[np.int64], field: FieldParams):
    """`obstacles.proximity_cost` for all rows."""
    total = np.zeros_like(qx)
    inv_band = 1.0 / field.d_cost
    for k in range(int(count.max(initial=0))):
        o = np.where(k < count, active[:, k], 0)
        ox, oy, r = obstacles[o, 0], obstacles[o, 1], obstacles[o, 2] + field.margin
        ex = qx[0] - ox
        ey = qy[0] - oy
        take = (k < count) & ~(np.sqrt(ex * ex + ey * ey + _TINY) - r >= field.d_cost)
        if not take.any():
            continue
        dx = addc(qx, -ox)
        dy = addc(qy, -oy)
        clear = addc(sqrt(addc(mul(dx, dx) + mul(dy, dy), _TINY)), -r)
        total = np.where(take[None], total + hinge_sq(addc(-scale(clear, inv_band), 1.0)), total)
    return total


def control_h(qx, qy, c, s, q_fdx, q_fdy, h_fdx, h_fdy, v_fd, omega_fd, limits: Array, obstacles, active, count,
              field):  # fmt: skip
    """`follower.control_h`: the saturated (v, ω) of every row."""
    eps = limits[:, EPS]
    k = limits[:, K_TRACK]
    q_dex = q_fdx + scale(h_fdx, eps)
    q_dey = q_fdy + scale(h_fdy, eps)
    w_eps = scale(omega_fd, eps)
    dq_dex = mul(v_fd, h_fdx) - mul(w_eps, h_fdy)
    dq_dey = mul(v_fd, h_fdy) + mul(w_eps, h_fdx)
    pex = qx + scale(c, eps)
    pey = qy + scale(s, eps)
    ux = dq_dex + scale(q_dex - pex, k)
    uy = dq_dey + scale(q_dey - pey, k)
    ux, uy = avoid(pex, pey, ux, uy, obstacles, active, count, field)
    v = mul(c, ux) + mul(s, uy)
    w = scale(mul(c, uy) - mul(s, ux), 1.0 / eps)
    return saturate_pair(v, w, limits[:, V_MAX], limits[:, OMEGA_MAX])


def follower_step(qx, qy, c, s, q_lx, q_ly, cl, sl, ca, sa, gamma, v_l, omega_l, dt, tau, limits, obstacles, active,
                  count, field):  # fmt: skip
    """`follower.follower_step`: (qx, qy, c, s, turn, v, ω) after one step dt."""
    q_fdx, q_fdy, h_fdx, h_fdy, v_fd = desired_motion_h(tau[:, 0], tau[:, 1], q_lx, q_ly, cl, sl, ca, sa, gamma, v_l,
                                                        omega_l)  # fmt: skip
    v, w = control_h(qx, qy, c, s, q_fdx, q_fdy, h_fdx, h_fdy, v_fd, omega_l, limits, obstacles, active, count, field)
    qx1, qy1, c1, s1, turn = arc_h(qx, qy, c, s, v, w, dt)
    return qx1, qy1, c1, s1, turn, v, w


def robust_sq(half_sq: Array, delta: float) -> Array:
    """`rollout.robust_sq`: the pseudo-Huber form of s = ½‖e‖² (s itself for δ = 0)."""
    if delta <= 0.0:
        return half_sq
    d2 = delta * delta
    return scale(addc(sqrt(addc(scale(half_sq, 2.0 / d2), 1.0)), -1.0), d2)


# ---------------------------------------------------------------------------------------------- entry points


def rollout_batch(x0, leader0, theta, tau, limits, goal, obstacles, active, count, field, cost) -> tuple[Array, Array]:
    """`rollout.rollout_batch`: (J (N,), ∂J/∂θ (N, 4)) of N agents, each at its own θ_i, by one batched rollout."""
    n = x0.shape[0]
    p = 4
    Psi = seed(theta[:, 0], 0, p)
    gamma = seed(theta[:, 1], 1, p)
    v_l = seed(theta[:, 2], 2, p)
    omega_l = seed(theta[:, 3], 3, p)
    c_Psi = cos(Psi)
    s_Psi = sin(Psi)
    dt = cost.dt
    S_l, C_l, st_l, ct_l = arc_terms_trig(scale(omega_l, dt))
    step_l = scale(v_l, dt)
    q_lx = const(leader0[:, 0], n, p)
    q_ly = const(leader0[:, 1], n, p)
    cl = const(np.cos(leader0[:, 2]), n, p)
    sl = const(np.sin(leader0[:, 2]), n, p)
    qx = const(x0[:, 0], n, p)
    qy = const(x0[:, 1], n, p)
    c = const(np.cos(x0[:, 2]), n, p)
    s = const(np.sin(x0[:, 2]), n, p)
    j_obs = np.zeros((1 + p, n))
    with_obstacles = cost.rho_obstacle != 0.0 and int(count.max(initial=0)) > 0
    for _ in range(cost.steps):
        ca, sa = rotate(cl, sl, c_Psi, s_Psi)
        qx, qy, c, s, _, _, _ = follower_step(qx, qy, c, s, q_lx, q_ly, cl, sl, ca, sa, gamma, v_l, omega_l, dt, tau,
                                              limits, obstacles, active, count, field)  # fmt: skip
        q_lx = q_lx + mul(step_l, mul(S_l, cl) - mul(C_l, sl))
        q_ly = q_ly + mul(step_l, mul(S_l, sl) + mul(C_l, cl))
        cl, sl = rotate(cl, sl, ct_l, st_l)
        if with_obstacles:
            j_obs = j_obs + proximity_cost(qx, qy, obstacles, active, count, field)
    ca, sa = rotate(cl, sl, c_Psi, s_Psi)
    gx = scale(gamma, tau[:, 0])
    gy = scale(gamma, tau[:, 1])
    ex = qx - (q_lx + (mul(ca, gx) - mul(sa, gy)))
    ey = qy - (q_ly + (mul(sa, gx) + mul(ca, gy)))
    j_form = robust_sq(scale(mul(ex, ex) + mul(ey, ey), 0.5), cost.robust_scale)
    dg = addc(gamma, -cost.gamma_desired)
    j_scale = scale(mul(dg, dg), 0.5)
    to_gx = const(goal[:, 0], n, p) - q_lx
    to_gy = const(goal[:, 1], n, p) - q_ly
    dist2 = mul(to_gx, to_gx) + mul(to_gy, to_gy)
    along = mul(cl, to_gx) + mul(sl, to_gy)
    j_head = addc(-div(along, sqrt(addc(dist2, _GOAL_DELTA2))), 1.0)
    j_goal = robust_sq(scale(dist2, 0.5), cost.robust_scale)
    total = scale(j_obs, cost.rho_obstacle)
    total = total + scale(j_scale, cost.rho_scale)
    total = total + scale(j_form, cost.rho_formation)
    total = total + scale(j_head, cost.rho_heading)
    total = total + scale(j_goal, cost.rho_goal)
    return total[0].copy(), np.ascontiguousarray(total[1:].T)


def closed_loop_step(poses, leader0, theta, s, dt, tau, limits, obstacles, active, count, field):
    """`follower.closed_loop_step` of N agents in values: (poses after dt (N, 3), inputs (N, 2))."""
    n, p = poses.shape[0], 0
    v_l = const(theta[:, 2], n, p)
    omega_l = const(theta[:, 3], n, p)
    q_lx, q_ly, psi_l = arc(const(leader0[:, 0], n, p), const(leader0[:, 1], n, p), const(leader0[:, 2], n, p),
                            v_l, omega_l, s)  # fmt: skip
    a = psi_l + const(theta[:, 0], n, p)
    psi = const(poses[:, 2], n, p)
    qx1, qy1, _, _, turn, v, w = follower_step(
        const(poses[:, 0], n, p), const(poses[:, 1], n, p), cos(psi), sin(psi), q_lx, q_ly, cos(psi_l), sin(psi_l),
        cos(a), sin(a), const(theta[:, 1], n, p), v_l, omega_l, dt, tau, limits, obstacles, active, count, field,
    )  # fmt: skip
    out_poses = np.stack([qx1[0], qy1[0], (psi + turn)[0]], axis=1)
    return out_poses, np.stack([v[0], w[0]], axis=1)


def arc_step(poses: Array, inputs: Array, dt: float) -> Array:
    """`plant.Unicycle.step` in values: each pose moved on the arc of its held (v, ω) for dt."""
    n = poses.shape[0]
    psi = const(poses[:, 2], n, 0)
    qx, qy, _, _, turn = arc_h(const(poses[:, 0], n, 0), const(poses[:, 1], n, 0), cos(psi), sin(psi),
                               const(inputs[:, 0], n, 0), const(inputs[:, 1], n, 0), dt)  # fmt: skip
    return np.stack([qx[0], qy[0], (psi + turn)[0]], axis=1)


__all__ = ["arc_step", "closed_loop_step", "rollout_batch"]
