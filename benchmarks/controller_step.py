"""The controller's step time at the Robotarium's control period, with each cycle's rounds spread over its steps.

numba backend: `FormationController.step(t, poses)` is timed at every control step of a 0.033 s loop (the
Robotarium's period) for line teams of 5, 10 and 20 robots on `paper-line`'s obstacle field (8 s, 20 cycles):
the round budget per step is ceil(rounds / steps per cycle), so every step of a cycle does a share of its 40
rounds and the cycle start also predicts x_0 and builds the graph. p50 / p99 / max over all steps after a warm-up
run that compiles the kernels; the plant (the exact unicycle, stepped 0.033 s) is not timed.

NumPy backend (what runs on the Robotarium's servers): the whole `robotarium-line` task (5 robots, to its last
waypoint) through `robotarium.run_on_robotarium` against `FakeRobotarium`, with the adapter's own schedule of
rounds; the step times are the adapter's (wall clock), with each step's CPU time beside them where the adapter
records it (the machine is shared: wall time includes waiting for a core, CPU time does not).
Target: p99 below the period.

    python benchmarks/controller_step.py [--backend numba|numpy] [--without-numba]

--without-numba runs as on the Robotarium's servers, where numba is not installed (the package's other loops,
e.g. the consensus steps, then run as plain Python too); it implies --backend numpy.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any

import numpy as np

PERIOD_S = 0.033
TEAMS = (5, 10, 20)
DURATION_S = 8.0


def _times(n: int, duration: float) -> tuple[np.ndarray, int]:
    from formation_mpc.controller import FormationController
    from formation_mpc.plant import Unicycle
    from formation_mpc.scenario import load_scenario
    from formation_mpc.setup import TeamSetup

    setup = TeamSetup.from_scenario(load_scenario("paper-line", [f"agents.count={n}", f"formation.count={n}",
                                                                 f"world.duration={duration}"]))  # fmt: skip
    per_cycle = math.floor(setup.mpc.delta_execute / PERIOD_S)
    budget = math.ceil(setup.mpc.rounds / per_cycle)
    ctrl = FormationController(setup, rounds_per_step=budget)
    plant, poses = Unicycle(), setup.poses0.copy()
    out = []
    for k in range(int(duration / PERIOD_S)):
        t0 = time.perf_counter()
        u = ctrl.step(k * PERIOD_S, poses)
        out.append(time.perf_counter() - t0)
        poses = plant.step(poses, u, PERIOD_S)
    return np.array(out), budget


def _robotarium_numpy() -> dict[str, Any]:
    """robotarium-line on the NumPy backend against the Robotarium's stand-in: step-time percentiles [ms]."""
    from formation_mpc import backend
    from formation_mpc.robotarium import initial_conditions, run_on_robotarium
    from formation_mpc.robotarium_fake import FakeRobotarium
    from formation_mpc.scenario import load_scenario
    from formation_mpc.setup import TeamSetup

    setup = TeamSetup.from_scenario(load_scenario("robotarium-line"))
    with backend.use("numpy"):
        r = FakeRobotarium(number_of_robots=setup.n_agents, initial_conditions=initial_conditions(setup))
        run = run_on_robotarium(r, setup)
    out: dict[str, Any] = {"scenario": "robotarium-line", "robots": setup.n_agents, "steps": int(run.steps),
                           "reached": bool(run.result.reached)}  # fmt: skip
    for key, times in (("wall", run.step_time), ("cpu", getattr(run, "step_cpu_time", None))):
        if times is not None and len(times):
            ms = np.asarray(times) * 1e3
            out[key] = {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
                        "max_ms": float(ms.max())}  # fmt: skip
    out["p99_below_period"] = out["wall"]["p99_ms"] < PERIOD_S * 1e3
    return out


def run(backends: tuple[str, ...] = ("numba", "numpy")) -> dict[str, Any]:
    result: dict[str, Any] = {"period_ms": PERIOD_S * 1e3, "rows": []}
    if "numpy" in backends:
        result["numpy_robotarium"] = _robotarium_numpy()
    if "numba" in backends:
        result["rows"] = _numba_rows()
    return result


def _numba_rows() -> list[dict[str, Any]]:
    _times(5, 0.8)  # compile / load the kernels
    rows = []
    for n in TEAMS:
        t, budget = _times(n, DURATION_S)
        ms = t * 1e3
        rows.append({"n": n, "steps": int(t.size), "rounds_per_step": budget, "p50_ms": float(np.percentile(ms, 50)),
                     "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
                     "p99_below_period": bool(np.percentile(ms, 99) < PERIOD_S * 1e3)})  # fmt: skip
    return rows


def print_table(result: dict[str, Any]) -> None:
    print(f"controller step time at a {result['period_ms']:.0f} ms period, rounds spread over each cycle's steps")
    if result["rows"]:
        print("numba backend, paper-line's obstacle field")
        print(f"{'robots':>6} {'rounds/step':>11} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}  p99 < period")
    for r in result["rows"]:
        print(
            f"{r['n']:>6} {r['rounds_per_step']:>11} {r['p50_ms']:>8.2f} {r['p99_ms']:>8.2f} {r['max_ms']:>8.2f}  "
            f"{'yes' if r['p99_below_period'] else 'NO'}"
        )
    rob = result.get("numpy_robotarium")
    if rob:
        print(f"NumPy backend, {rob['scenario']} ({rob['robots']} robots, {rob['steps']} steps, last waypoint "
              f"{'reached' if rob['reached'] else 'NOT reached'}) against the Robotarium's stand-in")  # fmt: skip
        print(f"{'time':>6} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}")
        for key in ("wall", "cpu"):
            if key in rob:
                t = rob[key]
                print(f"{key:>6} {t['p50_ms']:>8.2f} {t['p99_ms']:>8.2f} {t['max_ms']:>8.2f}")
        print(f"p99 (wall) < period: {'yes' if rob['p99_below_period'] else 'NO'}")


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=["numba", "numpy"], default=None, help="one table only (default both)")
    parser.add_argument("--without-numba", action="store_true", help="as if numba were not installed")
    args = parser.parse_args()
    if args.without_numba:
        sys.modules["numba"] = None  # type: ignore[assignment]  # an import of numba now raises ImportError
        args.backend = "numpy"
    print_table(run(("numba", "numpy") if args.backend is None else (args.backend,)))
