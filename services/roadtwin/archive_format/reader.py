"""Read roadtwin MCAP archives: one file or a folder of rotated files, in log-time order.

Every file is read sequentially from its start (mcap's StreamReader), never from its summary,
so a file whose writer was killed (no summary, no footer, possibly a half-written last chunk)
yields every complete chunk; what could not be read is counted in a :class:`ReadReport`.

Rotated files are merged lazily: files are ordered by their first log time and a file is only
opened when the merge reaches that time, so a folder of many files keeps few of them open.
Each file written by ``ArchiveWriter`` is in log-time order (its log times never decrease).

Also the ``.mcap`` input of the offline commands: :func:`tdoa_rows_from_mcap` and
:func:`fix_rows_from_mcap` (same columns as TDOA.csv / FIXES.csv, ``t`` from the message
``t_ns``).
"""

from __future__ import annotations

import heapq
import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from numpy.typing import NDArray

from roadtwin import keys, messages
from roadtwin.archive_format.names import (
    ANCHORS_METADATA,
    GAP_METADATA,
    SITE_ATTACHMENT,
    SITE_METADATA,
)
from roadtwin.constants import NS_PER_S
from roadtwin.errors import InputError
from roadtwin.formats import AnchorSet, FixTable, TdoaTable

#: What a damaged tail of a file raises inside mcap's reader: a short read (EndOfFile, a
#: McapError), a cut fixed-size field (struct.error), a broken zstd frame, a cut UTF-8 string.
#: Public: the archiver's repair (roadtwin.archive.repair) stops at the same damaged tail.
TAIL_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    struct.error,
    zstandard.ZstdError,
    UnicodeDecodeError,
    ValueError,
)
try:  # lz4 is optional in mcap; its frame errors are RuntimeErrors
    import lz4.frame  # noqa: F401

    TAIL_ERRORS = (*TAIL_ERRORS, RuntimeError)
except ImportError:  # pragma: no cover - depends on the installation
    pass


@dataclass(frozen=True, slots=True)
class ArchivedMessage:
    """One archived message. t_ns = MCAP publish_time (the message's source time), log_time_ns =
    MCAP log_time (receive time at the archiver), payload = the JSON bytes as received."""

    topic: str
    schema_name: str
    t_ns: int
    log_time_ns: int
    payload: bytes
    #: The version of its schema the channel was written with (None: not said; the current).
    schema_version: int | None = None

    @property
    def is_roadtwin(self) -> bool:
        """True for the typed roadtwin channels (not /tf, /scene)."""
        return self.topic.startswith(keys.ROOT + "/") and self.schema_name in messages.REGISTRY

    def decode(self) -> messages.Message:
        """The roadtwin message (InputError if this is not a valid roadtwin message)."""
        return messages.decode(self.schema_name, self.payload, self.schema_version)


@dataclass
class FileReport:
    """What was read from one file. ``complete``: the footer was reached. ``error``: why reading
    stopped early (None if complete). ``unread_bytes``: bytes after the last complete record."""

    path: Path
    messages: int = 0
    complete: bool = False
    error: str | None = None
    unread_bytes: int = 0


@dataclass
class ReadReport:
    """Per-file reports of one read, in file order."""

    files: list[FileReport] = field(default_factory=list)

    @property
    def messages(self) -> int:
        return sum(f.messages for f in self.files)

    @property
    def damaged(self) -> list[FileReport]:
        """Files that ended without a footer (killed writer, cut copy, corruption)."""
        return [f for f in self.files if not f.complete]

    @property
    def unread_bytes(self) -> int:
        return sum(f.unread_bytes for f in self.files)

    def summary(self) -> str:
        """One line for logs and the CLI."""
        text = f"{self.messages} messages from {len(self.files)} file(s)"
        if self.damaged:
            text += f"; {len(self.damaged)} without footer, {self.unread_bytes} bytes unreadable: "
            text += "; ".join(f"{f.path.name}: {f.error}" for f in self.damaged)
        return text


def archive_files(paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]]) -> list[Path]:
    """Expand a file, a folder (its ``*.mcap``, sorted by name) or a list of them into files."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(p.glob("*.mcap")))
        elif p.is_file():
            out.append(p)
        else:
            raise InputError(str(p), "no such archive file or folder")
    return out


def iter_file(
    path: str | os.PathLike[str], report: FileReport | None = None
) -> Iterator[ArchivedMessage]:
    """Messages of one file in file order, stopping quietly at a damaged tail (see ``report``)."""
    path = Path(path)
    report = report if report is not None else FileReport(path)
    size = path.stat().st_size
    with open(path, "rb") as fh:
        schemas: dict[int, Schema] = {}
        versions: dict[int, int | None] = {}  # schema id -> the roadtwin schema version
        channels: dict[int, Channel] = {}
        good_end = 0
        records = StreamReader(fh).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except TAIL_ERRORS as exc:
                report.unread_bytes = size - good_end
                if report.unread_bytes == 0:  # cut cleanly between records (killed writer)
                    report.error = "no footer"
                else:
                    report.error = (
                        f"unreadable after byte {good_end}: {type(exc).__name__} {exc}".strip()
                    )
                return
            good_end = _tell(fh)
            if isinstance(record, Schema):
                schemas[record.id] = record
                versions[record.id] = _schema_version(record)
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:  # cannot happen in a file of ours; skip, do not guess
                    continue
                schema = schemas.get(channel.schema_id)
                report.messages += 1
                yield ArchivedMessage(
                    topic=channel.topic,
                    schema_name=schema.name if schema else "",
                    t_ns=record.publish_time,
                    log_time_ns=record.log_time,
                    payload=bytes(record.data),
                    schema_version=versions.get(channel.schema_id),
                )
            elif isinstance(record, Footer):
                report.complete = True
        if not report.complete and report.error is None:
            report.error = "no footer"
            report.unread_bytes = size - good_end


def _schema_version(schema: Schema) -> int | None:
    """``x-schema-version`` of a roadtwin JSON schema record (None: another schema, or none)."""
    if not schema.name.startswith("roadtwin."):
        return None
    try:
        v = json.loads(schema.data).get("x-schema-version")
    except (ValueError, AttributeError):
        return None
    return v if isinstance(v, int) and not isinstance(v, bool) else None


@dataclass
class SiteInfo:
    """What an archive file says about its site: its Metadata records (name -> key/value) and
    Attachments (name -> bytes). Files of roadtwin 0.x before issue 14 have neither."""

    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)

    @property
    def site(self) -> str:
        """The site name ("" when the file does not say)."""
        return self.metadata.get(SITE_METADATA, {}).get("site", "")

    def anchors(self) -> dict[str, tuple[float, float, float]]:
        """Anchor id -> (x, y, z) in the site frame, from the ``roadtwin.anchors`` metadata."""
        out: dict[str, tuple[float, float, float]] = {}
        for aid, text in self.metadata.get(ANCHORS_METADATA, {}).items():
            x, y, z = (float(v) for v in json.loads(text))
            out[aid] = (x, y, z)
        return out

    def site_document(self) -> dict[str, object] | None:
        """The site file (secrets redacted) of the ``site.json`` attachment, None without."""
        data = self.attachments.get(SITE_ATTACHMENT)
        return None if data is None else dict(json.loads(data))


def _stream_records(path: str | os.PathLike[str]) -> Iterator[object]:
    """The records of one archive file from its start, up to its end or a damaged tail (a
    file without footer, from a killed writer, reads to its last whole record)."""
    with open(path, "rb") as fh:
        records = StreamReader(fh).records
        while True:
            try:
                record = next(records)
            except (StopIteration, *TAIL_ERRORS):
                return
            yield record


def read_bus_gaps(path: str | os.PathLike[str]) -> list[dict[str, str]]:
    """The spans lost on the bus that the archiver recorded in one file (metadata records
    ``roadtwin.bus_gap``: site, service, instance, key_expr, t_ns, samples), in file order."""
    return [dict(r.metadata) for r in _stream_records(path)
            if isinstance(r, Metadata) and r.name == GAP_METADATA]  # fmt: skip


def read_site_info(path: str | os.PathLike[str]) -> SiteInfo:
    """The metadata and attachments of one archive file (read from its start, so a file
    without footer works too; they are written before the first message)."""
    info = SiteInfo()
    for record in _stream_records(path):
        if isinstance(record, Metadata):
            info.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Attachment):
            info.attachments[record.name] = bytes(record.data)
        elif isinstance(record, (Message, Footer)):
            break  # written before the first message: nothing more to find
    return info


def _tell(fh: IO[bytes]) -> int:
    return fh.tell()


def _first_log_time(path: Path) -> int | None:
    """Log time of the first message of a file (None if it has none readable)."""
    for msg in iter_file(path):
        return msg.log_time_ns
    return None


class ArchiveReader:
    """Iterate the messages of files / folders in log-time order; ``report`` fills as it goes.

    ``topics``: keep only these topics. ``roadtwin_only``: drop /tf, /scene and foreign channels.
    Ties in log time keep file order, then the order within the file.
    """

    def __init__(
        self,
        paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]],
        *,
        topics: Iterable[str] | None = None,
        roadtwin_only: bool = False,
    ) -> None:
        self.files = archive_files(paths)
        self.topics = set(topics) if topics is not None else None
        self.roadtwin_only = roadtwin_only
        self.report = ReadReport()

    def _keep(self, m: ArchivedMessage) -> bool:
        if self.topics is not None and m.topic not in self.topics:
            return False
        return not self.roadtwin_only or m.is_roadtwin

    def __iter__(self) -> Iterator[ArchivedMessage]:
        self.report = ReadReport([FileReport(p) for p in self.files])
        starts = []
        for i, p in enumerate(self.files):
            t0 = _first_log_time(p)
            if t0 is None:
                # Nothing to merge: read it once, so its report is filled.
                for _ in iter_file(p, self.report.files[i]):
                    pass
            else:
                starts.append((t0, i))
        starts.sort()
        heap: list[tuple[int, int, int, ArchivedMessage, Iterator[ArchivedMessage]]] = []
        seq = 0  # tie-break within equal (log time, file): order of reading
        nxt = 0
        while heap or nxt < len(starts):
            # Open every file whose first message is not later than the earliest pending one.
            while nxt < len(starts) and (not heap or starts[nxt][0] <= heap[0][0]):
                i = starts[nxt][1]
                it = iter_file(self.files[i], self.report.files[i])
                nxt += 1
                for m in it:
                    heapq.heappush(heap, (m.log_time_ns, i, seq, m, it))
                    seq += 1
                    break
            if not heap:
                continue
            _, i, _, m, it = heapq.heappop(heap)
            for m2 in it:
                heapq.heappush(heap, (m2.log_time_ns, i, seq, m2, it))
                seq += 1
                break
            if self._keep(m):
                yield m


def read_archive(
    paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]],
    *,
    topics: Iterable[str] | None = None,
    roadtwin_only: bool = False,
) -> tuple[list[ArchivedMessage], ReadReport]:
    """All messages (log-time order) and the read report."""
    reader = ArchiveReader(paths, topics=topics, roadtwin_only=roadtwin_only)
    out = list(reader)
    return out, reader.report


# ---------------------------------------------------------------------------------------------
# Offline-command inputs.


@dataclass(frozen=True)
class TdoaRows:
    """TDOA.csv columns from an archive: one row per range difference of every TdoaFrame."""

    t_s: NDArray[np.float64]
    tag: NDArray[np.str_]
    anchor_a: NDArray[np.str_]
    anchor_b: NDArray[np.str_]
    tdoa_m: NDArray[np.float64]
    report: ReadReport

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def to_table(self, anchors: AnchorSet) -> TdoaTable:
        """As roadtwin.formats.TdoaTable (anchor ids -> indices); InputError on unknown ids."""
        index = anchors.index()
        for name, ids in (("anchor_a", self.anchor_a), ("anchor_b", self.anchor_b)):
            unknown = sorted(set(ids.tolist()) - set(index))
            if unknown:
                raise InputError("archive", f"{name}: unknown anchor id(s) {', '.join(unknown)}")
        return TdoaTable(
            t_s=self.t_s,
            tag=self.tag,
            anchor_a=np.array([index[a] for a in self.anchor_a.tolist()], dtype=np.int64),
            anchor_b=np.array([index[b] for b in self.anchor_b.tolist()], dtype=np.int64),
            tdoa_m=self.tdoa_m,
        )


@dataclass(frozen=True)
class FixRows:
    """FIXES.csv columns from an archive: one row per TagFix."""

    t_s: NDArray[np.float64]
    tag: NDArray[np.str_]
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    z: NDArray[np.float64]
    report: ReadReport

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def to_table(self) -> FixTable:
        """As roadtwin.formats.FixTable."""
        return FixTable(
            t_s=self.t_s, tag=self.tag, pos_m=np.stack([self.x, self.y, self.z], axis=-1), extra={}
        )


def _typed(
    paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]], kind: str
) -> tuple[list[messages.Message], ReadReport]:
    reader = ArchiveReader(paths, roadtwin_only=True)
    schema = keys.SCHEMA_BY_KIND[kind]
    out = [m.decode() for m in reader if m.schema_name == schema]
    return out, reader.report


def tdoa_rows_from_mcap(
    paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]],
) -> TdoaRows:
    """(t_s, tag, anchor_a, anchor_b, tdoa_m) of every TdoaFrame in the archive, log-time order.

    t_s = t_ns / 1e9 (source time). A frame with n range differences gives n rows sharing t_s
    and anchor_a (the synchronous TDOA.csv layout). Raises InputError if there is none.
    """
    frames, report = _typed(paths, keys.KIND_TDOA)
    if not frames:
        raise InputError(str(paths), f"no TdoaFrame messages ({report.summary()})")
    counts = [len(f.anchor_b) for f in frames]  # type: ignore[attr-defined]
    t_s = np.repeat([f.t_ns / NS_PER_S for f in frames], counts)
    return TdoaRows(
        t_s=t_s.astype(np.float64),
        tag=np.repeat([f.tag for f in frames], counts).astype(str),  # type: ignore[attr-defined]
        anchor_a=np.repeat([f.anchor_a for f in frames], counts).astype(str),  # type: ignore[attr-defined]
        anchor_b=np.array([b for f in frames for b in f.anchor_b], dtype=str),  # type: ignore[attr-defined]
        tdoa_m=np.array([d for f in frames for d in f.tdoa_m], dtype=np.float64),  # type: ignore[attr-defined]
        report=report,
    )


def fix_rows_from_mcap(paths: str | os.PathLike[str] | Iterable[str | os.PathLike[str]]) -> FixRows:
    """(t_s, tag, x, y, z) of every TagFix in the archive, log-time order; InputError if none."""
    fixes, report = _typed(paths, keys.KIND_FIX)
    if not fixes:
        raise InputError(str(paths), f"no TagFix messages ({report.summary()})")
    return FixRows(
        t_s=np.array([f.t_ns / NS_PER_S for f in fixes], dtype=np.float64),
        tag=np.array([f.tag for f in fixes], dtype=str),  # type: ignore[attr-defined]
        x=np.array([f.x_m for f in fixes], dtype=np.float64),  # type: ignore[attr-defined]
        y=np.array([f.y_m for f in fixes], dtype=np.float64),  # type: ignore[attr-defined]
        z=np.array([f.z_m for f in fixes], dtype=np.float64),  # type: ignore[attr-defined]
        report=report,
    )
