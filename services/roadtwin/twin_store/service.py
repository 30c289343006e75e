"""twin-store service: subscribe ``roadtwin/<site>/**``, feed a TwinStore, publish Health.

Threads: zenoh's callback threads only put ``(key, msg)`` on a queue (never block on the
database); the thread that runs :func:`main` owns the TwinStore and does every database and
spool call. SIGINT/SIGTERM (or the ``stop`` event) end the loop: the queue is drained, the store
flushed and closed, a final ``stopping`` Health is published, and the bus session is closed.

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
from roadtwin.errors import ConfigError, RoadtwinError
from roadtwin.messages import Health
from roadtwin.services import stop_on_signals
from roadtwin.twin_store.backend import (
    NS_PER_DAY,
    Backend,
    BackendError,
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
    )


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
    """Run twin-store until SIGINT/SIGTERM (or ``stop``). Returns the exit code (0).

    backend: override the one the site file names (tests); bus: an open Bus to use instead of
    opening one from ``site_config.bus`` (it is then not closed here); ready: called with the
    started TwinStore once subscribed.
    """
    settings = settings_from_site(site_config)
    stop = stop if stop is not None else threading.Event()
    be = backend if backend is not None else make_backend(settings)
    with stop_on_signals(stop, SERVICE):
        if bus is not None:
            _serve(settings, be, bus, stop, ready)
            return 0
        from roadtwin.bus import Bus  # imported here: the store itself needs no zenoh

        with Bus(_get(site_config, "bus")) as own_bus:
            _serve(settings, be, own_bus, stop, ready)
    return 0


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


def _serve(
    settings: StoreSettings,
    backend: Backend,
    bus: Any,
    stop: threading.Event,
    ready: Callable[[TwinStore], None] | None,
) -> None:
    started = time.monotonic()
    inbox: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
    store = TwinStore(
        backend,
        Spool(settings.spool_dir),
        batch_size=settings.batch_size,
        flush_interval_ms=settings.flush_interval_ms,
    )

    def counters() -> dict[str, int]:
        out = dict(store.counters())
        bus_counters = getattr(bus, "counters", {})
        out.update({f"bus.{k}": int(v) for k, v in dict(bus_counters).items()})
        return out

    def publish_health(status: str) -> None:
        try:
            bus.put(_health(settings, status, started, counters()))
        except RoadtwinError as exc:  # a bus hiccup must not stop the store
            _log.warning("%s: health publish failed: %s", SERVICE, exc)

    store.start()
    next_partition_check = 0.0
    sub = bus.subscribe(keys.site_wildcard(settings.site), lambda k, m: inbox.put((k, m)))
    _log.info("%s: subscribed %s; backend %s", SERVICE, sub.key_expr, backend.dialect)
    publish_health("starting")
    next_health = time.monotonic() + settings.health_interval_s
    if ready is not None:
        ready(store)
    try:
        while not stop.is_set():
            try:
                _key, msg = inbox.get(timeout=TICK_S)
                store.submit(msg)
                while True:  # drain what is already queued before the periodic work
                    _key, msg = inbox.get_nowait()
                    store.submit(msg)
            except queue.Empty:
                pass
            store.tick()
            now = time.monotonic()
            if isinstance(backend, MySQLBackend) and now >= next_partition_check:
                next_partition_check = now + PARTITION_CHECK_S
                maintain_partitions(backend, time.time_ns(), settings.retention_days)
            if now >= next_health:
                next_health = now + settings.health_interval_s
                publish_health("ok" if store.backend_up else "degraded")
    finally:
        sub.close()
        while True:
            try:
                _key, msg = inbox.get_nowait()
            except queue.Empty:
                break
            store.submit(msg)
        # The last heartbeat is stored directly (our subscription is gone), then published.
        final = _health(settings, "stopping", started, counters())
        store.submit(final)
        store.close()
        try:
            bus.put(final)
        except RoadtwinError as exc:
            _log.warning("%s: health publish failed: %s", SERVICE, exc)
        _log.info("%s: stopped; counters %s", SERVICE, store.counters())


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
