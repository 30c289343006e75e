"""TDOA measurement model (paper eq. 1) and its noise covariance.

A TDOA measurement of the pair (a, b) is the range difference

    d_ab = |p - b| - |p - a|            (metres; contract of DESIGN.md: dist(tag, b) - dist(tag, a))

A synchronous frame of M anchors with reference anchor 0 is the pair set (0, i), i = 1..M-1,
which is the paper's eq. 1: D_i = R_i - R_1.

Every function here is pure numpy, vectorised over leading "batch" axes (epochs, tags).
Shapes use E for the batch, P for pairs, M for anchors of one frame.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import GeometryError

FloatArray = NDArray[np.float64]

#: Ranges shorter than this are clamped before dividing, so a tag sitting on an anchor does
#: not give an infinite Jacobian (1 micrometre is far below any UWB resolution).
MIN_RANGE_M = 1e-6


def ranges(pos: FloatArray, anchors: FloatArray) -> FloatArray:
    """Euclidean ranges R_i = |p - a_i|.

    pos: (..., 3); anchors: (..., N, 3) broadcastable against pos[..., None, :]. Returns (..., N).
    """
    diff = np.asarray(pos)[..., None, :] - np.asarray(anchors)
    return np.sqrt(np.einsum("...k,...k->...", diff, diff))


def pair_model(
    pos: FloatArray, anchor_a: FloatArray, anchor_b: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Predicted range differences and their Jacobian for arbitrary anchor pairs.

    h(p) = |p - b| - |p - a|
    H    = dh/dp = (p - b)/|p - b| - (p - a)/|p - a|   (one row per pair)

    pos: (..., 3); anchor_a, anchor_b: (..., P, 3). Returns h (..., P) and H (..., P, 3).
    """
    da, db, ra, rb = _pair_ranges(pos, anchor_a, anchor_b)
    h = rb - ra
    H = np.divide(db, rb[..., None])
    H -= da / ra[..., None]
    return h, H


def _pair_ranges(
    pos: FloatArray, anchor_a: FloatArray, anchor_b: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """p - a, p - b and the ranges |p - a|, |p - b| (clamped to MIN_RANGE_M) of pair_model."""
    pos = np.asarray(pos, dtype=float)
    da = pos[..., None, :] - anchor_a
    db = pos[..., None, :] - anchor_b
    ra = np.maximum(np.sqrt(np.einsum("...k,...k->...", da, da)), MIN_RANGE_M)
    rb = np.maximum(np.sqrt(np.einsum("...k,...k->...", db, db)), MIN_RANGE_M)
    return da, db, ra, rb


def frame_predicted(pos: FloatArray, anchors: FloatArray) -> FloatArray:
    """The h of ``frame_model`` without its Jacobian: D_i = R_i - R_0 (..., M-1)."""
    anchors = np.asarray(anchors, dtype=float)
    ref = np.broadcast_to(anchors[..., :1, :], anchors[..., 1:, :].shape)
    _, _, ra, rb = _pair_ranges(pos, ref, anchors[..., 1:, :])
    return rb - ra


def frame_model(pos: FloatArray, anchors: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Model of a synchronous frame, anchor 0 the reference (paper eq. 1 and the rows of eq. 6).

    D_i = R_i - R_0, i = 1..M-1
    dD_i/dp = (p - a_i)/R_i - (p - a_0)/R_0

    pos: (..., 3); anchors: (..., M, 3). Returns h (..., M-1) and H (..., M-1, 3).
    """
    anchors = np.asarray(anchors, dtype=float)
    if anchors.shape[-2] < 2:
        raise GeometryError("a TDOA frame needs at least 2 anchors")
    ref = np.broadcast_to(anchors[..., :1, :], anchors[..., 1:, :].shape)
    return pair_model(pos, ref, anchors[..., 1:, :])


def frame_residual(
    pos: FloatArray, anchors: FloatArray, d: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(predicted, residual, H) of a synchronous frame, the shape every measurement model returns.

    residual = d - h(p)  (the K_t vector of the paper's eq. 6).
    """
    h, H = frame_model(pos, anchors)
    return h, np.asarray(d) - h, H


def pair_residual(
    pos: FloatArray, anchor_a: FloatArray, anchor_b: FloatArray, d: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(predicted, residual, H) of arbitrary pairs; residual = d - h(p)."""
    h, H = pair_model(pos, anchor_a, anchor_b)
    return h, np.asarray(d) - h, H


def frame_covariance(sigma_toa_m: float | FloatArray, m: int) -> FloatArray:
    """Covariance of the M-1 TDOAs of a reference-anchor frame from independent TOA noise.

    With TOA errors n_i ~ N(0, s_i^2) and D_i = (R_i + n_i) - (R_0 + n_0):
        Q = diag(s_1^2 .. s_{M-1}^2) + s_0^2 * 1 1^T
    For equal s this is the familiar Q = s^2 (I + 1 1^T) of Chan & Ho (1994).

    sigma_toa_m: scalar or (..., M) per-anchor standard deviation in metres. Returns (..., M-1, M-1).
    """
    s = np.asarray(sigma_toa_m, dtype=float)
    if s.ndim == 0:
        s = np.full(m, float(s))
    if s.shape[-1] != m:
        raise GeometryError(f"sigma_toa_m has {s.shape[-1]} entries for {m} anchors")
    var = s**2
    Q = var[..., 0, None, None] * np.ones((m - 1, m - 1))
    idx = np.arange(m - 1)
    Q[..., idx, idx] += var[..., 1:]
    return Q


def pair_covariance(
    index_a: NDArray[np.int_], index_b: NDArray[np.int_], sigma_toa_m: FloatArray
) -> FloatArray:
    """Covariance of a set of pairs measured on the SAME blink, from independent TOA noise.

    With incidence matrix C (P x N), C[k, b_k] = +1, C[k, a_k] = -1:  Q = C diag(s^2) C^T.
    Pairs from different blinks are independent: their covariance is diagonal, s_a^2 + s_b^2.
    """
    s = np.asarray(sigma_toa_m, dtype=float)
    ia = np.asarray(index_a)
    ib = np.asarray(index_b)
    C = np.zeros((ia.shape[-1], s.shape[-1]))
    k = np.arange(ia.shape[-1])
    C[k, ib] += 1.0
    C[k, ia] -= 1.0
    return (C * s**2) @ C.T
