"""Scenario files: YAML (schema_version 1) loaded into typed, validated, frozen dataclasses.

    from formation_mpc.scenario import load_scenario
    sc = load_scenario("paper-line", ["mpc.weights.goal=1"])
    tau, limits, rho = sc.offsets(), sc.limits(), sc.rho()

Built-ins live in `builtin/*.yaml` (`builtin_names()`); every problem is a one-line `ScenarioError`.
"""

from formation_mpc.scenario.load import (
    apply_overrides,
    builtin_names,
    builtin_text,
    check_run_plan,
    load_scenario,
    parse_yaml,
    scenario_from_dict,
    with_overrides,
)
from formation_mpc.scenario.schema import (
    MPC,
    RHO_NAMES,
    SCHEMA_VERSION,
    THETA_NAMES,
    Agents,
    Formation,
    GraphSettings,
    Leader,
    Limits,
    Obstacle,
    ObstacleField,
    Optimizer,
    ParamBounds,
    Safety,
    Scenario,
    ScenarioError,
    Waypoints,
    Weights,
    Wheel,
    World,
    parse_scenario,
)

__all__ = [
    "MPC",
    "RHO_NAMES",
    "SCHEMA_VERSION",
    "THETA_NAMES",
    "Agents",
    "Formation",
    "GraphSettings",
    "Leader",
    "Limits",
    "Obstacle",
    "ObstacleField",
    "Optimizer",
    "ParamBounds",
    "Safety",
    "Scenario",
    "ScenarioError",
    "Waypoints",
    "Weights",
    "Wheel",
    "World",
    "apply_overrides",
    "builtin_names",
    "builtin_text",
    "check_run_plan",
    "load_scenario",
    "parse_scenario",
    "parse_yaml",
    "scenario_from_dict",
    "with_overrides",
]
