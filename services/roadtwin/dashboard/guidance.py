"""Guidance of a machine against the design roadway: what a tunnel guidance display shows.

Built on THE roadway model (:mod:`roadtwin.geometry.roadway`): for a pose (x, y, z, heading,
pitch) the station of its origin gives

- chainage s along the axis (m),
- transverse offset e from the axis (m, positive to the left),
- vertical offset v - h_d: the height of the origin over the floor there minus the design
  height h_d of the machine's origin ([dashboard] design_height_m, else the machine's
  origin_height_m, else half the body height),
- heading error  wrap(heading - psi_k)  and pitch error  pitch - theta_k  (deg), against the
  nearest segment's design heading psi_k and grade theta_k,
- distance to the face  s_face - s  where the site defines the face ([dashboard]
  face_chainage_m >= 0),

each with its tolerance and an ``out`` flag (|value| > tolerance). No I/O: the hub calls
:meth:`Guidance.of` for every pose it pushes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from roadtwin.geometry.roadway import Roadway, station


def wrap180(angle_deg: float) -> float:
    """An angle in [-180, 180) (deg)."""
    return (angle_deg + 180.0) % 360.0 - 180.0


@dataclass(frozen=True)
class Tolerances:
    transverse_m: float
    vertical_m: float
    heading_deg: float
    pitch_deg: float


class Guidance:
    """Guidance numbers of poses on one roadway (design height per machine)."""

    def __init__(self, roadway: Roadway, tolerances: Tolerances,
                 design_height_m: dict[str, float], face_chainage_m: float | None) -> None:  # fmt: skip
        self.roadway = roadway
        self.tol = tolerances
        self.design_height_m = design_height_m
        self.face_chainage_m = face_chainage_m

    def of(self, machine: str, x_m: float, y_m: float, z_m: float, heading_deg: float,
           pitch_deg: float) -> dict[str, Any]:  # fmt: skip
        st = station(self.roadway, np.array([x_m, y_m, z_m]))
        s = float(st.chainage_m[0])
        e = float(st.transverse_m[0])
        v = float(st.vertical_m[0]) - self.design_height_m.get(machine, 0.0)
        dh = wrap180(heading_deg - math.degrees(float(st.design_heading_rad[0])))
        dp = pitch_deg - math.degrees(float(st.design_grade_rad[0]))
        t = self.tol
        out = {
            "chainage_m": s,
            "transverse_m": e, "transverse_tol_m": t.transverse_m,
            "transverse_out": abs(e) > t.transverse_m,
            "vertical_m": v, "vertical_tol_m": t.vertical_m, "vertical_out": abs(v) > t.vertical_m,
            "heading_err_deg": dh, "heading_tol_deg": t.heading_deg,
            "heading_out": abs(dh) > t.heading_deg,
            "pitch_err_deg": dp, "pitch_tol_deg": t.pitch_deg, "pitch_out": abs(dp) > t.pitch_deg,
            "design_heading_deg": math.degrees(float(st.design_heading_rad[0])),
            "design_grade_deg": math.degrees(float(st.design_grade_rad[0])),
            "length_m": self.roadway.length_m,
            "face_distance_m": None if self.face_chainage_m is None else self.face_chainage_m - s,
        }  # fmt: skip
        out["out_of_tolerance"] = [k for k in ("transverse", "vertical", "heading", "pitch")
                                   if out[f"{k}_out"]]  # fmt: skip
        return out


    #: Columns of :meth:`table`.
    TABLE_COLUMNS = ("chainage_m", "transverse_m", "vertical_m", "heading_err_deg", "pitch_err_deg")

    def table(self, machine: str, points_m: np.ndarray, heading_deg: np.ndarray,
              pitch_deg: np.ndarray) -> np.ndarray:  # fmt: skip
        """:data:`TABLE_COLUMNS` of N poses (the history's), vectorised: shape (N, 5)."""
        p = np.asarray(points_m, dtype=float).reshape(-1, 3)
        if len(p) == 0:
            return np.zeros((0, len(self.TABLE_COLUMNS)))
        st = station(self.roadway, p)
        dh = (np.asarray(heading_deg) - np.degrees(st.design_heading_rad) + 180.0) % 360.0 - 180.0
        dp = np.asarray(pitch_deg) - np.degrees(st.design_grade_rad)
        v = st.vertical_m - self.design_height_m.get(machine, 0.0)
        return np.column_stack([st.chainage_m, st.transverse_m, v, dh, dp])


def roadway_of(site: Any, box: dict[str, float]) -> Roadway:
    """The site's roadway model (``site.roadway``: [site.roadway] or the old keys converted),
    else a straight one down the middle of the scene's roadway box (the anchors' band) along
    x, as wide and high as the box: a machine driving down the middle of the lab is on the
    axis, not 1.5 m off a wall."""
    model = getattr(site, "roadway", None)
    if isinstance(model, Roadway):
        return model
    mid = (box["y0"] + box["y1"]) / 2
    return Roadway.straight([box["x0"], mid, box["z0"]], [box["x1"], mid, box["z0"]],
                            box["y1"] - box["y0"], box["z1"] - box["z0"])  # fmt: skip


def for_site(site: Any, box: dict[str, float], body_heights_m: dict[str, float]) -> Guidance:
    d = site.dashboard
    tol = Tolerances(d.tolerance_transverse_m, d.tolerance_vertical_m, d.tolerance_heading_deg,
                     d.tolerance_pitch_deg)  # fmt: skip
    # the design height of a machine's origin: the site's, else the height it stands at when
    # level (its origin_height_m, the pose filter's floor), else half its body
    own = {m.id: float(getattr(m, "origin_height_m", 0.0) or 0.0) for m in site.machines}
    heights = {m: (d.design_height_m or own.get(m) or h / 2.0) for m, h in body_heights_m.items()}
    face = d.face_chainage_m if d.face_chainage_m >= 0 else None
    return Guidance(roadway_of(site, box), tol, heights, face)


__all__ = ["Guidance", "Tolerances", "for_site", "roadway_of", "wrap180"]
