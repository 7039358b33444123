"""Post-run processing against the simulation loop: `formation-mpc run paper-line` and `run scale-demo`.

For each scenario one whole run (`runner.run_scenario`, as the CLI does) gives the control loop's wall time
(`wall_time_s`) and the post-processing's (`post_time_s`: the summary from the run's chunks and writing run.npz,
run.json, summary.json, manifest.json); the target is post ≤ 10 % of the loop. Then, on the written run, the parts
of the summary are timed apart (`io.summarize` on the loaded run: the robust formation measure, the rest), and the
robust measure's LMedS search is timed on the same logged steps with the pairs of `metrics.sampled_pairs` and with
all `MAX_PAIRS` draws (the search before it scaled with the team), with the difference of the two results.

    python benchmarks/post_processing.py            # both scenarios, full durations (scale-demo: a few minutes)
    python benchmarks/run_all.py post_processing    # the same, stored in benchmarks/results.json
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from formation_mpc import io, metrics
from formation_mpc.result import RunResult
from formation_mpc.runner import run_scenario
from formation_mpc.warmup import ensure_compiled

SCENARIOS = ("paper-line", "scale-demo")
#: Logged steps on which the two LMedS searches are compared.
COMPARE_STEPS = 20
TARGET = 0.10


def _fit_compare(result: RunResult) -> dict[str, Any]:
    n = result.poses.shape[1]
    rows = np.linspace(0, result.time.shape[0] - 1, min(COMPARE_STEPS, result.time.shape[0])).round().astype(int)
    pos = result.poses[rows, :, :2]
    out: dict[str, Any] = {"steps": int(rows.size), "pairs_now": metrics.sampled_pairs(n)}
    for key, pairs in (("now", None), ("all_draws", metrics.MAX_PAIRS)):
        t0 = time.perf_counter()
        fe = metrics.formation_error(pos, result.tau, max_pairs=pairs)
        out[f"{key}_ms_per_step"] = 1e3 * (time.perf_counter() - t0) / rows.size
        out[f"{key}_mean_m"] = float(fe.mean_distance.mean())
        out[f"{key}_max_m"] = float(fe.max_distance.max())
    out["speedup"] = out["all_draws_ms_per_step"] / out["now_ms_per_step"]
    out["mean_rel_diff"] = abs(out["now_mean_m"] - out["all_draws_mean_m"]) / max(out["all_draws_mean_m"], 1e-300)
    return out


def _one(name: str, root: Path) -> dict[str, Any]:
    out = root / name
    summary, _ = run_scenario(name, [], out, force=True, command=["benchmark", name])
    result = RunResult.load(out)
    t0 = time.perf_counter()
    io.summarize(result)
    summarize_s = time.perf_counter() - t0
    view = io.memory_view(result)
    keep = np.arange(result.poses.shape[1])
    stride = max(1, -(-result.time.shape[0] * keep.size // io.MAX_FIT_SAMPLES))
    t0 = time.perf_counter()
    io._robust_summary(view, keep, stride, None)
    robust_s = time.perf_counter() - t0
    loop, post = float(summary["wall_time_s"]), float(summary["post_time_s"])
    return {
        "scenario": name,
        "agents": int(result.poses.shape[1]),
        "logged_steps": int(result.time.shape[0]),
        "fitted_steps": -(-result.time.shape[0] // stride),
        "loop_s": loop,
        "post_s": post,
        "post_over_loop": post / loop,
        "met": post / loop <= TARGET,
        "summarize_s": summarize_s,
        "robust_fit_s": robust_s,
        "run_npz_mb": (out / "run.npz").stat().st_size / 1e6,
        "fit": _fit_compare(result),
    }


def run() -> dict[str, Any]:
    ensure_compiled()
    names = [a for a in sys.argv[1:] if a in SCENARIOS] or list(SCENARIOS)
    config = {
        "scenarios": names,
        "target_post_over_loop": TARGET,
        "max_fit_samples": io.MAX_FIT_SAMPLES,
        "pair_budget": metrics.PAIR_BUDGET,
        "min_draws": metrics.MIN_DRAWS,
        "compare_steps": COMPARE_STEPS,
    }
    with tempfile.TemporaryDirectory(prefix="bench-post-") as tmp:
        rows = [_one(name, Path(tmp)) for name in names]
    return {
        "name": "post_processing",
        "config": config,
        "load_average_after": list(os.getloadavg()),
        "rows": rows,
    }


def print_table(result: dict[str, Any]) -> None:
    print(f"{'scenario':<11} {'N':>5} {'steps':>6} {'fitted':>6} {'loop s':>8} {'post s':>7} {'post/loop':>9} "
          f"{'target':>7} {'summary s':>9} {'fit s':>6}")  # fmt: skip
    for r in result["rows"]:
        print(f"{r['scenario']:<11} {r['agents']:>5} {r['logged_steps']:>6} {r['fitted_steps']:>6} {r['loop_s']:>8.2f} "
              f"{r['post_s']:>7.2f} {r['post_over_loop']:>9.1%} {'met' if r['met'] else 'NOT met':>7} "
              f"{r['summarize_s']:>9.2f} {r['robust_fit_s']:>6.2f}")  # fmt: skip
    print("LMedS search per fitted step, pairs now vs all MAX_PAIRS draws (same steps):")
    for r in result["rows"]:
        f = r["fit"]
        print(f"  {r['scenario']:<11} pairs {f['pairs_now']:>5}: {f['now_ms_per_step']:8.2f} ms vs "
              f"{f['all_draws_ms_per_step']:8.2f} ms ({f['speedup']:.1f}x); mean error {f['now_mean_m']:.6f} vs "
              f"{f['all_draws_mean_m']:.6f} m ({f['mean_rel_diff']:.2%}), max {f['now_max_m']:.5f} vs "
              f"{f['all_draws_max_m']:.5f} m")  # fmt: skip
    print(f"load average after: {', '.join(f'{x:.2f}' for x in result['load_average_after'])}")


if __name__ == "__main__":
    print_table(run())
