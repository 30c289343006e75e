"""Load generator: a run's anchor datagrams encoded beforehand, sent from their own process.

The live simulator (``roadtwin.sim.live``) simulates and encodes while it sends, in the process
that also measures; at roadway rates (300 tags x 10 Hz x up to 21 anchors, ~60,000 datagrams/s)
the sender then measures itself. Here a run is simulated and every datagram encoded first,
in the real wire format (``roadtwin.uwb_wire``: one report per datagram, as anchors send
them, with the anchor's MAC when the site has ``[ingest] anchor_keys_file``), for a start time
chosen in the future; at that time the datagrams go out at the anchors' rate, each anchor from
its own UDP socket (its own source port, as separate anchors have). A capacity figure then
measures the pipeline, not the simulator.

Dating: a blink emitted at lap time t_s is sent at start + t_s, with
rx_ps = (start - epoch) * 1000 + round(rx_time_s * 1e12) ([ingest] clock_epoch_unix_ns), so the
TdoaFrame's t_ns that ingest derives is the Unix time of the send, and the MAC counter (the
sender's Unix microseconds) is start_us + t_s * 1e6 (strictly increasing per anchor): the same
datagrams real anchors would send at that time.

    python -m roadtwin.sim.loadgen --config SITE.toml --seconds 10 [--seed 0] [--los]
        [--max-range-m 30] [--summary out.json]

prints (and writes with --summary) what was sent: blinks per tag, datagrams, how late the
sender ran behind its schedule (p50 / p99 / max, ms).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from roadtwin.bus.anchor_keys import load_anchor_keys
from roadtwin.config import SiteConfig, load_site
from roadtwin.constants import NS_PER_S
from roadtwin.errors import ConfigError, RoadtwinError
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.generate import simulate
from roadtwin.sim.site import Scenario
from roadtwin.uwb_wire import MAX_RX_PS, AnchorReport, MacKey, encode

_log = logging.getLogger(__name__)

PS_PER_S = 10**12
PS_PER_NS = 1_000
#: Datagrams encoded to estimate the encoding rate (and so when sending can start).
PROBE_DATAGRAMS = 2_000
#: Margin added to the estimated encoding time before the planned start (s).
START_MARGIN_S = 1.0
#: Longest single sleep of the sender, so a stop is seen promptly (s).
STOP_POLL_S = 0.1


@dataclass
class Load:
    """Pre-encoded datagrams in send order: due (N,) Unix ns; anchor (N,) index into anchor_ids
    (the socket it goes from); data: the datagrams; blinks: tag -> blinks heard by >= 1 anchor."""

    start_unix_ns: int
    anchor_ids: tuple[str, ...]
    due_ns: np.ndarray
    anchor: np.ndarray
    data: list[bytes]
    blinks: dict[str, int] = field(default_factory=dict)
    heard_per_blink: float = 0.0


def prepare(
    scenario: Scenario, seconds: float, *, epoch_ns: int, secrets: dict[str, bytes] | None,
    start_unix_ns: int, seed: int = 0, channel: ChannelConfig | None = None,
    limit: int | None = None, sim: Any = None, seq_offset: int = 0,
) -> Load:  # fmt: skip
    """Simulate ``seconds`` of ``scenario`` (or take ``sim``, its simulation) and encode every
    heard (blink, anchor) as one datagram for a run starting at ``start_unix_ns`` (limit:
    encode only the first ones; seq_offset: added to every blink's sequence number, so a run
    can follow another)."""
    sim = sim if sim is not None else simulate(scenario, seconds, seed, channel)
    rec = sim.records
    offset_ps = (start_unix_ns - epoch_ns) * PS_PER_NS
    if offset_ps < 0:
        raise ConfigError("loadgen: the start is before [ingest] clock_epoch_unix_ns")
    b_idx, a_idx = np.nonzero(rec.heard)  # blink-major: emission order, then anchor order
    rel_ps = np.rint(rec.rx_time_s[b_idx, a_idx] * PS_PER_S).astype(np.int64).tolist()
    if rel_ps and not (0 <= offset_ps + min(rel_ps) and offset_ps + max(rel_ps) <= MAX_RX_PS):
        raise ConfigError("loadgen: anchor clock outside the u64 ps range")
    t_ns = np.rint(rec.t_s[b_idx] * NS_PER_S).astype(np.int64)
    due = start_unix_ns + t_ns
    n = b_idx.size if limit is None else min(limit, b_idx.size)
    tags, anchors = rec.tag_ids, rec.anchor_ids
    last_counter: dict[str, int] = {}
    data: list[bytes] = []
    tag_of, seq_of = rec.tag, rec.seq
    for k in range(n):
        b, a = int(b_idx[k]), int(a_idx[k])
        anchor = anchors[a]
        report = AnchorReport(tag=tags[int(tag_of[b])], seq=(int(seq_of[b]) + seq_offset) % 2**32,
                              anchor=anchor, rx_ps=offset_ps + rel_ps[k])  # fmt: skip
        mac = None
        if secrets is not None:
            counter = max(int(due[k]) // 1000, last_counter.get(anchor, -1) + 1)
            last_counter[anchor] = counter
            mac = MacKey(anchor, secrets[anchor], counter)
        data.append(encode([report], mac))
    blinks: dict[str, int] = {}
    heard_b = np.unique(b_idx[:n])
    for t in rec.tag[heard_b]:
        blinks[tags[int(t)]] = blinks.get(tags[int(t)], 0) + 1
    return Load(start_unix_ns, tuple(anchors), due[:n], a_idx[:n], data, blinks,
                float(n / max(heard_b.size, 1)))  # fmt: skip


def prepare_for_site(
    site: SiteConfig, seconds: float, *, scenario: Scenario | None = None, seed: int = 0,
    channel: ChannelConfig | None = None, clock_ns: Callable[[], int] = time.time_ns,
    seq_offset: int = 0,
) -> Load:  # fmt: skip
    """:func:`prepare` for the site file (its scenario, anchors' keys and epoch), the start
    chosen so that encoding is done by then: the encoding rate is probed, then extrapolated."""
    from roadtwin.sim.live import scenario_for_site

    sc = scenario if scenario is not None else scenario_for_site(site)
    secrets = None
    if site.ingest.anchor_keys_file:
        secrets = load_anchor_keys(site.ingest.anchor_keys_file)
    epoch = site.ingest.clock_epoch_unix_ns
    sim = simulate(sc, seconds, seed, channel)  # once: the probe and the run share it
    total = int(sim.records.heard.sum())  # datagrams of the run
    t0 = time.perf_counter()
    probe = prepare(sc, seconds, epoch_ns=epoch, secrets=secrets, start_unix_ns=clock_ns(),
                    limit=PROBE_DATAGRAMS, sim=sim)  # fmt: skip
    per_dgram = (time.perf_counter() - t0) / max(len(probe.data), 1)
    start = clock_ns() + int((1.5 * per_dgram * total + START_MARGIN_S) * NS_PER_S)
    load = prepare(sc, seconds, epoch_ns=epoch, secrets=secrets, start_unix_ns=start, sim=sim,
                   seq_offset=seq_offset)  # fmt: skip
    late = (clock_ns() - start) / 1e9
    if late > 0:
        _log.warning("loadgen: encoding took %.2f s longer than planned; the first blinks go "
                     "late (ingest may count them rejected)", late)  # fmt: skip
    return load


@dataclass
class SendStats:
    datagrams: int = 0
    blinks: dict[str, int] = field(default_factory=dict)
    late_ms_p50: float = 0.0
    late_ms_p99: float = 0.0
    late_ms_max: float = 0.0
    send_errors: int = 0


def send(load: Load, target: tuple[str, int], stop: threading.Event | None = None,
         clock_ns: Callable[[], int] = time.time_ns) -> SendStats:  # fmt: skip
    """Send ``load`` at its schedule, each anchor from its own socket; all datagrams due at
    one instant go in one burst."""
    stop = stop if stop is not None else threading.Event()
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in load.anchor_ids]
    for s in socks:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    lateness: list[int] = []
    stats = SendStats(blinks=dict(load.blinks))
    due, anchor, data = load.due_ns, load.anchor, load.data
    n = len(data)
    # group boundaries: datagrams of one instant
    cuts = np.flatnonzero(np.diff(due)) + 1
    starts = np.r_[0, cuts]
    ends = np.r_[cuts, n]
    try:
        for s0, e0 in zip(starts.tolist(), ends.tolist(), strict=True):
            if stop.is_set():
                break
            when = int(due[s0])
            while True:
                wait = (when - clock_ns()) / NS_PER_S
                if wait <= 0 or stop.is_set():
                    break
                time.sleep(min(wait, STOP_POLL_S))
            lateness.append(clock_ns() - when)
            for k in range(s0, e0):
                try:
                    socks[anchor[k]].sendto(data[k], target)
                except OSError:  # ENOBUFS under a burst: counted, the run goes on
                    stats.send_errors += 1
                else:
                    stats.datagrams += 1
    finally:
        for s in socks:
            s.close()
    if lateness:
        lat = np.asarray(lateness) / 1e6
        stats.late_ms_p50 = float(np.percentile(lat, 50))
        stats.late_ms_p99 = float(np.percentile(lat, 99))
        stats.late_ms_max = float(lat.max())
    return stats


def target_of(site: SiteConfig) -> tuple[str, int]:
    host = site.ingest.udp_host
    return ("127.0.0.1" if host in ("0.0.0.0", "") else host), int(site.ingest.udp_port)


def cli(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m roadtwin.sim.loadgen", description=__doc__.splitlines()[0]
    )
    p.add_argument("--config", required=True, help="site file (TOML)")
    p.add_argument("--seconds", type=float, default=10.0, help="simulated seconds to send")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--los", action="store_true", help="line-of-sight channel")
    p.add_argument("--max-range-m", type=float, default=None,
                   help="anchors farther than this do not hear a blink (default: the channel's)")  # fmt: skip
    p.add_argument("--summary", default=None, help="write what was sent as JSON here")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    stop = threading.Event()

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, handler)
    try:
        site = load_site(Path(args.config))
        ch = ChannelConfig.los() if args.los else ChannelConfig()
        if args.max_range_m is not None:
            ch = dataclasses.replace(ch, max_range_m=args.max_range_m)
        load = prepare_for_site(site, args.seconds, seed=args.seed, channel=ch)
        _log.info("loadgen: %d datagrams of %d blinks ready, start in %.2f s", len(load.data),
                  sum(load.blinks.values()), (load.start_unix_ns - time.time_ns()) / 1e9)  # fmt: skip
        stats = send(load, target_of(site), stop)
    except RoadtwinError as exc:
        print(f"loadgen: error: {exc}", file=sys.stderr)
        return 2
    summary = {"start_unix_ns": load.start_unix_ns, "datagrams": stats.datagrams,
               "send_errors": stats.send_errors, "blinks": stats.blinks,
               "heard_per_blink": load.heard_per_blink, "late_ms_p50": stats.late_ms_p50,
               "late_ms_p99": stats.late_ms_p99, "late_ms_max": stats.late_ms_max,
               "stopped": stop.is_set()}  # fmt: skip
    text = json.dumps(summary)
    if args.summary:
        Path(args.summary).write_text(text, encoding="utf-8")
    print(
        text if len(text) < 2000 else json.dumps({**summary, "blinks": sum(stats.blinks.values())})
    )
    return 0


if __name__ == "__main__":
    sys.exit(cli())
