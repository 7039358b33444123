"""Cold start against warm start: one command in a fresh process, with an empty and with a filled numba cache.

The command is `formation-mpc run paper-line --set world.duration=4 --out <tmp> --force`, run as
`python -m formation_mpc.cli` in a new interpreter each time, with NUMBA_CACHE_DIR pointing at a new temporary
folder: the first run finds it empty and compiles every kernel (a cold start, as on a fresh install), the
runs after it load the machine code from it (warm starts). Cold and warm runs follow each other within the
same minutes, so they see the same load. Each row has the wall time and the CPU time (user + system) of the
process; on a shared machine the CPU time is the steadier figure (the wall time stretches with the load).
The target is a cold start at most 3 times the warm one.

Run alone: `python benchmarks/run_all.py cold_start` (a few minutes: one cold run, then the warm ones).
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

NAME = "cold_start"
COMMAND = ("run", "paper-line", "--set", "world.duration=4")
WARM_RUNS = 2
RATIO_TARGET = 3.0


def _children_cpu_s() -> float:
    use = resource.getrusage(resource.RUSAGE_CHILDREN)
    return use.ru_utime + use.ru_stime


def _timed_run(cache: Path, out: Path) -> tuple[float, float]:
    """(wall s, CPU s) of one fresh process running COMMAND with numba's cache in `cache`."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    src = Path(__file__).resolve().parent.parent / "src"
    if src.is_dir():  # a checkout: run its sources, not an installed copy
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(src), env.get("PYTHONPATH", "")) if p)
    cmd = [sys.executable, "-m", "formation_mpc.cli", *COMMAND, "--out", str(out), "--force"]
    cpu0 = _children_cpu_s()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=3600)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    return wall, _children_cpu_s() - cpu0


def run() -> dict[str, Any]:
    rows = []
    with tempfile.TemporaryDirectory(prefix="cold-start-") as tmp:
        cache = Path(tmp) / "numba-cache"
        cache.mkdir()
        out = Path(tmp) / "run"
        for k in range(1 + WARM_RUNS):
            wall, cpu = _timed_run(cache, out)
            rows.append({"start": "cold" if k == 0 else "warm", "wall_s": wall, "cpu_s": cpu,
                         "load_1min": os.getloadavg()[0]})  # fmt: skip
    cold = rows[0]
    warm = rows[1:]
    warm_wall = min(r["wall_s"] for r in warm)
    warm_cpu = min(r["cpu_s"] for r in warm)
    ratio_wall = cold["wall_s"] / warm_wall
    ratio_cpu = cold["cpu_s"] / warm_cpu
    return {
        "name": NAME,
        "config": {"command": "formation-mpc " + " ".join(COMMAND), "warm_runs": WARM_RUNS},
        "rows": rows,
        "cold_over_warm_wall": ratio_wall,
        "cold_over_warm_cpu": ratio_cpu,
        "target": RATIO_TARGET,
        "met_wall": ratio_wall <= RATIO_TARGET,
        "met_cpu": ratio_cpu <= RATIO_TARGET,
    }


def print_table(result: dict[str, Any]) -> None:
    print(f"{result['config']['command']}, a fresh process each, numba cache emptied before the first")
    print(f"{'start':>6} {'wall s':>8} {'CPU s':>8} {'load':>6}")
    for r in result["rows"]:
        print(f"{r['start']:>6} {r['wall_s']:8.1f} {r['cpu_s']:8.1f} {r['load_1min']:6.1f}")
    target = result["target"]
    for kind in ("wall", "cpu"):
        ratio = result[f"cold_over_warm_{kind}"]
        met = "met" if result[f"met_{kind}"] else "NOT met"
        print(f"cold / warm ({kind}): {ratio:.1f}x (target <= {target:g}x: {met})")


if __name__ == "__main__":
    print_table(run())
