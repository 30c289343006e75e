"""What the page draws and labels, from the site file: roadway, axis, anchors, machines, units.

All in the site's roadway frame (right-handed, metres: x along the roadway, y to the left,
z up; the body frame of a machine: x forward, y left, z up). The page converts to three.js
(see static/app.js, ``roadwayToThree``); nothing here knows three.js. No secret is in it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from roadtwin.config import SiteConfig
from roadtwin.geometry.roadway import Roadway
from roadtwin.plc_variables import BY_NAME, GROUPS, MODE_NAMES, VARIABLES

#: Body margin around the tag layout when the site gives no size (m).
BODY_MARGIN_M = 0.25
#: Body height when the tags give none (all at or below the centre) (m).
MIN_BODY_HEIGHT_M = 0.6
#: Unit of a variable by its name's suffix (roadtwin.plc_variables naming).
SUFFIX_UNITS = {"_a": "A", "_kw": "kW", "_rpm": "r/min", "_deg": "°", "_mps": "m/s",
                "_mpa": "MPa", "_c": "°C", "_pct": "%"}  # fmt: skip


def unit_of(name: str) -> str:
    var = BY_NAME.get(name)
    if var is not None and var.unit is not None:
        return var.unit.display
    for suffix, unit in SUFFIX_UNITS.items():
        if name.endswith(suffix):
            return unit
    return ""


def axis(site: SiteConfig) -> tuple[list[float], list[float]]:
    """The planned axis: start and end points (the roadway's centreline ends; the x axis of the
    site frame when the site has no roadway)."""
    if site.roadway is not None:
        return site.roadway.axis_m[0].tolist(), site.roadway.axis_m[-1].tolist()
    if site.site.axis_start_m and site.site.axis_end_m:
        return list(site.site.axis_start_m), list(site.site.axis_end_m)
    xs = site.anchor_positions_m()[:, 0]
    return [float(xs.min()), 0.0, 0.0], [float(xs.max()), 0.0, 0.0]


def roadway(site: SiteConfig) -> dict[str, Any]:
    """Floor/walls/roof box: x from..to, y right..left wall, z floor..roof. With the site's
    roadway ([site.roadway]) the box bounds it, and ``segments`` describe it: one per axis
    segment, its floor start and end points, width and height (the page draws those)."""
    if site.roadway is not None:
        return roadway_of_model(site.roadway)
    d = site.dashboard
    p = site.anchor_positions_m()
    lo, hi = p.min(axis=0), p.max(axis=0)
    x0, x1 = float(lo[0]), float(hi[0])
    if d.roadway_length_m > 0:
        x1 = x0 + d.roadway_length_m
    y0, y1 = float(lo[1]), float(hi[1])
    if d.roadway_width_m > 0:
        mid = (y0 + y1) / 2
        y0, y1 = mid - d.roadway_width_m / 2, mid + d.roadway_width_m / 2
    z0 = min(0.0, float(lo[2]))
    z1 = z0 + d.roadway_height_m if d.roadway_height_m > 0 else max(float(hi[2]), z0 + 1.0)
    return {"x0": x0, "x1": x1, "y0": y0, "y1": y1, "z0": z0, "z1": z1}


def roadway_of_model(road: Roadway) -> dict[str, Any]:
    """The page's roadway of a Roadway: its bounding box and its segments (see `roadway`)."""
    a = road.axis_m
    d = np.diff(a[:, :2], axis=0)
    left = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.hypot(d[:, 0], d[:, 1])[:, None]
    half = road.width_m / 2
    corners = np.concatenate([a[:-1, :2] + half * left, a[:-1, :2] - half * left,
                              a[1:, :2] + half * left, a[1:, :2] - half * left])  # fmt: skip
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    segments = [{"start_m": a[k].tolist(), "end_m": a[k + 1].tolist(), "width_m": road.width_m,
                 "height_m": road.height_m} for k in range(len(a) - 1)]  # fmt: skip
    return {"x0": float(lo[0]), "x1": float(hi[0]), "y0": float(lo[1]), "y1": float(hi[1]),
            "z0": float(a[:, 2].min()), "z1": float(a[:, 2].max() + road.height_m),
            "segments": segments, "axis_m": a.tolist(), "width_m": road.width_m,
            "height_m": road.height_m, "length_m": road.length_m}  # fmt: skip


def body_size(site: SiteConfig, tags: np.ndarray) -> dict[str, float]:
    d = site.dashboard
    span = tags.max(axis=0) - tags.min(axis=0)
    length = d.body_length_m or float(span[0]) + 2 * BODY_MARGIN_M
    width = d.body_width_m or float(span[1]) + 2 * BODY_MARGIN_M
    # the body frame's origin is the machine centre: tags on the top surface -> twice their z
    height = d.body_height_m or max(2 * float(tags[:, 2].max()), MIN_BODY_HEIGHT_M)
    return {"length_m": length, "width_m": width, "height_m": height,
            "boom_length_m": d.boom_length_m, "head_radius_m": d.cutting_head_radius_m,
            "head_length_m": d.cutting_head_length_m}  # fmt: skip


def tag_baseline_m(tags: np.ndarray) -> float:
    """Shortest distance between two tags: angle uncertainty ~ atan(fit_rms / this)."""
    best = math.inf
    for i in range(len(tags)):
        for j in range(i + 1, len(tags)):
            best = min(best, float(np.linalg.norm(tags[i] - tags[j])))
    return best if math.isfinite(best) else 1.0


def variables(site: SiteConfig) -> list[dict[str, Any]]:
    """The PLC variable model for the page's panel: group, human label, unit, range, limit."""
    limits = {"methane_pct": site.plc.commands.methane_limit_pct}
    return [{"name": v.name, "group": v.group, "label": v.label, "unit": unit_of(v.name),
             "low": v.low, "high": v.high, "writable": v.writable, "kind": v.kind,
             "limit_high": limits.get(v.name, v.alarm_high), "description": v.description}
            for v in VARIABLES]  # fmt: skip


def guidance_settings(site: SiteConfig, roadway_axis: list[list[float]],
                      length_m: float) -> dict[str, Any]:  # fmt: skip
    d = site.dashboard
    return {"tolerance_transverse_m": d.tolerance_transverse_m,
            "tolerance_vertical_m": d.tolerance_vertical_m,
            "tolerance_heading_deg": d.tolerance_heading_deg,
            "tolerance_pitch_deg": d.tolerance_pitch_deg,
            "face_chainage_m": d.face_chainage_m if d.face_chainage_m >= 0 else None,
            "axis_m": roadway_axis, "length_m": length_m}  # fmt: skip


def scene(site: SiteConfig, commands_enabled: bool) -> dict[str, Any]:
    cmds = site.plc.commands
    machines = []
    for m in site.machines:
        tags = m.body_positions_m()
        targets = []
        for name in cmds.machine_targets(m.id):
            t = cmds.targets[name]
            targets.append({"name": t.name, "type": t.type, "min": t.min, "max": t.max,
                            "values": list(t.values), "variable": t.variable,
                            "invert": t.invert,
                            "moves": t.moves_if is not None or t.moves_above is not None,
                            "unit": unit_of(t.variable)})  # fmt: skip
        machines.append({"id": m.id, "tags": {k: list(v) for k, v in m.tags.items()},
                         "body": body_size(site, tags), "tag_baseline_m": tag_baseline_m(tags),
                         "targets": targets})  # fmt: skip
    units = {name: unit_of(name) for name in BY_NAME}
    from roadtwin.dashboard.guidance import roadway_of

    box = roadway(site)
    model = roadway_of(site, box)
    return {
        "variables": variables(site), "groups": list(GROUPS),
        "plc_stale_after_s": site.dashboard.plc_stale_after_s,
        "guidance": guidance_settings(site, model.axis_m.tolist(), model.length_m),
        "roadway_model": {"axis_m": model.axis_m.tolist(), "width_m": model.width_m,
                          "height_m": model.height_m},
        "site": site.name, "frame": site.site.frame, "description": site.site.description,
        "roadway": box,
        "axis": {"start_m": model.axis_m[0].tolist(), "end_m": model.axis_m[-1].tolist()},
        "anchors": [{"id": a.id, "position_m": list(a.position_m)} for a in site.anchors],
        "machines": machines, "units": units, "modes": {str(k): v for k, v in MODE_NAMES.items()},
        "methane_limit_pct": cmds.methane_limit_pct,
        "stale_after_s": site.dashboard.stale_after_s, "history_s": site.dashboard.history_s,
        "viewing": site.dashboard.viewing, "commands_enabled": commands_enabled,
    }  # fmt: skip
