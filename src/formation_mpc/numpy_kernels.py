"""The NumPy backend: the hot path's kernels in forward-mode dual arithmetic, vectorized over agents.

Layout. A dual is an array (..., 1 + P, R): along axis −2 slot 0 holds the values of R rows (agents) and slots
1..P their partial derivatives by θ = (Ψ, γ, v_l, ω_l) (P = 4 in a rollout, P = 0 where only values are needed).
Leading axes stack duals that go through the same arithmetic, so that one NumPy call does all of them: a point
or a heading is a pair (2, 1 + P, R) on axis −3 ((x, y) or (cos, sin)), an agent's obstacle columns are an axis
(K, ...), the horizon's steps another (H, ...). At these sizes (a few agents) a NumPy call costs its Python
overhead, not its arithmetic, so the code is written to make few calls.

Every function mirrors the numba kernel of the same name operation by operation (`dual`, `unicycle.arc_h`,
`leader.desired_motion_h`, `follower.control_h`, `obstacles.avoid` and `proximity_cost`, `rollout.rollout_agent`,
`follower.closed_loop_step`), with branches as masks, so values and gradients equal the kernels' to rounding.
A rollout (`rollout_batch`) is arranged in four parts:

1. `leader_track`: the leader's pose at every step of the horizon, all steps at once (it depends on θ alone);
2. `desired_track`: at every step the desired point's ε-point and velocity (eqs. 6–7), at once;
3. the time loop, `follower_step` per step: the ε-point command, the obstacle field (`avoid`), the body-frame
   (v, ω) (`body_inputs`), the saturation (`saturate_pair`) and the exact arc (`arc_h`); it stores the agent's
   positions;
4. the costs: `stage_cost` of the stored positions (the obstacle proximity, summed over the horizon), all steps
   at once, and `terminal_cost`.

The model step (`closed_loop_step`) and the commands go through the same three functions with P = 0. Python
loops run over the horizon's steps only. Selected by `formation_mpc.backend`; needs NumPy alone.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from formation_mpc.dual import _F, SERIES_TURN
from formation_mpc.follower import EPS, HALF_AXLE, K_TRACK, OMEGA_MAX, V_MAX, WHEEL_MAX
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
    """a + c, c a constant per row (R,) or a float."""
    out = a.copy()
    out[..., 0, :] += c
    return out


def scale(a: Array, c: Array | float) -> Array:
    """c a, c a constant per row (R,) or a float."""
    return c * a


def mul(a: Array, b: Array) -> Array:
    """a b of (broadcast) stacks of duals."""
    out = a * b[..., :1, :]  # value a b, and a' b: then + a b' (the kernel's order of the two terms)
    out[..., 1:, :] += a[..., :1, :] * b[..., 1:, :]
    return out


def div(a: Array, b: Array) -> Array:
    inv = 1.0 / b[..., :1, :]
    out = a * inv
    out[..., 1:, :] = (a[..., 1:, :] - out[..., :1, :] * b[..., 1:, :]) * inv
    return out


def chain(a: Array, f: Array, df: Array) -> Array:
    """f(a) from the values f = f(a[value]) and the slopes df = f'(a[value]), both (..., R)."""
    out = df[..., None, :] * a
    out[..., 0, :] = f
    return out


def sin(a: Array) -> Array:
    x = a[..., 0, :]
    return chain(a, np.sin(x), np.cos(x))


def cos(a: Array) -> Array:
    x = a[..., 0, :]
    return chain(a, np.cos(x), -np.sin(x))


def sqrt(a: Array) -> Array:
    r = np.sqrt(a[..., 0, :])
    return chain(a, r, 0.5 / r)


def tanh(a: Array) -> Array:
    t = np.tanh(a[..., 0, :])
    return chain(a, t, 1.0 - t * t)


def perp(a: Array) -> Array:
    """J a = (−a_y, a_x) of pairs a (..., 2, 1 + P, R)."""
    return a[..., ::-1, :, :] * _PERP


_PERP = np.array([-1.0, 1.0])[:, None, None]


def dot(a: Array, b: Array) -> Array:
    """a_x b_x + a_y b_y of pairs (..., 2, 1 + P, R)."""
    m = mul(a, b)
    return m[..., 0, :, :] + m[..., 1, :, :]


def norm(a: Array, tiny: float = 0.0) -> Array:
    """√(a · a + tiny) of pairs a (..., 2, 1 + P, R), a dual (..., 1 + P, R) (`sqrt(addc(dot(a, a), tiny))`)."""
    m = a * a[..., :1, :]  # a_0² in slot 0, a_0 a' in the others
    s = m[..., 0, :, :] + m[..., 1, :, :]
    r = np.sqrt(s[..., :1, :] + tiny)
    out = s / r
    out[..., :1, :] = r
    return out


def rotate(f: Array, cs: Array) -> Array:
    """h(ψ + r) = cos r h(ψ) + sin r J h(ψ) from the frame f (..., 2, 2, 1 + P, R) of ψ (see `frame`) and the pair
    cs = (cos r, sin r) (2, 1 + P, R) (angle addition, the kernels' `dual.rotate`)."""
    m = mul(f, cs[:, None])
    return m[..., 0, :, :, :] + m[..., 1, :, :, :]


class Limits(NamedTuple):
    """Each row's limits (`follower.limits_array`'s columns), taken apart once per rollout: ε, k_track, 1/ε,
    v_max, ω_max, the wheels' wheel_max and half axle; wheeled: wheel_max is finite, wheel_finite: wheel_max
    where it is, else 0 (`saturate`)."""

    eps: Array
    k_track: Array
    inv_eps: Array
    v_max: Array
    w_max: Array
    wheel_max: Array
    half_axle: Array
    wheeled: NDArray[np.bool_]
    wheel_finite: Array


def limits_of(limits: Array) -> Limits:
    """`Limits` of the rows of a limits array (R, ·)."""
    wheel = limits[:, WHEEL_MAX]
    wheeled = np.isfinite(wheel)
    return Limits(limits[:, EPS], limits[:, K_TRACK], 1.0 / limits[:, EPS], limits[:, V_MAX], limits[:, OMEGA_MAX],
                  wheel, limits[:, HALF_AXLE], wheeled, np.where(wheeled, wheel, 0.0))  # fmt: skip


def saturate(vw: Array, lim: Limits) -> Array:
    """`dual.saturate_pair` for all rows of vw = (v, ω) (2, 1 + P, R): scaled together into their limits (the
    wheels' included)."""
    v_max, w_max, wheel_max, half_axle = lim.v_max, lim.w_max, lim.wheel_max, lim.half_axle
    av, aw = np.abs(vw[:, 0])
    wheel = av + half_axle * aw
    sat = (av > v_max) | (aw > w_max) | (wheel > wheel_max)
    if not sat.any():
        return vw
    # the wheel bound binds first when its ratio is the smallest (never where wheel_max = inf, as in the kernel)
    w_binds = sat & lim.wheeled & (lim.wheel_finite * av < v_max * wheel) & (lim.wheel_finite * aw < w_max * wheel)
    v_binds = ~w_binds & (av * w_max >= aw * v_max)
    # s = v_max/|v| (v binds), ω_max/|ω| or wheel_max/(|v| + b/2 |ω|), as a dual; rows that do not saturate
    # divide by 1 and are discarded
    mag = np.where(vw[:, :1] > 0.0, vw, -vw)  # (|v|, |ω|) as duals
    denom = np.where(w_binds, mag[0] + half_axle * mag[1], np.where(v_binds, mag[0], mag[1]))
    inv = 1.0 / np.where(sat, denom[0], 1.0)
    top = np.where(w_binds, wheel_max, np.where(v_binds, v_max, w_max))
    q = np.where(sat, top, 1.0) * inv
    s = denom * (-q * inv)
    s[0] = q
    out = mul(vw, s)
    out[0, 0] = np.where(v_binds, np.copysign(v_max, vw[0, 0]), out[0, 0])
    out[1, 0] = np.where(~w_binds & ~v_binds, np.copysign(w_max, vw[1, 0]), out[1, 0])
    return np.where(sat, out, vw)


def field_weight(dist: Array, r: Array | float, band: float) -> Array:
    """1 − smoothstep((dist − r)/band) of duals dist (..., 1 + P, R): the weight of the avoidance field (as the
    kernels' `obstacles.avoid` forms it), with the smoothstep's branches as a clip of its argument to [0, 1]."""
    inv = 1.0 / band
    s = np.minimum(np.maximum((dist[..., 0, :] - r) * inv, 0.0), 1.0)
    return chain(dist, 1.0 - s * s * (3.0 - 2.0 * s), (-6.0 * inv) * s * (1.0 - s))


def hinge_sq(a: Array) -> Array:
    x = a[..., 0, :]
    return chain(a, 0.5 * x * x, x) * (x > 0.0)[..., None, :]


def _series_coefficients() -> Array:
    """(4, 8): the Horner series of `dual._arc_series` as coefficients of u^j, u = x², j = 0..7, of
    S = sin x / x, −(dS/dx)/x, (1 − cos x)/x² and d/dx (1 − cos x)/x."""
    c = np.zeros((4, 8))
    for j in range(8):
        sign = (-1.0) ** j
        c[0, j] = sign * _F[2 * j + 1]
        c[1, j] = sign * (2 * j + 2) * _F[2 * j + 3] if 2 * j + 3 < len(_F) else 0.0
        c[2, j] = sign * _F[2 * j + 2]
        c[3, j] = sign * (2 * j + 1) * _F[2 * j + 2]
    return c


_SERIES = _series_coefficients()
_SERIES_EVEN = _SERIES[:, 0::2, None]  # (4, 4, 1): Estrin's scheme, first level
_SERIES_ODD = _SERIES[:, 1::2, None]


def _series(x: Array) -> Array:
    """(4, ...): the four series of `_series_coefficients` at x (...), by Estrin's scheme (elementwise, so a row's
    result does not depend on the other rows)."""
    u = x * x
    u2 = u * u
    a = _SERIES_EVEN + _SERIES_ODD * u  # (4, 4, ...): c_2i + c_2i+1 u
    b = a[:, 0::2] + a[:, 1::2] * u2  # (4, 2, ...)
    return b[:, 0] + b[:, 1] * (u2 * u2)


def frame(psi: Array) -> Array:
    """The frame (h(ψ), J h(ψ)) of angles ψ (..., 1 + P, R): (..., 2, 2, 1 + P, R), rows (cos, sin), (−sin, cos)."""
    x = psi[..., 0, :]
    c, s = np.cos(x), np.sin(x)
    val = np.stack([c, s, -s, c], axis=-2)
    slope = np.stack([-s, c, -c, -s], axis=-2)
    return chain(psi[..., None, :, :], val, slope).reshape(*psi.shape[:-2], 2, 2, *psi.shape[-2:])


def arc_terms_frame(a: Array) -> Array:
    """`dual.arc_terms_trig` of the turns a (1 + P, R) as the matrix M (3, 2, 1 + P, R) that maps a frame
    F = (h, J h) onto (the arc's direction S h + C J h, h rotated by a, J of it): rows (S, C), (cos a, sin a),
    (−sin a, cos a), S = sin a / a, C = (1 − cos a)/a. Series below SERIES_TURN, closed forms above."""
    x = a[0]
    poly = _series(x)
    val = np.empty((6, x.shape[0]))
    slope = np.empty((6, x.shape[0]))
    val[0] = poly[0]  # S
    slope[0] = -x * poly[1]  # dS
    val[1] = x * poly[2]  # C
    slope[1] = poly[3]  # dC
    val[3] = x * poly[0]  # sin x
    val[2] = 1.0 - (x * x) * poly[2]  # cos x
    big = np.abs(x) > SERIES_TURN
    if big.any():
        xb = x[big]
        sb, cb = np.sin(xb), np.cos(xb)
        val[0, big] = sb / xb
        slope[0, big] = (xb * cb - sb) / (xb * xb)
        val[1, big] = (1.0 - cb) / xb
        slope[1, big] = (xb * sb - (1.0 - cb)) / (xb * xb)
        val[3, big] = sb
        val[2, big] = cb
    slope[2] = -val[3]
    slope[3] = val[2]
    val[4] = -val[3]
    val[5] = val[2]
    slope[4] = -val[2]
    slope[5] = -val[3]
    return chain(a[None], val, slope).reshape(3, 2, *a.shape)


# ---------------------------------------------------------------------------------------------- the models


def arc_h(q: Array, f: Array, vw: Array, s: float | Array) -> tuple[Array, Array, Array]:
    """`unicycle.arc_h`: (position, frame, ω s) after s [s] (a float or per row) at constant vw = (v, ω)
    (2, 1 + P, R), from the position q (2, 1 + P, R) and the frame f (2, 2, 1 + P, R) of the heading (`frame`)."""
    ds, turn = scale(vw, s)
    m = mul(arc_terms_frame(turn)[:, :, None], f[None])  # (3, 2, 2, ·)
    m = m[:, 0] + m[:, 1]  # the arc's direction, the new frame
    return q + mul(m[0], ds), m[1:], turn


class Obstacles(NamedTuple):
    """Each row's culled obstacles as K columns (the kernels' `active` lists, padded): column k of row i is its
    k-th obstacle if k < count_i (`valid`). xy (K, 2, R) centres, r (K, R) radii inflated by the margin,
    shift (K, 2, 1 + P, R) the centres as duals (constant), for p − centre in one subtraction. walls (W, 3): the
    arena's walls that are set (`obstacles._wall`, in its order), (n_x, n_y, offset + margin) each."""

    valid: NDArray[np.bool_]
    xy: Array
    r: Array
    shift: Array
    walls: Array


def obstacle_columns(obstacles: Array, active: NDArray[np.int64], count: NDArray[np.int64], field: FieldParams,
                     p: int) -> Obstacles:  # fmt: skip
    """`Obstacles` of the rows' active lists (R, ·) with counts (R,), for duals with P slots."""
    n = count.shape[0]
    k = int(count.max(initial=0))
    valid = np.arange(k)[:, None] < count[None, :]
    idx = np.where(valid, active[:, :k].T, 0) if k else np.zeros((0, n), dtype=np.int64)
    ob = obstacles[idx] if obstacles.shape[0] else np.zeros((k, n, 3))
    xy = np.ascontiguousarray(ob[..., :2].transpose(0, 2, 1))
    shift = np.zeros((k, 2, 1 + p, n))
    shift[:, :, 0] = xy
    walls = np.array([(1.0, 0.0, field.xmin), (-1.0, 0.0, -field.xmax), (0.0, 1.0, field.ymin),
                      (0.0, -1.0, -field.ymax)])  # fmt: skip
    walls = walls[np.isfinite(walls[:, 2])]  # an absent wall is never near
    walls[:, 2] += field.margin
    return Obstacles(valid, xy, ob[..., 2] + field.margin, shift, walls)


def _wall_clearance(q: Array, walls: Array) -> Array:
    """(W, ...) the clearance n · q − offset − margin of the points q (2, ..., R) (values) from each wall."""
    shape = (walls.shape[0],) + (1,) * (q.ndim - 1)
    return walls[:, 0].reshape(shape) * q[0] + walls[:, 1].reshape(shape) * q[1] - walls[:, 2].reshape(shape)


def _near(q: Array, obs: Obstacles, band: float) -> NDArray[np.bool_]:
    """Per column and row (..., K, R), whether the point q (..., 2, 1 + P, R) is within `band` of the obstacle's
    inflated surface (the kernels' `_beyond`, negated), in plain floats."""
    e = q[..., None, :, 0, :] - obs.xy
    dist = np.sqrt(e[..., 0, :] ** 2 + e[..., 1, :] ** 2 + _TINY)
    return obs.valid & ~(dist - obs.r >= band)


def avoid(pe: Array, u: Array, obs: Obstacles, field: FieldParams) -> Array:
    """`obstacles.avoid` for all rows and all obstacle columns at once, then the walls: the ε-point command u
    (2, 1 + P, R) after the field, at the ε-point pe (2, 1 + P, R)."""
    take = _near(pe, obs, field.d_inf)
    if take.any():  # else every row is outside every band: the kernel skips them all
        u_norm = norm(u, _TINY)
        dd = pe - obs.shift  # (K, 2, 1 + P, R)
        dist = norm(dd, _TINY)
        w = field_weight(dist, obs.r, field.d_inf)
        nrm = div(dd, dist[:, None])
        tng = perp(nrm)
        u_t = div(dot(u, tng), u_norm)
        sig = np.tanh(u_t[:, 0] * (1.0 / field.kappa) + field.bias)
        sgn = chain(u_t, sig, (1.0 - sig * sig) * (1.0 / field.kappa))  # tanh(u_t / κ + bias)
        g = mul(tng, sgn[:, None]) + scale(nrm, field.k_n)
        g_norm = norm(g)
        wu = div(mul(w, u_norm), g_norm)
        t = take[:, None, :]
        push = np.where(t[:, None], mul(g, wu[:, None]), 0.0).sum(axis=0)
        keep = addc(np.where(t, -w, 0.0), 1.0)  # 1 − w, or the constant 1 where the row skips the column
        kept = keep[0]
        for k in range(1, keep.shape[0]):
            kept = mul(kept, keep[k])
        u = mul(u, kept) + push
    if not obs.walls.shape[0]:
        return u
    near_walls = ~(_wall_clearance(pe[:, 0], obs.walls) >= field.d_inf)  # (W, R)
    if not near_walls.any():
        return u
    # `obstacles.avoid`'s walls: u' = u + w (k_n ‖u‖ − u·n) n, wall by wall
    w_norm = norm(u, _TINY)
    for j in np.flatnonzero(near_walls.any(axis=1)):
        nx0, ny0, r = obs.walls[j]
        near = near_walls[j]
        w = field_weight(scale(pe[0], nx0) + scale(pe[1], ny0), r, field.d_inf)
        u_n = scale(u[0], nx0) + scale(u[1], ny0)
        push = mul(w, scale(w_norm, field.k_n) - u_n)
        moved = np.stack([u[0] + scale(push, nx0), u[1] + scale(push, ny0)])
        u = np.where(near[None, None], moved, u)
    return u


def body_inputs(f: Array, u: Array, inv_eps: Array) -> Array:
    """Eq. (9): (v, ω) (2, 1 + P, R) of the ε-point command u (2, 1 + P, R) in the frame f of the heading: its
    body-frame components h · u and J h · u, the lateral one scaled by 1/ε."""
    m = mul(f, u[None])
    vw = m[:, 0] + m[:, 1]
    vw[1] *= inv_eps
    return vw


class Track(NamedTuple):
    """The leader-side part of every step of a closed loop (`desired_track`), stacked on axis 0 (steps):
    q_de, dq_de (T, 2, 1 + P, R) the desired ε-point and its velocity (eqs. 6–7)."""

    q_de: Array
    dq_de: Array


def desired_track(q_l: Array, h_l: Array, a: Array, gamma: Array, v_l: Array, omega_l: Array, tau: Array,
                  eps: Array) -> tuple[Track, Array]:  # fmt: skip
    """`leader.desired_motion_h` and the leader's half of `follower.control_h` at T steps at once: (Track,
    q_fd (T, 2, 1 + P, R)) from the leader positions q_l and headings h_l = h(ψ_l), a = h(ψ_l + Ψ), all
    (T, 2, 1 + P, R)."""
    g = (gamma[None] * tau.T[:, None, :])[None]  # (1, 2, 1 + P, R): γ τ
    r = mul(a, g[:, :1]) + mul(perp(a), g[:, 1:])  # R(ψ_l + Ψ) γ τ
    vel = mul(h_l, v_l) + mul(perp(r), omega_l)  # v_l h(ψ_l) + ω_l J r
    v_fd = norm(vel, V_FD_DELTA * V_FD_DELTA)[:, None]
    h_fd = div(vel, v_fd)
    q_fd = q_l + r
    q_de = q_fd + scale(h_fd, eps)
    dq_de = mul(h_fd, v_fd) + mul(perp(h_fd), scale(omega_l, eps))
    return Track(q_de, dq_de), q_fd


def follower_step(q: Array, f: Array, q_de: Array, dq_de: Array, lim: Limits, obs: Obstacles,
                  field: FieldParams, dt: float) -> tuple[Array, Array, Array, Array]:  # fmt: skip
    """`follower.follower_step` after its desired motion: (position, frame, turn, (v, ω)) after dt [s], from the
    position q (2, 1 + P, R) and the heading's frame f (2, 2, 1 + P, R); q_de, dq_de this step's `Track`."""
    pe = q + scale(f[0], lim.eps)
    u = dq_de + scale(q_de - pe, lim.k_track)
    if obs.valid.shape[0] or obs.walls.shape[0]:
        u = avoid(pe, u, obs, field)
    vw = saturate(body_inputs(f, u, lim.inv_eps), lim)
    q1, f1, turn = arc_h(q, f, vw, dt)
    return q1, f1, turn, vw


def stage_cost(traj: Array, obs: Obstacles, field: FieldParams) -> Array:
    """Σ_k `obstacles.proximity_cost` of the positions traj (H, 2, 1 + P, R), all steps and columns at once (and
    the walls, wall by wall)."""
    total = np.zeros(traj.shape[2:])
    take = _near(traj, obs, field.d_cost)  # (H, K, R)
    if take.any():
        dd = traj[:, None] - obs.shift
        clear = addc(norm(dd, _TINY), -obs.r)
        cost = hinge_sq(addc(-scale(clear, 1.0 / field.d_cost), 1.0))
        total = np.where(take[:, :, None], cost, 0.0).sum(axis=(0, 1))
    if not obs.walls.shape[0]:
        return total
    near_walls = ~(_wall_clearance(traj[:, :, 0].swapaxes(0, 1), obs.walls) >= field.d_cost)  # (W, H, R)
    for k in np.flatnonzero(near_walls.any(axis=(1, 2))):
        nx0, ny0, r = obs.walls[k]
        near = near_walls[k]
        clear = addc(scale(traj[:, 0], nx0) + scale(traj[:, 1], ny0), -r)
        cost = hinge_sq(addc(-scale(clear, 1.0 / field.d_cost), 1.0))
        total = total + np.where(near[:, None], cost, 0.0).sum(axis=0)
    return total


def robust_sq(half_sq: Array, delta: float) -> Array:
    """`rollout.robust_sq`: the pseudo-Huber form of s = ½‖e‖² (s itself for δ = 0)."""
    if delta <= 0.0:
        return half_sq
    d2 = delta * delta
    return scale(addc(sqrt(addc(scale(half_sq, 2.0 / d2), 1.0)), -1.0), d2)


def leader_track(leader0: Array, v_l: Array, omega_l: Array, dt: float, steps: int) -> tuple[Array, Array]:
    """The leader's constant arc at steps 0..H of dt: (positions (H + 1, 2, 1 + P, R), frames of its headings
    (H + 1, 2, 2, 1 + P, R)).

    The kernel advances the leader by one fixed step and rotation per step (`rollout.rollout_agent`); here the
    heading at step k is ψ_l0 + k ω_l dt and the position the running sum of the same steps."""
    turn = scale(omega_l, dt)
    k = np.arange(steps + 1.0)[:, None, None]
    psi = k * turn
    psi[:, 0] += leader0[:, 2]
    f_l = frame(psi)
    m = mul(f_l[:-1], arc_terms_frame(turn)[0][:, None])  # S h + C J h: the direction of each step
    step = mul(m[:, 0] + m[:, 1], scale(v_l, dt))  # (H, 2, ·)
    q_l = np.empty((steps + 1, *step.shape[1:]))
    q_l[0] = 0.0
    q_l[0, :, 0] = leader0[:, :2].T
    step[0] += q_l[0]
    np.cumsum(step, axis=0, out=q_l[1:])
    return q_l, f_l


def terminal_cost(total: Array, q: Array, q_fd: Array, q_l: Array, h_l: Array, gamma: Array, goal: Array,
                  cost) -> Array:  # fmt: skip
    """total plus the rollout's weighted terminal terms at T = H dt (scale, formation, heading, goal), a dual."""
    e = q - q_fd
    j_form = robust_sq(scale(dot(e, e), 0.5), cost.robust_scale)
    dg = addc(gamma, -cost.gamma_desired)
    j_scale = scale(mul(dg, dg), 0.5)
    to_g = -q_l
    to_g[:, 0] += goal.T
    dist2 = dot(to_g, to_g)
    along = dot(h_l, to_g)
    j_head = addc(-div(along, sqrt(addc(dist2, _GOAL_DELTA2))), 1.0)
    j_goal = robust_sq(scale(dist2, 0.5), cost.robust_scale)
    total = total + scale(j_scale, cost.rho_scale)
    total = total + scale(j_form, cost.rho_formation)
    total = total + scale(j_head, cost.rho_heading)
    return total + scale(j_goal, cost.rho_goal)


# ---------------------------------------------------------------------------------------------- entry points


def rollout_batch(x0, leader0, theta, tau, limits, goal, obstacles, active, count, field, cost,
                  free: NDArray[np.bool_] | None = None) -> tuple[Array, Array]:  # fmt: skip
    """`rollout.rollout_batch`: (J (N,), ∂J/∂θ (N, 4)) of N agents, each at its own θ_i, by one batched rollout.

    free (4,): the components of θ to differentiate by (default all); the others' derivatives are 0. Each
    costs a derivative slot in every operation of the rollout."""
    n, steps, dt = x0.shape[0], cost.steps, cost.dt
    slots = np.flatnonzero(np.ones(4, dtype=bool) if free is None else free)
    p = slots.size
    Psi, gamma, v_l, omega_l = (const(theta[:, c], n, p) for c in range(4))
    for k, c in enumerate(slots):
        (Psi, gamma, v_l, omega_l)[c][1 + k] = 1.0
    # 1. the leader, and 2. what the desired motion makes of it, at every step
    q_l, f_l = leader_track(leader0, v_l, omega_l, dt, steps)
    h_l = f_l[:, 0]
    a = rotate(f_l, frame(Psi)[0])  # h(ψ_l + Ψ)
    track, q_fd = desired_track(q_l, h_l, a, gamma, v_l, omega_l, tau, limits[:, EPS])
    # 3. the agent's closed loop
    q = np.zeros((2, 1 + p, n))
    q[:, 0] = x0[:, :2].T
    f = frame(const(x0[:, 2], n, p))
    with_obstacles = cost.rho_obstacle != 0.0 and (int(count.max(initial=0)) > 0 or field.has_walls)
    obs = obstacle_columns(obstacles, active, count, field, p)
    lim = limits_of(limits)
    traj = np.empty((steps, 2, 1 + p, n))
    for k in range(steps):
        q, f, _, _ = follower_step(q, f, track.q_de[k], track.dq_de[k], lim, obs, field, dt)
        traj[k] = q
    # 4. the costs
    total = scale(stage_cost(traj, obs, field), cost.rho_obstacle) if with_obstacles else np.zeros((1 + p, n))
    total = terminal_cost(total, q, q_fd[steps], q_l[steps], h_l[steps], gamma, goal, cost)
    grad = np.zeros((n, 4))
    grad[:, slots] = total[1:].T
    return total[0].copy(), grad


def closed_loop_step(poses, leader0, theta, s, dt, tau, limits, obstacles, active, count, field):
    """`follower.closed_loop_step` of N agents in values: (poses after dt (N, 3), inputs (N, 2))."""
    n, p = poses.shape[0], 0
    vw_l = theta[:, 2:].T[:, None, :].copy()  # (v_l, ω_l) as constant duals
    v_l, omega_l = vw_l
    # the leader at s: the exact arc from its pose at the switch (`unicycle.arc`)
    psi0 = const(leader0[:, 2], n, p)
    q_l0 = np.zeros((2, 1 + p, n))
    q_l0[:, 0] = leader0[:, :2].T
    q_l, _, turn_l = arc_h(q_l0, frame(psi0), vw_l, s)
    psi_l = psi0 + turn_l
    h_l = frame(psi_l)[0]
    a = frame(psi_l + const(theta[:, 0], n, p))[0]
    track, _ = desired_track(q_l[None], h_l[None], a[None], const(theta[:, 1], n, p), v_l, omega_l, tau,
                             limits[:, EPS])  # fmt: skip
    psi = const(poses[:, 2], n, p)
    q = np.zeros((2, 1 + p, n))
    q[:, 0] = poses[:, :2].T
    obs = obstacle_columns(obstacles, active, count, field, p)
    q1, _, turn, vw = follower_step(q, frame(psi), track.q_de[0], track.dq_de[0], limits_of(limits), obs, field, dt)
    out_poses = np.stack([q1[0, 0], q1[1, 0], (psi + turn)[0]], axis=1)
    return out_poses, np.ascontiguousarray(vw[:, 0].T)


def closed_loop_run(poses, leader0, theta, s, dts, tau, limits, obstacles, active, count, field) -> Array:
    """`closed_loop_step` T times in values: the poses (N, 3) after steps of dts (T,) [s], step k starting s[k]
    (T, N) after the switch. The leader's side of all T steps is one batch of T N rows."""
    n_steps, n = s.shape
    p = 0

    def rows(a: Array) -> Array:
        return np.concatenate([a] * n_steps)

    lead, th = rows(leader0), rows(theta)
    vw_l = th[:, 2:].T[:, None, :].copy()
    psi0 = const(lead[:, 2], n_steps * n, p)
    q_l0 = np.zeros((2, 1 + p, n_steps * n))
    q_l0[:, 0] = lead[:, :2].T
    q_l, _, turn_l = arc_h(q_l0, frame(psi0), vw_l, s.reshape(-1))
    psi_l = psi0 + turn_l
    a = frame(psi_l + const(th[:, 0], n_steps * n, p))[0]
    track, _ = desired_track(q_l[None], frame(psi_l)[0][None], a[None], const(th[:, 1], n_steps * n, p),
                             vw_l[0], vw_l[1], rows(tau), rows(limits)[:, EPS])  # fmt: skip
    q_de = track.q_de[0].reshape(2, 1 + p, n_steps, n)
    dq_de = track.dq_de[0].reshape(2, 1 + p, n_steps, n)
    lim = limits_of(limits)
    obs = obstacle_columns(obstacles, active, count, field, p)
    q = np.zeros((2, 1 + p, n))
    q[:, 0] = poses[:, :2].T
    psi = const(poses[:, 2], n, p)
    for k in range(n_steps):
        q, _, turn, _ = follower_step(q, frame(psi), q_de[:, :, k], dq_de[:, :, k], lim, obs, field, float(dts[k]))
        psi = psi + turn
    return np.stack([q[0, 0], q[1, 0], psi[0]], axis=1)


def arc_step(poses: Array, inputs: Array, dt: float) -> Array:
    """`plant.Unicycle.step` in values: each pose moved on the arc of its held (v, ω) for dt."""
    n = poses.shape[0]
    psi = const(poses[:, 2], n, 0)
    q = poses[:, :2].T[:, None, :].copy()
    q1, _, turn = arc_h(q, frame(psi), inputs.T[:, None, :].copy(), dt)
    return np.stack([q1[0, 0], q1[1, 0], (psi + turn)[0]], axis=1)


def _neighbour_offsets(poses, others, nbr, count, k: int):
    """Each row's k-th heard neighbour: (on (K,) bool: it exists and is not on top of the row's robot, dx, dy (K,)
    from the neighbour to the robot [m], dist (K,) [m])."""
    on = k < count
    j = np.where(on, nbr[:, k], 0)
    dx = poses[:, 0] - others[j, 0]
    dy = poses[:, 1] - others[j, 1]
    dist = np.sqrt(dx * dx + dy * dy)
    return on & (dist >= _SAFETY_TINY), dx, dy, dist


def _safety_steer(poses, u, lim, others, nbr, count, distance: float, gain: float, fence):
    """`safety._steer_one` for all rows: (v, ω, moved)."""
    from formation_mpc.safety import STEER_DISTANCE, STEER_PASSES, STEER_SIDE

    v = u[:, 0]
    w = u[:, 1]
    eps = lim[:, 0]
    c = np.cos(poses[:, 2])
    s = np.sin(poses[:, 2])
    u0x = ux = v * c - eps * w * s  # the command's ε-point velocity, kept for the obstacle rule below
    u0y = uy = v * s + eps * w * c
    keep = STEER_DISTANCE * distance
    cut = keep + 2.0 * np.sqrt(ux * ux + uy * uy) / gain
    moved = np.zeros(v.shape, dtype=bool)
    for _ in range(STEER_PASSES):
        for k in range(int(count.max(initial=0))):
            on, ex, ey, dist = _neighbour_offsets(poses, others, nbr, count, k)
            on &= dist < cut
            with np.errstate(invalid="ignore", divide="ignore"):
                ex = ex / dist
                ey = ey / dist
                short = -0.5 * gain * (dist - keep) - (ex * ux + ey * uy)
            push = on & (short > 0.0)
            ux = np.where(push, ux + short * (ex - STEER_SIDE * ey), ux)
            uy = np.where(push, uy + short * (ey + STEER_SIDE * ex), uy)
            moved |= push
    px = poses[:, 0] + eps * c
    py = poses[:, 1] + eps * s
    for o in range(fence.shape[0]):
        if fence[o, 3] > 0.0:
            nx = px - fence[o, 0]
            ny = py - fence[o, 1]
            dist = np.sqrt(nx * nx + ny * ny)
            on = moved & (dist >= _SAFETY_TINY) & (dist - fence[o, 2] < fence[o, 3])
            with np.errstate(invalid="ignore", divide="ignore"):
                nx = nx / dist
                ny = ny / dist
        else:
            nx = np.full(v.shape, fence[o, 0])
            ny = np.full(v.shape, fence[o, 1])
            on = moved & (nx * px + ny * py - fence[o, 2] < -fence[o, 3])
        with np.errstate(invalid="ignore"):
            short = np.minimum(nx * u0x + ny * u0y, 0.0) - (nx * ux + ny * uy)
        push = on & (short > 0.0)
        ux = np.where(push, ux + short * nx, ux)
        uy = np.where(push, uy + short * ny, uy)
    with np.errstate(invalid="ignore", divide="ignore"):
        v1 = c * ux + s * uy
        w1 = (c * uy - s * ux) / eps
        av = np.abs(v1)
        aw = np.abs(w1)
        scale = np.ones(v.shape)
        scale = np.where(av > lim[:, 2], np.minimum(scale, lim[:, 2] / av), scale)
        scale = np.where(aw > lim[:, 3], np.minimum(scale, lim[:, 3] / aw), scale)
        wheel = av + lim[:, 5] * aw
        scale = np.where(wheel > lim[:, 4], np.minimum(scale, lim[:, 4] / wheel), scale)
    return np.where(moved, v1 * scale, v), np.where(moved, w1 * scale, w), moved


def safety_filter(poses, u, lim, others, nbr, count, distance: float, gain: float, dt: float, steer: bool,
                  fence) -> Array:  # fmt: skip
    """`safety._filter_batch` for all rows: the command steered (if `steer`), then v limited by each heard
    neighbour's barrier; lim (K, 6) rows of `follower.limits_array`; nbr (K, J) ids into others (M, 2), the first
    count[k] of row k; fence (F, 4) `safety.fence`."""
    if steer:
        v, w, _ = _safety_steer(poses, u, lim, others, nbr, count, distance, gain, fence)
        v = v.copy()
    else:
        v = u[:, 0].copy()
        w = u[:, 1]
    half = 0.5 * w * dt
    with np.errstate(invalid="ignore", divide="ignore"):
        sinc = np.where(np.abs(half) < 1e-4, 1.0 - half * half / 6.0, np.sin(half) / half)
    hx = np.cos(poses[:, 2] + half) * sinc
    hy = np.sin(poses[:, 2] + half) * sinc
    lo = np.full(v.shape, -np.inf)
    hi = np.full(v.shape, np.inf)
    for k in range(int(count.max(initial=0))):
        on, dx, dy, dist = _neighbour_offsets(poses, others, nbr, count, k)
        with np.errstate(invalid="ignore", divide="ignore"):
            a = (dx * hx + dy * hy) / dist
            b = -0.5 * gain * (dist - distance)
            lo = np.where(on & (a > _SAFETY_TINY), np.maximum(lo, b / a), lo)
            hi = np.where(on & (a < -_SAFETY_TINY), np.minimum(hi, b / a), hi)
    out = (v < lo) | (v > hi)
    if out.any():
        cap = np.minimum(lim[:, 2], lim[:, 4] - lim[:, 5] * np.abs(w))
        v = np.where(out, np.clip(np.minimum(np.maximum(v, lo), hi), -cap, cap), v)
    return np.stack([v, w], axis=1)


_SAFETY_TINY = 1e-12  # safety._TINY

__all__ = ["arc_step", "closed_loop_run", "closed_loop_step", "rollout_batch", "safety_filter"]
