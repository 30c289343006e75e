"""The ready-made roadway sites in deploy/sites/ load, pass `roadtwin check`, and are the
simulator's roadway scenarios (anchors, machines, roadway), so a user's `roadtwin up --config
deploy/sites/NAME.toml` runs the layout the benchmarks measure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from roadtwin.cli import main
from roadtwin.config import load_site
from roadtwin.sim.site import roadway_100, roof_only

SITES = Path(__file__).resolve().parents[1] / "deploy" / "sites"


@pytest.mark.parametrize(("name", "scenario"), [("roadway-100", roadway_100),
                                                ("roof-only", roof_only)])
def test_site_file_is_the_scenario(name: str, scenario) -> None:  # type: ignore[no-untyped-def]
    path = SITES / f"{name}.toml"
    assert main(["check", "--config", str(path)]) == 0
    site, sc = load_site(path), scenario()
    assert site.roadway is not None and sc.roadway is not None
    np.testing.assert_allclose(site.roadway.axis_m, sc.roadway.axis_m)
    assert (site.roadway.width_m, site.roadway.height_m) == (sc.roadway.width_m,
                                                             sc.roadway.height_m)
    assert [a.id for a in site.anchors] == [a.id for a in sc.anchors]
    np.testing.assert_allclose([a.position_m for a in site.anchors],
                               [a.position for a in sc.anchors], atol=1e-6)  # 6 decimals
    assert [m.id for m in site.machines] == [m.id for m in sc.machines]
    for m, s in zip(site.machines, sc.machines, strict=True):
        assert sorted(m.tags) == sorted(s.tags)
        np.testing.assert_allclose([m.tags[t] for t in sorted(m.tags)],
                                   [s.tags[t] for t in sorted(m.tags)], atol=1e-9)
