"""`TeamSetup`: a fully resolved team task (what a scenario becomes), the input of the controller and simulator.

    >>> from formation_mpc import TeamSetup, load_scenario
    >>> setup = TeamSetup.from_scenario(load_scenario("paper-line", ["world.duration=2.0"]))
    >>> setup.n_agents, setup.mpc.rounds
    (7, 40)

It also holds the cycle bookkeeping every user of Algorithm 1 shares (the simulator, the controller, the
per-robot nodes and the recorder): the cycle length in model steps, the number of cycles of a run, the switch
time t_0 of a cycle and the obstacle reach of a cycle.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation_mpc.consensus import PIGains
from formation_mpc.errors import ScenarioError
from formation_mpc.follower import as_limits
from formation_mpc.graph import GraphSpec
from formation_mpc.mpc import OPTIMIZER_METHODS, MPCSettings
from formation_mpc.rollout import CostParams
from formation_mpc.safety import SafetyParams, Separation, separation_pairs
from formation_mpc.scenario import Scenario
from formation_mpc.scenario.schema import fault_cycle


@dataclass(frozen=True)
class Fault:
    """One scheduled fault (the scenario's `faults`): at the start of cycle `cycle` (the first at or after `time`
    [s]) agent `agent` is killed (`action` "kill": its controller stops, the robot stands, nobody hears it) or
    restarted (`action` "rejoin": zero integral, the executed values of the lowest-id agent alive in the cycle
    before and this one)."""

    time: float
    agent: int
    action: str
    cycle: int


@dataclass(frozen=True)
class TeamSetup:
    """A fully resolved team task (what a scenario file becomes).

    tau (N, 2) offsets [m]; limits (N, 6) [ε, k_track, v_max, ω_max, wheel_max, b/2] (rows of 4: no wheel
    limit); poses0 (N, 3) initial poses;
    leader0 (3,) initial leader pose; theta0 (4,) initial (Ψ, γ, v_l, ω_l); obstacles (M, 3);
    waypoints (W, 2) and their arrival radius [m]; duration and plant_dt [s] (plant_dt is also the step of
    every agent's model of its own closed loop); mpc; graph; seed; optimizer "pi" (distributed) or
    "centralized" (the SciPy reference, one shared θ); log_every: record every k-th plant step; faults: kills
    and restarts of agents, in time order; source: the resolved scenario.

    >>> setup = TeamSetup.from_scenario(load_scenario("paper-line"))  # doctest: +SKIP
    >>> setup.poses0.shape, setup.steps_per_cycle  # doctest: +SKIP
    ((7, 3), 40)
    """

    tau: NDArray[np.float64]
    limits: NDArray[np.float64]
    poses0: NDArray[np.float64]
    leader0: NDArray[np.float64]
    theta0: NDArray[np.float64]
    obstacles: NDArray[np.float64]
    waypoints: NDArray[np.float64]
    waypoint_radius: float
    duration: float
    plant_dt: float
    mpc: MPCSettings
    graph: GraphSpec
    seed: int = 0
    optimizer: str = "pi"
    log_every: int = 1
    faults: tuple[Fault, ...] = ()
    #: per cycle, compare the switched θ with the centralized optimum of the cycle's problem (`optimality`)
    check_optimality: bool = False
    #: robot-to-robot safety: the filter on every command (`safety.SafetyParams`), or None (off)
    safety: SafetyParams | None = None
    #: the resolved scenario this task came from (`Scenario.to_dict()`), recorded in run.json; {} if built by hand
    source: dict[str, Any] = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "limits", as_limits(self.limits, self.tau.shape[0]))
        if self.optimizer not in OPTIMIZER_METHODS:
            choices = ", ".join(OPTIMIZER_METHODS)
            raise ScenarioError(f"optimizer.method {self.optimizer!r} is unknown; use one of {choices}")
        spc = self.mpc.delta_execute / self.plant_dt
        if abs(round(spc) * self.plant_dt - self.mpc.delta_execute) > 1e-9:
            raise ScenarioError("mpc.delta_execute must be a whole number of world.plant_dt steps")

    @property
    def n_agents(self) -> int:
        return int(self.tau.shape[0])

    @property
    def steps_per_cycle(self) -> int:
        """Plant steps of one cycle δ_execute."""
        return round(self.mpc.delta_execute / self.plant_dt)

    @property
    def n_cycles(self) -> int:
        """Cycles of a run of the full duration (it may end earlier, at the last waypoint)."""
        return int(np.ceil(self.duration / self.mpc.delta_execute - 1e-9))

    def cycle_start(self, c: int) -> float:
        """Start time c δ_execute [s] of cycle c, and the switch time t_0 of cycle c − 1.

        Formed as c · δ (not by adding δ per cycle: the sums differ in the last bit), by everyone alike.
        """
        return c * self.mpc.delta_execute

    def step_time(self, k: int) -> float:
        """Time [s] of global plant step k: the cycle's start plus the plant steps into it (as everyone forms it)."""
        c, j = divmod(k, self.steps_per_cycle)
        return self.cycle_start(c) + j * self.plant_dt

    def alive_in(self, c: int) -> NDArray[np.bool_]:
        """(N,) which agents run in cycle c under the fault schedule (all of them without faults)."""
        alive = np.ones(self.n_agents, dtype=bool)
        for f in self.faults:
            if f.cycle <= c:
                alive[f.agent] = f.action == "rejoin"
        return alive

    def adopt_source(self, c: int) -> int | None:
        """The agent a rejoin at the start of cycle c adopts from: the lowest id alive in cycles c − 1 and c."""
        both = np.flatnonzero(self.alive_in(c - 1) & self.alive_in(c))
        return int(both[0]) if both.size else None

    @property
    def reach(self) -> NDArray[np.float64]:
        """(N,) how far [m] each agent can get within two cycles and a horizon: obstacles beyond are culled."""
        st = self.mpc
        return self.limits[:, 2] * (st.delta_execute * 2 + st.cost.steps * st.cost.dt) + self.limits[:, 0]

    @classmethod
    def from_scenario(cls, scn: Scenario, *, optimizer: str | None = None, log_every: int | None = None) -> TeamSetup:
        """The team task a validated scenario describes (start noise drawn with the scenario's seed)."""
        opt = scn.optimizer
        rho = scn.rho()
        r = [float(x) for x in rho]
        steps = round(scn.mpc.horizon / scn.mpc.dt)
        cost = CostParams(r[0], r[1], r[2], r[3], r[4], scn.formation.gamma_desired, steps, scn.mpc.dt,
                          scn.mpc.robust_scale)  # fmt: skip
        clip = math.inf if scn.mpc.gradient_clip is None else scn.mpc.gradient_clip
        step_max = (opt.step_max.Psi, opt.step_max.gamma, opt.step_max.v_l, opt.step_max.omega_l)
        gains = PIGains(opt.k_G, opt.k_P, opt.k_I, opt.step, opt.step_rule, opt.damping, opt.tracking_damping,
                        opt.curvature_floor, step_max, opt.overshoot_shrink)  # fmt: skip
        settings = MPCSettings(
            cost=cost, field=scn.field_params(), free=scn.free_mask(), bounds=scn.bounds_array(),
            gradient_clip=clip, gains=gains, change_weight=scn.change_weight_array(),
            symmetric_drops=scn.graph.drop_model == "symmetric",
            rounds=opt.rounds, agreement_rounds=opt.agreement_rounds, agreement=opt.agreement,
            consensus_gain=opt.consensus_gain, delta_execute=scn.mpc.delta_execute,
        )  # fmt: skip
        sf = scn.safety
        safety = SafetyParams(sf.distance, sf.gain, sf.steer) if sf.enabled else None
        if sf.enabled and sf.weight > 0.0:
            pairs = separation_pairs(scn.offsets(), sf.distance, float(settings.bounds[1, 0]))
            settings = dataclasses.replace(settings, separation=Separation(sf.distance, sf.weight, pairs))
        if scn.mpc.speed_feasible:
            v_l_max = settings.bounds[2, 1] if settings.free[2] else abs(float(scn.theta0()[2]))
            bounds, rate = speed_feasible_limits(scn.offsets(), scn.limits(), settings.bounds, settings.delta_execute,
                                                 v_l_max)  # fmt: skip
            settings = dataclasses.replace(settings, bounds=bounds, rate_limit=rate)
        g = scn.graph
        delta = scn.mpc.delta_execute
        order = sorted(scn.faults, key=lambda f: f.time)  # stable: list order among equal times
        faults = tuple(Fault(f.time, f.agent, f.action, fault_cycle(f.time, delta)) for f in order)
        return cls(
            tau=scn.offsets(), limits=scn.limits(), poses0=scn.initial_poses(), leader0=scn.leader_pose0(),
            theta0=scn.theta0(), obstacles=scn.obstacles_array(), waypoints=scn.waypoints_array(),
            waypoint_radius=scn.waypoints.radius, duration=scn.world.duration, plant_dt=scn.world.plant_dt,
            mpc=settings, graph=GraphSpec(g.kind, g.range, g.k, g.file, g.drop_probability), seed=scn.seed,
            optimizer=optimizer or opt.method, log_every=log_every or scn.world.log_every, faults=faults,
            safety=safety, source=scn.to_dict(),
        )  # fmt: skip


def speed_feasible_limits(
    tau: NDArray[np.float64],
    limits: NDArray[np.float64],
    bounds: NDArray[np.float64],
    delta_execute: float,
    v_l_max: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(bounds (4, 2), per-cycle rate limits (4,)) that keep every agent's desired motion within its limits.

    Agent i's spare speed is s_i = v_max_i − v_l,max (v_l,max: the largest leader speed, its upper bound if v_l
    is free). Half of it goes to turning: a desired ε-point at offset γτ_i moves at most (γ‖τ_i‖ + ε_i)|ω_l|
    faster than the leader (eqs. 4–7), so |ω_l| ≤ min_i (s_i/2) / (γ_max ‖τ_i‖ + ε_i), and ω_fd = ω_l needs
    |ω_l| ≤ ω_max_i. A quarter goes to reshaping: a change of Ψ or γ between cycles moves the desired point by
    γ‖τ_i‖ |ΔΨ| or ‖τ_i‖ |Δγ|, to be covered within one cycle δ: |ΔΨ| ≤ (s_i/4) δ / (γ_max ‖τ_i‖),
    |Δγ| ≤ (s_i/4) δ / ‖τ_i‖. The last quarter is left for tracking. v_l keeps its bounds and no rate limit.
    For a small team these are loose; for 1,000 robots they keep the outer ones from saturating.
    """
    r = np.linalg.norm(tau, axis=1)
    eps, v_max, w_max = limits[:, 0], limits[:, 2], limits[:, 3]
    spare = v_max - v_l_max
    if np.any(spare <= 0.0):
        raise ScenarioError(
            f"mpc.speed_feasible: v_l up to {v_l_max:g} m/s leaves agent {int(np.argmin(spare))} no speed to spare "
            f"(its v_max is {v_max.min():g} m/s); lower the leader's speed or raise agents.limits.v_max"
        )
    g_max = bounds[1, 1]
    w_lim = float(min(np.min(0.5 * spare / (g_max * r + eps)), np.min(w_max)))
    out = bounds.copy()
    out[3] = np.clip(out[3], -w_lim, w_lim)
    reshape = 0.25 * spare * delta_execute
    r_safe = np.maximum(r, 1e-9)
    rate = np.array([np.min(reshape / (g_max * r_safe)), np.min(reshape / r_safe), np.inf, np.inf])
    return out, rate
