"""Helpers the service tests share: a free TCP port, and waiting for something to happen."""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable, Iterable
from typing import Any

#: Upper bound of any wait for the network (a hang guard, not a speed assertion).
WAIT_S = 15.0
POLL_S = 0.02
#: Bound of the service tests' waits for things to happen at all (not a speed assertion).
LIVENESS_S = 20.0


def free_port() -> int:
    """A TCP port on 127.0.0.1 nobody listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(
    predicate: Callable[[], bool], timeout_s: float = WAIT_S, poll_s: float = POLL_S
) -> bool:
    """Poll predicate until it holds or timeout_s passes; returns its last value."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return predicate()


async def wait_until_async(
    predicate: Callable[[], bool], timeout_s: float = WAIT_S, poll_s: float = POLL_S
) -> bool:
    """:func:`wait_until` inside an event loop: yields to the loop between polls (an OPC UA
    server or client on the same loop keeps running); returns the predicate's last value."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while loop.time() < deadline:
        if predicate():
            return True
        await asyncio.sleep(poll_s)
    return predicate()


def until(predicate: Callable[[], bool], what: str, timeout_s: float = LIVENESS_S,
          poll_s: float = 0.01) -> None:  # fmt: skip
    """Wait until ``predicate()`` holds; fail the test with ``what`` after ``timeout_s``."""
    assert wait_until(predicate, timeout_s, poll_s), what


def until_matched(publishers: Iterable[Any], timeout_s: float = LIVENESS_S) -> None:
    """Wait until every publisher (roadtwin.bus.TypedPublisher) knows of a subscriber: the
    subscriptions have propagated through the router (instead of a fixed sleep)."""
    pubs = list(publishers)
    until(lambda: all(p.has_subscribers() for p in pubs),
          f"no subscriber reached {[p.key for p in pubs if not p.has_subscribers()]}",
          timeout_s)  # fmt: skip
