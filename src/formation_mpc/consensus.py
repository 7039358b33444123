"""PI distributed optimization of θ and consensus on the leader's start pose (docs/math.md §4).

Team problem: minimize Σ_i J_i(θ), each agent i holding its own copy θ^i. One communication round of
length α, for agent i with the neighbours N_i it heard this round:

    θ^i ← Π_bounds( θ^i − α [k_G g^i + k_P Σ_{j∈N_i} (θ^i − θ^j) + k_I z^i] ),   z^i ← z^i + α Σ_{j∈N_i} (θ^i − θ^j)

g^i the agent's bounded gradient (`rollout.bound_gradient`), Π_bounds the box projection, applied to the
free components only. The integral z^i is *stored at the node* (not per edge): on an undirected graph
Σ_i z^i ≡ 0 whatever the links did, so every agreed fixed point satisfies Σ_i ∇J_i(θ*) = 0 — the team
optimum. A joining agent starts with z = 0.

Leader pose consensus (paper Algorithm 1, step 3b): local averaging with weight c/(1 + deg_i),
wrap-safe for the heading through sin of differences:

    q^i ← q^i + c/(1+|N_i|) Σ_j (q^j − q^i),   ψ^i ← ψ^i + c/(1+|N_i|) Σ_j sin(ψ^j − ψ^i)

With c = 1 it is the average of the agent and its neighbours; it reaches agreement (not the average),
which is all Algorithm 1 needs. The same averaging serves the optional agreement rounds on θ.

The tracking step rule (an addition to the paper) mixes θ with Metropolis weights (`metropolis_batch`) and
pushes each agent's team-gradient and curvature estimates by push-sum with running sums (`push_sent`,
`push_sum_batch`), which keeps their team sums whichever messages are lost; the step is a damped Newton step
on their ratios (`tracking_direction`, `overshoot_scale`).

Each update is written once, batched over the agents of a team with padded neighbour arrays (nbr (N, K),
padded −1, in ascending id order; heard (N, K) the messages that arrived). A robot alone runs the same
function on its local team (itself and the neighbours it heard, `mpc.AgentMPC`), so the per-robot runtime
and the simulator share one definition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc.graph import laplacian_apply_masked
from formation_mpc.jit import kernel, njit

STEP_RULES = ("tracking", "jacobi", "fixed")


@dataclass(frozen=True)
class PIGains:
    """Gains of the PI optimizer and how a round steps θ.

    k_G on the gradient, k_P and k_I on the disagreement (the paper's gains); step_rule "tracking" (a damped
    Newton step on the team's tracked gradient and curvature, `tracking_direction`: β = `tracking_damping`, at
    least `curvature_floor` of curvature, at most `step_max` (4,) per component and round, scaled down by
    `overshoot_shrink` after an overshoot, `overshoot_scale`; the PI gains do not enter), "jacobi" (steps from
    each agent's curvature and degree, `jacobi_steps`, with `damping` β) or "fixed" (one step α = `step` [s]
    for θ and z, the plain Euler discretization). No defaults here: the scenario schema (`scenario.Optimizer`)
    holds the one set.
    """

    k_G: float
    k_P: float
    k_I: float
    step: float
    step_rule: str
    damping: float
    tracking_damping: float
    curvature_floor: float
    step_max: tuple[float, float, float, float]
    overshoot_shrink: float

    def __post_init__(self) -> None:
        if self.step_rule not in STEP_RULES:
            raise ValueError(f"step_rule {self.step_rule!r} is unknown; use one of {', '.join(STEP_RULES)}")

    @property
    def integral_step(self) -> float:
        """The step of z: α under "fixed"; under "jacobi" 0.3 k_P / (β k_I) (= 1.0 for the paper's gains), which
        keeps the loop gain of the integral, about 2 β k_I α_z / k_P, at 0.6. Measured: 3.0 diverged on frozen
        cycles, 0.42 settled fewer closed-loop cycles within 1 % of the optimum (38 % against 76 % on paper-line);
        some cycles (paper-gt's 67th) circle without settling at either."""
        if self.step_rule == "fixed" or self.k_I == 0.0:
            return self.step
        return 0.3 * self.k_P / (self.damping * self.k_I)


def jacobi_steps(curvature: NDArray[np.float64], deg: ArrayLike, gains: PIGains) -> NDArray[np.float64]:
    """Per-agent, per-component θ steps (N, 4) [s]: β / (k_G c_i,c + k_P max(deg_i, 1)).

    curvature: (N, 4) each agent's own |∂²J_i/∂θ_c²| (`RolloutProblem.curvature`); deg: (N,) its degree.
    This is a Jacobi (diagonal) preconditioner of the PI round: the denominator is the diagonal of agent i's
    row of the linearized PI dynamics, its own curvature plus k_P times its Laplacian diagonal, so stiff
    components (ω_l's curvature is 10–100 times Ψ's) take small steps and flat ones large, each stable.
    A positive per-agent step leaves the fixed point where it is: there the bracket k_G ∇J_i + k_P (Lθ)_i +
    k_I z_i is zero (or in the box's normal cone) whatever multiplies it, and z, stepped by the common
    `integral_step`, still sums to zero — so Σ_i ∇J_i(θ*) = 0.
    """
    d = np.maximum(np.asarray(deg, dtype=float), 1.0)
    return gains.damping / (gains.k_G * curvature + gains.k_P * d[:, None])


#: The most a round's secant may raise an agent's curvature estimate (`secant_curvature`), a factor.
SECANT_GROWTH_MAX = 100.0


#: A step counts in `secant_curvature` only if its length (in the estimate's metric) is at least this fraction of
#: the agent's longest step of the cycle.
SECANT_MIN_STEP = 0.1


def secant_curvature(
    curvature: NDArray[np.float64],
    d_theta: NDArray[np.float64],
    d_grad: NDArray[np.float64],
    longest: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Each agent's curvature estimate (N, 4) after its last step: scaled by the curvature met along the step.

    curvature: (N, 4) the estimate C_i (diagonal, ≥ 0) that sized the steps; d_theta, d_grad: (N, 4) the change of
    the agent's own θ^i and of its own gradient ∇J_i between its last two PI rounds (zero in fixed components).
    The ratio κ_i = Δθᵀ Δg / Δθᵀ C_i Δθ is the curvature of J_i along the step relative to the estimate; where
    κ_i > 1 the whole row is multiplied by min(κ_i, `SECANT_GROWTH_MAX`), where κ_i ≤ 1 it is kept. The estimate
    of a cycle only grows, so its steps only shrink: the warm start's forward difference misses a proximity term
    that switches on during the rounds (measured: 20 → 376 in ω_l for one robot passing an obstacle), and the
    steps it sized then overshoot and circle. Along the step, not per component, so that a component that barely
    moved is not blamed for a gradient change the others caused. Needs nothing but the agent's own values.

    longest: (N,) the largest Δθᵀ C Δθ of the agent's steps this cycle (this one included), or None. A step
    shorter than `SECANT_MIN_STEP` of that length is not measured: ∇J_i also moves with the leader estimate,
    which the consensus changes between rounds, and along a short step that change, not the curvature, makes
    the ratio (measured: with such steps counted a graph range of 1.8 m gave 0.86 m of max formation error on
    paper-line against 0.046 m, and 20 % one-sided message loss 2.0 m against 0.76 m; frozen cycles settle as
    before).
    """
    den = (d_theta * curvature * d_theta).sum(axis=1)
    num = (d_theta * d_grad).sum(axis=1)
    ok = den > 0.0
    if longest is not None:
        ok &= den >= SECANT_MIN_STEP**2 * longest
    kappa = np.divide(num, den, out=np.zeros_like(num), where=ok)
    return curvature * np.clip(kappa, 1.0, SECANT_GROWTH_MAX)[:, None]


def pi_step_batch(
    theta: NDArray[np.float64],
    z: NDArray[np.float64],
    grad: NDArray[np.float64],
    nbr: NDArray[np.int64],
    deg: NDArray[np.int64],
    heard: NDArray[np.bool_],
    gains: PIGains,
    free: ArrayLike,
    bounds: ArrayLike,
    theta_step: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One PI round for N agents: (θ, z) (N, 4) after hearing; theta, z, grad (N, 4) (grad bounded); nbr (N, K)
    padded −1, deg (N,), heard (N, K) bool; free (4,) bool.

    bounds: (4, 2) shared, or (N, 4, 2) per agent (a cycle's trust region around its executed θ̄);
    theta_step: (N, 4) per-agent θ steps, or None for the fixed step α.
    """
    dis = laplacian_apply_masked(nbr, deg, heard, np.ascontiguousarray(theta))
    return _pi_update(theta, z, grad, dis, gains, free, bounds, theta_step)


def _pi_update(theta, z, grad, dis, gains: PIGains, free, bounds, theta_step=None):
    free = np.asarray(free, dtype=bool)
    bounds = np.asarray(bounds, dtype=float)  # (4, 2), or per agent (N, 4, 2)
    if theta_step is None and gains.step_rule != "fixed":
        raise ValueError(f"step_rule {gains.step_rule!r} needs per-agent steps (theta_step, see jacobi_steps)")
    a = gains.step if theta_step is None else np.asarray(theta_step, dtype=float)
    new = theta - a * (gains.k_G * grad + gains.k_P * dis + gains.k_I * z)
    new = np.where(free, np.clip(new, bounds[..., 0], bounds[..., 1]), theta)
    z_new = np.where(free, z + gains.integral_step * dis, z)
    return new, z_new


def metropolis_batch(
    values: NDArray[np.float64], nbr: NDArray[np.int64], heard: NDArray[np.bool_], deg: NDArray[np.int64]
) -> NDArray[np.float64]:
    """One Metropolis averaging round (N, d) of values (N, d): v_i + Σ_j w_ij (v_j − v_i) over the neighbours
    heard, w_ij = 1 / (1 + max(deg_i, deg_j)) with deg (N,) the agents' degrees this cycle.

    The weights are symmetric, so over a round in which every link is heard both ways (or lost both ways) the
    sum Σ_i v_i is unchanged (the tracking rule mixes θ with it; its sums go by `push_sum_batch`, which keeps
    them whichever messages are lost). nbr (N, K) padded −1, in ascending id order (a local team sums alike).
    """
    out = np.empty_like(values)
    _metropolis_kernel(np.ascontiguousarray(values), nbr, heard, np.asarray(deg, dtype=np.int64), out)
    return out


@kernel
def _metropolis_kernel(values, nbr, heard, deg, out):
    n, dim = values.shape
    for i in range(n):
        for c in range(dim):
            out[i, c] = values[i, c]
        for k in range(nbr.shape[1]):
            if heard[i, k]:
                j = nbr[i, k]
                w = 1.0 / (1.0 + max(deg[i], deg[j]))
                for c in range(dim):
                    out[i, c] += w * (values[j, c] - values[i, c])


def push_sent(mass: NDArray[np.float64], sent: NDArray[np.float64], deg: NDArray[np.int64]) -> NDArray[np.float64]:
    """Each agent's running sum (N, d) of the shares of its mass (N, d) it has sent this cycle, after this round's:
    σ_i + m_i / (1 + d_i), with d (N,) its degree this cycle (every neighbour gets one share, it keeps one)."""
    return sent + mass / (1.0 + np.asarray(deg, dtype=float))[:, None]


def push_reclaim(mass: NDArray[np.float64], sent: NDArray[np.float64], count: ArrayLike) -> NDArray[np.float64]:
    """Each agent's mass (N, d) after taking back the shares it allotted to `count` (N,) neighbours that never
    took any: m_i + count_i σ_i, with σ_i (N, d) its running sum of `push_sent` so far. Every neighbour is
    allotted the whole running sum over a cycle (it takes σ_i − ρ whenever it hears i), so one that did not
    count i took none of σ_i, and taking it back keeps the team's mass exactly; i's degree then drops by
    count_i, so that its later shares go to the others (docs/math.md §4)."""
    return mass + np.asarray(count, dtype=float).reshape(-1, 1) * sent


def push_sum_batch(
    mass: NDArray[np.float64],
    sent: NDArray[np.float64],
    received: NDArray[np.float64],
    nbr: NDArray[np.int64],
    heard: NDArray[np.bool_],
    deg: NDArray[np.int64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One push-sum round by running sums: (mass (N, d) after it, what each agent has received (N, K, d)).

    mass: each agent's m_i (N, d); sent: σ_j (N, d) after this round's share (`push_sent`); received: ρ_ik
    (N, K, d), the σ last heard from the neighbour in slot k (zeros at the start of a cycle); nbr (N, K) padded
    −1, in ascending id order (a local team sums alike); heard (N, K); deg (N,) the degrees this cycle. Agent i
    keeps m_i / (1 + d_i) and adds Σ_k (σ_nbr[i,k] − ρ_ik) over the slots heard. A share sent in a round whose
    message was lost is in σ of the sender's next message that arrives, so Σ_i m_i plus the shares not yet
    heard stays what it was, whichever messages are lost, in either direction (running sums: the sum is kept
    exactly without acknowledgements; sender-only weights make the matrix column-stochastic, so the ratio of
    two masses pushed alike estimates the ratio of their team sums). It needs deg_i to count exactly the
    agents that take i's shares (a symmetric graph).
    """
    out = np.empty_like(mass)
    rec = received.copy()
    _push_sum_kernel(np.ascontiguousarray(mass), np.ascontiguousarray(sent), rec, nbr, heard,
                     np.asarray(deg, dtype=np.int64), out)  # fmt: skip
    return out, rec


@kernel
def _push_sum_kernel(mass, sent, rec, nbr, heard, deg, out):
    n, dim = mass.shape
    for i in range(n):
        share = 1.0 + deg[i]
        for c in range(dim):
            out[i, c] = mass[i, c] / share
        for k in range(nbr.shape[1]):
            if heard[i, k]:
                j = nbr[i, k]
                for c in range(dim):
                    out[i, c] += sent[j, c] - rec[i, k, c]
                    rec[i, k, c] = sent[j, c]


def psd_part(hess: NDArray[np.float64], free: ArrayLike) -> NDArray[np.float64]:
    """Each agent's Hessian (N, 4, 4) with its negative eigenvalues over the free components set to zero.

    What a robot contributes to the team's tracked curvature: one robot's cost is often concave along θ (a
    robot at the end of a line gains from the rotation its neighbours pay for) while the team's is not; its
    negative curvature, and the large ones a hinge's kink gives a forward difference, made the tracked Newton
    step of a few cycles leave the team optimum's basin. The positive part overstates the team's curvature,
    which only shortens steps.
    """
    f = np.flatnonzero(np.asarray(free, dtype=bool))
    sub = hess[:, f][:, :, f]
    w, v = np.linalg.eigh(sub)
    out = np.zeros_like(hess)
    out[np.ix_(np.arange(hess.shape[0]), f, f)] = np.einsum("nij,nj,nkj->nik", v, np.maximum(w, 0.0), v)
    # exactly symmetric (the product's two triangles round differently): a robot sends the upper triangle only
    return 0.5 * (out + out.transpose(0, 2, 1))


def upper_triangle(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """The 10 entries q00 q01 q02 q03 q11 ... q33 (row-major) of symmetric 4 × 4 matrices (..., 4, 4)."""
    return q[..., _TRIU[0], _TRIU[1]]


def from_upper_triangle(u: ArrayLike) -> NDArray[np.float64]:
    """The symmetric 4 × 4 matrices (..., 4, 4) of `upper_triangle`'s entries (..., 10)."""
    u = np.asarray(u, dtype=float)
    q = np.zeros((*u.shape[:-1], 4, 4))
    q[..., _TRIU[0], _TRIU[1]] = u
    q[..., _TRIU[1], _TRIU[0]] = u
    return q


_TRIU = np.triu_indices(4)


#: an overshoot: the slope of the tracked team gradient along the last step turned positive by at least this
#: fraction of its magnitude before the step
OVERSHOOT_REVERSAL = 0.5
#: the step scale's growth back toward 1 in a round without an overshoot
OVERSHOOT_REGROW = 2.0
#: the step scale's floor: from it, ten rounds without an overshoot grow it back to 1
OVERSHOOT_FLOOR = OVERSHOOT_REGROW**-10


def overshoot_scale(
    scale: NDArray[np.float64],
    grad: NDArray[np.float64],
    last_step: NDArray[np.float64],
    last_slope: NDArray[np.float64],
    shrink: float,
) -> NDArray[np.float64]:
    """Each agent's tracking step scale (N,) for this round, from its last scale (N,).

    grad (N, 4): the tracked team gradient now (mixed); last_step (N, 4): the agent's last step s (its θ^i after
    it minus before, mixing excluded); last_slope (N,): the slope along s before it, the tracked gradient then
    times s (negative: s descends). A damped Newton step stops short of the minimum along its direction, so the
    slope after it is still negative. Where it is positive by at least `OVERSHOOT_REVERSAL` of the slope before,
    the step crossed a bend its curvature did not show, and the scale is multiplied by shrink (in (0, 1]; 1: no
    safeguard), not below `OVERSHOOT_FLOOR`; else it grows by `OVERSHOOT_REGROW`, at most to 1. A robot's J_i can
    bend sharply between two evaluations where its Hessian at either end is small (the avoidance field switching
    sides as its predicted path crosses an obstacle's axis: measured ∇J_i jumping from −153 to +347 in ω_l over
    0.006 rad/s), and without the scale the tracked Newton step jumped back and forth across the bend for the
    whole cycle, the team's cost unchanged. Needs nothing but the agent's own values.
    """
    over = (grad * last_step).sum(axis=1) > OVERSHOOT_REVERSAL * np.abs(last_slope)
    return np.where(over, np.maximum(scale * shrink, OVERSHOOT_FLOOR), np.minimum(scale * OVERSHOOT_REGROW, 1.0))


def tracking_direction(
    curvature: NDArray[np.float64],
    grad: NDArray[np.float64],
    theta: NDArray[np.float64],
    bounds: NDArray[np.float64],
    free: ArrayLike,
    floor: float,
    step_max: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Each agent's Newton direction (N, 4) from its tracked team curvature (N, 4, 4) and gradient (N, 4).

    d_i = −Q_i⁺ y_i over the free components that are not held by the box (θ at a bound with y pushing out),
    Q_i⁺ the inverse with every eigenvalue λ replaced by max(|λ|, floor) (a tracked Q can be indefinite before
    the average has spread, and a small eigenvalue would make a huge step); the whole vector scaled down until
    each component is within ±step_max (4,) (clipping each component apart turns the direction, and with a
    strongly coupled Q it can then point uphill; scaled, y_iᵀ d_i < 0 wherever y_i ≠ 0 over the moving
    components). theta (N, 4) the point the step starts from, bounds (4, 2) or (N, 4, 2).
    """
    n = theta.shape[0]
    b = np.broadcast_to(np.asarray(bounds, dtype=float), (n, 4, 2))
    free = np.asarray(free, dtype=bool)
    held = ((theta <= b[..., 0]) & (grad > 0.0)) | ((theta >= b[..., 1]) & (grad < 0.0))
    move = free & ~held  # (N, 4)
    q = np.where(move[:, :, None] & move[:, None, :], curvature, 0.0)
    q[:, np.arange(4), np.arange(4)] += np.where(move, 0.0, 1.0)  # the held components decouple
    w, v = np.linalg.eigh(q)
    w = np.maximum(np.abs(w), floor)
    y = np.where(move, grad, 0.0)
    d = np.where(move, -np.einsum("nij,nj->ni", v, np.einsum("nji,nj->ni", v, y) / w), 0.0)
    over = (np.abs(d) / np.asarray(step_max, dtype=float)).max(axis=1)
    return d / np.maximum(over, 1.0)[:, None]


def leader_consensus_batch(
    poses: NDArray[np.float64], nbr: NDArray[np.int64], heard: NDArray[np.bool_], gain: float = 1.0
) -> NDArray[np.float64]:
    """Leader-pose estimates (N, 3) [m, m, rad] after one averaging round: poses (N, 3), nbr (N, K) padded −1,
    heard (N, K) bool; the heading through sin of differences (wrap-safe)."""
    out = np.empty_like(poses)
    _leader_consensus_kernel(np.ascontiguousarray(poses), nbr, heard, float(gain), out)
    return out


@njit(cache=True)
def _leader_consensus_kernel(poses, nbr, heard, gain, out):
    # one pass per agent over the neighbours it heard, in slot order (ascending id: a local team sums alike)
    for i in range(poses.shape[0]):
        cnt = 0
        dx = 0.0
        dy = 0.0
        dpsi = 0.0
        for k in range(nbr.shape[1]):
            if heard[i, k]:
                j = nbr[i, k]
                dx += poses[j, 0] - poses[i, 0]
                dy += poses[j, 1] - poses[i, 1]
                dpsi += math.sin(poses[j, 2] - poses[i, 2])
                cnt += 1
        w = gain / (1.0 + cnt)
        out[i, 0] = poses[i, 0] + w * dx
        out[i, 1] = poses[i, 1] + w * dy
        out[i, 2] = poses[i, 2] + w * dpsi


def average_batch(
    values: NDArray[np.float64], nbr: NDArray[np.int64], heard: NDArray[np.bool_], gain: float = 1.0
) -> NDArray[np.float64]:
    """Local averages (N, d) of values (N, d) with the neighbours heard: an agreement round on θ."""
    out = np.empty_like(values)
    _average_kernel(np.ascontiguousarray(values), nbr, heard, float(gain), out)
    return out


@njit(cache=True)
def _average_kernel(values, nbr, heard, gain, out):
    # the sums of differences gather in out's row first (a scratch array would cost numba an array constructor)
    n, dim = values.shape
    for i in range(n):
        for c in range(dim):
            out[i, c] = 0.0
        cnt = 0
        for k in range(nbr.shape[1]):
            if heard[i, k]:
                j = nbr[i, k]
                for c in range(dim):
                    out[i, c] += values[j, c] - values[i, c]
                cnt += 1
        w = gain / (1.0 + cnt)
        for c in range(dim):
            out[i, c] = values[i, c] + w * out[i, c]


def flood_batch(
    values: NDArray[np.float64], owner: NDArray[np.int64], nbr: NDArray[np.int64], heard: NDArray[np.bool_]
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """One min-id flooding round: (values (N, d), owner (N,)) of the lowest owner id among each agent and those heard.

    Started with owner = own id, after as many rounds as the graph's diameter every agent of a connected
    graph holds the values of its lowest-id agent exactly: agreement, not an average. At an agreed fixed
    point of the PI rounds it changes nothing. nbr (N, K) padded −1, heard (N, K).
    """
    big = np.iinfo(np.int64).max
    cand = np.where(heard, owner[np.where(heard, nbr, 0)], big)  # (N, K) owners heard
    k = np.argmin(cand, axis=1)
    best = cand[np.arange(cand.shape[0]), k]
    take = best < owner
    src = np.where(take, nbr[np.arange(nbr.shape[0]), k], np.arange(nbr.shape[0]))
    return values[src], np.where(take, best, owner)


def spread(values: NDArray[np.float64], alive: NDArray[np.bool_] | None = None) -> NDArray[np.float64]:
    """Per-component disagreement max_i x_c − min_i x_c over alive agents: (d,) for values (N, d)."""
    v = values if alive is None else values[alive]
    if v.shape[0] == 0:
        return np.zeros(values.shape[1])
    return v.max(axis=0) - v.min(axis=0)


def angle_spread(angles: NDArray[np.float64], alive: NDArray[np.bool_] | None = None) -> float:
    """Disagreement of headings [rad]: the range of the angles about their circular mean (wrap-safe)."""
    a = angles if alive is None else angles[alive]
    if a.shape[0] == 0:
        return 0.0
    mean = np.arctan2(np.sin(a).mean(), np.cos(a).mean())
    dev = (a - mean + np.pi) % (2.0 * np.pi) - np.pi
    return float(dev.max() - dev.min())
