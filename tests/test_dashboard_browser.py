"""The twin view in a real browser: Debian's headless Chromium (selenium, /usr/bin/chromedriver)
against a running pipeline secured as `roadtwin up` secures it (TLS, operator login, the
gateway key trusted by a real plc-collector on a real OPC UA simulator).

Checked: the page loads with no console error and every request stays on the test server; the
3D canvas draws non-blank pixels; the pose shown follows MachinePoses published on the bus;
the page turns stale when they stop and disconnected when the dashboard goes away, and comes
back live when it returns; a logged-in operator's commands round-trip to CommandResults shown
on the page (executed, and refused by the collector's range check); stop is one click,
start and set-points confirm first, set-points start at the PLC's value and an out-of-range
entry is refused in the form. Screenshots go to the
test's tmp dir. The delays the issue bounds (pose < 1 s, stale < 3 s) are printed here and
measured by tests/bench/bench_dashboard.py, not asserted (no timed assertions)."""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from dashboard_fixtures import WAIT_S, DashRig, pose, rig_fixture
from roadtwin.plc import audit as pa

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(
        not (shutil.which(CHROMIUM) and shutil.which(CHROMEDRIVER)),
        reason="needs Debian's chromium and chromium-driver",
    ),
]


def chromium_options(profile: Path) -> Any:
    from selenium.webdriver.chrome.options import Options

    opts = Options()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--use-gl=swiftshader",
                "--enable-unsafe-swiftshader", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run",
                "--disable-default-apps", "--disable-dev-shm-usage",
                "--ignore-certificate-errors",  # the self-signed certificate `up` makes
                "--window-size=1400,900", f"--user-data-dir={profile}"):  # fmt: skip
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL", "performance": "ALL"})
    return opts


def start_chromium(profile: Path) -> Any:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=chromium_options(profile))


class Publisher:
    """MachinePoses of RH1 at 10 Hz on the bus, x = ``self.x``, until stopped."""

    def __init__(self, rig: DashRig) -> None:
        self.rig = rig
        self.x = 1.0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.wait(0.1):
            self.rig.bus.put(pose(self.rig.site.name, "RH1", self.x, heading=12.0))

    def __enter__(self) -> Publisher:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DashRig]:
    yield from rig_fixture(tmp_path_factory.mktemp("dashb"), with_plc=True, machines=2)


@pytest.fixture(scope="module")
def browser(rig: DashRig, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    driver = start_chromium(tmp_path_factory.mktemp("chromium-profile"))
    try:
        driver.set_page_load_timeout(WAIT_S)
        yield driver
    finally:
        driver.quit()


def wait_js(driver: Any, script: str, timeout_s: float = WAIT_S) -> Any:
    from selenium.webdriver.support.ui import WebDriverWait

    return WebDriverWait(driver, timeout_s, poll_frequency=0.02).until(
        lambda d: d.execute_script(script)
    )


def text_of(driver: Any, element_id: str) -> str:
    return str(driver.execute_script(f"return document.getElementById('{element_id}').textContent"))


NON_BLANK = """
const src = document.getElementById('scene-canvas');
const c = document.createElement('canvas'); c.width = src.width; c.height = src.height;
const g = c.getContext('2d'); g.drawImage(src, 0, 0);
const d = g.getImageData(0, 0, c.width, c.height).data;
const bg = [d[0], d[1], d[2]]; let differ = 0; const colours = new Set();
for (let i = 0; i < d.length; i += 4 * 7) {
  if (Math.abs(d[i] - bg[0]) + Math.abs(d[i+1] - bg[1]) + Math.abs(d[i+2] - bg[2]) > 30) differ++;
  colours.add((d[i] >> 4) * 256 + (d[i+1] >> 4) * 16 + (d[i+2] >> 4));
}
return [differ / (d.length / 28), colours.size, c.width, c.height];
"""


def test_the_twin_view_live(rig: DashRig, browser: Any, tmp_path: Path) -> None:
    driver = browser
    origin = rig.origin
    with Publisher(rig) as pub:
        driver.get(origin + "/")
        wait_js(driver, "return window.__twin && window.__twin.site && window.__twin.frames > 10")
        # the pose shown follows the bus
        pub.x = 2.345
        t0 = time.monotonic()
        wait_js(driver, "return document.getElementById('pose-x').textContent.startsWith('2.345')")
        follow_s = time.monotonic() - t0
        assert wait_js(driver, "return window.__twin.state") == "live"
        assert text_of(driver, "pose-heading").startswith("12.00")
        # the lab has no [site.roadway]: its axis runs down the middle of the anchors' band
        # (y 0 .. 3 m), where the machine drives, not along the wall at y = 0 (issue 21)
        assert text_of(driver, "pose-lateral").startswith("0.000")
        assert text_of(driver, "pose-heading-err").startswith("12.00")
        # the PLC panel: the simulator's running parameters with units
        wait_js(driver, "return document.querySelector('#plc-table tr[data-name=\"methane_pct\"]')")
        unit = driver.execute_script("return document.querySelector("
                                     "'#plc-table tr[data-name=\"cutter_current_a\"] td.unit')"
                                     ".textContent")  # fmt: skip
        assert unit == "A"  # (the table is redrawn at each sample: read it in one go)
        # the canvas is drawn: not one colour
        share, colours, w, h = driver.execute_script(NON_BLANK)
        assert w > 100 and h > 100 and share > 0.05 and colours > 8, (share, colours)
        driver.save_screenshot(str(tmp_path / "live.png"))
        # a second machine: its own panels when selected; back to RH1
        rig.bus.put(pose(rig.site.name, "RH2", 4.0, heading=-30.0, sigma_m=[0.021, 0.034, 0.05],
                         sigma_deg=[0.8, 1.25, 2.5]))  # fmt: skip
        wait_js(driver, "return window.__twin.drawn.RH2 !== undefined")
        driver.execute_script("const s = document.getElementById('machine-select'); "
                              "s.value = 'RH2'; s.dispatchEvent(new Event('change'))")  # fmt: skip
        wait_js(driver, "return document.getElementById('pose-x').textContent.startsWith('4.000')")
        assert text_of(driver, "pose-machine") == "RH2"
        assert text_of(driver, "pose-heading").startswith("-30.00")
        # MachinePose v2's 1-sigma, per axis; RH1's poses carry none: an estimate, marked "~"
        assert text_of(driver, "pose-y") == "1.500 ± 0.034 m"
        assert text_of(driver, "pose-roll") == "-0.50 ± 2.50°"
        options = driver.execute_script("return [...document.getElementById('machine-select')"
                                        ".options].map(o => o.textContent)")  # fmt: skip
        assert options[0].startswith("RH1") and options[1].startswith("RH2"), options
        driver.execute_script("const s = document.getElementById('machine-select'); "
                              "s.value = 'RH1'; s.dispatchEvent(new Event('change'))")  # fmt: skip
        wait_js(driver, "return document.getElementById('pose-x').textContent.startsWith('2.345')")
        assert text_of(driver, "pose-x") == "2.345 ±~ 0.012 m"  # no sigma: the fit RMS, marked
        pub.x = 2.5
    # the data stops: stale
    t1 = time.monotonic()
    wait_js(driver, "return window.__twin.state === 'stale'")
    stale_s = time.monotonic() - t1
    assert "STALE" in text_of(driver, "conn")
    driver.save_screenshot(str(tmp_path / "stale.png"))
    print(f"\npose shown {follow_s * 1000:.0f} ms after its publication (bound 1 s); stale "
          f"{stale_s:.2f} s after the data stopped (bound 3 s); screenshots in {tmp_path}")  # fmt: skip

    # the dashboard goes away: disconnected; it comes back on the same port: live again
    port = rig.port
    rig.stop_dashboard()
    wait_js(driver, "return window.__twin.state === 'disconnected'")
    assert "DISCONNECTED" in text_of(driver, "conn")
    rig.start_dashboard(port)
    with Publisher(rig) as pub:
        pub.x = 3.25
        wait_js(driver, "return window.__twin.state === 'live' && "
                "document.getElementById('pose-x').textContent.startsWith('3.250')")  # fmt: skip

    # nothing left the host, nothing went wrong
    check_requests_and_console(driver, origin)


def check_requests_and_console(driver: Any, origin: str) -> None:
    import json

    urls = driver.execute_script(
        "return performance.getEntriesByType('resource').map(e => e.name)"
        ".concat(performance.getEntriesByType('navigation').map(e => e.name))")  # fmt: skip
    for entry in driver.get_log("performance"):
        m = json.loads(entry["message"])["message"]
        if m["method"] == "Network.requestWillBeSent":
            urls.append(m["params"]["request"]["url"])
        elif m["method"] == "Network.webSocketCreated":
            urls.append(m["params"]["url"])
    assert urls
    ws_origin = origin.replace("https://", "wss://", 1)
    # every request on the network goes to the test server (chrome://, data: and about: are
    # the browser's own pages and inline data, never on the wire)
    network = [u for u in urls if u.split(":", 1)[0] not in ("chrome", "data", "about")]
    foreign = [u for u in network
               if not (u.startswith(origin + "/") or u.startswith(ws_origin + "/"))]  # fmt: skip
    assert not foreign, foreign
    assert any(u.endswith("/vendor/three/build/three.module.js") for u in urls)
    errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    # the only errors allowed are the failed WebSocket connects while the server was down
    errors = [e for e in errors if "/ws" not in e["message"]]
    assert not errors, errors


def test_logged_in_commands_round_trip_to_their_results(rig: DashRig, browser: Any,
                                                        tmp_path: Path) -> None:  # fmt: skip
    from selenium.webdriver.common.by import By

    driver = browser
    driver.get(rig.origin + "/")
    wait_js(driver, "return window.__twin && window.__twin.site")
    assert "log in" in text_of(driver, "commands")
    driver.find_element(By.ID, "login-user").send_keys("operator")
    driver.find_element(By.ID, "login-password").send_keys(rig.password)
    driver.find_element(By.ID, "login-button").click()
    wait_js(
        driver, "return document.querySelector('#commands button[data-target=\"stop_cutting\"]')"
    )
    assert "operator" in text_of(driver, "user-name")
    assert rig.password not in driver.page_source
    assert not driver.get_cookies() or all(c["httpOnly"] for c in driver.get_cookies())
    # stop: one click, no confirmation
    driver.find_element(By.CSS_SELECTOR, '#commands button[data-target="stop_cutting"]').click()
    li = wait_js(
        driver, "return document.querySelector('#cmd-results li[data-status=\"executed\"]')"
    )
    assert "stop_cutting" in li.text and "executed" in li.text and "read back" in li.text
    # its feedback beside the button that sent it
    fb = driver.find_element(By.CSS_SELECTOR, '#commands .cmd[data-target="stop_cutting"] .feedback')
    assert "executed" in fb.text
    # the set-point starts at the PLC's current value (the simulator's power-up 46 r/min)
    sel = 'input[data-target="cutting_head_speed_setpoint"]'
    wait_js(driver, f"return document.querySelector('{sel}').value === '46.0'")
    inp = driver.find_element(By.CSS_SELECTOR, sel)
    button = '#commands button[data-target="cutting_head_speed_setpoint"]'
    sent = rig.counters().get("commands.sent", 0)
    # a value out of its range is refused in the form: nothing sent
    driver.execute_script("arguments[0].value = '99'; arguments[0].dataset.edited = '1'", inp)
    driver.find_element(By.CSS_SELECTOR, button).click()
    row = '#commands .cmd[data-target="cutting_head_speed_setpoint"]'
    fb = wait_js(driver, f"return document.querySelector('{row} .feedback[data-status=\"refused\"]')")
    assert "outside 20" in fb.text and "not sent" in fb.text
    # an accepted value asks "current -> new" first, and is sent only on confirm
    driver.execute_script("arguments[0].value = '50'", inp)
    driver.find_element(By.CSS_SELECTOR, button).click()
    box = driver.find_element(By.CSS_SELECTOR, f"{row} .confirm")
    assert "46.0 → 50.0 r/min" in box.text
    assert rig.counters().get("commands.sent", 0) == sent  # nothing sent yet
    assert not driver.execute_script(f"return document.querySelector('{row} .feedback').dataset.status === 'pending'")
    box.find_element(By.CSS_SELECTOR, ".confirm-ok").click()
    fb = wait_js(driver, f"return document.querySelector('{row} .feedback[data-status=\"executed\"]')")
    assert "= 50" in fb.text and rig.counters()["commands.sent"] == sent + 1
    # start asks for a confirmation too
    driver.find_element(By.CSS_SELECTOR, '#commands button[data-target="start_cutting"]').click()
    start_row = '#commands .cmd[data-target="start_cutting"]'
    confirm = driver.find_element(By.CSS_SELECTOR, f"{start_row} .confirm")
    assert "move" in confirm.text
    confirm.find_element(By.CSS_SELECTOR, ".confirm-cancel").click()
    assert not driver.find_elements(By.CSS_SELECTOR, f"{start_row} .confirm")
    # the machine side still checks a value the form would refuse (the same operator's session)
    cookie = rig.login()
    status, _, body = rig.http("POST", "/api/command", {"machine": "RH1", "target":
                               "cutting_head_speed_setpoint", "value": 99}, cookie=cookie)  # fmt: skip
    assert status == 200 and body["result"]["status"] == "rejected"
    assert body["result"]["check"] == "out_of_range"
    driver.save_screenshot(str(tmp_path / "commands.png"))
    # audited by the collector as the logged-in operator
    rows = pa.read_rows(rig.site.plc.commands.audit_file)
    assert {(r["operator"], r["target"], r["outcome"]) for r in rows} >= {
        ("operator", "stop_cutting", "executed"),
        ("operator", "cutting_head_speed_setpoint", "rejected"),
    }
    errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
    assert not [e for e in errors if "/ws" not in e["message"]], errors


def test_viewing_behind_a_login(browser: Any, tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By

    from dashboard_fixtures import READER_PW, READER_USER

    gen = rig_fixture(tmp_path / "rig", with_plc=False, dashboard={"viewing": "login"})
    rig = next(gen)
    driver = browser
    try:
        driver.get(rig.origin + "/")
        wait_js(driver, "return !document.getElementById('login-form').hidden")
        assert driver.execute_script("return document.getElementById('main').hidden")
        assert driver.execute_script("return window.__twin.site") is None
        driver.find_element(By.ID, "login-user").send_keys(READER_USER)
        driver.find_element(By.ID, "login-password").send_keys(READER_PW)
        driver.find_element(By.ID, "login-button").click()
        wait_js(driver, "return window.__twin.site && window.__twin.frames > 2")
        rig.bus.put(pose(rig.site.name, "RH1", 1.75))
        wait_js(driver, "return document.getElementById('pose-x').textContent.startsWith('1.750')")
        assert "operator" in text_of(driver, "commands")  # a reader sees no buttons
        driver.save_screenshot(str(tmp_path / "reader.png"))
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert not [e for e in errors if "/ws" not in e["message"]], errors
    finally:
        gen.close()
