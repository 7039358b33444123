"""Where a cycle's time goes at N = 1,000: `scale-demo` simulated as `formation-mpc run` does, timed per phase.

The scenario runs through `sim.simulate_to_log` into a run log (`runlog.ChunkLog`), as the CLI runs it, with a
wall-clock timer around each phase of the loop: the rollouts (the gradient of every PI round, the curvature's
rollouts at a cycle's start where the step rule asks for them, and any other batched rollout, so that the split
holds whatever step rule the scenario's optimizer settings choose) and the rest (the rounds' PI / consensus /
agreement steps and their message drops, culling, x_0 prediction, graph, each cycle's rollout problem, the
switch, the commands, the safety filter, the plant, the logged steps' desired points and the run log). Each
phase's time is its own (the phases it calls are subtracted); "other" is the loop's time outside all of them.
The settings are the scenario's (printed: optimizer, step rule, rounds). Target: the rest ≤ 30 % of the loop.

    python benchmarks/cycle_phases.py                 # scale-demo, whole run (a few minutes on 2 cores)
    python benchmarks/cycle_phases.py --duration 20   # its first 20 s
    python benchmarks/run_all.py cycle_phases         # the whole run, stored in benchmarks/results.json
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from formation_mpc import controller, mpc, rollout
from formation_mpc.io import run_metadata
from formation_mpc.plant import default_plant
from formation_mpc.runlog import ChunkLog, finalize
from formation_mpc.scenario import load_scenario
from formation_mpc.setup import TeamSetup
from formation_mpc.sim import simulate_to_log
from formation_mpc.warmup import ensure_compiled

SCENARIO = "scale-demo"
TARGET_REST = 0.30
#: (phase, what it is, rollouts or rest), in the table's order.
PHASES = (
    ("gradient", "rollout value + gradient of every PI round (RolloutProblem.evaluate)", "rollouts"),
    ("curvature", "the curvature's rollouts at a cycle's start (RolloutProblem.curvature)", "rollouts"),
    ("rollouts (other)", "batched rollouts made elsewhere (RolloutProblem._evaluate_sets)", "rollouts"),
    ("rounds", "PI, consensus and agreement steps, message drops (TeamMPC.round, round_mask)", "rest"),
    ("commands", "ε-point commands at every plant step (controller.commands)", "rest"),
    ("safety", "safety filter at every plant step (controller.team_filter)", "rest"),
    ("plant", "the plant (Plant.step)", "rest"),
    ("predict", "x_0 prediction (controller.predict)", "rest"),
    ("graph", "communication graph (controller.team_graph)", "rest"),
    ("culling", "obstacle culling (controller.cull)", "rest"),
    ("problem", "each cycle's rollout problem (TeamMPC.begin_cycle)", "rest"),
    ("switch", "switch and its log (TeamMPC.switch)", "rest"),
    ("desired", "desired points of the logged steps (desired_points)", "rest"),
    ("log", "run log: records, chunks, min clearance / separation (ChunkLog)", "rest"),
    ("other", "the loop outside the phases above", "rest"),
)


def warm_up() -> None:
    """The run's kernels compiled or loaded before the timing, the safety filter's too: `ensure_compiled`'s short
    paper-line run never calls it (its robots are never within the filter's reach), so the first run of the
    scale-demo compiles it when its robots first come close, a few seconds inside the loop."""
    import numpy as np

    from formation_mpc.follower import limits_array
    from formation_mpc.safety import SafetyParams, filter_commands

    ensure_compiled()
    poses = np.array([[0.0, 0.0, 0.0], [0.15, 0.0, np.pi]])
    u = np.array([[0.5, 0.0], [0.5, 0.0]])
    filter_commands(poses, u, limits_array(0.1, 1.5, 1.0, 4.0, 2), SafetyParams(0.1, 10.0), 0.01)


class PhaseTimer:
    """Exclusive wall time per phase: a wrapped call's time less that of the wrapped calls inside it.

    A wrapper made with `within` names phases inside which it does not time (its time stays theirs): the
    catch-all of the rollouts is timed only where neither the gradient nor the curvature called it."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._stack: list[list[Any]] = []  # [phase, time of the timed calls inside it]

    def wrap(self, name: str, fn: Callable[..., Any], within: tuple[str, ...] = ()) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            if within and self._stack and self._stack[-1][0] in within:
                return fn(*args, **kwargs)
            self._stack.append([name, 0.0])
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                inner = self._stack.pop()[1]
                self.seconds[name] += dt - inner
                self.calls[name] += 1
                if self._stack:
                    self._stack[-1][1] += dt

        return timed


#: (owner, attribute, phase) of every timed call; a phase's calls may have several entries.
TARGETS = (
    (rollout.RolloutProblem, "evaluate", "gradient"),
    (rollout.RolloutProblem, "curvature", "curvature"),
    (mpc.TeamMPC, "round", "rounds"),
    (controller, "round_mask", "rounds"),
    (controller, "commands", "commands"),
    (controller, "team_filter", "safety"),
    (controller, "predict", "predict"),
    (controller, "team_graph", "graph"),
    (controller, "cull", "culling"),
    (mpc.TeamMPC, "begin_cycle", "problem"),
    (mpc.TeamMPC, "switch", "switch"),
    (controller.FormationController, "desired_points", "desired"),
)
#: Every batched rollout goes through `RolloutProblem._evaluate_sets`; one that neither `evaluate` nor `curvature`
#: made (a step rule that rolls out elsewhere) is a rollout all the same, timed as "rollouts (other)".
CATCH_ALL = (rollout.RolloutProblem, "_evaluate_sets", "rollouts (other)")


@contextmanager
def _patched(timer: PhaseTimer) -> Iterator[list[str]]:
    """The TARGETS wrapped while the block runs; yields the ones missing (renamed: their time falls in "other")."""
    present = [t for t in (*TARGETS, CATCH_ALL) if t[1] in t[0].__dict__]
    missing = [f"{getattr(o, '__name__', o)}.{a}" for o, a, _ in (*TARGETS, CATCH_ALL) if a not in o.__dict__]
    saved = [(owner, attr, owner.__dict__[attr]) for owner, attr, _ in present]
    try:
        for owner, attr, name in present:
            within = ("gradient", "curvature") if (owner, attr) == CATCH_ALL[:2] else ()
            setattr(owner, attr, timer.wrap(name, owner.__dict__[attr], within=within))
        yield missing
    finally:
        for owner, attr, fn in saved:
            setattr(owner, attr, fn)


class _TimedPlant:
    def __init__(self, base: Any, timer: PhaseTimer) -> None:
        self.step = timer.wrap("plant", base.step)


def profile(duration: float | None = None) -> dict[str, Any]:
    """One run of the scenario (its first `duration` s, or whole) with the per-phase timer; the table's dict."""
    warm_up()
    overrides = [] if duration is None else [f"world.duration={duration:g}"]
    setup = TeamSetup.from_scenario(load_scenario(SCENARIO, overrides))
    timer = PhaseTimer()
    with tempfile.TemporaryDirectory(prefix="bench-phases-") as tmp:
        out = Path(tmp)
        log = ChunkLog(out, setup.n_agents, tau=setup.tau, obstacles=setup.obstacles, waypoints=setup.waypoints,
                       meta={**run_metadata(["benchmark"]), "scenario": setup.source})  # fmt: skip
        log.add_step = timer.wrap("log", log.add_step)  # type: ignore[method-assign]
        log.add_cycle = timer.wrap("log", log.add_cycle)  # type: ignore[method-assign]
        cycles = [0]

        def count(t: float, total: float) -> None:
            cycles[0] += 1

        load_before = os.getloadavg()
        with _patched(timer) as untimed:
            t0 = time.perf_counter()
            reached = simulate_to_log(setup, log, count, plant=_TimedPlant(default_plant(setup.limits), timer))
            loop_s = time.perf_counter() - t0
        simulated = log.last_time
        log.close(complete=True, reached=reached)
        t1 = time.perf_counter()
        finalize(out, loop_time=loop_s)
        post_s = time.perf_counter() - t1
    timer.seconds["other"] = loop_s - sum(timer.seconds.values())
    n_cycles = max(cycles[0], 1)
    rows = []
    for name, what, kind in PHASES:
        s = timer.seconds.get(name, 0.0)
        rows.append({"phase": name, "what": what, "kind": kind, "s": s, "calls": timer.calls.get(name, 0),
                     "ms_per_cycle": 1e3 * s / n_cycles, "share": s / loop_s})  # fmt: skip
    rest = sum(r["s"] for r in rows if r["kind"] == "rest")
    config = {"scenario": SCENARIO, "duration_s": duration, "agents": setup.n_agents, "rounds": setup.mpc.rounds,
              "pi_rounds": setup.mpc.pi_rounds, "steps_per_cycle": setup.steps_per_cycle,
              "log_every": setup.log_every, "optimizer": setup.optimizer, "gains": _fields(setup.mpc.gains),
              "target_rest_share": TARGET_REST}  # fmt: skip
    return {
        "name": "cycle_phases",
        "commit": commit(),
        "config": config,
        "simulated_s": simulated,
        "cycles": cycles[0],
        "loop_s": loop_s,
        "ms_per_cycle": 1e3 * loop_s / n_cycles,
        "real_time_factor": simulated / loop_s,
        "post_s": post_s,
        "rows": rows,
        "untimed": untimed,
        "rollout_share": 1.0 - rest / loop_s,
        "rest_share": rest / loop_s,
        "met": rest / loop_s <= TARGET_REST,
        "load_average_before": list(load_before),
        "load_average_after": list(os.getloadavg()),
    }


def _fields(obj: Any) -> dict[str, Any]:
    """A settings object's fields as JSON values (the step rule and gains the run used, whatever they are)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {k: v if isinstance(v, int | float | str | bool | None) else repr(v)
                for k, v in dataclasses.asdict(obj).items()}  # fmt: skip
    return {"repr": repr(obj)}


def commit() -> str | None:
    """The checked-out commit of the repository the benchmark runs from (None outside git)."""
    try:
        out = subprocess.run(["git", "-C", str(Path(__file__).resolve().parent), "describe", "--always", "--dirty"],
                             capture_output=True, text=True, timeout=10)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def run() -> dict[str, Any]:
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--duration", type=float, default=None)
    args, _ = parser.parse_known_args(sys.argv[1:])
    return profile(args.duration)


def print_table(result: dict[str, Any]) -> None:
    cfg = result["config"]
    print(f"{cfg['scenario']}, N = {cfg['agents']}: {result['cycles']} cycles, {result['simulated_s']:.1f} s simulated "
          f"in {result['loop_s']:.1f} s ({result['ms_per_cycle']:.0f} ms per cycle, real-time factor "
          f"{result['real_time_factor']:.2f}); post-processing {result['post_s']:.2f} s")  # fmt: skip
    gains = cfg.get("gains", {})
    print(f"optimizer {cfg.get('optimizer')}, step rule {gains.get('step_rule', '?')}, {cfg['rounds']} rounds "
          f"({cfg['pi_rounds']} PI); commit {result.get('commit')}")  # fmt: skip
    print(f"| {'phase':<16} | {'kind':<8} | {'calls':>6} | {'s':>7} | {'ms / cycle':>10} | {'share':>6} |")
    print(f"|{'-' * 18}|{'-' * 10}|{'-' * 8}|{'-' * 9}|{'-' * 12}|{'-' * 8}|")
    for r in result["rows"]:
        print(f"| {r['phase']:<16} | {r['kind']:<8} | {r['calls']:>6} | {r['s']:>7.2f} | {r['ms_per_cycle']:>10.1f} "
              f"| {r['share']:>6.1%} |")  # fmt: skip
    if result.get("untimed"):
        print(f"not found, so not timed (their time is in other): {', '.join(result['untimed'])}")
    print(
        f"rollouts {result['rollout_share']:.1%} of the loop, the rest {result['rest_share']:.1%} "
        f"(target ≤ {cfg['target_rest_share']:.0%}: {'met' if result['met'] else 'NOT met'})"
    )
    lb, la = result["load_average_before"], result["load_average_after"]
    print(f"load average before {lb[0]:.2f} {lb[1]:.2f} {lb[2]:.2f}, after {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")


if __name__ == "__main__":
    print_table(run())
