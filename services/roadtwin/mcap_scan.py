"""A fast sequential scan of MCAP files for bulk readers: the raw payloads of chosen schemas.

``roadtwin stats`` reads millions of messages of one schema; going through mcap's
``StreamReader`` costs a Python object per record and a ``json.loads`` per payload. This scan
walks the records itself, many decompressed chunks at once in numpy (:func:`walk_records`: no
Python object per message), and hands back the payloads of a batch joined by newlines
(:func:`ndjson_of`), which the caller decodes in one go (``polars.read_ndjson``).

Like :mod:`roadtwin.archive.reader` it reads every file from its start and never needs the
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

import numpy as np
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
#: Smallest record the walk reads (opcode, length and a message's channel id).
_MIN_RECORD = 11
#: Decompressed chunk bytes walked together (bounds the scan's memory: about 4x this).
GROUP_BYTES = 32 * 2**20
#: Chunks still being walked below which the walk goes on one chunk at a time.
_IN_STEP_MIN = 8
_EIGHT = np.arange(8)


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


def walk_records(
    data: np.ndarray, starts: np.ndarray, ends: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int]:
    """Every record of many decompressed chunks laid end to end in ``data`` (uint8).

    Chunk k spans ``data[starts[k]:ends[k]]``. A record at ``o`` is opcode (u8) and length
    ``n`` (u64), so the next one starts at ``o + 9 + n``; the walk takes record i of every
    chunk in one numpy step (chunks in step), and the last few long chunks one by one.
    -> (record offsets, record ends, cutoff): offsets in data order; ``cutoff`` is the offset
    of the first record that does not fit its chunk (a truncated chunk; records from it on are
    left out), or ``data.size`` when every chunk is whole.
    """
    found_off: list[np.ndarray] = []
    found_end: list[np.ndarray] = []
    bad = [data.size]
    act = np.arange(starts.size)
    off = starts.astype(np.int64)
    while act.size >= _IN_STEP_MIN:
        end = ends[act]
        room = off + _MIN_RECORD <= end
        bad.extend(off[~room & (off != end)].tolist())
        act, off, end = act[room], off[room], end[room]
        ln = _u64_at(data, off + 1)
        nxt = off + 9 + np.minimum(ln, data.size).astype(np.int64)
        fits = nxt <= end
        bad.extend(off[~fits].tolist())
        found_off.append(off[fits])
        found_end.append(nxt[fits])
        act, off = act[fits], nxt[fits]
    for k, o in zip(act.tolist(), off.tolist(), strict=True):
        o_list, e_list, cut = _walk_one(data, o, int(ends[k]))
        found_off.append(np.asarray(o_list, np.int64))
        found_end.append(np.asarray(e_list, np.int64))
        if cut is not None:
            bad.append(cut)
    offs = np.concatenate(found_off) if found_off else np.zeros(0, np.int64)
    nxts = np.concatenate(found_end) if found_end else np.zeros(0, np.int64)
    order = np.argsort(offs, kind="stable")
    cutoff = min(bad)
    keep = offs[order] < cutoff
    return offs[order][keep], nxts[order][keep], cutoff


def _walk_one(data: np.ndarray, off: int, end: int) -> tuple[list[int], list[int], int | None]:
    """The rest of one chunk from ``off``, record by record: (offsets, ends, bad offset)."""
    offs: list[int] = []
    ends: list[int] = []
    raw = memoryview(data)
    while off + _MIN_RECORD <= end:
        (ln,) = _U64.unpack_from(raw, off + 1)
        nxt = off + 9 + ln
        if nxt > end:
            return offs, ends, off
        offs.append(off)
        ends.append(nxt)
        off = nxt
    return offs, ends, (None if off == end else off)


def _u64_at(data: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Little-endian u64 at each byte offset ``idx`` of ``data`` (any alignment)."""
    return np.ascontiguousarray(data[idx[:, None] + _EIGHT]).view("<u8").ravel()


def ndjson_of(raw: bytes, first: np.ndarray, end: np.ndarray) -> bytes:
    """The byte spans ``raw[first[i]:end[i]]`` joined by newlines (NDJSON of payloads)."""
    return b"\n".join([raw[a:b] for a, b in zip(first.tolist(), end.tolist(), strict=True)])


class _Group:
    """Decompressed chunks of one file waiting to be walked together."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []
        self.size = 0

    def add(self, inner: bytes) -> None:
        self.parts.append(inner)
        self.size += len(inner)

    def take(self) -> tuple[bytes, np.ndarray, np.ndarray]:
        """(the chunks end to end, chunk starts, chunk ends); the group is empty afterwards."""
        lens = np.fromiter((len(p) for p in self.parts), np.int64, len(self.parts))
        ends = np.cumsum(lens)
        raw = b"".join(self.parts)
        self.parts, self.size = [], 0
        return raw, ends - lens, ends


def _payloads_of_group(
    group: _Group, state: _FileScan
) -> tuple[dict[str, tuple[bytes, int]], bool]:
    """Walk a group's chunks: schema and channel records into ``state``. -> (the payloads of
    the wanted channels as NDJSON and their count, by schema name; whole: no truncated
    chunk)."""
    raw, starts, ends = group.take()
    data = np.frombuffer(raw, np.uint8)
    offs, nxts, cutoff = walk_records(data, starts, ends)
    ops = data[offs]
    for o, e in zip(offs[ops != _OP_MESSAGE].tolist(), nxts[ops != _OP_MESSAGE].tolist(),
                    strict=True):  # fmt: skip
        rec = raw[o + 9 : e]
        if data[o] == _OP_SCHEMA:
            state.schema(rec, 0)
        elif data[o] == _OP_CHANNEL:
            state.channel(rec, 0)
    msg = (ops == _OP_MESSAGE) & (nxts - offs >= 9 + _MSG_FIXED)
    offs, nxts = offs[msg], nxts[msg]
    cid = data[offs + 9].astype(np.int64) | (data[offs + 10].astype(np.int64) << 8)
    names = sorted(set(state.channel_schema.values()))
    out: dict[str, tuple[bytes, int]] = {}
    for name in names:
        chans = [c for c, n in state.channel_schema.items() if n == name]
        sel = np.isin(cid, chans)
        if sel.any():
            first, end = offs[sel] + 9 + _MSG_FIXED, nxts[sel]
            out[name] = (ndjson_of(raw, first, end), int(sel.sum()))
    return out, cutoff == data.size


def scan_ndjson(
    files: Iterable[str | os.PathLike[str]],
    schema_names: Iterable[str],
    *,
    report: ScanReport | None = None,
) -> Iterator[tuple[str, bytes, int]]:
    """Yield ``(schema name, payloads, count)`` batches (one per :data:`GROUP_BYTES` of
    decompressed chunks or less): ``payloads`` is the ``count`` message payloads of that
    schema joined by newlines (NDJSON for ``polars.read_ndjson``), in file order.
    ``report`` counts what was read."""
    want = frozenset(schema_names)
    report = report if report is not None else ScanReport()
    for path in map(Path, files):
        report.files += 1
        for batches in _scan_file(path, want, report):
            for name, (lines, n) in batches.items():
                report.messages += n
                yield name, lines, n


def _scan_file(
    path: Path, want: frozenset[str], report: ScanReport
) -> Iterator[dict[str, tuple[bytes, int]]]:
    """Read one file group by group; yields each group's payloads (see _payloads_of_group)."""
    state = _FileScan(want)
    group = _Group()
    done = False
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size < len(MAGIC):
            report.damaged.append(f"{path.name}: not an MCAP file")
            return
        buf = memoryview(mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ))
    try:
        if buf[: len(MAGIC)] != MAGIC:
            report.damaged.append(f"{path.name}: not an MCAP file")
            return
        try:
            for footer in _top_records(buf, size, state, group):
                batches, whole = _payloads_of_group(group, state)
                yield batches
                if not whole:
                    raise _TruncatedError("a record overruns its chunk")
                done = footer
        except (_TruncatedError, struct.error, ValueError, RuntimeError,
                zstandard.ZstdError) as exc:  # fmt: skip
            report.damaged.append(f"{path.name}: {type(exc).__name__} {exc}".strip())
            done = True
        if group.parts:  # the chunks read before the file ended early
            yield _payloads_of_group(group, state)[0]
    finally:
        obj = buf.obj
        buf.release()
        obj.close()  # type: ignore[attr-defined]
    if not done:
        report.damaged.append(f"{path.name}: no footer")


def _top_records(buf: memoryview, size: int, state: _FileScan, group: _Group) -> Iterator[bool]:
    """Walk a file's top-level records: chunks (decompressed) and lone messages into
    ``group``, schemas and channels into ``state``. Yields False when the group is big enough
    to be walked, True at the footer; a file without one ends without the True (and raises
    _TruncatedError where a record overruns the file)."""
    off = len(MAGIC)
    while off < size:
        if off + 9 > size:
            raise _TruncatedError
        op, ln = _HEAD.unpack_from(buf, off)
        body, off = off + 9, off + 9 + ln
        if off > size:
            raise _TruncatedError
        if op == _OP_FOOTER:
            yield True
            return
        if op == _OP_CHUNK:
            _s, _e, usize, _crc, clen = _CHUNK_HEAD.unpack_from(buf, body)
            cstart = body + _CHUNK_HEAD.size
            comp = bytes(buf[cstart : cstart + clen])
            (n,) = _U64.unpack_from(buf, cstart + clen)
            dstart = cstart + clen + 8
            if dstart + n > off:
                raise _TruncatedError
            group.add(_decompress(comp, buf[dstart : dstart + n], usize))
        elif op == _OP_SCHEMA:
            state.schema(bytes(buf[body:off]), 0)
        elif op == _OP_CHANNEL:
            state.channel(bytes(buf[body:off]), 0)
        elif op == _OP_MESSAGE:
            group.add(bytes(buf[body - 9 : off]))
        if group.size >= GROUP_BYTES:
            yield False
