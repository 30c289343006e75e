"""Authenticated anchors: the receiver's check of the UDP wire format's MAC (issue 13).

A site gives each anchor a secret ([ingest] anchor_keys_file: lines ``<anchor id> <hex>``,
a file only the service may read). A datagram with the MAC flag must verify under the key of
its key id, carry reports of that anchor only (one anchor's key vouches for nothing else),
and have a counter (the sender's Unix time in microseconds) within ``window_s`` of this
host's clock and above the last one accepted from that key. The window is judged at the datagram's ARRIVAL (the kernel's receive
timestamp the service passes in), not when it is processed: an ingest that falls behind under
load must not refuse authentic datagrams as stale. With ``require`` a datagram
without a MAC is refused. Why a time counter and not the blink sequence: the sequence number
of an unauthenticated datagram is exactly what an attacker sets; the counter is covered by
the MAC, and the window keeps an old capture useless after an ingest restart, when the last
accepted counter is gone.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping

from roadtwin.errors import ConfigError
from roadtwin.uwb_wire import Datagram, Reason, mac_ok


class DatagramAuth:
    """Checks decoded datagrams; ``check(dg)`` is None when it may be used, else the Reason."""

    def __init__(
        self,
        secrets: Mapping[str, bytes],
        *,
        require: bool,
        window_s: float = 5.0,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        if not window_s > 0:
            raise ConfigError("ingest.mac_window_s must be > 0")
        self._secrets = dict(secrets)
        self.require = require
        self._window_us = int(window_s * 1e6)
        self._clock_ns = clock_ns
        self._last: dict[str, int] = {}

    def check(self, dg: Datagram, arrival_ns: int | None = None) -> Reason | None:
        """None when ``dg`` may be used, else the Reason; ``arrival_ns``: Unix ns at which it
        arrived (default: now)."""
        if not dg.authenticated:
            return Reason.UNAUTHENTICATED if self.require else None
        secret = self._secrets.get(dg.key_id)
        if secret is None:
            return Reason.UNKNOWN_KEY
        if not mac_ok(dg, secret):
            return Reason.BAD_MAC
        if any(r.anchor != dg.key_id for r in dg.reports):
            return Reason.MAC_ANCHOR
        now_us = (self._clock_ns() if arrival_ns is None else arrival_ns) // 1000
        if abs(dg.counter - now_us) > self._window_us:
            return Reason.MAC_STALE
        if dg.counter <= self._last.get(dg.key_id, -1):
            return Reason.MAC_REPLAYED
        self._last[dg.key_id] = dg.counter
        return None
