"""Algorithm 1, behavior-based virtual-leader MPC: predict, optimize while executing, switch at t_0.

Every δ_execute, at time t, each agent i (docs/math.md §5):

1. sets t_0 = t + δ_execute and predicts, with the parameters it is *executing*, its own pose x_0^i at t_0
   (its own closed loop, the plant model) and the leader pose at t_0 (the closed-form arc);
2. runs communication rounds until t_0: exchange θ^i and the leader-pose estimate with the neighbours it
   hears, one step on θ with the gradient of its own rollout from x_0^i (by default a damped Newton step on the
   team gradient and curvature it tracks with its neighbours by push-sum, `consensus.tracking_direction`; or
   the paper's PI step, `consensus.pi_step_batch`), one consensus step on the leader pose; optionally the last
   `agreement_rounds` rounds only agree on θ and the leader pose (no gradient): by local averaging, or by
   adopting the lowest id's values (flooding);
3. at t_0 switches its executed values Ψ̄, γ̄, v̄_l, ω̄_l, q̄_l, ψ̄_l to the negotiated ones (γ̄ included, which
   the paper's step 5 omits) and keeps θ^i and z^i as the warm start of the next cycle.

`TeamMPC` holds these per-agent states as arrays (N, ·), and `negotiation_round` is the one implementation of a
round, batched over the agents of a team. A robot on its own is the same object for one agent (`AgentMPC`):
its round runs `negotiation_round` on its *local team* — itself as row 0 and the neighbours it heard as the
other rows — so its values are, by construction, its row of the team's round.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc.consensus import (
    PIGains,
    angle_spread,
    average_batch,
    flood_batch,
    jacobi_steps,
    leader_consensus_batch,
    metropolis_batch,
    overshoot_scale,
    pi_step_batch,
    psd_part,
    push_reclaim,
    push_sent,
    push_sum_batch,
    secant_curvature,
    spread,
    tracking_direction,
)
from formation_mpc.errors import ScenarioError
from formation_mpc.graph import Graph, round_mask
from formation_mpc.obstacles import FieldParams
from formation_mpc.rollout import CostParams, RolloutProblem, bound_gradient
from formation_mpc.safety import Separation
from formation_mpc.unicycle import step_exact

#: Agreement rounds: "average" (local averaging of θ and the leader pose) or "flood" (adopt the lowest id's).
AGREEMENT_METHODS = ("average", "flood")
#: Optimizers: "pi" (the distributed PI rounds) or "centralized" (the SciPy reference on one shared θ).
OPTIMIZER_METHODS = ("pi", "centralized")


@dataclass(frozen=True)
class MPCSettings:
    """Settings of Algorithm 1 shared by the team (no defaults here: the scenario schema holds the one set).

    cost: weights and horizon (steps, dt); field: obstacle field and cost band; free: (4,) bool over
    (Ψ, γ, v_l, ω_l); bounds: (4, 2) box for θ; gradient_clip: bound on each agent's gradient norm (inf: none,
    which keeps the fixed point on the team optimum); change_weight: (4,) weights w of the change term
    ½ Σ_c w_c (θ_c − θ̄_c)² (zeros: the paper's per-cycle problem); gains: PI gains and step rule;
    rounds: communication rounds per cycle (PI rounds + agreement rounds);
    agreement_rounds: how many of the last rounds only agree (no gradient), by local averaging or by min-id
    flooding (`agreement`, one of AGREEMENT_METHODS); consensus_gain: leader-pose averaging gain;
    delta_execute: cycle length [s]; rate_limit: (4,) largest change of each θ component in one cycle,
    relative to the executed value (inf: none).
    """

    cost: CostParams
    field: FieldParams
    free: NDArray[np.bool_]
    bounds: NDArray[np.float64]
    gradient_clip: float
    gains: PIGains
    rounds: int
    agreement_rounds: int
    agreement: str
    consensus_gain: float
    delta_execute: float
    change_weight: NDArray[np.float64]
    #: lose both directions of a link together in a round (`graph.round_mask`), which keeps Σ_i z_i = 0
    symmetric_drops: bool
    rate_limit: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.full(4, np.inf))
    #: the separation term of robot-to-robot safety (`safety.Separation`, every agent's formation distances), or None
    separation: Separation | None = None

    def __post_init__(self) -> None:
        # the one place an unknown option value is rejected (the scenario schema reports it with the field)
        if self.agreement not in AGREEMENT_METHODS:
            raise ScenarioError(f"optimizer.agreement {self.agreement!r} is unknown; use one of "
                                f"{', '.join(AGREEMENT_METHODS)}")  # fmt: skip
        if not 0 <= self.agreement_rounds < self.rounds:
            raise ScenarioError(f"optimizer.agreement_rounds {self.agreement_rounds} must be >= 0 and < "
                                f"optimizer.rounds = {self.rounds} (at least one gradient round)")  # fmt: skip

    @property
    def pi_rounds(self) -> int:
        """Rounds per cycle that take a PI step (the rest are agreement rounds)."""
        return self.rounds - self.agreement_rounds

    def problem(self, x0, leader0, tau, limits, goal, obstacles, theta_exec, ids=None) -> RolloutProblem:
        """The cycle's rollout problem of the agents whose rows are given (x0 (N, 3), leader0 (N, 3), ...),
        with the change term centred on their executed θ̄ (N, 4); ids (N,): the agents' ids (default 0..N−1),
        which pick their rows of the separation term."""
        sep = self.separation
        if sep is not None:
            sep = sep._replace(pairs=sep.rows(ids, np.shape(x0)[0] if np.ndim(x0) == 2 else 1))
        return RolloutProblem(x0, leader0, tau, limits, goal, obstacles, self.field, self.cost, self.free,
                              theta_ref=theta_exec, change_weight=self.change_weight, separation=sep)  # fmt: skip

    def curvature(self, problem: RolloutProblem, theta, leader0) -> NDArray[np.float64] | None:
        """The agents' curvature at their warm start (N, 4), which sizes their first steps under the "jacobi"
        rule (None under the others)."""
        if self.gains.step_rule != "jacobi":
            return None
        return problem.curvature(theta, leader0)


def trust_region(settings: MPCSettings, theta_exec: NDArray[np.float64]) -> NDArray[np.float64]:
    """The box for θ this cycle: settings.bounds (4, 2), narrowed to θ̄ ± rate_limit when rate limits are set.

    theta_exec: (4,) one agent's executed θ̄ → (4, 2); or (N, 4) → (N, 4, 2).
    """
    if np.all(np.isinf(settings.rate_limit)):
        return settings.bounds
    lo = np.maximum(settings.bounds[:, 0], theta_exec - settings.rate_limit)
    hi = np.minimum(settings.bounds[:, 1], theta_exec + settings.rate_limit)
    return np.stack([lo, np.maximum(lo, hi)], axis=-1)


@dataclass
class CycleLog:
    """What one cycle's switch records: θ per agent, leader estimates, disagreement, team cost."""

    theta: NDArray[np.float64]  # (N, 4) the values switched to
    leader: NDArray[np.float64]  # (N, 3) the leader poses at t_0 switched to
    theta_spread: NDArray[np.float64]  # (4,) max_i − min_i per component
    leader_spread: NDArray[np.float64]  # (2,) [m] position (largest component range), [rad] heading
    cost: float  # Σ_i J_i(θ^i) at the last PI round


Evaluate = Callable[[NDArray[np.float64], NDArray[np.float64]], tuple[NDArray[np.float64], NDArray[np.float64]]]
#: (θ (N, 4), leader (N, 3)) → (J (N,), ∇J (N, 4), ∇²J (N, 4, 4)): `RolloutProblem.hessian`
Hessian = Callable[
    [NDArray[np.float64], NDArray[np.float64]], tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]
]


@dataclass
class Negotiation:
    """The values a team's rounds change: θ^i and z^i (N, 4), leader estimates (N, 3), flood owners (N,); under
    the jacobi step rule also each agent's curvature estimate (N, 4), its θ^i and ∇J_i at its last PI round
    (None before the cycle's first) and the longest of its steps this cycle (N,), Δθᵀ C Δθ (None before its
    first step). Under the tracking rule: each agent's pushed team gradient y (N, 4), curvature q (N, 4, 4) and
    push-sum weight v (N,) (y / v and q / v estimate the team's mean gradient and curvature), the running sums
    of the shares it has sent of them, sent (N, 21: y, q row-major, v), and what it last heard of its
    neighbours' (received (N, K, 21) by neighbour slot; None until the cycle's first round), its own gradient
    and Hessian where it last evaluated them (grad (N, 4), hess (N, 4, 4), the positive part), which the next
    round's tracking update subtracts; its step scale (N,), its last step (N, 4) and the tracked gradient's
    slope along that step before it (N,) (`consensus.overshoot_scale`)."""

    theta: NDArray[np.float64]
    z: NDArray[np.float64]
    leader: NDArray[np.float64]
    owner: NDArray[np.int64]
    curvature: NDArray[np.float64] | None = None
    last_theta: NDArray[np.float64] | None = None
    last_grad: NDArray[np.float64] | None = None
    longest: NDArray[np.float64] | None = None
    y: NDArray[np.float64] | None = None
    q: NDArray[np.float64] | None = None
    grad: NDArray[np.float64] | None = None
    hess: NDArray[np.float64] | None = None
    scale: NDArray[np.float64] | None = None
    last_step: NDArray[np.float64] | None = None
    last_slope: NDArray[np.float64] | None = None
    v: NDArray[np.float64] | None = None
    sent: NDArray[np.float64] | None = None
    received: NDArray[np.float64] | None = None

    def rows(self, k: int) -> Negotiation:
        """A copy of the first k rows."""

        def cut(a):
            return None if a is None else a[:k].copy()

        return Negotiation(self.theta[:k].copy(), self.z[:k].copy(), self.leader[:k].copy(), self.owner[:k].copy(),
                           cut(self.curvature), cut(self.last_theta), cut(self.last_grad),
                           cut(self.longest), cut(self.y), cut(self.q), cut(self.grad),
                           cut(self.hess), cut(self.scale), cut(self.last_step),
                           cut(self.last_slope), cut(self.v), cut(self.sent), cut(self.received))  # fmt: skip

    def mass(self) -> NDArray[np.float64]:
        """The tracking rule's pushed values (N, 21): y, q row-major, v."""
        assert self.y is not None
        assert self.q is not None
        assert self.v is not None
        n = self.y.shape[0]
        return np.concatenate([self.y, self.q.reshape(n, 16), self.v[:, None]], axis=1)

    def start_tracking(self, j_g_h: tuple[NDArray, NDArray, NDArray], free: NDArray[np.bool_], clip: float) -> None:
        """The tracking rule's start of a cycle: y = ∇J_i and q = the positive part of ∇²J_i at θ^i, from
        `RolloutProblem.hessian`'s (J, ∇J, ∇²J); weight 1, nothing sent or heard, step scale 1, no last step."""
        _, g, h = j_g_h
        self.grad = bound_gradient(g, clip)
        self.hess = psd_part(h, free)
        self.y, self.q = self.grad.copy(), self.hess.copy()
        self.scale = np.ones(g.shape[0])
        self.last_step = np.zeros_like(self.grad)
        self.last_slope = np.zeros(g.shape[0])
        self.v = np.ones(g.shape[0])
        self.sent = np.zeros((g.shape[0], 21))
        self.received = None


def negotiation_round(
    st: MPCSettings,
    r: int,
    state: Negotiation,
    evaluate: Evaluate,
    nbr: NDArray[np.int64],
    deg: NDArray[np.int64],
    heard: NDArray[np.bool_],
    bounds: NDArray[np.float64],
    live: NDArray[np.bool_],
    cycle_deg: NDArray[np.int64] | None = None,
    hessian: Hessian | None = None,
) -> float | None:
    """Round r of a cycle for the agents of `state`, in place; returns Σ_live J_i in a PI round, else None.

    Rounds below `st.pi_rounds` take a PI step with each agent's bounded gradient (`evaluate(θ, leader)` →
    (J (N,), ∇J (N, 4))) and a leader-consensus step; later ones only agree: average θ and the leader pose, or
    (agreement "flood") adopt θ and the leader estimate of the lowest owner id heard. nbr (N, K) padded −1, deg
    (N,), heard (N, K): who hears whom this round, in ascending id order; bounds (4, 2) or (N, 4, 2); cycle_deg:
    (N,) the agents' degrees this cycle, which with `state.curvature` size their θ steps under the jacobi rule
    (`consensus.jacobi_steps`; the curvature grows by `consensus.secant_curvature` from round to round);
    agents with live False keep their values. The one implementation of a round: the team simulator and each
    robot (on its local team) call it.

    Under the tracking rule a gradient round instead mixes θ with the neighbours heard (Metropolis weights from
    cycle_deg, `consensus.metropolis_batch`), pushes y, q and v by push-sum with running sums
    (`consensus.push_sent`, `consensus.push_sum_batch`), steps θ by β times the Newton direction of y/v and q/v
    (`consensus.tracking_direction`) times the agent's step scale (`consensus.overshoot_scale`),
    moves the leader estimate, evaluates each agent's own (J, ∇J, ∇²J) at the new θ and leader with `hessian`,
    and adds the change of its own gradient and Hessian to its y and q (docs/math.md §4). The state must hold
    the cycle's start (`Negotiation.start_tracking`).
    """
    if r < st.pi_rounds and st.gains.step_rule == "tracking":
        return _tracking_round(st, state, nbr, heard, bounds, live, cycle_deg, hessian)
    if r >= st.pi_rounds and st.agreement == "flood":
        both = np.concatenate([state.theta, state.leader], axis=1)
        both, owner = flood_batch(both, state.owner, nbr, heard)
        state.theta = np.where(live[:, None], both[:, :4], state.theta)
        state.leader = np.where(live[:, None], both[:, 4:], state.leader)
        state.owner = np.where(live, owner, state.owner)
        return None
    cost = None
    if r < st.pi_rounds:
        j, g = evaluate(state.theta, state.leader)
        cost = float(j[live].sum())
        steps = None
        if st.gains.step_rule == "jacobi":
            if state.curvature is None or cycle_deg is None:
                raise ValueError("the jacobi step rule needs the cycle's curvature and degrees (begin_cycle)")
            if state.last_grad is not None and state.last_theta is not None:
                d_theta = state.theta - state.last_theta
                den = (d_theta * state.curvature * d_theta).sum(axis=1)
                state.longest = den if state.longest is None else np.maximum(state.longest, den)
                state.curvature = secant_curvature(state.curvature, d_theta, g - state.last_grad, state.longest)
            state.last_theta, state.last_grad = state.theta.copy(), g.copy()
            steps = jacobi_steps(state.curvature, cycle_deg, st.gains)
        g = bound_gradient(g, st.gradient_clip)
        theta, z = pi_step_batch(state.theta, state.z, g, nbr, deg, heard, st.gains, st.free, bounds, steps)
    else:
        theta = np.where(st.free, average_batch(state.theta, nbr, heard), state.theta)
        z = state.z
    leader = leader_consensus_batch(state.leader, nbr, heard, st.consensus_gain)
    state.theta = np.where(live[:, None], theta, state.theta)
    state.z = np.where(live[:, None], z, state.z)
    state.leader = np.where(live[:, None], leader, state.leader)
    return cost


def _tracking_round(st, state, nbr, heard, bounds, live, cycle_deg, hessian) -> float:
    if hessian is None or cycle_deg is None or state.y is None or state.q is None:
        raise ValueError("the tracking step rule needs the hessian, the cycle's degrees and start_tracking")
    assert state.grad is not None
    assert state.hess is not None
    assert state.scale is not None
    assert state.last_step is not None
    assert state.last_slope is not None
    assert state.v is not None
    assert state.sent is not None
    n, k = nbr.shape
    gains = st.gains
    theta = metropolis_batch(state.theta, nbr, heard, cycle_deg)
    keep, keep3 = live[:, None], live[:, None, None]
    heard_before = np.zeros((n, k, 21)) if state.received is None else state.received
    before = state.mass()
    sent = np.where(keep, push_sent(before, state.sent, cycle_deg), state.sent)
    mass, received = push_sum_batch(before, sent, heard_before, nbr, heard, cycle_deg)
    y_mass, q_mass, v = mass[:, :4], mass[:, 4:20].reshape(n, 4, 4), mass[:, 20]
    w = np.where(v > 0.0, v, 1.0)  # positive for a team's agents; 0 in a local team's neighbour rows
    y, q = y_mass / w[:, None], q_mass / w[:, None, None]  # the team means
    scale = overshoot_scale(state.scale, y, state.last_step, state.last_slope, gains.overshoot_shrink)
    step = (gains.tracking_damping * scale)[:, None] * tracking_direction(q, y, theta, bounds, st.free,
                                                                         gains.curvature_floor,
                                                                         np.asarray(gains.step_max))  # fmt: skip
    b = np.asarray(bounds, dtype=float)
    mixed, theta = theta, np.where(st.free, np.clip(theta + step, b[..., 0], b[..., 1]), state.theta)
    taken = theta - mixed
    leader = leader_consensus_batch(state.leader, nbr, heard, st.consensus_gain)
    j, g, h = hessian(theta, leader)
    g = bound_gradient(g, st.gradient_clip)
    h = psd_part(h, st.free)
    state.y = np.where(keep, y_mass + g - state.grad, state.y)
    state.q = np.where(keep3, q_mass + h - state.hess, state.q)
    state.v = np.where(live, v, state.v)
    state.sent = sent
    state.received = np.where(live[:, None, None], received, heard_before)
    state.grad = np.where(keep, g, state.grad)
    state.hess = np.where(keep3, h, state.hess)
    state.scale = np.where(live, scale, state.scale)
    state.last_step = np.where(keep, taken, state.last_step)
    state.last_slope = np.where(live, (y * taken).sum(axis=1), state.last_slope)
    state.theta = np.where(keep, theta, state.theta)
    state.leader = np.where(keep, leader, state.leader)
    return float(j[live].sum())


class TeamMPC:
    """The MPC state of N agents and one cycle of Algorithm 1 for all of them.

    theta, z: (N, 4) the negotiated parameters and the node-stored PI integrals; theta_exec (N, 4) and
    leader_exec (N, 3) the executed values and the leader pose at the last switch time t_switch [s];
    leader_est (N, 3) the leader estimates negotiated for the coming t_0; ids (N,) the agents' ids (flooding
    adopts the lowest), default 0..N−1; owner (N,) whose values each holds; cost: Σ J_i at the last PI round.
    """

    def __init__(
        self,
        settings: MPCSettings,
        theta0: ArrayLike,
        leader0: ArrayLike,
        n_agents: int,
        t0: float = 0.0,
        ids: ArrayLike | None = None,
    ):
        self.settings = settings
        theta = np.ascontiguousarray(np.broadcast_to(np.asarray(theta0, dtype=float), (n_agents, 4))).copy()
        leader = np.ascontiguousarray(np.broadcast_to(np.asarray(leader0, dtype=float), (n_agents, 3))).copy()
        self.ids = np.arange(n_agents, dtype=np.int64) if ids is None else np.asarray(ids, dtype=np.int64).copy()
        self.state = Negotiation(theta, np.zeros((n_agents, 4)), leader.copy(), self.ids.copy())
        self.theta_exec = theta.copy()
        self.leader_exec = leader
        self.t_switch = float(t0)
        self.problem: RolloutProblem | None = None
        self.bounds = settings.bounds
        #: (N,) each agent's degree this cycle (sizes its steps under the jacobi rule)
        self.cycle_deg = np.zeros(n_agents, dtype=np.int64)
        self.cost = float("nan")
        #: the last cycle's rollout problem (for optimality checks against the centralized optimum)
        self.last_problem: RolloutProblem | None = None

    # the negotiated values, as arrays (N, ·) a caller may read and assign
    @property
    def theta(self) -> NDArray[np.float64]:
        return self.state.theta

    @theta.setter
    def theta(self, value: NDArray[np.float64]) -> None:
        self.state.theta = value

    @property
    def z(self) -> NDArray[np.float64]:
        return self.state.z

    @property
    def leader_est(self) -> NDArray[np.float64]:
        return self.state.leader

    @leader_est.setter
    def leader_est(self, value: NDArray[np.float64]) -> None:
        self.state.leader = value

    @property
    def owner(self) -> NDArray[np.int64]:
        return self.state.owner

    @property
    def n_agents(self) -> int:
        return int(self.state.theta.shape[0])

    def leader_at(self, t: float) -> NDArray[np.float64]:
        """Each agent's executed leader pose at time t (N, 3): the arc of its executed (v̄_l, ω̄_l)."""
        s = t - self.t_switch
        return step_exact(self.leader_exec, self.theta_exec[:, 2], self.theta_exec[:, 3], s)

    def begin_cycle(
        self,
        x0: NDArray[np.float64],
        t0: float,
        tau: NDArray[np.float64],
        limits: NDArray[np.float64],
        goal: ArrayLike,
        obstacles: NDArray[np.float64],
        degree: ArrayLike = 0,
    ) -> None:
        """Step 1b for the cycle ending at t0: the leader estimates at t0 and each agent's rollout problem.

        x0: (N, 3) each agent's predicted pose at t0 (step 1a, by the caller's model); tau (N, 2); limits (N, 6);
        goal (2,) or (N, 2) [m]; obstacles (M, 3); degree: (N,) each agent's number of neighbours this cycle
        (sizes its steps under the jacobi rule).
        """
        st = self.settings
        n = self.n_agents
        self.leader_est = self.leader_at(t0)
        goal_rows = np.array(np.broadcast_to(np.asarray(goal, dtype=float), (n, 2)))
        self.problem = st.problem(np.asarray(x0, dtype=float).reshape(n, 3), self.leader_est,
                                  np.asarray(tau, dtype=float).reshape(n, 2),
                                  np.asarray(limits, dtype=float).reshape(n, -1), goal_rows, obstacles,
                                  self.theta_exec, self.ids)  # fmt: skip
        self.last_problem = self.problem
        self.cycle_deg = np.array(np.broadcast_to(np.asarray(degree, dtype=np.int64), (n,)))
        self.state.curvature = st.curvature(self.problem, self.theta, self.leader_est)
        self.state.last_theta = self.state.last_grad = self.state.longest = None
        if st.gains.step_rule == "tracking":
            self.state.start_tracking(self.problem.hessian(self.theta, self.leader_est), st.free, st.gradient_clip)
        self.bounds = self.cycle_bounds()
        self.state.owner = self.ids.copy()
        self.cost = float("nan")

    def round(self, r: int, graph: Graph, heard: NDArray[np.bool_], alive: NDArray[np.bool_] | None = None) -> None:
        """Round r of the cycle for every agent, on `graph` with the messages `heard` (N, K) this round."""
        if self.problem is None:
            raise RuntimeError("TeamMPC.round called before begin_cycle")
        live = np.ones(self.n_agents, dtype=bool) if alive is None else alive
        cost = negotiation_round(self.settings, r, self.state, self.problem.evaluate, graph.nbr, graph.deg, heard,
                                 self.bounds, live, self.cycle_deg, self.problem.hessian)  # fmt: skip
        if cost is not None:
            self.cost = cost

    def optimize(
        self,
        x0: NDArray[np.float64],
        t0: float,
        tau: NDArray[np.float64],
        limits: NDArray[np.float64],
        goal: ArrayLike,
        obstacles: NDArray[np.float64],
        graph: Graph,
        rng: np.random.Generator,
        alive: NDArray[np.bool_] | None = None,
    ) -> float:
        """Steps 1b–4 in one call: `begin_cycle`, then all rounds (messages dropped by `rng`); returns Σ_i J_i."""
        self.begin_cycle(x0, t0, tau, limits, goal, obstacles, graph.deg)
        for r in range(self.settings.rounds):
            self.round(r, graph, round_mask(graph, rng, symmetric=self.settings.symmetric_drops), alive)
        return self.cost

    def cycle_bounds(self) -> NDArray[np.float64]:
        """This cycle's box for θ: the settings' bounds, or (N, 4, 2) around the executed θ̄ under rate limits."""
        return trust_region(self.settings, self.theta_exec)

    def switch(self, t0: float, alive: NDArray[np.bool_] | None = None, cost: float | None = None) -> CycleLog:
        """Step 5: the alive agents execute their negotiated values from t0 on; returns the cycle's log."""
        if alive is None:
            self.theta_exec = self.theta.copy()
            self.leader_exec = self.leader_est.copy()
        else:
            self.theta_exec = np.where(alive[:, None], self.theta, self.theta_exec)
            self.leader_exec = np.where(alive[:, None], self.leader_est, self.leader_exec)
        self.t_switch = float(t0)
        pos = spread(self.leader_exec[:, :2], alive)
        return CycleLog(
            theta=self.theta_exec.copy(), leader=self.leader_exec.copy(), theta_spread=spread(self.theta_exec, alive),
            leader_spread=np.array([pos.max(), angle_spread(self.leader_exec[:, 2], alive)]),
            cost=self.cost if cost is None else cost,
        )  # fmt: skip

    def join(self, i: int, theta: ArrayLike, leader_exec: ArrayLike) -> None:
        """Agent i (re)joins: zero integral, and it adopts the given θ and executed leader pose."""
        self.theta[i] = theta
        self.theta_exec[i] = theta
        self.z[i] = 0.0
        self.leader_exec[i] = leader_exec
        self.leader_est[i] = leader_exec


class AgentMPC(TeamMPC):
    """Algorithm 1 for ONE agent (`agent_id`): a `TeamMPC` of one row, whose rounds run on its local team.

    `hear(r, ...)` is round r after hearing the neighbours' values: `negotiation_round` on the local team (this
    agent as row 0, the neighbours heard as rows 1..K in ascending id order, as the team's graph orders them),
    with this agent's own gradient; its row 0 is kept. The 1-D views (`theta_i`, ...) are row 0.
    """

    def __init__(
        self, settings: MPCSettings, theta0: ArrayLike, leader0: ArrayLike, t0: float = 0.0, agent_id: int = 0
    ):
        super().__init__(settings, theta0, leader0, 1, t0, ids=[agent_id])
        self.agent_id = int(agent_id)
        self._received: dict[int, NDArray[np.float64]] = {}

    def hear(
        self,
        r: int,
        theta_nbrs: ArrayLike,
        leader_nbrs: ArrayLike,
        owners_nbrs: ArrayLike | None = None,
        tracking_nbrs: tuple[ArrayLike, ArrayLike, ArrayLike] | None = None,
    ) -> None:
        """Round r after hearing neighbours' θ^j (K, 4), leader estimates (K, 3) and flood owners (K,), K ≥ 0.

        Neighbours must be given in ascending id order (the order the team's Laplacian sums them in); the owners
        are required in flood agreement rounds; tracking_nbrs, in the gradient rounds of the tracking rule: the
        neighbours' running sums of what they pushed (K, 21: y, q row-major, v; `outgoing` of each), their
        degrees this cycle (K,) and their ids (K,) (what this agent last heard from each is kept by id).
        """
        if self.problem is None:
            raise RuntimeError("AgentMPC.hear called before begin_cycle")
        st = self.settings
        th = np.asarray(theta_nbrs, dtype=float).reshape(-1, 4)
        k = th.shape[0]
        if owners_nbrs is None:
            if r >= st.pi_rounds and st.agreement == "flood":
                raise ValueError("flood agreement rounds need the neighbours' owners (owners_nbrs)")
            owners_nbrs = np.full(k, np.iinfo(np.int64).max)

        def pad(a, fill):  # this agent's row, then rows for the neighbours that are not kept
            return None if a is None else np.concatenate([a, np.full((k, *a.shape[1:]), fill)])

        mine = self.state
        cycle_deg = np.concatenate([self.cycle_deg, np.ones(k, dtype=np.int64)])
        sent, received, ids = pad(mine.sent, 0.0), None, np.zeros(0, dtype=np.int64)
        if st.gains.step_rule == "tracking" and r < st.pi_rounds:
            if mine.sent is None or (tracking_nbrs is None and k > 0):
                raise ValueError("a tracking round needs the neighbours' tracked values (tracking_nbrs)")
            s_n, deg_n, ids_n = tracking_nbrs or (np.zeros((0, 21)), np.zeros(0, dtype=np.int64), np.zeros(0))
            sent = np.concatenate([mine.sent, np.asarray(s_n, dtype=float).reshape(k, 21)])
            cycle_deg = np.concatenate([self.cycle_deg, np.asarray(deg_n, dtype=np.int64).reshape(k)])
            ids = np.asarray(ids_n, dtype=np.int64).reshape(k)
            received = np.zeros((k + 1, k, 21))
            for slot, j in enumerate(ids):
                if int(j) in self._received:
                    received[0, slot] = self._received[int(j)]
        local = Negotiation(
            np.concatenate([mine.theta, th]), np.concatenate([mine.z, np.zeros((k, 4))]),
            np.concatenate([mine.leader, np.asarray(leader_nbrs, dtype=float).reshape(-1, 3)]),
            np.concatenate([mine.owner, np.asarray(owners_nbrs, dtype=np.int64).reshape(k)]),
            pad(mine.curvature, 1.0), None if mine.last_theta is None else np.concatenate([mine.last_theta, th]),
            pad(mine.last_grad, 0.0), None if mine.longest is None else np.concatenate([mine.longest, np.zeros(k)]),
            pad(mine.y, 0.0), pad(mine.q, 0.0), pad(mine.grad, 0.0), pad(mine.hess, 0.0), pad(mine.scale, 1.0),
            pad(mine.last_step, 0.0), pad(mine.last_slope, 0.0), pad(mine.v, 0.0), sent, received,
        )  # fmt: skip
        nbr = np.full((k + 1, max(k, 1)), -1, dtype=np.int64)
        nbr[0, :k] = np.arange(1, k + 1)
        deg = np.zeros(k + 1, dtype=np.int64)
        deg[0] = k
        live = np.zeros(k + 1, dtype=bool)
        live[0] = True
        problem = self.problem

        def evaluate(theta, leader):  # this agent's rollout only: the neighbours' rows are not kept
            j, g = problem.evaluate(theta[:1], leader[:1])
            return np.concatenate([j, np.zeros(k)]), np.concatenate([g, np.zeros((k, 4))])

        def hessian(theta, leader):  # the same for (J, ∇J, ∇²J)
            j, g, h = problem.hessian(theta[:1], leader[:1])
            return np.concatenate([j, np.zeros(k)]), np.concatenate([g, np.zeros((k, 4))]), pad(h, 0.0)

        # bounds: (4, 2) or this agent's (1, 4, 2); degrees: this agent's, and its neighbours' under tracking
        # (their Metropolis weights; the jacobi rule reads only this agent's row)
        cost = negotiation_round(st, r, local, evaluate, nbr, deg, nbr >= 0, self.bounds, live, cycle_deg, hessian)
        if local.received is not None:
            for slot, j in enumerate(ids):
                self._received[int(j)] = local.received[0, slot].copy()
        self.state = local.rows(1)
        self.state.received = None  # kept by neighbour id in _received
        if cost is not None:
            self.cost = cost

    def begin_cycle(self, *args: Any, **kwargs: Any) -> None:
        """`TeamMPC.begin_cycle` for this agent; nothing heard yet from any neighbour this cycle."""
        super().begin_cycle(*args, **kwargs)
        self._received = {}

    def drop_neighbours(self, count: int, reclaim: bool = False) -> None:
        """`count` neighbours of this cycle take no more of this agent's shares (wall clock): later rounds share
        among the others (this agent's degree, for the push-sum's shares and its Metropolis weight, drops by
        count; not below 0).

        reclaim False: they left mid-cycle, keeping the shares they took. reclaim True (the tracking rule's
        gradient rounds, after the round's `hear`): they never counted this agent this cycle (their ROUND does
        not list it), so they took none of its shares, and its mass y, q, v takes back the running sum allotted
        to each of them so far, this round's share included (`consensus.push_reclaim`): the team's mass is
        kept exactly."""
        count = min(int(count), int(self.cycle_deg[0]))
        if reclaim and count > 0:
            s = self.state
            assert s.sent is not None, "reclaim is for the tracking rule's gradient rounds"
            m = push_reclaim(s.mass(), s.sent, [count])
            s.y, s.q, s.v = m[:, :4], m[:, 4:20].reshape(-1, 4, 4), m[:, 20]
        self.cycle_deg = np.maximum(self.cycle_deg - count, 0)

    def outgoing(self) -> NDArray[np.float64]:
        """What this agent's next tracking ROUND message carries (21,): the running sum of the shares of y, q
        (row-major) and v it has sent this cycle, this round's included (`consensus.push_sent`)."""
        assert self.state.sent is not None, "outgoing() is for the tracking rule's gradient rounds"
        return push_sent(self.state.mass(), self.state.sent, self.cycle_deg)[0]

    @property
    def theta_i(self) -> NDArray[np.float64]:
        """This agent's negotiated θ^i (4,)."""
        return self.state.theta[0]

    @property
    def leader_est_i(self) -> NDArray[np.float64]:
        """This agent's leader estimate (3,) for the coming t_0."""
        return self.state.leader[0]

    @property
    def owner_i(self) -> int:
        """Whose values this agent holds (flood agreement rounds; its own id at the start of a cycle)."""
        return int(self.state.owner[0])

    def rejoin(self, theta: ArrayLike, leader_exec: ArrayLike, t_switch: float | None = None) -> None:
        """(Re)join: zero integral, adopt the given θ (4,) and executed leader pose (3,) (at t_switch if given)."""
        self.join(0, np.asarray(theta, dtype=float).reshape(4), np.asarray(leader_exec, dtype=float).reshape(3))
        if t_switch is not None:
            self.t_switch = float(t_switch)
