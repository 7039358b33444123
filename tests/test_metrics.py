"""Formation-performance measure (paper Sec. IV-A) and separation metrics."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from formation_mpc import formation, metrics
from formation_mpc.geometry import rot, wrap_angle

SHAPES = {
    "line": lambda: formation.line(10),
    "gt": formation.gt,
    "grid": lambda: formation.grid(15),
    "random": lambda: np.random.default_rng(99).normal(size=(20, 2)),
}


def _similar(tau, gamma, Psi, centre):
    """γ R(Ψ) τ + centre, (N, 2)."""
    return gamma * tau @ rot(Psi).T + centre


def _random_similarity(rng):
    return float(rng.uniform(0.3, 3.0)), float(rng.uniform(-np.pi, np.pi)), rng.uniform(-20.0, 20.0, size=2)


@pytest.mark.parametrize("name", SHAPES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_perfect_formation_recovered_exactly(name, seed):
    tau = SHAPES[name]()
    rng = np.random.default_rng(seed)
    gamma, Psi, centre = _random_similarity(rng)
    fit = metrics.fit_similarity(_similar(tau, gamma, Psi, centre), tau)
    assert fit.gamma == pytest.approx(gamma, abs=1e-9)
    assert wrap_angle(fit.Psi - Psi) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(fit.centre, centre, atol=1e-9)
    assert fit.distance.max() < 1e-9
    assert fit.inliers.all()
    np.testing.assert_allclose(fit.fitted(tau), _similar(tau, gamma, Psi, centre), atol=1e-9)


def _displace(tau, p, rng, frac):
    """p with round(frac·N) agents (at random) moved 2–5 formation extents away in random directions."""
    n = tau.shape[0]
    k = int(frac * n)
    out = rng.choice(n, size=k, replace=False)
    extent = np.ptp(p, axis=0).max()
    ang = rng.uniform(-np.pi, np.pi, size=k)
    q = p.copy()
    q[out] += rng.uniform(2.0, 5.0, size=(k, 1)) * extent * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    mask = np.ones(n, dtype=bool)
    mask[out] = False
    return q, mask


@pytest.mark.parametrize("name", SHAPES)
@pytest.mark.parametrize("seed", [3, 4, 5])
def test_recovers_fit_with_40_percent_outliers(name, seed):
    tau = SHAPES[name]()
    rng = np.random.default_rng(seed)
    gamma, Psi, centre = _random_similarity(rng)
    q, true_inliers = _displace(tau, _similar(tau, gamma, Psi, centre), rng, 0.4)
    assert (~true_inliers).sum() >= 0.35 * tau.shape[0]
    fit = metrics.fit_similarity(q, tau)
    assert fit.gamma == pytest.approx(gamma, abs=1e-8)
    assert wrap_angle(fit.Psi - Psi) == pytest.approx(0.0, abs=1e-8)
    np.testing.assert_allclose(fit.centre, centre, atol=1e-8)
    np.testing.assert_array_equal(fit.inliers, true_inliers)
    assert fit.distance[true_inliers].max() < 1e-8
    # The outliers' residual is their displacement.
    np.testing.assert_allclose(
        fit.distance[~true_inliers],
        np.linalg.norm((q - _similar(tau, gamma, Psi, centre))[~true_inliers], axis=1),
        rtol=1e-9,
    )


@pytest.mark.parametrize("name", SHAPES)
def test_noisy_inliers_with_outliers_within_tolerance(name):
    tau = SHAPES[name]()
    rng = np.random.default_rng(7)
    gamma, Psi, centre = 1.5, 0.7, np.array([3.0, -4.0])
    p = _similar(tau, gamma, Psi, centre)
    sigma = 0.002 * np.ptp(p, axis=0).max()
    q, true_inliers = _displace(tau, p + rng.normal(scale=sigma, size=p.shape), rng, 0.4)
    fit = metrics.fit_similarity(q, tau)
    assert fit.gamma == pytest.approx(gamma, rel=0.02)
    assert abs(wrap_angle(fit.Psi - Psi)) < 0.02
    assert np.linalg.norm(fit.centre - centre) < 5 * sigma
    assert not fit.inliers[~true_inliers].any()  # every far outlier is flagged
    assert fit.distance[true_inliers].max() < 6 * sigma


@pytest.mark.parametrize("name", SHAPES)
def test_refined_fit_is_least_squares_on_the_inliers(name):
    """The final (a, b) is the real least-squares similarity on the reported inliers, solved independently."""
    tau = SHAPES[name]()
    rng = np.random.default_rng(13)
    p = _similar(tau, 0.9, -1.1, np.array([-2.0, 6.0]))
    q, _ = _displace(tau, p + rng.normal(scale=0.01, size=p.shape), rng, 0.3)
    fit = metrics.fit_similarity(q, tau)
    m = fit.inliers
    # Unknowns c = γ cos Ψ, s = γ sin Ψ, bx, by: x = c τx − s τy + bx, y = s τx + c τy + by.
    tx, ty = tau[m, 0], tau[m, 1]
    one, zero = np.ones(m.sum()), np.zeros(m.sum())
    A = np.concatenate([np.stack([tx, -ty, one, zero], 1), np.stack([ty, tx, zero, one], 1)])
    c, s, bx, by = np.linalg.lstsq(A, np.concatenate([q[m, 0], q[m, 1]]), rcond=None)[0]
    assert fit.gamma == pytest.approx(math.hypot(c, s), abs=1e-12)
    assert wrap_angle(fit.Psi - math.atan2(s, c)) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(fit.centre, [bx, by], atol=1e-12)


@pytest.mark.parametrize("name", SHAPES)
def test_invariant_to_moving_rotating_scaling_the_team(name):
    tau = SHAPES[name]()
    rng = np.random.default_rng(11)
    p = _similar(tau, 1.2, 0.4, np.array([1.0, 2.0])) + rng.normal(scale=0.05, size=tau.shape)
    p[0] += 3.0  # one outlier, so the robust part is exercised too
    base = metrics.fit_similarity(p, tau)
    for s, theta, t in [(1.0, 2.1, [5.0, -7.0]), (3.7, -0.9, [0.0, 0.0]), (0.25, 3.0, [-40.0, 12.0])]:
        q = s * p @ rot(theta).T + np.array(t)
        fit = metrics.fit_similarity(q, tau)
        np.testing.assert_allclose(fit.distance, s * base.distance, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(fit.inliers, base.inliers)
        assert fit.gamma == pytest.approx(s * base.gamma, rel=1e-9)
        assert wrap_angle(fit.Psi - base.Psi - theta) == pytest.approx(0.0, abs=1e-9)
        np.testing.assert_allclose(fit.centre, s * rot(theta) @ base.centre + t, atol=1e-9)
        # Residual vectors turn with the team.
        np.testing.assert_allclose(fit.residual, s * base.residual @ rot(theta).T, atol=1e-9)


@pytest.mark.parametrize("name", ["gt", "random"])
def test_no_reflection(name):
    tau = SHAPES[name]()
    mirrored = _similar(tau * np.array([1.0, -1.0]), 1.0, 0.3, np.array([2.0, 1.0]))
    fit = metrics.fit_similarity(mirrored, tau)
    assert fit.distance.max() > 0.1 * np.ptp(tau, axis=0).max()
    # The same points do fit the mirrored offsets exactly: only the reflection is refused.
    assert metrics.fit_similarity(mirrored, tau * np.array([1.0, -1.0])).distance.max() < 1e-9


def test_formation_error_closed_form_summary():
    """All agents in formation except one displaced by D_t: per time mean D_t/N, max D_t; squares likewise."""
    tau = formation.gt()
    n = tau.shape[0]
    D = np.array([0.0, 0.5, 2.0, 1.0])
    frames = []
    for k, d in enumerate(D):
        p = _similar(tau, 1.0 + 0.1 * k, 0.2 * k, np.array([k, -k]))
        p[5] += d * np.array([0.6, 0.8])
        frames.append(p)
    err = metrics.formation_error(np.stack(frames), tau)
    np.testing.assert_allclose(err.mean_distance, D / n, atol=1e-9)
    np.testing.assert_allclose(err.max_distance, D, atol=1e-9)
    np.testing.assert_allclose(err.mean_sq_error, D**2 / n, atol=1e-9)
    np.testing.assert_allclose(err.max_sq_error, D**2, atol=1e-9)
    s = err.summary()
    assert s == pytest.approx(
        {
            "mean_distance": D.mean() / n,
            "max_distance": D.max(),
            "mean_sq_error": (D**2).mean() / n,
            "max_sq_error": (D**2).max(),
        },
        abs=1e-9,
    )
    np.testing.assert_allclose(err.gamma, 1.0 + 0.1 * np.arange(4), atol=1e-9)
    assert all(isinstance(v, float) for v in s.values())


def test_time_average_trapezoidal_with_times():
    tau = formation.line(5)
    t = np.array([0.0, 0.1, 0.5, 2.0])
    D = 1.0 + 2.0 * t  # linear in time: its time average over [0, 2] is 3
    frames = []
    for d in D:
        p = _similar(tau, 1.0, 0.0, np.zeros(2))
        p[0] += [d, 0.0]
        frames.append(p)
    err = metrics.formation_error(np.stack(frames), tau, times=t)
    assert err.summary()["mean_distance"] == pytest.approx(3.0 / 5, abs=1e-9)
    uniform = metrics.formation_error(np.stack(frames), tau)
    assert uniform.summary()["mean_distance"] == pytest.approx(D.mean() / 5, abs=1e-9)


def test_batched_equals_per_time_fit():
    tau = formation.gt()
    rng = np.random.default_rng(5)
    positions = np.stack(
        [_similar(tau, *_random_similarity(rng)) + rng.normal(scale=0.05, size=tau.shape) for _ in range(6)]
    )
    positions[2, :4] += 5.0
    err = metrics.formation_error(positions, tau)
    for k in range(positions.shape[0]):
        fit = metrics.fit_similarity(positions[k], tau)
        one = err.fit_at(k)
        np.testing.assert_allclose(one.distance, fit.distance, atol=1e-12)
        np.testing.assert_array_equal(one.inliers, fit.inliers)
        assert one.gamma == pytest.approx(fit.gamma, abs=1e-12)


def test_sampled_pairs_for_large_teams_are_deterministic_and_robust():
    tau = np.random.default_rng(1).uniform(-10, 10, size=(300, 2))
    assert metrics.MAX_PAIRS < 300 * 299 // 2  # so pairs are sampled
    rng = np.random.default_rng(2)
    q, true_inliers = _displace(tau, _similar(tau, 0.8, -2.0, np.array([4.0, 4.0])), rng, 0.4)
    fit = metrics.fit_similarity(q, tau)
    np.testing.assert_array_equal(fit.inliers, true_inliers)
    assert fit.gamma == pytest.approx(0.8, abs=1e-9)
    again = metrics.fit_similarity(q, tau)
    np.testing.assert_array_equal(again.distance, fit.distance)
    few = metrics.fit_similarity(q, tau, max_pairs=200, seed=3)  # a different small sample finds the same fit
    np.testing.assert_array_equal(few.inliers, true_inliers)
    assert few.gamma == pytest.approx(0.8, abs=1e-9)


def _lmeds_teams():
    """(positions (T, N, 2), tau (N, 2), max_pairs) of teams of 2 to 250 robots: exact, noisy, with outliers, on a
    rounded lattice (ties in the medians), 1e6 m off the origin, with duplicate offsets; all pairs and drawn."""
    rng = np.random.default_rng(11)
    for n, kind in itertools.product((2, 3, 4, 7, 8, 20, 99, 100, 101, 250), ("exact", "noisy", "outliers",
                                                                         "lattice", "far", "duplicates")):  # fmt: skip
        if kind == "duplicates" and n < 4:
            continue
        n_t = 12 if n < 200 else 3
        tau = rng.normal(size=(n, 2)) * 2.0
        if kind == "lattice":
            tau = 0.5 * np.stack([np.arange(n) % 5, np.arange(n) // 5], axis=1)
        if kind == "duplicates":
            tau[: n // 2] = tau[0]
        p = np.stack([_similar(tau, *_random_similarity(rng)) for _ in range(n_t)])
        if kind != "exact":
            p += rng.normal(scale=0.01, size=p.shape)
        if kind == "outliers":
            p[:, : n // 3] += rng.normal(scale=3.0, size=(n_t, n // 3, 2))
        if kind == "far":
            p += 1e6
        if kind == "lattice":
            p = np.round(p, 2)
        yield p, tau, None
        if n > 100:
            yield p, tau, 300


def test_the_compiled_lmeds_search_gives_the_numpy_searchs_fits_bit_for_bit(monkeypatch) -> None:
    """With numba, the LMedS search of `formation_error` runs compiled (`metrics._lmeds_best`: no (T, P, N)
    temporary, and only the pairs that can beat the best median so far are ranked); without, in NumPy. Both give
    the same fits bit for bit; squares that overflow (a robot 1e160 m out) send the compiled search's chunk to
    NumPy, which ranks the medians as before."""
    fields = ("distance", "gamma", "Psi", "centre", "residual", "inliers", "sigma")
    calls: list[bool] = []
    kernel = metrics._lmeds_best

    def spy(*args):
        calls.append(kernel(*args))
        return calls[-1]

    monkeypatch.setattr(metrics, "_lmeds_best", spy)
    n_cases = 0
    for p, tau, max_pairs in _lmeds_teams():
        calls.clear()
        monkeypatch.setattr(metrics, "HAVE_NUMBA", True)
        compiled = metrics.formation_error(p, tau, max_pairs=max_pairs)
        assert calls
        assert all(calls)  # the compiled search ran, all of it
        monkeypatch.setattr(metrics, "HAVE_NUMBA", False)
        plain = metrics.formation_error(p, tau, max_pairs=max_pairs)
        for name in fields:
            assert getattr(compiled, name).tobytes() == getattr(plain, name).tobytes(), (p.shape, name)
        n_cases += 1
    assert n_cases == 70
    tau = formation.line(7)
    p = _similar(tau, 1.0, 0.3, np.array([2.0, 1.0]))[None]
    p[0, 2] = [1e160, 0.0]
    calls.clear()
    with np.errstate(over="ignore"):  # its square (and the summary's) is inf
        monkeypatch.setattr(metrics, "HAVE_NUMBA", True)
        compiled = metrics.formation_error(p, tau)
        assert calls == [False]  # handed to NumPy
        monkeypatch.setattr(metrics, "HAVE_NUMBA", False)
        plain = metrics.formation_error(p, tau)
    for name in fields:
        np.testing.assert_array_equal(getattr(compiled, name), getattr(plain, name), err_msg=name)


@pytest.mark.parametrize("fused", [False, True])
def test_the_compiled_lmeds_search_squares_as_numpy_multiplies(fused: bool) -> None:
    """`_lmeds_best` with fused multiply-adds (NumPy's complex product where the CPU has FMA) and without (where
    not), against the medians computed from either product in Python (fma exact in rationals): the first pair
    with the smallest median below the best so far, bit for bit; none where no median is below it."""
    from fractions import Fraction

    def fma(x: float, y: float, z: float) -> float:
        return float(Fraction(x) * Fraction(y) + Fraction(z))

    rng = np.random.default_rng(3)
    n_t, n_p = 3, 40
    for n in (5, 8):
        z = rng.normal(size=(n_t, n)) + 1j * rng.normal(size=(n_t, n))
        w = rng.normal(size=n) + 1j * rng.normal(size=n)
        a = rng.normal(size=(n_t, n_p)) + 1j * rng.normal(size=(n_t, n_p))
        b = rng.normal(size=(n_t, n_p)) + 1j * rng.normal(size=(n_t, n_p))
        a[:, 7] = a[:, 3]  # a tie: the first pair wins
        b[:, 7] = b[:, 3]
        med = np.empty((n_t, n_p))
        for t, q in itertools.product(range(n_t), range(n_p)):
            ar, ai, br, bi = a[t, q].real, a[t, q].imag, b[t, q].real, b[t, q].imag
            sq = []
            for k in range(n):
                wr, wi = w[k].real, w[k].imag
                pr, pi = (fma(ar, wr, -(ai * wi)), fma(ar, wi, ai * wr)) if fused else (ar * wr - ai * wi,
                                                                                         ar * wi + ai * wr)  # fmt: skip
                xr, xi = (z[t, k].real - pr) - br, (z[t, k].imag - pi) - bi
                sq.append(xr * xr + xi * xi)
            sq.sort()
            med[t, q] = 0.5 * (sq[(n - 1) // 2] + sq[n // 2])
        k_lo, k_hi = (n - 1) // 2, n // 2
        best0 = np.array([np.inf, float(np.sort(med[1])[5]), 0.0])  # nothing yet, a middling best, unbeatable
        best, pick = best0.copy(), np.empty(n_t, dtype=np.int64)
        assert metrics._lmeds_best(z, w, a, b, k_lo, k_hi, fused, best, pick)
        for t in range(n_t):
            k = int(np.argmin(med[t]))
            if med[t, k] < best0[t]:
                assert (pick[t], best[t]) == (k, med[t, k])
            else:
                assert (pick[t], best[t]) == (-1, best0[t])
        assert pick[0] != 7


def test_naive_measure_misleads_when_shape_is_held():
    """Paper Fig. 3: agents hold the line, rotated and shrunk about a shifted centre — naive large, robust ~0."""
    tau = formation.line(8, spacing=0.5)
    t = np.linspace(0.0, 5.0, 11)
    q_l = np.stack([t, 0.2 * t], axis=1)
    psi_l = np.full_like(t, math.atan2(0.2, 1.0))
    desired = formation.desired_points(tau[None], q_l[:, None], psi_l[:, None], 0.0, 1.0)
    actual = formation.desired_points(tau[None], q_l[:, None] + [0.4, -0.3], psi_l[:, None], 0.5, 0.7)
    robust = metrics.formation_error(actual, tau).summary()
    naive = metrics.naive_error(actual, desired).summary()
    assert robust["max_distance"] < 1e-9
    assert naive["mean_distance"] > 0.4
    assert naive["max_distance"] > 0.8
    # And on the commanded points themselves both are zero.
    assert metrics.naive_error(desired, desired).summary()["max_distance"] == 0.0
    assert metrics.formation_error(desired, tau).summary()["max_distance"] < 1e-9


def test_naive_error_closed_form():
    rng = np.random.default_rng(8)
    desired = rng.normal(size=(3, 4, 2))
    offsets = rng.normal(size=(3, 4, 2))
    err = metrics.naive_error(desired + offsets, desired)
    d = np.linalg.norm(offsets, axis=-1)
    np.testing.assert_allclose(err.distance, d, atol=1e-12)
    assert err.summary()["max_sq_error"] == pytest.approx((d**2).max())
    assert err.summary()["mean_distance"] == pytest.approx(d.mean(axis=1).mean())


def _brute_closest(p):
    best = (math.inf, -1, -1)
    for i, j in itertools.combinations(range(p.shape[0]), 2):
        d = float(np.linalg.norm(p[i] - p[j]))
        if d < best[0]:
            best = (d, i, j)
    return best


@pytest.mark.parametrize(("seed", "n"), [(0, 2), (1, 3), (2, 40), (3, 200), (4, 120)])
def test_closest_pair_equals_brute_force(seed, n):
    p = np.random.default_rng(seed).uniform(-5.0, 5.0, size=(n, 2))
    d, i, j = metrics.closest_pair(p)
    bd, _, _ = _brute_closest(p)
    assert d == pytest.approx(bd, rel=1e-12)
    assert i < j
    assert np.linalg.norm(p[i] - p[j]) == pytest.approx(d, rel=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_closest_pair_with_two_coincident_agents(seed):
    """For some of these seeds the k-d tree lists agent 17 before agent 4 itself when querying agent 4."""
    p = np.random.default_rng(seed).uniform(size=(30, 2))
    p[17] = p[4]
    assert metrics.closest_pair(p) == (0.0, 4, 17)


@pytest.mark.parametrize("seed", range(5))
def test_closest_pair_on_a_lattice_with_many_duplicates(seed):
    """The k-d tree may list a duplicate before the point itself; the pair must still be two agents."""
    p = np.random.default_rng(seed).integers(0, 3, size=(50, 2)).astype(float)
    d, i, j = metrics.closest_pair(p)
    assert d == 0.0
    assert i < j
    np.testing.assert_array_equal(p[i], p[j])


def test_min_separation_per_time():
    rng = np.random.default_rng(9)
    p = rng.uniform(size=(4, 25, 2))
    sep = metrics.min_separation(p)
    assert sep.shape == (4,)
    np.testing.assert_allclose(sep, [_brute_closest(f)[0] for f in p], rtol=1e-12)


def test_min_clearance():
    obstacles = np.array([[0.0, 0.0, 1.0], [5.0, 0.0, 0.5]])
    p = np.array([[[2.0, 0.0], [5.0, 1.0]], [[0.0, 1.5], [5.0, 0.2]]])
    assert metrics.min_clearance(p, obstacles) == pytest.approx(-0.3)  # inside the second obstacle
    assert metrics.min_clearance(p[:1], obstacles) == pytest.approx(0.5)
    assert metrics.min_clearance(p, None) == math.inf


def test_clearance_is_the_distance_to_the_nearest_surface_bit_for_bit() -> None:
    from formation_mpc.obstacles import clearance

    rng = np.random.default_rng(0)
    for shape in ((7,), (5, 40), (3, 4, 25)):
        p = rng.uniform(-20.0, 20.0, (*shape, 2)) * rng.uniform(1e-3, 1e3)
        obs = np.c_[rng.uniform(-20.0, 20.0, (13, 2)), rng.uniform(0.1, 1.0, 13)]
        ref = (np.linalg.norm(p[..., None, :] - obs[:, :2], axis=-1) - obs[:, 2]).min(axis=-1)
        np.testing.assert_array_equal(clearance(p, obs), ref)  # the run logs' min_clearance stays as it was


@pytest.mark.parametrize(
    ("call", "field"),
    [
        (lambda: metrics.fit_similarity(np.zeros((3, 3)), np.zeros((3, 2))), "positions"),
        (lambda: metrics.fit_similarity(np.zeros((3, 2)), np.zeros((4, 2))), "tau"),
        (lambda: metrics.fit_similarity(np.zeros((3, 2)), np.ones((3, 2))), "tau"),
        (lambda: metrics.fit_similarity(np.full((3, 2), np.nan), np.eye(3, 2)), "positions"),
        (lambda: metrics.formation_error(np.zeros((2, 3, 2)), np.eye(3, 2), times=[1.0, 0.0]), "times"),
        (lambda: metrics.naive_error(np.zeros((2, 3, 2)), np.zeros((2, 4, 2))), "desired"),
        (lambda: metrics.closest_pair(np.zeros((1, 2))), "positions"),
    ],
)
def test_bad_input_names_the_field(call, field):
    with pytest.raises(ValueError, match=field):
        call()
