"""`roadtwin service NAME`: load the site, configure logging, run one service's ``main``.

Every service is ``main(site_config, *, stop=None, ...) -> int`` in its own module; this module
maps a name to it, and holds the few helpers the services share: the log format, SIGINT/SIGTERM
handling and the Health heartbeat.

Logging: one ``key=value`` line per record on stderr (logfmt), e.g.
``ts=2024-05-01T10:00:00.123Z level=INFO logger=roadtwin.locator.service msg="subscribed ..."``,
so journald, Loki or grep read every service the same way.
"""

from __future__ import annotations

import importlib
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import Any

from roadtwin.errors import RoadtwinError
from roadtwin.messages import Health

_log = logging.getLogger(__name__)

#: Service name -> "module:function" of its main(site_config, *, stop=None) -> int.
SERVICES: dict[str, str] = {
    "router": "roadtwin.router:main",
    "uwb-ingest": "roadtwin.uwb_ingest.service:main",
    "locator": "roadtwin.locator.service:main",
    "pose-fusion": "roadtwin.pose_fusion.service:main",
    "twin-store": "roadtwin.twin_store.service:main",
    "archiver": "roadtwin.archive.service:main",
    "plc-sim": "roadtwin.plc.sim_server:main",
    "plc-collector": "roadtwin.plc.collector:main",
}

#: Nanoseconds per second.
NS_PER_S = 1_000_000_000


class ServiceError(RoadtwinError):
    """Unknown service name, or a service that cannot start."""


# -------------------------------------------------------------------- logging


class LogfmtFormatter(logging.Formatter):
    """``ts=... level=... logger=... msg="..."`` (values with spaces or quotes are quoted)."""

    def format(self, record: logging.LogRecord) -> str:
        ts = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
        ms = int(record.msecs)
        parts = [
            f"ts={ts}.{ms:03d}Z",
            f"level={record.levelname}",
            f"logger={record.name}",
            f"msg={_quote(record.getMessage())}",
        ]
        if record.exc_info:
            parts.append(f"exc={_quote(self.formatException(record.exc_info))}")
        return " ".join(parts)


def _quote(value: str) -> str:
    if value and not any(c in value for c in ' "=\n\t'):
        return value
    escaped = value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
    return f'"{escaped}"'


def configure_logging(level: int = logging.INFO) -> None:
    """Route every log record of this process to stderr as logfmt (replaces other handlers)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(LogfmtFormatter())
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)


# -------------------------------------------------------------------- shared service helpers


@contextmanager
def stop_on_signals(stop: threading.Event, service: str) -> Iterator[None]:
    """Set ``stop`` on SIGINT/SIGTERM while inside (main thread only; elsewhere a no-op)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        _log.info("%s: signal %d, stopping", service, signum)
        stop.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


class Heartbeat:
    """Builds and publishes the Health of one service instance.

    publish: e.g. ``bus.put``; counters: returns the instance's counters now. A failed publish
    is logged and counted (``health_errors``), never raised: a bus hiccup must not stop a service.
    """

    def __init__(
        self,
        site: str,
        service: str,
        instance: str,
        publish: Callable[[Health], None],
        counters: Callable[[], dict[str, int]],
    ) -> None:
        self.site = site
        self.service = service
        self.instance = instance
        self._publish = publish
        self._counters = counters
        self._started = time.monotonic()
        self.errors = 0

    def emit(self, status: str) -> Health:
        health = Health(
            site=self.site,
            service=self.service,
            instance=self.instance,
            t_ns=time.time_ns(),
            status=status,  # type: ignore[arg-type]
            uptime_s=max(0.0, time.monotonic() - self._started),
            counters={k: int(v) for k, v in self._counters().items()},
        )
        try:
            self._publish(health)
        except RoadtwinError as exc:
            self.errors += 1
            _log.warning("%s: health publish failed: %s", self.service, exc)
        return health


class AheadGuard:
    """Refuses times further ahead of this host's clock than ``max_ahead_s`` (issue 10).

    A message dated in the future must never move a watermark, a "latest" or a dedup record:
    one such message would otherwise block every real one until its time is reached. Services
    ask :meth:`refuses` before any state is touched and count a refusal as ``rejected_future``.
    The clock is injected (tests pass a fake one).
    """

    def __init__(self, max_ahead_s: float, clock_ns: Callable[[], int] = time.time_ns) -> None:
        if not max_ahead_s > 0:
            raise ServiceError(f"max_ahead_s must be > 0, got {max_ahead_s!r}")
        self.max_ahead_ns = int(max_ahead_s * NS_PER_S)
        self._clock_ns = clock_ns

    def limit_ns(self) -> int:
        """The latest acceptable time now (ns since the Unix epoch)."""
        return self._clock_ns() + self.max_ahead_ns

    def refuses(self, t_ns: int) -> bool:
        """True when ``t_ns`` lies more than ``max_ahead_s`` ahead of the clock."""
        return t_ns > self.limit_ns()


#: Exit status of a service whose worker kept failing (EX_SOFTWARE of sysexits.h).
EXIT_WORKER_FAILED = 70


class WorkerGuard:
    """Runs one worker loop ``target(stop)`` in a thread, so that it cannot die quietly.

    An unexpected exception (anything but a clean return) is logged with its traceback and
    counted in ``crashes``; the loop is then started again after ``backoff_s`` while at most
    ``max_crashes`` happened within ``window_s``. Past that the worker has ``failed``: ``stop``
    is set, so the service shuts down and its ``main`` returns :data:`EXIT_WORKER_FAILED`.
    :meth:`status` turns this into the Health status ("failed", "degraded" after a recent
    crash, else the caller's own).
    """

    def __init__(
        self,
        name: str,
        target: Callable[[threading.Event], None],
        stop: threading.Event,
        *,
        max_crashes: int = 5,
        window_s: float = 60.0,
        backoff_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.name = name
        self._target = target
        self._stop = stop
        self.max_crashes = max_crashes
        self.window_s = window_s
        self.backoff_s = backoff_s
        self._clock = clock
        self.crashes = 0
        self._recent: list[float] = []
        self.failed = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> WorkerGuard:
        self._thread.start()
        return self

    def join(self, timeout_s: float | None = None) -> None:
        self._thread.join(timeout_s)

    def alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._target(self._stop)
                return  # a clean return: the worker saw stop
            except Exception:
                now = self._clock()
                self.crashes += 1
                self._recent = [t for t in self._recent if now - t <= self.window_s] + [now]
                _log.exception("%s: worker crashed (%d in %.0f s)", self.name,
                               len(self._recent), self.window_s)  # fmt: skip
                if len(self._recent) > self.max_crashes:
                    _log.error("%s: worker failed %d times in %.0f s; stopping the service",
                               self.name, len(self._recent), self.window_s)  # fmt: skip
                    self.failed.set()
                    self._stop.set()
                    return
                self._stop.wait(self.backoff_s)

    def status(self, otherwise: str) -> str:
        """The Health status: "failed" / "degraded" (a crash in the window) / ``otherwise``."""
        if self.failed.is_set() or (self._thread.ident is not None and not self.alive()
                                    and not self._stop.is_set()):  # fmt: skip
            return "failed"
        now = self._clock()
        if any(now - t <= self.window_s for t in self._recent):
            return "degraded"
        return otherwise

    def exit_code(self) -> int:
        """0, or EXIT_WORKER_FAILED once the worker has failed."""
        return EXIT_WORKER_FAILED if self.failed.is_set() else 0


def bus_counters(bus: Any) -> dict[str, int]:
    """The bus counters, prefixed ``bus.`` (received, rejected.payload, ...)."""
    return {f"bus.{k}": int(v) for k, v in dict(getattr(bus, "counters", {})).items()}


# -------------------------------------------------------------------- dispatch


def resolve(name: str) -> Callable[..., int]:
    """The ``main`` of service ``name``; ServiceError naming the known services if unknown."""
    target = SERVICES.get(name)
    if target is None:
        raise ServiceError(
            f"unknown service {name!r}; known: {', '.join(SERVICES)} (replay: `roadtwin replay`)"
        )
    module, _, func = target.partition(":")
    return getattr(importlib.import_module(module), func)  # type: ignore[no-any-return]


def run_service(name: str, config_path: str | Path | None) -> int:
    """Run service ``name`` with the site file ``config_path`` (None = embedded default).

    Returns its exit code. RoadtwinError (unknown name, bad site file, no router: BusError) is
    raised with a one-line message; the CLI prints it and exits 2.
    """
    from roadtwin.bus import BusError
    from roadtwin.config import load_site

    main = resolve(name)
    site = load_site(config_path)
    configure_logging()
    _log.info("starting %s for site %s (%s)", name, site.name, site.source)
    try:
        return int(main(site) or 0)
    except BusError as exc:
        hint = "" if name == "router" else "; is the router running (`roadtwin service router`)?"
        raise BusError(f"{name}: {exc}{hint}") from None
