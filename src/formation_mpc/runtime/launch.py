"""`formation-mpc launch`: one node per robot plus the recorder, then the same run files as `formation-mpc run`.

Transports:

* ``zenoh``: one `formation-mpc node` *process* per robot (own process group), each a Zenoh peer listening on
  its own loopback port and dialling every other, plus one `formation-mpc record` process: the recorder (with
  the goal broadcaster), a passive Zenoh peer that writes the run files; the launcher reads them back.
  Start handshake: every node prints ``READY`` once its session is open, its kernels are loaded and it sees
  all its peers, the recorder once its session is open; the launcher then writes ``START <epoch>`` to every
  stdin. When every node has exited it writes ``STOP`` to the recorder and waits (bounded) for its files.
  Every process is stopped on exit, Ctrl-C or failure (SIGTERM to its group, bounded wait, then SIGKILL).
* ``inproc``: the nodes run as *threads* of the launcher's process on one `InProcBus` (tests, single host);
  the same Node code, the GIL serializes them, so use it for lock-step runs.

A scenario's `faults` need lock-step mode: a node stops at its kill (exits, over Zenoh), and for its rejoin
a fresh node takes over the robot where it stood (`node --lockstep --rejoin --rejoin-cycle C`, or a new thread).

A team secret is drawn per run and kept in the launcher's memory; each member (robot, recorder) gets its own key
file derived from it (``OUT/keys/member-<id>.json``, mode 0600: its pair keys and its Zenoh link credentials,
see `keys.write_member_files`), so no member can sign as another and a process without a key file cannot
link to the team (docs/security.md).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formation_mpc.errors import RunError, UsageError
from formation_mpc.inputs import check_output_dir
from formation_mpc.result import RunResult
from formation_mpc.runlog import clear_run_files
from formation_mpc.runtime.keys import write_member_files
from formation_mpc.runtime.messages import Gate, Kind, MemberKeys
from formation_mpc.runtime.node import BROADCASTER_ID, Node, SimulatedRobot, runtime_support
from formation_mpc.runtime.recorder import Recorder
from formation_mpc.runtime.transport import InProcBus
from formation_mpc.scenario import check_run_plan, load_scenario
from formation_mpc.setup import TeamSetup

TEAM = "team"
#: Environment variable holding the launcher's process id, set for the processes it starts (`die_with_launcher`).
LAUNCHER_PID_ENV = "FORMATION_MPC_LAUNCHER_PID"


def launcher_gone() -> bool:
    """In a process a launcher started: whether that launcher is no longer its parent (it died)."""
    launcher = os.environ.get(LAUNCHER_PID_ENV)
    return bool(launcher) and str(os.getppid()) != launcher


def die_with_launcher(sig: int = signal.SIGTERM) -> None:
    """In a process a launcher started: get signal sig when the launcher dies, even by SIGKILL (Linux
    PR_SET_PDEATHSIG through ctypes), and stop at once if it is gone already. No-op elsewhere."""
    launcher = os.environ.get(LAUNCHER_PID_ENV)
    if not launcher or not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(sig), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != launcher:  # the launcher died before the signal was armed
        raise KeyboardInterrupt


@dataclass
class LaunchResult:
    """What a launch produced: the recorded run, the summary written, per-node event logs."""

    result: RunResult
    summary: dict[str, Any]
    out: Path
    events: dict[int, list[dict]] = field(default_factory=dict)
    recorder_drops: dict[str, int] = field(default_factory=dict)
    heard: Any = None  # (T, N) bool: pose samples the recorder received (the rest carried forward)
    security: dict[str, Any] = field(default_factory=dict)  # what the members' gates rejected (`security_report`)
    dead: dict[int, int] = field(default_factory=dict)  # robot → exit code of its node, for nodes that failed
    last_heard: list[float | None] = field(default_factory=list)  # per robot, the last logged time with its POSE


def security_report(events: dict[int, list[dict]], recorder_gate: dict | None) -> dict[str, Any]:
    """What every member's transport rejected before queueing: per member (robot ids, "recorder") its gate's
    counters, and in total the messages rejected, the flood seconds and the highest rejection rate."""
    members: dict[str, dict] = {}
    for i, evs in events.items():
        gate = next((e for e in reversed(evs) if e.get("event") == "gate"), None)
        if gate is not None:
            members[str(i)] = {k: v for k, v in gate.items() if k not in ("event", "wall")}
    if recorder_gate:
        members["recorder"] = recorder_gate
    return {
        "rejected": sum(sum(m.get("rejected", {}).values()) for m in members.values()),
        "floods": sum(int(m.get("floods", 0)) for m in members.values()),
        "peak_rejected_per_s": max((float(m.get("peak_rejected_per_s", 0.0)) for m in members.values()), default=0.0),
        "members": members,
    }


def realtime_report(events: dict[int, list[dict]], delta_execute: float) -> dict[str, Any]:
    """How far wall-clock nodes fell behind real time, from their event logs: cycle c of a node should start at
    its start time + c δ_execute; `lag_s` is the largest delay of a cycle start over the nodes (0 when none was
    late or no node logged a cycle), `stale` the neighbours' messages the nodes dropped as too old, `skipped`
    the gradient rounds they skipped because the rounds' deadlines had passed, `rounds` the rounds they ran."""
    lag = 0.0
    stale = skipped = rounds = 0
    for evs in events.values():
        start = next((e.get("start_time") for e in evs if e.get("event") == "start"), None)
        for e in evs:
            if e.get("event") == "cycle" and start is not None and "wall" in e:
                lag = max(lag, float(e["wall"]) - (float(start) + int(e["cycle"]) * delta_execute))
            elif e.get("event") == "done":
                stale += int((e.get("drops") or {}).get("stale", 0))
                skipped += int(e.get("skipped", 0))
                rounds += int(e.get("rounds", 0))
    return {"lag_s": lag, "stale": stale, "skipped": skipped, "rounds": rounds}


#: The share of the rounds skipped (of those run and skipped) above which a launch warns.
SKIPPED_WARN = 0.1


def realtime_warning(report: dict[str, Any], delta_execute: float) -> str | None:
    """One line when the nodes fell more than a cycle behind real time or skipped more than `SKIPPED_WARN` of
    their rounds (None otherwise): what happened, why it matters and what to do."""
    skipped, total = report.get("skipped", 0), report.get("skipped", 0) + report.get("rounds", 0)
    if report["lag_s"] <= delta_execute and skipped <= SKIPPED_WARN * total:
        return None
    import os

    load = f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; " if hasattr(os, "getloadavg") else ""
    return (
        f"warning: the nodes fell up to {report['lag_s']:.1f} s behind real time ({load}a cycle is "
        f"{delta_execute:g} s), skipped {skipped} of {total} rounds whose deadline had passed and dropped "
        f"{report['stale']} of their neighbours' messages as too old, so this run is not what the team does in "
        "real time: stop other work, run fewer robots, or use --lockstep"
    )


def _setup(scenario: str, overrides: list[str], duration: float | None, lockstep: bool) -> tuple[Any, TeamSetup]:
    """The scenario and its task, checked for the runtime before anything starts (one-line ValueError)."""
    scn = load_scenario(scenario, list(overrides) + ([f"world.duration={duration}"] if duration else []))
    check_run_plan(scn)
    setup = TeamSetup.from_scenario(scn)
    runtime_support(setup, lockstep=lockstep)
    return scn, setup


def _drop(drop_p: float, setup: TeamSetup) -> float:
    """The drop probability of received messages: the flag's if given (> 0), else the scenario's."""
    return drop_p if drop_p > 0 else setup.graph.drop_probability


def run_inproc(
    scenario: str,
    overrides: list[str] = (),  # type: ignore[assignment]
    out: Path | None = None,
    *,
    duration: float | None = None,
    lockstep: bool = True,
    drop_p: float = 0.0,
    seed: int = 0,
    pose_every: int | None = None,
    timeout_s: float = 600.0,
    rounds_per_step: int | None = None,
) -> LaunchResult:
    """All nodes as threads on one `InProcBus`; returns the recorded run, written into `out` (default
    results/<name>-launch) as `formation-mpc run` writes one: the records stream to out/chunks while the run goes,
    so Ctrl-C (KeyboardInterrupt) or a failed node leaves a partial run (final files, marked partial) and the
    exception goes on; the node threads are cut off the bus first. rounds_per_step: each node's (`Node`)."""
    from formation_mpc.io import run_metadata
    from formation_mpc.runlog import ChunkLog

    scn, setup = _setup(scenario, list(overrides), duration, lockstep)
    drop_p = _drop(drop_p, setup)
    out = out if out is not None else Path("results") / f"{scn.name}-launch"
    check_output_dir(out)
    clear_run_files(out)  # a launch into an earlier run's folder (--force): none of its run files stay
    # before the team's start time is set: run_metadata runs git, which can take a while on a loaded machine
    meta = {**run_metadata(), "seed": scn.seed, "scenario": scn.to_dict(), "transport": "inproc", "lockstep": lockstep}
    log = ChunkLog(out, setup.n_agents, tau=setup.tau, obstacles=setup.obstacles, waypoints=setup.waypoints,
                   meta=meta, extra_steps={"heard": (("N",), "?")})  # fmt: skip
    secret = os.urandom(32)
    members = [*range(setup.n_agents), BROADCASTER_ID]
    keys = {m: MemberKeys.derive(secret, m, members) for m in members}
    del secret
    bus = InProcBus(drop_p=0.0)
    start = time.time() + 1.0
    rec = Recorder(setup, bus.connect(BROADCASTER_ID, member_gate(keys[BROADCASTER_ID], recorder=True)),
                   keys[BROADCASTER_ID], TEAM, lockstep=lockstep, start_time=start)  # fmt: skip
    events: dict[int, list[dict]] = {i: [] for i in range(setup.n_agents)}
    transports = []
    for i in range(setup.n_agents):
        tr = bus.connect(i, member_gate(keys[i]))
        if drop_p > 0:
            import random

            from formation_mpc.runtime.transport import FaultyTransport

            tr = FaultyTransport(tr, drop_p, 0.0, random.Random(f"{seed}/{i}"))
        transports.append(tr)
    nodes = [Node(setup, i, transports[i], keys[i], TEAM, lockstep=lockstep, start_time=start,
                  pose_every=pose_every, log=events[i].append, rounds_per_step=rounds_per_step)
             for i in range(setup.n_agents)]  # fmt: skip
    errors: list[BaseException] = []
    rejoins = {i: [f.cycle for f in setup.faults if f.agent == i and f.action == "rejoin"]
               for i in range(setup.n_agents)}  # fmt: skip

    def _run(node: Node) -> None:
        try:
            node.run()
            # the scenario's faults (lock-step): a killed node stops; at its rejoin a fresh node (zero state,
            # the same robot, standing where it stopped) takes over, connected at once so it hears the reports
            while node.killed and (later := [c for c in rejoins[node.i] if c > node.cycle]):
                node.transport.close()
                node = Node(setup, node.i, bus.connect(node.i, member_gate(keys[node.i])), keys[node.i], TEAM,
                            lockstep=lockstep, start_time=start, pose_every=pose_every, log=events[node.i].append,
                            robot=node.robot, rounds_per_step=rounds_per_step)  # fmt: skip
                node.rejoin_lockstep(later[0])
                node.run()
        except BaseException as exc:  # reported by the launcher
            errors.append(exc)
        finally:
            node.transport.close()

    wall0 = time.perf_counter()
    wall = 0.0
    threads = [threading.Thread(target=_run, args=(nd,), daemon=True) for nd in nodes]

    def _finish(complete: bool, ended: str | None) -> dict[str, Any] | None:
        """The last records into the log, closed; the final files (None if nothing was logged)."""
        from formation_mpc.runlog import finalize

        rec.stream(log, final=True)
        reached = any(g.reached for g in rec.goals.values())
        log.close(complete=complete, reached=reached, ended=ended)
        if not log.rows["steps"]:
            return None
        gate = getattr(rec.transport, "gate", None)
        recorder = {**rec.meta(), "gate": gate.report() if gate is not None else None}
        return finalize(out, extra={"recorder": recorder}, loop_time=wall, exclude=rec.dead_robots())

    stop: list[int] = []  # SIGINT / SIGTERM seen: they stop the loop between two records, never inside one

    def _defer(signum: int, frame: object) -> None:
        stop.append(signum)

    deferred: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        deferred = {sig: signal.signal(sig, _defer) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        for th in threads:
            th.start()
        end = time.monotonic() + timeout_s
        next_stream = time.monotonic() + 0.5
        while any(th.is_alive() for th in threads) and time.monotonic() < end and not errors:
            if stop:
                raise KeyboardInterrupt
            rec.pump()
            if time.monotonic() >= next_stream:  # settled records to disk: bounded memory, nothing lost on Ctrl-C
                rec.stream(log)
                next_stream = time.monotonic() + 0.5
            time.sleep(0.0005)
        rec.pump()
        wall = time.perf_counter() - wall0
        if errors or any(th.is_alive() for th in threads):
            raise errors[0] if errors else RunError(f"in-process launch did not finish within {timeout_s} s")
    except BaseException as exc:
        wall = wall or time.perf_counter() - wall0
        for i in range(setup.n_agents):  # the node threads (daemons) lose the bus: they publish nothing more
            bus.kill(i)
        with contextlib.suppress(OSError, RunError):
            _finish(complete=False, ended="interrupted" if isinstance(exc, KeyboardInterrupt) else "failed")
        raise
    finally:
        for sig, handler in deferred.items():
            signal.signal(sig, handler)
    _finish(complete=True, ended=None)
    return read_launch(out, events)


# --------------------------------------------------------------------------------------------- processes


def _endpoint(host: str, port: int) -> str:
    return f"tcp/{host}:{int(port)}"


def free_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """`n` distinct TCP ports free on the IPv4 address `host` a moment ago (bound together, then released);
    UsageError naming --listen-host if `host` is not an address of this computer."""
    import socket

    sockets = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sockets.append(s)
            try:
                s.bind((host, 0))
            except OSError as exc:
                raise UsageError(f"--listen-host {host!r} is not an IPv4 address of this computer ({exc})") from None
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


def _node_cmd(scenario: str, overrides: list[str], i: int, key_file: Path, ports: list[int], *, lockstep: bool,
              drop_p: float, seed: int, pose_every: int | None, start_at: str, log_file: Path,
              lease_ms: int, rejoin: bool = False, initial_pose: Any = None, host: str = "127.0.0.1",
              zenoh_args: Sequence[str] = (), rejoin_cycle: int | None = None,
              rounds_per_step: int | None = None) -> list[str]:  # fmt: skip
    cmd = [sys.executable, "-m", "formation_mpc.cli", "node", "--scenario", scenario, "--id", str(i),
           "--transport", "zenoh", "--key-file", str(key_file), "--listen", _endpoint(host, ports[i]),
           "--connect", ",".join(_endpoint(host, p) for j, p in enumerate(ports) if j != i),
           "--drop", str(drop_p), "--seed", str(seed), "--start-at", start_at, "--log", str(log_file),
           "--lease-ms", str(lease_ms), *zenoh_args]  # fmt: skip
    for o in overrides:
        cmd += ["--set", o]
    if lockstep:
        cmd.append("--lockstep")
    if pose_every:
        cmd += ["--pose-every", str(pose_every)]
    if rounds_per_step:
        cmd += ["--rounds-per-step", str(rounds_per_step)]
    if rejoin:
        cmd.append("--rejoin")
    if rejoin_cycle is not None:
        cmd += ["--rejoin-cycle", str(rejoin_cycle)]
    if initial_pose is not None:
        cmd += ["--initial-pose", ",".join(repr(float(v)) for v in initial_pose)]
    return cmd


def _stop(procs: list[subprocess.Popen], wait_s: float = 3.0) -> None:
    """SIGTERM every process group, wait boundedly, then SIGKILL what is left."""
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
    end = time.monotonic() + wait_s
    for p in procs:
        try:
            p.wait(timeout=max(0.0, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=wait_s)


class ProcessTeam:
    """The node processes of one Zenoh launch; `kill(i)` / `restart(i)` for fault tests; `stop()` ends all."""

    def __init__(self, scenario: str, overrides: list[str], out: Path, *, lockstep: bool, drop_p: float, seed: int,
                 pose_every: int | None, n_agents: int, lease_ms: int = 500, host: str = "127.0.0.1",
                 zenoh_args: Sequence[str] = (), node_args: Callable[[int], list[str]] | None = None,
                 rounds_per_step: int | None = None) -> None:  # fmt: skip
        self.scenario, self.overrides, self.out = scenario, list(overrides), out
        self.rounds_per_step = rounds_per_step
        self.lockstep, self.drop_p, self.seed, self.pose_every = lockstep, drop_p, seed, pose_every
        self.n = n_agents
        self.lease_ms = lease_ms
        out.mkdir(parents=True, exist_ok=True)
        secret = os.urandom(32)  # the team secret: only in this process's memory
        self.members = [*range(n_agents), BROADCASTER_ID]
        self.key_files = write_member_files(out / "keys", secret, self.members)
        del secret
        self.host = host
        self.zenoh_args = list(zenoh_args)  # e.g. --connect ENDPOINT, --zenoh-mode, --zenoh-config (every process)
        self.node_args = node_args  # extra flags of node i (e.g. its ROS 2 interface)
        self.ports = free_ports(n_agents + 1, host)
        self.procs: dict[int, subprocess.Popen] = {}
        self.start_time: float | None = None
        self.logs: dict[int, Path] = {}
        self.restarts: dict[int, int] = {}

    def spawn(self, i: int, start_at: str = "stdin", restart: int = 0, initial_pose: Any = None,
              rejoin_cycle: int | None = None) -> subprocess.Popen:  # fmt: skip
        log = self.out / "nodes" / f"node-{i}{'-r' + str(restart) if restart else ''}.jsonl"
        log.parent.mkdir(parents=True, exist_ok=True)
        log.unlink(missing_ok=True)  # the node appends: a previous launch into the same --out must not mix in
        self.logs[i] = log
        cmd = _node_cmd(self.scenario, self.overrides, i, self.key_files[i], self.ports, lockstep=self.lockstep,
                        drop_p=self.drop_p, seed=self.seed + 1000 * restart, pose_every=self.pose_every,
                        start_at=start_at, log_file=log, lease_ms=self.lease_ms, rejoin=restart > 0,
                        initial_pose=initial_pose, host=self.host, zenoh_args=self.zenoh_args,
                        rejoin_cycle=rejoin_cycle, rounds_per_step=self.rounds_per_step)  # fmt: skip
        if self.node_args is not None:
            cmd += self.node_args(i)
        env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1",
                   **{LAUNCHER_PID_ENV: str(os.getpid())})  # fmt: skip
        with open(log.with_suffix(".err"), "w") as err:  # the child keeps its own copy of the descriptor
            p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, env=env,
                                 start_new_session=True, text=True)  # fmt: skip
        self.procs[i] = p
        return p

    def spawn_recorder(self, meta: dict[str, Any]) -> subprocess.Popen:
        """Start the recorder process (`formation-mpc record`), id BROADCASTER_ID, on the last port."""
        log = self.out / "nodes" / "recorder.err"
        log.parent.mkdir(parents=True, exist_ok=True)
        self.logs[BROADCASTER_ID] = log
        cmd = [sys.executable, "-m", "formation_mpc.cli", "record", "--scenario", self.scenario, "--out", str(self.out),
               "--key-file", str(self.key_files[BROADCASTER_ID]), "--listen", _endpoint(self.host, self.ports[-1]),
               "--connect", ",".join(_endpoint(self.host, p) for p in self.ports[:-1]), "--meta", json.dumps(meta),
               *self.zenoh_args]  # fmt: skip
        for o in self.overrides:
            cmd += ["--set", o]
        if self.lockstep:
            cmd.append("--lockstep")
        env = dict(os.environ, NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1",
                   **{LAUNCHER_PID_ENV: str(os.getpid())})  # fmt: skip
        with open(log, "w") as err:
            p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, env=env,
                                 start_new_session=True, text=True)  # fmt: skip
        self.procs[BROADCASTER_ID] = p
        return p

    def finish_recorder(self, timeout_s: float, abort: bool = False) -> None:
        """Tell the recorder the nodes are done (``STOP``; abort: ``ABORT``, the run was cut short and is written as
        a partial run); wait (bounded) until it wrote the run files."""
        p = self.procs[BROADCASTER_ID]
        if p.poll() is None:
            assert p.stdin is not None
            with contextlib.suppress(BrokenPipeError, OSError):
                p.stdin.write("ABORT\n" if abort else "STOP\n")
                p.stdin.flush()
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise RunError(f"the recorder did not write its files within {timeout_s} s") from None
        if p.returncode != 0:
            raise RunError(f"the recorder failed (code {p.returncode}); see {self.logs[BROADCASTER_ID]}")

    def wait_ready(self, ids: list[int], timeout_s: float) -> None:
        """Block until every node in ids printed READY (bounded); RuntimeError naming the missing ones."""
        pending: dict[Any, int] = {self.procs[i].stdout: i for i in ids}
        end = time.monotonic() + timeout_s
        while pending:
            left = end - time.monotonic()
            if left <= 0:
                raise RunError(f"nodes {sorted(pending.values())} not ready within {timeout_s} s")
            for i in pending.values():
                if self.procs[i].poll() is not None:
                    raise RunError(f"node {i} exited with code {self.procs[i].returncode} before it was ready "
                                       f"(see {self.logs[i].with_suffix('.err')})")  # fmt: skip
            ready, _, _ = select.select(list(pending), [], [], min(left, 0.2))
            for f in ready:
                line = f.readline()
                if line.strip() == "READY":
                    del pending[f]

    def start(self, ids: list[int], margin_s: float = 0.5) -> float:
        self.start_time = time.time() + margin_s
        for i in ids:
            stdin = self.procs[i].stdin
            assert stdin is not None
            stdin.write(f"START {self.start_time!r}\n")
            stdin.flush()
        return self.start_time

    def kill(self, i: int) -> float:
        """SIGKILL node i (a crash); returns the wall time of the kill."""
        p = self.procs[i]
        t = time.time()
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=5)
        return t

    def last_pose(self, i: int) -> list[float] | None:
        """The last pose node i published (from its event log; survives a SIGKILL), or None."""
        for event in reversed(read_events(self.logs[i])):
            if event.get("event") == "pose":
                return [float(v) for v in event["pose"]]
        return None

    def restart(self, i: int, rejoin_cycle: int | None = None) -> subprocess.Popen:
        """Start node i again after a crash: `--rejoin`, from the pose where its robot stopped, at once.

        The robot of a dead controller stands where it last was: the restarted simulated robot resumes from
        the last pose its predecessor published. The node joins the running team (it does not wait for START).
        rejoin_cycle: in lock-step mode, the cycle of the scenario's faults at which it rejoins.
        """
        if self.start_time is None:
            raise RunError("restart(i) needs a started team (call start first)")
        self.restarts[i] = self.restarts.get(i, 0) + 1
        return self.spawn(i, start_at=repr(self.start_time), restart=self.restarts[i], initial_pose=self.last_pose(i),
                          rejoin_cycle=rejoin_cycle)  # fmt: skip

    def running(self) -> list[int]:
        """The ids of the robot nodes still running (the recorder not counted)."""
        return [i for i, p in self.procs.items() if i != BROADCASTER_ID and p.poll() is None]

    def stop(self) -> None:
        _stop(list(self.procs.values()))


def read_events(path: Path) -> list[dict]:
    """The JSON-lines events a node wrote."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def launch_zenoh(
    scenario: str,
    overrides: list[str] = (),  # type: ignore[assignment]
    out: Path | None = None,
    *,
    duration: float | None = None,
    lockstep: bool = False,
    drop_p: float = 0.0,
    seed: int = 0,
    pose_every: int | None = None,
    ready_timeout_s: float = 120.0,
    timeout_s: float = 600.0,
    during: Any = None,
    host: str = "127.0.0.1",
    zenoh_args: Sequence[str] = (),
    node_args: Callable[[int], list[str]] | None = None,
    rounds_per_step: int | None = None,
) -> LaunchResult:
    """One node process per robot over Zenoh plus a recorder process; returns the recorded run (read back from
    the files the recorder wrote into `out`). rounds_per_step: each node's (`Node`).

    during: optional callable(team: ProcessTeam) called once before the START (team.start_time None), then
    repeatedly while the run goes (fault injection in tests); it must return quickly. Every process started
    is stopped on return, on an exception and on Ctrl-C. host: the IPv4 address every process listens on
    (default loopback); zenoh_args: extra Zenoh flags of every process (``--connect``, ``--zenoh-mode``,
    ``--zenoh-config``); node_args(i): extra flags of node i (e.g. ``--ros2 --namespace /robot_i``).
    """
    ov = list(overrides) + ([f"world.duration={duration}"] if duration else [])
    scn, setup = _setup(scenario, ov, None, lockstep)
    drop_p = _drop(drop_p, setup)
    out = out if out is not None else Path("results") / f"{scn.name}-launch"
    check_output_dir(out)
    clear_run_files(out)  # a launch into an earlier run's folder (--force): none of its run files stay
    team = ProcessTeam(scenario, ov, out, lockstep=lockstep, drop_p=drop_p, seed=seed, pose_every=pose_every,
                       n_agents=setup.n_agents, host=host, zenoh_args=zenoh_args, node_args=node_args,
                       rounds_per_step=rounds_per_step)  # fmt: skip
    nodes = list(range(setup.n_agents))
    warm_up(setup)
    try:
        team.spawn_recorder({"transport": "zenoh", "lockstep": lockstep, "drop_p": drop_p})
        for i in nodes:
            team.spawn(i)
        team.wait_ready([*nodes, BROADCASTER_ID], ready_timeout_s)
        time.sleep(0.3)  # the nodes' subscriptions reach the recorder
        if during is not None:
            during(team)  # once before the start (team.start_time is None), e.g. to connect a rogue peer
        team.start([*nodes, BROADCASTER_ID])
        end = time.monotonic() + timeout_s
        pending = {i: [f.cycle for f in setup.faults if f.agent == i and f.action == "rejoin"] for i in nodes}
        while time.monotonic() < end:
            if during is not None:
                during(team)
            for i in nodes:  # the scenario's faults (lock-step): a node stopped by its kill restarts for its rejoin
                if pending[i] and team.procs[i].poll() == 0:
                    killed = [e["cycle"] for e in read_events(team.logs[i]) if e["event"] == "killed"]
                    later = [c for c in pending[i] if killed and c > killed[-1]]
                    if later:
                        pending[i].remove(later[0])
                        team.restart(i, rejoin_cycle=later[0])
            if not team.running():
                break
            if team.procs[BROADCASTER_ID].poll() is not None:
                raise RunError(f"the recorder exited early (code {team.procs[BROADCASTER_ID].returncode}); "
                                   f"see {team.logs[BROADCASTER_ID]}")  # fmt: skip
            time.sleep(0.001)
        else:
            raise RunError(f"launch did not finish within {timeout_s} s")
        dead = {i: int(team.procs[i].returncode) for i in nodes if team.procs[i].returncode != 0}
        team.finish_recorder(timeout_s=120.0)
        events = {i: read_events(team.logs[i]) for i in nodes}
        res = read_launch(out, events)
        res.dead = dead
        return res
    except KeyboardInterrupt:  # stop the robots, then let the recorder write what it has as a partial run
        _stop([p for i, p in team.procs.items() if i != BROADCASTER_ID])
        if BROADCASTER_ID in team.procs and team.start_time is not None:
            with contextlib.suppress(RunError):
                team.finish_recorder(timeout_s=30.0, abort=True)
        raise
    finally:
        team.stop()


def read_launch(out: Path, events: dict[int, list[dict]] | None = None) -> LaunchResult:
    """The `LaunchResult` of the run files a recorder wrote into `out` (run.npz, run.json, summary.json)."""
    import dataclasses

    import numpy as np

    from formation_mpc.io import load_run

    arrays, meta = load_run(out)
    summary = json.loads((out / "summary.json").read_text())
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(RunResult):
        if f.name == "reached":
            kw[f.name] = bool(arrays["reached"])
        elif f.name == "wall_time":
            kw[f.name] = float(summary.get("wall_time_s") or 0.0)
        elif f.name in arrays:
            kw[f.name] = arrays[f.name]
    rec = meta.get("recorder", {})
    heard = np.array([[c == "1" for c in row] for row in rec.get("heard", [])], dtype=bool)
    heard = heard.reshape(-1, int(arrays["poses"].shape[1]))
    security = security_report(events or {}, rec.get("gate"))
    return LaunchResult(RunResult(**kw), {**summary, "rejected_messages": security["rejected"]}, out, events or {},
                        dict(rec.get("drops", {})), heard, security,
                        last_heard=list(rec.get("last_heard_s", [])))  # fmt: skip


def warm_up(setup: TeamSetup, i: int = 0, robot: Any = None) -> None:
    """Run a node's kernels once (prediction, command, plant step, rollout value and gradient, a round) so they are
    compiled/loaded.

    `launch_zenoh` calls it before spawning the nodes: numba then compiles once and writes its cache, and the N
    node processes load it instead of compiling N times side by side on 2 cores (minutes after a code change).
    """
    import numpy as np

    from formation_mpc.controller import RobotController

    pose = setup.poses0[i] if robot is None else robot.pose()
    warm = RobotController(setup, i)
    warm.begin_cycle(0, setup.cycle_start(1) - 2 * setup.plant_dt, pose)
    warm.start_rounds(0, 0)
    warm.hear(0, np.zeros((0, 4)), np.zeros((0, 3)), [])
    SimulatedRobot(setup, i, pose).apply(*warm.command(0.0, pose))


# --------------------------------------------------------------------------------------------- recorder


def peer_endpoints(args: Any) -> tuple[str | None, list[str]]:
    """(listen endpoint, endpoints to dial) of a peer process's flags: --listen or --listen-port (127.0.0.1),
    --connect (repeatable, comma-separated) plus --connect-ports (127.0.0.1). UsageError naming the flags if
    both listen forms are given or the process would have no link at all."""
    from formation_mpc.runtime.zenoh_transport import loopback_endpoint

    listen_ep, port = getattr(args, "listen", None), getattr(args, "listen_port", None)
    if listen_ep is not None and port is not None:
        raise UsageError("give --listen ENDPOINT or --listen-port PORT, not both")
    listen = listen_ep if listen_ep is not None else (None if port is None else loopback_endpoint(int(port)))
    connect = [e.strip() for arg in getattr(args, "connect", []) for e in arg.split(",") if e.strip()]
    ports = getattr(args, "connect_ports", [])
    connect += [loopback_endpoint(int(p)) for p in (ports.split(",") if isinstance(ports, str) else ports) if p]
    if listen is None and not connect and getattr(args, "zenoh_config", None) is None:
        raise UsageError("no Zenoh endpoint: give --listen ENDPOINT (or --listen-port PORT) and/or --connect ENDPOINT")
    return listen, connect


#: How long a peer stays alive for a node without authentic messages from it, in wall-clock mode [s] (a robot
#: publishes every few ms while it runs; a liveliness token alone keeps no robot alive longer).
PEER_TTL_S = 0.8


def member_gate(key: bytes | MemberKeys, *, recorder: bool = False, name: str = "") -> Gate:
    """The `Gate` a member's transport runs before queueing: GOAL only from the broadcaster; a recorder takes
    only POSE and SWITCH. A flood (more than FLOOD_RATE rejections in a second) prints one warning line to
    stderr when it begins."""

    def warn(rate: float) -> None:
        print(f"formation-mpc {name or 'peer'}: warning: flood: more than {rate:.0f} messages in a second failed "
              "authentication or the rate limit (someone without this team's keys is sending to it); they are "
              "dropped before queueing", file=sys.stderr, flush=True)  # fmt: skip

    kinds = (Kind.POSE, Kind.SWITCH) if recorder else None
    return Gate(TEAM, key, goal_sender=BROADCASTER_ID, kinds=kinds, on_flood=warn if name else None)


def _peer_process(
    args: Any, agent_id: int, key: bytes | MemberKeys, death_signal: int = signal.SIGTERM, **options: Any
) -> Any:
    """A launch's peer process (node or recorder) from its CLI flags: SIGTERM stops it as Ctrl-C does, and its
    Zenoh session listens and dials as `peer_endpoints` says (--zenoh-mode, --zenoh-config as given), with the
    link credentials of a member key file, a `member_gate`, and (wall-clock mode) PEER_TTL_S and the
    per-key-expression rate limit. In lock-step mode every message is a tick of the barrier, so a full send
    queue blocks instead of dropping."""
    from formation_mpc.runtime.keys import link_credentials
    from formation_mpc.runtime.zenoh_transport import KEY_RATE, ZenohTransport

    listen, connect = peer_endpoints(args)

    def _term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)
    recorder = agent_id == BROADCASTER_ID
    gate = member_gate(key, recorder=recorder, name="record" if recorder else f"node {agent_id}")
    die_with_launcher(death_signal)
    return ZenohTransport(TEAM, agent_id, listen, connect, block=args.lockstep, mode=args.zenoh_mode,
                          config_file=args.zenoh_config, gate=gate, peer_ttl_s=None if args.lockstep else PEER_TTL_S,
                          key_rate=math.inf if args.lockstep else KEY_RATE,
                          credentials=link_credentials(args.key_file), **options)  # fmt: skip


def record_main(args: Any) -> int:
    """`formation-mpc record`: the recorder process of a Zenoh launch (a passive peer; hosts the goal broadcaster).

    Prints READY once its session is open; reads ``START <epoch>`` from stdin (bounded by --wait), then records
    until a ``STOP`` line (or end of input: the launcher is gone) or --timeout, and writes run.npz, run.json
    and summary.json into --out with `io.write_run`, as `formation-mpc run` does. Exit 0 once written.
    """
    from formation_mpc.runtime.keys import load_team_key

    peer_endpoints(args)  # bad endpoint flags fail before anything starts
    try:
        meta = json.loads(args.meta) if args.meta else {}
    except (json.JSONDecodeError, RecursionError):
        meta = None
    if not isinstance(meta, dict):
        raise UsageError('--meta must be a JSON object, e.g. \'{"transport": "zenoh"}\'')
    scn = load_scenario(args.scenario, list(args.overrides))
    setup = TeamSetup.from_scenario(scn)
    key = load_team_key(args.key_file)

    from formation_mpc.io import run_metadata

    # what run.json records, gathered now: it runs git, which must not hold up the recording loop later
    run_meta = {**run_metadata(), "seed": scn.seed, "scenario": scn.to_dict(), **meta}
    tr = _peer_process(args, BROADCASTER_ID, key, announce=False)
    try:
        print("READY", flush=True)
        ready, _, _ = select.select([sys.stdin], [], [], args.wait)
        line = sys.stdin.readline() if ready else ""
        if not line.startswith("START "):
            raise RunError(f"recorder: no START line on stdin within {args.wait} s")
        rec = Recorder(setup, tr, key, TEAM, lockstep=args.lockstep, start_time=float(line.split()[1]))
        return _record(args, setup, rec, run_meta)
    except KeyboardInterrupt:
        return 130
    finally:
        tr.close()


def _record(args: Any, setup: TeamSetup, rec: Recorder, run_meta: dict[str, Any]) -> int:
    """Record into --out, streaming the settled records to its chunks every half second, until ``STOP``
    (complete), ``ABORT``, end of input, --timeout or SIGTERM (partial); then the final files. Exit 0 once
    written (130 after SIGTERM)."""
    from formation_mpc.runlog import ChunkLog, finalize

    out = Path(args.out)
    log = ChunkLog(out, setup.n_agents, tau=setup.tau, obstacles=setup.obstacles, waypoints=setup.waypoints,
                   meta=run_meta,
                   extra_steps={"heard": (("N",), "?")})  # fmt: skip
    wall0 = time.perf_counter()
    complete, code = False, 0
    try:
        end = time.monotonic() + args.timeout
        next_stream = time.monotonic() + 0.5
        # sleep until a message arrives (a SWITCH is answered at once) rather than polling: 2 shared cores
        waiter = getattr(rec.transport, "wait", None)
        while time.monotonic() < end:
            rec.pump()
            if time.monotonic() >= next_stream:
                rec.stream(log)
                next_stream = time.monotonic() + 0.5
            if waiter is not None:
                waiter(0.005)
            ready, _, _ = select.select([sys.stdin], [], [], 0.0 if waiter is not None else 0.001)
            if ready:
                line = sys.stdin.readline()
                if line.startswith("STOP"):
                    complete = True
                    break
                if not line.startswith("START"):  # ABORT, or EOF (the launcher is gone)
                    break
        wall = time.perf_counter() - wall0
        stop = time.monotonic() + 0.2  # the last messages in flight
        while time.monotonic() < stop:
            rec.pump()
            time.sleep(0.002)
    except KeyboardInterrupt:
        wall, code = time.perf_counter() - wall0, 130
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the files get written (the launcher's SIGKILL still bounds it)
    rec.stream(log, final=True)
    if launcher_gone():  # it died: the chunks are closed as a partial run at once, no final files
        log.close(complete=False, ended="launcher died")
        os._exit(130)
    reached = any(g.reached for g in rec.goals.values())
    log.close(complete=complete, reached=reached, ended=None if complete else "interrupted")
    if log.rows["steps"]:
        gate = getattr(rec.transport, "gate", None)
        recorder = {**rec.meta(), **({"gate": gate.report()} if gate is not None else {})}
        finalize(out, extra={"recorder": recorder}, loop_time=wall, exclude=rec.dead_robots())
    return code


# --------------------------------------------------------------------------------------------- one node


def resolve_start(start_at: str | None, scenario_start: float | None) -> float | None:
    """A node's epoch time [s] of cycle 0: `--start-at` if given (epoch seconds, or "stdin"), else the scenario's
    `world.start_time`; None means: read it from a ``START <epoch>`` line on stdin (how `launch` hands it out)."""
    if start_at is None:
        return scenario_start
    if start_at == "stdin":
        return None
    try:
        t = float(start_at)
    except ValueError:
        t = math.nan
    if not (math.isfinite(t) and t > 0):
        raise UsageError(f"--start-at {start_at!r} must be epoch seconds (e.g. 1765700000.0) or 'stdin'")
    return t


def node_main(args: Any) -> int:
    """`formation-mpc node`: one robot's process over Zenoh (see the module docstring for the handshake)."""
    import random

    import numpy as np

    from formation_mpc.runtime.keys import load_team_key
    from formation_mpc.runtime.transport import FaultyTransport

    if args.transport != "zenoh":
        raise UsageError("--transport inproc runs nodes as threads of one process: use `formation-mpc launch "
                         "SCENARIO --transport inproc`")  # fmt: skip
    peer_endpoints(args)  # bad endpoint flags fail before anything starts
    if getattr(args, "ros2", False):  # so do bad ROS 2 names
        from formation_mpc.runtime import ros2

        ros2.qualified_name(args.namespace or f"/robot_{args.id}", args.ros_pose_topic)
        ros2.resolve_domain(args.ros_domain)
    scn = load_scenario(args.scenario, list(args.overrides))
    start = resolve_start(args.start_at, scn.world.start_time)
    setup = TeamSetup.from_scenario(scn)
    if args.id >= setup.n_agents:
        raise UsageError(f"--id {args.id} is outside 0..{setup.n_agents - 1} for this scenario")
    runtime_support(setup, lockstep=args.lockstep)
    if args.rejoin and args.lockstep and args.rejoin_cycle is None:
        raise UsageError("--lockstep --rejoin needs --rejoin-cycle C: the cycle of the scenario's faults it rejoins at")
    key = load_team_key(args.key_file)
    log_f = open(args.log, "a") if args.log else None  # noqa: SIM115 - closed in finally

    def log(event: dict) -> None:
        if log_f is not None:
            log_f.write(json.dumps(event) + "\n")
            log_f.flush()

    if getattr(args, "ros2", False) and (args.lockstep or args.initial_pose is not None):
        raise UsageError("--ros2 drives a real robot in wall-clock time: drop --lockstep and --initial-pose")
    # a simulated robot's node has nothing to save when its launcher dies: SIGKILL ends it at once; a ROS 2
    # robot's node gets SIGTERM, to send the robot a zero command first
    death = signal.SIGTERM if getattr(args, "ros2", False) else signal.SIGKILL
    tr: Any = _peer_process(args, args.id, key, death, lease_ms=args.lease_ms, announce=False)
    zenoh_tr = tr
    ros: Any = None
    try:
        drop_p = _drop(args.drop, setup)
        if drop_p > 0:
            tr = FaultyTransport(tr, drop_p, 0.0, random.Random(f"{args.seed}/{args.id}"))
        robot = None
        log_event: Callable[[dict], None] = log
        if args.initial_pose is not None:
            robot = SimulatedRobot(setup, args.id, np.array(args.initial_pose, dtype=float))
        if getattr(args, "ros2", False):
            ros = robot = _ros2_robot(args)
            log_event = _with_status(log, ros, lambda: node)
        node = Node(setup, args.id, tr, key, TEAM, lockstep=args.lockstep, pose_every=args.pose_every,
                    rounds_per_step=args.rounds_per_step,
                    log=log_event, wait_s=args.wait, robot=robot, log_poses=True)  # fmt: skip
        warm_up(setup, args.id, node.robot)  # load the compiled kernels before the clock starts
        zenoh_tr.announce()  # peers see it join now that it can send (liveliness is trusted only with traffic)
        if not args.rejoin:
            end = time.monotonic() + args.wait
            while len(node.alive()) < setup.n_agents - 1:
                if time.monotonic() > end:
                    raise RunError(f"agent {args.id}: peers not all alive within {args.wait} s")
                time.sleep(0.01)
        print("READY", flush=True)
        if start is None:
            ready, _, _ = select.select([sys.stdin], [], [], args.wait)
            line = sys.stdin.readline() if ready else ""
            if not line.startswith("START "):
                raise RunError(f"agent {args.id}: no START line on stdin within {args.wait} s")
            start = float(line.split()[1])
        node.start_time = start
        if args.rejoin and args.lockstep:
            node.rejoin_lockstep(args.rejoin_cycle)
        elif args.rejoin:
            node.rejoin()
        log({"event": "start", "wall": time.time(), "start_time": node.start_time, "cpu_s": time.process_time()})
        node.run()
        log({"event": "cpu", "cpu_s": time.process_time(), "wall": time.time()})  # this process, Zenoh included
        return 0
    except KeyboardInterrupt:
        return 130
    finally:
        if ros is not None:
            ros.close()  # a zero command first: the robot stops
        tr.close()
        if log_f is not None:
            log_f.close()


def _ros2_robot(args: Any) -> Any:
    """`--ros2`: the node's robot, a `ros2.Ros2Robot` (waits, bounded by --wait, for the robot's first pose)."""
    from formation_mpc.runtime import ros2

    ns = args.namespace or f"/robot_{args.id}"
    config = ros2.ros_zenoh_config(args.ros_connect or [ros2.DEFAULT_ROUTER], args.ros_listen or [ros2.DEFAULT_LISTEN],
                                   args.ros_zenoh_config)  # fmt: skip
    node = ros2.RosNode("formation_node", ns, ros2.resolve_domain(args.ros_domain), config)
    try:
        ros = ros2.Ros2Robot(node, pose_type=ros2.POSE_TYPES[args.ros_pose_type], pose_topic=args.ros_pose_topic,
                             origin=args.ros_origin)  # fmt: skip
        if not ros.wait_pose(args.wait):
            raise RunError(f"agent {args.id}: no pose on {ros.pose_key} within {args.wait} s")
    except BaseException:
        node.close()
        raise
    return ros


def _with_status(log: Callable[[dict], None], ros: Any, node: Callable[[], Any]) -> Callable[[dict], None]:
    """The node's event log, also publishing the ROS 2 status at every cycle start (executed θ and leader)."""

    def _log(event: dict) -> None:
        log(event)
        if event.get("event") == "cycle":
            a = node().agent  # one robot's row of the team arrays
            ros.publish_status(event["cycle"], a.theta_exec.reshape(-1), a.leader_exec.reshape(-1))

    return _log
