"""Run files a user can open: `run.npz` (arrays), `run.json` (resolved scenario, seed, versions, command line),
`summary.json`.

Load a run in one line: ``np.load("out/run.npz")``; the array names and shapes are in the README. Files are
written atomically (a temporary file renamed into place), and a folder that already holds files is written
into only when asked (`check_out_dir`).
"""

from __future__ import annotations

import json
import math
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from datetime import datetime
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _dist_version
from pathlib import Path
from typing import Any

import numpy as np

from formation_mpc import __version__
from formation_mpc.errors import UsageError
from formation_mpc.metrics import (
    closest_pair,
    formation_error,
    min_clearance,
    near_collision_distance,
    outside_bounds,
    pairs_within,
)
from formation_mpc.result import RunResult
from formation_mpc.runlog import RunView, memory_view

#: Distributions whose versions can change a run's numbers (run.json "versions"; missing ones are left out).
RESULT_DEPENDENCIES = ("numpy", "numba", "llvmlite", "scipy", "pyyaml", "eclipse-zenoh", "rosbags")

#: agent-samples (logged steps × agents) the robust formation measure of a summary uses at most
MAX_FIT_SAMPLES = 200_000

SUMMARY_KEYS = {
    "simulated_time_s": "simulated time at the end of the run [s]",
    "cycles": "MPC cycles (switches) executed",
    "final_waypoint_reached": "whether the leader reached the last waypoint",
    "waypoints_reached": "how many waypoints the leader reached",
    "min_obstacle_clearance_m": "closest approach of an agent centre to an obstacle surface [m] (< 0: hit; null: none)",
    "min_agent_separation_m": "closest approach between two agents' centres over the run [m]",
    "closest_pair": "the two agents of that closest approach",
    "max_disagreement_theta": "max over switches of max_i θ^i_c − min_i θ^i_c, per component (Ψ, γ, v_l, ω_l)",
    "max_disagreement_leader": "max over switches of the leader-pose estimate spread [m, rad]",
    "formation_mean_distance_m": "time average of the mean robust formation error (Sec. IV-A) [m]; every logged step "
    "up to MAX_FIT_SAMPLES agent-samples, else evenly spaced steps",
    "formation_max_distance_m": "maximum over the run of the max robust formation error [m]",
    "formation_mean_sq_error_m2": "time average of the mean squared robust formation error [m²]",
    "formation_max_sq_error_m2": "maximum of the max squared robust formation error [m²]",
    "naive_mean_distance_m": "time average of the mean distance to the commanded desired points [m]",
    "naive_max_distance_m": "maximum distance to a commanded desired point [m]",
    "optimality_gap_median": "median over cycles of the relative gap (J_team(θ switched) − J*)/max(J*, ε) to the "
    "centralized optimum of the same cycle problem (null unless checked: --check-optimality, reproduce)",
    "optimality_gap_max": "max over cycles of that gap (null unless checked)",
    "optimality_gap_within_1pct": "fraction of cycles whose gap is at most 0.01 (null unless checked)",
    "closest_pair_time_s": "when that closest approach happened [s]",
    "wall_time_s": "wall-clock time of the control loop (the cycles, without the post-processing) [s]",
    "post_time_s": "wall-clock time of the post-processing: clearances, separations, the formation measure and "
    "writing the files [s]",
    "real_time_factor": "simulated seconds per wall second of the control loop",
    "partial": "true if the run did not end (interrupted, killed, a full disk, a failed recorder): the numbers "
    "cover the part that was logged",
    "near_collision_distance_m": "the distance between two robots' centres under which they count as a "
    "near-collision [m]: safety.min_distance, else 2 × safety.radius",
    "near_collision_steps": "logged steps in which two robots' centres were closer than near_collision_distance_m",
    "near_collision_pairs": "robot pairs that came closer than near_collision_distance_m at some logged step",
    "near_collision_first_time_s": "the first time two robots were that close [s] (null: never)",
    "boundary_violation_steps": "logged steps with a robot's centre outside world.bounds (null: no bounds)",
    "boundary_violation_robots": "robots whose centre left world.bounds at some logged step (null: no bounds)",
    "boundary_violation_first_time_s": "the first time a robot's centre was outside world.bounds [s] (null: never)",
    "violations": "the details, at most MAX_LISTED of each: near_collisions (the closest pairs: pair, first_time_s, "
    "steps, min_distance_m, min_time_s) and boundary (the first robots out: robot, first_time_s, steps, "
    "max_outside_m)",
    "dead_robots": "robots whose node died (no pose heard for the last cycles of a launch): the formation and "
    "naive measures leave their frozen poses out",
}

#: At most this many near-collision pairs and boundary-violating robots are listed in summary.json
#: ("violations"; the worst pairs, the earliest robots); the counts cover all of them.
MAX_LISTED = 20

#: Agent-samples per chunk of the robust formation measure (one progress step).
_FIT_CHUNK = 20_000


def _time_average(x: np.ndarray, times: np.ndarray) -> float:
    if times.shape[0] < 2:
        return float(x.mean())
    return float(np.sum(0.5 * (x[1:] + x[:-1]) * np.diff(times)) / (times[-1] - times[0]))


def _robust_summary(
    view: RunView, keep: np.ndarray, stride: int, progress: Callable[[int, int], None] | None
) -> dict[str, float]:
    """`formation_error(positions, tau, times).summary()` of the agents `keep` at every stride-th logged step,
    computed in chunks of logged steps (each step's fit is independent of the others, so memory stays bounded
    and progress(done, total) can be reported in between)."""
    times = view.time[::stride]
    n_t = times.shape[0]
    tau = view.tau[keep]
    step = max(1, _FIT_CHUNK // max(1, keep.size))
    mean_d, mean_sq, max_d, max_sq, done = [], [], -np.inf, -np.inf, 0
    for block in view.steps(["poses"], stride):
        pos = block["poses"][:, keep, :2]
        for a in range(0, pos.shape[0], step):
            d = formation_error(pos[a : a + step], tau).distance
            mean_d.append(d.mean(axis=1))
            mean_sq.append((d**2).mean(axis=1))
            max_d, max_sq = max(max_d, float(d.max())), max(max_sq, float((d**2).max()))
            done += d.shape[0]
            if progress is not None:
                progress(done, n_t)
    return {"mean_distance": _time_average(np.concatenate(mean_d), times), "max_distance": max_d,
            "mean_sq_error": _time_average(np.concatenate(mean_sq), times), "max_sq_error": max_sq}  # fmt: skip


def _naive_summary(view: RunView, keep: np.ndarray) -> dict[str, float]:
    """`naive_error(positions, desired, times).summary()` of the agents `keep`, chunk by chunk."""
    mean_d, max_d = [], -np.inf
    for block in view.steps(["poses", "desired"], 1):
        d = np.linalg.norm(block["poses"][:, keep, :2] - block["desired"][:, keep], axis=-1)
        mean_d.append(d.mean(axis=1))
        max_d = max(max_d, float(d.max()))
    return {"mean_distance": _time_average(np.concatenate(mean_d), view.time), "max_distance": max_d}


def _min_clearance(view: RunView) -> float:
    if view.min_clearance is not None and view.min_clearance.shape == view.time.shape:
        return float(view.min_clearance.min()) if view.min_clearance.size else math.inf  # logged per step
    out = math.inf
    for block in view.steps(["poses"], 1):
        out = min(out, min_clearance(block["poses"][:, :, :2], view.obstacles))
    return out


def _boundary_violations(view: RunView, bounds: Any) -> dict[str, Any]:
    """Logged steps with a robot centre outside world.bounds, and per robot that left: its first time, its steps
    outside and how far out it went; None values without bounds."""
    if not (isinstance(bounds, list | tuple) and len(bounds) == 4):
        return {"boundary_violation_steps": None, "boundary_violation_robots": None,
                "boundary_violation_first_time_s": None, "boundary": []}  # fmt: skip
    n = view.n_agents
    first = np.full(n, np.nan)
    steps_out = np.zeros(n, dtype=np.int64)
    worst = np.zeros(n)
    n_steps = 0
    for block in view.steps(["poses", "time"], 1):
        out = outside_bounds(block["poses"][:, :, :2], bounds)  # (Tc, N)
        hit = out > 0.0
        n_steps += int(hit.any(axis=1).sum())
        steps_out += hit.sum(axis=0)
        worst = np.maximum(worst, out.max(axis=0, initial=0.0))
        new = np.isnan(first) & hit.any(axis=0)
        first[new] = block["time"][np.argmax(hit[:, new], axis=0)]
    robots = np.flatnonzero(steps_out)
    listed = sorted(robots.tolist(), key=lambda j: (first[j], j))[:MAX_LISTED]
    return {
        "boundary_violation_steps": n_steps,
        "boundary_violation_robots": int(robots.size),
        "boundary_violation_first_time_s": float(np.nanmin(first)) if robots.size else None,
        "boundary": [
            {
                "robot": int(j),
                "first_time_s": float(first[j]),
                "steps": int(steps_out[j]),
                "max_outside_m": float(worst[j]),
            }
            for j in listed
        ],
    }


def _near_collisions(view: RunView, d_min: float) -> dict[str, Any]:
    """Logged steps with two robot centres closer than d_min, and per such pair: its first time, its steps and
    its closest approach (with when). Only the steps whose closest pair is under d_min are searched."""
    sep = view.min_separation
    close = sep < d_min
    n_steps = int(close.sum())
    pairs: dict[tuple[int, int], list[float]] = {}  # (i, j) → [first time, steps, min distance, its time]
    if n_steps:
        start = 0
        for block in view.steps(["poses", "time"], 1):
            rows = block["time"].shape[0]
            for k in np.flatnonzero(close[start : start + rows]):
                t = float(block["time"][k])
                ij, d = pairs_within(block["poses"][k, :, :2], d_min)
                for (i, j), dd in zip(ij.tolist(), d.tolist(), strict=True):
                    rec = pairs.get((i, j))
                    if rec is None:
                        pairs[(i, j)] = [t, 1, dd, t]
                    else:
                        rec[1] += 1
                        if dd < rec[2]:
                            rec[2], rec[3] = dd, t
            start += rows
    listed = sorted(pairs.items(), key=lambda kv: (kv[1][2], kv[1][0]))[:MAX_LISTED]
    return {
        "near_collision_distance_m": float(d_min),
        "near_collision_steps": n_steps,
        "near_collision_pairs": len(pairs),
        "near_collision_first_time_s": float(view.time[np.argmax(close)]) if n_steps else None,
        "near_collisions": [
            {"pair": [i, j], "first_time_s": r[0], "steps": int(r[1]), "min_distance_m": r[2], "min_time_s": r[3]}
            for (i, j), r in listed
        ],
    }


def summarize(
    result: RunResult | RunView,
    loop_time: float | None = None,
    progress: Callable[[int, int], None] | None = None,
    exclude: Sequence[int] = (),
) -> dict[str, Any]:
    """The end-of-run numbers (keys and meanings in `SUMMARY_KEYS`), in bounded memory (chunks of logged steps).

    result: a `RunResult` or a folder's chunks (`runlog.run_view`); loop_time [s]: wall time of the control loop
    alone (default: the result's wall_time); progress(done, total) is called while the robust formation measure
    runs over the logged steps; exclude: agents left out of the formation measures (robots that died: their
    frozen poses are not the team's formation), listed as dead_robots.
    """
    view = result if isinstance(result, RunView) else memory_view(result)
    n = view.n_agents
    dead = sorted({int(i) for i in exclude if 0 <= int(i) < n})
    keep = np.setdiff1d(np.arange(n), dead)
    if keep.size < min(2, n):  # too few survivors for a formation: measure everyone
        keep = np.arange(n)
    # the robust fit costs O(pairs × N) per logged step: for big teams use evenly spaced steps only
    stride = max(1, -(-view.time.shape[0] * keep.size // MAX_FIT_SAMPLES))
    fe = _robust_summary(view, keep, stride, progress)
    ne = _naive_summary(view, keep)
    sep = view.min_separation
    k = int(np.argmin(sep))
    d, i, j = closest_pair(view.row(k, "poses")[:, :2])
    t_end = float(view.time[-1])
    cyc = view.cycles
    n_cycles = int(cyc["cycle_time"].shape[0])
    wp_reached = int(cyc["waypoint_index"][-1]) + (1 if view.reached else 0) if n_cycles else 0
    wall = float(loop_time) if loop_time is not None else float(view.wall_time)
    out = {
        "simulated_time_s": t_end,
        "cycles": n_cycles,
        "final_waypoint_reached": bool(view.reached),
        "waypoints_reached": wp_reached,
        "min_obstacle_clearance_m": _min_clearance(view),
        "min_agent_separation_m": float(d),
        "closest_pair": [int(i), int(j)],
        "closest_pair_time_s": float(view.time[k]),
        "max_disagreement_theta": cyc["theta_spread"].max(axis=0).tolist() if n_cycles else [0.0] * 4,
        "max_disagreement_leader": cyc["leader_spread"].max(axis=0).tolist() if n_cycles else [0.0, 0.0],
        "formation_mean_distance_m": fe["mean_distance"],
        "formation_max_distance_m": fe["max_distance"],
        "formation_mean_sq_error_m2": fe["mean_sq_error"],
        "formation_max_sq_error_m2": fe["max_sq_error"],
        "naive_mean_distance_m": ne["mean_distance"],
        "naive_max_distance_m": ne["max_distance"],
        **_gap_summary(cyc["optimality_gap"]),
        "wall_time_s": wall,
        "post_time_s": None,
        "real_time_factor": t_end / wall if wall > 0 else math.inf,
        "partial": bool(view.partial),
        "dead_robots": [int(x) for x in dead],
    }
    near = _near_collisions(view, near_collision_distance(view.scenario))
    wall_hits = _boundary_violations(view, (view.scenario.get("world") or {}).get("bounds"))
    out["violations"] = {"near_collisions": near.pop("near_collisions"), "boundary": wall_hits.pop("boundary")}
    out.update(near)
    out.update(wall_hits)
    return {k: _jsonable(v) for k, v in out.items()}


def violation_warning(summary: dict[str, Any]) -> str | None:
    """One line about a summary's near-collisions and boundary violations, or None when it has neither."""
    parts = []
    if summary.get("near_collision_steps"):
        closest = (summary.get("violations") or {}).get("near_collisions") or [{}]
        pair, d = closest[0].get("pair"), closest[0].get("min_distance_m")
        worst = f"; closest: robots {pair[0]} and {pair[1]} at {d:.3f} m" if pair and d is not None else ""
        parts.append(f"{summary.get('near_collision_pairs', 0)} robot pair(s) closer than "
                     f"{summary['near_collision_distance_m']:.3f} m in {summary['near_collision_steps']} logged "
                     f"step(s), first at t = {summary['near_collision_first_time_s']:.2f} s{worst}")  # fmt: skip
    if summary.get("boundary_violation_steps"):
        parts.append(f"{summary['boundary_violation_robots']} robot(s) outside world.bounds in "
                     f"{summary['boundary_violation_steps']} logged step(s), first at t = "
                     f"{summary['boundary_violation_first_time_s']:.2f} s")  # fmt: skip
    if not parts:
        return None
    return "warning: " + "; and ".join(parts) + " (summary.json: violations)"


def _gap_summary(gap: np.ndarray) -> dict[str, float | None]:
    if gap.size == 0:
        return {"optimality_gap_median": None, "optimality_gap_max": None, "optimality_gap_within_1pct": None}
    return {
        "optimality_gap_median": float(np.median(gap)),
        "optimality_gap_max": float(gap.max()),
        "optimality_gap_within_1pct": float(np.mean(gap <= 0.01)),
    }


def _jsonable(v: Any) -> Any:
    # JSON has no inf or NaN: a clearance with no obstacles (inf) or an undefined number is null
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def dependency_versions() -> dict[str, str]:
    """Versions of the installed distributions that can change a run's numbers (`RESULT_DEPENDENCIES`)."""
    out = {}
    for name in RESULT_DEPENDENCIES:
        try:
            out[name] = _dist_version(name)
        except PackageNotFoundError:
            continue
    return out


def source_commit() -> dict[str, Any] | None:
    """{"commit": hash, "dirty": bool} of the git checkout the package runs from, or None (an installed wheel,
    no git, or files not tracked there)."""
    here = Path(__file__).resolve().parent
    try:

        def git(*a: str) -> str:
            return subprocess.run(["git", "-C", str(here), *a], capture_output=True, text=True, timeout=5,
                                  check=True).stdout.strip()  # fmt: skip

        git("ls-files", "--error-unmatch", "io.py")  # fails outside a checkout that tracks this file
        return {"commit": git("rev-parse", "HEAD"), "dirty": bool(git("status", "--porcelain", "--", "."))}
    except (OSError, subprocess.SubprocessError):
        return None


def run_metadata(command: Sequence[str] | None = None) -> dict[str, Any]:
    """What made a run: package version, Python, platform, dependency versions, the command line (default
    sys.argv) and the git commit of the sources when there is one."""
    argv = list(command) if command is not None else [Path(sys.argv[0]).name, *sys.argv[1:]]
    return {
        "formation_mpc_version": __version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "numpy": np.__version__,
        "versions": dependency_versions(),
        "command": shlex.join(argv),
        "git": source_commit(),
        "created": datetime.now().astimezone().isoformat(timespec="seconds"),
    }


def default_out_dir(name: str, root: Path = Path("results")) -> Path:
    """A new folder for a run: root/<name>-<YYYYmmdd-HHMMSS>, with -2, -3, ... if that exists already."""
    base = root / f"{name}-{datetime.now():%Y%m%d-%H%M%S}"
    path, k = base, 2
    while path.exists():
        path, k = base.with_name(f"{base.name}-{k}"), k + 1
    return path


class OutputExistsError(UsageError):
    """The output folder already holds files and --force was not given (the CLI prints one line, exit 2)."""


def check_out_dir(out: Path, force: bool) -> None:
    """Raise OutputExistsError if out is a file, or a folder with anything in it and not force."""
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"output {str(out)!r} is a file, not a folder; choose another --out")
    if not force and out.is_dir() and any(out.iterdir()):
        raise OutputExistsError(f"output folder {str(out)!r} already holds files; pass --force to write into it "
                                "(its run files are replaced) or choose another --out")  # fmt: skip


def write_atomic(path: Path, write: Callable[[Any], None], binary: bool = False) -> None:
    """Write path through write(file) into a temporary file next to it, then rename it into place."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it private; the file gets the usual mode
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, obj: Any) -> None:
    """Write obj as indented JSON to path, atomically."""
    write_atomic(path, lambda f: f.write(json.dumps(obj, indent=1) + "\n"))


def write_run(
    out: Path,
    result: RunResult,
    scenario: dict[str, Any],
    seed: int,
    extra: dict | None = None,
    *,
    loop_time: float | None = None,
    loop_end: float | None = None,
    command: Sequence[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
    exclude: Sequence[int] = (),
) -> dict:
    """Write run.npz, run.json, summary.json and last manifest.json into out (created), each atomically; returns
    the summary.

    loop_time [s]: wall time of the control loop (for the real-time factor; default the result's own);
    loop_end: time.perf_counter() when the loop ended (post_time_s counts from there, else from this call);
    command: the command line recorded in run.json (default sys.argv); progress(done, total), exclude: see
    `summarize`. A result whose meta says "partial" is written as a partial run.
    """
    from formation_mpc.runlog import CHUNK_DIR, MANIFEST, write_manifest

    t_post = loop_end if loop_end is not None else time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST).unlink(missing_ok=True)  # no manifest names a mix of this run's files and another's
    partial = bool(result.meta.get("partial", False) or (extra or {}).get("partial", False))
    write_atomic(out / "run.npz", lambda f: np.savez(f, **result.arrays()), binary=True)  # type: ignore[arg-type]
    meta = {
        **run_metadata(command),
        "seed": seed,
        "scenario": scenario,
        "files": {"arrays": "run.npz", "summary": "summary.json", "manifest": MANIFEST},
        **(extra or {}),
        "partial": partial,
    }
    write_json(out / "run.json", meta)
    summary = summarize(result, loop_time=loop_time, progress=progress, exclude=exclude)
    summary["partial"] = partial
    summary["post_time_s"] = time.perf_counter() - t_post
    write_json(out / "summary.json", summary)
    write_manifest(out, complete=not partial)
    import shutil

    shutil.rmtree(out / CHUNK_DIR, ignore_errors=True)
    return summary


def is_run_dir(run_dir: Path) -> bool:
    """Whether run_dir holds a run: final files (run.npz and run.json) or the chunks of one (partial)."""
    from formation_mpc.runlog import has_chunks

    p = Path(run_dir)
    return has_chunks(p) or ((p / "run.npz").is_file() and (p / "run.json").is_file())


def load_run(run_dir: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays of run.npz, metadata of run.json) of a run directory; meta["partial"] is True for a run that did
    not end. A folder with a manifest is read from its final files (RunFileError if they do not match it), one
    with chunks (a run going on, or killed) from its chunks, an older folder from run.npz and run.json."""
    from formation_mpc.runlog import ChunkedRun, has_chunks, read_manifest

    run_dir = Path(run_dir)
    manifest = read_manifest(run_dir)
    if manifest is None and has_chunks(run_dir):
        run = ChunkedRun(run_dir)
        if run.time.shape[0] == 0:
            from formation_mpc.errors import RunFileError

            raise RunFileError(f"{str(run_dir)!r}: the run's log holds no logged step yet")
        return run.arrays(), {**run.meta, "partial": not run.complete}
    with np.load(run_dir / "run.npz") as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads((run_dir / "run.json").read_text())
    if isinstance(meta, dict):
        meta["partial"] = bool(meta.get("partial", False) or (manifest is not None and not manifest["complete"]))
    return arrays, meta


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


#: The arrays of run.npz by name: their shapes in the letters T (logged steps), N (agents), C (cycles),
#: M (obstacles), W (waypoints) and fixed sizes.
RUN_SHAPES: dict[str, tuple[str | int, ...]] = {
    "time": ("T",),
    "poses": ("T", "N", 3),
    "inputs": ("T", "N", 2),
    "desired": ("T", "N", 2),
    "cycle_time": ("C",),
    "theta": ("C", "N", 4),
    "leader": ("C", "N", 3),
    "tau": ("N", 2),
    "obstacles": ("M", 3),
    "waypoints": ("W", 2),
}


def check_run(arrays: dict[str, np.ndarray], meta: Any, where: str, required: tuple[str, ...]) -> None:
    """RunFileError (one line, naming `where`, the array or field and what it should be) unless the `required`
    arrays of a run are numeric with the shapes of `RUN_SHAPES`, consistent with each other (one T, N, C, ...),
    with at least one logged step, finite times and poses, and run.json's fields that readers use have their
    types (scenario: a mapping; scenario.waypoints.radius and scenario.graph.range: numbers > 0 if present)."""
    from formation_mpc.errors import RunFileError

    sizes: dict[str, int] = {}
    for name in required:
        if name not in arrays:
            raise RunFileError(f"{where}: run.npz lacks the array {name!r}")
        a = arrays[name]
        spec = RUN_SHAPES.get(name)
        if spec is None:
            continue
        shape = "(" + ", ".join(str(d) for d in spec) + ")"
        if a.dtype.kind not in "fiub":
            raise RunFileError(f"{where}: run.npz array {name!r} has dtype {a.dtype}, expected numbers {shape}")
        if a.ndim != len(spec):
            raise RunFileError(f"{where}: run.npz array {name!r} has shape {a.shape}, expected {shape}")
        for dim, want in zip(a.shape, spec, strict=True):
            if isinstance(want, int):
                if dim != want:
                    raise RunFileError(f"{where}: run.npz array {name!r} has shape {a.shape}, expected {shape}")
            elif sizes.setdefault(want, dim) != dim:
                raise RunFileError(
                    f"{where}: run.npz array {name!r} has shape {a.shape}: its {want} = {dim} disagrees with "
                    f"{sizes[want]} in the other arrays, expected {shape}"
                )
    if sizes.get("T", 1) < 1:
        raise RunFileError(f"{where}: the run has no logged step (time is empty)")
    if sizes.get("N", 1) < 1:
        raise RunFileError(f"{where}: the run has no agent (poses has N = 0)")
    for name in ("time", "poses"):
        if name in required and not np.all(np.isfinite(arrays[name])):
            raise RunFileError(f"{where}: run.npz array {name!r} has NaN or infinite entries")
    if not isinstance(meta, dict) or not isinstance(meta.get("scenario"), dict):
        raise RunFileError(f"{where}: run.json has no 'scenario' object")
    scenario = meta["scenario"]
    for section, key in (("waypoints", "radius"), ("graph", "range")):
        part = scenario.get(section)
        if part is None:
            continue
        if not isinstance(part, dict):
            raise RunFileError(f"{where}: run.json field scenario.{section} is {type(part).__name__}, not a mapping")
        value = part.get(key)
        ok = value is None or (isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
                               and value > 0)  # fmt: skip
        if not ok:
            raise RunFileError(
                f"{where}: run.json field scenario.{section}.{key} = {str(value)[:40]!r} must be a number > 0"
            )
