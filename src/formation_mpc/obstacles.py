"""Circular obstacles: the avoidance vector field added to the control of eq. (10), and the proximity cost.

Obstacles are an array (M, 3) of rows [x, y, r] [m], world frame. Both functions here are written for
one agent in dual arithmetic; the plant and the horizon rollout call the same code.

**The field [reconstructed; the paper cites a vector-field method, its ref. 18].** At the agent's ε-point p
with nominal command u (the ε-point velocity of eq. 10), each obstacle o contributes a weight
w_o = 1 − S(c_o / d_inf) ∈ [0, 1], S the C¹ smoothstep, c_o = ‖p − p_o‖ − (r_o + margin) the clearance:
w_o = 0 outside the influence band of width d_inf, 1 on and inside the (margin-inflated) surface. The
command becomes

    u' = (Π_o (1 − w_o)) u + Σ_o w_o ‖u‖ F̂_o,   F̂_o = (σ_o t_o + k_n n_o) / ‖σ_o t_o + k_n n_o‖,

with n_o the outward normal, t_o = J n_o the tangent, and σ_o = tanh((u·t_o)/(κ‖u‖) + b) a smooth sign that
turns to the side u already favours (b > 0 breaks the exactly head-on tie towards counter-clockwise).
Far from obstacles u' = u; on the surface the command is tangential with an outward share k_n, so an
agent slides *around* an obstacle instead of stalling in front of it. Everything is C¹ except where
‖u‖ → 0, where the obstacle terms vanish continuously.

**The cost** (ρ_1, docs/math.md §3) is a squared hinge of the centre's clearance inside a band d_cost,
½ max(0, 1 − c/d_cost)², summed over obstacles: bounded with a bounded gradient, never a barrier.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from formation_mpc import dual as d


class FieldParams(NamedTuple):
    """Parameters of the avoidance field and proximity cost (shared by all agents)."""

    d_inf: float = 0.5  #: width of the field's influence band [m]
    margin: float = 0.15  #: inflation of every obstacle radius: robot body plus ε [m]
    k_n: float = 0.5  #: outward share of the field on the surface [-]
    kappa: float = 0.2  #: width of the smooth sign [-]
    bias: float = 0.1  #: tie-break towards counter-clockwise for a head-on approach [-]
    d_cost: float = 0.6  #: width of the proximity-cost band [m]


_TINY = 1e-12


@d.helper
def _beyond(px, py, obstacles, o, margin, band):
    """Whether point p (duals) is at least `band` clear of obstacle o's inflated surface, in plain floats (cheap)."""
    ex = px[0] - obstacles[o, 0]
    ey = py[0] - obstacles[o, 1]
    return math.sqrt(ex * ex + ey * ey + _TINY) - (obstacles[o, 2] + margin) >= band


@d.helper
def _clearance(px, py, obstacles, o, margin):
    """(p − p_o (two duals), ‖p − p_o‖, clearance to the margin-inflated surface), duals."""
    dx = d.addc(px, -obstacles[o, 0])
    dy = d.addc(py, -obstacles[o, 1])
    dist = d.sqrt(d.addc(d.add(d.mul(dx, dx), d.mul(dy, dy)), _TINY))
    return dx, dy, dist, d.addc(dist, -(obstacles[o, 2] + margin))


@d.helper
def avoid(px, py, ux, uy, obstacles, active, n_active, field):
    """Command (u'_x, u'_y) [m/s] of the ε-point after the obstacle field; all duals.

    px, py: ε-point [m]; ux, uy: nominal ε-point command [m/s]; obstacles (M, 3) [x, y, r];
    active: indices into obstacles, the first n_active of which are considered; field: FieldParams.
    """
    if n_active == 0:
        return ux, uy
    u_norm = d.sqrt(d.addc(d.add(d.mul(ux, ux), d.mul(uy, uy)), _TINY))
    keep = d.const(1.0)
    sx = d.const(0.0)
    sy = d.const(0.0)
    inv_band = 1.0 / field.d_inf
    for k in range(n_active):
        o = active[k]
        if _beyond(px, py, obstacles, o, field.margin, field.d_inf):
            continue  # outside the band: weight and its derivatives are exactly zero
        dx, dy, dist, clear = _clearance(px, py, obstacles, o, field.margin)
        w = d.addc(d.neg(d.smoothstep(d.scale(clear, inv_band))), 1.0)
        nx = d.div(dx, dist)
        ny = d.div(dy, dist)
        tx = d.neg(ny)
        ty = nx
        u_t = d.div(d.add(d.mul(ux, tx), d.mul(uy, ty)), u_norm)
        sgn = d.tanh(d.addc(d.scale(u_t, 1.0 / field.kappa), field.bias))
        gx = d.add(d.mul(sgn, tx), d.scale(nx, field.k_n))
        gy = d.add(d.mul(sgn, ty), d.scale(ny, field.k_n))
        g_norm = d.sqrt(d.add(d.mul(gx, gx), d.mul(gy, gy)))
        wu = d.div(d.mul(w, u_norm), g_norm)
        sx = d.add(sx, d.mul(wu, gx))
        sy = d.add(sy, d.mul(wu, gy))
        keep = d.mul(keep, d.addc(d.neg(w), 1.0))
    return d.add(d.mul(keep, ux), sx), d.add(d.mul(keep, uy), sy)


@d.helper
def proximity_cost(qx, qy, obstacles, active, n_active, field):
    """Σ_o ½ max(0, 1 − c_o/d_cost)², c_o the clearance of the agent centre (qx, qy) [m]; a dual."""
    total = d.const(0.0)
    inv_band = 1.0 / field.d_cost
    for k in range(n_active):
        o = active[k]
        if _beyond(qx, qy, obstacles, o, field.margin, field.d_cost):
            continue  # outside the cost band: the hinge and its slope are exactly zero
        _, _, _, clear = _clearance(qx, qy, obstacles, o, field.margin)
        total = d.add(total, d.hinge_sq(d.addc(d.neg(d.scale(clear, inv_band)), 1.0)))
    return total


def as_obstacles(obstacles: ArrayLike | None) -> NDArray[np.float64]:
    """Obstacles as a C-contiguous float array (M, 3) [x, y, r]; M = 0 for None."""
    if obstacles is None:
        return np.zeros((0, 3))
    obs = np.ascontiguousarray(np.asarray(obstacles, dtype=float).reshape(-1, 3))
    if np.any(obs[:, 2] <= 0.0) or not np.all(np.isfinite(obs)):
        raise ValueError("obstacles must be finite rows [x, y, r] with r > 0")
    return obs


def reachable(
    positions: NDArray[np.float64],
    reach: NDArray[np.float64],
    obstacles: NDArray[np.float64],
    field: FieldParams,
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Per agent, the obstacles it can touch within its reach [m] (bounding-distance test).

    positions (N, 2) [m]; reach (N,) [m], e.g. v_max·T + ε. Returns (active (N, M) padded with −1, count (N,)).
    An obstacle is kept when its centre is within reach + r + margin + max(d_inf, d_cost) of the agent:
    beyond that neither the field nor the cost can see it during the horizon.
    """
    n, m = positions.shape[0], obstacles.shape[0]
    if m == 0:
        return np.full((n, 1), -1, dtype=np.int64), np.zeros(n, dtype=np.int64)
    band = max(field.d_inf, field.d_cost) + field.margin
    # a k-d tree over obstacle centres: each agent looks up only the obstacles within its (largest) reach,
    # so the cost is O((N + M) log M + hits), never an N × M array
    tree = cKDTree(obstacles[:, :2])
    radius = reach + float(obstacles[:, 2].max()) + band
    hits = tree.query_ball_point(positions, radius)
    lengths = np.fromiter((len(h) for h in hits), dtype=np.int64, count=n)
    agent = np.repeat(np.arange(n), lengths)
    obs = np.concatenate([np.asarray(h, dtype=np.int64) for h in hits]) if lengths.sum() else np.zeros(0, np.int64)
    dist = np.linalg.norm(positions[agent] - obstacles[obs, :2], axis=1)
    keep = dist <= reach[agent] + obstacles[obs, 2] + band
    agent, obs = agent[keep], obs[keep]
    order = np.lexsort((obs, agent))  # by agent, then obstacle index (the order the kernels visit them)
    agent, obs = agent[order], obs[order]
    count = np.bincount(agent, minlength=n).astype(np.int64)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    active = np.full((n, max(int(count.max(initial=0)), 1)), -1, dtype=np.int64)
    active[agent, np.arange(agent.size) - start[agent]] = obs
    return active, count


def clearance(positions: ArrayLike, obstacles: ArrayLike) -> NDArray[np.float64]:
    """Distance from each position (..., 2) to the nearest obstacle surface [m] (negative inside); inf if none."""
    p = np.asarray(positions, dtype=float)
    obs = as_obstacles(obstacles)
    if obs.shape[0] == 0:
        return np.full(p.shape[:-1], math.inf)
    dist = np.linalg.norm(p[..., None, :] - obs[:, :2], axis=-1) - obs[:, 2]
    return dist.min(axis=-1)
