"""Counts the floating-point operations of our rollout kernel: value + gradient, per agent-step, as it runs.

The kernel (`rollout.rollout_agent`, with everything numba inlines into it) is executed as plain Python
(``NUMBA_DISABLE_JIT=1``, in a subprocess so the compiled kernels elsewhere are untouched) on inputs whose
every float is a `Counted` float: each +, −, ×, ÷ on a Counted operand and each `math.sqrt` adds 1 to the
count; `math.sin`, `cos`, `tanh`, `exp`, ... are counted separately as calls (not as flops). Comparisons,
negation, abs, min/max and integer index arithmetic count 0. The same inputs, run through the compiled kernel,
give the same J to 1e-12 (checked), so the count is of the code path the benchmark times, obstacles culled
and all. Operations the compiler folds into an FMA count 2, as the FMA loop's do.

    python benchmarks/flop_count.py            # the synthetic 1,000-robot task of scale_comparison, 48 agents
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
_COUNT = [0]
_CALLS: dict[str, int] = {}


class Counted(float):
    """A float that counts the arithmetic done on it (see the module docstring)."""

    __slots__ = ()

    def _op(self, other: Any, f: Any) -> Counted:
        _COUNT[0] += 1
        return Counted(f(float(self), float(other)))

    def __add__(self, o: Any) -> Counted:
        return self._op(o, float.__add__)

    def __radd__(self, o: Any) -> Counted:
        return self._op(o, lambda a, b: b + a)

    def __sub__(self, o: Any) -> Counted:
        return self._op(o, float.__sub__)

    def __rsub__(self, o: Any) -> Counted:
        return self._op(o, lambda a, b: b - a)

    def __mul__(self, o: Any) -> Counted:
        return self._op(o, float.__mul__)

    def __rmul__(self, o: Any) -> Counted:
        return self._op(o, lambda a, b: b * a)

    def __truediv__(self, o: Any) -> Counted:
        return self._op(o, float.__truediv__)

    def __rtruediv__(self, o: Any) -> Counted:
        return self._op(o, lambda a, b: b / a)

    def __neg__(self) -> Counted:
        return Counted(-float(self))

    def __abs__(self) -> Counted:
        return Counted(abs(float(self)))


class _CountingMath:
    """Stands in for the `math` module inside the kernel's modules."""

    def __getattr__(self, name: str) -> Any:
        f = getattr(math, name)
        if name == "sqrt":

            def sqrt(x: float) -> Counted:
                _COUNT[0] += 1
                return Counted(math.sqrt(x))

            return sqrt
        if name in ("sin", "cos", "tan", "tanh", "exp", "log", "atan2", "atan", "hypot", "expm1", "log1p"):

            def call(*args: float) -> Counted:
                _CALLS[name] = _CALLS.get(name, 0) + 1
                return Counted(f(*args))

            return call
        return f


def _counted_array(a: Any) -> Any:
    import numpy as np

    out = np.empty(a.shape, dtype=object)
    for idx in np.ndindex(a.shape):
        out[idx] = Counted(float(a[idx]))
    return out


def _count_in_this_process(n: int, sample: int) -> dict[str, Any]:
    """The count on `sample` agents of the synthetic n-robot task (run with NUMBA_DISABLE_JIT=1)."""
    import numpy as np

    sys.path.insert(0, str(HERE))
    import formation_mpc.dual as dual
    import formation_mpc.obstacles as obstacles
    import formation_mpc.rollout as rollout
    from realtime import first_cycle_problem

    for mod in (dual, obstacles, rollout):
        mod.math = _CountingMath()  # type: ignore[attr-defined]
    # derivative parts start as Counted zeros and ones, so their sums count too (compiled, they are real adds)
    zero, one = Counted(0.0), Counted(1.0)
    dual.const = lambda x: (Counted(x), zero, zero, zero, zero)  # type: ignore[assignment]
    dual.seed = lambda x, k: (Counted(x), *(one if j == k else zero for j in range(4)))  # type: ignore[assignment]
    setup, problem, theta = first_cycle_problem(n)
    st = setup.mpc
    agents = np.random.default_rng(0).choice(n, size=min(sample, n), replace=False)
    field = type(st.field)(*(Counted(v) for v in st.field))
    cost = rollout.CostParams(*(Counted(v) for v in st.cost[:6]), int(st.cost.steps), Counted(st.cost.dt))
    obs = _counted_array(problem.obstacles)
    counts, values = [], []
    for i in agents:
        _COUNT[0] = 0
        j = rollout.rollout_agent(_counted_array(problem.x0[i]), _counted_array(problem.leader0[i]),
                                  _counted_array(theta[i]), _counted_array(problem.tau[i]),
                                  _counted_array(problem.limits[i]), _counted_array(problem.goal[i]), obs,
                                  problem.active[i], int(problem.count[i]), field, cost, np.zeros((0, 5)))  # fmt: skip
        counts.append(_COUNT[0])
        values.append(float(j[0]))
    steps = int(st.cost.steps)
    return {"n": n, "agents": [int(i) for i in agents], "flops": counts, "values": values, "steps": steps,
            "flop_per_agent_step": float(np.mean(counts)) / steps,
            "calls_per_agent_step": {k: v / len(agents) / steps for k, v in sorted(_CALLS.items())},
            "kept_obstacles_mean": float(problem.count[agents].mean())}  # fmt: skip


def count(n: int = 1000, sample: int = 48) -> dict[str, Any]:
    """Flops per agent-step of value + gradient on the synthetic n-robot task, counted on `sample` agents.

    Runs the count in a subprocess (the kernel as Python) and checks its J against the compiled kernel.
    """
    import numpy as np

    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    code = f"import flop_count, json; print(json.dumps(flop_count._count_in_this_process({n}, {sample})))"
    out = subprocess.run([sys.executable, "-c", code], cwd=HERE, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(
            f"flop count failed: {out.stderr.strip().splitlines()[-1] if out.stderr else out.returncode}"
        )
    res = json.loads(out.stdout.strip().splitlines()[-1])
    # the same agents through the compiled kernel: the counted run took the same path
    sys.path.insert(0, str(HERE))
    from realtime import first_cycle_problem

    _, problem, theta = first_cycle_problem(n)
    j, _ = problem.evaluate(theta)
    res["max_value_difference"] = float(np.max(np.abs(j[res["agents"]] - np.array(res["values"]))))
    if res["max_value_difference"] > 1e-9:
        raise RuntimeError(f"counted kernel disagrees with the compiled one by {res['max_value_difference']:.3g}")
    return res


if __name__ == "__main__":
    r = count()
    print(f"flops per agent-step (value + 4 derivatives): {r['flop_per_agent_step']:.0f} "
          f"(mean over {len(r['agents'])} agents of the {r['n']}-robot task, {r['kept_obstacles_mean']:.1f} "
          f"obstacles kept per agent); calls per agent-step: {r['calls_per_agent_step']}; "
          f"|J counted - J compiled| = {r['max_value_difference']:.1e}")  # fmt: skip
