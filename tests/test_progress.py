"""Never silent on a terminal, quiet in a pipe: progress of `run` and `animate`, seen on a pseudo-terminal (the way
a user's shell shows it) and in a pipe. The compile notice of a first run is tested in a fresh install
(test_install.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import formation_mpc
from _pty import run_on_pty

SRC = str(Path(formation_mpc.__file__).parent.parent)
CLI = [sys.executable, "-m", "formation_mpc.cli"]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": SRC + os.pathsep + os.environ.get("PYTHONPATH", ""), "MPLBACKEND": "Agg"}


def test_run_and_animate_show_progress_on_a_terminal(tmp_path: Path) -> None:
    out = tmp_path / "run"
    code, text = run_on_pty([*CLI, "run", "paper-line", "--set", "world.duration=4", "--out", str(out)], 300, _env())
    assert code == 0, text
    assert "paper-line:" in text
    assert "100%|" in text  # the bar fills at the end
    assert "4.0/4 s sim" in text
    assert "sim-s/s" in text  # the rate: simulated seconds per wall second
    assert "duration of 4 s reached" in text  # why it ended
    assert "post-processing:" in text
    code, text = run_on_pty([*CLI, "animate", str(out), "--max-frames", "5"], 300, _env())
    assert code == 0, text
    assert "animate run.gif:" in text
    assert "5/5" in text


def test_a_run_that_reaches_its_last_waypoint_shows_a_full_bar_and_says_so(tmp_path: Path) -> None:
    yaml = tmp_path / "near.yaml"
    # a single waypoint 1 m ahead: the leader arrives long before the 30 s
    yaml.write_text(
        "name: near\nworld: {duration: 30}\nagents: {count: 3}\nformation: {shape: line, count: 3}\n"
        "waypoints: {points: [[1.5, 0.0]], radius: 0.5}\n"
    )
    code, text = run_on_pty([*CLI, "run", str(yaml), "--out", str(tmp_path / "r")], 300, _env())
    assert code == 0, text
    final = [seg for seg in text.replace("\r", "\n").splitlines() if "s sim" in seg][-1]
    assert "100%|" in final
    assert "30.0/30 s sim" in final
    assert "last waypoint reached at" in final


def test_no_progress_in_a_pipe(tmp_path: Path) -> None:
    from formation_mpc.warmup import compile_kernels

    compile_kernels()  # a fresh checkout would first print the (one-line) compile notice
    proc = subprocess.run([*CLI, "run", "paper-line", "--set", "world.duration=2", "--out", str(tmp_path / "r")],
                          capture_output=True, text=True, env=_env(), timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert "%|" not in proc.stdout
    assert "wrote" in proc.stdout


def test_warmup_compiles_once_then_says_cached(tmp_path: Path) -> None:
    from formation_mpc.warmup import compile_kernels, missing_kernels

    compile_kernels(threaded=True)
    # every kernel a run needs is in numba's cache now, the threaded ones of a large team's batches too
    assert missing_kernels(threaded=True) == []
    code, text = run_on_pty([*CLI, "warmup"], 300, _env())
    assert code == 0, text
    assert "compiled already" in text


def test_launch_in_process_shows_progress_on_a_terminal(tmp_path: Path) -> None:
    cmd = [*CLI, "launch", "paper-line", "--transport", "inproc", "--lockstep", "--set", "agents.count=3",
           "--set", "formation.count=3", "--duration", "1.2", "--out", str(tmp_path / "l")]  # fmt: skip
    code, text = run_on_pty(cmd, 300, _env())
    assert code == 0, text
    assert "3 nodes in-process: 00:0" in text  # the elapsed time while the nodes run
    assert "3 cycles, 1.2 s" in text


def test_launch_status_reads_the_nodes_cycle_events(tmp_path: Path, monkeypatch, capsys) -> None:
    """The live status of a Zenoh launch from the node logs: the slowest node's cycle, the nodes still running,
    the round messages missed (LaunchStatus is the `during` hook of launch_zenoh)."""
    import json

    from formation_mpc import progress

    monkeypatch.setattr(progress, "on_terminal", lambda stream=None: True)
    logs = {i: tmp_path / f"node-{i}.jsonl" for i in range(2)}

    class Team:
        def __init__(self) -> None:
            self.n = 2
            self.start_time: float | None = None
            self.procs = {0: None, 1: None, 0xFFFF_FF00: None}
            self.logs = {**logs, 0xFFFF_FF00: tmp_path / "recorder.err"}

        def running(self) -> list[int]:
            return [0]

    team = Team()
    status = progress.LaunchStatus(10, every_s=0.0)
    status(team)
    assert "3 processes ready, starting" in capsys.readouterr().err
    team.start_time = 1.0
    logs[0].write_text("".join(json.dumps({"event": "cycle", "cycle": c, "missing": c, "nbrs": [1]}) + "\n"
                               for c in range(5)))  # fmt: skip
    logs[1].write_text(json.dumps({"event": "cycle", "cycle": 2, "missing": 1, "nbrs": []}) + "\n" + '{"event": "cyc')
    status(team)
    status.close()
    err = capsys.readouterr().err
    assert "3/10 cycles" in err  # node 1 finished cycle 2: three cycles
    assert "nodes 1/2, neighbours 0-1, missed messages 5" in err  # 4 + 1; the half-written line is not read yet


def test_the_bar_says_the_run_is_finishing_its_records(monkeypatch, capsys) -> None:
    """After the last cycle the simulator still turns its logs into arrays and clearances (long for a large
    team): the bar says so and counts the seconds instead of standing still."""
    import time

    from formation_mpc import progress

    monkeypatch.setattr(progress, "on_terminal", lambda stream=None: True)
    monkeypatch.setattr(progress.SimProgress, "TICK_S", 0.05)
    p = progress.SimProgress("x", 2.0)
    for k in range(1, 6):  # cycles 0.02 s apart, ending at the duration
        p(0.4 * k, 2.0)
        time.sleep(0.02)
    time.sleep(1.3)
    p.finish(False, 2.0)
    err = capsys.readouterr().err
    assert "finishing the records (1 s)" in err
    assert err.rstrip().endswith("duration of 2 s reached")


def test_the_compile_check_covers_every_kernel_a_run_compiles() -> None:
    """In a fresh interpreter, the kernels a short run compiles or loads and calls from Python are exactly
    `warmup.RUN_KERNELS`, so `ensure_compiled` cannot miss one (and leave a first run compiling silently inside its
    first cycle). The helpers compiled code calls have no Python entry and are compiled with their kernels."""
    code = (
        "import importlib, pkgutil, formation_mpc\n"
        "from numba.core.registry import CPUDispatcher\n"
        "from formation_mpc.warmup import compile_kernels\n"
        "compile_kernels()\n"
        "seen = set()\n"
        "for m in pkgutil.walk_packages(formation_mpc.__path__, 'formation_mpc.'):\n"
        "    try:\n"
        "        mod = importlib.import_module(m.name)\n"
        "    except ImportError:\n"
        "        continue\n"
        "    for k, v in vars(mod).items():\n"
        "        if not isinstance(v, CPUDispatcher) or v.targetoptions.get('no_cpython_wrapper'):\n"
        "            continue  # not a kernel, or one that only compiled code calls\n"
        "        if v.__module__ == m.name and v.signatures:\n"
        "            seen.add(m.name + ':' + k)\n"
        "print(sorted(seen))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(), timeout=600)
    assert proc.returncode == 0, proc.stderr
    from formation_mpc.warmup import RUN_KERNELS

    assert proc.stdout.strip() == str(sorted(RUN_KERNELS))


def test_launch_says_when_the_nodes_fell_behind_real_time() -> None:
    """Wall-clock nodes on a busy computer start their cycles late and drop each other's messages as too old:
    the launch says how late, how many were dropped and what to do (measured on this 2-core machine at a load
    average of 22-32: `launch paper-line` fell 241.6 s behind, 36,852 stale messages, the recorder kept 0.3 s)."""
    from formation_mpc.runtime.launch import realtime_report, realtime_warning

    def node(start: float, walls: list[float], stale: int, skipped: int = 0) -> list[dict]:
        cycles = [{"event": "cycle", "cycle": c, "wall": w} for c, w in enumerate(walls)]
        done = {"event": "done", "drops": {"stale": stale}, "rounds": 120 - skipped, "skipped": skipped}
        return [{"event": "start", "start_time": start}, *cycles, done]

    on_time = {0: node(100.0, [100.01, 100.41, 100.8], 0), 1: node(100.0, [100.0, 100.43, 100.82], 1, 24)}
    assert realtime_report(on_time, 0.4) == pytest.approx({"lag_s": 0.03, "stale": 1, "skipped": 24, "rounds": 216})
    assert realtime_warning(realtime_report(on_time, 0.4), 0.4) is None  # 24 of 240 rounds skipped: 10 %
    late = {**on_time, 2: node(100.0, [100.0, 101.5, 103.7], 40)}
    report = realtime_report(late, 0.4)
    assert report == pytest.approx({"lag_s": 2.9, "stale": 41, "skipped": 24, "rounds": 336})
    line = realtime_warning(report, 0.4)
    assert line is not None
    assert "\n" not in line
    assert "2.9 s behind real time" in line
    assert "41 of their neighbours' messages" in line
    assert "skipped 24 of 360 rounds" in line
    assert "--lockstep" in line
    # on time, but short of CPU: a quarter of the rounds skipped
    short = {0: node(100.0, [100.01, 100.41, 100.8], 0, 30), 1: node(100.0, [100.0, 100.43, 100.82], 1, 30)}
    line = realtime_warning(realtime_report(short, 0.4), 0.4)
    assert line is not None
    assert "skipped 60 of 240 rounds" in line
    empty = realtime_report({0: [{"event": "start", "start_time": 5.0}]}, 0.4)
    assert empty == {"lag_s": 0.0, "stale": 0, "skipped": 0, "rounds": 0}
