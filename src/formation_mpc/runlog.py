"""Crash-safe run logs: the records stream to disk in chunks while a run goes, final files tie up at the end.

A run folder while the run goes (and after a crash, a kill or a full disk)::

    OUT/chunks/index.json        format, team size, the record fields; "complete" once the run ended
    OUT/chunks/meta.json         what run.json will hold (scenario, seed, versions, command line)
    OUT/chunks/static.npz        tau, obstacles, waypoints
    OUT/chunks/steps-000000.npz  consecutive logged plant steps (time, poses, inputs, desired, ...)
    OUT/chunks/cycles-000000.npz consecutive cycles (cycle_time, theta, leader, spreads, ...)

Every chunk file is written whole into a temporary file and renamed into place, so a chunk that exists is
complete: a reader concatenates the numbered chunks in order and gets a consistent (partial) run. Chunks are
NumPy .npz files, not HDF5: an HDF5 file killed in the middle of a write can be left unreadable (unless written
in its single-writer mode with care), a renamed .npz cannot, and NumPy alone reads them.

When the run ends, `finalize` streams the chunks into run.npz (one chunk in memory at a time, the per-agent
cycle records too), writes run.json and summary.json (each atomically) and last manifest.json (which files,
their sizes and SHA-256, complete or partial), then removes the chunks. A folder with a manifest is read from
its final files; one with chunks from its chunks (marked partial unless the index says complete); older folders
(run.npz and run.json, no manifest) as they are.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
import zipfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from formation_mpc.errors import RunFileError

FORMAT = 1
CHUNK_DIR = "chunks"
MANIFEST = "manifest.json"
FINAL_FILES = ("run.npz", "run.json", "summary.json")

#: Per logged plant step: name → (shape after the row axis, with "N" for the team size; dtype).
STEP_FIELDS: dict[str, tuple[tuple[str | int, ...], str]] = {
    "time": ((), "f8"),
    "poses": (("N", 3), "f8"),
    "inputs": (("N", 2), "f8"),
    "desired": (("N", 2), "f8"),
    "min_clearance": ((), "f8"),
    "min_separation": ((), "f8"),
}
#: Per cycle (switch); optimality_gap is NaN where it was not checked (run.npz holds the checked ones only).
CYCLE_FIELDS: dict[str, tuple[tuple[str | int, ...], str]] = {
    "cycle_time": ((), "f8"),
    "theta": (("N", 4), "f8"),
    "leader": (("N", 3), "f8"),
    "theta_spread": ((4,), "f8"),
    "leader_spread": ((2,), "f8"),
    "team_cost": ((), "f8"),
    "goal": ((2,), "f8"),
    "waypoint_index": ((), "i8"),
    "optimality_gap": ((), "f8"),
}
STATIC_FIELDS = ("tau", "obstacles", "waypoints")
#: The cycle fields with a row per agent: they grow with team size × cycles, so they are streamed, never kept.
_AGENT_CYCLES = tuple(k for k, (spec, _) in CYCLE_FIELDS.items() if "N" in spec)
#: A run log whose step chunks hold at most this many bytes (paper-line: 2.4 MB) is read once and kept in memory
#: while it is summarized; a bigger one is read chunk by chunk for each pass.
CACHE_BYTES = 4 << 20
#: Per-step fields of one number, read together from the chunks (a summary needs them all).
_SMALL_STEPS = ("time", "min_clearance", "min_separation")
#: A chunk is written once it holds this many bytes of step records, or after `ChunkLog.flush_s` [s].
CHUNK_BYTES = 8 << 20


def _shape(spec: tuple[str | int, ...], n: int) -> tuple[int, ...]:
    return tuple(n if d == "N" else int(d) for d in spec)


class ChunkLog:
    """The streaming writer of one run's records into out/chunks.

    add_step / add_cycle take one row (keyword per field; min_clearance and min_separation of steps are computed
    here if not given); a chunk is written once it holds chunk_bytes or flush_s wall seconds have passed since the
    last one. extra_steps: more per-step fields (e.g. the recorder's heard mask), kept in the chunks only.
    OSError (one line: the folder, the reason, how far the partial run goes) if a chunk cannot be written.
    """

    def __init__(
        self,
        out: Path,
        n_agents: int,
        *,
        tau: np.ndarray,
        obstacles: np.ndarray,
        waypoints: np.ndarray,
        meta: dict[str, Any],
        extra_steps: dict[str, tuple[tuple[str | int, ...], str]] | None = None,
        chunk_bytes: int | None = None,
        flush_s: float = 1.0,
    ) -> None:
        from formation_mpc.io import write_atomic, write_json

        self.out = Path(out)
        self.dir = self.out / CHUNK_DIR
        self.n = int(n_agents)
        self.obstacles = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        self.step_fields = {**STEP_FIELDS, **(extra_steps or {})}
        self.flush_s = flush_s
        row_bytes = sum(8 * int(np.prod(_shape(s, self.n))) for s, _ in self.step_fields.values())
        self.rows_per_chunk = max(1, (chunk_bytes or CHUNK_BYTES) // max(row_bytes, 1))
        self._steps: dict[str, list[np.ndarray]] = {k: [] for k in self.step_fields}
        self._cycles: dict[str, list[np.ndarray]] = {k: [] for k in CYCLE_FIELDS}
        self._counts = {"steps": 0, "cycles": 0}
        self.rows = {"steps": 0, "cycles": 0}
        self.last_time = 0.0
        self._last_flush = time.monotonic()
        self.closed = False
        self.dir.mkdir(parents=True, exist_ok=True)
        static = {"tau": np.asarray(tau, float), "obstacles": self.obstacles, "waypoints": np.asarray(waypoints, float)}
        write_atomic(self.dir / "static.npz", lambda f: np.savez(f, **static), binary=True)  # type: ignore[arg-type]
        write_json(self.dir / "meta.json", meta)
        self._write_index(complete=False, reached=False)

    def _write_index(self, *, complete: bool, reached: bool, ended: str | None = None) -> None:
        from formation_mpc.io import write_json

        write_json(self.dir / "index.json", {
            "format": FORMAT, "n_agents": self.n, "steps": sorted(self.step_fields), "cycles": sorted(CYCLE_FIELDS),
            "complete": complete, "reached": reached, "ended": ended, "step_rows": self.rows["steps"],
            "cycle_rows": self.rows["cycles"], "last_time_s": self.last_time,
        })  # fmt: skip

    def add_step(self, **row: Any) -> None:
        for k in self.step_fields:
            if k in row:
                self._steps[k].append(np.array(row[k], dtype=self.step_fields[k][1]))
        self.last_time = float(row["time"])
        if self._counts["steps"] == 0:  # the first step at once: a run killed early still has one
            self.flush()
        else:
            self._maybe_flush(len(self._steps["time"]))

    def add_cycle(self, **row: Any) -> None:
        for k, (_, dt) in CYCLE_FIELDS.items():
            v = row.get(k)
            self._cycles[k].append(np.array(np.nan if v is None else v, dtype=dt))
        self._maybe_flush(len(self._steps["time"]))

    def _maybe_flush(self, pending_steps: int) -> None:
        if pending_steps >= self.rows_per_chunk or time.monotonic() - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        """Write what is buffered as the next chunk(s) (each atomically)."""
        self._last_flush = time.monotonic()
        if self._steps["time"]:
            arrays = {k: np.stack(v) for k, v in self._steps.items() if v}
            pos = arrays["poses"][:, :, :2]
            if "min_clearance" not in arrays:
                from formation_mpc.obstacles import clearance

                arrays["min_clearance"] = clearance(pos, self.obstacles).min(axis=1)
            if "min_separation" not in arrays:
                from formation_mpc.metrics import min_separation

                arrays["min_separation"] = min_separation(pos) if self.n >= 2 else np.full(pos.shape[0], np.inf)
            self._write_chunk("steps", arrays)
            for v in self._steps.values():
                v.clear()
        if self._cycles["cycle_time"]:
            self._write_chunk("cycles", {k: np.stack(v) for k, v in self._cycles.items()})
            for v in self._cycles.values():
                v.clear()

    def _write_chunk(self, kind: str, arrays: dict[str, np.ndarray]) -> None:
        from formation_mpc.io import write_atomic

        path = self.dir / f"{kind}-{self._counts[kind]:06d}.npz"
        try:
            write_atomic(path, lambda f: np.savez(f, **arrays), binary=True)  # type: ignore[arg-type]
        except OSError as err:
            done = self._done_time()
            raise OSError(err.errno, f"cannot write the run log {str(path)!r} ({err.strerror or err}); "
                          f"{str(self.out)!r} holds a partial run up to t = {done:.2f} s") from None  # fmt: skip
        self._counts[kind] += 1
        self.rows[kind] += len(next(iter(arrays.values())))

    def _done_time(self) -> float:
        try:
            return float(ChunkedRun(self.out).time[-1])
        except (RunFileError, OSError, ValueError, IndexError):
            return 0.0

    def close(self, *, complete: bool, reached: bool = False, ended: str | None = None) -> None:
        """Write what is left and mark the log complete (the run ended) or partial (interrupted, failed)."""
        if self.closed:
            return
        self.closed = True
        self.flush()
        self._write_index(complete=complete, reached=reached, ended=ended)


class ChunkedRun:
    """A run folder's chunks, read one chunk at a time (`steps`) or whole (`arrays`)."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.dir = self.run_dir / CHUNK_DIR
        try:
            self.index = json.loads((self.dir / "index.json").read_text())
            self.meta = json.loads((self.dir / "meta.json").read_text())
            with np.load(self.dir / "static.npz") as z:
                self.static = {k: z[k] for k in STATIC_FIELDS}
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as err:
            raise RunFileError(f"cannot read the run log in {str(self.run_dir)!r}: {str(err)[:200]}") from None
        self.n = int(self.index["n_agents"])
        self.step_files = sorted(self.dir.glob("steps-*.npz"))
        self.cycle_files = sorted(self.dir.glob("cycles-*.npz"))
        self.complete = bool(self.index.get("complete"))
        self.reached = bool(self.index.get("reached")) and self.complete
        self._small: dict[str, np.ndarray] = {}
        # a small log is read once and kept (a summary reads the steps several times); a big one chunk by chunk
        small_log = sum(f.stat().st_size for f in self.step_files) <= CACHE_BYTES
        self._cache: dict[Path, dict[str, np.ndarray]] | None = {} if small_log else None

    def steps(self, names: Sequence[str], stride: int = 1) -> Iterator[dict[str, np.ndarray]]:
        """The step fields `names`, chunk by chunk; with stride s only the global rows 0, s, 2s, ..."""
        start = 0
        for f in self.step_files:
            if self._cache is not None:
                if f not in self._cache:
                    with np.load(f) as z:
                        self._cache[f] = {k: z[k] for k in z.files}
                z = self._cache[f]
                rows = int(z["time"].shape[0])
                first = (-start) % stride
                if first < rows:
                    yield {k: z[k][first::stride] for k in names}
                start += rows
                continue
            with np.load(f) as zf:
                rows = int(zf["time"].shape[0])
                first = (-start) % stride
                if first < rows:
                    yield {k: zf[k][first::stride] for k in names}
            start += rows

    def cycles(self, names: Sequence[str]) -> Iterator[dict[str, np.ndarray]]:
        for f in self.cycle_files:
            with np.load(f) as z:
                yield {k: z[k] for k in names}

    def step_field(self, name: str) -> np.ndarray:
        if name not in self._small:
            names = [name] if name not in _SMALL_STEPS else list(_SMALL_STEPS)  # the small ones in one pass
            parts: dict[str, list[np.ndarray]] = {k: [] for k in names}
            for c in self.steps(names):
                for k in names:
                    parts[k].append(c[k])
            for k in names:
                n_shape = _shape(STEP_FIELDS[k][0], self.n) if k in STEP_FIELDS else ()
                self._small[k] = np.concatenate(parts[k]) if parts[k] else np.zeros((0, *n_shape))
        return self._small[name]

    def cycle_field(self, name: str) -> np.ndarray:
        """Cycle field `name` of the whole run: the per-agent ones (θ, leader poses) read on their own, the small
        ones all together in one pass over the cycle chunks (and kept)."""
        key = "c:" + name
        if key not in self._small:
            names = [name] if name in _AGENT_CYCLES else [k for k in CYCLE_FIELDS if k not in _AGENT_CYCLES]
            parts: dict[str, list[np.ndarray]] = {k: [] for k in names}
            for c in self.cycles(names):
                for k in names:
                    parts[k].append(c[k])
            for k in names:
                spec, dt = CYCLE_FIELDS[k]
                empty = np.zeros((0, *_shape(spec, self.n)), dtype=dt)
                whole = np.concatenate(parts[k]) if parts[k] else empty
                if k in _AGENT_CYCLES:  # (cycles, N, ·): read again when asked, not kept
                    return whole
                self._small["c:" + k] = whole
        return self._small[key]

    @property
    def cycle_rows(self) -> int:
        return int(self.cycle_field("cycle_time").shape[0])

    @property
    def time(self) -> np.ndarray:
        return self.step_field("time")

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array of run.npz, in memory."""
        out: dict[str, np.ndarray] = {}
        for name in STEP_FIELDS:
            out[name] = self.step_field(name) if name in ("time", "min_clearance", "min_separation") else \
                _cat([c[name] for c in self.steps([name])], (0, *_shape(STEP_FIELDS[name][0], self.n)))  # fmt: skip
        for name in CYCLE_FIELDS:
            out[name] = self.cycle_field(name)
        gap = out["optimality_gap"]
        out["optimality_gap"] = gap[~np.isnan(gap)]
        out.update(self.static)
        out["reached"] = np.array(self.reached)
        return out


def _cat(parts: list[np.ndarray], empty: tuple[int, ...]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(empty)


def has_chunks(run_dir: Path) -> bool:
    return (Path(run_dir) / CHUNK_DIR / "index.json").is_file()


def clear_run_files(out: Path) -> None:
    """Remove a folder's run files (manifest first, so no manifest ever names files of another run)."""
    out = Path(out)
    (out / MANIFEST).unlink(missing_ok=True)
    for name in FINAL_FILES:
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / CHUNK_DIR, ignore_errors=True)


def is_partial(run_dir: Path) -> bool:
    """Whether the run in run_dir did not end: chunks without a manifest, or a manifest saying partial."""
    run_dir = Path(run_dir)
    try:
        manifest = json.loads((run_dir / MANIFEST).read_text())
        return not bool(manifest.get("complete"))
    except (OSError, ValueError, AttributeError):
        return has_chunks(run_dir)


def file_digest(path: Path) -> dict[str, Any]:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {"bytes": path.stat().st_size, "sha256": h.hexdigest()}


def write_manifest(out: Path, *, complete: bool, ended: str | None = None) -> dict[str, Any]:
    """manifest.json (atomically, last): the final files with sizes and SHA-256, complete or partial."""
    from formation_mpc.io import write_json

    manifest = {"format": FORMAT, "complete": complete, "partial": not complete, "ended": ended,
                "files": {name: file_digest(out / name) for name in FINAL_FILES}}  # fmt: skip
    write_json(out / MANIFEST, manifest)
    return manifest


def read_manifest(run_dir: Path) -> dict[str, Any] | None:
    """The folder's manifest, or None; RunFileError if its files are missing or differ in size from it."""
    path = Path(run_dir) / MANIFEST
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
        files = manifest["files"]
        for name, info in files.items():
            size = (Path(run_dir) / name).stat().st_size
            if size != int(info["bytes"]):
                raise RunFileError(f"{str(run_dir)!r}: {name} has {size} bytes, the manifest says {info['bytes']}")
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise RunFileError(f"{str(run_dir)!r}: its run files do not match manifest.json ({str(err)[:160]})") from None
    return manifest if isinstance(manifest, dict) else None


def verify_run(run_dir: Path) -> bool:
    """Whether every file manifest.json names has the size and SHA-256 it records."""
    manifest = read_manifest(run_dir)
    if manifest is None:
        return False
    return all(file_digest(Path(run_dir) / n) == dict(info) for n, info in manifest["files"].items())


def write_npz_streaming(f: Any, members: Sequence[tuple[str, np.dtype, tuple[int, ...], Iterator[np.ndarray]]]) -> None:
    """Write an .npz (zip of .npy members, stored) to the binary file f, each member's data from an iterator of
    consecutive row blocks: np.load reads it like `np.savez`'s, and only one block is in memory.

    Stored, not deflated: deflate saved 13 % of scale-demo's 69 MB of float64 records and took 14 s, twenty times
    the rest of the post-processing."""
    with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, dtype, shape, blocks in members:
            with zf.open(name + ".npy", "w", force_zip64=True) as member:
                header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False,
                          "shape": tuple(int(s) for s in shape)}  # fmt: skip
                np.lib.format.write_array_header_1_0(member, header)
                for block in blocks:
                    member.write(np.ascontiguousarray(block, dtype=dtype).tobytes())


def finalize(
    out: Path,
    *,
    extra: dict[str, Any] | None = None,
    loop_time: float | None = None,
    loop_end: float | None = None,
    exclude: Sequence[int] = (),
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Turn out/chunks into run.npz, run.json, summary.json and manifest.json (bounded memory); returns the summary.

    extra: more run.json fields; loop_time, loop_end, progress: see `io.write_run`; exclude: agents whose poses the
    formation measure leaves out (dead robots). The chunks are removed once the manifest is written.
    """
    from formation_mpc.io import summarize, write_atomic, write_json

    t_post = loop_end if loop_end is not None else time.perf_counter()
    run = ChunkedRun(out)
    t_rows = int(run.time.shape[0])
    if t_rows == 0:
        raise RunFileError(f"{str(out)!r}: the run ended before its first logged step; nothing to write")
    members: list[tuple[str, np.dtype, tuple[int, ...], Iterator[np.ndarray]]] = []
    for name, (spec, dt) in STEP_FIELDS.items():
        members.append((name, np.dtype(dt), (t_rows, *_shape(spec, run.n)), _blocks(run, name)))
    gap = run.cycle_field("optimality_gap")
    c_rows = run.cycle_rows
    for name, (spec, dt) in CYCLE_FIELDS.items():
        if name in _AGENT_CYCLES:  # chunk by chunk, as the steps
            members.append((name, np.dtype(dt), (c_rows, *_shape(spec, run.n)), _cycle_blocks(run, name)))
            continue
        a = run.cycle_field(name) if name != "optimality_gap" else gap[~np.isnan(gap)]
        members.append((name, np.dtype(dt), a.shape, iter([a])))
    for name, a in run.static.items():
        members.append((name, a.dtype, a.shape, iter([a])))
    members.append(("reached", np.dtype(bool), (), iter([np.array(run.reached)])))
    write_atomic(out / "run.npz", lambda f: write_npz_streaming(f, members), binary=True)
    meta = {**run.meta, "files": {"arrays": "run.npz", "summary": "summary.json", "manifest": MANIFEST},
            **(extra or {}), "partial": not run.complete}  # fmt: skip
    write_json(out / "run.json", meta)
    summary = summarize(run_view(run, meta), loop_time=loop_time, progress=progress, exclude=exclude)
    summary["post_time_s"] = time.perf_counter() - t_post
    write_json(out / "summary.json", summary)
    write_manifest(out, complete=run.complete, ended=run.index.get("ended"))
    shutil.rmtree(run.dir, ignore_errors=True)
    return summary


def _blocks(run: ChunkedRun, name: str) -> Iterator[np.ndarray]:
    for c in run.steps([name]):
        yield c[name]


def _cycle_blocks(run: ChunkedRun, name: str) -> Iterator[np.ndarray]:
    for c in run.cycles([name]):
        yield c[name]


class RunView:
    """What `io.summarize` reads of a run, chunk by chunk: a `RunResult` in memory or a folder's chunks."""

    def __init__(self, *, time_: np.ndarray, min_separation: np.ndarray, cycles: dict[str, np.ndarray],
                 tau: np.ndarray, obstacles: np.ndarray, reached: bool, wall_time: float, partial: bool,
                 steps: Callable[[Sequence[str], int], Iterator[dict[str, np.ndarray]]],
                 n_agents: int, min_clearance: np.ndarray | None = None,
                 scenario: dict[str, Any] | None = None) -> None:  # fmt: skip
        self.time = time_
        self.min_separation = min_separation
        self.min_clearance = min_clearance  # (T,) per logged step, or None (then computed from the poses)
        self.scenario = scenario if isinstance(scenario, dict) else {}  # the resolved scenario, {} if unknown
        self.cycles = cycles
        self.tau, self.obstacles, self.reached = tau, obstacles, reached
        self.wall_time, self.partial = wall_time, partial
        self.steps = steps
        self.n_agents = n_agents

    def row(self, k: int, name: str) -> np.ndarray:
        """Step field `name` of row k."""
        start = 0
        for c in self.steps([name, "time"], 1):
            rows = c["time"].shape[0]
            if k < start + rows:
                return c[name][k - start]
            start += rows
        raise IndexError(k)


def run_view(run: ChunkedRun, meta: dict[str, Any]) -> RunView:
    gap = run.cycle_field("optimality_gap")
    cycles = {k: run.cycle_field(k) for k in ("cycle_time", "theta_spread", "leader_spread", "waypoint_index")}
    cycles["optimality_gap"] = gap[~np.isnan(gap)]
    return RunView(time_=run.time, min_separation=run.step_field("min_separation"), cycles=cycles,
                   tau=run.static["tau"], obstacles=run.static["obstacles"], reached=run.reached, wall_time=0.0,
                   partial=bool(meta.get("partial", not run.complete)), steps=run.steps, n_agents=run.n,
                   min_clearance=run.step_field("min_clearance"), scenario=meta.get("scenario"))  # fmt: skip


def memory_view(result: Any, block: int = 4096) -> RunView:
    """The `RunView` of a `RunResult` in memory (blocks of logged steps)."""

    def steps(names: Sequence[str], stride: int) -> Iterator[dict[str, np.ndarray]]:
        arrays = {k: getattr(result, k)[::stride] for k in names}
        n_t = arrays[names[0]].shape[0]
        for a in range(0, max(n_t, 1), block):
            yield {k: v[a : a + block] for k, v in arrays.items()}

    sep = result.min_separation
    if sep.shape != result.time.shape:
        from formation_mpc.metrics import min_separation

        sep = min_separation(result.poses[:, :, :2])
    cycles = {k: getattr(result, k) for k in ("cycle_time", "theta_spread", "leader_spread", "waypoint_index",
                                               "optimality_gap")}  # fmt: skip
    return RunView(time_=result.time, min_separation=sep, cycles=cycles, tau=result.tau, obstacles=result.obstacles,
                   reached=bool(result.reached), wall_time=float(result.wall_time),
                   partial=bool(result.meta.get("partial", False)), steps=steps,
                   n_agents=int(result.poses.shape[1]), scenario=result.meta.get("scenario"),
                   min_clearance=result.min_clearance if result.min_clearance.shape == result.time.shape
                   else None)  # fmt: skip
