"""Every Grafana panel's SQL, expanded as Grafana's MySQL data source expands it, runs on
MariaDB filled by a real pipeline run (tests/stats_fixture.py) as the read-only Grafana
account, and returns rows in the shape its panel needs. The JSON is what the generator makes,
its structure is valid, and the time filter prunes day partitions."""

from __future__ import annotations

import datetime as dt
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pymysql
import pytest
import yaml

from grafana_macros import expand, expand_macros, interpolate_variables
from roadtwin.twin_store.backend import MySQLBackend
from stats_fixture import ESTOP_S, RUN_EPOCH_NS, RUN_S, PipelineRun, build_run, store_run
from twin_store_db import CI_USERS, HOST, PORT, ScratchDb, root, scratch_database

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
GRAFANA = ROOT / "dashboards" / "grafana"
DASHBOARD = GRAFANA / "dashboards" / "roadtwin-machine.json"
T_FROM = RUN_EPOCH_NS // 10**9 - 60
T_TO = int(RUN_EPOCH_NS / 1e9 + RUN_S) + 60
INTERVAL = "1s"
PANEL_TYPES = {"row", "timeseries", "xychart", "table", "stat", "state-timeline"}


@pytest.fixture(scope="module")
def db(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ScratchDb, PipelineRun]]:
    for d in scratch_database():
        run = build_run(tmp_path_factory.mktemp("grafana"))
        be = MySQLBackend(d.url("roadtwin_store"), admin_url=d.url("roadtwin_migrator"))
        be.apply_migrations()
        be.ensure_day_partitions(RUN_EPOCH_NS, days_ahead=1)
        store_run(run, be)
        be.close()
        _alarm_events(d, run)
        _bus_gap(d, run, tmp_path_factory.mktemp("gap-spool"))
        yield d, run


def _bus_gap(d: ScratchDb, run: PipelineRun, spool: Path) -> None:
    """A span twin-store lost on the bus, recorded as its on_miss does (a BusGap through the
    real TwinStore; the miss detection itself: tests/test_bus_recovery.py)."""
    from roadtwin.config import load_site
    from roadtwin.store.common import BusGap
    from roadtwin.twin_store.spool import Spool
    from roadtwin.twin_store.store import TwinStore

    site = load_site(run.site_path)
    key = f"roadtwin/{site.name}/machine/{site.machines[0].id}/pose"
    be = MySQLBackend(d.url("roadtwin_store"), admin_url=d.url("roadtwin_migrator"))
    with TwinStore(be, Spool(spool), flush_interval_ms=0) as store:
        assert store.submit(BusGap(site.name, "twin-store", "main", key, run.t_ns(30.0), 12))
        store.flush()
        assert store.counters()["written"] == 1, store.counters()


def _alarm_events(d: ScratchDb, run: PipelineRun) -> None:
    """The twin view's alarm engine on the run's emergency stop (ESTOP_S): raised, acked and
    cleared, written to alarm_event by its real AlarmStore (the store's account here)."""
    from roadtwin.config import load_site
    from roadtwin.dashboard.alarms import AlarmEngine, AlarmStore
    from roadtwin.services import Counters

    site = load_site(run.site_path)
    machine = site.machines[0].id
    counters = Counters(("alarms.stored", "alarms.store_errors"))
    store = AlarmStore(counters.count, mysql_url=d.url("roadtwin_store"))
    now = [run.t_ns(ESTOP_S[0])]
    engine = AlarmEngine(site.name, (machine,), 1.0, 2.0, 5.0, plc_machines=(machine,),
                         on_event=store.put, clock_ns=lambda: now[0])  # fmt: skip
    normal = {"methane_pct": 0.3, "emergency_stop": False, "fault_code": 0,
              "hydraulic_pressure_mpa": 15.0, "oil_temperature_c": 40.0}  # fmt: skip
    engine.on_plc(machine, now[0], {**normal, "emergency_stop": True}, [])
    raised = [a["alarm"] for a in engine.snapshot()["summary"]]
    assert raised, "the emergency stop raised no alarm"
    now[0] += 10**9
    for code in raised:
        engine.act(machine, code, "ack", "operator")
    now[0] = run.t_ns(ESTOP_S[1])
    engine.on_plc(machine, now[0], normal, [])
    store.close()
    got = counters.snapshot()
    assert got["alarms.stored"] >= 3 and not got["alarms.store_errors"], got


def grafana_conn(d: ScratchDb) -> pymysql.Connection:
    """As the provisioned data source connects: the Grafana account, session zone +00:00."""
    return pymysql.connect(
        host=HOST, port=PORT, user="roadtwin_grafana", password=CI_USERS["roadtwin_grafana"],
        database=d.name, init_command="SET time_zone = '+00:00'",
    )  # fmt: skip


def run_sql(d: ScratchDb, sql: str) -> tuple[list[str], list[tuple[object, ...]]]:
    conn = grafana_conn(d)
    try:
        with conn.cursor() as cur:
            cur.execute(sql)
            return [c[0] for c in cur.description], list(cur.fetchall())
    finally:
        conn.close()


def dashboard() -> dict:  # type: ignore[type-arg]
    return json.loads(DASHBOARD.read_text("utf-8"))


def variable_values(d: ScratchDb) -> dict[str, str | list[str]]:
    """Each template variable's values from its own query (first value; all for multi)."""
    values: dict[str, str | list[str]] = {}
    for v in dashboard()["templating"]["list"]:
        sql = expand(v["query"], values, T_FROM, T_TO)
        _, rows = run_sql(d, sql)
        assert rows, f"variable {v['name']} has no values"
        got = [str(r[0]) for r in rows]
        values[v["name"]] = got if v.get("multi") else got[0]
    return values


def targets() -> list[tuple[str, str, dict]]:  # type: ignore[type-arg]
    return [(p["title"], p["type"], t) for p in dashboard()["panels"] for t in p.get("targets", [])]


def test_macro_expansion_matches_grafana() -> None:
    sql = "SELECT $__timeGroupAlias(t_utc, '5m'), x FROM v WHERE $__timeFilter(t_utc) AND m IN ($m)"
    out = expand_macros(interpolate_variables(sql, {"m": ["a", "b'c"]}), 1494410783, 1494410983)
    assert out == (
        'SELECT UNIX_TIMESTAMP(t_utc) DIV 300 * 300 AS "time", x FROM v WHERE t_utc BETWEEN'
        " FROM_UNIXTIME(1494410783) AND FROM_UNIXTIME(1494410983) AND m IN ('a','b''c')"
    )
    assert expand_macros("$__timeFrom() $__timeTo() $__unixEpochNanoFilter(t_ns)", 1, 2) == (
        "FROM_UNIXTIME(1) FROM_UNIXTIME(2) t_ns >= 1000000000 AND t_ns <= 2000000000"
    )
    assert (
        interpolate_variables("m = '$m' AND x = '${m}'", {"m": "R'1"})
        == "m = 'R''1' AND x = 'R''1'"
    )
    with pytest.raises(ValueError, match="unknown macro"):
        expand_macros("$__nope(x)", 1, 2)


def test_json_is_generated_and_valid() -> None:
    gen = subprocess.run(
        [sys.executable, str(GRAFANA / "generate.py"), "--check"], capture_output=True, text=True
    )
    assert gen.returncode == 0, gen.stderr
    d = dashboard()
    assert d["uid"] == "roadtwin-machine" and d["timezone"] == "utc"
    ds = yaml.safe_load((GRAFANA / "provisioning/datasources/roadtwin-mysql.yaml").read_text())
    (source,) = ds["datasources"]
    assert source["type"] == "mysql" and source["jsonData"]["timezone"] == "+00:00"
    assert source["user"] == "roadtwin_grafana"
    cells: set[tuple[int, int]] = set()
    for p in d["panels"]:
        assert p["type"] in PANEL_TYPES, p["type"]
        g = p["gridPos"]
        assert 0 <= g["x"] and g["x"] + g["w"] <= 24 and g["h"] > 0, p["title"]
        mine = {
            (x, y) for x in range(g["x"], g["x"] + g["w"]) for y in range(g["y"], g["y"] + g["h"])
        }
        assert not cells & mine, f"{p['title']} overlaps another panel"
        cells |= mine
        if p["type"] != "row":
            assert p["targets"], p["title"]
            for t in p["targets"]:
                assert t["datasource"] == {"type": "mysql", "uid": source["uid"]}
                assert t["format"] in ("time_series", "table") and t["rawQuery"] is True
    for v in d["templating"]["list"]:
        assert v["datasource"]["uid"] == source["uid"] and v["type"] == "query"
    titles = [p["title"] for p in d["panels"]]
    assert len(titles) == len(set(titles))


@pytest.mark.parametrize("title", [t for t, _, _ in targets()])
def test_panel_sql_returns_rows(db: tuple[ScratchDb, PipelineRun], title: str) -> None:
    d, _ = db
    (panel_type, target) = next((k, t) for ti, k, t in targets() if ti == title)
    sql = expand(target["rawSql"], variable_values(d), T_FROM, T_TO, INTERVAL)
    cols, rows = run_sql(d, sql)
    assert rows, f"{title}: no rows from {sql}"
    if target["format"] == "time_series":
        assert cols[0] == "time", cols
        times = [r[0] for r in rows]
        assert times == sorted(times), f"{title}: not sorted by time"
        t0 = RUN_EPOCH_NS / 1e9
        assert all(t0 - 1 <= float(t) <= t0 + RUN_S + 1 for t in times)  # type: ignore[arg-type]
        values = [i for i, c in enumerate(cols) if c not in ("time", "metric")]
        assert values, cols
        for i in values:
            assert all(
                r[i] is None or isinstance(r[i], int | float) or hasattr(r[i], "as_integer_ratio")
                for r in rows
            ), (title, cols[i])
    if panel_type == "xychart":
        assert {"x_m", "y_m"} <= set(cols)
    if title == "Pose gaps":
        assert len(rows) == 1 and 2.0 < float(rows[0][2]) < 2.3  # type: ignore[arg-type]
    if title == "Commands and outcomes per shift":
        assert [(r[0], int(r[1])) for r in rows] == [("2025-12-14 day", 2), ("2025-12-14 night", 2)]  # type: ignore[call-overload]
    if title == "Alarms":
        on = [r for r in rows if r[1] == "estop" and r[2] == 1.0]
        assert len(on) == 3  # estop set for 3 s (ESTOP_S): three 1-s buckets


def _partitions(d: ScratchDb, sql: str) -> set[str]:
    # EXPLAIN of a view needs SHOW VIEW, which the Grafana account has not: explain as root,
    # in the data source's session zone.
    conn = root()
    try:
        with conn.cursor() as cur:
            cur.execute(f"USE `{d.name}`")
            cur.execute("SET time_zone = '+00:00'")
            cur.execute("EXPLAIN PARTITIONS " + sql)
            cols = [c[0] for c in cur.description]
            parts = set()
            for r in cur.fetchall():
                p = r[cols.index("partitions")]
                if p:
                    parts |= set(str(p).split(","))
            return parts
    finally:
        conn.close()


def test_time_filter_prunes_day_partitions(db: tuple[ScratchDb, PipelineRun]) -> None:
    d, _ = db
    sql = next(t["rawSql"] for ti, _, t in targets() if ti == "Position over time")
    day1 = (RUN_EPOCH_NS // 10**9 - 30, RUN_EPOCH_NS // 10**9 + 10)  # before midnight
    both = (RUN_EPOCH_NS // 10**9, RUN_EPOCH_NS // 10**9 + 30)
    v = {"site": "paper-lab", "machine": "RH1"}
    assert _partitions(d, expand(sql, v, *day1)) == {"p20251213"}
    assert _partitions(d, expand(sql, v, *both)) == {"p20251213", "p20251214"}
    # The same for people's own queries on the tables' t_utc.
    assert _partitions(d, "SELECT COUNT(*) FROM tag_fix WHERE t_utc BETWEEN"
                       " '2025-12-14 00:00:01' AND '2025-12-14 00:00:05'") == {"p20251214"}  # fmt: skip
    day = dt.datetime.fromtimestamp(RUN_EPOCH_NS / 1e9, dt.UTC).strftime("%Y%m%d")
    assert day == "20251213"
