"""Authenticated anchors: the receiver's check of the UDP wire format's MAC (issue 13).

A site gives each anchor a secret ([ingest] anchor_keys_file: lines ``<anchor id> <hex>``,
a file only the service may read). A datagram with the MAC flag must verify under the key of
its key id, carry reports of that anchor only (one anchor's key vouches for nothing else),
and have a counter (the sender's Unix time in microseconds) within ``window_s`` of this
host's clock and above the last one accepted from that key. With ``require`` a datagram
without a MAC is refused. Why a time counter and not the blink sequence: the sequence number
of an unauthenticated datagram is exactly what an attacker sets; the counter is covered by
the MAC, and the window keeps an old capture useless after an ingest restart, when the last
accepted counter is gone.
"""

from __future__ import annotations

import os
import stat
import time
from collections.abc import Callable, Mapping
from pathlib import Path

from roadtwin.errors import ConfigError
from roadtwin.uwb_wire import Datagram, Reason, mac_ok

#: Shortest secret accepted (bytes): 128 bits, the tag's strength.
MIN_SECRET_BYTES = 16


def load_anchor_keys(path: str | Path) -> dict[str, bytes]:
    """Anchor secrets from ``path`` (``<anchor id> <hex>`` per line, # comments). ConfigError
    if the file is readable by others than its owner, or a line or key is malformed."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
        text = p.read_text("utf-8")
    except OSError as exc:
        raise ConfigError(f"ingest.anchor_keys_file: {p}: {exc.strerror}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ConfigError(f"ingest.anchor_keys_file: {p} is readable by others (chmod 600)")
    keys: dict[str, bytes] = {}
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        try:
            if len(parts) != 2:
                raise ValueError("expected '<anchor id> <hex key>'")
            secret = bytes.fromhex(parts[1])
        except ValueError as exc:
            raise ConfigError(f"ingest.anchor_keys_file: {p}:{n}: {exc}") from None
        if len(secret) < MIN_SECRET_BYTES:
            raise ConfigError(f"ingest.anchor_keys_file: {p}:{n}: key shorter than 16 bytes")
        keys[parts[0]] = secret
    return keys


def write_anchor_keys(path: str | Path, anchors: list[str]) -> dict[str, bytes]:
    """A new random 32-byte secret per anchor, written to ``path`` with mode 0600."""
    keys = {a: os.urandom(32) for a in anchors}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write("# anchor secrets for the UDP MAC (roadtwin.uwb_ingest.auth); keep private\n")
        for a, k in keys.items():
            f.write(f"{a} {k.hex()}\n")
    return keys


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

    def check(self, dg: Datagram) -> Reason | None:
        if not dg.authenticated:
            return Reason.UNAUTHENTICATED if self.require else None
        secret = self._secrets.get(dg.key_id)
        if secret is None:
            return Reason.UNKNOWN_KEY
        if not mac_ok(dg, secret):
            return Reason.BAD_MAC
        if any(r.anchor != dg.key_id for r in dg.reports):
            return Reason.MAC_ANCHOR
        now_us = self._clock_ns() // 1000
        if abs(dg.counter - now_us) > self._window_us:
            return Reason.MAC_STALE
        if dg.counter <= self._last.get(dg.key_id, -1):
            return Reason.MAC_REPLAYED
        self._last[dg.key_id] = dg.counter
        return None
