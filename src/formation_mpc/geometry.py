"""Planar geometry of the paper's Sec. II: heading vectors h(ψ), the rotation J by +90°, rotations R(a).

NumPy functions broadcast over leading axes; angles in rad, points in m, world frame.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc.jit import njit

#: J = [[0, −1], [1, 0]]: rotation by +90°, so that d/dt h(ψ) = ψ̇ J h(ψ).
J: NDArray[np.float64] = np.array([[0.0, -1.0], [1.0, 0.0]])


def h(psi: ArrayLike) -> NDArray[np.float64]:
    """Heading unit vector [cos ψ, sin ψ]; shape (..., 2) for ψ of shape (...)."""
    psi = np.asarray(psi, dtype=float)
    return np.stack([np.cos(psi), np.sin(psi)], axis=-1)


def rot(a: ArrayLike) -> NDArray[np.float64]:
    """Rotation matrix R(a) = [[cos a, −sin a], [sin a, cos a]]; shape (..., 2, 2)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    return np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)


def wrap_angle(a: ArrayLike) -> NDArray[np.float64]:
    """Angle wrapped to [−π, π), elementwise."""
    a = np.asarray(a, dtype=float)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@njit(cache=True, inline="always")
def wrap_angle_scalar(a: float) -> float:
    """Angle wrapped to [−π, π) (numba scalar form of `wrap_angle`)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
