"""Pose core: Euler <-> rotation, weighted rigid fit, the paper's eq. 22-23."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roadtwin.errors import GeometryError
from roadtwin.geometry.pose import (
    euler_from_rotation,
    flag_bad_tags,
    pose_small_angle,
    rigid_fit,
    rotation_from_euler,
)

BODY = np.array([[-0.75, 0.75, 0.35], [0.75, 0.75, 0.35], [-0.75, -0.75, 0.35]])  # E, F, G
BODY5 = np.vstack([BODY, [[0.75, -0.75, 0.35], [0.0, 0.0, 1.2]]])


def _world(body: np.ndarray, h: float, p: float, r: float, t: np.ndarray) -> np.ndarray:
    R = rotation_from_euler(h, p, r)
    return body @ R.T + t


def test_rotation_conventions() -> None:
    # heading 90: body +x points to world +y (counter-clockwise from +x seen from above)
    np.testing.assert_allclose(rotation_from_euler(90, 0, 0) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # pitch 90 nose up: body +x points to world +z
    np.testing.assert_allclose(rotation_from_euler(0, 90, 0) @ [1, 0, 0], [0, 0, 1], atol=1e-15)
    # roll 90 about +x: body +y (left) goes to world +z
    np.testing.assert_allclose(rotation_from_euler(0, 0, 90) @ [0, 1, 0], [0, 0, 1], atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-179.9, 179.9),
    st.floats(-89.0, 89.0),
    st.floats(-179.9, 179.9),
)
def test_euler_round_trip(h: float, p: float, r: float) -> None:
    R = rotation_from_euler(h, p, r)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    h2, p2, r2 = euler_from_rotation(R)
    np.testing.assert_allclose([h2, p2, r2], [h, p, r], atol=1e-7)


@pytest.mark.parametrize("pitch", [90.0, -90.0, 90.0 - 1e-12, -90.0 + 1e-12])
def test_gimbal_lock_gives_finite_angles_and_same_rotation(pitch: float) -> None:
    R = rotation_from_euler(30.0, pitch, 20.0)
    angles = euler_from_rotation(R)
    assert np.all(np.isfinite(angles))
    np.testing.assert_allclose(rotation_from_euler(*angles), R, atol=1e-9)


def test_euler_batched_shapes() -> None:
    rng = np.random.default_rng(3)
    h, p, r = rng.uniform(-80, 80, (3, 4, 5))
    R = rotation_from_euler(h, p, r)
    assert R.shape == (4, 5, 3, 3)
    out = euler_from_rotation(R)
    assert all(a.shape == (4, 5) for a in out)
    np.testing.assert_allclose(out, [h, p, r], atol=1e-9)


def test_rigid_fit_exact_at_large_angles_where_small_angle_model_fails() -> None:
    t = np.array([2.0, 1.0, 0.7])
    w = _world(BODY, 60.0, 10.0, 5.0, t)
    fit = rigid_fit(w, BODY)
    assert fit.valid
    np.testing.assert_allclose(
        [fit.heading_deg, fit.pitch_deg, fit.roll_deg], [60, 10, 5], atol=1e-9
    )
    np.testing.assert_allclose(fit.t, t, atol=1e-9)
    assert fit.rms_m < 1e-9
    np.testing.assert_allclose(fit.R, rotation_from_euler(60, 10, 5), atol=1e-12)

    small = pose_small_angle(w[0], w[1], w[2], BODY)
    # Measured: eq. 22 puts the centre 1.07 m off (the offset l is not rotated), gamma is
    # asin(cos p sin r) = 4.924 deg instead of 5; heading and pitch come out exact.
    pos_err = np.linalg.norm(small.t - t)
    assert 1.0 < pos_err < 1.2
    assert 0.07 < abs(small.roll_deg - 5.0) < 0.09
    assert abs(small.heading_deg - 60.0) < 1e-9 and abs(small.pitch_deg - 10.0) < 1e-9
    assert small.rms_m > 0.5  # its own residual reveals the inconsistency


def test_small_angle_matches_truth_at_zero_heading_and_small_angles() -> None:
    # The paper's regime: heading ~0, angles of a few degrees, errors stay small.
    t = np.array([2.0, 1.0, 0.7])
    w = _world(BODY, -3.12, 2.13, -0.88, t)
    s = pose_small_angle(w[0], w[1], w[2], BODY)
    np.testing.assert_allclose([s.heading_deg, s.pitch_deg], [-3.12, 2.13], atol=1e-9)
    assert abs(s.roll_deg - -0.88) < 1e-3
    # eq. 22 error ~ |R b_F - b_F|: about 5 cm at these angles
    assert np.linalg.norm(s.t - t) < 0.07


def test_small_angle_formulas_literal() -> None:
    # Hand-made fixes, eq. 23 evaluated by hand.
    E = np.array([0.0, 0.0, 0.0])
    F = np.array([1.5, 0.1, 0.05])
    G = np.array([0.0, -1.5, -0.02])
    s = pose_small_angle(E, F, G, BODY)
    assert np.isclose(s.heading_deg, np.degrees(np.arctan(0.1 / 1.5)))
    assert np.isclose(s.pitch_deg, np.degrees(np.arctan(0.05 / np.hypot(1.5, 0.1))))
    assert np.isclose(s.roll_deg, np.degrees(np.arctan(0.02 / 1.5)))
    np.testing.assert_allclose(s.t, F - BODY[1])  # eq. 22


def test_small_angle_rejects_other_layouts() -> None:
    with pytest.raises(GeometryError):
        pose_small_angle(np.zeros(3), np.ones(3), np.ones(3), BODY[[1, 0, 2]])


def test_one_corrupted_tag_raises_residual() -> None:
    t = np.array([3.0, 1.0, 0.7])
    w = _world(BODY5, 20.0, 3.0, -2.0, t)
    clean = rigid_fit(w, BODY5)
    assert not flag_bad_tags(clean, 0.01).any()
    bad = w.copy()
    bad[2] += [0.25, -0.3, 0.4]
    fit = rigid_fit(bad, BODY5)
    flags = flag_bad_tags(fit, 0.1)
    assert flags[2]
    assert np.argmax(fit.residual_m) == 2
    assert fit.rms_m > 0.1

    # With exactly 3 tags only changes of the inter-tag distances are visible: an in-plane error
    # raises the rms (culprit not identifiable), one normal to the tag plane is mostly absorbed
    # as a tilt (second order: measured ~1 cm rms for 30 cm).
    clean3 = _world(BODY, 20.0, 3.0, -2.0, t)
    R = rotation_from_euler(20.0, 3.0, -2.0)
    in_plane = clean3.copy()
    in_plane[0] += R @ [-0.3, 0.0, 0.0]  # lengthens E-F
    fit3 = rigid_fit(in_plane, BODY)
    assert fit3.rms_m > 0.08
    assert flag_bad_tags(fit3, 0.05).any()
    normal = clean3.copy()
    normal[0] += R @ [0.0, 0.0, 0.3]
    fit_n = rigid_fit(normal, BODY)
    assert 0.005 < fit_n.rms_m < 0.02


def test_missing_tags() -> None:
    t = np.array([3.0, 1.0, 0.7])
    w3 = _world(BODY, 10.0, 1.0, 1.0, t)
    w3[1] = np.nan
    fit3 = rigid_fit(w3, BODY)  # 3 tags, one missing: flagged, no exception
    assert not fit3.valid
    assert np.isnan(fit3.t).all() and np.isnan(fit3.heading_deg)
    assert flag_bad_tags(fit3, 0.1).all()

    w5 = _world(BODY5, 10.0, 1.0, 1.0, t)
    w5[1] = np.nan
    fit5 = rigid_fit(w5, BODY5)  # 5 tags, one missing: fit on the other 4
    assert fit5.valid
    np.testing.assert_allclose(fit5.t, t, atol=1e-9)
    assert np.isclose(fit5.heading_deg, 10.0)
    assert np.isnan(fit5.residual_m[1]) and flag_bad_tags(fit5, 0.1).tolist() == [
        False,
        True,
        False,
        False,
        False,
    ]


def test_collinear_tags_are_invalid() -> None:
    body = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]])
    w = _world(body, 5.0, 0.0, 0.0, np.zeros(3))
    w[3] = np.nan  # remaining three lie on a line
    assert not rigid_fit(w, body).valid


def test_weights_downweight_a_bad_tag() -> None:
    t = np.array([3.0, 1.0, 0.7])
    w = _world(BODY5, 20.0, 3.0, -2.0, t)
    w[4] += [0.0, 0.0, 0.5]
    plain = rigid_fit(w, BODY5)
    weighted = rigid_fit(w, BODY5, weights=[1, 1, 1, 1, 0])
    assert np.linalg.norm(plain.t - t) > 0.05
    np.testing.assert_allclose(weighted.t, t, atol=1e-9)
    assert not weighted.used[4] and np.isclose(weighted.residual_m[4], 0.5)


def test_reflection_is_corrected() -> None:
    # Mirror-image fixes of a planar layout: the best proper rotation still has det = +1.
    w = BODY5 * [1, -1, 1]
    fit = rigid_fit(w, BODY5)
    assert np.isclose(np.linalg.det(fit.R), 1.0)


def test_batched_fit_shapes_and_values() -> None:
    rng = np.random.default_rng(7)
    n = (6, 4)
    h, p, r = rng.uniform(-60, 60, (3, *n))
    t = rng.uniform(-5, 5, (*n, 3))
    R = rotation_from_euler(h, p, r)
    w = np.einsum("...ij,kj->...ki", R, BODY5) + t[..., None, :]
    w[0, 0, 2] = np.nan
    fit = rigid_fit(w, BODY5)
    assert fit.R.shape == (*n, 3, 3) and fit.t.shape == (*n, 3)
    assert fit.residual_m.shape == (*n, 5) and fit.rms_m.shape == n and fit.valid.all()
    np.testing.assert_allclose(fit.t, t, atol=1e-9)
    np.testing.assert_allclose(fit.heading_deg, h, atol=1e-9)
    np.testing.assert_allclose(fit.roll_deg, r, atol=1e-9)
    s = pose_small_angle(w[..., 0, :], w[..., 1, :], w[..., 2, :], BODY)
    assert s.t.shape == (*n, 3) and s.heading_deg.shape == n
    assert not s.valid[0, 0] and s.valid.sum() == 23


def test_bad_shapes_raise() -> None:
    with pytest.raises(GeometryError):
        rigid_fit(np.zeros((4, 3)), BODY)
    with pytest.raises(GeometryError):
        rigid_fit(np.zeros((3, 3)), BODY, weights=[1, -1, 1])


# ------------------------------------------------------------------ pose covariance


def _noisy_fits(cov: np.ndarray, n: int = 4000, seed: int = 3):
    from roadtwin.geometry.pose import rigid_fit, rotation_from_euler

    rng = np.random.default_rng(seed)
    body = np.array([[0.75, 0.0, 0.9], [-0.75, 0.6, 0.9], [-0.75, -0.6, 0.9]])
    R = rotation_from_euler(30.0, 5.0, -3.0)
    clean = body @ R.T + np.array([2.0, 1.5, 0.6])
    noise = rng.multivariate_normal(np.zeros(3), cov, size=(n, 3))
    return body, rigid_fit(clean + noise, body)


def test_pose_covariance_matches_the_spread_of_the_fit() -> None:
    """Isotropic, equal tag noise (the Kabsch fit's own weighting): the propagated 1-sigma of
    position and angles equals the Monte Carlo spread of the fit over 4000 noisy epochs."""
    from roadtwin.geometry.pose import pose_covariance

    cov = 0.05**2 * np.eye(3)
    body, fit = _noisy_fits(cov)
    sig_t, sig_a = pose_covariance(fit, body, np.broadcast_to(cov, (*fit.used.shape, 3, 3)))
    mc_t = fit.t.std(axis=0)
    mc_a = np.stack([fit.heading_deg, fit.pitch_deg, fit.roll_deg], axis=1).std(axis=0)
    # 4000 samples: the standard error of a standard deviation is ~1.1 %
    np.testing.assert_allclose(np.median(sig_t, axis=0), mc_t, rtol=0.05)
    np.testing.assert_allclose(np.median(sig_a, axis=0), mc_a, rtol=0.05)
    assert np.all(sig_a > 1.0)  # 5 cm over a 1.2-1.5 m triangle: degrees, as docs/accuracy says


def test_pose_covariance_is_nan_where_the_fit_is_not_and_never_raises() -> None:
    from roadtwin.geometry.pose import pose_covariance, rigid_fit

    body = np.array([[0.75, 0.0, 0.9], [-0.75, 0.6, 0.9], [-0.75, -0.6, 0.9]])
    world = np.stack([body, body.copy()])
    world[1, 2] = np.nan  # two tags only: no fit
    fit = rigid_fit(world, body)
    cov = np.broadcast_to(0.01 * np.eye(3), (2, 3, 3, 3)).copy()
    cov[0, 1] = 0.0  # a fix claiming zero variance: floored, still finite
    sig_t, sig_a = pose_covariance(fit, body, cov)
    assert np.all(np.isfinite(sig_t[0])) and np.all(np.isfinite(sig_a[0]))
    assert np.all(np.isnan(sig_t[1])) and np.all(np.isnan(sig_a[1]))
