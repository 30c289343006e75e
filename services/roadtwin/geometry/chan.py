"""Closed-form TDOA solvers: the paper's 4-anchor Chan form (eq. 2-4) and Chan & Ho (1994).

Notation. Anchor 0 is the reference (the paper's anchor 1). All algebra runs in coordinates
translated so the reference anchor is at the origin, which removes the large |a|^2 terms and
improves conditioning:  a_i' = a_i - a_0,  x' = x - a_0,  R_0 = |x'|,  K_i = |a_i'|^2.
From R_i = R_0 + D_i and R_i^2 = R_0^2 - 2 a_i'.x' + K_i:

    a_i' . x' + D_i R_0 = (K_i - D_i^2) / 2            i = 1..M-1      (paper eq. 2, 3)

which is linear in x' for a known R_0 (paper eq. 3-4) and linear in [x', R_0] jointly
(Chan & Ho stage 1).

References
----------
Y. T. Chan, K. C. Ho, "A simple and efficient estimator for hyperbolic location",
IEEE Trans. Signal Processing 42(8), 1994, pp. 1905-1915 (eqs. 7-14, 17-22 there).

Failure policy (never NaN): rank-deficient anchor layouts (all anchors coplanar or collinear,
which make the tag's position unobservable from the linearised equations) raise
``GeometryError``; everything data-dependent (noise, a tag on an anchor, huge errors) gives a
finite position, falling back to a simpler estimate where the refined one has no real solution.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import GeometryError
from roadtwin.geometry.crlb import gram, inv3
from roadtwin.geometry.tdoa import frame_covariance, frame_predicted

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Anchor matrices whose smallest/largest singular value is below this are rank-deficient
#: (anchors coplanar to within ~1e-6 of their spread): the 3D position is not observable.
ANCHOR_RANK_RTOL = 1e-6

#: The R_0 quadratic a R^2 + b R + c is treated as linear when |a| is below this (|q| ~ 1:
#: the tag is near the degenerate cone where the quadratic loses its leading term).
QUAD_LEADING_ATOL = 1e-9

#: A root R_0 is on the right hyperbola branches when R_0 >= 0 and R_i = R_0 + D_i >= 0; this
#: slack (metres) accepts roots that violate it only by noise-sized amounts.
BRANCH_SLACK_M = 1e-6

#: Floor of the ranges R_i used as Chan-Ho stage-1 weights B = diag(R_i). The equation error is
#: -R_i n_i - n_i^2 / 2: near an anchor the neglected n_i^2 term dominates, so the weight must
#: not grow without bound (a tag on an anchor gave a 1e12 condition number with a 1 mm floor).
#: 10 cm is the scale of UWB ranging noise.
MIN_WEIGHT_RANGE_M = 0.1

#: Floor of |x'|, |y'|, |z'|, |R_0| in the stage-2 matrix B' = diag(x', y', z', R_0). A coordinate
#: near 0 relative to the reference anchor makes its squared-offset equation nearly error-free,
#: so its weight grows like 1/x'^2; the floor keeps the weight finite (stage 2 then reproduces
#: stage 1 on that axis, which is what the linearisation would give anyway).
MIN_STAGE2_OFFSET_M = 1e-3


def _check_frame(anchors: FloatArray, d: FloatArray, min_anchors: int) -> None:
    m = anchors.shape[-2]
    if anchors.shape[-1] != 3:
        raise GeometryError(f"anchors must be (..., M, 3), got {anchors.shape}")
    if m < min_anchors:
        raise GeometryError(f"need at least {min_anchors} anchors for a 3D fix, got {m}")
    if d.shape[-1] != m - 1:
        raise GeometryError(f"{m} anchors need {m - 1} TDOAs, got {d.shape[-1]}")


def _translate(anchors: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Reference-centred anchors: a0 (..., 3), a' (..., M-1, 3), K = |a'|^2 (..., M-1)."""
    a0 = anchors[..., 0, :]
    rel = anchors[..., 1:, :] - anchors[..., :1, :]  # a_i' = a_i - a_0
    return a0, rel, np.einsum("...ik,...ik->...i", rel, rel)  # K_i = |a_i'|^2


def _per_distinct(rel: FloatArray, fn: Callable[[FloatArray], FloatArray]) -> FloatArray:
    """fn of a batch of matrices (..., M-1, 3), computed once per distinct matrix.

    Frames of one site share a few anchor sets (a batch of 30,000 frames of 8 anchors has
    one): the distinct matrices are found by their bytes, fn runs on those, and its result
    (one array of shape (K, ...)) is expanded back. fn must work matrix by matrix.
    """
    if rel.ndim < 3 or rel.shape[0] < 8:
        return fn(rel)
    batch = rel.shape[:-2]
    flat = np.ascontiguousarray(rel.reshape(-1, rel.shape[-2] * rel.shape[-1]))
    if np.array_equal(flat, np.broadcast_to(flat[:1], flat.shape)):
        out = fn(flat[:1].reshape(1, *rel.shape[-2:]))
        return np.broadcast_to(out[0], (*batch, *out.shape[1:]))
    keys = flat.view(np.dtype((np.void, flat.dtype.itemsize * flat.shape[1]))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    if first.size * 4 > flat.shape[0]:
        return fn(rel)
    out = fn(flat[first].reshape(-1, *rel.shape[-2:]))
    return out[inverse.ravel()].reshape(*batch, *out.shape[1:])


def observable(anchors: FloatArray) -> BoolArray:
    """Per frame (..., M, 3) -> (...): the anchors span 3D (not coplanar, not collinear).

    The rank condition of ``_pinv_checked`` frame by frame, so a caller can drop the frames
    whose geometry cannot give a 3D fix instead of failing the whole batch.
    """
    rel = np.asarray(anchors, dtype=float)
    rel = rel[..., 1:, :] - rel[..., :1, :]
    if rel.shape[-2] < 3:
        return np.zeros(rel.shape[:-2], dtype=bool)
    s = _per_distinct(np.where(np.isfinite(rel), rel, 0.0),
                      lambda r: np.linalg.svd(r, compute_uv=False))  # fmt: skip
    finite = np.all(np.isfinite(rel), axis=(-2, -1))
    return finite & (s[..., -1] > ANCHOR_RANK_RTOL * s[..., 0])


def _pinv_checked(rel: FloatArray) -> FloatArray:
    """Pseudo-inverse of the anchor matrix A = [a_i'] (..., M-1, 3) -> (..., 3, M-1).

    Raises GeometryError when A is rank-deficient (coplanar/collinear anchors). For M == 4 this
    is A^-1 of the paper's eq. 3; for M > 4 it is the least-squares (A^T A)^-1 A^T of eq. 4.
    """
    rel = np.asarray(rel, dtype=float)
    n = rel.shape[-2]

    def pinv_and_rank(r: FloatArray) -> FloatArray:
        U, s, Vt = np.linalg.svd(r, full_matrices=False)
        bad = ~np.all(np.isfinite(s), axis=-1) | (s[..., -1] <= ANCHOR_RANK_RTOL * s[..., 0])
        # A^+ = V diag(1/s) U^T, with a last column flagging a rank-deficient matrix
        pinv = np.einsum("...ji,...j,...kj->...ik", Vt, 1.0 / s, U)
        flag = np.broadcast_to(bad[..., None, None], (*bad.shape, 3, 1)).astype(float)
        return np.concatenate([pinv, flag], axis=-1)

    with np.errstate(divide="ignore", invalid="ignore"):
        out = _per_distinct(rel, pinv_and_rank)
    if np.any(out[..., 0, n] != 0.0):
        raise GeometryError(
            "anchors are coplanar or collinear: the 3D position is not observable "
            "(put at least one anchor off the plane of the others)"
        )
    return out[..., :n]


def _default_weight(m: int) -> FloatArray:
    """W = Q^-1 for the default Q = frame_covariance(1, M) (equal TOA noise; scale irrelevant)."""
    return np.linalg.inv(frame_covariance(1.0, m))


def chan4(anchors: FloatArray, d: FloatArray, prior: FloatArray | None = None) -> FloatArray:
    """The paper's Chan form (eq. 2-4) for 4 anchors; least squares of the same for M > 4.

    Solve A x' = g - D R_0 (paper eq. 3, g_i = (K_i - D_i^2)/2) as x' = p + q R_0 with
    p = A^+ g, q = -A^+ D (eq. 4), then substitute in R_0^2 = |x'|^2:

        (q.q - 1) R_0^2 + 2 (p.q) R_0 + p.p = 0.

    Root rule (documented contract):
      * a root is *valid* when it lies on the measured hyperbola branches: R_0 >= 0 and
        R_i = R_0 + D_i >= 0 for every i (within ``BRANCH_SLACK_M``);
      * a valid root beats an invalid one; between two of the same validity, the one nearest
        to ``prior`` (..., 3) wins when a prior is given; otherwise the one nearest to the
        anchors' bounding box (distance 0 inside it), ties (both inside) broken by the distance
        to the anchors' centroid;
      * negative discriminant (noise): the vertex R_0 = -b / 2a is used (least violation of
        the quadratic); |a| ~ 0: the linear root -c / b; finally R_0 is clamped to >= 0.

    anchors (..., M, 3), d (..., M-1) with d_i = R_i - R_0. Returns pos (..., 3), always finite.
    """
    anchors = np.asarray(anchors, dtype=float)
    d = np.asarray(d, dtype=float)
    _check_frame(anchors, d, 4)
    a0, rel, K = _translate(anchors)
    Ap = _pinv_checked(rel)  # A^+ (..., 3, M-1)
    g = 0.5 * (K - d * d)  # (K_i - D_i^2) / 2, the R_0-free part of b (paper eq. 3)
    p = np.einsum("...ij,...j->...i", Ap, g)  # p = A^+ g
    q = -np.einsum("...ij,...j->...i", Ap, d)  # q = -A^+ D  (x' = p + q R_0)
    qa = np.einsum("...i,...i->...", q, q) - 1.0  # a = q.q - 1
    qb = 2.0 * np.einsum("...i,...i->...", p, q)  # b = 2 p.q
    qc = np.einsum("...i,...i->...", p, p)  # c = p.p
    disc = qb * qb - 4.0 * qa * qc  # b^2 - 4ac
    linear = np.abs(qa) < QUAD_LEADING_ATOL
    safe_a = np.where(linear, 1.0, qa)
    sq = np.sqrt(np.maximum(disc, 0.0))
    r1 = (-qb + sq) / (2.0 * safe_a)  # quadratic roots; disc < 0 -> both equal the vertex -b/2a
    r2 = (-qb - sq) / (2.0 * safe_a)
    safe_b = np.where(np.abs(qb) > 0.0, qb, 1.0)
    r_lin = np.where(np.abs(qb) > 0.0, -qc / safe_b, 0.0)  # b R + c = 0
    r1 = np.where(linear, r_lin, r1)
    r2 = np.where(linear, r_lin, r2)

    def candidate(r: FloatArray) -> tuple[FloatArray, FloatArray]:
        r = np.nan_to_num(r, nan=0.0, posinf=0.0, neginf=0.0)
        # branch violation of the raw root: how far R_0 and R_i = R_0 + D_i go negative
        viol = np.maximum(-r, 0.0) + np.maximum(-(r[..., None] + d), 0.0).sum(axis=-1)
        r = np.maximum(r, 0.0)  # R_0 >= 0
        return a0 + p + q * r[..., None], viol  # x = a_0 + p + q R_0

    x1, v1 = candidate(r1)
    x2, v2 = candidate(r2)
    ok1 = v1 <= BRANCH_SLACK_M
    ok2 = v2 <= BRANCH_SLACK_M
    if prior is not None:
        prior = np.asarray(prior, dtype=float)
        k1 = np.linalg.norm(x1 - prior, axis=-1)
        k2 = np.linalg.norm(x2 - prior, axis=-1)
        t1 = t2 = np.zeros_like(k1)
    else:
        lo = anchors.min(axis=-2)
        hi = anchors.max(axis=-2)
        centre = anchors.mean(axis=-2)

        def box_dist(x: FloatArray) -> FloatArray:  # Euclidean distance to the bounding box
            return np.linalg.norm(np.maximum(lo - x, 0.0) + np.maximum(x - hi, 0.0), axis=-1)

        k1, k2 = box_dist(x1), box_dist(x2)
        t1 = np.linalg.norm(x1 - centre, axis=-1)
        t2 = np.linalg.norm(x2 - centre, axis=-1)
    # lexicographic (invalid, key, tie-break): take root 2 only when strictly better
    better2 = (ok2 & ~ok1) | ((ok2 == ok1) & ((k2 < k1) | ((k2 == k1) & (t2 < t1))))
    pos = np.where(better2[..., None], x2, x1)
    return pos


def _solve4(m: FloatArray, rhs: FloatArray) -> FloatArray:
    """Solve stacks of 4x4 systems; a singular member yields NaN there instead of failing all."""
    try:
        return np.linalg.solve(m, rhs[..., None])[..., 0]
    except np.linalg.LinAlgError:
        # rare path: one singular matrix in the batch. Pseudo-inverse, then mark non-finite
        # rows so the caller's fallback applies to them only.
        x = np.einsum("...ij,...j->...i", np.linalg.pinv(m), rhs)
        bad = np.abs(np.linalg.det(m)) <= 0.0
        return np.where(bad[..., None], np.nan, x)


def _stage1(rel: FloatArray, d: FloatArray, W: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Chan & Ho stage 1: WLS for z_a = [x', y', z', R_0] (their eq. 10-14).

    Equation error psi = h - G z ~ -B n with B = diag(R_i) (i >= 1), so Psi = B Q B. First pass
    B = I (Psi = Q), then B from that estimate: W1 = Psi^-1 = B^-1 Q^-1 B^-1.

    rel (..., P, 3), d (..., P), W = Q^-1 (..., P, P). Returns z_a (..., 4) and the information
    matrix F_a = G^T Psi^-1 G (..., 4, 4); cov(z_a) = F_a^-1 in the units of Q.
    """
    rel_b = np.broadcast_to(rel, (*d.shape, 3))
    G = np.concatenate([rel_b, d[..., None]], axis=-1)  # rows [a_i'^T, D_i]
    K = np.einsum("...ik,...ik->...i", rel, rel)
    h = 0.5 * (K - d * d)  # h_i = (K_i - D_i^2) / 2
    Psi_inv = W
    z = np.zeros((*d.shape[:-1], 4))
    F = np.zeros((*d.shape[:-1], 4, 4))
    for _ in range(2):  # pass 1: B = I; pass 2: B = diag(R_i^0) from pass 1 (not per epoch)
        WG = Psi_inv @ G  # Psi^-1 G
        F = gram(G, WG)  # G^T Psi^-1 G
        z = _solve4(F, np.einsum("...pi,...p->...i", WG, h))  # z_a = F^-1 G^T Psi^-1 h
        diff = z[..., None, :3] - rel_b
        Ri = np.sqrt(np.einsum("...ik,...ik->...i", diff, diff))  # R_i^0 = |x_a' - a_i'|
        inv_b = 1.0 / np.maximum(np.nan_to_num(Ri, nan=1.0), MIN_WEIGHT_RANGE_M)
        Psi_inv = W * inv_b[..., :, None] * inv_b[..., None, :]  # (B Q B)^-1 = B^-1 W B^-1
    return z, F


#: Stage-2 design matrix G' (Chan & Ho eq. 17): [x'^2, y'^2, z'^2] -> [x'^2, y'^2, z'^2, R_0^2].
_G2 = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])


def _stage2_inverse_weight(z_a: FloatArray, F_a: FloatArray) -> FloatArray:
    """The correct stage-2 weight W' = Psi'^-1 = (4 B' cov(z_a) B')^-1 = B'^-1 F_a B'^-1 / 4.

    Since cov(z_a) = F_a^-1 the inverse needs no matrix inversion. B' = diag(z_a), floored in
    magnitude by ``MIN_STAGE2_OFFSET_M``.
    """
    b = np.where(z_a < 0.0, -1.0, 1.0) * np.maximum(np.abs(z_a), MIN_STAGE2_OFFSET_M)
    inv_b = 1.0 / b
    return 0.25 * F_a * inv_b[..., :, None] * inv_b[..., None, :]


def _stage2(z_a: FloatArray, W2: FloatArray) -> tuple[FloatArray, BoolArray]:
    """Chan & Ho stage 2 (their eq. 17-22): WLS on squared offsets, with weight W2 (..., 4, 4).

    h' = z_a^2, G' = [I; 1 1 1], z' = (G'^T W' G')^-1 G'^T W' h', x' = sign(z_a[:3]) sqrt(z').
    Returns x' (..., 3) and ok (...): False where z' has a negative entry, the system is
    ill-conditioned (``crlb.SINGULAR_HADAMARD_RATIO``, scale-invariant) or the result is not
    finite (the caller then keeps stage 1).
    """
    h2 = z_a * z_a  # h' = [x'^2, y'^2, z'^2, R_0^2] from stage 1
    WG = W2 @ _G2  # W' G'
    N = gram(_G2, WG)  # G'^T W' G'
    rhs = np.einsum("...pi,...p->...i", WG, h2)  # G'^T W' h'
    Ninv, ok = inv3(N)
    sq = np.einsum("...ij,...j->...i", Ninv, rhs)  # z' = [x'^2, y'^2, z'^2]
    ok &= np.all(sq >= 0.0, axis=-1) & np.all(np.isfinite(sq), axis=-1)
    sign = np.where(z_a[..., :3] < 0.0, -1.0, 1.0)  # Chan & Ho: the sign comes from stage 1
    x = sign * np.sqrt(np.where(ok[..., None], sq, 0.0))
    return x, ok


def chan_ho(
    anchors: FloatArray, d: FloatArray, Q: FloatArray | None = None
) -> tuple[FloatArray, BoolArray]:
    """Chan & Ho (1994) two-stage weighted least squares for M >= 5 anchors.

    Stage 1 (``_stage1``): z_a = [x', R_0] by WLS with Psi = B Q B (first pass B = I).
    Stage 2 (``_stage2``): squared offsets [x'^2, y'^2, z'^2] with weight Psi'^-1,
    Psi' = 4 B' cov(z_a) B', B' = diag(x', y', z', R_0) (weight = the INVERSE of Psi').
    Fallback: stage 2 is kept unless it has a negative square, is ill-conditioned, or has a
    higher weighted TDOA cost than stage 1 or the least-squares 4-anchor form (``chan4``);
    then the lower-cost of those is returned. Never NaN.

    anchors (..., M, 3), d (..., M-1), Q (..., M-1, M-1) TDOA covariance (default: equal TOA
    noise, ``frame_covariance(1, M)``; only its shape matters for the weights).
    Returns pos (..., 3) and used_stage2 (...) bool.
    """
    anchors = np.asarray(anchors, dtype=float)
    d = np.asarray(d, dtype=float)
    _check_frame(anchors, d, 5)
    m = anchors.shape[-2]
    W = _default_weight(m) if Q is None else np.linalg.inv(np.asarray(Q, dtype=float))
    a0, rel, _ = _translate(anchors)
    _pinv_checked(rel)  # the same rank condition as the 4-anchor form: coplanar -> GeometryError
    batch = np.broadcast_shapes(rel.shape[:-2], d.shape[:-1], W.shape[:-2])
    d = np.broadcast_to(d, (*batch, m - 1))
    z_a, F_a = _stage1(rel, d, W)
    x2, ok2 = _stage2(np.nan_to_num(z_a), _stage2_inverse_weight(np.nan_to_num(z_a), F_a))
    # Candidates: stage 2, stage 1, and the 4-anchor form in least squares (exact R_0 constraint,
    # immune to the stage-1 rank loss where D is a combination of the anchor columns, e.g. a
    # tag on a symmetry axis of a box of anchors). Keep the one with the lowest weighted TDOA
    # cost J = r^T W r: near the truth stage 2 wins (it is the efficient one), and a broken
    # candidate can never be chosen over a consistent one.
    cands = np.stack(
        [a0 + x2, a0 + np.nan_to_num(z_a[..., :3]), chan4(anchors, d)], axis=-2
    )  # (..., 3 candidates, 3)
    h = frame_predicted(cands, anchors[..., None, :, :])
    r = d[..., None, :] - h  # residual per candidate (..., 3, M-1)
    J = np.einsum("...cp,...cp->...c", r, np.einsum("...pq,...cq->...cp", W, r))  # r^T W r
    valid = np.stack([ok2, np.all(np.isfinite(z_a), axis=-1), np.ones_like(ok2)], axis=-1)
    J = np.where(valid & np.isfinite(J), J, np.inf)
    best = np.argmin(J, axis=-1)
    pos = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    return pos, best == 0


def chan(
    anchors: FloatArray,
    d: FloatArray,
    Q: FloatArray | None = None,
    prior: FloatArray | None = None,
) -> FloatArray:
    """Closed-form fix: M == 4 -> ``chan4`` (uses ``prior``), M >= 5 -> ``chan_ho`` (uses ``Q``).

    M < 4 raises GeometryError (a 3D TDOA fix needs 3 independent differences).
    """
    anchors = np.asarray(anchors, dtype=float)
    m = anchors.shape[-2]
    if m < 4:
        raise GeometryError(f"need at least 4 anchors for a 3D fix, got {m}")
    if m == 4:
        return chan4(anchors, d, prior)
    return chan_ho(anchors, d, Q)[0]
