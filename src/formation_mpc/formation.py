"""Formations: the offsets τ_i of the agents in the leader frame, and the desired points of eq. (1).

Offsets are arrays of shape (n_agents, 2) [m] in the leader frame (x forward along ψ_l, y to the
left). Every built-in shape is centred on the leader (its centroid is the origin), so scaling the
formation by γ shrinks it about the leader.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc.geometry import rot

SHAPES = ("line", "gt", "wedge", "grid", "circle")


def _centred(points: NDArray[np.float64]) -> NDArray[np.float64]:
    return points - points.mean(axis=0)


def line(n: int, spacing: float = 0.5) -> NDArray[np.float64]:
    """A line abreast of n agents, `spacing` [m] apart, across the direction of travel (along y)."""
    _check_count(n, 1)
    y = (np.arange(n) - (n - 1) / 2.0) * spacing
    return np.stack([np.zeros(n), y], axis=1)


def gt(scale: float = 1.0) -> NDArray[np.float64]:
    """The "GT" of the Georgia Tech logo, 16 agents: a G of 10 and a T of 6, letters about 1.5·scale m tall.

    Neighbouring agents are at least 0.3·scale m apart.

    The text reads along the direction of travel (+x in the leader frame).
    """
    r = 0.75
    g_centre = np.array([-0.95, 0.0])
    # the G: an arc open to the right, a bar in from its right end and a short stroke down from the bar
    arc_deg = np.array([40.0, 85.0, 130.0, 175.0, 220.0, 265.0, 310.0])
    arc = g_centre + r * np.stack([np.cos(np.radians(arc_deg)), np.sin(np.radians(arc_deg))], axis=1)
    bar = np.array([[g_centre[0] + 0.35, 0.0], [g_centre[0] + 0.75, 0.0], [g_centre[0] + 0.75, -0.3]])
    t_bar = np.array([[0.3, 0.75], [0.75, 0.75], [1.2, 0.75]])
    t_stem = np.array([[0.75, 0.3], [0.75, -0.15], [0.75, -0.6]])
    return _centred(np.concatenate([arc, bar, t_bar, t_stem]) * scale)


def wedge(n: int, spacing: float = 0.5, half_angle: float = math.radians(35.0)) -> NDArray[np.float64]:
    """A wedge (V pointing forward) of n agents: one at the apex, the rest alternating on the two arms."""
    _check_count(n, 1)
    k = np.arange(n)
    rank = (k + 1) // 2  # 0, 1, 1, 2, 2, ...
    side = np.where(k % 2 == 1, 1.0, -1.0)
    x = -rank * spacing * math.cos(half_angle)
    y = side * rank * spacing * math.sin(half_angle)
    return _centred(np.stack([x, y], axis=1))


def grid(n: int, spacing: float = 0.5, cols: int | None = None) -> NDArray[np.float64]:
    """n agents on a square grid, `cols` per row across the direction of travel (default ⌈√n⌉)."""
    _check_count(n, 1)
    cols = cols or math.ceil(math.sqrt(n))
    k = np.arange(n)
    x = -(k // cols) * spacing
    y = (k % cols) * spacing
    return _centred(np.stack([x.astype(float), y.astype(float)], axis=1))


def circle(n: int, radius: float = 1.0) -> NDArray[np.float64]:
    """n agents evenly on a circle of `radius` [m] about the leader, the first one straight ahead."""
    _check_count(n, 1)
    a = 2.0 * np.pi * np.arange(n) / n
    return radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def explicit(offsets: ArrayLike) -> NDArray[np.float64]:
    """Offsets given point by point, shape (n_agents, 2) [m]; used as given (not re-centred)."""
    tau = np.asarray(offsets, dtype=float)
    if tau.ndim != 2 or tau.shape[1] != 2 or tau.shape[0] < 1:
        raise ValueError(f"offsets must have shape (n_agents, 2), got {tau.shape}")
    if not np.all(np.isfinite(tau)):
        raise ValueError("offsets must be finite")
    return tau


def shape(name: str, n: int | None = None, spacing: float = 0.5) -> NDArray[np.float64]:
    """A built-in shape by name (see `SHAPES`); `n` is ignored by "gt", which has 16 agents."""
    if name == "gt":
        return gt(scale=spacing / 0.5)
    if n is None:
        raise ValueError(f"shape {name!r} needs a number of agents")
    if name == "line":
        return line(n, spacing)
    if name == "wedge":
        return wedge(n, spacing)
    if name == "grid":
        return grid(n, spacing)
    if name == "circle":
        return circle(n, radius=max(spacing * n / (2.0 * np.pi), spacing))
    raise ValueError(f"unknown formation shape {name!r}; choose one of {', '.join(SHAPES)}")


def desired_points(
    tau: ArrayLike, q_l: ArrayLike, psi_l: ArrayLike, Psi: ArrayLike, gamma: ArrayLike
) -> NDArray[np.float64]:
    """Desired follower positions q_fd = R(ψ_l + Ψ) γ τ + q_l (eq. 1), shape broadcast of (..., 2).

    tau: (..., 2) [m] leader frame; q_l: (..., 2) [m] world; psi_l, Psi: (...) [rad]; gamma: (...) [-].
    """
    tau = np.asarray(tau, dtype=float)
    R = rot(np.asarray(psi_l, dtype=float) + np.asarray(Psi, dtype=float))
    g = np.asarray(gamma, dtype=float)[..., None]
    return np.einsum("...ij,...j->...i", R, g * tau) + np.asarray(q_l, dtype=float)


def _check_count(n: int, least: int) -> None:
    if int(n) != n or n < least:
        raise ValueError(f"number of agents must be an integer ≥ {least}, got {n}")
