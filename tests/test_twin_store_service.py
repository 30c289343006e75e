"""twin-store service over a REAL zenoh router: bus messages end up in the store's database, a
Health is published, malformed payloads are counted, and a SIGTERM'd process exits cleanly."""

from __future__ import annotations

import dataclasses
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest
import zenoh

from netutil import wait_until
from roadtwin import keys
from roadtwin.bus import Bus, BusConfig
from roadtwin.messages import EXAMPLE_T_NS, Health, TagFix, examples
from roadtwin.twin_store.service import main, settings_from_site
from roadtwin.twin_store.store import TwinStore

pytestmark = pytest.mark.integration

EX = examples()
#: Longest wait for something to cross the bus (a bound, not a timed assertion).
WAIT_S = 10.0


@pytest.fixture(scope="module")
def endpoint(router_endpoint: str) -> str:
    return router_endpoint


def site(tmp_path: Path, endpoint: str) -> dict[str, object]:
    return {
        "site": {"name": "lab"},
        "var_dir": str(tmp_path / "var"),
        "store": {"batch_size": 10, "flush_interval_ms": 20, "health_interval_s": 0.2},
        "bus": BusConfig(mode="client", connect=(endpoint,)),
    }


def test_settings_default_to_sqlite_under_var_dir(tmp_path: Path) -> None:
    s = settings_from_site({"site": {"name": "lab"}, "var_dir": str(tmp_path), "store": {}})
    assert s.url == "" and s.sqlite_path == tmp_path / "roadtwin.sqlite3"
    assert s.spool_dir == tmp_path / "spool"
    pw = tmp_path / "pw"
    pw.write_text("s3cr@t\n")
    s2 = settings_from_site(
        {
            "site": {"name": "lab"},
            "store": {"url": "mysql://roadtwin_store@db:3306/roadtwin", "password_file": str(pw)},
        }
    )
    assert s2.url == "mysql://roadtwin_store:s3cr%40t@db:3306/roadtwin"


def test_bus_messages_are_stored_and_health_published(tmp_path: Path, endpoint: str) -> None:
    cfg = site(tmp_path, endpoint)
    stop = threading.Event()
    started: list[TwinStore] = []
    t = threading.Thread(
        target=main, args=(cfg,), kwargs={"stop": stop, "ready": started.append}, daemon=True
    )
    t.start()
    with Bus(BusConfig(mode="client", connect=(endpoint,))) as client:
        healths: list[Health] = []
        client.subscribe(
            keys.kind_wildcard("lab", "health"),
            lambda k, m: healths.append(m),  # type: ignore[arg-type]
            [Health],
        )
        assert wait_until(lambda: bool(started))
        store = started[0]
        pub = client.publisher(keys.fix_key("lab", "E"), TagFix)
        assert wait_until(pub.has_subscribers)  # the service's subscription is declared
        for j in range(30):
            pub.put(dataclasses.replace(EX[TagFix], seq=j, t_ns=EXAMPLE_T_NS + j))
        for j in range(10):  # replays of the same fixes: stored once
            pub.put(dataclasses.replace(EX[TagFix], seq=j, t_ns=EXAMPLE_T_NS + j))
        client.session.put(
            keys.fix_key("lab", "E"),
            b"{not json",
            encoding=zenoh.Encoding.APPLICATION_JSON.with_schema("roadtwin.TagFix"),
        )
        # The malformed payload (sent last, same session: ordered) is rejected by the
        # service's bus and shows in its Health counters.
        assert wait_until(
            lambda: any(
                h.service == "twin-store" and h.counters.get("bus.rejected", 0) >= 1
                for h in healths
            )
        )
        stop.set()
        t.join(WAIT_S)
        assert not t.is_alive()
    con = sqlite3.connect(tmp_path / "var" / "roadtwin.sqlite3")
    assert con.execute("SELECT COUNT(*), MIN(seq), MAX(seq) FROM tag_fix").fetchone() == (30, 0, 29)
    assert store.counters()["duplicates"] >= 10
    # Its own heartbeat is stored too (health table, latest per instance): the last, "stopping".
    assert con.execute("SELECT status FROM health WHERE service='twin-store'").fetchall() == [
        ("stopping",)
    ]
    h = next(x for x in healths if x.service == "twin-store")
    assert {"accepted", "written", "spooled", "backfilled", "rejected"} <= set(h.counters)


def test_sigterm_exits_cleanly_and_flushes(tmp_path: Path, endpoint: str) -> None:
    # Huge batch and flush interval: the rows are still buffered when SIGTERM comes, so they are
    # in the database afterwards only if the shutdown flushes.
    script = textwrap.dedent(
        f"""
        import logging
        from roadtwin.bus import BusConfig
        from roadtwin.twin_store.service import main
        logging.basicConfig(level=logging.INFO)
        cfg = {{"site": {{"name": "lab"}}, "var_dir": {str(tmp_path / "var")!r},
               "store": {{"batch_size": 100000, "flush_interval_ms": 600000,
                          "health_interval_s": 0.1}},
               "bus": BusConfig(mode="client", connect=({endpoint!r},))}}
        main(cfg, ready=lambda s: print("READY", flush=True))
        print("EXITED", flush=True)
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "READY"
        rejected = [0]

        def on_health(key: str, msg: object) -> None:
            if isinstance(msg, Health) and msg.service == "twin-store":
                rejected[0] = msg.counters["bus.rejected"]

        with Bus(BusConfig(mode="client", connect=(endpoint,))) as client:
            client.subscribe(keys.kind_wildcard("lab", "health"), on_health, [Health])
            pub = client.publisher(keys.fix_key("lab", "G"), TagFix)
            assert wait_until(pub.has_subscribers)
            for k in range(25):
                pub.put(dataclasses.replace(EX[TagFix], tag="G", seq=k, t_ns=EXAMPLE_T_NS + k))
            client.session.put(
                keys.fix_key("lab", "G"),
                b"[]",
                encoding=zenoh.Encoding.APPLICATION_JSON.with_schema("roadtwin.TagFix"),
            )
            # Sent last on the same session: once it is counted, the 25 fixes were received.
            assert wait_until(lambda: rejected[0] >= 1)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "EXITED" in out
    con = sqlite3.connect(tmp_path / "var" / "roadtwin.sqlite3")
    (n,) = con.execute("SELECT COUNT(*) FROM tag_fix WHERE tag = 'G'").fetchone()
    assert n == 25
