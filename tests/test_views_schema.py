"""The views for people (migration 0002) exist with the same columns on MariaDB and SQLite and
give the same, hand-checkable values on a pipeline run (tests/stats_fixture.py)."""

from __future__ import annotations

import math
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pytest

from roadtwin.twin_store.backend import MySQLBackend, SQLiteBackend, plc_unit
from stats_fixture import (
    AXIS_END,
    AXIS_START,
    ESTOP_S,
    PLC_PERIOD_S,
    PipelineRun,
    build_run,
    store_run,
)
from twin_store_db import ScratchDb, scratch_database

pytestmark = pytest.mark.integration

VIEWS = (
    "v_pose", "v_pose_speed", "v_pose_gap", "v_tag_fix", "v_plc_value", "v_health_history",
    "v_freshness_service", "v_freshness_tag", "v_freshness_machine", "v_shift", "v_command",
    "v_command_shift", "v_alarm", "v_plc_outage", "v_bus_gap",
)  # fmt: skip


@pytest.fixture(scope="module")
def dbs(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[ScratchDb, sqlite3.Connection, PipelineRun]]:
    tmp = tmp_path_factory.mktemp("views")
    run = build_run(tmp)
    store_run(run, SQLiteBackend(tmp / "s.sqlite3"))
    for d in scratch_database():
        be = MySQLBackend(d.url("roadtwin_store"), admin_url=d.url("roadtwin_migrator"))
        store_run(run, be)
        be.close()
        lite = sqlite3.connect(tmp / "s.sqlite3")
        yield d, lite, run
        lite.close()


def both(dbs, sql: str) -> tuple[list[tuple[object, ...]], list[tuple[object, ...]]]:  # type: ignore[no-untyped-def]
    my, lite, _ = dbs
    return [tuple(r) for r in my.query(sql)], [tuple(r) for r in lite.execute(sql).fetchall()]


def test_same_views_and_columns(dbs) -> None:  # type: ignore[no-untyped-def]
    my, lite, _ = dbs
    for v in VIEWS:
        conn = my.query(f"SELECT column_name FROM information_schema.columns WHERE"
                        f" table_schema = '{my.name}' AND table_name = '{v}' ORDER BY ordinal_position")  # fmt: skip
        lite_cols = [r[1] for r in lite.execute(f"PRAGMA table_info({v})")]
        assert [c for (c,) in conn] == lite_cols, v
        assert lite_cols, v
    names = {n for (n,) in my.query(
        "SELECT table_name FROM information_schema.views WHERE table_schema = %s", (my.name,))}  # fmt: skip
    assert names == set(VIEWS)


def test_pose_axis_deviation_by_hand(dbs) -> None:  # type: ignore[no-untyped-def]
    """u = (10, 0.0)/10 (plan), grade = 0.2/10: lateral = y - 1.5, vertical = z - (0.7 + 0.02 x)."""
    sql = ("SELECT x_m, y_m, z_m, heading_deg, along_axis_m, lateral_dev_m, vertical_dev_m,"
           " heading_dev_deg, good FROM v_pose ORDER BY t_ns")  # fmt: skip
    my, lite = both(dbs, sql)
    assert len(my) == len(lite) > 300
    grade = (AXIS_END[2] - AXIS_START[2]) / (AXIS_END[0] - AXIS_START[0])
    for a, b in zip(my, lite, strict=True):
        x, y, z, h, s, lat, vert, hd, good = a
        assert good in (0, 1)
        assert (s, lat) == pytest.approx((x, y - AXIS_START[1]))
        assert vert == pytest.approx(z - (AXIS_START[2] + grade * x))
        assert hd == pytest.approx(h)  # axis heading 0
        assert a == pytest.approx(b)


def test_typed_plc_values(dbs) -> None:  # type: ignore[no-untyped-def]
    """A boolean counts as bool_value = 1 in both dialects (no JSON_VALUE trap)."""
    n_on = round((ESTOP_S[1] - ESTOP_S[0]) / PLC_PERIOD_S)
    my, lite = both(dbs, "SELECT COUNT(*) FROM v_plc_value WHERE name = 'estop' AND bool_value = 1")
    assert my == lite == [(n_on,)]
    my, lite = both(dbs, "SELECT name, unit FROM plc_tag ORDER BY name")
    assert my == lite and ("cutter_current_a", "A") in my and ("operating_mode", "") in my
    my, lite = both(
        dbs, "SELECT DISTINCT text_value FROM v_plc_value WHERE name = 'operating_mode'"
    )
    assert my == lite == [("auto",)]
    assert plc_unit("track_left_speed_mps") == "m/s" and plc_unit("fault_code") == ""


def test_plc_outage(dbs) -> None:  # type: ignore[no-untyped-def]
    """Issue 22: the fixture's outage (a bad sample without values, PLC_OUTAGE_S) is one row,
    ended by the next good sample, the same in both dialects."""
    my, lite = both(dbs, "SELECT start_ns, outage_s, flags_json FROM v_plc_outage")
    assert len(my) == len(lite) == 1
    assert my[0][0] == lite[0][0] and my[0][1] == pytest.approx(lite[0][1])
    assert 0 < my[0][1] <= PLC_PERIOD_S and "no_communication" in str(my[0][2])


def test_gaps_speed_commands_shifts(dbs) -> None:  # type: ignore[no-untyped-def]
    my, lite = both(dbs, "SELECT gap_s FROM v_pose_gap")
    assert (
        len(my) == len(lite) == 1 and my[0][0] == pytest.approx(lite[0][0]) and 2.0 < my[0][0] < 2.3
    )  # type: ignore[operator]
    my, lite = both(
        dbs, "SELECT speed_mps FROM v_pose_speed WHERE speed_mps IS NOT NULL ORDER BY t_ns"
    )
    # pytest.approx compares flat sequences only (pytest >= 9.1 refuses nested ones).
    speeds_my, speeds_lite = [v for (v,) in my], [v for (v,) in lite]
    assert speeds_my == pytest.approx(speeds_lite) and all(math.isfinite(v) for v in speeds_my)  # type: ignore[arg-type]
    my, lite = both(
        dbs, "SELECT command_id, outcome, shift_date, shift_name FROM v_command ORDER BY command_id"
    )
    assert my == lite == [
        ("cmd-1", "executed", "2025-12-14", "night"), ("cmd-2", "rejected", "2025-12-14", "night"),
        ("cmd-3", "failed", "2025-12-14", "day"), ("cmd-4", "pending", "2025-12-14", "day"),
    ]  # fmt: skip
    my, lite = both(dbs, "SELECT shift_date, shift_name, commands, executed, rejected, failed, pending"
                    " FROM v_command_shift ORDER BY shift_name")  # fmt: skip
    assert (
        my == lite == [("2025-12-14", "day", 2, 0, 0, 1, 1), ("2025-12-14", "night", 2, 1, 1, 0, 0)]
    )
    # Asia/Shanghai (UTC+8): the local 08:00 "day" shift starts at 00:00 UTC.
    my, lite = both(dbs, "SELECT start_ns, end_ns, utc_offset_min FROM v_shift"
                    " WHERE shift_date = '2025-12-14' AND shift_name = 'day'")  # fmt: skip
    assert my == lite == [(1_765_670_400 * 10**9, 1_765_699_200 * 10**9, 480)]
    my, lite = both(dbs, "SELECT COUNT(*), SUM(up) FROM v_health_history")
    assert [tuple(map(int, r)) for r in my] == [tuple(map(int, r)) for r in lite] == [(120, 117)]  # type: ignore[arg-type]


def test_site_geometry_tables(dbs, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    my, lite = both(
        dbs, "SELECT anchor, x_m, y_m, z_m, in_site_file FROM site_anchor ORDER BY anchor"
    )
    assert my == lite and [r[0] for r in my] == ["A", "B", "C", "D"]
    my, lite = both(dbs, "SELECT machine, tag FROM machine_tag ORDER BY tag")
    assert my == lite == [("RH1", "E"), ("RH1", "F"), ("RH1", "G")]
    my, lite = both(dbs, "SELECT axis_source, timezone, pose_gap_s FROM site_info")
    assert my == lite == [("site file", "Asia/Shanghai", 1.0)]


def test_last_shift_of_a_machine_uses_the_time_index(dbs) -> None:  # type: ignore[no-untyped-def]
    my, _, _ = dbs
    plan = my.query(
        "EXPLAIN SELECT COUNT(*) FROM v_pose WHERE site = 'paper-lab' AND machine = 'RH1' AND"
        " time >= (SELECT MAX(start_utc) FROM shift_calendar WHERE site = 'paper-lab'"
        " AND start_utc <= '2025-12-14 00:00:19')"
    )
    keys = {str(r[5]) for r in plan if r[2] == "p"}
    assert keys & {"ix_machine_pose_time", "PRIMARY"}, plan
