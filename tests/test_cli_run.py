"""`formation-mpc run`, `reproduce`, `demo`: flags never override the scenario unless given, output folders are
never silently reused, run.json says what made the run, and the help a user reads."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from formation_mpc import cli
from formation_mpc.cli import build_parser, main
from formation_mpc.scenario import builtin_text

SHORT = ["--set", "world.duration=0.8"]


def _scenario_file(tmp_path: Path, log_every: int) -> Path:
    text = builtin_text("paper-line").replace("  plant_dt: 0.01", f"  plant_dt: 0.01\n  log_every: {log_every}")
    path = tmp_path / "my.yaml"
    path.write_text(text)
    return path


def test_log_every_absent_uses_the_scenarios_value_and_given_overrides_it(tmp_path: Path) -> None:
    yaml = _scenario_file(tmp_path, 7)
    assert main(["run", str(yaml), *SHORT, "--out", str(tmp_path / "a")]) == 0
    meta = json.loads((tmp_path / "a" / "run.json").read_text())
    assert meta["log_every"] == 7 == meta["scenario"]["world"]["log_every"]
    n_steps = round(0.8 / 0.01)
    assert np.load(tmp_path / "a" / "run.npz")["time"].shape == (-(-n_steps // 7) + 1,)
    assert main(["run", str(yaml), *SHORT, "--out", str(tmp_path / "b"), "--log-every", "2"]) == 0
    assert json.loads((tmp_path / "b" / "run.json").read_text())["log_every"] == 2
    assert np.load(tmp_path / "b" / "run.npz")["time"].shape == (n_steps // 2 + 1,)


def test_existing_folder_needs_force_and_is_left_untouched(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "old"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (out / "run.json").write_text("{}")
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.iterdir()}
    for cmd in (["run", "paper-line", *SHORT, "--out", str(out)], ["reproduce", "--duration", "0.4", "--out", str(out)],
                ["demo", "--duration", "0.4", "--out", str(out)]):  # fmt: skip
        capsys.readouterr()
        assert main(cmd) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1
        assert "--force" in err
        assert str(out) in err
        assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.iterdir()} == before
    assert main(["run", "paper-line", *SHORT, "--out", str(out), "--force"]) == 0
    assert (out / "notes.txt").read_text() == "mine"
    assert json.loads((out / "run.json").read_text())["scenario"]["name"] == "paper-line"


def test_default_output_folders_are_new_per_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["run", "paper-line", *SHORT]) == 0
    assert main(["run", "paper-line", *SHORT]) == 0
    runs = sorted((tmp_path / "results").iterdir())
    assert len(runs) == 2
    assert all(r.name.startswith("paper-line-") and (r / "run.npz").is_file() for r in runs)


def test_run_json_records_versions_command_and_commit(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["run", "paper-line", *SHORT, "--out", str(tmp_path / "r"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    meta = json.loads((tmp_path / "r" / "run.json").read_text())
    assert meta["command"] == f"formation-mpc run paper-line --set world.duration=0.8 --out {tmp_path / 'r'} --json"
    import numba
    import scipy

    assert meta["versions"]["numba"] == numba.__version__
    assert meta["versions"]["numpy"] == np.__version__
    assert meta["versions"]["scipy"] == scipy.__version__
    src = Path(cli.__file__).parent
    head = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:  # running from a checkout: the commit is the checkout's
        assert meta["git"]["commit"] == head.stdout.strip()
    # the loop and the post-processing are timed apart; the real-time factor is the loop's
    assert summary["wall_time_s"] > 0
    assert summary["post_time_s"] > 0
    assert summary["real_time_factor"] == pytest.approx(summary["simulated_time_s"] / summary["wall_time_s"])
    assert summary["ended"] == "duration of 0.8 s reached"
    on_disk = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert on_disk["post_time_s"] == summary["post_time_s"]


def test_violation_warning_is_one_line_on_stderr(capsys: pytest.CaptureFixture) -> None:
    closest = [{"pair": [3, 9], "min_distance_m": 0.0004}]
    near = {"near_collision_steps": 4, "near_collision_pairs": 1, "near_collision_distance_m": 0.11,
            "near_collision_first_time_s": 12.0, "boundary_violation_steps": None,
            "violations": {"near_collisions": closest, "boundary": []}}  # fmt: skip
    cli._warn_violations(near, "formation-mpc launch")
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("formation-mpc launch: warning: 1 robot pair(s) closer than 0.110 m")
    assert "robots 3 and 9 at 0.000 m" in captured.err
    assert "t = 12.00 s" in captured.err
    assert captured.err.count("\n") == 1
    cli._warn_violations({**near, "near_collision_steps": 0, "boundary_violation_steps": 0})
    assert capsys.readouterr().err == ""


def _subparsers() -> dict:
    parser = build_parser()
    (action,) = [a for a in parser._actions if a.dest == "command"]
    return {"top": parser, **action.choices}


def test_help_lists_user_commands_with_examples(capsys: pytest.CaptureFixture) -> None:
    assert main(["--help"]) == 0
    top = capsys.readouterr().out
    listed = {line.split()[0] for line in top.splitlines() if line.startswith("    ") and line.split()}
    assert {"run", "reproduce", "demo", "plot", "animate", "export", "launch", "warmup"} <= listed
    assert not {"node", "record"} & listed  # internal: started by launch
    for name, p in _subparsers().items():
        text = p.format_help()
        assert "examples:\n  formation-mpc" in text, name
        for word in ("issue", "for now", "/shared", "../shared"):
            assert word not in text.lower(), (name, word)


def test_launch_names_the_extra_it_needs(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "zenoh" else real(name, *a))
    assert main(["launch", "paper-line", "--duration", "0.8"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "pip install 'formation-mpc[runtime]'" in err


def test_scenario_texts_a_user_reads_have_no_development_history(capsys: pytest.CaptureFixture) -> None:
    from formation_mpc.scenario import builtin_names

    assert main(["scenarios"]) == 0
    texts = [capsys.readouterr().out]
    for name in builtin_names():
        assert main(["scenarios", "--show", name]) == 0
        texts.append(capsys.readouterr().out)
    for text in texts:
        for word in ("issue", "for now", "ALGORITHM.md", "shared/"):
            assert word not in text, word


def test_what_commands_print_fits_100_columns(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    for cmd in (["scenarios"], ["analyze", "heading", "--v-fd", "0.5", "--eps", "0.1", "--omega-fd", "5"],
                ["run", "paper-line", *SHORT, "--out", "r"]):  # fmt: skip
        capsys.readouterr()
        assert main(cmd if cmd[0] != "run" else [*cmd[:-1], str(tmp_path / "r")]) == 0
        out = capsys.readouterr().out
        assert max(len(line) for line in out.splitlines() if not line.startswith("wrote ")) <= 100, cmd


def test_demo_is_the_papers_experiment_and_section_two(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The four trials with their figures and table, and Sec. II (`demo.section_two`, run once here for the
    whole suite): Fig. 2 for both ω_fd and the tracking example, figures and summary.json."""
    out = tmp_path / "demo"
    assert main(["demo", "--duration", "0.4", "--out", str(out)]) == 0
    with (out / "results.csv").open() as f:
        assert len(f.read().strip().splitlines()) == 1 + 4  # the four trials
    for formation in ("paper-line", "paper-gt"):
        assert (out / formation / "figures" / "fig4_row.png").is_file()
        assert (out / formation / "figures" / "snapshots.png").is_file()
    assert "wrote 4 files into" in capsys.readouterr().out
    sec2_dir = out / "section2"
    names = {p.name for p in sec2_dir.iterdir()}
    assert {"heading_omega_fd_5.png", "heading_omega_fd_100.png", "tracking_arc.png", "summary.json"} <= names
    for png in sec2_dir.glob("*.png"):
        assert png.read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    sec2 = json.loads((sec2_dir / "summary.json").read_text())
    assert [h["omega_fd"] for h in sec2["heading"]] == [5.0, 100.0]
    assert sec2["heading"][0]["unstable_equilibrium"] == pytest.approx(-math.pi / 2)
    track = sec2["tracking"]
    assert track["initial_position_error_m"] > 1.0
    assert track["final_position_error_m"] < 1e-6
    assert track["max_abs_v"] <= track["limits"]["v_max"]
    assert track["max_abs_omega"] <= track["limits"]["omega_max"]


def test_check_optimality_flag_reports_the_gap(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert (
        main(["run", "paper-line", "--set", "world.duration=1.2", "--check-optimality", "--out", str(tmp_path / "g")])
        == 0
    )
    summary = json.loads((tmp_path / "g" / "summary.json").read_text())
    gap = np.load(tmp_path / "g" / "run.npz")["optimality_gap"]
    assert gap.shape == (3,)
    assert summary["optimality_gap_max"] == pytest.approx(float(gap.max()))
    assert "optimality gap at switch" in capsys.readouterr().out
    assert main(["run", "paper-line", "--set", "world.duration=0.8", "--out", str(tmp_path / "n")]) == 0
    assert json.loads((tmp_path / "n" / "summary.json").read_text())["optimality_gap_max"] is None
