"""Process noise learnt from the velocity corrections (roadtwin.geometry.motion)."""

from __future__ import annotations

import numpy as np

from roadtwin.geometry.kalman import cv_process_noise, cv_transition, kf_predict, kf_update
from roadtwin.geometry.motion import Q_MAX, Q_MIN, adapt_accel_psd

DT = 0.05
H = np.hstack([np.eye(3), np.zeros((3, 3))])
R = np.eye(3) * 0.05**2


def run(truth: np.ndarray, q0: float, seed: int = 0) -> float:
    """A CV Kalman filter on noisy positions of truth (N, 3), adapting q from q0."""
    rng = np.random.default_rng(seed)
    x = np.r_[truth[0], 0.0, 0.0, 0.0][None]
    P = np.eye(6)[None] * 0.1
    q = np.array([q0])
    for p in truth[1:]:
        x, P = kf_predict(x, P, cv_transition(DT), cv_process_noise(DT, q[0]))
        z = (p + 0.05 * rng.standard_normal(3))[None]
        res = kf_update(x, P, z, H, R)
        q = adapt_accel_psd(q, x[:, 3:], res.x[:, 3:], P[:, 3:, 3:], res.P[:, 3:, 3:])
        x, P = res.x, res.P
    return float(q[0])


def test_a_standing_tag_lowers_a_large_process_noise() -> None:
    q = run(np.zeros((1500, 3)), q0=1.0)
    assert q < 0.1


def test_a_manoeuvring_tag_raises_a_small_process_noise() -> None:
    t = np.arange(1500) * DT
    truth = np.stack([2.0 * np.sin(0.7 * t), 1.5 * np.cos(0.5 * t), 0 * t], axis=1)
    q = run(truth, q0=1e-3)
    assert q > 1e-2


def test_bounds_and_non_finite_rows() -> None:
    q = np.array([Q_MAX, Q_MIN, 0.5])
    v0 = np.zeros((3, 3))
    v1 = np.array([[100.0, 0, 0], [0, 0, 0], [np.nan, 0, 0]])
    P0 = np.broadcast_to(np.eye(3), (3, 3, 3))
    out = adapt_accel_psd(q, v0, v1, P0, 0.5 * P0)
    assert out[0] == Q_MAX and out[1] == Q_MIN and out[2] == 0.5
