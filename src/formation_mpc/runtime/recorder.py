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
import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from formation_mpc.consensus import angle_spread, spread
from formation_mpc.formation import desired_points
from formation_mpc.metrics import min_separation
from formation_mpc.obstacles import clearance
from formation_mpc.result import RunResult
from formation_mpc.runtime.messages import Drop, GoalMessage, MemberKeys, PoseMessage, SwitchMessage, encode
from formation_mpc.runtime.node import BROADCASTER_ID, GoalBroadcaster, team_decoder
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
        self.decoder = team_decoder(setup, team, key, lockstep=lockstep, max_age_cycles=4.0)
        self.broadcaster = GoalBroadcaster(setup, transport, key, team)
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

    def result(self, wall_time: float = 0.0) -> RunResult:
        """The run so far as a `RunResult` (the arrays `io.write_run` writes)."""
        su = self.setup
        n = su.n_agents
        steps = sorted(self.poses)
        cycles = sorted(c for c in self.switches if self.switches[c])
        if self.reached_cycle is not None:
            # the run ends at that switch, as `simulate` stops there (a node that missed the news ran on alone)
            c_end = self.reached_cycle
            k_end = round((c_end + 1) * su.mpc.delta_execute / su.plant_dt)
            steps = [k for k in steps if k <= k_end]
            cycles = [c for c in cycles if c <= c_end]
        poses = np.full((len(steps), n, 3), np.nan)
        inputs = np.full((len(steps), n, 2), np.nan)
        last = su.poses0.copy()
        self.heard = np.zeros((len(steps), n), dtype=bool)  # which (time, agent) samples arrived (others carried)
        for row, k in enumerate(steps):
            for j, (p, u) in self.poses[k].items():
                last[j] = p
                inputs[row, j] = u
                self.heard[row, j] = True
            poses[row] = last
        if steps:
            inputs[-1] = np.nan  # the final row: no input applied from it (as in `simulate`)
        time_arr = np.array(steps, dtype=float) * su.plant_dt
        self._times = time_arr
        theta = np.full((len(cycles), n, 4), np.nan)
        leader = np.full((len(cycles), n, 3), np.nan)
        cost = np.zeros(len(cycles))
        wp = np.zeros(len(cycles), dtype=np.int64)
        t_cycle = np.array([(c + 1) * su.mpc.delta_execute for c in cycles])
        for row, c in enumerate(cycles):
            rep = self.switches[c]
            for j, m in rep.items():
                theta[row, j] = m.theta
                leader[row, j] = m.leader_pose
            cost[row] = float(np.nansum([rep[j].cost for j in sorted(rep)]))
            wp[row] = rep[min(rep)].waypoint
        alive = ~np.isnan(theta[:, :, 0])
        th_spread = np.array([spread(theta[r], alive[r]) for r in range(len(cycles))]).reshape(-1, 4)
        ld_spread = np.array([[spread(leader[r, :, :2], alive[r]).max(), angle_spread(leader[r, :, 2], alive[r])]
                              for r in range(len(cycles))]).reshape(-1, 2)  # fmt: skip
        desired = self._desired(time_arr, cycles, theta, leader, t_cycle)
        reached = any(g.reached for g in self.goals.values())
        return RunResult(
            time=time_arr, poses=poses, inputs=inputs, desired=desired, cycle_time=t_cycle, theta=theta,
            leader=leader, theta_spread=th_spread, leader_spread=ld_spread, team_cost=cost,
            goal=su.waypoints[np.minimum(wp, len(su.waypoints) - 1)].reshape(-1, 2), waypoint_index=wp, tau=su.tau,
            obstacles=su.obstacles, waypoints=su.waypoints, reached=reached, wall_time=wall_time,
            # as `simulate` computes them, from the (carried-forward) logged poses
            min_clearance=clearance(poses[:, :, :2], su.obstacles).min(axis=1),
            min_separation=min_separation(poses[:, :, :2]) if n >= 2 else np.full(len(steps), np.inf),
        )  # fmt: skip

    def meta(self) -> dict:
        """What run.json records about the recording (JSON-able; call after `result`).

        drops: decoder drops per reason; heard: one string per logged row, '1' where agent j's POSE of that
        time arrived and '0' where its last pose was carried forward (a dead, restarting or lossy robot);
        last_heard_s: per agent, the last logged time with its own POSE [s] (null if never).
        """
        heard = self.heard
        times = self._times
        last = [float(times[np.flatnonzero(heard[:, j])[-1]]) if heard[:, j].any() else None
                for j in range(heard.shape[1])]  # fmt: skip
        return {
            "drops": {str(k): v for k, v in self.decoder.drops.items()},
            "heard": ["".join("1" if h else "0" for h in row) for row in heard],
            "last_heard_s": last,
        }

    def _desired(self, times, cycles, theta, leader, t_cycle) -> NDArray[np.float64]:
        """Commanded desired points (T, N, 2) from each agent's executed values at each time."""
        su = self.setup
        n = su.n_agents
        th = np.broadcast_to(su.theta0, (n, 4)).copy()
        ld = np.broadcast_to(su.leader0, (n, 3)).copy()
        ts = np.zeros(n)
        out = np.empty((times.shape[0], n, 2))
        row = 0
        for k, t in enumerate(times):
            while row < len(cycles) and t_cycle[row] <= t + 1e-9:
                ok = ~np.isnan(theta[row, :, 0])
                th[ok], ld[ok], ts[ok] = theta[row, ok], leader[row, ok], t_cycle[row]
                row += 1
            lead = step_exact(ld, th[:, 2], th[:, 3], t - ts)
            out[k] = desired_points(su.tau, lead[:, :2], lead[:, 2], th[:, 0], th[:, 1])
        return out


__all__ = ["BROADCASTER_ID", "Recorder"]
