"""Formations: offsets τ of the built-in shapes, and the desired points of eq. (1)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from formation_mpc import formation
from formation_mpc.geometry import rot


def min_spacing(tau: np.ndarray) -> float:
    return min(float(np.linalg.norm(a - b)) for a, b in itertools.combinations(tau, 2))


@pytest.mark.parametrize(("name", "n"), [("line", 7), ("wedge", 9), ("grid", 10), ("circle", 8), ("gt", None)])
def test_builtin_shapes_count_and_centroid(name, n):
    tau = formation.shape(name, n, spacing=0.5)
    expected = 16 if name == "gt" else n
    assert tau.shape == (expected, 2)
    np.testing.assert_allclose(tau.mean(axis=0), 0.0, atol=1e-12)
    assert np.all(np.isfinite(tau))
    # no two agents share a desired point
    assert min_spacing(tau) > 0.1


@pytest.mark.parametrize("shape_fn", [formation.line, formation.wedge, formation.grid])
@pytest.mark.parametrize("spacing", [0.3, 0.5, 1.2])
def test_spaced_shapes_have_the_requested_minimum_spacing(shape_fn, spacing):
    tau = shape_fn(9, spacing)
    assert min_spacing(tau) == pytest.approx(spacing, rel=1e-12)


def test_line_is_across_the_direction_of_travel():
    tau = formation.line(5, 0.5)
    np.testing.assert_array_equal(tau[:, 0], 0.0)
    np.testing.assert_allclose(np.diff(tau[:, 1]), 0.5)


def test_circle_points_on_radius_with_equal_chords():
    tau = formation.circle(7, radius=1.3)
    np.testing.assert_allclose(np.linalg.norm(tau, axis=1), 1.3)
    np.testing.assert_allclose(tau[0], [1.3, 0.0])
    chords = np.linalg.norm(tau - np.roll(tau, -1, axis=0), axis=1)
    np.testing.assert_allclose(chords, 2.0 * 1.3 * math.sin(math.pi / 7))


def test_gt_scales_with_spacing():
    np.testing.assert_allclose(formation.shape("gt", spacing=1.0), 2.0 * formation.shape("gt", spacing=0.5))
    height = np.ptp(formation.gt(1.0)[:, 1])
    assert 1.2 <= height <= 1.8  # "letters about 1.5·scale m tall"


def test_explicit_offsets_and_bad_input():
    pts = [[1.0, 2.0], [3.0, -1.0]]
    np.testing.assert_array_equal(formation.explicit(pts), pts)  # used as given, not re-centred
    with pytest.raises(ValueError, match="shape"):
        formation.explicit([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="finite"):
        formation.explicit([[1.0, math.nan]])
    with pytest.raises(ValueError, match="unknown formation shape"):
        formation.shape("hexagon", 6)
    with pytest.raises(ValueError, match="number of agents"):
        formation.line(0)


def test_desired_points_hand_computed():
    # ψ_l = 90°, Ψ = 0, γ = 2: τ = (1, 0) ahead of the leader → 2 m along +y from q_l = (3, 4)
    np.testing.assert_allclose(formation.desired_points([1.0, 0.0], [3.0, 4.0], math.pi / 2, 0.0, 2.0), [3.0, 6.0])
    # ψ_l = 0, Ψ = 90°, γ = 1: τ = (0, 1) (left of the leader) is rotated to −x
    np.testing.assert_allclose(
        formation.desired_points([0.0, 1.0], [0.0, 0.0], 0.0, math.pi / 2, 1.0), [-1.0, 0.0], atol=1e-15
    )
    # ψ_l + Ψ = 45°, γ = 0.5, τ = (2, 0): half of 2 m along the diagonal
    r = math.sqrt(0.5)
    np.testing.assert_allclose(
        formation.desired_points([2.0, 0.0], [1.0, 1.0], math.pi / 8, math.pi / 8, 0.5), [1.0 + r, 1.0 + r]
    )


def test_desired_points_eq1_batched_equals_loop():
    rng = np.random.default_rng(7)
    n = 40
    tau = rng.uniform(-2, 2, (n, 2))
    q_l = rng.uniform(-5, 5, (n, 2))
    psi_l, Psi = rng.uniform(-4, 4, (2, n))
    gamma = rng.uniform(0.2, 3.0, n)
    batched = formation.desired_points(tau, q_l, psi_l, Psi, gamma)
    loop = np.array([rot(psi_l[i] + Psi[i]) @ (gamma[i] * tau[i]) + q_l[i] for i in range(n)])
    np.testing.assert_allclose(batched, loop, rtol=0, atol=1e-14)
    # one leader, many offsets (the common call)
    shared = formation.desired_points(tau, q_l[0], psi_l[0], Psi[0], gamma[0])
    np.testing.assert_allclose(shared, (gamma[0] * tau) @ rot(psi_l[0] + Psi[0]).T + q_l[0], atol=1e-14)
