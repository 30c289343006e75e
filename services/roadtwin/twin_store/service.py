"""twin-store service: subscribe ``roadtwin/<site>/**``, feed a TwinStore, publish Health.

Threads: zenoh's callback threads only put ``(key, msg)`` on a queue (never block on the
database); the thread that runs :func:`main` owns the TwinStore and does every database and
spool call. SIGINT/SIGTERM (or the ``stop`` event) end the loop: the queue is drained, the store
flushed and closed, a final ``stopping`` Health is published, and the bus session is closed.
The loop runs under a :class:`~roadtwin.services.WorkerGuard` (a crash is logged with its
traceback, counted as ``worker_crashes`` and the loop restarted; too many and the service
exits EXIT_WORKER_FAILED), so the thread that owns the store is the guard's, and the thread of
:func:`main` waits for the stop and then closes the store.

Refused input: a message dated more than ``[site] max_ahead_s`` ahead of this host's clock is
counted as ``rejected_future`` and never stored (a Health from the future would otherwise hold
the latest-``t_ns`` health row until that time).

Health status: "ok" while the database takes rows; "degraded" while it is unreachable (rows go
to the spool and are backfilled later); "failed" while it refuses us for a reason a retry will
not cure (unknown MySQL database, access denied, a SQLite path that cannot be written: rows are
still spooled and the connection still retried, so fixing it is enough). The cause is logged as
an ERROR naming the database, when it starts and every BACKEND_DOWN_LOG_S while it lasts;
``backend_errors`` counts failed backend calls, ``backend_down_s`` is how long it has lasted.

Backend choice ([store] of the site file): ``url = "mysql://user@host:port/db"`` (password from
``password_file`` when the URL has none) -> MySQLBackend; an empty url -> SQLite at
``sqlite_path`` (default ``<var_dir>/roadtwin.sqlite3``). Migrations (and, on MySQL, the day
partitions) run with ``admin_url`` when the store section has one, else with ``url``.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit, urlunsplit

from roadtwin import keys
from roadtwin.config import SiteConfig
from roadtwin.errors import ConfigError, RoadtwinError
from roadtwin.messages import Health
from roadtwin.services import AheadGuard, WorkerGuard, stop_on_signals
from roadtwin.twin_store.backend import (
    NS_PER_DAY,
    Backend,
    BackendConfigError,
    BackendError,
    BackendUnavailableError,
    MySQLBackend,
    SQLiteBackend,
)
from roadtwin.twin_store.spool import Spool
from roadtwin.twin_store.store import BATCH_SIZE, FLUSH_INTERVAL_MS, TwinStore

_log = logging.getLogger(__name__)

SERVICE = "twin-store"
#: Health period when the site file gives none.
DEFAULT_HEALTH_INTERVAL_S = 5.0
#: Longest the loop waits for a message before running the store's periodic work.
TICK_S = 0.05
#: How often day partitions are extended ahead (MySQL).
PARTITION_CHECK_S = 3600.0
#: Days of partitions kept ready ahead of today.
PARTITION_DAYS_AHEAD = 3
#: While the database stays unusable, its cause is logged again this often (s).
BACKEND_DOWN_LOG_S = 60.0
#: Default of [site] max_ahead_s when the site config gives none (s).
DEFAULT_MAX_AHEAD_S = 5.0
#: Log one warning per this many messages refused as dated in the future (the first always).
FUTURE_LOG_EVERY = 1000


@dataclass(frozen=True)
class StoreSettings:
    """What the service needs, built from the site file by :func:`settings_from_site`."""

    site: str
    url: str
    admin_url: str
    sqlite_path: Path
    spool_dir: Path
    batch_size: int = BATCH_SIZE
    flush_interval_ms: int = FLUSH_INTERVAL_MS
    health_interval_s: float = DEFAULT_HEALTH_INTERVAL_S
    instance: str = "main"
    #: Days of time series kept in MySQL: older day partitions are dropped by the hourly
    #: maintenance (0: keep everything).
    retention_days: int = 0
    #: [site] max_ahead_s: messages dated further ahead of this host's clock are refused (s).
    max_ahead_s: float = DEFAULT_MAX_AHEAD_S


def _get(obj: Any, name: str, default: Any = None) -> Any:
    if obj is None:
        return default
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def _with_password(url: str, password_file: str) -> str:
    """Insert the password read from ``password_file`` into a mysql:// URL that has none."""
    if not url or not password_file:
        return url
    parts = urlsplit(url)
    if parts.password is not None:
        return url
    try:
        secret = Path(password_file).read_text("utf-8").strip()
    except OSError as exc:
        raise ConfigError(f"store.password_file {password_file}: {exc.strerror or exc}") from None
    user = parts.username or ""
    host = parts.hostname or ""
    netloc = f"{user}:{quote(secret, safe='')}@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))


def settings_from_site(site_config: Any) -> StoreSettings:
    """StoreSettings from the loaded site file ([site] name, [store], var_dir)."""
    site = _get(site_config, "site")
    name = _get(site, "name", site if isinstance(site, str) else None)
    if not isinstance(name, str):
        raise ConfigError("site.name missing")
    store = _get(site_config, "store")
    var_dir = Path(_get(site_config, "var_dir", None) or "./var")
    password_file = str(_get(store, "password_file", "") or "")
    url = _with_password(str(_get(store, "url", "") or ""), password_file)
    admin_url = _with_password(
        str(_get(store, "admin_url", "") or ""),
        str(_get(store, "admin_password_file", "") or ""),
    )
    return StoreSettings(
        site=keys.validate_id(name, "site.name"),
        url=url,
        admin_url=admin_url,
        sqlite_path=Path(_get(store, "sqlite_path", "") or var_dir / "roadtwin.sqlite3"),
        spool_dir=Path(_get(store, "spool_dir", "") or var_dir / "spool"),
        batch_size=int(_get(store, "batch_size", BATCH_SIZE)),
        flush_interval_ms=int(_get(store, "flush_interval_ms", FLUSH_INTERVAL_MS)),
        health_interval_s=float(_get(store, "health_interval_s", DEFAULT_HEALTH_INTERVAL_S)),
        instance=str(_get(store, "instance", "main") or "main"),
        retention_days=int(_get(store, "retention_days", 0) or 0),
        max_ahead_s=float(_get(site, "max_ahead_s", DEFAULT_MAX_AHEAD_S)),
    )


def describe_target(settings: StoreSettings) -> str:
    """The database named for a human (a MySQL URL without its password, or the SQLite file)."""
    if not settings.url:
        return f"SQLite {settings.sqlite_path}"
    parts = urlsplit(settings.url)
    host = (parts.hostname or "") + (f":{parts.port}" if parts.port else "")
    user = f"{parts.username}@" if parts.username else ""
    return f"MySQL {user}{host}{parts.path}"


class ReportedBackend(Backend):
    """Delegates to the real backend and remembers why it is unavailable (TwinStore only
    counts failures): :attr:`last_error` (None once a call succeeds), :attr:`errors`."""

    def __init__(self, inner: Backend, site: Any = None) -> None:
        """site: a SiteConfig whose geometry and shift calendar are written after every
        (re)connection's migrations (Backend.write_site), so the tables follow the site file."""
        self.inner = inner
        self.site = site
        self.dialect = inner.dialect
        self.last_error: BackendUnavailableError | None = None
        self.errors = 0

    def _call(self, fn: Callable[..., Any], *args: Any) -> Any:
        try:
            out = fn(*args)
        except BackendUnavailableError as exc:
            self.last_error = exc
            self.errors += 1
            raise
        self.last_error = None
        return out

    def open(self) -> None:
        self._call(self.inner.open)

    def apply_migrations(self) -> list[int]:
        applied = self._call(self.inner.apply_migrations)
        if self.site is not None:
            self._call(self.inner.write_site, self.site, time.time_ns())
        return applied  # type: ignore[no-any-return]

    def write_batch(self, table: str, rows: Any) -> int:
        return self._call(self.inner.write_batch, table, rows)  # type: ignore[no-any-return]

    def close(self) -> None:
        self.inner.close()


def make_backend(settings: StoreSettings) -> Backend:
    """MySQLBackend for a mysql:// url, else the embedded SQLite file."""
    if settings.url:
        return MySQLBackend(settings.url, admin_url=settings.admin_url or None)
    return SQLiteBackend(settings.sqlite_path)


def main(
    site_config: Any,
    *,
    stop: threading.Event | None = None,
    backend: Backend | None = None,
    bus: Any = None,
    ready: Callable[[TwinStore], None] | None = None,
) -> int:
    """Run twin-store until SIGINT/SIGTERM (or ``stop``). Returns the exit code: 0, or
    EXIT_WORKER_FAILED when its loop kept crashing.

    backend: override the one the site file names (tests); bus: an open Bus to use instead of
    opening one from ``site_config.bus`` (it is then not closed here); ready: called with the
    started TwinStore once subscribed.
    """
    settings = settings_from_site(site_config)
    stop = stop if stop is not None else threading.Event()
    be = backend if backend is not None else make_backend(settings)
    with stop_on_signals(stop, SERVICE):
        site = site_config if isinstance(site_config, SiteConfig) else None
        if bus is not None:
            return _serve(settings, be, bus, stop, ready, site)
        from roadtwin.bus import Bus  # imported here: the store itself needs no zenoh

        with Bus(_get(site_config, "bus"), stop=stop) as own_bus:
            return _serve(settings, be, own_bus, stop, ready, site)


def _health(
    settings: StoreSettings, status: str, started: float, counters: dict[str, int]
) -> Health:
    return Health(
        site=settings.site,
        service=SERVICE,
        instance=settings.instance,
        t_ns=time.time_ns(),
        status=status,
        uptime_s=max(0.0, time.monotonic() - started),
        counters=counters,
    )


class _Service:
    """The state of one running twin-store: the store, its inbox, counters and Health."""

    def __init__(self, settings: StoreSettings, backend: Backend, bus: Any,
                 site: Any = None) -> None:  # fmt: skip
        self.settings = settings
        self.bus = bus
        self.started = time.monotonic()
        self.inbox: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self.backend = ReportedBackend(backend, site)
        self.store = TwinStore(
            self.backend,
            Spool(settings.spool_dir),
            batch_size=settings.batch_size,
            flush_interval_ms=settings.flush_interval_ms,
        )
        self.ahead = AheadGuard(settings.max_ahead_s)
        self.rejected_future = 0
        self.down_since: float | None = None
        self.next_down_log = 0.0
        self.guard: WorkerGuard | None = None

    # -- intake (the loop thread) --------------------------------------------------------------

    def submit(self, msg: Any) -> None:
        t_ns = getattr(msg, "t_ns", None)
        if isinstance(t_ns, int) and self.ahead.refuses(t_ns):
            self.rejected_future += 1
            if self.rejected_future % FUTURE_LOG_EVERY == 1:
                _log.warning("%s: refused %s dated %.1f s ahead of this host's clock (> %s s; "
                             "%d refused so far)", SERVICE, type(msg).__name__,
                             (t_ns - time.time_ns()) / 1e9, self.settings.max_ahead_s,
                             self.rejected_future)  # fmt: skip
            return
        self.store.submit(msg)

    # -- health --------------------------------------------------------------------------------

    def counters(self) -> dict[str, int]:
        out = dict(self.store.counters())
        out["rejected_future"] = self.rejected_future
        out["backend_errors"] = self.backend.errors
        down = 0.0 if self.down_since is None else time.monotonic() - self.down_since
        out["backend_down_s"] = int(down)
        out["worker_crashes"] = self.guard.crashes if self.guard is not None else 0
        bus_counters = getattr(self.bus, "counters", {})
        out.update({f"bus.{k}": int(v) for k, v in dict(bus_counters).items()})
        return out

    def status(self) -> str:
        if self.store.backend_up:
            own = "ok"
        elif isinstance(self.backend.last_error, BackendConfigError):
            own = "failed"
        else:
            own = "degraded"
        return self.guard.status(own) if self.guard is not None else own

    def publish_health(self, status: str) -> None:
        try:
            self.bus.put(_health(self.settings, status, self.started, self.counters()))
        except RoadtwinError as exc:  # a bus hiccup must not stop the store
            _log.warning("%s: health publish failed: %s", SERVICE, exc)

    def watch_backend(self) -> None:
        """Log (ERROR) why the database is unusable, when it starts and every
        BACKEND_DOWN_LOG_S; INFO when it is back."""
        now = time.monotonic()
        if self.store.backend_up:
            if self.down_since is not None:
                _log.info("%s: %s is back after %.0f s; backfilling the spool", SERVICE,
                          describe_target(self.settings), now - self.down_since)  # fmt: skip
                self.down_since = None
            return
        if self.down_since is None:
            self.down_since = now
            self.next_down_log = now
        if now >= self.next_down_log:
            self.next_down_log = now + BACKEND_DOWN_LOG_S
            err = self.backend.last_error
            human = "a human must fix this; " if isinstance(err, BackendConfigError) else ""
            _log.error("%s: cannot write to %s for %.0f s: %s; %srows are spooled to %s and "
                       "retried", SERVICE, describe_target(self.settings), now - self.down_since,
                       err if err is not None else "not connected", human,
                       self.settings.spool_dir)  # fmt: skip

    # -- the loop (run by the WorkerGuard) -----------------------------------------------------

    def loop(self, stop: threading.Event) -> None:
        settings = self.settings
        next_partition_check = 0.0
        next_health = time.monotonic() + settings.health_interval_s
        while not stop.is_set():
            try:
                _key, msg = self.inbox.get(timeout=TICK_S)
                self.submit(msg)
                while True:  # drain what is already queued before the periodic work
                    _key, msg = self.inbox.get_nowait()
                    self.submit(msg)
            except queue.Empty:
                pass
            self.store.tick()
            self.watch_backend()
            now = time.monotonic()
            inner = self.backend.inner
            if isinstance(inner, MySQLBackend) and self.store.backend_up:
                if now >= next_partition_check:
                    next_partition_check = now + PARTITION_CHECK_S
                    maintain_partitions(inner, time.time_ns(), settings.retention_days)
            if now >= next_health:
                next_health = now + settings.health_interval_s
                self.publish_health(self.status())


def _serve(
    settings: StoreSettings,
    backend: Backend,
    bus: Any,
    stop: threading.Event,
    ready: Callable[[TwinStore], None] | None,
    site: Any = None,
) -> int:
    svc = _Service(settings, backend, bus, site)
    store = svc.store
    store.start()
    svc.watch_backend()
    sub = bus.subscribe(keys.site_wildcard(settings.site), lambda k, m: svc.inbox.put((k, m)))
    _log.info("%s: subscribed %s; backend %s (%s)", SERVICE, sub.key_expr, backend.dialect,
              describe_target(settings))  # fmt: skip
    svc.publish_health("starting" if store.backend_up else svc.status())
    if ready is not None:
        ready(store)
    guard = svc.guard = WorkerGuard(f"{SERVICE} loop", svc.loop, stop)
    try:
        guard.start()
        while not stop.wait(TICK_S * 4):
            pass
        guard.join()
    finally:
        sub.close()
        while True:
            try:
                _key, msg = svc.inbox.get_nowait()
            except queue.Empty:
                break
            svc.submit(msg)
        # The last heartbeat is stored directly (our subscription is gone), then published.
        final = _health(settings, guard.status("stopping"), svc.started, svc.counters())
        store.submit(final)
        store.close()
        try:
            bus.put(final)
        except RoadtwinError as exc:
            _log.warning("%s: health publish failed: %s", SERVICE, exc)
        _log.info("%s: stopped; counters %s", SERVICE, store.counters())
    return guard.exit_code()


def maintain_partitions(backend: MySQLBackend, now_ns: int, retention_days: int) -> list[str]:
    """The hourly MySQL maintenance: day partitions PARTITION_DAYS_AHEAD ahead, and with
    retention_days > 0 the day partitions wholly older than now - retention_days dropped.

    A failure (MySQL away, no ALTER/DROP privilege) is logged and retried next hour: storing
    goes on. Returns the partitions dropped.
    """
    try:
        created = backend.ensure_day_partitions(now_ns, PARTITION_DAYS_AHEAD)
    except BackendError as exc:  # e.g. MySQL away or no ALTER privilege: keep storing
        _log.warning("%s: partition maintenance failed (retried in an hour): %s", SERVICE, exc)
        return []
    if created:
        _log.info("%s: created partitions %s", SERVICE, created)
    if retention_days <= 0:
        return []
    try:
        dropped = backend.drop_partitions_before(now_ns - retention_days * NS_PER_DAY)
    except BackendError as exc:
        _log.warning("%s: retention failed (retried in an hour): %s", SERVICE, exc)
        return []
    if dropped:
        _log.info("%s: retention %d days dropped %s", SERVICE, retention_days, dropped)
    return dropped
