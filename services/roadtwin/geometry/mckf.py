"""Maximum correntropy Kalman filter (paper eq. 12-21), batched over tags.

Reference: B. Chen, X. Liu, H. Zhao, J. C. Principe, "Maximum correntropy Kalman filter",
Automatica 76 (2017) 70-77, Algorithm MCKF. The paper's eq. 18 has typos; we follow Chen et al.:

    B_p B_p^T = P_prior,  B_r B_r^T = R                     (Cholesky; the paper's D_k, eq. 12)
    d = B^-1 [x_prior; z],  W = B^-1 [I; H],  B = diag(B_p, B_r)        (eq. 13)
    e = d - W x_t  (whitened residuals, first n of the prior, last m of the measurement)
    G_sigma(e) = exp(-e^2 / (2 sigma^2))                    (Gaussian kernel, eq. 14-15)
    C_x = diag(G(e_1..e_n)),  C_y = diag(G(e_n+1..e_n+m))   (the paper's E_x, E_y, eq. 17)
    P~ = B_p C_x^-1 B_p^T,  R~ = B_r C_y^-1 B_r^T
    K~ = P~ H^T (H P~ H^T + R~)^-1                          (eq. 18, corrected)
    x_{t+1} = x_prior + K~ (z - H x_prior)                  (eq. 18-19)
    stop when |x_{t+1} - x_t| / |x_t| <= eps                (eq. 20)
    P = (I - K~ H) P_prior (I - K~ H)^T + K~ R K~^T         (eq. 21 with the ORIGINAL R, as Chen)

The fixed point is the maximiser of the correntropy cost (eq. 15-17): a Kalman update in which
samples with large whitened residuals get their variance inflated by 1/G. As sigma -> inf all
weights -> 1 and the update is exactly the Kalman filter.

Where the iteration starts decides which fixed point it finds, because the correntropy cost is
not convex. Chen et al. start at x_prior, which makes the prior the judge: measurements far from
it are rejected, even when they all agree with each other and the prior is what is wrong (the
"lock-out" of a filter that coasted through an NLOS episode). start="huber" first runs the same
reweighting with Huber weights, w = min(1, k / |e|) (k = 1.345: 95 % efficiency under Gaussian
noise), whose cost is convex, so its minimiser does not depend on the start and sits with the
consensus of prior and measurements; the Gaussian-kernel iteration then starts there (the usual
M-estimation recipe: a convex loss for the start, a redescending one for the answer). Callers
can also pass other starting points (x_start, e.g. a robust snapshot fix); of all the fixed
points found, the one with the highest correntropy, the objective itself, is kept. With
sigma -> inf every stage reduces to the Kalman update, so the filterpy equivalence holds.

Shapes as in `roadtwin.geometry.kalman`: x (T, n), P (T, n, n), z (T, m), H (T, m, n) or (m, n),
R (T, m, m) or (m, m); sigma scalar, (T,) per tag, or (T, n + m) per whitened sample (a
generalisation used by the tracker's adaptive kernel; Chen et al. use one scalar).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roadtwin.errors import GeometryError
from roadtwin.geometry.kalman import (
    _LOG_2PI,
    FloatArray,
    KalmanFilter,
    _as_state,
    innovation,
    joseph_update,
    measurement_arrays,
)

#: Relative-change threshold of the fixed-point iteration (eq. 20); Chen et al. use 1e-6.
DEFAULT_EPS = 1e-6
#: Iteration cap. The fixed point converges in 2-5 iterations for reasonable sigma; the cap
#: only bounds the cost when sigma is so small that the iteration oscillates.
DEFAULT_MAX_ITER = 50
#: Lowest kernel weight G_sigma(e). A gross outlier gives G = exp(-huge) = 0, and C^-1 would be
#: inf; flooring at 1e-12 inflates that sample's variance by at most 1e12 (its gain becomes
#: ~1e-12 of normal), which is "ignored" in practice and keeps every product finite.
DEFAULT_WEIGHT_FLOOR = 1e-12
#: Lowest kernel weight of the PRIOR part (diag C_x) used by the tightly coupled tracker
#: (`mckf_update(prior_weight_floor=...)`; the default is Chen's plain floor). Chen et al. floor nothing but the
#: numerics; then a state component the measurement does not observe (the velocity, under a
#: position or TDOA update) can lose its prior altogether and take an unbounded gain through the
#: cross-covariances (seen: a tracker jumping 13 m). Flooring at 1e-4 inflates a prior by at most
#: 100x in standard deviation: weak against the measurements, never absent.
DEFAULT_PRIOR_WEIGHT_FLOOR = 1e-4
#: Absolute change (state units) under which eq. 20 counts as converged: guards the division
#: by |x_t| when the state is (near) zero.
DEFAULT_ATOL = 1e-12
#: Kernel bandwidth in whitened (unit-variance) residual units. Residuals of a few sigma keep
#: weight ~ 1; 3-4 sigma NLOS excursions are strongly down-weighted.
DEFAULT_SIGMA = 2.0
#: Huber threshold of the convex start (whitened units): 95 % efficiency at the Gaussian.
HUBER_K = 1.345
#: Fixed-point starts: "prior" (Chen et al.) or "huber" (see the module docstring).
STARTS = ("prior", "huber")

IntArray = NDArray[np.int_]
BoolArray = NDArray[np.bool_]


class MCKFUpdate(NamedTuple):
    """Result of one MCKF update, batched over T tags.

    x, P: posterior; K (T, n, m): final gain K~; n_iter (T,): fixed-point iterations used;
    weights (T, n + m): kernel weights [diag C_x, diag C_y] that produced the final gain.
    y, S, nis, mahalanobis, log_likelihood: the Kalman innovation statistics at the prior
    (y = z - H x_prior, S = H P_prior H^T + R), the same as `KFUpdate`, for gating/telemetry.
    """

    x: FloatArray
    P: FloatArray
    y: FloatArray
    S: FloatArray
    K: FloatArray
    nis: FloatArray
    mahalanobis: FloatArray
    log_likelihood: FloatArray
    n_iter: IntArray
    weights: FloatArray


def _cholesky(A: FloatArray, name: str) -> FloatArray:
    try:
        return np.linalg.cholesky(A)
    except np.linalg.LinAlgError as exc:
        raise GeometryError(f"{name} is not positive definite: {exc}") from exc


def mckf_update(
    x_prior: ArrayLike,
    P_prior: ArrayLike,
    z: ArrayLike,
    H: ArrayLike,
    R: ArrayLike,
    sigma: float | ArrayLike = DEFAULT_SIGMA,
    eps: float = DEFAULT_EPS,
    max_iter: int = DEFAULT_MAX_ITER,
    weight_floor: float = DEFAULT_WEIGHT_FLOOR,
    atol: float = DEFAULT_ATOL,
    start: str = "prior",
    x_start: ArrayLike | None = None,
    prior_weight_floor: float = DEFAULT_WEIGHT_FLOOR,
    huber_eps: float | None = None,
    huber_from: ArrayLike | None = None,
) -> MCKFUpdate:
    """MCKF measurement update by fixed-point iteration (Chen et al. 2017; paper eq. 12-21).

    start: "prior" (Chen et al.) or "huber" (a convex Huber M-estimate first; module docstring).
    x_start (T, S, n): further starting points; per tag the fixed point with the highest
    correntropy sum_j G_sigma(e_j) (the objective of eq. 15-17) wins. NaN rows are skipped.
    huber_eps: eq. 20's threshold of the Huber stage (default eps): its answer is only the
    Gaussian stage's start, and the convex Huber cost has one minimiser, so a looser threshold
    or a ``huber_from`` (T, n) start near it (an iterated filter's previous answer) changes
    where the Gaussian stage starts by little and its cost by much.
    Vectorised over tags: each iteration works on the tags not yet converged (a mask), so
    batched results equal tag-by-tag results.
    """
    if start not in STARTS:
        raise GeometryError(f"start must be one of {STARTS}, got {start!r}")
    x_prior, P_prior = _as_state(x_prior, P_prior)
    z, H, R = measurement_arrays(x_prior, z, H, R)
    T, n = x_prior.shape
    m = z.shape[1]
    if max_iter < 1:
        raise GeometryError("max_iter must be >= 1")
    sig = np.asarray(sigma, dtype=float)
    if sig.ndim == 1:  # one bandwidth per tag
        sig = sig[:, None]
    try:
        sig = np.broadcast_to(sig, (T, n + m))
    except ValueError as exc:
        raise GeometryError(f"sigma of shape {np.shape(sigma)} for T={T}, n+m={n + m}") from exc
    if not np.all(sig > 0):
        raise GeometryError("sigma must be > 0")
    inv_2sig2 = 1.0 / (2.0 * sig**2)  # 1 / (2 sigma^2) of G_sigma

    Bp = _cholesky(P_prior, "P_prior")  # B_p B_p^T = P_prior      (eq. 12, D_k)
    Br = _cholesky(R, "R")  # B_r B_r^T = R
    Bp_inv = np.linalg.inv(Bp)  # B_p^-1 (whitening of the prior part, eq. 13)
    Br_inv = np.linalg.inv(Br)  # B_r^-1 (whitening of the measurement part)
    Ht = np.swapaxes(H, -1, -2)
    y, S, nis = innovation(x_prior, P_prior, z, H, R)  # y = z - H x_prior (fixed in eq. 18)

    huber_k = np.where(np.isfinite(sig), HUBER_K, np.inf)  # sigma = inf: plain KF in both stages
    pb = _Problem(x_prior, z, H, Ht, Bp, Br, Bp_inv, Br_inv, y, inv_2sig2, huber_k, eps, atol,
                  weight_floor, prior_weight_floor, max_iter)  # fmt: skip
    if start == "huber":
        pb_h = pb if huber_eps is None else replace(pb, eps=huber_eps)
        x0 = x_prior if huber_from is None else np.asarray(huber_from, float).reshape(T, n)
        x_h, _, _, it_h = _fixed_point(pb_h, x0, "huber")
        x, K, weights, n_iter = _fixed_point(pb, x_h, "gaussian")
        n_iter = n_iter + it_h
    else:
        x, K, weights, n_iter = _fixed_point(pb, x_prior, "gaussian")
    if x_start is not None:
        x, K, weights, n_iter = _best_of_starts(pb, x_start, x, K, weights, n_iter)

    P = joseph_update(P_prior, K, H, R)  # eq. 21 with the original R (Chen et al.)
    _, logdet = np.linalg.slogdet(S)
    loglik = -0.5 * (nis + logdet + m * _LOG_2PI)  # log N(y; 0, S) of the KF innovation
    return MCKFUpdate(x, P, y, S, K, nis, np.sqrt(nis), loglik, n_iter, weights)


@dataclass(frozen=True, eq=False)
class _Problem:
    """One batched MCKF update, whitened (eq. 12-13): the prior and the measurement, their
    Cholesky factors and inverses, the innovation y, the kernel's 1 / (2 sigma^2) per residual,
    the Huber threshold and the iteration's controls."""

    x_prior: FloatArray
    z: FloatArray
    H: FloatArray
    Ht: FloatArray
    Bp: FloatArray
    Br: FloatArray
    Bp_inv: FloatArray
    Br_inv: FloatArray
    y: FloatArray
    inv_2sig2: FloatArray
    huber_k: FloatArray
    eps: float
    atol: float
    weight_floor: float
    prior_weight_floor: float
    max_iter: int


def _residuals(pb: _Problem, idx: IntArray, xt: FloatArray) -> FloatArray:
    """e = d - W x_t, split into prior and measurement parts (eq. 13-14):
    [B_p^-1 (x_prior - x_t), B_r^-1 (z - H x_t)] for the tags idx."""
    e_x = np.einsum("tij,tj->ti", pb.Bp_inv[idx], pb.x_prior[idx] - xt)
    e_y = np.einsum("tij,tj->ti", pb.Br_inv[idx],
                    pb.z[idx] - np.einsum("tij,tj->ti", pb.H[idx], xt))  # fmt: skip
    return np.concatenate([e_x, e_y], axis=1)


def _kernel_weights(e: FloatArray, inv_2sig2: FloatArray, huber_k: FloatArray, stage: str,
                    floor: float) -> FloatArray:  # fmt: skip
    """Weights of whitened residuals e: G_sigma(e) = exp(-e^2 / (2 sigma^2)) (eq. 14, 17) or
    Huber's min(1, k / |e|), floored so that C^-1 stays finite."""
    if stage == "gaussian":
        w = np.exp(-(e**2) * inv_2sig2)
    else:
        w = np.minimum(1.0, huber_k / np.maximum(np.abs(e), 1e-300))
    return np.maximum(w, floor)


class _Rounds:
    """The fixed point's rounds over the tags still iterating: iterating gives each round's
    tag indices (none left, or max_iter rounds: the end); ``retire(idx, done)`` counts the
    round for idx and retires the converged ones (eq. 20)."""

    def __init__(self, T: int, max_iter: int) -> None:
        self.n_iter = np.zeros(T, dtype=np.int_)
        self._active = np.ones(T, dtype=bool)
        self._max_iter = max_iter

    def __iter__(self) -> Iterator[IntArray]:
        for _ in range(self._max_iter):
            idx = np.flatnonzero(self._active)
            if idx.size == 0:
                return
            yield idx

    def retire(self, idx: IntArray, done: BoolArray) -> None:
        self.n_iter[idx] += 1
        self._active[idx[done]] = False


def _converged(pb: _Problem, x_new: FloatArray, xt: FloatArray) -> BoolArray:
    """eq. 20: |x_t+1 - x_t| <= eps |x_t|, or under atol."""
    change = np.linalg.norm(x_new - xt, axis=1)
    return (change <= pb.eps * np.linalg.norm(xt, axis=1)) | (change <= pb.atol)


def _fixed_point(pb: _Problem, x0: FloatArray, stage: str) -> tuple[FloatArray, ...]:
    """Iterate eq. 18-20 from x0 with Gaussian (Chen) or Huber weights, on the tags not yet
    converged: (x, K, weights, n_iter)."""
    if pb.prior_weight_floor >= 1.0:
        return _fixed_point_information(pb, x0, stage)
    T, n = pb.x_prior.shape
    m = pb.z.shape[1]
    x = x0.copy()
    K = np.zeros((T, n, m))
    weights = np.ones((T, n + m))
    rounds = _Rounds(T, pb.max_iter)
    for idx in rounds:
        xt = x[idx]
        e = _residuals(pb, idx, xt)
        w = _kernel_weights(e, pb.inv_2sig2[idx], pb.huber_k[idx], stage, pb.weight_floor)
        w[:, :n] = np.maximum(w[:, :n], pb.prior_weight_floor)  # the prior stays a prior
        bp, br = pb.Bp[idx], pb.Br[idx]
        P_t = (bp / w[:, None, :n]) @ np.swapaxes(bp, -1, -2)  # P~ = B_p C_x^-1 B_p^T
        R_t = (br / w[:, None, n:]) @ np.swapaxes(br, -1, -2)  # R~ = B_r C_y^-1 B_r^T
        h = pb.H[idx]
        S_t = h @ P_t @ pb.Ht[idx] + R_t  # H P~ H^T + R~
        K_t = np.swapaxes(np.linalg.solve(S_t, h @ P_t), -1, -2)  # K~ = P~ H^T S~^-1 (eq. 18)
        x_new = pb.x_prior[idx] + np.einsum("tij,tj->ti", K_t, pb.y[idx])  # eq. 18-19
        done = _converged(pb, x_new, xt)
        x[idx], K[idx], weights[idx] = x_new, K_t, w
        rounds.retire(idx, done)
    return x, K, weights, rounds.n_iter


def _fixed_point_information(pb: _Problem, x0: FloatArray, stage: str) -> tuple[FloatArray, ...]:
    """`_fixed_point` when the prior is kept whole (prior_weight_floor >= 1, so C_x = I and
    P~ = P_prior), in information form: the same x, K and weights, with n x n solves instead
    of m x m ones (the machine pose filter: n = 14 + frames, m = frames x anchors). By the
    matrix inversion lemma, with H_w = B_r^-1 H, y_w = B_r^-1 y (whitened, eq. 13):

        K~ = P H^T (H P H^T + R~)^-1 = (P^-1 + H_w^T C_y H_w)^-1 H_w^T C_y B_r^-1
        x_{t+1} = x_prior + K~ y = x_prior + (P^-1 + H_w^T C_y H_w)^-1 H_w^T C_y y_w

    and the measurement residuals e_y = B_r^-1 (z - H x_t) = y_w - H_w (x_t - x_prior)."""
    T, n = pb.x_prior.shape
    Hw = pb.Br_inv @ pb.H  # (T, m, n)
    yw = np.einsum("tij,tj->ti", pb.Br_inv, pb.y)
    P_inv = np.swapaxes(pb.Bp_inv, -1, -2) @ pb.Bp_inv  # P^-1 = B_p^-T B_p^-1
    x = x0.copy()
    w_y = np.ones_like(yw)
    rounds = _Rounds(T, pb.max_iter)
    for idx in rounds:
        every = idx.size == T  # no gathers while every tag iterates (one tag: always)
        sel = slice(None) if every else idx
        xt, hw, x_pr = x[sel], Hw[sel], pb.x_prior[sel]
        e_y = yw[sel] - np.einsum("tij,tj->ti", hw, xt - x_pr)
        w = _kernel_weights(e_y, pb.inv_2sig2[sel, n:], pb.huber_k[sel, n:], stage,
                            pb.weight_floor)  # fmt: skip
        hwc = np.swapaxes(hw * w[:, :, None], -1, -2)  # H_w^T C_y (T, n, m)
        info = P_inv[sel] + hwc @ hw  # P^-1 + H_w^T C_y H_w
        rhs = np.einsum("tij,tj->ti", hwc, yw[sel])[..., None]
        x_new = x_pr + np.linalg.solve(info, rhs)[..., 0]  # eq. 18-19
        done = _converged(pb, x_new, xt)
        x[idx], w_y[idx] = x_new, w
        rounds.retire(idx, done)
    # the gain of each tag's last weights, once (the iteration needs only x)
    hwc = np.swapaxes(Hw * w_y[:, :, None], -1, -2)
    K = np.linalg.solve(P_inv + hwc @ Hw, hwc @ pb.Br_inv)  # K~ (eq. 18)
    weights = np.concatenate([np.ones((T, n)), w_y], axis=1)
    return x, K, weights, rounds.n_iter


def _correntropy(pb: _Problem, x: FloatArray) -> FloatArray:
    """The objective the fixed point maximises: sum_j G_sigma(e_j(x)) (eq. 15-17)."""
    e = _residuals(pb, np.arange(x.shape[0]), x)
    return np.sum(np.exp(-(e**2) * pb.inv_2sig2), axis=1)


def _best_of_starts(
    pb: _Problem, x_start: ArrayLike, x: FloatArray, K: FloatArray, weights: FloatArray,
    n_iter: IntArray,
) -> tuple[FloatArray, FloatArray, FloatArray, IntArray]:  # fmt: skip
    """Other starting points (e.g. a robust snapshot fix): keep the fixed point of highest
    correntropy per tag; a NaN start is skipped."""
    T, n = pb.x_prior.shape
    starts = np.asarray(x_start, dtype=float).reshape(T, -1, n)
    best = _correntropy(pb, x)
    for k in range(starts.shape[1]):
        x0 = starts[:, k]
        have = np.all(np.isfinite(x0), axis=1)
        if not np.any(have):
            continue
        xk, Kk, wk, ik = _fixed_point(pb, np.where(have[:, None], x0, pb.x_prior), "gaussian")
        ck = np.where(have, _correntropy(pb, xk), -np.inf)
        better = ck > best
        x[better], K[better], weights[better] = xk[better], Kk[better], wk[better]
        n_iter = n_iter + np.where(have, ik, 0)
        best = np.maximum(best, ck)
    return x, K, weights, n_iter


class MaximumCorrentropyKalmanFilter(KalmanFilter):
    """Batched MCKF with the interface of `KalmanFilter` plus the kernel bandwidth `sigma`.

    After `update`, besides the KalmanFilter attributes: n_iter (T,), weights (T, n + m)
    (NaN rows for tags not updated).
    """

    def __init__(
        self,
        x0: ArrayLike,
        P0: ArrayLike,
        F: ArrayLike | None = None,
        Q: ArrayLike | None = None,
        H: ArrayLike | None = None,
        R: ArrayLike | None = None,
        sigma: float | ArrayLike = DEFAULT_SIGMA,
        eps: float = DEFAULT_EPS,
        max_iter: int = DEFAULT_MAX_ITER,
        weight_floor: float = DEFAULT_WEIGHT_FLOOR,
    ) -> None:
        super().__init__(x0, P0, F, Q, H, R)
        self.sigma = sigma
        self.eps = eps
        self.max_iter = max_iter
        self.weight_floor = weight_floor
        self.n_iter = np.zeros(self.n_tags, dtype=np.int_)
        self.weights: FloatArray | None = None
        self._last_idx = np.arange(0)

    def _core(
        self, x: FloatArray, P: FloatArray, z: FloatArray, H: FloatArray, R: FloatArray
    ) -> MCKFUpdate:
        sig = np.asarray(self.sigma, dtype=float)
        if sig.ndim >= 1:  # per-tag sigma: keep only the rows being updated
            sig = sig[self._last_idx]
        return mckf_update(x, P, z, H, R, sig, self.eps, self.max_iter, self.weight_floor)

    def update(
        self,
        z: ArrayLike,
        R: ArrayLike | None = None,
        H: ArrayLike | None = None,
        active: ArrayLike | None = None,
    ) -> None:
        """MCKF measurement update; arguments as `KalmanFilter.update`."""
        T = self.n_tags
        act = np.ones(T, bool) if active is None else np.asarray(active, bool)
        self._last_idx = np.flatnonzero(act)
        zz, HH, RR = self._resolve(z, R, H)
        m, n = zz.shape[1], self.x.shape[1]
        self.n_iter = np.zeros(T, dtype=np.int_)
        self.weights = np.full((T, n + m), np.nan)
        # the shared bookkeeping of KalmanFilter.update, with _core = mckf_update
        super().update(zz, RR, HH, act)
        if self._last_idx.size:
            res: MCKFUpdate = self.last_result  # type: ignore[assignment]  (set by _core)
            self.n_iter[self._last_idx] = res.n_iter
            self.weights[self._last_idx] = res.weights
