"""The package's one log format: ``ts=... level=... logger=... msg="..."`` (logfmt).

Its own small module (only the standard library) so an offline command can log without
importing the service machinery of roadtwin.services, which re-exports it.
"""

from __future__ import annotations

import logging
import time

__all__ = ["LogfmtFormatter"]


class LogfmtFormatter(logging.Formatter):
    """``ts=... level=... logger=... msg="..."`` (values with spaces or quotes are quoted)."""

    def format(self, record: logging.LogRecord) -> str:
        ts = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
        ms = int(record.msecs)
        parts = [
            f"ts={ts}.{ms:03d}Z",
            f"level={record.levelname}",
            f"logger={record.name}",
            f"msg={_quote(record.getMessage())}",
        ]
        if record.exc_info:
            parts.append(f"exc={_quote(self.formatException(record.exc_info))}")
        return " ".join(parts)


def _quote(value: str) -> str:
    if value and not any(c in value for c in ' "=\n\t'):
        return value
    escaped = value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
    return f'"{escaped}"'
