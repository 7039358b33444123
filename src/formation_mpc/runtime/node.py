"""One robot's process: its robot, its `RobotController`, a transport and a decoder (Algorithm 1 per robot).

The node is the network wrapped around the per-robot controller (`controller.RobotController`, the team
controller's code for one row): the node moves messages, the controller does the arithmetic. Each cycle c
(t = c δ_execute, t_0 = (c + 1) δ_execute) a node

1. measures its robot's pose, lets the controller predict x_0 at t_0 (its own model) and publishes its POSE at t;
2. takes as neighbours the alive peers (liveliness) whose latest authenticated pose passes the team's graph
   test (`RobotController.neighbours`: kind "range" or "complete") — in lock-step mode exactly the simulator's
   graph of the poses at t;
3. runs the rounds: publish ROUND (θ^i, leader estimate, x_0, c, r, the neighbours of step 2), collect the
   neighbours' ROUND messages of (c, r) — waiting boundedly; missing ones count as dropped — and hands them to
   the controller in ascending id order (`RobotController.hear`: the round on its local team). A neighbour
   whose ROUND does not list this robot is left out of that round and dropped for the rest of the cycle, and
   under the tracking rule the robot takes back the shares it allotted to it (`AgentMPC.drop_neighbours`):
   two robots whose views of the graph differ at the cycle's start then keep the push-sum's sums exactly
   (docs/math.md §4);
4. at every plant step applies the controller's command for the measured pose (`robot.apply(v, ω)`) until t_0,
   switches, publishes SWITCH, and takes the goal of the next cycle from the goal broadcaster's GOAL message.
   With the safety filter on, the command is filtered against the others' poses: in wall-clock mode those of
   the POSE messages heard so far (`_heard_poses`), in lock-step mode those at this step, after waiting for the
   others' POSE of the previous POSE step (`_lockstep_poses`).

In lock-step mode the team of each cycle is the scenario's fault schedule (`TeamSetup.alive_in`), the same for
every node: a node stops before a cycle it is killed in, and a restarted one adopts the SWITCH report of the
agent the simulator's rejoin adopts from (`rejoin_lockstep`).

Timing: in lock-step mode (`lockstep=True`) time is the simulated t and every wait is for the full set of
expected messages (the messages are the tick barrier), bounded by `wait_s`; in wall-clock mode cycle c starts
at `start_time + c δ_execute` (epoch seconds) and round r ends at a deadline spread over the cycle after the
wait for the GOAL at its start (`Node.round_deadline`).

`GoalBroadcaster` is the only central act (`controller.GoalRule`): it listens to the SWITCH reports and
publishes the waypoint index of the next cycle.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from formation_mpc.consensus import from_upper_triangle, upper_triangle
from formation_mpc.controller import GoalRule, RobotController
from formation_mpc.errors import RunError, UsageError
from formation_mpc.follower import EPS, OMEGA_MAX, V_MAX
from formation_mpc.plant import Plant, default_plant
from formation_mpc.runtime.messages import (
    MAX_LISTED,
    Decoder,
    Drop,
    Gate,
    GoalMessage,
    Limits,
    MemberKeys,
    PoseMessage,
    RoundMessage,
    SequenceCounter,
    SwitchMessage,
    encode,
    team_id,
)
from formation_mpc.runtime.transport import Transport
from formation_mpc.safety import extrapolate, reach
from formation_mpc.setup import TeamSetup

#: Agent id of the goal broadcaster / recorder on the team's transport (above every robot id).
BROADCASTER_ID = 0xFFFF_FF00
#: Wall-clock mode: the fraction of a cycle at whose start a node waits at most for the previous switch's GOAL
#: (and a joining node for the SWITCH it adopts); the rounds' deadlines begin after it.
GOAL_WAIT = 0.1
#: Wall-clock mode: each GOAL is sent this many times (one lost copy in five loses all three in 1 of 125).
GOAL_COPIES = 3
#: Wall-clock mode: the fraction of a cycle by which the last round ends (the rest is margin for the switch).
ROUND_END = 0.9
_POLL_S = 0.0005
_REPEAT_AFTER_S = 1.0  # lock-step: a wait this long [s] repeats this node's last messages (see `Node._repeat`)
_WAIT_S = 0.005  # longest block in one `Transport.wait` call (bounds the reaction to a deadline or a leave)


def runtime_support(setup: TeamSetup, *, lockstep: bool = False) -> None:
    """Raise UsageError (one line naming the field and the fix) for a task the per-robot runtime cannot run.

    Nodes negotiate with the peers they hear, so a graph must be decidable by each robot from the poses it
    hears ("range", "complete"); the centralized optimizer has no per-robot form. Message drops
    (graph.drop_probability) are honoured by the launcher (each node drops that share of what it receives),
    except in lock-step mode, where every message is a tick of the barrier.
    """
    if lockstep and setup.graph.drop_probability > 0:
        raise UsageError(f"graph.drop_probability {setup.graph.drop_probability:g}: lock-step nodes wait for every "
                         "message; set graph.drop_probability=0 or run in wall-clock time (no --lockstep)")  # fmt: skip
    if setup.n_agents - 1 > MAX_LISTED:
        raise UsageError(f"agents.count {setup.n_agents}: a node's ROUND messages list at most {MAX_LISTED} "
                         f"neighbours; run at most {MAX_LISTED + 1} robots (or simulate more with "
                         "`formation-mpc run`)")  # fmt: skip
    if setup.graph.kind not in ("range", "complete"):
        raise UsageError(f"graph.kind {setup.graph.kind!r} cannot be decided by each robot; nodes support 'range' "
                         "or 'complete' (or simulate it with `formation-mpc run`)")  # fmt: skip
    if setup.optimizer != "pi":
        raise UsageError(f"optimizer.method {setup.optimizer!r} has no per-robot form; nodes run 'pi' (or simulate "
                         "it with `formation-mpc run`)")  # fmt: skip
    if setup.faults and not lockstep:
        raise UsageError("faults: are followed in simulated time: launch with --lockstep (in wall-clock time kill "
                         "and restart nodes instead: `formation-mpc node --rejoin`)")  # fmt: skip


def team_decoder(setup: TeamSetup, team: str, key: bytes | MemberKeys, *, lockstep: bool,
                 max_age_cycles: float, transport: object = None) -> Decoder:  # fmt: skip
    """The `Decoder` of a team member or listener: plausibility bounds from the team's limits (10× the largest
    v_max / ω_max, plus 10), messages up to max_age_cycles δ_execute old and one δ_execute early (clock skew);
    in lock-step mode time is simulated, so age is not checked. If `transport` (or the transport it wraps) has
    a `Gate` with the decoder's team, key and goal sender, the decoder trusts it (`Decoder.trust`): a message
    that gate admitted has its tag checked once, there."""
    limits = Limits(v_max=float(np.max(setup.limits[:, 2])) * 10 + 10,
                    omega_max=float(np.max(setup.limits[:, 3])) * 10 + 10)  # fmt: skip
    delta = setup.mpc.delta_execute
    if lockstep:
        decoder = Decoder(team, key, 1e9, limits, max_future_s=1e9, goal_sender=BROADCASTER_ID)
    else:
        decoder = Decoder(team, key, max_age_cycles * delta, limits, max_future_s=delta, goal_sender=BROADCASTER_ID)
    gate = getattr(getattr(transport, "inner", transport), "gate", None)
    if isinstance(gate, Gate) and decoder.can_trust(gate):
        decoder.trust(gate)
    return decoder


class NodeError(RunError):
    """A node could not go on (e.g. a lock-step wait ran out of time); the message says which."""


class RobotInterface(Protocol):
    """A robot as a node drives it: a pose source and a command sink (the control law stays in the controller).

    `pose()` returns the measured pose (3,) [m, m, rad]; `apply(v, omega)` commands the inputs [m/s, rad/s] for
    the next plant step.
    """

    def pose(self) -> NDArray[np.float64]: ...

    def apply(self, v: float, omega: float) -> None: ...


class SimulatedRobot:
    """Software in the loop: one robot moved by a `plant.Plant` (default `plant.default_plant`: the exact unicycle,
    its wheels limited where the scenario sets them), one plant step dt per `apply`."""

    def __init__(self, setup: TeamSetup, agent_id: int, pose0: NDArray[np.float64] | None = None,
                 plant: Plant | None = None) -> None:  # fmt: skip
        self.dt = setup.plant_dt
        self.plant = plant or default_plant(setup.limits[agent_id : agent_id + 1])
        self._pose = np.array(setup.poses0[agent_id] if pose0 is None else pose0, dtype=float).reshape(1, 3)

    def pose(self) -> NDArray[np.float64]:
        return self._pose[0].copy()

    def apply(self, v: float, omega: float) -> None:
        self._pose = self.plant.step(self._pose, np.array([[v, omega]], dtype=float), self.dt)


@dataclass
class NodeStats:
    """What a node counts: decoder drops per reason, rounds with missing neighbour messages, events (JSON-able)."""

    missing: int = 0
    rounds: int = 0
    skipped: int = 0  #: wall clock: gradient rounds skipped because their deadline passed before they began
    goals_missed: int = 0  #: wall clock: switches whose GOAL did not come in time (the node decided it, `_own_goal`)
    unlisted: int = 0  #: neighbours dropped in a cycle because their ROUND did not list this robot
    events: list[dict] = field(default_factory=list)


class Node:
    """Agent `agent_id` of the team task `setup`, talking through `transport` under the team `key`.

    lockstep: simulated time, full waits (the equivalence mode); start_time: epoch seconds of cycle 0 in
    wall-clock mode; pose_every: publish POSE every k plant steps (default: 4 per cycle); wait_s: bound of
    each lock-step wait [s]; robot: the plant interface (default `SimulatedRobot`); n_cycles: stop after this
    many cycles (default: the scenario's duration); log: called with event dicts (peer joins/leaves, ...);
    log_poses: also log every published POSE (``{"event": "pose", ...}``: where a restart resumes the robot);
    rounds_per_step: spread the cycle's rounds over its control steps as `FormationController` does (default:
    none): in lock-step mode the rounds of step j (rounds j k .. (j + 1) k − 1) run before its plant step, those
    beyond the cycle's steps before the switch (the values are the same however the rounds are spread); in
    wall-clock mode it sets the rounds' deadlines (`round_deadline`).
    """

    def __init__(
        self,
        setup: TeamSetup,
        agent_id: int,
        transport: Transport,
        key: bytes | MemberKeys,
        team: str = "team",
        *,
        lockstep: bool = True,
        start_time: float | None = None,
        pose_every: int | None = None,
        wait_s: float = 30.0,
        robot: RobotInterface | None = None,
        n_cycles: int | None = None,
        log: Callable[[dict], None] | None = None,
        clock: Callable[[], float] = time.time,
        log_poses: bool = False,
        rounds_per_step: int | None = None,
    ) -> None:
        runtime_support(setup, lockstep=lockstep)
        if rounds_per_step is not None and (isinstance(rounds_per_step, bool) or not isinstance(rounds_per_step, int)
                                            or rounds_per_step < 1):  # fmt: skip
            raise UsageError(f"--rounds-per-step must be an integer >= 1, got {rounds_per_step!r}")
        self.rounds_per_step = rounds_per_step
        if not 0 <= agent_id < setup.n_agents:
            raise UsageError(f"--id {agent_id} is outside 0..{setup.n_agents - 1} for this scenario")
        self.setup = setup
        self.i = agent_id
        self.transport = transport
        self.key = key
        self.team = team_id(team)
        self.lockstep = lockstep
        st = setup.mpc
        self.spc = round(st.delta_execute / setup.plant_dt)
        self.pose_every = pose_every or max(1, self.spc // 4)
        if self.spc % self.pose_every:
            raise UsageError(f"--pose-every {self.pose_every} must divide the {self.spc} plant steps of a cycle")
        self.start_time = start_time
        self.wait_s = wait_s
        self.clock = clock
        self.robot: RobotInterface = robot or SimulatedRobot(setup, agent_id)
        # a real robot's steps are paced in wall-clock time (each command sent when its step begins)
        self.paced = bool(getattr(self.robot, "realtime", False)) and not lockstep
        self.controller = RobotController(setup, agent_id)
        self.agent = self.controller.agent
        self.n_cycles = n_cycles if n_cycles is not None else setup.n_cycles
        self.decoder = team_decoder(setup, team, key, lockstep=lockstep, max_age_cycles=2.0, transport=transport)
        self.seq = SequenceCounter()
        self.stats = NodeStats()
        self.log = log or (lambda event: None)
        self.poses: dict[int, PoseMessage] = {}
        self.cycle_poses: dict[tuple[int, int], PoseMessage] = {}  # (sender, plant step) at cycle starts
        # lock-step with the safety filter on: sender → plant step → POSE (`_lockstep_poses`), and the plant each
        # robot of the scenario moves by (`plant.default_plant` of its limits), to move a POSE on to a later step
        self.step_poses: dict[int, dict[int, PoseMessage]] = {}
        self._newest_step: dict[int, int] = {}  # sender → its latest plant step in step_poses
        self._plants: dict[int, Plant] = {}
        self.rounds: dict[tuple[int, int], dict[int, RoundMessage]] = {}
        self.switches: dict[int, SwitchMessage] = {}
        self.goal = GoalMessage(self.team, BROADCASTER_ID, 0, 0.0, 0, 0, False)
        self.cycle = 0
        self.u = np.zeros(2)
        self._known_peers: set[int] = set()
        self.log_poses = log_poses
        # transports that can block until a message arrives (ZenohTransport.wait, InProcTransport.wait)
        self._waiter: Callable[..., None] | None = getattr(transport, "wait", None)
        # ... and can wait for given senders (one wake-up per round instead of one per message)
        self._wait_senders = self._waiter is not None and "senders" in inspect.signature(self._waiter).parameters
        self.joining = False  # set by `rejoin`: adopt the neighbours' fresh SWITCH at the first cycle's start
        self.killed = False  # lock-step: stopped by a scheduled kill (the scenario's faults)
        # lock-step, in a cycle some node rejoins: this node's last SWITCH and cycle-start POSE are repeated
        self._repeating = False
        self._last_switch: SwitchMessage | None = None
        self._start_pose: PoseMessage | None = None
        self._last_pose: PoseMessage | None = None
        self._before_start: PoseMessage | None = None  # the last POSE published before the cycle-start one
        self._last_round: RoundMessage | None = None
        self._repeat_at = 0.0

    # -- time and messages -------------------------------------------------------------------------------------

    def now(self, t_sim: float) -> float:
        """Team-clock time [s] (since the start): the simulated t in lock-step mode, else the wall clock."""
        if self.lockstep or self.start_time is None:
            return t_sim
        return self.clock() - self.start_time

    def alive(self) -> set[int]:
        """The robot peers currently alive (ids of this scenario only); logs joins and leaves."""
        peers = {j for j in self.transport.alive_peers() if j < self.setup.n_agents}
        for j in sorted(peers - self._known_peers):
            self.log({"event": "peer_join", "peer": j, "wall": self.clock()})
        for j in sorted(self._known_peers - peers):
            self.log({"event": "peer_leave", "peer": j, "wall": self.clock()})
            self.decoder.forget(j)
        self._known_peers = peers
        if self.lockstep:  # the team of this cycle under the fault schedule: the same for every node
            return set(np.flatnonzero(self.setup.alive_in(self.cycle)).tolist()) - {self.i}
        return peers

    def pump(self, t_sim: float) -> None:
        """Decode and file everything received (authentication failures are counted by the decoder)."""
        now = self.now(t_sim)
        for data in self.transport.receive():
            msg = self.decoder.decode(data, now)
            if isinstance(msg, Drop):
                continue
            if isinstance(msg, RoundMessage):
                n = self.setup.n_agents
                if msg.cycle >= self.cycle and msg.sender < n and msg.owner < n:
                    self.rounds.setdefault((msg.cycle, msg.round_index), {})[msg.sender] = msg
            elif isinstance(msg, PoseMessage):
                if msg.sender < self.setup.n_agents:
                    self.poses[msg.sender] = msg
                    k = round(msg.time / self.setup.plant_dt)
                    if self.lockstep and k % self.spc == 0 and k >= self.cycle * self.spc:
                        self.cycle_poses[(msg.sender, k)] = msg
                    if self.lockstep and self.setup.safety is not None:
                        self._file_step_pose(msg.sender, k, msg)
            elif isinstance(msg, SwitchMessage):
                if msg.sender < self.setup.n_agents:
                    self.switches[msg.sender] = msg
            elif msg.cycle >= self.goal.cycle:
                self.goal = msg

    def _wait(self, done: Callable[[], bool], t_sim: float, deadline: float | None, what: str,
              senders: Callable[[], Collection[int]] | None = None) -> bool:  # fmt: skip
        """Pump until done() or the deadline (team clock, wall mode) / wait_s (lock-step); returns done().

        senders(): whom done() still waits for (the transport then wakes this node once all of them were heard)."""
        start = time.monotonic()
        limit = start + self.wait_s
        while True:
            # lock-step: in a rejoin cycle, or once a wait is long (a message sent before a peer's subscription
            # was in, e.g. at the start), repeat what the others may be waiting for
            if self._repeating or (self.lockstep and time.monotonic() - start > _REPEAT_AFTER_S):
                self._repeat()
            self.pump(t_sim)
            if done():
                return True
            if deadline is not None and self.now(t_sim) >= deadline:
                return False
            if time.monotonic() >= limit:
                if self.lockstep:
                    raise NodeError(f"agent {self.i}: no {what} within {self.wait_s} s (lock-step)")
                return False
            if self._waiter is not None:  # sleep until something arrives (no busy polling: 2 shared cores)
                left = _WAIT_S if deadline is None else min(_WAIT_S, deadline - self.now(t_sim))
                if senders is not None and self._wait_senders:
                    self._waiter(left, senders())
                else:
                    self._waiter(left)
            else:
                time.sleep(_POLL_S)

    def _publish_pose(self, t: float, pose: NDArray[np.float64], u: NDArray[np.float64]) -> None:
        msg = PoseMessage(self.team, self.i, self.seq.next(), t, tuple(pose), tuple(u))
        self.transport.publish_pose(encode(msg, self.key))
        if t == self.setup.cycle_start(self.cycle):
            self._before_start = self._last_pose
            self._start_pose = msg
        self._last_pose = msg
        if self.log_poses:
            self.log({"event": "pose", "t": t, "pose": [float(v) for v in pose], "wall": self.clock()})

    # -- joining -----------------------------------------------------------------------------------------------

    def rejoin(self, deadline_s: float = 5.0) -> bool:
        """A restarted node: zero integral, adopt a neighbour's executed θ and leader pose (its SWITCH report).

        Takes the latest SWITCH of an alive peer (lowest id among the latest cycle) and its waypoint, and marks
        the node `joining`: at the start of its first cycle c it adopts again the SWITCH reports of cycle c − 1,
        sent at that very instant, so it executes the values the team executes. Returns True if a report was
        heard within deadline_s [s] wall time (else it keeps its own values).
        """
        end = time.monotonic() + deadline_s
        while time.monotonic() < end:
            self.pump(self.now(0.0))
            m = self._latest_switch()
            if m is not None:
                self._adopt(m)
                self.joining = True
                self.log({"event": "rejoined", "from": m.sender, "cycle": self.cycle, "wall": self.clock(),
                          "theta": list(m.theta)})  # fmt: skip
                return True
            time.sleep(0.01)
        return False

    def rejoin_lockstep(self, c: int) -> None:
        """A scheduled rejoin at the start of cycle c (lock-step): as the simulator's rejoined agent, adopt the
        SWITCH report of cycle c − 1 of the lowest-id agent alive in cycles c − 1 and c (`TeamSetup.adopt_source`)
        with a zero integral, take the GOAL of cycle c, and negotiate from cycle c on.

        Waits while the team runs towards cycle c: NodeError if no new SWITCH report arrives within wait_s.
        """
        src = self.setup.adopt_source(c)
        if src is None:
            raise NodeError(f"agent {self.i}: nobody to adopt from at cycle {c}")
        self.cycle = c  # older ROUND and POSE messages are not filed

        def ready() -> bool:
            m = self.switches.get(src)
            return m is not None and m.cycle == c - 1 and self.goal.cycle >= c

        seen, limit = -1, time.monotonic() + self.wait_s
        while not ready():
            self.pump(self.setup.cycle_start(c))
            latest = max((m.cycle for m in self.switches.values()), default=-1)
            if latest > seen:  # the team goes on: keep waiting
                seen, limit = latest, time.monotonic() + self.wait_s
            if time.monotonic() >= limit:
                raise NodeError(f"agent {self.i}: no SWITCH of cycle {c - 1} from agent {src} within {self.wait_s} s "
                                "(lock-step rejoin)")  # fmt: skip
            if self._waiter is not None:
                self._waiter(_WAIT_S)
            else:
                time.sleep(_POLL_S)
        self._adopt(self.switches[src])  # (keeps the broadcaster's GOAL of cycle c)
        self.log({"event": "rejoined", "from": src, "cycle": c, "wall": self.clock(),
                  "theta": list(self.switches[src].theta)})  # fmt: skip

    def _latest_switch(self, cycle: int | None = None) -> SwitchMessage | None:
        peers = self.alive()
        heard = [m for j, m in self.switches.items() if j in peers and (cycle is None or m.cycle == cycle)]
        return max(heard, key=lambda s: (s.cycle, -s.sender)) if heard else None

    def _adopt(self, m: SwitchMessage) -> None:
        # the switch instant is t_0 of its cycle exactly (m.time is when it was sent, a few ms later)
        self.agent.rejoin(m.theta, m.leader_pose, t_switch=self.setup.cycle_start(m.cycle + 1))
        self.cycle = m.cycle + 1
        if m.cycle >= self.goal.cycle:  # the waypoint it steered to, until the broadcaster's next GOAL
            self.goal = GoalMessage(self.team, BROADCASTER_ID, 0, m.time, m.cycle, m.waypoint, False)

    def _adopt_fresh(self, c: int, t: float) -> None:
        """Joining at cycle c: wait (≤ GOAL_WAIT δ_execute, as the others wait for GOAL) for the SWITCH of c − 1,
        adopt it."""
        st = self.setup.mpc
        fresh = lambda: self._latest_switch(c - 1) is not None and self.goal.cycle >= c  # noqa: E731
        self._wait(fresh, t, t + GOAL_WAIT * st.delta_execute, "SWITCH")
        m = self._latest_switch(c - 1)
        if m is not None:
            self._adopt(m)
            self.log({"event": "adopted", "from": m.sender, "cycle": c, "wall": self.clock(),
                      "theta": list(m.theta)})  # fmt: skip

    def _joining_cycle(self, c: int, t: float, step: int) -> bool:
        """A joining node with nobody in range: execute the team's values in real time, adopt its next switch.

        Negotiating alone would let its own gradient pull θ away from the team's (a far-behind robot's cost
        asks for a larger γ); the SWITCH reports reach it over the whole team, so it follows them instead until
        a neighbour is in range. Its SWITCH report then repeats the adopted one. Returns as `run_cycle`.
        """
        su, st, a = self.setup, self.setup.mpc, self.agent
        t0 = su.cycle_start(c + 1)
        for k in range(step, self.spc, self.pose_every):
            self._sleep_until(t + k * su.plant_dt)
            step = self._advance(t, step, min(k + self.pose_every, self.spc))
        step = self._advance(t, step, self.spc)
        self._sleep_until(t0)
        self._wait(lambda: self._latest_switch(c) is not None, t0, t0 + GOAL_WAIT * st.delta_execute, "SWITCH")
        m = self._latest_switch(c)
        if m is not None:
            self._adopt(m)
        else:
            a.switch(t0)
        sw = SwitchMessage(self.team, self.i, self.seq.next(), self.now(t0), tuple(a.theta_exec[0]),
                           tuple(a.leader_exec[0]), float("nan"), c, self.goal.waypoint)  # fmt: skip
        self.transport.publish_round(encode(sw, self.key))
        self.cycle = c + 1
        self._wait(lambda: self.goal.cycle >= c + 1, t0, t0 + GOAL_WAIT * st.delta_execute, "GOAL")
        return not (self.goal.reached and self.goal.cycle >= c + 1) and self.cycle < self.n_cycles

    # -- one cycle ---------------------------------------------------------------------------------------------

    def neighbours(self, t: float, me: NDArray[np.float64] | None = None) -> list[int]:
        """Ascending ids of the alive peers within communication range of this robot's pose `me` (3,) at t.

        `me` defaults to the robot's current pose; `run_cycle` passes the pose at t, sampled before the cycle's
        first plant step, so the test compares the same instant as the simulator's graph.
        """
        peers = self.alive()
        poses = self.poses
        if self.lockstep:
            # the poses at exactly t: a peer out of range may already be further on
            k = round(t / self.setup.plant_dt)
            self._wait(lambda: all((j, k) in self.cycle_poses for j in peers), t, None, f"POSE of cycle {self.cycle}")
            poses = {j: self.cycle_poses.pop((j, k)) for j in peers}
        me = self.robot.pose() if me is None else me
        return self.controller.neighbours(me, {j: poses[j].pose for j in peers if j in poses})

    def _repeat(self) -> None:
        """Lock-step: publish the last SWITCH report, this cycle's last ROUND and the POSE of the cycle start again
        (fresh sequence numbers; at most every 0.25 s), and with the safety filter on the POSE before it (the one
        the filter of the cycle's first step waits for). A restarted process may have subscribed after they were
        sent, and the team cannot finish the cycle without it; receivers file repeats like the original."""
        if time.monotonic() < self._repeat_at:
            return
        self._repeat_at = time.monotonic() + 0.25
        if self._last_switch is not None:
            self.transport.publish_round(encode(dataclasses.replace(self._last_switch, seq=self.seq.next()), self.key))
        if self._last_round is not None and self._last_round.cycle == self.cycle:
            self.transport.publish_round(encode(dataclasses.replace(self._last_round, seq=self.seq.next()), self.key))
        if self._before_start is not None and self.setup.safety is not None:
            self.transport.publish_pose(encode(dataclasses.replace(self._before_start, seq=self.seq.next()), self.key))
        if self._start_pose is not None:
            self.transport.publish_pose(encode(dataclasses.replace(self._start_pose, seq=self.seq.next()), self.key))

    def run_cycle(self) -> bool:
        """One cycle of Algorithm 1; returns False when the run is over (last waypoint reached or duration)."""
        su, st, a, c = self.setup, self.setup.mpc, self.agent, self.cycle
        t = su.cycle_start(c)
        t0 = su.cycle_start(c + 1)
        if self.lockstep and not su.alive_in(c)[self.i]:  # a scheduled kill: stop before cycle c
            self.killed = True
            self.log({"event": "killed", "cycle": c, "wall": self.clock()})
            return False
        self._repeating = self.lockstep and any(f.action == "rejoin" and f.cycle == c for f in su.faults)
        if not self.lockstep:
            self._sleep_until(t)
            if self.joining:
                self._adopt_fresh(c, t)
        pose_t = self.robot.pose()
        x0 = self.controller.begin_cycle(c, t, pose_t)
        step = 0
        step = self._advance(t, step, 1)  # the pose at t is published (with its input) before the rounds
        nbrs = self.neighbours(t, pose_t)
        self.log({"event": "cycle", "cycle": c, "nbrs": nbrs, "wall": self.clock(), "joining": self.joining,
                  "missing": self.stats.missing})  # fmt: skip
        if self.joining:
            if not nbrs:
                return self._joining_cycle(c, t, step)
            self.joining = False
        self.controller.start_rounds(self.goal.waypoint, len(nbrs))
        listed = tuple(int(j) for j in nbrs)  # every ROUND of the cycle lists the neighbours counted at its start
        for r in range(st.rounds):
            if self.lockstep and self.rounds_per_step is not None:  # the rounds of step j before its plant step
                step = self._advance(t, step, min(max(step, r // self.rounds_per_step), self.spc))
            t_r = t + r * st.delta_execute / st.rounds
            if not self.lockstep and r < st.pi_rounds:
                # wall clock: a neighbour that left mid-cycle takes no more shares (the tracking rule's push-sum
                # would lose them) and is not waited for
                gone = set(nbrs) - self.alive()
                if gone:
                    nbrs = [j for j in nbrs if j not in gone]
                    a.drop_neighbours(len(gone))
            deadline = None if self.lockstep else self.round_deadline(t, r)
            if deadline is not None and r < st.pi_rounds and self.now(t_r) >= deadline:
                # wall clock, this gradient round's deadline passed before it began (the node was short of CPU):
                # skip it, so the node catches up with the rounds its neighbours run now instead of running this
                # one after them, alone, and falling further behind; the agreement rounds cost no gradient and run
                self.stats.skipped += 1
                step = self._advance_to_now(t, step)
                continue
            tracked: tuple[tuple[float, ...], tuple[float, ...], float, int] = ((0.0,) * 4, (0.0,) * 10, 0.0, 0)
            pushing = a.state.sent is not None and r < st.pi_rounds
            if pushing:  # the tracking rule's values (zeros otherwise)
                out = a.outgoing()
                tracked = (tuple(out[:4]), tuple(upper_triangle(out[4:20].reshape(4, 4))), float(out[20]),
                           int(a.cycle_deg[0]))  # fmt: skip
            msg = RoundMessage(self.team, self.i, self.seq.next(), self.now(t_r), tuple(a.theta_i),
                               tuple(a.leader_est_i), tuple(x0), c, r, a.owner_i, *tracked, listed)  # fmt: skip
            self.transport.publish_round(encode(msg, self.key))
            self._last_round = msg
            box = self.rounds.setdefault((c, r), {})
            self._wait(functools.partial(self._heard_all, box, nbrs), t_r, deadline, f"ROUND {c}/{r}",
                       functools.partial(self._missing, box, nbrs))  # fmt: skip
            heard = [j for j in nbrs if j in box]
            # a neighbour counts only if it counts this robot: one whose ROUND does not list it never took this
            # robot's shares and never will this cycle (it is left out of this round, and dropped after it)
            unlisted = [j for j in heard if self.i not in box[j].neighbours]
            if unlisted:
                nbrs = [j for j in nbrs if j not in unlisted]
                heard = [j for j in heard if j not in unlisted]
            self.stats.rounds += 1
            self.stats.missing += len(nbrs) - len(heard)
            th = np.array([box[j].theta for j in heard]).reshape(-1, 4)
            ld = np.array([box[j].leader_pose for j in heard]).reshape(-1, 3)
            q_n = from_upper_triangle(np.array([box[j].pushed_q for j in heard]).reshape(-1, 10))
            pushed = np.concatenate([np.array([box[j].pushed_y for j in heard]).reshape(-1, 4), q_n.reshape(-1, 16),
                                     np.array([box[j].pushed_v for j in heard]).reshape(-1, 1)], axis=1)  # fmt: skip
            tr = (pushed, np.array([box[j].degree for j in heard], dtype=np.int64), np.array(heard, dtype=np.int64))
            self.controller.hear(r, th, ld, [box[j].owner for j in heard], tr)
            if unlisted:  # after the round: its arithmetic is what its message said (this round's share sent)
                a.drop_neighbours(len(unlisted), reclaim=pushing)
                self.stats.unlisted += len(unlisted)
                self.log({"event": "unlisted", "cycle": c, "round": r, "peers": unlisted, "wall": self.clock()})
            del self.rounds[(c, r)]
            if not self.lockstep:
                step = self._advance_to_now(t, step)
        step = self._advance(t, step, self.spc)
        if not self.lockstep:
            self._sleep_until(t0)
        a.switch(t0)
        sw = SwitchMessage(self.team, self.i, self.seq.next(), self.now(t0), tuple(a.theta_exec[0]),
                           tuple(a.leader_exec[0]), a.cost, c, self.goal.waypoint)  # fmt: skip
        self.transport.publish_round(encode(sw, self.key))
        self._last_switch = sw
        self.cycle = c + 1
        # the goal of the next cycle: broadcast once the leader estimates of this switch are in
        goal_due = lambda: self.goal.cycle >= c + 1  # noqa: E731
        broadcaster = lambda: (BROADCASTER_ID,)  # noqa: E731
        if self.lockstep:
            self._wait(goal_due, t0, None, f"GOAL of cycle {c + 1}", broadcaster)
        else:
            if not self._wait(goal_due, t0, t0 + GOAL_WAIT * st.delta_execute, "GOAL", broadcaster):
                self._own_goal(c + 1)
        return not (self.goal.reached and self.goal.cycle >= c + 1) and self.cycle < self.n_cycles

    def _own_goal(self, c: int) -> None:
        """Wall clock, the GOAL of cycle c did not come in time: decide it with the broadcaster's rule from this
        node's executed leader position. The team agreed on the leader, so this is the broadcaster's decision
        but for a mean within the consensus error of the arrival radius, whereas keeping the old goal would have
        this node negotiate for the old waypoint while its neighbours take the new one; a GOAL of c that comes
        later replaces it (`pump`)."""
        self.stats.goals_missed += 1
        su, g = self.setup, self.goal
        rule = GoalRule(su.waypoints, su.waypoint_radius, g.waypoint, g.reached)
        rule.update(self.agent.leader_exec[:, :2])
        self.goal = GoalMessage(self.team, BROADCASTER_ID, g.seq, g.time, c, rule.waypoint, rule.reached)

    @staticmethod
    def _missing(box: dict[int, RoundMessage], want: list[int]) -> list[int]:
        return [j for j in want if j not in box]

    def round_deadline(self, t: float, r: int) -> float:
        """Wall-clock mode: the team-clock time [s] by which round r of the cycle starting at t ends (missing
        messages then count as dropped). The deadlines begin after the wait for the previous switch's GOAL at
        the cycle start (GOAL_WAIT of the cycle), so that this wait makes no round late, and end by ROUND_END
        of the cycle: spread evenly, or with `rounds_per_step` k at the end of the control step j = r // k
        counted from that start (rounds left at ROUND_END all end there)."""
        st = self.setup.mpc
        start, end = t + GOAL_WAIT * st.delta_execute, t + ROUND_END * st.delta_execute
        if self.rounds_per_step is None:
            return start + (r + 1) * (end - start) / st.rounds
        return min(start + (r // self.rounds_per_step + 1) * self.setup.plant_dt, end)

    def _heard_all(self, box: dict[int, RoundMessage], want: list[int]) -> bool:
        if self.lockstep:
            return all(j in box for j in want)
        alive = self.alive()  # a neighbour that left is not waited for
        return all(j in box or j not in alive for j in want)

    def _advance(self, t: float, step: int, to: int) -> int:
        """Execute plant steps step..to−1 of the cycle starting at t, publishing POSE every pose_every steps."""
        su = self.setup
        k0 = round(t / su.plant_dt)
        for k in range(step, to):
            tk = t + k * su.plant_dt
            if self.paced:
                self._sleep_until(tk)
            pose = self.robot.pose()
            heard = None
            if su.safety is not None and self.lockstep:
                heard = self._lockstep_poses(k0 + k, tk, pose)  # the others' poses at this step, as the simulator's
            elif su.safety is not None:
                self.pump(tk)  # the peers' latest POSE messages, for the safety filter
                heard = self._heard_poses(tk)
            self.u = self.controller.command(tk, pose, heard)
            self.robot.apply(float(self.u[0]), float(self.u[1]))
            if (k0 + k) % self.pose_every == 0:
                # stamped with the plant time of the sample (the team clock it belongs to), not the send time:
                # every robot's k-th sample then lands in the same recorder row
                self._publish_pose(tk, pose, self.u)
        return max(step, to)

    def _advance_to_now(self, t: float, step: int) -> int:
        """Wall clock: the plant steps of the cycle starting at t that are due by now (up to its last one)."""
        due = int((self.now(t) - t) / self.setup.plant_dt)
        return self._advance(t, step, min(max(due, step), self.spc))

    def _heard_poses(self, t: float) -> NDArray[np.float64] | None:
        """Wall-clock mode: the poses (K, 3) at t of the peers whose POSE this node has heard, for the safety
        filter: each latest POSE moved on the arc of the command it carries, for its age up to one cycle (a robot
        whose messages stopped is taken where that put it; one ahead of t where it was); None with the filter off
        or nobody heard."""
        if self.setup.safety is None:
            return None
        msgs = [m for j, m in self.poses.items() if j != self.i]
        if not msgs:
            return None
        cycle = self.setup.mpc.delta_execute
        age = np.array([min(t - m.time, cycle) for m in msgs])
        return extrapolate([m.pose for m in msgs], [m.inputs for m in msgs], age)

    def _file_step_pose(self, j: int, k: int, msg: PoseMessage) -> None:
        """Lock-step, safety filter on: keep robot j's POSE of plant step k (the last two cycles of each sender)."""
        by_step = self.step_poses.setdefault(j, {})
        by_step[k] = msg
        newest = self._newest_step.get(j, k)
        if k >= newest:
            newest = self._newest_step[j] = k
        if len(by_step) > 4 * self.spc:
            for old in [s for s in by_step if s < newest - 2 * self.spc]:
                del by_step[old]

    def _lockstep_poses(self, g: int, t: float, own: ArrayLike) -> NDArray[np.float64] | None:
        """Lock-step: the poses (N − 1, 3) of the other robots at plant step g (time t), for the safety filter.

        A POSE carries the input applied from its step on, so a robot sends its POSE of step g only after its
        filter of step g: the filter of step g waits (bounded by wait_s, as every lock-step wait) for the POSE of
        s, the last POSE step before g (g − 1 with pose_every 1), from every robot that runs at s (the fault
        schedule), and moves each on by its input with the robot's plant (`plant.default_plant`, what moves a
        simulated robot) for the g − s steps: with pose_every 1 exactly the poses at g the simulator's filter
        takes. A robot that does not run at s stands where its last run ended (its last POSE moved on to that
        step); one never heard is left out (a restarted process hears no POSE of a robot killed before it
        started). At the team's first step: the scenario's initial poses.

        A running robot whose last heard POSE, moved at its speed limit for the steps since, cannot be within the
        filter's reach of this robot's pose `own` (3,) at g is neither waited for nor returned: beyond the reach
        a robot changes no command (the simulator's filter leaves it out too), and waiting every step for every
        robot made a lock-step team pay a message round trip per plant step."""
        su, n = self.setup, self.setup.n_agents
        others = [j for j in range(n) if j != self.i]
        if not others:
            return None
        if g == 0:
            return np.array(su.poses0[others], dtype=float)
        s = (g - 1) // self.pose_every * self.pose_every
        running = su.alive_in(s // self.spc)
        v, far = self._reach_floats
        ox, oy = np.asarray(own, dtype=float).reshape(3)[:2].tolist()

        def near(j: int) -> bool:  # robot j may be within the filter's reach at step g
            by_step = self.step_poses.get(j)
            if not by_step or not math.isfinite(v[j]):
                return True
            k = self._newest_step[j]  # (this runs for every robot at every plant step: no max over the steps)
            x, y = by_step[k].pose[:2]
            gap = float(np.hypot(x - ox, y - oy))
            return gap - v[j] * abs(g - k) * su.plant_dt <= far * (1.0 + 1e-9) + 1e-9

        skip = {j for j in others if running[j] and not near(j)}
        others = [j for j in others if j not in skip]
        due = [j for j in others if running[j]]
        missing = lambda: [j for j in due if s not in self.step_poses.get(j, {})]  # noqa: E731
        self._wait(lambda: not missing(), t, None, f"POSE of step {s}", missing)
        out = []
        for j in others:
            by_step = self.step_poses.get(j, {})
            if running[j]:
                k, end = s, g
            else:  # stopped since the start of its run of dead cycles
                c = s // self.spc
                while c > 0 and not su.alive_in(c - 1)[j]:
                    c -= 1
                end = c * self.spc
                k = max((h for h in by_step if h <= end), default=-1)
                if k < 0:
                    if end == 0:
                        out.append(np.array(su.poses0[j], dtype=float))
                    continue
            m = by_step[k]
            pose = np.array(m.pose, dtype=float)
            if end > k:
                pose = self._plant(j).step(pose[None], np.array([m.inputs], dtype=float), (end - k) * su.plant_dt)[0]
            out.append(pose)
        return np.array(out, dtype=float).reshape(-1, 3) if out else None

    @functools.cached_property
    def _reach(self) -> tuple[NDArray[np.float64], float]:
        """(each robot's speed limit (N,) [m/s], the safety filter's reach [m] for the fastest ε-point)."""
        su = self.setup
        assert su.safety is not None  # only asked for with the filter on
        lim = np.asarray(su.limits, dtype=float)
        v = lim[:, V_MAX]
        return v, reach(su.safety, float(v.max()), float(np.hypot(v, lim[:, EPS] * lim[:, OMEGA_MAX]).max()))

    @functools.cached_property
    def _reach_floats(self) -> tuple[list[float], float]:
        """`_reach` with the speed limits as a list of floats (what `_lockstep_poses` reads per robot and step)."""
        v, far = self._reach
        return v.tolist(), far

    def _plant(self, j: int) -> Plant:
        if j not in self._plants:
            self._plants[j] = default_plant(self.setup.limits[j : j + 1])
        return self._plants[j]

    def _sleep_until(self, t_team: float) -> None:
        assert self.start_time is not None
        while True:
            self.pump(t_team)
            left = self.start_time + t_team - self.clock()
            if left <= 0:
                return
            time.sleep(min(left, 0.002))

    def run(self) -> None:
        """Cycles until the last waypoint is reached or the duration is over; publishes the final POSE."""
        if not self.lockstep and self.start_time is None:
            raise ValueError("wall-clock mode needs a start time (--start-at)")
        if not self.lockstep:  # started late (or restarted): begin with the next whole cycle
            late = self.now(0.0) / self.setup.mpc.delta_execute
            if late > self.cycle:
                self.cycle = int(late) + 1
        while self.run_cycle():
            pass
        t = self.cycle * self.setup.mpc.delta_execute
        self._publish_pose(t, self.robot.pose(), np.zeros(2))
        gate = getattr(getattr(self.transport, "inner", self.transport), "gate", None)
        if gate is not None:  # what the transport rejected before queueing (forgeries, floods)
            self.log({"event": "gate", **gate.report(), "wall": self.clock()})
        self.log({"event": "done", "cycle": self.cycle, "drops": {str(k): v for k, v in self.decoder.drops.items()},
                  "missing": self.stats.missing, "rounds": self.stats.rounds, "skipped": self.stats.skipped,
                  "goals_missed": self.stats.goals_missed, "unlisted": self.stats.unlisted,
                  "wall": self.clock()})  # fmt: skip


class GoalBroadcaster:
    """The only central act: from the agents' SWITCH reports of cycle c, the waypoint index of cycle c + 1.

    The goal rule is the controller's (`controller.GoalRule`): it advances when the mean of the executed leader
    positions (over the reporting agents, in id order) is within the waypoint radius; at the last waypoint it
    reports `reached`. copies: how many times each GOAL is sent (wall clock: `GOAL_COPIES`): a node that misses
    the GOAL of a waypoint switch negotiates its cycle for the old waypoint while its neighbours take the new one.
    """

    def __init__(self, setup: TeamSetup, transport: Transport, key: bytes | MemberKeys, team: str = "team",
                 copies: int = 1) -> None:  # fmt: skip
        self.setup = setup
        self.transport = transport
        self.key = key
        self.team = team_id(team)
        self.copies = copies
        self.seq = SequenceCounter()
        self.rule = GoalRule(setup.waypoints, setup.waypoint_radius)
        self.decided = -1  # last cycle decided

    @property
    def wp(self) -> int:
        return self.rule.waypoint

    @property
    def reached(self) -> bool:
        return self.rule.reached

    def decide(self, cycle: int, reports: dict[int, SwitchMessage], t: float) -> GoalMessage:
        """Decide and publish the goal of cycle + 1 from the reports of `cycle` (agent id → SWITCH)."""
        self.rule.update(np.array([reports[j].leader_pose[:2] for j in sorted(reports)]).reshape(-1, 2))
        msg = GoalMessage(self.team, BROADCASTER_ID, self.seq.next(), t, cycle + 1, self.wp, self.reached)
        self.transport.publish_round(encode(msg, self.key))
        for _ in range(self.copies - 1):  # each copy its own sequence number (the decoders drop replays)
            self.transport.publish_round(encode(dataclasses.replace(msg, seq=self.seq.next()), self.key))
        self.decided = cycle
        return msg
