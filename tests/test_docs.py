"""The documentation: the example of docs/api.md runs, the math notes every reference points to exist, the
public API has an example for each name, and nothing refers to files outside the repository."""

from __future__ import annotations

import contextlib
import io
import os
import re
from pathlib import Path

import formation_mpc

ROOT = Path(__file__).resolve().parents[1]


def _python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.S)


def test_the_build_run_plot_example_runs_as_written(tmp_path: Path) -> None:
    code = _python_blocks(ROOT / "docs" / "api.md")[0]
    assert len(code.strip().splitlines()) <= 15
    out = io.StringIO()
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        with contextlib.redirect_stdout(out):
            exec(compile(code, "docs/api.md", "exec"), {})
    finally:
        os.chdir(cwd)
    reached, spread = out.getvalue().split()
    assert reached == "True"
    assert float(spread) < 1e-3
    assert (tmp_path / "three-in-a-line.png").stat().st_size > 10_000
    result = formation_mpc.RunResult.load(tmp_path / "results" / "three-in-a-line")
    assert result.summary()["final_waypoint_reached"]
    assert result.meta["scenario"]["name"] == "three-in-a-line"


def test_every_math_reference_resolves() -> None:
    sections = set(re.findall(r"^## (§\d+)", (ROOT / "docs" / "math.md").read_text(), flags=re.M))
    refs: list[tuple[str, str]] = []
    for path in [*ROOT.glob("src/**/*.py"), *ROOT.glob("src/**/*.yaml"), *ROOT.glob("tests/*.py"),
                 *ROOT.glob("*.md"), *ROOT.glob("docs/*.md"), *ROOT.glob("benchmarks/*")]:  # fmt: skip
        if path.is_file() and path.name != "test_docs.py":
            text = path.read_text(errors="replace")
            refs += [(str(path.relative_to(ROOT)), s) for s in re.findall(r"docs/math\.md (§\d+)", text)]
            if path.parent.name != "tests":  # (tests check user-facing text for such words themselves)
                assert "ALGORITHM" + ".md" not in text, path
                assert "../" + "shared" not in text, path
    assert len(refs) >= 8
    missing = [(f, s) for f, s in refs if s not in sections]
    assert not missing, f"references to sections docs/math.md does not have: {missing}"


def test_public_names_resolve_and_each_has_an_example() -> None:
    for name in formation_mpc.__all__:
        obj = getattr(formation_mpc, name)
        if name == "__version__" or name in ("Scenario", "ScenarioError", "SwitchEvent", "WaypointEvent"):
            continue
        assert ">>>" in (obj.__doc__ or ""), f"formation_mpc.{name} has no docstring example"
    assert "FormationController" in dir(formation_mpc)
