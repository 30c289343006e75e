"""Fixtures shared by the service tests: a real zenoh router on a free port."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from netutil import free_port
from roadtwin.bus import Bus, BusConfig


@pytest.fixture(scope="module")
def router_endpoint() -> Iterator[str]:
    """A zenoh session in router mode (roadtwin's router) listening on a free local port."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Bus(BusConfig(mode="router", listen=(endpoint,))) as router:
        assert router.is_open
        yield endpoint
