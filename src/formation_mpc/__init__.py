"""formation-mpc: distributed virtual-leader moving formation control with behavior-based MPC.

Implements G. Droge, *Distributed Virtual Leader Moving Formation Control Using Behavior-based MPC*:
unicycle followers tracking an arc-moving virtual leader through the ε-point controller, and a team
that negotiates the leader's motion and the formation's rotation and scale by distributed optimization.

What a user needs is here (docs/api.md has a worked example)::

    from formation_mpc import load_scenario, simulate
    result = simulate(load_scenario("paper-line", ["world.duration=10"]))
    result.summary()["formation_mean_distance_m"]; result.save("results/line"); result.plot()

* scenarios: `load_scenario` (a built-in name or a YAML file, with ``--set``-style overrides),
  `scenario_from_dict` (build one in code), `builtin_names`, `Scenario`, `ScenarioError`;
* the controller: `FormationController` (`step(t, poses) -> commands`), built from a scenario or a `TeamSetup`;
* the simulator: `simulate` (the plant loop around the controller) and the plants `Unicycle`, `ActuatorNoise`,
  `InputDelay`, `WheelLimits`;
* results: `RunResult` (`save`, `load`, `summary`, `plot`).

Each is imported on first use, so ``import formation_mpc`` (and the command line) stays fast.
"""

import os
from importlib import import_module
from importlib.metadata import PackageNotFoundError, version
from typing import Any

# numba's OpenMP threads spin between parallel calls by default; on a robot's shared cores (or a loaded
# machine) that spinning makes a 0.3 ms kernel call take 15 ms. Sleep instead, unless the user chose.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

try:
    __version__ = version("formation-mpc")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0+unknown"

#: public name → the module that defines it
_EXPORTS = {
    "load_scenario": "formation_mpc.scenario",
    "scenario_from_dict": "formation_mpc.scenario",
    "builtin_names": "formation_mpc.scenario",
    "Scenario": "formation_mpc.scenario",
    "ScenarioError": "formation_mpc.scenario",
    "TeamSetup": "formation_mpc.setup",
    "FormationController": "formation_mpc.controller",
    "SwitchEvent": "formation_mpc.controller",
    "WaypointEvent": "formation_mpc.controller",
    "simulate": "formation_mpc.sim",
    "RunResult": "formation_mpc.result",
    "Plant": "formation_mpc.plant",
    "Unicycle": "formation_mpc.plant",
    "ActuatorNoise": "formation_mpc.plant",
    "InputDelay": "formation_mpc.plant",
    "WheelLimits": "formation_mpc.plant",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'formation_mpc' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
