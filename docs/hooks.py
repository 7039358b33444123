"""MkDocs hooks: the pages generated from the code at build time, and sections of README.md included in pages.

* ``scenarios.md``: the scenario reference, from the schema's dataclasses (`formation_mpc.scenario.reference`);
* ``cli.md``: every subcommand's ``--help``, from the argument parser (`formation_mpc.cli.build_parser`);
* ``api-reference.md``: mkdocstrings over every public name of ``formation_mpc`` (its ``_EXPORTS``);
* `UnitBrackets` (a griffe extension): units in docstrings, as in ``[x, y] [m]``, stay text instead of being
  read as Markdown reference links;
* a line ``<!-- README: Heading -->`` in a page is replaced by that section of README.md (up to the next
  heading of the same or a higher level), so the README's text lives in one place.
"""

from __future__ import annotations

import argparse
import os
import re
from pathlib import Path
from typing import Any

from griffe import Extension, Object
from mkdocs.structure.files import File, Files

ROOT = Path(__file__).resolve().parents[1]
HELP_WIDTH = 100


def scenario_page() -> str:
    from formation_mpc.scenario.reference import markdown

    return markdown()


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _listed(parser: argparse.ArgumentParser) -> set[str]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return {a.dest for a in action._choices_actions}
    return set()


def cli_page() -> str:
    from formation_mpc.cli import build_parser

    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(HELP_WIDTH)
    try:
        parser = build_parser()
        lines = [
            "# Command line",
            "",
            "`formation-mpc COMMAND [options]`; each section below is the command's `--help`, generated from the",
            "argument parser. Every command that loads a scenario takes `--set KEY=VALUE` (keys: "
            "[scenario reference](scenarios.md)). Exit codes: 0 done, 1 a run or I/O failure (one line), 2 a usage "
            "error or a bad scenario (one line naming the field).",
            "",
            "```text",
            parser.format_help().rstrip(),
            "```",
            "",
        ]
        listed = _listed(parser)
        subs = _subcommands(parser)
        internal = [n for n in subs if n not in listed]
        for name in [n for n in subs if n in listed]:
            lines += _command(f"formation-mpc {name}", subs[name], "##")
        if internal:
            lines += ["## Internal commands", "",
                      "Not listed by `formation-mpc --help`: `launch` starts these itself; run them by hand to put "
                      "robots on separate computers ([runtime](runtime.md)).", ""]  # fmt: skip
        for name in internal:
            lines += _command(f"formation-mpc {name}", subs[name], "###")
        return "\n".join(lines)
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def _command(title: str, parser: argparse.ArgumentParser, level: str) -> list[str]:
    out = [f"{level} `{title}`", "", "```text", parser.format_help().rstrip(), "```", ""]
    for name, sub in _subcommands(parser).items():
        out += _command(f"{title} {name}", sub, level + "#")
    return out


def api_page() -> str:
    import formation_mpc

    lines = [
        "# Python API",
        "",
        "Every name below is importable from the package root (`from formation_mpc import simulate`); each is",
        "loaded on first use. [Python usage](api.md) shows them working together.",
        "",
    ]
    for name, module in formation_mpc._EXPORTS.items():
        lines += [f"::: {module}.{name}", ""]
    for title, text, names in MORE_API:
        lines += [f"## {title}", "", text, ""]
        for name in names:
            lines += [f"::: {name}", "    options:", "      heading_level: 3", ""]
    return "\n".join(lines)


#: modules outside the package root that the examples use: (heading, why not at the root, names)
MORE_API = [
    ("Parameter studies", "In `formation_mpc.sweep` (they start processes).", ["formation_mpc.sweep.run_sweep"]),
    ("One process per robot", "In `formation_mpc.runtime.launch` (the Zenoh transport needs the `runtime` extra).",
     ["formation_mpc.runtime.launch.launch_zenoh", "formation_mpc.runtime.launch.run_inproc"]),
    ("Robotarium", "In `formation_mpc.robotarium` and its test double `formation_mpc.robotarium_fake`.",
     ["formation_mpc.robotarium.run_on_robotarium", "formation_mpc.robotarium.initial_conditions",
      "formation_mpc.robotarium_fake.FakeRobotarium"]),
]  # fmt: skip


GENERATED = {"scenarios.md": scenario_page, "cli.md": cli_page, "api-reference.md": api_page}


def on_files(files: Files, config: Any) -> Files:
    for name, make in GENERATED.items():
        files.append(File.generated(config, name, content=make()))
    return files


_INCLUDE = re.compile(r"^<!-- README: (.+?) -->$", re.M)


def readme_section(heading: str) -> str:
    """The section of README.md under the heading whose text is `heading` (without the heading line)."""
    text = (ROOT / "README.md").read_text()
    match = re.search(rf"^(#+) {re.escape(heading)}[^\n]*\n", text, flags=re.M)
    if match is None:
        raise ValueError(f"README.md has no heading {heading!r} (a docs page includes it)")
    level = len(match.group(1))
    rest = text[match.end() :]
    end = re.search(rf"^#{{1,{level}}} ", rest, flags=re.M)
    return rest[: end.start() if end else len(rest)].strip() + "\n"


def on_page_markdown(markdown: str, page: Any, config: Any, files: Files) -> str:
    return _INCLUDE.sub(lambda m: readme_section(m.group(1)), markdown)


_CODE = re.compile(r"(`+)(?:.+?)\1", re.S)
_REFERENCE = re.compile(r"\](\s?)\[")


def _fence_doctests(text: str) -> str:
    """Doctest examples (``>>>`` lines and their output, up to a blank line) as fenced ``pycon`` blocks, which
    Markdown would otherwise read as nested quotes."""
    out: list[str] = []
    lines = text.split("\n")
    k = 0
    while k < len(lines):
        line = lines[k]
        if line.lstrip().startswith(">>>"):
            indent = line[: len(line) - len(line.lstrip())]
            block = []
            while k < len(lines) and lines[k].strip():
                block.append(lines[k][len(indent) :] if lines[k].startswith(indent) else lines[k].strip())
                k += 1
            out += [f"{indent}```pycon", *(indent + b for b in block), f"{indent}```"]
        else:
            out.append(line)
            k += 1
    return "\n".join(out)


class UnitBrackets(Extension):
    """Makes the docstrings' plain text read as it is meant: doctest examples become code blocks, and ``] [``
    outside code is escaped (the code writes units as ``[m]`` after a vector ``[x, y]``, which Markdown would
    take for a reference link to a target named ``m``)."""

    def on_object(self, *, obj: Object, **kwargs: Any) -> None:
        if obj.docstring is None:
            return
        text = _fence_doctests(obj.docstring.value)
        parts, last = [], 0
        for m in _CODE.finditer(text):
            parts += [_REFERENCE.sub(r"]\1\\[", text[last : m.start()]), m.group(0)]
            last = m.end()
        parts.append(_REFERENCE.sub(r"]\1\\[", text[last:]))
        obj.docstring.value = "".join(parts)
