"""Test doubles and fixed data the tests share: a fake clock, the anchor layouts, a
service's main() on a thread with a thread-safe inbox for what comes back on the bus, and
`roadtwin up` as a subprocess.

One copy of each, so two tests that say "the paper lab" mean the same four anchors.
"""

from __future__ import annotations

import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

#: The paper's 5 x 3 x 3 m lab: anchors A, B, C, D at alternating heights (reference A).
LAB_4 = np.array([[0, 0, 2.8], [5, 0, 0.3], [5, 3, 2.8], [0, 3, 0.3]], dtype=float)
#: LAB_4 as the ANCHORS.json contract writes it (ids A-D in that order).
LAB_4_JSON = {
    "frame": "roadway",
    "anchors": [
        {"id": aid, "position": [float(v) for v in p]}
        for aid, p in zip("ABCD", LAB_4.tolist(), strict=True)
    ],
}
#: An 8-anchor room, one anchor per corner of the 5 x 3 x 3 m box (reference at the origin).
ROOM_8 = np.array(
    [[0, 0, 0], [5, 3, 3], [0, 0, 3], [0, 3, 0], [0, 3, 3], [5, 0, 0], [5, 0, 3], [5, 3, 0]],
    dtype=float,
)
#: Weak geometry: a 4 m wide x 3 m high roadway, anchors on both walls and the roof over 40 m,
#: the reference on the roof. The vertical axis is poorly observed (CRLB GDOP_z ~ 4-6).
TUNNEL_8 = np.array(
    [
        [20, 2, 3.0],
        [0, 0, 2.4],
        [13, 0, 0.8],
        [27, 0, 2.4],
        [40, 0, 0.8],
        [6, 4, 0.8],
        [20, 4, 2.4],
        [34, 4, 0.8],
    ]
)

NS_PER_S = 1_000_000_000


class FakeClock:
    """A monotonic clock that moves only when the test advances it or the code sleeps on it.

    Calling it reads the time: seconds (float) by default, or integer nanoseconds for a clock
    made by :meth:`ns`. ``sleep(seconds)`` advances it by that much and records the wait in
    ``sleeps``; a wait that is not positive is a bug in the code under test (it would spin).
    """

    def __init__(self, now: float = 0.0, *, per_s: int = 1) -> None:
        self.now = now
        self.per_s = per_s  # clock units per second: 1 (seconds) or NS_PER_S
        self.sleeps: list[float] = []

    @classmethod
    def ns(cls, now: int = NS_PER_S) -> FakeClock:
        """A clock that reads integer nanoseconds (the services' ``clock_ns``)."""
        return cls(now, per_s=NS_PER_S)

    def __call__(self) -> float:
        return self.now

    def advance_ms(self, ms: float) -> None:
        self.advance_s(ms / 1000)

    def advance_s(self, s: float) -> None:
        # a ns clock stays integral, as time.monotonic_ns() is
        self.now += s if self.per_s == 1 else round(s * self.per_s)

    def sleep(self, s: float) -> None:
        assert s > 0, f"sleep({s!r}): a wait that is not positive"
        self.sleeps.append(s)
        self.advance_s(s)


class MainThread:
    """A service's ``main(site, stop=, ready=)`` run on a thread, as `up` runs it in a process.

    ``ready`` is set when main calls its ready callback; ``handle`` is what it passed (the
    service's core, or the router's bus). ``close`` stops main and returns its exit code
    (None if it did not return within the wait). The fixtures in conftest.py make these.
    """

    def __init__(self, main: Callable[..., int], site: Any, **kwargs: Any) -> None:
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.handle: Any = None
        self.rc: int | None = None
        self._thread = threading.Thread(
            target=self._run,
            args=(main, site, kwargs),
            name=getattr(main, "__module__", "main"),
            daemon=True,
        )

    def _run(self, main: Callable[..., int], site: Any, kwargs: dict[str, Any]) -> None:
        self.rc = main(site, stop=self.stop, ready=self._on_ready, **kwargs)

    def _on_ready(self, handle: Any) -> None:
        self.handle = handle
        self.ready.set()

    def start(self) -> MainThread:
        self._thread.start()
        return self

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def close(self, wait_s: float) -> int | None:
        self.stop.set()
        if self._thread.ident is not None:  # started
            self._thread.join(wait_s)
        return self.rc


class Inbox:
    """What a bus subscriber received, safe to read while the subscriber thread appends."""

    def __init__(self) -> None:
        self._got: list[Any] = []
        self._lock = threading.Lock()

    def __call__(self, _key: str, msg: Any) -> None:
        with self._lock:
            self._got.append(msg)

    def of(self, kind: type) -> list[Any]:
        with self._lock:
            return [m for m in self._got if isinstance(m, kind)]


def up_site(tmp_path: Path, health_interval_s: float, **overrides: dict[str, object]) -> Path:
    """A local site file for `roadtwin up` under tmp_path (its own ports and var_dir), with
    quick heartbeats and a 200 ms store flush so a test sees data soon."""
    from roadtwin.up import write_local_site

    return write_local_site(
        tmp_path / "site.toml",
        tmp_path / "var",
        overrides={
            "ingest": {"health_interval_s": health_interval_s},
            "store": {"health_interval_s": health_interval_s, "flush_interval_ms": 200.0},
            **overrides,
        },
    )


#: How long a test lets a stop take before it counts as a hang (s). `up`'s own 4.5 s budget
#: is a documented behaviour measured by tests/bench/bench_up_stop.py; a test asserts that
#: every child exits by itself, which a busy host may make slower than the budget.
STOP_GUARD_S = 60.0


def start_up(site: Path, *extra: str) -> subprocess.Popen[str]:
    """`roadtwin up --config site` as a user runs it, stdout and stderr on one text pipe; its
    stop waits up to STOP_GUARD_S for the children (unless ``extra`` sets --stop-budget)."""
    budget = [] if "--stop-budget" in extra else ["--stop-budget", str(STOP_GUARD_S)]
    return subprocess.Popen(
        [sys.executable, "-m", "roadtwin.cli", "up", "--config", str(site), *budget, *extra],
        cwd=site.parent,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def up_pids(text: str) -> dict[str, int]:
    """pid of each row of the table `up` prints (lines '<pid>  <service>  <endpoint>')."""
    out = {}
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].isdigit():
            out[parts[1]] = int(parts[0])
    return out
