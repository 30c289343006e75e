"""The roadway of a site: read from the site file (``[site.roadway]``) or ANCHORS.json
(``"roadway"``), checked against the anchors and the machines, and converted from the old keys.

The model itself is :class:`roadtwin.geometry.roadway.Roadway` (floor centreline polyline,
width, height); this module only turns input into it and says, naming the key, what is wrong:

- ``axis_m``: at least two ``[x, y, z]`` floor points, no two at the same x, y;
- ``width_m``, ``height_m``: positive;
- every anchor inside the roadway grown by :data:`ANCHOR_MARGIN_M` (anchors hang on the roof and
  the ribs: a surveyed position a little beyond the nominal section is normal, metres beyond is
  a survey or frame error);
- every machine's tags fit inside the cross-section (in some heading, standing level).

A :class:`RoadwayError` carries the key and the problem; the site file reader turns it into a
ConfigError, the ANCHORS.json reader into an InputError (both exit 2 from the CLI).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roadtwin.errors import GeometryError, RoadtwinError
from roadtwin.geometry.roadway import Roadway, point_at, station

FloatArray = NDArray[np.float64]

#: How far (m) an anchor may stand outside the roadway's section (rib or roof bolts, survey).
ANCHOR_MARGIN_M = 0.5
#: Keys of a roadway table / object.
ROADWAY_KEYS = ("axis_m", "width_m", "height_m")
#: Headings tried when asking whether a machine's tags fit between the walls (0 .. 180 deg).
_FIT_HEADINGS = np.radians(np.arange(0.0, 180.0, 0.5))


class RoadwayError(RoadtwinError):
    """A roadway input error: ``key`` (e.g. ``site.roadway.width_m``) and ``problem``."""

    def __init__(self, key: str, problem: str) -> None:
        self.key = key
        self.problem = problem
        super().__init__(f"{key}: {problem}")


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise RoadwayError(key, f"expected a finite number, got {value!r}")
    return float(value)


def parse_roadway(value: Any, key: str) -> Roadway:
    """A Roadway from a decoded table ``{"axis_m": [[x, y, z], ...], "width_m": W,
    "height_m": H}`` at ``key`` (``site.roadway`` or ``roadway``)."""
    if not isinstance(value, Mapping):
        raise RoadwayError(key, 'expected a table {axis_m = [[x, y, z], ...], width_m, height_m}')
    for k in value:
        if k not in ROADWAY_KEYS:
            raise RoadwayError(f"{key}.{k}", f"unknown key (known: {', '.join(ROADWAY_KEYS)})")
    for k in ROADWAY_KEYS:
        if k not in value:
            raise RoadwayError(f"{key}.{k}", "missing")
    axis = value["axis_m"]
    if not isinstance(axis, list | tuple):
        raise RoadwayError(f"{key}.axis_m", "expected a list of [x, y, z] floor points")
    if len(axis) < 2:
        raise RoadwayError(
            f"{key}.axis_m",
            f"the floor centreline needs at least 2 points [x, y, z], got {len(axis)}")
    points = []
    for i, p in enumerate(axis):
        if not isinstance(p, list | tuple) or len(p) != 3:
            raise RoadwayError(f"{key}.axis_m[{i}]", f"expected [x, y, z] in metres, got {p!r}")
        points.append([_number(v, f"{key}.axis_m[{i}]") for v in p])
    width = _number(value["width_m"], f"{key}.width_m")
    height = _number(value["height_m"], f"{key}.height_m")
    for k, v in (("width_m", width), ("height_m", height)):
        if v <= 0:
            raise RoadwayError(f"{key}.{k}", f"must be > 0, got {v!r}")
    try:
        return Roadway(np.array(points, dtype=float), width, height)
    except GeometryError as exc:
        raise RoadwayError(f"{key}.axis_m", str(exc)) from None


def outside_by(roadway: Roadway, points_m: FloatArray) -> FloatArray:
    """How far (m) each of (N, 3) points lies outside the roadway (0 inside): the largest of
    its excess across the walls, below the floor, above the roof and beyond the ends."""
    s = station(roadway, np.atleast_2d(points_m))
    excess = np.stack([
        np.abs(s.transverse_m) - roadway.width_m / 2,
        -s.vertical_m,
        s.vertical_m - roadway.height_m,
        -s.chainage_m,
        s.chainage_m - roadway.length_m,
    ])
    return np.maximum(excess.max(axis=0), 0.0)


def check_anchors(roadway: Roadway, anchors_m: FloatArray, keys: Sequence[str],
                  margin_m: float = ANCHOR_MARGIN_M) -> None:
    """Raise for the first anchor more than ``margin_m`` outside the roadway (``keys[i]``
    names anchor i, e.g. ``anchors[3].position_m``)."""
    out = outside_by(roadway, np.asarray(anchors_m, dtype=float))
    bad = np.flatnonzero(out > margin_m)
    if bad.size:
        i = int(bad[0])
        raise RoadwayError(
            keys[i], f"anchor is {out[i]:.2f} m outside the roadway (more than the {margin_m} m "
            "margin): fix its position or the roadway's axis_m / width_m / height_m")


def tag_span(body_m: FloatArray) -> tuple[float, float]:
    """The narrowest horizontal span of a machine's body-frame tags over every heading, and
    their height span when the machine stands level (m)."""
    b = np.asarray(body_m, dtype=float)
    dirs = np.stack([np.cos(_FIT_HEADINGS), np.sin(_FIT_HEADINGS)], axis=1)  # (K, 2)
    proj = b[:, :2] @ dirs.T  # (tags, K)
    width = float((proj.max(axis=0) - proj.min(axis=0)).min())
    return width, float(b[:, 2].max() - b[:, 2].min())


def check_machine(roadway: Roadway, body_m: FloatArray, key: str) -> None:
    """Raise when a machine's tags (body frame) cannot fit inside the roadway's section."""
    width, height = tag_span(body_m)
    if width > roadway.width_m:
        raise RoadwayError(key, f"the tags span {width:.2f} m across in every heading: they "
                             f"cannot fit between the walls (roadway width_m {roadway.width_m})")
    if height > roadway.height_m:
        raise RoadwayError(key, f"the tags span {height:.2f} m in height: they cannot fit "
                             f"under the roof (roadway height_m {roadway.height_m})")


def legacy_roadway(anchors_m: FloatArray, axis_start_m: Sequence[float],
                   axis_end_m: Sequence[float], width_m: float, height_m: float,
                   length_m: float) -> Roadway:
    """The Roadway the old keys described: ``[site] axis_start_m/axis_end_m`` (the planned
    axis line; none = the site frame's x axis) and ``[dashboard] roadway_width_m/height_m/
    length_m`` (0 = from the anchors).

    Along the axis it spans the anchors (and the axis line when given), or ``length_m`` from
    the first anchor; across, the axis line is the centre when given, else the middle of the
    anchors; its floor is the axis line when given, else the lowest of the anchors and the
    ground (z = 0). Width and height 0 = the anchors' span (at least 1 m).
    """
    a = np.asarray(anchors_m, dtype=float)
    if len(axis_start_m) == 3 and len(axis_end_m) == 3:
        p0, p1 = np.asarray(axis_start_m, dtype=float), np.asarray(axis_end_m, dtype=float)
        line = Roadway(np.array([p0, p1]), 1.0, 1.0)
        st = station(line, a)
        s_lo = min(0.0, float(st.chainage_m.min()))
        s_hi = max(line.length_m, float(st.chainage_m.max()))
        centre = 0.0
        floor_e = 0.0
    else:
        p0, p1 = np.zeros(3), np.array([1.0, 0.0, 0.0])
        line = Roadway(np.array([p0, p1]), 1.0, 1.0)
        st = station(line, a)
        s_lo, s_hi = float(st.chainage_m.min()), float(st.chainage_m.max())
        centre = float(st.transverse_m.min() + st.transverse_m.max()) / 2
        floor_e = min(0.0, float(a[:, 2].min()))
    if length_m > 0:
        s_hi = s_lo + length_m
    if s_hi - s_lo < 1.0:
        s_hi = s_lo + 1.0
    ends = point_at(line, np.array([s_lo, s_hi]), centre, 0.0)
    if len(axis_start_m) != 3:
        ends[:, 2] = floor_e
    road0 = Roadway(ends, 1.0, 1.0)
    st = station(road0, a)
    width = width_m if width_m > 0 else max(1.0, 2 * float(np.abs(st.transverse_m).max()))
    height = height_m if height_m > 0 else max(1.0, float(st.vertical_m.max()))
    return Roadway(ends, float(width), float(height))


def roadway_toml(roadway: Roadway) -> str:
    """The ``[site.roadway]`` table that writes ``roadway`` (for messages and docs)."""
    pts = ", ".join("[" + ", ".join(f"{v:g}" for v in p) + "]" for p in roadway.axis_m)
    return (f"[site.roadway] axis_m = [{pts}], width_m = {roadway.width_m:g}, "
            f"height_m = {roadway.height_m:g}")


def roadway_json(roadway: Roadway) -> dict[str, object]:
    """The ANCHORS.json ``"roadway"`` object of ``roadway``."""
    return {"axis_m": [[float(v) for v in p] for p in roadway.axis_m],
            "width_m": float(roadway.width_m), "height_m": float(roadway.height_m)}
