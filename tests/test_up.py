"""`roadtwin up` as a user runs it: a subprocess on its own ports and var_dir.

Checks: it stores poses in the embedded SQLite, exits 0, leaves no process behind; SIGINT in
the middle stops everything (up included) within its 5 s stop budget. Also the resolved site
file and the TOML writer it relies on.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import stat
import subprocess
import tomllib
from pathlib import Path

import pytest

from helpers import STOP_GUARD_S, start_up, up_pids, up_site
from roadtwin.config import load_site
from roadtwin.up import dump_toml, redact_url, resolve_site

pytestmark = pytest.mark.integration

#: `up` must be gone this long after SIGINT (a hang guard; its own budget, 4.5 s by default, is
#: raised to STOP_GUARD_S by start_up and measured by tests/bench/bench_up_stop.py).
STOP_LIMIT_S = STOP_GUARD_S + 10.0
#: Upper bound for the whole `up --duration` run: start-up + duration + stop.
RUN_LIMIT_S = 240.0


def _alive(pid: int) -> bool:
    """True if pid exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _processes_mentioning(text: str) -> list[int]:
    """Live processes whose command line contains ``text`` (this test's own paths)."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd and _alive(int(d.name)):
            found.append(int(d.name))
    return found


def test_up_runs_stores_poses_and_leaves_nothing(tmp_path: Path) -> None:
    site = up_site(tmp_path, 1.0)
    proc = start_up(site, "--duration", "8")
    out, _ = proc.communicate(timeout=RUN_LIMIT_S)
    assert proc.returncode == 0, out
    pids = up_pids(out)
    expected = {"router", "twin-store", "archiver", "foxglove", "dashboard", "pose-fusion",
                "plc-collector", "locator", "uwb-ingest"}  # fmt: skip
    assert expected | {"sim-anchors", "plc-sim"} == set(pids), out
    assert "-> ws://127.0.0.1:" in out  # the Foxglove URL in the table
    # the twin view, secured by default: TLS, an operator login whose password is in a 0600 file
    pw_file = tmp_path / "var" / "up" / "dashboard" / "operator.password"
    assert "twin view: https://127.0.0.1:" in out and str(pw_file) in out
    assert stat.S_IMODE(os.stat(pw_file).st_mode) == 0o600
    password = pw_file.read_text().strip()
    logs = "".join(p.read_text() for p in (tmp_path / "var" / "up" / "logs").glob("*.log"))
    assert password not in out and password not in logs
    assert "sqlite " + str(tmp_path / "var" / "roadtwin.sqlite3") in out
    assert [p for p in pids.values() if _alive(p)] == []
    assert _processes_mentioning(str(tmp_path)) == []
    # Poses of RH1 in the SQLite store, at the 10 Hz blink rate for several seconds.
    db = sqlite3.connect(tmp_path / "var" / "roadtwin.sqlite3")
    try:
        (n_pose,) = db.execute("SELECT COUNT(*) FROM machine_pose WHERE machine='RH1'").fetchone()
        (n_fix,) = db.execute("SELECT COUNT(*) FROM tag_fix").fetchone()
        services = {r[0] for r in db.execute("SELECT service FROM health")}
    finally:
        db.close()
    assert n_pose >= 20, out
    assert n_fix >= 3 * 20
    assert expected - {"router"} <= services
    # The archive got written and closed.
    assert list((tmp_path / "var" / "archive").glob("*.mcap"))


def test_sigint_stops_every_child_cleanly(tmp_path: Path) -> None:
    site = up_site(tmp_path, 1.0)
    proc = start_up(site)
    assert proc.stdout is not None
    lines = []
    for line in proc.stdout:  # until the table and the log line are printed: all started
        lines.append(line)
        if line.startswith("logs:"):
            break
    text = "".join(lines)
    pids = up_pids(text)
    assert len(pids) == 11, text  # 9 services (plc-collector, foxglove, dashboard), anchors and plc-sim
    assert all(_alive(p) for p in pids.values())
    proc.send_signal(signal.SIGINT)
    try:
        rc = proc.wait(timeout=STOP_LIMIT_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    rest = proc.stdout.read()
    assert rc == 0, text + rest
    assert "stopped" in rest
    assert [n for n, p in pids.items() if _alive(p)] == []
    assert _processes_mentioning(str(tmp_path)) == []


def test_resolved_site_sets_mysql_url_and_anchor_epoch(tmp_path: Path) -> None:
    site = up_site(tmp_path, 1.0)
    cfg, path = resolve_site(site, "mysql://w:secret@db:3306/rt", epoch_unix_ns=123)
    assert path == tmp_path / "var" / "up" / "site.toml"
    assert cfg.store.url == "mysql://w:secret@db:3306/rt"
    assert cfg.ingest.clock_epoch_unix_ns == 123
    assert cfg.anchors == load_site(site).anchors
    assert redact_url(cfg.store.url) == "mysql://w@db:3306/rt"
    assert redact_url("mysql://w@db/rt") == "mysql://w@db/rt"


def test_dump_toml_round_trips_the_default_and_example_sites() -> None:
    from importlib import resources

    texts = [resources.files("roadtwin").joinpath("data/site_default.toml").read_text("utf-8")]
    example = Path(__file__).resolve().parents[1] / "deploy" / "site.example.toml"
    texts.append(example.read_text("utf-8"))
    for text in texts:
        data = tomllib.loads(text)
        assert tomllib.loads(dump_toml(data)) == data
