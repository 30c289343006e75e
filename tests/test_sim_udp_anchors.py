"""Simulated anchors over UDP: grouping, pacing with an injected clock, simulator end to end."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from helpers import FakeClock
from roadtwin.errors import InputError
from roadtwin.messages import Message, TdoaFrame
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.generate import simulate, sync_frames
from roadtwin.sim.site import paper_lab
from roadtwin.sim.udp_anchors import RxRecord, UdpAnchors, datagrams, records_from_sim, to_report
from roadtwin.uwb_ingest.assembly import SPEED_OF_LIGHT_MPS, AssemblerConfig
from roadtwin.uwb_ingest.service import IngestServer, IngestSettings
from roadtwin.uwb_wire import decode

CATCH_UP_LIMIT_S = 20.0  # liveness bound only


def _recs() -> list[RxRecord]:
    out = []
    for seq, t in enumerate((0.0, 0.1, 0.2)):
        for tag in ("E", "F"):
            for i, a in enumerate(("A", "B", "C")):
                out.append(
                    RxRecord(
                        tag, seq, t, a, t + 1e-8 * (i + 1), heard=(a != "C" or seq), nlos=i == 1
                    )
                )
    return out


def test_per_blink_grouping_is_one_datagram_per_anchor_per_blink() -> None:
    out = list(datagrams(_recs()))
    # 3 blinks x 2 tags x 3 anchors, minus the 2 unheard (seq 0, anchor C).
    assert len(out) == 16
    decoded = [decode(d) for _, d in out]
    assert all(len(d) == 1 for d in decoded)
    assert decoded[0][0] == to_report(RxRecord("E", 0, 0.0, "A", 1e-8))
    assert decoded[0][0].rx_ps == 10_000 and decoded[0][0].nlos_hint is None
    assert [t for t, _ in out][:4] == [0.0, 0.0, 0.0, 0.0]


def test_batched_grouping_packs_each_anchors_reports_of_one_instant() -> None:
    out = list(datagrams(_recs(), grouping="batched", send_nlos_hint=True))
    assert len(out) == 2 + 3 + 3  # t=0: anchors A, B; t=0.1, 0.2: A, B, C
    first = decode(out[0][1])
    assert [(r.tag, r.anchor) for r in first] == [("E", "A"), ("F", "A")]
    assert [r.nlos_hint for r in decode(out[1][1])] == [True, True]


def test_bad_records_and_options_are_rejected() -> None:
    with pytest.raises(InputError):
        to_report(RxRecord("E", 0, 0.0, "A", math.nan))
    with pytest.raises(InputError):
        to_report(RxRecord("E", 0, 0.0, "A", -1.0))
    with pytest.raises(InputError):
        list(datagrams(_recs(), grouping="nope"))  # type: ignore[arg-type]
    with pytest.raises(InputError):
        UdpAnchors(("127.0.0.1", 9), speed=0)


def test_pacing_follows_emission_times_scaled_by_speed() -> None:
    fake = FakeClock(100.0)
    with UdpAnchors(("127.0.0.1", 9), speed=2.0, clock=fake, sleep=fake.sleep) as tx:
        sent_at: list[float] = []
        tx.send_raw = lambda data: sent_at.append(fake.now)  # type: ignore[method-assign]
        n = tx.send(_recs())
    assert n == 16
    # Blinks at 0, 0.1, 0.2 s of sim time, at speed 2: sent at +0, +0.05, +0.1 s.
    assert sorted(set(sent_at)) == pytest.approx([100.0, 100.05, 100.1])
    fast = FakeClock(100.0)
    with UdpAnchors(("127.0.0.1", 9), speed=math.inf, clock=fast, sleep=fast.sleep) as tx:
        tx.send_raw = lambda data: None  # type: ignore[method-assign]
        tx.send(_recs())
    assert fast.sleeps == []


def test_simulator_records_through_udp_ingest_match_sync_frames() -> None:
    sc = paper_lab()
    sim = simulate(sc, duration_s=3.0, seed=11, channel=ChannelConfig.los())
    recs = records_from_sim(sim.records)
    assert len(recs) == sim.records.heard.size
    asm = AssemblerConfig(
        site="lab",
        anchors=sc.anchor_ids,
        anchor_positions_m=tuple(tuple(p) for p in sc.anchor_positions.tolist()),
        tags=frozenset(sc.tag_ids),
        clock_epoch_unix_ns=time.time_ns() - 60 * 10**9,  # anchor clock zero: a minute ago
    )
    got: list[Message] = []
    server = IngestServer(IngestSettings(asm, udp_port=0, health_interval_s=60.0), got.append)
    host, port = server.bind()
    stop = threading.Event()
    loop = threading.Thread(target=server.run, args=(stop,), daemon=True)
    loop.start()
    try:
        with UdpAnchors((host, port), speed=math.inf) as tx:
            n = tx.send(recs)
        limit = time.monotonic() + CATCH_UP_LIMIT_S
        while server.counters["datagrams_received"] < n or server.assembler.open_blinks():
            assert time.monotonic() < limit, "receiver never caught up"
            time.sleep(0.005)
    finally:
        stop.set()
        loop.join(CATCH_UP_LIMIT_S)
        server.close()
    frames = {(f.tag, f.seq): f for f in got if isinstance(f, TdoaFrame)}
    rows = sync_frames(sim.records, reference="first")
    assert len(frames) == len({(int(t), int(b)) for t, b in zip(rows.tag, rows.blink, strict=True)})
    tags, anchors = sim.records.tag_ids, sim.records.anchor_ids
    for i in range(len(rows)):
        b = int(rows.blink[i])
        f = frames[(tags[int(rows.tag[i])], int(sim.records.seq[b]))]
        assert f.anchor_a == anchors[int(rows.anchor_a[i])]
        k = f.anchor_b.index(anchors[int(rows.anchor_b[i])])
        # Both sides compute c (rx_b - rx_a); ours after rounding to integer picoseconds.
        assert abs(f.tdoa_m[k] - rows.tdoa_m[i]) <= 2 * SPEED_OF_LIGHT_MPS * 1e-12
    assert server.counters["nonphysical_tdoa"] == 0
    assert np.isfinite([d for f in frames.values() for d in f.tdoa_m]).all()
