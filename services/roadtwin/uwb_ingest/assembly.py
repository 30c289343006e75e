"""Blink assembly: anchor reports -> validated TdoaFrame, with a counter for every reject.

A *blink* is one transmission of a tag, identified by (tag, seq). Each anchor that heard it
reports its receive time on the synchronised anchor clock; the assembler groups the reports and
closes the blink when every anchor that can hear the tag has reported, or ``blink_timeout_ms``
has passed since its first report. Which anchors can hear a tag is learnt: the union of the
anchors that reported its last ``hearing_memory`` blinks (stragglers included); until a tag has
that history, every configured anchor (on a long roadway the far anchors never hear a blink,
so without it every blink would wait for the timeout). An anchor that starts hearing the tag
is a straggler once (``late_report``), then expected; one that stops hearing it costs a
timeout until the memory forgets it. A closed blink becomes one TdoaFrame (DESIGN.md contract):

    tdoa_m[i] = c * (t_rx[b_i] - t_rx[ref])                        (paper eq. 1, D_i = R_i - R_ref)

which equals dist(tag, b_i) - dist(tag, ref) because the emission instant is common to all
anchors and cancels. Times are integer picoseconds, so the difference is exact before scaling.

Decisions (see schemas/uwb-udp-wire.md):
- Reference anchor: ``reference_anchor`` when set and it heard the blink (and passed the
  gate); otherwise the first anchor *in configured order* that heard the blink and did not
  flag it NLOS; if every one flagged NLOS, the first that heard it. Configured order (not best
  RSSI) keeps the reference stable from blink to blink, which the locator's filter prefers,
  and the NLOS hint keeps an obstructed anchor from biasing every range difference.
- t_ns = clock_epoch_unix_ns + rx_ps(ref) // 1000: the reference receive time mapped to wall
  time. It is deterministic (independent of network arrival order) and differs from the
  emission instant only by the time of flight (tens of ns).
- Blinks heard by 2 or 3 anchors are emitted (a tightly coupled filter can use them); a blink
  that cannot form a single TDOA (fewer than 2 anchors) is counted ``too_few_anchors``.
- Physical gate: |c (t_i - t_j)| <= min(|a_i - a_j| + tdoa_margin_m, c max_skew_ns) must hold
  for every pair (a range difference cannot exceed the anchor separation). Offending reports are removed one at a
  time, the one violating most pairs first (ties: the one farthest from the median time), each
  counted ``nonphysical_tdoa``.
- Sequence numbers are u32 and wrap; ordering uses serial-number arithmetic (RFC 1982), one
  :class:`~roadtwin.uwb_ingest.sequence.SeqTracker` per tag: within ``seq_window`` of the tag's
  line a blink is assembled; further behind (up to ``seq_restart_gap``) it is ``stale_seq``; a
  jump forward beyond the window or back beyond the gap is held as evidence (``seq_outlier``)
  and moves the line (``seq_jump`` / ``seq_restart``) only when several reports from several
  anchors agree, so one datagram can neither silence a tag nor clear its replay record. Old
  traffic replayed off the line is ``seq_replay``. The closed-blink record is never cleared.
- Time base (when the service gives a :class:`~roadtwin.uwb_ingest.timebase.TimeBase`): a
  report whose mapped time is beyond ``[site] max_ahead_s`` ahead of the host clock is
  ``rejected_future``, one more than ``[ingest] max_behind_s`` behind ``rejected_time_base``;
  both are refused before any sequence, blink or "latest" state moves.
- Memory is bounded: at most ``max_open_blinks_per_tag`` open blinks per tag (the oldest is
  dropped, ``evicted_blink``), and the ids of recently closed blinks are remembered (bounded)
  so their stragglers are counted ``late_report``.

Time is passed in (``now_ns``, a monotonic clock); this module never reads a clock.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import ConfigError, InputError
from roadtwin.messages import TdoaFrame
from roadtwin.uwb_ingest.sequence import (
    DEFAULT_SEQ_REORDER_MS,
    DEFAULT_SEQ_RESTART_GAP,
    DEFAULT_SEQ_RESYNC_ANCHORS,
    DEFAULT_SEQ_RESYNC_REPORTS,
    DEFAULT_SEQ_RESYNC_WINDOW_MS,
    DEFAULT_SEQ_WINDOW,
    NS_PER_MS,
    PS_PER_MS,
    SEQ_HALF,
    SeqPolicy,
    SeqTracker,
    Verdict,
    seq_ahead,
)
from roadtwin.uwb_ingest.timebase import TimeBase
from roadtwin.uwb_wire import AnchorReport, Datagram, Reason, WireError, decode_datagram

__all__ = [
    "DEFAULT_SEQ_RESTART_GAP",
    "DEFAULT_SEQ_WINDOW",
    "SEQ_HALF",
    "AssemblerConfig",
    "BlinkAssembler",
    "physical_inliers",
    "seq_ahead",
]

#: Speed of light in vacuum (m/s); UWB in mine air differs by < 3e-4, far below the noise.
SPEED_OF_LIGHT_MPS = 299_792_458.0
#: Picoseconds per second (the wire's time unit).
PS_PER_S = 10**12
#: Picoseconds per nanosecond (wire time -> message t_ns).
PS_PER_NS = 1000

#: Defaults (one place, as the Crazyflie firmware keeps its parameters).
#: A blink's reports all arrive within a few ms on a mine LAN; 50 ms also stays below the
#: 100 ms blink period of the paper's 10 Hz tags, so consecutive blinks never overlap.
DEFAULT_BLINK_TIMEOUT_MS = 50.0
#: Slack on the physical gate: absorbs clock-sync error and TOA noise (sigma ~5 cm) yet still
#: catches corrupt timestamps, which are usually off by metres or kilometres.
DEFAULT_TDOA_MARGIN_M = 0.5
#: Open blinks kept per tag: at 10 Hz and a 50 ms timeout one or two are open; 8 leaves room
#: for reordering while bounding memory under a flood of valid-looking sequence numbers.
DEFAULT_MAX_OPEN_BLINKS = 8
#: Largest plausible spread of one blink's receive times (1 us = 300 m of light travel): caps
#: the physical gate on sites whose anchors are far apart.
DEFAULT_MAX_SKEW_NS = 1_000

#: Every counter the assembler keeps, so a Health heartbeat always lists all of them.
COUNTER_NAMES = (
    "datagrams_ok",
    "reports_ok",
    "frames_emitted",
    "blinks_complete",
    "blinks_timed_out",
    "blinks_flushed",
    "unknown_tag",
    "unknown_anchor",
    "duplicate_report",
    "late_report",
    "stale_seq",
    "seq_restart",
    "seq_jump",
    "seq_outlier",
    "seq_replay",
    "rejected_future",
    "rejected_time_base",
    "nonphysical_tdoa",
    "too_few_anchors",
    "evicted_blink",
)
#: Prefix of the per-reason counters of rejected datagrams (``datagram_bad_crc`` ...).
DATAGRAM_COUNTER_PREFIX = "datagram_"


@dataclass(frozen=True)
class AssemblerConfig:
    """What the assembler needs from the site file.

    anchors: anchor ids in configured order; anchor_positions_m: (M, 3) metres, same order;
    tags: the known tag ids; clock_epoch_unix_ns: Unix time (ns) of anchor-clock zero.
    """

    site: str
    anchors: tuple[str, ...]
    anchor_positions_m: tuple[tuple[float, float, float], ...]
    tags: frozenset[str]
    blink_timeout_ms: float = DEFAULT_BLINK_TIMEOUT_MS
    clock_epoch_unix_ns: int = 0
    tdoa_margin_m: float = DEFAULT_TDOA_MARGIN_M
    max_open_blinks_per_tag: int = DEFAULT_MAX_OPEN_BLINKS
    seq_window: int = DEFAULT_SEQ_WINDOW
    seq_restart_gap: int = DEFAULT_SEQ_RESTART_GAP
    seq_resync_reports: int = DEFAULT_SEQ_RESYNC_REPORTS
    seq_resync_anchors: int = DEFAULT_SEQ_RESYNC_ANCHORS
    seq_resync_window_ms: float = DEFAULT_SEQ_RESYNC_WINDOW_MS
    seq_reorder_ms: float = DEFAULT_SEQ_REORDER_MS
    max_skew_ns: int = DEFAULT_MAX_SKEW_NS
    reference_anchor: str = ""  # "" = first configured anchor that heard it (see module doc)
    #: Blinks of a tag whose anchors make up the set its next blink waits for (0: wait for
    #: every configured anchor, the old rule).
    hearing_memory: int = 8
    source: str = "uwb-ingest"

    def __post_init__(self) -> None:
        if len(self.anchors) < 2 or len(set(self.anchors)) != len(self.anchors):
            raise ConfigError("ingest: need at least 2 distinct anchors")
        if np.shape(self.anchor_positions_m) != (len(self.anchors), 3):
            raise ConfigError("ingest: one (x, y, z) position per anchor is required")
        if not np.all(np.isfinite(np.asarray(self.anchor_positions_m, dtype=float))):
            raise ConfigError("ingest: anchor positions must be finite")
        if not self.tags:
            raise ConfigError("ingest: no tags configured")
        if not self.blink_timeout_ms > 0 or not self.tdoa_margin_m >= 0:
            raise ConfigError("ingest: blink_timeout_ms must be > 0 and tdoa_margin_m >= 0")
        if self.max_open_blinks_per_tag < 1:
            raise ConfigError("ingest: max_open_blinks_per_tag must be >= 1")
        self.seq_policy()  # validates the sequence limits
        if self.seq_resync_anchors > len(self.anchors):
            raise ConfigError("ingest: seq_resync_anchors exceeds the number of anchors")
        if not self.max_skew_ns > 0:
            raise ConfigError("ingest: max_skew_ns must be > 0")
        if self.reference_anchor and self.reference_anchor not in self.anchors:
            raise ConfigError(f"ingest: reference_anchor {self.reference_anchor!r} is no anchor")

    def seq_policy(self) -> SeqPolicy:
        """The per-tag sequence limits (ConfigError if inconsistent)."""
        return SeqPolicy(
            window=self.seq_window,
            restart_gap=self.seq_restart_gap,
            resync_reports=self.seq_resync_reports,
            resync_anchors=self.seq_resync_anchors,
            resync_window_ns=round(self.seq_resync_window_ms * NS_PER_MS),
            reorder_ps=round(self.seq_reorder_ms * PS_PER_MS),
        )


@dataclass
class _Blink:
    seq: int
    first_ns: int
    reports: dict[str, AnchorReport] = field(default_factory=dict)


@dataclass
class _TagState:
    seq: SeqTracker
    open: OrderedDict[int, _Blink] = field(default_factory=OrderedDict)  # oldest first
    closed: OrderedDict[int, None] = field(default_factory=OrderedDict)  # bounded memory
    #: anchors of the last blinks (hearing_memory), and their union: the blink's complete set
    heard: list[frozenset[str]] = field(default_factory=list)
    expected: frozenset[str] | None = None


def physical_inliers(
    rx_ps: Sequence[int], separation_m: NDArray[np.float64], margin_m: float
) -> NDArray[np.bool_]:
    """Mask of receptions kept by the physical gate |c (t_i - t_j)| <= |a_i - a_j| + margin.

    rx_ps: (M,) integer picoseconds; separation_m: (M, M) anchor distances. Greedy: remove the
    reception violating most pairs (ties: farthest from the median time) until none violate.
    """
    t0 = min(rx_ps)
    # Subtract in exact integers first so float64 keeps full ps resolution.
    t_s = np.array([t - t0 for t in rx_ps], dtype=np.float64) / PS_PER_S
    d_m = SPEED_OF_LIGHT_MPS * np.abs(t_s[:, None] - t_s[None, :])  # |c (t_i - t_j)|, (M, M)
    bad = d_m > separation_m + margin_m  # violations, symmetric
    keep = np.ones(len(rx_ps), dtype=bool)
    while True:
        live = bad & keep[:, None] & keep[None, :]
        count = live.sum(axis=1)
        if not count.any():
            return keep
        spread = np.abs(t_s - np.median(t_s[keep]))
        # Lexicographic (violations, distance from the median) among kept receptions.
        score = np.where(keep, count + spread / (1.0 + spread.max()), -1.0)
        keep[int(np.argmax(score))] = False


class BlinkAssembler:
    """Stateful assembler; feed it datagrams or reports with the current monotonic time.

    Every push / poll returns the frames that closed, in closing order. ``counters`` holds a
    count for every name in COUNTER_NAMES plus ``datagram_<reason>`` for rejected datagrams.
    time_base: checks each report's mapped time against the host clock (None: no check, for
    offline use; the service always gives one).
    """

    def __init__(self, config: AssemblerConfig, time_base: TimeBase | None = None) -> None:
        self.config = config
        self.time_base = time_base
        #: Authentication of datagrams (uwb_ingest.auth.DatagramAuth.check(dg, arrival_ns)):
        #: None takes all.
        self.auth: Callable[[Datagram, int | None], Reason | None] | None = None
        self._all_anchors = frozenset(config.anchors)
        policy = config.seq_policy()
        self._index = {a: i for i, a in enumerate(config.anchors)}
        pos = np.asarray(config.anchor_positions_m, dtype=float)
        # |a_i - a_j| for every anchor pair, (M, M).
        self._separation_m = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
        # Gate bound per pair: min(|a_i - a_j| + margin, c * max_skew) (margin folded in here).
        skew_m = SPEED_OF_LIGHT_MPS * config.max_skew_ns * 1e-9
        self._gate_m = np.minimum(self._separation_m + config.tdoa_margin_m, skew_m)
        self._timeout_ns = round(config.blink_timeout_ms * 1e6)
        self._closed_memory = 2 * config.seq_window
        self._tags: dict[str, _TagState] = {t: _TagState(SeqTracker(policy)) for t in config.tags}
        self._delivery = 0  # id of the datagram (or lone report) being assembled
        # Every open blink of every tag in arrival order, so a poll costs O(1) when nothing is
        # due, however many tags the site has (now_ns never decreases between calls).
        self._arrivals: OrderedDict[tuple[str, int], int] = OrderedDict()
        self.counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)

    def _count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    # -- input ------------------------------------------------------------------------------

    def push_datagram(
        self, data: bytes, now_ns: int, arrival_unix_ns: int | None = None
    ) -> list[TdoaFrame]:
        """Decode one datagram and assemble its reports; a malformed one, or one that
        ``self.auth`` refuses (uwb_ingest.auth, judged at ``arrival_unix_ns``), is counted,
        not raised."""
        try:
            dg = decode_datagram(data)
        except WireError as exc:
            self._count(DATAGRAM_COUNTER_PREFIX + exc.reason.value)
            return self.poll(now_ns)
        refused = None if self.auth is None else self.auth(dg, arrival_unix_ns)
        if refused is not None:
            self._count(DATAGRAM_COUNTER_PREFIX + refused.value)
            return self.poll(now_ns)
        reports = dg.reports
        self._count("datagrams_ok")
        self._delivery += 1
        out = self.poll(now_ns)
        for r in reports:
            out += self._add(r, now_ns, self._delivery)
        return out

    def push_reports(self, reports: Iterable[AnchorReport], now_ns: int) -> list[TdoaFrame]:
        """Add decoded reports (each counts as its own datagram); returns frames completed by
        them or timed out by ``now_ns``."""
        out = self.poll(now_ns)
        for r in reports:
            self._delivery += 1
            out += self._add(r, now_ns, self._delivery)
        return out

    def _add(self, r: AnchorReport, now_ns: int, delivery: int) -> list[TdoaFrame]:
        st = self._tags.get(r.tag)
        if st is None:
            self._count("unknown_tag")
            return []
        if r.anchor not in self._index:
            self._count("unknown_anchor")
            return []
        if self.time_base is not None:
            refused = self.time_base.check(r.tag, r.rx_ps)
            if refused is not None:  # before any state moves
                self._count(refused)
                return []
        if r.seq not in st.open and r.seq not in st.closed:
            decision = st.seq.offer(r, delivery, now_ns)
            if decision.verdict is not Verdict.ACCEPT:
                self._count(decision.verdict.value)
                if not decision.resync:
                    return []
                self._count(decision.resync)
                out: list[TdoaFrame] = []
                for held in decision.adopted:  # the agreeing evidence, assembled now
                    frame = self._place(st, held, now_ns)
                    if frame is not None:
                        out.append(frame)
                return out
        frame = self._place(st, r, now_ns)
        return [] if frame is None else [frame]

    def _place(self, st: _TagState, r: AnchorReport, now_ns: int) -> TdoaFrame | None:
        """Put an accepted report into its blink; the frame if that completed the blink."""
        blink = st.open.get(r.seq)
        if blink is None:
            if r.seq in st.closed:
                self._count("late_report")
                self._learn_straggler(st, r.anchor)
                return None
            if len(st.open) >= self.config.max_open_blinks_per_tag:
                old_seq, _ = st.open.popitem(last=False)
                del self._arrivals[(r.tag, old_seq)]
                self._remember_closed(st, old_seq)
                self._count("evicted_blink")
            blink = st.open[r.seq] = _Blink(r.seq, now_ns)
            self._arrivals[(r.tag, r.seq)] = now_ns
        elif r.anchor in blink.reports:
            self._count("duplicate_report")
            return None
        blink.reports[r.anchor] = r
        self._count("reports_ok")
        expected = st.expected if st.expected is not None else self._all_anchors
        if len(blink.reports) >= len(expected) and expected.issubset(blink.reports):
            del st.open[r.seq]
            del self._arrivals[(r.tag, r.seq)]
            self._remember_closed(st, r.seq)
            self._count("blinks_complete")
            self._learn(st, blink)
            return self._frame(r.tag, blink)
        return None

    def _learn(self, st: _TagState, blink: _Blink) -> None:
        """Remember the anchors of a closed blink; the tag's expected set is the union over
        the last hearing_memory blinks (None until it has that many: every anchor)."""
        n = self.config.hearing_memory
        if n <= 0:
            return
        st.heard.append(frozenset(blink.reports))
        if len(st.heard) > n:
            del st.heard[0]
        if len(st.heard) == n:
            st.expected = frozenset().union(*st.heard)

    def _learn_straggler(self, st: _TagState, anchor: str) -> None:
        """A report after its blink closed: its anchor hears the tag, expect it from now on."""
        if st.heard and anchor not in st.heard[-1]:
            st.heard[-1] = st.heard[-1] | {anchor}
            if st.expected is not None:
                st.expected = st.expected | {anchor}

    def _remember_closed(self, st: _TagState, seq: int) -> None:
        st.closed[seq] = None
        while len(st.closed) > self._closed_memory:
            st.closed.popitem(last=False)

    # -- time -------------------------------------------------------------------------------

    def poll(self, now_ns: int) -> list[TdoaFrame]:
        """Close every blink whose first report is at least blink_timeout_ms before now_ns."""
        out: list[TdoaFrame] = []
        deadline = now_ns - self._timeout_ns
        # Open blinks are kept in arrival order, so the timed-out ones are a prefix.
        while self._arrivals:
            (tag, seq), first_ns = next(iter(self._arrivals.items()))
            if first_ns > deadline:
                break
            del self._arrivals[(tag, seq)]
            st = self._tags[tag]
            blink = st.open.pop(seq)
            self._remember_closed(st, seq)
            self._count("blinks_timed_out")
            self._learn(st, blink)
            frame = self._frame(tag, blink)
            if frame is not None:
                out.append(frame)
        return out

    def next_deadline_ns(self) -> int | None:
        """Monotonic time at which the oldest open blink times out (None when none is open)."""
        if not self._arrivals:
            return None
        return next(iter(self._arrivals.values())) + self._timeout_ns

    def open_blinks(self) -> int:
        return len(self._arrivals)

    def flush(self) -> list[TdoaFrame]:
        """Close every open blink now (shutdown), counted ``blinks_flushed``."""
        out: list[TdoaFrame] = []
        for tag, st in self._tags.items():
            while st.open:
                seq, blink = st.open.popitem(last=False)
                del self._arrivals[(tag, seq)]
                self._remember_closed(st, seq)
                self._count("blinks_flushed")
                frame = self._frame(tag, blink)
                if frame is not None:
                    out.append(frame)
        return out

    # -- output -----------------------------------------------------------------------------

    def _frame(self, tag: str, blink: _Blink) -> TdoaFrame | None:
        cfg = self.config
        # Receptions in configured anchor order.
        heard = sorted(blink.reports.values(), key=lambda r: self._index[r.anchor])
        idx = np.array([self._index[r.anchor] for r in heard])
        rx_ps = [r.rx_ps for r in heard]
        keep = physical_inliers(rx_ps, self._gate_m[np.ix_(idx, idx)], 0.0)
        self._count("nonphysical_tdoa", int((~keep).sum()))
        used = [r for r, k in zip(heard, keep, strict=True) if k]
        if len(used) < 2:
            self._count("too_few_anchors")
            return None
        ref = next((r for r in used if r.anchor == cfg.reference_anchor), None)
        if ref is None:
            ref = next((r for r in used if r.nlos_hint is not True), used[0])
        others = [r for r in used if r is not ref]
        try:
            frame = TdoaFrame(
                site=cfg.site,
                tag=tag,
                seq=blink.seq,
                # Reference receive time on the wall clock: epoch + ps // 1000.
                t_ns=cfg.clock_epoch_unix_ns + ref.rx_ps // PS_PER_NS,
                anchor_a=ref.anchor,
                anchor_b=[r.anchor for r in others],
                # tdoa_i = c (t_b - t_ref), exact integer ps difference scaled to metres (eq. 1).
                tdoa_m=[SPEED_OF_LIGHT_MPS * (r.rx_ps - ref.rx_ps) / PS_PER_S for r in others],
                rx_count=len(heard),
                source=cfg.source,
            )
        except InputError:
            # Cannot happen with validated ids; counted rather than crashing the service.
            self._count("invalid_frame")
            return None
        self._count("frames_emitted")
        return frame
