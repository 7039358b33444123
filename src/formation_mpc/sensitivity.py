"""`formation-mpc reproduce --sensitivity`: does the paper's headline result hold near the built-in settings?

The claim (Sec. IV-B): with the weights "all ones" ρ = (1,1,1,1) the team keeps its formation better than with
"leader only" ρ = (0,0,0,1): a smaller max AND a smaller mean robust formation error, and both runs reach the
last waypoint. The study varies one setting at a time around each formation's built-in (`NEIGHBOURHOOD`), runs
both weightings per variation as one parameter sweep per formation (`formation_mpc.sweep`, in parallel and
resumable) and writes per variation whether the claim holds, and per formation the fraction where it does.

Files in the output directory: `<formation>/` (the sweep: runs/, sweep.csv, sweep.png), `sensitivity.csv` (one
row per formation and variation, columns `COLUMNS`), `sensitivity.json` (the rows, the fractions and the
neighbourhood that was run) and `sensitivity-<formation>.png` (both weightings' max error per variation).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from formation_mpc.errors import UsageError
from formation_mpc.reproduce import FORMATIONS, TRIALS, trial_overrides
from formation_mpc.sweep import SweepPoint, run_sweep, validate_points

#: The neighbourhood of the study: dotted scenario key (as `--set` takes it) → the values tried, one at a time,
#: each replacing the built-in's value of that key alone (the built-in itself is always run, as "baseline").
#: Around the built-ins' k_track 1.5, horizon 4.0 s, 10 of 40 rounds agreement-only, tracking steps with
#: damping 0.3 (the fraction of the tracked Newton step taken each round) and a 2.0 m range,
#: roughly ±20 % (the horizon by whole δ_execute). `seed` varies the start headings (`VARIATION_EXTRAS`). Edit
#: this mapping (or pass `neighbourhood=`, or `--vary KEY=V1,V2` on the command line) to change the study; a key
#: the scenario does not know is a one-line error before anything runs.
NEIGHBOURHOOD: dict[str, tuple[Any, ...]] = {
    "agents.limits.k_track": (1.2, 1.8),
    "mpc.horizon": (3.2, 4.8),
    "optimizer.agreement_rounds": (8, 12),
    "optimizer.tracking_damping": (0.24, 0.36),
    "graph.range": (1.8, 2.5),
    "seed": (1, 2, 3),
}

#: Overrides added to every variation of a key. The built-ins start exactly on the formation without noise, so a
#: seed alone would change nothing: with these each seed draws the start headings (std 0.1 rad). Positions stay
#: on the formation, so the start adds no formation error that both weightings would share.
VARIATION_EXTRAS: dict[str, tuple[str, ...]] = {
    "seed": ("agents.initial_noise=[0.0, 0.1]",),
}

#: sensitivity.csv columns and their meanings ("lo": leader only, "ao": all ones)
COLUMNS = {
    "formation": "built-in scenario",
    "variation": "the one setting changed from the built-in (KEY=VALUE), or baseline",
    "lo_max_m": "leader only: max robust formation error [m]",
    "lo_mean_m": "leader only: mean robust formation error [m]",
    "lo_reached": "leader only: the last waypoint was reached",
    "ao_max_m": "all ones: max robust formation error [m]",
    "ao_mean_m": "all ones: mean robust formation error [m]",
    "ao_reached": "all ones: the last waypoint was reached",
    "holds": "all ones has the smaller max and the smaller mean error, and both runs reached the last waypoint",
}

BASELINE = "baseline"


def variations(
    neighbourhood: Mapping[str, Sequence[Any]] = NEIGHBOURHOOD,
    extras: Mapping[str, Sequence[str]] = VARIATION_EXTRAS,
) -> dict[str, tuple[tuple[str, str], ...]]:
    """name → the (key, value text) overrides of each variation, the baseline (none) first."""
    out: dict[str, tuple[tuple[str, str], ...]] = {BASELINE: ()}
    for key, values in neighbourhood.items():
        extra = tuple(_pair(e) for e in extras.get(key, ()))
        for v in values:
            text = v if isinstance(v, str) else json.dumps(v)
            out[f"{key}={text}"] = ((key, text), *extra)
    return out


def _pair(override: str) -> tuple[str, str]:
    key, _, value = override.partition("=")
    return key.strip(), value.strip()


def study_points(names: dict[str, tuple[tuple[str, str], ...]]) -> tuple[list[SweepPoint], list[tuple[str, str]]]:
    """The sweep's runs of `variations(...)`: each variation once per trial (its weights, then the variation's
    overrides), and (variation, trial) of each run."""
    points, which = [], []
    for name, values in names.items():
        for trial in TRIALS:
            weights = tuple(_pair(o) for o in trial_overrides(trial))
            label = f"{name}-{trial}"
            points.append(SweepPoint((*weights, *values), label=label))
            which.append((name, trial))
    return points, which


def claim_holds(lo: Mapping[str, Any] | None, ao: Mapping[str, Any] | None) -> bool:
    """The headline claim for one variation from the two runs' summaries (None: the run did not finish)."""
    if lo is None or ao is None:
        return False
    try:
        lo_max, lo_mean = float(lo["formation_max_distance_m"]), float(lo["formation_mean_distance_m"])
        ao_max, ao_mean = float(ao["formation_max_distance_m"]), float(ao["formation_mean_distance_m"])
    except (KeyError, TypeError, ValueError):
        return False
    reached = bool(lo["final_waypoint_reached"]) and bool(ao["final_waypoint_reached"])
    return reached and ao_max < lo_max and ao_mean < lo_mean


def _row(formation: str, name: str, lo: Mapping[str, Any] | None, ao: Mapping[str, Any] | None) -> dict[str, Any]:
    def get(s: Mapping[str, Any] | None, key: str) -> Any:
        return None if s is None else s.get(key)

    return {
        "formation": formation,
        "variation": name,
        "lo_max_m": get(lo, "formation_max_distance_m"),
        "lo_mean_m": get(lo, "formation_mean_distance_m"),
        "lo_reached": get(lo, "final_waypoint_reached"),
        "ao_max_m": get(ao, "formation_max_distance_m"),
        "ao_mean_m": get(ao, "formation_mean_distance_m"),
        "ao_reached": get(ao, "final_waypoint_reached"),
        "holds": claim_holds(lo, ao),
    }


def fractions(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """formation → the fraction of its variations (baseline included) where the claim holds."""
    out: dict[str, float] = {}
    for f in dict.fromkeys(r["formation"] for r in rows):
        mine = [r for r in rows if r["formation"] == f]
        out[f] = sum(bool(r["holds"]) for r in mine) / len(mine)
    return out


def _cell(v: Any, width: int) -> str:
    if v is None:
        text = "-"
    elif isinstance(v, bool):
        text = "yes" if v else "NO"
    elif isinstance(v, float):
        text = f"{v:.4f}" if math.isfinite(v) else str(v)
    else:
        text = str(v)
    return text if len(text) <= width else text[: width - 1] + "~"


#: the terminal table: (column, header, width); 98 characters with the separators
_TABLE = (
    ("formation", "formation", 10),
    ("variation", "variation", 30),
    ("lo_max_m", "LO max", 7),
    ("lo_mean_m", "LO mean", 7),
    ("lo_reached", "LO wp", 5),
    ("ao_max_m", "AO max", 7),
    ("ao_mean_m", "AO mean", 7),
    ("ao_reached", "AO wp", 5),
    ("holds", "holds", 5),
)


def table_lines(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The study as a terminal table (at most 100 columns) and one line per formation with its fraction."""
    lines = [" ".join(h.ljust(w) for _, h, w in _TABLE).rstrip()]
    for r in rows:
        lines.append(" ".join(_cell(r[c], w).ljust(w) for c, _, w in _TABLE).rstrip())
    lines.append("LO: leader only rho = (0,0,0,1), AO: all ones rho = (1,1,1,1); errors in m; wp: reached the last")
    for f, x in fractions(rows).items():
        n = sum(1 for r in rows if r["formation"] == f)
        lines.append(f"{f}: the claim holds in {round(x * n)} of {n} variations ({100 * x:.0f} %)")
    return lines


def sensitivity(
    out_dir: str | Path,
    neighbourhood: Mapping[str, Sequence[Any]] = NEIGHBOURHOOD,
    *,
    extras: Mapping[str, Sequence[str]] = VARIATION_EXTRAS,
    formations: Sequence[str] = FORMATIONS,
    jobs: int = 1,
    duration: float | None = None,
    scheduler: str | None = None,
    force: bool = False,
    report: Callable[[str], None] | None = print,
) -> list[dict[str, Any]]:
    """Run the study into out_dir and write sensitivity.csv and sensitivity.json; returns the rows (`COLUMNS`).

    Every run of every formation is validated before the first starts (SweepError, one line). duration [s] cuts
    every run (a quick check: too short to reach the last waypoint, so the claim fails). A rerun with the same
    arguments resumes: finished runs are kept.
    """
    out = Path(out_dir)
    if duration is not None and not (duration > 0 and math.isfinite(duration)):
        raise UsageError(f"duration must be a finite number of seconds > 0, got {duration!r}")
    names = variations(neighbourhood, extras)
    points, which = study_points(names)
    base = [f"world.duration={duration:g}"] if duration is not None else []
    for formation in formations:  # every formation's runs are checked before any runs
        validate_points(formation, points, base)
    rows: list[dict[str, Any]] = []
    for formation in formations:
        result = run_sweep(formation, points=points, jobs=jobs, out=out / formation, scheduler=scheduler,
                           overrides=base, force=force, report=report)  # fmt: skip
        done = {int(r["index"]): r for r in result.rows}  # each row holds its run's summary numbers
        for name in names:
            lo = next((done.get(i) for i, w in enumerate(which) if w == (name, "leader-only")), None)
            ao = next((done.get(i) for i, w in enumerate(which) if w == (name, "all-ones")), None)
            rows.append(_row(formation, name, lo, ao))
    _write(out, rows, names)
    figures = write_figures(out, rows, formations)
    if report is not None:
        report("\n".join(table_lines(rows)))
        report(f"wrote {out / 'sensitivity.csv'}, {out / 'sensitivity.json'}, " + ", ".join(map(str, figures)))
    return rows


def write_figures(out: Path, rows: Sequence[Mapping[str, Any]], formations: Sequence[str]) -> list[Path]:
    """sensitivity-<formation>.png per formation (`viz.sweep.sensitivity_figure`), each written atomically."""
    from formation_mpc.viz.sweep import sensitivity_figure

    files = []
    for formation in formations:
        path = out / f"sensitivity-{formation}.png"
        tmp = out / f".{path.name}.{os.getpid()}.tmp"
        sensitivity_figure(rows, formation).savefig(tmp, dpi=110, format="png")
        os.replace(tmp, path)
        files.append(path)
    return files


def _write(out: Path, rows: list[dict[str, Any]], names: Mapping[str, Any]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f".sensitivity.csv.{os.getpid()}.tmp"
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(COLUMNS))
        w.writeheader()
        w.writerows({k: ("" if v is None else v) for k, v in r.items()} for r in rows)
    os.replace(tmp, out / "sensitivity.csv")
    data = {
        "claim": COLUMNS["holds"],
        "columns": COLUMNS,
        "rows": rows,
        "fraction_holds": fractions(rows),
        "variations": {k: [f"{a}={b}" for a, b in v] for k, v in names.items()},
    }
    tmp = out / f".sensitivity.json.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, out / "sensitivity.json")
