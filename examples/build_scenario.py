"""Build a scenario in code, check it, run it and print what happened.

    python examples/build_scenario.py [--set world.duration=6] [--out results/built]

Only the waypoints are required; every other field takes the schema's default (docs: scenario reference).
"""

import argparse

from formation_mpc import scenario_from_dict, simulate

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
parser.add_argument("--out", default="results/built")
args = parser.parse_args()

scenario = scenario_from_dict(
    {
        "name": "wedge-past-a-pillar",
        "formation": {"shape": "wedge", "count": 5, "spacing": 0.6},
        "obstacles": [{"center": [3.0, 0.8], "radius": 0.4}],
        "waypoints": {"points": [[6.0, 0.0], [8.0, 2.0]], "radius": 0.6},
        "world": {"duration": 25.0},
    },
    args.overrides,
)
print(f"{scenario.name}: {scenario.n_agents} robots, offsets τ (m):\n{scenario.offsets().round(2)}")
result = simulate(scenario)
summary = result.save(args.out)
print(f"waypoints reached: {summary['waypoints_reached']} of {len(scenario.waypoints.points)}")
mean, worst = summary["formation_mean_distance_m"], summary["formation_max_distance_m"]
print(f"formation error: mean {mean:.4f} m, max {worst:.4f} m")
print(f"closest approach to an obstacle: {summary['min_obstacle_clearance_m']:.3f} m; files in {args.out}")
