"""A bank of per-tag trackers shared by the offline batch and the locator service.

One constant-velocity state per tag (roadtwin.geometry.tight.TdoaTracker holds the arrays).
Three kinds of update reach the same state, so a tag never loses its track when the input
changes kind:

- `fixes`: the paper's loosely coupled chain (section 2.2): a snapshot C-T fix z = p with its
  covariance R = (H^T Q^-1 H)^-1 is filtered by KF or MCKF with H = [I 0] (eq. 9, 18-21);
- `frames`: a blink heard by fewer than 4 anchors, used tightly (EKF / MC-EKF on the TDOAs);
- `pairs`: asynchronous single-pair TDOAs, used tightly;
- `windows`: a window of asynchronous pairs (a ring of anchors once round, each pair at its own
  instant), checked against a robust window fix and then used jointly and motion-compensated.

Every call takes unique tag indices (one measurement epoch per tag per call), so a batch of many
tags is one vectorised update. Tags start at their first snapshot fix.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from roadtwin.config import OFFLINE_SIGMA_TOA_M, OFFLINE_TAG
from roadtwin.errors import RoadtwinError
from roadtwin.geometry.kalman import kf_update
from roadtwin.geometry.mckf import DEFAULT_SIGMA, mckf_update
from roadtwin.geometry.nlos_modes import ModeBank, NlosModeModel
from roadtwin.geometry.roadway import Roadway, inside
from roadtwin.geometry.robust import robust_fix, robust_pairs_fix
from roadtwin.geometry.tight import STATE_DIM, TdoaTracker

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]
BoolArray = NDArray[np.bool_]

#: Default TOA noise (m) of TrackOptions: `roadtwin locate`'s (roadtwin.config.OFFLINE_SIGMA_TOA_M).
DEFAULT_SIGMA_TOA_M = OFFLINE_SIGMA_TOA_M
#: Default velocity uncertainty at track start (m/s; TrackOptions.speed_sigma_mps): the
#: OFFLINE_TAG preset of roadtwin.config, where the presets are compared.
INITIAL_VEL_SIGMA_MPS = OFFLINE_TAG.speed_sigma_mps
#: Floor on the position variance given to a new track (m^2), so a lucky snapshot with a tiny
#: covariance does not freeze the filter at its first error.
INITIAL_POS_VAR_FLOOR_M2 = 0.01**2
#: Track/snapshot consistency gate: squared Mahalanobis distance of a snapshot fix from the
#: predicted track with S = P_pos + R_fix; 16.27 is the 99.9 % quantile of chi^2(3).
RESET_GATE_NIS = 16.27
#: A track whose snapshot fixes stay outside that gate this long has locked out (a robust
#: filter that rejected an NLOS burst and now rejects correct fixes too) and restarts at the
#: snapshot fix (s). Shorter than an NLOS episode would restart onto biased fixes.
LOCKOUT_S = 1.5
#: The NLOS mode bank is judged by robust snapshots far more patiently: it models the NLOS
#: that makes a snapshot and the bank disagree (roadway NLOS: restarts after 1.5 s of
#: disagreement made it 19.9 cm against 8.6 cm without), so only a bank lost for this long
#: (s) restarts.
MODES_LOCKOUT_S = 10.0
#: The mode bank's robust judge (a TOA-domain IRLS per frame, the costliest step of an epoch) is
#: consulted at most this often per tag (s), and at every frame the bank left unexplained or
#: lost (a restart needs its fix): a lock-out takes MODES_LOCKOUT_S of disagreement, so a
#: judge every 0.5 s sees it start within half a second. Frames the bank's single hypothesis
#: took (ModeBank.quiet) agree with it and stop the lock-out clock.
MODES_JUDGE_INTERVAL_S = 0.5
#: ... and a track whose predicted position variance exceeds its snapshot fix's by this factor
#: restarts too: the MCKF whitens a fix by R alone, so a prior that has grown wider than the fix
#: still rejects it ("lock-out"), and the snapshot is then simply the better estimate.
PRIOR_WORSE_FACTOR = 4.0
#: A robust snapshot is offered to the MC-EKF as a second start only when this many anchors agree
#: with it: (p, beta) has 4 unknowns, so 4-5 anchors cannot out-vote one bad anchor, and an exact
#: 4-anchor fit would only add its noise (measured: LOS max error 11 -> 27 cm on the paper lab).
ROBUST_START_MIN_INLIERS = 6
#: A track not updated for longer than this (s) is re-initialised at its next snapshot fix:
#: past a few seconds the constant-velocity prediction of a silent tag is worth less than one
#: fix, and a bank coasting on it drifts (a static tag was 4 m off after a 10 s silence and
#: 522 m off a minute later before this limit existed). TrackOptions.max_silence_s.
DEFAULT_MAX_SILENCE_S = 2.0
#: The NLOS mode bank restarts a track at its snapshot fix after this many consecutive frames
#: that even its best hypothesis leaves unexplained (roadtwin.geometry.nlos_modes
#: P_UNEXPLAINED): a jump (the machine driven back, a tag moved), not an NLOS episode, which
#: one flipped link explains. Frames of >= ROBUST_START_MIN_INLIERS anchors: three (0.3 s at
#: 10 Hz) ride out a freak frame (one frame restarted the 21-anchor roadway NLOS run too often:
#: MCKF/KF 0.63 against 0.2). Smaller frames: the first, since with 4-5 anchors the bank's
#: link biases absorb a jump within ~3 frames and it is then "explained" (the paper lab's lap
#: jump went unseen by 2 of 3 tags with three).
UNEXPLAINED_FRAMES = 3
UNEXPLAINED_FRAMES_SMALL = 1
#: On sites where frames cannot out-vote a bad anchor (4-5 anchors), the C-T fixes judge the
#: mode bank by how often they agree with it (inside RESET_GATE_NIS of S = P_bank + R_fix): an
#: exponential average over AGREE_TAU_S. Under NLOS a correct bank still agrees with the clean
#: frames (the paper lab: ~40 % of blinks carry no obstructed link); a bank whose biases
#: absorbed a wrong position agrees with none. Below AGREE_FLOOR, for a track older than
#: AGREE_MATURE_S, the tag restarts at its fix (counted as a "disagree" restart).
AGREE_TAU_S = 3.0
AGREE_FLOOR = 0.02
AGREE_MATURE_S = 3.0 * AGREE_TAU_S
#: What a frame's update may raise (a degenerate frame, a non-finite state) and
#: `TrackBank.epoch_isolated` confines to that frame.
FRAME_ERRORS = (RoadtwinError, np.linalg.LinAlgError)
#: H = [I 0]: the loosely coupled measurement picks the position from [p, v].
POSITION_H = np.hstack([np.eye(3), np.zeros((3, 3))])


class _ModesFrame:
    """The frames of a mode-bank epoch (TrackBank.modes_epoch) and their snapshot fixes pos,
    cov (copies: robust re-solves replace them), judge: a robust fit agreed by enough anchors."""

    def __init__(self, idx: IntArray, t_s: FloatArray, anchor_idx: IntArray, anchors: FloatArray,
                 tdoa_m: FloatArray, valid: BoolArray, pos: FloatArray, cov: FloatArray,
                 have_fix: BoolArray) -> None:  # fmt: skip
        self.idx, self.t_s, self.anchor_idx, self.anchors = idx, t_s, anchor_idx, anchors
        self.tdoa_m, self.valid, self.pos, self.cov, self.have_fix = tdoa_m, valid, pos, cov, have_fix
        self.n_anchors = valid.sum(axis=1) + 1
        self.judge = np.zeros(idx.size, dtype=bool)


class _ModesOut:
    """What a mode-bank epoch emits per frame: pos, cov, emitted, from_tdoa."""

    def __init__(self, K: int) -> None:
        self.pos = np.full((K, 3), np.nan)
        self.cov = np.full((K, 3, 3), np.nan)
        self.emitted = np.zeros(K, dtype=bool)
        self.from_tdoa = np.zeros(K, dtype=bool)


@dataclass(frozen=True)
class TrackOptions:
    filter: str = "mckf"  # "kf" | "mckf"
    sigma_toa_m: float = DEFAULT_SIGMA_TOA_M
    mckf_sigma: float = DEFAULT_SIGMA
    #: Process noise: white-acceleration PSD (m^2/s^3); OFFLINE_TAG unless set.
    accel_psd_m2ps3: float = OFFLINE_TAG.accel_psd_m2ps3
    #: Velocity std of a new or restarted track (m/s): what the machine class allows. A
    #: restart happens inside NLOS episodes too, where a loose velocity takes the next biased
    #: fixes as motion; a roadheader is known to tram at < 0.1 m/s.
    speed_sigma_mps: float = INITIAL_VEL_SIGMA_MPS
    #: Synchronous frames go to the NLOS mode bank (roadtwin.geometry.nlos_modes) instead of
    #: the single-hypothesis chain; needs the anchor identities (`epoch(anchor_idx=...)`).
    nlos_modes: bool = False
    nlos_model: NlosModeModel = field(default_factory=NlosModeModel)
    #: Re-initialise a track silent for longer than this (s): DEFAULT_MAX_SILENCE_S.
    max_silence_s: float = DEFAULT_MAX_SILENCE_S
    #: The mode bank learns each track's process noise from the data, starting at
    #: accel_psd_m2ps3 (roadtwin.geometry.motion). Off by default: indoor walk (realistic)
    #: 31.3 -> 29.5 cm, but the paper lab NLOS seed 3 8.9 -> 25.5 cm; on pair windows the
    #: indoor hall's obstacles read as motion (27.9 -> 42.4 cm).
    adaptive_q: bool = False


#: A filtered estimate further than this outside the roadway (m) restarts its track at the
#: frame's snapshot fix (issue 20): with anchors in one plane the TDOA updates fit the mirror
#: image through it as well as the truth, so a track pushed across the roof plane by an NLOS
#: burst would stay above the roof for good. 0: on the roof-only roadway (10 anchors, 10 %
#: NLOS, seeds 1-3) 0.3 m let NLOS bursts hold tracks against a wall (RMSE 15.9 cm on seed 1),
#: 0 gave 13.6 (tests/bench/bench_roadway.py).
TRACK_ROADWAY_MARGIN_M = 0.0


class TrackBank:
    """Per-tag CV trackers for `n_tags` tags, all updated in vectorised batches."""

    def __init__(self, n_tags: int, options: TrackOptions, n_anchors: int = 0) -> None:
        """n_anchors: the site's anchor count, for the NLOS mode bank (options.nlos_modes)."""
        self.options = options
        self.robust = options.filter == "mckf"
        x0 = np.zeros((n_tags, STATE_DIM))
        P0 = np.broadcast_to(np.eye(STATE_DIM), (n_tags, STATE_DIM, STATE_DIM))
        self.tracker = TdoaTracker(
            x0,
            P0,
            0.0,
            accel_psd=options.accel_psd_m2ps3,
            robust=self.robust,
            sigma=options.mckf_sigma,
        )
        self.started = np.zeros(n_tags, dtype=bool)
        self.disagree_since = np.full(n_tags, np.nan)
        self.started_at = np.full(n_tags, np.nan)
        #: Time of the last frame each tag's bank refused as unexplained (`refused_at`).
        self.refused_t_s = np.full(n_tags, np.nan)
        self.unexplained_run = np.zeros(n_tags, dtype=np.int_)
        #: When each tag's mode bank was last judged by a robust snapshot (MODES_JUDGE_INTERVAL_S).
        self.judged_t_s = np.full(n_tags, -np.inf)
        self.agree = np.ones(n_tags)
        self.agree_t_s = np.zeros(n_tags)
        self.restarts = 0
        #: Restarts by reason, beyond the lock-out ones counted in ``restarts``.
        self.restart_reasons = {"silence": 0, "jump": 0, "lost": 0, "disagree": 0, "outside": 0}
        #: The site's roadway (set by the caller): `epoch` restarts a track whose estimate
        #: leaves it by more than TRACK_ROADWAY_MARGIN_M ("outside" restarts).
        self.roadway: Roadway | None = None
        self.modes: ModeBank | None = None
        if options.nlos_modes and n_anchors >= 2:
            # Kalman updates inside the hypotheses: MCKF updates there (kernel_sigma) measured
            # no better (paper lab 6.6 cm either way, roadway 9.9 against 8.7) at 4x the cost
            self.modes = ModeBank(n_tags, n_anchors, options.accel_psd_m2ps3, options.nlos_model,
                                  adaptive_q=options.adaptive_q)  # fmt: skip

    @property
    def n_tags(self) -> int:
        return self.tracker.n_tags

    def grow(self, n_tags: int) -> None:
        """Make room for more tags (the service learns tags as they appear)."""
        old = self.started.shape[0]
        extra = n_tags - old
        if extra <= 0:
            return
        trk = self.tracker
        trk.x = np.concatenate([trk.x, np.zeros((extra, STATE_DIM))])
        eye = np.broadcast_to(np.eye(STATE_DIM), (extra, STATE_DIM, STATE_DIM))
        trk.P = np.concatenate([trk.P, eye])
        trk.t_s = np.concatenate([trk.t_s, np.zeros(extra)])
        trk.n_iter = np.concatenate([trk.n_iter, np.zeros(extra, dtype=np.int_)])
        trk.inlier_share = np.concatenate([trk.inlier_share, np.ones(extra)])
        trk.share_t_s = np.concatenate([trk.share_t_s, np.zeros(extra)])
        trk.lockin_inflations = np.concatenate(
            [trk.lockin_inflations, np.zeros(extra, dtype=np.int_)]
        )
        g = trk.gate
        gate = type(g)(n_tags, g.margin_m, g.nis_threshold, g.reopen_after_s)
        gate.last_accept_s[:old] = g.last_accept_s
        for reason, counts in g.rejected.items():
            gate.rejected[reason][:old] = counts
        gate.accepted[:old] = g.accepted
        gate.accepted_while_open[:old] = g.accepted_while_open
        trk.gate = gate
        self.started = np.concatenate([self.started, np.zeros(extra, dtype=bool)])
        self.disagree_since = np.concatenate([self.disagree_since, np.full(extra, np.nan)])
        self.started_at = np.concatenate([self.started_at, np.full(extra, np.nan)])
        self.refused_t_s = np.concatenate([self.refused_t_s, np.full(extra, np.nan)])
        self.unexplained_run = np.concatenate(
            [self.unexplained_run, np.zeros(extra, dtype=np.int_)]
        )
        self.agree = np.concatenate([self.agree, np.ones(extra)])
        self.judged_t_s = np.concatenate([self.judged_t_s, np.full(extra, -np.inf)])
        self.agree_t_s = np.concatenate([self.agree_t_s, np.zeros(extra)])
        if self.modes is not None:
            self.modes.grow(n_tags)

    def _start(self, idx: IntArray, t_s: FloatArray, pos: FloatArray, cov: FloatArray) -> None:
        trk = self.tracker
        trk.x[idx] = 0.0
        trk.x[idx, :3] = pos
        P = np.zeros((idx.size, STATE_DIM, STATE_DIM))
        P[:, :3, :3] = cov
        k = np.arange(3)
        P[:, k, k] = np.maximum(P[:, k, k], INITIAL_POS_VAR_FLOOR_M2)
        P[:, 3 + k, 3 + k] = self.options.speed_sigma_mps**2
        trk.P[idx] = P
        trk.t_s[idx] = t_s
        trk.inlier_share[idx] = 1.0
        trk.share_t_s[idx] = t_s
        self.started[idx] = True
        self.disagree_since[idx] = np.nan
        self.started_at[idx] = t_s

    def _disagree(
        self, idx: IntArray, t_s: FloatArray, pos: FloatArray, cov: FloatArray,
        est_pos: FloatArray, est_cov: FloatArray, lockout_s: float = LOCKOUT_S,
    ) -> tuple[BoolArray, BoolArray]:  # fmt: skip
        """Lock-out clock of tracks idx against snapshot fixes (pos, cov).

        d^2 = (z - p)^T (P_pos + R)^-1 (z - p) > RESET_GATE_NIS starts the clock; a fix inside
        the gate stops it. Returns (locked out for lockout_s, mature: older than LOCKOUT_S).
        """
        r = pos - est_pos
        S = est_cov + cov
        d2 = np.einsum("ki,ki->k", r, np.linalg.solve(S, r[..., None])[..., 0])
        outside = ~(d2 <= RESET_GATE_NIS)  # NaN counts as outside
        since = self.disagree_since[idx]
        since = np.where(outside, np.where(np.isnan(since), t_s, since), np.nan)
        self.disagree_since[idx] = since
        # a young track still carries its initial velocity uncertainty: judge mature ones only
        mature = t_s - self.started_at[idx] >= LOCKOUT_S
        return mature & outside & (t_s - since >= lockout_s), mature

    def _lockout(
        self, idx: IntArray, t_s: FloatArray, pos: FloatArray, cov: FloatArray
    ) -> BoolArray:
        """Restart the (predicted) tracks that disagreed with their snapshot fixes for LOCKOUT_S
        (`_disagree`), or whose prior grew PRIOR_WORSE_FACTOR wider than the fix. Returns the
        mask of tracks restarted at their fix.
        """
        trk = self.tracker
        locked, mature = self._disagree(idx, t_s, pos, cov, trk.x[idx, :3], trk.P[idx, :3, :3])
        prior_worse = np.trace(
            trk.P[idx, :3, :3], axis1=1, axis2=2
        ) > PRIOR_WORSE_FACTOR * np.trace(cov, axis1=1, axis2=2)
        restart = locked | (mature & prior_worse)
        if np.any(restart):
            self._start(idx[restart], t_s[restart], pos[restart], cov[restart])
            self.restarts += int(restart.sum())
        return restart

    def _predict(self, idx: IntArray, t_s: FloatArray) -> BoolArray:
        """Predict started tags to t; returns the mask of tags whose time did not go backwards."""
        forward = t_s >= self.tracker.t_s[idx]
        if np.any(forward):
            self.tracker.predict_to(t_s[forward], idx[forward])
        return forward

    def predict(self, idx: IntArray, t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Predict the started tracks idx (K,) to t_s (K,) (not before their state) and return
        their position estimates (K, 3), (K, 3, 3); NaN for tracks not started."""
        pos = np.full((idx.size, 3), np.nan)
        cov = np.full((idx.size, 3, 3), np.nan)
        if self.modes is not None:
            sel = np.flatnonzero(self.started[idx] & (t_s >= self.modes.t_s[idx]))
            if sel.size:
                self.modes.predict(idx[sel], t_s[sel])
                pos[sel], cov[sel] = self.modes.estimate(idx[sel])
            return pos, cov
        sel = np.flatnonzero(self.started[idx])
        if sel.size:
            fwd = self._predict(idx[sel], t_s[sel])
            k = idx[sel[fwd]]
            pos[sel[fwd]], cov[sel[fwd]] = self.tracker.x[k, :3], self.tracker.P[k, :3, :3]
        return pos, cov

    def fixes(
        self, idx: IntArray, t_s: FloatArray, pos: FloatArray, cov: FloatArray
    ) -> tuple[FloatArray, FloatArray, BoolArray]:
        """Loosely coupled update with snapshot fixes; returns filtered (pos, cov, emitted).

        idx (K,) unique; t_s (K,); pos (K, 3); cov (K, 3, 3). Tags not started yet start here
        (their output is the fix itself). A fix older than the tag's state is not emitted.
        """
        out_pos = pos.copy()
        out_cov = cov.copy()
        emitted = np.ones(idx.size, dtype=bool)
        new = ~self.started[idx]
        if np.any(new):
            self._start(idx[new], t_s[new], pos[new], cov[new])
        old = np.flatnonzero(~new)
        if old.size:
            fwd = self._predict(idx[old], t_s[old])
            emitted[old[~fwd]] = False
            use = old[fwd]
            if use.size:
                restarted = self._lockout(idx[use], t_s[use], pos[use], cov[use])
                use = use[~restarted]
            if use.size:
                k = idx[use]
                trk = self.tracker
                if self.robust:
                    res = mckf_update(
                        trk.x[k], trk.P[k], pos[use], POSITION_H, cov[use], self.options.mckf_sigma
                    )
                else:
                    res = kf_update(trk.x[k], trk.P[k], pos[use], POSITION_H, cov[use])
                trk.x[k], trk.P[k] = res.x, res.P
                # the lock-out check above keeps these tracks honest: their TDOA gate must not
                # reopen (paper lab NLOS: a 3-anchor blink let through an open gate moved the
                # MCKF 57 cm and 0.5 m/s in one update)
                trk.gate.hold_closed(t_s[use], k)
                out_pos[use] = res.x[:, :3]
                out_cov[use] = res.P[:, :3, :3]
        return out_pos, out_cov, emitted

    def frames(
        self,
        idx: IntArray,
        t_s: FloatArray,
        anchors: FloatArray,
        tdoa_m: FloatArray,
        valid: NDArray[np.bool_] | None = None,
        start_pos: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray, BoolArray]:
        """Tightly coupled update with frames of any size (anchor 0 the reference).

        Only started tags are updated and emitted. anchors (K, M, 3), tdoa_m (K, M-1),
        valid (K, M-1) marks the TDOAs present (padded frames); start_pos (K, 3) robust
        snapshot fixes offered to the MC-EKF as a second start (NaN: none).
        """
        emitted = self.started[idx].copy()
        use = np.flatnonzero(emitted)
        if use.size:
            fwd = self._predict(idx[use], t_s[use])
            emitted[use[~fwd]] = False
            use = use[fwd]
        if use.size:
            self.tracker.update_frame(
                idx[use],
                anchors[use],
                tdoa_m[use],
                self.options.sigma_toa_m,
                None if valid is None else valid[use],
                None if start_pos is None else start_pos[use],
            )
        return self.tracker.x[idx, :3].copy(), self.tracker.P[idx, :3, :3].copy(), emitted

    def pairs(
        self,
        idx: IntArray,
        t_s: FloatArray,
        anchor_a: FloatArray,
        anchor_b: FloatArray,
        tdoa_m: FloatArray,
    ) -> tuple[FloatArray, FloatArray, BoolArray]:
        """Tightly coupled update with TDOA pairs (asynchronous input).

        A tag may appear several times when its pairs share one instant: they are applied
        jointly (independent noise). Rows of a tag must share t_s.
        """
        emitted = self.started[idx].copy()
        tags, first = np.unique(idx[emitted], return_index=True)
        if tags.size:
            t_first = t_s[emitted][first]
            fwd = self._predict(tags, t_first)
            emitted &= np.isin(idx, tags[fwd])
        use = np.flatnonzero(emitted)
        if use.size:
            var = np.full(use.size, 2.0 * self.options.sigma_toa_m**2)  # var(n_b - n_a)
            self.tracker.update_pairs(idx[use], anchor_a[use], anchor_b[use], tdoa_m[use], var)
        return self.tracker.x[idx, :3].copy(), self.tracker.P[idx, :3, :3].copy(), emitted

    def windows(
        self, idx: IntArray, t_s: FloatArray, t_pair: FloatArray, anchor_a: FloatArray,
        anchor_b: FloatArray, tdoa_m: FloatArray, valid: BoolArray, seed_pos: FloatArray,
        n_anchors: IntArray,
    ) -> tuple[FloatArray, FloatArray, BoolArray]:  # fmt: skip
        """One window of asynchronous pairs per tag, applied at the window's end t_s.

        idx (K,) unique; t_s (K,) window ends; t_pair (K, P) pair instants (<= t_s); anchor_a,
        anchor_b (K, P, 3); tdoa_m (K, P); valid (K, P) marks real pairs (padding);
        seed_pos (K, 3) a second seed for the robust window fix (e.g. a plain window fit; NaN:
        none). Started tags only. Steps: predict to t_s; solve the window robustly
        (roadtwin.geometry.robust.robust_pairs_fix) with every pair moved to t_s along the
        track's velocity (|p - v tau - a| = |p - (a + v tau)|), seeded at the prediction and at
        seed_pos. Where >= ROBUST_START_MIN_INLIERS pairs agree with it, that fix judges the
        track (lock-out restart, as `snapshot_check`: with 4 anchors the restarts land on biased
        fixes, but without them the paper lab's NLOS pairs drove both filters 2.5 m off); where
        the window also spans that many distinct anchors (n_anchors (K,)), so it can out-vote an
        obstructed one, it is offered to the MC-EKF as a second start. Then the joint
        motion-compensated update (`TdoaTracker.update_pairs` with tau).
        Returns the tags' (pos, cov, emitted) at t_s.
        """
        emitted = self.started[idx].copy()
        use = np.flatnonzero(emitted)
        if use.size:
            fwd = self._predict(idx[use], t_s[use])
            emitted[use[~fwd]] = False
            use = use[fwd]
        if use.size:
            k = idx[use]
            trk = self.tracker
            tau = np.where(valid[use], t_s[use, None] - t_pair[use], 0.0)  # (U, P) >= 0
            shift = trk.x[k, None, 3:] * tau[..., None]  # v tau
            a_c, b_c = anchor_a[use] + shift, anchor_b[use] + shift
            seeds = np.stack([trk.x[k, :3], seed_pos[use]], axis=1)
            rf = robust_pairs_fix(a_c, b_c, tdoa_m[use], valid[use], seeds,
                                  np.sqrt(2.0) * self.options.sigma_toa_m,
                                  self.options.mckf_sigma)  # fmt: skip
            agree = rf.ok & (rf.n_inliers >= ROBUST_START_MIN_INLIERS)
            if np.any(agree):
                restarted = self._lockout(k[agree], t_s[use][agree], rf.pos[agree], rf.cov[agree])
                keep = np.ones(use.size, dtype=bool)
                keep[np.flatnonzero(agree)[restarted]] = False
                use, tau, rf_pos, agree = use[keep], tau[keep], rf.pos[keep], agree[keep]
            else:
                rf_pos = rf.pos
            n_of = n_anchors[use]
            if use.size:
                rows_k, rows_j = np.nonzero(valid[use])
                redundant = agree & (n_of >= ROBUST_START_MIN_INLIERS)
                start = np.where(redundant[:, None], rf_pos, np.nan)
                var = np.full(rows_k.size, 2.0 * self.options.sigma_toa_m**2)  # var(n_b - n_a)
                trk.update_pairs(
                    idx[use][rows_k], anchor_a[use][rows_k, rows_j], anchor_b[use][rows_k, rows_j],
                    tdoa_m[use][rows_k, rows_j], var, tau[rows_k, rows_j], start[rows_k],
                )  # fmt: skip
        return self.tracker.x[idx, :3].copy(), self.tracker.P[idx, :3, :3].copy(), emitted

    def epoch(
        self, idx: IntArray, t_s: FloatArray, anchors: FloatArray, tdoa_m: FloatArray,
        valid: BoolArray, pos: FloatArray, cov: FloatArray, have_fix: BoolArray, tight: bool,
        anchor_idx: IntArray | None = None,
    ) -> tuple[FloatArray, FloatArray, BoolArray, BoolArray]:  # fmt: skip
        """One synchronous frame per tag (unique idx): the chain `roadtwin locate` and the
        locator service share.

        anchors (K, M, 3) reference first, tdoa_m and valid (K, M-1) (padded frames); pos, cov
        the frames' snapshot fixes where have_fix (K,). Frames with a fix start tracks and are
        filtered loosely (`fixes`), or with tight=True (the MCKF's default), where the frame
        has >= ROBUST_START_MIN_INLIERS anchors to out-vote a bad one, judged by their robust
        snapshot (`robust_check`) and applied tightly (`frames`). Frames without a fix (< 4
        anchors) update started tracks tightly. Returns (pos, cov, emitted, from_tdoa): the
        filtered estimates and which of them came from a TDOA (tight) update.

        With the NLOS mode bank (options.nlos_modes) and anchor_idx (K, M) (the site index of
        each frame column, padding repeating the reference) every frame goes to `modes_epoch`.

        A started track silent for more than options.max_silence_s is re-initialised: its
        frame starts it again as if new (counted as a "silence" restart). A track (re)started
        at an epoch has ``started_at == t_s`` (`restarted_at`).
        """
        modal = self.modes is not None and anchor_idx is not None
        self._forget_silent(idx, t_s, self.modes.t_s if modal else self.tracker.t_s)  # type: ignore[union-attr]
        if modal:
            return self._roadway_guard(
                idx, t_s, anchor_idx, anchors, valid, pos, cov, have_fix,
                self.modes_epoch(idx, t_s, anchor_idx, anchors, tdoa_m, valid, pos, cov,
                                 have_fix))  # fmt: skip
        K = idx.size
        out_pos = np.full((K, 3), np.nan)
        out_cov = np.full((K, 3, 3), np.nan)
        emitted = np.zeros(K, dtype=bool)
        from_tdoa = np.zeros(K, dtype=bool)
        n_anchors = valid.sum(axis=1) + 1
        fix_sel = np.flatnonzero(have_fix)
        part_sel = np.flatnonzero(~have_fix)
        loose = fix_sel
        if tight:
            loose = fix_sel[n_anchors[fix_sel] < ROBUST_START_MIN_INLIERS]
            fix_sel = fix_sel[n_anchors[fix_sel] >= ROBUST_START_MIN_INLIERS]
            if fix_sel.size:
                done, p, c, start = self.robust_check(
                    idx[fix_sel], t_s[fix_sel], anchors[fix_sel], tdoa_m[fix_sel],
                    valid[fix_sel], pos[fix_sel], cov[fix_sel],
                )  # fmt: skip
                st = fix_sel[done]
                out_pos[st], out_cov[st], emitted[st] = p[done], c[done], True
                rest = fix_sel[~done]
                if rest.size:
                    q, c2, e = self.frames(idx[rest], t_s[rest], anchors[rest], tdoa_m[rest],
                                           valid[rest], start[~done])  # fmt: skip
                    out_pos[rest], out_cov[rest], emitted[rest], from_tdoa[rest] = q, c2, e, e
        if loose.size:
            p, c, e = self.fixes(idx[loose], t_s[loose], pos[loose], cov[loose])
            out_pos[loose], out_cov[loose], emitted[loose] = p, c, e
        if part_sel.size:
            p, c, e = self.frames(idx[part_sel], t_s[part_sel], anchors[part_sel],
                                  tdoa_m[part_sel], valid[part_sel])  # fmt: skip
            out_pos[part_sel], out_cov[part_sel], emitted[part_sel], from_tdoa[part_sel] = (
                p, c, e, e,
            )  # fmt: skip
        return self._roadway_guard(idx, t_s, anchor_idx, anchors, valid, pos, cov, have_fix,
                                   (out_pos, out_cov, emitted, from_tdoa))  # fmt: skip

    def _roadway_guard(
        self, idx: IntArray, t_s: FloatArray, anchor_idx: IntArray | None, anchors: FloatArray,
        valid: BoolArray, pos: FloatArray, cov: FloatArray, have_fix: BoolArray,
        out: tuple[FloatArray, FloatArray, BoolArray, BoolArray],
    ) -> tuple[FloatArray, FloatArray, BoolArray, BoolArray]:  # fmt: skip
        """Estimates of `epoch` more than TRACK_ROADWAY_MARGIN_M outside ``self.roadway``:
        the track restarts at the frame's snapshot fix (emitted instead) where it has one
        inside, else it is not emitted and restarts at its next fix."""
        if self.roadway is None:
            return out
        p, c, emitted, from_tdoa = out
        check = np.flatnonzero(emitted & np.all(np.isfinite(p), axis=1))
        if not check.size:
            return out
        bad = check[~inside(self.roadway, p[check], TRACK_ROADWAY_MARGIN_M)]
        if not bad.size:
            return out
        self.restart_reasons["outside"] += int(bad.size)
        fix_ok = have_fix[bad] & np.all(np.isfinite(pos[bad]), axis=1)
        fix_ok[fix_ok] = inside(self.roadway, pos[bad[fix_ok]], TRACK_ROADWAY_MARGIN_M)
        redo, drop = bad[fix_ok], bad[~fix_ok]
        if redo.size:
            if self.modes is not None and anchor_idx is not None:
                self._start_modes(idx[redo], t_s[redo], pos[redo], cov[redo],
                                  (anchor_idx[redo], anchors[redo], valid[redo]))  # fmt: skip
            else:
                self._start(idx[redo], t_s[redo], pos[redo], cov[redo])
            p[redo], c[redo], from_tdoa[redo] = pos[redo], cov[redo], False
        if drop.size:
            self.started[idx[drop]] = False
            emitted[drop] = from_tdoa[drop] = False
        return p, c, emitted, from_tdoa

    def epoch_isolated(
        self, idx: IntArray, t_s: FloatArray, anchors: FloatArray, tdoa_m: FloatArray,
        valid: BoolArray, pos: FloatArray, cov: FloatArray, have_fix: BoolArray, tight: bool,
        anchor_idx: IntArray | None = None,
    ) -> tuple[FloatArray, FloatArray, BoolArray, BoolArray, BoolArray]:  # fmt: skip
        """`epoch`, with a failure confined to the frame that caused it.

        The vectorised call runs first; if it raises (FRAME_ERRORS), each frame is run on its
        own, and a frame that still fails gives no estimate and its tag's track is forgotten
        (it restarts at its next fix; its state may be half-updated). Returns `epoch`'s
        (pos, cov, emitted, from_tdoa) and the mask of failed frames.
        """
        K = idx.size
        try:
            return (*self.epoch(idx, t_s, anchors, tdoa_m, valid, pos, cov, have_fix, tight,
                                anchor_idx), np.zeros(K, dtype=bool))  # fmt: skip
        except FRAME_ERRORS:
            if K == 1:
                self.started[idx] = False
                self.restart_reasons["lost"] += 1
                return (np.full((1, 3), np.nan), np.full((1, 3, 3), np.nan),
                        np.zeros(1, bool), np.zeros(1, bool), np.ones(1, bool))  # fmt: skip
        parts = [
            self.epoch_isolated(idx[i : i + 1], t_s[i : i + 1], anchors[i : i + 1],
                                tdoa_m[i : i + 1], valid[i : i + 1], pos[i : i + 1],
                                cov[i : i + 1], have_fix[i : i + 1], tight,
                                None if anchor_idx is None else anchor_idx[i : i + 1])
            for i in range(K)
        ]  # fmt: skip
        return tuple(np.concatenate([p[j] for p in parts]) for j in range(5))  # type: ignore[return-value]

    def _forget_silent(self, idx: IntArray, t_s: FloatArray, state_t_s: FloatArray) -> None:
        """Un-start the tracks idx whose state is older than max_silence_s at t_s."""
        silent = self.started[idx] & ~(t_s - state_t_s[idx] <= self.options.max_silence_s)
        if np.any(silent):
            self.started[idx[silent]] = False
            self.restart_reasons["silence"] += int(silent.sum())

    def restarted_at(self, idx: IntArray, t_s: FloatArray) -> BoolArray:
        """Mask of the tracks idx that were (re)started at the epoch t_s (its fix is a snapshot)."""
        return self.started_at[idx] == t_s

    def refused_at(self, idx: IntArray, t_s: FloatArray) -> BoolArray:
        """Mask of the frames (tag idx, time t_s) the mode bank refused as unexplained: no
        hypothesis explained them, there was no restart, and the bank kept its prediction."""
        return self.refused_t_s[idx] == t_s

    def modes_epoch(
        self, idx: IntArray, t_s: FloatArray, anchor_idx: IntArray, anchors: FloatArray,
        tdoa_m: FloatArray, valid: BoolArray, pos: FloatArray, cov: FloatArray,
        have_fix: BoolArray,
    ) -> tuple[FloatArray, FloatArray, BoolArray, BoolArray]:  # fmt: skip
        """One synchronous frame per tag (unique idx) through the NLOS mode bank.

        A tag starts at its first snapshot fix: the robust one (roadtwin.geometry.robust)
        where the frame has >= ROBUST_START_MIN_INLIERS anchors to out-vote an obstructed
        one, else the C-T fix (pos, cov where have_fix). Started tags are updated by the bank
        from every frame (2 anchors and more). Where a robust snapshot agreed by
        >= ROBUST_START_MIN_INLIERS anchors disagrees with the bank for MODES_LOCKOUT_S, the tag
        restarts there (a bank whose every hypothesis went wrong). Smaller frames do not judge:
        their C-T fixes as judges (10 s) restarted good banks (paper lab 6.6 -> 8.7 cm). A
        frame the bank's single hypothesis took inside its gate (ModeBank.quiet) agrees with
        the bank by construction: it is not re-solved robustly, and its lock-out clock stops.
        Returns (pos, cov, emitted, from_tdoa) as `epoch`.
        """
        modes = self.modes
        assert modes is not None
        K = idx.size
        fr = _ModesFrame(idx, t_s, anchor_idx, anchors, tdoa_m, valid, pos.copy(), cov.copy(),
                         have_fix)  # fmt: skip
        out = _ModesOut(K)
        started = self.started[idx]
        big = have_fix & (fr.n_anchors >= ROBUST_START_MIN_INLIERS)
        new = np.flatnonzero(~started & have_fix)
        if new.size:
            self._robust_snapshots(fr, new[big[new]], None)
            self._start_modes(idx[new], t_s[new], fr.pos[new], fr.cov[new],
                              (anchor_idx[new], anchors[new], valid[new]))  # fmt: skip
            out.pos[new], out.cov[new], out.emitted[new] = fr.pos[new], fr.cov[new], True
        old = np.flatnonzero(started)
        old = old[t_s[old] >= modes.t_s[idx[old]]]  # a frame older than the state: not used
        if old.size == 0:
            return out.pos, out.cov, out.emitted, out.from_tdoa
        # a frame with no snapshot fix (2-3 anchors) that no hypothesis explains is held out
        # (there is nothing to restart at); one with a fix restarts or is absorbed
        p, c = modes.update(idx[old], t_s[old], anchor_idx[old], anchors[old], tdoa_m[old],
                            valid[old], self.options.sigma_toa_m,
                            hold_unexplained=~have_fix[old])  # fmt: skip
        out.pos[old], out.cov[old], out.emitted[old], out.from_tdoa[old] = p, c, True, True
        quiet = np.zeros(K, dtype=bool)
        quiet[old] = modes.quiet[idx[old]]
        ko = idx[old]
        due = (t_s[old] - self.judged_t_s[ko] >= MODES_JUDGE_INTERVAL_S) | modes.unexplained[ko] \
            | modes.lost[ko]  # fmt: skip
        loud = old[big[old] & ~quiet[old] & due]
        self.judged_t_s[idx[loud]] = t_s[loud]
        self._robust_snapshots(fr, loud, out.pos[loud])
        old = self._modes_restarts(fr, out, old)
        unsolved = big.copy()
        unsolved[loud] = False  # a big frame not re-solved this epoch judges nothing
        self._modes_agreement(fr, out, old[have_fix[old] & ~fr.judge[old] & ~unsolved[old]])
        self.disagree_since[idx[old[quiet[old] & big[old]]]] = np.nan  # agrees: clock stops
        self._modes_lockout(fr, out, old[fr.judge[old]])
        return out.pos, out.cov, out.emitted, out.from_tdoa

    def _robust_snapshots(self, fr: _ModesFrame, rows: IntArray, seed: FloatArray | None) -> None:
        """Re-solve the frames rows robustly (seeded at their C-T fix and at seed (R, 3), the
        bank's estimate): fr.pos, fr.cov take the fit where it converged, fr.judge marks the
        fits >= ROBUST_START_MIN_INLIERS anchors agree with."""
        if rows.size == 0:
            return
        s2 = np.full((rows.size, 3), np.nan) if seed is None else seed
        rf = robust_fix(fr.anchors[rows], fr.tdoa_m[rows], fr.valid[rows],
                        np.stack([fr.pos[rows], s2], axis=1), self.options.sigma_toa_m,
                        self.options.mckf_sigma)  # fmt: skip
        fr.pos[rows] = np.where(rf.ok[:, None], rf.pos, fr.pos[rows])
        fr.cov[rows] = np.where(rf.ok[:, None, None], rf.cov, fr.cov[rows])
        fr.judge[rows] = rf.ok & (rf.n_inliers >= ROBUST_START_MIN_INLIERS)

    def _restart_modes_at(self, fr: _ModesFrame, out: _ModesOut, rows: IntArray) -> None:
        """Restart the tags of frames rows at their (robust) snapshot fixes; output the fix."""
        self._start_modes(fr.idx[rows], fr.t_s[rows], fr.pos[rows], fr.cov[rows],
                          (fr.anchor_idx[rows], fr.anchors[rows], fr.valid[rows]))  # fmt: skip
        out.pos[rows], out.cov[rows], out.from_tdoa[rows] = fr.pos[rows], fr.cov[rows], False

    def _modes_restarts(self, fr: _ModesFrame, out: _ModesOut, old: IntArray) -> IntArray:
        """A jump no hypothesis explains, for UNEXPLAINED_FRAMES frames in a row, or a bank that
        lost every hypothesis: restart at the frame's snapshot fix (a frame with none leaves
        the tag to restart at its next fix). An unexplained frame that restarted nothing was
        not taken (ModeBank keeps the prediction): no fix from it. Returns the rows left."""
        modes = self.modes
        assert modes is not None
        ko = fr.idx[old]
        run = np.where(modes.unexplained[ko], self.unexplained_run[ko] + 1, 0)
        self.unexplained_run[ko] = run
        need = np.where(fr.n_anchors[old] >= ROBUST_START_MIN_INLIERS, UNEXPLAINED_FRAMES,
                        UNEXPLAINED_FRAMES_SMALL)  # fmt: skip
        jump, lost, have = run >= need, modes.lost[ko], fr.have_fix[old]
        redo = (jump | lost) & have
        if np.any(redo):
            self._restart_modes_at(fr, out, old[redo])
            self.restart_reasons["jump"] += int(np.count_nonzero(jump & ~lost & redo))
            self.restart_reasons["lost"] += int(np.count_nonzero(lost & redo))
        gone = lost & ~have
        if np.any(gone):  # no fix to restart at: not emitted, restarted at the next fix
            g = old[gone]
            self.started[fr.idx[g]] = False
            out.emitted[g] = out.from_tdoa[g] = False
            self.restart_reasons["lost"] += int(g.size)
        old = old[~redo & ~gone]
        refused = modes.unexplained[fr.idx[old]] & ~fr.have_fix[old]
        if np.any(refused):
            r = old[refused]
            out.emitted[r] = out.from_tdoa[r] = False
            self.refused_t_s[fr.idx[r]] = fr.t_s[r]
        return old[~refused]

    def _modes_agreement(self, fr: _ModesFrame, out: _ModesOut, so: IntArray) -> None:
        """The C-T fixes of small frames judge by agreement (AGREE_*): inside RESET_GATE_NIS of
        S = P_bank + R_fix, an exponential average over AGREE_TAU_S; below AGREE_FLOOR for a
        mature track, the tag restarts at its fix (a "disagree" restart)."""
        if so.size == 0:
            return
        ks, t = fr.idx[so], fr.t_s[so]
        r_ = fr.pos[so] - out.pos[so]
        S_ = out.cov[so] + fr.cov[so]
        ok_ = np.all(np.isfinite(S_), axis=(1, 2)) & np.all(np.isfinite(r_), axis=1)
        r_ = np.where(ok_[:, None], r_, 0.0)
        S_ = np.where(ok_[:, None, None], S_, np.eye(3))
        d2 = np.einsum("ki,ki->k", r_, np.linalg.solve(S_, r_[..., None])[..., 0])
        inside = ok_ & (d2 <= RESET_GATE_NIS)
        a = -np.expm1(-np.maximum(t - self.agree_t_s[ks], 0.0) / AGREE_TAU_S)
        self.agree[ks] += a * (inside - self.agree[ks])
        self.agree_t_s[ks] = t
        lost_faith = (self.agree[ks] < AGREE_FLOOR) & (t - self.started_at[ks] >= AGREE_MATURE_S)
        if np.any(lost_faith):
            self._restart_modes_at(fr, out, so[lost_faith])
            self.restart_reasons["disagree"] += int(np.count_nonzero(lost_faith))

    def _modes_lockout(self, fr: _ModesFrame, out: _ModesOut, jo: IntArray) -> None:
        """Robust snapshots that disagree with the bank for MODES_LOCKOUT_S restart it."""
        if jo.size == 0:
            return
        locked, _ = self._disagree(fr.idx[jo], fr.t_s[jo], fr.pos[jo], fr.cov[jo], out.pos[jo],
                                   out.cov[jo], MODES_LOCKOUT_S)  # fmt: skip
        if np.any(locked):
            self._restart_modes_at(fr, out, jo[locked])
            self.restarts += int(np.count_nonzero(locked))

    def _start_modes(
        self, idx: IntArray, t_s: FloatArray, pos: FloatArray, cov: FloatArray,
        frame: tuple[IntArray, FloatArray, BoolArray] | None = None,
    ) -> None:  # fmt: skip
        """(Re)start tags in the mode bank at fixes; frame = (anchor_idx, anchors, valid) of the
        fixes' frames starts the modes from their stationary distribution (`ModeBank.start`)."""
        assert self.modes is not None
        c = cov.copy()
        k = np.arange(3)
        c[:, k, k] = np.maximum(c[:, k, k], INITIAL_POS_VAR_FLOOR_M2)
        fr = None if frame is None else (*frame, self.options.sigma_toa_m)
        self.modes.start(idx, t_s, pos, c, self.options.speed_sigma_mps, fr)
        self.started[idx] = True
        self.disagree_since[idx] = np.nan
        self.started_at[idx] = t_s
        self.unexplained_run[idx] = 0
        self.agree[idx] = 1.0
        self.agree_t_s[idx] = t_s

    def start(self, idx: IntArray, t_s: FloatArray, pos: FloatArray, cov: FloatArray) -> None:
        """Start (or restart) tracks from externally solved positions (async initialisation)."""
        self._start(idx, t_s, pos, cov)

    def snapshot_check(
        self, idx: IntArray, t_s: FloatArray, pos: FloatArray, cov: FloatArray
    ) -> BoolArray:
        """Tight coupling: start new tracks at snapshot fixes and restart locked-out ones.

        Call with the snapshot fixes of an epoch before `frames`; returns the mask of fixes that
        (re)started a track (their frame must not be applied again).
        """
        new = ~self.started[idx]
        if np.any(new):
            self._start(idx[new], t_s[new], pos[new], cov[new])
        done = new.copy()
        old = np.flatnonzero(~new)
        if old.size:
            fwd = self._predict(idx[old], t_s[old])
            use = old[fwd]
            if use.size:
                done[use] = self._lockout(idx[use], t_s[use], pos[use], cov[use])
        return done

    def robust_check(
        self, idx: IntArray, t_s: FloatArray, anchors: FloatArray, tdoa_m: FloatArray,
        valid: BoolArray, pos: FloatArray, cov: FloatArray,
    ) -> tuple[BoolArray, FloatArray, FloatArray, FloatArray]:  # fmt: skip
        """`snapshot_check` with a robust snapshot (roadtwin.geometry.robust) of each frame.

        The frame is re-solved in the TOA domain with the correntropy kernel, seeded at its C-T
        fix pos and at the track's prediction, so an obstructed anchor cannot drag the fix that
        judges the track (a plain C-T fix would restart a good track onto a biased fix). Where
        the robust fit fails, the C-T fix (pos, cov) stands. Returns (restarted or started mask,
        the fixes used, their covariances, and the robust fixes to offer the MC-EKF as a second
        start: NaN unless >= ROBUST_START_MIN_INLIERS anchors agree with the fit).
        """
        pred = np.full(pos.shape, np.nan)
        old = np.flatnonzero(self.started[idx])
        if old.size:
            fwd = self._predict(idx[old], t_s[old])
            pred[old[fwd]] = self.tracker.x[idx[old[fwd]], :3]
        rf = robust_fix(anchors, tdoa_m, valid, np.stack([pos, pred], axis=1),
                        self.options.sigma_toa_m, self.options.mckf_sigma)  # fmt: skip
        use_pos = np.where(rf.ok[:, None], rf.pos, pos)
        use_cov = np.where(rf.ok[:, None, None], rf.cov, cov)
        done = self.snapshot_check(idx, t_s, use_pos, use_cov)
        # as a start for the MC-EKF only where the frame can out-vote a bad anchor
        redundant = rf.ok & (rf.n_inliers >= ROBUST_START_MIN_INLIERS)
        start = np.where(redundant[:, None], rf.pos, np.nan)
        return done, use_pos, use_cov, start

    def counters(self) -> dict[str, int]:
        out = self.tracker.gate.totals()
        out["track_restarts"] = self.restarts
        for reason, n in self.restart_reasons.items():
            out[f"track_restarts_{reason}"] = n
        out["lockin_inflations"] = int(self.tracker.lockin_inflations.sum())
        return out
