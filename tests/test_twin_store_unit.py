"""twin-store without MySQL: row mapping, the spool, TwinStore on the in-memory double, SQLite."""

from __future__ import annotations

import dataclasses
import json
import sqlite3
from pathlib import Path

import pytest

from helpers import FakeClock
from roadtwin import keys
from roadtwin.errors import InputError
from roadtwin.messages import (
    EXAMPLE_T_NS,
    CommandResult,
    Health,
    MachineCommand,
    MachinePose,
    PlcSample,
    TagFix,
    TdoaFrame,
    examples,
)
from roadtwin.store.common import BusGap
from roadtwin.twin_store.backend import MemoryBackend, SQLiteBackend
from roadtwin.twin_store.rows import TABLES, t_utc_text, to_row
from roadtwin.twin_store.spool import Spool
from roadtwin.twin_store.store import TwinStore
from twin_store_db import migration_versions

EX = examples()
#: What the store records besides messages: a span its recovering subscriber lost (bus_gap).
EXAMPLE_GAP = BusGap("lab", "twin-store", "main", "roadtwin/lab/machine/RH1/pose", EXAMPLE_T_NS, 6)


def fix(i: int, tag: str = "E") -> TagFix:
    return dataclasses.replace(EX[TagFix], tag=tag, seq=i, t_ns=EXAMPLE_T_NS + i * 10_000_000)


# ------------------------------------------------------------------------------------- rows


def test_every_stored_example_maps_to_its_table_columns() -> None:
    expected = {
        TagFix: "tag_fix",
        MachinePose: "machine_pose",
        PlcSample: "plc_sample",
        MachineCommand: "machine_command",
        CommandResult: "command_result",
        Health: "health",
    }
    for cls, table in expected.items():
        mapped = to_row(EX[cls])
        assert mapped is not None
        name, row = mapped
        assert name == table
        assert set(row) == set(TABLES[table].columns)
    assert to_row(EX[TdoaFrame]) is None  # raw blinks live in the MCAP archive


def test_tag_fix_row_values() -> None:
    _, row = to_row(EX[TagFix])  # type: ignore[misc]
    assert row["t_ns"] == EXAMPLE_T_NS
    # 2025-12-13 10:00:00.123456789 UTC, floored to the microsecond.
    assert row["t_utc"] == "2025-12-13 10:00:00.123456"
    assert (row["cov_xx_m2"], row["cov_yz_m2"], row["cov_zz_m2"]) == (1e-4, -1e-6, 9e-4)
    assert row["filter_name"] == "mckf"
    assert json.loads(row["flags_json"]) == ["nlos_suspected"]


def test_t_utc_is_exact_integer_arithmetic() -> None:
    assert t_utc_text(0) == "1970-01-01 00:00:00.000000"
    assert t_utc_text(86_400 * 10**9 - 1) == "1970-01-01 23:59:59.999999"


@dataclasses.dataclass
class LooseFix:
    """A TagFix-shaped object that skipped validation (e.g. from another producer)."""

    SCHEMA_NAME = "roadtwin.TagFix"
    site: object = "lab"
    tag: object = "E"
    seq: object = 1
    t_ns: object = EXAMPLE_T_NS
    x_m: object = 1.0
    y_m: object = 2.0
    z_m: object = 3.0
    cov_m2: object = dataclasses.field(default_factory=lambda: [0.0] * 6)
    solver: object = "chan"
    filter: object = "kf"
    n_anchors: object = 4
    residual_m: object = 0.01
    flags: object = dataclasses.field(default_factory=list)


@pytest.mark.parametrize(
    "change",
    [
        {"x_m": float("nan")},
        {"t_ns": -1},
        {"t_ns": 1.5},
        {"tag": "x" * 65},
        {"site": ""},
        {"cov_m2": [0.0] * 5},
        {"flags": "nlos"},
        {"n_anchors": True},
    ],
)
def test_bad_field_raises_input_error(change: dict[str, object]) -> None:
    with pytest.raises(InputError):
        to_row(LooseFix(**change))


def test_quality_figures_that_are_not_finite_become_null() -> None:
    _, row = to_row(LooseFix(residual_m=float("inf")))  # type: ignore[misc]
    assert row["residual_m"] is None


# ------------------------------------------------------------------------------------ spool


def test_spool_survives_reopen_and_replays_in_order(tmp_path: Path) -> None:
    sp = Spool(tmp_path, segment_max_bytes=200)
    batches = [("tag_fix", [{"k": i, "v": i * 0.1}]) for i in range(10)]
    for t, rows in batches:
        sp.append(t, rows)
    sp.close()
    assert len(sp.segments()) > 1  # the small segment size forced rotation

    again = Spool(tmp_path)
    assert again.pending_rows == 10
    got = [(r.table, r.rows) for p in again.segments() for r in again.read(p)]
    assert got == batches
    for p in again.segments():
        again.remove(p)
    assert again.pending_rows == 0 and not again.has_pending


def test_spool_skips_torn_tail_and_keeps_corrupt_segment(tmp_path: Path) -> None:
    sp = Spool(tmp_path)
    sp.append("tag_fix", [{"k": 1}])
    sp.append("tag_fix", [{"k": 2}])
    sp.close()
    (seg,) = sp.segments()
    with open(seg, "ab") as fh:
        fh.write(b'{"table":"tag_fix","rows":[{"k":3')  # a crash mid-append
    again = Spool(tmp_path)
    assert [r.rows for r in again.read(seg)] == [[{"k": 1}], [{"k": 2}]]
    assert again.torn_lines == 1 and again.corrupt_lines == 0
    again.remove(seg)
    assert not again.segments()

    bad = Spool(tmp_path)
    bad.append("tag_fix", [{"k": 4}])
    bad.close()
    (seg2,) = bad.segments()
    seg2.write_bytes(b"not json\n" + seg2.read_bytes())
    recs = bad.read(seg2)
    assert [r.rows for r in recs] == [[{"k": 4}]]
    assert bad.corrupt_lines == 1
    bad.remove(seg2)
    assert seg2.with_name(seg2.name + ".corrupt").exists()  # kept for a human, not deleted


# ------------------------------------------------------------------------ store (in memory)


def make_store(tmp_path: Path, backend: MemoryBackend, clock: FakeClock, **kw: int) -> TwinStore:
    kw.setdefault("batch_size", 4)
    kw.setdefault("flush_interval_ms", 100)
    return TwinStore(backend, Spool(tmp_path / "spool"), clock=clock, **kw)


def test_batches_flush_on_size_and_on_interval(tmp_path: Path) -> None:
    be, clock = MemoryBackend(), FakeClock.ns()
    st = make_store(tmp_path, be, clock)
    assert st.start()
    for i in range(4):
        st.submit(fix(i))
    assert be.count("tag_fix") == 4 and be.batches == 1  # size-triggered
    st.submit(fix(4))
    st.tick()
    assert be.count("tag_fix") == 4  # not yet due
    clock.advance_ms(100)
    st.tick()
    assert be.count("tag_fix") == 5
    assert st.counters()["written"] == 5 and st.counters()["accepted"] == 5


def test_rewrite_counts_duplicates_and_stores_once(tmp_path: Path) -> None:
    be, clock = MemoryBackend(), FakeClock.ns()
    st = make_store(tmp_path, be, clock)
    st.start()
    for _ in range(2):
        for i in range(4):
            st.submit(fix(i))
    st.close()
    assert be.count("tag_fix") == 4
    c = st.counters()
    assert c["written"] == 8 and c["duplicates"] == 4


def test_malformed_message_and_payload_are_rejected_not_raised(tmp_path: Path) -> None:
    be, clock = MemoryBackend(), FakeClock.ns()
    st = make_store(tmp_path, be, clock)
    st.start()
    assert not st.submit(LooseFix(x_m=float("nan")))
    assert not st.submit(object())
    assert not st.submit_payload(keys.fix_key("lab", "E"), b'{"site": "lab"')
    assert not st.submit_payload("not/a/key", EX[TagFix].to_json())
    assert st.submit_payload(keys.fix_key("lab", "E"), EX[TagFix].to_json())
    assert not st.submit(EX[TdoaFrame])
    st.close()
    c = st.counters()
    assert (c["rejected"], c["accepted"], c["skipped"]) == (4, 1, 1)
    assert be.count("tag_fix") == 1


def test_outage_spools_then_backfills_everything_with_backoff(tmp_path: Path) -> None:
    be, clock = MemoryBackend(), FakeClock.ns()
    st = make_store(tmp_path, be, clock, retry_initial_ms=500)
    st.start()
    st.submit(fix(0))
    st.flush()
    be.available = False
    for i in range(1, 11):
        st.submit(fix(i))
    st.flush()
    assert not st.backend_up
    c = st.counters()
    assert c["spooled"] == 10 and c["spool_pending_rows"] == 10 and c["write_failures"] == 1
    be.available = True
    st.submit(fix(11))
    st.flush()  # retry not due yet: appended behind the spooled rows, order kept
    assert be.count("tag_fix") == 1
    clock.advance_ms(500)
    st.tick()
    assert be.count("tag_fix") == 12
    c = st.counters()
    assert c["backfilled"] == 11 and c["spool_pending_rows"] == 0 and c["spool_segments"] == 0
    assert st.backend_up


def test_backoff_doubles_between_failed_retries(tmp_path: Path) -> None:
    be, clock = MemoryBackend(), FakeClock.ns()
    be.available = False
    st = make_store(tmp_path, be, clock, retry_initial_ms=100, retry_max_ms=250)
    assert not st.start()  # first failure: retry in 100 ms
    st.submit(fix(0))
    st.flush()
    clock.advance_ms(99)
    st.tick()
    assert st.counters()["write_failures"] == 1
    clock.advance_ms(1)
    st.tick()  # due: fails again, next in 200 ms
    assert st.counters()["write_failures"] == 2
    clock.advance_ms(199)
    st.tick()
    assert st.counters()["write_failures"] == 2
    clock.advance_ms(1)
    st.tick()  # fails, next in min(400, 250) ms
    clock.advance_ms(250)
    st.tick()
    assert st.counters()["write_failures"] == 4
    be.available = True
    clock.advance_ms(250)
    st.tick()
    assert be.count("tag_fix") == 1 and st.counters()["spool_pending_rows"] == 0


def test_spool_survives_store_restart(tmp_path: Path) -> None:
    be, clock = MemoryBackend(), FakeClock.ns()
    be.available = False
    st = make_store(tmp_path, be, clock)
    st.start()
    for i in range(7):
        st.submit(fix(i))
    st.close()  # flushes into the spool; backend still down
    assert st.counters()["spool_pending_rows"] == 7
    be.available = True
    st2 = make_store(tmp_path, be, clock)
    assert st2.counters()["spool_pending_rows"] == 7
    st2.start()
    st2.tick()
    assert be.count("tag_fix") == 7
    assert st2.counters()["backfilled"] == 7 and st2.counters()["spool_pending_rows"] == 0
    st2.close()


def test_a_refused_row_is_isolated_from_its_batch(tmp_path: Path) -> None:
    be, clock = MemoryBackend(), FakeClock.ns()
    be.refuse = lambda table, row: row["seq"] == 2
    st = make_store(tmp_path, be, clock)
    st.start()
    for i in range(4):
        st.submit(fix(i))
    st.close()
    assert be.count("tag_fix") == 3
    assert st.counters()["db_rejected"] == 1 and st.counters()["written"] == 3


def test_health_keeps_the_newest(tmp_path: Path) -> None:
    be, clock = MemoryBackend(), FakeClock.ns()
    st = make_store(tmp_path, be, clock)
    st.start()
    h = EX[Health]
    st.submit(dataclasses.replace(h, t_ns=h.t_ns + 10, status="degraded"))
    st.flush()
    st.submit(h)  # older, arrives late (a replay): must not overwrite
    st.close()
    (row,) = be.tables["health"].values()
    assert row["status"] == "degraded"


# ----------------------------------------------------------------------------------- SQLite


def test_sqlite_maintenance_applies_both_retentions(tmp_path: Path) -> None:
    """SQLite, the embedded default: [store] retention_days deletes time series, and
    health_history_days the health history, each by its own horizon; `health` stays."""
    from roadtwin.twin_store import backend as backend_module

    day = backend_module.NS_PER_DAY
    db = tmp_path / "twin.sqlite"
    be = SQLiteBackend(db)
    be.open()
    be.apply_migrations()
    be.write_batch("tag_fix", [to_row(fix(0))[1], to_row(  # type: ignore[index]
        dataclasses.replace(fix(1), t_ns=EXAMPLE_T_NS + 5 * day))[1]])  # type: ignore[index]  # fmt: skip
    healths = [dataclasses.replace(EX[Health], t_ns=EXAMPLE_T_NS + i) for i in range(7)]
    healths.append(dataclasses.replace(EX[Health], t_ns=EXAMPLE_T_NS + 5 * day))
    be.write_batch("health", [to_row(h)[1] for h in healths])  # type: ignore[misc]
    now = EXAMPLE_T_NS + 6 * day
    assert be.maintain(now, 0, 0) == []
    chunk = backend_module.RETENTION_CHUNK_ROWS
    backend_module.RETENTION_CHUNK_ROWS = 3  # 7 old rows: chunks of 3, 3, 1
    try:
        assert be.maintain(now, 10, 2) == ["health_history:7"]  # no fix older than 10 days
        assert be.maintain(now, 3, 2) == ["time_series:1"]
    finally:
        backend_module.RETENTION_CHUNK_ROWS = chunk
    be.close()
    conn = sqlite3.connect(db)
    assert conn.execute("SELECT seq FROM tag_fix").fetchall() == [(1,)]
    assert conn.execute("SELECT t_ns FROM health_history").fetchall() == [(EXAMPLE_T_NS + 5 * day,)]
    assert conn.execute("SELECT t_ns FROM health").fetchall() == [(EXAMPLE_T_NS + 5 * day,)]
    conn.close()


def test_sqlite_migrations_idempotent_and_writes_deduplicated(tmp_path: Path) -> None:
    db = tmp_path / "twin.sqlite"
    be = SQLiteBackend(db)
    be.open()
    assert be.apply_migrations() == migration_versions("sqlite")
    assert be.apply_migrations() == []
    assert be.applied_versions() == migration_versions("sqlite")
    rows = [to_row(fix(i))[1] for i in range(5)]  # type: ignore[index]
    assert be.write_batch("tag_fix", rows) == 5
    assert be.write_batch("tag_fix", rows) == 0
    h = to_row(EX[Health])[1]  # type: ignore[index]
    newer = to_row(dataclasses.replace(EX[Health], t_ns=EXAMPLE_T_NS + 1, status="stopping"))[1]  # type: ignore[index]
    be.write_batch("health", [newer])
    be.write_batch("health", [h])
    be.close()
    con = sqlite3.connect(db)
    assert con.execute("SELECT COUNT(*) FROM tag_fix").fetchone() == (5,)
    assert con.execute("SELECT status FROM health").fetchall() == [("stopping",)]
    assert con.execute("PRAGMA journal_mode").fetchone() == ("wal",)
    con.close()
    again = SQLiteBackend(db)
    again.open()
    assert again.apply_migrations() == []
    again.close()


def test_sqlite_store_end_to_end_with_every_type(tmp_path: Path) -> None:
    be = SQLiteBackend(tmp_path / "twin.sqlite")
    st = TwinStore(be, Spool(tmp_path / "spool"), clock=FakeClock.ns())
    st.start()
    for msg in [*EX.values(), EXAMPLE_GAP]:  # every message type, and a span lost on the bus
        st.submit(msg)
    st.close()
    con = sqlite3.connect(tmp_path / "twin.sqlite")
    for table in TABLES:
        assert con.execute(f"SELECT COUNT(*) FROM {table}").fetchone() == (1,), table
    assert st.counters()["written"] == 7
