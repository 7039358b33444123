"""Figures of Sec. IV: the environment, snapshots and bar chart of the paper's Fig. 4, and a Fig. 3-style picture.

Every `draw_*` function draws on an Axes; every `*_figure` function returns a `matplotlib.figure.Figure` built
without pyplot. Runs are the arrays of `run.npz` (names and shapes in `formation_mpc.RunResult`), world
frame, metres and radians.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PolyCollection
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

    from formation_mpc.io import check_run, is_run_dir, load_run

    path = Path(run_dir)
    hint = "(make one with `formation-mpc run SCENARIO --out DIR`)"
    if not path.is_dir():
        raise RunFileError(f"run directory {str(path)!r} does not exist {hint}")
    if not is_run_dir(path):
        name = "run.json" if (path / "run.npz").is_file() else "run.npz"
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


def comm_range(meta: Mapping[str, Any]) -> float | None:
    """The communication range [m] of a run's range graph (run.json), else None (no links drawn)."""
    graph = (meta.get("scenario") or {}).get("graph") or {}
    r = graph.get("range") if graph.get("kind", "range") == "range" else None
    return float(r) if isinstance(r, int | float) and r > 0 else None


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


#: Teams larger than this are drawn as small filled triangles in one collection, with the obstacles on top.
LARGE_TEAM = 50
#: Colours of the figures' elements (one place, so every figure agrees).
COLORS = {"agent": "tab:blue", "trail": "tab:blue", "desired": "tab:orange", "leader": "tab:red",
          "waypoint": "tab:green", "link": "0.55", "obstacle": "0.35"}  # fmt: skip


def is_large(arrays: Arrays) -> bool:
    """Whether the run's team is large (more than `LARGE_TEAM` agents)."""
    return int(np.asarray(arrays["poses"]).shape[1]) > LARGE_TEAM


def agent_size(arrays: Arrays) -> float:
    """The triangle length [m] for a run's agents: `AGENT_SIZE`, or for a large team 0.8 × the median distance
    between neighbouring nominal positions if that is smaller (so neighbours do not overlap)."""
    if not is_large(arrays):
        return AGENT_SIZE
    from scipy.spatial import cKDTree

    nominal = np.asarray(arrays["desired"], dtype=float)[0]
    d, _ = cKDTree(nominal).query(nominal, k=2)
    spacing = float(np.median(d[:, 1]))
    return min(AGENT_SIZE, 0.8 * spacing) if spacing > 0 else AGENT_SIZE


def legend_outside(ax: Axes, where: str = "right", ncol: int = 1) -> None:
    """A legend outside the data: to the right of the axes, or in a row above them (where="above")."""
    if where == "above":
        ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.02, 1.0, 0.2), mode="expand", ncol=ncol, fontsize="small",
                  frameon=False, borderaxespad=0.0)  # fmt: skip
    else:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", frameon=False, borderaxespad=0.0)


def draw_obstacles(ax: Axes, obstacles: NDArray[np.float64], on_top: bool = False) -> list[Circle]:
    """Draw obstacles (M, 3) [x, y, radius] as filled grey circles (above the agents if on_top, for dense
    teams); returns the patches (one per obstacle)."""
    patches = []
    for i, (x, y, r) in enumerate(np.asarray(obstacles, dtype=float).reshape(-1, 3)):
        c = Circle((x, y), r, facecolor=COLORS["obstacle"], edgecolor="k" if on_top else "0.1",
                   linewidth=1.2 if on_top else 0.8, label="obstacle" if i == 0 else None,
                   zorder=6 if on_top else 1.5, alpha=0.9 if on_top else 1.0)  # fmt: skip
        c.set_gid("obstacle")
        ax.add_patch(c)
        patches.append(c)
    return patches


def draw_waypoints(ax: Axes, waypoints: NDArray[np.float64], radius: float, active: int | None = None) -> list[Circle]:
    """Draw waypoints (W, 2) [m] as dotted circles of the arrival radius [m], the active one (index) solid and
    lightly filled; returns the patches (one per waypoint)."""
    patches = []
    for i, (x, y) in enumerate(np.asarray(waypoints, dtype=float).reshape(-1, 2)):
        if i == active:
            c = Circle((x, y), radius, facecolor=COLORS["waypoint"], alpha=0.25, edgecolor=COLORS["waypoint"],
                       linewidth=2.0, linestyle="-", label="active waypoint", zorder=1)  # fmt: skip
            c.set_gid("active-waypoint")
        else:
            c = Circle((x, y), radius, fill=False, linestyle=":", linewidth=1.2, edgecolor=COLORS["waypoint"],
                       label="waypoint" if i == (1 if active == 0 else 0) else None, zorder=1)  # fmt: skip
            c.set_gid("waypoint")
        ax.add_patch(c)
        patches.append(c)
    return patches


def draw_agents(
    ax: Axes, poses: NDArray[np.float64], size: float = AGENT_SIZE, color: str = COLORS["agent"]
) -> list[Polygon] | PolyCollection:
    """Draw agents at poses (N, 3) [x, y, ψ] as triangles pointing along ψ: one patch per agent (returned as a
    list), or for a large team one collection of filled triangles without edges (returned)."""
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    if poses.shape[0] > LARGE_TEAM:
        coll = PolyCollection([triangle(p, size) for p in poses], facecolors=color, edgecolors="none", zorder=5,
                              label="agent")  # fmt: skip
        coll.set_gid("agents")
        ax.add_collection(coll)
        return coll
    patches = []
    for i, pose in enumerate(poses):
        p = Polygon(triangle(pose, size), closed=True, facecolor=color, edgecolor="k", linewidth=0.6, zorder=5,
                    label="agent" if i == 0 else None)  # fmt: skip
        p.set_gid("agent")
        ax.add_patch(p)
        patches.append(p)
    return patches


def draw_trails(ax: Axes, poses: NDArray[np.float64], tail: int | None = None) -> LineCollection:
    """Draw each agent's path over the logged poses (T, N, 3) [m] as thin lines (the last `tail` samples if
    given); returns the collection (one line per agent)."""
    p = np.asarray(poses, dtype=float)[:, :, :2]
    if tail is not None:
        p = p[-tail:]
    coll = LineCollection(list(np.swapaxes(p, 0, 1)), colors=COLORS["trail"], linewidths=0.8, alpha=0.45, zorder=3,
                          label="agent path")  # fmt: skip
    coll.set_gid("trail")
    ax.add_collection(coll)
    return coll


def draw_desired(ax: Axes, desired: NDArray[np.float64], large: bool = False) -> Any:
    """Draw commanded desired points (N, 2) [m] as open circles (dots for a large team); returns the line."""
    d = np.asarray(desired, dtype=float).reshape(-1, 2)
    (line,) = ax.plot(d[:, 0], d[:, 1], "o", markersize=1.5 if large else 6, markerfacecolor="none",
                      markeredgecolor=COLORS["desired"], markeredgewidth=1.0, linestyle="none", zorder=4,
                      label="desired point", gid="desired")  # fmt: skip
    return line


def draw_links(ax: Axes, positions: NDArray[np.float64], comm_range: float | None) -> LineCollection:
    """Draw the communication links of the range graph (agents closer than comm_range [m]); returns them."""
    from formation_mpc.viz.animate import link_segments

    coll = LineCollection(list(link_segments(np.asarray(positions, dtype=float), comm_range)), colors=COLORS["link"],
                          linewidths=0.9, alpha=0.8, zorder=2, label="communication link")  # fmt: skip
    coll.set_gid("links")
    ax.add_collection(coll)
    return coll


def active_waypoint(arrays: Arrays, t: float) -> int | None:
    """The index of the waypoint the team was heading for at time t [s] (from the per-cycle waypoint_index)."""
    idx = arrays.get("waypoint_index")
    if idx is None or len(idx) == 0:
        return None
    c = int(np.searchsorted(np.asarray(arrays["cycle_time"], dtype=float), t + 1e-9, side="right"))
    return int(np.asarray(idx)[min(c, len(idx) - 1)])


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


def plot_environment(ax: Axes, arrays: Arrays, radius: float, legend: bool = True) -> None:
    """Draw the environment (Fig. 4, left): obstacles, waypoints, nominal start positions, the leader's path."""
    large = is_large(arrays)
    draw_obstacles(ax, arrays["obstacles"], on_top=large)
    draw_waypoints(ax, arrays["waypoints"], radius)
    nominal = np.asarray(arrays["desired"], dtype=float)[0]
    ax.plot(nominal[:, 0], nominal[:, 1], "o", color=COLORS["agent"], markersize=1.5 if large else 4,
            label="nominal positions", zorder=3)  # fmt: skip
    path = leader_path(arrays)
    ax.plot(path[:, 0], path[:, 1], "-", color=COLORS["leader"], linewidth=1.5, label="leader path", zorder=4)
    _world_axes(ax, arrays, radius)
    ax.set_title("environment")
    if legend:
        legend_outside(ax)


def plot_snapshot(
    ax: Axes,
    arrays: Arrays,
    t: float,
    radius: float,
    size: float | None = None,
    comm_range: float | None = None,
    legend: bool = True,
) -> int:
    """Draw the team at the logged time closest to t [s] (Fig. 4, middle): agents as triangles with their paths
    so far and their commanded desired points, the communication links (if comm_range [m] is given), obstacles,
    waypoints with the active one marked, and the leader's path up to then; returns that time index. A large
    team is drawn without paths and links, with small triangles and the obstacles on top."""
    k = time_index(arrays, t)
    tk = float(np.asarray(arrays["time"])[k])
    large = is_large(arrays)
    poses = np.asarray(arrays["poses"], dtype=float)
    draw_obstacles(ax, arrays["obstacles"], on_top=large)
    draw_waypoints(ax, arrays["waypoints"], radius, active=active_waypoint(arrays, tk))
    path = leader_path(arrays)[np.asarray(arrays["cycle_time"], dtype=float) <= tk + 1e-9]
    ax.plot(path[:, 0], path[:, 1], "-", color=COLORS["leader"], linewidth=1.5, label="leader path", zorder=4)
    if not large:
        draw_trails(ax, poses[: k + 1])
    if comm_range is not None and not large:  # a large team's links would cover it all
        draw_links(ax, poses[k, :, :2], comm_range)
    draw_desired(ax, np.asarray(arrays["desired"], dtype=float)[k], large)
    draw_agents(ax, poses[k], size if size is not None else agent_size(arrays))
    _world_axes(ax, arrays, radius)
    ax.set_title(f"t = {tk:.1f} s")
    if legend:
        legend_outside(ax)
    return k


def plot_zoom(ax: Axes, main: Axes, arrays: Arrays, k: int, half_width: float = 2.0) -> None:
    """Draw on ax a close-up of the team at logged index k (the square of ±half_width [m] around the team's
    centre) with agents as outlined triangles, and mark that square on the main axes."""
    pos = np.asarray(arrays["poses"], dtype=float)[k]
    c = pos[:, :2].mean(axis=0)
    draw_obstacles(ax, arrays["obstacles"])
    draw_desired(ax, np.asarray(arrays["desired"], dtype=float)[k])
    near = np.all(np.abs(pos[:, :2] - c) <= half_width + AGENT_SIZE, axis=1)
    for pose in pos[near]:
        ax.add_patch(Polygon(triangle(pose, agent_size(arrays)), closed=True, facecolor=COLORS["agent"],
                             edgecolor="k", linewidth=0.5, zorder=5))  # fmt: skip
    ax.set_xlim(c[0] - half_width, c[0] + half_width)
    ax.set_ylim(c[1] - half_width, c[1] + half_width)
    ax.set_aspect("equal", adjustable="box")
    ax.set_title(f"close-up: {int(near.sum())} of {pos.shape[0]} agents")
    ax.set_xlabel("x [m]")
    main.indicate_inset((c[0] - half_width, c[1] - half_width, 2 * half_width, 2 * half_width), inset_ax=ax,
                        edgecolor="k", linewidth=1.0)  # fmt: skip


def plot_distance_bars(
    ax: Axes,
    trials: Sequence[tuple[str, float, float]],
    paper: Mapping[str, tuple[float | None, float | None]] | None = None,
) -> None:
    """Draw the bar chart of Fig. 4, right, on a log scale: per trial (label, max distance [m], mean distance [m])
    one group of two bars, max and mean, each labelled with its value; paper maps a trial label to the paper's
    stated (max, mean) values (None where it states none), drawn as black bars' outlines beside ours."""
    x = np.arange(len(trials), dtype=float)
    w = 0.38
    ours_max = ax.bar(x - w / 2, [t[1] for t in trials], w, color="tab:orange", label="max distance")
    ours_mean = ax.bar(x + w / 2, [t[2] for t in trials], w, color="tab:blue", label="mean distance")
    for bars in (ours_max, ours_mean):
        ax.bar_label(bars, fmt="%.3g", fontsize="small", padding=2)
    # the paper's stated values: a hatched bar beside ours (left of the max bar, right of the mean bar)
    first = True
    for xi, (label, _, _) in zip(x, trials, strict=True):
        for value, dx in zip((paper or {}).get(label, (None, None)), (-w - w / 4, w + w / 4), strict=True):
            if value is None:
                continue
            ref = ax.bar(xi + dx, value, w / 2, facecolor="white", edgecolor="k", hatch="///", linewidth=1.0,
                         gid="paper-value", label="the paper's value" if first else "_nolegend_")  # fmt: skip
            ax.bar_label(ref, labels=[f"paper\n{value:.3g}"], fontsize="small", padding=2, fontweight="bold")
            first = False
    ax.set_yscale("log")
    values = [v for t in trials for v in t[1:] if v > 0] + [v for p in (paper or {}).values() for v in p if v]
    if values:
        ax.set_ylim(min(values) / 3.0, max(values) * 4.0)  # room for the value labels
    ax.set_xticks(x, [t[0] for t in trials])
    ax.set_ylabel("formation distance (Sec. IV-A) [m]")
    ax.set_title("formation error", pad=44)
    legend_outside(ax, "above", ncol=2)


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
    legend_outside(ax)


def _world_figsize(arrays: Arrays, radius: float, width: float = 10.0) -> tuple[float, float]:
    """A figure size [in] whose height suits the world's aspect ratio at the given width (legend at the right)."""
    fig = Figure()
    ax = fig.subplots()
    _world_axes(ax, arrays, radius)
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    aspect = (y1 - y0) / max(x1 - x0, 1e-9)
    return width, float(np.clip(0.78 * width * aspect + 1.2, 2.8, 9.0))


def environment_figure(arrays: Arrays, radius: float) -> Figure:
    """One panel: `plot_environment`."""
    fig = Figure(figsize=_world_figsize(arrays, radius), layout="constrained")
    plot_environment(fig.subplots(), arrays, radius)
    return fig


def snapshot_figure(
    arrays: Arrays, t: float, radius: float, size: float | None = None, comm_range: float | None = None
) -> Figure:
    """`plot_snapshot` at time t [s]; a large team gets a second panel, a close-up of its centre (`plot_zoom`)."""
    w, h = _world_figsize(arrays, radius)
    if not is_large(arrays):
        fig = Figure(figsize=(w, h), layout="constrained")
        plot_snapshot(fig.subplots(), arrays, t, radius, size, comm_range)
        return fig
    fig = Figure(figsize=(w + 4.0, h), layout="constrained")
    ax, zoom = fig.subplots(1, 2, width_ratios=[w / h, 1.0])
    k = plot_snapshot(ax, arrays, t, radius, size, comm_range, legend=False)
    plot_zoom(zoom, ax, arrays, k)
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize="small", frameon=False)
    return fig


def bars_figure(
    trials: Sequence[tuple[str, float, float]], paper: Mapping[str, tuple[float | None, float | None]] | None = None
) -> Figure:
    """One panel: `plot_distance_bars` for (label, max distance, mean distance) per trial."""
    fig = Figure(figsize=(4.8, 4.4), layout="constrained")
    plot_distance_bars(fig.subplots(), trials, paper)
    return fig


def fit_figure(arrays: Arrays, k: int, radius: float = 0.1) -> Figure:
    """One panel: `plot_fit` at logged time index k."""
    fig = Figure(figsize=(8.5, 4.5), layout="constrained")
    plot_fit(fig.subplots(), arrays, k, radius)
    return fig


def fig4_row_figure(
    arrays: Arrays,
    radius: float,
    snapshot_times: Sequence[float],
    trials: Sequence[tuple[str, float, float]],
    paper: Mapping[str, tuple[float | None, float | None]] | None = None,
    comm_range: float | None = None,
) -> Figure:
    """The paper's Fig. 4 row: the environment and one snapshot per time in snapshot_times [s] stacked on the
    left, the bar chart on the right, one legend for all below."""
    n = 1 + len(snapshot_times)
    w, h = _world_figsize(arrays, radius, width=9.0)
    fig = Figure(figsize=(w + 4.5, max(6.0, n * (h - 0.6) + 1.0)), layout="constrained")
    grid = fig.add_gridspec(n, 2, width_ratios=[2.2, 1.0])
    worlds = [fig.add_subplot(grid[i, 0]) for i in range(n)]
    plot_environment(worlds[0], arrays, radius, legend=False)
    for ax, t in zip(worlds[1:], snapshot_times, strict=True):
        plot_snapshot(ax, arrays, t, radius, comm_range=comm_range, legend=False)
    plot_distance_bars(fig.add_subplot(grid[:, 1]), trials, paper)
    seen: dict[str, Any] = {}
    for ax in worlds:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            seen.setdefault(label, handle)
    fig.legend(list(seen.values()), list(seen), loc="outside lower center", ncol=min(len(seen), 5),
               fontsize="small", frameon=False)  # fmt: skip
    return fig


def snapshots_figure(
    runs: Mapping[str, Arrays], times: Sequence[float], radius: float, comm_range: float | None = None
) -> Figure:
    """Snapshots of several trials side by side: one row per trial (label → arrays), one column per time [s]."""
    first = next(iter(runs.values()))
    w, h = _world_figsize(first, radius, width=7.0)
    fig = Figure(figsize=(w * len(times), (h - 0.4) * len(runs) + 0.8), layout="constrained")
    axes = np.asarray(fig.subplots(len(runs), len(times), squeeze=False))
    for row, (label, arrays) in zip(axes, runs.items(), strict=True):
        for ax, t in zip(row, times, strict=True):
            plot_snapshot(ax, arrays, t, radius, comm_range=comm_range, legend=False)
            ax.set_title(f"{label}, {ax.get_title()}")
    seen: dict[str, Any] = {}
    for ax in axes.ravel():
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            seen.setdefault(label, handle)
    fig.legend(list(seen.values()), list(seen), loc="outside lower center", ncol=min(len(seen), 5),
               fontsize="small", frameon=False)  # fmt: skip
    return fig


def gap_figure(runs: Mapping[str, Arrays]) -> Figure:
    """The relative optimality gap of every switch over time (log scale), one line per run label, with the
    1 % line; runs without a checked gap are left out."""
    fig = Figure(figsize=(8.0, 3.2), layout="constrained")
    ax = fig.subplots()
    floor = 1e-12
    for label, arrays in runs.items():
        gap = np.asarray(arrays.get("optimality_gap", np.zeros(0)), dtype=float)
        if gap.size == 0:
            continue
        t = np.asarray(arrays["cycle_time"], dtype=float)[: gap.size]
        within = float(np.mean(gap <= 0.01))
        ax.semilogy(t, np.maximum(gap, floor), lw=1.0, marker=".", ms=3, label=f"{label} ({within:.0%} within 1 %)")
    ax.axhline(0.01, color="k", ls="--", lw=0.8, label="1 %")
    ax.set_xlabel("switch time t_0 [s]")
    ax.set_ylabel("(J(θ switched) − J*) / J*")
    ax.set_title(f"optimality gap at each switch (values below {floor:g} drawn at {floor:g})")
    legend_outside(ax)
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
    and optimality_gap when the run checked it, as fmt (png, pdf or svg) at dpi; returns the paths written.
    Raises ValueError for a missing or malformed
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
        fig = snapshot_figure(arrays, t, r, comm_range=comm_range(meta))
        files.append(save_figure(fig, out / f"snapshot_{i}.{fmt}", dpi))
    files.append(save_figure(fit_figure(arrays, largest_naive_error_index(arrays)), out / f"fit.{fmt}", dpi))
    if np.asarray(arrays.get("optimality_gap", np.zeros(0))).size:
        files.append(save_figure(gap_figure({"run": arrays}), out / f"optimality_gap.{fmt}", dpi))
    return files
