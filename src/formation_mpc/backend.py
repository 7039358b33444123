"""Which implementation runs the hot path: the compiled numba kernels or their NumPy mirror.

    >>> from formation_mpc import backend
    >>> with backend.use("numpy"):
    ...     backend.current()
    'numpy'

The hot path is each MPC rollout with its exact gradient (`RolloutProblem.evaluate`), each robot's model step
(`plant.plant_step`, the controller's prediction) and the ε-point commands (`controller.commands`).
"numba" runs the compiled kernels (the default where numba is installed); "numpy" runs `numpy_kernels`, the same
formulas in forward-mode dual arithmetic vectorized over agents, equal to the kernels to rounding (the tests
compare to 1e-9). "numpy" needs only NumPy, so it runs where numba cannot be installed, e.g. on the
Robotarium's servers. The selection is module-wide: `set_backend` or, for a block, `use`.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from formation_mpc.errors import UsageError
from formation_mpc.jit import HAVE_NUMBA

#: The backends, in order of preference.
BACKENDS = ("numba", "numpy")

_current = "numba" if HAVE_NUMBA else "numpy"


def current() -> str:
    """The backend in use: "numba" or "numpy"."""
    return _current


def set_backend(name: str) -> None:
    """Select the backend ("numba" or "numpy") for everything that follows."""
    global _current
    if name not in BACKENDS:
        raise UsageError(f"backend must be one of {', '.join(BACKENDS)}, got {name!r}")
    if name == "numba" and not HAVE_NUMBA:
        raise UsageError("backend 'numba' needs numba installed (pip install numba), or choose --backend numpy")
    _current = name


@contextmanager
def use(name: str) -> Iterator[None]:
    """The backend `name` inside the block, the previous one after it."""
    before = _current
    set_backend(name)
    try:
        yield
    finally:
        set_backend(before)
