"""A fast sequential scan of MCAP files for bulk readers: the raw payloads of chosen schemas.

``roadtwin stats`` reads millions of messages of one schema; going through mcap's
``StreamReader`` costs a Python object per record and a ``json.loads`` per payload. This scan
walks the records itself (``struct`` on the decompressed chunk, no object per message) and
hands back the payload bytes in batches, which the caller decodes in one go
(``polars.read_ndjson`` over the joined lines).

Like :mod:`roadtwin.archive_format.reader` it reads every file from its start and never needs the
summary, so a file whose writer was killed yields every complete chunk; where reading stopped
is counted in :class:`ScanReport`. Files are taken in the order given (``archive_files`` sorts
a folder by name, i.e. by rotation time); within a file, payloads come in file order.

MCAP record layout used here (https://mcap.dev/spec): a record is opcode (u8), length (u64),
content. Schema 0x03: id u16, name str, encoding str, data bytes(u32). Channel 0x04: id u16,
schema_id u16, topic str, ... Message 0x05: channel_id u16, sequence u32, log_time u64,
publish_time u64, data (the rest). Chunk 0x06: start u64, end u64, uncompressed_size u64,
crc u32, compression str, records bytes(u64). Footer 0x02. Strings are u32 length + UTF-8.

Pure standard library plus zstandard / lz4 (mcap's own dependencies); no roadtwin service.
"""

from __future__ import annotations

import mmap
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import zstandard

MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
_HEAD = struct.Struct("<BQ")
_U16 = struct.Struct("<H")
_U16X2 = struct.Struct("<HH")
_U32 = struct.Struct("<I")
#: Chunk: message start/end time, uncompressed size, crc, length of the compression name.
_CHUNK_HEAD = struct.Struct("<QQQII")
_U64 = struct.Struct("<Q")
#: opcode u8 + length u64 + channel_id u16: the start of a Message record.
_MSG_HEAD = struct.Struct("<BQH")
#: Bytes of a Message record's content before its data.
_MSG_FIXED = 2 + 4 + 8 + 8


@dataclass
class ScanReport:
    """What a scan read: messages kept, files, and the files that ended early."""

    messages: int = 0
    files: int = 0
    damaged: list[str] = field(default_factory=list)

    def summary(self) -> str:
        text = f"{self.messages} messages from {self.files} file(s)"
        if self.damaged:
            text += f"; {len(self.damaged)} ended early: " + "; ".join(self.damaged)
        return text


class _TruncatedError(Exception):
    pass


def _str(buf: bytes, off: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    end = off + 4 + n
    if end > len(buf):
        raise _TruncatedError
    return bytes(buf[off + 4 : end]).decode("utf-8"), end


class _FileScan:
    """State of one file: schema and channel tables, the wanted channel ids."""

    def __init__(self, want: frozenset[str]) -> None:
        self.want = want
        self.schema_names: dict[int, str] = {}
        self.channel_schema: dict[int, str] = {}  # channel id -> wanted schema name
        self.pending: dict[int, int] = {}  # channel id -> schema id not yet seen

    def schema(self, buf: bytes, off: int) -> None:
        (sid,) = _U16.unpack_from(buf, off)
        name, _ = _str(buf, off + 2)
        self.schema_names[sid] = name
        for cid, s in list(self.pending.items()):
            if s == sid:
                del self.pending[cid]
                if name in self.want:
                    self.channel_schema[cid] = name

    def channel(self, buf: bytes, off: int) -> None:
        cid, sid = _U16X2.unpack_from(buf, off)
        name = self.schema_names.get(sid)
        if name is None:
            self.pending[cid] = sid
        elif name in self.want:
            self.channel_schema[cid] = name

    def records(self, buf: bytes, out: dict[str, list[bytes]]) -> int:
        """Scan the records of a chunk; payloads of wanted channels into ``out``. -> count."""
        n, off, end = 0, 0, len(buf)
        chans = self.channel_schema
        unpack = _MSG_HEAD.unpack_from
        while off + 11 <= end:
            op, ln, cid = unpack(buf, off)
            body = off + 9
            nxt = body + ln
            if nxt > end:
                raise _TruncatedError
            if op == _OP_MESSAGE:
                name = chans.get(cid)
                if name is not None:
                    out[name].append(buf[body + _MSG_FIXED : nxt])
                    n += 1
            elif op == _OP_SCHEMA:
                self.schema(buf, body)
            elif op == _OP_CHANNEL:
                self.channel(buf, body)
            off = nxt
        if off != end:
            raise _TruncatedError
        return n


_ZSTD = zstandard.ZstdDecompressor()


def _decompress(compression: bytes, data: memoryview, size: int) -> bytes:
    if compression == b"":
        return bytes(data)  # payloads must not point into the file's map
    if compression == b"zstd":
        return _ZSTD.decompress(data, max_output_size=size)
    if compression == b"lz4":
        import lz4.frame

        return bytes(lz4.frame.decompress(data))
    raise ValueError(f"unknown chunk compression {bytes(compression)!r}")


def scan_payloads(
    files: Iterable[str | os.PathLike[str]],
    schema_names: Iterable[str],
    *,
    batch: int = 200_000,
    report: ScanReport | None = None,
) -> Iterator[tuple[str, list[bytes]]]:
    """Yield ``(schema name, payloads)`` batches of at most about ``batch`` payloads.

    ``payloads`` are bytes-like (``b"\\n".join`` them for ``polars.read_ndjson``); a batch is
    only valid until the next one is asked for. ``report`` counts what was read.
    """
    want = frozenset(schema_names)
    report = report if report is not None else ScanReport()
    out: dict[str, list[bytes]] = {name: [] for name in want}

    def flush() -> Iterator[tuple[str, list[bytes]]]:
        for name, items in out.items():
            if items:
                yield name, items
                out[name] = []

    held = 0  # payloads in ``out``
    for path in map(Path, files):
        report.files += 1
        state = _FileScan(want)
        done = False
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            if size < len(MAGIC):
                report.damaged.append(f"{path.name}: not an MCAP file")
                continue
            buf = memoryview(mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ))
        try:
            if buf[: len(MAGIC)] != MAGIC:
                report.damaged.append(f"{path.name}: not an MCAP file")
                continue
            off = len(MAGIC)
            try:
                while off < size:
                    if off + 9 > size:
                        raise _TruncatedError
                    op, ln = _HEAD.unpack_from(buf, off)
                    body, off = off + 9, off + 9 + ln
                    if off > size:
                        raise _TruncatedError
                    if op == _OP_FOOTER:
                        done = True
                        break
                    if op == _OP_CHUNK:
                        _s, _e, usize, _crc, clen = _CHUNK_HEAD.unpack_from(buf, body)
                        cstart = body + _CHUNK_HEAD.size
                        comp = bytes(buf[cstart : cstart + clen])
                        (n,) = _U64.unpack_from(buf, cstart + clen)
                        dstart = cstart + clen + 8
                        if dstart + n > off:
                            raise _TruncatedError
                        inner = _decompress(comp, buf[dstart : dstart + n], usize)
                        kept = state.records(inner, out)
                        report.messages += kept
                        held += kept
                    elif op == _OP_SCHEMA:
                        state.schema(bytes(buf[body:off]), 0)
                    elif op == _OP_CHANNEL:
                        state.channel(bytes(buf[body:off]), 0)
                    elif op == _OP_MESSAGE:
                        kept = state.records(bytes(buf[body - 9 : off]), out)
                        report.messages += kept
                        held += kept
                    if held >= batch:  # a count, not a sum over the lists at every record
                        yield from flush()
                        held = 0
            except (_TruncatedError, struct.error, ValueError, RuntimeError,
                    zstandard.ZstdError) as exc:  # fmt: skip
                report.damaged.append(f"{path.name}: {type(exc).__name__} {exc}".strip())
                done = True
        finally:
            obj = buf.obj
            buf.release()
            obj.close()  # type: ignore[attr-defined]
        if not done:
            report.damaged.append(f"{path.name}: no footer")
    yield from flush()
