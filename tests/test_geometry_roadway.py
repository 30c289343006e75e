"""The roadway model (geometry.roadway): stationing against a hand computation on a curved
polyline, the inverse, the inside test and the clear errors of a bad roadway."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roadtwin.errors import GeometryError
from roadtwin.geometry.roadway import Roadway, floor_height, inside, point_at, station

#: A curved axis: 10 m along +x rising 0.5 m, then 10 m at 90 degrees (+y), level.
CURVED = Roadway(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.5], [10.0, 10.0, 0.5]]), 5.0, 3.5)


def test_stationing_matches_a_hand_computation_on_a_curved_axis() -> None:
    # On the first segment, 4 m along, 1.2 m left of the axis, 2.0 m above z=0.
    # floor there: 0.5 * 4/10 = 0.2 -> vertical 1.8; grade atan(0.5/10); heading 0.
    s = station(CURVED, [4.0, 1.2, 2.0])
    assert s.chainage_m[0] == pytest.approx(4.0)
    assert s.transverse_m[0] == pytest.approx(1.2)
    assert s.vertical_m[0] == pytest.approx(1.8)
    assert s.design_heading_rad[0] == pytest.approx(0.0)
    assert s.design_grade_rad[0] == pytest.approx(math.atan2(0.5, 10.0))
    # On the second segment (heading +90 deg), 3 m along, at x = 10.8: right of the axis
    # (the left of a +y heading is -x): transverse -0.8, chainage 10 + 3.
    s = station(CURVED, [10.8, 3.0, 1.5])
    assert s.chainage_m[0] == pytest.approx(13.0)
    assert s.transverse_m[0] == pytest.approx(-0.8)
    assert s.vertical_m[0] == pytest.approx(1.0)
    assert s.design_heading_rad[0] == pytest.approx(math.pi / 2)
    assert s.design_grade_rad[0] == pytest.approx(0.0)


def test_outside_a_bend_the_offset_is_the_distance_from_the_vertex() -> None:
    # (11, 0) and (10.6, -0.8) lie beyond both segments, right of the bend at (10, 0).
    s = station(CURVED, [[11.0, 0.0, 1.0], [10.6, -0.8, 1.0]])
    assert s.chainage_m.tolist() == pytest.approx([10.0, 10.0])
    assert s.transverse_m.tolist() == pytest.approx([-1.0, -1.0])
    assert s.vertical_m.tolist() == pytest.approx([0.5, 0.5])


def test_the_end_segments_extend_past_the_ends() -> None:
    s = station(CURVED, [[-2.0, 0.3, 0.0], [10.0, 12.0, 0.5]])
    assert s.chainage_m.tolist() == pytest.approx([-2.0, 22.0])
    assert s.transverse_m.tolist() == pytest.approx([0.3, 0.0])
    assert s.vertical_m[0] == pytest.approx(0.0 - 0.5 * -2.0 / 10.0)


@settings(max_examples=200, deadline=None)
@given(st.floats(0.0, 20.0), st.floats(-2.4, 2.4), st.floats(0.0, 3.5))
def test_point_at_inverts_station(chainage: float, transverse: float, vertical: float) -> None:
    p = point_at(CURVED, chainage, transverse, vertical)
    s = station(CURVED, p)
    # Near the inside of the bend the other segment can be the nearer one: the stationing
    # then differs, but it names the same point.
    assert np.allclose(point_at(CURVED, s.chainage_m, s.transverse_m, s.vertical_m), p,
                       atol=1e-9)
    if s.segment[0] == (0 if chainage < 10.0 else 1):
        assert [s.chainage_m[0], s.transverse_m[0], s.vertical_m[0]] == pytest.approx(
            [chainage, transverse, vertical], abs=1e-9)


def test_inside_and_floor() -> None:
    pts = np.array([[5.0, 0.0, 1.0], [5.0, 2.6, 1.0], [5.0, 0.0, 5.0], [5.0, 0.0, 0.0]])
    assert inside(CURVED, pts).tolist() == [True, False, False, False]
    assert inside(CURVED, pts, margin_m=0.3).tolist() == [True, True, False, True]
    assert floor_height(CURVED, pts).tolist() == pytest.approx([0.25] * 4)


@pytest.mark.parametrize(("axis", "width", "height", "message"), [
    ([[0, 0, 0]], 5.0, 3.0, "at least two"),
    ([[0, 0, 0], [0, 0, 1]], 5.0, 3.0, "same x, y"),
    ([[0, 0, 0], [10, 0, 0]], 0.0, 3.0, "width_m"),
    ([[0, 0, 0], [10, 0, 0]], 5.0, -1.0, "height_m"),
    ([[0, 0, 0], [10, 0, float("nan")]], 5.0, 3.0, "non-finite"),
])
def test_bad_roadways_are_clear_errors(axis: list, width: float, height: float,
                                       message: str) -> None:
    with pytest.raises(GeometryError, match=message):
        Roadway(np.array(axis, dtype=float), width, height)
