"""Ctrl-C on `formation-mpc launch --transport inproc` (the nodes as threads of the launcher): a partial run that
loads, plots and says it is partial, exit 130. SIGINT comes at a random time after the recording started; every
wait is bounded and the launcher is killed in the test's `finally`."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from formation_mpc import io
from formation_mpc.cli import main
from formation_mpc.result import RunResult


@pytest.fixture(autouse=True)
def _compiled() -> None:
    from formation_mpc.warmup import ensure_compiled

    ensure_compiled()


def _launch(out: Path) -> subprocess.Popen:
    src = str(Path(__file__).resolve().parents[1] / "src")
    env = dict(os.environ, PYTHONPATH=src + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "formation_mpc.cli", "launch", "paper-line", "--transport", "inproc", "--lockstep",
           "--set", "agents.count=3", "--set", "formation.count=3", "--duration", "30", "--out", str(out)]  # fmt: skip
    return subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env=env)  # fmt: skip


def _recording(out: Path, launcher: subprocess.Popen, timeout_s: float) -> bool:
    """Whether the launch streamed its first chunk of steps within timeout_s (False at once if it exited)."""
    end = time.monotonic() + timeout_s
    while not (out / "chunks" / "steps-000000.npz").exists():
        if launcher.poll() is not None or time.monotonic() >= end:
            return False
        time.sleep(0.02)
    return True


def test_ctrl_c_on_an_inproc_launch_writes_a_partial_run_that_loads_and_plots(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    delay = random.Random().uniform(0.2, 3.0)
    out = tmp_path / "run"
    launcher = _launch(out)
    try:
        assert _recording(out, launcher, 120.0), "the launch did not start recording"
        time.sleep(delay)
        os.kill(launcher.pid, signal.SIGINT)
        _, err = launcher.communicate(timeout=60)
        assert launcher.returncode == 130, (delay, err)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert (
            lines[-1]
            == f"formation-mpc launch: interrupted; every process it started was stopped; partial run in {out}"
        )
        assert "Traceback" not in err
        manifest = json.loads((out / "manifest.json").read_text())
        assert manifest["complete"] is False
        assert not (out / "chunks").exists()
        result = RunResult.load(out)
        arrays, meta = io.load_run(out)
        io.check_run(arrays, meta, str(out), tuple(io.RUN_SHAPES))
        assert meta["partial"] is True
        assert meta["transport"] == "inproc"
        summary = json.loads((out / "summary.json").read_text())
        assert summary["partial"] is True
        assert result.summary()["partial"] is True
        assert np.all(np.diff(result.time) > 0)  # no row twice, none out of order
        assert 0.0 < result.time[-1] < 30.0
        assert np.all(np.isfinite(result.poses))
        result.plot()
        capsys.readouterr()
        assert main(["plot", str(out), "--out", str(tmp_path / "figs")]) == 0
        assert "(of a partial run)" in capsys.readouterr().out
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGKILL)
            launcher.wait(timeout=10)
