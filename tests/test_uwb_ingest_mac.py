"""Authenticated anchors (issue 13, point 5): uwb-ingest on a real UDP socket with the site
requiring a MAC. Forged, unsigned, replayed, stale and cross-anchor datagrams are refused and
counted under their reason; only the genuine blinks become frames."""

from __future__ import annotations

import dataclasses
import os
import socket
import stat
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from roadtwin.bus.anchor_keys import load_anchor_keys, write_anchor_keys
from roadtwin.errors import ConfigError
from roadtwin.messages import Message, TdoaFrame
from roadtwin.uwb_ingest.service import IngestServer
from roadtwin.uwb_wire import AnchorReport, MacKey, encode
from test_uwb_ingest_service import ANCHORS, _blink, _settings, _wait_for

LIMIT_S = 20.0


def _counter() -> int:
    return time.time_ns() // 1000


def test_site_requiring_a_mac_takes_only_authentic_fresh_datagrams(tmp_path: Path) -> None:
    keys_file = tmp_path / "anchor-keys"
    secrets = write_anchor_keys(keys_file, list(ANCHORS))
    assert stat.S_IMODE(keys_file.stat().st_mode) == 0o600
    settings = dataclasses.replace(_settings(), anchor_keys_file=str(keys_file), require_mac=True)
    got: list[Message] = []
    server = IngestServer(settings, got.append)
    host, port = server.bind()
    stop = threading.Event()
    loop = threading.Thread(target=server.run, args=(stop,), daemon=True)
    loop.start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    last: dict[str, int] = {}

    def signed(r: AnchorReport, key_id: str | None = None, secret: bytes | None = None,
               counter: int | None = None) -> bytes:  # fmt: skip
        kid = key_id or r.anchor
        c = counter if counter is not None else max(_counter(), last.get(kid, 0) + 1)
        last[kid] = max(last.get(kid, 0), c)
        return encode([r], MacKey(kid, secret or secrets[kid], c))

    def send(data: bytes) -> None:
        nonlocal sent
        tx.sendto(data, (host, port))
        sent += 1
        _wait_for(lambda s=sent: server.counters["datagrams_received"] >= s, f"{sent}")

    try:
        genuine = _blink("E", 1, np.array([1.0, 1.5, 1.2]), 10**12)
        replay = None
        for r in genuine:
            data = signed(r)
            send(data)
            replay = replay or data
        forged_blink = _blink("F", 1, np.array([3.0, 2.0, 1.0]), 2 * 10**12)
        send(encode([forged_blink[0]]))  # unsigned
        send(signed(forged_blink[1], secret=os.urandom(32)))  # wrong key
        send(signed(forged_blink[2], key_id="A1"))  # A1's key vouching for another anchor
        send(encode([forged_blink[3]], MacKey("X9", os.urandom(32), _counter())))  # unknown key
        assert replay is not None
        send(replay)  # the first genuine datagram again
        send(signed(forged_blink[0], counter=_counter() - 60 * 10**6))  # a minute old
        _wait_for(lambda: any(isinstance(m, TdoaFrame) for m in got), "the genuine frame")
    finally:
        tx.close()
        stop.set()
        loop.join(LIMIT_S)
        server.close()
    assert not loop.is_alive()
    frames = [m for m in got if isinstance(m, TdoaFrame)]
    assert [(f.tag, f.seq, f.rx_count) for f in frames] == [("E", 1, 4)]
    c = server.counters
    assert c["datagrams_ok"] == 4
    for reason in ("unauthenticated", "bad_mac", "mac_anchor", "unknown_key", "mac_replayed",
                   "mac_stale"):  # fmt: skip
        assert c[f"datagram_{reason}"] == 1, reason


def test_anchor_keys_file_must_be_private_and_well_formed(tmp_path: Path) -> None:
    p = tmp_path / "keys"
    write_anchor_keys(p, ["A1"])
    assert set(load_anchor_keys(p)) == {"A1"}
    p.chmod(0o644)
    with pytest.raises(ConfigError, match="readable by others"):
        load_anchor_keys(p)
    p.write_text("A1 abcd\n")
    p.chmod(0o600)
    with pytest.raises(ConfigError, match="shorter than 16 bytes"):
        load_anchor_keys(p)
    with pytest.raises(ConfigError, match="anchor_keys_file"):
        dataclasses.replace(_settings(), require_mac=True)
