"""Heading-error analysis of Theorem II.3 (the paper's Fig. 2), and a closed-loop tracking simulation to check it.

Once ε-tracking holds (q_fε = q_fdε, Lemma II.2), the follower sits on the circle of radius ε about the
ε-point and only its heading error e = ψ_f − ψ_fd is free. Projecting q̇_fε = q̇_fdε on J h(ψ_f) gives

    ė = −(v_fd/ε) sin e − ω_fd (1 − cos e),

and V = 1 − cos e (eq. 11) has V̇ = sin e · ė, which is exactly the paper's eq. (12) (there
h_f^T J^T h_fd = −sin e and h_f^T h_fd = cos e). With a = v_fd/ε and u = tan(e/2) the ODE becomes the
logistic equation u̇ = −a u − ω_fd u², so:

* the equilibria are e = 0 (stable) and e* = −2 atan(v_fd/(ε ω_fd)) (unstable); both have rate a;
* V̇ = −4 sin²(e/2) cos(e/2) [a cos(e/2) + ω_fd sin(e/2)], so on (−π, π) V̇ ≤ 0 exactly where
  a + ω_fd tan(e/2) ≥ 0: e ∈ [e*, π) for ω_fd > 0, (−π, e*] for ω_fd < 0, everywhere for ω_fd = 0;
* u(t) = a u₀ / ((a + ω_fd u₀) e^{a t} − ω_fd u₀), which gives the convergence time in closed form
  (used here only to cross-check the integrated one).

For v_fd = 0.5, ε = 0.1, ω_fd = 5 this gives e* = −π/2 and [−π/2, π); the paper states [−1.79, π).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from formation_mpc.follower import EPS, follower_control
from formation_mpc.geometry import h, wrap_angle
from formation_mpc.leader import desired_motion_batch, leader_pose
from formation_mpc.unicycle import rhs, step_exact

#: Fraction of the initial V that counts as converged (the paper's "within 1%").
CONVERGED_FRACTION = 0.01

#: How the convergence times are computed (reported in the results).
CONVERGENCE_METHOD = (
    "scipy solve_ivp DOP853 (rtol 1e-10, atol 1e-12) on the heading-error ODE; first time V(e) = fraction * V(e_0),"
    " located by Brent's method on the dense output"
)


def _check_params(v_fd: float, eps: float, omega_fd: float) -> None:
    if not (math.isfinite(v_fd) and v_fd > 0.0):
        raise ValueError(f"v_fd must be a finite speed > 0 m/s, got {v_fd}")
    if not (math.isfinite(eps) and eps > 0.0):
        raise ValueError(f"eps must be a finite distance > 0 m, got {eps}")
    if not math.isfinite(omega_fd):
        raise ValueError(f"omega_fd must be a finite rate in rad/s, got {omega_fd}")


def heading_error_rate(e: ArrayLike, v_fd: float, eps: float, omega_fd: float) -> NDArray[np.float64]:
    """ė = −(v_fd/ε) sin e − ω_fd (1 − cos e) [rad/s], elementwise; e [rad], v_fd [m/s], ε [m], ω_fd [rad/s]."""
    e = np.asarray(e, dtype=float)
    return -(v_fd / eps) * np.sin(e) - omega_fd * (1.0 - np.cos(e))


def lyapunov(e: ArrayLike) -> NDArray[np.float64]:
    """V = 1 − cos e (eq. 11), elementwise."""
    return 1.0 - np.cos(np.asarray(e, dtype=float))


def lyapunov_rate(e: ArrayLike, v_fd: float, eps: float, omega_fd: float) -> NDArray[np.float64]:
    """V̇ = sin e · ė = −(v_fd/ε) sin² e − ω_fd sin e (1 − cos e) [1/s], elementwise."""
    e = np.asarray(e, dtype=float)
    return np.sin(e) * heading_error_rate(e, v_fd, eps, omega_fd)


def lyapunov_rate_eq12(psi_f: ArrayLike, psi_fd: ArrayLike, v_fd: float, eps: float, omega_fd: float):
    """The paper's eq. (12) in its vector form: −(v_fd/ε)(h_f^T J^T h_fd)² + (1 − h_f^T h_fd) ω_fd h_f^T J^T h_fd."""
    hf = h(psi_f)
    hd = h(psi_fd)
    # h_f^T J^T h_fd = (J h_f)^T h_fd with J h = [−sin, cos]
    cross = -hf[..., 1] * hd[..., 0] + hf[..., 0] * hd[..., 1]
    dot = np.sum(hf * hd, axis=-1)
    return -(v_fd / eps) * cross**2 + (1.0 - dot) * omega_fd * cross


def unstable_equilibrium(v_fd: float, eps: float, omega_fd: float) -> float:
    """e* = −2 atan(v_fd/(ε ω_fd)) [rad], in [−π, π].

    Negative for ω_fd > 0, positive for ω_fd < 0 (the formula is odd in ω_fd). For ω_fd = 0 the ODE is
    ė = −(v_fd/ε) sin e and the unstable equilibrium is e = π ≡ −π; −π is returned (the limit ω_fd → 0⁺).
    """
    _check_params(v_fd, eps, omega_fd)
    if omega_fd == 0.0:
        return -math.pi
    return -2.0 * math.atan(v_fd / (eps * omega_fd))


def vdot_nonpositive_interval(v_fd: float, eps: float, omega_fd: float) -> tuple[float, float]:
    """The interval [lo, hi] [rad] of e around 0 where V̇ ≤ 0, from the factorization of V̇ (module docstring).

    ω_fd > 0: [e*, π] — read as [e*, π), since e = π ≡ −π lies outside it on the other side;
    ω_fd < 0: [−π, e*] — read as (−π, e*]; ω_fd = 0: [−π, π] (V̇ = −(v_fd/ε) sin² e ≤ 0 everywhere).
    At e = ±π itself V̇ = 0 (V is at its maximum), so those endpoints satisfy V̇ ≤ 0 trivially.
    """
    e_star = unstable_equilibrium(v_fd, eps, omega_fd)
    if omega_fd > 0.0:
        return e_star, math.pi
    if omega_fd < 0.0:
        return -math.pi, e_star
    return -math.pi, math.pi


def vdot_nonpositive_interval_numeric(
    v_fd: float, eps: float, omega_fd: float, n_grid: int = 200_001
) -> tuple[float, float]:
    """The same interval found numerically: the run of grid points of [−π, π] around e = 0 with V̇ ≤ 0.

    Each end where V̇ changes sign is refined by Brent's method on V̇ between the two grid points;
    an end that reaches ±π is returned as ±π.
    """
    _check_params(v_fd, eps, omega_fd)
    e = np.linspace(-math.pi, math.pi, n_grid)
    vdot = lyapunov_rate(e, v_fd, eps, omega_fd)
    ok = vdot <= 0.0
    i0 = int(np.argmin(np.abs(e)))

    def f(x: float) -> float:
        return float(lyapunov_rate(x, v_fd, eps, omega_fd))

    hi_i = i0
    while hi_i + 1 < n_grid and ok[hi_i + 1]:
        hi_i += 1
    hi = math.pi if hi_i == n_grid - 1 else brentq(f, e[hi_i], e[hi_i + 1], xtol=1e-14, rtol=1e-15)
    lo_i = i0
    while lo_i - 1 >= 0 and ok[lo_i - 1]:
        lo_i -= 1
    lo = -math.pi if lo_i == 0 else brentq(f, e[lo_i - 1], e[lo_i], xtol=1e-14, rtol=1e-15)
    return float(lo), float(hi)


def integrate_heading_error(
    e0: float, t_eval: ArrayLike, v_fd: float, eps: float, omega_fd: float
) -> NDArray[np.float64]:
    """e(t) [rad], unwrapped (it may pass ±π), at the times t_eval (K,) [s] from e(0) = e0; DOP853, rtol 1e-10."""
    _check_params(v_fd, eps, omega_fd)
    t_eval = np.asarray(t_eval, dtype=float)
    sol = solve_ivp(
        lambda _t, y: heading_error_rate(y, v_fd, eps, omega_fd),
        (0.0, float(t_eval[-1])),
        [float(e0)],
        method="DOP853",
        t_eval=t_eval,
        rtol=1e-10,
        atol=1e-12,
    )
    return sol.y[0]


def _at_equilibrium(e: NDArray[np.float64], v_fd: float, eps: float, omega_fd: float) -> NDArray[np.bool_]:
    """Starts where ė vanishes to float resolution (e* itself, or ±π when ω_fd = 0), elementwise."""
    return np.abs(heading_error_rate(e, v_fd, eps, omega_fd)) <= 1e-12 * (v_fd / eps + abs(omega_fd))


def convergence_time(
    e0: ArrayLike,
    v_fd: float,
    eps: float,
    omega_fd: float,
    fraction: float = CONVERGED_FRACTION,
    t_max: float | None = None,
) -> NDArray[np.float64]:
    """Time [s] until V(e(t)) ≤ fraction · V(e0), integrating the heading-error ODE; shape of e0.

    Method: `CONVERGENCE_METHOD` — all starts are integrated together as one vector ODE (the error control
    is per component), and each start's crossing is located by Brent's method on the dense output inside
    the step where it happens. e0 = 0 gives 0; a start that has not converged by t_max (default 400 ε/v_fd,
    far beyond the escape from the unstable equilibrium at float resolution) gives inf. Starts on the far
    side of e* pass through ±π first and end near e0 ∓ 2π; V is 2π-periodic, so the criterion is unchanged
    (V rises, then falls: the first crossing is the last).
    """
    _check_params(v_fd, eps, omega_fd)
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    t_max = 400.0 * eps / v_fd if t_max is None else float(t_max)
    e0 = np.asarray(e0, dtype=float)
    flat = e0.reshape(-1)
    target = fraction * lyapunov(flat)
    out = np.where(target == 0.0, 0.0, math.inf)
    todo = np.flatnonzero((target > 0.0) & ~_at_equilibrium(flat, v_fd, eps, omega_fd))
    if todo.size == 0:
        return out.reshape(e0.shape)
    sol = solve_ivp(
        lambda _t, y: heading_error_rate(y, v_fd, eps, omega_fd),
        (0.0, t_max),
        flat[todo],
        method="DOP853",
        dense_output=True,
        rtol=1e-10,
        atol=1e-12,
    )
    gap = lyapunov(sol.y) - target[todo, None]  # (n_todo, n_steps): > 0 until converged
    for row, i in enumerate(todo.tolist()):
        below = np.flatnonzero(gap[row] <= 0.0)
        if below.size == 0:
            continue
        j = int(below[0])

        def g(t: float, row: int = row, i: int = i) -> float:
            return float(lyapunov(sol.sol(t)[row])) - float(target[i])

        out[i] = brentq(g, sol.t[j - 1], sol.t[j], xtol=1e-13, rtol=1e-14)
    return out.reshape(e0.shape)


def convergence_time_closed_form(
    e0: ArrayLike, v_fd: float, eps: float, omega_fd: float, fraction: float = CONVERGED_FRACTION
) -> NDArray[np.float64]:
    """The same convergence time [s] from the logistic solution for u = tan(e/2) (module docstring).

    With a = v_fd/ε, U² = r V₀/(2 − r V₀) the converged level of u² (r = fraction), A = a + ω_fd u₀ and
    B = ω_fd u₀: t = ln((B + sign(A) a|u₀|/U) / A) / a. e0 = ±π (u₀ = ±∞) is taken as the limit; e0 = e*
    (A = 0), or any start `convergence_time` treats as an equilibrium, gives inf.
    """
    _check_params(v_fd, eps, omega_fd)
    a = v_fd / eps
    e0 = np.asarray(e0, dtype=float)
    out = np.empty(e0.shape)
    for idx, e_start in np.ndenumerate(e0):
        v0 = 1.0 - math.cos(e_start)
        if v0 == 0.0:
            out[idx] = 0.0
            continue
        if _at_equilibrium(np.asarray(e_start), v_fd, eps, omega_fd):
            out[idx] = math.inf
            continue
        big_u = math.sqrt(fraction * v0 / (2.0 - fraction * v0))
        if abs(abs(e_start) - math.pi) < 1e-15:
            # u₀ → ±∞: divide numerator and denominator by u₀ (sign(A) = sign(ω_fd u₀) → sign(ω_fd) sign(u₀))
            if omega_fd == 0.0:
                out[idx] = math.inf
                continue
            u_sign = 1.0 if e_start > 0 else -1.0
            s_a = math.copysign(1.0, omega_fd * u_sign)
            ratio = (omega_fd + s_a * a * u_sign / big_u) / omega_fd
        else:
            u0 = math.tan(e_start / 2.0)
            big_a = a + omega_fd * u0
            if big_a == 0.0:
                out[idx] = math.inf
                continue
            ratio = (omega_fd * u0 + math.copysign(1.0, big_a) * a * abs(u0) / big_u) / big_a
        out[idx] = math.log(ratio) / a
    return out


@dataclass(frozen=True)
class HeadingAnalysis:
    """Result of `analyze_heading`: Theorem II.3's heading-error picture for one (v_fd, ε, ω_fd)."""

    v_fd: float  #: desired speed [m/s]
    eps: float  #: ε-point distance [m]
    omega_fd: float  #: desired turn rate [rad/s]
    unstable_equilibrium: float  #: e* [rad]
    rate: float  #: v_fd/ε [1/s], the linear rate at both equilibria (stable at 0, unstable at e*)
    vdot_nonpositive_interval: tuple[float, float]  #: [lo, hi] [rad], analytic
    vdot_nonpositive_interval_numeric: tuple[float, float]  #: [lo, hi] [rad], from a grid of V̇
    e0: NDArray[np.float64]  #: initial heading errors (n,) [rad], on [−π, π]
    convergence_time_s: NDArray[np.float64]  #: (n,) [s], integrated; inf if not converged by t_max
    convergence_time_closed_form_s: NDArray[np.float64]  #: (n,) [s], closed form (cross-check)
    fraction: float = CONVERGED_FRACTION

    @property
    def interval_note(self) -> str:
        """How to read the [lo, hi] pair at its ends."""
        if self.omega_fd > 0:
            return "half-open [lo, hi): V̇ ≤ 0 for e in [e*, π); e = π ≡ −π is where V is largest (V̇ = 0)"
        if self.omega_fd < 0:
            return "half-open (lo, hi]: V̇ ≤ 0 for e in (−π, e*]; e = −π ≡ π is where V is largest (V̇ = 0)"
        return "closed [−π, π]: V̇ = −(v_fd/ε) sin² e ≤ 0 everywhere"

    @property
    def closed_form_max_abs_diff(self) -> float:
        """Largest |integrated − closed-form| convergence time [s] over the starts (both inf counts as equal)."""
        t_num, t_cf = self.convergence_time_s, self.convergence_time_closed_form_s
        same_inf = np.isinf(t_num) & np.isinf(t_cf)
        with np.errstate(invalid="ignore"):  # inf − inf where both are inf: masked below
            diff = np.where(same_inf, 0.0, np.abs(t_num - t_cf))
        return float(np.max(diff)) if diff.size else 0.0

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serializable dict; non-converged times (inf) become null."""

        def t_or_none(t: float) -> float | None:
            return float(t) if math.isfinite(t) else None

        return {
            "v_fd": self.v_fd,
            "eps": self.eps,
            "omega_fd": self.omega_fd,
            "unstable_equilibrium": self.unstable_equilibrium,
            "stable_equilibrium": 0.0,
            "rate_per_s": self.rate,
            "vdot_nonpositive_interval": list(self.vdot_nonpositive_interval),
            "vdot_nonpositive_interval_numeric": list(self.vdot_nonpositive_interval_numeric),
            "interval_note": self.interval_note,
            "convergence_fraction": self.fraction,
            "convergence_method": CONVERGENCE_METHOD,
            "convergence_time_s": [
                [float(e), t_or_none(t)] for e, t in zip(self.e0, self.convergence_time_s, strict=True)
            ],
            "convergence_time_closed_form_max_abs_diff_s": self.closed_form_max_abs_diff,
        }


def analyze_heading(
    v_fd: float, eps: float, omega_fd: float, n_e0: int = 361, fraction: float = CONVERGED_FRACTION
) -> HeadingAnalysis:
    """The heading analysis of Theorem II.3 / Fig. 2 for one (v_fd [m/s], ε [m], ω_fd [rad/s]).

    n_e0 initial errors evenly on [−π, π] (both ends included; they are the same angle and give the same time).
    """
    _check_params(v_fd, eps, omega_fd)
    if int(n_e0) != n_e0 or n_e0 < 2:
        raise ValueError(f"n_e0 must be an integer ≥ 2, got {n_e0}")
    e0 = np.linspace(-math.pi, math.pi, int(n_e0))
    return HeadingAnalysis(
        v_fd=float(v_fd),
        eps=float(eps),
        omega_fd=float(omega_fd),
        unstable_equilibrium=unstable_equilibrium(v_fd, eps, omega_fd),
        rate=v_fd / eps,
        vdot_nonpositive_interval=vdot_nonpositive_interval(v_fd, eps, omega_fd),
        vdot_nonpositive_interval_numeric=vdot_nonpositive_interval_numeric(v_fd, eps, omega_fd),
        e0=e0,
        convergence_time_s=convergence_time(e0, v_fd, eps, omega_fd, fraction),
        convergence_time_closed_form_s=convergence_time_closed_form(e0, v_fd, eps, omega_fd, fraction),
        fraction=fraction,
    )


# --- one-step integrators of a stated order -------------------------------------------------------------

State = NDArray[np.float64]


def euler_step(f: Callable[[float, State], State], t: float, x: State, dt: float) -> State:
    """x(t + dt) by the explicit Euler method (order 1) for ẋ = f(t, x)."""
    return x + dt * f(t, x)


def rk4_step(f: Callable[[float, State], State], t: float, x: State, dt: float) -> State:
    """x(t + dt) by the classical Runge–Kutta method (order 4) for ẋ = f(t, x)."""
    k1 = f(t, x)
    k2 = f(t + 0.5 * dt, x + 0.5 * dt * k1)
    k3 = f(t + 0.5 * dt, x + 0.5 * dt * k2)
    k4 = f(t + dt, x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


# --- the follower closed loop of Sec. II, N agents at once ---------------------------------------------


@dataclass(frozen=True)
class Tracking:
    """A closed-loop run of N followers behind one leader arc; K + 1 logged times."""

    t: NDArray[np.float64]  #: (K+1,) [s]
    poses: NDArray[np.float64]  #: (K+1, N, 3) followers [m, m, rad], heading not wrapped
    leader: NDArray[np.float64]  #: (K+1, 3) leader pose [m, m, rad]
    q_fd: NDArray[np.float64]  #: (K+1, N, 2) desired points [m]
    h_fd: NDArray[np.float64]  #: (K+1, N, 2) desired headings (unit)
    v_fd: NDArray[np.float64]  #: (K+1, N) desired speeds [m/s]
    inputs: NDArray[np.float64]  #: (K+1, N, 2) [v m/s, ω rad/s] at each logged state
    eps: NDArray[np.float64]  #: (N,) ε [m]

    @property
    def position_error(self) -> NDArray[np.float64]:
        """q_f − q_fd, (K+1, N, 2) [m]."""
        return self.poses[..., :2] - self.q_fd

    @property
    def eps_point_error(self) -> NDArray[np.float64]:
        """q_fdε − q_fε, (K+1, N, 2) [m] (the error of Lemma II.2)."""
        return (self.q_fd + self.eps[:, None] * self.h_fd) - (
            self.poses[..., :2] + self.eps[:, None] * h(self.poses[..., 2])
        )

    @property
    def heading_error(self) -> NDArray[np.float64]:
        """e = ψ_f − ψ_fd, (K+1, N) [rad], unwrapped in time and starting in [−π, π)."""
        psi_fd = np.unwrap(np.arctan2(self.h_fd[..., 1], self.h_fd[..., 0]), axis=0)
        e = self.poses[..., 2] - psi_fd
        return e - (e[0] - wrap_angle(e[0]))


@contextmanager
def _serial_kernels(n_agents: int) -> Iterator[None]:
    """Run numba's parallel kernels on one thread while a Python time loop calls them for a few agents.

    Fanning a handful of agents out to threads costs more than it saves, and on a loaded machine the
    OpenMP layer's spinning makes each call milliseconds instead of ~0.1 ms.
    """
    if n_agents >= 64:
        yield
        return
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(before)


def simulate_tracking(
    tau: ArrayLike,
    leader0: ArrayLike,
    v_l: float,
    omega_l: float,
    poses0: ArrayLike,
    limits: ArrayLike,
    t_end: float,
    dt: float,
    Psi: float = 0.0,
    gamma: float = 1.0,
    method: str = "exact",
    obstacles: ArrayLike | None = None,
) -> Tracking:
    """Followers (N) tracking their desired points behind a leader on the arc (v_l, ω_l) from leader0.

    tau (N, 2) [m]; leader0 (3,) [m, m, rad]; poses0 (N, 3); limits (N, 6) or (N, 4) rows [ε, k_track, v_max, ω_max,
    ...] (see `follower.limits_array`). The leader pose is the closed-form arc at every time. method:
    "exact" — the sampled-data plant: input held for dt, unicycle moved exactly (`unicycle.step_exact`);
    "rk4" / "euler" — the continuous closed loop (input re-evaluated at every stage) integrated at order 4 / 1.
    """
    if method not in ("exact", "rk4", "euler"):
        raise ValueError(f"method must be 'exact', 'rk4' or 'euler', got {method!r}")
    if not (dt > 0.0 and t_end >= 0.0):
        raise ValueError(f"need dt > 0 and t_end ≥ 0, got dt={dt}, t_end={t_end}")
    tau = np.atleast_2d(np.asarray(tau, dtype=float))
    leader0 = np.asarray(leader0, dtype=float)
    limits = np.atleast_2d(np.asarray(limits, dtype=float))
    x = np.array(np.atleast_2d(np.asarray(poses0, dtype=float)))
    n_steps = round(t_end / dt)

    def desired(t: float) -> tuple[NDArray[np.float64], ...]:
        lead = leader_pose(leader0[:2], leader0[2], v_l, omega_l, t)
        q_fd, h_fd, v_fd = desired_motion_batch(tau, lead[:2], lead[2], Psi, gamma, v_l, omega_l)
        return lead, q_fd, h_fd, v_fd

    def control(t: float, poses: NDArray[np.float64]) -> NDArray[np.float64]:
        _, q_fd, h_fd, v_fd = desired(t)
        return follower_control(poses, q_fd, h_fd, v_fd, np.full(len(tau), omega_l), limits, obstacles)

    def f(t: float, poses: NDArray[np.float64]) -> NDArray[np.float64]:
        u = control(t, poses)
        return rhs(poses, u[:, 0], u[:, 1])

    t = np.arange(n_steps + 1, dtype=float) * dt
    log_x, log_lead, log_q, log_h, log_v, log_u = [], [], [], [], [], []
    with _serial_kernels(len(tau)):
        for k in range(n_steps + 1):
            lead, q_fd, h_fd, v_fd = desired(t[k])
            u = follower_control(x, q_fd, h_fd, v_fd, np.full(len(tau), omega_l), limits, obstacles)
            log_x.append(x.copy())
            log_lead.append(lead)
            log_q.append(q_fd)
            log_h.append(h_fd)
            log_v.append(v_fd)
            log_u.append(u)
            if k == n_steps:
                break
            if method == "exact":
                x = step_exact(x, u[:, 0], u[:, 1], dt)
            elif method == "rk4":
                x = rk4_step(f, t[k], x, dt)
            else:
                x = euler_step(f, t[k], x, dt)
    return Tracking(
        t=t,
        poses=np.array(log_x),
        leader=np.array(log_lead),
        q_fd=np.array(log_q),
        h_fd=np.array(log_h),
        v_fd=np.array(log_v),
        inputs=np.array(log_u),
        eps=np.broadcast_to(limits, (len(tau), limits.shape[-1]))[:, EPS].copy(),
    )


def eps_tracked_pose(q_fd: ArrayLike, h_fd: ArrayLike, e0: ArrayLike, eps: ArrayLike) -> NDArray[np.float64]:
    """Poses (N, 3) with heading error e0 (N,) [rad] whose ε-point is exactly on the desired ε-point.

    q_f = q_fd + ε h(ψ_fd) − ε h(ψ_fd + e0): the start of Theorem II.3 once ε-tracking holds.
    """
    q_fd = np.asarray(q_fd, dtype=float)
    h_fd = np.asarray(h_fd, dtype=float)
    eps = np.asarray(eps, dtype=float)
    psi = np.arctan2(h_fd[..., 1], h_fd[..., 0]) + np.asarray(e0, dtype=float)
    q = q_fd + eps[..., None] * (h_fd - h(psi))
    return np.concatenate([q, psi[..., None]], axis=-1)


__all__ = [
    "CONVERGED_FRACTION",
    "CONVERGENCE_METHOD",
    "HeadingAnalysis",
    "Tracking",
    "analyze_heading",
    "convergence_time",
    "convergence_time_closed_form",
    "eps_tracked_pose",
    "euler_step",
    "heading_error_rate",
    "integrate_heading_error",
    "lyapunov",
    "lyapunov_rate",
    "lyapunov_rate_eq12",
    "rk4_step",
    "simulate_tracking",
    "unstable_equilibrium",
    "vdot_nonpositive_interval",
    "vdot_nonpositive_interval_numeric",
]
