"""Suite-wide settings: torch threads that wait without spinning, and the longest tests first.

``bash pipelines/test.sh`` runs the suite in one pytest-xdist worker per core. Two workers may both run
torch: OpenMP threads that spin while waiting would burn the core the other worker needs (the trainer's
CLI sets the same policy: evvpr/threads.py), so the policy is set here, before any test module imports torch.

The tests marked ``slow`` carry their measured cost, ``@pytest.mark.slow(seconds=…)``, and the costliest
files run first: a worker that draws the quickstart (minutes) at the end would keep the other core idle
meanwhile. A file's tests stay together and in their order, so its module fixtures are built once per worker.
The order changes nothing else: every test is independent of the others.
"""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

#: The cost of a ``slow`` test that does not state its own.
DEFAULT_SLOW_SECONDS = 10.0


def expected_seconds(item: pytest.Item) -> float:
    """What the item's ``slow`` mark says it costs (0 for a test that is not marked slow)."""
    mark = item.get_closest_marker("slow")
    if mark is None:
        return 0.0
    return float(mark.kwargs.get("seconds", DEFAULT_SLOW_SECONDS))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    cost: dict[str, float] = {}
    for item in items:
        cost[item.location[0]] = cost.get(item.location[0], 0.0) + expected_seconds(item)
    # a stable sort: files of equal cost, and the tests inside a file, keep their order
    items.sort(key=lambda item: -cost[item.location[0]])
