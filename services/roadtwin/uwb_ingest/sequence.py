"""Per-tag blink sequence tracking: one datagram can neither silence nor un-protect a tag.

A tag numbers its blinks with a u32 ``seq`` that wraps; ordering uses serial-number arithmetic
(RFC 1982): ``d = seq_ahead(s, L)`` is the signed distance of seq ``s`` from the tag's line
``L`` (its newest accepted seq). A report of a blink that is not already open or closed is:

- **in line**, ``|d| <= window``: accepted (a forward ``d`` moves ``L``). A blink *behind* the
  line must also not be older on the anchor clock than the line's newest reception by more than
  ``reorder_ps``, else it is a replay of old traffic (``seq_replay``);
- **stale**, ``window < -d <= restart_gap``: refused (``stale_seq``);
- **off the line**, ``d > window`` (a jump forward, e.g. after a silence) or
  ``-d > restart_gap`` (the tag restarted its counter): refused now and held as *evidence*
  (``seq_outlier``). The line moves there (``seq_jump`` / ``seq_restart``) only when the
  evidence is consistent: at least ``resync_reports`` reports whose seqs lie within ``window``
  of one another, from at least ``resync_anchors`` distinct anchors in as many distinct
  datagrams, all within ``resync_window_ns`` (monotonic) of the first. Evidence older on the
  anchor clock than the line's newest reception by more than ``reorder_ps`` is a replay and
  never counts. On a resync the held reports are handed back, to be assembled.

So a single forged datagram (seq = L + 65,000 or L - 70,000) is held and then forgotten while
the real reports keep flowing, and a replay of old datagrams can never move the line. Memory is
bounded (``max_candidates`` evidence sets of at most ``resync_reports`` reports per anchor).

Time is passed in (``now_ns``, monotonic); this module never reads a clock.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from roadtwin.errors import ConfigError
from roadtwin.uwb_wire import SEQ_MODULUS, AnchorReport

#: Serial-number arithmetic half range (RFC 1982): differences below it count as "ahead".
SEQ_HALF = SEQ_MODULUS // 2
#: Picoseconds per millisecond.
PS_PER_MS = 10**9
#: Nanoseconds per millisecond.
NS_PER_MS = 10**6

#: Defaults (one place; the site file's [ingest] keys override them).
#: A seq this far from the tag's line can still be assembled (25 s at 10 Hz).
DEFAULT_SEQ_WINDOW = 256
#: Further behind than this, the tag may have restarted its counter (~1.8 h at 10 Hz).
DEFAULT_SEQ_RESTART_GAP = 65_536
#: Reports agreeing on a new line before the line moves: one blink heard by 3 anchors.
DEFAULT_SEQ_RESYNC_REPORTS = 3
#: ... from at least this many distinct anchors (in as many datagrams): one sender is no proof.
DEFAULT_SEQ_RESYNC_ANCHORS = 2
#: ... gathered within this time of the first (ms): a returning tag gives them within a blink.
DEFAULT_SEQ_RESYNC_WINDOW_MS = 2_000.0
#: A blink older on the anchor clock than the tag's newest by more than this is a replay (ms):
#: about the time the seq window spans at 10 Hz, so any blink the window lets in is also let in
#: here, while replayed traffic older than the remembered closed blinks is not.
DEFAULT_SEQ_REORDER_MS = 30_000.0
#: Evidence sets kept per tag: a forger's outliers cannot crowd out a real resync.
MAX_CANDIDATES = 4


def seq_ahead(seq: int, latest: int) -> int:
    """Signed serial-number distance (RFC 1982): > 0 if seq is ahead of latest, < 0 behind.

    d = (seq - latest) mod 2^32, read as a signed 32-bit number.
    """
    d = (seq - latest) % SEQ_MODULUS  # modular difference, 0 .. 2^32-1
    return d if d < SEQ_HALF else d - SEQ_MODULUS  # two's-complement reading


@dataclass(frozen=True)
class SeqPolicy:
    """The sequence limits (see the module doc); validated on construction."""

    window: int = DEFAULT_SEQ_WINDOW
    restart_gap: int = DEFAULT_SEQ_RESTART_GAP
    resync_reports: int = DEFAULT_SEQ_RESYNC_REPORTS
    resync_anchors: int = DEFAULT_SEQ_RESYNC_ANCHORS
    resync_window_ns: int = round(DEFAULT_SEQ_RESYNC_WINDOW_MS * NS_PER_MS)
    reorder_ps: int = round(DEFAULT_SEQ_REORDER_MS * PS_PER_MS)
    max_candidates: int = MAX_CANDIDATES

    def __post_init__(self) -> None:
        if not 0 < self.window < self.restart_gap < SEQ_HALF:
            raise ConfigError("ingest: need 0 < seq_window < seq_restart_gap < 2**31")
        if not 1 <= self.resync_anchors <= self.resync_reports:
            raise ConfigError("ingest: need 1 <= seq_resync_anchors <= seq_resync_reports")
        if not (self.resync_window_ns > 0 and self.reorder_ps >= 0 and self.max_candidates >= 1):
            raise ConfigError("ingest: seq_resync_window_ms must be > 0, seq_reorder_ms >= 0")


class Verdict(enum.StrEnum):
    """What to do with a report; the value is the counter it lands in (accept: none)."""

    ACCEPT = "accept"
    STALE = "stale_seq"
    REPLAY = "seq_replay"
    OUTLIER = "seq_outlier"


@dataclass(frozen=True)
class Decision:
    """``verdict`` for the report offered; when it completed consistent evidence, ``resync``
    names the move (``seq_jump`` / ``seq_restart``) and ``adopted`` holds every report of that
    evidence, the offered one included, in arrival order, to be assembled now."""

    verdict: Verdict
    resync: str = ""
    adopted: tuple[AnchorReport, ...] = ()


@dataclass
class _Candidate:
    first_ns: int
    latest: int
    reports: list[AnchorReport] = field(default_factory=list)
    deliveries: set[int] = field(default_factory=set)


class SeqTracker:
    """The sequence line of one tag. ``offer`` each report of a blink not open nor closed.

    ``latest``: the line (None before the first report); ``line_rx_ps``: anchor-clock time of
    the report that last moved it forward. ``delivery`` identifies the datagram a report came in
    (reports of one datagram share it).
    """

    def __init__(self, policy: SeqPolicy) -> None:
        self.policy = policy
        self.latest: int | None = None
        self.line_rx_ps = 0
        self._candidates: list[_Candidate] = []

    def offer(self, report: AnchorReport, delivery: int, now_ns: int) -> Decision:
        p = self.policy
        if self.latest is None:
            self._move(report.seq, report.rx_ps)
            return Decision(Verdict.ACCEPT)
        d = seq_ahead(report.seq, self.latest)
        if -p.window <= d <= p.window:
            if d > 0:
                self._move(report.seq, report.rx_ps)
            elif report.rx_ps < self.line_rx_ps - p.reorder_ps:
                return Decision(Verdict.REPLAY)  # behind the line and old: replayed traffic
            return Decision(Verdict.ACCEPT)
        if -d <= p.restart_gap and d < 0:
            return Decision(Verdict.STALE)
        if report.rx_ps < self.line_rx_ps - p.reorder_ps:
            return Decision(Verdict.REPLAY)  # off the line and old: never evidence
        return self._evidence(report, delivery, now_ns)

    def pending_evidence(self) -> int:
        """Reports held as evidence now."""
        return sum(len(c.reports) for c in self._candidates)

    def _move(self, seq: int, rx_ps: int) -> None:
        self.latest = seq
        self.line_rx_ps = rx_ps

    def _evidence(self, report: AnchorReport, delivery: int, now_ns: int) -> Decision:
        p = self.policy
        self._candidates = [
            c for c in self._candidates if now_ns - c.first_ns <= p.resync_window_ns
        ]
        cand = next(
            (c for c in self._candidates if abs(seq_ahead(report.seq, c.latest)) <= p.window),
            None,
        )
        if cand is None:
            if len(self._candidates) >= p.max_candidates:
                self._candidates.pop(0)  # the oldest evidence set goes
            cand = _Candidate(first_ns=now_ns, latest=report.seq)
            self._candidates.append(cand)
        elif seq_ahead(report.seq, cand.latest) > 0:
            cand.latest = report.seq
        # At most resync_reports reports per anchor are kept: memory stays bounded and one
        # sender repeating itself can never fill the set (it needs other anchors to agree).
        if sum(r.anchor == report.anchor for r in cand.reports) < p.resync_reports:
            cand.reports.append(report)
            cand.deliveries.add(delivery)
        anchors = {r.anchor for r in cand.reports}
        if (
            len(cand.reports) >= p.resync_reports
            and len(anchors) >= p.resync_anchors
            and len(cand.deliveries) >= p.resync_anchors
        ):
            assert self.latest is not None
            kind = "seq_jump" if seq_ahead(cand.latest, self.latest) > 0 else "seq_restart"
            newest = max(cand.reports, key=lambda r: (seq_ahead(r.seq, cand.latest), r.rx_ps))
            self._move(cand.latest, newest.rx_ps)
            self._candidates.clear()
            return Decision(Verdict.OUTLIER, resync=kind, adopted=tuple(cand.reports))
        return Decision(Verdict.OUTLIER)
