"""uwb-ingest under hostile input, on real UDP sockets and a real zenoh router (issue 10).

Future blink, seq +65,000, seq -70,000 then replays, a real tag restart, EAGAIN, an unset time
base and a crashing worker: what is refused is counted under its reason, and every real blink
still reaches the bus exactly once.
"""

from __future__ import annotations

import dataclasses
import logging
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import pytest

from netutil import wait_until
from roadtwin.bus import Bus, BusConfig, BusPublisher
from roadtwin.config import parse_site
from roadtwin.messages import Health, Message, TdoaFrame
from roadtwin.services import EXIT_WORKER_FAILED
from roadtwin.uwb_ingest.assembly import SPEED_OF_LIGHT_MPS, AssemblerConfig
from roadtwin.uwb_ingest.service import IngestServer, IngestSettings, main
from roadtwin.uwb_wire import MAX_DATAGRAM_BYTES, AnchorReport, encode

pytestmark = pytest.mark.integration

ANCHORS = ("A1", "A2", "A3", "A4")
POS = ((0.0, 0.0, 2.8), (5.0, 0.0, 0.3), (5.0, 3.0, 2.8), (0.0, 3.0, 0.3))
TAG_POS = np.array([1.5, 1.0, 1.2])
S_PS = 10**12
NS_PER_S = 10**9
#: The anchors' clock read 0 this long before the test starts; blinks at ANCHOR_NOW_S are "now".
ANCHOR_NOW_S = 60.0
BLINK_S = 0.1  # blink period on the anchor clock


def _blink(seq: int, t_s: float) -> list[bytes]:
    """One datagram per anchor (what real anchors send) for tag E at anchor time t_s."""
    d = np.linalg.norm(np.asarray(POS) - TAG_POS, axis=1)
    return [
        encode([AnchorReport("E", seq, a, round((t_s + di / SPEED_OF_LIGHT_MPS) * S_PS))])
        for a, di in zip(ANCHORS, d, strict=True)
    ]


def _settings(
    epoch_ns: int, health_interval_s: float = 0.2, hearing_memory: int = 0
) -> IngestSettings:
    # hearing_memory 0: a partial blink waits for its timeout (what these tests are about);
    # the learnt completion has its own tests (test_uwb_ingest_assembly.py)
    asm = AssemblerConfig(
        site="lab",
        anchors=ANCHORS,
        anchor_positions_m=POS,
        tags=frozenset({"E"}),
        blink_timeout_ms=30.0,
        clock_epoch_unix_ns=epoch_ns,
        hearing_memory=hearing_memory,
    )
    return IngestSettings(asm, udp_port=0, health_interval_s=health_interval_s)


@dataclass
class Sink:
    """What a second zenoh session saw on roadtwin/lab/**."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    msgs: list[Message] = field(default_factory=list)

    def __call__(self, key: str, msg: Message) -> None:
        with self.lock:
            self.msgs.append(msg)

    def frames(self) -> list[TdoaFrame]:
        with self.lock:
            return [m for m in self.msgs if isinstance(m, TdoaFrame)]

    def health(self) -> list[Health]:
        with self.lock:
            return [m for m in self.msgs if isinstance(m, Health)]


@dataclass
class Rig:
    server: IngestServer
    addr: tuple[str, int]
    sink: Sink
    epoch_ns: int
    tx: socket.socket
    sent: int = 0

    def send(self, datagrams: list[bytes]) -> None:
        """Send and wait until ingest has read them all (so no datagram can be dropped)."""
        for d in datagrams:
            self.tx.sendto(d, self.addr)
        self.sent += len(datagrams)
        assert wait_until(lambda: self.server.counters["datagrams_received"] >= self.sent)

    def real(self, seqs: range, t0_s: float = ANCHOR_NOW_S) -> list[bytes]:
        out: list[bytes] = []
        for k, seq in enumerate(seqs):
            out += _blink(seq, t0_s + k * BLINK_S)
        return out

    def last_health(self, pred: Callable[[Health], bool]) -> Health:
        assert wait_until(lambda: any(pred(h) for h in self.sink.health())), "no such Health"
        return [h for h in self.sink.health() if pred(h)][-1]


@contextmanager
def _rig(router_endpoint: str, epoch_ns: int | None = None) -> Iterator[Rig]:
    epoch = epoch_ns if epoch_ns is not None else time.time_ns() - int(ANCHOR_NOW_S * NS_PER_S)
    client = BusConfig(mode="client", connect=(router_endpoint,))
    sink = Sink()
    with Bus(client) as watch, Bus(client) as bus:
        watch.subscribe("roadtwin/lab/**", sink)
        server = IngestServer(_settings(epoch), BusPublisher(bus))
        addr = server.bind()
        stop = threading.Event()
        loop = threading.Thread(target=server.run, args=(stop,), daemon=True)
        loop.start()
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            assert wait_until(lambda: bool(sink.health())), "no heartbeat on the bus"
            yield Rig(server, addr, sink, epoch, tx)
        finally:
            tx.close()
            stop.set()
            loop.join(10.0)
            server.close()
        assert not loop.is_alive()


def _seqs(frames: list[TdoaFrame]) -> list[int]:
    return [f.seq for f in frames]


def test_future_blink_is_refused_counted_and_moves_nothing(router_endpoint: str) -> None:
    with _rig(router_endpoint) as rig:
        rig.send(rig.real(range(100, 105)))
        # Seq 105 dated ten minutes ahead: refused before it could become the tag's latest.
        rig.send(_blink(105, ANCHOR_NOW_S + 600.0))
        rig.send(rig.real(range(105, 110), ANCHOR_NOW_S + 0.5))
        assert wait_until(lambda: len(rig.sink.frames()) >= 10)
        h = rig.last_health(lambda h: h.counters.get("frames_emitted") == 10)
        limit_ns = time.time_ns() + 5 * NS_PER_S
    frames = rig.sink.frames()
    assert _seqs(frames) == list(range(100, 110))
    assert all(f.t_ns <= limit_ns for f in frames)
    assert h.counters["rejected_future"] == 4 and h.counters["late_report"] == 0


def test_seq_plus_65000_does_not_silence_the_tag(router_endpoint: str) -> None:
    with _rig(router_endpoint) as rig:
        rig.send(rig.real(range(10)))
        forged = AnchorReport("E", 9 + 65_000, "A1", round((ANCHOR_NOW_S + 1) * S_PS))
        rig.send([encode([forged])])
        rig.send(rig.real(range(10, 20), ANCHOR_NOW_S + 1.0))
        assert wait_until(lambda: len(rig.sink.frames()) >= 20)
        h = rig.last_health(lambda h: h.counters.get("frames_emitted") == 20)
    assert _seqs(rig.sink.frames()) == list(range(20))
    assert h.counters["seq_outlier"] == 1 and h.counters["stale_seq"] == 0
    assert h.counters["seq_jump"] == 0


def test_seq_minus_70000_then_replays_give_no_duplicate_frames(router_endpoint: str) -> None:
    with _rig(router_endpoint) as rig:
        seen = rig.real(range(10))
        rig.send(seen)
        forged = AnchorReport("E", 9 - 70_000 + 2**32, "A2", round((ANCHOR_NOW_S + 1) * S_PS))
        rig.send([encode([forged])])
        rig.send(seen)  # every datagram already seen, replayed
        rig.send(rig.real(range(10, 13), ANCHOR_NOW_S + 1.0))
        assert wait_until(lambda: len(rig.sink.frames()) >= 13)
        h = rig.last_health(lambda h: h.counters.get("late_report") == len(seen))
        assert h.counters["frames_emitted"] == 13
    assert _seqs(rig.sink.frames()) == list(range(13))  # no frame twice
    assert h.counters["seq_outlier"] == 1 and h.counters["seq_restart"] == 0


def test_a_real_tag_restart_recovers_after_consistent_evidence(router_endpoint: str) -> None:
    with _rig(router_endpoint) as rig:
        rig.send(rig.real(range(500_000, 500_005)))
        # The tag reboots: its counter restarts at 0, a second later on the anchor clock.
        rig.send(rig.real(range(5), ANCHOR_NOW_S + 1.5))
        assert wait_until(lambda: len(rig.sink.frames()) >= 10)
        h = rig.last_health(lambda h: h.counters.get("frames_emitted") == 10)
    assert _seqs(rig.sink.frames()) == [*range(500_000, 500_005), *range(5)]
    assert h.counters["seq_restart"] == 1 and h.counters["seq_outlier"] == 3


def test_unset_time_base_is_refused_counted_and_degraded(
    router_endpoint: str, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING), _rig(router_endpoint, epoch_ns=0) as rig:
        rig.send(rig.real(range(3)))
        h = rig.last_health(lambda h: h.counters.get("rejected_time_base") == 12)
        assert h.status == "degraded"
    assert rig.sink.frames() == []
    assert h.counters["reports_ok"] == 0
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "1970-01-01" in text and "[ingest] clock_epoch_unix_ns" in text


def test_eagain_from_the_socket_is_no_socket_error(caplog: pytest.LogCaptureFixture) -> None:
    server = IngestServer(_settings(time.time_ns()), lambda m: None)
    server.bind()
    buf = bytearray(MAX_DATAGRAM_BYTES + 1)
    try:
        with caplog.at_level(logging.WARNING, logger="roadtwin.uwb_ingest.service"):
            # Timeout 0 makes the socket non-blocking: with nothing queued the kernel says EAGAIN.
            assert [server.receive_once(0.0, buf) for _ in range(50)] == [-1] * 50
    finally:
        server.close()
    assert server.counters["socket_errors"] == 0 and caplog.records == []


def test_loop_with_blinks_always_due_counts_no_socket_error(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A monotonic clock that jumps 10 ms per read: every wait is due at once (EAGAIN before)."""
    ticks = iter(range(0, 10**15, 10 * 10**6))
    lock = threading.Lock()

    def clock() -> int:
        with lock:
            return next(ticks)

    got: list[Message] = []
    epoch = time.time_ns() - int(ANCHOR_NOW_S * NS_PER_S)
    server = IngestServer(_settings(epoch), got.append, clock=clock)
    addr = server.bind()
    stop = threading.Event()
    loop = threading.Thread(target=server.run, args=(stop,), daemon=True)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with caplog.at_level(logging.WARNING, logger="roadtwin.uwb_ingest.service"):
        loop.start()
        try:
            for k in range(20):  # partial blinks (3 of 4 anchors): each waits for its timeout
                for d in _blink(k, ANCHOR_NOW_S + k * BLINK_S)[:3]:
                    tx.sendto(d, addr)
                time.sleep(0.01)

            # Every datagram is read and every blink closed by its timeout. How many reports a blink
            # got before the jumping clock closed it depends on scheduling: a report after the close
            # is late_report, a blink left with too few anchors is too_few_anchors, never lost.
            def all_closed() -> bool:
                c = server.counters
                return c["datagrams_received"] == 60 and c["blinks_timed_out"] == 20

            assert wait_until(all_closed), server.counters
        finally:
            tx.close()
            stop.set()
            loop.join(10.0)
            server.close()
    c = server.counters
    assert c["frames_emitted"] + c["too_few_anchors"] == 20
    assert c["reports_ok"] + c["late_report"] == 60
    assert c["socket_errors"] == 0 and caplog.records == []


def test_worker_crash_is_logged_counted_recovered_and_degraded(
    caplog: pytest.LogCaptureFixture,
) -> None:
    got: list[Message] = []
    crashed = threading.Event()

    def publish(msg: Message) -> None:
        if isinstance(msg, TdoaFrame) and not crashed.is_set():
            crashed.set()
            raise RuntimeError("publisher bug")  # not a RoadtwinError: the loop dies
        got.append(msg)

    epoch = time.time_ns() - int(ANCHOR_NOW_S * NS_PER_S)
    server = IngestServer(_settings(epoch), publish)
    addr = server.bind()
    stop = threading.Event()
    loop = threading.Thread(target=server.run, args=(stop,), daemon=True)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with caplog.at_level(logging.ERROR, logger="roadtwin.services"):
        loop.start()
        try:
            for d in _blink(0, ANCHOR_NOW_S):
                tx.sendto(d, addr)
            assert wait_until(lambda: server.counters["worker_crashes"] == 1)
            for k in range(1, 4):
                for d in _blink(k, ANCHOR_NOW_S + k * BLINK_S):
                    tx.sendto(d, addr)
            assert wait_until(lambda: sum(isinstance(m, TdoaFrame) for m in list(got)) == 3)
            assert wait_until(
                lambda: any(isinstance(m, Health) and m.status == "degraded" for m in list(got))
            )
        finally:
            tx.close()
            stop.set()
            loop.join(10.0)
            server.close()
    assert [m.seq for m in got if isinstance(m, TdoaFrame)] == [1, 2, 3]
    health = [m for m in got if isinstance(m, Health)]
    assert health[-1].status == "stopping" and health[-1].counters["worker_crashes"] == 1
    (rec,) = [r for r in caplog.records if "worker crashed" in r.getMessage()]
    assert rec.exc_info is not None  # the traceback is logged


def test_worker_that_keeps_crashing_fails_the_service() -> None:
    got: list[Message] = []

    def publish(msg: Message) -> None:
        if isinstance(msg, TdoaFrame):
            raise RuntimeError("publisher bug")
        got.append(msg)

    epoch = time.time_ns() - int(ANCHOR_NOW_S * NS_PER_S)
    site = parse_site(
        {
            "site": {"name": "lab"},
            "anchors": [
                {"id": a, "position_m": list(p)} for a, p in zip(ANCHORS, POS, strict=True)
            ],
            "machines": [
                {"id": "rh1", "tags": {"E": [0.5, 0, 0], "F": [0, 0.5, 0], "G": [0, 0, 0.5]}}
            ],
            "ingest": {"udp_port": 1, "health_interval_s": 0.2, "clock_epoch_unix_ns": epoch},
            "bus": {"connect": ["tcp/127.0.0.1:7447"]},  # unused: publish is given
        }
    )
    site = dataclasses.replace(site, ingest=dataclasses.replace(site.ingest, udp_port=0))
    bound: list[tuple[str, int]] = []
    result: list[int] = []
    stop = threading.Event()
    svc = threading.Thread(
        target=lambda: result.append(main(site, publish=publish, stop=stop, bound=bound.append)),
        daemon=True,
    )
    svc.start()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert wait_until(lambda: bool(bound))
        k = 0
        while not stop.is_set() and k < 200:  # one blink, one crash, until the guard gives up
            for d in _blink(k, ANCHOR_NOW_S + k * BLINK_S):
                tx.sendto(d, bound[0])
            k += 1
            stop.wait(0.2)
        svc.join(20.0)
    finally:
        tx.close()
        stop.set()
    assert result == [EXIT_WORKER_FAILED]
    health = [m for m in got if isinstance(m, Health)]
    assert health[-1].status == "failed" and health[-1].counters["worker_crashes"] == 6
