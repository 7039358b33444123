"""The controller's step time at the Robotarium's control period, with each cycle's rounds spread over its steps.

`FormationController.step(t, poses)` is timed at every control step of a 0.033 s loop (the Robotarium's period)
for line teams of 5, 10 and 20 robots on `paper-line`'s obstacle field (8 s, 20 cycles): the round budget per
step is ceil(rounds / steps per cycle), so every step of a cycle does a share of its 40 rounds and the cycle
start also predicts x_0 and builds the graph. p50 / p99 / max over all steps after a warm-up run that compiles
the kernels; the plant (the exact unicycle, stepped 0.033 s) is not timed. Target: p99 below the period.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from formation_mpc.controller import FormationController
from formation_mpc.plant import Unicycle
from formation_mpc.scenario import load_scenario
from formation_mpc.setup import TeamSetup

PERIOD_S = 0.033
TEAMS = (5, 10, 20)
DURATION_S = 8.0


def _times(n: int, duration: float) -> tuple[np.ndarray, int]:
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


def run() -> dict[str, Any]:
    _times(5, 0.8)  # compile / load the kernels
    rows = []
    for n in TEAMS:
        t, budget = _times(n, DURATION_S)
        ms = t * 1e3
        rows.append({"n": n, "steps": int(t.size), "rounds_per_step": budget, "p50_ms": float(np.percentile(ms, 50)),
                     "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max()),
                     "p99_below_period": bool(np.percentile(ms, 99) < PERIOD_S * 1e3)})  # fmt: skip
    return {"period_ms": PERIOD_S * 1e3, "rows": rows}


def print_table(result: dict[str, Any]) -> None:
    print(f"controller step time at a {result['period_ms']:.0f} ms period, rounds spread over each cycle's steps")
    print(f"{'robots':>6} {'rounds/step':>11} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}  p99 < period")
    for r in result["rows"]:
        print(
            f"{r['n']:>6} {r['rounds_per_step']:>11} {r['p50_ms']:>8.2f} {r['p99_ms']:>8.2f} {r['max_ms']:>8.2f}  "
            f"{'yes' if r['p99_below_period'] else 'NO'}"
        )


if __name__ == "__main__":
    print_table(run())
