"""Run every benchmark in benchmarks/ and write benchmarks/results.json (`make bench`).

A benchmark is a module benchmarks/<name>.py exposing `run() -> dict` and `print_table(result: dict) -> None`;
modules without both (helpers such as numpy_rollout.py) are skipped. rollout_gradient runs first, the others
in name order. `python benchmarks/run_all.py [name ...]` runs only the named ones (and keeps the other
entries of an existing results.json). Run it as a script: Python then puts benchmarks/ on the import path, so
benchmark modules import their sibling helpers by name (`from numpy_rollout import NumpyRollout`).
"""

from __future__ import annotations

import datetime
import importlib
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numba
import numpy as np

HERE = Path(__file__).resolve().parent
FIRST = ("rollout_gradient",)


def discover(names: list[str] | None = None) -> list[str]:
    """Names of the benchmark modules in benchmarks/ (those defining run and print_table), in run order."""
    found = []
    for path in sorted(HERE.glob("*.py")):
        name = path.stem
        if name == Path(__file__).stem or name.startswith("_") or (names and name not in names):
            continue
        module = importlib.import_module(name)
        if callable(getattr(module, "run", None)) and callable(getattr(module, "print_table", None)):
            found.append(name)
    if names:
        missing = sorted(set(names) - set(found))
        if missing:
            raise SystemExit(f"no benchmark named {', '.join(missing)}; available: {', '.join(discover())}")
    return sorted(found, key=lambda n: (FIRST.index(n) if n in FIRST else len(FIRST), n))


def machine() -> dict[str, Any]:
    """Where and when the numbers were taken: CPU count, load, numba threads, library versions, date."""
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "cpu_count": os.cpu_count(),
        "load_average_1_5_15": list(load) if load else None,
        "numba_threads": numba.get_num_threads(),
        "numba_threading_layer": _threading_layer(),
        "env": {k: os.environ.get(k) for k in ("OMP_WAIT_POLICY", "NUMBA_THREADING_LAYER", "NUMBA_NUM_THREADS")},
        "numpy": np.__version__,
        "numba": numba.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
    }


def _threading_layer() -> str | None:
    try:
        return str(numba.threading_layer())
    except ValueError:  # no parallel kernel has run yet
        return None


def main(argv: list[str]) -> int:
    names = discover(argv or None)
    results: dict[str, Any] = {"machine": machine(), "benchmarks": {}}
    for name in names:
        module = importlib.import_module(name)
        print(f"== {name}", flush=True)
        before = machine()
        t0 = time.perf_counter()
        result = module.run()
        result.setdefault("machine", before)
        result.setdefault("wall_s", time.perf_counter() - t0)
        module.print_table(result)
        print(flush=True)
        results["benchmarks"][name] = result
    results["machine"]["load_average_after"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    results["machine"]["numba_threading_layer"] = _threading_layer()
    out = HERE / "results.json"
    if argv and out.exists():  # a partial run updates the other benchmarks' entries instead of dropping them
        previous = json.loads(out.read_text())
        results["benchmarks"] = {**previous.get("benchmarks", {}), **results["benchmarks"]}
    out.write_text(json.dumps(results, indent=2, default=float) + "\n")
    print(f"wrote {out.relative_to(HERE.parent)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
