"""The archiver and replay services.

``main(site_config)`` subscribes ``roadtwin/<site>/**`` and writes every message into rotating
MCAP files (:class:`roadtwin.archive.writer.ArchiveWriter`) in ``[archive] dir`` (default
``<var_dir>/archive``), publishes a Health heartbeat, and on SIGINT/SIGTERM drains what it has
received, closes the file with its footer and closes the bus session.

``replay_main(site_config, files, speed)`` re-publishes an archive on the bus
(:func:`roadtwin.archive.replay.replay`).

Threading: the bus calls :meth:`Archiver.on_message` on zenoh threads; it only stamps the
receive time and queues. One worker thread owns the writer: :meth:`Archiver.run` runs it in a
:class:`~roadtwin.services.ServiceLoop` (under a WorkerGuard: a crash is logged with its
traceback, counted as ``worker_crashes``, the worker restarted; too many and ``main`` returns
EXIT_WORKER_FAILED) and, once stopped, drains the queue and closes the file itself.

A full, unwritable or vanished archive disk never stops the archiver (issue 10): the file being
written is abandoned (what it held in memory is lost), and until a retry succeeds every message
is dropped; both are counted in ``dropped_disk`` (``disk_errors`` counts the failures). A retry
is made with the first message after DISK_RETRY_INITIAL_S, doubling up to DISK_RETRY_MAX_S: it
opens a new file, writes the message and flushes it at once, so a disk that still refuses is
seen then. Health says "degraded" from the failure until a retry succeeds; the failure is
logged as an ERROR naming the directory, each failed retry as a WARNING.

At-least-once (issue 22): the archiver subscribes with recovery (roadtwin.bus): a restarted
archiver gets from the publishers' caches what was published while it was away, and the
samples a publisher re-sends. A message whose (key, t_ns) was archived within the last
DEDUP_WINDOW_S of receive time is counted as ``duplicates`` and not archived again; at the
start, the files a killed archiver left without a footer are repaired
(roadtwin.archive.repair, ``repaired_files``, ``removed_files``) and the (key, t_ns) of their
recent messages seed that memory, so what the caches send again is not archived twice.

Counters: ``received`` (from the bus), ``written`` (accepted by the writer; some of them may
later be lost with an abandoned file, counted in ``dropped_disk``), ``on_disk`` (in chunks
handed to the OS), ``rejected`` (wrong key), ``rejected_future`` (dated more than ``[site]
max_ahead_s`` ahead of this host's clock: refused, not archived), ``files``.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
import time
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit, urlunsplit

from roadtwin import keys
from roadtwin.archive.repair import REMOVED, REPAIRED, repair_dir
from roadtwin.archive.replay import ReplayStats, replay
from roadtwin.archive.writer import DEFAULT_CHUNK_BYTES, DEFAULT_FLUSH_S, ArchiveWriter
from roadtwin.archive_format import foxglove
from roadtwin.archive_format.reader import iter_file
from roadtwin.constants import DEFAULT_HEALTH_INTERVAL_S, DEFAULT_MAX_AHEAD_S, NS_PER_S
from roadtwin.errors import RoadtwinError
from roadtwin.geometry.roadway import Roadway
from roadtwin.messages import Message
from roadtwin.services import SYSTEM_CLOCK, AheadGuard, Clock, Inbox, ServiceLoop
from roadtwin.store.common import BusGap

if TYPE_CHECKING:  # pragma: no cover - typing only
    from roadtwin.config import SiteConfig

_log = logging.getLogger(__name__)

SERVICE = "archiver"
#: Loop period: how often the writer is ticked (chunk age, file age) when no message comes.
TICK_S = 0.25
#: Bytes per MiB ([archive] rotate_mb is in MiB).
BYTES_PER_MB = 1024 * 1024
#: First wait before writing again after a disk error (s); it doubles up to DISK_RETRY_MAX_S.
DISK_RETRY_INITIAL_S = 1.0
DISK_RETRY_MAX_S = 30.0
#: Log one warning per this many messages refused as dated in the future (the first always).
FUTURE_LOG_EVERY = 1000

#: How long (receive time) the (key, t_ns) of an archived message is remembered to drop a
#: recovered copy of it (s): the subscriber's history span (roadtwin.bus.RECOVERY_HISTORY_S,
#: 60 s) plus a restart.
DEDUP_WINDOW_S = 90.0

HealthPublish = Callable[[Message], None]


class RecentKeys:
    """The (key, t_ns) of what was archived within ``window_ns`` of the newest receive time."""

    def __init__(self, window_s: float = DEDUP_WINDOW_S) -> None:
        self.window_ns = int(window_s * NS_PER_S)
        self._seen: dict[tuple[str, int], int] = {}  # insertion order ~ receive time
        self._newest_ns = 0

    def __contains__(self, item: tuple[str, int]) -> bool:
        return item in self._seen

    def __len__(self) -> int:
        return len(self._seen)

    def add(self, item: tuple[str, int], log_ns: int) -> None:
        self._seen[item] = log_ns
        if log_ns > self._newest_ns:
            self._newest_ns = log_ns
        horizon = self._newest_ns - self.window_ns
        while self._seen:
            oldest = next(iter(self._seen))
            if self._seen[oldest] >= horizon:
                break
            del self._seen[oldest]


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
    #: [site] planned axis (the roadway drawn on /scene follows it).
    axis_start_m: tuple[float, ...] = ()
    axis_end_m: tuple[float, ...] = ()
    #: The site's roadway ([site.roadway]): drawn on /scene.
    roadway: Roadway | None = None
    #: Where the site file came from, and its content as JSON without secrets (site_document),
    #: written into every archive file (metadata and the site.json attachment).
    site_source: str = ""
    site_json: str | None = None


def settings_from_site(site_config: SiteConfig) -> ArchiverSettings:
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
        axis_start_m=tuple(site_config.site.axis_start_m),
        axis_end_m=tuple(site_config.site.axis_end_m),
        roadway=site_config.roadway,
        site_source=site_config.source,
        site_json=site_document(site_config),
    )


#: Keys whose values are secrets (never archived): any key naming a password, secret, token or
#: passphrase, except the ``*_file`` / ``*_dir`` keys that only say where one is kept.
_SECRET_KEY = re.compile(r"password|secret|token|passphrase", re.I)
REDACTED = "<redacted>"


def _redact(value: Any, key: str = "") -> Any:
    if isinstance(value, dict):
        return {k: _redact(v, k) for k, v in value.items()}
    if isinstance(value, list):
        return [_redact(v, key) for v in value]
    if isinstance(value, str) and value:
        if _SECRET_KEY.search(key) and not key.endswith(("_file", "_dir")):
            return REDACTED
        if "://" in value:  # a URL's password (mysql://user:pw@host/db)
            parts = urlsplit(value)
            if parts.password is not None:
                netloc = f"{parts.username or ''}:{REDACTED}@{parts.hostname or ''}"
                if parts.port:
                    netloc += f":{parts.port}"
                return urlunsplit((parts.scheme, netloc, parts.path, parts.query,
                                   parts.fragment))  # fmt: skip
    return value


def site_document(site_config: SiteConfig) -> str | None:
    """The site file ``site_config`` was loaded from, as JSON with its secrets replaced by
    "<redacted>" (URL passwords, keys naming a password, secret or token); None if the file
    cannot be read again. A path to a key or password file is kept: it is not the secret."""
    from roadtwin.config import DEFAULT_SITE_RESOURCE, DEFAULT_SITE_SOURCE

    try:
        if site_config.source == DEFAULT_SITE_SOURCE:
            text = resources.files("roadtwin").joinpath(DEFAULT_SITE_RESOURCE).read_text("utf-8")
        else:
            text = Path(site_config.source).read_text(encoding="utf-8")
        data = tomllib.loads(text)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        _log.warning("archiver: cannot read the site file %s again (%s); archiving without it",
                     site_config.source, exc)  # fmt: skip
        return None
    return json.dumps(_redact(data), indent=1, sort_keys=True, allow_nan=False)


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
        self.clock = Clock(clock_ns, monotonic)
        self._clock_ns = clock_ns
        self._monotonic = monotonic
        self._inbox: Inbox[tuple[str, Message | BusGap, int]] = Inbox()
        self.counters: dict[str, int] = {
            "received": 0,
            "written": 0,
            "rejected": 0,
            "rejected_future": 0,
            "files": 0,
            "dropped_disk": 0,
            "disk_errors": 0,
            "duplicates": 0,
            "repaired_files": 0,
            "removed_files": 0,
            "bus_gaps": 0,
        }
        self.recent = RecentKeys()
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
            axis_start_m=settings.axis_start_m,
            axis_end_m=settings.axis_end_m,
            roadway=settings.roadway,
            site_name=settings.site,
            site_json=settings.site_json,
            site_source=settings.site_source,
            make_dir=False,  # an unwritable disk must not stop the start: see the docstring
        )
        #: Monotonic time of the next write attempt while the disk fails; None: disk fine.
        self.retry_at: float | None = None
        self._retry_s = DISK_RETRY_INITIAL_S

    @property
    def disk_ok(self) -> bool:
        return self.retry_at is None

    def on_message(self, key: str, msg: Message) -> None:
        """Bus callback: stamp the receive time and queue (never blocks)."""
        self._inbox.put((key, msg, self._clock_ns()))

    def on_miss(self, key: str, n: int) -> None:
        """Bus callback of the recovering subscription: ``n`` samples after ``key`` are lost
        (the publisher's cache no longer held them): recorded in the archive (queued)."""
        s = self.settings
        gap = BusGap(s.site, SERVICE, s.instance, key or keys.site_wildcard(s.site),
                     self._clock_ns(), n)  # fmt: skip
        self._inbox.put((key, gap, gap.t_ns))

    def _note_gap(self, gap: BusGap, log_ns: int) -> None:
        self.counters["bus_gaps"] += 1
        try:
            self.writer.note_gap(gap.metadata(), log_ns)
        except OSError as exc:
            self._disk_failed(exc, self.writer.abandon())

    def _write(self, key: str, msg: Message | BusGap, log_ns: int) -> None:
        if isinstance(msg, BusGap):
            self._note_gap(msg, log_ns)
            return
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
        ident = (key, t_ns) if isinstance(t_ns, int) else None
        if ident is not None and ident in self.recent:
            c["duplicates"] += 1  # a recovered copy of what is archived already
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
        if ident is not None:
            self.recent.add(ident, log_ns)
        if probe:
            self._disk_back()

    def recover_files(self) -> None:
        """At the start (before the worker): repair the files a killed archiver left without a
        footer and remember the (key, t_ns) of the last DEDUP_WINDOW_S of them."""
        reports = repair_dir(self.settings.dir)
        self.counters["repaired_files"] += sum(r.action == REPAIRED for r in reports)
        self.counters["removed_files"] += sum(r.action == REMOVED for r in reports)
        try:
            files = sorted(self.settings.dir.glob("*.mcap"))
        except OSError:
            return
        horizon = self._clock_ns() - self.recent.window_ns
        recent = [f for f in files if _mtime_ns(f) >= horizon]
        root = keys.ROOT + "/"
        for f in recent:
            for m in iter_file(f):
                if m.topic.startswith(root) and m.log_time_ns >= horizon:
                    self.recent.add((m.topic, m.t_ns), m.log_time_ns)
        if reports or recent:
            _log.info("archiver: %d file(s) repaired, %d removed; remembering %d recent "
                      "message(s) of %d file(s) to drop what is recovered twice",
                      self.counters["repaired_files"], self.counters["removed_files"],
                      len(self.recent), len(recent))  # fmt: skip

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

    def status(self) -> str:
        """Own Health status: "degraded" while the disk fails, else "ok"."""
        return "ok" if self.retry_at is None else "degraded"

    def health_counters(self) -> dict[str, int]:
        return {**self.counters, "on_disk": self.writer.messages_on_disk}

    def loop(self, stop: threading.Event) -> None:
        """The worker: archive what comes, tick the writer (chunk age, file age)."""
        while not stop.is_set():
            for item in self._inbox.take(TICK_S):
                self._write(*item)
            self._tick()

    def close(self) -> None:
        """At the stop: archive what is still queued, close the file (footer)."""
        for item in self._inbox.drain():
            self._write(*item)
        lost = self.writer.pending_messages
        try:
            self.writer.close()
        except OSError as exc:
            self._disk_failed(exc, lost)
        _log.info("archiver: closed %s; counters %s", self.writer.files[-1:], self.counters)

    def run(self, stop: threading.Event, loop: ServiceLoop | None = None,
            ready: Callable[[], None] | None = None) -> int:  # fmt: skip
        """Archive until ``stop`` is set (the loop's worker), then :meth:`close`. Returns the
        exit code (0, or EXIT_WORKER_FAILED). Without ``loop`` (tests), Health goes to the
        ``health`` callable of the constructor. ready: called once the loop runs."""
        if loop is not None:
            return loop.run(self.loop, status=lambda _now, _last: self.status(),
                            finish=self.close, ready=ready)  # fmt: skip
        s = self.settings
        own = ServiceLoop(SERVICE, s.site, s.instance, counters=self.health_counters,
                          health_interval_s=s.health_interval_s, stop=stop, clock=self.clock,
                          publish=self._health or (lambda _msg: None))  # fmt: skip
        with own.connect():
            return self.run(stop, own)


def _mtime_ns(path: Path) -> int:
    try:
        return path.stat().st_mtime_ns
    except OSError:
        return 0


def main(site: SiteConfig, *, stop: threading.Event | None = None,
         clock: Clock | None = None,
         ready: Callable[[Archiver], None] | None = None) -> int:  # fmt: skip
    """Run the archiver until SIGINT/SIGTERM (or ``stop``); returns the exit code (0, or
    EXIT_WORKER_FAILED when its loop kept crashing). ready: called with the running Archiver
    once it is subscribed and its loop runs (tests)."""
    settings = settings_from_site(site)
    clock = clock if clock is not None else SYSTEM_CLOCK
    archiver = Archiver(settings, clock_ns=clock.time_ns, monotonic=clock.monotonic)
    loop = ServiceLoop(SERVICE, settings.site, settings.instance,
                       counters=archiver.health_counters, clock=clock, stop=stop,
                       health_interval_s=settings.health_interval_s, metrics=site.metrics)  # fmt: skip
    with loop.connect(site.bus):
        # recovering (issue 22); what arrives meanwhile waits in the inbox
        loop.subscribe(keys.site_wildcard(settings.site), archiver.on_message, recover=True,
                       on_miss=archiver.on_miss, catch_up=True)  # fmt: skip
        _log.info("archiver: %s -> %s", keys.site_wildcard(settings.site), settings.dir)
        archiver.recover_files()
        return archiver.run(loop.stop, loop,
                            None if ready is None else lambda: ready(archiver))  # fmt: skip


def replay_main(
    site_config: SiteConfig,
    files: str | os.PathLike[str] | Iterable[str | os.PathLike[str]] | Sequence[str],
    speed: float | None = 1.0,
    *,
    site_check: bool = True,
    identity: str = "replay.main",
) -> ReplayStats:
    """Publish an archive on the bus of ``site_config`` (speed: 1.0 recorded pace, N faster,
    None as fast as possible). ``site_check``: refuse messages of another site (they would
    land on keys of a site this bus does not serve). ``identity``: the bus identity
    ({identity} of the site's TLS / user settings); the generated access control lets
    ``replay.<name>`` re-publish every kind but commands when the site names it in
    ``[bus.router] replayers``, and nothing otherwise. Returns the ReplayStats."""
    from roadtwin.bus import Bus, BusPublisher

    site = site_config.site.name
    with Bus(site_config.bus.for_identity(identity)) as bus:
        out = BusPublisher(bus)

        def publish(key: str, msg: Message) -> None:
            if site_check and keys.parse_key_full(key).site != site:
                raise RoadtwinError(f"replay: {key} is not of site {site!r}")
            out.put(key, msg)

        stats = replay(files, publish, speed)
    _log.info("replay: %s", stats.summary())
    return stats
