"""Blink assembly: exact frames and counters from shuffled, duplicated, late and bad reports."""

from __future__ import annotations

import random

import numpy as np
import pytest

from roadtwin.errors import ConfigError
from roadtwin.uwb_ingest.assembly import (
    SPEED_OF_LIGHT_MPS,
    AssemblerConfig,
    BlinkAssembler,
    physical_inliers,
    seq_ahead,
)
from roadtwin.uwb_wire import AnchorReport, encode

ANCHORS = ("A1", "A2", "A3", "A4")
POS = ((0.0, 0.0, 2.8), (5.0, 0.0, 0.2), (5.0, 3.0, 2.8), (0.0, 3.0, 0.2))
MS = 1_000_000  # ns per ms
#: One picosecond of rounding per receive time is c * 1 ps = 0.3 mm per TDOA at most (x2).
TDOA_TOL_M = 2 * SPEED_OF_LIGHT_MPS * 1e-12


def _cfg(**kw: object) -> AssemblerConfig:
    base: dict[str, object] = {
        "site": "lab",
        "anchors": ANCHORS,
        "anchor_positions_m": POS,
        "tags": frozenset({"E", "F"}),
        "blink_timeout_ms": 50.0,
        "clock_epoch_unix_ns": 1_700_000_000_000_000_000,
    }
    return AssemblerConfig(**(base | kw))  # type: ignore[arg-type]


def _reports(
    tag: str, seq: int, pos: tuple[float, float, float], t_emit_ps: int, anchors=ANCHORS
) -> list[AnchorReport]:
    """What each anchor would report for a tag at ``pos`` blinking at ``t_emit_ps``."""
    out = []
    for a in anchors:
        d = float(np.linalg.norm(np.subtract(pos, POS[ANCHORS.index(a)])))
        out.append(AnchorReport(tag, seq, a, t_emit_ps + round(d / SPEED_OF_LIGHT_MPS * 1e12)))
    return out


def _true_tdoa(pos: tuple[float, float, float], ref: str, other: str) -> float:
    p = np.asarray(pos)
    return float(
        np.linalg.norm(p - POS[ANCHORS.index(other)]) - np.linalg.norm(p - POS[ANCHORS.index(ref)])
    )


def test_complete_blink_gives_exact_frame() -> None:
    asm = BlinkAssembler(_cfg())
    pos = (1.2, 0.7, 1.1)
    reps = _reports("E", 5, pos, 10**12)
    frames = asm.push_reports(reps[:3], 0)
    assert frames == []
    (f,) = asm.push_reports(reps[3:], MS)
    assert (f.site, f.tag, f.seq, f.anchor_a, f.anchor_b) == (
        "lab",
        "E",
        5,
        "A1",
        ["A2", "A3", "A4"],
    )
    assert f.rx_count == 4 and f.source == "uwb-ingest"
    assert f.t_ns == 1_700_000_000_000_000_000 + reps[0].rx_ps // 1000
    for b, d in zip(f.anchor_b, f.tdoa_m, strict=True):
        assert abs(d - _true_tdoa(pos, "A1", b)) <= TDOA_TOL_M
    assert asm.counters["frames_emitted"] == 1 and asm.counters["blinks_complete"] == 1
    assert asm.open_blinks() == 0


def test_shuffled_duplicated_late_reports_give_exact_frames_and_counters() -> None:
    rng = random.Random(7)
    pos = {"E": (1.0, 1.0, 1.0), "F": (3.5, 2.0, 0.8)}
    stream: list[AnchorReport] = []
    for seq in range(20):
        for tag in ("E", "F"):
            stream += _reports(tag, seq, pos[tag], seq * 10**11)
    dups = rng.sample(stream, 15)
    shuffled = stream + dups
    rng.shuffle(shuffled)
    asm = BlinkAssembler(_cfg(max_open_blinks_per_tag=64))
    frames = asm.push_reports(shuffled, 0)
    # A duplicate that arrives after its blink completed is "late", before it is "duplicate".
    assert asm.counters["duplicate_report"] + asm.counters["late_report"] == 15
    assert sorted((f.tag, f.seq) for f in frames) == sorted(
        (t, s) for s in range(20) for t in ("E", "F")
    )
    for f in frames:
        assert f.anchor_a == "A1" and f.anchor_b == ["A2", "A3", "A4"]
        for b, d in zip(f.anchor_b, f.tdoa_m, strict=True):
            assert abs(d - _true_tdoa(pos[f.tag], "A1", b)) <= TDOA_TOL_M
    late = asm.push_reports(_reports("E", 3, pos["E"], 0)[:1], MS)
    assert late == [] and asm.counters["reports_ok"] == 160
    assert asm.counters["frames_emitted"] == 40


def test_timeout_emits_partial_blink_with_first_heard_reference() -> None:
    asm = BlinkAssembler(_cfg())
    pos = (2.0, 1.0, 1.5)
    reps = _reports("E", 1, pos, 10**12, anchors=("A2", "A4", "A3"))
    assert asm.push_reports(reps, 0) == []
    assert asm.next_deadline_ns() == 50 * MS
    assert asm.poll(50 * MS - 1) == []
    (f,) = asm.poll(50 * MS)
    assert f.anchor_a == "A2" and f.anchor_b == ["A3", "A4"] and f.rx_count == 3
    assert asm.counters["blinks_timed_out"] == 1
    # A report for the emitted blink is late.
    assert asm.push_reports(_reports("E", 1, pos, 10**12, anchors=("A1",)), 60 * MS) == []
    assert asm.counters["late_report"] == 1


def test_two_anchor_blink_is_emitted_one_anchor_is_counted() -> None:
    asm = BlinkAssembler(_cfg())
    asm.push_reports(_reports("E", 1, (1, 1, 1), 0, anchors=("A3", "A4")), 0)
    asm.push_reports(_reports("E", 2, (1, 1, 1), 0, anchors=("A2",)), 0)
    frames = asm.poll(100 * MS)
    assert [(f.seq, f.anchor_a, f.anchor_b) for f in frames] == [(1, "A3", ["A4"])]
    assert asm.counters["too_few_anchors"] == 1


def test_nlos_hinted_anchor_is_not_the_reference() -> None:
    asm = BlinkAssembler(_cfg())
    reps = _reports("E", 1, (1, 1, 1), 0)
    reps[0] = AnchorReport("E", 1, "A1", reps[0].rx_ps, nlos_hint=True)
    (f,) = asm.push_reports(reps, 0)
    assert f.anchor_a == "A2" and f.anchor_b == ["A1", "A3", "A4"]
    # Every anchor flagged: the configured-order first one is used.
    asm2 = BlinkAssembler(_cfg())
    hinted = [AnchorReport(r.tag, r.seq, r.anchor, r.rx_ps, nlos_hint=True) for r in reps]
    (f2,) = asm2.push_reports(hinted, 0)
    assert f2.anchor_a == "A1"


def test_unknown_tag_and_anchor_are_counted() -> None:
    asm = BlinkAssembler(_cfg())
    asm.push_reports([AnchorReport("Z", 1, "A1", 0), AnchorReport("E", 1, "A9", 0)], 0)
    assert asm.counters["unknown_tag"] == 1 and asm.counters["unknown_anchor"] == 1
    assert asm.open_blinks() == 0


def test_nonphysical_report_is_removed_and_counted() -> None:
    asm = BlinkAssembler(_cfg())
    pos = (1.0, 2.0, 1.0)
    reps = _reports("E", 1, pos, 10**12)
    # A3's timestamp is 100 ns late: 30 m, more than any anchor separation (<= 6.4 m).
    reps[2] = AnchorReport("E", 1, "A3", reps[2].rx_ps + 100_000)
    (f,) = asm.push_reports(reps, 0)
    assert f.anchor_a == "A1" and f.anchor_b == ["A2", "A4"] and f.rx_count == 4
    assert asm.counters["nonphysical_tdoa"] == 1
    for b, d in zip(f.anchor_b, f.tdoa_m, strict=True):
        assert abs(d - _true_tdoa(pos, "A1", b)) <= TDOA_TOL_M


def test_physical_gate_on_two_anchors_drops_both() -> None:
    sep = np.array([[0.0, 5.0], [5.0, 0.0]])
    ok = physical_inliers([0, round(5.4 / SPEED_OF_LIGHT_MPS * 1e12)], sep, 0.5)
    assert ok.tolist() == [True, True]
    bad = physical_inliers([0, round(5.6 / SPEED_OF_LIGHT_MPS * 1e12)], sep, 0.5)
    assert bad.sum() == 1  # one removed; the blink then has too few anchors


def test_seq_ahead_wraps() -> None:
    assert seq_ahead(0, 2**32 - 1) == 1
    assert seq_ahead(2**32 - 1, 0) == -1
    assert seq_ahead(5, 5) == 0
    assert seq_ahead(2**31 - 1, 0) == 2**31 - 1
    assert seq_ahead(2**31, 0) == -(2**31)


def test_sequence_wraparound_assembles_across_zero() -> None:
    asm = BlinkAssembler(_cfg())
    frames = []
    for i, seq in enumerate([2**32 - 2, 2**32 - 1, 0, 1]):
        frames += asm.push_reports(_reports("E", seq, (1, 1, 1), i * 10**11), i * 100 * MS)
    assert [f.seq for f in frames] == [2**32 - 2, 2**32 - 1, 0, 1]
    assert asm.counters["stale_seq"] == 0
    # 2**32 - 300 is 301 behind seq 1 across the wrap: stale (window 256).
    asm.push_reports(_reports("E", 2**32 - 300, (1, 1, 1), 0), 500 * MS)
    assert asm.counters["stale_seq"] == 4


def test_stale_reordered_and_restarted_sequences() -> None:
    asm = BlinkAssembler(_cfg())
    asm.push_reports(_reports("E", 1000, (1, 1, 1), 0), 0)
    # 10 behind: a reordered blink, assembled.
    (f,) = asm.push_reports(_reports("E", 990, (1, 1, 1), 0), MS)
    assert f.seq == 990
    # 500 behind: stale, every report counted.
    assert asm.push_reports(_reports("E", 500, (1, 1, 1), 0), 2 * MS) == []
    assert asm.counters["stale_seq"] == 4
    # Far behind (> restart gap, here across the wrap): the tag restarted its counter.
    (g,) = asm.push_reports(_reports("E", 1000 + 2**31 + 5, (1, 1, 1), 0), 3 * MS)
    assert asm.counters["seq_restart"] == 1 and g.seq == 1000 + 2**31 + 5
    (h,) = asm.push_reports(_reports("E", 1000 + 2**31 + 6, (1, 1, 1), 0), 4 * MS)
    assert h.seq == 1000 + 2**31 + 6


def test_open_blinks_are_bounded_oldest_evicted() -> None:
    asm = BlinkAssembler(_cfg(max_open_blinks_per_tag=3))
    for seq in range(5):
        asm.push_reports(_reports("E", seq, (1, 1, 1), 0, anchors=("A1", "A2")), seq)
    assert asm.open_blinks() == 3 and asm.counters["evicted_blink"] == 2
    # The evicted blink's stragglers are late, not a new blink.
    asm.push_reports(_reports("E", 0, (1, 1, 1), 0, anchors=("A3",)), 10)
    assert asm.counters["late_report"] == 1 and asm.open_blinks() == 3
    frames = asm.flush()
    assert [f.seq for f in frames] == [2, 3, 4] and asm.counters["blinks_flushed"] == 3


def test_datagrams_and_malformed_counts() -> None:
    asm = BlinkAssembler(_cfg())
    reps = _reports("E", 9, (1, 1, 1), 0)
    assert asm.push_datagram(b"garbage", 0) == []
    assert asm.push_datagram(encode(reps[:2])[:-1] + b"\x00", 0) == []
    (f,) = asm.push_datagram(encode(reps), 0)
    assert f.seq == 9
    assert asm.counters["datagram_truncated"] == 1 and asm.counters["datagram_bad_crc"] == 1
    assert asm.counters["datagrams_ok"] == 1


def test_config_is_validated() -> None:
    with pytest.raises(ConfigError):
        _cfg(anchors=("A1",), anchor_positions_m=((0, 0, 0),))
    with pytest.raises(ConfigError):
        _cfg(anchor_positions_m=POS[:3])
    with pytest.raises(ConfigError):
        _cfg(tags=frozenset())
    with pytest.raises(ConfigError):
        _cfg(seq_window=10**6)


def test_timeouts_across_tags_close_in_arrival_order() -> None:
    asm = BlinkAssembler(_cfg())
    asm.push_reports(_reports("F", 4, (1, 1, 1), 0, anchors=("A1", "A2")), 0)
    asm.push_reports(_reports("E", 9, (1, 1, 1), 0, anchors=("A3", "A4")), 10 * MS)
    asm.push_reports(_reports("F", 5, (1, 1, 1), 0, anchors=("A2", "A3")), 20 * MS)
    assert asm.next_deadline_ns() == 50 * MS
    assert [(f.tag, f.seq) for f in asm.poll(60 * MS)] == [("F", 4), ("E", 9)]
    assert asm.next_deadline_ns() == 70 * MS and asm.open_blinks() == 1
    # Completing the remaining blink removes its deadline.
    (f,) = asm.push_reports(_reports("F", 5, (1, 1, 1), 0, anchors=("A1", "A4")), 61 * MS)
    assert (f.tag, f.seq, f.anchor_a) == ("F", 5, "A1")
    assert asm.next_deadline_ns() is None and asm.poll(10**12) == []


def test_configured_reference_anchor_and_skew_cap() -> None:
    asm = BlinkAssembler(_cfg(reference_anchor="A3"))
    pos = (1.0, 2.0, 1.0)
    (f,) = asm.push_reports(_reports("E", 1, pos, 0), 0)
    assert f.anchor_a == "A3" and f.anchor_b == ["A1", "A2", "A4"]
    for b, d in zip(f.anchor_b, f.tdoa_m, strict=True):
        assert abs(d - _true_tdoa(pos, "A3", b)) <= TDOA_TOL_M
    # Not heard by A3: back to the default rule.
    assert asm.push_reports(_reports("E", 2, pos, 0, anchors=("A1", "A2", "A4")), 0) == []
    (g,) = asm.poll(10**12)
    assert g.anchor_a == "A1" and g.anchor_b == ["A2", "A4"]
    with pytest.raises(ConfigError):
        _cfg(reference_anchor="nope")
    # A 2 ns skew cap (0.6 m) rejects a 1 m range difference the 6.4 m anchor spread allows.
    capped = BlinkAssembler(_cfg(max_skew_ns=2))
    r0 = AnchorReport("E", 1, "A1", 10**9)
    r1 = AnchorReport("E", 1, "A3", 10**9 + round(1.0 / SPEED_OF_LIGHT_MPS * 1e12))
    capped.push_reports([r0, r1], 0)
    assert capped.poll(10**9) == [] and capped.counters["nonphysical_tdoa"] == 1
    loose = BlinkAssembler(_cfg())
    loose.push_reports([r0, r1], 0)
    assert len(loose.poll(10**9)) == 1


def test_a_blink_closes_when_the_anchors_that_hear_its_tag_reported() -> None:
    """Far anchors never hear a tag: after hearing_memory blinks (each closed by its timeout)
    the tag's blinks close as soon as the anchors that heard the last ones reported; an anchor
    that starts hearing it is a straggler once, then waited for too."""
    asm = BlinkAssembler(_cfg(hearing_memory=3))
    near = ANCHORS[:3]
    now, ms = 0, 1_000_000
    for seq in range(3):  # learning: every anchor is waited for, each blink times out
        assert asm.push_reports(_reports("E", seq, (1.0, 1.0, 1.0), seq * 10**11, near), now) == []
        now += 60 * ms
        assert len(asm.poll(now)) == 1
    assert asm.counters["blinks_timed_out"] == 3 and asm.counters["blinks_complete"] == 0
    (frame,) = asm.push_reports(_reports("E", 3, (1.0, 1.0, 1.0), 3 * 10**11, near), now)
    assert frame.rx_count == 3 and asm.counters["blinks_complete"] == 1  # no timeout waited
    # A4 starts hearing E: its report comes after the blink closed (late), then it is expected
    late = _reports("E", 4, (1.0, 1.0, 1.0), 4 * 10**11)
    assert len(asm.push_reports(late[:3], now)) == 1
    assert asm.push_reports(late[3:], now) == [] and asm.counters["late_report"] == 1
    nxt = _reports("E", 5, (1.0, 1.0, 1.0), 5 * 10**11)
    assert asm.push_reports(nxt[:3], now) == []  # waits for A4 now
    (frame,) = asm.push_reports(nxt[3:], now)
    assert frame.rx_count == 4 and asm.counters["blinks_complete"] == 3
