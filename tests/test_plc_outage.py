"""A PLC outage is on the record (issue 22): the real asyncua simulator, secured, goes away for
OUTAGE_S; the collector's client stores (through the real TwinStore) a bad-quality sample
without values at the start of the gap and a good one at its end, in SQLite and MariaDB; the
Grafana "PLC outages" panel's SQL, expanded as Grafana does, shows the outage."""

from __future__ import annotations

import asyncio
import json
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import pytest

from grafana_macros import expand
from plc_fixtures import (
    Pki,
    Running,
    client_settings,
    default_site,
    make_pki,
    sim_options,
    with_sim,
)
from roadtwin.messages import PlcSample
from roadtwin.plc.sim_server import PlcSim
from roadtwin.twin_store.backend import Backend, MySQLBackend, SQLiteBackend
from roadtwin.twin_store.spool import Spool
from roadtwin.twin_store.store import TwinStore
from test_grafana_dashboards import dashboard, run_sql
from twin_store_db import ScratchDb, scratch_database

pytestmark = pytest.mark.integration

SITE = default_site()
#: How long the PLC is away (s).
OUTAGE_S = 15.0
NS = 1_000_000_000


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return make_pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def mysql() -> Iterator[ScratchDb]:
    yield from scratch_database()


def _outage_samples(pki: Pki) -> list[PlcSample]:
    async def body(sim: PlcSim) -> list[PlcSample]:
        async with Running(client_settings(sim.options.endpoint, pki)) as run:
            assert await run.wait_for(lambda: len(run.samples) >= 5)
            await sim.drop_out()
            await asyncio.sleep(OUTAGE_S)
            await sim.come_back()
            n = len(run.samples)
            assert await run.wait_for(lambda: len(run.samples) >= n + 5)
        return list(run.samples)

    return asyncio.run(with_sim(SITE, sim_options(SITE, pki), body))


def _store(samples: list[PlcSample], backend: Backend, spool: Path) -> None:
    store = TwinStore(backend, Spool(spool), batch_size=10, flush_interval_ms=1)
    assert store.start()
    for s in samples:
        store.submit(s)
    store.close()
    assert store.counters()["written"] == len(samples)


def test_a_plc_outage_is_stored_as_bad_rows_and_shown_in_the_gap_panel(
    pki: Pki, mysql: ScratchDb, tmp_path: Path
) -> None:
    samples = _outage_samples(pki)
    bad = [i for i, s in enumerate(samples) if s.quality == "bad"]
    assert len(bad) == 1, [s.quality for s in samples]
    i = bad[0]
    last_good, outage, first_after = samples[i - 1], samples[i], samples[i + 1]
    assert last_good.quality == first_after.quality == "good"
    assert outage.values == {} and "no_communication" in outage.flags
    assert any(f.endswith(":BadNoCommunication") for f in outage.flags)
    # at the start of the gap (found within a few seconds) and ended by a good sample
    assert outage.t_ns - last_good.t_ns < 5 * NS
    assert first_after.t_ns - outage.t_ns >= (OUTAGE_S - 1) * NS

    lite = tmp_path / "store.sqlite3"
    _store(samples, SQLiteBackend(lite), tmp_path / "spool-lite")
    con = sqlite3.connect(lite)
    try:
        rows = con.execute("SELECT t_ns, quality, values_json, flags_json FROM plc_sample"
                           " WHERE quality = 'bad'").fetchall()  # fmt: skip
        (lite_outage,) = con.execute("SELECT start_ns, outage_s FROM v_plc_outage").fetchall()
    finally:
        con.close()
    assert [(r[0], r[1], json.loads(r[2]), json.loads(r[3])) for r in rows] == \
        [(outage.t_ns, "bad", {}, outage.flags)]  # fmt: skip
    assert lite_outage == (outage.t_ns, pytest.approx((first_after.t_ns - outage.t_ns) / NS))

    be = MySQLBackend(mysql.url("roadtwin_store"), admin_url=mysql.url("roadtwin_migrator"))
    be.open()
    be.apply_migrations()
    be.ensure_day_partitions(outage.t_ns, days_ahead=1)
    _store(samples, be, tmp_path / "spool-my")
    (panel,) = [p for p in dashboard()["panels"] if p["title"] == "PLC outages"]
    t_from, t_to = samples[0].t_ns // NS - 60, samples[-1].t_ns // NS + 60
    sql = expand(panel["targets"][0]["rawSql"], {"site": "lab", "machine": "RH1"}, t_from, t_to)
    cols, got = run_sql(mysql, sql)
    assert cols[:3] == ["time", "outage_end", "outage_s"]
    assert len(got) == 1
    assert float(got[0][2]) == pytest.approx((first_after.t_ns - outage.t_ns) / NS)  # type: ignore[arg-type]
    assert "BadNoCommunication" in str(got[0][3])
