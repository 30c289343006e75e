"""Weighted Gauss-Newton (paper eq. 5-7) and the C-T fusion, judged against the CRLB."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from helpers import LAB_4, ROOM_8, TUNNEL_8
from roadtwin.errors import GeometryError
from roadtwin.geometry.crlb import crlb_covariance, crlb_covariance_pairs, crlb_rmse
from roadtwin.geometry.taylor import TaylorResult, chan_taylor, taylor, taylor_pairs
from roadtwin.geometry.tdoa import frame_covariance, pair_covariance, ranges

N_TRIALS = 4000


def tdoa(pos: np.ndarray, anchors: np.ndarray, toa_noise: np.ndarray | float = 0.0) -> np.ndarray:
    r = ranges(pos, anchors) + toa_noise
    return r[..., 1:] - r[..., :1]


def rmse(est: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((est - truth) ** 2, axis=-1))))


@settings(max_examples=150, deadline=None)
@given(
    x=st.floats(0.1, 4.9),
    y=st.floats(0.1, 2.9),
    z=st.floats(0.1, 2.9),
    m=st.sampled_from([4, 8]),
)
def test_chan_taylor_noise_free_exact(x: float, y: float, z: float, m: int) -> None:
    anchors = LAB_4 if m == 4 else ROOM_8
    pos = np.array([x, y, z])
    res = chan_taylor(anchors, tdoa(pos, anchors))
    np.testing.assert_allclose(res.pos, pos, atol=1e-6)
    assert bool(res.converged)
    assert float(res.rms_residual_m) < 1e-6


@pytest.mark.parametrize("anchors", [LAB_4, ROOM_8, TUNNEL_8])
def test_taylor_converges_from_a_displaced_seed(anchors: np.ndarray) -> None:
    rng = np.random.default_rng(20)
    lo, hi = anchors.min(0), anchors.max(0)
    pos = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), (3000, 3))
    seed = pos + rng.normal(0.0, 0.3, pos.shape)
    res = taylor(anchors, tdoa(pos, anchors), seed)
    assert isinstance(res, TaylorResult)
    assert res.converged.mean() > 0.99
    # Gauss-Newton from a poor seed may settle on another stationary point (a local minimum
    # of the weak roadway geometry, 3 of 3000 here): why the C-T fusion seeds it with Chan.
    exact = np.linalg.norm(res.pos - pos, axis=-1) < 1e-6
    assert exact.mean() > 0.99
    assert np.all(res.n_iter >= 1) and np.all(res.n_iter <= 20)


# --- LOS Monte Carlo against the Cramér-Rao bound ------------------------------------------

#: (geometry, tag, sigma_toa_m). Room and lab at 10 cm (the paper's class of UWB hardware);
#: the weak roadway at 5 cm, where C-T is still efficient (at 10-30 cm its poorly observed
#: vertical axis leaves the linear regime: measured ratios 1.04-1.05 at 10 cm).
EFFICIENCY_CASES = [
    ("room8", ROOM_8, np.array([2.0, 1.0, 0.7]), 0.1),
    ("room8", ROOM_8, np.array([3.5, 2.2, 2.0]), 0.1),
    ("lab4", LAB_4, np.array([2.0, 1.0, 0.7]), 0.1),
    ("lab4", LAB_4, np.array([3.0, 2.0, 1.5]), 0.1),
    ("tunnel8", TUNNEL_8, np.array([10.0, 1.5, 1.0]), 0.05),
    ("tunnel8", TUNNEL_8, np.array([30.0, 3.0, 1.5]), 0.05),
    ("tunnel8", TUNNEL_8, np.array([20.3, 2.5, 0.8]), 0.05),
]


@pytest.mark.parametrize(
    ("name", "anchors", "tag", "sigma"),
    EFFICIENCY_CASES,
    ids=[f"{c[0]}-{i}" for i, c in enumerate(EFFICIENCY_CASES)],
)
def test_chan_taylor_rmse_within_10_percent_of_crlb(
    name: str, anchors: np.ndarray, tag: np.ndarray, sigma: float
) -> None:
    rng = np.random.default_rng(21)
    noise = rng.normal(0.0, sigma, (N_TRIALS, len(anchors)))
    Q = frame_covariance(sigma, len(anchors))
    res = chan_taylor(anchors, tdoa(tag, anchors, noise), Q)
    bound = float(crlb_rmse(tag, anchors, sigma))
    ratio = rmse(res.pos, tag) / bound
    assert 0.9 < ratio < 1.10, (name, ratio)
    # the reported covariance is the CRLB at the estimate: close to the bound at the truth
    np.testing.assert_allclose(
        np.median(res.cov, axis=0), crlb_covariance(tag, anchors, sigma), rtol=0.05, atol=1e-6
    )
    # and the empirical per-axis spread matches it
    emp = np.std(res.pos - tag, axis=0)
    np.testing.assert_allclose(
        emp, np.sqrt(np.diag(crlb_covariance(tag, anchors, sigma))), rtol=0.1
    )


def test_weighting_by_q_beats_unweighted_with_one_noisy_anchor() -> None:
    rng = np.random.default_rng(22)
    tag = np.array([2.0, 1.0, 0.7])
    sigma = np.full(8, 0.03)
    sigma[5] = 0.5
    noise = rng.normal(0.0, 1.0, (N_TRIALS, 8)) * sigma
    d = tdoa(tag, ROOM_8, noise)
    Q = frame_covariance(sigma, 8)
    weighted = chan_taylor(ROOM_8, d, Q)
    plain = chan_taylor(ROOM_8, d)
    bound = float(crlb_rmse(tag, ROOM_8, sigma))
    assert rmse(weighted.pos, tag) / bound < 1.10
    assert rmse(plain.pos, tag) > 1.5 * rmse(weighted.pos, tag)


# --- asynchronous pairs ----------------------------------------------------------------


def test_taylor_pairs_with_arbitrary_pairs_reaches_crlb() -> None:
    rng = np.random.default_rng(23)
    tag = np.array([2.5, 1.2, 1.1])
    ia = np.array([0, 1, 2, 3, 4, 5, 6, 7, 2, 5])
    ib = np.array([1, 2, 3, 4, 5, 6, 7, 0, 6, 1])
    sigma = 0.05
    # pairs from independent blinks: independent errors, variance 2 sigma^2 each
    Q = np.eye(len(ia)) * 2 * sigma**2
    d_true = ranges(tag, ROOM_8[ib]) - ranges(tag, ROOM_8[ia])
    d = d_true + rng.normal(0.0, np.sqrt(2) * sigma, (N_TRIALS, len(ia)))
    seed = tag + rng.normal(0.0, 0.3, (N_TRIALS, 3))
    res = taylor_pairs(ROOM_8[ia], ROOM_8[ib], d, seed, Q)
    bound = np.sqrt(np.trace(crlb_covariance_pairs(tag, ROOM_8[ia], ROOM_8[ib], Q)))
    assert 0.9 < rmse(res.pos, tag) / bound < 1.10
    # ten pairs of ONE blink: correlated and redundant (rank 7), weighted by the pseudo-inverse
    Qc = pair_covariance(ia, ib, np.full(8, sigma))
    assert np.linalg.matrix_rank(Qc) == 7
    noise = rng.normal(0.0, sigma, (N_TRIALS, 8))
    d1 = d_true + noise[:, ib] - noise[:, ia]
    res1 = taylor_pairs(ROOM_8[ia], ROOM_8[ib], d1, seed, Qc)
    bound1 = np.sqrt(np.trace(crlb_covariance_pairs(tag, ROOM_8[ia], ROOM_8[ib], Qc)))
    assert 0.9 < rmse(res1.pos, tag) / bound1 < 1.10
    # redundant pairs carry exactly the information of the 7 reference pairs of the frame
    np.testing.assert_allclose(bound1, crlb_rmse(tag, ROOM_8, sigma), rtol=1e-9)


# --- stop rule, guards, robustness ------------------------------------------------------


def test_paper_stop_rule_eta0() -> None:
    rng = np.random.default_rng(24)
    pos = rng.uniform([1, 1, 1], [4, 2, 2], (500, 3))
    d = tdoa(pos, ROOM_8)
    seed = pos + 0.2
    loose = taylor(ROOM_8, d, seed, eta0_m=10.0)  # first step already below eta0
    assert np.all(loose.n_iter == 1) and loose.converged.all()
    tight = taylor(ROOM_8, d, seed, eta0_m=1e-9)
    assert tight.n_iter.mean() > loose.n_iter.mean()
    capped = taylor(ROOM_8, d, seed, eta0_m=1e-30, max_iter=2)
    assert np.all(capped.n_iter <= 2) and not capped.converged.any()


def test_runaway_falls_back_to_seed_and_never_nan() -> None:
    rng = np.random.default_rng(25)
    # nonsense TDOAs (|D| far above the anchor baselines) pull Gauss-Newton to infinity
    d = rng.normal(0.0, 1e3, (200, 7))
    seed = np.tile([2.5, 1.5, 1.5], (200, 1))
    res = taylor(ROOM_8, d, seed)
    assert np.all(np.isfinite(res.pos)) and np.all(np.isfinite(res.rms_residual_m))
    # every one ran away (measured: 200/200), so every one is back on its seed, not converged
    back = np.all(res.pos == seed, axis=-1)
    assert back.all()
    assert not res.converged.any()
    # a sane epoch in the same batch is unaffected by its run-away neighbours
    tag = np.array([1.0, 2.0, 1.0])
    mixed = taylor(ROOM_8, np.vstack([d[:5], tdoa(tag, ROOM_8)]), np.vstack([seed[:5], tag + 0.2]))
    np.testing.assert_allclose(mixed.pos[-1], tag, atol=1e-6)
    assert mixed.converged.tolist() == [False] * 5 + [True]


@pytest.mark.parametrize("anchors", [LAB_4, ROOM_8, TUNNEL_8])
def test_no_nan_under_huge_noise_and_tag_on_anchor(anchors: np.ndarray) -> None:
    rng = np.random.default_rng(26)
    lo, hi = anchors.min(0), anchors.max(0)
    pos = rng.uniform(lo, hi, (2000, 3))
    for sigma in (1.0, 30.0):
        res = chan_taylor(anchors, tdoa(pos, anchors, rng.normal(0, sigma, (2000, len(anchors)))))
        for field in (res.pos, res.rms_residual_m):
            assert np.all(np.isfinite(field))
        assert not np.isnan(res.cov).any()
    for k in range(len(anchors)):
        res = chan_taylor(anchors, tdoa(anchors[k], anchors))
        np.testing.assert_allclose(res.pos, anchors[k], atol=1e-5)


def test_errors_for_bad_shapes() -> None:
    with pytest.raises(GeometryError):
        taylor(LAB_4[:3], np.zeros(2), np.zeros(3))
    with pytest.raises(GeometryError):
        taylor_pairs(LAB_4[:2], LAB_4[1:3], np.zeros(2), np.zeros(3))


def test_batched_shapes_t_e_and_per_epoch_anchors() -> None:
    rng = np.random.default_rng(27)
    pos = rng.uniform([0.5, 0.5, 0.5], [4.5, 2.5, 2.5], (4, 6, 3))
    d = tdoa(pos, ROOM_8, rng.normal(0.0, 0.05, (4, 6, 8)))
    res = chan_taylor(ROOM_8, d)
    assert res.pos.shape == (4, 6, 3) and res.cov.shape == (4, 6, 3, 3)
    assert res.n_iter.shape == res.converged.shape == res.rms_residual_m.shape == (4, 6)
    per_epoch = chan_taylor(np.broadcast_to(ROOM_8, (4, 6, 8, 3)), d)
    np.testing.assert_allclose(per_epoch.pos, res.pos, atol=1e-9)
    single = chan_taylor(ROOM_8, d[1, 2])
    assert single.pos.shape == (3,) and single.cov.shape == (3, 3) and single.n_iter.shape == ()
    np.testing.assert_allclose(single.pos, res.pos[1, 2], atol=1e-9)
    q = np.broadcast_to(frame_covariance(0.05, 8), (4, 6, 7, 7))
    np.testing.assert_allclose(chan_taylor(ROOM_8, d, q).pos, res.pos, atol=1e-7)
