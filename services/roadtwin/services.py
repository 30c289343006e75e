"""`roadtwin service NAME`: load the site, configure logging, run one service's ``main``; and
the :class:`ServiceLoop` every service runs in.

Every service is ``main(site, *, stop=None, ...) -> int`` in its own module; this module maps a
name to it, and holds what the services share: the log format, the loop (bounded inbox, drain,
keyed publishers, Health heartbeat, stop on SIGINT/SIGTERM, a supervised worker), and what a
bus citizen offers (a liveliness token, a queryable answering the latest value of each output,
Prometheus metrics of the Health counters).

Logging: one ``key=value`` line per record on stderr (logfmt), e.g.
``ts=2024-05-01T10:00:00.123Z level=INFO logger=roadtwin.locator.service msg="subscribed ..."``,
so journald, Loki or grep read every service the same way.
"""

from __future__ import annotations

import importlib
import logging
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, Generic, Self, TypeVar

from roadtwin import keys, registry
from roadtwin.constants import NS_PER_S
from roadtwin.errors import RoadtwinError
from roadtwin.logfmt import LogfmtFormatter
from roadtwin.messages import Health, Message

if TYPE_CHECKING:  # pragma: no cover - typing only
    from roadtwin.bus import Bus, BusConfig, LatestValues
    from roadtwin.config import MetricsConfig

_log = logging.getLogger(__name__)

#: Service name -> "module:function" of its main(site, *, stop=None) -> int (roadtwin.registry).
SERVICES: dict[str, str] = registry.entry_points()

#: Port offset of each service's Prometheus endpoint from ``[metrics] port`` (roadtwin.registry).
METRICS_PORT_OFFSET: dict[str, int] = registry.metrics_offsets()


class ServiceError(RoadtwinError):
    """Unknown service name, or a service that cannot start."""


# -------------------------------------------------------------------- logging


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


@dataclass(frozen=True)
class Clock:
    """The clocks a service reads, injected (tests pass fake ones): ``time_ns`` the wall clock
    (Unix ns: Health.t_ns, the future bound, receive stamps), ``monotonic`` seconds (uptime,
    periods)."""

    time_ns: Callable[[], int] = time.time_ns
    monotonic: Callable[[], float] = time.monotonic


SYSTEM_CLOCK = Clock()


class Counters:
    """Named integer counters, thread-safe: ``count(name, n)`` anywhere, ``snapshot()``."""

    def __init__(self, names: Iterable[str] = ()) -> None:
        self._lock = threading.Lock()
        self._values = dict.fromkeys(names, 0)

    def count(self, name: str, n: int = 1) -> int:
        with self._lock:
            value = self._values[name] = self._values.get(name, 0) + n
            return value

    def get(self, name: str) -> int:
        with self._lock:
            return self._values.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._values)


T = TypeVar("T")


class Inbox(Generic[T]):
    """The queue between the bus callbacks and the worker: :meth:`put` never blocks; past
    ``size`` items (0: unbounded) an item is dropped and ``on_drop()`` called, never silent:
    the new one, or with ``shed_oldest`` the oldest queued (under overload the freshest
    work is kept). With ``max_wait_s`` > 0, an item that waited longer than that when taken
    is shed too, ``on_stale(n)`` told how many (an overloaded worker then works on fresh
    items instead of catching up on old ones). Items of a ``never_stale`` type are kept
    however long they waited: a few, cheap and needed (pose-fusion's PLC samples, which the
    attitude depends on, are not shed with the UWB frames that overload it)."""

    def __init__(self, size: int = 0, on_drop: Callable[[], object] | None = None,
                 shed_oldest: bool = False, max_wait_s: float = 0.0,
                 on_stale: Callable[[int], object] | None = None,
                 never_stale: tuple[type, ...] = ()) -> None:  # fmt: skip
        self._queue: queue.Queue[Any] = queue.Queue(size)
        self._on_drop = on_drop
        self._shed_oldest = shed_oldest
        self._max_wait_s = max_wait_s
        self._on_stale = on_stale
        self._never_stale = never_stale
        #: Longest wait of an item taken since the last read of :meth:`pop_lag_s`.
        self._lag_s = 0.0

    def put(self, item: T) -> None:
        entry = (time.monotonic(), item) if self._max_wait_s > 0 else item
        while True:
            try:
                self._queue.put_nowait(entry)
                return
            except queue.Full:
                if self._on_drop is not None:
                    self._on_drop()
                if not self._shed_oldest:
                    return
                try:
                    self._queue.get_nowait()  # the oldest goes, the new one is kept
                except queue.Empty:
                    pass

    def _fresh(self, entries: list[Any]) -> list[T]:
        if self._max_wait_s <= 0:
            return entries
        now = time.monotonic()
        if entries:
            self._lag_s = max(self._lag_s, now - entries[0][0])
        keep = self._never_stale
        out = [item for t, item in entries
               if now - t <= self._max_wait_s or (keep and isinstance(item, keep))]  # fmt: skip
        if len(out) < len(entries) and self._on_stale is not None:
            self._on_stale(len(entries) - len(out))
        return out

    def pop_lag_s(self) -> float:
        """The longest wait (s) of an item taken since the last call (max_wait_s > 0)."""
        lag, self._lag_s = self._lag_s, 0.0
        return lag

    def _drain(self) -> list[Any]:
        out: list[Any] = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def drain(self, shed_stale: bool = True) -> list[T]:
        """Everything queued now (without waiting); ``shed_stale=False`` keeps what waited
        longer than max_wait_s too (a warm start's recovered history is old by design)."""
        entries = self._drain()
        if shed_stale or self._max_wait_s <= 0:
            return self._fresh(entries)
        return [item for _, item in entries]

    def take(self, timeout_s: float) -> list[T]:
        """Wait up to ``timeout_s`` for a first item, then take what is queued with it."""
        try:
            first = self._queue.get(timeout=timeout_s)
        except queue.Empty:
            return []
        return self._fresh([first, *self._drain()])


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
        clock: Clock | None = None,
    ) -> None:
        self.site = site
        self.service = service
        self.instance = instance
        self._publish = publish
        self._counters = counters
        self.clock = clock if clock is not None else SYSTEM_CLOCK
        self._started = self.clock.monotonic()
        self.errors = 0
        #: Heartbeats published.
        self.sent = 0
        #: Why the next heartbeat's status is not ok ("" = not said); a service's status
        #: function sets it (e.g. "overloaded").
        self.reason = ""

    def uptime_s(self) -> float:
        return max(0.0, self.clock.monotonic() - self._started)

    def build(self, status: str) -> Health:
        """The Health of now (counters read now), not yet published."""
        return Health(
            site=self.site,
            service=self.service,
            instance=self.instance,
            t_ns=self.clock.time_ns(),
            status=status,  # type: ignore[arg-type]
            uptime_s=self.uptime_s(),
            counters={k: int(v) for k, v in self._counters().items()},
            reason=self.reason if status != "ok" else "",
        )

    def send(self, health: Health) -> None:
        try:
            self._publish(health)
        except RoadtwinError as exc:
            self.errors += 1
            _log.warning("%s: health publish failed: %s", self.service, exc)
        else:
            self.sent += 1

    def emit(self, status: str) -> Health:
        health = self.build(status)
        self.send(health)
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


# -------------------------------------------------------------------- the service loop

#: Longest a worker blocks waiting for input, so a stop request is seen within this time (s).
STOP_POLL_S = 0.1
#: Longest the final join of the worker waits (s): a worker stuck in a call (an OPC UA request)
#: must not hold the stop up beyond a supervisor's patience.
FINAL_JOIN_S = 10.0

#: status(now, at_last_heartbeat) -> the service's own Health status ("ok", "degraded", ...).
StatusFn = Callable[[dict[str, int], dict[str, int]], str]


class ServiceLoop:
    """The shape every service runs in; the service brings its core.

    It owns: stop on SIGINT/SIGTERM (or the ``stop`` event), the bus session (opened with
    connect retries that honour the signals, or one handed in), the keyed publishers
    (:meth:`publish`, errors counted, never raised), inboxes for the bus callbacks
    (:meth:`inbox`), the worker under a :class:`WorkerGuard` (exit EXIT_WORKER_FAILED, Health
    "failed"), the Health heartbeat every ``health_interval_s`` with the clock injected, and
    for a bus citizen a liveliness token (:func:`roadtwin.keys.live_key`), a queryable
    answering the latest value of each output (:meth:`serve_latest`, its own Health always),
    and optionally the counters as Prometheus metrics.

    Use::

        loop = ServiceLoop(SERVICE, site, instance, counters=core.counters, health_interval_s=5)
        with loop.connect(site_config.bus):
            inbox = loop.inbox(size, on_drop=lambda: core.count("dropped"))
            loop.subscribe(key_expr, inbox, [TdoaFrame])
            loop.serve_latest(keys.kind_wildcard(site, keys.KIND_FIX))
            return loop.run_batches(inbox, handle, period_s, status=...)

    Health counters are ``counters()`` + ``worker_crashes`` + the bus's (``bus.*``).
    Without a bus (``publish`` given instead, as tests do), everything but the bus citizen
    parts works the same.
    """

    def __init__(
        self,
        service: str,
        site: str,
        instance: str,
        *,
        counters: Callable[[], dict[str, int]],
        health_interval_s: float,
        stop: threading.Event | None = None,
        clock: Clock | None = None,
        publish: Callable[[Message], None] | None = None,
        metrics: MetricsConfig | None = None,
    ) -> None:
        self.service = service
        self.site = site
        self.instance = instance
        self.stop = stop if stop is not None else threading.Event()
        self.clock = clock if clock is not None else SYSTEM_CLOCK
        self.health_interval_s = float(health_interval_s)
        self._counters = counters
        self._publish_fn = publish
        self._metrics = metrics
        self.bus: Bus | None = None
        self.latest: LatestValues | None = None
        self._subs: list[Any] = []
        self.guard: WorkerGuard | None = None
        self._stack = ExitStack()
        self.beat = Heartbeat(site, service, instance, self.publish_health, self.counters,
                              self.clock)  # fmt: skip

    # ---------------------------------------------------------------- bus

    @contextmanager
    def connect(self, bus_config: BusConfig | None = None, *,
                bus: Bus | None = None) -> Iterator[Self]:  # fmt: skip
        """Inside: stop on SIGINT/SIGTERM, the bus open (``bus`` if given: not closed here;
        else one opened from ``bus_config``; neither: only the ``publish`` of the constructor),
        the liveliness token and the Health queryable declared, metrics served if enabled."""
        with self._stack, stop_on_signals(self.stop, self.service):
            if bus is None and bus_config is not None:
                from roadtwin.bus import Bus  # here: a core and its tests need no zenoh

                # this process's own certificate / user ({identity} = <service>.<instance>)
                if callable(getattr(bus_config, "for_identity", None)):
                    bus_config = bus_config.for_identity(f"{self.service}.{self.instance}")
                bus = self._stack.enter_context(Bus(bus_config, stop=self.stop))
            if bus is not None:
                self._attach(bus)
            if self._metrics is not None and self._metrics.enabled:
                self._stack.enter_context(serve_metrics(self, self._metrics))
            yield self

    def _attach(self, bus: Bus) -> None:
        from roadtwin.bus import BusPublisher, LatestValues

        self.bus = bus
        self.latest = LatestValues()
        # every output on a recovering publisher: a restarted store or archiver gets what it
        # missed from its cache (issue 22)
        self._publisher = BusPublisher(bus, self.latest, recover=True)
        token = bus.declare_token(keys.live_key(self.site, self.service, self.instance))
        self._stack.callback(token.close)
        self.serve_latest(keys.health_key(self.site, self.service, self.instance))

    def serve_latest(self, key_expr: str) -> None:
        """Answer a ``get`` on ``key_expr`` with the latest message published on each
        matching key (the publication's payload and encoding)."""
        if self.bus is not None and self.latest is not None:
            q = self.bus.serve_latest(key_expr, self.latest)
            self._stack.callback(q.close)

    def subscribe(self, key_expr: str, into: Inbox[Any] | Callable[[str, Message], None],
                  msg_types: Sequence[type[Message]] | None = None, *, recover: bool = False,
                  on_miss: Callable[[str, int], None] | None = None,
                  history_s: float | None = None, catch_up: bool = False) -> Any:  # fmt: skip
        """Subscribe ``key_expr``: each message to the inbox (or to ``into(key, msg)``).
        Closed when the loop stops, before the final drain. recover / on_miss: a recovering
        subscription (:meth:`roadtwin.bus.Bus.subscribe`; the store and the archiver), asking
        at the start for ``history_s`` of the past (None: the bus default); catch_up: the
        recorders' later queries of the caches (:meth:`roadtwin.bus.Bus.subscribe`)."""
        if self.bus is None:
            raise ServiceError(f"{self.service}: subscribe needs a bus")
        callback = (lambda _k, m: into.put(m)) if isinstance(into, Inbox) else into
        if recover:
            extra: dict[str, Any] = {} if history_s is None else {"history_s": history_s}
            if catch_up:
                extra["catch_up"] = True
            sub = self.bus.subscribe(key_expr, callback, msg_types, recover=True,
                                     on_miss=on_miss, **extra)  # fmt: skip
        else:
            sub = self.bus.subscribe(key_expr, callback, msg_types)
        self._subs.append(sub)
        return sub

    def inbox(self, size: int = 0, on_drop: Callable[[], object] | None = None,
              shed_oldest: bool = False, max_wait_s: float = 0.0,
              on_stale: Callable[[int], object] | None = None,
              never_stale: tuple[type, ...] = ()) -> Inbox[Any]:  # fmt: skip
        return Inbox(size, on_drop, shed_oldest, max_wait_s, on_stale, never_stale)

    # ---------------------------------------------------------------- publish

    def publish(self, msg: Message) -> None:
        """Publish ``msg`` on its key (one declared publisher per key); raises RoadtwinError."""
        if self._publish_fn is not None:
            self._publish_fn(msg)
            return
        if self.bus is None:
            raise ServiceError(f"{self.service}: no bus to publish on")
        self._publisher(msg)

    def publish_all(self, msgs: Iterable[Message], count: Callable[[str], object],
                    published: str, errors: str = "publish_errors") -> None:  # fmt: skip
        """Publish each; ``count(published)`` for a success, ``count(errors)`` (and a warning)
        for a failure: a bus hiccup must not stop a service."""
        for msg in msgs:
            try:
                self.publish(msg)
            except RoadtwinError as exc:
                count(errors)
                _log.warning("%s: publish failed: %s", self.service, exc)
            else:
                count(published)

    def publish_health(self, health: Health) -> None:
        """One-off put (as before the loop): a publisher declared just now could miss the
        subscribers the router has not told it of yet, and the "starting" Health matters."""
        if self._publish_fn is not None or self.bus is None:
            self.publish(health)
            return
        self.bus.put(health)
        if self.latest is not None:
            self.latest.remember(health.key(), health)

    # ---------------------------------------------------------------- health

    def counters(self) -> dict[str, int]:
        out = dict(self._counters())
        out["worker_crashes"] = self.guard.crashes if self.guard is not None else 0
        out.update(bus_counters(self.bus))
        return out

    def status(self, own: str) -> str:
        """The Health status: the worker's verdict ("failed", "degraded" after a crash) or
        the service's own."""
        return self.guard.status(own) if self.guard is not None else own

    # ---------------------------------------------------------------- workers

    def batches(self, inbox: Inbox[T], handle: Callable[[list[T]], None],
                period_s: float = 0.0) -> Callable[[threading.Event], None]:  # fmt: skip
        """A worker: ``handle(batch)`` with everything queued, at most once per ``period_s``
        (what arrives meanwhile joins the next batch). The final drain is :meth:`run`'s."""

        def work(stop: threading.Event) -> None:
            while not stop.is_set():
                batch = inbox.take(STOP_POLL_S)
                if not batch:
                    continue
                started = self.clock.monotonic()
                handle(batch)
                if period_s > 0:
                    stop.wait(max(0.0, period_s - (self.clock.monotonic() - started)))

        return work

    def run_batches(self, inbox: Inbox[T], handle: Callable[[list[T]], None],
                    period_s: float = 0.0, **run_kw: Any) -> int:  # fmt: skip
        """:meth:`run` with the :meth:`batches` worker; at the stop, what is still queued is
        handled too (after the subscriptions are closed: nothing received is left behind)."""

        def final_drain() -> None:
            rest = inbox.drain()
            if rest:
                handle(rest)

        return self.run(self.batches(inbox, handle, period_s), finish=final_drain, **run_kw)

    def run(
        self,
        worker: Callable[[threading.Event], None],
        *,
        status: StatusFn | None = None,
        first_status: str = "starting",
        ready: Callable[[], object] | None = None,
        finish: Callable[[], object] | None = None,
        keep_final: Callable[[Health], object] | None = None,
        join_s: float | None = None,
    ) -> int:
        """Run ``worker(stop)`` under a WorkerGuard and beat the heart in this thread until
        stop; then close the subscriptions, join the worker, call ``finish()`` (drain, flush,
        close), build the final Health ("stopping", or "failed" when the worker failed), hand
        it to ``keep_final`` (a store keeps its own) and publish it. Returns 0, or
        EXIT_WORKER_FAILED."""
        own = status if status is not None else (lambda now, last: "ok")
        guard = self.guard = WorkerGuard(f"{self.service}-worker", worker, self.stop,
                                         clock=self.clock.monotonic)  # fmt: skip
        self.beat.emit(first_status)
        last = self.counters()
        guard.start()
        if ready is not None:
            ready()
        try:
            while not self.stop.wait(self.health_interval_s):
                now = self.counters()
                self.beat.emit(guard.status(own(now, last)))
                last = now
        finally:
            self.stop.set()
            for sub in self._subs:
                sub.close()
            guard.join(join_s)
            if finish is not None:
                finish()
            final = self.beat.build("failed" if guard.failed.is_set() else "stopping")
            if keep_final is not None:
                keep_final(final)
            self.beat.send(final)
            _log.info("%s: stopped; counters %s", self.service, final.counters)
        return guard.exit_code()


#: A warm start (serve_batches ``warm_s``) holds its first batch this long after subscribing,
#: so the history of every publisher (each answers its own query; late on a loaded host) is
#: handled as one batch, before the live messages that would make it out of order (s).
WARM_HOLD_S = 2.0
#: The history a restarted locator or pose-fusion asks for (s): more than up's restart takes.
WARM_HISTORY_S = 10.0


def _warm_start(loop: ServiceLoop, inbox: Inbox[Any],
                handle: Callable[[list[Any]], None]) -> Callable[[list[Any]], None]:  # fmt: skip
    """``handle`` whose first batch waits until WARM_HOLD_S after now, takes everything queued
    by then and is sorted by time: the recovered history of all publishers in one batch."""
    start = loop.clock.monotonic()
    warming = True

    def first_then_handle(batch: list[Any]) -> None:
        nonlocal warming
        if warming:
            warming = False
            loop.stop.wait(max(0.0, WARM_HOLD_S - (loop.clock.monotonic() - start)))
            batch = sorted([*batch, *inbox.drain(shed_stale=False)],
                           key=lambda m: getattr(m, "t_ns", 0))
            _log.info("%s: warm start with %d message(s) of the last history", loop.service,
                      len(batch))  # fmt: skip
        handle(batch)

    return first_then_handle


def serve_batches(
    loop: ServiceLoop,
    bus_config: BusConfig,
    *,
    source: str,
    msg_type: type[Message],
    output: str,
    handle: Callable[[list[Any]], None],
    queue_size: int,
    on_drop: Callable[[], object],
    period_s: float = 0.0,
    also: Sequence[tuple[str, type[Message]]] = (),
    warm_s: float = 0.0,
    shed_oldest: bool = False,
    max_wait_s: float = 0.0,
    on_stale: Callable[[int], object] | None = None,
    sources: Sequence[str] | None = None,
    on_connected: Callable[[Inbox[Any]], object] | None = None,
    **run_kw: Any,
) -> int:
    """The whole life of a stream service (locator, pose-fusion): messages of ``msg_type`` on
    ``source`` (and of each (key, type) of ``also``) into one bounded inbox, ``handle(batch)``,
    the latest of ``output`` answered. ``sources``: key expressions subscribed instead of
    ``source`` (a locator shard: its tags' keys); ``on_connected(inbox)`` runs once
    subscribed (a locator shard declares its claims there); ``shed_oldest``: a full inbox
    sheds its oldest message for the new one; ``max_wait_s``: a ``msg_type`` message that
    waited longer is shed (``on_stale``), the ``also`` types never are.

    warm_s > 0 (issue 22): the sources are subscribed with recovery, and the last ``warm_s`` of
    them come from the publishers' caches at the start: a restarted service re-initialises its
    tracks at once and computes what it missed while it was away (what it published before is
    then published again, with the same keys and times: the store and the archiver drop it)."""
    with loop.connect(bus_config):
        inbox = loop.inbox(queue_size, on_drop, shed_oldest, max_wait_s, on_stale,
                           never_stale=tuple(t for _, t in also))  # fmt: skip
        for key_expr in (source,) if sources is None else sources:
            if warm_s > 0:
                loop.subscribe(key_expr, inbox, [msg_type], recover=True, history_s=warm_s)
            else:
                loop.subscribe(key_expr, inbox, [msg_type])
        if warm_s > 0:
            handle = _warm_start(loop, inbox, handle)
        if on_connected is not None:
            on_connected(inbox)
        for key_expr, extra_type in also:
            loop.subscribe(key_expr, inbox, [extra_type])
        loop.serve_latest(output)
        _log.info("%s: subscribed %s; answering %s", loop.service, source, output)
        return loop.run_batches(inbox, handle, period_s, **run_kw)


# -------------------------------------------------------------------- Prometheus metrics


class _HealthCollector:
    """Prometheus collector of one service loop: its Health counters at scrape time."""

    def __init__(self, loop: ServiceLoop) -> None:
        self._loop = loop

    def collect(self) -> Iterator[Any]:
        from prometheus_client.core import GaugeMetricFamily

        loop = self._loop
        labels = ["site", "service", "instance"]
        ids = [loop.site, loop.service, loop.instance]
        # One family, the counter's Health name as a label: names hold dots and machine ids
        # ("bus.rejected.payload", "RH1.gaps") and some are levels (tags, backend_up).
        fam = GaugeMetricFamily("roadtwin_health_counter",
                                "A Health counter of a roadtwin service (name as in Health)",
                                labels=[*labels, "counter"])  # fmt: skip
        for name, value in sorted(loop.counters().items()):
            fam.add_metric([*ids, name], float(value))
        yield fam
        up = GaugeMetricFamily("roadtwin_service_uptime_seconds", "Seconds since the start",
                               labels=labels)  # fmt: skip
        up.add_metric(ids, loop.beat.uptime_s())
        yield up


def metrics_port(config: MetricsConfig, service: str) -> int:
    """The port of ``service``'s metrics: ``[metrics] port`` + its METRICS_PORT_OFFSET."""
    return config.port + METRICS_PORT_OFFSET.get(service, len(METRICS_PORT_OFFSET))


@contextmanager
def serve_metrics(loop: ServiceLoop, config: MetricsConfig) -> Iterator[int]:
    """Serve ``loop``'s counters on http://host:port/metrics while inside (yields the port)."""
    from prometheus_client import CollectorRegistry, start_http_server

    registry = CollectorRegistry(auto_describe=True)
    registry.register(_HealthCollector(loop))  # type: ignore[arg-type]
    port = metrics_port(config, loop.service)
    try:
        server, thread = start_http_server(port, config.host, registry=registry)
    except OSError as exc:
        raise ServiceError(f"{loop.service}: cannot serve metrics on {config.host}:{port}: "
                           f"{exc.strerror or exc}") from None  # fmt: skip
    _log.info("%s: metrics on http://%s:%d/metrics", loop.service, config.host, port)
    try:
        yield port
    finally:
        server.shutdown()
        server.server_close()
        thread.join(FINAL_JOIN_S)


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


def exit_now(code: int) -> None:
    """End this service process at once with ``code`` once its ``main`` returned (issue 22):
    logs and standard streams flushed, interpreter teardown skipped. A service's main has
    closed what it owns by then (bus session, store, archive footer); the teardown (zenoh's
    runtime and threads, module cleanup) took 1.3 s more per process on a loaded host, so
    `roadtwin up`'s stop ran past its budget and needed SIGKILL. Only for a process that
    runs one service (``python -m roadtwin.cli service NAME``)."""
    import os

    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # closed or gone: nothing left to flush
            pass
    os._exit(code)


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
