"""Tightly coupled TDOA tracker on small synthetic tracks in a 5 x 3 x 3 m room."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import LAB_4
from roadtwin.errors import InputError
from roadtwin.geometry.gating import TdoaOutlierGate
from roadtwin.geometry.tight import TdoaTracker, initial_covariance, initial_state

RING = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])  # A-B, B-C, C-D, D-A
SIGMA_TOA_M = 0.05
PAIR_VAR_M2 = 2 * SIGMA_TOA_M**2  # two independent TOA errors per pair
PAIR_RATE_HZ = 40.0
DURATION_S = 10.0
SETTLE_S = 2.0  # RMSE is taken after the filter converged
START_M = np.array([1.0, 1.0, 1.0])
VELOCITY_MPS = np.array([0.3, 0.1, 0.0])
INIT_ERROR_M = np.array([0.3, -0.2, 0.2])
NLOS_WINDOWS_S = ((2.0, 4.0), (6.0, 8.5))
NLOS_BIAS_RANGE_M = (0.3, 1.0)
#: the robust filter's RMSE must be below this fraction of the plain EKF's under NLOS pairs
MAX_NLOS_RATIO = 0.5
SEEDS = (0, 1, 2)


def truth_at(t: np.ndarray) -> np.ndarray:
    return START_M + t[:, None] * VELOCITY_MPS


def tdoa(pos: np.ndarray, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    """d = |p - b| - |p - a| (the DESIGN.md contract), computed independently of tdoa.py."""
    return np.linalg.norm(pos - LAB_4[ib], axis=-1) - np.linalg.norm(pos - LAB_4[ia], axis=-1)


def async_ring(seed: int, nlos: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One pair per instant in ring order; with `nlos`, pairs B-C get +0.3..1 m in windows."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(DURATION_S * PAIR_RATE_HZ)) / PAIR_RATE_HZ
    k = np.arange(t.size)
    ia, ib = RING[k % 4, 0], RING[k % 4, 1]
    d = tdoa(truth_at(t), ia, ib) + np.sqrt(PAIR_VAR_M2) * rng.standard_normal(t.size)
    if nlos:
        on = np.zeros(t.size, bool)
        for lo, hi in NLOS_WINDOWS_S:
            on |= (t > lo) & (t < hi)
        d += np.where(on & (ia == 1), rng.uniform(*NLOS_BIAS_RANGE_M, t.size), 0.0)
    return t, ia, ib, d


def new_tracker(n_tags: int = 1, **kw: object) -> TdoaTracker:
    x0 = initial_state(np.broadcast_to(START_M + INIT_ERROR_M, (n_tags, 3)))
    return TdoaTracker(x0, initial_covariance(n_tags, 0.5, 0.5), t0_s=0.0, **kw)


def run_async(tracker: TdoaTracker, t: np.ndarray, ia: np.ndarray, ib: np.ndarray,
              d: np.ndarray) -> float:  # fmt: skip
    est = np.empty((t.size, 3))
    for k in range(t.size):
        tracker.predict_to(t[k])
        tracker.update_pairs([0], LAB_4[ia[k]][None], LAB_4[ib[k]][None], [d[k]],
                             [PAIR_VAR_M2])  # fmt: skip
        est[k] = tracker.position[0]
    err = np.linalg.norm(est - truth_at(t), axis=1)
    return float(np.sqrt(np.mean(err[t > SETTLE_S] ** 2)))


@pytest.mark.parametrize("robust", [False, True])
def test_async_ring_pairs_converge_to_a_few_cm(robust: bool) -> None:
    rmse = [run_async(new_tracker(robust=robust), *async_ring(s, nlos=False)) for s in SEEDS]
    print(f"async ring LOS robust={robust}: RMSE {np.round(rmse, 4)} m")
    assert max(rmse) < 0.07


def test_robust_beats_ekf_with_nlos_pairs() -> None:
    no_stat_gate = {"nis_threshold": np.inf}  # physical gate only: the filter does the work
    ratios, gated = [], []
    for s in SEEDS:
        data = async_ring(s, nlos=True)
        ekf = run_async(new_tracker(robust=False, gate=TdoaOutlierGate(1, **no_stat_gate)), *data)
        mc = run_async(new_tracker(robust=True, gate=TdoaOutlierGate(1, **no_stat_gate)), *data)
        ratios.append(mc / ekf)
        ekf_g = run_async(new_tracker(robust=False), *data)
        mc_g = run_async(new_tracker(robust=True), *data)
        gated.append((ekf_g, mc_g))
    print(f"NLOS pairs, MC-EKF/EKF RMSE ratio (no NIS gate): {np.round(ratios, 3)}")
    print(f"NLOS pairs, with the default NIS gate (EKF, MC-EKF) RMSE m: {np.round(gated, 3)}")
    assert max(ratios) < MAX_NLOS_RATIO
    # with the NIS gate both are protected; the robust filter must not be worse
    assert sum(g[1] for g in gated) <= 1.1 * sum(g[0] for g in gated)


def frames(seed: int, rate_hz: float, subsets: list[list[int]]) -> list[tuple]:
    """Synchronous frames (t, anchor ids, tdoa) cycling through anchor subsets; id 0 = ref."""
    rng = np.random.default_rng(seed)
    out = []
    for k, t in enumerate(np.arange(int(DURATION_S * rate_hz)) / rate_hz):
        ids = np.array(subsets[k % len(subsets)])
        p = truth_at(np.array([t]))[0]
        toa = np.linalg.norm(p - LAB_4[ids], axis=1) + SIGMA_TOA_M * rng.standard_normal(ids.size)
        out.append((t, ids, toa[1:] - toa[0]))
    return out


def test_frames_with_only_two_tdoas_keep_the_track() -> None:
    subsets = [[0, 1, 2], [1, 2, 3], [2, 3, 0], [3, 0, 1]]  # 3 anchors heard -> 2 TDOAs
    for seed in SEEDS:
        tr = new_tracker(robust=True)
        errs = []
        for t, ids, d in frames(seed, 10.0, subsets):
            tr.predict_to(t)
            # pad to 4 anchors with a `valid` mask, as a mixed batch of blinks would be
            anc = np.zeros((1, 4, 3))
            anc[0, :3] = LAB_4[ids]
            dd = np.full((1, 3), np.nan)
            dd[0, :2] = d
            ok = tr.update_frame([0], anc, dd, SIGMA_TOA_M, valid=[[True, True, False]])
            assert not ok[0, 2]
            errs.append(np.linalg.norm(tr.position[0] - truth_at(np.array([t]))[0]))
        errs = np.array(errs)
        rmse = np.sqrt(np.mean(errs[20:] ** 2))
        print(f"2-TDOA frames at 10 Hz: RMSE {rmse:.4f} m")
        assert rmse < 0.1
        assert tr.gate.rejected["non_finite"][0] == 0  # padding is not counted as rejected


def test_full_frames_batched_tags_equal_single_runs() -> None:
    subsets = [[0, 1, 2, 3]]
    data = [frames(seed, 10.0, subsets) for seed in SEEDS]
    T = len(SEEDS)
    batched = new_tracker(T, robust=True)
    singles = [new_tracker(1, robust=True) for _ in range(T)]
    for k in range(len(data[0])):
        t = data[0][k][0]
        anc = np.stack([LAB_4[d[k][1]] for d in data])
        dd = np.stack([d[k][2] for d in data])
        batched.predict_to(t)
        batched.update_frame(np.arange(T), anc, dd, SIGMA_TOA_M)
        for i, s in enumerate(singles):
            s.predict_to(t)
            s.update_frame([0], anc[i : i + 1], dd[i : i + 1], SIGMA_TOA_M)
            np.testing.assert_allclose(batched.x[i], s.x[0], rtol=0, atol=1e-10)
    err = np.linalg.norm(batched.position - truth_at(np.array([data[0][-1][0]])), axis=1)
    assert np.all(err < 0.1)


def test_single_pair_blinks_and_mixed_tags_in_one_call() -> None:
    """1-TDOA updates for two tags at once (a tag may appear twice: applied jointly)."""
    tr = new_tracker(2, robust=False)
    rng = np.random.default_rng(7)
    for k in range(1, 401):
        t = k / PAIR_RATE_HZ
        tr.predict_to(t)
        pairs = np.array([RING[k % 4], RING[(k + 1) % 4], RING[(k + 2) % 4]])
        tags = np.array([0, 1, 1])  # tag 0: one TDOA, tag 1: two TDOAs
        p = truth_at(np.array([t]))[0]
        d = tdoa(p, pairs[:, 0], pairs[:, 1]) + np.sqrt(PAIR_VAR_M2) * rng.standard_normal(3)
        tr.update_pairs(tags, LAB_4[pairs[:, 0]], LAB_4[pairs[:, 1]], d, PAIR_VAR_M2)
    err = np.linalg.norm(tr.position - truth_at(np.array([10.0])), axis=1)
    assert np.all(err < 0.1)
    np.testing.assert_allclose(tr.x[:, 3:], np.broadcast_to(VELOCITY_MPS, (2, 3)), atol=0.1)


def test_physical_gate_runs_before_update_and_time_checks() -> None:
    tr = new_tracker(robust=True)
    tr.predict_to(0.1)
    x_before = tr.x.copy()
    sep_ab = np.linalg.norm(LAB_4[1] - LAB_4[0])
    ok = tr.update_pairs([0], LAB_4[[0]], LAB_4[[1]], [sep_ab + 1.0], [PAIR_VAR_M2])
    assert not ok[0]
    np.testing.assert_array_equal(tr.x, x_before)
    assert tr.gate.rejected["physical"][0] == 1
    ok = tr.update_pairs([0], LAB_4[[0]], LAB_4[[1]], [np.nan], [PAIR_VAR_M2])
    assert not ok[0] and tr.gate.rejected["non_finite"][0] == 1
    with pytest.raises(InputError):
        tr.predict_to(0.05)  # backwards in time
    with pytest.raises(InputError):
        tr.update_pairs([3], LAB_4[[0]], LAB_4[[1]], [0.0], [PAIR_VAR_M2])


@pytest.mark.parametrize("robust", [False, True])
def test_window_of_pairs_is_motion_compensated(robust: bool) -> None:
    # 8 noise-free ring pairs taken over 0.2 s by a tag moving at 1.5 m/s, applied jointly at the
    # window's end: with tau the model sees each pair where the tag was, so a true state has zero
    # innovation and stays put; without tau the same pairs pull it (the tag moved 0.3 m)
    vel = np.array([1.5, 0.0, 0.0])
    t_pair = np.linspace(0.0, 0.2, 8)
    t_end = t_pair[-1]
    pos_at = START_M + t_pair[:, None] * vel
    ia, ib = RING[np.arange(8) % 4, 0], RING[np.arange(8) % 4, 1]
    d = tdoa(pos_at, ia, ib)
    x_true = np.concatenate([START_M + t_end * vel, vel])
    moved = {}
    for with_tau in (True, False):
        trk = TdoaTracker(x_true, initial_covariance(1, 0.2, 0.5), t_end, robust=robust)
        tau = t_end - t_pair if with_tau else None
        ok = trk.update_pairs(np.zeros(8, int), LAB_4[ia], LAB_4[ib], d, PAIR_VAR_M2, tau)
        assert ok.all()
        moved[with_tau] = float(np.linalg.norm(trk.x[0, :3] - x_true[:3]))
    assert moved[True] < 1e-9
    assert moved[False] > 0.02
