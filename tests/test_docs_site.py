"""The documentation site builds with `mkdocs build --strict` (no broken link, anchor or reference), its generated
pages cover the schema, the command line and the public API, and the scenario JSON Schema is current, accepts
the built-ins and rejects what the loader rejects."""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import re
import subprocess
import sys
import typing
from pathlib import Path

import jsonschema
import pytest
import yaml

import formation_mpc
from formation_mpc.cli import build_parser, main
from formation_mpc.scenario import ScenarioError, builtin_names, builtin_text, load_scenario, scenario_from_dict
from formation_mpc.scenario import schema as schema_module
from formation_mpc.scenario.reference import SECTIONS, describe, json_schema, json_schema_text

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "PYTHONPATH": str(ROOT / "src")}
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "WARNING" not in proc.stderr, proc.stderr[-3000:]
    return out


def _text(page: Path) -> str:
    return re.sub(r"<[^>]+>", "", page.read_text())


def test_the_site_builds_strict_with_every_page(site: Path) -> None:
    for page in ["getting-started", "paper-to-code", "math", "api", "examples", "runtime", "security", "scenarios",
                 "cli", "api-reference"]:  # fmt: skip
        assert (site / page / "index.html").stat().st_size > 5_000, page
    assert json.loads((site / "scenario.schema.json").read_text()) == json_schema()
    # the README sections the pages include are there, not the placeholder
    paper = _text(site / "paper-to-code" / "index.html")
    assert "Obstacle field" in paper
    assert "[−π/2, π)" in paper
    assert "README:" not in paper
    assert "rmw_zenoh_cpp" in _text(site / "runtime" / "index.html")


def test_the_site_fetches_nothing_at_run_time(site: Path) -> None:
    """No web fonts and no scripts or stylesheets from elsewhere: the pages work offline."""
    for page in site.rglob("*.html"):
        html = page.read_text()
        assert "fonts.googleapis" not in html, page
        assert not re.search(r"<(script|link)[^>]+(src|href)=\"https?://", html), page


def test_the_scenario_page_lists_every_field_with_its_default(site: Path) -> None:
    text = _text(site / "scenarios" / "index.html")
    for path, cls in SECTIONS:
        for f in dataclasses.fields(cls):
            key = f"{path}.{f.name}" if path else f.name
            assert key in text, key
    assert "max simulated time [s]" in text  # a field's #: comment
    assert "60.0" in text  # its default


def test_the_cli_page_has_every_command_and_option(site: Path) -> None:
    text = _text(site / "cli" / "index.html")
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, type(parser._subparsers._group_actions[0])))  # type: ignore[union-attr]
    for name, p in sub.choices.items():
        assert f"formation-mpc {name}" in text, name
        for action in p._actions:
            for flag in action.option_strings:
                assert flag in text, (name, flag)


def test_the_api_page_documents_every_public_name(site: Path) -> None:
    html = (site / "api-reference" / "index.html").read_text()
    for name in formation_mpc.__all__:
        if name != "__version__":
            assert f'id="{formation_mpc._EXPORTS[name]}.{name}"' in html, name
    for name in ["sweep.run_sweep", "runtime.launch.launch_zenoh", "robotarium.run_on_robotarium"]:
        assert f'id="formation_mpc.{name}"' in html, name
    # doctest examples are code blocks (not nested quotes); units after vectors, "[x, y, r] [m]", stay text
    assert "<blockquote>" not in html
    assert '<span class="gp">&gt;&gt;&gt; </span>' in html
    assert "[x, y, r] [m]" in _text(site / "api-reference" / "index.html")


def test_every_schema_field_is_documented_and_every_section_listed() -> None:
    def sections(cls: type) -> set[type]:
        found = {cls}
        for hint in typing.get_type_hints(cls, vars(schema_module)).values():
            for arg in [hint, *typing.get_args(hint), *(a for h in typing.get_args(hint) for a in typing.get_args(h))]:
                if dataclasses.is_dataclass(arg) and arg not in found:
                    found |= sections(arg)  # type: ignore[arg-type]
        return found

    assert sections(schema_module.Scenario) == {cls for _, cls in SECTIONS}
    missing = [(p, f.name) for p, cls in SECTIONS for f in dataclasses.fields(cls) if not describe(cls, f.name)]
    assert not missing


def test_the_schema_file_is_current_and_printed_by_the_cli(capsys: pytest.CaptureFixture[str]) -> None:
    assert (ROOT / "docs" / "scenario.schema.json").read_text() == json_schema_text()
    assert main(["scenarios", "--json-schema"]) == 0
    assert capsys.readouterr().out == json_schema_text()


@pytest.fixture(scope="module")
def validator() -> jsonschema.Draft202012Validator:
    jsonschema.Draft202012Validator.check_schema(json_schema())
    return jsonschema.Draft202012Validator(json_schema())


@pytest.mark.parametrize("name", builtin_names())
def test_the_builtins_validate(validator: jsonschema.Draft202012Validator, name: str) -> None:
    assert list(validator.iter_errors(yaml.safe_load(builtin_text(name)))) == []
    assert list(validator.iter_errors(load_scenario(name).to_dict())) == []


def test_the_docs_yaml_examples_validate_and_load(validator: jsonschema.Draft202012Validator) -> None:
    blocks = re.findall(r"```yaml\n(.*?)```", (ROOT / "docs" / "getting-started.md").read_text(), flags=re.S)
    docs = [yaml.safe_load(b) for b in blocks if "waypoints" in b]
    assert docs
    for doc in docs:
        assert list(validator.iter_errors(doc)) == []
        assert scenario_from_dict(doc).n_agents == doc["formation"]["count"]


@pytest.mark.parametrize(
    ("change", "word"),
    [
        (lambda d: d["world"].update(durration=3), "durration"),  # unknown key
        (lambda d: d["optimizer"].update(method="newton"), "newton"),  # a word not allowed
        (lambda d: d["formation"].update(shape="star"), "star"),
        (lambda d: d["obstacles"][0].update(center=[1.0, 2.0, 3.0]), "3.0"),  # a point with 3 coordinates
        (lambda d: d["optimizer"].update(rounds=2.5), "2.5"),  # not an integer
        (lambda d: d["mpc"].update(free=["Psi", "speed"]), "speed"),
        (lambda d: d.pop("waypoints"), "waypoints"),  # required
    ],
)
def test_the_schema_rejects_what_the_loader_rejects(validator: jsonschema.Draft202012Validator, change: typing.Any,
                                                    word: str) -> None:  # fmt: skip
    doc = copy.deepcopy(yaml.safe_load(builtin_text("paper-line")))
    change(doc)
    errors = list(validator.iter_errors(doc))
    assert errors
    assert any(word in str(e.message) or word in str(list(e.path)) for e in errors), [e.message for e in errors]
    with pytest.raises(ScenarioError):
        scenario_from_dict(doc)
