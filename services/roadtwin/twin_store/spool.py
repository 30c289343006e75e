"""Append-only on-disk spool of row batches, used while the database is unreachable.

Layout: ``<dir>/seg-0000000001.jsonl``, ``seg-0000000002.jsonl``, ... Each line is one batch,
``{"table": "tag_fix", "rows": [{...}, ...]}``, compact JSON ending in ``\\n``. Segments are
replayed in number order and, within one, line order; so rows reach the database in the order they
were accepted.

Durability (the fsync policy): ``append`` writes the line, flushes and ``os.fsync``s the file
before returning (``fsync=True``, the default); the directory is fsync'd when a segment is
created. So a batch that ``append`` returned for survives a process kill or a power loss.
A crash in the middle of ``append`` leaves at most one torn last line (no ``\\n``): that batch
was never acknowledged, and the reader skips it (counted in ``torn_lines``). A line that does end
in ``\\n`` but does not parse is damage, not a torn write: the segment is kept as
``*.jsonl.corrupt`` for a human instead of being removed (counted in ``corrupt_lines``).

The spool is read on construction, so rows spooled before a restart are replayed after it.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from roadtwin.errors import ConfigError
from roadtwin.twin_store.rows import Row

_logger = logging.getLogger(__name__)

#: Size at which the writer starts a new segment (so replayed segments can be deleted early).
SEGMENT_MAX_BYTES = 4 * 1024 * 1024

_SEG_RE = re.compile(r"^seg-(\d{10})\.jsonl$")


@dataclass(frozen=True)
class SpoolRecord:
    """One spooled batch: table name and its rows."""

    table: str
    rows: list[Row]


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Spool:
    """The spool directory (see the module docstring). Not thread-safe."""

    def __init__(
        self,
        directory: str | Path,
        *,
        segment_max_bytes: int = SEGMENT_MAX_BYTES,
        fsync: bool = True,
    ) -> None:
        if segment_max_bytes <= 0:
            raise ConfigError("spool segment_max_bytes must be > 0")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.segment_max_bytes = segment_max_bytes
        self.fsync = fsync
        self._fh: IO[bytes] | None = None
        self._fh_path: Path | None = None
        self.appended_rows = 0
        self.appended_batches = 0
        self.removed_segments = 0
        self.corrupt_segments = 0
        self.torn_lines = 0
        self.corrupt_lines = 0
        self._rows_in: dict[Path, int] = {}  # rows read from each segment (for pending_rows)
        self._corrupt: set[Path] = set()  # segments with damaged lines: renamed, not deleted
        existing = self.segments()
        self._next = 1 + max((int(_SEG_RE.match(p.name).group(1)) for p in existing), default=0)  # type: ignore[union-attr]
        # Rows waiting on disk (counted once here, then kept up to date by append/remove).
        self.pending_rows = sum(len(r.rows) for p in existing for r in self._read(p, count=False))

    # -- writing ------------------------------------------------------------------------------

    def append(self, table: str, rows: Sequence[Row]) -> None:
        """Append one batch durably (returns after fsync). OSError propagates: not accepted."""
        if not rows:
            return
        line = json.dumps({"table": table, "rows": list(rows)}, separators=(",", ":"))
        data = line.encode("utf-8") + b"\n"
        if self._fh is None or self._fh.tell() >= self.segment_max_bytes:
            self._rotate()
        assert self._fh is not None and self._fh_path is not None
        self._fh.write(data)
        self._fh.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())
        self.appended_rows += len(rows)
        self.appended_batches += 1
        self.pending_rows += len(rows)

    def _rotate(self) -> None:
        self.seal()
        path = self.directory / f"seg-{self._next:010d}.jsonl"
        self._next += 1
        self._fh = open(path, "ab")
        self._fh_path = path
        if self.fsync:
            _fsync_dir(self.directory)

    def seal(self) -> None:
        """Close the segment being written; the next append starts a new one."""
        fh, self._fh, self._fh_path = self._fh, None, None
        if fh is not None:
            fh.close()

    # -- reading and removing -----------------------------------------------------------------

    def segments(self) -> list[Path]:
        """Segment files, oldest first (including the one being written, if any)."""
        return sorted(p for p in self.directory.iterdir() if _SEG_RE.match(p.name))

    @property
    def has_pending(self) -> bool:
        return self.pending_rows > 0 or bool(self.segments())

    def read(self, path: Path) -> list[SpoolRecord]:
        """Batches of one segment in order (torn/corrupt lines skipped and counted)."""
        return self._read(path, count=True)

    def _read(self, path: Path, *, count: bool) -> list[SpoolRecord]:
        data = path.read_bytes()
        out: list[SpoolRecord] = []
        lines = data.split(b"\n")
        last = lines.pop()  # b"" when the file ends in "\n"; else a torn write
        if last:
            if count:
                self.torn_lines += 1
            _logger.warning("spool %s: skipping a torn last line (%d bytes)", path.name, len(last))
        bad = 0
        for ln in lines:
            if not ln:
                continue
            try:
                doc = json.loads(ln)
                rec = SpoolRecord(str(doc["table"]), list(doc["rows"]))
            except (ValueError, KeyError, TypeError):
                bad += 1
                continue
            out.append(rec)
        if bad:
            if count:
                self.corrupt_lines += bad
            _logger.error("spool %s: %d corrupt line(s); segment kept as .corrupt", path.name, bad)
        self._rows_in[path] = sum(len(r.rows) for r in out)
        if bad:
            self._corrupt.add(path)
        return out

    def remove(self, path: Path) -> None:
        """Drop a segment whose batches are all in the database (a damaged one is renamed)."""
        if self._fh_path == path:
            self.seal()
        rows = self._rows_in.pop(path, 0)
        if path in self._corrupt:
            path.rename(path.with_name(path.name + ".corrupt"))
            self._corrupt.discard(path)
            self.corrupt_segments += 1
        else:
            path.unlink()
        if self.fsync:
            _fsync_dir(self.directory)
        self.pending_rows = max(0, self.pending_rows - rows)
        self.removed_segments += 1

    def close(self) -> None:
        self.seal()

    def counters(self) -> dict[str, int]:
        return {
            "spool_pending_rows": self.pending_rows,
            "spool_segments": len(self.segments()),
            "spool_torn_lines": self.torn_lines,
            "spool_corrupt_lines": self.corrupt_lines,
        }
