"""Tightly coupled TDOA tracking: a constant-velocity state updated directly from TDOAs.

Unlike the loosely coupled chain (snapshot solver -> KF on positions), the filter consumes each
TDOA itself, so it works with

(a) asynchronous input: one anchor pair at a time, each at its own instant (TDOA2/TDOA3 style),
(b) blinks heard by fewer than 4 anchors (1-2 TDOAs, no snapshot fix possible),
(c) full synchronous frames (correlated TDOAs, reference anchor 0).

State per tag: x = [p (3), v (3)], constant-velocity model with white-acceleration noise
(`roadtwin.geometry.kalman.cv_transition`, `cv_process_noise`).

Measurement model (`roadtwin.geometry.tdoa.pair_model`, paper eq. 1):
    d_ab = h(p) + r = |p - b| - |p - a| + r,   dh/dx = [ (p-b)/|p-b| - (p-a)/|p-a| , 0 0 0 ]
Linearised at the prior x_bar (an EKF): d - h(x_bar) + H x_bar = H x + r, i.e. a linear
measurement z_lin = residual + H x_bar with the Jacobian H evaluated at the prior.
Plain variant: the Kalman update (`kf_update`). Robust variant ("MC-EKF"): the MCKF fixed-point
update (`mckf_update`, paper eq. 12-21, Chen et al. 2017) applied to the same linearised model.

Synchronous frames under the robust variant are updated in the TOA domain: with rho_0 = 0 and
rho_i = d_i, every heard anchor gives rho_i = |p - a_i| + beta + n_i with independent n_i and a
common nuisance offset beta (beta = -(R_0 + n_0)), so the state is augmented with a diffuse beta
for the update. Eliminating beta gives back the correlated TDOA model (frame_covariance); keeping
it makes the MCKF's kernel weights belong to single anchors: an obstructed anchor (the reference
included) is down-weighted alone instead of dragging every TDOA of its frame.

Each measurement first passes a `TdoaOutlierGate` (physical plausibility, then NIS; the robust
frame update skips the NIS test, its kernel does that job per anchor).
Initialisation is the caller's job: give x0, P0 (see `initial_state`, `initial_covariance`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roadtwin.errors import GeometryError, InputError
from roadtwin.geometry.gating import TdoaOutlierGate
from roadtwin.geometry.kalman import cv_process_noise, cv_transition, kf_predict, kf_update
from roadtwin.geometry.mckf import (
    DEFAULT_EPS,
    DEFAULT_MAX_ITER,
    DEFAULT_PRIOR_WEIGHT_FLOOR,
    DEFAULT_SIGMA,
    mckf_update,
)
from roadtwin.geometry.tdoa import frame_covariance, frame_model, pair_model

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: State size: position and velocity in 3-D.
STATE_DIM = 6
#: Default white-acceleration PSD (m^2/s^3): a roadheader or a walking test tag changes speed by
#: a few cm/s per second; q = 0.05 lets v drift ~0.22 m/s in one second (sqrt(q * 1 s)).
DEFAULT_ACCEL_PSD = 0.05
#: Lock-in watch of the robust variant (`TdoaTracker._watch_lockin`): time constant (s) of the
#: smoothed share of measurements the kernel keeps, the share under which the prior is deemed
#: wrong (in line of sight ~0.95 are kept; with 2 of 8 anchors obstructed ~0.75; a dragged
#: state rejects nearly all), and the variance added to P then: NLOS excursions are decimetres,
#: so (0.5 m)^2 lets the anchors' consensus win within a few updates; velocity (0.5 m/s)^2.
LOCKIN_TAU_S = 0.5
LOCKIN_SHARE = 0.25
LOCKIN_POS_VAR_M2 = 0.25
LOCKIN_VEL_VAR_M2S2 = 0.25
#: A joint robust pair update skips the NIS gate from this many pairs on: a ring of 8 anchors
#: once round, where an obstructed anchor spoils 2 pairs and 6 out-vote them.
JOINT_ROBUST_MIN_PAIRS = 8
#: The robust frame update works in the TOA domain on frames where this many anchors take
#: part; smaller frames, where no anchor can be out-voted, are updated on the correlated TDOAs
#: (paper lab, 4 anchors, NLOS: its partial blinks in the TOA domain made the MCKF 87 cm
#: against 64 cm).
TOA_DOMAIN_MIN_ANCHORS = 6
#: Prior variance of the nuisance clock offset beta of a TOA-domain frame update (m^2): 100 m
#: std is diffuse against any range in a site, yet keeps the Cholesky factors well conditioned.
BETA_PRIOR_VAR_M2 = 1.0e4


def initial_state(pos_m: ArrayLike, vel_mps: ArrayLike | None = None) -> FloatArray:
    """x0 (T, 6) from positions (T, 3) (e.g. a Chan/Taylor fix) and optional velocities."""
    p = np.atleast_2d(np.asarray(pos_m, dtype=float))
    v = np.zeros_like(p) if vel_mps is None else np.broadcast_to(vel_mps, p.shape)
    return np.concatenate([p, v], axis=1)


def initial_covariance(
    n_tags: int, pos_sigma_m: float | ArrayLike, vel_sigma_mps: float | ArrayLike
) -> FloatArray:
    """P0 (T, 6, 6) = diag(s_p^2 I3, s_v^2 I3); sigmas scalar or (T,)."""
    sp = np.broadcast_to(np.asarray(pos_sigma_m, dtype=float), (n_tags,))
    sv = np.broadcast_to(np.asarray(vel_sigma_mps, dtype=float), (n_tags,))
    P0 = np.zeros((n_tags, STATE_DIM, STATE_DIM))
    idx = np.arange(3)
    P0[:, idx, idx] = (sp**2)[:, None]  # position variances
    P0[:, 3 + idx, 3 + idx] = (sv**2)[:, None]  # velocity variances
    return P0


class TdoaTracker:
    """Batched tightly coupled TDOA tracker (EKF or MC-EKF) for T tags.

    x0 (T, 6) or (6,); P0 (T, 6, 6) or (6, 6); t0_s scalar or (T,): time of x0 per tag.
    robust: use the MCKF update (kernel bandwidth `sigma`, whitened units) instead of the KF.
    adaptive_kernel: widen the measurement kernel to sigma * sqrt(s_k / R_kk) (innovation
    units). It avoids the MCKF lock-out (a filter whose P grew large rejecting correct TDOAs,
    because Chen's kernel whitens by R only) but gives up most of the NLOS robustness on our
    test tracks, so it is off by default; the NIS gate's reopening is the recovery path.
    gate: outlier gate; by default a `TdoaOutlierGate(T)` with its default thresholds.

    Cycle per tag: `predict_to(t)` then `update_pairs(...)` / `update_frame(...)` with the
    measurements taken at t. Attributes: x (T, 6), P (T, 6, 6), t_s (T,),
    n_iter (T,) fixed-point iterations of the last robust update (0 when none).
    """

    def __init__(
        self,
        x0: ArrayLike,
        P0: ArrayLike,
        t0_s: float | ArrayLike,
        accel_psd: float = DEFAULT_ACCEL_PSD,
        robust: bool = True,
        sigma: float = DEFAULT_SIGMA,
        adaptive_kernel: bool = False,
        gate: TdoaOutlierGate | None = None,
        eps: float = DEFAULT_EPS,
        max_iter: int = DEFAULT_MAX_ITER,
    ) -> None:
        x = np.atleast_2d(np.array(x0, dtype=float))
        if x.shape[1] != STATE_DIM:
            raise GeometryError(f"x0 must be (T, {STATE_DIM}), got {x.shape}")
        T = x.shape[0]
        P = np.array(np.broadcast_to(P0, (T, STATE_DIM, STATE_DIM)), dtype=float)
        self.x = x
        self.P = P
        self.t_s = np.array(np.broadcast_to(np.asarray(t0_s, dtype=float), (T,)))
        self.accel_psd = accel_psd
        self.robust = robust
        self.sigma = sigma
        self.adaptive_kernel = adaptive_kernel
        self.eps = eps
        self.max_iter = max_iter
        self.gate = TdoaOutlierGate(T) if gate is None else gate
        if self.gate.n_tags != T:
            raise GeometryError(f"gate is for {self.gate.n_tags} tags, tracker has {T}")
        self.n_iter = np.zeros(T, dtype=np.int_)
        self.inlier_share = np.ones(T)
        self.share_t_s = self.t_s.copy()
        self.lockin_inflations = np.zeros(T, dtype=np.int_)

    @property
    def n_tags(self) -> int:
        return int(self.x.shape[0])

    @property
    def position(self) -> FloatArray:
        """(T, 3) current position estimates."""
        return self.x[:, :3]

    def _tags(self, tag_index: ArrayLike | None) -> NDArray[np.int_]:
        if tag_index is None:
            return np.arange(self.n_tags)
        tag = np.atleast_1d(np.asarray(tag_index))
        if not np.issubdtype(tag.dtype, np.integer):
            raise InputError("tag_index", "must be integers")
        if tag.size and (tag.min() < 0 or tag.max() >= self.n_tags):
            raise InputError("tag_index", f"out of range 0..{self.n_tags - 1}")
        return tag.astype(np.int_)

    # ---------------------------------------------------------------------------------------
    # prediction
    # ---------------------------------------------------------------------------------------

    def predict_to(self, t_s: float | ArrayLike, tag_index: ArrayLike | None = None) -> None:
        """Propagate the selected tags (all by default) to time t_s (scalar or per tag).

        Each tag has its own dt = t_s - t_tag (variable dt: asynchronous input). dt = 0 is a
        no-op; a negative dt (time going backwards) raises InputError.
        """
        tag = self._tags(tag_index)
        if np.unique(tag).size != tag.size:
            raise InputError("tag_index", "repeated tag in predict_to")
        t = np.broadcast_to(np.asarray(t_s, dtype=float), tag.shape)
        dt = t - self.t_s[tag]
        if np.any(~np.isfinite(dt)) or np.any(dt < 0):
            raise InputError("t_s", "time must be finite and not earlier than the tag's state")
        F = cv_transition(dt)  # constant velocity, per tag dt
        Q = cv_process_noise(dt, self.accel_psd)  # white acceleration over dt
        self.x[tag], self.P[tag] = kf_predict(self.x[tag], self.P[tag], F, Q)  # eq. 11
        self.t_s[tag] = t

    # ---------------------------------------------------------------------------------------
    # updates
    # ---------------------------------------------------------------------------------------

    def _apply(
        self, tags: NDArray[np.int_], z: FloatArray, H: FloatArray, R: FloatArray, s: FloatArray,
        x_start: FloatArray | None = None, robust: bool | None = None,
    ) -> None:  # fmt: skip
        """One (robust) Kalman update of the unique tags `tags` with linear z (U, m).

        s (U, m): innovation variances diag(H P H^T + R) (padding rows: 1), for the kernel.
        x_start (U, S, 6): extra starting points of the robust fixed point (NaN rows: none).
        robust: override the tracker's variant for this update (None: the tracker's).
        """
        robust = self.robust if robust is None else robust
        if robust:
            U, m = z.shape
            sig = np.full((U, STATE_DIM + m), self.sigma)
            if self.adaptive_kernel:
                # measurement bandwidth in innovation units: sigma * sqrt(s_k / R_kk)
                sig[:, STATE_DIM:] *= np.sqrt(s / np.diagonal(R, axis1=1, axis2=2))
            res = mckf_update(self.x[tags], self.P[tags], z, H, R, sig, self.eps, self.max_iter,
                              start="huber", x_start=x_start,
                              prior_weight_floor=DEFAULT_PRIOR_WEIGHT_FLOOR)  # fmt: skip
            self.n_iter[tags] = res.n_iter
        else:
            res = kf_update(self.x[tags], self.P[tags], z, H, R)
        if not (np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.P))):
            raise GeometryError("TDOA update produced a non-finite state")
        self.x[tags] = res.x
        self.P[tags] = 0.5 * (res.P + np.swapaxes(res.P, 1, 2))  # keep it symmetric (round-off)
        if robust:
            real = np.any(H != 0.0, axis=2)  # padding rows have H = 0
            self._watch_lockin(tags, res.weights[:, STATE_DIM:], real)

    def _watch_lockin(self, tags: NDArray[np.int_], w: FloatArray, real: BoolArray) -> None:
        """Track the share of measurements the kernel keeps (weight >= 1/2) per tag, smoothed
        over LOCKIN_TAU_S; when it falls below LOCKIN_SHARE the prior, not the anchors, is what
        is wrong (a state dragged by an NLOS majority, defended by its own small covariance):
        inflate P so the next updates can follow the anchors' consensus again."""
        share = np.sum((w >= 0.5) & real, axis=1) / np.maximum(real.sum(axis=1), 1)
        dt = np.maximum(self.t_s[tags] - self.share_t_s[tags], 0.0)
        alpha = 1.0 - np.exp(-dt / LOCKIN_TAU_S)
        f = (1.0 - alpha) * self.inlier_share[tags] + alpha * share
        locked = f < LOCKIN_SHARE
        if np.any(locked):
            k = tags[locked]
            i3 = np.arange(3)
            self.P[k[:, None], i3, i3] += LOCKIN_POS_VAR_M2
            self.P[k[:, None], 3 + i3, 3 + i3] += LOCKIN_VEL_VAR_M2S2
            f[locked] = 1.0
            self.lockin_inflations[k] += 1
        self.inlier_share[tags] = f
        self.share_t_s[tags] = self.t_s[tags]

    def update_pairs(
        self,
        tag_index: ArrayLike,
        anchor_a: ArrayLike,
        anchor_b: ArrayLike,
        tdoa_m: ArrayLike,
        var_m2: ArrayLike,
        tau_s: ArrayLike | None = None,
        start_pos: ArrayLike | None = None,
    ) -> BoolArray:
        """Update from K independent TDOAs d_k = |p(t_k) - b_k| - |p(t_k) - a_k|.

        tag_index (K,) ints (a tag may repeat: its pairs are applied jointly, with independent
        noise, i.e. diagonal R); anchor_a, anchor_b (K, 3); tdoa_m (K,); var_m2 (K,) noise
        variances. Returns the accepted mask (K,) of the gate.

        tau_s (K,): how long before the tag's state time t each pair was taken (default 0: at t).
        A window of pairs taken at different instants is then one joint update at its last
        instant, motion-compensated through the constant-velocity model: p(t_k) = p - v tau_k,
        so h_k = |p - v tau_k - b_k| - |p - v tau_k - a_k| and dh_k/dx = [g_k, -tau_k g_k] with
        g_k = u(p_k - b_k) - u(p_k - a_k) (eq. 1 at p_k). Jointly, the robust variant's kernel
        can out-vote the pairs of an obstructed anchor, which one pair at a time it cannot; the
        NIS gate is then skipped for tags with >= JOINT_ROBUST_MIN_PAIRS pairs (the kernel
        does that job). start_pos (K, 3), robust only: a second starting point of the fixed
        point per tag (a robust window fix; NaN: none; the first row of each tag counts).
        """
        tag = self._tags(tag_index)
        K = tag.shape[0]
        a = np.asarray(anchor_a, dtype=float).reshape(K, 3)
        b = np.asarray(anchor_b, dtype=float).reshape(K, 3)
        d = np.asarray(tdoa_m, dtype=float).reshape(K)
        var = np.broadcast_to(np.asarray(var_m2, dtype=float), (K,))
        tau = np.zeros(K) if tau_s is None else np.broadcast_to(np.asarray(tau_s, float), (K,))
        vel = self.x[tag, 3:]
        pos = self.x[tag, :3] - vel * tau[:, None]  # p(t_k) under constant velocity
        h, Hp = pair_model(pos, a[:, None, :], b[:, None, :])  # h (K,1), H (K,1,3), eq. 1
        h, Hp = h[:, 0], Hp[:, 0, :]
        Hx = np.concatenate([Hp, -tau[:, None] * Hp], axis=1)  # (K, 6)
        resid = d - h  # d - h(x_prior)
        s = np.einsum("ki,kij,kj->k", Hx, self.P[tag], Hx) + var  # H P H^T + var
        n_of_tag = np.bincount(tag, minlength=self.n_tags)[tag]
        statistical = ~(self.robust & (n_of_tag >= JOINT_ROBUST_MIN_PAIRS))
        ok = self.gate.check(self.t_s[tag], tag, a, b, d, resid, s, statistical=statistical)
        if not np.any(ok):
            return ok
        tag_ok, Hx_ok, var_ok = tag[ok], Hx[ok], var[ok]
        z_lin_ok = resid[ok] + np.einsum("ki,ki->k", Hx_ok, self.x[tag_ok])  # residual + H x_bar
        # group the accepted pairs by tag into padded (U, m_max) measurement vectors; padding
        # rows have H = 0, z = 0, R = 1 (no effect on a Kalman or MCKF update)
        tags_u, inv = np.unique(tag_ok, return_inverse=True)
        counts = np.bincount(inv)
        order = np.argsort(inv, kind="stable")
        starts = np.cumsum(counts) - counts
        slot = np.empty_like(inv)
        slot[order] = np.arange(inv.size) - starts[inv[order]]
        U, m = tags_u.size, int(counts.max())
        z = np.zeros((U, m))
        H = np.zeros((U, m, STATE_DIM))
        R = np.broadcast_to(np.eye(m), (U, m, m)).copy()
        z[inv, slot] = z_lin_ok
        H[inv, slot] = Hx_ok
        R[inv, slot, slot] = var_ok
        s_pad = np.ones((U, m))
        s_pad[inv, slot] = s[ok]
        x_start = None
        if start_pos is not None and self.robust:
            sp = np.asarray(start_pos, dtype=float).reshape(K, 3)[ok]
            first = np.zeros(U, dtype=np.int_)
            first[inv[::-1]] = np.arange(inv.size)[::-1]  # first accepted row of each tag
            x_start = np.concatenate([sp[first], self.x[tags_u, 3:]], axis=1)[:, None, :]
        self._apply(tags_u, z, H, R, s_pad, x_start)
        return ok

    def update_frame(
        self,
        tag_index: ArrayLike,
        anchors: ArrayLike,
        tdoa_m: ArrayLike,
        sigma_toa_m: float | ArrayLike,
        valid: ArrayLike | None = None,
        start_pos: ArrayLike | None = None,
    ) -> BoolArray:
        """Update from synchronous frames, anchor 0 the reference: d_i = R_i - R_0 (eq. 1).

        tag_index (F,) distinct tags; anchors (F, M, 3); tdoa_m (F, M-1); sigma_toa_m: TOA
        noise, scalar or (F, M) (gives the correlated covariance of `frame_covariance`);
        valid (F, M-1) marks the TDOAs present (blinks heard by fewer anchors; anchor 0 must
        be heard). start_pos (F, 3), robust variant only: a second starting point of the MCKF
        fixed point (a robust snapshot fix; NaN rows: none), so a consensus of anchors far from
        an overconfident prior can still win. Returns the accepted mask (F, M-1) (False where
        invalid or gated out).
        """
        tag = self._tags(tag_index)
        if np.unique(tag).size != tag.size:
            raise InputError("tag_index", "one frame per tag per update_frame call")
        anc = np.asarray(anchors, dtype=float)
        Fn = tag.shape[0]
        if anc.ndim != 3 or anc.shape[0] != Fn or anc.shape[2] != 3 or anc.shape[1] < 2:
            raise InputError("anchors", f"must be (F={Fn}, M>=2, 3), got {anc.shape}")
        M = anc.shape[1]
        d = np.asarray(tdoa_m, dtype=float)
        if d.shape != (Fn, M - 1):
            raise InputError("tdoa_m", f"must be {(Fn, M - 1)}, got {d.shape}")
        v = np.ones((Fn, M - 1), bool) if valid is None else np.asarray(valid, bool)
        sig = np.asarray(sigma_toa_m, dtype=float)
        R = np.array(np.broadcast_to(frame_covariance(sig, M), (Fn, M - 1, M - 1)))  # Q of eq. 1
        pos = self.x[tag, :3]
        h, Hp = frame_model(pos, anc)  # h (F, M-1), H (F, M-1, 3)
        resid = d - h  # d - h(x_prior)
        s = np.einsum("fki,fij,fkj->fk", Hp, self.P[tag, :3, :3], Hp)  # diag of H P H^T
        s = s + np.diagonal(R, axis1=1, axis2=2)  # ... + R_kk
        ok = np.zeros((Fn, M - 1), bool)
        # per frame, not per padded batch width: the same frame is gated alike in any batch
        m_frame = v.sum(axis=1) + 1
        fi, ki = np.nonzero(v)
        ok[fi, ki] = self.gate.check(
            self.t_s[tag[fi]], tag[fi], anc[fi, 0], anc[fi, ki + 1], d[fi, ki],
            resid[fi, ki], s[fi, ki], statistical=(not self.robust) | (m_frame[fi] < 6),
        )  # fmt: skip
        use = ok.any(axis=1)
        if not np.any(use):
            return ok
        heard = ok.sum(axis=1) + 1  # anchors taking part, the reference included
        toa = use & self.robust & (heard >= TOA_DOMAIN_MIN_ANCHORS)
        if np.any(toa):
            sig_fm = np.broadcast_to(sig, (Fn, M))
            sp = None if start_pos is None else np.asarray(start_pos, dtype=float)[toa]
            self._apply_toa(tag[toa], anc[toa], d[toa], ok[toa], sig_fm[toa], sp)
        use &= ~toa
        if not np.any(use):
            return ok
        okf = ok[use]
        z = np.where(okf, resid[use] + np.einsum("fki,fi->fk", Hp[use], pos[use]), 0.0)
        H = np.zeros((int(use.sum()), M - 1, STATE_DIM))
        H[:, :, :3] = np.where(okf[..., None], Hp[use], 0.0)  # rejected rows -> 0
        Ru = R[use]
        keep = okf[:, :, None] & okf[:, None, :]
        Ru = np.where(keep, Ru, 0.0)  # decouple rejected rows ...
        k = np.arange(M - 1)
        Ru[:, k, k] = np.where(okf, Ru[:, k, k], 1.0)  # ... and give them unit variance
        # a blink heard by < 4 anchors (1-2 TDOAs) gives the kernel nothing to out-vote: it can
        # only trade the prior against the measurement, and Chen's kernel, whitened by R alone,
        # drops a prior grown wider than R. The NIS gate does the rejecting there, and the
        # update is the EKF's (paper lab NLOS: MCKF 74 -> 66 cm, KF 53 cm)
        kernel = None if np.all(heard[use] >= 4) else False
        if kernel is False and np.any(heard[use] >= 4):
            big = heard[use] >= 4
            tu, su = tag[use], np.where(okf, s[use], 1.0)
            self._apply(tu[big], z[big], H[big], Ru[big], su[big])
            self._apply(tu[~big], z[~big], H[~big], Ru[~big], su[~big], robust=False)
            return ok
        self._apply(tag[use], z, H, Ru, np.where(okf, s[use], 1.0), robust=kernel)
        return ok

    def _apply_toa(
        self, tags: NDArray[np.int_], anc: FloatArray, d: FloatArray, ok: BoolArray,
        sigma_toa_m: FloatArray, start_pos: FloatArray | None = None,
    ) -> None:  # fmt: skip
        """Robust frame update in the TOA domain (module docstring), unique tags (U,).

        anc (U, M, 3) reference first; d (U, M-1); ok (U, M-1) TDOAs that passed the gate (the
        reference takes part when any did); sigma_toa_m (U, M) or broadcastable.
        Augmented state [p, v, beta]; rho = [0, d]; h_i = |p - a_i| + beta;
        H_i = [(p - a_i)^T / |p - a_i|, 0 0 0, 1]; R = diag(s_i^2) (independent TOA noise).
        """
        U, M = anc.shape[0], anc.shape[1]
        n = STATE_DIM + 1
        x = self.x[tags]
        p = x[:, :3]
        diff = p[:, None, :] - anc  # p - a_i, (U, M, 3)
        rng_i = np.linalg.norm(diff, axis=-1)  # R_i = |p - a_i|
        u = diff / np.maximum(rng_i, 1e-9)[..., None]  # dR_i/dp
        rho = np.concatenate([np.zeros((U, 1)), d], axis=1)
        used = np.concatenate([np.ones((U, 1), bool), ok], axis=1)
        beta0 = _offset(rho, rng_i, used)
        xa = np.concatenate([x, beta0[:, None]], axis=1)
        Pa = np.zeros((U, n, n))
        Pa[:, :STATE_DIM, :STATE_DIM] = self.P[tags]
        Pa[:, STATE_DIM, STATE_DIM] = BETA_PRIOR_VAR_M2
        H = np.zeros((U, M, n))
        H[:, :, :3] = u
        H[:, :, STATE_DIM] = 1.0
        z = rho - (rng_i + beta0[:, None]) + np.einsum("umk,uk->um", H, xa)  # residual + H x_bar
        H = np.where(used[..., None], H, 0.0)  # unused anchors: padding rows
        z = np.where(used, z, 0.0)
        var = np.broadcast_to(np.asarray(sigma_toa_m, dtype=float), (U, M)) ** 2
        R = np.zeros((U, M, M))
        k = np.arange(M)
        R[:, k, k] = np.where(used, var, 1.0)
        x_start = None
        if start_pos is not None:
            sp = np.asarray(start_pos, dtype=float)
            have = np.all(np.isfinite(sp), axis=1)
            beta_s = np.full(U, np.nan)
            if np.any(have):
                rng_s = np.linalg.norm(sp[have, None, :] - anc[have], axis=-1)
                beta_s[have] = _offset(rho[have], rng_s, used[have])
            x_start = np.concatenate([sp, x[:, 3:], beta_s[:, None]], axis=1)[:, None, :]
        res = mckf_update(xa, Pa, z, H, R, self.sigma, self.eps, self.max_iter, start="huber",
                          x_start=x_start, prior_weight_floor=DEFAULT_PRIOR_WEIGHT_FLOOR)  # fmt: skip
        if not (np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.P))):
            raise GeometryError("TDOA update produced a non-finite state")
        self.n_iter[tags] = res.n_iter
        self.x[tags] = res.x[:, :STATE_DIM]
        Pn = res.P[:, :STATE_DIM, :STATE_DIM]
        self.P[tags] = 0.5 * (Pn + np.swapaxes(Pn, 1, 2))  # keep it symmetric (round-off)
        self._watch_lockin(tags, res.weights[:, n:], used)


def _offset(rho: FloatArray, rng_i: FloatArray, used: BoolArray) -> FloatArray:
    """Start value of the TOA-domain offset beta: the median of rho_i - R_i over the anchors used
    (a median, so an obstructed anchor does not shift it)."""
    r = np.where(used, rho - rng_i, np.nan)
    return np.nan_to_num(np.nanmedian(r, axis=1))
