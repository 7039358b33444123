"""Never silent on a terminal, quiet in a pipe: progress of `run` and `animate`, seen on a pseudo-terminal (the way
a user's shell shows it) and in a pipe. The compile notice of a first run is tested in a fresh install
(test_install.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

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
    proc = subprocess.run([*CLI, "run", "paper-line", "--set", "world.duration=2", "--out", str(tmp_path / "r")],
                          capture_output=True, text=True, env=_env(), timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert "%|" not in proc.stdout
    assert "wrote" in proc.stdout


def test_warmup_compiles_once_then_says_cached(tmp_path: Path) -> None:
    from formation_mpc.warmup import compile_kernels, missing_kernels

    compile_kernels()
    assert missing_kernels() == []  # every kernel a run needs is in numba's cache now
    code, text = run_on_pty([*CLI, "warmup"], 300, _env())
    assert code == 0, text
    assert "compiled already" in text
