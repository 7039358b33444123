"""Each robot as its own process: a three-robot team over Eclipse Zenoh on loopback, against the simulator.

    python examples/robot_processes.py [--set world.duration=4] [--out results/processes]

`launch_zenoh` starts one `formation-mpc node` process per robot and a recorder (the goal broadcaster, which
writes the run's files), each with its own Zenoh session and the team's key. In lock-step mode the processes
wait for each other's messages every round, so they must reproduce `simulate` exactly; without it they run in
real time, as on robots. Needs the runtime extra: pip install 'formation-mpc[runtime]'.
"""

import argparse
from pathlib import Path

import numpy as np

from formation_mpc import load_scenario, simulate
from formation_mpc.runtime.launch import launch_zenoh

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
parser.add_argument("--out", type=Path, default=Path("results/processes"))
parser.add_argument("--real-time", action="store_true", help="run in wall-clock time instead of lock-step")
args = parser.parse_args()

overrides = ["agents.count=3", "formation.count=3", *args.overrides]
launched = launch_zenoh("paper-line", overrides, args.out, lockstep=not args.real_time, pose_every=1)
alone = simulate(load_scenario("paper-line", overrides))
gap = float(np.abs(launched.result.poses - alone.poses).max())
print(f"3 robot processes, {launched.result.time[-1]:.1f} s: largest pose difference from simulate {gap:.2e} m")
print(f"messages each robot logged: {[len(events) for events in launched.events.values()]}; files in {args.out}")
