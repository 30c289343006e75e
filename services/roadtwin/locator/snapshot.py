"""Snapshot fixes of TDOA frames: the solver the offline `locate` and the live locator share.

One call solves every frame of one size M >= 4 with Chan, Taylor or Chan-Taylor (paper sec. 2.2),
vectorised, and says frame by frame why a frame gave no fix (SNAPSHOT_REASONS).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from roadtwin.config import SOLVERS, LocatorConfig
from roadtwin.geometry.chan import chan, observable
from roadtwin.geometry.crlb import crlb_covariance
from roadtwin.geometry.taylor import chan_taylor, taylor
from roadtwin.geometry.tdoa import frame_covariance

FloatArray = NDArray[np.float64]

__all__ = ["DEFAULT_MAX_GDOP", "SNAPSHOT_REASONS", "SOLVERS", "solve_snapshots"]

#: Why a frame of >= 4 anchors gave no snapshot fix (`solve_snapshots`), by code.
SNAPSHOT_REASONS = ("ok", "degenerate_geometry", "ill_conditioned", "no_solution")
SNAP_OK, SNAP_DEGENERATE, SNAP_ILL_CONDITIONED, SNAP_NO_SOLUTION = range(4)
#: The GDOP limit of `roadtwin locate` and of the service: [locator] max_gdop (config.py says why).
DEFAULT_MAX_GDOP = LocatorConfig.max_gdop


def solve_snapshots(
    anchors: FloatArray, d: FloatArray, solver: str, sigma_toa_m: float,
    max_gdop: float = DEFAULT_MAX_GDOP,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_], NDArray[np.int8]]:  # fmt: skip
    """Snapshot fixes of frames of one size M >= 4: (pos (E,3), cov (E,3,3), ok (E,), why (E,)).

    Q = s^2 (I + 11^T) (frame_covariance) weights the TDOAs; cov is (H^T Q^-1 H)^-1 at the fix.
    Frame by frame, never for the whole batch: a frame whose anchors do not span 3D
    (coplanar or collinear: ``chan.observable``), whose fix is not finite, or whose GDOP
    exceeds max_gdop gets ok False and its reason in why (SNAPSHOT_REASONS).
    """
    E, m = anchors.shape[0], anchors.shape[-2]
    pos = np.full((E, 3), np.nan)
    cov = np.full((E, 3, 3), np.nan)
    finite_d = np.all(np.isfinite(d), axis=-1)
    why = np.where(~observable(anchors), SNAP_DEGENERATE,
                   np.where(finite_d, SNAP_OK, SNAP_NO_SOLUTION)).astype(np.int8)  # fmt: skip
    sel = np.flatnonzero(why == SNAP_OK)
    if sel.size:
        a, dd = anchors[sel], d[sel]
        Q = frame_covariance(sigma_toa_m, m)
        if solver == "chan":
            p = chan(a, dd, Q=Q)
            c = crlb_covariance(p, a, sigma_toa_m)
        else:
            # Taylor alone needs a seed; the frame's anchor centroid is the honest choice
            res = taylor(a, dd, a.mean(axis=-2), Q) if solver == "taylor" else chan_taylor(a, dd, Q)
            p, c = res.pos, res.cov
        pos[sel], cov[sel] = p, c
    finite = np.all(np.isfinite(pos), axis=-1) & np.all(np.isfinite(cov.reshape(E, -1)), axis=-1)
    why[(why == SNAP_OK) & ~finite] = SNAP_NO_SOLUTION
    gdop = np.sqrt(np.abs(np.trace(np.where(finite[:, None, None], cov, 0.0), axis1=1, axis2=2)))
    why[(why == SNAP_OK) & ~(gdop / sigma_toa_m <= max_gdop)] = SNAP_ILL_CONDITIONED
    ok = why == SNAP_OK
    return pos, cov, ok, why
