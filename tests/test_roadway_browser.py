"""The twin view of a site with a roadway model ([site.roadway], issue 20) in headless Chromium:
the page draws the roadway segment by segment without a console error."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest

from dashboard_fixtures import DashRig, pose
from roadtwin.config import load_site
from test_dashboard_browser import CHROMEDRIVER, CHROMIUM, NON_BLANK, start_chromium, wait_js

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(
        not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()),
        reason="needs Debian's chromium and chromium-driver",
    ),
]

#: The lab's anchors (y 0 and 3, z 0.3 and 2.8) inside a slightly bent, graded roadway.
ROADWAY = {"axis_m": [[0.0, 1.5, 0.0], [2.5, 1.5, 0.05], [5.0, 1.6, 0.0]], "width_m": 3.2,
           "height_m": 3.0}  # fmt: skip


def test_the_twin_view_draws_the_roadway_model(tmp_path: Path) -> None:
    from roadtwin.up import dump_toml  # the writer the fixtures use

    rig = DashRig(tmp_path, with_plc=False)
    data = tomllib.loads(rig.site_path.read_text())
    data["site"]["roadway"] = ROADWAY
    rig.site_path.write_text(dump_toml(data))
    rig.site = load_site(rig.site_path)
    assert rig.site.roadway is not None
    driver: Any = None
    try:
        rig.start()
        driver = start_chromium(tmp_path / "profile")
        driver.set_page_load_timeout(60)
        rig.bus.put(pose(rig.site.name, "RH1", 2.0))
        driver.get(rig.origin + "/")
        wait_js(driver, "return window.__twin && window.__twin.site && window.__twin.frames > 10")
        segments = driver.execute_script("return window.__twin.site.roadway.segments.length")
        assert segments == 2
        share, colours, w, h = driver.execute_script(NON_BLANK)
        assert w > 100 and h > 100 and share > 0.05 and colours > 8, (share, colours)
        driver.save_screenshot(str(tmp_path / "roadway.png"))
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == []
    finally:
        if driver is not None:
            driver.quit()
        rig.close()
