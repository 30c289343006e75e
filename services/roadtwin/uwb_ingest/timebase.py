"""The anchors' time base: anchor-clock picoseconds -> Unix ns, checked against this host's clock.

The anchors share one synchronised clock that counts u64 picoseconds from *their* zero; the
site file says when that zero was in UTC (``[ingest] clock_epoch_unix_ns``), so

    t_ns = clock_epoch_unix_ns + rx_ps // 1000                    (Unix ns, UTC)

The u64 counter spans only ~213.5 days, so ``clock_epoch_unix_ns = 0`` can never give the
present: it maps every blink to 1970. Every report's mapped time is checked against the host's
wall clock before it touches any state:

- more than ``[site] max_ahead_s`` ahead: refused, ``rejected_future`` (AheadGuard);
- more than ``[ingest] max_behind_s`` behind: the time base is wrong (epoch unset or stale, or
  the anchor clock was reset): refused, ``rejected_time_base``.

Each refusal is logged (the first, then one in LOG_EVERY) with the mapped time, its distance
from the host clock and the setting to fix. The wall clock is injected (tests pass their own).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from roadtwin.constants import NS_PER_S
from roadtwin.errors import ConfigError
from roadtwin.services import AheadGuard

_log = logging.getLogger(__name__)

#: Picoseconds per nanosecond (wire time -> Unix ns).
PS_PER_NS = 1000
#: Default of ``[ingest] max_behind_s``: a day. Live blinks are forwarded within milliseconds;
#: the slack covers the anchors' crystal drift against UTC (20 ppm is ~1.7 s a day) over the
#: months one epoch is used, and is still far below the distance of 1970 or a stale epoch.
DEFAULT_MAX_BEHIND_S = 86_400.0
#: Log a refusal at most once per this many of one reason (the first always).
LOG_EVERY = 1000

REJECTED_FUTURE = "rejected_future"
REJECTED_TIME_BASE = "rejected_time_base"


def _utc(t_ns: int) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_ns // NS_PER_S))


class TimeBase:
    """Maps and checks receive times. ``check(tag, rx_ps)`` -> None (fine) or the counter name."""

    def __init__(
        self,
        epoch_unix_ns: int,
        max_ahead_s: float,
        max_behind_s: float = DEFAULT_MAX_BEHIND_S,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        if not max_behind_s > 0:
            raise ConfigError(f"ingest.max_behind_s must be > 0, got {max_behind_s!r}")
        self.epoch_unix_ns = int(epoch_unix_ns)
        self.ahead = AheadGuard(max_ahead_s, clock_ns)
        self.max_behind_ns = int(max_behind_s * NS_PER_S)
        self._clock_ns = clock_ns
        self._refused: dict[str, int] = {REJECTED_FUTURE: 0, REJECTED_TIME_BASE: 0}

    def unix_ns(self, rx_ps: int) -> int:
        """t_ns = clock_epoch_unix_ns + rx_ps // 1000."""
        return self.epoch_unix_ns + rx_ps // PS_PER_NS

    def check(self, tag: str, rx_ps: int) -> str | None:
        t_ns = self.unix_ns(rx_ps)
        if self.ahead.refuses(t_ns):
            self._note(REJECTED_FUTURE, tag, t_ns)
            return REJECTED_FUTURE
        if t_ns < self._clock_ns() - self.max_behind_ns:
            self._note(REJECTED_TIME_BASE, tag, t_ns)
            return REJECTED_TIME_BASE
        return None

    def _note(self, reason: str, tag: str, t_ns: int) -> None:
        self._refused[reason] += 1
        n = self._refused[reason]
        if n % LOG_EVERY != 1:
            return
        off_s = (t_ns - self._clock_ns()) / NS_PER_S
        if reason == REJECTED_FUTURE:
            _log.warning(
                "uwb-ingest: blink of tag %s maps to %s, %.1f s ahead of this host's clock "
                "(limit [site] max_ahead_s = %.1f s): refused (%d so far). If every blink is "
                "refused, fix [ingest] clock_epoch_unix_ns (now %d) or this host's clock (NTP)",
                tag, _utc(t_ns), off_s, self.ahead.max_ahead_ns / NS_PER_S, n,
                self.epoch_unix_ns,
            )  # fmt: skip
        else:
            _log.warning(
                "uwb-ingest: blink of tag %s maps to %s, %.0f s behind this host's clock "
                "(limit [ingest] max_behind_s = %.0f s): the anchors' time base is wrong, refused "
                "(%d so far). Set [ingest] clock_epoch_unix_ns (now %d) to the Unix time in ns "
                "at which the anchor clock read 0 (see deploy/MULTI-HOST.md, 'Time base')",
                tag, _utc(t_ns), -off_s, self.max_behind_ns / NS_PER_S, n, self.epoch_unix_ns,
            )  # fmt: skip
