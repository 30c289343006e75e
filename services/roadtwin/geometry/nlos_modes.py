"""Per-link NLOS modes: a bank of Kalman filters over clear/obstructed hypotheses.

Why. With 4 anchors a synchronous frame holds 3 TDOAs for 3 unknowns: no snapshot can tell a
biased anchor from the others, and a robust kernel cannot out-vote it (there is nothing to
out-vote it with). Time can: under the motion model a range cannot jump 0.5 m in 0.1 s, so the
step at the start of an obstruction names its link (a step in TDOA k alone: anchor k; the
same step in every TDOA: the reference), and the bias is then carried as a state while the
episode lasts, and dropped at the step back.

Model. Each tag-anchor link l is clear (range bias b_l = 0) or obstructed (b_l > 0, constant over
the episode but for a slow walk, plus an extra spread per reception), and switches as a
two-state Markov chain in continuous time with mean sojourns T_c (clear) and T_o (obstructed):
over dt the switch probabilities are 1 - exp(-dt / T) (the channel of roadtwin.sim.channel).
Given the modes m_l, the frame with reference anchor 0 is (paper eq. 1 with link biases)

    d_k = (|p - a_k| + m_k b_k) - (|p - a_0| + m_0 b_0) + n_k - n_0,
    var(n_l) = sigma_toa^2 + m_l sigma_x^2,

linear-Gaussian in x = [p, v, b_1 .. b_M] once linearised at the prior (an EKF).

Filter. The posterior is a mixture over mode histories (a jump-Markov linear system). The bank
keeps, per tag, the N most probable mode vectors ("hypotheses"), each with its Kalman filter
(Rao-Blackwellised: the biases are Kalman states, the modes the discrete part; Bar-Shalom, Li,
Kirubarajan 2001, ch. 11). Each epoch every hypothesis spawns its children: no change, or one
heard link flipped (clear -> obstructed: b ~ N(mu_b, s_b^2); obstructed -> clear: b = 0). A
child's weight is

    w_child = w_parent * P(transition) * N(nu; 0, S)        (innovation likelihood),

children with the same mode vector are merged by moment matching (GPB1), and the N heaviest
kept. The published estimate is the mixture's mean and covariance. Liao and Chen (IEEE Trans.
Veh. Technol. 55(4), 2006) track LOS/NLOS per base station with an IMM in the same spirit.

Update inside a hypothesis: the Kalman update, or with kernel_sigma the MCKF's fixed point
(roadtwin.geometry.mckf, paper eq. 12-21) on the same linearised model; the weights above stay
the Gaussian model's likelihoods. Measured on the simulated sites, the kernel adds nothing here
(paper lab NLOS 6.6 cm either way, roadway 9.9 cm against 8.7) at 4x the cost: the drop
children already take the gross errors, so the locator uses Kalman updates.

Cost: children are screened before their update. The flips to obstructed and the drops are
ranked by closed-form estimates of their likelihood (rank-one changes of the stay child's S),
and only the stay and clear-going children and the 2N best of the rest per tag are updated
(roadway, 21 anchors, 3 tags: 3x faster than updating every child; the RMSE 8.6 -> 13.8 cm
on the worst seed, the same on the others).

Pure numpy, no I/O, vectorised over tags; all arrays are owned by the caller's `ModeBank`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roadtwin.errors import GeometryError, InputError
from roadtwin.geometry.kalman import cv_process_noise, cv_transition
from roadtwin.geometry.mckf import DEFAULT_PRIOR_WEIGHT_FLOOR, mckf_update
from roadtwin.geometry.motion import adapt_accel_psd
from roadtwin.geometry.nlos_prior import NlosModeModel
from roadtwin.geometry.tdoa import frame_covariance, frame_model

__all__ = ["KIN_DIM", "P_UNEXPLAINED", "ModeBank", "NlosModeModel"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int_]

#: Kinematic state size: position and velocity.
KIN_DIM = 6
#: Children updated per tag beyond the stay and clear-going ones, in hypotheses: the best by
#: their screening estimate.
SCREEN_KEEP = 2
#: A frame is "unexplained" when even its best child's innovation is this improbable under
#: the model: chi^2(dof) tail probability of the child's NIS (a jump no hypothesis explains:
#: a machine driven back, a tag carried off). The caller decides what to do with it.
P_UNEXPLAINED = 1e-6
#: Single-hypothesis gating (issue 23, the cost of the bank): a bank whose heaviest hypothesis
#: holds this weight keeps it alone, and while a frame agrees with it (chi^2 tail of the NIS at
#: least SINGLE_GATE_P) that one Kalman update is the whole epoch; a frame outside the gate
#: runs the bank, which spawns the flips from the same prior.
SINGLE_WEIGHT = 0.98
SINGLE_GATE_P = 1e-3
SINGLE_CHILD_SHARE = 0.02
#: ... on frames of at least this many anchors: with 4-5 a frame cannot out-vote one biased
#: link, the closed-form suspicion misses slow onsets, and the single update cost the 10-minute
#: paper-lab run (tests/test_longrun.py) its share of good NLOS poses (0.56 < 0.65 in minute 7).
SINGLE_MIN_ANCHORS = 6
#: Floor on a transition probability before its log: P(flip) = 1 - exp(-dt/T) is 0 at dt = 0
#: and its log must stay finite (log P(stay) = -dt/T is computed exactly, never log1p(-1)).
_P_FLOOR = 1e-300
#: log(2 pi), for the Gaussian densities of unit padding rows.
_LOG_2PI = float(np.log(2.0 * np.pi))
#: Random 64-bit weights that turn a mode vector into a key for merging (a sum that wraps:
#: equal vectors give equal keys; two different ones collide with probability ~2^-64).
_KEY_RNG = np.random.default_rng(0x5EED)


class ModeBank:
    """Hypothesis bank of T tags over the M anchors of a site (global anchor indices 0..M-1).

    Arrays (N = model.hypotheses, S = min(model.bias_slots, M), n = 6 + S): x (T, N, n),
    P (T, N, n, n), mode (T, N, M) bool, slot (T, N, S) the anchor whose bias each slot holds
    (-1: free; sorted, free last, so equal mode vectors have equal layouts), logw (T, N)
    normalised log weights (-inf: empty hypothesis), t_s (T,).
    A tag's bank starts at a position fix (`start`); `update` takes one synchronous frame per tag.
    kernel_sigma: None for Kalman updates inside the hypotheses, else the MCKF kernel bandwidth
    (whitened units; kernel_start as `mckf_update`'s start).
    """

    def __init__(
        self, n_tags: int, n_anchors: int, accel_psd: float, model: NlosModeModel | None = None,
        kernel_sigma: float | None = None, kernel_start: str = "prior", gated: bool = True,
        adaptive_q: bool = False,
    ) -> None:  # fmt: skip
        if n_anchors < 2:
            raise GeometryError("a mode bank needs at least 2 anchors")
        self.model = NlosModeModel() if model is None else model
        self.accel_psd = accel_psd
        self.kernel_sigma = kernel_sigma
        self.kernel_start = kernel_start
        self.n_anchors = n_anchors
        S = min(self.model.bias_slots, n_anchors)
        N, n = self.model.hypotheses, KIN_DIM + S
        self.x = np.zeros((n_tags, N, n))
        self.P = np.zeros((n_tags, N, n, n))
        self.mode = np.zeros((n_tags, N, n_anchors), dtype=bool)
        self.slot = np.full((n_tags, N, S), -1, dtype=np.int_)
        self.logw = np.full((n_tags, N), -np.inf)
        self.t_s = np.zeros(n_tags)
        #: Per tag, of its last update: even the best child left the frame unexplained
        #: (P_UNEXPLAINED), and the bank lost every hypothesis (no finite child; the state
        #: was kept at its prediction and the tag must be restarted by the caller).
        self.unexplained = np.zeros(n_tags, dtype=bool)
        self.lost = np.zeros(n_tags, dtype=bool)
        #: Per tag, of its last update: the single hypothesis took the frame (`_single_step`).
        self.quiet = np.zeros(n_tags, dtype=bool)
        #: Single-hypothesis gating on (SINGLE_WEIGHT, SINGLE_GATE_P); off: the bank every epoch.
        self.gated = gated
        #: Per-tag white-acceleration PSD, learnt from the single hypothesis' uncontested
        #: updates when adaptive_q (roadtwin.geometry.motion), else accel_psd throughout.
        self.q = np.full(n_tags, float(accel_psd))
        self.adaptive_q = adaptive_q
        self._key_w = _KEY_RNG.integers(1, 2**63, size=n_anchors, dtype=np.uint64) | np.uint64(1)

    @property
    def n_tags(self) -> int:
        return int(self.x.shape[0])

    def grow(self, n_tags: int) -> None:
        """Make room for more tags (a service learns tags as they appear)."""
        extra = n_tags - self.n_tags
        if extra <= 0:
            return
        N, n = self.x.shape[1], self.x.shape[2]
        self.x = np.concatenate([self.x, np.zeros((extra, N, n))])
        self.P = np.concatenate([self.P, np.zeros((extra, N, n, n))])
        self.mode = np.concatenate([self.mode, np.zeros((extra, N, self.n_anchors), bool)])
        S = self.slot.shape[2]
        self.slot = np.concatenate([self.slot, np.full((extra, N, S), -1, dtype=np.int_)])
        self.logw = np.concatenate([self.logw, np.full((extra, N), -np.inf)])
        self.t_s = np.concatenate([self.t_s, np.zeros(extra)])
        self.unexplained = np.concatenate([self.unexplained, np.zeros(extra, dtype=bool)])
        self.lost = np.concatenate([self.lost, np.zeros(extra, dtype=bool)])
        self.quiet = np.concatenate([self.quiet, np.zeros(extra, dtype=bool)])
        self.q = np.concatenate([self.q, np.full(extra, float(self.accel_psd))])

    def start(
        self, idx: ArrayLike, t_s: ArrayLike, pos: ArrayLike, cov: ArrayLike, vel_sigma_mps: float,
        frame: tuple[ArrayLike, ArrayLike, ArrayLike, float] | None = None,
    ) -> None:  # fmt: skip
        """(Re)start tags idx (K,) at snapshot fixes pos (K, 3), cov (K, 3, 3).

        Without frame: one hypothesis, all links clear. With frame = (cols (K, F), anchors
        (K, F, 3), valid (K, F-1), sigma_toa_m), the frame the fixes were solved from, the modes
        start from the chain's stationary distribution instead (a first fix is as likely to
        be biased as any other: about 60 % of the paper lab's blinks carry an obstructed link):
        besides all-clear, one hypothesis per heard link (up to N - 1) with that link
        obstructed, weighted pi / (1 - pi), pi = T_o / (T_c + T_o). Its bias b ~ N(mu_b, s_b^2)
        moved the fix by J_j b, J_j = (H^T W H)^-1 H^T W g_j (the fix's sensitivity to the
        TDOA signature g_j of link j), so it starts at p = fix - J_j mu_b with
        P_pp = cov + s_b^2 J_j J_j^T, P_pb = -s_b^2 J_j, P_bb = s_b^2.
        """
        k = np.asarray(idx, dtype=np.int_)
        pos = np.asarray(pos, dtype=float)
        cov = np.asarray(cov, dtype=float)
        n = self.x.shape[2]
        assert n == KIN_DIM + self.slot.shape[2]
        self.x[k] = 0.0
        self.x[k, :, :3] = pos[:, None, :]
        self.P[k] = 0.0
        self.P[k, :, :3, :3] = cov[:, None]
        i3 = np.arange(3)
        self.P[k[:, None, None], np.arange(self.x.shape[1])[None, :, None], 3 + i3, 3 + i3] = (
            vel_sigma_mps**2
        )
        self.mode[k] = False
        self.slot[k] = -1
        self.logw[k] = -np.inf
        self.logw[k, 0] = 0.0
        self.t_s[k] = t_s
        self.unexplained[k] = False
        self.lost[k] = False
        self.quiet[k] = False
        if frame is None:
            return
        cols, anc, valid, sigma = frame
        cols = np.asarray(cols, dtype=np.int_)
        anc = np.asarray(anc, dtype=float)
        v = np.asarray(valid, dtype=bool)
        K, F = cols.shape
        md = self.model
        _, Hp = frame_model(pos, anc)  # (K, F-1, 3) at the fix
        Hp = np.where(v[..., None], Hp, 0.0)
        R = frame_covariance(float(sigma), F) * (v[:, :, None] & v[:, None, :])
        R = R + np.eye(F - 1) * (~v)[:, :, None]  # padding: unit, decoupled
        WH = np.linalg.solve(R, Hp)  # W H, (K, F-1, 3)
        A = np.linalg.solve(np.swapaxes(Hp, 1, 2) @ WH, np.swapaxes(WH, 1, 2))  # (K, 3, F-1)
        vs = v.astype(float)[:, :, None]
        G = np.concatenate([-vs, np.eye(F - 1) * vs], axis=2)  # (K, F-1, F) signatures
        J = np.swapaxes(A @ G, 1, 2)  # (K, F, 3): dp/db_j
        heard = np.concatenate([np.ones((K, 1), bool), v], axis=1)
        pi = md.mean_obstructed_s / (md.mean_clear_s + md.mean_obstructed_s)
        N = self.x.shape[1]
        s2 = md.bias_sigma_m**2
        for j in range(min(F, N - 1)):
            rows = np.flatnonzero(heard[:, j] & np.all(np.isfinite(J[:, j]), axis=1))
            if rows.size == 0:
                continue
            kk, h, Jj = k[rows], j + 1, J[rows, j]
            self.x[kk, h, :3] = pos[rows] - Jj * md.bias_mean_m
            self.x[kk, h, KIN_DIM] = md.bias_mean_m
            self.P[kk, h, :3, :3] = cov[rows] + s2 * Jj[:, :, None] * Jj[:, None, :]
            self.P[kk, h, :3, KIN_DIM] = -s2 * Jj
            self.P[kk, h, KIN_DIM, :3] = -s2 * Jj
            self.P[kk, h, KIN_DIM, KIN_DIM] = s2
            self.mode[kk, h, cols[rows, j]] = True
            self.slot[kk, h, 0] = cols[rows, j]
            self.logw[kk, h] = np.log(pi / (1.0 - pi))
        lw = self.logw[k]
        top = np.max(lw, axis=1, keepdims=True)
        self.logw[k] = lw - (top + np.log(np.sum(np.exp(lw - top), axis=1, keepdims=True)))

    def estimate(self, idx: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Mixture mean (K, 3) and covariance (K, 3, 3) of the tags' positions."""
        k = np.asarray(idx, dtype=np.int_)
        w = _weights(self.logw[k])  # (K, N)
        p = self.x[k, :, :3]
        mean = np.einsum("kn,kni->ki", w, p)
        d = p - mean[:, None, :]
        cov = np.einsum("kn,knij->kij", w, self.P[k, :, :3, :3] + d[..., :, None] * d[..., None, :])
        return mean, cov

    def obstructed_share(self, idx: ArrayLike) -> FloatArray:
        """(K, M): posterior probability that each link is obstructed (telemetry, tests)."""
        k = np.asarray(idx, dtype=np.int_)
        return np.einsum("kn,knm->km", _weights(self.logw[k]), self.mode[k].astype(float))

    def predict(self, idx: ArrayLike, t_s: ArrayLike) -> None:
        """Predict tags idx (K,) to t_s (K,) (not earlier than their state): F x, F P F^T + Q."""
        self._predict(np.asarray(idx, dtype=np.int_), np.asarray(t_s, dtype=float))

    def _predict(self, k: IntArray, t_s: FloatArray) -> None:
        dt = t_s - self.t_s[k]
        if np.any(~np.isfinite(dt)) or np.any(dt < 0):
            raise InputError("t_s", "time must be finite and not earlier than the tag's state")
        F = cv_transition(dt)[:, None]  # (K, 1, 6, 6)
        Q = cv_process_noise(dt, self.q[k])[:, None]
        x, P = self.x[k], self.P[k]
        x[..., :KIN_DIM] = np.einsum("knij,knj->kni", F, x[..., :KIN_DIM])
        Pkk = F @ P[..., :KIN_DIM, :KIN_DIM] @ np.swapaxes(F, -1, -2) + Q
        Pkb = F @ P[..., :KIN_DIM, KIN_DIM:]
        P[..., :KIN_DIM, :KIN_DIM] = Pkk
        P[..., :KIN_DIM, KIN_DIM:] = Pkb
        P[..., KIN_DIM:, :KIN_DIM] = np.swapaxes(Pkb, -1, -2)
        b = np.arange(self.slot.shape[2])
        walk = self.model.bias_walk_m2_per_s * dt[:, None, None] * (self.slot[k] >= 0)
        P[..., KIN_DIM + b, KIN_DIM + b] += walk
        self.x[k], self.P[k] = x, P
        self.t_s[k] = t_s

    def update(
        self,
        idx: ArrayLike,
        t_s: ArrayLike,
        cols: ArrayLike,
        anchors: ArrayLike,
        tdoa_m: ArrayLike,
        valid: ArrayLike,
        sigma_toa_m: float,
        hold_unexplained: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Predict started tags idx (K,) (unique) to t_s (K,) and update each with one frame.

        cols (K, F) global anchor index of each frame column (reference first; padding repeats
        the reference); anchors (K, F, 3); tdoa_m (K, F-1); valid (K, F-1) marks the TDOAs
        present. hold_unexplained (K,) bool: where the frame is unexplained (``unexplained``),
        keep the prediction instead of the update (the caller refuses the frame). Returns the
        mixture estimate (pos (K, 3), cov (K, 3, 3)).

        A tag whose bank holds one hypothesis (`single`) is updated by that hypothesis alone
        while its frames agree with it (`_single_step`: NIS inside the chi^2 gate SINGLE_GATE_P);
        a frame outside the gate, and every tag of several hypotheses, runs the bank
        (`_bank_step`), which collapses back to one hypothesis once it holds SINGLE_WEIGHT.
        """
        k = np.asarray(idx, dtype=np.int_)
        fr = _Frame(np.asarray(cols, dtype=np.int_), np.asarray(anchors, dtype=float),
                    np.asarray(tdoa_m, dtype=float), np.asarray(valid, dtype=bool),
                    float(sigma_toa_m))  # fmt: skip
        K = k.size
        if np.unique(k).size != K:
            raise InputError("idx", "one frame per tag per update")
        t = np.asarray(t_s, dtype=float)
        dt = t - self.t_s[k]  # for the transition probabilities (checked by _predict)
        self._predict(k, t)
        hold = np.zeros(K, dtype=bool) if hold_unexplained is None else np.asarray(
            hold_unexplained, dtype=bool)  # fmt: skip
        quiet = np.zeros(K, dtype=bool)
        single = np.flatnonzero(self.single(k)) if self.gated else np.zeros(0, dtype=np.int_)
        if single.size:
            quiet[single] = self._single_step(k[single], fr.take(single), dt[single])
        full = np.flatnonzero(~quiet)
        if full.size:
            self._bank_step(k[full], dt[full], fr.take(full), hold[full])
        self.quiet[k] = quiet
        return self.estimate(k)

    def single(self, idx: ArrayLike) -> BoolArray:
        """(K,): the tags' banks hold one hypothesis (the others empty)."""
        return np.sum(np.isfinite(self.logw[np.asarray(idx, dtype=np.int_)]), axis=1) == 1

    def _single_step(self, k: IntArray, fr: _Frame, dt: FloatArray) -> BoolArray:
        """One Kalman update of the single hypothesis of tags k with their frames, applied where
        no child of it is suspected (`_suspicion` below SINGLE_CHILD_SHARE) and the frame agrees
        with it (chi^2 tail of the NIS >= SINGLE_GATE_P); the others are left predicted for the
        bank. Returns the mask of frames applied."""
        h = np.argmax(self.logw[k], axis=1)
        x, P, mode, slot = self.x[k, h], self.P[k, h], self.mode[k, h], self.slot[k, h]
        _, nu, H, R = self._model(x, mode, slot, fr.cols, fr.anchors, fr.tdoa_m, fr.valid,
                                  fr.sigma)  # fmt: skip
        rows = np.arange(fr.valid.shape[1])
        R[:, rows, rows] += 1.0 - fr.valid  # padding: unit, decoupled, z = 0
        x_new, P_new, _, nis = _kalman(x, P, nu, H, R)
        dof = np.maximum(fr.valid.sum(axis=1), 1.0)
        from scipy.special import chdtrc  # imported where it runs (0.2 s of import)

        with np.errstate(divide="ignore", invalid="ignore"):
            ok = chdtrc(dof, nis) >= SINGLE_GATE_P
        ok &= np.all(np.isfinite(x_new), axis=1) & np.all(np.isfinite(P_new), axis=(1, 2))
        ok &= fr.valid.sum(axis=1) + 1 >= SINGLE_MIN_ANCHORS
        if self.adaptive_q:
            # every frame inside the chi^2 gate, suspected or not: adapting on the accepted
            # ones only would select small corrections and drive q down
            m = np.flatnonzero(ok & np.all(np.isfinite(x_new), axis=1))
            v = slice(3, 6)
            self.q[k[m]] = adapt_accel_psd(self.q[k[m]], x[m, v], x_new[m, v], P[m, v, v],
                                           P_new[m, v, v])  # fmt: skip
        ok &= self._suspicion(x, P, mode, slot, nu, H, R, fr, dt) <= SINGLE_CHILD_SHARE
        a = np.flatnonzero(ok)
        self.x[k[a], h[a]], self.P[k[a], h[a]] = x_new[a], P_new[a]
        self.unexplained[k[a]] = False
        self.lost[k[a]] = False
        return ok

    def _suspicion(
        self, x: FloatArray, P: FloatArray, mode: BoolArray, slot: IntArray, nu: FloatArray,
        H: FloatArray, R: FloatArray, fr: _Frame, dt: FloatArray,
    ) -> FloatArray:  # fmt: skip
        """(K,): the weight the bank would give the children of a single hypothesis against its
        stay child, sum_j P(child_j) / P(stay) * L(child_j) / L(stay), in closed form (rank-one
        changes of the stay child's S, as `_screen`): a clear link turning obstructed (nu ->
        nu - mu g, S -> S + s2 g g^T), an obstructed one turning clear (its bias b taken out:
        nu -> nu + b g, S -> S - c g g^T, c = P_bb + sigma_x^2), a reception dropped as a gross
        error; transition priors over the epoch's dt (K,)."""
        md = self.model
        F = fr.cols.shape[1]
        S = H @ P @ np.swapaxes(H, 1, 2) + R
        G = _signatures(fr.valid)
        sol, _ = _solve_spd(S, np.concatenate([nu[:, :, None], G], axis=2))
        s_nu, s_g = sol[..., 0], sol[..., 1:]
        uj = np.einsum("bij,bi->bj", G, s_nu)
        aj = np.maximum(np.einsum("bij,bij->bj", G, s_g), 1e-300)
        mu, s2 = md.bias_mean_m, md.bias_sigma_m**2 + md.extra_sigma_m**2
        d_on = 0.5 * s2 * (uj - mu * aj) ** 2 / (1.0 + s2 * aj) + mu * uj - 0.5 * mu**2 * aj \
            - 0.5 * np.log1p(s2 * aj)  # fmt: skip
        m_col = np.take_along_axis(mode, fr.cols, axis=1)  # (K, F) obstructed in the hypothesis
        scol = KIN_DIM + np.argmax(slot[:, None, :] == fr.cols[:, :, None], axis=-1)
        b = np.where(m_col, np.take_along_axis(x, scol, axis=1), 0.0)
        c = np.where(m_col, np.take_along_axis(np.diagonal(P, axis1=1, axis2=2), scol, axis=1),
                     0.0) + md.extra_sigma_m**2  # fmt: skip
        den = 1.0 - c * aj
        with np.errstate(divide="ignore", invalid="ignore"):
            d_off = -b * uj - 0.5 * b**2 * aj - 0.5 * c * (uj + b * aj) ** 2 / den \
                - 0.5 * np.log(den)  # fmt: skip
        d_off = np.where(den > 0, d_off, np.inf)  # the downdate fails: suspect
        rc, ro = dt[:, None] / md.mean_clear_s, dt[:, None] / md.mean_obstructed_s
        heard = np.concatenate([np.ones((fr.cols.shape[0], 1), bool), fr.valid], axis=1)
        lp_on = np.log(np.maximum(-np.expm1(-rc), _P_FLOOR)) + rc
        lp_off = np.log(np.maximum(-np.expm1(-ro), _P_FLOOR)) + ro
        rel = np.where(m_col, lp_off + d_off, lp_on + d_on)
        share = np.sum(np.where(heard, np.exp(np.minimum(rel, 50.0)), 0.0), axis=1)
        if md.p_outlier > 0 and F >= 4:
            d_drop = 0.5 * uj**2 / aj + 0.5 * np.log(2.0 * np.pi / aj)
            drop = np.log(md.p_outlier / md.outlier_span_m) + d_drop
            share += np.sum(np.where(heard, np.exp(np.minimum(drop, 50.0)), 0.0), axis=1)
        return np.where(np.isfinite(share), share, np.inf)

    def _bank_step(self, k: IntArray, dt: FloatArray, fr: _Frame, hold: BoolArray) -> None:
        """The bank's epoch for (predicted) tags k: children of every hypothesis (stay, flip a
        link, drop a reception), screened, updated, weighed, merged and pruned to N."""
        lp = self._child_priors(k, dt, fr)
        kb, nb, cb = self._screen(k, lp, fr)
        lw0 = self.logw[k][kb, nb] + lp[kb, nb, cb]
        xf, Pf, mf, sf = self._children(k, kb, nb, cb, fr)
        frb = fr.take(kb)
        _, nu, H, R = self._model(xf, mf, sf, frb.cols, frb.anchors, frb.tdoa_m, frb.valid,
                                  fr.sigma)  # fmt: skip
        nu, H, R, kept = _drop_map(nu, H, R, cb - fr.cols.shape[1] - 1, frb.valid)
        x_new, P_new, loglik, nis = self._child_update(xf, Pf, nu, H, R)
        unexplained = _unexplained(kb, k.size, kept, nis)
        self.unexplained[k] = unexplained
        ll = loglik + 0.5 * _LOG_2PI * (1.0 - kept).sum(axis=1)
        trunc = _positive_bias_factor(xf, Pf, x_new, P_new, sf)
        sf, x_new, P_new = _canonical(sf, x_new, P_new)
        self._merge_prune(k, lw0 + ll + trunc, kb, mf, sf, x_new, P_new, unexplained & hold)
        self._collapse(k[fr.valid.sum(axis=1) + 1 >= SINGLE_MIN_ANCHORS])  # see _single_step

    def _collapse(self, k: IntArray) -> None:
        """Tags whose heaviest hypothesis holds SINGLE_WEIGHT keep it alone (`single`)."""
        if not self.gated:
            return
        w = _weights(self.logw[k])
        top = np.argmax(w, axis=1)
        r = np.arange(k.size)
        c = np.flatnonzero(w[r, top] >= SINGLE_WEIGHT)
        if c.size:
            kc, hc = k[c], top[c]
            self.logw[kc] = -np.inf
            self.logw[kc, hc] = 0.0

    def _child_priors(self, k: IntArray, dt: FloatArray, fr: _Frame) -> FloatArray:
        """Transition log prior (K, N, C) of every child: c = 0 stay; c = 1..F flip the link of
        frame column c-1; c = F+1..2F drop the reception of column c-F-1 as a gross error.

        In log form, finite at any dt: log P(stay) = -dt / T exactly, and log P(flip) =
        log(1 - exp(-dt / T)) floored (a silence of hours: P(stay) -> 0, which 1 - P(flip) in
        floating point would make exactly 0, and its log -inf).
        """
        md, N = self.model, self.x.shape[1]
        K, F = fr.cols.shape
        heard = np.concatenate([np.ones((K, 1), bool), fr.valid], axis=1)  # (K, F)
        m_heard = np.take_along_axis(self.mode[k], fr.cols[:, None, :], axis=2)  # (K, N, F)
        sojourn = np.where(m_heard, md.mean_obstructed_s, md.mean_clear_s)  # (K, N, F)
        rate_dt = dt[:, None, None] / sojourn
        log_stay = -rate_dt
        log_flip = np.log(np.maximum(-np.expm1(-rate_dt), _P_FLOOR))
        stay = np.sum(np.where(heard[:, None, :], log_stay, 0.0), axis=2)  # (K, N)
        lp = np.full((K, N, 2 * F + 1), -np.inf)
        lp[..., 0] = stay
        flip = stay[..., None] - log_stay + log_flip
        lp[..., 1 : F + 1] = np.where(heard[:, None, :], flip, -np.inf)  # padding: no child
        # a dropped reception: P(gross error) times its density 1/span, in place of the
        # Gaussian density of that TDOA; where >= 1 TDOA remains. Frames of 3 anchors too:
        # without the drop child a gross error there (paper lab, a missed anchor and a 2.6 m
        # outlier on another) had to be explained by moving the biases and the position, and
        # the track stayed 1 m off for 10 s (NLOS seed 9: p95 0.47 -> 0.08 m)
        can_drop = heard & (heard.sum(axis=1) >= 4)[:, None]
        if md.p_outlier > 0:
            drop = stay[..., None] + np.log(md.p_outlier / md.outlier_span_m)
            lp[..., F + 1 :] = np.where(can_drop[:, None, :], drop, -np.inf)
        return lp

    def _screen(self, k: IntArray, lp: FloatArray, fr: _Frame) -> tuple[IntArray, ...]:
        """The live children (kb, nb, cb): with many anchors most children are hopeless, so
        the flips to obstructed and the drops are ranked by closed-form estimates of their
        likelihood against the stay child (rank-one changes of its S), and only the stay and
        clear-going children and the SCREEN_KEEP N best of the rest per tag are built."""
        md, N, n, S = self.model, self.x.shape[1], self.x.shape[2], self.slot.shape[2]
        K, F = fr.cols.shape
        k0 = np.repeat(np.arange(K), N)  # row of each parent
        x0, P0 = self.x[k].reshape(K * N, n), self.P[k].reshape(K * N, n, n)
        f0 = fr.take(k0)
        _, nu0, H0, R0 = self._model(x0, self.mode[k].reshape(K * N, -1),
                                     self.slot[k].reshape(K * N, S), f0.cols, f0.anchors,
                                     f0.tdoa_m, f0.valid, fr.sigma)  # fmt: skip
        S0 = H0 @ P0 @ np.swapaxes(H0, 1, 2) + R0 + np.eye(F - 1) * (~f0.valid)[:, :, None]
        G = _signatures(f0.valid)  # TDOA signature of each link
        sol, _ = _solve_spd(S0, np.concatenate([nu0[:, :, None], G], axis=2))
        s_nu, s_g = sol[..., 0], sol[..., 1:]  # S^-1 nu, S^-1 G
        nis0 = np.einsum("bi,bi->b", nu0, s_nu)[:, None]
        uj = np.einsum("bij,bi->bj", G, s_nu)  # g_j^T S^-1 nu, (K N, F)
        aj = np.maximum(np.einsum("bij,bij->bj", G, s_g), 1e-300)  # g_j^T S^-1 g_j
        mu, s2 = md.bias_mean_m, md.bias_sigma_m**2 + md.extra_sigma_m**2  # both along g
        # to obstructed: nu -> nu - mu g, S -> S + s2 g g^T (Sherman-Morrison)
        q = nis0 - 2.0 * mu * uj + mu**2 * aj
        nis_on = q - s2 * (uj - mu * aj) ** 2 / (1.0 + s2 * aj)
        d_on = -0.5 * (nis_on - nis0) - 0.5 * np.log1p(s2 * aj)
        # dropped: the TDOA direction g no longer measured
        d_drop = 0.5 * uj**2 / aj + 0.5 * np.log(2.0 * np.pi / aj)
        est = self.logw[k][:, :, None] + lp  # (K, N, C)
        est[..., 1 : F + 1] += d_on.reshape(K, N, F)
        est[..., F + 1 :] += d_drop.reshape(K, N, F)
        must = np.zeros(lp.shape, dtype=bool)
        must[..., 0] = True
        must[..., 1 : F + 1] = np.take_along_axis(self.mode[k], fr.cols[:, None, :], axis=2)
        must &= np.isfinite(lp) & np.isfinite(self.logw[k])[:, :, None]  # no empty slots
        # 2N: on the 21-anchor roadway (seed 3) N kept gave 20 cm, 2N 13.6, all 8.6 at 3x
        C = lp.shape[2]
        cand = np.where(~must & np.isfinite(lp), est, -np.inf).reshape(K, N * C)
        Qn = min(SCREEN_KEEP * N, N * C)
        best = np.argpartition(-cand, Qn - 1, axis=1)[:, :Qn]
        chosen = np.zeros((K, N * C), dtype=bool)
        np.put_along_axis(chosen, best, np.take_along_axis(np.isfinite(cand), best, axis=1), 1)
        return np.nonzero(must | chosen.reshape(K, N, C))

    def _children(
        self, k: IntArray, kb: IntArray, nb: IntArray, cb: IntArray, fr: _Frame
    ) -> tuple[FloatArray, FloatArray, BoolArray, IntArray]:
        """The live children's (x, P, mode, slot): copies of the parents with the flip applied.

        A new bias takes a free slot, else the slot of an obstructed link this frame does not
        hear, else that of the smallest bias (the most clear-like link); the evicted link is
        clear again (21-anchor roadway NLOS, seed 2, 20 s: 8 slots 8.7 cm as with a bias per
        anchor, 6 slots 9.4 cm; with no eviction 6 slots gave 20 cm).
        """
        md, F = self.model, fr.cols.shape[1]
        xf, Pf = self.x[k][kb, nb], self.P[k][kb, nb]  # (B, n) copies
        mf, sf = self.mode[k][kb, nb], self.slot[k][kb, nb]
        fl = np.flatnonzero((cb >= 1) & (cb <= F))
        gl = fr.cols[kb[fl], cb[fl] - 1]  # global anchor flipped
        on = ~mf[fl, gl]
        mf[fl, gl] = on
        sl = sf[fl]  # (Bf, S)
        in_frame = np.any(sl[..., None] == fr.cols[kb[fl]][:, None, :], axis=-1)
        b_held = np.abs(xf[fl, KIN_DIM:])
        rank = np.where(sl < 0, 2e9, np.where(in_frame, -b_held, 1e9))
        s_sel = np.where(on, np.argmax(rank, axis=-1), np.argmax(sl == gl[:, None], axis=-1))
        evicted = sl[np.arange(fl.size), s_sel]
        ev = on & (evicted >= 0)
        mf[fl[ev], evicted[ev]] = False
        sf[fl, s_sel] = np.where(on, gl, -1)
        sb = KIN_DIM + s_sel
        Pf[fl, sb, :] = 0.0
        Pf[fl, :, sb] = 0.0
        Pf[fl, sb, sb] = np.where(on, md.bias_sigma_m**2, 0.0)
        xf[fl, sb] = np.where(on, md.bias_mean_m, 0.0)
        return xf, Pf, mf, sf

    def _child_update(
        self, xf: FloatArray, Pf: FloatArray, nu: FloatArray, H: FloatArray, R: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(x+, P+, log-likelihood, NIS) of the children: Kalman, or the MCKF's fixed point."""
        if self.kernel_sigma is None:
            return _kalman(xf, Pf, nu, H, R)
        # the MCKF whitens the prior by its Cholesky factor: clear links' biases (known zeros,
        # no H column) get a negligible variance so the factor exists
        Pk = Pf.copy()
        bd = KIN_DIM + np.arange(self.slot.shape[2])
        Pk[:, bd, bd] = np.maximum(Pk[:, bd, bd], 1e-12)
        z = nu + np.einsum("bij,bj->bi", H, xf)  # residual + H x_bar
        res = mckf_update(xf, Pk, z, H, R, self.kernel_sigma, start=self.kernel_start,
                          prior_weight_floor=DEFAULT_PRIOR_WEIGHT_FLOOR)  # fmt: skip
        return res.x, res.P, res.log_likelihood, _kalman(xf, Pf, nu, H, R)[3]

    def _model(
        self, xf: FloatArray, mf: BoolArray, sf: IntArray, gb: IntArray, Ab: FloatArray,
        db: FloatArray, vb: BoolArray, sigma_toa_m: float,
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:  # fmt: skip
        """Frame model of a batch (B,) of hypotheses, the step of every update: (predicted
        h(x) (B, F-1), residual nu = d - h(x), H (B, F-1, n), R), as the Crazyflie estimator's.

        xf (B, n) states, mf (B, M) modes, sf (B, S) slots; gb (B, F) the frame's anchors,
        Ab (B, F, 3), db (B, F-1), vb (B, F-1). Padding rows: nu = 0, H = 0, R = 0 (the caller
        gives them unit variance).
        """
        B, F = gb.shape
        n = xf.shape[1]
        diff = xf[:, None, :3] - Ab  # (B, F, 3)
        rng = np.linalg.norm(diff, axis=-1)
        u = diff / np.maximum(rng, 1e-9)[..., None]
        mcol = np.take_along_axis(mf, gb, axis=1).astype(float)  # (B, F) mode of each link
        scol = KIN_DIM + np.argmax(sf[:, None, :] == gb[:, :, None], axis=-1)  # its bias state
        bcol = np.where(mcol > 0, np.take_along_axis(xf, scol, axis=1), 0.0)
        h = (rng[:, 1:] + bcol[:, 1:]) - (rng[:, :1] + bcol[:, :1])
        H = np.zeros((B, F - 1, n))
        H[:, :, :3] = u[:, 1:] - u[:, :1]
        rows = np.arange(F - 1)
        bi = np.arange(B)[:, None]
        H[bi, rows[None, :], scol[:, 1:]] += mcol[:, 1:]  # += : a clear link's 0 lands on
        H[bi, rows[None, :], scol[:, :1]] -= mcol[:, :1]  # whatever slot, adding nothing
        H = np.where(vb[..., None], H, 0.0)
        var = sigma_toa_m**2 + mcol * self.model.extra_sigma_m**2  # TOA variance per column
        R = var[:, :1, None] * (vb[:, :, None] & vb[:, None, :])  # common reference part
        R[:, rows, rows] += np.where(vb, var[:, 1:], 0.0)  # own part
        nu = np.where(vb, db - h, 0.0)  # d - h(x_bar)
        return h, nu, H, R

    def _merge_prune(
        self, k: IntArray, lw: FloatArray, kb: IntArray, mode: BoolArray, slot: IntArray,
        x: FloatArray, P: FloatArray, hold: BoolArray,
    ) -> None:  # fmt: skip
        """Merge children of equal (tag, mode vector) by moment matching; keep N per tag.

        A child with a non-finite weight or state is discarded; a tag left with none keeps its
        predicted hypotheses and is marked ``lost`` (the caller restarts it). A tag whose
        frame is unexplained (hold, (K,)) keeps its predicted hypotheses too: a frame that no
        hypothesis explains is not evidence for any of them, and taking it anyway moved
        biases and position to absorb it (paper lab NLOS, a 3-anchor frame with a 2.6 m gross
        error: 1 m off for 10 s). The caller refuses the frame or restarts the tag.
        """
        good = np.isfinite(lw) & np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(P), axis=(1, 2))
        c = np.flatnonzero(good)
        key = (mode[c].astype(np.uint64) * self._key_w).sum(axis=1, dtype=np.uint64)
        order = np.lexsort((key, kb[c]))
        c, key = c[order], key[order]  # children sorted by tag, then mode key: groups contiguous
        tag_c = kb[c]
        new = np.r_[True, (tag_c[1:] != tag_c[:-1]) | (key[1:] != key[:-1])]
        starts = np.flatnonzero(new)
        grp = np.cumsum(new) - 1
        lw_c = lw[c]
        gmax = np.maximum.reduceat(lw_c, starts)
        w = np.exp(lw_c - gmax[grp])
        wsum = np.add.reduceat(w, starts)
        glw = gmax + np.log(wsum)  # log of the group's total weight
        gk = tag_c[starts]
        # per tag: the N heaviest groups, heaviest first
        N = self.x.shape[1]
        rank_order = np.lexsort((-glw, gk))
        gk_o = gk[rank_order]
        rank = np.arange(gk.size) - np.searchsorted(gk_o, gk_o, side="left")
        keep = rank_order[rank < N]  # group ids kept
        slot_ = rank[rank < N]  # place in the bank
        # moments of the kept groups only (their children, contiguous in c)
        sizes = np.diff(np.append(starts, c.size))
        ks = sizes[keep]
        mstarts = np.cumsum(np.r_[0, ks[:-1]])
        members = np.repeat(starts[keep] - mstarts, ks) + np.arange(ks.sum())
        cm = c[members]
        wn = w[members] / wsum[grp[members]]
        gx = np.add.reduceat(wn[:, None] * x[cm], mstarts, axis=0)
        dx = x[cm] - np.repeat(gx, ks, axis=0)
        gP = np.add.reduceat(
            wn[:, None, None] * (P[cm] + dx[:, :, None] * dx[:, None, :]), mstarts, axis=0
        )
        row = gk[keep]  # kb counts the rows of k
        K, n = k.size, x.shape[1]
        nx = np.zeros((K, N, n))
        nP = np.zeros((K, N, n, n))
        nm = np.zeros((K, N, mode.shape[1]), dtype=bool)
        ns = np.full((K, N, slot.shape[1]), -1, dtype=np.int_)
        nl = np.full((K, N), -np.inf)
        nx[row, slot_], nP[row, slot_] = gx, 0.5 * (gP + np.swapaxes(gP, 1, 2))
        first = c[starts[keep]]
        nm[row, slot_], nl[row, slot_], ns[row, slot_] = mode[first], glw[keep], slot[first]
        lost = ~np.isin(np.arange(K), row)
        self.lost[k] = lost
        if np.any(lost | hold):  # keep the prediction of a tag that lost every child
            li = np.flatnonzero(lost | hold)
            nx[li], nP[li], nm[li] = self.x[k[li]], self.P[k[li]], self.mode[k[li]]
            nl[li], ns[li] = self.logw[k[li]], self.slot[k[li]]
        top = np.max(nl, axis=1, keepdims=True)
        nl = nl - (top + np.log(np.sum(np.exp(nl - top), axis=1, keepdims=True)))
        self.x[k], self.P[k], self.mode[k], self.logw[k] = nx, nP, nm, nl
        self.slot[k] = ns


class _Frame:
    """One synchronous frame per row: cols (K, F) global anchor indices, anchors (K, F, 3),
    tdoa_m (K, F-1), valid (K, F-1), and the TOA noise sigma."""

    __slots__ = ("anchors", "cols", "sigma", "tdoa_m", "valid")

    def __init__(self, cols: IntArray, anchors: FloatArray, tdoa_m: FloatArray, valid: BoolArray,
                 sigma: float) -> None:  # fmt: skip
        self.cols, self.anchors, self.tdoa_m, self.valid, self.sigma = (cols, anchors, tdoa_m,
                                                                        valid, sigma)  # fmt: skip

    def take(self, rows: IntArray) -> _Frame:
        return _Frame(self.cols[rows], self.anchors[rows], self.tdoa_m[rows], self.valid[rows],
                      self.sigma)  # fmt: skip


def _signatures(valid: BoolArray) -> FloatArray:
    """(B, F-1, F): the TDOA signature g_j of a range bias on link j (column j of the frame):
    -1 in every present row for the reference, +1 in its own row for the others."""
    vs = valid.astype(float)[:, :, None]
    F1 = valid.shape[1]
    return np.concatenate([-vs, np.eye(F1) * vs], axis=2)


def _drop_map(
    nu: FloatArray, H: FloatArray, R: FloatArray, j: IntArray, vb: BoolArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Drop children (j >= 0: the frame column whose reception is a gross error): a linear map
    T of the TDOAs without that reception (a dropped reference: the first other anchor becomes
    the reference, d_k - d_m). Returns (T nu, T H, T R T^T with unit padding rows, kept (B, F-1)
    the rows still measured)."""
    F1 = vb.shape[1]
    kept = vb.astype(float)  # rows measured
    dc = np.flatnonzero(j >= 0)
    if dc.size:
        T = np.broadcast_to(np.eye(F1), (dc.size, F1, F1)) * vb[dc][:, :, None]
        jd = j[dc]
        dr = np.flatnonzero(jd >= 1)
        T[dr, jd[dr] - 1, :] = 0.0
        d0 = np.flatnonzero(jd == 0)
        if d0.size:
            m_new = np.argmax(vb[dc[d0]], axis=1)  # first present TDOA row
            T[d0, :, m_new] -= vb[dc[d0]]  # rows present: d_k - d_m
            T[d0, m_new, :] = 0.0
        kept[dc] = np.any(T != 0.0, axis=2)  # rows left after the map
        nu[dc] = np.einsum("bij,bj->bi", T, nu[dc])
        H[dc] = T @ H[dc]
        R[dc] = T @ R[dc] @ np.swapaxes(T, 1, 2)
    rows = np.arange(F1)
    R[:, rows, rows] += 1.0 - kept  # padding and dropped rows: unit, decoupled, z = 0
    return nu, H, R, kept


def _unexplained(kb: IntArray, K: int, kept: FloatArray, nis: FloatArray) -> BoolArray:
    """(K,): even the best child's innovation is improbable, chi^2 tail of its NIS (dof = rows
    kept) below P_UNEXPLAINED (NaN: unexplained too)."""
    from scipy.special import chdtrc  # imported where it runs (0.2 s of import)

    best = np.full(K, -np.inf)
    # log of the chi^2 tail Q(dof, nis) (scipy.special.chdtrc: scipy.stats costs 1.7 s of
    # import in every process that reads the site file); 0 underflows to -inf: unexplained
    with np.errstate(divide="ignore"):
        tail = np.log(chdtrc(np.maximum(kept.sum(axis=1), 1.0), nis))
    np.maximum.at(best, kb, tail)
    return ~(best >= np.log(P_UNEXPLAINED))


def _positive_bias_factor(
    xf: FloatArray, Pf: FloatArray, x_new: FloatArray, P_new: FloatArray, sf: IntArray
) -> FloatArray:
    """Biases are positive: log P(b > 0) after minus before the update, summed over the held
    slots (a truncated prior carried by Gaussian states; the factors telescope to
    P(b > 0 | data) / P(b > 0))."""
    from scipy.special import log_ndtr  # imported where it runs (0.2 s of import)

    S = sf.shape[1]
    bidx = KIN_DIM + np.arange(S)
    s_pri = np.sqrt(np.maximum(Pf[:, bidx, bidx], 1e-30))
    s_pos = np.sqrt(np.maximum(P_new[:, bidx, bidx], 1e-30))
    trunc = np.where(sf >= 0, log_ndtr(x_new[:, KIN_DIM:] / s_pos)
                     - log_ndtr(xf[:, KIN_DIM:] / s_pri), 0.0)  # fmt: skip
    return trunc.sum(axis=1)


def _canonical(
    sf: IntArray, x: FloatArray, P: FloatArray
) -> tuple[IntArray, FloatArray, FloatArray]:
    """Canonical slot layout (sorted anchors, free last) so that equal modes merge aligned."""
    B = sf.shape[0]
    perm = np.argsort(np.where(sf < 0, np.iinfo(np.int_).max, sf), axis=1, kind="stable")
    sf = np.take_along_axis(sf, perm, axis=1)
    order = np.concatenate([np.broadcast_to(np.arange(KIN_DIM), (B, KIN_DIM)), KIN_DIM + perm], 1)
    x = np.take_along_axis(x, order, axis=1)
    bi = np.arange(B)[:, None, None]
    return sf, x, P[bi, order[:, :, None], order[:, None, :]]


def _kalman(
    x: FloatArray, P: FloatArray, nu: FloatArray, H: FloatArray, R: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Kalman update of a batch (B,) with innovation nu = z - H x:
    (x+, P+, log N(nu; 0, S), NIS = nu^T S^-1 nu).

    S = H P H^T + R;  x+ = x + (S^-1 H P)^T nu;  P+ = P - (H P)^T S^-1 H P (the optimal-gain
    form: the gain is exact here, and it costs one product where Joseph's costs three; the
    result is re-symmetrised). One solve gives S^-1 [H P, nu].
    """
    HP = H @ P  # (B, m, n)
    S = HP @ np.swapaxes(H, 1, 2) + R
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    sol, logdet = _solve_spd(S, np.concatenate([HP, nu[..., None]], axis=2))
    A, s_nu = sol[..., :-1], sol[..., -1]  # S^-1 H P, S^-1 nu
    x_new = x + np.einsum("bmn,bm->bn", A, nu)
    P_new = P - np.swapaxes(HP, 1, 2) @ A
    P_new = 0.5 * (P_new + np.swapaxes(P_new, 1, 2))
    nis = np.einsum("bm,bm->b", nu, s_nu)
    loglik = -0.5 * (nis + logdet + nu.shape[1] * _LOG_2PI)  # NaN where S was not SPD
    return x_new, P_new, np.where(np.isfinite(loglik), loglik, -np.inf), nis


def _solve_spd(S: FloatArray, rhs: FloatArray) -> tuple[FloatArray, FloatArray]:
    """S^-1 rhs and log det S for a batch of symmetric positive definite S (B, m, m).

    A batch call of numpy's solve raises for the whole batch when one matrix is singular;
    here a row whose S is not SPD (or not finite) gets NaN, so one bad hypothesis cannot
    take the others down (its child is discarded by the merge).
    """
    sign, logdet = np.linalg.slogdet(np.where(np.isfinite(S), S, 0.0))
    bad = ~(sign > 0) | ~np.isfinite(logdet) | ~np.all(np.isfinite(S), axis=(1, 2))
    if np.any(bad):
        S = np.where(bad[:, None, None], np.eye(S.shape[1]), S)
    sol = np.linalg.solve(S, rhs)
    sol[bad] = np.nan
    return sol, np.where(bad, np.nan, logdet)


def _weights(logw: FloatArray) -> FloatArray:
    """Normalised weights from log weights (..., N) (-inf slots: 0)."""
    top = np.max(logw, axis=-1, keepdims=True)
    w = np.exp(logw - top)
    return w / np.sum(w, axis=-1, keepdims=True)
