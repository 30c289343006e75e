"""Taylor-series (weighted Gauss-Newton) TDOA refinement and the paper's C-T fusion.

The paper's eq. 5-7 linearise the TDOA equations at the current estimate and solve
P_t Delta = K_t by least squares; we use the weighted form (Foy, "Position-location solutions
by Taylor-series estimation", IEEE Trans. AES 12(2), 1976):

    Delta = (H^T W H)^-1 H^T W (d - h(x)),    W = Q^-1                         (eq. 7, weighted)

with H = dh/dx (the rows of eq. 6, up to sign convention) and stop when
eta = |dx| + |dy| + |dz| < eta0 (the paper's rule). At the solution, (H^T W H)^-1 is the
linearised covariance, which equals the Cramér-Rao bound (``crlb``) for W = Q^-1.

Vectorised over any leading batch axes: every iteration updates only the still-active epochs
(a boolean mask), no Python loop per fix.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import GeometryError
from roadtwin.geometry.chan import chan
from roadtwin.geometry.crlb import gram, inv3, weight_matrix
from roadtwin.geometry.tdoa import frame_covariance, pair_model

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int_]

#: Paper's stopping threshold eta0 on |dx| + |dy| + |dz| (0.1 mm, far below UWB noise).
DEFAULT_ETA0_M = 1e-4

#: Gauss-Newton iteration cap. From a Chan seed 2-4 iterations are typical; 20 bounds the
#: work spent on a hopeless epoch.
DEFAULT_MAX_ITER = 20

#: A step that increases the weighted cost is halved at most this many times (step 1/16);
#: if none of them decreases the cost, the iterate is kept and the epoch stops.
MAX_STEP_HALVINGS = 4

#: Relative slack on "the cost did not increase": rounding at the minimum must not count as
#: divergence.
COST_RTOL = 1e-9

#: A solution farther than this many anchor-box diagonals from the anchors' bounding box has
#: run away (Gauss-Newton wandered off along a flat hyperbola sheet): fall back to the seed.
RUNAWAY_BOX_DIAGONALS = 3.0


class TaylorResult(NamedTuple):
    """Result of a Taylor refinement; leading axes (...) are the batch axes of the input.

    pos: (..., 3) metres. cov: (..., 3, 3) m^2, (H^T Q^-1 H)^-1 at ``pos`` (in the units of Q;
    +inf where unobservable). n_iter: (...) Gauss-Newton steps taken. converged: (...) the
    paper's eta < eta0 rule was met (False: iteration cap, stalled, or run-away -> seed).
    rms_residual_m: (...) sqrt(mean((d - h(pos))^2)).
    """

    pos: FloatArray
    cov: FloatArray
    n_iter: IntArray
    converged: BoolArray
    rms_residual_m: FloatArray


def _cost(r: FloatArray, W: FloatArray) -> FloatArray:
    """Weighted cost J = r^T W r."""
    return np.einsum("np,np->n", r, np.einsum("...pq,...q->...p", W, r))


def _rows(arr: FloatArray, idx: IntArray, tail_ndim: int) -> FloatArray:
    """arr's rows idx; an array without the batch axis is shared by all (no copy)."""
    return arr if arr.ndim == tail_ndim else arr[idx]


class _PairProblems(NamedTuple):
    """n pair problems: anchors A, B (n, P, 3) or shared (P, 3); weights W (n, P, P) or (P, P);
    TDOAs d (n, P)."""

    A: FloatArray
    B: FloatArray
    W: FloatArray
    d: FloatArray

    def model(self, x: FloatArray, idx: IntArray) -> tuple[FloatArray, FloatArray]:
        """Residual K_t = d - h(x) (paper eq. 6 right side) and H of the problems idx at x."""
        h, H = pair_model(x, _rows(self.A, idx, 2), _rows(self.B, idx, 2))
        return self.d[idx] - h, H


def _gn_step(
    pb: _PairProblems, x: FloatArray, r: FloatArray, H: FloatArray, J: FloatArray,
    idx: IntArray, eta0_m: float,
) -> tuple[BoolArray, FloatArray]:  # fmt: skip
    """One weighted Gauss-Newton step (eq. 7) of the problems idx, halved while it raises the
    cost (divergence guard); x, r, H, J (n, ...) take the accepted iterates in place.
    Returns (accepted, eta) per problem of idx."""
    Hi, ri, Wi = H[idx], r[idx], _rows(pb.W, idx, 2)
    WH = Wi @ Hi  # W H
    N = gram(Hi, WH)  # H^T W H
    g = np.einsum("npi,np->ni", WH, ri)  # H^T W (d - h)
    Ninv, ok = inv3(N)
    step = np.einsum("nij,nj->ni", Ninv, g)  # Delta = (H^T W H)^-1 H^T W (d - h)  (eq. 7)
    eta = np.abs(step).sum(axis=-1)  # eta = |dx| + |dy| + |dz|  (paper's stop rule)
    # trial step with halving on cost increase (divergence guard)
    x_new = x[idx].copy()
    r_new, H_new, J_new = ri.copy(), Hi.copy(), J[idx].copy()
    accepted = np.zeros(idx.size, dtype=bool)
    scale = 1.0
    pending = np.flatnonzero(ok)
    for _h in range(MAX_STEP_HALVINGS + 1):
        if pending.size == 0:
            break
        pid = idx[pending]
        xt = x[pid] + scale * step[pending]
        rt, Ht = pb.model(xt, pid)
        Jt = _cost(rt, _rows(pb.W, pid, 2))
        # accept a non-increasing cost, or a step already below eta0 (at the exact solution
        # rounding alone can raise a ~1e-30 cost; such a step cannot be a divergence)
        small = scale * eta[pending] < eta0_m
        good = np.isfinite(Jt) & ((Jt <= J[pid] * (1.0 + COST_RTOL)) | small)
        gi = pending[good]
        x_new[gi], r_new[gi], H_new[gi], J_new[gi] = xt[good], rt[good], Ht[good], Jt[good]
        accepted[gi] = True
        pending = pending[~good]
        scale *= 0.5
    x[idx], r[idx], H[idx], J[idx] = x_new, r_new, H_new, J_new
    return accepted, eta


def _ran_away(pb: _PairProblems, x: FloatArray) -> BoolArray:
    """(n,) x farther than RUNAWAY_BOX_DIAGONALS box diagonals outside the anchors' bounding
    box, or not finite."""
    lo = np.minimum(pb.A.min(axis=-2), pb.B.min(axis=-2))  # anchors' bounding box
    hi = np.maximum(pb.A.max(axis=-2), pb.B.max(axis=-2))
    diag = np.linalg.norm(hi - lo, axis=-1)
    out = np.linalg.norm(np.maximum(lo - x, 0.0) + np.maximum(x - hi, 0.0), axis=-1)
    return ~(out <= RUNAWAY_BOX_DIAGONALS * diag) | ~np.all(np.isfinite(x), axis=-1)


def taylor_pairs(
    anchor_a: FloatArray,
    anchor_b: FloatArray,
    d: FloatArray,
    x0: FloatArray,
    Q: FloatArray | None = None,
    eta0_m: float = DEFAULT_ETA0_M,
    max_iter: int = DEFAULT_MAX_ITER,
) -> TaylorResult:
    """Weighted Gauss-Newton on arbitrary pairs d_k = |x - b_k| - |x - a_k|.

    anchor_a, anchor_b (..., P, 3); d (..., P); x0 (..., 3) seed; Q (..., P, P) TDOA covariance
    or None (independent, equal-variance pairs: W = I, the paper's unweighted eq. 7). A singular
    Q (redundant pairs of one blink) is weighted by its pseudo-inverse.
    Divergence guard: a cost-increasing step is halved up to ``MAX_STEP_HALVINGS`` times, else
    the iterate is kept; a result that runs away (``RUNAWAY_BOX_DIAGONALS``) returns the seed.
    """
    anchor_a = np.asarray(anchor_a, dtype=float)
    anchor_b = np.asarray(anchor_b, dtype=float)
    d = np.asarray(d, dtype=float)
    x0 = np.asarray(x0, dtype=float)
    if anchor_a.shape[-1] != 3 or anchor_b.shape[-1] != 3 or x0.shape[-1] != 3:
        raise GeometryError("anchors and seeds must have 3 coordinates on the last axis")
    n_pairs = d.shape[-1]
    if n_pairs < 3:
        raise GeometryError(f"a 3D fix needs at least 3 TDOA pairs, got {n_pairs}")
    W = np.eye(n_pairs) if Q is None else weight_matrix(Q)  # Q^+ (redundant pairs allowed)
    batch = np.broadcast_shapes(
        anchor_a.shape[:-2], anchor_b.shape[:-2], d.shape[:-1], x0.shape[:-1], W.shape[:-2]
    )
    n = int(np.prod(batch))

    def flat(arr: FloatArray, tail: tuple[int, ...]) -> FloatArray:
        """(n, *tail) view; arrays without batch axes stay shared (no copy, broadcast later)."""
        if arr.ndim == len(tail):
            return arr
        return np.broadcast_to(arr, batch + tail).reshape((n, *tail))

    pb = _PairProblems(flat(anchor_a, (n_pairs, 3)), flat(anchor_b, (n_pairs, 3)),
                       flat(W, (n_pairs, n_pairs)),
                       np.broadcast_to(d, (*batch, n_pairs)).reshape(n, n_pairs))  # fmt: skip
    seed = np.broadcast_to(x0, (*batch, 3)).reshape(n, 3)
    x = seed.copy()
    all_idx = np.arange(n)
    r, H = pb.model(x, all_idx)
    J = _cost(r, pb.W)
    active = np.isfinite(J) & np.all(np.isfinite(x), axis=-1)
    converged = np.zeros(n, dtype=bool)
    n_iter = np.zeros(n, dtype=np.int_)

    for _ in range(max_iter):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        accepted, eta = _gn_step(pb, x, r, H, J, idx, eta0_m)
        n_iter[idx] += accepted
        done = accepted & (eta < eta0_m)  # paper: stop when eta < eta0
        converged[idx[done]] = True
        # stop: converged, singular normal matrix, or no step decreased the cost (kept iterate)
        active[idx[done | ~accepted]] = False

    ran_away = _ran_away(pb, x)  # run-away guard: far outside the anchors' box -> the seed
    if np.any(ran_away):
        x = np.where(ran_away[:, None], np.nan_to_num(seed), x)
        converged &= ~ran_away
        r, H = pb.model(x, all_idx)

    WH = pb.W @ H
    cov, ok = inv3(gram(H, WH))  # (H^T Q^-1 H)^-1 at the solution
    cov = np.where(ok[:, None, None], cov, np.inf)
    rms = np.sqrt(np.mean(r * r, axis=-1))
    return TaylorResult(
        pos=x.reshape((*batch, 3)),
        cov=cov.reshape((*batch, 3, 3)),
        n_iter=n_iter.reshape(batch),
        converged=converged.reshape(batch),
        rms_residual_m=rms.reshape(batch),
    )


def taylor(
    anchors: FloatArray,
    d: FloatArray,
    x0: FloatArray,
    Q: FloatArray | None = None,
    eta0_m: float = DEFAULT_ETA0_M,
    max_iter: int = DEFAULT_MAX_ITER,
) -> TaylorResult:
    """Frame form of ``taylor_pairs``: pairs (0, i), anchor 0 the reference (paper eq. 5-7).

    anchors (..., M, 3), d (..., M-1), x0 (..., 3); Q (..., M-1, M-1) or None (default
    ``frame_covariance(1, M)``: equal TOA noise, correlated through the reference anchor).
    """
    anchors = np.asarray(anchors, dtype=float)
    m = anchors.shape[-2]
    if m < 4:
        raise GeometryError(f"need at least 4 anchors for a 3D fix, got {m}")
    if Q is None:
        Q = frame_covariance(1.0, m)
    ref = np.broadcast_to(anchors[..., :1, :], anchors[..., 1:, :].shape)
    return taylor_pairs(ref, anchors[..., 1:, :], d, x0, Q, eta0_m, max_iter)


def chan_taylor(
    anchors: FloatArray,
    d: FloatArray,
    Q: FloatArray | None = None,
    prior: FloatArray | None = None,
    eta0_m: float = DEFAULT_ETA0_M,
    max_iter: int = DEFAULT_MAX_ITER,
) -> TaylorResult:
    """The paper's C-T fusion: a Chan closed-form seed refined by Taylor iterations.

    Seed: ``chan.chan`` (4 anchors: the paper's eq. 2-4, root chosen with ``prior``;
    >= 5 anchors: Chan & Ho). Refinement: ``taylor`` with the same Q.
    """
    seed = chan(anchors, d, Q=Q, prior=prior)
    return taylor(anchors, d, seed, Q, eta0_m, max_iter)
