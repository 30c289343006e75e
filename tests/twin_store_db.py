"""Helpers for twin-store tests against the real MariaDB at 127.0.0.1:3306 (root, no password).

Each test module gets a database of its own, ``roadtwin_test_<random>``, dropped afterwards, and
the CI accounts of deploy/mysql/ci-init.sql (applied here, it is idempotent).
"""

from __future__ import annotations

import secrets
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pymysql

from roadtwin.twin_store.migrations import split_statements

HOST, PORT = "127.0.0.1", 3306
CI_INIT = Path(__file__).resolve().parents[1] / "deploy" / "mysql" / "ci-init.sql"
#: Passwords of the CI accounts (deploy/mysql/ci-init.sql).
CI_USERS = {
    "roadtwin_migrator": "ci-migrator",
    "roadtwin_store": "ci-store",
    "roadtwin_reader": "ci-reader",
    "roadtwin_grafana": "ci-grafana",
}


def root() -> pymysql.Connection:
    return pymysql.connect(host=HOST, port=PORT, user="root", password="", autocommit=True)


@dataclass(frozen=True)
class ScratchDb:
    name: str

    def url(self, user: str, port: int = PORT) -> str:
        return f"mysql://{user}:{CI_USERS[user]}@{HOST}:{port}/{self.name}"

    def query(self, sql: str, args: tuple[object, ...] = ()) -> list[tuple[object, ...]]:
        conn = root()
        try:
            with conn.cursor() as cur:
                cur.execute(f"USE `{self.name}`")
                cur.execute(sql, args)
                return list(cur.fetchall())
        finally:
            conn.close()

    def count(self, table: str) -> int:
        return int(self.query(f"SELECT COUNT(*) FROM {table}")[0][0])  # type: ignore[call-overload]


def apply_ci_init() -> None:
    conn = root()
    try:
        with conn.cursor() as cur:
            for stmt in split_statements(CI_INIT.read_text("utf-8")):
                cur.execute(stmt)
    finally:
        conn.close()


def scratch_database() -> Iterator[ScratchDb]:
    """Generator for a fixture: create the CI accounts and a fresh database, drop it after."""
    apply_ci_init()
    db = ScratchDb(f"roadtwin_test_{secrets.token_hex(6)}")
    conn = root()
    try:
        with conn.cursor() as cur:
            cur.execute(f"CREATE DATABASE `{db.name}` CHARACTER SET utf8mb4")
        yield db
    finally:
        with conn.cursor() as cur:
            cur.execute(f"DROP DATABASE IF EXISTS `{db.name}`")
        conn.close()


def migration_files(dialect: str) -> list[tuple[int, str]]:
    """(version, name) of every migration file of schemas/sql/<dialect>/ (``0006_pose_sigma.sql``
    -> (6, "pose_sigma")), in version order: what a fresh store must apply and record."""
    root = Path(__file__).resolve().parents[1] / "schemas" / "sql" / dialect
    out = []
    for f in sorted(root.glob("*.sql")):
        version, _, name = f.stem.partition("_")
        out.append((int(version), name))
    return sorted(out)


def migration_versions(dialect: str) -> list[int]:
    """The versions of migration_files(dialect)."""
    return [v for v, _ in migration_files(dialect)]
