"""Cramér–Rao lower bound of TDOA positioning, and small dense solves shared by the solvers.

For Gaussian TDOA noise d = h(p) + n, n ~ N(0, Q), the Fisher information of the position is

    F(p) = H^T Q^-1 H,        H = dh/dp  (rows of the paper's eq. 6, from ``tdoa.pair_model``)

and every unbiased estimator has cov >= F^-1 (Kay, *Fundamentals of Statistical Signal
Processing: Estimation Theory*, 1993, sec. 3.9). The bound on the position RMSE is
sqrt(trace F^-1). DESIGN.md judges every snapshot solver against this number.

Pure numpy, vectorised over leading batch axes.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import GeometryError
from roadtwin.geometry.tdoa import frame_covariance, frame_model, pair_model

FloatArray = NDArray[np.float64]

#: A 3x3 matrix whose determinant is below this fraction of the product of its diagonal
#: (Hadamard ratio; 1 for a diagonal SPD matrix, 0 for a singular one) is treated as singular.
#: 1e-12 leaves room for condition numbers up to ~1e4 per axis before a solve is refused.
SINGULAR_HADAMARD_RATIO = 1e-12


def inv3(m: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Explicit inverse of a stack of 3x3 matrices by the adjugate, and a per-matrix "ok" mask.

    For rows r0, r1, r2:  M^-1 = [r1 x r2 | r2 x r0 | r0 x r1] / det,  det = r0 . (r1 x r2).
    Unlike ``np.linalg.inv`` it never raises on one singular matrix in a batch: singular entries
    (see ``SINGULAR_HADAMARD_RATIO``, meant for symmetric positive semi-definite input) get a
    zero inverse and ok = False, so callers can keep their previous value there.

    m: (..., 3, 3). Returns inverse (..., 3, 3) and ok (...).
    """
    m = np.asarray(m, dtype=float)
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # cofactors (adjugate = transpose of the cofactor matrix)
    c00 = e * i - f * h
    c01 = f * g - d * i
    c02 = d * h - e * g
    det = a * c00 + b * c01 + c * c02  # det = r0 . (r1 x r2)
    scale = np.abs(a * e * i)  # Hadamard bound of an SPD matrix: det <= prod(diag)
    ok = np.isfinite(det) & (np.abs(det) > SINGULAR_HADAMARD_RATIO * scale) & (scale > 0)
    inv_det = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    out = np.empty(m.shape, dtype=float)
    out[..., 0, 0] = c00
    out[..., 1, 0] = c01
    out[..., 2, 0] = c02
    out[..., 0, 1] = c * h - b * i
    out[..., 1, 1] = a * i - c * g
    out[..., 2, 1] = b * g - a * h
    out[..., 0, 2] = b * f - c * e
    out[..., 1, 2] = c * d - a * f
    out[..., 2, 2] = a * e - b * d
    out *= inv_det[..., None, None]
    return out, ok


def gram(A: FloatArray, B: FloatArray) -> FloatArray:
    """A^T B for stacks of tall matrices: A (..., P, i), B (..., P, j) -> (..., i, j).

    The normal matrices of every least-squares step here (G^T W G, H^T W H, A^T W A) are
    this product. matmul on the transposed view runs one small BLAS product per matrix,
    about 10x faster than the einsum "...pi,...pj->...ij" on 30,000 stacked 7x3 matrices;
    each matrix is computed on its own, so a batch gives what its members give one by one.
    """
    return np.matmul(np.swapaxes(A, -1, -2), B)


def weight_matrix(Q: FloatArray) -> FloatArray:
    """W = Q^+ (the pseudo-inverse; Q^-1 when Q is SPD) of a (stack of) TDOA covariance(s).

    Redundant pairs of one blink (more pairs than anchors - 1, e.g. all pairs of a frame) have
    a singular Q = C diag(s^2) C^T; Q^+ is then the right weight: it gives the same estimate
    and bound as the independent reference pairs.
    """
    Q = np.asarray(Q, dtype=float)
    if Q.shape[-1] != Q.shape[-2]:
        raise GeometryError(f"covariance must be square, got shape {Q.shape}")
    return np.linalg.pinv(Q, hermitian=True)


def _information(H: FloatArray, Q: FloatArray) -> FloatArray:
    """F = H^T Q^-1 H for H (..., P, 3), Q (..., P, P)."""
    if np.asarray(Q).shape[-1] != H.shape[-2]:
        raise GeometryError(
            f"covariance is {np.asarray(Q).shape[-1]}-square for {H.shape[-2]} rows"
        )
    WH = weight_matrix(Q) @ H  # Q^-1 H
    return gram(H, WH)  # H^T Q^-1 H


def fisher_information(pos: FloatArray, anchors: FloatArray, Q: FloatArray) -> FloatArray:
    """Fisher information F = H^T Q^-1 H of a reference-anchor frame at ``pos``.

    pos (..., 3); anchors (..., M, 3), anchor 0 the reference; Q (..., M-1, M-1) TDOA covariance
    in m^2. Returns (..., 3, 3) in 1/m^2.
    """
    _, H = frame_model(pos, anchors)
    return _information(H, Q)


def _bound(F: FloatArray) -> FloatArray:
    """F^-1; a singular F (tag not observable, e.g. coplanar anchors) gives an infinite bound."""
    cov, ok = inv3(F)
    return np.where(ok[..., None, None], cov, np.inf)


def crlb_covariance(
    pos: FloatArray, anchors: FloatArray, sigma_toa_m: float | FloatArray
) -> FloatArray:
    """CRLB position covariance F^-1 (..., 3, 3) in m^2 for independent TOA noise.

    sigma_toa_m: scalar or (..., M) per-anchor TOA standard deviation in metres; the TDOA
    covariance is ``frame_covariance`` (correlated through the reference anchor).
    Unobservable geometries give +inf entries (never NaN).
    """
    anchors = np.asarray(anchors, dtype=float)
    Q = frame_covariance(sigma_toa_m, anchors.shape[-2])
    return _bound(fisher_information(pos, anchors, Q))


def crlb_rmse(pos: FloatArray, anchors: FloatArray, sigma_toa_m: float | FloatArray) -> FloatArray:
    """Lower bound of the 3D position RMSE, sqrt(trace F^-1), in metres; shape (...)."""
    cov = crlb_covariance(pos, anchors, sigma_toa_m)
    return np.sqrt(np.trace(cov, axis1=-2, axis2=-1))


def crlb_covariance_pairs(
    pos: FloatArray, anchor_a: FloatArray, anchor_b: FloatArray, Q: FloatArray
) -> FloatArray:
    """CRLB covariance (..., 3, 3) for arbitrary pairs d_k = |p - b_k| - |p - a_k|.

    anchor_a, anchor_b (..., P, 3); Q (..., P, P) their covariance (``tdoa.pair_covariance`` for
    pairs of one blink, diagonal for pairs from independent blinks).
    """
    _, H = pair_model(pos, np.asarray(anchor_a, float), np.asarray(anchor_b, float))
    return _bound(_information(H, Q))
