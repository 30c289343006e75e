"""Crashes lose nothing (issue 22), on the real processes `roadtwin up` starts and restarts.

During one run, twin-store, archiver, locator and pose-fusion are each killed with SIGKILL in
turn; up restarts them. A reference client (the viewer identity) keeps every pose published.
Then:

- every pose of the reference is in the store (machine_pose) and in the archive (.mcap), once;
- the archive's files are all valid indexed files (the killed archiver's file was repaired);
- around the locator's and pose-fusion's restarts the store has no hole longer than
  MAX_RESTART_HOLE_S of pose time (they start warm from the bus caches).
"""

from __future__ import annotations

import itertools
import os
import signal
import sqlite3
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from helpers import start_up, up_pids, up_site
from netutil import wait_until
from roadtwin import keys
from roadtwin.archive_format.reader import read_archive
from roadtwin.bus import Bus
from roadtwin.config import load_site
from roadtwin.messages import Message
from test_supervision_up import _Lines, _stop

pytestmark = pytest.mark.integration

#: Bound of any wait (a hang guard, not a speed assertion): `up` on a busy 2-core host (load
#: average ~20) took over a minute to print its logs line.
WAIT_S = 150.0
#: The longest hole in the stored poses a locator or pose-fusion restart may leave (s).
MAX_RESTART_HOLE_S = 1.0
#: The pose period of the simulated site is 0.1 s: a hole is the step between two poses.
POSE_PERIOD_S = 0.1
NS = 1_000_000_000
KILLED = ("twin-store", "archiver", "locator", "pose-fusion")


class Reference:
    """Every pose the bus delivers to a viewer: (machine, t_ns)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.poses: set[tuple[str, int]] = set()

    def __call__(self, _key: str, msg: Message) -> None:
        with self._lock:
            self.poses.add((msg.machine, msg.t_ns))  # type: ignore[attr-defined]

    def snapshot(self) -> set[tuple[str, int]]:
        with self._lock:
            return set(self.poses)


def _rows(db: Path, sql: str, *args: object) -> list[tuple]:
    con = sqlite3.connect(db, timeout=10)
    try:
        return con.execute(sql, args).fetchall()
    except sqlite3.OperationalError:  # not created yet
        return []
    finally:
        con.close()


def _health_after(db: Path, service: str, t_ns: int) -> bool:
    rows = _rows(db, "SELECT t_ns FROM health WHERE service = ?", service)
    return bool(rows) and rows[0][0] > t_ns


def _holes(times_ns: list[int], start_ns: int, end_ns: int) -> float:
    """The longest step between two consecutive poses of [start_ns, end_ns] (s)."""
    inside = sorted(t for t in times_ns if start_ns <= t <= end_ns)
    return max((b - a for a, b in itertools.pairwise(inside)), default=0) / NS


def _where(missing: set[tuple[str, int]], kills: dict[str, tuple[int, int]], what: str) -> str:
    """Which kill a missing span follows (for the failure message)."""
    t = sorted(t for _m, t in missing)
    at = {n: round((t[0] - k) / NS, 2) for n, (k, _b) in kills.items()}
    return (f"{len(missing)} poses missing from the {what}, from {t[0]} to {t[-1]} "
            f"({(t[-1] - t[0]) / NS:.1f} s); first one s after each kill: {at}")


def test_kill_9_in_turn_loses_no_pose_and_stores_none_twice(tmp_path: Path) -> None:
    site_path = up_site(tmp_path, 0.5)
    db = tmp_path / "var" / "roadtwin.sqlite3"
    archive = tmp_path / "var" / "archive"
    proc = start_up(site_path)
    out = _Lines(proc)
    ref = Reference()
    kills: dict[str, tuple[int, int]] = {}  # service -> (killed at, healthy again at), wall ns
    try:
        assert wait_until(lambda: "logs:" in out.text(), WAIT_S), out.text()
        pids = up_pids(out.text())
        resolved = load_site(tmp_path / "var" / "up" / "site.toml")
        with Bus(resolved.bus.for_identity("viewer.main")) as viewer:
            viewer.subscribe(keys.kind_wildcard(resolved.name, keys.KIND_POSE), ref)
            assert wait_until(lambda: len(_rows(db, "SELECT 1 FROM machine_pose")) >= 20,
                              WAIT_S), out.text()  # fmt: skip
            for name in KILLED:
                pid = pids[name]
                killed_ns = time.time_ns()
                os.kill(pid, signal.SIGKILL)
                assert wait_until(lambda n=name, p=pid: f"{n} (pid {p}) was killed" in out.text(),
                                  WAIT_S), out.text()  # fmt: skip
                assert wait_until(lambda n=name, k=killed_ns: _health_after(db, n, k), WAIT_S), \
                    out.text()  # fmt: skip
                # poses flow again: 2 s of them after the restart
                back_ns = time.time_ns()
                n = len(ref.snapshot())
                assert wait_until(lambda n=n: len(ref.snapshot()) >= n + 2 / POSE_PERIOD_S,
                                  WAIT_S)  # fmt: skip
                kills[name] = (killed_ns, back_ns)
                for line in out.text().splitlines():  # the new pid
                    if line.startswith(f"roadtwin up: {name} restarted (pid "):
                        pids[name] = int(line.split("(pid ")[1].split(";")[0])
            rc = _stop(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = out.join()
    assert rc == 0, text
    reference = ref.snapshot()
    assert len(reference) > 100
    stored = _rows(db, "SELECT machine, t_ns FROM machine_pose")
    assert len(stored) == len(set(stored)), "a pose stored twice"
    missing_store = reference - set(stored)
    assert not missing_store, _where(missing_store, kills, "store")
    files = sorted(archive.glob("*.mcap"))
    for f in files:  # every file indexed (the killed archiver's one repaired at its restart)
        with open(f, "rb") as fh:
            assert make_reader(fh).get_summary() is not None, f
    got, _ = read_archive(archive, roadtwin_only=True)
    archived = [(keys.parse_key_full(a.topic).id, a.t_ns) for a in got
                if keys.parse_key_full(a.topic).kind == keys.KIND_POSE]  # fmt: skip
    assert len(archived) == len(set(archived)), "a pose archived twice"
    missing_archive = reference - set(archived)
    assert not missing_archive, _where(missing_archive, kills, "archive")
    # a locator or pose-fusion restart: no hole in the stored poses over MAX_RESTART_HOLE_S
    times = sorted(t for _m, t in stored)
    for name in ("locator", "pose-fusion"):
        killed_ns, back_ns = kills[name]
        hole = _holes(times, killed_ns - 2 * NS, back_ns + 2 * NS)
        print(f"{name}: longest hole in the stored poses around its restart {hole:.2f} s")
        log = tmp_path / "var" / "up" / "logs" / f"{name}.log"
        warm = [ln for ln in log.read_text().splitlines() if "warm start" in ln]
        assert hole <= MAX_RESTART_HOLE_S + POSE_PERIOD_S, (name, hole, warm)
