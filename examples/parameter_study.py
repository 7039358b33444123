"""A parameter study: how the MPC horizon changes the formation error, with `formation_mpc.sweep.run_sweep`.

    python examples/parameter_study.py [--set world.duration=10] [--jobs 2] [--out results/horizon-study]

Every combination runs as an independent `run` in its own process; rerunning the same command resumes.
"""

import argparse

from formation_mpc.sweep import run_sweep


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--out", default="results/horizon-study")
    args = parser.parse_args()

    sweep = run_sweep("paper-line", {"mpc.horizon": [3.2, 4.0]}, seeds=1, jobs=args.jobs, out=args.out,
                      overrides=args.overrides, report=None)  # fmt: skip
    print(f"{'horizon [s]':>12} {'max error [m]':>14} {'mean error [m]':>15} {'waypoints':>10}")
    for row in sweep.rows:
        print(f"{row['mpc.horizon']:>12} {row['formation_max_distance_m']:>14.4f} "
              f"{row['formation_mean_distance_m']:>15.4f} {row['waypoints_reached']:>10}")  # fmt: skip
    print(f"table: {args.out}/sweep.csv, figure: {args.out}/sweep.png")


if __name__ == "__main__":  # the runs start processes, which import this file again
    main()
