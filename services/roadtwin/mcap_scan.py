"""A fast sequential scan of MCAP files for bulk readers: the raw payloads of chosen schemas.

``roadtwin stats`` reads millions of messages of one schema; going through mcap's
``StreamReader`` costs a Python object per record and a ``json.loads`` per payload. This scan
walks the records itself (``struct`` on the decompressed chunk, no object per message) and
hands back the payload bytes in batches, which the caller decodes in one go
(``polars.read_ndjson`` over the joined lines).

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
#: Bytes of a whole Message record before its data: opcode, length, then the fixed content.
_MSG_HEAD_BYTES = 9 + _MSG_FIXED
#: Decompressed bytes :func:`scan_ndjson` walks in one numpy pass (bounds its memory).
GROUP_BYTES = 32 * 2**20
_NEWLINE = 0x0A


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


#: What :func:`_top_level` yields: a chunk (compression, compressed data, uncompressed size),
#: a record outside chunks (its whole bytes: opcode, length, content), or the end of a file
#: that ended early (why; "" after a footer).
_CHUNK, _RECORD, _END = 0, 1, 2


def _top_level(path: Path) -> Iterator[tuple[int, bytes, bytes, int]]:
    """The top-level records of one file that a scan reads, copied out of the file's map:
    ``(_CHUNK, compression, data, uncompressed size)``, ``(_RECORD, b"", record, 0)`` for a
    Schema, Channel or Message outside chunks, and last ``(_END, b"", why, 0)``: why the file
    ended early (b"" after its footer)."""
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size < len(MAGIC):
            yield _END, b"", b"not an MCAP file", 0
            return
        buf = memoryview(mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ))
    try:
        if buf[: len(MAGIC)] != MAGIC:
            yield _END, b"", b"not an MCAP file", 0
            return
        off = len(MAGIC)
        try:
            while off < size:
                if off + 9 > size:
                    raise _TruncatedError
                op, ln = _HEAD.unpack_from(buf, off)
                start, body, off = off, off + 9, off + 9 + ln
                if off > size:
                    raise _TruncatedError
                if op == _OP_FOOTER:
                    yield _END, b"", b"", 0
                    return
                if op == _OP_CHUNK:
                    _s, _e, usize, _crc, clen = _CHUNK_HEAD.unpack_from(buf, body)
                    cstart = body + _CHUNK_HEAD.size
                    comp = bytes(buf[cstart : cstart + clen])
                    (n,) = _U64.unpack_from(buf, cstart + clen)
                    dstart = cstart + clen + 8
                    if dstart + n > off:
                        raise _TruncatedError
                    yield _CHUNK, comp, bytes(buf[dstart : dstart + n]), usize
                elif op in (_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE):
                    yield _RECORD, b"", bytes(buf[start:off]), 0
        except (_TruncatedError, struct.error) as exc:
            yield _END, b"", f"{type(exc).__name__} {exc}".strip().encode(), 0
            return
    finally:
        obj = buf.obj
        buf.release()
        obj.close()  # type: ignore[attr-defined]
    yield _END, b"", b"no footer", 0


#: Errors of a damaged chunk or record (the file is read no further).
_DAMAGE = (_TruncatedError, struct.error, ValueError, RuntimeError, zstandard.ZstdError)


def scan_payloads(
    files: Iterable[str | os.PathLike[str]],
    schema_names: Iterable[str],
    *,
    batch: int = 200_000,
    report: ScanReport | None = None,
) -> Iterator[tuple[str, list[bytes]]]:
    """Yield ``(schema name, payloads)`` batches of at most about ``batch`` payloads.

    ``payloads`` are bytes-like (``b"\\n".join`` them for ``polars.read_ndjson``, or use
    :func:`scan_ndjson`); a batch is only valid until the next one is asked for. ``report``
    counts what was read.
    """
    want = frozenset(schema_names)
    report = report if report is not None else ScanReport()
    out: dict[str, list[bytes]] = {name: [] for name in want}

    def flush() -> Iterator[tuple[str, list[bytes]]]:
        for name, items in out.items():
            if items:
                yield name, items
                out[name] = []

    for path in map(Path, files):
        report.files += 1
        state = _FileScan(want)
        for kind, comp, data, usize in _top_level(path):
            if kind == _END:
                if data:
                    report.damaged.append(f"{path.name}: {data.decode()}")
                break
            try:
                inner = _decompress(comp, memoryview(data), usize) if kind == _CHUNK else data
                report.messages += state.records(inner, out)
            except _DAMAGE as exc:
                report.damaged.append(f"{path.name}: {type(exc).__name__} {exc}".strip())
                break
            if sum(len(v) for v in out.values()) >= batch:
                yield from flush()
    yield from flush()


class _Group:
    """Consecutive pieces of one file's records (decompressed chunks, records outside chunks)
    walked in one numpy pass by :func:`_group_lines`."""

    def __init__(self) -> None:
        self.items: list[tuple[bytes, bytes, int]] = []  # (compression or b"raw", data, size)
        self.size = 0

    def add(self, comp: bytes, data: bytes, usize: int) -> None:
        self.items.append((comp, data, usize))
        self.size += usize if comp != b"raw" else len(data)

    def pieces(self) -> tuple[bytes, list[int], BaseException | None]:
        """(the decompressed pieces end to end, the length of each, the error that stopped
        them: the pieces before the damaged chunk are all there)."""
        items, self.items, self.size = self.items, [], 0
        parts: list[bytes] = []
        sizes: list[int] = []
        k = 0
        while k < len(items):
            j = k
            while j < len(items) and items[j][0] == b"zstd":
                j += 1
            if j - k > 1:  # a run of zstd chunks (the usual case): one call for every frame
                run = items[k:j]
                try:
                    whole = _ZSTD.decompressobj(read_across_frames=True).decompress(
                        b"".join(d for _, d, _ in run)
                    )
                except zstandard.ZstdError:
                    whole = b""
                if len(whole) == sum(u for _, _, u in run):
                    parts.append(whole)
                    sizes += [u for _, _, u in run]
                    k = j
                    continue
            comp, data, usize = items[k]  # one by one: the damaged one, and what it holds
            try:
                part = data if comp == b"raw" else _decompress(comp, memoryview(data), usize)
            except _DAMAGE as exc:
                return b"".join(parts), sizes, exc
            parts.append(part)
            sizes.append(len(part))
            k += 1
        return b"".join(parts), sizes, None


def _walk(
    a: np.ndarray, starts: np.ndarray, ends: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int]:
    """The records of pieces [starts, ends) of ``a``, all pieces a record at a time:
    (record starts, record ends) in buffer order, and the index of the first piece whose
    records do not fill it exactly (len(starts) when none); records of that piece after the
    damage and of later pieces are left out (as the record-by-record scan stops there)."""
    lens = np.ndarray((max(a.size - 8, 0),), "<u8", buffer=a, offset=1, strides=(1,))
    pos, found_p, found_n = starts.astype(np.int64), [], []
    bad = np.zeros(starts.size, dtype=bool)
    idx = np.flatnonzero(pos < ends)
    while idx.size:
        p, e = pos[idx], ends[idx]
        short = p + 11 > e  # a record needs opcode, length and a channel id (records())
        ok = ~short
        ok[ok] = lens[p[ok]] <= (e[ok] - p[ok] - 9).astype(np.uint64)
        bad[idx[~ok]] = True
        idx, p = idx[ok], p[ok]
        nxt = p + 9 + lens[p].astype(np.int64)
        found_p.append(p)
        found_n.append(nxt)
        pos[idx] = nxt
        idx = idx[nxt < ends[idx]]
    first_bad = int(np.argmax(bad)) if bad.any() else starts.size
    p = np.concatenate(found_p) if found_p else np.zeros(0, np.int64)
    n = np.concatenate(found_n) if found_n else np.zeros(0, np.int64)
    order = np.argsort(p, kind="stable")
    p, n = p[order], n[order]
    if first_bad < starts.size:  # the first bad record (pos: where its piece stopped) ends it
        keep = p < pos[first_bad]
        p, n = p[keep], n[keep]
    return p, n, first_bad


def _group_lines(
    group: _Group, state: _FileScan
) -> tuple[dict[str, tuple[bytes, int]], str | None]:
    """The wanted payloads of a group as NDJSON per schema
    and their count, and why the file must be read no further (None: it may go on)."""
    whole, sizes, err = group.pieces()
    a = np.frombuffer(whole, dtype=np.uint8)
    bounds = np.cumsum([0, *sizes], dtype=np.int64)
    p, n, first_bad = _walk(a, bounds[:-1], bounds[1:])
    why = None
    if first_bad < len(sizes):
        why = "_TruncatedError"
    elif err is not None:
        why = f"{type(err).__name__} {err}".strip()
    ops = a[p] if p.size else np.zeros(0, np.uint8)
    for i in np.flatnonzero(ops != _OP_MESSAGE):  # schemas and channels: few, in file order
        rec = whole[int(p[i]) : int(n[i])]
        state.records(rec, {name: [] for name in state.want})
    msg = (ops == _OP_MESSAGE) & (n - p >= _MSG_HEAD_BYTES)
    cids = np.ndarray((max(a.size - 10, 0),), "<u2", buffer=a, offset=9, strides=(1,))
    cid = cids[p[msg]] if msg.any() else np.zeros(0, np.uint16)
    end = int(n[-1]) if n.size else 0  # the damaged rest, if any, is not read
    out: dict[str, tuple[bytes, int]] = {}
    for name in state.want:
        ids = [c for c, s in state.channel_schema.items() if s == name]
        sel = np.zeros(p.size, dtype=bool)
        sel[msg] = np.isin(cid, ids)
        if not sel.any():
            continue
        out[name] = (_payload_lines(a[:end], p, n, sel), int(sel.sum()))
    return out, why


def _payload_lines(a: np.ndarray, p: np.ndarray, n: np.ndarray, sel: np.ndarray) -> bytes:
    """The payloads of the records ``sel`` (of the records [p, n) tiling ``a``) joined by
    newlines, without a Python step per message: every other byte is dropped, but the last
    header byte before each payload but the first, which becomes the newline."""
    keep = np.ones(a.size, dtype=bool)
    head = p[sel]
    keep[(head[:, None] + np.arange(_MSG_HEAD_BYTES - 1)).ravel()] = False
    keep[head[0] + _MSG_HEAD_BYTES - 1] = False
    others = np.flatnonzero(~sel)
    if others.size > 64:  # many other records: their ranges at once
        mark = np.zeros(a.size + 1, dtype=np.int8)
        mark[p[others]] = 1
        mark[n[others]] -= 1
        keep &= np.cumsum(mark[:-1], dtype=np.int8) == 0
    else:
        for i in others:
            keep[p[i] : n[i]] = False
    text = a[keep]
    lengths = n[sel] - head - (_MSG_HEAD_BYTES - 1)
    lengths[0] -= 1
    text[np.cumsum(lengths)[:-1]] = _NEWLINE
    return text.tobytes()


def scan_ndjson(
    files: Iterable[str | os.PathLike[str]],
    schema_names: Iterable[str],
    *,
    batch: int = 200_000,
    report: ScanReport | None = None,
) -> Iterator[tuple[str, bytes, int]]:
    """Yield ``(schema name, lines, count)``: about ``batch`` payloads at a time joined by
    newlines (NDJSON for ``polars.read_ndjson``), the same payloads in the same order as
    :func:`scan_payloads`. The records are walked with numpy, many chunks a record at a time,
    and the zstd chunks of up to :data:`GROUP_BYTES` decompressed in one call."""
    want = frozenset(schema_names)
    report = report if report is not None else ScanReport()
    pending: dict[str, list[bytes]] = {name: [] for name in want}
    counts = dict.fromkeys(want, 0)

    def take(lines: dict[str, tuple[bytes, int]]) -> None:
        for name, (text, k) in lines.items():
            pending[name].append(text)
            counts[name] += k
            report.messages += k

    def flush(name: str) -> tuple[str, bytes, int]:
        text, k = b"\n".join(pending[name]), counts[name]
        pending[name], counts[name] = [], 0
        return name, text, k

    for path in map(Path, files):
        report.files += 1
        state, group = _FileScan(want), _Group()
        why: str | None = None
        ended = ""
        for kind, comp, data, usize in _top_level(path):
            if kind == _END:
                ended = data.decode()
                break
            group.add(comp if kind == _CHUNK else b"raw", data, usize)
            if group.size >= GROUP_BYTES:
                lines, why = _group_lines(group, state)
                take(lines)
                if why is not None:
                    break
            for name in want:
                if counts[name] >= batch:
                    yield flush(name)
        if why is None and group.items:
            lines, why = _group_lines(group, state)
            take(lines)
        if why is not None:
            report.damaged.append(f"{path.name}: {why}")
        elif ended:
            report.damaged.append(f"{path.name}: {ended}")
        for name in want:
            if counts[name] >= batch:
                yield flush(name)
    for name in want:
        if counts[name]:
            yield flush(name)
