"""Suite-wide fixtures."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from helpers import Node


@pytest.fixture(autouse=True)
def _no_node_outlives_its_test() -> Iterator[None]:
    yield
    while Node.started:
        node = Node.started.pop()
        if node.proc.poll() is None:
            node.stop()
