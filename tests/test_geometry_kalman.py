"""Kalman filter core: constant-velocity model, pure functions, class, and filterpy agreement."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from filterpy.kalman import KalmanFilter as FilterpyKF

from roadtwin.errors import GeometryError
from roadtwin.geometry.kalman import (
    KalmanFilter,
    cv_process_noise,
    cv_transition,
    kf_predict,
    kf_update,
)

DT = 0.1
ACCEL_PSD = 0.05
MEAS_SIGMA = 0.1
N_STEPS = 200


def make_cv_data(seed: int, n_steps: int = N_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """Truth (N, 6) of a 3-D constant-velocity target driven by Q, and position fixes (N, 3)."""
    rng = np.random.default_rng(seed)
    F = cv_transition(DT)
    L = np.linalg.cholesky(cv_process_noise(DT, ACCEL_PSD))
    x = np.array([1.0, 2.0, 0.5, 0.4, -0.2, 0.05])
    truth = np.empty((n_steps, 6))
    for k in range(n_steps):
        x = F @ x + L @ rng.standard_normal(6)
        truth[k] = x
    z = truth[:, :3] + MEAS_SIGMA * rng.standard_normal((n_steps, 3))
    return truth, z


def h_pos() -> np.ndarray:
    return np.hstack([np.eye(3), np.zeros((3, 3))])


def test_cv_transition_scalar_and_array() -> None:
    F = cv_transition(0.5)
    assert F.shape == (6, 6)
    x = np.array([1.0, 2.0, 3.0, 0.2, -0.4, 1.0])
    np.testing.assert_allclose(F @ x, [1.1, 1.8, 3.5, 0.2, -0.4, 1.0])
    Fs = cv_transition(np.array([0.0, 0.5, 2.0]))
    assert Fs.shape == (3, 6, 6)
    np.testing.assert_array_equal(Fs[0], np.eye(6))
    np.testing.assert_array_equal(Fs[1], F)
    assert cv_transition(1.0, dim=2).shape == (4, 4)


def test_cv_process_noise_matches_van_loan_integral() -> None:
    """Q = int_0^dt e^{A s} G q G^T e^{A^T s} ds, computed independently by Van Loan's method."""
    dt, q = 0.37, 0.8
    A = np.zeros((6, 6))
    A[:3, 3:] = np.eye(3)  # p' = v
    G = np.vstack([np.zeros((3, 3)), np.eye(3)])  # white acceleration drives v
    M = np.zeros((12, 12))
    M[:6, :6] = -A
    M[:6, 6:] = G @ G.T * q
    M[6:, 6:] = A.T
    E = scipy.linalg.expm(M * dt)
    Phi = E[6:, 6:].T
    Q_ref = Phi @ E[:6, 6:]
    np.testing.assert_allclose(cv_process_noise(dt, q), Q_ref, atol=1e-14)
    np.testing.assert_allclose(Phi, cv_transition(dt), atol=1e-14)
    Qs = cv_process_noise(np.array([dt, 2 * dt]), np.array([q, q]))
    assert Qs.shape == (2, 6, 6)
    np.testing.assert_allclose(Qs[0], Q_ref, atol=1e-14)


def run_filterpy(z: np.ndarray, x0: np.ndarray, P0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    kf = FilterpyKF(dim_x=6, dim_z=3)
    kf.x = x0.copy()[:, None]
    kf.P = P0.copy()
    kf.F = cv_transition(DT)
    kf.Q = cv_process_noise(DT, ACCEL_PSD)
    kf.H = h_pos()
    kf.R = MEAS_SIGMA**2 * np.eye(3)
    xs, Ps = [], []
    for zk in z:
        kf.predict()
        kf.update(zk[:, None])
        xs.append(kf.x[:, 0].copy())
        Ps.append(kf.P.copy())
    return np.array(xs), np.array(Ps)


def test_kalman_filter_equals_filterpy() -> None:
    _, z = make_cv_data(seed=1)
    x0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    P0 = np.diag([4.0, 4.0, 4.0, 1.0, 1.0, 1.0])
    xs_ref, Ps_ref = run_filterpy(z, x0, P0)
    kf = KalmanFilter(
        x0,
        P0,
        cv_transition(DT),
        cv_process_noise(DT, ACCEL_PSD),
        h_pos(),
        MEAS_SIGMA**2 * np.eye(3),
    )
    for k, zk in enumerate(z):
        kf.predict()
        kf.update(zk)
        np.testing.assert_allclose(kf.x[0], xs_ref[k], rtol=0, atol=1e-9)
        np.testing.assert_allclose(kf.P[0], Ps_ref[k], rtol=0, atol=1e-9)


def test_pure_functions_agree_with_class_and_filter_is_consistent() -> None:
    truth, z = make_cv_data(seed=2)
    F, Q, H, R = (
        cv_transition(DT),
        cv_process_noise(DT, ACCEL_PSD),
        h_pos(),
        MEAS_SIGMA**2 * np.eye(3),
    )
    x = truth[:1].copy()
    P = np.diag([0.1, 0.1, 0.1, 0.1, 0.1, 0.1])[None]
    kf = KalmanFilter(x[0], P[0], F, Q, H, R)
    nis = []
    for zk in z:
        x, P = kf_predict(x, P, F, Q)
        res = kf_update(x, P, zk[None], H, R)
        x, P = res.x, res.P
        kf.predict()
        np.testing.assert_allclose(kf.x_prior, res.x - np.einsum("tij,tj->ti", res.K, res.y))
        kf.update(zk)
        np.testing.assert_allclose(kf.x, x, atol=1e-12)
        np.testing.assert_allclose(kf.P, P, atol=1e-12)
        np.testing.assert_allclose(kf.y, res.y, atol=1e-12)
        np.testing.assert_allclose(kf.mahalanobis, np.sqrt(res.nis))
        assert np.allclose(P, np.swapaxes(P, -1, -2), atol=0)  # exactly symmetric
        nis.append(res.nis[0])
    # NIS is chi^2 with 3 dof when the filter matches the data: mean 3, std of the mean ~0.17
    assert 2.4 < np.mean(nis[20:]) < 3.6
    # log-likelihood is the Gaussian density of y under S
    y, S = res.y[0], res.S[0]
    ref = -0.5 * (y @ np.linalg.solve(S, y) + np.log(np.linalg.det(S)) + 3 * np.log(2 * np.pi))
    assert res.log_likelihood[0] == pytest.approx(ref, rel=1e-12)


def test_batched_tags_and_active_mask() -> None:
    truth_a, z_a = make_cv_data(seed=3, n_steps=30)
    truth_b, z_b = make_cv_data(seed=4, n_steps=30)
    F, Q, H, R = (
        cv_transition(DT),
        cv_process_noise(DT, ACCEL_PSD),
        h_pos(),
        MEAS_SIGMA**2 * np.eye(3),
    )
    P0 = np.eye(6)
    both = KalmanFilter(np.stack([truth_a[0], truth_b[0]]), P0, F, Q, H, R)
    single_a = KalmanFilter(truth_a[0], P0, F, Q, H, R)
    single_b = KalmanFilter(truth_b[0], P0, F, Q, H, R)
    for k in range(30):
        both.predict()
        single_a.predict()
        single_b.predict()
        b_has = k % 3 == 0  # tag b is measured every third step only
        both.update(np.stack([z_a[k], z_b[k]]), active=[True, b_has])
        single_a.update(z_a[k])
        if b_has:
            single_b.update(z_b[k])
        else:
            assert np.isnan(both.nis[1])
            np.testing.assert_array_equal(both.x[1], both.x_prior[1])
        np.testing.assert_allclose(both.x[0], single_a.x[0], atol=1e-12)
        np.testing.assert_allclose(both.x[1], single_b.x[0], atol=1e-12)
        np.testing.assert_allclose(both.P[1], single_b.P[0], atol=1e-12)


def test_per_tag_matrices_and_shape_errors() -> None:
    dt = np.array([0.1, 0.5])
    x = np.zeros((2, 6))
    x[:, 3] = 1.0
    P = np.broadcast_to(np.eye(6), (2, 6, 6))
    xp, Pp = kf_predict(x, P, cv_transition(dt), cv_process_noise(dt, 1.0))
    np.testing.assert_allclose(xp[:, 0], [0.1, 0.5])
    assert Pp[1, 0, 0] > Pp[0, 0, 0]
    with pytest.raises(GeometryError):
        kf_predict(np.zeros(6), np.eye(6), np.eye(6), np.eye(6))
    with pytest.raises(GeometryError):
        kf_update(x, P, np.zeros((2, 3)), np.zeros((3, 5)), np.eye(3))
    with pytest.raises(GeometryError):
        KalmanFilter(np.zeros(6), np.eye(6)).predict()
