"""The anchors' MAC secrets on disk: ``<anchor id> <hex key>`` per line, mode 0600.

Shared by the receiver (uwb-ingest, roadtwin.uwb_ingest.auth) and the senders that sign like
anchors (the simulated anchors of `roadtwin up`); the format itself is roadtwin.uwb_wire.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from roadtwin.errors import ConfigError
from roadtwin.security.passwords import write_secret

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
    lines = ["# anchor secrets for the UDP MAC (roadtwin.uwb_ingest.auth); keep private\n",
             *(f"{a} {k.hex()}\n" for a, k in keys.items())]  # fmt: skip
    write_secret(Path(path), "".join(lines).encode("utf-8"))
    return keys
