"""Machine pose from tag fixes: the paper's small-angle model (eq. 22-23) and a rigid-body fit.

Conventions (DESIGN.md): body frame origin = machine centre, x forward, y left, z up.
World-from-body rotation

    R = Rz(heading) * Ry(-pitch) * Rx(roll),      world = R @ body + t

heading counter-clockwise from +x seen from above, pitch positive nose up, roll positive about +x.
Written out (h, p, r = heading, pitch, roll; c = cos, s = sin):

    R = [[ch*cp, -ch*sp*sr - sh*cr, -ch*sp*cr + sh*sr],
         [sh*cp, -sh*sp*sr + ch*cr, -sh*sp*cr - ch*sr],
         [sp,     cp*sr,              cp*cr            ]]

Everything is pure numpy and batched: leading axes are epochs; K is the number of tags.
A missing tag fix is a row of NaN in the world array.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roadtwin.errors import GeometryError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Below this value of cos(pitch) the heading and roll axes coincide (gimbal lock): roll is set
#: to 0 and the whole rotation about z goes to heading. 1e-9 keeps the angle error < 1e-6 deg.
GIMBAL_COS_EPS = 1e-9

#: Tags whose centred body coordinates have a second principal variance below this fraction of
#: the first are treated as collinear: the rotation about their line is then undetermined.
COLLINEAR_RATIO = 1e-8

#: Minimum number of present, non-collinear tags a rigid fit needs (3 points fix 6 DOF).
MIN_TAGS = 3

#: Tolerance (metres) for the layout check of pose_small_angle: E->F must lie along body +x and
#: E->G along body -y. 1 mm is far below the tag placement accuracy of a real machine.
LAYOUT_TOL_M = 1e-3


@dataclass(frozen=True, eq=False)
class RigidFit:
    """A pose estimate with its per-tag consistency.

    R: (..., 3, 3) world-from-body rotation; t: (..., 3) machine centre in the world frame.
    heading_deg, pitch_deg, roll_deg, rms_m: (...). residual_m: (..., K) |R b_k + t - w_k|, NaN for a
    missing tag. used: (..., K) the tags the estimate was computed from. valid: (...) False where
    the estimate could not be formed (too few / collinear tags); its R, t, angles and rms are NaN.
    """

    R: FloatArray
    t: FloatArray
    heading_deg: FloatArray
    pitch_deg: FloatArray
    roll_deg: FloatArray
    residual_m: FloatArray
    rms_m: FloatArray
    used: BoolArray
    valid: BoolArray


def _rx(a: FloatArray) -> FloatArray:
    """Rotation about +x by a (radians), (..., 3, 3)."""
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], axis=-1).reshape(*a.shape, 3, 3)


def _ry(a: FloatArray) -> FloatArray:
    """Rotation about +y by a (radians), (..., 3, 3)."""
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], axis=-1).reshape(*a.shape, 3, 3)


def _rz(a: FloatArray) -> FloatArray:
    """Rotation about +z by a (radians), (..., 3, 3)."""
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], axis=-1).reshape(*a.shape, 3, 3)


def rotation_from_euler(
    heading_deg: ArrayLike, pitch_deg: ArrayLike, roll_deg: ArrayLike
) -> FloatArray:
    """World-from-body rotation R = Rz(heading) Ry(-pitch) Rx(roll); inputs broadcast, (..., 3, 3)."""
    h, p, r = np.broadcast_arrays(
        *(np.radians(np.asarray(a, dtype=float)) for a in (heading_deg, pitch_deg, roll_deg))
    )
    # Ry(-pitch): a positive pitch turns body +x upwards (nose up).
    return _rz(h) @ _ry(-p) @ _rx(r)


def euler_from_rotation(R: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(heading_deg, pitch_deg, roll_deg) of R = Rz(h) Ry(-p) Rx(r), each (...).

    From the written-out R: R20 = sin p, (R00, R10) = cos p (cos h, sin h), (R21, R22) = cos p (sin r,
    cos r). Only atan2 is used (no asin of a rounded value), so no NaN. Near gimbal lock
    (cos p < GIMBAL_COS_EPS) heading and roll are not separable: roll := 0 and heading comes from
    (R01, R11) = (-sin h, cos h), which holds for pitch = +90 and -90 deg alike.
    """
    R = np.asarray(R, dtype=float)
    if R.shape[-2:] != (3, 3):
        raise GeometryError(f"rotation must be (..., 3, 3), got {R.shape}")
    cp = np.hypot(R[..., 0, 0], R[..., 1, 0])  # |cos p|, cos p >= 0 by the pitch range [-90, 90]
    pitch = np.arctan2(R[..., 2, 0], cp)  # p = atan2(sin p, cos p)
    locked = cp < GIMBAL_COS_EPS
    heading = np.where(
        locked,
        np.arctan2(-R[..., 0, 1], R[..., 1, 1]),  # gimbal: h = atan2(-R01, R11) with r = 0
        np.arctan2(R[..., 1, 0], R[..., 0, 0]),  # h = atan2(sin h cos p, cos h cos p)
    )
    roll = np.where(locked, 0.0, np.arctan2(R[..., 2, 1], R[..., 2, 2]))  # r = atan2(R21, R22)
    return np.degrees(heading), np.degrees(pitch), np.degrees(roll)


def _as_body(body: ArrayLike | Mapping[str, ArrayLike]) -> FloatArray:
    if isinstance(body, Mapping):
        body = np.array([np.asarray(v, dtype=float) for v in body.values()])
    b = np.asarray(body, dtype=float)
    if b.ndim != 2 or b.shape[-1] != 3:
        raise GeometryError(f"body layout must be (K, 3), got {b.shape}")
    if not np.all(np.isfinite(b)):
        raise GeometryError("body layout contains NaN or inf")
    return b


def rigid_fit(
    world: ArrayLike,
    body: ArrayLike | Mapping[str, ArrayLike],
    weights: ArrayLike | None = None,
) -> RigidFit:
    """Weighted least-squares rigid transform world ~ R @ body + t (Kabsch / Umeyama without scale).

    Minimises sum_k w_k |R b_k + t - w_k|^2 over rotations R (det R = +1) and translations t:
        c_b = sum w b / sum w,  c_w = sum w x / sum w                        (weighted centroids)
        H   = sum_k w_k (b_k - c_b)(x_k - c_w)^T = U S V^T                   (cross-covariance, SVD)
        R   = V diag(1, 1, sign det(V U^T)) U^T                             (no reflection)
        t   = c_w - R c_b

    world: (..., K, 3) tag fixes, NaN rows = missing; body: (K, 3) or {tag: (3,)} in the same tag
    order; weights: (K,) or (..., K), >= 0 (e.g. 1 / fix variance), default all 1.
    A tag takes part when its fix is finite and its weight > 0; an epoch needs >= 3 such tags,
    not collinear in the body, else it is returned with valid=False and NaN pose (no exception).
    rms_m is the unweighted RMS of the residuals of the used tags.
    """
    b = _as_body(body)
    x = np.asarray(world, dtype=float)
    K = b.shape[0]
    if x.ndim < 2 or x.shape[-2:] != (K, 3):
        raise GeometryError(f"world must be (..., {K}, 3) for {K} body tags, got {x.shape}")
    w = np.ones(x.shape[:-1]) if weights is None else np.asarray(weights, dtype=float)
    if np.any(w < 0) or not np.all(np.isfinite(w)):
        raise GeometryError("weights must be finite and >= 0")
    w = np.broadcast_to(w, x.shape[:-1])

    present = np.all(np.isfinite(x), axis=-1)  # (..., K)
    used = present & (w > 0)
    w_used = np.where(used, w, 0.0)
    x0 = np.where(used[..., None], x, 0.0)  # zero the missing rows so nothing propagates NaN
    n_used = used.sum(axis=-1)
    w_sum = w_used.sum(axis=-1)
    w_safe = np.where(w_sum > 0, w_sum, 1.0)

    cb = np.einsum("...k,ki->...i", w_used, b) / w_safe[..., None]  # c_b = sum w b / sum w
    cw = np.einsum("...k,...ki->...i", w_used, x0) / w_safe[..., None]  # c_w = sum w x / sum w
    bc = b - cb[..., None, :]  # b_k - c_b, (..., K, 3)
    xc = np.where(used[..., None], x0 - cw[..., None, :], 0.0)  # x_k - c_w
    H = np.einsum("...k,...ki,...kj->...ij", w_used, bc, xc)  # H = sum w (b - c_b)(x - c_w)^T

    # Collinearity: second principal variance of the used body points vs the first.
    C = np.einsum("...k,...ki,...kj->...ij", w_used, bc, bc) / w_safe[..., None, None]
    lam = np.linalg.eigvalsh(C)  # ascending
    spread_ok = lam[..., 1] > COLLINEAR_RATIO * np.maximum(lam[..., 2], np.finfo(float).tiny)
    valid = (n_used >= MIN_TAGS) & spread_ok

    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    Ut = np.swapaxes(U, -1, -2)
    d = np.sign(np.linalg.det(V @ Ut))  # -1 would be a reflection
    d = np.where(d == 0, 1.0, d)
    D = np.zeros((*d.shape, 3, 3))
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    R = V @ D @ Ut  # R = V diag(1, 1, d) U^T
    t = cw - np.einsum("...ij,...j->...i", R, cb)  # t = c_w - R c_b

    R = np.where(valid[..., None, None], R, np.nan)
    t = np.where(valid[..., None], t, np.nan)
    return _finish(R, t, x, b, used, valid)


def _finish(
    R: FloatArray, t: FloatArray, x: FloatArray, b: FloatArray, used: BoolArray, valid: BoolArray
) -> RigidFit:
    """Residuals, RMS and Euler angles of a pose (R, t) against the fixes x of body points b."""
    pred = np.einsum("...ij,kj->...ki", R, b) + t[..., None, :]  # R b_k + t
    residual = np.linalg.norm(pred - x, axis=-1)  # |R b_k + t - x_k|, NaN for missing fixes
    n_used = used.sum(axis=-1)
    sq = np.where(used, residual, 0.0) ** 2
    rms = np.sqrt(sq.sum(axis=-1) / np.maximum(n_used, 1))  # RMS over the used tags
    rms = np.where(valid, rms, np.nan)
    safe_R = np.where(valid[..., None, None], R, np.eye(3))
    h, p, r = euler_from_rotation(safe_R)
    nan = np.full(valid.shape, np.nan)
    return RigidFit(
        R=R,
        t=t,
        heading_deg=np.where(valid, h, nan),
        pitch_deg=np.where(valid, p, nan),
        roll_deg=np.where(valid, r, nan),
        residual_m=residual,
        rms_m=rms,
        used=used,
        valid=valid,
    )


#: Variance floor added to each tag covariance before it is inverted (m^2): a fix that reports
#: a zero or singular covariance must not claim infinite information.
COV_FLOOR_M2 = 1e-8
#: Step of the numerical Euler-angle Jacobian (rad); 1e-6 rad keeps the central difference
#: error (~step^2) far below any angle uncertainty the tags can give.
EULER_STEP_RAD = 1e-6


def _skew(v: FloatArray) -> FloatArray:
    """[v]x, the cross-product matrix of v (..., 3) -> (..., 3, 3): [v]x u = v x u."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([z, -w, y, w, z, -x, -y, x, z], axis=-1).reshape(*v.shape[:-1], 3, 3)


def _small_rotation(v: FloatArray) -> FloatArray:
    """exp([v]x) for small v (..., 3) by Rodrigues' formula."""
    theta = np.linalg.norm(v, axis=-1)[..., None, None]
    K = _skew(v)
    safe = np.where(theta > 0, theta, 1.0)
    return np.eye(3) + np.sin(safe) / safe * K + (1 - np.cos(safe)) / safe**2 * (K @ K)


def pose_covariance(
    fit: RigidFit, body: ArrayLike | Mapping[str, ArrayLike], cov_world_m2: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """1-sigma of the machine centre (x, y, z in m) and of (heading, pitch, roll in deg) of a
    rigid fit, from the tags' fix covariances, to first order.

    Model: x_k = R b_k + t + e_k, Cov(e_k) = C_k. Perturbing the pose by dt and a small rotation
    d (R -> exp([d]x) R, about the machine centre) moves tag k by J_k [dt; d] with
        J_k = [ I3 , -[R b_k]x ]                                            (3 x 6)
    The Gauss-Newton information of the used tags and the covariance of (t, d) are
        F = sum_k J_k^T C_k^-1 J_k,     Cov(t, d) = F^-1                     (6 x 6)
    (the weighted least-squares / Cramer-Rao covariance; equal to the spread of the Kabsch fit
    when every C_k is the same multiple of I3, the fit's own weighting). The Euler angles follow
    through their Jacobian G = d(h, p, r)/d d, taken numerically (central differences, wrapped):
        Cov(h, p, r) = G Cov(d) G^T.
    cov_world_m2: (..., K, 3, 3). Returns (sigma_xyz_m, sigma_hpr_deg), each (..., 3); NaN
    where the fit is invalid or the information is singular (e.g. 3 tags whose covariances
    leave a rotation unobserved). No exception.
    """
    b = _as_body(body)
    C = np.asarray(cov_world_m2, dtype=float)
    if C.shape[-3:] != (b.shape[0], 3, 3):
        raise GeometryError(f"tag covariances must be (..., {b.shape[0]}, 3, 3), got {C.shape}")
    valid = fit.valid
    R = np.where(valid[..., None, None], fit.R, np.eye(3))
    used = fit.used & np.all(np.isfinite(C), axis=(-2, -1))
    C = np.where(used[..., None, None], C, np.eye(3))
    W = np.linalg.inv(C + COV_FLOOR_M2 * np.eye(3))  # C_k^-1
    W = np.where(used[..., None, None], W, 0.0)  # unused tags give no information
    r = np.einsum("...ij,kj->...ki", R, b)  # R b_k, (..., K, 3)
    J = np.concatenate([np.broadcast_to(np.eye(3), (*r.shape[:-1], 3, 3)), -_skew(r)], axis=-1)
    F = np.einsum("...kai,...kab,...kbj->...ij", J, W, J)  # sum_k J^T W J, (..., 6, 6)
    # a singular F (rank < 6) has no inverse: its rows become NaN instead of raising
    ok = valid & (np.linalg.matrix_rank(F, tol=1e-12 * np.max(np.abs(F), initial=1.0)) == 6)
    cov = np.linalg.inv(np.where(ok[..., None, None], F, np.eye(6)))
    sigma_t = np.sqrt(np.clip(np.diagonal(cov[..., :3, :3], axis1=-2, axis2=-1), 0, None))
    cov_d = cov[..., 3:, 3:]
    h0 = np.stack(euler_from_rotation(R), axis=-1)  # (..., 3) deg
    G = np.empty((*h0.shape, 3))
    for i in range(3):
        step = np.zeros(3)
        step[i] = EULER_STEP_RAD
        hp = np.stack(euler_from_rotation(_small_rotation(step) @ R), axis=-1)
        hm = np.stack(euler_from_rotation(_small_rotation(-step) @ R), axis=-1)
        dh = (hp - hm + 180.0) % 360.0 - 180.0  # wrapped difference, deg
        G[..., i] = dh / (2 * EULER_STEP_RAD)
    cov_a = G @ cov_d @ np.swapaxes(G, -1, -2)
    sigma_a = np.sqrt(np.clip(np.diagonal(cov_a, axis1=-2, axis2=-1), 0, None))
    nan3 = np.full((*valid.shape, 3), np.nan)
    return np.where(ok[..., None], sigma_t, nan3), np.where(ok[..., None], sigma_a, nan3)


def flag_bad_tags(fit: RigidFit, threshold_m: float) -> BoolArray:
    """(..., K) True for a tag whose fix disagrees with the fitted pose by more than threshold_m,
    or that has no usable residual (missing fix, or the epoch could not be fitted).

    With exactly 3 tags a single bad fix bends the fit and shows on all three residuals: the epoch is
    recognisably bad but the culprit is not identifiable; and only changes of the inter-tag
    distances are visible at all: an error normal to the tag plane is absorbed as a tilt, to
    second order (30 cm normal to the plane of the paper's triangle gives ~1 cm rms).
    With 4+ tags the bad one stands out.
    """
    res = fit.residual_m
    return ~np.isfinite(res) | (res > threshold_m)


def pose_small_angle(
    E: ArrayLike, F: ArrayLike, G: ArrayLike, body: ArrayLike | Mapping[str, ArrayLike]
) -> RigidFit:
    """The paper's pose model, eq. 22-23, from the fixes of tags E, F, G ((..., 3) each).

    body: (3, 3) rows E, F, G (or {E:, F:, G:} in that order) in the body frame. The model needs
    E->F along body +x and E->G along body -y (the paper's fig. 5); anything else raises
    GeometryError.

    Position, eq. 22 (the offset l is NOT rotated: exact only at zero attitude):
        (x_J, y_J, z_J) = (x_F, y_F, z_F) + (l_xj, l_yj, l_zj),   l = 0 - b_F (centre minus F, body)
    Angles, eq. 23 (alpha = heading, beta = pitch, gamma = roll):
        alpha = atan2(Y_F - Y_E, X_F - X_E)
        beta  = atan2(Z_F - Z_E, hypot(X_F - X_E, Y_F - Y_E))
        gamma = atan2(Z_E - Z_G, hypot(X_E - X_G, Y_E - Y_G))
    The paper divides by X_F - X_E and Y_E - Y_G; we divide by the horizontal length of the same
    baseline instead, which equals the paper's denominator when the machine heads along +x (the
    paper's experiment) and stays well defined at any heading. Beta is then the exact pitch; gamma
    is asin(cos(pitch) sin(roll)), the small-angle part of the model.
    The returned R is built from (alpha, beta, gamma); residuals compare R b + t with the fixes,
    so an inconsistent small-angle pose shows as a large residual.
    """
    b = _as_body(body)
    if b.shape[0] != 3:
        raise GeometryError(f"pose_small_angle needs exactly the 3 tags E, F, G, got {b.shape[0]}")
    ef = b[1] - b[0]
    eg = b[2] - b[0]
    if ef[0] <= 0 or np.hypot(ef[1], ef[2]) > LAYOUT_TOL_M:
        raise GeometryError("pose_small_angle needs E->F along body +x")
    if eg[1] >= 0 or np.hypot(eg[0], eg[2]) > LAYOUT_TOL_M:
        raise GeometryError("pose_small_angle needs E->G along body -y")
    e, f, g = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (E, F, G)))
    if e.shape[-1] != 3:
        raise GeometryError(f"tag fixes must be (..., 3), got {e.shape}")

    centre = f + (-b[1])  # eq. 22: x_J = x_F + l_xj, l = centre - F in the body frame
    d_ef = f - e
    d_ge = e - g
    alpha = np.arctan2(d_ef[..., 1], d_ef[..., 0])  # eq. 23: alpha = atan((Y_F-Y_E)/(X_F-X_E))
    beta = np.arctan2(d_ef[..., 2], np.hypot(d_ef[..., 0], d_ef[..., 1]))  # eq. 23, beta
    gamma = np.arctan2(d_ge[..., 2], np.hypot(d_ge[..., 0], d_ge[..., 1]))  # eq. 23, gamma

    x = np.stack([e, f, g], axis=-2)
    used = np.all(np.isfinite(x), axis=-1)
    valid = np.all(used, axis=-1)
    R = rotation_from_euler(np.degrees(alpha), np.degrees(beta), np.degrees(gamma))
    R = np.where(valid[..., None, None], R, np.nan)
    t = np.where(valid[..., None], centre, np.nan)
    return _finish(R, t, x, b, used, valid)
