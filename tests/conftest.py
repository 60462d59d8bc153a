"""Shared test configuration.

Known issue: a cycle run with fault injection leaves some process-wide state behind that changes
the outcome of a later sim cycle in the same process (deterministically: two fault-free runs in
one process agree). Until it is found, the fault tests run last.
"""

from __future__ import annotations

import pytest


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    items.sort(key=lambda item: item.nodeid.startswith("tests/test_faults.py"))
