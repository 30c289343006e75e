"""Putting several tags' fixes on one time base (pose_fusion/align.py): linear interpolation
inside a track, NaN across gaps and outside it, never an invented position."""

from __future__ import annotations

import numpy as np
import pytest

from roadtwin.pose_fusion.align import align_tags, interpolate_track

V_MPS = np.array([0.3, -0.1, 0.02])
P0_M = np.array([1.0, 2.0, 0.5])


def linear(t: np.ndarray) -> np.ndarray:
    return P0_M + t[:, None] * V_MPS


def test_a_linear_track_is_interpolated_exactly():
    rng = np.random.default_rng(8)
    t_s = np.sort(rng.uniform(0.0, 10.0, 40))
    t_base = rng.uniform(t_s[0], t_s[-1], 100)
    got = interpolate_track(t_base, t_s, linear(t_s), max_gap_s=10.0)
    np.testing.assert_allclose(got, linear(t_base), atol=1e-12)


def test_the_midpoint_of_two_fixes_is_their_mean():
    p = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 4.0]])
    got = interpolate_track(np.array([0.5, 0.25]), np.array([0.0, 1.0]), p, max_gap_s=1.0)
    np.testing.assert_allclose(got, [[0.5, -1.0, 2.0], [0.25, -0.5, 1.0]])


def test_exact_hits_outside_and_across_gaps():
    t_s = np.array([0.0, 0.1, 0.2, 1.2, 1.3])  # a 1 s gap between 0.2 and 1.2
    pos = linear(t_s)
    t_base = np.array([-0.1, 0.0, 0.15, 0.3, 0.7, 1.2, 1.25, 1.4])
    got = interpolate_track(t_base, t_s, pos, max_gap_s=0.3)
    nan = np.isnan(got).all(axis=1)
    # before the first fix, inside the gap (0.3: 0.1 s after 0.2 but 0.9 s before 1.2), after
    # the last fix: no position
    assert nan.tolist() == [True, False, False, True, True, False, False, True]
    np.testing.assert_array_equal(got[1], pos[0])  # an exact hit is the fix itself
    np.testing.assert_array_equal(got[5], pos[3])
    np.testing.assert_allclose(got[[2, 6]], linear(t_base[[2, 6]]), atol=1e-12)
    # the same instant with a wide enough gap bound: interpolated across
    wide = interpolate_track(np.array([0.7]), t_s, pos, max_gap_s=1.0)
    np.testing.assert_allclose(wide, linear(np.array([0.7])), atol=1e-12)


def test_unsorted_fixes_and_an_empty_track():
    t_s = np.array([0.2, 0.0, 0.1])
    got = interpolate_track(np.array([0.05, 0.15]), t_s, linear(t_s), max_gap_s=1.0)
    np.testing.assert_allclose(got, linear(np.array([0.05, 0.15])), atol=1e-12)
    empty = interpolate_track(np.array([0.0, 1.0]), np.zeros(0), np.zeros((0, 3)), 1.0)
    assert empty.shape == (2, 3) and np.isnan(empty).all()


def test_align_tags_takes_the_busiest_tag_as_time_base():
    # E blinks at 10 Hz, F at 5 Hz offset by 30 ms, G only twice: base = E's times
    tE = np.round(np.arange(0.0, 1.0, 0.1), 9)
    tF = np.round(np.arange(0.03, 1.0, 0.2), 9)
    tG = np.array([0.0, 0.9])
    offset = {"E": 0.0, "F": 1.0, "G": -1.0}
    t_s = np.concatenate([tE, tF, tG])
    tag = np.array(["E"] * tE.size + ["F"] * tF.size + ["G"] * tG.size)
    pos = linear(t_s) + np.array([offset[k] for k in tag])[:, None]
    t_base, world = align_tags(t_s, tag, pos, ["E", "F", "G"], max_gap_s=1.0)
    np.testing.assert_array_equal(t_base, tE)
    assert world.shape == (tE.size, 3, 3)
    for k, name in enumerate("EFG"):
        inside = (t_base >= t_s[tag == name].min()) & (t_base <= t_s[tag == name].max())
        np.testing.assert_allclose(world[inside, k], linear(t_base[inside]) + offset[name],
                                   atol=1e-12)  # fmt: skip
        assert np.isnan(world[~inside, k]).all()


@pytest.mark.parametrize("gap_s", [0.05, 0.2])
def test_a_base_time_counts_as_inside_only_when_both_neighbours_are_near(gap_s):
    t_s = np.array([0.0, 0.2])
    got = interpolate_track(np.array([0.1]), t_s, linear(t_s), max_gap_s=gap_s)
    assert np.isnan(got).all() == (gap_s < 0.1)
