"""Closed-form solvers: the paper's 4-anchor Chan form and Chan & Ho (1994)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from helpers import LAB_4, ROOM_8, TUNNEL_8
from roadtwin.errors import GeometryError
from roadtwin.geometry import chan as chan_mod
from roadtwin.geometry.chan import chan, chan4, chan_ho
from roadtwin.geometry.crlb import crlb_rmse
from roadtwin.geometry.tdoa import frame_covariance, ranges


def tdoa(pos: np.ndarray, anchors: np.ndarray, toa_noise: np.ndarray | float = 0.0) -> np.ndarray:
    """d_i = R_i - R_0 from (noisy) TOAs, the frame contract of tdoa.py."""
    r = ranges(pos, anchors) + toa_noise
    return r[..., 1:] - r[..., :1]


def rmse(est: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((est - truth) ** 2, axis=-1))))


# --- noise-free exactness -------------------------------------------------------------------


@pytest.mark.parametrize("anchors", [LAB_4, ROOM_8, TUNNEL_8])
def test_noise_free_exact_on_many_tags_inside_the_box(anchors: np.ndarray) -> None:
    rng = np.random.default_rng(10)
    lo, hi = anchors.min(0), anchors.max(0)
    pos = rng.uniform(lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo), (5000, 3))
    est = chan(anchors, tdoa(pos, anchors))
    assert np.all(np.isfinite(est))
    np.testing.assert_allclose(est, pos, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(
    x=st.floats(0.1, 4.9),
    y=st.floats(0.1, 2.9),
    z=st.floats(0.1, 2.9),
    m=st.sampled_from([4, 8]),
)
def test_noise_free_exact_hypothesis(x: float, y: float, z: float, m: int) -> None:
    anchors = LAB_4 if m == 4 else ROOM_8
    pos = np.array([x, y, z])
    np.testing.assert_allclose(chan(anchors, tdoa(pos, anchors)), pos, atol=1e-6)


def test_chan4_prior_selects_the_true_root_even_outside_the_anchors() -> None:
    # outside the anchors' box a second root on the measured branches is common; a prior at the
    # true position must always pick it (distance 0), and the least-squares M > 4 form too.
    rng = np.random.default_rng(11)
    pos = rng.uniform([-10, -10, -3], [15, 13, 6], (5000, 3))
    # TUNNEL_8[:4] (3 wall anchors + roof) is ambiguous even inside the roadway: 4 anchors
    # give 3 TDOAs, and ~15% of tags have a second exact solution there; only a prior helps.
    for anchors in (LAB_4, ROOM_8, TUNNEL_8[:4]):
        d = tdoa(pos, anchors)
        np.testing.assert_allclose(chan4(anchors, d, prior=pos), pos, atol=1e-6)
    # and the choice is real: without the prior some of these resolve to the other root
    without = chan4(LAB_4, tdoa(pos, LAB_4))
    assert np.any(np.linalg.norm(without - pos, axis=-1) > 0.1)


def test_chan_ho_reports_stage2_and_is_exact_noise_free() -> None:
    rng = np.random.default_rng(12)
    pos = rng.uniform([3, 0.5, 0.5], [37, 3.5, 2.5], (2000, 3))
    est, used = chan_ho(TUNNEL_8, tdoa(pos, TUNNEL_8))
    assert used.dtype == bool and used.shape == (2000,)
    np.testing.assert_allclose(est, pos, atol=1e-6)
    # with realistic noise stage 2 has a real, lowest-cost solution for nearly every tag
    noise = rng.normal(0.0, 0.05, (2000, 8))
    _, used = chan_ho(TUNNEL_8, tdoa(pos, TUNNEL_8, noise))
    assert used.mean() > 0.9, used.mean()


# --- statistical efficiency (LOS Monte Carlo) ----------------------------------------------

#: sigma_toa = 5 cm: a realistic LOS UWB ranging noise at which Chan-Ho is efficient on the weak
#: roadway geometry (measured ratio ~1.02; at 30 cm it degrades near the reference anchor).
TUNNEL_SIGMA_M = 0.05
N_TRIALS = 4000
TUNNEL_TAGS = [np.array([10.0, 1.5, 1.0]), np.array([30.0, 3.0, 1.5])]


def _wrong_weight_chan_ho(anchors: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Chan-Ho with the stage-2 covariance Psi' used AS the weight (the widespread bug)."""
    a0, rel, _ = chan_mod._translate(anchors)
    W = np.linalg.inv(frame_covariance(1.0, anchors.shape[-2]))
    z_a, F_a = chan_mod._stage1(rel, d, W)
    b = np.where(z_a < 0, -1.0, 1.0) * np.maximum(np.abs(z_a), chan_mod.MIN_STAGE2_OFFSET_M)
    psi2 = 4.0 * b[..., :, None] * np.linalg.inv(F_a) * b[..., None, :]  # Psi' = 4 B' cov B'
    x, ok = chan_mod._stage2(z_a, psi2)
    return a0 + np.where(ok[..., None], x, z_a[..., :3])


@pytest.mark.parametrize("tag", TUNNEL_TAGS, ids=["x10", "x30"])
def test_chan_ho_reaches_crlb_on_weak_roadway_and_wrong_weight_does_not(tag: np.ndarray) -> None:
    rng = np.random.default_rng(13)
    noise = rng.normal(0.0, TUNNEL_SIGMA_M, (N_TRIALS, len(TUNNEL_8)))
    d = tdoa(tag, TUNNEL_8, noise)
    bound = float(crlb_rmse(tag, TUNNEL_8, TUNNEL_SIGMA_M))
    est, _ = chan_ho(TUNNEL_8, d)
    ratio = rmse(est, tag) / bound
    assert 0.9 < ratio < 1.10, ratio  # measured ~1.02
    # weighting stage 2 by Psi' instead of Psi'^-1 is measurably worse (measured 1.25-1.7x CRLB)
    wrong = rmse(_wrong_weight_chan_ho(TUNNEL_8, d), tag) / bound
    assert wrong > 1.15 * ratio, (wrong, ratio)
    # and stage 1 alone (no squared-offset constraint) is also above the bound
    a0, rel, _ = chan_mod._translate(TUNNEL_8)
    z_a, _ = chan_mod._stage1(rel, d, np.linalg.inv(frame_covariance(1.0, 8)))
    assert rmse(a0 + z_a[:, :3], tag) / bound > ratio


def test_chan_ho_uses_the_given_covariance() -> None:
    # one very noisy anchor: weighting by the true Q must beat the default equal-noise Q
    rng = np.random.default_rng(14)
    tag = TUNNEL_TAGS[0]
    sigma = np.full(8, 0.03)
    sigma[3] = 0.6
    noise = rng.normal(0.0, 1.0, (N_TRIALS, 8)) * sigma
    d = tdoa(tag, TUNNEL_8, noise)
    weighted, _ = chan_ho(TUNNEL_8, d, frame_covariance(sigma, 8))
    default, _ = chan_ho(TUNNEL_8, d)
    assert rmse(weighted, tag) < 0.7 * rmse(default, tag)
    assert rmse(weighted, tag) / float(crlb_rmse(tag, TUNNEL_8, sigma)) < 1.15


# --- robustness: never NaN ----------------------------------------------------------------


@pytest.mark.parametrize("anchors", [LAB_4, ROOM_8, TUNNEL_8])
def test_huge_noise_gives_finite_output(anchors: np.ndarray) -> None:
    rng = np.random.default_rng(15)
    lo, hi = anchors.min(0), anchors.max(0)
    pos = rng.uniform(lo, hi, (3000, 3))
    for sigma in (1.0, 10.0, 100.0):
        noise = rng.normal(0.0, sigma, (3000, len(anchors)))
        assert np.all(np.isfinite(chan(anchors, tdoa(pos, anchors, noise))))
    # garbage and all-zero TDOAs
    assert np.all(np.isfinite(chan(anchors, rng.normal(0, 1e3, (100, len(anchors) - 1)))))
    assert np.all(np.isfinite(chan(anchors, np.zeros((3, len(anchors) - 1)))))


@pytest.mark.parametrize("anchors", [LAB_4, ROOM_8, TUNNEL_8])
def test_tag_on_an_anchor(anchors: np.ndarray) -> None:
    for k in range(len(anchors)):
        est = chan(anchors, tdoa(anchors[k], anchors))
        assert np.all(np.isfinite(est))
        np.testing.assert_allclose(est, anchors[k], atol=1e-5)


def test_negative_discriminant_takes_the_vertex() -> None:
    # TDOAs no real position can produce (|D_i| larger than the anchor baseline)
    d = np.array([[9.0, -9.0, 9.0], [20.0, 20.0, -20.0]])
    est = chan4(LAB_4, d)
    assert np.all(np.isfinite(est))


def test_coplanar_collinear_and_too_few_anchors_raise() -> None:
    flat = ROOM_8.copy()
    flat[:, 2] = 1.0
    with pytest.raises(GeometryError, match="coplanar"):
        chan(flat, np.zeros(7))
    with pytest.raises(GeometryError, match="coplanar"):
        chan(flat[:4], np.zeros(3))
    line = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0]], dtype=float)
    with pytest.raises(GeometryError):
        chan(line, np.zeros(4))
    with pytest.raises(GeometryError, match="at least 4"):
        chan(LAB_4[:3], np.zeros(2))
    with pytest.raises(GeometryError, match="at least 5"):
        chan_ho(LAB_4, np.zeros(3))
    with pytest.raises(GeometryError, match="TDOAs"):
        chan(LAB_4, np.zeros(4))


# --- shapes ----------------------------------------------------------------------------


@pytest.mark.parametrize("anchors", [LAB_4, ROOM_8])
def test_batched_shapes_shared_and_per_epoch_anchors(anchors: np.ndarray) -> None:
    rng = np.random.default_rng(16)
    pos = rng.uniform([0.5, 0.5, 0.5], [4.5, 2.5, 2.5], (5, 7, 3))
    noise = rng.normal(0.0, 0.05, (5, 7, len(anchors)))
    d = tdoa(pos, anchors, noise)
    shared = chan(anchors, d)
    assert shared.shape == (5, 7, 3)
    per_epoch = chan(np.broadcast_to(anchors, (5, 7, *anchors.shape)), d)
    np.testing.assert_allclose(per_epoch, shared, atol=1e-9)
    # (E,) and a single frame agree with the batch
    np.testing.assert_allclose(chan(anchors, d[0]), shared[0], atol=1e-9)
    np.testing.assert_allclose(chan(anchors, d[2, 3]), shared[2, 3], atol=1e-9)
    if len(anchors) >= 5:
        est, used = chan_ho(anchors, d, frame_covariance(0.05, len(anchors)))
        assert est.shape == (5, 7, 3) and used.shape == (5, 7)
