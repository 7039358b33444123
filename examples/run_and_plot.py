"""Run a built-in scenario and draw its figures: the paths, and the negotiated θ over time.

python examples/run_and_plot.py [paper-gt] [--set world.duration=10] [--out results/plotted]
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no window
import matplotlib.pyplot as plt

from formation_mpc import load_scenario, simulate

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("scenario", nargs="?", default="paper-line", help="a built-in name or a .yaml file")
parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
parser.add_argument("--out", type=Path, default=Path("results/plotted"))
args = parser.parse_args()

result = simulate(load_scenario(args.scenario, args.overrides))
result.save(args.out)
result.plot().savefig(args.out / "paths.png", dpi=120, bbox_inches="tight")

fig, axes = plt.subplots(4, 1, sharex=True, figsize=(7, 7))
names = ["Ψ [rad]", "γ [-]", "v_l [m/s]", "ω_l [rad/s]"]
for k, (ax, name) in enumerate(zip(axes, names, strict=True)):
    ax.plot(result.cycle_time, result.theta[:, :, k], lw=0.8)  # one line per robot's copy of θ
    ax.set_ylabel(name)
axes[-1].set_xlabel("time of the switch [s]")
fig.suptitle(f"{args.scenario}: each robot's θ at every switch")
fig.savefig(args.out / "theta.png", dpi=120, bbox_inches="tight")
print(f"wrote {args.out / 'paths.png'} and {args.out / 'theta.png'}")
print({k: result.summary()[k] for k in ("waypoints_reached", "formation_max_distance_m")})
