"""Memory of `formation-mpc run scale-demo`: its peak RSS, whether it grows while the run goes, and the
post-run metrics' share of the loop's time.

The command runs in a child process (`python -m formation_mpc.cli run scale-demo --out TMP`, its numba cache
warm). Its resident set size and high-water mark are read from /proc every 0.1 s, and the run log's index
(`chunks/index.json`) tells the phases apart: start-up (imports, kernels, scenario) until the index exists, the
loop until it says complete, then the post-processing (`runlog.finalize`: run.npz, the summary from the
chunks). The peak is the child's own maximum (`os.wait4`'s ru_maxrss), not a sample; the phase it fell in is
the one where the high-water mark (VmHWM) last rose. Growth: the median RSS of the loop's last quarter less
that of its second quarter (the first quarter still loads code), against the records logged in between (half
of run.npz), which a log kept in memory would have added. Targets: peak ≤ 1.5 GB, growth ≤ 10 % of those
records, post-processing ≤ 10 % of the loop (`summary.json`'s post_time_s and wall_time_s). Linux only (/proc).

    python benchmarks/memory.py                   # scale-demo, whole run (a few minutes on 2 cores)
    python benchmarks/memory.py --set world.duration=20
    python benchmarks/run_all.py memory           # stored in benchmarks/results.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from cycle_phases import commit, warm_up

SCENARIO = "scale-demo"
TARGET_PEAK_MB = 1500.0
TARGET_POST = 0.10
#: "No growth": the loop's RSS grows by less than this share of the records it logs over the same time (a log
#: kept in memory would grow by all of them: 35 MB over half of scale-demo's run).
TARGET_GROWTH = 0.10
PERIOD_S = 0.1


def _status_mb(pid: int) -> tuple[float, float] | None:
    """(VmRSS, VmHWM) of process pid [MB]: its resident set now and its high-water mark so far."""
    found: dict[str, float] = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                key = line.split(":", 1)[0]
                if key in ("VmRSS", "VmHWM"):
                    found[key] = int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return (found["VmRSS"], found["VmHWM"]) if len(found) == 2 else None


PHASES = ("start", "loop", "post")


def _phase(index: Path, before: str) -> str:
    """The run's phase from its log's index: start-up until the index exists, the loop until it says complete,
    then the post-processing (which removes the chunks at its end). Phases only move forward."""
    try:
        now = "post" if json.loads(index.read_text()).get("complete") else "loop"
    except (OSError, ValueError):
        now = "loop" if index.parent.exists() else ("start" if before == "start" else "post")
    return max(before, now, key=PHASES.index)


def measure(overrides: list[str]) -> dict[str, Any]:
    """One run of the scenario in a child process, sampled; the benchmark's dict."""
    warm_up()  # the child finds the kernels in the cache: its start-up is a warm one, its loop compiles nothing
    with tempfile.TemporaryDirectory(prefix="bench-memory-") as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "formation_mpc.cli", "run", SCENARIO, "--out", str(out), "--force"]
        for o in overrides:
            cmd += ["--set", o]
        index = out / "chunks" / "index.json"
        samples: list[tuple[float, str, float, float]] = []
        load_before = os.getloadavg()
        err_path = Path(tmp) / "stderr.txt"
        t0 = time.perf_counter()
        with open(err_path, "wb") as err:
            child = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        phase = "start"
        while True:  # wait4, not poll: it returns the child's own peak RSS once it has ended
            pid, status, usage = os.wait4(child.pid, os.WNOHANG)
            if pid:
                child.returncode = os.waitstatus_to_exitcode(status)
                break
            mem = _status_mb(child.pid)
            phase = _phase(index, phase)
            if mem is not None:
                samples.append((time.perf_counter() - t0, phase, *mem))
            time.sleep(PERIOD_S)
        wall = time.perf_counter() - t0
        if child.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{err_path.read_text(errors='replace')[-2000:]}")
        summary = json.loads((out / "summary.json").read_text())
        run_npz_mb = (out / "run.npz").stat().st_size / 1e6
    peak = usage.ru_maxrss / 1024.0  # KiB on Linux
    by_phase = {p: [s[2] for s in samples if s[1] == p] for p in PHASES}
    # where the peak was: the phase of the first sample whose high-water mark is (within 1 MB) the last one seen
    hwm = max((s[3] for s in samples), default=float("nan"))
    peak_phase = next((s[1] for s in samples if s[3] >= hwm - 1.0), None)
    loop = by_phase["loop"]
    q = len(loop) // 4
    growth = float(np.median(loop[3 * q :]) - np.median(loop[q : 2 * q])) if q >= 1 else float("nan")
    loop_s, post_s = float(summary["wall_time_s"]), float(summary["post_time_s"])
    simulated = float(summary["simulated_time_s"])
    # what the loop would have gained between those two quarters had it kept its records: half of them
    kept_mb = 0.5 * run_npz_mb
    config = {"scenario": SCENARIO, "overrides": overrides, "period_s": PERIOD_S, "target_peak_mb": TARGET_PEAK_MB,
              "target_post_over_loop": TARGET_POST, "target_growth_of_records": TARGET_GROWTH}  # fmt: skip
    return {
        "name": "memory",
        "commit": commit(),
        "config": config,
        "command": " ".join(cmd[1:]),
        "process_wall_s": wall,
        "simulated_s": simulated,
        "loop_s": loop_s,
        "post_s": post_s,
        "post_over_loop": post_s / loop_s,
        "peak_rss_mb": peak,
        "peak_phase": peak_phase,
        "phase_peak_mb": {p: (max(v) if v else None) for p, v in by_phase.items()},
        "loop_rss_quartiles_mb": [float(np.median(loop[i * q : (i + 1) * q])) for i in range(4)] if q else [],
        "loop_growth_mb": growth,
        "run_npz_mb": run_npz_mb,
        "records_between_quarters_mb": kept_mb,
        "peak_met": peak <= TARGET_PEAK_MB,
        "post_met": post_s / loop_s <= TARGET_POST,
        "growth_met": bool(q >= 1 and growth <= TARGET_GROWTH * kept_mb),
        "samples": len(samples),
        "load_average_before": list(load_before),
        "load_average_after": list(os.getloadavg()),
    }


def run() -> dict[str, Any]:
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--set", action="append", default=[], dest="overrides")
    args, _ = parser.parse_known_args(sys.argv[1:])
    return measure(args.overrides)


def print_table(result: dict[str, Any]) -> None:
    ph = result["phase_peak_mb"]

    def mb(x: float | None) -> str:
        return "-" if x is None else f"{x:.0f}"

    print(f"formation-mpc {result['command'].split(' ', 2)[2]}  (commit {result.get('commit')})")
    print(f"{result['simulated_s']:.1f} s simulated; loop {result['loop_s']:.1f} s, post-processing "
          f"{result['post_s']:.2f} s; run.npz {result['run_npz_mb']:.0f} MB")  # fmt: skip
    print(f"| {'peak RSS MB':>11} | {'at':>5} | {'start-up':>8} | {'loop':>6} | {'post':>6} "
          f"| {'loop quarters (median) MB':<27} | {'growth MB':>9} | {'post / loop':>11} |")  # fmt: skip
    print(f"|{'-' * 13}|{'-' * 7}|{'-' * 10}|{'-' * 8}|{'-' * 8}|{'-' * 29}|{'-' * 11}|{'-' * 13}|")
    quart = " / ".join(f"{x:.0f}" for x in result["loop_rss_quartiles_mb"])
    print(f"| {result['peak_rss_mb']:>11.0f} | {result.get('peak_phase') or '-':>5} | {mb(ph['start']):>8} "
          f"| {mb(ph['loop']):>6} | {mb(ph['post']):>6} | {quart:<27} | {result['loop_growth_mb']:>9.1f} "
          f"| {result['post_over_loop']:>11.1%} |")  # fmt: skip
    cfg = result["config"]
    print(
        f"peak ≤ {cfg['target_peak_mb']:.0f} MB: {'met' if result['peak_met'] else 'NOT met'}; growth ≤ "
        f"{cfg['target_growth_of_records']:.0%} of the {result['records_between_quarters_mb']:.0f} MB logged "
        f"meanwhile: {'met' if result['growth_met'] else 'NOT met'}; post ≤ {cfg['target_post_over_loop']:.0%} "
        f"of the loop: {'met' if result['post_met'] else 'NOT met'}"
    )
    lb, la = result["load_average_before"], result["load_average_after"]
    print(f"load average before {lb[0]:.2f} {lb[1]:.2f} {lb[2]:.2f}, after {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")


if __name__ == "__main__":
    print_table(run())
