"""The roadway: a floor centreline (polyline) with a rectangular cross-section.

The model every part of roadtwin shares (positioning gate, the machine's floor constraint, the
guidance display, the views and the statistics):

- ``axis_m``: the floor centreline, points P_0 .. P_{n-1} (n >= 2) in the site frame; the z of
  each point is the floor height there. The roadway runs from P_0 (chainage 0) to P_{n-1}.
- ``width_m``: the walls stand width/2 either side of the centreline, measured horizontally and
  at right angles to the segment's horizontal direction.
- ``height_m``: the roof is height above the floor.

Stationing (the quantities a tunnel guidance system reports) of a point p against the axis:

- the nearest segment k in horizontal distance; along it the parameter
  u = clip(((p - P_k) . d_k) / |d_k|^2, 0, 1) with d_k the segment's horizontal direction;
- chainage      s = L_k + u |d_k|      (L_k: horizontal length of the segments before k);
- transverse    e = (t_k x (p - P_k))_z   with t_k = d_k / |d_k| (positive to the left, the
  roadway frame's +y side when the axis runs along +x);
- vertical      v = p_z - (z_k + u (z_{k+1} - z_k))   (height over the floor there);
- design heading of the segment  psi_k = atan2(t_k,y, t_k,x), and design grade
  theta_k = atan2(z_{k+1} - z_k, |d_k|).

Outside a bend, where a point projects onto the vertex itself, the transverse offset is the
distance from the vertex, signed by the side of the bisector of the two segments.

Outside the ends, the end segments extend (u is not clipped at the first and last ends), so a
machine driving past the last surveyed point keeps a continuous chainage.

Pure numpy, no I/O; every function takes (N, 3) points and is vectorised over them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roadtwin.errors import GeometryError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int_]


@dataclass(frozen=True, eq=False)
class Roadway:
    """Floor centreline ``axis_m`` (n, 3), ``width_m`` and ``height_m`` (metres)."""

    axis_m: FloatArray
    width_m: float
    height_m: float

    def __post_init__(self) -> None:
        axis = np.asarray(self.axis_m, dtype=float)
        if axis.ndim != 2 or axis.shape[1] != 3 or axis.shape[0] < 2:
            raise GeometryError("roadway axis_m needs at least two [x, y, z] points")
        if not np.all(np.isfinite(axis)):
            raise GeometryError("roadway axis_m has a non-finite coordinate")
        seg = np.diff(axis[:, :2], axis=0)
        if np.any(np.hypot(seg[:, 0], seg[:, 1]) <= 1e-9):
            raise GeometryError("roadway axis_m has two points at the same x, y")
        for name, value in (("width_m", self.width_m), ("height_m", self.height_m)):
            if not (np.isfinite(value) and value > 0):
                raise GeometryError(f"roadway {name} must be a positive number, not {value!r}")
        object.__setattr__(self, "axis_m", axis)

    def __eq__(self, other: object) -> bool:
        # the same axis points and section (a dataclass's == would compare the arrays
        # element-wise: ambiguous)
        if not isinstance(other, Roadway):
            return NotImplemented
        return bool(np.array_equal(self.axis_m, other.axis_m) and self.width_m == other.width_m
                    and self.height_m == other.height_m)  # fmt: skip

    @property
    def length_m(self) -> float:
        """Horizontal length of the centreline (the chainage of its last point)."""
        return float(self.cumulative_m[-1])

    @property
    def cumulative_m(self) -> FloatArray:
        """Chainage of every axis point (horizontal length along the polyline), shape (n,)."""
        return self.segments.cumulative_m

    @cached_property
    def segments(self) -> RoadwaySegments:
        """The axis segments' constants (computed once: `station` runs several times per
        epoch of the machine pose filter)."""
        axis = self.axis_m
        d = np.diff(axis, axis=0)
        dh = d[:, :2]
        len2 = np.einsum("ij,ij->i", dh, dh)
        seg_len = np.sqrt(len2)
        m = len(d)
        return RoadwaySegments(
            start=axis[:-1], d=d, dh=dh, len2=len2, seg_len=seg_len,
            t=dh / seg_len[:, None],
            lo=np.where(np.arange(m) == 0, -np.inf, 0.0),  # the end segments extend past
            hi=np.where(np.arange(m) == m - 1, np.inf, 1.0),  # the ends
            cumulative_m=np.concatenate(([0.0], np.cumsum(seg_len))),
        )  # fmt: skip

    @classmethod
    def straight(cls, start_m: ArrayLike, end_m: ArrayLike, width_m: float,
                 height_m: float) -> Roadway:
        """A straight roadway from ``start_m`` to ``end_m`` (floor points)."""
        return cls(np.array([start_m, end_m], dtype=float), float(width_m), float(height_m))


class RoadwaySegments(NamedTuple):
    """A roadway axis's segments: start points (m, 3), steps d (m, 3), their horizontal parts
    dh, squared and plain horizontal lengths, unit horizontal directions t, the clip bounds of
    the projection parameter (lo, hi) and the chainage of every axis point (m + 1,)."""

    start: FloatArray
    d: FloatArray
    dh: FloatArray
    len2: FloatArray
    seg_len: FloatArray
    t: FloatArray
    lo: FloatArray
    hi: FloatArray
    cumulative_m: FloatArray


@dataclass(frozen=True)
class Station:
    """Stationing of N points: chainage, transverse and vertical offset, the segment they
    project to and its design heading and grade (radians). All arrays of shape (N,)."""

    chainage_m: FloatArray
    transverse_m: FloatArray
    vertical_m: FloatArray
    segment: IntArray
    design_heading_rad: FloatArray
    design_grade_rad: FloatArray


def station(roadway: Roadway, points_m: ArrayLike) -> Station:
    """Chainage, transverse offset (left +), height over the floor, and the design heading and
    grade of the nearest axis segment, for (N, 3) or (3,) points (see the module docstring)."""
    p = np.atleast_2d(np.asarray(points_m, dtype=float))
    sg = roadway.segments
    a, d, dh = sg.start, sg.d, sg.dh  # (m, 3) segment starts and steps, (m, 2)
    rel = p[:, None, :2] - a[None, :, :2]  # (N, m, 2)
    u_raw = np.einsum("nmj,mj->nm", rel, dh) / sg.len2
    m = len(a)
    u = np.clip(u_raw, sg.lo, sg.hi)
    foot = a[None, :, :2] + u[..., None] * dh[None]
    dist2 = np.sum((p[:, None, :2] - foot) ** 2, axis=2)
    k = np.argmin(dist2, axis=1)  # (N,)
    rows = np.arange(len(p))
    uk = u[rows, k]
    seg_len = sg.seg_len[k]
    t = sg.t[k]
    relk = rel[rows, k]
    transverse = t[:, 0] * relk[:, 1] - t[:, 1] * relk[:, 0]  # (t x (p - a))_z, left +
    # Outside a bend the foot is the vertex itself: the offset is the distance from it, on the
    # side given by the bisector of the two segments' directions.
    t_all = sg.t
    at_end = (uk >= 1.0) & (k < m - 1)
    at_start = (uk <= 0.0) & (k > 0)
    if np.any(at_end | at_start):
        nxt = np.where(at_end, np.minimum(k + 1, m - 1), np.maximum(k - 1, 0))
        bis = t + t_all[nxt]
        r = p[:, :2] - foot[rows, k]
        side = np.sign(bis[:, 0] * r[:, 1] - bis[:, 1] * r[:, 0])
        transverse = np.where(at_end | at_start, side * np.hypot(r[:, 0], r[:, 1]), transverse)
    floor = a[k, 2] + uk * d[k, 2]
    return Station(
        chainage_m=sg.cumulative_m[k] + uk * seg_len,
        transverse_m=transverse,
        vertical_m=p[:, 2] - floor,
        segment=k,
        design_heading_rad=np.arctan2(t[:, 1], t[:, 0]),
        design_grade_rad=np.arctan2(d[k, 2], seg_len),
    )


def floor_height(roadway: Roadway, points_m: ArrayLike) -> FloatArray:
    """Floor height (site-frame z) under each of (N, 3) points: p_z - vertical offset."""
    p = np.atleast_2d(np.asarray(points_m, dtype=float))
    return p[:, 2] - station(roadway, p).vertical_m


def inside(roadway: Roadway, points_m: ArrayLike, margin_m: float = 0.0) -> BoolArray:
    """True for points inside the roadway grown by ``margin_m`` on every side: between the
    walls (|e| <= W/2 + margin), between floor and roof (-margin <= v <= H + margin) and
    within the chainage span [-margin, L + margin]."""
    s = station(roadway, points_m)
    return (
        (np.abs(s.transverse_m) <= roadway.width_m / 2 + margin_m)
        & (s.vertical_m >= -margin_m)
        & (s.vertical_m <= roadway.height_m + margin_m)
        & (s.chainage_m >= -margin_m)
        & (s.chainage_m <= roadway.length_m + margin_m)
    )


def point_at(roadway: Roadway, chainage_m: ArrayLike, transverse_m: ArrayLike = 0.0,
             vertical_m: ArrayLike = 0.0) -> FloatArray:
    """The inverse of ``station``: site-frame points (N, 3) at the given chainage, transverse
    offset (left +) and height over the floor. Chainage beyond the ends extends the end
    segments."""
    s = np.atleast_1d(np.asarray(chainage_m, dtype=float))
    e = np.broadcast_to(np.asarray(transverse_m, dtype=float), s.shape)
    v = np.broadcast_to(np.asarray(vertical_m, dtype=float), s.shape)
    cum = roadway.cumulative_m
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(cum) - 2)
    a = roadway.axis_m[k]
    d = roadway.axis_m[k + 1] - a
    seg_len = np.hypot(d[:, 0], d[:, 1])
    u = (s - cum[k]) / seg_len
    t = d[:, :2] / seg_len[:, None]
    left = np.stack([-t[:, 1], t[:, 0]], axis=1)
    xy = a[:, :2] + u[:, None] * d[:, :2] + e[:, None] * left
    z = a[:, 2] + u * d[:, 2] + v
    return np.column_stack([xy, z])
