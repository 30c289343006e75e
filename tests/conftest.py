"""Fixtures shared by the service tests: a real zenoh router on a free port, and services'
main() on threads (the router included) that are stopped when the test ends."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest

from helpers import MainThread
from netutil import free_port

# zenoh (roadtwin.bus) is imported by the fixtures that need it, never here: the pure tests
# (geometry, messages, config) run without it installed.

#: Bound for a main() on a thread to come up or to stop (a hang guard, not a speed assertion).
THREAD_WAIT_S = 20.0


@pytest.fixture(scope="module")
def router_endpoint() -> Iterator[str]:
    """A zenoh session in router mode (roadtwin's router) listening on a free local port."""
    from roadtwin.bus import Bus, BusConfig

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Bus(BusConfig(mode="router", listen=(endpoint,))) as router:
        assert router.is_open
        yield endpoint


@pytest.fixture()
def main_thread() -> Iterator[Callable[..., MainThread]]:
    """``main_thread(main, site, **kwargs)``: a MainThread, not started yet; whatever the test
    leaves running is stopped at its end."""
    made: list[MainThread] = []

    def make(main: Callable[..., int], site: Any, **kwargs: Any) -> MainThread:
        made.append(MainThread(main, site, **kwargs))
        return made[-1]

    yield make
    for t in reversed(made):
        t.close(THREAD_WAIT_S)


@pytest.fixture()
def router_thread(main_thread: Callable[..., MainThread]) -> Callable[..., MainThread]:
    """``router_thread(site, **kwargs)``: `roadtwin service router` for ``site`` on a thread,
    started and ready (its listen endpoint from the site file)."""
    from roadtwin.bus.router import main as router_main

    def start(site: Any, **kwargs: Any) -> MainThread:
        router = main_thread(router_main, site, **kwargs).start()
        assert router.ready.wait(THREAD_WAIT_S), "the router did not come up"
        return router

    return start
