"""Test-suite wide settings.

Tests marked `network` start several processes that talk over Zenoh on loopback and wait on each other in wall
time; on a 2-core machine a busy neighbour process can delay one past a deadline. Those tests are rerun up to
twice (pytest-rerunfailures) before they count as failed; a real regression fails all three runs.

The fixture `builtin_run` runs each built-in scenario's whole path once per session for the tests that need it
(once for all the pytest-xdist workers of the session: a worker that needs a run another one has finished loads it).
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Callable
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from formation_mpc.result import RunResult


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("network") is not None and item.get_closest_marker("flaky") is None:
            item.add_marker(pytest.mark.flaky(reruns=2, reruns_delay=2))


@pytest.fixture(scope="session")
def builtin_run(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], RunResult]:
    """builtin_run(name): `simulate` of the built-in scenario `name` at its shipped settings (the whole path,
    ~50 s simulated), run once per session and shared by the tests that assert different things about it
    (simulate is deterministic: tests/test_determinism.py). Its arrays are read-only, so that no test can change
    what another one sees. Under pytest-xdist the workers share one folder of the session: the first to finish
    a run leaves it there (pickled, written whole or not at all) and a worker that needs it later loads it; two
    workers that need it at the same time both run it."""
    from formation_mpc.io import write_atomic
    from formation_mpc.scenario import load_scenario
    from formation_mpc.setup import TeamSetup
    from formation_mpc.sim import simulate

    base = tmp_path_factory.getbasetemp()
    shared = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "builtin-runs"
    shared.mkdir(exist_ok=True)
    runs: dict[str, RunResult] = {}

    def run(name: str) -> RunResult:
        if name not in runs:
            path = shared / f"{name}.pickle"
            try:
                result = pickle.loads(path.read_bytes())
            except FileNotFoundError:
                result = simulate(TeamSetup.from_scenario(load_scenario(name, [])))
                write_atomic(path, lambda f: pickle.dump(result, f), binary=True)
            for value in result.arrays().values():
                value.flags.writeable = False
            runs[name] = result
        return runs[name]

    return run
