"""twin-store service: subscribe ``roadtwin/<site>/**``, feed a TwinStore, publish Health.

Threads: zenoh's callback threads only put ``(key, msg)`` on a queue (never block on the
database); the thread that runs :func:`main` owns the TwinStore and does every database and
spool call. SIGINT/SIGTERM (or the ``stop`` event) end the loop: the queue is drained, the store
flushed and closed, a final ``stopping`` Health is published, and the bus session is closed.
It runs in a :class:`~roadtwin.services.ServiceLoop`: the worker (under a WorkerGuard: a
crash is logged with its traceback, counted as ``worker_crashes`` and the worker restarted; too
many and the service exits EXIT_WORKER_FAILED) owns the store; the thread of :func:`main`
beats the Health and, at the stop, closes the store. The backend's periodic upkeep
(``Backend.maintain``: MySQL day partitions, retention of time series and of health_history)
runs hourly from the worker.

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
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from urllib.parse import quote, urlsplit, urlunsplit

from roadtwin import keys
from roadtwin.config import SiteConfig, SiteSection, StoreConfig
from roadtwin.errors import ConfigError, RoadtwinError
from roadtwin.messages import Health
from roadtwin.services import SYSTEM_CLOCK, AheadGuard, Clock, Inbox, ServiceLoop
from roadtwin.store.common import BusGap
from roadtwin.twin_store.backend import (
    MAINTENANCE_INTERVAL_S,
    Backend,
    BackendConfigError,
    BackendUnavailableError,
    MySQLBackend,
    SQLiteBackend,
)
from roadtwin.twin_store.spool import Spool
from roadtwin.twin_store.store import TwinStore

if TYPE_CHECKING:  # pragma: no cover - typing only
    from roadtwin.bus import Bus

_log = logging.getLogger(__name__)

SERVICE = "twin-store"
#: Longest the loop waits for a message before running the store's periodic work.
TICK_S = 0.05
#: While the database stays unusable, its cause is logged again this often (s).
BACKEND_DOWN_LOG_S = 60.0
#: Log one warning per this many messages refused as dated in the future (the first always).
FUTURE_LOG_EVERY = 1000


#: The [store] defaults, for settings built without a site file (tests, tools).
_STORE = StoreConfig()


@dataclass(frozen=True)
class StoreSettings:
    """What the service needs, built from the site file by :func:`settings_from_site`."""

    site: str
    url: str
    admin_url: str
    sqlite_path: Path
    spool_dir: Path
    batch_size: int = _STORE.batch_size
    flush_interval_ms: int = int(_STORE.flush_interval_ms)
    health_interval_s: float = _STORE.health_interval_s
    instance: str = _STORE.instance
    #: Days of time series kept: the hourly maintenance drops older MySQL day partitions and
    #: deletes older SQLite rows (0: keep everything).
    retention_days: int = _STORE.retention_days
    #: Days of health_history kept (the hourly maintenance deletes older rows; 0: keep all).
    health_history_days: int = _STORE.health_history_days
    #: [site] max_ahead_s: messages dated further ahead of this host's clock are refused (s).
    max_ahead_s: float = SiteSection.max_ahead_s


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
        batch_size=int(_get(store, "batch_size", _STORE.batch_size)),
        flush_interval_ms=int(_get(store, "flush_interval_ms", _STORE.flush_interval_ms)),
        health_interval_s=float(_get(store, "health_interval_s", _STORE.health_interval_s)),
        instance=str(_get(store, "instance", _STORE.instance) or _STORE.instance),
        retention_days=int(_get(store, "retention_days", _STORE.retention_days) or 0),
        health_history_days=int(
            _get(store, "health_history_days", _STORE.health_history_days) or 0
        ),
        max_ahead_s=float(_get(site, "max_ahead_s", SiteSection.max_ahead_s)),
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

    def maintain(self, now_ns: int, retention_days: int, health_history_days: int = 0) -> list[str]:
        return self.inner.maintain(now_ns, retention_days, health_history_days)

    def close(self) -> None:
        self.inner.close()


def make_backend(settings: StoreSettings) -> Backend:
    """MySQLBackend for a mysql:// url, else the embedded SQLite file."""
    if settings.url:
        return MySQLBackend(settings.url, admin_url=settings.admin_url or None)
    return SQLiteBackend(settings.sqlite_path)


def main(
    site: SiteConfig,
    *,
    stop: threading.Event | None = None,
    backend: Backend | None = None,
    bus: Bus | None = None,
    ready: Callable[[TwinStore], None] | None = None,
    clock: Clock | None = None,
) -> int:
    """Run twin-store until SIGINT/SIGTERM (or ``stop``). Returns the exit code: 0, or
    EXIT_WORKER_FAILED when its loop kept crashing.

    backend: override the one the site file names (tests); bus: an open Bus to use instead of
    opening one from ``site.bus`` (it is then not closed here); ready: called with the
    started TwinStore once subscribed.
    """
    settings = settings_from_site(site)
    be = backend if backend is not None else make_backend(settings)
    svc = _Service(settings, be, site if isinstance(site, SiteConfig) else None, clock)
    loop = ServiceLoop(SERVICE, settings.site, settings.instance, counters=svc.counters,
                       health_interval_s=settings.health_interval_s, stop=stop, clock=clock,
                       metrics=_get(site, "metrics"))  # fmt: skip
    with loop.connect(_get(site, "bus"), bus=bus):
        svc.store.start()
        svc.watch_backend()
        inbox = loop.inbox()
        # recovering: a restart gets what it missed from the publishers' caches; the
        # idempotent writes drop what was already stored (issue 22)
        wildcard = keys.site_wildcard(settings.site)

        def lost(key: str, n: int) -> None:  # on a zenoh thread: the worker stores it
            inbox.put(BusGap(settings.site, SERVICE, settings.instance, key or wildcard,
                             svc.clock.time_ns(), n))  # fmt: skip

        sub = loop.subscribe(wildcard, inbox, recover=True, on_miss=lost, catch_up=True)
        _log.info("%s: subscribed %s; backend %s (%s)", SERVICE, sub.key_expr, be.dialect,
                  describe_target(settings))  # fmt: skip
        return loop.run(
            svc.work(inbox),
            status=lambda _now, _last: svc.status(),
            first_status="starting" if svc.store.backend_up else svc.status(),
            ready=None if ready is None else lambda: ready(svc.store),
            finish=lambda: [svc.submit(m) for m in inbox.drain()],
            keep_final=svc.keep_final,
        )


def command_verifier(site: Any) -> Callable[[object], bool | None] | None:
    """A MachineCommand signature check with the operators' public keys of ``[plc.commands]
    operators_file`` (the documented canonical encoding, :mod:`roadtwin.commands.signing`: a
    neutral module), so machine_command says which rows authenticated; None when the file
    is not there (the column stays NULL until the collector's result says)."""
    path = _get(_get(_get(site, "plc"), "commands"), "operators_file", "")
    if not path:
        return None
    from roadtwin.commands.signing import load_operator_keys, verify

    try:
        keys_ = load_operator_keys(path)
    except RoadtwinError as exc:
        _log.warning("%s: operators file unreadable, commands not verified here: %s", SERVICE, exc)
        return None

    def check(msg: object) -> bool | None:
        key = keys_.get(str(getattr(msg, "key_id", "")))
        if key is None or key.operator != getattr(msg, "operator", None):
            return False
        try:
            return verify(msg, key.public_key)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            return False

    _log.info("%s: command signatures checked with %d operator key(s)", SERVICE, len(keys_))
    return check


class _Service:
    """The core of one running twin-store: the store, the future guard, the watch on the
    database and its counters. The worker thread owns the store until :meth:`finish`."""

    def __init__(self, settings: StoreSettings, backend: Backend, site: SiteConfig | None,
                 clock: Clock | None = None) -> None:  # fmt: skip
        self.settings = settings
        self.clock = clock if clock is not None else SYSTEM_CLOCK
        self.backend = ReportedBackend(backend, site)
        self.store = TwinStore(
            self.backend,
            Spool(settings.spool_dir),
            batch_size=settings.batch_size,
            flush_interval_ms=settings.flush_interval_ms,
            command_verifier=command_verifier(site),
        )
        self.ahead = AheadGuard(settings.max_ahead_s, self.clock.time_ns)
        self.rejected_future = 0
        self.down_since: float | None = None
        self.next_down_log = 0.0

    def submit(self, msg: Any) -> None:
        t_ns = getattr(msg, "t_ns", None)
        if isinstance(t_ns, int) and self.ahead.refuses(t_ns):
            self.rejected_future += 1
            if self.rejected_future % FUTURE_LOG_EVERY == 1:
                _log.warning("%s: refused %s dated %.1f s ahead of this host's clock (> %s s; "
                             "%d refused so far)", SERVICE, type(msg).__name__,
                             (t_ns - self.clock.time_ns()) / 1e9, self.settings.max_ahead_s,
                             self.rejected_future)  # fmt: skip
            return
        self.store.submit(msg)

    def counters(self) -> dict[str, int]:
        out = dict(self.store.counters())
        out["rejected_future"] = self.rejected_future
        out["backend_errors"] = self.backend.errors
        down = 0.0 if self.down_since is None else self.clock.monotonic() - self.down_since
        out["backend_down_s"] = int(down)
        return out

    def status(self) -> str:
        if self.store.backend_up:
            return "ok"
        if isinstance(self.backend.last_error, BackendConfigError):
            return "failed"
        return "degraded"

    def watch_backend(self) -> None:
        """Log (ERROR) why the database is unusable, when it starts and every
        BACKEND_DOWN_LOG_S; INFO when it is back."""
        now = self.clock.monotonic()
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

    def work(self, inbox: Inbox[Any]) -> Callable[[threading.Event], None]:
        """The worker: store what comes, then the store's periodic work, every TICK_S."""

        def loop(stop: threading.Event) -> None:
            next_maintenance = 0.0
            while not stop.is_set():
                for msg in inbox.take(TICK_S):
                    self.submit(msg)
                self.store.tick()
                self.watch_backend()
                now = self.clock.monotonic()
                if self.store.backend_up and now >= next_maintenance:
                    next_maintenance = now + MAINTENANCE_INTERVAL_S
                    self.backend.maintain(self.clock.time_ns(), self.settings.retention_days,
                                          self.settings.health_history_days)  # fmt: skip

        return loop

    def keep_final(self, final: Health) -> None:
        """At the stop, after the last of the inbox: the final Health is stored directly (our
        subscription is gone); then flush and close."""
        self.store.submit(final)
        self.store.close()


def maintain_partitions(backend: MySQLBackend, now_ns: int, retention_days: int) -> list[str]:
    """The MySQL maintenance the service runs hourly (:meth:`MySQLBackend.maintain`)."""
    return backend.maintain(now_ns, retention_days)
