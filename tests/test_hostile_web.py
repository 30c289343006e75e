"""The twin view against a hostile browser or script (issue 22, the red-team list): path
traversal out of the static folders, SQL metacharacters in the history API, HTML injection
into the page. (CSRF and cross-site WebSockets: tests/test_dashboard.py, on the same rig.)
Real uvicorn with TLS, a real router and twin-store on SQLite (dashboard_fixtures.DashRig)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from importlib import resources

import pytest

from dashboard_fixtures import DashRig, rig_fixture

pytestmark = pytest.mark.integration

#: Paths that try to leave /static or /vendor for the site file, its secrets or the host's.
TRAVERSALS = (
    "/static/../../../../etc/passwd",
    "/static/%2e%2e/%2e%2e/%2e%2e/%2e%2e/etc/passwd",
    "/static/..%2f..%2f..%2f..%2fetc%2fpasswd",
    "/static/%2e%2e%2f%2e%2e%2fapp.py",
    "/vendor/three/..%2f..%2f..%2fpackage.json",
    "/static//etc/passwd",
    "/static/%00app.js",
    "/static/....//....//etc/passwd",
)
#: History API inputs carrying SQL (the machine is a name the site must know; numbers parse).
SQL_INPUTS = (
    "/api/history?machine=RH1'%20OR%20'1'%3D'1&since_s=10",
    "/api/history?machine=RH1%3B%20DROP%20TABLE%20machine_pose%3B--&since_s=10",
    "/api/history?machine=RH1&since_s=10%20OR%201%3D1",
    "/api/history?machine=RH1&from_ns=1%3BDELETE%20FROM%20machine_pose&to_ns=2",
    "/api/history?machine=%25&since_s=10",
    "/api/history?machine=RH1%27--&since_s=10",
)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DashRig]:
    yield from rig_fixture(tmp_path_factory.mktemp("hostile-web"), with_plc=False)


def test_no_path_leaves_the_static_folders(rig: DashRig) -> None:
    status, _, body = rig.http("GET", "/static/app.js")
    assert status == 200 and b"function" in body  # the folder itself is served
    for path in TRAVERSALS:
        status, _, body = rig.http("GET", path)
        text = body if isinstance(body, bytes) else str(body).encode()
        assert status in (400, 404), (path, status)
        assert b"root:" not in text and b"import " not in text and b'"name"' not in text, path


def test_sql_in_the_history_api_is_refused_as_input_and_the_store_is_untouched(rig: DashRig) -> None:
    status, _, before = rig.http("GET", "/api/history?machine=RH1&since_s=3600")
    assert status == 200
    for path in SQL_INPUTS:
        status, _, body = rig.http("GET", path)
        assert status == 400 and "error" in body, (path, status, body)
    status, _, after = rig.http("GET", "/api/history?machine=RH1&since_s=3600")
    assert status == 200 and after["available"] is True  # machine_pose is still there
    assert len(after["pose"]) >= len(before["pose"])


def test_the_page_never_writes_data_as_html(rig: DashRig) -> None:
    """Data reach the page as text (textContent) only: the few innerHTML assignments are
    constant templates, and the CSP allows only the page's own scripts, so an injected
    <script> or on* handler could not run anyway."""
    static = resources.files("roadtwin.dashboard").joinpath("static")
    for name in ("app.js", "chart.js"):
        src = static.joinpath(name).read_text("utf-8")
        for m in re.finditer(r"\.(innerHTML|outerHTML)\s*=\s*(.+);", src):
            value = m.group(2).strip()
            assert re.fullmatch(r"'[^'`$+]*'", value), (name, value)
        assert not re.search(r"insertAdjacentHTML|document\.write|eval\(|new Function", src), name
    status, headers, _ = rig.http("GET", "/")
    assert status == 200
    csp = headers["content-security-policy"]
    assert "script-src 'self' 'sha256-" in csp and "'unsafe-inline'" not in csp
    assert "frame-ancestors 'none'" in csp and headers["x-content-type-options"] == "nosniff"
