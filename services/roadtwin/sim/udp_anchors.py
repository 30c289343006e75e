"""Simulated anchors over UDP: the simulator's receive records sent as uwb-ingest datagrams.

Each heard (blink, anchor) record becomes one AnchorReport (schemas/uwb-udp-wire.md). Grouping,
as a real anchor does it:

- ``"per_blink"`` (default): one datagram per anchor per blink, sent when the blink is emitted
  (a DW1000 anchor forwards each reception as soon as it has timestamped it);
- ``"batched"``: each anchor packs all its reports of blinks emitted at the same instant (several
  tags of one machine blinking together) into as few datagrams as fit MAX_DATAGRAM_BYTES.

Pacing: a blink emitted at t_s is sent at start + (t_s - t_first) / speed on the injected
clock; ``speed=math.inf`` sends as fast as possible. Clock and sleep are arguments, so tests run
without waiting. Receive times convert to integer picoseconds: rx_ps = round(rx_time_s * 1e12)
(float64 seconds resolve ~T * 2.2e-16 s, so below 1 ps for T < ~75 min of simulated time).

Time base: ``rx_time_s`` is seconds since the anchors' clock zero, which uwb-ingest maps to Unix
time with ``[ingest] clock_epoch_unix_ns`` and refuses unless the result is near its host's
clock (schemas/uwb-udp-wire.md, "Time base check"); give ingest an epoch about ``rx_time_s``
before now (``roadtwin up`` and ``sim.live`` do), and pace at ``speed`` <= 1 for long runs, or the
anchors' clock runs ahead of the host's by more than ``[site] max_ahead_s``.
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from itertools import groupby
from typing import Any, Literal

from roadtwin.errors import InputError
from roadtwin.uwb_wire import MAX_RX_PS, AnchorReport, encode, encode_many

#: Picoseconds per second.
PS_PER_S = 1e12

Grouping = Literal["per_blink", "batched"]


@dataclass(frozen=True, slots=True)
class RxRecord:
    """One anchor's view of one blink (the simulator's record level).

    t_s: emission instant (simulation seconds, for pacing); rx_time_s: arrival on the common
    anchor clock (seconds since the site epoch); heard: False if the anchor missed it; nlos:
    the link was obstructed (sent as the anchor's NLOS hint only if ``send_nlos_hint``).
    """

    tag: str
    seq: int
    t_s: float
    anchor: str
    rx_time_s: float
    heard: bool = True
    nlos: bool = False


def records_from_sim(records: Any) -> list[RxRecord]:
    """Adapter for ``roadtwin.sim.generate.ReceiveRecords``: (B, M) arrays -> RxRecord list,
    blink-major (time order, then anchor order)."""
    flat = records.flat()
    tag_ids = records.tag_ids
    anchor_ids = records.anchor_ids
    return [
        RxRecord(
            tag=tag_ids[int(t)],
            seq=int(s) % 2**32,
            t_s=float(ts),
            anchor=anchor_ids[int(a)],
            rx_time_s=float(rx),
            heard=bool(h),
            nlos=bool(n),
        )
        for t, s, ts, a, rx, h, n in zip(
            flat["tag"],
            flat["seq"],
            flat["t_s"],
            flat["anchor"],
            flat["rx_time_s"],
            flat["heard"],
            flat["nlos"],
            strict=True,
        )
    ]


def to_report(rec: RxRecord, send_nlos_hint: bool = False) -> AnchorReport:
    """The wire report of a heard record; InputError if its time is not a valid u64 ps."""
    if not math.isfinite(rec.rx_time_s):
        raise InputError("sim record", f"{rec.tag}/{rec.seq}/{rec.anchor}: rx_time_s not finite")
    rx_ps = round(rec.rx_time_s * PS_PER_S)  # seconds -> integer picoseconds
    if not 0 <= rx_ps <= MAX_RX_PS:
        raise InputError("sim record", f"rx_time_s {rec.rx_time_s} outside the u64 ps range")
    return AnchorReport(
        tag=rec.tag,
        seq=rec.seq,
        anchor=rec.anchor,
        rx_ps=rx_ps,
        nlos_hint=rec.nlos if send_nlos_hint else None,
    )


def datagrams(
    records: Iterable[RxRecord], grouping: Grouping = "per_blink", send_nlos_hint: bool = False
) -> Iterator[tuple[float, bytes]]:
    """(t_s, datagram) in send order. Records must come in emission-time order (as the
    simulator gives them); unheard records send nothing."""
    if grouping not in ("per_blink", "batched"):
        raise InputError("grouping", f"expected per_blink or batched, got {grouping!r}")
    heard = (r for r in records if r.heard)
    if grouping == "per_blink":
        for (t_s, _tag, _seq), blink in groupby(heard, key=lambda r: (r.t_s, r.tag, r.seq)):
            for rec in blink:
                yield t_s, encode([to_report(rec, send_nlos_hint)])
        return
    for t_s, instant in groupby(heard, key=lambda r: r.t_s):
        by_anchor: dict[str, list[AnchorReport]] = {}
        for rec in instant:
            by_anchor.setdefault(rec.anchor, []).append(to_report(rec, send_nlos_hint))
        for reports in by_anchor.values():
            for dgram in encode_many(reports):
                yield t_s, dgram


class UdpAnchors:
    """Sends simulated anchor datagrams to the ingest port.

    ``with UdpAnchors(("127.0.0.1", port)) as anchors: anchors.send(records)``
    clock: seconds, monotonic; sleep(seconds). speed: simulated seconds per wall second.
    """

    def __init__(
        self,
        target: tuple[str, int],
        *,
        speed: float = 1.0,
        grouping: Grouping = "per_blink",
        send_nlos_hint: bool = False,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not speed > 0:
            raise InputError("speed", f"must be > 0 (math.inf for no pacing), got {speed}")
        self.target = target
        self.speed = speed
        self.grouping: Grouping = grouping
        self.send_nlos_hint = send_nlos_hint
        self._clock = clock
        self._sleep = sleep
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sent_datagrams = 0

    def send(self, records: Iterable[RxRecord]) -> int:
        """Send every heard record, paced; returns the number of datagrams sent."""
        start_wall: float | None = None
        first_t: float | None = None
        n = 0
        for t_s, dgram in datagrams(records, self.grouping, self.send_nlos_hint):
            if first_t is None or start_wall is None:
                first_t, start_wall = t_s, self._clock()
            if math.isfinite(self.speed):
                due = start_wall + (t_s - first_t) / self.speed  # sim time -> wall time
                wait = due - self._clock()
                if wait > 0:
                    self._sleep(wait)
            self.send_raw(dgram)
            n += 1
        return n

    def send_raw(self, data: bytes) -> None:
        """One datagram as is (tests use it for garbage)."""
        self._sock.sendto(data, self.target)
        self.sent_datagrams += 1

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> UdpAnchors:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
