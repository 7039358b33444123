"""Scenario schema (version 1): typed, frozen sections, and their validation from a plain mapping.

A scenario is what one run needs: the world, the agents and their limits, the formation, the virtual
leader's initial parameters, obstacles, waypoints, the MPC, the distributed optimizer, the communication
graph, a seed, and optionally scheduled faults (agents killed and rejoining, `FaultEvent`). Every field has
a documented default (docs/math.md §7) except `waypoints.points` and the three fields of each fault.
Numbers are SI: m, s, rad, m/s, rad/s. `parse_scenario` turns a mapping (from YAML) into a `Scenario`,
raising `ScenarioError` with one line that names the field (dotted path, list indices), the bad value and
what is allowed. The `Scenario` methods give the arrays the simulator uses (offsets τ, limits, ρ, ...).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation_mpc import formation as formation_shapes
from formation_mpc.consensus import STEP_RULES
from formation_mpc.errors import ScenarioError
from formation_mpc.follower import limits_array
from formation_mpc.mpc import AGREEMENT_METHODS, OPTIMIZER_METHODS
from formation_mpc.obstacles import FieldParams

SCHEMA_VERSION = 1

#: The negotiated parameters θ = (Ψ, γ, v_l, ω_l), in this order in every array.
THETA_NAMES = ("Psi", "gamma", "v_l", "omega_l")
#: The cost weights ρ, in this order: obstacle proximity, scaling, formation tracking, heading, goal distance.
RHO_NAMES = ("obstacle", "scale", "formation", "heading", "goal")
#: Formation shapes: the built-ins of formation.py plus explicit offsets.
SHAPE_NAMES = (*formation_shapes.SHAPES, "offsets")
GRAPH_KINDS = ("range", "knn", "complete", "file")
#: What a scheduled fault does to its agent.
FAULT_ACTIONS = ("kill", "rejoin")
DROP_MODELS = ("symmetric", "asymmetric")

#: Largest team a scenario may describe (the built-in scale-demo has 1,000 robots; every agent costs a rollout
#: per round, and the logs grow with the team).
MAX_AGENTS = 10_000
#: Number of agents of formation shapes whose size is fixed.
_FIXED_SIZE = {"gt": 16}
_FIELD_DEFAULTS = FieldParams()


# ----------------------------------------------------------------------------------------------- sections

PerAgent = float | tuple[float, ...]  #: one value for every agent, or one per agent


@dataclass(frozen=True)
class World:
    """Simulated time and arena."""

    duration: float = 60.0  #: max simulated time [s]; the run stops earlier at the last waypoint
    plant_dt: float = 0.01  #: plant integration step [s]
    #: arena walls (xmin, xmax, ymin, ymax) [m]: the avoidance field and the proximity cost keep the robots inside
    #: (walls are obstacles of the `field` section, their surface moved inwards by field.margin); null: none
    bounds: tuple[float, float, float, float] | None = None
    log_every: int = 1  #: record every k-th plant step (large teams: keep run.npz small)
    #: per-robot runtime: epoch time [s] of cycle 0, so nodes started apart (one per robot, `formation-mpc node`)
    #: align their cycles to start_time + c δ_execute; null: given by `node --start-at` or a START line on stdin
    #: (`launch` always hands its nodes its own)
    start_time: float | None = None


@dataclass(frozen=True)
class Wheel:
    """A differential drive's wheels: the robot's (v, ω) turn its wheels at (v ± ω b/2)/r [rad/s], b the axle
    length and r the wheel radius, and each wheel turns at most `max_speed`. The controller scales v and ω
    together until both wheels are within it (as it does for v_max and ω_max), its model and the MPC's rollout
    do the same, and the simulated robots' wheels are clipped to it."""

    radius: float  #: wheel radius r [m]
    axle: float  #: axle length b, the distance between the wheels [m]
    max_speed: float  #: largest wheel speed [rad/s] (the rim then moves at r · max_speed [m/s])


@dataclass(frozen=True)
class Limits:
    """Per-agent controller parameters and input limits; each a number or one number per agent."""

    eps: PerAgent = 0.1  #: ε-point distance [m]
    k_track: PerAgent = 1.5  #: ε-tracking gain of eq. (10) [1/s]
    v_max: PerAgent = 1.0  #: |v| limit [m/s]
    omega_max: PerAgent = 4.0  #: |ω| limit [rad/s]
    #: differential-drive wheel limits {radius, axle, max_speed} of every agent, with or instead of v_max and
    #: omega_max (which then default to what the wheels allow); null: none
    wheel: Wheel | None = None


@dataclass(frozen=True)
class Agents:
    """The team: how many, where they start, their limits."""

    count: int = 7  #: number of agents; defaults to (and must equal) the number of formation offsets
    #: "formation" (on the desired points of the initial leader pose) or one pose (x, y, ψ) [m, m, rad] per agent
    initial: str | tuple[tuple[float, float, float], ...] = "formation"
    #: Gaussian start noise (position std [m], heading std [rad]), drawn with the seed when initial = formation
    initial_noise: tuple[float, float] = (0.0, 0.0)
    limits: Limits = field(default_factory=Limits)


@dataclass(frozen=True)
class Formation:
    """The formation's offsets τ in the leader frame, and the desired scale."""

    shape: str = "line"  #: line | gt | wedge | grid | circle | offsets
    count: int = 7  #: agents of line/wedge/grid/circle; resolved to 16 for gt and to len(offsets) for offsets
    spacing: float = 0.5  #: distance between neighbouring agents [m] (gt: scale = spacing / 0.5)
    offsets: tuple[tuple[float, float], ...] | None = None  #: explicit τ_i (x, y) [m] when shape = offsets
    gamma_desired: float = 1.0  #: γ the scaling cost pulls toward [-]


@dataclass(frozen=True)
class Leader:
    """The virtual leader's initial pose and the initial (or fixed) parameters θ."""

    initial: tuple[float, float, float] = (0.0, 0.0, 0.0)  #: (x, y, ψ_l) [m, m, rad], world frame
    v_l: float = 0.5  #: leader speed [m/s]
    omega_l: float = 0.0  #: leader turn rate [rad/s]
    Psi: float = 0.0  #: formation rotation Ψ [rad]
    gamma: float = 1.0  #: formation scale γ [-]


@dataclass(frozen=True)
class Obstacle:
    """A circular obstacle."""

    center: tuple[float, float]  #: (x, y) [m], world frame
    radius: float  #: [m]


@dataclass(frozen=True)
class ObstacleField:
    """Avoidance field and proximity cost; the fields of obstacles.FieldParams."""

    d_inf: float = _FIELD_DEFAULTS.d_inf  #: width of the field's influence band [m]
    margin: float = _FIELD_DEFAULTS.margin  #: inflation of every obstacle radius [m]
    k_n: float = _FIELD_DEFAULTS.k_n  #: outward share of the field on the surface [-]
    kappa: float = _FIELD_DEFAULTS.kappa  #: width of the smooth sign [-]
    bias: float = _FIELD_DEFAULTS.bias  #: head-on tie-break toward counter-clockwise [-]
    d_cost: float = _FIELD_DEFAULTS.d_cost  #: width of the proximity-cost band [m]


@dataclass(frozen=True)
class Waypoints:
    """The leader's goals, in order; the goal advances when the leader comes within `radius`."""

    points: tuple[tuple[float, float], ...]  #: (x, y) [m], world frame; required, at least one
    radius: float = 1.0  #: arrival radius [m]


@dataclass(frozen=True)
class Weights:
    """Cost weights ρ (docs/math.md §3)."""

    obstacle: float = 1.0  #: ρ_1, obstacle proximity
    scale: float = 1.0  #: ρ_2, ½(γ − γ_desired)²
    formation: float = 1.0  #: ρ_3, ½‖q_f(T) − q_fd(T)‖²
    heading: float = 1.0  #: ρ_4, leader heading toward the goal
    goal: float = 0.0  #: ρ_5, ½‖q_l(T) − q_goal‖² (paper's footnote 3)


@dataclass(frozen=True)
class ParamBounds:
    """Box bounds (lo, hi) on each negotiated parameter."""

    Psi: tuple[float, float] = (-math.pi, math.pi)  #: [rad]
    gamma: tuple[float, float] = (0.3, 2.0)  #: [-], lo > 0
    v_l: tuple[float, float] = (0.0, 1.0)  #: [m/s]
    omega_l: tuple[float, float] = (-1.0, 1.0)  #: [rad/s]


@dataclass(frozen=True)
class ChangeWeights:
    """Weights w_c of the change term ½ Σ_c w_c (θ_c − θ̄_c)² per agent, θ̄ the executed values (an addition to
    the paper; all 0 gives the paper's per-cycle problem). 1/√w_c is the change of θ_c in one cycle that costs
    ½, as much as the heading term of a leader turned 60° away from its goal."""

    Psi: float = 10.0  #: [1/rad²]
    gamma: float = 10.0  #: [-]
    v_l: float = 2.0  #: [s²/m²]
    omega_l: float = 20.0  #: [s²/rad²]


@dataclass(frozen=True)
class MPC:
    """Behavior-based MPC: horizon, rollout step, execution period, costs and free parameters."""

    horizon: float = 4.0  #: T [s]
    dt: float = 0.05  #: rollout step [s]; must divide the horizon
    delta_execute: float = 0.4  #: δ_execute [s]: cycle length; a whole number of plant steps, at most T
    weights: Weights = field(default_factory=Weights)
    free: tuple[str, ...] = ("Psi", "gamma", "omega_l")  #: negotiated components of θ; the rest stay fixed
    bounds: ParamBounds = field(default_factory=ParamBounds)
    #: the change term's weights (keeps the per-cycle optimum near what the team executes)
    change_weights: ChangeWeights = field(default_factory=ChangeWeights)
    #: δ [m] of the pseudo-Huber form of the formation and goal terms (quadratic within δ, linear beyond;
    #: bounds their gradients); 0: the paper's squared form
    robust_scale: float = 0.5
    #: max norm of an agent's gradient ∇J_i; null: none. A bound that binds moves the optimizer's fixed point
    #: off the team optimum (Σ_i clip(∇J_i) = 0 instead of Σ_i ∇J_i = 0)
    gradient_clip: float | None = None
    #: tighten |ω_l| and limit how fast Ψ and γ may change per cycle so that every agent's desired motion
    #: stays within its own v_max and ω_max (needed by large formations; see sim.speed_feasible_limits)
    speed_feasible: bool = False


@dataclass(frozen=True)
class StepMax:
    """The largest change of each θ component in one round of the tracking step rule (a trust region: far from
    its optimum a robot's tracked Newton model is only a model)."""

    Psi: float = 0.2  #: [rad]
    gamma: float = 0.2  #: [-]
    v_l: float = 0.2  #: [m/s]
    omega_l: float = 0.1  #: [rad/s]


@dataclass(frozen=True)
class Optimizer:
    """The distributed optimizer (docs/math.md §4): tracked Newton steps or the paper's PI steps
    (`step_rule`), or the centralized SciPy reference."""

    method: str = "pi"  #: pi (distributed, the rounds of `step_rule`) | centralized
    k_G: float = 1.0  #: gradient gain [-]
    k_P: float = 2.5  #: proportional consensus gain [-]
    k_I: float = 1.5  #: integral consensus gain [-]
    #: how a round steps θ: tracking (a Newton step on the team's gradient and curvature, which each robot
    #: tracks by averaging with its neighbours; an addition to the paper) | jacobi (the paper's PI dynamics,
    #: per-agent, per-component steps from the agent's own curvature and degree) | fixed (the PI dynamics with
    #: one step α = `step` for θ and z, the plain Euler step)
    step_rule: str = "tracking"
    damping: float = 0.5  #: β of the jacobi rule, in (0, 1]: the fraction of the diagonal-Newton step taken
    #: β of the tracking rule, in (0, 1]: the fraction of the tracked Newton step taken
    tracking_damping: float = 0.3
    #: the smallest curvature a tracking step assumes per robot [cost per unit of θ_c squared]: it bounds the
    #: step where the tracked curvature is small or not yet averaged
    curvature_floor: float = 10.0
    #: the largest change of each θ component in one tracking round (a longer Newton step is shortened as a
    #: whole, keeping its direction)
    step_max: StepMax = field(default_factory=lambda: StepMax())
    #: in (0, 1]: a robot's tracking steps are scaled by this after one overshoots (the tracked team gradient
    #: turns against the step), and grow back by 2× per round without one; 1 turns the safeguard off
    overshoot_shrink: float = 0.5
    step: float = 0.01  #: α of the fixed rule, integration step per communication round [s]
    rounds: int = 40  #: communication rounds per MPC cycle
    agreement_rounds: int = 10  #: of those, the last ones that only agree on θ and the leader pose (no gradient)
    agreement: str = "average"  #: how: average (local averaging) | flood (adopt the lowest id heard, exact)
    consensus_gain: float = 1.0  #: leader-pose consensus gain per round [-]


@dataclass(frozen=True)
class GraphSettings:
    """Who talks to whom; the fields of graph.GraphSpec."""

    kind: str = "range"  #: range | knn | complete | file
    range: float = 2.0  #: communication range [m] (kind = range)
    k: int = 6  #: neighbours per agent (kind = knn)
    file: str | None = None  #: edge-list file (kind = file); relative paths resolve from the scenario file
    drop_probability: float = 0.0  #: probability that one message is lost, in [0, 1)
    #: how the simulator loses messages: symmetric (both directions of a link in a round together, which keeps
    #: the PI integrals summing to zero and the fixed point on the team optimum) | asymmetric (each direction on
    #: its own, as a real network does; measured: the agreed θ moves 0.008–0.025 off the optimum at p = 0.3)
    drop_model: str = "symmetric"


@dataclass(frozen=True)
class FaultEvent:
    """One entry of `faults`: at `time` agent `agent` is killed or rejoins.

    A fault takes effect at the first cycle start (t = c · mpc.delta_execute) at or after `time`. A killed agent
    stops planning and moving (its robot stands where it is, still an obstacle to the others) and is no longer
    heard; a rejoining one restarts with a zero integral and the executed θ and leader pose of the lowest-id
    agent that runs on from the cycle before (what `formation-mpc node --rejoin` adopts), then negotiates
    again. Events apply in the order of their times (list order among equal times).
    """

    time: float  #: [s], >= 0 and at most the last cycle start of the run
    agent: int  #: the agent's index, 0 .. agents.count − 1
    action: str  #: kill | rejoin


@dataclass(frozen=True)
class Safety:
    """Robot-to-robot collision avoidance, distributed: every control step each robot limits its speed v (keeping ω,
    or after turning its command around them with `steer`) so that it closes on no robot it has heard faster than a
    barrier allows (`formation_mpc.safety`), and the MPC cost keeps the planned formation from shrinking below
    1.5 × min_distance. Two robots that start at least min_distance apart then stay so in the simulator (exact
    poses, the exact unicycle); in the runtime the robots use the POSE messages they heard, moved on the sender's
    last command to the present."""

    enabled: bool = True  #: false: no filter and no separation term (the paper's controller)
    #: true: the filter also turns robots around the robots they close on (two that meet head on pass instead of
    #: stopping nose to nose); false: it only limits their speed, keeping ω
    steer: bool = False
    radius: float = 0.05  #: the robots' body radius [m]
    #: the least distance between two robots' centres [m], at least 2 × radius; null: 2 × radius
    min_distance: float | None = None
    #: the barrier's rate α [1/s]: a robot may close the gap beyond min_distance by at most a fraction α · dt per
    #: plant step (half of it each); larger lets robots approach faster, α · world.plant_dt must be <= 1
    gain: float = 20.0
    #: ρ_s, the weight of the MPC's separation term ½ max(0, 1 − (γ‖τ_i − τ_j‖ − D)/(D/2))² per formation
    #: neighbour (D = min_distance); 0: no term
    weight: float = 1.0

    @property
    def distance(self) -> float:
        """The minimum centre distance D [m] the filter keeps (min_distance, or 2 × radius)."""
        return 2.0 * self.radius if self.min_distance is None else self.min_distance


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A fully resolved, validated scenario. Build with `parse_scenario` / `load_scenario`, change with `replace`."""

    schema_version: int = SCHEMA_VERSION
    name: str = "scenario"
    description: str = ""
    seed: int = 0  #: seeds the start noise and message drops
    world: World = dataclasses.field(default_factory=World)
    agents: Agents = dataclasses.field(default_factory=Agents)
    formation: Formation = dataclasses.field(default_factory=Formation)
    leader: Leader = dataclasses.field(default_factory=Leader)
    obstacles: tuple[Obstacle, ...] = ()
    field: ObstacleField = dataclasses.field(default_factory=ObstacleField)
    waypoints: Waypoints
    mpc: MPC = dataclasses.field(default_factory=MPC)
    optimizer: Optimizer = dataclasses.field(default_factory=Optimizer)
    graph: GraphSettings = dataclasses.field(default_factory=GraphSettings)
    safety: Safety = dataclasses.field(default_factory=Safety)
    #: scheduled kills and rejoins of agents, e.g. [{time: 2.0, agent: 3, action: kill}] (see `FaultEvent`)
    faults: tuple[FaultEvent, ...] = ()

    @property
    def n_agents(self) -> int:
        """Number of agents N."""
        return self.agents.count

    def offsets(self) -> NDArray[np.float64]:
        """Formation offsets τ, shape (N, 2) [m], leader frame."""
        return _offsets(self.formation)

    def limits(self) -> NDArray[np.float64]:
        """Per-agent limits, shape (N, 6): [ε m, k_track 1/s, v_max m/s, ω_max rad/s, wheel rim speed m/s, b/2 m]
        (follower.limits_array). With wheels, v_max and ω_max are at most what the wheels allow (r ω_w, 2 r ω_w / b);
        without, the wheel speed is inf."""
        lim = self.agents.limits
        if lim.wheel is None:
            return limits_array(lim.eps, lim.k_track, lim.v_max, lim.omega_max, self.n_agents)
        rim = lim.wheel.radius * lim.wheel.max_speed
        half = 0.5 * lim.wheel.axle
        v_max = np.minimum(np.asarray(lim.v_max, dtype=float), rim)
        omega_max = np.minimum(np.asarray(lim.omega_max, dtype=float), rim / half)
        return limits_array(lim.eps, lim.k_track, v_max, omega_max, self.n_agents, rim, half)

    def field_params(self) -> FieldParams:
        """The obstacle field's and proximity cost's parameters, with the arena's walls (world.bounds) if set."""
        params = FieldParams(**dataclasses.asdict(self.field))
        if self.world.bounds is None:
            return params
        xmin, xmax, ymin, ymax = self.world.bounds
        return params._replace(xmin=xmin, xmax=xmax, ymin=ymin, ymax=ymax)

    def obstacles_array(self) -> NDArray[np.float64]:
        """Obstacles, shape (M, 3): rows [x, y, r] [m], world frame; M = 0 allowed."""
        rows = [(*o.center, o.radius) for o in self.obstacles]
        return np.ascontiguousarray(np.asarray(rows, dtype=float).reshape(-1, 3))

    def waypoints_array(self) -> NDArray[np.float64]:
        """Waypoints, shape (W, 2) [m], world frame, in visiting order."""
        return np.asarray(self.waypoints.points, dtype=float).reshape(-1, 2)

    def rho(self) -> NDArray[np.float64]:
        """Cost weights ρ, shape (5,): (obstacle, scale, formation, heading, goal)."""
        return np.array([getattr(self.mpc.weights, n) for n in RHO_NAMES], dtype=float)

    def free_mask(self) -> NDArray[np.bool_]:
        """Which of θ = (Ψ, γ, v_l, ω_l) are negotiated, shape (4,) bool."""
        return np.array([n in self.mpc.free for n in THETA_NAMES], dtype=bool)

    def change_weight_array(self) -> NDArray[np.float64]:
        """Weights w of the change term for θ = (Ψ, γ, v_l, ω_l), shape (4,)."""
        return np.array([getattr(self.mpc.change_weights, n) for n in THETA_NAMES], dtype=float)

    def bounds_array(self) -> NDArray[np.float64]:
        """Bounds on θ = (Ψ, γ, v_l, ω_l), shape (4, 2): columns lo, hi [rad, -, m/s, rad/s]."""
        return np.array([getattr(self.mpc.bounds, n) for n in THETA_NAMES], dtype=float)

    def theta0(self) -> NDArray[np.float64]:
        """Initial θ = (Ψ, γ, v_l, ω_l), shape (4,), from the leader section; fixed components keep these values."""
        return np.array([getattr(self.leader, n) for n in THETA_NAMES], dtype=float)

    def leader_pose0(self) -> NDArray[np.float64]:
        """Initial leader pose (x, y, ψ_l), shape (3,) [m, m, rad], world frame."""
        return np.array(self.leader.initial, dtype=float)

    def nominal_poses(self) -> NDArray[np.float64]:
        """Start poses without noise, shape (N, 3) [m, m, rad], world frame.

        With initial = formation: the desired points (eq. 1) of the initial leader pose under the initial Ψ and
        γ, each agent heading along ψ_l. Otherwise the listed poses.
        """
        if isinstance(self.agents.initial, str):
            x, y, psi_l = self.leader.initial
            q = formation_shapes.desired_points(self.offsets(), (x, y), psi_l, self.leader.Psi, self.leader.gamma)
            return np.concatenate([q, np.full((self.n_agents, 1), psi_l)], axis=1)
        return np.asarray(self.agents.initial, dtype=float).reshape(-1, 3)

    def initial_poses(self, rng: np.random.Generator | None = None) -> NDArray[np.float64]:
        """Start poses, shape (N, 3) [m, m, rad], world frame: `nominal_poses` plus the start noise.

        The noise (initial = formation only) is drawn from `rng`, default `np.random.default_rng(seed)`.
        """
        poses = self.nominal_poses()
        if isinstance(self.agents.initial, str):
            std_q, std_psi = self.agents.initial_noise
            rng = np.random.default_rng(self.seed) if rng is None else rng
            noise = rng.standard_normal((self.n_agents, 3)) * np.array([std_q, std_q, std_psi])
            poses = poses + noise
        return poses

    def to_dict(self) -> dict[str, Any]:
        """The fully resolved scenario as plain data (dicts, lists, numbers, strings, None): YAML/JSON-ready.

        `parse_scenario(s.to_dict()) == s`.
        """
        out = _plain(self)
        assert isinstance(out, dict)
        return out

    def replace(self, **changes: Any) -> Scenario:
        """A copy with top-level fields replaced (sections as dataclasses), validated again."""
        return parse_scenario(dataclasses.replace(self, **changes).to_dict())


def _plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple | list):
        return [_plain(v) for v in obj]
    return obj


def _offsets(form: Formation) -> NDArray[np.float64]:
    if form.shape == "offsets":
        assert form.offsets is not None
        return formation_shapes.explicit(form.offsets)
    return formation_shapes.shape(form.shape, form.count, form.spacing)


# --------------------------------------------------------------------------------------------- validation

_MISSING: Any = object()


def show(value: Any, limit: int = 80) -> str:
    """A value as a short one-line YAML-like string, for error messages.

    The cost is bounded by `limit`, whatever the value: rendering stops once the text is longer than the limit
    (a YAML alias tree that expands to billions of values, a 10 MB string or a 5,000-digit integer renders in
    microseconds), and nesting deeper than 20 shows as "...".
    """
    parts: list[str] = []
    budget = [limit + 1]

    def emit(text: str) -> None:
        parts.append(text)
        budget[0] -= len(text)

    def walk(v: Any, depth: int) -> None:
        if budget[0] <= 0:
            return
        if depth > 20:
            emit("...")
        elif v is None:
            emit("null")
        elif isinstance(v, bool):
            emit("true" if v else "false")
        elif isinstance(v, str):
            emit(repr(v[: budget[0] + 2]))
        elif isinstance(v, int) and v.bit_length() > 4000:  # str() of it is slow, and refused past 4300 digits
            emit(f"<an integer of about {int(v.bit_length() * 0.30103) + 1} digits>")
        elif isinstance(v, Mapping):
            emit("{")
            for k, (key, item) in enumerate(v.items()):
                if budget[0] <= 0:
                    break
                if k:
                    emit(", ")
                if isinstance(key, str):
                    emit(key[: budget[0] + 1])
                else:
                    walk(key, depth + 1)
                emit(": ")
                walk(item, depth + 1)
            emit("}")
        elif isinstance(v, list | tuple):
            emit("[")
            for k, item in enumerate(v):
                if budget[0] <= 0:
                    break
                if k:
                    emit(", ")
                walk(item, depth + 1)
            emit("]")
        else:
            emit(repr(v)[: budget[0] + 1])

    walk(value, 0)
    text = " ".join("".join(parts).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _fail(path: str, value: Any, allowed: str) -> ScenarioError:
    return ScenarioError(f"{path} = {show(value)}: {allowed}", path)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _suggest(word: str, choices: Sequence[str], cutoff: float = 0.6) -> str | None:
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=cutoff)
    return close[0] if close else None


def _sections() -> dict[str, type]:
    """Every mapping of the schema by its dotted path ("" for the top level, "obstacles[i]" for an obstacle)."""
    return {
        "": Scenario,
        "world": World,
        "agents": Agents,
        "agents.limits": Limits,
        "agents.limits.wheel": Wheel,
        "formation": Formation,
        "leader": Leader,
        "obstacles[i]": Obstacle,
        "field": ObstacleField,
        "waypoints": Waypoints,
        "mpc": MPC,
        "mpc.weights": Weights,
        "mpc.change_weights": ChangeWeights,
        "mpc.bounds": ParamBounds,
        "optimizer": Optimizer,
        "optimizer.step_max": StepMax,
        "graph": GraphSettings,
        "safety": Safety,
        "faults[i]": FaultEvent,
    }


def _unknown_key(path: str, key: str, known: Sequence[str]) -> ScenarioError:
    """The error for `key` in the mapping at `path`: a near sibling, else the same key in another section."""
    full = _join(path, key)
    near = _suggest(key, known, cutoff=0.8)
    elsewhere = [_join(p, key) for p, cls in _sections().items() if key in (f.name for f in dataclasses.fields(cls))]
    if near is not None:
        hint = f"did you mean '{_join(path, near)}'?"
    elif elsewhere:
        hint = "did you mean " + " or ".join(f"'{e}'" for e in elsewhere[:2]) + "?"
    elif (near := _suggest(key, known)) is not None:
        hint = f"did you mean '{_join(path, near)}'?"
    else:
        hint = f"known keys: {', '.join(known)}"
    return ScenarioError(f"unknown key '{full}'; {hint}", full)


class _Section:
    """A mapping being read: checks unknown keys up front and hands out values with their dotted paths."""

    def __init__(self, raw: Any, path: str, cls: type) -> None:
        if raw is None:
            raw = {}
        if not isinstance(raw, Mapping):
            what = path or "the scenario"
            raise ScenarioError(f"{what} = {show(raw)}: must be a mapping of keys to values", path or None)
        known = [f.name for f in dataclasses.fields(cls)]
        for key in raw:
            if key not in known:
                raise _unknown_key(path, str(key), known)
        self.raw, self.path, self.cls = raw, path, cls

    def has(self, key: str) -> bool:
        return key in self.raw and self.raw[key] is not None

    def path_of(self, key: str) -> str:
        return _join(self.path, key)

    def default(self, key: str) -> Any:
        f = next(f for f in dataclasses.fields(self.cls) if f.name == key)
        if f.default is not dataclasses.MISSING:
            return f.default
        if f.default_factory is not dataclasses.MISSING:
            return f.default_factory()
        return _MISSING

    def get(self, key: str) -> Any:
        """The raw value, or the field's default when absent or null; _MISSING for a required field."""
        return self.raw[key] if self.has(key) else self.default(key)

    def number(self, key: str, **rule: float) -> float:
        return number(self.get(key), self.path_of(key), **rule)


def number(
    value: Any,
    path: str,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
) -> float:
    """`value` as a finite float within the given bounds, else ScenarioError naming `path`."""
    parts = [f"> {gt:g}" if gt is not None else "", f">= {ge:g}" if ge is not None else ""]
    parts += [f"< {lt:g}" if lt is not None else "", f"<= {le:g}" if le is not None else ""]
    rule = " and ".join(p for p in parts if p)
    allowed = f"must be a number {rule}".rstrip() if rule else "must be a number"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(path, value, allowed)
    try:
        x = float(value)
    except OverflowError:  # an integer beyond the float range
        x = math.inf
    if not math.isfinite(x):
        raise _fail(path, value, f"must be a finite number{' ' + rule if rule else ''}")
    bad = (gt is not None and not x > gt) or (ge is not None and not x >= ge)
    bad = bad or (lt is not None and not x < lt) or (le is not None and not x <= le)
    if bad:
        raise _fail(path, value, allowed)
    return x


def boolean(value: Any, path: str) -> bool:
    """A YAML boolean (true/false)."""
    if not isinstance(value, bool):
        raise _fail(path, value, "must be true or false")
    return value


def integer(value: Any, path: str, *, ge: int | None = None) -> int:
    """`value` as an int (not a bool, not a float) >= ge, else ScenarioError naming `path`."""
    allowed = f"must be an integer >= {ge}" if ge is not None else "must be an integer"
    if isinstance(value, bool) or not isinstance(value, int) or (ge is not None and value < ge):
        raise _fail(path, value, allowed)
    if abs(value) >= 2**63:
        raise _fail(path, value, f"{allowed} and below 2^63")
    return int(value)


def string(value: Any, path: str) -> str:
    """`value` as a str, else ScenarioError naming `path`."""
    if not isinstance(value, str):
        raise _fail(path, value, "must be a string")
    return value


def choice(value: Any, path: str, choices: Sequence[str]) -> str:
    """`value` if it is one of `choices`, else ScenarioError listing them (and the nearest one)."""
    if not isinstance(value, str) or value not in choices:
        near = _suggest(value, choices) if isinstance(value, str) else None
        hint = f"; did you mean '{near}'?" if near else ""
        raise _fail(path, value, f"must be one of {', '.join(choices)}{hint}")
    return value


def a_list(value: Any, path: str, what: str) -> list[Any]:
    """`value` if it is a list, else ScenarioError saying it must be a list of `what`."""
    if not isinstance(value, list | tuple):
        raise _fail(path, value, f"must be a list of {what}")
    return list(value)


def vector(value: Any, path: str, names: Sequence[str]) -> tuple[float, ...]:
    """`value` as a tuple of len(names) finite numbers (e.g. names = x, y), else ScenarioError."""
    what = f"[{', '.join(names)}]"
    ok = isinstance(value, list | tuple) and len(value) == len(names)
    ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    if not ok:
        raise _fail(path, value, f"must be a list {what} of finite numbers")
    return tuple(float(v) for v in value)


def pair(value: Any, path: str, names: tuple[str, str] = ("x", "y")) -> tuple[float, float]:
    """`value` as a pair of finite numbers, else ScenarioError naming `path` and the pair's meaning."""
    a, b = vector(value, path, names)
    return a, b


def pose(value: Any, path: str) -> tuple[float, float, float]:
    """`value` as a pose [x, y, psi] of finite numbers, else ScenarioError naming `path`."""
    x, y, psi = vector(value, path, ("x", "y", "psi"))
    return x, y, psi


def _interval(value: Any, path: str) -> tuple[float, float]:
    lo, hi = pair(value, path, ("lo", "hi"))
    if lo > hi:
        raise _fail(path, value, "lo must be <= hi")
    return lo, hi


def _per_agent(value: Any, path: str, n: int) -> PerAgent:
    if isinstance(value, list | tuple):
        if len(value) != n:
            allowed = f"must be a number or a list of {n} numbers (one per agent), got {len(value)}"
            raise _fail(path, value, allowed)
        return tuple(number(v, f"{path}[{i}]", gt=0.0) for i, v in enumerate(value))
    return number(value, path, gt=0.0)


def _whole_steps(total: float, step: float) -> bool:
    k = total / step
    return abs(k - round(k)) <= 1e-9 * max(1.0, k)


# ------------------------------------------------------------------------------------------------ parsing


def parse_scenario(raw: Any, *, name: str | None = None, base_dir: str | Path | None = None) -> Scenario:
    """A validated Scenario from a mapping (the YAML document), or ScenarioError (one line) on any bad field.

    name: default for `name` when the mapping has none (e.g. the file's stem). base_dir: folder that relative
    `graph.file` paths resolve from (the scenario file's folder; default the working directory).
    """
    top = _Section(raw, "", Scenario)
    version = top.get("schema_version")
    if isinstance(version, bool) or version != SCHEMA_VERSION:
        raise _fail("schema_version", version, f"must be {SCHEMA_VERSION} (the schema this formation-mpc reads)")
    scenario_name = string(top.raw["name"], "name") if top.has("name") else (name or top.default("name"))
    if not scenario_name.strip():
        raise _fail("name", scenario_name, "must be a non-empty string")
    description = string(top.get("description"), "description")
    seed = integer(top.get("seed"), "seed", ge=0)

    world = _world(top.raw.get("world"))
    form = _formation(top.raw.get("formation"))
    n = form.count
    agents = _agents(top.raw.get("agents"), n)
    leader = _leader(top.raw.get("leader"))
    obstacles = _obstacles(top.raw.get("obstacles"))
    obstacle_field = _field(top.raw.get("field"))
    waypoints = _waypoints(top.raw.get("waypoints"))
    mpc = _mpc(top.raw.get("mpc"), world)
    optimizer = _optimizer(top.raw.get("optimizer"))
    graph = _graph(top.raw.get("graph"), base_dir)
    safety = _safety(top.raw.get("safety"), world)
    faults = _faults(top.raw.get("faults"), agents.count, world, mpc)

    scenario = Scenario(
        schema_version=SCHEMA_VERSION,
        name=scenario_name,
        description=description,
        seed=seed,
        world=world,
        agents=agents,
        formation=form,
        leader=leader,
        obstacles=obstacles,
        field=obstacle_field,
        waypoints=waypoints,
        mpc=mpc,
        optimizer=optimizer,
        graph=graph,
        safety=safety,
        faults=faults,
    )
    _check_together(scenario)
    return scenario


def _world(raw: Any) -> World:
    s = _Section(raw, "world", World)
    bounds = None
    if s.has("bounds"):
        path = s.path_of("bounds")
        xmin, xmax, ymin, ymax = vector(s.raw["bounds"], path, ("xmin", "xmax", "ymin", "ymax"))
        if not (xmin < xmax and ymin < ymax):
            raise _fail(path, s.raw["bounds"], "must be [xmin, xmax, ymin, ymax] with xmin < xmax and ymin < ymax")
        bounds = (xmin, xmax, ymin, ymax)
    return World(
        duration=s.number("duration", gt=0.0),
        plant_dt=s.number("plant_dt", gt=0.0),
        bounds=bounds,
        log_every=integer(s.get("log_every"), s.path_of("log_every"), ge=1),
        start_time=None if s.get("start_time") is None else s.number("start_time", gt=0.0),
    )


def _formation(raw: Any) -> Formation:
    s = _Section(raw, "formation", Formation)
    shape = choice(s.get("shape"), s.path_of("shape"), SHAPE_NAMES)
    spacing = s.number("spacing", gt=0.0)
    gamma_desired = s.number("gamma_desired", gt=0.0)
    count_path = s.path_of("count")
    count = integer(s.raw["count"], count_path, ge=1) if s.has("count") else None
    if count is not None and count > MAX_AGENTS:
        raise _fail(count_path, count, f"is more than the {MAX_AGENTS} agents a scenario may have (schema.MAX_AGENTS)")
    offsets = None
    if shape == "offsets":
        if not s.has("offsets"):
            raise ScenarioError(
                "formation.offsets is required when formation.shape = offsets: give [[x, y], ...]", "formation.offsets"
            )
        path = s.path_of("offsets")
        rows = a_list(s.raw["offsets"], path, "points [x, y]")
        if len(rows) > MAX_AGENTS:
            raise _fail(path, rows, f"has {len(rows)} points, more than the {MAX_AGENTS} agents allowed")
        if not rows:
            raise _fail(path, rows, "must be a non-empty list of points [x, y] (an empty formation has no agents)")
        offsets = tuple(pair(r, f"{path}[{i}]") for i, r in enumerate(rows))
        pts = np.asarray(offsets)
        dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.diag(np.full(len(pts), np.inf))
        if np.any(dist < 1e-9):
            i, j = (int(k) for k in np.argwhere(dist < 1e-9)[0])
            raise _fail(
                path, rows, f"agents {i} and {j} share the point {show(list(offsets[i]))}; give distinct points"
            )
        if count is not None and count != len(offsets):
            raise _fail(count_path, count, f"must equal the number of formation.offsets ({len(offsets)}) or be omitted")
        count = len(offsets)
    else:
        if s.has("offsets"):
            raise _fail(s.path_of("offsets"), s.raw["offsets"], "is only used with formation.shape = offsets")
        if shape in _FIXED_SIZE:
            fixed = _FIXED_SIZE[shape]
            if count is not None and count != fixed:
                raise _fail(count_path, count, f"shape {shape} has {fixed} agents; omit count or set it to {fixed}")
            count = fixed
        elif count is None:
            count = s.default("count")
    assert count is not None
    return Formation(shape=shape, count=count, spacing=spacing, offsets=offsets, gamma_desired=gamma_desired)


def _agents(raw: Any, n_offsets: int) -> Agents:
    s = _Section(raw, "agents", Agents)
    count = n_offsets
    if s.has("count"):
        count = integer(s.raw["count"], s.path_of("count"), ge=1)
        if count > MAX_AGENTS:
            raise _fail(s.path_of("count"), count, f"is more than the {MAX_AGENTS} agents a scenario may have")
        if count != n_offsets:
            raise _fail(s.path_of("count"), count, f"must equal the number of formation offsets ({n_offsets})")
    path = s.path_of("initial")
    initial_raw = s.get("initial")
    initial: str | tuple[tuple[float, float, float], ...]
    allowed = f"must be 'formation' or a list of {count} poses [x, y, psi] (one per agent)"
    if isinstance(initial_raw, str):
        if initial_raw != "formation":
            raise _fail(path, initial_raw, allowed)
        initial = initial_raw
    else:
        if not isinstance(initial_raw, list | tuple):
            raise _fail(path, initial_raw, allowed)
        rows = list(initial_raw)
        if len(rows) != count:
            raise _fail(path, initial_raw, f"{allowed}, got {len(rows)}")
        initial = tuple(pose(r, f"{path}[{i}]") for i, r in enumerate(rows))
    noise_path = s.path_of("initial_noise")
    noise = pair(s.get("initial_noise"), noise_path, ("position std", "heading std"))
    if min(noise) < 0.0:
        raise _fail(noise_path, list(noise), "standard deviations must be >= 0")
    ls = _Section(s.raw.get("limits"), "agents.limits", Limits)
    limits = Limits(
        **{k: _per_agent(ls.get(k), ls.path_of(k), count) for k in ("eps", "k_track", "v_max", "omega_max")},
        wheel=_wheel(ls.raw.get("wheel")) if ls.has("wheel") else None,
    )
    return Agents(count=count, initial=initial, initial_noise=noise, limits=limits)


def _wheel(raw: Any) -> Wheel:
    s = _Section(raw, "agents.limits.wheel", Wheel)
    for key in ("radius", "axle", "max_speed"):
        if not s.has(key):
            raise ScenarioError(f"{s.path_of(key)} is required: give {{radius: m, axle: m, max_speed: rad/s}}",
                                s.path_of(key))  # fmt: skip
    return Wheel(radius=s.number("radius", gt=0.0), axle=s.number("axle", gt=0.0),
                 max_speed=s.number("max_speed", gt=0.0))  # fmt: skip


def _leader(raw: Any) -> Leader:
    s = _Section(raw, "leader", Leader)
    return Leader(
        initial=pose(s.get("initial"), s.path_of("initial")),
        v_l=s.number("v_l"),
        omega_l=s.number("omega_l"),
        Psi=s.number("Psi"),
        gamma=s.number("gamma", gt=0.0),
    )


def _obstacles(raw: Any) -> tuple[Obstacle, ...]:
    if raw is None:
        return ()
    rows = a_list(raw, "obstacles", "{center: [x, y], radius: r}")
    out = []
    for i, row in enumerate(rows):
        s = _Section(row, f"obstacles[{i}]", Obstacle)
        for key in ("center", "radius"):
            if not s.has(key):
                raise ScenarioError(f"{s.path_of(key)} is required: give {{center: [x, y], radius: r}}", s.path_of(key))
        center = pair(s.raw["center"], s.path_of("center"))
        out.append(Obstacle(center=center, radius=s.number("radius", gt=0.0)))
    return tuple(out)


def _field(raw: Any) -> ObstacleField:
    s = _Section(raw, "field", ObstacleField)
    return ObstacleField(
        d_inf=s.number("d_inf", gt=0.0),
        margin=s.number("margin", ge=0.0),
        k_n=s.number("k_n", gt=0.0),
        kappa=s.number("kappa", gt=0.0),
        bias=s.number("bias"),
        d_cost=s.number("d_cost", gt=0.0),
    )


def _waypoints(raw: Any) -> Waypoints:
    s = _Section(raw, "waypoints", Waypoints)
    path = s.path_of("points")
    if not s.has("points"):
        raise ScenarioError(f"{path} is required: give the leader's goals as [[x, y], ...]", path)
    rows = a_list(s.raw["points"], path, "points [x, y]")
    if not rows:
        raise _fail(path, rows, "must be a non-empty list of points [x, y]")
    points = tuple(pair(r, f"{path}[{i}]") for i, r in enumerate(rows))
    return Waypoints(points=points, radius=s.number("radius", gt=0.0))


def _mpc(raw: Any, world: World) -> MPC:
    s = _Section(raw, "mpc", MPC)
    horizon = s.number("horizon", gt=0.0)
    dt = s.number("dt", gt=0.0, le=horizon)
    if not _whole_steps(horizon, dt):
        raise _fail("mpc.dt", dt, f"must divide mpc.horizon = {horizon:g} into a whole number of steps")
    delta = s.number("delta_execute", gt=0.0, le=horizon)
    if not _whole_steps(delta, world.plant_dt):
        raise _fail("mpc.delta_execute", delta, f"must be a whole number of world.plant_dt = {world.plant_dt:g} steps")

    ws = _Section(s.raw.get("weights"), "mpc.weights", Weights)
    weights = Weights(**{k: ws.number(k, ge=0.0) for k in RHO_NAMES})

    free_path = s.path_of("free")
    free_raw = s.get("free")
    names = a_list(free_raw, free_path, f"parameter names ({', '.join(THETA_NAMES)})")
    free = tuple(choice(v, f"{free_path}[{i}]", THETA_NAMES) for i, v in enumerate(names))
    twice = next((v for i, v in enumerate(free) if v in free[:i]), None)
    if twice is not None:
        raise _fail(free_path, free_raw, f"lists '{twice}' twice; name each parameter once")

    cw = _Section(s.raw.get("change_weights"), "mpc.change_weights", ChangeWeights)
    bs = _Section(s.raw.get("bounds"), "mpc.bounds", ParamBounds)
    bounds = ParamBounds(**{k: _interval(bs.get(k), bs.path_of(k)) for k in THETA_NAMES})
    if bounds.gamma[0] <= 0.0:
        raise _fail("mpc.bounds.gamma", list(bounds.gamma), "lo must be > 0 (the formation scale stays positive)")
    return MPC(
        horizon=horizon,
        dt=dt,
        delta_execute=delta,
        weights=weights,
        free=free,
        bounds=bounds,
        change_weights=ChangeWeights(**{k: cw.number(k, ge=0.0) for k in THETA_NAMES}),
        robust_scale=s.number("robust_scale", ge=0.0),
        gradient_clip=s.number("gradient_clip", gt=0.0) if s.has("gradient_clip") else None,
        speed_feasible=boolean(s.get("speed_feasible"), s.path_of("speed_feasible")),
    )


def _optimizer(raw: Any) -> Optimizer:
    s = _Section(raw, "optimizer", Optimizer)
    sm = _Section(s.raw.get("step_max"), "optimizer.step_max", StepMax)
    rounds = integer(s.get("rounds"), s.path_of("rounds"), ge=1)
    agreement = integer(s.get("agreement_rounds"), s.path_of("agreement_rounds"), ge=0)
    if agreement >= rounds:
        allowed = f"must be an integer >= 0 and < optimizer.rounds = {rounds} (at least one gradient round)"
        raise _fail(s.path_of("agreement_rounds"), agreement, allowed)
    return Optimizer(
        method=choice(s.get("method"), s.path_of("method"), OPTIMIZER_METHODS),
        k_G=s.number("k_G", gt=0.0),
        k_P=s.number("k_P", ge=0.0),
        k_I=s.number("k_I", ge=0.0),
        step_rule=choice(s.get("step_rule"), s.path_of("step_rule"), STEP_RULES),
        damping=s.number("damping", gt=0.0, le=1.0),
        tracking_damping=s.number("tracking_damping", gt=0.0, le=1.0),
        curvature_floor=s.number("curvature_floor", gt=0.0),
        step_max=StepMax(**{k: sm.number(k, gt=0.0) for k in THETA_NAMES}),
        overshoot_shrink=s.number("overshoot_shrink", gt=0.0, le=1.0),
        step=s.number("step", gt=0.0),
        rounds=rounds,
        agreement_rounds=agreement,
        agreement=choice(s.get("agreement"), s.path_of("agreement"), AGREEMENT_METHODS),
        consensus_gain=s.number("consensus_gain", ge=0.0),
    )


def _graph(raw: Any, base_dir: str | Path | None) -> GraphSettings:
    s = _Section(raw, "graph", GraphSettings)
    kind = choice(s.get("kind"), s.path_of("kind"), GRAPH_KINDS)
    file = None
    if s.has("file"):
        file_raw = string(s.raw["file"], s.path_of("file"))
        resolved = Path(file_raw).expanduser()
        if not resolved.is_absolute() and base_dir is not None:
            resolved = Path(base_dir) / resolved
        if resolved.exists() and not resolved.is_file():
            raise _fail(
                s.path_of("file"), file_raw, "is not a regular file (a folder, FIFO or device); give an edge list"
            )
        if not resolved.is_file():
            where = f"; relative paths are read from {base_dir}" if base_dir is not None else ""
            raise _fail(s.path_of("file"), file_raw, f"file not found{where}")
        file = str(resolved.resolve())
    elif kind == "file":
        raise ScenarioError("graph.file is required when graph.kind = file: give the edge-list file", "graph.file")
    return GraphSettings(
        kind=kind,
        range=s.number("range", gt=0.0),
        k=integer(s.get("k"), s.path_of("k"), ge=1),
        file=file,
        drop_probability=number(s.get("drop_probability"), s.path_of("drop_probability"), ge=0.0, lt=1.0),
        drop_model=choice(s.get("drop_model"), s.path_of("drop_model"), DROP_MODELS),
    )


def _safety(raw: Any, world: World) -> Safety:
    s = _Section(raw, "safety", Safety)
    radius = s.number("radius", gt=0.0)
    min_distance = None
    if s.has("min_distance"):
        min_distance = s.number("min_distance", gt=0.0)
        if min_distance < 2.0 * radius:
            raise _fail(s.path_of("min_distance"), s.get("min_distance"),
                        f"must be >= 2 × safety.radius = {2 * radius:g} m (closer, two bodies overlap)")  # fmt: skip
    gain = s.number("gain", gt=0.0)
    if gain * world.plant_dt > 1.0:
        raise _fail(s.path_of("gain"), s.get("gain"), f"must be <= 1 / world.plant_dt = {1.0 / world.plant_dt:g} "
                    "1/s (the barrier may close at most the whole gap in one plant step)")  # fmt: skip
    return Safety(enabled=boolean(s.get("enabled"), s.path_of("enabled")), radius=radius, min_distance=min_distance,
                  gain=gain, weight=s.number("weight", ge=0.0),
                  steer=boolean(s.get("steer"), s.path_of("steer")))  # fmt: skip


def fault_cycle(time: float, delta_execute: float) -> int:
    """The cycle at whose start a fault at `time` [s] takes effect: the first c with c δ_execute >= time."""
    return max(0, math.ceil(time / delta_execute - 1e-9))


def _faults(raw: Any, n: int, world: World, mpc: MPC) -> tuple[FaultEvent, ...]:
    """The fault schedule, checked as a whole: every agent in range, no kill of a dead agent or rejoin of a live
    one, no two events of one agent at the same cycle start, someone left alive and someone to adopt from."""
    if raw is None:
        return ()
    rows = a_list(raw, "faults", "{time: s, agent: i, action: kill|rejoin}")
    last = math.ceil(world.duration / mpc.delta_execute - 1e-9) - 1  # the last cycle that starts
    t_last = last * mpc.delta_execute
    events = []
    for k, row in enumerate(rows):
        s = _Section(row, f"faults[{k}]", FaultEvent)
        for key in ("time", "agent", "action"):
            if not s.has(key):
                raise ScenarioError(f"{s.path_of(key)} is required: give {{time: s, agent: i, action: kill|rejoin}}",
                                    s.path_of(key))  # fmt: skip
        t = s.number("time", ge=0.0)
        if fault_cycle(t, mpc.delta_execute) > last:
            raise _fail(s.path_of("time"), s.raw["time"],
                        f"must be at most {t_last:g} s, the last cycle start of the run (world.duration = "
                        f"{world.duration:g} s, cycles of mpc.delta_execute = {mpc.delta_execute:g} s)")  # fmt: skip
        agent = integer(s.raw["agent"], s.path_of("agent"), ge=0)
        if agent >= n:
            raise _fail(s.path_of("agent"), agent, f"must be an agent index 0..{n - 1} (agents.count = {n})")
        events.append(FaultEvent(t, agent, choice(s.raw["action"], s.path_of("action"), FAULT_ACTIONS)))
    order = sorted(range(len(events)), key=lambda k: events[k].time)
    alive = [True] * n
    since: dict[int, tuple[int, int]] = {}  # agent → (index of its last event, its cycle)
    by_cycle: dict[int, list[int]] = {}
    for k in order:
        e = events[k]
        c = fault_cycle(e.time, mpc.delta_execute)
        path = f"faults[{k}]"
        if e.agent in since and since[e.agent][1] == c:
            j = since[e.agent][0]
            raise _fail(f"{path}.time", e.time, f"agent {e.agent}'s {e.action} takes effect at the same cycle start "
                        f"({c * mpc.delta_execute:g} s) as faults[{j}]; move it to a later cycle")  # fmt: skip
        if e.action == "kill" and not alive[e.agent]:
            raise _fail(f"{path}.action", e.action, f"agent {e.agent} is already dead at {e.time:g} s (killed by "
                        f"faults[{since[e.agent][0]}]); rejoin it first")  # fmt: skip
        if e.action == "rejoin" and alive[e.agent]:
            how = f"rejoined by faults[{since[e.agent][0]}]" if e.agent in since else "never killed"
            raise _fail(f"{path}.action", e.action, f"agent {e.agent} is alive at {e.time:g} s ({how}); kill it "
                        "first")  # fmt: skip
        alive[e.agent] = e.action == "rejoin"
        since[e.agent] = (k, c)
        by_cycle.setdefault(c, []).append(k)
    # someone runs in every cycle; a rejoining agent adopts the values of one that runs on from the cycle before
    alive = [True] * n
    for c in sorted(by_cycle):
        before = list(alive)
        for k in by_cycle[c]:
            alive[events[k].agent] = events[k].action == "rejoin"
        if not any(alive):
            k = by_cycle[c][-1]
            raise _fail(f"faults[{k}]", _plain(events[k]), "leaves no agent alive; keep at least one agent running")
        for k in by_cycle[c]:
            if events[k].action == "rejoin" and not any(a and b for a, b in zip(before, alive, strict=True)):
                raise _fail(f"faults[{k}]", _plain(events[k]), "no agent runs on from the cycle before to adopt "
                            "values from; keep one agent alive across it")  # fmt: skip
    return tuple(events)


def _check_obstacle_gaps(obstacles: NDArray[np.float64], margin: float) -> None:
    """Two obstacles closer than 2 × field.margin leave a gap no robot fits through, and their avoidance fields
    cancel in it (each steers along its own tangent, into the other): the field needs them as one obstacle."""
    if obstacles.shape[0] < 2:
        return
    from scipy.spatial import cKDTree

    reach = 2.0 * float(obstacles[:, 2].max()) + 2.0 * margin
    pairs = np.array(sorted(cKDTree(obstacles[:, :2]).query_pairs(reach)), dtype=np.int64).reshape(-1, 2)
    if pairs.shape[0] == 0:
        return
    i, j = pairs[:, 0], pairs[:, 1]
    gap = np.linalg.norm(obstacles[i, :2] - obstacles[j, :2], axis=1) - obstacles[i, 2] - obstacles[j, 2]
    bad = np.flatnonzero(gap < 2.0 * margin)
    if bad.size:
        k = int(bad[np.argmin(gap[bad])])
        a, b = int(i[k]), int(j[k])
        raise ScenarioError(
            f"obstacles[{a}] and obstacles[{b}] are {gap[k]:.3g} m apart (surfaces), less than 2 × field.margin = "
            f"{2 * margin:g} m: no robot fits between them and the avoidance field cannot steer around both; "
            "replace them by one obstacle that covers both",
            f"obstacles[{b}]",
        )


#: Start positions closer than this [m] count as one: two robots cannot share a place.
MIN_START_SEPARATION = 1e-3


def _check_distinct_starts(starts: NDArray[np.float64], from_formation: bool) -> None:
    if starts.shape[0] < 2:
        return
    from scipy.spatial import cKDTree

    pairs = sorted(cKDTree(starts).query_pairs(MIN_START_SEPARATION))
    if pairs:
        i, j = pairs[0]
        at = show(starts[i].round(4).tolist())
        fix = "give formation distinct offsets" if from_formation else "give each agent its own start pose"
        raise ScenarioError(
            f"agents.initial: agents {i} and {j} both start at {at} (closer than {MIN_START_SEPARATION:g} m); {fix}",
            "agents.initial",
        )


def _check_together(sc: Scenario) -> None:
    """Checks that involve several sections: free parameters within bounds, starts clear and inside the arena."""
    bounds = sc.bounds_array()
    for k, name in enumerate(THETA_NAMES):
        value = getattr(sc.leader, name)
        lo, hi = (float(b) for b in bounds[k])
        if name in sc.mpc.free and not lo <= value <= hi:
            raise _fail(
                f"leader.{name}", value, f"must lie within mpc.bounds.{name} = [{lo:g}, {hi:g}] ({name} is free)"
            )

    starts = sc.nominal_poses()[:, :2]
    obstacles = sc.obstacles_array()
    from_formation = isinstance(sc.agents.initial, str)
    fix = "move leader.initial or the obstacle" if from_formation else "move the agent or the obstacle"
    if obstacles.shape[0]:
        inside = np.linalg.norm(starts[:, None, :] - obstacles[None, :, :2], axis=-1) <= obstacles[None, :, 2]
        if inside.any():
            i, o = (int(k) for k in np.argwhere(inside)[0])
            at = show(starts[i].round(3).tolist())
            raise ScenarioError(
                f"agents.initial: agent {i} starts at {at}, inside obstacles[{o}]; {fix}", "agents.initial"
            )
    _check_obstacle_gaps(obstacles, sc.field.margin)
    _check_distinct_starts(starts, from_formation)
    if obstacles.shape[0]:
        wp = np.asarray(sc.waypoints.points, dtype=float).reshape(-1, 2)
        inside = np.linalg.norm(wp[:, None, :] - obstacles[None, :, :2], axis=-1) <= obstacles[None, :, 2]
        if inside.any():
            i, o = (int(k) for k in np.argwhere(inside)[0])
            c, r = obstacles[o, :2].round(3).tolist(), float(obstacles[o, 2])
            raise _fail(f"waypoints.points[{i}]", list(sc.waypoints.points[i]),
                        f"lies inside obstacles[{o}] (center {show(c)}, radius {r:g}): the leader can never reach "
                        "it; move the waypoint or the obstacle")  # fmt: skip
    if sc.world.bounds is not None:
        xmin, xmax, ymin, ymax = sc.world.bounds
        box = f"world.bounds = {show(list(sc.world.bounds))}"
        eps = float(np.max(sc.limits()[:, 0]))
        if sc.field.margin < eps:
            raise _fail("field.margin", sc.field.margin, f"must be >= agents.limits.eps = {eps:g} with {box}: the "
                        "walls hold each robot's ε-point field.margin inside, so its centre stays in the arena only "
                        "then")  # fmt: skip
        out = (starts[:, 0] < xmin) | (starts[:, 0] > xmax) | (starts[:, 1] < ymin) | (starts[:, 1] > ymax)
        if out.any():
            i = int(np.argmax(out))
            raise ScenarioError(
                f"agents.initial: agent {i} starts at {show(starts[i].round(3).tolist())}, outside {box}",
                "agents.initial",
            )
        for i, (x, y) in enumerate(sc.waypoints.points):
            if not (xmin <= x <= xmax and ymin <= y <= ymax):
                raise _fail(f"waypoints.points[{i}]", [x, y], f"must lie inside {box}")
