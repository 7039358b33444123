"""The README's commands as a reader types them: every `formation-mpc` line of its shell blocks is a valid command
line (parsed by the CLI's own parser), every extra and `make` target it names exists, and the commands of its
"Use" block that finish in seconds run as written, in order, in an empty folder. The others (the whole
experiment, the centralized and the optimality runs, the animation, the real-time launch) are run with shorter
durations by their own tests."""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path

import pytest

from formation_mpc.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()

#: "Use" commands that take minutes (the paper's four trials, a centralized solve or an optimality check per cycle
#: over the full paper-line, its animation, a real-time minute); shortened, they run in test_cli_run,
#: test_optimality, test_install, test_progress and test_runtime_node.
LONG = ("--optimizer centralized", "--check-optimality", "reproduce", "animate", "launch")


def _blocks(text: str) -> list[str]:
    return re.findall(r"^```sh\n(.*?)^```", text, flags=re.S | re.M)


def _lines(block: str) -> list[str]:
    """The block's command lines: continuations joined, comments dropped."""
    joined = block.replace("\\\n", " ")
    lines = [re.split(r"\s+#\s", line, maxsplit=1)[0].strip() for line in joined.splitlines()]
    return [line for line in lines if line and not line.startswith("#")]


def _argv(line: str) -> tuple[list[str], str | None]:
    """(the formation-mpc arguments, the file stdout is redirected to) of a command line."""
    words = shlex.split(line)
    target = None
    if ">" in words:
        at = words.index(">")
        words, target = words[:at], words[at + 1]
    assert Path(words[0]).name == "formation-mpc", line
    return words[1:], target


def _commands() -> list[str]:
    return [ln for b in _blocks(README) for ln in _lines(b) if Path(shlex.split(ln)[0]).name == "formation-mpc"]


def test_every_readme_command_line_parses() -> None:
    lines = _commands()
    assert len(lines) >= 20
    for line in lines:
        argv, _ = _argv(line)
        try:
            build_parser().parse_args(argv)
        except SystemExit as stop:
            pytest.fail(f"the README's {line!r} does not parse (exit {stop.code})")


def test_the_extras_make_targets_and_files_the_readme_names_exist() -> None:
    extras = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"])
    named = set(re.findall(r"pip install '\.\[(\w+)\]'", README))
    assert named >= {"runtime", "export", "bench", "cluster", "docs", "test"}
    assert named <= extras
    targets = set(re.findall(r"^(\w+):", (ROOT / "Makefile").read_text(), flags=re.M))
    assert set(re.findall(r"`make (\w+)`", README)) | {"demo", "test"} <= targets
    for script in re.findall(r"python (examples/\w+\.py)", README):
        assert (ROOT / script).is_file(), script


def test_the_use_commands_run_as_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    (use,) = [b for b in _blocks(README) if b.startswith("source .venv/bin/activate\n")]
    lines = _lines(use)
    assert lines[0] == "source .venv/bin/activate"
    monkeypatch.chdir(tmp_path)
    ran = []
    for line in lines[1:]:
        if any(word in line for word in LONG):
            continue
        argv, target = _argv(line)
        code = main(argv)
        out, err = capsys.readouterr()
        assert code == 0, (line, err)
        if target is not None:
            (tmp_path / target).write_text(out)
        ran.append(argv[0])
    assert ran.count("run") == 2
    assert {"scenarios", "warmup", "plot", "export", "analyze"} <= set(ran)
    assert (tmp_path / "results" / "line" / "summary.json").is_file()
    assert (tmp_path / "results" / "line" / "run.mcap").stat().st_size > 100_000
    assert list((tmp_path / "results" / "line" / "figures").glob("*.pdf"))
    assert (tmp_path / "results" / "heading").is_dir()


def test_the_analysis_prints_what_the_readme_says(capsys: pytest.CaptureFixture) -> None:
    """The Theorem II.3 block: each command prints the values its comment quotes."""
    block = next(b for b in _blocks(README) if "analyze heading" in b and "e* =" in b)
    lines = [ln for ln in block.splitlines() if ln.strip()]
    assert len(lines) == 2
    for line in lines:
        command, said = line.split("  # ", 1)
        argv, _ = _argv(command.strip())
        assert main(argv) == 0
        out = " ".join(capsys.readouterr().out.split())
        for part in re.split(r",\s(?=[A-Za-z\"])", said.strip()):  # "e* = ..., Vdot <= 0 on [a, b)": two parts
            assert part in out, (part, out)
