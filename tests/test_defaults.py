"""One source of defaults: the scenario schema's, equal to what the built-in paper scenarios use.

The settings objects the code runs on (`consensus.PIGains`, `mpc.MPCSettings`) have no numeric defaults of their
own, so a default cannot drift between two places; the schema's defaults are the built-ins' values.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from formation_mpc.consensus import PIGains
from formation_mpc.mpc import MPCSettings
from formation_mpc.scenario import builtin_text, load_scenario, parse_yaml, scenario_from_dict
from formation_mpc.setup import TeamSetup

#: The sections of tuning values a default exists for, and the built-in whose values they are.
SECTIONS = ("optimizer", "graph", "mpc")
REFERENCE = "paper-line"


def _set_values(raw: dict[str, Any], section: str) -> dict[str, Any]:
    """The scalar values a built-in file sets explicitly in a section (not nested tables such as weights)."""
    return {k: v for k, v in raw.get(section, {}).items() if not isinstance(v, dict | list)}


def test_schema_defaults_are_the_paper_builtins_values() -> None:
    raw = parse_yaml(builtin_text(REFERENCE))
    default = scenario_from_dict({"waypoints": {"points": [[1.0, 0.0]]}})
    compared = 0
    for section in SECTIONS:
        for key, value in _set_values(raw, section).items():
            assert getattr(getattr(default, section), key) == value, (
                f"{section}.{key}: default differs from {REFERENCE}"
            )
            compared += 1
    # the tuning values the README discusses: step rule, rounds, agreement rounds, communication range
    assert {"step_rule", "agreement_rounds", "rounds"} <= set(_set_values(raw, "optimizer"))
    assert "range" in _set_values(raw, "graph")
    assert compared >= 10


def test_settings_objects_have_no_defaults_of_their_own() -> None:
    for cls in (PIGains, MPCSettings):
        own = [f.name for f in dataclasses.fields(cls)
               if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING]  # fmt: skip
        # the only defaults allowed mean "off" (no rate limit: inf; no separation term: None); TeamSetup sets both
        # from the schema (mpc.speed_feasible, safety:)
        assert own in ([], ["rate_limit", "separation"]), f"{cls.__name__} has defaults {own}: they belong in the " \
            "scenario schema"  # fmt: skip
        if cls is MPCSettings:
            off = {f.name: f for f in dataclasses.fields(cls)}
            assert off["separation"].default is None
            assert np.all(np.isinf(off["rate_limit"].default_factory()))  # type: ignore[misc]


@pytest.mark.parametrize("section", SECTIONS)
def test_a_scenario_without_the_section_runs_with_the_builtins_settings(section: str) -> None:
    """Leaving a section out of paper-line gives the same task settings as the file's explicit values."""
    raw = parse_yaml(builtin_text(REFERENCE))
    reduced = dict(raw)
    reduced[section] = {k: v for k, v in raw[section].items() if isinstance(v, dict | list)}
    a = TeamSetup.from_scenario(scenario_from_dict(reduced))
    b = TeamSetup.from_scenario(load_scenario(REFERENCE))
    assert a.mpc.gains == b.mpc.gains
    assert (a.mpc.rounds, a.mpc.agreement_rounds, a.mpc.agreement, a.mpc.consensus_gain, a.mpc.gradient_clip) == (
        b.mpc.rounds, b.mpc.agreement_rounds, b.mpc.agreement, b.mpc.consensus_gain, b.mpc.gradient_clip)  # fmt: skip
    assert a.graph == b.graph
    assert (a.mpc.delta_execute, a.mpc.cost) == (b.mpc.delta_execute, b.mpc.cost)
