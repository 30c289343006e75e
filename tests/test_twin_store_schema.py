"""The MySQL and SQLite dialects of schemas/sql create the same logical schema, and both match
the column lists the store writes (rows.TABLES)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from roadtwin.twin_store.backend import PEOPLE_TABLES, MySQLBackend, SQLiteBackend
from roadtwin.twin_store.migrations import DEFAULT_MIGRATIONS_ROOT, load_migrations
from roadtwin.twin_store.rows import TABLES, TIME_SERIES_TABLES
from twin_store_db import ScratchDb, scratch_database

pytestmark = pytest.mark.integration

Schema = dict[str, dict[str, object]]


@pytest.fixture(scope="module")
def db() -> Iterator[ScratchDb]:
    yield from scratch_database()


def mysql_schema(db: ScratchDb) -> Schema:
    be = MySQLBackend(db.url("roadtwin_store"), admin_url=db.url("roadtwin_migrator"))
    be.apply_migrations()
    cols = db.query(
        "SELECT c.table_name, c.column_name, c.is_nullable, c.column_key"
        " FROM information_schema.columns c JOIN information_schema.tables t"
        " ON t.table_schema = c.table_schema AND t.table_name = c.table_name"
        " WHERE c.table_schema = %s AND t.table_type = 'BASE TABLE'"
        " ORDER BY c.table_name, c.ordinal_position",
        (db.name,),
    )
    pk = db.query(
        "SELECT table_name, column_name FROM information_schema.statistics"
        " WHERE table_schema = %s AND index_name = 'PRIMARY' ORDER BY table_name, seq_in_index",
        (db.name,),
    )
    idx = db.query(
        "SELECT DISTINCT table_name, index_name FROM information_schema.statistics"
        " WHERE table_schema = %s AND index_name <> 'PRIMARY'",
        (db.name,),
    )
    out: Schema = {}
    for t, c, nullable, _ in cols:
        out.setdefault(str(t), {"columns": [], "pk": [], "indexes": set()})
        out[str(t)]["columns"].append((str(c), nullable == "YES"))  # type: ignore[attr-defined]
    for t, c in pk:
        out[str(t)]["pk"].append(str(c))  # type: ignore[attr-defined]
    for t, i in idx:
        out[str(t)]["indexes"].add(str(i))  # type: ignore[attr-defined]
    return out


def sqlite_schema(path: Path) -> Schema:
    be = SQLiteBackend(path)
    be.open()
    be.apply_migrations()
    con = be._c()
    out: Schema = {}
    names = [
        r[0]
        for r in con.execute(
            "SELECT name FROM sqlite_master WHERE type='table' AND name NOT LIKE 'sqlite_%'"
        )
    ]
    for t in names:
        info = con.execute(f"PRAGMA table_info({t})").fetchall()
        pk = [r[1] for r in sorted((r for r in info if r[5] > 0), key=lambda r: r[5])]
        indexes = {
            r[1] for r in con.execute(f"PRAGMA index_list({t})") if not r[1].startswith("sqlite_")
        }
        # A PRIMARY KEY column of SQLite is NOT NULL in the DDL here; PRAGMA notnull says so.
        out[t] = {"columns": [(r[1], r[3] == 0) for r in info], "pk": pk, "indexes": indexes}
    be.close()
    return out


def test_both_dialects_have_the_same_migration_versions() -> None:
    my = [(m.version, m.name) for m in load_migrations("mysql")]
    lite = [(m.version, m.name) for m in load_migrations("sqlite")]
    assert my == lite
    assert (DEFAULT_MIGRATIONS_ROOT / "mysql" / "0001_init.sql").is_file()


def test_mysql_and_sqlite_schemas_match(db: ScratchDb, tmp_path: Path) -> None:
    my = mysql_schema(db)
    lite = sqlite_schema(tmp_path / "s.sqlite")
    # alarm_event (0009): written by the dashboard's alarm store, not by twin-store
    assert set(my) == set(lite) == {*TABLES, *PEOPLE_TABLES, "schema_migrations", "alarm_event"}
    for table in my:
        assert my[table]["columns"] == lite[table]["columns"], table
        # MySQL partitions the time series on t_utc (0002), so t_utc ends their primary key.
        extra = ["t_utc"] if table in TIME_SERIES_TABLES else []
        assert my[table]["pk"] == lite[table]["pk"] + extra, table
        assert my[table]["indexes"] == lite[table]["indexes"], table


def test_schema_matches_the_rows_the_store_writes(db: ScratchDb) -> None:
    my = mysql_schema(db)
    for name, spec in TABLES.items():
        assert [c for c, _ in my[name]["columns"]] == list(spec.columns), name  # type: ignore[attr-defined]
        extra = ("t_utc",) if name in TIME_SERIES_TABLES else ()
        assert tuple(my[name]["pk"]) == spec.key + extra, name  # type: ignore[arg-type]
