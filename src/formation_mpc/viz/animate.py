"""A run as an animation, headless: agents, obstacles, waypoints, the leader estimate and communication links.

GIF through Pillow (always available); MP4 through the ffmpeg binary of imageio-ffmpeg when it is installed.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from formation_mpc.errors import RunFileError, UsageError
from formation_mpc.viz import paper as vp
from formation_mpc.viz.paper import (
    _world_axes,
    draw_agents,
    draw_obstacles,
    draw_waypoints,
    leader_path,
    read_run,
    triangle,
    waypoint_radius,
)

FORMATS = ("gif", "mp4")


def frame_indices(n_logged: int, max_frames: int) -> NDArray[np.int64]:
    """Logged time indices of the frames: all of them if there are at most max_frames, else max_frames equally
    spaced ones including the first and the last."""
    if n_logged < 1 or max_frames < 1:
        raise RunFileError(f"need at least one logged time and max_frames ≥ 1, got {n_logged} and {max_frames}")
    return np.unique(np.linspace(0, n_logged - 1, min(n_logged, max_frames)).round().astype(np.int64))


def link_segments(positions: NDArray[np.float64], comm_range: float | None) -> NDArray[np.float64]:
    """Segments (L, 2, 2) [m] between agents closer than comm_range [m] (the range graph); none if it is None."""
    if comm_range is None or positions.shape[0] < 2:
        return np.zeros((0, 2, 2))
    pairs = cKDTree(positions).query_pairs(float(comm_range), output_type="ndarray")
    return positions[pairs] if len(pairs) else np.zeros((0, 2, 2))


def _mp4_writer(fps: int) -> Any:
    try:
        import imageio_ffmpeg
    except ImportError:
        raise UsageError("MP4 output needs ffmpeg: `pip install imageio-ffmpeg`, or use --gif") from None
    import matplotlib as mpl
    from matplotlib.animation import FFMpegWriter

    mpl.rcParams["animation.ffmpeg_path"] = imageio_ffmpeg.get_ffmpeg_exe()
    return FFMpegWriter(fps=fps)


def team_view_half_width(
    poses: NDArray[np.float64], size: float, large: bool, comm_range: float | None = None
) -> float:
    """Half the side [m] of the square the team view shows: the widest the team gets over the run (poses (T, N, 3)
    [m]) plus a margin, so the view keeps one scale; for a large team a close-up of its centre wide enough for one
    agent's links (comm_range [m]) and at least about 8 × 8 agents."""
    p = np.asarray(poses, dtype=float)[:, :, :2]
    if large:
        spacing = size / 0.8  # agent_size is 0.8 × the spacing for a large team
        return float(max(4.0 * spacing, 1.1 * (comm_range or 0.0)))
    extent = p.max(axis=1) - p.min(axis=1)  # (T, 2)
    return float(0.5 * extent.max() + max(0.6, 2.0 * size))


class _View:
    """The moving parts of one panel of the animation: agents, their last 2 s, desired points, links, the leader
    estimate and the active waypoint."""

    def __init__(
        self, ax: Any, poses0: NDArray[np.float64], size: float, radius: float, large: bool, links: str
    ) -> None:
        from matplotlib.patches import Circle

        self.size, self.large = size, large
        self.goal = Circle((np.nan, np.nan), radius, facecolor=vp.COLORS["waypoint"], alpha=0.3, linewidth=2.0,
                           edgecolor=vp.COLORS["waypoint"], label="active waypoint", zorder=1)  # fmt: skip
        ax.add_patch(self.goal)
        self.links, self.link_mode = None, links
        if links != "none":
            # above the agents: in a line formation the links run through them
            label = "communication link" if links == "all" else "links of the centre agent"
            self.links = LineCollection([], colors="0.15", linewidths=1.0, alpha=0.9, label=label, zorder=5.5)
            ax.add_collection(self.links)
        self.trails = LineCollection([], colors=vp.COLORS["trail"], linewidths=0.8, alpha=0.5,
                                     label="last 2 s of path", zorder=3)  # fmt: skip
        if not large:
            ax.add_collection(self.trails)
        (self.path,) = ax.plot([], [], "-", color=vp.COLORS["leader"], linewidth=1.4, label="leader estimate (path)")
        (self.lead,) = ax.plot([], [], "*", color=vp.COLORS["leader"], markersize=12, zorder=6)
        (self.want,) = ax.plot([], [], "o", markersize=1.5 if large else 6, markerfacecolor="none", linestyle="none",
                               markeredgecolor=vp.COLORS["desired"], label="desired point", zorder=4)  # fmt: skip
        self.agents = draw_agents(ax, poses0, size)

    def update(
        self,
        poses: NDArray[np.float64],
        desired: NDArray[np.float64],
        trail: NDArray[np.float64],
        path: NDArray[np.float64],
        goal: NDArray[np.float64] | None,
        comm_range: float | None,
    ) -> None:
        """Show poses (N, 3), desired points (N, 2), the last 2 s of positions (K, N, 2), the leader estimate's
        path so far (C, 2) and the active waypoint's centre (2,) or None [m]."""
        if self.links is not None:
            pos = poses[:, :2]
            if self.link_mode == "centre":  # a large team's range graph is a mat; one agent's links show its reach
                i = int(np.argmin(np.sum((pos - pos.mean(axis=0)) ** 2, axis=1)))
                near = np.flatnonzero(np.sum((pos - pos[i]) ** 2, axis=1) < float(comm_range or 0.0) ** 2)
                self.links.set_segments([np.stack([pos[i], pos[j]]) for j in near if j != i])
            else:
                self.links.set_segments(list(link_segments(pos, comm_range)))
        if not self.large:
            self.trails.set_segments(list(np.swapaxes(trail, 0, 1)))
        tris = [triangle(p, self.size) for p in poses]
        if isinstance(self.agents, list):
            for a, tri in zip(self.agents, tris, strict=True):
                a.set_xy(tri)
        else:
            self.agents.set_verts(tris)
        self.want.set_data(desired[:, 0], desired[:, 1])
        self.path.set_data(path[:, 0], path[:, 1])
        if path.shape[0]:
            self.lead.set_data([path[-1, 0]], [path[-1, 1]])
        if goal is not None:
            self.goal.set_center((float(goal[0]), float(goal[1])))


def animation_figure(
    arrays: Mapping[str, NDArray[Any]], meta: Mapping[str, Any]
) -> tuple[Figure, Callable[[int], None]]:
    """The animation's figure for a run (`read_run`'s arrays and metadata) and the function that draws logged
    time index k on it.

    Two panels: the world, and a team view that follows the team's centre at one scale for the whole run (at the
    world's scale a team spaced 0.5 m is a few pixels wide and its links vanish under the agents). Links are the
    range graph of the scenario's graph.range, recomputed per frame; a large team's world view shows none (they
    would cover it all) and its team view shows those of the agent nearest the team's centre.
    """
    time = np.asarray(arrays["time"], dtype=float)
    poses = np.asarray(arrays["poses"], dtype=float)
    cycle_time = np.asarray(arrays["cycle_time"], dtype=float)
    path = leader_path(arrays)
    leader = np.asarray(arrays["leader"], dtype=float)
    desired = np.asarray(arrays["desired"], dtype=float)
    comm_range = vp.comm_range(meta)
    radius = waypoint_radius(meta)
    large = vp.is_large(arrays)
    size = vp.agent_size(arrays)

    w, h = vp._world_figsize(arrays, radius)
    probe = Figure().subplots()
    _world_axes(probe, arrays, radius)
    aspect = float(np.diff(probe.get_xlim())[0] / max(np.diff(probe.get_ylim())[0], 1e-9))  # world width / height
    fig = Figure(figsize=(w + h, h + 0.5), layout="constrained")
    FigureCanvasAgg(fig)  # headless: frames are rendered by Agg whatever the default backend
    ax, team_ax = fig.subplots(1, 2, width_ratios=[aspect, 1.0])
    half = team_view_half_width(poses, size, large, comm_range)
    dt_logged = float(np.median(np.diff(time))) if time.shape[0] > 1 else 1.0
    tail = max(1, round(2.0 / max(dt_logged, 1e-9)))  # logged steps in the last 2 s
    views = []
    for view_ax in (ax, team_ax):
        draw_obstacles(view_ax, arrays["obstacles"], on_top=large and view_ax is ax)
        draw_waypoints(view_ax, arrays["waypoints"], radius)
        links = "none" if comm_range is None else "all" if not large else "centre" if view_ax is team_ax else "none"
        view_size = size if view_ax is ax or not large else min(2.0 * size, 0.06 * half)
        views.append(_View(view_ax, poses[0], view_size, radius, large, links))
    _world_axes(ax, arrays, radius)
    team_ax.set_aspect("equal", adjustable="box")
    team_ax.set_xlabel("x [m]")
    team_ax.set_title("team view")
    frame = Rectangle((np.nan, np.nan), 2 * half, 2 * half, fill=False, edgecolor="k", linewidth=0.8, zorder=7)
    frame.set_gid("team view")
    ax.add_patch(frame)
    legend: dict[str, Any] = {}  # one entry per label, the world view's first
    for view_ax in (ax, team_ax):
        for handle, label in zip(*view_ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(label, handle)
    fig.legend(list(legend.values()), list(legend), loc="outside lower center", ncol=min(len(legend), 4),
               fontsize="small", frameon=False)  # fmt: skip
    title = ax.set_title("")
    wp_index = np.asarray(arrays.get("waypoint_index", np.zeros(0, dtype=np.int64)))
    waypoints = np.asarray(arrays["waypoints"], dtype=float).reshape(-1, 2)

    def draw_frame(k: int) -> None:
        c = int(np.searchsorted(cycle_time, time[k] + 1e-9, side="right"))  # cycles switched by now
        goal = waypoints[int(wp_index[min(c, wp_index.size - 1)])] if wp_index.size and waypoints.size else None
        trail = poses[max(0, k - tail) : k + 1, :, :2]
        for view in views:
            view.update(poses[k], desired[k], trail, path[:c], goal, comm_range)
        centre = poses[k, :, :2].mean(axis=0)
        team_ax.set_xlim(centre[0] - half, centre[0] + half)
        team_ax.set_ylim(centre[1] - half, centre[1] + half)
        frame.set_xy((centre[0] - half, centre[1] - half))
        if c > 0:
            psi = float(np.mean(leader[c - 1, :, 2]))
            title.set_text(f"t = {time[k]:5.1f} s, leader estimate ψ_l = {psi:+.2f} rad")
        else:
            title.set_text(f"t = {time[k]:5.1f} s")

    return fig, draw_frame


def animate_run(
    run_dir: str | Path, out_path: str | Path, fmt: str = "gif", fps: int = 20, max_frames: int = 300, dpi: int = 100
) -> tuple[Path, int]:
    """Render the run in run_dir as an animation at out_path (`animation_figure`); returns (out_path, frames
    written).

    One frame per logged time, thinned to at most max_frames. Raises ValueError for a missing or malformed run, a
    bad format, or MP4 without imageio-ffmpeg.
    """
    from matplotlib.animation import PillowWriter

    if fmt not in FORMATS:
        raise UsageError(f"format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fps < 1:
        raise UsageError(f"fps must be ≥ 1, got {fps}")
    from formation_mpc.inputs import check_output_dir

    arrays, meta = read_run(run_dir)
    out = Path(out_path)
    if out.is_dir():
        raise UsageError(
            f"--out {str(out)!r} is a folder; give the animation's file name, e.g. {str(out / 'run.gif')!r}"
        )
    check_output_dir(out.parent)
    writer = _mp4_writer(fps) if fmt == "mp4" else PillowWriter(fps=fps)
    frames = frame_indices(np.asarray(arrays["time"]).shape[0], max_frames)
    fig, draw_frame = animation_figure(arrays, meta)

    out.parent.mkdir(parents=True, exist_ok=True)
    from formation_mpc.progress import bar

    with writer.saving(fig, str(out), dpi), bar(int(frames.shape[0]), f"animate {out.name}", unit=" frames") as shown:
        for k in frames:
            shown.update(1)
            draw_frame(int(k))
            writer.grab_frame()
    return out, int(frames.shape[0])
