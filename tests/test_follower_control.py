"""The ε-point follower controller (eqs. 6–10): reference values, saturation, batching, Lemma II.2, Theorem II.3."""

from __future__ import annotations

import math

import numpy as np
import pytest

from formation_mpc.analysis import (
    eps_tracked_pose,
    integrate_heading_error,
    simulate_tracking,
    unstable_equilibrium,
)
from formation_mpc.follower import follower_control, limits_array
from formation_mpc.geometry import J, h, wrap_angle
from formation_mpc.leader import desired_motion_batch

FREE = 1e9  # limits that never bind: the unsaturated law


def random_case(seed: int, n: int = 30):
    rng = np.random.default_rng(seed)
    poses = np.column_stack([rng.uniform(-2, 2, (n, 2)), rng.uniform(-math.pi, math.pi, n)])
    q_fd = rng.uniform(-2, 2, (n, 2))
    h_fd = h(rng.uniform(-math.pi, math.pi, n))
    v_fd = rng.uniform(0.05, 1.0, n)
    omega_fd = rng.uniform(-2, 2, n)
    eps = rng.uniform(0.05, 0.3, n)
    k_track = rng.uniform(0.5, 3.0, n)
    return poses, q_fd, h_fd, v_fd, omega_fd, eps, k_track


def reference_control(poses, q_fd, h_fd, v_fd, omega_fd, eps, k_track):
    """Eqs. (6), (7), (10), (9) written out in NumPy, one line each."""
    q_de = q_fd + eps[:, None] * h_fd  # (6)
    dq_de = v_fd[:, None] * h_fd + (eps * omega_fd)[:, None] * (h_fd @ J.T)  # (7)
    q_fe = poses[:, :2] + eps[:, None] * h(poses[:, 2])
    u = dq_de + k_track[:, None] * (q_de - q_fe)  # (10)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    v = c * u[:, 0] + s * u[:, 1]  # (9): R(−ψ_f) u, lateral part over ε
    w = (-s * u[:, 0] + c * u[:, 1]) / eps
    return np.column_stack([v, w])


def test_unsaturated_control_equals_eqs_6_to_10():
    poses, q_fd, h_fd, v_fd, omega_fd, eps, k = random_case(21)
    u = follower_control(poses, q_fd, h_fd, v_fd, omega_fd, limits_array(eps, k, FREE, FREE, len(eps)))
    np.testing.assert_allclose(u, reference_control(poses, q_fd, h_fd, v_fd, omega_fd, eps, k), rtol=1e-12, atol=1e-12)


def test_saturation_scales_into_each_agents_own_limits_keeping_the_direction():
    poses, q_fd, h_fd, v_fd, omega_fd, eps, k = random_case(22, n=200)
    rng = np.random.default_rng(23)
    v_max = rng.uniform(0.05, 1.0, 200)
    w_max = rng.uniform(0.2, 6.0, 200)
    free = follower_control(poses, q_fd, h_fd, v_fd, omega_fd, limits_array(eps, k, FREE, FREE, 200))
    sat = follower_control(poses, q_fd, h_fd, v_fd, omega_fd, limits_array(eps, k, v_max, w_max, 200))
    assert np.all(np.abs(sat[:, 0]) <= v_max * (1 + 1e-15))
    assert np.all(np.abs(sat[:, 1]) <= w_max * (1 + 1e-15))
    scale = np.minimum(1.0, np.minimum(v_max / np.abs(free[:, 0]), w_max / np.abs(free[:, 1])))
    np.testing.assert_allclose(sat, free * scale[:, None], rtol=1e-14, atol=0.0)
    # one channel sits exactly on its bound wherever the agent saturates; free agents are untouched
    on_v = np.isclose(np.abs(sat[:, 0]), v_max, rtol=1e-14)
    on_w = np.isclose(np.abs(sat[:, 1]), w_max, rtol=1e-14)
    np.testing.assert_array_equal(on_v | on_w, scale < 1.0)
    np.testing.assert_array_equal(sat[scale == 1.0], free[scale == 1.0])
    # the case mixes bound and free agents, and both channels bind somewhere
    assert (scale < 1.0).sum() > 10
    assert (scale == 1.0).sum() > 0
    assert on_v.any()
    assert on_w.any()


def test_batched_control_equals_loop_of_single_agents():
    poses, q_fd, h_fd, v_fd, omega_fd, eps, k = random_case(24)
    limits = limits_array(eps, k, 0.5, np.linspace(0.5, 5.0, len(eps)), len(eps))
    batched = follower_control(poses, q_fd, h_fd, v_fd, omega_fd, limits)
    for i in range(len(eps)):
        one = follower_control(poses[i], q_fd[i], h_fd[i], v_fd[i], omega_fd[i], limits[i])
        np.testing.assert_array_equal(one[0], batched[i])


def test_limits_array_broadcasts_scalars_and_per_agent_values():
    lim = limits_array(0.1, [1.0, 2.0, 3.0], 0.5, 4.0, 3)
    inf = np.inf  # no wheel limit: rim speed inf, half axle 0
    np.testing.assert_array_equal(lim, [[0.1, 1.0, 0.5, 4.0, inf, 0.0], [0.1, 2.0, 0.5, 4.0, inf, 0.0],
                                        [0.1, 3.0, 0.5, 4.0, inf, 0.0]])  # fmt: skip
    wheels = limits_array(0.1, 1.0, 0.5, 4.0, 2, [0.2, 0.3], 0.05)
    np.testing.assert_array_equal(wheels[:, 4:], [[0.2, 0.05], [0.3, 0.05]])


# --- closed loops (continuous time, RK4) ---------------------------------------------------------------

LEADER0 = np.array([0.5, -0.3, 0.4])
V_L, OMEGA_L = 0.5, 2.0
TAU3 = np.array([[0.0, 0.0], [-0.5, 0.5], [0.3, -0.6]])


def test_lemma_II2_eps_point_error_decays_exponentially():
    """Without saturation and obstacles, q_fdε − q_fε = e(0) exp(−k_track t) for each agent's own k_track."""
    rng = np.random.default_rng(31)
    n = 3
    tau = TAU3
    k_track = np.array([1.0, 1.5, 2.0])
    eps = np.array([0.1, 0.2, 0.15])
    q_fd0, _, _ = desired_motion_batch(tau, LEADER0[:2], LEADER0[2], 0.0, 1.0, V_L, OMEGA_L)
    poses0 = np.column_stack([q_fd0 + rng.uniform(-0.4, 0.4, (n, 2)), rng.uniform(-math.pi, math.pi, n)])
    run = simulate_tracking(
        tau, LEADER0, V_L, OMEGA_L, poses0, limits_array(eps, k_track, FREE, FREE, n), t_end=3.0, dt=2e-3, method="rk4"
    )
    err = run.eps_point_error
    expected = err[0][None] * np.exp(-k_track[None, :, None] * run.t[:, None, None])
    rel = np.linalg.norm(err - expected, axis=-1) / np.linalg.norm(expected, axis=-1)
    assert rel.max() <= 1e-6
    # and it is not trivially zero: the error shrank by e^{−k T}
    np.testing.assert_allclose(
        np.linalg.norm(err[-1], axis=-1) / np.linalg.norm(err[0], axis=-1), np.exp(-3.0 * k_track), rtol=1e-6
    )


@pytest.fixture(scope="module")
def random_start_run():
    rng = np.random.default_rng(41)
    n = 6
    tau = rng.uniform(-1.0, 1.0, (n, 2))
    q_fd0, _, _ = desired_motion_batch(tau, LEADER0[:2], LEADER0[2], 0.3, 1.2, V_L, OMEGA_L)
    poses0 = np.column_stack([q_fd0 + rng.uniform(-1.5, 1.5, (n, 2)), rng.uniform(-math.pi, math.pi, n)])
    limits = limits_array(0.1, 2.0, FREE, FREE, n)
    return simulate_tracking(tau, LEADER0, V_L, OMEGA_L, poses0, limits, 16.0, 5e-3, Psi=0.3, gamma=1.2, method="rk4")


def test_theorem_II3_random_starts_converge(random_start_run):
    run = random_start_run
    e = run.heading_error
    pos = np.linalg.norm(run.position_error, axis=-1)
    assert np.all(pos[0] > 0.1)  # they start off their points
    assert np.all(np.abs(wrap_angle(e[-1])) < 1e-6)  # heading error → 0 mod 2π
    assert np.all(pos[-1] < 1e-6)  # position error → 0
    # the heading error converges to a multiple of 2π, and its winding is recorded
    np.testing.assert_allclose(e[-1] / (2 * math.pi), np.round(e[-1] / (2 * math.pi)), atol=1e-6)


def test_position_error_splits_into_eps_error_and_heading_term(random_start_run):
    """q_f − q_fd = (q_fε − q_fdε) + ε (h(ψ_fd) − h(ψ_f)), so ‖q_f − q_fd‖ ≤ ‖e_ε‖ + 2ε|sin(e/2)| all along."""
    run = random_start_run
    pos = np.linalg.norm(run.position_error, axis=-1)
    bound = np.linalg.norm(run.eps_point_error, axis=-1) + 2 * run.eps * np.abs(np.sin(run.heading_error / 2))
    assert np.all(pos <= bound + 1e-12)


@pytest.fixture(scope="module")
def eps_tracked_run():
    """Starts with ε-tracking already achieved, heading errors just above and just below each agent's e*."""
    tau = np.repeat(TAU3, 2, axis=0)
    q_fd0, h_fd0, v_fd0 = desired_motion_batch(tau, LEADER0[:2], LEADER0[2], 0.0, 1.0, V_L, OMEGA_L)
    e_star = np.array([unstable_equilibrium(v, 0.1, OMEGA_L) for v in v_fd0])
    e0 = e_star + np.tile([0.05, -0.05], 3)
    poses0 = eps_tracked_pose(q_fd0, h_fd0, e0, np.full(6, 0.1))
    limits = limits_array(0.1, 2.0, FREE, FREE, 6)
    run = simulate_tracking(tau, LEADER0, V_L, OMEGA_L, poses0, limits, 8.0, 5e-3, method="rk4")
    return run, e0, v_fd0


def test_theorem_II3_heading_error_obeys_its_ode(eps_tracked_run):
    """Once ε-tracked, the closed loop's heading error is the solution of ė = −(v_fd/ε) sin e − ω_fd (1 − cos e)."""
    run, e0, v_fd0 = eps_tracked_run
    assert np.abs(run.eps_point_error).max() < 1e-6  # the ε-tracked set is invariant
    np.testing.assert_allclose(run.heading_error[0], e0, atol=1e-12)
    for i in range(len(e0)):
        ode = integrate_heading_error(e0[i], run.t, v_fd0[i], 0.1, OMEGA_L)
        np.testing.assert_allclose(run.heading_error[:, i], ode, rtol=0, atol=1e-4)


def test_theorem_II3_starts_below_e_star_converge_after_one_extra_turn(eps_tracked_run):
    run, e0, _ = eps_tracked_run
    e_end = run.heading_error[-1]
    above, below = e_end[0::2], e_end[1::2]
    np.testing.assert_allclose(above, 0.0, atol=1e-4)
    np.testing.assert_allclose(below, -2 * math.pi, atol=1e-4)
    # below e*, the error first grows away from e*, passes −π, then settles at −2π
    assert np.all(run.heading_error[:, 1::2].min(axis=0) < -2 * math.pi + 1e-3)
    assert np.all(np.max(run.heading_error[:, 1::2], axis=0) <= e0[1::2] + 1e-9)


def test_eps_tracked_position_error_is_2_eps_sin_half_e(eps_tracked_run):
    """On the ε-tracked set the follower sits on the ε-circle: ‖q_f − q_fd‖ = 2ε|sin(e/2)| ≤ 2ε."""
    run, _, _ = eps_tracked_run
    pos = np.linalg.norm(run.position_error, axis=-1)
    np.testing.assert_allclose(pos, 2 * 0.1 * np.abs(np.sin(run.heading_error / 2)), rtol=0, atol=1e-6)
    assert pos.max() <= 2 * 0.1 + 1e-9
    assert pos.max() > 0.19  # the below-e* starts swing through the far side of the circle


def test_sampled_data_plant_respects_saturation_and_converges():
    """The demo's plant (input held for 0.01 s, exact arc): per-agent limits hold at every step and it converges."""
    tau = TAU3
    q_fd0, _, _ = desired_motion_batch(tau, LEADER0[:2], LEADER0[2], 0.0, 1.0, V_L, 0.25)
    offsets = np.array([[1.0, -1.0], [-1.0, 0.5], [0.2, 1.2]])
    poses0 = np.column_stack([q_fd0 + offsets, [math.pi, 0.0, -2.0]])
    v_max = np.array([0.8, 1.0, 1.2])
    w_max = np.array([2.0, 3.0, 4.0])
    run = simulate_tracking(tau, LEADER0, V_L, 0.25, poses0, limits_array(0.1, 1.5, v_max, w_max, 3), 20.0, 0.01)
    assert np.all(np.abs(run.inputs[..., 0]) <= v_max)
    assert np.all(np.abs(run.inputs[..., 1]) <= w_max)
    assert np.any(np.isclose(np.abs(run.inputs[..., 0]), v_max, rtol=1e-14))  # the limits did bind
    assert np.all(np.linalg.norm(run.position_error[-1], axis=-1) < 1e-6)
