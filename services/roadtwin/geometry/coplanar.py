"""TDOA fixes from anchors in one plane, or nearly (all on the roof, or on one rib).

With coplanar anchors a_i the ranges r_i = |p - a_i| depend on the tag's position q in the
plane and on its distance |h| from it, not on the sign of h: every TDOA frame has two solutions,
mirror images through the plane, and a 3-D solver (Chan's stage 1 has a rank-2 anchor matrix)
refuses them as degenerate. The roadway decides: the tag is inside it, so only one side of the
plane is possible (under the roof, in front of the rib).

The solve, per frame (vectorised over frames):

1. Plane of the frame's anchors: centroid c and the right singular vectors of the centred
   anchors, e1, e2 in the plane and n (the smallest singular value) its normal. In plane
   coordinates a_i' = ((a_i - c) . e1, (a_i - c) . e2), q = ((p - c) . e1, (p - c) . e2).
2. Chan's stage 1 in the plane (Chan & Ho 1994, eq. 5-6, with a rank-2 anchor matrix): with
   r_i = r_0 + d_i and K_i = |a_i'|^2, subtracting r_0^2 = |q - a_0'|^2 + h^2 from
   r_i^2 = |q - a_i'|^2 + h^2 removes h and leaves, linear in x = (q, r_0),

       -2 (a_i' - a_0') . q - 2 d_i r_0 = d_i^2 - K_i + K_0,      i = 1 .. M-1      (C1)

   solved by weighted least squares with W = Q^-1 (needs M >= 4 and the a_i' not collinear).
3. The distance from the plane: h^2 = r_0^2 - |q - a_0'|^2 (clipped at h_min^2: a tag at the
   plane, or noise), and the two seeds c + q1 e1 + q2 e2 +/- h n.
4. Each seed refined by Taylor in 3-D (geometry.taylor, the paper's eq. 5-7): this removes the
   bias of (C1) where the anchors are only nearly coplanar, and gives the honest covariance
   (H^T Q^-1 H)^-1, weak along n when the tag is near the plane (dr_i/dh = h / r_i).
5. The roadway's side of the plane is the side that holds its centre (the axis at half
   height; none when the plane passes within PLANE_SIDE_MIN_M of it). A candidate that ended on the other side (a tag close to the plane: the data's
   best fit is on it, and the refinement may step across) is reflected back through the
   plane (its mirror image fits the data as well, exactly so for coplanar anchors). Of the
   two, the one less far outside the roadway is returned, then the smaller residual; when
   neither is inside, the locator's gate refuses it. So the mirror image (above the roof,
   behind the rib) is never returned. Without a roadway the smaller residual chooses (a coin
   toss for exactly coplanar anchors: the caller must not use that).

Pure numpy, no I/O.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from roadtwin.geometry.chan import ANCHOR_RANK_RTOL
from roadtwin.geometry.crlb import weight_matrix
from roadtwin.geometry.roadway import Roadway, point_at, station
from roadtwin.geometry.taylor import TaylorResult, taylor

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Frames whose anchors' thickness (smallest over largest singular value of the centred
#: anchors) is below this are solved as coplanar where a roadway is known: Chan's 3-D stage 1
#: amplifies the noise normal to the plane by about the inverse of this ratio, and may land
#: on the mirror side. Thicker frames are better left to C-T: at 0.1 the walls-and-roof
#: roadway (8 anchors at 1.8 - 3.4 m, 10 % NLOS, seed 1) lost 15.1 cm RMSE against 12.5 cm at
#: 0.03 (and at 1e-9); the roof-only roadway (thickness 0) is the same at every value.
NEAR_COPLANAR_RTOL = 0.03
#: Smallest distance from the plane a seed starts at (m): Taylor's normal derivative h / r is 0
#: on the plane, and the h of (C1) is noisy (h^2 = r_0^2 - |q - a_0'|^2 can come out < 0 for a
#: tag a metre off the plane), so both seeds start at least this far off it; Gauss-Newton then
#: moves them to the data's distance on either side.
MIN_SEED_OFFSET_M = 0.5
#: The roadway's centre must lie this far (m) from the anchors' plane for the plane to have an
#: inside (roof, rib); a plane through the middle of the section (anchors at mid-height on
#: both ribs) leaves both sides possible, and the roadway's extent alone decides.
PLANE_SIDE_MIN_M = 0.5
#: Two candidates whose distances outside the roadway differ by less than this (m) are
#: equally inside; the residual decides.
OUTSIDE_TIE_M = 1e-6


def plane_of(anchors: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Best-fit plane of each frame's anchors (..., M, 3): centroid (..., 3), basis (..., 3, 3)
    (rows e1, e2, n; n the normal) and the singular values (..., 3) of the centred anchors."""
    a = np.asarray(anchors, dtype=float)
    c = a.mean(axis=-2)
    _, s, vt = np.linalg.svd(a - c[..., None, :], full_matrices=False)
    return c, vt, s


def thickness(anchors: FloatArray) -> FloatArray:
    """Per frame: smallest over largest singular value of the centred anchors (0 = coplanar)."""
    _, _, s = plane_of(anchors)
    return s[..., -1] / np.where(s[..., 0] > 0, s[..., 0], np.inf)


def collinear(anchors: FloatArray) -> BoolArray:
    """Per frame: the anchors lie on one line (or one point): no fix, even in the plane."""
    _, _, s = plane_of(anchors)
    return ~(s[..., 1] > ANCHOR_RANK_RTOL * s[..., 0])


def coplanar_seeds(anchors: FloatArray, d: FloatArray, Q: FloatArray,
                   min_offset_m: float = MIN_SEED_OFFSET_M) -> FloatArray:
    """The two mirror seeds (..., 2, 3) of each frame (module docstring, steps 1-3): index 0 on
    the +n side of the plane, 1 on the -n side. anchors (..., M, 3), reference anchor 0;
    d (..., M-1) = r_i - r_0; Q (..., M-1, M-1) their covariance."""
    a = np.asarray(anchors, dtype=float)
    d = np.asarray(d, dtype=float)
    c, basis, _ = plane_of(a)
    rel = a - c[..., None, :]
    ap = np.einsum("...mj,...kj->...mk", rel, basis[..., :2, :])  # (..., M, 2) plane coords
    K = np.sum(ap**2, axis=-1)  # (..., M)
    A = np.concatenate([-2 * (ap[..., 1:, :] - ap[..., :1, :]), -2 * d[..., None]], axis=-1)
    b = d**2 - K[..., 1:] + K[..., :1]
    W = weight_matrix(np.broadcast_to(Q, (*d.shape, d.shape[-1])))
    AtW = np.swapaxes(A, -1, -2) @ W
    x = np.linalg.solve(AtW @ A, (AtW @ b[..., None]))[..., 0]  # (..., 3): q1, q2, r0
    q = x[..., :2]
    h2 = x[..., 2] ** 2 - np.sum((q - ap[..., 0, :]) ** 2, axis=-1)
    h = np.sqrt(np.maximum(h2, min_offset_m**2))
    inplane = c + np.einsum("...k,...kj->...j", q, basis[..., :2, :])
    n = basis[..., 2, :]
    return np.stack([inplane + h[..., None] * n, inplane - h[..., None] * n], axis=-2)


def roadway_excess(roadway: Roadway, points_m: FloatArray) -> FloatArray:
    """How far (m) each of (..., 3) points lies outside the roadway (0 inside): the largest of
    the excess across the walls, below the floor, above the roof and beyond the ends."""
    p = np.asarray(points_m, dtype=float)
    flat = p.reshape(-1, 3)
    out = np.full(len(flat), np.inf)
    ok = np.all(np.isfinite(flat), axis=-1)
    if ok.any():
        s = station(roadway, flat[ok])
        excess = np.stack([np.abs(s.transverse_m) - roadway.width_m / 2, -s.vertical_m,
                           s.vertical_m - roadway.height_m, -s.chainage_m,
                           s.chainage_m - roadway.length_m])  # fmt: skip
        out[ok] = np.maximum(excess.max(axis=0), 0.0)
    return out.reshape(p.shape[:-1])


def coplanar_solve(anchors: FloatArray, d: FloatArray, Q: FloatArray,
                   roadway: Roadway | None) -> tuple[TaylorResult, FloatArray]:
    """Fixes of frames (E, M, 3) / (E, M-1) from (nearly) coplanar anchors (module docstring):
    the Taylor result of the chosen candidate per frame, and how far outside the roadway it
    lies (E,) (0 inside; NaN without a roadway, when the residual alone chooses: then the
    mirror is as likely as the truth, and the caller should not trust it)."""
    a = np.asarray(anchors, dtype=float)
    d = np.asarray(d, dtype=float)
    E = a.shape[0]
    seeds = coplanar_seeds(a, d, Q)  # (E, 2, 3)
    a2 = np.repeat(a[:, None], 2, axis=1)
    d2 = np.repeat(d[:, None], 2, axis=1)
    Q = np.asarray(Q, dtype=float)
    Q2 = Q[:, None] if Q.ndim == 3 else Q
    res = taylor(a2, d2, seeds, Q2)
    rms = np.where(np.isfinite(res.rms_residual_m), res.rms_residual_m, np.inf)
    rows = np.arange(E)
    pos = res.pos.copy()
    if roadway is not None:
        c, basis, _ = plane_of(a)
        n = basis[:, 2, :]
        mid = np.where(np.isfinite(pos), pos, c[:, None]).mean(axis=1)
        centre = point_at(roadway, station(roadway, mid).chainage_m, 0.0, roadway.height_m / 2)
        cs = np.einsum("ej,ej->e", centre - c, n)
        # the roadway's side of the plane; none where the plane runs through its middle
        want = np.where(np.abs(cs) > PLANE_SIDE_MIN_M, np.sign(cs), 0.0)
        side = np.sign(np.einsum("ekj,ej->ek", pos - c[:, None], n))  # where each candidate is
        # a candidate that crossed the plane in the refinement (a tag close to it: the data's
        # best fit is on the plane) is put back on its side: its mirror image fits as well
        cross = (want[:, None] != 0) & (side == -want[:, None])
        h = np.einsum("ekj,ej->ek", pos - c[:, None], n)
        pos = np.where(cross[..., None], pos - 2 * h[..., None] * n[:, None], pos)
        out = roadway_excess(roadway, pos)  # (E, 2)
        tie = np.abs(out[:, 1] - out[:, 0]) <= OUTSIDE_TIE_M
        second = np.where(tie, rms[:, 1] < rms[:, 0], out[:, 1] < out[:, 0])
    else:
        out = np.zeros((E, 2))
        second = rms[:, 1] < rms[:, 0]
    k = second.astype(int)
    pick = TaylorResult(pos[rows, k], res.cov[rows, k], res.n_iter[rows, k],
                        res.converged[rows, k], res.rms_residual_m[rows, k])
    excess = out[rows, k] if roadway is not None else np.full(E, np.nan)
    return pick, excess
