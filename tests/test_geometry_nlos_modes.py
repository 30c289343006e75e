"""The NLOS mode bank (roadtwin.geometry.nlos_modes) on hand-made 4-anchor frames.

With 4 anchors a frame has no redundancy, so these tests are the hard case: a step bias on one
link must be named (the reference included) and carried, a gross error dropped, and the plain
EKF on the same data shows how far a bias drags a filter that does not model it.
"""

from __future__ import annotations

import numpy as np
import pytest

from roadtwin.errors import InputError
from roadtwin.geometry.chan import chan
from roadtwin.geometry.nlos_modes import ModeBank, NlosModeModel
from roadtwin.geometry.tight import TdoaTracker, initial_covariance, initial_state

#: The paper's lab: 4 anchors in a 5 m x 3 m x 3 m room (roadtwin.sim.site.paper_lab).
ANCHORS = np.array([[0.0, 0.0, 3.0], [5.0, 0.0, 3.0], [5.0, 3.0, 0.2], [0.0, 3.0, 2.0]])
TAG = np.array([2.0, 1.2, 0.7])
DT = 0.1
Q = 0.002


def frames(n: int, bias: np.ndarray, sigma: float, seed: int, extra: float = 0.0) -> np.ndarray:
    """TDOAs (n, 3) of a static tag, reference anchor 0, range errors noise + bias (n, 4),
    plus an extra spread on the biased receptions (the channel of roadtwin.sim: 0.1 m)."""
    rng = np.random.default_rng(seed)
    noise = sigma * rng.standard_normal((n, 4)) + extra * rng.standard_normal((n, 4)) * (bias > 0)
    r = np.linalg.norm(TAG - ANCHORS, axis=1) + bias + noise
    return r[:, 1:] - r[:, :1]


def run_bank(
    d: np.ndarray, sigma: float, kernel_sigma: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    bank = ModeBank(1, 4, Q, kernel_sigma=kernel_sigma)
    bank.start([0], [0.0], TAG[None], np.eye(3)[None] * 0.01**2, 0.05)
    est, share = [], []
    cols = np.arange(4)[None]
    for i, row in enumerate(d):
        p, _ = bank.update([0], [DT * (i + 1)], cols, ANCHORS[None], row[None],
                           np.ones((1, 3), bool), sigma)  # fmt: skip
        est.append(p[0])
        share.append(bank.obstructed_share([0])[0])
    return np.array(est), np.array(share)


def run_ekf(d: np.ndarray, sigma: float) -> np.ndarray:
    trk = TdoaTracker(initial_state(TAG[None]), initial_covariance(1, 0.01, 0.05), 0.0,
                      accel_psd=Q, robust=False)  # fmt: skip
    out = []
    for i, row in enumerate(d):
        trk.predict_to(DT * (i + 1))
        trk.update_frame([0], ANCHORS[None], row[None], sigma)
        out.append(trk.position[0].copy())
    return np.array(out)


def test_noise_free_static_tag_is_exact_and_all_links_clear() -> None:
    d = frames(60, np.zeros(4), 0.0, 0)
    est, share = run_bank(d, 0.05)
    assert np.max(np.abs(est - TAG)) < 1e-6
    assert np.max(share) < 0.01  # the prior alone keeps ~0.1 % on each link


@pytest.mark.parametrize("link", [0, 1, 2, 3])  # 0 is the reference anchor
def test_a_step_bias_names_its_link_and_is_carried(link: int) -> None:
    n, on, off = 120, 30, 80
    bias = np.zeros((n, 4))
    bias[on:off, link] = 0.5
    d = frames(n, bias, 0.03, link)
    est, share = run_bank(d, 0.03)
    # identified a few epochs after the step, the other links stay clear
    assert share[on + 5 : off, link].min() > 0.9, share[on + 5 : off, link].min()
    others = np.delete(share[on + 5 : off], link, axis=1)
    assert others.mean(axis=0).max() < 0.05 and others.max() < 0.5, others.max()
    # ... and dropped again after the step back
    assert share[off + 5 :, link].max() < 0.1
    # 4-anchor geometry: ~3 cm in line of sight here; measured 4-9 cm during the episode
    rms = np.sqrt(np.mean(np.sum((est[on:off] - TAG) ** 2, axis=1)))
    assert rms < 0.12, rms
    # the data are hard: a filter without the link model ends up decimetres off (0.66-1.14 m)
    ekf = np.sqrt(np.mean(np.sum((run_ekf(d, 0.03)[on:off] - TAG) ** 2, axis=1)))
    assert ekf > 3.0 * rms, (ekf, rms)


def test_mckf_updates_with_a_huge_kernel_equal_the_kalman_bank() -> None:
    bias = np.zeros((60, 4))
    bias[20:45, 1] = 0.6
    d = frames(60, bias, 0.03, 5)
    kf, kf_share = run_bank(d, 0.03)
    mc, mc_share = run_bank(d, 0.03, kernel_sigma=1e9)
    np.testing.assert_allclose(mc, kf, atol=1e-9)
    np.testing.assert_allclose(mc_share, kf_share, atol=1e-9)
    # and with the default bandwidth the episode is handled alike
    mc2, share2 = run_bank(d, 0.03, kernel_sigma=2.0)
    assert share2[25:45, 1].min() > 0.9
    assert np.sqrt(np.mean(np.sum((mc2 - TAG) ** 2, axis=1))) < 0.1


@pytest.mark.parametrize("link", [0, 1, 2, 3])
def test_a_start_inside_an_episode_recovers_with_the_stationary_start(link: int) -> None:
    # the first fix is biased (about 60 % of the paper lab's blinks are): started from the
    # frame, the bank also holds "link j was obstructed" hypotheses and recovers when the
    # episode ends; started all-clear it is left off (measured 4-5 cm against 8-81 cm)
    n = 100
    bias = np.zeros((n, 4))
    bias[:30, link] = 0.5
    d = frames(n, bias, 0.03, 2, extra=0.1)
    fix = np.asarray(chan(ANCHORS[None], d[:1])).reshape(1, 3)
    assert np.linalg.norm(fix[0] - TAG) > 0.5  # the start is decimetres off
    after = {}
    for name, frame in (("plain", None),
                        ("frame", (np.arange(4)[None], ANCHORS[None], np.ones((1, 3), bool), 0.03))):  # fmt: skip
        bank = ModeBank(1, 4, Q)
        bank.start([0], [0.0], fix, np.eye(3)[None] * 0.03**2, 0.05, frame)
        est = []
        for i in range(1, n):
            p, _ = bank.update([0], [DT * i], np.arange(4)[None], ANCHORS[None], d[i][None],
                               np.ones((1, 3), bool), 0.03)  # fmt: skip
            est.append(p[0])
        e = np.linalg.norm(np.array(est)[35:] - TAG, axis=1)
        after[name] = float(np.sqrt(np.mean(e**2)))
    assert after["frame"] < 0.06, after
    assert after["plain"] > 1.5 * after["frame"], after


def test_a_gross_error_is_dropped_not_taken_as_an_episode() -> None:
    bias = np.zeros((80, 4))
    bias[40, 2] = 5.0  # one reception: a late multipath component taken as first path
    d = frames(80, bias, 0.03, 7)
    est, share = run_bank(d, 0.03)
    assert np.linalg.norm(est[40] - est[39]) < 0.02
    assert share[42:, 2].max() < 0.1


def test_batched_tags_equal_one_at_a_time() -> None:
    d1 = frames(40, np.where(np.arange(40)[:, None] >= 20, [0, 0.6, 0, 0], 0.0), 0.03, 1)
    d2 = frames(40, np.zeros((40, 4)), 0.03, 2)
    cols = np.array([[0, 1, 2, 3], [0, 1, 2, 0]])  # tag 2 heard by 3 anchors: padded frame
    valid = np.array([[True, True, True], [True, True, False]])
    both = ModeBank(2, 4, Q)
    single = [ModeBank(1, 4, Q), ModeBank(1, 4, Q)]
    both.start([0, 1], [0.0, 0.0], np.stack([TAG, TAG]), np.stack([np.eye(3) * 1e-4] * 2), 0.05)
    for b in single:
        b.start([0], [0.0], TAG[None], np.eye(3)[None] * 1e-4, 0.05)
    for i in range(40):
        t = DT * (i + 1)
        d = np.stack([d1[i], np.where(valid[1], d2[i], 0.0)])
        p, c = both.update([0, 1], [t, t], cols, ANCHORS[cols], d, valid, 0.03)
        for k, b in enumerate(single):
            q, s = b.update([0], [t], cols[k : k + 1], ANCHORS[cols[k : k + 1]], d[k : k + 1],
                            valid[k : k + 1], 0.03)  # fmt: skip
            np.testing.assert_allclose(p[k], q[0], atol=1e-10)
            np.testing.assert_allclose(c[k], s[0], atol=1e-12)


def test_weights_stay_normalised_and_the_bank_bounded_under_garbage() -> None:
    rng = np.random.default_rng(3)
    model = NlosModeModel(hypotheses=5)
    bank = ModeBank(1, 4, Q, model)
    bank.start([0], [0.0], TAG[None], np.eye(3)[None] * 1e-4, 0.05)
    base = frames(1, np.zeros((1, 4)), 0.0, 0)[0]
    for i in range(100):
        d = base + rng.uniform(-2.0, 2.0, 3) * (rng.random(3) < 0.3)
        p, c = bank.update([0], [DT * (i + 1)], np.arange(4)[None], ANCHORS[None], d[None],
                           np.ones((1, 3), bool), 0.05)  # fmt: skip
        assert np.all(np.isfinite(p)) and np.all(np.isfinite(c))
        w = np.exp(bank.logw[0])
        assert np.isfinite(bank.logw[0]).sum() <= 5
        assert abs(w.sum() - 1.0) < 1e-9


def test_bad_input_is_rejected() -> None:
    bank = ModeBank(2, 4, Q)
    bank.start([0, 1], [1.0, 1.0], np.stack([TAG, TAG]), np.stack([np.eye(3) * 1e-4] * 2), 0.05)
    cols = np.tile(np.arange(4), (2, 1))
    d = np.zeros((2, 3))
    with pytest.raises(InputError):
        bank.update([0, 0], [2.0, 2.0], cols, ANCHORS[cols], d, np.ones((2, 3), bool), 0.05)
    with pytest.raises(InputError):
        bank.update([0], [0.5], cols[:1], ANCHORS[None], d[:1], np.ones((1, 3), bool), 0.05)
