"""The scenario schema described from its dataclasses: a JSON Schema (editor completion and validation of YAML
files) and a Markdown reference (the docs site's scenario page), both read from `schema.py`.

Each field's text is its ``#:`` comment in `schema.py` (on the field's line or on the lines just above it), each
section's its class docstring, each default the dataclass default; nothing here repeats them.

    from formation_mpc.scenario.reference import json_schema, markdown
    json_schema()["properties"]["world"]["properties"]["duration"]["default"]  # 60.0
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import json
import math
import tokenize
import types
import typing
from functools import cache
from typing import Any

from formation_mpc.consensus import STEP_RULES
from formation_mpc.mpc import AGREEMENT_METHODS, OPTIMIZER_METHODS
from formation_mpc.scenario import schema

#: fields whose values are one of a fixed set of words: (section class, field) → the words
CHOICES: dict[tuple[type, str], tuple[str, ...]] = {
    (schema.Formation, "shape"): schema.SHAPE_NAMES,
    (schema.Optimizer, "method"): tuple(OPTIMIZER_METHODS),
    (schema.Optimizer, "step_rule"): tuple(STEP_RULES),
    (schema.Optimizer, "agreement"): tuple(AGREEMENT_METHODS),
    (schema.GraphSettings, "kind"): schema.GRAPH_KINDS,
    (schema.GraphSettings, "drop_model"): schema.DROP_MODELS,
    (schema.MPC, "free"): schema.THETA_NAMES,  # the items of the list
    (schema.FaultEvent, "action"): schema.FAULT_ACTIONS,
}
#: the top-level fields that carry no ``#:`` comment in the schema
_TOP_LEVEL_TEXT = {
    "schema_version": f"the schema the file is written for; must be {schema.SCHEMA_VERSION}",
    "name": "the scenario's name (default: the file's stem); names the default output folder",
    "description": "one line shown by `formation-mpc scenarios`",
}


def _walk_sections(cls: type, path: str) -> list[tuple[str, type]]:
    out = [(path, cls)]
    for name, hint in typing.get_type_hints(cls, vars(schema)).items():
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if origin in (typing.Union, types.UnionType):  # an optional section: `X | None`
            hint = next((a for a in args if dataclasses.is_dataclass(a)), hint)
        if dataclasses.is_dataclass(hint):
            out += _walk_sections(hint, f"{path}.{name}" if path else name)  # type: ignore[arg-type]
        elif origin is tuple and len(args) == 2 and args[1] is Ellipsis and dataclasses.is_dataclass(args[0]):
            out += _walk_sections(args[0], f"{path}.{name}[i]" if path else f"{name}[i]")  # type: ignore[arg-type]
    return out


#: every section of a scenario by its dotted path ("" the top level, "obstacles[i]" an entry of a list), in the
#: order of the fields
SECTIONS: tuple[tuple[str, type], ...] = tuple(_walk_sections(schema.Scenario, ""))


@cache
def field_comments() -> dict[tuple[str, str], str]:
    """{(class name, field name): the field's ``#:`` comment text} for every documented field of `schema.py`."""
    source = inspect.getsource(schema)
    comments: dict[int, str] = {}
    code_lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT and tok.string.startswith("#:"):
            comments[tok.start[0]] = tok.string[2:].strip()
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.COMMENT, tokenize.INDENT, tokenize.DEDENT):
            code_lines.add(tok.start[0])
    out: dict[tuple[str, str], str] = {}
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.ClassDef):
            continue
        for item in node.body:
            if not (isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name)):
                continue
            above: list[str] = []
            line = item.lineno - 1
            while line in comments and line not in code_lines:
                above.insert(0, comments[line])
                line -= 1
            trailing = [comments[n] for n in range(item.lineno, (item.end_lineno or item.lineno) + 1) if n in comments]
            text = " ".join([*above, *trailing]).strip()
            if text:
                out[(node.name, item.target.id)] = text
    return out


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, vars(schema))


def describe(cls: type, name: str) -> str:
    """The text of field `name` of section `cls`: its comment, else its section's docstring (nested sections)."""
    text = field_comments().get((cls.__name__, name))
    if text:
        return text
    if cls is schema.Scenario and name in _TOP_LEVEL_TEXT:
        return _TOP_LEVEL_TEXT[name]
    hint = _hints(cls)[name]
    nested = next((a for a in _flatten(hint) if dataclasses.is_dataclass(a)), None)
    if nested is not None:
        return (inspect.getdoc(nested) or "").split("\n\n")[0].replace("\n", " ")
    return ""


def _flatten(hint: Any) -> list[Any]:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return [a for h in typing.get_args(hint) for a in _flatten(h)]
    if typing.get_origin(hint) is tuple:
        return [a for h in typing.get_args(hint) if h is not Ellipsis for a in _flatten(h)]
    return [hint]


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING:
        value = f.default_factory()
    else:
        return dataclasses.MISSING
    return _plain(value)


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


# --------------------------------------------------------------------------------------------- JSON Schema


def _type_schema(hint: Any, choices: tuple[str, ...] | None = None) -> dict[str, Any]:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        options = [_type_schema(a, choices) for a in args]
        return {"anyOf": options}
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return {"type": "array", "items": _type_schema(args[0], choices)}
        return {"type": "array", "prefixItems": [_type_schema(a) for a in args], "items": False,
                "minItems": len(args)}  # fmt: skip
    if dataclasses.is_dataclass(hint):
        return _object_schema(hint)  # type: ignore[arg-type]
    simple = {float: "number", int: "integer", bool: "boolean", str: "string", type(None): "null"}
    if hint in simple:
        out: dict[str, Any] = {"type": simple[hint]}
        if hint is str and choices:
            out["enum"] = list(choices)
        return out
    raise TypeError(f"no JSON Schema for the annotation {hint!r}")


def _or_null(prop: dict[str, Any]) -> dict[str, Any]:
    """A field with a default also takes null (which means the default, as `parse_scenario` reads it)."""
    if "anyOf" in prop:
        if {"type": "null"} not in prop["anyOf"]:
            prop["anyOf"].append({"type": "null"})
    elif isinstance(prop.get("type"), str) and "enum" not in prop:
        prop["type"] = [prop["type"], "null"]
    else:
        prop = {"anyOf": [prop, {"type": "null"}]}
    return prop


def _object_schema(cls: type) -> dict[str, Any]:
    props: dict[str, Any] = {}
    required: list[str] = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        prop = _type_schema(hints[f.name], CHOICES.get((cls, f.name)))
        if cls is schema.Scenario and f.name == "schema_version":
            prop = {"const": schema.SCHEMA_VERSION}
        if cls is schema.Agents and f.name == "initial":  # the one word it takes
            prop["anyOf"][0] = {"const": "formation"}
        default = _default(f)
        if default is dataclasses.MISSING:
            required.append(f.name)
        else:
            prop = _or_null(prop)
            if not isinstance(default, float) or math.isfinite(default):
                prop["default"] = default
        text = describe(cls, f.name)
        if text:
            prop["description"] = text
        props[f.name] = prop
    out: dict[str, Any] = {"type": "object", "properties": props, "additionalProperties": False}
    doc = (inspect.getdoc(cls) or "").replace("\n", " ")
    if doc:
        out["description"] = doc
    if required:
        out["required"] = required
    return out


def json_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a scenario file: every section, field, type, default and allowed word.

    Unknown keys are errors, as `parse_scenario` makes them; rules that tie fields together (counts, steps that
    divide, obstacles apart) are checked by `parse_scenario` only.

    >>> json_schema()["properties"]["optimizer"]["properties"]["method"]["enum"]
    ['pi', 'centralized']
    """
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"formation-mpc scenario (schema_version {schema.SCHEMA_VERSION})",
        **_object_schema(schema.Scenario),
    }


def json_schema_text() -> str:
    """`json_schema()` as the text of `scenario.schema.json` (sorted keys as written, 2-space indent)."""
    return json.dumps(json_schema(), indent=2, ensure_ascii=False) + "\n"


# --------------------------------------------------------------------------------------------- Markdown


def _type_text(hint: Any, choices: tuple[str, ...] | None = None) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_text(a, choices) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"list of {_type_text(args[0], choices)}"
        return "[" + ", ".join(_type_text(a) for a in args) + "]"
    if dataclasses.is_dataclass(hint):
        path = next(p for p, c in SECTIONS if c is hint)
        return f"[section](#{_anchor(path)})"
    if hint is str and choices:
        return " \\| ".join(f"`{c}`" for c in choices)
    return {float: "number", int: "integer", bool: "boolean", str: "string", type(None): "null"}[hint]


def _value_text(value: Any) -> str:
    if value is dataclasses.MISSING:
        return "required"
    if isinstance(value, dict):
        return "see the section"
    return "`" + json.dumps(value, ensure_ascii=False) + "`"


def _anchor(path: str) -> str:
    return path.replace(".", "").replace("[", "").replace("]", "") or "top-level"


def markdown() -> str:
    """The scenario reference as Markdown: one table per section (key, type, default, meaning)."""
    lines = [
        "# Scenario reference",
        "",
        "A scenario is a YAML file (or a mapping given to `scenario_from_dict`). Every key below is optional except",
        "`waypoints.points`; a key left out (or `null`) takes the default shown, which is the value the built-in",
        "paper scenarios use. Numbers are SI: m, s, rad, m/s, rad/s. An unknown key or a bad value is one error",
        "line naming the key. Any key can be changed on the command line with `--set KEY=VALUE`",
        "(e.g. `--set mpc.weights.goal=1`, `--set obstacles[0].radius=0.4`).",
        "",
        "For completion and checking in an editor, point it at the JSON Schema",
        "[`scenario.schema.json`](scenario.schema.json) (also printed by `formation-mpc scenarios --json-schema`);",
        "with the YAML language server, put this first line in the file:",
        "",
        "```yaml",
        "# yaml-language-server: $schema=scenario.schema.json",
        "```",
        "",
        "This page is generated from the schema's source (`formation_mpc/scenario/schema.py`).",
        "",
    ]
    for path, cls in SECTIONS:
        title = "Top level" if not path else f"`{path}`"
        lines += [f"## {title} {{#{_anchor(path)}}}", "", (inspect.getdoc(cls) or "").replace("\n", " "), ""]
        lines += ["| key | type | default | meaning |", "|---|---|---|---|"]
        hints = _hints(cls)
        for f in dataclasses.fields(cls):
            key = f"{path}.{f.name}" if path else f.name
            text = describe(cls, f.name).replace("|", "\\|")
            type_text = _type_text(hints[f.name], CHOICES.get((cls, f.name)))
            lines.append(f"| `{key}` | {type_text} | {_value_text(_default(f))} | {text} |")
        lines.append("")
    return "\n".join(lines)
