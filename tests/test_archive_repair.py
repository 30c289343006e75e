"""The archiver finishes what a killed archiver left (issue 22): real .mcap files of a writer
killed by SIGKILL, repaired into files mcap's indexed reader reads (with the summary), empty
files removed, and what a restart receives again from the bus caches not archived twice."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from roadtwin.archive.repair import COMPLETE, REMOVED, REPAIRED, repair_dir, repair_file
from roadtwin.archive.service import Archiver, ArchiverSettings
from roadtwin.archive.writer import ArchiveWriter
from roadtwin.archive_format.reader import read_archive
from test_archive import T0_NS, stream

#: Messages the killed writer flushed (in chunks on disk) before it was killed.
FLUSHED = 210

KILLED_WRITER = f"""
import sys, time
sys.path.insert(0, {str(Path(__file__).parent)!r})
from roadtwin.archive.writer import ArchiveWriter
from test_archive import stream
w = ArchiveWriter(sys.argv[1], "lab", chunk_size=1 << 20, flush_s=3600)
items = stream({FLUSHED + 40})
for i, (key, msg, log_ns) in enumerate(items[:{FLUSHED}]):
    w.write(key, msg, log_ns)
    if i % 50 == 49:
        w.flush()
w.flush()
for key, msg, log_ns in items[{FLUSHED}:]:
    w.write(key, msg, log_ns)  # in memory only: lost with the kill
print("written", flush=True)
time.sleep(60)
"""


def _killed_file(tmp_path: Path) -> Path:
    d = tmp_path / "archive"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(d)],
                            stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "written"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    (path,) = sorted(d.glob("*.mcap"))
    return path


def _indexed(path: Path) -> tuple[int, int]:
    """(roadtwin messages, all messages) read by mcap's indexed reader, with the summary."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        msgs = list(reader.iter_messages())
    return sum(ch.topic.startswith("roadtwin/") for _s, ch, _m in msgs), len(msgs)


def test_a_killed_writers_file_is_rewritten_into_an_indexed_file(tmp_path: Path) -> None:
    path = _killed_file(tmp_path)
    with open(path, "rb") as fh, pytest.raises(Exception):  # noqa: B017
        list(make_reader(fh).iter_messages())  # an indexed reader refuses it as it is
    before, _ = read_archive(path, roadtwin_only=True)
    assert len(before) == FLUSHED
    report = repair_file(path)
    assert report.action == REPAIRED and report.messages > FLUSHED
    ours, total = _indexed(path)
    assert ours == FLUSHED and total == report.messages
    after, _ = read_archive(path, roadtwin_only=True)
    assert [(a.topic, a.t_ns, a.payload) for a in after] == \
        [(b.topic, b.t_ns, b.payload) for b in before]  # fmt: skip
    assert repair_file(path).action == COMPLETE  # idempotent: now it has its footer


def test_a_file_without_messages_is_removed_and_complete_files_are_left(tmp_path: Path) -> None:
    d = tmp_path / "archive"
    with ArchiveWriter(d, "lab") as w:
        for key, msg, log_ns in stream(20):
            w.write(key, msg, log_ns)
    (good,) = d.glob("*.mcap")
    size = good.stat().st_size
    empty = d / "lab-20240101T000000.000000Z-0009.mcap"
    empty.write_bytes(b"")
    header_only = d / "lab-20240101T000000.000000Z-0010.mcap"
    header_only.write_bytes(b"\x89MCAP0\r\n\x01")
    reports = {r.path.name: r.action for r in repair_dir(d)}
    assert reports == {empty.name: REMOVED, header_only.name: REMOVED}
    assert sorted(d.glob("*")) == [good] and good.stat().st_size == size


def test_a_restarted_archiver_repairs_and_drops_what_it_receives_again(tmp_path: Path) -> None:
    path = _killed_file(tmp_path)
    settings = ArchiverSettings(site="lab", dir=path.parent, health_interval_s=0.05)
    # the archiver's clock: just after the killed writer's last message
    archiver = Archiver(settings, clock_ns=lambda: T0_NS + 10 * 1_000_000_000)
    archiver.recover_files()
    assert archiver.counters["repaired_files"] == 1
    # the bus caches send the last messages again, then new ones come
    items = stream(FLUSHED + 40)
    for key, msg, log_ns in items:
        archiver._write(key, msg, log_ns)  # the worker's call, on this thread
    archiver.close()
    assert archiver.counters["duplicates"] == FLUSHED
    assert archiver.counters["written"] == 40
    got, _ = read_archive(path.parent, roadtwin_only=True)
    ids = [(g.topic, g.t_ns) for g in got]
    assert len(ids) == len(set(ids)) == FLUSHED + 40
