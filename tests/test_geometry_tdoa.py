"""The TDOA measurement model and its noise covariance (geometry/tdoa.py), checked against
independent computations: finite differences for the Jacobian, sampled TOA noise for Q."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import LAB_4, ROOM_8
from roadtwin.errors import GeometryError
from roadtwin.geometry.tdoa import (
    frame_covariance,
    frame_model,
    frame_residual,
    pair_covariance,
    pair_model,
    pair_residual,
    ranges,
)

RNG = np.random.default_rng(20)


def test_ranges_and_the_sign_contract():
    # DESIGN.md: tdoa_m = dist(tag, anchor_b) - dist(tag, anchor_a)
    p = np.array([1.0, 2.0, 0.5])
    a, b = np.array([0.0, 0.0, 0.5]), np.array([4.0, 2.0, 0.5])  # 5**0.5 and 3 m away
    np.testing.assert_allclose(ranges(p, np.stack([a, b])), [np.sqrt(5.0), 3.0])
    h, _ = pair_model(p, a[None], b[None])
    np.testing.assert_allclose(h, [3.0 - np.sqrt(5.0)])


def central_difference(f, p: np.ndarray, step: float = 1e-6) -> np.ndarray:
    """Jacobian (P, 3) of f: (3,) -> (P,) by central differences."""
    cols = [(f(p + step * e) - f(p - step * e)) / (2 * step) for e in np.eye(3)]
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("anchors", [LAB_4, ROOM_8], ids=["lab-4", "room-8"])
def test_jacobians_match_finite_differences(anchors):
    for p in RNG.uniform([0.2, 0.2, 0.2], [4.8, 2.8, 2.8], size=(20, 3)):
        h, H = frame_model(p, anchors)
        np.testing.assert_allclose(h, ranges(p, anchors)[1:] - ranges(p, anchors)[0])
        fd = central_difference(lambda q: frame_model(q, anchors)[0], p)
        np.testing.assert_allclose(H, fd, atol=1e-7)
        ia = RNG.integers(0, len(anchors), 6)
        ib = (ia + RNG.integers(1, len(anchors), 6)) % len(anchors)
        a, b = anchors[ia], anchors[ib]
        _, Hp = pair_model(p, a, b)
        fdp = central_difference(lambda q, a=a, b=b: pair_model(q, a, b)[0], p)
        np.testing.assert_allclose(Hp, fdp, atol=1e-7)
        # each row of H is a difference of two unit vectors
        assert np.all(np.linalg.norm(Hp, axis=-1) <= 2.0 + 1e-12)


def test_batched_model_equals_one_position_at_a_time():
    pos = RNG.uniform(0.5, 2.5, size=(4, 5, 3))  # (epochs, tags, 3)
    h, H = frame_model(pos, ROOM_8)
    assert h.shape == (4, 5, 7) and H.shape == (4, 5, 7, 3)
    for i, j in np.ndindex(4, 5):
        h1, H1 = frame_model(pos[i, j], ROOM_8)
        np.testing.assert_allclose(h[i, j], h1)
        np.testing.assert_allclose(H[i, j], H1)


def test_a_frame_is_the_reference_pairs():
    p = np.array([2.0, 1.0, 1.5])
    h, H = frame_model(p, ROOM_8)
    ref = np.repeat(ROOM_8[:1], 7, axis=0)
    hp, Hp = pair_model(p, ref, ROOM_8[1:])
    np.testing.assert_allclose(h, hp)
    np.testing.assert_allclose(H, Hp)


def test_residuals_are_measurement_minus_model():
    p = np.array([2.0, 1.0, 1.5])
    d = RNG.normal(size=7)
    h, res, H = frame_residual(p, ROOM_8, d)
    np.testing.assert_allclose(res, d - h)
    np.testing.assert_allclose(H, frame_model(p, ROOM_8)[1])
    hp, resp, _ = pair_residual(p, ROOM_8[:3], ROOM_8[3:6], d[:3])
    np.testing.assert_allclose(resp, d[:3] - hp)


def test_a_tag_on_an_anchor_has_a_finite_jacobian():
    _, H = frame_model(LAB_4[2], LAB_4)
    assert np.all(np.isfinite(H))


def test_a_frame_needs_two_anchors():
    with pytest.raises(GeometryError):
        frame_model(np.zeros(3), LAB_4[:1])


def sampled_covariance(index_a, index_b, sigma, n=400_000):
    """Covariance of d_k = n_b - n_a from sampled independent TOA errors n_i ~ N(0, s_i^2).

    Its sampling error is ~ s^2 sqrt(2/n) < 2e-5 m^2 here; a wrong form is off by >= 9e-4 (the
    smallest s^2), so the tests compare at 1e-4.
    """
    toa = np.random.default_rng(5).normal(size=(n, len(sigma))) * sigma
    d = toa[:, index_b] - toa[:, index_a]
    return np.cov(d, rowvar=False)


def test_frame_covariance_matches_sampled_toa_noise():
    sigma = np.array([0.03, 0.05, 0.08, 0.04, 0.06])
    Q = frame_covariance(sigma, 5)
    ia, ib = np.zeros(4, dtype=int), np.arange(1, 5)
    np.testing.assert_allclose(Q, sampled_covariance(ia, ib, sigma), atol=1e-4)
    # equal noise: Chan & Ho's Q = s^2 (I + 1 1^T)
    np.testing.assert_allclose(frame_covariance(0.05, 5), 0.05**2 * (np.eye(4) + np.ones((4, 4))))


def test_pair_covariance_matches_sampled_toa_noise_and_the_frame_form():
    sigma = np.array([0.03, 0.05, 0.08, 0.04])
    ring_a, ring_b = np.array([0, 1, 2, 3]), np.array([1, 2, 3, 0])  # A-B, B-C, C-D, D-A
    Q = pair_covariance(ring_a, ring_b, sigma)
    np.testing.assert_allclose(Q, sampled_covariance(ring_a, ring_b, sigma), atol=1e-4)
    assert Q[0, 1] == pytest.approx(-(sigma[1] ** 2))  # B is b of pair 0 and a of pair 1
    ref = np.zeros(3, dtype=int)
    np.testing.assert_allclose(
        pair_covariance(ref, np.arange(1, 4), sigma), frame_covariance(sigma, 4)
    )


def test_frame_covariance_wants_one_sigma_per_anchor():
    with pytest.raises(GeometryError):
        frame_covariance(np.array([0.05, 0.05]), 4)
