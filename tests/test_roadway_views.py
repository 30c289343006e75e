"""The roadway model in the views and the store (issue 20): the twin view's scene, the
Foxglove /scene (archive and live share SceneBuilder), site_info and site_axis_point, the
stats' distance advanced along a bent axis."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from foxglove_client import errors
from roadtwin.archive_format import foxglove
from roadtwin.config import SiteConfig, parse_site
from roadtwin.dashboard.scene import axis, scene
from roadtwin.geometry.roadway import Roadway, point_at
from roadtwin.stats.shift import Axis, shift_pose_summary
from roadtwin.twin_store.backend import SQLiteBackend

BENT = {"axis_m": [[0.0, 0.0, 0.0], [20.0, 0.0, 0.4], [40.0, 6.0, 0.2]], "width_m": 5.0,
        "height_m": 3.5}  # fmt: skip


def bent_site() -> SiteConfig:
    road = Roadway(np.array(BENT["axis_m"]), 5.0, 3.5)
    walls = [point_at(road, c, e, v)[0] for c, e, v in
             ((2, 2.4, 2.6), (10, -2.4, 1.8), (18, 0.0, 3.4), (26, 2.4, 2.6), (34, -2.4, 1.8),
              (39, 0.0, 3.4))]  # fmt: skip
    data = {"site": {"name": "bent", "roadway": BENT},
            "anchors": [{"id": f"A{i}", "position_m": p.tolist()} for i, p in enumerate(walls)],
            "machines": [{"id": "RH1", "tags": {"E": [-3.0, 1.0, 1.3], "F": [3.0, 1.0, 1.3],
                                                "G": [-3.0, -1.0, 1.3]}}],
            "bus": {"mode": "peer"}}  # fmt: skip
    return parse_site(data, "bent.toml")


def test_the_twin_views_scene_carries_the_roadway_segments() -> None:
    site = bent_site()
    sc = scene(site, commands_enabled=False)
    road = sc["roadway"]
    assert len(road["segments"]) == 2
    assert road["segments"][1]["start_m"] == BENT["axis_m"][1]
    assert road["width_m"] == 5.0 and road["height_m"] == 3.5
    assert road["axis_m"] == BENT["axis_m"]
    # the box bounds the roadway: walls 2.5 m either side of a centreline bending to y = 6
    assert road["y0"] == pytest.approx(-2.5) and road["y1"] > 6.0 + 2.0
    assert road["z0"] == 0.0 and road["z1"] == pytest.approx(0.4 + 3.5)
    assert axis(site) == (BENT["axis_m"][0], BENT["axis_m"][-1])


def test_the_foxglove_scene_draws_the_roadway_model() -> None:
    site = bent_site()
    assert site.roadway is not None
    builder = foxglove.SceneBuilder({a.id: a.position_m for a in site.anchors},
                                    roadway_model=site.roadway)  # fmt: skip
    (_, _), (_, road) = builder.static(1)
    assert errors(foxglove.SCENE_UPDATE_SCHEMA_NAME, road) == []
    ent = road["entities"][0]
    assert ent["id"] == "roadway" and len(ent["cubes"]) == 8  # floor, 2 walls, roof x 2
    floor0 = ent["cubes"][0]
    assert floor0["pose"]["position"]["x"] == pytest.approx(10.0, abs=1e-3)  # the slab tilts
    assert floor0["size"]["x"] == pytest.approx(np.hypot(20.0, 0.4))
    roof1 = ent["cubes"][7]
    mid1 = (np.array(BENT["axis_m"][1]) + np.array(BENT["axis_m"][2])) / 2
    assert roof1["pose"]["position"]["x"] == pytest.approx(mid1[0], abs=0.2)
    assert roof1["pose"]["position"]["z"] == pytest.approx(mid1[2] + 3.5 + foxglove.SLAB_M / 2,
                                                           abs=0.05)  # fmt: skip
    assert [p["x"] for p in ent["lines"][0]["points"]] == [0.0, 20.0, 40.0]
    # without the model: the box spanned by the anchors, as before
    plain = foxglove.SceneBuilder({a.id: a.position_m for a in site.anchors})
    assert len(plain.static(1)[1][1]["entities"][0]["cubes"]) == 4


def test_the_store_keeps_the_roadway(tmp_path: Path) -> None:
    site = bent_site()
    be = SQLiteBackend(tmp_path / "twin.sqlite")
    be.open()
    be.apply_migrations()
    be.write_site(site, 1_000)
    con = sqlite3.connect(tmp_path / "twin.sqlite")
    info = con.execute("SELECT axis_x0_m, axis_ux, roadway_width_m, roadway_height_m, "
                       "roadway_length_m, axis_source FROM site_info").fetchall()  # fmt: skip
    assert info[0][2:5] == (5.0, 3.5, pytest.approx(20.0 + np.hypot(20.0, 6.0)))
    assert info[0][5] == "site file chord (3 pts)"
    pts = con.execute("SELECT k, x_m, y_m, z_m, chainage_m, in_site_file FROM site_axis_point "
                      "ORDER BY k").fetchall()  # fmt: skip
    assert [p[:4] for p in pts] == [(0, 0.0, 0.0, 0.0), (1, 20.0, 0.0, 0.4), (2, 40.0, 6.0, 0.2)]
    assert pts[2][4] == pytest.approx(20.0 + np.hypot(20.0, 6.0)) and {p[5] for p in pts} == {1}
    # a later site file with a shorter axis: the old point stays, out of the site file
    data = {"site": {"name": "bent", "roadway": {**BENT, "axis_m": BENT["axis_m"][:2]}},
            "anchors": [*({"id": a.id, "position_m": list(a.position_m)} for a in site.anchors
                          if a.position_m[0] < 20.5), {"id": "A9", "position_m": [15, 2.4, 2.6]}],
            "bus": {"mode": "peer"}}  # fmt: skip
    be.write_site(parse_site(data, "bent2.toml"), 2_000)
    pts = con.execute("SELECT k, in_site_file FROM site_axis_point ORDER BY k").fetchall()
    assert pts == [(0, 1), (1, 1), (2, 0)]
    info = con.execute("SELECT axis_source FROM site_info").fetchall()
    assert info == [("site file",)]
    be.close()
    con.close()


def test_distance_advanced_follows_a_bent_axis() -> None:
    """A machine driving 30 m along the bent centreline advances 30 m (a straight axis through
    the first point would give less)."""
    road = Roadway(np.array(BENT["axis_m"]), 5.0, 3.5)
    c = np.linspace(5.0, 35.0, 301)
    p = point_at(road, c, 0.0, 1.0)
    t_ns = (np.arange(len(c)) * 1e9).astype(np.int64)
    pose = pl.LazyFrame({"machine": ["RH1"] * len(c), "t_ns": t_ns, "x_m": p[:, 0],
                         "y_m": p[:, 1], "z_m": p[:, 2], "quality": ["ok"] * len(c)})  # fmt: skip
    straight = shift_pose_summary(pose, 0, int(t_ns[-1]) + 1, Axis(), 5.0)
    bent = shift_pose_summary(pose, 0, int(t_ns[-1]) + 1, Axis(roadway=road), 5.0)
    col = "distance_advanced_m"
    assert bent[col] == pytest.approx(30.0, abs=1e-6)
    assert straight[col] < 29.5
