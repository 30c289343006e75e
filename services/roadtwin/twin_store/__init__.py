"""twin-store: writes every roadtwin message to MySQL (or SQLite), batched and idempotent,
spooling to disk while the database is away so nothing accepted is lost.

Modules: ``rows`` (message -> row), ``migrations`` (schemas/sql loader), ``backend``
(MySQL, SQLite, in-memory), ``spool`` (disk spool), ``store`` (TwinStore), ``service`` (main).
"""

from roadtwin.twin_store.backend import (
    Backend,
    BackendDataError,
    BackendError,
    BackendUnavailableError,
    MemoryBackend,
    MySQLBackend,
    SQLiteBackend,
)
from roadtwin.twin_store.rows import TABLES, to_row
from roadtwin.twin_store.spool import Spool
from roadtwin.twin_store.store import TwinStore

__all__ = [
    "TABLES",
    "Backend",
    "BackendDataError",
    "BackendError",
    "BackendUnavailableError",
    "MemoryBackend",
    "MySQLBackend",
    "SQLiteBackend",
    "Spool",
    "TwinStore",
    "to_row",
]
