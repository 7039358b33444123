"""Reading scenarios: built-in names or YAML files, `--set a.b=value` overrides, one-line errors.

`load_scenario("paper-line", ["mpc.weights.goal=1"])` reads the built-in (or a .yaml/.yml path), applies the
overrides to the raw mapping, validates it and returns a frozen `Scenario`. Every failure is a
`ScenarioError` whose message is one line: the file (or the override) it came from, the field, the value and
what is allowed.
"""

from __future__ import annotations

import copy
import difflib
import math
import os
import re
from collections.abc import Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from formation_mpc.errors import LimitError, UsageError
from formation_mpc.inputs import check_yaml_limits, read_user_file, safe_loader_class
from formation_mpc.scenario.schema import Scenario, ScenarioError, parse_scenario, show

_SUFFIXES = (".yaml", ".yml")


def _construct_mapping(loader: Any, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(None, None, f"duplicate key {show(key)}", key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


def _customized(base: type) -> type:
    """A loader class derived from the safe loader `base` with YAML 1.2 floats (`1e-3` is a number, not a string)
    and duplicate keys as errors."""
    cls = type(f"_Scenario{base.__name__}", (base,), {})
    # YAML 1.1 (PyYAML) needs a dot in a float, so `1e-3` would load as a string; accept exponent-only forms too.
    cls.add_implicit_resolver(  # type: ignore[attr-defined]
        "tag:yaml.org,2002:float",
        re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
        list("-+0123456789"),
    )
    cls.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)  # type: ignore[attr-defined]
    return cls


#: The loader of scenario documents (libyaml's parser where available: 5x faster) ...
_Loader = _customized(safe_loader_class())
#: ... and PyYAML's own, whose syntax errors say more (e.g. "found character '\t'"): used to explain a failure.
_PyLoader = _customized(yaml.SafeLoader)


def _load(text: str, loader: type) -> Any:
    return yaml.load(text, Loader=loader)  # both loaders derive from a safe loader


def parse_yaml(text: str, source: str = "<string>") -> Any:
    """The YAML document in `text`; ScenarioError "source:line:col: invalid YAML: ..." if it does not parse, or
    beyond the limits of `formation_mpc.inputs` (depth, values, aliases)."""
    try:
        check_yaml_limits(text, source)
    except UsageError as err:
        raise ScenarioError(str(err)) from None
    try:
        try:
            return _load(text, _Loader)
        except yaml.MarkedYAMLError:
            if _PyLoader is _Loader:
                raise
            return _load(text, _PyLoader)  # within the limits: bounded; raises with the clearer message
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        where = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark is not None else source
        problem = err.problem or err.context or "not valid YAML"
        raise ScenarioError(f"{where}: invalid YAML: {problem}") from None
    except yaml.YAMLError as err:
        raise ScenarioError(f"{source}: invalid YAML: {show(str(err))}") from None
    except (ValueError, OverflowError) as err:  # e.g. an integer of more digits than Python converts
        raise ScenarioError(f"{source}: invalid YAML value: {show(str(err))}") from None
    except RecursionError:  # not expected within the depth limit; kept one line all the same
        raise ScenarioError(f"{source}: nested too deeply") from None


# --------------------------------------------------------------------------------------------- built-ins


def _builtin_dir() -> Any:
    return resources.files("formation_mpc.scenario") / "builtin"


def builtin_names() -> list[str]:
    """Names of the built-in scenarios (their file stems), sorted.

    >>> "paper-line" in builtin_names()
    True
    """
    return sorted(p.name[: -len(".yaml")] for p in _builtin_dir().iterdir() if p.name.endswith(".yaml"))


def builtin_text(name: str) -> str:
    """The YAML text of built-in scenario `name`; ScenarioError listing the built-ins if there is none."""
    names = builtin_names()
    if name not in names:
        near = difflib.get_close_matches(name, names, n=1)
        hint = f"did you mean '{near[0]}'? " if near else ""
        raise ScenarioError(f"unknown scenario {name!r}; {hint}built-ins: {', '.join(names)} (or give a .yaml file)")
    return (_builtin_dir() / f"{name}.yaml").read_text(encoding="utf-8")


# --------------------------------------------------------------------------------------------- overrides

_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


def _parse_path(path: str, text: str) -> list[str | int]:
    steps: list[str | int] = []
    for part in path.split("."):
        m = _STEP.fullmatch(part)
        if m is None:
            raise ScenarioError(
                f"bad override {show(text, 60)}: {show(path, 40)} is not a field path like mpc.weights.goal or "
                "obstacles[0].radius"
            )
        steps.append(m.group(1))
        steps.extend(int(i) for i in re.findall(r"\[(\d+)\]", m.group(2)))
    return steps


def _label(steps: list[str | int]) -> str:
    out = ""
    for s in steps:
        out += f"[{s}]" if isinstance(s, int) else (f".{s}" if out else s)
    return out


def split_override(text: str) -> tuple[str, Any]:
    """("a.b[0].c", value) from "a.b[0].c=value", the value parsed as YAML; ScenarioError on bad syntax."""
    path, eq, value = text.partition("=")
    path = path.strip()
    if not eq or not path:
        raise ScenarioError(f"bad override {show(text, 60)}: expected KEY=VALUE, e.g. mpc.horizon=4.0 or obstacles=[]")
    _parse_path(path, text)
    try:
        parsed = parse_yaml(value, "value")
    except ScenarioError as err:
        raise ScenarioError(f"bad override {show(text, 60)}: the value is not a YAML value ({err})", path) from None
    return path, parsed


def _child(node: Any, step: str | int, next_step: str | int) -> Any:
    """node[step], created as an empty list or mapping (by the kind of `next_step`) when missing or null."""
    container: Any = node  # a list (int step) or a dict (str step), checked by the caller
    value = container[step] if isinstance(step, int) else container.get(step)
    if value is None:
        value = [] if isinstance(next_step, int) else {}
        container[step] = value
    return value


def apply_overrides(raw: Mapping[str, Any] | None, overrides: Iterable[str]) -> dict[str, Any]:
    """A copy of the scenario mapping `raw` with each "a.b=value" override applied, in order.

    Paths are dotted keys with optional list indices (`obstacles[2].radius`; index len(list) appends); missing
    or null mappings on the way are created. Values are YAML (`1`, `1e-3`, `[]`, `[[1, 2]]`, `{center: [0, 0],
    radius: 1}`). Unknown keys are not rejected here: validation reports them with a suggestion.
    """
    out: dict[str, Any] = copy.deepcopy(dict(raw or {}))
    for text in overrides:
        path, value = split_override(text)
        steps = _parse_path(path, text)
        node: Any = out
        for k, step in enumerate(steps):
            here, parent = _label(steps[: k + 1]), _label(steps[:k])
            if isinstance(step, int):
                if not isinstance(node, list):
                    raise ScenarioError(f"cannot set {path!r}: {parent} is {show(node, 40)}, not a list", here)
                if step > len(node):
                    raise ScenarioError(
                        f"cannot set {path!r}: {parent} has {len(node)} entries (indices 0..{len(node) - 1}, "
                        f"or {len(node)} to append)",
                        here,
                    )
                if step == len(node):
                    node.append(None)
            elif not isinstance(node, dict):
                kind = f"a list; use an index like {parent}[0].{step}" if isinstance(node, list) else "not a mapping"
                raise ScenarioError(f"cannot set {path!r}: {parent} is {show(node, 40)}, {kind}", here)
            if k == len(steps) - 1:
                node[step] = value
            else:
                node = _child(node, step, steps[k + 1])
    return out


def _paths_touch(error_path: str, override_path: str) -> bool:
    """Whether an error at `error_path` concerns a value written by an override of `override_path`."""
    for a, b in ((error_path, override_path), (override_path, error_path)):
        if a == b or a.startswith((b + ".", b + "[")):
            return True
    return False


# ---------------------------------------------------------------------------------------------- loading


def read_raw(name_or_path: str) -> tuple[dict[str, Any], str, Path | None]:
    """(mapping, source label, folder) of a built-in name or a YAML file; ScenarioError if unreadable."""
    path = Path(name_or_path).expanduser()
    exists = os.path.lexists(path)
    is_file_like = path.suffix.lower() in _SUFFIXES or (exists and not path.is_dir())
    folder: Path | None
    if path.is_dir():
        raise ScenarioError(f"scenario path {str(path)!r} is a folder; give a .yaml file or a built-in name")
    if name_or_path in builtin_names() or not is_file_like:
        text, source, folder = builtin_text(name_or_path), f"{name_or_path}.yaml", None
    else:
        try:
            text = read_user_file(path, "scenario file")
        except UsageError as err:
            raise ScenarioError(str(err)) from None
        source, folder = str(path), path.parent
    raw = parse_yaml(text, source)
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ScenarioError(
            f"{source}: the document must be a mapping of sections (world, agents, ...), got {show(raw)}"
        )
    return raw, source, folder


def load_scenario(name_or_path: str, overrides: Iterable[str] = ()) -> Scenario:
    """The validated Scenario of a built-in name or a .yaml/.yml file, with "a.b=value" overrides applied.

    Raises ScenarioError (a ValueError) with a one-line message on any problem.

    >>> load_scenario("paper-line", ["world.duration=10", "graph.range=1.5"]).graph.range
    1.5
    """
    overrides = list(overrides)
    raw, source, folder = read_raw(name_or_path)
    raw = apply_overrides(raw, overrides)
    try:
        return parse_scenario(raw, name=Path(source).stem, base_dir=folder)
    except ScenarioError as err:
        if err.path is not None:
            for text in reversed(overrides):
                if _paths_touch(err.path, split_override(text)[0]):
                    raise ScenarioError(f"{err} (from --set {show(text, 60)[1:-1]})", err.path) from None
        raise ScenarioError(f"{source}: {err}", err.path) from None


def scenario_from_dict(raw: Mapping[str, Any], overrides: Iterable[str] = ()) -> Scenario:
    """The validated Scenario of a mapping (e.g. `Scenario.to_dict()` read back from a run's JSON sidecar).

    Unset fields take their documented defaults; only the waypoints are required:

    >>> raw = {"formation": {"count": 3}, "agents": {"count": 3}, "waypoints": {"points": [[4, 0]]}}
    >>> scenario_from_dict(raw).n_agents
    3
    """
    return parse_scenario(apply_overrides(raw, overrides))


def with_overrides(scenario: Scenario, overrides: Iterable[str]) -> Scenario:
    """A copy of `scenario` with "a.b=value" overrides applied and validated again."""
    return parse_scenario(apply_overrides(scenario.to_dict(), overrides))


# ---------------------------------------------------------------------------------------------- run plans

#: Largest log a run may keep in memory and write (run.npz before compression) [bytes]: 2 GiB.
MAX_LOG_BYTES = 2 << 30


def log_bytes(scenario: Scenario, log_every: int | None = None) -> int:
    """Bytes of the arrays a run of `scenario` logs (poses, inputs, desired points per logged step; θ and the
    leader estimate per cycle), logging every `log_every`-th plant step (default world.log_every)."""
    every = log_every or scenario.world.log_every
    n = scenario.n_agents
    steps = math.ceil(scenario.world.duration / scenario.world.plant_dt - 1e-9)
    rows = steps // every + 2
    cycles = math.ceil(scenario.world.duration / scenario.mpc.delta_execute - 1e-9)
    return 8 * (rows * (7 * n + 3) + cycles * (7 * n + 12))


def check_run_plan(scenario: Scenario, log_every: int | None = None) -> None:
    """Refuses (a one-line UsageError) before it starts a run whose results cannot be produced: one agent (the
    formation measure needs two), a malformed graph.file edge list, or logs beyond MAX_LOG_BYTES (LimitError; the
    message names the log_every that fits)."""
    if scenario.n_agents < 2:
        raise ScenarioError(
            "formation.count = 1: a run needs at least 2 agents (the formation error compares the team's shape "
            "with the formation's); a single robot can run as `formation-mpc node`",
            "formation.count",
        )
    if scenario.graph.kind == "file" and scenario.graph.file is not None:
        from formation_mpc.graph import load_edge_list

        load_edge_list(scenario.graph.file, scenario.n_agents)  # a bad edge list is found before the run
    size = log_bytes(scenario, log_every)
    if size > MAX_LOG_BYTES:
        every = log_every or scenario.world.log_every
        fit = every * math.ceil(size / MAX_LOG_BYTES)
        raise LimitError(
            f"a run of {scenario.n_agents} agents over {scenario.world.duration:g} s logging every {every} plant "
            f"step(s) keeps {size / 2**30:.1f} GiB of logs, more than the {MAX_LOG_BYTES / 2**30:g} GiB allowed: "
            f"log less often (world.log_every or --log-every {fit}) or shorten world.duration"
        )
