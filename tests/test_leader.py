"""The leader's arc (eqs. 2–3) and the desired follower motion (Lemma II.1, eqs. 4–5)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formation_mpc.formation import desired_points
from formation_mpc.geometry import J, h
from formation_mpc.leader import desired_motion_batch, desired_motion_case_split, desired_velocity, leader_pose

N = 60


def random_setup(seed: int, omega_l: float):
    """N random (τ, Ψ, γ, leader start, v_l, t); ω_l given (one value for all)."""
    rng = np.random.default_rng(seed)
    v_l = rng.uniform(0.1, 1.5, N) * rng.choice([-1.0, 1.0], N)
    return {
        "tau": rng.uniform(-2.0, 2.0, (N, 2)),
        "Psi": rng.uniform(-math.pi, math.pi, N),
        "gamma": rng.uniform(0.3, 2.5, N),
        "q_l0": rng.uniform(-3.0, 3.0, (N, 2)),
        "psi_l0": rng.uniform(-math.pi, math.pi, N),
        "v_l": v_l,
        "omega_l": np.full(N, omega_l),
        "t": rng.uniform(0.0, 6.0, N),
    }


def q_fd_at(s, t):
    lead = leader_pose(s["q_l0"], s["psi_l0"], s["v_l"], s["omega_l"], t)
    return desired_points(s["tau"], lead[:, :2], lead[:, 2], s["Psi"], s["gamma"]), lead


OMEGAS = [0.8, -1.3, 0.0, 3e-7, -2.5]


@pytest.mark.parametrize("omega_l", OMEGAS)
def test_lemma_II1_rigid_body_velocity_is_the_derivative_of_q_fd(omega_l):
    s = random_setup(1, omega_l)
    step = 1e-5
    fwd, _ = q_fd_at(s, s["t"] + step)
    bwd, _ = q_fd_at(s, s["t"] - step)
    central = (fwd - bwd) / (2.0 * step)
    _, lead = q_fd_at(s, s["t"])
    rigid = desired_velocity(s["tau"], lead[:, :2], lead[:, 2], s["Psi"], s["gamma"], s["v_l"], s["omega_l"])
    np.testing.assert_allclose(rigid, central, rtol=0, atol=1e-8)


@pytest.mark.parametrize("omega_l", OMEGAS)
def test_lemma_II1_rigid_body_form_equals_case_split_eq5(omega_l):
    s = random_setup(2, omega_l)
    q_fd, lead = q_fd_at(s, s["t"])
    rigid = desired_velocity(s["tau"], lead[:, :2], lead[:, 2], s["Psi"], s["gamma"], s["v_l"], s["omega_l"])
    for i in range(N):
        psi_fd, v_fd = desired_motion_case_split(q_fd[i], lead[i, :2], lead[i, 2], s["v_l"][i], omega_l)
        np.testing.assert_allclose(v_fd * h(psi_fd), rigid[i], rtol=0, atol=1e-9)
        if omega_l != 0.0:
            # eq. (5): v_fd = ρ_fd |ω_l| ≥ 0 is the speed of the rigid-body motion
            assert v_fd == pytest.approx(np.linalg.norm(rigid[i]), rel=1e-9)
        else:
            assert (psi_fd, v_fd) == (lead[i, 2], s["v_l"][i])


@pytest.mark.parametrize("omega_l", OMEGAS)
def test_numba_kernel_desired_motion_equals_numpy_forms(omega_l):
    s = random_setup(3, omega_l)
    q_fd, lead = q_fd_at(s, s["t"])
    rigid = desired_velocity(s["tau"], lead[:, :2], lead[:, 2], s["Psi"], s["gamma"], s["v_l"], s["omega_l"])
    kq, kh, kv = desired_motion_batch(s["tau"], lead[:, :2], lead[:, 2], s["Psi"], s["gamma"], s["v_l"], omega_l)
    np.testing.assert_allclose(kq, q_fd, rtol=0, atol=1e-13)
    np.testing.assert_allclose(kv, np.linalg.norm(rigid, axis=1), rtol=1e-12)
    np.testing.assert_allclose(kh * kv[:, None], rigid, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(kh, axis=1), 1.0, atol=1e-14)


def test_desired_motion_batch_equals_loop_of_single_calls():
    s = random_setup(4, 0.6)
    args = (s["tau"], s["q_l0"], s["psi_l0"], s["Psi"], s["gamma"], s["v_l"], s["omega_l"])
    bq, bh, bv = desired_motion_batch(*args)
    for i in range(N):
        q, hh, v = desired_motion_batch(*(a[i : i + 1] for a in args))
        np.testing.assert_array_equal(q[0], bq[i])
        np.testing.assert_array_equal(hh[0], bh[i])
        np.testing.assert_array_equal(v[0], bv[i])


def test_desired_point_circles_the_arc_centre_at_the_leader_rate():
    """ω_fd = ω_l: the desired heading turns at the leader's rate, and the point stays at ρ_fd from c (eq. 3)."""
    s = random_setup(5, 0.9)
    times = np.linspace(0.0, 5.0, 11)
    c = (s["v_l"] / s["omega_l"])[:, None] * (h(s["psi_l0"]) @ J.T) + s["q_l0"]
    radii, headings = [], []
    for t in times:
        q, lead = q_fd_at(s, np.full(N, t))
        radii.append(np.linalg.norm(q - c, axis=1))
        _, hh, _ = desired_motion_batch(s["tau"], lead[:, :2], lead[:, 2], s["Psi"], s["gamma"], s["v_l"], 0.9)
        headings.append(np.arctan2(hh[:, 1], hh[:, 0]))
    radii_arr = np.array(radii)
    np.testing.assert_allclose(radii_arr, np.broadcast_to(radii_arr[0], radii_arr.shape), atol=1e-12)
    rates = np.diff(np.unwrap(np.array(headings), axis=0), axis=0) / np.diff(times)[:, None]
    np.testing.assert_allclose(rates, 0.9, atol=1e-10)


def test_leader_pose_is_smooth_through_omega_zero():
    q0, psi0, v, s = np.array([1.0, -2.0]), 0.7, 0.8, 3.0
    straight = leader_pose(q0, psi0, v, 0.0, s)
    np.testing.assert_allclose(straight[:2], q0 + v * s * h(psi0), atol=1e-15)
    for w in (1e-12, -1e-9, 1e-6):
        np.testing.assert_allclose(leader_pose(q0, psi0, v, w, s), straight, atol=5 * abs(w) * v * s * s)
    # the closed form is exact at a quarter turn: ψ_l0 = 0 from the origin, radius v/ω
    quarter = leader_pose([0.0, 0.0], 0.0, 1.0, 0.5, math.pi)
    np.testing.assert_allclose(quarter, [2.0, 2.0, math.pi / 2.0], atol=1e-14)
