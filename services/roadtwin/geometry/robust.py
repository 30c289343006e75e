"""Robust snapshot fix of a synchronous frame: correntropy M-estimation in the TOA domain.

A frame of M anchors (anchor 0 the reference) gives d_i = R_i - R_0 + n_i - n_0 (paper eq. 1).
With rho_0 = 0, rho_i = d_i, every anchor contributes one equation with its own noise,

    rho_i = |p - a_i| + beta + n_i,   i = 0..M-1,   n_i ~ N(0, s^2) independent,

where beta = -(R_0 + n_0) is a nuisance offset (eliminating it gives back the correlated TDOA
model of Chan & Ho). In this form an obstructed anchor, the reference included, spoils one
equation only, so with M >= 5 it can be found and down-weighted. We minimise

    J(p, beta) = sum_i s^2 * rho_k(e_i),   e_i = (rho_i - |p - a_i| - beta) / s

by iteratively reweighted Gauss-Newton (IRLS): weights w_i = psi(e_i) / e_i, then the weighted
normal equations (A^T W A) [dp; dbeta] = A^T W r with A_i = [(p - a_i)^T / |p - a_i|, 1].
First with Huber weights w = min(1, k / |e|) (convex loss, so the answer hardly depends on the
seed), then with the Gaussian (correntropy) kernel w = exp(-e^2 / (2 sigma^2)) of the MCKF
(redescending: an obstructed anchor ends with weight ~0 instead of k / |e|).

Several seeds per frame can be given (the C-T fix, a track's prediction); the one with the lowest
correntropy loss sum(1 - G_sigma(e_i)) wins. Vectorised over frames and seeds; no I/O.

`robust_pairs_fix` is the same estimator for a window of independent anchor pairs (asynchronous
input): d_k = |p - b_k| - |p - a_k| + n_k, n_k ~ N(0, s_k^2) independent, unknown p only.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import GeometryError
from roadtwin.geometry.crlb import gram
from roadtwin.geometry.mckf import DEFAULT_SIGMA, HUBER_K

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: IRLS iterations of each stage; Gauss-Newton from a C-T seed converges in 3-6.
ROBUST_ITERATIONS = 12
#: Stop a stage when the position step is below this (m).
ROBUST_TOL_M = 1e-6
#: Floor of the weights (as in the MCKF) so the normal equations stay solvable.
WEIGHT_FLOOR = 1e-12
#: An anchor counts as an inlier of the final fit when its kernel weight is at least this.
INLIER_WEIGHT = 0.5


class RobustFix(NamedTuple):
    """pos (E, 3); cov (E, 3, 3) of p from the weighted normal equations; weights (E, M) of the
    final fit (0 where not heard); n_inliers (E,); loss (E,) sum of 1 - G(e); ok (E,)."""

    pos: FloatArray
    cov: FloatArray
    weights: FloatArray
    n_inliers: NDArray[np.int_]
    loss: FloatArray
    ok: BoolArray


def _irls(
    anchors: FloatArray, rho: FloatArray, heard: BoolArray, p: FloatArray, beta: FloatArray,
    s: float, sigma: float, stage: str,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:  # fmt: skip
    """One IRLS stage for N problems: returns p (N, 3), beta (N,), weights (N, M), e (N, M).

    Each round works on the problems whose p moved in the round before (the others' weights and
    residuals are what they were), so a problem costs the rounds it takes, not the slowest's.
    """
    n = rho.shape[0]
    w = np.zeros(rho.shape)
    e = np.zeros(rho.shape)
    p, beta = p.copy(), beta.copy()
    active = np.ones(n, dtype=bool)  # per problem, so a batch equals one by one
    moved = active.copy()
    for _ in range(ROBUST_ITERATIONS):
        k = np.flatnonzero(moved)
        a, hd, rk = (anchors, heard, rho) if k.size == n else (anchors[k], heard[k], rho[k])
        diff = p[k][:, None, :] - a  # p - a_i
        rng_i = np.maximum(np.linalg.norm(diff, axis=-1), 1e-9)  # R_i
        ek = np.where(hd, (rk - rng_i - beta[k][:, None]) / s, 0.0)  # whitened residuals
        if stage == "huber":
            wk = np.minimum(1.0, HUBER_K / np.maximum(np.abs(ek), 1e-300))
        else:
            wk = np.exp(-(ek**2) / (2.0 * sigma**2))  # G_sigma(e)
        wk = np.where(hd, np.maximum(wk, WEIGHT_FLOOR), 0.0)
        A = np.concatenate([diff / rng_i[..., None], np.ones((*rk.shape, 1))], axis=-1)
        Aw = A * wk[..., None]
        N = gram(Aw, A)  # A^T W A (s^2 cancels)
        g = np.einsum("nmi,nm->ni", Aw, ek * s)  # A^T W r
        step = np.linalg.solve(N + 1e-12 * np.eye(4), g[..., None])[..., 0]
        step = np.where(active[k][:, None], step, 0.0)
        p[k] += step[:, :3]
        beta[k] += step[:, 3]
        e[k], w[k] = ek, wk
        moved = active.copy()
        active[k] &= np.linalg.norm(step[:, :3], axis=1) >= ROBUST_TOL_M
        if not np.any(active):
            break
    return p, beta, w, e


def robust_fix(
    anchors: FloatArray,
    tdoa_m: FloatArray,
    valid: BoolArray,
    seeds: FloatArray,
    sigma_toa_m: float,
    sigma: float = DEFAULT_SIGMA,
) -> RobustFix:
    """Robust fixes of E frames (module docstring).

    anchors (E, M, 3) reference first; tdoa_m (E, M-1); valid (E, M-1) TDOAs present;
    seeds (E, S, 3) starting positions (NaN rows are skipped); sigma_toa_m: TOA noise (m);
    sigma: kernel bandwidth in whitened units (the MCKF's).
    """
    anchors = np.asarray(anchors, dtype=float)
    E, M = anchors.shape[0], anchors.shape[1]
    seeds = np.asarray(seeds, dtype=float)
    if seeds.ndim != 3 or seeds.shape[0] != E or seeds.shape[2] != 3:
        raise GeometryError(f"seeds must be (E={E}, S, 3), got {seeds.shape}")
    if not sigma_toa_m > 0:
        raise GeometryError("sigma_toa_m must be > 0")
    S = seeds.shape[1]
    rho = np.concatenate([np.zeros((E, 1)), np.asarray(tdoa_m, dtype=float)], axis=1)
    heard = np.concatenate([np.ones((E, 1), bool), np.asarray(valid, bool)], axis=1)
    # every (frame, seed) is one problem
    anc_n = np.repeat(anchors, S, axis=0)
    rho_n = np.repeat(rho, S, axis=0)
    heard_n = np.repeat(heard, S, axis=0)
    p = seeds.reshape(E * S, 3).copy()
    seeded = np.all(np.isfinite(p), axis=1)
    p[~seeded] = anc_n[~seeded].mean(axis=1)
    rng0 = np.linalg.norm(p[:, None, :] - anc_n, axis=-1)
    beta = np.sum(np.where(heard_n, rho_n - rng0, 0.0), axis=1) / heard_n.sum(axis=1)
    p, beta, _, _ = _irls(anc_n, rho_n, heard_n, p, beta, sigma_toa_m, sigma, "huber")
    p, beta, w, e = _irls(anc_n, rho_n, heard_n, p, beta, sigma_toa_m, sigma, "gaussian")
    loss = np.sum(np.where(heard_n, 1.0 - np.exp(-(e**2) / (2.0 * sigma**2)), 0.0), axis=1)
    loss = np.where(seeded & np.all(np.isfinite(p), axis=1), loss, np.inf)
    best = np.argmin(loss.reshape(E, S), axis=1)
    pick = np.arange(E) * S + best
    p, w, loss = p[pick], w[pick], loss[pick]
    diff = p[:, None, :] - anchors
    rng_i = np.maximum(np.linalg.norm(diff, axis=-1), 1e-9)
    A = np.concatenate([diff / rng_i[..., None], np.ones((E, M, 1))], axis=-1)
    N = gram(A * w[..., None], A) / sigma_toa_m**2  # information of (p, beta)
    with np.errstate(invalid="ignore"):
        try:
            C = np.linalg.inv(N)
        except np.linalg.LinAlgError:
            C = np.linalg.pinv(N)
    cov = C[:, :3, :3]
    n_in = np.sum(heard & (w >= INLIER_WEIGHT), axis=1)
    ok = np.isfinite(loss) & np.all(np.isfinite(cov.reshape(E, -1)), axis=1) & (n_in >= 4)
    return RobustFix(p, cov, np.where(heard, w, 0.0), n_in, loss, ok)


def robust_pairs_fix(
    anchor_a: FloatArray,
    anchor_b: FloatArray,
    tdoa_m: FloatArray,
    valid: BoolArray,
    seeds: FloatArray,
    sigma_pair_m: float,
    sigma: float = DEFAULT_SIGMA,
) -> RobustFix:
    """Robust fixes of W windows of K pairs (padded: valid (W, K)); anchors (W, K, 3);
    tdoa_m (W, K); seeds (W, S, 3); sigma_pair_m: std of one pair's TDOA noise (m).

    IRLS as in `robust_fix` with e_k = (d_k - |p - b_k| + |p - a_k|) / s and the Jacobian row
    (p - b_k)^T / |p - b_k| - (p - a_k)^T / |p - a_k| (paper eq. 1, 6). weights (W, K) are per pair;
    n_inliers counts pairs.
    """
    a = np.asarray(anchor_a, dtype=float)
    b = np.asarray(anchor_b, dtype=float)
    d = np.asarray(tdoa_m, dtype=float)
    v = np.asarray(valid, bool)
    W = d.shape[0]
    seeds = np.asarray(seeds, dtype=float)
    if seeds.ndim != 3 or seeds.shape[0] != W or seeds.shape[2] != 3:
        raise GeometryError(f"seeds must be (W={W}, S, 3), got {seeds.shape}")
    if not sigma_pair_m > 0:
        raise GeometryError("sigma_pair_m must be > 0")
    S = seeds.shape[1]
    a_n, b_n = np.repeat(a, S, axis=0), np.repeat(b, S, axis=0)
    d_n, v_n = np.repeat(d, S, axis=0), np.repeat(v, S, axis=0)
    p = seeds.reshape(W * S, 3).copy()
    seeded = np.all(np.isfinite(p), axis=1)
    p[~seeded] = 0.5 * (a_n[~seeded] + b_n[~seeded]).mean(axis=1)
    s = sigma_pair_m

    def residuals(p: FloatArray) -> tuple[FloatArray, FloatArray]:
        da, db = p[:, None, :] - a_n, p[:, None, :] - b_n
        ra = np.maximum(np.linalg.norm(da, axis=-1), 1e-9)
        rb = np.maximum(np.linalg.norm(db, axis=-1), 1e-9)
        e = np.where(v_n, (d_n - (rb - ra)) / s, 0.0)
        J = db / rb[..., None] - da / ra[..., None]
        return e, J

    w = np.zeros(d_n.shape)
    e = np.zeros(d_n.shape)
    for stage in ("huber", "gaussian"):
        active = np.ones(p.shape[0], dtype=bool)  # per problem, so a batch equals one by one
        for _ in range(ROBUST_ITERATIONS):
            e, J = residuals(p)
            if stage == "huber":
                w = np.minimum(1.0, HUBER_K / np.maximum(np.abs(e), 1e-300))
            else:
                w = np.exp(-(e**2) / (2.0 * sigma**2))
            w = np.where(v_n, np.maximum(w, WEIGHT_FLOOR), 0.0)
            Jw = J * w[..., None]
            N = gram(Jw, J)
            g = np.einsum("nki,nk->ni", Jw, e * s)
            step = np.linalg.solve(N + 1e-12 * np.eye(3), g[..., None])[..., 0]
            step = np.where(active[:, None], step, 0.0)
            p = p + step
            active &= np.linalg.norm(step, axis=1) >= ROBUST_TOL_M
            if not np.any(active):
                break
    e, J = residuals(p)
    loss = np.sum(np.where(v_n, 1.0 - np.exp(-(e**2) / (2.0 * sigma**2)), 0.0), axis=1)
    loss = np.where(seeded & np.all(np.isfinite(p), axis=1), loss, np.inf)
    best = np.argmin(loss.reshape(W, S), axis=1)
    pick = np.arange(W) * S + best
    p, w, loss, J = p[pick], w[pick], loss[pick], J[pick]
    N = gram(J * w[..., None], J) / s**2
    try:
        cov = np.linalg.inv(N)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(N)
    n_in = np.sum(v & (w >= INLIER_WEIGHT), axis=1)
    ok = np.isfinite(loss) & np.all(np.isfinite(cov.reshape(W, -1)), axis=1) & (n_in >= 3)
    return RobustFix(p, cov, np.where(v, w, 0.0), n_in, loss, ok)
