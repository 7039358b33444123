"""What robot-to-robot safety costs: the controller's step with and without it, and the filter per robot at scale.

1. `FormationController.step(t, poses)` timed at every control step of a 0.033 s loop (the Robotarium's period)
   for line teams of 5, 10, 20 and 50 robots on `paper-line`'s obstacle field (8 s, 20 cycles, each cycle's
   rounds spread over its steps as in `controller_step`), with `safety.enabled` true and false: p50 / p99 / max
   [ms] after a warm-up run that compiles the kernels (the plant, the exact unicycle stepped 0.033 s, is not
   timed). The difference is the filter (neighbour search and barrier) plus the MPC's separation term.
2. The filter alone (`safety.team_filter`: the k-d tree of the robots within its reach, then the barrier kernel)
   for N = 1,000 robots, median of 50 calls: on the scale-demo's grid (0.5 m apart: few neighbours within the
   reach of 0.3 m) and on a crowd 0.2 m apart (about 2 neighbours each within the speed limit's reach, 3 within
   the steered filter's), per robot [µs]; with the speed limit alone (the default) and steered (`safety.steer`,
   with the scale-demo's 20 obstacles and field as the fence a steered command is checked against; they lie
   beyond the grid, so the fence costs its check and changes no command).

    python benchmarks/safety.py
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import numpy as np

PERIOD_S = 0.033
TEAMS = (5, 10, 20, 50)
DURATION_S = 8.0
N_SCALE = 1000


def _step_times(n: int, safety: bool, duration: float) -> np.ndarray:
    from formation_mpc.controller import FormationController
    from formation_mpc.plant import Unicycle
    from formation_mpc.scenario import load_scenario
    from formation_mpc.setup import TeamSetup

    ov = [f"agents.count={n}", f"formation.count={n}", f"world.duration={duration}",
          f"safety.enabled={'true' if safety else 'false'}"]  # fmt: skip
    setup = TeamSetup.from_scenario(load_scenario("paper-line", ov))
    per_cycle = math.floor(setup.mpc.delta_execute / PERIOD_S)
    ctrl = FormationController(setup, rounds_per_step=math.ceil(setup.mpc.rounds / per_cycle))
    plant, poses = Unicycle(), setup.poses0.copy()
    out = []
    for k in range(int(duration / PERIOD_S)):
        t0 = time.perf_counter()
        u = ctrl.step(k * PERIOD_S, poses)
        out.append(time.perf_counter() - t0)
        poses = plant.step(poses, u, PERIOD_S)
    return np.array(out)


def _filter_per_robot(spacing: float, steer: bool, repeats: int = 50) -> dict[str, Any]:
    from formation_mpc.follower import limits_array
    from formation_mpc.formation import grid
    from formation_mpc.safety import SafetyParams, neighbour_lists, reach, team_filter
    from formation_mpc.scenario import load_scenario

    rng = np.random.default_rng(0)
    xy = grid(N_SCALE, spacing) + rng.uniform(-0.2 * spacing, 0.2 * spacing, (N_SCALE, 2))
    poses = np.c_[xy, rng.uniform(-np.pi, np.pi, N_SCALE)]
    u = np.c_[rng.uniform(0.0, 1.0, N_SCALE), rng.uniform(-4.0, 4.0, N_SCALE)]
    limits = limits_array(0.1, 1.5, 1.0, 4.0, N_SCALE)
    params = SafetyParams(0.1, 20.0, steer)
    scn = load_scenario("scale-demo")
    fence = (scn.obstacles_array(), scn.field_params())
    speed = float(np.max(np.hypot(u[:, 0], 0.1 * u[:, 1])))  # the ε-points' speeds, as team_filter takes them
    team_filter(poses, u, limits, params, 0.01, *fence)  # compile / load the kernel
    times, search = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = team_filter(poses, u, limits, params, 0.01, *fence)
        times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        _, count = neighbour_lists(poses[:, :2], reach(params, 1.0, speed))
        search.append(time.perf_counter() - t0)
    return {"spacing_m": spacing, "steer": steer, "neighbours_mean": float(count.mean()),
            "changed_share": float(np.mean(np.any(out != u, axis=1))),
            "total_us_per_robot": float(np.median(times)) / N_SCALE * 1e6,
            "search_us_per_robot": float(np.median(search)) / N_SCALE * 1e6}  # fmt: skip


def _pct(x: np.ndarray) -> dict[str, float]:
    ms = x * 1e3
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)), "max_ms": float(ms.max())}


def run() -> dict[str, Any]:
    _step_times(5, True, 0.8)  # warm-up: compile or load every kernel
    rows = []
    for n in TEAMS:
        on, off = _step_times(n, True, DURATION_S), _step_times(n, False, DURATION_S)
        rows.append({"robots": n, "safety_on": _pct(on), "safety_off": _pct(off),
                     "p99_below_period": bool(np.percentile(on, 99) < PERIOD_S)})  # fmt: skip
    scale = [_filter_per_robot(spacing, steer) for steer in (False, True) for spacing in (0.5, 0.2)]
    return {"name": "safety", "config": {"period_s": PERIOD_S, "teams": list(TEAMS), "duration_s": DURATION_S,
                                         "scale_robots": N_SCALE, "load": list(os.getloadavg())},
            "rows": rows, "filter_at_scale": scale}  # fmt: skip


def print_table(result: dict[str, Any]) -> None:
    print(f"controller step at a {result['config']['period_s'] * 1e3:.0f} ms period (paper-line field, 8 s); "
          f"load {result['config']['load'][0]:.1f}")  # fmt: skip
    print(f"{'robots':>6} {'on p50':>8} {'on p99':>8} {'on max':>8} {'off p50':>8} {'off p99':>8} {'p99 < T':>8}")
    for r in result["rows"]:
        on, off = r["safety_on"], r["safety_off"]
        print(
            f"{r['robots']:>6} {on['p50_ms']:>8.2f} {on['p99_ms']:>8.2f} {on['max_ms']:>8.2f} "
            f"{off['p50_ms']:>8.2f} {off['p99_ms']:>8.2f} {'met' if r['p99_below_period'] else 'NOT met':>8}"
        )
    print(f"the filter at N = {result['config']['scale_robots']} (team_filter, median of 50 calls)")
    print(f"{'filter':>11} {'spacing':>8} {'nbrs':>6} {'changed':>8} {'µs/robot':>9} {'search':>8}")
    for s in result["filter_at_scale"]:
        print(
            f"{'steered' if s['steer'] else 'speed limit':>11} {s['spacing_m']:>8.2f} {s['neighbours_mean']:>6.1f} "
            f"{s['changed_share']:>8.2f} "
            f"{s['total_us_per_robot']:>9.2f} {s['search_us_per_robot']:>8.2f}"
        )


if __name__ == "__main__":
    print_table(run())
