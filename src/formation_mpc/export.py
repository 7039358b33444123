"""`formation-mpc export`: a run's files (run.npz, run.json) for the tools robotics labs already use.

- **MCAP** with ROS 2 messages (``ros2msg`` schemas, CDR payloads, the ``ros2`` profile), which Foxglove, PlotJuggler
  and ``ros2 bag`` open. Per robot ``i``: ``/robot_i/pose`` (geometry_msgs/msg/PoseStamped, every logged step),
  ``/robot_i/cmd_vel`` (geometry_msgs/msg/Twist: v in linear.x, ω in angular.z), ``/robot_i/desired``
  (geometry_msgs/msg/PointStamped, the commanded desired point), ``/robot_i/leader_estimate``
  (geometry_msgs/msg/PoseStamped, per cycle) and ``/robot_i/theta`` (std_msgs/msg/Float64MultiArray: Ψ, γ, v_l,
  ω_l per cycle); for the team ``/goal`` (geometry_msgs/msg/PointStamped, per cycle) and, once at the start,
  ``/obstacles`` and ``/waypoints`` (visualization_msgs/msg/MarkerArray: cylinders of the obstacles' radii, the
  waypoints' arrival circles). Frame ``world``; time stamps are the simulated time (0 = the run's start). The
  message definitions are ROS 2 Jazzy's, from the ``rosbags`` library.
- **CSV** and **Parquet**: tidy tables, ``steps`` (one row per logged time × robot), ``cycles`` (one row per cycle ×
  robot: the θ it switched to and its leader estimate) and ``team`` (one row per cycle: goal, waypoint,
  disagreement, team cost). Column names carry their units (`STEP_COLUMNS`, `CYCLE_COLUMNS`, `TEAM_COLUMNS`).

MCAP and Parquet need the ``export`` extra (``pip install 'formation-mpc[export]'``); CSV needs nothing more.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FORMATS = ("mcap", "csv", "parquet")
#: Columns of the steps table and what they hold.
STEP_COLUMNS = {
    "step": "logged step index k",
    "time_s": "simulated time [s]",
    "robot": "agent id",
    "x_m": "position x, world frame [m]",
    "y_m": "position y, world frame [m]",
    "psi_rad": "heading ψ [rad]",
    "v_mps": "speed command applied from this step on [m/s] (empty at the last step)",
    "omega_radps": "turn-rate command applied from this step on [rad/s] (empty at the last step)",
    "desired_x_m": "commanded desired point x [m]",
    "desired_y_m": "commanded desired point y [m]",
}
#: Columns of the cycles table.
CYCLE_COLUMNS = {
    "cycle": "cycle index c",
    "time_s": "switch time t_0 [s]",
    "robot": "agent id",
    "Psi_rad": "formation rotation Ψ the agent switched to [rad]",
    "gamma": "formation scale γ [-]",
    "v_l_mps": "leader speed v_l [m/s]",
    "omega_l_radps": "leader turn rate ω_l [rad/s]",
    "leader_x_m": "the agent's leader-pose estimate x at t_0 [m]",
    "leader_y_m": "leader-pose estimate y [m]",
    "leader_psi_rad": "leader-pose estimate ψ_l [rad]",
}
#: Columns of the team table.
TEAM_COLUMNS = {
    "cycle": "cycle index c",
    "time_s": "switch time t_0 [s]",
    "goal_x_m": "goal broadcast during the cycle, x [m]",
    "goal_y_m": "goal y [m]",
    "waypoint_index": "index of that waypoint",
    "spread_Psi_rad": "disagreement max_i − min_i of Ψ at the switch [rad]",
    "spread_gamma": "disagreement of γ",
    "spread_v_l_mps": "disagreement of v_l [m/s]",
    "spread_omega_l_radps": "disagreement of ω_l [rad/s]",
    "spread_leader_m": "leader-position disagreement [m]",
    "spread_leader_rad": "leader-heading disagreement [rad]",
    "team_cost": "Σ_i J_i at the cycle's last round",
}

#: The arrays an export reads.
REQUIRED = ("time", "poses", "inputs", "desired", "cycle_time", "theta", "leader", "obstacles", "waypoints")
#: ROS 2 message types written to MCAP.
MCAP_TYPES = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/Twist",
    "geometry_msgs/msg/PointStamped",
    "std_msgs/msg/Float64MultiArray",
    "visualization_msgs/msg/MarkerArray",
)
FRAME = "world"


def _need(module: str, what: str) -> Any:
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        from formation_mpc.errors import UsageError

        raise UsageError(f"{what} needs the 'export' extra: pip install 'formation-mpc[export]'") from None


def read(run_dir: str | Path) -> tuple[dict[str, NDArray[Any]], dict[str, Any]]:
    """(arrays, metadata) of a run directory, checked for the arrays an export uses (RunFileError otherwise)."""
    from formation_mpc.errors import RunFileError
    from formation_mpc.io import check_run, is_run_dir, load_run

    path = Path(run_dir)
    if not is_run_dir(path):
        raise RunFileError(f"{str(path)!r} is not a run directory: it needs run.npz and run.json (write one with "
                           "`formation-mpc run SCENARIO --out DIR`)")  # fmt: skip
    arrays, meta = load_run(path)
    check_run(arrays, meta, str(path), REQUIRED)
    return arrays, meta


# --- tidy tables ---------------------------------------------------------------------------------------


def tables(arrays: dict[str, NDArray[Any]]) -> dict[str, dict[str, NDArray[Any]]]:
    """The three tidy tables of a run: {"steps": columns, "cycles": columns, "team": columns}, each a mapping
    column name → 1-D array (names and meanings in `STEP_COLUMNS`, `CYCLE_COLUMNS`, `TEAM_COLUMNS`)."""
    t = np.asarray(arrays["time"], dtype=float)
    poses = np.asarray(arrays["poses"], dtype=float)
    inputs = np.asarray(arrays["inputs"], dtype=float)
    desired = np.asarray(arrays["desired"], dtype=float)
    n_t, n = poses.shape[:2]
    k = np.repeat(np.arange(n_t), n)
    steps = {
        "step": k, "time_s": t[k], "robot": np.tile(np.arange(n), n_t),
        "x_m": poses[:, :, 0].ravel(), "y_m": poses[:, :, 1].ravel(), "psi_rad": poses[:, :, 2].ravel(),
        "v_mps": inputs[:, :, 0].ravel(), "omega_radps": inputs[:, :, 1].ravel(),
        "desired_x_m": desired[:, :, 0].ravel(), "desired_y_m": desired[:, :, 1].ravel(),
    }  # fmt: skip
    ct = np.asarray(arrays["cycle_time"], dtype=float)
    theta = np.asarray(arrays["theta"], dtype=float).reshape(-1, n, 4)
    leader = np.asarray(arrays["leader"], dtype=float).reshape(-1, n, 3)
    n_c = ct.shape[0]
    c = np.repeat(np.arange(n_c), n)
    cycles = {
        "cycle": c, "time_s": ct[c], "robot": np.tile(np.arange(n), n_c),
        "Psi_rad": theta[:, :, 0].ravel(), "gamma": theta[:, :, 1].ravel(), "v_l_mps": theta[:, :, 2].ravel(),
        "omega_l_radps": theta[:, :, 3].ravel(), "leader_x_m": leader[:, :, 0].ravel(),
        "leader_y_m": leader[:, :, 1].ravel(), "leader_psi_rad": leader[:, :, 2].ravel(),
    }  # fmt: skip

    def per_cycle(name: str, width: int) -> NDArray[np.float64]:
        a = arrays.get(name)
        return np.asarray(a, dtype=float).reshape(n_c, width) if a is not None else np.full((n_c, width), np.nan)

    goal, spread, lspread = per_cycle("goal", 2), per_cycle("theta_spread", 4), per_cycle("leader_spread", 2)
    wp = arrays.get("waypoint_index")
    team = {
        "cycle": np.arange(n_c), "time_s": ct, "goal_x_m": goal[:, 0], "goal_y_m": goal[:, 1],
        "waypoint_index": np.asarray(wp, dtype=np.int64) if wp is not None else np.full(n_c, -1),
        "spread_Psi_rad": spread[:, 0], "spread_gamma": spread[:, 1], "spread_v_l_mps": spread[:, 2],
        "spread_omega_l_radps": spread[:, 3], "spread_leader_m": lspread[:, 0], "spread_leader_rad": lspread[:, 1],
        "team_cost": per_cycle("team_cost", 1)[:, 0],
    }  # fmt: skip
    return {"steps": steps, "cycles": cycles, "team": team}


def _write_csv(path: Path, columns: dict[str, NDArray[Any]]) -> None:
    """Columns as CSV: a header, integers as integers, floats in the shortest decimal form that reads back equal,
    NaN as an empty field."""
    from formation_mpc.io import write_atomic

    names = list(columns)
    cols = [np.asarray(columns[k]) for k in names]

    def write(f: Any) -> None:
        f.write(",".join(names) + "\n")
        n = cols[0].shape[0] if cols else 0
        for a in range(0, n, 65536):  # in blocks: big runs have millions of rows
            block = [c[a : a + 65536] for c in cols]
            text = [c.astype(str) for c in block]  # numpy writes floats in the shortest form that reads back equal
            text = [np.where(t == "nan", "", t) for t in text]
            f.write("\n".join(",".join(row) for row in zip(*text, strict=True)) + "\n")

    write_atomic(path, write)


def _write_parquet(path: Path, columns: dict[str, NDArray[Any]], meta: dict[str, Any]) -> None:
    pa = _need("pyarrow", "export --format parquet")
    pq = _need("pyarrow.parquet", "export --format parquet")
    from formation_mpc.io import write_atomic

    table = pa.table({k: np.asarray(v) for k, v in columns.items()})
    table = table.replace_schema_metadata({b"formation_mpc.run_json": json.dumps(meta).encode()})
    write_atomic(path, lambda f: pq.write_table(table, f), binary=True)


# --- MCAP ---------------------------------------------------------------------------------------------------


def _stamp(t: float) -> dict[str, int]:
    ns = round(t * 1e9)
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def _pose(t: float, x: float, y: float, psi: float) -> dict[str, Any]:
    q = {"x": 0.0, "y": 0.0, "z": math.sin(psi / 2.0), "w": math.cos(psi / 2.0)}  # a rotation by ψ about z
    return {"header": {"stamp": _stamp(t), "frame_id": FRAME},
            "pose": {"position": {"x": x, "y": y, "z": 0.0}, "orientation": q}}  # fmt: skip


def _point(t: float, x: float, y: float) -> dict[str, Any]:
    return {"header": {"stamp": _stamp(t), "frame_id": FRAME}, "point": {"x": x, "y": y, "z": 0.0}}


def _markers(t: float, ns: str, circles: NDArray[np.float64], rgba: tuple[float, ...], height: float) -> dict:
    """A MarkerArray of flat cylinders (type 3) at circles (K, 3) [x, y, radius]."""
    r, g, b, a = rgba
    return {"markers": [{
        "header": {"stamp": _stamp(t), "frame_id": FRAME}, "ns": ns, "id": j, "type": 3, "action": 0,
        "pose": {"position": {"x": float(x), "y": float(y), "z": height / 2.0},
                 "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
        "scale": {"x": 2.0 * float(rad), "y": 2.0 * float(rad), "z": height},
        "color": {"r": r, "g": g, "b": b, "a": a}, "lifetime": {"sec": 0, "nanosec": 0}, "frame_locked": False,
        "points": [], "colors": [], "texture_resource": "", "texture": {"header": {"stamp": _stamp(t),
        "frame_id": ""}, "format": "", "data": []}, "uv_coordinates": [], "text": "", "mesh_resource": "",
        "mesh_file": {"filename": "", "data": []}, "mesh_use_embedded_materials": False,
    } for j, (x, y, rad) in enumerate(np.asarray(circles, dtype=float).reshape(-1, 3))]}  # fmt: skip


def msgdef(datatype: str) -> str:
    """The ROS 2 (Jazzy) message definition text of datatype (e.g. geometry_msgs/msg/PoseStamped), as MCAP's
    ros2msg schema encoding wants it (the type's fields, then each dependency after a separator)."""
    typesys = _need("rosbags.typesys", "export --format mcap")
    store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    text, _ = store.generate_msgdef(datatype, ros_version=2)
    return str(text)


def write_mcap(path: Path, arrays: dict[str, NDArray[Any]], meta: dict[str, Any],
               progress: Callable[[int, int], None] | None = None) -> dict[str, int]:  # fmt: skip
    """Write the run as MCAP with ROS 2 messages (topics in the module docstring) to path, atomically;
    returns the number of messages per topic. progress(done, total) is called per logged step."""
    writer_mod = _need("mcap_ros2.writer", "export --format mcap")
    from formation_mpc.io import write_atomic

    t = np.asarray(arrays["time"], dtype=float)
    poses = np.asarray(arrays["poses"], dtype=float)
    inputs = np.asarray(arrays["inputs"], dtype=float)
    desired = np.asarray(arrays["desired"], dtype=float)
    ct = np.asarray(arrays["cycle_time"], dtype=float)
    n = poses.shape[1]
    theta = np.asarray(arrays["theta"], dtype=float).reshape(-1, n, 4)
    leader = np.asarray(arrays["leader"], dtype=float).reshape(-1, n, 3)
    goal = arrays.get("goal")
    counts: dict[str, int] = {}

    def write(f: Any) -> None:
        w = writer_mod.Writer(f)
        schema = {name: w.register_msgdef(name, msgdef(name)) for name in MCAP_TYPES}

        def put(topic: str, kind: str, msg: dict, when: float) -> None:
            ns = round(when * 1e9)
            w.write_message(topic, schema[kind], msg, log_time=ns, publish_time=ns, sequence=counts.get(topic, 0))
            counts[topic] = counts.get(topic, 0) + 1

        t0 = float(t[0]) if t.size else 0.0
        put(
            "/obstacles",
            "visualization_msgs/msg/MarkerArray",
            _markers(t0, "obstacles", np.asarray(arrays["obstacles"]), (0.35, 0.35, 0.35, 1.0), 0.5),
            t0,
        )
        wps = np.asarray(arrays["waypoints"], dtype=float).reshape(-1, 2)
        radius = float(((meta.get("scenario") or {}).get("waypoints") or {}).get("radius") or 0.1)
        circles = np.concatenate([wps, np.full((wps.shape[0], 1), radius)], axis=1)
        put("/waypoints", "visualization_msgs/msg/MarkerArray",
            _markers(t0, "waypoints", circles, (0.17, 0.63, 0.17, 0.3), 0.02), t0)  # fmt: skip

        def put_cycle(c: int) -> None:
            tc = float(ct[c])
            for i in range(n):
                lx, ly, lpsi = (float(v) for v in leader[c, i])
                put(f"/robot_{i}/leader_estimate", "geometry_msgs/msg/PoseStamped", _pose(tc, lx, ly, lpsi), tc)
                put(f"/robot_{i}/theta", "std_msgs/msg/Float64MultiArray", {
                    "layout": {"dim": [{"label": "Psi,gamma,v_l,omega_l", "size": 4, "stride": 4}],
                               "data_offset": 0},
                    "data": [float(v) for v in theta[c, i]]}, tc)  # fmt: skip
            if goal is not None:
                gx, gy = (float(v) for v in np.asarray(goal, dtype=float)[c])
                put("/goal", "geometry_msgs/msg/PointStamped", _point(tc, gx, gy), tc)

        c = 0
        for k in range(t.shape[0]):
            tk = float(t[k])
            while c < ct.shape[0] and ct[c] <= tk + 1e-9:  # the cycles switched by now, in time order
                put_cycle(c)
                c += 1
            for i in range(n):
                x, y, psi = (float(v) for v in poses[k, i])
                put(f"/robot_{i}/pose", "geometry_msgs/msg/PoseStamped", _pose(tk, x, y, psi), tk)
                dx, dy = (float(v) for v in desired[k, i])
                put(f"/robot_{i}/desired", "geometry_msgs/msg/PointStamped", _point(tk, dx, dy), tk)
                v, om = (float(u) for u in inputs[k, i])
                if math.isfinite(v) and math.isfinite(om):
                    put(
                        f"/robot_{i}/cmd_vel",
                        "geometry_msgs/msg/Twist",
                        {"linear": {"x": v, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": om}},
                        tk,
                    )
            if progress is not None:
                progress(k + 1, t.shape[0])
        for rest in range(c, ct.shape[0]):  # a partial run can end with a switch after its last logged step
            put_cycle(rest)
        w.finish()

    write_atomic(path, write, binary=True)
    return counts


# --- the command ------------------------------------------------------------------------------------------


def default_out(run_dir: Path, fmt: str) -> Path:
    """Where an export goes without --out: RUN_DIR/run.mcap, RUN_DIR/csv/ or RUN_DIR/parquet/."""
    return run_dir / "run.mcap" if fmt == "mcap" else run_dir / fmt


def export_run(run_dir: str | Path, fmt: str, out: str | Path | None = None, force: bool = False) -> list[Path]:
    """Export the run in run_dir as fmt (mcap: one file; csv, parquet: a folder with steps, cycles and team);
    returns the files written. An existing output needs force (UsageError otherwise, before any work)."""
    from formation_mpc.errors import UsageError
    from formation_mpc.io import check_out_dir
    from formation_mpc.progress import bar

    if fmt not in FORMATS:
        raise UsageError(f"export format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "mcap":
        for mod in ("mcap_ros2.writer", "rosbags.typesys"):
            _need(mod, "export --format mcap")
    elif fmt == "parquet":
        _need("pyarrow.parquet", "export --format parquet")
    src = Path(run_dir)
    dest = Path(out) if out is not None else default_out(src, fmt)
    if fmt == "mcap":
        if dest.is_dir():
            raise UsageError(
                f"--out {str(dest)!r} is a folder; give the MCAP file's name, e.g. {str(dest / 'run.mcap')!r}"
            )
        if dest.exists() and not force:
            raise UsageError(f"{str(dest)!r} exists; pass --force to replace it or choose another --out")
    else:
        check_out_dir(dest, force)
    arrays, meta = read(src)
    if fmt == "mcap":
        dest.parent.mkdir(parents=True, exist_ok=True)
        with bar(int(arrays["time"].shape[0]), f"export {dest.name}", unit=" steps") as shown:
            write_mcap(dest, arrays, meta, progress=lambda done, _total: shown.update(done - shown.n))
        return [dest]
    dest.mkdir(parents=True, exist_ok=True)
    files = []
    with bar(3, f"export {fmt}", unit=" tables") as shown:
        for name, columns in tables(arrays).items():
            path = dest / f"{name}.{'csv' if fmt == 'csv' else 'parquet'}"
            if fmt == "csv":
                _write_csv(path, columns)
            else:
                _write_parquet(path, columns, meta)
            files.append(path)
            shown.update(1)
    return files
