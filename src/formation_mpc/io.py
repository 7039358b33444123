"""Run files a user can open: `run.npz` (arrays), `run.json` (resolved scenario, seed, version), `summary.json`.

Load a run in one line: ``np.load("out/run.npz")``; the array names and shapes are in the README.
"""

from __future__ import annotations

import json
import math
import platform
from pathlib import Path
from typing import Any

import numpy as np

from formation_mpc import __version__
from formation_mpc.metrics import closest_pair, formation_error, min_clearance, min_separation, naive_error
from formation_mpc.sim import RunResult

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
    "wall_time_s": "wall-clock time of the simulation [s]",
    "real_time_factor": "simulated seconds per wall second",
}


def summarize(result: RunResult) -> dict[str, Any]:
    """The end-of-run numbers (keys and meanings in `SUMMARY_KEYS`)."""
    pos = result.poses[:, :, :2]
    # the robust fit costs O(pairs × N) per logged step: for big teams use evenly spaced steps only
    stride = max(1, -(-pos.shape[0] * pos.shape[1] // MAX_FIT_SAMPLES))
    fe = formation_error(pos[::stride], result.tau, times=result.time[::stride]).summary()
    ne = naive_error(pos, result.desired, times=result.time).summary()
    sep = result.min_separation if result.min_separation.shape == result.time.shape else min_separation(pos)
    k = int(np.argmin(sep))
    d, i, j = closest_pair(pos[k])
    t_end = float(result.time[-1])
    n_cycles = int(result.cycle_time.shape[0])
    wp_reached = int(result.waypoint_index[-1]) + (1 if result.reached else 0) if n_cycles else 0
    out = {
        "simulated_time_s": t_end,
        "cycles": n_cycles,
        "final_waypoint_reached": bool(result.reached),
        "waypoints_reached": wp_reached,
        "min_obstacle_clearance_m": min_clearance(pos, result.obstacles),
        "min_agent_separation_m": float(d),
        "closest_pair": [int(i), int(j)],
        "max_disagreement_theta": result.theta_spread.max(axis=0).tolist() if n_cycles else [0.0] * 4,
        "max_disagreement_leader": result.leader_spread.max(axis=0).tolist() if n_cycles else [0.0, 0.0],
        "formation_mean_distance_m": fe["mean_distance"],
        "formation_max_distance_m": fe["max_distance"],
        "formation_mean_sq_error_m2": fe["mean_sq_error"],
        "formation_max_sq_error_m2": fe["max_sq_error"],
        "naive_mean_distance_m": ne["mean_distance"],
        "naive_max_distance_m": ne["max_distance"],
        "wall_time_s": result.wall_time,
        "real_time_factor": t_end / result.wall_time if result.wall_time > 0 else math.inf,
    }
    return {k: _jsonable(v) for k, v in out.items()}


def _jsonable(v: Any) -> Any:
    # JSON has no inf or NaN: a clearance with no obstacles (inf) or an undefined number is null
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def write_run(out: Path, result: RunResult, scenario: dict[str, Any], seed: int, extra: dict | None = None) -> dict:
    """Write run.npz, run.json and summary.json into out (created); returns the summary."""
    out.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out / "run.npz", **result.arrays())  # type: ignore[arg-type]
    meta = {
        "formation_mpc_version": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "seed": seed,
        "scenario": scenario,
        "files": {"arrays": "run.npz", "summary": "summary.json"},
        **(extra or {}),
    }
    (out / "run.json").write_text(json.dumps(meta, indent=1) + "\n")
    summary = summarize(result)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def load_run(run_dir: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(arrays of run.npz, metadata of run.json) of a run directory."""
    with np.load(run_dir / "run.npz") as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads((run_dir / "run.json").read_text())
    return arrays, meta
