"""`formation-mpc analyze heading`. The Sec. II part of `formation-mpc demo` (`demo.section_two`: Fig. 2 and the
tracking example) is tested with the demo itself in tests/test_cli_run.py, which runs it once."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from formation_mpc.cli import main

PAPER = ["analyze", "heading", "--v-fd", "0.5", "--eps", "0.1", "--omega-fd", "5"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_json_gives_e_star_minus_pi_over_2_and_the_interval(capsys):
    assert main([*PAPER, "--json"]) == 0
    out = capsys.readouterr().out
    d = json.loads(out)  # exactly one JSON object on stdout
    assert d["unstable_equilibrium"] == pytest.approx(-math.pi / 2, abs=1e-6)
    lo, hi = d["vdot_nonpositive_interval"]
    assert lo == pytest.approx(-math.pi / 2, abs=1e-6)
    assert hi == math.pi
    times = d["convergence_time_s"]
    assert len(times) == 361
    assert all(len(pair) == 2 for pair in times)
    assert times[0][0] == -math.pi
    assert times[-1][0] == math.pi
    finite = [t for _, t in times if t is not None]
    assert len(finite) == 360  # all but the start on e*
    assert 0.0 < max(finite) < 5.0


def test_omega_fd_100_is_the_papers_right_panel(capsys):
    assert main(["analyze", "heading", "--v-fd", "0.5", "--eps", "0.1", "--omega-fd", "100", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["unstable_equilibrium"] == pytest.approx(-2 * math.atan(0.5 / (0.1 * 100)), abs=1e-12)
    assert all(t is not None for _, t in d["convergence_time_s"])  # "convergence is always achieved"


def test_text_output_names_e_star_and_the_interval(capsys):
    assert main(PAPER) == 0
    out = capsys.readouterr().out
    assert "e* = -1.570796327" in out
    assert "[-1.570796327, 3.141592654)" in out


def test_out_writes_the_figures_and_json(tmp_path, capsys):
    out_dir = tmp_path / "fig2"
    assert main([*PAPER, "--out", str(out_dir)]) == 0
    for name in ("heading_lyapunov.png", "heading_convergence.png"):
        data = (out_dir / name).read_bytes()
        assert data.startswith(PNG_MAGIC)
        assert len(data) > 10_000
    saved = json.loads((out_dir / "heading.json").read_text())
    assert saved["unstable_equilibrium"] == pytest.approx(-math.pi / 2)
    assert str(out_dir / "heading_lyapunov.png") in capsys.readouterr().out


@pytest.mark.parametrize(
    ("flags", "field"),
    [
        (["--v-fd", "0.5", "--eps", "-0.1", "--omega-fd", "5"], "--eps"),
        (["--v-fd", "0.5", "--eps", "0", "--omega-fd", "5"], "--eps"),
        (["--v-fd", "abc", "--eps", "0.1", "--omega-fd", "5"], "--v-fd"),
        (["--v-fd", "0.5", "--eps", "0.1", "--omega-fd", "nan"], "--omega-fd"),
        (["--v-fd", "0.5", "--eps", "0.1"], "--omega-fd"),
        (["--v-fd", "0.5", "--eps", "0.1", "--omega-fd", "5", "--n-e0", "1"], "--n-e0"),
        (["--v-fd", "0.5", "--eps", "0.1", "--omega-fd", "5", "--bogus"], "--bogus"),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(flags, field, capsys):
    assert main(["analyze", "heading", *flags]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1
    assert "error" in lines[0]
    assert field in lines[0]
    assert "Traceback" not in captured.err


def test_console_script_bad_input_in_a_real_process():
    script = Path(sys.executable).with_name("formation-mpc")
    if not script.exists():  # the entry point is part of the package; a missing one is an install defect
        pytest.fail(f"console script not installed next to {sys.executable}")
    proc = subprocess.run([str(script), *PAPER[:-1], "-5x"], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1
    assert "--omega-fd" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_help_exits_0_and_missing_command_exits_2(capsys):
    assert main(["--help"]) == 0
    assert "analyze" in capsys.readouterr().out
    assert main([]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
