"""Progress on a terminal, silence when piped (long offline runs)."""

from __future__ import annotations

import sys
import time
from typing import TextIO

#: Redraw at most this often so progress costs nothing measurable.
REDRAW_INTERVAL_S = 0.2


class Progress:
    """A one-line counter on stderr, drawn only when stderr is a terminal."""

    def __init__(self, label: str, total: int, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.label = label
        self.total = max(int(total), 1)
        self._last = 0.0

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < REDRAW_INTERVAL_S and done < self.total:
            return
        self._last = now
        pct = 100.0 * done / self.total
        self.stream.write(f"\r{self.label}: {done}/{self.total} ({pct:5.1f}%)")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()
