"""Snapshot fixes of TDOA frames: the solver the offline `locate` and the live locator share.

One call solves every frame of one size M >= 4 with Chan, Taylor or Chan-Taylor (paper sec. 2.2),
vectorised, and says frame by frame why a frame gave no fix (SNAPSHOT_REASONS).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from roadtwin.config import SOLVERS, LocatorConfig
from roadtwin.geometry.chan import chan, observable
from roadtwin.geometry.coplanar import NEAR_COPLANAR_RTOL, collinear, coplanar_solve, thickness
from roadtwin.geometry.crlb import crlb_covariance
from roadtwin.geometry.roadway import Roadway, inside
from roadtwin.geometry.taylor import chan_taylor, taylor
from roadtwin.geometry.tdoa import frame_covariance

FloatArray = NDArray[np.float64]

__all__ = ["DEFAULT_MAX_GDOP", "SNAPSHOT_REASONS", "SOLVERS", "RoadwayGate", "SiteBand",
           "site_band", "solve_snapshots"]

#: Why a frame of >= 4 anchors gave no snapshot fix (`solve_snapshots`), by code.
SNAPSHOT_REASONS = ("ok", "degenerate_geometry", "ill_conditioned", "no_solution", "outside_site")
SNAP_OK, SNAP_DEGENERATE, SNAP_ILL_CONDITIONED, SNAP_NO_SOLUTION, SNAP_OUTSIDE_SITE = range(5)


@dataclass(frozen=True)
class SiteBand:
    """Where a tag can be: within ``margin`` of the span of the anchors across the planned axis
    (horizontally) and in height; along the axis unbounded (:func:`site_band`)."""

    origin: FloatArray  # (3,) a point of the axis
    across: FloatArray  # (3,) horizontal unit vector normal to the axis
    across_lo: float
    across_hi: float
    z_lo: float
    z_hi: float

    def inside(self, pos: FloatArray) -> NDArray[np.bool_]:
        """(E,) True where pos (E, 3) lies in the band (NaN rows: False)."""
        c = (pos - self.origin) @ self.across  # the lateral coordinate
        z = pos[:, 2]
        return (c >= self.across_lo) & (c <= self.across_hi) & (z >= self.z_lo) & (z <= self.z_hi)


@dataclass(frozen=True)
class RoadwayGate:
    """Where a tag can be on a site with a roadway: inside it, grown by ``margin`` on every
    side (geometry.roadway.inside). Its roadway also tells the snapshot solver on which side
    of a plane of anchors the tags are (geometry.coplanar)."""

    roadway: Roadway
    margin: float

    def inside(self, pos: FloatArray) -> NDArray[np.bool_]:
        """(E,) True where pos (E, 3) lies inside the grown roadway (NaN rows: False)."""
        ok = np.all(np.isfinite(pos), axis=-1)
        out = np.zeros(len(pos), dtype=bool)
        if ok.any():
            out[ok] = inside(self.roadway, pos[ok], self.margin)
        return out


def site_band(
    anchors_m: FloatArray, axis_start_m: tuple[float, ...] = (), axis_end_m: tuple[float, ...] = (),
    margin_m: float = LocatorConfig.site_margin_m, roadway: Roadway | None = None,
) -> SiteBand | RoadwayGate | None:  # fmt: skip
    """The gate of a site: inside its roadway grown by margin_m when it has one
    (:class:`RoadwayGate`), else the band of its anchors widened by margin_m, its floor at the
    lowest of the anchors and the ground (z = 0); None for margin 0 (no gate). The band's axis
    is [site] axis_start_m -> axis_end_m, or the site frame's x axis when not given."""
    if margin_m <= 0:
        return None
    if roadway is not None:
        return RoadwayGate(roadway, float(margin_m))
    a = np.asarray(anchors_m, dtype=float)
    if axis_start_m and axis_end_m:
        origin = np.asarray(axis_start_m, dtype=float)[:3]
        u = np.asarray(axis_end_m, dtype=float)[:3] - origin
    else:
        origin, u = np.zeros(3), np.array([1.0, 0.0, 0.0])
    across = np.array([-u[1], u[0], 0.0])
    norm = np.linalg.norm(across)
    across = across / norm if norm > 0 else np.array([0.0, 1.0, 0.0])  # a vertical axis
    c = (a - origin) @ across
    return SiteBand(origin, across, float(c.min() - margin_m), float(c.max() + margin_m),
                    float(min(a[:, 2].min(), 0.0) - margin_m),
                    float(a[:, 2].max() + margin_m))  # fmt: skip
#: The GDOP limit of `roadtwin locate` and of the service: [locator] max_gdop (config.py says why).
DEFAULT_MAX_GDOP = LocatorConfig.max_gdop


#: Frames that share one anchor set are solved with it as one (M, 3) array (broadcast against
#: their TDOAs) when at least this many do; fewer go with the others as per-frame copies.
MIN_SHARED_FRAMES = 16


def shared_anchor_groups(
    anchors: FloatArray, sel: NDArray[np.int_]
) -> list[tuple[NDArray[np.int_], FloatArray]]:
    """The frames sel of anchors (E, M, 3) as (frames, anchors) groups: (M, 3) for each anchor
    set at least MIN_SHARED_FRAMES of them share, (n, M, 3) for the rest. A synchronous site
    mostly hears one set per tag position: the solvers then skip E copies of it (the bounding
    boxes, the Jacobian rows per frame), frame by frame the same arithmetic."""
    if sel.size == 0:
        return []
    a = anchors[sel]
    flat = np.ascontiguousarray(a.reshape(sel.size, -1))
    if np.array_equal(flat, np.broadcast_to(flat[:1], flat.shape)):
        return [(sel, a[0])]
    keys = flat.view(np.dtype((np.void, flat.dtype.itemsize * flat.shape[1]))).ravel()
    _, first, inverse, counts = np.unique(keys, return_index=True, return_inverse=True,
                                          return_counts=True)  # fmt: skip
    inverse = inverse.ravel()
    big = np.flatnonzero(counts >= MIN_SHARED_FRAMES)
    groups = [(sel[inverse == k], a[first[k]]) for k in big]
    rest = ~np.isin(inverse, big)
    if rest.any():
        groups.append((sel[rest], a[rest]))
    return groups


def _solve(
    a: FloatArray, dd: FloatArray, solver: str, Q: FloatArray, sigma_toa_m: float
) -> tuple[FloatArray, FloatArray]:
    """(pos, cov) of frames dd (n, M-1) heard by anchors a ((M, 3) shared or (n, M, 3))."""
    if solver == "chan":
        p = chan(a, dd, Q=Q)
        return p, crlb_covariance(p, a, sigma_toa_m)
    # Taylor alone needs a seed; the frame's anchor centroid is the honest choice
    seed = np.broadcast_to(a.mean(axis=-2), (dd.shape[0], 3))
    res = taylor(a, dd, seed, Q) if solver == "taylor" else chan_taylor(a, dd, Q)
    return res.pos, res.cov


def solve_snapshots(
    anchors: FloatArray, d: FloatArray, solver: str, sigma_toa_m: float,
    max_gdop: float = DEFAULT_MAX_GDOP, band: SiteBand | RoadwayGate | None = None,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_], NDArray[np.int8]]:  # fmt: skip
    """Snapshot fixes of frames of one size M >= 4: (pos (E,3), cov (E,3,3), ok (E,), why (E,)).

    Q = s^2 (I + 11^T) (frame_covariance) weights the TDOAs; cov is (H^T Q^-1 H)^-1 at the fix.
    Frame by frame, never for the whole batch: a frame whose anchors do not span 3D
    (coplanar or collinear: ``chan.observable``), whose fix is not finite, or whose GDOP
    exceeds max_gdop, or that lies outside ``band`` (the site's, :func:`site_band`), gets ok
    False and its reason in why (SNAPSHOT_REASONS).

    Where ``band`` is a :class:`RoadwayGate`, frames whose anchors are coplanar or nearly
    (``geometry.coplanar``: thickness below NEAR_COPLANAR_RTOL, e.g. all on the roof) are
    solved in their plane and put on the side of it the roadway allows (whatever ``solver``
    says: the plane solve is always refined by Taylor); collinear ones stay
    degenerate_geometry.
    """
    E, m = anchors.shape[0], anchors.shape[-2]
    pos = np.full((E, 3), np.nan)
    cov = np.full((E, 3, 3), np.nan)
    finite_d = np.all(np.isfinite(d), axis=-1)
    why = np.where(~observable(anchors), SNAP_DEGENERATE,
                   np.where(finite_d, SNAP_OK, SNAP_NO_SOLUTION)).astype(np.int8)  # fmt: skip
    Q = frame_covariance(sigma_toa_m, m)
    flat = np.zeros(E, dtype=bool)
    if isinstance(band, RoadwayGate):
        flat = finite_d & ~collinear(anchors) & (thickness(anchors) < NEAR_COPLANAR_RTOL)
        why[flat] = SNAP_OK
        cop = np.flatnonzero(flat)
        if cop.size:
            res, _ = coplanar_solve(anchors[cop], d[cop], Q, band.roadway)
            pos[cop], cov[cop] = res.pos, res.cov
    for sel, a in shared_anchor_groups(anchors, np.flatnonzero((why == SNAP_OK) & ~flat)):
        pos[sel], cov[sel] = _solve(a, d[sel], solver, Q, sigma_toa_m)
    finite = np.all(np.isfinite(pos), axis=-1) & np.all(np.isfinite(cov.reshape(E, -1)), axis=-1)
    why[(why == SNAP_OK) & ~finite] = SNAP_NO_SOLUTION
    gdop = np.sqrt(np.abs(np.trace(np.where(finite[:, None, None], cov, 0.0), axis1=1, axis2=2)))
    why[(why == SNAP_OK) & ~(gdop / sigma_toa_m <= max_gdop)] = SNAP_ILL_CONDITIONED
    if band is not None:
        why[(why == SNAP_OK) & ~band.inside(np.where(finite[:, None], pos, 0.0))] = SNAP_OUTSIDE_SITE
    ok = why == SNAP_OK
    return pos, cov, ok, why
