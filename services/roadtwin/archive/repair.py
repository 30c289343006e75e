"""Finish the ``.mcap`` files a killed archiver left open (issue 22).

A file whose writer was killed (SIGKILL, power loss) holds every chunk cut before the kill but
has no summary and no footer: roadtwin's own reader reads it (it stops at the tail), but an
indexed reader (``mcap.reader.make_reader(...).iter_messages()``, Foxglove) refuses it. At
start, before it writes anything, the archiver runs :func:`repair_dir` on its folder:

- a file that ends with the MCAP magic (a footer) is left alone;
- a file with messages but no footer is rewritten into a valid, indexed file: every record
  read up to the damaged tail (schemas, channels, messages in file order with their sequence
  numbers, log and publish times, metadata, attachments) into ``<name>.repair``, flushed and
  fsync'd, then renamed over the original (an atomic replace: a crash during the repair
  leaves the original, repaired at the next start);
- a file without a single message (a full disk refused its first chunk) is removed.

What the tail held after its last complete chunk is lost (at most one chunk, see
roadtwin.archive.writer); the report says how many bytes were unreadable.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from roadtwin.archive_format.reader import TAIL_ERRORS

_log = logging.getLogger(__name__)

#: The MCAP magic that opens and ends every complete file.
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Suffix of the file a repair writes before it replaces the original.
REPAIR_SUFFIX = ".repair"
#: Chunk size of a repaired file (bytes, uncompressed).
REPAIR_CHUNK_BYTES = 1 << 20

#: What :func:`repair_file` did.
COMPLETE = "complete"
REPAIRED = "repaired"
REMOVED = "removed"


@dataclass(frozen=True)
class RepairReport:
    """The outcome for one file: ``action`` (complete, repaired, removed), the messages it
    holds now, and the bytes of a damaged tail that could not be read."""

    path: Path
    action: str
    messages: int = 0
    unread_bytes: int = 0


def is_complete(path: Path) -> bool:
    """True when the file ends with the MCAP magic (a footer was written)."""
    try:
        size = path.stat().st_size
        if size < 2 * len(MCAP_MAGIC):
            return False
        with open(path, "rb") as fh:
            fh.seek(size - len(MCAP_MAGIC))
            return fh.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


def _records(fh: IO[bytes]) -> Iterator[object]:
    """Every record up to the end or the damaged tail (chunks expanded)."""
    records = StreamReader(fh).records
    while True:
        try:
            yield next(records)
        except StopIteration:
            return
        except TAIL_ERRORS:
            return


def repair_file(path: str | os.PathLike[str]) -> RepairReport:
    """Leave a complete file, rewrite one without a footer, remove one without messages."""
    path = Path(path)
    if is_complete(path):
        return RepairReport(path, COMPLETE)
    tmp = path.with_name(path.name + REPAIR_SUFFIX)
    size = path.stat().st_size
    messages = 0
    good_end = 0
    with open(path, "rb") as src, open(tmp, "wb") as out:
        writer = Writer(out, chunk_size=REPAIR_CHUNK_BYTES, compression=CompressionType.ZSTD)
        writer.start(profile="", library="roadtwin.archive.repair")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for record in _records(src):
            good_end = src.tell()
            if isinstance(record, Schema):
                if record.id not in schema_ids:
                    schema_ids[record.id] = writer.register_schema(
                        record.name, record.encoding, bytes(record.data))
            elif isinstance(record, Channel):
                if record.id not in channel_ids:
                    channel_ids[record.id] = writer.register_channel(
                        record.topic, record.message_encoding,
                        schema_ids.get(record.schema_id, 0), dict(record.metadata))  # fmt: skip
            elif isinstance(record, Message):
                cid = channel_ids.get(record.channel_id)
                if cid is None:  # cannot happen in a file of ours; skip, do not guess
                    continue
                writer.add_message(cid, log_time=record.log_time, data=bytes(record.data),
                                   publish_time=record.publish_time,
                                   sequence=record.sequence)  # fmt: skip
                messages += 1
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
            elif isinstance(record, Attachment):
                writer.add_attachment(create_time=record.create_time, log_time=record.log_time,
                                      name=record.name, media_type=record.media_type,
                                      data=bytes(record.data))  # fmt: skip
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    if messages == 0:
        with contextlib.suppress(OSError):
            tmp.unlink()
        path.unlink()
        _log.warning("archive: removed %s: no message in it (%d bytes)", path, size)
        return RepairReport(path, REMOVED)
    os.replace(tmp, path)
    unread = max(size - good_end, 0)
    _log.warning("archive: %s had no footer (its writer was stopped); rewritten as an indexed "
                 "file with its %d messages (%d bytes of a damaged tail unread)", path, messages,
                 unread)  # fmt: skip
    return RepairReport(path, REPAIRED, messages, unread)


def repair_dir(directory: str | os.PathLike[str]) -> list[RepairReport]:
    """:func:`repair_file` on every ``*.mcap`` of ``directory`` without a footer (a missing
    or unreadable folder: nothing to do); leftovers of an interrupted repair are removed."""
    folder = Path(directory)
    try:
        for stale in folder.glob(f"*.mcap{REPAIR_SUFFIX}"):
            stale.unlink()
        files = sorted(folder.glob("*.mcap"))
    except OSError:
        return []
    out = []
    for f in files:
        if is_complete(f):
            continue
        try:
            out.append(repair_file(f))
        except OSError as exc:  # a full or read-only disk: leave the file as it is
            _log.error("archive: cannot repair %s: %s", f, exc)
            with contextlib.suppress(OSError):
                f.with_name(f.name + REPAIR_SUFFIX).unlink()
    return out
