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

**Walls** (`world.bounds`) are obstacles of the same bands whose surface is a straight line: the wall x = xmin
has the clearance c = x − xmin − margin and the normal n = (1, 0) into the arena, the other three likewise. A
wall acts on the command after the obstacles: with the same weight w it blends the command's normal component
u·n towards the inward k_n ‖u‖ and keeps its tangential one,

    u' = u + w (k_n ‖u‖ − u·n) n,

so on the (margin-inflated) wall the ε-point moves inwards at k_n ‖u‖ and slides along the wall the way it was
going (in a corner both walls push it in; a tangential field of each would add up to a push out of the corner).
The ε-point never crosses the inflated wall, and with margin ≥ ε neither does the robot's centre. The cost
counts a wall as an obstacle: ½ max(0, 1 − c/d_cost)².
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from formation_mpc import dual as d


class FieldParams(NamedTuple):
    """Parameters of the avoidance field and proximity cost (shared by all agents), and the arena's walls."""

    d_inf: float = 0.5  #: width of the field's influence band [m]
    margin: float = 0.15  #: inflation of every obstacle radius: robot body plus ε [m]
    k_n: float = 0.5  #: outward share of the field on the surface [-]
    kappa: float = 0.2  #: width of the smooth sign [-]
    bias: float = 0.1  #: tie-break towards counter-clockwise for a head-on approach [-]
    d_cost: float = 0.6  #: width of the proximity-cost band [m]
    #: the arena's walls x = xmin, x = xmax, y = ymin, y = ymax [m] (world.bounds; ±inf: none), moved inwards by
    #: the margin like an obstacle's surface
    xmin: float = -math.inf
    xmax: float = math.inf
    ymin: float = -math.inf
    ymax: float = math.inf

    @property
    def has_walls(self) -> bool:
        """Whether any wall is set."""
        return bool(np.isfinite([self.xmin, self.xmax, self.ymin, self.ymax]).any())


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
def _wall(k, field):
    """Wall k (0..3: xmin, xmax, ymin, ymax) as (n_x, n_y, offset): clearance n · p − offset − margin, n inwards.

    An absent wall (±inf) has offset −inf: every point is beyond any band of it."""
    if k == 0:
        return 1.0, 0.0, field.xmin
    if k == 1:
        return -1.0, 0.0, -field.xmax
    if k == 2:
        return 0.0, 1.0, field.ymin
    return 0.0, -1.0, -field.ymax


@d.helper
def _wall_clear(px, py, nx, ny, off, margin):
    """Clearance (a dual) of point p (duals) to a wall's margin-inflated line n · p = offset."""
    return d.addc(d.add(d.scale(px, nx), d.scale(py, ny)), -(off + margin))


@d.helper
def avoid(px, py, ux, uy, obstacles, active, n_active, field):
    """Command (u'_x, u'_y) [m/s] of the ε-point after the obstacle field; all duals.

    px, py: ε-point [m]; ux, uy: nominal ε-point command [m/s]; obstacles (M, 3) [x, y, r];
    active: indices into obstacles, the first n_active of which are considered; field: FieldParams.
    """
    walls = field.xmin > -math.inf or field.xmax < math.inf or field.ymin > -math.inf or field.ymax < math.inf
    if n_active == 0 and not walls:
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
    if n_active > 0:
        ux, uy = d.add(d.mul(keep, ux), sx), d.add(d.mul(keep, uy), sy)
    if not walls:
        return ux, uy
    # the walls act on the command after the obstacles: each blends the command's normal component u_n towards the
    # inward k_n ‖u‖ and keeps the tangential one, u' = u + w (k_n ‖u‖ − u_n) n, in the order xmin, xmax, ymin,
    # ymax (axis-aligned: an x wall changes u_x only, a y wall u_y only)
    w_norm = d.sqrt(d.addc(d.add(d.mul(ux, ux), d.mul(uy, uy)), _TINY))
    for k in range(4):
        nx0, ny0, off = _wall(k, field)
        if nx0 * px[0] + ny0 * py[0] - off - field.margin >= field.d_inf:
            continue  # outside the band (always for an absent wall)
        clear = _wall_clear(px, py, nx0, ny0, off, field.margin)
        w = d.addc(d.neg(d.smoothstep(d.scale(clear, inv_band))), 1.0)
        u_n = d.add(d.scale(ux, nx0), d.scale(uy, ny0))
        push = d.mul(w, d.sub(d.scale(w_norm, field.k_n), u_n))
        ux = d.add(ux, d.scale(push, nx0))
        uy = d.add(uy, d.scale(push, ny0))
    return ux, uy


@d.helper
def proximity_cost(qx, qy, obstacles, active, n_active, field):
    """Σ_o ½ max(0, 1 − c_o/d_cost)², c_o the clearance of the agent centre (qx, qy) [m] to obstacle o or a wall;
    a dual."""
    total = d.const(0.0)
    inv_band = 1.0 / field.d_cost
    for k in range(n_active):
        o = active[k]
        if _beyond(qx, qy, obstacles, o, field.margin, field.d_cost):
            continue  # outside the cost band: the hinge and its slope are exactly zero
        _, _, _, clear = _clearance(qx, qy, obstacles, o, field.margin)
        total = d.add(total, d.hinge_sq(d.addc(d.neg(d.scale(clear, inv_band)), 1.0)))
    walls = field.xmin > -math.inf or field.xmax < math.inf or field.ymin > -math.inf or field.ymax < math.inf
    for k in range(4 if walls else 0):
        nx0, ny0, off = _wall(k, field)
        if nx0 * qx[0] + ny0 * qy[0] - off - field.margin >= field.d_cost:
            continue
        clear = _wall_clear(qx, qy, nx0, ny0, off, field.margin)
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
    # sqrt(dx² + dy²) is what np.linalg.norm over the last axis computes, bit for bit, without the (..., M, 2)
    # temporary and its strided reduction (6x faster for the run log's chunks of 1,000 robots and 20 obstacles)
    dx = p[..., 0, None] - obs[:, 0]
    dy = p[..., 1, None] - obs[:, 1]
    return (np.sqrt(dx * dx + dy * dy) - obs[:, 2]).min(axis=-1)
