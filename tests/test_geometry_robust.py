"""Robust NLOS handling: TOA-domain correntropy snapshot fixes, the MCKF's Huber and multi-start
fixed points (still the KF at huge sigma), the robust frame update and its lock-in watch."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter as FilterpyKF

from roadtwin.geometry.chan import chan
from roadtwin.geometry.mckf import mckf_update
from roadtwin.geometry.robust import robust_fix, robust_pairs_fix
from roadtwin.geometry.taylor import chan_taylor
from roadtwin.geometry.tdoa import frame_covariance, ranges
from roadtwin.geometry.tight import TdoaTracker, initial_covariance, initial_state
from roadtwin.sim.channel import segments_cross_box

#: 8 anchors around a 7 x 8 x 3 m hall, high and low.
HALL = np.array([
    [0.0, 0.0, 0.3], [7.0, 0.0, 2.9], [7.0, 8.0, 0.3], [0.0, 8.0, 2.9],
    [0.0, 0.0, 2.9], [7.0, 0.0, 0.3], [7.0, 8.0, 2.9], [0.0, 8.0, 0.3],
])  # fmt: skip
SIGMA_TOA = 0.05
HUGE_SIGMA = 1e8


def frames_with_bias(n: int, seed: int, biased: list[int], bias_m: float):
    """n frames (reference = anchor 0) at random hall positions; TOA noise, plus bias_m on the
    listed anchors (anchor 0, the reference, may be one of them)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform([1.0, 1.0, 0.5], [6.0, 7.0, 2.5], (n, 3))
    r = ranges(p, HALL) + SIGMA_TOA * rng.standard_normal((n, 8))
    r[:, biased] += bias_m
    d = r[:, 1:] - r[:, :1]
    return p, np.broadcast_to(HALL, (n, 8, 3)).copy(), d


def test_robust_fix_is_exact_without_noise() -> None:
    p, anc, _ = frames_with_bias(50, 1, [], 0.0)
    d = ranges(p, HALL)[:, 1:] - ranges(p, HALL)[:, :1]
    rf = robust_fix(anc, d, np.ones(d.shape, bool), p[:, None] + 0.3, SIGMA_TOA)
    assert np.max(np.abs(rf.pos - p)) < 1e-6
    assert np.all(rf.ok) and np.all(rf.n_inliers == 8)


def clean_oracle(anc, d, keep):
    """C-T on the unobstructed anchors only (re-referenced to the first of them)."""
    rho = np.concatenate([np.zeros((d.shape[0], 1)), d], axis=1)
    dd = rho[:, keep[1:]] - rho[:, keep[:1]]
    return chan_taylor(anc[:, keep], dd, frame_covariance(SIGMA_TOA, len(keep))).pos


@pytest.mark.parametrize("biased", [3, 0])
def test_robust_fix_outvotes_an_obstructed_anchor_even_the_reference(biased: int) -> None:
    p, anc, d = frames_with_bias(400, 2, [biased], 0.6)
    seed = chan(anc, d, Q=frame_covariance(SIGMA_TOA, 8))  # the plain closed form, biased
    rf = robust_fix(anc, d, np.ones(d.shape, bool), seed[:, None], SIGMA_TOA)
    keep = [k for k in range(8) if k != biased]
    oracle = clean_oracle(anc, d, keep)

    def rmse(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum((x - p) ** 2, axis=1))))

    assert rmse(seed) > 0.15  # the bias drags the plain fix by decimetres
    # within 40 % of a solver that is told which anchor is obstructed (measured: 11-12 cm
    # against 9 cm; the kernel costs some efficiency and a few frames stay with the bias)
    assert rmse(rf.pos) < 1.4 * rmse(oracle)
    assert np.median(rf.weights[:, biased]) < 0.05  # the obstructed anchor ends with ~0 weight
    assert np.median(rf.weights[:, keep]) > 0.8


def test_robust_pairs_fix_outvotes_a_biased_anchor() -> None:
    rng = np.random.default_rng(3)
    n, ring = 200, np.arange(8)
    p = rng.uniform([1.0, 1.0, 0.5], [6.0, 7.0, 2.5], (n, 3))
    ia, ib = np.tile(ring, (n, 2)), np.tile(np.roll(ring, -1), (n, 2))  # each pair twice
    r = ranges(p, HALL)
    d = np.take_along_axis(r, ib, 1) - np.take_along_axis(r, ia, 1)
    d += np.sqrt(2) * SIGMA_TOA * rng.standard_normal(d.shape)
    hit = (ia == 4) | (ib == 4)
    d += 0.7 * (ib == 4) - 0.7 * (ia == 4)  # anchor 4 obstructed: both of its pairs biased
    s_pair = np.sqrt(2) * SIGMA_TOA
    rf = robust_pairs_fix(HALL[ia], HALL[ib], d, np.ones(d.shape, bool), p[:, None] + 0.2, s_pair)
    oracle = robust_pairs_fix(HALL[ia], HALL[ib], d, ~hit, p[:, None] + 0.2, HUGE_SIGMA)
    plain = robust_pairs_fix(HALL[ia], HALL[ib], d, np.ones(d.shape, bool), p[:, None] + 0.2,
                             HUGE_SIGMA)  # fmt: skip

    def err(x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(x - p, axis=1)

    # a biased anchor spoils 4 of 16 pairs, with both signs, so a few windows keep part of the
    # bias (measured RMSE 16 cm against 6 cm for the oracle told which pairs are bad); the
    # typical window is as good as the oracle's and the plain fit is much worse
    assert np.median(err(rf.pos)) < 1.3 * np.median(err(oracle.pos))
    assert np.sqrt(np.mean(err(rf.pos) ** 2)) < 0.6 * np.sqrt(np.mean(err(plain.pos) ** 2))
    assert np.median(rf.weights[hit]) < 0.05


@pytest.mark.parametrize("start", ["prior", "huber"])
def test_mckf_huber_and_multistart_equal_filterpy_at_huge_sigma(start: str) -> None:
    rng = np.random.default_rng(4)
    x = rng.standard_normal(6)
    A = rng.standard_normal((6, 6))
    P = A @ A.T + 0.5 * np.eye(6)
    H = rng.standard_normal((4, 6))
    R = np.diag(rng.uniform(0.1, 1.0, 4))
    z = rng.standard_normal(4) * 3.0
    ref = FilterpyKF(dim_x=6, dim_z=4)
    ref.x, ref.P, ref.H, ref.R = x.copy(), P.copy(), H, R
    ref.update(z)
    starts = (x + 5.0 * rng.standard_normal(6))[None, None, :]
    res = mckf_update(x[None], P[None], z[None], H, R, sigma=HUGE_SIGMA, start=start,
                      x_start=starts, eps=1e-14, max_iter=200)  # fmt: skip
    np.testing.assert_allclose(res.x[0], ref.x, atol=1e-9)
    np.testing.assert_allclose(res.P[0], ref.P, atol=1e-9)


def test_mckf_multistart_keeps_the_higher_correntropy_fixed_point() -> None:
    """A confident prior 1 m off and 8 measurements that agree elsewhere: started at the prior
    (Chen et al.) the MCKF rejects the measurements; offered their consensus as a start, it
    takes it, because that fixed point has the higher correntropy."""
    x_prior = np.array([[1.0, 0.0]])
    P = np.diag([0.01**2, 0.01**2])[None]
    H = np.tile(np.eye(2), (4, 1))  # 8 direct measurements of the state
    R = 0.05**2 * np.eye(8)
    z = np.zeros((1, 8))  # the truth is 0
    at_prior = mckf_update(x_prior, P, z, H, R, sigma=2.0)
    assert abs(at_prior.x[0, 0] - 1.0) < 0.01
    multi = mckf_update(x_prior, P, z, H, R, sigma=2.0, x_start=np.zeros((1, 1, 2)))
    assert np.max(np.abs(multi.x[0])) < 0.01


def test_robust_frame_update_ignores_an_obstructed_reference_and_ekf_does_not() -> None:
    rng = np.random.default_rng(5)
    truth = np.array([3.0, 4.0, 1.5])
    out = {}
    for robust in (False, True):
        trk = TdoaTracker(initial_state(truth + 0.02), initial_covariance(1, 0.05, 0.05), 0.0,
                          accel_psd=0.01, robust=robust)  # fmt: skip
        for k in range(1, 201):
            r = ranges(truth, HALL) + SIGMA_TOA * rng.standard_normal(8)
            r[0] += 0.5  # the reference anchor is behind an obstacle for the whole run
            trk.predict_to(0.05 * k)
            trk.update_frame([0], HALL[None], (r[1:] - r[0])[None], SIGMA_TOA)
        out[robust] = float(np.linalg.norm(trk.position[0] - truth))
    assert out[True] < 0.05
    assert out[False] > 0.2


def test_a_dragged_confident_state_returns_to_the_anchors() -> None:
    """A state 0.8 m off with a 1 cm covariance: the kernel down-weights the prior itself (its
    weight floored, never zero) and the filter returns to the anchors' consensus."""
    truth = np.array([3.0, 4.0, 1.5])
    rng = np.random.default_rng(6)
    trk = TdoaTracker(initial_state(truth + np.array([0.8, 0.0, 0.0])), initial_covariance(1, 0.01, 0.01),
                      0.0, accel_psd=0.001, robust=True)  # fmt: skip
    for k in range(1, 61):  # frames of all 8 anchors (the robust path is for >= 6)
        r = ranges(truth, HALL) + SIGMA_TOA * rng.standard_normal(8)
        trk.predict_to(0.05 * k)
        trk.update_frame([0], HALL[None], (r[1:] - r[0])[None], SIGMA_TOA)
    assert np.linalg.norm(trk.position[0] - truth) < 0.1
    assert np.linalg.norm(trk.x[0, 3:]) < 0.2  # and the velocity did not run away


def test_lockin_watch_inflates_p_when_the_kernel_keeps_nothing() -> None:
    trk = TdoaTracker(initial_state([[1.0, 2.0, 1.0]]), initial_covariance(1, 0.01, 0.01), 0.0)
    p0 = trk.P[0, 0, 0]
    for k in range(1, 40):  # 1 s of updates that keep no measurement
        trk.t_s[0] = 0.025 * k
        trk._watch_lockin(np.array([0]), np.zeros((1, 4)), np.ones((1, 4), bool))
    assert trk.lockin_inflations[0] >= 1
    assert trk.P[0, 0, 0] > p0 + 0.2
    kept = TdoaTracker(initial_state([[1.0, 2.0, 1.0]]), initial_covariance(1, 0.01, 0.01), 0.0)
    for k in range(1, 40):  # the same with most measurements kept: nothing happens
        kept.t_s[0] = 0.025 * k
        kept._watch_lockin(np.array([0]), np.array([[1.0, 1.0, 0.0, 1.0]]), np.ones((1, 4), bool))
    assert kept.lockin_inflations[0] == 0


def test_segments_cross_box() -> None:
    lo, hi = np.array([1.0, 1.0, 0.0]), np.array([2.0, 2.0, 2.0])
    p = np.array([[0.0, 1.5, 1.0], [0.0, 0.0, 1.0], [1.5, 1.5, 1.0], [0.0, 1.5, 3.0]])
    q = np.array([[3.0, 1.5, 1.0], [3.0, 0.5, 1.0], [1.5, 1.5, 1.5], [3.0, 1.5, 3.0]])
    assert segments_cross_box(p, q, lo, hi).tolist() == [True, False, True, False]
    # a segment that stops short of the box does not cross it
    assert not segments_cross_box(np.array([0.0, 1.5, 1.0]), np.array([0.9, 1.5, 1.0]), lo, hi)
