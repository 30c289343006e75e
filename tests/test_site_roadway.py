"""The roadway of a site (issue 20): [site.roadway] in the site file, "roadway" in ANCHORS.json,
the old keys converted, and a clear error naming the key for each bad input (exit 2)."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from roadtwin.config import load_site, parse_site
from roadtwin.errors import ConfigError, InputError
from roadtwin.formats import read_anchors
from roadtwin.geometry.roadway import Roadway, station

REPO = Path(__file__).resolve().parents[1]

#: A straight 40 m roadway, 5 m wide, 3.5 m high, floor at z 0; anchors on the roof.
ROOF = [[x, (-1.5 if i % 2 else 1.5), 3.4] for i, x in enumerate(range(0, 41, 10))]


def _site(roadway: str = "", anchors: list[list[float]] | None = None, extra: str = "",
          tags: str = "E = [-1.9, 0.9, 1.6], F = [1.2, 0.9, 1.6], G = [-1.9, -0.9, 1.6]",
          ) -> dict[str, Any]:
    import tomllib

    anchors = ROOF if anchors is None else anchors
    text = f'[site]\nname = "rw"\n{extra}\n'
    if roadway:
        text += f"[site.roadway]\n{roadway}\n"
    for i, p in enumerate(anchors):
        text += f'[[anchors]]\nid = "A{i}"\nposition_m = {list(map(float, p))}\n'
    text += f'[[machines]]\nid = "RH1"\ntags = {{ {tags} }}\n'
    text += "[bus]\nmode = \"peer\"\n"
    return tomllib.loads(text)


GOOD = "axis_m = [[0.0, 0.0, 0.0], [40.0, 0.0, 0.0]]\nwidth_m = 5.0\nheight_m = 3.5"


def test_site_roadway_loads_and_allows_roof_only_anchors() -> None:
    site = parse_site(_site(GOOD), "s.toml")
    assert isinstance(site.roadway, Roadway)
    np.testing.assert_array_equal(site.roadway.axis_m, [[0, 0, 0], [40, 0, 0]])
    assert (site.roadway.width_m, site.roadway.height_m) == (5.0, 3.5)
    # the same anchors without a roadway: coplanar, refused as before
    with pytest.raises(ConfigError, match="coplanar"):
        parse_site(_site(""), "s.toml")


def test_example_site_has_its_roadway() -> None:
    site = load_site(REPO / "deploy" / "site.example.toml")
    assert site.roadway is not None and site.roadway.length_m == pytest.approx(100.0)


def test_the_default_site_is_the_lab_room_as_a_roadway() -> None:
    """The embedded lab's roadway is its room (3 m x 3 m, floor z = 0): every anchor within
    it, and the simulated machine's tags inside it all along the travel (the pose filter
    holds the body inside the roadway: a wrong room would pull a true pose)."""
    from roadtwin.sim.generate import simulate
    from roadtwin.sim.site import PAPER_ROADWAY, paper_lab
    from roadtwin.site_roadway import outside_by

    site = load_site(None)
    rw = site.roadway
    assert rw is not None and (rw.width_m, rw.height_m) == (3.0, 3.0)
    assert rw == PAPER_ROADWAY  # the one `roadtwin evaluate` and the filter's tests use
    assert np.all(outside_by(rw, np.array([a.position_m for a in site.anchors])) <= 1e-9)
    sim = simulate(paper_lab(), seed=1)
    tags = sim.truth.tag_pos_m
    assert tags[:, 0].min() < 1.0 and tags[:, 0].max() > 4.5  # the whole travel
    assert outside_by(rw, tags).max() == 0.0
    st = station(rw, tags)  # and not on a wall: at least 0.15 m in from each side and end
    assert np.abs(st.transverse_m).max() < rw.width_m / 2 - 0.15
    assert 0.15 < st.vertical_m.min() and st.vertical_m.max() < rw.height_m - 0.15
    assert 0.15 < st.chainage_m.min() and st.chainage_m.max() < rw.length_m - 0.15


@pytest.mark.parametrize(("roadway", "key", "what"), [
    ("axis_m = [[0.0, 0.0, 0.0]]\nwidth_m = 5.0\nheight_m = 3.5", "site.roadway.axis_m",
     "at least 2 points"),
    ("axis_m = []\nwidth_m = 5.0\nheight_m = 3.5", "site.roadway.axis_m", "at least 2 points"),
    ("axis_m = [[0.0, 0.0, 0.0], [40.0, 0.0, 0.0]]\nwidth_m = 0.0\nheight_m = 3.5",
     "site.roadway.width_m", "> 0"),
    ("axis_m = [[0.0, 0.0, 0.0], [40.0, 0.0, 0.0]]\nwidth_m = 5.0\nheight_m = 0",
     "site.roadway.height_m", "> 0"),
    ("axis_m = [[0.0, 0.0, 0.0], [40.0, 0.0]]\nwidth_m = 5.0\nheight_m = 3.5",
     "site.roadway.axis_m[1]", "x, y, z"),
    ("axis_m = [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]\nwidth_m = 5.0\nheight_m = 3.5",
     "site.roadway.axis_m", "same x, y"),
    ("axis_m = [[0.0, 0.0, 0.0], [40.0, 0.0, 0.0]]\nwidth_m = 5.0", "site.roadway.height_m",
     "missing"),
    (GOOD + "\nradius_m = 2.0", "site.roadway.radius_m", "unknown key"),
])
def test_bad_roadway_names_the_key(roadway: str, key: str, what: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_site(_site(roadway), "s.toml")
    assert str(err.value).startswith(f"s.toml: {key}: ") and what in str(err.value)


def test_anchor_outside_the_roadway_is_an_error() -> None:
    anchors = [*ROOF, [20.0, 4.0, 2.0]]  # 1.5 m beyond the left wall (margin 0.5 m)
    with pytest.raises(ConfigError, match=r"anchors\[5\]\.position_m: anchor is 1\.50 m outside"):
        parse_site(_site(GOOD, anchors), "s.toml")
    # within the margin: fine (a bolt in the rib)
    parse_site(_site(GOOD, [*ROOF, [20.0, 2.8, 2.0]]), "s.toml")
    with pytest.raises(ConfigError, match=r"anchors\[5\]\.position_m: anchor is 1\.00 m outside"):
        parse_site(_site(GOOD, [*ROOF, [20.0, 0.0, 4.5]]), "s.toml")  # above the roof


def test_machine_that_cannot_fit_is_an_error() -> None:
    wide = "E = [-1.9, 3.0, 1.6], F = [1.2, 3.0, 1.6], G = [-1.9, -3.0, 1.6], H = [4.0, -3.0, 1.6]"
    with pytest.raises(ConfigError, match=r"machines\[0\]\.tags: the tags span .* between the walls"):
        parse_site(_site(GOOD, tags=wide), "s.toml")
    tall = "E = [-1.9, 0.9, 0.0], F = [1.2, 0.9, 4.0], G = [-1.9, -0.9, 1.6]"
    with pytest.raises(ConfigError, match=r"machines\[0\]\.tags: .* under the roof"):
        parse_site(_site(GOOD, tags=tall), "s.toml")
    # long but narrow fits (it turns along the roadway)
    long = "E = [-6.0, 0.9, 1.6], F = [6.0, 0.9, 1.6], G = [-6.0, -0.9, 1.6]"
    parse_site(_site(GOOD, tags=long), "s.toml")


def test_old_keys_are_converted_with_a_warning(caplog: pytest.LogCaptureFixture) -> None:
    lab = [[0.0, 0.0, 2.8], [5.0, 0.0, 0.3], [5.0, 3.0, 2.8], [0.0, 3.0, 0.3]]
    data = _site("", lab, tags="E = [-0.75, 0.75, 0.35], F = [0.75, 0.75, 0.35], "
                 "G = [-0.75, -0.75, 0.35]")
    data["dashboard"] = {"roadway_width_m": 3.0, "roadway_height_m": 3.0, "roadway_length_m": 5.0}
    with caplog.at_level(logging.WARNING, logger="roadtwin.config"):
        site = parse_site(data, "old.toml")
    assert "deprecated" in caplog.text and "[site.roadway] axis_m = " in caplog.text
    road = site.roadway
    assert road is not None
    np.testing.assert_allclose(road.axis_m, [[0, 1.5, 0], [5, 1.5, 0]])
    assert (road.width_m, road.height_m) == (3.0, 3.0)
    # the axis line of [site]: the roadway follows it
    data = _site("", [*ROOF[:4], [35.0, 0.0, 1.0]],
                 extra="axis_start_m = [0.0, 0.0, 0.0]\naxis_end_m = [40.0, 0.0, 0.0]")
    site = parse_site(data, "old.toml")
    assert site.roadway is not None
    np.testing.assert_allclose(site.roadway.axis_m, [[0, 0, 0], [40, 0, 0]])
    assert site.roadway.width_m == pytest.approx(3.0) and site.roadway.height_m == 3.4
    # both the old and the new: an error that says what to remove
    data = _site(GOOD, extra="axis_start_m = [0.0, 0.0, 0.0]\naxis_end_m = [40.0, 0.0, 0.0]")
    with pytest.raises(ConfigError, match=r"site\.axis_start_m: replaced by \[site\.roadway\]"):
        parse_site(data, "both.toml")


def test_collinear_anchors_refused_even_with_a_roadway() -> None:
    line = [[x, 0.0, 3.4] for x in range(0, 41, 10)]
    with pytest.raises(ConfigError, match="anchors: all anchors are collinear"):
        parse_site(_site(GOOD, line), "s.toml")


def _anchors_json(tmp_path: Path, roadway: object, anchors: list[list[float]] | None = None
                  ) -> Path:
    doc: dict[str, object] = {"frame": "roadway", "anchors": [
        {"id": f"A{i}", "position": p} for i, p in enumerate(anchors or ROOF)]}
    if roadway is not None:
        doc["roadway"] = roadway
    path = tmp_path / "anchors.json"
    path.write_text(json.dumps(doc))
    return path


def test_anchors_json_roadway(tmp_path: Path) -> None:
    road = {"axis_m": [[0, 0, 0], [20, 0, 0.2], [40, 1, 0.4]], "width_m": 5, "height_m": 3.5}
    anchors = read_anchors(_anchors_json(tmp_path, road))
    assert anchors.roadway is not None and anchors.roadway.axis_m.shape == (3, 3)
    assert read_anchors(_anchors_json(tmp_path, None)).roadway is None


@pytest.mark.parametrize(("road", "anchors", "where"), [
    ({"axis_m": [[0, 0, 0]], "width_m": 5, "height_m": 3.5}, None, "roadway.axis_m"),
    ({"axis_m": [[0, 0, 0], [40, 0, 0]], "width_m": 0, "height_m": 3.5}, None, "roadway.width_m"),
    ({"axis_m": [[0, 0, 0], [40, 0, 0]], "width_m": 5, "height_m": -1}, None, "roadway.height_m"),
    ({"axis_m": [[0, 0, 0], [40, 0, 0]], "width_m": 5, "height_m": 3.5},
     [*ROOF, [60.0, 0.0, 2.0]], "anchors[5].position"),
    ("flat", None, "roadway"),
])
def test_anchors_json_bad_roadway(tmp_path: Path, road: object, anchors: Any, where: str) -> None:
    path = _anchors_json(tmp_path, road, anchors)
    with pytest.raises(InputError) as err:
        read_anchors(path)
    assert err.value.where == f"{path}: {where}"


def test_locate_exits_2_on_a_bad_roadway(tmp_path: Path) -> None:
    path = _anchors_json(tmp_path, {"axis_m": [[0, 0, 0], [40, 0, 0]], "width_m": 0,
                                    "height_m": 3.5})
    tdoa = tmp_path / "tdoa.csv"
    tdoa.write_text("t,tag,anchor_a,anchor_b,tdoa_m\n0,T,A0,A1,0.5\n")
    proc = subprocess.run(
        [sys.executable, "-m", "roadtwin.cli", "locate", "--anchors", str(path), "--input",
         str(tdoa), "--output", str(tmp_path / "fixes.csv")],
        capture_output=True, text=True, check=False)
    assert proc.returncode == 2, proc.stderr
    assert "roadway.width_m" in proc.stderr and "must be > 0" in proc.stderr


@pytest.mark.parametrize(("roadway", "key"), [
    ("axis_m = [[0.0, 0.0, 0.0]]\nwidth_m = 5.0\nheight_m = 3.5", "site.roadway.axis_m"),
    ("axis_m = [[0.0, 0.0, 0.0], [40.0, 0.0, 0.0]]\nwidth_m = 0.0\nheight_m = 3.5",
     "site.roadway.width_m"),
])
def test_a_service_exits_2_on_a_bad_roadway(tmp_path: Path, roadway: str, key: str) -> None:
    text = f'[site]\nname = "rw"\n[site.roadway]\n{roadway}\n'
    for i, p in enumerate(ROOF):
        text += f'[[anchors]]\nid = "A{i}"\nposition_m = {list(map(float, p))}\n'
    text += '[bus]\nmode = "peer"\n'
    path = tmp_path / "site.toml"
    path.write_text(text)
    proc = subprocess.run([sys.executable, "-m", "roadtwin.cli", "service", "locator",
                           "--config", str(path)], capture_output=True, text=True,
                          timeout=120, check=False)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert f"{path}: {key}: " in proc.stderr
