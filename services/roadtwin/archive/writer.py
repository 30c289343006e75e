"""Rotating, crash-safe MCAP archive of the roadtwin bus.

One channel per bus key (topic = the key, e.g. ``roadtwin/lab/tag/E/fix``), message encoding
``json``, schema encoding ``jsonschema`` with the message's generated JSON Schema
(``roadtwin.schemas_gen``). ``log_time`` is the receive time, ``publish_time`` the message's
``t_ns``. Beside them, ``/tf`` (foxglove.FrameTransform, roadway -> machine/<id> from every
MachinePose) and ``/scene`` (foxglove.SceneUpdate: roadway, anchors, machine body and boom, tag
fixes), both with the official schemas of @foxglove/schemas
(:mod:`roadtwin.archive_format.foxglove`).
Every message has a sequence number, 1, 2, ... per channel and file.

Self-describing: each file opens with a Metadata record ``roadtwin.site`` (site name, frame,
where the site file came from, roadtwin version), one ``roadtwin.anchors`` (anchor id -> "[x,
y, z]" in the site frame) and, when given, an Attachment ``site.json`` (application/json): the
site file's content as JSON, secrets removed (roadtwin.archive.service.site_document);
:func:`roadtwin.archive_format.reader.read_site_info` reads them back.

Why not foxglove-sdk's MCAP writer (``foxglove.open_mcap``): it writes publish_time = log_time
(the source time ``t_ns`` kept in publish_time would be lost), its typed channels encode
protobuf (the archive is JSON, read back by replay and the offline commands), and it does not
expose the chunk cuts the crash safety and the disk-error accounting below rely on. The
official schema text and the JSON encoding are written here instead, the same the live
service (roadtwin.foxglove_live) serves through the SDK.

Crash safety: the writer cuts chunks itself (``mcap.Writer.flush``) once ``chunk_size`` bytes or
``flush_s`` seconds of messages are pending, and each cut is pushed to the OS at once. A file of a
killed archiver (SIGKILL, no footer) therefore holds every chunk cut before the kill, and
``roadtwin.archive_format.reader`` reads it without the summary. At most one chunk is lost.

Time: the writer never reads a clock. Times come with each message (``log_time_ns``) and
through :meth:`ArchiveWriter.tick`. Log times are kept non-decreasing (a backwards step of the
receive clock is recorded as zero elapsed time) so every file is in log-time order, which the
reader's lazy merge of rotated files relies on.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from roadtwin import __version__, keys
from roadtwin.archive_format import foxglove
from roadtwin.archive_format.names import (
    ANCHORS_METADATA,
    GAP_METADATA,
    SITE_ATTACHMENT,
    SITE_MEDIA_TYPE,
    SITE_METADATA,
)
from roadtwin.constants import NS_PER_S
from roadtwin.errors import ConfigError, InputError
from roadtwin.geometry.roadway import Roadway
from roadtwin.messages import Message
from roadtwin.schemas_gen import message_schema_bytes  # re-exported (its former home)

#: Bytes of an MCAP Message record besides its payload: opcode 1 + length 8 + channel 2 +
#: sequence 4 + log_time 8 + publish_time 8. Used to estimate the size of the open chunk.
MESSAGE_RECORD_OVERHEAD_BYTES = 31

#: Default chunk size: small, so a crash loses little (64 KiB is ~300 fixes; zstd still
#: compresses JSON about 5x at this size).
DEFAULT_CHUNK_BYTES = 64 * 1024
#: Default rotation: 64 MiB or one hour per file, whichever comes first.
DEFAULT_ROTATE_BYTES = 64 * 1024 * 1024
DEFAULT_ROTATE_S = 3600.0
#: Default longest time a message waits in memory before its chunk is cut (bounds the loss of a
#: crash in time as chunk_size bounds it in bytes).
DEFAULT_FLUSH_S = 1.0

#: The mcap Writer must never cut chunks on its own (we cut them, to know what is on disk).
_NEVER_CHUNK = 1 << 62


_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}

LIBRARY = f"roadtwin.archive {__version__}"


def file_stamp(t_ns: int) -> str:
    """UTC stamp used in file names: ``20240501T120000.123456Z`` (sorts chronologically)."""
    t = dt.datetime.fromtimestamp(t_ns // 1000 / 1e6, tz=dt.UTC)
    return t.strftime("%Y%m%dT%H%M%S.%fZ")


class _OpenFile:
    """One .mcap file being written, with its channels."""

    def __init__(self, path: Path, stream: IO[bytes], writer: Writer, start_log_ns: int) -> None:
        self.path = path
        self.stream = stream
        self.writer = writer
        self.start_log_ns = start_log_ns
        self.schema_ids: dict[str, int] = {}
        self.channel_ids: dict[str, int] = {}
        self.pending_bytes = 0  # estimated size of the open (in-memory) chunk
        self.pending_messages = 0
        self.pending_since_ns: int | None = None  # log time of the oldest message not on disk
        self.sequence: dict[int, int] = {}  # channel id -> last sequence number written
        self.messages_cut = 0  # bus messages of this file in chunks handed to the OS


class ArchiveWriter:
    """Writes bus messages into rotating ``<prefix>-<UTC start>-<n>.mcap`` files in ``dir``.

    Args:
        dir: output folder (created).
        prefix: file name prefix.
        rotate_bytes: start a new file once the current one reaches this size.
        rotate_s: start a new file once the current one spans this much log time.
        chunk_size: cut a chunk once this many (estimated uncompressed) bytes are pending.
        flush_s: cut a chunk once its oldest message is this old (checked on write and tick).
        compression: "zstd" | "lz4" | "none".
        anchors: anchor id -> (x, y, z) in ``frame``, drawn on /scene at the start of each file.
        frame: the site frame (parent of machine/<id> on /tf).
        body_size_m: machine body box drawn in machine/<id>.
        foxglove_channels: write /tf and /scene (default True).
        axis_start_m, axis_end_m: the planned axis ([site]), along which the roadway is drawn.
        roadway: the site's roadway model ([site.roadway]), drawn instead when given.
        site_name: written in the ``roadtwin.site`` metadata of each file.
        site_json: the site file as JSON (no secrets), attached to each file as ``site.json``
            (None: no attachment).
        site_source: where the site file came from (a path), in the metadata.
        fsync: also fsync after each chunk (survives power loss, not only a killed process).
        make_dir: create ``dir`` now (OSError here); False: only when a file is opened (a
            service that must start with its disk away).

    Disk errors (OSError: full, unwritable, gone) propagate from write/tick/flush/close; the
    caller may then :meth:`abandon` the file (what it held in memory is lost) and write on
    later, which opens a new file.

    Counters: ``messages_written`` (accepted by write), ``messages_on_disk`` (in chunks handed to
    the OS), ``files`` (every path opened, in order). Use as a context manager or call close().
    """

    def __init__(
        self,
        dir: str | os.PathLike[str],
        prefix: str = "roadtwin",
        rotate_bytes: int = DEFAULT_ROTATE_BYTES,
        rotate_s: float = DEFAULT_ROTATE_S,
        chunk_size: int = DEFAULT_CHUNK_BYTES,
        *,
        flush_s: float = DEFAULT_FLUSH_S,
        compression: str = "zstd",
        anchors: Mapping[str, Sequence[float]] | None = None,
        frame: str = foxglove.DEFAULT_FRAME,
        body_size_m: Sequence[float] = foxglove.DEFAULT_BODY_SIZE_M,
        foxglove_channels: bool = True,
        fsync: bool = False,
        make_dir: bool = True,
        axis_start_m: Sequence[float] = (),
        axis_end_m: Sequence[float] = (),
        site_name: str = "",
        site_json: str | None = None,
        site_source: str = "",
        roadway: Roadway | None = None,
    ) -> None:
        if rotate_bytes <= 0 or rotate_s <= 0 or chunk_size <= 0 or flush_s <= 0:
            raise ConfigError(
                "archive: rotate_bytes, rotate_s, chunk_size and flush_s must be positive"
            )
        if compression not in _COMPRESSION:
            raise ConfigError(
                f"archive: compression {compression!r} not one of {', '.join(_COMPRESSION)}"
            )
        if "/" in prefix or not prefix:
            raise ConfigError(f"archive: bad file prefix {prefix!r}")
        self.dir = Path(dir)
        if make_dir:
            self.dir.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.rotate_bytes = int(rotate_bytes)
        self.rotate_ns = int(rotate_s * NS_PER_S)
        self.chunk_size = int(chunk_size)
        self.flush_ns = int(flush_s * NS_PER_S)
        self.compression = _COMPRESSION[compression]
        self.anchors = {str(k): tuple(float(c) for c in v) for k, v in (anchors or {}).items()}
        self.frame = frame
        self.body_size_m = tuple(float(c) for c in body_size_m)
        self.foxglove_channels = foxglove_channels
        self.scene = foxglove.SceneBuilder(
            self.anchors,
            frame=frame,
            body_size_m=self.body_size_m,
            axis_start_m=axis_start_m,
            axis_end_m=axis_end_m,
            roadway_model=roadway,
        )
        self.site_name = site_name
        self.site_json = site_json
        self.site_source = site_source
        self.fsync = fsync
        self.files: list[Path] = []
        self.messages_written = 0
        self.messages_on_disk = 0
        self._file: _OpenFile | None = None
        self._last_log_ns: int | None = None
        self._closed = False

    # -- public --------------------------------------------------------------------------------

    @property
    def path(self) -> Path | None:
        """The file being written, or None before the first message / after close."""
        return self._file.path if self._file else None

    def write(self, key: str, msg: Message, log_time_ns: int) -> None:
        """Archive ``msg`` received on ``key`` at ``log_time_ns`` (+ its /tf and /scene views).

        InputError if the key is not a roadtwin key carrying this message type.
        """
        if self._closed:
            raise InputError("archive", "write after close")
        if not isinstance(msg, Message):
            raise InputError("archive", f"expected a roadtwin message, got {type(msg).__name__}")
        kind = keys.parse_key(key).kind
        if kind != msg.KEY_KIND:
            raise InputError(
                "archive", f"key {key!r} carries {keys.SCHEMA_BY_KIND[kind]}, not {msg.SCHEMA_NAME}"
            )
        log_ns = self._monotonic(int(log_time_ns))
        f = self._file_for(log_ns)
        payload = msg.to_json()
        self._add(
            f, key, msg.SCHEMA_NAME, message_schema_bytes(type(msg)), payload, log_ns, msg.t_ns
        )
        self.messages_written += 1
        if self.foxglove_channels:
            for topic, obj in self.scene.views(msg):
                self._add_json(f, topic, obj, log_ns, msg.t_ns)
        self._maybe_cut(f, log_ns)

    def note_gap(self, metadata: Mapping[str, str], log_time_ns: int) -> None:
        """Record a span lost on the bus (:data:`GAP_METADATA`) in the file of ``log_time_ns``
        (read back with :func:`roadtwin.archive_format.reader.read_bus_gaps`)."""
        if self._closed:
            raise InputError("archive", "write after close")
        f = self._file_for(self._monotonic(int(log_time_ns)))
        f.writer.add_metadata(GAP_METADATA, dict(metadata))

    def tick(self, now_ns: int) -> None:
        """Periodic call (e.g. every 0.5 s) with the receive clock: cuts a chunk older than
        flush_s and closes a file older than rotate_s even when no message arrives."""
        f = self._file
        if f is None:
            return
        if f.pending_since_ns is not None and now_ns - f.pending_since_ns >= self.flush_ns:
            self._cut(f)
        if now_ns - f.start_log_ns >= self.rotate_ns:
            self._finish_file()

    def flush(self) -> None:
        """Cut the open chunk now (everything written so far is then on disk)."""
        if self._file is not None:
            self._cut(self._file)

    def close(self) -> None:
        """Cut the last chunk and write the summary and footer. Idempotent."""
        if self._closed:
            return
        self._finish_file()
        self._closed = True

    @property
    def pending_messages(self) -> int:
        """Messages written into the open file's in-memory chunk, not yet on disk."""
        return self._file.pending_messages if self._file is not None else 0

    def abandon(self) -> int:
        """Give up the open file after a disk error, without writing more to it (its end has
        no summary nor footer: readers take it as cut short). Returns the messages lost with
        it (written but not yet on disk); the next write opens a new file. A file that holds no
        message on disk (a full disk refused its first chunk) is removed: no empty files."""
        f, self._file = self._file, None
        if f is None:
            return 0
        lost = f.pending_messages
        with contextlib.suppress(OSError):  # flushing buffered bytes may fail again
            f.stream.close()
        if f.messages_cut == 0:
            self._remove(f.path)
        return lost

    def _remove(self, path: Path) -> None:
        """Remove a file that holds no message (issue 22: a full disk left one per retry)."""
        with contextlib.suppress(OSError):
            path.unlink()
        if path in self.files:
            self.files.remove(path)

    def __enter__(self) -> ArchiveWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # -- internals -----------------------------------------------------------------------------

    def _monotonic(self, log_ns: int) -> int:
        # Keep log time non-decreasing: files stay in log-time order (see module docstring).
        if self._last_log_ns is not None and log_ns < self._last_log_ns:
            log_ns = self._last_log_ns
        self._last_log_ns = log_ns
        return log_ns

    def _file_for(self, log_ns: int) -> _OpenFile:
        f = self._file
        if f is not None:
            size = f.stream.tell() + f.pending_bytes
            if size >= self.rotate_bytes or log_ns - f.start_log_ns >= self.rotate_ns:
                self._finish_file()
                f = None
        if f is None:
            f = self._open_file(log_ns)
        return f

    def _open_file(self, log_ns: int) -> _OpenFile:
        self.dir.mkdir(parents=True, exist_ok=True)
        stamp = file_stamp(log_ns)
        n = len(self.files)
        while True:  # never overwrite: an earlier run may have used the same stamp
            path = self.dir / f"{self.prefix}-{stamp}-{n:04d}.mcap"
            try:
                stream = open(path, "xb")  # closed in _finish_file
                break
            except FileExistsError:
                n += 1
        self.files.append(path)
        try:
            writer = Writer(stream, chunk_size=_NEVER_CHUNK, compression=self.compression)
            writer.start(profile="", library=LIBRARY)
        except OSError:
            with contextlib.suppress(OSError):
                stream.close()
            self._remove(path)
            raise
        f = _OpenFile(path, stream, writer, log_ns)
        self._file = f
        self._describe(f, log_ns)
        if self.foxglove_channels:
            # Each file draws the roadway and anchors itself, so any one file opens stand-alone.
            for topic, obj in self.scene.static(log_ns):
                self._add_json(f, topic, obj, log_ns, log_ns)
        return f

    def _describe(self, f: _OpenFile, log_ns: int) -> None:
        """The site metadata and attachment of a new file (before any chunk)."""
        f.writer.add_metadata(SITE_METADATA, {
            "site": self.site_name,
            "frame": self.frame,
            "source": self.site_source,
            "library": LIBRARY,
            "foxglove_schemas": foxglove.SCHEMAS_VERSION,
        })  # fmt: skip
        f.writer.add_metadata(ANCHORS_METADATA, {
            aid: json.dumps(list(pos)) for aid, pos in self.anchors.items()
        })  # fmt: skip
        if self.site_json is not None:
            f.writer.add_attachment(create_time=log_ns, log_time=log_ns, name=SITE_ATTACHMENT,
                                    media_type=SITE_MEDIA_TYPE,
                                    data=self.site_json.encode("utf-8"))  # fmt: skip

    def _channel(self, f: _OpenFile, topic: str, schema_name: str, schema: bytes) -> int:
        cid = f.channel_ids.get(topic)
        if cid is None:
            sid = f.schema_ids.get(schema_name)
            if sid is None:
                sid = f.writer.register_schema(schema_name, SchemaEncoding.JSONSchema, schema)
                f.schema_ids[schema_name] = sid
                f.pending_bytes += len(schema)
            cid = f.writer.register_channel(topic, MessageEncoding.JSON, sid)
            f.channel_ids[topic] = cid
        return cid

    def _add(
        self,
        f: _OpenFile,
        topic: str,
        schema_name: str,
        schema: bytes,
        payload: bytes,
        log_ns: int,
        publish_ns: int,
    ) -> None:
        cid = self._channel(f, topic, schema_name, schema)
        seq = f.sequence[cid] = f.sequence.get(cid, 0) + 1
        f.writer.add_message(cid, log_time=log_ns, data=payload, publish_time=int(publish_ns),
                             sequence=seq)  # fmt: skip
        f.pending_bytes += len(payload) + MESSAGE_RECORD_OVERHEAD_BYTES
        if topic.startswith(keys.ROOT + "/"):
            f.pending_messages += 1
        if f.pending_since_ns is None:
            f.pending_since_ns = log_ns

    def _add_json(
        self, f: _OpenFile, topic: str, obj: Mapping[str, Any], log_ns: int, publish_ns: int
    ) -> None:
        schema_name = foxglove.TOPIC_SCHEMAS[topic]
        schema = foxglove.official_schema_bytes(schema_name)
        self._add(f, topic, schema_name, schema, foxglove.encode(obj), log_ns, publish_ns)

    def _maybe_cut(self, f: _OpenFile, log_ns: int) -> None:
        old = f.pending_since_ns is not None and log_ns - f.pending_since_ns >= self.flush_ns
        if f.pending_bytes >= self.chunk_size or old:
            self._cut(f)

    def _cut(self, f: _OpenFile) -> None:
        if f.pending_since_ns is None:
            return
        f.writer.flush()  # writes the chunk + its message indexes, flushes the stream
        if self.fsync:
            os.fsync(f.stream.fileno())
        self.messages_on_disk += f.pending_messages
        f.messages_cut += f.pending_messages
        f.pending_bytes = 0
        f.pending_messages = 0
        f.pending_since_ns = None

    def _finish_file(self) -> None:
        f = self._file
        if f is None:
            return
        self._file = None
        try:
            self._cut(f)
            f.writer.finish()
            f.stream.flush()
            if self.fsync:
                os.fsync(f.stream.fileno())
        finally:
            f.stream.close()
