"""Re-publish an archive: the typed roadtwin channels, in recorded order, at recorded pace.

Pace follows the recorded receive times (MCAP log_time): message k is published
(log_k - log_0) / speed seconds after the first one. ``speed=None`` publishes as fast as
possible. /tf, /scene and foreign channels are not replayed (they are views derived from the
typed messages, which an archiver re-creates).

Clock and sleep are arguments (tests pass a fake clock), as in the rest of roadtwin: nothing
here reads the time itself unless the defaults are used.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from roadtwin.archive_format.reader import ArchiveReader, ReadReport
from roadtwin.constants import NS_PER_S
from roadtwin.errors import InputError, RoadtwinError
from roadtwin.messages import Message

Publish = Callable[[str, Message], None]


@dataclass(frozen=True)
class ReplayStats:
    """Outcome of a replay.

    published: messages handed to ``publish``. undecodable: roadtwin-channel payloads that failed
    validation (skipped, counted). recorded_s: log-time span replayed; wall_s: clock time it took;
    achieved_speed: recorded_s / wall_s (multiples of real time; inf if wall_s is 0, nan if
    fewer than two messages). report: what the reader could not read.
    """

    published: int
    undecodable: int
    recorded_s: float
    wall_s: float
    achieved_speed: float
    report: ReadReport

    def summary(self) -> str:
        return (
            f"replayed {self.published} messages ({self.undecodable} undecodable) spanning "
            f"{self.recorded_s:.3f} s in {self.wall_s:.3f} s: x{self.achieved_speed:.2f} real time; "
            f"{self.report.summary()}"
        )


def replay(
    files: str | os.PathLike[str] | Iterable[str | os.PathLike[str]],
    publish: Publish,
    speed: float | None = 1.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> ReplayStats:
    """Publish every typed message of ``files`` (file(s) / folder(s)) as ``publish(key, msg)``.

    speed: 1.0 recorded pace, N > 0 N times faster, None as fast as possible.
    clock: seconds, monotonic; sleep(seconds) waits. Returns :class:`ReplayStats`.
    """
    if speed is not None and not (math.isfinite(speed) and speed > 0):
        raise InputError("replay speed", f"must be a positive number or None, got {speed!r}")
    reader = ArchiveReader(files, roadtwin_only=True)
    published = undecodable = 0
    first_log: int | None = None
    last_log = 0
    start = 0.0
    for m in reader:
        try:
            msg = m.decode()
        except RoadtwinError:
            undecodable += 1
            continue
        if first_log is None:
            first_log = m.log_time_ns
            start = clock()
        elif speed is not None:
            # Due time of this message: t_k = start + (log_k - log_0) / speed.
            due = start + (m.log_time_ns - first_log) / NS_PER_S / speed
            wait = due - clock()
            if wait > 0:
                sleep(wait)
        publish(m.topic, msg)
        published += 1
        last_log = m.log_time_ns
    wall = clock() - start if first_log is not None else 0.0
    recorded = (last_log - first_log) / NS_PER_S if first_log is not None else 0.0
    if published < 2:
        achieved = math.nan
    elif wall <= 0:
        achieved = math.inf
    else:
        achieved = recorded / wall  # multiples of real time
    return ReplayStats(published, undecodable, recorded, wall, achieved, reader.report)
