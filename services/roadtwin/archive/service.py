"""The archiver and replay services.

``main(site_config)`` subscribes ``roadtwin/<site>/**`` and writes every message into rotating
MCAP files (:class:`roadtwin.archive.writer.ArchiveWriter`) in ``[archive] dir`` (default
``<var_dir>/archive``), publishes a Health heartbeat, and on SIGINT/SIGTERM drains what it has
received, closes the file with its footer and closes the bus session.

``replay_main(site_config, files, speed)`` re-publishes an archive on the bus
(:func:`roadtwin.archive.replay.replay`).

Threading: the bus calls :meth:`Archiver.on_message` on zenoh threads; it only stamps the
receive time and queues. One loop thread owns the writer: :meth:`Archiver.run` runs it under a
:class:`~roadtwin.services.WorkerGuard` (a crash is logged with its traceback, counted as
``worker_crashes``, the loop restarted; too many and ``main`` returns EXIT_WORKER_FAILED) and,
once stopped, drains the queue and closes the file itself.

A full, unwritable or vanished archive disk never stops the archiver (issue 10): the file being
written is abandoned (what it held in memory is lost), and until a retry succeeds every message
is dropped; both are counted in ``dropped_disk`` (``disk_errors`` counts the failures). A retry
is made with the first message after DISK_RETRY_INITIAL_S, doubling up to DISK_RETRY_MAX_S: it
opens a new file, writes the message and flushes it at once, so a disk that still refuses is
seen then. Health says "degraded" from the failure until a retry succeeds; the failure is
logged as an ERROR naming the directory, each failed retry as a WARNING.

Counters: ``received`` (from the bus), ``written`` (accepted by the writer; some of them may
later be lost with an abandoned file, counted in ``dropped_disk``), ``on_disk`` (in chunks
handed to the OS), ``rejected`` (wrong key), ``rejected_future`` (dated more than ``[site]
max_ahead_s`` ahead of this host's clock: refused, not archived), ``files``.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from roadtwin import keys
from roadtwin.archive import foxglove
from roadtwin.archive.replay import ReplayStats, replay
from roadtwin.archive.writer import DEFAULT_CHUNK_BYTES, DEFAULT_FLUSH_S, ArchiveWriter
from roadtwin.errors import RoadtwinError
from roadtwin.messages import Health, Message
from roadtwin.services import AheadGuard, WorkerGuard, stop_on_signals

_log = logging.getLogger(__name__)

SERVICE = "archiver"
#: Loop period: how often the writer is ticked (chunk age, file age) when no message comes.
TICK_S = 0.25
#: Default Health period.
DEFAULT_HEALTH_INTERVAL_S = 5.0
#: Bytes per MiB ([archive] rotate_mb is in MiB).
BYTES_PER_MB = 1024 * 1024
#: First wait before writing again after a disk error (s); it doubles up to DISK_RETRY_MAX_S.
DISK_RETRY_INITIAL_S = 1.0
DISK_RETRY_MAX_S = 30.0
#: Default of [site] max_ahead_s (s).
DEFAULT_MAX_AHEAD_S = 5.0
#: Log one warning per this many messages refused as dated in the future (the first always).
FUTURE_LOG_EVERY = 1000

HealthPublish = Callable[[Message], None]


@dataclass(frozen=True)
class ArchiverSettings:
    """What the archiver needs from the site file."""

    site: str
    dir: Path
    frame: str = foxglove.DEFAULT_FRAME
    rotate_bytes: int = 256 * BYTES_PER_MB
    rotate_s: float = 3600.0
    chunk_size: int = DEFAULT_CHUNK_BYTES
    flush_s: float = DEFAULT_FLUSH_S
    anchors: Mapping[str, tuple[float, float, float]] = field(default_factory=dict)
    instance: str = "main"
    health_interval_s: float = DEFAULT_HEALTH_INTERVAL_S
    prefix: str = "roadtwin"
    #: [site] max_ahead_s: messages dated further ahead of this host's clock are refused (s).
    max_ahead_s: float = DEFAULT_MAX_AHEAD_S


def settings_from_site(site_config: Any) -> ArchiverSettings:
    """ArchiverSettings of a :class:`roadtwin.config.SiteConfig`."""
    arch = site_config.archive
    directory = Path(arch.dir) if arch.dir else Path(site_config.var_dir) / "archive"
    return ArchiverSettings(
        site=site_config.site.name,
        dir=directory,
        frame=site_config.site.frame,
        rotate_bytes=int(arch.rotate_mb * BYTES_PER_MB),
        rotate_s=float(arch.rotate_s),
        anchors={a.id: tuple(a.position_m) for a in site_config.anchors},
        prefix=site_config.site.name,
        max_ahead_s=float(site_config.site.max_ahead_s),
    )


class Archiver:
    """Receives bus messages (any thread) and archives them (loop thread).

    clock_ns: wall clock, ns since the epoch (receive times, Health t_ns, the future bound);
    monotonic: seconds, for uptime, the Health period and the disk retries.
    """

    def __init__(
        self,
        settings: ArchiverSettings,
        health: HealthPublish | None = None,
        *,
        clock_ns: Callable[[], int] = time.time_ns,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.settings = settings
        self._health = health
        self._clock_ns = clock_ns
        self._monotonic = monotonic
        self._queue: queue.SimpleQueue[tuple[str, Message, int]] = queue.SimpleQueue()
        self._started = monotonic()
        self.counters: dict[str, int] = {
            "received": 0,
            "written": 0,
            "rejected": 0,
            "rejected_future": 0,
            "files": 0,
            "dropped_disk": 0,
            "disk_errors": 0,
        }
        self.ahead = AheadGuard(settings.max_ahead_s, clock_ns)
        self.writer = ArchiveWriter(
            settings.dir,
            settings.prefix,
            rotate_bytes=settings.rotate_bytes,
            rotate_s=settings.rotate_s,
            chunk_size=settings.chunk_size,
            flush_s=settings.flush_s,
            anchors=settings.anchors,
            frame=settings.frame,
            make_dir=False,  # an unwritable disk must not stop the start: see the docstring
        )
        #: Monotonic time of the next write attempt while the disk fails; None: disk fine.
        self.retry_at: float | None = None
        self._retry_s = DISK_RETRY_INITIAL_S
        self.guard: WorkerGuard | None = None

    @property
    def disk_ok(self) -> bool:
        return self.retry_at is None

    def on_message(self, key: str, msg: Message) -> None:
        """Bus callback: stamp the receive time and queue (never blocks)."""
        self._queue.put((key, msg, self._clock_ns()))

    def _write(self, key: str, msg: Message, log_ns: int) -> None:
        c = self.counters
        c["received"] += 1
        t_ns = getattr(msg, "t_ns", None)
        if isinstance(t_ns, int) and self.ahead.refuses(t_ns):
            c["rejected_future"] += 1
            if c["rejected_future"] % FUTURE_LOG_EVERY == 1:
                _log.warning("archiver: refused %s on %s dated %.1f s ahead of this host's clock"
                             " (> %s s; %d refused so far)", type(msg).__name__, key,
                             (t_ns - self._clock_ns()) / 1e9, self.settings.max_ahead_s,
                             c["rejected_future"])  # fmt: skip
            return
        probe = False
        if self.retry_at is not None:
            if self._monotonic() < self.retry_at:
                c["dropped_disk"] += 1
                return
            probe = True  # the retry: this message, flushed at once
        before = self.writer.messages_written
        try:
            self.writer.write(key, msg, log_ns)
            if probe:
                self.writer.flush()
        except RoadtwinError as exc:  # a message on the wrong key: count, log, go on
            c["rejected"] += 1
            _log.warning("archiver: rejected message on %s: %s", key, exc)
            return
        except OSError as exc:
            in_file = self.writer.messages_written > before  # else it never reached the file
            self._disk_failed(exc, self.writer.abandon() + (0 if in_file else 1))
            return
        finally:
            c["files"] = len(self.writer.files)
        c["written"] += 1
        if probe:
            self._disk_back()

    def _tick(self) -> None:
        if self.retry_at is not None:
            return  # nothing is open: the next message after retry_at retries
        try:
            self.writer.tick(self._clock_ns())
        except OSError as exc:
            self._disk_failed(exc, self.writer.abandon())

    def _disk_failed(self, exc: OSError, lost: int) -> None:
        c = self.counters
        c["disk_errors"] += 1
        c["dropped_disk"] += lost
        wait_s = self._retry_s
        self._retry_s = min(self._retry_s * 2, DISK_RETRY_MAX_S)
        first = self.retry_at is None
        self.retry_at = self._monotonic() + wait_s
        if first:
            _log.error("archiver: cannot write the archive in %s: %s; %d message(s) lost, "
                       "dropping (counted in dropped_disk) and retrying in %.0f s",
                       self.settings.dir, exc, lost, wait_s)  # fmt: skip
        else:
            _log.warning("archiver: archive in %s still not writable: %s; next retry in %.0f s "
                         "(%d dropped so far)", self.settings.dir, exc, wait_s,
                         c["dropped_disk"])  # fmt: skip

    def _disk_back(self) -> None:
        _log.info("archiver: archive in %s writable again (%s); %d message(s) dropped so far",
                  self.settings.dir, self.writer.path, self.counters["dropped_disk"])  # fmt: skip
        self.retry_at = None
        self._retry_s = DISK_RETRY_INITIAL_S

    def _drain(self) -> None:
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            self._write(*item)

    def status(self) -> str:
        """Health status: "degraded" while the disk fails, else "ok" (or the guard's say)."""
        own = "ok" if self.retry_at is None else "degraded"
        return self.guard.status(own) if self.guard is not None else own

    def _publish_health(self, status: str) -> None:
        if self._health is None:
            return
        s = self.settings
        counters = {**self.counters, "on_disk": self.writer.messages_on_disk}
        counters["worker_crashes"] = self.guard.crashes if self.guard is not None else 0
        msg = Health(
            site=s.site,
            service=SERVICE,
            instance=s.instance,
            t_ns=self._clock_ns(),
            status=status,  # type: ignore[arg-type]
            uptime_s=max(0.0, self._monotonic() - self._started),
            counters=counters,
        )
        try:
            self._health(msg)
        except RoadtwinError as exc:
            _log.warning("archiver: health publish failed: %s", exc)

    def loop(self, stop: threading.Event) -> None:
        """The writer loop: archive what comes, tick the writer, publish Health."""
        next_health = self._monotonic() + self.settings.health_interval_s
        while not stop.is_set():
            try:
                item = self._queue.get(timeout=TICK_S)
            except queue.Empty:
                item = None
            if item is not None:
                self._write(*item)
            self._tick()
            if self._monotonic() >= next_health:
                self._publish_health(self.status())
                next_health = self._monotonic() + self.settings.health_interval_s

    def run(self, stop: threading.Event) -> int:
        """Archive until ``stop`` is set (the loop under a WorkerGuard); then drain the queue
        and close the file (footer). Returns the exit code (0, or EXIT_WORKER_FAILED)."""
        self._publish_health("starting")
        guard = self.guard = WorkerGuard(f"{SERVICE} loop", self.loop, stop)
        try:
            guard.start()
            while not stop.wait(TICK_S):
                pass
            guard.join()
        finally:
            self._drain()
            lost = self.writer.pending_messages
            try:
                self.writer.close()
            except OSError as exc:
                self._disk_failed(exc, lost)
            self._publish_health(guard.status("stopping"))
            _log.info("archiver: closed %s; counters %s", self.writer.files[-1:], self.counters)
        return guard.exit_code()


class _BusPublish:
    """publish(msg) / publish(key, msg) over a Bus, one declared publisher per key."""

    def __init__(self, bus: Any) -> None:
        self._bus = bus
        self._pubs: dict[str, Any] = {}

    def __call__(self, key_or_msg: str | Message, msg: Message | None = None) -> None:
        if msg is None:
            assert isinstance(key_or_msg, Message)
            key, msg = key_or_msg.key(), key_or_msg
        else:
            key = str(key_or_msg)
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self._bus.publisher(key, type(msg))
        pub.put(msg)


def main(site_config: Any, *, stop: threading.Event | None = None) -> int:
    """Run the archiver until SIGINT/SIGTERM (or ``stop``); returns the exit code (0, or
    EXIT_WORKER_FAILED when its loop kept crashing)."""
    from roadtwin.bus import Bus  # here: the writer/reader need no zenoh

    settings = settings_from_site(site_config)
    stop = stop if stop is not None else threading.Event()
    with stop_on_signals(stop, "archiver"), Bus(site_config.bus, stop=stop) as bus:
        archiver = Archiver(settings, _BusPublish(bus))
        bus.subscribe(keys.site_wildcard(settings.site), archiver.on_message)
        _log.info("archiver: %s -> %s", keys.site_wildcard(settings.site), settings.dir)
        return archiver.run(stop)


def replay_main(
    site_config: Any,
    files: str | os.PathLike[str] | Iterable[str | os.PathLike[str]] | Sequence[str],
    speed: float | None = 1.0,
    *,
    site_check: bool = True,
) -> ReplayStats:
    """Publish an archive on the bus of ``site_config`` (speed: 1.0 recorded pace, N faster,
    None as fast as possible). ``site_check``: refuse messages of another site (they would
    land on keys of a site this bus does not serve). Returns the ReplayStats."""
    from roadtwin.bus import Bus

    site = site_config.site.name
    with Bus(site_config.bus) as bus:
        out = _BusPublish(bus)

        def publish(key: str, msg: Message) -> None:
            if site_check and keys.parse_key_full(key).site != site:
                raise RoadtwinError(f"replay: {key} is not of site {site!r}")
            out(key, msg)

        stats = replay(files, publish, speed)
    _log.info("replay: %s", stats.summary())
    return stats
