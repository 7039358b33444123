"""Formation performance (paper Sec. IV-A) and the separation measures used in run summaries.

**The measure [reconstructed; the paper defers to its ref. 20, ch. 7].** At each logged time the agents'
positions p_i are fitted to the nominal offsets τ_i by a similarity, in complex numbers

    p_i ≈ a τ_i + b,   a = γ e^{iΨ} (scale γ ≥ 0, rotation Ψ; no reflection),   b the formation centre,

robustly: by least median of squares (LMedS) over agent pairs (each pair i, j with τ_i ≠ τ_j fixes
a = (p_i − p_j)/(τ_i − τ_j) and b = p_i − a τ_i exactly), keeping the pair whose median squared residual
over all agents is smallest, then refined by least squares on the inliers. The residual distance
‖p_i − (a τ_i + b)‖ [m] of *every* agent (outliers included) then gives, per time, the mean and max over
agents of the distance and of its square, and per run their time averages and maxima.

The point (the paper's Fig. 3): agents can be far from their *commanded* desired points and still hold the
*shape*; `naive_error` measures the distance to the commanded points, for comparison.

Positions are world frame [m], offsets leader frame [m]; the fit absorbs the leader pose, so the measure
is invariant to moving and rotating the team and scales with the team's size.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from formation_mpc.geometry import wrap_angle
from formation_mpc.jit import HAVE_NUMBA, fma, kernel
from formation_mpc.obstacles import clearance

#: Pairs tried by LMedS: all pairs while N(N−1)/2 ≤ MAX_PAIRS (N ≤ 100); beyond, `sampled_pairs(N)` pairs drawn
#: with a fixed seed, so that the search costs about PAIR_BUDGET squared residuals per time whatever N.
MAX_PAIRS = 5_000
#: Squared residuals (pairs × agents) the LMedS search of one time evaluates when pairs are drawn.
PAIR_BUDGET = 200_000
#: Fewest pairs drawn. With an outlier fraction ε a drawn pair is clean with probability (1 − ε)², so the chance
#: that P draws hold no clean pair is (1 − (1 − ε)²)^P: at P = 200 and ε = 0.4 it is 0.64²⁰⁰ ≈ 1e-39, and even
#: just under the breakdown point (ε = 0.49) 0.74²⁰⁰ ≈ 1e-26. The least-squares step then removes the dependence
#: on which clean pair won.
MIN_DRAWS = 200
#: Inlier cut: residual distance ≤ INLIER_CUT · σ̂ (Rousseeuw & Leroy's 2.5).
INLIER_CUT = 2.5
#: Relative floor of the inlier cut (× rms radius of the positions), so exact formations are all inliers.
_REL_FLOOR = 1e-9
#: Complex elements per temporary (T_chunk, P_chunk, N) array in the LMedS search (≈ 32 MB).
_CHUNK = 1 << 18
#: Median of a χ²₂ variable: |r|² = σ² χ²₂ for an isotropic Gaussian residual of σ per coordinate.
_MED_CHI2_2 = 2.0 * math.log(2.0)


@dataclass(frozen=True)
class SimilarityFit:
    """A robust similarity fit p_i ≈ γ R(Ψ) τ_i + centre at one time.

    gamma [-], Psi [rad] wrapped to [−π, π), centre (2,) [m] world; residual (N, 2) [m] = p_i − fit_i;
    distance (N,) [m] = ‖residual_i‖; inliers (N,) bool, the agents the least-squares refinement used;
    sigma [m], the robust per-coordinate residual scale from the LMedS median.
    """

    gamma: float
    Psi: float
    centre: NDArray[np.float64]
    residual: NDArray[np.float64]
    distance: NDArray[np.float64]
    inliers: NDArray[np.bool_]
    sigma: float

    def fitted(self, tau: ArrayLike) -> NDArray[np.float64]:
        """The fitted formation points γ R(Ψ) τ + centre, shape (N, 2) [m] world, for offsets tau (N, 2)."""
        w = _as_complex(np.asarray(tau, dtype=float))
        z = self.gamma * np.exp(1j * self.Psi) * w + complex(self.centre[0], self.centre[1])
        return np.stack([z.real, z.imag], axis=-1)


@dataclass(frozen=True)
class ErrorSeries:
    """Per-agent error distances over a run and their statistics.

    distance (T, N) [m]; per logged time (T,): mean_distance, max_distance (over agents) of the distance,
    mean_sq_error, max_sq_error of its square [m²]; times (T,) [s] or None (then logged times are taken
    as equally spaced).
    """

    distance: NDArray[np.float64]
    mean_distance: NDArray[np.float64]
    max_distance: NDArray[np.float64]
    mean_sq_error: NDArray[np.float64]
    max_sq_error: NDArray[np.float64]
    times: NDArray[np.float64] | None

    def time_average(self, series: ArrayLike) -> float:
        """The time average of a per-time series (T,): trapezoidal over `times` if given, else the plain mean."""
        x = np.asarray(series, dtype=float)
        if self.times is None or x.shape[0] < 2:
            return float(x.mean())
        t = self.times
        return float(np.sum(0.5 * (x[1:] + x[:-1]) * np.diff(t)) / (t[-1] - t[0]))

    def summary(self) -> dict[str, float]:
        """The run summary: mean_distance [m] and mean_sq_error [m²] are the *time averages of the per-time means
        over agents*; max_distance [m] and max_sq_error [m²] are the *run maxima of the per-time maxima over
        agents* (the worst agent at the worst time)."""
        return {
            "mean_distance": self.time_average(self.mean_distance),
            "max_distance": float(self.max_distance.max()),
            "mean_sq_error": self.time_average(self.mean_sq_error),
            "max_sq_error": float(self.max_sq_error.max()),
        }


@dataclass(frozen=True)
class FormationError(ErrorSeries):
    """The formation-performance measure over a run: `ErrorSeries` of the similarity-fit residual distances,
    plus the fits: gamma (T,) [-], Psi (T,) [rad], centre (T, 2) [m], residual (T, N, 2) [m],
    inliers (T, N) bool, sigma (T,) [m]."""

    gamma: NDArray[np.float64]
    Psi: NDArray[np.float64]
    centre: NDArray[np.float64]
    residual: NDArray[np.float64]
    inliers: NDArray[np.bool_]
    sigma: NDArray[np.float64]

    def fit_at(self, k: int) -> SimilarityFit:
        """The fit at logged time index k."""
        return SimilarityFit(
            gamma=float(self.gamma[k]),
            Psi=float(self.Psi[k]),
            centre=self.centre[k],
            residual=self.residual[k],
            distance=self.distance[k],
            inliers=self.inliers[k],
            sigma=float(self.sigma[k]),
        )


def sampled_pairs(n: int) -> int:
    """The pairs LMedS tries for a team of n agents: every pair while n(n−1)/2 ≤ MAX_PAIRS, else
    max(MIN_DRAWS, min(MAX_PAIRS, PAIR_BUDGET // n)) drawn pairs (1,980 at n = 101, 200 from n = 1,000 on)."""
    if n * (n - 1) // 2 <= MAX_PAIRS:
        return n * (n - 1) // 2
    return max(MIN_DRAWS, min(MAX_PAIRS, PAIR_BUDGET // n))


def fit_similarity(positions: ArrayLike, tau: ArrayLike, max_pairs: int | None = None, seed: int = 0) -> SimilarityFit:
    """The robust similarity fit of positions (N, 2) [m] world to offsets tau (N, 2) [m] leader frame.

    1. LMedS: every pair (i, j) with τ_i ≠ τ_j gives the exact a, b through both; the pair with the smallest
       median over all agents of the squared residual |p_k − a τ_k − b|² wins (first one on ties). All pairs
       while N(N−1)/2 ≤ max_pairs; beyond, max_pairs pairs drawn with `seed` (the same pairs at every time);
       max_pairs None: `sampled_pairs(N)`.
       Breakdown: the fit is right while the median falls among agents in formation, i.e. while fewer than
       half the agents are out of formation.
    2. Robust scale (Rousseeuw & Leroy, with their small-sample correction, in complex/2-D form):
       σ̂ = (1 + 5/(N − 2)) √(med / (2 ln 2)) — for an isotropic Gaussian residual of σ per coordinate,
       |r|² = σ²χ²₂ whose median is 2 ln 2.
    3. Inliers: distance ≤ max(2.5 σ̂, 1e-9 × rms radius of the positions about their centroid); the floor
       only keeps float round-off of an exact formation inside. N ≤ 2: every agent is an inlier.
    4. Least squares on the inliers: a = Σ (τ_k − τ̄)* (p_k − p̄) / Σ |τ_k − τ̄|², b = p̄ − a τ̄ (means over
       inliers); the two LMedS agents are inliers, so this is always determined.
    Residuals are reported for every agent against the refined fit; `inliers` is the mask of step 3.
    """
    p = _check_points(positions, "positions")
    w = _check_tau(tau, p.shape[0])
    batch = _fit_batch(_as_complex(p)[None, :], _as_complex(w), max_pairs, seed)
    return SimilarityFit(
        gamma=float(np.abs(batch.a[0])),
        Psi=float(wrap_angle(np.angle(batch.a[0]))),
        centre=np.array([batch.b[0].real, batch.b[0].imag]),
        residual=_as_real(batch.r[0]),
        distance=np.abs(batch.r[0]),
        inliers=batch.inliers[0],
        sigma=float(batch.sigma[0]),
    )


def formation_error(
    positions: ArrayLike,
    tau: ArrayLike,
    times: ArrayLike | None = None,
    max_pairs: int | None = None,
    seed: int = 0,
) -> FormationError:
    """The formation-performance measure of a run: `fit_similarity` at every logged time, batched.

    positions (T, N, 2) [m] world; tau (N, 2) [m] leader frame; times (T,) [s] strictly increasing, optional
    (used for trapezoidal time averages in `summary()`; without it logged times count equally).
    """
    p = np.asarray(positions, dtype=float)
    if p.ndim != 3 or p.shape[-1] != 2 or p.shape[0] < 1 or p.shape[1] < 1:
        raise ValueError(f"positions must have shape (n_times, n_agents, 2), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("positions must be finite (no NaN or inf)")
    w = _check_tau(tau, p.shape[1])
    t = _check_times(times, p.shape[0])
    batch = _fit_batch(_as_complex(p), _as_complex(w), max_pairs, seed)
    distance = np.abs(batch.r)
    return FormationError(
        **_stats(distance),
        times=t,
        gamma=np.abs(batch.a),
        Psi=wrap_angle(np.angle(batch.a)),
        centre=np.stack([batch.b.real, batch.b.imag], axis=-1),
        residual=_as_real(batch.r),
        inliers=batch.inliers,
        sigma=batch.sigma,
    )


def naive_error(positions: ArrayLike, desired: ArrayLike, times: ArrayLike | None = None) -> ErrorSeries:
    """The naive measure: each agent's distance to its commanded desired point, with the same statistics.

    positions, desired (T, N, 2) [m] world (desired e.g. from `formation.desired_points`); times (T,) [s].
    Misleading when the team adapts rotation and scale (paper Fig. 3); kept to show the difference.
    """
    p = np.asarray(positions, dtype=float)
    q = np.asarray(desired, dtype=float)
    if p.ndim != 3 or p.shape[-1] != 2:
        raise ValueError(f"positions must have shape (n_times, n_agents, 2), got {p.shape}")
    if q.shape != p.shape:
        raise ValueError(f"desired must have the shape of positions {p.shape}, got {q.shape}")
    distance = np.linalg.norm(p - q, axis=-1)
    return ErrorSeries(**_stats(distance), times=_check_times(times, p.shape[0]))


def closest_pair(positions: ArrayLike) -> tuple[float, int, int]:
    """The closest pair of agents: (distance [m], i, j) with i < j, for positions (N, 2), N ≥ 2.

    k-d tree nearest neighbours (scipy cKDTree), O(N log N), no N × N array.
    """
    p = _check_points(positions, "positions")
    n = p.shape[0]
    if n < 2:
        raise ValueError(f"positions needs at least 2 agents for a closest pair, got {n}")
    dist, idx = cKDTree(p).query(p, k=2)
    # Coincident points may come back in either order; the neighbour is whichever column is not the point.
    own_first = idx[:, 0] == np.arange(n)
    nd = np.where(own_first, dist[:, 1], dist[:, 0])
    ni = np.where(own_first, idx[:, 1], idx[:, 0])
    k = int(np.argmin(nd))
    i, j = sorted((k, int(ni[k])))
    return float(nd[k]), i, j


def min_separation(positions: ArrayLike) -> NDArray[np.float64]:
    """The closest-pair distance [m] at each time, shape (...) for positions (..., N, 2), N ≥ 2.

    Post-processing only: one k-d tree per time (a loop over the leading axes).
    """
    p = np.asarray(positions, dtype=float)
    if p.ndim < 2 or p.shape[-1] != 2:
        raise ValueError(f"positions must have shape (..., n_agents, 2), got {p.shape}")
    flat = p.reshape(-1, p.shape[-2], 2)
    out = np.array([closest_pair(frame)[0] for frame in flat])
    return out.reshape(p.shape[:-2])


def min_clearance(positions: ArrayLike, obstacles: ArrayLike | None) -> float:
    """The smallest clearance [m] of any position (..., 2) to any obstacle surface (M, 3) [x, y, r].

    Negative means an obstacle was penetrated; inf with no obstacles or no positions.
    Uses `obstacles.clearance`, chunked so that the (chunk, M) temporary stays small.
    """
    p = np.asarray(positions, dtype=float)
    if p.shape[-1:] != (2,):
        raise ValueError(f"positions must have shape (..., 2), got {p.shape}")
    flat = p.reshape(-1, 2)
    obs = np.zeros((0, 3)) if obstacles is None else np.asarray(obstacles, dtype=float).reshape(-1, 3)
    if flat.shape[0] == 0 or obs.shape[0] == 0:
        return math.inf
    step = max(1, _CHUNK // obs.shape[0])
    return float(min(clearance(flat[k : k + step], obs).min() for k in range(0, flat.shape[0], step)))


#: Robot radius [m] used for the near-collision distance when a run's scenario has no `safety` section (runs
#: recorded before it existed): the section's default radius.
DEFAULT_ROBOT_RADIUS = 0.05


def near_collision_distance(scenario: Mapping[str, Any] | None) -> float:
    """The distance [m] between two robots' centres under which a summary counts a near-collision, from a resolved
    scenario (run.json's "scenario"): safety.min_distance if given, else 2 × safety.radius, else
    2 × DEFAULT_ROBOT_RADIUS."""
    safety = (scenario or {}).get("safety")
    if isinstance(safety, Mapping):
        for key, factor in (("min_distance", 1.0), ("radius", 2.0)):
            value = safety.get(key)
            if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value) and value > 0:
                return factor * float(value)
    return 2.0 * DEFAULT_ROBOT_RADIUS


def outside_bounds(positions: ArrayLike, bounds: ArrayLike) -> NDArray[np.float64]:
    """How far [m] each position (..., 2) lies outside the box bounds (xmin, xmax, ymin, ymax): the Euclidean
    distance to the box, 0 inside or on its edge; shape (...)."""
    p = np.asarray(positions, dtype=float)
    xmin, xmax, ymin, ymax = (float(b) for b in np.asarray(bounds, dtype=float).reshape(4))
    dx = np.maximum(np.maximum(xmin - p[..., 0], p[..., 0] - xmax), 0.0)
    dy = np.maximum(np.maximum(ymin - p[..., 1], p[..., 1] - ymax), 0.0)
    return np.hypot(dx, dy)


def pairs_within(positions: ArrayLike, distance: float) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """The agent pairs (K, 2), i < j, whose centres are closer than `distance` [m] (strictly), and their
    distances (K,), for positions (N, 2). k-d tree (scipy cKDTree.query_pairs), no N × N array."""
    p = _check_points(positions, "positions")
    if p.shape[0] < 2 or not distance > 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    pairs = cKDTree(p).query_pairs(float(distance), output_type="ndarray").astype(np.int64).reshape(-1, 2)
    pairs.sort(axis=1)
    d = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=-1)
    keep = d < distance
    return pairs[keep], d[keep]


# --- internals -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Batch:
    a: NDArray[np.complex128]  # (T,)
    b: NDArray[np.complex128]  # (T,)
    r: NDArray[np.complex128]  # (T, N) residuals p − (a τ + b)
    inliers: NDArray[np.bool_]  # (T, N)
    sigma: NDArray[np.float64]  # (T,)


def _fit_batch(z: NDArray[np.complex128], w: NDArray[np.complex128], max_pairs: int | None, seed: int) -> _Batch:
    """The robust fit at every time: z (T, N) positions, w (N,) offsets, both complex."""
    n_t, n = z.shape
    ii, jj = _pairs(w, sampled_pairs(n) if max_pairs is None else max_pairs, seed)
    if ii.size == 0:
        raise ValueError("tau must contain at least two distinct offsets to fix a scale and rotation")
    dw = w[ii] - w[jj]
    a0 = np.empty(n_t, dtype=complex)
    b0 = np.empty(n_t, dtype=complex)
    med0 = np.empty(n_t)
    n_p = ii.size
    t_step = max(1, _CHUNK // (n_p * n))
    p_step = max(1, _CHUNK // (t_step * n))
    kth = sorted({(n - 1) // 2, n // 2})  # the order statistics whose mean is the median (np.median's)
    for t0 in range(0, n_t, t_step):
        zc = z[t0 : t0 + t_step]
        best_med = np.full(zc.shape[0], np.inf)
        best_a = np.zeros(zc.shape[0], dtype=complex)
        best_b = np.zeros(zc.shape[0], dtype=complex)
        rows = np.arange(zc.shape[0])
        for k0 in range(0, n_p, p_step):
            ik, jk = ii[k0 : k0 + p_step], jj[k0 : k0 + p_step]
            a = (zc[:, ik] - zc[:, jk]) / dw[k0 : k0 + p_step]  # (Tc, Pc)
            b = zc[:, ik] - a * w[ik]
            if HAVE_NUMBA:
                best, pick = best_med.copy(), np.empty(zc.shape[0], dtype=np.int64)
                c = np.ascontiguousarray  # one layout: one compilation, and rows the loop reads in order
                if _lmeds_best(c(zc), c(w), c(a), c(b), kth[0], kth[-1], _FUSED, best, pick):
                    got, k = pick >= 0, np.maximum(pick, 0)
                    best_med = best
                    best_a = np.where(got, a[rows, k], best_a)
                    best_b = np.where(got, b[rows, k], best_b)
                    continue
            res = a[:, :, None] * w  # (Tc, Pc, N): z − a τ − b, in place, in that order
            np.subtract(zc[:, None, :], res, out=res)
            res -= b[:, :, None]
            sq = np.square(res.real)
            sq += np.square(res.imag)
            sq.partition(kth, axis=-1)  # in place: no copy as np.median makes
            med = 0.5 * (sq[..., kth[0]] + sq[..., kth[-1]])
            k = np.argmin(med, axis=-1)
            better = med[rows, k] < best_med  # strict: the first pair wins ties, across chunks too
            best_med = np.where(better, med[rows, k], best_med)
            best_a = np.where(better, a[rows, k], best_a)
            best_b = np.where(better, b[rows, k], best_b)
        a0[t0 : t0 + t_step] = best_a
        b0[t0 : t0 + t_step] = best_b
        med0[t0 : t0 + t_step] = best_med
    r0 = z - a0[:, None] * w - b0[:, None]
    d0 = np.abs(r0)
    if n > 2:
        sigma = (1.0 + 5.0 / (n - 2)) * np.sqrt(med0 / _MED_CHI2_2)
        spread = np.sqrt(np.mean(np.abs(z - z.mean(axis=1, keepdims=True)) ** 2, axis=1))
        floor = _REL_FLOOR * spread
        inliers = d0 <= np.maximum(INLIER_CUT * sigma, floor)[:, None]
    else:
        sigma = np.zeros(n_t)
        inliers = np.ones((n_t, n), dtype=bool)
    m_in = inliers.astype(float)
    cnt = m_in.sum(axis=1)
    w_bar = (m_in * w).sum(axis=1) / cnt
    z_bar = (m_in * z).sum(axis=1) / cnt
    dwc = w - w_bar[:, None]
    den = (m_in * np.abs(dwc) ** 2).sum(axis=1)
    num = (m_in * np.conj(dwc) * (z - z_bar[:, None])).sum(axis=1)
    ok = den > 0.0
    a = np.where(ok, num / np.where(ok, den, 1.0), a0)
    b = np.where(ok, z_bar - a * w_bar, b0)
    r = z - a[:, None] * w - b[:, None]
    return _Batch(a=a, b=b, r=r, inliers=inliers, sigma=sigma)


@kernel
def _lmeds_best(
    z: NDArray[np.complex128],
    w: NDArray[np.complex128],
    a: NDArray[np.complex128],
    b: NDArray[np.complex128],
    k_lo: int,
    k_hi: int,
    fused: bool,
    best: NDArray[np.float64],
    pick: NDArray[np.int64],
) -> bool:
    """The LMedS search of `_fit_batch` over one chunk of pairs, without its (Tc, Pc, N) temporary: at each time t
    the first pair p (in order) with the smallest median over the agents of |z[t] − a[t, p] w − b[t, p]|², the
    mean of order statistics k_lo and k_hi, if that median is below best[t]: best[t] becomes it and pick[t] = p,
    else pick[t] = −1. The same as the NumPy path's argmin and strict comparison, and each square computed as it
    computes it (a w as NumPy multiplies complex numbers: with fused multiply-adds if `fused`, see
    `_numpy_fuses_complex_products`; then z − a w − b, then re² + im²), so the same numbers bit for bit.

    A pair with at most k_lo squares below best[t] cannot beat it (its k_lo-th smallest, and so its median, is
    not below), and is not ranked: the median is selected for the few that can. z (Tc, N), w (N,), a and b
    (Tc, Pc). False (best and pick then partly written) if a square or their sum is not finite: NumPy's
    partition orders NaN last, which the selection here does not, so the caller takes the NumPy path."""
    n_t, n_p = a.shape
    n = w.shape[0]
    sq = np.empty(n)
    for t in range(n_t):
        bt = best[t]
        pk = -1
        for p in range(n_p):
            ar, ai = a[t, p].real, a[t, p].imag
            br, bi = b[t, p].real, b[t, p].imag
            total = 0.0
            below = 0
            for k in range(n):
                wr, wi = w[k].real, w[k].imag
                if fused:
                    pr, pi = fma(ar, wr, -(ai * wi)), fma(ar, wi, ai * wr)
                else:
                    pr, pi = ar * wr - ai * wi, ar * wi + ai * wr
                xr = (z[t, k].real - pr) - br
                xi = (z[t, k].imag - pi) - bi
                s = xr * xr
                s += xi * xi
                sq[k] = s
                total += s
                below += s < bt
            if not math.isfinite(total):
                return False
            if below <= k_lo:
                continue
            # Wirth's selection: sq[k_lo] the k_lo-th smallest, nothing smaller after it, nothing larger before
            lo, hi = 0, n - 1
            while lo < hi:
                x = sq[k_lo]
                i, j = lo, hi
                while i <= j:
                    while sq[i] < x:
                        i += 1
                    while x < sq[j]:
                        j -= 1
                    if i <= j:
                        sq[i], sq[j] = sq[j], sq[i]
                        i += 1
                        j -= 1
                if j < k_lo:
                    lo = i
                if k_lo < i:
                    hi = j
            first = sq[k_lo]
            second = first
            if k_hi > k_lo:  # the next order statistic: the smallest of what lies after k_lo
                second = sq[k_lo + 1]
                for k in range(k_lo + 2, n):
                    if sq[k] < second:
                        second = sq[k]
            med = 0.5 * (first + second)
            if med < bt:
                bt = med
                pk = p
        best[t] = bt
        pick[t] = pk
    return True


def _numpy_fuses_complex_products() -> bool:
    """Whether NumPy's a[:, :, None] * w (complex, as `_fit_batch` multiplies) rounds each part once, as fused
    multiply-adds: re = fma(ar, wr, −ai wi), im = fma(ar, wi, ai wr). Its SIMD loops do on a CPU with FMA
    instructions, and round each product on one without."""
    rng = np.random.default_rng(0)
    a = (rng.normal() + 1j * rng.normal()) * np.ones((1, 1))
    w = rng.normal(size=64) + 1j * rng.normal(size=64)
    got = (a[:, :, None] * w)[0, 0]
    ar, ai = float(a[0, 0].real), float(a[0, 0].imag)
    plain = [complex(ar * x.real - ai * x.imag, ar * x.imag + ai * x.real) for x in w]
    return bool(any(g != q for g, q in zip(got.tolist(), plain, strict=True)))


_FUSED = _numpy_fuses_complex_products()


def _pairs(w: NDArray[np.complex128], max_pairs: int, seed: int) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Agent pairs (i, j), i ≠ j, with τ_i ≠ τ_j: all of them, or max_pairs drawn with `seed` if more."""
    n = w.shape[0]
    if max_pairs < 1:
        raise ValueError(f"max_pairs must be ≥ 1, got {max_pairs}")
    if n * (n - 1) // 2 <= max_pairs:
        ii, jj = np.triu_indices(n, k=1)
    else:
        rng = np.random.default_rng(seed)
        ii, jj = rng.integers(0, n, size=(2, max_pairs))
    keep = np.abs(w[ii] - w[jj]) > 0.0
    return ii[keep].astype(np.int64), jj[keep].astype(np.int64)


def _stats(distance: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
    sq = distance**2
    return {
        "distance": distance,
        "mean_distance": distance.mean(axis=1),
        "max_distance": distance.max(axis=1),
        "mean_sq_error": sq.mean(axis=1),
        "max_sq_error": sq.max(axis=1),
    }


def _check_points(positions: ArrayLike, name: str) -> NDArray[np.float64]:
    p = np.asarray(positions, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 1:
        raise ValueError(f"{name} must have shape (n_agents, 2), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be finite (no NaN or inf)")
    return p


def _check_tau(tau: ArrayLike, n: int) -> NDArray[np.float64]:
    w = np.asarray(tau, dtype=float)
    if w.shape != (n, 2):
        raise ValueError(f"tau must have shape ({n}, 2) to match the positions, got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ValueError("tau must be finite (no NaN or inf)")
    return w


def _check_times(times: ArrayLike | None, n_t: int) -> NDArray[np.float64] | None:
    if times is None:
        return None
    t = np.asarray(times, dtype=float)
    if t.shape != (n_t,):
        raise ValueError(f"times must have shape ({n_t},) to match the positions, got {t.shape}")
    if n_t > 1 and not np.all(np.diff(t) > 0.0):
        raise ValueError("times must be strictly increasing")
    return t


def _as_complex(x: NDArray[np.float64]) -> NDArray[np.complex128]:
    return x[..., 0] + 1j * x[..., 1]


def _as_real(z: NDArray[np.complex128]) -> NDArray[np.float64]:
    return np.stack([z.real, z.imag], axis=-1)
