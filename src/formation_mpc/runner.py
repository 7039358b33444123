"""`formation-mpc run`: scenario → team simulation → run files, with a progress bar on stderr."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from formation_mpc.io import write_run
from formation_mpc.scenario import load_scenario
from formation_mpc.sim import TeamSetup, simulate


class ProgressBar:
    """A one-line progress bar on stderr, drawn only when stderr is a terminal (quiet in pipes and CI)."""

    def __init__(self, label: str, stream: Any = None, width: int = 30) -> None:
        self.stream = stream or sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.label = label
        self.width = width
        self.t0 = time.perf_counter()

    def __call__(self, t: float, total: float) -> None:
        if not self.enabled:
            return
        frac = min(max(t / total, 0.0), 1.0) if total > 0 else 1.0
        fill = int(frac * self.width)
        wall = time.perf_counter() - self.t0
        self.stream.write(f"\r{self.label} [{'#' * fill}{'.' * (self.width - fill)}] {t:6.1f}/{total:.0f} s sim, "
                          f"{wall:5.1f} s wall")  # fmt: skip
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def run_scenario(
    name_or_path: str, overrides: list[str], out: Path | None, *, optimizer: str | None = None, log_every: int = 1
) -> tuple[dict[str, Any], Path]:
    """Load, validate, simulate and write a scenario's run; returns (summary, output directory).

    Raises ScenarioError (a ValueError) with a one-line message for a bad file or override, before any work.
    """
    scn = load_scenario(name_or_path, overrides)
    setup = TeamSetup.from_scenario(scn, optimizer=optimizer, log_every=log_every)
    out = out if out is not None else Path("results") / scn.name
    bar = ProgressBar(scn.name)
    try:
        result = simulate(setup, progress=bar)
    finally:
        bar.close()
    summary = write_run(out, result, scn.to_dict(), scn.seed, {"optimizer": setup.optimizer, "log_every": log_every})
    return summary, out
