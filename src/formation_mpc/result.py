"""`RunResult`: a run's records (simulated or recorded from robots), which save, load, summarize and plot.

    >>> from formation_mpc import load_scenario, simulate
    >>> result = simulate(load_scenario("paper-line", ["world.duration=0.8"]))
    >>> result.theta.shape, result.summary()["cycles"]
    ((2, 7, 4), 2)

`save(dir)` writes run.npz, run.json and summary.json (as `formation-mpc run` does), `RunResult.load(dir)` reads
them back, `plot()` returns the environment figure (obstacles, waypoints, the leader's path).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from matplotlib.figure import Figure


@dataclass
class RunResult:
    """A run's records. Arrays per logged plant step (T,), per cycle (C,), as documented in the README.

    >>> result = simulate(load_scenario("paper-line"))  # doctest: +SKIP
    >>> result.save("results/line"); RunResult.load("results/line").summary()["cycles"]  # doctest: +SKIP
    """

    time: NDArray[np.float64]  # (T,) [s]
    poses: NDArray[np.float64]  # (T, N, 3) [m, m, rad]
    inputs: NDArray[np.float64]  # (T, N, 2) [m/s, rad/s], the input applied from time[k] on
    desired: NDArray[np.float64]  # (T, N, 2) commanded desired points q_fd from the executed values [m]
    cycle_time: NDArray[np.float64]  # (C,) switch times t_0 [s]
    theta: NDArray[np.float64]  # (C, N, 4) θ^i switched to
    leader: NDArray[np.float64]  # (C, N, 3) leader pose estimates at t_0 switched to
    theta_spread: NDArray[np.float64]  # (C, 4) disagreement per θ component at the switch
    leader_spread: NDArray[np.float64]  # (C, 2) leader-pose disagreement [m, rad] at the switch
    team_cost: NDArray[np.float64]  # (C,) Σ_i J_i at the cycle's last PI round
    goal: NDArray[np.float64]  # (C, 2) the goal broadcast during the cycle
    waypoint_index: NDArray[np.int64]  # (C,)
    tau: NDArray[np.float64]
    obstacles: NDArray[np.float64]
    waypoints: NDArray[np.float64]
    reached: bool  # the last waypoint was reached
    min_clearance: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))
    # (T,) closest agent centre to an obstacle surface per logged step [m] (inf without obstacles)
    min_separation: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))
    # (T,) closest pair of agent centres per logged step [m]
    optimality_gap: NDArray[np.float64] = dataclasses.field(default_factory=lambda: np.zeros(0))
    # (C,) relative gap of the switched θ to the cycle's team optimum (`optimality.cycle_gap`), when checked
    wall_time: float = 0.0
    #: run.json's content besides the arrays: the resolved scenario ("scenario") and its "seed", when known
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def arrays(self) -> dict[str, NDArray]:
        """The arrays written to run.npz."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out = {k: v for k, v in out.items() if isinstance(v, np.ndarray)}
        out["reached"] = np.array(self.reached)
        return out

    def summary(self) -> dict[str, Any]:
        """The end-of-run numbers of summary.json (keys and meanings in `formation_mpc.io.SUMMARY_KEYS`).

        >>> s = result.summary()  # doctest: +SKIP
        >>> s["final_waypoint_reached"], s["formation_mean_distance_m"]  # doctest: +SKIP
        """
        from formation_mpc.io import summarize

        return summarize(self)

    def save(self, out: str | Path, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Write run.npz, run.json and summary.json into the directory out (created); returns the summary.

        >>> result.save("results/line")  # doctest: +SKIP
        """
        from formation_mpc.io import write_run

        meta = {k: v for k, v in self.meta.items() if k not in ("scenario", "seed")}
        return write_run(Path(out), self, self.meta.get("scenario", {}), int(self.meta.get("seed", 0)),
                         {**meta, **(extra or {})})  # fmt: skip

    @classmethod
    def load(cls, run_dir: str | Path) -> RunResult:
        """The run a `save` (or `formation-mpc run`, or a recorder) wrote into run_dir.

        >>> again = RunResult.load("results/line")  # doctest: +SKIP
        """
        import json

        from formation_mpc.io import load_run

        path = Path(run_dir)
        arrays, meta = load_run(path)
        summary_file = path / "summary.json"
        wall = json.loads(summary_file.read_text()).get("wall_time_s") if summary_file.exists() else None
        kw: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name == "reached":
                kw[f.name] = bool(arrays["reached"])
            elif f.name == "wall_time":
                kw[f.name] = float(wall or 0.0)
            elif f.name == "meta":
                kw[f.name] = meta
            elif f.name in arrays:
                kw[f.name] = arrays[f.name]
        return cls(**kw)

    def plot(self) -> Figure:
        """The environment figure: obstacles, waypoints (with their arrival radius), start points, leader path.

        >>> result.plot().savefig("line.png")  # doctest: +SKIP
        """
        from formation_mpc.viz.paper import environment_figure, waypoint_radius

        return environment_figure(self.arrays(), waypoint_radius(self.meta))
