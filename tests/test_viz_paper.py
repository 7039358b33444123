"""Figures of Sec. IV (Fig. 3, Fig. 4) and the animation: structure under Agg, not pixels."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest
from matplotlib.collections import LineCollection
from matplotlib.patches import Circle, Polygon, Rectangle
from PIL import Image

from formation_mpc.runner import run_scenario
from formation_mpc.viz import paper as vp
from formation_mpc.viz.animate import animate_run, frame_indices, link_segments


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    _, out = run_scenario("paper-line", ["world.duration=2"], tmp_path_factory.mktemp("viz") / "run")
    return out


@pytest.fixture(scope="module")
def run(run_dir: Path) -> tuple[dict, dict]:
    return vp.read_run(run_dir)


def _gid(ax, gid: str, kind: type) -> list:
    return [p for p in ax.patches if isinstance(p, kind) and p.get_gid() == gid]


def test_triangle_points_along_heading_and_is_centred() -> None:
    for psi in (0.0, 0.7, -2.5):
        tri = vp.triangle((1.0, -2.0, psi), size=0.3)
        np.testing.assert_allclose(tri.mean(axis=0), [1.0, -2.0], atol=1e-12)  # centroid on the pose
        tip = tri[0] - tri.mean(axis=0)
        assert math.isclose(math.atan2(tip[1], tip[0]), psi, abs_tol=1e-12)
        assert math.isclose(np.linalg.norm(tri[0] - (tri[1] + tri[2]) / 2), 0.3, rel_tol=1e-12)


def test_environment_figure_structure(run: tuple[dict, dict]) -> None:
    arrays, meta = run
    fig = vp.environment_figure(arrays, vp.waypoint_radius(meta))
    (ax,) = fig.axes
    assert len(_gid(ax, "obstacle", Circle)) == arrays["obstacles"].shape[0]
    wps = _gid(ax, "waypoint", Circle)
    assert len(wps) == arrays["waypoints"].shape[0]
    assert all(w.get_linestyle() == ":" and not w.get_fill() for w in wps)
    assert all(w.get_radius() == meta["scenario"]["waypoints"]["radius"] for w in wps)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["obstacle", "waypoint", "nominal positions", "leader path"]
    path_line = next(line for line in ax.get_lines() if line.get_label() == "leader path")
    np.testing.assert_allclose(np.asarray(path_line.get_xydata()), arrays["leader"][:, :, :2].mean(axis=1))


def test_snapshot_has_one_triangle_per_agent_at_its_pose(run: tuple[dict, dict]) -> None:
    arrays, meta = run
    t = float(arrays["time"][-1]) / 2
    fig = vp.snapshot_figure(arrays, t, vp.waypoint_radius(meta))
    (ax,) = fig.axes
    k = vp.time_index(arrays, t)
    tris = _gid(ax, "agent", Polygon)
    assert len(tris) == arrays["poses"].shape[1]
    for tri, pose in zip(tris, arrays["poses"][k], strict=True):
        np.testing.assert_allclose(tri.get_xy()[:3].mean(axis=0), pose[:2], atol=1e-9)
    assert len(_gid(ax, "obstacle", Circle)) == arrays["obstacles"].shape[0]
    # the leader path stops at the cycles switched by the snapshot's time
    path_line = next(line for line in ax.get_lines() if line.get_label() == "leader path")
    assert len(path_line.get_xdata()) == int(np.sum(arrays["cycle_time"] <= arrays["time"][k] + 1e-9))
    assert {"agent", "obstacle", "waypoint", "leader path"} <= {t.get_text() for t in ax.get_legend().get_texts()}


def test_bar_chart_has_two_bars_per_trial_with_the_values() -> None:
    trials = [("leader only", 1.23, 0.2), ("all ones", 0.4, 0.05)]
    fig = vp.bars_figure(trials)
    (ax,) = fig.axes
    bars = ax.patches
    assert len(bars) == 4
    heights = sorted(b.get_height() for b in bars)
    assert heights == sorted([1.23, 0.2, 0.4, 0.05])
    assert [t.get_text() for t in ax.get_xticklabels()] == ["leader only", "all ones"]
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["max distance", "mean distance"]


def test_fit_figure_draws_actual_desired_and_fitted(run: tuple[dict, dict]) -> None:
    arrays, _ = run
    k = vp.largest_naive_error_index(arrays)
    d = np.linalg.norm(arrays["poses"][:, :, :2] - arrays["desired"], axis=-1).max(axis=1)
    assert d[k] == d.max()
    fig = vp.fit_figure(arrays, k)
    (ax,) = fig.axes
    n = arrays["poses"].shape[1]
    actual, desired, fitted = (_gid(ax, g, Circle) for g in ("actual", "desired", "fitted"))
    assert len(actual) == len(desired) == len(fitted) == n
    assert all(c.get_linestyle() == "-" and not c.get_fill() for c in actual)
    assert all(c.get_linestyle() == ":" and not c.get_fill() for c in desired)
    assert all(c.get_fill() for c in fitted)
    np.testing.assert_allclose([c.center for c in actual], arrays["poses"][k, :, :2])
    np.testing.assert_allclose([c.center for c in desired], arrays["desired"][k])
    assert len(ax.get_legend().get_texts()) == 3


def test_fig4_row_has_four_panels_and_one_legend_below(run: tuple[dict, dict]) -> None:
    arrays, meta = run
    times = vp.snapshot_times(arrays)
    assert times == pytest.approx([arrays["time"][-1] / 3, 2 * arrays["time"][-1] / 3])
    fig = vp.fig4_row_figure(arrays, vp.waypoint_radius(meta), times, [("a", 1.0, 0.5), ("b", 0.5, 0.1)])
    assert len(fig.axes) == 4
    (legend,) = fig.legends
    fig.canvas.draw()
    assert legend.get_window_extent().y1 <= min(ax.get_window_extent().y0 for ax in fig.axes)  # below the data
    assert {"obstacle", "agent", "desired point", "agent path", "active waypoint"} <= {
        t.get_text() for t in legend.get_texts()
    }


def test_plot_run_writes_figures(run_dir: Path, tmp_path: Path) -> None:
    files = vp.plot_run(run_dir, tmp_path / "figs")
    assert [f.name for f in files] == ["environment.png", "snapshot_1.png", "snapshot_2.png", "fit.png"]
    for f in files:
        with Image.open(f) as im:
            assert im.format == "PNG"


@pytest.mark.parametrize("bad", ["missing", "empty", "garbage"])
def test_read_run_rejects_bad_dirs_in_one_line(tmp_path: Path, bad: str) -> None:
    d = tmp_path / "r"
    if bad != "missing":
        d.mkdir()
    if bad == "garbage":
        (d / "run.npz").write_bytes(b"not a zip")
        (d / "run.json").write_text("{}")
    with pytest.raises(ValueError, match="formation-mpc run") as err:
        vp.read_run(d)
    assert "\n" not in str(err.value)


def test_frame_indices_and_links() -> None:
    np.testing.assert_array_equal(frame_indices(5, 300), np.arange(5))
    idx = frame_indices(1001, 11)
    np.testing.assert_array_equal(idx, np.arange(0, 1001, 100))
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    seg = link_segments(pos, 1.5)
    assert seg.shape == (1, 2, 2)
    assert sorted(map(tuple, seg[0])) == [(0.0, 0.0), (1.0, 0.0)]
    assert link_segments(pos, None).shape == (0, 2, 2)


def test_animate_writes_gif_with_expected_frames(run_dir: Path, tmp_path: Path) -> None:
    n_logged = np.load(run_dir / "run.npz")["time"].shape[0]
    out, n = animate_run(run_dir, tmp_path / "run.gif", fmt="gif", fps=10, max_frames=12)
    assert n == 12 < n_logged
    with Image.open(out) as im:
        assert im.n_frames == 12
        assert im.info["duration"] == 100  # ms per frame at 10 fps


def test_animation_team_view_follows_the_team_and_shows_every_link(run: tuple[dict, dict]) -> None:
    """The second panel keeps the whole team in view at one scale for the whole run, centred on the team, with
    the range graph's links above the agents; the world view marks the square it shows."""
    from formation_mpc.viz.animate import animation_figure

    arrays, meta = run
    fig, draw_frame = animation_figure(arrays, meta)
    world, team = fig.axes
    assert team.get_title() == "team view"
    sides = set()
    for k in (0, arrays["time"].shape[0] // 2, arrays["time"].shape[0] - 1):
        draw_frame(k)
        pos = arrays["poses"][k, :, :2]
        (x0, x1), (y0, y1) = team.get_xlim(), team.get_ylim()
        sides.add(round(x1 - x0, 12))
        np.testing.assert_allclose([(x0 + x1) / 2, (y0 + y1) / 2], pos.mean(axis=0), atol=1e-12)
        assert np.all((pos[:, 0] > x0) & (pos[:, 0] < x1) & (pos[:, 1] > y0) & (pos[:, 1] < y1))
        (links,) = [c for c in team.collections if c.get_label() == "communication link"]
        assert len(links.get_segments()) == len(link_segments(pos, vp.comm_range(meta))) > 0
        agents = _gid(team, "agent", Polygon)
        assert links.get_zorder() > agents[0].get_zorder()
        (square,) = _gid(world, "team view", Rectangle)
        np.testing.assert_allclose(square.get_xy(), (x0, y0))
    assert len(sides) == 1
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert len(labels) == len(set(labels))
    assert "communication link" in labels


def test_animation_of_a_large_team_shows_the_links_of_its_centre_agent() -> None:
    """A 20 x 20 grid 0.3 m apart with range 1.0 m: no links in the world view; the team view shows the links of
    the agent nearest the team's centre, to every agent within range, and at least ±1.1 × the range wide."""
    from formation_mpc.viz.animate import animation_figure

    g = np.stack(np.meshgrid(np.arange(20) * 0.3, np.arange(20) * 0.3), axis=-1).reshape(-1, 2)
    t = np.array([0.0, 0.1, 0.2])
    poses = np.concatenate([np.repeat(g[None], 3, 0), np.zeros((3, 400, 1))], axis=-1)
    arrays = {"time": t, "poses": poses, "desired": poses[:, :, :2], "cycle_time": t[1:],
              "leader": np.zeros((2, 400, 3)), "tau": g, "obstacles": np.array([[3.0, 3.0, 0.5]]),
              "waypoints": np.array([[10.0, 3.0]]), "waypoint_index": np.zeros(2, dtype=np.int64)}  # fmt: skip
    meta = {"scenario": {"graph": {"kind": "range", "range": 1.0}, "waypoints": {"radius": 0.5}}}
    fig, draw_frame = animation_figure(arrays, meta)
    world, team = fig.axes
    draw_frame(2)
    assert not [c for c in world.collections if isinstance(c, LineCollection) and "link" in str(c.get_label())]
    (links,) = [c for c in team.collections if c.get_label() == "links of the centre agent"]
    segs = np.asarray(links.get_segments())
    centre = g[np.argmin(np.sum((g - g.mean(axis=0)) ** 2, axis=1))]
    np.testing.assert_allclose(segs[:, 0], np.repeat(centre[None], len(segs), 0))
    expected = np.sum(np.sum((g - centre) ** 2, axis=1) < 1.0) - 1
    assert len(segs) == expected > 8
    (x0, x1), (y0, y1) = team.get_xlim(), team.get_ylim()
    assert x1 - x0 == pytest.approx(2.4)  # ±max(4 spacings, 1.1 × the range) around the centre
    assert y1 - y0 == pytest.approx(2.4)


def test_animate_rejects_bad_format(run_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="format must be one of gif, mp4"):
        animate_run(run_dir, tmp_path / "x.avi", fmt="avi")


def test_cli_plot_and_animate(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from formation_mpc.cli import main

    assert main(["plot", str(run_dir), "--out", str(tmp_path / "figs")]) == 0
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == [
        "environment.png",
        "fit.png",
        "snapshot_1.png",
        "snapshot_2.png",
    ]
    assert main(["animate", str(run_dir), "--gif", "--max-frames", "4", "--out", str(tmp_path / "a.gif")]) == 0
    with Image.open(tmp_path / "a.gif") as im:
        assert im.n_frames == 4
    capsys.readouterr()
    for cmd in (["plot", str(tmp_path / "nope")], ["animate", str(tmp_path)]):
        assert main(cmd) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1
        assert "formation-mpc run" in err


def _legend_outside_axes(ax) -> bool:
    fig = ax.figure
    fig.canvas.draw()
    leg = ax.get_legend().get_window_extent()
    box = ax.get_window_extent()
    return leg.x0 >= box.x1 - 1 or leg.y0 >= box.y1 - 1  # right of the axes or above them


def test_snapshot_shows_paths_desired_points_links_and_the_active_waypoint(run: tuple[dict, dict]) -> None:
    arrays, meta = run
    t = float(arrays["time"][-1])
    fig = vp.snapshot_figure(arrays, t, vp.waypoint_radius(meta), comm_range=vp.comm_range(meta))
    (ax,) = fig.axes
    k = vp.time_index(arrays, t)
    n = arrays["poses"].shape[1]
    (trail,) = [c for c in ax.collections if c.get_gid() == "trail"]
    paths = trail.get_segments()
    assert len(paths) == n
    np.testing.assert_allclose([p[-1] for p in paths], arrays["poses"][k, :, :2])  # each ends at its agent
    assert len(paths[0]) == k + 1
    (desired,) = [line for line in ax.get_lines() if line.get_gid() == "desired"]
    np.testing.assert_allclose(np.asarray(desired.get_xydata()), arrays["desired"][k])
    (links,) = [c for c in ax.collections if c.get_gid() == "links"]
    assert len(links.get_segments()) == len(link_segments(arrays["poses"][k, :, :2], vp.comm_range(meta))) > 0
    active = _gid(ax, "active-waypoint", Circle)
    assert len(active) == 1
    c = int(np.searchsorted(arrays["cycle_time"], arrays["time"][k] + 1e-9, side="right"))
    goal = arrays["waypoints"][arrays["waypoint_index"][min(c, len(arrays["waypoint_index"]) - 1)]]
    np.testing.assert_allclose(active[0].center, goal)
    assert len(_gid(ax, "waypoint", Circle)) == arrays["waypoints"].shape[0] - 1
    assert _legend_outside_axes(ax)


def test_bar_chart_is_log_scale_with_value_labels_and_the_papers_value() -> None:
    trials = [("leader only", 1.41, 0.0537), ("all ones", 0.057, 0.0019)]
    fig = vp.bars_figure(trials, {"leader only": (1.23, None)})
    (ax,) = fig.axes
    assert ax.get_yscale() == "log"
    texts = [t.get_text() for t in ax.texts]
    assert {"1.41", "0.0537", "0.057", "0.0019"} <= set(texts)
    paper = [p for p in ax.patches if p.get_gid() == "paper-value"]
    assert len(paper) == 1
    assert paper[0].get_height() == 1.23
    assert paper[0].get_x() + paper[0].get_width() <= ax.patches[0].get_x() + 1e-9  # beside ours, to the left
    assert "paper\n1.23" in texts
    assert "the paper's value" in [t.get_text() for t in ax.get_legend().get_texts()]
    assert _legend_outside_axes(ax)


def test_a_large_team_is_drawn_readably() -> None:
    """A 20 x 20 grid of agents 0.3 m apart: one collection of small triangles, obstacles above them, no links
    or paths, and a close-up panel with outlined triangles."""
    g = np.stack(np.meshgrid(np.arange(20) * 0.3, np.arange(20) * 0.3), axis=-1).reshape(-1, 2)
    t = np.array([0.0, 0.1, 0.2])
    poses = np.concatenate([np.repeat(g[None], 3, 0), np.zeros((3, 400, 1))], axis=-1)
    poses[:, :, 0] += t[:, None]
    arrays = {"time": t, "poses": poses, "desired": poses[:, :, :2], "cycle_time": t[1:],
              "leader": np.zeros((2, 400, 3)), "tau": g, "obstacles": np.array([[3.0, 3.0, 0.5]]),
              "waypoints": np.array([[10.0, 3.0]]), "waypoint_index": np.zeros(2, dtype=np.int64)}  # fmt: skip
    assert vp.is_large(arrays)
    assert vp.agent_size(arrays) == pytest.approx(0.8 * 0.3)
    fig = vp.snapshot_figure(arrays, 0.2, 0.5, comm_range=1.0)
    main, zoom = fig.axes
    (agents,) = [c for c in main.collections if c.get_gid() == "agents"]
    assert len(agents.get_paths()) == 400
    assert not [c for c in main.collections if c.get_gid() in ("links", "trail")]
    (obstacle,) = _gid(main, "obstacle", Circle)
    assert obstacle.get_zorder() > agents.get_zorder()
    assert zoom.get_title().startswith("close-up:")
    assert 0 < len([p for p in zoom.patches if isinstance(p, Polygon)]) < 400


@pytest.mark.parametrize(("fmt", "magic"), [("pdf", b"%PDF"), ("svg", b"<?xml")])
def test_plot_writes_the_format_asked_for(run_dir: Path, tmp_path: Path, fmt: str, magic: bytes) -> None:
    from formation_mpc.cli import main

    assert main(["plot", str(run_dir), "--format", fmt, "--out", str(tmp_path)]) == 0
    files = sorted(tmp_path.iterdir())
    assert [f.name for f in files] == [f"{n}.{fmt}" for n in ("environment", "fit", "snapshot_1", "snapshot_2")]
    assert all(f.read_bytes().startswith(magic) for f in files)


def test_dpi_sets_the_png_size(run_dir: Path, tmp_path: Path) -> None:
    from formation_mpc.cli import main

    for dpi in (50, 100):
        assert main(["plot", str(run_dir), "--dpi", str(dpi), "--out", str(tmp_path / str(dpi))]) == 0
    with Image.open(tmp_path / "50" / "fit.png") as a, Image.open(tmp_path / "100" / "fit.png") as b:
        assert b.size[0] == pytest.approx(2 * a.size[0], abs=2)


def test_gap_figure_draws_one_line_per_checked_run_and_the_one_percent_line() -> None:
    from formation_mpc.viz.paper import gap_figure

    t = np.arange(1, 6) * 0.4
    checked = {"cycle_time": t, "optimality_gap": np.array([0.0, 1e-5, 0.02, 1e-3, 0.5])}
    unchecked = {"cycle_time": t, "optimality_gap": np.zeros(0)}
    fig = gap_figure({"a": checked, "b": unchecked})
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    labels = [line.get_label() for line in ax.get_lines()]
    assert labels == ["a (60% within 1 %)", "1 %"]
    np.testing.assert_allclose(ax.get_lines()[0].get_ydata(), [1e-12, 1e-5, 0.02, 1e-3, 0.5])
