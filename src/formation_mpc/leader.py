"""The virtual leader on its arc (eqs. 2–3) and the desired follower motion (Lemma II.1, eqs. 4–5).

The leader executes constant (v_l, ω_l) for one execution period, so its pose is the closed-form
arc of `unicycle.arc`. A desired point q_fd = R(ψ_l + Ψ) γ τ + q_l is fixed in the leader frame, so it
moves with the rigid-body velocity q̇_fd = v_l h(ψ_l) + ω_l J (q_fd − q_l): it circles the arc centre at
the leader's rate, ω_fd = ω_l, with speed v_fd = ‖q̇_fd‖ and heading h(ψ_fd) = q̇_fd / v_fd. This form is
smooth in ω_l through 0, which the horizon gradients need; `desired_motion_case_split` is the paper's
eq. (5) kept as the reference it is tested against.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc import dual as d
from formation_mpc.geometry import J, h, rot
from formation_mpc.jit import kernel

#: Regularization of v_fd = sqrt(‖q̇_fd‖² + δ²) [m/s] for a desired point at the arc centre.
V_FD_DELTA = 1e-9


@d.helper
def desired_motion(tau_x, tau_y, q_lx, q_ly, psi_l, Psi, gamma, v_l, omega_l):
    """Desired point and its motion, all duals: (q_fd_x, q_fd_y, h_fd_x, h_fd_y, v_fd).

    tau_x, tau_y: the agent's offset [m], leader frame (floats); the rest are duals:
    q_l [m] and ψ_l [rad] the leader pose (world), Ψ [rad], γ [-], v_l [m/s], ω_l [rad/s].
    ω_fd = ω_l and is not returned.
    """
    a = d.add(psi_l, Psi)
    return desired_motion_h(tau_x, tau_y, q_lx, q_ly, d.cos(psi_l), d.sin(psi_l), d.cos(a), d.sin(a), gamma, v_l,
                            omega_l)  # fmt: skip


@d.helper
def desired_motion_h(tau_x, tau_y, q_lx, q_ly, cl, sl, ca, sa, gamma, v_l, omega_l):
    """`desired_motion` from h(ψ_l) = (cl, sl) and h(ψ_l + Ψ) = (ca, sa) instead of the angles; duals."""
    gx = d.scale(gamma, tau_x)
    gy = d.scale(gamma, tau_y)
    rx = d.sub(d.mul(ca, gx), d.mul(sa, gy))  # r = R(ψ_l + Ψ) γ τ = q_fd − q_l
    ry = d.add(d.mul(sa, gx), d.mul(ca, gy))
    vx = d.sub(d.mul(v_l, cl), d.mul(omega_l, ry))  # v_l h(ψ_l) + ω_l J r
    vy = d.add(d.mul(v_l, sl), d.mul(omega_l, rx))
    v_fd = d.sqrt(d.addc(d.add(d.mul(vx, vx), d.mul(vy, vy)), V_FD_DELTA * V_FD_DELTA))
    return d.add(q_lx, rx), d.add(q_ly, ry), d.div(vx, v_fd), d.div(vy, v_fd), v_fd


def leader_pose(
    q_l0: ArrayLike, psi_l0: ArrayLike, v_l: ArrayLike, omega_l: ArrayLike, s: ArrayLike
) -> NDArray[np.float64]:
    """Leader pose (..., 3) [m, m, rad] a time s [s] after (q_l0, ψ_l0) on the arc (v_l, ω_l).

    Closed form in NumPy (independent of the numba kernel, which tests compare against it):
    q_l = q_l0 + v_l s [sinc(ω_l s) h(ψ_l0) + ((1 − cos ω_l s)/(ω_l s)) J h(ψ_l0)], using
    (1 − cos x)/x = (x/2) sinc²(x/2), exact at x = 0.
    """
    q_l0 = np.asarray(q_l0, dtype=float)
    psi_l0 = np.asarray(psi_l0, dtype=float)
    x = np.asarray(omega_l, dtype=float) * np.asarray(s, dtype=float)
    sinc = np.sinc(x / np.pi)
    versinc = 0.5 * x * np.sinc(x / (2.0 * np.pi)) ** 2
    hl = h(psi_l0)
    step = (np.asarray(v_l, dtype=float) * np.asarray(s, dtype=float))[..., None] * (
        sinc[..., None] * hl + versinc[..., None] * (hl @ J.T)
    )
    q = q_l0 + step
    return np.concatenate([q, (psi_l0 + x)[..., None]], axis=-1)


def desired_velocity(
    tau: ArrayLike,
    q_l: ArrayLike,
    psi_l: ArrayLike,
    Psi: ArrayLike,
    gamma: ArrayLike,
    v_l: ArrayLike,
    omega_l: ArrayLike,
) -> NDArray[np.float64]:
    """Rigid-body velocity q̇_fd = v_l h(ψ_l) + ω_l J (q_fd − q_l) [m/s], shape (..., 2)."""
    r = np.einsum(
        "...ij,...j->...i",
        rot(np.asarray(psi_l) + np.asarray(Psi)),
        np.asarray(gamma, dtype=float)[..., None] * np.asarray(tau, dtype=float),
    )
    return np.asarray(v_l, dtype=float)[..., None] * h(psi_l) + np.asarray(omega_l, dtype=float)[..., None] * (r @ J.T)


def desired_motion_case_split(
    q_fd: ArrayLike, q_l: ArrayLike, psi_l: float, v_l: float, omega_l: float
) -> tuple[float, float]:
    """The paper's eq. (5): (ψ_fd [rad], v_fd [m/s]) for one desired point q_fd (2,).

    ψ_fd = ψ_l, v_fd = v_l for ω_l = 0; else ψ_fd = −sign(ω_l) π/2 + φ_fd, v_fd = ρ_fd |ω_l|, with the arc
    centre c = (v_l/ω_l) J h(ψ_l) + q_l (eq. 3), ρ_fd = ‖c − q_fd‖ and φ_fd the bearing from q_fd to c.
    """
    if omega_l == 0.0:
        return float(psi_l), float(v_l)
    c = (v_l / omega_l) * (J @ h(psi_l)) + np.asarray(q_l, dtype=float)
    to_c = c - np.asarray(q_fd, dtype=float)
    phi_fd = float(np.arctan2(to_c[1], to_c[0]))
    return -np.sign(omega_l) * np.pi / 2.0 + phi_fd, float(np.hypot(*to_c) * abs(omega_l))


@kernel
def _desired_motion_batch(tau, q_l, psi_l, Psi, gamma, v_l, omega_l, q_fd, h_fd, v_fd):
    for i in range(tau.shape[0]):
        qx, qy, hx, hy, v = desired_motion(
            tau[i, 0],
            tau[i, 1],
            d.const(q_l[i, 0]),
            d.const(q_l[i, 1]),
            d.const(psi_l[i]),
            d.const(Psi[i]),
            d.const(gamma[i]),
            d.const(v_l[i]),
            d.const(omega_l[i]),
        )
        q_fd[i, 0] = qx[0]
        q_fd[i, 1] = qy[0]
        h_fd[i, 0] = hx[0]
        h_fd[i, 1] = hy[0]
        v_fd[i] = v[0]


def desired_motion_batch(
    tau: ArrayLike,
    q_l: ArrayLike,
    psi_l: ArrayLike,
    Psi: ArrayLike,
    gamma: ArrayLike,
    v_l: ArrayLike,
    omega_l: ArrayLike,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Desired motion of N agents by the kernel `desired_motion`: (q_fd (N, 2) [m], h_fd (N, 2), v_fd (N,) [m/s]).

    tau (N, 2) [m] leader frame; q_l (2,) or (N, 2) [m] world; ψ_l, Ψ [rad], γ [-], v_l [m/s], ω_l [rad/s]
    scalars or (N,). ω_fd = ω_l. Values only (the kernel's derivative slots are dropped).
    """
    tau = np.ascontiguousarray(np.atleast_2d(np.asarray(tau, dtype=float)))
    n = tau.shape[0]

    def col(x: ArrayLike) -> NDArray[np.float64]:
        return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=float), (n,)))

    q_fd = np.empty((n, 2))
    h_fd = np.empty((n, 2))
    v_fd = np.empty(n)
    _desired_motion_batch(
        tau,
        np.ascontiguousarray(np.broadcast_to(np.asarray(q_l, dtype=float), (n, 2))),
        col(psi_l),
        col(Psi),
        col(gamma),
        col(v_l),
        col(omega_l),
        q_fd,
        h_fd,
        v_fd,
    )
    return q_fd, h_fd, v_fd
