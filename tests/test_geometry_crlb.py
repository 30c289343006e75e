"""Cramér-Rao bound and the small dense solves (roadtwin.geometry.crlb)."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import LAB_4, ROOM_8
from roadtwin.geometry.crlb import (
    crlb_covariance,
    crlb_covariance_pairs,
    crlb_rmse,
    fisher_information,
    inv3,
)
from roadtwin.geometry.tdoa import frame_covariance, pair_covariance, ranges


def test_inv3_matches_numpy_and_flags_singular() -> None:
    rng = np.random.default_rng(1)
    L = rng.normal(size=(50, 3, 3))
    spd = L @ np.swapaxes(L, -1, -2) + 0.1 * np.eye(3)
    inv, ok = inv3(spd)
    assert ok.all()
    np.testing.assert_allclose(inv, np.linalg.inv(spd), rtol=1e-9, atol=1e-12)
    singular = np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]])
    sing_spd = singular.T @ singular  # rank 2
    inv, ok = inv3(np.stack([sing_spd, np.eye(3)]))
    assert ok.tolist() == [False, True]
    assert np.all(np.isfinite(inv))
    np.testing.assert_array_equal(inv[1], np.eye(3))


def _numeric_jacobian(pos: np.ndarray, anchors: np.ndarray, step: float = 1e-6) -> np.ndarray:
    """dD/dp by central differences of D_i = R_i - R_0 (independent of tdoa.frame_model)."""
    cols = []
    for k in range(3):
        e = np.zeros(3)
        e[k] = step
        rp, rm = ranges(pos + e, anchors), ranges(pos - e, anchors)
        cols.append(((rp[1:] - rp[0]) - (rm[1:] - rm[0])) / (2 * step))
    return np.stack(cols, axis=-1)


def test_fisher_information_is_ht_qinv_h_with_numeric_jacobian() -> None:
    pos = np.array([1.3, 2.1, 0.9])
    Q = frame_covariance(np.array([0.05, 0.1, 0.07, 0.2, 0.05, 0.1, 0.1, 0.3]), 8)
    H = _numeric_jacobian(pos, ROOM_8)
    expected = H.T @ np.linalg.solve(Q, H)
    np.testing.assert_allclose(fisher_information(pos, ROOM_8, Q), expected, rtol=1e-6)


def test_crlb_scales_with_sigma_squared_and_rmse_is_sqrt_trace() -> None:
    pos = np.array([2.0, 1.0, 0.7])
    c1 = crlb_covariance(pos, LAB_4, 0.1)
    c2 = crlb_covariance(pos, LAB_4, 0.2)
    np.testing.assert_allclose(c2, 4.0 * c1, rtol=1e-12)
    assert crlb_rmse(pos, LAB_4, 0.1) == pytest.approx(np.sqrt(np.trace(c1)))
    # 4 anchors, 3 TDOAs, 3 unknowns: the bound is H^-1 Q H^-T exactly
    H = _numeric_jacobian(pos, LAB_4)
    Hinv = np.linalg.inv(H)
    np.testing.assert_allclose(c1, Hinv @ frame_covariance(0.1, 4) @ Hinv.T, rtol=1e-6)


def test_more_anchors_never_loosen_the_bound() -> None:
    rng = np.random.default_rng(3)
    pos = rng.uniform([0.5, 0.5, 0.5], [4.5, 2.5, 2.5], (200, 3))
    full = crlb_rmse(pos, ROOM_8, 0.1)
    fewer = crlb_rmse(pos, ROOM_8[:6], 0.1)
    assert np.all(full <= fewer + 1e-12)


def test_pairs_variant_equals_frame_variant_for_reference_pairs() -> None:
    pos = np.array([[1.0, 1.0, 1.0], [4.0, 2.0, 2.5]])
    sigma = np.full(8, 0.1)
    ia = np.zeros(7, dtype=int)
    ib = np.arange(1, 8)
    Q = pair_covariance(ia, ib, sigma)
    c_pairs = crlb_covariance_pairs(pos, ROOM_8[ia], ROOM_8[ib], Q)
    np.testing.assert_allclose(c_pairs, crlb_covariance(pos, ROOM_8, sigma), rtol=1e-10)


def test_batched_shapes_and_coplanar_is_infinite_not_nan() -> None:
    rng = np.random.default_rng(4)
    pos = rng.uniform(0.5, 2.5, (4, 6, 3))
    cov = crlb_covariance(pos, ROOM_8, 0.1)
    assert cov.shape == (4, 6, 3, 3)
    assert crlb_rmse(pos, ROOM_8, 0.1).shape == (4, 6)
    per_epoch_anchors = np.broadcast_to(ROOM_8, (4, 6, 8, 3))
    np.testing.assert_allclose(crlb_covariance(pos, per_epoch_anchors, 0.1), cov)
    # all anchors and the tag in one plane: z is unobservable
    flat = ROOM_8.copy()
    flat[:, 2] = 0.0
    r = crlb_rmse(np.array([1.0, 1.0, 0.0]), flat, 0.1)
    assert np.isinf(r)
