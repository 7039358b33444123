"""Real-time factor of the team simulator: simulated seconds per wall second.

`paper-line` run to its last waypoint, and synthetic teams of 100, 1,000 and 10,000 agents (grid formation,
20 obstacles ahead of the team, range graph, the paper defaults: 40 rounds per 0.4 s cycle) for a few cycles
after a warm-up that compiles the kernels. Run alone: `python benchmarks/run_all.py realtime`.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from formation_mpc.formation import grid
from formation_mpc.rollout import RolloutProblem
from formation_mpc.scenario import load_scenario, scenario_from_dict
from formation_mpc.setup import TeamSetup
from formation_mpc.sim import simulate

SIZES = (100, 1000, 10000)
CYCLES = {100: 10, 1000: 4, 10000: 2}


def synthetic(n: int, cycles: int, seed: int = 0) -> TeamSetup:
    """A grid team of n agents heading +x with 20 obstacles in its path, for `cycles` cycles."""
    raw = load_scenario("paper-line").to_dict()
    tau = grid(n, 0.5)
    width = float(np.ptp(tau[:, 1])) + 2.0
    rng = np.random.default_rng(seed)
    front = float(tau[:, 0].max())
    xs: list[float] = []
    ys: list[float] = []
    length = max(8.0, 20 * 2.0 / max(width / 4.0, 1.0))  # enough room for 20 obstacles however narrow the team
    for _ in range(100_000):  # obstacles with room for a robot between any two (the scenario requires 2 × margin)
        if len(xs) == 20:
            break
        x, y = rng.uniform(front + 1.5, front + 1.5 + length), rng.uniform(-width / 2, width / 2)
        if all(np.hypot(x - a, y - b) > 0.8 + 0.6 for a, b in zip(xs, ys, strict=True)):
            xs.append(float(x))
            ys.append(float(y))
    raw.update(
        name=f"grid-{n}",
        agents={**raw["agents"], "count": n},
        formation={**raw["formation"], "shape": "grid", "count": n},
        obstacles=[{"center": [x, y], "radius": 0.4} for x, y in zip(xs, ys, strict=True)],
        waypoints={"points": [[front + 50.0, 0.0]], "radius": 1.0},
        world={**raw["world"], "duration": 0.4 * cycles},
        graph={**raw["graph"], "range": 1.2},  # m: the 20 grid neighbours within 2.4 spacings, whatever paper-line uses
    )
    return TeamSetup.from_scenario(scenario_from_dict(raw), log_every=10)


def first_cycle_problem(n: int) -> tuple[TeamSetup, RolloutProblem, np.ndarray]:
    """(setup, problem, θ (n, 4)) of `synthetic(n, 1)` at its start: every agent's rollout problem of the first
    cycle with the initial θ, the kernel call that scale_comparison times and flop_count counts."""
    setup = synthetic(n, 1)
    st = setup.mpc
    problem = RolloutProblem(setup.poses0, np.tile(setup.leader0, (n, 1)), setup.tau, setup.limits,
                             setup.waypoints[0], setup.obstacles, st.field, st.cost, st.free)  # fmt: skip
    return setup, problem, np.tile(setup.theta0, (n, 1))


def run() -> dict[str, Any]:
    """Real-time factors: {"paper_line": {...}, "synthetic": [{n, cycles, wall_s, rtf, us_per_agent_round}]}."""
    simulate(synthetic(10, 1))  # compile
    t = time.perf_counter()
    line = simulate(TeamSetup.from_scenario(load_scenario("paper-line")))
    wall = time.perf_counter() - t
    out: dict[str, Any] = {
        "paper_line": {"simulated_s": float(line.time[-1]), "wall_s": wall, "rtf": float(line.time[-1]) / wall},
        "synthetic": [],
    }
    for n in SIZES:
        setup = synthetic(n, CYCLES[n])
        t = time.perf_counter()
        r = simulate(setup)
        wall = time.perf_counter() - t
        sim_s = float(r.cycle_time[-1])
        rounds = setup.mpc.rounds * len(r.cycle_time)
        out["synthetic"].append(
            {"n": n, "cycles": len(r.cycle_time), "simulated_s": sim_s, "wall_s": wall, "rtf": sim_s / wall,
             "us_per_agent_round": wall / rounds / n * 1e6}
        )  # fmt: skip
    return out


def print_table(result: dict[str, Any]) -> None:
    """The real-time factors as a table."""
    pl = result["paper_line"]
    print("real-time factor (simulated s per wall s; > 1 is faster than real time)")
    print(f"{'team':>14} {'cycles':>7} {'sim s':>7} {'wall s':>8} {'RTF':>7} {'us/agent/round':>15}")
    print(f"{'paper-line':>14} {'-':>7} {pl['simulated_s']:7.1f} {pl['wall_s']:8.2f} {pl['rtf']:7.2f} {'-':>15}")
    for row in result["synthetic"]:
        print(f"{'grid ' + str(row['n']):>14} {row['cycles']:7d} {row['simulated_s']:7.1f} {row['wall_s']:8.2f} "
              f"{row['rtf']:7.2f} {row['us_per_agent_round']:15.2f}")  # fmt: skip


if __name__ == "__main__":
    print_table(run())
