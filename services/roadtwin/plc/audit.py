"""The command audit of plc-collector: a local SQLite file, written before the PLC is.

Why local and first: a command must never be executed without its audit row, and a bus or
database outage must not lose one. So the collector commits the row (synchronous=FULL, WAL)
*before* it writes the node, and the PLC is written only when that commit succeeded
(``audit_unavailable`` otherwise); the outcome then updates the same row. A crash between the
two leaves the row ``pending``: the audit shows a command that may have reached the PLC. The
central database gets the same facts from the bus (the operator's MachineCommand and the
collector's CommandResult, stored by twin-store with its spool), so this file is the source
of truth and the database the shared view.

Tables:

- ``command_audit``: one row per command received (accepted or refused): who (operator,
  key_id, authenticated), what (machine, target, value, reason), when (t_ns the operator's,
  received_ns and decided_ns the collector's), the outcome (pending / executed / rejected /
  failed), the check that refused it, the detail, the value read back.
- ``command_reject_summary``: a flood, counted: per window (about a second), identity and
  check, how many refusals were not given a row of their own (the identity was past its
  ``reject_detail_per_s``), the first and last time, the last command id.
- ``seen_command``: the ids of authenticated, fresh commands (replay protection across
  restarts); ids dated before now - max_age are pruned (a command that old is refused as
  stale anyway), so the table stays bounded by the command rate x the window.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from pathlib import Path
from typing import Any

from roadtwin.errors import RoadtwinError
from roadtwin.messages import MachineCommand

SCHEMA = """
CREATE TABLE IF NOT EXISTS command_audit (
  seq            INTEGER PRIMARY KEY AUTOINCREMENT,
  received_ns    INTEGER NOT NULL,
  site           TEXT    NOT NULL,
  machine        TEXT    NOT NULL,
  command_id     TEXT    NOT NULL,
  t_ns           INTEGER NOT NULL,
  operator       TEXT    NOT NULL,
  key_id         TEXT    NOT NULL,
  authenticated  INTEGER NOT NULL,
  target         TEXT    NOT NULL,
  value_json     TEXT    NOT NULL,
  reason         TEXT    NOT NULL,
  outcome        TEXT    NOT NULL,
  check_name     TEXT    NOT NULL,
  detail         TEXT    NOT NULL,
  read_back_json TEXT,
  decided_ns     INTEGER
) STRICT;
CREATE INDEX IF NOT EXISTS ix_command_audit_id ON command_audit (command_id);
CREATE INDEX IF NOT EXISTS ix_command_audit_time ON command_audit (site, machine, received_ns);
CREATE TABLE IF NOT EXISTS seen_command (
  command_id TEXT    NOT NULL PRIMARY KEY,
  t_ns       INTEGER NOT NULL
) STRICT;
CREATE INDEX IF NOT EXISTS ix_seen_command_time ON seen_command (t_ns);
CREATE TABLE IF NOT EXISTS command_reject_summary (
  seq               INTEGER PRIMARY KEY AUTOINCREMENT,
  window_start_ns   INTEGER NOT NULL,
  window_end_ns     INTEGER NOT NULL,
  identity          TEXT    NOT NULL,
  authenticated     INTEGER NOT NULL,
  check_name        TEXT    NOT NULL,
  count             INTEGER NOT NULL,
  first_received_ns INTEGER NOT NULL,
  last_received_ns  INTEGER NOT NULL,
  last_command_id   TEXT    NOT NULL
) STRICT;
CREATE INDEX IF NOT EXISTS ix_command_reject_summary_time
  ON command_reject_summary (window_start_ns);
"""

#: Prune the seen ids once per this many recorded ones.
PRUNE_EVERY = 100


class AuditError(RoadtwinError):
    """The audit file cannot be written: no command is executed."""


class CommandAudit:
    """The audit file; thread-safe (one connection behind a lock)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")  # a committed audit row survives power loss
        self._db.executescript(SCHEMA)
        self._recorded = 0

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> CommandAudit:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _insert(self, cmd: MachineCommand, received_ns: int, authenticated: bool,
                outcome: str, check: str, detail: str, decided_ns: int | None) -> int:  # fmt: skip
        cur = self._db.execute(
            "INSERT INTO command_audit (received_ns, site, machine, command_id, t_ns, operator,"
            " key_id, authenticated, target, value_json, reason, outcome, check_name, detail,"
            " decided_ns) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (received_ns, cmd.site, cmd.machine, cmd.command_id, cmd.t_ns, cmd.operator,
             cmd.key_id, int(authenticated), cmd.target, json.dumps(cmd.value), cmd.reason,
             outcome, check, detail, decided_ns),
        )  # fmt: skip
        return int(cur.lastrowid or 0)

    def refused(self, cmd: MachineCommand, received_ns: int, authenticated: bool,
                check: str, detail: str) -> int:  # fmt: skip
        """A refusal that records no id (unauthenticated, stale, replayed): one row."""
        try:
            with self._lock:
                return self._insert(cmd, received_ns, authenticated, "rejected", check, detail,
                                    received_ns)  # fmt: skip
        except sqlite3.Error as exc:
            raise AuditError(f"audit {self.path}: {exc}") from None

    def refused_many(self, rows: list[tuple[MachineCommand, int, bool, str, str]]) -> None:
        """Refusals ``(cmd, received_ns, authenticated, check, detail)`` in one transaction
        (one commit for a batch: a flood costs no fsync per refusal)."""
        if not rows:
            return
        try:
            with self._lock:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    for cmd, received_ns, authenticated, check, detail in rows:
                        self._insert(cmd, received_ns, authenticated, "rejected", check, detail,
                                     received_ns)  # fmt: skip
                    self._db.execute("COMMIT")
                except BaseException:
                    self._db.execute("ROLLBACK")
                    raise
        except sqlite3.Error as exc:
            raise AuditError(f"audit {self.path}: {exc}") from None

    def summarise(self, rows: list[tuple[int, int, str, bool, str, int, int, int, str]]) -> None:
        """Counted refusals ``(window_start_ns, window_end_ns, identity, authenticated, check,
        count, first_received_ns, last_received_ns, last_command_id)``, one transaction."""
        if not rows:
            return
        try:
            with self._lock:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    self._db.executemany(
                        "INSERT INTO command_reject_summary (window_start_ns, window_end_ns,"
                        " identity, authenticated, check_name, count, first_received_ns,"
                        " last_received_ns, last_command_id) VALUES (?,?,?,?,?,?,?,?,?)",
                        [(a, b, c, int(d), e, f, g, h, i) for a, b, c, d, e, f, g, h, i in rows])
                    self._db.execute("COMMIT")
                except BaseException:
                    self._db.execute("ROLLBACK")
                    raise
        except sqlite3.Error as exc:
            raise AuditError(f"audit {self.path}: {exc}") from None

    def summaries(self) -> list[dict[str, Any]]:
        """Every counted-refusal row, oldest first."""
        with self._lock:
            cur = self._db.execute("SELECT * FROM command_reject_summary ORDER BY seq")
            names = [d[0] for d in cur.description]
            return [dict(zip(names, row, strict=True)) for row in cur.fetchall()]

    def first_sight(self, cmd: MachineCommand, received_ns: int,
                    prune_before_ns: int) -> int | None:  # fmt: skip
        """Record an authenticated command's id and its ``pending`` row in one transaction;
        None (and a ``replayed`` row) when the id was seen before."""
        try:
            with self._lock:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    seen = self._db.execute("SELECT 1 FROM seen_command WHERE command_id = ?",
                                            (cmd.command_id,)).fetchone()  # fmt: skip
                    if seen is not None:
                        self._insert(cmd, received_ns, True, "rejected", "replayed",
                                     f"command_id {cmd.command_id} already seen", received_ns)
                        self._db.execute("COMMIT")
                        return None
                    self._db.execute("INSERT INTO seen_command (command_id, t_ns) VALUES (?, ?)",
                                     (cmd.command_id, cmd.t_ns))  # fmt: skip
                    seq = self._insert(cmd, received_ns, True, "pending", "", "", None)
                    self._recorded += 1
                    if self._recorded % PRUNE_EVERY == 0:
                        self._db.execute("DELETE FROM seen_command WHERE t_ns < ?",
                                         (prune_before_ns,))  # fmt: skip
                    self._db.execute("COMMIT")
                    return seq
                except BaseException:
                    self._db.execute("ROLLBACK")
                    raise
        except sqlite3.Error as exc:
            raise AuditError(f"audit {self.path}: {exc}") from None

    def decide(self, seq: int, outcome: str, check: str, detail: str, decided_ns: int,
               read_back: Any = None) -> None:  # fmt: skip
        """The outcome of a pending row."""
        try:
            with self._lock:
                self._db.execute(
                    "UPDATE command_audit SET outcome = ?, check_name = ?, detail = ?,"
                    " read_back_json = ?, decided_ns = ? WHERE seq = ?",
                    (outcome, check, detail,
                     None if read_back is None else json.dumps(read_back), decided_ns, seq),
                )  # fmt: skip
        except sqlite3.Error as exc:
            raise AuditError(f"audit {self.path}: {exc}") from None

    def prune_seen(self, before_ns: int) -> int:
        with self._lock:
            return self._db.execute("DELETE FROM seen_command WHERE t_ns < ?",
                                    (before_ns,)).rowcount  # fmt: skip

    def rows(self) -> list[dict[str, Any]]:
        """Every audit row, oldest first (tests, `roadtwin` tools)."""
        with self._lock:
            cur = self._db.execute("SELECT * FROM command_audit ORDER BY seq")
            names = [d[0] for d in cur.description]
            return [dict(zip(names, row, strict=True)) for row in cur.fetchall()]


def read_rows(path: str | Path, table: str = "command_audit") -> list[dict[str, Any]]:
    """The rows of a table of an audit file (``command_audit``, ``command_reject_summary``),
    read-only (another process may be writing it)."""
    if table not in ("command_audit", "command_reject_summary"):
        raise ValueError(f"not an audit table: {table!r}")
    db = sqlite3.connect(f"file:{Path(path)}?mode=ro", uri=True)
    try:
        cur = db.execute(f"SELECT * FROM {table} ORDER BY seq")
        names = [d[0] for d in cur.description]
        return [dict(zip(names, row, strict=True)) for row in cur.fetchall()]
    finally:
        db.close()
