"""`roadtwin up` supervising its children (issue 10), with real processes, router and stores.

- a killed child is restarted, reported, counted in up's Health, and the pipeline keeps storing;
- a child that keeps failing (its UDP port taken) makes up stop everything and exit 1;
- an unwritable archive directory: the archiver stays up, degraded, counting what it drops,
  and the store keeps storing;
- a MySQL database that does not exist: up says so loudly and exits 1.
"""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import sqlite3
import subprocess
import threading
import time
import uuid
from pathlib import Path

import pytest

from helpers import start_up, up_pids, up_site
from netutil import wait_until
from roadtwin.config import load_site
from roadtwin.up import RestartPolicy, run_up

pytestmark = pytest.mark.integration

#: Bound of any wait for the stack (a hang guard, not a speed assertion).
WAIT_S = 150.0  # a hang guard: `up` on a busy 2-core host can take a minute to start


class _Lines:
    """Reads a process's stdout on a thread; ``text()`` is everything read so far."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self._buf: list[str] = []
        self._lock = threading.Lock()
        assert proc.stdout is not None
        self._thread = threading.Thread(target=self._read, args=(proc.stdout,), daemon=True)
        self._thread.start()

    def _read(self, stream: io.TextIOBase) -> None:
        for line in stream:
            with self._lock:
                self._buf.append(line)

    def text(self) -> str:
        with self._lock:
            return "".join(self._buf)

    def join(self) -> str:
        self._thread.join(WAIT_S)
        return self.text()


def _stop(proc: subprocess.Popen[str]) -> int:
    proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout=WAIT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise


def _count(db: Path, sql: str, *args: object) -> int:
    con = sqlite3.connect(db)
    try:
        return int(con.execute(sql, args).fetchone()[0])
    finally:
        con.close()


def test_a_killed_child_is_restarted_and_the_pipeline_keeps_storing(tmp_path: Path) -> None:
    site = up_site(tmp_path, 0.5)
    db = tmp_path / "var" / "roadtwin.sqlite3"
    proc = start_up(site)
    out = _Lines(proc)
    try:
        assert wait_until(lambda: "logs:" in out.text(), WAIT_S), out.text()
        pids = up_pids(out.text())
        for name in ("locator", "pose-fusion"):
            os.kill(pids[name], signal.SIGKILL)
            assert wait_until(lambda n=name: f"{n} restarted" in out.text(), WAIT_S), out.text()
        assert f"locator (pid {pids['locator']}) was killed by SIGKILL" in out.text()
        # Poses stored after both restarts: the pipeline works again end to end.
        t_restart = time.time_ns()
        assert wait_until(
            lambda: (
                db.exists()
                and _count(db, "SELECT COUNT(*) FROM machine_pose WHERE t_ns > ?", t_restart) >= 10
            ),
            WAIT_S,
        ), out.text()

        # up's own Health, stored by the twin-store, counts the restarts.
        def up_counters() -> dict[str, int]:
            con = sqlite3.connect(db)
            try:
                row = con.execute("SELECT counters_json FROM health WHERE service='up'").fetchone()
            finally:
                con.close()
            return json.loads(row[0]) if row else {}

        assert wait_until(lambda: up_counters().get("restarts", 0) == 2, WAIT_S)
        got = up_counters()
        assert got["restarts.locator"] == 1 and got["restarts.pose-fusion"] == 1
        assert got["restarts.twin-store"] == 0 and got["restarts.router"] == 0
        rc = _stop(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = out.join()
    assert rc == 0, text  # restarts that worked are not a failed run
    assert "stopped" in text


def test_a_child_that_keeps_failing_stops_the_stack_nonzero(tmp_path: Path) -> None:
    site = up_site(tmp_path, 0.5)
    port = load_site(site).ingest.udp_port
    out = io.StringIO()
    stop = threading.Event()
    result: list[int] = []
    policy = RestartPolicy(backoff_s=0.2, backoff_max_s=0.4, limit=2, window_s=120.0)
    runner = threading.Thread(
        target=lambda: result.append(run_up(site, None, None, out=out, stop=stop, policy=policy)),
        daemon=True,
    )
    runner.start()
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert wait_until(lambda: "logs:" in out.getvalue(), WAIT_S), out.getvalue()
        os.kill(up_pids(out.getvalue())["uwb-ingest"], signal.SIGKILL)

        def take_port() -> bool:  # the port is free once the killed process is gone
            try:
                blocker.bind(("127.0.0.1", port))
            except OSError:
                return False
            return True

        assert wait_until(take_port, WAIT_S)
        runner.join(WAIT_S)
        assert not runner.is_alive(), out.getvalue()
    finally:
        stop.set()
        runner.join(WAIT_S)
        blocker.close()
    text = out.getvalue()
    assert result == [1], text
    assert "uwb-ingest keeps failing: 3 exits" in text
    assert "cannot bind UDP" in text  # the cause, quoted from its log
    assert text.count("uwb-ingest restarted") == 2
    assert "stopped" in text


def test_unwritable_archive_degrades_the_archiver_and_the_store_keeps_storing(
    tmp_path: Path,
) -> None:
    blocked = tmp_path / "archive-is-a-file"
    blocked.write_text("a file where the archive directory should be\n")
    site = up_site(tmp_path, 0.5, archive={"dir": str(blocked)})
    proc = start_up(site, "--duration", "8")
    try:
        rc = proc.wait(timeout=WAIT_S + 8)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = proc.stdout.read() if proc.stdout else ""
    assert rc == 0, text
    assert "archiver reports DEGRADED" in text and "dropped_disk=" in text, text
    assert "restarted" not in text and "exited" not in text  # nothing died
    db = tmp_path / "var" / "roadtwin.sqlite3"
    assert _count(db, "SELECT COUNT(*) FROM machine_pose") >= 20
    con = sqlite3.connect(db)
    try:
        status, counters = con.execute(
            "SELECT status, counters_json FROM health WHERE service='archiver'"
        ).fetchone()
    finally:
        con.close()
    counters = json.loads(counters)
    # Its last Health (the final "stopping"; "degraded" before, as up printed): what it dropped
    # is counted, nothing reached the disk, and the process stopped as asked.
    assert status == "stopping"
    assert counters["dropped_disk"] > 0 and counters["disk_errors"] > 0
    assert counters["on_disk"] == 0
    assert blocked.read_text().startswith("a file where")


def test_missing_mysql_database_is_loud_and_exits_nonzero(tmp_path: Path) -> None:
    name = f"rt_missing_{uuid.uuid4().hex[:10]}"
    site = up_site(tmp_path, 0.5)
    proc = start_up(site, "--mysql", f"mysql://root@127.0.0.1:3306/{name}", "--duration", "5")
    try:
        rc = proc.wait(timeout=WAIT_S + 5)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = proc.stdout.read() if proc.stdout else ""
    assert rc == 1, text
    assert "twin-store reports FAILED" in text, text
    assert f"Unknown database '{name}'" in text
    assert "the run failed: twin-store reported FAILED" in text
    # Rows were kept in the spool meanwhile, not lost.
    assert list((tmp_path / "var" / "spool").glob("seg-*.jsonl"))
