"""History for the page's charts and trail: poses and PLC samples of a time range, from the store.

The store is twin-store's database ([store]: MySQL/MariaDB at ``url``, else the SQLite file at
``sqlite_path``), read with the same queries the stats jobs use (machine_pose, plc_sample; the
primary key (site, machine, t_ns) serves the range). Read-only: SQLite is opened ``mode=ro``;
on MySQL give the dashboard a SELECT-only account. A range holds at most ``max_rows`` rows;
each series is then thinned evenly to ``max_points`` (the newest point always kept).
A SQLite file that does not exist yet (no twin-store has written) is an empty history.
"""

from __future__ import annotations

import json
import sqlite3
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from roadtwin.errors import RoadtwinError

#: Rows one query reads at most (a bound on memory, whatever the range asked).
MAX_ROWS = 200_000

POSE_SQL = ("SELECT t_ns, x_m, y_m, z_m, heading_deg, pitch_deg, roll_deg, fit_rms_m, quality"
            " FROM machine_pose WHERE site = {p} AND machine = {p} AND t_ns >= {p}"
            " AND t_ns <= {p} ORDER BY t_ns DESC LIMIT {n}")  # fmt: skip
PLC_SQL = ("SELECT t_ns, values_json, quality FROM plc_sample WHERE site = {p} AND machine = {p}"
           " AND t_ns >= {p} AND t_ns <= {p} ORDER BY t_ns DESC LIMIT {n}")  # fmt: skip
POSE_COLUMNS = ("t_ns", "x_m", "y_m", "z_m", "heading_deg", "pitch_deg", "roll_deg",
                "fit_rms_m", "quality")  # fmt: skip


class HistoryError(RoadtwinError):
    """The store cannot be read."""


def thin(rows: list[Any], max_points: int) -> list[Any]:
    """At most ``max_points`` of ``rows`` (oldest first), evenly spaced, the last one kept."""
    n = len(rows)
    if n <= max_points:
        return rows
    step = n / max_points
    picked = [rows[int(i * step)] for i in range(max_points - 1)]
    return [*picked, rows[-1]]


@dataclass(frozen=True)
class History:
    pose: list[list[Any]]
    plc: list[list[Any]]
    available: bool

    def to_dict(self) -> dict[str, Any]:
        return {"pose_columns": list(POSE_COLUMNS), "pose": self.pose, "plc": self.plc,
                "available": self.available}  # fmt: skip


class HistoryReader:
    """Range queries on the site's store (SQLite path or MySQL URL with its password)."""

    def __init__(self, site: str, *, sqlite_path: str = "", mysql_url: str = "",
                 max_rows: int = MAX_ROWS) -> None:  # fmt: skip
        self.site = site
        self.sqlite_path = sqlite_path
        self.mysql_url = mysql_url
        self.max_rows = max_rows

    def read(self, machine: str, from_ns: int, to_ns: int, max_points: int) -> History:
        if self.mysql_url:
            return self._mysql(machine, from_ns, to_ns, max_points)
        return self._sqlite(machine, from_ns, to_ns, max_points)

    def _shape(self, pose_rows: list[Any], plc_rows: list[Any], max_points: int) -> History:
        pose = [[int(r[0]), *(None if v is None else float(v) for v in r[1:8]), str(r[8])]
                for r in reversed(pose_rows)]  # fmt: skip
        plc = []
        for t_ns, values_json, quality in reversed(plc_rows):
            values = json.loads(values_json)
            nums = {k: (float(v) if not isinstance(v, bool) else v) for k, v in values.items()
                    if isinstance(v, int | float)}  # fmt: skip
            plc.append([int(t_ns), nums, str(quality)])
        return History(thin(pose, max_points), thin(plc, max_points), True)

    def _sqlite(self, machine: str, from_ns: int, to_ns: int, max_points: int) -> History:
        path = Path(self.sqlite_path)
        if not path.exists():
            return History([], [], False)
        args = (self.site, machine, from_ns, to_ns)
        try:
            conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5.0)
        except sqlite3.Error as exc:
            raise HistoryError(f"sqlite {path}: {exc}") from None
        try:
            pose = conn.execute(POSE_SQL.format(p="?", n=self.max_rows), args).fetchall()
            plc = conn.execute(PLC_SQL.format(p="?", n=self.max_rows), args).fetchall()
        except sqlite3.OperationalError as exc:
            if "no such table" in str(exc):  # twin-store has not migrated it yet
                return History([], [], False)
            raise HistoryError(f"sqlite {path}: {exc}") from None
        finally:
            conn.close()
        return self._shape(pose, plc, max_points)

    def _mysql(self, machine: str, from_ns: int, to_ns: int, max_points: int) -> History:
        import pymysql

        from roadtwin.store.common import parse_mysql_url

        args = (self.site, machine, from_ns, to_ns)
        try:
            conn = pymysql.connect(**parse_mysql_url(self.mysql_url), charset="utf8mb4",  # type: ignore[arg-type]
                                   connect_timeout=5, read_timeout=10,
                                   init_command="SET time_zone = '+00:00'")  # fmt: skip
        except pymysql.err.MySQLError as exc:
            raise HistoryError(f"mysql: {exc}") from None
        try:
            with conn.cursor() as cur:
                cur.execute(POSE_SQL.format(p="%s", n=self.max_rows), args)
                pose = list(cur.fetchall())
                cur.execute(PLC_SQL.format(p="%s", n=self.max_rows), args)
                plc = list(cur.fetchall())
        except pymysql.err.MySQLError as exc:
            raise HistoryError(f"mysql: {exc}") from None
        finally:
            conn.close()
        return self._shape(pose, plc, max_points)


def reader_for(site: Any) -> HistoryReader:
    """The reader of a loaded site's [store] (the MySQL password from its password_file)."""
    from urllib.parse import quote, urlsplit, urlunsplit

    store = site.store
    url = store.url
    if url and store.password_file and urlsplit(url).password is None:
        try:
            secret = Path(store.password_file).read_text("utf-8").strip()
        except OSError as exc:
            raise HistoryError(f"store.password_file {store.password_file}: {exc}") from None
        parts = urlsplit(url)
        netloc = f"{parts.username or ''}:{quote(secret, safe='')}@{parts.hostname or ''}"
        netloc += f":{parts.port}" if parts.port else ""
        url = urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))
    return HistoryReader(site.name, sqlite_path=store.sqlite_path, mysql_url=url)
