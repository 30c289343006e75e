"""Which filter chain runs, decided in one place, and the frame steps every caller shares.

`decide_chain` (roadtwin.chains, with its table CHAIN_TABLE) is the one decision of which chain
runs: `roadtwin locate` (locator/batch.py), the locator service (locator/service.py) and the
site file's reader all call it, and a combination it does not list is an error (ConfigError),
never a silent fallback. Its names are re-exported here for the locator's modules.

`TagFilter` is the small protocol of a chain over many tags: start, update with frames (one
per tag), update with a window of pairs, predict, counters. `make_filter` gives the
implementation of a chain; `solve_frame_snapshots` and `filter_frames` are the two frame steps
(snapshot fixes per frame size, then the filter in rounds of unique tags) that the live and the
offline path run alike.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
from numpy.typing import NDArray

from roadtwin.chains import (  # noqa: F401  the decision, re-exported for the locator's callers
    CHAIN_TABLE,
    COUPLINGS,
    INPUTS,
    Chain,
    decide_chain,
    resolve_coupling,
)
from roadtwin.errors import ConfigError
from roadtwin.geometry.roadway import Roadway
from roadtwin.locator.snapshot import RoadwayGate, SiteBand, solve_snapshots

if TYPE_CHECKING:  # imported where a filter is made: the unfiltered chains run without it
    from roadtwin.locator.tracking import TrackOptions

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]
BoolArray = NDArray[np.bool_]

#: A snapshot fix needs 3 independent TDOAs: a reference anchor and 3 others.
MIN_SNAPSHOT_ANCHORS = 4


@dataclass(frozen=True, eq=False)
class FrameBatch:
    """Synchronous frames, one per tag of a round or any: tag (K,), t_s (K,), anchors (K, M, 3)
    reference first, tdoa_m and valid (K, M-1), anchor_idx (K, M) the site index of each
    column, and their snapshot fixes pos (K, 3), cov (K, 3, 3) where have_fix (K,)."""

    tag: IntArray
    t_s: FloatArray
    anchors: FloatArray
    tdoa_m: FloatArray
    valid: BoolArray
    anchor_idx: IntArray
    pos: FloatArray
    cov: FloatArray
    have_fix: BoolArray

    def take(self, sel: IntArray) -> FrameBatch:
        return FrameBatch(*(getattr(self, f)[sel] for f in _FRAME_FIELDS))


_FRAME_FIELDS = ("tag", "t_s", "anchors", "tdoa_m", "valid", "anchor_idx", "pos", "cov",
                 "have_fix")  # fmt: skip


@dataclass(frozen=True, eq=False)
class FrameResult:
    """What the filter made of frames: pos, cov where emitted; from_tdoa: a TDOA (tight or bank)
    update; restarted: the track (re)started at this frame; failed: its update raised and was
    confined; refused: the mode bank refused it as unexplained."""

    pos: FloatArray
    cov: FloatArray
    emitted: BoolArray
    from_tdoa: BoolArray
    restarted: BoolArray
    failed: BoolArray
    refused: BoolArray


class TagFilter(Protocol):
    """A chain over many tags; every call takes unique tag indices (one epoch per tag)."""

    chain: Chain

    def start(self, idx: IntArray, t_s: FloatArray, pos: FloatArray, cov: FloatArray) -> None: ...

    def update_frames(self, frames: FrameBatch) -> FrameResult: ...

    def update_window(
        self, idx: IntArray, t_s: FloatArray, t_pair: FloatArray, anchor_a: FloatArray,
        anchor_b: FloatArray, tdoa_m: FloatArray, valid: BoolArray, seed_pos: FloatArray,
        n_anchors: IntArray,
    ) -> tuple[FloatArray, FloatArray, BoolArray]: ...  # fmt: skip

    def predict(self, idx: IntArray, t_s: FloatArray) -> tuple[FloatArray, FloatArray]: ...

    def counters(self) -> dict[str, int]: ...

    def grow(self, n_tags: int) -> None: ...

    def forget(self, idx: IntArray) -> None: ...


class _BankFilter:
    """The chains that share the per-tag TrackBank (its state, lock-out and restart logic)."""

    def __init__(self, chain: Chain, n_tags: int, options: TrackOptions, n_anchors: int,
                 roadway: Roadway | None = None) -> None:  # fmt: skip
        from roadtwin.locator.tracking import TrackBank

        self.chain = chain
        self.bank = TrackBank(n_tags, chain.track_options(options), n_anchors)
        self.bank.roadway = roadway  # tracks stay inside the site's roadway (issue 20)

    def start(self, idx: IntArray, t_s: FloatArray, pos: FloatArray, cov: FloatArray) -> None:
        self.bank.start(idx, t_s, pos, cov)

    def update_frames(self, frames: FrameBatch) -> FrameResult:
        f, bank = frames, self.bank
        p, c, e, from_tdoa, failed = bank.epoch_isolated(
            f.tag, f.t_s, f.anchors, f.tdoa_m, f.valid, f.pos, f.cov, f.have_fix,
            self.chain.tight, f.anchor_idx if self.chain.modes else None,
        )  # fmt: skip
        restarted = e & bank.restarted_at(f.tag, f.t_s)
        refused = ~e & ~failed & bank.refused_at(f.tag, f.t_s)
        return FrameResult(p, c, e, from_tdoa, restarted, failed, refused)

    def update_window(
        self, idx: IntArray, t_s: FloatArray, t_pair: FloatArray, anchor_a: FloatArray,
        anchor_b: FloatArray, tdoa_m: FloatArray, valid: BoolArray, seed_pos: FloatArray,
        n_anchors: IntArray,
    ) -> tuple[FloatArray, FloatArray, BoolArray]:  # fmt: skip
        if self.chain.coupling != "pairs":
            raise ConfigError(f"chain {self.chain.name} takes synchronous frames, not pairs")
        return self.bank.windows(idx, t_s, t_pair, anchor_a, anchor_b, tdoa_m, valid, seed_pos,
                                 n_anchors)  # fmt: skip

    def predict(self, idx: IntArray, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        return self.bank.predict(idx, t_s)

    def counters(self) -> dict[str, int]:
        return self.bank.counters()

    def grow(self, n_tags: int) -> None:
        self.bank.grow(n_tags)

    def forget(self, idx: IntArray) -> None:
        self.bank.started[idx] = False


class LooseFilter(_BankFilter):
    """The paper's chain: a snapshot C-T fix per frame, filtered by KF or MCKF (H = [I 0])."""


class TightFilter(_BankFilter):
    """EKF / MC-EKF on the TDOAs of frames of >= 6 anchors (judged by a robust snapshot), the
    loose update below; frames of 2-3 anchors update tightly."""


class ModesFilter(_BankFilter):
    """The NLOS mode bank: per-link clear/obstructed hypotheses with link bias states."""


class PairsFilter(_BankFilter):
    """Asynchronous pairs: windows of a ring of pairs, one joint motion-compensated update."""

    def update_frames(self, frames: FrameBatch) -> FrameResult:
        raise ConfigError(f"chain {self.chain.name} takes asynchronous pairs, not frames")


_FILTERS: dict[str, type[_BankFilter]] = {
    "loose": LooseFilter, "tight": TightFilter, "modes": ModesFilter, "pairs": PairsFilter,
}  # fmt: skip


def make_filter(chain: Chain, n_tags: int, options: TrackOptions, n_anchors: int,
                roadway: Roadway | None = None) -> TagFilter:  # fmt: skip
    """The implementation of a chain (not for the unfiltered ones: "snapshot", "windows");
    roadway: the site's roadway model, if any (TrackBank.roadway)."""
    cls = _FILTERS.get(chain.coupling)
    if cls is None:
        raise ConfigError(f"chain {chain.name} has no filter to make")
    return cls(chain, n_tags, options, n_anchors, roadway)


def solve_frame_snapshots(
    anchors: FloatArray, d: FloatArray, m_of: IntArray, solver: str, sigma_toa_m: float,
    max_gdop: float, band: SiteBand | RoadwayGate | None,
) -> tuple[FloatArray, FloatArray, BoolArray, NDArray[np.int8]]:  # fmt: skip
    """Snapshot fixes of padded frames (anchors (E, M, 3), d (E, M-1), m_of (E,) anchors per
    frame), one solve_snapshots call per frame size of >= MIN_SNAPSHOT_ANCHORS:
    (pos, cov, have_fix, reason (SNAPSHOT_REASONS code; 0 for frames too small to solve))."""
    E = m_of.size
    pos = np.full((E, 3), np.nan)
    cov = np.full((E, 3, 3), np.nan)
    have = np.zeros(E, dtype=bool)
    why = np.zeros(E, dtype=np.int8)
    for m in np.unique(m_of[m_of >= MIN_SNAPSHOT_ANCHORS]):
        sel = np.flatnonzero(m_of == m)
        pos[sel], cov[sel], have[sel], why[sel] = solve_snapshots(
            anchors[sel, :m], d[sel, : m - 1], solver, sigma_toa_m, max_gdop, band
        )
    return pos, cov, have, why


def rank_within(group: IntArray) -> IntArray:
    """k for the k-th element of each group (input sorted by group): the filter round."""
    if group.size == 0:
        return group.copy()
    starts = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
    size = np.diff(np.append(starts, group.size))
    return np.arange(group.size) - np.repeat(starts, size)


def filter_frames(
    tf: TagFilter, frames: FrameBatch, rounds: IntArray,
    progress: Callable[[int], None] | None = None,
) -> FrameResult:  # fmt: skip
    """Frames through the filter in rounds (rounds (K,): round r holds at most one frame of a
    tag, in time order), round after round: the live micro-batch and the offline input alike.
    progress(frames done) after each round."""
    K = frames.tag.size
    pos = np.full((K, 3), np.nan)
    cov = np.full((K, 3, 3), np.nan)
    masks = {k: np.zeros(K, dtype=bool) for k in ("emitted", "from_tdoa", "restarted", "failed",
                                                   "refused")}  # fmt: skip
    order = np.argsort(rounds, kind="stable")
    n_rounds = int(rounds.max()) + 1 if K else 0
    bounds = np.searchsorted(rounds[order], np.arange(n_rounds + 1))
    for r in range(n_rounds):
        sel = order[bounds[r] : bounds[r + 1]]
        res = tf.update_frames(frames.take(sel))
        pos[sel], cov[sel] = res.pos, res.cov
        for k, m in masks.items():
            m[sel] = getattr(res, k)
        if progress is not None:
            progress(int(bounds[r + 1]))
    return FrameResult(pos, cov, **masks)
