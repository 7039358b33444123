"""Value and gradient of every agent's rollout cost, numba kernel vs a NumPy baseline.

For N = 10, 100, 1,000, 10,000 agents in a grid formation, H = 80 steps of 0.05 s, M = 20 obstacles in and
around the formation, each agent at its own θ_i: time one `RolloutProblem.evaluate` (J and the exact forward-mode
gradient, numba, `prange`) against `NumpyRollout.fd_gradient` (plain NumPy vectorized over agents, central
differences: 8 rollouts of all agents batched as rows; the value J would be a 9th and is not counted, which
favours the baseline). Both compute the same rollout: the table's last column is the largest difference of
the two values J, and the benchmark checks it before timing.

Run alone (`python benchmarks/rollout_gradient.py`) or through `benchmarks/run_all.py` (`make bench`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import numba
import numpy as np

from formation_mpc.follower import limits_array
from formation_mpc.formation import desired_points, grid
from formation_mpc.obstacles import FieldParams
from formation_mpc.rollout import CostParams, RolloutProblem
from numpy_rollout import NumpyRollout

NAME = "rollout_gradient"
SIZES = (10, 100, 1_000, 10_000)
STEPS, DT, N_OBSTACLES = 80, 0.05, 20
THETA0 = np.array([0.0, 1.0, 0.5, 0.2])  # (Ψ, γ, v_l, ω_l) around which the agents' θ_i scatter
#: repeats (numba, NumPy) per N: fewer for large N and for the slow baseline, to stay within minutes
REPEATS = {10: (400, 30), 100: (200, 15), 1_000: (60, 6), 10_000: (12, 2)}
SPEEDUP_TARGET, LINEARITY_TARGET = 10.0, 11.0


def make_problem(n: int, seed: int = 0) -> tuple[RolloutProblem, np.ndarray]:
    """A benchmark problem of n agents and their parameters θ_i (n, 4).

    Grid formation (spacing 0.5 m) behind a leader at the origin heading +x; agents near their desired
    points; 20 obstacles (r 0.2–0.6 m) uniformly in the formation's bounding box widened by 1.5 m sideways,
    1 m behind and 3 m ahead (the leader's travel over the horizon), so some sit inside the formation.
    """
    rng = np.random.default_rng(seed)
    tau = grid(n, spacing=0.5)
    leader0 = np.zeros((n, 3))
    theta = THETA0 + rng.normal(scale=[0.05, 0.03, 0.05, 0.05], size=(n, 4))
    q_fd = desired_points(tau, leader0[0, :2], 0.0, THETA0[0], THETA0[1])
    x0 = np.c_[q_fd + rng.normal(scale=0.1, size=(n, 2)), rng.normal(scale=0.2, size=n)]
    lo = q_fd.min(axis=0) - np.array([1.0, 1.5])
    hi = q_fd.max(axis=0) + np.array([3.0, 1.5])
    obstacles = np.c_[rng.uniform(lo, hi, (N_OBSTACLES, 2)), rng.uniform(0.2, 0.6, N_OBSTACLES)]
    limits = limits_array(0.1, 1.0, 1.0, 4.0, n)  # ε [m], k_track [1/s], v_max [m/s], ω_max [rad/s]
    cost = CostParams(1.0, 1.0, 1.0, 1.0, 0.1, 1.0, STEPS, DT)
    problem = RolloutProblem(x0, leader0, tau, limits, np.array([30.0, 0.0]), obstacles, FieldParams(), cost)
    return problem, theta


def median_ms(fn: Callable[[], Any], repeats: int) -> float:
    """Median wall time of fn() over `repeats` calls [ms] (after one untimed warm-up call)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def run(sizes: tuple[int, ...] = SIZES, repeats: dict[int, tuple[int, int]] | None = None) -> dict[str, Any]:
    """Timings per N as a dict: {"name", "config", "rows": [...], "ratio_10k_1k", "targets"}; times in ms."""
    repeats = repeats or REPEATS
    load_before = os.getloadavg()[0]
    t_compile = time.perf_counter()
    warm, warm_theta = make_problem(10)
    warm.evaluate(warm_theta)  # loads (or compiles) the cached numba kernel
    t_compile = time.perf_counter() - t_compile
    rows = []
    for n in sizes:
        problem, theta = make_problem(n)
        baseline = NumpyRollout(problem)
        j_numba, _ = problem.evaluate(theta)
        j_numpy = baseline.value(theta)
        diff = np.abs(j_numpy - j_numba)
        max_diff = float(np.max(diff))
        # agents whose saturated loop chatters amplify last-bit sin/cos differences (see the baseline's tests);
        # more than a few disagreeing agents would mean the two no longer compute the same rollout
        n_disagree = int(np.sum(diff > 1e-9 * np.maximum(1.0, np.abs(j_numba))))
        if n_disagree > max(1, n // 100):
            raise RuntimeError(f"NumPy baseline disagrees with the numba kernel at N={n} for {n_disagree} agents")
        r_numba, r_numpy = repeats.get(n, (5, 1))
        ms_numba = median_ms(lambda p=problem, t=theta: p.evaluate(t), r_numba)
        threads = numba.get_num_threads()
        numba.set_num_threads(1)  # one core: robust to other load, and the per-robot cost
        try:
            ms_numba_1 = median_ms(lambda p=problem, t=theta: p.evaluate(t), max(3, r_numba // 2))
        finally:
            numba.set_num_threads(threads)
        ms_numpy = median_ms(lambda b=baseline, t=theta: b.fd_gradient(t), r_numpy)
        rows.append(
            {
                "n_agents": n,
                "numba_ms": ms_numba,
                "numba_us_per_agent": 1e3 * ms_numba / n,
                "numba_1thread_ms": ms_numba_1,
                "numpy_fd_ms": ms_numpy,
                "speedup": ms_numpy / ms_numba,
                "speedup_1thread": ms_numpy / ms_numba_1,
                "obstacles_kept_mean": baseline.mean_obstacles_kept,
                "max_abs_dJ": max_diff,
                "agents_dJ_above_1e-9": n_disagree,
                "repeats": [r_numba, r_numpy],
            }
        )
    by_n = {r["n_agents"]: r for r in rows}
    ratio = by_n[10_000]["numba_ms"] / by_n[1_000]["numba_ms"] if {1_000, 10_000} <= by_n.keys() else None
    large = [r for r in rows if r["n_agents"] >= 1_000]
    return {
        "name": NAME,
        "config": {
            "steps": STEPS,
            "dt": DT,
            "n_obstacles": N_OBSTACLES,
            "formation": "grid 0.5 m",
            "theta": "per agent",
            "first_call_s": t_compile,
            "numba_threads": numba.get_num_threads(),
            "load_1min_before_after": [load_before, os.getloadavg()[0]],
        },
        "rows": rows,
        "ratio_10k_1k": ratio,
        "targets": {
            "speedup_at_n_ge_1000": SPEEDUP_TARGET,
            "speedup_met": bool(large) and all(r["speedup"] >= SPEEDUP_TARGET for r in large),
            "ratio_10k_1k_max": LINEARITY_TARGET,
            "ratio_met": ratio is not None and ratio <= LINEARITY_TARGET,
        },
    }


def print_table(result: dict[str, Any]) -> None:
    """The result of `run` as a text table."""
    cfg = result["config"]
    print(f"rollout value+gradient of all agents: H={cfg['steps']} dt={cfg['dt']} M={cfg['n_obstacles']} obstacles, "
          f"{cfg['formation']}, θ_i per agent; first call {cfg['first_call_s']:.2f} s; {cfg['numba_threads']} numba "
          f"threads; load average (1 min) {cfg['load_1min_before_after'][0]:.2f} → "
          f"{cfg['load_1min_before_after'][1]:.2f}")  # fmt: skip
    print(f"{'N':>7} {'numba ms':>10} {'µs/agent':>9} {'1-thread ms':>12} {'NumPy-FD ms':>12} {'speedup':>8} "
          f"{'1-thr sp.':>9} {'kept obs':>9} {'max|ΔJ|':>9}")  # fmt: skip
    for r in result["rows"]:
        print(f"{r['n_agents']:>7} {r['numba_ms']:>10.3f} {r['numba_us_per_agent']:>9.2f} "
              f"{r['numba_1thread_ms']:>12.3f} {r['numpy_fd_ms']:>12.2f} "
              f"{r['speedup']:>7.1f}x {r['speedup_1thread']:>8.1f}x "
              f"{r['obstacles_kept_mean']:>9.2f} {r['max_abs_dJ']:>9.1e}")  # fmt: skip
    t = result["targets"]
    if result["ratio_10k_1k"] is not None:
        print(f"t(10,000)/t(1,000) = {result['ratio_10k_1k']:.2f} (target ≤ {t['ratio_10k_1k_max']:g}: "
              f"{'met' if t['ratio_met'] else 'NOT met'})")  # fmt: skip
    print(f"speedup ≥ {t['speedup_at_n_ge_1000']:g}x at N ≥ 1,000: {'met' if t['speedup_met'] else 'NOT met'}")


if __name__ == "__main__":
    print_table(run())
