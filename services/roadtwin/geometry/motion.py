"""Process noise that adapts to the motion: covariance matching on the velocity corrections.

A constant-velocity filter needs the white-acceleration PSD q of what carries the tag: a
roadheader (q ~ 0.002 m^2/s^3) barely changes speed, a walking person or a shuttle car does
(q ~ 0.5-4). One default cannot serve both, so q is learnt per tag from the data: under a
correct q the velocity correction of an update, dv = v+ - v-, has covariance
E[dv dv^T] = K S K^T|vv = P-_vv - P+_vv, so

    r = dv^T (P-_vv - P+_vv)^-1 dv  ~  chi^2(3)   (E r = 3).

Too small a q (the tag accelerates, the filter lags) gives r >> 3; too large a q (a standing
machine, a filter that expects sudden turns) gives r < 3. Each update moves q in the log
domain, q <- q exp(gain (r / 3 - 1)), clipped to [Q_MIN, Q_MAX] (a covariance-matching
adaptive filter in the spirit of Mehra, IEEE TAC 17(5), 1972). The caller adapts only on
updates it trusts (frames no NLOS hypothesis contests), so a bias step does not read as motion.

Pure numpy, vectorised over tags.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Bounds of the learnt white-acceleration PSD (m^2/s^3): a standing machine, a fast vehicle.
Q_MIN = 1e-4
Q_MAX = 10.0
#: Log-domain step per update: ~50 updates (5 s at 10 Hz, 1 s at 50 Hz) to move q by e^1
#: when r stays at 2 x its mean.
GAIN = 0.02
#: r is clipped at this (a chi^2(3) 99.9 % quantile is 16.3), so one freak update moves q by
#: at most exp(GAIN (R_CLIP / 3 - 1)).
R_CLIP = 30.0


def adapt_accel_psd(
    q: FloatArray, v_prior: FloatArray, v_post: FloatArray, Pvv_prior: FloatArray,
    Pvv_post: FloatArray, gain: float = GAIN,
) -> FloatArray:  # fmt: skip
    """The tags' q (K,) after updates that moved their velocity from v_prior to v_post (K, 3)
    with velocity covariances Pvv_prior, Pvv_post (K, 3, 3) (module docstring). Rows whose
    statistic is not finite keep their q."""
    dv = v_post - v_prior
    D = Pvv_prior - Pvv_post
    D = 0.5 * (D + np.swapaxes(D, 1, 2)) + 1e-12 * np.eye(3)
    with np.errstate(invalid="ignore", divide="ignore"):
        sol = np.linalg.solve(D, dv[..., None])[..., 0]
    r = np.einsum("ki,ki->k", dv, sol)
    step = gain * (np.minimum(r, R_CLIP) / 3.0 - 1.0)
    q_new = np.clip(q * np.exp(np.where(np.isfinite(step), step, 0.0)), Q_MIN, Q_MAX)
    return np.where(np.isfinite(q_new), q_new, q)
