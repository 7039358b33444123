"""Figures of Sec. II: the heading analysis of Theorem II.3 (the paper's Fig. 2) and one follower's tracking."""

from __future__ import annotations

import math

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from formation_mpc.analysis import HeadingAnalysis, Tracking, lyapunov, lyapunov_rate

#: The lower end of the region V̇ ≤ 0 the paper states for v_fd = 0.5, ε = 0.1, ω_fd = 5 (Sec. II, Fig. 2) [rad].
PAPER_LOWER_END = -1.79
#: The parameters (v_fd, ε, ω_fd) the paper's statement is for.
PAPER_CASE = (0.5, 0.1, 5.0)


def _legend_above(ax: Axes, ncol: int = 3) -> None:
    """A legend in a row above the axes, outside the data."""
    ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.02, 1.0, 0.2), mode="expand", ncol=ncol, fontsize="small",
              frameon=False, borderaxespad=0.0)  # fmt: skip


def _is_paper_case(result: HeadingAnalysis) -> bool:
    return all(math.isclose(a, b) for a, b in zip((result.v_fd, result.eps, result.omega_fd), PAPER_CASE, strict=True))


def plot_lyapunov(ax_v: Axes, ax_vdot: Axes, result: HeadingAnalysis, n_grid: int = 1001) -> None:
    """Draw V = 1 − cos e on ax_v and V̇ on ax_vdot over e ∈ [−π, π], each with the set V̇ ≤ 0 shaded and e*
    marked; for the paper's case (v_fd, ε, ω_fd) = (0.5, 0.1, 5) also the paper's stated end −1.79 and V̇ there."""
    e = np.linspace(-math.pi, math.pi, n_grid)
    lo, hi = result.vdot_nonpositive_interval
    vdot = lyapunov_rate(e, result.v_fd, result.eps, result.omega_fd)
    for ax in (ax_v, ax_vdot):
        span = f"V̇ ≤ 0 on [{lo:.3f}, {hi:.3f})"
        ax.axvspan(lo, hi, color="tab:green", alpha=0.15, label=span if ax is ax_v else None)
        ax.axvline(result.unstable_equilibrium, color="k", linestyle="--", linewidth=1.0,
                   label=f"e* = {result.unstable_equilibrium:.3f}" if ax is ax_v else None)  # fmt: skip
        ax.set_xlim(-math.pi, math.pi)
        ax.grid(True, color="0.9", linewidth=0.6)
    ax_v.plot(e, lyapunov(e), "-", color="tab:blue", linewidth=1.6, label="V = 1 − cos e")
    ax_vdot.plot(e, vdot, "-", color="tab:red", linewidth=1.6, label="V̇")
    ax_vdot.axhline(0.0, color="0.4", linewidth=0.8)
    if _is_paper_case(result):
        pe = PAPER_LOWER_END
        pv = float(lyapunov_rate(np.array([pe]), result.v_fd, result.eps, result.omega_fd)[0])
        for ax in (ax_v, ax_vdot):
            ax.axvline(pe, color="tab:purple", linestyle=":", linewidth=1.6,
                       label="the paper's stated end −1.79" if ax is ax_v else None)  # fmt: skip
        ax_vdot.plot([pe], [pv], "o", color="tab:purple", markersize=5, gid="paper-point")
        ax_vdot.annotate(f"V̇(−1.79) = {pv:+.2f} > 0", (pe, pv), xytext=(40, 12), textcoords="offset points",
                         fontsize="small", color="tab:purple",
                         arrowprops={"arrowstyle": "->", "color": "tab:purple", "linewidth": 0.8})  # fmt: skip
    ax_v.set_ylabel("V [-]")
    ax_vdot.set_ylabel("V̇ [1/s]")
    ax_vdot.set_xlabel("heading error e = ψ_f − ψ_fd [rad]")
    ax_v.tick_params(labelbottom=False)
    ax_v.set_title(f"v_fd = {result.v_fd:g} m/s, ε = {result.eps:g} m, ω_fd = {result.omega_fd:g} rad/s", pad=34)
    handles, labels = ax_v.get_legend_handles_labels()
    h2, l2 = ax_vdot.get_legend_handles_labels()
    ax_v.legend(handles + h2, labels + l2, loc="lower left", bbox_to_anchor=(0.0, 1.02, 1.0, 0.2), mode="expand",
                ncol=3, fontsize="small", frameon=False, borderaxespad=0.0)  # fmt: skip


def plot_convergence(ax: Axes, result: HeadingAnalysis) -> None:
    """Draw the convergence time vs e_0 on ax; starts that never converge (e_0 = e*) are left out, e* marked."""
    ok = np.isfinite(result.convergence_time_s)
    ax.plot(result.e0[ok], result.convergence_time_s[ok], ".-", color="tab:purple", markersize=3, label="t_conv")
    ax.axvline(result.unstable_equilibrium, color="k", linestyle="--", linewidth=1.0, label="e*")
    ax.set_xlabel("initial heading error e_0 [rad]")
    ax.set_ylabel(f"time to V ≤ {result.fraction:g}·V(e_0) [s]")
    ax.set_title(f"convergence time: v_fd = {result.v_fd:g} m/s, ε = {result.eps:g} m, ω_fd = {result.omega_fd:g} "
                 "rad/s", pad=28)  # fmt: skip
    ax.set_xlim(-math.pi, math.pi)
    ax.grid(True, color="0.9", linewidth=0.6)
    _legend_above(ax, ncol=2)


def lyapunov_figure(result: HeadingAnalysis) -> Figure:
    """Two stacked panels sharing e: V and V̇ (`plot_lyapunov`; the paper's Fig. 2, left)."""
    fig = Figure(figsize=(7.0, 5.2), layout="constrained")
    ax_v, ax_vdot = fig.subplots(2, 1, sharex=True)
    plot_lyapunov(ax_v, ax_vdot, result)
    return fig


def convergence_figure(result: HeadingAnalysis) -> Figure:
    """One panel: `plot_convergence` (the paper's Fig. 2, right)."""
    fig = Figure(figsize=(6.0, 4.0), layout="constrained")
    plot_convergence(fig.subplots(), result)
    return fig


def heading_figure(result: HeadingAnalysis) -> Figure:
    """(a) V and V̇ stacked (`plot_lyapunov`), (b) the convergence time (`plot_convergence`) beside them."""
    fig = Figure(figsize=(13.0, 5.2), layout="constrained")
    sub = np.asarray(fig.subfigures(1, 2, width_ratios=[1.15, 1.0])).ravel()
    left, right = sub[0], sub[1]
    ax_v, ax_vdot = left.subplots(2, 1, sharex=True)
    plot_lyapunov(ax_v, ax_vdot, result)
    plot_convergence(right.subplots(), result)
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
