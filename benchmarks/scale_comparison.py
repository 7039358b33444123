"""Scale and comparison: ours against centralized trajectory MPC, and ours from 10 to 10,000 robots.

All figures come from one run, on the same synthetic task (`realtime.synthetic`: a grid team heading +x at
v_l = 0.5 m/s towards a waypoint 50 m ahead, 20 obstacles of r 0.4 m in its path, the paper defaults of
`paper-line`: 40 rounds per 0.4 s cycle, 15 PI + 25 agreement rounds, H = 80 steps of 0.05 s):

* cycle time: ours = one cycle's optimization (all rounds: batched rollout gradients, PI and consensus
  steps), timed inside `simulate` itself (a timing TeamMPC in the controller), median over the run's cycles after a
  warm-up run that compiles the kernels; the baseline = one warm-started IPOPT solve of
  `trajectory_mpc.TrajectoryMPC` (median over cycles 2.., the first, cold solve reported separately);
* data each robot sends per cycle (bytes): ours = rounds × ROUND message (136 B) + one POSE message (86 B);
  a distributed trajectory-sharing MPC: its planned trajectory, (H+1) states × 3 + H inputs × 2 float64,
  with the same 46 B of header and MAC per message, once per cycle (one exchange, e.g. sequential DMPC) or
  once per round if it iterates as often as ours; the centralized one: each robot sends its pose up (24 B)
  and gets its δ_execute of inputs down, while the central computer handles N times that;
* real-time factor (simulated s / wall s of the whole `simulate`, plants included) and per-agent cost for
  N = 10 … 10,000, the log-log slope of wall time per cycle against N (least squares over those N);
* arithmetic rate: the flops of value + gradient per agent-step, counted on our own kernel as it runs
  (`flop_count.py`: +, −, ×, ÷, sqrt on the same task and code path; math-library calls listed apart) × N × H /
  (time of one `RolloutProblem.evaluate`), against an FMA loop measured between the kernel timings: numba,
  `prange` over 2 threads, each running 8 independent FMA chains vectorized over an L1-resident array
  (straight-line code, so LLVM vectorizes it; throughput-bound, not latency-bound). NumPy's dgemm is shown as
  a second reference: it uses 512-bit vectors, which numba's code (ours and the FMA loop's) does not.

Targets, reported, not asserted: N = 1,000 at ≥ 2× real time; slope ≤ 1.1; kernel ≥ 25 % of the FMA
rate; ours faster per cycle than the baseline from N = 10 on, by a widening margin.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any, ClassVar

import numba
import numpy as np
from numba import njit, prange

from formation_mpc.controller import FormationController
from formation_mpc.mpc import TeamMPC
from formation_mpc.runtime.messages import HEADER_BYTES, MAC_BYTES, POSE_BYTES, round_bytes
from formation_mpc.sim import simulate

BASELINE_N = (5, 10, 20, 50, 100)
OURS_N = (5, 10, 20, 50, 100, 1000, 10000)
CYCLES = {5: 10, 10: 10, 20: 10, 50: 10, 100: 10, 1000: 4, 10000: 2}
BASELINE_CYCLES = 10
FMA_CHAINS, FMA_DEPTH = 8, 16


def _fma_kernel():
    """The FMA loop, as straight-line code (a loop over the depth would not be unrolled and not vectorize)."""
    lines = ["def fma(x, reps, out):", "    n = x.shape[1]", "    for t in prange(x.shape[0]):",
             "        for r in range(reps):", "            for j in range(n):",
             "                y = x[t, j]"]  # fmt: skip
    # different multipliers per chain, so no algebra (fastmath) can merge the chains
    lines += [f"                y{c} = y + {0.01 * c}" for c in range(FMA_CHAINS)]
    lines += [f"                p{c} = y{c}" for c in range(FMA_CHAINS)]
    for _ in range(FMA_DEPTH):
        lines += [f"                p{c} = p{c} * y{c} + 0.5" for c in range(FMA_CHAINS)]
    lines += ["                out[t, j] = " + " + ".join(f"p{c}" for c in range(FMA_CHAINS))]
    ns: dict[str, Any] = {"prange": prange}
    exec("\n".join(lines), ns)  # code generated above from constants
    return njit(fastmath=True, parallel=True)(ns["fma"])


def fma_rate(threads: int, seconds: float = 0.3) -> float:
    """Best of 5 measured FMA-loop rates [GFLOP/s] on `threads` threads (one row of work per thread)."""
    kern = _fma_kernel()
    x = np.random.default_rng(0).uniform(-0.5, 0.5, (threads, 1024))
    out = np.empty_like(x)
    old = numba.get_num_threads()
    numba.set_num_threads(threads)
    try:
        kern(x, 1, out)
        t = time.perf_counter()
        kern(x, 10, out)
        reps = max(10, int(10 * seconds / max(time.perf_counter() - t, 1e-6)))
        best = math.inf
        for _ in range(5):
            t = time.perf_counter()
            kern(x, reps, out)
            best = min(best, time.perf_counter() - t)
    finally:
        numba.set_num_threads(old)
    return 2.0 * FMA_CHAINS * FMA_DEPTH * x.size * reps / best / 1e9


def blas_rate() -> float:
    """NumPy's matrix product (BLAS dgemm, 1,500²) [GFLOP/s], a second reference for the machine's rate."""
    a = np.random.default_rng(1).normal(size=(1500, 1500))
    a @ a
    best = math.inf
    for _ in range(3):
        t = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - t)
    return 2.0 * 1500**3 / best / 1e9


class _TimedTeamMPC(TeamMPC):
    """TeamMPC recording the wall time of each cycle's optimization [s]: its begin_cycle and all its rounds (the
    real calls the controller makes inside `simulate`)."""

    calls: ClassVar[list[float]] = []

    def begin_cycle(self, *args: Any, **kwargs: Any) -> None:
        t = time.perf_counter()
        super().begin_cycle(*args, **kwargs)
        _TimedTeamMPC.calls.append(time.perf_counter() - t)

    def round(self, *args: Any, **kwargs: Any) -> None:
        t = time.perf_counter()
        super().round(*args, **kwargs)
        _TimedTeamMPC.calls[-1] += time.perf_counter() - t


def ours(n: int, cycles: int) -> dict[str, Any]:
    """One simulate run of the synthetic team: cycle times of the optimization, wall, real-time factor."""
    from realtime import synthetic

    setup = synthetic(n, cycles)
    _TimedTeamMPC.calls = []
    ctrl = FormationController(setup)
    ctrl.team = _TimedTeamMPC(setup.mpc, setup.theta0, setup.leader0, setup.n_agents)
    t = time.perf_counter()
    r = simulate(setup, controller=ctrl)
    wall = time.perf_counter() - t
    sim_s = float(r.cycle_time[-1])
    c = len(r.cycle_time)
    return {"n": n, "cycles": c, "cycle_ms": float(np.median(_TimedTeamMPC.calls)) * 1e3,
            "wall_s": wall, "wall_per_cycle_ms": wall / c * 1e3, "rtf": sim_s / wall,
            "us_per_agent_cycle": wall / c / n * 1e6, "rounds": setup.mpc.rounds,
            "pi_rounds": setup.mpc.rounds - setup.mpc.agreement_rounds,
            "min_clearance_m": float(r.min_clearance.min())}  # fmt: skip


def baseline(n: int, cycles: int) -> dict[str, Any]:
    """The centralized trajectory MPC on the same synthetic team: build time, cold and warm solve times."""
    from realtime import synthetic
    from trajectory_mpc import TrajectoryMPC

    setup = synthetic(n, cycles)
    t = time.perf_counter()
    mpc = TrajectoryMPC(setup, max_iter=100, max_cpu_time=15.0)
    build = time.perf_counter() - t
    r = mpc.run(cycles=cycles)
    warm = r["solve_s"][1:]
    return {"n": n, "cycles": len(r["solve_s"]), "build_s": build, "cold_ms": float(r["solve_s"][0]) * 1e3,
            "cycle_ms": float(np.median(warm)) * 1e3, "max_ms": float(warm.max()) * 1e3,
            "iterations_median": float(np.median(r["iterations"][1:])),
            "ms_per_iteration": float(np.median(warm / np.maximum(r["iterations"][1:], 1))) * 1e3,
            "not_converged": sum(s != "Solve_Succeeded" for s in r["status"][1:]),
            "variables": mpc.lay.size, "min_clearance_m": r["min_clearance"]}  # fmt: skip


def kernel_rate(n: int, blas_gflops: float) -> dict[str, Any]:
    """One RolloutProblem.evaluate of the synthetic team at its start: ms, GFLOP/s and share of the FMA loop.

    The flops are counted on the kernel itself (`flop_count.count`, the same task and code path); the FMA loop
    is measured between the kernel timings (5 alternations, this host drifts by ±25 % over seconds), and the
    share is the median of the 5 ratios.
    """
    from flop_count import count
    from realtime import first_cycle_problem

    counted = count(n)
    setup, problem, theta = first_cycle_problem(n)
    st = setup.mpc
    problem.evaluate(theta)
    flop = counted["flop_per_agent_step"] * n * st.cost.steps
    rows = []
    for _ in range(5):
        fma = fma_rate(2, seconds=0.1)
        times = []
        for _ in range(5 if n <= 1000 else 3):
            t = time.perf_counter()
            problem.evaluate(theta)
            times.append(time.perf_counter() - t)
        ms = float(np.median(times)) * 1e3
        rows.append((ms, fma, flop / (ms * 1e-3) / 1e9))
    ms, fma, gflops = (float(np.median([r[k] for r in rows])) for k in range(3))
    return {"n": n, "evaluate_ms": ms, "gflops": gflops, "fma_gflops": fma,
            "fraction_of_fma": float(np.median([r[2] / r[1] for r in rows])), "fraction_of_blas": gflops / blas_gflops,
            "flop_per_agent_step": counted["flop_per_agent_step"],
            "calls_per_agent_step": counted["calls_per_agent_step"],
            "kept_obstacles_mean": float(problem.count.mean())}  # fmt: skip


def bytes_per_cycle(rounds: int, listed: int = 6) -> dict[str, Any]:
    """Bytes each robot sends per 0.4 s cycle: ours (a ROUND lists the robot's `listed` neighbours, 4 B each),
    trajectory sharing (H = 20 and 80), centralized."""
    framing = HEADER_BYTES + MAC_BYTES
    out: dict[str, Any] = {"ours": rounds * round_bytes(listed) + POSE_BYTES, "round_message": round_bytes(listed),
                           "listed": listed, "pose_message": POSE_BYTES, "rounds": rounds,
                           "framing": framing}  # fmt: skip
    for h in (20, 80):
        traj = ((h + 1) * 3 + h * 2) * 8 + framing
        out[f"trajectory_H{h}"] = traj
        out[f"trajectory_H{h}_every_round"] = traj * rounds
    out["centralized_up"] = 3 * 8 + framing  # pose to the central computer
    out["centralized_down"] = 2 * 2 * 8 + framing  # two 0.2 s inputs back
    return out


def run() -> dict[str, Any]:
    """Everything in one run; see the module docstring."""
    ours(10, 1)  # compile / load every kernel
    fma2 = fma_rate(2)
    fma1 = fma_rate(1)
    blas = blas_rate()
    ours_rows = [ours(n, CYCLES[n]) for n in OURS_N]
    base_rows = [baseline(n, BASELINE_CYCLES) for n in BASELINE_N]
    kern = [kernel_rate(n, blas) for n in (1000, 10000)]
    big = [r for r in ours_rows if r["n"] >= 10]
    slope = float(np.polyfit(np.log([r["n"] for r in big]), np.log([r["wall_per_cycle_ms"] for r in big]), 1)[0])
    by_n = {r["n"]: r for r in ours_rows}
    ratio = [{"n": b["n"], "ours_ms": by_n[b["n"]]["cycle_ms"], "baseline_ms": b["cycle_ms"],
              "ratio": b["cycle_ms"] / by_n[b["n"]]["cycle_ms"]} for b in base_rows]  # fmt: skip
    wide = [r["ratio"] for r in ratio if r["n"] >= 10]
    rtf_1000 = by_n[1000]["rtf"]
    best_fraction = max(k["fraction_of_fma"] for k in kern)
    return {
        "name": "scale_comparison",
        "config": {"task": "realtime.synthetic grid team, 20 obstacles", "ours_n": list(OURS_N),
                   "baseline_n": list(BASELINE_N), "cycles": CYCLES, "baseline_cycles": BASELINE_CYCLES,
                   "baseline": "trajectory_mpc.TrajectoryMPC, H=20 x 0.2 s, RK4 multiple shooting, IPOPT (MUMPS), "
                               "max_iter 100, max_cpu_time 15 s", "delta_execute_s": 0.4,
                   "flop_count": "benchmarks/flop_count.py", "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY")},
        "fma_gflops_2threads": fma2, "fma_gflops_1thread": fma1, "blas_dgemm_gflops": blas,
        "ours": ours_rows, "baseline": base_rows, "ratio": ratio, "kernel": kern,
        "bytes_per_robot_per_cycle": bytes_per_cycle(ours_rows[0]["rounds"]), "slope": slope,
        "targets": {
            "rtf_1000_ge_2": {"value": rtf_1000, "met": rtf_1000 >= 2.0},
            "slope_le_1.1": {"value": slope, "met": slope <= 1.1},
            "kernel_ge_25pct_fma": {"value": best_fraction, "met": best_fraction >= 0.25},
            "beats_baseline_from_10_widening": {"value": wide,
                                                "met": all(x > 1 for x in wide) and all(np.diff(wide) > 0)},
        },
    }  # fmt: skip


def print_table(result: dict[str, Any]) -> None:
    """The comparison table: ours against the centralized baseline, and ours by team size."""
    print("time per MPC cycle, ms (ours: one cycle's rounds, 40 rounds; baseline: one warm IPOPT solve)")
    print(f"{'N':>6} {'ours':>9} {'baseline':>10} {'ratio':>8} {'base cold':>10} {'base max':>9} {'iters':>6} "
          f"{'ms/iter':>8} {'unconv':>6} {'vars':>6} {'build s':>8}")  # fmt: skip
    base = {b["n"]: b for b in result["baseline"]}
    for r in result["ours"]:
        b = base.get(r["n"])
        if b:
            print(f"{r['n']:6d} {r['cycle_ms']:9.2f} {b['cycle_ms']:10.1f} {b['cycle_ms'] / r['cycle_ms']:7.0f}x "
                  f"{b['cold_ms']:10.0f} {b['max_ms']:9.0f} {b['iterations_median']:6.0f} {b['ms_per_iteration']:8.1f} "
                  f"{b['not_converged']:6d} "
                  f"{b['variables']:6d} {b['build_s']:8.1f}")  # fmt: skip
        else:
            print(f"{r['n']:6d} {r['cycle_ms']:9.2f} {'-':>10} {'-':>8}")
    by = result["bytes_per_robot_per_cycle"]
    print("\nbytes each robot sends per 0.4 s cycle (46 B header + MAC per message)")
    print(f"  ours: {by['rounds']} ROUND x {by['round_message']} B ({by['listed']} neighbours listed) + POSE "
          f"{by['pose_message']} B = {by['ours']} B, independent of N at a bounded degree")  # fmt: skip
    for h in (20, 80):
        print(f"  trajectory sharing, H={h}: {by[f'trajectory_H{h}']} B once per cycle, "
              f"{by[f'trajectory_H{h}_every_round']} B if exchanged every round")  # fmt: skip
    print(
        f"  centralized: {by['centralized_up']} B up, {by['centralized_down']} B down per robot; "
        f"the central computer receives N x {by['centralized_up']} B and sends N x {by['centralized_down']} B"
    )
    print("\nours: real-time factor (simulated s / wall s, plants included) and per-agent cost")
    print(f"{'N':>6} {'cycles':>6} {'wall/cycle ms':>14} {'RTF':>8} {'us/agent/cycle':>15} {'min clear m':>12}")
    for r in result["ours"]:
        print(f"{r['n']:6d} {r['cycles']:6d} {r['wall_per_cycle_ms']:14.1f} {r['rtf']:8.2f} "
              f"{r['us_per_agent_cycle']:15.2f} {r['min_clearance_m']:12.2f}")  # fmt: skip
    print(f"log-log slope of wall time per cycle vs N (N = 10..10,000): {result['slope']:.3f}")
    print(f"\nFMA loop: {result['fma_gflops_2threads']:.1f} GFLOP/s (2 threads), {result['fma_gflops_1thread']:.1f} "
          f"(1 thread); BLAS dgemm {result['blas_dgemm_gflops']:.1f} GFLOP/s")  # fmt: skip
    for k in result["kernel"]:
        print(f"  kernel N={k['n']}: {k['evaluate_ms']:.2f} ms per value+gradient, {k['gflops']:.1f} GFLOP/s "
              f"({k['flop_per_agent_step']:.0f} flop/agent-step, counted) = {100 * k['fraction_of_fma']:.0f}% of the "
              f"FMA loop measured in between ({k['fma_gflops']:.1f} GFLOP/s), {100 * k['fraction_of_blas']:.0f}% of "
              f"dgemm; {k['kept_obstacles_mean']:.1f} obstacles kept per agent")  # fmt: skip
    print("\ntargets")
    for name, t in result["targets"].items():
        v = t["value"]
        shown = ", ".join(f"{x:.0f}" for x in v) if isinstance(v, list) else f"{v:.3g}"
        print(f"  {name:34s} {shown:>24}  {'met' if t['met'] else 'NOT met'}")


if __name__ == "__main__":
    print_table(run())
