"""The batched snapshot solve (locator/snapshot.py) gives what the per-frame solve gives.

`roadtwin locate` solves every frame of an input in one call, the live locator a micro-batch
(often one frame). Frames that share an anchor set are solved with it broadcast
(`shared_anchor_groups`), the others with per-frame copies of their anchors: both must equal,
frame by frame, the geometry solvers called on that frame alone with its own anchors (the
per-fix path as it was before the batching), to float rounding.
"""

from __future__ import annotations

import numpy as np
import pytest

from roadtwin.geometry.chan import chan
from roadtwin.geometry.crlb import crlb_covariance, gram
from roadtwin.geometry.taylor import chan_taylor, taylor
from roadtwin.geometry.tdoa import frame_covariance, ranges
from roadtwin.locator.snapshot import MIN_SHARED_FRAMES, shared_anchor_groups, solve_snapshots

ROOM8 = np.array(
    [[x, y, z] for x in (0.0, 5.0) for y in (0.0, 3.0) for z in (0.2, 2.9)], dtype=float
)
SIGMA = 0.05


def _frames(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Noisy frames of three anchor sets: 60 of ROOM8, 40 of ROOM8 with another reference
    anchor first (a second shared set), and 5 of a moved room (fewer than MIN_SHARED_FRAMES:
    per-frame copies), shuffled together. Returns anchors (E, 8, 3) and d (E, 7)."""
    other_ref = ROOM8[[3, 0, 1, 2, 4, 5, 6, 7]]
    moved = ROOM8 + np.array([40.0, 1.0, 0.0])
    sets = [ROOM8] * 60 + [other_ref] * 40 + [moved] * 5
    anchors = np.stack(sets)
    tags = rng.uniform([0.5, 0.5, 0.5], [4.5, 2.5, 2.5], size=(len(sets), 3))
    tags[100:] += np.array([40.0, 1.0, 0.0])
    r = ranges(tags, anchors) + rng.normal(0.0, SIGMA, (len(sets), 8))
    d = r[:, 1:] - r[:, :1]
    order = rng.permutation(len(sets))
    return anchors[order], d[order]


def _one_by_one(anchors: np.ndarray, d: np.ndarray, solver: str) -> tuple[np.ndarray, ...]:
    """The solvers on each frame alone, with its own (1, M, 3) anchors."""
    Q = frame_covariance(SIGMA, anchors.shape[1])
    pos, cov = [], []
    for k in range(len(d)):
        a, dd = anchors[k : k + 1], d[k : k + 1]
        if solver == "chan":
            p = chan(a, dd, Q=Q)
            pos.append(p[0])
            cov.append(crlb_covariance(p, a, SIGMA)[0])
            continue
        res = taylor(a, dd, a.mean(axis=-2), Q) if solver == "taylor" else chan_taylor(a, dd, Q)
        pos.append(res.pos[0])
        cov.append(res.cov[0])
    return np.array(pos), np.array(cov)


def test_groups_cover_every_frame_once_and_share_only_identical_anchor_sets() -> None:
    anchors, _ = _frames(np.random.default_rng(1))
    sel = np.arange(len(anchors))
    groups = shared_anchor_groups(anchors, sel)
    got = np.sort(np.concatenate([g for g, _ in groups]))
    np.testing.assert_array_equal(got, sel)
    shared = [(g, a) for g, a in groups if a.ndim == 2]
    assert len(shared) == 2 and all(g.size >= MIN_SHARED_FRAMES for g, _ in shared)
    for g, a in shared:
        assert np.all(anchors[g] == a)
    rest = [(g, a) for g, a in groups if a.ndim == 3]
    assert len(rest) == 1 and rest[0][0].size == 5
    np.testing.assert_array_equal(rest[0][1], anchors[rest[0][0]])


@pytest.mark.parametrize("solver", ["chan", "taylor", "chan-taylor"])
def test_batched_solve_equals_the_per_frame_solve(solver: str) -> None:
    anchors, d = _frames(np.random.default_rng(2))
    pos, cov, ok, why = solve_snapshots(anchors, d, solver, SIGMA)
    ref_pos, ref_cov = _one_by_one(anchors, d, solver)
    assert ok.all() and (why == 0).all()
    np.testing.assert_allclose(pos, ref_pos, rtol=0.0, atol=1e-9)
    np.testing.assert_allclose(cov, ref_cov, rtol=1e-9, atol=1e-15)
    # the live locator's micro-batch of one frame gives the same
    for k in (0, 17, len(d) - 1):
        p1, c1, ok1, _ = solve_snapshots(anchors[k : k + 1], d[k : k + 1], solver, SIGMA)
        assert ok1[0]
        np.testing.assert_allclose(p1[0], pos[k], rtol=0.0, atol=1e-9)
        np.testing.assert_allclose(c1[0], cov[k], rtol=1e-9, atol=1e-15)


def test_gram_is_a_transpose_b_matrix_by_matrix() -> None:
    rng = np.random.default_rng(3)
    A, B = rng.normal(size=(500, 7, 3)), rng.normal(size=(500, 7, 4))
    G = gram(A, B)
    np.testing.assert_allclose(G, np.einsum("npi,npj->nij", A, B), rtol=0.0, atol=1e-12)
    for k in (0, 250, 499):
        np.testing.assert_allclose(gram(A[k], B[k]), G[k], rtol=0.0, atol=1e-15)
    W = np.eye(4)  # a matrix shared by the stack broadcasts
    np.testing.assert_allclose(gram(W, B.swapaxes(-1, -2)[:, :4, :4]),
                               B.swapaxes(-1, -2)[:, :4, :4], rtol=0.0, atol=0.0)  # fmt: skip
