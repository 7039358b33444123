"""Heading analysis of Theorem II.3 / Fig. 2: ODE, V̇ = eq. (12), e*, the set V̇ ≤ 0, convergence times, figures."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from matplotlib.patches import Polygon, Rectangle
from scipy.optimize import brentq

from formation_mpc import analysis as an
from formation_mpc.follower import limits_array
from formation_mpc.viz.heading import heading_figure, tracking_figure

PARAMS = [(0.5, 0.1, 5.0), (0.5, 0.1, 100.0), (0.5, 0.1, -5.0), (0.2, 0.3, 0.4), (1.3, 0.05, -40.0), (0.5, 0.1, 0.0)]


def test_vdot_is_the_papers_eq12():
    rng = np.random.default_rng(51)
    psi_f, psi_fd = rng.uniform(-7, 7, (2, 500))
    for v, eps, w in PARAMS:
        np.testing.assert_allclose(
            an.lyapunov_rate(psi_f - psi_fd, v, eps, w), an.lyapunov_rate_eq12(psi_f, psi_fd, v, eps, w), atol=1e-11
        )


def test_vdot_is_the_time_derivative_of_v_along_the_ode():
    t = np.linspace(0.0, 0.6, 6001)
    e = an.integrate_heading_error(-2.0, t, 0.5, 0.1, 5.0)
    dv = np.gradient(an.lyapunov(e), t, edge_order=2)
    np.testing.assert_allclose(dv[5:-5], an.lyapunov_rate(e, 0.5, 0.1, 5.0)[5:-5], atol=1e-5)


@pytest.mark.parametrize(("v", "eps", "w"), [p for p in PARAMS if p[2] != 0.0])
def test_unstable_equilibrium_is_the_odes_root_and_is_unstable(v, eps, w):
    e_star = an.unstable_equilibrium(v, eps, w)
    assert np.sign(e_star) == -np.sign(w)
    lo, hi = (e_star - 0.05, min(e_star + 0.05, -1e-3)) if w > 0 else (max(e_star - 0.05, 1e-3), e_star + 0.05)
    root = brentq(lambda x: float(an.heading_error_rate(x, v, eps, w)), lo, hi, xtol=1e-15, rtol=1e-15)
    assert root == pytest.approx(e_star, abs=1e-12)
    # linear rates: +v_fd/ε at e* (unstable), −v_fd/ε at 0 (stable)
    d = 1e-6
    slope = (an.heading_error_rate(e_star + d, v, eps, w) - an.heading_error_rate(e_star - d, v, eps, w)) / (2 * d)
    assert slope == pytest.approx(v / eps, rel=1e-6)
    slope0 = (an.heading_error_rate(d, v, eps, w) - an.heading_error_rate(-d, v, eps, w)) / (2 * d)
    assert slope0 == pytest.approx(-v / eps, rel=1e-6)


def test_paper_values_give_minus_pi_over_2_not_minus_1_79():
    assert an.unstable_equilibrium(0.5, 0.1, 5.0) == pytest.approx(-math.pi / 2, abs=1e-12)
    lo, hi = an.vdot_nonpositive_interval(0.5, 0.1, 5.0)
    assert lo == pytest.approx(-math.pi / 2, abs=1e-12)
    assert hi == math.pi
    nlo, nhi = an.vdot_nonpositive_interval_numeric(0.5, 0.1, 5.0)
    assert nlo == pytest.approx(-math.pi / 2, abs=1e-9)
    assert nhi == math.pi
    # the paper's stated lower end −1.79 lies where V̇ > 0
    assert an.lyapunov_rate(-1.79, 0.5, 0.1, 5.0) > 0.5


@pytest.mark.parametrize(("v", "eps", "w"), PARAMS)
def test_vdot_nonpositive_interval_numeric_matches_analytic(v, eps, w):
    lo, hi = an.vdot_nonpositive_interval(v, eps, w)
    nlo, nhi = an.vdot_nonpositive_interval_numeric(v, eps, w)
    assert nlo == pytest.approx(lo, abs=1e-9)
    assert nhi == pytest.approx(hi, abs=1e-9)
    inside = np.linspace(lo, hi, 2001)[1:-1]
    assert np.all(an.lyapunov_rate(inside, v, eps, w) <= 1e-15)
    if w > 0:
        assert np.all(an.lyapunov_rate(np.linspace(-math.pi + 1e-3, lo - 1e-3, 200), v, eps, w) > 0)
    elif w < 0:
        assert np.all(an.lyapunov_rate(np.linspace(hi + 1e-3, math.pi - 1e-3, 200), v, eps, w) > 0)


@pytest.mark.parametrize(("v", "eps", "w"), [(0.5, 0.1, 5.0), (0.5, 0.1, 100.0), (0.2, 0.3, -0.4)])
def test_integrated_convergence_time_equals_closed_form(v, eps, w):
    res = an.analyze_heading(v, eps, w, n_e0=73)
    finite = np.isfinite(res.convergence_time_s)
    np.testing.assert_allclose(res.convergence_time_s[finite], res.convergence_time_closed_form_s[finite], atol=1e-7)
    # every start converges, except one sitting on e* itself
    not_converged = res.e0[~finite]
    assert np.all(np.abs(not_converged - res.unstable_equilibrium) < 1e-12)
    assert res.convergence_time_s[np.argmin(np.abs(res.e0))] == 0.0


def test_convergence_time_is_where_v_reaches_one_percent():
    v, eps, w = 0.5, 0.1, 5.0
    for e0 in (-3.0, -1.7, -1.4, 0.5, 2.9):
        t_conv = float(an.convergence_time(e0, v, eps, w))
        e = an.integrate_heading_error(e0, np.array([0.0, t_conv]), v, eps, w)[-1]
        assert an.lyapunov(e) == pytest.approx(0.01 * an.lyapunov(e0), rel=1e-6)
        # starts below e* = −π/2 go the long way round, to −2π
        assert e == pytest.approx(-2 * math.pi if e0 < -math.pi / 2 else 0.0, abs=0.3)


def test_convergence_time_mirror_symmetry():
    """The ODE is odd under (e, ω_fd) → (−e, −ω_fd): convergence times mirror."""
    e0 = np.linspace(-3.0, 3.0, 25)
    np.testing.assert_allclose(
        an.convergence_time(e0, 0.4, 0.2, 3.0), an.convergence_time(-e0, 0.4, 0.2, -3.0), rtol=1e-7
    )


def test_omega_zero():
    assert an.unstable_equilibrium(0.5, 0.1, 0.0) == -math.pi
    assert an.vdot_nonpositive_interval(0.5, 0.1, 0.0) == (-math.pi, math.pi)
    # ė = −(v/ε) sin e: from e0 the time to V = 1% V0 is explicit in tan(e/2) = tan(e0/2) exp(−a t)
    e0, a = 1.0, 5.0
    big_u = math.sqrt(0.01 * (1 - math.cos(e0)) / (2 - 0.01 * (1 - math.cos(e0))))
    assert float(an.convergence_time(e0, 0.5, 0.1, 0.0)) == pytest.approx(math.log(math.tan(e0 / 2) / big_u) / a)


def test_bad_parameters_are_rejected_by_name():
    with pytest.raises(ValueError, match="eps"):
        an.analyze_heading(0.5, -0.1, 5.0)
    with pytest.raises(ValueError, match="v_fd"):
        an.unstable_equilibrium(0.0, 0.1, 5.0)
    with pytest.raises(ValueError, match="omega_fd"):
        an.vdot_nonpositive_interval(0.5, 0.1, math.inf)


def test_result_to_dict_is_json():
    res = an.analyze_heading(0.5, 0.1, 5.0, n_e0=9)  # e0 grid hits e* = −π/2 exactly
    d = json.loads(json.dumps(res.to_dict(), allow_nan=False))
    assert d["unstable_equilibrium"] == pytest.approx(-math.pi / 2)
    assert d["vdot_nonpositive_interval"] == [pytest.approx(-math.pi / 2), math.pi]
    assert len(d["convergence_time_s"]) == 9
    pairs = {round(e, 12): t for e, t in d["convergence_time_s"]}
    assert pairs[round(-math.pi / 2, 12)] is None  # never converges from e*
    assert pairs[0.0] == 0.0
    assert d["convergence_time_closed_form_max_abs_diff_s"] < 1e-7


def test_heading_figure_structure():
    res = an.analyze_heading(0.5, 0.1, 5.0, n_e0=37)
    fig = heading_figure(res)
    ax_v, ax_vdot, ax_t = fig.axes  # V and V̇ on separate axes sharing e, then the convergence time
    assert "e" in ax_vdot.get_xlabel()
    assert ax_v.get_ylabel() == "V [-]"
    assert ax_vdot.get_ylabel() == "V̇ [1/s]"
    assert "e_0" in ax_t.get_xlabel()
    assert "V = 1 − cos e" in [line.get_label() for line in ax_v.get_lines()]
    assert "V̇" in [line.get_label() for line in ax_vdot.get_lines()]
    for ax in (ax_v, ax_vdot):
        shaded = [p for p in ax.patches if isinstance(p, Polygon | Rectangle)]
        assert len(shaded) == 1
        span = shaded[0]
        xs = span.get_xy()[:, 0] if isinstance(span, Polygon) else [span.get_x(), span.get_x() + span.get_width()]
        assert min(xs) == pytest.approx(-math.pi / 2)
        assert max(xs) == pytest.approx(math.pi)
    # the paper's case: its stated end −1.79 is marked, with V̇ > 0 there
    marks = [line for line in ax_vdot.get_lines() if line.get_gid() == "paper-point"]
    assert len(marks) == 1
    assert marks[0].get_xdata()[0] == -1.79
    assert marks[0].get_ydata()[0] > 1.0
    legend = [t.get_text() for t in ax_v.get_legend().get_texts()]
    assert "the paper's stated end −1.79" in legend
    assert ax_v.get_legend().get_bbox_to_anchor().y0 >= ax_v.get_window_extent().y1 - 1  # above the data
    curve = next(line for line in ax_t.get_lines() if line.get_label() == "t_conv")
    assert len(curve.get_xdata()) == 36  # the start at e* is left out
    other = heading_figure(an.analyze_heading(0.5, 0.1, 100.0, n_e0=37))
    assert not [line for line in other.axes[1].get_lines() if line.get_gid() == "paper-point"]  # not the paper's case


def test_tracking_figure_structure():
    run = an.simulate_tracking(
        [[-0.5, 0.5]], [0, 0, 0], 0.5, 0.25, [[-1.0, 0.0, 1.0]], limits_array(0.1, 1.5, 1.0, 4.0, 1), 2.0, 0.01
    )
    fig = tracking_figure(run)
    ax_xy, ax_e = fig.axes
    labels = {line.get_label() for line in ax_xy.get_lines()}
    assert {"leader", "desired point q_fd", "follower q_f"} <= labels
    assert ax_e.get_yscale() == "log"
    assert len(ax_e.get_lines()) == 3
