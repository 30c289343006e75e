"""TOA noise scale from the data itself: how much snapshot fixes jitter against their covariance.

Every weight in the locator (the C-T normal equations, the Kalman R, the MCKF kernel, which is in
units of the measurement std) assumes a TOA noise sigma_0. A receiver noisier than assumed makes
the kernel reject good measurements (measured: true 15 cm, assumed 5 cm, async ring pairs: MCKF
32 cm against KF 20 cm; with the right sigma both are 10 cm).

The estimate uses the fixes a snapshot solver already made (C-T fixes of frames, window fits of
asynchronous pairs), each with its covariance C_k computed for sigma_0; C_k scales with sigma^2.
Three consecutive fixes of one tag at t_{k-1}, t_k, t_{k+1} (gaps dt_1, dt_2, rho = dt_2 / dt_1)
give the constant-velocity prediction error

    e_k = z_{k+1} - (1 + rho) z_k + rho z_{k-1},   cov(e_k) = C_{k+1} + (1+rho)^2 C_k + rho^2 C_{k-1}

(the motion cancels up to acceleration * dt^2, millimetres at UWB rates), so
q_k = e_k^T cov(e_k)^-1 e_k ~ (sigma / sigma_0)^2 chi^2(3), and

    sigma = sigma_0 * sqrt(quantile_k(q_k, 1/4) / quantile(chi^2(3), 1/4)).

Residual-based estimates (the spread of TDOA residuals about a fit) are inflated by every NLOS
link: on the NLOS roadway they gave 0.28 m for a true 0.05 m. An NLOS bias persists over an
episode (seconds), so it cancels in e_k except where it switches, and a low quantile ignores
those and the extra spread of obstructed links.
Pure numpy, no I/O.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]

#: The quantile of q_k the estimate matches to chi^2(3): a lower quartile, so the triplets an
#: NLOS link switched or widened (on the NLOS roadway about half, with the Markov links' extra
#: spread) do not inflate it (median: 0.088 m for a true 0.05 m there; quartile: see tests).
QUANTILE = 0.25


def _chi2_3_cdf(x: float) -> float:
    """CDF of chi^2 with 3 degrees of freedom, closed form: erf(sqrt(x/2)) - sqrt(2x/pi) e^(-x/2)."""
    return math.erf(math.sqrt(x / 2.0)) - math.sqrt(2.0 * x / math.pi) * math.exp(-x / 2.0)


def _chi2_3_ppf(q: float) -> float:
    """Quantile of chi^2(3) by bisection of the closed-form CDF (scipy.stats costs 1.7 s to import)."""
    lo, hi = 0.0, 100.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _chi2_3_cdf(mid) < q:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


CHI2_3_QUANTILE = _chi2_3_ppf(QUANTILE)
#: An estimate is only made from this many triplets.
MIN_TRIPLETS = 20
#: Triplets with a gap longer than this (s) are skipped: the constant-velocity assumption fails.
MAX_GAP_S = 1.0
#: Estimates are clipped to this range (m): below, a receiver time-stamps better than any UWB
#: chip does; above, the data are not ranging at all.
SIGMA_RANGE_M = (0.005, 2.0)


def sigma_from_fix_jitter(
    tag: IntArray, t_s: FloatArray, pos: FloatArray, cov: FloatArray, sigma0_m: float
) -> tuple[float, int]:
    """TOA sigma (m) from snapshot fixes and their covariances computed for sigma0_m.

    tag (E,) ints; t_s (E,); pos (E, 3); cov (E, 3, 3). Rows of any order; non-finite fixes
    are skipped. Returns (sigma, triplets used), sigma NaN below MIN_TRIPLETS triplets.
    """
    tag = np.asarray(tag)
    t = np.asarray(t_s, dtype=float)
    z = np.asarray(pos, dtype=float)
    C = np.asarray(cov, dtype=float)
    good = np.all(np.isfinite(z), axis=1) & np.all(np.isfinite(C.reshape(-1, 9)), axis=1)
    idx = np.flatnonzero(good)
    idx = idx[np.lexsort((t[idx], tag[idx]))]
    tg, t, z, C = tag[idx], t[idx], z[idx], C[idx]
    if t.size < 3:
        return float("nan"), 0
    dt1, dt2 = t[1:-1] - t[:-2], t[2:] - t[1:-1]
    same = (tg[:-2] == tg[1:-1]) & (tg[1:-1] == tg[2:])
    ok = same & (dt1 > 0) & (dt2 > 0) & (dt1 <= MAX_GAP_S) & (dt2 <= MAX_GAP_S)
    if np.count_nonzero(ok) < MIN_TRIPLETS:
        return float("nan"), int(np.count_nonzero(ok))
    rho = (dt2 / np.where(dt1 > 0, dt1, 1.0))[ok]
    k = np.flatnonzero(ok) + 1  # middle fix of each triplet
    e = z[k + 1] - (1.0 + rho)[:, None] * z[k] + rho[:, None] * z[k - 1]
    S = C[k + 1] + ((1.0 + rho) ** 2)[:, None, None] * C[k] + (rho**2)[:, None, None] * C[k - 1]
    try:
        q = np.einsum("ki,ki->k", e, np.linalg.solve(S, e[..., None])[..., 0])
    except np.linalg.LinAlgError:
        return float("nan"), 0
    q = q[np.isfinite(q)]
    if q.size < MIN_TRIPLETS:
        return float("nan"), int(q.size)
    sigma = sigma0_m * float(np.sqrt(np.quantile(q, QUANTILE) / CHI2_3_QUANTILE))
    return float(np.clip(sigma, *SIGMA_RANGE_M)), int(q.size)


#: `sigma_from_residuals`: start from a lower quartile of |r| matched to the half-normal, then
#: iterate the second moment of the residuals within TRUNCATE_AT estimated sigmas, corrected for
#: the truncation: the NLOS residuals (decimetres and more) then drop out instead of pulling.
RESIDUAL_QUANTILE = 0.25
_NORM = NormalDist()
_HALF_NORMAL_QUANTILE = _NORM.inv_cdf(0.5 + RESIDUAL_QUANTILE / 2.0)
TRUNCATE_AT = 2.5
#: E[x^2 | |x| < c] / sigma^2 for a Gaussian x: 1 - 2 c phi(c) / (2 Phi(c) - 1).
_TRUNCATED_VARIANCE = 1.0 - 2.0 * TRUNCATE_AT * _NORM.pdf(TRUNCATE_AT) / (
    2.0 * _NORM.cdf(TRUNCATE_AT) - 1.0
)
TRUNCATION_ITERATIONS = 30


def sigma_from_residuals(
    residual_m: FloatArray, n_obs: float, n_params: float
) -> tuple[float, int]:
    """Noise std (m) of single links from the residuals of robust fits, one number per link.

    residual_m (K,) residuals of all fits (e.g. rho_i - |p - a_i| - beta of robust TOA-domain
    frame fits, `roadtwin.geometry.robust`); n_obs, n_params: mean measurements and unknowns per
    fit (a least-squares residual has variance s^2 (n - p) / n). A fix jitters with every link
    it uses, so `sigma_from_fix_jitter` sees the obstructed links' extra spread in every fix;
    a residual belongs to one link, and most links are clear. With s_0 = quantile(|r|, 1/4) /
    Phi^-1(5/8), iterate s_j+1^2 = mean(r^2 : |r| < c s_j) / (1 - 2 c phi(c) / (2 Phi(c) - 1)),
    c = TRUNCATE_AT; then s = s_J * sqrt(n / (n - p)).

    Returns (sigma or NaN below MIN_TRIPLETS residuals or when n <= p, residuals used).
    """
    r = np.abs(np.asarray(residual_m, dtype=float))
    r = r[np.isfinite(r)]
    if r.size < MIN_TRIPLETS or not n_obs > n_params:
        return float("nan"), int(r.size)
    s = float(np.quantile(r, RESIDUAL_QUANTILE)) / _HALF_NORMAL_QUANTILE
    for _ in range(TRUNCATION_ITERATIONS):
        inside = r[r < TRUNCATE_AT * s]
        if inside.size < MIN_TRIPLETS:
            break
        s_new = float(np.sqrt(np.mean(inside**2) / _TRUNCATED_VARIANCE))
        done = abs(s_new - s) <= 1e-4 * s
        s = s_new
        if done:
            break
    s *= float(np.sqrt(n_obs / (n_obs - n_params)))
    return float(np.clip(s, *SIGMA_RANGE_M)), int(r.size)
