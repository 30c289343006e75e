"""SeqTracker (one tag's sequence line) and TimeBase, driven by tables of cases; the assembler's
hostile sequences (seq +65,000, seq -70,000 then replays, a real restart) on top of them."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from roadtwin.errors import ConfigError
from roadtwin.uwb_ingest.assembly import SPEED_OF_LIGHT_MPS, AssemblerConfig, BlinkAssembler
from roadtwin.uwb_ingest.sequence import SeqPolicy, SeqTracker, Verdict
from roadtwin.uwb_ingest.timebase import TimeBase
from roadtwin.uwb_wire import AnchorReport

MS = 1_000_000  # ns
S_PS = 10**12  # ps per s
BIG = 1_000_000  # a seq far from the wrap

# One row: (offered report as (seq, anchor, rx_s, delivery, now_ms), verdict, resync, latest).
# Every table starts from a line at seq BIG, rx 100 s (the first report is always accepted).
Row = tuple[tuple[int, str, float, int, float], Verdict, str, int]
START: Row = ((BIG, "A1", 100.0, 0, 0.0), Verdict.ACCEPT, "", BIG)

CASES: dict[str, list[Row]] = {
    "in line ahead moves the line": [
        START,
        ((BIG + 1, "A1", 100.1, 1, 100), Verdict.ACCEPT, "", BIG + 1),
        ((BIG + 256, "A1", 125.0, 2, 200), Verdict.ACCEPT, "", BIG + 256),
    ],
    "reordered behind is accepted, line unmoved": [
        START,
        ((BIG - 10, "A2", 99.0, 1, 1), Verdict.ACCEPT, "", BIG),
    ],
    "stale behind the window": [
        START,
        ((BIG - 257, "A1", 100.0, 1, 1), Verdict.STALE, "", BIG),
        ((BIG - 65_536, "A1", 100.0, 2, 2), Verdict.STALE, "", BIG),
    ],
    "behind in the window but old on the anchor clock is a replay": [
        START,
        ((BIG - 5, "A1", 60.0, 1, 1), Verdict.REPLAY, "", BIG),
    ],
    "one datagram +65,000 is held, the line stays": [
        START,
        ((BIG + 65_000, "A1", 100.1, 1, 1), Verdict.OUTLIER, "", BIG),
        ((BIG + 1, "A1", 100.1, 2, 100), Verdict.ACCEPT, "", BIG + 1),
        ((BIG + 2, "A2", 100.2, 3, 200), Verdict.ACCEPT, "", BIG + 2),
    ],
    "one datagram -70,000 is held, the line stays": [
        START,
        ((BIG - 70_000, "A1", 100.1, 1, 1), Verdict.OUTLIER, "", BIG),
        ((BIG + 1, "A1", 100.1, 2, 100), Verdict.ACCEPT, "", BIG + 1),
    ],
    "one datagram carrying three anchors is not enough": [
        START,
        ((BIG + 65_000, "A1", 100.1, 1, 1), Verdict.OUTLIER, "", BIG),
        ((BIG + 65_000, "A2", 100.1, 1, 1), Verdict.OUTLIER, "", BIG),
        ((BIG + 65_000, "A3", 100.1, 1, 1), Verdict.OUTLIER, "", BIG),
    ],
    "one anchor repeating itself is not enough": [
        START,
        ((BIG + 65_000, "A1", 100.1, 1, 1), Verdict.OUTLIER, "", BIG),
        ((BIG + 65_001, "A1", 100.2, 2, 2), Verdict.OUTLIER, "", BIG),
        ((BIG + 65_002, "A1", 100.3, 3, 3), Verdict.OUTLIER, "", BIG),
        ((BIG + 65_003, "A1", 100.4, 4, 4), Verdict.OUTLIER, "", BIG),
    ],
    "a tag back from a silence: three reports, two anchors, the line jumps": [
        START,
        ((BIG + 36_000, "A1", 3700.0, 1, 1), Verdict.OUTLIER, "", BIG),
        ((BIG + 36_000, "A2", 3700.0, 2, 2), Verdict.OUTLIER, "", BIG),
        ((BIG + 36_000, "A3", 3700.0, 3, 3), Verdict.OUTLIER, "seq_jump", BIG + 36_000),
        ((BIG + 36_001, "A1", 3700.1, 4, 100), Verdict.ACCEPT, "", BIG + 36_001),
    ],
    "a restarted tag: consistent evidence, the line restarts": [
        START,
        ((0, "A1", 101.0, 1, 1), Verdict.OUTLIER, "", BIG),
        ((0, "A2", 101.0, 2, 2), Verdict.OUTLIER, "", BIG),
        ((1, "A1", 101.1, 3, 100), Verdict.OUTLIER, "seq_restart", 1),
        ((2, "A3", 101.2, 4, 200), Verdict.ACCEPT, "", 2),
    ],
    "evidence too spread in time expires": [
        START,
        ((0, "A1", 101.0, 1, 0), Verdict.OUTLIER, "", BIG),
        ((0, "A2", 101.0, 2, 1), Verdict.OUTLIER, "", BIG),
        ((1, "A3", 101.1, 3, 2001), Verdict.OUTLIER, "", BIG),  # the first two expired
    ],
    "replayed old traffic is never evidence": [
        START,
        ((BIG - 70_000, "A1", 10.0, 1, 1), Verdict.REPLAY, "", BIG),
        ((BIG - 70_000, "A2", 10.0, 2, 2), Verdict.REPLAY, "", BIG),
        ((BIG - 70_000, "A3", 10.0, 3, 3), Verdict.REPLAY, "", BIG),
    ],
    "across the wrap is in line": [
        ((2**32 - 2, "A1", 100.0, 0, 0), Verdict.ACCEPT, "", 2**32 - 2),
        ((1, "A1", 100.3, 1, 1), Verdict.ACCEPT, "", 1),
    ],
}


@pytest.mark.parametrize("name", list(CASES))
def test_seq_tracker_table(name: str) -> None:
    tracker = SeqTracker(SeqPolicy())
    for (seq, anchor, rx_s, delivery, now_ms), verdict, resync, latest in CASES[name]:
        report = AnchorReport("E", seq, anchor, round(rx_s * S_PS))
        d = tracker.offer(report, delivery, round(now_ms * MS))
        assert (d.verdict, d.resync, tracker.latest) == (verdict, resync, latest), (name, seq)
        if resync:  # the held evidence comes back, offered report last
            assert d.adopted[-1] == report and len(d.adopted) == 3


def test_seq_policy_is_validated() -> None:
    with pytest.raises(ConfigError):
        SeqPolicy(window=300, restart_gap=200)
    with pytest.raises(ConfigError):
        SeqPolicy(resync_reports=2, resync_anchors=3)
    with pytest.raises(ConfigError):
        SeqPolicy(resync_window_ns=0)


NOW_NS = 1_750_000_000 * 10**9


@pytest.mark.parametrize(
    ("epoch_ns", "rx_s", "verdict"),
    [
        (NOW_NS - 100 * 10**9, 100.0, None),  # now
        (NOW_NS - 100 * 10**9, 104.9, None),  # 4.9 s ahead: within max_ahead_s = 5
        (NOW_NS - 100 * 10**9, 105.1, "rejected_future"),
        (NOW_NS - 100 * 10**9, 700.0, "rejected_future"),  # 10 minutes ahead
        (NOW_NS - 90_000 * 10**9, 3_601.0, None),  # 86 399 s behind: within a day
        (NOW_NS - 90_000 * 10**9, 3_599.0, "rejected_time_base"),
        (0, 100.0, "rejected_time_base"),  # epoch not set: 1970
    ],
)
def test_time_base_table(epoch_ns: int, rx_s: float, verdict: str | None) -> None:
    tb = TimeBase(epoch_ns, max_ahead_s=5.0, max_behind_s=86_400.0, clock_ns=lambda: NOW_NS)
    rx_ps = round(rx_s * S_PS)
    assert tb.unix_ns(rx_ps) == epoch_ns + rx_ps // 1000
    assert tb.check("E", rx_ps) == verdict


def test_time_base_refusal_names_the_setting(caplog: pytest.LogCaptureFixture) -> None:
    tb = TimeBase(0, max_ahead_s=5.0, clock_ns=lambda: NOW_NS)
    with caplog.at_level(logging.WARNING, logger="roadtwin.uwb_ingest.timebase"):
        for _ in range(3):
            tb.check("E", 5 * S_PS)
    (rec,) = caplog.records  # the first refusal, not every one
    assert "clock_epoch_unix_ns" in rec.getMessage() and "1970-01-01" in rec.getMessage()


# -------------------------------------------------------------------- through the assembler

ANCHORS = ("A1", "A2", "A3", "A4")
POS = ((0.0, 0.0, 2.8), (5.0, 0.0, 0.3), (5.0, 3.0, 2.8), (0.0, 3.0, 0.3))
TAG_POS = np.array([1.5, 1.0, 1.2])


def _blink(seq: int, t_s: float) -> list[AnchorReport]:
    d = np.linalg.norm(np.asarray(POS) - TAG_POS, axis=1)
    return [
        AnchorReport("E", seq, a, round((t_s + di / SPEED_OF_LIGHT_MPS) * S_PS))
        for a, di in zip(ANCHORS, d, strict=True)
    ]


def _asm(time_base: TimeBase | None = None) -> BlinkAssembler:
    cfg = AssemblerConfig(
        site="lab", anchors=ANCHORS, anchor_positions_m=POS, tags=frozenset({"E"})
    )
    return BlinkAssembler(cfg, time_base)


def test_assembler_future_blink_moves_nothing() -> None:
    epoch = NOW_NS - 100 * 10**9
    asm = _asm(TimeBase(epoch, max_ahead_s=5.0, clock_ns=lambda: NOW_NS))
    got = asm.push_reports(_blink(10, 99.0), 0)
    # Ten minutes ahead, and with a seq that would move the line if accepted.
    assert asm.push_reports(_blink(11, 700.0), MS) == []
    assert asm.counters["rejected_future"] == 4 and asm.open_blinks() == 0
    got += asm.push_reports(_blink(11, 99.1), 2 * MS)  # the real seq 11 is a new blink
    assert [f.seq for f in got] == [10, 11]
    assert max(f.t_ns for f in got) <= NOW_NS


def test_assembler_jump_then_replays_never_duplicate_frames() -> None:
    asm = _asm()
    frames = []
    stream = [r for k in range(20) for r in _blink(BIG + k, 100 + 0.1 * k)]
    for i, k in enumerate(range(10)):
        frames += asm.push_reports(_blink(BIG + k, 100 + 0.1 * k), i * 100 * MS)
    # One forged datagram each way (current rx, CRC-valid, one anchor).
    frames += asm.push_reports([AnchorReport("E", BIG + 9 + 65_000, "A1", 101 * S_PS)], 1000 * MS)
    frames += asm.push_reports([AnchorReport("E", BIG + 9 - 70_000, "A2", 101 * S_PS)], 1001 * MS)
    for i, k in enumerate(range(10, 20)):
        frames += asm.push_reports(_blink(BIG + k, 100 + 0.1 * k), (1100 + i * 100) * MS)
    # Every datagram seen so far, replayed.
    frames += asm.push_reports(stream, 3000 * MS)
    frames += asm.poll(10**12)
    assert [f.seq for f in frames] == [BIG + k for k in range(20)]
    c = asm.counters
    assert c["seq_outlier"] == 2 and c["stale_seq"] == 0
    assert c["seq_jump"] == 0 and c["seq_restart"] == 0
    assert c["late_report"] == len(stream)


def test_assembler_real_restart_recovers_and_old_replays_stay_out() -> None:
    asm = _asm()
    frames = []
    old = [_blink(BIG + k, 100 + 0.1 * k) for k in range(5)]
    for i, reps in enumerate(old):
        frames += asm.push_reports(reps, i * 100 * MS)
    # The tag restarts its counter at 0, a second later on the anchor clock.
    for k in range(3):
        frames += asm.push_reports(_blink(k, 101.5 + 0.1 * k), (600 + 100 * k) * MS)
    # Then its old blinks are replayed (now > restart gap ahead of the new line, old rx).
    frames += asm.push_reports([r for reps in old for r in reps], 1000 * MS)
    frames += asm.poll(10**12)
    assert [f.seq for f in frames] == [BIG + k for k in range(5)] + [0, 1, 2]
    c = asm.counters
    assert c["seq_restart"] == 1 and c["seq_outlier"] == 3  # the evidence, then assembled
    assert c["late_report"] == 20  # the closed record survived the restart
