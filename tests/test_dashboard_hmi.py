"""The operator's screen in a real browser (Debian's headless Chromium, software WebGL) against
the secured pipeline of tests/dashboard_fixtures.py: a real OPC UA simulator and plc-collector,
twin-store (SQLite), the dashboard.

Checked: a pose 10 s old is shown stale (pill, selector, panel, ghosted model) while poses keep
arriving, with the pipeline's lag; a PLC outage greys the PLC values and raises one alarm;
each alarm the simulator raises on demand appears in the summary with its priority, is
acknowledged by the logged-in operator and audited in the store's alarm_event table, and a
shelve needs a reason; the chart axes carry units; on a 100 m roadway with 3 machines the
camera frames the selected one (its size on screen above a bound) in every preset, above the
floor. Screenshots go to the test's tmp dir, and to $ROADTWIN_DOC_SCREENSHOTS (docs/img) when
set, downscaled for docs/dashboard.md."""

from __future__ import annotations

import asyncio
import math
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from dashboard_fixtures import WAIT_S, DashRig, pose
from netutil import until
from roadtwin.dashboard.alarms import read_events
from roadtwin.plc.sim_server import SIM_ALARMS
from test_dashboard_browser import (
    CHROMEDRIVER,
    CHROMIUM,
    check_requests_and_console,
    start_chromium,
    text_of,
    wait_js,
)

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(
        not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)),
        reason="needs Debian's chromium and chromium-driver",
    ),
]

NS = 1_000_000_000
#: The selected machine must cover at least this share of the 3D view's width (not a few
#: pixels at the far end of the roadway).
MIN_SCREEN_SHARE = 0.15
DOC_WIDTH_PX = 1000


#: The screenshots docs/dashboard.md shows (the others stay in the test's tmp dir).
DOC_SHOTS = ("lab", "roadway-3-machines", "roadway", "plc-outage")


def screenshot(driver: Any, tmp: Path, name: str) -> None:
    """The page as PNG in tmp; DOC_SHOTS downscaled and palette-quantised into
    $ROADTWIN_DOC_SCREENSHOTS (docs/img)."""
    path = tmp / f"{name}.png"
    driver.save_screenshot(str(path))
    out = os.environ.get("ROADTWIN_DOC_SCREENSHOTS")
    if out and name in DOC_SHOTS:
        from PIL import Image

        img = Image.open(path).convert("RGB")
        h = round(img.height * DOC_WIDTH_PX / img.width)
        img = img.resize((DOC_WIDTH_PX, h), Image.Resampling.LANCZOS).quantize(96)
        Path(out).mkdir(parents=True, exist_ok=True)
        img.save(Path(out) / f"{name}.png", optimize=True)


class Poses:
    """MachinePoses at 10 Hz on the bus: machine -> (x, y, age_s), until stopped."""

    def __init__(self, rig: DashRig, **machines: tuple[float, float, float]) -> None:
        self.rig = rig
        self.machines = dict(machines)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.wait(0.1):
            for m, (x, y, age_s) in list(self.machines.items()):
                t = time.time_ns() - int(age_s * NS)
                self.rig.bus.put(pose(self.rig.site.name, m, x, y_m=y, heading=2.0, t_ns=t,
                                      z_m=0.6))  # fmt: skip

    def __enter__(self) -> Poses:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5)


def on_sim(rig: DashRig, fn: Any, *args: Any) -> Any:
    """Run ``fn(*args)`` (a PlcSim method) on the simulator's event loop and wait for it."""
    sim = rig.sim
    if asyncio.iscoroutinefunction(fn):
        return asyncio.run_coroutine_threadsafe(fn(*args), sim.loop).result(WAIT_S)
    done = threading.Event()
    sim.loop.call_soon_threadsafe(lambda: (fn(*args), done.set()))
    assert done.wait(WAIT_S)
    return None


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    driver = start_chromium(tmp_path_factory.mktemp("chromium-profile"))
    try:
        driver.set_page_load_timeout(WAIT_S)
        yield driver
    finally:
        driver.quit()


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DashRig]:
    rig = DashRig(tmp_path_factory.mktemp("hmi-lab"), with_plc=True, machines=2,
                  dashboard={"plc_stale_after_s": 3.0})  # fmt: skip
    try:
        rig.start()
        yield rig
    finally:
        rig.close()


def login(driver: Any, rig: DashRig) -> None:
    from selenium.webdriver.common.by import By

    driver.find_element(By.ID, "login-user").send_keys("operator")
    driver.find_element(By.ID, "login-password").send_keys(rig.password)
    driver.find_element(By.ID, "login-button").click()
    wait_js(driver, "return document.getElementById('user-name').textContent.includes('operator')")


def open_page(driver: Any, rig: DashRig) -> None:
    for log in ("performance", "browser"):  # what earlier pages (other origins) left
        driver.get_log(log)
    driver.get(rig.origin + "/")
    wait_js(driver, "return window.__twin && window.__twin.site && window.__twin.frames > 5")


def test_a_pose_10_s_old_is_stale_while_poses_keep_arriving(lab: DashRig, browser: Any,
                                                           tmp_path: Path) -> None:  # fmt: skip
    driver = browser
    open_page(driver, lab)
    with Poses(lab, RH1=(2.0, 1.5, 0.0)) as pub:
        wait_js(driver, "return window.__twin.state === 'live'")
        assert "live" in text_of(driver, "conn")
        assert not driver.execute_script("return window.__twin.ghosted().RH1")
        pub.machines["RH1"] = (2.5, 1.5, 10.0)  # the pipeline lags: poses arrive 10 s late
        wait_js(driver, "return window.__twin.state === 'stale'")
        received = lab.counters()["messages.received"]
        wait_js(driver, "return document.getElementById('conn').textContent.includes('lag')")
        conn = text_of(driver, "conn")
        assert conn.startswith("STALE: pose 1") and "pipeline lag 10" in conn, conn
        assert lab.counters()["messages.received"] > received  # while messages keep arriving
        option = driver.execute_script(
            "return document.getElementById('machine-select').options[0].textContent")
        assert option.startswith("RH1 (stale 1"), option
        assert driver.execute_script("return document.getElementById('pose-panel').dataset.state") == "stale"
        assert "(lag 10" in text_of(driver, "pose-age")
        assert driver.execute_script("return window.__twin.ghosted().RH1")
        # the pose values are greyed and hatched
        bg = driver.execute_script("return getComputedStyle(document.getElementById('pose-x'))"
                                   ".backgroundImage")  # fmt: skip
        assert "repeating-linear-gradient" in bg
        # the stale data is one alarm
        wait_js(driver, "return document.querySelector('#alarm-table tr[data-alarm=\"RH1:pose_stale\"]')")
        screenshot(driver, tmp_path, "stale")
        pub.machines["RH1"] = (2.5, 1.5, 0.0)
        wait_js(driver, "return window.__twin.state === 'live' && !window.__twin.ghosted().RH1")


def test_a_plc_outage_greys_the_plc_values(lab: DashRig, browser: Any, tmp_path: Path) -> None:
    driver = browser
    open_page(driver, lab)
    wait_js(driver, "return window.__twin.plcState.RH1 === 'good'")
    row = "#plc-table tr[data-name=\"methane_pct\"]"
    wait_js(driver, f"return document.querySelector('{row}')")
    assert driver.execute_script(f"return document.querySelector('{row}').className") == ""
    # the grouped panel: human labels, units, the limit beside the value, requests apart
    groups = driver.execute_script("return [...document.querySelectorAll('#plc-table table')]"
                                   ".map(t => t.dataset.group)")  # fmt: skip
    assert groups[:4] == ["cutting", "travel", "hydraulics", "environment"], groups
    methane = driver.execute_script(f"return [...document.querySelector('{row}').cells]"
                                    ".map(c => c.textContent)")  # fmt: skip
    assert methane[0] == "Methane concentration at the machine" and methane[2] == "%"
    assert methane[3] == "≤ 1", methane
    assert driver.execute_script("return document.querySelector('#plc-table table[data-group=\"commands\"] "
                                 "tr[data-name=\"stop_cutting\"]') !== null")  # fmt: skip
    # a sensor gone bad (OPC UA quality): that value struck through, not judged for alarms
    from asyncua import ua

    on_sim(lab, lab.sim.set_status, "RH1", "methane_pct", ua.StatusCodes.BadSensorFailure)
    on_sim(lab, lab.sim.override, "RH1", "methane_pct", 3.0)
    try:
        wait_js(driver, f"return document.querySelector('{row}').className === 'bad'")
        wait_js(driver, "return window.__twin.plcState.RH1 === 'bad'")
        assert "PLC BAD" in text_of(driver, "plc-pill")
        assert not driver.execute_script(
            "return document.querySelector('#alarm-table tr[data-alarm=\"RH1:methane\"]')")
    finally:
        on_sim(lab, lab.sim.set_status, "RH1", "methane_pct", None)
        on_sim(lab, lab.sim.override, "RH1", "methane_pct", None)
    wait_js(driver, f"return document.querySelector('{row}').className === ''")
    on_sim(lab, lab.sim.drop_out)
    try:
        state = wait_js(driver, "const s = window.__twin.plcState.RH1; "
                        "return (s === 'lost' || s === 'stale') && s")  # fmt: skip
        wait_js(driver, f"return document.querySelector('{row}').className === 'invalid'")
        assert driver.execute_script("return document.getElementById('plc-panel').dataset.state") in ("lost", "stale")
        assert "PLC" in text_of(driver, "plc-status") and "old" in text_of(driver, "plc-status")
        colour = driver.execute_script(f"return getComputedStyle(document.querySelector('{row} td.val')).color")
        assert colour == "rgb(128, 134, 142)", colour  # greyed
        # one alarm for the cause, not one per value
        wait_js(driver, "return document.querySelector('#alarm-table tr[data-alarm=\"RH1:plc_comm\"]')")
        wait_js(driver, "return window.__twin.plcState.RH1 === 'lost'")  # the collector's Health
        assert "LINK LOST" in text_of(driver, "plc-pill")
        driver.execute_script("document.getElementById('plc-panel').scrollIntoView()")
        screenshot(driver, tmp_path, "plc-outage")
        print(f"\nPLC values {state} first, then lost (collector Health)")
    finally:
        on_sim(lab, lab.sim.come_back)
    wait_js(driver, "return window.__twin.plcState.RH1 === 'good'")
    wait_js(driver, f"return document.querySelector('{row}').className === ''")
    # the outage is a gap in the PLC chart, not a line across it
    wait_js(driver, "return window.__twin.charts.gaps().plc >= 1")


#: Simulator alarm -> (alarm code on the screen, priority).
EXPECTED = {"methane": ("methane", "high"), "estop": ("estop", "high"),
            "fault": ("fault", "medium"), "hydraulic": ("hydraulic", "medium"),
            "oil": ("oil", "medium")}  # fmt: skip


def test_each_simulated_alarm_is_shown_acknowledged_and_audited(lab: DashRig, browser: Any,
                                                                tmp_path: Path) -> None:  # fmt: skip
    from selenium.webdriver.common.by import By

    assert set(EXPECTED) == set(SIM_ALARMS)
    driver = browser
    open_page(driver, lab)
    login(driver, lab)
    for name, (code, priority) in EXPECTED.items():
        on_sim(lab, lab.sim.raise_alarm, "RH1", name)
        sel = f'#alarm-table tr[data-alarm="RH1:{code}"]'
        wait_js(driver, f"return document.querySelector('{sel}')?.dataset.state === 'active_unacked'")
        tr = driver.find_element(By.CSS_SELECTOR, sel)
        assert tr.get_attribute("data-priority") == priority
        cells = tr.find_elements(By.TAG_NAME, "td")
        assert cells[0].text == priority and cells[2].text == "RH1"
        assert len(cells[1].text) == 8 and cells[1].text.count(":") == 2  # hh:mm:ss
        if name == "methane":
            assert "1.60 %" in cells[3].text and "limit 1" in cells[3].text
            screenshot(driver, tmp_path, "alarms")
        tr.find_element(By.CSS_SELECTOR, 'button[data-action="ack"]').click()
        wait_js(driver, f"return document.querySelector('{sel}')?.dataset.state === 'active'")
        on_sim(lab, lab.sim.clear_alarm, "RH1", name)
        wait_js(driver, f"return document.querySelector('{sel}') === null")
    # a shelve needs a reason; shelved, it leaves the summary
    on_sim(lab, lab.sim.raise_alarm, "RH1", "oil")
    sel = '#alarm-table tr[data-alarm="RH1:oil"]'
    wait_js(driver, f"return document.querySelector('{sel}')?.dataset.state === 'active_unacked'")
    driver.find_element(By.CSS_SELECTOR, f'{sel} button[data-action="shelve"]').click()
    form = driver.find_element(By.CSS_SELECTOR, "#alarm-table tr.shelve-form")
    form.find_element(By.CSS_SELECTOR, ".shelve-ok").click()
    assert "reason" in text_of(driver, "alarm-feedback")
    form.find_element(By.CSS_SELECTOR, ".shelve-reason").send_keys("cooler under repair")
    form.find_element(By.CSS_SELECTOR, ".shelve-ok").click()
    wait_js(driver, f"return document.querySelector('{sel}')?.dataset.state === 'shelved'")
    on_sim(lab, lab.sim.clear_alarm, "RH1", "oil")
    # the event log on the page, and the audit in the store (alarm_event, migration 0009)
    wait_js(driver, "return document.querySelectorAll('#alarm-log li[data-event=\"ack\"]').length >= 5")

    def stored() -> list[dict[str, Any]]:
        return read_events(lab.site.store.sqlite_path)

    rows: list[dict[str, Any]] = []

    def audited() -> bool:
        rows[:] = stored()
        acks = sum(r["event"] == "ack" for r in rows)
        return acks >= 5 and any(r["event"] == "shelve" for r in rows)

    until(audited, "the store has not audited 5 acks and the shelve", WAIT_S, 0.2)
    acks = {(r["alarm"], r["operator"]) for r in rows if r["event"] == "ack"}
    assert acks >= {(code, "operator") for code, _ in EXPECTED.values()}, acks
    raised = {r["alarm"]: r["priority"] for r in rows if r["event"] == "raise"}
    assert all(raised[code] == prio for code, prio in EXPECTED.values()), raised
    shelve = [r for r in rows if r["event"] == "shelve"]
    assert shelve[0]["operator"] == "operator" and "cooler under repair" in shelve[0]["reason"]
    assert lab.counters()["alarms.store_errors"] == 0
    check_requests_and_console(driver, lab.origin)


def test_chart_axes_carry_units(lab: DashRig, browser: Any, tmp_path: Path) -> None:
    driver = browser
    open_page(driver, lab)
    with Poses(lab, RH1=(3.0, 1.6, 0.0)) as pub:
        wait_js(driver, "return window.__twin.state === 'live'")
        for i in range(40):  # the machine drives and sways for the screenshot (not asserted)
            pub.machines["RH1"] = (2.0 + 0.05 * i, 1.5 + 0.1 * math.sin(i / 4), 0.0)
            time.sleep(0.15)
        axes = driver.execute_script("return window.__twin.charts.axes()")
        screenshot(driver, tmp_path, "lab")
    assert axes["offsets"][0].startswith("time") and axes["offsets"][1].endswith("(m)"), axes
    assert axes["angles"][1].endswith("(°)"), axes
    assert [a[-3:] for a in axes["plc"][1:]] == ["(A)", "(%)"], axes
    # the charts are drawn by uPlot, served from node_modules like three.js
    assert driver.execute_script("return document.querySelectorAll('#charts .uplot').length") == 3


@pytest.fixture(scope="module")
def roadway(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DashRig]:
    rig = DashRig(tmp_path_factory.mktemp("hmi-roadway"), with_plc=True, machines=3,
                  site={"roadway": {"axis_m": [[0.0, 1.5, 0.0], [100.0, 1.5, 0.0]],
                                    "width_m": 5.0, "height_m": 3.5}},
                  dashboard={"face_chainage_m": 100.0, "design_height_m": 0.6})  # fmt: skip
    try:
        rig.start()
        yield rig
    finally:
        rig.close()


def test_the_camera_frames_the_selected_machine_on_a_100_m_roadway(roadway: DashRig, browser: Any,
                                                                    tmp_path: Path) -> None:  # fmt: skip
    driver = browser
    open_page(driver, roadway)
    assert driver.execute_script("return window.__twin.site.roadway_model.axis_m[1][0]") == 100.0
    with Poses(roadway, RH1=(82.0, 1.85, 0.0), RH2=(50.0, 1.4, 0.0), RH3=(20.0, 1.55, 0.0)):
        wait_js(driver, "return window.__twin.state === 'live' && window.__twin.drawn.RH3")
        for machine in ("RH1", "RH3"):
            driver.execute_script("const s = document.getElementById('machine-select'); "
                                  f"s.value = '{machine}'; s.dispatchEvent(new Event('change'))")  # fmt: skip
            for view in ("chase", "plan", "side", "rear"):
                driver.execute_script(f"document.querySelector('#view-tools button[data-view=\"{view}\"]').click()")
                size = wait_js(driver, f"const s = window.__twin.screenSize('{machine}'); "
                               f"return window.__twin.view === '{view}' && s && s.w > 0 && s")  # fmt: skip
                share = size["w"] / size["vw"]
                assert share > MIN_SCREEN_SHARE, (machine, view, size)
                assert 0 < size["cx"] < size["vw"] and 0 < size["cy"] < size["vh"], (view, size)
                cam = driver.execute_script("return window.__twin.camera()")
                assert cam["y"] > cam["floorY"], (view, cam)
                if machine == "RH1" and view == "chase":
                    screenshot(driver, tmp_path, "roadway")
        # level 1: every machine, its data state, chainage, offset and alarms, in one table
        wait_js(driver, "return document.querySelector('#overview tr[data-machine=\"RH1\"] td.alarms')"
                ".dataset.priority === 'low'")  # fmt: skip
        rows = driver.execute_script("return [...document.querySelectorAll('#overview tbody tr')]"
                                     ".map(r => [...r.cells].map(c => c.textContent))")  # fmt: skip
        assert [r[:4] for r in rows] == [["RH1", "live", "82.0 m", "+0.35 m"],
                                         ["RH2", "live", "50.0 m", "-0.10 m"],
                                         ["RH3", "live", "20.0 m", "+0.05 m"]], rows  # fmt: skip
        # the guidance against the straight 100 m axis: chainage, offset (left +), the face
        wait_js(driver, "return document.getElementById('g-chainage').textContent === '20.00 m'")
        assert text_of(driver, "g-transverse") == "+0.050 m L"
        assert text_of(driver, "g-face") == "80.00 m"
        assert not driver.execute_script(
            "return document.querySelector('#guidance-table tr[data-g=\"transverse\"]').classList.contains('out')")
        driver.execute_script("const s = document.getElementById('machine-select'); "
                              "s.value = 'RH1'; s.dispatchEvent(new Event('change'))")  # fmt: skip
        wait_js(driver, "return document.getElementById('g-transverse').textContent === '+0.350 m L'")
        assert driver.execute_script(  # 0.35 m > 0.15 m: out of tolerance, coloured
            "return document.querySelector('#guidance-table tr[data-g=\"transverse\"]').classList.contains('out')")
        wait_js(driver, "return document.querySelector('#alarm-table tr[data-alarm=\"RH1:off_course\"]')")
        # history: the slider scrubs the selected machine back through the store's poses
        wait_js(driver, "const r = document.getElementById('scrub-range'); r.value = 0; "
                "r.dispatchEvent(new Event('input')); return window.__twin.scrub !== null "
                "&& document.getElementById('scrub-time').textContent.startsWith('HISTORY')")  # fmt: skip
        wait_js(driver, "return window.__twin.ghosted().RH1")  # drawn as history, ghosted
        driver.execute_script("document.getElementById('scrub-live').click()")
        wait_js(driver, "return window.__twin.scrub === null && !window.__twin.ghosted().RH1")
        driver.execute_script("document.querySelector('#view-tools button[data-view=\"site\"]').click()")
        time.sleep(1.5)  # the charts fill a little for the screenshot (not an assertion)
        screenshot(driver, tmp_path, "roadway-3-machines")
    check_requests_and_console(driver, roadway.origin)
