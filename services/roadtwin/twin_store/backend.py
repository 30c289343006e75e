"""Where rows go: an abstract :class:`Backend` and its MySQL, SQLite and in-memory forms.

Guarantees every backend gives (and tests check):

- ``write_batch(table, rows)`` is idempotent: writing the same rows again changes nothing
  (time series and the command audit keep the first row of a key; ``health`` keeps the row with
  the newest ``t_ns``). One batch is one transaction: all of it is committed or none.
- It raises :class:`BackendUnavailableError` when the database cannot be reached (the store then
  spools and retries) and :class:`BackendDataError` when the database refuses the rows
  themselves (retrying would fail again; the store isolates and rejects the bad row).
- ``apply_migrations()`` applies the versions of ``schemas/sql/<dialect>/`` missing from
  ``schema_migrations`` and returns them; a second call returns ``[]``.

Backends are not thread-safe: one thread (the store's) uses a backend.
"""

from __future__ import annotations

import abc
import datetime as _dt
import logging
import sqlite3
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

from roadtwin.errors import RoadtwinError
from roadtwin.store.common import (  # noqa: F401  (re-exported: their former home)
    MYSQL_TLS_FLAGS,
    MYSQL_TLS_PATHS,
    axis_of_site,
    parse_mysql_url,
)
from roadtwin.twin_store.migrations import load_migrations
from roadtwin.twin_store.rows import TABLES, TIME_SERIES_TABLES, Row, TableSpec, t_utc_text

_logger = logging.getLogger(__name__)

#: How often the twin-store runs Backend.maintain (s).
MAINTENANCE_INTERVAL_S = 3600.0
#: Days of MySQL day partitions kept ready ahead of today.
PARTITION_DAYS_AHEAD = 3
#: Rows deleted per transaction by row retention (health_history; SQLite's time series are
#: deleted in one transaction per maintenance).
RETENTION_CHUNK_ROWS = 5000

#: Seconds to wait for a TCP connect to MySQL before calling it unavailable.
MYSQL_CONNECT_TIMEOUT_S = 3
#: Seconds a MySQL read/write may block (a dead peer without RST must not hang the store).
MYSQL_IO_TIMEOUT_S = 10
#: Seconds to wait for the migration lock (another store migrating the same database).
MIGRATION_LOCK_TIMEOUT_S = 30
#: Name of the MySQL advisory lock held while migrating.
MIGRATION_LOCK_NAME = "roadtwin.schema_migrations"
#: ns per day (partition width).
NS_PER_DAY = 86_400 * 1_000_000_000

_EPOCH_DATE = _dt.date(1970, 1, 1)


class BackendError(RoadtwinError):
    """Root of the backend errors."""


class BackendUnavailableError(BackendError):
    """The database cannot be reached or the connection broke: retry later, rows are safe."""


class BackendConfigError(BackendUnavailableError):
    """Unavailable for a reason a retry will not cure by itself: an unknown MySQL database or
    a refused account, a SQLite path that cannot be created or written. The store still spools
    and retries (a human may fix it meanwhile), but the service reports it as "failed"."""


#: MySQL error codes of a BackendConfigError: access denied to the database (1044), access
#: denied for the user (1045), unknown database (1049).
MYSQL_CONFIG_ERRORS = frozenset({1044, 1045, 1049})


class BackendDataError(BackendError):
    """The database refused the rows (constraint, type, size): retrying the same rows fails."""


class Backend(abc.ABC):
    """A database the twin store writes to (see the module docstring for the guarantees)."""

    #: "mysql" | "sqlite" | "memory": the migrations directory used.
    dialect: str = ""

    @abc.abstractmethod
    def open(self) -> None:
        """Connect (raises BackendUnavailableError if the database cannot be reached)."""

    @abc.abstractmethod
    def apply_migrations(self) -> list[int]:
        """Apply missing migrations; return the versions applied now (``[]`` if none)."""

    @abc.abstractmethod
    def write_batch(self, table: str, rows: Sequence[Row]) -> int:
        """Write rows of one table in one transaction; return rows newly inserted (if known)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the connection; safe to call twice."""

    def write_site(self, site: object, now_ns: int) -> dict[str, int]:
        """Write the site file's geometry and shift calendar (the SITE_TABLES) in one
        transaction: rows upserted, anchors and tags no longer in the file kept with
        ``in_site_file = 0``. Returns rows written per table. The twin store calls it at start,
        after the migrations: ``backend.write_site(site, time.time_ns())``.
        """
        tables = site_rows(site, now_ns)
        self._write_site_tables(str(site.site.name), tables)  # type: ignore[attr-defined]
        return {t: len(r) for t, r in tables.items()}

    def _write_site_tables(self, site_name: str, tables: dict[str, list[Row]]) -> None:
        raise NotImplementedError

    def maintain(self, now_ns: int, retention_days: int, health_history_days: int = 0) -> list[str]:
        """The periodic upkeep the twin-store runs every MAINTENANCE_INTERVAL_S while the
        database is up: time series older than ``retention_days`` and health_history older than
        ``health_history_days`` removed (0: keep). Returns what it dropped, as
        ``table.partition`` or ``table:<rows>``. Nothing to do for the memory backend."""
        return []

    def __enter__(self) -> Backend:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# Tables for people (migration 0002): derived rows written with their source batch, and the
# site file's geometry and shift calendar.
# ---------------------------------------------------------------------------------------------

#: Every Health row is also kept in health_history (``health`` keeps the latest only).
HEALTH_HISTORY = TableSpec(
    "health_history",
    ("site", "service", "instance", "t_ns", "t_utc", "status", "uptime_s", "counters_json"),
    ("site", "service", "instance", "t_ns"),
)
#: Catalogue of PLC variable names seen per machine, with the unit their name ends in.
PLC_TAG = TableSpec(
    "plc_tag", ("site", "machine", "name", "unit", "first_t_ns"), ("site", "machine", "name")
)
SITE_INFO = TableSpec(
    "site_info",
    (
        "site", "frame", "description", "axis_x0_m", "axis_y0_m", "axis_z0_m", "axis_ux",
        "axis_uy", "axis_grade", "axis_heading_deg", "axis_source", "pose_gap_s", "timezone",
        "written_t_ns", "roadway_width_m", "roadway_height_m", "roadway_length_m",
    ),
    ("site",),
)  # fmt: skip
#: The roadway's floor centreline ([site.roadway] axis_m), point k at chainage_m (migration
#: 0011); points no longer in the site file kept with in_site_file = 0 (the writer has no
#: DELETE), as anchors and tags.
SITE_AXIS_POINT = TableSpec(
    "site_axis_point",
    ("site", "k", "x_m", "y_m", "z_m", "chainage_m", "in_site_file", "written_t_ns"),
    ("site", "k"),
)
SITE_ANCHOR = TableSpec(
    "site_anchor",
    ("site", "anchor", "x_m", "y_m", "z_m", "in_site_file", "written_t_ns"),
    ("site", "anchor"),
)
MACHINE_TAG = TableSpec(
    "machine_tag",
    ("site", "machine", "tag", "body_x_m", "body_y_m", "body_z_m", "in_site_file", "written_t_ns"),
    ("site", "machine", "tag"),
)
SHIFT_CALENDAR = TableSpec(
    "shift_calendar",
    (
        "site", "start_utc", "end_utc", "start_ns", "end_ns", "shift_date", "shift_name",
        "utc_offset_min",
    ),
    ("site", "start_utc"),
)  # fmt: skip
#: Tables of migration 0002 the store writes (besides rows.TABLES).
PEOPLE_TABLES: dict[str, TableSpec] = {
    t.name: t
    for t in (HEALTH_HISTORY, PLC_TAG, SITE_INFO, SITE_ANCHOR, MACHINE_TAG, SHIFT_CALENDAR,
              SITE_AXIS_POINT)
}
#: Site reference tables: rewritten from the site file at every start (upsert).
SITE_TABLES = ("site_info", "site_anchor", "machine_tag", "shift_calendar", "site_axis_point")

#: Unit of a PLC variable from the suffix of its name (PlcSample: "units are in the variable
#: names", e.g. cutter_current_a). Longest suffix first; no known suffix = "".
PLC_UNIT_SUFFIXES: tuple[tuple[str, str], ...] = (
    ("_mps2", "m/s²"), ("_mps", "m/s"), ("_mpm", "m/min"), ("_rpm", "rpm"), ("_kw", "kW"),
    ("_kpa", "kPa"), ("_mpa", "MPa"), ("_bar", "bar"), ("_deg", "°"), ("_degc", "°C"),
    ("_pct", "%"), ("_ppm", "ppm"), ("_lpm", "L/min"), ("_ms", "ms"), ("_mm", "mm"),
    ("_hz", "Hz"), ("_kv", "kV"), ("_m", "m"), ("_s", "s"), ("_a", "A"), ("_v", "V"),
    ("_c", "°C"),
)  # fmt: skip


def plc_unit(name: str) -> str:
    """Unit of a PLC variable from its name's suffix: ``cutter_current_a`` -> ``"A"``."""
    low = name.lower()
    for suffix, unit in sorted(PLC_UNIT_SUFFIXES, key=lambda su: -len(su[0])):
        if low.endswith(suffix) and len(low) > len(suffix):
            return unit
    return ""


def derived_rows(table: str, rows: Sequence[Row]) -> list[tuple[TableSpec, list[Row]]]:
    """Rows of the people tables that go with a batch of ``table`` (same transaction)."""
    import json

    if table == "health":
        return [(HEALTH_HISTORY, [{c: r[c] for c in HEALTH_HISTORY.columns} for r in rows])]
    if table == "plc_sample":
        seen: dict[tuple[object, object, str], Row] = {}
        for r in rows:
            for name in json.loads(str(r["values_json"])):
                k = (r["site"], r["machine"], name)
                if k not in seen:
                    seen[k] = {
                        "site": r["site"], "machine": r["machine"], "name": name,
                        "unit": plc_unit(name), "first_t_ns": r["t_ns"],
                    }  # fmt: skip
        return [(PLC_TAG, list(seen.values()))] if seen else []
    return []


def site_rows(site: object, now_ns: int) -> dict[str, list[Row]]:
    """Rows of site_info, site_anchor, machine_tag and shift_calendar from a SiteConfig.

    The calendar covers ``[shifts] calendar_days_back`` days before ``now_ns`` to
    ``calendar_days_ahead`` after.
    """
    sec = site.site  # type: ignore[attr-defined]
    shifts = site.shifts  # type: ignore[attr-defined]
    name = sec.name
    road = getattr(site, "roadway", None)
    info: Row = {
        "site": name, "frame": sec.frame, "description": sec.description,
        **axis_of_site(sec, road), "pose_gap_s": float(shifts.pose_gap_s),
        "timezone": shifts.timezone, "written_t_ns": now_ns,
    }  # fmt: skip
    anchors = [
        {"site": name, "anchor": a.id, "x_m": float(a.position_m[0]),
         "y_m": float(a.position_m[1]), "z_m": float(a.position_m[2]),
         "in_site_file": 1, "written_t_ns": now_ns}
        for a in site.anchors  # type: ignore[attr-defined]
    ]  # fmt: skip
    tags = [
        {"site": name, "machine": m.id, "tag": t, "body_x_m": float(p[0]),
         "body_y_m": float(p[1]), "body_z_m": float(p[2]), "in_site_file": 1,
         "written_t_ns": now_ns}
        for m in site.machines  # type: ignore[attr-defined]
        for t, p in m.tags.items()
    ]  # fmt: skip
    t0 = now_ns - shifts.calendar_days_back * NS_PER_DAY
    t1 = now_ns + shifts.calendar_days_ahead * NS_PER_DAY
    cal = [
        {"site": name, "start_utc": t_utc_text(s.start_ns), "end_utc": t_utc_text(s.end_ns),
         "start_ns": s.start_ns, "end_ns": s.end_ns, "shift_date": s.local_date,
         "shift_name": s.name, "utc_offset_min": s.utc_offset_min}
        for s in shifts.calendar(t0, t1)
    ]  # fmt: skip
    points = [] if road is None else [
        {"site": name, "k": k, "x_m": float(p[0]), "y_m": float(p[1]), "z_m": float(p[2]),
         "chainage_m": float(c), "in_site_file": 1, "written_t_ns": now_ns}
        for k, (p, c) in enumerate(zip(road.axis_m, road.cumulative_m, strict=True))
    ]  # fmt: skip
    return {"site_info": [info], "site_anchor": anchors, "machine_tag": tags,
            "shift_calendar": cal, "site_axis_point": points}  # fmt: skip


def _spec(table: str) -> TableSpec:
    if table not in TABLES:
        raise BackendDataError(f"unknown table {table!r}")
    return TABLES[table]


def _values(spec: TableSpec, rows: Sequence[Row]) -> list[tuple[object, ...]]:
    try:
        return [tuple(r[c] for c in spec.columns) for r in rows]
    except KeyError as exc:
        raise BackendDataError(f"{spec.name}: row without column {exc}") from None


def day_start_ns(t_ns: int) -> int:
    """ns of 00:00 UTC of the day containing t_ns."""
    return (t_ns // NS_PER_DAY) * NS_PER_DAY


def day_partition_name(upper_ns: int) -> str:
    """``pYYYYMMDD`` of the day partition whose exclusive upper bound is ``upper_ns``."""
    day = _EPOCH_DATE + _dt.timedelta(days=upper_ns // NS_PER_DAY - 1)
    return "p" + day.strftime("%Y%m%d")


# ---------------------------------------------------------------------------------------------
# MySQL / MariaDB
# ---------------------------------------------------------------------------------------------


def _mysql_ignore_sql(spec: TableSpec) -> str:
    cols = ", ".join(spec.columns)
    marks = ", ".join(["%s"] * len(spec.columns))
    k = spec.key[0]
    # A duplicate key is a no-op update: affected rows 0, so rowcount counts new rows only.
    return f"INSERT INTO {spec.name} ({cols}) VALUES ({marks}) ON DUPLICATE KEY UPDATE {k} = {k}"


def _mysql_latest_sql(spec: TableSpec) -> str:
    cols = ", ".join(spec.columns)
    marks = ", ".join(["%s"] * len(spec.columns))
    newer = "VALUES(t_ns) >= t_ns"
    # MySQL evaluates assignments left to right: t_ns must be assigned last, after the others
    # compared against the old t_ns.
    rest = [c for c in spec.columns if c not in spec.key and c != "t_ns"]
    sets = [f"{c} = IF({newer}, VALUES({c}), {c})" for c in rest]
    sets.append(f"t_ns = IF({newer}, VALUES(t_ns), t_ns)")
    return (
        f"INSERT INTO {spec.name} ({cols}) VALUES ({marks}) ON DUPLICATE KEY UPDATE "
        + ", ".join(sets)
    )


def _mysql_upsert_sql(spec: TableSpec) -> str:
    cols = ", ".join(spec.columns)
    marks = ", ".join(["%s"] * len(spec.columns))
    sets = ", ".join(f"{c} = VALUES({c})" for c in spec.columns if c not in spec.key)
    return f"INSERT INTO {spec.name} ({cols}) VALUES ({marks}) ON DUPLICATE KEY UPDATE {sets}"


def partition_bound_ns(description: str) -> int | None:
    """Upper bound (ns) of a day partition from information_schema's partition_description.

    Since migration 0002 the time series are partitioned on t_utc (RANGE COLUMNS), whose bound
    reads ``'2025-12-14 00:00:00'``; a bound in ns (0001, RANGE on t_ns) is read too.
    ``MAXVALUE`` -> None.
    """
    d = description.strip().strip("'")
    if d.isdigit():
        return int(d)
    try:
        t = _dt.datetime.strptime(d[:19], "%Y-%m-%d %H:%M:%S")
    except ValueError:
        return None
    return int((t - _dt.datetime(1970, 1, 1)).total_seconds()) * 1_000_000_000


def day_bound_text(upper_ns: int) -> str:
    """``'YYYY-MM-DD 00:00:00'``: the t_utc bound of the day partition ending at upper_ns."""
    return "'" + t_utc_text(upper_ns)[:19] + "'"


class MySQLBackend(Backend):
    """MariaDB/MySQL through pymysql: executemany batches, autocommit off, commit per batch.

    ``url`` is the writer's account (INSERT, SELECT, UPDATE). ``admin_url``, if given, is used
    for migrations and partition maintenance (CREATE, ALTER, DROP, INDEX); without it those use
    ``url`` too (development). The connection is re-opened on the next call after a failure.
    """

    dialect = "mysql"

    def __init__(
        self,
        url: str,
        *,
        admin_url: str | None = None,
        migrations_root: Path | None = None,
        connect_timeout_s: float = MYSQL_CONNECT_TIMEOUT_S,
        io_timeout_s: float = MYSQL_IO_TIMEOUT_S,
    ) -> None:
        self._args = parse_mysql_url(url)
        self._admin_args = parse_mysql_url(admin_url) if admin_url else self._args
        self._migrations_root = migrations_root
        self._timeouts = (connect_timeout_s, io_timeout_s)
        self._conn = None  # pymysql.Connection | None
        self.reconnects = 0

    @property
    def database(self) -> str:
        return str(self._args["database"])

    def _connect(self, args: dict[str, object]):  # -> pymysql.Connection
        import pymysql

        connect_s, io_s = self._timeouts
        try:
            return pymysql.connect(
                **args,
                autocommit=False,
                charset="utf8mb4",
                connect_timeout=connect_s,
                read_timeout=io_s,
                write_timeout=io_s,
                init_command="SET time_zone = '+00:00'",
            )
        except pymysql.err.OperationalError as exc:
            code = exc.args[0] if exc.args else None
            cls = BackendConfigError if code in MYSQL_CONFIG_ERRORS else BackendUnavailableError
            where = f"MySQL {args['host']}:{args['port']}/{args['database']}"
            raise cls(f"{where}: {exc}") from exc

    def open(self) -> None:
        if self._conn is None:
            self._conn = self._connect(self._args)

    def close(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:
                _logger.debug("MySQL close failed", exc_info=True)

    def _drop_broken(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:
                pass

    def write_batch(self, table: str, rows: Sequence[Row]) -> int:
        import pymysql

        spec = _spec(table)
        if not rows:
            return 0
        sql = _mysql_latest_sql(spec) if spec.policy == "latest" else _mysql_ignore_sql(spec)
        values = _values(spec, rows)
        if self._conn is None:
            self._conn = self._connect(self._args)
            self.reconnects += 1
        conn = self._conn
        try:
            with conn.cursor() as cur:
                cur.executemany(sql, values)
                n = cur.rowcount
                for dspec, drows in derived_rows(table, rows):
                    cur.executemany(_mysql_ignore_sql(dspec), _values(dspec, drows))
            conn.commit()
        except (pymysql.err.OperationalError, pymysql.err.InterfaceError, OSError) as exc:
            self._drop_broken()
            raise BackendUnavailableError(f"MySQL write to {table}: {exc}") from exc
        except (pymysql.err.DataError, pymysql.err.IntegrityError, pymysql.err.ProgrammingError,
                pymysql.err.NotSupportedError, ValueError, TypeError) as exc:  # fmt: skip
            try:
                conn.rollback()
            except pymysql.err.Error:
                self._drop_broken()
            raise BackendDataError(f"MySQL refused rows for {table}: {exc}") from exc
        return n if spec.policy == "ignore" else len(rows)

    def _write_site_tables(self, site_name: str, tables: dict[str, list[Row]]) -> None:
        import pymysql

        if self._conn is None:
            self._conn = self._connect(self._args)
        conn = self._conn
        try:
            with conn.cursor() as cur:
                for t in ("site_anchor", "machine_tag", "site_axis_point"):
                    cur.execute(f"UPDATE {t} SET in_site_file = 0 WHERE site = %s", (site_name,))
                for t, rows in tables.items():
                    if rows:
                        spec = PEOPLE_TABLES[t]
                        cur.executemany(_mysql_upsert_sql(spec), _values(spec, rows))
            conn.commit()
        except (pymysql.err.OperationalError, pymysql.err.InterfaceError, OSError) as exc:
            self._drop_broken()
            raise BackendUnavailableError(f"MySQL site tables: {exc}") from exc
        except pymysql.err.Error as exc:
            conn.rollback()
            raise BackendDataError(f"MySQL refused the site tables: {exc}") from exc

    # -- migrations and partitions (admin account) --------------------------------------------

    def _admin(self):  # -> pymysql.Connection
        return self._connect(self._admin_args)

    def apply_migrations(self) -> list[int]:
        import pymysql

        conn = self._admin()
        applied: list[int] = []
        try:
            with conn.cursor() as cur:
                cur.execute(
                    "SELECT GET_LOCK(%s, %s)", (MIGRATION_LOCK_NAME, MIGRATION_LOCK_TIMEOUT_S)
                )
                (got,) = cur.fetchone()
                if got != 1:
                    raise BackendUnavailableError("timed out waiting for the migration lock")
                cur.execute(
                    "CREATE TABLE IF NOT EXISTS schema_migrations ("
                    " version INT NOT NULL PRIMARY KEY,"
                    " name VARCHAR(255) NOT NULL,"
                    " applied_at DATETIME(6) NOT NULL"
                    ") ENGINE=InnoDB DEFAULT CHARSET=utf8mb4"
                )
                cur.execute("SELECT version FROM schema_migrations")
                done = {int(v) for (v,) in cur.fetchall()}
                for mig in load_migrations("mysql", self._migrations_root):
                    if mig.version in done:
                        continue
                    # MySQL DDL commits implicitly, so a migration is not atomic: each
                    # statement is written to be re-runnable (IF NOT EXISTS) instead.
                    for stmt in mig.statements:
                        cur.execute(stmt)
                    cur.execute(
                        "INSERT INTO schema_migrations (version, name, applied_at)"
                        " VALUES (%s, %s, UTC_TIMESTAMP(6))",
                        (mig.version, mig.name),
                    )
                    conn.commit()
                    applied.append(mig.version)
                    _logger.info("applied migration %04d_%s", mig.version, mig.name)
                cur.execute("SELECT RELEASE_LOCK(%s)", (MIGRATION_LOCK_NAME,))
        except pymysql.err.OperationalError as exc:
            raise BackendUnavailableError(f"MySQL migrations: {exc}") from exc
        finally:
            conn.close()
        return applied

    def applied_versions(self) -> list[int]:
        """Versions recorded in schema_migrations, ascending."""
        conn = self._admin()
        try:
            with conn.cursor() as cur:
                cur.execute("SELECT version FROM schema_migrations ORDER BY version")
                return [int(v) for (v,) in cur.fetchall()]
        finally:
            conn.close()

    def partitions(self, table: str) -> list[tuple[str, str]]:
        """(name, upper bound text) of the partitions of a table, in order."""
        conn = self._admin()
        try:
            with conn.cursor() as cur:
                cur.execute(
                    "SELECT partition_name, partition_description FROM information_schema.partitions"
                    " WHERE table_schema = %s AND table_name = %s ORDER BY partition_ordinal_position",
                    (self._admin_args["database"], table),
                )
                return [(str(n), str(d)) for n, d in cur.fetchall()]
        finally:
            conn.close()

    def maintain(self, now_ns: int, retention_days: int, health_history_days: int = 0) -> list[str]:
        """Day partitions PARTITION_DAYS_AHEAD ahead; with retention_days > 0 the day
        partitions wholly older than now - retention_days dropped; with health_history_days > 0
        the older health_history rows deleted (in chunks, so the writer is never held long).

        A failure (MySQL away, no ALTER/DROP/DELETE privilege) is logged and retried at the next
        maintenance: storing goes on. Returns what was dropped.
        """
        dropped: list[str] = []
        try:
            created = self.ensure_day_partitions(now_ns, PARTITION_DAYS_AHEAD)
        except BackendError as exc:  # e.g. MySQL away or no ALTER privilege: keep storing
            _logger.warning("partition maintenance failed (retried in an hour): %s", exc)
            created = None
        if created:
            _logger.info("created partitions %s", created)
        if retention_days > 0 and created is not None:
            try:
                parts = self.drop_partitions_before(now_ns - retention_days * NS_PER_DAY)
            except BackendError as exc:
                _logger.warning("retention failed (retried in an hour): %s", exc)
                parts = []
            if parts:
                _logger.info("retention %d days dropped %s", retention_days, parts)
            dropped += parts
        if health_history_days > 0:
            try:
                n = self.delete_health_history_before(now_ns - health_history_days * NS_PER_DAY)
            except BackendError as exc:
                _logger.warning("health_history retention failed (retried in an hour): %s", exc)
                n = 0
            if n:
                _logger.info("health_history: %d rows older than %d days deleted", n,
                             health_history_days)  # fmt: skip
                dropped.append(f"health_history:{n}")
        return dropped

    def delete_health_history_before(self, cutoff_ns: int) -> int:
        """Delete health_history rows with t_ns < ``cutoff_ns`` (admin account: the writer has
        no DELETE), RETENTION_CHUNK_ROWS per transaction so the writer is never held long
        (index ix_health_history_t_ns, migration 0005). Returns the rows deleted."""
        import pymysql

        total = 0
        conn = self._admin()
        try:
            while True:
                with conn.cursor() as cur:
                    n = cur.execute(
                        "DELETE FROM health_history WHERE t_ns < %s LIMIT %s",
                        (int(cutoff_ns), RETENTION_CHUNK_ROWS),
                    )
                conn.commit()
                total += n
                if n < RETENTION_CHUNK_ROWS:
                    return total
        except pymysql.err.Error as exc:
            raise BackendError(f"MySQL health_history retention: {exc}") from exc
        finally:
            conn.close()

    def ensure_day_partitions(self, now_ns: int, days_ahead: int = 3) -> list[str]:
        """Split ``pmax`` so that every UTC day up to ``days_ahead`` after now has a partition.

        Returns the partitions created. The first partition created also holds everything older
        (its lower bound is the previous partition, or nothing).
        """
        import pymysql

        try:
            return self._ensure_day_partitions(now_ns, days_ahead)
        except pymysql.err.Error as exc:
            raise BackendError(f"MySQL partition maintenance: {exc}") from exc

    def _ensure_day_partitions(self, now_ns: int, days_ahead: int) -> list[str]:
        created: list[str] = []
        today = day_start_ns(now_ns)
        wanted = [today + (k + 1) * NS_PER_DAY for k in range(days_ahead + 1)]
        for table in TIME_SERIES_TABLES:
            bounds = [partition_bound_ns(d) for _, d in self.partitions(table)]
            top = max((b for b in bounds if b is not None), default=-1)
            new = [u for u in wanted if u > top]
            if not new:
                continue
            defs = ", ".join(
                f"PARTITION {day_partition_name(u)} VALUES LESS THAN ({day_bound_text(u)})"
                for u in new
            )
            self._admin_exec(
                f"ALTER TABLE {table} REORGANIZE PARTITION pmax INTO"
                f" ({defs}, PARTITION pmax VALUES LESS THAN (MAXVALUE))"
            )
            created += [f"{table}.{day_partition_name(u)}" for u in new]
        return created

    def drop_partitions_before(self, cutoff_ns: int) -> list[str]:
        """Retention: drop day partitions whose rows are all older than ``cutoff_ns``."""
        import pymysql

        try:
            return self._drop_partitions_before(cutoff_ns)
        except pymysql.err.Error as exc:
            raise BackendError(f"MySQL retention: {exc}") from exc

    def _drop_partitions_before(self, cutoff_ns: int) -> list[str]:
        dropped: list[str] = []
        for table in TIME_SERIES_TABLES:
            old = [
                n
                for n, d in self.partitions(table)
                if (b := partition_bound_ns(d)) is not None and b <= cutoff_ns
            ]
            if old:
                self._admin_exec(f"ALTER TABLE {table} DROP PARTITION {', '.join(old)}")
                dropped += [f"{table}.{n}" for n in old]
        return dropped

    def _admin_exec(self, sql: str) -> None:
        import pymysql

        conn = self._admin()
        try:
            with conn.cursor() as cur:
                cur.execute(sql)
            conn.commit()
        except pymysql.err.OperationalError as exc:
            raise BackendUnavailableError(f"MySQL admin statement failed: {exc}") from exc
        finally:
            conn.close()


# ---------------------------------------------------------------------------------------------
# SQLite (embedded default)
# ---------------------------------------------------------------------------------------------


def _sqlite_sql(spec: TableSpec) -> str:
    cols = ", ".join(spec.columns)
    marks = ", ".join(["?"] * len(spec.columns))
    head = f"INSERT INTO {spec.name} ({cols}) VALUES ({marks}) "
    if spec.policy == "ignore":
        return head + "ON CONFLICT DO NOTHING"
    sets = ", ".join(f"{c} = excluded.{c}" for c in spec.columns if c not in spec.key)
    return (
        head + f"ON CONFLICT ({', '.join(spec.key)}) DO UPDATE SET {sets}"
        f" WHERE excluded.t_ns >= {spec.name}.t_ns"
    )


def _sqlite_unavailable(path: Path, exc: sqlite3.OperationalError) -> BackendUnavailableError:
    """A lock is transient; anything else at open (cannot open, read-only file, disk I/O
    error) will not cure itself: BackendConfigError."""
    cls = BackendUnavailableError if "locked" in str(exc) else BackendConfigError
    return cls(f"SQLite {path}: {exc}")


def _sqlite_upsert_sql(spec: TableSpec) -> str:
    cols = ", ".join(spec.columns)
    marks = ", ".join(["?"] * len(spec.columns))
    sets = ", ".join(f"{c} = excluded.{c}" for c in spec.columns if c not in spec.key)
    return (
        f"INSERT INTO {spec.name} ({cols}) VALUES ({marks}) "
        f"ON CONFLICT ({', '.join(spec.key)}) DO UPDATE SET {sets}"
    )


class SQLiteBackend(Backend):
    """A SQLite file (stdlib sqlite3) in WAL mode with ``synchronous=FULL``.

    FULL: a committed batch survives a power loss, which the "nothing lost" promise needs.
    Migrations are atomic here (SQLite DDL is transactional).
    """

    dialect = "sqlite"

    def __init__(self, path: str | Path, *, migrations_root: Path | None = None) -> None:
        self.path = Path(path)
        self._migrations_root = migrations_root
        self._conn: sqlite3.Connection | None = None

    def open(self) -> None:
        if self._conn is not None:
            return
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # a file where the directory should be, no permission, ...
            raise BackendConfigError(
                f"SQLite {self.path}: cannot create its directory: {exc}"
            ) from exc
        conn = None
        try:
            conn = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA busy_timeout=5000")
        except sqlite3.OperationalError as exc:  # cannot open / read-only: a human must act
            if conn is not None:
                conn.close()
            raise _sqlite_unavailable(self.path, exc) from exc
        except (sqlite3.Error, OSError) as exc:
            if conn is not None:
                conn.close()
            raise BackendUnavailableError(f"SQLite {self.path}: {exc}") from exc
        self._conn = conn

    def close(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()

    def _c(self) -> sqlite3.Connection:
        if self._conn is None:
            self.open()
        assert self._conn is not None
        return self._conn

    def apply_migrations(self) -> list[int]:
        try:
            return self._apply_migrations()
        except sqlite3.OperationalError as exc:  # e.g. a read-only file: not a crash
            raise _sqlite_unavailable(self.path, exc) from exc

    def _apply_migrations(self) -> list[int]:
        conn = self._c()
        conn.execute(
            "CREATE TABLE IF NOT EXISTS schema_migrations ("
            " version INTEGER NOT NULL PRIMARY KEY, name TEXT NOT NULL, applied_at TEXT NOT NULL)"
        )
        applied: list[int] = []
        for mig in load_migrations("sqlite", self._migrations_root):
            conn.execute("BEGIN IMMEDIATE")
            try:
                row = conn.execute(
                    "SELECT 1 FROM schema_migrations WHERE version = ?", (mig.version,)
                ).fetchone()
                if row is None:
                    for stmt in mig.statements:
                        conn.execute(stmt)
                    conn.execute(
                        "INSERT INTO schema_migrations (version, name, applied_at)"
                        " VALUES (?, ?, strftime('%Y-%m-%d %H:%M:%f', 'now'))",
                        (mig.version, mig.name),
                    )
                    applied.append(mig.version)
                conn.execute("COMMIT")
            except BaseException:
                conn.execute("ROLLBACK")
                raise
        return applied

    def applied_versions(self) -> list[int]:
        rows = self._c().execute("SELECT version FROM schema_migrations ORDER BY version")
        return [int(v) for (v,) in rows]

    def write_batch(self, table: str, rows: Sequence[Row]) -> int:
        spec = _spec(table)
        if not rows:
            return 0
        values = _values(spec, rows)
        try:
            conn = self._c()
        except BackendUnavailableError:
            raise
        before = conn.total_changes
        try:
            conn.execute("BEGIN IMMEDIATE")
            conn.executemany(_sqlite_sql(spec), values)
            new_rows = conn.total_changes - before
            for dspec, drows in derived_rows(table, rows):
                conn.executemany(_sqlite_sql(dspec), _values(dspec, drows))
            conn.execute("COMMIT")
        except (sqlite3.IntegrityError, sqlite3.InterfaceError, sqlite3.ProgrammingError) as exc:
            conn.execute("ROLLBACK")
            raise BackendDataError(f"SQLite refused rows for {table}: {exc}") from exc
        except sqlite3.Error as exc:  # disk full, locked, I/O error: transient
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise BackendUnavailableError(f"SQLite write to {table}: {exc}") from exc
        return new_rows if spec.policy == "ignore" else len(rows)

    def _write_site_tables(self, site_name: str, tables: dict[str, list[Row]]) -> None:
        conn = self._c()
        try:
            conn.execute("BEGIN IMMEDIATE")
            for t in ("site_anchor", "machine_tag", "site_axis_point"):
                conn.execute(f"UPDATE {t} SET in_site_file = 0 WHERE site = ?", (site_name,))
            for t, rows in tables.items():
                spec = PEOPLE_TABLES[t]
                conn.executemany(_sqlite_upsert_sql(spec), _values(spec, rows))
            conn.execute("COMMIT")
        except sqlite3.Error as exc:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            raise BackendUnavailableError(f"SQLite site tables: {exc}") from exc

    def maintain(self, now_ns: int, retention_days: int, health_history_days: int = 0) -> list[str]:
        """Retention: time series older than ``retention_days`` and health_history older than
        ``health_history_days`` deleted (0: keep). A failure (e.g. the database locked for longer
        than busy_timeout) is logged and retried at the next maintenance."""
        dropped: list[str] = []
        for days, what, delete in (
            (retention_days, "time series", self.delete_before),
            (health_history_days, "health_history", self.delete_health_history_before),
        ):
            if days <= 0:
                continue
            try:
                n = delete(now_ns - days * NS_PER_DAY)
            except sqlite3.Error as exc:
                _logger.warning("%s retention failed (retried in an hour): %s", what, exc)
                continue
            if n:
                _logger.info("%s: %d rows older than %d days deleted", what, n, days)
                dropped.append(f"{what.replace(' ', '_')}:{n}")
        return dropped

    def delete_health_history_before(self, cutoff_ns: int) -> int:
        """Delete health_history rows with t_ns < ``cutoff_ns``, RETENTION_CHUNK_ROWS per
        transaction (the writer waits at most one chunk)."""
        conn = self._c()
        total = 0
        while True:
            conn.execute("BEGIN IMMEDIATE")
            try:
                cur = conn.execute(
                    "DELETE FROM health_history WHERE rowid IN (SELECT rowid FROM health_history"
                    " WHERE t_ns < ? LIMIT ?)",
                    (int(cutoff_ns), RETENTION_CHUNK_ROWS),
                )
                conn.execute("COMMIT")
            except sqlite3.Error:
                conn.execute("ROLLBACK")
                raise
            total += cur.rowcount
            if cur.rowcount < RETENTION_CHUNK_ROWS:
                return total

    def delete_before(self, cutoff_ns: int) -> int:
        """Retention for SQLite: delete time-series rows older than ``cutoff_ns``."""
        conn = self._c()
        before = conn.total_changes
        conn.execute("BEGIN IMMEDIATE")
        for table in TIME_SERIES_TABLES:
            conn.execute(f"DELETE FROM {table} WHERE t_ns < ?", (cutoff_ns,))
        conn.execute("COMMIT")
        return conn.total_changes - before


# ---------------------------------------------------------------------------------------------
# In-memory double (unit tests)
# ---------------------------------------------------------------------------------------------


class MemoryBackend(Backend):
    """Dict tables with the same conflict policies; ``available = False`` simulates an outage.

    ``refuse`` is a predicate ``(table, row) -> bool``: a batch holding such a row raises
    BackendDataError (a row the database would refuse).
    """

    dialect = "memory"

    def __init__(self) -> None:
        self.tables: dict[str, dict[tuple[object, ...], Row]] = {
            t: {} for t in (*TABLES, *PEOPLE_TABLES)
        }
        self.available = True
        self.refuse = lambda table, row: False
        self.batches = 0
        self.migrated = False

    def open(self) -> None:
        if not self.available:
            raise BackendUnavailableError("memory backend is down")

    def apply_migrations(self) -> list[int]:
        self.open()
        if self.migrated:
            return []
        self.migrated = True
        return [1]

    def write_batch(self, table: str, rows: Sequence[Row]) -> int:
        spec = _spec(table)
        if not self.available:
            raise BackendUnavailableError("memory backend is down")
        if any(self.refuse(table, r) for r in rows):
            raise BackendDataError(f"{table}: refused row")
        _values(spec, rows)  # same missing-column check as the real backends
        store = self.tables[table]
        new = 0
        for r in rows:
            k = tuple(r[c] for c in spec.key)
            if k not in store:
                store[k] = dict(r)
                new += 1
            elif spec.policy == "latest" and int(r["t_ns"]) >= int(store[k]["t_ns"]):  # type: ignore[call-overload]
                store[k] = dict(r)
        for dspec, drows in derived_rows(table, rows):
            for r in drows:
                self.tables[dspec.name].setdefault(tuple(r[c] for c in dspec.key), dict(r))
        self.batches += 1
        return new if spec.policy == "ignore" else len(rows)

    def close(self) -> None:
        pass

    def _write_site_tables(self, site_name: str, tables: dict[str, list[Row]]) -> None:
        self.open()
        for t in ("site_anchor", "machine_tag", "site_axis_point"):
            for r in self.tables[t].values():
                if r["site"] == site_name:
                    r["in_site_file"] = 0
        for t, rows in tables.items():
            spec = PEOPLE_TABLES[t]
            for r in rows:
                self.tables[t][tuple(r[c] for c in spec.key)] = dict(r)

    def count(self, table: str) -> int:
        return len(self.tables[table])
