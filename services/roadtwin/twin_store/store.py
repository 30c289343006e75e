"""TwinStore: batches accepted rows, writes them to a Backend, spools them while it is away.

The cycle (single-threaded; the service drives it from one worker thread):

- ``submit(msg)`` / ``submit_payload(key, payload)``: map to a row (rows.py); a bad message is
  counted as ``rejected`` and logged, never raised. A good one is ``accepted`` into the batch.
- ``tick()``: flush when ``batch_size`` rows are buffered or the oldest buffered row is
  ``flush_interval_ms`` old; then, if the spool holds rows and the retry time has come, backfill.
- flush: while the spool is empty and the backend is up, the batch goes to the backend
  (``written``). Otherwise (backend down, or older rows still spooled) it is appended to the spool
  (``spooled``), so rows reach the database in accepted order. A write failure marks the backend
  down and schedules a retry with exponential backoff (``RETRY_INITIAL_MS`` doubling to
  ``RETRY_MAX_MS``): one attempt per due retry, so an outage costs one connect timeout per
  backoff period, not one per batch.
- backfill: replays spool segments oldest first, removing each once all its batches are
  committed (``backfilled``). A replay cut short by a new outage re-sends the segment later;
  the idempotent writes make that harmless (``duplicates``).
- A batch the database refuses (BackendDataError) is re-sent row by row so one bad row is
  isolated and counted (``db_rejected``) and the others are written.
- ``close()`` flushes; rows that cannot be written stay in the spool for the next start.

Accepted rows are lost only if the process dies while they wait in the in-memory batch
(at most ``batch_size`` rows / ``flush_interval_ms``); once flushed they are in the database or
fsync'd in the spool.

The clock is injected (``clock() -> int`` ns, monotonic); it times batching and retries only.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from types import TracebackType

from roadtwin.errors import InputError, RoadtwinError
from roadtwin.twin_store.backend import Backend, BackendDataError, BackendUnavailableError
from roadtwin.twin_store.rows import TABLES, CommandVerifier, Row, to_row
from roadtwin.twin_store.spool import Spool

_logger = logging.getLogger(__name__)

#: Rows buffered before a flush.
BATCH_SIZE = 500
#: Longest a row waits in memory before a flush (bounds the loss on a hard crash).
FLUSH_INTERVAL_MS = 200
#: First retry delay after a backend failure, and the cap of its doubling.
RETRY_INITIAL_MS = 500
RETRY_MAX_MS = 30_000

_NS_PER_MS = 1_000_000

COUNTER_NAMES = (
    "accepted",  # rows mapped from good messages
    "rejected",  # malformed messages (decode or validation)
    "skipped",  # messages of types not stored (TdoaFrame)
    "written",  # rows committed by a live flush
    "spooled",  # rows appended to the spool
    "backfilled",  # spooled rows committed by a replay
    "duplicates",  # committed rows whose key was already stored (replays, re-sent messages)
    "db_rejected",  # rows the database refused (isolated from their batch)
    "write_failures",  # backend calls that raised BackendUnavailableError
    "migrations_applied",
)


class TwinStore:
    """Batching, idempotent writer with a disk spool (see the module docstring)."""

    def __init__(
        self,
        backend: Backend,
        spool: Spool,
        *,
        batch_size: int = BATCH_SIZE,
        flush_interval_ms: int = FLUSH_INTERVAL_MS,
        retry_initial_ms: int = RETRY_INITIAL_MS,
        retry_max_ms: int = RETRY_MAX_MS,
        clock: Callable[[], int] = time.monotonic_ns,
        command_verifier: CommandVerifier | None = None,
    ) -> None:
        if batch_size < 1 or flush_interval_ms < 0 or retry_initial_ms < 0:
            raise InputError("TwinStore", "batch_size >= 1, intervals >= 0 required")
        self.backend = backend
        self.spool = spool
        self.batch_size = batch_size
        self.flush_interval_ns = flush_interval_ms * _NS_PER_MS
        self.retry_initial_ns = retry_initial_ms * _NS_PER_MS
        self.retry_max_ns = max(retry_max_ms, retry_initial_ms) * _NS_PER_MS
        self._clock = clock
        #: marks which stored MachineCommands authenticated (rows.command_authentication)
        self.command_verifier = command_verifier
        self._buf: dict[str, list[Row]] = {t: [] for t in TABLES}
        self._buffered = 0
        self._oldest_ns: int | None = None
        self._up = False  # backend open and migrated
        self._retry_at_ns = 0
        self._backoff_ns = self.retry_initial_ns
        self._counters = dict.fromkeys(COUNTER_NAMES, 0)

    # -- life cycle ---------------------------------------------------------------------------

    def start(self) -> bool:
        """Open the backend and apply migrations; False (and retried by tick) if it is away."""
        return self._try_connect()

    def __enter__(self) -> TwinStore:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        """Flush the batch and try a last backfill; what cannot be written stays spooled."""
        self.flush()
        if self.spool.has_pending and self._backend_ready(force=True):
            self._backfill()
        self.spool.close()
        self.backend.close()
        self._up = False

    @property
    def backend_up(self) -> bool:
        return self._up

    def counters(self) -> dict[str, int]:
        """Counter snapshot (names in COUNTER_NAMES) plus buffered and spool figures."""
        out = dict(self._counters)
        out["buffered"] = self._buffered
        out["backend_up"] = int(self._up)
        out.update(self.spool.counters())
        return out

    # -- intake -------------------------------------------------------------------------------

    def submit(self, msg: object) -> bool:
        """Accept one message (True) or count it as rejected/skipped (False). Never raises
        for bad input."""
        try:
            mapped = to_row(msg, self.command_verifier)
        except InputError as exc:
            self._counters["rejected"] += 1
            _logger.warning("rejected message: %s", exc)
            return False
        if mapped is None:
            self._counters["skipped"] += 1
            return False
        table, row = mapped
        self._buf[table].append(row)
        self._buffered += 1
        if self._oldest_ns is None:
            self._oldest_ns = self._clock()
        self._counters["accepted"] += 1
        if self._buffered >= self.batch_size:
            self.flush()
        return True

    def submit_payload(self, key: str, payload: bytes) -> bool:
        """Decode a bus sample (key -> message type, JSON payload) and submit it."""
        try:
            from roadtwin import keys

            cls = keys.type_for_kind(keys.parse_key(key).kind)
            msg = cls.from_json(payload)  # type: ignore[attr-defined]
        except (RoadtwinError, ValueError, TypeError, KeyError) as exc:
            self._counters["rejected"] += 1
            _logger.warning("rejected payload on %s: %s", key, exc)
            return False
        return self.submit(msg)

    # -- the periodic work --------------------------------------------------------------------

    def tick(self) -> None:
        """Flush if due, then backfill the spool if the retry time has come."""
        now = self._clock()
        if self._oldest_ns is not None and now - self._oldest_ns >= self.flush_interval_ns:
            self.flush()
        if self.spool.has_pending and self._backend_ready():
            self._backfill()

    def flush(self) -> None:
        """Write (or spool) every buffered row now."""
        if not self._buffered:
            return
        batches = [(t, rows) for t, rows in self._buf.items() if rows]
        self._buf = {t: [] for t in TABLES}
        self._buffered = 0
        self._oldest_ns = None
        for i, (table, rows) in enumerate(batches):
            if self.spool.has_pending or not self._backend_ready():
                self._to_spool(batches[i:])
                break
            try:
                self._write(table, rows, "written")
            except BackendUnavailableError:
                self._to_spool(batches[i:])
                break
        if self.spool.has_pending and self._up:
            self._backfill()

    # -- internals ----------------------------------------------------------------------------

    def _to_spool(self, batches: list[tuple[str, list[Row]]]) -> None:
        for table, rows in batches:
            self.spool.append(table, rows)  # OSError (disk full) propagates: a real fault
            self._counters["spooled"] += len(rows)

    def _mark_down(self, exc: BaseException) -> None:
        if self._up:
            _logger.warning("backend unavailable, spooling: %s", exc)
        self._up = False
        self._counters["write_failures"] += 1
        self._retry_at_ns = self._clock() + self._backoff_ns
        self._backoff_ns = min(self._backoff_ns * 2, self.retry_max_ns)

    def _try_connect(self) -> bool:
        try:
            self.backend.close()
            self.backend.open()
            self._counters["migrations_applied"] += len(self.backend.apply_migrations())
        except BackendUnavailableError as exc:
            self._mark_down(exc)
            return False
        self._up = True
        self._backoff_ns = self.retry_initial_ns
        return True

    def _backend_ready(self, *, force: bool = False) -> bool:
        """Up, or reconnected now because the retry time has come (or ``force``)."""
        if self._up:
            return True
        if not force and self._clock() < self._retry_at_ns:
            return False
        return self._try_connect()

    def _write(self, table: str, rows: list[Row], counter: str) -> None:
        """Commit rows, isolating rows the database refuses; BackendUnavailableError propagates."""
        try:
            new = self.backend.write_batch(table, rows)
        except BackendUnavailableError as exc:
            self._mark_down(exc)
            raise
        except BackendDataError as exc:
            if len(rows) == 1:
                self._counters["db_rejected"] += 1
                _logger.error("database refused a %s row %r: %s", table, rows[0], exc)
                return
            for row in rows:
                self._write(table, [row], counter)
            return
        self._counters[counter] += len(rows)
        if TABLES[table].policy == "ignore":
            self._counters["duplicates"] += len(rows) - new

    def _backfill(self) -> None:
        """Replay spool segments oldest first; stop at the first outage."""
        self.spool.seal()
        for path in self.spool.segments():
            try:
                for rec in self.spool.read(path):
                    self._write(rec.table, rec.rows, "backfilled")
            except BackendUnavailableError:
                return
            self.spool.remove(path)
