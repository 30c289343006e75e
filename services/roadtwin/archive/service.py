"""The archiver and replay services.

``main(site_config)`` subscribes ``roadtwin/<site>/**`` and writes every message into rotating
MCAP files (:class:`roadtwin.archive.writer.ArchiveWriter`) in ``[archive] dir`` (default
``<var_dir>/archive``), publishes a Health heartbeat, and on SIGINT/SIGTERM drains what it has
received, closes the file with its footer and closes the bus session.

``replay_main(site_config, files, speed)`` re-publishes an archive on the bus
(:func:`roadtwin.archive.replay.replay`).

Threading: the bus calls :meth:`Archiver.on_message` on zenoh threads; it only stamps the
receive time and queues. One loop thread (:meth:`Archiver.run`) owns the writer.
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
from roadtwin.services import stop_on_signals

_log = logging.getLogger(__name__)

SERVICE = "archiver"
#: Loop period: how often the writer is ticked (chunk age, file age) when no message comes.
TICK_S = 0.25
#: Default Health period.
DEFAULT_HEALTH_INTERVAL_S = 5.0
#: Bytes per MiB ([archive] rotate_mb is in MiB).
BYTES_PER_MB = 1024 * 1024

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
    )


class Archiver:
    """Receives bus messages (any thread) and archives them (loop thread).

    clock_ns: wall clock, ns since the epoch (receive times, Health t_ns);
    monotonic: seconds, for uptime and the Health period.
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
        self.counters: dict[str, int] = {"received": 0, "written": 0, "rejected": 0, "files": 0}
        self.writer = ArchiveWriter(
            settings.dir,
            settings.prefix,
            rotate_bytes=settings.rotate_bytes,
            rotate_s=settings.rotate_s,
            chunk_size=settings.chunk_size,
            flush_s=settings.flush_s,
            anchors=settings.anchors,
            frame=settings.frame,
        )

    def on_message(self, key: str, msg: Message) -> None:
        """Bus callback: stamp the receive time and queue (never blocks)."""
        self._queue.put((key, msg, self._clock_ns()))

    def _write(self, key: str, msg: Message, log_ns: int) -> None:
        self.counters["received"] += 1
        try:
            self.writer.write(key, msg, log_ns)
        except RoadtwinError as exc:  # a message on the wrong key: count, log, go on
            self.counters["rejected"] += 1
            _log.warning("archiver: rejected message on %s: %s", key, exc)
            return
        self.counters["written"] += 1
        self.counters["files"] = len(self.writer.files)

    def _drain(self) -> None:
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            self._write(*item)

    def _publish_health(self, status: str) -> None:
        if self._health is None:
            return
        s = self.settings
        msg = Health(
            site=s.site,
            service=SERVICE,
            instance=s.instance,
            t_ns=self._clock_ns(),
            status=status,
            uptime_s=max(0.0, self._monotonic() - self._started),
            counters={**self.counters, "on_disk": self.writer.messages_on_disk},
        )
        try:
            self._health(msg)
        except RoadtwinError as exc:
            _log.warning("archiver: health publish failed: %s", exc)

    def run(self, stop: threading.Event) -> None:
        """Archive until ``stop`` is set; then drain the queue and close the file (footer)."""
        next_health = self._monotonic()
        self._publish_health("starting")
        try:
            while not stop.is_set():
                try:
                    item = self._queue.get(timeout=TICK_S)
                except queue.Empty:
                    item = None
                if item is not None:
                    self._write(*item)
                self.writer.tick(self._clock_ns())
                if self._monotonic() >= next_health:
                    self._publish_health("ok")
                    next_health = self._monotonic() + self.settings.health_interval_s
            self._publish_health("stopping")
        finally:
            self._drain()
            self.writer.close()
            _log.info("archiver: closed %s; counters %s", self.writer.files[-1:], self.counters)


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
    """Run the archiver until SIGINT/SIGTERM (or ``stop``); returns the exit code 0."""
    from roadtwin.bus import Bus  # here: the writer/reader need no zenoh

    settings = settings_from_site(site_config)
    stop = stop if stop is not None else threading.Event()
    with stop_on_signals(stop, "archiver"), Bus(site_config.bus) as bus:
        archiver = Archiver(settings, _BusPublish(bus))
        bus.subscribe(keys.site_wildcard(settings.site), archiver.on_message)
        _log.info("archiver: %s -> %s", keys.site_wildcard(settings.site), settings.dir)
        archiver.run(stop)
    return 0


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
