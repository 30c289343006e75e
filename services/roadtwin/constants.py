"""Constants shared by every part of roadtwin: one home each (issue 25).

Pure values, no imports: geometry/, config and every service may import this module.
"""

from __future__ import annotations

#: Nanoseconds per second (every ``t_ns`` is integer nanoseconds since the Unix epoch, UTC).
NS_PER_S = 1_000_000_000
#: [site] max_ahead_s: how far ahead of the receiving host's own clock a message's time may be
#: (s); input dated further ahead is refused and counted (``rejected_future``, issue 10).
DEFAULT_MAX_AHEAD_S = 5.0
#: The health period of every service whose section gives none (s).
DEFAULT_HEALTH_INTERVAL_S = 5.0
