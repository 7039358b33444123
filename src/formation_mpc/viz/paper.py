"""Figures of Sec. IV: the environment, snapshots and bar chart of the paper's Fig. 4, and a Fig. 3-style picture.

Every `draw_*` function draws on an Axes; every `*_figure` function returns a `matplotlib.figure.Figure` built
without pyplot. Runs are the arrays of `run.npz` (names and shapes in `formation_mpc.sim.RunResult`), world
frame, metres and radians.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon
from numpy.typing import NDArray

from formation_mpc.errors import RunFileError, UsageError
from formation_mpc.metrics import formation_error

Arrays = Mapping[str, NDArray[Any]]
ArrayLike3 = Sequence[float] | NDArray[np.float64]

#: The arrays of run.npz the figures use.
REQUIRED_ARRAYS = ("time", "poses", "desired", "cycle_time", "leader", "tau", "obstacles", "waypoints")
#: Length of an agent's triangle from tip to base [m] (about a third of the paper scenarios' 0.5 m spacing).
AGENT_SIZE = 0.25


def read_run(run_dir: str | Path) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """(arrays of run.npz, metadata of run.json) of a run directory, checked for the arrays the figures use.

    Raises ValueError with a one-line message when the directory, a file or an array is missing or unreadable.
    """
    import zipfile

    from formation_mpc.io import check_run, load_run

    path = Path(run_dir)
    hint = "(make one with `formation-mpc run SCENARIO --out DIR`)"
    if not path.is_dir():
        raise RunFileError(f"run directory {str(path)!r} does not exist {hint}")
    for name in ("run.npz", "run.json"):
        if not (path / name).is_file():
            raise RunFileError(f"{str(path)!r} is not a run directory: no {name} {hint}")
    try:
        arrays, meta = load_run(path)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, RecursionError) as err:
        raise RunFileError(f"cannot read the run in {str(path)!r}: {str(err)[:200]} {hint}") from None
    check_run(arrays, meta, repr(str(path)), REQUIRED_ARRAYS)
    return arrays, meta


def waypoint_radius(meta: Mapping[str, Any], default: float = 1.0) -> float:
    """The waypoint arrival radius [m] of a run's metadata (run.json), else default."""
    try:
        return float(meta["scenario"]["waypoints"]["radius"])
    except (KeyError, TypeError, ValueError):
        return default


def leader_path(arrays: Arrays) -> NDArray[np.float64]:
    """The leader's path: per MPC cycle the mean over agents of the executed leader-pose estimate, (C, 2) [m]."""
    leader = np.asarray(arrays["leader"], dtype=float)
    if leader.shape[0] == 0:
        return np.zeros((0, 2))
    return leader[:, :, :2].mean(axis=1)


def time_index(arrays: Arrays, t: float) -> int:
    """The logged time index closest to t [s]."""
    return int(np.argmin(np.abs(np.asarray(arrays["time"], dtype=float) - t)))


def triangle(pose: ArrayLike3, size: float = AGENT_SIZE) -> NDArray[np.float64]:
    """The corners (3, 2) [m] of an isosceles triangle centred on pose (x, y, ψ), tip along the heading ψ."""
    x, y, psi = (float(v) for v in pose)
    local = np.array([[2.0 / 3.0, 0.0], [-1.0 / 3.0, 0.35], [-1.0 / 3.0, -0.35]]) * size
    c, s = math.cos(psi), math.sin(psi)
    return local @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def draw_obstacles(ax: Axes, obstacles: NDArray[np.float64]) -> list[Circle]:
    """Draw obstacles (M, 3) [x, y, radius] as filled grey circles; returns the patches (one per obstacle)."""
    patches = []
    for i, (x, y, r) in enumerate(np.asarray(obstacles, dtype=float).reshape(-1, 3)):
        c = Circle((x, y), r, facecolor="0.35", edgecolor="0.1", linewidth=0.8, label="obstacle" if i == 0 else None)
        c.set_gid("obstacle")
        ax.add_patch(c)
        patches.append(c)
    return patches


def draw_waypoints(ax: Axes, waypoints: NDArray[np.float64], radius: float) -> list[Circle]:
    """Draw waypoints (W, 2) [m] as dotted circles of the arrival radius [m]; returns the patches."""
    patches = []
    for i, (x, y) in enumerate(np.asarray(waypoints, dtype=float).reshape(-1, 2)):
        c = Circle((x, y), radius, fill=False, linestyle=":", linewidth=1.2, edgecolor="tab:green",
                   label="waypoint" if i == 0 else None)  # fmt: skip
        c.set_gid("waypoint")
        ax.add_patch(c)
        patches.append(c)
    return patches


def draw_agents(
    ax: Axes, poses: NDArray[np.float64], size: float = AGENT_SIZE, color: str = "tab:blue"
) -> list[Polygon]:
    """Draw agents at poses (N, 3) [x, y, ψ] as triangles pointing along ψ; returns the patches (one per agent)."""
    patches = []
    for i, pose in enumerate(np.asarray(poses, dtype=float).reshape(-1, 3)):
        p = Polygon(triangle(pose, size), closed=True, facecolor=color, edgecolor="k", linewidth=0.6,
                    label="agent" if i == 0 else None)  # fmt: skip
        p.set_gid("agent")
        ax.add_patch(p)
        patches.append(p)
    return patches


def _world_axes(ax: Axes, arrays: Arrays, radius: float) -> None:
    """Equal axes framing the obstacles, waypoints and the agents' whole paths."""
    pts = [np.asarray(arrays["poses"], dtype=float)[:, :, :2].reshape(-1, 2)]
    obs = np.asarray(arrays["obstacles"], dtype=float).reshape(-1, 3)
    wps = np.asarray(arrays["waypoints"], dtype=float).reshape(-1, 2)
    if obs.size:
        pts += [obs[:, :2] - obs[:, 2:3], obs[:, :2] + obs[:, 2:3]]
    if wps.size:
        pts += [wps - radius, wps + radius]
    allp = np.concatenate(pts)
    lo, hi = allp.min(axis=0) - 0.5, allp.max(axis=0) + 0.5
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def plot_environment(ax: Axes, arrays: Arrays, radius: float) -> None:
    """Draw the environment (Fig. 4, left): obstacles, waypoints, nominal start positions, the leader's path."""
    draw_obstacles(ax, arrays["obstacles"])
    draw_waypoints(ax, arrays["waypoints"], radius)
    nominal = np.asarray(arrays["desired"], dtype=float)[0]
    ax.plot(nominal[:, 0], nominal[:, 1], "o", color="tab:blue", markersize=4, label="nominal positions", zorder=3)
    path = leader_path(arrays)
    ax.plot(path[:, 0], path[:, 1], "-", color="tab:red", linewidth=1.5, label="leader path")
    _world_axes(ax, arrays, radius)
    ax.set_title("environment")
    ax.legend(loc="best", fontsize="small")


def plot_snapshot(ax: Axes, arrays: Arrays, t: float, radius: float, size: float = AGENT_SIZE) -> int:
    """Draw the team at the logged time closest to t [s] (Fig. 4, middle): agents as triangles, obstacles,
    waypoints and the leader's path up to then; returns that time index."""
    k = time_index(arrays, t)
    tk = float(np.asarray(arrays["time"])[k])
    draw_obstacles(ax, arrays["obstacles"])
    draw_waypoints(ax, arrays["waypoints"], radius)
    path = leader_path(arrays)[np.asarray(arrays["cycle_time"], dtype=float) <= tk + 1e-9]
    ax.plot(path[:, 0], path[:, 1], "-", color="tab:red", linewidth=1.5, label="leader path")
    draw_agents(ax, np.asarray(arrays["poses"], dtype=float)[k], size)
    _world_axes(ax, arrays, radius)
    ax.set_title(f"t = {tk:.1f} s")
    ax.legend(loc="best", fontsize="small")
    return k


def plot_distance_bars(ax: Axes, trials: Sequence[tuple[str, float, float]]) -> None:
    """Draw the bar chart of Fig. 4, right: per trial (label, max distance [m], mean distance [m]) one group of
    two bars, max and mean."""
    x = np.arange(len(trials), dtype=float)
    w = 0.38
    ax.bar(x - w / 2, [t[1] for t in trials], w, color="tab:orange", label="max distance")
    ax.bar(x + w / 2, [t[2] for t in trials], w, color="tab:blue", label="mean distance")
    ax.set_xticks(x, [t[0] for t in trials])
    ax.set_ylabel("formation distance (Sec. IV-A) [m]")
    ax.set_title("formation error")
    ax.legend(loc="best", fontsize="small")


def plot_fit(ax: Axes, arrays: Arrays, k: int, radius: float = 0.1) -> None:
    """Draw the Fig. 3 picture at logged time index k: actual positions (circles, solid edge), commanded desired
    points (dotted circles) and the robust similarity fit of Sec. IV-A (filled circles), radius [m]."""
    pos = np.asarray(arrays["poses"], dtype=float)[k, :, :2]
    desired = np.asarray(arrays["desired"], dtype=float)[k]
    tau = np.asarray(arrays["tau"], dtype=float)
    fit = formation_error(pos[None], tau).fit_at(0)
    fitted = fit.fitted(tau)
    for i in range(pos.shape[0]):
        ax.add_patch(Circle(tuple(fitted[i]), radius, facecolor="tab:green", edgecolor="none", alpha=0.7,
                            label="fitted formation (Sec. IV-A)" if i == 0 else None, gid="fitted"))  # fmt: skip
        ax.add_patch(Circle(tuple(desired[i]), radius, fill=False, linestyle=":", edgecolor="tab:red",
                            linewidth=1.2, label="commanded desired" if i == 0 else None, gid="desired"))  # fmt: skip
        ax.add_patch(Circle(tuple(pos[i]), radius, fill=False, linestyle="-", edgecolor="k", linewidth=1.2,
                            label="actual" if i == 0 else None, gid="actual"))  # fmt: skip
    allp = np.concatenate([pos, desired, fitted])
    lo, hi = allp.min(axis=0) - 3 * radius, allp.max(axis=0) + 3 * radius
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    naive = float(np.linalg.norm(pos - desired, axis=-1).max())
    ax.set_title(f"t = {float(np.asarray(arrays['time'])[k]):.1f} s: max distance to commanded {naive:.3f} m, "
                 f"to fit {float(fit.distance.max()):.3f} m")  # fmt: skip
    ax.legend(loc="best", fontsize="small")


def environment_figure(arrays: Arrays, radius: float) -> Figure:
    """One panel: `plot_environment`."""
    fig = Figure(figsize=(8.0, 4.0), layout="constrained")
    plot_environment(fig.subplots(), arrays, radius)
    return fig


def snapshot_figure(arrays: Arrays, t: float, radius: float, size: float = AGENT_SIZE) -> Figure:
    """One panel: `plot_snapshot` at time t [s]."""
    fig = Figure(figsize=(8.0, 4.0), layout="constrained")
    plot_snapshot(fig.subplots(), arrays, t, radius, size)
    return fig


def bars_figure(trials: Sequence[tuple[str, float, float]]) -> Figure:
    """One panel: `plot_distance_bars` for (label, max distance, mean distance) per trial."""
    fig = Figure(figsize=(4.5, 4.0), layout="constrained")
    plot_distance_bars(fig.subplots(), trials)
    return fig


def fit_figure(arrays: Arrays, k: int, radius: float = 0.1) -> Figure:
    """One panel: `plot_fit` at logged time index k."""
    fig = Figure(figsize=(7.0, 4.5), layout="constrained")
    plot_fit(fig.subplots(), arrays, k, radius)
    return fig


def fig4_row_figure(
    arrays: Arrays, radius: float, snapshot_times: Sequence[float], trials: Sequence[tuple[str, float, float]]
) -> Figure:
    """The paper's Fig. 4 row: environment, one snapshot per time in snapshot_times [s], the bar chart."""
    n = 2 + len(snapshot_times)
    fig = Figure(figsize=(4.5 * n, 4.0), layout="constrained")
    axes = fig.subplots(1, n)
    plot_environment(axes[0], arrays, radius)
    for ax, t in zip(axes[1:-1], snapshot_times, strict=True):
        plot_snapshot(ax, arrays, t, radius)
    plot_distance_bars(axes[-1], trials)
    return fig


def snapshot_times(arrays: Arrays, fractions: Sequence[float] = (1.0 / 3.0, 2.0 / 3.0)) -> list[float]:
    """Times [s] at the given fractions of a run's logged span."""
    t = np.asarray(arrays["time"], dtype=float)
    return [float(t[0] + f * (t[-1] - t[0])) for f in fractions]


def largest_naive_error_index(arrays: Arrays) -> int:
    """The logged time index where the largest distance of an agent to its commanded desired point occurs."""
    pos = np.asarray(arrays["poses"], dtype=float)[:, :, :2]
    d = np.linalg.norm(pos - np.asarray(arrays["desired"], dtype=float), axis=-1)
    return int(np.argmax(d.max(axis=1)))


def plot_run(run_dir: str | Path, out_dir: str | Path | None = None, fmt: str = "png", dpi: int = 150) -> list[Path]:
    """Redraw a run's figures from its files into out_dir (default RUN_DIR/figures): environment, snapshot_1,
    snapshot_2 (at 1/3 and 2/3 of the run), fit (Fig. 3 style, at the largest distance to a commanded point),
    as fmt (png, pdf or svg) at dpi; returns the paths written. Raises ValueError for a missing or malformed
    run or an unknown format."""
    from formation_mpc.inputs import check_output_dir
    from formation_mpc.viz import FORMATS, save_figure

    if fmt not in FORMATS:
        raise UsageError(f"figure format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    arrays, meta = read_run(run_dir)
    if len({tuple(p) for p in np.asarray(arrays["tau"]).tolist()}) < 2:
        raise RunFileError(f"{str(run_dir)!r}: the fit figure needs at least 2 agents with distinct offsets (tau)")
    out = Path(out_dir) if out_dir is not None else Path(run_dir) / "figures"
    check_output_dir(out)
    r = waypoint_radius(meta)
    files = [save_figure(environment_figure(arrays, r), out / f"environment.{fmt}", dpi)]
    for i, t in enumerate(snapshot_times(arrays), start=1):
        files.append(save_figure(snapshot_figure(arrays, t, r), out / f"snapshot_{i}.{fmt}", dpi))
    files.append(save_figure(fit_figure(arrays, largest_naive_error_index(arrays)), out / f"fit.{fmt}", dpi))
    return files
