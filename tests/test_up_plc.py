"""`roadtwin up` with its simulated PLC: plc-sim and plc-collector over Basic256Sha256
SignAndEncrypt with a username, PLC rows in SQLite and MySQL, PLC channels in the MCAP archive,
pose-fusion holding the latest PlcSample; the collector's password nowhere but its 0600 file.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.reader import make_reader

from helpers import start_up, up_pids, up_site
from roadtwin import keys
from roadtwin.plc_variables import VARIABLES
from twin_store_db import ScratchDb, scratch_database

pytestmark = pytest.mark.integration

#: Upper bound for one `up --duration` run: start-up (9 processes, asyncua server included;
#: about a minute on a loaded 2-core host) + run + stop. A hang guard, not a speed assertion.
RUN_LIMIT_S = 240.0
DURATION_S = "8"
#: The simulator's scan: source timestamps are multiples of it (ns).
SCAN_NS = 100_000_000
#: PlcSample value names the simulator's default layout maps (every readable variable).
SAMPLE_NAMES = {"inclinometer_pitch_deg", "inclinometer_roll_deg", "track_left_speed_mps",
                "track_right_speed_mps", "cutter_current_a", "methane_pct"}  # fmt: skip


@pytest.fixture(scope="module")
def db() -> Iterator[ScratchDb]:
    yield from scratch_database()


def _run(tmp_path: Path, **store: object) -> tuple[str, Path, int, int]:
    """One `up --duration` run with a 100 ms PLC sample interval: (output, var_dir, t0, t1)
    with t0/t1 the Unix ns around the run. store: [store] keys (default: SQLite)."""
    site = up_site(tmp_path, 1.0, plc={"sample_interval_ms": 100.0, "health_interval_s": 1.0},
                   pose={"health_interval_s": 1.0},
                   store={"health_interval_s": 1.0, "flush_interval_ms": 200.0, **store})  # fmt: skip
    t0 = time.time_ns()
    proc = start_up(site, "--duration", DURATION_S)
    try:
        out, _ = proc.communicate(timeout=RUN_LIMIT_S)
    finally:
        if proc.poll() is None:  # hung: up's SIGINT stops its children too
            proc.send_signal(signal.SIGINT)
            proc.communicate(timeout=30)
    t1 = time.time_ns()
    assert proc.returncode == 0, out
    pids = up_pids(out)
    assert {"plc-sim", "plc-collector"} <= set(pids), out
    assert "plc-collector" in out and "Basic256Sha256 SignAndEncrypt" in out
    return out, tmp_path / "var", t0, t1


def _check_rows(rows: list[tuple[int, str, str, str]], t0: int, t1: int) -> None:
    """plc_sample rows (t_ns, values_json, quality, flags_json) of RH1 from one run."""
    assert len(rows) >= 20, rows[:3]  # 10 Hz for several seconds
    ts = [r[0] for r in rows]
    assert ts == sorted(ts) and len(set(ts)) == len(ts)
    # the PLC's SourceTimestamp, not a receive time: on the simulator's 100 ms scan grid
    assert all(t0 <= t <= t1 and t % SCAN_NS == 0 for t in ts), ts[:5]
    assert {r[2] for r in rows} == {"good"}
    assert all(json.loads(r[3]) == [] for r in rows)
    values = json.loads(rows[-1][1])
    assert SAMPLE_NAMES <= set(values)
    assert set(values) == {v.name for v in VARIABLES}


def _secret_nowhere(var: Path, extra: list[str]) -> None:
    """The collector's password is in its 0600 file only: not in the logs, the resolved site
    file, the SQLite store or the archive."""
    pw_file = var / "opcua" / "collector.password"
    assert os.stat(pw_file).st_mode & 0o777 == 0o600
    password = pw_file.read_text("utf-8").strip()
    assert len(password) >= 24
    for path in [*(var / "up").rglob("*"), *(var / "archive").glob("*.mcap"),
                 *var.glob("*.sqlite3")]:  # fmt: skip
        if path.is_file():
            assert password.encode() not in path.read_bytes(), path
    assert all(password not in text for text in extra)


def test_up_runs_the_plc_into_sqlite_and_the_archive(tmp_path: Path) -> None:
    out, var, t0, t1 = _run(tmp_path)
    db = sqlite3.connect(var / "roadtwin.sqlite3")
    try:
        rows = db.execute("SELECT t_ns, values_json, quality, flags_json FROM plc_sample "
                          "WHERE machine = 'RH1' ORDER BY t_ns").fetchall()  # fmt: skip
        tags = {r[0]: r[1] for r in db.execute("SELECT name, unit FROM plc_tag")}
        health = {r[0]: json.loads(r[1]) for r in db.execute(
            "SELECT service, counters_json FROM health")}  # fmt: skip
    finally:
        db.close()
    _check_rows(rows, t0, t1)
    assert tags.get("cutter_current_a") == "A" and tags.get("inclinometer_pitch_deg") == "°"
    # collector connected, its samples published; pose-fusion took them from the bus
    assert health["plc-collector"]["RH1.connects"] >= 1
    assert health["plc-collector"]["published"] >= 1
    assert health["pose-fusion"]["plc_samples_kept"] >= 1

    (path,) = (var / "archive").glob("*.mcap")
    topic = keys.plc_key(health_site(var), "RH1")
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None
        channels = [c for c in summary.channels.values() if c.topic == topic]
        assert len(channels) == 1
        schema = summary.schemas[channels[0].schema_id]
        assert (schema.name, schema.encoding, channels[0].message_encoding) == (
            "roadtwin.PlcSample",
            "jsonschema",
            "json",
        )
        assert json.loads(schema.data)["properties"]["flags"]
        archived = [json.loads(rec.data) for _, c, rec in reader.iter_messages(topics=[topic])]
    # the archiver and the store subscribe before the collector starts and stop after it
    assert sorted(a["t_ns"] for a in archived) == [r[0] for r in rows]
    _secret_nowhere(var, [out])


def health_site(var: Path) -> str:
    """The site name of the resolved site file."""
    import tomllib

    return str(tomllib.loads((var / "up" / "site.toml").read_text("utf-8"))["site"]["name"])


def test_up_runs_the_plc_into_mysql(tmp_path: Path, db: ScratchDb) -> None:
    out, var, t0, t1 = _run(tmp_path, url=db.url("roadtwin_store"),
                            admin_url=db.url("roadtwin_migrator"))  # fmt: skip
    assert "roadtwin_store@127.0.0.1:3306" in out
    rows = db.query("SELECT t_ns, values_json, quality, flags_json FROM plc_sample "
                    "WHERE machine = 'RH1' ORDER BY t_ns")  # fmt: skip
    _check_rows([(int(r[0]), str(r[1]), str(r[2]), str(r[3])) for r in rows], t0, t1)  # type: ignore[call-overload]
    units = dict(db.query("SELECT name, unit FROM plc_tag WHERE machine = 'RH1'"))
    assert units.get("hydraulic_pressure_mpa") == "MPa"
    _secret_nowhere(var, [out])
