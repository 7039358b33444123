"""The figure of a parameter sweep (`formation-mpc sweep`): formation error against each varied value."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import yaml
from matplotlib.figure import Figure

#: (summary key, axis label) of the figure's rows
METRICS = (
    ("formation_max_distance_m", "max formation error [m]"),
    ("formation_mean_distance_m", "mean formation error [m]"),
)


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


def sweep_figure(rows: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> Figure:
    """One column per varied key (seed excluded unless it is the only one), one row per metric of `METRICS`:
    every run as a dot (hollow: the last waypoint was not reached), the mean over the runs at each value as a
    line. Numeric values are placed on a number axis, others in the order given."""
    shown = [k for k in keys if k != "seed"] or list(keys) or ["seed"]
    fig = Figure(figsize=(3.6 * len(shown) + 0.6, 2.8 * len(METRICS) + 0.4), layout="constrained")
    axes = fig.subplots(len(METRICS), len(shown), squeeze=False)
    for c, key in enumerate(shown):
        texts = [str(r.get(key, "")) for r in rows]
        order = list(dict.fromkeys(t for t in texts if t != ""))
        nums = [_number(t) for t in order]
        numeric = all(n is not None for n in nums)
        pos = {
            t: (n if numeric and n is not None else float(j)) for j, (t, n) in enumerate(zip(order, nums, strict=True))
        }
        for r_i, (metric, label) in enumerate(METRICS):
            ax = axes[r_i][c]
            xs_f: list[float] = []
            ys_f: list[float] = []
            xs_h: list[float] = []
            ys_h: list[float] = []
            for row, t in zip(rows, texts, strict=True):
                if t == "":
                    continue
                y = _float(row.get(metric))
                (xs_f if _reached(row.get("final_waypoint_reached")) else xs_h).append(pos[t])
                (ys_f if _reached(row.get("final_waypoint_reached")) else ys_h).append(y)
            ax.plot(xs_f, ys_f, "o", color="C0", ms=5, label="reached the last waypoint")
            ax.plot(xs_h, ys_h, "o", mfc="none", color="C3", ms=5, label="did not reach it")
            means = []
            for t in order:
                ys = [_float(row.get(metric)) for row, tt in zip(rows, texts, strict=True) if tt == t]
                ys = [y for y in ys if math.isfinite(y)]
                means.append(sum(ys) / len(ys) if ys else math.nan)
            xs = sorted(range(len(order)), key=lambda j: pos[order[j]])
            ax.plot([pos[order[j]] for j in xs], [means[j] for j in xs], "-", color="0.4", lw=1, label="mean")
            if not numeric:
                ax.set_xticks([pos[t] for t in order], order, rotation=30, fontsize=7)
            ax.set_xlabel(key, fontsize=8)
            if c == 0:
                ax.set_ylabel(label, fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=6, loc="best")
    fig.suptitle(f"sweep: {len(rows)} runs", fontsize=9)
    return fig
