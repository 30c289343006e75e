"""uwb-ingest loop on a real UDP socket: valid blinks interleaved with a garbage flood."""

from __future__ import annotations

import dataclasses
import random
import socket
import struct
import threading
import time
import zlib

import numpy as np

from netutil import until
from roadtwin.config import Machine, parse_site
from roadtwin.messages import Health, Message, TdoaFrame
from roadtwin.uwb_ingest.assembly import SPEED_OF_LIGHT_MPS, AssemblerConfig
from roadtwin.uwb_ingest.service import IngestServer, IngestSettings, settings_from_site
from roadtwin.uwb_wire import AnchorReport, encode

ANCHORS = ("A1", "A2", "A3", "A4")
POS = ((0.0, 0.0, 2.8), (5.0, 0.0, 0.3), (5.0, 3.0, 2.8), (0.0, 3.0, 0.3))
#: Liveness bound only (the receiver must catch up at all), never a speed assertion.
CATCH_UP_LIMIT_S = 20.0


def _settings() -> IngestSettings:
    asm = AssemblerConfig(
        site="lab",
        anchors=ANCHORS,
        anchor_positions_m=POS,
        tags=frozenset({"E", "F", "G"}),
        blink_timeout_ms=30.0,
        # The anchor clock read 0 a minute ago: blinks at 1..2.5 s map to about now.
        clock_epoch_unix_ns=time.time_ns() - 60 * 10**9,
    )
    return IngestSettings(assembler=asm, udp_host="127.0.0.1", udp_port=0, health_interval_s=0.2)


def _blink(tag: str, seq: int, pos: np.ndarray, t_ps: int) -> list[AnchorReport]:
    d = np.linalg.norm(np.asarray(POS) - pos, axis=1)
    return [
        AnchorReport(tag, seq, a, t_ps + round(di / SPEED_OF_LIGHT_MPS * 1e12))
        for a, di in zip(ANCHORS, d, strict=True)
    ]


def _crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def _garbage(rng: random.Random) -> tuple[str, bytes]:
    """One hostile datagram and the counter it must land in."""
    kind = rng.randrange(6)
    if kind == 0:
        return "datagram_truncated", rng.randbytes(rng.randrange(0, 14))
    if kind == 1:
        return "datagram_oversize", rng.randbytes(rng.randrange(1401, 60_000))
    if kind == 2:
        return "datagram_bad_magic", b"XXXX" + rng.randbytes(rng.randrange(20, 1300))
    if kind == 3:  # valid-looking: correct header, corrupted report bytes
        good = bytearray(encode([AnchorReport("E", 1, "A1", 5)]))
        good[12] ^= 0xFF
        return "datagram_bad_crc", bytes(good)
    if kind == 4:
        good = encode([AnchorReport("E", 1, "A1", 5)])
        return "datagram_bad_version", _crc(good[:4] + b"\x07" + good[5:-4])
    # Perfectly valid datagram of a tag the site does not know.
    return "unknown_tag", encode([AnchorReport("ZZ", rng.randrange(2**32), "A1", 5)])


def _wait_for(pred, what: str) -> None:
    until(pred, f"receiver never caught up: {what}", CATCH_UP_LIMIT_S, poll_s=0.002)


def test_valid_blinks_survive_garbage_flood_on_real_socket() -> None:
    rng = random.Random(3)
    nrng = np.random.default_rng(3)
    got: list[Message] = []
    lock = threading.Lock()

    def publish(msg: Message) -> None:
        with lock:
            got.append(msg)

    server = IngestServer(_settings(), publish)
    host, port = server.bind()
    stop = threading.Event()
    loop = threading.Thread(target=server.run, args=(stop,), daemon=True)
    loop.start()
    expected_rejects: dict[str, int] = {}
    expected: dict[tuple[str, int], np.ndarray] = {}
    sent = 0
    n_blinks = 150
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for i in range(n_blinks):
            tag = "EFG"[i % 3]
            seq = i // 3
            pos = nrng.uniform((0.5, 0.5, 0.2), (4.5, 2.5, 2.5))
            expected[(tag, seq)] = pos
            reports = _blink(tag, seq, pos, 10**12 + i * 10**10)
            rng.shuffle(reports)
            for r in reports:
                for _ in range(rng.randrange(0, 6)):
                    reason, junk = _garbage(rng)
                    expected_rejects[reason] = expected_rejects.get(reason, 0) + 1
                    tx.sendto(junk, (host, port))
                    sent += 1
                tx.sendto(encode([r]), (host, port))
                sent += 1
            # Keep the kernel queue short so no datagram is dropped (exact counts below).
            _wait_for(lambda s=sent: server.counters["datagrams_received"] >= s, f"{sent}")
        _wait_for(lambda: sum(isinstance(m, TdoaFrame) for m in list(got)) >= n_blinks, "frames")
    finally:
        tx.close()
        stop.set()
        loop.join(CATCH_UP_LIMIT_S)
        server.close()
    assert not loop.is_alive()
    frames = [m for m in got if isinstance(m, TdoaFrame)]
    assert sorted((f.tag, f.seq) for f in frames) == sorted(expected)
    anchors = np.asarray(POS)
    for f in frames:
        p = expected[(f.tag, f.seq)]
        r = np.linalg.norm(anchors - p, axis=1)
        ref = ANCHORS.index(f.anchor_a)
        want = [r[ANCHORS.index(b)] - r[ref] for b in f.anchor_b]
        np.testing.assert_allclose(f.tdoa_m, want, atol=1e-3)
        assert f.rx_count == 4 and f.anchor_a == "A1"
    c = server.counters
    assert c["datagrams_received"] == sent
    assert c["datagrams_ok"] == n_blinks * 4 + expected_rejects.get("unknown_tag", 0)
    for reason, n in expected_rejects.items():
        assert c[reason] == n, reason
    assert c["frames_emitted"] == n_blinks and c["blinks_complete"] == n_blinks
    assert sum(expected_rejects.values()) > 500  # a real flood was sent
    health = [m for m in got if isinstance(m, Health)]
    assert health[0].status == "starting" and health[-1].status == "stopping"
    assert health[-1].counters["frames_emitted"] == n_blinks
    assert health[-1].key() == "roadtwin/lab/health/uwb-ingest/main"


def test_partial_blink_is_published_after_timeout_and_flush_on_stop() -> None:
    got: list[Message] = []
    server = IngestServer(_settings(), got.append)
    host, port = server.bind()
    stop = threading.Event()
    loop = threading.Thread(target=server.run, args=(stop,), daemon=True)
    loop.start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        reports = _blink("E", 1, np.array([1.0, 1.0, 1.0]), 10**12)
        tx.sendto(encode(reports[:3]), (host, port))  # one datagram, 3 anchors, A4 missing
        _wait_for(lambda: any(isinstance(m, TdoaFrame) for m in list(got)), "timeout frame")
    finally:
        tx.close()
        stop.set()
        loop.join(CATCH_UP_LIMIT_S)
        server.close()
    (f,) = [m for m in got if isinstance(m, TdoaFrame)]
    assert f.anchor_b == ["A2", "A3"] and f.rx_count == 3
    assert server.counters["blinks_timed_out"] == 1


def test_settings_from_loaded_site_file() -> None:
    from roadtwin.config import load_site

    site = load_site(None)
    s = settings_from_site(site)
    assert s.assembler.site == site.name and s.assembler.anchors == site.anchor_ids
    assert s.assembler.tags == frozenset(site.tags)
    assert s.udp_port == site.ingest.udp_port and s.udp_host == site.ingest.udp_host
    np.testing.assert_array_equal(s.assembler.anchor_positions_m, site.anchor_positions_m())


def test_settings_from_site_mapping() -> None:
    # settings come from the SiteConfig only (the [ingest] dataclass holds the defaults); a
    # machine of two tags is below what a site file may declare, so it is put in directly
    site = parse_site({
        "site": {"name": "lab"},
        "anchors": [{"id": a, "position_m": list(p)} for a, p in zip(ANCHORS, POS, strict=True)],
        "machines": [{"id": "rh1", "tags": {"E": [0, 0, 0], "F": [1, 0, 0], "G": [0, 1, 0]}}],
        "ingest": {"udp_host": "0.0.0.0", "udp_port": 50000, "blink_timeout_ms": 20},
        "bus": {"connect": ["tcp/127.0.0.1:7447"]},
    })
    site = dataclasses.replace(site, machines=(Machine("rh1", {"E": (0, 0, 0), "F": (1, 0, 0)}),))
    s = settings_from_site(site)
    assert s.udp_host == "0.0.0.0" and s.udp_port == 50000
    assert s.assembler.anchors == ANCHORS and s.assembler.tags == frozenset({"E", "F"})
    assert s.assembler.blink_timeout_ms == 20.0 and s.assembler.site == "lab"
