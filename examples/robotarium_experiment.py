"""A Robotarium experiment: the built-in robotarium-line through its gate, against the Robotarium API.

    python examples/robotarium_experiment.py [--set world.duration=10] [--out results/robotarium]

Here the API is `FakeRobotarium`, a stand-in with the Robotarium simulator's contract (poses in, velocities out,
0.033 s steps, wheel limits, collision and boundary counts). On the testbed, or with the Robotarium's own
simulator installed, pass its `robotarium.Robotarium(...)` object instead and call `r.call_at_scripts_end()`
at the end; `formation-mpc robotarium SCENARIO --export DIR` writes such a script with the modules it needs.
"""

import argparse

from formation_mpc import load_scenario
from formation_mpc.robotarium import initial_conditions, run_on_robotarium
from formation_mpc.robotarium_fake import FakeRobotarium
from formation_mpc.setup import TeamSetup

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
parser.add_argument("--out", default="results/robotarium")
args = parser.parse_args()

setup = TeamSetup.from_scenario(load_scenario("robotarium-line", args.overrides))
r = FakeRobotarium(number_of_robots=setup.n_agents, initial_conditions=initial_conditions(setup))
run = run_on_robotarium(r, setup)  # first drives the robots onto the scenario's start poses
summary = run.result.save(args.out)
print(f"{setup.n_agents} robots: start-up {run.startup_steps} steps, then {run.steps} control steps")
print(f"collisions {run.errors['collision']}, boundary violations {run.errors['boundary']}")
print(
    f"waypoints reached {summary['waypoints_reached']}, max formation error {summary['formation_max_distance_m']:.3f} m"
)
print(f"longest controller step {1000 * run.step_time.max():.1f} ms of the 33 ms a Robotarium step allows")
