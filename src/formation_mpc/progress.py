"""Progress on stderr: bars with rate and ETA (tqdm), drawn only when stderr is a terminal.

A pipe, a log file or CI sees none of it; the commands' own result lines go to stdout as before.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, TextIO

from tqdm import tqdm

#: Width of the bars' line [characters]: fits a terminal of 100 columns.
NCOLS = 96


def on_terminal(stream: TextIO | None = None) -> bool:
    """Whether stream (default stderr) is a terminal, where progress is drawn."""
    s = stream if stream is not None else sys.stderr
    try:
        return bool(s.isatty())
    except (AttributeError, ValueError):  # closed or not a file
        return False


def bar(total: float | None, desc: str, unit: str = "it", **kw: Any) -> tqdm:
    """A tqdm bar on stderr (rate and ETA), disabled when stderr is not a terminal."""
    # nrows: a terminal that reports no size (0 rows) would otherwise hide the bar
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=not on_terminal(), ncols=NCOLS, nrows=50,
                leave=True, **kw)  # fmt: skip


class SimProgress:
    """The bar of a simulation: simulated seconds out of the duration, rate = simulated s per wall s (the
    real-time factor), ETA. Call it as `progress(t, duration)` once per cycle; `finish` fills the bar and says
    why the run ended. After the last cycle (t at the duration, or no new cycle for five typical cycle times:
    the run ended at its last waypoint) the bar says the simulator is finishing its records and counts the
    seconds, so that a large team's records are not a silent minute."""

    #: How often the bar is redrawn while no cycle arrives [s].
    TICK_S = 0.5

    def __init__(self, desc: str, total_s: float) -> None:
        self.total = float(total_s)
        fmt = "{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.0f} s sim [{elapsed}<{remaining}, {rate_fmt}]{postfix}"
        self.bar = bar(self.total, desc, unit=" sim-s", bar_format=fmt)
        self.last_call: float | None = None  # perf_counter of the last cycle's call: the loop's end
        self.gaps: list[float] = []  # wall time between cycles [s]
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.ticker: threading.Thread | None = None
        if not self.bar.disable:
            self.ticker = threading.Thread(target=self._tick, daemon=True)
            self.ticker.start()

    def __call__(self, t: float, total: float) -> None:
        now = time.perf_counter()
        with self.lock:
            if self.last_call is not None:
                self.gaps.append(now - self.last_call)
            self.last_call = now
            self.bar.update(min(float(t), self.total) - self.bar.n)

    def _finishing(self, now: float) -> float | None:
        """Seconds since the loop ended, if it looks ended (see the class docstring), else None."""
        if self.last_call is None:
            return None
        quiet = now - self.last_call
        if self.bar.n >= self.total - 1e-9:
            return quiet
        typical = sorted(self.gaps)[len(self.gaps) // 2] if self.gaps else None
        return quiet if typical is not None and quiet > max(1.0, 5.0 * typical) else None

    def _tick(self) -> None:
        while not self.stop.wait(self.TICK_S):
            with self.lock:
                if self.last_call is None:  # the first cycle (it may be compiling a kernel): keep the clock going
                    self.bar.refresh()
                    continue
                quiet = self._finishing(time.perf_counter())
                if quiet is not None and quiet >= 1.0:
                    self.bar.set_postfix_str(f"finishing the records ({quiet:.0f} s)", refresh=True)

    def _halt(self) -> None:
        self.stop.set()
        if self.ticker is not None:
            self.ticker.join()

    def finish(self, reached: bool, t_end: float) -> str:
        """Fill the bar, close it; returns the reason the run ended (one short phrase)."""
        self._halt()
        why = f"last waypoint reached at {t_end:.1f} s" if reached else f"duration of {self.total:g} s reached"
        self.bar.n = self.total  # full, without counting the jump into the rate
        self.bar.set_postfix_str(why, refresh=True)
        self.bar.close()
        return why

    def close(self) -> None:
        self._halt()
        self.bar.close()


@contextmanager
def ticking(desc: str) -> Iterator[None]:
    """A bar without a total that counts the elapsed seconds while the body runs (for work with no known
    length, e.g. compiling); nothing when stderr is not a terminal."""
    if not on_terminal():
        yield
        return
    b = bar(None, desc, bar_format="{desc}: {elapsed}")
    stop = threading.Event()

    def _tick() -> None:
        while not stop.wait(0.5):
            b.refresh()

    th = threading.Thread(target=_tick, daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join()
        b.close()


class LaunchStatus:
    """Live status of a Zenoh launch, as `launch_zenoh(during=...)`: a bar over the cycles (the slowest node's),
    with the nodes running, the neighbours they talk to and the round messages they missed so far, read from
    the nodes' event logs twice a second. Nothing when stderr is not a terminal."""

    def __init__(self, n_cycles: int, every_s: float = 0.5) -> None:
        self.enabled = on_terminal()
        self.every_s = every_s
        self.next_at = 0.0
        self.offsets: dict[int, int] = {}
        self.cycle: dict[int, int] = {}
        self.missing: dict[int, int] = {}
        self.nbrs: dict[int, int] = {}  # neighbours each node talks to in its latest cycle
        self.bar = bar(n_cycles, "launch", unit=" cycles",
                       bar_format="{desc}: {percentage:3.0f}%|{bar}| {n}/{total} cycles [{elapsed}<{remaining}]"
                       "{postfix}") if self.enabled else None  # fmt: skip

    def _read(self, i: int, path: Any) -> None:
        import json

        try:
            with open(path, "rb") as f:
                f.seek(self.offsets.get(i, 0))
                chunk = f.read()
        except OSError:
            return
        end = chunk.rfind(b"\n") + 1  # whole lines only; the rest is read next time
        self.offsets[i] = self.offsets.get(i, 0) + end
        for line in chunk[:end].splitlines():
            try:
                ev = json.loads(line)
            except ValueError:
                continue
            if ev.get("event") == "cycle":
                self.cycle[i] = int(ev.get("cycle", 0)) + 1
                self.missing[i] = int(ev.get("missing", 0))
                self.nbrs[i] = len(ev.get("nbrs") or [])

    def __call__(self, team: Any) -> None:
        if self.bar is None or time.monotonic() < self.next_at:
            return
        self.next_at = time.monotonic() + self.every_s
        if team.start_time is None:
            self.bar.set_postfix_str(f"{len(team.procs)} processes ready, starting", refresh=True)
            return
        for i, path in list(team.logs.items()):
            if isinstance(i, int) and 0 <= i < team.n:  # robot nodes (not the recorder)
                self._read(i, path)
        running = len(team.running())
        done = min(self.cycle.values()) if self.cycle else 0
        self.bar.update(max(0, min(done, int(self.bar.total)) - self.bar.n))
        heard = f", neighbours {min(self.nbrs.values())}-{max(self.nbrs.values())}" if self.nbrs else ""
        missed = sum(self.missing.values())
        self.bar.set_postfix_str(f"nodes {running}/{team.n}{heard}, missed messages {missed}", refresh=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
