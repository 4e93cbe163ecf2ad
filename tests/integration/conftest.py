"""Integration tests open real Zenoh peers on 127.0.0.1, multicast scouting off."""

from __future__ import annotations

import pytest

from common.config import BusConfig
from tests.ports import free_port

__all__ = ["endpoint", "free_port", "peer_cfg"]


@pytest.fixture
def endpoint() -> str:
    """A loopback endpoint nobody listens on yet."""
    return f"tcp/127.0.0.1:{free_port()}"


def peer_cfg(endpoint: str, *, first: bool, root: str = "semmap", instance: str = "") -> BusConfig:
    """The first peer listens on ``endpoint``, the others listen on a free port and connect to it."""
    if first:
        return BusConfig(root=root, listen=(endpoint,), instance=instance)
    return BusConfig(root=root, listen=("tcp/127.0.0.1:0",), connect=(endpoint,), instance=instance)
