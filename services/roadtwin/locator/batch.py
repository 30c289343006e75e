"""Offline `roadtwin locate`: TDOA rows -> tag fixes.

Synchronous input (the rows of one blink share t and the reference anchor_a) is solved per blink
with the chosen snapshot solver, vectorised over every blink of every tag, then filtered per tag
(KF loosely coupled, as in the paper; MCKF tightly coupled on frames of >= 6 anchors, loosely on
smaller ones). Blinks heard by fewer than 4 anchors cannot give a snapshot fix; the filter still
uses them tightly. Asynchronous input (single pairs at their own instants) is cut into windows
of a ring of pairs: each window is solved robustly (the output with --filter none; the track's
start and lock-out check otherwise) and applied as one joint, motion-compensated update.
Without --sigma-toa the TOA noise is estimated from the data (roadtwin.geometry.noise).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from roadtwin.config import FILTERS, OFFLINE_SIGMA_TOA_M, OFFLINE_TAG, SOLVERS, LocatorConfig
from roadtwin.errors import InputError
from roadtwin.formats import AnchorSet, TdoaTable, read_anchors, read_tdoa_csv, write_csv
from roadtwin.geometry.gating import physically_plausible
from roadtwin.geometry.noise import sigma_from_fix_jitter, sigma_from_residuals
from roadtwin.geometry.robust import robust_fix, robust_pairs_fix
from roadtwin.geometry.taylor import taylor_pairs
from roadtwin.locator.chain import (
    COUPLINGS,
    Chain,
    FrameBatch,
    TagFilter,
    decide_chain,
    filter_frames,
    make_filter,
    rank_within,
    solve_frame_snapshots,
)
from roadtwin.locator.snapshot import (  # noqa: F401 (re-exported: evaluate, tests)
    DEFAULT_MAX_GDOP,
    SNAP_DEGENERATE,
    SNAP_ILL_CONDITIONED,
    SNAP_NO_SOLUTION,
    SNAP_OK,
    SNAPSHOT_REASONS,
    SiteBand,
    site_band,
    solve_snapshots,
)
from roadtwin.progress import Progress
from roadtwin.tdoa_frames import Frames, group_frames

if TYPE_CHECKING:  # the filters' modules load where a filter runs (--filter none needs none)
    from roadtwin.locator.tracking import TrackOptions

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]

MODES = ("auto", "sync", "async")

#: Auto mode calls the input synchronous when at least this share of rows sits in blinks of
#: >= 2 TDOAs sharing one reference anchor (asynchronous input has one pair per instant; real
#: synchronous logs lose a few anchors per blink).
SYNC_ROW_SHARE = 0.5
#: Asynchronous initialisation / windowed solving: a window collects pairs until they touch at
#: least this many anchors and hold at least this many pairs (3-D needs 3 independent TDOAs).
WINDOW_MIN_ANCHORS = 4
WINDOW_MIN_PAIRS = 4
#: ... or until it is this long (s); a tag moving 1 m/s moves 10 cm in a 0.1 s window.
WINDOW_MAX_S = 0.1
#: Tracking from pairs checks its track against windows of at least this many pairs (a ring of
#: 8 anchors once round), solved robustly; a fit counts when this many pairs agree with it.
ROBUST_WINDOW_MIN_PAIRS = 8
ROBUST_WINDOW_MIN_INLIERS = 6
#: A window of pairs is one joint, motion-compensated update when it spans at most this (s): a
#: ring of 8 anchors at 100 blinks/s takes 0.08-0.15 s. Slower streams go one instant at a time (the
#: constant-velocity model over 0.8 s of a 10 Hz ring drove the paper lab's KF 2.5 m off).
JOINT_MAX_SPAN_S = 0.25
#: Estimating the TOA noise of asynchronous input re-solves the windows with the new estimate
#: at most this many times, stopping once it changes by less than SIGMA_SETTLED (relative).
SIGMA_REFITS = 3
SIGMA_SETTLED = 0.1
#: The per-link noise estimate of synchronous input uses frames of at least this many anchors
#: (p and the offset beta take 4), at most SIGMA_MAX_FRAMES of them spread over the input.
SIGMA_FRAME_MIN_ANCHORS = 6
SIGMA_MAX_FRAMES = 5000
#: A window whose weighted GN did not converge, or whose RMS residual is this many TOA sigmas,
#: does not start a track.
WINDOW_MAX_RMS_SIGMAS = 6.0

FIX_COLUMNS_OUT = ("t", "tag", "x", "y", "z", "std_x_m", "std_y_m", "std_z_m", "n_anchors")


#: The [locator] defaults: `roadtwin locate` solves and filters like the service unless told.
_LOC = LocatorConfig()


@dataclass(frozen=True)
class LocateOptions:
    """Options of `roadtwin locate`; a None takes the default of roadtwin.config: sigma_toa_m
    estimated from the data (starting at OFFLINE_SIGMA_TOA_M), mckf_sigma of [locator], the
    process noise and start velocity of the OFFLINE_TAG preset."""

    solver: str = _LOC.solver
    filter: str = _LOC.filter
    sigma_toa_m: float | None = None
    mckf_sigma: float | None = None
    accel_psd_m2ps3: float | None = None
    speed_sigma_mps: float | None = None
    mode: str = "auto"
    coupling: str = "auto"
    #: Snapshot fixes this far outside the anchors' band (across the site x axis, in height)
    #: are refused, as by the live locator ([locator] site_margin_m; 0 = no gate).
    site_margin_m: float = _LOC.site_margin_m
    #: Snapshot fixes of a GDOP above this are refused, as by the live locator ([locator]).
    max_gdop: float = _LOC.max_gdop
    #: auto coupling runs the NLOS mode bank for the MCKF, as [locator] nlos_modes.
    nlos_modes: bool = _LOC.nlos_modes

    def chain(self, input_kind: str = "sync") -> Chain:
        """The chain that runs (roadtwin.locator.chain.decide_chain, as the service's): on
        frames "loose" is the paper's chain, "tight" the TDOA update on frames of >= 6
        anchors, "modes" the NLOS mode bank; auto: modes for the MCKF, loose for the KF.
        Measured MCKF/KF on the paper lab NLOS: tight 1.01-1.07, modes 0.12-0.16."""
        return decide_chain(self.filter, self.coupling, input_kind, self.nlos_modes)

    def coupling_for_filter(self) -> str:
        """The coupling of synchronous frames that `chain` resolves auto to."""
        c = self.chain("sync").coupling
        return "loose" if c == "none" else c

    def track_options(self, input_kind: str = "sync") -> TrackOptions:
        from roadtwin.locator.tracking import TrackOptions

        opts = TrackOptions(
            filter=self.filter,
            sigma_toa_m=self.sigma_toa(),
            mckf_sigma=self.kernel_sigma(),
            accel_psd_m2ps3=(
                self.accel_psd_m2ps3
                if self.accel_psd_m2ps3 is not None
                else OFFLINE_TAG.accel_psd_m2ps3
            ),
            speed_sigma_mps=(
                self.speed_sigma_mps
                if self.speed_sigma_mps is not None
                else OFFLINE_TAG.speed_sigma_mps
            ),
        )
        chain = self.chain(input_kind)
        return chain.track_options(opts) if chain.filtered else opts

    def sigma_toa(self) -> float:
        return self.sigma_toa_m if self.sigma_toa_m is not None else OFFLINE_SIGMA_TOA_M

    def kernel_sigma(self) -> float:
        return self.mckf_sigma if self.mckf_sigma is not None else _LOC.mckf_sigma

    def validate(self) -> None:
        for name, value, allowed in (
            ("--solver", self.solver, SOLVERS),
            ("--filter", self.filter, FILTERS),
            ("--mode", self.mode, MODES),
            ("--coupling", self.coupling, COUPLINGS),
        ):
            if value not in allowed:
                raise InputError(name, f"unknown value {value!r}; use one of {', '.join(allowed)}")
        for name, value in (
            ("--sigma-toa", self.sigma_toa_m),
            ("--mckf-sigma", self.mckf_sigma),
            ("max_gdop", self.max_gdop),
            ("--accel-psd-m2ps3", self.accel_psd_m2ps3),
            ("--speed-sigma", self.speed_sigma_mps),
        ):
            if value is not None and not (np.isfinite(value) and value > 0):
                raise InputError(name, f"must be a positive number, got {value}")


@dataclass
class Fixes:
    """Located fixes as columns (sorted by tag, then time)."""

    t_s: FloatArray
    tag: NDArray[np.str_]
    pos_m: FloatArray
    cov_m2: FloatArray
    n_anchors: IntArray
    counters: dict[str, int] = field(default_factory=dict)
    mode: str = "sync"
    #: TOA noise the locator weighted with (m), and whether it was estimated from the data
    sigma_toa_m: float = float("nan")
    sigma_estimated: bool = False

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


def _drop_implausible(table: TdoaTable, anchors: AnchorSet) -> tuple[TdoaTable, int]:
    """Physical gate before anything else: |d_ab| <= |a - b| + margin (triangle inequality)."""
    pos = anchors.positions_m
    ok = physically_plausible(pos[table.anchor_a], pos[table.anchor_b], table.tdoa_m)
    if np.all(ok):
        return table, 0
    return (
        TdoaTable(
            t_s=table.t_s[ok],
            tag=table.tag[ok],
            anchor_a=table.anchor_a[ok],
            anchor_b=table.anchor_b[ok],
            tdoa_m=table.tdoa_m[ok],
        ),
        int(np.count_nonzero(~ok)),
    )


def _sigma_per_link(
    frames: Frames, pos: FloatArray, have_fix: NDArray[np.bool_], sigma_jitter: float,
    opts: LocateOptions,
) -> float:  # fmt: skip
    """Refine the fix-jitter estimate with per-link residuals of robust TOA-domain fits of the
    frames heard by >= SIGMA_FRAME_MIN_ANCHORS anchors (roadtwin.geometry.noise); the jitter
    estimate stands where there are none (4-anchor sites)."""
    m_of = frames.n_tdoa + 1
    sel = np.flatnonzero(have_fix & (m_of >= SIGMA_FRAME_MIN_ANCHORS))
    if sel.size == 0:
        return sigma_jitter
    sel = sel[np.linspace(0, sel.size - 1, min(sel.size, SIGMA_MAX_FRAMES)).astype(int)]
    kernel = opts.kernel_sigma()
    anc, d, v = frames.anchors[sel], frames.d[sel], frames.valid[sel]
    rf = robust_fix(anc, d, v, pos[sel][:, None, :], sigma_jitter, kernel)
    rho = np.concatenate([np.zeros((sel.size, 1)), d], axis=1)  # rho_0 = 0, rho_i = d_i
    used = np.concatenate([np.ones((sel.size, 1), bool), v], axis=1) & rf.ok[:, None]
    r = np.where(used, rho - np.linalg.norm(rf.pos[:, None, :] - anc, axis=-1), np.nan)
    w = np.where(used, rf.weights, 0.0)
    beta = np.nansum(w * r, axis=1, keepdims=True) / np.maximum(
        w.sum(axis=1, keepdims=True), 1e-300
    )
    e = r - beta  # the fit's own offset (its weighted mean): a median would zero two residuals
    est, _ = sigma_from_residuals(e[used], float(used.sum(axis=1)[rf.ok].mean()), 4.0)
    return est if np.isfinite(est) else sigma_jitter


def locate_sync(
    frames: Frames, tag_names: NDArray[np.str_], opts: LocateOptions, progress: Progress | None,
    n_anchors: int = 0, band: SiteBand | None = None,
) -> Fixes:  # fmt: skip
    E = frames.tag.size
    m_of = frames.n_tdoa + 1
    pos, cov, have_fix, reason = solve_frame_snapshots(
        frames.anchors, frames.d, m_of, opts.solver, opts.sigma_toa(), opts.max_gdop, band
    )
    counters = {
        "frames": E,
        "snapshot_fixes": int(have_fix.sum()),
        "partial_frames": int(np.count_nonzero(m_of < 4)),
    }
    for code, name in enumerate(SNAPSHOT_REASONS[1:], start=1):
        counters[f"snapshot_{name}"] = int(np.count_nonzero(reason == code))
    estimated = False
    if opts.sigma_toa_m is None:
        # the TOA noise from the snapshot fixes' jitter (roadtwin.geometry.noise); the C-T fix
        # does not depend on the scale of Q, its covariance scales with it
        sel = np.flatnonzero(have_fix)
        est, _ = sigma_from_fix_jitter(frames.tag[sel], frames.t_s[sel], pos[sel], cov[sel],
                                       opts.sigma_toa())  # fmt: skip
        if np.isfinite(est):
            est = _sigma_per_link(frames, pos, have_fix, est, opts)
            cov *= (est / opts.sigma_toa()) ** 2
            opts = replace(opts, sigma_toa_m=est)
            estimated = True
    if not opts.chain("sync").filtered:
        keep = have_fix
        return Fixes(frames.t_s[keep], tag_names[frames.tag[keep]], pos[keep], cov[keep],
                     m_of[keep], counters, sigma_toa_m=opts.sigma_toa(),
                     sigma_estimated=estimated)  # fmt: skip

    chain = opts.chain("sync")
    # a RoadwayGate's roadway: tracks stay inside it
    tf = make_filter(chain, len(tag_names), opts.track_options("sync"), n_anchors,
                     getattr(band, "roadway", None))  # fmt: skip
    fb = FrameBatch(frames.tag, frames.t_s, frames.anchors, frames.d, frames.valid,
                    frames.anchor_idx, pos, cov, have_fix)  # fmt: skip
    res = filter_frames(tf, fb, rank_within(frames.tag),
                        None if progress is None else progress.update)  # fmt: skip
    out_pos, out_cov, emitted = res.pos, res.cov, res.emitted
    counters.update(tf.counters())
    counters["update_failed"] = int(res.failed.sum())
    keep = emitted
    return Fixes(frames.t_s[keep], tag_names[frames.tag[keep]], out_pos[keep], out_cov[keep],
                 m_of[keep], counters, sigma_toa_m=opts.sigma_toa(),
                 sigma_estimated=estimated)  # fmt: skip


def _windows(
    t: FloatArray, a: IntArray, b: IntArray, min_pairs: int = WINDOW_MIN_PAIRS
) -> IntArray:
    """Window id per row of one tag's time-sorted pairs (see WINDOW_* constants)."""
    wid = np.empty(t.size, dtype=np.int_)
    w, start, seen, n = 0, 0, set(), 0
    for k in range(t.size):
        if n and (t[k] - t[start] > WINDOW_MAX_S) and (len(seen) >= WINDOW_MIN_ANCHORS
                                                       and n >= min_pairs):  # fmt: skip
            w, start, seen, n = w + 1, k, set(), 0
        wid[k] = w
        seen.update((int(a[k]), int(b[k])))
        n += 1
        if len(seen) >= WINDOW_MIN_ANCHORS and n >= min_pairs and t[k] - t[start] > 0:
            # close as soon as the window can give a fix and the next row is a new instant
            if k + 1 < t.size and t[k + 1] != t[k]:
                w, start, seen, n = w + 1, k + 1, set(), 0
    return wid


def solve_windows(
    t: FloatArray, a: IntArray, b: IntArray, d: FloatArray, positions: FloatArray, sigma: float,
    min_pairs: int = WINDOW_MIN_PAIRS, robust: bool = False, kernel_sigma: float = _LOC.mckf_sigma,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_], IntArray]:  # fmt: skip
    """Windowed weighted GN over one tag's pairs: (t_mid, t_end, pos, cov, ok, n_anchors).

    Pairs of different instants are independent: Q = 2 s^2 I. Windows are grouped by pair count
    so each group is one vectorised taylor_pairs call seeded at the anchors' centroid.
    robust: windows of >= ROBUST_WINDOW_MIN_PAIRS pairs are re-solved by the correntropy
    M-estimator (roadtwin.geometry.robust.robust_pairs_fix) seeded at the GN fix, and kept when
    enough pairs agree (ROBUST_WINDOW_MIN_INLIERS): an obstructed anchor spoils a plain fit.
    """
    wid = _windows(t, a, b, min_pairs)
    n_w = int(wid.max()) + 1
    counts = np.bincount(wid, minlength=n_w)
    starts = np.cumsum(counts) - counts
    t_mid = np.add.reduceat(t, starts) / counts
    t_end = np.maximum.reduceat(t, starts)
    pos = np.full((n_w, 3), np.nan)
    cov = np.full((n_w, 3, 3), np.nan)
    ok = np.zeros(n_w, dtype=bool)
    n_anc = np.zeros(n_w, dtype=np.int_)
    seed = positions.mean(axis=0)
    for p in np.unique(counts[counts >= 3]):
        ws = np.flatnonzero(counts == p)
        rows = starts[ws, None] + np.arange(p)
        Q = 2.0 * sigma**2 * np.eye(p)
        res = taylor_pairs(positions[a[rows]], positions[b[rows]], d[rows],
                           np.broadcast_to(seed, (ws.size, 3)), Q)  # fmt: skip
        good = res.converged & (res.rms_residual_m < WINDOW_MAX_RMS_SIGMAS * sigma)
        good &= np.all(np.isfinite(res.pos), axis=-1)
        pos[ws], cov[ws], ok[ws] = res.pos, res.cov, good
        if robust and p >= ROBUST_WINDOW_MIN_PAIRS:
            rf = robust_pairs_fix(positions[a[rows]], positions[b[rows]], d[rows],
                                  np.ones(rows.shape, bool), res.pos[:, None, :],
                                  np.sqrt(2.0) * sigma, kernel_sigma)  # fmt: skip
            pos[ws], cov[ws] = rf.pos, rf.cov
            ok[ws] = rf.ok & (rf.n_inliers >= ROBUST_WINDOW_MIN_INLIERS)
        n_anc[ws] = [np.unique(np.r_[a[r], b[r]]).size for r in rows]
    return t_mid, t_end, pos, cov, ok, n_anc


@dataclass(frozen=True, eq=False)
class _Pairs:
    """One asynchronous input sorted by tag, then time: t, a, b, d per row, the rows of each
    tag, the anchor positions."""

    t: FloatArray
    a: IntArray
    b: IntArray
    d: FloatArray
    tag_rows: list[IntArray]
    positions: FloatArray


def _solve_pair_windows(
    pr: _Pairs, opts: LocateOptions
) -> tuple[list[tuple[FloatArray, ...] | None], float, bool]:
    """Every tag's windows solved robustly (solve_windows). Without --sigma-toa, the TOA noise
    comes from the window fixes' jitter (roadtwin.geometry.noise); the robust fits depend on
    it, so they are re-solved until it settles. Returns (solutions per tag, sigma, estimated)."""
    kernel = opts.kernel_sigma()

    def solve_all(sigma: float) -> list[tuple[FloatArray, ...] | None]:
        return [solve_windows(pr.t[r], pr.a[r], pr.b[r], pr.d[r], pr.positions, sigma,
                              ROBUST_WINDOW_MIN_PAIRS, robust=True, kernel_sigma=kernel)
                if r.size else None for r in pr.tag_rows]  # fmt: skip

    sigma = opts.sigma_toa()
    sols = solve_all(sigma)
    estimated = False
    if opts.sigma_toa_m is not None:
        return sols, sigma, estimated
    for _ in range(SIGMA_REFITS):
        fits = [(np.full(int(sol[4].sum()), k), sol[0][sol[4]], sol[2][sol[4]], sol[3][sol[4]])
                for k, sol in enumerate(sols) if sol is not None]  # fmt: skip
        if not fits:
            break
        cols = [np.concatenate(c) for c in zip(*fits, strict=True)]
        est, _ = sigma_from_fix_jitter(*cols, sigma)
        if not np.isfinite(est):
            break
        estimated = True
        settled = abs(est / sigma - 1.0) < SIGMA_SETTLED
        sigma = est
        if settled:
            break
        sols = solve_all(sigma)
    return sols, sigma, estimated


def _track_pairs(
    tf: TagFilter, k: int, pr: _Pairs, sol: tuple[FloatArray, ...]
) -> tuple[list[float], list[FloatArray], list[FloatArray], list[int]]:
    """One tag's pairs through the filter, started at its first window fix: every later
    window is one joint, motion-compensated update (TagFilter.update_window); a slow stream's
    window (longer than JOINT_MAX_SPAN_S) goes one instant at a time, then its fit checks the
    track. Returns the emitted (t, pos, cov, n_anchors)."""
    rows, pos_a = pr.tag_rows[k], pr.positions
    t, a, b, d = pr.t, pr.a, pr.b, pr.d
    _, tend, pw, cw, okw, naw = sol
    bank = tf.bank  # type: ignore[attr-defined]
    first = int(np.argmax(okw))
    idx1 = np.array([k])
    tf.start(idx1, tend[first : first + 1], pw[first : first + 1], cw[first : first + 1])
    wid = _windows(t[rows], a[rows], b[rows], ROBUST_WINDOW_MIN_PAIRS)
    wstarts = np.flatnonzero(np.r_[True, wid[1:] != wid[:-1]])
    wends = np.append(wstarts[1:], rows.size)
    res: tuple[list[float], list[FloatArray], list[FloatArray], list[int]] = ([], [], [], [])
    for w in range(first + 1, wstarts.size):
        rr = rows[wstarts[w] : wends[w]]
        t_end = t[rr].max()
        if t_end - t[rr].min() <= JOINT_MAX_SPAN_S:
            p, c, e = tf.update_window(
                idx1, np.array([t_end]), t[rr][None], pos_a[a[rr]][None], pos_a[b[rr]][None],
                d[rr][None], np.ones((1, rr.size), bool), np.where(okw[w], pw[w], np.nan)[None],
                naw[w : w + 1],
            )  # fmt: skip
            if e[0]:
                for lst, v in zip(res, (t_end, p[0], c[0], naw[w]), strict=True):
                    lst.append(v)  # type: ignore[attr-defined]
            continue
        ts = t[rr]
        g0 = np.flatnonzero(np.r_[True, ts[1:] != ts[:-1]])
        for s0, s1 in zip(g0, np.append(g0[1:], rr.size), strict=True):
            rg = rr[s0:s1]
            p, c, e = bank.pairs(np.full(rg.size, k), t[rg], pos_a[a[rg]], pos_a[b[rg]], d[rg])
            if e[0]:
                for lst, v in zip(res, (t[rg[0]], p[0], c[0], 2), strict=True):
                    lst.append(v)  # type: ignore[attr-defined]
        if okw[w]:
            bank.snapshot_check(idx1, tend[w : w + 1], pw[w : w + 1], cw[w : w + 1])
    return res


def locate_async(
    tag_idx: IntArray, table: TdoaTable, anchors: AnchorSet, tag_names: NDArray[np.str_],
    opts: LocateOptions, progress: Progress | None,
) -> Fixes:  # fmt: skip
    """Pairs per tag: windows of ROBUST_WINDOW_MIN_PAIRS pairs solved robustly (the output with
    --filter none; a tracker's start and lock-out checks otherwise), then one joint update per
    window (`_track_pairs`). Without --sigma-toa, the TOA noise comes from the window fixes'
    jitter (roadtwin.geometry.noise), re-solving the windows until it settles."""
    order = np.lexsort((table.t_s, tag_idx))
    tg = tag_idx[order]
    pr = _Pairs(table.t_s[order], table.anchor_a[order], table.anchor_b[order],
                table.tdoa_m[order], [np.flatnonzero(tg == k) for k in range(len(tag_names))],
                anchors.positions_m)  # fmt: skip
    counters: dict[str, int] = {"pairs": int(pr.t.size)}
    sols, sigma, estimated = _solve_pair_windows(pr, opts)
    opts = replace(opts, sigma_toa_m=sigma)
    chain = opts.chain("async")
    tf = make_filter(chain, len(tag_names), opts.track_options("async"),
                     len(pr.positions)) if chain.filtered else None  # fmt: skip
    out: list[tuple[FloatArray, ...]] = []
    done = 0
    for k, sol in enumerate(sols):
        if sol is None:
            continue
        tw, _, pw, cw, okw, naw = sol
        if tf is None:
            out.append((tw[okw], np.full(int(okw.sum()), k), pw[okw], cw[okw], naw[okw]))
            counters["windows"] = counters.get("windows", 0) + int(tw.size)
            counters["window_fixes"] = counters.get("window_fixes", 0) + int(okw.sum())
            continue
        if not np.any(okw):
            counters["tags_never_started"] = counters.get("tags_never_started", 0) + 1
            continue
        rt, rp, rc, rn = _track_pairs(tf, k, pr, sol)
        if rt:
            out.append((np.array(rt), np.full(len(rt), k), np.array(rp), np.array(rc),
                        np.array(rn)))  # fmt: skip
        done += pr.tag_rows[k].size
        if progress is not None:
            progress.update(done)
    if tf is not None:
        counters.update(tf.counters())
    if not out:
        return Fixes(np.zeros(0), np.zeros(0, dtype=str), np.zeros((0, 3)), np.zeros((0, 3, 3)),
                     np.zeros(0, dtype=np.int_), counters, "async", sigma, estimated)  # fmt: skip
    cols = [np.concatenate(c) for c in zip(*out, strict=True)]
    return Fixes(cols[0], tag_names[cols[1]], cols[2], cols[3], cols[4].astype(np.int_),
                 counters, "async", sigma, estimated)  # fmt: skip


def detect_mode(n_rows: int, rows_in_frames: int, frames: Frames) -> str:
    rows_in_full = int(frames.n_tdoa[frames.n_tdoa >= 2].sum())
    return "sync" if rows_in_full >= SYNC_ROW_SHARE * n_rows else "async"


def locate_table(
    table: TdoaTable, anchors: AnchorSet, opts: LocateOptions, progress: Progress | None = None
) -> Fixes:
    """Locate every tag of a TDOA table (see the module docstring for the two paths)."""
    opts.validate()
    table, n_implausible = _drop_implausible(table, anchors)
    if len(table) == 0:
        raise InputError("input", "no plausible TDOA rows (every |tdoa| exceeds its baseline)")
    tag_names, tag_idx = np.unique(table.tag, return_inverse=True)
    frames, rows_not_frames, rows_in_frames = group_frames(tag_idx, table, anchors)
    mode = opts.mode if opts.mode != "auto" else detect_mode(len(table), rows_in_frames, frames)
    opts.chain(mode)  # a combination no chain runs is an error, before any work
    if mode == "sync":
        band = site_band(anchors.positions_m, margin_m=opts.site_margin_m, roadway=anchors.roadway)
        fixes = locate_sync(frames, tag_names, opts, progress, len(anchors.positions_m), band)
        fixes.counters["rows_not_in_frames"] = rows_not_frames
    else:
        fixes = locate_async(tag_idx, table, anchors, tag_names, opts, progress)
    fixes.mode = mode
    fixes.counters["rows_physically_implausible"] = n_implausible
    order = np.lexsort((fixes.t_s, fixes.tag))
    fixes.t_s, fixes.tag = fixes.t_s[order], fixes.tag[order]
    fixes.pos_m, fixes.cov_m2, fixes.n_anchors = (fixes.pos_m[order], fixes.cov_m2[order],
                                                  fixes.n_anchors[order])  # fmt: skip
    return fixes


def write_fixes(path: Path, fixes: Fixes) -> int:
    std = np.sqrt(np.clip(np.diagonal(fixes.cov_m2, axis1=1, axis2=2), 0.0, None))
    return write_csv(
        path,
        FIX_COLUMNS_OUT,
        [fixes.t_s, fixes.tag, *fixes.pos_m.T, *std.T, fixes.n_anchors],  # columns, no lists
    )


def rejected_input(fixes: Fixes) -> dict[str, int]:
    """The counters of input `locate` refused or could not use (the CLI reports them)."""
    dropped = ("rows_physically_implausible", "rows_not_in_frames")
    return {
        k: v for k, v in fixes.counters.items() if v and (k.startswith("rejected") or k in dropped)
    }


def locate_files(
    anchors_path: Path, input_path: Path, output_path: Path, opts: LocateOptions
) -> tuple[int, Fixes]:
    """Locate a TDOA.csv or .mcap into FIXES.csv: (rows written, the fixes with their counters
    and the TOA noise used, for the caller to report)."""
    opts.validate()
    anchors = read_anchors(anchors_path)
    if input_path.suffix == ".mcap":
        from roadtwin.archive_format.reader import tdoa_rows_from_mcap

        table = _table_from_columns(tdoa_rows_from_mcap(input_path), anchors, input_path)
    else:
        table = read_tdoa_csv(input_path, anchors)
    progress = Progress("locate", len(table))
    try:
        fixes = locate_table(table, anchors, opts, progress)
    finally:
        progress.close()
    if len(fixes) == 0:
        rejected = ", ".join(f"{k}={v}" for k, v in rejected_input(fixes).items())
        hint = ""
        if fixes.counters.get("snapshot_degenerate_geometry") and anchors.roadway is None:
            hint = ('; every frame\'s anchors lie in one plane or on one line: for anchors in one '
                    'plane (all on the roof) give ANCHORS.json its "roadway" '
                    '{"axis_m": [[x, y, z], ...], "width_m": W, "height_m": H}, which says on '
                    'which side of them the tags are')
        raise InputError(str(input_path), "no fix could be computed from this input"
                         + (f" (rejected input: {rejected})" if rejected else "")
                         + hint)  # fmt: skip
    return write_fixes(output_path, fixes), fixes


def _table_from_columns(cols: object, anchors: AnchorSet, path: Path) -> TdoaTable:
    t_s, tag, a, b, d = cols  # type: ignore[misc]
    index = anchors.index()
    for name, ids in (("anchor_a", a), ("anchor_b", b)):
        unknown = sorted({x for x in ids if x not in index})
        if unknown:
            raise InputError(str(path), f"{name}: unknown anchor id(s) {', '.join(unknown)}")
    if len(t_s) == 0:
        raise InputError(str(path), "archive holds no TDOA frames")
    return TdoaTable(
        t_s=np.asarray(t_s, dtype=float),
        tag=np.asarray(tag),
        anchor_a=np.array([index[x] for x in a], dtype=np.int64),
        anchor_b=np.array([index[x] for x in b], dtype=np.int64),
        tdoa_m=np.asarray(d, dtype=float),
    )
