"""Maximum correntropy Kalman filter: KF limit, robustness to outliers, finiteness, batching."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter as FilterpyKF

from roadtwin.errors import GeometryError
from roadtwin.geometry.kalman import KalmanFilter, cv_process_noise, cv_transition, kf_update
from roadtwin.geometry.mckf import (
    DEFAULT_MAX_ITER,
    DEFAULT_WEIGHT_FLOOR,
    MaximumCorrentropyKalmanFilter,
    mckf_update,
)

DT = 0.1
ACCEL_PSD = 0.05
MEAS_SIGMA = 0.1
N_STEPS = 200
HUGE_SIGMA = 1e8
OUTLIER_FRACTION = 0.05
OUTLIER_JUMP_M = 3.0
ROBUST_SIGMA = 2.0
#: the MCKF RMSE must be below this fraction of the KF RMSE under 5 % gross outliers
MAX_RMSE_RATIO = 0.35


def h_pos() -> np.ndarray:
    return np.hstack([np.eye(3), np.zeros((3, 3))])


def make_cv_data(
    seed: int, n_steps: int = N_STEPS, outliers: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Truth (N, 6) of a 3-D constant-velocity target driven by Q, and position fixes (N, 3);
    with `outliers`, 5 % of the fixes get a +/- 3 m jump on every axis."""
    rng = np.random.default_rng(seed)
    F = cv_transition(DT)
    L = np.linalg.cholesky(cv_process_noise(DT, ACCEL_PSD))
    x = np.array([1.0, 2.0, 0.5, 0.4, -0.2, 0.05])
    truth = np.empty((n_steps, 6))
    for k in range(n_steps):
        x = F @ x + L @ rng.standard_normal(6)
        truth[k] = x
    z = truth[:, :3] + MEAS_SIGMA * rng.standard_normal((n_steps, 3))
    if outliers:
        hit = rng.random(n_steps) < OUTLIER_FRACTION
        z[hit] += OUTLIER_JUMP_M * rng.choice([-1.0, 1.0], size=(hit.sum(), 3))
    return truth, z


def make_filter(cls: type, x0: np.ndarray, P0: np.ndarray, **kw: float) -> KalmanFilter:
    return cls(
        x0,
        P0,
        cv_transition(DT),
        cv_process_noise(DT, ACCEL_PSD),
        h_pos(),
        MEAS_SIGMA**2 * np.eye(3),
        **kw,
    )


def run(filt: KalmanFilter, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    xs, Ps = [], []
    for zk in z:
        filt.predict()
        filt.update(zk)
        xs.append(filt.x[0].copy())
        Ps.append(filt.P[0].copy())
    return np.array(xs), np.array(Ps)


def test_huge_sigma_equals_filterpy() -> None:
    _, z = make_cv_data(seed=11)
    x0 = np.zeros(6)
    P0 = np.diag([4.0, 4.0, 4.0, 1.0, 1.0, 1.0])
    ref = FilterpyKF(dim_x=6, dim_z=3)
    ref.x, ref.P = x0.copy()[:, None], P0.copy()
    ref.F, ref.Q = cv_transition(DT), cv_process_noise(DT, ACCEL_PSD)
    ref.H, ref.R = h_pos(), MEAS_SIGMA**2 * np.eye(3)
    mckf = make_filter(MaximumCorrentropyKalmanFilter, x0, P0, sigma=HUGE_SIGMA)
    for zk in z:
        ref.predict()
        ref.update(zk[:, None])
        mckf.predict()
        mckf.update(zk)
        np.testing.assert_allclose(mckf.x[0], ref.x[:, 0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(mckf.P[0], ref.P, rtol=0, atol=1e-9)
        np.testing.assert_allclose(mckf.K[0], ref.K, rtol=0, atol=1e-9)
        assert np.all(mckf.weights > 1 - 1e-12)


def test_mckf_beats_kf_with_gross_outliers() -> None:
    ratios = []
    for seed in (21, 22, 23):
        truth, z = make_cv_data(seed=seed, outliers=True)
        x0, P0 = truth[0], np.eye(6) * 0.1
        xs_kf, _ = run(make_filter(KalmanFilter, x0, P0), z)
        xs_mc, _ = run(make_filter(MaximumCorrentropyKalmanFilter, x0, P0, sigma=ROBUST_SIGMA), z)
        rmse_kf = np.sqrt(np.mean(np.sum((xs_kf[:, :3] - truth[:, :3]) ** 2, axis=1)))
        rmse_mc = np.sqrt(np.mean(np.sum((xs_mc[:, :3] - truth[:, :3]) ** 2, axis=1)))
        ratios.append(rmse_mc / rmse_kf)
    print(f"MCKF/KF position RMSE ratio, 5% +/-3 m outliers, sigma={ROBUST_SIGMA}: {ratios}")
    assert max(ratios) < MAX_RMSE_RATIO


def test_mckf_close_to_kf_on_gaussian_data() -> None:
    """Without outliers the robust filter loses little (kernel weights ~1 for 1-2 sigma)."""
    truth, z = make_cv_data(seed=31)
    x0, P0 = truth[0], np.eye(6) * 0.1
    xs_kf, _ = run(make_filter(KalmanFilter, x0, P0), z)
    xs_mc, _ = run(make_filter(MaximumCorrentropyKalmanFilter, x0, P0, sigma=ROBUST_SIGMA), z)
    rmse_kf = np.sqrt(np.mean(np.sum((xs_kf[:, :3] - truth[:, :3]) ** 2, axis=1)))
    rmse_mc = np.sqrt(np.mean(np.sum((xs_mc[:, :3] - truth[:, :3]) ** 2, axis=1)))
    assert rmse_mc < 1.25 * rmse_kf


def test_enormous_outlier_stays_finite_and_is_ignored() -> None:
    x = np.array([[1.0, 2.0, 0.5, 0.1, 0.0, 0.0]])
    P = (np.eye(6) * 0.05)[None]
    z = np.array([[1e6, 2.0, 0.5]])
    res = mckf_update(x, P, z, h_pos(), MEAS_SIGMA**2 * np.eye(3), sigma=ROBUST_SIGMA)
    for a in (res.x, res.P, res.K, res.weights):
        assert np.all(np.isfinite(a))
    assert res.weights[0, 6] == DEFAULT_WEIGHT_FLOOR  # the outlier sample hit the floor
    assert np.max(np.abs(res.x - x)) < 1e-3  # a 1e6 m jump moves the state by < 1 mm
    np.testing.assert_allclose(res.P, np.swapaxes(res.P, -1, -2), atol=0)
    assert np.all(np.linalg.eigvalsh(res.P[0]) > 0)
    # the plain KF would follow it
    kf = kf_update(x, P, z, h_pos(), MEAS_SIGMA**2 * np.eye(3))
    assert kf.x[0, 0] > 1e5


def test_fixed_point_satisfies_weighted_least_squares_eq17() -> None:
    """At convergence x = (W^T C W)^-1 W^T C d with C the kernel weights at x (paper eq. 17)."""
    rng = np.random.default_rng(5)
    n, m = 6, 3
    A = rng.standard_normal((n, n))
    P = (A @ A.T + n * np.eye(n)) * 1e-3  # a confident prior: the residual cannot be absorbed
    R = np.diag([0.02, 0.05, 0.03])
    H = rng.standard_normal((m, n))
    x_prior = rng.standard_normal(n)
    z = H @ x_prior + np.array([0.1, 2.0, -0.05])  # one large residual
    res = mckf_update(x_prior[None], P[None], z[None], H, R, sigma=3.0, eps=1e-13, max_iter=500)
    B = np.zeros((n + m, n + m))
    B[:n, :n] = np.linalg.cholesky(P)
    B[n:, n:] = np.linalg.cholesky(R)
    d = np.linalg.solve(B, np.concatenate([x_prior, z]))  # eq. 13
    W = np.linalg.solve(B, np.vstack([np.eye(n), H]))
    x = res.x[0]
    C = np.diag(np.exp(-((d - W @ x) ** 2) / (2 * 3.0**2)))  # eq. 17 weights at x
    x_wls = np.linalg.solve(W.T @ C @ W, W.T @ C @ d)
    np.testing.assert_allclose(x, x_wls, atol=1e-9)
    assert 1 < res.n_iter[0] < 500
    assert res.weights[0, n + 1] < 0.9  # the large residual is down-weighted


def test_zero_state_guard_and_argument_errors() -> None:
    x = np.zeros((1, 6))
    P = np.eye(6)[None]
    res = mckf_update(x, P, np.zeros((1, 3)), h_pos(), np.eye(3), sigma=1.0)
    np.testing.assert_array_equal(res.x, 0.0)
    assert res.n_iter[0] == 1
    with pytest.raises(GeometryError):
        mckf_update(x, P, np.zeros((1, 3)), h_pos(), np.eye(3), sigma=0.0)
    with pytest.raises(GeometryError):
        mckf_update(x, -P, np.zeros((1, 3)), h_pos(), np.eye(3))


def test_batched_50_tags_equal_separate_runs() -> None:
    T, steps = 50, 40
    data = [make_cv_data(seed=100 + i, n_steps=steps, outliers=True) for i in range(T)]
    x0 = np.stack([d[0][0] for d in data])
    P0 = np.eye(6) * 0.1
    sig = np.linspace(1.5, 4.0, T)  # per-tag sigma exercises the per-tag path too
    batched = make_filter(MaximumCorrentropyKalmanFilter, x0, P0, sigma=sig)
    singles = [
        make_filter(MaximumCorrentropyKalmanFilter, x0[i], P0, sigma=sig[i]) for i in range(T)
    ]
    for k in range(steps):
        batched.predict()
        batched.update(np.stack([d[1][k] for d in data]))
        for i, f in enumerate(singles):
            f.predict()
            f.update(data[i][1][k])
            np.testing.assert_allclose(batched.x[i], f.x[0], rtol=0, atol=1e-12)
            np.testing.assert_allclose(batched.P[i], f.P[0], rtol=0, atol=1e-12)
            assert batched.n_iter[i] == f.n_iter[0]
    assert batched.weights.shape == (T, 9)


@pytest.mark.parametrize("start", ["prior", "huber"])
def test_a_prior_kept_whole_is_solved_in_information_form_with_the_same_answer(start) -> None:
    """prior_weight_floor=1 (the machine pose filter's robust solve) iterates in information
    form (n x n solves); it reaches the fixed point of the general m x m iteration, with the
    same gain and weights, within the iteration's own threshold (eq. 20)."""
    import dataclasses

    from roadtwin.geometry import mckf as mk

    rng = np.random.default_rng(3)
    general = mk._fixed_point

    def general_path(pb, x0, stage):  # a floor just below 1: the m x m iteration
        return general(dataclasses.replace(pb, prior_weight_floor=1.0 - 1e-15), x0, stage)

    compared = 0
    for _ in range(40):
        T, n, m = 2, int(rng.integers(2, 17)), int(rng.integers(3, 40))
        x = rng.normal(size=(T, n))
        A = rng.normal(size=(T, n, n))
        P = A @ A.transpose(0, 2, 1) / n + 0.5 * np.eye(n)
        H = rng.normal(size=(T, m, n))
        R = np.eye(m) * rng.uniform(0.5, 2.0, size=(T, m, 1))
        z = np.einsum("tij,tj->ti", H, x) + rng.normal(size=(T, m))
        z[:, 0] += 25.0  # one gross outlier per tag
        fast = mckf_update(x, P, z, H, R, 2.0, start=start, prior_weight_floor=1.0)
        mk._fixed_point = general_path
        try:
            ref = mckf_update(x, P, z, H, R, 2.0, start=start, prior_weight_floor=1.0)
        finally:
            mk._fixed_point = general
        assert np.all(fast.weights[:, :n] == 1.0)  # the prior kept whole
        # compared where both reached a fixed point (a tag can oscillate to the cap in both)
        ok = (fast.n_iter < DEFAULT_MAX_ITER) & (ref.n_iter < DEFAULT_MAX_ITER)
        compared += int(ok.sum())
        f, r = (np.asarray(v)[ok] for v in (fast.x, ref.x))
        assert np.allclose(f, r, atol=1e-5 * (1.0 + np.abs(r).max(initial=0.0)))
        for a, b in ((fast.P, ref.P), (fast.K, ref.K)):
            assert np.allclose(a[ok], b[ok], atol=1e-5 * (1.0 + np.abs(b[ok]).max(initial=0.0)))
        assert np.allclose(fast.weights[ok], ref.weights[ok], atol=1e-5)
    assert compared >= 60  # of 80 tags
