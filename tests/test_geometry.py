"""Planar geometry of Sec. II: h(ψ), J, R(a), angle wrapping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formation_mpc.geometry import J, h, rot, wrap_angle, wrap_angle_scalar

RNG_SEED = 20240601


def test_h_is_unit_and_its_derivative_is_J_h():
    psi = np.random.default_rng(RNG_SEED).uniform(-10.0, 10.0, 200)
    np.testing.assert_allclose(np.linalg.norm(h(psi), axis=-1), 1.0, rtol=0, atol=1e-15)
    step = 1e-6
    dh = (h(psi + step) - h(psi - step)) / (2.0 * step)
    np.testing.assert_allclose(dh, h(psi) @ J.T, rtol=0, atol=1e-9)


def test_J_is_rotation_by_plus_90_degrees():
    psi = np.random.default_rng(RNG_SEED + 1).uniform(-4.0, 4.0, 50)
    np.testing.assert_allclose(h(psi) @ J.T, h(psi + math.pi / 2.0), atol=1e-15)
    np.testing.assert_allclose(J @ J, -np.eye(2))
    np.testing.assert_allclose(rot(math.pi / 2.0), J, atol=1e-16)


def test_rotation_composes_and_is_orthonormal():
    rng = np.random.default_rng(RNG_SEED + 2)
    a, b = rng.uniform(-7.0, 7.0, (2, 100))
    R = rot(a)
    assert R.shape == (100, 2, 2)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, h(b)), h(a + b), atol=1e-14)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(2), (100, 2, 2)), atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-15)
    np.testing.assert_allclose(R @ rot(b), rot(a + b), atol=1e-14)


def test_wrap_angle_range_and_multiple_of_two_pi():
    a = np.random.default_rng(RNG_SEED + 3).uniform(-50.0, 50.0, 1000)
    w = wrap_angle(a)
    assert np.all(w >= -math.pi)
    assert np.all(w < math.pi)
    k = (a - w) / (2.0 * math.pi)
    np.testing.assert_allclose(k, np.round(k), atol=1e-12)
    assert wrap_angle(math.pi) == pytest.approx(-math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(-math.pi)
    assert wrap_angle(0.3) == pytest.approx(0.3, abs=1e-15)


def test_wrap_angle_scalar_equals_numpy_form():
    a = np.random.default_rng(RNG_SEED + 4).uniform(-50.0, 50.0, 100)
    loop = np.array([wrap_angle_scalar(float(x)) for x in a])
    np.testing.assert_array_equal(loop, wrap_angle(a))
