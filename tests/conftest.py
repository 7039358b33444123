"""Test-suite wide settings.

Tests marked `network` start several processes that talk over Zenoh on loopback and wait on each other in wall
time; on a 2-core machine a busy neighbour process can delay one past a deadline. Those tests are rerun up to
twice (pytest-rerunfailures) before they count as failed; a real regression fails all three runs.
"""

from __future__ import annotations

import pytest


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if item.get_closest_marker("network") is not None and item.get_closest_marker("flaky") is None:
            item.add_marker(pytest.mark.flaky(reruns=2, reruns_delay=2))
