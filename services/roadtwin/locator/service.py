"""The locator service: TdoaFrame of every tag -> TagFix, in vectorised micro-batches.

``main(site_config)`` subscribes ``roadtwin/<site>/uwb/*/tdoa``. The bus callback only enqueues
(a bounded queue: overflow is counted as ``dropped``, never silent). A worker thread takes every
pending frame at most once per ``[locator] batch_ms`` and hands the batch to
:class:`LocatorCore`, which

1. maps anchor ids to site positions (unknown anchor -> ``rejected_unknown_anchor``), refuses
   frames of another site and frames not newer than the tag's last one
   (``rejected_out_of_order`` / ``rejected_duplicate``);
2. solves every frame of >= 4 anchors with the snapshot solver (Chan / Taylor / C-T, paper
   sec. 2.2), one ``solve_snapshots`` call per frame size;
3. filters per tag in a :class:`TrackBank` (KF / MCKF, paper eq. 9-21), in rounds so that each
   bank call has unique tags, in time order, by the chain `roadtwin locate` uses
   (`TrackBank.epoch`): the KF loosely coupled on the snapshot fixes; the MCKF tightly coupled
   on frames of >= 6 anchors (robust snapshot check, per-anchor kernel), loosely on 4-5; both
   tightly on frames of 2-3 anchors;
4. returns one TagFix per emitted estimate (seq and t_ns of the frame).

One process hosts every tag of the site, or, sharded (``[locator] shard_index`` / ``shards`` /
``shard_tags``, :mod:`roadtwin.locator.shard`), the tags of its shard: it subscribes to those
tags' keys only, claims them with liveliness tokens, reports conflicting and unserved tags,
and takes over the next shard's where configured. The bank grows as tags appear. Overload:
the inbox sheds its oldest frame when full (``dropped``) and frames that waited longer than
``[locator] max_lag_ms`` (``shed_stale``); Health is then "degraded", reason "overloaded",
with the longest wait as ``lag_ms``. It runs in a
:class:`~roadtwin.services.ServiceLoop`: Health (all counters, the bank's gate counters as
``track.*`` and the bus's as ``bus.*``) on ``roadtwin/<site>/health/locator/<instance>`` every
``health_interval_s``; a ``get`` on ``roadtwin/<site>/tag/*/fix`` answers the latest fix of
each tag.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from roadtwin import keys
from roadtwin.constants import NS_PER_S
from roadtwin.errors import RoadtwinError
from roadtwin.geometry.gating import physically_plausible
from roadtwin.geometry.tdoa import frame_residual
from roadtwin.locator.chain import (
    MIN_SNAPSHOT_ANCHORS,
    FrameBatch,
    TagFilter,
    filter_frames,
    make_filter,
    rank_within,
    solve_frame_snapshots,
)
from roadtwin.locator.settings import LocatorSettings, settings_from_site
from roadtwin.locator.snapshot import SNAPSHOT_REASONS
from roadtwin.messages import TagFix, TdoaFrame
from roadtwin.services import (
    SYSTEM_CLOCK,
    WARM_HISTORY_S,
    AheadGuard,
    Clock,
    Counters,
    ServiceLoop,
    serve_batches,
)

if TYPE_CHECKING:  # pragma: no cover - typing only
    from roadtwin.config import SiteConfig

_log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]

SERVICE = "locator"
#: Upper-triangle indices of a 3x3 covariance, row by row: xx, xy, xz, yy, yz, zz (TagFix).
TRIU_ROWS, TRIU_COLS = np.triu_indices(3)
#: Flag of a fix from a tightly coupled update (the frame's TDOAs, not its snapshot fix).
FLAG_TIGHT = "tight"
#: Flag of a fix at which the tag's track (re)started: a snapshot, not yet filtered (a first
#: fix, or a restart after a silence, a jump or a lock-out; counted as track.track_restarts*).
FLAG_RESTART = "restart"

#: Counters of the service, all present from the start.
COUNTERS = (
    "frames_received",
    "frames_processed",
    "fixes_published",
    "dropped",
    "batches",
    "snapshot_fixes",
    "snapshot_failed",
    "rejected_site",
    "rejected_unknown_anchor",
    "rejected_out_of_order",
    "rejected_duplicate",
    "rejected_too_few_anchors",
    "rejected_physical_tdoa",
    "rejected_no_track",
    "rejected_no_fix",
    "rejected_superseded",
    "rejected_nonfinite",
    "rejected_future",
    "rejected_update_failed",
    "rejected_unexplained",
    "publish_errors",
    "batch_errors",
    "worker_errors",
    *(f"snapshot_{r}" for r in SNAPSHOT_REASONS[1:]),
)
#: Every frame received is accounted for exactly once: a fix published, or one of these.
#: (frames_received = fixes + the sum; `LocatorCore.unaccounted` checks it.)
FRAME_OUTCOMES = (
    "rejected_site", "rejected_future", "rejected_unknown_anchor", "rejected_duplicate",
    "rejected_out_of_order", "rejected_too_few_anchors", "rejected_no_fix", "rejected_no_track",
    "rejected_superseded", "rejected_update_failed", "rejected_nonfinite", "rejected_unexplained",
)  # fmt: skip
#: A rise of any of these since the last heartbeat makes the Health "degraded".
TROUBLE_COUNTERS = ("dropped", "publish_errors", "batch_errors", "worker_errors")


class LocatorCore:
    """Frames -> fixes for every tag of a site; no bus (tests drive it directly).

    clock_ns: this host's clock (Unix ns), injected, only to refuse frames dated more than
    max_ahead_s ahead of it. Not thread-safe: one worker calls :meth:`process`;
    :meth:`counters` may be read anywhere.
    """

    def __init__(self, settings: LocatorSettings, clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.settings = settings
        self._ahead = AheadGuard(settings.max_ahead_s, clock_ns)
        self._anchor_index = {a: i for i, a in enumerate(settings.anchor_ids)}
        self._pos = settings.anchor_positions_m
        self._tag_index: dict[str, int] = {}
        self._tags: list[str] = []
        self._last_t_ns = np.zeros(0, dtype=np.int64)
        self._t0_ns: int | None = None  # time origin of the bank (float seconds keep ns detail)
        #: the chain of roadtwin.locator.chain.decide_chain (an unsupported one raised in the
        #: settings); its filter is made at the first tag (a bank holds >= 1 tag)
        self.chain = settings.chain()
        self._bank: TagFilter | None = None
        self._counters = Counters(COUNTERS)
        self.count = self._counters.count

    # ---------------------------------------------------------------- counters

    def counters(self) -> dict[str, int]:
        out = self._counters.snapshot()
        if self._bank is not None:
            out.update({f"track.{k}": int(v) for k, v in self._bank.counters().items()})
        out["tags"] = len(self._tags)
        return out

    def _tag(self, tag: str) -> int:
        idx = self._tag_index.get(tag)
        if idx is None:
            idx = self._tag_index[tag] = len(self._tags)
            self._tags.append(tag)
            self._last_t_ns = np.append(self._last_t_ns, np.iinfo(np.int64).min)
            if not self.chain.filtered:
                pass
            elif self._bank is None:
                self._bank = make_filter(self.chain, 1, self.settings.track_options(),
                                         len(self._pos), getattr(self.settings.band, "roadway",
                                                                 None))  # fmt: skip
            else:
                self._bank.grow(len(self._tags))
        return idx

    def fixes_emitted(self) -> int:
        """Fixes returned by :meth:`process` so far (whether published or not)."""
        return self._counters.get("fixes_emitted")

    def unaccounted(self) -> int:
        """frames_received minus every outcome (FRAME_OUTCOMES and fixes): 0 unless a bug."""
        c = self.counters()
        return c["frames_received"] - self.fixes_emitted() - sum(c[k] for k in FRAME_OUTCOMES)

    def forget(self, tags: Sequence[str]) -> None:
        """Drop the tracks of these tags (they restart at their next fix): the recovery after
        an update failed in a way nothing confined, so a poisoned state cannot fail again."""
        if self._bank is None:
            return
        idx = [self._tag_index[t] for t in set(tags) if t in self._tag_index]
        self._bank.forget(np.array(idx, dtype=np.int_))

    # ---------------------------------------------------------------- one micro-batch

    def process(self, frames: Sequence[TdoaFrame]) -> list[TagFix]:
        """Locate a batch of frames (any tags, any order); returns the fixes by time, then tag."""
        s = self.settings
        self.count("batches")
        self.count("frames_received", len(frames))
        kept: list[TdoaFrame] = []
        limit_ns = self._ahead.limit_ns()
        for f in frames:
            if f.site != s.site:
                self.count("rejected_site")
            elif f.t_ns > limit_ns:  # before any watermark or track sees it
                self.count("rejected_future")
            elif f.anchor_a not in self._anchor_index or any(
                b not in self._anchor_index for b in f.anchor_b
            ):
                self.count("rejected_unknown_anchor")
            else:
                kept.append(f)
        if not kept:
            return []
        if self._t0_ns is None:
            self._t0_ns = min(f.t_ns for f in kept)
        tag = np.array([self._tag(f.tag) for f in kept], dtype=np.int_)
        t_ns = np.array([f.t_ns for f in kept], dtype=np.int64)

        # Order by tag, then time; a frame must be newer than its tag's previous one.
        order = np.lexsort((t_ns, tag))
        tag, t_ns = tag[order], t_ns[order]
        prev = self._last_t_ns[tag]
        same_tag = np.r_[False, tag[1:] == tag[:-1]]
        # newest time seen before each frame: the tag's last, or the previous frame of the batch
        prev = np.where(same_tag, np.maximum(prev, np.r_[np.iinfo(np.int64).min, t_ns[:-1]]), prev)
        dup = t_ns == prev
        late = t_ns < prev
        self.count("rejected_duplicate", int(dup.sum()))
        self.count("rejected_out_of_order", int(late.sum()))
        ok = ~(dup | late)
        order, tag, t_ns = order[ok], tag[ok], t_ns[ok]
        if order.size == 0:
            return []
        np.maximum.at(self._last_t_ns, tag, t_ns)
        batch = [kept[i] for i in order]
        self.count("frames_processed", len(batch))
        return self._locate(batch, tag, t_ns)

    def _arrays(
        self, batch: list[TdoaFrame]
    ) -> tuple[FloatArray, FloatArray, Any, IntArray, IntArray]:
        """Padded frames: anchors (N, M, 3) ref first, d (N, M-1), valid (N, M-1), m (N,),
        and the anchors' site indices (N, M).

        Missing slots repeat the reference anchor with d = 0, and are masked by ``valid``.
        """
        m_of = np.array([1 + len(f.anchor_b) for f in batch], dtype=np.int_)
        m_max = int(m_of.max())
        idx = np.zeros((len(batch), m_max), dtype=np.int_)
        d = np.zeros((len(batch), m_max - 1))
        for k, f in enumerate(batch):  # message -> index rows; all numerics below are batched
            row = [self._anchor_index[f.anchor_a], *(self._anchor_index[b] for b in f.anchor_b)]
            idx[k, : len(row)] = row
            idx[k, len(row) :] = row[0]
            d[k, : len(f.tdoa_m)] = f.tdoa_m
        valid = np.arange(m_max - 1)[None, :] < (m_of - 1)[:, None]
        # the physical gate before anything else, as `roadtwin locate` does: |d| <= |a - b| +
        # margin; an impossible TDOA (a gross outlier) leaves its frame, counted
        pos = self._pos
        ok = valid & physically_plausible(pos[idx[:, :1]], pos[idx[:, 1:]], d)
        bad = valid & ~ok
        if np.any(bad):
            self.count("rejected_physical_tdoa", int(bad.sum()))
            keep_first = np.argsort(~ok, axis=1, kind="stable")  # kept TDOAs first, in order
            idx[:, 1:] = np.take_along_axis(idx[:, 1:], keep_first, axis=1)
            d = np.take_along_axis(d, keep_first, axis=1)
            m_of = ok.sum(axis=1) + 1
            valid = np.arange(m_max - 1)[None, :] < (m_of - 1)[:, None]
            idx[:, 1:] = np.where(valid, idx[:, 1:], idx[:, :1])
            d = np.where(valid, d, 0.0)
        return pos[idx], d, valid, m_of, idx

    def _count_outcomes(self, res: Any, have: NDArray[np.bool_]) -> None:
        """Every frame the filter did not emit is counted once (FRAME_OUTCOMES)."""
        self.count("rejected_update_failed", int(res.failed.sum()))
        self.count("rejected_unexplained", int(res.refused.sum()))
        rest = ~res.emitted & ~res.failed & ~res.refused
        self.count("rejected_no_track", int(np.count_nonzero(rest & ~have)))
        # a frame older than its track's state (its tag restarted in between): superseded
        self.count("rejected_superseded", int(np.count_nonzero(rest & have)))

    def _locate(
        self, batch: list[TdoaFrame], tag: IntArray, t_ns: NDArray[np.int64]
    ) -> list[TagFix]:
        s = self.settings
        anchors, d, valid, m_of, anchor_idx = self._arrays(batch)
        n = len(batch)
        assert self._t0_ns is not None
        t_s = (t_ns - self._t0_ns) / NS_PER_S
        snap_pos, snap_cov, have, why = solve_frame_snapshots(
            anchors, d, m_of, s.solver, s.sigma_toa_m, s.max_gdop, s.band
        )
        for code in np.unique(why[why > 0]):
            self.count(f"snapshot_{SNAPSHOT_REASONS[code]}", int(np.sum(why == code)))
        big = m_of >= MIN_SNAPSHOT_ANCHORS
        self.count("snapshot_fixes", int(have.sum()))
        self.count("snapshot_failed", int(np.count_nonzero(big & ~have)))
        if self._bank is None:  # filter "none": the snapshot fixes themselves
            out_pos, out_cov, emitted = snap_pos, snap_cov, have
            tight = restarted = np.zeros(n, dtype=bool)
            self.count("rejected_too_few_anchors", int(np.count_nonzero(~big)))
            self.count("rejected_no_fix", int(np.count_nonzero(big & ~have)))
        else:
            # Round r holds the r-th frame of each tag (batch sorted by tag, time): unique tags.
            frames = FrameBatch(tag, t_s, anchors, d, valid, anchor_idx, snap_pos, snap_cov, have)
            res = filter_frames(self._bank, frames, rank_within(tag))
            out_pos, out_cov, emitted = res.pos, res.cov, res.emitted
            tight, restarted = res.from_tdoa, res.restarted
            self._count_outcomes(res, have)

        # RMS TDOA residual at the published position: sqrt(mean_i (d_i - h_i(p))^2) (eq. 6).
        safe = np.where(np.isfinite(out_pos), out_pos, 0.0)
        _, res, _ = frame_residual(safe, anchors, d)
        res = np.where(valid, res, 0.0)
        rms = np.sqrt(np.sum(res**2, axis=-1) / np.maximum(valid.sum(axis=-1), 1))
        cov = 0.5 * (out_cov + np.swapaxes(out_cov, -1, -2))  # symmetrise before taking a triangle
        tri = cov[:, TRIU_ROWS, TRIU_COLS]  # (N, 6): xx, xy, xz, yy, yz, zz
        finite = (
            np.all(np.isfinite(out_pos), axis=-1)
            & np.all(np.isfinite(tri), axis=-1)
            & np.isfinite(rms)
            & np.all(tri[:, [0, 3, 5]] >= 0, axis=-1)
        )
        self.count("rejected_nonfinite", int(np.count_nonzero(emitted & ~finite)))
        emit = np.flatnonzero(emitted & finite)
        out = []
        for k in emit:
            f = batch[k]
            out.append(
                TagFix(
                    site=s.site,
                    tag=f.tag,
                    seq=f.seq,
                    t_ns=f.t_ns,
                    x_m=float(out_pos[k, 0]),
                    y_m=float(out_pos[k, 1]),
                    z_m=float(out_pos[k, 2]),
                    cov_m2=[float(v) for v in tri[k]],
                    solver=s.solver,
                    filter=s.filter,
                    n_anchors=int(m_of[k]),
                    residual_m=float(rms[k]),
                    flags=[FLAG_RESTART] if restarted[k] else ([FLAG_TIGHT] if tight[k] else []),
                )
            )
        out.sort(key=lambda fix: (fix.t_ns, fix.tag))  # time order, ties by tag id
        self.count("fixes_emitted", len(out))
        return out


# -------------------------------------------------------------------- the service


def handle_batch(core: LocatorCore, loop: ServiceLoop, batch: list[TdoaFrame]) -> None:
    """One micro-batch: locate, publish; a failed batch is counted and its tags' tracks
    restart (a poisoned state cannot fail again), and the service serves on."""
    try:
        fixes = core.process(batch)
    except RoadtwinError as exc:  # bad input the checks did not catch: count, log, serve on
        core.count("batch_errors")
        _log.warning("%s: batch of %d frames failed: %s", SERVICE, len(batch), exc)
        core.forget([f.tag for f in batch])
        return
    except Exception:  # a bug: say where, restart the tracks it touched, serve on
        core.count("worker_errors")
        _log.exception("%s: batch of %d frames raised; their tags' tracks restart",
                       SERVICE, len(batch))  # fmt: skip
        core.forget([f.tag for f in batch])
        return
    loop.publish_all(fixes, core.count, "fixes_published")


def trouble_status(now: dict[str, int], last: dict[str, int]) -> str:
    """"degraded" when a TROUBLE_COUNTERS rose since the last heartbeat, else "ok"."""
    return "degraded" if any(now[c] > last[c] for c in TROUBLE_COUNTERS) else "ok"


def main(
    site: SiteConfig,
    *,
    stop: threading.Event | None = None,
    ready: Callable[[LocatorCore], None] | None = None,
    clock: Clock | None = None,
) -> int:
    """Run the locator until SIGINT/SIGTERM (or ``stop``); returns 0, or EXIT_WORKER_FAILED.

    ready: called with the LocatorCore once subscribed (tests read its counters).
    """
    from roadtwin.locator.shard import ShardWatch, locator_plan

    settings = settings_from_site(site)
    clock = clock if clock is not None else SYSTEM_CLOCK
    core = LocatorCore(settings, clock.time_ns)
    plan = locator_plan(site)
    watch: list[ShardWatch] = []
    inboxes: list[Any] = []
    overload = {"shed_stale": 0, "overloaded": 0, "lag_ms": 0}

    def counters() -> dict[str, int]:
        out = {**core.counters(), **overload}
        if watch:
            out.update(watch[0].counters())
        return out

    loop = ServiceLoop(SERVICE, settings.site, settings.instance, counters=counters,
                       health_interval_s=settings.health_interval_s, stop=stop, clock=clock,
                       metrics=site.metrics)  # fmt: skip

    def status(now: dict[str, int], last: dict[str, int]) -> str:
        if inboxes:
            overload["lag_ms"] = int(inboxes[0].pop_lag_s() * 1000)
        loop.beat.reason = ""
        if now.get("shed_stale", 0) > last.get("shed_stale", 0) or now["dropped"] > last["dropped"]:
            overload["overloaded"] += 1
            loop.beat.reason = "overloaded"
            return "degraded"
        why = watch[0].trouble() if watch else ""
        if why:
            loop.beat.reason = why
            return "degraded"
        return trouble_status(now, last)

    def connected(inbox: Any) -> None:
        inboxes.append(inbox)
        if plan is None or loop.bus is None:
            return
        w = ShardWatch(plan, settings.site, settings.instance, loop.bus,
                       lambda tag: loop.subscribe(keys.tdoa_key(settings.site, tag), inbox,
                                                  [TdoaFrame]),
                       loop.stop, _log)  # fmt: skip
        watch.append(w)
        w.start()

    def stale(n: int) -> None:
        overload["shed_stale"] += n

    sources = None
    if plan is not None:
        sources = [keys.tdoa_key(settings.site, t) for t in sorted(plan.own)]
        _log.info("%s: shard %d of %d: %d tags%s", SERVICE, plan.index, plan.n, len(plan.own),
                  f", takes over {len(plan.takeover)}" if plan.takeover else "")  # fmt: skip
    _log.info("%s: solver=%s filter=%s batch_ms=%s", SERVICE, settings.solver, settings.filter,
              settings.batch_ms)  # fmt: skip
    return serve_batches(
        loop, site.bus, source=keys.kind_wildcard(settings.site, keys.KIND_TDOA),
        msg_type=TdoaFrame, output=keys.kind_wildcard(settings.site, keys.KIND_FIX),
        handle=lambda batch: handle_batch(core, loop, batch), queue_size=settings.queue_size,
        on_drop=lambda: core.count("dropped"), period_s=settings.batch_ms / 1000.0,
        status=status, ready=None if ready is None else lambda: ready(core),
        shed_oldest=True, max_wait_s=site.locator.max_lag_ms / 1000.0, on_stale=stale,
        sources=sources, on_connected=connected,
        warm_s=WARM_HISTORY_S,  # a restart recovers its input (issue 22)
    )  # fmt: skip


if __name__ == "__main__":  # python -m roadtwin.locator.service [SITE.toml]
    import sys

    from roadtwin.services import run_service

    sys.exit(run_service(SERVICE, sys.argv[1] if len(sys.argv) > 1 else None))
