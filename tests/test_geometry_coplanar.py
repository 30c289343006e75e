"""Anchors in one plane (issue 20): the plane solve (geometry.coplanar), the roadway choosing
the side, the mirror never returned, an honest covariance weak normal to the plane, collinear
anchors still refused, and the snapshot path of `roadtwin locate` and the live locator."""

from __future__ import annotations

import numpy as np
import pytest

from roadtwin.geometry.coplanar import (
    collinear,
    coplanar_seeds,
    coplanar_solve,
    roadway_excess,
    thickness,
)
from roadtwin.geometry.crlb import crlb_covariance
from roadtwin.geometry.roadway import Roadway
from roadtwin.geometry.tdoa import frame_covariance
from roadtwin.locator.snapshot import (
    SNAP_DEGENERATE,
    SNAP_OK,
    RoadwayGate,
    site_band,
    solve_snapshots,
)

ROAD = Roadway.straight([0.0, 0.0, 0.0], [40.0, 0.0, 0.0], 5.0, 3.5)
#: 10 roof anchors at one height, staggered across the section (the sim's roof_only layout).
ROOF = np.array([[x, 1.5 if i % 2 == 0 else -1.5, 3.45]
                 for i, x in enumerate(np.linspace(0.0, 40.0, 10))])  # fmt: skip


def _frames(tags: np.ndarray, anchors: np.ndarray, sigma: float, rng: np.random.Generator,
            m: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Frames of the m nearest anchors of each tag (nearest first = the reference)."""
    dist = np.linalg.norm(tags[:, None] - anchors[None], axis=2)
    a = anchors[np.argsort(dist, axis=1)[:, :m]]
    r = np.linalg.norm(tags[:, None] - a, axis=2) + rng.normal(0.0, sigma, (len(tags), m))
    return a, r[:, 1:] - r[:, :1]


def _tags(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.column_stack([rng.uniform(3, 37, n), rng.uniform(-2.2, 2.2, n),
                            rng.uniform(0.3, 2.5, n)])  # fmt: skip


def test_noise_free_frames_are_solved_exactly_on_the_roadway_side() -> None:
    rng = np.random.default_rng(3)
    tags = _tags(500, rng)
    a, d = _frames(tags, ROOF, 0.0, rng)
    res, excess = coplanar_solve(a, d, frame_covariance(0.05, 6), ROAD)
    np.testing.assert_allclose(res.pos, tags, atol=1e-6)
    assert np.all(excess == 0.0)


def test_seeds_are_mirror_images_through_the_plane() -> None:
    rng = np.random.default_rng(4)
    tags = _tags(50, rng)
    a, d = _frames(tags, ROOF, 0.0, rng)
    seeds = coplanar_seeds(a, d, frame_covariance(0.05, 6))
    # the plane is z = 3.45: one seed is the tag, the other its mirror above the roof
    np.testing.assert_allclose(seeds[:, :, :2], np.repeat(tags[:, None, :2], 2, axis=1),
                               atol=1e-6)  # fmt: skip
    z = np.sort(seeds[:, :, 2], axis=1)
    np.testing.assert_allclose(z[:, 0], tags[:, 2], atol=1e-6)
    np.testing.assert_allclose(z[:, 1], 2 * 3.45 - tags[:, 2], atol=1e-6)


def test_the_mirror_above_the_roof_is_never_returned() -> None:
    """Noisy frames of tags 0.3 - 2.5 m high: no fix lands above the roof plane's mirror side,
    with and without noise strong enough to push the plane-distance estimate through 0."""
    rng = np.random.default_rng(5)
    tags = _tags(3000, rng)
    for sigma in (0.02, 0.1, 0.3):
        a, d = _frames(tags, ROOF, sigma, rng)
        res, _ = coplanar_solve(a, d, frame_covariance(sigma, 6), ROAD)
        assert np.all(res.pos[:, 2] < 3.45), sigma
    # and through the snapshot path of `roadtwin locate` / the live locator
    a, d = _frames(tags, ROOF, 0.05, rng)
    pos, _, ok, _why = solve_snapshots(a, d, "chan-taylor", 0.05, band=site_band(ROOF, roadway=ROAD))
    assert ok.mean() > 0.9
    assert np.all(pos[ok, 2] < 3.45)


def test_covariance_is_honest_and_weak_normal_to_the_plane() -> None:
    rng = np.random.default_rng(6)
    tag = np.array([[20.3, 0.4, 1.2]])
    sigma = 0.05
    tags = np.repeat(tag, 4000, axis=0)
    a, d = _frames(tags, ROOF, sigma, rng)
    res, _ = coplanar_solve(a, d, frame_covariance(sigma, 6), ROAD)
    err = res.pos - tag
    mc = np.cov(err.T)
    bound = crlb_covariance(tag, a[:1], sigma)[0]
    # the reported covariance is the CRLB at the fix, and Monte Carlo agrees (within 15 %)
    np.testing.assert_allclose(np.diag(res.cov.mean(axis=0)), np.diag(bound), rtol=0.15)
    np.testing.assert_allclose(np.diag(mc), np.diag(bound), rtol=0.15)
    # weakest along the plane's normal (z)
    _w, v = np.linalg.eigh(bound)
    assert abs(v[2, -1]) > 0.9
    assert np.all(np.isfinite(bound))


def test_crlb_of_coplanar_anchors_is_finite_off_the_plane_and_infinite_on_it() -> None:
    a = ROOF[None, 3:9]
    assert np.all(np.isfinite(crlb_covariance(np.array([[20.0, 0.0, 2.0]]), a, 0.05)))
    on = crlb_covariance(np.array([[20.0, 0.0, 3.45]]), a, 0.05)
    assert np.isinf(on).any()


def test_collinear_anchors_are_still_refused_with_their_reason() -> None:
    line = np.array([[x, 0.0, 3.45] for x in np.linspace(0, 40, 10)])
    rng = np.random.default_rng(7)
    tags = _tags(20, rng)
    a, d = _frames(tags, line, 0.0, rng)
    assert np.all(collinear(a))
    _, _, ok, why = solve_snapshots(a, d, "chan-taylor", 0.05, band=site_band(line, roadway=ROAD))
    assert not ok.any() and np.all(why == SNAP_DEGENERATE)


def test_coplanar_frames_without_a_roadway_stay_degenerate() -> None:
    rng = np.random.default_rng(8)
    tags = _tags(20, rng)
    a, d = _frames(tags, ROOF, 0.0, rng)
    assert np.all(thickness(a) < 1e-12)
    _, _, ok, why = solve_snapshots(a, d, "chan-taylor", 0.05, band=site_band(ROOF))
    assert not ok.any() and np.all(why == SNAP_DEGENERATE)


def test_one_wall_of_anchors_puts_the_tag_in_front_of_it() -> None:
    """Anchors on the left rib only (y = 2.4, z 1.8 - 3.4): the mirror is behind the rib."""
    wall = np.array([[x, 2.4, 1.8 + 1.6 * (i % 2)] for i, x in enumerate(np.linspace(0, 40, 9))])
    rng = np.random.default_rng(9)
    tags = _tags(1000, rng)
    a, d = _frames(tags, wall, 0.03, rng)
    pos, _, ok, why = solve_snapshots(a, d, "chan-taylor", 0.03, band=site_band(wall, roadway=ROAD))
    assert ok.mean() > 0.8 and np.all(why[~ok] != SNAP_DEGENERATE)
    assert np.all(pos[ok, 1] < 2.4)
    assert np.median(np.linalg.norm(pos[ok] - tags[ok], axis=1)) < 0.15


def test_nearly_coplanar_anchors_use_the_plane_solve() -> None:
    """Roof anchors surveyed +-2 cm off one height: Chan's 3-D solve is ill-posed there, the
    plane solve refined in 3-D is exact on noise-free data."""
    rng = np.random.default_rng(10)
    roof = ROOF + np.column_stack([np.zeros((10, 2)), rng.uniform(-0.02, 0.02, 10)])
    tags = _tags(300, rng)
    a, d = _frames(tags, roof, 0.0, rng)
    pos, _, ok, _ = solve_snapshots(a, d, "chan-taylor", 0.05, band=site_band(roof, roadway=ROAD))
    assert ok.all()
    np.testing.assert_allclose(pos, tags, atol=1e-5)


def test_the_gate_allows_tags_anywhere_inside_the_roadway() -> None:
    """Anchors at 1.8 - 3.4 m on the walls and the roof: a tag at 0.3 m is inside the roadway
    (the anchors' band +-1 m refused it before)."""
    anchors = np.array([[x, (2.4, 0.0, -2.4)[i % 3], (2.6, 3.4, 1.8)[i % 3]]
                        for i, x in enumerate(np.linspace(0, 40, 8))])  # fmt: skip
    gate = site_band(anchors, roadway=ROAD)
    assert isinstance(gate, RoadwayGate)
    low = np.array([[10.0, 0.0, 0.3], [20.0, -2.0, 0.05], [30.0, 2.0, 2.5]])
    assert gate.inside(low).all()
    assert not gate.inside(np.array([[10.0, 0.0, 4.6], [10.0, 3.6, 1.0]])).any()
    # without a roadway the band's floor is the lowest of anchors and ground (z = 0)
    band = site_band(anchors)
    assert band is not None and band.z_lo == pytest.approx(-1.0)
    assert band.inside(low).all()


def test_roadway_excess() -> None:
    p = np.array([[10.0, 0.0, 1.0], [10.0, 3.0, 1.0], [10.0, 0.0, -0.2], [10.0, 0.0, 4.0],
                  [-1.0, 0.0, 1.0], [np.nan, 0.0, 0.0]])  # fmt: skip
    np.testing.assert_allclose(roadway_excess(ROAD, p), [0.0, 0.5, 0.2, 0.5, 1.0, np.inf])


@pytest.mark.parametrize("solver", ["chan", "taylor", "chan-taylor"])
def test_every_solver_name_takes_the_plane_solve(solver: str) -> None:
    rng = np.random.default_rng(11)
    tags = _tags(50, rng)
    a, d = _frames(tags, ROOF, 0.0, rng)
    pos, _, _ok, why = solve_snapshots(a, d, solver, 0.05, band=site_band(ROOF, roadway=ROAD))
    assert np.all(why == SNAP_OK)
    np.testing.assert_allclose(pos, tags, atol=1e-6)


def test_roof_only_snapshots_sit_at_the_crlb() -> None:
    """The CRLB tool on coplanar anchors (roadtwin.evaluate's crlb_of_truth, geometry.crlb):
    finite, and the plane solve's snapshot RMSE sits at it in line of sight."""
    from roadtwin.evaluate import crlb_of_truth, score_simulation
    from roadtwin.sim.channel import ChannelConfig
    from roadtwin.sim.files import build_scenario
    from roadtwin.sim.generate import simulate

    sim = simulate(build_scenario("roof_only"), 20.0, 5, ChannelConfig.los(0.05))
    bound = crlb_of_truth(sim, 0.05)
    score = score_simulation(sim, "chan-taylor", "none", "LOS", 0.05, bound)
    assert np.isfinite(bound) and 0.1 < bound < 0.3
    assert score.n_fixes == 540  # every blink after the 2 s settling, 3 tags at 10 Hz
    assert 0.95 < score.tag_rmse_m / bound < 1.10
