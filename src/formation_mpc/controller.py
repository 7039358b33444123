"""`FormationController`: Algorithm 1 as a controller that takes measured poses and gives commands.

    >>> import numpy as np
    >>> from formation_mpc import FormationController, TeamSetup, load_scenario
    >>> setup = TeamSetup.from_scenario(load_scenario("paper-line"))
    >>> ctrl = FormationController(setup, rounds_per_step=2)
    >>> u = ctrl.step(0.0, setup.poses0)  # (7, 2): v [m/s], ω [rad/s] for each robot
    >>> u.shape
    (7, 2)

Called at every control step with the time t [s] and the measured poses (N, 3), it does all of Algorithm 1:
at the first step of a cycle (t ≥ c δ_execute) it switches to the values negotiated in the last cycle (at its
t_0), applies the goal rule (the next waypoint once the agreed leader is within the arrival radius), builds
the communication graph from the poses, predicts each robot's pose x_0 at the coming t_0 with its own model
(its closed loop under the executed values, stepped at `plant_dt`) and starts the cycle's rounds; every step
runs up to `rounds_per_step` of them (so no single step does a cycle's work: the rounds are spread over the
cycle's steps), and returns each robot's ε-point command from its measured pose under the executed values.
The rounds depend only on what the cycle start fixed (graph, x_0, goal, the seeded message drops), so the
result does not depend on how they are spread; rounds left at the switch run there. The controller never
steps a plant: `sim.simulate` is the plant loop around it.

Events (`SwitchEvent` at every switch: θ, leader estimates, disagreement, team cost; `WaypointEvent` when
the goal advances) go to the callables in `listeners`.

The per-robot form (`RobotController`) is the same code for one robot: cull, predict, neighbours, rounds (on
its local team, `mpc.AgentMPC`), switch and command go through the functions of this module; a runtime node
wraps it with a transport.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc.centralized import solve_centralized
from formation_mpc.errors import UsageError
from formation_mpc.formation import desired_points
from formation_mpc.graph import Graph, build_graph, graph_from_edges, load_edge_list, round_mask
from formation_mpc.mpc import AgentMPC, CycleLog, TeamMPC
from formation_mpc.obstacles import reachable
from formation_mpc.optimality import cycle_gap
from formation_mpc.plant import plant_run, plant_step
from formation_mpc.safety import NeighbourCache, filter_commands, team_filter
from formation_mpc.scenario import Scenario
from formation_mpc.setup import TeamSetup
from formation_mpc.unicycle import step_exact

_T_TOL = 1e-9  # [s] a step at t0 − 1e-9 counts as t0 (times are sums of plant steps)


# ------------------------------------------------------------------------------------------ the control law


def commands(
    setup: TeamSetup,
    team: TeamMPC,
    rows: NDArray[np.int64],
    t: float,
    poses: NDArray[np.float64],
    active: NDArray[np.int64],
    count: NDArray[np.int64],
) -> NDArray[np.float64]:
    """The ε-point commands (K, 2) [v m/s, ω rad/s] of the robots `rows` (K,) of setup at time t [s].

    poses (K, 3) measured; team: their MPC state (row k is robot rows[k]); active, count: their culled
    obstacles. Each robot follows its own executed values (its leader arc since its last switch).
    """
    s = t - np.full(rows.shape[0], team.t_switch)
    # the inputs of the model's closed-loop step (`plant.plant_step`, its step of length 0 moves nobody)
    _, u = plant_step(np.ascontiguousarray(poses, dtype=float), team.leader_exec, team.theta_exec, s, 0.0,
                      setup.tau[rows], setup.limits[rows], setup.obstacles, active, count, setup.mpc.field)  # fmt: skip
    return u


def cull(setup: TeamSetup, rows: NDArray[np.int64], poses: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """(active (K, ·), count (K,)): the obstacles robots `rows` at `poses` (K, 3) can meet this cycle and the
    next horizon (once per cycle)."""
    return reachable(np.ascontiguousarray(poses[:, :2]), setup.reach[rows], setup.obstacles, setup.mpc.field)


def predict(
    setup: TeamSetup,
    team: TeamMPC,
    rows: NDArray[np.int64],
    t: float,
    poses: NDArray[np.float64],
    t0: float,
    active: NDArray[np.int64],
    count: NDArray[np.int64],
) -> NDArray[np.float64]:
    """Step 1a: the poses (K, 3) of robots `rows` at t0, predicted from `poses` at t with their executed values.

    Each robot's own model (its closed loop, `plant.plant_step`) in steps of plant_dt (the last one shorter if
    t0 − t is not a whole number of them); the time since the switch is formed as (t + k dt) − t_switch.
    """
    dt = setup.plant_dt
    span = (t0 - t) / dt
    n_steps = round(span) if abs(span - round(span)) < 1e-6 else math.ceil(span)
    x = np.ascontiguousarray(poses, dtype=float)
    k_rows = rows.shape[0]
    hs = np.array([dt if k < n_steps - 1 or abs(span - round(span)) < 1e-6 else t0 - (t + k * dt)
                   for k in range(n_steps)])  # fmt: skip
    s = np.array([np.full(k_rows, (t + k * dt) - team.t_switch) for k in range(n_steps)]).reshape(n_steps, k_rows)
    return plant_run(x, team.leader_exec, team.theta_exec, s, hs, setup.tau[rows], setup.limits[rows],
                     setup.obstacles, active, count, setup.mpc.field)  # fmt: skip


def team_graph(setup: TeamSetup, positions: NDArray[np.float64], alive: NDArray[np.bool_]) -> Graph:
    """The communication graph of this cycle from the positions (N, 2) [m] at its start (dead agents isolated)."""
    if setup.graph.kind == "file":
        assert setup.graph.file is not None
        edges = load_edge_list(setup.graph.file, setup.n_agents)
        return graph_from_edges(setup.n_agents, edges, alive, drop_probability=setup.graph.drop_probability)
    return build_graph(setup.graph, positions, alive)


def range_neighbours(setup: TeamSetup, me: ArrayLike, peers: dict[int, ArrayLike]) -> list[int]:
    """Ascending ids of the peers (id → position (2,)) one robot at `me` (2,) talks to, for "range" and
    "complete" graphs: the same test as the team's graph (`build_graph` on the local positions)."""
    ids = sorted(peers)
    if setup.graph.kind == "complete":
        return ids
    pts = np.array([np.asarray(me, dtype=float)[:2]] + [np.asarray(peers[j], dtype=float)[:2] for j in ids])
    g = build_graph(setup.graph, pts.reshape(-1, 2))
    return [ids[int(k) - 1] for k in g.nbr[0, : g.deg[0]]]


@dataclass
class GoalRule:
    """The only central act: the goal advances when the agreed leader is within the arrival radius.

    waypoint: the index of the current goal; reached: the last waypoint was reached. `update` takes the
    executed leader positions (K, 2) of the agents that switched (in id order) and decides the next goal.
    """

    waypoints: NDArray[np.float64]
    radius: float
    waypoint: int = 0
    reached: bool = False

    @property
    def goal(self) -> NDArray[np.float64]:
        """The current goal (2,) [m]."""
        return self.waypoints[min(self.waypoint, len(self.waypoints) - 1)]

    def update(self, leader_positions: NDArray[np.float64]) -> bool:
        """Advance after a switch from the leader positions (K, 2) [m]; returns True if the goal changed."""
        lead = np.asarray(leader_positions, dtype=float).reshape(-1, 2)
        if self.reached or not lead.size or np.linalg.norm(lead.mean(axis=0) - self.goal) > self.radius:
            return False
        if self.waypoint == len(self.waypoints) - 1:
            self.reached = True
        else:
            self.waypoint += 1
        return True


@dataclass
class SwitchEvent:
    """A cycle's switch at t_0 (`time`): what the agents switched to (`log`) and the goal of that cycle."""

    cycle: int
    time: float
    log: CycleLog
    goal: NDArray[np.float64]
    waypoint: int
    #: the relative gap of the switched θ to the cycle's centralized optimum (`TeamSetup.check_optimality`)
    optimality_gap: float | None = None


@dataclass
class WaypointEvent:
    """The goal advanced after the switch of `cycle`: the new waypoint index, or `reached` the last one."""

    cycle: int
    time: float
    waypoint: int
    reached: bool


Event = SwitchEvent | WaypointEvent


def _as_setup(task: TeamSetup | Scenario) -> TeamSetup:
    return task if isinstance(task, TeamSetup) else TeamSetup.from_scenario(task)


class FormationController:
    """Algorithm 1 for a team: `step(t, poses)` → commands (N, 2), from measured poses (N, 3).

    task: a `TeamSetup` or a `Scenario`; rounds_per_step: communication rounds run per control step (default:
    all of a cycle's rounds at its first step); setup_rounds: how many fewer the step that begins a cycle runs
    (default 0), as its x_0 prediction, graph and each robot's curvature take about that many rounds' time, so
    that it is not the longest step; free_agreement: the agreement rounds (which roll nothing out) do not count
    against rounds_per_step: they run in the step that ends the gradient rounds (default False); n_cycles:
    cycles to run (default: the scenario's duration), after which (or once the last waypoint is reached) `done`
    is True and the commands are zero.

    >>> ctrl = FormationController(load_scenario("paper-line"), rounds_per_step=2)  # doctest: +SKIP
    >>> ctrl.listeners.append(print)  # doctest: +SKIP
    >>> commands = ctrl.step(t, measured_poses)  # (N, 2) [v m/s, ω rad/s]  # doctest: +SKIP
    """

    def __init__(
        self,
        task: TeamSetup | Scenario,
        *,
        rounds_per_step: int | None = None,
        setup_rounds: int = 0,
        free_agreement: bool = False,
        n_cycles: int | None = None,
    ) -> None:
        setup = _as_setup(task)
        self.setup = setup
        st = setup.mpc
        n = setup.n_agents
        if rounds_per_step is not None and rounds_per_step < 1:
            raise UsageError(f"rounds_per_step must be >= 1, got {rounds_per_step}")
        if setup_rounds < 0:
            raise UsageError(f"setup_rounds must be >= 0, got {setup_rounds}")
        self.rounds_per_step = rounds_per_step or st.rounds
        self.setup_rounds = int(setup_rounds)
        self.free_agreement = bool(free_agreement)
        self.n_cycles = setup.n_cycles if n_cycles is None else int(n_cycles)
        self.rows = np.arange(n, dtype=np.int64)
        self.team = TeamMPC(st, setup.theta0, setup.leader0, n)
        self.rng = np.random.default_rng(setup.seed)
        self.goal_rule = GoalRule(setup.waypoints, setup.waypoint_radius)
        self.alive = np.ones(n, dtype=bool)
        self.listeners: list[Callable[[Event], None]] = []
        self.cycle = -1  # the cycle in progress (−1: not started)
        self.t0 = 0.0  # its switch time
        self.done = False
        self._faults = list(setup.faults)  # in time order
        self._t_exec = np.zeros(n)  # [s] when each agent last switched (a dead agent's values stop there)
        self._goal = self.goal_rule.goal
        self._waypoint = 0
        self._graph: Graph | None = None
        self._rounds_done = 0
        self._active, self._count = cull(setup, self.rows, setup.poses0)
        self._neighbours = NeighbourCache()  # the safety filter's neighbour search, from step to step

    @property
    def waypoint(self) -> int:
        """The index of the goal the team steers to in this cycle."""
        return self._waypoint

    def step(self, t: float, poses: ArrayLike) -> NDArray[np.float64]:
        """The commands (N, 2) [v m/s, ω rad/s] at time t [s] for the measured poses (N, 3) [m, m, rad].

        Times must not decrease. Dead robots (killed by a fault) and a finished task get zero commands.
        """
        x = np.ascontiguousarray(np.asarray(poses, dtype=float).reshape(self.setup.n_agents, 3))
        if not self.done and self.cycle >= 0 and t >= self.t0 - _T_TOL:
            self._switch()
        budget = self.rounds_per_step
        if not self.done and (self.cycle < 0 or self._rounds_done < 0):
            self._begin(t, x)
            budget = max(0, budget - self.setup_rounds)
        if not self.done:
            self._run_rounds(budget)
            u = commands(self.setup, self.team, self.rows, t, x, self._active, self._count)
            u[~self.alive] = 0.0
            if self.setup.safety is not None:  # every robot hears the poses of those within the filter's reach
                u = team_filter(x, u, self.setup.limits, self.setup.safety, self.setup.plant_dt, self.setup.obstacles,
                                self.setup.mpc.field, self._neighbours)  # fmt: skip
            return u
        return np.zeros((self.setup.n_agents, 2))

    def desired_points(self, t: float) -> NDArray[np.float64]:
        """The desired points q_fd (N, 2) [m] each robot's executed values command at time t [s]."""
        team = self.team
        lead = step_exact(team.leader_exec, team.theta_exec[:, 2], team.theta_exec[:, 3], t - self._t_exec)
        return desired_points(self.setup.tau, lead[:, :2], lead[:, 2], team.theta_exec[:, 0], team.theta_exec[:, 1])

    # -- one cycle -----------------------------------------------------------------------------------------

    def _begin(self, t: float, poses: NDArray[np.float64]) -> None:
        su = self.setup
        c = max(self.cycle + 1, math.floor(t / su.mpc.delta_execute + 1e-9))
        self.cycle = c
        self._apply_faults(c)
        self.t0 = su.cycle_start(c + 1)
        self._active, self._count = cull(su, self.rows, poses)
        x0 = predict(su, self.team, self.rows, t, poses, self.t0, self._active, self._count)
        self._graph = team_graph(su, poses[:, :2], self.alive)
        self._goal = self.goal_rule.goal
        self._waypoint = self.goal_rule.waypoint
        self.team.begin_cycle(x0, self.t0, su.tau, su.limits, self._goal, su.obstacles, self._graph.deg)
        self._rounds_done = 0

    def _run_rounds(self, budget: int) -> None:
        st, team, graph = self.setup.mpc, self.team, self._graph
        assert graph is not None
        if self.setup.optimizer == "centralized":
            if self._rounds_done == 0:
                self._centralized()
            self._rounds_done = st.rounds
            return
        end = min(st.rounds, self._rounds_done + budget)
        if self.free_agreement and end >= st.pi_rounds:
            end = st.rounds
        for r in range(self._rounds_done, end):
            team.round(r, graph, round_mask(graph, self.rng, symmetric=team.settings.symmetric_drops), self.alive)
        self._rounds_done = end

    def _centralized(self) -> None:
        """The SciPy reference in place of the rounds: one shared θ and one leader pose for the whole team."""
        su, st, team = self.setup, self.setup.mpc, self.team
        assert team.problem is not None
        leader = team.leader_est[0]
        problem = st.problem(team.problem.x0, leader, su.tau, su.limits, self._goal, su.obstacles, team.theta_exec)
        team.last_problem = problem
        box = team.bounds
        res = solve_centralized(problem, team.theta[0], box[0] if box.ndim == 3 else box, tol=1e-9, max_iter=100)
        team.theta = np.tile(res.theta, (team.n_agents, 1))
        team.leader_est = np.tile(leader, (team.n_agents, 1))
        team.cost = res.cost

    def _switch(self) -> None:
        self._run_rounds(self.setup.mpc.rounds)  # rounds the steps left over
        c, t0 = self.cycle, self.t0
        alive = None if self.alive.all() else self.alive
        box = self.team.bounds
        log = self.team.switch(t0, alive)
        self._t_exec[self.alive] = t0
        if alive is not None:  # a dead agent reports nothing (as a node that is not running)
            log.theta[~alive] = np.nan
            log.leader[~alive] = np.nan
        gap = None
        if self.setup.check_optimality and self.team.last_problem is not None:
            gap = cycle_gap(self.team.last_problem, self.team.theta_exec, box)[0]
        self._emit(SwitchEvent(c, t0, log, self._goal, self._waypoint, gap))
        rule = self.goal_rule
        if rule.update(self.team.leader_exec[self.alive, :2]):
            self._emit(WaypointEvent(c, t0, rule.waypoint, rule.reached))
        self._rounds_done = -1  # the next step begins the next cycle
        if rule.reached or c + 1 >= self.n_cycles:
            self.done = True

    def _emit(self, event: Event) -> None:
        for fn in self.listeners:
            fn(event)

    # -- faults --------------------------------------------------------------------------------------------

    def _apply_faults(self, c: int) -> None:
        """Kills and rejoins due by the start of cycle c take effect (`setup.Fault`): who runs first, then each
        rejoining agent adopts the executed values of the lowest-id agent alive in cycles c − 1 and c."""
        joined = []
        while self._faults and self._faults[0].cycle <= c:
            f = self._faults.pop(0)
            self.alive[f.agent] = f.action == "rejoin"
            if f.action == "rejoin":
                joined.append(f.agent)
        src = self.setup.adopt_source(c) if joined else None
        for i in joined:
            if src is not None and self.alive[i]:
                self.team.join(i, self.team.theta_exec[src], self.team.leader_exec[src])
                self._t_exec[i] = self._t_exec[src]


class RobotController:
    """Algorithm 1 for one robot `agent_id` of the team task `setup`: the controller a runtime node wraps.

    The same steps as `FormationController`, for one row: `begin_cycle` (cull, predict x_0), `neighbours` (the
    team's graph test on the poses heard), `start_rounds` (the rollout problem for the goal, steps for its
    degree), `hear` (a round on the local team), `switch`, and `command` (the ε-point control from the measured
    pose, through the safety filter with the poses of the robots it has heard).
    """

    def __init__(self, setup: TeamSetup, agent_id: int) -> None:
        self.setup = setup
        self.i = int(agent_id)
        self.rows = np.array([self.i], dtype=np.int64)
        self.agent = AgentMPC(setup.mpc, setup.theta0, setup.leader0, agent_id=self.i)
        self._active, self._count = cull(setup, self.rows, setup.poses0[self.rows])
        self.x0 = np.zeros(3)
        self.t0 = setup.cycle_start(1)

    def cull(self, pose: ArrayLike) -> None:
        """Re-select the obstacles this robot at `pose` (3,) can meet this cycle and the next horizon."""
        self._active, self._count = cull(self.setup, self.rows, np.asarray(pose, dtype=float).reshape(1, 3))

    def predict(self, t: float, pose: ArrayLike, t0: float) -> NDArray[np.float64]:
        """This robot's pose (3,) at t0 predicted from `pose` at t with its executed values (its own model)."""
        x = predict(self.setup, self.agent, self.rows, t, np.asarray(pose, dtype=float).reshape(1, 3), t0,
                    self._active, self._count)  # fmt: skip
        return np.asarray(x[0], dtype=float)

    def begin_cycle(self, c: int, t: float, pose: ArrayLike) -> NDArray[np.float64]:
        """Cycle c starting at t from the measured pose (3,): cull the obstacles and predict x_0 at t_0; returns
        x_0 (3,) (what the robot's ROUND messages carry). `start_rounds` follows once the neighbours are known."""
        self.t0 = self.setup.cycle_start(c + 1)
        self.cull(pose)
        self.x0 = self.predict(t, pose, self.t0)
        return self.x0

    def start_rounds(self, waypoint: int, degree: int) -> None:
        """Set up the cycle's rounds: the rollout problem for the goal `waypoint` and the steps for `degree`
        neighbours (the size of this robot's row of the team's graph)."""
        su = self.setup
        goal = su.waypoints[min(waypoint, len(su.waypoints) - 1)]
        self.agent.begin_cycle(self.x0[None, :], self.t0, su.tau[self.rows], su.limits[self.rows], goal, su.obstacles,
                               [degree])  # fmt: skip

    def neighbours(self, pose: ArrayLike, peers: dict[int, ArrayLike]) -> list[int]:
        """Ascending ids of the peers (id → pose or position) this robot at `pose` talks to this cycle."""
        return range_neighbours(self.setup, pose, peers)

    def hear(
        self,
        r: int,
        theta_nbrs: ArrayLike,
        leader_nbrs: ArrayLike,
        owners_nbrs: Sequence[int],
        tracking_nbrs: tuple[ArrayLike, ArrayLike, ArrayLike] | None = None,
    ) -> None:
        """Round r with the neighbours' values heard (ascending ids): `AgentMPC.hear`."""
        self.agent.hear(r, theta_nbrs, leader_nbrs, owners_nbrs, tracking_nbrs)

    def switch(self, t0: float) -> None:
        """Execute the negotiated values from t0 on."""
        self.agent.switch(t0)

    def command(self, t: float, pose: ArrayLike, neighbours: ArrayLike | None = None) -> NDArray[np.float64]:
        """This robot's command (2,) [v m/s, ω rad/s] at time t [s] from its measured pose (3,), through the safety
        filter (if on) with the poses (K, 3) of the robots it has heard (at t)."""
        x = np.asarray(pose, dtype=float).reshape(1, 3)
        u = commands(self.setup, self.agent, self.rows, t, x, self._active, self._count)
        su = self.setup
        if su.safety is not None and neighbours is not None and np.size(neighbours):
            others = np.asarray(neighbours, dtype=float).reshape(-1, 3)
            k = others.shape[0]
            u = filter_commands(x, u, su.limits[self.rows], su.safety, su.plant_dt, others,
                                np.arange(k, dtype=np.int64).reshape(1, k), np.array([k], dtype=np.int64), su.obstacles,
                                su.mpc.field)  # fmt: skip
        return u[0]
