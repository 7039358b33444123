"""The unicycle: q̇ = v h(ψ), ψ̇ = ω (eq. 2 for the leader, the same model for every follower).

`arc` moves a pose exactly along the arc of constant (v, ω) for a time s. It is the leader's
closed-form motion and the plant's exact zero-order-hold step, written once in dual arithmetic so
that rollouts can differentiate through it. It is smooth through ω → 0 (see `dual.arc_terms`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc import dual as d
from formation_mpc.jit import kernel, kernel_array


@d.helper
def arc(qx, qy, psi, v, omega, s):
    """Pose after moving for s [s] at constant (v [m/s], ω [rad/s]) from (qx, qy, ψ): three duals.

    q(s) = q + v s [sinc(ω s) h(ψ) + ((1 − cos ω s)/(ω s)) J h(ψ)],  ψ(s) = ψ + ω s.
    All arguments are duals except s (a float).
    """
    turn = d.scale(omega, s)
    S, C = d.arc_terms(turn)
    c = d.cos(psi)
    sn = d.sin(psi)
    ds = d.scale(v, s)
    qx1 = d.add(qx, d.mul(ds, d.sub(d.mul(S, c), d.mul(C, sn))))
    qy1 = d.add(qy, d.mul(ds, d.add(d.mul(S, sn), d.mul(C, c))))
    return qx1, qy1, d.add(psi, turn)


@d.helper
def arc_h(qx, qy, c, sn, v, omega, s):
    """`arc` with the heading given and returned as (cos ψ, sin ψ): (qx, qy, cos ψ(s), sin ψ(s), ω s), duals.

    No trigonometry of ψ: the new heading is the old one rotated by the turn ω s, whose sine and cosine the arc
    coefficients need anyway.
    """
    turn = d.scale(omega, s)
    S, C, st, ct = d.arc_terms_trig(turn)
    ds = d.scale(v, s)
    qx1 = d.add(qx, d.mul(ds, d.sub(d.mul(S, c), d.mul(C, sn))))
    qy1 = d.add(qy, d.mul(ds, d.add(d.mul(S, sn), d.mul(C, c))))
    c1, s1 = d.rotate(c, sn, ct, st)
    return qx1, qy1, c1, s1, turn


@kernel
def _arc_values(poses, inputs, s, out):
    # poses (N, 3), inputs (N, 2) [v, ω], s (N,), out (N, 3): the one exact-arc kernel (step_exact, arc_step)
    for k in range(poses.shape[0]):
        qx, qy, psi = arc(
            d.const(poses[k, 0]),
            d.const(poses[k, 1]),
            d.const(poses[k, 2]),
            d.const(inputs[k, 0]),
            d.const(inputs[k, 1]),
            s[k],
        )
        out[k, 0] = qx[0]
        out[k, 1] = qy[0]
        out[k, 2] = psi[0]


def arc_step(poses: ArrayLike, inputs: ArrayLike, dt: float) -> NDArray[np.float64]:
    """Poses (N, 3) after dt [s] on the exact arcs of the inputs (N, 2) [v m/s, ω rad/s] held over it."""
    p = kernel_array(poses)
    out = np.empty_like(p)
    _arc_values(p, kernel_array(inputs), np.full(p.shape[0], float(dt)), out)
    return out


def step_exact(poses: ArrayLike, v: ArrayLike, omega: ArrayLike, dt: ArrayLike) -> NDArray[np.float64]:
    """Poses after dt at constant inputs, exactly; poses (..., 3) [m, m, rad], v, ω, dt broadcast to (...)."""
    poses = np.asarray(poses, dtype=float)
    lead = poses.shape[:-1]
    flat = poses.reshape(-1, 3)
    n = flat.shape[0]
    vv = np.broadcast_to(np.asarray(v, dtype=float), lead).reshape(n)
    ww = np.broadcast_to(np.asarray(omega, dtype=float), lead).reshape(n)
    ss = np.broadcast_to(np.asarray(dt, dtype=float), lead).reshape(n)
    out = np.empty((n, 3))
    _arc_values(kernel_array(flat), np.stack([vv, ww], axis=1), kernel_array(ss), out)
    return out.reshape(poses.shape)


def rhs(poses: ArrayLike, v: ArrayLike, omega: ArrayLike) -> NDArray[np.float64]:
    """Time derivative of poses (..., 3) under inputs (...): [v cos ψ, v sin ψ, ω]."""
    poses = np.asarray(poses, dtype=float)
    v = np.asarray(v, dtype=float)
    return np.stack([v * np.cos(poses[..., 2]), v * np.sin(poses[..., 2]), np.broadcast_to(omega, v.shape)], axis=-1)
