"""numba's `njit` and `prange`, or plain-Python stand-ins where numba is not installed.

The kernels are written so that they also run as ordinary Python functions (tuples of floats, `range`
loops): without numba the package still imports and runs, with the NumPy backend (`formation_mpc.backend`)
doing the heavy work. This is how an exported Robotarium experiment runs on servers that offer NumPy but not
numba. With numba installed, nothing changes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

try:
    from numba import njit, prange

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised by the exported experiment's test in a numba-free venv
    HAVE_NUMBA = False
    prange = range  # type: ignore[misc]

    def njit(*args: Any, **kwargs: Any) -> Any:  # type: ignore[no-redef]
        """Without numba: the function itself (`@njit` and `@njit(...)` both)."""
        if len(args) == 1 and callable(args[0]) and not kwargs:
            return args[0]

        def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
            return fn

        return wrap


if HAVE_NUMBA:
    from numba import types
    from numba.extending import intrinsic

    @intrinsic
    def _fma(typingctx: Any, x: Any, y: Any, z: Any) -> Any:
        """fma(x, y, z) in compiled code: x y + z rounded once (LLVM's fma: the CPU's fused multiply-add, or
        libm's where it has none)."""
        if not all(isinstance(t, types.Float) for t in (x, y, z)):
            return None
        sig = types.float64(types.float64, types.float64, types.float64)

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            args = [context.cast(builder, v, t, types.float64) for v, t in zip(args, signature.args, strict=True)]
            return builder.fma(*args)

        return sig, codegen

    fma = cast(Callable[[float, float, float], float], _fma)

else:  # pragma: no cover - exercised by the exported experiment's test in a numba-free venv

    def _fma_exact(x: float, y: float, z: float) -> float:
        """x y + z rounded once (exact in rationals, then rounded: slow, but no kernel runs without numba)."""
        from fractions import Fraction

        return float(Fraction(x) * Fraction(y) + Fraction(z))

    fma = _fma_exact


#: The decorators of the kernels Python calls: compiled on first use and cached, with a Python entry but no C
#: entry (numba would build and compile a C-callable wrapper of each too, which nothing here calls).
_NO_C_ENTRY: dict[str, Any] = {"no_cfunc_wrapper": True}
kernel: Any = njit(cache=True, **_NO_C_ENTRY)
threaded_kernel: Any = njit(cache=True, parallel=True, **_NO_C_ENTRY)

#: The fewest rows (agents, or agents times parameter sets) a batch kernel (`rollout.rollout_batch`, the plant
#: step) runs across threads with `prange`; fewer run in a plain loop on one thread. Each row is the same compiled
#: per-agent function either way, so the numbers are the same bit for bit, and the threaded kernel is compiled
#: only when the first batch this large comes: numba compiles a `prange` loop a second time as a gufunc, which
#: was a third of a small team's first-run compile time (paper-line).
PARALLEL_ROWS = 32
_threads_from = [PARALLEL_ROWS]


def run_threaded(rows: int) -> bool:
    """Whether a batch kernel runs `rows` rows across threads (from `PARALLEL_ROWS` on)."""
    return rows >= _threads_from[0]


@contextmanager
def threads_from(rows: int) -> Iterator[None]:
    """Batches of `rows` rows or more run across threads inside the block (`warmup` compiles the threaded kernels
    on a small team so)."""
    before = _threads_from[0]
    _threads_from[0] = rows
    try:
        yield
    finally:
        _threads_from[0] = before


def kernel_array(a: ArrayLike) -> NDArray[np.float64]:
    """`a` as a writable C-contiguous float64 array, the one layout the kernels are compiled for (copied only if
    needed): a read-only or strided array is another numba type, and each one more compilation on a first run."""
    out = np.ascontiguousarray(a, dtype=np.float64)
    return out if out.flags.writeable else out.copy()


__all__ = [
    "HAVE_NUMBA",
    "PARALLEL_ROWS",
    "fma",
    "kernel",
    "kernel_array",
    "njit",
    "prange",
    "run_threaded",
    "threaded_kernel",
    "threads_from",
]
