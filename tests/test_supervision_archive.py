"""The archiver on a real full or unwritable disk, and future-dated input (issue 10).

Full disk: a 64 KiB tmpfs mounted for the test when running as root (root ignores permission
bits, so only a real full file system refuses it); otherwise a directory without write
permission. Unwritable: a regular file where the archive directory should be (refused to
anyone). In each case the archiver keeps running, drops and counts, reports "degraded", and
writes again once the disk takes data.
"""

from __future__ import annotations

import os
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from netutil import wait_until
from roadtwin import messages as m
from roadtwin.archive.service import Archiver, ArchiverSettings
from roadtwin.archive_format.reader import read_archive
from test_archive import stream

#: Bound of any wait (a hang guard, not a speed assertion).
WAIT_S = 30.0
#: Size of the full-disk tmpfs.
TMPFS_SIZE = "64k"


class _Running:
    """An Archiver running its loop on a thread, its Health kept."""

    def __init__(self, directory: Path) -> None:
        self.health: list[m.Health] = []
        settings = ArchiverSettings(
            site="lab", dir=directory, chunk_size=2048, flush_s=0.05, health_interval_s=0.05
        )
        self.archiver = Archiver(settings, self.health.append)  # type: ignore[arg-type]
        self.stop = threading.Event()
        self.code: list[int] = []
        self.thread = threading.Thread(
            target=lambda: self.code.append(self.archiver.run(self.stop)), daemon=True
        )
        self.thread.start()
        self.items = stream(700)
        self.sent = 0

    def feed(self, n: int) -> None:
        for _ in range(n):
            key, msg, _ = self.items[self.sent % len(self.items)]
            self.archiver.on_message(key, msg)
            self.sent += 1

    def last(self) -> m.Health | None:
        return self.health[-1] if self.health else None

    def status_is(self, status: str) -> bool:
        h = self.last()
        return h is not None and h.status == status

    def close(self) -> int:
        self.stop.set()
        self.thread.join(WAIT_S)
        assert not self.thread.is_alive()
        return self.code[0]


@pytest.fixture
def full_disk(tmp_path: Path) -> Iterator[tuple[Path, str]]:
    """(directory, kind): kind "tmpfs" (root: a 64 KiB file system) or "readonly"."""
    d = tmp_path / "small"
    d.mkdir()
    if os.geteuid() == 0:
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={TMPFS_SIZE}", "tmpfs", str(d)],
                       check=True)  # fmt: skip
        try:
            yield d, "tmpfs"
        finally:
            subprocess.run(["umount", "-l", str(d)], check=False)
    else:
        d.chmod(0o555)
        try:
            yield d, "readonly"
        finally:
            d.chmod(0o755)


def _free(directory: Path, kind: str) -> None:
    """Make the disk take data again."""
    if kind == "tmpfs":
        for p in directory.iterdir():
            p.unlink()
    else:
        directory.chmod(0o755)


def test_full_disk_degrades_drops_counts_and_recovers(full_disk: tuple[Path, str]) -> None:
    directory, kind = full_disk
    run = _Running(directory)
    try:

        def fill() -> bool:
            run.feed(50)
            time.sleep(0.01)
            return run.status_is("degraded")

        assert wait_until(fill, WAIT_S), run.last()
        h = run.last()
        assert h is not None
        assert h.counters["disk_errors"] >= 1 and h.counters["dropped_disk"] >= 1
        assert run.thread.is_alive()  # never exits for a disk
        dropped = h.counters["dropped_disk"]
        run.feed(100)  # while it fails, what comes is dropped and counted
        assert wait_until(lambda: run.last().counters["dropped_disk"] >= dropped + 100)  # type: ignore[union-attr]
        _free(directory, kind)
        on_disk = h.counters["on_disk"]

        def recovered() -> bool:
            run.feed(5)
            time.sleep(0.02)
            last = run.last()
            return last is not None and last.status == "ok" and last.counters["on_disk"] > on_disk

        assert wait_until(recovered, WAIT_S), run.last()
        assert run.close() == 0
    finally:
        run.stop.set()
    # What was written after the recovery is in a readable file with its footer.
    got, _ = read_archive(directory, roadtwin_only=True)
    assert got


def test_a_file_where_the_directory_should_be(tmp_path: Path) -> None:
    blocked = tmp_path / "archive"
    blocked.write_text("not a directory\n")
    run = _Running(blocked)
    try:

        def degraded() -> bool:
            run.feed(10)
            time.sleep(0.01)
            return run.status_is("degraded")

        assert wait_until(degraded, WAIT_S)
        h = run.last()
        assert h is not None and h.counters["files"] == 0 and h.counters["dropped_disk"] >= 1
        blocked.unlink()  # the operator fixes it: the next retry opens a file

        def recovered() -> bool:
            run.feed(5)
            time.sleep(0.02)
            return run.status_is("ok")

        assert wait_until(recovered, WAIT_S)
        assert run.close() == 0
    finally:
        run.stop.set()
    got, _ = read_archive(blocked, roadtwin_only=True)
    assert len(got) > 0


def test_future_dated_messages_are_refused_and_counted(tmp_path: Path) -> None:
    run = _Running(tmp_path / "arch")
    try:
        key, msg, _ = next(x for x in run.items if isinstance(x[1], m.Health))
        future = m.Health(**{**msg.to_dict(), "t_ns": time.time_ns() + 3600 * 10**9})
        run.archiver.on_message(key, future)
        run.feed(7)
        assert wait_until(lambda: (run.last() or msg).counters.get("rejected_future") == 1)
        assert run.close() == 0
    finally:
        run.stop.set()
    got, _ = read_archive(tmp_path / "arch", roadtwin_only=True)
    assert len(got) == 7
    assert future.t_ns not in {g.t_ns for g in got}
    assert run.archiver.counters["received"] == 8 and run.archiver.counters["written"] == 7


def test_a_full_disk_gets_no_empty_files_from_the_retries(full_disk: tuple[Path, str]) -> None:
    """Issue 22: every retry on a full disk opened a file that stayed behind with 0 bytes."""
    directory, kind = full_disk
    if kind != "tmpfs":
        pytest.skip("needs a real full file system (root: tmpfs)")
    run = _Running(directory)
    try:

        def retried() -> bool:
            run.feed(50)
            time.sleep(0.05)
            h = run.last()
            return h is not None and h.counters["disk_errors"] >= 3

        assert wait_until(retried, WAIT_S), run.last()
        files = sorted(directory.glob("*.mcap"))
        # the file the disk filled (its chunks on disk), and no file of a failed retry
        assert len(files) == 1, [(f.name, f.stat().st_size) for f in files]
        got, _ = read_archive(files[0], roadtwin_only=True)
        assert got
    finally:
        run.stop.set()
        run.thread.join(WAIT_S)
