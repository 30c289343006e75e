"""A span lost on the bus on the record (issue 22): twin-store's BusGap rows in bus_gap, read
through v_bus_gap and the Grafana "Bus samples lost" panel (its SQL expanded as Grafana
does), on SQLite and on MariaDB."""

from __future__ import annotations

import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pytest

from grafana_macros import expand
from roadtwin.store.common import BusGap, t_utc_text
from roadtwin.twin_store.backend import Backend, MySQLBackend, SQLiteBackend
from roadtwin.twin_store.spool import Spool
from roadtwin.twin_store.store import TwinStore
from test_grafana_dashboards import dashboard, run_sql
from twin_store_db import ScratchDb, scratch_database

pytestmark = pytest.mark.integration

NS = 1_000_000_000
T0_NS = 1_797_000_000 * NS
GAPS = [BusGap("lab", "twin-store", "main", "roadtwin/lab/machine/RH1/pose", T0_NS, 6),
        BusGap("lab", "twin-store", "main", "roadtwin/lab/tag/E/fix", T0_NS + 5 * NS, 40),
        BusGap("other", "twin-store", "main", "roadtwin/other/tag/E/fix", T0_NS, 3)]


@pytest.fixture(scope="module")
def mysql() -> Iterator[ScratchDb]:
    yield from scratch_database()


def _store(backend: Backend, spool: Path) -> None:
    with TwinStore(backend, Spool(spool), batch_size=10, flush_interval_ms=0) as store:
        for gap in [*GAPS, GAPS[0]]:  # the same loss told twice is one row
            assert store.submit(gap)
        store.flush()


def test_bus_gaps_in_the_view_on_sqlite(tmp_path: Path) -> None:
    be = SQLiteBackend(tmp_path / "s.sqlite3")
    _store(be, tmp_path / "spool")
    con = sqlite3.connect(tmp_path / "s.sqlite3")
    rows = con.execute("SELECT site, service, instance, key_expr, time, t_ns, samples "
                       "FROM v_bus_gap ORDER BY site, t_ns").fetchall()  # fmt: skip
    con.close()
    assert rows == [(g.site, g.service, g.instance, g.key_expr, t_utc_text(g.t_ns), g.t_ns,
                     g.samples) for g in sorted(GAPS, key=lambda g: (g.site, g.t_ns))]  # fmt: skip


def test_the_grafana_panel_shows_the_site_s_gaps_on_mariadb(mysql: ScratchDb, tmp_path: Path) -> None:
    be = MySQLBackend(mysql.url("roadtwin_store"), admin_url=mysql.url("roadtwin_migrator"))
    be.open()
    be.apply_migrations()
    _store(be, tmp_path / "spool")
    (panel,) = [p for p in dashboard()["panels"] if p["title"] == "Bus samples lost"]
    sql = expand(panel["targets"][0]["rawSql"], {"site": "lab", "machine": "RH1"},
                 T0_NS // NS - 60, T0_NS // NS + 60)  # fmt: skip
    cols, got = run_sql(mysql, sql)
    assert cols == ["time", "service", "instance", "key_expr", "samples"]
    assert [(r[3], int(r[4])) for r in got] == [(GAPS[0].key_expr, 6), (GAPS[1].key_expr, 40)]
