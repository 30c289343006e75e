"""roadtwin.archive_format.mcap_scan on REAL .mcap files written by ArchiveWriter: the payloads
it hands back are exactly mcap's own reader's, in file order, in any batch size and from damaged
files."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from mcap.reader import make_reader

from roadtwin.archive_format.mcap_scan import ScanReport, scan_payloads
from test_archive import mcap_messages, stream, write_all

SCHEMAS = ["roadtwin.MachinePose", "roadtwin.TagFix", "roadtwin.PlcSample"]


def scanned(path: Path, batch: int = 200_000) -> tuple[dict[str, list[bytes]], ScanReport]:
    """Payloads per schema from scan_payloads."""
    report = ScanReport()
    out: dict[str, list[bytes]] = {s: [] for s in SCHEMAS}
    for name, payloads in scan_payloads([path], SCHEMAS, batch=batch, report=report):
        out[name] += [bytes(p) for p in payloads]
    return out, report


def expected(path: Path, keep=lambda rec: True) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {s: [] for s in SCHEMAS}
    for schema, _chan, rec in mcap_messages(path):
        if schema is not None and schema.name in out and keep(rec):
            out[schema.name].append(rec.data)
    return out


@pytest.mark.parametrize("batch", [7, 200_000])
def test_payloads_equal_mcaps_reader(tmp_path: Path, batch: int) -> None:
    """Many small chunks, the Foxglove channels beside."""
    (path,) = write_all(tmp_path, stream(900), chunk_size=3000).files
    got, report = scanned(path, batch)
    want = expected(path)
    assert all(want[s] for s in SCHEMAS)
    assert got == want
    assert report.messages == sum(len(v) for v in want.values()) and not report.damaged


def test_file_cut_inside_a_chunk(tmp_path: Path) -> None:
    (full,) = write_all(tmp_path / "full", stream(600), chunk_size=4000).files
    with open(full, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)  # fmt: skip
    cut = tmp_path / "cut.mcap"
    shutil.copyfile(full, cut)
    os.truncate(cut, chunks[-2].chunk_start_offset + chunks[-2].chunk_length // 2)
    got, report = scanned(cut)
    assert got == expected(full, lambda rec: rec.log_time <= chunks[-3].message_end_time)
    assert len(report.damaged) == 1 and report.damaged[0].startswith("cut.mcap")


def test_record_overrunning_its_chunk(tmp_path: Path) -> None:
    """A message whose length runs past its chunk: the messages before it are kept, the
    file is reported damaged, nothing after it is read."""
    (path,) = write_all(tmp_path, stream(400), chunk_size=4000, compression="none").files
    full = expected(path)
    victim = full["roadtwin.TagFix"][20]
    data = bytearray(path.read_bytes())
    at = data.index(victim)
    data[at - 30 : at - 22] = (2**40).to_bytes(8, "little")  # the record's length field
    path.write_bytes(bytes(data))
    got, report = scanned(path)
    cut = {s: [p for p in full[s] if data.index(p) < at] for s in SCHEMAS}
    assert got == cut and len(got["roadtwin.TagFix"]) == 20
    assert len(report.damaged) == 1 and report.damaged[0].startswith(path.name)
