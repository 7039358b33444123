"""`formation-mpc run`: scenario → team simulation → run files, with progress on stderr when it is a terminal."""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from formation_mpc.errors import RunFileError
from formation_mpc.inputs import check_output_dir
from formation_mpc.io import check_out_dir, default_out_dir, run_metadata
from formation_mpc.progress import SimProgress, bar
from formation_mpc.runlog import ChunkLog, clear_run_files, finalize
from formation_mpc.scenario import check_run_plan, load_scenario
from formation_mpc.setup import TeamSetup
from formation_mpc.sim import simulate_to_log


def run_scenario(
    name_or_path: str,
    overrides: list[str],
    out: Path | None,
    *,
    optimizer: str | None = None,
    log_every: int | None = None,
    force: bool = False,
    command: Sequence[str] | None = None,
    label: str | None = None,
    check_optimality: bool = False,
) -> tuple[dict[str, Any], Path]:
    """Load, validate, simulate and write a scenario's run; returns (summary, output directory).

    optimizer and log_every override the scenario's only when given (None: the scenario's value). out None:
    a new folder results/<name>-<timestamp>; an existing folder with files in it needs force. The summary
    also holds "ended" (why the run stopped). Raises ScenarioError (a ValueError) with a one-line message for
    a bad file or override, and OutputExistsError (a ValueError) for an occupied folder, before any work.
    check_optimality: compare every switch with the cycle's centralized optimum (summary optimality_gap_*).
    """
    from formation_mpc.warmup import ensure_compiled

    scn = load_scenario(name_or_path, overrides)
    check_run_plan(scn, log_every)
    setup = TeamSetup.from_scenario(scn, optimizer=optimizer, log_every=log_every)
    if check_optimality:
        setup = dataclasses.replace(setup, check_optimality=True)
    out = out if out is not None else default_out_dir(scn.name)
    check_out_dir(out, force)
    check_output_dir(out)
    ensure_compiled()
    clear_run_files(out)  # --force: the old run's files go before the new run's first chunk
    meta = {**run_metadata(command), "seed": scn.seed, "scenario": scn.to_dict(), "optimizer": setup.optimizer,
            "log_every": setup.log_every}  # fmt: skip
    log = ChunkLog(out, setup.n_agents, tau=setup.tau, obstacles=setup.obstacles, waypoints=setup.waypoints,
                   meta=meta)  # fmt: skip
    progress = SimProgress(label or scn.name, setup.duration)
    t_start = time.perf_counter()
    try:
        reached = simulate_to_log(setup, log, progress=progress)
    except KeyboardInterrupt:
        progress.close()
        _end_partial(log, out)
        raise
    except OSError:
        progress.close()
        with contextlib.suppress(OSError):
            log.close(complete=False)
        raise
    except BaseException:
        progress.close()
        with contextlib.suppress(OSError):
            log.close(complete=False)
        raise
    loop_end = progress.last_call if progress.last_call is not None else time.perf_counter()
    ended = progress.finish(reached, log.last_time)
    log.close(complete=True, reached=reached, ended=ended)
    post = bar(100, "post-processing", unit="%", bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]")

    def _post(done: int, total: int) -> None:
        post.update(round(100 * done / max(total, 1)) - post.n)

    try:
        summary = finalize(out, loop_time=loop_end - t_start, loop_end=loop_end, progress=_post)
    finally:
        post.close()
    summary = {**summary, "ended": ended}
    return summary, out


def _end_partial(log: ChunkLog, out: Path) -> None:
    """After Ctrl-C: the log closed as partial and, if anything was logged, the final files of the partial run."""
    try:
        log.close(complete=False, ended="interrupted")
        if log.rows["steps"]:
            finalize(out)
            print(f"formation-mpc run: interrupted at t = {log.last_time:.2f} s; partial run written to {out}",
                  file=sys.stderr)  # fmt: skip
    except (OSError, RunFileError) as err:
        print(f"formation-mpc run: interrupted; {err}", file=sys.stderr)
