"""Generate the roadtwin Grafana dashboards (JSON) with grafana-foundation-sdk.

    python dashboards/grafana/generate.py            # rewrites dashboards/grafana/dashboards/*.json
    python dashboards/grafana/generate.py --check    # exit 1 if the JSON on disk is stale

Every panel queries the views of schemas/sql/mysql/0002_people.sql through the provisioned MySQL
data source (uid ``roadtwin-mysql``, session time zone UTC). tests/test_grafana_dashboards.py
expands each panel's SQL as Grafana's MySQL data source does and runs it on MariaDB.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

from grafana_foundation_sdk.builders import dashboard as db
from grafana_foundation_sdk.builders import stat, table, timeseries, xychart
from grafana_foundation_sdk.cog import builder as cogbuilder
from grafana_foundation_sdk.cog import variants as cogvariants
from grafana_foundation_sdk.cog.encoder import JSONEncoder
from grafana_foundation_sdk.models.dashboard import DataSourceRef, GridPos

OUT = Path(__file__).resolve().parent / "dashboards"
DS_UID = "roadtwin-mysql"
DS = DataSourceRef(type_val="mysql", uid=DS_UID)

SITE_MACHINE = "site = '$site' AND machine = '$machine'"


class MySQLQuery(cogvariants.Dataquery):
    """A raw-SQL target of Grafana's MySQL data source (the SDK has no MySQL query type)."""

    def __init__(self, ref_id: str, raw_sql: str, fmt: str) -> None:
        self.ref_id, self.raw_sql, self.fmt = ref_id, raw_sql, fmt

    def to_json(self) -> dict[str, object]:
        return {
            "refId": self.ref_id,
            "datasource": {"type": "mysql", "uid": DS_UID},
            "editorMode": "code",
            "rawQuery": True,
            "rawSql": self.raw_sql,
            "format": self.fmt,
        }


class MySQL(cogbuilder.Builder[cogvariants.Dataquery]):
    def __init__(self, raw_sql: str, fmt: str = "time_series", ref_id: str = "A") -> None:
        self._q = MySQLQuery(ref_id, " ".join(raw_sql.split()), fmt)

    def build(self) -> MySQLQuery:
        return self._q


@dataclass(frozen=True)
class P:
    """A panel: kind (timeseries | xychart | table | stat | state), title, SQL, format, unit."""

    kind: str
    title: str
    sql: str
    fmt: str = "time_series"
    unit: str = ""
    w: int = 12
    h: int = 8
    description: str = ""


def _grouped(cols: str, view: str, where: str = SITE_MACHINE) -> str:
    return (
        f"SELECT $__timeGroupAlias(time, $__interval), {cols} FROM {view}"
        f" WHERE $__timeFilter(time) AND {where} GROUP BY 1 ORDER BY 1"
    )


MACHINE_PANELS: tuple[tuple[str, tuple[P, ...]], ...] = (
    ("Pose", (
        P("timeseries", "Position over time",
          _grouped("AVG(x_m) AS x_m, AVG(y_m) AS y_m, AVG(z_m) AS z_m", "v_pose"), unit="lengthm"),
        P("timeseries", "Heading, pitch, roll",
          _grouped("AVG(heading_deg) AS heading_deg, AVG(pitch_deg) AS pitch_deg,"
                   " AVG(roll_deg) AS roll_deg", "v_pose"), unit="degree"),
        P("xychart", "Path, plan view (x against y)",
          _grouped("AVG(x_m) AS x_m, AVG(y_m) AS y_m", "v_pose"), fmt="table", unit="lengthm"),
        P("timeseries", "Deviation from the planned axis",
          _grouped("AVG(lateral_dev_m) AS lateral_dev_m, AVG(vertical_dev_m) AS vertical_dev_m",
                   "v_pose"), unit="lengthm",
          description="lateral + = left of the axis; vertical + = above the axis grade"),
        P("timeseries", "Heading off the axis", _grouped(
            "AVG(heading_dev_deg) AS heading_dev_deg", "v_pose"), unit="degree"),
        P("timeseries", "Advance along the axis", _grouped(
            "AVG(along_axis_m) AS along_axis_m", "v_pose"), unit="lengthm"),
        P("table", "Roadway (site file)",
          "SELECT p.k, p.chainage_m, p.x_m, p.y_m, p.z_m, s.roadway_width_m, s.roadway_height_m,"
          " s.axis_source FROM site_axis_point p JOIN site_info s ON s.site = p.site"
          " WHERE p.site = '$site' AND p.in_site_file = 1 ORDER BY p.k", fmt="table", w=24, h=6,
          description="[site.roadway]: the floor centreline point by point (chainage along "
                      "it), width and height; the deviations above are from its first to its "
                      "last point"),
    )),
    ("PLC", (
        P("timeseries", "PLC parameters",
          "SELECT $__timeGroupAlias(time, $__interval), name AS metric, AVG(num_value) AS value"
          " FROM v_plc_value WHERE $__timeFilter(time) AND " + SITE_MACHINE +
          " AND name IN ($plc_var) AND num_value IS NOT NULL GROUP BY 1, 2 ORDER BY 1"),
        P("state", "Alarms",
          "SELECT $__timeGroupAlias(time, $__interval), name AS metric, MAX(num_value) AS value"
          " FROM v_plc_value WHERE $__timeFilter(time) AND " + SITE_MACHINE +
          " AND (name LIKE '%alarm%' OR name LIKE '%estop%' OR name LIKE '%emergency%'"
          " OR name LIKE '%fault%') GROUP BY 1, 2 ORDER BY 1"),
    )),
    ("Data freshness and gaps", (
        P("table", "Services: last heartbeat",
          "SELECT service, instance, status, last_seen, age_s FROM v_freshness_service"
          " WHERE site = '$site' ORDER BY age_s DESC", fmt="table", w=8),
        P("table", "Tags: last fix",
          "SELECT tag, machine, last_seen, age_s FROM v_freshness_tag WHERE site = '$site'"
          " ORDER BY tag", fmt="table", w=8),
        P("table", "Pose gaps",
          "SELECT gap_start AS time, gap_end, gap_s FROM (SELECT LAG(time) OVER (ORDER BY t_ns)"
          " AS gap_start, time AS gap_end, (t_ns - LAG(t_ns) OVER (ORDER BY t_ns)) / 1e9 AS gap_s"
          " FROM v_pose WHERE $__timeFilter(time) AND " + SITE_MACHINE + ") g WHERE gap_s >"
          " (SELECT pose_gap_s FROM site_info WHERE site = '$site') ORDER BY time",
          fmt="table", w=8,
          description="intervals without a pose longer than [shifts] pose_gap_s"),
        P("table", "PLC outages",
          "SELECT outage_start AS time, outage_end, outage_s, flags_json FROM v_plc_outage"
          " WHERE $__timeFilter(outage_start) AND " + SITE_MACHINE + " ORDER BY outage_start",
          fmt="table", w=24,
          description="the PLC unreachable (BadNoCommunication) or bad: from the collector's"
                      " bad sample to the next good one"),
        P("table", "Bus samples lost",
          "SELECT time, service, instance, key_expr, samples FROM v_bus_gap"
          " WHERE $__timeFilter(time) AND site = '$site' ORDER BY time",
          fmt="table", w=24,
          description="samples twin-store missed on the bus and no publisher's cache still"
                      " held: lost to the store (the archiver records its own in its files)"),
        P("timeseries", "Services up (1) / down (0)",
          _grouped("service AS metric, MIN(up) AS value", "v_health_history",
                   "site = '$site'").replace("GROUP BY 1", "GROUP BY 1, 2"), w=24),
    )),
    ("Operator alarms (twin view)", (
        P("table", "Alarms raised by priority",
          "SELECT priority, COUNT(*) AS raised FROM v_alarm WHERE $__timeFilter(time) AND "
          + SITE_MACHINE + " AND event = 'raise' GROUP BY priority ORDER BY priority",
          fmt="table", w=8,
          description="alarm_event rows of the twin view's alarm engine (ISA-18.2 states)"),
        P("table", "Alarm event log",
          "SELECT time, alarm, priority, event, message, operator, reason FROM v_alarm"
          " WHERE $__timeFilter(time) AND " + SITE_MACHINE + " ORDER BY time",
          fmt="table", w=16,
          description="raise, clear, acknowledge and shelve, with the operator and reason"),
    )),
    ("Commands", (
        P("table", "Commands and outcomes per shift",
          # the unauthenticated (forged, unsigned: issue 22) counted apart, not as commands
          "SELECT CONCAT(shift_date, ' ', shift_name) AS shift,"
          " SUM(COALESCE(authenticated, 1) <> 0) AS commands,"
          " SUM(outcome = 'executed' AND COALESCE(authenticated, 1) <> 0) AS executed,"
          " SUM(outcome = 'rejected' AND COALESCE(authenticated, 1) <> 0) AS rejected,"
          " SUM(outcome = 'failed') AS failed,"
          " SUM(outcome = 'pending' AND COALESCE(authenticated, 1) <> 0) AS pending,"
          " SUM(authenticated = 0) AS unauthenticated"
          " FROM v_command WHERE $__timeFilter(time) AND " + SITE_MACHINE +
          " GROUP BY shift_date, shift_name ORDER BY shift_date, shift_name", fmt="table"),
        P("table", "Command log",
          "SELECT time, command_id, operator, target, value_json, outcome, outcome_message,"
          " latency_s, authenticated FROM v_command WHERE $__timeFilter(time) AND "
          + SITE_MACHINE + " AND COALESCE(authenticated, 1) <> 0 ORDER BY time DESC",
          fmt="table"),
    )),
    ("Positioning quality", (
        P("timeseries", "Pose fit residual and good share",
          _grouped("AVG(fit_rms_m) AS fit_rms_m, AVG(good) AS good_share", "v_pose")),
        P("timeseries", "Tag position spread (filter)",
          _grouped("tag AS metric, AVG(sigma_m) AS value", "v_tag_fix",
                   "site = '$site' AND tag IN (SELECT tag FROM machine_tag WHERE site = '$site'"
                   " AND machine = '$machine')").replace("GROUP BY 1", "GROUP BY 1, 2"),
          unit="lengthm"),
        P("timeseries", "NLOS-flagged share per tag",
          _grouped("tag AS metric, AVG(nlos) AS value", "v_tag_fix",
                   "site = '$site' AND tag IN (SELECT tag FROM machine_tag WHERE site = '$site'"
                   " AND machine = '$machine')").replace("GROUP BY 1", "GROUP BY 1, 2"),
          unit="percentunit"),
        P("stat", "Anchors heard (mean)",
          "SELECT AVG(n_anchors) AS anchors FROM v_tag_fix WHERE $__timeFilter(time) AND"
          " site = '$site' AND tag IN (SELECT tag FROM machine_tag WHERE site = '$site'"
          " AND machine = '$machine')", fmt="table", w=6, h=4),
    )),
)  # fmt: skip

VARIABLES = (
    ("site", "Site", "SELECT site FROM site_info ORDER BY site", False),
    ("machine", "Machine",
     "SELECT DISTINCT machine FROM machine_tag WHERE site = '$site' AND in_site_file = 1"
     " ORDER BY machine", False),
    ("plc_var", "PLC variables",
     "SELECT name FROM plc_tag WHERE site = '$site' AND machine = '$machine' ORDER BY name", True),
)  # fmt: skip


def _panel(p: P, y: int, x: int) -> cogbuilder.Builder:  # type: ignore[type-arg]
    mk = {
        "timeseries": timeseries.Panel, "xychart": xychart.Panel, "table": table.Panel,
        "stat": stat.Panel,
    }  # fmt: skip
    if p.kind == "state":
        from grafana_foundation_sdk.builders import statetimeline

        b = statetimeline.Panel()
    else:
        b = mk[p.kind]()
    b = b.title(p.title).datasource(DS).with_target(MySQL(p.sql, p.fmt))
    b = b.grid_pos(GridPos(h=p.h, w=p.w, x=x, y=y))
    if p.unit:
        b = b.unit(p.unit)
    if p.description:
        b = b.description(p.description)
    return b


def machine_dashboard() -> dict[str, object]:
    d = (
        db.Dashboard("roadtwin: machine")
        .uid("roadtwin-machine")
        .tags(["roadtwin"])
        .timezone("utc")
        .refresh("30s")
        .time("now-8h", "now")
        .editable()
    )
    for name, label, query, multi in VARIABLES:
        v = db.QueryVariable(name).label(label).datasource(DS).query(query).refresh(1)
        if multi:
            v = v.multi(True).include_all(True)
        d = d.with_variable(v)
    y = 0
    for row_title, panels in MACHINE_PANELS:
        d = d.with_row(db.Row(row_title).grid_pos(GridPos(h=1, w=24, x=0, y=y)))
        y += 1
        x = 0
        for p in panels:
            if x + p.w > 24:
                x, y = 0, y + 8
            d = d.with_panel(_panel(p, y, x))
            x += p.w
        y += 8
    return json.loads(json.dumps(d.build(), cls=JSONEncoder))


DASHBOARDS = {"roadtwin-machine.json": machine_dashboard}


def render() -> dict[str, str]:
    return {
        name: json.dumps(fn(), indent=2, sort_keys=True) + "\n" for name, fn in DASHBOARDS.items()
    }


def main(argv: list[str]) -> int:
    stale = []
    for name, text in render().items():
        path = OUT / name
        if "--check" in argv:
            if not path.is_file() or path.read_text("utf-8") != text:
                stale.append(name)
        else:
            OUT.mkdir(parents=True, exist_ok=True)
            path.write_text(text, "utf-8")
            print(path)
    if stale:
        print(
            f"stale: {', '.join(stale)}; run python dashboards/grafana/generate.py", file=sys.stderr
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
