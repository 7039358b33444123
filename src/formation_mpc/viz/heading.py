"""Figures of Sec. II: the heading analysis of Theorem II.3 (the paper's Fig. 2) and one follower's tracking."""

from __future__ import annotations

import math

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from formation_mpc.analysis import HeadingAnalysis, Tracking, lyapunov, lyapunov_rate


def plot_lyapunov(ax: Axes, result: HeadingAnalysis, n_grid: int = 1001) -> None:
    """Draw V and V̇ over e ∈ [−π, π] on ax, the set V̇ ≤ 0 shaded and e* marked."""
    e = np.linspace(-math.pi, math.pi, n_grid)
    lo, hi = result.vdot_nonpositive_interval
    ax.axvspan(lo, hi, color="tab:green", alpha=0.15, label=f"V̇ ≤ 0: [{lo:.3f}, {hi:.3f}]")
    ax.plot(e, lyapunov(e), "-", color="tab:blue", label="V = 1 − cos e")
    ax.plot(e, lyapunov_rate(e, result.v_fd, result.eps, result.omega_fd), ":", color="tab:red", label="V̇")
    ax.axhline(0.0, color="0.6", linewidth=0.8)
    ax.axvline(result.unstable_equilibrium, color="k", linestyle="--", linewidth=0.8, label="e*")
    ax.set_xlabel("heading error e = ψ_f − ψ_fd [rad]")
    ax.set_ylabel("V [-], V̇ [1/s]")
    ax.set_title(f"V and V̇: v_fd={result.v_fd:g} m/s, ε={result.eps:g} m, ω_fd={result.omega_fd:g} rad/s")
    ax.set_xlim(-math.pi, math.pi)
    ax.legend(loc="best", fontsize="small")


def plot_convergence(ax: Axes, result: HeadingAnalysis) -> None:
    """Draw the convergence time vs e_0 on ax; starts that never converge (e_0 = e*) are left out, e* marked."""
    ok = np.isfinite(result.convergence_time_s)
    ax.plot(result.e0[ok], result.convergence_time_s[ok], ".-", color="tab:purple", markersize=3, label="t_conv")
    ax.axvline(result.unstable_equilibrium, color="k", linestyle="--", linewidth=0.8, label="e*")
    ax.set_xlabel("initial heading error e_0 [rad]")
    ax.set_ylabel(f"time to V ≤ {result.fraction:g}·V(e_0) [s]")
    ax.set_title(f"convergence time: v_fd={result.v_fd:g} m/s, ε={result.eps:g} m, ω_fd={result.omega_fd:g} rad/s")
    ax.set_xlim(-math.pi, math.pi)
    ax.legend(loc="best", fontsize="small")


def lyapunov_figure(result: HeadingAnalysis) -> Figure:
    """One panel: `plot_lyapunov` (the paper's Fig. 2, left)."""
    fig = Figure(figsize=(6.0, 4.0), layout="constrained")
    plot_lyapunov(fig.subplots(), result)
    return fig


def convergence_figure(result: HeadingAnalysis) -> Figure:
    """One panel: `plot_convergence` (the paper's Fig. 2, right)."""
    fig = Figure(figsize=(6.0, 4.0), layout="constrained")
    plot_convergence(fig.subplots(), result)
    return fig


def heading_figure(result: HeadingAnalysis) -> Figure:
    """Two panels side by side: (a) `plot_lyapunov`, (b) `plot_convergence`."""
    fig = Figure(figsize=(12.0, 4.2), layout="constrained")
    ax_v, ax_t = fig.subplots(1, 2)
    plot_lyapunov(ax_v, result)
    plot_convergence(ax_t, result)
    return fig


def tracking_figure(run: Tracking, agent: int = 0) -> Figure:
    """Two panels for one follower: (a) paths of the leader, the desired point and the follower (x–y, equal
    axes); (b) position error ‖q_f − q_fd‖, ε-point error ‖q_fdε − q_fε‖ and the bound 2ε|sin(e/2)| vs time."""
    fig = Figure(figsize=(10.0, 4.2), layout="constrained")
    ax_xy, ax_e = fig.subplots(1, 2)
    ax_xy.plot(run.leader[:, 0], run.leader[:, 1], "-", color="0.5", label="leader")
    ax_xy.plot(run.poses[:, agent, 0], run.poses[:, agent, 1], "-", color="tab:blue", label="follower q_f")
    ax_xy.plot(run.q_fd[:, agent, 0], run.q_fd[:, agent, 1], "--", color="tab:green", label="desired point q_fd")
    ax_xy.plot(*run.poses[0, agent, :2], "o", color="tab:blue", label="follower start")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.set_xlabel("x [m]")
    ax_xy.set_ylabel("y [m]")
    ax_xy.set_title("(a) paths (world frame)")
    ax_xy.legend(loc="best", fontsize="small")
    pos = np.linalg.norm(run.position_error[:, agent], axis=-1)
    eps_err = np.linalg.norm(run.eps_point_error[:, agent], axis=-1)
    bound = 2.0 * run.eps[agent] * np.abs(np.sin(run.heading_error[:, agent] / 2.0))
    ax_e.semilogy(run.t, np.maximum(pos, 1e-16), "-", color="tab:blue", label="‖q_f − q_fd‖")
    ax_e.semilogy(run.t, np.maximum(eps_err, 1e-16), "-", color="tab:orange", label="‖q_fdε − q_fε‖")
    ax_e.semilogy(run.t, np.maximum(bound, 1e-16), ":", color="k", label="2ε|sin(e/2)| (the error once ε-tracked)")
    ax_e.set_xlabel("t [s]")
    ax_e.set_ylabel("error [m]")
    ax_e.set_title("(b) tracking error")
    ax_e.legend(loc="best", fontsize="small")
    return fig
