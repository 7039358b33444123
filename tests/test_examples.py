"""Every script in examples/ and the tutorial notebook run as written (with short simulated durations) and
produce what they say they produce."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import nbclient
import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


def _run(script: str, *args: str, cwd: Path, timeout: float = 240) -> str:
    env = {**os.environ, "MPLBACKEND": "Agg", "PYTHONPATH": str(ROOT / "src")}
    proc = subprocess.run([sys.executable, str(EXAMPLES / script), *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_build_scenario(tmp_path: Path) -> None:
    out = _run("build_scenario.py", "--set", "world.duration=2", "--out", "built", cwd=tmp_path)
    s = _summary(tmp_path / "built")
    assert s["simulated_time_s"] == pytest.approx(2.0, abs=0.02)
    assert "wedge-past-a-pillar: 5 robots" in out
    assert f"max {s['formation_max_distance_m']:.4f} m" in out
    assert json.loads((tmp_path / "built" / "run.json").read_text())["scenario"]["formation"]["shape"] == "wedge"


def test_run_and_plot(tmp_path: Path) -> None:
    _run("run_and_plot.py", "paper-gt", "--set", "world.duration=1.2", "--out", "gt", cwd=tmp_path)
    assert _summary(tmp_path / "gt")["cycles"] == 3
    for figure in ("paths.png", "theta.png"):
        assert (tmp_path / "gt" / figure).stat().st_size > 20_000, figure


def test_parameter_study(tmp_path: Path) -> None:
    out = _run("parameter_study.py", "--set", "world.duration=1.2", "--out", "study", cwd=tmp_path)
    with open(tmp_path / "study" / "sweep.csv") as f:
        rows = list(csv.DictReader(f))
    assert sorted(float(r["mpc.horizon"]) for r in rows) == [3.2, 4.0]
    assert all(float(r["simulated_time_s"]) == pytest.approx(1.2, abs=0.02) for r in rows)
    assert len([line for line in out.splitlines() if line.strip().startswith(("3.2", "4.0"))]) == 2


def test_robotarium_experiment(tmp_path: Path) -> None:
    out = _run("robotarium_experiment.py", "--set", "world.duration=1.32", "--out", "rob", cwd=tmp_path)
    assert "collisions 0, boundary violations 0" in out
    assert _summary(tmp_path / "rob")["simulated_time_s"] == pytest.approx(1.32, abs=0.04)


@pytest.mark.network
def test_robot_processes_reproduce_the_simulator(tmp_path: Path) -> None:
    out = _run("robot_processes.py", "--set", "world.duration=0.8", "--out", "procs", cwd=tmp_path, timeout=300)
    gap = float(out.split("largest pose difference from simulate ")[1].split()[0])
    assert gap < 1e-9
    assert (tmp_path / "procs" / "nodes").is_dir()
    assert _summary(tmp_path / "procs")["cycles"] == 2


def test_the_tutorial_notebook_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    nb = nbformat.read(EXAMPLES / "tutorial.ipynb", as_version=4)
    first = next(c for c in nb.cells if c.cell_type == "code")
    assert first.source.startswith("DURATION = ")
    first.source = "DURATION = 1.2"
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")  # figures shown as in Jupyter
    monkeypatch.setenv("PYTHONPATH", str(ROOT / "src"))
    nbclient.NotebookClient(
        nb, timeout=240, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    ).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    last = [c for c in nb.cells if c.cell_type == "code"][-1]
    assert last.outputs[-1]["data"]["text/plain"] == "True"  # the saved run loads back
    assert any("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))
    assert (tmp_path / "results" / "tutorial-all-ones" / "run.npz").is_file()
