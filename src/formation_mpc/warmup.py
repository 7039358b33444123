"""Compiling the numerical kernels once, up front, and saying so.

numba compiles the kernels the first time they run and caches the machine code (next to the sources, or in
numba's user cache when that is not writable); later runs load it in about a second. `ensure_compiled`
finds out from numba's cache index whether a run would compile, and if so compiles them on a tiny team
with a message and the time it took; `formation-mpc warmup` does it on request.
"""

from __future__ import annotations

import importlib
import sys
import time
from typing import Any

#: The kernels a run (its simulation and its summary) calls from Python, as module:function; their cache tells
#: whether a run compiles.
#: A test checks that these are exactly the kernels `compile_kernels` compiles (add a new one here). The threaded
#: twins of the batch kernels (`rollout._rollout_threads`, `plant._step_threads`) are not among them: they compile
#: on a team's first batch of `jit.PARALLEL_ROWS` rows or more, which a small team never has; `formation-mpc warmup`
#: compiles them too (THREADED_KERNELS).
RUN_KERNELS = (
    "formation_mpc.rollout:_rollout_loop",
    "formation_mpc.plant:_step_loop",
    "formation_mpc.consensus:_average_kernel",
    "formation_mpc.consensus:_leader_consensus_kernel",
    "formation_mpc.consensus:_metropolis_kernel",
    "formation_mpc.consensus:_push_sum_kernel",
    "formation_mpc.unicycle:_arc_values",
    "formation_mpc.metrics:_lmeds_best",
)
#: The threaded twins of the batch kernels, which only batches of `jit.PARALLEL_ROWS` rows or more run.
THREADED_KERNELS = ("formation_mpc.rollout:_rollout_threads", "formation_mpc.plant:_step_threads")


def _dispatchers(threaded: bool = False) -> list[Any]:
    out = []
    for spec in RUN_KERNELS + (THREADED_KERNELS if threaded else ()):
        mod, name = spec.split(":")
        fn = getattr(importlib.import_module(mod), name, None)
        if fn is not None and hasattr(fn, "_cache"):
            out.append(fn)
    return out


def missing_kernels(threaded: bool = False) -> list[str]:
    """The run kernels (and with `threaded` their threaded twins) without compiled machine code in numba's cache
    (empty: a run loads, not compiles)."""
    missing = []
    for fn in _dispatchers(threaded):
        try:
            index = fn._cache._cache_file._load_index()  # {} when no file, or stale after a source edit
        except Exception:  # numba internals moved: assume it compiles (only the message depends on it)
            index = {}
        if not index:
            missing.append(fn.__name__)
    return missing


def compile_kernels(threaded: bool = False) -> float:
    """Compile (or load) the kernels by simulating two cycles of the built-in paper-line and summarizing them (the
    formation measure's search), and with `threaded` the threaded twins (`THREADED_KERNELS`) by simulating them
    once more with every batch across threads; returns seconds."""
    from formation_mpc.io import summarize
    from formation_mpc.scenario import load_scenario
    from formation_mpc.setup import TeamSetup
    from formation_mpc.sim import simulate

    t0 = time.perf_counter()
    scn = load_scenario("paper-line", ["world.duration=0.8"])
    summarize(simulate(TeamSetup.from_scenario(scn)))
    if threaded:
        from formation_mpc.jit import threads_from

        with threads_from(1):
            simulate(TeamSetup.from_scenario(scn))
    return time.perf_counter() - t0


def ensure_compiled(stream: Any = None) -> float | None:
    """Compile the kernels first if the cache lacks them, with a line before and after on stream (default
    stderr); returns the seconds it took, or None if nothing needed compiling."""
    from formation_mpc.progress import ticking

    out = stream if stream is not None else sys.stderr
    if not missing_kernels():
        return None
    print("compiling the numerical kernels (first run only; they are cached for later runs) ...", file=out,
          flush=True)  # fmt: skip
    with ticking("compiling"):
        seconds = compile_kernels()
    print(f"compiled the kernels in {seconds:.0f} s", file=out, flush=True)
    return seconds
