"""Parameter sweeps: many independent runs of one scenario, each with its own `--set` overrides.

    from formation_mpc.sweep import run_sweep
    result = run_sweep("paper-line", {"mpc.horizon": [3.2, 4.0, 4.8]}, seeds=2, jobs=2, out="results/horizon")
    result.rows  # one dict per run: index, run, the varied values, seed, the numbers of its summary.json

A sweep is a list of points, each a set of scenario overrides (the Cartesian product of a grid, times seeds, or
any list the caller builds). Every point's scenario is validated before anything runs. Each point runs the
normal `run` path in its own process (a local process pool, or the workers of a Dask distributed scheduler)
and writes one run folder `OUT/runs/<index>-<key=value...>/` with the files `run` writes. `OUT/sweep.json`
records the points; `OUT/sweep.csv` (one row per finished run) and `OUT/sweep.png` are rewritten atomically
after every run, so an interrupted sweep leaves a consistent table. Rerunning the same sweep into the same OUT
skips the runs whose folder is complete and runs only the rest; a different sweep into the same OUT is refused
unless `force`.
"""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import json
import math
import multiprocessing
import os
import re
import shutil
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from formation_mpc.errors import RunError, UsageError
from formation_mpc.scenario import ScenarioError, load_scenario
from formation_mpc.scenario.load import split_override

#: the sweep's files inside its output directory
MANIFEST = "sweep.json"
TABLE = "sweep.csv"
FIGURE = "sweep.png"
RUNS = "runs"
#: the manifest's format; a manifest of another version is treated as a different sweep
MANIFEST_VERSION = 1
#: the columns every row of sweep.csv starts with, before the varied keys and the summary numbers
ID_COLUMNS = ("index", "run")
#: how long a run folder's name may be (the index keeps names unique when the values are cut)
MAX_NAME = 80

_STATUS_OK = "ok"


class SweepError(UsageError):
    """A sweep that cannot start (bad grid, bad value, a different sweep in the output directory): one line."""


@dataclass(frozen=True)
class SweepPoint:
    """One run of a sweep: scenario overrides as (dotted key, value text) pairs, applied like `--set KEY=VALUE`."""

    values: tuple[tuple[str, str], ...]
    #: the folder name's part after the index (default: key=value pairs, last key segment only)
    label: str = ""

    def overrides(self) -> list[str]:
        return [f"{k}={v}" for k, v in self.values]

    def name(self, index: int) -> str:
        label = self.label or "-".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in self.values)
        label = re.sub(r"[^A-Za-z0-9._=+-]+", "_", label).strip("_")
        return f"{index:04d}" + (f"-{label}" if label else "")[: MAX_NAME - 4]


@dataclass
class SweepResult:
    """What a sweep wrote: the rows of sweep.csv and the paths."""

    out: Path
    rows: list[dict[str, Any]]
    table: Path
    figure: Path | None
    manifest: Path
    #: run folder names that ran in this call, that were already complete, and that failed (name → error)
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return not self.failed and len(self.rows) == len(self.ran) + len(self.skipped)


# --------------------------------------------------------------------------------------------- the grid


def split_values(text: str) -> list[str]:
    """The comma-separated values of "V1,V2,..." with commas inside [], {} or quotes kept: "[0, 1],2" → 2 values."""
    out: list[str] = []
    depth, quote, start = 0, "", 0
    for i, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(text[start:i].strip())
            start = i + 1
    out.append(text[start:].strip())
    return out


def parse_grid(specs: Iterable[str]) -> dict[str, list[str]]:
    """{key: [value texts]} of `--grid KEY=V1,V2,...` options; SweepError (one line) on a malformed one."""
    grid: dict[str, list[str]] = {}
    for spec in specs:
        key, eq, rest = spec.partition("=")
        key = key.strip()
        if not eq or not key or not rest.strip():
            raise SweepError(f"bad --grid {spec!r}: expected KEY=V1,V2,... e.g. mpc.horizon=3.2,4.0,4.8")
        if key in grid:
            raise SweepError(f"bad --grid {spec!r}: {key} is already varied by another --grid; give its values once")
        grid[key] = split_values(rest)
    return grid


def _value_text(v: Any) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, bool):
        return "true" if v else "false"
    return json.dumps(v)


def grid_points(grid: Mapping[str, Sequence[Any]], seeds: int | Sequence[int] | None = None) -> list[SweepPoint]:
    """Every combination of the grid's values (the first key varies slowest), each once per seed.

    seeds: None (the scenario's own seed), N (seeds 0..N-1) or a list of seeds. Values are YAML texts or plain
    Python values (numbers, strings, lists, dicts). SweepError on an empty or repeated value or a grid that
    also varies `seed` when seeds are given.
    """
    keys = list(grid)
    texts: list[list[str]] = []
    for key in keys:
        values = [_value_text(v) for v in grid[key]]
        if not values or any(v == "" for v in values):
            raise SweepError(f"bad grid for {key}: empty value in {','.join(values)!r}; give V1,V2,... with no gaps")
        dup = next((v for v in values if values.count(v) > 1), None)
        if dup is not None:
            raise SweepError(f"bad grid for {key}: value {dup!r} is given twice; give each value once")
        texts.append(values)
    seed_list: list[int] | None
    if seeds is None:
        seed_list = None
    elif isinstance(seeds, int):
        if seeds < 1:
            raise SweepError(f"seeds must be a count >= 1, got {seeds}")
        seed_list = list(range(seeds))
    else:
        seed_list = [int(s) for s in seeds]
        if not seed_list or len(set(seed_list)) != len(seed_list) or min(seed_list) < 0:
            raise SweepError(f"seeds must be distinct integers >= 0, got {seed_list}")
    if seed_list is not None and "seed" in grid:
        raise SweepError("the grid varies seed and seeds are given as well; use one of the two")
    points = []
    for combo in itertools.product(*texts):
        pairs: tuple[tuple[str, str], ...] = tuple(zip(keys, combo, strict=True))
        for seed in seed_list if seed_list is not None else [None]:
            points.append(SweepPoint(pairs + ((("seed", str(seed)),) if seed is not None else ())))
    return points


def validate_points(scenario: str, points: Sequence[SweepPoint], overrides: Sequence[str] = ()) -> list[int]:
    """Load every point's scenario (the base overrides, then the point's); returns each run's seed.

    SweepError naming the point on the first that does not validate, before anything runs.
    """
    if not points:
        raise SweepError("the sweep has no runs; give at least one --grid KEY=V1,...")
    seeds = []
    for i, point in enumerate(points):
        for text in point.overrides():
            split_override(text)  # KEY=VALUE syntax first: its message names the override
        try:
            scn = load_scenario(scenario, [*overrides, *point.overrides()])
        except ScenarioError as err:
            where = ", ".join(f"{k}={v}" for k, v in point.values) or "the base scenario"
            raise SweepError(f"run {i} ({where}): {err}") from None
        seeds.append(scn.seed)
    return seeds


# ------------------------------------------------------------------------------------------------ a run


def _complete(folder: Path) -> dict[str, Any] | None:
    """The summary of a finished run folder, or None when the folder is missing or incomplete."""
    try:
        summary = json.loads((folder / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict) or not (folder / "run.npz").is_file() or not (folder / "run.json").is_file():
        return None
    return summary


def run_point(
    scenario: str, overrides: list[str], runs_dir: str, name: str, optimizer: str | None, threads: int | None
) -> dict[str, Any]:
    """One sweep run in this process: the normal run path into a temporary folder, renamed to runs_dir/name
    when complete (so a folder with that name is always a finished run). Returns the summary."""
    if threads is not None:
        import numba

        numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))  # type: ignore[attr-defined]
    from formation_mpc.runner import run_scenario

    final = Path(runs_dir) / name
    done = _complete(final)
    if done is not None:  # finished by another process of an earlier, interrupted sweep
        return done
    tmp = Path(runs_dir) / f".tmp-{name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    log = io.StringIO()
    # run.json records the `run` command that makes the same run on its own
    command = ["formation-mpc", "run", scenario, *(x for o in overrides for x in ("--set", o)), "--out", str(final)]
    command += ["--optimizer", optimizer] if optimizer is not None else []
    with contextlib.redirect_stderr(log):  # one progress bar per process would garble the terminal
        summary, _ = run_scenario(scenario, overrides, tmp, optimizer=optimizer, command=command)
    if log.getvalue().strip():
        (tmp / "stderr.txt").write_text(log.getvalue())
    try:
        tmp.rename(final)
    except OSError:  # another process finished the same run first
        shutil.rmtree(tmp, ignore_errors=True)
        other = _complete(final)
        if other is None:
            raise
        return other
    return summary


# ------------------------------------------------------------------------------------------ the table


def _flatten(summary: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in summary.items():
        if isinstance(v, dict):  # details (summary.json "violations") stay in each run's summary.json
            continue
        if isinstance(v, list):
            for i, x in enumerate(v):
                out[f"{k}[{i}]"] = x
        else:
            out[k] = v
    return out


def table_rows(
    points: Sequence[SweepPoint], seeds: Sequence[int], runs: Path, known: dict[str, dict[str, Any]] | None = None
) -> list[dict[str, Any]]:
    """One row per finished run (folder complete), in the points' order: index, run, the varied values (texts,
    "" where a point leaves a key at the scenario's value), seed, then summary.json's numbers (lists as
    key[i]). known: summaries already read, by folder name (filled in with the ones read here)."""
    keys = list(dict.fromkeys(k for p in points for k, _ in p.values if k != "seed"))
    known = {} if known is None else known
    rows = []
    for i, (point, seed) in enumerate(zip(points, seeds, strict=True)):
        name = point.name(i)
        summary = known.get(name)
        if summary is None:
            summary = _complete(runs / name)
        if summary is None:
            continue
        known[name] = summary
        values = dict(point.values)
        row: dict[str, Any] = {"index": i, "run": name, **{k: values.get(k, "") for k in keys}, "seed": seed}
        row.update(_flatten(summary))
        rows.append(row)
    return rows


def _atomic_write(path: Path, write: Callable[[Path], Any]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_table(path: Path, rows: Sequence[dict[str, Any]]) -> Path:
    """sweep.csv (temp file + rename); columns: the union of the rows' keys in first-seen order."""
    columns = list(dict.fromkeys(k for r in rows for k in r)) or [*ID_COLUMNS, "seed"]

    def write(tmp: Path) -> None:
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=columns, restval="")
            w.writeheader()
            w.writerows({k: ("" if v is None else v) for k, v in r.items()} for r in rows)

    _atomic_write(path, write)
    return path


def read_table(path: str | Path) -> list[dict[str, str]]:
    """The rows of a sweep.csv as strings."""
    with Path(path).open(newline="") as f:
        return list(csv.DictReader(f))


def write_figure(path: Path, rows: Sequence[dict[str, Any]], keys: Sequence[str]) -> Path | None:
    """sweep.png: per varied key, the formation error (max and mean) against its value; None without rows."""
    if not rows:
        return None
    from formation_mpc.viz.sweep import sweep_figure

    fig = sweep_figure(rows, keys)
    _atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    return path


# ------------------------------------------------------------------------------------------ the manifest


def _manifest(
    scenario: str,
    overrides: Sequence[str],
    points: Sequence[SweepPoint],
    optimizer: str | None,
    grid: Mapping[str, Sequence[Any]] | None,
    seeds: int | Sequence[int] | None,
) -> dict:
    return {
        "version": MANIFEST_VERSION,
        "scenario": scenario,
        "set": list(overrides),
        "optimizer": optimizer,
        "grid": {k: [_value_text(v) for v in vs] for k, vs in grid.items()} if grid is not None else None,
        "seeds": seeds if seeds is None or isinstance(seeds, int) else [int(x) for x in seeds],
        "runs": [{"name": p.name(i), "overrides": p.overrides()} for i, p in enumerate(points)],
    }


def _prepare(out: Path, manifest: dict, force: bool) -> None:
    """Create out for this sweep; refuse a different sweep's folder (or wipe its files when force)."""
    path = out / MANIFEST
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError):
            old = None
        if old != manifest:
            if not force:
                raise SweepError(
                    f"{out} holds a different sweep (its {MANIFEST} lists other runs or settings); "
                    "rerun with that sweep's arguments to resume it, choose another --out, or give --force to "
                    "discard its runs"
                )
            _wipe(out)
    elif (out / RUNS).exists():
        if not force:
            raise SweepError(f"{out / RUNS} exists but {out} has no {MANIFEST}; choose another --out or give --force")
        _wipe(out)
    (out / RUNS).mkdir(parents=True, exist_ok=True)
    for stale in (out / RUNS).glob(".tmp-*"):  # runs an interrupted sweep left half-written
        shutil.rmtree(stale, ignore_errors=True)
    if not path.exists():
        _atomic_write(path, lambda tmp: tmp.write_text(json.dumps(manifest, indent=1) + "\n"))


def _wipe(out: Path) -> None:
    shutil.rmtree(out / RUNS, ignore_errors=True)
    for name in (MANIFEST, TABLE, FIGURE):
        (out / name).unlink(missing_ok=True)


# --------------------------------------------------------------------------------------------- executors


def _exit_with_parent(parent: int, period: float = 0.5) -> None:
    """Pool worker initializer: end this process when the sweep that started it is gone (a killed sweep's
    workers would otherwise wait for work forever); the next sweep removes the run it left half-written."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _local_jobs(jobs: int) -> tuple[Callable[..., Future], Callable[[], None], int]:
    ctx = multiprocessing.get_context("spawn")  # numba's threads do not survive a fork
    pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_exit_with_parent,
                               initargs=(os.getpid(),))  # fmt: skip
    threads = max(1, (os.cpu_count() or 1) // jobs)

    def close() -> None:
        pool.shutdown(wait=True, cancel_futures=True)

    return pool.submit, close, threads


def connect(scheduler: str, timeout: float = 20.0) -> Any:
    """A `distributed.Client` of the Dask scheduler at tcp://HOST:PORT; SweepError when distributed is missing
    or the address is malformed, RunError when nothing answers within timeout [s]."""
    if not re.fullmatch(r"(tcp|tls)://[^\s/:]+:\d{1,5}", scheduler):
        raise SweepError(f"bad --scheduler {scheduler!r}: expected tcp://HOST:PORT, e.g. tcp://127.0.0.1:8786")
    try:
        from distributed import Client
    except ImportError:
        raise SweepError("--scheduler needs Dask distributed: pip install 'formation-mpc[cluster]'") from None
    try:
        return Client(scheduler, timeout=timeout)
    except (OSError, TimeoutError) as err:
        raise RunError(f"cannot reach the Dask scheduler at {scheduler}: {' '.join(str(err).split())}") from None


# --------------------------------------------------------------------------------------------- the sweep


def run_sweep(
    scenario: str,
    grid: Mapping[str, Sequence[Any]] | None = None,
    seeds: int | Sequence[int] | None = None,
    jobs: int = 1,
    out: str | Path = "results/sweep",
    scheduler: str | None = None,
    *,
    overrides: Sequence[str] = (),
    points: Sequence[SweepPoint] | None = None,
    optimizer: str | None = None,
    force: bool = False,
    report: Callable[[str], None] | None = print,
) -> SweepResult:
    """Run a sweep of scenario (a built-in name or a .yaml path) into out; returns its table and paths.

    grid: {dotted scenario key: values} run as every combination (× seeds, see `grid_points`), or points: an
    explicit list of runs. overrides: `--set` texts applied to every run before the point's own. jobs: local
    processes (ignored with scheduler, a Dask distributed `tcp://HOST:PORT` whose workers see out). report gets
    one line per finished run (None: quiet). Raises SweepError before anything runs on a bad key or value in
    any run, or when out holds a different sweep (unless force); a run that fails is reported, left without a
    folder (the next call retries it) and listed in `SweepResult.failed`.
    """
    if (grid is None) == (points is None):
        raise SweepError("give either a grid or a list of points")
    if not isinstance(jobs, int) or jobs < 1:
        raise SweepError(f"jobs must be an integer >= 1, got {jobs!r}")
    pts = list(points) if points is not None else grid_points(grid or {}, seeds)
    seed_of = validate_points(scenario, pts, overrides)
    client = connect(scheduler) if scheduler is not None else None
    out = Path(out)
    manifest = _manifest(scenario, overrides, pts, optimizer, grid, seeds)
    try:
        _prepare(out, manifest, force)
    except BaseException:
        if client is not None:
            client.close()
        raise
    runs = out / RUNS
    names = [p.name(i) for i, p in enumerate(pts)]
    keys = list(dict.fromkeys(k for p in pts for k, _ in p.values))
    todo = [i for i, name in enumerate(names) if _complete(runs / name) is None]
    result = SweepResult(out, [], out / TABLE, None, out / MANIFEST)
    pending = set(todo)
    result.skipped = [names[i] for i in range(len(pts)) if i not in pending]
    say = report or (lambda _line: None)
    where = f"the Dask scheduler {scheduler}" if scheduler else f"{min(jobs, max(1, len(todo)))} local process(es)"
    say(f"sweep {scenario}: {len(pts)} runs, {len(result.skipped)} already done, {len(todo)} to run on {where}")

    known: dict[str, dict[str, Any]] = {}  # summaries read so far: each run's file is read once

    def refresh(figure: bool = False) -> None:
        result.rows = table_rows(pts, seed_of, runs, known)
        write_table(out / TABLE, result.rows)
        if figure:
            result.figure = write_figure(out / FIGURE, result.rows, keys)

    if not todo:
        if client is not None:
            client.close()
        refresh(figure=True)
        return result
    if client is not None:
        submit, close, threads = client.submit, client.close, None
    else:
        from formation_mpc.warmup import ensure_compiled

        ensure_compiled()  # once here, with its notice, rather than silently in every worker at once
        submit, close, threads = _local_jobs(min(jobs, len(todo)))
    t0 = time.perf_counter()
    futures: dict[Any, int] = {}
    try:
        for i in todo:
            args = (scenario, [*overrides, *pts[i].overrides()], str(runs), names[i], optimizer, threads)
            fut = submit(run_point, *args, pure=False) if client is not None else submit(run_point, *args)
            futures[fut] = i
        done_iter = _as_completed_dask(futures) if client is not None else as_completed(futures)
        for n, fut in enumerate(done_iter, start=1):
            i = futures[fut]
            try:
                summary = fut.result()
            except Exception as err:  # the run failed: report it, keep the others going
                result.failed[names[i]] = " ".join(f"{type(err).__name__}: {err}".split())
                say(f"[{n}/{len(todo)}] {names[i]}: FAILED {result.failed[names[i]]}")
                continue
            result.ran.append(names[i])
            elapsed = time.perf_counter() - t0
            left = elapsed / n * (len(todo) - n)  # the runs so far set the rate
            say(f"[{n}/{len(todo)}] {names[i]}: {_brief(summary)} (elapsed {elapsed:.0f} s, about {left:.0f} s left)")
            refresh()
    except KeyboardInterrupt:
        for fut in futures:
            fut.cancel()
        say(f"interrupted after {len(result.ran)} of {len(todo)} runs; rerun the same command to resume")
        raise
    finally:
        close()
        refresh(figure=True)
    return result


def _as_completed_dask(futures: Mapping[Any, int]) -> Iterable[Any]:
    from distributed import as_completed as dask_as_completed

    return dask_as_completed(list(futures))


def _brief(summary: Mapping[str, Any]) -> str:
    mx, mean = summary.get("formation_max_distance_m"), summary.get("formation_mean_distance_m")
    reached = "yes" if summary.get("final_waypoint_reached") else "no"

    def f(x: Any) -> str:
        return f"{x:.4f} m" if isinstance(x, float) and math.isfinite(x) else str(x)

    return f"formation error max {f(mx)}, mean {f(mean)}; last waypoint reached: {reached}"


def main_report(result: SweepResult) -> list[str]:
    """The closing lines of `formation-mpc sweep`."""
    lines = [f"{len(result.rows)} runs in {result.table}" + (f", figure {result.figure}" if result.figure else "")]
    if result.failed:
        lines.append(f"{len(result.failed)} run(s) failed: {', '.join(result.failed)}; rerun to retry them")
    return lines
