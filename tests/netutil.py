"""Helpers the service tests share: a free TCP port, and waiting for something to happen."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

#: Upper bound of any wait for the network (a hang guard, not a speed assertion).
WAIT_S = 15.0
POLL_S = 0.02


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
