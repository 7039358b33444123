"""The recorder: subscribes to every message of a team and fills a `RunResult` (so run files match `run`).

It also hosts the `GoalBroadcaster` (the only central act): once the SWITCH reports of cycle c are in (all
expected agents in lock-step mode; in wall-clock mode all alive agents, or whoever reported within a short
grace time) it publishes the goal of cycle c + 1.

Poses are recorded at the nodes' POSE rate (every `pose_every` plant steps) and carried forward over gaps: a
dead robot keeps its last pose, where a robot whose controller died stands (still an obstacle to the others),
so every row is finite and `plot`, `animate` and the formation measure work unchanged; which samples arrived
is in run.json (`recorder.heard`, `recorder.last_heard_s`). The desired points are recomputed from each
agent's SWITCH reports with `formation.desired_points`; the inputs of the final row are NaN, as in `simulate`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from formation_mpc.consensus import angle_spread, spread
from formation_mpc.formation import desired_points
from formation_mpc.metrics import min_separation
from formation_mpc.obstacles import clearance
from formation_mpc.result import RunResult
from formation_mpc.runlog import CYCLE_FIELDS, STEP_FIELDS, ChunkLog
from formation_mpc.runtime.messages import Drop, GoalMessage, MemberKeys, PoseMessage, SwitchMessage, encode
from formation_mpc.runtime.node import BROADCASTER_ID, GOAL_COPIES, GoalBroadcaster, team_decoder
from formation_mpc.runtime.transport import Transport
from formation_mpc.setup import TeamSetup
from formation_mpc.unicycle import step_exact


class Recorder:
    """Listens to team `team` on `transport` (authenticating with `key`) and decides the goals.

    lockstep: decide a goal only when every agent that runs in the cycle (the fault schedule) reported;
    grace_s: in wall-clock mode, how long after the first report of a cycle to wait for the rest [s];
    start_time: epoch of cycle 0 (wall mode).
    """

    def __init__(
        self,
        setup: TeamSetup,
        transport: Transport,
        key: bytes | MemberKeys,
        team: str = "team",
        *,
        lockstep: bool = True,
        start_time: float | None = None,
        grace_s: float | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.setup = setup
        self.transport = transport
        self.lockstep = lockstep
        self.start_time = start_time
        self.clock = clock
        self.grace_s = 0.1 * setup.mpc.delta_execute if grace_s is None else grace_s
        # A recorder keeps what the nodes sent however late it comes (nodes on a busy computer fall behind real
        # time): messages are authenticated and replay-checked by sequence number, so only one older than the run
        # itself is stale.
        cycles = math.ceil(setup.duration / setup.mpc.delta_execute - 1e-9)
        self.decoder = team_decoder(
            setup, team, key, lockstep=lockstep, max_age_cycles=cycles + 4.0, transport=transport
        )
        self.broadcaster = GoalBroadcaster(setup, transport, key, team, copies=1 if lockstep else GOAL_COPIES)
        self.expected = set(range(setup.n_agents))
        self.poses: dict[int, dict[int, tuple[tuple[float, ...], tuple[float, ...]]]] = {}  # step → agent → (p, u)
        self.switches: dict[int, dict[int, SwitchMessage]] = {}  # cycle → agent → report
        self.first_report: dict[int, float] = {}
        self.goals: dict[int, GoalMessage] = {}
        self.done = False
        self.reached_cycle: int | None = None  # the cycle at whose switch the last waypoint was reached
        self.heard = np.zeros((0, setup.n_agents), dtype=bool)
        self._times = np.zeros(0)
        self._repeat_at = 0.0
        self._em: _Emitter | None = None
        self._streaming = False

    def now(self) -> float:
        if self.lockstep or self.start_time is None:
            return 0.0
        return self.clock() - self.start_time

    def pump(self) -> None:
        """File what arrived; decide every goal that is due."""
        now = self.now()
        for data in self.transport.receive():
            msg = self.decoder.decode(data, now)
            if isinstance(msg, Drop) or msg.sender >= self.setup.n_agents:
                continue
            if isinstance(msg, PoseMessage):
                k = round(msg.time / self.setup.plant_dt)
                self.poses.setdefault(k, {})[msg.sender] = (msg.pose, msg.inputs)
            elif isinstance(msg, SwitchMessage):
                self.switches.setdefault(msg.cycle, {})[msg.sender] = msg
                self.first_report.setdefault(msg.cycle, time.monotonic())
        self._decide()
        self._repeat_goal()

    def _repeat_goal(self) -> None:
        """Lock-step: while the team waits for a rejoining node, repeat the goal of its cycle (every 0.25 s): a
        restarted process may have missed it."""
        if not self.lockstep or not self.goals:
            return
        c = max(self.goals)
        if time.monotonic() < self._repeat_at or not any(f.action == "rejoin" and f.cycle == c
                                                         for f in self.setup.faults):  # fmt: skip
            return
        self._repeat_at = time.monotonic() + 0.25
        b = self.broadcaster
        b.transport.publish_round(encode(dataclasses.replace(self.goals[c], seq=b.seq.next()), b.key))

    def _decide(self) -> None:
        b = self.broadcaster
        for c in sorted(self.switches):
            if c <= b.decided:  # after the last waypoint, too: a node that missed `reached` hears it again
                continue
            reports = self.switches[c]
            if self.lockstep:  # every agent the fault schedule runs in cycle c
                ready = set(np.flatnonzero(self.setup.alive_in(c)).tolist()) <= set(reports)
            else:
                alive = {j for j in self.transport.alive_peers() if j < self.setup.n_agents}
                ready = alive <= set(reports) or time.monotonic() - self.first_report[c] >= self.grace_s
            if not ready:
                return
            msg = b.decide(c, reports, float(reports[min(reports)].time))
            self.goals[c + 1] = msg
            if msg.reached and not self.done:
                self.done = True
                self.reached_cycle = c

    def _ends(self) -> tuple[float, float]:
        """(last step, last cycle) a run may hold: the run ends at the switch where the last waypoint was reached,
        as `simulate` stops there (a node that missed the news ran on alone)."""
        if self.reached_cycle is None:
            return math.inf, math.inf
        c_end = self.reached_cycle
        return round((c_end + 1) * self.setup.mpc.delta_execute / self.setup.plant_dt), c_end

    def result(self, wall_time: float = 0.0) -> RunResult:
        """The run so far as a `RunResult` (the arrays `io.write_run` writes)."""
        su = self.setup
        n = su.n_agents
        em = _Emitter(su)
        sink = _MemorySink(n)
        k_end, c_end = self._ends()
        em.emit(self, k_end, c_end, sink, final=True, prune=False)
        self._em = em
        self.heard = np.array(em.heard, dtype=bool).reshape(-1, n)
        self._times = np.array(em.times, dtype=float)
        a = sink.arrays()
        reached = any(g.reached for g in self.goals.values())
        poses = a["poses"]
        return RunResult(
            time=a["time"], poses=poses, inputs=a["inputs"], desired=a["desired"], cycle_time=a["cycle_time"],
            theta=a["theta"], leader=a["leader"], theta_spread=a["theta_spread"], leader_spread=a["leader_spread"],
            team_cost=a["team_cost"], goal=a["goal"], waypoint_index=a["waypoint_index"], tau=su.tau,
            obstacles=su.obstacles, waypoints=su.waypoints, reached=reached, wall_time=wall_time,
            # as `simulate` computes them, from the (carried-forward) logged poses
            min_clearance=clearance(poses[:, :, :2], su.obstacles).min(axis=1),
            min_separation=min_separation(poses[:, :, :2]) if n >= 2 else np.full(poses.shape[0], np.inf),
        )  # fmt: skip

    def stream(self, log: ChunkLog, final: bool = False) -> None:
        """Write the settled records into `log` (`runlog.ChunkLog`) and forget them (bounded memory): the steps
        two cycles older than the newest pose heard (later reports of them would come too late anyway) and the
        cycles they need; final: everything left (the last row's inputs NaN, as in `simulate`)."""
        su = self.setup
        if self._em is None or not self._streaming:
            self._em, self._streaming = _Emitter(su), True
        k_end, c_end = self._ends()
        if final:
            k_upto, c_upto = k_end, c_end
        else:
            if not self.poses:
                return
            k_upto = min(max(self.poses) - 2 * round(su.mpc.delta_execute / su.plant_dt), k_end)
            c_upto = min(math.floor((k_upto * su.plant_dt + 1e-9) / su.mpc.delta_execute) - 1, c_end)
        self._em.emit(self, k_upto, c_upto, log, final=final, prune=True)
        self.heard = np.array(self._em.heard, dtype=bool).reshape(-1, su.n_agents)
        self._times = np.array(self._em.times, dtype=float)

    def dead_robots(self, cycles: float = 2.0) -> list[int]:
        """Agents not heard (POSE) during the last `cycles` cycles of the records: robots whose node died."""
        times, heard = self._times, self.heard
        if times.shape[0] == 0:
            return []
        since = times[-1] - cycles * self.setup.mpc.delta_execute
        return [j for j in range(heard.shape[1]) if not heard[times >= since - 1e-9, j].any()]

    def meta(self) -> dict:
        """What run.json records about the recording (JSON-able; call after `result` or the final `stream`).

        drops: decoder drops per reason; heard: one string per logged row, '1' where agent j's POSE of that
        time arrived and '0' where its last pose was carried forward (a dead, restarting or lossy robot);
        last_heard_s: per agent, the last logged time with its own POSE [s] (null if never); dead: the agents
        not heard during the last two cycles (`dead_robots`).
        """
        heard = self.heard
        times = self._times
        last = [float(times[np.flatnonzero(heard[:, j])[-1]]) if heard[:, j].any() else None
                for j in range(heard.shape[1])]  # fmt: skip
        return {
            "drops": {str(k): v for k, v in self.decoder.drops.items()},
            "heard": ["".join("1" if h else "0" for h in row) for row in heard],
            "last_heard_s": last,
            "dead": self.dead_robots(),
        }


class _MemorySink:
    """Rows of steps and cycles kept in memory (the in-memory `Recorder.result`)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.steps: dict[str, list] = {k: [] for k in ("time", "poses", "inputs", "desired")}
        self.cycles: dict[str, list] = {k: [] for k in CYCLE_FIELDS}

    def add_step(self, **row: Any) -> None:
        for k, v in self.steps.items():
            v.append(row[k])

    def add_cycle(self, **row: Any) -> None:
        for k, v in self.cycles.items():
            v.append(row[k])

    def arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for k, v in {**self.steps, **self.cycles}.items():
            spec, dt = STEP_FIELDS[k] if k in STEP_FIELDS else CYCLE_FIELDS[k]
            shape = tuple(self.n if d == "N" else int(d) for d in spec)
            out[k] = np.array(v, dtype=dt).reshape(-1, *shape)
        out["waypoint_index"] = out["waypoint_index"].astype(np.int64)
        return out


class _Emitter:
    """Turns a recorder's per-step poses and per-cycle reports into rows, in order, in one or several calls:
    poses carried forward over gaps, desired points from each agent's executed values (the reports
    switched to so far), the last step row held back until the next one or the final call."""

    def __init__(self, setup: TeamSetup) -> None:
        n = setup.n_agents
        self.setup = setup
        self.last = setup.poses0.copy()
        self.th = np.broadcast_to(setup.theta0, (n, 4)).copy()
        self.ld = np.broadcast_to(setup.leader0, (n, 3)).copy()
        self.ts = np.zeros(n)
        self.queue: list[tuple[float, NDArray[np.float64], NDArray[np.float64]]] = []
        self.emitted_k: float = -1
        self.emitted_c: float = -1
        self.held: dict[str, Any] | None = None
        self.heard: list[NDArray[np.bool_]] = []
        self.times: list[float] = []

    def emit(self, rec: Recorder, k_upto: float, c_upto: float, sink: Any, *, final: bool, prune: bool) -> None:
        su = self.setup
        n = su.n_agents
        for c in sorted(c for c in rec.switches if self.emitted_c < c <= c_upto and rec.switches[c]):
            rep = rec.switches[c]
            theta = np.full((n, 4), np.nan)
            leader = np.full((n, 3), np.nan)
            for j, m in rep.items():
                theta[j] = m.theta
                leader[j] = m.leader_pose
            alive = ~np.isnan(theta[:, 0])
            wp = rep[min(rep)].waypoint
            t_c = (c + 1) * su.mpc.delta_execute
            sink.add_cycle(cycle_time=t_c, theta=theta, leader=leader, theta_spread=spread(theta, alive),
                           leader_spread=np.array([spread(leader[:, :2], alive).max(),
                                                   angle_spread(leader[:, 2], alive)]),
                           team_cost=float(np.nansum([rep[j].cost for j in sorted(rep)])),
                           goal=su.waypoints[min(wp, len(su.waypoints) - 1)], waypoint_index=wp,
                           optimality_gap=None)  # fmt: skip
            self.queue.append((t_c, theta, leader))
            self.emitted_c = c
            if prune and c <= rec.broadcaster.decided:
                del rec.switches[c]
                rec.first_report.pop(c, None)
        for k in sorted(k for k in rec.poses if self.emitted_k < k <= k_upto):
            inputs = np.full((n, 2), np.nan)
            heard = np.zeros(n, dtype=bool)
            for j, (p, u) in rec.poses[k].items():
                self.last[j] = p
                inputs[j] = u
                heard[j] = True
            t = float(np.float64(k) * su.plant_dt)
            while self.queue and self.queue[0][0] <= t + 1e-9:
                t_c, theta, leader = self.queue.pop(0)
                ok = ~np.isnan(theta[:, 0])
                self.th[ok], self.ld[ok], self.ts[ok] = theta[ok], leader[ok], t_c
            lead = step_exact(self.ld, self.th[:, 2], self.th[:, 3], t - self.ts)
            desired = desired_points(su.tau, lead[:, :2], lead[:, 2], self.th[:, 0], self.th[:, 1])
            if self.held is not None:
                sink.add_step(**self.held)
            self.held = {"time": t, "poses": self.last.copy(), "inputs": inputs, "desired": desired, "heard": heard}
            self.heard.append(heard)
            self.times.append(t)
            self.emitted_k = k
        if prune:
            for k in [k for k in rec.poses if k <= self.emitted_k]:
                del rec.poses[k]
        if final and self.held is not None:
            self.held["inputs"] = np.full((n, 2), np.nan)  # the final row: no input applied from it
            sink.add_step(**self.held)
            self.held = None


__all__ = ["BROADCASTER_ID", "Recorder"]
