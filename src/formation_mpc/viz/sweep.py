"""Figures of parameter sweeps: formation error against each varied value (`formation-mpc sweep`), and the
sensitivity study's two weightings per variation (`formation-mpc reproduce --sensitivity`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import yaml
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

#: (summary key, axis label) of the sweep figure's rows
METRICS = (
    ("formation_max_distance_m", "max formation error [m]"),
    ("formation_mean_distance_m", "mean formation error [m]"),
)
#: panels per row before the figure wraps
MAX_COLUMNS = 4


def _number(text: Any) -> float | None:
    try:
        v = yaml.safe_load(str(text))
    except yaml.YAMLError:
        return None
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) else None


def _float(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _reached(v: Any) -> bool:
    return v is True or str(v).lower() == "true"


def _positions(order: Sequence[str]) -> tuple[dict[str, float], bool]:
    """x position of each value text: the number itself when all are numbers, else 0, 1, 2, ... in order."""
    nums = [_number(t) for t in order]
    if all(n is not None for n in nums):
        return {t: float(n) for t, n in zip(order, nums, strict=True) if n is not None}, True
    return {t: float(j) for j, t in enumerate(order)}, False


def _dots(ax: Axes, xs: Sequence[float], ys: Sequence[float], reached: Sequence[bool], color: str, label: str) -> None:
    """Filled where the run reached the last waypoint, hollow where it did not."""
    labelled = False
    for flag in (True, False):
        pts = [(x, y) for x, y, r in zip(xs, ys, reached, strict=True) if r == flag]
        if pts:
            px, py = zip(*pts, strict=True)
            ax.plot(px, py, "o", color=color, mfc=color if flag else "none", ms=5, label=None if labelled else label)
            labelled = True


def _grid(n_panels: int, rows_per_panel: int, width: float, height: float) -> tuple[Figure, list[list[Axes]]]:
    cols = min(MAX_COLUMNS, max(1, n_panels))
    blocks = -(-n_panels // cols)
    fig = Figure(figsize=(width * cols + 0.6, height * blocks * rows_per_panel + 0.5), layout="constrained")
    axes = fig.subplots(blocks * rows_per_panel, cols, squeeze=False)
    for k in range(n_panels, blocks * cols):  # unused panels of the last block
        for r in range(rows_per_panel):
            axes[(k // cols) * rows_per_panel + r][k % cols].set_visible(False)
    # panel k's rows: axes[(k // cols) * rows_per_panel + r][k % cols]
    panels = [
        [axes[(k // cols) * rows_per_panel + r][k % cols] for r in range(rows_per_panel)] for k in range(n_panels)
    ]
    return fig, panels


def sweep_figure(rows: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> Figure:
    """One panel per varied key (keys with one value, and seed unless nothing else varies, are left out), one
    row per metric of `METRICS`: every run as a dot (hollow: it did not reach the last waypoint) and the mean over
    the runs at each value as a line. Numeric values on a number axis, others in the order given."""

    def values(key: str) -> list[str]:
        return [t for t in dict.fromkeys(str(r.get(key, "")) for r in rows) if t != ""]

    shown = [k for k in keys if k != "seed" and len(values(k)) > 1]
    shown = shown or [k for k in keys if len(values(k)) > 1] or list(keys[:1]) or ["seed"]
    fig, panels = _grid(len(shown), len(METRICS), 3.6, 2.6)
    for key, axes in zip(shown, panels, strict=True):
        texts = [str(r.get(key, "")) for r in rows]
        order = values(key)
        pos, numeric = _positions(order)
        used = [(row, t) for row, t in zip(rows, texts, strict=True) if t != ""]
        for ax, (metric, label) in zip(axes, METRICS, strict=True):
            ys = [_float(row.get(metric)) for row, _ in used]
            _dots(ax, [pos[t] for _, t in used], ys, [_reached(row.get("final_waypoint_reached")) for row, _ in used],
                  "C0", "a run (hollow: did not reach the last waypoint)")  # fmt: skip
            means = []
            for t in order:
                at = [y for (_, tt), y in zip(used, ys, strict=True) if tt == t and math.isfinite(y)]
                means.append(sum(at) / len(at) if at else math.nan)
            line = sorted(zip((pos[t] for t in order), means, strict=True))
            if line:
                ax.plot(*zip(*line, strict=True), "-", color="0.4", lw=1, label="mean over the runs")
            if not numeric:
                ax.set_xticks([pos[t] for t in order], order, rotation=30, fontsize=7)
            else:
                ax.xaxis.set_major_locator(MaxNLocator(5))
            ax.set_xlabel(key, fontsize=8)
            ax.set_ylabel(label, fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    panels[0][0].legend(fontsize=6, loc="best")
    fig.suptitle(f"sweep: {len(rows)} runs", fontsize=9)
    return fig


def sensitivity_figure(rows: Sequence[Mapping[str, Any]], formation: str) -> Figure:
    """One panel per varied key of one formation's study: the max formation error of "leader only" and "all ones"
    at each value tried (hollow: the run did not reach the last waypoint), the baseline's as dashed lines.
    rows: the study's rows (`formation_mpc.sensitivity.COLUMNS`) with variation "KEY=VALUE" or "baseline"."""
    mine = [r for r in rows if r["formation"] == formation]
    base = next((r for r in mine if r["variation"] == "baseline"), None)
    keys = list(dict.fromkeys(str(r["variation"]).split("=", 1)[0] for r in mine if r["variation"] != "baseline"))
    fig, panels = _grid(max(1, len(keys)), 1, 3.4, 2.8)
    series = (("lo", "leader only", "C3"), ("ao", "all ones", "C0"))
    for key, (ax,) in zip(keys, panels, strict=False):
        at = [r for r in mine if str(r["variation"]).split("=", 1)[0] == key]
        order = [str(r["variation"]).split("=", 1)[1] for r in at]
        pos, numeric = _positions(order)
        for prefix, label, color in series:
            xs = [pos[t] for t in order]
            ys = [_float(r[f"{prefix}_max_m"]) for r in at]
            ax.plot(xs, ys, "-", color=color, lw=0.8, alpha=0.6)
            _dots(ax, xs, ys, [_reached(r[f"{prefix}_reached"]) for r in at], color, label)
            if base is not None:
                ax.axhline(_float(base[f"{prefix}_max_m"]), color=color, ls="--", lw=0.8)
        for r, t in zip(at, order, strict=True):
            ax.annotate("holds" if _reached(r["holds"]) else "fails", (pos[t], 0), xycoords=("data", "axes fraction"),
                        xytext=(0, 3), textcoords="offset points", ha="center", fontsize=6,
                        color="0.3" if _reached(r["holds"]) else "C3")  # fmt: skip
        if not numeric:
            ax.set_xticks([pos[t] for t in order], order, rotation=30, fontsize=7)
        else:
            ax.xaxis.set_major_locator(MaxNLocator(5))
        ax.set_xlabel(key, fontsize=8)
        ax.set_ylabel("max formation error [m]", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    if keys:
        panels[0][0].legend(fontsize=6, loc="upper right", title="dashed: baseline", title_fontsize=6)
    fig.suptitle(f"{formation}: the headline claim one setting at a time", fontsize=9)
    return fig
