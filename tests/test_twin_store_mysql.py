"""twin-store against the real MariaDB: migrations, idempotent writes, partitions, outages
through a TCP proxy (stop = MySQL gone), restart with a spool, and per-service privileges."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import pymysql
import pytest

from helpers import FakeClock
from roadtwin.messages import EXAMPLE_T_NS, Health, TagFix, examples
from roadtwin.twin_store.backend import (
    NS_PER_DAY,
    PEOPLE_TABLES,
    BackendUnavailableError,
    MySQLBackend,
    day_start_ns,
)
from roadtwin.twin_store.rows import TABLES, to_row
from roadtwin.twin_store.spool import Spool
from roadtwin.twin_store.store import TwinStore
from tcp_proxy import TcpProxy
from test_twin_store_unit import EXAMPLE_GAP
from twin_store_db import (
    HOST,
    PORT,
    ScratchDb,
    migration_files,
    migration_versions,
    scratch_database,
)

pytestmark = pytest.mark.integration

EX = examples()


@pytest.fixture(scope="module")
def db() -> Iterator[ScratchDb]:
    yield from scratch_database()


@pytest.fixture()
def fresh_db() -> Iterator[ScratchDb]:
    yield from scratch_database()


def fix(i: int, tag: str = "E") -> TagFix:
    return dataclasses.replace(EX[TagFix], tag=tag, seq=i, t_ns=EXAMPLE_T_NS + i * 10_000_000)


def backend(db: ScratchDb, port: int = PORT) -> MySQLBackend:
    """Writer account for rows, migrator account for DDL (the production split)."""
    return MySQLBackend(
        db.url("roadtwin_store", port),
        admin_url=db.url("roadtwin_migrator"),
        connect_timeout_s=2,
        io_timeout_s=5,
    )


def test_migrations_apply_once_and_are_recorded(fresh_db: ScratchDb) -> None:
    be = backend(fresh_db)
    be.open()
    assert be.apply_migrations() == migration_versions("mysql")
    assert be.apply_migrations() == []
    assert be.applied_versions() == migration_versions("mysql")
    be.close()
    be2 = backend(fresh_db)
    be2.open()
    assert be2.apply_migrations() == []  # a second start applies nothing
    be2.close()
    tables = {t for (t, _) in fresh_db.query("SHOW FULL TABLES WHERE Table_type = 'BASE TABLE'")}
    # alarm_event: created by migration 0009, written by the twin view (dashboard/alarms.py)
    assert tables == {*TABLES, *PEOPLE_TABLES, "alarm_event", "schema_migrations"}
    rows = fresh_db.query("SELECT * FROM schema_migrations ORDER BY version")
    recorded = [(v, n) for v, n, _ in rows]
    assert recorded == migration_files("mysql")  # every file of schemas/sql/mysql, in order
    assert recorded[:6] == [
        (1, "init"),
        (2, "people"),
        (3, "plc_sample_flags"),
        (4, "command_first_result"),
        (5, "health_history_time"),
        (6, "pose_sigma"),
    ]
    assert all(at is not None for _, _, at in rows)


def test_batch_rewrite_writes_no_duplicates(db: ScratchDb) -> None:
    be = backend(db)
    be.open()
    be.apply_migrations()
    rows = [to_row(fix(i, tag="D1"))[1] for i in range(50)]  # type: ignore[index]
    assert be.write_batch("tag_fix", rows) == 50
    assert be.write_batch("tag_fix", rows) == 0
    assert be.write_batch("tag_fix", [*rows[:10], to_row(fix(50, tag="D1"))[1]]) == 1  # type: ignore[index]
    be.close()
    assert db.query("SELECT COUNT(*) FROM tag_fix WHERE tag = 'D1'") == [(51,)]
    (row,) = db.query("SELECT x_m, t_utc, flags_json FROM tag_fix WHERE tag='D1' AND seq=0")
    assert row[0] == 1.25 and str(row[1]) == "2025-12-13 10:00:00.123456"
    assert row[2] == '["nlos_suspected"]'


def test_every_type_through_the_store_and_health_keeps_newest(
    db: ScratchDb, tmp_path: Path
) -> None:
    st = TwinStore(backend(db), Spool(tmp_path / "spool"), clock=FakeClock.ns())
    assert st.start()
    for msg in [*EX.values(), EXAMPLE_GAP]:  # every message type, and a span lost on the bus
        st.submit(msg)
    h = EX[Health]
    st.submit(dataclasses.replace(h, t_ns=h.t_ns + 5, status="stopping"))
    st.flush()
    st.submit(h)  # an older heartbeat replayed late
    st.close()
    for table in TABLES:
        assert db.count(table) >= 1, table
    assert db.query("SELECT status, t_ns FROM health WHERE service='locator' AND instance='E'") == [
        ("stopping", h.t_ns + 5)
    ]
    assert st.counters()["rejected"] == 0


def test_day_partitions_and_retention(fresh_db: ScratchDb) -> None:
    be = backend(fresh_db)
    be.open()
    be.apply_migrations()
    day0 = day_start_ns(EXAMPLE_T_NS)
    created = be.ensure_day_partitions(EXAMPLE_T_NS, days_ahead=2)
    assert len(created) == 3 * 3  # today + 2 ahead, for each of the 3 time-series tables
    assert be.ensure_day_partitions(EXAMPLE_T_NS, days_ahead=2) == []
    names = [n for n, _ in be.partitions("tag_fix")]
    assert names == ["p20251213", "p20251214", "p20251215", "pmax"]
    later = EXAMPLE_T_NS + 2 * NS_PER_DAY
    assert be.ensure_day_partitions(later, days_ahead=2) == [
        f"{t}.{p}"
        for t in ("tag_fix", "machine_pose", "plc_sample")
        for p in ("p20251216", "p20251217")
    ]
    old = to_row(fix(0))[1]  # type: ignore[index]
    new = to_row(dataclasses.replace(fix(1), t_ns=EXAMPLE_T_NS + NS_PER_DAY))[1]  # type: ignore[index]
    be.write_batch("tag_fix", [old, new])
    assert be.drop_partitions_before(day0 + NS_PER_DAY) == [
        f"{t}.p20251213" for t in ("tag_fix", "machine_pose", "plc_sample")
    ]
    be.close()
    assert fresh_db.query("SELECT seq FROM tag_fix") == [(1,)]


def test_hourly_maintenance_applies_the_sites_retention(fresh_db: ScratchDb) -> None:
    """[store] retention_days is carried out by the service's hourly maintenance."""
    from roadtwin.twin_store.service import maintain_partitions, settings_from_site

    site = {"site": {"name": "lab"}, "store": {"url": "mysql://x@h/db", "retention_days": 2}}
    assert settings_from_site(site).retention_days == 2
    be = backend(fresh_db)
    be.open()
    be.apply_migrations()
    assert maintain_partitions(be, EXAMPLE_T_NS, retention_days=2) == []  # nothing old yet
    be.write_batch("tag_fix", [to_row(fix(0))[1], to_row(  # type: ignore[index]
        dataclasses.replace(fix(1), t_ns=EXAMPLE_T_NS + 2 * NS_PER_DAY))[1]])  # type: ignore[index]  # fmt: skip
    three_days_on = EXAMPLE_T_NS + 3 * NS_PER_DAY
    assert maintain_partitions(be, three_days_on, retention_days=0) == []  # 0: keep all
    assert fresh_db.query("SELECT COUNT(*) FROM tag_fix") == [(2,)]
    dropped = maintain_partitions(be, three_days_on, retention_days=2)
    assert dropped == [f"{t}.p20251213" for t in ("tag_fix", "machine_pose", "plc_sample")]
    assert fresh_db.query("SELECT seq FROM tag_fix") == [(1,)]  # the day-2 row stays
    assert "p20251216" in [n for n, _ in be.partitions("tag_fix")]  # still made ahead
    be.close()


def test_outage_through_proxy_spools_and_backfills_all(db: ScratchDb, tmp_path: Path) -> None:
    clock = FakeClock.ns()
    with TcpProxy((HOST, PORT)) as proxy:
        st = TwinStore(
            backend(db, proxy.port),
            Spool(tmp_path / "spool"),
            batch_size=20,
            flush_interval_ms=50,
            retry_initial_ms=100,
            clock=clock,
        )
        assert st.start()
        for i in range(40):
            st.submit(fix(i, tag="P1"))
        assert st.counters()["written"] == 40
        proxy.stop()  # MySQL "goes away": the open connection is cut
        for i in range(40, 140):
            st.submit(fix(i, tag="P1"))
        clock.advance_ms(50)
        st.tick()
        c = st.counters()
        assert not st.backend_up
        assert c["spooled"] == 100 and c["spool_pending_rows"] == 100
        assert db.query("SELECT COUNT(*) FROM tag_fix WHERE tag='P1'") == [(40,)]
        clock.advance_ms(100)
        st.tick()  # retry due while still down: fails again, still spooled
        assert st.counters()["write_failures"] >= 2
        proxy.start()
        clock.advance_ms(60_000)
        st.tick()
        c = st.counters()
        assert st.backend_up and c["backfilled"] == 100 and c["spool_pending_rows"] == 0
        st.close()
    assert db.query("SELECT COUNT(*), MIN(seq), MAX(seq) FROM tag_fix WHERE tag='P1'") == [
        (140, 0, 139)
    ]
    assert c["accepted"] == c["written"] + c["backfilled"] == 140


def test_spool_survives_a_store_restart(db: ScratchDb, tmp_path: Path) -> None:
    spool_dir = tmp_path / "spool"
    proxy = TcpProxy((HOST, PORT))
    proxy.start()
    port = proxy.port
    proxy.stop()  # MySQL unreachable from the start
    st = TwinStore(backend(db, port), Spool(spool_dir), clock=FakeClock.ns())
    assert not st.start()
    for i in range(75):
        st.submit(fix(i, tag="R1"))
    st.close()  # cannot write: rows stay in the spool on disk
    assert st.counters()["spool_pending_rows"] == 75
    proxy2 = TcpProxy((HOST, PORT), port=port)
    with proxy2:
        st2 = TwinStore(backend(db, port), Spool(spool_dir), clock=FakeClock.ns())
        assert st2.counters()["spool_pending_rows"] == 75  # read back on start
        assert st2.start()
        st2.tick()
        st2.close()
    assert db.query("SELECT COUNT(*) FROM tag_fix WHERE tag='R1'") == [(75,)]
    assert st2.counters()["backfilled"] == 75 and not list(spool_dir.glob("seg-*"))


def test_unreachable_backend_raises_unavailable() -> None:
    proxy = TcpProxy((HOST, PORT))
    proxy.start()
    port = proxy.port
    proxy.stop()
    be = MySQLBackend(f"mysql://roadtwin_store:ci-store@{HOST}:{port}/x", connect_timeout_s=1)
    with pytest.raises(BackendUnavailableError):
        be.open()


def test_reader_cannot_write_and_writer_cannot_alter(db: ScratchDb) -> None:
    be = backend(db)
    be.open()
    be.apply_migrations()
    be.close()
    reader = pymysql.connect(
        host=HOST, port=PORT, user="roadtwin_reader", password="ci-reader", database=db.name
    )
    try:
        with reader.cursor() as cur:
            cur.execute("SELECT COUNT(*) FROM tag_fix")
            with pytest.raises(pymysql.err.OperationalError) as err:
                cur.execute(
                    "INSERT INTO health (site, service, instance, t_ns, t_utc, status, uptime_s,"
                    " counters_json) VALUES ('s','v','i',1,'2020-01-01','ok',1,'{}')"
                )
            assert err.value.args[0] == 1142  # ER_TABLEACCESS_DENIED_ERROR
    finally:
        reader.close()
    writer = pymysql.connect(
        host=HOST, port=PORT, user="roadtwin_store", password="ci-store", database=db.name
    )
    try:
        with writer.cursor() as cur:
            for ddl in ("DROP TABLE tag_fix", "CREATE TABLE x (a INT)", "DELETE FROM tag_fix"):
                with pytest.raises(pymysql.err.OperationalError) as err:
                    cur.execute(ddl)
                assert err.value.args[0] == 1142, ddl
    finally:
        writer.close()


def health_rows(*t_ns: int) -> list[dict[str, object]]:
    return [to_row(dataclasses.replace(EX[Health], t_ns=t))[1] for t in t_ns]  # type: ignore[misc]


def test_hourly_maintenance_keeps_health_history_for_its_days(fresh_db: ScratchDb) -> None:
    """[store] health_history_days: older history rows are deleted in chunks by the migrator
    account (the writer has no DELETE); the latest-row table `health` is untouched."""
    from roadtwin.twin_store import backend as backend_module
    from roadtwin.twin_store.service import settings_from_site

    site = {"site": {"name": "lab"}, "store": {"url": "mysql://x@h/db", "health_history_days": 2}}
    assert settings_from_site(site).health_history_days == 2
    assert settings_from_site({"site": {"name": "lab"}}).health_history_days == 30
    be = backend(fresh_db)
    be.open()
    be.apply_migrations()
    old = [EXAMPLE_T_NS + i * 1_000_000 for i in range(12)]
    be.write_batch("health", health_rows(*old, EXAMPLE_T_NS + 2 * NS_PER_DAY))
    assert fresh_db.query("SELECT COUNT(*) FROM health_history") == [(13,)]
    three_days_on = EXAMPLE_T_NS + 3 * NS_PER_DAY
    assert be.maintain(three_days_on, 0, health_history_days=0) == []  # 0: keep all
    chunk = backend_module.RETENTION_CHUNK_ROWS
    backend_module.RETENTION_CHUNK_ROWS = 5  # 12 old rows: chunks of 5, 5, 2
    try:
        assert be.maintain(three_days_on, 0, health_history_days=2) == ["health_history:12"]
    finally:
        backend_module.RETENTION_CHUNK_ROWS = chunk
    assert fresh_db.query("SELECT t_ns FROM health_history") == [(EXAMPLE_T_NS + 2 * NS_PER_DAY,)]
    assert fresh_db.query("SELECT t_ns FROM health") == [(EXAMPLE_T_NS + 2 * NS_PER_DAY,)]
    be.close()


def test_health_history_retention_without_delete_right_is_logged_and_storing_goes_on(
    fresh_db: ScratchDb, caplog: pytest.LogCaptureFixture
) -> None:
    """An admin account without DELETE (an older deploy/mysql/init.sql): a warning, no raise."""
    be = MySQLBackend(fresh_db.url("roadtwin_store"), connect_timeout_s=2, io_timeout_s=5)
    be.open()
    MySQLBackend(fresh_db.url("roadtwin_store"), admin_url=fresh_db.url("roadtwin_migrator"),
                 connect_timeout_s=2, io_timeout_s=5).apply_migrations()  # fmt: skip
    be.write_batch("health", health_rows(EXAMPLE_T_NS))
    with caplog.at_level("WARNING"):
        assert be.maintain(EXAMPLE_T_NS + 3 * NS_PER_DAY, 0, health_history_days=2) == []
    assert "health_history retention failed" in caplog.text and "DELETE" in caplog.text
    be.write_batch("health", health_rows(EXAMPLE_T_NS + 3 * NS_PER_DAY))
    assert fresh_db.query("SELECT COUNT(*) FROM health_history") == [(2,)]
    be.close()
