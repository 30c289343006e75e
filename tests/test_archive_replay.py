"""replay(): order, pace (fake clock), speed factor, fidelity, from real .mcap files."""

from __future__ import annotations

import math

import pytest

from helpers import FakeClock
from roadtwin import messages as m
from roadtwin.archive.replay import replay
from roadtwin.errors import InputError
from test_archive import T0_NS, stream, write_all

MS = 1_000_000


def recorder(clock: FakeClock):
    out: list[tuple[float, str, m.Message]] = []

    def publish(key: str, msg: m.Message) -> None:
        out.append((clock(), key, msg))

    return out, publish


def test_replay_output_is_identical_to_input_and_skips_foxglove(tmp_path):
    items = stream(120)
    write_all(tmp_path, items, rotate_bytes=10_000, chunk_size=2_000)  # several files
    clock = FakeClock(1000.0)
    out, publish = recorder(clock)
    stats = replay(tmp_path, publish, speed=None, clock=clock, sleep=clock.sleep)
    assert [(k, msg) for _, k, msg in out] == [(k, msg) for k, msg, _ in items]
    assert all(k.startswith("roadtwin/lab/") for _, k, _ in out)  # no /tf, /scene
    assert stats.published == len(items) and stats.undecodable == 0
    assert clock.sleeps == []  # as fast as possible: never waits
    assert stats.achieved_speed == math.inf
    assert len(stats.report.files) > 1 and not stats.report.damaged


@pytest.mark.parametrize("speed", [1.0, 2.0, 10.0])
def test_replay_keeps_recorded_pace_times_speed(tmp_path, speed):
    offsets_ms = [0, 500, 1500, 1500, 3000, 4200]
    items = [
        (k, msg, T0_NS + off * MS) for off, (k, msg, _) in zip(offsets_ms, stream(6), strict=True)
    ]
    write_all(tmp_path, items)
    clock = FakeClock(1000.0)
    out, publish = recorder(clock)
    stats = replay(tmp_path, publish, speed=speed, clock=clock, sleep=clock.sleep)
    published_at = [t - 1000.0 for t, _, _ in out]
    assert published_at == pytest.approx([off / 1000 / speed for off in offsets_ms], abs=1e-9)
    assert sum(clock.sleeps) == pytest.approx(4.2 / speed, abs=1e-9)
    assert len(clock.sleeps) == 4  # no sleep for the first message nor for a tie
    assert stats.recorded_s == pytest.approx(4.2)
    assert stats.wall_s == pytest.approx(4.2 / speed)
    assert stats.achieved_speed == pytest.approx(speed)


def test_replay_does_not_sleep_when_publishing_is_late(tmp_path):
    items = [(k, msg, T0_NS + i * 100 * MS) for i, (k, msg, _) in enumerate(stream(5))]
    write_all(tmp_path, items)
    clock = FakeClock(1000.0)

    def slow_publish(key: str, msg: m.Message) -> None:
        clock.now += 0.25  # publishing takes longer than the recorded gap of 0.1 s

    stats = replay(tmp_path, slow_publish, speed=1.0, clock=clock, sleep=clock.sleep)
    assert clock.sleeps == []
    assert stats.wall_s == pytest.approx(5 * 0.25)
    assert stats.achieved_speed == pytest.approx(0.4 / 1.25)  # slower than real time, reported


def test_replay_counts_undecodable_payloads(tmp_path):
    items = stream(7)
    write_all(tmp_path, items)
    # Forge a file whose roadtwin channel carries an invalid TagFix payload.
    from mcap.writer import Writer

    from roadtwin.archive.writer import message_schema_bytes

    bad = tmp_path / "forged.mcap"
    with open(bad, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("roadtwin.TagFix", "jsonschema", message_schema_bytes(m.TagFix))
        cid = w.register_channel("roadtwin/lab/tag/E/fix", "json", sid)
        w.add_message(cid, log_time=T0_NS + 10**9, data=b'{"site": "lab"}', publish_time=T0_NS)
        w.finish()
    clock = FakeClock(1000.0)
    out, publish = recorder(clock)
    stats = replay(tmp_path, publish, speed=None, clock=clock, sleep=clock.sleep)
    assert stats.undecodable == 1 and stats.published == len(items) == len(out)


@pytest.mark.parametrize("speed", [0.0, -1.0, math.inf, math.nan])
def test_replay_rejects_bad_speed(tmp_path, speed):
    write_all(tmp_path, stream(3))
    with pytest.raises(InputError, match="speed"):
        replay(tmp_path, lambda k, msg: None, speed=speed)
