"""A run as an animation, headless: agents, obstacles, waypoints, the leader estimate and communication links.

GIF through Pillow (always available); MP4 through the ffmpeg binary of imageio-ffmpeg when it is installed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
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


def animate_run(
    run_dir: str | Path, out_path: str | Path, fmt: str = "gif", fps: int = 20, max_frames: int = 300, dpi: int = 100
) -> tuple[Path, int]:
    """Render the run in run_dir as an animation at out_path; returns (out_path, frames written).

    One frame per logged time, thinned to at most max_frames. Links are the range graph of the scenario's
    graph.range (recomputed per frame). Raises ValueError for a missing or malformed run, a bad format,
    or MP4 without imageio-ffmpeg.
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
    time = np.asarray(arrays["time"], dtype=float)
    poses = np.asarray(arrays["poses"], dtype=float)
    cycle_time = np.asarray(arrays["cycle_time"], dtype=float)
    path = leader_path(arrays)
    leader = np.asarray(arrays["leader"], dtype=float)
    comm_range = vp.comm_range(meta)
    radius = waypoint_radius(meta)
    frames = frame_indices(time.shape[0], max_frames)

    large = vp.is_large(arrays)
    size = vp.agent_size(arrays)
    desired = np.asarray(arrays["desired"], dtype=float)
    w, h = vp._world_figsize(arrays, radius)
    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)  # headless: frames are rendered by Agg whatever the default backend
    ax = fig.subplots()
    draw_obstacles(ax, arrays["obstacles"], on_top=large)
    draw_waypoints(ax, arrays["waypoints"], radius)
    from matplotlib.patches import Circle

    goal = Circle((np.nan, np.nan), radius, facecolor=vp.COLORS["waypoint"], alpha=0.3, edgecolor=vp.COLORS["waypoint"],
                  linewidth=2.0, label="active waypoint", zorder=1)  # fmt: skip
    ax.add_patch(goal)
    _world_axes(ax, arrays, radius)
    show_links = comm_range is not None and not large  # a large team's links would cover it all
    links = LineCollection([], colors="0.3", linewidths=1.2, alpha=0.8, label="communication link", zorder=3.5)
    if show_links:
        ax.add_collection(links)
    dt_logged = float(np.median(np.diff(time))) if time.shape[0] > 1 else 1.0
    tail = max(1, round(2.0 / max(dt_logged, 1e-9)))  # logged steps in the last 2 s
    trails = LineCollection([], colors=vp.COLORS["trail"], linewidths=0.8, alpha=0.5, label="last 2 s of path",
                            zorder=3)  # fmt: skip
    if not large:
        ax.add_collection(trails)
    (trail,) = ax.plot([], [], "-", color=vp.COLORS["leader"], linewidth=1.4, label="leader estimate (path)")
    (lead,) = ax.plot([], [], "*", color=vp.COLORS["leader"], markersize=12, zorder=6)
    (want,) = ax.plot([], [], "o", markersize=1.5 if large else 6, markerfacecolor="none", linestyle="none",
                      markeredgecolor=vp.COLORS["desired"], label="desired point", zorder=4)  # fmt: skip
    agents = draw_agents(ax, poses[0], size)
    vp.legend_outside(ax)
    title = ax.set_title("")
    wp_index = np.asarray(arrays.get("waypoint_index", np.zeros(0, dtype=np.int64)))
    waypoints = np.asarray(arrays["waypoints"], dtype=float).reshape(-1, 2)

    out.parent.mkdir(parents=True, exist_ok=True)
    from formation_mpc.progress import bar

    with writer.saving(fig, str(out), dpi), bar(int(frames.shape[0]), f"animate {out.name}", unit=" frames") as shown:
        for k in frames:
            shown.update(1)
            pos = poses[k, :, :2]
            if show_links:
                links.set_segments(list(link_segments(pos, comm_range)))
            if not large:
                trails.set_segments(list(np.swapaxes(poses[max(0, k - tail) : k + 1, :, :2], 0, 1)))
            tris = [triangle(p, size) for p in poses[k]]
            if isinstance(agents, list):
                for a, tri in zip(agents, tris, strict=True):
                    a.set_xy(tri)
            else:
                agents.set_verts(tris)
            want.set_data(desired[k, :, 0], desired[k, :, 1])
            c = int(np.searchsorted(cycle_time, time[k] + 1e-9, side="right"))  # cycles switched by now
            trail.set_data(path[:c, 0], path[:c, 1])
            if wp_index.size and waypoints.size:
                g = waypoints[int(wp_index[min(c, wp_index.size - 1)])]
                goal.set_center((float(g[0]), float(g[1])))
            if c > 0:
                lead.set_data([path[c - 1, 0]], [path[c - 1, 1]])
                psi = float(np.mean(leader[c - 1, :, 2]))
                title.set_text(f"t = {time[k]:5.1f} s, leader estimate ψ_l = {psi:+.2f} rad")
            else:
                title.set_text(f"t = {time[k]:5.1f} s")
            writer.grab_frame()
    return out, int(frames.shape[0])
