"""The unicycle plant: exact arc steps against the closed-form arc, circles, and the order of stated-order methods."""

from __future__ import annotations

import math
from decimal import Decimal, getcontext

import numpy as np
import pytest

from formation_mpc.analysis import euler_step, rk4_step
from formation_mpc.dual import SERIES_TURN, _arc_series
from formation_mpc.geometry import J, h
from formation_mpc.jit import njit
from formation_mpc.leader import leader_pose
from formation_mpc.unicycle import rhs, step_exact


@pytest.mark.parametrize("omega", [1.1, -0.7, 0.0, 1e-11, 0.5e-2 / 0.05, 1.0e-2 / 0.05 * 1.0001])
def test_composed_exact_steps_equal_the_closed_form_arc(omega):
    """50 steps of dt by the numba kernel land on leader_pose (independent NumPy closed form) at 50·dt."""
    rng = np.random.default_rng(11)
    p = np.column_stack([rng.uniform(-3, 3, (8, 2)), rng.uniform(-math.pi, math.pi, 8)])
    v = rng.uniform(-1.0, 1.5, 8)
    dt, n = 0.05, 50
    x = p.copy()
    for _ in range(n):
        x = step_exact(x, v, omega, dt)
    np.testing.assert_allclose(x, leader_pose(p[:, :2], p[:, 2], v, omega, n * dt), rtol=0, atol=1e-12)


def test_exact_step_agrees_with_closed_form_across_the_series_switch():
    """The kernel switches to series at |ω s| = SERIES_TURN: no jump there (1e-14 against np.sinc's closed form)."""
    p = np.array([0.3, -0.2, 0.4])
    for turn in (0.999 * SERIES_TURN, SERIES_TURN, 1.001 * SERIES_TURN, -SERIES_TURN, 1e-2, 3e-3, 0.6):
        s = 2.0
        w = turn / s
        exact = step_exact(p, 1.0, w, s)
        np.testing.assert_allclose(exact, leader_pose(p[:2], p[2], 1.0, w, s), rtol=0, atol=1e-14)


def _taylor_reference(x: float) -> list[Decimal]:
    """S, dS/dx, C, dC/dx, sin x, cos x to 50 digits (S = sin x / x, C = (1 − cos x) / x), from 25-term series."""
    getcontext().prec = 50
    X = Decimal(x)
    fac = [Decimal(math.factorial(k)) for k in range(52)]
    sin = sum((-1) ** k * X ** (2 * k + 1) / fac[2 * k + 1] for k in range(25))
    cos = sum((-1) ** k * X ** (2 * k) / fac[2 * k] for k in range(25))
    return [sin / X, (X * cos - sin) / X**2, (1 - cos) / X, (X * sin - (1 - cos)) / X**2, sin, cos]


@njit
def _compiled_arc_series(x):  # the helper as compiled (kernels call it from compiled code only)
    return _arc_series(x)


def test_arc_series_is_correct_to_the_last_bits():
    """The series of `dual.arc_terms_trig` (no sin/cos calls) match a 50-digit reference within 3 ulp, all six."""
    for x in np.linspace(-SERIES_TURN, SERIES_TURN, 401):
        if x == 0.0:
            continue
        got = _compiled_arc_series(float(x))
        for g, ref in zip(got, _taylor_reference(float(x)), strict=True):
            assert abs(float((Decimal(g) - ref) / ref)) < 6.7e-16


def test_constant_inputs_trace_a_circle_of_radius_v_over_omega():
    p0 = np.array([1.0, 2.0, 0.3])
    v, w = 0.8, -1.6
    t = np.linspace(0.0, 7.0, 71)
    poses = step_exact(np.broadcast_to(p0, (t.size, 3)), v, w, t)
    centre = p0[:2] + (v / w) * (J @ h(p0[2]))
    np.testing.assert_allclose(np.linalg.norm(poses[:, :2] - centre, axis=1), abs(v / w), atol=1e-14)
    np.testing.assert_allclose(poses[:, 2], p0[2] + w * t, atol=1e-14)
    # the heading is tangent to the circle: h(ψ) ⟂ (q − c)
    np.testing.assert_allclose(np.sum(h(poses[:, 2]) * (poses[:, :2] - centre), axis=1), 0.0, atol=1e-14)


def test_rhs_is_the_time_derivative_of_the_exact_step():
    rng = np.random.default_rng(12)
    p = np.column_stack([rng.uniform(-3, 3, (10, 2)), rng.uniform(-4, 4, 10)])
    v, w = rng.uniform(-1, 1, 10), rng.uniform(-3, 3, 10)
    step = 1e-6
    central = (step_exact(p, v, w, step) - step_exact(p, v, w, -step)) / (2 * step)
    np.testing.assert_allclose(central, rhs(p, v, w), rtol=0, atol=1e-9)


def test_step_exact_batched_equals_loop():
    rng = np.random.default_rng(13)
    p = np.column_stack([rng.uniform(-3, 3, (20, 2)), rng.uniform(-4, 4, 20)])
    v, w, dt = rng.uniform(-1, 1, 20), rng.uniform(-3, 3, 20), rng.uniform(0.0, 0.5, 20)
    batched = step_exact(p, v, w, dt)
    for i in range(20):
        np.testing.assert_array_equal(step_exact(p[i], v[i], w[i], dt[i]), batched[i])
    # leading axes are kept
    assert step_exact(p.reshape(4, 5, 3), v.reshape(4, 5), w.reshape(4, 5), 0.1).shape == (4, 5, 3)


@pytest.mark.parametrize(("method", "order"), [(euler_step, 1), (rk4_step, 4)])
def test_order_of_accuracy_against_the_exact_arc(method, order):
    """Global error at T of the stated-order method on q̇ = v h(ψ), ψ̇ = ω: slope of log error vs log dt."""
    p0 = np.array([0.0, 0.0, 0.2])
    v, w, t_end = 1.0, 1.3, 2.0
    exact = leader_pose(p0[:2], p0[2], v, w, t_end)
    dts = np.array([0.1, 0.05, 0.025, 0.0125])
    errors = []
    for dt in dts:
        x = p0.copy()
        for k in range(round(t_end / dt)):
            x = method(lambda _t, y: rhs(y, v, w), k * dt, x, dt)
        errors.append(np.linalg.norm(x - exact))
    slope = np.polyfit(np.log(dts), np.log(errors), 1)[0]
    assert slope == pytest.approx(order, abs=0.15)
