"""`formation-mpc reproduce`: the paper's four trials of Sec. IV-B (line and GT; "leader only" and "all ones").

Writes per formation the Fig. 4 row and a Fig. 3-style picture, and in the output directory results.csv,
results.json and README.md with the table and the figures.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from formation_mpc.io import check_out_dir, load_run, violation_warning
from formation_mpc.runner import run_scenario

#: The trials: name → cost weights ρ = (obstacle, scale, formation, heading) of Sec. III-C.
TRIALS: dict[str, dict[str, float]] = {
    "leader-only": {"obstacle": 0.0, "scale": 0.0, "formation": 0.0, "heading": 1.0},
    "all-ones": {"obstacle": 1.0, "scale": 1.0, "formation": 1.0, "heading": 1.0},
}
#: Bar-chart labels of the trials (the paper's wording).
TRIAL_LABELS = {"leader-only": "leader only", "all-ones": "all ones"}
FORMATIONS = ("paper-line", "paper-gt")

#: results.csv columns and their meanings.
COLUMNS = {
    "formation": "built-in scenario",
    "trial": "leader-only: rho = (0,0,0,1); all-ones: rho = (1,1,1,1)",
    "weights": "rho = (obstacle, scale, formation, heading)",
    "mean_distance_m": "time average of the mean robust formation distance (Sec. IV-A) [m]",
    "max_distance_m": "max over the run of the max robust formation distance [m]",
    "mean_sq_error_m2": "time average of the mean squared robust formation error [m²]",
    "max_sq_error_m2": "max of the max squared robust formation error [m²]",
    "min_obstacle_clearance_m": "closest approach of an agent centre to an obstacle surface [m] (< 0: penetrated)",
    "final_waypoint_reached": "the leader reached the last waypoint",
    "max_disagreement": "max over switches and over θ components of max_i θ^i − min_i θ^i",
    "gap_median": "median over cycles of the relative gap of the switched θ to the cycle's team optimum",
    "gap_within_1pct": "fraction of cycles whose relative optimality gap is at most 1 %",
    "wall_time_s": "wall-clock time of the control loop [s]",
}

#: The numbers the paper states for these trials: (formation, trial) → {column: value}. Its Fig. 4 gives the
#: others only as bars; its text names the cut-off bar's value.
PAPER_VALUES: dict[tuple[str, str], dict[str, float]] = {("paper-line", "leader-only"): {"max_distance_m": 1.23}}

#: The columns of the terminal table (header → column or "paper_max"): fits 100 columns; the CSV has them all.
TERMINAL_COLUMNS = {
    "formation": "formation",
    "trial": "trial",
    "mean [m]": "mean_distance_m",
    "max [m]": "max_distance_m",
    "paper max": "paper_max",
    "clear [m]": "min_obstacle_clearance_m",
    "reached": "final_waypoint_reached",
    "disagree": "max_disagreement",
    "gap<=1%": "gap_within_1pct",
}


def trial_overrides(trial: str, duration: float | None = None) -> list[str]:
    """The scenario overrides (`--set` strings) of a trial, plus world.duration when given [s]."""
    if trial not in TRIALS:
        raise ValueError(f"trial must be one of {', '.join(TRIALS)}, got {trial!r}")
    out = [f"mpc.weights.{k}={v:g}" for k, v in TRIALS[trial].items()]
    return out + ([f"world.duration={duration:g}"] if duration is not None else [])


def _row(formation: str, trial: str, summary: dict[str, Any]) -> dict[str, Any]:
    w = TRIALS[trial]
    theta = [float(x) for x in summary["max_disagreement_theta"]]
    return {
        "formation": formation,
        "trial": trial,
        "weights": "(" + ",".join(f"{w[k]:g}" for k in ("obstacle", "scale", "formation", "heading")) + ")",
        "mean_distance_m": summary["formation_mean_distance_m"],
        "max_distance_m": summary["formation_max_distance_m"],
        "mean_sq_error_m2": summary["formation_mean_sq_error_m2"],
        "max_sq_error_m2": summary["formation_max_sq_error_m2"],
        "min_obstacle_clearance_m": summary["min_obstacle_clearance_m"],
        "final_waypoint_reached": bool(summary["final_waypoint_reached"]),
        "max_disagreement": max(theta) if theta else 0.0,
        "gap_median": summary.get("optimality_gap_median"),
        "gap_within_1pct": summary.get("optimality_gap_within_1pct"),
        "wall_time_s": summary["wall_time_s"],
    }


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    return str(v)


def paper_value(row: dict[str, Any], column: str) -> float | None:
    """The paper's stated value of a column for the row's formation and trial, if it states one."""
    return PAPER_VALUES.get((row["formation"], row["trial"]), {}).get(column)


def table_lines(rows: Sequence[dict[str, Any]], markdown: bool = False) -> list[str]:
    """The results as text lines: a Markdown table of every column if markdown, else the `TERMINAL_COLUMNS`
    aligned (at most 100 characters wide)."""
    if markdown:
        cols = list(COLUMNS)
        cells = [[_fmt(r[c]) for c in cols] for r in rows]
        return ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)] + ["| " + " | ".join(c) + " |" for c in cells]
    cols = list(TERMINAL_COLUMNS)

    def cell(r: dict[str, Any], key: str) -> str:
        if key == "paper_max":
            v = paper_value(r, "max_distance_m")
            return "-" if v is None else _fmt(v)
        return _fmt(r[key])

    cells = [[cell(r, TERMINAL_COLUMNS[c]) for c in cols] for r in rows]
    width = [max(len(c), *(len(x[i]) for x in cells)) if cells else len(c) for i, c in enumerate(cols)]
    return ["  ".join(c.ljust(w) for c, w in zip(line, width, strict=True)).rstrip() for line in [cols, *cells]]


def write_figures(formation_dir: Path, formation: str, fmt: str = "png", dpi: int = 150) -> list[Path]:
    """The figures of one formation from its trial runs in formation_dir/<trial>/, into formation_dir/figures:
    fig4_row (environment, two snapshots at 1/3 and 2/3 of the "all ones" run, bar chart with the paper's
    stated values), its panels (environment, snapshot_1, snapshot_2, bars), snapshots (both trials at those
    times), fig3_fit (at the largest distance to a commanded point in "all ones") and optimality_gap (both
    trials' gap to the cycle's team optimum at every switch); returns the paths."""
    from formation_mpc.progress import bar
    from formation_mpc.viz import paper as vp
    from formation_mpc.viz import save_figure

    runs = {t: load_run(formation_dir / t) for t in TRIALS}
    summaries = {t: json.loads((formation_dir / t / "summary.json").read_text()) for t in TRIALS}
    bars = [(TRIAL_LABELS[t], float(s["formation_max_distance_m"]), float(s["formation_mean_distance_m"]))
            for t, s in summaries.items()]  # fmt: skip
    paper = {TRIAL_LABELS[t]: (v.get("max_distance_m"), v.get("mean_distance_m"))
             for (f, t), v in PAPER_VALUES.items() if f == formation}  # fmt: skip
    arrays, meta = runs["all-ones"]
    r = vp.waypoint_radius(meta)
    links = vp.comm_range(meta)
    times = vp.snapshot_times(arrays)
    figs = formation_dir / "figures"

    def row() -> Any:
        fig = vp.fig4_row_figure(arrays, r, times, bars, paper, comm_range=links)
        fig.suptitle(f"{formation}: environment, snapshots of 'all ones' and the formation error of both trials")
        return fig

    both = {TRIAL_LABELS[t]: runs[t][0] for t in TRIALS}
    todo: list[tuple[str, Any]] = [("fig4_row", row), ("environment", lambda: vp.environment_figure(arrays, r))]
    todo += [(f"snapshot_{i}", lambda t=t: vp.snapshot_figure(arrays, t, r, comm_range=links))
             for i, t in enumerate(times, start=1)]  # fmt: skip
    todo += [("snapshots", lambda: vp.snapshots_figure(both, times, r, comm_range=links)),
             ("bars", lambda: vp.bars_figure(bars, paper)),
             ("fig3_fit", lambda: vp.fit_figure(arrays, vp.largest_naive_error_index(arrays))),
             ("optimality_gap", lambda: vp.gap_figure(both))]  # fmt: skip
    files = []
    with bar(len(todo), f"{formation} figures", unit=" figures") as shown:
        for name, make in todo:
            files.append(save_figure(make(), figs / f"{name}.{fmt}", dpi))
            shown.update(1)
    return files


def reproduce(
    out_dir: str | Path,
    duration: float | None = None,
    formations: Sequence[str] = FORMATIONS,
    verbose: bool = True,
    force: bool = False,
    fmt: str = "png",
    dpi: int = 150,
) -> list[dict[str, Any]]:
    """Run the paper's trials and write their figures, results.csv, results.json and README.md into out_dir;
    returns the rows (one per trial, keys `COLUMNS`). duration [s] shortens every run (for a quick check).
    An out_dir that already holds files needs force (else OutputExistsError, before any work). Figures are
    written as fmt (png, pdf, svg) at dpi."""
    out = Path(out_dir)
    if duration is not None and not (duration > 0 and math.isfinite(duration)):
        raise ValueError(f"duration must be a finite number of seconds > 0, got {duration!r}")
    check_out_dir(out, force)
    rows: list[dict[str, Any]] = []
    figures: dict[str, list[Path]] = {}
    n_runs, i = len(formations) * len(TRIALS), 0
    for formation in formations:
        for trial in TRIALS:
            i += 1
            if verbose:
                print(f"[{i}/{n_runs}] {formation} / {trial}", flush=True)
            summary, _ = run_scenario(formation, trial_overrides(trial, duration), out / formation / trial,
                                      force=True, label=f"{formation} {trial} ({i}/{n_runs})",
                                      check_optimality=True)  # fmt: skip
            warning = violation_warning(summary)
            if verbose and warning is not None:
                print(f"formation-mpc reproduce: {formation} / {trial}: {warning}", file=sys.stderr, flush=True)
            rows.append(_row(formation, trial, summary))
        figures[formation] = write_figures(out / formation, formation, fmt, dpi)
    _write_results(out, rows, figures, duration)
    if verbose:
        print("\n".join(table_lines(rows)))
        print(f"wrote {out / 'results.csv'}, {out / 'results.json'}, {out / 'README.md'}")
    return rows


def _write_results(
    out: Path, rows: list[dict[str, Any]], figures: dict[str, list[Path]], duration: float | None
) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(COLUMNS))
        w.writeheader()
        w.writerows(rows)
    (out / "results.json").write_text(json.dumps({"columns": COLUMNS, "rows": rows}, indent=1) + "\n")
    lines = [
        "# The paper's trials (Sec. IV-B, Fig. 4)",
        "",
        'Line and GT formations, each with "leader only" ρ = (0,0,0,1) and "all ones" ρ = (1,1,1,1)'
        + (f", every run cut to {duration:g} s." if duration is not None else "."),
        "Distances are the robust similarity-fit measure of Sec. IV-A. Regenerate with `formation-mpc reproduce`.",
        "",
        *table_lines(rows, markdown=True),
        "",
        "Columns: " + "; ".join(f"`{k}`: {v}" for k, v in COLUMNS.items()) + ".",
        "",
    ]
    for formation, files in figures.items():
        lines += [f"## {formation}", ""]
        lines += [f"![{p.stem}]({p.relative_to(out).as_posix()})" for p in files if p.stem in ("fig4_row", "fig3_fit")]
        lines += ["", "Panels: " + ", ".join(f"[{p.stem}]({p.relative_to(out).as_posix()})" for p in files), ""]
    (out / "README.md").write_text("\n".join(lines))
