"""sim-anchors: the site's scenario simulated in real time and sent to uwb-ingest over UDP.

``scenario_for_site(site)`` builds the scenario from the SITE FILE: its anchors and its machines'
body-frame tag layouts; each machine drives slowly along its roadway (or the longest horizontal
axis of the anchors' bounding box, inside it, where the TDOA geometry is good) and back, with a
small attitude change. The embedded default site (the paper's lab) uses the paper-lab scenario
instead (stop-and-go along the Table 1 stations).

``run_live(site, stop=...)`` simulates a lap of the scenario and sends it paced at ``speed``
simulated seconds per wall second, lap after lap, until ``stop`` is set. Sequence numbers and
anchor-clock times continue across laps (a site's derived lap ends where it began; the
paper-lab scenario jumps back to its start), so ingest never sees a restart.

Anchor clock: receive times are sent as integer picoseconds since
``[ingest] clock_epoch_unix_ns``. When the epoch is set (``roadtwin up`` sets it to the start of
the run), a lap starting at wall time W has rx_ps = (W - epoch) * 1000 + round(rx_s * 1e12), so
the TdoaFrame t_ns that ingest derives is the Unix time of the blink; the runner (``main``)
starts its laps on the grid epoch + k * lap, as plc-sim does, skipping what is already past of
a lap, so the PLC and the UWB side see the same motion at the same time. With epoch 0 the anchor
clock starts at 0 when the runner starts (Unix times near 1970: the u64 picosecond counter of
the wire format spans only ~213 days).

Truth (issue 10): with ``--truth`` (the default) the runner also opens a bus session and
publishes, once per blink cycle of each machine, its TRUE pose as a MachinePose (quality "ok",
flags ["truth"], fit_rms_m 0) on ``roadtwin-sim/<site>/machine/<id>/truth``
(:func:`roadtwin.keys.truth_key`), dated on the same time base as the frames ingest derives
(t_ns = clock_epoch_unix_ns + clock_offset_ps // 1000 + round(t_cycle_s * 1e9)). The key is
outside ``roadtwin/<site>/**``, which the twin-store and the archiver subscribe to, so the truth
is never stored or archived as a measured pose. A bus that cannot be opened turns the truth off
(logged); the anchors go on. ``--no-truth``: UDP only, no bus session.

``python -m roadtwin.sim.live --config SITE.toml [--seed N] [--speed X] [--los] [--no-truth]``
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import logging
import math
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from itertools import groupby
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np

from roadtwin import keys
from roadtwin.bus.anchor_keys import load_anchor_keys
from roadtwin.config import DEFAULT_SITE_SOURCE, SiteConfig, load_site
from roadtwin.constants import NS_PER_S
from roadtwin.errors import ConfigError, RoadtwinError
from roadtwin.messages import MachinePose
from roadtwin.sim.channel import ChannelConfig
from roadtwin.sim.generate import ReceiveRecords, Simulation, simulate
from roadtwin.sim.site import (
    PAPER_BLINK_RATE_HZ,
    ROADHEADER_CENTRE_Z_M,
    Anchor,
    Machine,
    Scenario,
    on_floor,
    paper_lab,
)
from roadtwin.sim.trajectory import continuous
from roadtwin.uwb_wire import MAX_RX_PS, AnchorReport, MacSigner, encode

_log = logging.getLogger(__name__)

#: Picoseconds per second / per nanosecond.
PS_PER_S = 10**12
PS_PER_NS = 1_000
#: Lap length of a derived (non paper-lab) scenario, simulated seconds.
DERIVED_LAP_S = 60.0
#: Speed of a derived machine along the site's long axis: a roadheader tramming slowly.
DERIVED_SPEED_MPS = 0.05
#: Machines stay this fraction of the bounding-box extent away from its sides.
DERIVED_MARGIN_FRACTION = 0.2
#: Attitude (heading, pitch, roll, degrees) at the start and at the turning point of a derived
#: lap: a small turn and tilt, so all three angles are exercised.
DERIVED_ANGLES_DEG = ((0.0, 0.5, 0.0), (2.0, -0.5, 0.5))
#: Machine centre height above the lowest anchor as a fraction of the anchors' z extent
#: (a site without a roadway).
DERIVED_CENTRE_Z_FRACTION = 0.3
#: A site's machines with its roadway: they stand on its floor, their body origin this high
#: over it (BODY.json origin_height_m; the site machine's own origin_height_m where it has one),
#: lowered where their tags would not fit under the roof, and keep this clear of the roof.
DERIVED_ORIGIN_HEIGHT_M = ROADHEADER_CENTRE_Z_M
DERIVED_ROOF_CLEARANCE_M = 0.1
#: Longest single sleep, so a stop request is seen promptly.
STOP_POLL_S = 0.1
#: Flag of every truth MachinePose.
TRUTH_FLAG = "truth"
#: A failing truth publish is logged once per this many failures.
TRUTH_ERROR_LOG_EVERY = 100


def is_default_site(site: SiteConfig) -> bool:
    """True for the embedded default site (the paper's lab)."""
    return site.source == DEFAULT_SITE_SOURCE


def scenario_for_site(site: SiteConfig, lap_s: float = DERIVED_LAP_S) -> Scenario:
    """The scenario of a site: paper_lab for the default site, else derived from its file."""
    if is_default_site(site):
        return paper_lab()
    if not site.machines:
        raise ConfigError(f"{site.source}: no [[machines]]: nothing to simulate")
    if site.roadway is not None:
        return _on_roadway(site, lap_s)
    pos = site.anchor_positions_m()
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    ext = hi - lo
    axis = 0 if ext[0] >= ext[1] else 1  # drive along the longer horizontal side
    other = 1 - axis
    margin = DERIVED_MARGIN_FRACTION * ext[axis]
    span = max(ext[axis] - 2 * margin, 1e-3)
    travel = min(DERIVED_SPEED_MPS * lap_s / 2, span)
    machines = []
    for j, m in enumerate(site.machines):
        # Start points spread over the usable span, so many machines do not stack up.
        start_along = (
            lo[axis] + margin + (j * span / max(len(site.machines), 1)) % max(span - travel, 1e-3)
        )
        start = np.empty(3)
        start[axis] = start_along
        start[other] = lo[other] + ext[other] / 2
        start[2] = lo[2] + DERIVED_CENTRE_Z_FRACTION * ext[2]
        end = start.copy()
        end[axis] += travel
        traj = continuous(*out_and_back(np.stack([start, end]), np.array(DERIVED_ANGLES_DEG)),
                          DERIVED_SPEED_MPS)  # fmt: skip
        machines.append(Machine(m.id, dict(m.tags), traj, PAPER_BLINK_RATE_HZ))
    anchors = tuple(Anchor(a.id, a.position_m) for a in site.anchors)
    return Scenario(site.name, anchors, tuple(machines), default_duration_s=lap_s)


def out_and_back(stations_m: np.ndarray, angles_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The stations there and back again (the machine trams back in reverse, its attitude
    retraced): a lap ends where it began, so lap after lap the truth never jumps (a jump back
    to the start is a pose no machine can take, and the twin tumbled at every lap)."""
    return (np.concatenate([stations_m, stations_m[-2::-1]]),
            np.concatenate([angles_deg, angles_deg[-2::-1]]))  # fmt: skip


def _on_roadway(site: SiteConfig, lap_s: float) -> Scenario:
    """The machines of a site with a roadway: on its centreline, standing level on its floor
    (origin height DERIVED_ORIGIN_HEIGHT_M, or the machine's own origin_height_m), along its
    design heading and grade, each tramming DERIVED_SPEED_MPS from its own start chainage
    (spread over the middle 60 % of the roadway) and back, with DERIVED_ANGLES_DEG of turn and
    tilt."""
    road = site.roadway
    assert road is not None
    length = road.length_m
    lo, span = DERIVED_MARGIN_FRACTION * length, (1 - 2 * DERIVED_MARGIN_FRACTION) * length
    travel = min(DERIVED_SPEED_MPS * lap_s / 2, span)
    n = len(site.machines)
    machines = []
    for j, m in enumerate(site.machines):
        body = m.body_positions_m()
        own = getattr(m, "origin_height_m", None)  # a site machine may carry it (BODY.json)
        height = float(own) if own else DERIVED_ORIGIN_HEIGHT_M
        top = road.height_m - DERIVED_ROOF_CLEARANCE_M - float(body[:, 2].max())
        height = max(min(height, top), -float(body[:, 2].min()))
        start = lo + (j * span / n) % max(span - travel, 1e-3)
        k = max(2, math.ceil(travel) + 1)  # a station every metre or less: on a bent axis
        pos, angles = on_floor(road, np.linspace(start, start + travel, k), height)
        a0, a1 = np.array(DERIVED_ANGLES_DEG)
        angles = angles + a0 + np.linspace(0.0, 1.0, k)[:, None] * (a1 - a0)
        traj = continuous(*out_and_back(pos, angles), DERIVED_SPEED_MPS)
        machines.append(Machine(m.id, dict(m.tags), traj, PAPER_BLINK_RATE_HZ,
                                origin_height_m=height))  # fmt: skip
    anchors = tuple(Anchor(a.id, a.position_m) for a in site.anchors)
    return Scenario(site.name, anchors, tuple(machines), default_duration_s=lap_s, roadway=road)


@dataclass
class LiveStats:
    """What the runner sent: laps, blinks heard by >= 1 anchor, datagrams."""

    laps: int = 0
    blinks: int = 0
    datagrams: int = 0
    truths: int = 0


def lap_truth(site: str, sim: Simulation, time0_ns: int) -> tuple[list[float], list[MachinePose]]:
    """The lap's true poses, one per blink cycle of each machine, sorted by time: (t_s of each
    in the lap, MachinePose dated time0_ns + round(t_s * 1e9))."""
    rows: list[tuple[float, str, int]] = []
    for m_id, t in sim.truth.pose_t_s.items():
        rows.extend((float(ti), m_id, i) for i, ti in enumerate(t))
    rows.sort()
    tags = {m.id: list(m.tag_ids) for m in sim.scenario.machines}
    poses = []
    for t_s, m_id, i in rows:
        x, y, z = (float(v) for v in sim.truth.pose_pos_m[m_id][i])
        h, p, r = (float(v) for v in sim.truth.pose_angles_deg[m_id][i])
        poses.append(
            MachinePose(
                site=site, machine=m_id, t_ns=time0_ns + round(t_s * NS_PER_S),
                x_m=x, y_m=y, z_m=z, heading_deg=h, pitch_deg=p, roll_deg=r,
                fit_rms_m=0.0, tags=tags[m_id], quality="ok", flags=[TRUTH_FLAG],
            )
        )  # fmt: skip
    return [t for t, _m, _i in rows], poses


class TruthPublisher:
    """Publishes MachinePose truth on :func:`roadtwin.keys.truth_key`, one zenoh publisher per
    machine, on an open roadtwin Bus (its session; the keys are not roadtwin key kinds, so the
    typed publishers of the Bus do not take them). A failed put is counted, never raised."""

    def __init__(self, bus: Any, site: str) -> None:
        from roadtwin.bus import encoding_for  # here: UDP-only runs need no zenoh

        self._session = bus.session
        self._site = site
        self._encoding = encoding_for(MachinePose)
        self._pubs: dict[str, Any] = {}
        self.published = 0
        self.errors = 0

    def __call__(self, pose: MachinePose) -> None:
        pub = self._pubs.get(pose.machine)
        try:
            if pub is None:
                pub = self._pubs[pose.machine] = self._session.declare_publisher(
                    keys.truth_key(self._site, pose.machine), encoding=self._encoding
                )
            pub.put(pose.to_json())
            self.published += 1
        except Exception as exc:  # zenoh.ZError; the truth is a by-product: count and go on
            self.errors += 1
            if self.errors % TRUTH_ERROR_LOG_EVERY == 1:
                _log.warning("sim-anchors: truth publish failed (%d so far): %s", self.errors, exc)


def lap_datagrams(
    records: ReceiveRecords, seq_offset: int, clock_offset_ps: int,
    signer: MacSigner | None = None,
) -> Iterator[tuple[float, int, bytes, int]]:  # fmt: skip
    """(t_s, heard anchors, datagram, anchor index) per heard (blink, anchor), blinks in
    emission order;
    with ``signer`` each datagram carries its anchor's MAC (uwb_wire, [ingest] anchor_keys_file).

    rx_ps = clock_offset_ps + round(rx_time_s * 1e12): integer arithmetic for the large offset,
    so the float64 rx_time_s (relative to the lap) keeps its sub-picosecond resolution.
    """
    rx_rel_ps = np.rint(np.nan_to_num(records.rx_time_s) * PS_PER_S).astype(np.int64)
    for b in range(records.t_s.shape[0]):
        heard = np.flatnonzero(records.heard[b])
        tag = records.tag_ids[int(records.tag[b])]
        seq = (int(records.seq[b]) + seq_offset) % 2**32
        for i, a in enumerate(heard):
            rx_ps = clock_offset_ps + int(rx_rel_ps[b, a])
            if not 0 <= rx_ps <= MAX_RX_PS:
                raise ConfigError("sim-anchors: anchor clock outside the u64 ps range")
            anchor = records.anchor_ids[int(a)]
            report = AnchorReport(tag=tag, seq=seq, anchor=anchor, rx_ps=rx_ps)
            mac = None if signer is None else signer.key(anchor)
            yield (float(records.t_s[b]), (len(heard) if i == 0 else 0), encode([report], mac),
                   int(a))  # fmt: skip


def run_live(
    site: SiteConfig,
    *,
    stop: threading.Event,
    seed: int = 0,
    speed: float = 1.0,
    channel: ChannelConfig | None = None,
    scenario: Scenario | None = None,
    max_laps: int | None = None,
    lap_s: float | None = None,
    on_lap: Callable[[Simulation, int], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
    wall_clock_ns: Callable[[], int] = time.time_ns,
    on_blink: Callable[[int, int], None] | None = None,
    on_truth: Callable[[MachinePose], None] | None = None,
    align_laps: bool = False,
) -> LiveStats:
    """Send the site's scenario over UDP to [ingest] udp_host:udp_port until ``stop``.

    speed: simulated seconds per wall second (math.inf: no pacing). seed: lap k uses seed + k.
    on_blink(send_time_unix_ns, heard_anchors) is called as the first report of a blink goes.
    lap_s: simulated seconds per lap (default: the scenario's duration). on_lap(simulation,
    clock_offset_ps) is called before a lap is sent (its truth, and where its anchor clock
    starts: rx_ps = clock_offset_ps + round(rx_time_s * 1e12)). on_truth(pose) gets each
    machine's true pose once per blink cycle, just before that cycle's first datagram, dated
    t_ns = clock_epoch_unix_ns + clock_offset_ps // 1000 + round(t_cycle_s * 1e9) (the time
    base of the frames ingest derives).

    align_laps (with an epoch set and speed 1): laps start on the grid epoch + k * lap, the
    lap time plc-sim evaluates the same trajectory at ((t - epoch) mod lap), so the PLC's
    track speeds and inclinometer agree with the UWB motion; the part of a lap that is
    already past when it is ready (the start of `up`, the simulation of the lap) is skipped;
    a lap ready before its start waits for it.
    """
    sc = scenario if scenario is not None else scenario_for_site(site)
    ch = channel if channel is not None else ChannelConfig()
    target = (site.ingest.udp_host, site.ingest.udp_port)
    if target[0] in ("0.0.0.0", ""):
        target = ("127.0.0.1", target[1])
    epoch_ns = site.ingest.clock_epoch_unix_ns
    signer = None
    if site.ingest.anchor_keys_file:  # sign as the real anchors of this site would
        signer = MacSigner(load_anchor_keys(site.ingest.anchor_keys_file), clock_ns=wall_clock_ns)
    stats = LiveStats()
    seq_offset = 0
    lap_start_sim = 0.0  # anchor-clock seconds at the start of the lap (epoch 0 case)
    last_k = -1  # grid index of the last aligned lap
    # one socket per anchor, as real anchors have their own address and port (a sharded
    # ingest's SO_REUSEPORT spreads the anchors over its processes by source)
    socks: dict[int, socket.socket] = {}
    with contextlib.ExitStack() as own:
        while not stop.is_set() and (max_laps is None or stats.laps < max_laps):
            sim = simulate(sc, lap_s, seed + stats.laps, ch)
            skip_s = 0.0  # lap time already past (aligned laps)
            if epoch_ns > 0 and align_laps and speed == 1.0:
                now_ns = wall_clock_ns()
                lap_ns = max(round(sim.duration_s * NS_PER_S), 1)
                # the lap running now, or the next one when this one was already sent (a lap
                # is sent once: skip_s < 0 waits for its start)
                k = max((now_ns - epoch_ns) // lap_ns, last_k + 1)
                last_k = k
                lap_start_ns = epoch_ns + k * lap_ns
                clock_offset_ps = (lap_start_ns - epoch_ns) * PS_PER_NS
                skip_s = (now_ns - lap_start_ns) / NS_PER_S
            elif epoch_ns > 0:
                clock_offset_ps = (wall_clock_ns() - epoch_ns) * PS_PER_NS
            else:
                clock_offset_ps = round(lap_start_sim * PS_PER_S)
            if on_lap is not None:
                on_lap(sim, clock_offset_ps)
            truth_t: list[float] = []
            truth: list[MachinePose] = []
            if on_truth is not None:
                truth_t, truth = lap_truth(site.name, sim, epoch_ns + clock_offset_ps // PS_PER_NS)
            next_truth = bisect.bisect_left(truth_t, skip_s)
            wall0 = clock() - skip_s
            for t_s, group in groupby(
                lap_datagrams(sim.records, seq_offset, clock_offset_ps, signer), key=lambda g: g[0]
            ):
                if t_s < skip_s:
                    continue
                if math.isfinite(speed):
                    due = wall0 + t_s / speed  # sim time -> wall time
                    while not stop.is_set():
                        wait = due - clock()
                        if wait <= 0:
                            break
                        time.sleep(min(wait, STOP_POLL_S))
                if stop.is_set():
                    break
                while next_truth < len(truth) and truth_t[next_truth] <= t_s:
                    assert on_truth is not None
                    on_truth(truth[next_truth])
                    stats.truths += 1
                    next_truth += 1
                for _t, n_heard, dgram, anchor in group:
                    if n_heard:
                        stats.blinks += 1
                        if on_blink is not None:
                            on_blink(wall_clock_ns(), n_heard)
                    sock = socks.get(anchor)
                    if sock is None:
                        sock = socks[anchor] = own.enter_context(
                            socket.socket(socket.AF_INET, socket.SOCK_DGRAM))  # fmt: skip
                    sock.sendto(dgram, target)
                    stats.datagrams += 1
            n_per_tag = int(sim.records.seq.max()) + 1 if sim.records.seq.size else 0
            seq_offset += n_per_tag
            lap_start_sim += sim.duration_s
            stats.laps += 1
    return stats


def main(
    site: SiteConfig,
    *,
    stop: threading.Event | None = None,
    seed: int = 0,
    speed: float = 1.0,
    los: bool = False,
    truth: bool = True,
) -> int:
    """Run until SIGINT/SIGTERM (or ``stop``); returns 0. truth: publish the true poses on the
    bus of the site file (see the module docstring)."""
    stop = stop if stop is not None else threading.Event()
    old = {}
    if threading.current_thread() is threading.main_thread():

        def handler(signum: int, frame: FrameType | None) -> None:
            stop.set()

        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        from roadtwin.sim.files import channel_by_name

        ch = ChannelConfig.los() if los else channel_by_name(site.site.sim_channel)
        _log.info(
            "sim-anchors: %s -> udp %s:%d at x%s",
            site.name,
            site.ingest.udp_host,
            site.ingest.udp_port,
            speed,
        )
        with contextlib.ExitStack() as scope:
            publisher = _open_truth(site, stop, scope) if truth else None
            stats = run_live(
                site,
                stop=stop,
                seed=seed,
                speed=speed,
                channel=ch,
                on_truth=publisher,
                align_laps=True,  # the laps of plc-sim (roadtwin.sim.machine_dynamics)
            )
            _log.info(
                "sim-anchors: stopped after %d laps, %d blinks, %d datagrams, %d truth poses "
                "(%d failed)",
                stats.laps,
                stats.blinks,
                stats.datagrams,
                publisher.published if publisher is not None else 0,
                publisher.errors if publisher is not None else 0,
            )
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return 0


def _open_truth(
    site: SiteConfig, stop: threading.Event, scope: contextlib.ExitStack
) -> TruthPublisher | None:
    """A TruthPublisher on a Bus of the site file (closed with ``scope``), or None (logged)
    when no session can be opened: the anchors go on without truth."""
    from roadtwin.bus import Bus

    try:
        bus = scope.enter_context(Bus(site.bus.for_identity("sim-anchors.main"), stop=stop))
    except RoadtwinError as exc:
        _log.warning("sim-anchors: no bus session, the truth is not published: %s", exc)
        return None
    _log.info("sim-anchors: truth on %s", keys.truth_wildcard(site.name))
    return TruthPublisher(bus, site.name)


def cli(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m roadtwin.sim.live",
        description="Simulated anchors: the site's scenario in real time over UDP to uwb-ingest.",
    )
    p.add_argument("--config", default=None, help="site file (TOML); default: embedded site")
    p.add_argument("--seed", type=int, default=0, help="random seed of lap 0 (default 0)")
    p.add_argument("--speed", type=float, default=1.0, help="sim seconds per wall second")
    p.add_argument("--los", action="store_true", help="line-of-sight channel only")
    p.add_argument(
        "--truth",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="publish the true poses on roadtwin-sim/<site>/machine/<id>/truth (default: on)",
    )
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    try:
        site = load_site(Path(args.config) if args.config else None)
        return main(site, seed=args.seed, speed=args.speed, los=args.los, truth=args.truth)
    except RoadtwinError as exc:
        print(f"sim-anchors: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    try:
        sys.exit(cli())
    except KeyboardInterrupt:  # SIGINT before the handler was installed: nothing was running
        sys.exit(0)
