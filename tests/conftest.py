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


@pytest.fixture(scope="session")
def _netns_available() -> Iterator[None]:
    """Network namespaces can be made here (else skip, saying why); stale ones of earlier runs
    (this prefix, a pid that is gone) are swept first."""
    import netns

    reason = netns.unavailable()
    if reason:
        pytest.skip(reason)
    netns.sweep_stale()
    yield


@pytest.fixture
def topology(_netns_available: None) -> Iterator[object]:
    """rig, net, ops: three network namespaces (tests/netns.py), removed after the test
    whatever its outcome, with every process started in them."""
    import netns

    topo = netns.Topology.create()
    try:
        yield topo
    finally:
        topo.close()
