"""Algorithm 1, behavior-based virtual-leader MPC: predict, optimize while executing, switch at t_0.

Every δ_execute, at time t, each agent i (ALGORITHM.md §5):

1. sets t_0 = t + δ_execute and predicts, with the parameters it is *executing*, its own pose x_0^i at t_0
   (its own closed loop, the plant model) and the leader pose at t_0 (the closed-form arc);
2. runs communication rounds until t_0: exchange θ^i and the leader-pose estimate with the neighbours it
   hears, one PI step on θ (`consensus.pi_step`) with the gradient of its own rollout from x_0^i, one
   consensus step on the leader pose; optionally the last `agreement_rounds` rounds only average θ and the
   leader pose (no gradient), which drives the disagreement at the switch down geometrically;
3. at t_0 switches its executed values Ψ̄, γ̄, v̄_l, ω̄_l, q̄_l, ψ̄_l to the negotiated ones (γ̄ included, which
   the paper's step 5 omits) and keeps θ^i and z^i as the warm start of the next cycle.

`TeamMPC` holds these per-agent states as arrays (N, ·) and runs the rounds for all agents at once,
through the same per-agent update functions' batched forms.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc.consensus import (
    PIGains,
    angle_spread,
    average_batch,
    average_step,
    flood_batch,
    flood_step,
    jacobi_steps,
    leader_consensus_batch,
    leader_consensus_step,
    pi_step,
    pi_step_batch,
    spread,
)
from formation_mpc.graph import Graph, round_mask
from formation_mpc.obstacles import FieldParams
from formation_mpc.rollout import CostParams, RolloutProblem, bound_gradient
from formation_mpc.unicycle import step_exact


@dataclass(frozen=True)
class MPCSettings:
    """Settings of Algorithm 1 shared by the team.

    cost: weights and horizon (steps, dt); field: obstacle field and cost band; free: (4,) bool over
    (Ψ, γ, v_l, ω_l); bounds: (4, 2) box for θ; gradient_clip: bound on each agent's gradient norm (inf: none,
    which keeps the fixed point on the team optimum); change_weight: (4,) weights w of the change term
    ½ Σ_c w_c (θ_c − θ̄_c)² (zeros: the paper's per-cycle problem);
    gains: PI gains and step α; rounds: communication rounds per cycle (PI rounds + agreement rounds);
    agreement_rounds: how many of the last rounds only agree (no gradient), by local averaging or by min-id
    flooding (`agreement`); consensus_gain: leader-pose averaging gain;
    delta_execute: cycle length [s].
    """

    cost: CostParams
    field: FieldParams
    free: NDArray[np.bool_]
    bounds: NDArray[np.float64]
    gradient_clip: float = math.inf
    gains: PIGains = dataclasses.field(default_factory=PIGains)
    rounds: int = 40
    agreement_rounds: int = 0
    agreement: str = "average"  #: "average" (local averaging) or "flood" (adopt the lowest id's values)
    consensus_gain: float = 1.0
    delta_execute: float = 0.4
    #: (4,) largest change of each θ component in one cycle, relative to the executed value (inf: none)
    rate_limit: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.full(4, np.inf))
    change_weight: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(4))

    def problem(self, x0, leader0, tau, limits, goal, obstacles, theta_exec) -> RolloutProblem:
        """The cycle's rollout problem of the agents whose rows are given (x0 (N, 3), leader0 (N, 3), ...),
        with the change term centred on their executed θ̄ (N, 4)."""
        return RolloutProblem(x0, leader0, tau, limits, goal, obstacles, self.field, self.cost, self.free,
                              theta_ref=theta_exec, change_weight=self.change_weight)  # fmt: skip

    def theta_steps(self, problem: RolloutProblem, theta, leader0, deg) -> NDArray[np.float64] | None:
        """The cycle's per-agent θ steps (N, 4) under the "jacobi" rule (None under "fixed"), from the agents'
        curvature at their warm start and their degrees (N,)."""
        if self.gains.step_rule == "fixed":
            return None
        return jacobi_steps(problem.curvature(theta, leader0), deg, self.gains)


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


class TeamMPC:
    """The MPC state of N agents and one cycle of Algorithm 1 for all of them.

    theta, z: (N, 4) the negotiated parameters and the node-stored PI integrals; theta_exec (N, 4) and
    leader_exec (N, 3) the executed values and the leader pose at the last switch time t_switch [s].
    """

    def __init__(self, settings: MPCSettings, theta0: ArrayLike, leader0: ArrayLike, n_agents: int, t0: float = 0.0):
        self.settings = settings
        self.theta = np.ascontiguousarray(np.broadcast_to(np.asarray(theta0, dtype=float), (n_agents, 4))).copy()
        self.z = np.zeros((n_agents, 4))
        self.theta_exec = self.theta.copy()
        self.leader_exec = np.ascontiguousarray(np.broadcast_to(np.asarray(leader0, dtype=float), (n_agents, 3)))
        self.leader_exec = self.leader_exec.copy()
        self.leader_est = self.leader_exec.copy()
        self.t_switch = float(t0)
        #: the last cycle's rollout problem (for optimality checks against the centralized optimum)
        self.last_problem: RolloutProblem | None = None

    @property
    def n_agents(self) -> int:
        return int(self.theta.shape[0])

    def leader_at(self, t: float) -> NDArray[np.float64]:
        """Each agent's executed leader pose at time t (N, 3): the arc of its executed (v̄_l, ω̄_l)."""
        s = t - self.t_switch
        return step_exact(self.leader_exec, self.theta_exec[:, 2], self.theta_exec[:, 3], s)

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
        """Steps 1b–4 for the cycle ending at t0: leader prediction, then all rounds; returns Σ_i J_i.

        x0: (N, 3) each agent's predicted pose at t0 (step 1a, by the caller's plant model).
        Dead agents (alive False) keep their state.
        """
        st = self.settings
        self.leader_est = self.leader_at(t0)
        goal_rows = np.broadcast_to(np.asarray(goal, dtype=float), (self.n_agents, 2))
        problem = st.problem(x0, self.leader_est, tau, limits, goal_rows, obstacles, self.theta_exec)
        self.last_problem = problem
        live = np.ones(self.n_agents, dtype=bool) if alive is None else alive
        bounds = self.cycle_bounds()
        steps = st.theta_steps(problem, self.theta, self.leader_est, graph.deg)
        cost = 0.0
        n_pi = st.rounds - st.agreement_rounds
        owner = np.arange(self.n_agents)
        for r in range(st.rounds):
            heard = round_mask(graph, rng)
            if r >= n_pi and st.agreement == "flood":
                both = np.concatenate([self.theta, self.leader_est], axis=1)
                both, owner = flood_batch(both, owner, graph.nbr, heard)
                self.theta = np.where(live[:, None], both[:, :4], self.theta)
                self.leader_est = np.where(live[:, None], both[:, 4:], self.leader_est)
                continue
            if r < n_pi:
                j, g = problem.evaluate(self.theta, self.leader_est)
                cost = float(j[live].sum())
                g = bound_gradient(g, st.gradient_clip)
                theta, z = pi_step_batch(self.theta, self.z, g, graph.nbr, graph.deg, heard, st.gains, st.free,
                                         bounds, steps)  # fmt: skip
            else:
                theta = np.where(st.free, average_batch(self.theta, graph.nbr, heard), self.theta)
                z = self.z
            leader = leader_consensus_batch(self.leader_est, graph.nbr, heard, st.consensus_gain)
            self.theta = np.where(live[:, None], theta, self.theta)
            self.z = np.where(live[:, None], z, self.z)
            self.leader_est = np.where(live[:, None], leader, self.leader_est)
        return cost

    def cycle_bounds(self) -> NDArray[np.float64]:
        """This cycle's box for θ: the settings' bounds, or (N, 4, 2) around the executed θ̄ under rate limits."""
        return trust_region(self.settings, self.theta_exec)

    def switch(self, t0: float, alive: NDArray[np.bool_] | None = None, cost: float = float("nan")) -> CycleLog:
        """Step 5: execute the negotiated values from t0 on; returns the cycle's log."""
        self.theta_exec = self.theta.copy()
        self.leader_exec = self.leader_est.copy()
        self.t_switch = float(t0)
        pos = spread(self.leader_exec[:, :2], alive)
        return CycleLog(
            theta=self.theta_exec.copy(), leader=self.leader_exec.copy(), theta_spread=spread(self.theta_exec, alive),
            leader_spread=np.array([pos.max(), angle_spread(self.leader_exec[:, 2], alive)]), cost=cost,
        )  # fmt: skip

    def join(self, i: int, theta: ArrayLike, leader_exec: ArrayLike) -> None:
        """Agent i (re)joins: zero integral, and it adopts the given θ and executed leader pose."""
        self.theta[i] = theta
        self.theta_exec[i] = theta
        self.z[i] = 0.0
        self.leader_exec[i] = leader_exec
        self.leader_est[i] = leader_exec


class AgentMPC:
    """Algorithm 1 for ONE agent: its θ^i, z^i, leader estimate, executed values; the per-robot form of `TeamMPC`.

    theta, z: (4,) negotiated parameters and the node-stored PI integral; leader_est: (3,) leader-pose estimate
    at the coming t_0; theta_exec (4,), leader_exec (3,): the executed values and the leader pose at the last
    switch time t_switch [s]; agent_id: this agent's id, and owner: whose values it holds (flood agreement).
    One `round` is exactly one row of one round of `TeamMPC.optimize`, through the single-agent forms of the
    same update functions (`pi_step`, `average_step`, `leader_consensus_step`, `flood_step`).
    """

    def __init__(
        self, settings: MPCSettings, theta0: ArrayLike, leader0: ArrayLike, t0: float = 0.0, agent_id: int = 0
    ):
        if settings.agreement not in ("average", "flood"):
            raise ValueError(f"optimizer.agreement {settings.agreement!r} is unknown; use 'average' or 'flood'")
        self.settings = settings
        self.agent_id = int(agent_id)
        self.theta = np.array(np.broadcast_to(np.asarray(theta0, dtype=float), (4,)))
        self.z = np.zeros(4)
        self.theta_exec = self.theta.copy()
        self.leader_exec = np.array(np.broadcast_to(np.asarray(leader0, dtype=float), (3,)))
        self.leader_est = self.leader_exec.copy()
        self.t_switch = float(t0)
        self.problem: RolloutProblem | None = None
        self.steps: NDArray[np.float64] | None = None
        self.cost = float("nan")
        #: flooding: the id of the agent whose values this one holds (its own at the start of every cycle)
        self.owner = self.agent_id

    @property
    def pi_rounds(self) -> int:
        """Rounds per cycle that take a PI step (the rest are agreement rounds)."""
        return self.settings.rounds - self.settings.agreement_rounds

    def leader_at(self, t: float) -> NDArray[np.float64]:
        """The executed leader pose (3,) at time t [s]: the arc of the executed (v̄_l, ω̄_l) from the last switch."""
        out = step_exact(self.leader_exec[None, :], self.theta_exec[2], self.theta_exec[3], t - self.t_switch)
        return np.asarray(out[0], dtype=float)

    def begin_cycle(
        self,
        x0: ArrayLike,
        t0: float,
        tau: ArrayLike,
        limits: ArrayLike,
        goal: ArrayLike,
        obstacles: NDArray[np.float64],
        degree: int = 0,
    ) -> None:
        """Step 1b: the leader estimate at t0 from the executed values, and this agent's 1-agent rollout problem.

        x0: (3,) the predicted pose at t0 (step 1a, by the caller's plant model); tau (2,); limits (4,);
        goal (2,) [m]; obstacles (M, 3); degree: its number of neighbours this cycle (sizes its steps).
        """
        st = self.settings
        self.leader_est = self.leader_at(t0)
        x = np.asarray(x0, dtype=float).reshape(1, 3)
        self.problem = st.problem(
            x, self.leader_est[None, :], np.asarray(tau, dtype=float).reshape(1, 2),
            np.asarray(limits, dtype=float).reshape(1, 4), np.asarray(goal, dtype=float).reshape(1, 2),
            obstacles, self.theta_exec[None, :],
        )  # fmt: skip
        steps = st.theta_steps(self.problem, self.theta[None, :], self.leader_est[None, :], np.array([degree]))
        self.steps = None if steps is None else steps[0]
        self.cost = float("nan")
        self.owner = self.agent_id

    def round(
        self, theta_nbrs: ArrayLike, leader_nbrs: ArrayLike, round_index: int, owners_nbrs: ArrayLike | None = None
    ) -> None:
        """One communication round after hearing neighbours' θ^j (K, 4) and leader estimates (K, 3), K ≥ 0.

        Rounds below `pi_rounds` take a PI step with this agent's bounded gradient; later ones only agree: average
        θ, or (agreement "flood") adopt θ and the leader estimate of the lowest owner id heard — `owners_nbrs` (K,)
        the neighbours' `owner`s, required then. Neighbours must be given in ascending id order (the order
        `TeamMPC`'s Laplacian sums them in).
        """
        if self.problem is None:
            raise RuntimeError("AgentMPC.round called before begin_cycle")
        st = self.settings
        nbrs = np.asarray(theta_nbrs, dtype=float).reshape(-1, 4)
        if round_index >= self.pi_rounds and st.agreement == "flood":
            if owners_nbrs is None:
                raise ValueError("flood agreement rounds need the neighbours' owners (owners_nbrs)")
            both = np.concatenate([self.theta, self.leader_est])
            heard = np.concatenate([nbrs, np.asarray(leader_nbrs, dtype=float).reshape(-1, 3)], axis=1)
            both, self.owner = flood_step(both, self.owner, heard, owners_nbrs)
            self.theta, self.leader_est = both[:4].copy(), both[4:].copy()
            return
        if round_index < self.pi_rounds:
            j, g = self.problem.evaluate(self.theta[None, :], self.leader_est[None, :])
            self.cost = float(j[0])
            g = bound_gradient(g, st.gradient_clip)[0]
            self.theta, self.z = pi_step(
                self.theta, self.z, g, nbrs, st.gains, st.free, self.cycle_bounds(), self.steps
            )
        else:
            self.theta = np.where(st.free, average_step(self.theta, nbrs), self.theta)
        self.leader_est = leader_consensus_step(self.leader_est, leader_nbrs, st.consensus_gain)

    def cycle_bounds(self) -> NDArray[np.float64]:
        """This cycle's box for θ (4, 2): the bounds narrowed around θ̄ by the rate limits (a row of `TeamMPC`'s)."""
        return trust_region(self.settings, self.theta_exec)

    def switch(self, t0: float) -> None:
        """Step 5: execute the negotiated θ and leader estimate from t0 on."""
        self.theta_exec = self.theta.copy()
        self.leader_exec = self.leader_est.copy()
        self.t_switch = float(t0)

    def join(self, theta: ArrayLike, leader_exec: ArrayLike, t_switch: float | None = None) -> None:
        """(Re)join: zero integral, adopt the given θ (4,) and executed leader pose (3,) (at t_switch if given)."""
        self.theta = np.array(np.asarray(theta, dtype=float).reshape(4))
        self.theta_exec = self.theta.copy()
        self.z = np.zeros(4)
        self.leader_exec = np.array(np.asarray(leader_exec, dtype=float).reshape(3))
        self.leader_est = self.leader_exec.copy()
        if t_switch is not None:
            self.t_switch = float(t_switch)
