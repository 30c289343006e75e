"""twin-store silent failures and poisoned time over a REAL zenoh router (issue 10).

- an unwritable ``sqlite_path`` (a file where its directory should be): an ERROR naming the
  path, Health "failed" with ``backend_errors``, rows kept in the spool;
- an unknown MySQL database (real MariaDB): the same, "failed", naming the database;
- a Health dated an hour ahead is refused (``rejected_future``) and does not freeze the
  health table: the real, later heartbeats still replace the row.
"""

from __future__ import annotations

import dataclasses
import logging
import sqlite3
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import pytest

from netutil import wait_until
from roadtwin import keys
from roadtwin.bus import Bus, BusConfig
from roadtwin.messages import EXAMPLE_T_NS, Health, TagFix, examples
from roadtwin.twin_store.service import main

pytestmark = pytest.mark.integration

EX = examples()
WAIT_S = 15.0


def _site(tmp_path: Path, endpoint: str, **store: Any) -> dict[str, Any]:
    return {
        "site": {"name": "lab", "max_ahead_s": 5.0},
        "var_dir": str(tmp_path / "var"),
        "store": {"batch_size": 10, "flush_interval_ms": 20, "health_interval_s": 0.1, **store},
        "bus": BusConfig(mode="client", connect=(endpoint,)),
    }


class _Store:
    """twin-store main() on a thread, plus a client that sees its Health."""

    def __init__(self, cfg: dict[str, Any], endpoint: str) -> None:
        self.stop = threading.Event()
        self.code: list[int] = []
        self.ready = threading.Event()
        self.thread = threading.Thread(
            target=lambda: self.code.append(
                main(cfg, stop=self.stop, ready=lambda s: self.ready.set())
            ),
            daemon=True,
        )
        self.client = Bus(BusConfig(mode="client", connect=(endpoint,))).open()
        self.health: list[Health] = []
        self.client.subscribe(
            keys.health_key("lab", "twin-store", "main"),
            lambda k, h: self.health.append(h),
            [Health],
        )
        self.thread.start()
        assert self.ready.wait(WAIT_S)

    def last(self) -> Health | None:
        return self.health[-1] if self.health else None

    def close(self) -> int:
        self.stop.set()
        self.thread.join(WAIT_S)
        self.client.close()
        assert not self.thread.is_alive()
        return self.code[0]


def _publish_fixes(client: Bus, n: int) -> None:
    pub = client.publisher(keys.fix_key("lab", "E"), TagFix)
    assert wait_until(pub.has_subscribers)
    for j in range(n):
        pub.put(dataclasses.replace(EX[TagFix], seq=j, t_ns=EXAMPLE_T_NS + j))


def test_unwritable_sqlite_path_is_logged_and_failed(
    tmp_path: Path, router_endpoint: str, caplog: pytest.LogCaptureFixture
) -> None:
    blocker = tmp_path / "db-dir-is-a-file"
    blocker.write_text("x\n")
    db_path = blocker / "roadtwin.sqlite3"
    caplog.set_level(logging.ERROR, logger="roadtwin.twin_store.service")
    svc = _Store(_site(tmp_path, router_endpoint, sqlite_path=str(db_path)), router_endpoint)
    try:
        _publish_fixes(svc.client, 20)
        assert wait_until(
            lambda: (h := svc.last()) is not None and h.counters.get("spooled", 0) >= 20, WAIT_S
        )
        h = svc.last()
        assert h is not None and h.status == "failed"
        assert h.counters["backend_errors"] >= 1 and h.counters["backend_up"] == 0
        assert h.counters["spool_pending_rows"] >= 20  # nothing lost: in the spool
    finally:
        assert svc.close() == 0
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert any(str(db_path) in e and "cannot write" in e for e in errors), errors


def test_unknown_mysql_database_is_logged_and_failed(
    tmp_path: Path, router_endpoint: str, caplog: pytest.LogCaptureFixture
) -> None:
    name = f"rt_missing_{uuid.uuid4().hex[:10]}"
    caplog.set_level(logging.ERROR, logger="roadtwin.twin_store.service")
    svc = _Store(_site(tmp_path, router_endpoint, url=f"mysql://root@127.0.0.1:3306/{name}"),
                 router_endpoint)  # fmt: skip
    try:
        assert wait_until(lambda: (h := svc.last()) is not None and h.status == "failed", WAIT_S)
    finally:
        assert svc.close() == 0
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert any(f"Unknown database '{name}'" in e and "a human must fix" in e for e in errors)


def test_future_health_is_refused_and_does_not_freeze_the_table(
    tmp_path: Path, router_endpoint: str
) -> None:
    svc = _Store(_site(tmp_path, router_endpoint), router_endpoint)
    try:
        pub = svc.client.publisher(keys.health_key("lab", "probe", "main"), Health)
        assert wait_until(pub.has_subscribers)
        base = Health(
            **{**EX[Health].to_dict(), "site": "lab", "service": "probe", "instance": "main"}
        )
        now = time.time_ns()
        pub.put(dataclasses.replace(base, t_ns=now, status="ok"))
        pub.put(dataclasses.replace(base, t_ns=now + 3600 * 10**9, status="failed"))
        pub.put(dataclasses.replace(base, t_ns=now + 1, status="degraded"))
        assert wait_until(
            lambda: (h := svc.last()) is not None and h.counters.get("rejected_future") == 1
        )
    finally:
        assert svc.close() == 0
    con = sqlite3.connect(tmp_path / "var" / "roadtwin.sqlite3")
    try:
        rows = con.execute("SELECT status, t_ns FROM health WHERE service='probe'").fetchall()
    finally:
        con.close()
    assert rows == [("degraded", now + 1)]
