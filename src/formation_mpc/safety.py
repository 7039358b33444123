"""Robot-to-robot safety, distributed: a filter on each robot's (v, ω) from the poses of the robots it has heard,
and the MPC's separation term that keeps the plan from asking for what the filter forbids.

    >>> import numpy as np
    >>> from formation_mpc.follower import limits_array
    >>> from formation_mpc.safety import SafetyParams, filter_commands
    >>> poses = np.array([[0.0, 0.0, 0.0], [0.15, 0.0, np.pi]])  # head-on, 0.15 m apart
    >>> u = np.array([[0.5, 0.0], [0.5, 0.0]])
    >>> lim = limits_array(0.1, 1.5, 1.0, 4.0, 2)
    >>> filter_commands(poses, u, lim, SafetyParams(0.1, 10.0), 0.01).round(3).tolist()
    [[0.25, 0.0], [0.25, 0.0]]
    >>> filter_commands(poses, u, lim, SafetyParams(0.1, 10.0, steer=True), 0.01).round(3).tolist()  # turn right
    [[0.15, -1.75], [0.15, -1.75]]

The filter has two stages, both from the poses alone: it steers the command (if `steer`), then limits its speed.

**The speed limit** is a discrete-time control barrier function on the distance between robot centres. Over one
plant step dt of the exact unicycle (the input held, `unicycle.arc_h`), robot i moves by the chord
Δ_i = v dt sinc(ω dt/2) h(ψ + ω dt/2), and since the norm is convex, the distance d = ‖q_i − q_j‖ to robot j
after the step is at least d + r̂ · (Δ_i − Δ_j), r̂ = (q_i − q_j)/d. Each robot takes half of the allowed approach:
it keeps its ω and limits its v so that

    r̂ · Δ_i ≥ −½ α dt (d − D)                                        for every robot j it has heard,

an interval for v that always holds 0 while d ≥ D (so it never conflicts with the speed limits, and v is only
reduced). If both robots of a pair do so from the same poses (or j stands), d − D shrinks by at most the factor
(1 − α dt) per step: two robots that start at least D apart never come closer than D (α dt ≤ 1). The argument
holds for whatever ω the robot applies (the chord is that ω's), so the steering before it cannot break it.

**The steering** (`safety.steer: true`) turns a robot around the robots it closes on, so that the speed limit
does not stop it nose to nose. The command is the velocity of the robot's ε-point p = q + ε h(ψ) (the
follower's ε, `limits` column EPS): u = v h(ψ) + ε ω h⊥(ψ), a one-to-one map of (v, ω) (eq. 9 of the follower in
reverse). Toward every heard robot j the steering asks

    r̂ · u ≥ −½ α (d − 1.2 D)

(1.2 D: the speed limit keeps slack to slide along a neighbour). Where u falls short by s > 0 it is pushed by
s (r̂ + ½ J r̂), J the turn by +90°: the push cancels the approach and adds half as much to the robot's right as
seen facing j, so two robots that meet head on both swerve to their right and pass. The pushes are applied in turn
over the heard robots, three passes; (v, ω) = (h · u, h⊥ · u / ε) is then scaled into the speed, turn and wheel
limits as the follower's saturation does. A command that closes on nobody that fast is not touched, so the filter
leaves a command that needs no change exactly as it is; it acts within D + 2 v_max/α of a neighbour (the speed
limit) and 1.2 D + 2 ‖u‖/α (the steering).

What it does not do: obstacles and walls are the field's (the steering does not see them: a robot squeezed
between a neighbour and an obstacle may still stop); with poses that are late (the runtime's POSE messages,
extrapolated on the sender's last command) or a plant that is not the exact unicycle, the bound holds up to the
error of the poses.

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
from formation_mpc.follower import EPS, V_MAX, as_limits
from formation_mpc.jit import kernel
from formation_mpc.obstacles import FieldParams

#: The filter keeps robots this much [m] beyond the minimum distance: room for the plant's rounding.
ROUNDING_MARGIN = 1e-6
_TINY = 1e-12
#: Passes of the steering projections over a robot's heard neighbours (a later push can undo an earlier one).
STEER_PASSES = 3
#: The share of a steering push that goes to the robot's right of the neighbour (two robots meeting head on
#: turn apart instead of stopping nose to nose).
STEER_SIDE = 0.5
#: The steering keeps robots from closing in below this many minimum distances (the speed limit below it).
STEER_DISTANCE = 1.2


class SafetyParams(NamedTuple):
    """The filter's parameters: the minimum centre distance D [m], the barrier's rate α [1/s], and whether it
    steers (turns a robot around the robots it closes on before limiting its speed; `safety.steer`)."""

    distance: float
    gain: float
    steer: bool = False


# -------------------------------------------------------------------------------------------------- the filter


@kernel
def _neighbour_offset(pose, others, nbr, k):
    """The robot's k-th heard neighbour: (dx, dy) from it to the robot [m] and their distance [m]
    (`numpy_kernels._neighbour_offsets` for one row)."""
    j = nbr[k]
    dx = pose[0] - others[j, 0]
    dy = pose[1] - others[j, 1]
    return dx, dy, math.sqrt(dx * dx + dy * dy)


@kernel
def _steer_one(pose, u, lim, others, nbr, count, distance, gain, fence):
    """(v, ω, moved): the command with its ε-point velocity pushed off the heard robots (see the module)."""
    v = u[0]
    w = u[1]
    eps = lim[0]
    c = math.cos(pose[2])
    s = math.sin(pose[2])
    ux = v * c - eps * w * s  # the ε-point's velocity of the command
    uy = v * s + eps * w * c
    keep = STEER_DISTANCE * distance
    cut = keep + 2.0 * math.sqrt(ux * ux + uy * uy) / gain  # no farther neighbour can bind the command
    moved = False
    for _ in range(STEER_PASSES):
        for k in range(count):
            ex, ey, dist = _neighbour_offset(pose, others, nbr, k)
            if dist < _TINY or dist >= cut:
                continue
            ex /= dist
            ey /= dist
            short = -0.5 * gain * (dist - keep) - (ex * ux + ey * uy)
            if short > 0.0:  # closing faster than the barrier allows: push out, and a share to the right
                ux += short * (ex - STEER_SIDE * ey)
                uy += short * (ey + STEER_SIDE * ex)
                moved = True
    if not moved:
        return v, w, False
    # the field's obstacles and walls: within its band, the ε-point may close on none faster than the command did
    px = pose[0] + eps * c
    py = pose[1] + eps * s
    u0x = v * c - eps * w * s
    u0y = v * s + eps * w * c
    for o in range(fence.shape[0]):
        if fence[o, 3] > 0.0:  # an obstacle [x, y, inflated radius, band]
            nx = px - fence[o, 0]
            ny = py - fence[o, 1]
            dist = math.sqrt(nx * nx + ny * ny)
            if dist < _TINY or dist - fence[o, 2] >= fence[o, 3]:
                continue
            nx /= dist
            ny /= dist
        else:  # a wall [n_x, n_y, offset, −band]: clearance n · p − offset
            nx = fence[o, 0]
            ny = fence[o, 1]
            if nx * px + ny * py - fence[o, 2] >= -fence[o, 3]:
                continue
        short = min(nx * u0x + ny * u0y, 0.0) - (nx * ux + ny * uy)
        if short > 0.0:
            ux += short * nx
            uy += short * ny
    v = c * ux + s * uy
    w = (c * uy - s * ux) / eps
    scale = 1.0
    av = abs(v)
    aw = abs(w)
    if av > lim[2]:
        scale = min(scale, lim[2] / av)
    if aw > lim[3]:
        scale = min(scale, lim[3] / aw)
    if av + lim[5] * aw > lim[4]:
        scale = min(scale, lim[4] / (av + lim[5] * aw))
    return v * scale, w * scale, True


@kernel
def _filter_one(pose, u, lim, others, nbr, count, distance, gain, dt, steer, fence, out):
    v = u[0]
    w = u[1]
    if steer:
        v, w, _ = _steer_one(pose, u, lim, others, nbr, count, distance, gain, fence)
    half = 0.5 * w * dt
    sinc = 1.0 - half * half / 6.0 if abs(half) < 1e-4 else math.sin(half) / half
    hx = math.cos(pose[2] + half) * sinc
    hy = math.sin(pose[2] + half) * sinc
    lo = -math.inf
    hi = math.inf
    for k in range(count):
        dx, dy, dist = _neighbour_offset(pose, others, nbr, k)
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
        cap = min(lim[2], lim[4] - lim[5] * abs(w))  # within the speed and wheel limits (a robot too close backs off)
        v = min(max(v, -cap), cap)
    out[0] = v
    out[1] = w


@kernel
def _filter_batch(poses, u, lim, others, nbr, count, distance, gain, dt, steer, fence, out):
    # one thread: a robot's few neighbours cost less than waking a second one (measured at N = 1,000 under load:
    # 23 µs per robot with prange, mostly the parallel region's wait)
    for i in range(poses.shape[0]):
        _filter_one(poses[i], u[i], lim[i], others, nbr[i], count[i], distance, gain, dt, steer, fence, out[i])


def filter_commands(
    poses: ArrayLike,
    u: ArrayLike,
    limits: ArrayLike,
    params: SafetyParams,
    dt: float,
    others: ArrayLike | None = None,
    nbr: NDArray[np.int64] | None = None,
    count: NDArray[np.int64] | None = None,
    obstacles: ArrayLike | None = None,
    field: FieldParams | None = None,
) -> NDArray[np.float64]:
    """The commands (K, 2) [v m/s, ω rad/s] of K robots after the filter.

    poses (K, 3) the robots' poses; u (K, 2) their commands; limits (K, 6) their rows of `follower.limits_array`;
    dt the plant step [s]; others (M, 2 or 3) the neighbours' positions and nbr (K, J) / count (K,) each robot's
    neighbours among them (ids into others, the first count[k] of row k). Without others: the K robots are each
    other's neighbours, all pairs. obstacles (M, 3) and field (its band, margin and walls): the steering makes the
    ε-point close on none of them faster than the command did.
    """
    x = np.ascontiguousarray(np.asarray(poses, dtype=float).reshape(-1, 3))
    cmd = np.ascontiguousarray(np.asarray(u, dtype=float).reshape(-1, 2))
    lim = np.ascontiguousarray(as_limits(limits, x.shape[0]))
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
    steer = bool(params.steer)
    wall = fence(obstacles, field)
    if backend.current() == "numpy":
        return numpy_kernels.safety_filter(x, cmd, lim, others_xy, nbr, count, d, float(params.gain), float(dt), steer,
                                           wall)  # fmt: skip
    out = np.empty_like(cmd)
    _filter_batch(x, cmd, lim, others_xy, np.ascontiguousarray(nbr), np.ascontiguousarray(count), d,
                  float(params.gain), float(dt), steer, wall, out)  # fmt: skip
    return out


def fence(obstacles: ArrayLike | None, field: FieldParams | None) -> NDArray[np.float64]:
    """(F, 4) what the steering must not push an ε-point into: obstacles as [x, y, r + margin, band] and the walls
    as [n_x, n_y, offset + margin, −band] (n inwards), band the field's d_inf; none without a field."""
    if field is None:
        return np.zeros((0, 4))
    obs = np.asarray(obstacles if obstacles is not None else np.zeros((0, 3)), dtype=float).reshape(-1, 3)
    rows = [[o[0], o[1], o[2] + field.margin, field.d_inf] for o in obs]
    for nx, ny, off in ((1.0, 0.0, field.xmin), (-1.0, 0.0, -field.xmax), (0.0, 1.0, field.ymin),
                        (0.0, -1.0, -field.ymax)):  # fmt: skip
        if math.isfinite(off):
            rows.append([nx, ny, off + field.margin, -field.d_inf])
    return np.ascontiguousarray(np.array(rows, dtype=float).reshape(-1, 4))


def reach(params: SafetyParams, v_max: float, speed: float = 0.0) -> float:
    """How far [m] from a neighbour the filter can act on a robot of speed limit v_max: D + 2 v_max/α (beyond it
    the limit on v exceeds v_max); when it steers, at least 1.2 D + 2 s/α, for ε-points that move at s = `speed`
    [m/s] at most."""
    d = params.distance + ROUNDING_MARGIN
    out = d + 2.0 * v_max / params.gain
    if params.steer:
        out = max(out, STEER_DISTANCE * d + 2.0 * speed / params.gain)
    return float(out)


def neighbour_lists(positions: ArrayLike, radius: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(nbr (N, K) padded with −1, count (N,)): for each of N positions (N, 2) the others within `radius` [m], in
    ascending order (a k-d tree: O(N log N + pairs))."""
    p = np.asarray(positions, dtype=float).reshape(-1, 2)
    return _pair_lists(p.shape[0], _pairs_within(p, radius))


def _pairs_within(p: NDArray[np.float64], radius: float) -> NDArray[np.int64]:
    """The pairs (P, 2) of positions p (N, 2) at most radius apart (each once)."""
    if p.shape[0] < 2:
        return np.zeros((0, 2), dtype=np.int64)
    return np.asarray(cKDTree(p).query_pairs(radius, output_type="ndarray"), dtype=np.int64).reshape(-1, 2)


def _pair_lists(n: int, pairs: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """`neighbour_lists`' (nbr, count) of n positions from their pairs (P, 2) within the radius, in any order."""
    a = np.concatenate([pairs[:, 0], pairs[:, 1]]).astype(np.int64)
    b = np.concatenate([pairs[:, 1], pairs[:, 0]]).astype(np.int64)
    order = np.lexsort((b, a))
    a, b = a[order], b[order]
    count = np.bincount(a, minlength=n).astype(np.int64)
    start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    nbr = np.full((n, max(int(count.max(initial=0)), 1)), -1, dtype=np.int64)
    nbr[a, np.arange(a.size) - start[a]] = b
    return nbr, count


class NeighbourCache:
    """`neighbour_lists` of positions that move a little from one call to the next (a team's plant steps): the
    pairs within radius + skin from one k-d tree, then at each call only those pairs tested, until a robot has
    moved so far from where the tree saw it that a pair within the radius could be missing (radius + 2 × the
    largest move > radius + skin), or the radius grew by more than that allows.

    The lists are those of `neighbour_lists` at every call (the test on a pair is the k-d tree's own, the squared
    distance against the squared radius). At N = 1,000 robots moving 1 cm per step (skin 0.2 m: a new tree
    every 10 steps) a call took 0.075 ms against 0.33 ms for `neighbour_lists`.
    """

    def __init__(self, skin: float = 0.2) -> None:
        self.skin = float(skin)
        self._origin: NDArray[np.float64] | None = None  # the positions the tree saw
        self._within = 0.0  # [m] its search radius
        self._pairs = np.zeros((0, 2), dtype=np.int64)
        self.builds = 0

    def __call__(self, positions: ArrayLike, radius: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        p = np.asarray(positions, dtype=float).reshape(-1, 2)
        radius = float(radius)
        o = self._origin
        if o is None or o.shape != p.shape or not radius + 2.0 * _largest_move(p, o) + 1e-9 <= self._within:
            self._origin = p.copy()
            self._within = radius + self.skin
            self._pairs = _pairs_within(p, self._within)
            self.builds += 1
        a, b = self._pairs[:, 0], self._pairs[:, 1]
        dx = p[a, 0] - p[b, 0]
        dy = p[a, 1] - p[b, 1]
        return _pair_lists(p.shape[0], self._pairs[dx * dx + dy * dy <= radius * radius])


def _largest_move(p: NDArray[np.float64], origin: NDArray[np.float64]) -> float:
    d = p - origin
    return float(np.sqrt(np.max(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1], initial=0.0)))


def team_filter(poses: ArrayLike, u: ArrayLike, limits: NDArray[np.float64], params: SafetyParams, dt: float,
                obstacles: ArrayLike | None = None, field: FieldParams | None = None,
                neighbours: NeighbourCache | None = None) -> NDArray[np.float64]:  # fmt: skip
    """`filter_commands` for a team (N robots, poses (N, 3)), each hearing the poses of the robots within the
    filter's reach (as a node hears its peers' POSE messages). neighbours: a `NeighbourCache` kept from step to
    step finds them faster (the same lists); default a new k-d tree (`neighbour_lists`)."""
    x = np.ascontiguousarray(np.asarray(poses, dtype=float).reshape(-1, 3))
    cmd = np.asarray(u, dtype=float).reshape(-1, 2)
    lim = as_limits(limits, x.shape[0])
    speed = float(np.max(np.hypot(cmd[:, 0], lim[:, EPS] * cmd[:, 1]), initial=0.0))  # the ε-points' speeds
    find = neighbour_lists if neighbours is None else neighbours
    nbr, count = find(x[:, :2], reach(params, float(np.max(lim[:, V_MAX])), speed))
    if not count.any():
        return cmd
    return filter_commands(x, cmd, lim, params, dt, x[:, :2], nbr, count, obstacles, field)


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
