"""Robot-to-robot safety, distributed: a filter on each robot's (v, ω) from the poses of the robots it has heard,
and the MPC's separation term that keeps the plan from asking for what the filter forbids.

    >>> import numpy as np
    >>> from formation_mpc.follower import limits_array
    >>> from formation_mpc.safety import SafetyParams, filter_commands
    >>> poses = np.array([[0.0, 0.0, 0.0], [0.15, 0.0, np.pi]])  # head-on, 0.15 m apart
    >>> u = np.array([[0.5, 0.0], [0.5, 0.0]])
    >>> filter_commands(poses, u, limits_array(0.1, 1.5, 1.0, 4.0, 2), SafetyParams(0.1, 10.0), 0.01).round(3).tolist()
    [[0.25, 0.0], [0.25, 0.0]]

**The filter** is a discrete-time control barrier function on the distance between robot centres. Over one plant
step dt of the exact unicycle (the input held, `unicycle.arc_h`), robot i moves by the chord
Δ_i = v dt sinc(ω dt/2) h(ψ + ω dt/2), and since the norm is convex, the distance d = ‖q_i − q_j‖ to robot j
after the step is at least d + r̂ · (Δ_i − Δ_j), r̂ = (q_i − q_j)/d. Each robot takes half of the allowed approach:
it keeps its ω and limits its v so that

    r̂ · Δ_i ≥ −½ α dt (d − D)                                        for every robot j it has heard,

an interval for v that always holds 0 while d ≥ D (so it never conflicts with the speed limits, and v is only
reduced). If both robots of a pair do so from the same poses (or j stands), d − D shrinks by at most the factor
(1 − α dt) per step: two robots that start at least D apart never come closer than D (α dt ≤ 1). The filter
leaves a command that needs no change exactly as it is, and acts only within D + 2 v_max/α of a neighbour.

What it does not do: it holds robots apart but does not steer them around each other (the avoidance field and
the plan do that), obstacles and walls are the field's (a robot squeezed between a neighbour and an obstacle
may stop); with poses that are late (the runtime's POSE messages, extrapolated on the sender's last command) or a
plant that is not the exact unicycle, the bound holds up to the error of the poses.

**The separation term** of the MPC cost (`RolloutProblem`, weight ρ_s) is the proximity cost of the formation's
own desired points: ρ_s Σ_j ½ max(0, 1 − (γ d_ij − D)/b)², d_ij = ‖τ_i − τ_j‖, b = D/2, over the formation
neighbours j of agent i. Desired points are γ d_ij apart at every time (the formation is rigid), so the term asks
the plan not to shrink the formation below 1.5 D, where the filter would have to hold robots apart.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from formation_mpc import backend, numpy_kernels
from formation_mpc.follower import V_MAX, as_limits
from formation_mpc.jit import njit

#: The filter keeps robots this much [m] beyond the minimum distance: room for the plant's rounding.
ROUNDING_MARGIN = 1e-6
_TINY = 1e-12


class SafetyParams(NamedTuple):
    """The filter's parameters: the minimum centre distance D [m] and the barrier's rate α [1/s]."""

    distance: float
    gain: float


# -------------------------------------------------------------------------------------------------- the filter


@njit(cache=True)
def _filter_one(pose, u, lim, others, nbr, count, distance, gain, dt, out):
    v = u[0]
    w = u[1]
    half = 0.5 * w * dt
    sinc = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
    hx = math.cos(pose[2] + half) * sinc
    hy = math.sin(pose[2] + half) * sinc
    lo = -math.inf
    hi = math.inf
    for k in range(count):
        j = nbr[k]
        dx = pose[0] - others[j, 0]
        dy = pose[1] - others[j, 1]
        dist = math.sqrt(dx * dx + dy * dy)
        if dist < _TINY:
            continue  # the same place: no direction to keep apart in
        a = (dx * hx + dy * hy) / dist
        b = -0.5 * gain * (dist - distance)
        if a > _TINY:
            lo = max(lo, b / a)
        elif a < -_TINY:
            hi = min(hi, b / a)
    if v < lo or v > hi:
        v = min(max(v, lo), hi)
        cap = min(lim[0], lim[2] - lim[3] * abs(w))  # within the speed and wheel limits (a robot too close backs off)
        v = min(max(v, -cap), cap)
    out[0] = v
    out[1] = w


@njit(cache=True)
def _filter_batch(poses, u, lim, others, nbr, count, distance, gain, dt, out):
    # one thread: a robot's few neighbours cost less than waking a second one (measured at N = 1,000 under load:
    # 23 µs per robot with prange, mostly the parallel region's wait)
    for i in range(poses.shape[0]):
        _filter_one(poses[i], u[i], lim[i], others, nbr[i], count[i], distance, gain, dt, out[i])


def filter_commands(
    poses: ArrayLike,
    u: ArrayLike,
    limits: ArrayLike,
    params: SafetyParams,
    dt: float,
    others: ArrayLike | None = None,
    nbr: NDArray[np.int64] | None = None,
    count: NDArray[np.int64] | None = None,
) -> NDArray[np.float64]:
    """The commands (K, 2) [v m/s, ω rad/s] of K robots after the filter.

    poses (K, 3) the robots' poses; u (K, 2) their commands; limits (K, 6) their rows of `follower.limits_array`;
    dt the plant step [s]; others (M, 2 or 3) the neighbours' positions and nbr (K, J) / count (K,) each robot's
    neighbours among them (ids into others, the first count[k] of row k). Without others: the K robots are each
    other's neighbours, all pairs.
    """
    x = np.ascontiguousarray(np.asarray(poses, dtype=float).reshape(-1, 3))
    cmd = np.ascontiguousarray(np.asarray(u, dtype=float).reshape(-1, 2))
    lim = np.ascontiguousarray(as_limits(limits, x.shape[0])[:, V_MAX:])  # v_max, ω_max, wheel_max, b/2
    if others is None:
        others_xy = np.ascontiguousarray(x[:, :2])
        n = x.shape[0]
        nbr = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64).reshape(n, max(n - 1, 1))
        if n == 1:
            nbr[:] = -1
        count = np.full(n, n - 1, dtype=np.int64)
    else:
        others_xy = np.ascontiguousarray(np.asarray(others, dtype=float).reshape(-1, np.shape(others)[-1])[:, :2])
        assert nbr is not None
        assert count is not None
    d = float(params.distance) + ROUNDING_MARGIN
    if backend.current() == "numpy":
        return numpy_kernels.safety_filter(x, cmd, lim, others_xy, nbr, count, d, float(params.gain), float(dt))
    out = np.empty_like(cmd)
    _filter_batch(x, cmd, lim, others_xy, np.ascontiguousarray(nbr), np.ascontiguousarray(count), d,
                  float(params.gain), float(dt), out)  # fmt: skip
    return out


def reach(params: SafetyParams, v_max: float) -> float:
    """How far [m] from a neighbour the filter can act: D + 2 v_max/α (beyond it the limit on v exceeds v_max)."""
    return float(params.distance + ROUNDING_MARGIN + 2.0 * v_max / params.gain)


def neighbour_lists(positions: ArrayLike, radius: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(nbr (N, K) padded with −1, count (N,)): for each of N positions (N, 2) the others within `radius` [m], in
    ascending order (a k-d tree: O(N log N + pairs))."""
    p = np.asarray(positions, dtype=float).reshape(-1, 2)
    n = p.shape[0]
    pairs = cKDTree(p).query_pairs(radius, output_type="ndarray") if n > 1 else np.zeros((0, 2), dtype=np.int64)
    a = np.concatenate([pairs[:, 0], pairs[:, 1]]).astype(np.int64)
    b = np.concatenate([pairs[:, 1], pairs[:, 0]]).astype(np.int64)
    order = np.lexsort((b, a))
    a, b = a[order], b[order]
    count = np.bincount(a, minlength=n).astype(np.int64)
    start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    nbr = np.full((n, max(int(count.max(initial=0)), 1)), -1, dtype=np.int64)
    nbr[a, np.arange(a.size) - start[a]] = b
    return nbr, count


def team_filter(poses: ArrayLike, u: ArrayLike, limits: NDArray[np.float64], params: SafetyParams,
                dt: float) -> NDArray[np.float64]:  # fmt: skip
    """`filter_commands` for a team (N robots, poses (N, 3)), each hearing the poses of the robots within the
    filter's reach (as a node hears its peers' POSE messages)."""
    x = np.ascontiguousarray(np.asarray(poses, dtype=float).reshape(-1, 3))
    nbr, count = neighbour_lists(x[:, :2], reach(params, float(np.max(limits[:, 2]))))
    if not count.any():
        return np.asarray(u, dtype=float)
    return filter_commands(x, u, limits, params, dt, x[:, :2], nbr, count)


def extrapolate(poses: ArrayLike, inputs: ArrayLike, age: ArrayLike) -> NDArray[np.float64]:
    """Poses (K, 3) moved on the arcs of their last commands (K, 2) for age (K,) [s]: where a heard robot is now,
    had it kept its command (the POSE messages carry both)."""
    from formation_mpc.unicycle import step_exact

    p = np.asarray(poses, dtype=float).reshape(-1, 3)
    u = np.nan_to_num(np.asarray(inputs, dtype=float).reshape(-1, 2))
    return step_exact(p, u[:, 0], u[:, 1], np.maximum(np.asarray(age, dtype=float), 0.0))


# ------------------------------------------------------------------------------------------ the separation term


class Separation(NamedTuple):
    """The MPC's separation term: minimum distance D [m], weight ρ_s, and each agent's formation distances."""

    distance: float
    weight: float
    #: (N, K) each agent's distances ‖τ_i − τ_j‖ [m] to the formation neighbours j the term can see (inf: none)
    pairs: NDArray[np.float64]

    def rows(self, ids: ArrayLike | None, n: int) -> NDArray[np.float64]:
        """The formation distances (n, K) of the agents `ids` (default 0..n−1)."""
        return self.pairs[:n] if ids is None else self.pairs[np.asarray(ids, dtype=np.int64)]


def separation_pairs(tau: ArrayLike, distance: float, gamma_min: float) -> NDArray[np.float64]:
    """(N, K) per agent the distances between its offset and the others' that the separation term can reach: those
    with γ d_ij < 1.5 D for some γ ≥ gamma_min; padded with inf."""
    t = np.asarray(tau, dtype=float).reshape(-1, 2)
    n = t.shape[0]
    nbr, count = neighbour_lists(t, 1.5 * distance / max(gamma_min, 1e-9))
    out = np.full(nbr.shape, np.inf)
    rows = np.repeat(np.arange(n), count)
    cols = np.concatenate([np.arange(c) for c in count]) if n else np.zeros(0, dtype=np.int64)
    out[rows, cols] = np.linalg.norm(t[rows] - t[nbr[rows, cols]], axis=1)
    return out


def separation_cost(gamma: NDArray[np.float64], pairs: NDArray[np.float64], distance: float,
                    weight: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:  # fmt: skip
    """(J (..., N), ∂J/∂γ (..., N)) of ρ_s Σ_j ½ max(0, 1 − (γ d_ij − D)/b)², b = D/2, for γ (..., N) and the
    agents' formation distances pairs (N, K)."""
    band = 0.5 * distance
    seen = np.isfinite(pairs)
    d = np.where(seen, pairs, 0.0)
    x = np.where(seen, np.maximum(0.0, 1.0 - (gamma[..., None] * d - distance) / band), 0.0)
    return weight * 0.5 * (x * x).sum(axis=-1), -weight * (x * d).sum(axis=-1) / band
